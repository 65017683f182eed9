"""Scenarios where TWR and on-line control do different jobs: a drifting rig, a new recording.

* :class:`Rig` (:class:`qcar_jax.sim.drift.DriftingRig`) — the simulated rig as a function of **rig time** t [s, from the start of
  identification]: with ``drift = {c_s: −0.3, k_u: −0.1, …, duration_s: T}`` each of m_s, m_u,
  k_s, k_u, c_s changes linearly by the given relative amount over T (and stays there after
  T): ``p(t) = p₀·(1 + rel·min(t/T, 1))``. The plant is piecewise constant over segments of
  ``segment_s`` (default 1 s; the value at each segment's middle), simulated as one scan with
  per-sample matrices (the state carried across segment edges), so every stage — the
  identification record, each TWR playback, FxLMS' adaptation — sees the plant of its time.
* :class:`EffectsRig` — the rig-like plant (:mod:`qcar_jax.sim.effects`: servo, delay, friction,
  damper asymmetry, progressive spring, lift-off, the sensor chain with its noise) with the same
  interface: ``simulate`` is :func:`qcar_jax.sim.effects.simulate_rig`, FxLMS runs through
  :func:`qcar_jax.sim.loop.fxlms_block_on_rig` (``fxlms.step`` with ``rig.step`` in the loop), and
  the sensor noise is a function of rig time (one draw per ``noise_block_s`` of rig time from
  ``fold_in(key, block)``), so every playback / pass sees fresh noise however it is chunked.
  With ``drift`` its quarter-car parameters drift as :class:`Rig`'s (per segment; the effects stay).
* :func:`twr_playbacks` (:mod:`qcar_jax.sim.drift`) — TWR / RPC drive iteration on such a rig (``u₁ = g·K⋆y_d``,
  ``u_{n+1} = u_n + α·K⋆e_n``), optionally with the industry's **FRF update**: after each
  playback the 1×2 FRF is re-estimated (H1) from that playback's drive and response where its
  coherence is at least ``update_min_coherence`` and the inverse rebuilt, so the batch method
  follows the rig as commercial RPC iterations do.
* :func:`fxlms_adapt` — :func:`qcar_jax.fxlms.step` scanned over a record on such a rig (the
  ``plant_step`` hook; weights, tap lines and plant state carried), from ``w0``.
* :func:`fxlms_track` — the same with **drift tracking** (:class:`~qcar_jax.spec.compare.DriftTracking`):
  the secondary-path models re-identified on line from the drive and the measured response
  (NLMS alongside, no auxiliary noise), FxLMS' filtered reference refreshed from them, and the
  warm-start Wiener controller re-computed from them periodically (applied after a latency).
* :func:`floors_over_time` — what any method can reach at rig time t: the Wiener floor of an
  N, Δ controller on the plant of that time (:class:`qcar_jax.common.wiener.Floors`) and the
  single-input bound (:func:`qcar_jax.common.wiener.single_input_bound`): a drift of c_s, k_s or
  m_s changes the ratio of the sprung to the unsprung response, so a record made on the
  undrifted car can no longer be reproduced on both paths by one actuator, whatever the method
  (a drift of k_u or m_u — tyre, wheel — leaves that ratio, z_s/z_u = (c_s s + k_s)/(m_s s² +
  c_s s + k_s), and the bound unchanged).

Units: drive road velocity [m/s]; responses [G]; times [s].
"""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax import fxlms
from qcar_jax.sim.drift import DriftingRig, EffectsRig, fxlms_run, twr_playbacks

__all__ = ["DRIFT_PARAMS", "check_drift", "Rig", "EffectsRig", "floor_on_models", "twr_playbacks", "fxlms_adapt", "fxlms_track", "TrackResult", "plant_impulse",
           "floors_over_time"]

from qcar_jax.spec.drift import DRIFT_PARAMS, check_drift  # noqa: F401 (re-exported)
from qcar_jax.spec.compare import DriftTracking


Rig = DriftingRig  # (the rigs moved down to qcar_jax.sim.drift, where the sweep's stages use them too;
# EffectsRig: the rig-like plant's)


def fxlms_adapt(rig: Rig, desired, models, n_taps: int, delay: int, mu, *, t0: float, w0=None, reference="unsprung",
                leakage=0.0, power_normalization=None, drive_limit=None, variant="fxlms", block_s: float = 60.0,
                return_drive: bool = False):
    """FxLMS (:func:`qcar_jax.fxlms.step`) over ``desired (n, 2)`` on ``rig`` from rig time ``t0``,
    starting from rest with weights ``w0`` (zeros when None).

    The record is run in blocks of ``block_s`` (one jitted scan each, state carried), so a
    time-varying rig needs only the matrices of the block in memory; ``rig`` is a :class:`Rig` or an
    :class:`EffectsRig` (its ``fxlms_block``). Returns ``(weights (N,), error (n, 2), response (n, 2))``
    numpy (and the drive ``(n,)`` [m/s] with ``return_drive``); e = d(k − Δ) − y(k) as
    :func:`qcar_jax.fxlms.control`.
    """
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    d = jnp.asarray(desired, dtype)
    m = jnp.asarray(models, dtype)
    inputs, params, state, *_ = fxlms.setup(d, rig.plant0, m, n_taps, delay, mu, reference=reference, leakage=leakage,
                                            power_normalization=power_normalization, drive_limit=drive_limit,
                                            variant=variant, w0=w0, fs=rig.fs, dtype=dtype)
    state = state._replace(plant_state=rig.rest_state(dtype))
    state, out = fxlms_run(rig, inputs, params, state, t0=t0, variant=variant, block_s=block_s)
    res = (np.asarray(state.weights, float), out.error, out.response)
    return (*res, out.drive) if return_drive else res


def plant_impulse(rig: Rig, t: float, n_taps: int = 20000) -> np.ndarray:
    """The first ``n_taps`` samples ``(2, n_taps)`` of the impulse response [G per m/s] of the
    plant the rig has at rig time ``t`` [s] (its segment's)."""
    from qcar_jax.common.validation import impulse_response

    _, mats = rig.schedule(t, 1)
    return impulse_response(tuple(m[0] for m in mats), n_taps)


def floors_over_time(rig: Rig, record, reference, path_weights, times, *, n_taps: int | None = None, delay: int = 0,
                     impulse_taps: int = 20000) -> dict:
    """What the plant of each rig time in ``times`` [s] allows on ``record (n, 2)`` [G].

    Returns numpy ``times (k,)``, ``single_input_bound_pct (k, 2)`` (any drive, non-causal, of
    any length; :func:`qcar_jax.common.wiener.single_input_bound`) and, with ``n_taps``,
    ``fir_floor_pct (k, 2)``: the joint Wiener floor of an ``n_taps`` / ``delay`` controller on
    ``reference`` (:func:`qcar_jax.common.warmstart.reference_of`) through the true plant of that
    time (:meth:`qcar_jax.common.wiener.Floors.joint`), both with ``path_weights (2,)``.
    """
    from qcar_jax.common import warmstart, wiener
    from qcar_jax.common.validation import fir_output

    d = np.asarray(record, float)
    r = warmstart.reference_of(d, reference)
    out = {"times": np.asarray(times, float), "single_input_bound_pct": [], "fir_floor_pct": []}
    for t in out["times"]:
        h = plant_impulse(rig, float(t), impulse_taps)
        out["single_input_bound_pct"].append(wiener.single_input_bound(h, d, path_weights))
        if n_taps is not None:
            g = fir_output(h, r).T
            out["fir_floor_pct"].append(wiener.Floors(g, d, final=d.shape[0]).joint(int(n_taps), int(delay), path_weights))
    out["single_input_bound_pct"] = np.array(out["single_input_bound_pct"]).reshape(-1, 2)
    if n_taps is None:
        del out["fir_floor_pct"]
    else:
        out["fir_floor_pct"] = np.array(out["fir_floor_pct"]).reshape(-1, 2)
    return out


def floor_on_models(models, record, reference, path_weights, n_taps: int, delay: int) -> np.ndarray:
    """The joint Wiener floor ``(2,)`` [%] of an ``n_taps`` / ``delay`` controller on ``record (n, 2)``
    [G] through the FIR ``models (2, L)`` (what a linear controller reaches if the plant were its
    models; :meth:`qcar_jax.common.wiener.Floors.joint` with ``path_weights (2,)``) — the floor's
    stand-in on a plant without an impulse response (the rig-like one)."""
    from qcar_jax.common import warmstart, wiener
    from qcar_jax.common.validation import fir_output

    d = np.asarray(record, float)
    g = fir_output(np.asarray(models, float), warmstart.reference_of(d, reference)).T
    return np.asarray(wiener.Floors(g, d, final=d.shape[0]).joint(int(n_taps), int(delay), path_weights), float)


class TrackResult(NamedTuple):
    """:func:`fxlms_track`'s result (numpy): ``weights (N,)``, ``error (n, 2)``, ``response (n, 2)``,
    ``drive (n,)``, ``models (2, L_id)`` at the end, ``model_times (k,)`` [s, from the start of the
    run] with ``models_at (k, 2, L_id)`` (after each refresh), and ``resolves``: per Wiener
    re-computation ``{taken_s, applied_s, compute_s}`` (times from the start of the run; the
    compute time is this machine's wall time, None when the run ended before it was applied)."""

    weights: np.ndarray
    error: np.ndarray
    response: np.ndarray
    drive: np.ndarray
    models: np.ndarray
    model_times: np.ndarray
    models_at: np.ndarray
    resolves: list


def _filtered_history(models, r, a: int, b: int, n_taps: int):
    """``f = P̂ ∗ r`` (causal, zeros before sample 0) for samples [a, b) ``(b − a, 2)``, and the tap
    line ``(2, n_taps)`` [f_{a−1} … f_{a−N}] (zeros before 0), both from the ``models (2, L)`` now."""
    from qcar_jax.common.validation import fir_output

    L = models.shape[1]
    lo = max(0, a - n_taps - L + 1)
    f = fir_output(models, r[lo:b])  # exact for samples >= lo + L - 1, and for all when lo = 0
    blk = f[:, a - lo:].T
    past = f[:, max(lo, a - n_taps) - lo : a - lo][:, ::-1]
    taps = np.zeros((2, n_taps))
    taps[:, : past.shape[1]] = past
    return blk, taps


def _resolved(out) -> tuple[np.ndarray, dict]:
    """A re-solve's weights and what it reports (the default: iterations, converged)."""
    return out if isinstance(out, tuple) else (out, {})


def fxlms_track(rig: Rig, desired, models, n_taps: int, delay: int, mu, *, t0: float, tracking: DriftTracking, record=None,
                path_weights=None, w0=None, reference="unsprung", leakage=0.0, power_normalization=None, drive_limit=None,
                variant="fxlms", resolve=None) -> TrackResult:
    """FxLMS over ``desired (n, 2)`` on ``rig`` from rig time ``t0`` (from rest, weights ``w0``)
    with drift ``tracking`` (:class:`~qcar_jax.spec.compare.DriftTracking`), in blocks of
    ``tracking.refresh_s``:

    1. the block runs as :func:`fxlms_adapt` with the current models P̂ (filtered reference
       f = P̂ ∗ r over the whole reference history, tap line included; the modified error's P̂);
    2. the models are re-identified on the block's drive u and response y by NLMS
       (:func:`qcar_jax.lms.run`, step ``tracking.model_mu_normalized``, state carried) — what an
       LMS running alongside the controller computes, since the models do not act on u within
       a block;
    3. every ``tracking.resolve_s`` the Wiener controller on the current models and ``record``
       (one period of ``desired``, default all of it) with ``path_weights`` is computed
       and replaces the weights at the first block boundary ``tracking.resolve_latency_s`` after
       the models were taken; FxLMS continues from it. By default
       (:func:`qcar_jax.common.warmstart.wiener_solution`) a direct solve on the initial models
       before the run (off-line, like ``init: wiener``), then each re-solve by conjugate gradients
       from the previous solution (its factor the preconditioner; iterations recorded);
       ``resolve(models) -> W`` overrides it.

    ``variant``: fxlms | modified. Returns :class:`TrackResult`.
    """
    from qcar_jax import lms
    from qcar_jax.common import warmstart

    if variant not in ("fxlms", "modified"):
        raise ValueError(f"drift tracking runs with variant fxlms or modified, got {variant!r}")
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    d = np.asarray(desired, float)
    m = np.asarray(models, float)
    rec = d if record is None else np.asarray(record, float)
    ref = reference if isinstance(reference, str) else list(np.asarray(reference, float))
    r = warmstart.reference_of(d, ref)
    inputs, params, state, *_ = fxlms.setup(jnp.asarray(d, dtype), rig.plant0, jnp.asarray(m, dtype), n_taps, delay, mu,
                                            reference=reference, leakage=leakage, power_normalization=power_normalization,
                                            drive_limit=drive_limit, variant=variant, w0=w0, fs=rig.fs, dtype=dtype)
    if resolve is None:
        solution = warmstart.wiener_solution(m, rec, n_taps, delay, reference=ref, path_weights=path_weights)

        def resolve(models_now):
            nonlocal solution
            solution = warmstart.wiener_solution(models_now, rec, n_taps, delay, reference=ref, path_weights=path_weights,
                                                 previous=solution)
            return solution.weights, {"iterations": solution.iterations, "converged": solution.converged}
    n = d.shape[0]
    blk = max(1, int(round(tracking.refresh_s * rig.fs)))
    lms_params = lms.make_params(tracking.model_mu_normalized, m.shape[1], normalized=True, dtype=dtype)
    lms_state = jax.vmap(lambda w: lms.init(m.shape[1], dtype, w0=w))(jnp.asarray(m, dtype))
    lms_run = jax.jit(jax.vmap(lms.run, in_axes=(0, None, 1, None)))
    errs, resp, drv, times, models_at, resolves, pending = [], [], [], [], [], [], []
    next_resolve = tracking.resolve_s
    state = state._replace(plant_state=rig.rest_state(dtype))
    for a in range(0, n, blk):
        b = min(n, a + blk)
        for p in [p for p in pending if p["due_s"] <= a / rig.fs + 1e-9]:  # a re-computed controller arrives
            state = state._replace(weights=jnp.asarray(p["weights"], dtype) * params.mask)
            p["entry"]["applied_s"] = a / rig.fs
            pending.remove(p)
        f_blk, f_taps = _filtered_history(m, r, a, b, n_taps)
        sl = jax.tree_util.tree_map(lambda v: v[a:b], inputs)._replace(regressor=jnp.asarray(f_blk, dtype))
        params = params._replace(models=jnp.asarray(m, dtype))
        state, out = rig.fxlms_block(state._replace(reg_taps=jnp.asarray(f_taps, dtype)), sl, params, t0 + a / rig.fs, variant)
        errs.append(np.asarray(out.error, float))
        resp.append(np.asarray(out.response, float))
        drv.append(np.asarray(out.drive, float))
        if tracking.model_mu_normalized > 0:
            lms_state, _ = lms_run(lms_state, out.drive, out.response, lms_params)
            m = np.asarray(lms_state.weights, float)
        times.append(b / rig.fs)
        models_at.append(m)
        if next_resolve is not None and b / rig.fs >= next_resolve - 1e-9 and b < n:
            tic = time.perf_counter()
            w_new, info = _resolved(resolve(m))
            resolves.append({"taken_s": b / rig.fs, "applied_s": None, "compute_s": time.perf_counter() - tic, **info})
            pending.append({"due_s": b / rig.fs + tracking.resolve_latency_s, "weights": w_new, "entry": resolves[-1]})
            next_resolve += tracking.resolve_s
    return TrackResult(np.asarray(state.weights, float), np.concatenate(errs), np.concatenate(resp), np.concatenate(drv), m,
                       np.array(times), np.array(models_at), resolves)
