"""benchmarks/learning.py on tiny data: one job trains through train.train, its curve starts at the untrained
network and ends at the run's own held-out metrics, AlignNet's scale is read against the true ratio, and the
results file holds every row beside the constant baseline and the gap each row closes to its supervised
yardstick; benchmarks/yardstick.py's SILog loss against NumPy, a supervised job through learning.run_job and the
loss falling on one batch; video_end_to_end scores depth PNGs against GT; train_speed --profile profiles one step
of preset o at 256x320 by default and runs the iterations of Algorithm 1 it is given, and --against imports a
revision beside today's modules."""
import dataclasses
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

import data
import poses
import train
from benchmarks import learning, provenance, train_speed, video_end_to_end, yardstick
from notebooks import tutorial

SIZE = 64
# provenance.data_fingerprint of the committed benchmarks/benchmark_poses/ (COLMAP on an AVX2 EPYC)
COARSE_POSES_FINGERPRINT = "48413193d87c3fe00c53bd96199b79226b5d39c23e60e1ee9a0565fe5903af82"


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


def test_tutorial_trains_through_run_epoch_and_scores_through_train(tiny_root, tmp_path):
    """train_steps: the step budget across epochs (1 training room of 4 items: 2 batches an epoch) and one
    record per batch; predict_depth: the same score as train.evaluate on that one image."""
    cfg = tutorial.make_config("g", tiny_root, str(tmp_path), height=SIZE, width=SIZE, batch_size=2)
    run, records = tutorial.train_steps(cfg, 3)
    assert (run.step, run.epoch) == (3, 2)
    assert [r["step"] for r in records] == [0, 1, 2] and all(np.isfinite(r["loss"]) for r in records)
    sample = next(iter(train.eval_samples(cfg, "test", required=True)))
    depth, metrics = tutorial.predict_depth(run.nets["depth"], sample, cfg)
    expected, _ = train.evaluate(run.nets["depth"], [sample], cfg, torch.device("cpu"))
    assert metrics == expected
    held_out, _ = train.evaluate(run.nets["depth"], train.eval_samples(cfg, "test"), cfg, torch.device("cpu"))
    assert tutorial.evaluate_run(run, cfg) == held_out
    untrained = tutorial.untrained_run(cfg)
    assert untrained.step == 0 and all(torch.equal(a, b) for a, b in zip(
        untrained.nets["depth"].state_dict().values(), tutorial.untrained_run(cfg).nets["depth"].state_dict().values()))
    gt = torch.from_numpy(sample.depth).double()
    valid = (gt > 0.1) & (gt < 10.0)
    assert np.median(depth[valid.numpy()]) == pytest.approx(gt[valid].median().item(), rel=1e-3)


def test_tutorial_trains_whole_epochs_on_the_configs_schedule(tiny_root, tmp_path):
    """train_steps without a step budget: cfg.num_epochs epochs of 2 batches, the cosine decay from the full rate
    at the first batch to 0 at the last (train.learning_rate_factor over the run's 4 batches)."""
    cfg = tutorial.make_config("g", tiny_root, str(tmp_path), height=SIZE, width=SIZE, batch_size=2, num_epochs=2,
                               lr_schedule="cosine", warmup_steps=0)
    run, records = tutorial.train_steps(cfg)
    assert (run.step, run.epoch) == (4, 2)
    assert [r["step"] for r in records] == [0, 1, 2, 3]
    assert records[0]["lr"] == pytest.approx(cfg.learning_rate) and records[-1]["lr"] == pytest.approx(0, abs=1e-12)


def test_tutorial_dataset_is_rendered_once_and_checked_on_reuse(tmp_path, monkeypatch):
    settings = dict(scenes=2, frames=4, height=32, width=32, seed=0, test_scenes=1)
    root = str(tmp_path / "tutorial")
    assert tutorial.ensure_dataset(root, **settings) == root
    assert train.read_json(os.path.join(root, tutorial.RENDER_FILE)) == dict(settings,
                                                                          renderer=tutorial.renderer_fingerprint())
    render, renderer = data.write_synthetic_dataset, tutorial.renderer_fingerprint()
    monkeypatch.setattr(tutorial, "renderer_fingerprint", lambda: renderer)  # the stand-ins below are other code
    monkeypatch.setattr(data, "write_synthetic_dataset", lambda *a, **k: pytest.fail("rendered again"))
    assert tutorial.ensure_dataset(root, **settings) == root  # reused
    with pytest.raises(ValueError, match="rendered with"):
        tutorial.ensure_dataset(root, **dict(settings, frames=5))
    renders = []
    monkeypatch.setattr(data, "write_synthetic_dataset", lambda *a, **k: renders.append(a) or render(*a, **k))
    monkeypatch.setattr(tutorial, "renderer_fingerprint", lambda: "a newer renderer")
    assert tutorial.ensure_dataset(root, **settings) == root and len(renders) == 1  # stale: rendered again
    assert train.read_json(os.path.join(root, tutorial.RENDER_FILE))["renderer"] == "a newer renderer"


def test_load_store_reads_every_result_in_row_order(tmp_path):
    for name, seed in (("o", 0), ("a", 1), ("a", 0)):
        train.write_json(learning.result_path(str(tmp_path), name, seed), dict(fake_result(name, "resnet18", 0.2), seed=seed))
    results = tutorial.load_store(str(tmp_path))
    assert [(r["preset"], r["seed"]) for r in results] == [("a", 0), ("a", 1), ("o", 0)]
    assert results[2]["meaning"] == train.PRESETS["o"].meaning
    assert tutorial.load_store(str(tmp_path / "none")) == []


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


def test_silog_loss_against_numpy_reference():
    """Eigen et al. 2014 Eq. 4 per image over valid pixels, batch-averaged; lambda 1: scale invariant;
    lambda 0: the mean squared log error. Image 0: d = (log 2, 0, 0) on its valid pixels."""
    pred = torch.tensor([[2.0, 1.0, 3.0, 5.0], [1.5, 0.5, 4.0, 2.0]]).reshape(2, 1, 2, 2)
    gt = torch.tensor([[1.0, 1.0, 3.0, 0.0], [1.0, 1.0, 2.0, 2.5]]).reshape(2, 1, 2, 2)
    valid = gt > 0  # image 0: 3 valid pixels, image 1: 4
    d = [np.log(p[m] / g[m]) for p, g, m in zip(pred.numpy(), gt.numpy(), valid.numpy())]
    reference = lambda lam: np.mean([np.mean(x ** 2) - lam * np.mean(x) ** 2 for x in d])
    assert yardstick.silog_loss(pred, gt, valid, lam=0.5).item() == pytest.approx(reference(0.5), rel=1e-6)
    by_hand = np.log(2) ** 2 / 3 - 0.5 * (np.log(2) / 3) ** 2  # image 0 alone
    assert yardstick.silog_loss(pred[:1], gt[:1], valid[:1], lam=0.5).item() == pytest.approx(by_hand, rel=1e-6)
    assert yardstick.SILOG_LAMBDA == 1.0  # the default: invariant to pred's scale, as median-scaled evaluation
    assert yardstick.silog_loss(pred, gt, valid).item() == pytest.approx(reference(1.0), rel=1e-6)
    assert yardstick.silog_loss(7.0 * pred, gt, valid).item() == pytest.approx(
        yardstick.silog_loss(pred, gt, valid).item(), abs=1e-6)
    assert yardstick.silog_loss(pred, gt, valid, lam=0.0).item() == pytest.approx(
        np.mean([np.mean(x ** 2) for x in d]), rel=1e-6)
    with pytest.raises(ValueError, match="no valid GT pixel"):
        yardstick.silog_loss(pred, gt, torch.zeros_like(valid))


def test_supervised_job_reports_its_run(tiny_root, tmp_path):
    """Row sup-resnet18 goes through yardstick.train_supervised in train.train's run-folder layout: the held-out
    curve starts at the untrained network and ends at the run's metrics; no AlignNet or rotation measurement."""
    fields = dict(data_path=tiny_root, height=SIZE, width=SIZE, batch_size=2, num_epochs=2)
    result = learning.run_job(("sup-resnet18", learning.ROWS["sup-resnet18"][0], 0, str(tmp_path),
                               {**fields, **learning.ROWS["sup-resnet18"][1]}))
    assert result["preset"] == "sup-resnet18" and result["depth_net"] == "resnet18"
    assert "supervised" in learning.row_meaning("sup-resnet18") and "scales" not in result and "rotation" not in result
    steps, values = zip(*result["curve"])
    assert steps == (0, 2, 4)  # untrained, then after each epoch of 2 batches
    assert values[0] == pytest.approx(result["metrics"]["baselines"]["untrained"]["abs_rel"])
    assert values[-1] == pytest.approx(result["metrics"]["abs_rel"], rel=1e-6)
    assert len(result["val"]) == 2 and all(np.isfinite(result["val"]))
    records = train.read_log(str(tmp_path / "sup-resnet18_seed0" / "log.jsonl"))
    assert [r["step"] for r in records if r["type"] == "step"] == [0, 1, 2, 3]
    lrs = [r["lr"] for r in records if r["type"] == "step"]
    cfg = train.make_config(dict(preset="b", **fields, **learning.ROWS["sup-resnet18"][1]))  # its own rate
    assert lrs == pytest.approx([cfg.learning_rate * train.learning_rate_factor(cfg.lr_schedule, step // 2, step, 4,
                                                                                cfg.lr_gamma, cfg.warmup_steps)
                                 for step in range(4)])  # train.train's schedule: 2 epochs of 2 batches


def test_supervised_loss_falls_on_one_batch(tiny_root):
    """20 AdamW steps of the supervised loss on one fixed batch of the training items fit it: the loss falls
    below half its start."""
    cfg = train.make_config(dict(preset="b", depth_net="resnet18", data_path=tiny_root, height=SIZE, width=SIZE,
                                 batch_size=2))
    preset = train.PRESETS["b"]
    dataset = yardstick.supervised_set(cfg, preset)
    batch = torch.utils.data.default_collate([dataset[0], dataset[1]])
    assert batch["depth_gt"].shape == (2, 1, SIZE, SIZE)  # stored size of the tiny rooms
    run = yardstick.supervised_run(cfg, preset, torch.device("cpu"))
    assert set(run.nets) == {"depth"}
    losses = [train.train_batch(run.called, run.optimizer, preset, batch, cfg, 0, torch.device("cpu"), run.scaler,
                                yardstick.SUPERVISED_LOSS).history[0]["loss"] for _ in range(20)]
    assert losses[-1] < 0.5 * losses[0], losses


def test_the_yardstick_trains_through_run_epoch_as_a_plain_adamw_loop(tiny_root):
    """train.run_epoch with yardstick.SUPERVISED_LOSS gives bit for bit the weights and losses of the loop written
    out by hand: per batch the scheduled rate, supervised_loss of the depth net on the target frames, one AdamW
    step."""
    cfg = train.make_config(dict(preset="b", depth_net="resnet18", data_path=tiny_root, height=SIZE, width=SIZE,
                                 batch_size=2, precision="fp32"))
    preset, cpu = train.PRESETS["b"], torch.device("cpu")
    dataset = yardstick.supervised_set(cfg, preset)
    batches = [torch.utils.data.default_collate([dataset[i], dataset[i + 1]]) for i in (0, 2)]
    looped, by_hand = yardstick.supervised_run(cfg, preset, cpu), yardstick.supervised_run(cfg, preset, cpu)
    records = tutorial.Records()
    train.run_epoch(looped, batches, preset, cfg, cpu, records, 0, progress=False, loss_fn=yardstick.SUPERVISED_LOSS)
    expected = []
    for batch in batches:
        train.set_learning_rates(by_hand, cfg, len(batches))
        loss = yardstick.supervised_loss(by_hand.nets["depth"](batch["images"][:, 0]), batch["depth_gt"], cfg)
        by_hand.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        by_hand.optimizer.step()
        by_hand.step += 1
        expected.append(loss.item())
    assert [r["loss"] for r in records] == expected
    assert all(torch.equal(p, q) for p, q in zip(looped.nets["depth"].parameters(), by_hand.nets["depth"].parameters()))


def fake_result(name, net, abs_rel, constant=0.22):
    metrics = dict(abs_rel=abs_rel, a1=0.7, scale_std=0.3, num_images=6,
                   baselines={"constant": dict(abs_rel=constant, a1=0.6, scale_std=0.3),
                              "untrained": dict(abs_rel=0.23, a1=0.6, scale_std=0.3)})
    return dict(preset=name, seed=0, metrics=metrics, seconds=1.0, curve=[(0, 0.23), (4, abs_rel)], val=[0.2],
                depth_net=net, meaning=name)


def markdown_tables(text):
    """{section title: [header cells, row cells...]} of the first table under each "## " heading."""
    tables, title = {}, None
    for line in text.splitlines():
        if line.startswith("## "):
            title = line[3:]
        elif line.startswith("| ") and title is not None and not line.startswith("|---"):
            tables.setdefault(title, []).append([cell.strip() for cell in line.strip("|").split("|")])
    return tables


def test_results_read_each_row_against_its_yardstick(tmp_path):
    """gap closed = (constant - row) / (constant - yardstick) of the row's own depth net; '-' for a yardstick
    row and for a row whose depth net has none."""
    results = [fake_result("g", "resnet18", 0.18), fake_result("o", "mpvit_tiny", 0.19),
               fake_result("sup-resnet18", "resnet18", 0.10)]
    out = tmp_path / "results.md"
    learning.write_results(str(out), results, learning.summary_rows(results), {}, "python -m benchmarks.learning", 1.0)
    tables = markdown_tables(out.read_text())
    cells = {}
    for rows in tables.values():
        if "gap closed" in rows[0]:
            cells |= {row[0]: row[rows[0].index("gap closed")] for row in rows[1:]}
    assert cells["g"] == f"{(0.22 - 0.18) / (0.22 - 0.10):.3f}" == "0.333"
    assert cells["o"] == "-" and cells["sup-resnet18"] == "-"
    worse = [results[0], fake_result("sup-resnet18", "resnet18", 0.25)]  # a yardstick above the constant's 0.22
    assert learning.gaps_closed(worse, learning.summary_rows(worse)) == {"g": None, "sup-resnet18": None}


def test_rows_read_against_the_average_room_the_posenet_rows_marked_and_the_yardstick_as_ceiling(tmp_path):
    """/ average room = row / the average training room's AbsRel; PoseNet rows marked and their claims not read; a
    row that ends above the constant says so; a yardstick beaten by a row of its net is no ceiling; the raw-unit
    claim g-raw vs b-raw read with its paper difference (rows g and b)."""
    def with_room(result, room=0.20):
        result["metrics"]["baselines"]["average_room"] = dict(abs_rel=room, a1=0.65, scale_std=0.3)
        return result
    results = [with_room(fake_result(*args)) for args in (
        ("a", "resnet18", 0.22), ("b", "resnet18", 0.18), ("g", "resnet18", 0.23), ("b-raw", "resnet18", 0.19),
        ("g-raw", "resnet18", 0.17), ("sup-resnet18", "resnet18", 0.175))]
    out = tmp_path / "results.md"
    learning.write_results(str(out), results, learning.summary_rows(results), {}, "python -m benchmarks.learning", 1.0)
    text = out.read_text()
    tables = markdown_tables(text)
    head, *rows = tables["Table 1"]
    table1 = {row[0]: row for row in rows}
    assert table1["b"][head.index("/ average room")] == "0.900"
    assert table1["a"][head.index("learns (every seed below the constant)")].startswith("PoseNet not learned")
    assert table1["b"][head.index("learns (every seed below the constant)")] == "yes"
    assert table1["g"][head.index("learns (every seed below the constant)")].startswith("no")
    claims = {row[1]: row for row in tables["The paper's claims as pairs of rows"][1:]}
    assert claims["a vs b (abs_rel)"][5].startswith("not read")
    raw = {row[1]: row for row in tables["The paper's AlignNet claim in COLMAP's raw units"][1:]}
    assert raw["g-raw vs b-raw (abs_rel)"][2] == "+0.0200"
    assert raw["g-raw vs b-raw (abs_rel)"][4] == f"{learning.PAPER_ABS_REL['b'] - learning.PAPER_ABS_REL['g']:+.3f}"
    assert "Yardstick sup-resnet18 (AbsRel 0.1750): no ceiling: g-raw reach it or beat it." in text
    assert "average training room" in tables["Baselines (the same held-out images)"][2][0]


def test_table1_serves_row_h_from_row_a_and_reads_each_claim_against_the_seed_spread(tmp_path):
    """Row h shows row a's runs beside the paper's h; a claim's difference beyond the larger seed spread of its rows
    reads "beyond", inside it "within", and the wrong sign "opposite"; a pair with a PoseNet row is not read."""
    results = [fake_result("a", "resnet18", 0.20), {**fake_result("a", "resnet18", 0.21), "seed": 1},
               fake_result("b", "resnet18", 0.17), {**fake_result("b", "resnet18", 0.175), "seed": 1},
               fake_result("e", "resnet18", 0.20), {**fake_result("e", "resnet18", 0.21), "seed": 1},
               fake_result("f", "resnet18", 0.204), {**fake_result("f", "resnet18", 0.206), "seed": 1},
               fake_result("g", "resnet18", 0.204), {**fake_result("g", "resnet18", 0.206), "seed": 1}]
    out = tmp_path / "results.md"
    learning.write_results(str(out), results, learning.summary_rows(results), {}, "python -m benchmarks.learning", 1.0)
    tables = markdown_tables(out.read_text())
    table1 = {row[0]: row for row in tables["Table 1"][1:]}
    assert set(table1) == {"a", "b", "e", "f", "g", "h"} and table1["h"][3] == table1["a"][3] == "0.2050"
    assert table1["h"][tables["Table 1"][0].index("paper AbsRel (NYUv2)")] == "0.167"
    claims = {row[1]: row for row in tables["The paper's claims as pairs of rows"][1:]}
    # e (0.205, spread 0.01) vs b (0.1725): the paper says b is worse; ours is better by 0.0325 > 0.01
    assert claims["e vs b (abs_rel)"][2] == "-0.0325" and claims["e vs b (abs_rel)"][5] == "opposite, beyond the seed spread"
    # g (0.205, spread 0.002) vs f (0.205, spread 0.002): a difference of 0.0000 is within
    assert claims["g vs f (abs_rel)"][5].endswith("within the seed spread")
    assert claims["k vs j (abs_rel)"][5] == "not measured yet"
    assert claims["g vs a (abs_rel)"][5] == "not read: PoseNet not learned at this budget"


def test_the_stored_table_marks_stale_missing_and_posenet_rows(tmp_path):
    """tutorial.stored_table per Table 1 row: current where the code matches this checkout and the table says
    current; stale by code seed by seed, or as the table's status says (data); missing rows and seeds; row h
    from row a's runs; the PoseNet rows marked."""
    now = {"train.train": "1"}

    def result(name, seed, abs_rel, code=now):
        return dict(fake_result(name, "resnet18", abs_rel), seed=seed, provenance=dict(code=code))

    results = [result("a", 0, 0.21), result("a", 1, 0.21), result("b", 0, 0.17),
               result("b", 1, 0.18, code={"train.train": "2"}), result("g", 0, 0.18), result("k", 0, 0.17),
               result("k", 1, 0.171), result("j", 0, 0.19), result("j", 1, 0.191)]
    md = tmp_path / "results.md"
    learning.write_results(str(md), results, learning.summary_rows(results), {}, "python -m benchmarks.learning", 1.0,
                           status={"g": "stale: data (renders differ; rendered on another CPU)"})
    train.write_json(str(tmp_path / "results.json"), results)
    rows = {row["row"]: row for row in tutorial.stored_table(str(tmp_path / "results.json"), str(md), now=now)}
    assert list(rows) == list(learning.TABLE1)
    assert rows["a"]["status"] == rows["h"]["status"] == "current" and rows["h"]["abs_rel"] == [0.21, 0.21]
    assert rows["a"]["posenet"] and rows["i"]["posenet"] and not rows["b"]["posenet"] and not rows["o"]["posenet"]
    assert rows["b"]["status"] == "stale (code: seed 1)" and rows["b"]["spread"] == pytest.approx(0.01)
    assert rows["g"]["status"] == "stale (data); missing seed 1"
    assert rows["c"]["status"] == "missing" and rows["c"]["seeds"] == 0
    assert tutorial.written_reasons("stale: seed 1: code (3: x.job_config, y, ...); seed 0: config seed") == \
        {"code", "config"}
    claims = {pair: (diff, reading) for _, pair, diff, _, reading in tutorial.read_claims(list(rows.values()))}
    assert claims["k vs j"][0] == pytest.approx(0.02) and claims["k vs j"][1] == "agrees, beyond the seed spread"
    assert claims["i vs h"] == (None, "not measured")
    assert claims["a vs b"][1] == f"not read: {tutorial.POSENET_NOTE} (stale results)"  # b's seed 1 is stale
    assert claims["g vs f"] == (None, "not measured")
    assert claims["e vs b"] == (None, "not measured")
    assert claims["g vs a"][1] == f"not read: {tutorial.POSENET_NOTE} (stale results)"


def stored(name, seed, abs_rel, job, now):
    return dict(fake_result(name, "resnet18", abs_rel), seed=seed,
                provenance=dict(now, config=dataclasses.asdict(learning.job_config(job))))


def test_a_stored_result_is_stale_when_its_config_data_or_code_changed(tmp_path):
    job = ("g", "g", 0, str(tmp_path), {})
    now = dict(commit="x", dirty=False, code={"train.train": "1", "train.SSIM": "0.85"}, data="d0")
    train.write_json(str(tmp_path / "g.json"), stored("g", 0, 0.18, job, now))
    result = train.read_json(str(tmp_path / "g.json"))  # as read back from the store: tuples are lists
    assert learning.staleness(result, job, now) == ""
    assert learning.staleness(result, ("g", "g", 0, str(tmp_path / "elsewhere"), {}), now) == ""  # log_dir only
    changed = learning.staleness(result, ("g", "g", 0, str(tmp_path), {"learning_rate": 0.5}), now)
    assert changed.startswith("config ") and "learning_rate" in changed.split(", ")  # and the rates derived from it
    assert learning.staleness(result, job, dict(now, data="d1")) == "data"
    assert learning.staleness(result, job, dict(now, data="d1", machine="Xeon, AMX")) == \
        "data (rendered and registered on a CPU not recorded; this CPU: Xeon, AMX)"
    assert learning.staleness(result, job, dict(now, machine="Xeon, AMX")) == ""  # same bytes on another CPU: current
    parts = dict(now, data_parts={"renders": "r0", "coarse poses": "c0"})
    train.write_json(str(tmp_path / "p.json"), stored("g", 0, 0.18, job, parts))
    with_parts = train.read_json(str(tmp_path / "p.json"))
    assert learning.staleness(with_parts, job, dict(parts, data="d1", data_parts={"renders": "r0", "coarse poses": "c1"})) \
        == "data (coarse poses differ)"
    assert learning.staleness(result, job, dict(now, code={"train.train": "2", "train.SSIM": "0.85"})) == \
        "code (1: train.train)"
    assert learning.staleness({k: v for k, v in result.items() if k != "provenance"}, job, now) == \
        "no provenance recorded"


def test_what_cannot_change_a_result_stales_none_and_the_training_step_does(tmp_path):
    """learning.NO_EFFECT (the ETA, progress bar, plots, --resume's random states) is left out of run_job's
    fingerprint, and a stored fingerprint that differs only there is current; a change to the step still stales."""
    job = ("g", "g", 0, str(tmp_path), {})
    assert not learning.job_config(job).resume
    fingerprint = provenance.code_fingerprint([learning.run_job], stop=learning.NO_EFFECT)
    assert not [key for key in fingerprint if provenance.stopped(key, learning.NO_EFFECT)]
    assert {"train.train_batch", "train.run_epoch", "losses.ssim"} <= set(fingerprint)
    assert {"train.format_eta", "train.ProgressBar.update"} <= set(provenance.code_fingerprint([learning.run_job]))
    code = {"train.train": "1", "losses.ssim": "1", "train.format_eta": "1", "train.ProgressBar.update": "1"}
    now = dict(commit="x", dirty=False, code=code, data="d0")
    train.write_json(str(tmp_path / "g.json"), stored("g", 0, 0.18, job, now))
    result = train.read_json(str(tmp_path / "g.json"))
    assert learning.staleness(result, job, dict(now, code={"train.train": "1", "losses.ssim": "1"})) == ""
    assert learning.staleness(result, job, dict(now, code={**code, "train.format_eta": "2"})) == ""
    assert learning.staleness(result, job, dict(now, code={**code, "losses.ssim": "2"})) == "code (1: losses.ssim)"
    defaults = {**code, "losses.ssim" + provenance.DEFAULTS: "(0.85,)"}  # recorded before defaults were: not compared
    assert learning.staleness(result, job, dict(now, code=defaults)) == ""


def test_every_job_trains_at_the_pinned_precision_on_any_cpu(monkeypatch):
    """The main job's precision `auto` resolves per CPU (bf16 with AMX, fp32 without); the benchmark pins fp32,
    so results from different CPU kinds share one config."""
    for flags in (frozenset(), frozenset({"amx_bf16", "avx512_bf16"})):
        monkeypatch.setattr(train, "cpu_flags", lambda path="/proc/cpuinfo", flags=flags: flags)
        assert learning.job_config(("o", "o", 0, "runs", learning.PINNED)).precision == "fp32"
    assert train.make_config(dict(preset="o", device="cpu")).precision == "bf16"  # unpinned, on the AMX flags


def test_seeds_that_disagree_get_a_third_seed(tmp_path):
    now = dict(commit="x", dirty=False, code={}, data="d0")
    jobs = [(name, name, seed, str(tmp_path), {}) for name in ("b", "g") for seed in learning.SEEDS]
    values = {"b": (0.18, 0.18 + learning.SEED_DISAGREEMENT / 2), "g": (0.18, 0.18 + 2 * learning.SEED_DISAGREEMENT)}
    for job in jobs:
        train.write_json(learning.result_path(str(tmp_path), job[0], job[2]),
                         stored(job[0], job[2], values[job[0]][job[2]], job, now))
    assert learning.third_seeds(jobs, str(tmp_path)) == [("g", "g", learning.THIRD_SEED, str(tmp_path), {})]


def test_a_reason_shared_by_every_stale_seed_of_a_row_is_said_once():
    job = lambda name, seed: (name, name, seed, "runs", {})  # noqa: E731
    found = [(job("b", 0), {}, "data"), (job("b", 1), {}, "data"), (job("g", 0), {}, "data"),
             (job("g", 1), {}, "code (1: train.train)"), (job("e", 0), {}, ""), (job("f", 0), None, "missing")]
    assert learning.row_status(found) == {"b": "stale: data", "g": "stale: seed 0: data; seed 1: code (1: train.train)"}


def test_the_benchmark_rooms_are_the_renders_beside_the_committed_coarse_poses(tiny_root, tmp_path, monkeypatch):
    """learning.benchmark_data renders the main job's rooms and copies the committed COLMAP poses in, so that every
    CPU trains on the same bytes; a folder whose poses differ is an error that says what to do."""
    monkeypatch.setattr(train, "SYNTHETIC_RENDER", dict(scenes=3, frames=6, height=SIZE, width=SIZE, seed=0,
                                                        test_scenes=1, val_scenes=1))
    committed = os.path.join(tiny_root, poses.COLMAP_DIR)
    path = learning.benchmark_data(str(tmp_path / "bench"), committed)
    assert provenance.data_fingerprint(path) == provenance.data_fingerprint(tiny_root)  # renders and poses alike
    assert learning.benchmark_data(path, committed) == path  # present: reused
    with open(os.path.join(path, poses.COLMAP_DIR, "scene_000", poses.POSES_NAME), "a") as f:
        f.write("# another CPU's COLMAP\n")
    with pytest.raises(SystemExit, match="other coarse poses than the committed .* delete"):
        learning.benchmark_data(path, committed)


def test_the_committed_coarse_poses_cover_every_training_room_unchanged():
    """benchmarks/benchmark_poses holds COLMAP's poses of every training room of the main job as registered on an AMD
    EPYC (AVX2), unchanged (its fingerprint, recorded in COARSE_POSES_FINGERPRINT)."""
    assert provenance.data_fingerprint(learning.COARSE_POSES) == COARSE_POSES_FINGERPRINT
    assert len(os.listdir(learning.COARSE_POSES)) == train.SYNTHETIC_RENDER["scenes"] - \
        train.SYNTHETIC_RENDER["test_scenes"] - train.SYNTHETIC_RENDER["val_scenes"]  # every training room


def test_a_rate_search_candidate_sets_each_networks_group(monkeypatch):
    """benchmarks/lr_search's candidates reach train.optimizer_groups: the depth encoder, the depth decoder and the
    pose networks (PoseNet, AlignNet, the residual PoseNet) each at their own rate."""
    from benchmarks import lr_search
    jobs = {job[0]: job for job, _, candidate in lr_search.jobs_of("final", ["1e-3/3e-4/1e-4"], [0])}
    assert set(jobs) == set(lr_search.ROWS)
    cfg = learning.job_config(jobs["o"])
    assert (cfg.depth_encoder_lr, cfg.learning_rate, cfg.pose_learning_rate, cfg.align_learning_rate) == \
        (1e-3, 3e-4, 1e-4, 1e-4)
    nets = train.build_nets(cfg, train.PRESETS["o"])
    rate_of = {id(p): group["lr"] for group in train.optimizer_groups(nets, cfg) for p in group["params"]}
    assert {rate_of[id(p)] for p in nets["depth"].encoder.parameters()} == {1e-3}
    assert {rate_of[id(p)] for p in nets["depth"].decoder.parameters()} == {3e-4}
    assert {rate_of[id(p)] for name in ("pose", "align") for p in nets[name].parameters()} == {1e-4}
    screen = learning.job_config(lr_search.jobs_of("screen", ["1e-3/3e-4/1e-4"], [0])[0][0])
    assert screen.num_epochs == 1 and cfg.num_epochs == train.CPU_SETTING["num_epochs"]


def test_the_cpu_setting_search_trains_through_the_one_runner_and_reuses_what_it_stored(tiny_root, tmp_path):
    """benchmarks/cpu_setting's jobs go through learning.train_jobs (a spawned worker, learning.run_job): the
    stored run holds its candidate's fields, the validation curve and the test metrics of the run with its
    provenance; a second call with the same fields trains nothing, another candidate's fields train it again."""
    from benchmarks import cpu_setting
    fields = dict(height=SIZE, width=SIZE, batch_size=2, num_epochs=1, isd_start_epoch=0, preset="b")
    job = ("tiny", "b", 0, str(tmp_path / "runs"), dict(fields, data_path=tiny_root))
    store = str(tmp_path / "store")
    result, = cpu_setting.results_of([job], store, 1, cached_only=False)
    metrics = train.read_json(str(tmp_path / "runs" / "tiny_seed0" / "metrics.json"))
    assert result["fields"] == fields and result["test"] == metrics and len(result["val_curve"]) == 1
    assert result["val"]["abs_rel"] == result["val_curve"][0] and result["steps"] == 2  # 4 items, batch 2
    assert result["provenance"]["config"]["data_path"] == tiny_root and "code" in result["provenance"]
    stored = os.path.getmtime(os.path.join(store, "tiny_seed0.json"))
    assert cpu_setting.results_of([job], store, 1, cached_only=False) == [result]
    assert os.path.getmtime(os.path.join(store, "tiny_seed0.json")) == stored
    other = job[:4] + (dict(job[4], learning_rate=5e-5),)
    assert cpu_setting.results_of([other], store, 1, cached_only=True) == [result]  # cached_only: nothing trained


@pytest.mark.skipif(subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True).returncode != 0,
                    reason="not a git checkout: --against reads revisions with git archive")
def test_train_speed_imports_a_revisions_modules_beside_todays(tmp_path):
    old = train_speed.train_revision("HEAD", str(tmp_path))
    assert old is not train and sys.modules["train"] is train  # today's modules stay the ones imported
    assert old.gasmono is not train.gasmono and old.losses is not train.losses
    assert all(os.path.dirname(m.__file__) == str(tmp_path) for m in (old, old.gasmono, old.losses, old.poses))


def test_train_speed_gradient_difference_leaves_out_rounding_noise_tensors():
    a = {"net": [torch.tensor([1.0, -2.0]), torch.tensor([1e-9, -1e-9]), torch.tensor([0.5, 0.5])]}
    b = {"net": [torch.tensor([1.0, -2.002]), torch.tensor([-1e-9, 1e-9]), torch.tensor([0.5, 0.5005])]}
    # the 1e-9 tensor (under 1e-6 of the network's largest, 2) is left out; the others differ by 1e-3 of their max
    assert train_speed.gradient_difference(a, b)["net"] == pytest.approx(1e-3, rel=1e-4)


@pytest.mark.parametrize("iterations", [1, 2])
def test_train_speed_steps_run_the_iterations_asked_whatever_the_datasets_defaults(monkeypatch, iterations):
    calls = []
    monkeypatch.setattr(train, "train_batch", lambda nets, opt, preset, batch, cfg, epoch, *rest: calls.append(
        train.isd_schedule(cfg, preset, epoch)[0]))
    step, _ = train_speed.training_step("o", 64, 96, 1, "mpvit_tiny", "fp32", torch.device("cpu"),
                                        iterations=iterations)
    step()
    assert calls == [iterations]  # --data synthetic's own n (train.CPU_SETTING) does not replace the one timed
