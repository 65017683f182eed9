"""YAML-defined vectorised sweeps (``qcar sweep``): see ``docs/sweeps.md``.

The package import is light (no JAX): :mod:`~qcar_jax.sweep.config` validates sweep files;
:mod:`~qcar_jax.sweep.engine` runs them (imports JAX); :mod:`~qcar_jax.sweep.outputs` writes
the run directory.
"""

from qcar_jax.sweep.config import Sweep, SweepError, load_sweep, parse_sweep

__all__ = ["Sweep", "SweepError", "load_sweep", "parse_sweep", "run_sweep", "write_outputs"]


def run_sweep(*args, **kwargs):
    """:func:`qcar_jax.sweep.engine.run_sweep` (imported lazily)."""
    from qcar_jax.sweep.engine import run_sweep as _run

    return _run(*args, **kwargs)


def write_outputs(*args, **kwargs):
    """:func:`qcar_jax.sweep.outputs.write_outputs` (imported lazily)."""
    from qcar_jax.sweep.outputs import write_outputs as _w

    return _w(*args, **kwargs)
