"""LMS identification and FxLMS control *on the rig-like plant* (:mod:`qcar_jax.effects`).

``qcar_jax.fxlms.control`` closes its loop around a linear ``StateSpace``. Here the same
algorithm closes the loop around :func:`qcar_jax.effects.make_rig` (nonlinear, with sensor
noise): the per-sample inputs, parameters and state come from fxlms' public pieces
(:func:`qcar_jax.fxlms.prepare`, :func:`~qcar_jax.fxlms.make_params`,
:func:`~qcar_jax.fxlms.init`), and :func:`_step` is ``fxlms.step`` line for line with the
plant update replaced by ``rig.step`` (variants ``fxlms`` and ``modified``). With
``RigEffects.ideal()`` it equals ``fxlms.control`` on the linear plant (tested).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from qcar_jax import fxlms, lms, plant
from qcar_jax.effects import RigEffects, make_rig, simulate_rig
from qcar_jax.plant import QuarterCarParams

__all__ = ["LOOP_VARIANTS", "control_on_rig", "identify_on_rig"]

LOOP_VARIANTS = ("fxlms", "modified")


def identify_on_rig(
    params: QuarterCarParams,
    effects: RigEffects,
    x,
    mu,
    n_taps: int,
    *,
    fs: float = 1000.0,
    key=None,
    noise=None,
    **lms_kw,
):
    """Drive the rig with excitation ``x (n,)`` [m/s] and identify both paths by LMS.

    ``mu``: raw step, scalar or ``(2,)``; ``lms_kw`` go to :func:`qcar_jax.lms.identify_plant`.
    Returns ``(LMSResult, measured (n, 2) G)``.
    """
    y = simulate_rig(params, effects, x, fs, key, noise=noise)
    return lms.identify_plant(x, y, mu, n_taps, **lms_kw), y


def _shift_in(line, value):
    return jnp.concatenate([jnp.expand_dims(value, -1), line[..., :-1]], axis=-1)


def _step(carry, inp, params: fxlms.FxLMSParams, rig_step, variant, mu_schedule):
    """``fxlms.step`` with the plant replaced by ``rig_step``."""
    state, rig_state = carry
    (r_k, reg_k, d_k, target_k, scale_k), n_k = inp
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
    rig_state, y = rig_step(rig_state, u_in, n_k)
    e = d_k - y
    drive_taps = state.drive_taps
    if variant == "fxlms":
        e_adapt = e
    else:  # modified
        drive_taps = _shift_in(state.drive_taps, u_in)
        resid = y - params.models @ drive_taps
        e_adapt = target_k - resid - Fm @ state.weights
    mu = (
        params.mu
        if mu_schedule is None
        else params.mu * jnp.asarray(mu_schedule(state.k), params.mu.dtype)
    )
    grad = (mu * scale_k * e_adapt) @ Fm
    w = (1.0 - params.leakage * jnp.sum(mu)) * state.weights + grad
    new = state._replace(
        weights=w * mask,
        ref_taps=R,
        reg_taps=F,
        dac_line=dac_line,
        drive_taps=drive_taps,
        k=state.k + 1,
    )
    return (new, rig_state), fxlms.FxLMSStepOutput(error=e, drive=u, response=y)


def _run(params_qc, effects, inputs, noise, fx_params, state, fs, variant, mu_schedule):
    rig = make_rig(params_qc, effects, fs, dtype=inputs.reference.dtype)
    (final, _), out = jax.lax.scan(
        lambda c, i: _step(c, i, fx_params, rig.step, variant, mu_schedule),
        (state, rig.state0),
        (inputs, noise),
    )
    return final, out


_run_jit = jax.jit(_run, static_argnames=("fs", "variant", "mu_schedule"))


def control_on_rig(
    desired,
    params: QuarterCarParams,
    effects: RigEffects,
    models,
    n_taps: int,
    delay,
    mu,
    *,
    fs: float = 1000.0,
    reference="unsprung",
    leakage=0.0,
    power_normalization=None,
    drive_limit=None,
    dac_delay: int = 0,
    variant: str = "fxlms",
    w0=None,
    mu_schedule: Callable | None = None,
    key=None,
    noise=None,
) -> fxlms.FxLMSResult:
    """FxLMS adaptive inverse control of the rig-like plant (same conventions as
    :func:`qcar_jax.fxlms.control`; the plant is ``(params, effects)`` at ``fs``).

    Args (beyond ``fxlms.control``'s): ``params`` quarter car, ``effects`` the rig effects,
    ``fs`` [Hz], ``key`` / ``noise (n, 2)`` for the sensor noise (see
    :func:`qcar_jax.effects.simulate_rig`). ``variant``: ``"fxlms"`` | ``"modified"``.

    Returns :class:`qcar_jax.fxlms.FxLMSResult`; divergence is flagged (``.diverged``), not raised.
    """
    if variant not in LOOP_VARIANTS:
        raise ValueError(
            f"variant must be one of {LOOP_VARIANTS} on the rig-like plant, got {variant!r}"
        )
    if not isinstance(effects, RigEffects):
        raise ValueError(f"effects must be a RigEffects, got {type(effects).__name__}")
    lin = plant.discretize(plant.continuous_ss(params), fs, effects.method)
    n_taps = lms.check_n_taps(n_taps)
    dtype = lms.float_dtype(desired, models)
    desired = jnp.asarray(desired, dtype)
    if desired.ndim != 2 or desired.shape[1] != 2 or desired.shape[0] < 1:
        raise ValueError(f"desired must have shape (n, 2) [sprung, unsprung], got {desired.shape}")
    if jnp.ndim(models) != 2 or jnp.shape(models)[0] != 2:
        raise ValueError(
            f"models must have shape (2, L_id) [sprung, unsprung], got {jnp.shape(models)}"
        )
    if isinstance(dac_delay, bool) or not isinstance(dac_delay, int) or dac_delay < 0:
        raise ValueError(f"dac_delay must be an integer >= 0, got {dac_delay!r}")
    lms.check_positive("mu (at least one path)", jnp.max(jnp.asarray(mu)))
    lms.check_nonnegative("mu", mu)
    lms.check_nonnegative("leakage", leakage)
    n = desired.shape[0]
    if noise is not None:
        noise = jnp.asarray(noise, dtype)
        if noise.shape != (n, 2):
            raise ValueError(f"noise must have shape ({n}, 2), got {noise.shape}")
    elif effects.sensor_noise and not effects.is_linear:
        if key is None:
            raise ValueError(
                "effects.sensor_noise is on: pass key= (a jax.random key) or noise= (n, 2)"
            )
        noise = jax.random.normal(key, (n, 2), dtype)
    else:
        noise = jnp.zeros((n, 2), dtype)
    inputs, f, wh = fxlms.prepare(
        desired,
        models,
        delay,
        reference=reference,
        power_normalization=power_normalization,
        variant=variant,
        fs=fs,
        dtype=dtype,
    )
    fx_params = fxlms.make_params(
        lin, models, mu, n_taps, leakage=leakage, drive_limit=drive_limit, whitening=wh, dtype=dtype
    )
    state = fxlms.init(
        n_taps, lin, models, dac_delay=dac_delay, whitening_len=wh.shape[1], w0=w0, dtype=dtype
    )
    final, out = _run_jit(
        params, effects, inputs, noise, fx_params, state, float(fs), variant, mu_schedule
    )
    power = jnp.mean(f**2, axis=0)
    return fxlms.FxLMSResult(
        weights=final.weights,
        error=out.error,
        drive=out.drive,
        response=out.response,
        reference=inputs.reference,
        filtered_reference=f,
        mu=fx_params.mu,
        mu_normalized=fx_params.mu * n_taps * power,
        filtered_reference_power=power,
    )
