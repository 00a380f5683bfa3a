"""Point clouds of posed frames (poses.fuse_depths and its parts, train.run_cloud), against references: planes and
rendered rooms whose geometry is known exactly, hand-computed voxel means, COLMAP's points against GT depth."""
import argparse
import dataclasses
import os

import numpy as np
import pytest
import torch

import data
import gasmono
import poses
import train

H, W = 64, 96  # tiny renders, at the network size of the run test
COLMAP_UNIT = 2.5  # the sequences' "COLMAP" frame of the GT-posed tests: the GT world scaled by this
SPARSE_STRIDE = 8  # GT-posed tests: one COLMAP-like point every 8 pixels
GT_TOLERANCE = 0.02  # GT-posed tests: the nearest pixel's GT depth on a 64x96 map of slanted walls is within 2%


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def plane_depth(n, c, K, height, width):
    """z-depth (H,W) of the plane n . X = c in the camera: X = d K^-1 p, so d = c / (n . K^-1 p)."""
    rays = np.linalg.inv(K) @ poses.pixel_grid(height, width, torch.float64, "cpu").numpy()  # (3,H*W)
    return (c / (n @ rays)).reshape(height, width)


def random_pose(rng):
    """A cam_from_world pose (4,4): a random rotation and translation."""
    axis_angle = torch.from_numpy(rng.normal(size=(1, 3)))
    E = np.eye(4)
    E[:3, :3] = poses.axis_angle_to_matrix(axis_angle)[0].numpy()
    E[:3, 3] = rng.normal(size=3)
    return E


def test_a_plane_at_known_depth_backprojects_to_that_plane():
    """Reference: the plane n . X_cam = c is, in the world (X_cam = R X + t), the plane (R^T n) . X = c - n . t;
    each point projects back to its own pixel."""
    rng = np.random.default_rng(0)
    K = np.array([[70.0, 0, 40.3], [0, 75.0, 30.8], [0, 0, 1]])  # principal point off the centre, fx != fy
    n = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])  # tilted 21 degrees
    depth = plane_depth(n, 2.0, K, H, W)
    E = random_pose(rng)
    world = poses.depth_to_world(depth, K, E)  # (H*W,3)
    R, t = E[:3, :3], E[:3, 3]
    np.testing.assert_allclose(world @ (R.T @ n), 2.0 - n @ t, atol=1e-9)
    cam = world @ R.T + t  # (H*W,3)
    np.testing.assert_allclose(cam[:, 2], depth.reshape(-1), rtol=1e-12)
    pixels = (cam @ K.T)[:, :2] / cam[:, 2:]
    np.testing.assert_allclose(pixels, poses.pixel_grid(H, W, torch.float64, "cpu").numpy()[:2].T, atol=1e-9)


def test_voxel_thinning_means_each_cube_and_merges_thinned_clouds_exactly():
    """Reference by hand: voxel [0, 1)^3 holds (0.1, 0.2, 0.3) and (0.5, 0.6, 0.7); voxel [1, 2) x [0, 1)^2 holds
    (1.5, 0.5, 0.5)."""
    points = np.array([[0.1, 0.2, 0.3], [1.5, 0.5, 0.5], [0.5, 0.6, 0.7]])
    colours = np.array([[0, 0, 0], [9, 9, 9], [100, 50, 10]])
    thinned, mean_colours, counts = poses.voxel_thin(points, colours, 1.0)
    np.testing.assert_allclose(thinned, [[0.3, 0.4, 0.5], [1.5, 0.5, 0.5]])
    np.testing.assert_allclose(mean_colours, [[50, 25, 5], [9, 9, 9]])
    np.testing.assert_array_equal(counts, [2, 1])
    rng = np.random.default_rng(1)
    cloud, rgb = rng.uniform(-2, 2, (5000, 3)), rng.uniform(0, 255, (5000, 3))
    whole = poses.voxel_thin(cloud, rgb, 0.3)
    halves = [poses.voxel_thin(cloud[part], rgb[part], 0.3) for part in (slice(0, 2000), slice(2000, None))]
    points, colours, weights = (np.concatenate(arrays) for arrays in zip(*halves))
    merged = poses.voxel_thin(points, colours, 0.3, weights)
    for a, b in zip(whole, merged):
        np.testing.assert_allclose(a, b, rtol=1e-12)


def test_the_scale_is_the_median_ratio_of_colmap_depths_to_the_depth_at_their_pixels():
    rng = np.random.default_rng(2)
    depths = [rng.uniform(1, 4, (H, W)) for _ in range(3)]
    sparse = []
    for depth in depths:
        u, v = rng.integers(0, W, 200), rng.integers(0, H, 200)
        z = 3.7 * depth[v, u]
        z[:60] *= rng.uniform(0.2, 5, 60)  # 30% outliers (mismatched points)
        outside = np.array([[-3.0, 5, 1], [W + 2.0, 5, 1]])  # beyond the map: left out
        sparse.append(np.vstack([np.column_stack([u + rng.uniform(-0.4, 0.4, 200), v, z]), outside]))
    scale, used = poses.sparse_depth_scale(depths, sparse)
    assert used == 600 and scale == pytest.approx(3.7, rel=0.02)
    with pytest.raises(poses.InputError, match="no COLMAP point"):
        poses.sparse_depth_scale(depths, [s[-2:] for s in sparse])


def step_view(ramp_px):
    """A wall at 3 m with a nearer square at 1 m, the edge blended linearly over ramp_px pixels (as a network's
    depth is), seen from the identity pose; COLMAP's points are its exact depths."""
    K = np.array([[80.0, 0, (W - 1) / 2], [0, 80.0, (H - 1) / 2], [0, 0, 1]])
    v, u = np.mgrid[:H, :W]
    distance = np.maximum(np.abs(u - W / 2), np.abs(v - H / 2)) - 16  # < 0 inside the square
    near = np.clip(0.5 - distance / ramp_px, 0, 1)  # 1 inside, 0 outside, a ramp between
    depth = 1 / (near / 1.0 + (1 - near) / 3.0)  # blended in disparity
    sparse = np.column_stack([u.ravel(), v.ravel(), depth.ravel()])[::SPARSE_STRIDE]
    return poses.DepthView(np.zeros((H, W, 3), np.uint8), depth, K, np.eye(4), sparse)


def test_pixels_near_a_depth_edge_are_dropped_so_that_no_point_flies_between_the_surfaces():
    view = step_view(ramp_px=4)
    fused = poses.fuse_depths([view], min_views=0)  # one view: no other to agree with
    unmasked = poses.fuse_depths([view], max_incidence_deg=90, min_views=0)  # tan(90 deg): no pixel is that steep
    flying = lambda cloud: ((cloud.points[:, 2] > 1.05) & (cloud.points[:, 2] < 2.85)).sum()  # noqa: E731
    assert flying(unmasked) > 50 and flying(fused) == 0
    assert fused.kept > 0.8 * fused.pixels  # only the edge's neighbourhood goes
    n = np.array([np.sin(np.radians(45)), 0, np.cos(np.radians(45))])  # seen at 14 to 76 degrees: no edge
    slanted = plane_depth(n, 2.0, view.K, H, W)
    assert poses.depth_edge_mask(slanted, view.K[0, 0]).all()


def gt_view(sequence, frame, unit=COLMAP_UNIT):
    """DepthView of a rendered frame with its GT depth and pose, in a frame `unit` x the GT world (as COLMAP's
    arbitrary scale); its COLMAP-like points: every SPARSE_STRIDE-th pixel at its depth in that unit."""
    depth = sequence.depths[frame].astype(np.float64)  # (H,W) metres
    E = sequence.poses[frame].copy()
    E[:3, 3] *= unit
    v, u = np.mgrid[:depth.shape[0], :depth.shape[1]]
    sparse = np.column_stack([u.ravel(), v.ravel(), unit * depth.ravel()])[::SPARSE_STRIDE]
    return poses.DepthView(sequence.images[frame], depth, sequence.K, E, sparse)


@pytest.fixture(scope="module")
def room():
    seed = [0, 3]
    return data.render_sequence(seed, 5, H, W), data.sample_room(np.random.default_rng(seed))  # render's own draw


ON_SURFACE_M = 0.005  # the cloud benchmark's reference: GT depth back-projected with GT poses lies on the faces


def test_gt_depth_back_projected_with_gt_poses_lies_on_the_rooms_faces(room):
    """What benchmarks/cloud.py's reference rests on: data.sample_room drawn from a room's seed is the room
    render_sequence drew, and its GT depth and poses put every pixel on its faces."""
    sequence, geometry = room
    for depth, E in zip(sequence.depths, sequence.poses):
        points = poses.depth_to_world(depth, sequence.K, E)  # (H*W,3) metres
        assert data.distance_to_room(points, geometry).max() < ON_SURFACE_M


def test_two_views_of_a_room_with_gt_depth_and_poses_fuse_to_points_that_agree_within_a_voxel(room):
    sequence, geometry = room
    views = [gt_view(sequence, 0), gt_view(sequence, 4)]  # about 50 cm and 10 degrees apart
    fused = poses.fuse_depths(views, min_views=1)
    assert fused.scale == pytest.approx(COLMAP_UNIT, rel=1e-6)
    off = data.distance_to_room(fused.points / COLMAP_UNIT, geometry)  # (N,) metres
    assert np.quantile(off, 0.99) < fused.voxel / COLMAP_UNIT / 2
    first, second = (poses.fuse_depths([view], min_views=0) for view in views)
    assert first.voxel == pytest.approx(fused.voxel, rel=0.05)  # the same voxel within the sparse points' medians
    # the first view's points that the second camera sees (in its image, at its GT depth)
    E, K = views[1].E, views[1].K
    cam = first.points.astype(np.float64) @ E[:3, :3].T + E[:3, 3]  # (N,3)
    uv = np.round((cam @ K.T)[:, :2] / cam[:, 2:]).astype(int)
    inside = (cam[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    seen = inside.copy()
    seen[inside] = np.abs(COLMAP_UNIT * sequence.depths[4][uv[inside, 1], uv[inside, 0]] / cam[inside, 2] - 1) < 0.02
    assert seen.mean() > 0.5  # the views overlap
    nearest = torch.cdist(torch.from_numpy(first.points[seen]).double(),
                          torch.from_numpy(second.points).double()).min(1).values.numpy()  # (S,)
    assert np.median(nearest) < fused.voxel / 2 and np.quantile(nearest, 0.95) < fused.voxel


def off_the_room(cloud, geometry):
    """The share of a cloud's points (in COLMAP_UNIT x metres) farther than a voxel from the room's faces."""
    return (data.distance_to_room(cloud.points / COLMAP_UNIT, geometry) > cloud.voxel / COLMAP_UNIT).mean()


def gt_depths(views):
    """The views' depth maps in COLMAP's unit, as fuse_depths scales them, with their K and E."""
    return [COLMAP_UNIT * v.depth for v in views], [v.K for v in views], [v.E for v in views]


def test_two_views_with_gt_depth_and_poses_agree_wherever_one_sees_the_others_points_and_are_kept(room):
    """Reference by hand: view 0's GT points projected into view 1 with the pinhole model; with GT depth and poses,
    view 1's depth agrees with theirs wherever they land in its image (but where view 1 sees something in front)."""
    sequence, geometry = room
    views = [gt_view(sequence, 0), gt_view(sequence, 1)]
    depths, Ks, Es = gt_depths(views)
    counts = poses.consistent_views(depths, Ks, Es, 0, 1, GT_TOLERANCE)  # (H,W)
    cam = poses.depth_to_world(depths[0], Ks[0], Es[0]) @ Es[1][:3, :3].T + Es[1][:3, 3]  # (H*W,3) in view 1
    uv = np.round(cam[:, :2] / cam[:, 2:] * [Ks[1][0, 0], Ks[1][1, 1]] + [Ks[1][0, 2], Ks[1][1, 2]])  # (H*W,2)
    inside = (cam[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    agree = counts.reshape(-1) == 1
    assert counts.max() == 1 and not (agree & ~inside).any() and inside.mean() > 0.8
    assert agree.sum() > 0.98 * inside.sum()
    fused = poses.fuse_depths(views, min_views=1, neighbours=1, tolerance=GT_TOLERANCE)
    back = poses.consistent_views(depths, Ks, Es, 1, 1, GT_TOLERANCE)  # view 1's pixels that view 0 sees
    assert fused.consistent_kept == agree.sum() + (back >= 1).sum() and fused.kept > 0.8 * fused.pixels
    off = data.distance_to_room(fused.points / COLMAP_UNIT, geometry)  # (N,) metres
    assert np.quantile(off, 0.99) < fused.voxel / COLMAP_UNIT / 2


def test_a_view_with_wrong_depth_is_dropped_where_it_is_wrong(room):
    """Four GT views, the third's depth 15% too far on its left half (its COLMAP points stay right): that half finds
    no other view to agree with and no point of it is fused; without the check its points float off the walls."""
    sequence, geometry = room
    views = [gt_view(sequence, frame) for frame in range(4)]
    wrong = views[2].depth.copy()
    wrong[:, :W // 2] *= 1.15
    views[2] = views[2]._replace(depth=wrong)
    depths, Ks, Es = gt_depths(views)
    counts = poses.consistent_views(depths, Ks, Es, 2, 3, GT_TOLERANCE)  # (H,W)
    assert (counts[:, :W // 2] >= 2).mean() < 0.01 and (counts[:, W // 2:] >= 2).mean() > 0.8
    checked, unchecked = (poses.fuse_depths(views, min_views=needed, tolerance=GT_TOLERANCE, scale_sigma=None)
                          for needed in (2, 0))  # no scale field: it would take the wrong half to its right points
    assert checked.scale == pytest.approx(COLMAP_UNIT, rel=1e-6)  # 3 of 4 views' points see the GT unit
    assert off_the_room(checked, geometry) < 0.005 and off_the_room(unchecked, geometry) > 0.05
    assert checked.min_views == 2 and checked.tolerance == GT_TOLERANCE
    assert checked.kept <= min(checked.consistent_kept, checked.edge_kept) and checked.kept < 0.9 * checked.pixels


def test_a_scale_per_keyframe_recovers_known_scales_a_step_and_a_frame_with_wrong_points():
    """Reference: 12 frames whose depth maps are COLMAP's depth / 2 (frames 0-5) and / 3 (frames 6-11), 30% of
    the points of each frame mismatched, and every point of frame 3 wrong (x 5): the running median over 3 frames
    gives each its scale, the step kept, frame 3 outvoted; one scale for the sequence misses half the frames by a
    third."""
    rng = np.random.default_rng(5)
    truth = np.where(np.arange(12) < 6, 2.0, 3.0)  # (F,)
    depths, sparse = [rng.uniform(1, 4, (H, W)) for _ in truth], []
    for frame, (depth, scale) in enumerate(zip(depths, truth)):
        u, v = rng.integers(0, W, 80), rng.integers(0, H, 80)
        z = scale * depth[v, u]
        z[:24] *= rng.uniform(0.2, 5, 24)  # mismatched points
        sparse.append(np.column_stack([u, v, 5 * z if frame == 3 else z]))
    scales, used = poses.keyframe_depth_scales(depths, sparse, window=3)
    np.testing.assert_allclose(scales, truth, rtol=0.03)
    assert used == 12 * 80
    one, _ = poses.sparse_depth_scale(depths, sparse)
    assert (np.abs(one / truth - 1) > 0.3).sum() >= 6
    sparse[5:8] = [s[:0] for s in sparse[5:8]]  # frames 5-7 without points: frame 6's window has none
    with pytest.raises(poses.InputError, match=r"keyframes \[6\] \(in path order\) have no scale"):
        poses.keyframe_depth_scales(depths, sparse, window=3)


def test_fusing_two_views_with_their_own_scales_puts_both_on_the_room(room):
    """Two GT views whose depth maps are off by known factors (/ 2 and / 3, COLMAP's points right): one scale per
    keyframe finds both and their points lie on the room's faces; one scale for both misplaces one of them."""
    sequence, geometry = room
    views = [gt_view(sequence, 0), gt_view(sequence, 1)]
    views = [view._replace(depth=view.depth / factor) for view, factor in zip(views, (2.0, 3.0))]
    own = poses.fuse_depths(views, min_views=0, scale_window=1, scale_sigma=None)
    np.testing.assert_allclose(own.scales, [2 * COLMAP_UNIT, 3 * COLMAP_UNIT], rtol=1e-6)
    one = poses.fuse_depths(views, min_views=0, scale_window=None, scale_sigma=None)
    assert off_the_room(own, geometry) < 0.005 and off_the_room(one, geometry) > 0.3


def test_the_scale_field_at_a_lone_point_is_its_ratio_shrunk_by_the_prior():
    """Reference by hand: one observation, ratio r at pixel p: log s(p) = log scale + (log r - log scale) / (1 + prior)
    there, and at distance d the weight exp(-d^2 / (2 sigma^2)) in place of 1."""
    depth = np.full((H, W), 2.0)
    sparse = np.array([[40.0, 20.0, 2.0 * 3.3]])  # ratio 3.3 at (u, v) = (40, 20)
    field = poses.scale_field(depth, sparse, 3.0, 2.0, prior=0.5)  # (H,W)
    assert field[20, 40] == pytest.approx(3.0 * np.exp(np.log(3.3 / 3.0) / 1.5), rel=1e-12)
    w = np.exp(-(3 ** 2 + 4 ** 2) / (2 * 2.0 ** 2))  # (u, v) = (43, 24): 5 pixels away
    assert field[24, 43] == pytest.approx(3.0 * np.exp(w * np.log(3.3 / 3.0) / (w + 0.5)), rel=1e-12)
    assert field[60, 0] == pytest.approx(3.0, rel=1e-12)  # far from the point: the keyframe's scale
    assert (poses.scale_field(depth, sparse[:0], 3.0, 2.0) == 3.0).all()  # no point: the keyframe's scale


def test_the_scale_field_recovers_a_known_scale_across_the_image_and_leaves_out_outliers():
    """Reference: depth maps that are COLMAP's depth / (3 exp(0.2 (x - 1/2))), x = u / W, known at every other pixel;
    the field recovers the factor within its prior's pull (sum w ~ 2 pi sigma^2 / 4 per pixel, against 0.5) away
    from the image's sides, and 10% of the points off by x 0.2-5 (mismatches) change nothing."""
    rng = np.random.default_rng(6)
    depth = rng.uniform(1, 4, (H, W))
    v, u = np.mgrid[0:H:2, 0:W:2]
    truth = 3.0 * np.exp(0.2 * (np.arange(W) / W - 0.5))  # (W,) the factor per column
    sparse = np.column_stack([u.ravel(), v.ravel(), (truth[u] * depth[v, u]).ravel()])  # (M,3)
    sigma = poses.SCALE_FIELD_SIGMA * W
    field = poses.scale_field(depth, sparse, 3.0, sigma)  # (H,W)
    inner = slice(int(3 * sigma), -int(3 * sigma))
    np.testing.assert_allclose(field[inner, inner], np.broadcast_to(truth, (H, W))[inner, inner], rtol=0.01)
    assert np.abs(field[inner, inner] / truth[inner] - 1).max() < 0.1 * np.abs(truth[inner] / 3.0 - 1).max()
    wrong = sparse.copy()
    bad = rng.choice(len(wrong), len(wrong) // 10, replace=False)
    wrong[bad, 2] *= rng.choice([0.2, 5.0], len(bad))
    np.testing.assert_allclose(poses.scale_field(depth, wrong, 3.0, sigma), poses.scale_field(
        depth, np.delete(sparse, bad, 0), 3.0, sigma), rtol=1e-12)


def test_a_depth_map_wrong_across_the_image_is_put_on_the_room_by_its_scale_field(room):
    """Two GT views whose depth maps are off by a factor growing from 0.85 to 1.15 across the image, COLMAP's points
    right at every pixel: with the scale field their points lie on the room's faces and the views agree; with a
    scale per keyframe alone they do not."""
    sequence, geometry = room
    tilt = np.linspace(0.85, 1.15, W)  # (W,)
    views = []
    for frame in (0, 1):
        view = gt_view(sequence, frame)
        v, u = np.mgrid[:H, :W]
        sparse = np.column_stack([u.ravel(), v.ravel(), COLMAP_UNIT * view.depth.ravel()])  # (H*W,3)
        views.append(view._replace(depth=view.depth * tilt, sparse=sparse))
    field, plain = (poses.fuse_depths(views, min_views=0, scale_sigma=sigma)
                    for sigma in (poses.SCALE_FIELD_SIGMA, None))
    assert off_the_room(field, geometry) < 0.01 and off_the_room(plain, geometry) > 0.3
    assert field.field_range[0] < 0.9 and field.field_range[1] > 1.1  # it undid the tilt, per pixel
    checked = poses.fuse_depths(views, neighbours=1, min_views=1)
    assert checked.kept > 0.7 * checked.pixels


def test_a_ply_written_and_read_back_gives_the_same_points_and_colours(tmp_path):
    rng = np.random.default_rng(3)
    points = rng.normal(size=(1000, 3)).astype(np.float32)
    colours = rng.integers(0, 256, (1000, 3), dtype=np.uint8)
    path = tmp_path / "cloud.ply"
    poses.write_ply(str(path), points, colours, comments=("a test cloud",))
    raw = path.read_bytes()
    header = raw[:raw.index(b"end_header\n")].decode().splitlines()
    assert header == ["ply", "format binary_little_endian 1.0", "comment a test cloud", "element vertex 1000",
                      "property float x", "property float y", "property float z", "property uchar red",
                      "property uchar green", "property uchar blue"]
    assert len(raw) == raw.index(b"end_header\n") + len(b"end_header\n") + 1000 * 15
    read_points, read_colours = poses.read_ply(str(path))
    np.testing.assert_array_equal(read_points, points)
    np.testing.assert_array_equal(read_colours, colours)
    (tmp_path / "cut.ply").write_bytes(raw[:-7])
    with pytest.raises(poses.InputError, match="cut.ply: cut off"):
        poses.read_ply(str(tmp_path / "cut.ply"))
    (tmp_path / "ascii.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(poses.InputError, match="ascii.ply: not a PLY of the layout"):
        poses.read_ply(str(tmp_path / "ascii.ply"))


def test_colmap_saves_its_points_at_their_pixels_and_depths(tmp_path):
    """Reference: the renderer's GT depth at each saved point's pixel; COLMAP's unit is one factor for the whole
    sequence, so z / GT depth is the same for every point (within COLMAP's own error)."""
    sequence = data.render_sequence([0, 100], 12, 128, 192)
    data.write_sequence(tmp_path / "room", sequence)
    out = str(tmp_path / "colmap" / "room")
    K = sequence.K
    table, _ = poses.folder_poses(str(tmp_path / "room"), out, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
                                  poses.ColmapOptions(num_threads=1))
    sparse = poses.read_sparse_depths(os.path.join(out, poses.SPARSE_NAME))
    assert sorted(sparse) == sorted(table) and not os.path.exists(os.path.join(out, poses.WORKDIR_NAME))
    ratios = []
    for name, uvz in sparse.items():
        assert len(uvz) >= poses.MIN_FRAME_POINTS
        u, v = np.round(uvz[:, 0]).astype(int), np.round(uvz[:, 1]).astype(int)
        ratios.append(uvz[:, 2] / sequence.depths[int(name[:6])][v, u])
    low, high = np.quantile(np.concatenate(ratios), [0.1, 0.9])
    assert high / low < 1.05


def write_posed_folder(root, sequence, without=()):
    """A folder of frames with COLMAP's files from GT (<root>/frames, <root>/colmap/frames: poses of every frame
    but `without`, the intrinsics, the points of gt_view) -> the frame folder."""
    frames = root / "frames"
    frames.mkdir(parents=True)
    for index, rgb in enumerate(sequence.images):
        data.write_image(frames / data.image_name(index), rgb[..., ::-1])
    out_dir = poses.scene_output_dir(str(root), "frames")
    names = [data.image_name(i) for i in range(len(sequence.images)) if data.image_name(i) not in without]
    views = {name: gt_view(sequence, int(name[:6])) for name in names}
    os.makedirs(out_dir)
    poses.write_poses_txt(os.path.join(out_dir, poses.POSES_NAME), {n: view.E for n, view in views.items()})
    K = sequence.K
    poses.write_intrinsics_txt(os.path.join(out_dir, poses.INTRINSICS_NAME), (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    poses.write_sparse_depths(os.path.join(out_dir, poses.SPARSE_NAME), {n: view.sparse for n, view in views.items()})
    return frames


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """An untrained ResNet-18 depth network (preset a) saved as a weights folder at the frames' size."""
    folder = str(tmp_path_factory.mktemp("weights"))
    cfg = train.make_config(dict(preset="a", height=H, width=W, data_path=folder))
    nets = train.build_nets(cfg, train.PRESETS["a"], depth_only=True)
    gasmono.save_model_folder(folder, train.checkpoint_modules(nets), H, W)
    train.write_json(os.path.join(folder, "config.json"), dataclasses.asdict(cfg))
    return folder, cfg


def test_a_frame_without_a_pose_is_skipped_with_a_note_naming_it(room, weights, tmp_path, capsys):
    sequence, _ = room
    frames = write_posed_folder(tmp_path, sequence, without=("000002.jpg",))
    folder, cfg = weights
    cfg = dataclasses.replace(cfg, load_weights_folder=folder)
    cloud, picture = train.run_cloud(cfg, torch.device("cpu"), str(frames), str(tmp_path / "out"))
    printed = capsys.readouterr().out
    assert "1 of 5 frames have no COLMAP pose and are skipped: 000002.jpg" in printed
    assert "points from 4 frames; depth x " in printed and " per keyframe (" in printed and "s the fusion)" in printed
    assert " MB beyond the " in printed and " MB the process held before" in printed
    check = (f"cloud: of {4 * H * W} pixels, ", f" seen at their depth (within {100 * poses.DEPTH_TOLERANCE:g}%) by "
             f"{poses.MIN_CONSISTENT_VIEWS} or more of the keyframes {poses.CHECK_NEIGHBOURS} or fewer away along the "
             f"path; ", " away from depth edges; ", " both, fused\n")
    assert all(part in printed for part in check), printed
    points, colours = poses.read_ply(cloud)
    assert f"cloud: {len(points)} points from 4 frames" in printed  # the file holds what the run says it fused
    assert len(points) > 100 and colours.dtype == np.uint8 and os.path.getsize(picture) > 10_000


def test_the_command_fuses_with_a_scale_field_per_keyframe(room, weights, tmp_path):
    """run_cloud's PLY is poses.fuse_depths of the network's views, a scale field per keyframe (its defaults), not
    one scale per keyframe alone."""
    sequence, _ = room
    frames = write_posed_folder(tmp_path, sequence)
    folder, cfg = weights
    cfg = dataclasses.replace(cfg, load_weights_folder=folder)
    points = poses.read_ply(train.run_cloud(cfg, torch.device("cpu"), str(frames), str(tmp_path / "out"))[0])[0]
    views = train.cloud_views(train.load_depth_net(cfg, torch.device("cpu")), str(frames), cfg, torch.device("cpu"))[1]
    fused = poses.fuse_depths(views)
    np.testing.assert_allclose(points, fused.points, atol=1e-5)
    assert fused.scale_window == poses.SCALE_WINDOW and fused.scale_sigma == poses.SCALE_FIELD_SIGMA
    assert np.ptp(fused.scales) > 0 and fused.field_range[1] / fused.field_range[0] > 1.01  # an untrained net's
    assert len(poses.fuse_depths(views, scale_sigma=None).points) != len(points)


@pytest.mark.skipif(not os.path.exists(train.PROC_CLEAR_REFS), reason="the peak's reset needs Linux's /proc")
def test_the_peak_memory_after_a_reset_measures_what_follows():
    held = train.reset_peak_memory()
    block = np.ones(200 * 2 ** 20 // 8)  # 200 MB, touched
    peak = train.resident_mb("VmHWM")
    del block
    assert 190 < peak - held < 260
    held = train.reset_peak_memory()
    assert train.resident_mb("VmHWM") - held < 10  # the 200 MB freed: the reset forgets them


def test_predict_with_cloud_writes_the_depth_and_the_cloud_of_a_posed_folder(room, weights, tmp_path, capsys):
    sequence, _ = room
    frames = write_posed_folder(tmp_path, sequence)
    out = tmp_path / "out"
    assert train.main(["--predict", str(frames), "--load_weights_folder", weights[0], "--out", str(out),
                       "--cloud"]) == 0
    assert f"point cloud: {out / train.CLOUD_NAME} (picture: {out / train.CLOUD_PICTURE})" in capsys.readouterr().out
    assert len(poses.read_ply(str(out / train.CLOUD_NAME))[0]) > 1000
    assert sorted(os.listdir(out)) == sorted([train.CLOUD_NAME, train.CLOUD_PICTURE] + [
        f"{i:06d}_{kind}" for i in range(len(sequence.images)) for kind in ("depth.png", "disp.jpeg")])


@pytest.mark.parametrize("target", ["an image", "training"])
def test_cloud_without_a_frame_folder_is_a_one_line_error(room, weights, tmp_path, capsys, target):
    sequence, _ = room
    frames = write_posed_folder(tmp_path, sequence)
    argv = ["--predict", str(frames / "000000.jpg"), "--load_weights_folder", weights[0], "--out", str(tmp_path)] \
        if target == "an image" else ["--data_path", str(tmp_path)]
    assert train.main(argv + ["--cloud"]) == 1
    assert capsys.readouterr().err.strip() == ("train.py: error: --cloud fuses the frames of a --predict FOLDER "
                                               "that has COLMAP poses; --data video writes "
                                               "<log_dir>/<model_name>/cloud.ply without it")


def test_a_folder_without_colmap_files_names_the_command_that_writes_them(room, weights, tmp_path):
    sequence, _ = room
    frames = write_posed_folder(tmp_path, sequence)
    os.remove(os.path.join(poses.scene_output_dir(str(tmp_path), "frames"), poses.SPARSE_NAME))
    with pytest.raises(train.ConfigError, match=f"no {poses.SPARSE_NAME} in .*: run `python poses.py --data folder "
                                                f"--data_path {frames}`"):
        train.cloud_inputs(str(frames))


def test_the_benchmarks_geometry_recovers_a_known_similarity_and_measures_distances_and_coverage_exactly():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(12, 3))
    R = random_pose(rng)[:3, :3]
    s, R_fit, t = poses.align_similarity(src, 0.37 * src @ R.T + [1.0, -2.0, 0.5])
    assert s == pytest.approx(0.37, rel=1e-9) and np.allclose(R_fit, R, atol=1e-9) and np.allclose(t, [1, -2, 0.5])
    room = data.Room(lo=np.array([[0.0, 0, 0], [1, 1, 0]]), hi=np.array([[4.0, 3, 2.5], [2, 2, 1]]), textures=[],
                     light=np.zeros(3))
    points = np.array([[0.5, 1.5, 1.2],  # 0.5 m from the wall x = 0
                       [1.5, 1.5, 1.3],  # 0.3 m above the box's top
                       [1.5, 1.5, 0.8],  # inside the box, 0.2 m below its top
                       [2.5, 2.5, 1.5]])  # 0.5 m from the wall y = 3, 0.87 m from the box's nearest corner
    np.testing.assert_allclose(data.distance_to_room(points, room), [0.5, 0.3, 0.2, 0.5], atol=1e-12)
    cloud, queries = rng.uniform(0, 1, (5000, 3)), rng.uniform(-0.2, 1.2, (2000, 3))
    nearest = torch.cdist(torch.from_numpy(queries), torch.from_numpy(cloud)).min(1).values.numpy()  # (2000,)
    covered = poses.within_radius(queries, cloud, 0.05)
    np.testing.assert_array_equal(covered, nearest <= 0.05)
    assert 0.2 < covered.mean() < 0.9  # both kinds of query occur


def test_the_benchmark_names_a_clip_the_command_cannot_train_on_and_goes_on(monkeypatch, capsys):
    from benchmarks import cloud as bench
    scored = ({"trained": {"accuracy": 0.05, "completeness": 0.6}, "constant": {"accuracy": 0.2, "completeness": 0.1}},
              dict(frames="140/150", minutes=1.0, focal_error=0.01, centre_fit_m=0.02, voxel_m=0.04, gt_scale_error=0.0))

    def run_room(k, args, flags):
        if k == 0:
            raise SystemExit("train.py --data video ... failed (its error is above)")
        return scored

    monkeypatch.setattr(bench, "run_room", run_room)
    bench.rooms_table(argparse.Namespace(rooms=2, first_room=0), [])
    out = capsys.readouterr().out
    assert "room_0 left out: train.py --data video ... failed" in out
    assert "| room_1 | 140/150 |" in out and "rooms scored: 1 of 2; left out: room_0" in out


def test_the_benchmark_films_the_room_it_scores_against_walking_as_a_hand_does():
    """data.render_clip draws data.sample_room first, so the room the benchmark scores against (drawn again from the
    seed) is the one filmed: the GT depth of its frames lies on that room's faces. The camera walks at a person's pace,
    keeps data.WALL_MARGIN from the walls and points at the room's middle within 3 x data.PAN_DEG."""
    from benchmarks import cloud as bench
    seed, frames = [bench.ROOM_SEED, 0], 2 * data.CLIP_FPS  # 2 s
    sequence = data.render_clip(seed, frames, 24, 32)
    room = data.sample_room(np.random.default_rng(seed))
    on_room = [data.distance_to_room(poses.depth_to_world(d, sequence.K, E), room).max()
               for d, E in zip(sequence.depths, sequence.poses)]
    assert max(on_room) < 1e-3
    centres = poses.camera_centres(sequence.poses)  # (F,3)
    speed = np.linalg.norm(np.diff(centres, axis=0), axis=1) * data.CLIP_FPS  # (F-1,) m/s
    low, high = data.WALK_SPEED_RANGE
    assert low * (1 - data.SPEED_VARIATION) <= speed.min() and speed.max() <= high * (1 + data.SPEED_VARIATION)
    assert (centres[:, :2] >= data.WALL_MARGIN).all() and (centres[:, :2] <= room.size[:2] - data.WALL_MARGIN).all()
    forward = sequence.poses[:, 2, :3]  # (F,3) the camera's z axis in the world
    to_middle = room.size[:2] / 2 - centres[:, :2]  # (F,2)
    lengths = np.linalg.norm(forward[:, :2], axis=1) * np.linalg.norm(to_middle, axis=1)  # (F,)
    cos = (forward[:, :2] * to_middle).sum(1) / lengths  # (F,)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 3 * data.PAN_DEG
