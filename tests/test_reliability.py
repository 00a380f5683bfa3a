"""Reliability: nothing a run wrote is lost, no input crashes the process, and every error is one line that
names the file and the fix. One test (or more) per case a user meets, each checking the exit code,
the message and the files on disk, and a run killed by SIGKILL inside a checkpoint file, a log line or a step (26)."""
import contextlib
import datetime
import errno
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import warnings

import cv2
import numpy as np
import pytest
import torch

import data
import gasmono
import poses
import train
from test_train import SIZE, tiny_config, write_fake_colmap

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

ROOT_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def make_root(folder):
    """2 scenes x 7 frames at 64x64 with fake COLMAP poses (test_train's layout)."""
    data.write_synthetic_dataset(str(folder), scenes=2, frames=7, height=SIZE, width=SIZE, seed=0)
    for scene, factor in {"scene_000": 0.5, "scene_001": 2.0}.items():
        write_fake_colmap(folder, scene, factor)
    return str(folder)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return make_root(tmp_path_factory.mktemp("synthetic"))


@pytest.fixture
def own_root(tmp_path):
    """A dataset this test may damage."""
    return make_root(tmp_path / "synthetic")


@pytest.fixture(scope="module")
def weights(root, tmp_path_factory):
    """A 2-epoch preset-b run; returns its last weights folder."""
    cfg = tiny_config(root, tmp_path_factory.mktemp("runs"), preset="b", num_epochs=2, model_name="b")
    train.train(cfg)
    return os.path.join(cfg.log_dir, "b", "models", "weights_1")


def run_main(argv, capsys):
    """train.main's exit code, its stderr lines that are errors (warnings are separate lines), its stdout."""
    code = train.main(argv)
    out, err = capsys.readouterr()
    return code, [line for line in err.splitlines() if line.startswith("train.py: error:")], out


def train_argv(root, log_dir, *extra):
    return ["--data_path", root, "--height", str(SIZE), "--width", str(SIZE), "--batch_size", "2",
            "--num_workers", "0", "--preset", "b", "--log_dir", str(log_dir), "--model_name", "r",
            "--isd_start_epoch", "0", *extra]


def files_under(folder):
    return sorted(os.path.relpath(os.path.join(d, f), folder) for d, _, fs in os.walk(folder) for f in fs)


def state_of(folder):
    """{file: tensor dict} of a checkpoint's network files, for bit-identity checks."""
    return {name: torch.load(os.path.join(folder, name), weights_only=True)
            for name in ("encoder.pth", "depth.pth")}


def assert_same_weights(a, b):
    for name in a:
        for key, value in a[name].items():
            if torch.is_tensor(value):
                assert torch.equal(value, b[name][key]), f"{name}:{key}"


# 1. A rerun without --resume never deletes the earlier run --------------------------------------------------

def test_1_reruns_within_one_second_keep_every_earlier_run(root, tmp_path, capsys, monkeypatch):
    # all in the same second (datetime's formatting calls time.strftime too, with a time tuple)
    monkeypatch.setattr(train.time, "strftime", lambda fmt, *when: "20261215-000000")
    argv = train_argv(root, tmp_path, "--num_epochs", "1", "--max_steps", "1")
    for _ in range(3):
        assert run_main(argv, capsys)[0] == 0
    runs = sorted(os.listdir(tmp_path))
    assert runs == ["r", "r_20261215-000000", "r_20261215-000000_2"]
    for run in runs:
        assert os.path.isfile(tmp_path / run / "models" / "weights_0" / "depth.pth"), run


# 2. --predict never writes two inputs to one output name ----------------------------------------------------

def test_2_predict_same_stem_jpg_and_png_writes_both(weights, root, tmp_path, capsys):
    images = tmp_path / "in"
    images.mkdir()
    frame = data.read_image(os.path.join(root, "scene_001", "000003.jpg"))
    cv2.imwrite(str(images / "same.jpg"), frame[..., ::-1])
    cv2.imwrite(str(images / "same.png"), frame[:, ::-1, ::-1])  # another picture
    code, errors, _ = run_main(["--predict", str(images), "--load_weights_folder", weights,
                                "--out", str(tmp_path / "out")], capsys)
    assert code == 0 and not errors
    assert files_under(tmp_path / "out") == ["same_jpg_depth.png", "same_jpg_disp.jpeg",
                                             "same_png_depth.png", "same_png_disp.jpeg"]
    a, b = (cv2.imread(str(tmp_path / "out" / f"same_{e}_depth.png"), cv2.IMREAD_UNCHANGED) for e in ("jpg", "png"))
    assert not np.array_equal(a, b)


# 3. Evaluations of different datasets never overwrite each other: test_train's
#    test_eval_only_reproduces_the_final_metrics checks metrics_<data>.json and its dataset/weights fields.

# 4. Killed checkpoint writes, damaged checkpoints and torn logs ---------------------------------------------

def test_4_unfinished_checkpoint_folder_is_removed_on_resume(root, tmp_path, capsys):
    assert run_main(train_argv(root, tmp_path, "--num_epochs", "1"), capsys)[0] == 0
    models = tmp_path / "r" / "models"
    unfinished = models / f".tmp_weights_1_{os.getpid() + 1}"
    unfinished.mkdir()
    (unfinished / "encoder.pth").write_bytes(b"half a file")
    code, errors, _ = run_main(train_argv(root, tmp_path, "--num_epochs", "2", "--resume"), capsys)
    assert code == 0 and not errors
    assert sorted(os.listdir(models)) == ["weights_0", "weights_1"]


def test_4_a_killed_re_save_restores_the_checkpoint_it_moved_aside(tmp_path, capsys):
    models = tmp_path / "models"
    (models / "weights_1").mkdir(parents=True)
    (models / "weights_1" / "depth.pth").write_bytes(b"complete")
    os.rename(models / "weights_1", models / ".tmp_weights_1_4242_old")  # save_checkpoint's first rename ...
    (models / ".tmp_weights_1_4242").mkdir()  # ... and the new copy, killed before its rename
    train.remove_unfinished_checkpoints(str(models))
    assert files_under(models) == ["weights_1/depth.pth"]
    assert (models / "weights_1" / "depth.pth").read_bytes() == b"complete"
    assert "restored" in capsys.readouterr().out


def test_4_truncated_optimizer_state_resumes_from_the_previous_checkpoint(root, tmp_path, capsys):
    assert run_main(train_argv(root, tmp_path, "--num_epochs", "2"), capsys)[0] == 0
    last = tmp_path / "r" / "models" / "weights_1"
    uninterrupted = state_of(last)
    adam = last / train.OPTIMIZER_FILE
    adam.write_bytes(adam.read_bytes()[:100])  # truncated
    with pytest.warns(UserWarning, match=f"damaged checkpoint: {adam}"):
        code, errors, _ = run_main(train_argv(root, tmp_path, "--num_epochs", "2", "--resume"), capsys)
    assert code == 0 and not errors
    assert_same_weights(uninterrupted, state_of(last))  # epoch 1 redone from weights_0: bit-identical
    assert os.path.getsize(adam) > 100


def test_4_fp16_loss_scale_survives_a_checkpoint(root, tmp_path):
    """fp16 runs only on CUDA; the GradScaler's state is saved and loaded the same way on the CPU."""
    cfg = tiny_config(root, tmp_path, preset="b")
    run = train.build_run(cfg, train.PRESETS["b"], torch.device("cpu"), 1)
    run.scaler = torch.amp.GradScaler("cpu", init_scale=1024.0, enabled=True)
    run.scaler.scale(torch.ones(()))  # the scale is created at its first use
    run.scaler.update(512.0)  # as after an overflow
    train.save_checkpoint(str(tmp_path / "weights_0"), run, cfg)
    again = train.build_run(cfg, train.PRESETS["b"], torch.device("cpu"), 1)
    again.scaler = torch.amp.GradScaler("cpu", enabled=True)
    train.load_checkpoint(again, str(tmp_path / "weights_0"))
    assert again.scaler.get_scale() == 512.0


def test_4_torn_last_log_line_is_dropped_with_a_warning(root, tmp_path, capsys):
    assert run_main(train_argv(root, tmp_path, "--num_epochs", "1"), capsys)[0] == 0
    log = tmp_path / "r" / "log.jsonl"
    whole = log.read_text()
    log.write_text(whole + '{"type": "step", "epoch": 1, "lo')  # killed mid-write
    with pytest.warns(UserWarning, match="torn last record"):
        code, errors, _ = run_main(train_argv(root, tmp_path, "--num_epochs", "2", "--resume"), capsys)
    assert code == 0 and not errors
    records = train.read_log(str(log))
    assert [r["epoch"] for r in records if r["type"] == "epoch"] == [0, 1]
    log.write_text('{"broken\n' + whole)
    with pytest.raises(poses.InputError, match=f"{log}:1: not a JSON record"):
        train.read_log(str(log))


# 5. Bad poses and non-finite coordinates --------------------------------------------------------------------

@pytest.mark.parametrize("values", ["nan 0 0 0 0 0 0", "0 0 0 0 0 0 0", "1 0 0 0 x 0 0"])
def test_5_bad_pose_line_is_a_one_line_error_naming_file_and_line(own_root, tmp_path, capsys, values):
    path = os.path.join(own_root, poses.COLMAP_DIR, "scene_000", poses.POSES_NAME)
    lines = open(path).read().splitlines()
    lines[2] = f"{lines[2].split()[0]} {values}"
    open(path, "w").write("\n".join(lines) + "\n")
    code, errors, _ = run_main(train_argv(own_root, tmp_path, "--num_epochs", "1", "--preset", "g"), capsys)
    assert code == 1 and len(errors) == 1 and f"{path}:3: not a pose" in errors[0]
    assert not os.path.isdir(tmp_path / "r" / "models")


def test_5_warp_with_nan_pose_gives_nan_pixels_and_a_safe_backward():
    img = torch.rand(1, 3, 8, 8, requires_grad=True)
    depth = torch.full((1, 1, 8, 8), 2.0, requires_grad=True)
    K = torch.tensor([[[8.0, 0, 4, 0], [0, 8, 4, 0], [0, 0, 1, 0], [0, 0, 0, 1]]])
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = float("nan")
    out = poses.warp(img, depth, T, K, torch.linalg.inv(K))  # (1,3,8,8)
    assert torch.isnan(out).all()
    out.nan_to_num().sum().backward()  # the CPU backward of grid_sample with NaN coordinates used to segfault
    assert torch.isfinite(img.grad).all()
    T[0, 0, 3] = 1e30  # finite but absurd: capped, samples the border
    far = poses.warp(img.detach(), depth.detach(), T, K, torch.linalg.inv(K))
    border = img.detach()[..., :, -1:].expand(1, 3, 8, 8)  # x -> +inf samples the right column
    torch.testing.assert_close(far, border)


def test_5_warp_with_finite_inputs_equals_grid_sample():
    torch.manual_seed(0)
    img, depth = torch.rand(2, 3, 8, 10), torch.rand(2, 1, 8, 10) + 1
    K = torch.tensor([[10.0, 0, 5, 0], [0, 10, 4, 0], [0, 0, 1, 0], [0, 0, 0, 1]]).expand(2, 4, 4)
    T = poses.pose_from_axis_angle(torch.randn(2, 3) * 0.05, torch.randn(2, 3) * 0.1)
    grid = poses.project(poses.backproject(depth, torch.linalg.inv(K)), K, T, 8, 10)
    reference = torch.nn.functional.grid_sample(img, grid, padding_mode="border", align_corners=True)
    torch.testing.assert_close(poses.warp(img, depth, T, K, torch.linalg.inv(K)), reference)


# 6. Holes in the non-finite guard: test_train's test_non_finite_losses_skip_steps_then_abort_naming_the_batch
#    covers the counter across batches; here the flags, an all-skipped epoch and non-finite weights.

@pytest.mark.parametrize("flags, message", [
    (["--learning_rate", "inf"], "--learning_rate inf"), (["--learning_rate", "-1"], "--learning_rate -1"),
    (["--lr_gamma", "-1"], "--lr_gamma -1"), (["--lr_gamma", "1.5"], "--lr_gamma 1.5"),
])
def test_6_bad_learning_rate_flags_are_refused(root, tmp_path, capsys, flags, message):
    code, errors, _ = run_main(train_argv(root, tmp_path, *flags), capsys)
    assert code == 1 and len(errors) == 1 and message in errors[0]
    assert not os.path.exists(tmp_path / "r")


def test_6_non_finite_weights_stop_the_run_and_keep_the_good_checkpoint(root, tmp_path, capsys, monkeypatch):
    assert run_main(train_argv(root, tmp_path, "--num_epochs", "1"), capsys)[0] == 0
    good = state_of(tmp_path / "r" / "models" / "weights_0")
    step = train.train_batch

    def poisoned(nets, *args, **kwargs):
        history = step(nets, *args, **kwargs)
        with torch.no_grad():
            next(nets["depth"].parameters()).fill_(float("nan"))
        return history
    monkeypatch.setattr(train, "train_batch", poisoned)
    code, errors, _ = run_main(train_argv(root, tmp_path, "--num_epochs", "2", "--resume"), capsys)
    assert code == 1 and len(errors) == 1 and "became non-finite" in errors[0]
    assert sorted(os.listdir(tmp_path / "r" / "models")) == ["weights_0"]
    assert_same_weights(good, state_of(tmp_path / "r" / "models" / "weights_0"))


# 7. Every split and frame is checked before the first step --------------------------------------------------

@pytest.mark.parametrize("split, damage", [("val", "garbage"), ("val", "missing"), ("test", "garbage"),
                                           ("test", "missing")])
def test_7_bad_val_or_test_split_stops_before_training(own_root, tmp_path, capsys, split, damage):
    path = os.path.join(own_root, f"{split}_files.txt")
    scene, frame, _ = data.read_split(path)[0]
    if damage == "garbage":
        with open(path, "a") as f:
            f.write("scene_001 three l\n")
        expected = f"{path}:"
    else:
        os.remove(os.path.join(own_root, scene, "depth", f"{frame:06d}.png"))
        expected = os.path.join(own_root, scene, "depth", f"{frame:06d}.png")
    code, errors, _ = run_main(train_argv(own_root, tmp_path, "--num_epochs", "1"), capsys)
    assert code == 1 and len(errors) == 1 and expected in errors[0]
    assert not os.path.exists(tmp_path / "r" / "log.jsonl")  # no step was trained


def test_7_training_lines_without_frames_are_counted_per_scene(own_root, tmp_path, capsys):
    os.remove(os.path.join(own_root, "scene_000", "000000.jpg"))  # the neighbour -1 of training frame 1
    code, _, out = run_main(train_argv(own_root, tmp_path, "--num_epochs", "1", "--max_steps", "1"), capsys)
    assert code == 0 and ("train: 1 items skipped, a neighbour frame (-1, 1) absent (the first and last frames of "
                          "a sequence lack one): scene_000 (1)") in out


# 8. A mistyped --data_path: test_train's test_a_mistyped_data_path_is_an_error_not_a_new_render. Here: a render
#    killed half-way leaves no dataset folder, and the next run cleans it up and renders.

def test_8_a_killed_render_leaves_nothing_half_written(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(train, "SYNTHETIC_RENDER", dict(scenes=2, frames=7, height=SIZE, width=SIZE, seed=0))
    render = data.write_synthetic_dataset
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()  # the pid of a process that has exited

    def killed(out, **kwargs):
        render(out, **kwargs)
        os.rename(out, os.path.join("data", f"synthetic.tmp_{dead}"))  # as if the dead process had written it
        raise KeyboardInterrupt  # killed before the rename
    monkeypatch.setattr(data, "write_synthetic_dataset", killed)
    argv = ["--height", str(SIZE), "--width", str(SIZE), "--batch_size", "2", "--num_epochs", "1", "--preset", "a",
            "--max_steps", "1", "--num_workers", "0", "--log_dir", "runs"]
    with pytest.raises(KeyboardInterrupt):
        train.main(argv)
    assert os.listdir("data") == [f"synthetic.tmp_{dead}"]  # no data/synthetic that looks like a dataset
    monkeypatch.setattr(data, "write_synthetic_dataset", render)
    code, errors, out = run_main(argv, capsys)
    assert code == 0 and not errors and f"removed {os.path.join('data', f'synthetic.tmp_{dead}')}" in out
    assert os.listdir("data") == ["synthetic"] and os.path.isfile(os.path.join("data", "synthetic", "train_files.txt"))

# 9. Hints are safe to follow and work -----------------------------------------------------------------------

def test_9_corrupt_image_hint_never_suggests_overwriting_the_dataset(tmp_path):
    path = tmp_path / "000000.jpg"
    path.write_bytes(b"not a jpeg")
    with pytest.raises(poses.InputError) as error:
        data.read_image(path)
    assert str(path) in str(error.value) and "--overwrite" not in str(error.value)


@pytest.mark.parametrize("dataset", sorted(train.DATASET_SETUP))
def test_9_dataset_setup_hints_name_commands_that_exist(dataset):
    hint = train.DATASET_SETUP[dataset]
    if "`python data.py" not in hint:
        return
    command = hint.split("`")[1].split()  # python data.py SUB --flag VALUE ...
    result = subprocess.run([sys.executable, os.path.join(ROOT_DIR, "data.py"), command[2], "--help"],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    for flag in (word for word in command[3:] if word.startswith("--")):
        assert flag in result.stdout, f"{flag} is not an option of `data.py {command[2]}`"


def test_9_nyu_without_a_dataset_names_no_missing_command(tmp_path, capsys):
    code, errors, _ = run_main(["--data", "nyu", "--data_path", str(tmp_path), "--log_dir", str(tmp_path)], capsys)
    assert code == 1 and len(errors) == 1 and "train_files.txt" in errors[0]
    assert "python data.py nyu " not in errors[0]


# 10. One-line errors instead of tracebacks ------------------------------------------------------------------

def damage_jpeg(path):
    """Flip bytes in the middle of the entropy-coded data: libjpeg decodes it with a warning only."""
    raw = bytearray(open(path, "rb").read())
    for i in range(len(raw) // 2, len(raw) // 2 + 40):
        raw[i] ^= 0x5A
    open(path, "wb").write(bytes(raw))


@pytest.mark.parametrize("num_workers", ["0", "1"])
def test_10_corrupt_training_image_is_a_one_line_error(own_root, tmp_path, capsys, num_workers):
    path = os.path.join(own_root, "scene_000", "000002.jpg")
    open(path, "wb").write(b"garbage")
    argv = train_argv(own_root, tmp_path, "--num_epochs", "1") + ["--num_workers", num_workers]
    code, errors, _ = run_main(argv, capsys)
    assert code == 1 and len(errors) == 1 and f"image {path} is corrupt" in errors[0]


def test_10_unparsable_training_split_line_is_a_one_line_error(own_root, tmp_path, capsys):
    path = os.path.join(own_root, "train_files.txt")
    with open(path, "a") as f:
        f.write("scene_000\n")
    code, errors, _ = run_main(train_argv(own_root, tmp_path, "--num_epochs", "1"), capsys)
    assert code == 1 and len(errors) == 1 and f"{path}:" in errors[0] and "expected `scene frame side`" in errors[0]


def test_10_truncated_checkpoint_is_a_one_line_error(weights, root, tmp_path, capsys):
    damaged = tmp_path / "weights"
    shutil.copytree(weights, damaged)
    depth = damaged / "depth.pth"
    depth.write_bytes(depth.read_bytes()[:1000])
    code, errors, _ = run_main(["--eval_only", "--load_weights_folder", str(damaged), "--data_path", root,
                                "--out", str(tmp_path)], capsys)
    assert code == 1 and len(errors) == 1 and str(depth) in errors[0] and "truncated" in errors[0]


# 11. --predict corner cases ---------------------------------------------------------------------------------

def test_11_predict_on_an_empty_folder_is_an_error(weights, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    code, errors, _ = run_main(["--predict", str(tmp_path / "empty"), "--load_weights_folder", weights,
                                "--out", str(tmp_path / "out")], capsys)
    assert code == 1 and len(errors) == 1 and "holds no" in errors[0]
    assert not os.path.exists(tmp_path / "out")


def test_11_predict_skips_an_unreadable_image_and_fails_at_the_end(weights, root, tmp_path, capsys):
    images = tmp_path / "in"
    images.mkdir()
    for name in ("a.jpg", "c.jpg"):
        shutil.copy(os.path.join(root, "scene_001", "000003.jpg"), images / name)
    (images / "b.jpg").write_bytes(b"not an image")
    code, errors, _ = run_main(["--predict", str(images), "--load_weights_folder", weights,
                                "--out", str(tmp_path / "out")], capsys)
    assert code == 1 and len(errors) == 1 and "1 of 3 images" in errors[0] and "b.jpg" in errors[0]
    assert files_under(tmp_path / "out") == ["a_depth.png", "a_disp.jpeg", "c_depth.png", "c_disp.jpeg"]


def test_11_predict_warns_when_it_stretches_an_image(weights, tmp_path, capsys):
    path = tmp_path / "wide.png"
    cv2.imwrite(str(path), np.full((64, 2000, 3), 128, np.uint8))
    with pytest.warns(UserWarning, match="stretches it 31.2x"):
        code, _, _ = run_main(["--predict", str(path), "--load_weights_folder", weights,
                               "--out", str(tmp_path / "out")], capsys)
    assert code == 0


# 12. Silently wrong -----------------------------------------------------------------------------------------

def test_12_jpeg_damaged_in_the_middle_is_corrupt(root, tmp_path):
    path = tmp_path / "frame.jpg"
    shutil.copy(os.path.join(root, "scene_000", "000003.jpg"), path)
    data.read_image(path)  # intact: decodes silently
    damage_jpeg(path)
    assert cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_COLOR) is not None  # OpenCV alone accepts it
    with pytest.raises(poses.InputError, match="frame.jpg is corrupt.*Corrupt JPEG data"):
        data.read_image(path)


def test_12_evaluating_a_folder_as_another_preset_is_an_error(weights, root, tmp_path, capsys):
    code, errors, _ = run_main(["--eval_only", "--preset", "o", "--load_weights_folder", weights,
                                "--data_path", root, "--out", str(tmp_path)], capsys)
    assert code == 1 and len(errors) == 1 and f"--preset o, but {weights} holds weights of preset b" in errors[0]
    assert os.listdir(tmp_path) == []


def test_12_colmap_failure_is_retried_with_the_next_seed_and_recorded(tmp_path, monkeypatch):
    data.write_synthetic_dataset(str(tmp_path), scenes=1, frames=4, height=SIZE, width=SIZE, seed=0)
    seeds = []

    def flaky(image_dir, intrinsics, workdir, options):
        seeds.append(options.seed)
        summary = {"registered": False, "frames": 4, "frames_registered": 1, "seconds": 0.5, "reason": "flaky"}
        if options.seed == poses.COLMAP_SEED:
            raise poses.ColmapFailure({**summary, "image_dir": image_dir})
        fake = poses.read_poses_txt(os.path.join(image_dir, "poses_gt.txt"))
        return fake, {**summary, "registered": True, "frames_registered": 4, "reason": None}
    monkeypatch.setattr(poses, "run_colmap", flaky)
    summary = poses.process_scene(("synthetic", str(tmp_path), "scene_000", poses.ColmapOptions(), False, None))
    assert seeds == [poses.COLMAP_SEED, poses.COLMAP_SEED + 1] and summary["registered"]
    saved = poses.read_summary(poses.scene_output_dir(str(tmp_path), "scene_000"))
    assert [(a["seed"], a["registered"], a["reason"]) for a in saved["attempts"]] == [
        (poses.COLMAP_SEED, False, "flaky"), (poses.COLMAP_SEED + 1, True, None)]


# A video, a folder, a disk ----------------------------------------------------------------------------------
# 13. A cut-off video: test_video's test_a_cut_off_video_* and test_predict_on_a_cut_off_video_*.

# 14. One run per folder at a time ---------------------------------------------------------------------------

LOCK_WAIT_S = 60  # the first run's start (imports, data, its first epoch) takes ~5-10 s on 2 shared cores


def start_run(argv):
    """train.py in a process of its own, as from a second terminal."""
    code = f"import sys, train; sys.exit(train.main({argv!r}))"
    return subprocess.Popen([sys.executable, "-c", code], cwd=ROOT_DIR, env=dict(os.environ, OMP_NUM_THREADS="1"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def wait_for(condition, process):
    for _ in range(LOCK_WAIT_S * 10):
        if condition():
            return
        assert process.poll() is None, f"the first run ended with exit code {process.returncode}"
        time.sleep(0.1)
    raise AssertionError("the first run did not get there in time")


def test_14_a_second_run_into_a_live_runs_folder_stops_and_touches_nothing(root, tmp_path, capsys):
    first = start_run(train_argv(root, tmp_path, "--num_epochs", "50", "--threads", "1"))
    run = tmp_path / "r"
    try:
        wait_for(lambda: os.path.isfile(run / "models" / "weights_0" / train.TRAIN_STATE_FILE), first)
        before = sorted(os.listdir(tmp_path)), files_under(run / "models" / "weights_0")
        for extra in ([], ["--resume"]):
            code, errors, _ = run_main(train_argv(root, tmp_path, "--num_epochs", "1", *extra), capsys)
            assert code == 1 and len(errors) == 1, extra
            assert f"{run} is in use by process {first.pid}" in errors[0], errors[0]
        code, errors, _ = run_main(["--eval_only", "--load_weights_folder", str(run / "models" / "weights_0"),
                                    "--data_path", root], capsys)
        assert code == 1 and len(errors) == 1 and f"in use by process {first.pid}" in errors[0]
        assert (sorted(os.listdir(tmp_path)), files_under(run / "models" / "weights_0")) == before
        assert first.poll() is None  # still training, in its own folder
    finally:
        first.kill()  # SIGKILL: the OS drops its lock
        first.wait()
    code, errors, out = run_main(train_argv(root, tmp_path, "--num_epochs", "1", "--resume"), capsys)
    assert code == 0 and not errors and "resuming from" in out  # a dead process's lock never blocks


def test_14_a_forked_child_such_as_a_loader_worker_does_not_keep_the_lock(tmp_path):
    lock = poses.lock_folder(str(tmp_path))
    started, signal_start = os.pipe()
    child = os.fork()
    if child == 0:  # a DataLoader worker: lives on a while after its parent lets go
        os.write(signal_start, b"1")  # its fork hooks have run
        time.sleep(2)
        os._exit(0)
    os.read(started, 1)
    lock.close()  # the parent's end (a SIGKILL closes its files the same way)
    try:
        poses.lock_folder(str(tmp_path)).close()  # FolderInUse if the child still held a copy
    finally:
        os.waitpid(child, 0)


def test_14_two_colmap_processes_on_one_sequence_compute_it_once(root, tmp_path, monkeypatch):
    """Two workers (flock locks are per open file, so threads contend as processes do): one computes the
    sequence while the other waits for it, then takes its cache."""
    shutil.copytree(os.path.join(root, "scene_000"), tmp_path / "scene_000")
    computed = []

    def slow_colmap(image_dir, intrinsics, workdir, options):
        computed.append(image_dir)
        time.sleep(1.0)  # the second worker arrives while this one computes
        gt = poses.read_poses_txt(os.path.join(image_dir, "poses_gt.txt"))
        return gt, {"registered": True, "frames": len(gt), "frames_registered": len(gt), "seconds": 1.0}
    monkeypatch.setattr(poses, "run_colmap", slow_colmap)
    job = ("synthetic", str(tmp_path), "scene_000", poses.ColmapOptions(), False, None)
    results = [None, None]
    workers = [threading.Thread(target=lambda k=k: results.__setitem__(k, poses.process_scene(job))) for k in (0, 1)]
    for worker in workers:
        worker.start()
        time.sleep(0.2)
    for worker in workers:
        worker.join()
    assert len(computed) == 1 and results[1]["cached"] and not results[0].get("cached")
    assert results[1]["frames_registered"] == results[0]["frames_registered"] == 7
    assert len(poses.load_coarse_poses(str(tmp_path), "scene_000")) == 7


# 15. A full disk --------------------------------------------------------------------------------------------

TORCH_FULL_DISK = "[enforce fail at inline_container.cc:672] . unexpected pos 704 vs 598"  # measured on a full tmpfs


class FullFile:
    """A file on a full disk: every write raises ENOSPC (what the kernel says when the disk is full)."""

    def __init__(self, real):
        self.real = real

    def write(self, raw):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.real.close()

    def close(self):
        self.real.close()


def fill_disk_for(monkeypatch, suffix):
    """Writes to files whose name ends with `suffix` fail as on a full disk: atomic writes (os.fdopen of their
    temporary file) and the log's own file (train's open)."""
    fdopen, real_open = os.fdopen, open

    def full_fdopen(fd, *args, **kwargs):
        f = fdopen(fd, *args, **kwargs)
        return FullFile(f) if os.readlink(f"/proc/self/fd/{fd}").endswith(suffix) else f

    def full_open(path, *args, **kwargs):
        f = real_open(path, *args, **kwargs)
        return FullFile(f) if str(path).endswith(suffix) and set(args[:1]) & {"a", "ab", "w", "wb"} else f
    monkeypatch.setattr(os, "fdopen", full_fdopen)
    monkeypatch.setattr(train, "open", full_open, raising=False)


def test_15_a_full_disk_at_a_checkpoint_stops_in_one_line_and_resume_continues(root, tmp_path, capsys,
                                                                              monkeypatch):
    assert run_main(train_argv(root, tmp_path / "reference", "--num_epochs", "2"), capsys)[0] == 0
    assert run_main(train_argv(root, tmp_path, "--num_epochs", "1"), capsys)[0] == 0
    save = torch.save

    def full(obj, f, *args, **kwargs):
        if not isinstance(f, (str, os.PathLike)):  # in memory: poses.torch_bytes counting a checkpoint's size
            return save(obj, f, *args, **kwargs)
        with open(f, "wb") as partial:  # what a full disk leaves of the file
            partial.write(b"PK\x03\x04")
        raise RuntimeError(TORCH_FULL_DISK)
    monkeypatch.setattr(torch, "save", full)
    models = tmp_path / "r" / "models"
    code, errors, _ = run_main(train_argv(root, tmp_path, "--num_epochs", "2", "--resume"), capsys)
    assert code == 1 and len(errors) == 1
    assert f"{models / 'weights_1'}: no space left on device (the write needs " in errors[0]
    assert " MB, " in errors[0] and "free" in errors[0] and "--resume" in errors[0]
    assert sorted(os.listdir(models)) == ["weights_0"]  # the temporary folder removed
    train.load_checkpoint(train.build_run(tiny_config(root, tmp_path, preset="b"), train.PRESETS["b"],
                                          torch.device("cpu"), 1), str(models / "weights_0"))
    monkeypatch.setattr(torch, "save", save)  # space freed
    code, errors, _ = run_main(train_argv(root, tmp_path, "--num_epochs", "2", "--resume"), capsys)
    assert code == 0 and not errors
    assert_same_weights(state_of(tmp_path / "reference" / "r" / "models" / "weights_1"), state_of(models / "weights_1"))


@pytest.mark.parametrize("suffix", ["log.jsonl", "metrics.json", "depth_0.png", "config.json"])
def test_15_a_full_disk_writing_the_log_metrics_or_a_plot_stops_in_one_line(root, tmp_path, capsys, monkeypatch,
                                                                           suffix):
    fill_disk_for(monkeypatch, suffix)
    code, errors, _ = run_main(train_argv(root, tmp_path, "--num_epochs", "1"), capsys)
    assert code == 1 and len(errors) == 1
    path = next(p for p in [tmp_path / "r" / suffix, tmp_path / "r" / "plots" / suffix] if str(p) in errors[0])
    assert re.search(f"{path}: no space left on device \\(the write needs [0-9.]+ k?B, [0-9.]+ [kMG]?B free\\)",
                     errors[0]), errors[0]
    models = tmp_path / "r" / "models"
    assert not [n for n in (os.listdir(models) if models.is_dir() else []) if n.startswith(".tmp_")]
    assert not [n for n in os.listdir(path.parent) if n.startswith(".tmp_")]


@pytest.mark.parametrize("suffix", ["_depth.png", "_disp.jpeg"])
def test_15_a_full_disk_writing_a_depth_png_stops_in_one_line(weights, root, tmp_path, capsys, monkeypatch, suffix):
    fill_disk_for(monkeypatch, suffix)
    image = os.path.join(root, "scene_001", "000003.jpg")
    code, errors, _ = run_main(["--predict", image, "--load_weights_folder", weights, "--out", str(tmp_path)], capsys)
    assert code == 1 and len(errors) == 1
    assert f"{tmp_path / ('000003' + suffix)}: no space left on device (the write needs " in errors[0]
    assert "--resume" not in errors[0]


def test_15_a_full_disk_writing_the_colmap_cache_names_the_file(tmp_path, monkeypatch):
    fill_disk_for(monkeypatch, poses.POSES_NAME)
    out_dir = tmp_path / "colmap" / "scene_000"
    with pytest.raises(poses.NoSpace, match=f"{out_dir / poses.POSES_NAME}: no space left on device \\(the write "
                                            f"needs 100 B"):  # the header and one pose line
        poses.save_sequence(str(out_dir), {"000000.jpg": np.eye(4)}, {"registered": True})
    assert os.listdir(out_dir) == []  # no summary: the sequence counts as not done, and is redone


# A user's faults, the console -------------------------------------------------------------------------------
# 16. A --log_dir that cannot be written (a read-only disk: root ignores chmod, so the error is raised as the
#     kernel raises it; a file where a folder should be is real)

def read_only_below(monkeypatch, folder):
    """os.makedirs and open of anything under `folder` fail as on a read-only file system."""
    makedirs, real_open = os.makedirs, open

    def check(path):
        if os.path.abspath(path).startswith(str(folder)):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))

    def read_only_makedirs(path, *args, **kwargs):
        check(path)
        return makedirs(path, *args, **kwargs)

    def read_only_open(path, mode="r", *args, **kwargs):
        if set(mode) & set("wax+"):
            check(path)
        return real_open(path, mode, *args, **kwargs)
    monkeypatch.setattr(os, "makedirs", read_only_makedirs)
    monkeypatch.setattr(poses, "open", read_only_open, raising=False)


@pytest.mark.parametrize("fault, reason", [("read-only", "read-only file system"), ("under a file", "not a directory")])
def test_16_an_unwritable_log_dir_is_a_one_line_error_before_anything_runs(root, tmp_path, capsys, monkeypatch,
                                                                           fault, reason):
    if fault == "read-only":
        log_dir = tmp_path / "ro"
        read_only_below(monkeypatch, log_dir)
    else:
        (tmp_path / "file").write_text("")
        log_dir = tmp_path / "file" / "runs"
    monkeypatch.setattr(train, "prepare_data", lambda *args: pytest.fail("data prepared before the lock"))
    code, errors, out = run_main(train_argv(root, log_dir, "--num_epochs", "1"), capsys)
    assert code == 1 and errors == [f"train.py: error: {log_dir / 'r'} cannot be written ({reason}): pass a "
                                    f"--log_dir on a writable disk"]
    assert sorted(os.listdir(tmp_path)) == (["file"] if fault == "under a file" else [])


def test_16_a_read_only_dataset_without_its_colmap_cache_names_the_fix(root, tmp_path, monkeypatch):
    shutil.copytree(os.path.join(root, "scene_000"), tmp_path / "scene_000")  # frames, no COLMAP cache
    read_only_below(monkeypatch, tmp_path)
    monkeypatch.setattr(poses, "run_colmap", lambda *args: pytest.fail("COLMAP ran"))
    out_dir = poses.scene_output_dir(str(tmp_path), "scene_000")
    with pytest.raises(poses.NotWritable, match=f"^{out_dir} cannot be written \\(read-only file system\\): the "
                                                f"COLMAP cache is written into the dataset: pass --colmap_dir DIR on a "
                                                f"writable disk$"):
        poses.process_scene(("synthetic", str(tmp_path), "scene_000", poses.ColmapOptions(), False, None))


def test_16_predict_into_a_read_only_out_is_a_one_line_error(weights, root, tmp_path, capsys, monkeypatch):
    read_only_below(monkeypatch, tmp_path / "ro")
    image = os.path.join(root, "scene_001", "000003.jpg")
    code, errors, _ = run_main(["--predict", image, "--load_weights_folder", weights, "--out",
                                str(tmp_path / "ro" / "out")], capsys)
    assert code == 1 and errors == [f"train.py: error: {tmp_path / 'ro' / 'out'} is on a read-only disk: write "
                                    f"elsewhere (--out, --log_dir)"]


# 17. Warnings of the command lines: one line each, without Python's source path and code line

def command(*args):
    """A command line run as a user runs it -> (exit code, stdout, stderr)."""
    result = subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT_DIR,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    return result.returncode, result.stdout, result.stderr


def test_17_resume_past_a_truncated_checkpoint_warns_in_one_line(root, tmp_path, capsys):
    assert run_main(train_argv(root, tmp_path, "--num_epochs", "2"), capsys)[0] == 0
    depth = tmp_path / "r" / "models" / "weights_1" / "depth.pth"
    depth.write_bytes(depth.read_bytes()[:len(depth.read_bytes()) // 2])  # a cut-off checkpoint: half its bytes
    code, out, err = command("train.py", *train_argv(root, tmp_path, "--num_epochs", "2", "--resume"))
    assert code == 0, err
    warned = [line for line in err.splitlines() if "damaged checkpoint" in line]
    assert len(warned) == 1 and warned[0].startswith(f"warning: --resume: skipping a damaged checkpoint: {depth}")
    assert "warnings.warn" not in err and "UserWarning" not in err and not re.search(r"\.py:\d+: ", err)
    assert f"resuming from {tmp_path / 'r' / 'models' / 'weights_0'} at epoch 1" in out


def test_17_poses_py_warns_in_one_line(root):
    code = (f"import sys, warnings, poses; poses.format_report = lambda *a: warnings.warn('a note') or 'report'; "
            f"sys.exit(poses.main(['--data', 'synthetic', '--data_path', {root!r}]))")  # every scene cached
    exit_code, out, err = command("-c", code)
    assert exit_code == 0 and out == "report\n" and err.splitlines()[-1] == "warning: a note", err


# 18. An empty or cut-off frame stops the run before its first step

@pytest.mark.parametrize("cut, why", [(0, "an empty file"), (0.5, "no JPEG start or end marker")])
def test_18_an_empty_or_cut_frame_is_an_error_before_the_first_step(own_root, tmp_path, capsys, monkeypatch, cut,
                                                                    why):
    path = os.path.join(own_root, "scene_000", "000002.jpg")  # a training frame, in no other split
    raw = open(path, "rb").read()
    open(path, "wb").write(raw[:int(cut * len(raw))])
    monkeypatch.setattr(train, "train_batch", lambda *args, **kwargs: pytest.fail("a training step ran"))
    code, errors, _ = run_main(train_argv(own_root, tmp_path, "--num_epochs", "1"), capsys)
    assert code == 1 and errors == [f"train.py: error: image {path} is corrupt or truncated ({why}); replace it "
                                    f"from its source, or remove the split-file lines that use it"]


def test_18_the_frame_check_reads_every_listed_frame_and_only_those(own_root, monkeypatch):
    opened, real_open = [], open
    monkeypatch.setattr(data, "open", lambda path, *args: opened.append(path) or real_open(path, *args),
                        raising=False)
    lines = [("scene_000", 1, "l"), ("scene_000", 2, "l"), ("scene_001", 4, "l")]
    data.check_frames(own_root, lines, (0, -1, 1))  # intact frames: no error
    expected = [("scene_000", f) for f in (0, 1, 2, 3)] + [("scene_001", f) for f in (3, 4, 5)]
    assert opened == [data.Path(own_root) / scene / data.image_name(f) for scene, f in expected]


# 19 and 20. COLMAP's own log lines stay off the console; the excluded rooms in at most 3 lines

def blank_frames(scene_dir):
    """Every frame of a scene a uniform grey: SIFT finds nothing, COLMAP builds no model and logs why."""
    for name in poses.list_frames(scene_dir):
        path = os.path.join(scene_dir, name)
        cv2.imwrite(path, np.full_like(cv2.imread(path), 128))


def test_19_colmap_log_lines_go_to_its_log_file_and_the_run_says_why_in_few_lines(tmp_path, capfd):
    root = tmp_path / "data"
    data.write_synthetic_dataset(str(root), scenes=3, frames=7, height=SIZE, width=SIZE, seed=0)  # 2 train rooms
    write_fake_colmap(root, "scene_000", 1.0)
    blank_frames(str(root / "scene_001"))  # COLMAP runs on this training room only, and fails
    code = train.main(train_argv(str(root), tmp_path / "runs", "--num_epochs", "1", "--max_steps", "1",
                                 "--colmap_workers", "1"))
    out, err = capfd.readouterr()  # file descriptors 1 and 2: what C++ writes there too
    assert code == 0, err
    assert not re.search(r"^[IWEF]\d{8} ", out + err, re.MULTILINE), err  # glog's line prefix
    log = (root / poses.COLMAP_DIR / "scene_001" / poses.COLMAP_LOG_NAME).read_text()
    assert "Failed to create sparse model" in log  # COLMAP's own line, kept
    reason = poses.read_summary(str(root / poses.COLMAP_DIR / "scene_001"))["reason"]
    assert reason.startswith("COLMAP built no model (0/7 frames have SIFT features")  # the room's reason, kept
    lines = out.splitlines()
    start = lines.index("sequences failed (excluded from training): 1")
    assert lines[start + 1:start + 3] == [
        "  most often (1 of 1): COLMAP built no model: blank, textureless or unrelated frames?",
        f"  every reason: `python poses.py --data synthetic --data_path {root}` (from the cache), or "
        f"{root / poses.COLMAP_DIR / '<scene>' / poses.SUMMARY_NAME} and {poses.COLMAP_LOG_NAME} beside it"]
    assert lines[start + 3].startswith("frames registered in registered sequences: 0/7")
    assert ("train: 4 of 8 items lack coarse poses and are skipped (in 1 scenes, 1 of them excluded whole; "
            f"{root / poses.COLMAP_DIR / '<scene>' / poses.SUMMARY_NAME} says why)") in lines


def test_20_excluded_rooms_are_summarised_by_their_most_common_reason():
    reasons = ["only 5/12 frames registered with >= 50 triangulated points (42% < 70%; COLMAP posed 9; 12/12 "
               "frames have SIFT features, 30 frame pairs were verified): too little texture?",
               "COLMAP built no model (0/12 frames have SIFT features, 0 frame pairs were verified): blank?",
               "only 2/12 frames registered with >= 50 triangulated points (17% < 70%; COLMAP posed 4; 12/12 "
               "frames have SIFT features, 11 frame pairs were verified): too little texture?"]
    summaries = [{"scene": f"s{k}", "registered": False, "reason": r} for k, r in enumerate(reasons)]
    summaries.append({"scene": "s3", "registered": True})
    lines = poses.excluded_summary(summaries, "synthetic", "data/synthetic")
    assert lines[0] == ("  most often (2 of 3): only k/n frames registered with >= 50 triangulated points: too "
                        "little texture?")
    assert len(lines) == 2 and "`python poses.py --data synthetic --data_path data/synthetic`" in lines[1]
    assert poses.excluded_summary(summaries[3:], "synthetic", "data/synthetic") == []


# 21. The time estimate counts ISD's epochs at their cost: n iterations per batch from --isd_start_epoch on

def test_21_the_estimate_weighs_each_epoch_by_its_iterations_per_batch(tmp_path):
    """Hand values: 5 epochs x 10 batches, ISD's 2 iterations from epoch 2: 10 + 10 + 20 + 20 + 20 = 80
    iterations; --max_steps 25 stops in epoch 2: 10 + 10 + 5 x 2 = 30."""
    cfg = train.make_config(dict(preset="o", num_epochs=5, isd_iters=2, isd_start_epoch=2, log_dir=str(tmp_path)))
    assert train.planned_iterations(cfg, 0, 5, 10) == 80
    assert train.planned_iterations(cfg, 0, 5, 10, max_batches=25) == 30
    assert train.planned_iterations(cfg, 3, 2, 10) == 40
    no_isd = train.make_config(dict(preset="b", num_epochs=5, isd_iters=2, isd_start_epoch=2, log_dir=str(tmp_path)))
    assert train.planned_iterations(no_isd, 0, 5, 10) == 50
    # after epoch 0, measured at 6 s per batch of one iteration: 10 x 6 + 3 x 20 x 6 = 420 s = 7 min
    run = train.Run(nets={}, called={}, optimizer=None, epoch=0, step=10, seconds_per_batch=6.0)
    line, record = train.time_left(run, cfg, 10)
    assert record["seconds"] == 420.0 and record["seconds_per_batch"] == 6.0
    assert re.fullmatch(r"4 epochs x 10 batches, 70 iterations with ISD's, at 6 s/iteration: about 7 min "
                        r"\(finishes ~.*\)", line), line
    assert train.seconds_after_epoch(run, cfg, 10, start_step=0) == 420.0  # the bar's, during epoch 0
    # in epoch 3, measured at 8 s per batch of ISD's 2 iterations: epoch 4 left, 20 iterations at 4 s
    run.epoch, run.step, run.seconds_per_batch = 3, 40, 8.0
    assert train.time_left(run, cfg, 10)[1]["seconds"] == 80.0
    start = datetime.datetime(2024, 5, 6, 14, 56)
    assert train.format_eta(4, 10, 6.0, start, iterations=70) == \
        "4 epochs x 10 batches, 70 iterations with ISD's, at 6 s/iteration: about 7 min (finishes ~15:03)"
    assert train.format_eta(4, 10, 6.0, start, iterations=40) == \
        "4 epochs x 10 batches at 6 s/batch: about 4 min (finishes ~15:00)"


# A user's own files -----------------------------------------------------------------------------------------
# 22. A listed frame that is a broken link (its target moved or deleted) is named before the first step

def old_rule(root, lines, frame_ids):
    """The items a healthy dataset trains on, by the rule from before the link check: every frame is a file."""
    return [(s, f, side) for s, f, side in lines
            if all(os.path.isfile(os.path.join(root, s, data.image_name(f + i))) for i in frame_ids)]


def test_22_a_broken_link_frame_stops_the_run_naming_the_link_and_its_target(own_root, tmp_path, capsys,
                                                                              monkeypatch):
    path = os.path.join(own_root, "scene_000", "000004.jpg")  # a training target, and a neighbour of 3 and 5
    gone = str(tmp_path / "moved disk" / "000004.jpg")
    os.remove(path)
    os.symlink(gone, path)
    monkeypatch.setattr(train, "train_batch", lambda *args, **kwargs: pytest.fail("a training step ran"))
    code, errors, _ = run_main(train_argv(own_root, tmp_path / "runs", "--num_epochs", "1"), capsys)
    assert code == 1 and errors == [f"train.py: error: {os.path.join(own_root, 'train_files.txt')} uses {path}, a "
                                    f"broken link to {gone}, which does not exist: restore the frames (relink them "
                                    f"to where the files are now), or remove the split-file lines that use them"]


def test_22_several_lost_frames_name_the_first_and_count_them(own_root, tmp_path):
    scene = os.path.join(own_root, "scene_001")
    moved = str(tmp_path / "scene_001")
    shutil.move(scene, moved)
    os.symlink(os.path.relpath(moved + "_gone", own_root), scene)  # the whole scene folder: a relative, broken link
    os.remove(os.path.join(own_root, "scene_000", "000002.jpg"))  # a target that is simply missing
    lines = data.read_split(os.path.join(own_root, "train_files.txt")) + \
        data.read_split(os.path.join(own_root, "test_files.txt"))  # scene_001's lines are its test split's
    faults = data.unreadable_frames(own_root, lines, (0, -1, 1))
    used = {(s, f + i) for s, f, _ in lines for i in (0, -1, 1) if s == "scene_001"}
    assert len(faults) == 1 + len(used)  # every frame of the linked scene, target or neighbour, and the target
    assert faults[0] == f"{os.path.join(own_root, 'scene_000', '000002.jpg')}, which does not exist"
    target = os.path.relpath(moved + "_gone", own_root)
    assert faults[1] == (f"{os.path.join(scene, '000000.jpg')}, in {scene}, a broken link to {target} (= "
                         f"{os.path.normpath(os.path.join(own_root, target))}), which does not exist")
    with pytest.raises(poses.InputError, match=f"uses {re.escape(faults[0])} \\({len(faults)} such frames, the first "
                                               f"named\\): restore"):
        data.check_listed_frames(os.path.join(own_root, "train_files.txt"), own_root, lines, (0, -1, 1))


def test_22_neighbours_absent_by_design_are_no_fault_and_a_healthy_dataset_keeps_its_items(own_root, tmp_path):
    lines = data.read_split(os.path.join(own_root, "train_files.txt"))
    wide = (0, -2, 2)  # the first and last targets lack a neighbour: absent by design
    assert data.unreadable_frames(own_root, lines, wide) == []
    cfg = tiny_config(own_root, tmp_path, preset="b", frame_ids=wide)
    assert train.training_set(cfg, train.PRESETS["b"]).lines == old_rule(own_root, lines, wide)
    assert 0 < len(old_rule(own_root, lines, wide)) < len(lines)
    linked = tmp_path / "linked"  # every frame a (working) link into the original folder
    shutil.copytree(own_root, linked, ignore=shutil.ignore_patterns("*.jpg"))
    for frame in glob_frames(own_root):
        os.symlink(frame, linked / os.path.relpath(frame, own_root))
    cfg = tiny_config(str(linked), tmp_path, preset="b")
    assert train.training_set(cfg, train.PRESETS["b"]).lines == old_rule(own_root, lines, cfg.frame_ids)


def glob_frames(root):
    return sorted(os.path.join(d, f) for d, _, fs in os.walk(root) for f in fs if f.endswith(".jpg"))


# 23. A COLMAP cache outside a read-only dataset: --colmap_dir, the same flag in train.py and poses.py

def as_writer():
    """The command prefix that runs a command as a user whom a folder's mode bits can refuse: none for an ordinary
    user; for root, who ignores them, a user namespace of its own (`unshare`) where it is uid 1000 without
    capabilities and still owns its files, so that a mode-555 folder refuses it and its own writable folders do not."""
    return [] if os.geteuid() else ["unshare", "--user", "--map-user=1000", "--map-group=1000"]


def refuses_writes(folder):
    """Whether the writer of as_writer() is refused a new file in `folder`: tried, not inferred from the mode."""
    probe = [sys.executable, "-c", f"open({os.path.join(folder, 'probe')!r}, 'w')"]
    try:
        result = subprocess.run(as_writer() + probe, capture_output=True, text=True)
    except FileNotFoundError:  # no `unshare` (util-linux)
        return False
    return result.returncode != 0 and "PermissionError" in result.stderr


@contextlib.contextmanager
def read_only(root):
    """Every folder under `root` mode 555 while the block runs (then 755 again), checked to refuse as_writer()'s
    writes; skips the test where nothing can be refused."""
    folders = [d for d, _, _ in os.walk(root)]
    for folder in folders:
        os.chmod(folder, 0o555)  # read and list, no writes
    try:
        if not refuses_writes(root):
            pytest.skip(f"{root} (mode 555) accepts a new file from this user, and no user namespace could run "
                        f"the command as another: no read-only folder to test on")
        yield
    finally:
        for folder in folders:
            os.chmod(folder, 0o755)


def writer_command(*args):
    """`python *args` in the repository, run as as_writer()'s user -> CompletedProcess."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")
    return subprocess.run(as_writer() + [sys.executable, *args], capture_output=True, text=True, cwd=ROOT_DIR,
                          env=env)


def test_23_a_read_only_dataset_trains_with_its_colmap_cache_elsewhere(tmp_path):
    root, cache, runs = (str(tmp_path / name) for name in ("data", "cache", "runs"))
    data.write_synthetic_dataset(root, 2, 16, 128, 160, 1)  # COLMAP registers scene_000, the training room
    before = files_under(root)
    with read_only(root):
        run = writer_command("train.py", "--data", "synthetic", "--data_path", root, "--colmap_dir", cache,
                             "--preset", "b", "--height", "64", "--width", "64", "--batch_size", "2",
                             "--num_workers", "0", "--threads", "1", "--num_epochs", "1", "--max_steps", "1",
                             "--colmap_workers", "1", "--log_dir", runs, "--model_name", "r")
        assert run.returncode == 0, run.stderr
        assert f"cached in {cache};" in run.stdout
        assert poses.read_summary(os.path.join(cache, "scene_000"))["registered"]
        assert os.path.isfile(os.path.join(runs, "r", "metrics.json"))
        assert files_under(root) == before  # nothing written into the dataset
        listed = writer_command("poses.py", "--data", "synthetic", "--data_path", root, "--colmap_dir", cache)
        assert listed.returncode == 0, listed.stderr
        assert "(1 taken from the cache" in listed.stdout  # poses.py finds train.py's cache by the same flag


def test_23_colmap_dir_moves_every_cache_path_and_defaults_to_inside_the_dataset(tmp_path):
    root, cache = str(tmp_path / "frames"), str(tmp_path / "cache")
    inside = train.make_config(dict(data="folder", data_path=root, log_dir=str(tmp_path)))
    assert inside.colmap_dir is None and train.coarse_pose_dir(inside) == os.path.join(root, poses.COLMAP_DIR)
    moved = train.make_config(dict(data="folder", data_path=root, colmap_dir=cache, log_dir=str(tmp_path)))
    assert train.coarse_pose_dir(moved) == cache == poses.cache_dir(root, cache)
    assert poses.scene_output_dir(root, "clip", cache) == os.path.join(cache, "clip")
    assert poses.parse_args(["--data", "folder", "--data_path", os.path.join(root, "clip"), "--colmap_dir",
                             cache]).out == os.path.join(cache, "clip")  # where train.py --colmap_dir looks
    os.makedirs(os.path.join(cache, "clip"))
    poses.write_intrinsics_txt(os.path.join(cache, "clip", poses.INTRINSICS_NAME), (50.0, 51.0, 31.5, 23.5))
    K = train.dataset_intrinsics(moved)(os.path.join(root, "clip"), (48, 64))  # --data folder: the K COLMAP used
    assert K.tolist() == [[50.0, 0.0, 31.5], [0.0, 51.0, 23.5], [0.0, 0.0, 1.0]]


@pytest.mark.parametrize("dataset", ["nyu", "7scenes"])
def test_23_train_py_runs_colmap_of_a_real_dataset_into_its_colmap_dir(tmp_path, monkeypatch, dataset):
    """train.py --data nyu (or 7scenes) --colmap_dir W with poses missing runs poses.py's per-scene COLMAP job on
    every training scene, each job writing into W (the jobs are captured, COLMAP itself is test 23's above)."""
    root, cache = str(tmp_path / "data"), str(tmp_path / "cache")
    data.write_synthetic_dataset(root, 2, 7, SIZE, SIZE, 0)  # the layout of data.py's readers
    captured = []

    def capture(jobs, workers):
        captured.extend(jobs)
        raise StopIteration  # COLMAP not run here

    monkeypatch.setattr(poses, "map_jobs", capture)
    cfg = train.make_config(dict(data=dataset, data_path=root, colmap_dir=cache, log_dir=str(tmp_path)))
    with pytest.raises(StopIteration):
        train.prepare_data(cfg, train.PRESETS["b"])
    scenes = sorted({scene for scene, _, _ in data.read_split(os.path.join(root, "train_files.txt"))})
    assert [(job[0], job[1], job[2], job[5]) for job in captured] == [(dataset, root, s, cache) for s in scenes]
    assert poses.scene_output_dir(root, scenes[0], cache) == os.path.join(cache, scenes[0])


# 24. The lines C code writes to file descriptor 2: one helper (poses.redirected_fd) moves the descriptor

def test_24_decoder_messages_catch_fd_2_and_give_it_back(capfd):
    with data.decoder_messages() as messages:
        os.write(2, b"Corrupt JPEG data: 12 extraneous bytes\n\n")
        assert messages == []  # filled on exit
    os.write(2, b"after\n")
    assert messages == ["Corrupt JPEG data: 12 extraneous bytes"] and capfd.readouterr().err == "after\n"


# 25. Every writer of poses.py on a read-only disk: one line naming the folder and the fix, before COLMAP runs

@pytest.mark.parametrize("writer", ["--cpose", "--out", "the dataset's cache"])
def test_25_a_read_only_writer_of_poses_py_is_one_line_before_colmap(tmp_path, writer):
    root, elsewhere = tmp_path / "data", tmp_path / "elsewhere"
    data.write_synthetic_dataset(str(root), 1, 7, SIZE, SIZE, 0)
    sequence = ["--data", "folder", "--data_path", str(root / "scene_000"), "--intrinsics", "50", "50", "31.5",
                "31.5"]
    argv, folder, fix = {
        "--cpose": (sequence + ["--out", str(elsewhere / "out"), "--cpose", str(root / "cpose")], root / "cpose",
                    "pass a --cpose on a writable disk"),
        "--out": (sequence + ["--out", str(root / "out")], root / "out",
                  "pass an --out (or a --colmap_dir) on a writable disk"),
        "the dataset's cache": (["--data", "synthetic", "--data_path", str(root)], root / poses.COLMAP_DIR,
                                "the COLMAP cache is written into the dataset: pass --colmap_dir DIR on a writable "
                                "disk")}[writer]
    with read_only(root):
        result = writer_command("poses.py", *argv)
    assert result.returncode == 1
    assert result.stderr.splitlines() == [f"poses.py: error: {folder} cannot be written (permission denied): {fix}"]
    assert not elsewhere.exists() and not folder.exists()  # COLMAP never started: no --out, no cache


def test_25_the_write_check_leaves_nothing_and_names_a_file_in_the_way(tmp_path):
    poses.check_writable(str(tmp_path / "new" / "folder"), "fix")  # a writable parent: fine, nothing created
    assert os.listdir(tmp_path) == []
    (tmp_path / "file").write_text("")
    with pytest.raises(poses.NotWritable, match=f"^{tmp_path / 'file' / 'cpose'} cannot be written \\(not a "
                                                f"directory\\): fix$"):
        poses.check_writable(str(tmp_path / "file" / "cpose"), "fix")


# 26. SIGKILL inside a checkpoint file, a log line or a step: the folder stays readable, --resume finishes the same

KILL_RUN = ["--height", str(SIZE), "--width", str(SIZE), "--batch_size", "2", "--num_epochs", "2", "--num_workers",
            "0", "--preset", "m", "--threads", "1", "--isd_iters", "2", "--isd_start_epoch", "0", "--model_name", "run",
            "--device", "cpu"]
# preset m (MPViT-tiny, PoseNet, ISD's 2 iterations): no coarse poses, and the most random and optimiser state to resume
WALL_TIME_KEYS = ("seconds", "time_left")  # log record fields that are clock readings, different in every run
STEP_KILL_S = 0.5  # ours: a step of KILL_RUN takes 0.5-1 s here, so the kill falls inside the step it is armed in


def killed_main(kind, index, fraction, argv):
    """In a child process: the index-th torch.save (kind "checkpoint") or log line ("log") writes `fraction` of its
    bytes, or the index-th training step ("step") runs for `fraction` x STEP_KILL_S, then the process kills itself
    with SIGKILL (no clean-up of any kind); train.main(argv) until then."""
    calls, die = [0], lambda: os.kill(os.getpid(), signal.SIGKILL)
    if kind == "step":
        step = train.train_batch

        def killed(*args, **kwargs):
            calls[0] += 1
            if calls[0] == index:
                threading.Timer(fraction * STEP_KILL_S, die).start()  # fires inside the step
            return step(*args, **kwargs)
        train.train_batch = killed
    elif kind == "checkpoint":
        save = torch.save

        def killed(obj, path, *args, **kwargs):
            calls[0] += 1
            if calls[0] < index:
                return save(obj, path, *args, **kwargs)
            buffer = io.BytesIO()
            save(obj, buffer)
            with open(path, "wb") as f:
                f.write(buffer.getvalue()[:int(fraction * len(buffer.getvalue()))])
            die()
        torch.save = killed
    else:
        write = train.JsonLog.write

        def killed(self, **record):
            calls[0] += 1
            if calls[0] < index:
                return write(self, **record)
            self.file.write((json.dumps(record) + "\n").encode()[:int(fraction * len(json.dumps(record)))])
            die()
        train.JsonLog.write = killed
    sys.exit(train.main(argv))


def log_records(run_dir):
    return [{k: v for k, v in r.items() if k not in WALL_TIME_KEYS}
            for r in train.read_log(os.path.join(run_dir, "log.jsonl"))]


@pytest.fixture(scope="module")
def uninterrupted(root, tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("uninterrupted")
    assert train.main(["--data_path", root, "--log_dir", str(log_dir), *KILL_RUN]) == 0
    return os.path.join(log_dir, "run")


@pytest.mark.parametrize("kind, index", [("checkpoint", 8), ("log", 8), ("step", 3)])  # epoch 2: weights_0 whole
def test_26_a_run_killed_by_sigkill_resumes_to_the_uninterrupted_runs_files(root, uninterrupted, tmp_path, kind,
                                                                            index):
    argv = ["--data_path", root, "--log_dir", str(tmp_path), *KILL_RUN]
    child = "import json, sys, test_reliability as t; t.killed_main(*json.loads(sys.argv[1]))"
    path = os.pathsep.join([ROOT_DIR, os.path.join(ROOT_DIR, "tests")])  # train.py's modules and this one
    done = subprocess.run([sys.executable, "-c", child, json.dumps([kind, index, 0.5, argv])], cwd=ROOT_DIR,
                          capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=path))
    assert done.returncode == -signal.SIGKILL, done.stdout[-2000:] + done.stderr[-2000:]
    run_dir = tmp_path / "run"
    kept = train.checkpoints(str(run_dir / "models"))
    assert list(kept) == [0]  # the checkpoint of epoch 2 unfinished: never read as one
    for name in gasmono.FOLDER_NAMES + ("adam", "train_state"):
        if os.path.isfile(os.path.join(kept[0], f"{name}.pth")):
            gasmono.read_checkpoint(os.path.join(kept[0], f"{name}.pth"))  # every file of weights_0 loads
    with warnings.catch_warnings(record=True):  # a torn last line is dropped, with a warning
        train.read_log(str(run_dir / "log.jsonl"))
    assert train.main(argv + ["--resume"]) == 0
    assert sorted(os.listdir(run_dir / "models")) == sorted(os.listdir(os.path.join(uninterrupted, "models")))
    for epoch in range(2):
        assert_same_weights(state_of(os.path.join(uninterrupted, "models", f"weights_{epoch}")),
                            state_of(str(run_dir / "models" / f"weights_{epoch}")))
    assert log_records(str(run_dir)) == log_records(uninterrupted)
    assert train.read_json(str(run_dir / "metrics.json")) == train.read_json(os.path.join(uninterrupted,
                                                                                          "metrics.json"))
