"""LMS identification and FxLMS control *on the rig-like plant* (:mod:`qcar_jax.sim.effects`).

``qcar_jax.fxlms.control`` closes its loop around a linear ``StateSpace``. Here the same
algorithm closes the loop around :func:`qcar_jax.sim.effects.make_rig` (nonlinear, with sensor
noise): the per-sample inputs, parameters and state come from :func:`qcar_jax.fxlms.setup`
(on the linear plant of the same parameters), and the step is ``fxlms.step`` itself with its
plant update replaced by ``rig.step`` (``plant_step=``; variants ``fxlms`` and ``modified``). With
``RigEffects.ideal()`` it equals ``fxlms.control`` on the linear plant (tested).
"""

from __future__ import annotations

from collections.abc import Callable

import jax

from qcar_jax import fxlms, lms, plant
from qcar_jax.plant import QuarterCarParams
from qcar_jax.sim.effects import RigEffects, RigState, make_rig, sensor_noise, simulate_rig
from qcar_jax.types import Models, PathPair, PathSignals

__all__ = ["LOOP_VARIANTS", "control_on_rig", "fxlms_block_on_rig", "identify_on_rig", "rest_state"]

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


def _run(params_qc, effects, inputs, noise, fx_params, state, fs, variant, mu_schedule, from_rest=True):
    """``fxlms.step`` scanned with its plant replaced by the rig's (state carried in
    ``plant_state``, the rig's rest state when ``from_rest``; the sensor noise of sample k fed
    alongside its inputs)."""
    rig = make_rig(params_qc, effects, fs, dtype=inputs.reference.dtype)

    def body(st, xs):
        inp, n_k = xs
        return fxlms.step(
            st, inp, fx_params, variant=variant, mu_schedule=mu_schedule,
            plant_step=lambda ps, u: rig.step(ps, u, n_k),
        )

    s0 = state._replace(plant_state=rig.state0) if from_rest else state
    final, out = jax.lax.scan(body, s0, (inputs, noise))
    return final, out


_run_jit = jax.jit(_run, static_argnames=("fs", "variant", "mu_schedule", "from_rest"))


def rest_state(params: QuarterCarParams, effects: RigEffects, fs: float, dtype) -> RigState:
    """The rig-like plant's rest state (:class:`qcar_jax.sim.effects.RigState`) in ``dtype``."""
    return make_rig(params, effects, fs, dtype=dtype).state0


def fxlms_block_on_rig(params: QuarterCarParams, effects: RigEffects, inputs, noise, fx_params, state, *, fs: float,
                       variant: str = "fxlms", mu_schedule: Callable | None = None):
    """One block of FxLMS on the rig-like plant, continuing from ``state`` (an
    :class:`qcar_jax.fxlms.FxLMSState` whose ``plant_state`` is a :class:`RigState`, e.g.
    :func:`rest_state` or the previous block's): ``inputs`` / ``fx_params`` as
    :func:`qcar_jax.fxlms.setup` gives them (sliced to the block, a regressor or models
    replaced as the caller wants), ``noise (n, 2)`` standard normal for the sensor noise.

    Returns ``(final state, per-sample FxLMSStepOutput)``, the same step as :func:`control_on_rig`
    (which is this from rest over the whole record)."""
    if variant not in LOOP_VARIANTS:
        raise ValueError(f"variant must be one of {LOOP_VARIANTS} on the rig-like plant, got {variant!r}")
    return _run_jit(params, effects, inputs, noise, fx_params, state, float(fs), variant, mu_schedule, False)


def control_on_rig(
    desired: PathSignals,
    params: QuarterCarParams,
    effects: RigEffects,
    models: Models,
    n_taps: int,
    delay,
    mu: PathPair,
    *,
    fs: float = 1000.0,
    mu_schedule: Callable | None = None,
    key=None,
    noise=None,
    **options,
) -> fxlms.FxLMSResult:
    """FxLMS adaptive inverse control of the rig-like plant (same conventions as
    :func:`qcar_jax.fxlms.control`; the plant is ``(params, effects)`` at ``fs``).

    Args (beyond ``fxlms.control``'s): ``params`` quarter car, ``effects`` the rig effects,
    ``fs`` [Hz], ``key`` / ``noise (n, 2)`` for the sensor noise (see
    :func:`qcar_jax.sim.effects.simulate_rig`); ``options`` are :func:`qcar_jax.fxlms.setup`'s
    (``reference``, ``leakage``, ``power_normalization``, ``drive_limit``, ``dac_delay``,
    ``w0``, ``n_active``, ``variant``: ``"fxlms"`` | ``"modified"`` here).

    Returns :class:`qcar_jax.fxlms.FxLMSResult`; divergence is flagged (``.diverged``), not raised.
    """
    variant = options.get("variant", "fxlms")
    if variant not in LOOP_VARIANTS:
        raise ValueError(
            f"variant must be one of {LOOP_VARIANTS} on the rig-like plant, got {variant!r}"
        )
    if not isinstance(effects, RigEffects):
        raise ValueError(f"effects must be a RigEffects, got {type(effects).__name__}")
    lin = plant.discretize(plant.continuous_ss(params), fs, effects.method)
    s = fxlms.setup(desired, lin, models, n_taps, delay, mu, fs=fs, **options)
    ref = s.inputs.reference
    noise = sensor_noise(effects, ref.shape[0], ref.dtype, key, noise)
    final, out = _run_jit(params, effects, s.inputs, noise, s.params, s.state, float(fs), variant, mu_schedule)
    return fxlms.FxLMSResult.from_run(s, final, out)
