"""Reference comparisons run in float64: enable x64 before any JAX array is made."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
# The suite is dominated by XLA compile time (small problems, many shapes; ~5000 of its ~5600
# compiles are single eager operations, each a whole XLA compile). Two XLA CPU options cut that and
# compute the same numbers (within the tests' own tolerances): LLVM at -O0, and the classic
# elemental IR emitters instead of the MLIR fusion emitters (a trivial op compiles in ~45 ms instead
# of ~100 ms; tests/test_fxlms.py + test_sweep_engine.py: 205 -> 100 s CPU). Set before JAX starts;
# the CLI subprocesses and notebook kernels the tests start inherit them. QCAR_TEST_XLA_OPT=1 keeps
# XLA's defaults (what users get).
_TEST_XLA_FLAGS = {"xla_backend_optimization_level": "0", "xla_cpu_use_fusion_emitters": "false"}


def _xla_accepts(flags: str) -> bool:
    """Whether this jaxlib starts with ``XLA_FLAGS=flags`` (an unknown flag aborts the process)."""
    import subprocess
    import sys

    probe = "import jax.numpy as jnp; jnp.ones(1).block_until_ready()"
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    return subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, timeout=120).returncode == 0


if os.environ.get("QCAR_TEST_XLA_OPT") != "1":
    _flags = os.environ.get("XLA_FLAGS", "")
    _new = [f"--{k}={v}" for k, v in _TEST_XLA_FLAGS.items() if k not in _flags]
    # the controller process probes (all together first: one start in the usual case); the
    # workers inherit the result
    if _new and not _xla_accepts(" ".join([_flags, *_new]).strip()):
        _new = [f for f in _new if _xla_accepts(f"{_flags} {f}".strip())]
    if _new:
        os.environ["XLA_FLAGS"] = " ".join([_flags, *_new]).strip()

# One on-disk XLA cache for the whole run (both xdist workers, the CLI subprocesses, the notebook
# kernels: the controller process sets it before they start; they inherit it). QCAR_TEST_JAX_CACHE=0: off.
if os.environ.get("QCAR_TEST_JAX_CACHE") != "0" and "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    import atexit
    import shutil
    import tempfile

    _cache = tempfile.mkdtemp(prefix="qcar-jax-test-xla-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
    atexit.register(shutil.rmtree, _cache, True)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import json  # noqa: E402
from pathlib import Path  # noqa: E402

_FILE_COSTS = Path(__file__).with_name("file_costs.json")


def pytest_collection_modifyitems(config, items):
    """Heaviest test files first (seconds from tests/file_costs.json, written by .ci/file_costs.py).

    ``--dist loadfile`` hands whole files to the workers in collection order; a heavy file handed
    out last runs alone at the end. A file not in the table counts as cheap; the order inside a
    file is kept (the sort is stable and keyed per file).
    """
    if not _FILE_COSTS.exists():
        return
    costs = json.loads(_FILE_COSTS.read_text())
    items.sort(key=lambda item: -costs.get(item.nodeid.split("::", 1)[0], 0.0))


def pytest_configure(config):
    """QCAR_TEST_COMPILE_PROFILE=DIR: per-test JAX compile seconds (tests/compile_profile.py)."""
    from compile_profile import register

    register(config)
