"""The pose refinements of Sec. 3.1: AlignNet's scale parameterisation (Eq. 2, Optim_t), the residual PoseNet's
identity start (Optim_R), their learning rates, and the diagnostic coarse-rotation noise that Optim_R corrects."""
import math

import numpy as np
import pytest
import torch

import data
import gasmono
import poses
import train

SIZE = 64


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """2 rooms x 6 frames; room 0's coarse poses are its GT poses at 3x metric (COLMAP's arbitrary units)."""
    out = tmp_path_factory.mktemp("refine")
    data.write_synthetic_dataset(str(out), scenes=2, frames=6, height=SIZE, width=SIZE, seed=1)
    gt = poses.read_poses_txt(str(out / "scene_000" / "poses_gt.txt"))
    scaled = {name: E.copy() for name, E in gt.items()}
    for E in scaled.values():
        E[:3, 3] *= 3.0
    poses.save_sequence(str(out / poses.COLMAP_DIR / "scene_000"), scaled,
                        {"registered": True, "scene": "scene_000", "median_point_depth": 6.0})
    return str(out)


def config(root, tmp_path, **overrides):
    return train.make_config(dict(data_path=root, height=SIZE, width=SIZE, batch_size=2, num_epochs=1,
                                  num_workers=0, log_dir=str(tmp_path), **overrides))


# ---------------------------------------------------------------------------
# AlignNet: s = s_0 exp(b tanh(raw / b))
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("init_scale", [1.0, 0.01])
def test_alignnet_starts_exactly_at_its_initial_scale(init_scale):
    scale, dt = gasmono.AlignNet(init_scale=init_scale)(torch.rand(2, 3, SIZE, SIZE), torch.rand(2, 3, SIZE, SIZE))
    torch.testing.assert_close(scale, torch.full((2, 1), init_scale), rtol=1e-6, atol=0)
    assert torch.equal(dt, torch.zeros(2, 3))


def test_alignnet_log_scale_follows_its_conv_and_is_bounded():
    """Reference: with the output conv's scale-channel bias set to c, log s = log s_0 + b tanh(c / b), the formula
    written out; a small c moves log s by c itself (no 0.01 factor), a huge one stops at the bound."""
    net = gasmono.AlignNet(init_scale=0.5).eval()
    imgs = torch.rand(1, 3, SIZE, SIZE), torch.rand(1, 3, SIZE, SIZE)
    bound = gasmono.LOG_SCALE_BOUND
    for c in (0.3, -2.0, 1e6):
        with torch.no_grad():
            net.decoder.net[-1].bias[3] = c
            scale, _ = net(*imgs)
        expected = math.log(0.5) + bound * math.tanh(c / bound)
        assert math.log(scale.item()) == pytest.approx(expected, rel=1e-5)
    assert scale.item() == pytest.approx(0.5 * 1000.0, rel=1e-5)  # the bound: 1000x the initial scale


def test_alignnet_rejects_a_non_positive_initial_scale():
    with pytest.raises(ValueError, match="init_scale"):
        gasmono.AlignNet(init_scale=0.0)


def test_residual_posenet_starts_at_the_identity_and_monodepth2s_does_not():
    imgs = torch.rand(2, 3, SIZE, SIZE), torch.rand(2, 3, SIZE, SIZE)
    torch.manual_seed(0)
    axisangle, translation = gasmono.PoseNet(residual=True)(*imgs)
    assert torch.equal(axisangle, torch.zeros(2, 3)) and torch.equal(translation, torch.zeros(2, 3))
    torch.manual_seed(0)
    assert gasmono.PoseNet()(*imgs)[0].abs().max() > 0


def test_presets_build_the_residual_posenet_only_for_optim_r(root, tmp_path):
    cfg = config(root, tmp_path)
    imgs = torch.rand(1, 3, SIZE, SIZE), torch.rand(1, 3, SIZE, SIZE)
    assert train.build_nets(cfg, train.PRESETS["l"])["pose"](*imgs)[0].abs().max() == 0
    assert train.build_nets(cfg, train.PRESETS["a"])["pose"](*imgs)[0].abs().max() > 0


# ---------------------------------------------------------------------------
# Config: initial scale by units, learning rates
# ---------------------------------------------------------------------------

def test_initial_scale_and_learning_rates_resolve_from_the_settings(root, tmp_path):
    assert config(root, tmp_path).align_init_scale == 1.0  # normalised units: the coarse scale is already right
    raw = config(root, tmp_path, coarse_depth=0.0)
    assert raw.align_init_scale == train.RAW_UNITS_ALIGN_INIT_SCALE
    cfg = config(root, tmp_path, learning_rate=2e-4)
    assert cfg.align_learning_rate == pytest.approx(2e-4 * train.ALIGN_LR_FACTOR)
    assert cfg.pose_learning_rate == pytest.approx(2e-4 * train.POSE_LR_FACTOR)
    given = config(root, tmp_path, align_learning_rate=3e-3, pose_learning_rate=5e-5, align_init_scale=0.2)
    groups = train.optimizer_groups(train.build_nets(given, train.PRESETS["l"]), given)
    assert [g["lr"] for g in groups] == [given.learning_rate, 3e-3, 5e-5]
    nets = train.build_nets(given, train.PRESETS["l"])
    assert [sum(p.numel() for p in g["params"]) for g in train.optimizer_groups(nets, given)] == \
        [sum(p.numel() for p in nets[k].parameters()) for k in ("depth", "align", "pose")]


@pytest.mark.parametrize("flag, value", [("align_init_scale", -1.0), ("align_learning_rate", 0.0),
                                         ("pose_learning_rate", float("nan")),
                                         ("coarse_rotation_noise_deg", -1.0)])
def test_bad_refinement_settings_are_refused(root, tmp_path, flag, value):
    with pytest.raises(train.ConfigError, match=f"--{flag}"):
        config(root, tmp_path, **{flag: value})


def test_one_step_moves_alignnet_at_its_own_learning_rate(root, tmp_path):
    """Adam's first step moves each parameter by about its group's learning rate: with AlignNet's rate 100x the
    depth net's, its output conv moves ~100x as far."""
    cfg = config(root, tmp_path, coarse_depth=0.0, learning_rate=1e-4, align_learning_rate=1e-2)
    preset = train.PRESETS["g"]
    run = train.build_run(cfg, preset, torch.device("cpu"), 1)
    before = {k: [p.detach().clone() for p in run.nets[k].parameters()] for k in ("depth", "align")}
    batch = torch.utils.data.default_collate([train.training_set(cfg, preset)[i] for i in range(2)])
    train.train_batch(run.called, run.optimizer, preset, batch, cfg, 0, torch.device("cpu"), run.scaler)
    moved = {k: max((p - q).abs().max().item() for p, q in zip(run.nets[k].parameters(), before[k]))
             for k in before}
    assert moved["align"] == pytest.approx(1e-2, rel=0.05) and moved["depth"] == pytest.approx(1e-4, rel=0.05)


# ---------------------------------------------------------------------------
# Diagnostic rotation noise (--coarse_rotation_noise_deg)
# ---------------------------------------------------------------------------

def test_perturb_rotations_turns_each_pose_by_the_angle_and_keeps_its_centre():
    rng = np.random.default_rng(3)
    table = {}
    for k in range(5):
        E = np.eye(4)
        E[:3, :3] = poses.axis_angle_to_matrix(torch.from_numpy(rng.standard_normal(3) * 0.3)[None])[0].numpy()
        E[:3, 3] = rng.standard_normal(3)
        table[f"{k:06d}.jpg"] = E
    noisy = poses.perturb_rotations(table, 1.0, seed=7)
    for name, E in table.items():
        delta = noisy[name][:3, :3] @ E[:3, :3].T  # the rotation added
        angle = math.degrees(math.acos(min(1.0, (np.trace(delta) - 1) / 2)))
        assert angle == pytest.approx(1.0, abs=1e-6)
        np.testing.assert_allclose(poses.camera_centres(noisy[name][None]), poses.camera_centres(E[None]), atol=1e-12)
    again = poses.perturb_rotations(table, 1.0, seed=7)
    assert all(np.array_equal(again[n], noisy[n]) for n in table)  # drawn once: the same every epoch
    axes = [poses.matrix_to_axis_angle(torch.from_numpy(noisy[n][:3, :3] @ table[n][:3, :3].T)) for n in table]
    assert len({tuple(np.round(a.numpy(), 6)) for a in axes}) == len(table)  # each pose its own axis


def test_rotation_noise_reaches_the_coarse_poses_only(root, tmp_path):
    """The training set's T_cp carries rotation errors of about the noise (up to twice it between two turned
    frames), its translations keep their length, and GT poses and images stay as they were."""
    preset = train.PRESETS["l"]
    clean = train.training_set(config(root, tmp_path), preset)
    noisy_cfg = config(root, tmp_path, coarse_rotation_noise_deg=2.0)
    noisy, again = train.training_set(noisy_cfg, preset), train.training_set(noisy_cfg, preset)
    torch.manual_seed(0)
    a = clean[0]
    torch.manual_seed(0)
    b = noisy[0]
    torch.manual_seed(0)
    c = again[0]
    errors = poses.rotation_error_deg(b["T_cp"][:, :3, :3].double(), a["T_cp"][:, :3, :3].double())  # (F-1,)
    assert ((errors > 0.1) & (errors <= 4.0 + 1e-6)).all()
    torch.testing.assert_close(b["T_cp"][:, :3, 3].norm(dim=-1), a["T_cp"][:, :3, 3].norm(dim=-1))
    assert torch.equal(b["T_cp"], c["T_cp"])  # the same noise in every epoch and run
    assert torch.equal(b["T_gt"], a["T_gt"]) and torch.equal(b["images"], a["images"])


# ---------------------------------------------------------------------------
# Diagnostic scale oracle (--coarse_scale_oracle)
# ---------------------------------------------------------------------------

def test_scale_oracle_puts_the_coarse_translations_in_metres(root, tmp_path):
    """Reference: room 0's coarse poses are its GT at 3x, so with --coarse_depth 0 the oracle's factor is exactly
    1/3 and T_cp equals the GT relative pose; with the normalisation's level and this one room, the oracle's
    factor is the normalisation's (median point depth 6 COLMAP units = 2 m -> 0.3 m: 0.05)."""
    preset = train.PRESETS["g"]
    metres_cfg = config(root, tmp_path, coarse_scale_oracle=True, coarse_depth=0.0)
    assert metres_cfg.align_init_scale == 1.0
    assert train.oracle_scales(metres_cfg, ["scene_000"]) == {"scene_000": pytest.approx(1 / 3, rel=1e-6)}
    torch.manual_seed(0)
    oracle = train.training_set(metres_cfg, preset)[0]
    torch.testing.assert_close(oracle["T_cp"], oracle["T_gt"], rtol=0, atol=1e-5)
    level = config(root, tmp_path, coarse_scale_oracle=True)
    assert train.oracle_scales(level, ["scene_000"]) == pytest.approx(train.coarse_scales(level, ["scene_000"]))
    assert train.coarse_scales(level, ["scene_000"]) == {"scene_000": pytest.approx(0.05)}


def test_scale_oracle_without_gt_poses_names_the_missing_file(root, tmp_path):
    cfg = config(str(tmp_path), tmp_path, coarse_scale_oracle=True)  # a root without scene_000/poses_gt.txt
    with pytest.raises(train.ConfigError, match="poses_gt.txt is missing"):
        train.oracle_scales(cfg, ["scene_000"])
