"""Does the method learn depth, and do its pose refinements do what the paper says? (Zhao et al., "GasMono",
ICCV 2023)

Implements, from the paper:
  * Table 1's rows (`ROWS`: a Monodepth2, b raw COLMAP, e s t_cp, g s t_cp + dt of Eq. 2, k/l MPViT + CP +
    Optim_t without/with Optim_R, o full GasMono), each trained by `train.train` (the sup-* yardstick rows
    below excepted), exactly the main job's code path, with several seeds on the same rendered rooms and cached
    COLMAP poses, at one budget of epochs; the *-raw rows in COLMAP's raw units (`--coarse_depth 0`, the paper's
    setting), the *-rot rows with the coarse rotations turned by NOISE_DEG (`--coarse_rotation_noise_deg`, the
    inaccurate indoor COLMAP poses Optim_R exists for);
  * held-out evaluation after every epoch on rooms never trained on (`train.evaluate`: per-image median
    scaling), printed beside a constant depth map and the untrained network of the same evaluation;
  * Sec. 3.1.1 -- what AlignNet's scale s learns: per training room, the median s of its pairs against the
    true ratio r = |k t_cp| / |t_gt| of the (rescaled) coarse translation to the metric one. Photometric
    consistency needs s r = D_net / D_gt, so if the depth network keeps one scale across rooms, s = c / r:
    the correlation of log s with log(1/r) across rooms says how much of the per-sequence scale AlignNet learned;
  * Sec. 3.1.2 -- what Optim_R does to the rotation: the relative-rotation error against GT of the coarse
    R_cp and of the composed T_r T*, on every training pair;
  * a supervised yardstick (`SUPERVISED`: sup-resnet18, sup-mpvit_tiny): the same depth network trained on the
    renderer's GT depth by `yardstick.train_supervised` (Eigen et al. 2014's scale-invariant log loss) with the
    same training items, batches, epochs, learning-rate schedule and input size, and each self-supervised row's
    "gap closed" = (constant - row) / (constant - yardstick) of held-out AbsRel, against the yardstick of its
    own depth network.
The yardstick rows train the same network on the same frames with GT depth in place of photometric consistency,
so they show how far this data, budget and network can go at all. "Gap closed" reads each self-supervised row as
the fraction of that distance, from a constant depth map to its supervised yardstick, that it covers.
GT poses are used only for these measurements, never in training; GT depth only in evaluation and the yardstick.

Usage, from the repository root:
    python -m benchmarks.learning                          # writes benchmarks/learning_results.md, .json, .png
    python -m benchmarks.learning --rows e-raw g-raw k l k-rot l-rot --results benchmarks/pose_refinement.md
    python -m benchmarks.learning --rows a b g o sup-resnet18 sup-mpvit_tiny   # with the gap-closed column
Finished runs are kept in --log_dir and reused by the next invocation. Settings are chosen on the
validation rooms (train.py's per-epoch `val`), never on the test rooms.
"""
import argparse
import contextlib
import dataclasses
import multiprocessing
import os
import sys
import time

import numpy as np
import torch
from matplotlib.figure import Figure

try:
    import poses
    import train
    from benchmarks import yardstick
except ModuleNotFoundError as error:  # `python benchmarks/learning.py` puts benchmarks/, not the repo, on the path
    raise SystemExit(f"benchmarks/learning.py: cannot import the modules ({error}); run it from the repository "
                     f"root as `python -m benchmarks.learning`") from error

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS_FILE = os.path.join(REPO, "benchmarks", "learning_results.md")
RAW = {"coarse_depth": 0.0}  # COLMAP's raw units, as the paper: every sequence at its own arbitrary scale
NOISE_DEG = 1.0  # --coarse_rotation_noise_deg of the *-rot rows
NOISY = {"coarse_rotation_noise_deg": NOISE_DEG}
ORACLE = {"coarse_scale_oracle": True}  # diagnostic: every room's coarse translations at one scale, from GT poses
ROWS = {  # name: (Table 1 preset, Config fields over the main job's, what the fields change)
    "a": ("a", {}, ""), "b": ("b", {}, ""), "g": ("g", {}, ""), "o": ("o", {}, ""),
    "b-raw": ("b", RAW, "COLMAP's raw units"), "e-raw": ("e", RAW, "COLMAP's raw units"),
    "g-raw": ("g", RAW, "COLMAP's raw units"),
    "b-oracle": ("b", ORACLE, "every room's coarse translations at one scale (GT scale oracle)"),
    "b-oracle-m": ("b", {**ORACLE, **RAW}, "coarse translations in metres (GT scale oracle)"),
    "g-authors": ("g", {"recipe": "authors"}, "the authors' loss recipe (--recipe authors)"),
    "k": ("k", {}, ""), "l": ("l", {}, ""),
    "k-rot": ("k", NOISY, f"coarse rotations turned by {NOISE_DEG:g} deg"),
    "l-rot": ("l", NOISY, f"coarse rotations turned by {NOISE_DEG:g} deg"),
    # the supervised yardstick: the depth net alone on GT depth, over the training items of a coarse-pose preset
    # (those of every coarse-pose row: the frames COLMAP registered)
    "sup-resnet18": ("b", {"depth_net": "resnet18"}, "supervised on GT depth: the items of preset b"),
    "sup-mpvit_tiny": ("j", {"depth_net": "mpvit_tiny"}, "supervised on GT depth: the items of preset j"),
}
SUPERVISED = {"sup-resnet18": "resnet18", "sup-mpvit_tiny": "mpvit_tiny"}  # rows of yardstick.train_supervised
DEFAULT_ROWS = ("a", "b", "g", "o", "b-raw")
SEEDS = (0, 1)
SCALE_PAIRS_PER_ROOM = 8  # training pairs per room whose AlignNet scale is measured
ROTATION_BATCH = 8  # training items per forward pass when measuring rotation errors


def run_job(job):
    """Worker (module-level, spawn-safe): train.train one (preset, seed) with one torch thread, its output in
    <log_dir>/<name>.out -> result dict with the final metrics, the held-out curve and AlignNet's scales."""
    name, preset, seed, log_dir, fields = job
    cfg = train.make_config(dict(preset=preset, seed=seed, log_dir=log_dir, model_name=f"{name}_seed{seed}",
                                 threads=1, quiet=True, **fields))
    os.makedirs(log_dir, exist_ok=True)
    start = time.time()
    supervised = name in SUPERVISED
    with open(os.path.join(log_dir, f"{cfg.model_name}.out"), "w") as out, \
            contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        metrics = yardstick.train_supervised(cfg) if supervised else train.train(cfg)
    curve = [(0, metrics["baselines"]["untrained"]["abs_rel"])] + held_out_curve(cfg)  # step 0: untrained
    result = dict(preset=name, seed=seed, metrics=metrics, seconds=time.time() - start, curve=curve,
                  val=validation_curve(cfg), depth_net=cfg.depth_net, meaning=row_meaning(name, preset, cfg))
    if train.PRESETS[preset].uses_align and not supervised:
        result["scales"] = learned_scales(cfg)
    if train.PRESETS[preset].rotation == "coarse" and not supervised:
        result["rotation"] = rotation_errors(cfg)
    return result


def row_meaning(name, preset, cfg):
    """What a row trains: the preset's meaning and the row's note; for a yardstick row its depth net and note."""
    note = ROWS[name][2] if name in ROWS else ""
    if name in SUPERVISED:
        return f"{cfg.depth_net} {note}"
    return train.PRESETS[preset].meaning + (f", {note}" if note else "")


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
    """Relative-rotation errors against GT (degrees) on every training pair (source-major, as train.make_pairs):
    {"coarse": the coarse R_cp the run trained with (noise included), "refined": Optim_R's composed T_r T*
    (only for presets with Optim_R)}. nets: default the run's last checkpoint."""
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
    """{room: (median AlignNet s, median true ratio r)} over SCALE_PAIRS_PER_ROOM training pairs per room.
    nets: default the run's last checkpoint."""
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
    values = np.asarray(values, dtype=np.float64)
    return float(values.std() / values.mean())


def summary_rows(results):
    """Per preset: mean and spread (max - min) over seeds of the final held-out AbsRel, and the mean a1 and
    scale_std."""
    rows = {}
    for preset in dict.fromkeys(r["preset"] for r in results):
        runs = [r for r in results if r["preset"] == preset]
        abs_rel = [r["metrics"]["abs_rel"] for r in runs]
        rows[preset] = dict(abs_rel=float(np.mean(abs_rel)), spread=float(np.ptp(abs_rel)),
                            a1=float(np.mean([r["metrics"]["a1"] for r in runs])),
                            scale_std=float(np.mean([r["metrics"]["scale_std"] for r in runs])),
                            seconds=float(np.mean([r["seconds"] for r in runs])), seeds=len(runs),
                            meaning=runs[0]["meaning"])
    return rows


def log_correlation(table):
    """Pearson correlation of log s with log(1/r) across rooms of a {room: (s, r)} table (nan under 3 rooms)."""
    s, r = (np.array([pair[k] for pair in table.values()]) for k in (0, 1))
    return float(np.corrcoef(np.log(s), -np.log(r))[0, 1]) if len(table) > 2 else float("nan")


def row_colours(results):
    names = list(dict.fromkeys(r["preset"] for r in results))
    return {name: f"C{i % 10}" for i, name in enumerate(names)}


def plot_curves(results, baselines, path):
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    colours = row_colours(results)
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
    """{row: (constant - row) / (constant - yardstick)} of mean held-out AbsRel for each self-supervised row
    whose depth net has a SUPERVISED row among `rows` (summary_rows) that beats the constant; None for the others
    (a yardstick no better than a constant depth map measures no gap)."""
    constant = results[0]["metrics"]["baselines"]["constant"]["abs_rel"]
    nets = {r["preset"]: r["depth_net"] for r in results}
    yardsticks = {nets[name]: rows[name]["abs_rel"] for name in rows
                  if name in SUPERVISED and rows[name]["abs_rel"] < constant}
    return {name: (constant - row["abs_rel"]) / (constant - yardsticks[nets[name]])
            if name not in SUPERVISED and nets[name] in yardsticks else None for name, row in rows.items()}


def write_results(path, results, rows, scales, command, wall):
    base = results[0]["metrics"]["baselines"]
    gaps = gaps_closed(results, rows)
    names = ", ".join(rows)
    fmt = lambda v, spec=".3f": "-" if v is None or v != v else format(v, spec)  # None and nan print as "-"
    lines = [f"# Learning benchmark: held-out AbsRel of rows {names}", "",
             f"Command: `{command}` ({wall / 60:.1f} min wall on this machine, 2 CPU cores, no GPU; runs already in "
             f"the log folder are reused). Held-out test rooms ({results[0]['metrics']['num_images']} images) never "
             f"seen in training or validation; per-image median scaling. Validation AbsRel: 8 rooms of their own, "
             f"what settings are chosen on. Rotation errors: median relative-rotation error against GT over the "
             f"training pairs. scale_std: Table 1's std of the per-image median-scaling ratios over their median "
             f"(the depth's scale consistency across test images). corr: Pearson correlation across training "
             f"rooms of log s (AlignNet) with log(1/r), r the true ratio of the (rescaled) coarse translation to "
             f"the metric one. gap closed: (constant - row) / (constant - yardstick) of AbsRel, the yardstick "
             f"being the sup-<net> row of the row's own depth network, trained on GT depth with the same items, "
             f"batches and schedule (1: as good as supervision, 0: no better than a constant depth map).", "",
             "| row | meaning | seeds | AbsRel (mean) | seed spread | a1 | scale_std | / constant | gap closed | "
             "final val AbsRel | corr log s, log 1/r (per seed) | rot. err. coarse (deg) | after Optim_R | "
             "seconds per run |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, row in rows.items():
        runs = [r for r in results if r["preset"] == name]
        corr = " / ".join(fmt(log_correlation(r["scales"])) for r in runs if "scales" in r) or "-"
        val = float(np.mean([r["val"][-1] for r in runs if r.get("val")])) if any(r.get("val") for r in runs) \
            else None
        rot = rotation_medians(runs)
        lines.append(f"| {name} | {row['meaning']} | {row['seeds']} | {row['abs_rel']:.4f} | {row['spread']:.4f} | "
                     f"{row['a1']:.3f} | {row['scale_std']:.3f} | {row['abs_rel'] / base['constant']['abs_rel']:.3f} | "
                     f"{fmt(gaps[name])} | "
                     f"{fmt(val, '.4f')} | {corr} | {fmt(rot['coarse'])} | {fmt(rot['refined'])} | "
                     f"{row['seconds']:.0f} |")
    untrained = {r["depth_net"]: r["metrics"]["baselines"]["untrained"] for r in results}
    for label, m in [("constant depth map", base["constant"])] + [(f"untrained {net}, 0 steps", m)
                                                                  for net, m in untrained.items()]:
        lines.append(f"| - | {label} | - | {m['abs_rel']:.4f} | - | {m['a1']:.3f} | {m['scale_std']:.3f} | "
                     f"{m['abs_rel'] / base['constant']['abs_rel']:.3f} | - | - | - | - | - | - |")
    lines += ["", "Held-out AbsRel after each epoch (batches: AbsRel); validation AbsRel after each epoch:", ""]
    lines += [f"- {r['preset']} seed {r['seed']}: " + ", ".join(f"{s}: {v:.4f}" for s, v in r["curve"])
              + "; val " + ", ".join(f"{v:.4f}" for v in r.get("val", [])) for r in results]
    for key, table in scales.items():
        s_r = [s * r for s, r in table.values()]
        lines += ["", f"AlignNet scale of {key} per training room (s: learned, r = |k t_cp| / |t_gt|: the true ratio "
                      f"left after the --coarse_depth normalisation, k = 1 in raw units; consistency needs "
                      f"s r = D_net / D_gt):", "", "| room | s | r | s r |", "|---|---|---|---|"]
        lines += [f"| {room} | {s:.4f} | {r:.4f} | {s * r:.4f} |" for room, (s, r) in table.items()]
        lines += ["", f"Spread (std/mean) across rooms: r {spread([r for _, r in table.values()]):.3f}, "
                      f"s {spread([s for s, _ in table.values()]):.3f}, s r {spread(s_r):.3f}; correlation of log s "
                      f"with log(1/r) {fmt(log_correlation(table))}."]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", nargs="+", default=list(DEFAULT_ROWS), choices=tuple(ROWS),
                        help="rows to train: " + "; ".join(f"{k} = preset {p}{', ' + n if n else ''}"
                                                           for k, (p, _, n) in ROWS.items()))
    parser.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS))
    parser.add_argument("--num_epochs", type=int, default=None, help="default: the main job's")
    parser.add_argument("--workers", type=int, default=2, help="runs trained at once, one torch thread each")
    parser.add_argument("--log_dir", default=os.path.join(REPO, "runs", "learning"))
    parser.add_argument("--cached_only", action="store_true",
                        help="train nothing: write the tables from the runs already finished in --log_dir")
    parser.add_argument("--results", default=RESULTS_FILE, help="Markdown table; the raw results go beside it "
                                                                "(.json), the plots too (.png)")
    return parser.parse_args(argv)


def cached_result(job):
    """A job's result saved by an earlier invocation (run_job writes <log_dir>/<name>_seed<k>.json), or None."""
    name, _, seed, log_dir, _ = job
    return train.read_json(os.path.join(log_dir, f"{name}_seed{seed}.json"))


def train_jobs(jobs, workers, cached_only=False):
    """Results of every job: cached ones read back, the others trained `workers` at a time (each saved when
    done, so an interrupted benchmark resumes where it stopped); cached_only: train nothing."""
    cached = [(job, cached_result(job)) for job in jobs]  # each result file read once
    results = [result for _, result in cached if result is not None]
    todo = [] if cached_only else [job for job, result in cached if result is None]
    todo.sort(key=lambda job: (job[2], not train.PRESETS[job[1]].mpvit))  # by seed; the longest (MPViT) first
    if not todo:  # nothing to train: no worker processes to start
        return results
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        for result in pool.imap_unordered(run_job, todo):
            train.write_json(os.path.join(todo[0][3], f"{result['preset']}_seed{result['seed']}.json"), result)
            results.append(result)
            print(f"{result['preset']} seed {result['seed']}: held-out AbsRel {result['metrics']['abs_rel']:.4f} "
                  f"in {result['seconds']:.0f} s", flush=True)
    return results


def main(argv=None):
    args = parse_args(argv)
    fields = {} if args.num_epochs is None else {"num_epochs": args.num_epochs}
    start = time.time()
    train.prepare_data(train.make_config(dict(log_dir=args.log_dir, **fields)), train.FULL)  # render, COLMAP: once
    jobs = [(name, ROWS[name][0], seed, args.log_dir, {**fields, **ROWS[name][1]})
            for seed in args.seeds for name in args.rows]
    results = train_jobs(jobs, args.workers, args.cached_only)
    if not results:
        raise SystemExit(f"no finished run of {args.rows} in {args.log_dir}")
    results.sort(key=lambda r: (args.rows.index(r["preset"]), r["seed"]))
    scales = {f"{r['preset']} seed {r['seed']}": r["scales"] for r in results
              if "scales" in r and r["seed"] == min(args.seeds)}
    command = "python -m benchmarks.learning " + " ".join(sys.argv[1:] if argv is None else argv)
    stem = os.path.splitext(args.results)[0]
    write_results(args.results, results, summary_rows(results), scales, command.strip(), time.time() - start)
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
