"""Small helpers the tutorial notebooks share (Zhao et al., "GasMono", ICCV 2023, Table 1's rows step by step): the
tutorial dataset rendered once and checked on reuse (rendered again when data.py's renderer changed), a Table 1 row's config, a fixed number of training batches
through the main job's own `train.run_epoch`, held-out scoring through `train.evaluate`, and the learning
benchmark's stored Table 1 with each row's status (`stored_table`), and three small readings the notebooks plot
(`depth_spread`, `pair_error`: Eq. 1 and 4 on one pair, `label_gain`: Algorithm 1's label against the prediction
per pixel). No model or loss of its own: the notebooks teach train.py's code. Table 1 itself, measured:
benchmarks/learning.py.
"""
import dataclasses
import hashlib
import json
import os
import re
import shutil

import numpy as np


try:
    import data
    import losses
    import poses
    import train
    from benchmarks import isolated, learning, provenance
except ModuleNotFoundError as error:  # `python benchmarks/tutorial.py` puts benchmarks/, not the repo, on the path
    raise SystemExit(f"benchmarks/tutorial.py: cannot import the modules ({error}); import it from the repository "
                     f"root as `from benchmarks import tutorial`") from error

RENDER_FILE = "render.json"  # the settings a dataset folder was rendered with (ours), checked on reuse
# The tutorial notebooks' quick setting (CI): 5 training rooms (COLMAP excludes the first, almost textureless
# one) and 2 held-out rooms, rendered once into runs/tutorial/data by notebook 02 (03-08 use the learning
# benchmark's rooms, benchmarks.learning.benchmark_data).
TUTORIAL_RENDER = dict(scenes=7, frames=20, height=128, width=160, seed=0, test_scenes=2)


def renderer_fingerprint():
    """sha1 of the code fingerprint of data.write_synthetic_dataset (benchmarks/provenance.py): what a rendered
    folder depends on besides its settings."""
    fingerprint = provenance.code_fingerprint([data.write_synthetic_dataset])
    return hashlib.sha1(json.dumps(fingerprint, sort_keys=True).encode()).hexdigest()


def ensure_dataset(root, scenes, frames, height, width, seed, test_scenes=None):
    """Render the synthetic dataset into `root` unless it is there with the same settings and renderer -> root.
    A folder rendered with other settings is an error (delete it or choose another folder); one rendered by
    another version of the renderer is stale: it is deleted and rendered again, its COLMAP poses with it."""
    settings = dict(scenes=scenes, frames=frames, height=height, width=width, seed=seed, test_scenes=test_scenes)
    saved = train.read_json(os.path.join(root, RENDER_FILE))
    if saved is not None and {key: saved.get(key) for key in settings} != settings:
        raise ValueError(f"{root} was rendered with {saved}, not {settings}; delete {root} or use another folder")
    renderer = renderer_fingerprint()
    if saved is not None and saved.get("renderer") != renderer:
        print(f"{root} was rendered by another version of data.py's renderer: rendering it again", flush=True)
        shutil.rmtree(root)
        saved = None
    if saved is None:
        data.write_synthetic_dataset(root, **settings)  # refuses a non-empty folder
        train.write_json(os.path.join(root, RENDER_FILE), dict(settings, renderer=renderer))
    return root


def make_config(preset, data_path, log_dir, **fields):
    """train.Config of one Table 1 row on the synthetic dataset at `data_path` (no loader workers)."""
    return train.make_config(dict(data="synthetic", data_path=data_path, preset=preset, log_dir=log_dir,
                                  num_workers=0, **fields))


class Records(list):
    """The step records train.run_epoch writes to its log, kept in memory."""

    def write(self, **record):
        self.append(record)


def train_steps(cfg, steps=None):
    """`steps` batches of train.run_epoch (train_batch, Algorithm 1 inside, and its non-finite guard), over
    as many epochs as the data needs, or with steps=None cfg.num_epochs whole epochs; the learning rate follows
    cfg's schedule over that many batches as in train.train, without progress bar or validation; device and
    torch threads from cfg. The synthetic default dataset is rendered and COLMAP run first where missing.
    Returns (train.Run, the logged terms of the last iteration of every batch). Raises train.NonFiniteLoss
    after cfg.max_nonfinite non-finite losses in a row."""
    cfg = dataclasses.replace(cfg, max_steps=steps or 0)
    preset = train.PRESETS[cfg.preset]
    device = train.init_distributed(cfg)[2]
    train.prepare_data(cfg, preset)
    dataset = train.training_set(cfg, preset)
    run = train.build_run(cfg, preset, device, 1)
    records = Records()
    while (not train.budget_spent(run, cfg)) if steps else (run.epoch < cfg.num_epochs):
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


def depth_spread(depth):
    """How much a depth map varies across the frame: its standard deviation over its mean (0: flat)."""
    return float(depth.std() / depth.mean())


def pair_error(item, T, depth_factor=1.0):
    """Mean photometric error (Eq. 4) of a data.MonoDataset item's first source warped into its target (Eq. 1)
    with depth_factor x its GT depth and the pose T (S,4,4), e.g. item["T_gt"] or item["T_cp"]."""
    warped = poses.warp(item["images"][1:2], depth_factor * item["depth_gt"][None], T[:1], item["K"][None],
                        item["inv_K"][None])  # (1,3,H,W)
    return losses.photometric_error(warped, item["images"][:1]).mean().item()


def label_gain(disps, best, winner, depth_gt, cfg):
    """Per pixel, the label's AbsRel against GT minus the scale-0 prediction's (negative: the label is closer),
    both median-scaled by the prediction's ratio as isolated.label_errors does, on the pixels a coarser scale won
    (NaN elsewhere): disps 4 x (B,1,H,W), best (B,1,H,W), winner (B,1,H,W), depth_gt (B,1,H,W) m -> (B,1,H,W)."""
    pred = train.to_depth(disps[0], cfg)  # (B,1,H,W)
    ratio = isolated.median_scaled(pred, depth_gt) / pred  # (B,1,H,W), one value per image
    rel = [(train.to_depth(d, cfg) * ratio - depth_gt).abs() / depth_gt for d in (disps[0], best)]  # (B,1,H,W) x2
    return (rel[1] - rel[0]).masked_fill(winner == 0, float("nan"))


POSENET_ROWS = learning.POSENET_ROWS  # PoseNet predicts R or t: no claim is read from them
POSENET_NOTE = "PoseNet not learned at this budget"  # learning.POSENET_MARK without its link


def table_status(md_path):
    """{row: status} from the status column of every table in the learning benchmark's markdown (learning.
    write_results: "current" or "stale: why"); {} when the file is missing."""
    if not os.path.isfile(md_path):
        return {}
    status, column = {}, None
    with open(md_path) as f:
        for line in f:
            cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
            if not line.startswith("|"):
                column = None
            elif cells[0] == "row" and "status" in cells:
                column = cells.index("status")
            elif column is not None and len(cells) > column and not set(cells[0]) <= set("-"):
                status[cells[0]] = cells[column]
    return status


def written_reasons(status):
    """The kinds of reason ("code", "data", "config") in a status cell of learning.write_results, e.g. "stale:
    seed 1: code (3: ...); data (renders differ)" -> {"code", "data"}."""
    words = re.sub(r"\([^()]*\)", "", status).replace("stale:", "").split(";")
    return {re.sub(r"^\s*seed \d+:", "", part).split()[0] for part in words if part.strip()}


def code_changed(result, now):
    """Whether a stored learning result's code fingerprint differs from `now` (provenance.code_fingerprint of
    learning.run_job) in any name that can change a number (learning.NO_EFFECT left out)."""
    return any(not provenance.stopped(name, learning.NO_EFFECT)
               for name in provenance.differences(result["provenance"]["code"], now))


def stored_table(json_path=None, md_path=None, names=learning.TABLE1, now=None):
    """The learning benchmark's stored results (benchmarks/learning_results.json, written with the .md beside it
    by `python -m benchmarks.learning --cached_only`) per row of `names`: [{"row", "meaning", "abs_rel" (one per
    seed), "seeds", "mean", "spread", "ratio" (to the constant depth map), "status", "posenet" (a POSENET_ROWS
    row)}]; row h is row a's runs. status: "current", "missing", or "stale (...)": the seeds whose code differs
    from this checkout's, or the reason the .md's status column gives (data, config); "; missing seed N" where a
    seed of learning.SEEDS has no result. now: this checkout's code fingerprint (computed when None)."""
    json_path = json_path or os.path.splitext(learning.RESULTS_FILE)[0] + ".json"
    md_path = md_path or learning.RESULTS_FILE
    results = train.read_json(json_path) or []
    written = table_status(md_path)
    now = now or provenance.code_fingerprint([learning.run_job], stop=learning.NO_EFFECT)
    rows = []
    for name in names:
        runs = sorted((r for r in results if r["preset"] == learning.SAME_AS.get(name, name)), key=lambda r: r["seed"])
        values = [r["metrics"]["abs_rel"] for r in runs]
        constant = runs[0]["metrics"]["baselines"]["constant"]["abs_rel"] if runs else float("nan")
        old_code = [r["seed"] for r in runs if code_changed(r, now)]
        other = [kind for kind in ("data", "config") if kind in written_reasons(written.get(name, ""))]
        reasons = ([f"code: seed {', '.join(map(str, old_code))}"] if old_code else []) + other
        status = "missing" if not runs else f"stale ({'; '.join(reasons)})" if reasons else "current"
        lacking = [seed for seed in learning.SEEDS if runs and seed not in {r["seed"] for r in runs}]
        if lacking:
            status += "; missing seed " + ", ".join(map(str, lacking))
        scale_std = [r["metrics"]["scale_std"] for r in runs]
        rows.append(dict(row=name, meaning=learning.row_meaning(name), abs_rel=values, seeds=len(values),
                         mean=float(np.mean(values)) if values else float("nan"),
                         spread=float(np.ptp(values)) if values else float("nan"),
                         ratio=float(np.mean(values)) / constant if values else float("nan"),
                         scale_std=float(np.mean(scale_std)) if runs else float("nan"),
                         scale_std_spread=float(np.ptp(scale_std)) if runs else float("nan"),
                         status=status, posenet=name in POSENET_ROWS))
    return rows


def read_claims(table):
    """Each claim of the paper (learning.PAPER_CLAIMS: better row, worse row, metric) read from stored_table's
    rows: [(claim, "better vs worse", worse - better or None, larger seed spread or None, reading)]. A claim is not
    read where a row is a PoseNet row (POSENET_NOTE), missing, or stale; a difference inside the larger seed
    spread of its two rows is not established."""
    rows = {row["row"]: row for row in table}
    readings = []
    for better, worse, metric, claim in learning.PAPER_CLAIMS:
        b, w = rows.get(better), rows.get(worse)
        pair = f"{better} vs {worse}"
        if b is None or w is None or not b["seeds"] or not w["seeds"]:
            readings.append((claim, pair, None, None, "not measured"))
            continue
        value, spread = ("mean", "spread") if metric == "abs_rel" else (metric, f"{metric}_spread")
        diff = w[value] - b[value]
        noise = max(b[spread], w[spread])
        side = "agrees" if diff > 0 else "opposite"
        if b["posenet"] or w["posenet"]:
            reading = f"not read: {POSENET_NOTE}"
        elif min(b["seeds"], w["seeds"]) < 2:
            reading = f"{side}, 1 seed: no spread yet"
        else:
            reading = f"{side}, {'beyond' if abs(diff) > noise else 'within'} the seed spread"
        if b["status"] != "current" or w["status"] != "current":
            reading += " (stale results)"
        readings.append((claim, pair, diff, noise, reading))
    return readings
