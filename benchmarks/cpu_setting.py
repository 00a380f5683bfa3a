"""The search behind train.CPU_SETTING: which learning rate, schedule, batch size and image size let the full method
(preset o, Zhao et al., "GasMono", ICCV 2023) learn most within the main job's 15 minutes on 2 CPU cores.

Candidates train through the learning benchmark's runner on the main job's rooms, chosen on its validation rooms:
`screen` at equal wall time (`SCREEN`, from the measured STEP_SECONDS; ISD's second iteration off), then `final`,
the best at the main job's full budget (`full_budget`) or at a budget of their own (`FINAL`), 2 seeds each; the
held-out test rooms give the final numbers. Every run is fp32 (learning.PINNED), whatever `--precision auto` picks.

Numbers: one JSON per run in benchmarks/cpu_setting_runs/ (reused by the next invocation), the stage's table in
benchmarks/cpu_setting_results.md. From the repository root:
    python -m benchmarks.cpu_setting --stage screen
    python -m benchmarks.cpu_setting --stage final --candidates b8-lr1e-3-cos b4-lr1e-4-exp --seeds 0 1
"""
import argparse
import os

import torch

import train
from benchmarks import learning, provenance

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS_FILE = os.path.join(REPO, "benchmarks", "cpu_setting_results.md")
STORE = os.path.join(REPO, "benchmarks", "cpu_setting_runs")
MAIN_DATA = os.path.join("data", "synthetic")  # the main job's rooms (train.DATASET_OVERRIDES["synthetic"])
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
    "b8-lr2e-3-cos": equal_time(8) | dict(learning_rate=2e-3, **COSINE),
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
    return kept | dict(num_epochs=epochs, isd_iters=2, isd_start_epoch=epochs - 1)


# Final-stage candidates of their own, over the chosen one: a 4th epoch in place of ISD's second iteration in the
# 3rd (an ISD batch takes ~1.8 batches' time, so 4 epochs cost ~6% more), and a 4th epoch before it (~26% more)
FINAL = {"b8-lr1e-3-cos-e4-noisd": full_budget(SCREEN["b8-lr1e-3-cos"]) | dict(num_epochs=4, **NO_ISD),
         "b8-lr1e-3-cos-e4": full_budget(SCREEN["b8-lr1e-3-cos"]) | dict(num_epochs=4, isd_start_epoch=3)}


def setting_job(job):
    """Worker of learning.train_jobs: learning.run_job -> the candidate's fields, validation curve and final metrics,
    test metrics, batches and seconds."""
    result = learning.run_job(job)
    cfg = learning.job_config(job)
    records = train.read_log(os.path.join(cfg.log_dir, cfg.model_name, "log.jsonl"))
    return dict(name=job[0], seed=job[2], fields=candidate_fields(job), seconds=result["seconds"],
                val_curve=result["val"], val=[r["val"] for r in records if r["type"] == "epoch"][-1],
                test=result["metrics"], steps=records[-1]["step"], config=result["config"])


def candidate_fields(job):
    """A job's Config fields but the data folder: what a stored run is reused by."""
    return {k: v for k, v in job[4].items() if k != "data_path"}


def results_of(jobs, store, workers, cached_only):
    """Every job's stored result; those missing, or stored with other fields, trained first (unless cached_only)."""
    path = {job[:3]: os.path.join(store, f"{job[0]}_seed{job[2]}.json") for job in jobs}
    stored = {key: train.read_json(file) for key, file in path.items()}
    todo = [(job, path[job[:3]]) for job in jobs
            if stored[job[:3]] is None or stored[job[:3]]["fields"] != candidate_fields(job)]
    if todo and not cached_only:
        now = learning.current_provenance(todo[0][0][4]["data_path"])
        learning.train_jobs(todo, workers, now, worker=setting_job)
    return [r for r in map(train.read_json, path.values()) if r is not None]


def fields_text(fields):
    return ", ".join(f"{k}={v}" for k, v in fields.items())


def write_table(path, stage, results, val_constant, command, missing=()):
    """Markdown: one row per run, sorted by validation AbsRel; test AbsRel only in the final stage; the candidates
    not run are named under it. Replaces the stage's section of `path`, the other stage's kept."""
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
        lines += ["", "Not run: " + ", ".join(f"{name} ({fields_text(SCREEN.get(name, FINAL.get(name, {})))})"
                                             for name in missing)]
    old = open(path).read() if os.path.isfile(path) else "# CPU setting search (train.CPU_SETTING)\n\n"
    head, _, tail = old.partition(f"## Stage {stage}\n")
    rest = tail[tail.find("\n## "):] if "\n## " in tail else ""
    with open(path, "w") as f:
        f.write(head.rstrip("\n") + "\n\n" + "\n".join(lines) + "\n" + rest)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--stage", choices=STAGES, default="screen")
    parser.add_argument("--candidates", nargs="+", choices=tuple(SCREEN) + tuple(FINAL),
                        help="screen: the candidates to run (default all); final: the screened candidates to run at "
                        "the full budget, or FINAL's")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--workers", type=int, default=2, help="runs trained at once, one torch thread each")
    parser.add_argument("--log_dir", default=os.path.join(REPO, "runs", "cpu_setting"), help="the runs' folders")
    parser.add_argument("--store", default=STORE, help="one result JSON per (candidate, seed)")
    parser.add_argument("--results", default=RESULTS_FILE)
    parser.add_argument("--cached_only", action="store_true", help="train nothing: the table of the finished runs")
    args = parser.parse_args(argv)
    names = args.candidates or list(SCREEN)
    if args.stage == "screen":
        candidates = {name: SCREEN[name] for name in names if name in SCREEN}
    else:
        candidates = {name: FINAL[name] for name in names if name in FINAL} | \
            {f"{name}-full": full_budget(SCREEN[name]) for name in names if name in SCREEN}
    cfg = train.make_config(dict(log_dir=args.log_dir))
    train.prepare_data(cfg, train.FULL)  # render, COLMAP: once
    val_constant = train.baselines(cfg, "val", torch.device("cpu"))["constant"]
    jobs = [(name, "o", seed, args.log_dir, {**learning.PINNED, **fields, "data_path": MAIN_DATA})
            for seed in args.seeds for name, fields in candidates.items()]
    results = results_of(jobs, args.store, args.workers, args.cached_only)
    missing = sorted({job[0] for job in jobs} - {r["name"] for r in results})
    write_table(args.results, args.stage, results, val_constant, provenance.command_line("cpu_setting", argv), missing)
    print(open(args.results).read())


if __name__ == "__main__":
    main()
