"""A simulated rig that behaves like hardware: the quarter car with rig effects (issue 11).

Effects, each optional and parameterised (``RigEffects``):

- servo-hydraulic inner loop (§3.7): the drive (road velocity, m/s, as for
  ``qcar_jax.plant.simulate``) is integrated to a displacement command that a second-order
  position loop follows (~150 Hz at low amplitude; a valve-flow velocity limit makes the
  bandwidth drop at large amplitude), plus a transport delay in samples;
- accelerometer chain (§6.1–6.2): noise floor, ±10 G range clipping, anti-alias low-pass,
  AC-coupling high-pass;
- linear-guide Coulomb friction on the sprung mass (< 10 lbf total, §3.4.2), tanh-smoothed;
- asymmetric bump/rebound damping and a progressive (cubic) spring;
- tire lift-off: the tire only pushes on the pan (total force clamped at zero).

The equations and the per-sample order of operations are in the docstring of
:mod:`qcar_jax.common.effects_numpy` (the numpy port, which also holds the preset numbers).

Time stepping: nonlinear physical states integrated by RK4 with ``substeps`` steps per
sample, the input held over each sample (zero-order hold), so with every effect numerically
neutral the RK4 path converges to the ZOH discretisation of the linear model (fourth order:
max error / max output ≈ 8e-8 at 1 kHz with the default 4 substeps, 5e-9 with 8, < 1e-9
with 16, for a 60 Hz band-limited drive). With every effect switched *off* (``RigEffects.ideal()``)
and ``integrator="auto"``, :func:`simulate_rig` dispatches to the exact discrete linear model,
``plant.simulate(plant.discretize(continuous_ss(p), fs, method))`` with ``method="tustin"``
by default (the thesis' §5.1.3 and the project's default), so ``ideal()`` is today's model to
the last bit. Choose ``ideal(method="zoh")`` to compare like with like against the RK4 path.

Switches (which effects exist, orders, delay, substeps) are static pytree metadata: changing
one recompiles. Effect *parameters* are pytree leaves: vmap over them (plant variants as a
batch axis) or take gradients with respect to them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax import plant
from qcar_jax.plant import G, QuarterCarParams
from qcar_jax.common.effects_numpy import (
    FLAG_DEFAULTS,
    OPTION_DEFAULTS,
    RIG_LIKE_FLAGS,
    VALUE_DEFAULTS,
    butter_rows,
    resolve_effects,
    validate_effects,
)
from qcar_jax.common.robust import robust, select_robust  # re-exported: the robust selection's home is common/robust.py

__all__ = [
    "Rig",
    "RigEffects",
    "RigState",
    "butter_sections",
    "make_rig",
    "rig_of_plant",
    "robust",
    "select_robust",
    "sensor_noise",
    "simulate_rig",
]

_META = tuple(FLAG_DEFAULTS) + tuple(OPTION_DEFAULTS)
_DATA = tuple(VALUE_DEFAULTS)


@dataclasses.dataclass(frozen=True)
class RigEffects:
    """Which rig effects are on, and their parameters (SI; accelerations in G).

    Switches (static; False / 0 = off): ``actuator``, ``delay_samples`` [samples],
    ``friction``, ``asymmetric_damping``, ``progressive_spring``, ``liftoff``,
    ``sensor_noise``, ``sensor_clip``, ``highpass_order``, ``lowpass_order``.
    Options (static): ``method`` ("tustin" | "zoh", the exact linear path), ``integrator``
    ("auto" | "rk4"), ``substeps`` (RK4 steps per sample).
    Parameters (leaves; defaults are the rig-like values, used only when the switch is on):
    ``actuator_hz`` [Hz], ``actuator_zeta``, ``actuator_velocity_limit`` [m/s, inf = none],
    ``friction_n`` [N], ``friction_velocity`` [m/s], ``damper_asymmetry`` (rebound
    c_s(1+a), bump c_s(1−a)), ``damper_velocity`` [m/s], ``spring_cubic`` [1/m²],
    ``tire_preload_scale`` (static tire load / (m_s+m_u)g), ``liftoff_smoothing_n`` [N],
    ``noise_rms_g`` [G, scalar or (2,) [sprung, unsprung]], ``range_g`` [G],
    ``highpass_hz`` [Hz], ``lowpass_hz`` [Hz].

    ``RigEffects()`` == ``RigEffects.ideal()``: every effect off.
    """

    actuator: bool = FLAG_DEFAULTS["actuator"]
    delay_samples: int = FLAG_DEFAULTS["delay_samples"]
    friction: bool = FLAG_DEFAULTS["friction"]
    asymmetric_damping: bool = FLAG_DEFAULTS["asymmetric_damping"]
    progressive_spring: bool = FLAG_DEFAULTS["progressive_spring"]
    liftoff: bool = FLAG_DEFAULTS["liftoff"]
    sensor_noise: bool = FLAG_DEFAULTS["sensor_noise"]
    sensor_clip: bool = FLAG_DEFAULTS["sensor_clip"]
    highpass_order: int = FLAG_DEFAULTS["highpass_order"]
    lowpass_order: int = FLAG_DEFAULTS["lowpass_order"]
    method: str = OPTION_DEFAULTS["method"]
    integrator: str = OPTION_DEFAULTS["integrator"]
    substeps: int = OPTION_DEFAULTS["substeps"]
    actuator_hz: float = VALUE_DEFAULTS["actuator_hz"]
    actuator_zeta: float = VALUE_DEFAULTS["actuator_zeta"]
    actuator_velocity_limit: float = VALUE_DEFAULTS["actuator_velocity_limit"]
    friction_n: float = VALUE_DEFAULTS["friction_n"]
    friction_velocity: float = VALUE_DEFAULTS["friction_velocity"]
    damper_asymmetry: float = VALUE_DEFAULTS["damper_asymmetry"]
    damper_velocity: float = VALUE_DEFAULTS["damper_velocity"]
    spring_cubic: float = VALUE_DEFAULTS["spring_cubic"]
    tire_preload_scale: float = VALUE_DEFAULTS["tire_preload_scale"]
    liftoff_smoothing_n: float = VALUE_DEFAULTS["liftoff_smoothing_n"]
    noise_rms_g: float = VALUE_DEFAULTS["noise_rms_g"]
    range_g: float = VALUE_DEFAULTS["range_g"]
    highpass_hz: float = VALUE_DEFAULTS["highpass_hz"]
    lowpass_hz: float = VALUE_DEFAULTS["lowpass_hz"]

    def __post_init__(self):
        validate_effects({f: getattr(self, f) for f in _META}, strict=True)
        validate_effects({f: getattr(self, f) for f in _DATA}, strict=False)

    # presets ------------------------------------------------------------------------------
    @classmethod
    def ideal(cls, method: str = "tustin") -> RigEffects:
        """Every effect off: exactly ``plant.simulate`` on ``discretize(..., method)``."""
        return cls(method=method)

    @classmethod
    def rig_like(cls, **overrides) -> RigEffects:
        """Every effect on with the rig-like numbers (see ``effects_numpy.VALUE_DEFAULTS``)."""
        return cls(**{**RIG_LIKE_FLAGS, **overrides})

    @classmethod
    def from_dict(cls, spec) -> RigEffects:
        """From a preset name or a YAML-style mapping ``{"preset": "rig_like", "friction_n": 20}``."""
        return cls(**resolve_effects(spec))

    def replace(self, **changes) -> RigEffects:
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict:
        """Plain-python dict of every field (floats / lists), e.g. for YAML or the numpy port."""
        out = {}
        for f in _META:
            out[f] = getattr(self, f)
        for f in _DATA:
            v = np.asarray(getattr(self, f), float)
            out[f] = v.tolist() if v.ndim else float(v)
        return out

    @property
    def enabled(self) -> tuple[str, ...]:
        """Names of the switches that are on."""
        return tuple(f for f in FLAG_DEFAULTS if getattr(self, f))

    @property
    def is_linear(self) -> bool:
        """True when every effect is off (then the exact linear model is used)."""
        return not self.enabled


jax.tree_util.register_dataclass(RigEffects, data_fields=list(_DATA), meta_fields=list(_META))


class RigState(NamedTuple):
    """Rig state: ``x`` physical states ``(4,)`` [z−y, ż, y−x_in, ẏ] or ``(6,)`` with the
    servo's [x_c − x_a, ẋ_a] (the linear model's state when every effect is off);
    ``delay_line`` ``(delay_samples,)`` pending drive samples, oldest first [m/s];
    ``sensor`` ``(2, n_sections, 2)`` filter states per channel [sprung, unsprung]."""

    x: jax.Array
    delay_line: jax.Array
    sensor: jax.Array


class Rig(NamedTuple):
    """``state0`` the rest state; ``step(state, u, noise=None) -> (state, y)`` one sample:
    drive ``u`` [m/s] (scalar), ``noise`` ``(2,)`` standard normal (or None = 0), ``y`` ``(2,)``
    measured [sprung, unsprung] acceleration [G]."""

    state0: RigState
    step: Callable


def rig_of_plant(spec) -> tuple[QuarterCarParams, RigEffects]:
    """``(QuarterCarParams, RigEffects)`` of a :class:`qcar_jax.spec.plant.PlantSpec` (the sweep's
    and the compare's ``plant:`` with ``effects`` or ``twin``): its physical parameters, and its
    effects (none: ``RigEffects.ideal(spec.method)``) with ``spec.input_delay_samples`` added to
    ``effects.delay_samples`` (one transport delay)."""
    eff = {k: v for k, v in (spec.effects or {"method": spec.method}).items() if k != "preset"}
    eff["delay_samples"] = int(eff.get("delay_samples", 0)) + int(spec.input_delay_samples or 0)
    return QuarterCarParams(**spec.physical_parameters()), RigEffects.from_dict(eff)


def butter_sections(order: int, cutoff_hz, fs: float, btype: str, dtype=None) -> jax.Array:
    """Digital Butterworth (bilinear, pre-warped) ``(n_sections, 6)``, traceable in ``cutoff_hz``.

    Same cascade as ``scipy.signal.butter(order, cutoff_hz, btype, fs=fs, output="sos")``
    (:func:`qcar_jax.common.effects_numpy.butter_rows`, the numpy port's formula too).
    """
    K = jnp.tan(jnp.pi * jnp.asarray(cutoff_hz, dtype) / fs)
    rows = butter_rows(K, order, btype, row=jnp.stack, one=jnp.ones_like(K), zero=jnp.zeros_like(K))
    if not rows:
        return jnp.zeros((0, 6), K.dtype)
    return jnp.stack(rows)


def _dtype(params, effects, *extra):
    """Floating dtype of the inputs: float64 only when x64 is on and nothing is float32."""
    leaves = jax.tree_util.tree_leaves((params, effects)) + list(extra)
    return jnp.promote_types(jnp.result_type(*leaves), jnp.float32)


def _accelerations(p: QuarterCarParams, e: RigEffects, x):
    """True [sprung, unsprung] accelerations [m/s²] of physical state ``x``."""
    ds, vz, dt_, vy = x[0], x[1], x[2], x[3]
    fk = p.k_s * ds * (1.0 + e.spring_cubic * (ds * ds)) if e.progressive_spring else p.k_s * ds
    vr = vz - vy
    if e.asymmetric_damping:
        fc = p.c_s * vr * (1.0 + e.damper_asymmetry * jnp.tanh(vr / e.damper_velocity))
    else:
        fc = p.c_s * vr
    ff = e.friction_n * jnp.tanh(vz / e.friction_velocity) if e.friction else 0.0
    ft = -p.k_u * dt_
    if e.liftoff:
        # max(0, W − k_u·δ) − W written as −k_u·δ + max(0, k_u·δ − W): no cancellation in contact
        w = e.tire_preload_scale * (p.m_s + p.m_u) * G
        tension = p.k_u * dt_ - w
        s = jnp.asarray(e.liftoff_smoothing_n)
        s_safe = jnp.where(s > 0, s, 1.0)
        ft = ft + jnp.where(
            s > 0, s * jnp.logaddexp(0.0, tension / s_safe), jnp.maximum(tension, 0.0)
        )
    return (-fk - fc - ff) / p.m_s, (fk + fc + ft) / p.m_u


def _deriv(p, e, x, v_in):
    zdd, ydd = _accelerations(p, e, x)
    if e.actuator:
        w = 2.0 * jnp.pi * e.actuator_hz
        zeta = e.actuator_zeta
        va = x[5]
        arg = w / (2.0 * zeta) * x[4]
        lim = jnp.asarray(e.actuator_velocity_limit)
        finite = jnp.isfinite(lim)
        lim_safe = jnp.where(finite, lim, 1.0)
        sat = jnp.where(finite, lim_safe * jnp.tanh(arg / lim_safe), arg)
        return jnp.stack([x[1] - x[3], zdd, x[3] - va, ydd, -va, 2.0 * zeta * w * (sat - va)])
    return jnp.stack([x[1] - x[3], zdd, x[3] - v_in, ydd])


def _check_fs(effects: RigEffects, fs) -> None:
    try:
        fs_v = float(fs)
    except Exception:  # noqa: BLE001 - traced fs: nothing to check
        return
    if not (np.isfinite(fs_v) and fs_v > 0):
        raise ValueError(f"fs must be a positive finite sample rate [Hz], got {fs!r}")
    for name in ("lowpass", "highpass"):
        if getattr(effects, f"{name}_order"):
            try:
                fc = np.asarray(getattr(effects, f"{name}_hz"), float)
            except Exception:  # noqa: BLE001 - traced
                continue
            if not np.all((fc > 0) & (fc < fs_v / 2)):
                raise ValueError(
                    f"effects.{name}_hz must be in (0, fs/2) = (0, {fs_v / 2:g}) Hz, got {fc}"
                )


def make_rig(params: QuarterCarParams, effects: RigEffects, fs: float = 1000.0, dtype=None) -> Rig:
    """The rig as ``(state0, step)`` for use inside a ``lax.scan`` (e.g. an FxLMS loop).

    Constants (discretisation, filter coefficients) are computed here once; ``step`` is
    pure. Call inside your jitted function so they are traced once.
    """
    if not isinstance(effects, RigEffects):
        raise ValueError(f"effects must be a RigEffects, got {type(effects).__name__}")
    _check_fs(effects, fs)
    dtype = dtype or _dtype(params, effects)
    dt = 1.0 / fs
    e = effects
    if e.is_linear and e.integrator == "auto":
        dss = plant.discretize(plant.continuous_ss(params), fs, e.method)
        A, C = dss.A.astype(dtype), dss.C.astype(dtype)
        b, d = dss.B[:, 0].astype(dtype), dss.D[:, 0].astype(dtype)
        state0 = RigState(
            jnp.zeros((4,), dtype), jnp.zeros((0,), dtype), jnp.zeros((2, 0, 2), dtype)
        )

        def linear_step(state, u, noise=None):
            uk = jnp.asarray(u, dtype)
            y = C @ state.x + d * uk
            return state._replace(x=A @ state.x + b * uk), y

        return Rig(state0, linear_step)

    sos = []
    if e.lowpass_order:
        sos.append(butter_sections(e.lowpass_order, e.lowpass_hz, fs, "low", dtype))
    if e.highpass_order:
        sos.append(butter_sections(e.highpass_order, e.highpass_hz, fs, "high", dtype))
    sos = jnp.concatenate(sos, axis=0).astype(dtype) if sos else jnp.zeros((0, 6), dtype)
    n_sec = sos.shape[0]
    n_x = 6 if e.actuator else 4
    noise_rms = jnp.broadcast_to(jnp.asarray(e.noise_rms_g, dtype), (2,))
    h = dt / e.substeps
    state0 = RigState(
        jnp.zeros((n_x,), dtype),
        jnp.zeros((e.delay_samples,), dtype),
        jnp.zeros((2, n_sec, 2), dtype),
    )

    def sensor(acc, nk, z):
        a = acc
        if e.sensor_clip:
            a = jnp.clip(a, -e.range_g, e.range_g)
        if e.sensor_noise:
            a = a + noise_rms * nk
        new = []
        for i in range(n_sec):
            b0, b1, b2, _, a1, a2 = (sos[i, j] for j in range(6))
            y = b0 * a + z[:, i, 0]
            z1 = b1 * a - a1 * y + z[:, i, 1]
            z2 = b2 * a - a2 * y
            new.append(jnp.stack([z1, z2], axis=-1))
            a = y
        z_new = jnp.stack(new, axis=1) if new else z
        return a, z_new

    def f(x, v_in):
        return _deriv(params, e, x, v_in)

    def step(state, u, noise=None):
        uk = jnp.asarray(u, dtype)
        nk = jnp.zeros((2,), dtype) if noise is None else jnp.asarray(noise, dtype)
        zdd, ydd = _accelerations(params, e, state.x)
        y, z = sensor(jnp.stack([zdd / G, ydd / G]).astype(dtype), nk, state.sensor)
        if e.delay_samples:
            ud = state.delay_line[0]
            line = jnp.concatenate([state.delay_line[1:], uk[None]])
        else:
            ud, line = uk, state.delay_line
        x = state.x
        if e.actuator:
            x = x.at[4].set(x[4] + dt * ud)

        def rk4(_, xi):
            k1 = f(xi, ud)
            k2 = f(xi + (0.5 * h) * k1, ud)
            k3 = f(xi + (0.5 * h) * k2, ud)
            k4 = f(xi + h * k3, ud)
            return (xi + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)).astype(dtype)

        x = jax.lax.fori_loop(0, e.substeps, rk4, x.astype(dtype))
        return RigState(x, line, z), y

    return Rig(state0, step)


def _simulate(params, effects, u, noise, state, fs):
    rig = make_rig(params, effects, fs, dtype=u.dtype)
    s0 = rig.state0 if state is None else state

    def body(s, inp):
        uk, nk = inp
        return rig.step(s, uk, nk)

    return jax.lax.scan(body, s0, (u, noise))


_simulate_jit = jax.jit(_simulate, static_argnames=("fs",))


def sensor_noise(effects: RigEffects, n: int, dtype, key=None, noise=None) -> jax.Array:
    """The ``(n, 2)`` standard-normal sensor-noise sequence a rig run uses: ``noise`` as given
    (checked), else drawn from ``key`` when ``effects.sensor_noise`` is on (a key is then
    required), else zeros."""
    if noise is not None:
        noise = jnp.asarray(noise, dtype)
        if noise.shape != (n, 2):
            raise ValueError(f"noise must have shape ({n}, 2), got {noise.shape}")
        return noise
    if effects.sensor_noise and not effects.is_linear:
        if key is None:
            raise ValueError(
                "effects.sensor_noise is on: pass key= (a jax.random key) or noise= (n, 2)"
            )
        return jax.random.normal(key, (n, 2), dtype)
    return jnp.zeros((n, 2), dtype)


def simulate_rig(
    params: QuarterCarParams,
    effects: RigEffects,
    u,
    fs: float = 1000.0,
    key=None,
    *,
    noise=None,
    state: RigState | None = None,
    return_state: bool = False,
):
    """Run the rig over a drive sequence.

    Args:
      params: quarter-car constants (SI).
      effects: which effects, with which parameters.
      u: ``(n,)`` drive = road velocity [m/s] (the pan velocity command).
      fs: sample rate [Hz].
      key: ``jax.random`` key for the sensor noise (needed when ``effects.sensor_noise``,
        unless ``noise`` is given).
      noise: ``(n, 2)`` standard-normal sequence for the sensor noise (scaled by
        ``noise_rms_g`` inside), e.g. to reproduce the numpy port exactly.
      state: initial :class:`RigState` (rest by default); pass a returned state on to run
        block by block.
      return_state: also return the final state.

    Returns:
      ``(n, 2)`` measured [sprung, unsprung] acceleration [G] (and the final state).
    """
    if not isinstance(effects, RigEffects):
        raise ValueError(f"effects must be a RigEffects, got {type(effects).__name__}")
    u = jnp.asarray(u)
    if u.ndim != 1:
        raise ValueError(f"u must be 1-D (n_samples,), got shape {u.shape}")
    dtype = _dtype(params, effects, u)
    u = u.astype(dtype)
    n = u.shape[0]
    noise = sensor_noise(effects, n, dtype, key, noise)
    _check_fs(effects, fs)
    try:
        fs = float(fs)
    except Exception:  # noqa: BLE001
        pass
    sf, y = _simulate_jit(params, effects, u, noise, state, fs)
    return (y, sf) if return_state else y


# ---- robust selection over plant variants -------------------------------------------------
