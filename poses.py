"""Camera geometry and coarse poses for GasMono.

Implements, from the paper (Zhao et al., "GasMono", ICCV 2023):
  * Sec. 3.1, Eq. 1 -- the reprojection p_s ~ K [R_{t->s} D_t(p_t) K^-1 p_t + t_{t->s}]
    (`backproject`, `project`, `warp`);
  * Sec. 3.1 -- relative coarse pose E_{t->s} = E_s E_t^-1 (`relative_pose`);
  * Sec. 3.1.1, Eq. 2 -- translation rescaling t* = s t_cp + dt (`refine_translation`);
  * Sec. 3.1.2 -- the residual pose of Optim_R, T_r (x) T* (`compose_residual`);
  * pose-error metrics used to judge coarse poses against ground truth;
  * ours, beyond the paper -- depth maps of posed frames fused into one coloured point cloud in COLMAP's frame
    (`fuse_depths`: one scale per sequence from COLMAP's points, `sparse_depth_scale`, or one per keyframe smoothed
    along the path, `keyframe_depth_scales`, refined per pixel by a field fitted to the keyframe's points,
    `scale_field`; the multi-view depth check of COLMAP's stereo fusion,
    `consistent_views`; `depth_edge_mask`, `depth_to_world`, `voxel_thin`), written as binary PLY (`write_ply`,
    `read_ply`);
  * Sec. 3.1 and 4.1 -- COLMAP coarse poses for every training sequence (`run_colmap`, `run_dataset`):
    pycolmap with the intrinsics held fixed, sequential matching and the global mapper (GLOMAP),
    sequences COLMAP cannot register excluded and reported, the authors' `cpose/` layout, and the
    accuracy of coarse poses against ground truth (`evaluate_poses`); for a folder of frames also the
    triangulated points each frame sees (`folder_poses`, sparse_depths.npz);
  * for every writer of the project: atomic writes (`atomic_write`), a full disk as one error naming the file and
    the bytes it needed (`no_space_is_an_error`, `NoSpace`), and one process per folder (`lock_folder`: a run
    folder, a COLMAP sequence of the cache; a folder that cannot be written is one error, `NotWritable`);
  * for the command lines: warnings as one line each (`one_line_warnings`), COLMAP's own log lines in the
    cache's colmap.log instead of the console (`colmap_log`).

Command line (see `python poses.py --help`):
  python poses.py --data folder --data_path DIR --intrinsics FX FY CX CY --out OUT_DIR
  python poses.py --data nyu|synthetic --data_path ROOT [--colmap_dir DIR] [--workers N] [--evaluate]

Conventions: absolute poses are 4x4 cam_from_world matrices (COLMAP's convention,
x_cam = R x_world + t); intrinsics K, inv_K are (B,4,4) in pixels. All tensor
functions are pure, batched and device-agnostic.
"""
import argparse
import collections
import contextlib
import dataclasses
import errno
import itertools
import json
import math
import multiprocessing
import os
import re
import shutil
import sys
import tempfile
import time
import warnings
import weakref
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

SMALL_ANGLE = 1e-8  # below this |axis-angle| (rad^2) the Taylor series of Rodrigues is used
DEPTH_EPS = 1e-7  # Monodepth2: guards the perspective division in `project`
QUATERNION_NORM_RANGE = (0.5, 2.0)  # ours: a stored unit quaternion far outside this is corrupt, not rounding
FILE_MODE = 0o644  # written files: readable by all, as open() would make them under the usual umask
GRID_LIMIT = 2.0  # ours: |grid_sample coordinate| cap; with border padding any |x| > 1 samples the border alike


class InputError(ValueError):
    """An input file (image, split, pose, depth) is missing, unreadable or malformed; the message names the
    file and a fix that is safe to follow."""


# ---------------------------------------------------------------------------
# Rotations and rigid transforms
# ---------------------------------------------------------------------------

def skew(v):
    """Cross-product matrix [v]_x of v (...,3) -> (...,3,3)."""
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v.unbind(-1)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(v.shape[:-1] + (3, 3))


def axis_angle_to_matrix(aa):
    """Rodrigues: R = I + sin(th)/th [w]_x + (1-cos(th))/th^2 [w]_x^2, aa (...,3) -> (...,3,3)."""
    theta2 = (aa * aa).sum(-1, keepdim=True).unsqueeze(-1)  # (...,1,1)
    small = theta2 < SMALL_ANGLE
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)  # sin(th)/th
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_safe)  # (1-cos)/th^2
    W = skew(aa)  # (...,3,3)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand_as(W)
    return eye + a * W + b * (W @ W)


def matrix_to_axis_angle(R):
    """Inverse of Rodrigues, via the unit quaternion (stable near 0 and pi), R (...,3,3) -> (...,3)."""
    q = matrix_to_quaternion_torch(R)  # (...,4) w,x,y,z with w >= 0
    xyz = q[..., 1:]
    sin_half = xyz.norm(dim=-1, keepdim=True)  # (...,1)
    angle = 2 * torch.atan2(sin_half, q[..., :1])  # (...,1)
    scale = torch.where(sin_half > 1e-12, angle / sin_half.clamp_min(1e-12), torch.full_like(angle, 2.0))
    return xyz * scale


def matrix_to_quaternion_torch(R):
    """Rotation matrix (...,3,3) -> unit quaternion (...,4) (w,x,y,z), w >= 0 (Shepperd's method)."""
    m = R
    diag = torch.stack([m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)  # (...,3)
    trace = diag.sum(-1)
    # four candidate 4*q_i^2 values; use the largest for numerical stability
    q2 = torch.stack([1 + trace, 1 + 2 * diag[..., 0] - trace,
                      1 + 2 * diag[..., 1] - trace, 1 + 2 * diag[..., 2] - trace], -1)  # (...,4)
    best = q2.argmax(-1, keepdim=True)  # (...,1)
    s = q2.gather(-1, best).clamp_min(1e-12).sqrt() * 2  # (...,1) = 4 q_best
    r21, r12 = m[..., 2, 1], m[..., 1, 2]
    r02, r20 = m[..., 0, 2], m[..., 2, 0]
    r10, r01 = m[..., 1, 0], m[..., 0, 1]
    cands = torch.stack([
        torch.stack([s[..., 0] ** 2 / 4, r21 - r12, r02 - r20, r10 - r01], -1),
        torch.stack([r21 - r12, s[..., 0] ** 2 / 4, r01 + r10, r02 + r20], -1),
        torch.stack([r02 - r20, r01 + r10, s[..., 0] ** 2 / 4, r12 + r21], -1),
        torch.stack([r10 - r01, r02 + r20, r12 + r21, s[..., 0] ** 2 / 4], -1),
    ], -2)  # (...,4,4): row i is 4 q_i q
    q = cands.gather(-2, best.unsqueeze(-1).expand(best.shape[:-1] + (1, 4))).squeeze(-2) / s  # (...,4)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def rigid(R, t):
    """[R | t] as 4x4: R (N,3,3), t (N,3) -> (N,4,4)."""
    bottom = torch.zeros_like(R[:, :1, :])  # (N,1,3)
    top = torch.cat([R, t.unsqueeze(-1)], -1)  # (N,3,4)
    return torch.cat([top, torch.cat([bottom, torch.ones_like(bottom[..., :1])], -1)], -2)


def pose_from_axis_angle(axisangle, translation):
    """T = [R(axisangle) | translation], (B,3), (B,3) -> (B,4,4)."""
    return rigid(axis_angle_to_matrix(axisangle), translation)


def invert_pose(T):
    """[R | t]^-1 = [R^T | -R^T t], (...,4,4) -> (...,4,4)."""
    R_inv = T[..., :3, :3].transpose(-1, -2)  # (...,3,3)
    t_inv = -(R_inv @ T[..., :3, 3:])  # (...,3,1)
    bottom = T[..., 3:, :]  # (...,1,4), [0 0 0 1]
    return torch.cat([torch.cat([R_inv, t_inv], -1), bottom], -2)


def compose(A, B):
    """A (x) B: apply B first, then A. (...,4,4) x (...,4,4) -> (...,4,4)."""
    return A @ B


def perturb_rotations(table, degrees, seed):
    """Diagnostic noise: every cam_from_world pose E of a {name: (4,4) NumPy} table turned by its own rotation
    of `degrees` about a random axis, E' = [R_n | 0] E (the camera centre stays), drawn once from `seed` in
    the sorted names' order -> a new table. Relative poses E'_s E'_t^-1 then carry rotation errors of up to
    2 x degrees: the inaccurate coarse rotations that Optim_R (Sec. 3.1.2) exists to correct."""
    rng = np.random.default_rng(seed)
    noisy = {}
    for name in sorted(table):
        axis = rng.standard_normal(3)
        axis_angle = torch.from_numpy(axis / np.linalg.norm(axis) * math.radians(degrees))  # (3,)
        R_n = np.eye(4)
        R_n[:3, :3] = axis_angle_to_matrix(axis_angle[None])[0].numpy()  # (3,3)
        noisy[name] = R_n @ table[name]  # (4,4)
    return noisy


def camera_centres(E):
    """Camera centres c = -R^T t of cam_from_world poses, (N,4,4) NumPy -> (N,3) in world units."""
    E = np.asarray(E)
    return -np.einsum("nji,nj->ni", E[:, :3, :3], E[:, :3, 3])


def align_similarity(src, dst):
    """Umeyama (1991): the scale s, rotation R (3,3) and translation t (3,) minimising sum |dst - (s R src + t)|^2,
    src, dst (N,3) -> (s, R, t)."""
    mu_src, mu_dst = src.mean(0), dst.mean(0)
    a, b = src - mu_src, dst - mu_dst  # (N,3)
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))  # the cross-covariance (3,3)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U) * np.linalg.det(Vt))  # a rotation, not a reflection
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / (a ** 2).sum(1).mean()
    return s, R, mu_dst - s * R @ mu_src


def relative_pose(E_t, E_s):
    """E_{t->s} = E_s E_t^-1 (Sec. 3.1): maps target-camera points to source-camera points."""
    return compose(E_s, invert_pose(E_t))


def refine_translation(T_cp, scale, dt):
    """Eq. 2: t* = s * t_cp + dt, keeping R_cp.  T_cp (B,4,4), scale (B,1), dt (B,3) -> (B,4,4)."""
    t_star = scale * T_cp[:, :3, 3] + dt  # (B,3)
    top = torch.cat([T_cp[:, :3, :3], t_star.unsqueeze(-1)], -1)  # (B,3,4)
    return torch.cat([top, T_cp[:, 3:, :]], -2)  # (B,4,4)


def compose_residual(T_r, T_star):
    """Optim_R (Sec. 3.1.2): the residual pose T_r is applied after [R_cp | t*]: T = T_r T*."""
    return compose(T_r, T_star)


# ---------------------------------------------------------------------------
# Reprojection (Eq. 1)
# ---------------------------------------------------------------------------

def homogeneous_K(K):
    """Pinhole intrinsics (3,3) -> the (4,4) [[K, 0], [0, 1]] that `backproject`, `project` and `warp` take
    (float64 NumPy)."""
    K4 = np.eye(4)
    K4[:3, :3] = K
    return K4


def pixel_grid(height, width, dtype, device):
    """Homogeneous pixel coordinates (3,H*W): rows u, v, 1 (pixel centres at integers)."""
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype, device=device),
                          torch.arange(width, dtype=dtype, device=device), indexing="ij")  # (H,W)
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(height * width, dtype=dtype, device=device)])


def backproject(depth, inv_K):
    """X = D(p) K^-1 p for every pixel: depth (B,1,H,W), inv_K (B,4,4) -> points (B,4,H*W)."""
    B, _, H, W = depth.shape
    pix = pixel_grid(H, W, depth.dtype, depth.device)  # (3,H*W)
    rays = inv_K[:, :3, :3] @ pix  # (B,3,H*W)
    points = rays * depth.reshape(B, 1, H * W)  # (B,3,H*W)
    return torch.cat([points, torch.ones_like(points[:, :1])], 1)  # (B,4,H*W)


def project(points, K, T, height, width):
    """p_s ~ K T X, returned as a grid_sample grid: points (B,4,N), K, T (B,4,4) -> (B,H,W,2) in [-1,1]."""
    cam = (K @ T)[:, :3, :] @ points  # (B,3,N)
    pix = cam[:, :2] / (cam[:, 2:3] + DEPTH_EPS)  # (B,2,N)
    pix = pix.reshape(-1, 2, height, width).permute(0, 2, 3, 1)  # (B,H,W,2)
    size = torch.tensor([width - 1, height - 1], dtype=pix.dtype, device=pix.device)
    return pix / size * 2 - 1  # align_corners=True convention


def warp(img_s, depth_t, T_t_to_s, K, inv_K):
    """Eq. 1: sample the source image at p_s ~ K [R D_t(p_t) K^-1 p_t + t] -> target view (B,C,H,W).
    Pixels whose coordinates are not finite (a NaN depth or pose) come out NaN, so the loss shows them;
    grid_sample itself only sees finite coordinates capped at GRID_LIMIT (NaN there can crash its backward)."""
    _, _, H, W = depth_t.shape
    dtype = torch.promote_types(depth_t.dtype, torch.float32)  # under --precision bf16/fp16 the geometry is fp32
    with torch.autocast(depth_t.device.type, enabled=False):
        grid = project(backproject(depth_t.to(dtype), inv_K.to(dtype)), K.to(dtype), T_t_to_s.to(dtype), H, W)
    finite = torch.isfinite(grid).all(-1, keepdim=True)  # (B,H,W,1)
    safe = torch.where(finite, grid, 0.0).clamp(-GRID_LIMIT, GRID_LIMIT)  # (B,H,W,2)
    sampled = F.grid_sample(img_s, safe, mode="bilinear", padding_mode="border", align_corners=True)  # (B,C,H,W)
    return torch.where(finite.permute(0, 3, 1, 2), sampled, float("nan"))  # (B,C,H,W)


# ---------------------------------------------------------------------------
# Pose-error metrics
# ---------------------------------------------------------------------------

def rotation_error_deg(R_a, R_b):
    """Geodesic angle between rotations, atan2(sin, cos) of R_a^T R_b, (...,3,3) -> (...) degrees.
    (acos((trace - 1) / 2) alone cannot resolve angles below ~0.03 degrees in float32.)"""
    rel = R_a.transpose(-1, -2) @ R_b  # (...,3,3)
    cos = (rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2  # (...)
    axis = torch.stack([rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0],
                        rel[..., 1, 0] - rel[..., 0, 1]], -1)  # (...,3) = 2 sin(theta) * unit axis
    return torch.rad2deg(torch.atan2(axis.norm(dim=-1) / 2, cos))


def translation_direction_error_deg(t_a, t_b):
    """Angle between translation directions (scale-free), (...,3) -> (...) degrees."""
    cos = F.cosine_similarity(t_a, t_b, dim=-1).clamp(-1, 1)
    return torch.rad2deg(torch.acos(cos))


# ---------------------------------------------------------------------------
# Point clouds (ours, beyond the paper): depth maps fused into one cloud in COLMAP's frame
# ---------------------------------------------------------------------------
# Each frame's depth is brought into COLMAP's unit, by one scale for the whole sequence (`sparse_depth_scale`: the
# median ratio of COLMAP's triangulated points' depths to the depth map at their pixels) or by one per keyframe
# (`keyframe_depth_scales`: each frame's median ratio, then a running median along the camera path), and then per
# pixel by the ratios of the points near it (`scale_field`); its pixels near depth edges dropped
# (`depth_edge_mask`), and those whose point too few neighbouring keyframes see at the same depth
# (`consistent_views`, the check of COLMAP's stereo fusion); back-projected (`backproject`) and placed by the
# frame's cam_from_world pose (`camera_to_world`); the frames' points are then thinned to one per voxel
# (`voxel_thin`). `fuse_depths` does all of it; `write_ply` / `read_ply` store the result.

# ours: a pixel is dropped where its depth changes, to any of its 8 neighbours, faster than on a plane seen at 80
# degrees from its normal. On a plane at incidence theta the log depth changes by about tan(theta) / f per pixel
# (d = c / (n . K^-1 p); exact at the principal point), so the test is |log d(p) - log d(q)| > tan(theta) |p - q| / f.
# A flying pixel, blended between a near and a far surface, is such a steep "surface" along the viewing ray.
MAX_INCIDENCE_DEG = 80.0
# The multi-view check of COLMAP's stereo fusion (StereoFusionOptions): a pixel's point, projected into another
# view, agrees with it where that view's depth at the pixel it falls on (nearest) is within a relative tolerance of
# the point's depth there; the point is kept where enough other views agree. COLMAP's defaults, for multi-view
# stereo depth, are 4 other views (min_num_pixels = 5: the pixel and 4 others) within 1% (max_depth_error = 0.01).
# ours: 3 other views within 0.5%, chosen with the scale field (below) on benchmarks/cloud.py's validation rooms 5,
# 6, 8 and 9: once each keyframe's depth follows COLMAP's points, views of a wall agree within a fraction of a
# percent where the network is right, and the check drops where it is not. A stricter check trades completeness
# for accuracy; of 12 checks (3-6 views, 0.5-1.5%, 5-20 neighbours) this was among the most accurate (mean 3.5 cm
# against 4.4 cm at 1%) that kept 65% or more of every validation room's surface (67-83% against 73-86% at 1%).
MIN_CONSISTENT_VIEWS = 3
DEPTH_TOLERANCE = 0.005  # |d_j(q) - z_j| / z_j
# ours: the views checked are the keyframes nearest along the path, 10 on each side (COLMAP checks the 50 images
# sharing most sparse points, check_num_images = 50, of a photo collection; a clip's overlap is its neighbours)
CHECK_NEIGHBOURS = 10
# ours: a per-keyframe scale is the running median of the frames' own ratios over 3 keyframes (1 on each side, 2
# at the ends), the smallest window in which one frame with wrong COLMAP points is outvoted; a median keeps a step
# in scale where a mean would blur it. Whether the network's scale varies from frame to frame (then the frames' own
# ratios win) or COLMAP's points are too few per frame (then one scale does) is benchmarks/cloud.py's to measure.
SCALE_WINDOW = 3
# ours: a network predicts each frame alone, and its error varies over the image (a wall a few percent too near on
# one side, a box too far); COLMAP's points (hundreds per keyframe) measure it where they fall. `scale_field` takes
# the keyframe's scale to a field: at each pixel the Gaussian-weighted mean of the log ratios of the points near it,
# shrunk towards the keyframe's scale by SCALE_FIELD_PRIOR points' worth of weight, so that a pixel far from every
# point keeps the keyframe's scale. Sigma, a fraction of the map's width, and the prior were chosen on
# benchmarks/cloud.py's validation rooms 5 and 6 (sigma 1.5-4 px of the CPU setting's 96 px map, prior 0.5-2: 2 px
# and 0.5 were best in both rooms; at 3 views within 1%, accuracy 7.5 -> 3.3 cm and 6.3 -> 2.0 cm against a scale
# per keyframe alone, completeness 70 -> 82% and 69 -> 86%; on validation rooms 8 and 9, tried after, still the
# most accurate of sigma 1/48-1/24 x prior 0.5-8).
SCALE_FIELD_SIGMA = 1 / 48  # 2 px of a 96 px wide depth map
SCALE_FIELD_PRIOR = 0.5  # in points: the weight a point at the pixel itself has
OUTLIER_MADS = 3.0  # ours: a point whose log ratio is over 3 robust sigmas from its keyframe's median is left out
MAD_TO_SIGMA = 1.4826  # the median absolute deviation x this = a Gaussian's standard deviation
# ours: the voxel's side, as a fraction of the median depth of COLMAP's points: 1/77, one pixel there of the CPU
# setting's depth map (96 px wide, focal 0.8 x 96 = 76.8 px): 3.9 cm for a room seen from 3 m. At the paper's 320 px
# a pixel-sized voxel kept 9 million points of a 15 s clip and needed 2.8 GB; this one keeps the CPU setting's count.
VOXEL_FRACTION = 1 / 77
PLY_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
PLY_TYPES = {"<f4": "float", "|u1": "uchar"}  # NumPy dtype -> PLY property type (MeshLab, CloudCompare, Open3D)


class DepthView(NamedTuple):
    """One frame's input to `fuse_depths`, every array at the depth map's size."""
    rgb: np.ndarray  # (H,W,3) uint8 colours of the depth map's pixels
    depth: np.ndarray  # (H,W) depth in the depth source's own unit (0 or non-finite: no depth)
    K: np.ndarray  # (3,3) pinhole intrinsics in pixels (pixel centres at integers)
    E: np.ndarray  # (4,4) cam_from_world pose, COLMAP's frame and unit
    sparse: np.ndarray  # (M,3) COLMAP's points seen by the frame: pixel u, v at this size, depth z in COLMAP units


class Cloud(NamedTuple):
    """`fuse_depths`' result, in COLMAP's frame and unit, and what it kept."""
    points: np.ndarray  # (N,3) float32, one per occupied voxel
    colours: np.ndarray  # (N,3) uint8 RGB
    scale: float  # COLMAP units per unit of the depth maps, one for the sequence (`sparse_depth_scale`)
    scales: np.ndarray  # (F,) the scale each view's depth was multiplied by (all `scale`, or per keyframe)
    scale_window: int | None  # per keyframe: the keyframes of its running median (None: `scale` for all)
    scale_sigma: float | None  # per pixel: `scale_field`'s sigma, a fraction of the width (None: no field)
    field_range: tuple  # the field's 5th and 95th percentiles over all pixels, relative to the keyframe's scale
    sparse_points: int  # COLMAP observations that fixed the scale
    voxel: float  # voxel side, COLMAP units
    pixels: int  # depth pixels of all frames
    kept: int  # of them, those fused: kept by `depth_edge_mask` and by `consistent_views`
    edge_kept: int  # those `depth_edge_mask` alone keeps
    consistent_kept: int  # those the multi-view check alone keeps (all valid pixels when min_views is 0)
    min_views: int  # the multi-view check: at least this many other views agree (0: no check)
    tolerance: float  # ... within this relative depth difference
    neighbours: int  # ... of the views this many keyframes away or nearer along the path


def camera_to_world(points, E):
    """x_world = R^T (x_cam - t) of a cam_from_world pose E (4,4): points (N,3) -> (N,3), NumPy."""
    return (np.asarray(points) - E[:3, 3]) @ E[:3, :3]  # row vectors: (x - t)^T R = (R^T (x - t))^T


def depth_to_world(depth, K, E):
    """Every pixel's 3D point in the world: depth (H,W), K (3,3), cam_from_world E (4,4) -> (H*W,3) float64 in
    row-major pixel order (`backproject`, then `camera_to_world`)."""
    inv_K = torch.from_numpy(np.linalg.inv(homogeneous_K(K)))[None]  # (1,4,4)
    cam = backproject(torch.as_tensor(depth, dtype=torch.float64)[None, None], inv_K)  # (1,4,H*W)
    return camera_to_world(cam[0, :3].T.numpy(), E)  # (H*W,3)


def depth_edge_mask(depth, focal, max_incidence_deg=MAX_INCIDENCE_DEG):
    """Pixels away from depth edges: depth (H,W), focal length px -> (H,W) bool, False where the depth is not
    positive and finite, or changes to a neighbour with a depth faster than a plane seen at max_incidence_deg
    (MAX_INCIDENCE_DEG) would: the pixels on both sides of a depth edge and the flying pixels between them."""
    depth = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)  # (H,W)
    log_depth = np.log(np.where(valid, depth, 1.0))  # (H,W)
    limit = math.tan(math.radians(max_incidence_deg)) / focal  # log-depth change per pixel
    H, W = depth.shape
    padded, padded_valid = np.pad(log_depth, 1, mode="edge"), np.pad(valid, 1, mode="edge")  # (H+2,W+2)
    steep = np.zeros((H, W), bool)
    for dy, dx in itertools.product((-1, 0, 1), repeat=2):
        if dy or dx:
            neighbour = padded[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]  # (H,W)
            neighbour_valid = padded_valid[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
            steep |= neighbour_valid & (np.abs(neighbour - log_depth) > limit * math.hypot(dx, dy))
    return valid & ~steep


def depth_agrees(world, depth, K, E, tolerance):
    """COLMAP's depth check of points against one other view: world points (N,3), that view's depth (H,W), K (3,3)
    and cam_from_world E (4,4) -> (N,) bool, True where the point lies in front of the view, falls inside its image
    (nearest pixel q) and |depth(q) - z| <= tolerance z, z the point's depth in that view."""
    P = K @ E[:3]  # (3,4) world -> (u z, v z, z): K's last row is (0, 0, 1)
    pix = np.asarray(world) @ P[:, :3].T + P[:, 3]  # (N,3)
    z = pix[:, 2]  # (N,)
    H, W = depth.shape
    with np.errstate(divide="ignore", invalid="ignore"):  # a point in the camera's plane: out of the image
        u, v = np.rint(pix[:, 0] / z), np.rint(pix[:, 1] / z)  # (N,) nearest pixel
        inside = np.flatnonzero((z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H))  # (N',)
    seen = depth.reshape(-1)[v[inside].astype(np.int64) * W + u[inside].astype(np.int64)]  # (N',) its depth there
    agrees = np.zeros(len(z), bool)
    agrees[inside] = (seen > 0) & (np.abs(seen - z[inside]) <= tolerance * z[inside])
    return agrees


def consistent_views(depths, Ks, Es, index, neighbours, tolerance):
    """How many other views agree with each pixel of view `index` (`depth_agrees`): depths [(H,W)] in one unit
    (0 or non-finite: no depth), Ks [(3,3)], Es [(4,4)] cam_from_world, of a sequence in path order; the views
    checked are those at most `neighbours` positions away -> (H,W) int counts (0 where the pixel has no depth)."""
    depth = np.asarray(depths[index], dtype=np.float64)  # (H,W)
    valid = (np.isfinite(depth) & (depth > 0)).reshape(-1)  # (H*W,)
    world = depth_to_world(np.where(valid.reshape(depth.shape), depth, 0.0), Ks[index], Es[index])[valid]  # (P,3)
    counts = np.zeros(depth.size, np.int64)
    others = [j for j in range(max(0, index - neighbours), min(len(depths), index + neighbours + 1)) if j != index]
    for j in others:
        counts[valid] += depth_agrees(world, np.asarray(depths[j], dtype=np.float64), Ks[j], Es[j], tolerance)
    return counts.reshape(depth.shape)


def within_radius(queries, points, radius):
    """(N,) bool: a point of `points` (M,3) lies within `radius` of the query (N,3), exactly. The points are put in
    cubes of side `radius`; a query's candidates are the points of the 27 cubes around its own."""
    queries, points = np.asarray(queries, np.float64), np.asarray(points, np.float64)
    origin = np.minimum(queries.min(0), points.min(0)) - radius
    query_cells, point_cells = (np.floor((x - origin) / radius).astype(np.int64) for x in (queries, points))
    dims = np.maximum(query_cells.max(0), point_cells.max(0)) + 2  # (3,) with room for the +1 neighbours

    def key(cells):  # (N,3) -> (N,)
        return (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]

    order = np.argsort(key(point_cells), kind="stable")
    keys = key(point_cells)[order]  # (M,) sorted
    covered = np.zeros(len(queries), bool)
    for offset in itertools.product((-1, 0, 1), repeat=3):
        cell = key(query_cells + offset)  # (N,)
        start, end = np.searchsorted(keys, cell, "left"), np.searchsorted(keys, cell, "right")
        counts = end - start  # (N,) candidates of each query in this cube
        query = np.repeat(np.arange(len(queries)), counts)
        candidate = order[np.repeat(start - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())]
        close = ((queries[query] - points[candidate]) ** 2).sum(1) <= radius ** 2
        covered[query[close]] = True
    return covered


def voxel_thin(points, colours, size, weights=None):
    """One point per occupied cube of side `size` (cubes [k size, (k+1) size) on each axis): the weighted mean
    position and colour of its points. points (N,3), colours (N,3), weights (N,) (default: 1 each) -> (M,3)
    float64 points, (M,3) float64 colours, (M,) weights (the sums). A voxel's mean lies inside it, so thinning
    thinned clouds again, with their weights, gives the mean of all their points."""
    points = np.asarray(points, dtype=np.float64)
    weights = np.ones(len(points)) if weights is None else np.asarray(weights, dtype=np.float64)
    if not len(points):
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
    cells = np.floor(points / size).astype(np.int64)  # (N,3)
    cells -= cells.min(0)
    dims = cells.max(0) + 1  # (3,)
    if np.prod(dims.astype(np.float64)) >= 2.0 ** 62:
        raise ValueError(f"voxel_thin: {dims} voxels of side {size:g} overflow the voxel keys; give a larger size")
    keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]  # (N,)
    _, voxel = np.unique(keys, return_inverse=True)  # (N,) voxel of each point
    total = np.bincount(voxel, weights)  # (M,)

    def mean(values):  # (N,3) -> (M,3) weighted mean per voxel
        return np.stack([np.bincount(voxel, weights * values[:, k]) for k in range(3)], 1) / total[:, None]

    return mean(points), mean(np.asarray(colours, dtype=np.float64)), total


def observed_ratios(depth, uvz):
    """z / depth at the nearest pixel of each COLMAP observation: depth (H,W), uvz (M,3) u v z in its pixels ->
    (rows, columns, ratios), each (M',), of the observations inside the map, on a pixel with depth, with z > 0."""
    H, W = depth.shape
    u, v = np.round(uvz[:, 0]).astype(np.int64), np.round(uvz[:, 1]).astype(np.int64)  # (M,)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (uvz[:, 2] > 0)
    d = depth[v[inside], u[inside]]  # (M',)
    usable = np.isfinite(d) & (d > 0)
    return v[inside][usable], u[inside][usable], uvz[inside, 2][usable] / d[usable]


def sparse_depth_scale(depths, sparse):
    """One scale for a sequence: the median over every COLMAP observation of z / depth at its pixel (nearest
    pixel). depths: [(H,W)], sparse: [(M,3) u v z] in those depth maps' pixels -> (scale, observations used).
    COLMAP units per unit of the depth maps; observations outside a map or on a pixel without depth are left out."""
    ratios = [observed_ratios(depth, uvz)[2] for depth, uvz in zip(depths, sparse)]
    ratios = np.concatenate(ratios) if ratios else np.zeros(0)
    if not len(ratios):
        raise InputError("no COLMAP point falls on a pixel with depth: the depth maps and the sparse points do not "
                         "belong together (check that COLMAP ran on these frames)")
    return float(np.median(ratios)), len(ratios)


def keyframe_depth_scales(depths, sparse, window=SCALE_WINDOW):
    """One scale per keyframe, smoothed along the path: each frame's median z / depth of its COLMAP observations
    (`observed_ratios`), then the median of those over the `window` frames centred on it (fewer at the ends; frames
    without an observation left out). depths [(H,W)], sparse [(M,3)] in path order -> ((F,) scales, observations
    used)."""
    ratios = [observed_ratios(depth, uvz)[2] for depth, uvz in zip(depths, sparse)]
    per_frame = np.array([np.median(r) if len(r) else np.nan for r in ratios])  # (F,)
    half = window // 2
    windows = [per_frame[max(0, i - half):i + half + 1] for i in range(len(per_frame))]
    scales = np.array([np.median(w[np.isfinite(w)]) if np.isfinite(w).any() else np.nan for w in windows])  # (F,)
    if not np.isfinite(scales).all():
        frames = np.flatnonzero(~np.isfinite(scales)).tolist()
        raise InputError(f"keyframes {frames} (in path order) have no scale: no COLMAP point of theirs or of the "
                         f"{half} keyframes on each side falls on a pixel with depth; fuse with one scale for the "
                         f"sequence (scale_window=None), or a larger scale_window")
    return scales, sum(len(r) for r in ratios)


def gaussian_weights(n, sigma):
    """(n,n) exp(-(i - j)^2 / (2 sigma^2)): the weight a point at index j has at index i along one image axis."""
    i = np.arange(n, dtype=np.float64)
    return np.exp(-(i[:, None] - i[None, :]) ** 2 / (2 * sigma ** 2))


def scale_field(depth, uvz, scale, sigma_px, prior=SCALE_FIELD_PRIOR, outlier_mads=OUTLIER_MADS):
    """A keyframe's scale per pixel, from its COLMAP observations (`observed_ratios`): depth (H,W), uvz (M,3) u v z,
    the keyframe's scale -> (H,W) factors. With r_i = log(z_i / d(p_i)) and w_i(p) = exp(-|p - p_i|^2 / (2 sigma^2)):
        log s(p) = log scale + sum_i w_i(p) (r_i - log scale) / (sum_i w_i(p) + prior)
    (a separable Gaussian, `gaussian_weights`); observations over outlier_mads robust sigmas from the frame's median
    log ratio are left out. Far from every observation s(p) -> scale; a dense patch of them -> their mean there."""
    H, W = depth.shape
    rows, cols, ratios = observed_ratios(depth, uvz)  # (M',)
    if not len(ratios):
        return np.full((H, W), float(scale))
    logs = np.log(ratios)
    centre = np.median(logs)
    inlier = np.abs(logs - centre) <= outlier_mads * MAD_TO_SIGMA * np.median(np.abs(logs - centre))
    sums, counts = np.zeros((H, W)), np.zeros((H, W))
    np.add.at(sums, (rows[inlier], cols[inlier]), logs[inlier] - math.log(scale))
    np.add.at(counts, (rows[inlier], cols[inlier]), 1.0)
    along_v, along_u = gaussian_weights(H, sigma_px), gaussian_weights(W, sigma_px)  # (H,H), (W,W)
    offset = (along_v @ sums @ along_u) / (along_v @ counts @ along_u + prior)  # (H,W) log(s(p) / scale)
    return scale * np.exp(offset)


def fuse_depths(views, voxel_fraction=VOXEL_FRACTION, max_incidence_deg=MAX_INCIDENCE_DEG,
                min_views=MIN_CONSISTENT_VIEWS, tolerance=DEPTH_TOLERANCE, neighbours=CHECK_NEIGHBOURS,
                scale_window=SCALE_WINDOW, scale_sigma=SCALE_FIELD_SIGMA):
    """Depth maps of one sequence, in path order -> one Cloud in COLMAP's frame and unit: the depths times a scale
    per keyframe smoothed over `scale_window` keyframes (`keyframe_depth_scales`; None: one scale for the sequence,
    `sparse_depth_scale`), taken per pixel to a field fitted to the keyframe's COLMAP points (`scale_field`, sigma
    scale_sigma x the map's width; None: no field); pixels near depth edges dropped (`depth_edge_mask`;
    max_incidence_deg 90: none), and pixels whose point fewer than min_views of the views at most `neighbours`
    keyframes away see within `tolerance` of their depth (`consistent_views`; min_views 0: none); back-projected
    and placed by each view's pose (`depth_to_world`), thinned to voxels of voxel_fraction x the median COLMAP
    point depth (`voxel_thin`: each view first, then all of them, so memory holds one view's points at a time)."""
    if not views:
        raise InputError("no frame to fuse: none has a COLMAP pose")
    scale, used = sparse_depth_scale([v.depth for v in views], [v.sparse for v in views])
    scales = (np.full(len(views), scale) if scale_window is None else
              keyframe_depth_scales([v.depth for v in views], [v.sparse for v in views], scale_window)[0])  # (F,)
    depths = [np.asarray(v.depth, dtype=np.float64) for v in views]  # [(H,W)]
    fields = [np.full(d.shape, s) if scale_sigma is None else scale_field(d, v.sparse, s, scale_sigma * d.shape[1])
              for v, d, s in zip(views, depths, scales)]  # [(H,W)] COLMAP units per unit of the depth maps
    field_range = tuple(np.percentile(np.concatenate([(f / s).ravel() for f, s in zip(fields, scales)]), [5, 95]))
    depths = [d * f for d, f in zip(depths, fields)]  # [(H,W)] COLMAP units
    voxel = voxel_fraction * float(np.median(np.concatenate([v.sparse[:, 2] for v in views])))
    Ks, Es = [v.K for v in views], [v.E for v in views]
    parts, pixels, kept, edge_kept, consistent_kept = [], 0, 0, 0, 0
    for index, (view, depth) in enumerate(zip(views, depths)):
        edge = depth_edge_mask(depth, view.K[0, 0], max_incidence_deg)  # (H,W)
        agree = (consistent_views(depths, Ks, Es, index, neighbours, tolerance) >= min_views if min_views else
                 np.isfinite(depth) & (depth > 0))  # (H,W)
        mask = (edge & agree).reshape(-1)  # (H*W,)
        points = depth_to_world(np.where(mask.reshape(depth.shape), depth, 0.0), view.K, view.E)[mask]  # (P,3)
        parts.append(voxel_thin(points, view.rgb.reshape(-1, 3)[mask], voxel))
        pixels, kept = pixels + mask.size, kept + int(mask.sum())
        edge_kept, consistent_kept = edge_kept + int(edge.sum()), consistent_kept + int(agree.sum())
    if not kept:
        raise InputError(f"no pixel of the {len(views)} frames is seen by {min_views} of its neighbouring frames "
                         f"within {100 * tolerance:g}% of its depth (a sequence needs {min_views + 1} frames or more "
                         f"that overlap); fuse with a smaller min_views (0: no multi-view check)")
    points, colours, weights = (np.concatenate(arrays) for arrays in zip(*parts))
    points, colours, _ = voxel_thin(points, colours, voxel, weights)
    return Cloud(points.astype(np.float32), np.clip(np.round(colours), 0, 255).astype(np.uint8), scale, scales,
                 scale_window, scale_sigma, field_range, used, voxel, pixels, kept, edge_kept, consistent_kept,
                 min_views, tolerance, neighbours)


def ply_bytes(points, colours, comments=()):
    """A binary little-endian PLY of coloured vertices: points (N,3), colours (N,3) uint8 -> bytes (x y z float,
    red green blue uchar: the layout MeshLab, CloudCompare and Open3D read)."""
    vertices = np.empty(len(points), PLY_VERTEX)
    for k, axis in enumerate("xyz"):
        vertices[axis] = points[:, k]
    for k, channel in enumerate(("red", "green", "blue")):
        vertices[channel] = colours[:, k]
    header = (["ply", "format binary_little_endian 1.0"] + [f"comment {c}" for c in comments]
              + [f"element vertex {len(points)}"] + ply_property_lines() + ["end_header"])
    return ("\n".join(header) + "\n").encode("ascii") + vertices.tobytes()


def write_ply(path, points, colours, comments=()):
    """`ply_bytes` written atomically to `path`."""
    atomic_write_bytes(path, ply_bytes(points, colours, comments))


def ply_property_lines():
    """The property lines of `ply_bytes`' header, one per field of PLY_VERTEX."""
    return [f"property {PLY_TYPES[PLY_VERTEX[name].str]} {name}" for name in PLY_VERTEX.names]


def read_ply(path):
    """A PLY written by `write_ply` -> (points (N,3) float32, colours (N,3) uint8). Another layout, or a file cut
    off before its last vertex, is an error naming the file."""
    with open(path, "rb") as f:
        raw = f.read()
    end = raw.find(b"end_header\n")
    lines = [line for line in raw[:max(end, 0)].decode("ascii", "replace").splitlines()
             if not line.startswith("comment ")]
    count = re.fullmatch(r"element vertex (\d+)", lines[2]) if len(lines) > 2 else None
    if end < 0 or count is None or lines != ["ply", "format binary_little_endian 1.0", lines[2]] + ply_property_lines():
        raise InputError(f"{path}: not a PLY of the layout write_ply writes (binary little-endian x y z float, red "
                         f"green blue uchar vertices); open it in MeshLab or CloudCompare instead")
    offset, count = end + len(b"end_header\n"), int(count.group(1))
    if len(raw) - offset < count * PLY_VERTEX.itemsize:
        raise InputError(f"{path}: cut off ({len(raw) - offset} bytes of vertices, {count} need "
                         f"{count * PLY_VERTEX.itemsize}); write it again")
    vertices = np.frombuffer(raw, PLY_VERTEX, count, offset)  # (N,)
    return (np.stack([vertices[axis] for axis in "xyz"], 1),  # (N,3)
            np.stack([vertices[channel] for channel in ("red", "green", "blue")], 1))  # (N,3)


# ---------------------------------------------------------------------------
# Pose files: `<image name> qw qx qy qz tx ty tz` per line (COLMAP's images.txt order)
# ---------------------------------------------------------------------------

def quaternion_to_matrix(q):
    """Unit quaternion (qw,qx,qy,qz) -> (3,3) rotation, NumPy."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def matrix_to_quaternion(R):
    """(3,3) rotation -> unit quaternion (qw,qx,qy,qz) with qw >= 0, NumPy."""
    q = matrix_to_quaternion_torch(torch.as_tensor(np.asarray(R, dtype=np.float64)))
    return q.numpy()


def atomic_write(path, write, mode="w", needed=None):
    """Call write(f) on a temporary file in `path`'s folder, then os.replace it onto `path`: readers see the
    old file or the whole new one, never part of it (a killed write leaves a .tmp_* file, not a torn one). A full
    disk is `NoSpace` naming `path` (`needed`: the bytes, where the caller knows them), the temporary file removed."""
    folder = os.path.dirname(os.path.abspath(path))
    with no_space_is_an_error(path, needed):
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp_", suffix=os.path.basename(path))
        try:
            with os.fdopen(fd, mode) as f:
                write(f)
            os.chmod(tmp, FILE_MODE)  # mkstemp creates 0600 files
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise


def atomic_write_text(path, text):
    atomic_write(path, lambda f: f.write(text), needed=lambda: len(text.encode()))


def atomic_write_bytes(path, raw):
    atomic_write(path, lambda f: f.write(raw), mode="wb", needed=lambda: len(raw))


# --- a full disk: one error naming the file, for every writer ---

TORCH_SHORT_WRITE = "unexpected pos"  # torch.save's zip writer (inline_container.cc) when a write came up short:
# how it reports a full disk (measured on a full tmpfs: "[enforce fail at inline_container.cc:672] . unexpected pos")


class NoSpace(RuntimeError):
    """A write failed because its disk is full; the message names the file, the bytes it needed (where known)
    and the bytes free."""


def format_bytes(count):
    """`12.3 MB`, `512 B`: decimal units, as df -H and file managers show them."""
    for unit in ("B", "kB", "MB", "GB"):
        if count < 1000 or unit == "GB":
            return f"{count:.0f} {unit}" if unit == "B" else f"{count:.1f} {unit}"
        count /= 1000


def free_bytes(path):
    """Free bytes on the disk of `path` (of its nearest existing folder)."""
    folder = os.path.dirname(os.path.abspath(path))
    while not os.path.isdir(folder):
        folder = os.path.dirname(folder)
    return shutil.disk_usage(folder).free


def no_space_message(path, needed=None):
    """`PATH: no space left on device (the write needs 12.3 MB, 0 B free); free space ...`; needed() -> bytes,
    or None where the writer cannot tell."""
    size = needed() if needed is not None else None
    need = f"the write needs {format_bytes(size)}" if size is not None else "how much the write needs is unknown"
    return f"{path}: no space left on device ({need}, {format_bytes(free_bytes(path))} free); free space on that " \
           f"disk, or write elsewhere, and rerun"


@contextlib.contextmanager
def no_space_is_an_error(path, needed=None):
    """Turn a write in the block that failed for lack of space (OSError ENOSPC, or torch.save's short write) into
    NoSpace naming `path`; every other error passes unchanged. needed() gives the bytes, where known."""
    try:
        yield
    except OSError as error:
        if error.errno != errno.ENOSPC:
            raise
        raise NoSpace(no_space_message(path, needed)) from None
    except RuntimeError as error:
        if isinstance(error, NoSpace) or TORCH_SHORT_WRITE not in str(error):
            raise
        raise NoSpace(no_space_message(path, needed)) from None


class ByteCounter:
    """A write-only file that only counts the bytes written to it (torch.save's size without a copy on disk)."""

    def __init__(self):
        self.count = 0

    def write(self, raw):
        self.count += len(raw)
        return len(raw)

    def flush(self):
        pass


def torch_bytes(obj):
    """How many bytes torch.save(obj) writes."""
    counter = ByteCounter()
    torch.save(obj, counter)
    return counter.count


# --- the command lines' warnings ---

def warning_line(message, category, filename, lineno, line=None):
    """warnings.formatwarning of the command lines (train.py, poses.py): `warning: MESSAGE`, one line, without
    Python's source path and code line (the notebooks replace formatwarning the same way)."""
    return f"warning: {message}\n"


@contextlib.contextmanager
def one_line_warnings():
    """Warnings printed as `warning_line` while the block runs; as a decorator, while the function runs (a
    command's `main`)."""
    saved, warnings.formatwarning = warnings.formatwarning, warning_line
    try:
        yield
    finally:
        warnings.formatwarning = saved


# --- one process per folder: an OS lock on <folder>/.lock ---

LOCK_NAME = ".lock"  # ours: <folder>/.lock, held with fcntl.flock (the OS drops it when its process dies, even
# by SIGKILL, so a lock left by a dead process never blocks) and holding the holder's PID for the error message


class FolderInUse(InputError):
    """Another live process holds the folder's lock."""


HELD_LOCKS = weakref.WeakSet()  # the lock files this process opened; a forked child closes its copies (below)


def close_inherited_locks():
    """In a forked child (a DataLoader worker): close the copies of the parent's lock files, so that the lock
    ends with the parent (measured: a loader worker kept it 4-5 s after the parent was killed, until it exited)."""
    for lock_file in list(HELD_LOCKS):
        lock_file.close()


os.register_at_fork(after_in_child=close_inherited_locks)


def lock_holder(lock_file):
    """The PID written in a lock file, as text (the holder writes it right after taking the lock)."""
    lock_file.seek(0)
    pid = lock_file.read().strip()
    return f"process {pid}" if pid else "a process that has just started"


UNWRITABLE = (errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOTDIR)  # a read-only disk, no permission, a file
# where a folder of the path should be: what os.makedirs and open raise for a folder nobody can write here


class NotWritable(InputError):
    """A folder that cannot be created or written (read-only disk, no permission)."""


def lock_folder(folder, wait=False, elsewhere="write elsewhere (another --model_name or --log_dir)",
                unwritable="pass a --log_dir on a writable disk"):
    """Take the exclusive lock of `folder` (created when missing) -> the open lock file: the lock lasts until it
    is closed or the process ends. Held by another process: FolderInUse naming the folder, the holder and the
    fix `elsewhere`, or with `wait`, a line saying so and a wait for it. A folder that cannot be created or
    written: NotWritable naming it, the reason and the fix `unwritable`."""
    import fcntl  # POSIX only, imported here: the geometry and the pose files copy out to any platform
    try:
        os.makedirs(folder, exist_ok=True)
        lock_file = open(os.path.join(folder, LOCK_NAME), "a+")
    except OSError as error:
        if error.errno not in UNWRITABLE:
            raise
        raise NotWritable(f"{folder} cannot be written ({os.strerror(error.errno).lower()}): {unwritable}") \
            from None
    HELD_LOCKS.add(lock_file)
    try:
        fcntl.flock(lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = lock_holder(lock_file)
        if not wait:
            lock_file.close()
            raise FolderInUse(f"{folder} is in use by {holder} (a run there is still going); wait for it to end, "
                              f"or {elsewhere}") from None
        print(f"{folder} is in use by {holder}: waiting for it", file=sys.stderr, flush=True)
        fcntl.flock(lock_file, fcntl.LOCK_EX)
    lock_file.seek(0)
    lock_file.truncate()
    lock_file.write(f"{os.getpid()}\n")
    lock_file.flush()
    return lock_file


def write_poses_txt(path, poses):
    """Save {image name: 4x4 cam_from_world} as `name qw qx qy qz tx ty tz` lines, atomically."""
    lines = ["# image_name qw qx qy qz tx ty tz  (cam_from_world: x_cam = R x_world + t)"]
    for name in sorted(poses):
        T = np.asarray(poses[name], dtype=np.float64)
        q = matrix_to_quaternion(T[:3, :3])
        values = " ".join(f"{v:.10g}" for v in (*q, *T[:3, 3]))
        lines.append(f"{name} {values}")
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_poses_txt(path):
    """Load a poses.txt written by `write_poses_txt` -> {image name: (4,4) float64 cam_from_world}.
    Every line is checked: 8 fields, finite numbers, a quaternion of non-zero norm (then normalised)."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"pose file {path} does not exist; run `python poses.py` to create it")
    poses = {}
    with open(path) as f:
        for number, line in enumerate(f, 1):
            if not line.strip() or line.startswith("#"):
                continue
            fields = line.split()
            if len(fields) != 8:
                raise InputError(f"{path}:{number}: expected `name qw qx qy qz tx ty tz`, got {line.strip()!r}")
            try:
                values = np.array([float(v) for v in fields[1:]])  # (7,) qw qx qy qz tx ty tz
            except ValueError:
                values = np.array([np.nan])
            q_norm = np.linalg.norm(values[:4])
            if not np.isfinite(values).all() or not QUATERNION_NORM_RANGE[0] < q_norm < QUATERNION_NORM_RANGE[1]:
                raise InputError(f"{path}:{number}: not a pose (finite numbers and a unit quaternion needed), got "
                                 f"{line.strip()!r}; delete the file's summary.json to recompute it with poses.py")
            T = np.eye(4)
            T[:3, :3] = quaternion_to_matrix(values[:4])  # normalises
            T[:3, 3] = values[4:]
            poses[fields[0]] = T
    return poses


# ---------------------------------------------------------------------------
# COLMAP coarse poses (Sec. 3.1)
# ---------------------------------------------------------------------------
# Sec. 3.1 runs COLMAP on every training sequence to get absolute poses E_i^CP, from which the coarse relative
# poses E_{t->s}^CP = E_s^CP (E_t^CP)^-1 follow; Sec. 4.1 leaves out the NYUv2 sequences COLMAP fails on.
# Files of one sequence (a dataset's sequences go to <root>/colmap/<scene>/):
#   poses.txt     `write_poses_txt`: a `#` header, then one line `<image name> qw qx qy qz tx ty tz` per registered
#                 frame (names as `000000.jpg`), cam_from_world (x_cam = R x_world + t), COLMAP's unit quaternion
#                 order; in COLMAP's arbitrary per-sequence scale. Only registered sequences have one.
#   summary.json  registered (bool), frames, frames_registered, mapper, seconds, mean_reprojection_error (px),
#                 intrinsics, colmap version, options, scene, attempts (seed and outcome of each try; a failed
#                 sequence is retried once with the next seed); and `reason` when registered is false.
# summary.json is written last (both atomically): a sequence without it counts as not done and is redone.

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png")  # contract: the frames are the image files directly in a scene folder
COLMAP_DIR = "colmap"  # contract: <root>/colmap/<scene>/poses.txt + summary.json
POSES_NAME = "poses.txt"
SUMMARY_NAME = "summary.json"
WORKDIR_NAME = "colmap_work"  # COLMAP database + sparse model, removed after the run unless keep_workdir
MIN_FRAMES = 3  # frame ids -1, 0, +1 need three frames (also GLOMAP's default min_model_size)
MIN_REGISTERED_FRACTION = 0.7  # ours: a sequence with fewer registered frames is excluded (paper Sec. 4.1)
MIN_FRAME_POINTS = 50  # measured: frames seeing fewer triangulated points had rotation errors up to 40 deg
NYU_INTRINSICS = (0.81, 1.08, 0.51, 0.53)  # authors' release: fx/W, fy/H, cx/W, cy/H of the raw NYUv2 frames
MAPPERS = ("global", "incremental")  # GLOMAP (pycolmap.global_mapping) or COLMAP's incremental mapper
COLMAP_SEED = 0  # fixed seed of COLMAP's RANSAC and mappers (multi-threaded reruns can still differ slightly)
COLMAP_ATTEMPTS = 2  # ours: a failed sequence is retried once with the next seed (one scene failed 2 of 6 reruns)
COLMAP_PIXEL_OFFSET = 0.5  # COLMAP puts the top-left pixel's centre at (0.5, 0.5); our K (pixel_grid) at (0, 0)
GLOG_WARNING = 1  # glog minloglevel: 0 info, 1 warning, 2 error
COLMAP_LOG_NAME = "colmap.log"  # ours: <root>/colmap/<scene>/colmap.log, COLMAP's own log lines of the sequence's
# last computation, kept off the console (the summary's reason says the same in words)
AUTHORS_FRAME_IDS = (-1, 1)  # authors' cpose/<scene>/<frame:04d>.npy holds E_{t->t-1}, E_{t->t+1}


@dataclasses.dataclass
class ColmapOptions:
    """Settings of a COLMAP run on one sequence; the defaults were measured on synthetic rooms
    (benchmarks/README.md, COLMAP coarse poses)."""
    mapper: str = "global"  # measured (benchmarks/README.md): max relative rotation error 0.21 deg, incremental 1.9 deg
    max_features: int = 4096  # SIFT features per frame: caps matching time on 640x480 frames (COLMAP: 8192)
    peak_threshold: float = 0.001  # SIFT contrast threshold; COLMAP's 0.0067 finds almost nothing on dim indoor walls
    overlap: int = 10  # sequential matching of frame i with i+1..i+10 (quadratic_overlap off)
    num_threads: int = 2  # COLMAP threads per sequence; --workers runs sequences in parallel processes
    min_registered_fraction: float = MIN_REGISTERED_FRACTION
    min_frame_points: int = MIN_FRAME_POINTS  # a frame counts as registered only if it sees this many 3D points
    seed: int = COLMAP_SEED  # RANSAC and mapper seed; a retry of a failed sequence uses seed + 1
    keep_workdir: bool = False  # keep COLMAP's database and sparse model for inspection


class ColmapFailure(RuntimeError):
    """COLMAP could not register a sequence; `summary` is its excluded-sequence record (registered: false)."""

    def __init__(self, summary):
        super().__init__(f"{summary['image_dir']}: {summary['reason']}")
        self.summary = summary


@contextlib.contextmanager
def redirected_fd(fd, target):
    """File descriptor `fd` pointed at the open file `target` while the block runs: what C++ code writes there
    (glog, COLMAP's logger, writes to fd 2) bypasses sys.stderr, so only the descriptor can move it."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(fd)
    os.dup2(target.fileno(), fd)
    try:
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, fd)
        os.close(saved)


@contextlib.contextmanager
def colmap_log(out_dir):
    """COLMAP's log lines (and anything else written to stderr) into out_dir/colmap.log, not the console, while
    the block runs."""
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, COLMAP_LOG_NAME), "w") as log, redirected_fd(2, log):
        yield


def import_pycolmap():
    """pycolmap, imported on first use: the geometry above needs torch alone, so it copies out without COLMAP."""
    try:
        import pycolmap
    except ImportError as error:
        raise ImportError("the COLMAP functions of poses.py need pycolmap: pip install pycolmap==4.2.1") from error
    return pycolmap


def list_frames(folder):
    """Sorted names of a sequence's frames: the jpg/png files directly in `folder` (not in sub-folders)."""
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"sequence folder {folder} does not exist; pass the folder that holds the frames")
    return sorted(name for name in os.listdir(folder)
                  if name.lower().endswith(IMAGE_EXTENSIONS) and os.path.isfile(os.path.join(folder, name)))


def read_intrinsics_txt(path):
    """Read `fx fy cx cy` in pixels (a synthetic scene's intrinsics.txt) -> tuple of 4 floats."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"intrinsics file {path} does not exist; write one line `fx fy cx cy` in pixels")
    with open(path) as f:
        values = f.read().split()
    if len(values) != 4:
        raise InputError(f"{path}: expected one line `fx fy cx cy` in pixels, got {' '.join(values)!r}")
    return tuple(float(v) for v in values)


def nyu_intrinsics(width, height):
    """NYUv2 intrinsics (fx, fy, cx, cy) in pixels for frames of width x height (authors' normalised K)."""
    fx, fy, cx, cy = NYU_INTRINSICS
    return fx * width, fy * height, cx * width, cy * height


def image_size(path):
    """(width, height) of an image file, read with COLMAP's own reader."""
    pycolmap = import_pycolmap()
    bitmap = pycolmap.Bitmap.read(path, False)
    if bitmap is None:
        raise InputError(f"cannot read image {path}; replace or delete the file")
    return bitmap.width, bitmap.height


def extract_and_match(database, image_dir, names, intrinsics, options):
    """SIFT on every frame with one shared, known PINHOLE camera; sequential matching + geometric verification.

    `intrinsics` (fx, fy, cx, cy) are in pixels with pixel centres at integers, as everywhere in this project;
    None leaves the camera uncalibrated (COLMAP's focal prior, pairs verified by fundamental matrices).
    """
    pycolmap = import_pycolmap()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    if intrinsics is not None:
        fx, fy, cx, cy = intrinsics
        reader.camera_params = ",".join(f"{v:.10g}" for v in (fx, fy, cx + COLMAP_PIXEL_OFFSET,
                                                               cy + COLMAP_PIXEL_OFFSET))
    extraction = pycolmap.FeatureExtractionOptions()  # max_image_size -1: frames at their stored resolution
    extraction.num_threads = options.num_threads
    extraction.sift.max_num_features = options.max_features
    extraction.sift.peak_threshold = options.peak_threshold
    pycolmap.extract_features(database, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    pairing = pycolmap.SequentialPairingOptions()  # pairs frames in name order
    pairing.overlap = options.overlap
    pairing.quadratic_overlap = False  # COLMAP's default True pairs frame i only with i+1,2,3,5,9,17
    pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing)


def global_options(options):
    """GLOMAP options with the known camera held fixed (no focal, principal-point or distortion refinement)."""
    pycolmap = import_pycolmap()
    pipeline = pycolmap.GlobalPipelineOptions()
    pipeline.num_threads = options.num_threads
    pipeline.random_seed = options.seed
    pipeline.mapper.global_positioning.use_gpu = False  # the pip wheel has no CUDA; avoids a warning per scene
    ba = pipeline.mapper.bundle_adjustment
    ba.refine_focal_length = False
    ba.refine_principal_point = False
    ba.refine_extra_params = False
    ba.ceres.use_gpu = False
    return pipeline


def incremental_options(options):
    """Incremental-mapper options with the known camera held fixed."""
    pycolmap = import_pycolmap()
    pipeline = pycolmap.IncrementalPipelineOptions()
    pipeline.num_threads = options.num_threads
    pipeline.random_seed = options.seed
    pipeline.ba_refine_focal_length = False
    pipeline.ba_refine_principal_point = False
    pipeline.ba_refine_extra_params = False
    return pipeline


def map_sequence(database, image_dir, sparse_dir, options):
    """Run the chosen mapper on a matched database -> its largest model, or None when COLMAP built none."""
    pycolmap = import_pycolmap()
    os.makedirs(sparse_dir, exist_ok=True)
    if options.mapper == "global":
        models = pycolmap.global_mapping(database, image_dir, sparse_dir, global_options(options))
    elif options.mapper == "incremental":
        models = pycolmap.incremental_mapping(database, image_dir, sparse_dir, incremental_options(options))
    else:
        raise ValueError(f"unknown mapper {options.mapper!r}; choose one of {MAPPERS}")
    return max(models.values(), key=lambda model: model.num_reg_images(), default=None)


def reconstruction_poses(reconstruction, min_points):
    """{image name: (4,4) cam_from_world} of the images posed with >= min_points triangulated points.

    Image ids are not in name order; poses are keyed by name.
    """
    poses = {}
    for image in reconstruction.images.values():
        if image.has_pose and image.num_points3D >= min_points:
            T = np.eye(4)
            T[:3, :] = image.cam_from_world().matrix()  # (3,4) [R | t], x_cam = R x_world + t
            poses[image.name] = T
    return poses


def failure_reason(database, model, registered, frames, options):
    """Why a sequence is excluded, with the counts that explain it."""
    pycolmap = import_pycolmap()
    with pycolmap.Database.open(database) as db:
        with_features = sum(db.num_keypoints_for_image(image.image_id) > 0 for image in db.read_all_images())
        pairs = len(db.read_two_view_geometries()[0])
    counts = f"{with_features}/{frames} frames have SIFT features, {pairs} frame pairs were verified"
    if model is None:
        return f"COLMAP built no model ({counts}): blank, textureless or unrelated frames?"
    return (f"only {registered}/{frames} frames registered with >= {options.min_frame_points} triangulated points "
            f"({registered / frames:.0%} < {options.min_registered_fraction:.0%}; COLMAP posed "
            f"{model.num_reg_images()}; {counts}): too little texture?")


def point_depths(reconstruction, names):
    """Depths z (COLMAP units) of every triangulated point seen by the images `names`, in each image's
    camera: x_cam = R X + t -> (N,). Their median fixes the sequence's scale for training (`scale_to_depth`)."""
    depths = []
    for image in reconstruction.images.values():
        if image.name not in names:
            continue
        ids = [p.point3D_id for p in image.points2D if p.has_point3D()]
        xyz = np.array([reconstruction.points3D[i].xyz for i in ids]).reshape(-1, 3)  # (P,3) world
        E = image.cam_from_world().matrix()  # (3,4)
        depths.append(xyz @ E[2, :3] + E[2, 3])  # (P,)
    return np.concatenate(depths) if depths else np.zeros(0)


def sfm(image_dir, names, intrinsics, workdir, options):
    """Extraction, matching and mapping in `workdir` -> (poses, mean reprojection error px, median depth of the
    triangulated points in the posed frames (COLMAP units), failure reason)."""
    database = os.path.join(workdir, "database.db")
    extract_and_match(database, image_dir, names, intrinsics, options)
    model = map_sequence(database, image_dir, os.path.join(workdir, "sparse"), options)
    poses = reconstruction_poses(model, options.min_frame_points) if model is not None else {}
    error = model.compute_mean_reprojection_error() if model is not None else None
    depths = point_depths(model, poses) if poses else np.zeros(0)
    median_depth = float(np.median(depths)) if len(depths) else None
    reason = None
    if len(poses) < options.min_registered_fraction * len(names):
        reason = failure_reason(database, model, len(poses), len(names), options)
    return poses, error, median_depth, reason


def run_colmap(image_dir, intrinsics, workdir, options=None):
    """Coarse poses E_i^CP (Sec. 3.1) of one sequence -> ({image name: (4,4) cam_from_world}, summary dict).

    `intrinsics` (fx, fy, cx, cy) in pixels are held fixed. `workdir` (emptied first) receives COLMAP's
    database and model and is removed afterwards unless options.keep_workdir. Raises ColmapFailure, carrying
    the excluded-sequence summary, for fewer than MIN_FRAMES frames or too few registered frames.
    """
    pycolmap = import_pycolmap()
    options = options or ColmapOptions()
    names = list_frames(image_dir)
    summary = {"image_dir": os.path.abspath(image_dir), "registered": False, "frames": len(names),
               "frames_registered": 0, "mapper": options.mapper, "seconds": 0.0,
               "mean_reprojection_error": None, "median_point_depth": None,
               "intrinsics": [float(v) for v in intrinsics],
               "colmap": pycolmap.__version__, "options": dataclasses.asdict(options)}
    if len(names) < MIN_FRAMES:
        raise ColmapFailure({**summary, "reason": f"{len(names)} frames (jpg/png) in {image_dir}, need {MIN_FRAMES}"})
    pycolmap.logging.minloglevel = GLOG_WARNING
    start = time.time()
    shutil.rmtree(workdir, ignore_errors=True)
    os.makedirs(workdir)
    try:
        poses, error, median_depth, reason = sfm(image_dir, names, intrinsics, workdir, options)
    finally:
        if not options.keep_workdir:
            shutil.rmtree(workdir, ignore_errors=True)
    summary.update(registered=reason is None, frames_registered=len(poses), seconds=time.time() - start,
                   mean_reprojection_error=error, median_point_depth=median_depth)
    if reason is not None:
        raise ColmapFailure({**summary, "reason": reason})
    return poses, summary


# --- unknown intrinsics: one shared pinhole camera, its focal from a sweep, refined in BA ---
# COLMAP's self-calibration (focal refined in bundle adjustment from its prior 1.2 max(W, H)) was off by 5.6-12%
# on 100 real indoor frames and by +28% (fx) on a rendered room (benchmarks/README.md): from that far the
# refinement stops in a wrong minimum. So GLOMAP first maps the first SWEEP_FRAMES frames once per candidate
# focal held fixed; the focal with the lowest mean reprojection error and its two grid neighbours then each start
# a mapping with the focal refined; the estimate is the mean of their fx and fy, their spread its uncertainty.

FOCAL_GRID = (0.5, 1.5, 11)  # ours: candidate fx / W, geometric (11.6% apart); 53-90 deg fields of view, NYUv2 0.81
SWEEP_FRAMES = 30  # ours: frames mapped per candidate (each candidate is one GLOMAP run)
INTRINSICS_NAME = "intrinsics.txt"  # contract: written beside poses.txt, `fx fy cx cy`; training reads it
SPARSE_NAME = "sparse_depths.npz"  # contract: written beside poses.txt by folder_poses: `names` (F,) the registered
# frames, `counts` (F,) and `uvz` (sum counts, 3): the triangulated points each frame sees, in name order, as pixel u, v
# (pixel centres at integers) and depth z in that frame's camera (COLMAP units); point clouds take their scale from it


def camera_size(database):
    """(width, height) of the shared camera of a COLMAP database."""
    pycolmap = import_pycolmap()
    with pycolmap.Database.open(database) as db:
        camera = db.read_all_cameras()[0]
    return camera.width, camera.height


def centred_intrinsics(focal, width, height):
    """(fx, fy, cx, cy), ours (pixel centres at integers): square pixels, principal point at the centre."""
    return focal, focal, (width - 1) / 2, (height - 1) / 2


def map_with_focal(database, image_dir, workdir, focal, frames, options, refine=False):
    """GLOMAP on a copy of the matched `database` with the shared camera's focal set to `focal` (held fixed,
    or refined in bundle adjustment) -> (mean reprojection error px, (fx, fy) of the model); (inf, None)
    when fewer than min_registered_fraction of `frames` are registered."""
    pycolmap = import_pycolmap()
    name = f"focal_{focal:.4f}_{'refined' if refine else 'fixed'}"
    copy = os.path.join(workdir, f"{name}.db")
    shutil.copy(database, copy)
    with pycolmap.Database.open(copy) as db:
        camera = db.read_all_cameras()[0]
        camera.params = [focal, focal, camera.width / 2, camera.height / 2]  # COLMAP's centre: W/2, H/2
        camera.has_prior_focal_length = True
        db.update_camera(camera)
    pipeline = global_options(options)
    pipeline.mapper.bundle_adjustment.refine_focal_length = refine
    sparse = os.path.join(workdir, name)
    os.makedirs(sparse)
    models = pycolmap.global_mapping(copy, image_dir, sparse, pipeline)
    model = max(models.values(), key=lambda m: m.num_reg_images(), default=None)
    registered = len(reconstruction_poses(model, options.min_frame_points)) if model is not None else 0
    if registered < options.min_registered_fraction * frames:
        return math.inf, None
    camera = next(iter(model.cameras.values()))
    return model.compute_mean_reprojection_error(), (camera.focal_length_x, camera.focal_length_y)


def estimate_focal(image_dir, names, workdir, options):
    """One shared focal (px) for the frames `names` of image_dir -> (intrinsics (fx, fy, cx, cy), record for
    summary.json: the estimate, its source, its spread over the refinements, the sweep)."""
    pycolmap = import_pycolmap()
    pycolmap.logging.minloglevel = GLOG_WARNING
    os.makedirs(workdir, exist_ok=True)
    database = os.path.join(workdir, "sweep.db")
    subset = names[:SWEEP_FRAMES]
    extract_and_match(database, image_dir, subset, None, options)
    width, height = camera_size(database)
    low, high, count = FOCAL_GRID
    grid = width * np.geomspace(low, high, count)
    errors = [map_with_focal(database, image_dir, workdir, f, len(subset), options)[0] for f in grid]
    if not np.isfinite(errors).any():
        raise ColmapFailure({"image_dir": os.path.abspath(image_dir), "registered": False, "frames": len(names),
                             "frames_registered": 0, "seconds": 0.0, "reason": f"COLMAP registered too few of the "
                             f"first {len(subset)} frames at every focal from {low} to {high} x width"})
    best = int(np.argmin(errors))
    starts = grid[max(best - 1, 0):best + 2]
    refined = [map_with_focal(database, image_dir, workdir, f, len(subset), options, refine=True)[1] for f in starts]
    focals = np.array([f for pair in refined if pair is not None for f in pair])  # fx and fy of each refinement
    if not len(focals):
        focals = np.array([grid[best]])
    focal = float(focals.mean())
    record = {"source": "estimated", "focal": focal, "focal_over_width": focal / width,
              "spread_percent": float(100 * focals.std() / focal), "sweep_frames": len(subset),
              "refined_from": [float(f) for f in starts], "refined": [list(pair) if pair else None for pair in refined],
              "sweep": [[float(f), e if math.isfinite(e) else None] for f, e in zip(grid, errors)]}
    return centred_intrinsics(focal, width, height), record


def write_intrinsics_txt(path, intrinsics):
    """`fx fy cx cy` in pixels (pixel centres at integers), the format read_intrinsics_txt reads."""
    atomic_write_text(path, " ".join(f"{v:.6f}" for v in intrinsics) + "\n")


def focal_record(image_dir, out_dir, intrinsics, options):
    """folder_poses' intrinsics: given, or estimated (`estimate_focal`; its failure saved as the excluded-sequence
    summary) -> (intrinsics, the summary's focal_estimate record)."""
    workdir = os.path.join(out_dir, WORKDIR_NAME)
    start = time.time()
    if intrinsics is None:
        try:
            intrinsics, record = estimate_focal(image_dir, list_frames(image_dir), workdir, options)
        except ColmapFailure as failure:
            save_sequence(out_dir, {}, failure.summary)
            raise
        finally:
            shutil.rmtree(workdir, ignore_errors=True)
    else:
        record = {"source": "given", "focal": float(intrinsics[0])}
    record["seconds"] = time.time() - start
    return intrinsics, record


def folder_poses(image_dir, out_dir, intrinsics, options):
    """`--data folder`: coarse poses of one folder of frames -> out_dir/intrinsics.txt, poses.txt, sparse_depths.npz
    and summary.json (last) -> (poses, summary). intrinsics None: estimated (`estimate_focal`). Raises
    ColmapFailure after saving the excluded-sequence summary."""
    workdir = os.path.join(out_dir, WORKDIR_NAME)
    with colmap_log(out_dir):
        intrinsics, record = focal_record(image_dir, out_dir, intrinsics, options)
        try:  # the sparse model is read back from the workdir, so it is kept until then
            poses, summary = colmap_with_retry(image_dir, intrinsics, workdir,
                                               dataclasses.replace(options, keep_workdir=True))
            sparse = sparse_observations(largest_model(os.path.join(workdir, "sparse")), poses) if poses else {}
        finally:
            if not options.keep_workdir:
                shutil.rmtree(workdir, ignore_errors=True)
    summary["focal_estimate"] = record
    sparse_path = os.path.join(out_dir, SPARSE_NAME)
    if not summary["registered"]:
        if os.path.exists(sparse_path):
            os.remove(sparse_path)
        save_sequence(out_dir, {}, summary)
        raise ColmapFailure(summary)
    write_intrinsics_txt(os.path.join(out_dir, INTRINSICS_NAME), intrinsics)
    write_sparse_depths(sparse_path, sparse)
    save_sequence(out_dir, poses, summary)
    return poses, summary


def largest_model(sparse_dir):
    """The model of a mapper's output folder (<sparse_dir>/<index>/) with the most registered images, as
    `map_sequence` picks it; None when there is none."""
    pycolmap = import_pycolmap()
    folders = sorted((d for d in os.listdir(sparse_dir) if d.isdigit()), key=int) if os.path.isdir(sparse_dir) else []
    models = [pycolmap.Reconstruction(os.path.join(sparse_dir, d)) for d in folders]
    return max(models, key=lambda model: model.num_reg_images(), default=None)


def sparse_observations(reconstruction, names):
    """{image name: (M,3) u v z} for the images `names` of a COLMAP reconstruction: every triangulated point
    the image sees, at its observed pixel (pixel centres at integers: COLMAP's minus COLMAP_PIXEL_OFFSET) with its
    depth z = (R X + t)_z in that image's camera (COLMAP units)."""
    observations = {}
    for image in reconstruction.images.values():
        if image.name not in names:
            continue
        seen = [(p.xy, p.point3D_id) for p in image.points2D if p.has_point3D()]
        uv = np.array([xy for xy, _ in seen], dtype=np.float64).reshape(-1, 2) - COLMAP_PIXEL_OFFSET  # (M,2)
        xyz = np.array([reconstruction.points3D[i].xyz for _, i in seen]).reshape(-1, 3)  # (M,3) world
        E = image.cam_from_world().matrix()  # (3,4)
        observations[image.name] = np.column_stack([uv, xyz @ E[2, :3] + E[2, 3]])  # (M,3)
    return observations


def write_sparse_depths(path, observations):
    """{frame name: (M,3) u v z} -> SPARSE_NAME's arrays (names sorted), written atomically."""
    names = sorted(observations)
    arrays = dict(names=np.array(names, dtype=str), counts=np.array([len(observations[n]) for n in names], np.int64),
                  uvz=np.concatenate([observations[n] for n in names]) if names else np.zeros((0, 3)))
    atomic_write(path, lambda f: np.savez(f, **arrays), mode="wb")


def read_sparse_depths(path):
    """A sparse_depths.npz written by `write_sparse_depths` -> {frame name: (M,3) u v z}."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} does not exist: COLMAP's points of these frames were not saved (poses "
                                f"computed before point clouds existed); run `python poses.py --data folder "
                                f"--data_path FRAMES_DIR` again, it writes the file beside poses.txt")
    with np.load(path) as arrays:
        names, counts, uvz = arrays["names"], arrays["counts"], arrays["uvz"]
    if uvz.ndim != 2 or uvz.shape[1] != 3 or counts.sum() != len(uvz) or len(names) != len(counts):
        raise InputError(f"{path}: damaged ({len(names)} names, {counts.sum()} counted points, uvz {uvz.shape}); "
                         f"run `python poses.py --data folder --data_path FRAMES_DIR` again")
    return {str(name): part for name, part in zip(names, np.split(uvz, np.cumsum(counts)[:-1]))}


# --- per-sequence files: poses.txt + summary.json, and the authors' cpose layout ---

def save_sequence(out_dir, poses, summary):
    """Write poses.txt, then summary.json, each atomically; an excluded sequence keeps no poses.txt at all."""
    poses_path, summary_path = os.path.join(out_dir, POSES_NAME), os.path.join(out_dir, SUMMARY_NAME)
    os.makedirs(out_dir, exist_ok=True)
    if os.path.exists(summary_path):  # until the new summary lands, the sequence counts as not done
        os.remove(summary_path)
    if summary["registered"]:
        write_poses_txt(poses_path, poses)
    elif os.path.exists(poses_path):
        os.remove(poses_path)
    atomic_write_text(summary_path, json.dumps(summary, indent=2) + "\n")


def read_summary(out_dir):
    """A sequence's summary.json as a dict, or None when the sequence was never (completely) processed."""
    path = os.path.join(out_dir, SUMMARY_NAME)
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return json.load(f)


def remove_stale_temp_files(out_dir):
    """Delete the `.tmp_*` files that an atomic write killed half-way left behind."""
    if os.path.isdir(out_dir):
        for name in os.listdir(out_dir):
            if name.startswith(".tmp_"):
                os.remove(os.path.join(out_dir, name))


def frame_index(name):
    """Frame number of a frame file name: `000123.jpg` -> 123."""
    stem = os.path.splitext(os.path.basename(name))[0]
    if not stem.isdigit():
        raise ValueError(f"frame name {name!r} is not a frame number; the authors' layout needs `<frame:06d>.jpg`")
    return int(stem)


def export_authors_cpose(poses, out_dir):
    """Authors' layout: <out_dir>/<frame:04d>.npy = (2,4,4) [E_{t->t-1}, E_{t->t+1}], E_{t->s} = E_s E_t^-1.

    Written for every frame t whose two neighbours are registered; returns how many files were written.
    """
    by_index = {frame_index(name): T for name, T in poses.items()}
    os.makedirs(out_dir, exist_ok=True)
    written = 0
    for t in sorted(by_index):
        if all(t + k in by_index for k in AUTHORS_FRAME_IDS):
            E_t = torch.from_numpy(np.stack([by_index[t]] * len(AUTHORS_FRAME_IDS)))  # (2,4,4)
            E_s = torch.from_numpy(np.stack([by_index[t + k] for k in AUTHORS_FRAME_IDS]))  # (2,4,4)
            atomic_write(os.path.join(out_dir, f"{t:04d}.npy"), lambda f: np.save(f, relative_pose(E_t, E_s).numpy()),
                         mode="wb")
            written += 1
    return written


def read_authors_cpose(folder):
    """Read an authors'-layout folder -> {frame index: (2,4,4) [E_{t->t-1}, E_{t->t+1}]}."""
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"cpose folder {folder} does not exist; write it with `python poses.py ... --cpose`")
    result = {}
    for name in sorted(os.listdir(folder)):
        if name.endswith(".npy") and not name.startswith(".tmp_"):
            array = np.load(os.path.join(folder, name))
            if array.shape != (len(AUTHORS_FRAME_IDS), 4, 4):
                raise ValueError(f"{os.path.join(folder, name)}: expected a (2,4,4) array, got {array.shape}")
            result[frame_index(name)] = array
    return result


# --- datasets: <root>/<scene>/ frames -> <root>/colmap/<scene>/ (or <colmap_dir>/<scene>/) ---

def cache_dir(root, colmap_dir=None):
    """The COLMAP cache of a dataset: `colmap_dir` when given (a dataset on a read-only disk keeps its frames where
    they are and its coarse poses go there), <root>/colmap otherwise."""
    return os.path.join(root, COLMAP_DIR) if colmap_dir is None else colmap_dir


def scene_output_dir(root, scene, colmap_dir=None):
    """Where a dataset scene's coarse poses live: <root>/colmap/<scene>, or <colmap_dir>/<scene>."""
    return os.path.join(cache_dir(root, colmap_dir), scene)


def colmap_dir_flag(colmap_dir):
    """The ` --colmap_dir DIR` of a command line that must find the same cache ("" for the default)."""
    return "" if colmap_dir is None else f" --colmap_dir {colmap_dir}"


def dataset_scenes(root):
    """Sorted scenes of a dataset root: the sub-folders (other than colmap/) that hold frames."""
    if not os.path.isdir(root):
        raise FileNotFoundError(f"dataset root {root} does not exist; pass the folder holding <scene>/<frame>.jpg")
    return sorted(name for name in os.listdir(root) if name != COLMAP_DIR
                  and os.path.isdir(os.path.join(root, name)) and list_frames(os.path.join(root, name)))


def load_coarse_poses(root, scene, colmap_dir=None):
    """Coarse cam_from_world poses {image name: (4,4)} of a dataset scene, with clear errors when unusable."""
    out_dir = scene_output_dir(root, scene, colmap_dir)
    summary = read_summary(out_dir)
    if summary is None:
        raise FileNotFoundError(f"no coarse poses for scene {scene!r} ({out_dir}/{SUMMARY_NAME} is missing); "
                                f"run `python poses.py --data nyu|synthetic --data_path {root}"
                                f"{colmap_dir_flag(colmap_dir)}` first")
    if not summary["registered"]:
        raise ValueError(f"scene {scene!r} is excluded from training: {summary['reason']} "
                         f"(use registered_scenes({root!r}) to pick the scenes with poses)")
    return read_poses_txt(os.path.join(out_dir, POSES_NAME))


def registered_scenes(root, colmap_dir=None):
    """Scenes with coarse poses, warning about the excluded ones; an error if a scene was never processed."""
    scenes = dataset_scenes(root)
    summaries = {scene: read_summary(scene_output_dir(root, scene, colmap_dir)) for scene in scenes}
    missing = [scene for scene in scenes if summaries[scene] is None]
    if missing:
        raise FileNotFoundError(f"{len(missing)} of {len(scenes)} scenes in {root} have no coarse poses (first: "
                                f"{missing[0]}); run `python poses.py --data nyu|synthetic --data_path {root}"
                                f"{colmap_dir_flag(colmap_dir)}`")
    excluded = [scene for scene in scenes if not summaries[scene]["registered"]]
    if excluded:
        warnings.warn(f"{len(excluded)} of {len(scenes)} scenes in {root} are excluded from training because COLMAP "
                      f"could not register them: " + "; ".join(f"{s}: {summaries[s]['reason']}" for s in excluded))
    return [scene for scene in scenes if summaries[scene]["registered"]]


def scene_intrinsics(data, scene_dir, names):
    """Known pinhole intrinsics of a scene: intrinsics.txt (synthetic, exported 7-Scenes) or the authors' NYUv2 K."""
    if data in ("synthetic", "7scenes"):
        return read_intrinsics_txt(os.path.join(scene_dir, "intrinsics.txt"))
    if data == "nyu":
        return nyu_intrinsics(*image_size(os.path.join(scene_dir, names[0])))
    raise ValueError(f"unknown dataset {data!r}; choose nyu, synthetic or 7scenes")


def process_scene(job):
    """Worker (module-level, spawn-safe): coarse poses of one scene unless cached -> its summary dict.

    A COLMAP failure is saved (registered: false) like a success; any other error is returned with
    "error": true and not saved, so that the next run retries the scene. The sequence's lock (`lock_folder`)
    makes a second process (another poses.py, another run on the same data) wait, then take the cache.
    """
    data, root, scene, options, overwrite, colmap_dir = job
    out_dir = scene_output_dir(root, scene, colmap_dir)
    cached = None if overwrite else read_summary(out_dir)
    if cached is not None:  # no lock needed to read a finished cache (which may lie on a read-only disk)
        return {**cached, "cached": True}
    with contextlib.closing(lock_folder(out_dir, wait=True, unwritable=cache_fix(colmap_dir))):  # one process per sequence
        cached = None if overwrite else read_summary(out_dir)  # maybe written by the process we waited for
        if cached is not None:
            return {**cached, "cached": True}
        return compute_scene(data, root, scene, options, out_dir)


def cache_fix(colmap_dir):
    """The fix of a COLMAP cache that cannot be written."""
    if colmap_dir is None:
        return "the COLMAP cache is written into the dataset: pass --colmap_dir DIR on a writable disk"
    return "pass a --colmap_dir on a writable disk"


def compute_scene(data, root, scene, options, out_dir):
    """process_scene's work, under the sequence's lock."""
    remove_stale_temp_files(out_dir)
    scene_dir = os.path.join(root, scene)
    try:
        intrinsics = scene_intrinsics(data, scene_dir, list_frames(scene_dir))
        with colmap_log(out_dir):
            poses, summary = colmap_with_retry(scene_dir, intrinsics, os.path.join(out_dir, WORKDIR_NAME), options)
    except Exception as error:  # reported in the final report, never cached
        return {"scene": scene, "registered": False, "error": True, "reason": f"{type(error).__name__}: {error}",
                "frames": 0, "frames_registered": 0, "seconds": 0.0}
    summary["scene"] = scene
    save_sequence(out_dir, poses, summary)
    return summary


def colmap_with_retry(image_dir, intrinsics, workdir, options):
    """run_colmap, and once more with the next seed if it fails (COLMAP is not deterministic across threads)
    -> (poses, summary of the last attempt with every attempt's seed and outcome under "attempts")."""
    attempts = []
    for attempt in range(COLMAP_ATTEMPTS):
        tried = dataclasses.replace(options, seed=options.seed + attempt)
        try:
            poses, summary = run_colmap(image_dir, intrinsics, workdir, tried)
        except ColmapFailure as failure:
            poses, summary = {}, failure.summary
        attempts.append({"seed": tried.seed, "registered": summary["registered"], "reason": summary.get("reason"),
                         "frames_registered": summary["frames_registered"], "seconds": summary["seconds"]})
        if summary["registered"] or summary["frames"] < MIN_FRAMES:
            break
    return poses, {**summary, "attempts": attempts}


def map_jobs(jobs, workers):
    """Yield process_scene(job) results as they finish, in `workers` spawned processes when workers > 1."""
    if workers <= 1:
        yield from map(process_scene, jobs)
        return
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        yield from pool.imap_unordered(process_scene, jobs)
        pool.close()  # let the workers exit: the pool's default terminate() makes COLMAP print SIGTERM traces
        pool.join()


def progress_bar(done, total, start, unit="scenes", width=30):
    """One-line text progress bar: `[#####.....] 3/10 scenes, 12 s elapsed, ~28 s left` (train.py's too)."""
    filled = width * done // max(total, 1)
    elapsed = time.time() - start
    left = elapsed / done * (total - done) if done else float("nan")
    bar = "#" * filled + "." * (width - filled)
    return f"[{bar}] {done}/{total} {unit}, {elapsed:.0f} s elapsed, ~{left:.0f} s left"


def run_dataset(data, root, options=None, workers=1, overwrite=False, colmap_dir=None):
    """Coarse poses for every scene of a dataset, cached (in cache_dir(root, colmap_dir)) and resumable ->
    summaries sorted by scene."""
    scenes = dataset_scenes(root)
    if not scenes:
        raise FileNotFoundError(f"no scene folders with frames in {root}; expected <root>/<scene>/<frame:06d>.jpg")
    jobs = [(data, root, scene, options or ColmapOptions(), overwrite, colmap_dir) for scene in scenes]
    start, summaries = time.time(), []
    for summary in map_jobs(jobs, workers):
        summaries.append(summary)
        print("\r" + progress_bar(len(summaries), len(jobs), start), end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    return sorted(summaries, key=lambda summary: summary["scene"])


def format_report(summaries, excluded=None):
    """Final report: sequences registered and failed (with reasons, one line each, or the lines `excluded`, such
    as `excluded_summary`'s), frames registered, seconds per frame."""
    ok = [s for s in summaries if s["registered"]]
    failed = [s for s in summaries if not s["registered"]]
    frames = sum(s["frames"] for s in summaries)
    seconds = sum(s["seconds"] for s in summaries)
    lines = [f"sequences registered: {len(ok)}/{len(summaries)} "
             f"({sum(bool(s.get('cached')) for s in summaries)} taken from the cache; --overwrite redoes them)",
             f"sequences failed (excluded from training): {len(failed)}"]
    lines += [f"  {s['scene']}: {s['reason']}" for s in failed] if excluded is None else excluded
    lines += [f"frames registered in registered sequences: {sum(s['frames_registered'] for s in ok)}/{frames}",
              f"COLMAP time: {seconds / max(frames, 1):.3f} s per frame ({seconds:.1f} s in all)"]
    return "\n".join(lines)


def reason_kind(reason):
    """A failure reason without its counts, to group sequences by cause: `only 5/12 frames registered ... (42% <
    70%; ...): too little texture?` -> `only k/n frames registered ...: too little texture?`."""
    return re.sub(r"\d+/\d+", "k/n", re.sub(r" \([^()]*\)", "", reason))


def excluded_summary(summaries, data, root, colmap_dir=None):
    """The failed sequences in two lines: the most common reason and where every reason is ([] when none)."""
    kinds = collections.Counter(reason_kind(s["reason"]) for s in summaries if not s["registered"])
    if not kinds:
        return []
    kind, count = kinds.most_common(1)[0]
    return [f"  most often ({count} of {sum(kinds.values())}): {kind}",
            f"  every reason: `python poses.py --data {data} --data_path {root}{colmap_dir_flag(colmap_dir)}` (from "
            f"the cache), or {os.path.join(cache_dir(root, colmap_dir), '<scene>', SUMMARY_NAME)} and "
            f"{COLMAP_LOG_NAME} beside it"]


# --- accuracy against ground truth ---

def evaluate_poses(estimated, ground_truth):
    """Coarse vs GT relative poses E_{t->t+1} = E_{t+1} E_t^-1 of consecutive frames registered in both.

    Returns per-pair arrays: "rotation" error and "direction" (translation direction) error in degrees, and
    "scale" = |t_colmap| / |t_gt|, whose per-sequence median is COLMAP's arbitrary scale that AlignNet undoes.
    """
    names = sorted(ground_truth)
    pairs = [(a, b) for a, b in zip(names[:-1], names[1:]) if a in estimated and b in estimated]
    if not pairs:
        raise ValueError("no two consecutive frames are registered in both pose sets; nothing to evaluate")

    def relative(poses):
        E_t = torch.from_numpy(np.stack([poses[a] for a, _ in pairs]))  # (P,4,4)
        E_s = torch.from_numpy(np.stack([poses[b] for _, b in pairs]))  # (P,4,4)
        return relative_pose(E_t, E_s)  # (P,4,4)

    T_est, T_gt = relative(estimated), relative(ground_truth)  # (P,4,4)
    return {"rotation": rotation_error_deg(T_est[:, :3, :3], T_gt[:, :3, :3]).numpy(),  # (P,)
            "direction": translation_direction_error_deg(T_est[:, :3, 3], T_gt[:, :3, 3]).numpy(),  # (P,)
            "scale": (T_est[:, :3, 3].norm(dim=-1) / T_gt[:, :3, 3].norm(dim=-1)).numpy()}  # (P,)


def evaluate_dataset(root, summaries, colmap_dir=None):
    """Per-scene accuracy of the coarse poses against <root>/<scene>/poses_gt.txt -> list of row dicts."""
    rows = []
    for s in summaries:
        frames = max(s["frames"], 1)
        row = {"scene": s["scene"], "registered": s["registered"], "fraction": s["frames_registered"] / frames,
               "seconds_per_frame": s["seconds"] / frames}
        gt_path = os.path.join(root, s["scene"], "poses_gt.txt")
        if not os.path.isfile(gt_path):
            raise FileNotFoundError(f"--evaluate needs ground-truth poses, and {gt_path} is missing "
                                    f"(synthetic data from `python data.py synthetic` has them)")
        if s["registered"]:
            row.update(evaluate_poses(load_coarse_poses(root, s["scene"], colmap_dir), read_poses_txt(gt_path)))
        rows.append(row)
    return rows


def format_evaluation(rows):
    """Table of per-scene coarse-pose accuracy, the pooled errors, and the spread of COLMAP's scale."""
    lines = [f"{'scene':<16}{'reg':>6}{'rot med':>9}{'rot max':>9}{'dir med':>9}{'dir max':>9}"
             f"{'scale':>9}{'drift':>7}{'s/frame':>9}   (errors in degrees; scale = |t_colmap|/|t_gt|)"]
    for r in rows:
        if not r["registered"]:
            lines.append(f"{r['scene']:<16}{r['fraction']:>6.0%}   excluded")
            continue
        rot, dirs, scale = r["rotation"], r["direction"], r["scale"]
        lines.append(f"{r['scene']:<16}{r['fraction']:>6.0%}{np.median(rot):>9.3f}{rot.max():>9.3f}"
                     f"{np.median(dirs):>9.2f}{dirs.max():>9.2f}{np.median(scale):>9.3f}"
                     f"{scale.std() / scale.mean():>7.3f}{r['seconds_per_frame']:>9.3f}")
    ok = [r for r in rows if r["registered"]]
    if ok:
        rot = np.concatenate([r["rotation"] for r in ok])
        dirs = np.concatenate([r["direction"] for r in ok])
        ratios = np.array([np.median(r["scale"]) for r in ok])
        lines += [f"scenes registered: {len(ok)}/{len(rows)}; relative rotation error over {len(rot)} pairs: "
                  f"median {np.median(rot):.3f}, max {rot.max():.3f} deg; translation direction error: "
                  f"median {np.median(dirs):.2f}, max {dirs.max():.2f} deg",
                  f"COLMAP/GT scale ratio across scenes (what AlignNet must absorb): std/mean "
                  f"{ratios.std() / ratios.mean():.3f}, min {ratios.min():.3f}, max {ratios.max():.3f}"]
    return "\n".join(lines)


# --- command line ---

def parse_args(argv=None):
    """Command-line options of `python poses.py` (see the module's __main__ section)."""
    parser = argparse.ArgumentParser(description="COLMAP coarse poses (GasMono Sec. 3.1) for a folder or a dataset.")
    parser.add_argument("--data", required=True, choices=("folder", "nyu", "synthetic", "7scenes"),
                        help="folder: one folder of frames; nyu/synthetic/7scenes (sequences exported by "
                             "`python data.py 7scenes`): every <data_path>/<scene>/")
    parser.add_argument("--data_path", required=True, help="the frame folder (folder) or the dataset root")
    parser.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                        help="pixel intrinsics of the frames (--data folder; default: estimated, one shared "
                             "focal by a sweep, written to OUT/intrinsics.txt)")
    parser.add_argument("--out", help="output folder for poses.txt + summary.json (--data folder; default "
                                      "DATA_PATH/../colmap/<sequence>, where train.py --data folder looks, or "
                                      "COLMAP_DIR/<sequence> with --colmap_dir)")
    parser.add_argument("--colmap_dir", help="the COLMAP cache, COLMAP_DIR/<scene>/ (default DATA_PATH/colmap; "
                                             "for a dataset on a read-only disk; pass the same to train.py)")
    parser.add_argument("--workers", type=int, default=1, help="sequences processed in parallel")
    parser.add_argument("--overwrite", action="store_true", help="redo sequences that are already done")
    parser.add_argument("--keep_workdir", action="store_true", help="keep COLMAP's database and model (colmap_work/)")
    parser.add_argument("--mapper", choices=MAPPERS, default=ColmapOptions.mapper)
    parser.add_argument("--max_features", type=int, default=ColmapOptions.max_features)
    parser.add_argument("--peak_threshold", type=float, default=ColmapOptions.peak_threshold,
                        help="SIFT contrast threshold (lower finds more features on dim, low-texture frames)")
    parser.add_argument("--overlap", type=int, default=ColmapOptions.overlap)
    parser.add_argument("--num_threads", type=int, default=ColmapOptions.num_threads,
                        help="COLMAP threads per sequence")
    parser.add_argument("--evaluate", action="store_true", help="compare with <scene>/poses_gt.txt (synthetic)")
    parser.add_argument("--cpose", help="also export the authors' layout to CPOSE/<scene>/<frame:04d>.npy")
    args = parser.parse_args(argv)
    if args.data == "folder" and args.out is None:  # beside the other sequences: <root>/colmap/<sequence>
        folder = os.path.normpath(args.data_path)
        args.out = scene_output_dir(os.path.dirname(folder), os.path.basename(folder), args.colmap_dir)
    if args.data == "folder" and args.evaluate:
        parser.error("--evaluate compares a dataset with its poses_gt.txt files: use --data synthetic")
    return args


def check_writable(folder, fix):
    """Raise NotWritable (the folder, the reason and `fix`) unless a file can be created in `folder`, tried in the
    folder or, while it is missing, in its nearest existing parent (nothing is left behind), so that a writer
    that runs after COLMAP is refused before COLMAP starts."""
    existing = os.path.abspath(folder)
    while not os.path.lexists(existing):
        existing = os.path.dirname(existing)
    try:
        if not os.path.isdir(existing):  # a file where a folder of the path should be
            raise OSError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), existing)
        probe, path = tempfile.mkstemp(dir=existing, prefix=".write_test_")
        os.close(probe)
        os.remove(path)
    except OSError as error:
        if error.errno not in UNWRITABLE:
            raise
        raise NotWritable(f"{folder} cannot be written ({os.strerror(error.errno).lower()}): {fix}") from None


def check_writers(args):
    """Every folder `python poses.py` will write, checked before any COLMAP work: --out (--data folder), the
    dataset's COLMAP cache where a sequence is still to compute (a finished cache is only read, and may lie on a
    read-only disk), and --cpose."""
    if args.data == "folder":
        check_writable(args.out, "pass an --out (or a --colmap_dir) on a writable disk")
    else:
        todo = [scene for scene in dataset_scenes(args.data_path)
                if args.overwrite or read_summary(scene_output_dir(args.data_path, scene, args.colmap_dir)) is None]
        if todo:
            check_writable(cache_dir(args.data_path, args.colmap_dir), cache_fix(args.colmap_dir))
    if args.cpose:
        check_writable(args.cpose, "pass a --cpose on a writable disk")


def main_folder(args, options):
    """`--data folder`: poses of one folder of frames -> OUT_DIR/poses.txt + summary.json; exit status."""
    try:
        with contextlib.closing(lock_folder(args.out, wait=True,
                                            unwritable="pass an --out (or a --colmap_dir) on a writable disk")):
            poses, summary = folder_poses(args.data_path, args.out, args.intrinsics, options)
    except ColmapFailure as failure:
        print(f"error: COLMAP could not register {failure}; no poses written", file=sys.stderr)
        return 1
    focal = summary["focal_estimate"]
    print(f"focal {focal['focal']:.2f} px ({focal['source']}) -> {os.path.join(args.out, INTRINSICS_NAME)}")
    if args.cpose:
        export_authors_cpose(poses, args.cpose)
    print(f"{len(poses)}/{summary['frames']} frames registered in {summary['seconds']:.1f} s, mean reprojection "
          f"error {summary['mean_reprojection_error']:.3f} px -> {os.path.join(args.out, POSES_NAME)}")
    return 0


@one_line_warnings()  # warnings print as one line each
def main(argv=None):
    """Entry point of `python poses.py`; returns the exit status."""
    args = parse_args(argv)
    check_writers(args)
    options = ColmapOptions(mapper=args.mapper, max_features=args.max_features, peak_threshold=args.peak_threshold,
                            overlap=args.overlap, num_threads=args.num_threads, keep_workdir=args.keep_workdir)
    if args.data == "folder":
        return main_folder(args, options)
    summaries = run_dataset(args.data, args.data_path, options, args.workers, args.overwrite, args.colmap_dir)
    print(format_report(summaries))
    for s in summaries:
        if args.cpose and s["registered"]:
            export_authors_cpose(load_coarse_poses(args.data_path, s["scene"], args.colmap_dir),
                                 os.path.join(args.cpose, s["scene"]))
    if args.evaluate:
        print(format_evaluation(evaluate_dataset(args.data_path, summaries, args.colmap_dir)))
    return 1 if any(s.get("error") for s in summaries) else 0


if __name__ == "__main__":
    # python poses.py --data folder --data_path DIR --intrinsics FX FY CX CY --out OUT_DIR   (one video)
    # python poses.py --data nyu|synthetic|7scenes --data_path ROOT [--workers N] [--overwrite] [--evaluate]
    try:
        sys.exit(main())
    except (FileNotFoundError, ValueError, NoSpace) as error:  # bad paths and inputs, a full disk: one line
        sys.exit(f"poses.py: error: {error}")
