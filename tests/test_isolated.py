"""The isolated experiments of notebooks 05-08 (notebooks/tutorial.py, benchmarks/isolated.py) measure their
quantity: the true scale reconstructs better than s_0 (Eq. 2), the rotation noise Optim_R corrects is there and an
identity T_r keeps it (Sec. 3.1.2), a learned convex mask beats bilinear at depth edges (Sec. 3.2.1), and L_ISD
moves a prediction towards its label (Eq. 7). Tiny rooms, CPU, a few seconds each."""
import numpy as np
import pytest
import torch

import data
import gasmono
import poses
import train
from benchmarks import isolated
from notebooks import tutorial

SIZE = 64
COLMAP_UNITS = {"scene_000": 3.0, "scene_001": 5.0}  # fake COLMAP: GT poses times a per-room factor r

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """2 training rooms x 6 frames whose coarse poses are their GT poses at r x metric (COLMAP's own units)."""
    out = tmp_path_factory.mktemp("isolated")
    data.write_synthetic_dataset(str(out), scenes=3, frames=6, height=SIZE, width=SIZE, seed=1, test_scenes=1)
    for scene, factor in COLMAP_UNITS.items():
        scaled = {name: E.copy() for name, E in poses.read_poses_txt(str(out / scene / "poses_gt.txt")).items()}
        for E in scaled.values():
            E[:3, 3] *= factor
        poses.save_sequence(str(out / poses.COLMAP_DIR / scene), scaled,
                            {"registered": True, "scene": scene, "median_point_depth": 2.0 * factor})
    return str(out)


def small(root):
    return dict(data_path=root, height=SIZE, width=SIZE, batch_size=2)


def test_true_scale_reconstructs_better_than_s0(root):
    """Eq. 2 with GT depth: s = 1/r per room gives a lower reconstruction error than s_0 and than a shift-free
    wrong scale; true_scales recovers 1/r."""
    cfg = tutorial.align_config("g", **small(root))
    true = tutorial.true_scales(cfg)
    assert true == pytest.approx({scene: 1 / r for scene, r in COLMAP_UNITS.items()}, rel=1e-4)
    errors = tutorial.reconstruction_errors(cfg, {"s0": tutorial.scaled_pose(dict.fromkeys(true, cfg.align_init_scale)),
                                                  "true": tutorial.scaled_pose(true),
                                                  "raw": tutorial.scaled_pose(dict.fromkeys(true, 1.0))})
    assert errors["true"] < 0.8 * errors["s0"] and errors["true"] < 0.8 * errors["raw"]


def test_untrained_alignnet_is_s0(root):
    """Before training, T* of AlignNet (train.estimate_pose) reconstructs exactly as s_0 t_cp."""
    cfg = tutorial.align_config("g", **small(root))
    align = gasmono.AlignNet(init_scale=cfg.align_init_scale)
    errors = tutorial.reconstruction_errors(cfg, {"net": tutorial.align_pose(align, train.PRESETS["g"]),
                                                  "s0": tutorial.scaled_pose(dict.fromkeys(COLMAP_UNITS, 0.01))})
    assert errors["net"] == pytest.approx(errors["s0"], rel=1e-5)


def test_rotation_noise_is_measured_and_an_identity_residual_keeps_it(root):
    """With the fake COLMAP poses (= GT rotations) the coarse error is ~0; 1 degree of noise on every frame gives
    relative errors between 0 and 2 degrees; T_r = I (untrained residual PoseNet) composes to the coarse pose."""
    clean = tutorial.rotation_errors(tutorial.residual_config(noise_deg=0.0, **small(root)))
    assert np.median(clean["coarse"]) < 0.01
    cfg = tutorial.residual_config(noise_deg=1.0, **small(root))
    pose_net = gasmono.PoseNet(residual=True)
    noisy = tutorial.rotation_errors(cfg, pose_net)
    assert 0.3 < np.median(noisy["coarse"]) < 2.0
    np.testing.assert_allclose(noisy["refined"], noisy["coarse"], atol=1e-6)


def test_rotation_noise_raises_the_residual_loss(root):
    """The signal Optim_R learns from: with GT depth and T_r = I, the reconstruction through noisy coarse
    rotations is worse than through the exact ones."""
    losses = {}
    for noise in (0.0, 1.0):
        cfg = tutorial.residual_config(noise_deg=noise, **small(root))
        loss_fn = tutorial.residual_loss(gasmono.PoseNet(residual=True), cfg)
        torch.manual_seed(0)  # the same colour augmentation of the same items for both
        batch = next(iter(tutorial.measured_batches(cfg)))
        with torch.no_grad():
            losses[noise] = loss_fn(train.make_pairs(batch, torch.device("cpu")), batch).item()
    assert losses[1.0] > losses[0.0] * 1.1


def test_a_residual_curve_traces_the_rotation_of_every_batch(root):
    """residual_curve: one loss and one T_r / T_r T* rotation per batch, T_r's own rotation small but no longer
    zero after training, the medians of the measured pairs beside them."""
    result = isolated.residual_curve(1e-3, 3, measured=1, **small(root))
    assert len(result["loss"]) == len(result["trace"]["residual"]) == len(result["trace"]["refined"]) == 3
    assert result["trace"]["residual"][0] < 1e-3  # the zero-initialised last layer: T_r = I at the first batch
    assert 0.0 < result["residual"] < 1.0 and 0.3 < result["coarse"] < 2.0 and result["rate"] == 1e-3


def test_edge_band_and_uniform_entropy():
    depth = torch.ones(1, 1, 16, 16)
    depth[..., 8:] = 2.0  # a vertical depth step between columns 7 and 8
    band = tutorial.edge_band(depth, band=2)
    assert band[0, 0, 0].tolist() == [False] * 5 + [True] * 6 + [False] * 5
    entropy = tutorial.mask_entropy(torch.zeros(1, 9 * 4, 4, 4), 2)
    torch.testing.assert_close(entropy, torch.ones(1, 1, 8, 8))


def test_learned_mask_beats_bilinear_at_edges(root):
    """A few dozen steps of the mask head alone on 64x64 rooms: the learned convex upsampling has a lower error
    than bilinear in the edge band, and its entropy there is below uniform."""
    items = tutorial.mask_items("train", root, (SIZE, SIZE))
    mask_net, history = tutorial.train_mask(0, items, steps=40, batch_size=4)
    scores = tutorial.upsampling_errors(mask_net, items)
    assert history[-1] < history[0]
    assert scores["learned convex"]["edge"] < scores["bilinear"]["edge"]
    assert scores["entropy"]["edge"] < 0.95


def test_label_errors_on_the_pixels_a_coarser_scale_wins():
    """Scale 1 holds the GT disparity and wins everywhere: the label is exact, the scale-0 prediction is not."""
    cfg = train.make_config(dict(preset="g", height=SIZE, width=SIZE))
    gt = torch.linspace(1.0, 4.0, SIZE * SIZE).reshape(1, 1, SIZE, SIZE)  # (1,1,H,W) metres
    scaled = 1 / gt  # scaled disparity; sigmoid disparity d with min + (max - min) d = 1 / depth
    exact = (scaled - 1 / cfg.max_depth) / (1 / cfg.min_depth - 1 / cfg.max_depth)
    wrong = exact.flip(-1)
    pred, label, share = tutorial.label_errors([wrong, exact], exact, torch.ones_like(gt, dtype=torch.long), gt, cfg)
    assert share == 1.0 and label < 1e-4 < pred


def test_distillation_moves_the_prediction_to_its_label():
    torch.manual_seed(0)
    depth_net = gasmono.build_depth_net("resnet18")
    images = torch.rand(2, 3, SIZE, SIZE)
    with torch.no_grad():
        label = tutorial.full_disparities(depth_net.eval(), images)[0].flip(-1)  # (2,1,H,W) another map
    history = tutorial.distil(depth_net.eval(), label, images, steps=6, lr=1e-5)
    assert history[-1] < 0.7 * history[0]
