"""benchmarks/learning.py on tiny data: one job trains through train.train, its curve starts at the untrained
network and ends at the run's own held-out metrics, AlignNet's scale is read against the true ratio, and the
results file holds every row beside the constant baseline; video_end_to_end scores depth PNGs against GT;
train_speed --profile profiles one step of preset o at 256x320 by default."""
import os

import cv2
import numpy as np
import pytest
import torch

import data
import poses
import train
from benchmarks import ablation, learning, train_speed, video_end_to_end

SIZE = 64


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    """3 rooms x 6 frames: 1 training, 1 validation, 1 test room; coarse poses faked from GT at 2x metric."""
    root = tmp_path_factory.mktemp("bench")
    data.write_synthetic_dataset(str(root), scenes=3, frames=6, height=SIZE, width=SIZE, seed=0, test_scenes=1,
                                 val_scenes=1)
    gt = poses.read_poses_txt(str(root / "scene_000" / "poses_gt.txt"))
    scaled = {name: E.copy() for name, E in gt.items()}
    for E in scaled.values():
        E[:3, 3] *= 2.0
    depths = np.concatenate([data.read_depth_png(p).ravel() for p in sorted((root / "scene_000" / "depth").glob("*"))])
    summary = {"registered": True, "scene": "scene_000",
               "median_point_depth": 2.0 * float(np.median(depths[depths > 0]))}
    poses.save_sequence(str(root / poses.COLMAP_DIR / "scene_000"), scaled, summary)
    return str(root)


def test_one_job_reports_its_run(tiny_root, tmp_path):
    torch.manual_seed(0)
    fields = dict(data_path=tiny_root, height=SIZE, width=SIZE, batch_size=2, num_epochs=2, isd_start_epoch=0)
    result = learning.run_job(("g", "g", 0, str(tmp_path), fields))
    assert result["preset"] == "g" and result["depth_net"] == "resnet18"
    steps, values = zip(*result["curve"])
    assert steps == (0, 2, 4)  # untrained, then after each epoch of 2 batches
    assert values[0] == pytest.approx(result["metrics"]["baselines"]["untrained"]["abs_rel"])
    assert values[-1] == pytest.approx(result["metrics"]["abs_rel"], rel=1e-6)  # the last checkpoint is the run
    (s, r), = result["scales"].values()
    assert 0.9 < s < 1.1  # AlignNet starts at s = 1 and moved little in 4 steps
    cfg = train.make_config(dict(preset="g", **fields))
    factor = train.coarse_scales(cfg, ["scene_000"])["scene_000"]
    assert r == pytest.approx(2.0 * factor, rel=1e-4)  # |k t_cp| / |t_gt| of faked coarse poses at 2x metric
    rows = learning.summary_rows([result, {**result, "seed": 1, "metrics": {**result["metrics"], "abs_rel": 0.5}}])
    assert rows["g"]["seeds"] == 2
    assert rows["g"]["spread"] == pytest.approx(abs(0.5 - result["metrics"]["abs_rel"]))
    out = tmp_path / "results.md"
    learning.write_results(str(out), [result], learning.summary_rows([result]), {"g seed 0": result["scales"]},
                           "python -m benchmarks.learning", 1.0)
    text = out.read_text()
    assert "| g |" in text and "constant depth map" in text and f"{result['metrics']['abs_rel']:.4f}" in text
    learning.plot_curves([result], result["metrics"]["baselines"], str(tmp_path / "curves.png"))
    assert os.path.getsize(tmp_path / "curves.png") > 0


def test_ablation_trains_through_run_epoch_and_scores_through_train(tiny_root, tmp_path):
    """train_steps: the step budget across epochs (1 training room of 4 items: 2 batches an epoch) and one
    record per batch; predict_depth: the same score as train.evaluate on that one image."""
    cfg = ablation.make_config("g", tiny_root, str(tmp_path), height=SIZE, width=SIZE, batch_size=2)
    run, records = ablation.train_steps(cfg, 3)
    assert (run.step, run.epoch) == (3, 2)
    assert [r["step"] for r in records] == [0, 1, 2] and all(np.isfinite(r["loss"]) for r in records)
    sample = next(iter(train.eval_samples(cfg, "test", required=True)))
    depth, metrics = ablation.predict_depth(run.nets["depth"], sample, cfg)
    expected, _ = train.evaluate(run.nets["depth"], [sample], cfg, torch.device("cpu"))
    assert metrics == expected
    gt = torch.from_numpy(sample.depth).double()
    valid = (gt > 0.1) & (gt < 10.0)
    assert np.median(depth[valid.numpy()]) == pytest.approx(gt[valid].median().item(), rel=1e-3)


def test_video_end_to_end_scores_depth_pngs_against_the_renderer(tmp_path):
    """Reference: PNGs holding the GT at twice its scale score 0 after median scaling; a constant map does not."""
    depths = data.render_sequence([0, 0], 3, SIZE, SIZE).depths  # (3,H,W) metres
    for index, depth in enumerate(depths):
        cv2.imwrite(str(tmp_path / f"{index:06d}.png"), data.depth_to_png16(2 * depth))
    metrics, constant = video_end_to_end.score_depth_pngs(str(tmp_path), depths, 0.1, 10.0)
    assert metrics["num_images"] == 3 and metrics["abs_rel"] < 1e-3 and metrics["median"] == pytest.approx(0.5, rel=1e-3)
    assert constant["abs_rel"] > 0.05


def test_train_speed_profile_defaults_to_one_step_of_preset_o_at_256x320(monkeypatch):
    calls = []
    monkeypatch.setattr(train_speed, "profile_step", lambda *args: calls.append(args))
    monkeypatch.setattr(train_speed, "training_step", lambda *args: pytest.fail("--profile times nothing"))
    train_speed.main(["--profile", "--precision", "bf16", "--tuned"])
    assert calls == [("o", 256, 320, 2, "bf16", torch.device("cpu"), "mpvit_small", True)]
