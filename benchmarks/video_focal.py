"""Focal length from a rendered video with its intrinsics withheld, and the coarse poses it gives.

Each room of data.py's renderer is written to an .mp4, its frames extracted by `data.extract_video` (every frame
kept) and COLMAP run by `poses.folder_poses` twice: with the focal estimated (`poses.estimate_focal`: sweep, then
bundle adjustment) and with the true intrinsics. Per room: the focal error in percent and the median / max relative
rotation error against GT of both runs, beside COLMAP's plain self-calibration (from its prior 1.2 max(W, H)), the
baseline to beat. A room COLMAP cannot register (under 70% of its frames) is reported as excluded, as training would.
The numbers are printed (benchmarks/README.md, "The focal estimate", keeps the measured ones). From the root:
    python -m benchmarks.video_focal [--seeds 0 1 2] [--frames 30] [--size 256x320]
"""
import argparse
import os
import tempfile

import cv2
import numpy as np

import data
import poses

VIDEO_FPS = 10  # any: extraction keeps every frame here


def write_room_video(path, sequence, fps=VIDEO_FPS):
    """A rendered sequence -> .mp4 at `fps` frames per second."""
    height, width = sequence.images.shape[1:3]
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    for rgb in sequence.images:
        writer.write(np.ascontiguousarray(rgb[..., ::-1]))
    writer.release()


def plain_self_calibration(image_dir, workdir, options):
    """COLMAP's own estimate: the first SWEEP_FRAMES frames, focal refined in BA from its default prior."""
    names = poses.list_frames(image_dir)[:poses.SWEEP_FRAMES]
    os.makedirs(workdir, exist_ok=True)
    database = os.path.join(workdir, "plain.db")
    poses.extract_and_match(database, image_dir, names, None, options)
    width, height = poses.camera_size(database)
    prior = poses.import_pycolmap().ImageReaderOptions().default_focal_length_factor * max(width, height)
    _, focals = poses.map_with_focal(database, image_dir, workdir, prior, len(names), options, refine=True)
    return focals


def rotation_errors(image_dir, out_dir, intrinsics, gt, options):
    """(median, max) relative rotation error in degrees of folder_poses with these intrinsics (None: estimated),
    and the focal it used."""
    estimated, summary = poses.folder_poses(image_dir, out_dir, intrinsics, options)
    rotation = poses.evaluate_poses(estimated, gt)["rotation"]
    return float(np.median(rotation)), float(rotation.max()), summary["focal_estimate"]


def room_row(seed, frames, height, width, root, options):
    sequence = data.render_sequence([seed, 0], frames, height, width)
    video = os.path.join(root, f"room_{seed}.mp4")
    write_room_video(video, sequence)
    keyframes, image_dir = data.extract_video(video, root, min_motion=0.0)
    rows = data.read_frames_txt(image_dir / data.FRAMES_TXT)
    gt = {name: sequence.poses[index] for name, index, _ in rows}
    K = sequence.K
    true = (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    est_med, est_max, record = rotation_errors(str(image_dir), os.path.join(root, "est", image_dir.name), None, gt,
                                               options)
    gt_med, gt_max, _ = rotation_errors(str(image_dir), os.path.join(root, "gt", image_dir.name), true, gt, options)
    plain = plain_self_calibration(str(image_dir), os.path.join(root, "plain", image_dir.name), options)
    return {"room": seed, "kept": len(keyframes.kept), "focal_error": 100 * (record["focal"] / true[0] - 1),
            "spread": record["spread_percent"], "seconds": record["seconds"],
            "plain_error": [100 * (f / true[0] - 1) for f in plain] if plain else None,
            "est": (est_med, est_max), "gt": (gt_med, gt_max)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="rooms: renderer seeds")
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--size", default="256x320", help="HxW of the rendered video")
    args = parser.parse_args(argv)
    height, width = map(int, args.size.split("x"))
    options = poses.ColmapOptions()
    print(f"{'room':>4}{'focal err %':>12}{'spread %':>9}{'plain fx, fy err %':>20}{'rot med/max est':>17}"
          f"{'rot med/max true K':>20}{'sweep s':>8}")
    with tempfile.TemporaryDirectory() as root:
        for seed in args.seeds:
            try:
                r = room_row(seed, args.frames, height, width, root, options)
            except poses.ColmapFailure as failure:
                print(f"{seed:>4}  excluded: {failure.summary['reason']}", flush=True)
                continue
            plain = "failed" if r["plain_error"] is None else ", ".join(f"{e:+.1f}" for e in r["plain_error"])
            print(f"{r['room']:>4}{r['focal_error']:>+12.2f}{r['spread']:>9.2f}{plain:>20}"
                  f"{r['est'][0]:>9.3f}/{r['est'][1]:.3f}{r['gt'][0]:>12.3f}/{r['gt'][1]:.3f}{r['seconds']:>8.0f}",
                  flush=True)


if __name__ == "__main__":
    main()
