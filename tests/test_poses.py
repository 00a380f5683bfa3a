"""Geometry of poses.py against independent references (NumPy, closed forms, known poses)."""
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import poses

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def numpy_rodrigues(aa):
    """Independent reference: R = exp([w]_x) by a truncated matrix-exponential series in NumPy."""
    W = np.array([[0, -aa[2], aa[1]], [aa[2], 0, -aa[0]], [-aa[1], aa[0], 0]], dtype=np.float64)
    R, term = np.eye(3), np.eye(3)
    for k in range(1, 40):
        term = term @ W / k
        R = R + term
    return R


def random_pose(gen, batch, rot_scale=0.5, t_scale=1.0):
    aa = torch.randn(batch, 3, generator=gen, dtype=torch.float64) * rot_scale
    t = torch.randn(batch, 3, generator=gen, dtype=torch.float64) * t_scale
    return poses.pose_from_axis_angle(aa, t)


def test_axis_angle_matches_matrix_exponential():
    gen = torch.Generator().manual_seed(0)
    aa = torch.randn(20, 3, generator=gen, dtype=torch.float64)
    R = poses.axis_angle_to_matrix(aa)
    for a, r in zip(aa.numpy(), R.numpy()):
        np.testing.assert_allclose(r, numpy_rodrigues(a), atol=1e-12)


def test_axis_angle_known_rotation_about_z():
    aa = torch.tensor([[0.0, 0.0, math.pi / 2]], dtype=torch.float64)
    expected = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=np.float64)
    np.testing.assert_allclose(poses.axis_angle_to_matrix(aa)[0].numpy(), expected, atol=1e-12)


@pytest.mark.parametrize("scale", [1e-9, 1e-3, 1.0, 3.0])
def test_axis_angle_round_trip(scale):
    gen = torch.Generator().manual_seed(1)
    aa = torch.nn.functional.normalize(torch.randn(50, 3, generator=gen, dtype=torch.float64), dim=-1) * scale
    back = poses.matrix_to_axis_angle(poses.axis_angle_to_matrix(aa))
    torch.testing.assert_close(back, aa, atol=1e-10, rtol=1e-8)


def test_axis_angle_gradient_is_finite_at_zero():
    aa = torch.zeros(2, 3, requires_grad=True)
    poses.axis_angle_to_matrix(aa).sum().backward()
    assert torch.isfinite(aa.grad).all()


def test_invert_compose_and_numpy_matrix_product():
    gen = torch.Generator().manual_seed(2)
    A, B = random_pose(gen, 8), random_pose(gen, 8)
    np.testing.assert_allclose(poses.compose(A, B).numpy(), np.einsum("bij,bjk->bik", A.numpy(), B.numpy()))
    np.testing.assert_allclose(poses.invert_pose(A).numpy(), np.linalg.inv(A.numpy()), atol=1e-12)


def test_camera_centres_are_the_world_positions_of_the_camera_origins():
    """Reference: the camera origin mapped to the world by the inverse pose (NumPy), and rigid's layout."""
    E = random_pose(torch.Generator().manual_seed(3), 5).numpy()  # (5,4,4) cam_from_world
    origins = np.linalg.inv(E) @ np.array([0.0, 0.0, 0.0, 1.0])  # (5,4) world_from_cam applied to (0,0,0,1)
    np.testing.assert_allclose(poses.camera_centres(E), origins[:, :3], atol=1e-12)
    R, t = E[:, :3, :3], E[:, :3, 3]
    expected = np.zeros((5, 4, 4))
    expected[:, :3, :3], expected[:, :3, 3], expected[:, 3, 3] = R, t, 1.0
    np.testing.assert_array_equal(poses.rigid(torch.from_numpy(R), torch.from_numpy(t)).numpy(), expected)


def test_relative_pose_of_known_poses():
    # target camera at the world origin, source camera moved 1 m along +x (world), no rotation:
    # cam_from_world of the source is a translation by -1 on x, so target points appear shifted by -1 on x.
    E_t = torch.eye(4, dtype=torch.float64)[None]
    E_s = torch.eye(4, dtype=torch.float64)[None].clone()
    E_s[0, 0, 3] = -1.0
    T = poses.relative_pose(E_t, E_s)
    point_in_target = torch.tensor([0.5, 0.2, 3.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(T[0] @ point_in_target, torch.tensor([-0.5, 0.2, 3.0, 1.0], dtype=torch.float64))


def test_relative_pose_maps_world_points_consistently():
    gen = torch.Generator().manual_seed(3)
    E_t, E_s = random_pose(gen, 4), random_pose(gen, 4)
    X_world = torch.cat([torch.randn(4, 3, 1, generator=gen, dtype=torch.float64), torch.ones(4, 1, 1)], 1)
    torch.testing.assert_close(poses.relative_pose(E_t, E_s) @ (E_t @ X_world), E_s @ X_world)


def test_refine_translation_is_eq2_and_keeps_rotation():
    gen = torch.Generator().manual_seed(4)
    T_cp = random_pose(gen, 3)
    s = torch.tensor([[2.0], [0.5], [1.0]], dtype=torch.float64)
    dt = torch.tensor([[0.1, 0.0, 0.0], [0.0, -0.2, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    T = poses.refine_translation(T_cp, s, dt)
    torch.testing.assert_close(T[:, :3, :3], T_cp[:, :3, :3])
    torch.testing.assert_close(T[:, :3, 3], s * T_cp[:, :3, 3] + dt)
    torch.testing.assert_close(T[:, 3], T_cp[:, 3])


def test_compose_residual_with_identity_and_known_rotation():
    gen = torch.Generator().manual_seed(5)
    T_star = random_pose(gen, 2)
    eye = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    torch.testing.assert_close(poses.compose_residual(eye, T_star), T_star)
    T_r = poses.pose_from_axis_angle(torch.tensor([[0, 0.01, 0]] * 2, dtype=torch.float64),
                                     torch.zeros(2, 3, dtype=torch.float64))
    err = poses.rotation_error_deg(poses.compose_residual(T_r, T_star)[:, :3, :3], T_star[:, :3, :3])
    torch.testing.assert_close(err, torch.full((2,), math.degrees(0.01), dtype=torch.float64))


def make_K(batch, height, width, dtype=torch.float64):
    """(batch,4,4) pinhole K, f = 0.8 W, principal point at the image centre."""
    K = np.array([[0.8 * width, 0, (width - 1) / 2], [0, 0.8 * width, (height - 1) / 2], [0, 0, 1]])
    return torch.from_numpy(poses.homogeneous_K(K)).to(dtype).repeat(batch, 1, 1)


def test_backproject_then_project_returns_pixel_grid():
    B, H, W = 2, 6, 8
    K = make_K(B, H, W)
    depth = torch.rand(B, 1, H, W, dtype=torch.float64) + 0.5
    grid = poses.project(poses.backproject(depth, torch.linalg.inv(K)), K, torch.eye(4, dtype=torch.float64)[None],
                         H, W)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    expected = torch.stack([u / (W - 1) * 2 - 1, v / (H - 1) * 2 - 1], -1).expand(B, H, W, 2)
    torch.testing.assert_close(grid, expected, atol=1e-6, rtol=0)  # DEPTH_EPS in the division


def test_backproject_matches_pinhole_formula():
    H, W = 4, 5
    K = make_K(1, H, W)
    depth = torch.full((1, 1, H, W), 2.0, dtype=torch.float64)
    pts = poses.backproject(depth, torch.linalg.inv(K))  # (1,4,H*W)
    u, v = 3, 2  # pixel (row 2, column 3)
    fx, cx, cy = K[0, 0, 0], K[0, 0, 2], K[0, 1, 2]
    expected = torch.tensor([(u - cx) / fx * 2, (v - cy) / fx * 2, 2.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(pts[0, :, v * W + u], expected)


def test_warp_with_identity_pose_returns_the_image():
    B, H, W = 2, 12, 16
    K = make_K(B, H, W, torch.float32)
    img = torch.rand(B, 3, H, W)
    depth = torch.rand(B, 1, H, W) * 3 + 1
    out = poses.warp(img, depth, torch.eye(4).expand(B, 4, 4), K, torch.linalg.inv(K))
    torch.testing.assert_close(out, img, atol=1e-4, rtol=0)


def test_warp_with_pure_translation_shifts_by_the_disparity():
    # a fronto-parallel plane at depth Z; moving the camera by b along x shifts pixels by fx*b/Z.
    H, W, Z = 10, 20, 2.0
    K = make_K(1, H, W, torch.float64)
    fx = K[0, 0, 0].item()
    b = 2.0 * Z / fx  # exactly a 2-pixel shift
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, 0, 3] = b  # source-camera x = target x + b  ->  u_s = u_t + 2
    img = torch.arange(W, dtype=torch.float64).expand(1, 1, H, W).contiguous()
    out = poses.warp(img, torch.full((1, 1, H, W), Z, dtype=torch.float64), T, K, torch.linalg.inv(K))
    torch.testing.assert_close(out[..., :-2], img[..., 2:])


def test_warp_under_bf16_autocast_keeps_the_geometry_in_fp32():
    # exactly the fp32 warp of the same depth: in bf16 (8-bit mantissa) the coordinates would move by up to
    # 0.4% of their value, a pixel at u = 256
    B, H, W = 2, 24, 32
    K = make_K(B, H, W, torch.float32)
    img = torch.rand(B, 3, H, W, generator=torch.Generator().manual_seed(0))
    depth = (torch.rand(B, 1, H, W, generator=torch.Generator().manual_seed(1)) * 3 + 1).bfloat16()
    T = poses.pose_from_axis_angle(torch.tensor([[0.01, -0.02, 0.005]]).expand(B, 3),
                                   torch.tensor([[0.05, 0.01, -0.02]]).expand(B, 3))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = poses.warp(img, depth, T, K, torch.linalg.inv(K))
    reference = poses.warp(img, depth.float(), T, K, torch.linalg.inv(K))
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, reference, atol=0, rtol=0)


def test_rotation_error_resolves_small_angles_in_float32():
    aa = torch.tensor([[0.0, math.radians(0.01), 0.0]])
    err = poses.rotation_error_deg(poses.axis_angle_to_matrix(aa), torch.eye(3)[None])
    torch.testing.assert_close(err, torch.tensor([0.01]), rtol=1e-3, atol=0)


def test_rotation_and_translation_direction_errors():
    aa = torch.tensor([[0.0, 0.0, math.radians(10)]], dtype=torch.float64)
    R = poses.axis_angle_to_matrix(aa)
    torch.testing.assert_close(poses.rotation_error_deg(R, torch.eye(3, dtype=torch.float64)[None]),
                               torch.tensor([10.0], dtype=torch.float64))
    t_a, t_b = torch.tensor([[1.0, 0, 0]]), torch.tensor([[3.0, 3.0, 0]])
    torch.testing.assert_close(poses.translation_direction_error_deg(t_a, t_b), torch.tensor([45.0]))


def test_quaternion_matches_known_rotation_and_round_trips():
    half = math.sqrt(0.5)
    R = poses.quaternion_to_matrix([half, 0, 0, half])  # 90 degrees about z
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    gen = torch.Generator().manual_seed(6)
    for T in random_pose(gen, 10, rot_scale=1.5).numpy():
        np.testing.assert_allclose(poses.quaternion_to_matrix(poses.matrix_to_quaternion(T[:3, :3])), T[:3, :3],
                                   atol=1e-12)


def test_poses_txt_round_trip_and_errors(tmp_path):
    gen = torch.Generator().manual_seed(7)
    table = {f"{i:06d}.jpg": T for i, T in enumerate(random_pose(gen, 5, rot_scale=1.0).numpy())}
    path = tmp_path / "poses.txt"
    poses.write_poses_txt(path, table)
    back = poses.read_poses_txt(path)
    assert sorted(back) == sorted(table)
    for name in table:
        np.testing.assert_allclose(back[name], table[name], atol=1e-9)
    assert [p.name for p in tmp_path.iterdir()] == ["poses.txt"]  # no temporary file left behind
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        poses.read_poses_txt(tmp_path / "missing.txt")
    (tmp_path / "bad.txt").write_text("000000.jpg 1 0 0\n")
    with pytest.raises(ValueError, match="bad.txt:1"):
        poses.read_poses_txt(tmp_path / "bad.txt")


def test_geometry_imports_without_pycolmap():
    """Copying poses.py for its geometry needs torch alone: pycolmap is imported by the COLMAP functions only."""
    code = ("import sys; sys.modules['pycolmap'] = None\n"  # import pycolmap now raises ImportError
            "import poses, torch\n"
            "T = poses.pose_from_axis_angle(torch.zeros(1, 3), torch.ones(1, 3))\n"
            "assert torch.allclose(poses.invert_pose(T)[0, :3, 3], -torch.ones(3))\n"
            "try:\n    poses.image_size('x.jpg')\nexcept ImportError as e:\n    print(e)\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "pip install pycolmap" in done.stdout
