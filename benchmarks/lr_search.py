"""The learning rate of each network group at the CPU setting, searched so that every row of Table 1 (Zhao et al.,
"GasMono", ICCV 2023) can learn: the depth encoder (`--depth_encoder_lr`), the decoder (`--learning_rate`) and the
pose networks (`--pose_learning_rate`, `--align_learning_rate`), as the authors group them. Each candidate trains rows
a, b and o through the learning benchmark's runner, the yardsticks their own (`YARDSTICK_CANDIDATES`), scored by the
mean over rows of validation AbsRel over the constant depth map's on 40 validation rooms of their own (`VAL_RENDER`).

Numbers: one JSON per run in benchmarks/lr_search_runs/<stage>/<candidate>/ (reused by the next invocation), the
stage's table in benchmarks/lr_search_results.md. From the repository root:
    python -m benchmarks.lr_search --stage screen
    python -m benchmarks.lr_search --stage final --candidates NAME NAME --seeds 0 1
    python -m benchmarks.lr_search --cached_only      # the table from the stored runs, training nothing
"""
import argparse
import dataclasses
import os
import sys

import numpy as np
import torch

import data
import train
from benchmarks import learning, provenance

STORE = os.path.join(provenance.REPO, "benchmarks", "lr_search_runs")
RESULTS_FILE = os.path.join(provenance.REPO, "benchmarks", "lr_search_results.md")
LOG_DIR = os.path.join("runs", "lr_search")
# ours: the validation rooms a candidate is chosen on (the main job's 8 did not predict the test order of two
# candidates): 40 rooms of the main job's renderer and size from seed 1 (the main job's are seed 0), written as one
# training room and 40 "test" rooms so that train.eval_samples reads them
VAL_RENDER = dict(train.SYNTHETIC_RENDER, scenes=41, seed=1, test_scenes=40, val_scenes=0)
VAL_PATH = os.path.join(provenance.REPO, "data", "lr_search_val")
ROWS = ("a", "b", "o")  # chosen on together: PoseNet poses, raw coarse poses, the full method
STAGES = {"screen": dict(num_epochs=1, isd_start_epoch=1),  # one epoch, no ISD 2nd iteration
          "final": {},  # the CPU setting's own epochs
          # the main job's budget spent otherwise (it has ~4 minutes of headroom in 15): a fourth epoch, ISD's
          # second iteration in the last one; or 3 epochs with ISD's second iteration in the last two
          "epochs4": dict(num_epochs=4, isd_start_epoch=3), "isd_last2": dict(num_epochs=3, isd_start_epoch=1)}


def rates(encoder, decoder, pose):
    """Config fields of one candidate: the depth encoder, the depth decoder, and every pose network."""
    return dict(depth_encoder_lr=encoder, learning_rate=decoder, pose_learning_rate=pose, align_learning_rate=pose)


CANDIDATES = {  # name: (encoder, decoder, pose networks) AdamW rates
    "1e-3/1e-3/1e-3": rates(1e-3, 1e-3, 1e-3),  # today's CPU setting
    "3e-4/3e-4/3e-4": rates(3e-4, 3e-4, 3e-4),
    "1e-4/1e-4/1e-4": rates(1e-4, 1e-4, 1e-4),  # the authors' rate of every network but the encoder
    "1e-3/3e-4/3e-4": rates(1e-3, 3e-4, 3e-4),  # the decoder's sigmoid disparity saturated at 1e-3 (yardsticks)
    "1e-3/3e-4/1e-4": rates(1e-3, 3e-4, 1e-4),
    "3e-4/3e-4/1e-4": rates(3e-4, 3e-4, 1e-4),
    "1e-3/1e-3/1e-4": rates(1e-3, 1e-3, 1e-4),  # the authors' structure: the pose networks at a rate of their own
}
YARDSTICK_CANDIDATES = {f"sup {lr:g}": dict(learning_rate=lr) for lr in (1e-4, 3e-4)}


def ensure_val_rooms():
    """Render VAL_RENDER into VAL_PATH when it is not there (a temporary folder renamed when complete)."""
    if os.path.isfile(os.path.join(VAL_PATH, "test_files.txt")):
        return
    tmp = f"{VAL_PATH}.tmp_{os.getpid()}"
    data.write_synthetic_dataset(tmp, **VAL_RENDER)
    os.rename(tmp, VAL_PATH)


def search_job(job):
    """Worker of learning.train_jobs: learning.run_job, then the last checkpoint and the constant depth map scored on
    the validation rooms (VAL_RENDER): "val40", "val40_constant"; the candidate is named by the job's log folder."""
    result = learning.run_job(job)
    result["candidate"] = next(c for c in (*CANDIDATES, *YARDSTICK_CANDIDATES) if folder_name(c) ==
                               os.path.basename(job[3]))
    cfg = learning.job_config(job)
    device = torch.device("cpu")
    folder = train.last_checkpoint(os.path.join(cfg.log_dir, cfg.model_name, "models"))
    net = train.load_depth_net(dataclasses.replace(cfg, load_weights_folder=folder), device)
    val = dataclasses.replace(cfg, data_path=VAL_PATH)  # VAL_RENDER's rooms: its "test" split
    for key, model in (("val40", net), ("val40_constant", train.ConstantDisparity())):
        result[key] = train.evaluate(model, train.eval_samples(val, "test", required=True), val, device)[0]
    return result


def folder_name(candidate):
    """A candidate's name as a folder name: `1e-3/3e-4/1e-4` -> `1e-3_3e-4_1e-4`."""
    return candidate.replace("/", "_").replace(" ", "_")


def jobs_of(stage, candidates, seeds, rows=ROWS, threads=1):
    """(job, stored path, candidate) of each (candidate, row, seed): learning's jobs at learning.PINNED, a log folder
    per candidate."""
    out = []
    for candidate in candidates:
        yard = candidate in YARDSTICK_CANDIDATES
        fields = (YARDSTICK_CANDIDATES if yard else CANDIDATES)[candidate]
        for seed in seeds:
            for row in learning.SUPERVISED if yard else rows:
                preset, row_fields = learning.ROWS[row][:2]
                log_dir = os.path.join(LOG_DIR, stage, folder_name(candidate))
                job = (row, preset, seed, log_dir, {**learning.PINNED, **row_fields, **STAGES[stage], **fields,
                                                    "threads": threads})
                path = os.path.join(STORE, stage, folder_name(candidate), f"{row}_seed{seed}.json")
                out.append((job, path, candidate))
    return out


def ratio(result):
    """Validation AbsRel over the constant depth map's, on VAL_RENDER's rooms."""
    return result["val40"]["abs_rel"] / result["val40_constant"]["abs_rel"]


def test_ratio(result):
    return result["metrics"]["abs_rel"] / result["metrics"]["baselines"]["constant"]["abs_rel"]


def table(stage, jobs):
    """Markdown: one line per candidate, per row the validation ratio over seeds (and the test ratio)."""
    stored = {}
    for job, path, candidate in jobs:
        if os.path.isfile(path):
            stored.setdefault(candidate, {}).setdefault(job[0], []).append(train.read_json(path))
    rows = sorted({job[0] for job, _, _ in jobs}, key=lambda r: (r.startswith("sup"), r))
    lines = [f"### {stage}", "", "| candidate (enc/dec/pose) | " + " | ".join(
        f"{r} val40 | {r} test" for r in rows) + " | score (mean val40) | every row learns |",
        "|---|" + "---|" * (2 * len(rows) + 2)]
    for candidate, by_row in stored.items():
        cells, vals = [], []
        for r in rows:
            runs = by_row.get(r, [])
            vals += [np.mean([ratio(x) for x in runs])] if runs else []
            cells += [" / ".join(f"{ratio(x):.3f}" for x in runs) or "-",
                      " / ".join(f"{test_ratio(x):.3f}" for x in runs) or "-"]
        learns = all(ratio(x) < 1 and test_ratio(x) < 1 for runs in by_row.values() for x in runs)
        complete = len(vals) == len(rows)
        lines.append(f"| {candidate} | " + " | ".join(cells) +
                     f" | {np.mean(vals):.3f}{'' if complete else ' (partial)'} | {'yes' if learns else 'no'} |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--stage", choices=tuple(STAGES), default="screen")
    parser.add_argument("--candidates", nargs="+", default=None,
                        choices=tuple(CANDIDATES) + tuple(YARDSTICK_CANDIDATES))
    parser.add_argument("--seeds", nargs="+", type=int, default=None)
    parser.add_argument("--rows", nargs="+", default=list(ROWS),
                        choices=[name for name in learning.ROWS if name not in learning.SUPERVISED],
                        help=f"the learning benchmark's rows each candidate trains (default: {' '.join(ROWS)})")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run (1: 2 runs side by side on 2 "
                                                                 "cores; 2: one run at a time with --workers 1)")
    parser.add_argument("--cached_only", action="store_true")
    args = parser.parse_args(argv)
    candidates = args.candidates or tuple(CANDIDATES) + tuple(YARDSTICK_CANDIDATES)
    seeds = args.seeds or ((0,) if args.stage == "screen" else (0, 1))
    jobs = jobs_of(args.stage, candidates, seeds, args.rows, args.threads)
    if not args.cached_only:  # the table alone reads the stored runs, not the rooms
        data_path = learning.benchmark_data()
        ensure_val_rooms()
        todo = [(job, path) for job, path, _ in jobs if not os.path.isfile(path)]
        learning.train_jobs(todo, args.workers, learning.current_provenance(data_path) | dict(
            val_rooms=provenance.data_fingerprint(VAL_PATH)), worker=search_job)
    text = table(args.stage, jobs)
    with open(RESULTS_FILE, "w") as f:
        f.write(f"# Learning rate per network group ({args.stage} stage)\n\nCommand: "
                f"`{provenance.command_line('lr_search', argv)}`, from the "
                f"runs stored in benchmarks/lr_search_runs/ (each records its CPU). val40: AbsRel over the constant "
                f"depth map's on the 40 validation rooms (VAL_RENDER), what candidates are chosen on; test: the same "
                f"on the 16 held-out test rooms.\n\n{text}\n")
    print(text)


if __name__ == "__main__":
    sys.exit(main())
