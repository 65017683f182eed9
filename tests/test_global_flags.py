"""Library code leaves JAX's process-wide flags alone: only a command's ``run(args)`` in
``qcar_jax/cli/`` turns x64 on (``qcar sweep``, ``tune``, ``fit-plant``, ``fit-rig``, ``calibrate-rig`` with
``jax.config.update``; ``reproduce`` with ``jax.enable_x64``), and only
``qcar_jax.use_cpu_cores`` edits ``XLA_FLAGS`` or reaches into ``jax._src``. A float64 sweep,
tune, calibration or reproduction called as a library function without x64 says what to do
instead of flipping it.

The run-time checks start fresh interpreters: this test process has x64 on (conftest)."""

import ast
import functools
import os
import pathlib
import subprocess
import sys
import textwrap

import yaml

ROOT = pathlib.Path(__file__).resolve().parents[1]
PKG = ROOT / "qcar_jax"
TINY64 = {
    "name": "tiny64", "stage": "control", "precision": "float64", "duration_s": 2.5,
    "id": {"n_taps": 20, "mu_normalized": 0.3, "duration_s": 1.5},
    "control": {"n_taps": 20, "delay": 5, "mu_normalized": 0.1, "mu_ratio_sprung": 0.2},
    "engine": {"final_window": 800, "kernel": "scan"},
    "output": {"keep_best": 1, "plots": False},
}


@functools.lru_cache(maxsize=None)
def _modules():
    """``(path, tree)`` of every package source file, parsed once for all the checks."""
    return tuple((path.relative_to(ROOT).as_posix(), ast.parse(path.read_text(), str(path)))
                 for path in sorted(PKG.rglob("*.py")))


def _config_updates(tree):
    """``(enclosing function name or None, line)`` of every ``<x>.config.update(...)`` call."""
    found = []

    def visit(node, func):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            func = node.name
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "update"
            and isinstance(node.func.value, ast.Attribute)
            and node.func.value.attr == "config"
        ):
            found.append((func, node.lineno))
        for child in ast.iter_child_nodes(node):
            visit(child, func)

    visit(tree, None)
    return found


def _x64_contexts(tree):
    """``(enclosing function name or None, line)`` of every use of ``<x>.enable_x64`` (the
    context manager that turns x64 on, process-wide for its duration)."""
    found = []

    def visit(node, func):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            func = node.name
        if (isinstance(node, ast.Attribute) and node.attr == "enable_x64") or (
                isinstance(node, ast.ImportFrom) and any(a.name == "enable_x64" for a in node.names)):
            found.append((func, node.lineno))
        for child in ast.iter_child_nodes(node):
            visit(child, func)

    visit(tree, None)
    return found


def test_only_a_commands_run_sets_jax_config():
    found = {mod: (_config_updates(tree), _x64_contexts(tree)) for mod, tree in _modules()}  # one walk each
    bad = [f"{mod}:{line} (in {func or 'module level'})"
           for mod, (updates, contexts) in found.items() for func, line in updates + contexts
           if func != "run" or not mod.startswith("qcar_jax/cli/")]
    assert not bad, "jax.config.update / jax.enable_x64 outside a cli command's run(args): " + ", ".join(bad)
    # the commands that do set it (their behaviour is unchanged)
    setters = {mod for mod, (updates, _) in found.items() if updates}
    assert setters == {"qcar_jax/cli/sweep.py", "qcar_jax/cli/tune.py", "qcar_jax/cli/fit_plant.py",
                       "qcar_jax/cli/calibrate_rig.py", "qcar_jax/cli/fit_rig.py", "qcar_jax/cli/study.py"}
    assert {mod for mod, (_, contexts) in found.items() if contexts} == {"qcar_jax/cli/reproduce.py"}


def test_the_finder_sees_both_forms():
    """The AST checks above find what they look for (else they could never fail)."""
    tree = ast.parse("import jax\ndef f():\n    jax.config.update('jax_enable_x64', True)\n"
                     "    with jax.enable_x64(True):\n        pass\nfrom jax import enable_x64\n")
    assert _config_updates(tree) == [("f", 3)]
    assert _x64_contexts(tree) == [("f", 4), (None, 6)]


def test_only_use_cpu_cores_touches_xla_flags_and_private_jax():
    bad = []
    for mod, tree in _modules():
        for node in ast.walk(tree):
            private = (isinstance(node, ast.ImportFrom) and (node.module or "").startswith("jax._src")) or (
                isinstance(node, ast.Import) and any(a.name.startswith("jax._src") for a in node.names))
            writes_flags = isinstance(node, ast.Subscript) and isinstance(node.ctx, ast.Store) and \
                isinstance(node.slice, ast.Constant) and node.slice.value == "XLA_FLAGS"
            if (private or writes_flags) and mod != "qcar_jax/__init__.py":
                bad.append(f"{mod}:{node.lineno}")
    assert not bad


def _python(code, *args, timeout=600):
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg")
    env.pop("JAX_ENABLE_X64", None)
    return subprocess.run([sys.executable, *args] if code is None else [sys.executable, "-c", code, *args],
                          capture_output=True, text=True, timeout=timeout, env=env, cwd=str(ROOT), check=False)


def test_float64_library_calls_refuse_without_x64_and_leave_the_flag(tmp_path):
    code = textwrap.dedent(f"""
        import jax
        from qcar_jax.spec.tune import parse_tune
        from qcar_jax.studies.calibrate import calibrate
        from qcar_jax.studies.reproduce import StudyConfig, run_study
        from qcar_jax.sweep.config import parse_sweep
        from qcar_jax.sweep.engine import run_sweep
        from qcar_jax.tune.command import tune_sweep

        sweep = parse_sweep({TINY64!r})
        tune = lambda: tune_sweep(sweep, parse_tune(None, "control"), max_memory=2**31, where="t.yaml")
        for call in (lambda: run_sweep(sweep), lambda: calibrate({{}}), tune, lambda: run_study(StudyConfig.quick())):
            try:
                call()
            except ValueError as exc:
                print("ValueError:", exc)
            else:
                print("no error")
        print("x64", jax.config.jax_enable_x64)
    """)
    res = _python(code)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = res.stdout.strip().splitlines()
    assert lines == [
        ("ValueError: precision float64 needs jax_enable_x64: call jax.config.update('jax_enable_x64', True) "
         "before any array, or run `qcar sweep --precision float64`"),
        ("ValueError: calibrate needs float64 (jax_enable_x64): call jax.config.update('jax_enable_x64', True) "
         "before any array, or run `qcar calibrate-rig`"),
        ("ValueError: precision float64 needs jax_enable_x64: call jax.config.update('jax_enable_x64', True) "
         "before any array, or run `qcar tune`"),
        ("ValueError: reproduce needs float64 (jax_enable_x64): call jax.config.update('jax_enable_x64', True) "
         "before any array, or run `qcar reproduce`"),
        "x64 False",
    ], res.stdout


def test_qcar_sweep_float64_still_runs_in_a_fresh_process(tmp_path):
    # the ID stage of TINY64 (CI time: one scan compiled in the fresh process): what is tested is that
    # the command turns x64 on (without it a float64 sweep refuses, as above); float64 control sweeps
    # run in fresh `qcar sweep` processes in tests/test_sweep_scaling.py
    spec = tmp_path / "tiny64.yaml"
    spec.write_text(yaml.safe_dump({**{k: v for k, v in TINY64.items() if k not in ("control", "duration_s")},
                                    "stage": "id"}))
    out = tmp_path / "run"
    res = _python(None, "-m", "qcar_jax.cli", "sweep", str(spec), "--out", str(out), "--quiet")
    assert res.returncode == 0, res.stderr[-2000:]
    summary = yaml.safe_load((out / "summary.json").read_text())
    assert summary["precision"] == "float64"
