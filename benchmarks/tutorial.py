"""Small helpers the tutorial notebooks share (Zhao et al., "GasMono", ICCV 2023, Table 1's rows step by step): the
tutorial dataset rendered once and checked on reuse (rendered again when data.py's renderer changed), a Table 1 row's config, a fixed number of training batches
through the main job's own `train.run_epoch`, and held-out scoring through `train.evaluate`. No model, loss or
measurement of its own: the notebooks teach train.py's code. Table 1 itself, measured: benchmarks/learning.py.
"""
import dataclasses
import hashlib
import json
import os
import shutil


try:
    import data
    import train
    from benchmarks import provenance
except ModuleNotFoundError as error:  # `python benchmarks/tutorial.py` puts benchmarks/, not the repo, on the path
    raise SystemExit(f"benchmarks/tutorial.py: cannot import the modules ({error}); import it from the repository "
                     f"root as `from benchmarks import tutorial`") from error

RENDER_FILE = "render.json"  # the settings a dataset folder was rendered with (ours), checked on reuse
# The tutorial notebooks' quick setting (CI): 5 training rooms (COLMAP excludes the first, almost textureless
# one) and 2 held-out rooms, rendered once into runs/tutorial/data and shared by notebooks 02-08.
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
