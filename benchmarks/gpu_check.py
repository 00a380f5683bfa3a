"""The first-GPU check: one command that proves train.py's CUDA path in under 8 minutes on one GPU.

Every section is timed and reported pass / fail / skipped (with its reason) in <out>/gpu_check.json and
<out>/gpu_check.md; the command exits 1 when a check fails. In the order run:
  * data -- synthetic rooms rendered into --data_dir (in parallel processes) and registered by COLMAP
    (train.prepare_data, on the CPU cores), reused by a rerun;
  * parity -- presets a, b, g and o in fp32 (train.train_batch) on the device give the CPU's loss before any update
    (PARITY_RTOL) and after one AdamW update (PARITY_TRAINED_RTOL), TF32 and stochastic depth off; bf16 and fp16 steps
    give finite losses; fp16's GradScaler skips an overflowing step (weights untouched, scale backed off) and the
    next step trains;
  * speed -- steps per second of preset o at the paper's setting (batch 12, 256x320, MPViT-small) in fp32, bf16 and
    fp16, beside the authors' networks (gasmono's authors_mode=True) in the same process and precision, alternated;
    each case's peak GPU memory;
  * ddp -- `torchrun --nproc_per_node 1` (NCCL on CUDA, gloo on the CPU) trains two steps of preset o with
    DistributedDataParallel; the same steps without it give the same losses and weight updates (DDP_UPDATE_RTOL);
  * loading -- with --num_workers 4 and pin_memory (as train passes them on CUDA) the loader keeps up: seconds per
    step with the loader beside seconds per step on a cached batch (LOADER_MAX_SLOWDOWN);
  * training -- the main job (train.parse_config + train.train, as `python train.py`) at the CPU setting and at the
    paper's setting learns: validation AbsRel falls LEARN_MIN_FALL below the untrained network's; --resume restores
    the CPU-setting run's next-to-last checkpoint bit-exactly and trains its last epoch as the uninterrupted run did
    (bit-exactly where the device's backward is deterministic); the device's checkpoint loads and trains on the CPU,
    and a CPU checkpoint loads and trains on the device.
A time guard (SIGALRM at --budget_s) stops the section that runs over; the sections after it are
"skipped: time guard". --quick runs the same code at tiny sizes: `--device cpu --quick` is the dry run.

Run from the repository root:  python -m benchmarks.gpu_check [--out runs/gpu_check]    # one GPU, <= 8 min
                               python -m benchmarks.gpu_check --device cpu --quick       # dry run, < 3 min
                               python -m benchmarks.gpu_check --sections ddp             # rerun one section
"""
import argparse
import contextlib
import dataclasses
import json
import math
import multiprocessing
import os
import platform
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import default_collate

import data
import gasmono
import poses
import train
from benchmarks import train_speed

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REPORT_NAME = "gpu_check"  # <out>/gpu_check.json and <out>/gpu_check.md
RENDER_FILE = "render.json"  # the settings --data_dir was rendered with, checked on reuse
BUDGET_S = {False: 480, True: 180}  # ours: the full check <= 8 min on one GPU, the --quick dry run < 3 min
CPU = torch.device("cpu")
PARITY_PRESETS = ("a", "b", "g", "o")  # Monodepth2, raw coarse poses, Eq. 2, the full method
CHECKED_PRECISIONS = ("fp32", "bf16", "fp16")
# ours: the loss before any update differs between devices by the order of fp32 sums only. Measured on the CPU, where
# 2 threads instead of 1 or channels_last change the kernels' order: up to 2.5e-6 relative (preset o, 64x96, batch 4);
# 1e-4 leaves 40x for cuDNN's algorithms and catches a step that computes anything else
PARITY_RTOL = 1e-4
# ours: the loss after one AdamW update, where a gradient near 0 may take the other sign on the other device: up to
# 6.8e-6 relative in the same CPU measurement (1.4e-5 after two updates, 2e-4 after three: the gap grows ~5x per update,
# so only one is compared); 1e-3 catches an update that differs (one AdamW step moves the loss by ~1e-1 relative)
PARITY_TRAINED_RTOL = 1e-3
# ours: |w_ddp - w| / |w - w_0| over all weights after the DDP steps, the difference of the updates relative to their
# size; 0 on the CPU (gloo), CUDA's atomics change the last bits of some gradients, and AdamW magnifies that only where
# a gradient is near 0; updates that differ (a DDP that trains otherwise) give ~1
DDP_UPDATE_RTOL = 1e-2
DDP_STEPS = 2  # ours: two steps compared with and without DDP
BATCH_SEED = 0  # the fixed batches: data order, augmentation and random images the same on every device
# Loss scales that overflow the backward genuinely: fp16's largest value is 65504 < 2^16, so at 2^64 every gradient
# above 2^-48 is inf (per-pixel gradients of a mean over ~1e5 pixels are ~1e-5); fp32 (the CPU dry run, where train
# gives a disabled scaler) tops at ~2^128, and 2^127 times a loss below 1 is still finite but its backward overflows
# (measured on the dry run's batch: the step was skipped)
OVERFLOW_LOG2 = {"fp16": 64, "fp32": 127}
RECOVERY_SCALE = 2.0 ** 8  # ours: the scale after the overflow, at which no gradient below 256 overflows fp16
# ours: the CPU setting's main job fell from the untrained network's test AbsRel 0.237 to 0.188 (-21%) in 282 steps
# (benchmarks/cpu_setting_runs/b8-lr1e-3-cos-full_seed0.json); a 5% fall separates learning from an untrained net
LEARN_MIN_FALL = 0.05
PREDICTION_ATOL = 1e-4  # ours: sigmoid disparities in [0, 1] of one checkpoint on two devices, TF32 off
LOADER_WORKERS = 4  # ours: --num_workers 4
LOADER_MAX_SLOWDOWN = 1.10  # ours: waiting for data may add at most 10% to a step
COLMAP_THREADS = 2  # ours: threads per COLMAP process; the check runs usable CPUs / 2 sequences in parallel
DDP_TIMEOUT_S = 240  # ours: torchrun's start, NCCL's rendezvous and two steps take well under a minute
BYTES_PER_GIB = 1024 ** 3


@dataclasses.dataclass(frozen=True)
class Profile:
    """The sizes of one run of the check."""
    render: dict  # data.write_synthetic_dataset arguments
    step: dict  # Config fields of the parity, precision, scaler and DDP steps
    cpu_setting: dict  # train.py flags of the CPU-setting main job, over --data synthetic's CPU setting
    paper: dict  # train.py flags of the paper-setting main job and of the loader check, over PAPER_SETTING
    speed: dict  # Config fields of the speed cases
    speed_repeats: int  # timed steps per speed case (median), after two warm-up steps
    loader_steps: int  # timed steps with the loader and on the cached batch, after one warm-up step
    learns: bool  # whether the main jobs train long enough to judge learning


# The paper's setting (Sec. 4.1, Config's defaults) of every field the CPU setting changes, with 4 loader workers
PAPER_SETTING = {key: getattr(train.Config, key) for key in train.CPU_SETTING} | dict(num_workers=LOADER_WORKERS)
FULL = Profile(
    # 40 training rooms of 10 items (the CPU setting's 120 rooms take ~75 s to render and COLMAP); 4 val, 4 test rooms
    render=dict(scenes=48, frames=12, height=128, width=192, seed=0, test_scenes=4, val_scenes=4),
    step=dict(height=64, width=96, batch_size=4, mpvit="mpvit_small"),  # the CPU setting's size, the paper's MPViT
    cpu_setting=dict(num_epochs=6),  # ~50 batches of 8 per epoch: ~300 steps, the last 4 epochs with ISD
    # ~33 batches of 12 per epoch. The CPU setting's search at the paper's 1e-4 (benchmarks/cpu_setting_results.md,
    # b8-lr1e-4-exp) was still near the untrained level after 94 batches and ~1% under the constant after 188
    paper=dict(max_steps=240),
    speed=dict(batch_size=12, height=256, width=320, mpvit="mpvit_small"),  # the paper's (Sec. 4.1)
    speed_repeats=10, loader_steps=20, learns=True)
QUICK = Profile(
    render=dict(scenes=4, frames=6, height=128, width=192, seed=0, test_scenes=1, val_scenes=1),
    step=dict(height=64, width=64, batch_size=2, mpvit="mpvit_tiny"),
    cpu_setting=dict(height=64, width=64, batch_size=2, num_epochs=2, isd_start_epoch=1),
    paper=dict(height=64, width=64, batch_size=2, max_steps=2),
    speed=dict(batch_size=2, height=64, width=64, mpvit="mpvit_small"),
    speed_repeats=2, loader_steps=2, learns=False)


@dataclasses.dataclass
class Context:
    """What every section needs: the device, the sizes, the folders and the deadline."""
    device: torch.device
    profile: Profile
    quick: bool
    data_dir: str
    work_dir: str  # runs and checkpoints of this check, removed at the end
    threads: int  # torch CPU threads (0: PyTorch's default)
    budget_s: int  # the time guard's
    deadline: float  # time.time() at which the time guard fires

    @property
    def runs_dir(self):
        return os.path.join(self.work_dir, "runs")

    def seconds_left(self):
        return max(1, int(self.deadline - time.time()))


class TimeGuard(BaseException):
    """The budget is spent (SIGALRM). A BaseException, so that no `except Exception` on the way swallows it."""


# ---------------------------------------------------------------------------
# Checks and the report
# ---------------------------------------------------------------------------

def check(name, ok, reason="", **values):
    """One check's record: pass or fail, why (on a fail), and the numbers it measured."""
    return {"name": name, "status": "pass" if ok else "fail", "reason": reason, "values": values}


def skip(name, reason, **values):
    """A check that cannot run here, with the reason (and whatever it measured anyway)."""
    return {"name": name, "status": "skipped", "reason": reason, "values": values}


def guarded(name, fn, *args):
    """fn(*args) -> its check(s) as a list; an exception becomes a failed check naming it in one line."""
    try:
        result = fn(*args)
    except Exception as error:  # a section goes on after one broken check; TimeGuard is not an Exception
        return [check(name, False, f"{type(error).__name__}: {train.one_line(error)}")]
    return result if isinstance(result, list) else [result]


def section_status(checks):
    """fail if any check failed, skipped if every one was skipped, else pass."""
    statuses = {c["status"] for c in checks}
    return "fail" if "fail" in statuses else "skipped" if statuses == {"skipped"} else "pass"


def run_section(name, ctx):
    """One section, timed -> its report entry; the time guard fails it."""
    start = time.time()
    print(f"gpu_check: {name} ...", flush=True)
    try:
        checks = SECTIONS[name](ctx)
    except TimeGuard:
        checks = [check("time guard", False, f"stopped at the budget of {ctx.budget_s} s")]
    except Exception as error:
        checks = [check(name, False, f"{type(error).__name__}: {train.one_line(error)}")]
    entry = {"name": name, "status": section_status(checks), "seconds": time.time() - start, "checks": checks}
    for c in checks:
        print(f"  {c['status']:7s} {c['name']}" + (f": {c['reason']}" if c["reason"] else "") + "  "
              + format_values(c["values"]), flush=True)
    return entry


def json_value(value):
    """Report values as JSON: floats rounded to 6 significant digits, non-finite ones as strings."""
    if isinstance(value, float):
        return float(f"{value:.6g}") if math.isfinite(value) else str(value)
    if isinstance(value, (list, tuple)):
        return [json_value(v) for v in value]
    if isinstance(value, dict):
        return {k: json_value(v) for k, v in value.items()}
    return value


def format_value(value):
    """A float to 4 significant digits, a list of them in brackets, anything else as str."""
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(map(format_value, value)) + "]"
    return str(value)


def format_values(values):
    """`name=1.23e-05, other=[0.15, 0.14]` for the console and the markdown table."""
    return ", ".join(f"{k}={format_value(v)}" for k, v in values.items())


def environment(ctx):
    """The software and hardware the numbers come from."""
    env = {"device": str(ctx.device), "torch": torch.__version__, "python": platform.python_version(),
           "cpus": train.usable_cpus(), "torch_threads": torch.get_num_threads(), "quick": ctx.quick,
           "load_average": list(os.getloadavg()), "cudnn_allow_tf32": torch.backends.cudnn.allow_tf32,
           "matmul_allow_tf32": torch.backends.cuda.matmul.allow_tf32}
    if ctx.device.type == "cuda":
        env |= {"gpu": torch.cuda.get_device_name(ctx.device), "cuda": torch.version.cuda,
                "cudnn": torch.backends.cudnn.version()}
    return env


def write_report(out, report):
    """<out>/gpu_check.json and <out>/gpu_check.md, atomically."""
    poses.atomic_write_text(os.path.join(out, f"{REPORT_NAME}.json"), json.dumps(json_value(report), indent=2) + "\n")
    poses.atomic_write_text(os.path.join(out, f"{REPORT_NAME}.md"), markdown(report))


def markdown(report):
    """The report as markdown: the verdict, one row per section, then every check with its numbers."""
    env = report["environment"]
    lines = [f"# GPU check: {'PASS' if report['passed'] else 'FAIL'}", "",
             f"`{report['command']}` on {env.get('gpu', env['device'])}, torch {env['torch']}"
             + (f", CUDA {env['cuda']}" if "cuda" in env else "") + f", {env['cpus']} CPUs; "
             f"{report['wall_s']:.0f} s of a {report['budget_s']} s budget (load average at the start "
             f"{env['load_average'][0]:.2f}).", "", "| section | status | seconds |", "|---|---|---:|"]
    lines += [f"| {s['name']} | {s['status']} | {s['seconds']:.1f} |" for s in report["sections"]]
    for s in report["sections"]:
        lines += ["", f"## {s['name']}: {s['status']}", "", "| check | status | note | numbers |", "|---|---|---|---|"]
        lines += [f"| {c['name']} | {c['status']} | {c['reason']} | {format_values(c['values'])} |"
                  for c in s["checks"]]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------
# Shared helpers: configurations, batches, steps, weights
# ---------------------------------------------------------------------------

def unsupported(precision, device):
    """Why `precision` cannot train on `device`, or None when it can (train.validate's and resolve_precision's
    rules, and the GPU's own)."""
    if precision == "fp16" and device.type != "cuda":
        return "fp16 needs CUDA (train.validate refuses it on the CPU: its GradScaler is CUDA's)"
    if precision == "bf16" and device.type == "cpu" and not train.native_bf16(train.cpu_flags()):
        return "this CPU has no native bf16 (train.resolve_precision refuses it: emulated, ~17x slower than fp32)"
    if precision == "bf16" and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        return "this GPU has no bf16"
    return None


def step_config(ctx, preset, precision="fp32", device=None, fields=None):
    """Config of a single-step check on the check's dataset: --data synthetic's CPU setting, ISD's 2 iterations
    from the first step, no loader workers, the profile's sizes (or `fields`)."""
    return train.make_config(dict(data="synthetic", data_path=ctx.data_dir, preset=preset, precision=precision,
                                  device=(device or ctx.device).type, isd_start_epoch=0, num_workers=0,
                                  **(ctx.profile.step if fields is None else fields)))


def fixed_batch(cfg):
    """cfg.batch_size training items of the full method's set (coarse poses included), drawn with BATCH_SEED."""
    train.seed_everything(BATCH_SEED)
    dataset = train.training_set(cfg, train.FULL)
    return default_collate([dataset[i % len(dataset)] for i in range(cfg.batch_size)])


def on_device(batch, device):
    """A batch with every tensor on `device` (a cached batch: train.make_pairs' copies are then no-ops)."""
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}


def synchronize(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def without_drop_path(nets):
    """Stochastic depth off (its DropPath modules in eval mode): its masks come from each device's own random
    stream, which differ between the CPU and CUDA."""
    for net in nets.values():
        for module in net.modules():
            if isinstance(module, gasmono.DropPath):
                module.eval()


def train_losses(cfg, device, batches, drop_path=True, scaler=None, run=None):
    """The loss of every optimiser step of train.train_batch over `batches` (nan for a skipped non-finite one),
    from a fresh train.build_run unless `run` is given -> (losses, run)."""
    preset = train.PRESETS[cfg.preset]
    run = run or train.build_run(cfg, preset, device, 1)
    if not drop_path:
        without_drop_path(run.nets)
    losses = []
    for batch in batches:
        history = train.train_batch(run.called, run.optimizer, preset, batch, cfg, 0, device,
                                    scaler or run.scaler).history
        losses += [terms["loss"] if terms else math.nan for terms in history]
    return losses, run


def relative(a, b):
    """|a - b| / |b| (inf when either is not finite)."""
    return abs(a - b) / max(abs(b), 1e-30) if math.isfinite(a) and math.isfinite(b) else math.inf


def weights(nets, buffers=True):
    """{net.name: CPU copy} of every parameter (and buffer: BatchNorm's statistics), for comparisons."""
    return {f"{name}.{key}": value.detach().cpu().clone() for name, net in nets.items()
            for key, value in (net.state_dict() if buffers else dict(net.named_parameters())).items()}


def max_difference(a, b):
    """Largest |a - b| over the floating-point tensors of two `weights` dicts (inf when their keys differ)."""
    if a.keys() != b.keys():
        return math.inf
    return max(((a[k].double() - b[k].double()).abs().max().item() for k in a if a[k].is_floating_point()),
               default=0.0)


@contextlib.contextmanager
def strict_fp32():
    """fp32 without TF32 for the comparisons across devices: cuDNN convolutions default to TF32 on Ampere and later
    GPUs (torch.backends.cudnn.allow_tf32), ~1e-3 relative; restored after."""
    saved = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = saved


# ---------------------------------------------------------------------------
# data: render and COLMAP
# ---------------------------------------------------------------------------

def render_scene(job):
    """One room of data.write_synthetic_dataset, in a worker process."""
    root, index, render = job
    sequence = data.render_sequence([render["seed"], index], render["frames"], render["height"], render["width"])
    data.write_sequence(Path(root) / f"scene_{index:03d}", sequence)


def render_dataset(root, render):
    """data.write_synthetic_dataset's rooms and splits, rendered by one process per CPU into a temporary folder
    renamed when complete; a folder rendered before with the same settings is reused -> whether it rendered."""
    saved = train.read_json(os.path.join(root, RENDER_FILE))
    if saved == render:
        return False
    if os.path.exists(root) and os.listdir(root):
        raise train.ConfigError(f"--data_dir {root} holds no dataset rendered by this check with {render} "
                                f"({RENDER_FILE}); delete it or pass another --data_dir")
    tmp = f"{os.path.normpath(root)}.tmp_{os.getpid()}"
    try:
        with multiprocessing.Pool(min(train.usable_cpus(), render["scenes"])) as pool:
            pool.map(render_scene, [(tmp, i, render) for i in range(render["scenes"])])
        names = [f"scene_{i:03d}" for i in range(render["scenes"])]
        data.write_splits(tmp, data.make_splits(names, render["frames"], render["test_scenes"], render["val_scenes"]))
        train.write_json(os.path.join(tmp, RENDER_FILE), render)
    except BaseException:  # the time guard too: no half dataset is left
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if os.path.isdir(root):
        os.rmdir(root)  # empty, checked above
    os.rename(tmp, root)
    return True


def colmap_workers():
    return max(1, train.usable_cpus() // COLMAP_THREADS)


def data_section(ctx):
    """Render the rooms and register the training ones with COLMAP (both cached in --data_dir)."""
    start = time.time()
    rendered = render_dataset(ctx.data_dir, ctx.profile.render)
    render_s = time.time() - start
    cfg = step_config(ctx, "o", fields=dict(colmap_workers=colmap_workers()))
    train.prepare_data(cfg, train.FULL)
    scenes = sorted({scene for scene, _, _ in data.read_split(os.path.join(ctx.data_dir, "train_files.txt"))})
    registered = sum(bool((poses.read_summary(poses.scene_output_dir(ctx.data_dir, s)) or {}).get("registered"))
                     for s in scenes)
    values = dict(rooms=ctx.profile.render["scenes"], training_rooms=len(scenes), registered=registered,
                  render_s=render_s, colmap_s=time.time() - start - render_s, reused=not rendered)
    return [check("rendered and registered", registered > 0, "" if registered else "COLMAP registered no room",
                  **values)]


# ---------------------------------------------------------------------------
# parity: fp32 on the device against the CPU, bf16 and fp16 finite, fp16's GradScaler
# ---------------------------------------------------------------------------

def parity_batches(cfg, batch):
    """The batches that give two losses, before any update and after one: one batch of an ISD preset (its two
    iterations, Algorithm 1), two of the others."""
    return [batch] * (1 if train.isd_schedule(cfg, train.PRESETS[cfg.preset], 0)[0] >= 2 else 2)


def fp32_parity(ctx, key, batch):
    """Preset `key` in fp32 on the device and on the CPU: the same loss before any update and after one."""
    cfg = step_config(ctx, key)
    with strict_fp32():
        ours, _ = train_losses(cfg, ctx.device, parity_batches(cfg, batch), drop_path=False)
        ref, _ = train_losses(step_config(ctx, key, device=CPU), CPU, parity_batches(cfg, batch), drop_path=False)
    first, trained = relative(ours[0], ref[0]), relative(ours[1], ref[1])
    values = dict(losses=ours, cpu_losses=ref, first_rel=first, trained_rel=trained, bound=PARITY_RTOL,
                  trained_bound=PARITY_TRAINED_RTOL)
    if ctx.device.type == "cuda":  # what train.py gets by default: TF32 convolutions
        values["tf32_first_rel"] = relative(train_losses(cfg, ctx.device, [batch], drop_path=False)[0][0], ref[0])
    ok = first <= PARITY_RTOL and trained <= PARITY_TRAINED_RTOL
    note = "" if ctx.device.type != "cpu" else "the device is the CPU: a rerun (determinism)"
    return check(f"fp32 {key}: the CPU's losses", ok, note if ok else
                 f"relative differences {first:.3g} (bound {PARITY_RTOL}), {trained:.3g} (bound {PARITY_TRAINED_RTOL})",
                 **values)


def low_precision_finite(ctx, key, precision, batch, fp32_loss):
    """Two steps of preset `key` under `precision` autocast on the device: every loss finite."""
    name = f"{precision} {key}: finite losses"
    reason = unsupported(precision, ctx.device)
    if reason:
        return skip(name, reason)
    losses, run = train_losses(step_config(ctx, key, precision), ctx.device, [batch] * 2)
    finite = all(map(math.isfinite, losses)) and all(torch.isfinite(t).all() for t in weights(run.nets).values())
    return check(name, finite, "" if finite else "a loss or weight is not finite", losses=losses,
                 first_rel_to_fp32=relative(losses[0], fp32_loss))


def scaler_recovers(ctx, batch):
    """fp16's GradScaler (train.grad_scaler) at a loss scale that overflows the backward: the step is skipped (weights
    bit-identical, scale backed off to RECOVERY_SCALE), and the next step trains with finite weights."""
    precision = "fp16" if unsupported("fp16", ctx.device) is None else "fp32"
    cfg = step_config(ctx, "a", precision)
    run = train.build_run(cfg, train.PRESETS["a"], ctx.device, 1)
    scaler = run.scaler if run.scaler.is_enabled() else torch.amp.GradScaler(ctx.device.type, enabled=True)
    normal, overflow = scaler.state_dict(), 2.0 ** OVERFLOW_LOG2[precision]
    scaler.load_state_dict(normal | dict(scale=overflow, backoff_factor=RECOVERY_SCALE / overflow))
    before = weights(run.nets, buffers=False)  # BatchNorm's statistics move in any forward pass
    train_losses(cfg, ctx.device, [batch], scaler=scaler, run=run)
    skipped, backed_off = max_difference(before, weights(run.nets, buffers=False)) == 0, scaler.get_scale()
    scaler.load_state_dict(normal | dict(scale=scaler.get_scale()))  # train's backoff and growth again
    losses, _ = train_losses(cfg, ctx.device, [batch], scaler=scaler, run=run)
    after = weights(run.nets, buffers=False)
    trained = max_difference(before, after) > 0 and all(torch.isfinite(t).all() for t in after.values())
    ok = skipped and backed_off == RECOVERY_SCALE and trained and math.isfinite(losses[0])
    name = f"{precision} GradScaler: skips an overflowing step and recovers"
    values = dict(overflow_scale=overflow, scale_after=backed_off, next_loss=losses[0],
                  enabled_by_train=run.scaler.is_enabled())
    if not ok:
        return check(name, False, f"skipped={skipped}, scale {backed_off:g}, next step trained={trained}", **values)
    if precision != "fp16":
        return skip(name, "fp16 needs CUDA; on the CPU an enabled fp32 GradScaler ran the same skip and recovery "
                          "(passed)", **values)
    return check(name, True, **values)


def parity_section(ctx):
    """fp32 parity, bf16 and fp16 finiteness of presets a, b, g and o on one fixed batch, then the GradScaler."""
    batch = fixed_batch(step_config(ctx, "o"))
    checks = []
    for key in PARITY_PRESETS:
        fp32 = guarded(f"fp32 {key}", fp32_parity, ctx, key, batch)
        checks += fp32
        first = fp32[0]["values"].get("losses", [math.nan])[0]
        for precision in CHECKED_PRECISIONS[1:]:
            checks += guarded(f"{precision} {key}", low_precision_finite, ctx, key, precision, batch, first)
    return checks + guarded("GradScaler", scaler_recovers, ctx, batch)


# ---------------------------------------------------------------------------
# training: the main job learns, resumes, and its checkpoints cross devices
# ---------------------------------------------------------------------------

@dataclasses.dataclass
class MainJob:
    """One main-job run of the check."""
    name: str
    fields: dict  # train.py flags over --data synthetic's defaults
    cfg: train.Config
    seconds: float  # wall time of train.train: data checks, training, validation, checkpoints, test evaluation

    @property
    def run_dir(self):
        return os.path.join(self.cfg.log_dir, self.cfg.model_name)

    def checkpoints(self):
        return train.checkpoints(os.path.join(self.run_dir, "models"))


def train_flags(fields):
    """`python train.py` flags that set these Config fields: `--key value`, a bare `--key` for True."""
    return [word for key, value in fields.items()
            for word in ([f"--{key}"] if value is True else [f"--{key}", str(value)])]


def job_argv(ctx, model_name, fields):
    """`python train.py` flags of a main-job run on the check's dataset: --data synthetic (whose defaults are the
    CPU setting), preset o, `fields` over them."""
    flags = dict(data="synthetic", data_path=ctx.data_dir, preset="o", log_dir=ctx.runs_dir, model_name=model_name,
                 device=ctx.device.type, colmap_workers=colmap_workers(), quiet=True) \
        | ({"threads": ctx.threads} if ctx.threads else {}) | fields
    return train_flags(flags)


def run_main_job(ctx, name, fields, resume=False):
    """train.parse_config + train.train of the flags, as `python train.py` runs them -> MainJob."""
    start = time.time()
    cfg = train.parse_config(job_argv(ctx, name, fields) + (["--resume"] if resume else []))
    train.train(cfg)
    return MainJob(name, fields, cfg, time.time() - start)


def val_abs_rel(net, cfg, device):
    return train.evaluate(net, train.eval_samples(cfg, "val", required=True), cfg, device)[0]["abs_rel"]


def learning_check(ctx, job, label):
    """The run's validation AbsRel after its last epoch against the untrained network's (and the constant's)."""
    records = train.read_log(os.path.join(job.run_dir, "log.jsonl"))
    curve = [r["val"]["abs_rel"] for r in records if r["type"] == "epoch"]
    steps = max(r["step"] for r in records if r["type"] == "step") + 1
    untrained = val_abs_rel(train.untrained_depth_net(job.cfg, ctx.device), job.cfg, ctx.device)
    constant = val_abs_rel(train.ConstantDisparity(), job.cfg, ctx.device)
    metrics = train.read_json(os.path.join(job.run_dir, "metrics.json"))
    values = dict(val_abs_rel=curve, untrained=untrained, constant=constant, final_over_untrained=curve[-1] / untrained,
                  final_over_constant=curve[-1] / constant, min_fall=LEARN_MIN_FALL, batches=steps, wall_s=job.seconds,
                  test_abs_rel=metrics["abs_rel"], test_over_constant=metrics["abs_rel"]
                  / metrics["baselines"]["constant"]["abs_rel"])
    name = f"{label}: validation AbsRel falls"
    fell = curve[-1] <= (1 - LEARN_MIN_FALL) * untrained
    if not ctx.profile.learns:
        return skip(name, f"--quick trains {steps} batches, too few to judge learning (fell: {fell})", **values)
    return check(name, fell, "" if fell else f"{curve[-1]:.4f} is not {LEARN_MIN_FALL:.0%} below the untrained "
                                             f"network's {untrained:.4f}", **values)


def copy_run_before_last_epoch(job, name):
    """A copy of the run folder as it was when its last epoch began (the last checkpoint left out) -> its path."""
    last = max(job.checkpoints())
    copy = os.path.join(job.cfg.log_dir, name)
    shutil.copytree(job.run_dir, copy, ignore=lambda folder, names: [f"{train.CHECKPOINT_PREFIX}{last}"]
                    if os.path.basename(folder) == "models" else [])
    return copy


def same_values(loaded, saved):
    """Whether every entry of `loaded` (tensors anywhere, or numbers) equals `saved`'s bit for bit."""
    return loaded.keys() <= saved.keys() and all(
        torch.equal(torch.as_tensor(v).cpu(), torch.as_tensor(saved[k]).cpu()) for k, v in loaded.items())


def optimizer_on(run):
    """Whether every AdamW moment lies on its parameter's device ("step" follows PyTorch's own policy)."""
    return all(v.device == p.device for p, state in run.optimizer.state.items()
               for k, v in state.items() if k != "step")


def restore_check(ctx, job):
    """train.load_checkpoint of the next-to-last checkpoint on the device: weights, AdamW state (on the device) and
    random states (CPU, and CUDA's when saved) as the files hold them, bit for bit."""
    folder = job.checkpoints()[max(job.checkpoints()) - 1]
    run = train.build_run(job.cfg, train.PRESETS[job.cfg.preset], ctx.device, 1)
    train.load_checkpoint(run, folder)
    read = {name: gasmono.read_checkpoint(os.path.join(folder, f"{name}.pth"))
            for name in (*train.checkpoint_modules(run.nets), "adam", "train_state")}
    nets = all(same_values(module.state_dict(), read[name])
               for name, module in train.checkpoint_modules(run.nets).items())
    saved_state = read["adam"]["state"]
    optimizer = all(same_values(state, saved_state[i]) for i, state in run.optimizer.state_dict()["state"].items())
    rng = read["train_state"]["rng"]
    rngs = torch.equal(torch.get_rng_state(), rng["torch"]) and ("cuda" not in rng or torch.equal(
        torch.cuda.get_rng_state(), rng["cuda"]))
    ok = nets and optimizer and optimizer_on(run) and rngs
    return check("--resume restores a checkpoint bit-exactly", ok, "" if ok else
                 f"weights {nets}, AdamW state {optimizer} (on the device: {optimizer_on(run)}), random states {rngs}",
                 checkpoint=os.path.basename(folder), epoch=run.epoch, step=run.step,
                 cuda_rng_saved="cuda" in rng)


def checkpoint_weights(folder):
    """{file.key: tensor} of every network file of a checkpoint folder."""
    files = [name for name in gasmono.FOLDER_NAMES if os.path.isfile(os.path.join(folder, f"{name}.pth"))]
    return {f"{name}.{key}": value for name in files
            for key, value in gasmono.read_checkpoint(os.path.join(folder, f"{name}.pth")).items()
            if torch.is_tensor(value)}


def epoch_losses(job, epoch):
    """The logged loss of every optimiser step of one epoch of a run."""
    return [r["loss"] for r in train.read_log(os.path.join(job.run_dir, "log.jsonl"))
            if r["type"] == "step" and r["epoch"] == epoch]


def resumed_copy(ctx, job, suffix):
    """--resume of a copy of the run as it was before its last epoch -> the resumed MainJob."""
    name = f"{job.name}_{suffix}"
    copy_run_before_last_epoch(job, name)
    return run_main_job(ctx, name, job.fields, resume=True)


def resume_check(ctx, job):
    """--resume before the last epoch trains that epoch to the uninterrupted run's losses and weights, bit-exactly.
    Where they differ, a second resumed run tells a resume bug (the two resumed runs agree: the device is
    deterministic) from a device whose backward is not (they differ too); there the first resumed loss, a forward
    pass of the restored state, must still match within PARITY_RTOL (cuDNN may pick another algorithm)."""
    last = max(job.checkpoints())
    resumed = resumed_copy(ctx, job, "resumed")
    final = checkpoint_weights(resumed.checkpoints()[last])
    difference = max_difference(checkpoint_weights(job.checkpoints()[last]), final)
    ours, theirs = epoch_losses(resumed, last), epoch_losses(job, last)
    first = relative(ours[0], theirs[0]) if ours and theirs else math.inf
    values = dict(epoch=last, max_weight_difference=difference, first_loss_rel=first, steps=len(ours),
                  wall_s=resumed.seconds)
    name = "--resume trains the last epoch as the uninterrupted run"
    if difference == 0 and ours == theirs:
        return check(name, True, **values)
    again = resumed_copy(ctx, job, "resumed_again")
    values["rerun_weight_difference"] = noise = max_difference(final, checkpoint_weights(again.checkpoints()[last]))
    if noise == 0:
        return check(name, False, f"two resumed runs agree but differ from the uninterrupted one by {difference:.3g}: "
                                  "--resume changes the training", **values)
    if first > PARITY_RTOL:
        return check(name, False, f"the first resumed loss differs by {first:.3g} (bound {PARITY_RTOL}): the restored "
                                  "state is not the saved one", **values)
    return skip(name, f"not bit-reproducible on {ctx.device.type}: two resumed runs from one checkpoint differ by "
                      f"{noise:.3g} (backward kernels with atomic adds: ReflectionPad2d in the decoder and SSIM, "
                      f"grid_sample, bilinear upsampling); the first resumed loss matched ({first:.3g})", **values)


def first_val_image(cfg):
    """The first validation image at the network size, (1,3,H,W)."""
    return train.network_input(next(iter(train.eval_samples(cfg, "val", required=True))).image, cfg)


@torch.no_grad()
def disparity(cfg, folder, device, image):
    """Scale-0 disparity of a weights folder's depth net (train.load_depth_net) on `device`, back on the CPU."""
    net = train.load_depth_net(dataclasses.replace(cfg, load_weights_folder=folder), device)
    return train.predict_disparity(net, image.to(device)).cpu()


def depth_difference(cfg, folder, device, image):
    """Largest |disparity on the device - on the CPU| of one weights folder, TF32 off."""
    with strict_fp32():
        return (disparity(cfg, folder, device, image) - disparity(cfg, folder, CPU, image)).abs().max().item()


def device_checkpoint_on_cpu(ctx, job, batch=None):
    """The run's last checkpoint on the CPU: the same depth as on the device; with `batch`, --resume's full state
    (weights, AdamW, random states) also loads into a CPU run and trains a step -> (check, the CPU run or None)."""
    folder = job.checkpoints()[max(job.checkpoints())]
    cpu_cfg = dataclasses.replace(job.cfg, device="cpu")
    difference = depth_difference(job.cfg, folder, ctx.device, first_val_image(job.cfg))
    run, losses = None, []
    if batch is not None:
        run = train.build_run(cpu_cfg, train.PRESETS[job.cfg.preset], CPU, 1)
        train.load_checkpoint(run, folder)
        losses, _ = train_losses(cpu_cfg, CPU, [batch], run=run)
    ok = difference <= PREDICTION_ATOL and all(map(math.isfinite, losses))
    return check(f"{job.name}: the {ctx.device.type} checkpoint loads on the CPU", ok, "" if ok else
                 f"disparities differ by {difference:.3g} (bound {PREDICTION_ATOL}) or a CPU step was not finite",
                 disparity_difference=difference, bound=PREDICTION_ATOL, cpu_losses=losses), run


def cpu_checkpoint_on_device(ctx, job, cpu_run, batch):
    """A checkpoint saved by a CPU run (train.save_checkpoint) loads on the device: the same weights bit for bit, the
    AdamW state on the device, a finite training step there, the same depth as on the CPU."""
    cpu_cfg = dataclasses.replace(job.cfg, device="cpu")
    folder = os.path.join(ctx.work_dir, "cpu_checkpoint", f"{train.CHECKPOINT_PREFIX}0")
    train.save_checkpoint(folder, cpu_run, cpu_cfg)
    run = train.build_run(job.cfg, train.PRESETS[job.cfg.preset], ctx.device, 1)
    train.load_checkpoint(run, folder)
    same, placed = max_difference(weights(cpu_run.nets), weights(run.nets)) == 0, optimizer_on(run)
    losses, _ = train_losses(job.cfg, ctx.device, [batch], run=run)
    difference = depth_difference(job.cfg, folder, ctx.device, first_val_image(job.cfg))
    ok = same and placed and all(map(math.isfinite, losses)) and difference <= PREDICTION_ATOL
    return check(f"{job.name}: a CPU checkpoint loads on the {ctx.device.type}", ok, "" if ok else
                 f"weights equal {same}, AdamW on the device {placed}, disparities differ by {difference:.3g}",
                 losses=losses, disparity_difference=difference)


def checkpoint_checks(ctx, job):
    """Both directions: the device checkpoint on the CPU (full state), then a CPU checkpoint on the device."""
    batch = fixed_batch(job.cfg)
    to_cpu, cpu_run = device_checkpoint_on_cpu(ctx, job, batch)
    return [to_cpu] + guarded("CPU checkpoint on the device", cpu_checkpoint_on_device, ctx, job, cpu_run, batch)


def main_job_checks(ctx, label, name, fields, follow_ups):
    """Run one main job, judge its learning, then each follow_up(ctx, job) -> checks; a failed run is one check."""
    try:
        job = run_main_job(ctx, name, fields)
    except Exception as error:
        return [check(f"{label}: the main job runs", False, f"{type(error).__name__}: {train.one_line(error)}")]
    checks = guarded(f"{label}: learning", learning_check, ctx, job, label)
    for follow_up in follow_ups:
        checks += guarded(f"{label}: {follow_up.__name__}", follow_up, ctx, job)
    return checks


def depth_on_cpu(ctx, job):
    return device_checkpoint_on_cpu(ctx, job)[0]


def training_section(ctx):
    """The main job at the CPU setting (resume and checkpoints checked on it), then at the paper's setting."""
    return main_job_checks(ctx, "CPU setting", "cpu_setting", ctx.profile.cpu_setting,
                           (restore_check, resume_check, checkpoint_checks)) \
        + main_job_checks(ctx, "paper setting", "paper", PAPER_SETTING | ctx.profile.paper, (depth_on_cpu,))


# ---------------------------------------------------------------------------
# speed: preset o at the paper's setting, ours beside the authors' networks, per precision
# ---------------------------------------------------------------------------

def authors_run(cfg, device):
    """A train.Run of the authors' networks for preset o: gasmono's authors_mode depth net (MPViT on raw [0,1]
    images, their decoder's 8x disparities) and AlignNet (their head and initialisation), Monodepth2's PoseNet (as
    theirs), under the same AdamW and scaler as train.build_run."""
    train.seed_everything(cfg.seed)
    nets = {"depth": gasmono.build_depth_net(cfg.depth_net, authors_mode=True),
            "align": gasmono.AlignNet(authors_mode=True), "pose": gasmono.PoseNet()}
    nets = {key: net.to(device) for key, net in nets.items()}
    optimizer = torch.optim.AdamW(train.optimizer_groups(nets, cfg), weight_decay=cfg.weight_decay, fused=True)
    return train.Run(nets, nets, optimizer, scaler=train.grad_scaler(cfg, device))


def speed_case(ctx, precision, kind, batch):
    """One case's step function (a train_batch of the cached batch), its losses so far, and its peak memory in GiB
    (its own: weights, AdamW state and one step's activations; None on the CPU), measured over a first step."""
    cfg = step_config(ctx, "o", precision, fields=ctx.profile.speed)
    cuda = ctx.device.type == "cuda"
    before = torch.cuda.memory_allocated(ctx.device) if cuda else 0
    if cuda:
        torch.cuda.reset_peak_memory_stats(ctx.device)
    run = authors_run(cfg, ctx.device) if kind == "authors" else train.build_run(cfg, train.FULL, ctx.device, 1)
    losses = []

    def step():
        losses.extend(train_losses(cfg, ctx.device, [batch], run=run)[0])

    step()
    synchronize(ctx.device)
    peak = (torch.cuda.max_memory_allocated(ctx.device) - before) / BYTES_PER_GIB if cuda else None
    return step, losses, peak


def speed_section(ctx):
    """Steps per second (one step: train_batch of preset o, ISD's 2 iterations) of our networks and the authors',
    every precision the device runs, alternated (gasmono.alternated_times) after two warm-up steps each."""
    speed = ctx.profile.speed
    gen = torch.Generator().manual_seed(BATCH_SEED)
    batch = train_speed.random_batch(speed["batch_size"], speed["height"], speed["width"], 2, gen)  # 2 sources
    batch = on_device(batch, ctx.device)
    checks, cases = [], []
    for precision in CHECKED_PRECISIONS:
        reason = unsupported(precision, ctx.device)
        for kind in ("ours", "authors"):
            if reason:
                checks.append(skip(f"{precision} {kind}", reason))
            else:
                cases.append((precision, kind, *speed_case(ctx, precision, kind, batch)))
    times = gasmono.alternated_times([case[2] for case in cases], ctx.profile.speed_repeats, ctx.device)
    seconds = {(precision, kind): wall for (precision, kind, *_), (wall, _) in zip(cases, times)}
    for (precision, kind, _, losses, peak), (wall, _) in zip(cases, times):
        values = dict(steps_per_s=1 / wall, s_per_step=wall, iterations_per_step=len(losses) // (
            ctx.profile.speed_repeats + 2), **speed) | ({} if peak is None else {"peak_gib": peak})
        if kind == "ours":
            values["s_over_authors"] = wall / seconds[(precision, "authors")]
        finite = all(map(math.isfinite, losses))
        checks.append(check(f"{precision} {kind}", finite, "" if finite else "a loss was not finite", **values))
    if ctx.device.type != "cuda":
        checks.append(skip("peak GPU memory", "no GPU: the CPU has no allocator statistics"))
    return checks


# ---------------------------------------------------------------------------
# ddp: torchrun --nproc_per_node 1 against the same steps without DistributedDataParallel
# ---------------------------------------------------------------------------

def ddp_steps(ctx, device, wrap):
    """DDP_STEPS train_batch calls of preset o on fixed random batches, the networks wrapped in
    DistributedDataParallel when `wrap` (as train.build_run wraps them for several processes) -> result dict."""
    cfg = step_config(ctx, "o", device=device)
    run = train.build_run(cfg, train.FULL, device, 1)
    if wrap:
        run.called = {key: DistributedDataParallel(net, device_ids=[device] if device.type == "cuda" else None)
                      for key, net in run.nets.items()}
    gen = torch.Generator().manual_seed(BATCH_SEED)
    batches = [train_speed.random_batch(cfg.batch_size, cfg.height, cfg.width, len(cfg.frame_ids) - 1, gen)
               for _ in range(DDP_STEPS)]
    initial = weights(run.nets)
    losses, _ = train_losses(cfg, device, batches, run=run)
    return {"losses": losses, "weights": weights(run.nets), "initial": initial,
            "wrapped": type(run.called["depth"]).__name__}


def update_difference(a, b, initial):
    """|a - b| / |b - initial| over every floating-point weight: how much two runs' updates differ, relative to
    their size (inf when the keys differ)."""
    if a.keys() != b.keys() or b.keys() != initial.keys():
        return math.inf
    keys = [k for k in a if a[k].is_floating_point()]
    apart = math.sqrt(sum((a[k].double() - b[k].double()).square().sum().item() for k in keys))
    moved = math.sqrt(sum((b[k].double() - initial[k].double()).square().sum().item() for k in keys))
    return apart / max(moved, 1e-30)


def ddp_worker(args):
    """The process torchrun starts: join the group (NCCL on CUDA, gloo on the CPU), ddp_steps wrapped, the result
    saved to args.ddp_worker. train.init_distributed joins no group with one process (WORLD_SIZE 1): joined here."""
    device = torch.device("cuda", int(os.environ["LOCAL_RANK"])) if args.device == "cuda" else CPU
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    try:
        result = ddp_steps(make_context(args, ""), device, wrap=True)
        result.pop("initial")  # the parent's reference run has the same
        torch.save(result | {"backend": dist.get_backend(), "world": dist.get_world_size()}, args.ddp_worker)
    finally:
        dist.destroy_process_group()
    return 0


def torchrun(ctx, result_path):
    """`torchrun --standalone --nproc_per_node 1 -m benchmarks.gpu_check --ddp_worker ...` -> CompletedProcess."""
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "1", "-m",
               "benchmarks.gpu_check", "--ddp_worker", result_path, "--device", ctx.device.type,
               "--data_dir", ctx.data_dir, "--threads", str(ctx.threads)] + (["--quick"] if ctx.quick else [])
    env = dict(os.environ, OMP_NUM_THREADS=str(ctx.threads or torch.get_num_threads()))
    return subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=min(DDP_TIMEOUT_S, ctx.seconds_left()))


def first_error(stderr):
    """The worker's own error in torchrun's stderr: the first `SomeError: message` line (torchrun's ChildFailedError
    comes after it), else the last line."""
    lines = stderr.strip().splitlines() or ["no output"]
    errors = [line for line in lines if re.match(r"[\w.]*(Error|Exception): ", line)]
    return errors[0] if errors else lines[-1]


def ddp_section(ctx):
    """torchrun's DDP steps (ddp_worker, in a subprocess) against the same steps without DDP in this process."""
    result_path = os.path.join(ctx.work_dir, "ddp_result.pt")
    start = time.time()
    done = torchrun(ctx, result_path)
    seconds = time.time() - start
    if done.returncode:
        return [check("torchrun --nproc_per_node 1", False, f"exit code {done.returncode}: {first_error(done.stderr)}",
                      seconds=seconds)]
    worker = torch.load(result_path, weights_only=True)
    reference = ddp_steps(ctx, ctx.device, wrap=False)
    ran = worker["wrapped"] == "DistributedDataParallel" and all(map(math.isfinite, worker["losses"]))
    checks = [check("torchrun --nproc_per_node 1: two DDP steps", ran, "" if ran else "not wrapped or not finite",
                    backend=worker["backend"], world=worker["world"], losses=worker["losses"], seconds=seconds)]
    nccl = worker["backend"] == "nccl"
    checks.append(check("backend NCCL", nccl, "" if nccl else f"backend {worker['backend']}")
                  if ctx.device.type == "cuda" else
                  skip("backend NCCL", f"NCCL needs CUDA: {worker['backend']} ran the same steps"))
    first = relative(worker["losses"][0], reference["losses"][0])
    trained = relative(worker["losses"][1], reference["losses"][1])  # after one update, as parity (PARITY_TRAINED_RTOL)
    difference = update_difference(worker["weights"], reference["weights"], reference["initial"])
    same = first <= PARITY_RTOL and trained <= PARITY_TRAINED_RTOL and difference <= DDP_UPDATE_RTOL
    checks.append(check("the same steps without DDP", same, "" if same else
                        f"losses differ by {first:.3g}, {trained:.3g} (relative), updates by {difference:.3g}",
                        losses=reference["losses"], first_rel=first, trained_rel=trained, update_difference=difference,
                        update_bound=DDP_UPDATE_RTOL,
                        max_weight_difference=max_difference(worker["weights"], reference["weights"])))
    return checks


# ---------------------------------------------------------------------------
# loading: the loader with 4 workers and pin_memory against a cached batch
# ---------------------------------------------------------------------------

def timed_steps(cfg, run, batches, steps):
    """Seconds per train_batch of `steps` batches drawn from the iterator `batches`, and of that the seconds per
    step spent waiting for the next batch."""
    device = next(run.nets["depth"].parameters()).device
    synchronize(device)
    start, waited = time.perf_counter(), 0.0
    for _ in range(steps):
        ask = time.perf_counter()
        batch = next(batches)
        waited += time.perf_counter() - ask
        train_losses(cfg, device, [batch], run=run)
    synchronize(device)
    return (time.perf_counter() - start) / steps, waited / steps


def loading_section(ctx):
    """The paper setting's loader (train.train_loader, 4 workers, pin_memory as train passes it on CUDA) feeding
    preset o, against the same steps on its first batch cached on the device."""
    cfg = train.parse_config(job_argv(ctx, "loader", PAPER_SETTING | ctx.profile.paper))
    steps, preset = ctx.profile.loader_steps, train.PRESETS[cfg.preset]
    loader = train.train_loader(train.training_set(cfg, preset), cfg, 0, 0, 1, pin_memory=ctx.device.type == "cuda")
    if len(loader) <= steps:
        raise train.ConfigError(f"the loader has {len(loader)} batches; the check times {steps} after a first one")
    batches, run = iter(loader), train.build_run(cfg, preset, ctx.device, 1)
    first = next(batches)
    train_losses(cfg, ctx.device, [first], run=run)  # warm-up
    with_data, waited = timed_steps(cfg, run, batches, steps)
    cached, _ = timed_steps(cfg, run, iter([on_device(first, ctx.device)] * steps), steps)
    values = dict(s_per_step_with_data=with_data, s_per_step_cached=cached, slowdown=with_data / cached,
                  slowdown_bound=LOADER_MAX_SLOWDOWN, wait_s_per_step=waited, num_workers=cfg.num_workers,
                  batch_size=cfg.batch_size, steps=steps)
    name = "the loader keeps the device busy"
    if ctx.device.type != "cuda":
        return [skip(name, "on the CPU the loader's workers share the cores with the step", **values),
                skip("batches in pinned memory", "pin_memory is for copies to a GPU (train passes it on CUDA only)")]
    busy, pinned = with_data <= LOADER_MAX_SLOWDOWN * cached, first["images"].is_pinned()
    return [check(name, busy, "" if busy else f"{with_data / cached:.2f}x the cached batch's step (bound "
                                              f"{LOADER_MAX_SLOWDOWN}x)", **values),
            check("batches in pinned memory", pinned, "" if pinned else "the loader's batches are not pinned")]


# ---------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------

# name -> function(ctx) -> checks, in the order run: the longest last, so that a time guard stop there leaves every
# other section's result
SECTIONS = {"data": data_section, "parity": parity_section, "speed": speed_section, "ddp": ddp_section,
            "loading": loading_section, "training": training_section}
SECTION_NAMES = tuple(SECTIONS)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda", choices=("cuda", "cpu"), help="the device checked (default cuda)")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, the same code (with --device cpu: the dry "
                                                             f"run, budget {BUDGET_S[True]} s)")
    parser.add_argument("--out", default=os.path.join("runs", REPORT_NAME), help="folder of the report "
                        f"{REPORT_NAME}.json and .md (default runs/{REPORT_NAME})")
    parser.add_argument("--data_dir", help="the rendered rooms, reused by a rerun (default <out>/data, with --quick "
                                           "<out>/data_quick)")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: PyTorch's default)")
    parser.add_argument("--budget_s", type=int, help=f"the time guard (default {BUDGET_S[False]} s, --quick "
                                                     f"{BUDGET_S[True]} s)")
    parser.add_argument("--sections", nargs="+", choices=SECTION_NAMES, default=list(SECTION_NAMES),
                        help="run only these (data always runs: the others need it), e.g. to rerun a failed one")
    parser.add_argument("--ddp_worker", help=argparse.SUPPRESS)  # the process torchrun starts: its result file
    return parser.parse_args(argv)


def make_context(args, work_dir):
    budget = args.budget_s or BUDGET_S[args.quick]
    return Context(device=torch.device(args.device), profile=QUICK if args.quick else FULL, quick=args.quick,
                   data_dir=args.data_dir or os.path.join(args.out, "data_quick" if args.quick else "data"),
                   work_dir=work_dir, threads=args.threads, budget_s=budget, deadline=time.time() + budget)


def on_alarm(signum, frame):
    raise TimeGuard()


def time_guard_entry(name):
    """The report entry of a section the time guard left out."""
    print(f"gpu_check: {name} skipped: time guard", flush=True)
    return {"name": name, "status": "skipped", "seconds": 0.0,
            "checks": [skip(name, "time guard: the budget was spent before this section")]}


def run_check(ctx, out, command, sections=SECTION_NAMES):
    """The sections in SECTION_NAMES order (data always) under the time guard, the report rewritten after each ->
    the report."""
    start = time.time()
    report = {"command": command, "budget_s": ctx.budget_s, "environment": environment(ctx), "sections": [],
              "passed": False, "wall_s": 0.0}
    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(max(1, round(ctx.deadline - start)))
    try:
        for name in (n for n in SECTION_NAMES if n in sections or n == "data"):
            report["sections"].append(run_section(name, ctx) if time.time() < ctx.deadline
                                      else time_guard_entry(name))
            report["wall_s"] = time.time() - start
            write_report(out, report)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    report["passed"] = all(s["status"] != "fail" for s in report["sections"])
    report["load_average_end"] = list(os.getloadavg())
    write_report(out, report)
    return report


def main(argv=None):
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.ddp_worker:
        return ddp_worker(args)
    if args.device == "cuda" and not torch.cuda.is_available():
        print("gpu_check: error: no CUDA device is visible; the dry run is --device cpu --quick", file=sys.stderr)
        return 2
    os.makedirs(args.out, exist_ok=True)
    work_dir = tempfile.mkdtemp(prefix=".work_", dir=args.out)  # runs and checkpoints: removed at the end
    try:
        command = " ".join(["python -m benchmarks.gpu_check"] + (argv if argv is not None else sys.argv[1:]))
        report = run_check(make_context(args, work_dir), args.out, command, args.sections)
    finally:
        shutil.rmtree(work_dir, ignore_errors=True)
    print(f"gpu_check: {'PASS' if report['passed'] else 'FAIL'} in {report['wall_s']:.0f} s; report "
          f"{os.path.join(args.out, REPORT_NAME)}.json and .md", flush=True)
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
