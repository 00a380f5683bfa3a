"""Camera geometry and coarse poses for GasMono.

Implements, from the paper (Zhao et al., "GasMono", ICCV 2023):
  * Sec. 3.1, Eq. 1 -- the reprojection p_s ~ K [R_{t->s} D_t(p_t) K^-1 p_t + t_{t->s}]
    (`backproject`, `project`, `warp`);
  * Sec. 3.1 -- relative coarse pose E_{t->s} = E_s E_t^-1 (`relative_pose`);
  * Sec. 3.1.1, Eq. 2 -- translation rescaling t* = s t_cp + dt (`refine_translation`);
  * Sec. 3.1.2 -- the residual pose of Optim_R, T_r (x) T* (`compose_residual`);
  * pose-error metrics used to judge coarse poses against ground truth.

Conventions: absolute poses are 4x4 cam_from_world matrices (COLMAP's convention,
x_cam = R x_world + t); intrinsics K, inv_K are (B,4,4) in pixels. All tensor
functions are pure, batched and device-agnostic.
"""
import os
import tempfile

import numpy as np
import torch
import torch.nn.functional as F

SMALL_ANGLE = 1e-8  # below this |axis-angle| (rad^2) the Taylor series of Rodrigues is used
DEPTH_EPS = 1e-7  # Monodepth2: guards the perspective division in `project`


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


def pose_from_axis_angle(axisangle, translation):
    """T = [R(axisangle) | translation], (B,3), (B,3) -> (B,4,4)."""
    T = torch.eye(4, dtype=axisangle.dtype, device=axisangle.device).repeat(axisangle.shape[0], 1, 1)  # (B,4,4)
    T[:, :3, :3] = axis_angle_to_matrix(axisangle)
    T[:, :3, 3] = translation
    return T


def invert_pose(T):
    """[R | t]^-1 = [R^T | -R^T t], (...,4,4) -> (...,4,4)."""
    R_inv = T[..., :3, :3].transpose(-1, -2)  # (...,3,3)
    t_inv = -(R_inv @ T[..., :3, 3:])  # (...,3,1)
    bottom = T[..., 3:, :]  # (...,1,4), [0 0 0 1]
    return torch.cat([torch.cat([R_inv, t_inv], -1), bottom], -2)


def compose(A, B):
    """A (x) B: apply B first, then A. (...,4,4) x (...,4,4) -> (...,4,4)."""
    return A @ B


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
    """Eq. 1: sample the source image at p_s ~ K [R D_t(p_t) K^-1 p_t + t] -> target view (B,C,H,W)."""
    _, _, H, W = depth_t.shape
    grid = project(backproject(depth_t, inv_K), K, T_t_to_s, H, W)  # (B,H,W,2)
    return F.grid_sample(img_s, grid, mode="bilinear", padding_mode="border", align_corners=True)


# ---------------------------------------------------------------------------
# Pose-error metrics
# ---------------------------------------------------------------------------

def rotation_error_deg(R_a, R_b):
    """Geodesic angle between rotations, acos((trace(R_a^T R_b) - 1) / 2), (...,3,3) -> (...) degrees."""
    rel = R_a.transpose(-1, -2) @ R_b  # (...,3,3)
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return torch.rad2deg(torch.acos(cos))


def translation_direction_error_deg(t_a, t_b):
    """Angle between translation directions (scale-free), (...,3) -> (...) degrees."""
    cos = F.cosine_similarity(t_a, t_b, dim=-1).clamp(-1, 1)
    return torch.rad2deg(torch.acos(cos))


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


def atomic_write_text(path, text):
    """Write text to `path` through a temporary file in the same folder and os.replace (no partial files)."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp_", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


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
    """Load a poses.txt written by `write_poses_txt` -> {image name: (4,4) float64 cam_from_world}."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"pose file {path} does not exist; run `python poses.py` to create it")
    poses = {}
    with open(path) as f:
        for number, line in enumerate(f, 1):
            if not line.strip() or line.startswith("#"):
                continue
            fields = line.split()
            if len(fields) != 8:
                raise ValueError(f"{path}:{number}: expected `name qw qx qy qz tx ty tz`, got {line.strip()!r}")
            T = np.eye(4)
            T[:3, :3] = quaternion_to_matrix([float(v) for v in fields[1:5]])
            T[:3, 3] = [float(v) for v in fields[5:8]]
            poses[fields[0]] = T
    return poses


# ---------------------------------------------------------------------------
# COLMAP coarse poses (Sec. 3.1)
# ---------------------------------------------------------------------------
