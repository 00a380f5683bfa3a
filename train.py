"""Training, evaluation and prediction of GasMono (Zhao et al., "GasMono", ICCV 2023).

Implements, from the paper:
  * Sec. 3.1, Eq. 1 -- view synthesis of the target from each source frame with the predicted depth and
    the relative pose T_{t->s} (`reprojection_errors`, through poses.warp);
  * Sec. 3.1.1, Eq. 2 -- Optim_t: T* = [R_cp | s t_cp + dt], s and dt from AlignNet (`estimate_pose`);
  * Sec. 3.1.2 -- Optim_R: a residual pose T_r = PoseNet(I~_t, I_t) applied after T* (`residual_pose`);
  * Sec. 3.2.2, Algorithm 1 -- iterative self-distillation: n forward/backward/step iterations per batch,
    the per-pixel best disparity carried across them (`train_batch`);
  * Sec. 3.3, Eqs. 4-8 -- photometric error, minimum reprojection with auto-mask, smoothness, ISD and the
    total loss, averaged over scales (`compute_losses`, `scale_terms`);
  * Sec. 4.1 -- the training settings (`Config` defaults) and Table 1 -- every ablation row as a preset
    of switches over one code path (`PRESETS`);
  * `--recipe authors` -- the loss and settings of the authors' code (github:zxcqlf/GasMono at 8a4c1ed) where
    it departs from the paper's text (`AUTHORS_RECIPE`, `authors_terms`, `optimizer_groups`; README "Where we
    differ");
with the Monodepth2 conventions around them: checkpoint folders, evaluation with per-image median scaling,
prediction to 16-bit PNG, and DistributedDataParallel under `torchrun`; ours: the depth of posed frames fused
into one point cloud of the room (`run_cloud`, through poses.fuse_depths); and one process per run folder
(`claim_run_dir`), a full disk as one line (`poses.NoSpace`).

Reading order: the method first, top-down as the paper: Table 1's presets (`PRESETS`), then one training
step -- a batch as (target, source) pairs, the pose estimate, reprojection, the loss terms and Algorithm 1
(`train_batch`) -- and the loop that calls it (`run_epoch`). Run management follows: configuration and the
command line, the main job `train`, networks and checkpoints, data, evaluation and prediction, logging and the
time estimate, the video command (depth video and point cloud) and `main`.

Pose convention: every network sees the pair (target, source) in that order and its output is read as
T_{t->s} directly, for both source frames. Monodepth2 instead feeds frames in temporal order and inverts
the pose of frame -1; both are learnable, ours keeps a single code path shared with the coarse poses.

Usage:  python train.py                                  # synthetic rooms: render, COLMAP, train, evaluate
        python train.py --data nyu --data_path DIR      # the paper's NYUv2 setting
        python train.py --eval_only --load_weights_folder W --data synthetic
        python train.py --predict IMAGE_OR_DIR --load_weights_folder W --out DIR
        python train.py --predict FRAMES_DIR --load_weights_folder W --out DIR --cloud  # and cloud.ply
        torchrun --nproc_per_node N train.py ...        # DistributedDataParallel
"""
import argparse
import collections
import contextlib
import dataclasses
import datetime
import errno
import functools
import io
import itertools
import json
import math
import os
import random
import shutil
import sys
import time
import warnings
import zlib
from typing import Callable, NamedTuple

import cv2
import matplotlib.image
import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from matplotlib.figure import Figure  # drawn and saved without pyplot: no global backend is chosen
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler

import data
import gasmono
import losses
import poses


# ---------------------------------------------------------------------------
# Table 1 as presets
# ---------------------------------------------------------------------------

ROTATION_SOURCES = ("posenet", "coarse")
TRANSLATION_SOURCES = ("posenet", "coarse", "coarse+scale", "coarse+shift", "coarse+scale+shift")


@dataclasses.dataclass(frozen=True)
class Preset:
    """One row of Table 1: switches over the same training step."""
    meaning: str
    mpvit: bool  # depth encoder: MPViT with convex upsampling (Sec. 3.2.1), else Monodepth2's ResNet-18
    rotation: str  # R_{t->s} from PoseNet or from the COLMAP coarse pose
    translation: str  # t_{t->s}: PoseNet, coarse, or coarse refined by AlignNet's scale and/or shift (Eq. 2)
    optim_R: bool = False  # residual PoseNet after T* and the beta-weighted second reconstruction (Sec. 3.1.2)
    isd: bool = False  # iterative self-distillation (Algorithm 1, Eq. 7)

    def __post_init__(self):
        if self.rotation not in ROTATION_SOURCES or self.translation not in TRANSLATION_SOURCES:
            raise ValueError(f"preset {self.meaning!r}: unknown pose source {self.rotation}/{self.translation}")
        if self.optim_R and not self.uses_coarse:
            raise ValueError(f"preset {self.meaning!r}: Optim_R refines a coarse pose; it needs one")

    @property
    def uses_align(self):
        """AlignNet is built when the translation is rescaled or shifted (Optim_t)."""
        return "scale" in self.translation or "shift" in self.translation

    @property
    def uses_pose(self):
        return "posenet" in (self.rotation, self.translation) or self.optim_R

    @property
    def uses_coarse(self):
        return self.rotation == "coarse" or self.translation != "posenet"


MONODEPTH2 = Preset("Monodepth2: PoseNet R,t", mpvit=False, rotation="posenet", translation="posenet")
FULL = Preset("full GasMono: MPViT + CP + Optim_t + Optim_R + ISD", mpvit=True, rotation="coarse",
              translation="coarse+scale+shift", optim_R=True, isd=True)
PRESETS = {
    "a": MONODEPTH2,
    "b": Preset("raw COLMAP R_cp, t_cp", mpvit=False, rotation="coarse", translation="coarse"),
    "c": Preset("R_cp + t from PoseNet", mpvit=False, rotation="coarse", translation="posenet"),
    "d": Preset("R from PoseNet + t_cp", mpvit=False, rotation="posenet", translation="coarse"),
    "e": Preset("R_cp, s*t_cp (AlignNet scale)", mpvit=False, rotation="coarse", translation="coarse+scale"),
    "f": Preset("R_cp, t_cp+dt (AlignNet shift)", mpvit=False, rotation="coarse", translation="coarse+shift"),
    "g": Preset("R_cp, s*t_cp+dt (Eq. 2)", mpvit=False, rotation="coarse", translation="coarse+scale+shift"),
    "h": dataclasses.replace(MONODEPTH2, meaning="Monodepth2 (= a)"),
    "i": Preset("+ MPViT", mpvit=True, rotation="posenet", translation="posenet"),
    "j": Preset("+ MPViT + CP (raw coarse poses)", mpvit=True, rotation="coarse", translation="coarse"),
    "k": Preset("+ MPViT + CP + Optim_t", mpvit=True, rotation="coarse", translation="coarse+scale+shift"),
    "l": Preset("+ MPViT + CP + Optim_t + Optim_R", mpvit=True, rotation="coarse",
                translation="coarse+scale+shift", optim_R=True),
    "m": Preset("+ MPViT + ISD", mpvit=True, rotation="posenet", translation="posenet", isd=True),
    "n": Preset("+ MPViT + CP + Optim_t + ISD", mpvit=True, rotation="coarse",
                translation="coarse+scale+shift", isd=True),
    "o": FULL,
}


def presets_help():
    """The presets table shown by --help."""
    rows = [f"  {k}  {p.meaning:<52} R:{p.rotation:<7} t:{p.translation:<18}"
            f" {'MPViT' if p.mpvit else 'ResNet18'}{' +Optim_R' if p.optim_R else ''}{' +ISD' if p.isd else ''}"
            for k, p in PRESETS.items()]
    return "presets (Table 1 rows, --preset):\n" + "\n".join(rows)


# ---------------------------------------------------------------------------
# The step, 1: a batch as (target, source) pairs
# ---------------------------------------------------------------------------

class Frames(NamedTuple):
    """Target and source frames, sources stacked source-major: row k*B + b is source k of item b."""
    target: torch.Tensor  # (B,3,H,W) I_t
    target_rep: torch.Tensor  # (S*B,3,H,W) I_t repeated for every source
    source: torch.Tensor  # (S*B,3,H,W) I_s


class Pairs(NamedTuple):
    """A batch as (target, source) pairs, sources stacked source-major: row k*B + b is source k of item b."""
    target: torch.Tensor  # (B,3,H,W) I_t
    target_rep: torch.Tensor  # (S*B,3,H,W) I_t repeated for every source
    source: torch.Tensor  # (S*B,3,H,W) I_s
    K: torch.Tensor  # (S*B,4,4) pixels at (H,W)
    inv_K: torch.Tensor  # (S*B,4,4)
    T_cp: torch.Tensor  # (S*B,4,4) coarse T_{t->s}, or None
    identity: torch.Tensor  # (B,S,H,W) F(I_s, I_t) of the unwarped sources (auto-mask)
    raw: Frames = None  # the un-augmented frames the losses compare (--unaugmented_loss); None: the ones above


def loss_frames(pairs):
    """The frames that every loss compares and every warp samples: un-augmented under --unaugmented_loss
    (Monodepth2, the authors), else the networks' inputs."""
    return pairs.raw if pairs.raw is not None else Frames(pairs.target, pairs.target_rep, pairs.source)


def per_source(err, num_sources):
    """(S*B,1,H,W) source-major errors -> (B,S,H,W), one channel per source as min_reprojection wants."""
    return err.reshape(num_sources, -1, *err.shape[-2:]).transpose(0, 1)


def as_frames(images):
    """(B,F,3,H,W) frames of a batch, the target first -> Frames."""
    target = images[:, 0]  # (B,3,H,W)
    source = images[:, 1:].transpose(0, 1).reshape(-1, *images.shape[2:])  # (S*B,3,H,W)
    return Frames(target, target.repeat(images.shape[1] - 1, 1, 1, 1), source)


def make_pairs(batch, device, relative_l1=False):
    """Move a MonoDataset batch to `device` and arrange it as (target, source) pairs; with "raw_images"
    (--unaugmented_loss) the losses compare those. relative_l1: the identity errors of the authors' code."""
    frames = as_frames(batch["images"].to(device))
    raw = as_frames(batch["raw_images"].to(device)) if "raw_images" in batch else None
    compared = raw if raw is not None else frames
    num_sources = batch["images"].shape[1] - 1
    T_cp = batch["T_cp"].to(device).transpose(0, 1).reshape(-1, 4, 4) if "T_cp" in batch else None  # (S*B,4,4)
    identity = per_source(losses.photometric_error(compared.source, compared.target_rep, relative=relative_l1),
                          num_sources)  # (B,S,H,W)
    return Pairs(*frames, batch["K"].to(device).repeat(num_sources, 1, 1),
                 batch["inv_K"].to(device).repeat(num_sources, 1, 1), T_cp, identity, raw)


# ---------------------------------------------------------------------------
# The step, 2: the pose estimate (Sec. 3.1.1 Optim_t, Sec. 3.1.2 Optim_R)
# ---------------------------------------------------------------------------

def estimate_pose(nets, preset, pairs):
    """T_{t->s} (S*B,4,4) as the preset composes it: PoseNet, coarse COLMAP, or Eq. 2 with AlignNet.
    Also returns AlignNet's mean scale (1 when unused), for the log."""
    R = pairs.T_cp[:, :3, :3] if preset.rotation == "coarse" else None  # (S*B,3,3)
    t = pairs.T_cp[:, :3, 3] if preset.translation != "posenet" else None  # (S*B,3)
    if preset.rotation == "posenet" or preset.translation == "posenet":
        axisangle, translation = nets["pose"](pairs.target_rep, pairs.source)  # (S*B,3) x2
        R = poses.axis_angle_to_matrix(axisangle) if R is None else R
        t = translation if t is None else t
    T = poses.rigid(R, t)  # (S*B,4,4)
    if not preset.uses_align:
        return T, 1.0
    scale, dt = nets["align"](pairs.target_rep, pairs.source)  # (S*B,1), (S*B,3)
    scale = scale if "scale" in preset.translation else torch.ones_like(scale)
    dt = dt if "shift" in preset.translation else torch.zeros_like(dt)
    # Eq. 2: t* = s * t_cp + dt, R_cp kept
    return poses.refine_translation(T, scale, dt), scale.detach().mean().item()


def residual_pose(pose_net, warped, target_rep, T_star):
    """Optim_R (Sec. 3.1.2): T_r = PoseNet(I~_t, I_t), T = T_r (x) T*. (S*B,3,H,W) x2, (S*B,4,4) -> (S*B,4,4).
    The warped image keeps its gradient, as in the authors' code."""
    axisangle, translation = pose_net(warped, target_rep)  # (S*B,3) x2
    return poses.compose_residual(poses.pose_from_axis_angle(axisangle, translation), T_star)


# ---------------------------------------------------------------------------
# The step, 3: reprojection (Eq. 1, Eq. 4) and the forward pass
# ---------------------------------------------------------------------------

def to_depth(disp, cfg):
    """Monodepth2's disp_to_depth: sigmoid disparity -> depth in [min_depth, max_depth] metres."""
    return gasmono.disp_to_depth(disp, cfg.min_depth, cfg.max_depth)[1]


def full_resolution(disp, size):
    """Coarse Monodepth2 disparities bilinearly upsampled to the input size (v1_multiscale=False);
    convex-upsampled ones already have it."""
    return disp if disp.shape[-2:] == size else F.interpolate(disp, size, mode="bilinear", align_corners=False)


COMPILED_PHOTOMETRIC_ERROR = torch.compile(losses.photometric_error, dynamic=False)  # compiles at its first call


def uses_relative_l1(cfg):
    """--recipe authors: Eq. 4's L1 term relative to the target, as the authors' trainer.py:397."""
    return cfg.recipe == "authors"


def warp_sources(pairs, depth, T, source=None):
    """Eq. 1 for every source: warp(I_s, D_t, T_{t->s}) -> (S*B,3,H,W). depth (B,1,H,W); `source` (S*B,3,H,W)
    replaces the loss frames' sources (the authors' Optim_R samples I~_t again)."""
    source = loss_frames(pairs).source if source is None else source
    depth = depth.repeat(source.shape[0] // depth.shape[0], 1, 1, 1)  # (S*B,1,H,W)
    return poses.warp(source, depth, T, pairs.K, pairs.inv_K)


def photometric_errors(pairs, warped, cfg):
    """Eq. 4 of every warped source against the target: (S*B,3,H,W) -> (B,S,H,W).
    --compile_loss: Eq. 4 by COMPILED_PHOTOMETRIC_ERROR."""
    photometric_error = COMPILED_PHOTOMETRIC_ERROR if cfg.compile_loss else losses.photometric_error
    err = photometric_error(warped, loss_frames(pairs).target_rep, relative=uses_relative_l1(cfg))  # (S*B,1,H,W)
    return per_source(err, warped.shape[0] // pairs.target.shape[0])


def reprojection_errors(pairs, depth, T, cfg, source=None):
    """Eq. 1 then Eq. 4: F(warp(I_s, D_t, T_{t->s}), I_t) for every source. depth (B,1,H,W) -> (B,S,H,W)."""
    return photometric_errors(pairs, warp_sources(pairs, depth, T, source), cfg)


class Outputs(NamedTuple):
    """What `forward` computes for a batch of pairs."""
    native: list  # 4 x (B,1,h_s,w_s) disparities at each decoder scale's own size
    full: list  # 4 x (B,1,H,W) the same at the input size
    T: torch.Tensor  # (S*B,4,4) T_{t->s} as the preset composes it (T* under Optim_t)
    T_R: torch.Tensor  # (S*B,4,4) T_r (x) T* of Optim_R, or None
    mean_scale: float  # AlignNet's mean scale s (1 when unused), for the log


def forward(nets, preset, pairs, cfg):
    """DepthNet, pose composition and Optim_R: disparities (native and full size), T* and T_r (x) T*."""
    native = nets["depth"](pairs.target)  # 4 x (B,1,h_s,w_s)
    full = [full_resolution(d, pairs.target.shape[-2:]) for d in native]  # 4 x (B,1,H,W)
    T, mean_scale = estimate_pose(nets, preset, pairs)  # (S*B,4,4)
    T_R = None
    if preset.optim_R:
        warped = warp_sources(pairs, to_depth(full[0], cfg), T)  # (S*B,3,H,W) I~_t with T*
        T_R = residual_pose(nets["pose"], warped, pairs.target_rep, T)  # (S*B,4,4)
    return Outputs(native, full, T, T_R, mean_scale)


# ---------------------------------------------------------------------------
# The step, 4: the loss terms (Eqs. 5-8; --recipe authors)
# ---------------------------------------------------------------------------

class ScaleTerms(NamedTuple):
    """The loss terms of one decoder scale (`scale_terms`, `authors_terms`); each field means the same in both
    recipes and every preset, only how the recipe computes it differs."""
    rec_t: torch.Tensor  # () L_rec^t (Eq. 5): the sources warped with T, the pose before any Optim_R (T* under Optim_t)
    rec_r: torch.Tensor  # () L_rec^R: the reconstruction after Optim_R's residual T_r; 0 without Optim_R
    smooth: torch.Tensor  # () L_smooth (Eq. 6) weighted 1/2^s
    isd_error: torch.Tensor  # (B,1,H,W) per-pixel error that picks the ISD label (Algorithm 1)
    automask: torch.Tensor  # () share of pixels where a warped source beats the identity, in isd_error's reconstruction


def scale_terms(pairs, disp_native, disp_full, T, T_R, cfg, scale):
    """Loss terms at one scale: L_rec with T (Eq. 5, auto-masked), L_rec with T_r (x) T*, smoothness of this
    scale's own disparity against the image at its size weighted 1/2^s (Monodepth2), and the ISD error map
    (per-pixel minimum over sources of the Optim_t reconstruction error, no identity)."""
    depth = to_depth(disp_full, cfg)  # (B,1,H,W)
    err_t = reprojection_errors(pairs, depth, T, cfg)  # (B,S,H,W)
    rec_t, mask = losses.min_reprojection(err_t, pairs.identity)  # (B,1,H,W) x2
    rec_r = losses.min_reprojection(reprojection_errors(pairs, depth, T_R, cfg), pairs.identity)[0].mean() \
        if T_R is not None else rec_t.new_zeros(())
    image = F.interpolate(loss_frames(pairs).target, disp_native.shape[-2:], mode="area")  # (B,3,h_s,w_s)
    smooth = losses.smoothness(disp_native, image) / 2 ** scale
    return ScaleTerms(rec_t=rec_t.mean(), rec_r=rec_r, smooth=smooth, isd_error=err_t.min(1, keepdim=True)[0],
                      automask=mask.mean())


def authors_optim_t(pairs, outputs, cfg):
    """The authors' Optim_t term (trainer.py:272-302, 462-464, 489-493): I~_t warped once, with scale 0's depth
    and T*, auto-masked, the same at every scale. Returns I~_t (S*B,3,H,W) and its L_rec ()."""
    warped = warp_sources(pairs, to_depth(outputs.full[0], cfg), outputs.T)  # (S*B,3,H,W)
    return warped, losses.min_reprojection(photometric_errors(pairs, warped, cfg), pairs.identity)[0].mean()


def authors_scale(pairs, disp_full, T, cfg, scale, source=None):
    """The reconstruction the authors' code optimises at weight 1 at one scale (trainer.py:442-512): the
    sources, or `source` (I~_t under Optim_R, trainer.py:383-389), warped with T, auto-masked; and smoothness
    of the full-size disparity against the full-size image (trainer.py:508-512). Returns the (B,1,H,W) error
    map, which also picks the ISD label (trainer.py:502), L_smooth / 2^s and the auto-mask's share."""
    err, mask = losses.min_reprojection(reprojection_errors(pairs, to_depth(disp_full, cfg), T, cfg, source),
                                        pairs.identity)  # (B,1,H,W) x2
    smooth = losses.smoothness(disp_full, loss_frames(pairs).target) / 2 ** scale
    return err, smooth, mask.mean()


def authors_terms(outputs, pairs, cfg, preset):
    """ScaleTerms of every scale as the authors' code computes them (--recipe authors), the fields as in
    scale_terms. Without Optim_R (their code without --use_posegt) their one reconstruction warps the sources
    with T: L_rec^t, at each scale's depth. Under Optim_R, L_rec^t is their Optim_t term, scale 0's at every
    scale, and L_rec^R warps I~_t a second time, with T_r alone ((T_r T*) T*^-1). The ISD error and auto-mask
    are those of the reconstruction their code weights 1 (authors_scale's): L_rec^R's under Optim_R, else
    L_rec^t's."""
    if not preset.optim_R:
        per_scale = [authors_scale(pairs, outputs.full[s], outputs.T, cfg, s) for s in cfg.scales]
        return [ScaleTerms(rec_t=err.mean(), rec_r=err.new_zeros(()), smooth=smooth, isd_error=err,
                           automask=automask) for err, smooth, automask in per_scale]
    warped, rec_t = authors_optim_t(pairs, outputs, cfg)  # I~_t (S*B,3,H,W) and L_rec^t ()
    T_r = poses.compose(outputs.T_R, poses.invert_pose(outputs.T))  # (S*B,4,4)
    per_scale = [authors_scale(pairs, outputs.full[s], T_r, cfg, s, warped) for s in cfg.scales]
    return [ScaleTerms(rec_t=rec_t, rec_r=err.mean(), smooth=smooth, isd_error=err, automask=automask)
            for err, smooth, automask in per_scale]


def isd_start(disps, cfg):
    """The (disp_best, error_min) an ISD label starts from: None (Algorithm 1: scale 0's own error), or under
    --recipe authors scale 0's disparity at AUTHORS_ISD_INIT_ERROR (trainer.py:435-437)."""
    return (disps[0], torch.full_like(disps[0], losses.AUTHORS_ISD_INIT_ERROR)) if cfg.recipe == "authors" else None


def compute_losses(outputs, pairs, cfg, preset, best=None, isd_weight=1.0):
    """Eq. 8 on scale-averaged terms (--recipe authors: their code's terms and weights). Returns the loss, a
    dict of logged floats, and the ISD pair (disp_best, error_min) carried to the next iteration
    (Algorithm 1), or None without ISD."""
    per_scale = authors_terms(outputs, pairs, cfg, preset) if cfg.recipe == "authors" else \
        [scale_terms(pairs, outputs.native[s], outputs.full[s], outputs.T, outputs.T_R, cfg, s) for s in cfg.scales]
    rec_t, rec_r, smooth = (sum(getattr(terms, name) for terms in per_scale) / len(cfg.scales)
                            for name in ("rec_t", "rec_r", "smooth"))
    isd = rec_t.new_zeros(())
    if preset.isd:
        disps = [outputs.full[s] for s in cfg.scales]
        best = losses.isd_select(disps, [terms.isd_error for terms in per_scale],
                                 isd_start(disps, cfg) if best is None else best)  # Algorithm 1, rows 6-14
        isd = sum(losses.isd_loss(d, best[0]) for d in disps) / len(disps)  # Eq. 7, averaged over scales
    # Eq. 8: L = L_rec^t + beta L_rec^R + lambda L_smooth + mu L_ISD (rec_t_weight on L_rec^t under Optim_R)
    loss = losses.total_loss(rec_t=rec_t, rec_r=rec_r, smooth=smooth, isd=isd, beta=cfg.beta,
                             lam=cfg.disparity_smoothness, mu=cfg.isd_weight * isd_weight,
                             rec_t_weight=cfg.rec_t_weight if preset.optim_R else 1.0)
    terms = {"loss": loss.item(), "rec_t": rec_t.item(), "rec_r": rec_r.item(), "smooth": smooth.item(),
             "isd": isd.item(), "automask": per_scale[0].automask.item(), "align_scale": outputs.mean_scale}
    return loss, terms, best if preset.isd else None


# ---------------------------------------------------------------------------
# The step, 5: Algorithm 1 (iterative self-distillation)
# ---------------------------------------------------------------------------

def isd_schedule(cfg, preset, epoch):
    """(iterations per batch, weight multiplying mu) at this epoch: Algorithm 1's n, and the authors'
    optional delayed start and linear ramp."""
    if not preset.isd:
        return 1, 0.0
    iterations = cfg.isd_iters if epoch >= cfg.isd_start_epoch else 1
    ramp = min(1.0, epoch / cfg.isd_ramp_epochs) if cfg.isd_ramp_epochs > 0 else 1.0
    return iterations, ramp


class BatchResult(NamedTuple):
    """What `train_batch` did, one entry per iteration."""
    history: list  # logged terms of each iteration, None for one whose loss was not finite (step skipped)
    labels: list  # ISD (disp_best, error_min) after each iteration (Algorithm 1); empty without ISD


class Loss(NamedTuple):
    """A training loss as train_batch calls it: `inputs` once per batch, outside autocast, then `compute` at each
    of Algorithm 1's iterations under autocast. SELF_SUPERVISED is the method's; benchmarks/yardstick.py has
    a supervised one."""
    inputs: Callable  # (batch, device, cfg) -> what `compute` reads
    compute: Callable  # (nets, preset, inputs, cfg, best, isd_weight) -> (loss (), logged floats, ISD label or None)


def batch_pairs(batch, device, cfg):
    """The self-supervised loss's inputs: make_pairs with the recipe's identity errors."""
    return make_pairs(batch, device, uses_relative_l1(cfg))


def self_supervised_loss(nets, preset, pairs, cfg, best=None, isd_weight=1.0):
    """One iteration of the method's loss: the forward pass (disparities, T*, T_r (x) T*), then Eqs. 4-8."""
    return compute_losses(forward(nets, preset, pairs, cfg), pairs, cfg, preset, best, isd_weight)


SELF_SUPERVISED = Loss(batch_pairs, self_supervised_loss)


def train_batch(nets, optimizer, preset, batch, cfg, epoch, device, scaler=None, loss_fn=None):
    """Algorithm 1: `iterations` times forward, losses (ISD against the best so far), backward, step, under
    --precision's autocast; `scaler` keeps fp16's loss scale across batches (default: a fresh grad_scaler);
    `loss_fn` a Loss (default: SELF_SUPERVISED, the method's). Returns a BatchResult."""
    iterations, isd_weight = isd_schedule(cfg, preset, epoch)
    scaler = scaler or grad_scaler(cfg, device)
    loss_fn = loss_fn or SELF_SUPERVISED  # named in the body: benchmarks/provenance.py follows it from here
    inputs = loss_fn.inputs(batch, device, cfg)  # Pairs for the method's loss
    best, history, labels = None, [], []
    for _ in range(iterations):
        with gasmono.autocast(device, cfg.precision):  # poses.warp keeps its geometry in fp32
            loss, terms, best = loss_fn.compute(nets, preset, inputs, cfg, best, isd_weight)
        labels += [best] if best is not None else []
        optimizer.zero_grad(set_to_none=True)
        if not all_finite(loss):
            history.append(None)
            break
        scaler.scale(loss).backward()
        scaler.step(optimizer)  # fp16: skipped when a scaled gradient overflowed
        scaler.update()
        history.append(terms)
    return BatchResult(history, labels)


class NonFiniteLoss(RuntimeError):
    """Too many non-finite losses in a row."""


def all_finite(loss):
    """Whether the loss is finite on every process (all must skip together under DDP)."""
    flag = torch.isfinite(loss.detach()).to(torch.float32)
    if dist.is_initialized():
        dist.all_reduce(flag, op=dist.ReduceOp.MIN)
    return bool(flag.item())


def grad_scaler(cfg, device):
    """fp16's dynamic loss scaling (torch.amp.GradScaler); for fp32 and bf16 a disabled one, a pass-through."""
    return torch.amp.GradScaler(device.type, enabled=cfg.precision == "fp16")


# ---------------------------------------------------------------------------
# The loop that calls the step
# ---------------------------------------------------------------------------

@dataclasses.dataclass
class Run:
    """What a training run holds: networks (raw and as called, maybe DDP-wrapped), optimiser, progress."""
    nets: dict
    called: dict
    optimizer: torch.optim.Optimizer
    epoch: int = 0
    step: int = 0
    iteration: int = 0
    nonfinite: int = 0  # non-finite losses in a row
    scaler: torch.amp.GradScaler = None  # --precision fp16's loss scale (grad_scaler)
    seconds_per_batch: float = None  # last measured (the first estimate, then each epoch's end); None before
    started: float = None  # time.time() the command began (--data video: before its frames and COLMAP)


class EpochResult(NamedTuple):
    loss: float  # mean loss over the finite steps
    batches: int  # batches trained (fewer than the loader's when --max_steps ran out)
    seconds: float  # wall time of the epoch, data loading included


def run_epoch(run, loader, preset, cfg, device, log, rank, progress=True, loss_fn=None):
    """One epoch of train_batch (of `loss_fn`, a Loss; default the method's) over the loader, with the progress
    bar (rank 0, unless not `progress`), the step log (when `log`, anything with JsonLog's write), the
    non-finite guard and, in the first epoch of a run, the total-time estimate (rank 0); stops early when
    cfg.max_steps is spent -> EpochResult."""
    bar = ProgressBar(len(loader), f"epoch {run.epoch + 1}/{cfg.num_epochs}", enabled=rank == 0 and progress)
    for net in run.nets.values():
        net.train()
    total, count, epoch_start, first_done, start_step = 0.0, 0, time.time(), None, run.step
    bar.later_s = seconds_after_epoch(run, cfg, len(loader), start_step)
    for index, batch in enumerate(loader):
        start = time.time()
        set_learning_rates(run, cfg, len(loader))
        history = train_batch(run.called, run.optimizer, preset, batch, cfg, run.epoch, device, run.scaler,
                              loss_fn).history
        log_iterations(run, log, history, start)
        if guard_nonfinite(run, cfg, batch, index, finite=history[-1] is not None):
            total, count = total + history[-1]["loss"], count + 1
            bar.update(index + 1, history[-1]["loss"])
        run.step += 1
        first_done = first_done or time.time()
        if rank == 0:
            first_estimate(run, cfg, bar, index + 1, epoch_start, first_done, start_step)
        if budget_spent(run, cfg):
            break
    bar.close()
    if not count:
        raise NonFiniteLoss(f"every step of epoch {run.epoch} had a non-finite loss; lower --learning_rate")
    return EpochResult(total / count, index + 1, time.time() - epoch_start)


def log_iterations(run, log, history, start):
    """One "step" record per finite iteration of the batch begun at time `start` (when `log`); counts them."""
    for k, terms in enumerate(history):
        if terms is None:
            continue
        run.iteration += 1
        if log is not None:
            log.write(type="step", epoch=run.epoch, step=run.step, iteration=run.iteration, isd_iter=k,
                      lr=run.optimizer.param_groups[0]["lr"], seconds=time.time() - start, **terms)


def guard_nonfinite(run, cfg, batch, index, finite):
    """The non-finite guard: counts non-finite losses in a row (across epochs), warns that batch `index`'s step
    was skipped and raises NonFiniteLoss at cfg.max_nonfinite in a row -> whether the loss was finite."""
    run.nonfinite = 0 if finite else run.nonfinite + 1
    if finite:
        return True
    where = ", ".join(f"{s}/{f}" for s, f in zip(batch["scene"], batch["frame"].tolist()))
    warnings.warn(f"non-finite loss at epoch {run.epoch} batch {index} ({where}); step skipped")
    if run.nonfinite >= cfg.max_nonfinite:
        raise NonFiniteLoss(f"{run.nonfinite} non-finite losses in a row, the last at batch {index} "
                            f"({where}); lower --learning_rate or check these frames")
    return False


def budget_spent(run, cfg):
    return 0 < cfg.max_steps <= run.step


# ---------------------------------------------------------------------------
# Run management, 1: configuration and command line
# ---------------------------------------------------------------------------

SIZE_MULTIPLE = 32  # Monodepth2: the encoders downsample by 2^5
NUM_SCALES = 4  # decoder outputs, scales 0-3 (Sec. 3.2.1)
MIN_SIZE = 64  # the 1/32 feature map must exceed the decoders' reflection padding of 1
EVAL_ONLY_DATA = ("scannet",)  # zero-shot test sets (Sec. 4.1): no training split
SCENE_CHOICES = ("all",) + data.SEVEN_SCENES  # --scene of --data 7scenes
# --coarse_depth default: a sequence's median COLMAP point depth goes to 3 x min_depth (0.3 m indoors), so that
# points at a third of the median still lie above min_depth, near the untrained depth net's output (sigmoid 0.5:
# 0.2 m) where the photometric loss starts inside its basin. Chosen on validation rooms: at 1 m the loss stayed
# at its initial level for epochs and one run collapsed to a constant; COLMAP's raw units (3-13x metric here)
# put the consistent depth beyond max_depth.
COARSE_DEPTH_FACTOR = 3.0
# --align_init_scale in COLMAP's raw units (--coarse_depth 0): one constant for every sequence, so that s_0 x a
# typical median COLMAP point depth (~37 units on the default rooms) lands near the untrained depth net's 0.2-0.4 m.
# Each sequence's own scale is left to AlignNet. At s_0 = 1 the raw-unit parallax is hundreds of pixels and the
# photometric loss has no usable gradient (row b in raw units collapses, measured).
RAW_UNITS_ALIGN_INIT_SCALE = 0.01
# --align_learning_rate / --learning_rate. Measured on validation rooms (row g in raw units, 2 epochs): AlignNet at
# 1e-4, 3e-4, 5e-4, 1e-3 gave validation AbsRel 0.153, 0.165, 0.179, 0.190 (constant 0.161); above 1e-4 its s
# froze at one value for every room.
ALIGN_LR_FACTOR = 1.0
# --pose_learning_rate / --learning_rate. Measured on validation rooms (row l, ResNet-18 depth, 1 deg of rotation
# noise, 2 epochs): 1e-4 and 1e-3 gave validation AbsRel 0.190 and 0.190 and median rotation errors 1.480 and
# 1.489 deg after Optim_R (1.489 before).
POSE_LR_FACTOR = 1.0
LR_SCHEDULES = ("exponential", "cosine")  # --lr_schedule: the paper's per-epoch decay, or a short run's cosine
RECIPES = ("paper", "authors")  # --recipe: the loss of the paper's text, or of the authors' code
MAX_LOADER_WORKERS = 4  # ours: the earlier fixed default; never more than the CPUs this process may use


def usable_cpus():
    """CPUs this process may run on: the count PyTorch's DataLoader checks its workers against (it warns
    about "excessive worker creation" above it)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


# The main job's short-budget setting: synthetic rooms on 2 CPU cores in 15 minutes, rendering and COLMAP included,
# chosen on the validation rooms by `python -m benchmarks.cpu_setting` (benchmarks/README.md, "CPU setting"): small
# images, the tiny MPViT, batch 8 at AdamW 1e-3 with 20 batches of warm-up and a cosine decay to 0, 4 epochs with
# Algorithm 1 at n = 1 iteration per batch (ISD's loss on from the start; the paper's n = 2 doubles a batch's cost
# and, in the last of 4 epochs, scored no better than n = 1: validation AbsRel 0.1382 and 0.1374 against 0.1388 and
# 0.1354 for seeds 0 and 1, while 3 epochs with n = 2 in the last, the same time, scored 0.1443 and 0.1460), no loader
# workers (decoding small jpgs is cheap); --precision auto takes bf16 where the CPU has it natively. --cpu applies
# it to any dataset; fine-tuning (--load_weights_folder) keeps --mpvit, the network of the weights.
CPU_SETTING = dict(height=64, width=96, mpvit="mpvit_tiny", batch_size=8, learning_rate=1e-3, lr_schedule="cosine",
                   warmup_steps=20, num_epochs=4, isd_iters=1, isd_start_epoch=0, num_workers=0)
# --cpu trains a number of optimiser steps, not CPU_SETTING's 4 epochs, on any dataset; the epochs follow from the
# batches (epochs_for_steps), and ISD's iterations start at CPU_SETTING's fraction of them. A real 15 s clip of 12
# batches an epoch learnt nothing at the 36 steps of 3 epochs (0.85x the constant's AbsRel) and scored 0.34x at 288
# steps (measured, with n = 2 in the last third). The main job's steps: its 96 training rooms give 94 batches of 8
# an epoch (benchmarks/README.md, "Main job"), x CPU_SETTING's 4 epochs = 376.
MAIN_JOB_BATCHES = 94
MAIN_JOB_STEPS = MAIN_JOB_BATCHES * CPU_SETTING["num_epochs"]
# The steps that keep a 15 s clip within 15 minutes end to end on 2 AVX2 cores: at 288 steps that clip took 287 s
# (frames, COLMAP) + 603 s (training, 2.1 s a step with n = 2 in the last third) + 51 s (the depth video) = 941 s;
# 15 minutes leave ~560 s, ~268 steps, and rounding up to whole epochs adds up to one epoch (12-15 batches).
CLIP_STEP_LIMIT = 240
CPU_STEPS = min(MAIN_JOB_STEPS, CLIP_STEP_LIMIT)
GPU_SETTING_DATA = ("nyu", "7scenes", "folder", "video")  # defaults: the paper's GPU setting (Sec. 4.1, Config)


CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")  # /proc/cpuinfo flags of native bf16 matrix products. Without them
# bf16 is emulated: on an AVX2-only EPYC a 2048 GEMM ran at 1.3 GFLOP/s against fp32's 175, and a 3x3 convolution
# under bf16 autocast 17x slower than fp32 (measured); with AMX the depth net trained in 0.65x fp32's time.
def cpu_flags(path="/proc/cpuinfo"):
    """The CPU's feature flags from Linux's /proc/cpuinfo; empty where the file is absent (then no native bf16 is
    assumed)."""
    if not os.path.isfile(path):
        return frozenset()
    with open(path) as f:
        return frozenset(word for line in f if line.startswith("flags") for word in line.split(":", 1)[1].split())


def native_bf16(flags):
    """Whether CPU flags (cpu_flags) include a native bf16 matrix unit."""
    return any(flag in flags for flag in CPU_BF16_FLAGS)


def resolve_precision(precision, device_type, native):
    """--precision as run on device_type ("cpu", "cuda"), `native`: the CPU has native bf16 -> fp32, bf16 or fp16.
    auto: bf16 on a CPU with native bf16, fp32 on other CPUs and on CUDA (the paper's). bf16 asked for on a CPU
    without native bf16 is a ConfigError: emulated, it runs many times slower than fp32."""
    if device_type == "cpu" and precision == "bf16" and not native:
        raise ConfigError("--precision bf16: this CPU has no native bf16 (no amx_bf16 or avx512_bf16 flag), so "
                          "autocast would emulate it, ~17x slower than fp32 for a convolution (measured); use "
                          "--precision fp32 (or auto)")
    if precision == "auto":
        return "bf16" if device_type == "cpu" and native else "fp32"
    return precision


def precision_line(cfg, device):
    """The line a training run prints: its precision and why."""
    if device.type != "cpu":
        return f"precision {cfg.precision} on {device.type}"
    kind = "has native bf16" if native_bf16(cpu_flags()) else "has no native bf16 (emulated bf16 is slow)"
    return f"precision {cfg.precision}: this CPU {kind} ({torch.backends.cpu.get_cpu_capability()})"


def setting_flags(values):
    """{field: value} -> the flags that set them, `--height 64 --width 96 ...`."""
    return " ".join(f"--{k} {v}" for k, v in values.items())


def option(default, help, **argparse_kwargs):
    """A Config field whose metadata generates its command-line flag."""
    return dataclasses.field(default=default, metadata={"help": help, **argparse_kwargs})


@dataclasses.dataclass
class Config:
    """Every setting of a run. Defaults are the paper's NYUv2 settings (Sec. 4.1); `--data synthetic`
    (the default dataset) replaces a few of them by DATASET_OVERRIDES so that it runs on a laptop CPU."""
    # data
    data: str = option("synthetic", "dataset", choices=("synthetic", "nyu", "7scenes", "scannet", "folder", "video"))
    data_path: str = option(None, "dataset root (synthetic: rendered there when missing)", type=str)
    colmap_dir: str = option(None, "the COLMAP cache of coarse poses, COLMAP_DIR/<scene>/ (default: "
                                   "<data_path>/colmap); for a dataset on a read-only disk", type=str)
    video: str = option(None, "--data video: your video; frames -> COLMAP -> training -> depth video", type=str)
    height: int = option(256, "input height, a multiple of 32 (Sec. 4.1: 320x256)")
    width: int = option(320, "input width, a multiple of 32")
    frame_ids: tuple = option((0, -1, 1), "frames: the target 0 first, then the sources", type=int, nargs="+")
    aug_hue: bool = option(False, "colour augmentation with Monodepth2's hue jitter (+-0.1)")
    aug_per_frame: bool = option(False, "colour jitter drawn for each frame, not once for all (as the authors' chain)")
    unaugmented_loss: bool = option(False, "losses on the un-augmented frames, the networks on the jittered ones "
                                           "(Monodepth2 and the authors' code)")
    scales: tuple = option((0, 1, 2, 3), "decoder scales in the loss", type=int, nargs="+")
    min_depth: float = option(0.1, "minimum depth in metres (indoor)")
    max_depth: float = option(10.0, "maximum depth in metres (indoor)")
    # model
    preset: str = option("o", "Table 1 row (see below); o = full GasMono", choices=tuple(PRESETS))
    depth_net: str = option(None, "depth network, overriding the preset's (a-h: resnet18, i-o: --mpvit)",
                            type=str, choices=tuple(gasmono.DEPTH_NETS))
    mpvit: str = option("mpvit_small", "MPViT size of the presets that use MPViT (paper: mpvit_small)",
                        choices=tuple(n for n in gasmono.DEPTH_NETS if n.startswith("mpvit")))
    coarse_depth: float = option(None, "rescale each sequence's coarse translations so that the median depth "
                                       "of its COLMAP points is this many metres: every sequence's arbitrary "
                                       "COLMAP scale lands inside the depth range (default: COARSE_DEPTH_FACTOR "
                                       "x min_depth; 0: COLMAP's own units, as the paper)", type=float)
    align_init_scale: float = option(None, "AlignNet's scale s at initialisation, the same for every sequence: each "
                                           "sequence's own scale is learned from there (default: 1 with the "
                                           "--coarse_depth normalisation, RAW_UNITS_ALIGN_INIT_SCALE in COLMAP's "
                                           "raw units)", type=float)
    coarse_scale_oracle: bool = option(False, "DIAGNOSTIC, off by default, not for real training: rescale each "
                                              "training sequence's coarse translations with its GT poses "
                                              "(<data_path>/<scene>/poses_gt.txt: synthetic data) to the metric "
                                              "ones times one factor for all (the --coarse_depth level; metres "
                                              "with --coarse_depth 0): the scale consistency AlignNet's s should "
                                              "reach; replaces the per-sequence normalisation")
    coarse_rotation_noise_deg: float = option(0.0, "DIAGNOSTIC, off by default (0), not for real training: turn "
                                                   "every coarse pose of the training sequences by its own random "
                                                   "rotation of this many degrees (random axis, drawn once with a "
                                                   "fixed seed: the same in every epoch), the inaccurate COLMAP "
                                                   "rotations Optim_R corrects; GT poses are never touched")
    # optimisation
    batch_size: int = option(12, "batch size (Sec. 4.1); under torchrun split over the processes")
    learning_rate: float = option(1e-4, "AdamW learning rate (Monodepth2's default)")
    align_learning_rate: float = option(None, "AdamW learning rate of AlignNet (default: --learning_rate x "
                                              "ALIGN_LR_FACTOR)", type=float)
    pose_learning_rate: float = option(None, "AdamW learning rate of PoseNet (default: --learning_rate x "
                                             "POSE_LR_FACTOR)", type=float)
    weight_decay: float = option(0.01, "AdamW weight decay (PyTorch's default)")
    lr_schedule: str = option("exponential", "learning-rate schedule: exponential (x --lr_gamma after every epoch, "
                                             "the authors' ExponentialLR) or cosine (a cosine decay to 0 at the "
                                             "last batch; for short runs)", choices=LR_SCHEDULES)
    lr_gamma: float = option(0.9, "learning rate multiplied by this after every epoch (authors' ExponentialLR)")
    warmup_steps: int = option(0, "batches of linear learning-rate warm-up from 0, before either schedule")
    num_epochs: int = option(40, "epochs (Sec. 4.1: 40 on NYUv2)")
    max_steps: int = option(0, "stop after this many batches, ending that epoch early (0: no limit)")
    steps: int = option(0, "optimiser steps of the run: its epochs are ceil(steps / the batches of an epoch), "
                           "chosen when training starts and printed, and ISD's --isd_iters iterations start at "
                           f"{CPU_SETTING['isd_start_epoch']}/{CPU_SETTING['num_epochs']} of them (the main job's) "
                           f"unless --isd_start_epoch is given (0: --num_epochs; --cpu: {CPU_STEPS}, unless "
                           "--num_epochs is given)")
    recipe: str = option("paper", "loss of the paper's text or of the authors' code; authors also changes the "
                                  "defaults listed at the end (README: Where we differ)", choices=RECIPES)
    depth_encoder_lr: float = option(None, "AdamW learning rate of the depth encoder, in a group of its own "
                                           "(authors: 5e-5); default: --learning_rate", type=float)
    rec_t_weight: float = option(losses.REC_T_WEIGHT, "weight of the Optim_t reconstruction when Optim_R follows "
                                                      "(Eq. 8: 1; authors' --www: 0.2)")
    beta: float = option(losses.BETA, "beta of Eq. 8: weight of the Optim_R reconstruction")
    disparity_smoothness: float = option(losses.LAMBDA_SMOOTH, "lambda of Eq. 8: smoothness weight")
    isd_weight: float = option(losses.MU_ISD, "mu of Eq. 8: ISD weight")
    isd_iters: int = option(2, "ISD iterations n per batch (Sec. 4.1)")
    isd_start_epoch: int = option(0, "ISD presets run 1 iteration per batch before this epoch, the loss still "
                                     "on (authors' code: 10)")
    isd_ramp_epochs: int = option(0, "mu ramps linearly from 0 over this many epochs (authors' code: 20)")
    max_nonfinite: int = option(5, "abort after this many non-finite losses in a row (each skips its step)")
    # system
    device: str = option("auto", "device", choices=("auto", "cpu", "cuda"))
    cpu: bool = option(False, "the small-image CPU setting for the flags not given: "
                              f"{setting_flags(CPU_SETTING)} (--data synthetic's), with --steps {CPU_STEPS} in "
                              "place of its epochs unless --num_epochs is given; with --load_weights_folder "
                              "--mpvit stays the weights' network")
    precision: str = option("auto", "autocast of the networks and losses: bf16 (CPUs with native bf16, CUDA) or "
                                    "fp16 (CUDA only, with a gradient scaler); the warp's geometry stays fp32. auto: "
                                    "bf16 on a CPU with native bf16 (amx_bf16 or avx512_bf16), fp32 on other CPUs "
                                    "and on CUDA (the paper's); decided at start and printed",
                            choices=("auto",) + tuple(gasmono.PRECISIONS))
    channels_last: bool = option(False, "networks in the channels_last memory format (faster on CPU: "
                                        "benchmarks/README.md)")
    compile_loss: bool = option(False, "torch.compile the photometric error of Eq. 4: the same values (to 1e-6), 3.7x "
                                       "faster on CPU (benchmarks/README.md); compiles for ~25 s at the first step, "
                                       "needs a C++ compiler")
    seed: int = option(0, "random seed (initialisation, data order, augmentation)")
    num_workers: int = option(min(MAX_LOADER_WORKERS, usable_cpus()), "data loader worker processes, min("
                                                                       f"{MAX_LOADER_WORKERS}, the usable CPUs) "
                                                                       "unless given")
    colmap_workers: int = option(2, "--data synthetic: sequences COLMAP registers in parallel processes")
    threads: int = option(0, "torch CPU threads (0: PyTorch's default, one per core; on a shared machine 1 is "
                             "often faster)")
    # logging and weights
    log_dir: str = option("runs", "runs are written to <log_dir>/<model_name>/")
    model_name: str = option(None, "run folder name (default <data>_<preset>)", type=str)
    load_weights_folder: str = option(None, "start from these weights (ours or the authors' release)", type=str)
    depth_encoder_weights: str = option(None, "ImageNet file for the depth encoder (Sec. 4.1; MPViT: the "
                                              "authors' mpvit_<size>.pth, ResNet-18: torchvision's); default: "
                                              "from scratch", type=str)
    pose_encoder_weights: str = option(None, "torchvision's ImageNet resnet18 file for the AlignNet and PoseNet "
                                             "encoders; default: from scratch", type=str)
    resume: bool = option(False, "continue the run in <log_dir>/<model_name> from its last checkpoint")
    quiet: bool = option(False, "no per-batch progress bar (notebooks, benchmarks); epoch lines still print")
    # evaluation and prediction
    eval_only: bool = option(False, "evaluate --load_weights_folder on the test split, write metrics.json")
    predict: str = option(None, "write depth for this image or folder of images (needs --load_weights_folder)",
                          type=str)
    out: str = option(None, "output folder of --predict and --eval_only (eval default: the weights folder)",
                      type=str)
    test_path: str = option(None, "--data nyu: the 654 labelled test images written by `python data.py "
                                  "nyu_test --out DIR` (default <data_path>/nyu_test)", type=str)
    median_scaling: bool = option(False, "--predict: multiply depth by the median-scaling ratio of the run's "
                                         "held-out evaluation (metrics.json beside models/)")
    cloud: bool = option(False, "--predict FOLDER: also fuse its frames into one coloured point cloud, <out>/cloud.ply "
                                "and cloud.png; the folder needs COLMAP's files (`python poses.py --data folder`). "
                                "--data video writes <log_dir>/<model_name>/cloud.ply without it")
    scene: str = option("all", "--data 7scenes: the scene evaluated (all: per-scene table and average)",
                        choices=SCENE_CHOICES)
    test_list: str = option(None, "--data scannet: the test list, lines `sceneXXXX_XX N`", type=str)
    no_eval_crop: bool = option(False, "score without the dataset's evaluation crop (NYUv2: reproduces the "
                                       "authors' script, which skips its crop by a bug)")


DATASET_OVERRIDES = {
    "nyu": {},  # the paper's settings are Config's own defaults
    "7scenes": {},  # fine-tuning from NYUv2 weights at the paper's settings
    "scannet": {},  # zero-shot evaluation of NYUv2 weights
    # Synthetic rooms on 2 CPU cores in 15 minutes: the CPU setting. On a machine shared with other jobs,
    # --threads 1 is often faster.
    "synthetic": dict(data_path=os.path.join("data", "synthetic"), **CPU_SETTING),
    "folder": {},  # your own sequences: the paper's settings (start from NYUv2 weights with --load_weights_folder)
    "video": dict(data_path=os.path.join("data", "videos")),  # frames of every video go to data/videos/<stem>/
}
# data.write_synthetic_dataset arguments of the default dataset: 96 training rooms of 12 frames (COLMAP excludes
# the ones it cannot register), 8 validation rooms and 16 held-out test rooms. Many short rooms, not a few long
# ones: with 26 registered rooms of 24 frames the network learnt which wall colour is far and failed on new rooms
# (test AbsRel above the constant's); with 96 rooms of 12 frames, for the same COLMAP time, validation AbsRel fell
# to 0.78x the constant's in 2 epochs (measured). Stored at twice the network size: COLMAP is more accurate there
# and costs ~0.12 CPU-s per frame.
SYNTHETIC_RENDER = dict(scenes=120, frames=12, height=128, width=192, seed=0, test_scenes=16, val_scenes=8)
WEIGHTS_NETWORK_FIELDS = ("mpvit",)  # what training from a weights folder takes from its config.json unless given
MODEL_FIELDS = ("preset", "depth_net", "mpvit", "height", "width", "min_depth", "max_depth", "frame_ids",
                "scales")  # from a weights folder's config.json (evaluation, prediction), checked by --resume


AUTHORS_RECIPE = dict(  # --recipe authors: their run.sh and trainer.py at 8a4c1ed (the flags given still win)
    rec_t_weight=0.2,  # run.sh --www 0.2 on the Optim_t reconstruction (trainer.py:493)
    beta=1.0,  # the Optim_R reconstruction unweighted (trainer.py:506)
    disparity_smoothness=1e-4,  # run.sh
    isd_weight=0.2,  # run.sh --wpp 0.2
    isd_iters=2,  # trainer.py:220-223: two iterations per batch from epoch 10 on (the paper's n = 2)
    isd_start_epoch=10,  # trainer.py:220-223: one iteration per batch before epoch 10
    isd_ramp_epochs=20,  # trainer.py:520-523: mu * epoch / 20 before epoch 20
    learning_rate=1e-4,  # trainer.py:104: every network but the depth encoder
    align_learning_rate=1e-4,  # the same group: AlignNet
    pose_learning_rate=1e-4,  # the same group: PoseNet
    depth_encoder_lr=5e-5,  # run.sh --learning_rate 5e-5: the depth encoder's group (trainer.py:107-110)
)
RECIPE_OVERRIDES = {"paper": {}, "authors": AUTHORS_RECIPE}


class ConfigError(ValueError):
    """A bad setting or missing input; its message names the fix."""


def build_parser():
    """argparse built from Config's fields: one flag per field, help from its metadata."""
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], epilog=presets_help() + "\n\n" + overrides_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter, argument_default=argparse.SUPPRESS)
    for f in dataclasses.fields(Config):
        meta = dict(f.metadata)
        help_text = meta.pop("help") + (f" (default: {f.default})" if f.default not in (None, False) else "")
        if f.type is bool:
            parser.add_argument(f"--{f.name}", action="store_true", help=help_text)
        else:
            meta.setdefault("type", f.type)
            parser.add_argument(f"--{f.name}", help=help_text, **meta)
    return parser


def overrides_help():
    lines = [f"  --data {name}: " + (", ".join(f"{k}={v}" for k, v in values.items()) or "the defaults above")
             for name, values in DATASET_OVERRIDES.items()]
    recipe = ", ".join(f"{k}={v}" for k, v in AUTHORS_RECIPE.items())
    return ("per-dataset defaults (applied to flags not given):\n" + "\n".join(lines)
            + f"\n--recipe authors (applied to flags not given, over the per-dataset defaults):\n  {recipe}")


def make_config(given=None, weights_config=None, run_config=None):
    """Resolve a Config: explicit values > a weights folder's config.json (model fields) >
    RECIPE_OVERRIDES[recipe] > CPU_SETTING (--cpu) > DATASET_OVERRIDES[data] > Config defaults; then fill derived
    fields and validate. run_config (--resume: the run's own config.json) replaces everything under the explicit
    values, so a resumed run keeps its settings when the defaults have changed since it started."""
    given = dict(given or {})
    check_weights_network(given, weights_config or {})
    if run_config is not None:
        return make_config(resumed_values(run_config) | given)
    values = dict(DATASET_OVERRIDES[given.get("data", Config.data)])
    if given.get("cpu"):
        values.update(cpu_setting(given))
    values.update(RECIPE_OVERRIDES[given.get("recipe", Config.recipe)])
    values.update({k: v for k, v in (weights_config or {}).items() if k in MODEL_FIELDS})
    values.update(given)
    for key in ("frame_ids", "scales"):
        values[key] = tuple(values.get(key, getattr(Config, key)))
    if values.get("steps") and "num_epochs" not in given:  # chosen when training starts: epochs_for_steps
        values["num_epochs"] = None
        values["isd_start_epoch"] = given.get("isd_start_epoch")
    cfg = Config(**values)
    preset = PRESETS[cfg.preset]
    if cfg.depth_net is None:
        cfg.depth_net = cfg.mpvit if preset.mpvit else "resnet18"
    if cfg.model_name is None:
        cfg.model_name = f"{cfg.data}_{cfg.preset}"
    if cfg.coarse_depth is None:
        cfg.coarse_depth = COARSE_DEPTH_FACTOR * cfg.min_depth
    if cfg.align_init_scale is None:
        cfg.align_init_scale = 1.0 if cfg.coarse_depth or cfg.coarse_scale_oracle else RAW_UNITS_ALIGN_INIT_SCALE
    if cfg.align_learning_rate is None:
        cfg.align_learning_rate = ALIGN_LR_FACTOR * cfg.learning_rate
    if cfg.pose_learning_rate is None:
        cfg.pose_learning_rate = POSE_LR_FACTOR * cfg.learning_rate
    cuda = cfg.device == "cuda" or cfg.device == "auto" and torch.cuda.is_available()
    cfg.precision = resolve_precision(cfg.precision, "cuda" if cuda else "cpu", native_bf16(cpu_flags()))
    validate(cfg)
    return cfg


# --resume of a run whose config.json predates a field: the value that reproduces how that run trained
RESUMED_MISSING = dict(precision="fp32")  # before --precision auto, fp32 unless given
CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(Config))


def resumed_values(run_config):
    """A run's saved config.json -> every Config field's value for make_config: Config's own defaults (with
    RESUMED_MISSING) where the file predates a field, so no per-dataset or CPU default of today slips in."""
    defaults = {f.name: f.default for f in dataclasses.fields(Config)} | RESUMED_MISSING
    return defaults | {k: v for k, v in run_config.items() if k in CONFIG_FIELDS}


EPOCH_FIELDS = ("num_epochs", "isd_start_epoch")  # what a --steps budget chooses (epochs_for_steps)


def cpu_setting(given):
    """The fields --cpu sets: CPU_SETTING's, but --mpvit when fine-tuning (the weights hold its network), and
    CPU_STEPS optimiser steps (--steps) in place of its EPOCH_FIELDS unless --num_epochs is given."""
    values = {k: v for k, v in CPU_SETTING.items() if not (k == "mpvit" and given.get("load_weights_folder"))}
    if "num_epochs" in given:
        return values
    return {k: v for k, v in values.items() if k not in EPOCH_FIELDS} | dict(steps=CPU_STEPS)


def epochs_for_steps(cfg, batches):
    """cfg with the epochs of its --steps budget, for epochs of `batches` batches: ceil(steps / batches) of them,
    ISD's --isd_iters iterations from CPU_SETTING's fraction of them on (floor(n isd_start_epoch / num_epochs))
    unless --isd_start_epoch was given. A cfg whose epochs are set (--num_epochs given, or a resumed run's) is returned
    as it is."""
    if cfg.num_epochs is not None:
        return cfg
    epochs = math.ceil(cfg.steps / batches)
    isd_start = cfg.isd_start_epoch
    if isd_start is None:
        isd_start = epochs * CPU_SETTING["isd_start_epoch"] // CPU_SETTING["num_epochs"]
    return dataclasses.replace(cfg, num_epochs=epochs, isd_start_epoch=isd_start)


def steps_line(cfg, batches):
    """The line a run with a --steps budget prints once its epochs are chosen (epochs_for_steps): `--steps 240:
    20 epochs x 12 batches = 240 steps, ISD's 2 iterations from epoch 14 of 20 (--num_epochs N to choose the
    epochs)`."""
    isd = PRESETS[cfg.preset].isd and cfg.isd_iters > 1 and cfg.isd_start_epoch < cfg.num_epochs
    return (f"--steps {cfg.steps}: {cfg.num_epochs} epoch{'s' * (cfg.num_epochs != 1)} x {batches} batches = "
            f"{cfg.num_epochs * batches} steps" + (f", ISD's {cfg.isd_iters} iterations from epoch "
                                                    f"{cfg.isd_start_epoch + 1} of {cfg.num_epochs}" if isd else "")
            + " (--num_epochs N to choose the epochs)")


def cpu_hint(cfg, cuda):
    """One line when a run is about to train the paper's GPU setting without a GPU: the flags --cpu would
    change. None when there is a GPU, --cpu is given, the dataset defaults to a CPU setting or nothing would
    change."""
    if cuda or cfg.cpu or cfg.data not in GPU_SETTING_DATA or cfg.eval_only or cfg.predict:
        return None
    changes = {k: v for k, v in cpu_setting(dict(load_weights_folder=cfg.load_weights_folder)).items()
               if getattr(cfg, k) != v}
    if not changes:
        return None
    length = f"{cfg.num_epochs} epochs" if cfg.num_epochs is not None else f"{cfg.steps} steps"
    return (f"no GPU found: --data {cfg.data} trains the paper's GPU setting ({cfg.depth_net} at {cfg.width}x"
            f"{cfg.height}, batch {cfg.batch_size}, {length}); for the small-image CPU setting add "
            f"--cpu ({setting_flags(changes)})")


def print_cpu_hint(cfg):
    """cpu_hint's line, printed once (rank 0 under torchrun); the run then goes on with the setting given."""
    hint = cpu_hint(cfg, torch.cuda.is_available())
    if hint and os.environ.get("RANK", "0") == "0":
        print(hint, flush=True)


def check_weights_network(given, weights_config):
    """Evaluation and prediction run the network a weights folder holds, and training from one its MPViT size: a
    --preset, --depth_net or --mpvit that names another one is an error, not a silent switch to the folder's."""
    folder = given.get("load_weights_folder")
    for key in ("preset", "depth_net", "mpvit"):
        if key in given and key in weights_config and given[key] != weights_config[key]:
            raise ConfigError(f"--{key} {given[key]}, but {folder} holds weights of {key} {weights_config[key]} "
                              f"(its config.json): drop --{key}, or give a weights folder trained with it")


def validate(cfg):
    """One-line errors for settings that cannot work."""
    for name in ("height", "width"):
        size = getattr(cfg, name)
        if size % SIZE_MULTIPLE or size < MIN_SIZE:
            raise ConfigError(f"--{name} {size}: use a multiple of {SIZE_MULTIPLE} of at least {MIN_SIZE}, e.g. "
                              f"{max(MIN_SIZE, SIZE_MULTIPLE * round(size / SIZE_MULTIPLE))}")
    if cfg.frame_ids[0] != 0 or len(cfg.frame_ids) < 2 or len(set(cfg.frame_ids)) != len(cfg.frame_ids):
        raise ConfigError(f"--frame_ids {cfg.frame_ids}: give the target 0 first, then distinct sources, e.g. 0 -1 1")
    if not cfg.scales or not set(cfg.scales) <= set(range(NUM_SCALES)):
        raise ConfigError(f"--scales {cfg.scales}: choose among 0 1 2 3")
    for name in ("learning_rate", "align_learning_rate", "pose_learning_rate", "align_init_scale",
                 "depth_encoder_lr"):
        value = getattr(cfg, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ConfigError(f"--{name} {value}: give a positive finite number, e.g. 1e-4")
    if not (math.isfinite(cfg.coarse_rotation_noise_deg) and 0 <= cfg.coarse_rotation_noise_deg <= 180):
        raise ConfigError(f"--coarse_rotation_noise_deg {cfg.coarse_rotation_noise_deg}: give degrees in [0, 180]")
    if not 0 < cfg.lr_gamma <= 1:
        raise ConfigError(f"--lr_gamma {cfg.lr_gamma}: give a factor in (0, 1], e.g. 0.9 (1: constant)")
    if not 0 < cfg.min_depth < cfg.max_depth:
        raise ConfigError(f"--min_depth {cfg.min_depth} / --max_depth {cfg.max_depth}: need 0 < min < max")
    if cfg.max_steps < 0:
        raise ConfigError(f"--max_steps {cfg.max_steps}: give 0 (no limit) or a number of batches")
    if cfg.steps < 0:
        raise ConfigError(f"--steps {cfg.steps}: give 0 (--num_epochs decides) or a number of optimiser steps")
    if cfg.warmup_steps < 0:
        raise ConfigError(f"--warmup_steps {cfg.warmup_steps}: give 0 (no warm-up) or a number of batches")
    for name in ("batch_size", "num_epochs", "isd_iters", "max_nonfinite", "colmap_workers"):
        if getattr(cfg, name) is not None and getattr(cfg, name) < 1:  # num_epochs None: chosen from --steps
            raise ConfigError(f"--{name} must be at least 1")
    if cfg.data == "nyu" and not cfg.data_path:
        raise ConfigError("--data nyu needs --data_path DIR, the NYUv2 root in data.py's layout")
    if cfg.data in EVAL_ONLY_DATA and not (cfg.eval_only or cfg.predict):
        raise ConfigError(f"--data {cfg.data} is a zero-shot test set: use it with --eval_only (train on nyu)")
    if cfg.data == "scannet" and cfg.eval_only and not (cfg.test_path and cfg.test_list):
        raise ConfigError("--data scannet --eval_only needs --test_path (the exported ScanNet root) and --test_list")
    if cfg.data == "7scenes" and cfg.eval_only and not cfg.test_path:
        raise ConfigError("--data 7scenes --eval_only needs --test_path, the 7-Scenes root holding <scene>/seq-XX/")
    if cfg.data == "folder" and not cfg.eval_only and not cfg.predict and not cfg.data_path:
        raise ConfigError("--data folder trains on <data_path>/<sequence>/ folders: pass --data_path DIR")
    if cfg.data == "video" and not cfg.eval_only and not cfg.predict and not cfg.video:
        raise ConfigError("--data video needs --video FILE (any video OpenCV reads)")
    if cfg.data == "7scenes" and not cfg.eval_only and not cfg.predict and not cfg.data_path:
        raise ConfigError("--data 7scenes trains on sequences exported by `python data.py 7scenes --out DIR`: "
                          "pass that DIR as --data_path (and --test_path for the test frames)")
    if (cfg.eval_only or cfg.predict) and not cfg.load_weights_folder:
        raise ConfigError("--eval_only and --predict need --load_weights_folder DIR (a models/weights_N folder)")
    if cfg.predict and not cfg.out:
        raise ConfigError("--predict needs --out DIR for the depth PNGs")
    if cfg.resume and cfg.load_weights_folder:
        raise ConfigError("--resume continues <log_dir>/<model_name>; drop --load_weights_folder or --resume")
    if cfg.precision == "fp16" and (cfg.device == "cpu" or cfg.device == "auto" and not torch.cuda.is_available()):
        raise ConfigError("--precision fp16 needs CUDA (its gradient scaler is CUDA's); use --precision bf16 on CPU")


def parse_config(argv=None):
    """Config from the command line. For --eval_only and --predict, the weights folder's config.json (ours)
    supplies the model fields not given; training from weights takes the preset and sizes given; --resume takes
    every setting not given from the run's config.json."""
    given = vars(build_parser().parse_args(argv))
    if given.get("steps") and "num_epochs" in given:
        raise ConfigError(f"--steps {given['steps']} and --num_epochs {given['num_epochs']}: give one (--steps "
                          f"chooses the epochs from the batches of an epoch)")
    if given.get("resume") and "steps" in given:
        raise ConfigError("--resume keeps the epochs its run chose (its config.json); give --num_epochs N to train "
                          "it longer, not --steps")
    folder = given.get("load_weights_folder")
    use_folder = folder and (given.get("eval_only") or given.get("predict"))
    weights_config = read_json(os.path.join(folder, "config.json")) if folder else None
    if weights_config and not use_folder:  # training from weights: their MPViT size, the preset and sizes given
        weights_config = {k: v for k, v in weights_config.items() if k in WEIGHTS_NETWORK_FIELDS}
    if given.get("resume"):  # the run's own settings (its config.json), under the flags given
        first = make_config(given)
        run_config = read_json(os.path.join(first.log_dir, first.model_name, "config.json"))
        return make_config(given, run_config=run_config) if run_config is not None else first
    return make_config(given, weights_config)


def read_json(path):
    """A JSON file's content, or None when the file does not exist."""
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        try:
            return json.load(f)
        except json.JSONDecodeError as error:
            raise poses.InputError(f"{path} is not valid JSON ({error}); it was damaged: restore or delete it") \
                from None


def write_json(path, obj):
    """JSON written atomically (temp file + os.replace)."""
    poses.atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


# ---------------------------------------------------------------------------
# Run management, 2: the main job, its run folder and learning rates
# ---------------------------------------------------------------------------

def train(cfg, started=None):
    """The main job: data (rendered / COLMAP where missing), training, per-epoch validation and
    checkpoints, the held-out evaluation. Returns the test metrics (rank 0) or None. Rank 0 holds the run
    folder's lock from before anything is read or written until it returns (`claim_run_dir`). started: the
    time.time() the command began, when earlier than this call (the training-time line counts from it)."""
    rank, world, device = init_distributed(cfg)
    run_dir = os.path.join(cfg.log_dir, cfg.model_name)
    lock = claim_run_dir(run_dir, fresh=not cfg.resume) if rank == 0 else None
    try:
        return train_locked(cfg, rank, world, device, run_dir, started)
    finally:
        if lock is not None:
            lock.close()


def train_locked(cfg, rank, world, device, run_dir, started=None):
    """`train` once rank 0 holds the run folder."""
    preset = PRESETS[cfg.preset]
    start = time.time()
    if rank == 0:
        prepare_data(cfg, preset)
        remove_unfinished_checkpoints(os.path.join(run_dir, "models"))
        os.makedirs(os.path.join(run_dir, "plots"), exist_ok=True)
        check_eval_splits(cfg)
    barrier()
    train_set = training_set(cfg, preset)
    budget = cfg.num_epochs is None  # a --steps budget: the epochs follow from the batches
    batches = len(train_loader(train_set, cfg, 0, rank, world)) if budget else None
    cfg = epochs_for_steps(cfg, batches) if budget else cfg
    run = build_run(cfg, preset, device, world)
    run.started = started or start
    if cfg.resume:
        resume_run(run, run_dir, cfg)
    log = None
    if rank == 0:
        write_json(os.path.join(run_dir, "config.json"), dataclasses.asdict(cfg))
        log = JsonLog(os.path.join(run_dir, "log.jsonl"), keep_until_epoch=run.epoch - 1)
        print(f"training preset {cfg.preset} ({preset.meaning}), {cfg.depth_net}, {len(train_set)} items, "
              f"{cfg.width}x{cfg.height}, {world} process(es) on {device}; writing {run_dir}", flush=True)
        print(precision_line(cfg, device), flush=True)
        if budget:
            print(steps_line(cfg, batches), flush=True)
    data_seconds = time.time() - start
    for run.epoch in range(run.epoch, cfg.num_epochs):
        if budget_spent(run, cfg):
            break
        loader = train_loader(train_set, cfg, run.epoch, rank, world, pin_memory=device.type == "cuda")
        result = run_epoch(run, loader, preset, cfg, device, log, rank, progress=not cfg.quiet)
        if rank == 0:
            end_epoch(run, cfg, run_dir, log, device, result)
        barrier()
    train_seconds = time.time() - start - data_seconds
    metrics = finish(run, cfg, preset, run_dir, log, device, rank)
    if rank == 0:
        test_seconds = time.time() - start - data_seconds - train_seconds
        print(f"wall time {time.time() - start:.0f} s: data (render, COLMAP) {data_seconds:.0f} s, training with "
              f"validation {train_seconds:.0f} s, test-split evaluation and baselines {test_seconds:.0f} s", flush=True)
    return metrics


def finish(run, cfg, preset, run_dir, log, device, rank):
    """Rank 0: the held-out (test split) evaluation, printed and written to <run_dir>/metrics.json."""
    metrics = None
    if rank == 0:
        log.close()
        samples = eval_samples(cfg, "test")
        if samples is not None:
            metrics, previews = evaluate(run.nets["depth"], samples, cfg, device)
            metrics["baselines"] = baselines(cfg, "test", device)
            write_json(os.path.join(run_dir, "metrics.json"), metrics)
            plot_depths(previews, os.path.join(run_dir, "plots", "depth_test.png"))
            print("held-out evaluation (test split):\n" + metrics_table(metrics, metrics["baselines"]), flush=True)
    barrier()
    if dist.is_initialized():
        dist.destroy_process_group()
    return metrics


def init_distributed(cfg):
    """(rank, world size, device); under torchrun joins the process group (gloo on CPU, nccl on CUDA)."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = torch.device("cuda" if cfg.device == "auto" and torch.cuda.is_available() else
                          "cpu" if cfg.device == "auto" else cfg.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda but no CUDA device is visible; use --device cpu")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1, device
    if cfg.batch_size % world:
        raise ConfigError(f"--batch_size {cfg.batch_size} does not split over {world} processes")
    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ["LOCAL_RANK"]))
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return dist.get_rank(), world, device


def barrier():
    if dist.is_initialized():
        dist.barrier()


def load_imagenet(nets, cfg):
    """ImageNet initialisation of the encoders from local files, when given (gasmono checks them strictly)."""
    if cfg.depth_encoder_weights:
        gasmono.load_imagenet_weights(nets["depth"].encoder, cfg.depth_encoder_weights)
    for key in ("align", "pose"):
        if cfg.pose_encoder_weights and key in nets:
            gasmono.load_imagenet_weights(nets[key].encoder, cfg.pose_encoder_weights)


def build_run(cfg, preset, device, world):
    """Networks (seeded), AdamW over all of them (its rates set per batch by set_learning_rates)."""
    seed_everything(cfg.seed)
    memory_format = torch.channels_last if cfg.channels_last else torch.contiguous_format
    nets = {k: net.to(device, memory_format=memory_format) for k, net in build_nets(cfg, preset).items()}
    load_imagenet(nets, cfg)
    if cfg.load_weights_folder:
        absent = load_weights(cfg.load_weights_folder, nets, require_all=False)
        print(f"loaded {cfg.load_weights_folder}" + (f"; {', '.join(absent)} start fresh" if absent else ""))
    device_ids = [device] if device.type == "cuda" else None
    called = {k: DistributedDataParallel(net, device_ids=device_ids) for k, net in nets.items()} if world > 1 \
        else nets
    # fused: one kernel over all parameters; unfused, AdamW took 20% of a CPU training step of preset o (profiled)
    optimizer = torch.optim.AdamW(optimizer_groups(nets, cfg), weight_decay=cfg.weight_decay, fused=True)
    return Run(nets, called, optimizer, scaler=grad_scaler(cfg, device))


def optimizer_groups(nets, cfg):
    """AdamW parameter groups (dicts): the depth net at --learning_rate (its encoder at --depth_encoder_lr when
    given: the authors' trainer.py:102-113, MPViT 5e-5, the rest 1e-4), AlignNet and PoseNet at their own rates.
    Group 0, the depth net's, is the one logged."""
    encoder = list(nets["depth"].encoder.parameters()) if cfg.depth_encoder_lr is not None else []
    in_encoder = {id(p) for p in encoder}
    groups = [{"params": [p for p in nets["depth"].parameters() if id(p) not in in_encoder], "lr": cfg.learning_rate}]
    groups += [{"params": encoder, "lr": cfg.depth_encoder_lr}] if encoder else []
    rates = {"align": cfg.align_learning_rate, "pose": cfg.pose_learning_rate}
    groups += [{"params": list(nets[name].parameters()), "lr": rate} for name, rate in rates.items() if name in nets]
    return [dict(group, initial_lr=group["lr"]) for group in groups]  # initial_lr: the key ExponentialLR kept


def learning_rate_factor(schedule, epoch, step, total_steps, gamma, warmup_steps):
    """A group's learning rate at batch `step` (0-based) of `epoch`, over its initial rate, for a run of total_steps
    batches. exponential: gamma^epoch (the authors' ExponentialLR, stepped after each epoch); cosine: a cosine
    decay to 0 at the last batch (Loshchilov & Hutter, ICLR 2017, without restarts). Either is preceded by a
    linear warm-up over warmup_steps batches (Goyal et al. 2017)."""
    # cosine: 0.5 (1 + cos(pi p)),  p = (step - warmup) / (total - warmup) in [0, 1]
    warm = min(1.0, (step + 1) / warmup_steps) if warmup_steps else 1.0
    if schedule == "exponential":
        return warm * gamma ** epoch
    progress = min(1.0, max(0, step - warmup_steps) / max(1, total_steps - 1 - warmup_steps))
    return warm * 0.5 * (1.0 + math.cos(math.pi * progress))


def set_learning_rates(run, cfg, batches_per_epoch):
    """Every AdamW group at its initial rate times learning_rate_factor of the run's current batch, in a run of
    epochs of batches_per_epoch (total_steps)."""
    factor = learning_rate_factor(cfg.lr_schedule, run.epoch, run.step, total_steps(cfg, batches_per_epoch),
                                  cfg.lr_gamma, cfg.warmup_steps)
    for group in run.optimizer.param_groups:
        group["lr"] = group["initial_lr"] * factor


def total_steps(cfg, batches_per_epoch):
    """Batches of the whole run: every epoch's, capped by --max_steps."""
    return min(cfg.num_epochs * batches_per_epoch, cfg.max_steps or math.inf)


def resume_run(run, run_dir, cfg):
    """Load the newest readable checkpoint of run_dir into `run`: weights, optimiser, counters, RNG.
    A damaged checkpoint (a truncated file) is skipped with a warning for the one before it."""
    found = checkpoints(os.path.join(run_dir, "models"))
    if not found:
        raise ConfigError(f"--resume: no checkpoint in {run_dir}/models; start without --resume")
    saved = read_json(os.path.join(found[max(found)], "config.json"))
    changed = [k for k in MODEL_FIELDS if json.loads(json.dumps(getattr(cfg, k))) != saved.get(k)]
    if changed:
        raise ConfigError(f"--resume: {', '.join(changed)} differ from {found[max(found)]}/config.json; use "
                          f"another --model_name for a new run")
    for epoch in sorted(found, reverse=True):
        try:
            load_checkpoint(run, found[epoch])
        except gasmono.CheckpointError as error:
            warnings.warn(f"--resume: skipping a damaged checkpoint: {error}")
            continue
        print(f"resuming from {found[epoch]} at epoch {run.epoch}", flush=True)
        return
    raise ConfigError(f"--resume: every checkpoint in {run_dir}/models is damaged; start without --resume")


def load_checkpoint(run, folder):
    """Weights, optimiser, counters and RNG of one checkpoint folder into `run`; every file is read
    (gasmono.read_checkpoint names a damaged one) before anything is loaded."""
    load_weights(folder, run.nets)  # validates every network file before loading any
    optimizer_state = gasmono.read_checkpoint(os.path.join(folder, OPTIMIZER_FILE))
    state = gasmono.read_checkpoint(os.path.join(folder, TRAIN_STATE_FILE))
    run.optimizer.load_state_dict(optimizer_state)  # moves the state to the parameters' device; rates: per batch
    if state.get("scaler"):  # {} unless --precision fp16
        run.scaler.load_state_dict(state["scaler"])
    run.epoch, run.step = state["epoch"] + 1, state["step"]
    run.iteration = state.get("iteration", run.step)
    set_rng_state(state["rng"])


def end_epoch(run, cfg, run_dir, log, device, result):
    """Rank 0: validation metrics (when the val split has GT depth), the time left, the epoch line and record,
    checkpoint, plots."""
    start = time.time()
    bad = [name for name, net in run.nets.items() if not all(torch.isfinite(p).all() for p in net.parameters())]
    if bad:  # never evaluate, log or save broken weights over a good checkpoint
        raise NonFiniteLoss(f"the {', '.join(bad)} weights became non-finite in epoch {run.epoch}; not saved: "
                            f"resume from the last checkpoint with a lower --learning_rate")
    record = {"train_loss": result.loss}
    samples = eval_samples(cfg, "val")
    if samples is not None:
        record["val"], previews = evaluate(run.nets["depth"], samples, cfg, device)
        plot_depths(previews, os.path.join(run_dir, "plots", f"depth_{run.epoch}.png"))
    run.seconds_per_batch = (result.seconds + time.time() - start) / result.batches  # validation included
    left, record["time_left"] = time_left(run, cfg, result.batches)
    print(epoch_line(run, record) + (f"; left: {left}" if record["time_left"]["seconds"] else ""), flush=True)
    log.write(type="epoch", epoch=run.epoch, step=run.step, **record)
    save_checkpoint(os.path.join(run_dir, "models", f"{CHECKPOINT_PREFIX}{run.epoch}"), run, cfg)
    plot_losses(log.path, os.path.join(run_dir, "plots", "loss.png"))


def epoch_line(run, record):
    """`epoch 3: train loss 0.1234, val abs_rel 0.2488 a1 0.5666` (val when the split has GT depth)."""
    line = f"epoch {run.epoch + 1}: train loss {record['train_loss']:.4f}"
    if "val" in record:
        line += f", val abs_rel {record['val']['abs_rel']:.4f} a1 {record['val']['a1']:.4f}"
    return line


def claim_run_dir(run_dir, fresh):
    """Lock the run folder (poses.lock_folder) before anything moves or is written -> the open lock file. A folder
    a live process holds is poses.FolderInUse naming it and that process, and nothing is touched. A fresh run
    (no --resume) then moves an earlier run aside (move_old_run, under its lock) and locks the new folder."""
    if os.path.isdir(run_dir):
        lock = poses.lock_folder(run_dir)
        if not fresh or not move_old_run(run_dir):
            return lock
        lock.close()
    return poses.lock_folder(run_dir)


RUN_FOLDER_LEVELS = 2  # an --eval_only output is the run folder or lies at most 2 below it: <run>/models/weights_N


def lock_enclosing_run(path):
    """--eval_only writes into `path`: the lock of the run folder it lies in (the nearest of path and its
    RUN_FOLDER_LEVELS parents holding a lock file), so that it is refused while a run writes there; None outside
    any run folder."""
    folder = os.path.abspath(path)
    for _ in range(RUN_FOLDER_LEVELS + 1):
        if os.path.isfile(os.path.join(folder, poses.LOCK_NAME)):
            return poses.lock_folder(folder, elsewhere="write elsewhere with --out",
                                     unwritable="pass an --out on a writable disk")
        folder = os.path.dirname(folder)
    return None


def move_old_run(run_dir):
    """A new run never deletes an earlier one: a run folder that already holds files (other than its lock file)
    is renamed to <run_dir>_<time> first (--resume would have continued it) -> whether it was moved."""
    if not os.path.isdir(run_dir) or not set(os.listdir(run_dir)) - {poses.LOCK_NAME}:
        return False
    stamp = f"{os.path.normpath(run_dir)}_{time.strftime('%Y%m%d-%H%M%S')}"
    aside, k = stamp, 1
    while os.path.exists(aside):  # two reruns within one second
        k += 1
        aside = f"{stamp}_{k}"
    os.rename(run_dir, aside)
    print(f"{run_dir} held an earlier run: moved it to {aside} (use --resume to continue a run)", flush=True)
    return True


# ---------------------------------------------------------------------------
# Run management, 3: networks and checkpoints
# ---------------------------------------------------------------------------

CHECKPOINT_PREFIX = "weights_"  # Monodepth2: <log_dir>/<model_name>/models/weights_<epoch>/
OPTIMIZER_FILE = "adam.pth"  # Monodepth2 name of the optimiser state
TRAIN_STATE_FILE = "train_state.pth"  # ours: epoch, step and RNG states for --resume


def build_nets(cfg, preset, depth_only=False):
    """Only the networks the preset uses: depth always, AlignNet for Optim_t, PoseNet for (residual) pose."""
    nets = {"depth": gasmono.build_depth_net(cfg.depth_net)}
    if preset.uses_align and not depth_only:
        nets["align"] = gasmono.AlignNet(init_scale=cfg.align_init_scale)
    if preset.uses_pose and not depth_only:
        nets["pose"] = gasmono.PoseNet(residual=preset.optim_R)  # Optim_R's T_r starts at the identity
    return nets


def checkpoint_modules(nets):
    """{file name: module}: encoder/depth, trans_encoder/trans, pose_encoder/pose (Monodepth2/GasMono names)."""
    return gasmono.folder_nets(nets["depth"], nets.get("align"), nets.get("pose"))


def load_weights(folder, nets, require_all=True):
    """Load the built networks from a weights folder (ours or the authors'), every file strictly. Without
    require_all (training from --load_weights_folder) a network whose files are absent starts fresh."""
    if not os.path.isdir(folder):
        raise ConfigError(f"weights folder {folder} does not exist; give a models/weights_N folder")
    modules = checkpoint_modules(nets)
    present = {n: m for n, m in modules.items() if os.path.isfile(os.path.join(folder, f"{n}.pth"))}
    absent = sorted(set(modules) - set(present))
    if absent and (require_all or {"encoder", "depth"} & set(absent)):
        raise ConfigError(f"{folder} lacks {', '.join(n + '.pth' for n in absent)}, which this preset needs")
    gasmono.load_model_folder(folder, present)
    return absent


def save_checkpoint(folder, run, cfg):
    """Write weights_<epoch>/ atomically: every file into a temporary folder, then one rename. A failed write
    removes the temporary folder; a full disk is poses.NoSpace naming the checkpoint and its size."""
    tmp = os.path.join(os.path.dirname(folder), f".tmp_{os.path.basename(folder)}_{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    with poses.no_space_is_an_error(folder, lambda: checkpoint_bytes(run, cfg)):
        try:
            write_checkpoint_files(tmp, run, cfg)
        except BaseException:  # the space is freed before the error says how much is free
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    if os.path.isdir(folder):  # re-saving an epoch: move the old one aside first, rename is then atomic
        old = tmp + "_old"
        os.rename(folder, old)
        os.rename(tmp, folder)
        shutil.rmtree(old)
    else:
        os.rename(tmp, folder)


def train_state(run):
    """train_state.pth: what --resume needs besides the networks and the optimiser (scaler: fp16's loss scale; the
    learning rate follows from the step)."""
    return {"epoch": run.epoch, "step": run.step, "iteration": run.iteration, "rng": rng_state(),
            "scaler": run.scaler.state_dict()}


def write_checkpoint_files(tmp, run, cfg):
    """Every file of a checkpoint into the folder tmp (renamed into place by save_checkpoint)."""
    gasmono.save_model_folder(tmp, checkpoint_modules(run.nets), cfg.height, cfg.width)
    torch.save(run.optimizer.state_dict(), os.path.join(tmp, OPTIMIZER_FILE))
    torch.save(train_state(run), os.path.join(tmp, TRAIN_STATE_FILE))
    with open(os.path.join(tmp, "config.json"), "w") as f:  # inside the temporary folder: atomic with it
        f.write(json.dumps(dataclasses.asdict(cfg), indent=2) + "\n")


def checkpoint_bytes(run, cfg):
    """The size of a checkpoint on disk (the networks, optimiser, train state and config.json)."""
    states = [module.state_dict() for module in checkpoint_modules(run.nets).values()]
    return sum(poses.torch_bytes(state) for state in states + [run.optimizer.state_dict(), train_state(run)]) \
        + len(json.dumps(dataclasses.asdict(cfg), indent=2)) + 1


def remove_unfinished_checkpoints(models_dir):
    """Clean up after checkpoint writes killed half-way: save_checkpoint renames a folder into place only when
    complete, so its .tmp_weights_N_<pid> folders never held a usable checkpoint and are deleted; a complete
    weights_N moved aside to ..._old for a re-save whose new copy never landed is moved back."""
    names = sorted(os.listdir(models_dir)) if os.path.isdir(models_dir) else []
    for name in (n for n in names if n.startswith(".tmp_")):
        path = os.path.join(models_dir, name)
        target = os.path.join(models_dir, name[len(".tmp_"):].rsplit("_", 2)[0])  # .tmp_weights_3_<pid>_old
        if name.endswith("_old") and not os.path.exists(target):
            os.rename(path, target)
            print(f"restored {target} from {path} (a re-save of it was killed)", flush=True)
        else:
            shutil.rmtree(path)
            print(f"removed {path}, an unfinished checkpoint write", flush=True)


def checkpoints(models_dir):
    """{epoch N: folder} of the weights_<N> folders in models_dir that hold a training state."""
    names = os.listdir(models_dir) if os.path.isdir(models_dir) else []
    folders = {n: os.path.join(models_dir, n) for n in names if n.startswith(CHECKPOINT_PREFIX)}
    return {int(n[len(CHECKPOINT_PREFIX):]): f for n, f in folders.items()
            if n[len(CHECKPOINT_PREFIX):].isdigit() and os.path.isfile(os.path.join(f, TRAIN_STATE_FILE))}


def last_checkpoint(models_dir):
    """The checkpoint folder of the largest epoch, or None."""
    found = checkpoints(models_dir)
    return found[max(found)] if found else None


def rng_state():
    """torch, NumPy, Python (and CUDA) RNG states, in types torch.load(weights_only=True) accepts."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "python": random.getstate(),
             "numpy": (kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached)}
    if torch.cuda.is_available():  # this process's GPU only (torchrun: cuda:LOCAL_RANK): resumes on fewer GPUs
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def set_rng_state(state):
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"])  # onto the current GPU, whichever saved it


def seed_everything(seed):
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


# ---------------------------------------------------------------------------
# Run management, 4: data
# ---------------------------------------------------------------------------

DATASET_INTRINSICS = {"synthetic": data.scene_K_from_txt, "nyu": data.scene_K_nyu,  # MonoDataset intrinsics_fn
                      "7scenes": data.scene_K_from_txt}  # 7-Scenes: sequences exported by `python data.py 7scenes`
DATASET_INTRINSICS["folder"] = data.scene_K_colmap  # your own frames: the K COLMAP used (poses.py intrinsics.txt)
DATASET_INTRINSICS["video"] = data.scene_K_colmap  # --data video trains on the folder it extracts
DATASET_SETUP = {  # how to put a training set at --data_path, in the error that finds none there
    "synthetic": "render one with `python data.py synthetic --out DIR`",
    "nyu": "put the raw NYUv2 sequences there as <scene>/<frame:06d>.jpg with the authors' train_files.txt and "
           "val_files.txt (README, Datasets: NYUv2)",
    "7scenes": "export a scene with `python data.py 7scenes --data_path 7SCENES_ROOT --scene SCENE --out DIR`",
    "scannet": "ScanNet is a test set only: evaluate with --eval_only",
    "folder": "extract a video's frames with `python data.py video --video FILE --out DIR`",
    "video": "pass --video FILE: its frames are extracted there",
}
NYU_TEST_DIR = "nyu_test"  # default --test_path under --data_path: `python data.py nyu_test --out` writes it
MIN_PARALLAX_PX = 1.0  # measured: below ~1 px of parallax between target and sources nothing was learned
NOISE_SEED = 0  # ours: --coarse_rotation_noise_deg draws, the same noisy poses for every training --seed


def coarse_pose_dir(cfg):
    """The COLMAP cache: --colmap_dir, or <data_path>/colmap."""
    return poses.cache_dir(cfg.data_path, cfg.colmap_dir)


def render_if_missing(cfg):
    """--data synthetic at the default data_path: render the default dataset (SYNTHETIC_RENDER) when it is not
    there, into a temporary folder renamed when complete (a killed render leaves no half dataset). Any other
    data_path must already hold a dataset: a mistyped path is an error, never a new render."""
    if cfg.data != "synthetic" or os.path.isfile(os.path.join(cfg.data_path, "train_files.txt")):
        return
    default = DATASET_OVERRIDES["synthetic"]["data_path"]
    if os.path.normpath(cfg.data_path) != os.path.normpath(default):
        raise ConfigError(f"--data_path {cfg.data_path} holds no dataset (no train_files.txt): render one with "
                          f"`python data.py synthetic --out {cfg.data_path}`, or leave --data_path out for the "
                          f"default {default}")
    if os.path.exists(cfg.data_path) and os.listdir(cfg.data_path):
        raise ConfigError(f"{cfg.data_path} exists but holds no train_files.txt: move it aside (or delete it) and "
                          f"rerun to render the default dataset there")
    remove_killed_renders(cfg.data_path)
    tmp = f"{os.path.normpath(cfg.data_path)}.tmp_{os.getpid()}"
    print(f"rendering synthetic sequences into {cfg.data_path}", flush=True)
    start = time.time()
    data.write_synthetic_dataset(tmp, **SYNTHETIC_RENDER)
    if os.path.isdir(cfg.data_path):
        os.rmdir(cfg.data_path)  # empty, checked above
    os.rename(tmp, cfg.data_path)
    print(f"rendered {SYNTHETIC_RENDER['scenes']} rooms in {time.time() - start:.0f} s", flush=True)


def remove_killed_renders(data_path):
    """Delete the <data_path>.tmp_<pid> folders of renders whose process no longer runs (killed half-way)."""
    parent, base = os.path.split(os.path.normpath(data_path))
    for name in os.listdir(parent or ".") if os.path.isdir(parent or ".") else []:
        pid = name[len(base) + len(".tmp_"):]
        if name.startswith(base + ".tmp_") and pid.isdigit() and not process_running(int(pid)):
            shutil.rmtree(os.path.join(parent, name))
            print(f"removed {os.path.join(parent, name)}, a render that was killed half-way", flush=True)


def process_running(pid):
    try:
        os.kill(pid, 0)  # signal 0: only checks that the process exists
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    return True


COLMAP_BY_TRAIN = ("synthetic", "nyu", "7scenes")  # datasets whose missing coarse poses train.py computes itself


def prepare_data(cfg, preset):
    """Synthetic: render when missing. Coarse poses: run COLMAP (poses.py) into the cache (--colmap_dir, or the
    dataset's colmap/) where missing on COLMAP_BY_TRAIN's datasets; for your own frames say how to produce them."""
    render_if_missing(cfg)
    split = os.path.join(cfg.data_path, "train_files.txt")
    if not os.path.isfile(split):
        raise ConfigError(f"{split} not found: {DATASET_SETUP[cfg.data]}, or pass the right --data_path")
    if not preset.uses_coarse:
        return
    scenes = sorted({scene for scene, _, _ in data.read_split(split)})
    cache = coarse_pose_dir(cfg)
    missing = [s for s in scenes if poses.read_summary(os.path.join(cache, s)) is None
               and not os.path.isfile(os.path.join(cache, s, poses.POSES_NAME))]
    flag = poses.colmap_dir_flag(cfg.colmap_dir)
    if missing and cfg.data in ("folder", "video"):  # one COLMAP run per sequence folder
        raise ConfigError(f"no coarse poses for {len(missing)} of {len(scenes)} sequences in {cache} "
                          f"(first: {missing[0]}): run `python poses.py --data folder --data_path "
                          f"{os.path.join(cfg.data_path, missing[0])}{flag}` for each")
    if missing and cfg.data not in COLMAP_BY_TRAIN:
        raise ConfigError(f"no coarse poses for {len(missing)} of {len(scenes)} training scenes in "
                          f"{cache}: run `python poses.py --data {cfg.data} --data_path "
                          f"{cfg.data_path}{flag}` first")
    if missing:  # the training scenes only: validation and test scenes need no poses
        print(f"running COLMAP on {len(missing)} training sequences ({cfg.colmap_workers} in parallel; cached in "
              f"{cache}; `python poses.py --data {cfg.data} --data_path {cfg.data_path}{flag}` does the same "
              f"alone)", flush=True)
        options = poses.ColmapOptions(num_threads=max(1, (os.cpu_count() or 1) // cfg.colmap_workers))
        jobs = [(cfg.data, cfg.data_path, scene, options, False, cfg.colmap_dir) for scene in missing]
        summaries = list(poses.map_jobs(jobs, cfg.colmap_workers))
        summaries = sorted(summaries, key=lambda summary: summary["scene"])
        excluded = poses.excluded_summary(summaries, cfg.data, cfg.data_path, cfg.colmap_dir)
        print(poses.format_report(summaries, excluded), flush=True)


def coarse_scales(cfg, scenes):
    """Per-scene factors k = coarse_depth / (median depth of the scene's COLMAP points), so that the depth
    consistent with k t_cp has the same median, cfg.coarse_depth metres, inside (min_depth, max_depth) on every
    sequence whatever COLMAP's units; {} (no rescaling) when coarse_depth is 0."""
    factors = {}
    for scene in scenes if cfg.coarse_depth else ():
        folder = os.path.join(coarse_pose_dir(cfg), scene)
        depth = (poses.read_summary(folder) or {}).get("median_point_depth")
        if not depth or not math.isfinite(depth) or depth <= 0:
            raise ConfigError(f"{os.path.join(folder, poses.SUMMARY_NAME)} has no median_point_depth (an older "
                              f"poses.py wrote it): rerun `python poses.py --data {cfg.data} --data_path "
                              f"{cfg.data_path}{poses.colmap_dir_flag(cfg.colmap_dir)} --overwrite`, or pass "
                              f"--coarse_depth 0 for COLMAP's raw units")
        factors[scene] = cfg.coarse_depth / depth
    return factors


def oracle_scales(cfg, scenes):
    """--coarse_scale_oracle: per-scene factors k = c / median(|t_cp| / |t_gt|) over consecutive frames, from
    <data_path>/<scene>/poses_gt.txt, so that k t_cp is the metric translation times one c for all scenes: with
    --coarse_depth, c = coarse_depth / (median over the scenes of their metric median COLMAP point depth), the
    normalisation's depth level without its per-scene errors; c = 1 (metres) with --coarse_depth 0."""
    metric = {}
    for scene in scenes:
        path = os.path.join(cfg.data_path, scene, "poses_gt.txt")
        if not os.path.isfile(path):
            raise ConfigError(f"--coarse_scale_oracle needs ground-truth poses and {path} is missing (synthetic "
                              f"data from `python data.py synthetic` has them); drop the flag for real data")
        colmap_scale = poses.evaluate_poses(poses.load_coarse_poses(cfg.data_path, scene, cfg.colmap_dir),
                                            poses.read_poses_txt(path))["scale"]  # (P,) |t_cp| / |t_gt|
        metric[scene] = 1.0 / float(np.median(colmap_scale))
    if not cfg.coarse_depth:
        return metric
    point_depths = [metric[scene] * cfg.coarse_depth / k for scene, k in coarse_scales(cfg, scenes).items()]  # m
    c = cfg.coarse_depth / float(np.median(point_depths))
    return {scene: c * k for scene, k in metric.items()}


def parallax_px(cfg, table, factor, fx):
    """Median image motion that depth explains between the target and its farthest source, in pixels at the
    network size: fx * (baseline between frames max|frame id| apart) / (median point depth), from a scene's
    coarse poses {name: (4,4) cam_from_world} and its rescaling factor."""
    centres = poses.camera_centres(np.stack([table[name] for name in sorted(table)]))  # (F,3)
    stride = max(abs(i) for i in cfg.frame_ids)
    if len(centres) <= stride:
        return 0.0
    baseline = np.median(np.linalg.norm(centres[stride:] - centres[:-stride], axis=1))  # COLMAP units
    return float(fx * baseline * factor / cfg.coarse_depth)


def warn_low_parallax(cfg, dataset, factors):
    """A warning per sequence whose frames move too little for the photometric loss to tell depths apart."""
    first = {}
    for scene, frame, _ in dataset.lines:
        first.setdefault(scene, frame)
    for scene, frame in first.items():
        stored = data.read_image(os.path.join(cfg.data_path, scene, data.image_name(frame))).shape[:2]  # (H0,W0)
        fx = dataset.intrinsics(scene, stored)[0, 0]  # pixels at the network size
        motion = parallax_px(cfg, dataset.coarse_poses[scene], factors[scene], fx)
        if motion < MIN_PARALLAX_PX:
            warnings.warn(f"{scene}: the camera moves {motion:.2f} px of depth parallax between frames "
                          f"{cfg.frame_ids} at {cfg.width}x{cfg.height} (under {MIN_PARALLAX_PX} px a static or "
                          f"slow camera teaches no depth): use a larger --frame_ids stride or larger images")


class RescaledCoarsePoses(torch.utils.data.Dataset):
    """A MonoDataset whose T_cp translations are multiplied by their scene's factor (`coarse_scales`): one
    global rescaling per sequence, so COLMAP's geometry, and its scale drift for AlignNet, are kept."""

    def __init__(self, dataset, factors):
        self.dataset, self.factors, self.lines = dataset, factors, dataset.lines

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, index):
        sample = self.dataset[index]
        T_cp = sample["T_cp"].clone()  # (F-1,4,4)
        T_cp[:, :3, 3] *= self.factors[sample["scene"]]
        return {**sample, "T_cp": T_cp}


def registered_lines(cfg, lines):
    """Training lines whose target and source frames all have a coarse pose (Sec. 4.1: the sequences
    COLMAP fails on are excluded)."""
    kept, cache = [], {}
    for scene, frame, side in lines:
        if scene not in cache:
            path = os.path.join(coarse_pose_dir(cfg), scene, "poses.txt")
            cache[scene] = poses.read_poses_txt(path) if os.path.isfile(path) else {}
        if all(data.image_name(frame + i) in cache[scene] for i in cfg.frame_ids):
            kept.append((scene, frame, side))
    return kept


SAID = set()  # the lines say_once has printed in this process


def say_once(line):
    """Print a line the first time this process says it: a notebook or benchmark that builds the same training set
    many times reads its skipped-items note once."""
    if line not in SAID:
        SAID.add(line)
        print(line, flush=True)


def dataset_intrinsics(cfg):
    """MonoDataset's intrinsics_fn of the dataset: DATASET_INTRINSICS, the COLMAP cache's for your own frames."""
    if DATASET_INTRINSICS[cfg.data] is data.scene_K_colmap:
        return functools.partial(data.scene_K_colmap, colmap_dir=cfg.colmap_dir)
    return DATASET_INTRINSICS[cfg.data]


def training_set(cfg, preset):
    """The training MonoDataset: split lines whose frames are all there (a broken link or a missing target is an
    error, data.check_listed_frames), whose neighbours exist (data.drop_unusable) and, when the preset uses coarse
    poses, whose frames COLMAP all registered, their translations rescaled by --coarse_depth."""
    path = os.path.join(cfg.data_path, "train_files.txt")
    listed = data.read_split(path)
    data.check_listed_frames(path, cfg.data_path, listed, cfg.frame_ids)  # no silent skip of a lost frame
    lines, dropped = data.drop_unusable(cfg.data_path, listed, cfg.frame_ids)
    if dropped:
        say_once(f"train: {sum(dropped.values())} items skipped, a neighbour frame {tuple(cfg.frame_ids[1:])} absent "
                 f"(the first and last frames of a sequence lack one): "
                 + ", ".join(f"{scene} ({count})" for scene, count in sorted(dropped.items())))
    if preset.uses_coarse:
        kept = registered_lines(cfg, lines)
        if len(kept) < len(lines):
            missing = {scene for scene, _, _ in set(lines) - set(kept)}
            whole = [s for s in missing if not os.path.isfile(os.path.join(coarse_pose_dir(cfg), s, poses.POSES_NAME))]
            say_once(f"train: {len(lines) - len(kept)} of {len(lines)} items lack coarse poses and are skipped (in "
                     f"{len(missing)} scenes, {len(whole)} of them excluded whole; "
                     f"{os.path.join(coarse_pose_dir(cfg), '<scene>', poses.SUMMARY_NAME)} says why)")
        lines = kept
    if not lines:
        raise ConfigError(f"{path}: no usable items" + (" with coarse poses" if preset.uses_coarse else ""))
    data.check_frames(cfg.data_path, lines, cfg.frame_ids)  # an empty or cut-off frame: an error before training
    dataset = data.MonoDataset(cfg.data_path, lines, cfg.height, cfg.width, frame_ids=cfg.frame_ids,
                               coarse_pose_dir=coarse_pose_dir(cfg) if preset.uses_coarse else None,
                               is_train=True, intrinsics_fn=dataset_intrinsics(cfg), aug_hue=cfg.aug_hue,
                               aug_per_frame=cfg.aug_per_frame, keep_raw=cfg.unaugmented_loss)
    if preset.uses_coarse and cfg.coarse_rotation_noise_deg:  # diagnostic: inaccurate coarse rotations
        dataset.coarse_poses = {scene: poses.perturb_rotations(table, cfg.coarse_rotation_noise_deg,
                                                               (NOISE_SEED, zlib.crc32(scene.encode())))
                                for scene, table in dataset.coarse_poses.items()}
    scenes = sorted({scene for scene, _, _ in lines})
    scaling = oracle_scales if cfg.coarse_scale_oracle else coarse_scales
    factors = scaling(cfg, scenes) if preset.uses_coarse else {}
    if factors and not cfg.coarse_scale_oracle:  # parallax_px assumes the --coarse_depth normalisation
        warn_low_parallax(cfg, dataset, factors)
    return RescaledCoarsePoses(dataset, factors) if factors else dataset


def eval_samples(cfg, split, required=False):
    """data.TestSample iterable of a split with GT depth: NYUv2's labelled test set for --data nyu's test
    split, else the split file's frames with their depth/ PNGs. None when there is none, unless required."""
    if cfg.data == "7scenes" and split == "test":
        scenes = data.SEVEN_SCENES if cfg.scene == "all" else (cfg.scene,)
        return (sample for scene in scenes for sample in data.seven_scenes_test_set(cfg.test_path, scene)) \
            if required or cfg.test_path else None
    if cfg.data == "scannet" and split == "test":
        return data.scannet_test_set(cfg.test_path, cfg.test_list)
    if cfg.data == "nyu" and split == "test":
        root = cfg.test_path or os.path.join(cfg.data_path, NYU_TEST_DIR)
        return data.nyu_test_set(root) if required or os.path.isdir(root) else None
    path = os.path.join(cfg.data_path, f"{split}_files.txt")
    lines = data.read_split(path) if required or os.path.isfile(path) else []
    if lines and os.path.isdir(os.path.join(cfg.data_path, lines[0][0], "depth")):
        return data.synthetic_test_set(cfg.data_path, split)
    if required:
        raise ConfigError(f"{path}: its frames have no GT depth ({lines[0][0]}/depth/ is missing)" if lines
                          else f"{path} lists no frames")
    return None


def check_eval_splits(cfg):
    """Read every validation and test image and depth map once before the first step, so that a missing,
    corrupt or unparsable one stops the run now rather than after training -> {split: images or None}."""
    counts = {}
    for split in ("val", "test"):
        samples = eval_samples(cfg, split)
        counts[split] = None if samples is None else sum(1 for _ in samples)
    if counts["test"] is None:
        warnings.warn(f"no test set with GT depth for --data {cfg.data}: the final evaluation is skipped"
                      + (" (extract it with `python data.py nyu_test`, see --test_path)" if cfg.data == "nyu" else ""))
    checked = [f"{split} ({n} images)" for split, n in counts.items() if n is not None]
    if checked:
        print("checked " + ", ".join(checked), flush=True)
    return counts


def train_loader(dataset, cfg, epoch, rank, world, pin_memory=False):
    """Shuffled loader for one epoch; the order depends only on (seed, epoch), so --resume repeats it.
    pin_memory: page-locked batches, for asynchronous copies to a GPU (train passes device.type == "cuda")."""
    if len(dataset) < cfg.batch_size:
        raise ConfigError(f"only {len(dataset)} training items for --batch_size {cfg.batch_size}; lower it")
    sampler = DistributedSampler(dataset, num_replicas=world, rank=rank, shuffle=True, seed=cfg.seed)
    sampler.set_epoch(epoch)
    generator = torch.Generator().manual_seed(cfg.seed * 100003 + epoch)  # worker seeds, per epoch
    return DataLoader(dataset, batch_size=cfg.batch_size // world, sampler=sampler, drop_last=True,
                      num_workers=cfg.num_workers, generator=generator, pin_memory=pin_memory)


# ---------------------------------------------------------------------------
# Run management, 5: evaluation and prediction
# ---------------------------------------------------------------------------

PREVIEW_PERCENTILE = 95  # Monodepth2: colour map of disparity clipped at its 95th percentile
MAX_ASPECT_CHANGE = 1.25  # ours: --predict warns when resizing to the network size stretches an image more
NUM_PLOTTED_DEPTHS = 4  # depth maps drawn per epoch in plots/depth_<epoch>.png
PLOTTED_STRIDE = 10  # ours: the plotted images are 10 apart in their split (synthetic rooms: 10 test frames each)
METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def predict_disparity(depth_net, images):
    """Scale-0 disparity at the input size, (B,3,H,W) -> (B,1,H,W)."""
    return full_resolution(depth_net(images)[0], images.shape[-2:])


def network_input(rgb, cfg):
    """RGB uint8 (H0,W0,3) -> (1,3,H,W) in [0,1] at the network size (area resize, as data.MonoDataset)."""
    small = cv2.resize(rgb, (cfg.width, cfg.height), interpolation=cv2.INTER_AREA)  # (H,W,3)
    return torch.from_numpy(small).permute(2, 0, 1)[None].float() / 255


def depth_at(disp, size, cfg):
    """Sigmoid disparity (1,1,h,w) -> depth (H0,W0) metres at the GT size: Monodepth2's scaled disparity,
    bilinearly resized in float64, inverted (Monodepth2's evaluate_depth.py order)."""
    scaled = gasmono.disp_to_depth(disp, cfg.min_depth, cfg.max_depth)[0].double()  # (1,1,h,w)
    return 1 / F.interpolate(scaled, size, mode="bilinear", align_corners=False)[0, 0]  # (H0,W0)


def eval_protocol(cfg):
    """The dataset's evaluation protocol (data.EVAL_PROTOCOLS: depth caps, crop, median scaling); without
    its crop under --no_eval_crop."""
    protocol = data.EVAL_PROTOCOLS[cfg.data]
    return dataclasses.replace(protocol, crop=None) if cfg.no_eval_crop else protocol


class Prediction(NamedTuple):
    """A data.TestSample through the depth network, as the evaluation scores it."""
    image: torch.Tensor  # (1,3,H,W) network input
    disp: torch.Tensor  # (1,1,H,W) scale-0 sigmoid disparity
    gt: torch.Tensor  # (H0,W0) GT depth, metres
    depth: torch.Tensor  # (H0,W0) predicted depth, metres, before median scaling


@torch.no_grad()
def predict_sample(depth_net, sample, cfg, device):
    """One test image through the network in eval mode (its mode restored after) -> Prediction."""
    was_training = depth_net.training
    depth_net.eval()
    image = network_input(sample.image, cfg).to(device)  # (1,3,H,W)
    disp = predict_disparity(depth_net, image)  # (1,1,H,W)
    depth_net.train(was_training)
    gt = torch.from_numpy(sample.depth).to(device)  # (H0,W0)
    return Prediction(image, disp, gt, depth_at(disp, gt.shape, cfg))


def score(pairs, cfg):
    """losses.evaluate_depths of (gt, depth) pairs under the dataset's protocol: the one scorer."""
    protocol = eval_protocol(cfg)
    return losses.evaluate_depths(pairs, protocol.min_depth, protocol.max_depth, protocol.crop,
                                  protocol.median_scaling)


def evaluate(depth_net, samples, cfg, device):
    """Held-out metrics as Monodepth2/GasMono compute them (`score`: per image under the dataset's
    protocol, averaged; Table 1's scale statistics of the median-scaling ratios) and a few (image, disparity,
    GT depth) triples for the plots, PLOTTED_STRIDE images apart."""
    samples, previews = iter(samples), []
    first = next(samples, None)
    if first is None:
        raise ConfigError("the evaluation split holds no image")

    def pairs():
        for index, sample in enumerate(itertools.chain([first], samples)):
            prediction = predict_sample(depth_net, sample, cfg, device)
            if index % PLOTTED_STRIDE == 0 and len(previews) < NUM_PLOTTED_DEPTHS:
                previews.append((prediction.image[0].cpu(), prediction.disp[0, 0].cpu(),  # (3,H,W), (H,W)
                                 prediction.gt.cpu().numpy()))  # (H0,W0)
            yield prediction.gt, prediction.depth

    return score(pairs(), cfg), previews


class ConstantDisparity(torch.nn.Module):
    """The floor every result must beat: the same disparity everywhere (under median scaling, any constant
    depth map scores the same), at every scale of a depth net's output."""

    def forward(self, images):
        flat = images.new_full((images.shape[0], 1, *images.shape[-2:]), 0.5)  # (B,1,H,W)
        return [flat] * NUM_SCALES


def untrained_depth_net(cfg, device):
    """The run's depth network as it was before its first step (the same seed, built first as in build_run)."""
    seed_everything(cfg.seed)
    net = build_nets(cfg, PRESETS[cfg.preset], depth_only=True)["depth"].to(device)
    load_imagenet({"depth": net}, cfg)
    return net


def average_room(data_path):
    """The baseline with no network: the mean over the training frames (<data_path>/train_files.txt) of their GT
    depth divided by its median, one fixed map (H0,W0) float64, the same for every image (the layout every room
    shares: floor near at the bottom, far wall in the middle); pixels invalid in every frame are 1. None when the
    training frames have no GT depth (<scene>/depth/ PNGs: synthetic rooms only)."""
    lines = data.read_split(os.path.join(data_path, "train_files.txt"))
    if not lines or not os.path.isdir(os.path.join(data_path, lines[0][0], "depth")):
        return None
    total = count = None
    for scene, frame in sorted({(scene, frame) for scene, frame, _ in lines}):
        depth = data.read_depth_png(os.path.join(data_path, scene, "depth", f"{frame:06d}.png")).astype(np.float64)
        valid = depth > 0  # (H0,W0)
        normalised = np.where(valid, depth / np.median(depth[valid]), 0.0)  # (H0,W0), median 1
        total = normalised if total is None else total + normalised
        count = valid.astype(np.float64) if count is None else count + valid
    return np.where(count > 0, total / np.maximum(count, 1), 1.0)  # (H0,W0)


def score_fixed_map(depth_map, samples, cfg):
    """`score` of one fixed depth map (H,W) used as the prediction of every sample (resized bilinearly to each GT
    size), median-scaled per image like any prediction."""
    def pairs():
        for sample in samples:
            h, w = sample.depth.shape
            fixed = depth_map if depth_map.shape == (h, w) else cv2.resize(depth_map, (w, h),
                                                                          interpolation=cv2.INTER_LINEAR)
            yield torch.from_numpy(sample.depth), torch.from_numpy(fixed)  # (H0,W0), (H0,W0)
    return score(pairs(), cfg)


def baselines(cfg, split, device):
    """{name: metrics} on a split of the constant depth map, of the average training room (`average_room`, where
    the training frames have GT depth) and of the untrained network, each scored as the trained network."""
    result = {"constant": evaluate(ConstantDisparity(), eval_samples(cfg, split, required=True), cfg, device)[0]}
    room = average_room(cfg.data_path) if cfg.data_path and os.path.isfile(
        os.path.join(cfg.data_path, "train_files.txt")) else None
    if room is not None:
        result["average_room"] = score_fixed_map(room, eval_samples(cfg, split, required=True), cfg)
    result["untrained"] = evaluate(untrained_depth_net(cfg, device), eval_samples(cfg, split, required=True), cfg,
                                   device)[0]
    return result


def metrics_table(metrics, baseline_rows=None):
    """Monodepth2's metrics table, plus the count and the scale statistics; with baseline_rows ({name:
    metrics}) one row each beside the result and the AbsRel ratio to the constant depth map."""
    rows = {"trained": metrics, **(baseline_rows or {})}
    lines = [f"{'':>12} " + " | ".join(f"{n:>8}" for n in METRIC_NAMES)]
    lines += [f"{name:>12} " + " | ".join(f"{m[n]:8.4f}" for n in METRIC_NAMES) for name, m in rows.items()]
    lines.append(f"{metrics['num_images']} images, median-scaling ratio median {metrics['median']:.4f}, "
                 f"scale_std {metrics['scale_std']:.4f}")
    for name, label in (("constant", "constant depth map's"), ("average_room", "average training room's")):
        if baseline_rows and name in baseline_rows:
            lines.append(f"abs_rel / {label}: {metrics['abs_rel'] / baseline_rows[name]['abs_rel']:.3f}")
    return "\n".join(lines)


def run_eval_only(cfg, device):
    """--eval_only: evaluate a weights folder on the test split; print and write metrics_<data>.json and a
    picture of a few test images' depth beside their GT, depth_<data>.png."""
    out = cfg.out or cfg.load_weights_folder
    lock = lock_enclosing_run(out)  # refused while a run writes there, before anything is read or written
    try:
        return eval_only_locked(cfg, device, out)
    finally:
        if lock is not None:
            lock.close()


def eval_only_locked(cfg, device, out):
    """`run_eval_only` once it holds the run folder it writes into (when it writes into one)."""
    depth_net = load_depth_net(cfg, device)
    render_if_missing(cfg)
    previews = None
    if cfg.data == "7scenes" and cfg.scene == "all":
        metrics = evaluate_7scenes(depth_net, cfg, device)
    else:
        metrics, previews = evaluate(depth_net, eval_samples(cfg, "test", required=True), cfg, device)
        metrics["baselines"] = baselines(cfg, "test", device)
        print(metrics_table(metrics, metrics["baselines"]))
    os.makedirs(out, exist_ok=True)
    if previews:
        plot_depths(previews, os.path.join(out, eval_metrics_name(cfg, "depth", ".png")))
    path = os.path.join(out, eval_metrics_name(cfg))  # one file per dataset: evaluations never overwrite another's
    write_json(path, {**metrics, "dataset": cfg.data, "weights": cfg.load_weights_folder})
    print(f"wrote {path}")
    return metrics


def eval_metrics_name(cfg, kind="metrics", ext=".json"):
    """File name of an --eval_only result: metrics_<data>[_<scene>].json (depth_<data>[_<scene>].png)."""
    return f"{kind}_{cfg.data}" + (f"_{cfg.scene}" if cfg.data == "7scenes" and cfg.scene != "all" else "") + ext


def evaluate_7scenes(depth_net, cfg, device):
    """The paper's Tables 5-6: metrics per 7-Scenes scene, printed, and their average over the scenes."""
    per_scene = {}
    for scene in data.SEVEN_SCENES:
        per_scene[scene], _ = evaluate(depth_net, data.seven_scenes_test_set(cfg.test_path, scene), cfg, device)
        print(f"{scene}:\n{metrics_table(per_scene[scene])}")
    average = {name: float(np.mean([m[name] for m in per_scene.values()])) for name in METRIC_NAMES}
    print("average over scenes:\n" + " | ".join(f"{n:>8}" for n in METRIC_NAMES) + "\n"
          + " | ".join(f"{average[n]:8.4f}" for n in METRIC_NAMES))
    return {**average, "num_images": sum(m["num_images"] for m in per_scene.values()), "scenes": per_scene}


def load_depth_net(cfg, device):
    nets = build_nets(cfg, PRESETS[cfg.preset], depth_only=True)
    load_weights(cfg.load_weights_folder, nets)
    return nets["depth"].to(device).eval()


def image_paths(path):
    """One image, or the jpg/png images of a folder (sorted, as poses.list_frames lists a sequence)."""
    if os.path.isdir(path):
        paths = [os.path.join(path, name) for name in poses.list_frames(path)]
        if not paths:
            raise ConfigError(f"--predict {path}: the folder holds no {'/'.join(poses.IMAGE_EXTENSIONS)} images")
        return paths
    if os.path.isfile(path):
        return [path]
    raise ConfigError(f"--predict {path}: no such image or folder")


def output_stems(paths):
    """{path: output name stem}: the file's stem, with its extension added where two inputs share a stem
    (same.jpg, same.png -> same_jpg, same_png), so that no prediction overwrites another."""
    stems = [os.path.splitext(os.path.basename(p)) for p in paths]
    counts = collections.Counter(stem for stem, _ in stems)
    shared = {stem for stem, n in counts.items() if n > 1}
    return {p: f"{stem}_{ext.lstrip('.')}" if stem in shared else stem for p, (stem, ext) in zip(paths, stems)}


def warn_if_stretched(path, size, cfg):
    """--predict resizes every image to --width x --height: warn when that changes its aspect ratio much."""
    change = (size[1] / size[0]) / (cfg.width / cfg.height)
    if max(change, 1 / change) > MAX_ASPECT_CHANGE:
        warnings.warn(f"{path} is {size[1]}x{size[0]}: resizing it to the network's {cfg.width}x{cfg.height} "
                      f"stretches it {max(change, 1 / change):.1f}x; crop it to a {cfg.width}:{cfg.height} aspect "
                      f"ratio first for depth that is not distorted")


def prediction_scale(cfg):
    """1, or with --median_scaling the held-out median ratio of the run the weights come from."""
    if not cfg.median_scaling:
        return 1.0
    path = os.path.join(cfg.load_weights_folder, os.pardir, os.pardir, "metrics.json")
    evaluated = os.path.join(cfg.load_weights_folder, eval_metrics_name(cfg))
    metrics = read_json(path) or read_json(evaluated)
    if metrics is None:
        raise ConfigError(f"--median_scaling needs {os.path.normpath(path)} (written at the end of training) "
                          f"or {evaluated} (written by --eval_only --data {cfg.data})")
    return metrics["median"]


@torch.no_grad()
def run_predict(cfg, device):
    """--predict: depth as 16-bit PNG in millimetres and a colour-mapped disparity preview per image. An
    unreadable image is skipped and reported; any skipped image makes the command fail at the end."""
    depth_net = load_depth_net(cfg, device)
    factor = prediction_scale(cfg)
    paths = image_paths(cfg.predict)
    os.makedirs(cfg.out, exist_ok=True)
    stems, skipped = output_stems(paths), []
    for path in paths:
        try:
            rgb = data.read_image(path)  # (H0,W0,3)
        except (FileNotFoundError, poses.InputError) as error:
            skipped.append(f"{os.path.basename(path)} ({error})")
            continue
        warn_if_stretched(path, rgb.shape[:2], cfg)
        disp = predict_disparity(depth_net, network_input(rgb, cfg).to(device))  # (1,1,H,W)
        depth = depth_at(disp, rgb.shape[:2], cfg).cpu().numpy() * factor  # (H0,W0) metres
        data.write_image(os.path.join(cfg.out, f"{stems[path]}_depth.png"), data.depth_to_png16(depth))
        preview = io.BytesIO()
        matplotlib.image.imsave(preview, 1 / depth, cmap="magma", vmax=np.percentile(1 / depth, PREVIEW_PERCENTILE),
                                format="jpeg")
        poses.atomic_write_bytes(os.path.join(cfg.out, f"{stems[path]}_disp.jpeg"), preview.getvalue())
    print(f"wrote depth of {len(paths) - len(skipped)} of {len(paths)} images to {cfg.out} (16-bit PNG, "
          f"millimetres, scale {factor:.4f})")
    if skipped:
        raise poses.InputError(f"{len(skipped)} of {len(paths)} images could not be read and were skipped: "
                               + "; ".join(skipped))


VIDEO_CODEC = "mp4v"  # a fourcc that the opencv-python wheels write to .mp4 without extra codecs
DEFAULT_FPS = 30.0  # frame rate of the depth video when the input's container does not give one


def is_video(path):
    """--predict of a file that is not a jpg/png image: read as a video (any container OpenCV reads)."""
    return os.path.isfile(path) and not path.lower().endswith(poses.IMAGE_EXTENSIONS)


def disparity_colours(depth):
    """Depth (H,W) metres -> RGB uint8 (H,W,3): disparity through magma from its minimum to its 95th
    percentile, the colours of --predict's _disp.jpeg previews (matplotlib.image.imsave's normalisation)."""
    disp = 1 / depth
    low, high = disp.min(), np.percentile(disp, PREVIEW_PERCENTILE)
    normed = np.clip((disp - low) / max(high - low, 1e-12), 0, 1)  # (H,W)
    return (matplotlib.colormaps["magma"](normed)[..., :3] * 255).round().astype(np.uint8)


def print_frame_progress(done, total, start):
    """--predict of a video: one status line, rewritten in place on a terminal, else a line every 10%."""
    fill = ProgressBar.WIDTH * done // max(total, 1)
    elapsed = time.time() - start
    line = f"depth video [{'#' * fill}{'.' * (ProgressBar.WIDTH - fill)}] {done}/{total} frames, {elapsed:.0f} s"
    if sys.stderr.isatty():
        sys.stderr.write("\r" + line)
    elif 10 * done // total != 10 * (done - 1) // total:
        sys.stderr.write(line + "\n")
    sys.stderr.flush()


@torch.no_grad()
def run_predict_video(cfg, device):
    """--predict FILE.mp4: per decoded frame (at data.py video's storage size) a 16-bit PNG in millimetres,
    <out>/<stem>_depth/<frame:06d>.png, and <out>/<stem>_depth.mp4 with colour and colour-mapped disparity
    side by side, one frame per input frame (written under a temporary name, renamed when complete)."""
    depth_net = load_depth_net(cfg, device)
    factor = prediction_scale(cfg)
    video = data.VideoFrames(cfg.predict)
    stem = os.path.splitext(os.path.basename(cfg.predict))[0]
    png_dir = os.path.join(cfg.out, f"{stem}_depth")
    os.makedirs(png_dir, exist_ok=True)
    path = os.path.join(cfg.out, f"{stem}_depth.mp4")
    tmp = os.path.join(cfg.out, f".tmp_{os.getpid()}_{stem}_depth.mp4")
    writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*VIDEO_CODEC), video.fps or DEFAULT_FPS,
                             (2 * video.width, video.height))
    if not writer.isOpened():
        raise ConfigError(f"OpenCV cannot write {path} with codec {VIDEO_CODEC}")
    warn_if_stretched(cfg.predict, (video.height, video.width), cfg)
    start, count = time.time(), 0
    try:
        for index, _, rgb in video:
            disp = predict_disparity(depth_net, network_input(rgb, cfg).to(device))  # (1,1,H,W)
            depth = depth_at(disp, rgb.shape[:2], cfg).cpu().numpy() * factor  # (H0,W0) metres
            data.write_image(os.path.join(png_dir, f"{index:06d}.png"), data.depth_to_png16(depth))
            writer.write(np.concatenate([rgb, disparity_colours(depth)], axis=1)[..., ::-1])  # (H0,2W0,3) BGR
            count = index + 1
            print_frame_progress(count, max(video.frames, count), start)
    except BaseException:  # no half-written depth video under the final name
        writer.release()
        os.remove(tmp)
        raise
    writer.release()
    check_video_written(tmp, path, count, video)
    os.replace(tmp, path)
    if sys.stderr.isatty():
        sys.stderr.write("\n")  # end the progress line
    ended = f"; {video.ended_early()}" if video.damage else ""
    print(f"wrote depth of {count} frames to {png_dir} (16-bit PNG, millimetres, scale {factor:.4f}) and {path}"
          f"{ended}")
    return path


def check_video_written(tmp, path, count, video):
    """OpenCV's VideoWriter reports no failed write: read the file back. Fewer frames than written is
    poses.NoSpace when the disk has less room left than one frame, else an error naming the file."""
    capture = cv2.VideoCapture(tmp)
    frames = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) if capture.isOpened() else 0
    capture.release()
    if frames == count:
        return
    full = poses.free_bytes(tmp) < 2 * video.width * video.height * 3  # not one uncompressed side-by-side frame
    os.remove(tmp)
    if full:
        raise poses.NoSpace(poses.no_space_message(path))
    raise ConfigError(f"OpenCV wrote {frames} of the {count} frames of {path} (codec {VIDEO_CODEC}); the PNGs in "
                      f"{os.path.dirname(path)} are complete")


CLOUD_NAME = "cloud.ply"  # <out>/cloud.ply; --data video: <log_dir>/<model_name>/cloud.ply
CLOUD_PICTURE = "cloud.png"  # beside it: the cloud from above and from the first camera
PROC_STATUS = "/proc/self/status"  # Linux: VmRSS (held now) and VmHWM (peak) resident memory, in kB (proc(5))
PROC_CLEAR_REFS = "/proc/self/clear_refs"  # Linux: writing 5 resets VmHWM to VmRSS (proc(5))
CLOUD_VIEW_ZOOM = 2  # ours: the first camera's view is drawn at twice the depth map's size
TOP_VIEW_PIXELS = 480  # ours: the longer side of the view from above
MAX_SPLAT_PX = 4  # ours: a point is drawn as a square of its voxel's projected size, 1 to 4 pixels
MAX_DRAWN_POINTS = 300_000  # ours: a picture of 480 px shows no more (it has 230,000 pixels); more only cost time


def cloud_inputs(frames_dir):
    """COLMAP's files of a frame folder, in <parent>/colmap/<folder>/ where `python poses.py --data folder`
    writes them -> (poses {name: (4,4) cam_from_world}, K (3,3) of the stored frames, {name: (M,3) u v z})."""
    folder = os.path.normpath(frames_dir)
    colmap_dir = poses.scene_output_dir(os.path.dirname(folder), os.path.basename(folder))
    files = (poses.POSES_NAME, poses.INTRINSICS_NAME, poses.SPARSE_NAME)
    missing = [name for name in files if not os.path.isfile(os.path.join(colmap_dir, name))]
    if missing:
        raise ConfigError(f"{frames_dir}: no {', '.join(missing)} in {colmap_dir}, so no point cloud: run `python "
                          f"poses.py --data folder --data_path {frames_dir}`, which writes {', '.join(files)} there")
    return (poses.read_poses_txt(os.path.join(colmap_dir, poses.POSES_NAME)), data.scene_K_colmap(folder, None),
            poses.read_sparse_depths(os.path.join(colmap_dir, poses.SPARSE_NAME)))


def depth_view(rgb, depth, K, E, sparse, frame_size):
    """poses.DepthView of a depth map (H,W) of a frame stored at frame_size (H0,W0), whose K (3,3) and COLMAP
    points (M,3) u v z are in stored pixels: both taken to the depth map's pixels (the area resize of
    network_input: c' = s (c + 1/2) - 1/2, data.scale_intrinsics)."""
    (H0, W0), (H, W) = frame_size, depth.shape
    sx, sy = W / W0, H / H0
    uvz = np.column_stack([(sparse[:, 0] + 0.5) * sx - 0.5, (sparse[:, 1] + 0.5) * sy - 0.5, sparse[:, 2]])  # (M,3)
    return poses.DepthView(rgb, depth, data.scale_intrinsics(K, sx, sy), E, uvz)


@torch.no_grad()
def cloud_views(depth_net, frames_dir, cfg, device):
    """Every frame of a folder that has a COLMAP pose through the depth network at the network size ->
    (names, [poses.DepthView] in name order, names of the frames without a pose)."""
    table, K, sparse = cloud_inputs(frames_dir)
    names, views, skipped = [], [], []
    for name in poses.list_frames(frames_dir):
        if name not in table:
            skipped.append(name)
            continue
        rgb = data.read_image(os.path.join(frames_dir, name))  # (H0,W0,3)
        image = network_input(rgb, cfg)  # (1,3,H,W)
        disp = predict_disparity(depth_net, image.to(device))  # (1,1,H,W)
        depth = gasmono.disp_to_depth(disp, cfg.min_depth, cfg.max_depth)[1][0, 0].double().cpu().numpy()  # (H,W)
        colours = (image[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)  # (H,W,3)
        names.append(name)
        views.append(depth_view(colours, depth, K, table[name], sparse[name], rgb.shape[:2]))
    return names, views, skipped


def splat(uv, key, colours, size_px, height, width):
    """Points drawn as squares of side size_px (N,) at pixels uv (N,2), the smallest key (N,) in front ->
    (height,width,3) uint8, white where no point falls. Of more than MAX_DRAWN_POINTS, that many drawn at random."""
    if len(uv) > MAX_DRAWN_POINTS:
        drawn = np.random.default_rng(0).choice(len(uv), MAX_DRAWN_POINTS, replace=False)
        uv, key, colours, size_px = uv[drawn], key[drawn], colours[drawn], size_px[drawn]
    image = np.full((height * width, 3), 255, np.uint8)
    corner = np.round(uv - (size_px[:, None] - 1) / 2).astype(np.int64)  # (N,2) top-left pixel of each square
    pixels, owners = [], []
    for dy, dx in itertools.product(range(MAX_SPLAT_PX), repeat=2):
        drawn = np.flatnonzero(size_px > max(dy, dx))  # the points whose square covers this offset
        col, row = corner[drawn, 0] + dx, corner[drawn, 1] + dy
        inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
        pixels.append(row[inside] * width + col[inside])
        owners.append(drawn[inside])
    pixels, owners = np.concatenate(pixels), np.concatenate(owners)
    order = np.argsort(key[owners], kind="stable")  # front first
    _, first = np.unique(pixels[order], return_index=True)  # the first occurrence: the front point of each pixel
    image[pixels[order][first]] = colours[owners[order][first]]
    return image.reshape(height, width, 3)


def view_from_camera(cloud, K, E, height, width):
    """The cloud as the camera K (3,3), E (4,4) sees it, nearest point in front -> (height,width,3) uint8."""
    cam = cloud.points.astype(np.float64) @ E[:3, :3].T + E[:3, 3]  # (N,3)
    ahead = cam[:, 2] > 0
    cam, colours = cam[ahead], cloud.colours[ahead]
    uv = cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]  # (N,2)
    size = np.clip(np.ceil(cloud.voxel * K[0, 0] / cam[:, 2]), 1, MAX_SPLAT_PX)  # (N,) the voxel's size in pixels
    return splat(uv, cam[:, 2], colours, size, height, width)


def view_from_above(cloud, E_all):
    """The cloud's points below the cameras seen from above (up: against the cameras' mean y axis; the first
    camera looks up the picture) -> ((H,W,3) uint8, camera centres (F,2) in its pixels)."""
    R = E_all[:, :3, :3]  # (F,3,3)
    up = -R[:, 1].mean(0)  # camera y points down: its world direction is R's second row
    up /= np.linalg.norm(up)
    forward = R[0, 2] - (R[0, 2] @ up) * up
    forward /= np.linalg.norm(forward)
    axes = np.stack([np.cross(forward, up), -forward])  # (2,3) picture x (right) and y (down)
    centres = poses.camera_centres(E_all)  # (F,3)
    below = cloud.points @ up <= (centres @ up).max()
    flat, path = cloud.points[below] @ axes.T, centres @ axes.T  # (N,2), (F,2)
    low = np.minimum(flat.min(0), path.min(0)) if len(flat) else path.min(0)
    high = np.maximum(flat.max(0), path.max(0)) if len(flat) else path.max(0)
    pixel = max((high - low).max(), cloud.voxel) / TOP_VIEW_PIXELS
    width, height = (np.ceil((high - low) / pixel)).astype(int) + 1
    size = np.full(len(flat), np.clip(np.ceil(cloud.voxel / pixel), 1, MAX_SPLAT_PX))  # (N,)
    image = splat((flat - low) / pixel, -(cloud.points[below] @ up), cloud.colours[below], size, height, width)
    return image, (path - low) / pixel


def plot_cloud(cloud, views, name, out_path):
    """cloud.png: the cloud from above (below the cameras' height, the camera path drawn) and from the first
    camera (`name`, at CLOUD_VIEW_ZOOM x the depth map's size)."""
    top, path = view_from_above(cloud, np.stack([v.E for v in views]))
    H, W = views[0].depth.shape
    first = view_from_camera(cloud, data.scale_intrinsics(views[0].K, CLOUD_VIEW_ZOOM, CLOUD_VIEW_ZOOM), views[0].E,
                             CLOUD_VIEW_ZOOM * H, CLOUD_VIEW_ZOOM * W)
    fig = Figure(figsize=(10, 4.5))
    axes = fig.subplots(1, 2)
    axes[0].imshow(top)
    axes[0].plot(path[:, 0], path[:, 1], "k-", lw=0.8)
    axes[0].plot(path[:1, 0], path[:1, 1], "ko", ms=4)
    axes[0].set_title("from above (below the cameras; their path in black)", fontsize=9)
    axes[1].imshow(first)
    axes[1].set_title(f"from the first camera ({name})", fontsize=9)
    for ax in axes:
        ax.axis("off")
    fig.tight_layout()
    save_figure(fig, out_path)


def cloud_report(cloud):
    """What poses.fuse_depths kept, in two lines: the scale, then the pixels each mask kept."""
    if cloud.scale_window is None:
        scale = (f"depth x {cloud.scale:.4g} (the median ratio of {cloud.sparse_points} COLMAP points' depths to the "
                 f"predicted depth at their pixels)")
    else:
        scale = (f"depth x {cloud.scales.min():.4g} to {cloud.scales.max():.4g} per keyframe (each frame's median "
                 f"ratio of COLMAP points' depths to the predicted depth, a running median over "
                 f"{cloud.scale_window}; one for the video: {cloud.scale:.4g})")
    if cloud.scale_sigma is not None:
        scale += (f", per pixel x {cloud.field_range[0]:.3g} to {cloud.field_range[1]:.3g} of it (5th-95th "
                  f"percentile; the ratios of the points near it, a Gaussian of sigma 1/{1 / cloud.scale_sigma:.0f} "
                  f"of the width)")
    check = (f"{cloud.consistent_kept / cloud.pixels:.1%} seen at their depth (within {100 * cloud.tolerance:g}%) by "
             f"{cloud.min_views} or more of the keyframes {cloud.neighbours} or fewer away along the path"
             if cloud.min_views else "no multi-view check")
    return scale, (f"cloud: of {cloud.pixels} pixels, {check}; {cloud.edge_kept / cloud.pixels:.1%} away from depth "
                   f"edges; {cloud.kept / cloud.pixels:.1%} both, fused")


def resident_mb(field):
    """This process's resident memory in MB from /proc/self/status: "VmRSS" now, "VmHWM" its peak; None off Linux."""
    try:
        with open(PROC_STATUS) as f:
            kilobytes = next(int(line.split()[1]) for line in f if line.startswith(field + ":"))
    except (OSError, StopIteration):
        return None
    return kilobytes / 1024


def reset_peak_memory():
    """The peak resident memory (VmHWM) reset to what the process holds now, so that it measures what follows ->
    the MB held now, or None where the kernel offers no reset (not Linux)."""
    try:
        with open(PROC_CLEAR_REFS, "w") as f:
            f.write("5")
    except OSError:
        return None
    return resident_mb("VmRSS")


def run_cloud(cfg, device, frames_dir, out):
    """The frames of a folder with COLMAP poses (`cloud_inputs`) fused into one coloured point cloud in COLMAP's
    frame and unit (poses.fuse_depths of the network's depth: a scale per keyframe, the running median of each
    frame's median ratio of COLMAP's points' depths to the predicted depth at their pixels, refined per pixel by
    the ratios of the points near it; a pixel kept where neighbouring keyframes see its point at the same depth
    and away from depth edges) -> (<out>/cloud.ply,
    <out>/cloud.png). Frames without a pose are skipped and named; prints the scale, the pixels kept, the voxel,
    the time and the memory it held beyond what the process held before (training's, in --data video)."""
    held_mb = reset_peak_memory()
    start = time.time()
    names, views, skipped = cloud_views(load_depth_net(cfg, device), frames_dir, cfg, device)
    network_s = time.time() - start
    if skipped:
        print(f"cloud: {len(skipped)} of {len(names) + len(skipped)} frames have no COLMAP pose and are skipped: "
              + ", ".join(skipped), flush=True)
    try:
        cloud = poses.fuse_depths(views)
    except poses.InputError as error:
        raise poses.InputError(f"{frames_dir}: {error}") from None
    fusion_s = time.time() - start - network_s
    path, picture = os.path.join(out, CLOUD_NAME), os.path.join(out, CLOUD_PICTURE)
    poses.write_ply(path, cloud.points, cloud.colours, comments=(
        f"gasmono: {len(views)} frames of {frames_dir} fused in COLMAP's frame and unit",
        f"depth scale {cloud.scales.min():.6g} to {cloud.scales.max():.6g} per keyframe, x {cloud.field_range[0]:.4g} "
        f"to {cloud.field_range[1]:.4g} per pixel (5th-95th percentile), voxel {cloud.voxel:.6g}"))
    plot_cloud(cloud, views, names[0], picture)
    peak_mb = resident_mb("VmHWM")
    memory = (f"peak memory {peak_mb - held_mb:.0f} MB beyond the {held_mb:.0f} MB the process held before"
              if held_mb is not None and peak_mb is not None else
              "peak memory not measured (it needs Linux's /proc/self/clear_refs)")
    scale, kept = cloud_report(cloud)
    print(kept, flush=True)
    print(f"cloud: {len(cloud.points)} points from {len(views)} frames; {scale}; voxel {cloud.voxel:.4g} COLMAP units "
          f"(1/{1 / poses.VOXEL_FRACTION:.0f} of the median point depth); {time.time() - start:.1f} s ({network_s:.1f} "
          f"s of it the depth network, {fusion_s:.1f} s the fusion); {memory}", flush=True)
    return path, picture


# ---------------------------------------------------------------------------
# Run management, 6: logging, the time estimate and plots
# ---------------------------------------------------------------------------

ETA_WARMUP_BATCHES = 3  # ours: the total-time estimate is printed after 3 batches, timed from the end of the first


def first_estimate(run, cfg, bar, done, epoch_start, first_done, start_step):
    """Once per run, after ETA_WARMUP_BATCHES batches (or fewer when the epoch or --max_steps ends first): print
    the run's total training time, timed from the end of the first batch (which pays one-off costs) or from the
    epoch start when only one was done, and show the run's time left on the bar."""
    if run.seconds_per_batch is not None or done < min(ETA_WARMUP_BATCHES, bar.total) and not budget_spent(run, cfg):
        return
    now = time.time()
    run.seconds_per_batch = (now - first_done) / (done - 1) if done > 1 else now - epoch_start
    max_batches = cfg.max_steps - start_step if cfg.max_steps else 0
    start = datetime.datetime.fromtimestamp(epoch_start)
    bar.close()  # ends the bar's line on a terminal; its next update starts a new one
    epochs = cfg.num_epochs - run.epoch
    iterations = planned_iterations(cfg, run.epoch, epochs, bar.total, max_batches)
    since = ""
    if run.started is not None:  # the command's time to the end of training, its data preparation included
        ends = epoch_start + iterations * seconds_per_iteration(run, cfg)
        since = f"; training ends {format_duration(ends - run.started)} after the command started"
    print("training time: " + format_eta(epochs, bar.total, seconds_per_iteration(run, cfg), start, max_batches,
                                         iterations) + since, flush=True)
    bar.later_s = seconds_after_epoch(run, cfg, bar.total, start_step)


def seconds_after_epoch(run, cfg, batches, start_step):
    """Seconds the epochs after run.epoch (begun at start_step, `batches` each) take at the last measured rate,
    each at its iterations per batch, --max_steps included; None before the first estimate."""
    if run.seconds_per_batch is None:
        return None
    max_batches = cfg.max_steps - start_step - batches if cfg.max_steps else 0
    if cfg.max_steps and max_batches <= 0:
        return 0.0
    epochs = cfg.num_epochs - run.epoch - 1
    return planned_iterations(cfg, run.epoch + 1, epochs, batches, max_batches) * seconds_per_iteration(run, cfg)


def seconds_per_iteration(run, cfg):
    """The last measured seconds per batch (in epoch run.epoch) per iteration of that epoch's batches."""
    return run.seconds_per_batch / isd_schedule(cfg, PRESETS[cfg.preset], run.epoch)[0]


def time_left(run, cfg, batches):
    """After epoch run.epoch, at run.seconds_per_batch: (format_eta's line, the log's {seconds_per_batch,
    seconds, finishes}) of the epochs left, `batches` each, capped by --max_steps."""
    now = datetime.datetime.now()
    epochs = 0 if budget_spent(run, cfg) else cfg.num_epochs - run.epoch - 1
    max_batches = cfg.max_steps - run.step if cfg.max_steps else 0
    iterations = planned_iterations(cfg, run.epoch + 1, epochs, batches, max_batches)
    seconds = iterations * seconds_per_iteration(run, cfg)
    finishes = (now + datetime.timedelta(seconds=seconds)).isoformat(timespec="seconds")
    line = format_eta(epochs, batches, seconds_per_iteration(run, cfg), now, max_batches, iterations)
    return line, {"seconds_per_batch": run.seconds_per_batch, "seconds": seconds, "finishes": finishes}


def planned_batches(epochs, batches, max_batches=0):
    """epochs x batches, capped by max_batches when positive (--max_steps)."""
    return min(epochs * batches, max_batches) if max_batches > 0 else epochs * batches


def planned_iterations(cfg, first_epoch, epochs, batches, max_batches=0):
    """The batch iterations of `epochs` epochs from first_epoch, `batches` each, capped by max_batches > 0
    (--max_steps counts batches): each batch counts its epoch's iterations (isd_schedule: ISD's n from
    --isd_start_epoch on, each costing about one batch)."""
    left, iterations = planned_batches(epochs, batches, max_batches), 0
    for epoch in range(first_epoch, first_epoch + epochs):
        done = min(batches, left)
        iterations += done * isd_schedule(cfg, PRESETS[cfg.preset], epoch)[0]
        left -= done
    return iterations


def format_duration(seconds):
    """Seconds -> `40 s`, `12 min` or `2 h 44 min`."""
    if seconds < 60:
        return f"{seconds:.0f} s"
    minutes = round(seconds / 60)
    return f"{minutes} min" if minutes < 60 else f"{minutes // 60} h {minutes % 60} min"


def format_eta(epochs, batches, seconds_per_batch, now, max_batches=0, iterations=None):
    """The time of `epochs` x `batches` batches (capped by max_batches > 0, --max_steps) from `now`, a datetime
    -> `40 epochs x 6 batches at 41 s/batch: about 2 h 44 min (finishes ~17:40)`; the day is named when the
    finish is not today. With `iterations` (planned_iterations: ISD's batches count n times) other than the
    batches, the time is that many iterations at seconds_per_batch each: `... x 6 batches, 360 iterations with
    ISD's, at 41 s/iteration: ...`."""
    count = planned_batches(epochs, batches, max_batches)
    iterations = count if iterations is None else iterations
    seconds = iterations * seconds_per_batch
    finish = now + datetime.timedelta(seconds=seconds)
    when = f"{finish:%H:%M}" if finish.date() == now.date() else f"{finish:%a %d %b %H:%M}"
    rate = f"{seconds_per_batch:.0f}" if seconds_per_batch >= 10 else f"{seconds_per_batch:.2g}"
    capped = f" (--max_steps: {count})" if count < epochs * batches else ""
    isd = f", {iterations} iterations with ISD's," if iterations != count else ""
    unit = "iteration" if isd else "batch"
    return (f"{epochs} epoch{'s' * (epochs != 1)} x {batches} batches{capped}{isd} at {rate} s/{unit}: about "
            f"{format_duration(seconds)} (finishes ~{when})")


class ProgressBar:
    """One status line per epoch: poses.progress_bar over the batches, the loss and, once estimated, the run's
    time left; plain lines every 10% when not a terminal."""
    WIDTH = 24

    def __init__(self, total, label, enabled=True):
        self.total, self.label, self.enabled = total, label, enabled
        self.start, self.last_tenth = time.time(), -1
        self.tty = sys.stderr.isatty()
        self.later_s = None  # seconds of the epochs after this one, when estimated: the run's time left is shown

    def update(self, done, loss):
        if not self.enabled:
            return
        bar = poses.progress_bar(done, self.total, self.start, "batches", self.WIDTH)
        line = f"{self.label} {bar}, loss {loss:.4f}"
        if self.later_s is not None:
            epoch_left = (time.time() - self.start) / done * (self.total - done)
            line += f", run ~{format_duration(epoch_left + self.later_s)} left"
        tenth = 10 * done // max(self.total, 1)
        if self.tty:
            sys.stderr.write("\r" + line)
        elif tenth != self.last_tenth:
            sys.stderr.write(line + "\n")
        self.last_tenth = tenth
        sys.stderr.flush()

    def close(self):
        if self.enabled and self.tty:
            sys.stderr.write("\n")


class JsonLog:
    """JSON-lines log: one record per optimiser step (every loss term) and per epoch (metrics). Records after
    `keep_until_epoch` are dropped first: all of a previous run's for a new run (-1), the tail of an
    interrupted epoch for --resume."""

    def __init__(self, path, keep_until_epoch):
        self.path = path
        if os.path.isfile(path):
            records = [r for r in read_log(path) if r["epoch"] <= keep_until_epoch]
            poses.atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in records))
        self.file = open(path, "ab", buffering=0)  # unbuffered: a failed write raises here, none is left for exit

    def write(self, **record):
        line = (json.dumps(record) + "\n").encode()
        with poses.no_space_is_an_error(self.path, lambda: len(line)):
            written = 0
            while written < len(line):  # a raw write may write part of what it was given
                written += self.file.write(line[written:])

    def close(self):
        self.file.close()


def read_log(path):
    """The records of a JSON-lines log. A torn last line (the process was killed while writing it) is dropped
    with a warning; a bad line before the last is an error naming the file and line."""
    with open(path) as f:
        lines = [(number, line) for number, line in enumerate(f, 1) if line.strip()]
    records = []
    for k, (number, line) in enumerate(lines):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if k < len(lines) - 1:
                raise poses.InputError(f"{path}:{number}: not a JSON record; delete the line to go on") from None
            warnings.warn(f"{path}:{number}: dropped a torn last record (the run was killed while writing it)")
    return records


def plot_losses(log_path, out_path):
    """Every logged loss term against the optimiser step."""
    steps = [r for r in read_log(log_path) if r["type"] == "step"]
    terms = [t for t in ("loss", "rec_t", "rec_r", "smooth", "isd") if t in steps[0]]  # a supervised run: loss alone
    fig = Figure(figsize=(4 * len(terms), 3))
    axes = fig.subplots(1, len(terms), squeeze=False)[0]
    for ax, term in zip(axes, terms):
        ax.plot([r["iteration"] for r in steps], [r[term] for r in steps], lw=0.8)
        ax.set_title(term)
        ax.set_xlabel("optimiser step")
    fig.tight_layout()
    save_figure(fig, out_path)


PLOT_DPI = 80  # the plots' resolution: 320 px per 4-inch panel


def save_figure(fig, out_path):
    """A figure as PNG, encoded in memory then written atomically (a full disk: poses.NoSpace with its size)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=PLOT_DPI)
    poses.atomic_write_bytes(out_path, buffer.getvalue())


def plot_depths(samples, out_path):
    """A few evaluation images above their predicted disparity and the GT's (1 / GT depth, white where GT is
    invalid), each in its own colour range: the shapes compare, not the scales."""
    fig = Figure(figsize=(3 * len(samples), 7.5))
    axes = fig.subplots(3, len(samples), squeeze=False)
    for k, (image, disp, gt) in enumerate(samples):
        axes[0, k].imshow(image.permute(1, 2, 0).numpy())
        axes[1, k].imshow(disp.numpy(), cmap="magma", vmax=np.percentile(disp.numpy(), PREVIEW_PERCENTILE))
        valid = gt > 0  # (H0,W0)
        gt_disp = np.where(valid, 1.0 / np.where(valid, gt, 1.0), np.nan)  # (H0,W0)
        axes[2, k].imshow(gt_disp, cmap="magma", vmax=np.nanpercentile(gt_disp, PREVIEW_PERCENTILE))
        for ax in axes[:, k]:
            ax.axis("off")
    axes[1, 0].set_title("predicted disparity", loc="left", fontsize=9)
    axes[2, 0].set_title("GT disparity (1 / depth)", loc="left", fontsize=9)
    fig.tight_layout()
    save_figure(fig, out_path)  # creates the folder


# ---------------------------------------------------------------------------
# Run management, 7: one command: your video -> frames -> COLMAP -> training -> depth video, point cloud
# ---------------------------------------------------------------------------

VIDEO_UNWRITABLE = "pass a --data_path on a writable disk (it receives the video's frames and coarse poses)"


def video_frames(cfg, root, stem):
    """Keyframes of --video into <root>/<stem>/, unless extracted there before -> the frame folder. Fewer
    frames than the run needs (frames_needed) is a one-line error with both counts."""
    frames_dir = os.path.join(root, stem)
    need, fix = frames_needed(cfg), more_frames_fix(cfg, root)
    with contextlib.closing(poses.lock_folder(root, wait=True, unwritable=VIDEO_UNWRITABLE)):  # one extraction
        extract_once(cfg, root, frames_dir, need, fix)
    return frames_dir


def extract_once(cfg, root, frames_dir, need, fix):
    """video_frames' work under the lock of the video's dataset root."""
    if os.path.isfile(os.path.join(frames_dir, data.FRAMES_TXT)):
        kept = len(data.read_frames_txt(os.path.join(frames_dir, data.FRAMES_TXT)))
        if kept < need:
            raise ConfigError(f"{frames_dir}: {kept} frames kept from {cfg.video}; need at least {need}: {fix}")
        print(f"frames: {frames_dir} (extracted before; delete {root} to extract again)", flush=True)
    else:
        keyframes, dest = data.extract_video(cfg.video, root, min_frames=need, fix=fix)
        print("frames: " + data.keyframes_report(cfg.video, keyframes, dest), flush=True)


def frames_needed(cfg):
    """Keyframes a --data video run needs: the fewest F whose training items (data.make_splits's frames, the
    validation ones excluded, with every --frame_ids neighbour among the F) fill one --batch_size batch."""
    frames = data.MIN_KEPT_FRAMES
    while len([f for _, f, _ in data.make_splits(["clip"], frames, test_scenes=0)["train"]
               if all(0 <= f + i < frames for i in cfg.frame_ids)]) < cfg.batch_size:
        frames += 1
    return frames


def more_frames_fix(cfg, root):
    """The fix of a clip with too few keyframes for the run."""
    return (f"one --batch_size {cfg.batch_size} batch needs them; use a longer video, a smaller --batch_size, "
            f"or delete {root} and keep more frames with `python data.py video --video {cfg.video} --out {root} "
            f"--min_motion PX` (or --every N), which this command then reuses")


def video_poses(cfg, root, stem, frames_dir):
    """Coarse poses of the frame folder with the focal estimated (cached in <root>/colmap/<stem>/, or
    <colmap_dir>/<stem>/); a sequence COLMAP cannot register is an error naming the video."""
    out_dir = poses.scene_output_dir(root, stem, cfg.colmap_dir)
    with contextlib.closing(poses.lock_folder(out_dir, wait=True, unwritable=VIDEO_UNWRITABLE)):  # poses.py's lock
        summary = poses.read_summary(out_dir)
        no_points = summary is not None and summary["registered"] and \
            not os.path.isfile(os.path.join(out_dir, poses.SPARSE_NAME))
        if no_points:  # cached before point clouds existed: COLMAP runs again, so that the poses and points agree
            print(f"coarse poses: {out_dir} holds no {poses.SPARSE_NAME} (COLMAP's points, for the point cloud): "
                  f"running COLMAP again", flush=True)
        if summary is None or no_points:
            options = poses.ColmapOptions(num_threads=os.cpu_count() or 1)
            try:
                _, summary = poses.folder_poses(frames_dir, out_dir, None, options)
            except poses.ColmapFailure as failure:
                summary = failure.summary
    if not summary["registered"]:
        raise poses.InputError(f"{cfg.video}: COLMAP could not register its frames ({summary['reason']}); "
                               f"nothing to train on")
    need = frames_needed(cfg)
    if summary["frames_registered"] < need:  # training_set drops the unregistered frames: too few for one batch
        raise ConfigError(f"{cfg.video}: COLMAP registered {summary['frames_registered']} of the "
                          f"{summary['frames']} kept frames ({os.path.join(out_dir, poses.SUMMARY_NAME)}); "
                          f"need at least {need}: {more_frames_fix(cfg, root)}")
    focal = summary["focal_estimate"]
    print(f"coarse poses: {os.path.join(out_dir, poses.POSES_NAME)}, {summary['frames_registered']}/"
          f"{summary['frames']} frames; focal {focal['focal']:.1f} px ({focal['source']}) in "
          f"{os.path.join(out_dir, poses.INTRINSICS_NAME)}", flush=True)
    warn_depths_out_of_range(cfg, root, stem, frames_dir)


def warn_depths_out_of_range(cfg, root, stem, frames_dir):
    """A warning naming the keyframes whose COLMAP points lie so far from the sequence's median depth that the one
    factor of `coarse_scales` asks training for a depth outside (min_depth, max_depth) there: the disparity head
    cannot give it, and a reconstruction whose scale changes along the path does this (benchmarks/README.md: two
    scales 8x apart after a fast pan, and the depth stuck at min_depth)."""
    factors = coarse_scales(dataclasses.replace(cfg, data_path=root), [stem])  # {} in COLMAP's raw units
    if not factors:
        return
    out_dir = poses.scene_output_dir(root, stem, cfg.colmap_dir)
    sparse = poses.read_sparse_depths(os.path.join(out_dir, poses.SPARSE_NAME))  # {name: (M,3) u v z}
    names = sorted(name for name in sparse if len(sparse[name]))
    asked = np.array([np.median(sparse[n][:, 2]) for n in names]) * factors[stem]  # (F,) metres
    outside = [n for n, depth in zip(names, asked) if not cfg.min_depth < depth < cfg.max_depth]
    if outside:
        warnings.warn(f"{os.path.join(out_dir, poses.POSES_NAME)}: {len(outside)} of {len(names)} keyframes ("
                      f"{outside[0]} .. {outside[-1]}) see COLMAP's points at a median depth that training's one "
                      f"scale for the video turns into {asked.min():.3g}-{asked.max():.3g} m, outside --min_depth "
                      f"{cfg.min_depth} .. --max_depth {cfg.max_depth}; their depth cannot be learned. A "
                      f"reconstruction whose scale changes along the path does this: check the camera path, or run "
                      f"COLMAP again (`python poses.py --data folder --data_path {frames_dir} --out {out_dir} "
                      f"--overwrite --mapper incremental`, then this command)")


def run_video(cfg):
    """--data video --video FILE: one dataset root per video, <data_path>/<stem>/ (frames in <stem>/, COLMAP in
    colmap/<stem>/), each step skipped when its output is there; then training on that root (as --data folder),
    the depth video of every frame of FILE and the point cloud of its keyframes (<log_dir>/<model_name>/cloud.ply,
    `run_cloud`) -> the depth video's path."""
    started = time.time()
    stem = os.path.splitext(os.path.basename(cfg.video))[0]
    root = os.path.join(cfg.data_path, stem)
    frames_dir = video_frames(cfg, root, stem)
    video_poses(cfg, root, stem, frames_dir)
    run_cfg = dataclasses.replace(cfg, data_path=root)
    train(run_cfg, started)
    run_dir = os.path.join(cfg.log_dir, cfg.model_name)
    weights = last_checkpoint(os.path.join(run_dir, "models"))
    print(f"model: {weights}", flush=True)
    out = cfg.out or os.path.join(run_dir, "depth")
    predict_cfg = dataclasses.replace(run_cfg, predict=cfg.video, load_weights_folder=weights, out=out)
    device = init_distributed(predict_cfg)[2]
    path = run_predict_video(predict_cfg, device)
    cloud, picture = run_cloud(predict_cfg, device, frames_dir, run_dir)
    print(f"depth video: {path}\ndepth PNGs: {os.path.join(out, stem + '_depth')}\npoint cloud: {cloud} (picture: "
          f"{picture})", flush=True)
    return path


@poses.one_line_warnings()  # warnings print as one line each
def main(argv=None):
    """Command-line entry: train (default), --eval_only or --predict; one-line errors with the fix."""
    try:
        cfg = parse_config(argv)
        if cfg.cloud and not (cfg.predict and os.path.isdir(cfg.predict)):
            raise ConfigError("--cloud fuses the frames of a --predict FOLDER that has COLMAP poses; --data video "
                              "writes <log_dir>/<model_name>/cloud.ply without it")
        if cfg.predict and is_video(cfg.predict):
            run_predict_video(cfg, init_distributed(cfg)[2])
        elif cfg.predict:
            run_predict(cfg, init_distributed(cfg)[2])
            if cfg.cloud:
                cloud, picture = run_cloud(cfg, init_distributed(cfg)[2], cfg.predict, cfg.out)
                print(f"point cloud: {cloud} (picture: {picture})", flush=True)
        elif cfg.eval_only:
            run_eval_only(cfg, init_distributed(cfg)[2])
        else:
            print_cpu_hint(cfg)
            if cfg.data == "video":
                run_video(cfg)
            else:
                train(cfg)
    except (ConfigError, FileNotFoundError, poses.InputError, gasmono.CheckpointError, NonFiniteLoss) as error:
        print(f"train.py: error: {one_line(error)}", file=sys.stderr)
        return 1
    except poses.NoSpace as error:  # training: the complete checkpoints are intact and --resume continues them
        resume = "" if cfg.predict or cfg.eval_only else " (with --resume: it continues from the last complete " \
                                                           "checkpoint)"
        print(f"train.py: error: {one_line(error)}{resume}", file=sys.stderr)
        return 1
    except OSError as error:  # any other writer (--out of --predict, --eval_only) on a read-only disk
        if error.errno != errno.EROFS:
            raise
        print(f"train.py: error: {error.filename} is on a read-only disk: write elsewhere (--out, --log_dir)",
              file=sys.stderr)
        return 1
    return 0


def one_line(error):
    """An error's message. Re-raised from a DataLoader worker, it embeds the worker's traceback: then only its
    last line, without the `module.ErrorType: ` in front."""
    lines = str(error).strip().splitlines()
    if len(lines) > 1 and ": " in lines[-1]:
        return lines[-1].split(": ", 1)[1]
    return str(error)


if __name__ == "__main__":
    sys.exit(main())
