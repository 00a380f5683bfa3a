"""Kill training at random points, resume, and check that nothing was lost: the reliability check of train.py.

A tiny run (preset m: MPViT-tiny, PoseNet, ISD, so drop-path and ISD state must survive a resume) is trained
once uninterrupted as the reference. Then, trial after trial, the same run is started and killed with SIGKILL
(`kill -9`, no clean-up of any kind) at a random point of one of three kinds:
  * step:       at a random moment inside a random training step (a timer thread fires mid-computation);
  * checkpoint: inside save_checkpoint, part-way through writing one of its files (torch.save);
  * log:        half-way through writing a line of the JSON-lines log.
After every kill the run folder is inspected: each weights_N folder must be complete and loadable, config.json
must parse, and the log may end in at most one torn line. Then the run is resumed (`--resume`; started afresh
when no checkpoint exists yet), maybe killed again, until it finishes. A finished run must match the reference
bit for bit (every network file of every epoch, the log's losses, metrics.json) and hold no temporary folder.

Usage, from the repository root (prints a table of kill -> outcome; exit code 1 if any check failed):
    python -m benchmarks.fault_injection                 # 24 kills
    python -m benchmarks.fault_injection --kills 60 --seed 1
"""
import argparse
import io
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
import warnings

import torch

import data
import gasmono
import poses
import train

PRESET = "m"  # MPViT + PoseNet + ISD: needs no coarse poses, and has the most RNG and optimiser state
SIZE = 64  # the smallest input the encoders accept
NUM_EPOCHS = 3
KINDS = ("step", "checkpoint", "log")
MAX_KILLS_PER_TRIAL = 3  # a trial is killed up to this many times before it may finish
NETWORK_FILES = ("encoder.pth", "depth.pth", "pose_encoder.pth", "pose.pth")
CHECKPOINT_FILES = NETWORK_FILES + (train.OPTIMIZER_FILE, train.TRAIN_STATE_FILE, "config.json")
WALL_TIME_KEYS = ("seconds", "time_left")  # log record fields that are clock readings, different in every run


def train_flags(fields):
    """`python train.py` flags that set these Config fields: `--key value`, a bare `--key` for True. The one
    builder of train.py's argument list in benchmarks/ (fault_injection, fault_cases, gpu_check)."""
    return [word for key, value in fields.items()
            for word in ([f"--{key}"] if value is True else [f"--{key}", str(value)])]


def train_argv(root, log_dir, resume):
    flags = dict(data_path=root, height=SIZE, width=SIZE, batch_size=2, num_epochs=NUM_EPOCHS, num_workers=0,
                 preset=PRESET, threads=1, isd_start_epoch=0, log_dir=log_dir, model_name="run", device="cpu")
    return train_flags(flags) + (["--resume"] if resume else [])


# ---------------------------------------------------------------------------
# The child: train.main with one fault armed
# ---------------------------------------------------------------------------

def die():
    os.kill(os.getpid(), signal.SIGKILL)


def arm(kind, index, fraction):
    """Make the index-th event of `kind` kill this process, `fraction` of the way through it."""
    calls = {"n": 0}

    def due():
        calls["n"] += 1
        return calls["n"] == index

    if kind == "step":
        step = train.train_batch

        def killed_step(*args, **kwargs):
            if due():
                threading.Timer(fraction * 0.5, die).start()  # a step takes ~0.5-1 s here
            return step(*args, **kwargs)
        train.train_batch = killed_step
    elif kind == "checkpoint":
        save = torch.save

        def killed_save(obj, path, *args, **kwargs):
            if not due():
                return save(obj, path, *args, **kwargs)
            buffer = io.BytesIO()
            save(obj, buffer)
            with open(path, "wb") as f:  # part of the file, as a kill during the write leaves it
                f.write(buffer.getvalue()[:int(fraction * len(buffer.getvalue()))])
            die()
        torch.save = killed_save
    else:
        write = train.JsonLog.write

        def killed_write(self, **record):
            if not due():
                return write(self, **record)
            line = (json.dumps(record) + "\n").encode()  # the log file is binary and unbuffered
            self.file.write(line[:max(1, int(fraction * len(line)))])
            die()
        train.JsonLog.write = killed_write


def child(argv, fault):
    """Entry of the killed process: arm the fault (or none), run train.main."""
    if fault:
        arm(fault["kind"], fault["index"], fault["fraction"])
    sys.exit(train.main(argv))


def run_child(argv, fault=None):
    code = f"import sys, json; from benchmarks import fault_injection as f; f.child({argv!r}, {fault!r})"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    return result.returncode, result.stdout + result.stderr


# ---------------------------------------------------------------------------
# Checks
# ---------------------------------------------------------------------------

def check_folder(run_dir):
    """Problems with what a killed run left on disk (empty list: nothing half-written that counts)."""
    problems = []
    models = os.path.join(run_dir, "models")
    for name in sorted(os.listdir(models)) if os.path.isdir(models) else []:
        if name.startswith(".tmp_"):
            continue  # an unfinished write: never read as a checkpoint, removed by the next start
        folder = os.path.join(models, name)
        missing = [f for f in CHECKPOINT_FILES if not os.path.isfile(os.path.join(folder, f))]
        if missing:
            problems.append(f"{name} lacks {missing}")
            continue
        for f in CHECKPOINT_FILES[:-1]:
            try:
                gasmono.read_checkpoint(os.path.join(folder, f))
            except gasmono.CheckpointError as error:
                problems.append(str(error))
        try:
            train.read_json(os.path.join(folder, "config.json"))
        except poses.InputError as error:
            problems.append(str(error))
    log = os.path.join(run_dir, "log.jsonl")
    if os.path.isfile(log):
        try:  # the rule --resume applies: a torn last line is dropped, a bad line before it is an error
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                train.read_log(log)
        except poses.InputError as error:
            problems.append(str(error))
    return problems


def compare(reference, run_dir):
    """Differences between a finished run and the reference run (empty list: bit-identical)."""
    differences = []
    models = os.path.join(run_dir, "models")
    names = sorted(os.listdir(models))
    if names != sorted(os.listdir(os.path.join(reference, "models"))):
        return [f"models/ holds {names}"]
    for name in names:
        for f in NETWORK_FILES:
            a = torch.load(os.path.join(reference, "models", name, f), weights_only=True)
            b = torch.load(os.path.join(models, name, f), weights_only=True)
            if any(torch.is_tensor(v) and not torch.equal(v, b[k]) for k, v in a.items()):
                differences.append(f"{name}/{f} differs")
    steps = [{k: v for k, v in r.items() if k not in WALL_TIME_KEYS}
             for r in train.read_log(os.path.join(run_dir, "log.jsonl"))]
    expected = [{k: v for k, v in r.items() if k not in WALL_TIME_KEYS}
                for r in train.read_log(os.path.join(reference, "log.jsonl"))]
    if steps != expected:
        differences.append("log.jsonl records differ")
    if train.read_json(os.path.join(run_dir, "metrics.json")) != train.read_json(os.path.join(reference,
                                                                                                "metrics.json")):
        differences.append("metrics.json differs")
    return differences


# ---------------------------------------------------------------------------
# Trials
# ---------------------------------------------------------------------------

def event_counts(reference):
    """How many events of each kind an uninterrupted run has: steps, torch.save calls, log lines."""
    records = train.read_log(os.path.join(reference, "log.jsonl"))
    batches = len({(r["epoch"], r["step"]) for r in records if r["type"] == "step"})
    saves = NUM_EPOCHS * (len(CHECKPOINT_FILES) - 1)
    return {"step": batches, "checkpoint": saves, "log": len(records)}


def trial(root, work, reference, counts, rng, kills_left, rows):
    """One run, killed up to MAX_KILLS_PER_TRIAL times, resumed until it finishes; rows get one entry per kill."""
    log_dir = tempfile.mkdtemp(dir=work)
    run_dir = os.path.join(log_dir, "run")
    kills = 0
    while True:
        found = train.checkpoints(os.path.join(run_dir, "models"))
        has_checkpoint = bool(found)
        argv = train_argv(root, log_dir, resume=has_checkpoint)
        fault = None
        if kills < min(MAX_KILLS_PER_TRIAL, kills_left):
            kind = rng.choice(KINDS)
            left = (NUM_EPOCHS - (max(found) + 1 if found else 0)) / NUM_EPOCHS  # events still to come
            fault = {"kind": kind, "index": rng.randint(1, max(1, round(left * counts[kind]))),
                     "fraction": round(rng.random(), 3)}
        start = time.time()
        code, output = run_child(argv, fault)
        if code == -signal.SIGKILL:
            kills += 1
            problems = check_folder(run_dir)
            rows.append({"kill": fault, "resume": has_checkpoint, "seconds": time.time() - start,
                         "after_kill": "; ".join(problems) or "ok"})
            continue
        if code != 0:
            last = (output.strip().splitlines() or [""])[-1]
            rows.append({"kill": fault, "resume": has_checkpoint, "after_kill": f"exit {code}: {last[:200]}"})
            return kills
        if fault is not None:  # the fault point was never reached: the run finished
            rows.append({"kill": {**fault, "missed": True}, "resume": has_checkpoint, "after_kill": "not reached"})
        leftovers = [n for n in os.listdir(os.path.join(run_dir, "models")) if n.startswith(".tmp_")]
        final = compare(reference, run_dir) + ([f"left {leftovers}"] if leftovers else [])
        for row in rows[len(rows) - kills - (fault is not None):]:
            row["final"] = final or "bit-identical"
        return kills


def table(rows):
    lines = ["| # | fault armed (kind, event, fraction) | killed run | left on disk | finished run |",
             "|---|---|---|---|---|"]
    for k, row in enumerate(rows, 1):
        kill = row["kill"] or {}
        where = f"{kill.get('kind')} #{kill.get('index')} at {kill.get('fraction')}" + \
            (" (not reached)" if kill.get("missed") else "")
        lines.append(f"| {k} | {where} | {'a resume' if row['resume'] else 'a fresh start'} | {row['after_kill']} | "
                     f"{row.get('final', '-')} |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=24, help="SIGKILLs in all (at least 20 for the check)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill points")
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory() as work:
        root = os.path.join(work, "data")
        data.write_synthetic_dataset(root, scenes=2, frames=7, height=SIZE, width=SIZE, seed=0)
        reference_dir = os.path.join(work, "reference")
        start = time.time()
        code, output = run_child(train_argv(root, reference_dir, resume=False))
        if code != 0:
            raise SystemExit(f"the uninterrupted reference run failed:\n{output}")
        print(f"reference run: {time.time() - start:.0f} s", flush=True)
        reference = os.path.join(reference_dir, "run")
        counts = event_counts(reference)
        rows, kills = [], 0
        while kills < args.kills:
            kills += trial(root, work, reference, counts, rng, args.kills - kills, rows)
            print(f"{kills}/{args.kills} kills", flush=True)
    print(table(rows))
    failed = [r for r in rows if r["after_kill"] not in ("ok", "not reached") or r.get("final") != "bit-identical"]
    print(f"{kills} kills in {len(rows)} rows: {len(rows) - len(failed)} ok, {len(failed)} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
