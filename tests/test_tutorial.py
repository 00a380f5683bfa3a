"""The readings the tutorial notebooks plot (notebooks/tutorial.py): a depth map's spread, one pair's photometric
error (Eq. 1, 4) and Algorithm 1's label against the prediction per pixel, each against a reference."""
import numpy as np
import pytest
import torch

import data
import losses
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
