"""Filtered-X LMS adaptive inverse control with two error paths (thesis §4.4, §5.3, eqs 10, 22, 23).

One FIR controller W (``n_taps``) turns the reference r (by default the desired *unsprung*
acceleration) into the drive u (road velocity, m/s); both measured accelerations adapt it
through their identified plant models P̂_i (``models (2, L_id)``, [sprung, unsprung]).

Per sample k (``variant="fxlms"``, the thesis' algorithm):

* ``R_k = [r_k … r_{k−N+1}]``, ``u_k = W_kᵀR_k`` (optionally clipped to ±``drive_limit``);
* the plant gets ``u_{k−dac_delay}`` and answers ``y_k = C x_k + D u_{k−dac_delay}``
  (feed-through included), ``x_{k+1} = A x_k + B u_{k−dac_delay}``;
* filtered references ``f_i = P̂_i ∗ r`` (causal FIR, zero initial state), tap vectors
  ``F_{i,k} = [f_{i,k} … f_{i,k−N+1}]``;
* errors ``e_{i,k} = d_{i,k−Δ} − y_{i,k}`` (zero desired for k < Δ);
* ``W_{k+1} = (1 − leakage·Σ_i μ_{i,k}) W_k + Σ_i μ_{i,k} s_{i,k} e_{i,k} F_{i,k}`` with
  ``μ_{i,k} = μ_i · mu_schedule(k)`` and ``s_{i,k}`` the power normalisation below (1 when
  off). The leak is each path's own ``μ_i·leakage`` (gradient of Σ_i μ_i(e_i² + leakage‖W‖²)/2),
  i.e. exactly ``(1 − μ·leakage)`` when one path adapts.

``variant="modified"`` (modified FxLMS, Bjarnason 1995): the adaptation error is recomputed
with the *current* weights through the model,
``e'_{i,k} = d_{i,k−Δ} − y_{i,k} + (P̂_i ∗ u)_k − W_kᵀF_{i,k}``, where ``u`` is the drive the
plant actually received. With an exact model this is the error of an ordinary LMS on
``(F_i, d_i,Δ)`` — the secondary-path delay drops out of the update, which tolerates far
larger steps. ``W_{k+1}`` uses ``e'`` in place of ``e``; the reported ``error`` stays ``e``.

``variant="prewhitened"``: the modified error and regressor are passed through a fixed
whitening filter A_i (an order-``prewhiten_order`` linear-prediction-error filter fitted to
f_i by the autocorrelation method, with ``prewhiten_loading``·r_0 added to the zero lag to
cap its dynamic range, and scaled so that ``v_i = A_i ∗ f_i`` has the power of f_i):
``ẽ_{i,k} = (A_i ∗ d_{i,·−Δ})_k − (A_i ∗ (y_i − P̂_i ∗ u))_k − W_kᵀV_{i,k}`` and
``W_{k+1} = … + Σ_i μ_{i,k} s_{i,k} ẽ_{i,k} V_{i,k}``. The regressor V_i is (nearly) white,
so LMS sees no eigenvalue spread; the fixed point minimises the *whitened* error power,
which equals the ordinary Wiener controller in the long-filter limit (for finite N it weights
frequencies by |A_i|² ∝ 1/S_f).

Power normalisation (Fig 5-15): with ``power_normalization={"floor": p_min, "cutoff_hz": 0.3,
"order": 2}`` the adaptation error of path i is divided by ``max(P_{i,k}, p_min)``, where
P_{i,k} is the running power envelope of the *delayed* desired signal d_{i,k−Δ} — its square
low-passed by a causal ``order``-pole Butterworth at ``cutoff_hz`` (zero initial state, see
:func:`qcar_jax.signals.power_envelope`). Units of p_min: G²; or ``floor_ratio`` instead of
``floor``: p_min = floor_ratio · P̄_i (P̄_i the mean square of d_i over the record), which makes
the whole update independent of the signal amplitude.

Unit-free steps (:mod:`qcar_jax.spec.stepsize`): ``μ_i = μ_n,i / (N · P_f,i)`` with P_f,i the mean
square of f_i (``filtered_reference_power``); with power normalisation
``μ_i = μ_n,i · P̄_i / (N · P_f,i)``, so that μ_i/max(P, p_min) is unit-free too.

Pieces for sweeps (vmap over μ, leakage, delay, n_active, seeds): :func:`setup` gives one
run's inputs, parameters and initial state (:func:`prepare` the per-sample inputs,
:func:`make_params`, :func:`init`), :func:`step` and :func:`run` advance it (state in → state
out), :meth:`FxLMSResult.from_run` reports it; :func:`control` is the three in one jitted call. ``n_taps``, ``dac_delay``, ``variant``, ``mu_schedule`` and ``prewhiten_order``
are static; ``delay``, ``mu``, ``leakage``, ``drive_limit``, ``n_active`` may be traced.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax import signals
from qcar_jax.checks import (
    check_n_active,
    check_n_taps,
    check_nonnegative,
    check_positive,
    concrete_or_none,
    float_dtype,
    tap_mask,
)
from qcar_jax.plant import StateSpace
from qcar_jax.spec import stepsize
from qcar_jax.types import (
    Models, OutputMatrix, PathPair, PathSignals, PathWeights, Scalar, Signal, StateMatrix, StateVector, Weights,
)

__all__ = [
    "VARIANTS",
    "FxLMSResult",
    "FxLMSInputs",
    "FxLMSParams",
    "FxLMSState",
    "FxLMSStepOutput",
    "reference_signal",
    "filtered_reference",
    "delayed",
    "whitening_filter",
    "prepare",
    "setup",
    "FxLMSSetup",
    "make_params",
    "init",
    "step",
    "run",
    "control",
]

VARIANTS = ("fxlms", "modified", "prewhitened")
_PN_KEYS = ("floor", "floor_ratio", "cutoff_hz", "order")


# --------------------------------------------------------------------------- signals
def reference_signal(desired: PathSignals, reference="unsprung") -> Signal:
    """The controller input r ``(n,)`` from ``desired (n, 2)``.

    ``reference``: ``"unsprung"`` (default, §5.3.1), ``"sprung"``, a ``(2,)`` mixing weight
    ``[w_sprung, w_unsprung]`` (r = desired @ w), or an explicit ``(n,)`` array.
    """
    desired = jnp.asarray(desired)
    n = desired.shape[0]
    if isinstance(reference, str):
        if reference == "unsprung":
            return desired[:, 1]
        if reference == "sprung":
            return desired[:, 0]
        raise ValueError(
            f"reference must be 'unsprung', 'sprung', a (2,) weight or an (n,) array, got {reference!r}"
        )
    ref = jnp.asarray(reference)
    if ref.shape == (2,) and n != 2:
        return desired @ ref.astype(desired.dtype)
    if ref.shape == (n,):
        return ref.astype(desired.dtype)
    raise ValueError(
        f"reference must be 'unsprung', 'sprung', a (2,) weight or an ({n},) array, got shape {ref.shape}"
    )


def _causal_fir(h, x):
    """``(h ∗ x)[:n]`` for ``h (L,)``, ``x (n,)`` — causal FIR, zero initial state."""
    n = x.shape[0]
    return jnp.convolve(x, h, precision=jax.lax.Precision.HIGHEST)[:n]


@jax.jit
def filtered_reference(r: Signal, models: Models) -> PathSignals:
    """``f_i = P̂_i ∗ r`` as ``(n, 2)`` [sprung, unsprung] (causal FIR, zero initial state)."""
    return jax.vmap(lambda h: _causal_fir(h, r), out_axes=1)(models)


@jax.jit
def delayed(x, delay):
    """``x`` delayed by ``delay`` samples along axis 0, zeros first (``delay`` may be traced)."""
    x = jnp.asarray(x)
    idx = jnp.arange(x.shape[0]) - delay
    shifted = x[jnp.clip(idx, 0, x.shape[0] - 1)]
    keep = (idx >= 0).reshape((-1,) + (1,) * (x.ndim - 1))
    return jnp.where(keep, shifted, jnp.zeros_like(shifted))


@functools.partial(jax.jit, static_argnames=("order", "loading"))
def whitening_filter(f: Signal, order: int = 16, loading: float = 1e-3) -> jax.Array:
    """Prediction-error filter ``(order + 1,)`` that whitens ``f (n,)``, scaled to keep its power.

    Autocorrelation method (biased lags 0…order), zero lag times (1 + ``loading``) so the
    whitener's gain is bounded (~ −10·log10(loading) dB), solved as a Toeplitz system.
    """
    f = jnp.asarray(f)
    n = f.shape[0]
    lags = jnp.stack([jnp.dot(f[: n - m], f[m:]) for m in range(order + 1)]) / n
    r0 = lags[0] * (1.0 + loading) + jnp.finfo(f.dtype).tiny
    col = lags[:order].at[0].set(r0)
    idx = jnp.abs(jnp.arange(order)[:, None] - jnp.arange(order)[None, :])
    c = jnp.linalg.solve(col[idx], lags[1 : order + 1])
    a = jnp.concatenate([jnp.ones((1,), f.dtype), -c])
    v = _causal_fir(a, f)
    gain = jnp.sqrt(jnp.mean(f**2) / (jnp.mean(v**2) + jnp.finfo(f.dtype).tiny))
    return a * gain


# --------------------------------------------------------------------------- pieces
class FxLMSInputs(NamedTuple):
    """Per-sample inputs of :func:`run` (leading axis n).

    ``reference (n,)`` r; ``regressor (n, 2)`` the adaptation regressor (f_i, or the whitened
    v_i); ``desired_delayed (n, 2)`` d_{i,k−Δ}; ``target (n, 2)`` the desired term of the
    adaptation error (d_Δ, or A_i ∗ d_Δ when prewhitened); ``error_scale (n, 2)``
    1/max(P_k, floor) or ones.
    """

    reference: Signal
    regressor: PathSignals
    desired_delayed: PathSignals
    target: PathSignals
    error_scale: PathSignals


class FxLMSParams(NamedTuple):
    """Per-run constants; every field may be traced.

    ``mu (2,)`` raw steps; ``leakage ()``; ``drive_limit ()`` (inf = none) m/s; ``mask
    (n_taps,)``; ``models (2, L_id)``; plant ``A, B (n_x,), C (2, n_x), D (2,)``;
    ``whitening (2, p+1)`` (``[[1], [1]]`` when not prewhitened).
    """

    mu: PathPair
    leakage: Scalar
    drive_limit: Scalar
    mask: Weights
    models: Models
    A: StateMatrix
    B: StateVector
    C: OutputMatrix
    D: PathPair
    whitening: jax.Array


class FxLMSState(NamedTuple):
    """``weights (N,)`` W_k; ``ref_taps (N,)`` R_{k−1}; ``reg_taps (2, N)`` F_{i,k−1};
    ``plant_state (n_x,)`` (or another plant's state, see ``step(plant_step=)``); ``dac_line
    (dac_delay,)`` drives not yet applied, newest first;
    ``drive_taps (L_id,)`` applied drives, newest first (modified / prewhitened);
    ``resid_taps (2, p+1)`` y_i − P̂_i∗u history (prewhitened); ``k`` sample index (int32)."""

    weights: Weights
    ref_taps: Weights
    reg_taps: PathWeights
    plant_state: StateVector
    dac_line: jax.Array
    drive_taps: jax.Array
    resid_taps: jax.Array
    k: Scalar


class FxLMSStepOutput(NamedTuple):
    """Per-sample outputs: ``error (2,)`` e_{i,k} = d_{i,k−Δ} − y_{i,k}, ``drive ()`` the
    controller's (clipped) output u_k [m/s], ``response (2,)`` plant output y_k [G]."""

    error: PathPair
    drive: Scalar
    response: PathPair


def _shift_in(line, value):
    """Push ``value`` at the front of a tap line (last axis), dropping the oldest."""
    return jnp.concatenate([jnp.expand_dims(value, -1), line[..., :-1]], axis=-1)


def step(
    state: FxLMSState,
    inputs,
    params: FxLMSParams,
    *,
    variant: str = "fxlms",
    mu_schedule: Callable | None = None,
    plant_step: Callable | None = None,
) -> tuple[FxLMSState, FxLMSStepOutput]:
    """One sample of FxLMS (see the module docstring for the exact equations).

    Args:
      state: :class:`FxLMSState`.
      inputs: one row of :class:`FxLMSInputs` (scalars / ``(2,)``).
      params: :class:`FxLMSParams`.
      variant: ``"fxlms" | "modified" | "prewhitened"`` (static).
      mu_schedule: optional ``k -> multiplier`` (e.g. an optax schedule), static.
      plant_step: None (the linear plant of ``params``, state ``state.plant_state``), or
        ``(plant_state, u) -> (plant_state, y (2,) G)`` for another plant whose state is
        then carried in ``state.plant_state`` (e.g. the rig-like plant,
        :mod:`qcar_jax.sim.loop`).

    Returns ``(new FxLMSState, FxLMSStepOutput)``.
    """
    r_k, reg_k, d_k, target_k, scale_k = inputs
    mask = params.mask
    R = _shift_in(state.ref_taps, r_k)
    F = _shift_in(state.reg_taps, reg_k)
    Fm = F * mask
    u = jnp.dot(state.weights, R * mask)
    u = jnp.clip(u, -params.drive_limit, params.drive_limit)
    if state.dac_line.shape[0] > 0:
        u_in = state.dac_line[-1]
        dac_line = _shift_in(state.dac_line, u)
    else:
        u_in = u
        dac_line = state.dac_line
    if plant_step is None:
        y = params.C @ state.plant_state + params.D * u_in
        x_next = params.A @ state.plant_state + params.B * u_in
    else:
        x_next, y = plant_step(state.plant_state, u_in)
    e = d_k - y
    drive_taps, resid_taps = state.drive_taps, state.resid_taps
    if variant == "fxlms":
        e_adapt = e
    else:
        drive_taps = _shift_in(state.drive_taps, u_in)
        resid = y - params.models @ drive_taps
        if variant == "modified":
            e_adapt = target_k - resid - Fm @ state.weights
        else:  # prewhitened
            resid_taps = _shift_in(state.resid_taps, resid)
            e_adapt = target_k - jnp.sum(params.whitening * resid_taps, axis=1) - Fm @ state.weights
    mu = (
        params.mu
        if mu_schedule is None
        else params.mu * jnp.asarray(mu_schedule(state.k), params.mu.dtype)
    )
    grad = (mu * scale_k * e_adapt) @ Fm
    w = (1.0 - params.leakage * jnp.sum(mu)) * state.weights + grad
    new = FxLMSState(
        weights=w * mask,
        ref_taps=R,
        reg_taps=F,
        plant_state=x_next,
        dac_line=dac_line,
        drive_taps=drive_taps,
        resid_taps=resid_taps,
        k=state.k + 1,
    )
    return new, FxLMSStepOutput(error=e, drive=u, response=y)


def run(
    state: FxLMSState,
    inputs: FxLMSInputs,
    params: FxLMSParams,
    *,
    variant: str = "fxlms",
    mu_schedule=None,
) -> tuple[FxLMSState, FxLMSStepOutput]:
    """Scan :func:`step` over a block of :class:`FxLMSInputs`.

    Returns ``(final FxLMSState, FxLMSStepOutput with error (n, 2), drive (n,), response (n, 2))``.
    """
    _check_variant(variant)
    return jax.lax.scan(
        lambda s, inp: step(s, inp, params, variant=variant, mu_schedule=mu_schedule), state, inputs
    )


@functools.partial(jax.jit, static_argnames=("n_taps", "dac_delay", "whitening_len", "dtype"))
def init(
    n_taps: int,
    plant: StateSpace,
    models: Models,
    *,
    dac_delay: int = 0,
    whitening_len: int = 1,
    w0: Weights | None = None,
    dtype=jnp.float32,
) -> FxLMSState:
    """Zero state (all tap lines and plant state 0, k = 0); weights ``w0 (n_taps,)`` or zeros."""
    n_taps = check_n_taps(n_taps)
    n_x = jnp.shape(plant.A)[0]
    l_id = jnp.shape(models)[-1]
    w = jnp.zeros((n_taps,), dtype) if w0 is None else jnp.asarray(w0, dtype)
    if w.shape != (n_taps,):
        raise ValueError(f"w0 must have shape ({n_taps},), got {w.shape}")
    return FxLMSState(
        weights=w,
        ref_taps=jnp.zeros((n_taps,), dtype),
        reg_taps=jnp.zeros((2, n_taps), dtype),
        plant_state=jnp.zeros((n_x,), dtype),
        dac_line=jnp.zeros((int(dac_delay),), dtype),
        drive_taps=jnp.zeros((l_id,), dtype),
        resid_taps=jnp.zeros((2, int(whitening_len)), dtype),
        k=jnp.zeros((), jnp.int32),
    )


@functools.partial(jax.jit, static_argnames=("n_taps", "dtype"))
def make_params(
    plant: StateSpace,
    models: Models,
    mu: PathPair,
    n_taps: int,
    *,
    leakage=0.0,
    drive_limit=None,
    n_active=None,
    whitening=None,
    dtype=jnp.float32,
) -> FxLMSParams:
    """Bundle the run constants (cast to ``dtype``); see :class:`FxLMSParams`."""
    lim = jnp.inf if drive_limit is None else drive_limit
    wh = jnp.ones((2, 1), dtype) if whitening is None else jnp.asarray(whitening, dtype)
    return FxLMSParams(
        mu=jnp.broadcast_to(jnp.asarray(mu, dtype), (2,)),
        leakage=jnp.asarray(leakage, dtype),
        drive_limit=jnp.asarray(lim, dtype),
        mask=tap_mask(n_taps, n_active, dtype),
        models=jnp.asarray(models, dtype),
        A=jnp.asarray(plant.A, dtype),
        B=jnp.asarray(plant.B, dtype)[:, 0],
        C=jnp.asarray(plant.C, dtype),
        D=jnp.asarray(plant.D, dtype)[:, 0],
        whitening=wh,
    )


def prepare(
    desired: PathSignals,
    models: Models,
    delay,
    *,
    reference="unsprung",
    power_normalization=None,
    variant="fxlms",
    fs: float = 1000.0,
    prewhiten_order: int = 16,
    prewhiten_loading: float = 1e-3,
    dtype=None,
) -> tuple[FxLMSInputs, PathSignals, jax.Array]:
    """Precompute the per-sample inputs (no adaptation): reference, filtered references,
    delayed desired, adaptation targets and error scales.

    Returns ``(FxLMSInputs, filtered_reference (n, 2), whitening (2, p+1))``; ``whitening`` is
    ``ones((2, 1))`` unless ``variant == "prewhitened"``.
    """
    dtype = dtype or float_dtype(desired, models)
    desired = jnp.asarray(desired, dtype)
    models = jnp.asarray(models, dtype)
    r = reference_signal(desired, reference).astype(dtype)
    f = filtered_reference(r, models)
    d_del = delayed(desired, delay)
    if power_normalization is None:
        scale = jnp.ones_like(d_del)
    else:
        pn = _check_power_normalization(power_normalization)
        env = signals.power_envelope(d_del, fs, pn["cutoff_hz"], pn["order"])
        floor = stepsize.power_floor(pn, desired_power(desired))
        scale = 1.0 / jnp.maximum(env, jnp.asarray(floor, dtype))
    if variant == "prewhitened":
        wh = jax.vmap(lambda c: whitening_filter(c, prewhiten_order, prewhiten_loading))(f.T)
        regressor = jax.vmap(_causal_fir, in_axes=(0, 1), out_axes=1)(wh, f)
        target = jax.vmap(_causal_fir, in_axes=(0, 1), out_axes=1)(wh, d_del)
    else:
        wh = jnp.ones((2, 1), dtype)
        regressor, target = f, d_del
    return FxLMSInputs(r, regressor, d_del, target, scale.astype(dtype)), f, wh


# --------------------------------------------------------------------------- one call
class FxLMSResult(NamedTuple):
    """Result of :func:`control`. Per-path arrays ordered [sprung, unsprung].

    Attributes:
      weights: final controller W_n ``(n_taps,)`` [m/s per G].
      error: e_{i,k} = d_{i,k−Δ} − y_{i,k}, ``(n, 2)`` G.
      drive: controller output u_k ``(n,)`` m/s (after ``drive_limit``).
      response: plant output y_k ``(n, 2)`` G.
      reference: r ``(n,)`` G.
      filtered_reference: f_i = P̂_i ∗ r ``(n, 2)``.
      mu: raw steps ``(2,)``.
      mu_normalized: ``μ_i · n_taps · P_f,i`` ``(2,)`` (divided by P̄_i with power normalisation).
      filtered_reference_power: P_f,i = mean(f_i²) ``(2,)``.
    """

    weights: Weights
    error: PathSignals
    drive: Signal
    response: PathSignals
    reference: Signal
    filtered_reference: PathSignals
    mu: PathPair
    mu_normalized: PathPair
    filtered_reference_power: PathPair

    @classmethod
    def from_run(cls, s: FxLMSSetup, final: FxLMSState, out: FxLMSStepOutput) -> FxLMSResult:
        """The result of running :func:`setup`'s ``s`` to ``final`` with per-sample ``out``;
        ``mu_normalized`` is the raw step turned back into μ_n (:mod:`qcar_jax.spec.stepsize`)."""
        return cls(
            weights=final.weights,
            error=out.error,
            drive=out.drive,
            response=out.response,
            reference=s.inputs.reference,
            filtered_reference=s.filtered_reference,
            mu=s.params.mu,
            mu_normalized=stepsize.normalized_step(
                s.params.mu, s.state.weights.shape[0], s.filtered_reference_power, s.desired_power
            ),
            filtered_reference_power=s.filtered_reference_power,
        )

    @property
    def diverged(self):
        """``(2,)`` divergence flags (:func:`qcar_jax.metrics.diverged` against the delayed
        desired signal d_Δ = error + response)."""
        from qcar_jax import metrics

        return metrics.diverged(self.error, self.error + self.response)


def _check_variant(variant):
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")


def _check_power_normalization(pn):
    if not isinstance(pn, Mapping):
        raise ValueError(
            f"power_normalization must be None or a mapping with keys {_PN_KEYS}, got {pn!r}"
        )
    unknown = set(pn) - set(_PN_KEYS)
    if unknown:
        raise ValueError(
            f"power_normalization: unknown key(s) {sorted(unknown)}; allowed: {_PN_KEYS}"
        )
    given = [k for k in ("floor", "floor_ratio") if pn.get(k) is not None]
    if len(given) != 1:
        raise ValueError(
            "power_normalization: give exactly one of 'floor' (G^2, > 0) or 'floor_ratio' "
            f"(> 0, a fraction of the desired response's mean square), got {sorted(given) or 'neither'}"
        )
    key = given[0]
    out = {
        key: pn[key],
        "cutoff_hz": float(pn.get("cutoff_hz", 0.3)),
        "order": int(pn.get("order", 2)),
    }
    check_positive(f"power_normalization.{key}", out[key])
    return out


def desired_power(desired: PathSignals) -> PathPair:
    """``P̄ (2,)``: the mean square of each desired response over its record [G²] — the
    power the power-normalised step and ``floor_ratio`` refer to (:mod:`qcar_jax.spec.stepsize`)."""
    return jnp.mean(jnp.asarray(desired) ** 2, axis=0)


def _validate(
    desired, plant, models, n_taps, delay, mu, *, reference, leakage, power_normalization,
    drive_limit, dac_delay, variant, w0, n_active, mu_name="mu",
):
    """Check the arguments of a control run (values only where they are concrete; a traced
    value passes). Returns ``n_taps`` as an int; raises ValueError naming the argument."""
    n_taps = check_n_taps(n_taps)
    d = jnp.asarray(desired)
    if d.ndim != 2 or d.shape[1] != 2:
        raise ValueError(f"desired must have shape (n, 2) [sprung, unsprung], got {d.shape}")
    if d.shape[0] < 1:
        raise ValueError("desired must contain at least one sample")
    if not isinstance(plant, StateSpace):
        raise ValueError(f"plant must be a discrete StateSpace, got {type(plant).__name__}")
    if plant.dt is None:
        raise ValueError(
            "plant must be a discrete StateSpace (dt set); use plant.discretize() first"
        )
    if jnp.shape(plant.C)[0] != 2:
        raise ValueError(
            f"plant must have 2 outputs [sprung, unsprung], C has shape {jnp.shape(plant.C)}"
        )
    m = jnp.asarray(models)
    if m.ndim != 2 or m.shape[0] != 2 or m.shape[1] < 1:
        raise ValueError(f"models must have shape (2, L_id) [sprung, unsprung], got {m.shape}")
    dl = concrete_or_none(delay)
    if dl is not None and (dl.shape != () or dl < 0 or dl != np.round(dl)):
        raise ValueError(f"delay must be an integer number of samples >= 0, got {delay!r}")
    if jnp.ndim(mu) not in (0, 1) or (jnp.ndim(mu) == 1 and jnp.shape(mu) != (2,)):
        raise ValueError(
            f"{mu_name} must have shape (2,) [sprung, unsprung] (or be a scalar), got shape {jnp.shape(mu)}"
        )
    mu_c = concrete_or_none(mu)
    if mu_c is not None and not (
        np.all(mu_c >= 0) and np.any(mu_c > 0) and np.all(np.isfinite(mu_c))
    ):
        raise ValueError(
            f"{mu_name} must be finite, >= 0 per path and > 0 for at least one path, got {mu!r}"
        )
    check_nonnegative("leakage", leakage)
    if drive_limit is not None:
        check_positive("drive_limit", drive_limit)
    if (
        isinstance(dac_delay, (bool, np.bool_))
        or not isinstance(dac_delay, (int, np.integer))
        or dac_delay < 0
    ):
        raise ValueError(f"dac_delay must be an integer >= 0 (static), got {dac_delay!r}")
    _check_variant(variant)
    if power_normalization is not None:
        _check_power_normalization(power_normalization)
    if w0 is not None and jnp.shape(w0) != (n_taps,):
        raise ValueError(f"w0 must have shape ({n_taps},), got {jnp.shape(w0)}")
    if n_active is not None:
        check_n_active(n_active, n_taps)
    reference_signal(d, reference)  # raises ValueError naming reference when malformed
    return n_taps


def _check_schedule(mu_schedule):
    if mu_schedule is not None and not callable(mu_schedule):
        raise ValueError(
            f"mu_schedule must be None or a callable k -> multiplier, got {mu_schedule!r}"
        )


class FxLMSSetup(NamedTuple):
    """Everything one control run needs, from :func:`setup`.

    ``inputs`` (:class:`FxLMSInputs`), ``params`` (:class:`FxLMSParams`) and ``state``
    (:class:`FxLMSState` at k = 0) go to :func:`run` (or to :func:`step` in a loop of one's
    own); ``filtered_reference (n, 2)`` f_i, ``filtered_reference_power (2,)`` P_f,i = mean(f_i²)
    and ``desired_power`` P̄_i ``(2,)`` (None without power normalisation) are what
    :meth:`FxLMSResult.from_run` reports the steps against.
    """

    inputs: FxLMSInputs
    params: FxLMSParams
    state: FxLMSState
    filtered_reference: PathSignals
    filtered_reference_power: PathPair
    desired_power: PathPair | None


def setup(
    desired: PathSignals,
    plant: StateSpace,
    models: Models,
    n_taps: int,
    delay,
    mu: PathPair | None = None,
    *,
    mu_normalized: PathPair | None = None,
    reference="unsprung",
    leakage=0.0,
    power_normalization=None,
    drive_limit=None,
    dac_delay: int = 0,
    variant: str = "fxlms",
    w0: Weights | None = None,
    n_active=None,
    prewhiten_order: int = 16,
    prewhiten_loading: float = 1e-3,
    fs: float | None = None,
    dtype=None,
) -> FxLMSSetup:
    """The inputs, parameters and initial state of one control run (no adaptation yet).

    Arguments as :func:`control`, and:
      mu / mu_normalized: exactly one — the raw steps ``(2,)``, or unit-free steps μ_n
        ``(2,)`` turned into raw ones against this run's filtered-reference power (and, with
        power normalisation, the desired power) by :func:`qcar_jax.spec.stepsize.raw_step`.
      fs: sample rate [Hz] of the power envelope (default ``1 / plant.dt``).
      dtype: of every array (default: float32 unless ``desired`` or ``models`` is float64).

    ``w0`` is masked to the first ``n_active`` taps. Concrete arguments are checked (a
    ValueError names the bad one); traced ones pass, so this works inside jit / vmap / grad.
    Returns :class:`FxLMSSetup`.
    """
    if (mu is None) == (mu_normalized is None):
        raise ValueError("give exactly one of mu (raw steps) or mu_normalized (unit-free steps)")
    n_taps = _validate(
        desired, plant, models, n_taps, delay, mu_normalized if mu is None else mu,
        reference=reference, leakage=leakage, power_normalization=power_normalization,
        drive_limit=drive_limit, dac_delay=dac_delay, variant=variant, w0=w0, n_active=n_active,
        mu_name="mu" if mu_normalized is None else "mu_normalized",
    )
    dtype = dtype or float_dtype(desired, models)
    desired = jnp.asarray(desired, dtype)
    pn = None if power_normalization is None else _check_power_normalization(power_normalization)
    inputs, f, wh = prepare(
        desired, models, delay, reference=reference, power_normalization=pn, variant=variant,
        fs=1.0 / plant.dt if fs is None else fs, prewhiten_order=int(prewhiten_order),
        prewhiten_loading=float(prewhiten_loading), dtype=dtype,
    )
    f_power = jnp.mean(f**2, axis=0)
    p_bar = None if pn is None else desired_power(desired)
    if mu is None:
        mu = stepsize.raw_step(jnp.asarray(mu_normalized, dtype), n_taps, f_power, p_bar)
    params = make_params(
        plant, models, mu, n_taps, leakage=leakage, drive_limit=drive_limit, n_active=n_active,
        whitening=wh, dtype=dtype,
    )
    state = init(
        n_taps, plant, models, dac_delay=int(dac_delay), whitening_len=wh.shape[1], w0=w0, dtype=dtype
    )
    if w0 is not None:
        state = state._replace(weights=state.weights * params.mask)
    return FxLMSSetup(inputs, params, state, f, f_power, p_bar)


def control(
    desired: PathSignals,
    plant: StateSpace,
    models: Models,
    n_taps: int,
    delay,
    mu: PathPair,
    *,
    reference="unsprung",
    leakage=0.0,
    power_normalization=None,
    drive_limit=None,
    dac_delay: int = 0,
    variant: str = "fxlms",
    w0: Weights | None = None,
    mu_schedule: Callable | None = None,
    n_active=None,
    prewhiten_order: int = 16,
    prewhiten_loading: float = 1e-3,
) -> FxLMSResult:
    """Adaptive inverse control of ``plant`` to reproduce ``desired`` (eq 23 and variants):
    :func:`setup`, then :func:`run`, in one jitted call.

    Args:
      desired: ``(n, 2)`` [sprung, unsprung] desired accelerations, G.
      plant: discrete :class:`~qcar_jax.plant.StateSpace` (the true plant / "rig").
      models: ``(2, L_id)`` identified FIR models P̂ [sprung, unsprung] (G per m/s).
      n_taps: controller length N (static int ≥ 1).
      delay: Δ, samples (int ≥ 0, may be traced).
      mu: ``(2,)`` raw steps [sprung, unsprung] (≥ 0, one > 0; may be traced).
      reference: see :func:`reference_signal`.
      leakage: ≥ 0, see the module docstring.
      power_normalization: None or ``{"floor": G² | "floor_ratio": x, "cutoff_hz": 0.3, "order": 2}``;
        then μ_n = μ·N·P_f/P̄ (see the module docstring).
      drive_limit: None or the drive saturation [m/s] (> 0).
      dac_delay: extra samples between controller output and plant input (static).
      variant: ``"fxlms"`` | ``"modified"`` | ``"prewhitened"``.
      w0: ``(n_taps,)`` initial controller (zeros by default).
      mu_schedule: optional callable ``k -> multiplier`` applied to μ at sample k.
      n_active: active controller taps (≤ n_taps, may be traced).
      prewhiten_order, prewhiten_loading: whitening filter of the prewhitened variant.

    Returns :class:`FxLMSResult`; divergence is flagged by ``result.diverged``, never raised.
    """
    n_taps = _validate(
        desired, plant, models, n_taps, delay, mu, reference=reference, leakage=leakage,
        power_normalization=power_normalization, drive_limit=drive_limit, dac_delay=dac_delay,
        variant=variant, w0=w0, n_active=n_active,
    )
    _check_schedule(mu_schedule)
    dtype = float_dtype(desired, models)
    desired = jnp.asarray(desired, dtype)
    pn = None if power_normalization is None else _check_power_normalization(power_normalization)
    pn_key = None if pn is None else ("floor_ratio" if "floor_ratio" in pn else "floor")
    return _control_impl(
        desired,
        reference_signal(desired, reference),  # a string is no jit argument: pass r itself
        plant, models, delay, mu, leakage, drive_limit, w0, n_active,
        None if pn is None else pn[pn_key],
        n_taps=n_taps,
        pn=None if pn is None else (pn["cutoff_hz"], pn["order"], pn_key),
        dac_delay=int(dac_delay),
        variant=variant,
        mu_schedule=mu_schedule,
        prewhiten_order=int(prewhiten_order),
        prewhiten_loading=float(prewhiten_loading),
        dtype=dtype,
    )


@functools.partial(
    jax.jit,
    static_argnames=(
        "n_taps", "pn", "dac_delay", "variant", "mu_schedule", "prewhiten_order",
        "prewhiten_loading", "dtype",
    ),
)
def _control_impl(
    desired, r, plant, models, delay, mu, leakage, drive_limit, w0, n_active, pn_floor, *,
    n_taps, pn, dac_delay, variant, mu_schedule, prewhiten_order, prewhiten_loading, dtype,
):
    """The jitted body of :func:`control` (one compile per static configuration and shape);
    ``pn`` the static part of the power normalisation ``(cutoff_hz, order, floor key)``."""
    s = setup(
        desired, plant, models, n_taps, delay, mu, reference=r, leakage=leakage,
        power_normalization=None if pn is None else {pn[2]: pn_floor, "cutoff_hz": pn[0], "order": pn[1]},
        drive_limit=drive_limit, dac_delay=dac_delay, variant=variant, w0=w0, n_active=n_active,
        prewhiten_order=prewhiten_order, prewhiten_loading=prewhiten_loading, dtype=dtype,
    )
    final, out = run(s.state, s.inputs, s.params, variant=variant, mu_schedule=mu_schedule)
    return FxLMSResult.from_run(s, final, out)
