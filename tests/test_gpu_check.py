"""benchmarks/gpu_check.py: the CPU dry run (`--device cpu --quick`: the GPU check's code at tiny sizes) as a
subprocess, its report read section by section; the full profile's configs; and, marked `cuda` (skipped without a
GPU, tests/conftest.py), every section at the quick sizes on CUDA with what only CUDA runs: fp16, bf16, NCCL, GPU
memory."""
import argparse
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
DRY_RUN_TIMEOUT_S = 360  # ours: the dry run takes under 3 minutes on 2 shared cores (measured: 2 min, load 4)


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


@pytest.fixture(scope="module")
def dry_run(tmp_path_factory):
    """`python -m benchmarks.gpu_check --device cpu --quick` in a subprocess, 1 thread -> (CompletedProcess, the
    JSON report)."""
    out = tmp_path_factory.mktemp("gpu_check")
    command = [sys.executable, "-m", "benchmarks.gpu_check", "--device", "cpu", "--quick", "--out", str(out),
               "--threads", "1"]
    done = subprocess.run(command, cwd=ROOT_DIR, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True,
                          text=True, timeout=DRY_RUN_TIMEOUT_S)
    path = out / gpu_check.REPORT
    assert path.is_file(), done.stdout[-3000:] + done.stderr[-3000:]
    assert not [name for name in os.listdir(out) if name.startswith(".work_")]  # the runs were removed
    return done, json.loads(path.read_text())


def test_dry_run_reports_every_section_pass_or_skipped_with_a_reason_and_finite_numbers(dry_run):
    done, report = dry_run
    assert done.returncode == 0 and report["passed"], done.stdout[-3000:] + done.stderr[-3000:]
    assert report["environment"]["device"] == "cpu" and "PASS" in done.stdout
    assert [s["name"] for s in report["sections"]] == list(gpu_check.SECTIONS)
    for entry in report["sections"]:
        assert entry["status"] in ("pass", "skipped") and entry["seconds"] > 0, entry["name"]
        for c in entry["checks"]:
            assert c["status"] in ("pass", "skipped"), (entry["name"], c)
            assert c["status"] == "pass" or c["reason"], (entry["name"], c)
            numbers = [v for v in leaves(c["values"]) if not isinstance(v, (bool, str))]
            assert all(isinstance(v, (int, float)) and math.isfinite(v) for v in numbers), (entry["name"], c)


def test_dry_run_checks_what_the_cpu_can_and_says_why_it_skips_the_rest(dry_run):
    _, report = dry_run
    sections = {s["name"]: by_name(s) for s in report["sections"]}
    for key in gpu_check.PARITY_PRESETS:  # the CPU against itself: the same kernels, bit for bit
        fp32 = sections["parity"][f"fp32 {key}: the CPU's losses"]
        assert fp32["status"] == "pass" and fp32["values"]["first_rel"] == fp32["values"]["trained_rel"] == 0
    speed = sections["speed"]
    assert all(speed[f"fp32 {kind}"]["values"]["steps_per_s"] > 0 for kind in ("ours", "authors"))
    assert speed["fp32 ours"]["values"]["s_over_authors"] > 0 and "CUDA" in speed["fp16 ours"]["reason"]
    ddp = sections["ddp"]
    assert ddp["torchrun --nproc_per_node 1: two DDP steps on gloo"]["values"]["backend"] == "gloo"
    assert ddp["the same steps without DDP"]["values"]["first_rel"] == 0  # gloo on the CPU: bit-exact
    job = sections["main job"]
    assert "--quick" in job["validation AbsRel falls"]["reason"]
    assert job["the cpu checkpoint on the CPU: the same depth"]["values"]["disparity_difference"] == 0


def test_the_full_profile_makes_valid_cuda_configs_with_enough_batches(tmp_path):
    """The sizes only the GPU run uses, built as it builds them (no CUDA needed to make a Config): the paper's
    setting of the speed cases, and enough training items for the main job's ~300 batches."""
    ctx = gpu_check.make_context(argparse.Namespace(device="cuda", quick=False, out=str(tmp_path), threads=0), "")
    assert ctx.profile is gpu_check.FULL
    speed = gpu_check.step_config(ctx, "o", "fp16", fields=ctx.profile.speed)
    assert (speed.depth_net, speed.height, speed.width, speed.batch_size, speed.device) == \
        ("mpvit_small", 256, 320, 12, "cuda")
    job = train.parse_config(["--data", "synthetic", "--num_epochs", str(ctx.profile.main_job["num_epochs"])])
    assert (job.depth_net, job.height, job.width, job.batch_size) == ("mpvit_tiny", 64, 96, 8)
    assert gpu_check.step_config(ctx, "o").depth_net == "mpvit_small"
    render = ctx.profile.render
    items = (render["scenes"] - render["test_scenes"] - render["val_scenes"]) * (render["frames"] - 2)
    assert items // job.batch_size * job.num_epochs >= 250


# ---------------------------------------------------------------------------
# On a GPU: every section at the quick sizes on CUDA
# ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def cuda_report(tmp_path_factory):
    """{section name: report entry} of every section run once on CUDA at the quick sizes."""
    out = tmp_path_factory.mktemp("gpu_check_cuda")
    ctx = gpu_check.make_context(argparse.Namespace(device="cuda", quick=True, out=str(out), threads=0), str(out))
    return {name: gpu_check.run_section(name, ctx) for name in gpu_check.SECTIONS}


@pytest.mark.cuda
@pytest.mark.parametrize("name", list(gpu_check.SECTIONS))
def test_no_check_fails_on_cuda(cuda_report, name):
    failed = [c for c in cuda_report[name]["checks"] if c["status"] == "fail"]
    assert not failed, failed


@pytest.mark.cuda
def test_cuda_runs_fp16_and_bf16_uses_nccl_and_reports_gpu_memory(cuda_report):
    speed = by_name(cuda_report["speed"])
    for kind in ("ours", "authors"):
        assert speed[f"fp16 {kind}"]["status"] == "pass" and speed[f"fp16 {kind}"]["values"]["peak_gib"] > 0
        assert speed[f"bf16 {kind}"]["status"] == ("pass" if torch.cuda.is_bf16_supported() else "skipped")
    assert "tf32_first_rel" in by_name(cuda_report["parity"])["fp32 o: the CPU's losses"]["values"]
    assert by_name(cuda_report["ddp"])["torchrun --nproc_per_node 1: two DDP steps on nccl"]["status"] == "pass"


@pytest.mark.cuda
def test_a_cuda_random_state_restores_onto_the_current_gpu():
    """train.rng_state keeps this process's GPU state only, so a checkpoint of a multi-GPU run resumes on one GPU."""
    torch.manual_seed(0)
    state = train.rng_state()
    assert state["cuda"].dtype == torch.uint8 and torch.equal(state["cuda"], torch.cuda.get_rng_state())
    expected = torch.rand(4, device="cuda")  # (4,)
    train.set_rng_state(state)
    torch.testing.assert_close(torch.rand(4, device="cuda"), expected, rtol=0, atol=0)
