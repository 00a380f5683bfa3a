"""The first GPU check: one command that proves train.py's CUDA path on one GPU in under 8 minutes.

A section each, every check pass, fail or "skipped: reason":
  * parity -- presets a, b, g and o in fp32 (TF32 and stochastic depth off) give the CPU's loss before any update
    (PARITY_RTOL) and after one AdamW update (PARITY_TRAINED_RTOL);
  * speed -- steps per second of preset o at the paper's setting (Sec. 4.1: batch 12, 256x320, MPViT-small) in fp32,
    bf16 and fp16, beside the authors' networks (gasmono's authors_mode), alternated; peak GPU memory;
  * ddp -- `torchrun --nproc_per_node 1` trains two steps of preset o under DDP to the losses without it;
  * main job -- `python train.py` at the CPU setting, on rooms rendered and registered by COLMAP (the data section),
    learns (validation AbsRel LEARN_MIN_FALL under the untrained network's); its checkpoint gives the CPU's depth.
Numbers: <out>/gpu_check.json (default runs/gpu_check), rewritten after each section; exit code 1 when a check fails.
    python -m benchmarks.gpu_check                          # one GPU, <= 8 min
    python -m benchmarks.gpu_check --device cpu --quick     # the same code at tiny sizes on a CPU, < 3 min (a test)
"""
import argparse
import contextlib
import dataclasses
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import default_collate

import data
import gasmono
import poses
import train
from benchmarks import provenance, train_speed
from benchmarks.precision import train_losses

REPORT = "gpu_check.json"  # in --out
CPU = torch.device("cpu")
PARITY_PRESETS = ("a", "b", "g", "o")  # Monodepth2, raw coarse poses, Eq. 2, the full method
PRECISIONS = ("fp32", "bf16", "fp16")
# ours: the loss before any update differs between devices by the order of fp32 sums only: up to 2.5e-6 relative
# measured on the CPU between 1 and 2 threads (preset o, 64x96, batch 4); 1e-4 leaves 40x for cuDNN's algorithms
PARITY_RTOL = 1e-4
# ours: after one AdamW update a gradient near 0 may take the other sign on the other device: 6.8e-6 in the same CPU
# measurement (the gap grows ~5x per update, so only one is compared); one AdamW step moves the loss by ~1e-1
PARITY_TRAINED_RTOL = 1e-3
DDP_TIMEOUT_S = 240  # ours: torchrun's start, NCCL's rendezvous and two steps take well under a minute
BATCH_SEED = 0  # the fixed batches: data order, augmentation and random images the same on every device
# ours: the CPU setting's main job fell from the untrained network's test AbsRel 0.237 to 0.188 (-21%) in 282 steps
# (benchmarks/cpu_setting_runs/b8-lr1e-3-cos-full_seed0.json); a 5% fall separates learning from an untrained net
LEARN_MIN_FALL = 0.05
PREDICTION_ATOL = 1e-4  # ours: sigmoid disparities in [0, 1] of one checkpoint on two devices, TF32 off


@dataclasses.dataclass(frozen=True)
class Profile:
    render: dict  # data.write_synthetic_dataset arguments
    step: dict  # Config fields of the parity and DDP steps
    speed: dict  # Config fields of the speed cases
    main_job: dict  # train.py flags of the main job over --data synthetic's (the CPU setting)
    repeats: int  # timed steps per speed case (median), after a warm-up step
    learns: bool  # whether the main job trains long enough to judge learning


FULL = Profile(render=dict(scenes=48, frames=12, height=128, width=192, seed=0, test_scenes=4, val_scenes=4),
               step=dict(height=64, width=96, batch_size=4, mpvit="mpvit_small"),  # the CPU setting's size
               speed=dict(batch_size=12, height=256, width=320, mpvit="mpvit_small"),  # the paper's (Sec. 4.1)
               main_job=dict(num_epochs=6), repeats=10, learns=True)  # 40 training rooms: ~300 batches of 8
QUICK = Profile(render=dict(scenes=4, frames=6, height=128, width=192, seed=0, test_scenes=1, val_scenes=1),
                step=dict(height=64, width=64, batch_size=2, mpvit="mpvit_tiny"),
                speed=dict(batch_size=2, height=64, width=64, mpvit="mpvit_small"),
                main_job=dict(height=64, width=64, batch_size=2, num_epochs=2, isd_start_epoch=1), repeats=2,
                learns=False)


def check(name, ok, reason="", **values):
    """One check's record: ok True (pass), False (fail: reason says why) or None (skipped: reason says why)."""
    return {"name": name, "status": {True: "pass", False: "fail", None: "skipped"}[ok], "reason": "" if ok else reason,
            "values": values}


def unsupported(precision, device):
    """Why `precision` cannot train on `device` (train.validate's and resolve_precision's rules), or None."""
    cuda = device.type == "cuda"
    native_bf16 = torch.cuda.is_bf16_supported() if cuda else train.native_bf16(train.cpu_flags())
    return {"fp16": None if cuda else "fp16 needs CUDA (its GradScaler is CUDA's)",
            "bf16": None if native_bf16 else f"this {device.type} has no native bf16"}.get(precision)


def step_config(ctx, preset, precision="fp32", device=None, fields=None):
    """A step's Config on the check's rooms: --data synthetic's CPU setting, ISD's 2 iterations from the first step."""
    return train.make_config(dict(data="synthetic", data_path=ctx.data_dir, preset=preset, precision=precision,
                                  device=(device or ctx.device).type, isd_start_epoch=0,
                                  **(ctx.profile.step if fields is None else fields)))


def relative(a, b):
    return abs(a - b) / max(abs(b), 1e-30) if math.isfinite(a) and math.isfinite(b) else math.inf


@contextlib.contextmanager
def strict_fp32():
    """fp32 without TF32 (cuDNN's default on Ampere and later, ~1e-3 relative) for comparisons across devices."""
    saved = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = saved


def data_section(ctx):
    """Render the rooms (reused by a rerun) and register the training ones with COLMAP."""
    start = time.time()
    if not os.path.isfile(os.path.join(ctx.data_dir, "train_files.txt")):
        data.write_synthetic_dataset(ctx.data_dir, **ctx.profile.render)
    render_s = time.time() - start
    train.prepare_data(step_config(ctx, "o"), train.FULL)
    scenes = {scene for scene, _, _ in data.read_split(os.path.join(ctx.data_dir, "train_files.txt"))}
    registered = [s for s in scenes if (poses.read_summary(poses.scene_output_dir(ctx.data_dir, s)) or {}).get(
        "registered")]
    return [check("rendered and registered", bool(registered), "COLMAP registered no room", rooms=len(scenes),
                  registered=len(registered), render_s=render_s, colmap_s=time.time() - start - render_s)]


def parity_section(ctx):
    """Per preset, one fixed batch, fp32 on the device and the CPU: the loss before and after one update."""
    train.seed_everything(BATCH_SEED)
    items = train.training_set(step_config(ctx, "o"), train.FULL)  # coarse poses included
    batch, checks = default_collate([items[i % len(items)] for i in range(ctx.profile.step["batch_size"])]), []
    for key in PARITY_PRESETS:
        cfg = step_config(ctx, key)
        batches = [batch] * (1 if train.isd_schedule(cfg, train.PRESETS[key], 0)[0] >= 2 else 2)
        with strict_fp32():
            ours, _ = train_losses(cfg, ctx.device, batches, drop_path=False)
            ref, _ = train_losses(step_config(ctx, key, device=CPU), CPU, batches, drop_path=False)
        first, trained = relative(ours[0], ref[0]), relative(ours[1], ref[1])
        values = dict(losses=ours, cpu_losses=ref, first_rel=first, trained_rel=trained)
        if ctx.device.type == "cuda":  # what train.py gets by default: TF32 convolutions
            values["tf32_first_rel"] = relative(train_losses(cfg, ctx.device, [batch], drop_path=False)[0][0], ref[0])
        checks.append(check(f"fp32 {key}: the CPU's losses", first <= PARITY_RTOL and trained <= PARITY_TRAINED_RTOL,
                            f"relative differences {first:.3g}, {trained:.3g} (bounds {PARITY_RTOL}, "
                            f"{PARITY_TRAINED_RTOL})", **values))
    return checks


def authors_run(cfg, device):
    """A train.Run of the authors' networks for preset o (gasmono's authors_mode; Monodepth2's PoseNet, as theirs)."""
    train.seed_everything(cfg.seed)
    nets = {"depth": gasmono.build_depth_net(cfg.depth_net, authors_mode=True),
            "align": gasmono.AlignNet(authors_mode=True), "pose": gasmono.PoseNet()}
    nets = {key: net.to(device) for key, net in nets.items()}
    optimizer = torch.optim.AdamW(train.optimizer_groups(nets, cfg), weight_decay=cfg.weight_decay, fused=True)
    return train.Run(nets, nets, optimizer, scaler=train.grad_scaler(cfg, device))


def speed_section(ctx):
    """Seconds per step (train_batch of preset o, ISD's 2 iterations) of our networks and the authors', in every
    precision the device runs, alternated (gasmono.alternated_times) after a first step that gives the peak memory."""
    speed, cuda = ctx.profile.speed, ctx.device.type == "cuda"
    batch = train_speed.random_batch(speed["batch_size"], speed["height"], speed["width"], 2,
                                     torch.Generator().manual_seed(BATCH_SEED))
    batch = {k: v.to(ctx.device) if torch.is_tensor(v) else v for k, v in batch.items()}  # cached on the device
    checks, cases = [], []
    for precision, kind in ((p, k) for p in PRECISIONS for k in ("ours", "authors")):
        if unsupported(precision, ctx.device):
            checks.append(check(f"{precision} {kind}", None, unsupported(precision, ctx.device)))
            continue
        cfg = step_config(ctx, "o", precision, fields=speed)
        before = torch.cuda.memory_allocated(ctx.device) if cuda else 0
        if cuda:
            torch.cuda.reset_peak_memory_stats(ctx.device)
        run = authors_run(cfg, ctx.device) if kind == "authors" else train.build_run(cfg, train.FULL, ctx.device, 1)
        losses = train_losses(cfg, ctx.device, [batch], run)[0]
        peak = {"peak_gib": (torch.cuda.max_memory_allocated(ctx.device) - before) / 2 ** 30} if cuda else {}
        step = lambda c=cfg, r=run, l=losses: l.extend(train_losses(c, ctx.device, [batch], r)[0])  # noqa: E731
        cases.append((precision, kind, step, losses, peak))
    times = gasmono.alternated_times([case[2] for case in cases], ctx.profile.repeats, ctx.device)
    seconds = {case[:2]: wall for case, (wall, _) in zip(cases, times)}
    for (precision, kind, _, losses, peak), (wall, _) in zip(cases, times):
        ratio = {"s_over_authors": wall / seconds[(precision, "authors")]} if kind == "ours" else {}
        checks.append(check(f"{precision} {kind}", all(map(math.isfinite, losses)), "a loss was not finite",
                            steps_per_s=1 / wall, s_per_step=wall, **speed, **peak, **ratio))
    return checks


def ddp_losses(ctx, device, wrap):
    """Two train_batch calls' losses of preset o on fixed random batches, wrapped in DDP as train.build_run does."""
    cfg = step_config(ctx, "o", device=device)
    run = train.build_run(cfg, train.FULL, device, 1)
    if wrap:
        run.called = {key: DistributedDataParallel(net, device_ids=[device] if device.type == "cuda" else None)
                      for key, net in run.nets.items()}
    gen = torch.Generator().manual_seed(BATCH_SEED)
    batches = [train_speed.random_batch(cfg.batch_size, cfg.height, cfg.width, 2, gen) for _ in range(2)]
    return train_losses(cfg, device, batches, run)[0]


def ddp_worker(args):
    """The process torchrun starts: joins the group (train.init_distributed joins none in one process), steps."""
    device = torch.device("cuda", int(os.environ["LOCAL_RANK"])) if args.device == "cuda" else CPU
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    try:
        train.write_json(args.ddp_worker, dict(losses=ddp_losses(make_context(args, ""), device, wrap=True),
                                               backend=dist.get_backend()))
    finally:
        dist.destroy_process_group()
    return 0


def ddp_section(ctx):
    """torchrun's DDP steps (ddp_worker) against the same steps without DDP here, before and after one update."""
    path, start, backend = os.path.join(ctx.work_dir, "ddp.json"), time.time(), dict(cuda="nccl").get(
        ctx.device.type, "gloo")
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "1", "-m",
               "benchmarks.gpu_check", "--ddp_worker", path, "--device", ctx.device.type, "--out", ctx.out,
               "--threads", str(ctx.threads)] + (["--quick"] if ctx.profile is QUICK else [])
    done = subprocess.run(command, cwd=provenance.REPO, capture_output=True, text=True, timeout=DDP_TIMEOUT_S,
                          env=dict(os.environ, OMP_NUM_THREADS=str(ctx.threads or torch.get_num_threads())))
    if done.returncode:
        errors = [line for line in done.stderr.splitlines() if "Error: " in line] or done.stderr.splitlines()[-1:]
        return [check("torchrun --nproc_per_node 1", False, f"exit code {done.returncode}: {errors[:1]}")]
    worker, reference = train.read_json(path), ddp_losses(ctx, ctx.device, wrap=False)
    first, trained = (relative(worker["losses"][k], reference[k]) for k in (0, 1))
    return [check(f"torchrun --nproc_per_node 1: two DDP steps on {backend}", worker["backend"] == backend,
                  f"backend {worker['backend']}", seconds=time.time() - start, **worker),
            check("the same steps without DDP", first <= PARITY_RTOL and trained <= PARITY_TRAINED_RTOL,
                  f"losses differ by {first:.3g}, {trained:.3g}", losses=reference, first_rel=first,
                  trained_rel=trained)]


def main_job_section(ctx):
    """`python train.py` at the CPU setting on the device: its validation AbsRel against the untrained network's,
    and the last checkpoint's disparity on the CPU against the device's (TF32 off)."""
    flags = dict(data="synthetic", data_path=ctx.data_dir, preset="o", log_dir=ctx.work_dir, model_name="main_job",
                 device=ctx.device.type, quiet=True) | ({"threads": ctx.threads} if ctx.threads else {})
    start = time.time()
    cfg = train.parse_config([word for key, value in (flags | ctx.profile.main_job).items()
                              for word in ([f"--{key}"] if value is True else [f"--{key}", str(value)])])
    metrics = train.train(cfg)
    run_dir = os.path.join(cfg.log_dir, cfg.model_name)
    records = train.read_log(os.path.join(run_dir, "log.jsonl"))
    curve = [r["val"]["abs_rel"] for r in records if r["type"] == "epoch"]
    untrained = train.evaluate(train.untrained_depth_net(cfg, ctx.device), train.eval_samples(cfg, "val"), cfg,
                               ctx.device)[0]["abs_rel"]
    values = dict(val_abs_rel=curve, untrained=untrained, final_over_untrained=curve[-1] / untrained,
                  batches=records[-1]["step"], wall_s=time.time() - start, test_abs_rel=metrics["abs_rel"],
                  test_over_constant=metrics["abs_rel"] / metrics["baselines"]["constant"]["abs_rel"])
    fell, name = curve[-1] <= (1 - LEARN_MIN_FALL) * untrained, "validation AbsRel falls"
    checks = [check(name, fell, f"{curve[-1]:.4f} is not {LEARN_MIN_FALL:.0%} below the untrained network's "
                    f"{untrained:.4f}", **values) if ctx.profile.learns else
              check(name, None, f"--quick trains too few batches to judge learning (fell: {fell})", **values)]
    weights = dataclasses.replace(cfg, load_weights_folder=train.last_checkpoint(os.path.join(run_dir, "models")))
    image = train.network_input(next(iter(train.eval_samples(cfg, "val", required=True))).image, cfg)
    with strict_fp32(), torch.no_grad():
        disparity = [train.predict_disparity(train.load_depth_net(weights, device), image.to(device)).cpu()
                     for device in (ctx.device, CPU)]
    difference = (disparity[0] - disparity[1]).abs().max().item()
    return checks + [check(f"the {ctx.device.type} checkpoint on the CPU: the same depth", difference <=
                           PREDICTION_ATOL, f"disparities differ by {difference:.3g}", disparity_difference=difference)]


SECTIONS = {"data": data_section, "parity": parity_section, "speed": speed_section, "ddp": ddp_section,
            "main job": main_job_section}  # in the order run: the longest last


def run_section(name, ctx):
    """One section, timed -> its report entry; an error fails it in one line."""
    start = time.time()
    print(f"gpu_check: {name} ...", flush=True)
    try:
        checks = SECTIONS[name](ctx)
    except Exception as error:  # the other sections still run
        checks = [check(name, False, f"{type(error).__name__}: {train.one_line(error)}")]
    for c in checks:
        print(f"  {c['status']:7s} {c['name']}" + (f": {c['reason']}" if c["reason"] else "") + "  " + ", ".join(
            f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in c["values"].items()), flush=True)
    statuses = {c["status"] for c in checks}
    return {"name": name, "status": "fail" if "fail" in statuses else "skipped" if statuses == {"skipped"} else "pass",
            "seconds": time.time() - start, "checks": checks}


def make_context(args, work_dir):
    """What the sections read: the device, the sizes, the rooms (reused by a rerun), a folder for the runs."""
    return argparse.Namespace(device=torch.device(args.device), profile=QUICK if args.quick else FULL, out=args.out,
                              data_dir=os.path.join(args.out, "data_quick" if args.quick else "data"),
                              work_dir=work_dir, threads=args.threads)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda", choices=("cuda", "cpu"), help="the device checked")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, the same code (--device cpu: the dry run)")
    parser.add_argument("--out", default=os.path.join("runs", "gpu_check"), help="the report's and rooms' folder")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: PyTorch's default)")
    parser.add_argument("--ddp_worker", help=argparse.SUPPRESS)  # the process torchrun starts: its result file
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.ddp_worker:
        return ddp_worker(args)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("gpu_check: error: no CUDA device is visible; the dry run is --device cpu --quick")
    os.makedirs(args.out, exist_ok=True)
    env = dict(device=args.device, torch=torch.__version__, python=platform.python_version(), cpus=train.usable_cpus(),
               load_average=os.getloadavg()[0], gpu=torch.cuda.get_device_name() if args.device == "cuda" else None)
    report = {"command": provenance.command_line("gpu_check", argv), "environment": env, "sections": []}
    start = time.time()
    with tempfile.TemporaryDirectory(prefix=".work_", dir=args.out) as work_dir:
        ctx = make_context(args, work_dir)
        for name in SECTIONS:
            report["sections"].append(run_section(name, ctx))
            report |= dict(wall_s=time.time() - start, passed=all(s["status"] != "fail" for s in report["sections"]))
            rounded = json.loads(json.dumps(report), parse_float=lambda text: float(f"{float(text):.6g}"))
            poses.atomic_write_text(os.path.join(args.out, REPORT), json.dumps(rounded, indent=2) + "\n")
    print(f"gpu_check: {'PASS' if report['passed'] else 'FAIL'} in {report['wall_s']:.0f} s: {args.out}/{REPORT}")
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
