"""Table 1 of the paper (Zhao et al., "GasMono", ICCV 2023), measured: every row a-o trained by the main job's code
(`train.train`) at train.CPU_SETTING on its rooms and the committed COLMAP poses, 2 seeds, scored on held-out rooms
beside a constant depth map, the average training room, the untrained network and a supervised yardstick per depth
net (benchmarks/yardstick.py); Sec. 4.2's claims against the seed spread (`PAPER_CLAIMS`); rows in raw units and with
noisy rotations (`SECOND_TABLE`); AlignNet's s per room (`learned_scales`), Optim_R's rotations (`rotation_errors`).
It is also the runner of every benchmark that trains jobs: `run_job` trains and measures one job, `train_jobs` stores
each result with its provenance (benchmarks/provenance.py), and a stale result is marked and retrained.

Numbers: one JSON per (row, seed) in benchmarks/learning_runs/; the tables in benchmarks/learning_results.md, its
.json and plots beside it. From the repository root:
    python -m benchmarks.learning                   # every row of both tables, 2 seeds: hours on 2 CPU cores
    python -m benchmarks.learning --cached_only     # the tables from the committed results, training nothing
    python -m benchmarks.learning --rows e-raw g-raw k l k-rot l-rot --results benchmarks/pose_refinement_results.md
"""
import argparse
import contextlib
import dataclasses
import functools
import json
import multiprocessing
import os
import shutil
import time

import numpy as np
import torch
from matplotlib.figure import Figure

import data
import poses
import train
from benchmarks import provenance, yardstick

REPO = provenance.REPO
RESULTS_FILE = os.path.join(REPO, "benchmarks", "learning_results.md")
# The same bytes on every CPU kind: the main job's renders (train.SYNTHETIC_RENDER: byte-identical on an AVX2 EPYC and
# an AMX Xeon, measured) beside COLMAP's poses registered once and committed (its output differs between CPU kinds)
BENCH_DATA = os.path.join("data", "benchmark")  # from the repository root, where `python -m benchmarks...` runs
COARSE_POSES = os.path.join(REPO, "benchmarks", "benchmark_poses")
STORE = os.path.join(REPO, "benchmarks", "learning_runs")  # one committed JSON per finished (row, seed)
RAW = {"coarse_depth": 0.0}  # COLMAP's raw units, as the paper: every sequence at its own arbitrary scale
NOISE_DEG = 1.0  # --coarse_rotation_noise_deg of the *-rot rows
NOISY = {"coarse_rotation_noise_deg": NOISE_DEG}
ORACLE = {"coarse_scale_oracle": True}  # diagnostic: every room's coarse translations at one scale, from GT poses
YARDSTICK_LR = 1e-4  # chosen on val40 at the CPU setting against 3e-4, 2 seeds, SILog lambda 1 (lr_search_results)
TABLE1 = tuple("abcdefghijklmno")  # the paper's rows, in its order
SAME_AS = {"h": "a"}  # Table 1 lists Monodepth2 twice (rows a and h): one set of runs serves both
ROWS = {  # name: (Table 1 preset, Config fields over the main job's, what the fields change)
    **{name: (name, {}, "") for name in TABLE1 if name not in SAME_AS},
    "b-raw": ("b", RAW, "COLMAP's raw units"), "e-raw": ("e", RAW, "COLMAP's raw units"),
    "g-raw": ("g", RAW, "COLMAP's raw units"),
    "k-rot": ("k", NOISY, f"coarse rotations turned by {NOISE_DEG:g} deg"),
    "l-rot": ("l", NOISY, f"coarse rotations turned by {NOISE_DEG:g} deg"),
    "b-oracle": ("b", ORACLE, "every room's coarse translations at one scale (GT scale oracle)"),
    "b-oracle-m": ("b", {**ORACLE, **RAW}, "coarse translations in metres (GT scale oracle)"),
    "g-authors": ("g", {"recipe": "authors"}, "the authors' loss recipe (--recipe authors)"),
    # the depth net alone on GT depth, over the items of a coarse-pose preset (the frames COLMAP registered)
    "sup-resnet18": ("b", {"depth_net": "resnet18", "learning_rate": YARDSTICK_LR},
                     "supervised on GT depth: the items of preset b"),
    "sup-mpvit_tiny": ("j", {"depth_net": "mpvit_tiny", "learning_rate": YARDSTICK_LR},
                       "supervised on GT depth: the items of preset j"),
}
SUPERVISED = {"sup-resnet18": "resnet18", "sup-mpvit_tiny": "mpvit_tiny"}  # rows of yardstick.train_supervised
SECOND_TABLE = ("b-raw", "e-raw", "g-raw", "k-rot", "l-rot")
DEFAULT_ROWS = tuple(n for n in TABLE1 if n not in SAME_AS) + tuple(SUPERVISED) + SECOND_TABLE
SEEDS = (0, 1)
THIRD_SEED = 2
# ours: two seeds disagree (-> THIRD_SEED) beyond this AbsRel gap (5% of the constant's 0.21, under the smallest
# effect a claim rests on here) or on both sides of the constant depth map
SEED_DISAGREEMENT = 0.01
PINNED = {"precision": "fp32"}  # ours: one precision on every CPU kind (train.py's auto picks bf16 on native bf16)
UNCHECKED_FIELDS = ("log_dir", "data_path")  # may differ in a current result (the data has its own fingerprint)
# What cannot change a stored number, left out of the code fingerprint: time estimates, the progress bar, printed
# lines, plots, and the random states kept for --resume (a job never resumes). tests/test_provenance.py trains a job
# with all of them stubbed out and compares the weights.
NO_EFFECT = ("train.first_estimate", "train.seconds_after_epoch", "train.time_left", "train.epoch_line",
             "train.format_eta", "train.format_duration", "train.planned_batches", "train.ProgressBar",
             "train.plot_losses", "train.plot_depths", "train.save_figure", "train.metrics_table",
             "train.precision_line", "poses.format_report", "poses.progress_bar",
             "train.rng_state", "train.set_rng_state", "train.say_once")
SCALE_PAIRS_PER_ROOM = 8  # training pairs per room whose AlignNet scale is measured
ROTATION_BATCH = 8  # training items per forward pass when measuring rotation errors
# Table 1 of the paper (NYUv2, 654 test images), AbsRel per row
PAPER_ABS_REL = dict(a=0.167, b=0.298, c=0.160, d=0.311, e=0.183, f=0.255, g=0.159, h=0.167, i=0.145, j=0.311,
                     k=0.124, l=0.114, m=0.137, n=0.122, o=0.113)
PAPER_SCALE_STD = dict(a=0.259, b=0.597, c=0.215, e=0.237, f=0.501, g=0.240)  # "-" for the other rows
# The comparisons Sec. 4.2 draws from Table 1: (better row, worse row, metric, what the paper concludes).
PAPER_CLAIMS = (
    ("a", "b", "abs_rel", "raw COLMAP poses (b) train worse than a PoseNet (a)"),
    ("c", "a", "abs_rel", "COLMAP rotation with PoseNet translation (c) beats the baseline (a)"),
    ("c", "d", "abs_rel", "t_CP is the culprit: R_NN + t_CP (d) is far worse than R_CP + t_NN (c)"),
    ("e", "b", "scale_std", "AlignNet's scale (e) reduces the scale spread of raw t_CP (b)"),
    ("e", "b", "abs_rel", "Optim_t's scale (e) improves on raw coarse poses (b)"),
    ("g", "f", "abs_rel", "a shift alone (f) fails; scale and shift (g) work"),
    ("g", "a", "abs_rel", "coarse poses with Optim_t (g) beat the PoseNet baseline (a)"),
    ("i", "h", "abs_rel", "MPViT (i) beats the ResNet-18 encoder (h)"),
    ("k", "i", "abs_rel", "coarse poses with Optim_t (k) beat PoseNet poses (i)"),
    ("k", "j", "abs_rel", "Optim_t (k) repairs raw coarse poses (j)"),
    ("l", "k", "abs_rel", "Optim_R (l) adds to Optim_t (k)"),
    ("m", "i", "abs_rel", "ISD (m) improves MPViT (i)"),
    ("n", "k", "abs_rel", "ISD (n) improves MPViT + CP + Optim_t (k)"),
    ("o", "l", "abs_rel", "ISD (o) improves the full pose pipeline (l)"),
    ("o", "a", "abs_rel", "the full method (o) beats Monodepth2 (a)"),
)
# The paper's AlignNet claim in its own setting, COLMAP's raw units (its rows b, e, g), read from the second table
RAW_CLAIMS = (
    ("g-raw", "b-raw", "abs_rel", "in raw units, Optim_t (g-raw: s*t_cp+dt) repairs raw coarse poses (b-raw)"),
    ("e-raw", "b-raw", "abs_rel", "in raw units, AlignNet's scale (e-raw) improves on raw coarse poses (b-raw)"),
)
# Rows whose PoseNet predicts R or t: PoseNet alone, given GT depth, does not learn these rooms' poses at this budget
# (posenet_alone_results.md), so they are marked and no claim is read from them
POSENET_ROWS = tuple(name for name in TABLE1 if "posenet" in (train.PRESETS[name].rotation,
                                                              train.PRESETS[name].translation))
POSENET_MARK = "PoseNet not learned at this budget ([PoseNet alone](posenet_alone_results.md))"


def job_config(job):
    """The resolved train.Config of a job on BENCH_DATA (one torch thread: the benchmark runs jobs side by side)."""
    name, preset, seed, log_dir, fields = job
    values = dict(preset=preset, seed=seed, log_dir=log_dir, model_name=f"{name}_seed{seed}", threads=1, quiet=True,
                  data_path=BENCH_DATA)
    return train.make_config({**values, **fields})


def benchmark_data(path=BENCH_DATA, coarse_poses=COARSE_POSES):
    """BENCH_DATA, rendered where missing with the committed COLMAP poses copied in -> path (other poses: an error)."""
    if not os.path.isfile(os.path.join(path, "train_files.txt")):
        train.remove_killed_renders(path)
        print(f"rendering the benchmark's rooms into {path} (COLMAP's poses: {os.path.relpath(coarse_poses, REPO)})",
              flush=True)
        tmp = f"{path}.tmp_{os.getpid()}"
        data.write_synthetic_dataset(tmp, **train.SYNTHETIC_RENDER)
        shutil.copytree(coarse_poses, os.path.join(tmp, poses.COLMAP_DIR))
        os.rename(tmp, path)
    if provenance.data_fingerprint(os.path.join(path, poses.COLMAP_DIR)) != provenance.data_fingerprint(coarse_poses):
        raise SystemExit(f"{os.path.join(path, poses.COLMAP_DIR)} holds other coarse poses than the committed "
                         f"{coarse_poses}: delete {path} and rerun to lay it out again")
    return path


def run_job(job):
    """Worker (spawn-safe): train one job, its output in <log_dir>/<name>.out -> its metrics, curves and scales."""
    name, preset, seed, log_dir, _ = job
    cfg = job_config(job)
    os.makedirs(log_dir, exist_ok=True)
    start = time.time()
    supervised = name in SUPERVISED
    with open(os.path.join(log_dir, f"{cfg.model_name}.out"), "w") as out, \
            contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        metrics = yardstick.train_supervised(cfg) if supervised else train.train(cfg)
    curve = [(0, metrics["baselines"]["untrained"]["abs_rel"])] + held_out_curve(cfg)  # step 0: untrained
    result = dict(preset=name, seed=seed, metrics=metrics, seconds=time.time() - start, curve=curve,
                  val=validation_curve(cfg), depth_net=cfg.depth_net, config=dataclasses.asdict(cfg))
    if train.PRESETS[preset].uses_align and not supervised:
        result["scales"] = learned_scales(cfg)
    if train.PRESETS[preset].rotation == "coarse" and not supervised:
        result["rotation"] = rotation_errors(cfg)
    return result


def row_meaning(name):
    """What a row trains: the preset's meaning and the row's note; for a yardstick row its depth net and note."""
    preset, _, note = ROWS[SAME_AS.get(name, name)]
    if name in SUPERVISED:
        return f"{SUPERVISED[name]} {note}"
    return train.PRESETS[name if name in SAME_AS else preset].meaning + (f", {note}" if note else "")


def validation_curve(cfg):
    """Validation AbsRel after every epoch, from the run's log (what settings are chosen on)."""
    records = train.read_log(os.path.join(cfg.log_dir, cfg.model_name, "log.jsonl"))
    return [r["val"]["abs_rel"] for r in records if r["type"] == "epoch" and "val" in r]


def trained_nets(cfg):
    """The networks of a run's last checkpoint, in eval mode (no drop-path noise)."""
    preset = train.PRESETS[cfg.preset]
    nets = train.build_nets(cfg, preset)
    train.load_weights(train.last_checkpoint(os.path.join(cfg.log_dir, cfg.model_name, "models")), nets)
    return {name: net.eval() for name, net in nets.items()}


@torch.no_grad()
def rotation_errors(cfg, nets=None):
    """Rotation errors against GT (deg) of every training pair: {"coarse": R_cp as trained with (noise included),
    "refined": Optim_R's T_r T* (presets with Optim_R)}. nets: default the run's last checkpoint."""
    preset = train.PRESETS[cfg.preset]
    nets = {name: net.eval() for name, net in (trained_nets(cfg) if nets is None else nets).items()}
    out = {"coarse": []} | ({"refined": []} if preset.optim_R else {})
    loader = torch.utils.data.DataLoader(train.training_set(cfg, preset), batch_size=ROTATION_BATCH)
    for batch in loader:
        pairs = train.make_pairs(batch, torch.device("cpu"))
        R_gt = batch["T_gt"].transpose(0, 1).reshape(-1, 4, 4)[:, :3, :3].double()  # (S*B,3,3) source-major
        out["coarse"].append(poses.rotation_error_deg(pairs.T_cp[:, :3, :3].double(), R_gt))
        if preset.optim_R:
            T_R = train.forward(nets, preset, pairs, cfg).T_R  # (S*B,4,4)
            out["refined"].append(poses.rotation_error_deg(T_R[:, :3, :3].double(), R_gt))
    return {key: torch.cat(values).tolist() for key, values in out.items()}


def held_out_curve(cfg):
    """(optimiser batches, held-out AbsRel) after every epoch, from the run's checkpoints."""
    device = torch.device("cpu")
    models = os.path.join(cfg.log_dir, cfg.model_name, "models")
    curve = []
    for epoch, folder in sorted(train.checkpoints(models).items()):
        net = train.load_depth_net(dataclasses.replace(cfg, load_weights_folder=folder), device)
        state = torch.load(os.path.join(folder, train.TRAIN_STATE_FILE), weights_only=True)
        metrics, _ = train.evaluate(net, train.eval_samples(cfg, "test", required=True), cfg, device)
        curve.append((state["step"], metrics["abs_rel"]))
    return curve


@torch.no_grad()
def learned_scales(cfg, nets=None):
    """{room: (median AlignNet s, median true ratio r)} over SCALE_PAIRS_PER_ROOM pairs; nets: the last checkpoint's."""
    preset = train.PRESETS[cfg.preset]
    align = (trained_nets(cfg) if nets is None else nets)["align"].eval()
    dataset = train.training_set(cfg, preset)
    by_room = {}
    for index, (scene, _, _) in enumerate(dataset.lines):
        by_room.setdefault(scene, []).append(index)
    result = {}
    for scene, indices in sorted(by_room.items()):
        picked = indices[:: max(1, len(indices) // SCALE_PAIRS_PER_ROOM)][:SCALE_PAIRS_PER_ROOM]
        batch = torch.utils.data.default_collate([dataset[i] for i in picked])
        pairs = train.make_pairs(batch, torch.device("cpu"))
        scale, _ = align(pairs.target_rep, pairs.source)  # (S*B,1)
        t_cp = pairs.T_cp[:, :3, 3].norm(dim=1)  # (S*B,) rescaled coarse translation
        t_gt = batch["T_gt"].transpose(0, 1).reshape(-1, 4, 4)[:, :3, 3].norm(dim=1)  # (S*B,) metres
        result[scene] = (scale.median().item(), (t_cp / t_gt).median().item())
    return result


def spread(values):
    """Relative spread std/mean of positive values."""
    return float(np.std(values) / np.mean(values))


def summary_rows(results):
    """Per row: mean and spread (max - min) over seeds of held-out AbsRel and scale_std, mean a1 and seconds."""
    rows = {}
    for preset in dict.fromkeys(r["preset"] for r in results):
        runs = [r for r in results if r["preset"] == preset]
        abs_rel = [r["metrics"]["abs_rel"] for r in runs]
        scale_std = [r["metrics"]["scale_std"] for r in runs]
        rows[preset] = dict(abs_rel=float(np.mean(abs_rel)), spread=float(np.ptp(abs_rel)),
                            abs_rel_spread=float(np.ptp(abs_rel)), a1=float(np.mean([r["metrics"]["a1"] for r in runs])),
                            scale_std=float(np.mean(scale_std)), scale_std_spread=float(np.ptp(scale_std)),
                            seconds=float(np.mean([r["seconds"] for r in runs])), seeds=len(runs),
                            meaning=runs[0].get("meaning", ""))
    return rows


def log_correlation(table):
    """Pearson correlation of log s with log(1/r) across rooms of a {room: (s, r)} table (nan under 3 rooms)."""
    s, r = (np.array([pair[k] for pair in table.values()]) for k in (0, 1))
    return float(np.corrcoef(np.log(s), -np.log(r))[0, 1]) if len(table) > 2 else float("nan")


def plot_curves(results, baselines, path):
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    colours = {name: f"C{i % 10}" for i, name in enumerate(dict.fromkeys(r["preset"] for r in results))}
    for r in results:
        steps, values = zip(*r["curve"])
        ax.plot(steps, values, marker="o", color=colours[r["preset"]], alpha=0.8,
                label=f"{r['preset']} seed {r['seed']}")
    ax.axhline(baselines["constant"]["abs_rel"], color="k", ls="--", label="constant depth map")
    ax.set_xlabel("batches (0: the untrained network)")
    ax.set_ylabel("held-out AbsRel (lower is better)")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def plot_scales(scales, path):
    """AlignNet's learned s per training room against 1/r (log-log), one panel per run."""
    fig = Figure(figsize=(4 * len(scales), 3.6))
    for ax, (key, table) in zip(np.atleast_1d(fig.subplots(1, len(scales))), scales.items()):
        s, r = (np.array([pair[k] for pair in table.values()]) for k in (0, 1))
        ax.loglog(1 / r, s, "o", alpha=0.7)
        ax.set_title(f"{key}: corr(log s, log 1/r) {log_correlation(table):.2f}", fontsize=9)
        ax.set_xlabel("1 / r (true ratio, from GT poses)")
        ax.set_ylabel("learned s")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def plot_rotations(results, path):
    """Histograms of the relative-rotation error against GT: the coarse R_cp and, with Optim_R, T_r T*."""
    runs = [r for r in results if "refined" in r.get("rotation", {}) and r["seed"] == results[0]["seed"]]
    fig = Figure(figsize=(4.5 * max(1, len(runs)), 3.6))
    bins = np.logspace(-3, 1, 41)
    for ax, r in zip(np.atleast_1d(fig.subplots(1, max(1, len(runs)))), runs):
        for key, label in (("coarse", "coarse R_cp"), ("refined", "after Optim_R, T_r T*")):
            values = np.asarray(r["rotation"][key])
            ax.hist(values, bins=bins, alpha=0.6, label=f"{label}: median {np.median(values):.3f} deg")
        ax.set_xscale("log")
        ax.set_xlabel("relative rotation error against GT (deg)")
        ax.set_title(f"{r['preset']} seed {r['seed']}", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def rotation_medians(runs):
    """Mean over seeds of the median coarse and refined rotation errors (deg); None where not measured."""
    medians = {key: [float(np.median(r["rotation"][key])) for r in runs if key in r.get("rotation", {})]
               for key in ("coarse", "refined")}
    return {key: float(np.mean(v)) if v else None for key, v in medians.items()}


def gaps_closed(results, rows):
    """{row: (constant - row) / (constant - yardstick)} of mean AbsRel where the row's depth net has a yardstick
    among `rows` that beats the constant; None elsewhere (such a yardstick measures no gap)."""
    constant = results[0]["metrics"]["baselines"]["constant"]["abs_rel"]
    nets = {r["preset"]: r["depth_net"] for r in results}
    yardsticks = {nets[name]: rows[name]["abs_rel"] for name in rows
                  if name in SUPERVISED and rows[name]["abs_rel"] < constant}
    return {name: (constant - row["abs_rel"]) / (constant - yardsticks[nets[name]])
            if name not in SUPERVISED and nets[name] in yardsticks else None for name, row in rows.items()}


def fmt(value, spec=".3f"):
    """A table cell: None and nan print as "-"."""
    return "-" if value is None or value != value else format(value, spec)


def learns(name, runs):
    """A row's reading: marked for the PoseNet rows, else whether every seed ends below the constant depth map."""
    if name in POSENET_ROWS:
        return POSENET_MARK
    below = all(r["metrics"]["abs_rel"] < r["metrics"]["baselines"]["constant"]["abs_rel"] for r in runs)
    return "yes" if below else "no: a seed ends at or above the constant"


def row_line(name, row, runs, constant, gap, status, paper=None, room=None):
    """One table row (the cells of HEADER, then the paper's AbsRel unless paper is False, then the status)."""
    corr = " / ".join(fmt(log_correlation(r["scales"])) for r in runs if "scales" in r) or "-"
    vals = [r["val"][-1] for r in runs if r.get("val")]
    rot = rotation_medians(runs)
    cells = [name, row["meaning"], str(row["seeds"]), f"{row['abs_rel']:.4f}", f"{row['spread']:.4f}",
             f"{row['a1']:.3f}", f"{row['scale_std']:.3f}", f"{row['abs_rel'] / constant:.3f}",
             fmt(row["abs_rel"] / room if room else None), fmt(gap) + ("*" if gap is not None and gap > 1 else ""),
             learns(name, runs),
             fmt(float(np.mean(vals)) if vals else None, ".4f"), corr, fmt(rot["coarse"]), fmt(rot["refined"]),
             f"{row['seconds']:.0f}", machines(runs)] + ([fmt(paper)] if paper is not False else []) + [status]
    return "| " + " | ".join(cells) + " |"


def machines(runs):
    """The CPUs a row's runs were trained on (provenance.machine), each once; "not recorded" before 2026-12-18."""
    return "; ".join(dict.fromkeys(r.get("provenance", {}).get("machine") or "not recorded" for r in runs))


HEADER = ("row | meaning | seeds | AbsRel (mean) | seed spread | a1 | scale_std | / constant | / average room | "
          "gap closed | learns (every seed below the constant) | "
          "final val AbsRel | corr log s, log 1/r (per seed) | rot. err. coarse (deg) | after Optim_R | "
          "seconds per run | CPU")


def table(names, rows, results, constant, gaps, status, with_paper, room=None):
    """A markdown table of the named rows that have results (row h from row a's runs)."""
    head = HEADER + (" | paper AbsRel (NYUv2)" if with_paper else "") + " | status"
    lines = ["| " + head + " |", "|" + "---|" * (head.count("|") + 1)]
    for name in names:
        source = SAME_AS.get(name, name)
        if source not in rows:
            continue
        runs = [r for r in results if r["preset"] == source]
        row = dict(rows[source], meaning=row_meaning(name) + (f" (row {source}'s runs)" if source != name else ""))
        paper = PAPER_ABS_REL.get(name) if with_paper else False
        lines.append(row_line(name, row, runs, constant, gaps.get(source), status.get(source, "current"), paper,
                              room))
    return lines


def claim_lines(rows, claims=PAPER_CLAIMS):
    """Each claim as a pair of rows: worse - better (positive: ours agrees) against the larger seed spread."""
    lines = ["| claim (paper) | rows | ours: worse - better | larger seed spread | paper: worse - better | "
             "reading |", "|---|---|---|---|---|---|"]
    for better, worse, metric, claim in claims:
        b, w = rows.get(SAME_AS.get(better, better)), rows.get(SAME_AS.get(worse, worse))
        if b is None or w is None:
            lines.append(f"| {claim} | {better} vs {worse} ({metric}) | - | - | - | not measured yet |")
            continue
        diff = w[metric] - b[metric]
        noise = max(b[f"{metric}_spread"], w[f"{metric}_spread"])
        paper_table = PAPER_ABS_REL if metric == "abs_rel" else PAPER_SCALE_STD
        pb, pw = (ROWS[name][0] if name in ROWS else name for name in (better, worse))  # the rows' presets
        paper = paper_table[pw] - paper_table[pb] if pw in paper_table and pb in paper_table else None
        side = "agrees" if diff > 0 else "opposite"
        if better in POSENET_ROWS or worse in POSENET_ROWS:
            spread_cell, reading = fmt(noise, ".4f"), "not read: PoseNet not learned at this budget"
        elif min(b["seeds"], w["seeds"]) > 1:
            spread_cell = fmt(noise, ".4f")
            reading = f"{side}, {'beyond' if abs(diff) > noise else 'within'} the seed spread"
        else:
            spread_cell, reading = "-", f"{side}, 1 seed: no spread yet"
        lines.append(f"| {claim} | {better} vs {worse} ({metric}) | {diff:+.4f} | {spread_cell} | "
                     f"{fmt(paper, '+.3f')} | {reading} |")
    return lines


def ceiling_lines(rows, results):
    """Whether each yardstick beats every self-supervised row of its depth network; those that reach it named."""
    nets = {r["preset"]: r["depth_net"] for r in results}
    lines = []
    for name, net in SUPERVISED.items():
        if name not in rows:
            continue
        beaten = [row for row in rows if row not in SUPERVISED and nets[row] == net
                  and rows[row]["abs_rel"] <= rows[name]["abs_rel"]]
        lines.append(f"- Yardstick {name} (AbsRel {rows[name]['abs_rel']:.4f}): " + (
            "above every self-supervised row with its depth network." if not beaten else
            f"no ceiling: {', '.join(beaten)} reach it or beat it."))
    return lines


def write_results(path, results, rows, scales, command, wall, status=None, judged_on=None):
    """The markdown results: Table 1, the claims, the second table, the baselines, curves and AlignNet's scales.
    status: {row: "stale: why"} (others current), judged on the CPU `judged_on`."""
    status = status or {}
    base = results[0]["metrics"]["baselines"]
    constant = base["constant"]["abs_rel"]
    average = next((r["metrics"]["baselines"]["average_room"] for r in results  # the same map for every run
                    if "average_room" in r["metrics"]["baselines"]), None)
    room = average["abs_rel"] if average else None
    gaps = gaps_closed(results, rows)
    lines = [f"# Learning benchmark: Table 1, measured", "",
             f"Command: `{command}` ({wall / 60:.1f} min wall; results already current in the store are reused). "
             f"Each run: the main job's setting and rooms, one torch thread, 2 runs side by side on 2 CPU cores. "
             f"Held-out test rooms ({results[0]['metrics']['num_images']} images) never seen in training or "
             f"validation; per-image median scaling. AbsRel: mean over seeds; seed spread: max - min over seeds. "
             f"Validation AbsRel: 8 rooms of their own, what settings are chosen on. scale_std: Table 1's std of the "
             f"per-image median-scaling ratios over their median. gap closed: (constant - row) / (constant - "
             f"yardstick) of AbsRel, the yardstick being the sup-<net> row of the row's own depth network, trained "
             f"on GT depth with the same items, batches and schedule (1: as good as supervision, 0: no better than "
             f"a constant depth map; * above 1: the row beats its yardstick, which at this budget is then no ceiling). "
             f"/ average room: AbsRel over that of the average training room, one fixed map with no network (the "
             f"mean median-normalised GT depth of the training frames): below 1, the row reads more from the image "
             f"than the layout every room shares. learns: every seed ends below the constant depth map; the rows "
             f"whose PoseNet predicts R or t are marked instead. "
             f"corr: Pearson correlation across training rooms of log s (AlignNet) with "
             f"log(1/r). Rotation errors: median relative-rotation error against GT over the training pairs. "
             f"status: stale where the code of the job, the data or the config changed since the run "
             f"(benchmarks/provenance.py); a stale row's numbers are from the older code or data"
             + (f"; judged on {judged_on}." if judged_on else ".") + " Every job trains on data/benchmark/ (the main "
             f"job's renders beside COLMAP's committed poses, benchmarks/benchmark_poses/): the same bytes on every "
             f"CPU; the CPU column names where each row's runs were trained.", "",
             "## Table 1", ""]
    lines += table(TABLE1, rows, results, constant, gaps, status, with_paper=True, room=room)
    lines += ["", "## The paper's claims as pairs of rows", "",
              "Positive differences agree with the paper. A difference inside the larger seed spread of its two "
              "rows is not established by this benchmark. Pairs with a PoseNet row (" + ", ".join(POSENET_ROWS)
              + ") are not read: PoseNet alone, given GT depth, does not learn these rooms' poses at this budget.",
              ""]
    lines += claim_lines(rows)
    others = [name for name in rows if name not in TABLE1]
    if others:
        lines += ["", "## Raw units, injected rotation noise, diagnostics and the supervised yardsticks", ""]
        lines += table(others, rows, results, constant, gaps, status, with_paper=False, room=room)
        lines += [""] + ceiling_lines(rows, results)
        lines += ["", "## The paper's AlignNet claim in COLMAP's raw units", "",
                  "The paper's own setting of Table 1 (rows b, e, g there): every sequence at COLMAP's arbitrary "
                  "scale.", ""] + claim_lines(rows, RAW_CLAIMS)
    lines += ["", "## Baselines (the same held-out images)", "", "| baseline | AbsRel | a1 | scale_std |",
              "|---|---|---|---|"]
    untrained = {r["depth_net"]: r["metrics"]["baselines"]["untrained"] for r in results}
    fixed = [("average training room (no network: the mean median-normalised GT depth of the training frames)",
              average)] if room else []
    for label, m in [("constant depth map", base["constant"])] + fixed + [(f"untrained {net}, 0 steps", m)
                                                                          for net, m in untrained.items()]:
        lines.append(f"| {label} | {m['abs_rel']:.4f} | {m['a1']:.3f} | {m['scale_std']:.3f} |")
    lines += ["", "Held-out AbsRel after each epoch (batches: AbsRel); validation AbsRel after each epoch:", ""]
    lines += [f"- {r['preset']} seed {r['seed']}: " + ", ".join(f"{s}: {v:.4f}" for s, v in r["curve"])
              + "; val " + ", ".join(f"{v:.4f}" for v in r.get("val", [])) for r in results]
    for key, scale_table in scales.items():
        s_r = [s * r for s, r in scale_table.values()]
        lines += ["", f"AlignNet scale of {key} per training room (s: learned, r = |k t_cp| / |t_gt|: the true ratio "
                      f"left after the --coarse_depth normalisation, k = 1 in raw units; consistency needs "
                      f"s r = D_net / D_gt):", "", "| room | s | r | s r |", "|---|---|---|---|"]
        lines += [f"| {room} | {s:.4f} | {r:.4f} | {s * r:.4f} |" for room, (s, r) in scale_table.items()]
        lines += ["", f"Spread (std/mean) across rooms: r {spread([r for _, r in scale_table.values()]):.3f}, "
                      f"s {spread([s for s, _ in scale_table.values()]):.3f}, s r {spread(s_r):.3f}; correlation of "
                      f"log s with log(1/r) {fmt(log_correlation(scale_table))}."]
    poses.atomic_write_text(path, "\n".join(lines) + "\n")


def current_provenance(data_path):
    """What a result computed now would record but its config: run_job's code, the data (renders and poses apart)."""
    commit, dirty = provenance.git_commit()
    parts = {"renders": provenance.data_fingerprint(data_path, skip_dirs=(poses.COLMAP_DIR,)),
             "coarse poses": provenance.data_fingerprint(os.path.join(data_path, poses.COLMAP_DIR))}
    return dict(commit=commit, dirty=dirty, code=provenance.code_fingerprint([run_job], stop=NO_EFFECT),
                data=provenance.data_fingerprint(data_path), data_parts=parts, machine=provenance.machine())


def staleness(result, job, now):
    """Why a stored result no longer holds for `job` under the provenance `now`: code, data, config ("": current)."""
    recorded = result.get("provenance")
    if recorded is None:
        return "no provenance recorded"
    as_saved = json.loads(json.dumps(dataclasses.asdict(job_config(job))))  # tuples become lists, as in the file
    defaults = json.loads(json.dumps({f.name: f.default for f in dataclasses.fields(train.Config)}))
    # a field added to Config since the run is no difference while the job keeps its default (the run trained so)
    expected = {k: v for k, v in as_saved.items() if k not in UNCHECKED_FIELDS
                and (k in recorded["config"] or v != defaults.get(k))}
    config = {k: v for k, v in recorded["config"].items() if k not in UNCHECKED_FIELDS}
    reasons = []
    changed = provenance.differences(config, expected)
    if changed:
        reasons.append("config " + ", ".join(changed))
    if recorded["data"] != now["data"]:
        where = recorded.get("machine")  # the rooms' bytes depend on the CPU kind (provenance.machine)
        parts = provenance.differences(recorded["data_parts"], now.get("data_parts", {})) \
            if "data_parts" in recorded else []  # which of renders and coarse poses changed (recorded from 2026-12-18)
        notes = ([f"{' and '.join(parts)} differ"] if parts else []) + (
            [] if where == now.get("machine") else
            [f"rendered and registered on {where or 'a CPU not recorded'}; this CPU: {now.get('machine')}"])
        reasons.append("data" + (f" ({'; '.join(notes)})" if notes else ""))
    changed = [name for name in provenance.code_differences(recorded["code"], now["code"])
               if not provenance.stopped(name, NO_EFFECT)]
    if changed:
        reasons.append(f"code ({len(changed)}: " + ", ".join(changed[:3]) + (", ..." if len(changed) > 3 else "") + ")")
    return "; ".join(reasons)


def result_path(store, name, seed):
    return os.path.join(store, f"{name}_seed{seed}.json")


def third_seeds(jobs, store):
    """Jobs of THIRD_SEED for the rows among `jobs` whose two stored seeds disagree (SEED_DISAGREEMENT)."""
    extra = []
    for name, preset, seed, log_dir, fields in jobs:
        if seed != SEEDS[0]:
            continue
        stored = [train.read_json(result_path(store, name, s)) for s in SEEDS]
        if any(r is None for r in stored):
            continue
        values = [r["metrics"]["abs_rel"] for r in stored]
        constant = stored[0]["metrics"]["baselines"]["constant"]["abs_rel"]
        if np.ptp(values) > SEED_DISAGREEMENT or min(values) < constant < max(values):
            extra.append((name, preset, THIRD_SEED, log_dir, fields))
    return extra


def stored_results(jobs, store, now):
    """[(job, its stored result or None, "" when current else why not)] for every job."""
    found = []
    for job in jobs:
        result = train.read_json(result_path(store, job[0], job[2]))
        found.append((job, result, "missing" if result is None else staleness(result, job, now)))
    return found


def row_status(found):
    """{row: "stale: why"} of stored_results, a reason shared by every stale seed of a row said once."""
    reasons = {}
    for (name, _, seed, _, _), result, why in found:
        if result is not None and why:
            reasons.setdefault(name, {})[seed] = why
    return {name: "stale: " + (next(iter(whys.values())) if len(set(whys.values())) == 1 else
                               "; ".join(f"seed {seed}: {why}" for seed, why in whys.items()))
            for name, whys in reasons.items()}


def numbered(worker, item):
    """(k, worker(job)) of item (k, job): imap_unordered's results, each with its job's place."""
    k, job = item
    return k, worker(job)


def train_jobs(jobs, workers, now, worker=run_job):
    """Train [(job, its result file)] by `worker` (run_job or a function of its result), `workers` at a time: Table 1
    and its yardsticks first, by seed, ResNet-18 rows before MPViT ones (half the time). Each result is saved with
    its provenance `now` as soon as it is done, so that an interrupted benchmark resumes."""
    todo = sorted(jobs, key=lambda item: (item[0][0] not in TABLE1 + tuple(SUPERVISED), item[0][2],
                                          train.PRESETS[item[0][1]].mpvit))
    if not todo:  # nothing to train: no worker processes to start
        return
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        for k, result in pool.imap_unordered(functools.partial(numbered, worker), enumerate(j for j, _ in todo)):
            (name, _, seed, _, _), path = todo[k]
            result["provenance"] = dict(now, config=result.pop("config"))
            train.write_json(path, result)
            print(f"{name} seed {seed}: done in {result['seconds']:.0f} s, {path}", flush=True)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", nargs="+", default=list(DEFAULT_ROWS), choices=tuple(ROWS) + tuple(SAME_AS),
                        help="rows to train (h: row a's runs): " + "; ".join(
                            f"{k} = preset {p}{', ' + n if n else ''}" for k, (p, _, n) in ROWS.items()))
    parser.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS))
    parser.add_argument("--workers", type=int, default=2, help="runs trained at once, one torch thread each")
    parser.add_argument("--log_dir", default=os.path.join(REPO, "runs", "learning"), help="the runs' folders")
    parser.add_argument("--store", default=STORE, help="one result JSON per (row, seed), with its provenance")
    parser.add_argument("--cached_only", action="store_true",
                        help="train nothing: write the tables from the results in --store (stale ones marked)")
    parser.add_argument("--results", default=RESULTS_FILE, help="Markdown tables; the raw results go beside it "
                                                                "(.json), the plots too (.png)")
    args = parser.parse_args(argv)
    start = time.time()
    cfg = train.make_config(dict(log_dir=args.log_dir, data_path=benchmark_data()))
    now = current_provenance(cfg.data_path)
    names = list(dict.fromkeys(SAME_AS.get(name, name) for name in args.rows))
    jobs = [(name, ROWS[name][0], seed, args.log_dir, {**PINNED, **ROWS[name][1]}) for seed in args.seeds
            for name in names]
    while not args.cached_only:
        found = stored_results(jobs, args.store, now)
        todo = [job for job, _, why in found if why]
        for job, _, why in found:
            if why:
                print(f"{job[0]} seed {job[2]}: training ({why})", flush=True)
        train_jobs([(job, result_path(args.store, job[0], job[2])) for job in todo], args.workers, now)
        extra = [job for job in third_seeds(jobs, args.store) if job not in jobs]
        if not todo and not extra:
            break
        jobs += extra
    jobs += [job for job in third_seeds(jobs, args.store) if job not in jobs]
    found = stored_results(jobs, args.store, now)
    results = [dict(result, meaning=row_meaning(result["preset"])) for _, result, _ in found if result is not None]
    if not results:
        raise SystemExit(f"no result of {args.rows} in {args.store}")
    status = row_status(found)
    results.sort(key=lambda r: (names.index(r["preset"]), r["seed"]))
    scales = {f"{r['preset']} seed {r['seed']}": r["scales"] for r in results
              if "scales" in r and r["seed"] == min(args.seeds)}
    stem = os.path.splitext(args.results)[0]
    write_results(args.results, results, summary_rows(results), scales, provenance.command_line("learning", argv),
                  time.time() - start, status, judged_on=now["machine"])
    train.write_json(stem + ".json", results)
    plot_curves(results, results[0]["metrics"]["baselines"], stem + "_curves.png")
    if scales:
        plot_scales(scales, stem + "_scales.png")
    if any("refined" in r.get("rotation", {}) for r in results):
        plot_rotations(results, stem + "_rotations.png")
    with open(args.results) as f:
        print(f.read())


if __name__ == "__main__":
    main()
