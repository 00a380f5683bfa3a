"""Your own video end to end on a rendered room, where GT depth exists: the wall time of `train.py --data video`
(keyframes, COLMAP with the focal estimated, training, the depth video) and the accuracy of its depth.

A room of data.py's renderer is written to an .mp4 (`write_room_video`) and `train.main` runs on it with the flags
after `--` (default --cpu); every frame's depth PNG is scored against the renderer's depth with per-image median
scaling beside a constant depth map. Numbers: printed (benchmarks/README.md, "Your own video", keeps them).
    python -m benchmarks.video_end_to_end [--seed 1] [--frames 150] [--size 256x320] [--out DIR] [-- TRAIN_FLAGS]
"""
import argparse
import os
import tempfile
import time

import cv2
import numpy as np
import torch

import data
import losses
import train

STEM = "room"  # the video's name: its run writes <log_dir>/<model_name>/depth/room_depth/<frame:06d>.png
VIDEO_FPS = 10  # ours: a 15 s clip is 150 frames


def write_room_video(path, sequence, fps=VIDEO_FPS):
    """A rendered sequence -> .mp4 at `fps` frames per second."""
    height, width = sequence.images.shape[1:3]
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    for rgb in sequence.images:
        writer.write(np.ascontiguousarray(rgb[..., ::-1]))
    writer.release()


def score_depth_pngs(png_dir, depths, min_depth, max_depth):
    """Median-scaled metrics of the depth PNGs <png_dir>/<frame:06d>.png against GT depths (F,H,W) metres, and
    of a constant depth map -> (metrics, constant's metrics)."""
    preds = [data.read_depth_png(os.path.join(png_dir, f"{index:06d}.png")) for index in range(len(depths))]
    pairs = [(torch.from_numpy(gt), torch.from_numpy(pred)) for gt, pred in zip(depths, preds)]  # (H,W) each
    constant = [(gt, torch.ones_like(gt)) for gt, _ in pairs]
    return (losses.evaluate_depths(pairs, min_depth, max_depth),
            losses.evaluate_depths(constant, min_depth, max_depth))


def run_clip(sequence, out, stem, flags, fps=VIDEO_FPS):
    """A rendered sequence written to <out>/<stem>.mp4 at `fps` and run through `train.py --data video` with the
    flags given, its frames in <out>/videos, its run in <out>/runs/<stem> -> the command's seconds."""
    os.makedirs(out, exist_ok=True)
    video = os.path.join(out, f"{stem}.mp4")
    write_room_video(video, sequence, fps)
    argv = ["--data", "video", "--video", video, "--data_path", os.path.join(out, "videos"), "--log_dir",
            os.path.join(out, "runs"), "--model_name", stem] + flags
    start = time.time()
    if train.main(argv) != 0:
        raise SystemExit(f"train.py {' '.join(argv)} failed (its error is above)")
    return time.time() - start


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--frames", type=int, default=150, help=f"video frames at {VIDEO_FPS} fps")
    parser.add_argument("--size", default="256x320", help="rendered HxW")
    parser.add_argument("--out", help="working folder (default: a temporary one)")
    parser.add_argument("flags", nargs="*", help="train.py flags, after --")
    args = parser.parse_args(argv)
    height, width = map(int, args.size.split("x"))
    out = args.out or tempfile.mkdtemp(prefix="video_end_to_end_")
    flags = args.flags or ["--cpu"]
    sequence = data.render_sequence([args.seed, 0], args.frames, height, width)
    seconds = run_clip(sequence, out, STEM, flags)
    cfg = train.read_json(os.path.join(out, "runs", STEM, "config.json"))
    png_dir = os.path.join(out, "runs", STEM, "depth", f"{STEM}_depth")
    metrics, constant = score_depth_pngs(png_dir, sequence.depths, cfg["min_depth"], cfg["max_depth"])
    print(f"room seed {args.seed}, {args.frames} frames ({args.frames / VIDEO_FPS:.0f} s at {VIDEO_FPS} fps), "
          f"{height}x{width}, flags {' '.join(flags)}: {seconds / 60:.1f} min end to end; {out}")
    print(train.metrics_table(metrics, {"constant": constant}))


if __name__ == "__main__":
    main()
