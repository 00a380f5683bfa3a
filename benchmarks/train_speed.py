"""Seconds per training step of Table 1's presets, as ratios to Monodepth2 (preset a) in fp32, and a profile.

A step is train.train_batch on one batch of random images: every forward, loss, backward and AdamW step, ISD presets
(m, n, o) with their n = 2 iterations, at each --precision (--tuned: also with TUNED), all cases stepped in turn (A B
A B ...). --profile: torch.profiler's top operators in one step of preset o, and its arithmetic bound. --against REV:
the main job's step (train.CPU_SETTING) against git revision REV's in one process, at n = 1 and 2, their
gradients compared. Numbers: printed (benchmarks/README.md, "Training speed" and "Speed", keeps the measured ones).
    python -m benchmarks.train_speed [--sizes 128x160 256x320] [--presets a i o] [--precision fp32 bf16] [--tuned]
    python -m benchmarks.train_speed --profile [--precision bf16] [--tuned]
    python -m benchmarks.train_speed --against f014d27 [--threads 1 2] [--repeats 9]
"""
import argparse
import importlib.util
import io
import os
import subprocess
import sys
import tarfile
import tempfile

import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

import data
import gasmono
import poses
import train

POSE_NOISE = 0.05  # axis-angle (rad) and translation (m) spread of the random coarse poses
PROFILE_ROWS = 20  # operators listed by --profile
PROFILE_REPEATS = 5  # steps timed (median) for --profile's arithmetic rate
GEMM_SIZE = 2048  # ours: the matrix product whose rate bounds a step's (large enough to run at the CPU's peak)
TIMED_SIZES = ["128x160", "256x320"]  # HEIGHTxWIDTH timed by default
PROFILE_SIZES = ["256x320"]  # profiled by default (--profile)
TUNED = dict(channels_last=True, compile_loss=True)  # --tuned: train.py's speed options
PAPER_ISD_ITERS = 2  # Sec. 4.1: Algorithm 1's n, the ISD presets' iterations per batch when timed
NEGLIGIBLE_GRADIENT = 1e-6  # ours: a tensor's gradient below this x its network's largest is rounding noise
MODULES = ("poses", "gasmono", "losses", "data", "train")  # the project's modules, each importing only earlier ones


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


def training_step(key, height, width, batch_size, mpvit, precision, device, tuned=False, iterations=PAPER_ISD_ITERS,
                  trainer=train):
    """(step, depth net name): step() runs train_batch of preset `key` on one fixed random batch, ISD presets
    with Algorithm 1's n = `iterations` (given explicitly, so that every trainer runs the same work whatever its
    dataset defaults), and returns the networks; `trainer` is the train module to run (train_revision's for
    another one)."""
    cfg = trainer.make_config(dict(preset=key, height=height, width=width, batch_size=batch_size, mpvit=mpvit,
                                   precision=precision, device=device.type, isd_iters=iterations, isd_start_epoch=0,
                                   **(TUNED if tuned else {})))
    preset = trainer.PRESETS[key]
    run = trainer.build_run(cfg, preset, device, 1)
    batch = random_batch(batch_size, height, width, len(cfg.frame_ids) - 1, torch.Generator().manual_seed(0))

    def step():
        trainer.train_batch(run.called, run.optimizer, preset, batch, cfg, 0, device, run.scaler)
        return run.nets

    return step, cfg.depth_net


def train_revision(rev, folder):
    """train.py of git revision `rev` (its modules extracted into `folder` by git archive), imported beside this
    checkout's: each of MODULES under its own name while it loads, so that rev's train uses rev's gasmono."""
    archive = subprocess.run(["git", "archive", rev, *(f"{name}.py" for name in MODULES)], check=True,
                             capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(folder, filter="data")
    ours = {name: sys.modules.pop(name) for name in MODULES}
    try:
        for name in MODULES:
            spec = importlib.util.spec_from_file_location(name, os.path.join(folder, f"{name}.py"))
            sys.modules[name] = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(sys.modules[name])
        return sys.modules["train"]
    finally:
        sys.modules.update(ours)


def step_gradients(trainer, size, device):
    """{network: its parameters' gradients} after one step (one iteration of Algorithm 1) of the main job's step
    by a train module, from the seed and random batch every call shares."""
    step, _ = training_step("o", *size, "fp32", device, iterations=1, trainer=trainer)
    return {name: [p.grad for p in net.parameters() if p.grad is not None] for name, net in step().items()}


def gradient_difference(grads_a, grads_b):
    """{network: the largest max |g_a - g_b| / max |g_a| over its parameter tensors}, leaving out the tensors whose
    gradient is rounding noise (max |g_a| under NEGLIGIBLE_GRADIENT x the network's largest: biases ahead of a
    normalisation, whose exact gradient is 0)."""
    out = {}
    for name, tensors in grads_a.items():
        largest = max(g.abs().max() for g in tensors)
        out[name] = max(((a - b).abs().max() / a.abs().max()).item() for a, b in zip(tensors, grads_b[name])
                        if a.abs().max() >= NEGLIGIBLE_GRADIENT * largest)
    return out


def compare(rev, threads, repeats):
    """Seconds per step of the main job's step (train.CPU_SETTING, preset o, fp32) here and at `rev`, alternated,
    at each thread count, at 1 and 2 iterations of Algorithm 1 (and the setting's n), each given to both revisions;
    prints them and the ratio rev / here weighted by the setting's epochs (1 iteration before isd_start_epoch, n
    from it)."""
    setting = train.CPU_SETTING
    size = (setting["height"], setting["width"], setting["batch_size"], setting["mpvit"])
    plain_epochs = setting["isd_start_epoch"]
    isd_epochs = setting["num_epochs"] - plain_epochs
    counts = sorted({1, PAPER_ISD_ITERS, setting["isd_iters"]})  # iterations per batch timed
    device = torch.device("cpu")
    print(f"the main job's step (preset o, {size[3]}, {size[0]}x{size[1]}, batch {size[2]}, fp32), {repeats} steps "
          f"each after 1 warm-up, alternated with {rev}'s; CPU capability {torch.backends.cpu.get_cpu_capability()}; "
          f"the setting: {plain_epochs} epochs at n = 1, {isd_epochs} at n = {setting['isd_iters']}")
    with tempfile.TemporaryDirectory() as folder:
        old = train_revision(rev, folder)
        torch.set_num_threads(1)
        reference = step_gradients(old, size, device)
        torch.set_num_threads(2)
        against = {"here (2 threads)": step_gradients(train, size, device),
                   f"{rev} at 2 threads (fp32 rounding's size)": step_gradients(old, size, device)}
        print(f"one step's gradients against {rev}'s at 1 thread, the largest max |difference| / max |gradient| of "
              f"a parameter tensor (those over {NEGLIGIBLE_GRADIENT:g} x the network's largest):")
        for label, grads in against.items():
            print(f"  {label}: " + ", ".join(f"{name} {ratio:.1e}"
                                             for name, ratio in gradient_difference(reference, grads).items()))
        print(f"{'threads':>7} {'ISD':>4} {rev + ' s/step':>16} {'here s/step':>12} {'speed-up':>9}")
        for n in threads:
            torch.set_num_threads(n)
            seconds = {}
            for count in counts:
                steps = [training_step("o", *size, "fp32", device, iterations=count, trainer=t)[0]
                         for t in (old, train)]
                (old_s, _), (new_s, _) = gasmono.alternated_times(steps, repeats, device)
                seconds[count] = old_s, new_s
                print(f"{n:>7} {f'n={count}':>4} {old_s:>16.3f} {new_s:>12.3f} {old_s / new_s:>8.2f}x", flush=True)
            weighted = [(plain_epochs * seconds[1][k] + isd_epochs * seconds[setting["isd_iters"]][k])
                        / setting["num_epochs"] for k in (0, 1)]
            print(f"{n:>7} {'epoch-weighted':>17} {weighted[0]:>8.3f} {weighted[1]:>12.3f} "
                  f"{weighted[0] / weighted[1]:>8.2f}x", flush=True)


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
    if not cuda and precision == "fp32":
        gflop, rate = step_gflop(step), gemm_rate()
        seconds = gasmono.alternated_times([step], PROFILE_REPEATS, device)[0][0]
        print(f"arithmetic: {gflop:.1f} GFLOP a step (convolutions and matrix products); a {GEMM_SIZE} fp32 matrix "
              f"product runs at {rate:.0f} GFLOP/s here, so no step takes under {gflop / rate:.3f} s; this one took "
              f"{seconds:.3f} s, {gflop / seconds:.0f} GFLOP/s ({gflop / seconds / rate:.0%} of that rate)", flush=True)


def step_gflop(step):
    """GFLOP of one call of step(): torch's FlopCounterMode (convolutions, matrix products, forward and backward)."""
    with FlopCounterMode(display=False) as counter:
        step()
    return counter.get_total_flops() / 1e9


def gemm_rate():
    """GFLOP/s of a GEMM_SIZE x GEMM_SIZE fp32 matrix product at torch's current threads (best of 5 after 2)."""
    a, b = torch.randn(GEMM_SIZE, GEMM_SIZE), torch.randn(GEMM_SIZE, GEMM_SIZE)
    for _ in range(2):
        a @ b
    best = min(gasmono.alternated_times([lambda: a @ b], 1, torch.device("cpu"))[0][0] for _ in range(5))
    return 2 * GEMM_SIZE ** 3 / best / 1e9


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
    parser.add_argument("--against", metavar="REV", help="instead: the main job's step here against git revision "
                        "REV's, alternated in one process, at each --threads, at n = 1 and 2 iterations of "
                        "Algorithm 1")
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2], help="torch threads of --against")
    parser.add_argument("--profile", action="store_true", help="instead of timing: torch.profiler's top operators "
                        "by self time in one step of preset o per size and precision (with --tuned: "
                        + ", ".join(TUNED) + ")")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    if args.against:
        compare(args.against, args.threads, args.repeats)
        return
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
