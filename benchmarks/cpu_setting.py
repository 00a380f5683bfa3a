"""The search behind train.CPU_SETTING: which learning rate, schedule, batch size, image size and number of epochs
let the full method (preset o, Zhao et al., "GasMono", ICCV 2023, Sec. 4.1's networks at a CPU's budget) learn
most within the main job's 15 minutes on 2 CPU cores. Chosen on the validation rooms only.

Two stages, each a set of candidates trained by `train.train` (the main job's code path) on the main job's rooms
and cached COLMAP poses, 2 at a time with one torch thread each:
  * screen -- short runs at equal wall time (`SCREEN`): 2 epochs of batch 8 at 64x96, and as many batches of the
    other batch and image sizes as take the same time (the step times measured on this machine, STEP_SECONDS);
    ISD's second iteration off, so that the axes are compared on one iteration per batch;
  * final -- the best candidates at the main job's full budget (`full_budget`), ISD's second iteration in the last
    epoch, with 2 seeds each: their validation AbsRel picks CPU_SETTING; the held-out test rooms give the final
    numbers only.
Each finished run is kept as <log_dir>/<name>_seed<k>.json and reused by the next invocation.

Usage, from the repository root:
    python -m benchmarks.cpu_setting --stage screen         # writes its section of benchmarks/cpu_setting_results.md
    python -m benchmarks.cpu_setting --stage final --candidates b8-lr1e-3-cos b4-lr1e-4-exp --seeds 0 1
"""
import argparse
import contextlib
import multiprocessing
import os
import sys
import time

import torch

try:
    import train
except ModuleNotFoundError as error:  # `python benchmarks/cpu_setting.py` puts benchmarks/, not the repo, on the path
    raise SystemExit(f"benchmarks/cpu_setting.py: cannot import the modules ({error}); run it from the repository "
                     f"root as `python -m benchmarks.cpu_setting`") from error

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS_FILE = os.path.join(REPO, "benchmarks", "cpu_setting_results.md")
# Seconds per ISD step of preset o (mpvit_tiny, fp32, 2 threads; `python -m benchmarks.train_speed --sizes 64x96
# 96x128 --presets o --mpvit mpvit_tiny --batch_size B`, AMD EPYC, AVX2 only): what makes the screen's budgets equal.
STEP_SECONDS = {(4, 64, 96): 1.89, (8, 64, 96): 2.84, (8, 96, 128): 5.66}
SCREEN_STEPS = 188  # 2 epochs of the 753 registered training items at batch 8
NO_ISD = dict(isd_start_epoch=100)  # one iteration per batch (Algorithm 1's second one off)
COSINE = dict(lr_schedule="cosine", warmup_steps=20)
EXPONENTIAL = dict(lr_schedule="exponential", warmup_steps=0)  # the paper's per-epoch decay (lr_gamma 0.9)


def equal_time(batch_size, height=64, width=96):
    """Config fields of a screening budget: the batches of this size that take SCREEN_STEPS batches of 8 at 64x96."""
    steps = round(SCREEN_STEPS * STEP_SECONDS[(8, 64, 96)] / STEP_SECONDS[(batch_size, height, width)])
    return dict(batch_size=batch_size, height=height, width=width, max_steps=steps, num_epochs=3, **NO_ISD)


SCREEN = {  # name: Config fields over the main job's (preset o, mpvit_tiny); every field searched is explicit
    "b4-lr1e-4-exp": equal_time(4) | dict(learning_rate=1e-4, **EXPONENTIAL),  # the old CPU setting's optimiser
    "b8-lr1e-4-exp": equal_time(8) | dict(learning_rate=1e-4, **EXPONENTIAL),
    "b8-lr3e-4-cos": equal_time(8) | dict(learning_rate=3e-4, **COSINE),
    "b8-lr1e-3-cos": equal_time(8) | dict(learning_rate=1e-3, **COSINE),
    "b4-lr3e-4-cos": equal_time(4) | dict(learning_rate=3e-4, **COSINE),
    "b8-96x128-lr3e-4-cos": equal_time(8, 96, 128) | dict(learning_rate=3e-4, **COSINE),
}
# The final stage's budget: the epochs of each (batch size, height, width) that fit the main job's 15 minutes on 2
# cores beside rendering and COLMAP (~4 min), ISD's second iteration (twice a batch's time) in the last epoch.
FULL_EPOCHS = {(4, 64, 96): 2, (8, 64, 96): 3, (8, 96, 128): 2}
STAGES = ("screen", "final")


def full_budget(fields):
    """A screened candidate's fields at the main job's budget: FULL_EPOCHS epochs, ISD's 2 iterations in the last."""
    epochs = FULL_EPOCHS[(fields["batch_size"], fields["height"], fields["width"])]
    kept = {k: v for k, v in fields.items() if k not in ("max_steps", "num_epochs", "isd_start_epoch")}
    return kept | dict(num_epochs=epochs, isd_start_epoch=epochs - 1)


def run_job(job):
    """Worker (module-level, spawn-safe): train.train one candidate and seed with one torch thread, its output in
    <log_dir>/<name>_seed<k>.out -> result dict: validation curve, final validation and test metrics, seconds."""
    name, fields, seed, log_dir = job
    cfg = train.make_config(dict(seed=seed, log_dir=log_dir, model_name=f"{name}_seed{seed}", threads=1,
                                 quiet=True, **fields))
    os.makedirs(log_dir, exist_ok=True)
    start = time.time()
    with open(os.path.join(log_dir, f"{cfg.model_name}.out"), "w") as out, \
            contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        metrics = train.train(cfg)
    records = train.read_log(os.path.join(log_dir, cfg.model_name, "log.jsonl"))
    val = [r["val"] for r in records if r["type"] == "epoch"]
    return dict(name=name, seed=seed, fields=fields, seconds=time.time() - start, val_curve=[v["abs_rel"] for v in val],
                val=val[-1], test=metrics, steps=records[-1]["step"])


def train_jobs(jobs, workers, cached_only=False):
    """Results of every job: those an earlier invocation saved (with the same fields) are read back, the others
    trained `workers` at a time, each saved when done; cached_only: train nothing."""
    results, todo = [], []
    for job in jobs:
        saved = train.read_json(os.path.join(job[3], f"{job[0]}_seed{job[2]}.json"))
        (results.append(saved) if saved is not None and saved["fields"] == job[1] else todo.append(job))
    if todo and not cached_only:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            for result in pool.imap_unordered(run_job, todo):
                train.write_json(os.path.join(todo[0][3], f"{result['name']}_seed{result['seed']}.json"), result)
                results.append(result)
                print(f"{result['name']} seed {result['seed']}: val AbsRel {result['val']['abs_rel']:.4f} in "
                      f"{result['seconds']:.0f} s", flush=True)
    return results


def fields_text(fields):
    return ", ".join(f"{k}={v}" for k, v in fields.items())


def write_table(path, stage, results, val_constant, command, missing=()):
    """Markdown: one row per run, sorted by validation AbsRel; test AbsRel only in the final stage; the candidates
    not run are named under it."""
    rows = sorted(results, key=lambda r: r["val"]["abs_rel"])
    test = stage == "final"
    lines = [f"## Stage {stage}", "", f"Command: `{command}`. Validation rooms (80 images); the constant depth "
             f"map scores val AbsRel {val_constant['abs_rel']:.4f}, a1 {val_constant['a1']:.3f}.", "",
             "| candidate | seed | val AbsRel | val a1 | / constant | val AbsRel per epoch | batches | seconds |"
             + (" test AbsRel | test a1 |" if test else "") + " fields |",
             "|---|---|---|---|---|---|---|---|" + ("---|---|" if test else "") + "---|"]
    for r in rows:
        curve = ", ".join(f"{v:.4f}" for v in r["val_curve"])
        lines.append(f"| {r['name']} | {r['seed']} | {r['val']['abs_rel']:.4f} | {r['val']['a1']:.3f} | "
                     f"{r['val']['abs_rel'] / val_constant['abs_rel']:.3f} | {curve} | {r['steps']} | "
                     f"{r['seconds']:.0f} |" + (f" {r['test']['abs_rel']:.4f} | {r['test']['a1']:.3f} |" if test
                                               else "") + f" {fields_text(r['fields'])} |")
    if missing:
        lines += ["", "Not run: " + ", ".join(f"{name} ({fields_text(SCREEN.get(name, {}))})" for name in missing)]
    text = "\n".join(lines) + "\n"
    old = open(path).read() if os.path.isfile(path) else "# CPU setting search (train.CPU_SETTING)\n\n"
    head, sep, tail = old.partition(f"## Stage {stage}\n")
    rest = tail[tail.find("\n## "):] if "\n## " in tail else ""
    with open(path, "w") as f:
        f.write(head.rstrip("\n") + "\n\n" + text + rest)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--stage", choices=STAGES, default="screen")
    parser.add_argument("--candidates", nargs="+", choices=tuple(SCREEN), help="screen: the candidates to run "
                        "(default all); final: the screened candidates to run at the full budget")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--workers", type=int, default=2, help="runs trained at once, one torch thread each")
    parser.add_argument("--log_dir", default=os.path.join(REPO, "runs", "cpu_setting"))
    parser.add_argument("--results", default=RESULTS_FILE)
    parser.add_argument("--cached_only", action="store_true", help="train nothing: the table of the finished runs")
    args = parser.parse_args(argv)
    names = args.candidates or list(SCREEN)
    candidates = {name: SCREEN[name] for name in names} if args.stage == "screen" else \
        {f"{name}-full": full_budget(SCREEN[name]) for name in names}
    cfg = train.make_config(dict(log_dir=args.log_dir))
    train.prepare_data(cfg, train.FULL)  # render, COLMAP: once
    val_constant = train.baselines(cfg, "val", torch.device("cpu"))["constant"]
    jobs = [(name, fields, seed, args.log_dir) for seed in args.seeds for name, fields in candidates.items()]
    results = train_jobs(jobs, args.workers, args.cached_only)
    missing = sorted({name for name, _, _, _ in jobs} - {r["name"] for r in results})
    command = "python -m benchmarks.cpu_setting " + " ".join(sys.argv[1:] if argv is None else argv)
    write_table(args.results, args.stage, results, val_constant, command.strip(), missing)
    print(open(args.results).read())


if __name__ == "__main__":
    main()
