"""Robust selection: the worst case over plant variants, never a configuration that diverged
anywhere (numpy only, no JAX).

One rule behind the sweep's ``robust`` aggregate (:mod:`qcar_jax.sweep.robust`; the selection of
:mod:`qcar_jax.sweep.outputs`, which applies :func:`score` to every aggregate) and
``qcar calibrate-rig``'s robust study (:func:`robust`, :func:`select_robust`): a configuration's
score over its variants (plants, seeds) is their worst value — the largest for a metric to
minimise, the smallest for one to maximise — and a configuration that diverged, or gave a
non-finite value, on any variant is not eligible.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["WORST", "robust", "score", "select_robust"]

#: the worst of a group's values, by ``metric.goal``
WORST = {"minimize": np.max, "maximize": np.min}


def score(values, diverged=None, *, reduce=np.max, axis=None, ineligible=math.nan):
    """``reduce(values, axis)``, or ``ineligible`` where any value along ``axis`` diverged
    (``diverged`` True, broadcast to ``values``) or is not finite. ``axis=None``: the whole
    group, a 0-d array."""
    v = np.asarray(values, float)
    bad = ~np.isfinite(v)
    if diverged is not None:
        bad = bad | np.broadcast_to(np.asarray(diverged, bool), v.shape)
    with np.errstate(invalid="ignore"):
        reduced = reduce(v, axis=axis)
    return np.where(np.any(bad, axis=axis), ineligible, reduced)


def robust(errors, diverged=None, axis=-1):
    """Worst case over plant variants: the max of ``errors`` along ``axis``.

    A configuration that diverged (``diverged`` True) or gave a non-finite error on any
    variant scores ``+inf``, so it is never selected. ``errors`` e.g. ``(n_configs,
    n_variants)`` RMS error % (reduce the two paths first, e.g. their max). Returns the
    array without ``axis``. numpy in, numpy out (works on JAX arrays too).
    """
    return score(errors, diverged, reduce=WORST["minimize"], axis=axis, ineligible=np.inf)


def select_robust(errors, diverged=None) -> int:
    """Index of the configuration whose worst case over variants is smallest.

    ``errors`` ``(n_configs, n_variants)``. Raises ValueError when every configuration
    diverged on some variant (nothing safe to select).
    """
    s = robust(errors, diverged, axis=-1)
    if s.ndim != 1:
        raise ValueError(f"errors must be (n_configs, n_variants), got shape {np.shape(errors)}")
    if not np.any(np.isfinite(s)):
        raise ValueError(
            "every configuration diverged (or was non-finite) on at least one plant variant"
        )
    return int(np.argmin(s))
