"""The ablation of Table 1 (Zhao et al., "GasMono", ICCV 2023) on synthetic rooms, as one command.

Implements, from the paper:
  * Table 1 -- every row a..o (train.PRESETS) trained from scratch under one budget (the same number of
    batches, seed, data and image size), evaluated on held-out synthetic scenes with per-image median
    scaling (train.evaluate -> losses.evaluate_depths), reported in the paper's columns: scale_std (the
    std of the median-scaling ratio over the test images, losses.scale_statistics), AbsRel, SqRel, RMSE,
    RMSE log, delta < 1.25^k; beside it the paper's NYUv2 numbers (`PAPER_TABLE1`) and a check of the
    paper's claims of Sec. 4.2 against ours (`PAPER_CLAIMS`);
  * Sec. 4.1 -- the COLMAP coarse poses (poses.py, run by train.prepare_data) and the exclusion of the
    sequences COLMAP cannot register (train.training_set drops their items for the coarse-pose rows).

Budget: `--steps` batches per row. Row h is row a (the paper lists Monodepth2 twice): trained once.
ISD rows take n = isd_iters optimiser steps per batch (Algorithm 1), on the same batches.

Usage, from the repository root (the package form lets the script import the modules):
    python -m benchmarks.ablation                                    # writes benchmarks/ablation_results.md
    python -m benchmarks.ablation --steps 2000 --presets a c g i o   # a larger budget, some rows
    python -m benchmarks.ablation --device cuda --threads 0          # on a GPU machine
Two references join the table: the untrained ResNet-18 and MPViT networks (0 steps).
The tutorial notebooks use `ensure_dataset`, `make_config`, `train_steps`, `evaluate_run`, `predict_depth`,
`untrained_run` and the table functions from here.
"""
import argparse
import dataclasses
import os
import sys
import time

import numpy as np
import torch

try:
    import data
    import poses
    import train
except ModuleNotFoundError as error:  # `python benchmarks/ablation.py` puts benchmarks/, not the repo, on the path
    raise SystemExit(f"benchmarks/ablation.py: cannot import the modules ({error}); run it from the repository "
                     f"root as `python -m benchmarks.ablation`") from error

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository root (for default paths)
RESULTS_FILE = os.path.join(REPO, "benchmarks", "ablation_results.md")
RENDER_FILE = "render.json"  # the settings a dataset folder was rendered with (ours), checked on reuse
ROWS = tuple("abcdefghijklmno")  # Table 1 rows
SAME_AS = {"h": "a"}  # Table 1 repeats Monodepth2 as row h: one training serves both rows
REFERENCES = {"init-R": ("a", "untrained ResNet-18 depth net (0 steps)"),  # what no training gives, per encoder
              "init-M": ("i", "untrained MPViT depth net (0 steps)")}
METRICS = ("scale_std", "abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")  # Table 1 columns
LOWER_IS_BETTER = {"scale_std", "abs_rel", "sq_rel", "rmse", "rmse_log"}
TIE = 0.02  # ours: two rows within 2% (relative) are a tie; at 50 batches rows move only that much from their init
HEADERS = ("scale_std", "AbsRel", "SqRel", "RMSE", "RMSE log", "d1", "d2", "d3")

# The default budget: what the committed benchmarks/ablation_results.md was run with.
DEFAULT_RENDER = dict(scenes=12, frames=30, height=128, width=160, seed=0, test_scenes=4)  # data.write_synthetic_dataset
DEFAULT_TRAIN = dict(height=64, width=96, batch_size=4, seed=0)  # network input; train.Config fields
DEFAULT_STEPS = 50
# The tutorial notebooks' quick setting (CI): 5 training rooms (COLMAP excludes the first, almost textureless
# one) and 2 held-out rooms, rendered once into runs/tutorial/data and shared by notebooks 02-09.
TUTORIAL_RENDER = dict(scenes=7, frames=20, height=128, width=160, seed=0, test_scenes=2)

# Table 1 of the paper (NYUv2, 654 test images): scale_std, AbsRel, SqRel, RMSE, RMSE log, d1, d2, d3;
# None where the paper prints "-" or "*".
PAPER_TABLE1 = {
    "a": (0.259, 0.167, 0.137, 0.603, 0.208, 0.754, 0.944, 0.985),
    "b": (0.597, 0.298, 0.521, 1.079, 0.346, 0.534, 0.808, 0.925),
    "c": (0.215, 0.160, 0.131, 0.584, 0.203, 0.771, 0.945, 0.985),
    "d": (None, 0.311, 0.460, 0.999, 0.369, 0.511, 0.779, 0.904),
    "e": (0.237, 0.183, 0.169, 0.661, 0.231, 0.718, 0.920, 0.978),
    "f": (0.501, 0.255, 0.326, 0.888, 0.309, 0.583, 0.845, 0.946),
    "g": (0.240, 0.159, 0.132, 0.590, 0.203, 0.775, 0.945, 0.986),
    "h": (None, 0.167, 0.137, 0.603, 0.208, 0.754, 0.944, 0.985),
    "i": (None, 0.145, 0.109, 0.546, 0.186, 0.804, 0.959, 0.991),
    "j": (None, 0.311, 0.460, 0.999, 0.369, 0.511, 0.779, 0.904),
    "k": (None, 0.124, 0.090, 0.490, 0.165, 0.850, 0.968, 0.991),
    "l": (None, 0.114, 0.085, 0.469, 0.155, 0.867, 0.972, 0.992),
    "m": (None, 0.137, 0.100, 0.523, 0.177, 0.821, 0.964, 0.991),
    "n": (None, 0.122, 0.091, 0.486, 0.162, 0.857, 0.969, 0.991),
    "o": (None, 0.113, 0.083, 0.459, 0.153, 0.871, 0.973, 0.992),
}
PAPER_DETAILS = {  # Table 1's "Details" column
    "a": "T(R_NN, t_NN) -- Monodepth2", "b": "T‡(R_CP, t_CP)", "c": "T(R_CP, t_NN)", "d": "T‡(R_NN, t_CP)",
    "e": "T(R_CP, t_CP * s_NN)", "f": "T‡(R_CP, t_CP + Δt_NN)", "g": "T(R_CP, t_CP * s_NN + Δt_NN)",
    "h": "Monodepth2", "i": "+ MPViT", "j": "+ MPViT + CP", "k": "+ MPViT + CP + Optim_t",
    "l": "+ MPViT + CP + Optim_t + Optim_R", "m": "+ MPViT + ISD", "n": "+ MPViT + CP + Optim_t + ISD",
    "o": "+ MPViT + CP + Optim_t + Optim_R + ISD",
}
# The comparisons Sec. 4.2 draws from Table 1: (better row, worse row, metric, what the paper concludes).
PAPER_CLAIMS = (
    ("a", "b", "abs_rel", "raw COLMAP poses (b) train worse than a PoseNet (a)"),
    ("c", "a", "abs_rel", "COLMAP rotation with PoseNet translation (c) beats the baseline (a)"),
    ("c", "d", "abs_rel", "t_CP is the culprit: R_NN + t_CP (d) is far worse than R_CP + t_NN (c)"),
    ("e", "b", "scale_std", "AlignNet's scale (e) reduces the scale spread of raw t_CP (b)"),
    ("e", "b", "abs_rel", "... and improves depth"),
    ("g", "f", "abs_rel", "a shift alone (f) fails; scale and shift (g) work"),
    ("g", "a", "abs_rel", "Eq. 2 (g) is the best of the upper part, above the baseline (a)"),
    ("i", "h", "abs_rel", "MPViT (i) beats the ResNet-18 encoder (h)"),
    ("k", "i", "abs_rel", "coarse poses with Optim_t (k) beat PoseNet poses (i)"),
    ("k", "j", "abs_rel", "Optim_t (k) repairs raw coarse poses (j)"),
    ("l", "k", "abs_rel", "Optim_R (l) adds to Optim_t (k)"),
    ("m", "i", "abs_rel", "ISD (m) improves MPViT (i)"),
    ("n", "k", "abs_rel", "ISD (n) improves MPViT + CP + Optim_t (k)"),
    ("o", "l", "abs_rel", "ISD (o) improves the full pose pipeline (l)"),
)


# ---------------------------------------------------------------------------
# Data, training and evaluation (glue over train.py's public functions)
# ---------------------------------------------------------------------------

def ensure_dataset(root, scenes, frames, height, width, seed, test_scenes=None):
    """Render the synthetic dataset into `root` unless it is there with the same settings -> root.
    A folder rendered with other settings is an error (delete it or choose another folder)."""
    settings = dict(scenes=scenes, frames=frames, height=height, width=width, seed=seed, test_scenes=test_scenes)
    saved = train.read_json(os.path.join(root, RENDER_FILE))
    if saved is not None and saved != settings:
        raise ValueError(f"{root} was rendered with {saved}, not {settings}; delete {root} or use another folder")
    if saved is None:
        data.write_synthetic_dataset(root, **settings)  # refuses a non-empty folder
        train.write_json(os.path.join(root, RENDER_FILE), settings)
    return root


def make_config(preset, data_path, log_dir, **fields):
    """train.Config of one Table 1 row on the synthetic dataset at `data_path` (no loader workers)."""
    return train.make_config(dict(data="synthetic", data_path=data_path, preset=preset, log_dir=log_dir,
                                  num_workers=0, **fields))


class Records(list):
    """The step records train.run_epoch writes to its log, kept in memory."""

    def write(self, **record):
        self.append(record)


def train_steps(cfg, steps):
    """`steps` batches of train.run_epoch (train_batch, Algorithm 1 inside, and its non-finite guard), over
    as many epochs as the data needs, the learning rate decayed per epoch as train.train does, without
    progress bar; device and torch threads from cfg. COLMAP runs first where coarse poses are missing.
    Returns (train.Run, the logged terms of the last iteration of every batch). Raises train.NonFiniteLoss
    after cfg.max_nonfinite non-finite losses in a row."""
    cfg = dataclasses.replace(cfg, max_steps=steps)
    preset = train.PRESETS[cfg.preset]
    device = train.init_distributed(cfg)[2]
    train.prepare_data(cfg, preset)
    dataset = train.training_set(cfg, preset)
    run = train.build_run(cfg, preset, device, 1)
    records = Records()
    while not train.budget_spent(run, cfg):
        train.run_epoch(run, train.train_loader(dataset, cfg, run.epoch, 0, 1), preset, cfg, device, records, 0,
                        progress=False)
        run.epoch += 1
    last = {r["step"]: r for r in records}  # the last iteration of each batch
    return run, list(last.values())


def evaluate_run(run, cfg, split="test"):
    """Median-scaled metrics of the run's depth network on a split (default: the held-out test scenes)."""
    device = next(run.nets["depth"].parameters()).device
    return train.evaluate(run.nets["depth"], train.eval_samples(cfg, split, required=True), cfg, device)[0]


def predict_depth(depth_net, sample, cfg):
    """Depth of a data.TestSample as the evaluation scores it (train.predict_sample, train.score): (H0,W0)
    metres median-scaled to the GT and capped, as a NumPy array, and the sample's metrics."""
    prediction = train.predict_sample(depth_net, sample, cfg, next(depth_net.parameters()).device)
    metrics = train.score([(prediction.gt, prediction.depth)], cfg)
    protocol = train.eval_protocol(cfg)
    return (prediction.depth * metrics["median"]).clamp(protocol.min_depth, protocol.max_depth).cpu().numpy(), metrics


def untrained_run(cfg):
    """A train.Run of freshly initialised networks, seeded as every trained row starts: the 0-step reference."""
    return train.build_run(cfg, train.PRESETS[cfg.preset], train.init_distributed(cfg)[2], 1)


def ablation_row(preset, steps, data_path, log_dir, train_fields):
    """Train and evaluate one row -> result dict (metrics, seconds, final loss; diverged rows without metrics)."""
    cfg = make_config(preset, data_path, log_dir, **train_fields)
    start = time.time()
    try:
        run, records = train_steps(cfg, steps)
    except train.NonFiniteLoss as error:
        return {"preset": preset, "details": PAPER_DETAILS[preset], "diverged": str(error),
                "seconds": time.time() - start}
    metrics = evaluate_run(run, cfg)
    return {"preset": preset, "details": PAPER_DETAILS[preset], "depth_net": cfg.depth_net,
            "seconds": time.time() - start, "steps": run.step,
            "final_loss": float(np.mean([r["loss"] for r in records[-10:]])),
            "align_scale": records[-1]["align_scale"], **metrics}


def reference_rows(data_path, log_dir, train_fields):
    """REFERENCES: the untrained depth networks evaluated like the rows -> {name: result}."""
    results = {}
    for name, (preset, details) in REFERENCES.items():
        cfg = make_config(preset, data_path, log_dir, **train_fields)
        results[name] = {"preset": preset, "details": details, "depth_net": cfg.depth_net, "seconds": 0.0,
                         "steps": 0, **evaluate_run(untrained_run(cfg), cfg)}
    return results


def run_ablation(presets, steps, data_path, log_dir, train_fields, verbose=True):
    """Every row of `presets` under the same budget -> {row: result}; rows in SAME_AS reuse their twin.
    COLMAP runs first (where poses are missing), so that no row's time includes it."""
    if any(train.PRESETS[p].uses_coarse for p in presets):
        train.prepare_data(make_config("o", data_path, log_dir, **train_fields), train.FULL)
    results = {}
    for preset in presets:
        twin = SAME_AS.get(preset)
        if twin in results:
            results[preset] = {**results[twin], "preset": preset, "details": PAPER_DETAILS[preset],
                               "same_as": twin}
            continue
        results[preset] = ablation_row(preset, steps, data_path, log_dir, train_fields)
        if verbose:
            r = results[preset]
            print(f"row {preset}: " + (f"diverged ({r['diverged']})" if "diverged" in r else
                  f"AbsRel {r['abs_rel']:.4f}, d1 {r['a1']:.4f}, scale_std {r['scale_std']:.4f}") +
                  f", {r['seconds']:.0f} s", flush=True)
    return results


# ---------------------------------------------------------------------------
# Tables in the paper's format
# ---------------------------------------------------------------------------

def number(value):
    return "-" if value is None else f"{value:.3f}"


def results_table(results):
    """Markdown table of our rows in Table 1's columns, plus training seconds, the mean loss of the last 10
    batches and AlignNet's mean scale s on the last batch (1 where unused)."""
    lines = ["| row | details | " + " | ".join(HEADERS) + " | seconds | final loss | AlignNet s |",
             "|---|---|" + "---:|" * (len(HEADERS) + 3)]
    for row, r in results.items():
        details = r["details"] + (f" (= row {r['same_as']})" if "same_as" in r else "")
        if "diverged" in r:
            cells = ["diverged"] + [""] * (len(HEADERS) - 1)
        else:
            cells = [number(r[m]) for m in METRICS]
        seconds = "(shared)" if "same_as" in r else f"{r['seconds']:.0f}"
        label = f"({row})" if row in PAPER_TABLE1 else row
        extra = [f"{r[k]:.4f}" if k in r else "" for k in ("final_loss", "align_scale")]
        lines.append(f"| {label} | {details} | " + " | ".join(cells + [seconds] + extra) + " |")
    return "\n".join(lines)


def paper_table(rows=ROWS):
    """The paper's Table 1 (NYUv2) as markdown, same columns."""
    lines = ["| row | details | " + " | ".join(HEADERS) + " |", "|---|---|" + "---:|" * len(HEADERS)]
    lines += [f"| ({row}) | {PAPER_DETAILS[row]} | " + " | ".join(number(v) for v in PAPER_TABLE1[row]) + " |"
              for row in rows]
    return "\n".join(lines)


def paper_value(row, metric):
    return PAPER_TABLE1[row][METRICS.index(metric)]


def verdict(ours_better, ours_worse, metric):
    """'yes' / 'no' / 'tie': do our numbers agree that `better` beats `worse` on `metric` (TIE: too close)?"""
    if abs(ours_better - ours_worse) < TIE * max(abs(ours_better), abs(ours_worse)):
        return "tie"
    sign = 1 if metric in LOWER_IS_BETTER else -1
    return "yes" if sign * (ours_better - ours_worse) < 0 else "no"


def claims_table(results):
    """Each comparison of PAPER_CLAIMS: the paper's numbers, ours, and whether ours agree."""
    lines = [f"| claim (paper, Sec. 4.2) | metric | paper | here | agrees (tie: within {TIE:.0%}) |",
             "|---|---|---|---|---|"]
    for better, worse, metric, text in PAPER_CLAIMS:
        if better not in results or worse not in results:
            continue
        ours = [results[r].get(metric) for r in (better, worse)]
        paper = f"{better} {number(paper_value(better, metric))} vs {worse} {number(paper_value(worse, metric))}"
        if None in ours:
            lines.append(f"| {text} | {metric} | {paper} | a row diverged | - |")
            continue
        lines.append(f"| {text} | {metric} | {paper} | {better} {ours[0]:.3f} vs {worse} {ours[1]:.3f} | "
                     f"{verdict(*ours, metric)} |")
    return "\n".join(lines)


def write_results(path, results, references, command, wall_seconds, settings):
    """benchmarks/ablation_results.md: settings, our table (with the untrained references), the claims check,
    the paper's table."""
    text = "\n\n".join([
        "# Table 1 ablation on synthetic rooms",
        f"Generated by `{command}` in {wall_seconds / 60:.1f} min wall time (all rows, data and COLMAP "
        f"included) on {settings['device']}, {settings['threads']} torch thread(s).",
        "Settings: " + ", ".join(f"{k}={v}" for k, v in settings["render"].items()) + " (rendered scenes); "
        + ", ".join(f"{k}={v}" for k, v in settings["train"].items()) + f"; {settings['steps']} batches per row "
        "from scratch (no ImageNet weights); MPViT rows use train.py's synthetic default "
        f"({settings['mpvit']}). Evaluation: the held-out test scenes, per-image median scaling, depth capped "
        "to [0.1, 10] m; scale_std = std(ratio / median ratio) over the test images.",
        "## Ours (synthetic, held-out scenes)", results_table({**references, **results}),
        "## The paper's claims, checked on our numbers", claims_table(results),
        "## The paper's Table 1 (NYUv2), for orientation", paper_table(tuple(results)),
    ]) + "\n"
    poses.atomic_write_text(path, text)


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------

def parse_args(argv=None):
    parser = argparse.ArgumentParser(description="GasMono Table 1 ablation on synthetic rooms "
                                                 "(run from the repo root: python -m benchmarks.ablation)")
    parser.add_argument("--steps", type=int, default=DEFAULT_STEPS, help="batches per row")
    parser.add_argument("--presets", nargs="+", default=list(ROWS), choices=ROWS, help="Table 1 rows")
    for name, value in DEFAULT_RENDER.items():
        parser.add_argument(f"--render_{name}", type=int, default=value, help=f"data: {name} (default {value})")
    for name, value in DEFAULT_TRAIN.items():
        parser.add_argument(f"--{name}", type=int, default=value, help=f"training: {name} (default {value})")
    parser.add_argument("--data_path", default=os.path.join(REPO, "runs", "ablation", "data"))
    parser.add_argument("--log_dir", default=os.path.join(REPO, "runs", "ablation"))
    parser.add_argument("--out", default=RESULTS_FILE, help="the markdown results file")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--threads", type=int, default=train.DATASET_OVERRIDES["synthetic"]["threads"],
                        help="torch CPU threads (train.py's synthetic default)")
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error("--steps must be at least 1")
    return args


def main(argv=None):
    args = parse_args(argv)
    start = time.time()
    render = {name: getattr(args, f"render_{name}") for name in DEFAULT_RENDER}
    train_fields = {name: getattr(args, name) for name in DEFAULT_TRAIN}
    train_fields.update(device=args.device, threads=args.threads)
    try:
        ensure_dataset(args.data_path, **render)
        references = reference_rows(args.data_path, args.log_dir, train_fields)
        results = run_ablation(args.presets, args.steps, args.data_path, args.log_dir, train_fields)
    except (train.ConfigError, FileNotFoundError, ValueError) as error:
        print(f"benchmarks/ablation.py: error: {error}", file=sys.stderr)
        return 1
    command = "python -m benchmarks.ablation " + " ".join(sys.argv[1:] if argv is None else argv)
    device = train.init_distributed(make_config("a", args.data_path, args.log_dir, **train_fields))[2]
    settings = {"render": render, "train": train_fields, "steps": args.steps, "device": str(device),
                "threads": torch.get_num_threads(), "mpvit": train.DATASET_OVERRIDES["synthetic"]["mpvit"]}
    write_results(args.out, results, references, command.strip(), time.time() - start, settings)
    os.makedirs(args.log_dir, exist_ok=True)
    train.write_json(os.path.join(args.log_dir, "ablation_results.json"), {**references, **results})
    print(f"wrote {args.out} ({(time.time() - start) / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
