"""Unit-free step sizes: the one μ_n ↔ μ conversion (no JAX; numpy or JAX arrays alike).

An LMS/FxLMS update ``W ← W + μ·s_k·e_k·X_k`` has a raw step μ whose good values depend on
signal amplitudes, so settings travel as the unit-free ``μ_n``:

* LMS identification and plain FxLMS: ``μ = μ_n / (L · P)`` with L the filter length and P
  the mean square of the filter's input (the excitation x; the filtered reference f_i);
* FxLMS with **power normalisation**, whose adaptation error is divided by
  ``max(P_env,k, floor)`` (units G²): ``μ = μ_n · P̄ / (L · P)`` with ``P̄`` the mean square
  of the desired response of that path over its record. Then ``μ·s_k`` is dimensionless in
  the signal amplitude, so multiplying the desired response by any factor gives the same
  relative error — provided the floor scales too: give it as ``floor_ratio`` (a fraction of
  P̄) rather than an absolute ``floor`` in G² (:func:`power_floor`).

Zero power (a path switched off, or no signal): the raw step is 0, never inf/NaN.
"""

from __future__ import annotations

from collections.abc import Mapping

__all__ = ["raw_step", "normalized_step", "power_floor"]


def _xp(*arrays):
    """The array namespace of the inputs (numpy unless one is a JAX array)."""
    for a in arrays:
        ns = getattr(a, "__array_namespace__", None)
        if ns is not None and type(a).__module__.startswith("jax"):
            return ns()
    import numpy

    return numpy


def raw_step(mu_n, n_taps, power, normalization_power=None):
    """Raw step ``μ = μ_n · [P̄] / (n_taps · power)`` (0 where ``power`` ≤ 0).

    Args:
      mu_n: unit-free step(s), any shape (broadcasts), e.g. ``(2,)`` [sprung, unsprung].
      n_taps: filter length L.
      power: mean square of the filter input (the excitation, or the filtered reference f_i).
      normalization_power: ``P̄``, the mean square of the desired response per path, when the
        FxLMS error is power-normalised; None otherwise.
    """
    xp = _xp(mu_n, power, normalization_power)
    p = xp.asarray(power)
    num = xp.asarray(mu_n) * (1.0 if normalization_power is None else xp.asarray(normalization_power))
    safe = xp.where(p > 0, p, 1.0)
    return xp.where(p > 0, num / (n_taps * safe), 0.0 * num)


def normalized_step(mu, n_taps, power, normalization_power=None):
    """Inverse of :func:`raw_step`: ``μ_n = μ · n_taps · power [/ P̄]`` (0 where P̄ ≤ 0)."""
    xp = _xp(mu, power, normalization_power)
    out = xp.asarray(mu) * n_taps * xp.asarray(power)
    if normalization_power is None:
        return out
    pb = xp.asarray(normalization_power)
    return xp.where(pb > 0, out / xp.where(pb > 0, pb, 1.0), 0.0 * out)


def power_floor(power_normalization: Mapping, normalization_power):
    """The absolute envelope floor [G²] of a power-normalisation setting: ``floor`` as given,
    or ``floor_ratio · P̄`` (P̄ the mean square of the desired response per path)."""
    if power_normalization.get("floor_ratio") is not None:
        xp = _xp(normalization_power)
        return power_normalization["floor_ratio"] * xp.asarray(normalization_power)
    return power_normalization["floor"]
