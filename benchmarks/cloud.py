"""Point clouds of rendered clips against their true surfaces, through the command a user runs on a video
(`train.py --data video --video FILE --cpu`, ending in train.run_cloud). Rows: the trained model's cloud.ply, the
same depth maps fused otherwise (VARIANTS), the renderer's GT depth (the floor) and a constant depth map (the ceiling
to beat), both fused as the command fuses (a constant's cloud, taken per pixel to COLMAP's points by the scale
field, is those points spread over the image: the network has to beat that), on rooms of seeds [ROOM_SEED, k],
none trained on, each filmed as a person films a room (data.render_clip).
A cloud is taken into the GT frame by the similarity that best maps COLMAP's camera centres onto the GT ones
(poses.align_similarity), then scored in metres: accuracy, the median distance of its points to the room's faces
(data.distance_to_room); completeness, the share of GT surface points (`gt_surface`) within COMPLETE_WITHIN_M of it
(poses.within_radius). `--clip` times the fusion alone, on GT depth at each --depth_sizes (`write_clip`).

Numbers: printed (benchmarks/README.md, "Your video as a 3D point cloud of the room", keeps the measured ones).
    python -m benchmarks.cloud --weights W [--rooms 5] [--first_room 0] [--size 256x320] [--out DIR] [-- TRAIN_FLAGS]
    python -m benchmarks.cloud --clip [--depth_sizes 64x96 256x320] [--size 128x192] [--out DIR]
"""
import argparse
import multiprocessing
import os
import pathlib
import resource
import tempfile
import time

import cv2
import numpy as np
import torch

import data
import poses
import train
from benchmarks.video_end_to_end import ROOM_SEED, run_clip

COMPLETE_WITHIN_M = 0.05  # completeness: a GT surface point within 5 cm of the cloud is covered
GT_VOXEL_M = 0.01  # the GT surface points are thinned to 1 cm, so that no view's overlap weighs more
SURFACE_SAMPLES = 20000  # of them, completeness counts this many drawn at random: a standard error under 0.4%
CLIP_FRAMES = 150  # --clip: the keyframes of a 15 s clip (the rooms' clips kept 143-180)
CLIP_SEED = 7  # --clip: the room rendered
CLIP_UNIT = 2.5  # --clip: units per metre of the GT poses standing in for COLMAP's (an arbitrary unit)
CLIP_POINTS = 400  # --clip: COLMAP-like points per frame (COLMAP triangulated 60-90 per 128x192 frame here)
# the rows below the command's: its depth maps fused otherwise (poses.fuse_depths' options; the rest as the command)
VARIANTS = {"trained, 3 views within 1% (the check before)": dict(tolerance=0.01),
            "trained, no scale field": dict(scale_sigma=None),
            "trained, 2 views within 2%": dict(min_views=2, tolerance=0.02),
            "trained, neither (a scale per keyframe, 2 views within 2%)": dict(scale_sigma=None, min_views=2,
                                                                              tolerance=0.02),
            "trained, one scale per video, no field": dict(scale_window=None, scale_sigma=None),
            "trained, COLMAP's check (4 views within 1%)": dict(min_views=4, tolerance=0.01),  # StereoFusionOptions
            "trained, no multi-view check": dict(min_views=0),
            "trained, no edge mask": dict(max_incidence_deg=90)}


def gt_surface(sequence, indices):
    """The GT surface points (N,3) metres of a clip: the GT depth of the frames `indices`, back-projected with the
    GT poses and intrinsics (on data.Room's faces: tests/test_cloud.py), thinned to GT_VOXEL_M, SURFACE_SAMPLES of
    them drawn at random."""
    parts = []
    for index in indices:
        points = poses.depth_to_world(sequence.depths[index], sequence.K, sequence.poses[index])  # (H*W,3)
        parts.append(poses.voxel_thin(points, np.zeros_like(points), GT_VOXEL_M))
    points, colours, weights = (np.concatenate(arrays) for arrays in zip(*parts))
    surface = poses.voxel_thin(points, colours, GT_VOXEL_M, weights)[0]  # (M,3)
    if len(surface) <= SURFACE_SAMPLES:
        return surface
    return surface[np.random.default_rng(0).choice(len(surface), SURFACE_SAMPLES, replace=False)]


def score(points, to_gt, room, surface):
    """accuracy (m) and completeness of a cloud's points (N,3) in COLMAP's frame, taken to the GT frame by (s, R, t);
    None where the fusion kept no point."""
    if points is None:
        return None
    s, R, t = to_gt
    points = s * points.astype(np.float64) @ R.T + t  # (N,3) metres
    covered = poses.within_radius(surface, points, COMPLETE_WITHIN_M)  # (M,)
    return dict(accuracy=float(np.median(data.distance_to_room(points, room))), completeness=float(covered.mean()),
                points=len(points))


def fused_points(views, **options):
    """poses.fuse_depths' points (N,3), or None where it keeps no pixel (its InputError is printed)."""
    try:
        return poses.fuse_depths(views, **options).points
    except poses.InputError as error:
        print(f"  {error}", flush=True)
        return None


def run_room(k, args, flags):
    """One room's clip through the user's command (video_end_to_end.run_clip: <out>/<stem>/), then its rows ->
    ({row: scores}, facts)."""
    seed, stem = [ROOM_SEED, k], f"room_{k}"
    sequence = data.render_clip(seed, args.frames, *map(int, args.size.split("x")))
    seconds = run_clip(sequence, os.path.join(args.out, stem), stem, flags, data.CLIP_FPS)
    run_dir = os.path.join(args.out, stem, "runs", stem)
    frames_dir = os.path.join(args.out, stem, "videos", stem, stem)
    cfg = train.parse_config(["--predict", frames_dir, "--load_weights_folder",
                              train.last_checkpoint(os.path.join(run_dir, "models")), "--out", run_dir])
    names, views, _ = train.cloud_views(train.load_depth_net(cfg, torch.device("cpu")), frames_dir, cfg,
                                        torch.device("cpu"))
    index = {name: i for name, i, _ in data.read_frames_txt(os.path.join(frames_dir, data.FRAMES_TXT))}
    indices = [index[name] for name in names]
    colmap_centres = poses.camera_centres(np.stack([v.E for v in views]))
    gt_centres = poses.camera_centres(sequence.poses[indices])
    to_gt = poses.align_similarity(colmap_centres, gt_centres)
    fit = colmap_centres * to_gt[0] @ to_gt[1].T + to_gt[2] - gt_centres
    room = data.sample_room(np.random.default_rng(seed))  # render_clip's first draw
    surface = gt_surface(sequence, indices)
    size = views[0].depth.shape
    gt_views = [v._replace(depth=cv2.resize(sequence.depths[i], size[::-1], interpolation=cv2.INTER_NEAREST))
                for v, i in zip(views, indices)]
    points = {"trained": poses.read_ply(os.path.join(run_dir, train.CLOUD_NAME))[0]}
    points |= {row: fused_points(views, **options) for row, options in VARIANTS.items()}
    points |= {"GT depth": fused_points(gt_views), "constant": fused_points([v._replace(depth=np.ones(size))
                                                                            for v in views])}  # as the command fuses
    gt_scale = poses.sparse_depth_scale([v.depth for v in gt_views], [v.sparse for v in gt_views])[0]
    voxel = poses.VOXEL_FRACTION * np.median(np.concatenate([v.sparse[:, 2] for v in views]))
    focal = train.cloud_inputs(frames_dir)[1][0, 0]
    facts = dict(frames=f"{len(names)}/{len(index)}", minutes=seconds / 60, focal_error=focal / sequence.K[0, 0] - 1,
                 centre_fit_m=float(np.sqrt((fit ** 2).sum(1).mean())), voxel_m=voxel * to_gt[0],
                 gt_scale_error=gt_scale * to_gt[0] - 1)  # units per metre x metres per unit
    return {row: score(p, to_gt, room, surface) for row, p in points.items()}, facts


def cell(scores):
    """accuracy / completeness, or the fusion's empty result."""
    return "no point kept" if scores is None else f"{scores['accuracy']:.3f} / {scores['completeness']:.3f}"


def median(results, row, measure):
    """The median of a measure over the rooms where the row kept points."""
    return np.median([r[0][row][measure] for r in results.values() if r[0][row] is not None])


def print_table(results):
    """Markdown: one line per room, then the medians over rooms and where the model beat the constant."""
    rows = list(next(iter(results.values()))[0])
    print("\n| room | keyframes posed/kept | command (min) | focal error | centre fit | GT scale step | voxel | "
          + " | ".join(f"{row}: accuracy (m) / completeness" for row in rows) + " |")
    print("|---" * (7 + len(rows)) + "|")
    for stem, (scores, facts) in results.items():
        print(f"| {stem} | {facts['frames']} | {facts['minutes']:.1f} | {100 * facts['focal_error']:+.1f}% | "
              f"{100 * facts['centre_fit_m']:.1f} cm | {100 * facts['gt_scale_error']:+.1f}% | "
              f"{100 * facts['voxel_m']:.1f} cm | " + " | ".join(cell(scores[row]) for row in rows) + " |")
    print("| median | | | | | | | " + " | ".join(
        f"{median(results, row, 'accuracy'):.3f} / {median(results, row, 'completeness'):.3f}" for row in rows) + " |")
    constant = {stem: scores["constant"] or dict(accuracy=np.inf, completeness=0.0)
                for stem, (scores, _) in results.items()}
    beaten = [stem for stem, (scores, _) in results.items()
              if scores["trained"]["accuracy"] < constant[stem]["accuracy"]
              and scores["trained"]["completeness"] > constant[stem]["completeness"]]
    print(f"\nthe trained model beats the constant on both in {len(beaten)} of {len(results)} rooms")


def rooms_table(args, flags):
    """Rooms first_room .. first_room + rooms - 1, the table printed after each; a clip the command cannot train on
    (COLMAP registers too little of it, as a user's video can) is named with its error and left out of the table."""
    results, failed = {}, []
    for k in range(args.first_room, args.first_room + args.rooms):
        try:
            results[f"room_{k}"] = run_room(k, args, flags)
        except SystemExit as error:
            failed.append(f"room_{k}")
            print(f"room_{k} left out: {error}", flush=True)
            continue
        print_table(results)
    print(f"rooms scored: {len(results)} of {args.rooms}" + (f"; left out: {', '.join(failed)}" if failed else ""))


def write_clip(root, height, width):
    """A 15 s clip's frame folder with its COLMAP files, stood in for by the renderer's GT: CLIP_FRAMES frames at
    height x width with their GT depth (data.write_sequence), their GT poses in a unit CLIP_UNIT x the metre, the
    GT intrinsics, CLIP_POINTS pixels per frame at their GT depth -> the frame folder."""
    frames_dir = os.path.join(root, "room")
    out_dir = poses.scene_output_dir(root, "room")
    if poses.read_summary(out_dir) is not None:
        return frames_dir
    sequence = data.render_sequence([CLIP_SEED, 0], CLIP_FRAMES, height, width)
    data.write_sequence(pathlib.Path(frames_dir), sequence)
    rng = np.random.default_rng(CLIP_SEED)
    table, sparse = {}, {}
    for index, (depth, E) in enumerate(zip(sequence.depths, sequence.poses)):
        name = data.image_name(index)
        table[name] = np.vstack([np.hstack([E[:3, :3], CLIP_UNIT * E[:3, 3:]]), E[3:]])
        u, v = rng.integers(0, width, CLIP_POINTS), rng.integers(0, height, CLIP_POINTS)
        sparse[name] = np.column_stack([u, v, CLIP_UNIT * depth[v, u]])
    K = sequence.K
    poses.write_intrinsics_txt(os.path.join(out_dir, poses.INTRINSICS_NAME), (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    poses.write_sparse_depths(os.path.join(out_dir, poses.SPARSE_NAME), sparse)
    poses.save_sequence(out_dir, table, {"registered": True, "frames": CLIP_FRAMES, "frames_registered": CLIP_FRAMES,
                                         "source": "the renderer's GT, standing in for COLMAP"})
    return frames_dir


def fuse_gt(frames_dir, size, out):
    """--clip's fusion alone, in a fresh process: the GT depth maps resized to (H,W) through poses.fuse_depths, the
    PLY and the picture, as train.run_cloud writes them; prints the time, the pixels kept and the peak memory."""
    torch.set_num_threads(1)
    table, K, sparse = train.cloud_inputs(frames_dir)
    names = poses.list_frames(frames_dir)
    views = []
    for name in names:
        rgb = data.read_image(os.path.join(frames_dir, name))  # (H0,W0,3)
        depth = data.read_depth_png(os.path.join(frames_dir, "depth", os.path.splitext(name)[0] + ".png"))
        small, depth = (cv2.resize(x, size[::-1], interpolation=cv2.INTER_AREA if x is rgb else cv2.INTER_NEAREST)
                        for x in (rgb, depth))  # (H,W,3), (H,W)
        views.append(train.depth_view(small, depth.astype(np.float64), K, table[name], sparse[name], rgb.shape[:2]))
    start = time.time()
    cloud = poses.fuse_depths(views)
    fused = time.time() - start
    os.makedirs(out, exist_ok=True)
    poses.write_ply(os.path.join(out, train.CLOUD_NAME), cloud.points, cloud.colours)
    train.plot_cloud(cloud, views, names[0], os.path.join(out, train.CLOUD_PICTURE))
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB
    print(f"{size[0]}x{size[1]} depth maps: {len(views)} frames, {cloud.pixels} pixels -> {len(cloud.points)} points; "
          f"fuse_depths {fused:.1f} s, with the PLY and the picture {time.time() - start:.1f} s; peak memory "
          f"{peak_mb:.0f} MB\n  {train.cloud_report(cloud)[1]}", flush=True)


def clip(args):
    """--clip: the fusion of a 15 s clip (`write_clip`) at each --depth_sizes, each in a fresh process (`fuse_gt`),
    which prints its time, the pixels kept and the peak memory."""
    height, width = map(int, args.size.split("x"))
    frames_dir = write_clip(os.path.join(args.out, "clip"), height, width)
    for size in args.depth_sizes:
        process = multiprocessing.get_context("spawn").Process(
            target=fuse_gt, args=(frames_dir, tuple(map(int, size.split("x"))), os.path.join(args.out, f"gt_{size}")))
        process.start()
        process.join()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", help="a models/weights_N folder of a synthetic run, fine-tuned on each room")
    parser.add_argument("--rooms", type=int, default=5, help="rooms rendered and scored")
    parser.add_argument("--first_room", type=int, default=0,
                        help="the first room's k (seeds [ROOM_SEED, k]): rooms 5 and on validate a setting, 0-4 report")
    parser.add_argument("--frames", type=int, default=data.CLIP_FPS * data.CLIP_SECONDS,
                        help=f"frames of each room's clip, at {data.CLIP_FPS} fps")
    parser.add_argument("--clip", action="store_true", help="time the fusion of a 15 s clip instead")
    parser.add_argument("--size", help="rendered HxW (default: 256x320, --clip 128x192)")
    parser.add_argument("--depth_sizes", nargs="*", default=["64x96", "256x320"],
                        help="--clip: HxW of the GT depth maps fused without a network")
    parser.add_argument("--out", help="working folder (default: a temporary one)")
    parser.add_argument("flags", nargs="*", help="train.py flags, after -- (default: --cpu --load_weights_folder W)")
    args = parser.parse_args(argv)
    args.out = args.out or tempfile.mkdtemp(prefix="cloud_")
    args.size = args.size or ("128x192" if args.clip else "256x320")
    print(f"working folder {args.out}", flush=True)
    torch.set_num_threads(1)  # the fusion is NumPy's; the depth network is small
    if args.clip:
        clip(args)
    elif args.weights:
        rooms_table(args, args.flags or ["--cpu", "--load_weights_folder", args.weights])
    else:
        parser.error("--weights W is needed to score the rooms")


if __name__ == "__main__":
    main()
