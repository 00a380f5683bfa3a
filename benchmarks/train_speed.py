"""Seconds per training step of Table 1's presets on CPU, as ratios to Monodepth2 (preset a).

One step is train.train_batch on one batch: every forward, loss, backward and AdamW step of it, so
ISD presets (m, n, o) count their n = 2 iterations (Algorithm 1). Inputs are random images with the
synthetic rooms' intrinsics and small random coarse poses, so no dataset is needed.

Run from the repository root:  python -m benchmarks.train_speed [--sizes 128x160 256x320] [--presets a i o]
"""
import argparse
import statistics
import time

import torch

import data
import poses
import train

POSE_NOISE = 0.05  # axis-angle (rad) and translation (m) spread of the random coarse poses


def random_batch(batch_size, height, width, num_sources, gen):
    """A MonoDataset-like batch: images (B,F,3,H,W), K and inv_K (B,4,4), T_cp (B,F-1,4,4)."""
    K = torch.from_numpy(poses.homogeneous_K(data.synthetic_intrinsics(height, width))).float()  # (4,4)
    K = K.expand(batch_size, 4, 4)  # (B,4,4)
    n = batch_size * num_sources
    T_cp = poses.pose_from_axis_angle(POSE_NOISE * torch.randn(n, 3, generator=gen),
                                      POSE_NOISE * torch.randn(n, 3, generator=gen))  # (B*S,4,4)
    return {"images": torch.rand(batch_size, num_sources + 1, 3, height, width, generator=gen),
            "K": K, "inv_K": torch.linalg.inv(K), "T_cp": T_cp.reshape(batch_size, num_sources, 4, 4),
            "scene": ["random"] * batch_size, "frame": torch.zeros(batch_size, dtype=torch.long)}


def seconds_per_step(key, height, width, batch_size, repeats, mpvit):
    """Median wall time of train_batch for one preset, after one warm-up step."""
    cfg = train.make_config(dict(preset=key, height=height, width=width, batch_size=batch_size, mpvit=mpvit))
    preset = train.PRESETS[key]
    run = train.build_run(cfg, preset, torch.device("cpu"), 1)
    batch = random_batch(batch_size, height, width, len(cfg.frame_ids) - 1, torch.Generator().manual_seed(0))
    times = []
    for _ in range(repeats + 1):
        start = time.perf_counter()
        train.train_batch(run.called, run.optimizer, preset, batch, cfg, 0, torch.device("cpu"))
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:]), cfg.depth_net


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="+", default=["128x160", "256x320"], help="HEIGHTxWIDTH")
    parser.add_argument("--presets", nargs="+", default=["a", "i", "o"], choices=sorted(train.PRESETS))
    parser.add_argument("--batch_size", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=2, help="timed steps per measurement (median)")
    parser.add_argument("--mpvit", default="mpvit_small", help="MPViT size of presets i-o (paper: mpvit_small)")
    args = parser.parse_args(argv)
    keys = ["a"] + [k for k in args.presets if k != "a"]
    print(f"CPU, {torch.get_num_threads()} threads, batch {args.batch_size}, median of {args.repeats} steps "
          f"after 1 warm-up; ratio = seconds / seconds of preset a at the same size")
    print(f"{'preset':<8}{'depth net':<12}{'size':>9}{'s/step':>9}{'ratio':>8}")
    for size in args.sizes:
        height, width = (int(v) for v in size.split("x"))
        base = None
        for key in keys:
            seconds, depth_net = seconds_per_step(key, height, width, args.batch_size, args.repeats, args.mpvit)
            base = base or seconds
            print(f"{key:<8}{depth_net:<12}{size:>9}{seconds:>9.2f}{seconds / base:>8.2f}", flush=True)


if __name__ == "__main__":
    main()
