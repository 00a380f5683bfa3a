"""benchmarks/provenance.py: the code fingerprint follows a job's functions (by global name, through one of our
modules' attributes, a registry, a class's methods) and changes with their code and constants but not with
docstrings or comments; the data fingerprint changes with a file's bytes but not with COLMAP's run summary."""
import importlib
import os
import sys
import textwrap
import types

import pytest

import poses
from benchmarks import learning, provenance

HELPER = '''
"""A helper module."""
SCALE = 2.0  # a constant the job reads


def double(x):
    """Doubles."""
    return SCALE * x


class Net:
    def forward(self, x):
        return double(x)


def unused(x):
    return x
'''
JOB = '''
import helper_mod

REGISTRY = {"net": helper_mod.Net}


def job(x):
    """Runs the job."""
    return REGISTRY["net"]().forward(x) + helper_mod.double(x)  # a comment
'''

DEFAULTS_HELPER = '''
FACTOR = 3.0  # read only as a default argument


def triple(x):
    return 3 * x


def scaled(x, factor=FACTOR, *, then=triple):
    return then(factor * x)
'''
DEFAULTS_JOB = '''
import helper_mod


def job(x):
    return helper_mod.scaled(x)
'''


@pytest.fixture
def modules(tmp_path, monkeypatch):
    """Write the two modules into a fresh folder treated as the repository; returns a function that (re)writes one
    module's text and returns the job's fingerprint."""
    monkeypatch.setattr(provenance, "REPO", str(tmp_path))
    monkeypatch.syspath_prepend(str(tmp_path))
    texts = {"helper_mod": HELPER, "job_mod": JOB}

    def fingerprint(**changed):
        texts.update(changed)
        for name, text in texts.items():
            (tmp_path / f"{name}.py").write_text(textwrap.dedent(text))
            sys.modules.pop(name, None)
        importlib.invalidate_caches()
        return provenance.code_fingerprint([importlib.import_module("job_mod").job])

    yield fingerprint
    for name in texts:
        sys.modules.pop(name, None)


def test_code_fingerprint_follows_the_job_and_ignores_documentation(modules):
    base = modules()
    assert {"job_mod.job", "helper_mod.double", "helper_mod.Net.forward", "helper_mod.SCALE",
            "job_mod.REGISTRY"} <= set(base)
    assert "helper_mod.unused" not in base  # not reachable from the job
    documented = modules(helper_mod=HELPER.replace('"""Doubles."""', '"""Doubles x, documented."""')
                         .replace("# a constant the job reads", "# edited comment"))
    assert documented == base
    changed = modules(helper_mod=HELPER.replace("return SCALE * x", "return SCALE * x + 0"))
    assert provenance.differences(base, changed) == ["helper_mod.double"]
    constant = modules(helper_mod=HELPER.replace("SCALE = 2.0", "SCALE = 3.0"))
    assert provenance.differences(base, constant) == ["helper_mod.SCALE"]
    method = modules(helper_mod=HELPER.replace("return double(x)", "return -double(x)"))
    assert provenance.differences(base, method) == ["helper_mod.Net.forward"]


def test_a_constant_read_only_as_a_default_argument_is_fingerprinted(modules):
    """`def scaled(x, factor=FACTOR)` reads FACTOR when its module loads, not in its code: the default's value is
    recorded, a function given as a default is followed, and a fingerprint recorded before defaults were is
    compared without them (code_differences)."""
    base = modules(helper_mod=DEFAULTS_HELPER, job_mod=DEFAULTS_JOB)
    assert "helper_mod.FACTOR" not in base and "helper_mod.triple" in base
    changed = modules(helper_mod=DEFAULTS_HELPER.replace("FACTOR = 3.0", "FACTOR = 4.0"))
    assert provenance.differences(base, changed) == ["helper_mod.scaled" + provenance.DEFAULTS]
    followed = modules(helper_mod=DEFAULTS_HELPER.replace("return 3 * x", "return 4 * x"))
    assert provenance.differences(base, followed) == ["helper_mod.triple"]
    before = {key: value for key, value in base.items() if not key.endswith(provenance.DEFAULTS)}
    assert provenance.code_differences(before, changed) == []
    assert provenance.code_differences(base, changed) == ["helper_mod.scaled" + provenance.DEFAULTS]
    assert provenance.code_differences(before, followed) == ["helper_mod.triple"]


def test_data_fingerprint_follows_the_files_but_not_colmaps_summary(tmp_path):
    (tmp_path / "scene").mkdir()
    (tmp_path / "scene" / "poses.txt").write_text("1 0 0")
    (tmp_path / "scene" / "summary.json").write_text('{"seconds": 1}')
    base = provenance.data_fingerprint(str(tmp_path))
    (tmp_path / "scene" / "summary.json").write_text('{"seconds": 2}')
    (tmp_path / "scene" / poses.COLMAP_LOG_NAME).write_text("E20261222 04:04:09.832329 1 sfm.cc:409] Failed")
    (tmp_path / ".lock").write_text("")
    assert provenance.data_fingerprint(str(tmp_path)) == base
    (tmp_path / "scene" / "poses.txt").write_text("1 0 1")
    assert provenance.data_fingerprint(str(tmp_path)) != base


def test_data_fingerprint_leaves_out_the_named_top_level_folders(tmp_path):
    (tmp_path / "scene_000").mkdir()
    (tmp_path / "scene_000" / "000000.jpg").write_bytes(b"jpeg")
    (tmp_path / "colmap" / "scene_000").mkdir(parents=True)
    (tmp_path / "colmap" / "scene_000" / "poses.txt").write_text("1 0 0")
    renders = provenance.data_fingerprint(str(tmp_path), skip_dirs=("colmap",))
    whole = provenance.data_fingerprint(str(tmp_path))
    (tmp_path / "colmap" / "scene_000" / "poses.txt").write_text("1 0 1")
    assert provenance.data_fingerprint(str(tmp_path), skip_dirs=("colmap",)) == renders
    assert provenance.data_fingerprint(str(tmp_path)) != whole
    (tmp_path / "scene_000" / "colmap").mkdir()  # only a top-level folder of that name is left out
    (tmp_path / "scene_000" / "colmap" / "x").write_text("x")
    assert provenance.data_fingerprint(str(tmp_path), skip_dirs=("colmap",)) != renders


def test_the_learning_benchmarks_fingerprint_covers_the_training_step():
    """The fingerprint of learning.run_job reaches the training step, the networks and the losses it trains with."""
    fingerprint = provenance.code_fingerprint([learning.run_job])
    assert {"train.train_batch", "train.compute_losses", "losses.photometric_error", "train.learning_rate_factor",
            "benchmarks.yardstick.train_supervised", "train.CPU_SETTING"} <= set(fingerprint)
    assert any(key.startswith("gasmono.") and key.endswith(".forward") for key in fingerprint)
    assert "train.main" not in fingerprint  # the command line is not the training step


def test_a_module_run_with_python_m_keeps_its_import_name(monkeypatch):
    """`python -m benchmarks.learning` names the module "__main__"; its fingerprint keys must be those of an import
    (`from benchmarks import learning`), or every result would be stale for the other."""
    main = types.ModuleType("__main__")
    main.__spec__ = types.SimpleNamespace(name="benchmarks.learning")
    monkeypatch.setitem(sys.modules, "__main__", main)
    assert provenance.module_name("__main__") == "benchmarks.learning"
    assert provenance.module_name("train") == "train"


def test_machine_names_the_cpu_and_its_widest_vector_unit(tmp_path):
    path = tmp_path / "cpuinfo"
    for flags, unit in (("fpu sse2 avx2 fma", "AVX2"), ("avx2 avx512f", "AVX-512"),
                        ("avx2 avx512f avx512_bf16 amx_bf16 amx_tile", "AMX"), ("fpu sse2", "baseline")):
        path.write_text(f"processor\t: 0\nmodel name\t: Some CPU\nflags\t\t: {flags}\n\nprocessor\t: 1\n")
        assert provenance.machine(str(path)) == f"Some CPU, {unit}"
    assert provenance.machine(str(tmp_path / "absent")) == "unknown"


def test_renamed_locals_keep_the_fingerprint_and_a_changed_operation_does_not(modules):
    base = modules()
    renamed = modules(job_mod=JOB.replace("def job(x):", "def job(value):").replace("forward(x)", "forward(value)")
                      .replace("double(x)", "double(value)"))
    assert renamed == base
    operation = modules(job_mod=JOB.replace(") + helper_mod", ") - helper_mod"))
    assert provenance.differences(base, operation) == ["job_mod.job"]
    other_global = modules(job_mod=JOB.replace("helper_mod.double(x)", "helper_mod.Net().forward(x)"))
    assert "job_mod.job" in provenance.differences(base, other_global)


def test_what_a_benchmark_stops_at_is_neither_recorded_nor_followed(modules):
    base = modules()
    stopped = provenance.code_fingerprint([sys.modules["job_mod"].job], stop=("helper_mod.Net",))
    assert "helper_mod.Net.forward" not in stopped and "job_mod.job" in stopped
    assert "helper_mod.double" in stopped  # still reached from job itself
    only_double = provenance.code_fingerprint([sys.modules["job_mod"].job], stop=("helper_mod.double",))
    assert "helper_mod.double" not in only_double and "helper_mod.SCALE" not in only_double  # read by double only
    assert set(only_double) < set(base)


class StubBar:
    """train.ProgressBar stubbed out: shows nothing."""
    later_s = None

    def __init__(self, *args, **kwargs):
        pass

    def update(self, *args):
        pass

    def close(self):
        pass


def nothing(*args, **kwargs):
    return None


# learning.NO_EFFECT, each replaced by a stub of its return type that computes nothing
STUBS = {"train.first_estimate": nothing, "train.seconds_after_epoch": nothing,
         "train.time_left": lambda *a, **k: ("", {"seconds": 0.0}), "train.epoch_line": lambda *a, **k: "",
         "train.format_eta": lambda *a, **k: "", "train.format_duration": lambda *a, **k: "",
         "train.planned_batches": lambda *a, **k: 0, "train.ProgressBar": StubBar, "train.plot_losses": nothing,
         "train.plot_depths": nothing, "train.save_figure": nothing, "train.metrics_table": lambda *a, **k: "",
         "train.precision_line": lambda *a, **k: "", "poses.format_report": lambda *a, **k: "",
         "poses.progress_bar": lambda *a, **k: "", "train.rng_state": lambda: {}, "train.set_rng_state": nothing,
         "train.say_once": nothing}


def test_a_job_with_everything_that_cannot_change_a_result_stubbed_out_trains_the_same_weights(
        tmp_path, monkeypatch, one_thread):
    """The check of learning.NO_EFFECT: a short run (MPViT, ISD's two iterations, 2 epochs) trains bit-identical
    weights and metrics with every listed function replaced by a stub that computes nothing; stubbing a function of
    the training step (the learning-rate schedule) changes them."""
    import torch

    import data
    import train
    assert set(STUBS) == set(learning.NO_EFFECT)
    root = tmp_path / "rooms"
    data.write_synthetic_dataset(str(root), scenes=2, frames=7, height=64, width=64, seed=0)

    def run(name):
        cfg = train.make_config(dict(data_path=str(root), preset="m", mpvit="mpvit_tiny", height=64, width=64,
                                     batch_size=2, num_epochs=2, max_steps=4, isd_start_epoch=0, num_workers=0,
                                     log_dir=str(tmp_path / "runs"), model_name=name, quiet=True, precision="fp32"))
        metrics = train.train(cfg)
        folder = train.last_checkpoint(str(tmp_path / "runs" / name / "models"))
        weights = torch.load(os.path.join(folder, "depth.pth"), weights_only=True)
        return metrics, weights

    metrics, weights = run("plain")
    for name, stub in STUBS.items():
        module, attribute = name.split(".")
        monkeypatch.setattr(sys.modules[module], attribute, stub)
    stub_metrics, stub_weights = run("stubbed")
    assert stub_metrics == metrics
    assert weights.keys() == stub_weights.keys()
    assert all(torch.equal(weights[k], stub_weights[k]) for k in weights if isinstance(weights[k], torch.Tensor))
    monkeypatch.setattr(train, "set_learning_rates", nothing)  # the control: a stub on the training path shows
    control = run("control")[1]
    assert not all(torch.equal(weights[k], control[k]) for k in weights if isinstance(weights[k], torch.Tensor))
