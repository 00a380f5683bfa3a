"""Training losses and depth metrics of GasMono.

Implements, from the paper (Zhao et al., "GasMono", ICCV 2023), Sec. 3.3:
  * Eq. 4 -- photometric error F = alpha (1 - SSIM)/2 + (1 - alpha) |I~ - I|  (`ssim`, `photometric_error`);
  * Eq. 5 -- per-pixel minimum reprojection over source frames, with Monodepth2's
    identity auto-mask (`min_reprojection`);
  * Eq. 6 -- edge-aware smoothness on mean-normalised disparity (`smoothness`);
  * Algorithm 1 and Eq. 7 -- iterative self-distillation: the per-pixel best disparity over
    scales and iterations, distilled with log(|d_best - d| + 1) (`isd_select`, `isd_loss`);
  * Eq. 8 -- the total loss (`total_loss`);
and, for `train.py --recipe authors`, the variants of the authors' code (github:zxcqlf/GasMono at 8a4c1ed):
the relative L1 of their trainer.py:397 (`photometric_error(relative=True)`), their weights of Eq. 8's two
reconstructions (`total_loss(rec_t_weight=...)`) and the error their ISD labels start from
(`AUTHORS_ISD_INIT_ERROR`); README "Where we differ" lists them all;
and the standard depth metrics (Eigen et al. 2014, as Monodepth2 computes them) with
per-image median scaling (`depth_metrics`, `evaluate_depth`, `scale_statistics`), and the one scorer of a
test set built on them (`evaluate_depths`, which train.evaluate feeds with the network's predictions).

Every function is a pure function of tensors and explicit scalars.
"""
import torch
import torch.nn.functional as F

SSIM_WEIGHT = 0.85  # alpha of Eq. 4, Monodepth2
SSIM_C1 = 0.01 ** 2  # SSIM stabilisers (Wang et al. 2004), as Monodepth2
SSIM_C2 = 0.03 ** 2
BETA = 0.2  # weight of L_rec^Optim_R, Eq. 8
LAMBDA_SMOOTH = 0.001  # weight of L_smooth, Eq. 8 (Monodepth2's disparity_smoothness)
MU_ISD = 0.1  # weight of L_ISD, Eq. 8
REC_T_WEIGHT = 1.0  # weight of L_rec^Optim_t, Eq. 8 (the authors' code: 0.2, their --www, trainer.py:493)
RELATIVE_L1_EPS = 0.01  # authors' trainer.py:397: their L1 term is |I - I~| / (I + 0.01)
AUTHORS_ISD_INIT_ERROR = 10.0  # authors' trainer.py:437: the error a first ISD label must beat, scale 0's included
NORM_EPS = 1e-7  # Monodepth2: guards the mean-normalisation of disparity
DELTA_BASE = 1.25  # threshold of the delta < 1.25^k accuracies


def window_means(maps):
    """Means over 3x3 windows, no padding: (B,C,H+2,W+2) -> (B,C,H,W), Monodepth2's avg_pool2d(3, 1). On a CPU
    as a depthwise convolution with weights 1/9, in the maps' own precision: the same sums in another order
    (fp32 rounding), 3x faster forward and backward there (benchmarks/README.md, "Training speed")."""
    if maps.device.type != "cpu":
        return F.avg_pool2d(maps, 3, 1)
    channels = maps.shape[1]
    box = maps.new_full((channels, 1, 3, 3), 1.0 / 9.0)  # (C,1,3,3)
    with torch.autocast("cpu", enabled=False):
        return F.conv2d(maps, box, groups=channels)


def ssim(x, y):
    """SSIM index map over 3x3 windows with reflection padding (Monodepth2). (B,C,H,W) x2 -> (B,C,H,W)."""
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")  # (B,C,H+2,W+2)
    stats = window_means(torch.cat([x, y, x * x, y * y, x * y], dim=1))  # (B,5C,H,W)
    mu_x, mu_y, mean_xx, mean_yy, mean_xy = stats.split(x.shape[1], dim=1)  # 5 x (B,C,H,W)
    sigma_x = mean_xx - mu_x ** 2
    sigma_y = mean_yy - mu_y ** 2
    sigma_xy = mean_xy - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x ** 2 + mu_y ** 2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return num / den


def photometric_error(pred, target, alpha=SSIM_WEIGHT, relative=False):
    """Eq. 4: F = alpha (1 - SSIM)/2 + (1 - alpha) |pred - target|, averaged over channels -> (B,1,H,W).
    relative: the authors' L1, |pred - target| / (target + RELATIVE_L1_EPS) per channel (trainer.py:397)."""
    diff = (pred - target).abs()  # (B,C,H,W)
    l1 = (diff / (target + RELATIVE_L1_EPS) if relative else diff).mean(1, keepdim=True)  # (B,1,H,W)
    dssim = ((1 - ssim(pred, target)) / 2).clamp(0, 1).mean(1, keepdim=True)  # (B,1,H,W)
    return alpha * dssim + (1 - alpha) * l1


def min_reprojection(reproj, identity=None):
    """Eq. 5 with auto-mask: L_rec(p) = min over sources of F; identity errors (unwarped sources) join the min.

    reproj, identity: (B,S,H,W), one channel per source frame. Returns the per-pixel minimum (B,1,H,W) and
    the auto-mask (B,1,H,W), 1 where a warped source wins (Monodepth2 Sec. 3.3). Ties go to the identity
    (Monodepth2 breaks them with 1e-5 noise; we keep the loss deterministic instead).
    """
    if identity is None:
        return reproj.min(1, keepdim=True)[0], torch.ones_like(reproj[:, :1])
    combined = torch.cat([identity, reproj], 1)  # (B,2S,H,W)
    err, idx = combined.min(1, keepdim=True)  # (B,1,H,W)
    return err, (idx >= identity.shape[1]).to(reproj.dtype)


def smoothness(disp, img):
    """Eq. 6: |dx d*| e^{-|dx I|} + |dy d*| e^{-|dy I|}, d* = d / mean(d). disp (B,1,H,W), img (B,3,H,W) -> ()."""
    d = disp / (disp.mean((2, 3), keepdim=True) + NORM_EPS)  # (B,1,H,W)
    grad_d_x = (d[..., :, :-1] - d[..., :, 1:]).abs()  # (B,1,H,W-1)
    grad_d_y = (d[..., :-1, :] - d[..., 1:, :]).abs()  # (B,1,H-1,W)
    grad_i_x = (img[..., :, :-1] - img[..., :, 1:]).abs().mean(1, keepdim=True)  # (B,1,H,W-1)
    grad_i_y = (img[..., :-1, :] - img[..., 1:, :]).abs().mean(1, keepdim=True)  # (B,1,H-1,W)
    return (grad_d_x * torch.exp(-grad_i_x)).mean() + (grad_d_y * torch.exp(-grad_i_y)).mean()


def isd_select(disps, errors, best=None):
    """Algorithm 1, rows 6-14: per pixel, the disparity whose reprojection error is lowest.

    disps, errors: one (B,1,H,W) tensor per scale (all at full resolution). `best` is the
    (disp_best, error_min) pair of the previous ISD iteration, or None at the first one, where
    the dictionary starts from scale 0. Returns the updated pair, detached (labels carry no gradient).
    The paper's pseudo-code writes torch.min(torch.cat(...)), a global minimum; the per-pixel
    minimum is what the text describes, and what we compute.
    """
    disp_best, error_min = best if best is not None else (disps[0], errors[0])
    for disp, error in zip(disps, errors):
        better = error < error_min  # (B,1,H,W)
        disp_best = torch.where(better, disp, disp_best)
        error_min = torch.where(better, error, error_min)
    return disp_best.detach(), error_min.detach()


def isd_loss(disp, disp_best):
    """Eq. 7: L_ISD = log(|d_best - d| + 1), averaged over pixels. (B,1,H,W) x2 -> ()."""
    return torch.log1p((disp_best.detach() - disp).abs()).mean()


def total_loss(rec_t, rec_r, smooth, isd, beta=BETA, lam=LAMBDA_SMOOTH, mu=MU_ISD, rec_t_weight=REC_T_WEIGHT):
    """Eq. 8: L = L_rec^Optim_t + beta L_rec^Optim_R + lambda L_smooth + mu L_ISD (terms already scale-averaged).
    rec_t_weight multiplies L_rec^Optim_t: 1 in Eq. 8; the authors' code gives it 0.2 and Optim_R's 1."""
    return rec_t_weight * rec_t + beta * rec_r + lam * smooth + mu * isd


def depth_metrics(gt, pred):
    """AbsRel, SqRel, RMSE, RMSE log and delta < 1.25^k on matching valid pixels, (N,) x2 -> dict of floats."""
    thresh = torch.maximum(gt / pred, pred / gt)  # (N,)
    return {
        "abs_rel": ((gt - pred).abs() / gt).mean().item(),
        "sq_rel": ((gt - pred) ** 2 / gt).mean().item(),
        "rmse": ((gt - pred) ** 2).mean().sqrt().item(),
        "rmse_log": ((gt.log() - pred.log()) ** 2).mean().sqrt().item(),
        "a1": (thresh < DELTA_BASE).double().mean().item(),
        "a2": (thresh < DELTA_BASE ** 2).double().mean().item(),
        "a3": (thresh < DELTA_BASE ** 3).double().mean().item(),
    }


def evaluate_depth(gt, pred, min_depth, max_depth, mask=None, median_scaling=True):
    """Metrics of one depth map against GT, as Monodepth2 evaluates: gt, pred (H,W) metres at the same size.

    Valid pixels: min_depth < gt < max_depth (and `mask`, e.g. a dataset's evaluation crop). With
    median_scaling the prediction is multiplied by ratio = median(gt) / median(pred); it is then clamped
    to [min_depth, max_depth]. Returns (metrics dict, ratio); ratio is 1.0 without median scaling.
    """
    if gt.shape != pred.shape:
        raise ValueError(f"gt {tuple(gt.shape)} and prediction {tuple(pred.shape)} differ in size; resize first")
    valid = (gt > min_depth) & (gt < max_depth)  # (H,W)
    if mask is not None:
        valid &= mask
    if not valid.any():
        raise ValueError(f"no valid ground-truth pixel in ({min_depth}, {max_depth}) m")
    gt_v, pred_v = gt[valid].double(), pred[valid].double()  # (N,)
    ratio = (gt_v.median() / pred_v.median()).item() if median_scaling else 1.0
    pred_v = (pred_v * ratio).clamp(min_depth, max_depth)
    return depth_metrics(gt_v, pred_v), ratio


def scale_statistics(ratios):
    """Median of per-image median-scaling ratios and the paper's scale_std, std(ratio / median) (Table 1)."""
    r = torch.as_tensor(ratios, dtype=torch.float64)  # (N,)
    med = r.median()
    return med.item(), (r / med).std(unbiased=False).item()


def crop_mask(crop, shape):
    """Boolean (H,W) mask, True inside crop = (top, bottom, left, right); everywhere when crop is None."""
    mask = torch.zeros(shape, dtype=torch.bool)
    top, bottom, left, right = crop if crop is not None else (0, shape[0], 0, shape[1])
    mask[top:bottom, left:right] = True
    return mask


def evaluate_depths(pairs, min_depth, max_depth, crop=None, median_scaling=True):
    """Score a test set as Monodepth2/GasMono do: each (gt, pred) pair, (H,W) metres at the GT size, by
    `evaluate_depth` inside `crop`. `pairs` may be a generator (one image in memory at a time). Returns the
    mean of every metric over images, num_images, the median of the per-image median-scaling ratios
    ("median") and the paper's scale_std (Table 1)."""
    per_image, ratios = [], []
    for gt, pred in pairs:
        mask = crop_mask(crop, gt.shape).to(gt.device)  # (H,W)
        metrics, ratio = evaluate_depth(gt, pred, min_depth, max_depth, mask, median_scaling)
        per_image.append(metrics)
        ratios.append(ratio)
    if not per_image:
        raise ValueError("no test image to evaluate")
    result = {key: sum(m[key] for m in per_image) / len(per_image) for key in per_image[0]}
    result["num_images"] = len(per_image)
    result["median"], result["scale_std"] = scale_statistics(ratios)
    return result
