"""LMS identification and FxLMS control *on the rig-like plant* (:mod:`qcar_jax.sim.effects`).

``qcar_jax.fxlms.control`` closes its loop around a linear ``StateSpace``. Here the same
algorithm closes the loop around :func:`qcar_jax.sim.effects.make_rig` (nonlinear, with sensor
noise): the per-sample inputs, parameters and state come from fxlms' public pieces
(:func:`qcar_jax.fxlms.prepare`, :func:`~qcar_jax.fxlms.make_params`,
:func:`~qcar_jax.fxlms.init`), and the step is ``fxlms.step`` itself with its plant update
replaced by ``rig.step`` (``plant_step=``; variants ``fxlms`` and ``modified``). With
``RigEffects.ideal()`` it equals ``fxlms.control`` on the linear plant (tested).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from qcar_jax import checks, fxlms, lms, plant
from qcar_jax.plant import QuarterCarParams
from qcar_jax.sim.effects import RigEffects, make_rig, sensor_noise, simulate_rig
from qcar_jax.spec import stepsize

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


def _run(params_qc, effects, inputs, noise, fx_params, state, fs, variant, mu_schedule):
    """``fxlms.step`` scanned with its plant replaced by the rig's (state carried in
    ``plant_state``; the sensor noise of sample k fed alongside its inputs)."""
    rig = make_rig(params_qc, effects, fs, dtype=inputs.reference.dtype)

    def body(st, xs):
        inp, n_k = xs
        return fxlms.step(
            st, inp, fx_params, variant=variant, mu_schedule=mu_schedule,
            plant_step=lambda ps, u: rig.step(ps, u, n_k),
        )

    final, out = jax.lax.scan(body, state._replace(plant_state=rig.state0), (inputs, noise))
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
    :func:`qcar_jax.sim.effects.simulate_rig`). ``variant``: ``"fxlms"`` | ``"modified"``.

    Returns :class:`qcar_jax.fxlms.FxLMSResult`; divergence is flagged (``.diverged``), not raised.
    """
    if variant not in LOOP_VARIANTS:
        raise ValueError(
            f"variant must be one of {LOOP_VARIANTS} on the rig-like plant, got {variant!r}"
        )
    if not isinstance(effects, RigEffects):
        raise ValueError(f"effects must be a RigEffects, got {type(effects).__name__}")
    lin = plant.discretize(plant.continuous_ss(params), fs, effects.method)
    n_taps = checks.check_n_taps(n_taps)
    dtype = checks.float_dtype(desired, models)
    desired = jnp.asarray(desired, dtype)
    if desired.ndim != 2 or desired.shape[1] != 2 or desired.shape[0] < 1:
        raise ValueError(f"desired must have shape (n, 2) [sprung, unsprung], got {desired.shape}")
    if jnp.ndim(models) != 2 or jnp.shape(models)[0] != 2:
        raise ValueError(
            f"models must have shape (2, L_id) [sprung, unsprung], got {jnp.shape(models)}"
        )
    if isinstance(dac_delay, bool) or not isinstance(dac_delay, int) or dac_delay < 0:
        raise ValueError(f"dac_delay must be an integer >= 0, got {dac_delay!r}")
    checks.check_positive("mu (at least one path)", jnp.max(jnp.asarray(mu)))
    checks.check_nonnegative("mu", mu)
    checks.check_nonnegative("leakage", leakage)
    n = desired.shape[0]
    noise = sensor_noise(effects, n, dtype, key, noise)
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
        mu_normalized=stepsize.normalized_step(
            fx_params.mu, n_taps, power, None if power_normalization is None else fxlms.desired_power(desired)
        ),
        filtered_reference_power=power,
    )
