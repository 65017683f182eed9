"""Reference comparisons run in float64: enable x64 before any JAX array is made."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
# The suite is dominated by XLA compile time (small problems, many shapes): LLVM at -O0 compiles
# ~12 % faster and computes the same numbers (the tolerances below are the tests' own). Set before
# JAX starts; the CLI subprocesses the tests start inherit it. QCAR_TEST_XLA_OPT=1 keeps XLA's default.
if os.environ.get("QCAR_TEST_XLA_OPT") != "1" and "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
