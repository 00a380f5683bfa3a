"""losses.py against hand-computed values and independent reference computations."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import losses


def numpy_ssim(x, y):
    """Reference SSIM: explicit 3x3 windows over a reflection-padded NumPy array (one channel)."""
    xp, yp = np.pad(x, 1, mode="reflect"), np.pad(y, 1, mode="reflect")
    out = np.zeros_like(x)
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            a, b = xp[i:i + 3, j:j + 3].ravel(), yp[i:i + 3, j:j + 3].ravel()
            ma, mb = a.mean(), b.mean()
            va, vb, cov = a.var(), b.var(), ((a - ma) * (b - mb)).mean()
            out[i, j] = ((2 * ma * mb + losses.SSIM_C1) * (2 * cov + losses.SSIM_C2)
                         / ((ma ** 2 + mb ** 2 + losses.SSIM_C1) * (va + vb + losses.SSIM_C2)))
    return out


def test_ssim_matches_windowed_reference():
    gen = torch.Generator().manual_seed(0)
    x, y = torch.rand(1, 1, 7, 9, generator=gen, dtype=torch.float64), torch.rand(1, 1, 7, 9, generator=gen,
                                                                                  dtype=torch.float64)
    np.testing.assert_allclose(losses.ssim(x, y)[0, 0].numpy(), numpy_ssim(x[0, 0].numpy(), y[0, 0].numpy()),
                               atol=1e-12)


def test_ssim_of_image_with_itself_is_one_and_error_zero():
    img = torch.rand(2, 3, 16, 20, dtype=torch.float64)
    torch.testing.assert_close(losses.ssim(img, img), torch.ones_like(img))
    assert losses.photometric_error(img, img).abs().max().item() < 1e-12


def test_photometric_error_is_eq4():
    gen = torch.Generator().manual_seed(1)
    a, b = torch.rand(1, 3, 8, 8, generator=gen), torch.rand(1, 3, 8, 8, generator=gen)
    l1 = (a - b).abs().mean(1, keepdim=True)
    dssim = ((1 - losses.ssim(a, b)) / 2).clamp(0, 1).mean(1, keepdim=True)
    torch.testing.assert_close(losses.photometric_error(a, b), 0.85 * dssim + 0.15 * l1)
    # flat images 0.6 and 0.5: no variance, so SSIM is the luminance term alone
    flat = torch.full((1, 3, 5, 5), 0.5, dtype=torch.float64)
    lum = (2 * 0.6 * 0.5 + losses.SSIM_C1) / (0.6 ** 2 + 0.5 ** 2 + losses.SSIM_C1)
    expected = 0.85 * (1 - lum) / 2 + 0.15 * 0.1
    torch.testing.assert_close(losses.photometric_error(flat + 0.1, flat), torch.full((1, 1, 5, 5), expected,
                                                                                      dtype=torch.float64))


def test_relative_l1_divides_by_the_target_plus_eps():
    """The authors' trainer.py:397: |target - pred| / (target + 0.01) per channel, then the channel mean."""
    assert losses.RELATIVE_L1_EPS == 0.01
    target = torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64).view(1, 3, 1, 1).expand(1, 3, 4, 4)
    pred = target + 0.1
    expected_l1 = (0.1 / 0.01 + 0.1 / 0.51 + 0.1 / 1.01) / 3
    dssim = ((1 - losses.ssim(pred, target)) / 2).clamp(0, 1).mean(1, keepdim=True)
    torch.testing.assert_close(losses.photometric_error(pred, target, relative=True), 0.85 * dssim + 0.15 * expected_l1)
    torch.testing.assert_close(losses.photometric_error(pred, target), 0.85 * dssim + 0.15 * 0.1)


def test_min_reprojection_picks_smaller_error_per_pixel():
    reproj = torch.tensor([[[[0.3, 0.1]], [[0.2, 0.4]]]])  # (1,2,1,2): two sources
    err, mask = losses.min_reprojection(reproj)
    torch.testing.assert_close(err, torch.tensor([[[[0.2, 0.1]]]]))
    torch.testing.assert_close(mask, torch.ones(1, 1, 1, 2))


def test_auto_mask_masks_pixels_where_identity_wins():
    reproj = torch.tensor([[[[0.3, 0.1, 0.2]], [[0.2, 0.4, 0.5]]]])  # (1,2,1,3)
    identity = torch.tensor([[[[0.1, 0.5, 0.2]], [[0.9, 0.5, 0.9]]]])
    err, mask = losses.min_reprojection(reproj, identity)
    torch.testing.assert_close(err, torch.tensor([[[[0.1, 0.1, 0.2]]]]))
    torch.testing.assert_close(mask, torch.tensor([[[[0.0, 1.0, 0.0]]]]))  # the tie at pixel 3 goes to identity


def test_smoothness_zero_for_constant_disparity_and_edge_aware():
    img = torch.rand(1, 3, 8, 8)
    assert losses.smoothness(torch.full((1, 1, 8, 8), 0.3), img).item() == 0.0
    # a disparity step across one column: on a flat image the full step counts, on an image
    # with an edge at the same place it is discounted by exp(-|dI|)
    disp = torch.ones(1, 1, 4, 4)
    disp[..., 2:] = 3.0
    mean = disp.mean()
    flat = torch.zeros(1, 3, 4, 4)
    edge = flat.clone()
    edge[..., 2:] = 1.0
    expected_flat = (2 / mean).item() * 4 / 12  # 4 of the 12 horizontal neighbour pairs see the step
    assert losses.smoothness(disp, flat).item() == pytest.approx(expected_flat, rel=1e-6)
    assert losses.smoothness(disp, edge).item() == pytest.approx(expected_flat * math.exp(-1), rel=1e-6)


def test_smoothness_is_invariant_to_disparity_scale():
    gen = torch.Generator().manual_seed(2)
    disp, img = torch.rand(2, 1, 6, 7, generator=gen) + 0.1, torch.rand(2, 3, 6, 7, generator=gen)
    assert losses.smoothness(5 * disp, img).item() == pytest.approx(losses.smoothness(disp, img).item(), rel=1e-5)


def test_isd_select_picks_lowest_error_disparity_per_pixel():
    gen = torch.Generator().manual_seed(3)
    disps = [torch.rand(2, 1, 5, 6, generator=gen) for _ in range(4)]
    errors = [torch.rand(2, 1, 5, 6, generator=gen) for _ in range(4)]
    best, err_min = losses.isd_select(disps, errors)
    stacked_err, stacked_disp = torch.cat(errors, 1), torch.cat(disps, 1)  # (2,4,5,6)
    idx = stacked_err.argmin(1, keepdim=True)
    torch.testing.assert_close(best, stacked_disp.gather(1, idx))
    torch.testing.assert_close(err_min, stacked_err.min(1, keepdim=True)[0])


def test_isd_select_keeps_earlier_iteration_best_where_still_better():
    prev = (torch.tensor([[[[0.9, 0.9]]]]), torch.tensor([[[[0.05, 0.5]]]]))
    disps = [torch.tensor([[[[0.1, 0.2]]]]), torch.tensor([[[[0.3, 0.4]]]])]
    errors = [torch.tensor([[[[0.2, 0.3]]]]), torch.tensor([[[[0.1, 0.6]]]])]
    best, err_min = losses.isd_select(disps, errors, prev)
    torch.testing.assert_close(best, torch.tensor([[[[0.9, 0.2]]]]))  # pixel 1 keeps the earlier label
    torch.testing.assert_close(err_min, torch.tensor([[[[0.05, 0.3]]]]))


def test_isd_labels_are_detached_and_loss_is_eq7():
    disp = torch.rand(1, 1, 4, 4, requires_grad=True)
    best, _ = losses.isd_select([disp], [torch.rand(1, 1, 4, 4)])
    assert not best.requires_grad
    label = torch.full((1, 1, 4, 4), 0.5)
    loss = losses.isd_loss(disp, label)
    torch.testing.assert_close(loss, torch.log((label - disp).abs() + 1).mean())
    loss.backward()
    assert disp.grad.abs().sum() > 0
    assert losses.isd_loss(label, label).item() == 0.0


def test_total_loss_weights_are_eq8():
    assert (losses.BETA, losses.LAMBDA_SMOOTH, losses.MU_ISD) == (0.2, 0.001, 0.1)
    value = losses.total_loss(torch.tensor(1.0), torch.tensor(2.0), torch.tensor(3.0), torch.tensor(4.0))
    assert value.item() == pytest.approx(1 + 0.2 * 2 + 0.001 * 3 + 0.1 * 4)
    # the authors' code: the Optim_t reconstruction 0.2 (--www), Optim_R's 1
    authors = losses.total_loss(torch.tensor(1.0), torch.tensor(2.0), torch.tensor(3.0), torch.tensor(4.0), beta=1.0,
                                rec_t_weight=0.2)
    assert authors.item() == pytest.approx(0.2 * 1 + 2 + 0.001 * 3 + 0.1 * 4)


def test_metrics_of_perfect_prediction():
    gt = torch.rand(100, dtype=torch.float64) * 5 + 0.5
    m = losses.depth_metrics(gt, gt.clone())
    assert m["abs_rel"] == m["sq_rel"] == m["rmse"] == m["rmse_log"] == 0.0
    assert m["a1"] == m["a2"] == m["a3"] == 1.0


def test_metrics_of_known_perturbation():
    gt = torch.tensor([1.0, 2.0, 4.0, 5.0], dtype=torch.float64)
    pred = torch.tensor([1.1, 2.0, 2.0, 7.5], dtype=torch.float64)  # max(gt/pred, pred/gt) = 1.1, 1, 2, 1.5
    m = losses.depth_metrics(gt, pred)
    assert m["abs_rel"] == pytest.approx((0.1 / 1 + 0 + 2 / 4 + 2.5 / 5) / 4)
    assert m["sq_rel"] == pytest.approx((0.01 / 1 + 0 + 4 / 4 + 6.25 / 5) / 4)
    assert m["rmse"] == pytest.approx(math.sqrt((0.01 + 0 + 4 + 6.25) / 4))
    assert m["rmse_log"] == pytest.approx(math.sqrt((math.log(1.1) ** 2 + math.log(2) ** 2 + math.log(1.5) ** 2) / 4))
    assert (m["a1"], m["a2"], m["a3"]) == (0.5, 0.75, 0.75)  # 1.5 < 1.25^2 = 1.5625; 2 > 1.25^3 = 1.953


def test_median_scaling_makes_metrics_invariant_to_global_scale():
    gen = torch.Generator().manual_seed(4)
    gt = torch.rand(20, 30, generator=gen, dtype=torch.float64) * 8 + 0.5
    pred = gt * (1 + 0.1 * torch.randn(20, 30, generator=gen, dtype=torch.float64))
    m1, r1 = losses.evaluate_depth(gt, pred, 0.1, 10.0)
    m2, r2 = losses.evaluate_depth(gt, 3.7 * pred, 0.1, 10.0)
    for key in m1:
        assert m1[key] == pytest.approx(m2[key], rel=1e-9, abs=1e-12)
    assert r1 / r2 == pytest.approx(3.7, rel=1e-9)
    m, ratio = losses.evaluate_depth(gt, gt / 2.5, 0.1, 10.0)
    assert ratio == pytest.approx(2.5) and m["abs_rel"] == pytest.approx(0.0, abs=1e-12)


def test_evaluate_depth_respects_caps_mask_and_clamp():
    gt = torch.tensor([[0.05, 2.0], [12.0, 4.0]], dtype=torch.float64)  # two pixels outside (0.1, 10)
    pred = torch.tensor([[100.0, 2.0], [100.0, 20.0]], dtype=torch.float64)
    m, ratio = losses.evaluate_depth(gt, pred, 0.1, 10.0, median_scaling=False)
    assert ratio == 1.0
    # valid pixels: 2.0 -> 2.0 (exact), 4.0 -> 20 clamped to 10
    assert m["abs_rel"] == pytest.approx((0 + 6 / 4) / 2)
    mask = torch.tensor([[True, True], [True, False]])
    m, _ = losses.evaluate_depth(gt, pred, 0.1, 10.0, mask=mask, median_scaling=False)
    assert m["abs_rel"] == 0.0
    with pytest.raises(ValueError, match="no valid"):
        losses.evaluate_depth(gt, pred, 0.1, 10.0, mask=torch.zeros(2, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match="differ in size"):
        losses.evaluate_depth(gt, pred[:1], 0.1, 10.0)


def test_scale_statistics():
    med, std = losses.scale_statistics([1.0, 2.0, 3.0])
    assert med == 2.0
    assert std == pytest.approx(np.std([0.5, 1.0, 1.5]))


def test_crop_mask_has_exactly_the_crop_pixels():
    mask = losses.crop_mask((45, 471, 41, 601), (480, 640))
    assert mask.sum().item() == (471 - 45) * (601 - 41)
    assert mask[45, 41] and mask[470, 600] and not mask[44, 41] and not mask[45, 601] and not mask[471, 300]
    assert losses.crop_mask(None, (3, 4)).all()


def test_evaluate_depths_perfect_scaled_and_cropped():
    gen = torch.Generator().manual_seed(5)
    gts = [torch.rand(12, 16, generator=gen, dtype=torch.float64) * 5 + 1 for _ in range(3)]
    exact = losses.evaluate_depths(zip(gts, gts), 0.1, 10.0)
    assert exact["abs_rel"] == pytest.approx(0, abs=1e-12) and exact["a1"] == 1.0
    assert exact["num_images"] == 3 and exact["median"] == pytest.approx(1.0)
    # each image off by its own global scale: zero error after median scaling, the ratios are the scales
    scales = [2.0, 0.5, 4.0]
    scaled = losses.evaluate_depths([(g, g / s) for g, s in zip(gts, scales)], 0.1, 10.0)
    assert scaled["abs_rel"] == pytest.approx(0, abs=1e-12)
    assert scaled["median"] == pytest.approx(2.0)
    assert scaled["scale_std"] == pytest.approx(np.std([1.0, 0.25, 2.0]))
    # an error outside the crop does not count; inside it does
    bad = [g.clone() for g in gts]
    bad[0][0, 0] = 0.1
    assert losses.evaluate_depths(zip(gts, bad), 0.1, 10.0, crop=(1, 12, 1, 16),
                                  median_scaling=False)["abs_rel"] == pytest.approx(0, abs=1e-12)
    assert losses.evaluate_depths(zip(gts, bad), 0.1, 10.0, median_scaling=False)["abs_rel"] > 0
    with pytest.raises(ValueError, match="no test image"):
        losses.evaluate_depths([], 0.1, 10.0)


def test_window_means_equal_monodepth2s_avg_pool():
    maps = torch.rand(2, 15, 10, 12, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    torch.testing.assert_close(losses.window_means(maps), F.avg_pool2d(maps, 3, 1), rtol=1e-12, atol=1e-12)
    with torch.autocast("cpu", dtype=torch.bfloat16):  # the SSIM statistics keep the images' precision
        assert losses.window_means(maps.float()).dtype == torch.float32
