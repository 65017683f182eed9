"""Multi-input LMS identification of a MIMO rig (issue #19: the full car's 8 × 4 FIR paths), as a ``lax.scan``.

Each output o has one FIR filter per input i, ``h_oi`` (L taps), all adapted jointly from the
output's common error (the quarter car's eq 21, :mod:`qcar_jax.lms`, with a sum over inputs):

* tap vectors ``X_i,k = [u_i,k, u_i,k−1, …, u_i,k−L+1]`` (newest first, zeros before the start);
* a-priori output and error ``y_o,k = Σ_i W_oi,kᵀ X_i,k``, ``e_o,k = d_o,k − y_o,k``;
* update ``W_oi,k+1 = (1 − μ_oi,k·leakage) W_oi,k + μ_oi,k e_o,k X_i,k``, ``μ_oi,k = μ_oi`` (LMS)
  or ``μ_oi / (eps + Σ_j X_j,kᵀX_j,k)`` (NLMS, ``normalized=True``: the whole regressor's energy).

Weights are ``(n_outputs, n_inputs, n_taps)`` — the full car: 8 × 4 × L = 32 paths, outputs
:data:`qcar_jax.plant.FULL_CAR_OUTPUTS`, inputs :data:`qcar_jax.plant.CORNERS`.

Unit-free steps (:func:`raw_steps`): ``μ_oi = μ_n,o / (L · P_i)`` with ``P_i`` the mean square of
input i — :func:`qcar_jax.spec.stepsize.raw_step` per input, the quarter car's conversion.
With N uncorrelated inputs of the same power the joint regressor's trace is N·L·P, so the
joint step is N·μ_n: white-input theory gives convergence in mean square for μ_n < 2/(3N)
(N = 4: μ_n < 1/6) and a misadjustment ≈ N·μ_n/2.

Pieces as :mod:`qcar_jax.lms` (so a sweep can wrap them and ``vmap`` over μ, leakage, seeds):
:func:`init` → :class:`MultiLMSState`, :func:`make_params` → :class:`MultiLMSParams`,
:func:`step` (one sample), :func:`run` (``lax.scan`` over a block, state in → state out, so block
by block equals one shot), :func:`identify` (one call). :func:`excitation` is the JAX generator
of the simultaneous / sequential shaped noise (the numpy one, for the rig and the sweeps, is
:mod:`qcar_jax.common.excitation`).

Units: inputs are pan velocities [m/s], outputs accelerations [G]; weights G per (m/s).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from qcar_jax import lms
from qcar_jax import signals as _signals
from qcar_jax.checks import (
    check_n_active,
    check_n_taps,
    check_nonnegative,
    check_positive,
    float_dtype,
)
from qcar_jax.common.excitation import MODES, segments
from qcar_jax.spec import stepsize

__all__ = [
    "MultiLMSParams",
    "MultiLMSResult",
    "MultiLMSState",
    "MultiLMSStepOutput",
    "excitation",
    "identify",
    "init",
    "make_params",
    "raw_steps",
    "run",
    "step",
]


# --------------------------------------------------------------------------- pieces
# The state, parameters, per-sample outputs and result are the quarter car's (qcar_jax.lms), with
# the multi-input shapes: weights (n_outputs, n_inputs, n_taps) W_k, taps (n_inputs, n_taps) =
# X_{k-1}; mu (n_outputs, n_inputs) raw steps (or anything broadcasting to it), leakage scalar or
# broadcasting to it, mask (n_taps,); output / error y_k, e_k (n_outputs,) per sample, (n, n_outputs)
# over a run; the result's mu_normalized ``mu * n_taps * P_i`` (LMS) or the NLMS step itself, its
# input_power (n_inputs,) the inputs' mean squares over the run (a sequential record's input plays
# 1/n_inputs of it: its mu_n here is that fraction of the mu_n over its own segment, which
# :func:`raw_steps` takes with the segment's power).
MultiLMSState = lms.LMSState
MultiLMSParams = lms.LMSParams
MultiLMSStepOutput = lms.LMSStepOutput
MultiLMSResult = lms.LMSResult
make_params = lms.make_params


def init(n_outputs: int, n_inputs: int, n_taps: int, dtype=jnp.float32, w0=None) -> MultiLMSState:
    """Zero tap lines; weights ``w0 (n_outputs, n_inputs, n_taps)`` or zeros."""
    n_taps = check_n_taps(n_taps)
    shape = (int(n_outputs), int(n_inputs), n_taps)
    w = jnp.zeros(shape, dtype) if w0 is None else jnp.asarray(w0, dtype)
    if w.shape != shape:
        raise ValueError(f"w0 must have shape {shape}, got {w.shape}")
    return MultiLMSState(weights=w, taps=jnp.zeros(shape[1:], dtype))


def raw_steps(mu_normalized, n_taps: int, input_power):
    """Raw steps ``(n_outputs, n_inputs)``: ``μ_oi = μ_n,o / (n_taps · P_i)``.

    ``mu_normalized``: scalar, ``(n_outputs,)`` (one μ_n per output) or ``(n_outputs, n_inputs)``;
    ``input_power``: ``(n_inputs,)`` mean squares of the inputs [(m/s)²]. 0 where a power is not
    a finite number > 0 (:func:`qcar_jax.spec.stepsize.raw_step`'s zero-power policy).
    """
    mu_n = jnp.asarray(mu_normalized)
    if mu_n.ndim == 1:
        mu_n = mu_n[:, None]
    p = jnp.asarray(input_power)
    return stepsize.raw_step(mu_n, n_taps, p[None, :] if p.ndim == 1 else p)


def step(state: MultiLMSState, inputs, params: MultiLMSParams) -> tuple[MultiLMSState, MultiLMSStepOutput]:
    """One sample: ``inputs = (u_k (n_inputs,), d_k (n_outputs,))``.

    Returns ``(MultiLMSState(W_{k+1}, X_k), MultiLMSStepOutput(y_k, e_k))``.
    """
    u_k, d_k = inputs
    taps = jnp.concatenate([u_k.astype(state.taps.dtype)[:, None], state.taps[:, :-1]], axis=1)
    X = taps * params.mask
    y = jnp.einsum("oil,il->o", state.weights, X)
    e = d_k - y
    mu = jnp.broadcast_to(params.mu, state.weights.shape[:2])
    mu_k = jnp.where(params.normalized, mu / (params.eps + jnp.sum(X * X)), mu)
    decay = 1.0 - mu_k * params.leakage
    w = decay[:, :, None] * state.weights + (mu_k * e[:, None])[:, :, None] * X[None, :, :]
    return MultiLMSState(weights=w * params.mask, taps=taps), MultiLMSStepOutput(output=y, error=e)


def run(state: MultiLMSState, u, d, params: MultiLMSParams) -> tuple[MultiLMSState, MultiLMSStepOutput]:
    """Scan :func:`step` over a block ``u (n, n_inputs)``, ``d (n, n_outputs)``.

    Returns ``(final MultiLMSState, MultiLMSStepOutput(output (n, n_outputs), error (n, n_outputs)))``.
    """
    dtype = state.weights.dtype
    return jax.lax.scan(lambda s, ud: step(s, ud, params), state, (jnp.asarray(u, dtype), jnp.asarray(d, dtype)))


# --------------------------------------------------------------------------- excitation (JAX)
def excitation(key, n_samples: int, n_inputs: int, sos, rms, mode: str = "simultaneous", gap_samples: int = 0,
               dtype=None):
    """Shaped-noise excitation ``(n_samples, n_inputs)`` [m/s] (JAX; ``vmap`` over ``key``, ``rms``).

    Each column is white noise of its own key (``jax.random.split(key, n_inputs)``) through the
    cascade ``sos`` (``(n_sections, 6)``, :func:`qcar_jax.signals.cascade_sos`), scaled to sample
    RMS ``rms`` [m/s] over its playing time. ``mode``: ``"simultaneous"`` (all columns play at
    once, mutually uncorrelated) or ``"sequential"`` (column i plays in segment i of
    :func:`qcar_jax.common.excitation.segments`, ``gap_samples`` of silence between segments,
    and is 0 elsewhere), as :mod:`qcar_jax.common.excitation` defines them. A sequential
    column is the first ``hi − lo`` samples of its key's shaped noise of the longest segment's
    length (one filter pass for all four).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {list(MODES)}, got {mode!r}")
    n, m = int(n_samples), int(n_inputs)
    if n < m or m < 1:
        raise ValueError(f"need n_inputs >= 1 and n_samples >= n_inputs, got n_samples={n_samples!r}, n_inputs={n_inputs!r}")
    dtype = dtype or jnp.zeros(()).dtype
    sos = jnp.asarray(sos, dtype)
    keys = jax.random.split(key, m)
    if mode == "simultaneous":
        w = jax.vmap(lambda k: jax.random.normal(k, (n,), dtype))(keys)
        x = jax.vmap(lambda c: _signals.sosfilt(sos, c))(w)
        return (x * (rms / jnp.sqrt(jnp.mean(x**2, axis=1, keepdims=True)))).T
    segs = segments(n, m, gap_samples)
    longest = max(hi - lo for lo, hi in segs)
    w = jax.vmap(lambda k: jax.random.normal(k, (longest,), dtype))(keys)
    x = jax.vmap(lambda c: _signals.sosfilt(sos, c))(w)  # each segment filtered from rest
    out = jnp.zeros((n, m), dtype)
    for i, (lo, hi) in enumerate(segs):
        c = x[i, : hi - lo]
        out = out.at[lo:hi, i].set(c * (rms / jnp.sqrt(jnp.mean(c**2))))
    return out


# --------------------------------------------------------------------------- one-call form
@functools.partial(jax.jit, static_argnames=("n_taps", "dtype"))
def _identify_core(u, d, mu, leakage, w0, eps, normalized, n_active, n_taps, dtype):
    params = make_params(mu, n_taps, normalized=normalized, eps=eps, leakage=leakage, n_active=n_active, dtype=dtype)
    n_out, n_in = d.shape[1], u.shape[1]
    mu_full = jnp.broadcast_to(params.mu, (n_out, n_in))
    params = params._replace(mu=mu_full)
    w_init = jnp.zeros((n_out, n_in, n_taps), dtype) if w0 is None else jnp.asarray(w0, dtype) * params.mask
    final, out = run(MultiLMSState(w_init, jnp.zeros((n_in, n_taps), dtype)), u, d, params)
    power = jnp.mean(u.astype(dtype) ** 2, axis=0)
    mu_n = stepsize.normalized_step(mu_full, n_taps, power[None, :], nlms=params.normalized)
    return MultiLMSResult(final.weights, out.error, out.output, mu_full, mu_n, power)


def identify(u, d, mu, n_taps: int, *, normalized=False, eps=1e-6, leakage=0.0, w0=None, n_active=None) -> MultiLMSResult:
    """Identify the ``n_outputs × n_inputs`` FIR paths of ``u → d`` by multi-input LMS / NLMS.

    Args:
      u: ``(n, n_inputs)`` excitation (pan velocities, m/s).
      d: ``(n, n_outputs)`` measured responses (accelerations, G).
      mu: raw steps ≥ 0 (0: that path does not adapt): scalar, ``(n_outputs, 1)`` or
        ``(n_outputs, n_inputs)`` (from μ_n: :func:`raw_steps`); may be traced.
      n_taps: L (static). normalized, eps, leakage, n_active: as :func:`qcar_jax.lms.identify`.
      w0: ``(n_outputs, n_inputs, n_taps)`` initial weights (zeros by default).

    Returns :class:`MultiLMSResult`; divergence is ``result.diverged``, never an exception.
    """
    n_taps = check_n_taps(n_taps)
    u, d = jnp.asarray(u), jnp.asarray(d)
    if u.ndim != 2 or d.ndim != 2 or u.shape[0] != d.shape[0] or u.shape[0] < 1:
        raise ValueError(f"u must be (n, n_inputs) and d (n, n_outputs) with the same n >= 1, got {u.shape} and {d.shape}")
    shape = (d.shape[1], u.shape[1])
    try:
        jnp.broadcast_shapes(jnp.shape(mu), shape)
    except ValueError:
        raise ValueError(f"mu must broadcast to (n_outputs, n_inputs) = {shape}, got shape {jnp.shape(mu)}") from None
    check_nonnegative("mu", mu)
    check_nonnegative("leakage", leakage)
    check_positive("eps", eps)
    if n_active is not None:
        check_n_active(n_active, n_taps)
    if w0 is not None and jnp.shape(w0) != shape + (n_taps,):
        raise ValueError(f"w0 must have shape {shape + (n_taps,)}, got {jnp.shape(w0)}")
    dtype = float_dtype(u, d)
    return _identify_core(u, d, mu, leakage, w0, eps, normalized, n_active, n_taps, dtype)
