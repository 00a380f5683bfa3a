"""Seconds per training step of Table 1's presets, as ratios to Monodepth2 (preset a) in fp32, and a profile.

One step is train.train_batch on one batch: every forward, loss, backward and AdamW step of it, so
ISD presets (m, n, o) count their n = 2 iterations (Algorithm 1), at each --precision (autocast), and with
--tuned also with train.py's --channels_last --compile_loss. Inputs are random images with the synthetic
rooms' intrinsics and small random coarse poses, so no dataset is needed. The steps of all cases run in turn
(A B A B ...), so that a load change on a shared machine hits all alike. --profile instead prints
torch.profiler's top operators by self time in one step of preset o (the full method), at each --sizes
(default 256x320) and --precision, with --tuned's speed options when given.

Run from the repository root:  python -m benchmarks.train_speed [--sizes 128x160 256x320] [--presets a i o]
                                   [--precision fp32 bf16] [--tuned]
                               python -m benchmarks.train_speed --profile [--precision bf16] [--tuned]
"""
import argparse

import torch
from torch.profiler import ProfilerActivity, profile

import data
import gasmono
import poses
import train

POSE_NOISE = 0.05  # axis-angle (rad) and translation (m) spread of the random coarse poses
PROFILE_ROWS = 20  # operators listed by --profile
TIMED_SIZES = ["128x160", "256x320"]  # HEIGHTxWIDTH timed by default
PROFILE_SIZES = ["256x320"]  # profiled by default (--profile)
TUNED = dict(channels_last=True, compile_loss=True)  # --tuned: train.py's speed options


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


def training_step(key, height, width, batch_size, mpvit, precision, device, tuned=False):
    """(step, depth net name): step() runs train_batch of preset `key` on one fixed random batch."""
    cfg = train.make_config(dict(preset=key, height=height, width=width, batch_size=batch_size, mpvit=mpvit,
                                 precision=precision, device=device.type, isd_start_epoch=0,  # ISD: 2 iterations
                                 **(TUNED if tuned else {})))
    preset = train.PRESETS[key]
    run = train.build_run(cfg, preset, device, 1)
    batch = random_batch(batch_size, height, width, len(cfg.frame_ids) - 1, torch.Generator().manual_seed(0))

    def step():
        train.train_batch(run.called, run.optimizer, preset, batch, cfg, 0, device, run.scaler)

    return step, cfg.depth_net


def profile_step(key, height, width, batch_size, precision, device, mpvit="mpvit_small", tuned=False):
    """Print torch.profiler's top PROFILE_ROWS operators by self time in one step of preset `key`, after a warm-up."""
    step, depth_net = training_step(key, height, width, batch_size, mpvit, precision, device, tuned)
    step()
    cuda = device.type == "cuda"
    with profile(activities=[ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])) as prof:
        step()
        if cuda:
            torch.cuda.synchronize(device)
    print(f"torch.profiler: one training step of preset {key} ({depth_net}, {height}x{width}, batch {batch_size}, "
          f"{precision}{', tuned' if tuned else ''}, {device}, {torch.get_num_threads()} CPU threads), "
          f"top {PROFILE_ROWS} operators by self time")
    print(prof.key_averages().table(sort_by="self_device_time_total" if cuda else "self_cpu_time_total",
                                    row_limit=PROFILE_ROWS), flush=True)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="+", help="HEIGHTxWIDTH (default: 128x160 256x320; with --profile 256x320)")
    parser.add_argument("--presets", nargs="+", default=["a", "i", "o"], choices=sorted(train.PRESETS))
    parser.add_argument("--precision", nargs="+", default=["fp32"], choices=list(gasmono.PRECISIONS),
                        help="autocast precisions, each preset timed at each (fp16: CUDA only)")
    parser.add_argument("--batch_size", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=2, help="timed steps per measurement (median)")
    parser.add_argument("--mpvit", default="mpvit_small", help="MPViT size of presets i-o (paper: mpvit_small)")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--tuned", action="store_true", help="also time every case with " + ", ".join(TUNED))
    parser.add_argument("--profile", action="store_true", help="instead of timing: torch.profiler's top operators "
                        "by self time in one step of preset o per size and precision (with --tuned: "
                        + ", ".join(TUNED) + ")")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    if args.profile:
        for size in args.sizes or PROFILE_SIZES:
            height, width = (int(v) for v in size.split("x"))
            for precision in args.precision:
                profile_step("o", height, width, args.batch_size, precision, device, args.mpvit, args.tuned)
        return
    tunings = (False, True) if args.tuned else (False,)
    cases = [("a", "fp32", False)] + [(k, p, t) for k in args.presets for p in args.precision for t in tunings
                                      if (k, p, t) != ("a", "fp32", False)]
    col = 1 if device.type == "cpu" else 0  # ratios of CPU seconds on CPU, of wall-clock on CUDA
    print(f"{device}, {torch.get_num_threads()} CPU threads, batch {args.batch_size}, median of {args.repeats} "
          f"steps after 1 warm-up, alternated; ratio = {('wall', 'CPU')[col]} seconds / those of preset a in fp32")
    print(f"{'preset':<8}{'prec':<6}{'tuned':<7}{'depth net':<12}{'size':>9}{'s/step':>9}{'cpu s':>9}{'ratio':>8}")
    for size in args.sizes or TIMED_SIZES:
        height, width = (int(v) for v in size.split("x"))
        steps = [training_step(k, height, width, args.batch_size, args.mpvit, p, device, t) for k, p, t in cases]
        times = gasmono.alternated_times([step for step, _ in steps], args.repeats, device)
        for (key, precision, tuned), (_, depth_net), seconds in zip(cases, steps, times):
            print(f"{key:<8}{precision:<6}{'yes' if tuned else 'no':<7}{depth_net:<12}{size:>9}{seconds[0]:>9.2f}"
                  f"{seconds[1]:>9.2f}{seconds[col] / times[0][col]:>8.2f}", flush=True)


if __name__ == "__main__":
    main()
