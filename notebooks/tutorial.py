"""The tutorial notebooks' helpers (Zhao et al., "GasMono", ICCV 2023, Table 1 step by step). No model or loss of
their own: they call train.py's code, so the notebooks teach what the main job runs.

  * the tutorial dataset, rendered once and checked on reuse (`ensure_dataset`); a Table 1 row's config, a number of
    training batches through `train.run_epoch` (`train_steps`) and held-out scoring through `train.evaluate`;
  * each step trained alone with the rest held at the renderer's GT (notebooks 05-08; benchmarks/isolated.py runs
    notebook 06's at other rates): Optim_t's AlignNet (Sec. 3.1.1, Eq. 2), Optim_R's residual PoseNet (Sec. 3.1.2),
    the convex upsampling's mask head (Sec. 3.2.1, RAFT's) against bilinear at depth edges, and ISD's label d_best
    against GT (Algorithm 1, Eq. 7);
  * the learning benchmark's stored Table 1 with each row's status (`stored_table`) and the paper's claims read
    from it (`read_claims`), for notebooks 03, 04 and 09.
  * the point cloud of a video (notebook 10): a rendered clip's keyframes with a network-like depth and COLMAP-like
    points and poses (`network_like_views`), fused by poses.fuse_depths and scored as benchmarks/cloud.py scores.

Import it from the repository root: `from notebooks import tutorial`. Table 1 itself, measured: benchmarks/learning.py.
"""
import dataclasses
import hashlib
import json
import os
import re
import shutil

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import data
import gasmono
import losses
import poses
import train
from benchmarks import cloud as cloud_benchmark
from benchmarks import learning, provenance

# ---------------------------------------------------------------------------
# The tutorial dataset, and a Table 1 row trained and scored by train.py's code
# ---------------------------------------------------------------------------

RENDER_FILE = "render.json"  # the settings a dataset folder was rendered with (ours), checked on reuse
# The tutorial notebooks' quick setting (CI): 5 training rooms (COLMAP excludes the first, almost textureless
# one) and 2 held-out rooms, rendered once into runs/tutorial/data by notebook 02 (03-08 use the learning
# benchmark's rooms, benchmarks.learning.benchmark_data).
TUTORIAL_RENDER = dict(scenes=7, frames=20, height=128, width=160, seed=0, test_scenes=2)


def renderer_fingerprint():
    """sha1 of the code fingerprint of data.write_synthetic_dataset (benchmarks/provenance.py): what a rendered
    folder depends on besides its settings."""
    fingerprint = provenance.code_fingerprint([data.write_synthetic_dataset])
    return hashlib.sha1(json.dumps(fingerprint, sort_keys=True).encode()).hexdigest()


def ensure_dataset(root, scenes, frames, height, width, seed, test_scenes=None):
    """Render the synthetic dataset into `root` unless it is there with the same settings and renderer -> root.
    A folder rendered with other settings is an error (delete it or choose another folder); one rendered by
    another version of the renderer is stale: it is deleted and rendered again, its COLMAP poses with it."""
    settings = dict(scenes=scenes, frames=frames, height=height, width=width, seed=seed, test_scenes=test_scenes)
    saved = train.read_json(os.path.join(root, RENDER_FILE))
    if saved is not None and {key: saved.get(key) for key in settings} != settings:
        raise ValueError(f"{root} was rendered with {saved}, not {settings}; delete {root} or use another folder")
    renderer = renderer_fingerprint()
    if saved is not None and saved.get("renderer") != renderer:
        print(f"{root} was rendered by another version of data.py's renderer: rendering it again", flush=True)
        shutil.rmtree(root)
        saved = None
    if saved is None:
        data.write_synthetic_dataset(root, **settings)  # refuses a non-empty folder
        train.write_json(os.path.join(root, RENDER_FILE), dict(settings, renderer=renderer))
    return root


def make_config(preset, data_path, log_dir, **fields):
    """train.Config of one Table 1 row on the synthetic dataset at `data_path` (no loader workers)."""
    return train.make_config(dict(data="synthetic", data_path=data_path, preset=preset, log_dir=log_dir,
                                  num_workers=0, **fields))


class Records(list):
    """The step records train.run_epoch writes to its log, kept in memory."""

    def write(self, **record):
        self.append(record)


def train_steps(cfg, steps=None):
    """`steps` batches of train.run_epoch (train_batch, Algorithm 1 inside, and its non-finite guard), over
    as many epochs as the data needs, or with steps=None cfg.num_epochs whole epochs; the learning rate follows
    cfg's schedule over that many batches as in train.train, without progress bar or validation; device and
    torch threads from cfg. The synthetic default dataset is rendered and COLMAP run first where missing.
    Returns (train.Run, the logged terms of the last iteration of every batch). Raises train.NonFiniteLoss
    after cfg.max_nonfinite non-finite losses in a row."""
    cfg = dataclasses.replace(cfg, max_steps=steps or 0)
    preset = train.PRESETS[cfg.preset]
    device = train.init_distributed(cfg)[2]
    train.prepare_data(cfg, preset)
    dataset = train.training_set(cfg, preset)
    run = train.build_run(cfg, preset, device, 1)
    records = Records()
    while (not train.budget_spent(run, cfg)) if steps else (run.epoch < cfg.num_epochs):
        train.run_epoch(run, train.train_loader(dataset, cfg, run.epoch, 0, 1), preset, cfg, device, records, 0,
                        progress=False)
        run.epoch += 1
    last = {r["step"]: r for r in records}  # the last iteration of each batch
    return run, list(last.values())


def evaluate_run(run, cfg, split="test"):
    """Median-scaled metrics of the run's depth network on a split (default: the held-out test scenes)."""
    device = next(run.nets["depth"].parameters()).device
    return train.evaluate(run.nets["depth"], train.eval_samples(cfg, split, required=True), cfg, device)[0]


def predict_depth(depth_net, sample, cfg):
    """Depth of a data.TestSample as the evaluation scores it (train.predict_sample, train.score): (H0,W0)
    metres median-scaled to the GT and capped, as a NumPy array, and the sample's metrics."""
    prediction = train.predict_sample(depth_net, sample, cfg, next(depth_net.parameters()).device)
    metrics = train.score([(prediction.gt, prediction.depth)], cfg)
    protocol = train.eval_protocol(cfg)
    return (prediction.depth * metrics["median"]).clamp(protocol.min_depth, protocol.max_depth).cpu().numpy(), metrics


def untrained_run(cfg):
    """A train.Run of freshly initialised networks, seeded as every trained row starts: the 0-step reference."""
    return train.build_run(cfg, train.PRESETS[cfg.preset], train.init_distributed(cfg)[2], 1)


def depth_spread(depth):
    """How much a depth map varies across the frame: its standard deviation over its mean (0: flat)."""
    return float(depth.std() / depth.mean())


def pair_error(item, T, depth_factor=1.0):
    """Mean photometric error (Eq. 4) of a data.MonoDataset item's first source warped into its target (Eq. 1)
    with depth_factor x its GT depth and the pose T (S,4,4), e.g. item["T_gt"] or item["T_cp"]."""
    warped = poses.warp(item["images"][1:2], depth_factor * item["depth_gt"][None], T[:1], item["K"][None],
                        item["inv_K"][None])  # (1,3,H,W)
    return losses.photometric_error(warped, item["images"][:1]).mean().item()


# ---------------------------------------------------------------------------
# Each step alone, the rest held at the renderer's GT: the shared loop and measurement
# ---------------------------------------------------------------------------

EVAL_BATCH = 8  # training items per forward pass when measuring


def gt_depth(batch, size):
    """The renderer's depth of the target frames, nearest-sampled to the network size: (B,1,H0,W0) -> (B,1,H,W) m."""
    return F.interpolate(batch["depth_gt"], size, mode="nearest")


def reconstruction(pairs, depth, T, cfg):
    """Eq. 5 with the auto-mask: mean over pixels of the min over sources (and unwarped sources) of Eq. 4 -> ()."""
    return losses.min_reprojection(train.reprojection_errors(pairs, depth, T, cfg), pairs.identity)[0].mean()


def train_alone(run, cfg, loss_fn, steps):
    """`steps` AdamW batches of loss_fn(pairs, batch) -> () over train.training_set's items, with train.py's
    optimiser, learning-rate schedule (train.set_learning_rates) and shuffling (train.train_loader); only the
    networks loss_fn uses get a gradient. Returns the loss of every batch."""
    cfg = dataclasses.replace(cfg, max_steps=steps)
    dataset = train.training_set(cfg, train.PRESETS[cfg.preset])
    history = []
    while run.step < steps:
        loader = train.train_loader(dataset, cfg, run.epoch, 0, 1)
        for batch in loader:
            train.set_learning_rates(run, cfg, len(loader))
            loss = loss_fn(train.make_pairs(batch, torch.device("cpu")), batch)
            run.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            run.optimizer.step()
            history.append(loss.item())
            run.step += 1
            if run.step >= steps:
                break
        run.epoch += 1
    return history


def measured_batches(cfg):
    """The training items in fixed order, EVAL_BATCH at a time (colour augmentation as in training)."""
    dataset = train.training_set(cfg, train.PRESETS[cfg.preset])
    return torch.utils.data.DataLoader(dataset, batch_size=EVAL_BATCH)


# ---------------------------------------------------------------------------
# Optim_t (Sec. 3.1.1, Eq. 2): AlignNet alone on GT depth
# ---------------------------------------------------------------------------

ALIGN_STEPS = 120  # ours: AlignNet batches per seed in notebook 05 (2-3 min on one shared core)


def per_pair(values, num_sources):
    """Per-item values (B,...) repeated source-major, as train.make_pairs stacks the pairs -> (S*B,...)."""
    return values.repeat(num_sources, *([1] * (values.dim() - 1)))


def align_config(preset="g", seed=0, **fields):
    """Row `preset`'s train.Config on the main job's rooms in COLMAP's raw units (--coarse_depth 0: s_0 is
    train.RAW_UNITS_ALIGN_INIT_SCALE), one torch thread."""
    return train.make_config(dict(preset=preset, seed=seed, coarse_depth=0.0, threads=1, **fields))


def align_loss(align, preset, cfg):
    """loss_fn of AlignNet alone: Eq. 5 with T* of Eq. 2 (train.estimate_pose) and the target's GT depth."""
    def loss_fn(pairs, batch):
        T, _ = train.estimate_pose({"align": align}, preset, pairs)  # (S*B,4,4)
        return reconstruction(pairs, gt_depth(batch, pairs.target.shape[-2:]), T, cfg)
    return loss_fn


def train_align(cfg, steps=ALIGN_STEPS):
    """AlignNet of cfg.preset (e: scale, f: shift, g: both) trained alone on GT depth -> (train.Run, losses)."""
    preset = train.PRESETS[cfg.preset]
    train.prepare_data(cfg, preset)
    run = train.build_run(cfg, preset, torch.device("cpu"), 1)  # seeded; the depth net is built but unused
    return run, train_alone(run, cfg, align_loss(run.nets["align"], preset, cfg), steps)


@torch.no_grad()
def reconstruction_errors(cfg, variants, max_batches=None):
    """Mean Eq. 5 error on GT depth over the training items, for each {name: f(pairs, batch) -> T (S*B,4,4)}."""
    totals = dict.fromkeys(variants, 0.0)
    batches = 0
    for batch in measured_batches(cfg):
        pairs = train.make_pairs(batch, torch.device("cpu"))
        depth = gt_depth(batch, pairs.target.shape[-2:])  # (B,1,H,W)
        for name, pose in variants.items():
            totals[name] += reconstruction(pairs, depth, pose(pairs, batch), cfg).item()
        batches += 1
        if batches == max_batches:
            break
    return {name: total / batches for name, total in totals.items()}


def scaled_pose(scales):
    """Variant of reconstruction_errors: [R_cp | s t_cp] with s from {room: s} (Eq. 2, dt = 0)."""
    def pose(pairs, batch):
        s = torch.tensor([[scales[scene]] for scene in batch["scene"]], dtype=pairs.T_cp.dtype)  # (B,1)
        return poses.refine_translation(pairs.T_cp, per_pair(s, len(pairs.T_cp) // len(s)),
                                        torch.zeros_like(pairs.T_cp[:, :3, 3]))
    return pose


def align_pose(align, preset):
    """Variant of reconstruction_errors: T* of a trained AlignNet (train.estimate_pose)."""
    return lambda pairs, batch: train.estimate_pose({"align": align.eval()}, preset, pairs)[0]


def true_scales(cfg):
    """{room: 1/r}: train.oracle_scales in metres (--coarse_depth 0), the scale that makes s t_cp metric."""
    dataset = train.training_set(cfg, train.PRESETS[cfg.preset])
    return train.oracle_scales(cfg, sorted({scene for scene, _, _ in dataset.lines}))


# ---------------------------------------------------------------------------
# Optim_R (Sec. 3.1.2): the residual PoseNet alone on GT depth and metric T*
# ---------------------------------------------------------------------------

RESIDUAL_STEPS = 80  # ours: residual-PoseNet batches per run in notebook 06 (about 1.5 min on one shared core)
RESIDUAL_PRESET = train.Preset("R_cp, k t_cp (GT scale) + Optim_R", mpvit=False, rotation="coarse",
                               translation="coarse", optim_R=True)  # ours: row l without AlignNet


def residual_config(seed=0, noise_deg=1.0, **fields):
    """train.Config of row b's items (coarse poses) with the translations at the GT scale in metres
    (--coarse_scale_oracle, --coarse_depth 0) and the coarse rotations turned by noise_deg; one torch thread."""
    return train.make_config(dict(preset="b", seed=seed, coarse_depth=0.0, coarse_scale_oracle=True,
                                  coarse_rotation_noise_deg=noise_deg, threads=1, **fields))


def refined_pose(pose_net, pairs, batch):
    """T_r T* of Optim_R (train.residual_pose) with T* = T_cp and I~_t warped with the GT depth -> (S*B,4,4)."""
    warped = train.warp_sources(pairs, gt_depth(batch, pairs.target.shape[-2:]), pairs.T_cp)  # (S*B,3,H,W)
    return train.residual_pose(pose_net, warped, pairs.target_rep, pairs.T_cp)


def residual_loss(pose_net, cfg, trace=None):
    """loss_fn of the residual PoseNet alone: Eq. 5 with T_r T* and the GT depth. With `trace` ({"residual": [],
    "refined": []}), each batch also appends the medians over its pairs of T_r's own rotation angle and of T_r T*'s
    rotation error against GT, in degrees, as the network is in training."""
    def loss_fn(pairs, batch):
        T_R = refined_pose(pose_net, pairs, batch)  # (S*B,4,4)
        if trace is not None:
            R, R_gt = T_R[:, :3, :3].detach().double(), batch["T_gt"].transpose(0, 1).reshape(-1, 4, 4)[:, :3, :3]
            trace["residual"].append(poses.rotation_error_deg(R, pairs.T_cp[:, :3, :3].double()).median().item())
            trace["refined"].append(poses.rotation_error_deg(R, R_gt.double()).median().item())
        return reconstruction(pairs, gt_depth(batch, pairs.target.shape[-2:]), T_R, cfg)
    return loss_fn


def train_residual(cfg, steps=RESIDUAL_STEPS):
    """Optim_R's PoseNet (zero-initialised last layer: T_r = I at the start) trained alone -> (PoseNet, losses,
    trace: per batch, the median rotation of T_r and of T_r T*'s error against GT, residual_loss's)."""
    train.prepare_data(cfg, RESIDUAL_PRESET)
    run = train.build_run(cfg, RESIDUAL_PRESET, torch.device("cpu"), 1)  # seeded
    trace = {"residual": [], "refined": []}
    history = train_alone(run, cfg, residual_loss(run.nets["pose"], cfg, trace), steps)
    return run.nets["pose"], history, trace


@torch.no_grad()
def rotation_errors(cfg, pose_net=None, max_batches=None):
    """Relative-rotation error against GT (deg) of the training pairs (the first max_batches x EVAL_BATCH items,
    default all), source-major as benchmarks.learning.rotation_errors: {"coarse": R_cp (noise included),
    "refined": T_r T*'s, "residual": T_r's own rotation angle}."""
    out = {"coarse": [], "refined": [], "residual": []}
    for index, batch in enumerate(measured_batches(cfg)):
        if index == max_batches:
            break
        pairs = train.make_pairs(batch, torch.device("cpu"))
        R_gt = batch["T_gt"].transpose(0, 1).reshape(-1, 4, 4)[:, :3, :3].double()  # (S*B,3,3)
        out["coarse"].append(poses.rotation_error_deg(pairs.T_cp[:, :3, :3].double(), R_gt))
        if pose_net is not None:
            T_R = refined_pose(pose_net.eval(), pairs, batch)  # (S*B,4,4)
            out["refined"].append(poses.rotation_error_deg(T_R[:, :3, :3].double(), R_gt))
            out["residual"].append(poses.rotation_error_deg(T_R[:, :3, :3].double(), pairs.T_cp[:, :3, :3].double()))
    return {key: torch.cat(values).numpy() for key, values in out.items() if values}


# ---------------------------------------------------------------------------
# Convex upsampling (Sec. 3.2.1, RAFT): the decoder's mask head alone on GT disparity
# ---------------------------------------------------------------------------

MASK_SCALE_INDEX = 3  # ours: the decoder's coarsest scale, factor 2^3 = 8 (its largest upsampling)
MASK_SIZE = (128, 192)  # ours: the renderer's stored size, so that image and GT depth align pixel for pixel
MASK_STEPS = 1000  # ours: mask-head batches per seed in notebook 07 (at 300 it was worse than bilinear off edges: measured)
MASK_LR = 1e-3  # ours: AdamW rate of the mask head (the CPU setting's --learning_rate)
EDGE_LOG_STEP = 0.1  # ours: a depth discontinuity is a |log depth| step above 0.1 (10%) between adjacent pixels
EDGE_BAND_PX = 4  # ours: the band is the discontinuities dilated by f/2 = 4 px, the reach of a coarse cell


def mask_items(split, data_path=None, size=MASK_SIZE):
    """data.MonoDataset of a split's target frames at `size` (no sources, no augmentation), of train.py's default
    synthetic dataset (rendered where missing) or the one at data_path."""
    cfg = train.make_config(dict(preset="a", height=size[0], width=size[1], threads=1)
                            | ({"data_path": data_path} if data_path else {}))
    train.render_if_missing(cfg)
    lines = data.read_split(os.path.join(cfg.data_path, f"{split}_files.txt"))
    return data.MonoDataset(cfg.data_path, lines, *size, frame_ids=(0,))


def coarse_disparity(depth, factor):
    """GT depth (B,1,H,W) m -> (disparity (B,1,H,W) over its per-image mean, the same area-averaged to 1/factor)."""
    disp = 1 / depth  # (B,1,H,W)
    disp = disp / disp.mean((2, 3), keepdim=True)
    return disp, F.avg_pool2d(disp, factor)  # (B,1,H,W), (B,1,H/f,W/f)


class MaskNet(nn.Module):
    """The convex mask of decoder scale s from the image and the coarse disparity: the image as f x f patches
    (pixel_unshuffle) and log disparity, projected by one 1x1 conv to the scale's decoder channels, into the
    decoder's own mask head (gasmono.DepthDecoder.convs[("mask", s)]), times gasmono.MASK_SCALE as there."""

    def __init__(self, scale=MASK_SCALE_INDEX):
        super().__init__()
        self.factor = 2 ** scale
        channels = gasmono.DECODER_CHANNELS[scale]
        self.project = nn.Conv2d(3 * self.factor ** 2 + 1, channels, 1)
        self.head = gasmono.DepthDecoder(gasmono.RESNET_CHANNELS).convs[("mask", scale)]

    def forward(self, image, coarse):
        """image (B,3,H,W), coarse disparity (B,1,H/f,W/f) -> mask logits (B,9 f^2,H/f,W/f)."""
        x = torch.cat([F.pixel_unshuffle(image, self.factor), coarse.log()], 1)  # (B,3f^2+1,h,w)
        return gasmono.MASK_SCALE * self.head(F.relu(self.project(x)))


def convex(mask_net, image, coarse):
    """gasmono.convex_upsample of the coarse disparity with the learned mask -> (B,1,H,W)."""
    return gasmono.convex_upsample(coarse, mask_net(image, coarse), mask_net.factor)


def bilinear(coarse, size):
    """The baseline: bilinear upsampling of the coarse disparity (B,1,h,w) to `size` -> (B,1,H,W)."""
    return F.interpolate(coarse, size, mode="bilinear", align_corners=False)


def train_mask(seed, items, steps=MASK_STEPS, batch_size=8):
    """MaskNet trained alone on `items` (mask_items) by L1 to the full-resolution GT disparity -> (MaskNet, losses)."""
    train.seed_everything(seed)
    mask_net = MaskNet()
    optimizer = torch.optim.AdamW(mask_net.parameters(), lr=MASK_LR)
    loader = torch.utils.data.DataLoader(items, batch_size=batch_size, shuffle=True, drop_last=True,
                                         generator=torch.Generator().manual_seed(seed))
    history = []
    while len(history) < steps:
        for batch in loader:
            disp, coarse = coarse_disparity(batch["depth_gt"], mask_net.factor)
            loss = (convex(mask_net, batch["images"][:, 0], coarse) - disp).abs().mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            history.append(loss.item())
            if len(history) == steps:
                break
    return mask_net.eval(), history


def edge_band(depth, band=EDGE_BAND_PX, step=EDGE_LOG_STEP):
    """Pixels within `band` px of a depth discontinuity (a |log depth| step above `step` between neighbours, both
    of them marked): (B,1,H,W) -> bool."""
    log_depth = depth.log()
    step_x = (log_depth[..., :, 1:] - log_depth[..., :, :-1]).abs() > step  # (B,1,H,W-1)
    step_y = (log_depth[..., 1:, :] - log_depth[..., :-1, :]).abs() > step  # (B,1,H-1,W)
    edges = torch.zeros_like(depth, dtype=torch.bool)
    edges[..., :, 1:] |= step_x
    edges[..., :, :-1] |= step_x
    edges[..., 1:, :] |= step_y
    edges[..., :-1, :] |= step_y
    return F.max_pool2d(edges.float(), 2 * band + 1, 1, band) > 0


def mask_entropy(logits, factor):
    """Normalised entropy of convex_upsample's 9 weights at every fine pixel (1: uniform blur, 0: one
    neighbour): logits (B,9 f^2,h,w) -> (B,1,h f,w f)."""
    B, _, h, w = logits.shape
    weights = torch.softmax(logits.reshape(B, 9, factor * factor, h, w), dim=1)  # (B,9,f^2,h,w)
    entropy = -(weights * weights.clamp_min(1e-12).log()).sum(1) / np.log(9)  # (B,f^2,h,w)
    return F.pixel_shuffle(entropy, factor)  # (B,1,H,W)


@torch.no_grad()
def upsampling_errors(mask_net, items, max_batches=None):
    """AbsRel of depth (1 / upsampled disparity against 1 / GT disparity) in the edge band and away from it, for
    bilinear, the uniform convex mask (zero logits) and the learned one, and the learned mask's mean entropy in
    each region -> {method: {"edge": .., "flat": ..}}."""
    sums, counts = {}, {"edge": 0, "flat": 0}
    for index, batch in enumerate(torch.utils.data.DataLoader(items, batch_size=EVAL_BATCH)):
        image, f = batch["images"][:, 0], mask_net.factor
        disp, coarse = coarse_disparity(batch["depth_gt"], f)
        logits = mask_net(image, coarse)
        up = {"bilinear": bilinear(coarse, disp.shape[-2:]), "uniform convex": gasmono.convex_upsample(
            coarse, torch.zeros_like(logits), f), "learned convex": gasmono.convex_upsample(coarse, logits, f)}
        values = {name: (disp / u - 1).abs() for name, u in up.items()} | {"entropy": mask_entropy(logits, f)}
        band = edge_band(batch["depth_gt"])
        for region, where in (("edge", band), ("flat", ~band)):
            counts[region] += int(where.sum())
            for name, value in values.items():
                sums.setdefault(name, {"edge": 0.0, "flat": 0.0})[region] += float(value[where].sum())
        if index + 1 == max_batches:
            break
    return {name: {region: total / counts[region] for region, total in regions.items()}
            for name, regions in sums.items()}


# ---------------------------------------------------------------------------
# ISD (Algorithm 1, Eq. 7): the label d_best of a briefly trained depth network against GT
# ---------------------------------------------------------------------------

def median_scaled(depth, gt):
    """Per image, depth x median(gt) / median(depth) (the evaluation's median scaling): (B,1,H,W) x2."""
    ratio = gt.flatten(1).median(1)[0] / depth.flatten(1).median(1)[0]  # (B,)
    return depth * ratio[:, None, None, None]


@torch.no_grad()
def isd_label(nets, preset, pairs, cfg):
    """Algorithm 1, rows 6-14, as train.compute_losses picks it: the full-resolution disparities of every scale,
    the label (losses.isd_select on train.scale_terms' error maps) and which scale won each pixel."""
    out = train.forward(nets, preset, pairs, cfg)
    errors = [train.scale_terms(pairs, out.native[s], out.full[s], out.T, out.T_R, cfg, s).isd_error
              for s in cfg.scales]  # (B,1,H,W) each
    disps = [out.full[s] for s in cfg.scales]  # (B,1,H,W) each
    best, _ = losses.isd_select(disps, errors)
    winner = torch.stack([d == best for d in disps]).float().argmax(0)  # (B,1,H,W) first scale equal to the label
    return disps, best, winner


def label_errors(disps, best, winner, depth_gt, cfg):
    """AbsRel against GT of the scale-0 prediction and of the label, median-scaled alike (the prediction's
    ratio), on the pixels where a coarser scale won -> (prediction, label, share of those pixels)."""
    pred = train.to_depth(disps[0], cfg)  # (B,1,H,W)
    ratio = median_scaled(pred, depth_gt) / pred  # (B,1,H,W), one value per image
    coarser = winner > 0
    rel = {name: ((train.to_depth(d, cfg) * ratio - depth_gt).abs() / depth_gt)[coarser]
           for name, d in (("prediction", disps[0]), ("label", best))}
    return rel["prediction"].mean().item(), rel["label"].mean().item(), coarser.float().mean().item()


def label_gain(disps, best, winner, depth_gt, cfg):
    """Per pixel, the label's AbsRel against GT minus the scale-0 prediction's (negative: the label is closer),
    both median-scaled by the prediction's ratio as label_errors does, on the pixels a coarser scale won
    (NaN elsewhere): disps 4 x (B,1,H,W), best (B,1,H,W), winner (B,1,H,W), depth_gt (B,1,H,W) m -> (B,1,H,W)."""
    pred = train.to_depth(disps[0], cfg)  # (B,1,H,W)
    ratio = median_scaled(pred, depth_gt) / pred  # (B,1,H,W), one value per image
    rel = [(train.to_depth(d, cfg) * ratio - depth_gt).abs() / depth_gt for d in (disps[0], best)]  # (B,1,H,W) x2
    return (rel[1] - rel[0]).masked_fill(winner == 0, float("nan"))


def full_disparities(depth_net, images):
    """The depth net's 4 disparities at the input size (train.full_resolution): (B,3,H,W) -> 4 x (B,1,H,W)."""
    return [train.full_resolution(d, images.shape[-2:]) for d in depth_net(images)]


def distil(depth_net, disps_best, images, steps, lr):
    """`steps` AdamW steps of L_ISD alone (Eq. 7, averaged over the 4 scales as train.compute_losses) towards
    the fixed labels (B,1,H,W) of a batch's target frames (B,3,H,W), in the network's current mode (eval: batch
    norm at the running statistics the label was computed with) -> the L_ISD of every step."""
    optimizer = torch.optim.AdamW(depth_net.parameters(), lr=lr)
    history = []
    for _ in range(steps):
        disps = full_disparities(depth_net, images)  # 4 x (B,1,H,W)
        loss = sum(losses.isd_loss(d, disps_best) for d in disps) / len(disps)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        history.append(loss.item())
    return history


# ---------------------------------------------------------------------------
# The learning benchmark's stored Table 1, read for notebooks 03, 04 and 09
# ---------------------------------------------------------------------------

POSENET_ROWS = learning.POSENET_ROWS  # PoseNet predicts R or t: no claim is read from them
POSENET_NOTE = "PoseNet not learned at this budget"  # learning.POSENET_MARK without its link


def load_store(store=learning.STORE):
    """Every result in the learning benchmark's store (sorted by row as in learning.ROWS, then seed), each with its
    row's meaning."""
    results = [train.read_json(os.path.join(store, name)) for name in sorted(os.listdir(store))
               if name.endswith(".json")] if os.path.isdir(store) else []
    order = list(learning.ROWS)
    results.sort(key=lambda r: (order.index(r["preset"]) if r["preset"] in order else len(order), r["seed"]))
    return [dict(r, meaning=learning.row_meaning(r["preset"])) for r in results]


def table_status(md_path):
    """{row: status} from the status column of every table in the learning benchmark's markdown (learning.
    write_results: "current" or "stale: why"); {} when the file is missing."""
    if not os.path.isfile(md_path):
        return {}
    status, column = {}, None
    with open(md_path) as f:
        for line in f:
            cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
            if not line.startswith("|"):
                column = None
            elif cells[0] == "row" and "status" in cells:
                column = cells.index("status")
            elif column is not None and len(cells) > column and not set(cells[0]) <= set("-"):
                status[cells[0]] = cells[column]
    return status


def written_reasons(status):
    """The kinds of reason ("code", "data", "config") in a status cell of learning.write_results, e.g. "stale:
    seed 1: code (3: ...); data (renders differ)" -> {"code", "data"}."""
    words = re.sub(r"\([^()]*\)", "", status).replace("stale:", "").split(";")
    return {re.sub(r"^\s*seed \d+:", "", part).split()[0] for part in words if part.strip()}


def code_changed(result, now):
    """Whether a stored learning result's code fingerprint differs from `now` (provenance.code_fingerprint of
    learning.run_job) in any name that can change a number (learning.NO_EFFECT left out)."""
    return any(not provenance.stopped(name, learning.NO_EFFECT)
               for name in provenance.differences(result["provenance"]["code"], now))


def stored_table(json_path=None, md_path=None, names=learning.TABLE1, now=None):
    """The learning benchmark's stored results (benchmarks/learning_results.json, written with the .md beside it
    by `python -m benchmarks.learning --cached_only`) per row of `names`: [{"row", "meaning", "abs_rel" (one per
    seed), "seeds", "mean", "spread", "ratio" (to the constant depth map), "status", "posenet" (a POSENET_ROWS
    row)}]; row h is row a's runs. status: "current", "missing", or "stale (...)": the seeds whose code differs
    from this checkout's, or the reason the .md's status column gives (data, config); "; missing seed N" where a
    seed of learning.SEEDS has no result. now: this checkout's code fingerprint (computed when None)."""
    json_path = json_path or os.path.splitext(learning.RESULTS_FILE)[0] + ".json"
    md_path = md_path or learning.RESULTS_FILE
    results = train.read_json(json_path) or []
    written = table_status(md_path)
    now = now or provenance.code_fingerprint([learning.run_job], stop=learning.NO_EFFECT)
    rows = []
    for name in names:
        runs = sorted((r for r in results if r["preset"] == learning.SAME_AS.get(name, name)), key=lambda r: r["seed"])
        values = [r["metrics"]["abs_rel"] for r in runs]
        constant = runs[0]["metrics"]["baselines"]["constant"]["abs_rel"] if runs else float("nan")
        old_code = [r["seed"] for r in runs if code_changed(r, now)]
        other = [kind for kind in ("data", "config") if kind in written_reasons(written.get(name, ""))]
        reasons = ([f"code: seed {', '.join(map(str, old_code))}"] if old_code else []) + other
        status = "missing" if not runs else f"stale ({'; '.join(reasons)})" if reasons else "current"
        lacking = [seed for seed in learning.SEEDS if runs and seed not in {r["seed"] for r in runs}]
        if lacking:
            status += "; missing seed " + ", ".join(map(str, lacking))
        scale_std = [r["metrics"]["scale_std"] for r in runs]
        rows.append(dict(row=name, meaning=learning.row_meaning(name), abs_rel=values, seeds=len(values),
                         mean=float(np.mean(values)) if values else float("nan"),
                         spread=float(np.ptp(values)) if values else float("nan"),
                         ratio=float(np.mean(values)) / constant if values else float("nan"),
                         scale_std=float(np.mean(scale_std)) if runs else float("nan"),
                         scale_std_spread=float(np.ptp(scale_std)) if runs else float("nan"),
                         status=status, posenet=name in POSENET_ROWS))
    return rows


def read_claims(table):
    """Each claim of the paper (learning.PAPER_CLAIMS: better row, worse row, metric) read from stored_table's
    rows: [(claim, "better vs worse", worse - better or None, larger seed spread or None, reading)]. A claim is not
    read where a row is a PoseNet row (POSENET_NOTE), missing, or stale; a difference inside the larger seed
    spread of its two rows is not established."""
    rows = {row["row"]: row for row in table}
    readings = []
    for better, worse, metric, claim in learning.PAPER_CLAIMS:
        b, w = rows.get(better), rows.get(worse)
        pair = f"{better} vs {worse}"
        if b is None or w is None or not b["seeds"] or not w["seeds"]:
            readings.append((claim, pair, None, None, "not measured"))
            continue
        value, spread = ("mean", "spread") if metric == "abs_rel" else (metric, f"{metric}_spread")
        diff = w[value] - b[value]
        noise = max(b[spread], w[spread])
        side = "agrees" if diff > 0 else "opposite"
        if b["posenet"] or w["posenet"]:
            reading = f"not read: {POSENET_NOTE}"
        elif min(b["seeds"], w["seeds"]) < 2:
            reading = f"{side}, 1 seed: no spread yet"
        else:
            reading = f"{side}, {'beyond' if abs(diff) > noise else 'within'} the seed spread"
        if b["status"] != "current" or w["status"] != "current":
            reading += " (stale results)"
        readings.append((claim, pair, diff, noise, reading))
    return readings


# ---------------------------------------------------------------------------
# The room as a point cloud (notebook 10): train.run_cloud's fusion, poses.fuse_depths, on a rendered clip
# ---------------------------------------------------------------------------

CLOUD_UNIT = 2.5  # ours: COLMAP-like units per metre (a video's reconstruction has a unit of its own)
CLOUD_POINTS = 300  # ours: COLMAP-like points per 64x96 keyframe (COLMAP triangulated 548-2458 per 256x320 one)
CLOUD_POINT_NOISE = 0.006  # ours: their relative depth scatter (COLMAP's within a frame: 0.3-0.8%, measured)
NETWORK_SCALE_SPREAD = 0.05  # ours: a network's depth unit wanders from frame to frame, log std
NETWORK_ERROR = 0.08  # ours: ... and within a frame, a smooth log error up to this (a wall too near on one side)
ERROR_BUMP_SIGMA = 0.2  # ours: the error's bump, a Gaussian of this fraction of the width


def smooth_error(rng, height, width):
    """(H,W) a network-like log-depth error of at most NETWORK_ERROR: a random tilt plus a Gaussian bump."""
    v, u = np.mgrid[:height, :width] / width  # (H,W) in widths
    centre = rng.uniform([0, 0], [height / width, 1])
    bump = np.exp(-((v - centre[0]) ** 2 + (u - centre[1]) ** 2) / (2 * ERROR_BUMP_SIGMA ** 2))
    field = rng.normal() * (u - u.mean()) + rng.normal() * (v - v.mean()) + rng.normal() * bump  # (H,W)
    return NETWORK_ERROR * field / np.abs(field).max()


def network_like_views(sequence, keyframes, seed):
    """poses.DepthView of each keyframe of a rendered clip as the video path gets them, with what goes wrong
    there: the GT pose and CLOUD_POINTS COLMAP-like points (GT depth x (1 + CLOUD_POINT_NOISE noise)) in
    CLOUD_UNIT units per metre, and the depth a network predicts: GT x a unit of its own (NETWORK_SCALE_SPREAD)
    x exp(`smooth_error`)."""
    rng = np.random.default_rng(seed)
    H, W = sequence.depths.shape[1:]
    views = []
    for index in keyframes:
        gt = sequence.depths[index]  # (H,W) metres
        depth = gt * np.exp(rng.normal() * NETWORK_SCALE_SPREAD + smooth_error(rng, H, W))  # (H,W) its own unit
        u, v = rng.integers(0, W, CLOUD_POINTS), rng.integers(0, H, CLOUD_POINTS)  # (M,)
        z = CLOUD_UNIT * gt[v, u] * (1 + CLOUD_POINT_NOISE * rng.normal(size=CLOUD_POINTS))  # (M,)
        E = sequence.poses[index].copy()  # (4,4) cam_from_world, metres
        E[:3, 3] *= CLOUD_UNIT
        views.append(poses.DepthView(sequence.images[index], depth, sequence.K, E, np.column_stack([u, v, z])))
    return views


def with_wrong_patch(view, centre, radius, factor):
    """A view whose depth is `factor` x itself in a disk (a wrong object) with no COLMAP point in it (a plain
    surface: nothing to match) -> (the view, (H,W) bool disk)."""
    H, W = view.depth.shape
    v, u = np.mgrid[:H, :W]
    disk = (v - centre[0]) ** 2 + (u - centre[1]) ** 2 <= radius ** 2  # (H,W)
    su, sv = np.round(view.sparse[:, 0]).astype(int), np.round(view.sparse[:, 1]).astype(int)
    outside = ~disk[np.clip(sv, 0, H - 1), np.clip(su, 0, W - 1)]  # (M,)
    return view._replace(depth=np.where(disk, view.depth * factor, view.depth), sparse=view.sparse[outside]), disk


def cloud_scores(cloud, sequence, keyframes, seed):
    """benchmarks/cloud.py's scores of a fused cloud against the rendered room: accuracy (median distance to its
    faces, m) and completeness (its GT surface within 5 cm), after the similarity of the camera centres."""
    centres = poses.camera_centres(sequence.poses[keyframes])  # (F,3) metres
    to_gt = poses.align_similarity(centres * CLOUD_UNIT, centres)
    room = data.sample_room(np.random.default_rng(seed))  # render_clip's first draw
    return cloud_benchmark.score(cloud.points, to_gt, room, cloud_benchmark.gt_surface(sequence, keyframes))
