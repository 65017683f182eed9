"""Reference comparisons run in float64: enable x64 before any JAX array is made."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
