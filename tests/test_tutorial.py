"""The readings the tutorial notebooks plot (notebooks/tutorial.py): a depth map's spread, one pair's photometric
error (Eq. 1, 4), Algorithm 1's label against the prediction per pixel, and notebook 10's clip views and cloud
scores, each against a reference."""
import numpy as np
import pytest
import torch

import data
import losses
import poses
import train
from notebooks import tutorial

SIZE = 64

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def test_depth_spread_is_std_over_mean():
    depth = np.array([[1.0, 3.0], [1.0, 3.0]])
    assert tutorial.depth_spread(depth) == pytest.approx(0.5)
    assert tutorial.depth_spread(np.full((4, 4), 2.0)) == 0.0


def test_pair_error_without_motion_is_the_unwarped_error(tmp_path):
    """With the identity pose every pixel samples itself at any depth: the error of the unwarped source."""
    data.write_synthetic_dataset(str(tmp_path), scenes=1, frames=4, height=SIZE, width=SIZE, seed=1)
    item = data.MonoDataset(str(tmp_path), [("scene_000", 1, "l")], SIZE, SIZE, frame_ids=(0, 1))[0]
    unwarped = losses.photometric_error(item["images"][1:2], item["images"][:1]).mean().item()
    identity = torch.eye(4)[None]  # (1,4,4)
    assert tutorial.pair_error(item, identity, 3.0) == pytest.approx(unwarped, abs=1e-5)
    assert tutorial.pair_error(item, item["T_gt"]) < unwarped  # the true pose and depth explain the motion


def test_label_gain_averages_to_label_errors():
    """Its mean over the coarser-won pixels is tutorial.label_errors' label - prediction; NaN where scale 0 won."""
    cfg = train.make_config(dict(preset="g", height=SIZE, width=SIZE))
    torch.manual_seed(0)
    gt = 1.0 + 3.0 * torch.rand(2, 1, SIZE, SIZE)  # (2,1,H,W) metres
    disps = [torch.rand(2, 1, SIZE, SIZE).clamp(0.05, 0.95) for _ in range(4)]  # 4 x (2,1,H,W) sigmoid disparity
    winner = torch.randint(0, 4, (2, 1, SIZE, SIZE))  # (2,1,H,W)
    best = torch.stack(disps).gather(0, winner[None])[0]  # (2,1,H,W) the winning scale's disparity
    gain = tutorial.label_gain(disps, best, winner, gt, cfg)
    pred, label, share = tutorial.label_errors(disps, best, winner, gt, cfg)
    assert torch.isnan(gain[winner == 0]).all() and not torch.isnan(gain[winner > 0]).any()
    assert gain[winner > 0].mean().item() == pytest.approx(label - pred, abs=1e-5)
    assert share == pytest.approx((winner > 0).float().mean().item())


def clip_and_views(frames=12, every=3):
    """A short rendered clip at 32x48 and its keyframes as notebook 10 degrades them."""
    sequence = data.render_clip([0, 3], frames, 32, 48)
    keyframes = np.arange(0, frames, every)
    return sequence, keyframes, tutorial.network_like_views(sequence, keyframes, seed=0)


def test_network_like_views_put_colmaps_points_and_poses_in_its_unit_and_the_depth_off_by_a_smooth_field():
    """Reference: the renderer's GT depth and poses. Each point's z is CLOUD_UNIT x GT depth at its pixel within
    4 sigma of its noise; the pose's translation is CLOUD_UNIT x GT's; the depth's log ratio to GT spans at most
    2 NETWORK_ERROR (the frame's own unit is one factor, the smooth error at most NETWORK_ERROR either way)."""
    sequence, keyframes, views = clip_and_views()
    for view, index in zip(views, keyframes):
        gt = sequence.depths[index]  # (H,W) metres
        u, v = view.sparse[:, 0].astype(int), view.sparse[:, 1].astype(int)
        ratio = view.sparse[:, 2] / (tutorial.CLOUD_UNIT * gt[v, u])  # (M,)
        assert len(ratio) == tutorial.CLOUD_POINTS and np.abs(ratio - 1).max() < 4 * tutorial.CLOUD_POINT_NOISE
        np.testing.assert_allclose(view.E[:3, 3], tutorial.CLOUD_UNIT * sequence.poses[index][:3, 3])
        np.testing.assert_array_equal(view.E[:3, :3], sequence.poses[index][:3, :3])
        log_error = np.log(view.depth / gt)  # (H,W)
        assert np.ptp(log_error) <= 2 * tutorial.NETWORK_ERROR + 1e-9 and np.ptp(log_error) > 0


def test_a_wrong_patch_scales_the_disk_alone_and_takes_its_points_away():
    _, _, views = clip_and_views()
    view = views[0]
    wrong, disk = tutorial.with_wrong_patch(view, centre=(16, 24), radius=6, factor=0.75)
    np.testing.assert_array_equal(wrong.depth[disk], 0.75 * view.depth[disk])
    np.testing.assert_array_equal(wrong.depth[~disk], view.depth[~disk])
    u, v = np.round(view.sparse[:, 0]).astype(int), np.round(view.sparse[:, 1]).astype(int)
    inside = disk[v, u]  # (M,)
    assert inside.any() and len(wrong.sparse) == (~inside).sum()
    np.testing.assert_array_equal(wrong.sparse, view.sparse[~inside])


def test_cloud_scores_put_gt_depth_on_the_rooms_faces():
    """GT depth with exact points, fused and scored by benchmarks/cloud.py's measures: within a centimetre of the
    true faces; with the points 20% too far (the depth then 1.2x what the poses' baselines say), far from them."""
    sequence, keyframes, views = clip_and_views()
    exact = [v._replace(depth=sequence.depths[i], sparse=np.column_stack([v.sparse[:, :2], tutorial.CLOUD_UNIT
             * sequence.depths[i][v.sparse[:, 1].astype(int), v.sparse[:, 0].astype(int)]]))
             for v, i in zip(views, keyframes)]
    truth = tutorial.cloud_scores(poses.fuse_depths(exact, min_views=1), sequence, keyframes, [0, 3])
    assert truth["accuracy"] < 0.01 and truth["completeness"] > 0.5
    far = [v._replace(sparse=v.sparse * [1, 1, 1.2]) for v in exact]  # COLMAP's points 20% too far
    off = tutorial.cloud_scores(poses.fuse_depths(far, min_views=0, scale_sigma=None, scale_window=None),
                                sequence, keyframes, [0, 3])
    assert off["accuracy"] > 5 * truth["accuracy"]
