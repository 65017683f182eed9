"""Scenarios where TWR and on-line control do different jobs: a drifting rig, a new recording.

* :class:`Rig` — the simulated rig as a function of **rig time** t [s, from the start of
  identification]: with ``drift = {c_s: −0.3, k_u: −0.1, …, duration_s: T}`` each of m_s, m_u,
  k_s, k_u, c_s changes linearly by the given relative amount over T (and stays there after
  T): ``p(t) = p₀·(1 + rel·min(t/T, 1))``. The plant is piecewise constant over segments of
  ``segment_s`` (default 1 s; the value at each segment's middle), simulated as one scan with
  per-sample matrices (the state carried across segment edges), so every stage — the
  identification record, each TWR playback, FxLMS' adaptation — sees the plant of its time.
* :func:`twr_playbacks` — TWR / RPC drive iteration on such a rig (``u₁ = g·K⋆y_d``,
  ``u_{n+1} = u_n + α·K⋆e_n``), optionally with the industry's **FRF update**: after each
  playback the 1×2 FRF is re-estimated (H1) from that playback's drive and response where its
  coherence is at least ``update_min_coherence`` and the inverse rebuilt, so the batch method
  follows the rig as commercial RPC iterations do.
* :func:`fxlms_adapt` — :func:`qcar_jax.fxlms.step` scanned over a record on such a rig (the
  ``plant_step`` hook; weights, tap lines and plant state carried), from ``w0``.

Units: drive road velocity [m/s]; responses [G]; times [s].
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax import fxlms, plant, twr

__all__ = ["DRIFT_PARAMS", "check_drift", "Rig", "twr_playbacks", "fxlms_adapt"]

from qcar_jax.spec.drift import DRIFT_PARAMS, check_drift  # noqa: F401 (re-exported)
from qcar_jax.spec.twr import TwrSettings


@functools.partial(jax.jit, static_argnames=("return_state",))
def _simulate_tv(A, B, C, D, seg, u, x0, return_state=False):
    """y_k = C_s x_k + D_s u_k, x_{k+1} = A_s x_k + B_s u_k with s = seg[k] (per-segment matrices)."""

    def body(x, inp):
        s, uk = inp
        y = C[s] @ x + D[s] * uk
        return A[s] @ x + B[s] * uk, y

    xf, y = jax.lax.scan(body, x0, (seg, u))
    return (y, xf) if return_state else y


class Rig:
    """The simulated rig at rig time t (see the module docstring).

    Args: ``params`` (:class:`~qcar_jax.plant.QuarterCarParams` at t = 0), ``fs`` [Hz],
    ``method`` (tustin | zoh), ``drift`` (:func:`check_drift`'s output or None).
    """

    def __init__(self, params: plant.QuarterCarParams, fs: float, method: str = "tustin", drift: dict | None = None):
        self.params0, self.fs, self.method, self.drift = params, float(fs), method, drift
        self.plant0 = plant.discretize(plant.continuous_ss(params), self.fs, method)
        self._cache: dict[int, tuple] = {}

    @property
    def constant(self) -> bool:
        return self.drift is None

    def params_at(self, t: float) -> plant.QuarterCarParams:
        """Physical parameters at rig time ``t`` [s]."""
        if self.drift is None:
            return self.params0
        frac = min(max(t, 0.0) / self.drift["duration_s"], 1.0)
        return self.params0.replace(**{k: getattr(self.params0, k) * (1.0 + r * frac) for k, r in self.drift["rel"].items()})

    def _segment_mats(self, s: int):
        if s not in self._cache:
            t_mid = (s + 0.5) * self.drift["segment_s"]
            d = plant.discretize(plant.continuous_ss(self.params_at(t_mid)), self.fs, self.method)
            self._cache[s] = tuple(np.asarray(m, float) for m in d[:4])
        return self._cache[s]

    def schedule(self, t0: float, n: int):
        """Per-sample segment index ``(n,)`` (0-based within the block) and stacked ``(A, B, C, D)``
        for a block of ``n`` samples starting at rig time ``t0``."""
        if self.drift is None:
            mats = tuple(np.asarray(m, float)[None] for m in self.plant0[:4])
            return np.zeros(n, np.int32), mats
        seg_len = self.drift["segment_s"]
        t = t0 + np.arange(n) / self.fs
        gseg = np.floor(t / seg_len + 1e-9).astype(np.int64)
        uniq, local = np.unique(gseg, return_inverse=True)
        mats = [self._segment_mats(int(s)) for s in uniq]
        return local.astype(np.int32), tuple(np.stack([m[i] for m in mats]) for i in range(4))

    def simulate(self, u, t0: float, x0=None, return_state: bool = False):
        """Response ``(n, 2)`` [G] to drive ``u (n,)`` played from rig time ``t0`` (from rest, or ``x0``)."""
        u = jnp.asarray(u, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
        seg, (A, B, C, D) = self.schedule(t0, u.shape[0])
        x0 = jnp.zeros(A.shape[1], u.dtype) if x0 is None else jnp.asarray(x0, u.dtype)
        return _simulate_tv(jnp.asarray(A, u.dtype), jnp.asarray(B[..., 0], u.dtype), jnp.asarray(C, u.dtype),
                            jnp.asarray(D[..., 0], u.dtype), jnp.asarray(seg), u, x0, return_state=return_state)


def _inverse(cfg: TwrSettings, est: twr.FRFEstimate, weights):
    gain = twr.inverse_gain(est.frf, est.freqs_hz, weights=weights, band_hz=cfg.band_hz, regularization=cfg.regularization,
                            rcond=cfg.rcond, taper_hz=cfg.taper_hz, coherence=est.coherence, min_coherence=cfg.min_coherence)
    return twr.inverse_kernel(gain, cfg.nperseg)


def twr_playbacks(rig: Rig, desired, est: twr.FRFEstimate, cfg: TwrSettings, *, t0: float, n_iter: int,
                  frf_update: bool = False, update_min_coherence: float = 0.9, divergence_pct: float = 1e3) -> dict:
    """``n_iter`` TWR playbacks of ``desired (n, 2)`` on ``rig`` from rig time ``t0``.

    ``est``: the FRF to invert first (identification, or an earlier recording's last update);
    ``cfg``: validated settings (:func:`qcar_jax.spec.twr.parse_twr`). With ``frf_update`` the FRF is
    replaced, bin by bin where the playback's coherence ≥ ``update_min_coherence`` (both paths),
    by the H1 estimate from that playback's drive and response, and the inverse rebuilt before
    the next correction. Divergence (error > ``divergence_pct`` or non-finite) freezes the drive.

    Returns numpy ``rms_error_pct (n_iter, 2)`` (whole playback), ``rig_time_s (n_iter,)`` (end
    of each playback), ``drive_rms (n_iter,)``, ``diverged``, ``frf`` (the last FRF estimate).
    """
    from qcar_jax import metrics

    d = jnp.asarray(desired)
    n = d.shape[0]
    weights = twr.reference_weights(cfg.reference, np.asarray(desired))
    lim = cfg.drive_limit_or_inf
    kernel = _inverse(cfg, est, weights)
    u = jnp.clip(cfg.initial_gain * twr.apply_inverse(kernel, d), -lim, lim)
    t_play = n / rig.fs + cfg.overhead_s_per_iteration
    pct, times, urms, div = [], [], [], False
    t = t0
    for _ in range(int(n_iter)):
        y = rig.simulate(u, t)
        e = d - y
        p = np.asarray(metrics.rms_error_pct(e, d, window=None), float)
        if not np.all(np.isfinite(p)) or np.any(p > divergence_pct):
            div = True
        pct.append(p)
        urms.append(float(jnp.sqrt(jnp.mean(u**2))))
        t += t_play
        times.append(t)
        if div:
            continue
        if frf_update and n >= cfg.nperseg:
            new = twr.h1_estimate(u, y, rig.fs, cfg.nperseg, cfg.noverlap, cfg.window)
            ok = jnp.all(new.coherence >= update_min_coherence, axis=1)[:, None]
            est = est._replace(frf=jnp.where(ok, new.frf, est.frf), coherence=jnp.where(ok, new.coherence, est.coherence))
            kernel = _inverse(cfg, est, weights)
        u_next = jnp.clip(u + cfg.alpha * twr.apply_inverse(kernel, e), -lim, lim)
        if bool(jnp.all(jnp.isfinite(u_next))):
            u = u_next
    return {"rms_error_pct": np.array(pct), "rig_time_s": np.array(times), "drive_rms": np.array(urms), "diverged": div, "frf": est}


def fxlms_adapt(rig: Rig, desired, models, n_taps: int, delay: int, mu, *, t0: float, w0=None, reference="unsprung",
                leakage=0.0, power_normalization=None, drive_limit=None, variant="fxlms", block_s: float = 60.0):
    """FxLMS (:func:`qcar_jax.fxlms.step`) over ``desired (n, 2)`` on ``rig`` from rig time ``t0``,
    starting from rest with weights ``w0`` (zeros when None).

    The record is run in blocks of ``block_s`` (one jitted scan each, state carried), so a
    time-varying rig needs only the matrices of the block in memory. Returns ``(weights (N,),
    error (n, 2), response (n, 2))`` numpy; e = d(k − Δ) − y(k) as :func:`qcar_jax.fxlms.control`.
    """
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    d = jnp.asarray(desired, dtype)
    m = jnp.asarray(models, dtype)
    inputs, params, state, *_ = fxlms.setup(d, rig.plant0, m, n_taps, delay, mu, reference=reference, leakage=leakage,
                                            power_normalization=power_normalization, drive_limit=drive_limit,
                                            variant=variant, w0=w0, fs=rig.fs, dtype=dtype)
    n = d.shape[0]
    blk = max(1, int(round(block_s * rig.fs)))
    errs, resp = [], []
    x = state.plant_state
    for a in range(0, n, blk):
        b = min(n, a + blk)
        seg, mats = rig.schedule(t0 + a / rig.fs, b - a)
        mats = (jnp.asarray(mats[0], dtype), jnp.asarray(mats[1][..., 0], dtype), jnp.asarray(mats[2], dtype), jnp.asarray(mats[3][..., 0], dtype))
        sl = jax.tree_util.tree_map(lambda v: v[a:b], inputs)
        state, out = _fxlms_block(state._replace(plant_state=(x, jnp.asarray(0, jnp.int32))), sl, params, mats, jnp.asarray(seg), variant=variant)
        x = state.plant_state[0]
        state = state._replace(plant_state=x)
        errs.append(np.asarray(out.error, float))
        resp.append(np.asarray(out.response, float))
    return np.asarray(state.weights, float), np.concatenate(errs), np.concatenate(resp)


@functools.partial(jax.jit, static_argnames=("variant",))
def _fxlms_block(state, inputs, params, mats, seg, *, variant):
    A, B, C, D = mats

    def plant_step(ps, u):
        x, k = ps
        s = seg[k]
        return (A[s] @ x + B[s] * u, k + 1), C[s] @ x + D[s] * u

    return jax.lax.scan(lambda st, inp: fxlms.step(st, inp, params, variant=variant, plant_step=plant_step), state, inputs)
