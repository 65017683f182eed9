"""Rig-like quarter car in plain numpy: the per-sample port of :mod:`qcar_jax.sim.effects`.

No JAX import: the rig runner's ``sim`` backend plugs this in through
``reset()`` / ``step(u) -> (sprung_g, unsprung_g)``. It runs the same algorithm, in the same
order of operations, as the JAX plant (``qcar_jax.sim.effects.simulate_rig``), so the two agree
to rounding (tests: 1e-9 in float64).

This module is also the single source of the effect fields and of the preset numbers
(:data:`FLAG_DEFAULTS`, :data:`VALUE_DEFAULTS`, :data:`RIG_LIKE_FLAGS`); ``RigEffects`` in
:mod:`qcar_jax.sim.effects` is built from them.

One sample, input ``u`` = drive = road velocity [m/s] (as for ``qcar_jax.plant.simulate``):

1. the outputs are the accelerations of the current state [G], passed through the
   accelerometer chain: clip to ±``range_g`` → add ``noise_rms_g``·n (n standard normal)
   → anti-alias low-pass (Butterworth, ``lowpass_order`` at ``lowpass_hz``) → AC-coupling
   high-pass (Butterworth, ``highpass_order`` at ``highpass_hz``), each stage optional;
2. ``u`` enters a transport delay of ``delay_samples``;
3. with the actuator loop on, the delayed drive is integrated into a displacement command
   (x_c += dt·u, held over the sample like a DAC), which a servo-hydraulic second-order loop
   follows: ẍ_a = 2ζω·(sat(ω/(2ζ)·(x_c − x_a)) − ẋ_a), sat(v) = V·tanh(v/V) a valve-flow
   velocity limit V (∞ = linear: ω²/(s² + 2ζωs + ω²)); the pan's motion x_a drives the car.
   With it off the delayed drive is the pan velocity, held over the sample;
4. the nonlinear quarter car (physical states [z − y, ż, y − x_in, ẏ (, x_c − x_a, ẋ_a)])
   is integrated over the sample by RK4 with ``substeps`` steps:

   - spring  F_k = k_s·δ·(1 + spring_cubic·δ²), δ = z − y (progressive spring),
   - damper  F_c = c_s·v·(1 + damper_asymmetry·tanh(v/damper_velocity)), v = ż − ẏ
     (v > 0 rebound: c_s(1 + a); v < 0 bump: c_s(1 − a)),
   - guides  F_f = friction_n·tanh(ż/friction_velocity) on the sprung mass (smoothed Coulomb),
   - tire    F_t = max(0, W − k_u·(y − x_in)) − W, W = tire_preload_scale·(m_s + m_u)·g the
     static load (lift-off: the tire only pushes; smoothed by a softplus of width
     ``liftoff_smoothing_n`` [N] when > 0),
   - m_s z̈ = −F_k − F_c − F_f,   m_u ÿ = F_k + F_c + F_t (about the static equilibrium).

With every effect off and ``integrator="auto"`` the exact discrete linear model is used
instead (``method`` "tustin" as ``qcar_jax.plant.discretize``, or "zoh").
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from qcar_jax.common.plant_numpy import G, LBF_N, continuous_ss, discretize

__all__ = [
    "FIELDS",
    "FLAG_DEFAULTS",
    "OPTION_DEFAULTS",
    "PRESETS",
    "RIG_LIKE_FLAGS",
    "VALUE_DEFAULTS",
    "NumpyRigPlant",
    "butter_rows",
    "butter_sections",
    "resolve_effects",
    "validate_effects",
]

# Structural switches (static under jit: changing one recompiles). 0 / False = off.
FLAG_DEFAULTS: dict[str, object] = {
    "actuator": False,  # servo-hydraulic displacement loop (§3.7)
    "delay_samples": 0,  # transport delay of the drive [samples]
    "friction": False,  # linear-guide Coulomb friction (§3.4.2)
    "asymmetric_damping": False,  # bump/rebound damper asymmetry
    "progressive_spring": False,  # cubic stiffening spring
    "liftoff": False,  # tire can only push on the pan
    "sensor_noise": False,  # additive accelerometer noise floor
    "sensor_clip": False,  # ±range_g accelerometer range (§6.1.1: ±10 G)
    "highpass_order": 0,  # AC-coupling high-pass order (§6.2), 0 = off
    "lowpass_order": 0,  # anti-alias low-pass order (§6.1.2), 0 = off
}
# Numerical options (static too).
OPTION_DEFAULTS: dict[str, object] = {
    "method": "tustin",  # discretisation of the exact linear path (all effects off)
    "integrator": "auto",  # "auto": exact linear model when all effects are off; "rk4": always RK4
    "substeps": 4,  # RK4 steps per sample
}
# Effect parameters (JAX leaves: vmap/grad-able). Defaults are the rig-like numbers.
VALUE_DEFAULTS: dict[str, float] = {
    "actuator_hz": 150.0,  # servo natural frequency [Hz] ("> 150 Hz at low amplitude", §3.7)
    "actuator_zeta": 0.7,  # servo damping ratio
    "actuator_velocity_limit": 1.6,  # [m/s]; 30 gpm through 5.5 kip / 3000 psi ≈ 1.83 in² (§3.7); inf = none
    "friction_n": 8.0 * LBF_N,  # total guide friction [N] ("< 10 lbf", §3.4.2)
    "friction_velocity": 1e-3,  # tanh smoothing velocity [m/s]
    "damper_asymmetry": 1.0
    / 3.0,  # rebound c_s(1+a), bump c_s(1-a): 2 : 1 (low end of car dampers)
    "damper_velocity": 0.02,  # tanh smoothing of the bump/rebound switch [m/s]
    "spring_cubic": 400.0,  # [1/m²]: +25 % stiffness at 25 mm deflection
    "tire_preload_scale": 1.0,  # static tire load as a fraction of (m_s + m_u)·g
    "liftoff_smoothing_n": 0.0,  # softplus width of the contact force [N], 0 = hard max(0, ·)
    "noise_rms_g": 0.005,  # accelerometer noise floor [G rms per sample], scalar or [sprung, unsprung]
    "range_g": 10.0,  # accelerometer range [G] (PCB 333B40: ±10 G)
    "highpass_hz": 0.5,  # AC-coupling cut-off [Hz] (sensor: 0.5–30000 Hz)
    "lowpass_hz": 100.0,  # anti-alias low-pass cut-off [Hz]
}
RIG_LIKE_FLAGS: dict[str, object] = {
    "actuator": True,
    "delay_samples": 2,
    "friction": True,
    "asymmetric_damping": True,
    "progressive_spring": True,
    "liftoff": True,
    "sensor_noise": True,
    "sensor_clip": True,
    "highpass_order": 1,
    "lowpass_order": 4,
}
FIELDS = tuple(FLAG_DEFAULTS) + tuple(OPTION_DEFAULTS) + tuple(VALUE_DEFAULTS)
PRESETS = ("ideal", "rig_like")

_BOOL_FLAGS = tuple(k for k, v in FLAG_DEFAULTS.items() if isinstance(v, bool))
_INT_FLAGS = ("delay_samples", "highpass_order", "lowpass_order")
_POSITIVE = (
    "actuator_hz",
    "actuator_zeta",
    "actuator_velocity_limit",
    "friction_velocity",
    "damper_velocity",
    "range_g",
    "highpass_hz",
    "lowpass_hz",
)
_NONNEG = ("friction_n", "spring_cubic", "tire_preload_scale", "liftoff_smoothing_n", "noise_rms_g")


def _numeric(value):
    """``value`` as a float numpy array, or None when it is not a concrete number (e.g. traced)."""
    try:
        arr = np.asarray(value)
    except Exception:  # noqa: BLE001 - JAX tracers cannot be read
        return None
    if arr.dtype.kind not in "iuf":
        return None
    return arr.astype(float)


def validate_effects(values: Mapping, *, strict: bool = True) -> None:
    """Raise ValueError naming the field for an out-of-range / wrongly typed effect value.

    Values that are not concrete numbers (JAX tracers, or any non-number when ``strict`` is
    False, as JAX puts placeholders into pytrees) are skipped.
    """
    for name in _BOOL_FLAGS:
        if name in values and not isinstance(values[name], (bool, np.bool_)):
            raise ValueError(f"effects.{name} must be true or false, got {values[name]!r}")
    for name in _INT_FLAGS:
        if name in values:
            v = values[name]
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"effects.{name} must be an integer >= 0, got {v!r}")
    if "method" in values and values["method"] not in ("tustin", "zoh"):
        raise ValueError(f"effects.method must be 'tustin' or 'zoh', got {values['method']!r}")
    if "integrator" in values and values["integrator"] not in ("auto", "rk4"):
        raise ValueError(
            f"effects.integrator must be 'auto' or 'rk4', got {values['integrator']!r}"
        )
    if "substeps" in values:
        v = values["substeps"]
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"effects.substeps must be an integer >= 1, got {v!r}")
    for name in _POSITIVE + _NONNEG:
        if name not in values:
            continue
        arr = _numeric(values[name])
        if arr is None:
            if strict and not type(values[name]).__module__.startswith("jax"):
                raise ValueError(f"effects.{name} must be a number, got {values[name]!r}")
            continue
        if np.any(np.isnan(arr)):
            raise ValueError(f"effects.{name} must not be NaN")
        if name in _POSITIVE and not np.all(arr > 0):
            raise ValueError(f"effects.{name} must be > 0, got {values[name]!r}")
        if name in _NONNEG and not (np.all(arr >= 0) and np.all(np.isfinite(arr))):
            raise ValueError(f"effects.{name} must be a finite number >= 0, got {values[name]!r}")
        if name == "noise_rms_g" and arr.shape not in ((), (2,)):
            raise ValueError(
                f"effects.noise_rms_g must be a scalar or [sprung, unsprung], got shape {arr.shape}"
            )


def resolve_effects(spec=None) -> dict:
    """Full field dict from a preset name, a mapping (optionally with ``preset``), or an object.

    ``spec``: None / "ideal" / "rig_like"; a mapping ``{"preset": "rig_like", "friction_n": 20}``
    (YAML-friendly: unknown keys are errors); or an object with the field attributes (a
    ``RigEffects``). Returns a dict with every key of :data:`FIELDS`.
    """
    out = dict(FLAG_DEFAULTS)
    out.update(OPTION_DEFAULTS)
    out.update(VALUE_DEFAULTS)
    if spec is None:
        return out
    if isinstance(spec, str):
        spec = {"preset": spec}
    if not isinstance(spec, Mapping):
        if all(hasattr(spec, f) for f in FIELDS):
            return {f: getattr(spec, f) for f in FIELDS}
        raise ValueError(
            f"effects must be a preset name {PRESETS}, a mapping, or a RigEffects, got {type(spec).__name__}"
        )
    spec = dict(spec)
    preset = spec.pop("preset", "ideal")
    if preset not in PRESETS:
        raise ValueError(f"effects.preset must be one of {PRESETS}, got {preset!r}")
    if preset == "rig_like":
        out.update(RIG_LIKE_FLAGS)
    unknown = sorted(set(spec) - set(FIELDS))
    if unknown:
        raise ValueError(f"effects: unknown key(s) {unknown}; allowed: preset, {', '.join(FIELDS)}")
    for k, v in spec.items():
        if k in VALUE_DEFAULTS and isinstance(v, (list, tuple)):
            v = [float(x) for x in v]
        elif k in VALUE_DEFAULTS and isinstance(v, (int, float)) and not isinstance(v, bool):
            v = float(v)
        out[k] = v
    validate_effects(out)
    return out


def is_linear(eff: Mapping) -> bool:
    """True when every effect is off (the exact linear model applies)."""
    return all(not eff[k] for k in FLAG_DEFAULTS)


def butter_rows(K, order: int, btype: str, *, row=list, one=1.0, zero=0.0) -> list:
    """The sections [b0 b1 b2 1 a1 a2] of a digital Butterworth low / high pass (bilinear,
    pre-warped) of ``order``, for ``K = tan(π·cutoff_hz / fs)``: the one formula of the numpy
    :func:`butter_sections` and the JAX :func:`qcar_jax.sim.effects.butter_sections`.

    Plain arithmetic on ``K``, so a traced JAX scalar works as well as a float: ``row`` builds a
    section from its six entries (``list``; ``jnp.stack`` to stay traceable), ``one`` / ``zero``
    are the constant entries (floats, or arrays like ``K``).
    """
    rows = []
    for k in range(order // 2):
        q = 1.0 / (2.0 * math.sin((2 * k + 1) * math.pi / (2 * order)))
        norm = 1.0 / (1.0 + K / q + K * K)
        a1 = 2.0 * (K * K - 1.0) * norm
        a2 = (1.0 - K / q + K * K) * norm
        if btype == "low":
            b0 = K * K * norm
            rows.append(row([b0, 2.0 * b0, b0, one, a1, a2]))
        else:
            rows.append(row([norm, -2.0 * norm, norm, one, a1, a2]))
    if order % 2:
        a1 = (K - 1.0) / (K + 1.0)
        if btype == "low":
            b0 = K / (1.0 + K)
            rows.append(row([b0, b0, zero, one, a1, zero]))
        else:
            b0 = 1.0 / (1.0 + K)
            rows.append(row([b0, -b0, zero, one, a1, zero]))
    return rows


def butter_sections(order: int, cutoff_hz: float, fs: float, btype: str) -> np.ndarray:
    """Digital Butterworth (bilinear, pre-warped) as ``(n_sections, 6)`` rows [b0 b1 b2 1 a1 a2].

    The same cascade as ``scipy.signal.butter(order, cutoff_hz, btype, fs=fs, output="sos")``
    (closed form: :func:`butter_rows`, which the JAX version shares, traceable in ``cutoff_hz``).
    """
    rows = butter_rows(math.tan(math.pi * cutoff_hz / fs), order, btype)
    return np.asarray(rows, dtype=float).reshape(-1, 6)


def _params_tuple(params):
    names = ("m_s", "m_u", "k_s", "k_u", "c_s")
    if isinstance(params, Mapping):
        missing = [n for n in names if n not in params]
        if missing:
            raise ValueError(f"params: missing key(s) {missing}; need m_s, m_u, k_s, k_u, c_s (SI)")
        vals = [params[n] for n in names]
    else:
        vals = [getattr(params, n) for n in names]
    vals = [float(v) for v in vals]
    for n, v in zip(names, vals):
        if not (np.isfinite(v) and (v > 0 or (n == "c_s" and v == 0))):
            raise ValueError(f"params.{n} must be a positive finite number, got {v!r}")
    return vals


def _discrete_linear(m_s, m_u, k_s, k_u, c_s, fs, method):
    """The exact discrete linear model ``(A, b, C, d)`` (b, d as vectors) of the numpy plant."""
    A, B, C, D = discretize(continuous_ss({"m_s": m_s, "m_u": m_u, "k_s": k_s, "k_u": k_u, "c_s": c_s}), fs, method)
    return A, B[:, 0], C, D[:, 0]


class NumpyRigPlant:
    """Per-sample rig-like quarter car (numpy, float64).

    Args:
      params: ``QuarterCarParams`` or a mapping with m_s, m_u, k_s, k_u, c_s (SI).
      effects: a preset name, a mapping (see :func:`resolve_effects`) or a ``RigEffects``.
      fs: sample rate [Hz].
      noise: optional ``(n, 2)`` standard-normal sequence used for the sensor noise, in order
        (pass the same array to ``qcar_jax.sim.effects.simulate_rig(noise=...)`` for equality);
        when exhausted or absent, ``seed`` drives ``numpy.random.default_rng``.
      seed: seed of the fallback noise generator.

    ``step(u)`` takes one drive sample (road velocity [m/s]) and returns
    ``(sprung_g, unsprung_g)``, the measured accelerations [G] of this sample.
    ``input == "velocity"`` (the rig runner's plant protocol).
    """

    input = "velocity"

    def __init__(
        self, params, effects=None, fs: float = 1000.0, *, noise=None, seed: int | None = 0
    ):
        fs = float(fs)
        if not (np.isfinite(fs) and fs > 0):
            raise ValueError(f"fs must be a positive finite sample rate [Hz], got {fs!r}")
        self.fs = fs
        self.dt = 1.0 / fs
        self.p = _params_tuple(params)
        self.e = resolve_effects(effects)
        validate_effects(self.e)
        e = self.e
        self.linear = is_linear(e) and e["integrator"] == "auto"
        for name in ("lowpass", "highpass"):
            if e[f"{name}_order"] and not (0 < float(e[f"{name}_hz"]) < fs / 2):
                raise ValueError(
                    f"effects.{name}_hz must be in (0, fs/2) = (0, {fs / 2:g}) Hz, got {e[f'{name}_hz']!r}"
                )
        sos = []
        if e["lowpass_order"]:
            sos.append(butter_sections(int(e["lowpass_order"]), float(e["lowpass_hz"]), fs, "low"))
        if e["highpass_order"]:
            sos.append(
                butter_sections(int(e["highpass_order"]), float(e["highpass_hz"]), fs, "high")
            )
        self.sos = np.concatenate(sos, axis=0) if sos else np.zeros((0, 6))
        self._sos_rows = [tuple(float(v) for v in row) for row in self.sos]
        self.noise_rms = np.broadcast_to(np.asarray(e["noise_rms_g"], float), (2,)).copy()
        self._noise_seq = None if noise is None else np.asarray(noise, float)
        if self._noise_seq is not None and (
            self._noise_seq.ndim != 2 or self._noise_seq.shape[1] != 2
        ):
            raise ValueError(f"noise must have shape (n, 2), got {self._noise_seq.shape}")
        self._seed = seed
        if self.linear:
            self.Ad, self.Bd, self.Cd, self.Dd = _discrete_linear(*self.p, fs, e["method"])
        self.reset()

    @property
    def n_states(self) -> int:
        return 4 if (self.linear or not self.e["actuator"]) else 6

    def reset(self) -> None:
        """Back to rest: zero states, empty delay line, zero filter states, noise from the start."""
        self.x = np.zeros(self.n_states) if self.linear else [0.0] * self.n_states
        self.line = [0.0] * int(self.e["delay_samples"])
        self.z = [[[0.0, 0.0] for _ in range(self.sos.shape[0])] for _ in range(2)]
        self._k = 0
        self._rng = np.random.default_rng(self._seed)

    # --- model pieces -------------------------------------------------------------------
    def accelerations(self, x) -> tuple[float, float]:
        """True sprung and unsprung accelerations [m/s²] of state ``x`` (plain floats)."""
        m_s, m_u, k_s, k_u, c_s = self.p
        e = self.e
        ds, vz, dt_, vy = float(x[0]), float(x[1]), float(x[2]), float(x[3])
        fk = (
            k_s * ds * (1.0 + e["spring_cubic"] * (ds * ds))
            if e["progressive_spring"]
            else k_s * ds
        )
        vr = vz - vy
        if e["asymmetric_damping"]:
            fc = c_s * vr * (1.0 + e["damper_asymmetry"] * math.tanh(vr / e["damper_velocity"]))
        else:
            fc = c_s * vr
        ff = e["friction_n"] * math.tanh(vz / e["friction_velocity"]) if e["friction"] else 0.0
        ft = -k_u * dt_
        if e["liftoff"]:
            # max(0, W − k_u·δ) − W written as −k_u·δ + max(0, k_u·δ − W): no cancellation in contact
            w = e["tire_preload_scale"] * (m_s + m_u) * G
            tension = k_u * dt_ - w
            s = e["liftoff_smoothing_n"]
            ft = ft + (s * float(np.logaddexp(0.0, tension / s)) if s > 0 else max(tension, 0.0))
        return (-fk - fc - ff) / m_s, (fk + fc + ft) / m_u

    def _deriv(self, x, v_in):
        """State derivative (list of floats) for state ``x`` (list) and pan velocity ``v_in``."""
        zdd, ydd = self.accelerations(x)
        if self.e["actuator"]:
            e = self.e
            w = 2.0 * math.pi * e["actuator_hz"]
            zeta = e["actuator_zeta"]
            va = x[5]
            arg = w / (2.0 * zeta) * x[4]
            lim = e["actuator_velocity_limit"]
            sat = lim * math.tanh(arg / lim) if math.isfinite(lim) else arg
            return [x[1] - x[3], zdd, x[3] - va, ydd, -va, 2.0 * zeta * w * (sat - va)]
        return [x[1] - x[3], zdd, x[3] - v_in, ydd]

    def _sensor(self, acc, nk):
        e = self.e
        out = []
        for c in range(2):
            a = float(acc[c])
            if e["sensor_clip"]:
                a = min(max(a, -e["range_g"]), e["range_g"])
            if e["sensor_noise"]:
                a = a + float(self.noise_rms[c]) * float(nk[c])
            for i, (b0, b1, b2, _, a1, a2) in enumerate(self._sos_rows):
                zi = self.z[c][i]
                y = b0 * a + zi[0]
                zi[0] = b1 * a - a1 * y + zi[1]
                zi[1] = b2 * a - a2 * y
                a = y
            out.append(a)
        return out

    def _next_noise(self):
        if self._noise_seq is not None and self._k < self._noise_seq.shape[0]:
            return self._noise_seq[self._k]
        return self._rng.standard_normal(2)

    # --- the interface --------------------------------------------------------------------
    def step(self, u: float, noise=None) -> tuple[float, float]:
        """One sample: drive ``u`` [m/s] in, measured ``(sprung_g, unsprung_g)`` out.

        ``noise``: optional ``(2,)`` standard-normal sample for this step (overrides the
        sequence / generator).
        """
        u = float(u)
        if self.linear:
            y = self.Cd @ self.x + self.Dd * u
            self.x = self.Ad @ self.x + self.Bd * u
            self._k += 1
            return float(y[0]), float(y[1])
        nk = (0.0, 0.0)
        if self.e["sensor_noise"]:
            nk = np.asarray(noise, float) if noise is not None else self._next_noise()
        zdd, ydd = self.accelerations(self.x)
        y = self._sensor((zdd / G, ydd / G), nk)
        if self.line:
            self.line.append(u)
            ud = self.line.pop(0)
        else:
            ud = u
        x = list(self.x)
        if self.e["actuator"]:
            x[4] = x[4] + self.dt * ud
        n_sub = int(self.e["substeps"])
        h = self.dt / n_sub
        h2, h6 = 0.5 * h, h / 6.0
        f = self._deriv
        for _ in range(n_sub):
            k1 = f(x, ud)
            k2 = f([xi + h2 * ki for xi, ki in zip(x, k1)], ud)
            k3 = f([xi + h2 * ki for xi, ki in zip(x, k2)], ud)
            k4 = f([xi + h * ki for xi, ki in zip(x, k3)], ud)
            x = [xi + h6 * (a + 2.0 * b + 2.0 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4)]
        self.x = x
        self._k += 1
        return y[0], y[1]

    def simulate(self, u) -> np.ndarray:
        """Run ``step`` over ``u (n,)`` from the current state; returns ``(n, 2)`` G."""
        u = np.asarray(u, float)
        if u.ndim != 1:
            raise ValueError(f"u must be 1-D (n_samples,), got shape {u.shape}")
        return np.array([self.step(uk) for uk in u]).reshape(-1, 2)
