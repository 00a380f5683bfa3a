"""COLMAP coarse poses of poses.py (Sec. 3.1): accuracy against rendered GT, file formats, exclusions, kills."""
import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pycolmap
import pytest

import data
import poses

HEIGHT, WIDTH = 128, 160  # small frames: the whole module runs in seconds
FRAMES = 16
GOOD_SEED = 1  # a room with textured walls: COLMAP registers every frame (checked in the tests below)
ROTATION_MEDIAN_DEG, ROTATION_MAX_DEG = 0.3, 1.0  # measured 0.06 / 0.10 on this sequence; README quotes more
DIRECTION_MEDIAN_DEG = 15.0  # translation direction (measured 4 deg; a 2-5 cm baseline at 128x160 is noisy)
BLANK_FRAMES = 8
GREY = 127


def numpy_relative(E_t, E_s):
    """Independent reference for E_{t->s} = E_s E_t^-1 (Sec. 3.1)."""
    return E_s @ np.linalg.inv(E_t)


def write_blank_scene(scene_dir, frames, intrinsics):
    """A scene of uniform grey frames (no texture at all) with its intrinsics.txt."""
    os.makedirs(scene_dir)
    for i in range(frames):
        cv2.imwrite(os.path.join(scene_dir, f"{i:06d}.jpg"), np.full((HEIGHT, WIDTH, 3), GREY, np.uint8))
    with open(os.path.join(scene_dir, "intrinsics.txt"), "w") as f:
        f.write(" ".join(str(v) for v in intrinsics) + "\n")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A synthetic root with one rendered room (COLMAP run once, via the dataset CLI), a blank and a 2-frame scene."""
    root = str(tmp_path_factory.mktemp("synthetic"))
    data.write_synthetic_dataset(root, 1, FRAMES, HEIGHT, WIDTH, GOOD_SEED, overwrite=True)
    intrinsics = poses.read_intrinsics_txt(os.path.join(root, "scene_000", "intrinsics.txt"))
    write_blank_scene(os.path.join(root, "scene_blank"), BLANK_FRAMES, intrinsics)
    write_blank_scene(os.path.join(root, "scene_short"), 2, intrinsics)
    cpose = os.path.join(root, "cpose")
    status = poses.main(["--data", "synthetic", "--data_path", root, "--keep_workdir", "--cpose", cpose])
    return {"root": root, "cpose": cpose, "status": status, "intrinsics": intrinsics}


def test_colmap_recovers_gt_relative_rotations(dataset):
    root = dataset["root"]
    estimated = poses.load_coarse_poses(root, "scene_000")
    ground_truth = poses.read_poses_txt(os.path.join(root, "scene_000", "poses_gt.txt"))
    assert sorted(estimated) == sorted(ground_truth)  # every frame registered, keyed by file name
    errors = poses.evaluate_poses(estimated, ground_truth)
    assert np.median(errors["rotation"]) < ROTATION_MEDIAN_DEG
    assert errors["rotation"].max() < ROTATION_MAX_DEG
    assert np.median(errors["direction"]) < DIRECTION_MEDIAN_DEG
    summary = poses.read_summary(poses.scene_output_dir(root, "scene_000"))
    assert summary["registered"] and summary["frames_registered"] == FRAMES and summary["mapper"] == "global"
    assert 0 < summary["mean_reprojection_error"] < 1.0


def test_known_intrinsics_are_held_fixed(dataset):
    fx, fy, cx, cy = dataset["intrinsics"]
    model = pycolmap.Reconstruction(os.path.join(poses.scene_output_dir(dataset["root"], "scene_000"),
                                                 poses.WORKDIR_NAME, "sparse", "0"))
    (camera,) = model.cameras.values()  # one shared camera
    assert camera.model == pycolmap.CameraModelId.PINHOLE
    np.testing.assert_allclose(camera.params, [fx, fy, cx + 0.5, cy + 0.5], rtol=1e-9)  # COLMAP centres at +0.5


def test_evaluate_poses_recovers_a_known_scale():
    rng = np.random.default_rng(0)
    ground_truth = {}
    for i in range(5):
        E = np.eye(4)
        E[:3, :3] = poses.quaternion_to_matrix(rng.normal(size=4))
        E[:3, 3] = rng.normal(size=3)
        ground_truth[f"{i:06d}.jpg"] = E
    scaled = {name: E.copy() for name, E in ground_truth.items()}
    for E in scaled.values():
        E[:3, 3] *= 3.0  # a similarity of the world (x -> 3x) scales every camera translation by 3
    errors = poses.evaluate_poses(scaled, ground_truth)
    np.testing.assert_allclose(errors["scale"], 3.0, rtol=1e-9)
    np.testing.assert_allclose(errors["rotation"], 0.0, atol=1e-5)
    np.testing.assert_allclose(errors["direction"], 0.0, atol=1e-5)


def test_poses_txt_round_trips(dataset, tmp_path):
    estimated = poses.load_coarse_poses(dataset["root"], "scene_000")
    poses.save_sequence(str(tmp_path), estimated, {"registered": True})
    again = poses.read_poses_txt(str(tmp_path / poses.POSES_NAME))
    assert sorted(again) == sorted(estimated)
    for name in estimated:
        np.testing.assert_allclose(again[name], estimated[name], atol=1e-8)


def test_authors_cpose_export_round_trips(dataset):
    estimated = poses.load_coarse_poses(dataset["root"], "scene_000")
    exported = poses.read_authors_cpose(os.path.join(dataset["cpose"], "scene_000"))
    assert sorted(exported) == list(range(1, FRAMES - 1))  # frames 0 and F-1 lack a neighbour
    for t, pair in exported.items():
        E = [estimated[f"{t + k:06d}.jpg"] for k in (0, -1, 1)]
        assert pair.shape == (2, 4, 4)
        np.testing.assert_allclose(pair[0], numpy_relative(E[0], E[1]), atol=1e-9)  # target -> frame -1
        np.testing.assert_allclose(pair[1], numpy_relative(E[0], E[2]), atol=1e-9)  # target -> frame +1
    assert os.path.isfile(os.path.join(dataset["cpose"], "scene_000", "0001.npy"))


def test_blank_and_short_sequences_are_excluded_not_faked(dataset):
    root = dataset["root"]
    assert dataset["status"] == 0  # COLMAP failures are expected exclusions, not errors
    for scene, reason in (("scene_blank", "no model"), ("scene_short", "need 3")):
        out_dir = poses.scene_output_dir(root, scene)
        summary = poses.read_summary(out_dir)
        assert summary["registered"] is False and reason in summary["reason"]
        assert not os.path.exists(os.path.join(out_dir, poses.POSES_NAME))  # no garbage poses
        with pytest.raises(ValueError, match="excluded from training"):
            poses.load_coarse_poses(root, scene)
    with pytest.warns(UserWarning, match="2 of 3 scenes .* excluded"):
        assert poses.registered_scenes(root) == ["scene_000"]


def test_second_run_is_cached_and_reports_failures(dataset):
    summaries = poses.run_dataset("synthetic", dataset["root"])
    assert all(s["cached"] for s in summaries)
    report = poses.format_report(summaries)
    assert "sequences registered: 1/3" in report and "scene_blank: COLMAP built no model" in report


def test_folder_cli_gives_clear_errors(tmp_path, capsys):
    blank = str(tmp_path / "blank")
    write_blank_scene(blank, BLANK_FRAMES, (128.0, 128.0, 79.5, 63.5))
    out = str(tmp_path / "out")
    assert poses.main(["--data", "folder", "--data_path", blank, "--intrinsics", "128", "128", "79.5", "63.5",
                       "--out", out]) == 1
    assert "no poses written" in capsys.readouterr().err
    assert not os.path.exists(os.path.join(out, poses.POSES_NAME))
    assert poses.read_summary(out)["registered"] is False
    with pytest.raises(FileNotFoundError, match="does not exist"):
        poses.run_colmap(str(tmp_path / "missing"), (1, 1, 0, 0), str(tmp_path / "work"))


def test_nyu_intrinsics_follow_the_frame_size(tmp_path):
    scene = tmp_path / "nyu_scene"
    scene.mkdir()
    cv2.imwrite(str(scene / "000000.jpg"), np.zeros((480, 640, 3), np.uint8))
    fx, fy, cx, cy = poses.scene_intrinsics("nyu", str(scene), ["000000.jpg"])
    np.testing.assert_allclose([fx, fy, cx, cy], [0.81 * 640, 1.08 * 480, 0.51 * 640, 0.53 * 480])


def test_missing_poses_raise_a_clear_error(tmp_path):
    write_blank_scene(str(tmp_path / "scene_x"), 3, (128.0, 128.0, 79.5, 63.5))
    with pytest.raises(FileNotFoundError, match="run `python poses.py"):
        poses.load_coarse_poses(str(tmp_path), "scene_x")
    with pytest.raises(FileNotFoundError, match="have no coarse poses"):
        poses.registered_scenes(str(tmp_path))


KILLED_WRITER = """
import os, sys, time
import numpy as np
import poses
real_replace = os.replace
def hanging_replace(src, dst):
    if dst.endswith(poses.POSES_NAME):
        time.sleep(600)  # the run is killed while poses.txt is being written
    real_replace(src, dst)
os.replace = hanging_replace
poses.save_sequence(sys.argv[1], {"000000.jpg": np.eye(4)}, {"registered": True})
"""


def wait_for_temp_file(folder, timeout_s=60.0):
    """Poll until an atomic write's temporary file appears in `folder`."""
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        if os.path.isdir(folder) and any(name.startswith(".tmp_") for name in os.listdir(folder)):
            return
        time.sleep(0.05)
    raise TimeoutError(f"no temporary file appeared in {folder}")


def test_killed_run_leaves_no_partial_poses_and_resumes(tmp_path, monkeypatch):
    root = str(tmp_path)
    write_blank_scene(os.path.join(root, "scene_k"), 3, (128.0, 128.0, 79.5, 63.5))
    out_dir = poses.scene_output_dir(root, "scene_k")
    writer = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, out_dir], cwd=os.getcwd())
    try:
        wait_for_temp_file(out_dir)
    finally:
        writer.send_signal(signal.SIGKILL)
        writer.wait()
    assert not os.path.exists(os.path.join(out_dir, poses.POSES_NAME))
    assert poses.read_summary(out_dir) is None  # not done: the next run redoes the scene
    with pytest.raises(FileNotFoundError):
        poses.load_coarse_poses(root, "scene_k")
    fake = {f"{i:06d}.jpg": np.eye(4) for i in range(3)}
    monkeypatch.setattr(poses, "run_colmap", lambda *args: (fake, {"registered": True, "frames": 3,
                                                                     "frames_registered": 3, "seconds": 0.0}))
    (summary,) = poses.run_dataset("synthetic", root)
    assert summary["registered"] and not summary.get("cached")
    assert sorted(poses.load_coarse_poses(root, "scene_k")) == sorted(fake)
    assert not [name for name in os.listdir(out_dir) if name.startswith(".tmp_")]  # stale temp file removed
    with open(os.path.join(out_dir, poses.SUMMARY_NAME)) as f:
        assert json.load(f)["scene"] == "scene_k"


def test_parallel_workers_are_spawn_safe(tmp_path):
    root = str(tmp_path)
    for scene in ("scene_a", "scene_b"):
        write_blank_scene(os.path.join(root, scene), 2, (128.0, 128.0, 79.5, 63.5))
    summaries = poses.run_dataset("synthetic", root, workers=2)
    assert [s["scene"] for s in summaries] == ["scene_a", "scene_b"]
    assert all(not s["registered"] and "need 3" in s["reason"] for s in summaries)
