"""The drifting rig: a plant that changes over rig time (``plant.drift``), for every stage that
simulates it — the identification record, FxLMS' plant in the loop, each TWR playback.

With ``drift = {c_s: −0.3, k_u: −0.1, …, duration_s: T, segment_s: s}`` (validated by
:func:`qcar_jax.spec.drift.check_drift`, the one definition shared by ``qcar compare`` and the
sweep) each of m_s, m_u, k_s, k_u, c_s changes linearly by its relative amount over T from the
start of identification and then stays: ``p(t) = p₀·(1 + rel·min(t/T, 1))``. The plant is held
constant over segments of ``s`` seconds (the value at each segment's middle); a record played
from rig time t₀ runs through the segments of its samples with the state carried across their
edges.

* :class:`DriftingRig` — the rig at rig time t: :meth:`~DriftingRig.schedule` (per-sample
  segment index and stacked matrices of a block), :meth:`~DriftingRig.simulate` (JAX, one
  scan), :meth:`~DriftingRig.simulate_numpy` (float64, :func:`qcar_jax.common.plant_numpy.simulate_segments`).
* :class:`EffectsRig` — the rig-like plant (:mod:`qcar_jax.sim.effects`) with the same interface,
  its quarter car drifting per segment (each segment one scan with its parameters, the rig state
  carried across the edges); :func:`control_on_effects_rig` — the sweep's FxLMS on it.
* :func:`fxlms_run` — :func:`qcar_jax.fxlms.step` scanned over a record on the rig, in blocks
  (the ``plant_step`` hook; weights, tap lines and plant state carried).
* :func:`twr_identify`, :func:`twr_playbacks` — TWR / RPC on the rig: the identification record
  and the iterated playbacks, each on the plant of its time (optionally with the industry's
  FRF update from each playback).

Used by :mod:`qcar_jax.studies.scenarios` (``qcar compare``) and the sweep's stages.
Units: drive road velocity [m/s]; responses [G]; times [s].
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax import fxlms, plant, twr
from qcar_jax.spec.twr import TwrSettings

__all__ = ["DriftingRig", "EffectsRig", "control_on_effects_rig", "drifted_params", "segment_runs", "fxlms_block", "fxlms_run", "simulate_tv", "twr_identify", "twr_playbacks"]


@functools.partial(jax.jit, static_argnames=("return_state",))
def simulate_tv(A, B, C, D, seg, u, x0, return_state=False):
    """y_k = C_s x_k + D_s u_k, x_{k+1} = A_s x_k + B_s u_k with s = seg[k] (per-segment matrices;
    ``B (S, nx)``, ``D (S, 2)``)."""

    def body(x, inp):
        s, uk = inp
        y = C[s] @ x + D[s] * uk
        return A[s] @ x + B[s] * uk, y

    xf, y = jax.lax.scan(body, x0, (seg, u))
    return (y, xf) if return_state else y


def _jax_matrices(params: plant.QuarterCarParams, fs: float, method: str, input_delay: int):
    d = plant.discretize(plant.continuous_ss(params), fs, method)
    return plant.with_input_delay(d, int(input_delay)) if input_delay else d


def drifted_params(params0, drift: dict | None, t: float):
    """The physical parameters at rig time ``t`` [s] under ``drift`` (:func:`qcar_jax.spec.drift.check_drift`'s
    output, None = constant): ``p(t) = p₀·(1 + rel·min(t/T, 1))``."""
    if drift is None:
        return params0
    frac = min(max(t, 0.0) / drift["duration_s"], 1.0)
    return params0.replace(**{k: getattr(params0, k) * (1.0 + r * frac) for k, r in drift["rel"].items()})


def segment_runs(t0: float, n: int, fs: float, segment_s: float) -> list[tuple[int, int, int]]:
    """The ``n`` samples from rig time ``t0`` split where the drift segment changes: ``(a, b, s)`` —
    samples ``[a, b)`` of the block lie in segment ``s`` (rig time ``[s, s + 1)·segment_s``), the
    segmentation :meth:`DriftingRig.schedule` uses."""
    gseg = np.floor((t0 + np.arange(n) / fs) / segment_s + 1e-9).astype(np.int64)
    edges = np.flatnonzero(np.diff(gseg)) + 1
    starts = np.concatenate([[0], edges]).astype(int)
    stops = np.concatenate([edges, [n]]).astype(int)
    return [(int(a), int(b), int(gseg[a])) for a, b in zip(starts, stops) if b > a]


class DriftingRig:
    """The simulated rig at rig time t (see the module docstring).

    Args: ``params`` (:class:`~qcar_jax.plant.QuarterCarParams` at t = 0), ``fs`` [Hz],
    ``method`` (tustin | zoh), ``drift`` (:func:`qcar_jax.spec.drift.check_drift`'s output or
    None: a constant rig), ``input_delay`` [samples] of pure delay before the plant, and
    ``matrices``: ``QuarterCarParams -> (A, B, C, D)`` (numpy; the delay included) — default the
    JAX discretisation :func:`qcar_jax.plant.discretize` (``qcar compare``'s rig); the sweep passes
    its own (:func:`qcar_jax.sweep.signals_np.discrete_matrices`, float64 whatever the precision).
    """

    def __init__(self, params: plant.QuarterCarParams, fs: float, method: str = "tustin", drift: dict | None = None,
                 input_delay: int = 0, matrices=None):
        self.params0, self.fs, self.method, self.drift = params, float(fs), method, drift
        self.input_delay = int(input_delay)
        if matrices is None:
            self.plant0 = _jax_matrices(params, self.fs, method, self.input_delay)
            self._matrices = lambda p: tuple(np.asarray(m, float) for m in _jax_matrices(p, self.fs, method, self.input_delay)[:4])
        else:
            self._matrices = lambda p: tuple(np.asarray(m, float) for m in matrices(p))
            self.plant0 = plant.StateSpace(*self._matrices(params), 1.0 / self.fs)
        self._cache: dict[int, tuple] = {}

    @property
    def constant(self) -> bool:
        return self.drift is None

    def params_at(self, t: float) -> plant.QuarterCarParams:
        """Physical parameters at rig time ``t`` [s]."""
        return drifted_params(self.params0, self.drift, t)

    def _segment_mats(self, s: int):
        if s not in self._cache:
            t_mid = (s + 0.5) * self.drift["segment_s"]
            self._cache[s] = self._matrices(self.params_at(t_mid))
        return self._cache[s]

    def matrices_at(self, t: float):
        """``(A, B, C, D)`` numpy of the plant the rig has at rig time ``t`` [s] (its segment's)."""
        _, mats = self.schedule(t, 1)
        return tuple(m[0] for m in mats)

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
        """Response ``(n, 2)`` [G] to drive ``u (n,)`` played from rig time ``t0`` (from rest, or ``x0``); JAX."""
        u = jnp.asarray(u, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
        seg, (A, B, C, D) = self.schedule(t0, u.shape[0])
        x0 = jnp.zeros(A.shape[1], u.dtype) if x0 is None else jnp.asarray(x0, u.dtype)
        return simulate_tv(jnp.asarray(A, u.dtype), jnp.asarray(B[..., 0], u.dtype), jnp.asarray(C, u.dtype),
                           jnp.asarray(D[..., 0], u.dtype), jnp.asarray(seg), u, x0, return_state=return_state)

    def rest_state(self, dtype):
        """The plant state at rest ``(n_x,)``."""
        return jnp.zeros(np.asarray(self.plant0.A).shape[0], dtype)

    def fxlms_block(self, state, inputs, params, t0: float, variant: str, mu_schedule=None):
        """:func:`fxlms_block` over the block ``inputs`` played from rig time ``t0`` on the plant of
        its time (``state.plant_state``: this rig's state ``(n_x,)``, carried)."""
        dtype = inputs.reference.dtype
        seg, mats = self.schedule(t0, inputs.reference.shape[0])
        mats = (jnp.asarray(mats[0], dtype), jnp.asarray(mats[1][..., 0], dtype), jnp.asarray(mats[2], dtype),
                jnp.asarray(mats[3][..., 0], dtype))
        state, out = fxlms_block(state._replace(plant_state=(state.plant_state, jnp.asarray(0, jnp.int32))), inputs, params, mats,
                                 jnp.asarray(seg), variant=variant, mu_schedule=mu_schedule)
        return state._replace(plant_state=state.plant_state[0]), out

    def simulate_numpy(self, u, t0: float, x0=None, return_state: bool = False):
        """:meth:`simulate` in numpy float64 (whatever JAX's precision)."""
        from qcar_jax.common.plant_numpy import simulate_segments

        u = np.asarray(u, float)
        seg, mats = self.schedule(t0, u.shape[0])
        return simulate_segments(seg, mats, u, x0, return_state)


class EffectsRig:
    """The rig-like plant (:mod:`qcar_jax.sim.effects`) at rig time t, the interface of
    :class:`DriftingRig`: ``params`` (quarter car at t = 0), ``effects``
    (:class:`~qcar_jax.sim.effects.RigEffects`), ``fs`` [Hz], ``key`` (the sensor noise's
    ``jax.random`` key: one draw per ``noise_block_s`` [s] of rig time from ``fold_in(key, block)``,
    so every playback / pass sees fresh noise however it is chunked), ``drift`` (as
    :class:`DriftingRig`'s: the quarter-car parameters drift, piecewise constant per
    ``drift.segment_s`` — each segment one :func:`~qcar_jax.sim.effects.simulate_rig` /
    :func:`~qcar_jax.sim.loop.fxlms_block_on_rig` scan with that segment's parameters, the rig
    state carried across segment edges; the effects stay). ``simulate`` / ``fxlms_block`` take
    ``noise=`` (standard normal ``(n, 2)`` for the block's samples) in place of the rig-time
    noise (the sweep's stages: their own noise streams).

    ``plant0`` is the linear plant of the t = 0 parameters (``effects.method``): what
    :func:`qcar_jax.fxlms.setup` sizes its state by; the loop's plant is the rig-like one."""

    def __init__(self, params: plant.QuarterCarParams, effects, fs: float, key, noise_block_s: float = 1.0,
                 drift: dict | None = None):
        self.params0, self.effects, self.fs, self.key, self.drift = params, effects, float(fs), key, drift
        self.method = effects.method
        self.plant0 = plant.discretize(plant.continuous_ss(params), self.fs, self.method)
        self.noise_block = max(1, round(noise_block_s * self.fs))

    @property
    def constant(self) -> bool:
        return self.drift is None

    def _runs(self, t0: float, n: int):
        """``(a, b, params)``: the block's samples ``[a, b)`` and the quarter car they see."""
        if self.drift is None:
            return [(0, n, self.params0)]
        seg = self.drift["segment_s"]
        return [(a, b, drifted_params(self.params0, self.drift, (s + 0.5) * seg)) for a, b, s in segment_runs(t0, n, self.fs, seg)]

    def noise(self, t0: float, n: int, dtype=None):
        """The standard-normal sensor noise ``(n, 2)`` of the samples from rig time ``t0`` [s]
        (zeros when ``effects.sensor_noise`` is off)."""
        dtype = dtype or (jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
        if not self.effects.sensor_noise or self.effects.is_linear or n == 0:
            return jnp.zeros((n, 2), dtype)
        k0 = round(t0 * self.fs)
        first, last = k0 // self.noise_block, (k0 + n - 1) // self.noise_block
        blocks = jnp.arange(first, last + 1)
        z = jax.vmap(lambda b: jax.random.normal(jax.random.fold_in(self.key, b), (self.noise_block, 2), dtype))(blocks)
        a = k0 - first * self.noise_block
        return z.reshape(-1, 2)[a:a + n]

    def simulate(self, u, t0: float, x0=None, return_state: bool = False, noise=None):
        """Measured response ``(n, 2)`` [G] to drive ``u (n,)`` [m/s] played from rig time ``t0`` (from
        rest, or the :class:`~qcar_jax.sim.effects.RigState` ``x0``):
        :func:`qcar_jax.sim.effects.simulate_rig` with this rig's noise of that time (per drift
        segment with that segment's parameters; ``noise``: the block's standard-normal noise
        instead). A JAX float ``u`` keeps its dtype."""
        from qcar_jax.sim.effects import simulate_rig

        u = _float_array(u)
        noise = self.noise(t0, u.shape[0], u.dtype) if noise is None else jnp.asarray(noise, u.dtype)
        state, ys = x0, []
        for a, b, p in self._runs(t0, u.shape[0]):
            y, state = simulate_rig(p, self.effects, u[a:b], self.fs, noise=noise[a:b], state=state, return_state=True)
            ys.append(y)
        y = jnp.concatenate(ys) if ys else jnp.zeros((0, 2), u.dtype)
        return (y, state) if return_state else y

    def rest_state(self, dtype):
        from qcar_jax.sim.loop import rest_state

        return rest_state(self.params0, self.effects, self.fs, dtype)

    def fxlms_block(self, state, inputs, params, t0: float, variant: str, mu_schedule=None, noise=None):
        """:func:`qcar_jax.sim.loop.fxlms_block_on_rig` over the block ``inputs`` played from rig
        time ``t0`` (``state.plant_state``: a RigState, carried; per drift segment with that
        segment's parameters; the step-size schedule's sample count ``state.k`` carried with it;
        ``noise``: the block's standard-normal noise instead of the rig-time noise)."""
        from qcar_jax.sim.loop import fxlms_block_on_rig

        n = inputs.reference.shape[0]
        noise = self.noise(t0, n, inputs.reference.dtype) if noise is None else jnp.asarray(noise, inputs.reference.dtype)
        outs = []
        for a, b, p in self._runs(t0, n):
            sl = jax.tree_util.tree_map(lambda v, a=a, b=b: v[a:b], inputs)
            state, out = fxlms_block_on_rig(p, self.effects, sl, noise[a:b], params, state, fs=self.fs, variant=variant,
                                            mu_schedule=mu_schedule)
            outs.append(out)
        return state, jax.tree_util.tree_map(lambda *v: jnp.concatenate(v), *outs)


def _float_array(u):
    """``u`` as a JAX array: a JAX float array as it is, anything else in the default float
    (float64 with x64 on, else float32)."""
    if isinstance(u, jax.Array) and jnp.issubdtype(u.dtype, jnp.floating):
        return u
    return jnp.asarray(u, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)


def control_on_effects_rig(rig: EffectsRig, desired, models, n_taps: int, delay, mu, *, t0: float, key=None, noise=None,
                           mu_schedule=None, **options) -> fxlms.FxLMSResult:
    """:func:`qcar_jax.sim.loop.control_on_rig` on an :class:`EffectsRig` played from rig time
    ``t0`` [s] (a drifting one: each segment with its parameters, the rig state, weights and tap
    lines carried): the same :func:`qcar_jax.fxlms.setup` on ``rig.plant0``, from the rig's rest
    state, the sensor noise ``noise (n, 2)`` or drawn from ``key`` as ``control_on_rig`` draws it
    (:func:`qcar_jax.sim.effects.sensor_noise`); ``options`` are ``fxlms.setup``'s (``variant``
    fxlms | modified). Returns :class:`qcar_jax.fxlms.FxLMSResult`."""
    from qcar_jax.sim.effects import sensor_noise
    from qcar_jax.sim.loop import LOOP_VARIANTS

    variant = options.get("variant", "fxlms")
    if variant not in LOOP_VARIANTS:
        raise ValueError(f"variant must be one of {LOOP_VARIANTS} on the rig-like plant, got {variant!r}")
    s = fxlms.setup(desired, rig.plant0, models, n_taps, delay, mu, fs=rig.fs, **options)
    ref = s.inputs.reference
    noise = sensor_noise(rig.effects, ref.shape[0], ref.dtype, key, noise)
    state = s.state._replace(plant_state=rig.rest_state(ref.dtype))
    final, out = rig.fxlms_block(state, s.inputs, s.params, t0, variant, mu_schedule=mu_schedule, noise=noise)
    return fxlms.FxLMSResult.from_run(s, final, out)


@functools.partial(jax.jit, static_argnames=("variant", "mu_schedule"))
def fxlms_block(state, inputs, params, mats, seg, *, variant, mu_schedule=None):
    """:func:`qcar_jax.fxlms.step` scanned over a block whose plant is ``mats = (A (S, nx, nx),
    B (S, nx), C (S, 2, nx), D (S, 2))`` at sample ``k`` of the block's segment ``seg[k]``; the
    plant state is ``(x, k)`` in ``state.plant_state``."""
    A, B, C, D = mats

    def plant_step(ps, u):
        x, k = ps
        s = seg[k]
        return (A[s] @ x + B[s] * u, k + 1), C[s] @ x + D[s] * u

    return jax.lax.scan(lambda st, inp: fxlms.step(st, inp, params, variant=variant, mu_schedule=mu_schedule,
                                                   plant_step=plant_step), state, inputs)


def fxlms_run(rig: DriftingRig, inputs, params, state, *, t0: float, variant: str = "fxlms", mu_schedule=None,
              block_s: float = 60.0):
    """FxLMS from ``state`` over ``inputs`` (:func:`qcar_jax.fxlms.setup`'s) on ``rig`` (anything with
    this rig's ``fxlms_block``, e.g. compare's rig-like plant) from rig
    time ``t0``, in blocks of ``block_s`` (one jitted scan each, state carried: a time-varying rig
    needs only the matrices of the block in memory). Returns ``(final state, outputs)`` like
    :func:`qcar_jax.fxlms.run` (error, drive, response numpy over the whole record)."""
    n = inputs.reference.shape[0]
    blk = max(1, int(round(block_s * rig.fs)))
    outs = []
    for a in range(0, n, blk):
        b = min(n, a + blk)
        sl = jax.tree_util.tree_map(lambda v, a=a, b=b: v[a:b], inputs)
        state, out = rig.fxlms_block(state, sl, params, t0 + a / rig.fs, variant, mu_schedule=mu_schedule)
        outs.append(jax.tree_util.tree_map(lambda v: np.asarray(v, float), out))
    return state, jax.tree_util.tree_map(lambda *v: np.concatenate(v), *outs)


def twr_identify(rig: DriftingRig, cfg: TwrSettings, *, t0: float = 0.0, dtype=None):
    """TWR's identification record on ``rig`` from rig time ``t0``: the excitation and noise of
    :func:`qcar_jax.twr.identify_frf` (key ``cfg.seed``), the response the rig of each sample's time
    gives. Returns ``(FRFEstimate, x (n,), y (n, 2))``."""
    from qcar_jax import signals

    dtype = dtype or (jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    sos = jnp.asarray(signals.cascade_sos(cfg.excitation.filter_dicts(), rig.fs), dtype)
    dss = plant.StateSpace(*(jnp.asarray(m, dtype) for m in rig.plant0[:4]), 1.0 / rig.fs)
    window = cfg.window if isinstance(cfg.window, str) else np.asarray(cfg.window, float)
    return twr.identify_frf(jax.random.PRNGKey(cfg.seed), dss, cfg.id_samples_at(rig.fs), sos,
                            jnp.asarray(cfg.excitation.rms, dtype), cfg.nperseg, cfg.noverlap, window,
                            jnp.asarray(np.asarray(cfg.noise_rms_pair, float), dtype),
                            simulate=lambda x: rig.simulate(x, t0).astype(dtype))


def _inverse(cfg: TwrSettings, est: twr.FRFEstimate, weights):
    gain = twr.inverse_gain(est.frf, est.freqs_hz, weights=weights, band_hz=cfg.band_hz, regularization=cfg.regularization,
                            rcond=cfg.rcond, taper_hz=cfg.taper_hz, coherence=est.coherence, min_coherence=cfg.min_coherence)
    return twr.inverse_kernel(gain, cfg.nperseg)


def twr_playbacks(rig: DriftingRig, desired, est: twr.FRFEstimate, cfg: TwrSettings, *, t0: float, n_iter: int,
                  divergence_pct: float = 1e3, metrics_window: int | None = None) -> dict:
    """``n_iter`` TWR playbacks of ``desired (n, 2)`` on ``rig`` from rig time ``t0``.

    ``est``: the FRF to invert first (identification, or an earlier recording's last update);
    ``cfg``: validated settings (:func:`qcar_jax.spec.twr.parse_twr`). With ``cfg.frf_update`` the FRF is
    replaced, bin by bin where the playback's coherence ≥ ``cfg.update_min_coherence`` (both paths),
    by the H1 estimate from that playback's drive and response, and the inverse rebuilt before
    the next correction. Divergence (error > ``divergence_pct`` or non-finite) freezes the drive.

    Returns numpy ``rms_error_pct (n_iter, 2)`` and ``db_reduction (n_iter, 2)`` (over the last
    ``metrics_window`` samples of each playback; default all), ``rig_time_s (n_iter,)`` (end
    of each playback), ``drive_rms (n_iter,)``, ``drive_peak (n_iter,)``, ``diverged``, ``frf``
    (the last FRF estimate) and ``final_drive (n,)`` (the last playback's drive).
    """
    from qcar_jax import metrics

    d = jnp.asarray(desired)
    n = d.shape[0]
    weights = twr.reference_weights(cfg.reference, np.asarray(desired))
    lim = cfg.drive_limit_or_inf
    kernel = _inverse(cfg, est, weights)
    u = jnp.clip(cfg.initial_gain * twr.apply_inverse(kernel, d), -lim, lim)
    t_play = n / rig.fs + cfg.overhead_s_per_iteration
    pct, dbr, times, urms, upeak, div = [], [], [], [], [], False
    t = t0
    u_last = u
    for _ in range(int(n_iter)):
        y = rig.simulate(u, t)
        e, u_rms, u_peak = _playback(d, y, u)
        p = np.asarray(metrics.rms_error_pct(e, d, window=metrics_window), float)
        if not np.all(np.isfinite(p)) or np.any(p > divergence_pct):
            div = True
        pct.append(p)
        dbr.append(np.asarray(metrics.db_reduction(e, d, rig.fs, metrics_window), float))
        urms.append(float(u_rms))
        upeak.append(float(u_peak))
        u_last = u
        t += t_play
        times.append(t)
        if div:
            continue
        if cfg.frf_update and n >= cfg.nperseg:
            new = twr.h1_estimate(u, y, rig.fs, cfg.nperseg, cfg.noverlap, cfg.window)
            frf, coh = _frf_update(est.frf, est.coherence, new.frf, new.coherence, cfg.update_min_coherence)
            est = est._replace(frf=frf, coherence=coh)
            kernel = _inverse(cfg, est, weights)
        u_next = jnp.clip(u + cfg.alpha * twr.apply_inverse(kernel, e), -lim, lim)
        if bool(jnp.all(jnp.isfinite(u_next))):
            u = u_next
    return {"rms_error_pct": np.array(pct), "db_reduction": np.array(dbr), "rig_time_s": np.array(times),
            "drive_rms": np.array(urms), "drive_peak": np.array(upeak), "diverged": div, "frf": est,
            "final_drive": np.asarray(u_last, float)}


@jax.jit
def _playback(d, y, u):
    """The error ``d − y`` of a playback and the RMS and peak of its drive ``u``."""
    return d - y, jnp.sqrt(jnp.mean(u**2)), jnp.max(jnp.abs(u))


@jax.jit
def _frf_update(frf, coherence, new_frf, new_coherence, min_coherence):
    """The FRF and coherence with the bins where the new estimate's coherence is ≥ ``min_coherence``
    on both paths replaced by the new ones."""
    ok = jnp.all(new_coherence >= min_coherence, axis=1)[:, None]
    return jnp.where(ok, new_frf, frf), jnp.where(ok, new_coherence, coherence)
