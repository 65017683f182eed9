"""Multi-channel filtered-X LMS: a controller matrix of FIR filters for an n_act-input,
n_out-output plant (the full car: 4 pan velocities in, 8 accelerations out; issue #19).

The controller W ``(n_act, n_ref, N)`` turns n_ref references (mixes of the desired responses,
default the four unsprung ones: :func:`qcar_jax.common.channels.reference_mix`) into the drives
``u_i,k = Σ_r W_irᵀ R_r,k``, ``R_r,k = [r_r,k … r_r,k−N+1]`` [m/s] (each clipped to its
``drive_limit_i``). The errors of a chosen subset E of the outputs (``error_channels``, default
all) adapt it through every identified cross path ĥ_oi (``models (n_out, n_act, L_m)``):

* filtered references ``f_o,i,r = ĥ_oi ∗ r_r`` (causal FIR, zero initial state), tap vectors
  ``F_o,i,r,k = [f_o,i,r,k … f_o,i,r,k−N+1]``;
* the plant (4-input state space) gets ``u_{k−dac_delay}`` and answers
  ``y_k = C x_k + D u_{k−dac_delay}``, ``x_{k+1} = A x_k + B u_{k−dac_delay}``;
* errors ``e_o,k = d_o,k−Δ − y_o,k`` on every output (zero desired for k < Δ);
* ``W_ir ← (1 − leakage·Σ_o μ_o,k) W_ir + Σ_{o∈E} μ_o,k e_o,k F_o,i,r,k``, ``μ_o,k = μ_o ·
  mu_schedule(k)`` — the quarter car's eq 23 (:mod:`qcar_jax.fxlms`) with the path axis now the
  error channels and the one filter now a matrix.

Unit-free steps, one per error channel: ``μ_o = μ_n,o / (N · P_f,o)`` with
``P_f,o = Σ_{i,r} mean(f_o,i,r²)`` the power of output o's whole regressor (so μ_n,o = μ_o ·
trace E[F_o F_oᵀ], the NLMS-like normalisation; :func:`qcar_jax.spec.stepsize.raw_step`). With one
actuator and one reference it is the quarter car's ``μ_n / (N · P_f)``.

Variants (as the quarter car):

* ``"fxlms"``: the update above;
* ``"modified"``: the adaptation error is recomputed through the models with the *current* W,
  ``e'_o,k = d_o,k−Δ − (y_o,k − Σ_i (ĥ_oi ∗ u_i)_k) − Σ_{i,r} W_irᵀ F_o,i,r,k`` (u the drives the
  plant received) — with exact models the error of an ordinary LMS on (F_o, d_o,Δ);
* ``"prewhitened"``: the modified error and its regressors through a fixed whitening filter
  A_o per error channel, fitted (autocorrelation method, ``prewhiten_loading``·r_0 added to the
  zero lag, scaled to keep the power) to the *pooled* autocorrelation of output o's filtered
  references ``Σ_{i,r} f_o,i,r ⋆ f_o,i,r`` — one filter for all of output o's regressors, so the
  update still minimises one (whitened) error per channel:
  ``ẽ_o,k = (A_o ∗ d_o,·−Δ)_k − (A_o ∗ (y_o − ĥ_o ∗ u))_k − Σ W_irᵀ V_o,i,r,k``, ``V = A_o ∗ f_o,i,r``.

Pieces (pure functions; state in, state out; ``lax.scan``; vmap-able over μ_n, leakage, the drive
limits, the delay): :func:`setup` (:func:`prepare` + :func:`make_params` + :func:`init`),
:func:`step`, :func:`run`, :meth:`MultiResult.from_run`; :func:`control` all in one call.
``n_taps``, ``dac_delay``, ``variant``, ``mu_schedule``, ``reference``, ``error_channels`` and
``prewhiten_order`` are static. The Wiener floor and warm start: :mod:`qcar_jax.common.wiener_multi`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax import fxlms, metrics
from qcar_jax.checks import (
    check_n_taps,
    check_nonnegative,
    check_positive,
    concrete_or_none,
    float_dtype,
)
from qcar_jax.common import channels
from qcar_jax.plant import StateSpace
from qcar_jax.spec import stepsize

__all__ = [
    "VARIANTS",
    "MultiInputs",
    "MultiParams",
    "MultiResult",
    "MultiSetup",
    "MultiState",
    "MultiStepOutput",
    "channel_metrics",
    "control",
    "filtered_references",
    "init",
    "make_params",
    "pooled_whitening_filter",
    "prepare",
    "run",
    "setup",
    "step",
]

VARIANTS = ("fxlms", "modified", "prewhitened")


# --------------------------------------------------------------------------- signals
@jax.jit
def filtered_references(models, r) -> jax.Array:
    """``f (n, n_e, n_act, n_ref)``: f_o,i,r = ĥ_oi ∗ r_r for ``models (n_e, n_act, L)`` and
    references ``r (n, n_ref)`` (causal FIR, zero initial state; by FFT, one channel at a time)."""
    models = jnp.asarray(models)
    r = jnp.asarray(r)
    n, L = r.shape[0], models.shape[-1]
    nfft = 1 << int(np.ceil(np.log2(n + L - 1)))
    R = jnp.fft.rfft(r, nfft, axis=0)  # (nf, n_ref)
    out = []
    for o in range(models.shape[0]):
        H = jnp.fft.rfft(models[o], nfft, axis=-1)  # (n_act, nf)
        out.append(jnp.fft.irfft(H.T[:, :, None] * R[:, None, :], nfft, axis=0)[:n])
    return jnp.stack(out, axis=1).astype(r.dtype)


def _fir_columns(h, x):
    """``(h_c ∗ x_c)[:n]`` per column c: ``h (c, L)``, ``x (n, c)`` (direct convolution, short h)."""
    return jax.vmap(lambda hc, xc: jnp.convolve(xc, hc, precision=jax.lax.Precision.HIGHEST)[: x.shape[0]],
                    in_axes=(0, 1), out_axes=1)(h, x)


def pooled_whitening_filter(f, order: int = 16, loading: float = 1e-3) -> jax.Array:
    """Prediction-error filter ``(order + 1,)`` whitening the pooled spectrum of the columns of
    ``f (n, c)`` (their summed biased autocorrelation, lags 0…order; zero lag × (1 + loading)),
    scaled so that the filtered columns keep their total power."""
    f = jnp.asarray(f)
    n = f.shape[0]
    lags = jnp.stack([jnp.sum(f[: n - m] * f[m:]) for m in range(order + 1)]) / n
    r0 = lags[0] * (1.0 + loading) + jnp.finfo(f.dtype).tiny
    col = lags[:order].at[0].set(r0)
    idx = jnp.abs(jnp.arange(order)[:, None] - jnp.arange(order)[None, :])
    c = jnp.linalg.solve(col[idx], lags[1 : order + 1])
    a = jnp.concatenate([jnp.ones((1,), f.dtype), -c])
    v = _fir_columns(jnp.broadcast_to(a, (f.shape[1], a.shape[0])), f)
    gain = jnp.sqrt(jnp.sum(f**2) / (jnp.sum(v**2) + jnp.finfo(f.dtype).tiny))
    return a * gain


# --------------------------------------------------------------------------- pieces
class MultiInputs(NamedTuple):
    """Per-sample inputs of :func:`run` (leading axis n): ``reference (n, n_ref)``;
    ``regressor (n, n_e, n_act, n_ref)`` (f_o,i,r or the whitened V_o,i,r for the error
    channels); ``desired_delayed (n, n_out)`` d_o,k−Δ (every output); ``target (n, n_e)`` the
    desired term of the adaptation error (d_Δ, or A_o ∗ d_Δ when prewhitened)."""

    reference: jax.Array
    regressor: jax.Array
    desired_delayed: jax.Array
    target: jax.Array


class MultiParams(NamedTuple):
    """Per-run constants (every field may be traced): ``mu (n_e,)`` raw steps per error
    channel; ``leakage ()``; ``drive_limit (n_act,)`` m/s (inf: none); ``models (n_e, n_act,
    L_m)`` ĥ of the error channels; plant ``A (n_x, n_x), B (n_x, n_act), C (n_out, n_x),
    D (n_out, n_act)``; ``whitening (n_e, p+1)`` (ones ``(n_e, 1)`` unless prewhitened);
    ``error_index (n_e,)`` int, the error channels' output indices."""

    mu: jax.Array
    leakage: jax.Array
    drive_limit: jax.Array
    models: jax.Array
    A: jax.Array
    B: jax.Array
    C: jax.Array
    D: jax.Array
    whitening: jax.Array
    error_index: jax.Array


class MultiState(NamedTuple):
    """``weights (n_act, n_ref, N)`` W_k; ``ref_taps (n_ref, N)`` R_k−1; ``reg_taps (n_e, n_act,
    n_ref, N)`` F_k−1 (newest first); ``plant_state (n_x,)``; ``dac_line (n_act, dac_delay)``
    drives not yet applied, newest first; ``drive_taps (n_act, L_m)`` applied drives, newest first
    (modified / prewhitened); ``resid_taps (n_e, p+1)`` y_o − ĥ_o∗u history (prewhitened);
    ``k`` sample index (int32)."""

    weights: jax.Array
    ref_taps: jax.Array
    reg_taps: jax.Array
    plant_state: jax.Array
    dac_line: jax.Array
    drive_taps: jax.Array
    resid_taps: jax.Array
    k: jax.Array


class MultiStepOutput(NamedTuple):
    """Per-sample outputs: ``error (n_out,)`` e_o,k = d_o,k−Δ − y_o,k [G], ``drive (n_act,)``
    the controller's (clipped) outputs u_i,k [m/s], ``response (n_out,)`` y_k [G]."""

    error: jax.Array
    drive: jax.Array
    response: jax.Array


def _shift_in(line, value):
    """Push ``value`` at the front of tap lines (last axis), dropping the oldest."""
    return jnp.concatenate([jnp.expand_dims(value, -1), line[..., :-1]], axis=-1)


def step(state: MultiState, inputs, params: MultiParams, *, variant: str = "fxlms",
         mu_schedule: Callable | None = None) -> tuple[MultiState, MultiStepOutput]:
    """One sample of multi-channel FxLMS (the module docstring's equations); ``inputs`` one row
    of :class:`MultiInputs`. Returns ``(new MultiState, MultiStepOutput)``."""
    r_k, reg_k, d_k, target_k = inputs
    R = _shift_in(state.ref_taps, r_k)
    F = _shift_in(state.reg_taps, reg_k)
    hi = jax.lax.Precision.HIGHEST
    u = jnp.einsum("irn,rn->i", state.weights, R, precision=hi)
    u = jnp.clip(u, -params.drive_limit, params.drive_limit)
    if state.dac_line.shape[-1] > 0:
        u_in = state.dac_line[:, -1]
        dac_line = _shift_in(state.dac_line, u)
    else:
        u_in, dac_line = u, state.dac_line
    y = jnp.dot(params.C, state.plant_state, precision=hi) + jnp.dot(params.D, u_in, precision=hi)
    x_next = jnp.dot(params.A, state.plant_state, precision=hi) + jnp.dot(params.B, u_in, precision=hi)
    e = d_k - y
    drive_taps, resid_taps = state.drive_taps, state.resid_taps
    if variant == "fxlms":
        e_adapt = e[params.error_index]
    else:
        drive_taps = _shift_in(state.drive_taps, u)  # commanded drives: ĥ holds the DAC delay
        resid = y[params.error_index] - jnp.einsum("eil,il->e", params.models, drive_taps, precision=hi)
        fw = jnp.einsum("eirn,irn->e", F, state.weights, precision=hi)
        if variant == "modified":
            e_adapt = target_k - resid - fw
        else:  # prewhitened
            resid_taps = _shift_in(state.resid_taps, resid)
            e_adapt = target_k - jnp.sum(params.whitening * resid_taps, axis=1) - fw
    mu = params.mu if mu_schedule is None else params.mu * jnp.asarray(mu_schedule(state.k), params.mu.dtype)
    grad = jnp.einsum("e,eirn->irn", mu * e_adapt, F, precision=hi)
    w = (1.0 - params.leakage * jnp.sum(mu)) * state.weights + grad
    new = MultiState(w, R, F, x_next, dac_line, drive_taps, resid_taps, state.k + 1)
    return new, MultiStepOutput(error=e, drive=u, response=y)


def run(state: MultiState, inputs: MultiInputs, params: MultiParams, *, variant: str = "fxlms",
        mu_schedule: Callable | None = None) -> tuple[MultiState, MultiStepOutput]:
    """Scan :func:`step` over a block of :class:`MultiInputs`: ``(final state, outputs with
    error (n, n_out), drive (n, n_act), response (n, n_out))``."""
    _check_variant(variant)
    return jax.lax.scan(lambda s, inp: step(s, inp, params, variant=variant, mu_schedule=mu_schedule), state, inputs)


def init(n_taps: int, plant: StateSpace, n_ref: int, n_error: int, l_models: int, *, dac_delay: int = 0,
         whitening_len: int = 1, w0=None, dtype=jnp.float32) -> MultiState:
    """Zero state (tap lines, plant state, k = 0); weights ``w0 (n_act, n_ref, N)`` or zeros."""
    n_taps = check_n_taps(n_taps)
    n_x, n_act = jnp.shape(plant.B)
    shape = (n_act, int(n_ref), n_taps)
    w = jnp.zeros(shape, dtype) if w0 is None else jnp.asarray(w0, dtype)
    if w.shape != shape:
        raise ValueError(f"w0 must have shape {shape} (n_act, n_ref, n_taps), got {w.shape}")
    return MultiState(
        weights=w,
        ref_taps=jnp.zeros((int(n_ref), n_taps), dtype),
        reg_taps=jnp.zeros((int(n_error), n_act, int(n_ref), n_taps), dtype),
        plant_state=jnp.zeros((n_x,), dtype),
        dac_line=jnp.zeros((n_act, int(dac_delay)), dtype),
        drive_taps=jnp.zeros((n_act, int(l_models)), dtype),
        resid_taps=jnp.zeros((int(n_error), int(whitening_len)), dtype),
        k=jnp.zeros((), jnp.int32),
    )


def make_params(plant: StateSpace, models, mu, error_index, *, leakage=0.0, drive_limit=None, whitening=None,
                dtype=jnp.float32) -> MultiParams:
    """Bundle the run constants (cast to ``dtype``); ``models (n_e, n_act, L_m)`` those of the
    error channels ``error_index``; ``drive_limit`` None, a number or ``(n_act,)`` [m/s]."""
    n_act = jnp.shape(plant.B)[1]
    n_e = len(error_index)
    lim = jnp.inf if drive_limit is None else drive_limit
    wh = jnp.ones((n_e, 1), dtype) if whitening is None else jnp.asarray(whitening, dtype)
    return MultiParams(
        mu=jnp.broadcast_to(jnp.asarray(mu, dtype), (n_e,)),
        leakage=jnp.asarray(leakage, dtype),
        drive_limit=jnp.broadcast_to(jnp.asarray(lim, dtype), (n_act,)),
        models=jnp.asarray(models, dtype),
        A=jnp.asarray(plant.A, dtype), B=jnp.asarray(plant.B, dtype),
        C=jnp.asarray(plant.C, dtype), D=jnp.asarray(plant.D, dtype),
        whitening=wh,
        error_index=jnp.asarray(np.asarray(error_index, np.int32)),
    )


def prepare(desired, models, delay, mix, error_index, *, variant="fxlms", prewhiten_order: int = 16,
            prewhiten_loading: float = 1e-3, dtype=None):
    """Precompute the per-sample inputs: references ``r = desired @ mix``, filtered references
    of the error channels, delayed desired, adaptation targets. ``models (n_out, n_act, L_m)``
    (all outputs; the error channels' are used). Returns ``(MultiInputs, f (n, n_e, n_act,
    n_ref), whitening (n_e, p+1))``."""
    dtype = dtype or float_dtype(desired, models)
    desired = jnp.asarray(desired, dtype)
    idx = np.asarray(error_index, np.int32)
    m_e = jnp.asarray(models, dtype)[idx]
    r = desired @ jnp.asarray(mix, dtype)
    f = filtered_references(m_e, r)
    d_del = fxlms.delayed(desired, delay)
    t = d_del[:, idx]
    if variant == "prewhitened":
        n = f.shape[0]
        wh = jnp.stack([pooled_whitening_filter(f[:, o].reshape(n, -1), prewhiten_order, prewhiten_loading)
                        for o in range(f.shape[1])])
        flat = f.reshape(n, f.shape[1], -1)
        reg = jnp.stack([_fir_columns(jnp.broadcast_to(wh[o], (flat.shape[2], wh.shape[1])), flat[:, o])
                         for o in range(f.shape[1])], axis=1).reshape(f.shape)
        t = _fir_columns(wh, t)
    else:
        wh = jnp.ones((f.shape[1], 1), dtype)
        reg = f
    return MultiInputs(r, reg, d_del, t), f, wh


def filtered_reference_power(f) -> jax.Array:
    """``P_f,o = Σ_{i,r} mean(f_o,i,r²)`` ``(n_e,)`` from ``f (n, n_e, n_act, n_ref)``."""
    return jnp.sum(jnp.mean(jnp.asarray(f) ** 2, axis=0), axis=(1, 2))


class MultiSetup(NamedTuple):
    """Everything one run needs, from :func:`setup`: ``inputs``, ``params``, ``state`` (k = 0) for
    :func:`run`; ``filtered_reference_power (n_e,)`` P_f,o; ``names`` the output names;
    ``error_channels`` their indices; ``mix (n_out, n_ref)`` the reference mixing matrix."""

    inputs: MultiInputs
    params: MultiParams
    state: MultiState
    filtered_reference_power: jax.Array
    names: tuple
    error_channels: tuple
    mix: np.ndarray


def _check_variant(variant):
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")


def _validate(desired, plant, models, n_taps, delay, mu, mu_name, leakage, drive_limit, dac_delay, variant):
    n_taps = check_n_taps(n_taps)
    d = jnp.asarray(desired)
    if not isinstance(plant, StateSpace) or plant.dt is None:
        raise ValueError("plant must be a discrete StateSpace (dt set); use plant.discretize() first")
    n_out, n_act = jnp.shape(plant.D)
    if d.ndim != 2 or d.shape[1] != n_out or d.shape[0] < 1:
        raise ValueError(f"desired must have shape (n >= 1, {n_out}) (one column per plant output), got {d.shape}")
    m = jnp.shape(models)
    if len(m) != 3 or m[:2] != (n_out, n_act) or m[2] < 1:
        raise ValueError(f"models must have shape ({n_out}, {n_act}, L_m) (output, input, tap), got {m}")
    dl = concrete_or_none(delay)
    if dl is not None and (dl.shape != () or dl < 0 or dl != np.round(dl)):
        raise ValueError(f"delay must be an integer number of samples >= 0, got {delay!r}")
    mu_c = concrete_or_none(mu)
    if mu_c is not None and not (np.all(np.isfinite(mu_c)) and np.all(mu_c >= 0) and np.any(mu_c > 0)):
        raise ValueError(f"{mu_name} must be finite, >= 0 per error channel and > 0 for one, got {mu!r}")
    check_nonnegative("leakage", leakage)
    if drive_limit is not None:
        check_positive("drive_limit", drive_limit)
    if isinstance(dac_delay, (bool, np.bool_)) or not isinstance(dac_delay, (int, np.integer)) or dac_delay < 0:
        raise ValueError(f"dac_delay must be an integer >= 0 (static), got {dac_delay!r}")
    _check_variant(variant)
    return n_taps


def setup(desired, plant: StateSpace, models, n_taps: int, delay, mu=None, *, mu_normalized=None,
          reference="unsprung", error_channels=None, names=None, leakage=0.0, drive_limit=None,
          dac_delay: int = 0, variant: str = "fxlms", w0=None, prewhiten_order: int = 16,
          prewhiten_loading: float = 1e-3, dtype=None) -> MultiSetup:
    """The inputs, parameters and initial state of one multi-channel control run.

    Args:
      desired: ``(n, n_out)`` desired responses [G] (the full car: :data:`qcar_jax.plant.FULL_CAR_OUTPUTS`).
      plant: the discrete plant in the loop (``n_act`` inputs [m/s], ``n_out`` outputs [G]).
      models: ``(n_out, n_act, L_m)`` identified FIR paths ĥ_oi (newest tap first) [G per m/s].
      n_taps: N (static). delay: Δ [samples] (may be traced).
      mu / mu_normalized: exactly one — raw steps or unit-free μ_n, one per error channel
        ``(n_e,)`` (or one for all); μ_n → μ by :func:`qcar_jax.spec.stepsize.raw_step` against
        P_f,o (see the module docstring). May be traced.
      reference: a channel selection or a mixing matrix ``(n_out, n_ref)`` (static; default the
        unsprung channels). error_channels: a selection (static; default all).
      names: output names (default :func:`qcar_jax.common.channels.default_names`).
      leakage: ≥ 0. drive_limit: None, a number or ``(n_act,)`` [m/s] per actuator.
      dac_delay: samples between the controller's output and the plant's input (static; the rig: 1).
      variant: ``fxlms | modified | prewhitened``. w0: ``(n_act, n_ref, N)`` initial W (e.g. the
        warm start :func:`qcar_jax.common.wiener_multi.warm_start`).
      prewhiten_order, prewhiten_loading: the whitening filters (prewhitened).
      dtype: of every array (default float32 unless desired or models are float64).
    """
    if (mu is None) == (mu_normalized is None):
        raise ValueError("give exactly one of mu (raw steps) or mu_normalized (unit-free steps)")
    n_taps = _validate(desired, plant, models, n_taps, delay, mu_normalized if mu is None else mu,
                       "mu" if mu_normalized is None else "mu_normalized", leakage, drive_limit, dac_delay, variant)
    n_out = jnp.shape(plant.D)[0]
    names = channels.default_names(n_out) if names is None else tuple(names)
    mix = channels.reference_mix(reference, names)
    err = channels.select("all" if error_channels is None else error_channels, names, "error_channels")
    dtype = dtype or float_dtype(desired, models)
    inputs, f, wh = prepare(desired, models, delay, mix, err, variant=variant, prewhiten_order=int(prewhiten_order),
                            prewhiten_loading=float(prewhiten_loading), dtype=dtype)
    p_f = filtered_reference_power(f)
    if mu is None:
        mu = stepsize.raw_step(jnp.broadcast_to(jnp.asarray(mu_normalized, dtype), (len(err),)), n_taps, p_f)
    m_e = jnp.asarray(models, dtype)[np.asarray(err)]
    params = make_params(plant, m_e, mu, err, leakage=leakage, drive_limit=drive_limit, whitening=wh, dtype=dtype)
    state = init(n_taps, plant, mix.shape[1], len(err), jnp.shape(models)[2], dac_delay=int(dac_delay),
                 whitening_len=wh.shape[1], w0=w0, dtype=dtype)
    return MultiSetup(inputs, params, state, p_f, names, err, mix)


# --------------------------------------------------------------------------- results
class MultiResult(NamedTuple):
    """A multi-channel run: ``weights (n_act, n_ref, N)`` final W; ``error (n, n_out)``,
    ``response (n, n_out)`` [G]; ``drive (n, n_act)`` [m/s]; ``desired_delayed (n, n_out)``;
    ``mu (n_e,)`` raw and ``mu_normalized (n_e,)`` unit-free steps; ``names``;
    ``error_channels``."""

    weights: jax.Array
    error: jax.Array
    drive: jax.Array
    response: jax.Array
    desired_delayed: jax.Array
    mu: jax.Array
    mu_normalized: jax.Array
    names: tuple
    error_channels: tuple

    @classmethod
    def from_run(cls, s: MultiSetup, final: MultiState, out: MultiStepOutput) -> MultiResult:
        n_taps = s.state.weights.shape[-1]
        return cls(final.weights, out.error, out.drive, out.response, s.inputs.desired_delayed, s.params.mu,
                   stepsize.normalized_step(s.params.mu, n_taps, s.filtered_reference_power), s.names,
                   s.error_channels)

    def metrics(self, fs: float = 1000.0, window: int | None = 10000) -> dict[str, float]:
        """:func:`channel_metrics` of this run."""
        return channel_metrics(self.error, self.desired_delayed, self.names, fs=fs, window=window)


def channel_metrics(error, desired_delayed, names, *, fs: float = 1000.0, window: int | None = 10000,
                    convergence_window_s: float = 5.0) -> dict[str, float]:
    """Per output channel ``c`` of ``error (n, n_out)`` against ``desired_delayed`` (the signal
    the error is relative to): ``rms_error_pct_c`` and ``db_reduction_c`` over the last
    ``window`` samples (:func:`qcar_jax.metrics.rms_error_pct`, ``db_reduction``),
    ``convergence_time_s_c`` (:func:`~qcar_jax.metrics.convergence_time_s`; NaN when the record
    is too short), ``diverged_c`` (:func:`~qcar_jax.metrics.diverged`: non-finite, or the final
    error power above the signal's) — and ``rms_error_pct_max``, ``diverged_any``. A diverged
    run is a result: non-finite values come back as NaN / True, nothing raises."""
    e = jnp.asarray(error)
    d = jnp.asarray(desired_delayed)
    out: dict[str, float] = {}
    pct = np.asarray(metrics.rms_error_pct(e, d, window), float)
    db = np.asarray(metrics.db_reduction(e, d, fs, window), float)
    div = np.asarray(metrics.diverged(e, d, window), bool)
    try:
        conv = np.asarray(metrics.convergence_time_s(e, fs, window_s=convergence_window_s, final_window=window), float)
    except ValueError:  # too short a record for the convergence window
        conv = np.full(len(names), np.nan)
    for j, name in enumerate(names):
        out[f"rms_error_pct_{name}"] = float(pct[j])
        out[f"db_reduction_{name}"] = float(db[j])
        out[f"convergence_time_s_{name}"] = float(conv[j])
        out[f"diverged_{name}"] = bool(div[j])
    out["rms_error_pct_max"] = float(np.max(pct)) if np.all(np.isfinite(pct)) else float("nan")
    out["diverged_any"] = bool(np.any(div))
    return out


_run_jit = jax.jit(run, static_argnames=("variant", "mu_schedule"))  # one compile per configuration and shape


def control(desired, plant: StateSpace, models, n_taps: int, delay, mu=None, *, mu_normalized=None,
            mu_schedule: Callable | None = None, **kw) -> MultiResult:
    """:func:`setup` (arguments as there), then :func:`run` jitted, then :meth:`MultiResult.from_run`.
    Divergence is a result (:meth:`MultiResult.metrics`), never raised."""
    if mu_schedule is not None and not callable(mu_schedule):
        raise ValueError(f"mu_schedule must be None or a callable k -> multiplier, got {mu_schedule!r}")
    s = setup(desired, plant, models, n_taps, delay, mu, mu_normalized=mu_normalized, **kw)
    variant = kw.get("variant", "fxlms")
    final, out = _run_jit(s.state, s.inputs, s.params, variant=variant, mu_schedule=mu_schedule)
    return MultiResult.from_run(s, final, out)
