"""The short-budget CPU setting: the learning-rate schedules against hand-computed values, the run-time choice of
precision from the CPU's flags, --resume of a run started under older defaults, and the search harness's
budgets (benchmarks/cpu_setting.py)."""
import dataclasses
import json
import math
import os

import pytest
import torch

import train
from benchmarks import cpu_setting

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


# ---------------------------------------------------------------------------
# Learning-rate schedules
# ---------------------------------------------------------------------------

def test_exponential_schedule_is_the_authors_per_epoch_decay():
    """gamma^epoch whatever the batch: ExponentialLR stepped after every epoch."""
    factors = [train.learning_rate_factor("exponential", epoch, step, 30, 0.9, 0)
               for epoch, step in ((0, 0), (0, 9), (1, 10), (2, 29))]
    assert factors == pytest.approx([1.0, 1.0, 0.9, 0.81])


def test_cosine_schedule_with_warm_up_by_hand():
    """Reference values: 4 warm-up batches of 12, then 0.5 (1 + cos(pi p)) with p = (step - 4) / 7."""
    f = [train.learning_rate_factor("cosine", 0, step, 12, 0.9, 4) for step in range(12)]
    assert f[:4] == pytest.approx([0.25, 0.5, 0.75, 1.0])  # linear warm-up from 0
    assert f[4] == pytest.approx(1.0) and f[11] == pytest.approx(0.0, abs=1e-12)  # full rate, then 0 at the end
    assert f[4 + 7 // 2] == pytest.approx(0.5 * (1 + math.cos(math.pi * 3 / 7)))
    assert all(a >= b for a, b in zip(f[4:], f[5:]))  # monotone decay


def test_training_logs_the_scheduled_rate_of_every_group(tmp_path):
    """set_learning_rates: every AdamW group at its own initial rate times the schedule's factor of the batch."""
    net = torch.nn.Linear(2, 1)
    optimizer = torch.optim.AdamW([{"params": [net.weight], "lr": 1e-3, "initial_lr": 1e-3},
                                   {"params": [net.bias], "lr": 2e-3, "initial_lr": 2e-3}])
    cfg = train.make_config(dict(lr_schedule="cosine", warmup_steps=2, num_epochs=3, log_dir=str(tmp_path)))
    run = train.Run({}, {}, optimizer)
    seen = []
    for run.step in range(6):
        train.set_learning_rates(run, cfg, batches_per_epoch=2)  # 3 epochs: 6 batches
        seen.append([g["lr"] for g in optimizer.param_groups])
    for step, (a, b) in enumerate(seen):
        factor = train.learning_rate_factor("cosine", 0, step, 6, cfg.lr_gamma, 2)
        assert (a, b) == pytest.approx((1e-3 * factor, 2e-3 * factor))
    assert seen[0][0] == pytest.approx(0.5e-3) and seen[-1] == pytest.approx([0.0, 0.0], abs=1e-15)


def test_optimizer_groups_remember_their_initial_rate(tmp_path):
    cfg = train.make_config(dict(preset="g", learning_rate=3e-4, align_learning_rate=1e-4, log_dir=str(tmp_path)))
    nets = train.build_nets(cfg, train.PRESETS["g"])
    groups = train.optimizer_groups(nets, cfg)
    assert [g["initial_lr"] for g in groups] == [g["lr"] for g in groups] == [3e-4, 1e-4]


def test_total_steps_is_capped_by_max_steps(tmp_path):
    cfg = train.make_config(dict(num_epochs=3, log_dir=str(tmp_path)))
    assert train.total_steps(cfg, 94) == 282
    assert train.total_steps(dataclasses.replace(cfg, max_steps=100), 94) == 100


# ---------------------------------------------------------------------------
# Precision, chosen at run time from the CPU
# ---------------------------------------------------------------------------

CPUINFO = "processor\t: 0\nflags\t\t: fpu sse avx2 {extra}\n\nprocessor\t: 1\nflags\t\t: fpu sse avx2 {extra}\n"


@pytest.mark.parametrize("extra, native", [("", False), ("avx512f", False), ("avx512_bf16", True),
                                           ("amx_bf16 amx_tile", True)])
def test_cpu_flags_tell_native_bf16(tmp_path, extra, native):
    path = tmp_path / "cpuinfo"
    path.write_text(CPUINFO.format(extra=extra))
    flags = train.cpu_flags(str(path))
    assert "avx2" in flags and train.native_bf16(flags) == native
    assert train.cpu_flags(str(tmp_path / "absent")) == frozenset()


@pytest.mark.parametrize("precision, device, native, expected", [
    ("auto", "cpu", True, "bf16"), ("auto", "cpu", False, "fp32"), ("auto", "cuda", True, "fp32"),
    ("fp32", "cpu", True, "fp32"), ("bf16", "cpu", True, "bf16"), ("bf16", "cuda", False, "bf16"),
    ("fp16", "cuda", False, "fp16")])
def test_precision_auto_takes_bf16_only_where_the_cpu_has_it(precision, device, native, expected):
    assert train.resolve_precision(precision, device, native) == expected


def test_bf16_on_a_cpu_without_native_bf16_is_refused():
    with pytest.raises(train.ConfigError, match="no native bf16.*--precision fp32"):
        train.resolve_precision("bf16", "cpu", native=False)


def test_the_resolved_precision_is_what_the_config_holds(tmp_path):
    cfg = train.make_config(dict(log_dir=str(tmp_path), device="cpu"))
    assert cfg.precision == ("bf16" if train.native_bf16(train.cpu_flags()) else "fp32")
    assert train.make_config(dict(log_dir=str(tmp_path), device="cpu", precision="fp32")).precision == "fp32"
    assert train.precision_line(cfg, torch.device("cpu")).startswith(f"precision {cfg.precision}: this CPU has")


# ---------------------------------------------------------------------------
# --resume of a run started under older defaults
# ---------------------------------------------------------------------------

def test_resume_keeps_the_settings_of_a_run_started_under_the_old_setting(tmp_path):
    """A config.json written before --lr_schedule and --precision auto existed (the old CPU setting: batch 4,
    5 epochs, lr 1e-4, ExponentialLR): --resume trains on with exactly those, not today's defaults; a flag given
    still wins."""
    old = dataclasses.asdict(train.make_config(dict(log_dir=str(tmp_path), model_name="old")))
    old.update(batch_size=4, num_epochs=5, learning_rate=1e-4, isd_start_epoch=4, lr_gamma=0.9)
    for field in ("lr_schedule", "warmup_steps", "precision"):
        del old[field]
    old["a_field_since_removed"] = 1
    os.makedirs(tmp_path / "old")
    (tmp_path / "old" / "config.json").write_text(json.dumps(old))
    cfg = train.parse_config(["--resume", "--log_dir", str(tmp_path), "--model_name", "old"])
    assert (cfg.batch_size, cfg.num_epochs, cfg.learning_rate, cfg.isd_start_epoch) == (4, 5, 1e-4, 4)
    assert (cfg.lr_schedule, cfg.warmup_steps, cfg.precision, cfg.resume) == ("exponential", 0, "fp32", True)
    longer = train.parse_config(["--resume", "--log_dir", str(tmp_path), "--model_name", "old", "--num_epochs", "8"])
    assert (longer.num_epochs, longer.batch_size) == (8, 4)


# ---------------------------------------------------------------------------
# The search harness
# ---------------------------------------------------------------------------

def test_screening_budgets_take_equal_time_and_the_final_budget_runs_isd_last():
    """Each screened candidate's batches x measured seconds per batch are within one batch of the reference's;
    its full-budget fields end with ISD's second iteration in the last epoch."""
    reference = cpu_setting.SCREEN_STEPS * cpu_setting.STEP_SECONDS[(8, 64, 96)]
    for name, fields in cpu_setting.SCREEN.items():
        seconds = cpu_setting.STEP_SECONDS[(fields["batch_size"], fields["height"], fields["width"])]
        assert abs(fields["max_steps"] * seconds - reference) <= seconds, name
        full = cpu_setting.full_budget(fields)
        assert full["isd_start_epoch"] == full["num_epochs"] - 1 and "max_steps" not in full, name
        train.make_config(full)  # a valid setting
