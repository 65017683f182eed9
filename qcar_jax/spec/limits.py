"""Bounds on the sizes a settings file may ask for, checked before anything is allocated (no
JAX): the sweep, ``compare``, ``tune`` and the TWR settings share them (``docs/sweeps.md``,
"Limits"). The rig runner's own, tighter bounds are :mod:`qcar_jax.spec.rig_settings`'.
"""

from __future__ import annotations

__all__ = ["MAX_FILTER_ORDER", "MAX_ITERATIONS", "MAX_RUN_SAMPLES", "MAX_TAPS"]

MAX_TAPS = 65_536  # FIR taps, delays (samples)
MAX_RUN_SAMPLES = 100_000_000  # samples of one run (duration_s * fs): 27.8 h at 1 kHz
MAX_FILTER_ORDER = 20  # of one Butterworth filter of a cascade
MAX_ITERATIONS = 1000  # TWR playbacks, compare passes
