"""benchmarks/gpu_check.py: the CPU dry run (`--device cpu --quick`: the GPU check's code at tiny sizes) as a
subprocess, its report read section by section; the time guard failing the command; and, marked `cuda` (skipped
without a GPU, tests/conftest.py), every section at the quick sizes on CUDA with what only CUDA runs: fp16 and its
GradScaler, bf16, NCCL, pinned batches, GPU memory."""
import json
import math
import os
import subprocess
import sys

import pytest
import torch

import train
from benchmarks import gpu_check

ROOT_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DRY_RUN_TIMEOUT_S = 2 * gpu_check.BUDGET_S[True]  # ours: the check's own time guard stops it at its budget first
GUARD_BUDGET_S = 1  # ours: a budget no section fits in, so that the time guard fires in the first ones


def run_dry(out, *flags):
    """`python -m benchmarks.gpu_check --device cpu --quick` in a subprocess, 1 thread -> (CompletedProcess,
    the JSON report or None)."""
    command = [sys.executable, "-m", "benchmarks.gpu_check", "--device", "cpu", "--quick", "--out", str(out),
               "--threads", "1", *flags]
    done = subprocess.run(command, cwd=ROOT_DIR, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True,
                          text=True, timeout=DRY_RUN_TIMEOUT_S)
    path = out / f"{gpu_check.REPORT_NAME}.json"
    return done, json.loads(path.read_text()) if path.is_file() else None


def by_name(entry):
    """{check name: check} of one section's report entry."""
    return {c["name"]: c for c in entry["checks"]}


def leaves(value):
    """Every scalar in a check's values, nested lists and dicts included."""
    if isinstance(value, dict):
        return [leaf for v in value.values() for leaf in leaves(v)]
    if isinstance(value, list):
        return [leaf for v in value for leaf in leaves(v)]
    return [value]


def quick_context(out, device):
    """A gpu_check.Context of the quick sizes on `device`, its dataset rendered and registered (the data section)."""
    ctx = gpu_check.make_context(gpu_check.parse_args(["--device", device, "--quick", "--out", str(out)]),
                                 str(out / "work"))
    os.makedirs(ctx.work_dir)
    assert gpu_check.run_section("data", ctx)["status"] == "pass"
    return ctx


@pytest.fixture(scope="module")
def dry_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("gpu_check")
    done, report = run_dry(out)
    assert report is not None, done.stdout[-3000:] + done.stderr[-3000:]
    return done, report, out


def test_dry_run_passes_within_its_budget(dry_run):
    done, report, out = dry_run
    assert done.returncode == 0 and report["passed"], done.stdout[-3000:] + done.stderr[-3000:]
    assert report["wall_s"] < gpu_check.BUDGET_S[True] == report["budget_s"]
    assert report["environment"]["device"] == "cpu" and report["environment"]["quick"]
    text = (out / f"{gpu_check.REPORT_NAME}.md").read_text()
    assert text.startswith("# GPU check: PASS")
    assert all(f"## {name}: " in text for name in gpu_check.SECTION_NAMES)
    assert not [name for name in os.listdir(out) if name.startswith(".work_")]  # the runs were removed


def test_dry_run_reports_every_section_pass_or_skipped_with_a_reason_and_finite_numbers(dry_run):
    _, report, _ = dry_run
    assert [s["name"] for s in report["sections"]] == list(gpu_check.SECTION_NAMES)
    for entry in report["sections"]:
        assert entry["status"] in ("pass", "skipped") and entry["seconds"] > 0, entry["name"]
        for c in entry["checks"]:
            assert c["status"] in ("pass", "skipped"), (entry["name"], c)
            assert c["status"] == "pass" or c["reason"], (entry["name"], c)
            numbers = [v for v in leaves(c["values"]) if not isinstance(v, (bool, str))]
            assert all(isinstance(v, (int, float)) and math.isfinite(v) for v in numbers), (entry["name"], c)


def test_dry_run_checks_what_the_cpu_can_and_says_why_it_skips_the_rest(dry_run):
    _, report, _ = dry_run
    sections = {s["name"]: by_name(s) for s in report["sections"]}
    parity = sections["parity"]
    for key in gpu_check.PARITY_PRESETS:
        fp32 = parity[f"fp32 {key}: the CPU's losses"]
        assert fp32["status"] == "pass" and fp32["values"]["first_rel"] == fp32["values"]["trained_rel"] == 0
        assert "CUDA" in parity[f"fp16 {key}: finite losses"]["reason"]
    scaler = parity["fp32 GradScaler: skips an overflowing step and recovers"]
    assert scaler["values"]["scale_after"] == gpu_check.RECOVERY_SCALE and "passed" in scaler["reason"]
    assert all(sections["speed"][f"fp32 {kind}"]["values"]["steps_per_s"] > 0 for kind in ("ours", "authors"))
    assert sections["ddp"]["torchrun --nproc_per_node 1: two DDP steps"]["values"]["backend"] == "gloo"
    assert sections["ddp"]["the same steps without DDP"]["values"]["update_difference"] == 0  # gloo: bit-exact
    training = sections["training"]
    assert training["--resume trains the last epoch as the uninterrupted run"]["values"]["max_weight_difference"] == 0
    assert training["--resume restores a checkpoint bit-exactly"]["status"] == "pass"
    assert training["cpu_setting: a CPU checkpoint loads on the cpu"]["status"] == "pass"
    assert "--quick" in training["paper setting: validation AbsRel falls"]["reason"]
    assert sections["loading"]["the loader keeps the device busy"]["values"]["s_per_step_cached"] > 0


def test_the_time_guard_fails_the_check_and_skips_what_is_left(tmp_path):
    done, report = run_dry(tmp_path, "--budget_s", str(GUARD_BUDGET_S))
    assert done.returncode == 1 and not report["passed"]
    statuses = [s["status"] for s in report["sections"]]
    stopped = statuses.index("fail")
    after = report["sections"][stopped + 1:]
    assert statuses[:stopped] == ["pass"] * stopped and [s["status"] for s in after] == ["skipped"] * len(after)
    guard = by_name(report["sections"][stopped])["time guard"]
    assert guard["reason"] == f"stopped at the budget of {GUARD_BUDGET_S} s"
    assert [s["name"] for s in report["sections"]] == list(gpu_check.SECTION_NAMES)
    assert all("time guard" in s["checks"][0]["reason"] for s in after)
    assert "FAIL" in done.stdout


def test_the_full_profile_makes_valid_cuda_configs_with_enough_batches(tmp_path):
    """The sizes only the GPU run uses, built as it builds them (no CUDA needed to make a Config): the paper's
    setting where the check trains at it, and enough training items for every loop over batches."""
    ctx = gpu_check.make_context(gpu_check.parse_args(["--device", "cuda", "--out", str(tmp_path)]), str(tmp_path))
    assert ctx.profile is gpu_check.FULL and ctx.budget_s == gpu_check.BUDGET_S[False] == 480
    paper = train.parse_config(gpu_check.job_argv(ctx, "paper", gpu_check.PAPER_SETTING | ctx.profile.paper))
    assert (paper.depth_net, paper.height, paper.width, paper.batch_size, paper.learning_rate, paper.num_workers,
            paper.precision, paper.device) == ("mpvit_small", 256, 320, 12, 1e-4, 4, "fp32", "cuda")
    speed = gpu_check.step_config(ctx, "o", "fp16", fields=ctx.profile.speed)
    assert (speed.depth_net, speed.height, speed.width, speed.batch_size) == ("mpvit_small", 256, 320, 12)
    cpu = train.parse_config(gpu_check.job_argv(ctx, "cpu_setting", ctx.profile.cpu_setting))
    assert (cpu.depth_net, cpu.height, cpu.width, cpu.batch_size, cpu.num_epochs) == ("mpvit_tiny", 64, 96, 8, 6)
    assert gpu_check.step_config(ctx, "o").depth_net == "mpvit_small"
    render = ctx.profile.render
    items = (render["scenes"] - render["test_scenes"] - render["val_scenes"]) * (render["frames"] - 2)
    assert items // paper.batch_size > ctx.profile.loader_steps and items // cpu.batch_size * cpu.num_epochs >= 250


@pytest.mark.usefixtures("one_thread")
def test_the_resume_check_fails_a_resume_that_forgets_the_random_state(tmp_path, monkeypatch):
    """Preset a (the cheapest) resumed without its random state: other colour jitter, so the two resumed runs agree
    with each other and not with the uninterrupted run -- a resume bug on a deterministic device."""
    ctx = quick_context(tmp_path, "cpu")
    job = gpu_check.run_main_job(ctx, "forgetful", gpu_check.QUICK.cpu_setting | dict(preset="a"))
    monkeypatch.setattr(train, "set_rng_state", lambda state: None)
    result = gpu_check.resume_check(ctx, job)
    assert result["status"] == "fail" and "--resume changes the training" in result["reason"], result
    assert result["values"]["rerun_weight_difference"] == 0 < result["values"]["max_weight_difference"]


# ---------------------------------------------------------------------------
# On a GPU: every section at the quick sizes on CUDA
# ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def cuda_report(tmp_path_factory):
    """{section name: report entry} of every section run once on CUDA at the quick sizes."""
    ctx = quick_context(tmp_path_factory.mktemp("gpu_check_cuda"), "cuda")
    return {name: gpu_check.run_section(name, ctx) for name in gpu_check.SECTION_NAMES if name != "data"}


@pytest.mark.cuda
@pytest.mark.parametrize("name", gpu_check.SECTION_NAMES[1:])  # data: quick_context's
def test_no_check_fails_on_cuda(cuda_report, name):
    failed = [c for c in cuda_report[name]["checks"] if c["status"] == "fail"]
    assert not failed, failed


@pytest.mark.cuda
def test_cuda_runs_fp16_its_grad_scaler_and_bf16(cuda_report):
    parity = by_name(cuda_report["parity"])
    for key in gpu_check.PARITY_PRESETS:
        assert parity[f"fp16 {key}: finite losses"]["status"] == "pass"
        assert parity[f"bf16 {key}: finite losses"]["status"] == ("pass" if torch.cuda.is_bf16_supported() else
                                                                  "skipped")
        assert "tf32_first_rel" in parity[f"fp32 {key}: the CPU's losses"]["values"]
    scaler = parity["fp16 GradScaler: skips an overflowing step and recovers"]
    assert scaler["status"] == "pass" and scaler["values"]["enabled_by_train"]


@pytest.mark.cuda
def test_cuda_ddp_uses_nccl_and_the_loader_pins_its_batches(cuda_report):
    assert by_name(cuda_report["ddp"])["backend NCCL"]["status"] == "pass"
    assert by_name(cuda_report["loading"])["batches in pinned memory"]["status"] == "pass"


@pytest.mark.cuda
def test_cuda_speed_reports_every_precision_and_its_peak_memory(cuda_report):
    speed = by_name(cuda_report["speed"])
    for precision in ("fp32", "fp16"):
        for kind in ("ours", "authors"):
            assert speed[f"{precision} {kind}"]["values"]["peak_gib"] > 0
    assert speed["fp32 ours"]["values"]["s_over_authors"] > 0


@pytest.mark.cuda
def test_a_cuda_random_state_restores_onto_the_current_gpu():
    """train.rng_state keeps this process's GPU state only, so a checkpoint of a multi-GPU run resumes on one GPU."""
    torch.manual_seed(0)
    state = train.rng_state()
    assert state["cuda"].dtype == torch.uint8 and torch.equal(state["cuda"], torch.cuda.get_rng_state())
    expected = torch.rand(4, device="cuda")  # (4,)
    train.set_rng_state(state)
    torch.testing.assert_close(torch.rand(4, device="cuda"), expected, rtol=0, atol=0)
