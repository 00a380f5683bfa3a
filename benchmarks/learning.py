"""Does the method learn depth, and does the full GasMono beat Monodepth2? (Zhao et al., "GasMono", ICCV 2023)

Implements, from the paper:
  * Table 1, rows a (Monodepth2: PoseNet R, t), b (raw COLMAP R_cp, t_cp), g (R_cp, s t_cp + dt, Eq. 2) and
    o (full GasMono) -- each trained by `train.train`, exactly the main job's code path, with several seeds
    on the same rendered rooms and cached COLMAP poses, at one budget of epochs (the same batches);
  * held-out evaluation after every epoch on rooms never trained on (`train.evaluate`: per-image median
    scaling), printed beside a constant depth map and the untrained network of the same evaluation;
  * Sec. 3.1.1 -- what AlignNet's scale s learns: per training room, the median s of its pairs against the
    true ratio r = |k t_cp| / |t_gt| of the rescaled coarse translation to the metric one. Photometric
    consistency needs s r = D_net / D_gt, so if the depth network keeps one scale across rooms, s r is the same
    for every room while r varies: its spread across rooms, against r's, says how much of the per-sequence
    scale AlignNet absorbed.

Usage, from the repository root:
    python -m benchmarks.learning                          # writes benchmarks/learning_results.md + .png
    python -m benchmarks.learning --presets a o --seeds 0 1 2 --num_epochs 6
Settings are chosen on the validation rooms (train.py's per-epoch `val`), never on the test rooms.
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
    import train
except ModuleNotFoundError as error:  # `python benchmarks/learning.py` puts benchmarks/, not the repo, on the path
    raise SystemExit(f"benchmarks/learning.py: cannot import the modules ({error}); run it from the repository "
                     f"root as `python -m benchmarks.learning`") from error

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS_FILE = os.path.join(REPO, "benchmarks", "learning_results.md")
PLOT_FILE = os.path.join(REPO, "benchmarks", "learning_curves.png")
PRESETS = ("a", "b", "g", "o")  # Monodepth2, raw COLMAP, Eq. 2, full GasMono
SEEDS = (0, 1)
SCALE_PAIRS_PER_ROOM = 8  # training pairs per room whose AlignNet scale is measured
RAW_B = "b-raw"  # row b with --coarse_depth 0
RAW_NOTE = ", COLMAP's raw units (--coarse_depth 0)"


def run_job(job):
    """Worker (module-level, spawn-safe): train.train one (preset, seed) with one torch thread, its output in
    <log_dir>/<name>.out -> result dict with the final metrics, the held-out curve and AlignNet's scales."""
    name, preset, seed, log_dir, fields = job
    cfg = train.make_config(dict(preset=preset, seed=seed, log_dir=log_dir, model_name=f"{name}_seed{seed}",
                                 threads=1, **fields))
    os.makedirs(log_dir, exist_ok=True)
    start = time.time()
    with open(os.path.join(log_dir, f"{cfg.model_name}.out"), "w") as out, \
            contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        metrics = train.train(cfg)
    curve = [(0, metrics["baselines"]["untrained"]["abs_rel"])] + held_out_curve(cfg)  # step 0: untrained
    result = dict(preset=name, seed=seed, metrics=metrics, seconds=time.time() - start, curve=curve,
                  depth_net=cfg.depth_net, meaning=train.PRESETS[preset].meaning + RAW_NOTE * (name == RAW_B))
    if train.PRESETS[preset].uses_align:
        result["scales"] = learned_scales(cfg)
    return result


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
def learned_scales(cfg):
    """{room: (median AlignNet s, median true ratio r)} over SCALE_PAIRS_PER_ROOM training pairs per room."""
    preset = train.PRESETS[cfg.preset]
    folder = train.last_checkpoint(os.path.join(cfg.log_dir, cfg.model_name, "models"))
    nets = train.build_nets(cfg, preset)
    train.load_weights(folder, nets)
    nets["align"].eval()
    dataset = train.training_set(cfg, preset)
    by_room = {}
    for index, (scene, _, _) in enumerate(dataset.lines):
        by_room.setdefault(scene, []).append(index)
    result = {}
    for scene, indices in sorted(by_room.items()):
        picked = indices[:: max(1, len(indices) // SCALE_PAIRS_PER_ROOM)][:SCALE_PAIRS_PER_ROOM]
        batch = torch.utils.data.default_collate([dataset[i] for i in picked])
        pairs = train.make_pairs(batch, torch.device("cpu"))
        scale, _ = nets["align"](pairs.target_rep, pairs.source)  # (S*B,1)
        t_cp = pairs.T_cp[:, :3, 3].norm(dim=1)  # (S*B,) rescaled coarse translation
        t_gt = batch["T_gt"].transpose(0, 1).reshape(-1, 4, 4)[:, :3, 3].norm(dim=1)  # (S*B,) metres
        result[scene] = (scale.median().item(), (t_cp / t_gt).median().item())
    return result


def spread(values):
    """Relative spread std/mean of positive values."""
    values = np.asarray(values, dtype=np.float64)
    return float(values.std() / values.mean())


def summary_rows(results):
    """Per preset: mean and spread (max - min) over seeds of the final held-out AbsRel and a1."""
    rows = {}
    for preset in dict.fromkeys(r["preset"] for r in results):
        runs = [r for r in results if r["preset"] == preset]
        abs_rel = [r["metrics"]["abs_rel"] for r in runs]
        rows[preset] = dict(abs_rel=float(np.mean(abs_rel)), spread=float(np.ptp(abs_rel)),
                            a1=float(np.mean([r["metrics"]["a1"] for r in runs])),
                            seconds=float(np.mean([r["seconds"] for r in runs])), seeds=len(runs),
                            meaning=runs[0]["meaning"])
    return rows


def plot_curves(results, baselines, path):
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    colours = dict(zip(PRESETS + (RAW_B,), ("tab:red", "tab:orange", "tab:blue", "tab:green", "tab:grey")))
    for r in results:
        steps, values = zip(*r["curve"])
        ax.plot(steps, values, marker="o", color=colours.get(r["preset"]), alpha=0.8,
                label=f"{r['preset']} seed {r['seed']}")
    ax.axhline(baselines["constant"]["abs_rel"], color="k", ls="--", label="constant depth map")
    ax.set_xlabel("batches (0: the untrained network)")
    ax.set_ylabel("held-out AbsRel (lower is better)")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def write_results(path, results, rows, scales, command, wall):
    base = results[0]["metrics"]["baselines"]
    lines = ["# Learning benchmark: held-out AbsRel of Table 1 rows a, b, g, o", "",
             f"Command: `{command}` ({wall / 60:.1f} min wall on this machine, 2 CPU cores, no GPU). Held-out "
             f"test rooms ({results[0]['metrics']['num_images']} images) never seen in training or validation; "
             f"per-image median scaling. Curves: `{os.path.basename(PLOT_FILE)}`.", "",
             "| preset | meaning | seeds | AbsRel (mean) | seed spread (max-min) | a1 | / constant | seconds per run |",
             "|---|---|---|---|---|---|---|---|"]
    for preset, row in rows.items():
        lines.append(f"| {preset} | {row['meaning']} | {row['seeds']} | {row['abs_rel']:.4f} | {row['spread']:.4f} "
                     f"| {row['a1']:.3f} | {row['abs_rel'] / base['constant']['abs_rel']:.3f} | {row['seconds']:.0f} |")
    untrained = {r["depth_net"]: r["metrics"]["baselines"]["untrained"] for r in results}
    for name, m in [("constant depth map", base["constant"])] + [(f"untrained {net}, 0 steps", m)
                                                                 for net, m in untrained.items()]:
        lines.append(f"| - | {name} | - | {m['abs_rel']:.4f} | - | {m['a1']:.3f} | "
                     f"{m['abs_rel'] / base['constant']['abs_rel']:.3f} | - |")
    lines += ["", "Held-out AbsRel after each epoch (batches: AbsRel):", ""]
    lines += [f"- {r['preset']} seed {r['seed']}: " + ", ".join(f"{s}: {v:.4f}" for s, v in r["curve"])
              for r in results]
    for key, table in scales.items():
        s_r = [s * r for s, r in table.values()]
        corr = (f"{np.corrcoef([s for s, _ in table.values()], [1 / r for _, r in table.values()])[0, 1]:.3f}"
                if len(table) > 2 else "n/a")
        lines += ["", f"AlignNet scale of {key} per training room (s: learned, r = |k t_cp| / |t_gt|: the true ratio "
                      f"left after --coarse_depth normalisation; consistency needs s r = D_net / D_gt):", "",
                  "| room | s | r | s r |", "|---|---|---|---|"]
        lines += [f"| {room} | {s:.4f} | {r:.4f} | {s * r:.4f} |" for room, (s, r) in table.items()]
        lines += ["", f"Spread (std/mean) across rooms: r {spread([r for _, r in table.values()]):.3f}, "
                      f"s {spread([s for s, _ in table.values()]):.3f}, s r {spread(s_r):.3f}; correlation of s "
                      f"with 1/r {corr}."]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", nargs="+", default=list(PRESETS), choices=tuple(train.PRESETS))
    parser.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS))
    parser.add_argument("--num_epochs", type=int, default=None, help="default: the main job's")
    parser.add_argument("--workers", type=int, default=2, help="runs trained at once, one torch thread each")
    parser.add_argument("--raw_b", action=argparse.BooleanOptionalAction, default=True,
                        help="also train row b in COLMAP's raw units (--coarse_depth 0)")
    parser.add_argument("--log_dir", default=os.path.join(REPO, "runs", "learning"))
    parser.add_argument("--results", default=RESULTS_FILE)
    parser.add_argument("--plot", default=PLOT_FILE)
    return parser.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    fields = {} if args.num_epochs is None else {"num_epochs": args.num_epochs}
    start = time.time()
    train.prepare_data(train.make_config(dict(log_dir=args.log_dir, **fields)), train.FULL)  # render, COLMAP: once
    jobs = [(preset, preset, seed, args.log_dir, fields) for seed in args.seeds for preset in args.presets]
    if args.raw_b:  # row b in COLMAP's own units: what the per-sequence normalisation (--coarse_depth) prevents
        jobs += [(RAW_B, "b", seed, args.log_dir, {**fields, "coarse_depth": 0.0}) for seed in args.seeds]
    jobs.sort(key=lambda job: not train.PRESETS[job[1]].isd)  # the longest (ISD) runs first
    results = []
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        for result in pool.imap_unordered(run_job, jobs):
            results.append(result)
            print(f"{result['preset']} seed {result['seed']}: held-out AbsRel {result['metrics']['abs_rel']:.4f} "
                  f"in {result['seconds']:.0f} s", flush=True)
    order = list(PRESETS) + [RAW_B]
    results.sort(key=lambda r: (order.index(r["preset"]) if r["preset"] in order else len(order), r["seed"]))
    scales = {f"{r['preset']} seed {r['seed']}": r["scales"] for r in results
              if "scales" in r and r["seed"] == args.seeds[0]}
    command = "python -m benchmarks.learning " + " ".join(sys.argv[1:] if argv is None else argv)
    write_results(args.results, results, summary_rows(results), scales, command.strip(), time.time() - start)
    plot_curves(results, results[0]["metrics"]["baselines"], args.plot)
    with open(args.results) as f:
        print(f.read())


if __name__ == "__main__":
    main()
