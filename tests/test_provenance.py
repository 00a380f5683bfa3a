"""benchmarks/provenance.py: the code fingerprint follows a job's functions (by global name, through one of our
modules' attributes, a registry, a class's methods) and changes with their code and constants but not with
docstrings or comments; the data fingerprint changes with a file's bytes but not with COLMAP's run summary."""
import importlib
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
