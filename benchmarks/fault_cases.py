"""The faults a user meets, measured as they meet them: a cut-off video, two runs into one folder, a full disk.

  * cut:  a rendered room written as .mp4 by OpenCV (its index last) and made streamable (`benchmarks/mp4.faststart`:
          the index first, as phones and `ffmpeg -movflags faststart` write it), cut at CUT_FRACTIONS of its bytes.
          `python data.py video` on each cut: exit code, frames read and kept against the frames that decode intact
          before the cut (a kept frame past them would be invented), the lines it printed; `train.py --predict` on
          one cut.
  * lock: fault_injection's small run (preset m, 64x64) started twice one second apart into one folder; then,
          while a run trains, the same command with --resume and --eval_only into its weights; then that run killed with SIGKILL and --resume started after it; and two `poses.py` started at once on
          one dataset: how often COLMAP ran per room, and whether the cache is whole.
  * disk: the same small run with --log_dir on a real tmpfs mounted in a user namespace (`unshare -rm`, no root),
          filled to its last byte right before one chosen write (a checkpoint, a log line, a plot, metrics.json,
          a --predict depth PNG, the depth video's end): the exit code and error line, what it left (every
          checkpoint must load, no temporary file), then the filler deleted and --resume, compared bit for bit
          with an uninterrupted run.

A user's own faults, and the console of a run:

  * user:    --log_dir on a read-only tmpfs (mounted read-only in a user namespace, `unshare -rm`: root ignores
             chmod, a read-only mount it does not); the newest checkpoint's depth.pth cut to half its bytes, then
             --resume, compared bit for bit with the uninterrupted run; one training frame cut to 0 bytes and to
             half its bytes: exit code, the lines printed, whether a training step ran.
  * console: train.py running COLMAP itself on rendered rooms, some of them blank (COLMAP fails on those), then
             `poses.py` on them from the cache and with --overwrite: COLMAP's own log lines (glog's `E2026...`)
             on the console, in colmap.log, and the lines the excluded rooms take; and the time estimate of a
             run whose second epoch runs ISD's second iteration, against the epoch's measured time.

A user's own files:

  * files:   a training frame replaced by a link to a file that is gone, and a whole room's folder a relative link
             to a folder that is gone: train.py's exit code and line, whether a step ran; then a dataset whose
             folders are mode 555 (checked to refuse a new file first; as root, who ignores the mode, every command
             runs in a user namespace as uid 1000 without capabilities, `unshare --map-user`): poses.py's three
             writers there (the dataset's COLMAP cache, --out, --cpose) and train.py needing the cache there, each
             one line before COLMAP starts; then `train.py --colmap_dir` elsewhere: COLMAP runs there, training
             ends, and the dataset's files are unchanged.

Usage, from the repository root (a table per case; exit code 1 if any check failed):
    python -m benchmarks.fault_cases                  # every case
    python -m benchmarks.fault_cases --cases cut lock
"""
import argparse
import dataclasses
import errno
import os
import shutil
import signal
import subprocess
import sys
import re
import shlex
import tempfile
import time

import cv2
import numpy as np

import data
import gasmono
import poses
import train
from benchmarks import mp4
from benchmarks.fault_injection import NUM_EPOCHS, PRESET, SIZE, check_folder, compare, train_argv
from benchmarks.video_focal import write_room_video

ROOT_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CASES = ("cut", "lock", "disk", "user", "console", "files")
VIDEO_FRAMES, VIDEO_SIZE = 40, (128, 192)  # the rendered clip: 4 s at 10 fps
CUT_FRACTIONS = tuple(k / 20 for k in range(1, 20))  # of the streamable file's bytes kept: 5%, 10%, ... 95%
LOCK_WAIT_S = 120  # a run's start and first checkpoint take ~10-20 s on 2 shared cores
TMPFS_SIZE = "2g"  # the tmpfs' limit: room for the run (3 checkpoints of ~0.2 GB); the filler takes the rest
FILL_CHUNKS = (1 << 20, 1 << 12, 1)  # filler writes: MiB blocks, then pages, then bytes, each until ENOSPC
CONSOLE_ROOMS, CONSOLE_BLANK = 5, ("scene_001", "scene_003")  # 4 training rooms (1 test), 2 of them blanked
CONSOLE_FRAMES, CONSOLE_SIZE = 12, (96, 128)  # the main job's 12 frames; COLMAP registers rooms this size
FILES_ROOMS, FILES_FRAMES, FILES_SIZE, FILES_SEED = 2, 16, (128, 160), 1  # COLMAP registers the training room
WRITER_UID = 1000  # ours: the uid root's commands take in their user namespace (any but 0: the mode then applies)
GLOG_LINE = re.compile(r"^[IWEF]\d{8} \d\d:\d\d:\d\d\.\d+ +\d+ [\w.]+:\d+\] ", re.MULTILINE)  # glog's prefix
ETA_ROOMS = 3  # 2 training rooms of CONSOLE_FRAMES: 18 items, 9 batches of 2 per epoch
DISK_TRIALS = (("checkpoint", 1), ("checkpoint", 3), ("log", 6), ("plot", 2), ("metrics", 1), ("png", 5),
               ("video", 1))  # (write filled before, its index among the run's writes of that kind)


def python(*args, fault=None, cwd=ROOT_DIR):
    """Run `python ARGS` (or, with a fault, train.main under it) -> (exit code, output, seconds)."""
    if fault is not None:
        args = ("-c", f"from benchmarks import fault_cases as f; f.child({list(args)!r}, {fault!r})")
    start = time.time()
    result = subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=cwd,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    return result.returncode, result.stdout + result.stderr, time.time() - start


def error_lines(output):
    return [line for line in output.splitlines() if ": error: " in line]


def cell(text, width=160):
    return text.replace("|", "/")[:width]


# ---------------------------------------------------------------------------
# cut: a cut-off video

def opencv_frames(path):
    """Every frame OpenCV's default reader returns (BGR), the ground truth beside data.VideoFrames."""
    capture, frames = cv2.VideoCapture(path), []
    while True:
        ok, bgr = capture.read()
        if not ok:
            return frames
        frames.append(bgr)


def intact_frames(path, whole):
    """Leading frames of `path` that decode exactly as those of `whole`."""
    intact = 0
    for a, b in zip(opencv_frames(whole), opencv_frames(path)):
        if not np.array_equal(a, b):
            break
        intact += 1
    return intact


def cut_row(name, path, whole, work):
    """`data.py video` on one file -> a table row and whether it passed."""
    out = os.path.join(work, "frames_" + name)
    code, output, seconds = python("data.py", "video", "--video", path, "--out", out, "--min_motion", "0")
    intact = intact_frames(path, whole)
    read = re.search(r"read (\d+) frames", output)
    frames_txt = os.path.join(out, os.path.splitext(os.path.basename(path))[0], data.FRAMES_TXT)
    kept = [index for _, index, _ in data.read_frames_txt(frames_txt)] if os.path.isfile(frames_txt) else []
    invented = [index for index in kept if index >= intact]
    read = int(read.group(1)) if read else 0
    ok = not invented and (code == 0) == (intact >= data.MIN_KEPT_FRAMES) and read == intact
    ok = ok and len(error_lines(output)) == (1 if code else 0) and (code or intact == VIDEO_FRAMES
                                                                   or "ended early" in output)
    lines = " / ".join(line for line in output.strip().splitlines() if "ended early" in line or "error" in line)
    return (f"| {name} | {code} | {intact} | {read} | {len(kept)} | {len(invented)} | {seconds:.1f} | {cell(lines)} |",
            ok)


def predict_row(path, whole, work):
    """`train.py --predict` on a cut file with an untrained network's weights folder."""
    folder = os.path.join(work, "weights")
    cfg = train.make_config(dict(preset="a", height=VIDEO_SIZE[0], width=VIDEO_SIZE[1], data_path=folder))
    nets = train.build_nets(cfg, train.PRESETS["a"], depth_only=True)
    gasmono.save_model_folder(folder, train.checkpoint_modules(nets), *VIDEO_SIZE)
    train.write_json(os.path.join(folder, "config.json"), dataclasses.asdict(cfg))
    out = os.path.join(work, "predict")
    code, output, seconds = python("train.py", "--predict", path, "--load_weights_folder", folder, "--out", out)
    stem = os.path.splitext(os.path.basename(path))[0]
    pngs = len(os.listdir(os.path.join(out, stem + "_depth"))) if code == 0 else 0
    video = len(list(data.VideoFrames(os.path.join(out, stem + "_depth.mp4")))) if code == 0 else 0
    intact = intact_frames(path, whole)
    ok = code == 0 and pngs == video == intact and "ended early" in output
    last = next((line for line in output.splitlines() if line.startswith("wrote depth")), output[-150:])
    return (f"| --predict {os.path.basename(path)} | {code} | {intact} | {pngs} PNGs, {video} video frames | | "
            f"| {seconds:.1f} | {cell(last)} |"), ok


def run_cut(work):
    sequence = data.render_sequence([0, 0], VIDEO_FRAMES, *VIDEO_SIZE)
    original = os.path.join(work, "room.mp4")
    write_room_video(original, sequence)
    raw = open(original, "rb").read()
    whole = os.path.join(work, "whole.mp4")
    open(whole, "wb").write(mp4.faststart(raw))
    files = {"index last, cut at 0.5": (original, raw[:len(raw) // 2])}
    streamable = open(whole, "rb").read()
    files.update({f"streamable, cut at {f}": (whole, streamable[:int(f * len(streamable))]) for f in CUT_FRACTIONS})
    rows, passed = [], []
    for k, (name, (_, cut)) in enumerate(files.items()):
        path = os.path.join(work, f"cut{k}.mp4")
        open(path, "wb").write(cut)
        row, ok = cut_row(name, path, whole if "streamable" in name else original, work)
        rows.append(row)
        passed.append(ok)
    row, ok = predict_row(os.path.join(work, f"cut{len(files) // 2}.mp4"), whole, work)  # cut at 45%
    rows.append(row)
    passed.append(ok)
    print(f"cut-off video ({VIDEO_FRAMES} frames, {VIDEO_SIZE[1]}x{VIDEO_SIZE[0]}, mp4v):\n"
          "| file | exit | frames intact before the cut | frames read | kept | kept past the intact ones | seconds | "
          "what it said |\n|---|---|---|---|---|---|---|---|\n" + "\n".join(rows))
    return all(passed)


# ---------------------------------------------------------------------------
# lock: two runs into one folder, a live run's folder, a dead run's lock, two COLMAP processes

def start(args):
    return subprocess.Popen([sys.executable, *args], cwd=ROOT_DIR, env=dict(os.environ, OMP_NUM_THREADS="1"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def run_argv(root, log_dir, *extra):
    return ["train.py", *train_argv(root, log_dir, resume=False), *extra]


def refused(argv):
    """A train.py command expected to be refused -> (exit code, output, the process's seconds, train.main's)."""
    code = (f"import sys, time, train; start = time.time(); code = train.main({argv[1:]!r}); "
            f"print(f'train.main: {{time.time() - start:.3f}} s'); sys.exit(code)")
    exit_code, output, seconds = python("-c", code)
    in_main = re.search(r"train.main: ([0-9.]+) s", output)
    return exit_code, output, seconds, float(in_main.group(1)) if in_main else float("nan")


def two_runs_one_second_apart(root, work):
    """The same command twice, seeds 0 and 1, one second apart -> (row, ok)."""
    log_dir = os.path.join(work, "two")
    first = start(run_argv(root, log_dir, "--seed", "0"))
    time.sleep(1.0)
    second_code, second_output, seconds, in_main = refused(run_argv(root, log_dir, "--seed", "1"))
    first_output = first.communicate()[0]
    run_dir = os.path.join(log_dir, "run")
    folders = sorted(os.listdir(log_dir))
    complete = sorted(train.checkpoints(os.path.join(run_dir, "models"))) == list(range(NUM_EPOCHS))
    ok = first.returncode == 0 and second_code == 1 and folders == ["run"] and complete \
        and f"in use by process {first.pid}" in second_output and not check_folder(run_dir)
    return (f"| two fresh runs 1 s apart | first {first.returncode}, second {second_code} ({seconds:.1f} s, "
            f"{in_main:.3f} s in train.main) | "
            f"{folders}, {len(train.checkpoints(os.path.join(run_dir, 'models')))} checkpoints | "
            f"{cell(' / '.join(error_lines(second_output)) or first_output[-100:])} |"), ok


def wait_for_checkpoint(process, run_dir):
    for _ in range(LOCK_WAIT_S * 10):
        if train.checkpoints(os.path.join(run_dir, "models")) or process.poll() is not None:
            return
        time.sleep(0.1)


def into_a_live_run(root, work):
    """While a run trains: the same command, --resume, --eval_only into its weights; then SIGKILL and --resume."""
    log_dir = os.path.join(work, "live")
    run_dir = os.path.join(log_dir, "run")
    first = start(run_argv(root, log_dir, "--num_epochs", "50"))
    wait_for_checkpoint(first, run_dir)
    weights = os.path.join(run_dir, "models", "weights_0")
    tries = {"same command": run_argv(root, log_dir), "--resume": run_argv(root, log_dir, "--resume"),
             "--eval_only": ["train.py", "--eval_only", "--load_weights_folder", weights, "--data_path", root]}
    rows, passed = [], []
    for name, argv in tries.items():
        code, output, seconds, in_main = refused(argv)
        lines = error_lines(output)
        ok = code == 1 and len(lines) == 1 and f"in use by process {first.pid}" in lines[0]
        ok = ok and sorted(os.listdir(log_dir)) == ["run"] and first.poll() is None
        rows.append(f"| {name} into the live run | {code} ({seconds:.1f} s, {in_main:.3f} s in train.main) | "
                    f"{sorted(os.listdir(log_dir))} | "
                    f"{cell(' / '.join(lines))} |")
        passed.append(ok)
    first.send_signal(signal.SIGKILL)
    first.wait()
    code, output, seconds = python(*run_argv(root, log_dir, "--resume"))
    ok = code == 0 and "resuming from" in output and not check_folder(run_dir)
    resumed = next((line for line in output.splitlines() if "resuming from" in line), output[-100:])
    rows.append(f"| --resume after a SIGKILL of the run | {code} ({seconds:.1f} s) | {sorted(os.listdir(log_dir))} | "
                f"{cell(resumed)} |")
    return rows, passed + [ok]


def two_colmap_processes(root, work):
    """Two `poses.py` at once on one dataset -> (row, ok): each room computed once, the cache whole."""
    dataset = os.path.join(work, "colmap_data")
    shutil.copytree(root, dataset)
    shutil.rmtree(os.path.join(dataset, "colmap"), ignore_errors=True)
    argv = ["poses.py", "--data", "synthetic", "--data_path", dataset, "--num_threads", "1"]
    start_time = time.time()
    processes = [start(argv), start(argv)]
    outputs = [p.communicate()[0] for p in processes]
    seconds = time.time() - start_time
    cached = [next(line for line in out.splitlines() if "taken from the cache" in line) for out in outputs]
    rooms = poses.dataset_scenes(dataset)
    summaries = [poses.read_summary(poses.scene_output_dir(dataset, room)) for room in rooms]
    whole = all(s is not None and s["registered"] == os.path.isfile(
        os.path.join(poses.scene_output_dir(dataset, room), poses.POSES_NAME)) for room, s in zip(rooms, summaries))
    fresh = sum(int(line.split("(")[1].split()[0]) for line in cached)  # rooms each took from the cache
    ok = whole and all(p.returncode in (0, 1) for p in processes) and fresh == len(rooms)
    return (f"| two poses.py at once, {len(rooms)} rooms | {[p.returncode for p in processes]} ({seconds:.1f} s) | "
            f"COLMAP ran {2 * len(rooms) - fresh} times for {len(rooms)} rooms, cache whole: {whole} | "
            f"{cell(' / '.join(cached))} |"), ok


def run_lock(root, work):
    _, _, imports = python("-c", "import train")  # a refused run's time is mostly this: its imports
    rows, passed = [], []
    for row, ok in [two_runs_one_second_apart(root, work), two_colmap_processes(root, work)]:
        rows.append(row)
        passed.append(ok)
    live_rows, live_passed = into_a_live_run(root, work)
    print(f"one run per folder (`python -c 'import train'` alone: {imports:.1f} s):\n"
          "| case | exit codes (seconds) | left in the log folder | what it said |\n"
          "|---|---|---|---|\n" + "\n".join(rows + live_rows))
    return all(passed + live_passed)


# ---------------------------------------------------------------------------
# disk: a real full disk (tmpfs in a user namespace)

def fill_disk(path):
    """Write `path` until the disk holds not one more byte."""
    with open(path, "wb", buffering=0) as f:
        for size in FILL_CHUNKS:
            block = bytes(size)
            try:
                while True:
                    f.write(block)
            except OSError as error:
                if error.errno != errno.ENOSPC:
                    raise


def fill_before(module, name, index, filler, when=lambda *args, **kwargs: True):
    """Make the index-th call of module.name (among those `when` accepts) fill the disk first."""
    original, calls = getattr(module, name), [0]

    def filled_first(*args, **kwargs):
        if when(*args, **kwargs):
            calls[0] += 1
            if calls[0] == index:
                fill_disk(filler)
        return original(*args, **kwargs)
    setattr(module, name, filled_first)


def child(argv, fault):
    """Entry of a run that meets a full disk: the fault armed, then train.main."""
    kind, index, filler = fault["kind"], fault["index"], fault["filler"]
    if kind == "checkpoint":
        fill_before(train, "write_checkpoint_files", index, filler)
    elif kind == "log":
        fill_before(train.JsonLog, "write", index, filler)
    elif kind == "plot":
        fill_before(train, "save_figure", index, filler)
    elif kind == "metrics":
        fill_before(train, "write_json", index, filler, when=lambda path, obj: path.endswith("metrics.json"))
    elif kind == "png":
        fill_before(data, "write_image", index, filler)
    else:  # the depth video's end: after the last PNG, before the writer finishes the file
        fill_before(train, "print_frame_progress", index, filler, when=lambda done, total, start: done == total)
    sys.exit(train.main(argv))


def disk_trial(kind, index, root, mount, reference, video):
    """One run (or --predict) meeting a full disk, then the space freed and the command rerun -> (row, ok)."""
    log_dir = tempfile.mkdtemp(dir=mount)
    filler = os.path.join(mount, "filler")
    fault = {"kind": kind, "index": index, "filler": filler}
    predict = kind in ("png", "video")
    argv = (["--predict", video, "--load_weights_folder", os.path.join(reference, "models", "weights_0"),
             "--out", log_dir] if predict else train_argv(root, log_dir, resume=False))
    code, output, _ = python(*argv, fault=fault)
    lines = error_lines(output)
    run_dir = os.path.join(log_dir, "run")
    left = check_folder(run_dir) + [os.path.relpath(os.path.join(folder, name), log_dir)
                                    for folder, dirs, files in os.walk(log_dir) for name in dirs + files
                                    if name.startswith(".tmp_")]
    os.remove(filler)  # the space freed
    again = argv if predict or not train.checkpoints(os.path.join(run_dir, "models")) else argv + ["--resume"]
    code2, output2, _ = python("train.py", *again)
    final = "predicted again" if predict and code2 == 0 else (compare(reference, run_dir) or "bit-identical") \
        if code2 == 0 else error_lines(output2)
    ok = code == 1 and len(lines) == 1 and "no space left on device" in lines[0] and not left and code2 == 0
    ok = ok and final in ("bit-identical", "predicted again")
    rerun = "the same command" if again is argv else "--resume"
    shutil.rmtree(log_dir)
    return (f"| {kind} #{index} | {code} | {cell(' / '.join(lines) or output[-150:], 1000)} | {'; '.join(left) or 'ok'} | "
            f"{rerun}: exit {code2}, {final} |"), ok


def run_disk_inside(work, mount):
    """In the user namespace: mount the tmpfs, an uninterrupted reference run, then every DISK_TRIALS case."""
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={TMPFS_SIZE}", "none", mount], check=True)
    root = os.path.join(work, "data")
    reference_dir = os.path.join(work, "reference")
    code, output, seconds = python(*run_argv(root, reference_dir))
    if code != 0:
        raise SystemExit(f"the uninterrupted reference run failed:\n{output}")
    video = os.path.join(work, "clip.mp4")
    write_room_video(video, data.render_sequence([0, 0], 12, SIZE, SIZE))
    rows, passed = [], []
    for kind, index in DISK_TRIALS:
        row, ok = disk_trial(kind, index, root, mount, os.path.join(reference_dir, "run"), video)
        rows.append(row)
        passed.append(ok)
    print(f"full disk (tmpfs of {TMPFS_SIZE}, filled right before the write; reference run {seconds:.0f} s):\n"
          "| filled before | exit | error line | left on disk | after freeing the space |\n|---|---|---|---|---|\n"
          + "\n".join(rows), flush=True)
    return all(passed)


def run_disk(work):
    """The disk case in a user namespace of its own (`unshare -rm`: root there, none here), where it may mount."""
    if shutil.which("unshare") is None:
        print("full disk: not measured: `unshare` (util-linux) is not installed")
        return False
    mount = os.path.join(work, "tmpfs")
    os.makedirs(mount)
    command = ["unshare", "-rm", sys.executable, "-m", "benchmarks.fault_cases", "--inside", work]
    result = subprocess.run(command, cwd=ROOT_DIR, env=dict(os.environ, OMP_NUM_THREADS="1"))
    return result.returncode == 0


# ---------------------------------------------------------------------------
# user: a read-only --log_dir, a truncated newest checkpoint, an empty or cut training frame

def warning_lines(output):
    return [line for line in output.splitlines() if line.startswith("warning: ")]


def raw_warnings(output):
    """Python's own warning form: `path.py:123: UserWarning: ...` and the code line under it."""
    return re.findall(r"^.*\.py:\d+: \w*Warning: .*$", output, re.MULTILINE) + \
        [line for line in output.splitlines() if line.strip().startswith("warnings.warn(")]


def read_only_log_dir(root, work):
    """train.py with --log_dir on a tmpfs mounted read-only (in a user namespace of its own) -> (row, ok)."""
    if shutil.which("unshare") is None:
        return "| --log_dir on a read-only disk | not measured: `unshare` (util-linux) is not installed | | |", False
    mount = os.path.join(work, "read_only")
    os.makedirs(mount)
    argv = [sys.executable, "train.py", *train_argv(root, os.path.join(mount, "runs"), resume=False)]
    script = f"mount -t tmpfs -o ro none {shlex.quote(mount)} && exec {shlex.join(argv)}"
    start_time = time.time()
    result = subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True, text=True, cwd=ROOT_DIR,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    output, seconds = result.stdout + result.stderr, time.time() - start_time
    lines = error_lines(output)
    ok = result.returncode == 1 and len(lines) == 1 and "cannot be written (read-only file system)" in lines[0]
    ok = ok and "--log_dir" in lines[0] and "Traceback" not in output and "training time" not in output
    return (f"| --log_dir on a read-only disk | {result.returncode} ({seconds:.1f} s) | no training step | "
            f"{cell(' / '.join(lines) or output[-150:], 1000)} |"), ok


def truncated_checkpoint(root, work):
    """The newest checkpoint's depth.pth cut to half its bytes, then --resume -> (row, ok)."""
    log_dir = os.path.join(work, "truncated")
    code, output, _ = python(*run_argv(root, log_dir))
    run_dir = os.path.join(log_dir, "run")
    reference = os.path.join(work, "truncated_reference")
    shutil.copytree(run_dir, reference)
    depth = os.path.join(run_dir, "models", f"weights_{NUM_EPOCHS - 1}", "depth.pth")
    raw = open(depth, "rb").read()
    open(depth, "wb").write(raw[:len(raw) // 2])
    code2, output2, seconds = python(*run_argv(root, log_dir, "--resume"))
    warned, raw_form = warning_lines(output2), raw_warnings(output2)
    final = compare(reference, run_dir) or ["bit-identical"] if code2 == 0 else error_lines(output2)
    resumed = next((line for line in output2.splitlines() if "resuming from" in line), "")
    ok = code == 0 and code2 == 0 and len(warned) == 1 and "skipping a damaged checkpoint" in warned[0]
    ok = ok and not raw_form and f"weights_{NUM_EPOCHS - 2} at epoch {NUM_EPOCHS - 1}" in resumed
    ok = ok and final == ["bit-identical"]
    return (f"| newest depth.pth cut to half, --resume | {code2} ({seconds:.1f} s) | {'; '.join(final)} | "
            f"{cell(' / '.join(warned + raw_form + [resumed]), 1000)} |"), ok


def damaged_frame(root, work, fraction):
    """One training frame cut to `fraction` of its bytes -> (row, ok): an error before the first step."""
    dataset = os.path.join(work, f"frame_{fraction}")
    shutil.copytree(root, dataset)
    frame = os.path.join(dataset, "scene_000", "000002.jpg")  # a training frame, in no other split
    raw = open(frame, "rb").read()
    open(frame, "wb").write(raw[:int(fraction * len(raw))])
    log_dir = os.path.join(work, f"frame_runs_{fraction}")
    code, output, seconds = python(*run_argv(dataset, log_dir))
    lines = error_lines(output)
    stepped = os.path.isfile(os.path.join(log_dir, "run", "log.jsonl")) or "training time" in output
    ok = code == 1 and len(lines) == 1 and f"image {frame} is corrupt or truncated" in lines[0] and not stepped
    ok = ok and "Traceback" not in output
    said = cell(" / ".join(lines) or output[-150:], 1000)
    return (f"| a training frame cut to {fraction:.0%} of its bytes | {code} ({seconds:.1f} s) | "
            f"{'a step ran' if stepped else 'no training step'} | {said} |"), ok


def run_user(root, work):
    rows, passed = [], []
    for row, ok in [read_only_log_dir(root, work), truncated_checkpoint(root, work),
                    damaged_frame(root, work, 0.0), damaged_frame(root, work, 0.5)]:
        rows.append(row)
        passed.append(ok)
    print(f"faults met on a user's machine (fault_injection's small run: preset {PRESET}, {SIZE}x{SIZE}, "
          f"{NUM_EPOCHS} epochs):\n"
          "| fault | exit (seconds) | what it left | what it said |\n|---|---|---|---|\n" + "\n".join(rows))
    return all(passed)


# ---------------------------------------------------------------------------
# console: COLMAP's own lines, the excluded rooms, the time estimate with ISD

def blank_room(scene_dir):
    """Every frame a uniform grey: SIFT finds nothing, and COLMAP fails on the room (and logs it)."""
    for name in poses.list_frames(scene_dir):
        path = os.path.join(scene_dir, name)
        cv2.imwrite(path, np.full_like(cv2.imread(path), 128))


def excluded_lines(output):
    """The lines between the report's `sequences failed` line and its `frames registered` line, both included."""
    lines = output.splitlines()
    start = next((k for k, line in enumerate(lines) if line.startswith("sequences failed")), None)
    end = next((k for k, line in enumerate(lines) if line.startswith("frames registered")), None)
    return lines[start:end] if start is not None and end is not None else []


def console_row(name, code, output, seconds, dataset, full_list):
    """One command of the console case -> (row, ok): no glog line, the excluded rooms in <= 3 lines (or listed)."""
    glog = GLOG_LINE.findall(output)
    excluded = excluded_lines(output)
    logged = sum(len(GLOG_LINE.findall(open(os.path.join(poses.scene_output_dir(dataset, room),
                                                          poses.COLMAP_LOG_NAME)).read()))
                 for room in CONSOLE_BLANK)
    ok = code == 0 and not glog and logged > 0 and (len(excluded) == 1 + len(CONSOLE_BLANK) if full_list
                                                    else len(excluded) <= 3)
    ok = ok and all(room in output for room in CONSOLE_BLANK) == full_list
    skipped = [line for line in output.splitlines() if line.startswith("train: ") and "coarse poses" in line]
    return (f"| {name} | {code} ({seconds:.0f} s) | {len(glog)} | {logged} | {len(excluded)} | "
            f"{cell(' / '.join(excluded + skipped), 1000)} |"), ok


def colmap_console(work):
    dataset = os.path.join(work, "console_data")
    data.write_synthetic_dataset(dataset, scenes=CONSOLE_ROOMS, frames=CONSOLE_FRAMES, height=CONSOLE_SIZE[0],
                                 width=CONSOLE_SIZE[1], seed=0)
    for room in CONSOLE_BLANK:
        blank_room(os.path.join(dataset, room))
    argv = ["train.py", "--data", "synthetic", "--data_path", dataset, "--preset", "b", "--height", str(SIZE),
            "--width", str(SIZE), "--batch_size", "2", "--num_epochs", "1", "--max_steps", "2", "--num_workers", "0",
            "--threads", "1", "--log_dir", os.path.join(work, "console_runs"), "--device", "cpu"]
    rows, passed = [], []
    poses_argv = ["poses.py", "--data", "synthetic", "--data_path", dataset]
    for name, args, full_list in [("train.py, COLMAP run by it (2 workers)", argv, False),
                                  ("poses.py, from the cache", poses_argv, True),
                                  ("poses.py --overwrite --workers 2", poses_argv + ["--overwrite", "--workers", "2"],
                                   True)]:
        row, ok = console_row(name, *python(*args), dataset, full_list)
        rows.append(row)
        passed.append(ok)
    print(f"COLMAP's console ({CONSOLE_ROOMS} rendered rooms of {CONSOLE_FRAMES} frames at {CONSOLE_SIZE[1]}x"
          f"{CONSOLE_SIZE[0]}, training rooms {', '.join(CONSOLE_BLANK)} blank):\n"
          "| command | exit (seconds) | glog lines on the console | glog lines in the blank rooms' colmap.log | "
          "excluded-room lines | those lines, and train's skipped-items line |\n|---|---|---|---|---|---|\n"
          + "\n".join(rows))
    return all(passed)


def timed_lines(args):
    """Run `python ARGS`, noting when each stdout line arrived -> (exit code, [(seconds, line)])."""
    start_time = time.time()
    process = subprocess.Popen([sys.executable, *args], cwd=ROOT_DIR, env=dict(os.environ, OMP_NUM_THREADS="1"),
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    lines = [(time.time() - start_time, line.rstrip("\n")) for line in process.stdout]
    return process.wait(), lines


def estimated_seconds(line):
    """format_duration's `about 40 s` / `about 12 min` / `about 2 h 44 min` in a line -> seconds."""
    found = re.search(r"about (?:(\d+) h )?(\d+) (s|min)", line)
    hours, value, unit = int(found.group(1) or 0), int(found.group(2)), found.group(3)
    return 3600 * hours + (value if unit == "s" else 60 * value)


def isd_estimate(work):
    """A 2-epoch run of preset m (ISD) whose second epoch runs ISD's 2 iterations (--isd_start_epoch 1): the
    estimate after epoch 1 against epoch 2's measured time -> (row, ok)."""
    dataset = os.path.join(work, "eta_data")
    data.write_synthetic_dataset(dataset, scenes=ETA_ROOMS, frames=CONSOLE_FRAMES, height=SIZE, width=SIZE, seed=0)
    argv = ["train.py", "--data_path", dataset, "--preset", "m", "--height", str(SIZE), "--width", str(SIZE),
            "--batch_size", "2", "--num_epochs", "2", "--isd_start_epoch", "1", "--isd_iters", "2", "--num_workers",
            "0", "--threads", "1", "--log_dir", os.path.join(work, "eta_runs"), "--device", "cpu"]
    code, lines = timed_lines(argv)
    epochs = [(t, line) for t, line in lines if re.match(r"epoch \d+: ", line)]
    first = next((line for _, line in lines if line.startswith("training time: ")), "")
    if code != 0 or len(epochs) != 2 or "; left: " not in epochs[0][1]:
        return f"| ISD from epoch 2 | exit {code} | | | {cell(' / '.join(line for _, line in lines[-3:]))} |", False
    predicted, measured = estimated_seconds(epochs[0][1]), epochs[1][0] - epochs[0][0]
    rate = float(re.search(r"at ([0-9.]+) s/", epochs[0][1]).group(1))
    batches = int(re.search(r"x (\d+) batches", epochs[0][1]).group(1))
    ok = abs(predicted - measured) <= 0.25 * measured  # ours: within 25%; the formula before counted one iteration
    return (f"| ISD's 2 iterations from epoch 2 | {predicted} s | {measured:.1f} s | {batches * rate:.0f} s | "
            f"{cell(first + ' / ' + epochs[0][1], 1000)} |"), ok


def run_console(work):
    passed = [colmap_console(work)]
    row, ok = isd_estimate(work)
    passed.append(ok)
    print(f"\ntime estimate (preset m, {SIZE}x{SIZE}, {ETA_ROOMS} rooms of {CONSOLE_FRAMES} frames, batch 2, "
          f"2 epochs):\n"
          "| run | epoch 2 estimated after epoch 1 | epoch 2 measured (between the epoch lines) | the old estimate "
          "(batches x rate) | what it printed |\n|---|---|---|---|---|\n" + row)
    return all(passed)


# ---------------------------------------------------------------------------
# files: frames behind broken links, a dataset on a folder that refuses writes

def broken_link_row(root, work, name, damage):
    """A copy of the dataset damaged by `damage(copy)` -> the frame or folder it broke; train.py on it -> (row, ok)."""
    dataset = os.path.join(work, f"links_{len(os.listdir(work))}")
    shutil.copytree(root, dataset)
    broken = damage(dataset)
    log_dir = os.path.join(work, f"links_runs_{len(os.listdir(work))}")
    code, output, seconds = python(*run_argv(dataset, log_dir))
    lines = error_lines(output)
    stepped = os.path.isfile(os.path.join(log_dir, "run", "log.jsonl")) or "training time" in output
    ok = code == 1 and len(lines) == 1 and broken in lines[0] and "broken link to" in lines[0] and not stepped
    ok = ok and "Traceback" not in output
    return (f"| {name} | {code} ({seconds:.1f} s) | {'a step ran' if stepped else 'no training step'} | "
            f"{cell(' / '.join(lines) or output[-150:], 1000)} |"), ok


def link_to_a_gone_file(dataset):
    frame = os.path.join(dataset, "scene_000", "000002.jpg")  # a training frame
    os.remove(frame)
    os.symlink(os.path.join(os.path.dirname(dataset), "moved_disk", "000002.jpg"), frame)
    return f"{frame}, a broken link to"


def room_linked_to_a_gone_folder(dataset):
    room = os.path.join(dataset, "scene_000")
    shutil.rmtree(room)
    os.symlink(os.path.join("..", "moved_disk", "scene_000"), room)  # relative, as `ln -s ../x` writes it
    return f"in {room}, a broken link to ../moved_disk/scene_000"


def writer_prefix():
    """The command prefix under which a mode-555 folder refuses writes: none for a user; for root (who ignores
    the mode) a user namespace where it is WRITER_UID without capabilities and still owns its files."""
    if os.geteuid() != 0:
        return []
    return ["unshare", "--user", f"--map-user={WRITER_UID}", f"--map-group={WRITER_UID}"]


def as_writer(*args):
    """`python ARGS` under writer_prefix() -> (exit code, output, seconds)."""
    start_time = time.time()
    result = subprocess.run(writer_prefix() + [sys.executable, *args], capture_output=True, text=True, cwd=ROOT_DIR,
                            env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1"))
    return result.returncode, result.stdout + result.stderr, time.time() - start_time


def tree(folder):
    return sorted(os.path.relpath(os.path.join(d, f), folder) for d, _, fs in os.walk(folder) for f in fs)


def read_only_rows(work):
    """The read-only dataset's commands -> (rows, oks), or one row saying why nothing was measured."""
    dataset, elsewhere = os.path.join(work, "read_only_data"), os.path.join(work, "writable")
    data.write_synthetic_dataset(dataset, scenes=FILES_ROOMS, frames=FILES_FRAMES, height=FILES_SIZE[0],
                                 width=FILES_SIZE[1], seed=FILES_SEED)
    before = tree(dataset)
    folders = [d for d, _, _ in os.walk(dataset)]
    for folder in folders:
        os.chmod(folder, 0o555)
    try:
        code, output, _ = as_writer("-c", f"open({os.path.join(dataset, 'probe')!r}, 'w')")
        if code == 0 or "PermissionError" not in output:
            return [f"| mode 555 | not measured: {dataset} accepted a new file from this user | | |"], [False]
        room = os.path.join(dataset, "scene_000")
        fixed = ["--intrinsics", "50", "50", "79.5", "63.5"]
        train_args = ["train.py", "--data", "synthetic", "--data_path", dataset, "--preset", "b", "--height",
                      str(SIZE), "--width", str(SIZE), "--batch_size", "2", "--num_epochs", "1", "--max_steps", "2",
                      "--num_workers", "0", "--threads", "1", "--colmap_workers", "1", "--device", "cpu",
                      "--log_dir", os.path.join(elsewhere, "runs")]
        refusals = [
            ("poses.py, the dataset's cache", ["poses.py", "--data", "synthetic", "--data_path", dataset],
             os.path.join(dataset, poses.COLMAP_DIR)),
            ("poses.py --data folder --out", ["poses.py", "--data", "folder", "--data_path", room, *fixed, "--out",
                                              os.path.join(dataset, "out")], os.path.join(dataset, "out")),
            ("poses.py --data folder --cpose", ["poses.py", "--data", "folder", "--data_path", room, *fixed, "--out",
                                                os.path.join(elsewhere, "out"), "--cpose",
                                                os.path.join(dataset, "cpose")], os.path.join(dataset, "cpose")),
            ("train.py, the cache in the dataset", train_args, os.path.join(dataset, poses.COLMAP_DIR, "scene_000"))]
        rows, oks = [], []
        for name, argv, folder in refusals:
            code, output, seconds = as_writer(*argv)
            lines = error_lines(output)
            ok = code == 1 and len(lines) == 1 and f"{folder} cannot be written (permission denied)" in lines[0]
            ok = ok and "Traceback" not in output and not os.path.exists(os.path.join(elsewhere, "out"))
            rows.append(f"| {name} | {code} ({seconds:.1f} s) | COLMAP not started: "
                        f"{not os.path.exists(os.path.join(elsewhere, 'out'))} | "
                        f"{cell(' / '.join(lines) or output[-150:], 1000)} |")
            oks.append(ok)
        cache = os.path.join(elsewhere, "colmap")
        code, output, seconds = as_writer(*train_args, "--colmap_dir", cache)
        registered = (poses.read_summary(os.path.join(cache, "scene_000")) or {}).get("registered")
        trained = os.path.isfile(os.path.join(elsewhere, "runs", "synthetic_b", "metrics.json"))
        unchanged = tree(dataset) == before
        oks.append(code == 0 and bool(registered) and trained and unchanged and f"cached in {cache})" in output)
        said = next((line for line in output.splitlines() if line.startswith("running COLMAP")), output[-150:])
        rows.append(f"| train.py --colmap_dir elsewhere | {code} ({seconds:.1f} s) | room registered in the cache "
                    f"elsewhere: {bool(registered)}, trained: {trained}, dataset unchanged: {unchanged} | "
                    f"{cell(said, 1000)} |")
        return rows, oks
    finally:
        for folder in folders:
            os.chmod(folder, 0o755)


def run_files(root, work):
    rows, passed = [], []
    for row, ok in [broken_link_row(root, work, "a training frame linked to a gone file", link_to_a_gone_file),
                    broken_link_row(root, work, "a room's folder a relative link to a gone folder",
                                    room_linked_to_a_gone_folder)]:
        rows.append(row)
        passed.append(ok)
    read_only, oks = read_only_rows(work)
    print(f"a user's own files (fault_injection's small run: preset {PRESET}, {SIZE}x{SIZE}; the read-only dataset: "
          f"{FILES_ROOMS} rooms of {FILES_FRAMES} frames at {FILES_SIZE[1]}x{FILES_SIZE[0]}, preset b):\n"
          "| case | exit (seconds) | what it left | what it said |\n|---|---|---|---|\n" + "\n".join(rows + read_only))
    return all(passed + oks)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    parser.add_argument("--inside", help=argparse.SUPPRESS)  # the disk case, in its user namespace: WORK
    args = parser.parse_args(argv)
    if args.inside:
        return 0 if run_disk_inside(args.inside, os.path.join(args.inside, "tmpfs")) else 1
    passed = []
    with tempfile.TemporaryDirectory(prefix="fault_cases_") as work:
        root = os.path.join(work, "data")
        data.write_synthetic_dataset(root, scenes=2, frames=7, height=SIZE, width=SIZE, seed=0)
        for case in args.cases:
            start_time = time.time()
            passed.append({"cut": run_cut, "lock": lambda w: run_lock(root, w), "disk": run_disk,
                           "user": lambda w: run_user(root, w), "console": run_console,
                           "files": lambda w: run_files(root, w)}[case](work))
            print(f"{case}: {'passed' if passed[-1] else 'FAILED'} in {time.time() - start_time:.0f} s\n", flush=True)
    return 0 if all(passed) else 1


if __name__ == "__main__":
    sys.exit(main())
