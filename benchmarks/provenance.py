"""What a benchmark result was computed from: the code of the job it ran, the data, the commit, the CPU. A result
is *stale* when its recorded fingerprints differ from the current ones (benchmarks/learning.py's store compares them).

The code fingerprint is a static closure: from a job's entry function, every function of this repository it can
reach by name (globals, attributes of our modules, methods of our classes, registries, `torch.compile` wrappers),
each as a digest of its syntax tree without docstrings, comments or local names, the values of its default
arguments and the value of every constant they read; what cannot change a number (`stop`) is not followed. It
over-approximates what a run executes: an edit can stale a result without touching its path, never the reverse.
"""
import ast
import dataclasses
import functools
import hashlib
import inspect
import os
import subprocess
import sys
import textwrap
import types

import train

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# ours: COLMAP's per-sequence summary and log hold run times and clock readings; poses.txt holds its result
DATA_SKIPPED = ("summary.json", "colmap.log")
ISA_UNITS = (("amx_bf16", "AMX"), ("avx512f", "AVX-512"), ("avx2", "AVX2"))  # ours: /proc/cpuinfo flag, widest first
CONSTANT_TYPES = (bool, int, float, complex, str, bytes, type(None))
DEFAULTS = ".__defaults__"  # ours: "<function key>.__defaults__" holds the values of its default arguments


def ours(module_name):
    """Whether a module is this repository's own code (not the standard library or a package in the venv)."""
    module = sys.modules.get(module_name)
    path = os.path.abspath(getattr(module, "__file__", None) or "")
    return path.startswith(REPO + os.sep) and os.sep + ".venv" + os.sep not in path


def module_name(name):
    """A module's import name, also when it runs as `python -m package.module` (then named "__main__")."""
    spec = getattr(sys.modules.get(name), "__spec__", None)
    return spec.name if name == "__main__" and spec is not None else name


def local_names(tree):
    """The names a function binds itself (parameters, assignment targets), in order, but global or nonlocal ones."""
    outer = {n for node in ast.walk(tree) if isinstance(node, (ast.Global, ast.Nonlocal)) for n in node.names}
    bound = [node.arg for node in ast.walk(tree) if isinstance(node, ast.arg)]
    bound += [node.id for node in ast.walk(tree) if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store)]
    return [n for n in dict.fromkeys(bound) if n not in outer]


def function_digest(function):
    """sha1 of a function's syntax tree without docstrings, its local names replaced by their order of appearance."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(function)))
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and body and \
                isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) and \
                isinstance(body[0].value.value, str):
            node.body = body[1:] or [ast.Pass()]
    renamed = {name: f"_{i}" for i, name in enumerate(local_names(tree))}
    for node in ast.walk(tree):
        if isinstance(node, ast.arg) and node.arg in renamed:
            node.arg = renamed[node.arg]
        elif isinstance(node, ast.Name) and node.id in renamed:
            node.id = renamed[node.id]
    return hashlib.sha1(ast.dump(tree, include_attributes=False).encode()).hexdigest()


def stable_repr(value):
    """A repr without memory addresses: functions and classes by qualified name, containers element-wise."""
    if isinstance(value, (types.FunctionType, type)):
        return f"{module_name(value.__module__)}.{value.__qualname__}"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{stable_repr(k)}: {stable_repr(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple, set, frozenset)):
        items = sorted(map(stable_repr, value)) if isinstance(value, (set, frozenset)) else map(stable_repr, value)
        return f"{type(value).__name__}(" + ", ".join(items) + ")"
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return f"{type(value).__qualname__}(" + ", ".join(
            f"{f.name}={stable_repr(getattr(value, f.name))}" for f in dataclasses.fields(value)) + ")"
    if isinstance(value, CONSTANT_TYPES):
        return repr(value)
    return type(value).__qualname__  # an object (a device, a compiled graph...): only its kind


def default_values(function):
    """A function's default argument values, positional then keyword-only: `def f(x, alpha=SSIM_WEIGHT)` reads
    SSIM_WEIGHT when its module loads, not in its code, so only the value tells that the constant changed."""
    keyword = function.__kwdefaults__ or {}
    return tuple(function.__defaults__ or ()) + tuple(keyword[name] for name in sorted(keyword))


def code_differences(recorded, current):
    """`differences` of two code fingerprints; one recorded before default arguments were (2026-12-25: no key ends
    in DEFAULTS) is compared without them, its functions' digests still naming each default's expression."""
    if not any(key.endswith(DEFAULTS) for key in recorded):
        current = {key: value for key, value in current.items() if not key.endswith(DEFAULTS)}
    return differences(recorded, current)


def code_names(code):
    """Every global or attribute name a code object and its nested functions, lambdas and comprehensions use."""
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= code_names(const)
    return names


def referenced(value):
    """The functions a module-level value leads to: itself, a compiled or partial function's target, the methods of
    one of our classes (or an instance's), the elements of a container."""
    if isinstance(value, functools.partial):
        return referenced(value.func)
    if hasattr(value, "_torchdynamo_orig_callable"):  # torch.compile(f): the function dynamo traces
        return referenced(value._torchdynamo_orig_callable)
    if isinstance(value, types.FunctionType):
        return [value]
    if isinstance(value, type) and ours(value.__module__):
        found = []
        for attr in vars(value).values():
            attr = attr.fget if isinstance(attr, property) else getattr(attr, "__func__", attr)
            found += [attr] if isinstance(attr, types.FunctionType) else []
        return found
    if isinstance(value, dict):
        return [f for v in value.values() for f in referenced(v)]
    if isinstance(value, (list, tuple, set, frozenset)):
        return [f for v in value for f in referenced(v)]
    if dataclasses.is_dataclass(value) or ours(type(value).__module__):
        return referenced(type(value))
    return []


def stopped(key, stop):
    """Whether a fingerprint key is one of `stop`'s names or a method of one of its classes."""
    return any(key == name or key.startswith(name + ".") for name in stop)


def code_fingerprint(entries, stop=()):
    """{"module.qualname": digest} of every function of ours reachable from `entries`, {"module.qualname" + DEFAULTS:
    repr} of its default arguments' values and {"module.NAME": repr} of every constant they read; the names in `stop`
    (and their classes' methods) are neither recorded nor followed."""
    fingerprint, stack = {}, list(entries)
    while stack:
        function = stack.pop()
        key = f"{module_name(function.__module__)}.{function.__qualname__}"
        generated = not function.__code__.co_filename.startswith(REPO)  # a dataclass's __init__, a NamedTuple's
        if key in fingerprint or not ours(function.__module__) or generated or stopped(key, stop):
            continue
        fingerprint[key] = function_digest(function)
        defaults = default_values(function)
        if defaults:
            fingerprint[key + DEFAULTS] = stable_repr(defaults)
            stack += [found for value in defaults for found in referenced(value)]
        names = code_names(function.__code__)
        scope = function.__globals__
        values = [(f"{module_name(function.__module__)}.{n}", scope[n]) for n in names if n in scope]
        values += [(f"{module_name(v.__name__)}.{n}", getattr(v, n)) for _, v in list(values)
                   if isinstance(v, types.ModuleType) and ours(v.__name__) for n in names if hasattr(v, n)]
        for name, value in values:
            if isinstance(value, types.ModuleType):
                continue
            found = referenced(value)
            stack += found
            function_like = isinstance(value, (types.FunctionType, type)) or found and callable(value)
            if not (function_like or stopped(name, stop)):
                fingerprint[name] = stable_repr(value)  # a constant or a registry: its value
    return dict(sorted(fingerprint.items()))


def data_fingerprint(root, skip_dirs=()):
    """sha256 of every file under a folder (path and bytes), but hidden ones, DATA_SKIPPED and top-level skip_dirs."""
    digest = hashlib.sha256()
    for folder, dirs, files in sorted(os.walk(root)):
        dirs.sort()
        if os.path.relpath(folder, root).split(os.sep)[0] in skip_dirs:
            continue
        for name in sorted(files):
            if name.startswith(".") or name in DATA_SKIPPED:
                continue
            path = os.path.join(folder, name)
            digest.update(os.path.relpath(path, root).encode() + b"\0")
            with open(path, "rb") as f:
                digest.update(f.read())
    return digest.hexdigest()


def machine(path="/proc/cpuinfo"):
    """The CPU: its model name and widest vector unit, e.g. "Intel(R) Xeon(R) Processor, AMX" ("unknown" without
    /proc/cpuinfo). COLMAP's poses differ in bytes between CPU kinds (measured: an AVX2 EPYC, an AMX Xeon)."""
    if not os.path.isfile(path):
        return "unknown"
    with open(path) as f:
        model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "unknown")
    flags = train.cpu_flags(path)
    unit = next((name for flag, name in ISA_UNITS if flag in flags), "baseline")
    return f"{model}, {unit}"


def git_commit():
    """(HEAD's commit, whether tracked files differ from it); (None, None) outside a git checkout."""
    try:
        run = functools.partial(subprocess.run, cwd=REPO, capture_output=True, text=True, check=True)
        return run(["git", "rev-parse", "HEAD"]).stdout.strip(), bool(run(["git", "status", "--porcelain",
                                                                            "--untracked-files=no"]).stdout.strip())
    except (OSError, subprocess.CalledProcessError):
        return None, None


def differences(recorded, current):
    """Keys whose values differ between two fingerprints, or that only one has (sorted)."""
    return sorted(k for k in recorded.keys() | current.keys() if recorded.get(k) != current.get(k))


def command_line(script, argv=None):
    """The command a benchmark ran as: `python -m benchmarks.<script>` and its arguments (default sys.argv's)."""
    return " ".join([f"python -m benchmarks.{script}"] + (sys.argv[1:] if argv is None else list(argv)))
