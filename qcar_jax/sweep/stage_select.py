"""Which stage object runs a sweep: the registry's runners of ``id``, ``control`` and ``twr``.

The full car (``plant.preset: full_car``, :mod:`qcar_jax.sweep.full_car_stage`), the quarter car
closed around the rig-like plant when ``plant.effects`` turns any effect on
(:mod:`qcar_jax.sweep.effects_stage`), else the vectorised quarter-car stages
(:mod:`qcar_jax.sweep.stages`, :mod:`qcar_jax.sweep.twr_stage`). The one place that chooses, so the
stage modules need not import each other.
"""

from __future__ import annotations

from qcar_jax.sweep import effects_stage, full_car_stage
from qcar_jax.sweep.config import Sweep

__all__ = ["control_stage", "id_stage", "twr_stage"]


def id_stage(sweep: Sweep, dtype, tap_strategy: str | None = None):
    """The ``id`` stage: :class:`~qcar_jax.sweep.full_car_stage.FullCarIdStage` on the full car, else
    :func:`qcar_jax.sweep.effects_stage.id_stage`."""
    if full_car_stage.is_full_car(sweep):
        return full_car_stage.FullCarIdStage(sweep, dtype, tap_strategy)
    return effects_stage.id_stage(sweep, dtype, tap_strategy)


def control_stage(sweep: Sweep, dtype, tap_strategy: str | None = None):
    """The ``control`` stage: :class:`~qcar_jax.sweep.full_car_stage.FullCarControlStage` on the full
    car, else :func:`qcar_jax.sweep.effects_stage.control_stage`."""
    if full_car_stage.is_full_car(sweep):
        return full_car_stage.FullCarControlStage(sweep, dtype, tap_strategy)
    return effects_stage.control_stage(sweep, dtype, tap_strategy)


def twr_stage(sweep: Sweep, dtype, tap_strategy: str | None = None):
    """The ``twr`` stage: :class:`~qcar_jax.sweep.full_car_stage.FullCarTwrStage` on the full car, else
    :class:`qcar_jax.sweep.twr_stage.TwrStage`."""
    if full_car_stage.is_full_car(sweep):
        return full_car_stage.FullCarTwrStage(sweep, dtype, tap_strategy)
    from qcar_jax.sweep.twr_stage import TwrStage

    return TwrStage(sweep, dtype, tap_strategy)
