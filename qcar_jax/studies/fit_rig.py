"""A digital twin of the rig: fit the rig-like plant to ``qcar rig`` logs (``qcar fit-rig``, issue 20).

From the identification segment of one or more rig logs (drive, measured sprung/unsprung
accelerations, ``fs``) this fits the quarter car's parameters and the rig effects of
:mod:`qcar_jax.sim.effects` by gradient descent through the differentiable rig-like simulation
(optax Adam over log-parameters, several starts in parallel), then says how well each is
determined (Gauss-Newton curvature of the loss) and fixes what the data cannot tell.

**The model.** The drive the actuator received is the logged displacement command,
differentiated and delayed by the rig protocol's one sample
(:func:`qcar_jax.studies.fit.load_rig_log`; the twin's ``input_delay_samples: 1``). The
rig's own transport delay (``effects.delay_samples``) is an integer: it is found by fitting
every candidate delay (``max_delay``) as one start each and keeping the best. The simulation
is noise-free; the sensor noise floor is estimated afterwards from the residual:
``noise_rms_g = rms(residual) / √(Σ h²)``, ``h`` the impulse response of the fitted sensor
filters that the noise goes through.

**Fitted parameters** (the free ones, in log space): the four combinations of the quarter car
the data determine (``k_s/m_s, c_s/m_s, m_u/m_s, k_u/m_s``: the common scale is not
identifiable from a motion input and acceleration outputs — see :mod:`qcar_jax.studies.fit` —
and is fixed by ``fix``, by default the thesis' corner mass), and of the effects whose switch
is on: ``actuator_hz, actuator_zeta, actuator_velocity_limit, friction_n, damper_asymmetry,
spring_cubic, tire_preload_scale, highpass_hz, lowpass_hz``. The tanh smoothing widths
(``friction_velocity, damper_velocity``), ``liftoff_smoothing_n`` and the sensor range
``range_g`` are model constants, never fitted (they are taken from the structure given).

**Identifiability.** After the fit the Gauss-Newton covariance ``(JᵀJ)⁻¹`` of the
noise-whitened residual (inflated by the residual's integrated autocorrelation time: the
noise is coloured by the sensor low-pass) gives each free parameter a relative standard
deviation ``std_noise``. A parameter held at its prior biases the free ones: with ``J_f``,
``J_x`` the Jacobian columns of the free and the fixed effect parameters (the same forward-mode
Jacobian), the free log-parameters move by ``b_x = −(J_fᵀWJ_f)⁻¹J_fᵀWJ_x`` per relative change of
fixed parameter x (W the fit's channel weights); over x's plausible range (:func:`fixed_range`:
the farther end of its documented range from the prior) that is ``std_fixed = √Σ_x (b_x·range_x)²``,
and ``std = √(std_noise² + std_fixed²)``, with the fixed parameter that dominates it. While the
worst total relative std exceeds ``max_rel_std`` that parameter is fixed at its prior value (the
structure's, i.e. the data sheet's or the rig-like default; the reason says whether the noise or
a fixed parameter made it uncertain) and the fit is refined with the rest. A parameter whose effect the data do not excite (no lift-off in the log; a velocity far
below the valve limit) has a huge relative std and ends up fixed; so does one of two
parameters the data cannot tell apart (an actuator low-pass in front of the car and a sensor
low-pass behind it commute in the linear regime). Everything fixed is listed with the reason.

The time series are cut into segments (``segment_s`` scored, after ``warmup_s`` simulated
but not scored, from rest) so that all segments and starts run as one vectorised scan.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Mapping, Sequence

import numpy as np

from qcar_jax.common.effects_numpy import (
    FLAG_DEFAULTS,
    OPTION_DEFAULTS,
    VALUE_DEFAULTS,
    resolve_effects,
)
from qcar_jax.common.plant_numpy import LBF_N
from qcar_jax.common.twin import LINEAR_RATIOS, linear_params  # (the twin's parameters: one home)
from qcar_jax.common.twin import parameter_bounds as bounds
from qcar_jax.studies import fit as fit_plant_lib
from qcar_jax.studies.fit import THESIS_CORNER_MASS_KG, Recording

__all__ = [
    "EFFECT_PARAMETERS",
    "EFFECT_RANGES",
    "LINEAR_RATIOS",
    "TWIN_SCHEMA",
    "RigFit",
    "draw_effects",
    "fit_rig",
    "fixed_range",
    "load_logs",
    "twin_document",
    "write_twin",
]

TWIN_SCHEMA = "qcar-twin/1"
# effect parameter -> the switch that must be on for it to matter
EFFECT_PARAMETERS = {
    "actuator_hz": "actuator",
    "actuator_zeta": "actuator",
    "actuator_velocity_limit": "actuator",
    "friction_n": "friction",
    "damper_asymmetry": "asymmetric_damping",
    "spring_cubic": "progressive_spring",
    "tire_preload_scale": "liftoff",
    "highpass_hz": "highpass_order",
    "lowpass_hz": "lowpass_order",
}
# never fitted: smoothing widths and ranges of the model (constants of the structure)
CONSTANTS = ("friction_velocity", "damper_velocity", "liftoff_smoothing_n", "range_g")
UNITS = {
    "k_s/m_s": "1/s^2", "c_s/m_s": "1/s", "m_u/m_s": "-", "k_u/m_s": "1/s^2",
    "m_s": "kg", "m_u": "kg", "k_s": "N/m", "k_u": "N/m", "c_s": "N s/m",
    "actuator_hz": "Hz", "actuator_zeta": "-", "actuator_velocity_limit": "m/s", "friction_n": "N",
    "damper_asymmetry": "-", "spring_cubic": "1/m^2", "tire_preload_scale": "-", "highpass_hz": "Hz",
    "lowpass_hz": "Hz", "noise_rms_g": "G", "delay_samples": "samples",
}
#: the documented ranges of the rig effects a lab's rig may have (docs/fit_rig.md); ``draw_effects``
#: draws from them (log-uniform for the positive scales) and the fit's extra starts too.
EFFECT_RANGES = {
    "actuator_hz": (90.0, 250.0),
    "actuator_zeta": (0.5, 0.9),
    "delay_samples": (0, 4),
    "friction_n": (2.0 * LBF_N, 10.0 * LBF_N),  # "< 10 lbf" (§3.4.2)
    "damper_asymmetry": (0.1, 0.5),
    "spring_cubic": (100.0, 1000.0),
    "noise_rms_g": (0.001, 0.01),
}
#: a fitted effect without a documented range: its plausible range, this factor either side of the prior
PRIOR_FACTOR = 1.5


def fixed_range(name: str, prior: float) -> float:
    """How far a parameter held at ``prior`` may be from the truth, as a relative change of its
    value: the farther end of its documented range (:data:`EFFECT_RANGES`; else the prior
    ÷/× :data:`PRIOR_FACTOR`) from the prior, ``max(|lo/prior − 1|, |hi/prior − 1|)`` [-]
    (spring_cubic at 400 with the range 100..1000: 1.5)."""
    lo, hi = EFFECT_RANGES.get(name, (prior / PRIOR_FACTOR, prior * PRIOR_FACTOR))
    return float(max(abs(lo / prior - 1.0), abs(hi / prior - 1.0)))



# --------------------------------------------------------------------------- data


def load_logs(paths: Sequence, states=("identify",)) -> list[Recording]:
    """The identification stretch of each rig log (a file or a run folder), the drive aligned
    to the accelerations (:func:`qcar_jax.studies.fit.load_rig_log`, the rig's one-sample
    command delay). Errors name the log; all logs must share one sample rate."""
    if not paths:
        raise ValueError("LOG_DIR: give at least one rig log (a qcar rig run folder or its rig.log)")
    recs = []
    for p in paths:
        p = os.fspath(p)
        if not os.path.exists(p):
            raise FileNotFoundError(f"LOG_DIR {p!r}: no such file or folder")
        if os.path.isdir(p) and not os.path.exists(os.path.join(p, "rig.log")):
            raise FileNotFoundError(f"LOG_DIR {p!r}: the folder holds no rig.log (a qcar rig --log folder)")
        try:
            recs.append(fit_plant_lib.load_rig_log(p, input_delay=1, states=tuple(states)))
        except ValueError as exc:  # (fit-plant names its argument DATA; here it is LOG_DIR)
            msg = str(exc).replace("neither a .csv file nor a rig log", "not a readable rig log")
            raise ValueError("LOG_DIR " + msg[5:] if msg.startswith("DATA ") else msg) from None
    fs = recs[0].fs
    for r in recs[1:]:
        if r.fs != fs:
            raise ValueError(f"LOG_DIR {r.source!r}: sample rate {r.fs:g} Hz differs from {recs[0].source!r}'s {fs:g} Hz")
    return recs


def segments(recs: Sequence[Recording], segment_s: float, warmup_s: float, max_delay: int):
    """Cut the recordings into ``(n_seg, warm + seg)`` windows: ``u`` for each candidate delay
    ``(max_delay + 1, n_seg, L)`` [m/s] (the drive shifted by d samples, zeros before the
    start), ``y`` ``(n_seg, L, 2)`` [G]. Windows start at rest (the first ``warm`` samples are
    not scored)."""
    fs = recs[0].fs
    seg, warm = int(round(segment_s * fs)), int(round(warmup_s * fs))
    us, ys = [], []
    for r in recs:
        n = r.accel_g.shape[0]
        shifted = [np.concatenate([np.zeros(d), r.road_velocity_m_s[: n - d]]) for d in range(max_delay + 1)]
        for start in range(0, n - warm - seg + 1, seg):
            sl = slice(start, start + warm + seg)
            us.append([s[sl] for s in shifted])
            ys.append(r.accel_g[sl])
    if not us:
        need = (warm + seg) / fs
        raise ValueError(f"LOG_DIR: the identification stretch is too short: need at least {need:g} s "
                         f"(--segment-s {segment_s:g} + --warmup-s {warmup_s:g}), got {max(r.accel_g.shape[0] for r in recs) / fs:g} s")
    return np.transpose(np.asarray(us), (1, 0, 2)), np.asarray(ys), warm


# --------------------------------------------------------------------------- parameters


@dataclasses.dataclass(frozen=True)
class Layout:
    """The parameter vector: names (linear ratios, then effect values), which are free, the
    prior (start / fixed) values, the fixed scale, the effect switches."""

    names: tuple
    prior: np.ndarray  # (n,) physical values
    free: np.ndarray  # (n,) bool
    fix: tuple
    structure: dict  # every effect field (switches, options, constants)
    log_lo: np.ndarray = None  # (n,) log of the lower / upper bounds
    log_hi: np.ndarray = None

    def clip(self, theta):
        """``theta`` (..., n) log-parameters projected into the bounds."""
        return np.clip(theta, self.log_lo, self.log_hi)


def _structure(effects) -> dict:
    """The effect switches and constants the fit uses (a preset name, a mapping, or None =
    rig_like). Sensor noise is added afterwards (the fitted simulation is noise-free) and the
    transport delay is a shift of the data, so both are off in the simulated structure."""
    eff = resolve_effects("rig_like" if effects is None else effects)
    if not any(eff[k] for k in FLAG_DEFAULTS):
        raise ValueError("--effects: every effect is off; use qcar fit-plant for the linear plant")
    return eff


def make_layout(structure: dict, ratios: Mapping, fix, fs: float, free_effects=None) -> Layout:
    names = list(LINEAR_RATIOS)
    prior = [float(ratios[k]) for k in LINEAR_RATIOS]
    for k, switch in EFFECT_PARAMETERS.items():
        if structure[switch]:
            if k == "actuator_velocity_limit" and not math.isfinite(float(structure[k])):
                continue
            names.append(k)
            prior.append(float(structure[k]))
    free = np.array([n in LINEAR_RATIOS or free_effects is None or n in free_effects for n in names])
    bx = np.log(np.asarray([bounds(n, fs, v) for n, v in zip(names, prior)]))
    prior = np.clip(np.asarray(prior, float), np.exp(bx[:, 0]), np.exp(bx[:, 1]))
    return Layout(tuple(names), prior, free, fix, structure, bx[:, 0], bx[:, 1])


# --------------------------------------------------------------------------- the simulation


def _make_window_jacobian(layout: Layout, fs: float, warm: int):
    """The one compiled function of the fit: ``win_jac(thetas (K, n), u (K, L), y (K, L, 2))
    -> (r (K, L − warm, 2), J (K, L − warm, 2, n))``, the scored residual twin − measured [G]
    of each window under its own log-parameters and its Jacobian (forward mode: n tangents
    through the scan, no stored history). Also ``predict(theta, u (K, L)) -> (K, L, 2)``."""
    import jax
    import jax.numpy as jnp

    from qcar_jax.plant import QuarterCarParams
    from qcar_jax.sim.effects import RigEffects, make_rig

    names = layout.names
    base = {k: v for k, v in layout.structure.items() if k != "preset"}
    base.update(sensor_noise=False, delay_samples=0)
    eff0 = RigEffects(**base)

    def predict_one(theta, u):
        vals = {n: jnp.exp(theta[i]) for i, n in enumerate(names)}
        p = QuarterCarParams(**linear_params({k: vals[k] for k in LINEAR_RATIOS}, layout.fix))
        eff = eff0.replace(**{k: v for k, v in vals.items() if k not in LINEAR_RATIOS})
        rig = make_rig(p, eff, fs, dtype=u.dtype)
        return jax.lax.scan(lambda st, uk: rig.step(st, uk), rig.state0, u)[1]

    def residual_one(theta, u, y):
        return (predict_one(theta, u) - y)[warm:]

    def jac_one(theta, u, y):
        r, pushed = jax.linearize(lambda t: residual_one(t, u, y), theta)
        J = jax.vmap(pushed, in_axes=1, out_axes=-1)(jnp.eye(theta.shape[0], dtype=theta.dtype))
        return r, J

    win_jac = jax.jit(jax.vmap(jac_one))
    predict = jax.jit(jax.vmap(predict_one, in_axes=(None, 0)))
    return win_jac, predict


class _Windows:
    """The scored windows in chunks of ``K`` (the compiled batch; the last chunk padded with
    zero weight), evaluated through ``win_jac``."""

    def __init__(self, win_jac, u_all, y_all, w, K: int, dtype):
        import jax.numpy as jnp

        self.win_jac, self.u_all, self.y, self.w, self.K, self.dtype = win_jac, u_all, y_all, w, K, dtype
        self.jnp = jnp

    def evaluate(self, thetas, delays, idx, need_jac=True):
        """Residual ``(m, S, 2)`` [G] and Jacobian ``(m, S, 2, n)`` of windows ``idx`` under
        ``thetas (m, n)`` with candidate delays ``delays (m,)``, in chunks of K."""
        jnp = self.jnp
        rs, Js = [], []
        m = len(idx)
        for c in range(0, m, self.K):
            sel = list(range(c, min(c + self.K, m)))
            pad = self.K - len(sel)
            sel_full = sel + [sel[-1]] * pad
            th = jnp.asarray(np.asarray(thetas)[sel_full], self.dtype)
            u = jnp.asarray(self.u_all[np.asarray(delays)[sel_full], np.asarray(idx)[sel_full]], self.dtype)
            y = jnp.asarray(self.y[np.asarray(idx)[sel_full]], self.dtype)
            r, J = self.win_jac(th, u, y)
            rs.append(np.asarray(r)[: len(sel)])
            if need_jac:
                Js.append(np.asarray(J)[: len(sel)])
        return np.concatenate(rs), (np.concatenate(Js) if need_jac else None)

    def normal_equations(self, theta, delay, idx, ws=None):
        """Loss ``Σ_c mean((r_c w_c)²)``, gradient and Gauss-Newton matrix of it for one theta."""
        ws = self.w if ws is None else ws
        r, J = self.evaluate(np.repeat(np.asarray(theta)[None], len(idx), 0), np.full(len(idx), delay), idx)
        n_s = r.shape[0] * r.shape[1]
        rw = (r * ws).reshape(-1) / math.sqrt(n_s)
        Jw = (J * ws[:, None]).reshape(-1, J.shape[-1]) / math.sqrt(n_s)
        return float(rw @ rw), 2.0 * Jw.T @ rw, 2.0 * Jw.T @ Jw, r


def _adam_explore(windows: _Windows, layout: Layout, lanes: np.ndarray, delays, window_index: int, free, steps: int, lr: float):
    """Multi-start exploration with optax Adam: every lane (start) on the same window, its
    gradient from the window Jacobian (``2 Jᵀ r``, forward mode). Returns the final lanes and
    their loss history ``(steps + 1, n_lanes)``."""
    import optax

    opt = optax.adam(optax.cosine_decay_schedule(lr, max(steps, 1), alpha=0.1))
    th = np.asarray(lanes, float)
    state = opt.init(th)
    mask = np.asarray(free, float)
    hist = []
    idx = np.full(len(th), window_index)
    for it in range(steps + 1):
        r, J = windows.evaluate(th, delays, idx, need_jac=it < steps)
        rw = r * windows.w
        hist.append(np.sum(np.mean(rw * rw, axis=1), axis=-1))
        if it == steps:
            break
        g = 2.0 * np.einsum("msc,mscn->mn", rw * windows.w, J) / r.shape[1]
        g = np.where(np.isfinite(g), g, 0.0) * mask
        upd, state = opt.update(g, state, th)
        th = layout.clip(np.asarray(optax.apply_updates(th, upd)))
    return th, np.asarray(hist)


def _levenberg_marquardt(windows: _Windows, layout: Layout, theta, delay, idx, free, iterations: int, tol: float = 1e-5):
    """Damped Gauss-Newton on the free log-parameters; returns theta and the loss history."""
    theta = np.asarray(theta, float).copy()
    fi = np.flatnonzero(free)
    loss, g, H, _ = windows.normal_equations(theta, delay, idx)
    hist, lam = [loss], 1e-3
    if not math.isfinite(loss):
        return theta, np.asarray(hist)
    for _ in range(iterations):
        Hf, gf = H[np.ix_(fi, fi)], g[fi]
        d = np.diag(Hf).copy()
        d[d <= 0] = 1.0
        accepted = False
        for _try in range(6):
            try:
                step = -np.linalg.solve(Hf + lam * np.diag(d), gf)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            step = np.clip(step, -1.0, 1.0)  # at most a factor e per iteration
            cand = theta.copy()
            cand[fi] += step
            cand = layout.clip(cand)
            l2, g2, H2, _ = windows.normal_equations(cand, delay, idx)
            if math.isfinite(l2) and l2 < loss:
                theta, g, H = cand, g2, H2
                accepted = True
                improvement = (loss - l2) / max(loss, 1e-300)
                loss = l2
                lam = max(lam / 5, 1e-9)
                break
            lam *= 10
        hist.append(loss)
        if not accepted or improvement < tol:
            break
    return theta, np.asarray(hist)


@dataclasses.dataclass(frozen=True)
class Uncertainty:
    """The free log-parameters' spread at the fit (index ``j`` over ``free``).

    ``cov`` (nf, nf) the noise covariance; ``std_noise`` its diagonal's root; ``bias`` (nf, nx)
    ``∂θ_free / ∂(Δx/x)``: the shift of the free log-parameters (the weighted least-squares
    minimiser, linearised: ``−(J_fᵀWJ_f)⁻¹J_fᵀWJ_x``) per relative change of each fixed one
    (``fixed`` their indices, ``ranges`` their :func:`fixed_range`); ``shift = |bias|·range``;
    ``std_fixed = √Σ_x shift²``, ``std_total = √(std_noise² + std_fixed²)``."""

    cov: np.ndarray
    std_noise: np.ndarray
    bias: np.ndarray
    fixed: np.ndarray
    ranges: np.ndarray
    residual: np.ndarray
    tau: float

    @property
    def shift(self) -> np.ndarray:
        return np.abs(self.bias) * self.ranges[None, :]

    @property
    def std_fixed(self) -> np.ndarray:
        return np.sqrt(np.sum(self.shift**2, axis=1))

    @property
    def std_total(self) -> np.ndarray:
        return np.sqrt(self.std_noise**2 + self.std_fixed**2)

    def dominant(self, j: int):
        """``(index, shift)`` of the fixed parameter that moves free parameter ``j`` most, or None."""
        if not self.fixed.size:
            return None
        k = int(np.argmax(self.shift[j]))
        return int(self.fixed[k]), float(self.shift[j, k])


def _uncertainty(windows: _Windows, layout: Layout, theta, delay, idx, free) -> Uncertainty:
    """Noise covariance of the free log-parameters (Gauss-Newton curvature of the noise-whitened
    residual over windows ``idx``, inflated by the residual's integrated autocorrelation time)
    and their bias from the fixed effect parameters (the same Jacobian: its columns of the
    fixed parameters, under the fit's own channel weights)."""
    r, J = windows.evaluate(np.repeat(np.asarray(theta)[None], len(idx), 0), np.full(len(idx), delay), idx)
    sigma = np.sqrt(np.mean(r**2, axis=(0, 1)))
    sigma = np.where(sigma > 0, sigma, 1.0)
    fi = np.flatnonzero(free)
    xi = np.asarray([i for i in np.flatnonzero(~np.asarray(free)) if layout.names[i] not in LINEAR_RATIOS], int)
    Jw = (J[..., fi] / sigma[:, None]).reshape(-1, fi.size)
    tau = max(_autocorrelation_time(r[:, :, c]) for c in range(2))
    JtJ = Jw.T @ Jw
    # a direction the data do not see (a zero column: no lift-off in the log) gets a huge variance
    ridge = 1e-12 * max(float(np.max(np.diag(JtJ))), 1e-300)
    cov = np.linalg.inv(JtJ + ridge * np.eye(fi.size)) * tau
    # the bias: the fit minimises the residual weighted by windows.w per channel
    rows = int(np.prod(J.shape[:-1]))
    Jf = (J[..., fi] * windows.w[:, None]).reshape(rows, fi.size)
    Jx = (J[..., xi] * windows.w[:, None]).reshape(rows, xi.size)
    H = Jf.T @ Jf
    H = H + 1e-12 * max(float(np.max(np.diag(H))), 1e-300) * np.eye(fi.size)
    bias_log = -np.linalg.solve(H, Jf.T @ Jx) if xi.size else np.zeros((fi.size, 0))  # per unit log-change of x
    ranges = np.asarray([fixed_range(layout.names[i], float(np.exp(theta[i]))) for i in xi], float)
    # per relative change of x (∂/∂(Δx/x) = ∂/∂log x at the prior): linear in the fixed value
    return Uncertainty(cov, np.sqrt(np.clip(np.diag(cov), 0, None)), bias_log, xi, ranges, r, tau)


def _autocorrelation_time(r: np.ndarray, max_lag: int = 200) -> float:
    """``1 + 2 Σ ρ(k)`` of the residual ``r`` ``(n_seg, n)`` (summed while ρ stays positive)."""
    r = r - r.mean(axis=1, keepdims=True)
    var = np.mean(r * r)
    if not var > 0:
        return 1.0
    tau = 1.0
    for k in range(1, min(max_lag, r.shape[1] // 4)):
        rho = np.mean(r[:, k:] * r[:, :-k]) / var
        if rho <= 0.02:
            break
        tau += 2.0 * rho
    return float(tau)


def _sensor_gain(structure: dict, values: Mapping, fs: float) -> float:
    """``√(Σ h²)`` of the sensor filters' impulse response: rms out per unit-rms white noise in."""
    import scipy.signal as ss

    from qcar_jax.common.effects_numpy import butter_sections

    sos = []
    if structure["lowpass_order"]:
        sos.append(butter_sections(int(structure["lowpass_order"]), float(values.get("lowpass_hz", structure["lowpass_hz"])), fs, "low"))
    if structure["highpass_order"]:
        sos.append(butter_sections(int(structure["highpass_order"]), float(values.get("highpass_hz", structure["highpass_hz"])), fs, "high"))
    if not sos:
        return 1.0
    h = ss.sosfilt(np.concatenate(sos), np.r_[1.0, np.zeros(int(20 * fs) - 1)])
    return float(np.sqrt(np.sum(h * h)))


def draw_effects(rng: np.random.Generator, structure=None) -> dict:
    """Effect values drawn at random within :data:`EFFECT_RANGES` (log-uniform for the
    positive scales; the delay uniform over its integers), on ``structure`` (default rig_like):
    the unknown rig of a test."""
    eff = {k: v for k, v in resolve_effects("rig_like" if structure is None else structure).items()}
    for k, (lo, hi) in EFFECT_RANGES.items():
        if k == "delay_samples":
            eff[k] = int(rng.integers(lo, hi + 1))
        else:
            eff[k] = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    eff["sensor_noise"] = True
    return eff


@dataclasses.dataclass(frozen=True)
class RigFit:
    """Outcome of :func:`fit_rig`.

    ``params`` m_s, m_u, k_s, k_u, c_s [SI]; ``ratios`` the four identifiable combinations;
    ``effects`` every effect field (the twin's ``plant.effects``); ``parameters`` per name
    ``{value, std, rel_std, unit, status ("fitted" | "fixed"), reason}``; ``residual`` per
    channel ``{rms_g, pct}``; ``delay_losses`` the final loss of each candidate delay;
    ``loss_history`` of the best start; ``seconds`` wall time; ``info`` the rest (logs,
    segments, starts, autocorrelation time)."""

    params: dict
    ratios: dict
    effects: dict
    parameters: dict
    residual: dict
    delay_losses: dict
    loss_history: np.ndarray
    seconds: float
    info: dict
    traces: dict  # measured / twin responses of the first scored segment, for the report

    @property
    def identifiable(self) -> list[str]:
        return [k for k, v in self.parameters.items() if v["status"] == "fitted"]

    @property
    def fixed(self) -> list[str]:
        return [k for k, v in self.parameters.items() if v["status"] == "fixed"]


def fit_rig(recs: Sequence[Recording], *, effects=None, fix=("total_mass", THESIS_CORNER_MASS_KG),
            max_delay: int = 4, starts: int = 2, adam_steps: int = 10, lr: float = 0.05, screen_iterations: int = 6,
            lm_iterations: int = 30,
            finalists: int = 2, segment_s: float = 4.0, warmup_s: float = 1.0, batch: int = 6,
            max_rel_std: float = 0.03, hold: Sequence[str] = (), seed: int = 0, progress=None) -> RigFit:
    """Fit the rig-like plant to recordings (see the module docstring).

    Args:
      recs: from :func:`load_logs` (one sample rate).
      effects: the structure: which effects exist, the filter orders, the model constants and
        the prior values (a preset name or a mapping as ``plant.effects``; default rig_like).
      fix: the scale the data cannot determine, ``(name, value)`` as ``qcar fit-plant --fix``.
      max_delay: candidate transport delays 0..max_delay [samples] (beyond the protocol's one).
      starts: starts per candidate delay (the first from the prior, the others drawn within
        :data:`EFFECT_RANGES`), explored with ``adam_steps`` of optax Adam (peak learning rate
        ``lr``, cosine decay) on one window; each delay's best start then takes
        ``screen_iterations`` of Levenberg-Marquardt on ``batch`` windows spread over the data,
        the ``finalists`` best up to ``lm_iterations`` more, and the best of those is kept.
      segment_s, warmup_s: scored / unscored (from rest) length of the windows [s].
      max_rel_std: a free parameter whose total relative standard deviation (the noise's and the
        fixed parameters' over their plausible range, see the module docstring) exceeds this is fixed.
      hold: effect parameters (of :data:`EFFECT_PARAMETERS`) held at the structure's value, not
        fitted (known from a data sheet, say); they bias the fitted ones like any fixed one.
      progress: optional ``callable(str)`` told what the fit is doing.
    """
    import jax

    t0 = time.perf_counter()
    say = progress or (lambda msg: None)
    fix = fit_plant_lib.check_fix(fix)
    for name, v, lo in (("max_delay", max_delay, 0), ("starts", starts, 1), ("adam_steps", adam_steps, 0),
                        ("lm_iterations", lm_iterations, 1), ("finalists", finalists, 1), ("batch", batch, 1)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    fs = recs[0].fs
    structure = _structure(effects)
    hold = tuple(hold)
    for name in hold:
        if name not in EFFECT_PARAMETERS:
            raise ValueError(f"hold: {name!r} is not an effect parameter of the fit; allowed: {', '.join(EFFECT_PARAMETERS)}")
    if not jax.config.jax_enable_x64:
        raise ValueError("fit_rig needs float64: call jax.config.update('jax_enable_x64', True) before any array "
                         "(qcar fit-rig does)")
    dtype = np.float64

    # the linear quarter car first (the start of the four ratios), behind the input lag that fits best
    longest = max(recs, key=lambda r: r.accel_g.shape[0])
    ratios0, lin_err = _linear_start(longest, fix)
    layout = make_layout(structure, ratios0, fix, fs, None if not hold else [n for n in EFFECT_PARAMETERS if n not in hold])
    say(f"linear start: FRF misfit {lin_err[0]:.2f} % / {lin_err[1]:.2f} % (sprung / unsprung)")

    u_all, y_all, warm = segments(recs, segment_s, warmup_s, max_delay)
    n_seg = y_all.shape[0]
    K = min(batch, n_seg)
    pick = np.unique(np.round(np.linspace(0, n_seg - 1, K)).astype(int))
    w = 1.0 / np.sqrt(np.mean(y_all[:, warm:, :] ** 2, axis=(0, 1)))
    win_jac, predict = _make_window_jacobian(layout, fs, warm)
    windows = _Windows(win_jac, u_all, y_all, w, K, dtype)

    # multi-start: every candidate delay x starts (the prior, then draws within the documented ranges)
    rng = np.random.default_rng(seed)
    th_prior = np.log(layout.prior)
    lanes, delays = [], []
    for d in range(max_delay + 1):
        for k in range(starts):
            th = th_prior.copy()
            if k:
                for i, n in enumerate(layout.names):
                    if n in EFFECT_RANGES and layout.free[i]:  # (a held parameter stays at its value)
                        lo, hi = EFFECT_RANGES[n]
                        th[i] = rng.uniform(np.log(lo), np.log(hi))
            lanes.append(th)
            delays.append(d)
    say(f"exploring {len(lanes)} starts (delays 0..{max_delay} x {starts}) with {adam_steps} Adam steps")
    th_lanes, hist = _adam_explore(windows, layout, np.asarray(lanes), delays, int(pick[len(pick) // 2]), layout.free, adam_steps, lr)
    final = np.where(np.isfinite(hist[-1]), hist[-1], np.inf)
    delays = np.asarray(delays)
    # every candidate delay: its best start, a few Levenberg-Marquardt steps on the descent windows
    # (the delay trades against the actuator's lag: only a fit tells them apart), then the best
    # ``finalists`` to convergence
    screened = []
    for d in range(max_delay + 1):
        j = int(np.flatnonzero(delays == d)[np.argmin(final[delays == d])])
        th_d, h_d = _levenberg_marquardt(windows, layout, th_lanes[j], d, pick, layout.free, screen_iterations)
        screened.append((h_d[-1], d, th_d, np.concatenate([hist[:, j], h_d])))
        say(f"delay {d}: loss {h_d[-1]:.4g} after {h_d.size - 1} Levenberg-Marquardt iterations")
    delay_losses = {int(d): float(l) for l, d, _, _ in screened}
    finals = []
    ranked = sorted(screened, key=lambda f: f[0])
    # the runners-up go on only when they are close (a delay 3x worse after screening never wins)
    for l, d, th_d, h_d in [f for f in ranked[:finalists] if f[0] <= 3.0 * ranked[0][0]]:
        th_f, h_f = _levenberg_marquardt(windows, layout, th_d, d, pick, layout.free, lm_iterations)
        finals.append((h_f[-1], d, th_f, np.concatenate([h_d, h_f])))
        delay_losses[int(d)] = float(h_f[-1])
        say(f"delay {d}: loss {h_f[-1]:.4g} after {h_f.size - 1} more iterations")
    loss, delay, theta, history = min(finals, key=lambda f: f[0])
    if delay == max_delay and max_delay > 0:
        say(f"the best delay is the largest candidate ({max_delay} samples): the rig's may be longer (raise --max-delay)")
    history = [history]

    # identifiability: fix the worst-determined free parameter while its total relative std (the
    # noise's and what the fixed parameters over their plausible range can shift it) is too large
    free = layout.free.copy()
    reasons = {}
    all_idx = np.arange(n_seg)
    while True:
        unc = _uncertainty(windows, layout, theta, delay, all_idx, free)
        fi = np.flatnonzero(free)
        tot, noise_rel = unc.std_total, unc.std_noise
        cand = [(float(tot[j]), int(i)) for j, i in enumerate(fi) if layout.names[i] not in LINEAR_RATIOS]
        worst = max(cand) if cand else (0.0, None)  # (ties: the later parameter; deterministic)
        if worst[1] is None or worst[0] <= max_rel_std:
            break
        # the worst one; with it every one the data plainly do not see (noise rel. std > 1: e.g. no lift-off in the log)
        pos = {int(i): j for j, i in enumerate(fi)}
        out = [i for r, i in cand if noise_rel[pos[i]] > 1.0] or [worst[1]]
        theta = theta.copy()
        for i in out:
            j = pos[i]
            name = layout.names[i]
            free[i] = False
            at = f"fixed at the prior {layout.prior[i]:.6g} {UNITS[name]}"
            if noise_rel[j] > max_rel_std:
                reasons[name] = f"not identifiable from these data (relative std {noise_rel[j]:.3g} > {max_rel_std:g}); {at}"
            else:
                k, sh = unc.dominant(j)
                reasons[name] = (f"shifted by up to {100 * sh:.3g} % by {layout.names[k]}, fixed at its prior "
                                 f"{np.exp(theta[k]):.6g} {UNITS[layout.names[k]]} (total relative std {tot[j]:.3g} = noise "
                                 f"{noise_rel[j]:.3g} and fixed parameters {unc.std_fixed[j]:.3g}, > {max_rel_std:g}); {at}")
            say(f"fixed {name}: {reasons[name]}")
            theta[i] = th_prior[i]
        theta, h = _levenberg_marquardt(windows, layout, theta, delay, pick, free, screen_iterations)
        history.append(h)
    cov, r0, tau = unc.cov, unc.residual, unc.tau
    fi = np.flatnonzero(free)
    std_full = np.full(len(layout.names), np.nan)
    std_full[fi] = unc.std_total
    noise_full = np.full(len(layout.names), np.nan)
    noise_full[fi] = unc.std_noise
    fixed_full = np.full(len(layout.names), np.nan)
    fixed_full[fi] = unc.std_fixed
    dominant_full = {int(i): unc.dominant(j) for j, i in enumerate(fi)}
    final = np.asarray([loss])
    vals = {n: float(np.exp(theta[i])) for i, n in enumerate(layout.names)}
    ratios = {k: vals[k] for k in LINEAR_RATIOS}
    params = {k: float(v) for k, v in linear_params(ratios, fix).items()}
    gain = _sensor_gain(structure, vals, fs)
    rms_res = np.sqrt(np.mean(r0**2, axis=(0, 1)))
    rms_y = np.sqrt(np.mean(y_all[:, warm:, :] ** 2, axis=(0, 1)))
    noise = rms_res / gain

    fixed_names = [layout.names[i] for i in unc.fixed]

    def spread(value, rel_total, rel_noise, rel_fixed, dom, sens):
        return {"std": value * rel_total, "rel_std": rel_total, "std_noise": value * rel_noise, "std_fixed": value * rel_fixed,
                "dominant_fixed": None if dom is None or not dom[1] > 0 else {"name": dom[0], "rel_shift": dom[1]},
                # d log(value) / d(Δx/x) of each fixed effect parameter x: the linearised bias per relative error of x
                "sensitivity_to_fixed": {x: float(b) for x, b in zip(fixed_names, sens)}}

    parameters = {}
    pos_all = {int(i): j for j, i in enumerate(fi)}
    for i, n in enumerate(layout.names):
        fitted = bool(free[i])
        d = dominant_full.get(i)
        sp = (spread(vals[n], float(std_full[i]), float(noise_full[i]), float(fixed_full[i]),
                     None if d is None else (layout.names[d[0]], d[1]), unc.bias[pos_all[i]]) if fitted
              else {"std": None, "rel_std": None, "std_noise": None, "std_fixed": None, "dominant_fixed": None,
                    "sensitivity_to_fixed": None})
        parameters[n] = {"value": vals[n], **sp, "unit": UNITS[n], "status": "fitted" if fitted else "fixed",
                         "reason": "" if fitted else reasons.get(n, f"held at the given value {vals[n]:.6g} {UNITS[n]} (hold)")}
    # the physical parameters: their spread from the ratios' (delta method, in log space): the noise
    # covariance, and each fixed parameter's shift of the ratios carried through the same Jacobian
    lin_idx = [layout.names.index(k) for k in LINEAR_RATIOS]
    pos = {int(i): j for j, i in enumerate(fi)}
    lin_pos = [pos[i] for i in lin_idx]
    cov_lin = cov[np.ix_(lin_pos, lin_pos)]
    Jp = _log_jacobian(ratios, fix)
    std_p = np.sqrt(np.clip(np.diag(Jp @ cov_lin @ Jp.T), 0, None))
    sens_p = Jp @ unc.bias[lin_pos]  # (5, n_fixed)
    shift_p = np.abs(sens_p) * unc.ranges[None, :]
    fixed_p = np.sqrt(np.sum(shift_p**2, axis=1))
    for j, k in enumerate(("m_s", "m_u", "k_s", "k_u", "c_s")):
        dom = None
        if unc.fixed.size:
            m = int(np.argmax(shift_p[j]))
            dom = (layout.names[unc.fixed[m]], float(shift_p[j, m]))
        tot = float(math.hypot(std_p[j], fixed_p[j]))
        parameters[k] = {"value": params[k], **spread(params[k], tot, float(std_p[j]), float(fixed_p[j]), dom, sens_p[j]), "unit": UNITS[k],
                         "status": "fitted", "reason": f"from the four ratios and {fix[0]} = {fix[1]:g} (fixed)"}
    none = {"std": None, "rel_std": None, "std_noise": None, "std_fixed": None, "dominant_fixed": None, "sensitivity_to_fixed": None}
    parameters["delay_samples"] = {"value": delay, **none, "unit": "samples", "status": "fitted",
                                   "reason": "best of the candidate delays 0.." + str(max_delay)
                                   + (" (the largest candidate: raise --max-delay to be sure)" if delay == max_delay and max_delay else "")}
    parameters["noise_rms_g"] = {"value": [float(x) for x in noise], **none, "unit": "G",
                                 "status": "fitted", "reason": "residual rms / sqrt(sum h^2) of the sensor filters"}
    for k in CONSTANTS:
        parameters[k] = {"value": float(structure[k]), **none, "unit": "", "status": "fixed",
                         "reason": "model constant (smoothing width / sensor range), never fitted"}

    eff = {k: structure[k] for k in list(FLAG_DEFAULTS) + list(OPTION_DEFAULTS)}
    eff.update({k: float(structure[k]) for k in VALUE_DEFAULTS if k != "noise_rms_g"})
    eff.update({k: vals[k] for k in vals if k not in LINEAR_RATIOS})
    eff.update(delay_samples=int(delay), sensor_noise=True, noise_rms_g=[float(x) for x in noise])

    yhat = np.asarray(predict(np.asarray(theta, dtype), np.asarray(u_all[delay, :1], dtype)))[0]
    traces = {"measured": y_all[0], "twin": yhat, "warm": warm, "fs": fs}
    return RigFit(
        params=params, ratios=ratios, effects=eff, parameters=parameters,
        residual={c: {"rms_g": float(rms_res[j]), "pct": float(100 * rms_res[j] / rms_y[j])} for j, c in enumerate(("sprung", "unsprung"))},
        delay_losses=delay_losses, loss_history=np.concatenate(history), seconds=time.perf_counter() - t0,
        info={"logs": [os.path.abspath(r.source) for r in recs], "fs": fs, "n_samples": int(sum(r.accel_g.shape[0] for r in recs)),
              "segments": int(n_seg), "descent_segments": int(pick.size), "segment_s": segment_s, "warmup_s": warmup_s,
              "starts": len(lanes), "adam_steps": adam_steps, "autocorrelation_samples": tau, "fix": {fix[0]: fix[1]},
              "linear_start": ratios0, "loss": float(np.min(final))},
        traces=traces,
    )


def _linear_start(rec: Recording, fix, max_lag: int = 12):
    """The four ratios of a linear quarter car as a start, and its FRF misfit [%] per channel.

    The rig's delay and the actuator's and sensor filters' lags make the measured FRF (H1) a
    delayed quarter car: for each lag 0..``max_lag`` samples the lag is taken out of the
    phase and ``qcar fit-plant``'s frequency-domain fit (:func:`~qcar_jax.studies.fit.initial_guess`,
    Sanathanan–Koerner) is made; the lag whose model fits the FRF best is kept. Numpy only."""
    u, y, fs = rec.road_velocity_m_s, rec.accel_g, rec.fs
    f, H, coh = fit_plant_lib.h1_estimate(u, y, fs)
    sel = (f > 0) & (f < 0.45 * fs) & np.all(coh >= 0.9, axis=1)
    best = None
    for lag in range(max_lag + 1):
        Hc = H * np.exp(2j * np.pi * f * lag / fs)[:, None]
        try:
            p = fit_plant_lib.initial_guess(f, Hc, coh, fs, fix)
        except ValueError:
            continue
        from qcar_jax.common.plant_numpy import continuous_ss, discretize

        A, B, C, D = discretize(continuous_ss(p.as_dict()), fs, "tustin")
        z = np.exp(2j * np.pi * f[sel] / fs)
        Hm = np.stack([(C[i] @ np.linalg.solve(zk * np.eye(4) - A, B[:, 0]) + D[i, 0]) for zk in z for i in range(2)]).reshape(-1, 2)
        err = 100 * np.sqrt(np.sum(np.abs(Hm - Hc[sel]) ** 2, axis=0) / np.sum(np.abs(Hc[sel]) ** 2, axis=0))
        if np.all(np.isfinite(err)) and (best is None or err.sum() < best[1].sum()):
            best = (p, err)
    if best is None:
        raise ValueError("LOG_DIR: the identification data do not excite the plant enough for a fit "
                         "(too few frequencies with coherence >= 0.9)")
    return fit_plant_lib.identifiable_ratios(best[0]), best[1]


def _log_jacobian(ratios: Mapping, fix, h: float = 1e-6) -> np.ndarray:
    """``∂ log(m_s, m_u, k_s, k_u, c_s) / ∂ log(ratios)`` ``(5, 4)`` (central differences)."""
    names = ("m_s", "m_u", "k_s", "k_u", "c_s")
    J = np.zeros((5, 4))
    for j, k in enumerate(LINEAR_RATIOS):
        up = dict(ratios, **{k: ratios[k] * math.exp(h)})
        dn = dict(ratios, **{k: ratios[k] * math.exp(-h)})
        pu, pd = linear_params(up, fix), linear_params(dn, fix)
        J[:, j] = [(math.log(pu[n]) - math.log(pd[n])) / (2 * h) for n in names]
    return J


# --------------------------------------------------------------------------- outputs


def twin_document(res: RigFit) -> dict:
    """The content of ``twin.yaml``: ``plant`` (the sweep's ``plant:`` schema, with ``effects``),
    each parameter's uncertainty, what was fixed and why, the residual per channel, the fit."""
    plant = {"preset": None, **{k: float(v) for k, v in res.params.items()}, "method": "tustin", "input_delay_samples": 1,
             "effects": {"preset": "ideal", **{k: _plain(v) for k, v in res.effects.items()}}}
    unc = {k: {kk: _plain(vv) for kk, vv in v.items()
               if kk in ("value", "std", "rel_std", "std_noise", "std_fixed", "dominant_fixed", "unit")}
           for k, v in res.parameters.items() if v["status"] == "fitted"}
    return {
        "schema": TWIN_SCHEMA,
        "plant": plant,
        "uncertainty": unc,
        "fixed": {k: v["reason"] for k, v in res.parameters.items() if v["status"] == "fixed"},
        "residual": res.residual,
        "fit": {**{k: _plain(v) for k, v in res.info.items()}, "delay_losses": {int(k): float(v) for k, v in res.delay_losses.items()},
                "seconds": round(float(res.seconds), 2)},
    }


def write_twin(res: RigFit, out: str) -> tuple[str, str]:
    """Write ``out`` (``twin.yaml``), the report beside it (``fit.md``, ``fit.png``; for another
    name ``<name>.fit.md`` / ``.png``), each atomically. Returns the report's two paths."""
    import yaml

    from qcar_jax.common.io import atomic_path, write_text_atomic

    folder = os.path.dirname(os.path.abspath(out))
    base = os.path.splitext(os.path.basename(out))[0]
    md = os.path.join(folder, "fit.md" if base == "twin" else f"{base}.fit.md")
    png = os.path.join(folder, "fit.png" if base == "twin" else f"{base}.fit.png")
    fig = report_figure(res)
    with atomic_path(png) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    import matplotlib.pyplot as plt

    plt.close(fig)
    write_text_atomic(md, report_markdown(res, os.path.basename(out), os.path.basename(png)))
    write_text_atomic(out, f"# qcar fit-rig: the digital twin of {', '.join(res.info['logs'])}\n"
                      + yaml.safe_dump(twin_document(res), sort_keys=False, default_flow_style=None, width=120))
    return md, png


def _plain(v):
    """YAML-safe python values (numpy scalars and arrays to floats / lists)."""
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    return v


def report_markdown(res: RigFit, twin_name: str, png_name: str) -> str:
    """``fit.md``: what was fitted, how well determined, what was fixed and why, the residual."""
    lines = [
        "# qcar fit-rig: the rig's digital twin", "",
        f"Logs: {', '.join(res.info['logs'])} ({res.info['n_samples']} samples at {res.info['fs']:g} Hz, "
        f"{res.info['segments']} windows of {res.info['segment_s']:g} s scored after {res.info['warmup_s']:g} s from rest). "
        f"Fit took {res.seconds:.1f} s. Twin: `{twin_name}` (use it as `plant: {{twin: {twin_name}}}`).", "",
        "## Parameters", "",
        "| parameter | value | std (total) | rel. std | of it: noise / fixed parameters | dominant fixed parameter | unit | status |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for k, v in res.parameters.items():
        val = v["value"]
        val_s = ", ".join(f"{x:.5g}" for x in val) if isinstance(val, list) else f"{val:.6g}"
        std = "" if v["std"] is None else f"{v['std']:.3g}"
        rel = "" if v["rel_std"] is None else f"{100 * v['rel_std']:.2f} %"
        parts = "" if v.get("std_noise") is None else f"{v['std_noise']:.3g} / {v['std_fixed']:.3g}"
        dom = v.get("dominant_fixed")
        dom_s = "" if not dom else f"{dom['name']} (up to {100 * dom['rel_shift']:.2g} %)"
        lines.append(f"| {k} | {val_s} | {std} | {rel} | {parts} | {dom_s} | {v['unit']} | {v['status']} |")
    lines += ["", "Uncertainty: std_noise from the Gauss-Newton curvature of the noise-whitened output error, inflated by the "
              f"residual's autocorrelation time ({res.info['autocorrelation_samples']:.2f} samples); std_fixed = √Σ_x (b_x·range_x)², "
              "b_x = −(J_fᵀWJ_f)⁻¹J_fᵀWJ_x the linearised shift of the fitted parameters per relative change of the fixed effect "
              "parameter x, range_x the farther end of x's documented range from its prior (EFFECT_RANGES; else ÷/× "
              f"{PRIOR_FACTOR:g}); std = √(std_noise² + std_fixed²). A model error is not in it.", "",
              "## Fixed, and why", ""]
    lines += [f"- **{k}**: {v['reason']}" for k, v in res.parameters.items() if v["status"] == "fixed"]
    lines += ["", "## Transport delay", "", "| delay [samples] | loss |", "|---|---|"]
    lines += [f"| {d} | {l:.4g} |" for d, l in sorted(res.delay_losses.items())]
    lines += ["", "## Residual (twin − measured, all scored windows)", "", "| channel | rms [G] | % of the measured rms |", "|---|---|---|"]
    lines += [f"| {c} | {v['rms_g']:.4g} | {v['pct']:.2f} |" for c, v in res.residual.items()]
    lines += ["", f"![measured vs twin]({png_name})", ""]
    return "\n".join(lines)


def report_figure(res: RigFit):
    """Measured vs twin: time responses of the first window, and the spectra with the residual's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import scipy.signal as ss

    tr = res.traces
    fs, warm = tr["fs"], tr["warm"]
    ym, yt = tr["measured"][warm:], tr["twin"][warm:]
    t = np.arange(ym.shape[0]) / fs
    show = t < min(2.0, t[-1] + 1e-9)
    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    for j, name in enumerate(("sprung", "unsprung")):
        ax = axes[0, j]
        ax.plot(t[show], ym[show, j], "k", lw=0.8, label="measured")
        ax.plot(t[show], yt[show, j], "C1", lw=0.8, ls="--", label="twin")
        ax.set_title(f"{name} acceleration"), ax.set_xlabel("time in the window [s]"), ax.set_ylabel("[G]")
        ax.legend(fontsize=8)
        ax = axes[1, j]
        nper = min(1024, ym.shape[0])
        for sig, lab, col in ((ym[:, j], "measured", "k"), (yt[:, j], "twin", "C1"), (ym[:, j] - yt[:, j], "residual", "C3")):
            f, p = ss.welch(sig, fs=fs, nperseg=nper)
            ax.semilogy(f, p, col, lw=0.9, label=lab)
        ax.set_xlim(0, min(fs / 2, 200)), ax.set_xlabel("frequency [Hz]"), ax.set_ylabel("PSD [G²/Hz]")
        ax.legend(fontsize=8)
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
    fig.suptitle("qcar fit-rig: measured vs twin (first scored window)")
    fig.tight_layout()
    return fig
