"""Your own video end to end on a rendered room, where GT depth exists: the wall time of `train.py --data video`
(keyframes, COLMAP with the focal estimated, training, the depth video, the point cloud) and the accuracy of its
depth, at each step budget and training seed asked.

A room of data.py's renderer, filmed as a person films a room (data.render_clip: 15 s at 30 fps, the clips
benchmarks/cloud.py scores), is written to an .mp4 (`write_room_video`) and `train.main` runs on it once per
(--steps, --train_seeds) pair, with the flags after `--` (default --cpu) and then `--steps N --seed S`; the first run
in a working folder extracts the keyframes and runs COLMAP, the later ones reuse them as the command does (--tag
names a flag set, so that two share one folder). Every frame's depth PNG is scored against the renderer's depth with
per-image median scaling beside a constant depth map. Numbers: printed (benchmarks/README.md, "Your own video").
    python -m benchmarks.video_end_to_end [--room 0] [--steps 240 36] [--train_seeds 0 1] [--tag T] [--out DIR]
        [-- TRAIN_FLAGS]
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
VIDEO_FPS = 10  # ours: write_room_video's default rate
ROOM_SEED = 49  # the clips' rooms: renderer seeds [49, k], k = 0, 1, ... (COLMAP reconstructs rooms 0-4 at one scale)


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


def run_clip(sequence, out, stem, flags, fps=VIDEO_FPS, model_name=None):
    """A rendered sequence written to <out>/<stem>.mp4 at `fps` (once) and run through `train.py --data video` with
    the flags given, its frames in <out>/videos, its run in <out>/runs/<model_name> (default: the stem) -> the
    command's seconds."""
    os.makedirs(out, exist_ok=True)
    video = os.path.join(out, f"{stem}.mp4")
    if not os.path.exists(video):
        write_room_video(video, sequence, fps)
    argv = ["--data", "video", "--video", video, "--data_path", os.path.join(out, "videos"), "--log_dir",
            os.path.join(out, "runs"), "--model_name", model_name or stem] + flags
    start = time.time()
    if train.main(argv) != 0:
        raise SystemExit(f"train.py {' '.join(argv)} failed (its error is above)")
    return time.time() - start


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--room", type=int, default=0, help="the room: renderer seed [ROOM_SEED, ROOM]")
    parser.add_argument("--steps", type=int, nargs="+", default=[train.CPU_STEPS],
                        help=f"train.py --steps of each run (--cpu's budget: {train.CPU_STEPS}; the earlier one: 36)")
    parser.add_argument("--train_seeds", type=int, nargs="+", default=[0], help="train.py --seed of each run")
    parser.add_argument("--tag", default="", help="a name for the flags after --, in the runs' names")
    parser.add_argument("--size", default="256x320", help="rendered HxW")
    parser.add_argument("--out", help="working folder (default: a temporary one)")
    parser.add_argument("flags", nargs="*", help="train.py flags, after -- (default --cpu)")
    args = parser.parse_args(argv)
    height, width = map(int, args.size.split("x"))
    out = args.out or tempfile.mkdtemp(prefix="video_end_to_end_")
    frames = data.CLIP_FPS * data.CLIP_SECONDS
    sequence = data.render_clip([ROOM_SEED, args.room], frames, height, width)
    flags = args.flags or ["--cpu"]
    print(f"room {args.room}, {frames} frames ({data.CLIP_SECONDS} s at {data.CLIP_FPS} fps), {height}x{width}, "
          f"flags {' '.join(flags)}; {out}", flush=True)
    rows = []
    for steps in args.steps:
        for seed in args.train_seeds:
            name = f"{STEM}_steps{steps}_seed{seed}" + (f"_{args.tag}" if args.tag else "")
            cached = os.path.isdir(os.path.join(out, "videos", STEM))
            seconds = run_clip(sequence, out, STEM, flags + ["--steps", str(steps), "--seed", str(seed)],
                               data.CLIP_FPS, model_name=name)
            cfg = train.read_json(os.path.join(out, "runs", name, "config.json"))
            png_dir = os.path.join(out, "runs", name, "depth", f"{STEM}_depth")
            metrics, constant = score_depth_pngs(png_dir, sequence.depths, cfg["min_depth"], cfg["max_depth"])
            rows.append(f"| {steps} | {seed} | {seconds / 60:.1f}{' (COLMAP cached)' if cached else ''} | "
                        f"{metrics['abs_rel']:.4f} | {constant['abs_rel']:.4f} | "
                        f"{metrics['abs_rel'] / constant['abs_rel']:.3f} | {metrics['a1']:.3f} |")
            print("\n| steps | seed | command (min) | AbsRel | constant's | / constant | a1 |\n"
                  "|---|---|---|---|---|---|---|\n" + "\n".join(rows), flush=True)


if __name__ == "__main__":
    main()
