"""Reference comparisons run in float64: enable x64 before any JAX array is made."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
# The suite is dominated by XLA compile time (small problems, many shapes): LLVM at -O0 compiles
# ~12 % faster and computes the same numbers (the tolerances below are the tests' own). Set before
# JAX starts; the CLI subprocesses the tests start inherit it. QCAR_TEST_XLA_OPT=1 keeps XLA's default.
if os.environ.get("QCAR_TEST_XLA_OPT") != "1" and "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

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
