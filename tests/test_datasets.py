"""Real-dataset readers (NYUv2, 7-Scenes, ScanNet) on tiny fake copies of their layouts, written here
from synthetic renders in the real formats, and the evaluation protocols applied to them."""
import dataclasses
import sys

import cv2
import numpy as np
import pytest
import torch

import data
import gasmono
import losses
import poses
import train


@pytest.fixture(scope="module")
def render():
    """One short synthetic sequence: frames, depths (metres), cam_from_world poses."""
    return data.render_sequence(3, 12, 48, 64)


def write_png(path, array):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), array)


def evaluate_with(protocol, gts, disps, use_crop=True):
    """train.score under a dataset's protocol (with or without its crop) of predicted disparities at the GT size."""
    cfg = train.make_config(dict(data=protocol, data_path="unused", eval_only=True, load_weights_folder="unused",
                                 test_path="unused", test_list="unused", no_eval_crop=not use_crop))
    return train.score([(torch.as_tensor(g, dtype=torch.float64), 1 / torch.as_tensor(d, dtype=torch.float64))
                        for g, d in zip(gts, disps)], cfg)


# --- NYUv2 -------------------------------------------------------------------

def fake_nyu_test(root, render, count=3):
    """The authors' pre-extracted layout: color/<idx:04d>.png and gt_depths.npz (N,480,640)."""
    h, w = data.NYU_FULL_SIZE
    depths = []
    for i in range(count):
        rgb = cv2.resize(render.images[i], (w, h), interpolation=cv2.INTER_NEAREST)
        write_png(root / "color" / f"{i:04d}.png", rgb[..., ::-1])
        depths.append(cv2.resize(render.depths[i], (w, h), interpolation=cv2.INTER_NEAREST))
    np.savez(root / "gt_depths.npz", data=np.stack(depths))
    return np.stack(depths)


def test_nyu_test_set_reads_images_and_depths(tmp_path, render):
    depths = fake_nyu_test(tmp_path, render)
    samples = list(data.nyu_test_set(tmp_path))
    assert [s.name for s in samples] == ["0000", "0001", "0002"]
    for sample, depth, i in zip(samples, depths, range(3)):
        assert sample.image.shape == (480, 640, 3) and sample.depth.shape == (480, 640)
        np.testing.assert_array_equal(sample.depth, depth)
        expected = cv2.resize(render.images[i], (640, 480), interpolation=cv2.INTER_NEAREST)
        np.testing.assert_array_equal(sample.image, expected)


def test_nyu_test_set_errors_name_the_file(tmp_path, render):
    with pytest.raises(FileNotFoundError, match="gt_depths.npz.*nyu_test"):
        list(data.nyu_test_set(tmp_path))
    fake_nyu_test(tmp_path, render)
    (tmp_path / "color" / "0002.png").unlink()
    with pytest.raises(ValueError, match="2 images but .*gt_depths.npz 3"):
        list(data.nyu_test_set(tmp_path))
    np.savez(tmp_path / "gt_depths.npz", data=np.ones((2, 240, 320), np.float32))
    with pytest.raises(ValueError, match="0000.*expected \\(480, 640\\)"):
        list(data.nyu_test_set(tmp_path))


def test_nyu_mat_without_h5py_names_the_pip_command(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "h5py", None)  # makes `import h5py` raise ImportError
    with pytest.raises(ImportError, match="pip install h5py scipy"):
        data.extract_nyu_test(tmp_path / "nyu_depth_v2_labeled.mat", tmp_path / "splits.mat", tmp_path / "out")


def test_nyu_crop_mask_and_protocol():
    protocol = data.EVAL_PROTOCOLS["nyu"]
    assert (protocol.min_depth, protocol.max_depth, protocol.median_scaling) == (0.1, 10.0, True)
    mask = losses.crop_mask(protocol.crop, data.NYU_FULL_SIZE)
    rows, cols = np.nonzero(mask.numpy())
    assert (rows.min(), rows.max() + 1, cols.min(), cols.max() + 1) == (45, 471, 41, 601)
    assert mask.sum().item() == 426 * 560


def test_nyu_evaluation_perfect_scaled_and_uncropped(tmp_path, render):
    depths = fake_nyu_test(tmp_path, render)
    gts = [s.depth for s in data.nyu_test_set(tmp_path)]
    exact = evaluate_with("nyu", gts, [1 / d for d in depths])
    assert exact["abs_rel"] == pytest.approx(0, abs=1e-6) and exact["num_images"] == 3
    scaled = evaluate_with("nyu", gts, [3.0 / d for d in depths])  # predicted depth = gt / 3
    assert scaled["abs_rel"] == pytest.approx(0, abs=1e-6) and scaled["median"] == pytest.approx(3.0)
    # an error confined to the border outside the crop counts only without the crop
    bad = [1 / d for d in depths]
    bad[0] = bad[0].copy()
    bad[0][:40] = 5.0
    assert evaluate_with("nyu", gts, bad)["abs_rel"] == pytest.approx(0, abs=1e-6)
    assert evaluate_with("nyu", gts, bad, use_crop=False)["abs_rel"] > 0.01


def test_nyu_raw_training_reader_uses_normalised_intrinsics(tmp_path, render):
    scene = tmp_path / "bedroom_0001"
    for i in range(4):
        write_png(scene / data.image_name(i), cv2.resize(render.images[i], (640, 480))[..., ::-1])
    dataset = data.MonoDataset(tmp_path, [("bedroom_0001", 1, "l")], 256, 320, intrinsics_fn=data.scene_K_nyu)
    sample = dataset[0]
    assert sample["images"].shape == (3, 3, 256, 320) and "T_gt" not in sample and "depth_gt" not in sample
    K_full = data.scene_K_nyu(scene, (480, 640))
    np.testing.assert_allclose(K_full[:2], [[0.81 * 640, 0, 0.51 * 640], [0, 1.08 * 480, 0.53 * 480]])
    np.testing.assert_allclose(sample["K"][:3, :3].numpy(), data.scale_intrinsics(K_full, 0.5, 256 / 480),
                               rtol=1e-6)


def test_drop_unusable_counts_missing_neighbours_per_scene(tmp_path, render):
    for scene in ("a", "b"):
        for i in range(4):
            write_png(tmp_path / scene / data.image_name(i), render.images[i][..., ::-1])
    lines = [("a", 1, "l"), ("a", 3, "l"), ("b", 1, "l"), ("b", 2, "l"), ("c", 1, "l")]
    kept, dropped = data.drop_unusable(tmp_path, lines, (0, -1, 1))
    assert kept == [("a", 1, "l"), ("b", 1, "l"), ("b", 2, "l")]
    assert dropped == {"a": 1, "c": 1}  # frame 4 (a 3's neighbour) and all of scene c are missing


# --- 7-Scenes ----------------------------------------------------------------

def fake_7scenes(root, render, scene="chess", frames_per_seq=12):
    """<scene>/seq-0N/frame-NNNNNN.{color,depth,pose}.png/txt, TrainSplit.txt and TestSplit.txt."""
    invalid = np.zeros(render.depths[0].shape, bool)
    invalid[:5, :7] = True  # a block of missing measurements
    for seq in (1, 2):
        folder = root / scene / f"seq-{seq:02d}"
        for i in range(frames_per_seq):
            stem = folder / f"frame-{i:06d}"
            write_png(stem.with_name(stem.name + ".color.png"), render.images[i][..., ::-1])
            mm = np.round(render.depths[i] * 1000).astype(np.uint16)
            mm[invalid] = data.SEVEN_SCENES_INVALID
            write_png(stem.with_name(stem.name + ".depth.png"), mm)
            np.savetxt(stem.with_name(stem.name + ".pose.txt"), np.linalg.inv(render.poses[i]))  # camera-to-world
    (root / scene / "TrainSplit.txt").write_text("sequence1\n")
    (root / scene / "TestSplit.txt").write_text("sequence2\n")
    return invalid


def test_7scenes_test_set_every_tenth_frame_and_invalid_depth(tmp_path, render):
    invalid = fake_7scenes(tmp_path, render)
    samples = list(data.seven_scenes_test_set(tmp_path, "chess"))
    assert [s.name for s in samples] == ["chess/seq-02/frame-000000.color", "chess/seq-02/frame-000010.color"]
    assert (samples[1].depth[invalid] == 0).all()
    np.testing.assert_allclose(samples[1].depth[~invalid], render.depths[10][~invalid], atol=6e-4)
    # invalid pixels never enter the metrics: a wild prediction there changes nothing
    disps = [np.where(invalid, 50.0, 1 / np.maximum(s.depth, 1e-3)) for s in samples]
    result = evaluate_with("7scenes", [s.depth for s in samples], disps)
    assert result["abs_rel"] == pytest.approx(0, abs=1e-6) and result["a1"] == 1.0


def test_7scenes_split_file_errors(tmp_path, render):
    fake_7scenes(tmp_path, render)
    (tmp_path / "chess" / "TestSplit.txt").write_text("seq-2\n")
    with pytest.raises(ValueError, match="TestSplit.txt.*sequenceN"):
        list(data.seven_scenes_test_set(tmp_path, "chess"))
    with pytest.raises(FileNotFoundError, match="fire.*TestSplit.txt"):
        list(data.seven_scenes_test_set(tmp_path, "fire"))


def test_7scenes_export_round_trips_through_the_training_reader(tmp_path, render):
    fake_7scenes(tmp_path / "7s", render)
    splits = data.export_7scenes_sequences(tmp_path / "7s", "chess", tmp_path / "out", stride=2)
    assert {s for s, _, _ in splits["train"]} == {"chess_seq-01"} and not splits["test"]
    lines = data.read_split(tmp_path / "out" / "train_files.txt")
    dataset = data.MonoDataset(tmp_path / "out", lines, 24, 32)
    sample = dataset[lines.index(("chess_seq-01", 2, "l"))]
    # frame 2 at stride 2 is original frame 4, its neighbours frames 2 and 6
    E = torch.from_numpy(np.stack([render.poses[k] for k in (4, 2, 6)]))
    torch.testing.assert_close(sample["T_gt"], poses.relative_pose(E[:1].expand(2, 4, 4), E[1:]).float(),
                               atol=1e-5, rtol=1e-5)
    K = data.scale_intrinsics(np.array([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]]), 32 / 64, 24 / 48)
    np.testing.assert_allclose(sample["K"][:3, :3].numpy(), K, rtol=1e-6)


# --- ScanNet -----------------------------------------------------------------

def test_scannet_test_set_resizes_colour_to_depth(tmp_path, render):
    scene = tmp_path / "scene0707_00"
    write_png(scene / "color" / "0.jpg", cv2.resize(render.images[0], (128, 96))[..., ::-1])
    write_png(scene / "depth" / "0.png", np.round(render.depths[0] * 1000).astype(np.uint16))
    (tmp_path / "test.txt").write_text("scene0707_00 0\n")
    samples = list(data.scannet_test_set(tmp_path, tmp_path / "test.txt"))
    assert len(samples) == 1 and samples[0].image.shape == (48, 64, 3)
    np.testing.assert_allclose(samples[0].depth, render.depths[0], atol=6e-4)
    (tmp_path / "bad.txt").write_text("scene0707_00\n")
    with pytest.raises(ValueError, match="bad.txt:1"):
        list(data.scannet_test_set(tmp_path, tmp_path / "bad.txt"))
    (tmp_path / "missing.txt").write_text("scene0707_00 5\n")
    with pytest.raises(poses.InputError, match="5.png"):
        list(data.scannet_test_set(tmp_path, tmp_path / "missing.txt"))


# --- evaluation through train.py ----------------------------------------------

def weights_folder(folder):
    """An untrained ResNet-18 depth net saved in the released model-folder layout."""
    torch.manual_seed(0)
    gasmono.save_model_folder(str(folder), gasmono.folder_nets(gasmono.build_depth_net("resnet18")))
    return str(folder)


def test_eval_only_7scenes_per_scene_table_and_average(tmp_path, render, capsys):
    for scene in data.SEVEN_SCENES:
        fake_7scenes(tmp_path / "7s", render, scene=scene, frames_per_seq=11)
    cfg = train.make_config(dict(data="7scenes", eval_only=True, test_path=str(tmp_path / "7s"), preset="a",
                                 height=64, width=64, load_weights_folder=weights_folder(tmp_path / "w"),
                                 out=str(tmp_path / "out")))
    metrics = train.run_eval_only(cfg, torch.device("cpu"))
    assert set(metrics["scenes"]) == set(data.SEVEN_SCENES)
    assert metrics["num_images"] == 2 * len(data.SEVEN_SCENES)  # frames 0 and 10 of each test sequence
    assert metrics["abs_rel"] == pytest.approx(np.mean([m["abs_rel"] for m in metrics["scenes"].values()]))
    printed = capsys.readouterr().out
    assert "chess:" in printed and "average over scenes:" in printed
    assert (tmp_path / "out" / "metrics_7scenes.json").is_file()


def test_eval_only_scannet_and_the_nyu_crop_switch(tmp_path, render):
    scene = tmp_path / "scannet" / "scene0707_00"
    for i in range(2):
        write_png(scene / "color" / f"{i}.jpg", render.images[i][..., ::-1])
        write_png(scene / "depth" / f"{i}.png", np.round(render.depths[i] * 1000).astype(np.uint16))
    (tmp_path / "test.txt").write_text("scene0707_00 0\nscene0707_00 1\n")
    folder = weights_folder(tmp_path / "w")
    given = dict(data="scannet", eval_only=True, test_path=str(tmp_path / "scannet"), preset="a", height=64,
                 width=64, load_weights_folder=folder, out=str(tmp_path / "out"))
    with pytest.raises(train.ConfigError, match="--test_list"):
        train.make_config(given)
    metrics = train.run_eval_only(train.make_config({**given, "test_list": str(tmp_path / "test.txt")}),
                                  torch.device("cpu"))
    assert metrics["num_images"] == 2 and 0 < metrics["abs_rel"] < 1
    with pytest.raises(train.ConfigError, match="zero-shot"):
        train.make_config(dict(data="scannet"))
    # NYUv2: the crop changes the score of a non-constant error; --no_eval_crop drops it
    depths = fake_nyu_test(tmp_path / "nyu_test", render, count=2)
    given = dict(data="nyu", data_path=str(tmp_path), eval_only=True, preset="a", height=64, width=64,
                 load_weights_folder=folder, out=str(tmp_path / "out_nyu"))
    cropped = train.run_eval_only(train.make_config(given), torch.device("cpu"))
    uncropped = train.run_eval_only(train.make_config({**given, "no_eval_crop": True}), torch.device("cpu"))
    assert cropped["num_images"] == uncropped["num_images"] == len(depths)
    assert cropped["abs_rel"] != uncropped["abs_rel"]
