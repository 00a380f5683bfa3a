"""train.py: presets, the training step against geometric references, ISD wiring, learning, resume,
DDP, evaluation and prediction. Tiny data rendered by data.py; coarse poses faked from GT (scaled per scene)."""
import dataclasses
import datetime
import json
import math
import os
import shutil
import subprocess
import sys
import warnings

import cv2
import numpy as np
import pytest
import torch
import torch.utils.data

import data
import gasmono
import losses
import poses
import train
from benchmarks import precision

SIZE = 64  # the smallest input the encoders accept (1/32 map > reflection padding)
POSE_SCALES = {"scene_000": 0.5, "scene_001": 2.0}  # COLMAP-like arbitrary scale per scene
ROOT_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

EXPECTED_NETS = {  # Table 1: which networks each row needs
    "a": {"depth", "pose"}, "b": {"depth"}, "c": {"depth", "pose"}, "d": {"depth", "pose"},
    "e": {"depth", "align"}, "f": {"depth", "align"}, "g": {"depth", "align"}, "h": {"depth", "pose"},
    "i": {"depth", "pose"}, "j": {"depth"}, "k": {"depth", "align"}, "l": {"depth", "align", "pose"},
    "m": {"depth", "pose"}, "n": {"depth", "align"}, "o": {"depth", "align", "pose"},
}


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """2 scenes x 7 frames at 64x64: scene 0 train (frames 1-4) and val (frame 5), scene 1 test (frames 1-5)."""
    out = tmp_path_factory.mktemp("synthetic")
    data.write_synthetic_dataset(str(out), scenes=2, frames=7, height=SIZE, width=SIZE, seed=0)
    for scene, factor in POSE_SCALES.items():
        write_fake_colmap(out, scene, factor)
    return str(out)


def write_fake_colmap(root, scene, factor):
    """GT poses and the GT median depth, both times `factor`: what COLMAP's arbitrary scale looks like."""
    gt = poses.read_poses_txt(str(root / scene / "poses_gt.txt"))
    scaled = {}
    for name, E in gt.items():
        E = E.copy()
        E[:3, 3] *= factor  # a global scale of the world
        scaled[name] = E
    summary = {"registered": True, "scene": scene, "median_point_depth": factor * gt_median_depth(str(root), scene)}
    poses.save_sequence(str(root / poses.COLMAP_DIR / scene), scaled, summary)


def tiny_config(root, log_dir, **overrides):
    values = dict(data_path=root, height=SIZE, width=SIZE, batch_size=2, num_epochs=1, num_workers=0,
                  log_dir=str(log_dir), isd_iters=2, isd_start_epoch=0)  # Algorithm 1 at the paper's n = 2
    values.update(overrides)
    return train.make_config(values)


def first_batch(cfg, preset, size=2):
    dataset = train.training_set(cfg, preset)
    return torch.utils.data.default_collate([dataset[i] for i in range(size)])


# ---------------------------------------------------------------------------
# Presets and one step
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("key", sorted(train.PRESETS))
def test_preset_builds_only_its_networks_and_all_get_gradients(root, tmp_path, key):
    cfg = tiny_config(root, tmp_path, preset=key)
    preset = train.PRESETS[key]
    run = train.build_run(cfg, preset, torch.device("cpu"), 1)
    assert set(run.nets) == EXPECTED_NETS[key]
    assert cfg.depth_net == ("mpvit_tiny" if key >= "i" else "resnet18")
    before = {k: [p.detach().clone() for p in net.parameters()] for k, net in run.nets.items()}
    result = train.train_batch(run.called, run.optimizer, preset, first_batch(cfg, preset, size=1), cfg, 0,
                               torch.device("cpu"))
    history = result.history
    assert len(history) == (2 if preset.isd else 1) and all(h is not None for h in history)
    assert len(result.labels) == (2 if preset.isd else 0)
    if preset.isd:  # Algorithm 1: the label carried to iteration 2 changes only where its error is lower
        (disp_1, error_1), (disp_2, error_2) = result.labels
        changed = disp_2 != disp_1
        assert (error_2 <= error_1).all() and (error_2[changed] < error_1[changed]).all()
    for name, net in run.nets.items():
        params = list(net.parameters())
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in params), name
        assert any(p.grad.abs().sum() > 0 for p in params), f"{name} got only zero gradients"
        assert any(not torch.equal(p, q) for p, q in zip(params, before[name])), f"{name} was not updated"
    if not preset.optim_R:
        assert all(h["rec_r"] == 0 for h in history)


def test_authors_recipe_step_on_unaugmented_frames_trains_every_network(root, tmp_path):
    """--recipe authors (two AdamW groups) with every data option of theirs: one step, all networks updated."""
    cfg = tiny_config(root, tmp_path, preset="o", recipe="authors", unaugmented_loss=True, aug_hue=True,
                      aug_per_frame=True)
    preset = train.PRESETS["o"]
    run = train.build_run(cfg, preset, torch.device("cpu"), 1)
    assert [group["lr"] for group in run.optimizer.param_groups] == [1e-4, 5e-5, 1e-4, 1e-4]  # +AlignNet, PoseNet
    batch = first_batch(cfg, preset, size=1)
    assert batch["raw_images"].shape == batch["images"].shape
    before = {k: [p.detach().clone() for p in net.parameters()] for k, net in run.nets.items()}
    result = train.train_batch(run.called, run.optimizer, preset, batch, cfg, 0, torch.device("cpu"))
    assert len(result.history) == 2 and all(h is not None and h["rec_r"] > 0 for h in result.history)
    for name, net in run.nets.items():
        assert any(not torch.equal(p, q) for p, q in zip(net.parameters(), before[name])), f"{name} was not updated"


class FakePoseNet(torch.nn.Module):
    def __init__(self, axisangle, translation):
        super().__init__()
        self.axisangle, self.translation = axisangle, translation

    def forward(self, img_a, img_b):
        n = img_a.shape[0]
        return self.axisangle.expand(n, 3), self.translation.expand(n, 3)


class FakeAlignNet(torch.nn.Module):
    def forward(self, img_t, img_s):
        n = img_t.shape[0]
        return torch.full((n, 1), 2.0), torch.tensor([[0.1, -0.2, 0.3]]).expand(n, 3)


def test_pose_composition_of_every_translation_and_rotation_source():
    gen = torch.Generator().manual_seed(0)
    T_cp = poses.pose_from_axis_angle(0.1 * torch.randn(4, 3, generator=gen), torch.randn(4, 3, generator=gen))
    aa, t_nn = torch.tensor([[0.01, -0.02, 0.03]]), torch.tensor([[0.2, 0.1, -0.1]])
    nets = {"pose": FakePoseNet(aa, t_nn), "align": FakeAlignNet()}
    image = torch.zeros(4, 3, 8, 8)
    pairs = train.Pairs(image[:2], image, image, None, None, T_cp, None)
    R_cp, t_cp, R_nn = T_cp[:, :3, :3], T_cp[:, :3, 3], poses.axis_angle_to_matrix(aa).expand(4, 3, 3)
    dt = torch.tensor([[0.1, -0.2, 0.3]])
    expected = {  # (R, t) of Table 1's rows a-g
        "a": (R_nn, t_nn.expand(4, 3)), "b": (R_cp, t_cp), "c": (R_cp, t_nn.expand(4, 3)), "d": (R_nn, t_cp),
        "e": (R_cp, 2 * t_cp), "f": (R_cp, t_cp + dt), "g": (R_cp, 2 * t_cp + dt)}
    for key, (R, t) in expected.items():
        T, _ = train.estimate_pose(nets, train.PRESETS[key], pairs)
        torch.testing.assert_close(T[:, :3, :3], R, msg=key)
        torch.testing.assert_close(T[:, :3, 3], t, msg=key)
        torch.testing.assert_close(T[:, 3], torch.tensor([0.0, 0, 0, 1]).expand(4, 4), msg=key)


def test_gt_depth_and_rescaled_coarse_pose_reconstruct_the_target(root, tmp_path):
    """Eq. 1 wiring: GT depth with Eq. 2 at s = 1/scene scale turns the scaled coarse pose into GT,
    and the warped sources then match the target far better than the unwarped ones."""
    cfg = tiny_config(root, tmp_path, preset="g", coarse_depth=0.0)  # the fake COLMAP scale, unnormalised
    batch = first_batch(cfg, train.PRESETS["g"], size=2)
    pairs = train.make_pairs(batch, torch.device("cpu"))
    factor = torch.tensor([POSE_SCALES[s] for s in batch["scene"]]).repeat(2)[:, None]  # (S*B,1)
    T_star = poses.refine_translation(pairs.T_cp, 1 / factor, torch.zeros(4, 3))  # Eq. 2
    T_gt = batch["T_gt"].transpose(0, 1).reshape(-1, 4, 4)  # (S*B,4,4) source-major
    torch.testing.assert_close(T_star, T_gt, atol=1e-5, rtol=1e-5)
    err = train.reprojection_errors(pairs, batch["depth_gt"], T_star, cfg)  # (B,S,H,W)
    assert err.mean() < 0.5 * pairs.identity.mean()
    wrong = train.reprojection_errors(pairs, batch["depth_gt"], pairs.T_cp, cfg)  # unscaled coarse pose
    assert err.mean() < wrong.mean()


def gt_median_depth(root, scene):
    depths = np.concatenate([data.read_depth_png(os.path.join(root, scene, "depth", n)).ravel()
                             for n in sorted(os.listdir(os.path.join(root, scene, "depth")))])
    return float(np.median(depths[depths > 0]))


@pytest.mark.parametrize("units", [0.1, 20.0])
def test_coarse_depth_puts_any_colmap_scale_inside_the_depth_range(tmp_path, units):
    """A sequence whose COLMAP units are 0.1x or 20x metric: after rescaling, the depth consistent with the
    coarse translations has median coarse_depth metres (3 x min_depth = 0.3 m by default) and the rotations
    are untouched, so the training scale sits inside (min_depth, max_depth) whatever COLMAP chose."""
    root = tmp_path / "data"
    data.write_synthetic_dataset(str(root), scenes=2, frames=5, height=SIZE, width=SIZE, seed=3)
    write_fake_colmap(root, "scene_000", units)
    cfg = tiny_config(str(root), tmp_path)
    assert cfg.coarse_depth == pytest.approx(0.3)
    factor = train.coarse_scales(cfg, ["scene_000"])["scene_000"]
    consistent_median = factor * units * gt_median_depth(str(root), "scene_000")  # metric depth x (k * units)
    assert consistent_median == pytest.approx(0.3, rel=1e-6)
    assert cfg.min_depth < consistent_median < cfg.max_depth
    torch.manual_seed(0)  # the same colour augmentation for both reads
    rescaled = train.training_set(cfg, train.PRESETS["b"])[0]
    raw_cfg = tiny_config(str(root), tmp_path, coarse_depth=0.0)
    assert train.coarse_scales(raw_cfg, ["scene_000"]) == {}
    torch.manual_seed(0)
    raw = train.training_set(raw_cfg, train.PRESETS["b"])[0]  # a plain MonoDataset
    torch.testing.assert_close(rescaled["T_cp"][..., :3, 3], factor * raw["T_cp"][..., :3, 3])
    torch.testing.assert_close(rescaled["T_cp"][..., :3, :3], raw["T_cp"][..., :3, :3])
    torch.testing.assert_close(rescaled["images"], raw["images"])
    metric_over_median = raw["T_gt"][..., :3, 3] / gt_median_depth(str(root), "scene_000")
    torch.testing.assert_close(rescaled["T_cp"][..., :3, 3], 0.3 * metric_over_median, atol=1e-5, rtol=1e-4)


def test_summary_without_point_depth_names_the_file_and_the_fix(tmp_path):
    root = tmp_path / "data"
    data.write_synthetic_dataset(str(root), scenes=2, frames=5, height=SIZE, width=SIZE, seed=3)
    write_fake_colmap(root, "scene_000", 1.0)
    folder = root / poses.COLMAP_DIR / "scene_000"
    summary = json.loads((folder / poses.SUMMARY_NAME).read_text())
    del summary["median_point_depth"]
    (folder / poses.SUMMARY_NAME).write_text(json.dumps(summary))
    with pytest.raises(train.ConfigError, match="summary.json has no median_point_depth.*--overwrite"):
        train.coarse_scales(tiny_config(str(root), tmp_path), ["scene_000"])


def test_static_camera_warns_naming_the_sequence(tmp_path):
    root = tmp_path / "data"
    data.write_synthetic_dataset(str(root), scenes=2, frames=5, height=SIZE, width=SIZE, seed=3)
    write_fake_colmap(root, "scene_000", 1.0)
    table = poses.read_poses_txt(str(root / poses.COLMAP_DIR / "scene_000" / poses.POSES_NAME))
    first = table["000000.jpg"]
    still = {name: first for name in table}  # a camera on a tripod
    poses.write_poses_txt(str(root / poses.COLMAP_DIR / "scene_000" / poses.POSES_NAME), still)
    with pytest.warns(UserWarning, match="scene_000: the camera moves 0.00 px"):
        train.training_set(tiny_config(str(root), tmp_path), train.PRESETS["b"])


def test_isd_carries_the_previous_best_across_iterations(root, tmp_path):
    """Algorithm 1: a previous best with zero error keeps every pixel; L_ISD is Eq. 7 against it."""
    cfg = tiny_config(root, tmp_path, preset="n")
    preset = train.PRESETS["n"]
    run = train.build_run(cfg, preset, torch.device("cpu"), 1)
    pairs = train.make_pairs(first_batch(cfg, preset), torch.device("cpu"))
    with torch.no_grad():
        outputs = train.forward(run.nets, preset, pairs, cfg)
        previous = (torch.full_like(outputs.full[0], 0.3), torch.zeros_like(outputs.full[0]))
        _, terms, best = train.compute_losses(outputs, pairs, cfg, preset, best=previous)
    torch.testing.assert_close(best[0], previous[0])
    expected = np.mean([torch.log(1 + (0.3 - d).abs()).mean().item() for d in outputs.full])
    assert terms["isd"] == pytest.approx(expected, rel=1e-5)


def test_isd_schedule_start_and_ramp():
    cfg = train.make_config(dict(isd_iters=2, isd_start_epoch=2, isd_ramp_epochs=4))
    schedule = [train.isd_schedule(cfg, train.PRESETS["o"], epoch) for epoch in range(6)]
    assert schedule == [(1, 0.0), (1, 0.25), (2, 0.5), (2, 0.75), (2, 1.0), (2, 1.0)]
    assert train.isd_schedule(cfg, train.PRESETS["l"], 5) == (1, 0.0)


def test_full_preset_overfits_one_pair(root, tmp_path):
    cfg = tiny_config(root, tmp_path, batch_size=1, learning_rate=3e-4)
    preset = train.PRESETS["o"]
    dataset = train.training_set(cfg, preset)  # coarse translations rescaled as training rescales them
    batch = torch.utils.data.default_collate([dataset[dataset.lines.index(("scene_000", 2, "l"))]])
    run = train.build_run(cfg, preset, torch.device("cpu"), 1)
    rec = [train.train_batch(run.called, run.optimizer, preset, batch, cfg, 0, torch.device("cpu")).history[0]["rec_t"]
           for _ in range(12)]
    assert rec[-1] < 0.75 * rec[0], rec


@pytest.mark.parametrize("mode", ["fp32", "bf16"])
def test_non_finite_losses_skip_steps_then_abort_naming_the_batch(root, tmp_path, mode):
    # bf16 set past make_config, which refuses it on a CPU without native bf16: the guard's mechanics under
    # autocast are the same where it is emulated, only slower
    cfg = dataclasses.replace(tiny_config(root, tmp_path, preset="b", max_nonfinite=2), precision=mode)
    preset = train.PRESETS["b"]
    run = train.build_run(cfg, preset, torch.device("cpu"), 1)
    batch = first_batch(cfg, preset)
    batch["images"][:] = float("nan")
    before = [p.detach().clone() for p in run.nets["depth"].parameters()]
    with pytest.warns(UserWarning, match="non-finite loss"), pytest.raises(train.NonFiniteLoss, match="scene_000/1"):
        train.run_epoch(run, [batch, batch, batch], preset, cfg, torch.device("cpu"), None, rank=1)
    assert all(torch.equal(p, q) for p, q in zip(run.nets["depth"].parameters(), before))
    assert run.step == 1  # the first batch was skipped, the second aborted


def test_format_eta_of_a_known_run():
    """Reference: 40 x 6 batches at 41 s = 9840 s = 2 h 44 min; from 14:56 that ends at 17:40."""
    start = datetime.datetime(2024, 5, 6, 14, 56)
    assert train.format_eta(40, 6, 41.0, start) == "40 epochs x 6 batches at 41 s/batch: about 2 h 44 min (finishes ~17:40)"
    assert train.format_eta(1, 6, 0.5, start, max_batches=3) == \
        "1 epoch x 6 batches (--max_steps: 3) at 0.5 s/batch: about 2 s (finishes ~14:56)"
    assert train.format_eta(40, 6, 400.0, start).endswith("about 26 h 40 min (finishes ~Tue 07 May 17:36)")


def test_the_first_batches_print_the_total_estimate_once_then_the_bar_shows_the_run(root, tmp_path, capsys):
    cfg = tiny_config(root, tmp_path, preset="b", num_epochs=3)
    preset = train.PRESETS["b"]
    run = train.build_run(cfg, preset, torch.device("cpu"), 1)
    batch = first_batch(cfg, preset)
    result = train.run_epoch(run, [batch] * 4, preset, cfg, torch.device("cpu"), None, rank=0, progress=False)
    assert (result.batches, run.step) == (4, 4) and result.seconds > 0 and math.isfinite(result.loss)
    printed = capsys.readouterr().out.splitlines()
    assert len(printed) == 1 and printed[0].startswith("training time: 3 epochs x 4 batches at ")
    assert run.seconds_per_batch > 0
    run.epoch = 1
    train.run_epoch(run, [batch] * 2, preset, cfg, torch.device("cpu"), None, rank=0, progress=False)
    assert capsys.readouterr().out == ""  # once per run
    assert train.seconds_after_epoch(run, cfg, 4, start_step=0) == pytest.approx(4 * run.seconds_per_batch)
    capped = tiny_config(root, tmp_path, preset="b", num_epochs=3, max_steps=6)
    assert train.seconds_after_epoch(run, capped, 4, start_step=0) == pytest.approx(2 * run.seconds_per_batch)


def test_compiled_photometric_error_is_the_eager_one_with_its_gradient():
    g = torch.Generator().manual_seed(0)
    pred, target = torch.rand(4, 3, 64, 64, generator=g).requires_grad_(), torch.rand(4, 3, 64, 64, generator=g)
    eager = losses.photometric_error(pred, target)
    (grad,) = torch.autograd.grad(eager.square().sum(), pred)
    compiled = train.COMPILED_PHOTOMETRIC_ERROR(pred, target)
    torch.testing.assert_close(compiled, eager, atol=1e-6, rtol=0)
    torch.testing.assert_close(torch.autograd.grad(compiled.square().sum(), pred)[0], grad, atol=1e-6, rtol=0)


def test_channels_last_and_the_compiled_loss_train_as_the_defaults(root, tmp_path):
    preset = train.PRESETS["o"]
    history = {}
    for fast in (False, True):
        cfg = tiny_config(root, tmp_path, preset="o", channels_last=fast, compile_loss=fast)
        run = train.build_run(cfg, preset, torch.device("cpu"), 1)
        assert run.nets["depth"].decoder.convs[("mask", 0)][0].weight.is_contiguous(
            memory_format=torch.channels_last) == fast
        history[fast] = train.train_batch(run.called, run.optimizer, preset, first_batch(cfg, preset), cfg, 0,
                                          torch.device("cpu"), run.scaler).history
    for default, fast in zip(history[False], history[True]):
        assert fast == pytest.approx(default, rel=1e-4, abs=1e-6)


def test_bf16_loss_curve_lies_within_the_seed_noise_of_fp32(root, tmp_path):
    """Preset o (all three networks, Optim_R, ISD's 2 iterations) on the same 3 batches: bf16 autocast stays
    closer to fp32 from the same initialisation than fp32 from another seed is (the seed noise)."""
    cfg = tiny_config(root, tmp_path, preset="o")
    curves = precision.loss_curves(cfg, [("fp32", 0), ("fp32", 1), ("bf16", 0)], steps=3)
    assert all(len(c) == 6 and all(math.isfinite(v) for v in c) for c in curves.values())
    noise = precision.mean_gap(curves[("fp32", 0)], curves[("fp32", 1)])
    # measured: 1/80 of the noise with bf16 emulated (AVX2-only EPYC), 0.22 with native AMX bf16 (Intel Xeon)
    assert precision.mean_gap(curves[("bf16", 0)], curves[("fp32", 0)]) < 0.5 * noise, curves


# ---------------------------------------------------------------------------
# Whole runs: checkpoints, resume, evaluation, prediction, DDP
# ---------------------------------------------------------------------------

RUN_PRESET = "n"  # MPViT + coarse poses + AlignNet + ISD: drop-path RNG, 2 iterations per batch


@pytest.fixture(scope="module")
def trained(root, tmp_path_factory):
    """Two uninterrupted epochs; returns (config, test metrics)."""
    cfg = tiny_config(root, tmp_path_factory.mktemp("runs"), preset=RUN_PRESET, num_epochs=2, model_name="full")
    return cfg, train.train(cfg)


def run_dir(cfg):
    return os.path.join(cfg.log_dir, cfg.model_name)


def test_scale_oracle_gives_every_scene_one_scale_at_the_normalisations_level(root, tmp_path):
    """Reference: scene s's coarse translations are its GT times POSE_SCALES[s], so the oracle's factor is
    c / POSE_SCALES[s], with c = coarse_depth / median of the scenes' GT median depths (1 with --coarse_depth 0);
    the per-scene normalisation instead maps each scene's own median depth to coarse_depth."""
    scenes = sorted(POSE_SCALES)
    cfg = tiny_config(root, tmp_path, coarse_scale_oracle=True)
    c = cfg.coarse_depth / np.median([gt_median_depth(root, scene) for scene in scenes])
    assert train.oracle_scales(cfg, scenes) == pytest.approx({s: c / POSE_SCALES[s] for s in scenes}, rel=1e-4)
    metres = tiny_config(root, tmp_path, coarse_scale_oracle=True, coarse_depth=0.0)
    assert train.oracle_scales(metres, scenes) == pytest.approx({s: 1 / POSE_SCALES[s] for s in scenes}, rel=1e-4)
    normalised = train.coarse_scales(cfg, scenes)
    assert normalised == pytest.approx({s: cfg.coarse_depth / (POSE_SCALES[s] * gt_median_depth(root, s))
                                        for s in scenes}, rel=1e-4)


def test_run_folder_layout(trained):
    cfg, metrics = trained
    folder = run_dir(cfg)
    assert sorted(os.listdir(os.path.join(folder, "models"))) == ["weights_0", "weights_1"]
    assert sorted(os.listdir(os.path.join(folder, "models", "weights_1"))) == sorted(
        ["encoder.pth", "depth.pth", "trans_encoder.pth", "trans.pth", "adam.pth", "config.json",
         train.TRAIN_STATE_FILE])
    for name in ("config.json", "log.jsonl", "metrics.json", "plots/loss.png", "plots/depth_1.png",
                 "plots/depth_test.png"):
        assert os.path.isfile(os.path.join(folder, name)), name
    auto = train.resolve_precision("auto", "cpu", train.native_bf16(train.cpu_flags()))  # fp32, bf16 with AMX
    assert train.read_json(os.path.join(folder, "config.json"))["precision"] == auto  # --precision's default
    records = train.read_log(os.path.join(folder, "log.jsonl"))
    steps = [r for r in records if r["type"] == "step"]
    assert len(steps) == 2 * 2 * 2  # epochs x batches x ISD iterations
    assert {"loss", "rec_t", "rec_r", "smooth", "isd", "automask", "align_scale"} <= set(steps[0])
    assert [r["epoch"] for r in records if r["type"] == "epoch"] == [0, 1]
    assert set(metrics) == set(train.METRIC_NAMES) | {"num_images", "median", "scale_std", "baselines"}
    assert set(metrics["baselines"]) == {"constant", "average_room", "untrained"}
    assert metrics["num_images"] == 5
    assert records[-1]["val"]["num_images"] == 1
    first, last = [r["time_left"] for r in records if r["type"] == "epoch"]
    assert first["seconds"] == pytest.approx(2 * first["seconds_per_batch"]) and first["seconds"] > 0  # epoch 2 left
    assert last["seconds"] == 0 and datetime.datetime.fromisoformat(first["finishes"])


def test_constant_baseline_is_the_median_of_the_ground_truth(trained):
    """Reference: under per-image median scaling a constant depth map becomes median(gt) everywhere, so its
    AbsRel is mean |gt - median(gt)| / gt over the valid pixels, image by image."""
    cfg, metrics = trained
    expected = []
    for sample in data.synthetic_test_set(cfg.data_path):
        gt = np.sort(sample.depth[(sample.depth > 0.1) & (sample.depth < 10.0)].astype(np.float64))
        median = gt[(len(gt) - 1) // 2]  # torch.median's lower median
        expected.append(np.mean(np.abs(gt - median) / gt))
    assert metrics["baselines"]["constant"]["abs_rel"] == pytest.approx(np.mean(expected), rel=1e-6)
    untrained = train.evaluate(train.untrained_depth_net(cfg, torch.device("cpu")),
                               data.synthetic_test_set(cfg.data_path), cfg, torch.device("cpu"))[0]
    assert metrics["baselines"]["untrained"]["abs_rel"] == pytest.approx(untrained["abs_rel"], rel=1e-6)


def test_a_step_budget_trains_its_epochs_saves_them_and_a_resumed_run_keeps_them(root, tmp_path, capsys):
    """4 training items in batches of 2: --steps 5 -> ceil(5 / 2) = 3 epochs, ISD from epoch 0 (CPU_SETTING's); the
    run's config.json and checkpoints hold them. Resumed after its first epoch with batches of 1 (4 an epoch, which
    would choose 2 epochs), the run keeps its 3."""
    argv = ["--data_path", root, "--height", str(SIZE), "--width", str(SIZE), "--batch_size", "2", "--num_workers",
            "0", "--preset", "b", "--log_dir", str(tmp_path), "--model_name", "budget", "--quiet"]
    assert train.main(argv + ["--steps", "5", "--max_steps", "2"]) == 0
    printed = capsys.readouterr().out
    assert "--steps 5: 3 epochs x 2 batches = 6 steps (--num_epochs N to choose the epochs)" in printed
    folder = tmp_path / "budget"
    saved = train.read_json(str(folder / "config.json"))
    assert (saved["steps"], saved["num_epochs"], saved["isd_start_epoch"]) == (5, 3, 0)
    assert train.read_json(str(folder / "models" / "weights_0" / "config.json")) == saved
    assert train.main(argv + ["--resume", "--max_steps", "0", "--batch_size", "1"]) == 0
    assert "--steps" not in capsys.readouterr().out  # nothing chosen again
    records = train.read_log(str(folder / "log.jsonl"))
    assert [r["epoch"] for r in records if r["type"] == "epoch"] == [0, 1, 2]
    assert [r["step"] for r in records if r["type"] == "epoch"] == [2, 6, 10]  # then 4 batches of 1 an epoch
    assert train.read_json(str(folder / "config.json"))["num_epochs"] == 3


def test_a_new_run_moves_the_earlier_one_aside(root, tmp_path):
    cfg = tiny_config(root, tmp_path, preset="b", model_name="again")
    train.train(cfg)
    first = train.read_json(os.path.join(run_dir(cfg), "metrics.json"))
    train.train(cfg)  # the same command again, without --resume
    aside = [name for name in os.listdir(tmp_path) if name.startswith("again_")]
    assert len(aside) == 1
    assert train.read_json(os.path.join(tmp_path, aside[0], "metrics.json")) == first
    assert os.listdir(os.path.join(tmp_path, aside[0], "models")) == ["weights_0"]
    assert os.path.isfile(os.path.join(run_dir(cfg), "models", "weights_0", "depth.pth"))


def test_a_mistyped_data_path_is_an_error_not_a_new_render(tmp_path, capsys):
    missing = tmp_path / "typo"
    assert train.main(["--data_path", str(missing), "--log_dir", str(tmp_path / "runs")]) == 1
    err = capsys.readouterr().err.strip()
    assert f"--data_path {missing} holds no dataset" in err and "python data.py synthetic --out" in err
    assert len(err.splitlines()) == 1 and not missing.exists()


def test_resume_reproduces_the_uninterrupted_run(root, trained):
    cfg_full, _ = trained
    cfg = tiny_config(root, cfg_full.log_dir, preset=RUN_PRESET, num_epochs=1, model_name="resumed")
    train.train(cfg)  # "interrupted" after epoch 0
    train.train(tiny_config(root, cfg_full.log_dir, preset=RUN_PRESET, num_epochs=2, model_name="resumed",
                            resume=True))
    full = os.path.join(run_dir(cfg_full), "models", "weights_1")
    resumed = os.path.join(run_dir(cfg), "models", "weights_1")
    for name in ("encoder", "depth", "trans_encoder", "trans"):
        a = torch.load(os.path.join(full, f"{name}.pth"), weights_only=True)
        b = torch.load(os.path.join(resumed, f"{name}.pth"), weights_only=True)
        assert a.keys() == b.keys()
        for key in a:
            if torch.is_tensor(a[key]):
                torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-6, msg=f"{name}.{key}")
    log = train.read_log(os.path.join(run_dir(cfg), "log.jsonl"))
    assert len([r for r in log if r["type"] == "step"]) == 2 * 2 * 2


def test_eval_only_reproduces_the_final_metrics(trained, tmp_path, capsys):
    cfg, metrics = trained
    weights = os.path.join(run_dir(cfg), "models", "weights_1")
    assert train.main(["--eval_only", "--load_weights_folder", weights, "--data_path", cfg.data_path,
                       "--out", str(tmp_path), "--num_workers", "0"]) == 0
    with open(tmp_path / "metrics_synthetic.json") as f:
        again = json.load(f)
    assert (again.pop("dataset"), again.pop("weights")) == ("synthetic", weights)
    for name, baseline in again.pop("baselines").items():
        assert baseline == pytest.approx(metrics["baselines"][name], rel=1e-6), name
    assert again == pytest.approx({k: v for k, v in metrics.items() if k != "baselines"},
                                  rel=1e-6)  # same weights; float32 kernels may differ in the last bits
    assert "abs_rel" in capsys.readouterr().out
    assert (tmp_path / "depth_synthetic.png").is_file()  # a few test images beside their GT


def test_depth_plots_show_the_validation_gt_beside_the_prediction(trained, tmp_path):
    """Reference: the previews' GT is each validation sample's depth PNG as read by data.py."""
    cfg, _ = trained
    net = trained_depth_net(cfg)
    _, previews = train.evaluate(net, train.eval_samples(cfg, "val"), cfg, torch.device("cpu"))
    samples = list(train.eval_samples(cfg, "val"))[::train.PLOTTED_STRIDE][:train.NUM_PLOTTED_DEPTHS]
    assert len(previews) == len(samples) > 0
    for (_, _, gt), sample in zip(previews, samples):
        np.testing.assert_array_equal(gt, sample.depth)
    out = tmp_path / "depth.png"
    train.plot_depths(previews, str(out))
    assert data.read_image(out).shape[0] > data.read_image(out).shape[1] / len(previews)  # three rows of pictures


def trained_depth_net(cfg):
    """Reference loading path: gasmono's own model-folder loader on the last checkpoint."""
    net = gasmono.build_depth_net(cfg.depth_net).eval()
    gasmono.load_model_folder(os.path.join(run_dir(cfg), "models", "weights_1"),
                              {"encoder": net.encoder, "depth": net.decoder})
    return net


def lower_median(values):
    """torch.median's lower median of a NumPy array."""
    return np.sort(values, axis=None)[(values.size - 1) // 2]


def numpy_scores(gts, depths, min_depth, max_depth):
    """Reference scorer in NumPy, Monodepth2's evaluate_depth.py: per image the valid GT pixels, median
    scaling, the clamp and the 7 metrics, averaged over images; the median of the ratios and
    std(ratio / median)."""
    rows, ratios = [], []
    for gt, pred in zip(gts, depths):
        valid = (gt > min_depth) & (gt < max_depth)
        gt, pred = gt[valid].astype(np.float64), pred[valid].astype(np.float64)
        ratios.append(lower_median(gt) / lower_median(pred))
        pred = np.clip(pred * ratios[-1], min_depth, max_depth)
        thresh = np.maximum(gt / pred, pred / gt)
        rows.append({"abs_rel": np.mean(np.abs(gt - pred) / gt), "sq_rel": np.mean((gt - pred) ** 2 / gt),
                     "rmse": np.sqrt(np.mean((gt - pred) ** 2)),
                     "rmse_log": np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2)),
                     **{f"a{k}": np.mean(thresh < 1.25 ** k) for k in (1, 2, 3)}})
    ratios = np.array(ratios)
    result = {key: np.mean([r[key] for r in rows]) for key in rows[0]}
    result.update(num_images=len(rows), median=lower_median(ratios), scale_std=np.std(ratios / lower_median(ratios)))
    return result


def test_final_metrics_match_a_numpy_reference(trained):
    """The metrics train.train wrote, against the reference network (gasmono's loader) scored in NumPy; the
    test frames are stored at the network size, so no resize enters the reference."""
    cfg, metrics = trained
    net = trained_depth_net(cfg)
    samples = list(data.synthetic_test_set(cfg.data_path))
    assert all(s.depth.shape == (cfg.height, cfg.width) for s in samples)
    with torch.no_grad():
        images = [torch.from_numpy(s.image).permute(2, 0, 1)[None].float() / 255 for s in samples]  # (1,3,H,W)
        depths = [gasmono.disp_to_depth(net(image)[0], cfg.min_depth, cfg.max_depth)[1][0, 0].numpy()
                  for image in images]  # (H,W) metres
    reference = numpy_scores([s.depth for s in samples], depths, 0.1, 10.0)
    for key, value in reference.items():
        assert metrics[key] == pytest.approx(value, rel=1e-5), key


def test_average_room_is_the_mean_median_normalised_training_depth_scored_as_a_prediction(trained):
    """Reference in NumPy: the average training room is, per pixel, the mean over the training frames (where
    valid) of GT depth over its median; train.train's metrics hold it scored like any prediction of every test
    image (numpy_scores, per-image median scaling)."""
    cfg, metrics = trained
    root = cfg.data_path
    frames = sorted({(scene, frame) for scene, frame, _ in data.read_split(os.path.join(root, "train_files.txt"))})
    depths = [data.read_depth_png(os.path.join(root, scene, "depth", f"{frame:06d}.png")).astype(np.float64)
              for scene, frame in frames]  # each (H,W)
    normalised = [np.where(d > 0, d / np.median(d[d > 0]), np.nan)
                  for d in depths]
    expected_map = np.nan_to_num(np.nanmean(np.stack(normalised), axis=0), nan=1.0)  # (H,W)
    room = train.average_room(root)
    np.testing.assert_allclose(room, expected_map, rtol=1e-12)
    assert np.median(room) == pytest.approx(1.0, abs=0.1)  # a map near its median, not a constant
    samples = list(data.synthetic_test_set(root))
    reference = numpy_scores([s.depth for s in samples], [expected_map] * len(samples), 0.1, 10.0)
    for key, value in reference.items():
        assert metrics["baselines"]["average_room"][key] == pytest.approx(value, rel=1e-6), key
    assert "average training room's" in train.metrics_table(metrics, metrics["baselines"])


def test_no_average_room_where_the_training_frames_have_no_gt_depth(root, tmp_path):
    shutil.copytree(root, tmp_path / "copy")
    for scene, _, _ in data.read_split(os.path.join(root, "train_files.txt")):
        shutil.rmtree(tmp_path / "copy" / scene / "depth", ignore_errors=True)
    assert train.average_room(str(tmp_path / "copy")) is None


def test_depth_at_resizes_disparity_bilinearly_before_inverting():
    """Reference: OpenCV's bilinear resize (pixel centres at half-integers, as align_corners=False)."""
    cfg = train.make_config({})
    disp = torch.rand(1, 1, 4, 6, generator=torch.Generator().manual_seed(0))  # (1,1,4,6) sigmoid output
    scaled = gasmono.disp_to_depth(disp, cfg.min_depth, cfg.max_depth)[0][0, 0].double().numpy()  # (4,6)
    expected = 1 / cv2.resize(scaled, (12, 8), interpolation=cv2.INTER_LINEAR)  # (8,12)
    np.testing.assert_allclose(train.depth_at(disp, (8, 12), cfg).numpy(), expected, rtol=1e-6)


def test_predict_writes_millimetre_png_matching_the_network(trained, tmp_path):
    cfg, _ = trained
    weights = os.path.join(run_dir(cfg), "models", "weights_1")
    image = os.path.join(cfg.data_path, "scene_001", "000003.jpg")
    assert train.main(["--predict", image, "--load_weights_folder", weights, "--out", str(tmp_path)]) == 0
    png = cv2.imread(str(tmp_path / "000003_depth.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and png.shape == (SIZE, SIZE)
    assert os.path.isfile(tmp_path / "000003_disp.jpeg")
    net = trained_depth_net(cfg)
    rgb = torch.from_numpy(data.read_image(image)).permute(2, 0, 1)[None].float() / 255  # (1,3,64,64)
    with torch.no_grad():
        depth = gasmono.disp_to_depth(net(rgb)[0], cfg.min_depth, cfg.max_depth)[1][0, 0].numpy()
    np.testing.assert_allclose(png / 1000.0, depth, atol=1e-3)


def test_ddp_two_processes_write_one_checkpoint(root, tmp_path):
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               os.path.join(ROOT_DIR, "train.py"), "--data_path", root, "--height", str(SIZE), "--width", str(SIZE),
               "--batch_size", "2", "--num_epochs", "1", "--preset", "k", "--num_workers", "0",
               "--log_dir", str(tmp_path), "--model_name", "ddp", "--device", "cpu"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    done = subprocess.run(command, cwd=ROOT_DIR, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    folder = tmp_path / "ddp"
    assert os.listdir(folder / "models") == ["weights_0"]
    steps = [r for r in train.read_log(str(folder / "log.jsonl")) if r["type"] == "step"]
    assert len(steps) == 2  # 4 items, 1 per process and step: 2 steps, logged by rank 0 only
    assert done.stdout.count("held-out evaluation") == 1


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------

def flag_value(field):
    """A command-line value for a Config field other than its default, and the value it must parse to."""
    choices = field.metadata.get("choices")
    if field.type is bool:
        return [], True
    if choices:
        return [str(choices[-1])], choices[-1]
    if field.metadata.get("nargs") == "+":
        return ["0", "2"], [0, 2]
    kind = field.metadata.get("type", field.type)
    return {int: (["7"], 7), float: (["0.25"], 0.25), str: (["somewhere"], "somewhere")}[kind]


def test_every_config_field_round_trips_through_its_flag():
    """Reference: a value written on the command line comes back as that field's value and type."""
    parser = train.build_parser()
    for field in train.dataclasses.fields(train.Config):
        words, expected = flag_value(field)
        parsed = vars(parser.parse_args([f"--{field.name}", *words]))
        assert parsed == {field.name: expected} and type(parsed[field.name]) is type(expected), field.name


def test_help_lists_the_presets(capsys):
    with pytest.raises(SystemExit):
        train.build_parser().parse_args(["--help"])
    text = capsys.readouterr().out
    assert "  o  full GasMono: MPViT + CP + Optim_t + Optim_R + ISD" in text and "  a  Monodepth2: PoseNet R,t" in text


def test_dataset_overrides_apply_only_to_flags_not_given():
    cfg = train.parse_config(["--width", "160", "--scales", "0", "1"])
    synthetic = train.DATASET_OVERRIDES["synthetic"]
    assert (cfg.height, cfg.width, cfg.scales, cfg.depth_net) == (synthetic["height"], 160, (0, 1), "mpvit_tiny")
    nyu = train.parse_config(["--data", "nyu", "--data_path", "somewhere"])
    assert (nyu.height, nyu.width, nyu.batch_size, nyu.num_epochs, nyu.depth_net) == (256, 320, 12, 40, "mpvit_small")
    assert (nyu.isd_iters, nyu.beta, nyu.disparity_smoothness, nyu.isd_weight) == (2, 0.2, 0.001, 0.1)
    assert nyu.model_name == "nyu_o"
    assert train.parse_config(["--preset", "a"]).depth_net == "resnet18"


def test_cpu_applies_the_small_image_setting_to_flags_not_given():
    video = ["--data", "video", "--video", "clip.mp4"]
    cfg = train.parse_config(video + ["--cpu", "--num_epochs", "8"])
    assert {k: getattr(cfg, k) for k in train.CPU_SETTING} == {**train.CPU_SETTING, "num_epochs": 8}
    assert cfg.depth_net == "mpvit_tiny" and cfg.preset == "o"
    tuned = train.parse_config(video + ["--cpu", "--load_weights_folder", "released"])
    assert (tuned.height, tuned.mpvit) == (64, "mpvit_small")  # fine-tuning keeps the weights' network
    assert train.parse_config(video).height == 256  # the paper's setting stays the default


def test_without_a_gpu_the_paper_setting_prints_the_cpu_flags():
    paper = train.parse_config(["--data", "folder", "--data_path", "somewhere"])
    hint = train.cpu_hint(paper, cuda=False)
    assert hint.startswith("no GPU found: --data folder trains the paper's GPU setting (mpvit_small at 320x256")
    assert f"add --cpu ({train.setting_flags(train.cpu_setting({}))})" in hint
    assert f"--steps {train.CPU_STEPS}" in hint and "--num_epochs" not in hint  # --cpu gives steps, not epochs
    assert "--height 64 --width 96 --mpvit mpvit_tiny --batch_size 8 --learning_rate 0.001" in hint
    assert "\n" not in hint and train.cpu_hint(paper, cuda=True) is None
    assert train.cpu_hint(train.parse_config(["--data", "folder", "--data_path", "x", "--cpu"]), cuda=False) is None
    assert train.cpu_hint(train.parse_config([]), cuda=False) is None  # synthetic: already the CPU setting


@pytest.mark.parametrize("batches, epochs", [
    (94, 3),  # the main job's 94 batches an epoch: 240 steps in 3 epochs
    (12, 20),  # a 15 s clip of 12 batches: 240 steps in 20 epochs
    (15, 16), (240, 1), (500, 1), (120, 2), (119, 3),
])
def test_a_step_budget_chooses_the_epochs_and_isds_start(batches, epochs):
    """Reference: ceil(240 / batches) epochs, so that at least the budget is trained; ISD's iterations from
    CPU_SETTING's fraction of them, floor(n isd_start_epoch / num_epochs): from the start, as the main job's."""
    isd_start = epochs * train.CPU_SETTING["isd_start_epoch"] // train.CPU_SETTING["num_epochs"]
    assert isd_start == 0
    assert train.CPU_STEPS == 240
    cfg = train.make_config(dict(data="video", video="clip.mp4", cpu=True))
    assert (cfg.steps, cfg.num_epochs, cfg.isd_start_epoch) == (train.CPU_STEPS, None, None)  # chosen at training
    chosen = train.epochs_for_steps(cfg, batches)
    assert (chosen.num_epochs, chosen.isd_start_epoch) == (epochs, isd_start)
    assert (epochs - 1) * batches < train.CPU_STEPS <= epochs * batches
    assert train.epochs_for_steps(chosen, 1) == chosen  # chosen once: a resumed run keeps its epochs
    given = train.epochs_for_steps(train.make_config(dict(data="video", video="x", cpu=True, isd_start_epoch=1)),
                                   batches)
    assert (given.num_epochs, given.isd_start_epoch) == (epochs, 1)  # --isd_start_epoch given is kept


def test_cpu_gives_every_small_dataset_the_main_jobs_steps_and_num_epochs_given_wins():
    assert train.MAIN_JOB_STEPS == train.MAIN_JOB_BATCHES * train.CPU_SETTING["num_epochs"] == 376
    assert train.CPU_STEPS == min(train.MAIN_JOB_STEPS, train.CLIP_STEP_LIMIT)
    for flags in (["--data", "video", "--video", "clip.mp4"], ["--data", "folder", "--data_path", "frames"],
                  ["--data", "nyu", "--data_path", "nyu"], ["--data", "synthetic"]):
        cfg = train.parse_config(flags + ["--cpu"])
        assert (cfg.steps, cfg.num_epochs, cfg.isd_start_epoch) == (train.CPU_STEPS, None, None), flags
        epochs = train.parse_config(flags + ["--cpu", "--num_epochs", "5"])
        assert (epochs.steps, epochs.num_epochs, epochs.isd_start_epoch) == (0, 5, 0), flags  # CPU_SETTING's ISD
        steps = train.parse_config(flags + ["--steps", "100"])
        assert (steps.steps, steps.num_epochs) == (100, None), flags
    # the main job's rooms at --cpu: CPU_STEPS (a 15 s clip's cap) in their 94 batches an epoch, 3 epochs of the
    # main job's 4
    main = train.epochs_for_steps(train.parse_config(["--cpu"]), train.MAIN_JOB_BATCHES)
    assert (main.num_epochs, main.isd_start_epoch) == (3, train.CPU_SETTING["isd_start_epoch"])


def test_the_main_job_and_the_benchmark_jobs_keep_their_epochs():
    """python train.py (--data synthetic without --cpu) and every job of benchmarks/learning.py: CPU_SETTING's
    epochs, no step budget."""
    from benchmarks import learning
    main = train.parse_config([])
    assert (main.steps, main.num_epochs, main.isd_start_epoch, main.isd_iters) == (0, 4, 0, 1)
    for name, (preset, fields, _) in learning.ROWS.items():
        cfg = learning.job_config((name, preset, 0, "runs", fields))
        expected = train.CPU_SETTING | train.RECIPE_OVERRIDES[cfg.recipe]
        assert (cfg.steps, cfg.num_epochs, cfg.isd_start_epoch) == (0, 4, expected["isd_start_epoch"]), name


@pytest.mark.parametrize("argv, message", [
    (["--steps", "100", "--num_epochs", "3"], "--steps 100 and --num_epochs 3: give one"),
    (["--resume", "--steps", "100"], "--resume keeps the epochs its run chose"),
    (["--steps", "-1"], "--steps -1: give 0"),
])
def test_bad_step_budgets_give_one_line_errors(argv, message, capsys, tmp_path):
    assert train.main(argv + ["--log_dir", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_default_loader_workers_fit_the_machine_without_a_warning():
    workers = train.Config.num_workers
    assert workers == min(train.MAX_LOADER_WORKERS, train.usable_cpus()) and workers <= train.usable_cpus()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # PyTorch's "excessive worker creation" is a UserWarning
        list(torch.utils.data.DataLoader(range(4), num_workers=workers))


@pytest.mark.parametrize("argv, message", [
    (["--height", "50"], "multiple of 32"),
    (["--data", "nyu"], "--data nyu needs --data_path"),
    (["--data", "nyu", "--data_path", "/nonexistent/nyu"], "train_files.txt not found"),
    (["--eval_only"], "need --load_weights_folder"),
    (["--precision", "fp16", "--device", "cpu"], "use --precision bf16 on CPU"),
])
def test_bad_flags_and_missing_data_give_one_line_errors(argv, message, capsys, tmp_path):
    assert train.main(argv + ["--log_dir", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_training_from_a_weights_folder_takes_its_mpvit_size_and_refuses_another(tmp_path):
    folder = tmp_path / "weights_2"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"preset": "o", "mpvit": "mpvit_tiny", "height": 64, "width": 96}))
    video = ["--data", "video", "--video", str(tmp_path / "clip.mp4"), "--load_weights_folder", str(folder)]
    for cpu in ([], ["--cpu"]):
        cfg = train.parse_config(video + cpu)
        assert (cfg.mpvit, cfg.depth_net) == ("mpvit_tiny", "mpvit_tiny")  # the network the folder holds
    assert train.parse_config(video + ["--cpu"]).height == 64 and train.parse_config(video).height == 256
    with pytest.raises(train.ConfigError, match="--mpvit mpvit_small, but .* holds weights of mpvit mpvit_tiny"):
        train.parse_config(video + ["--mpvit", "mpvit_small"])
