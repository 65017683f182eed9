"""Stages a sweep can run, by name (light: no JAX import).

A stage is the experiment each configuration runs: ``id`` (LMS identification of both
paths) or ``control`` (FxLMS inverse control, after an ID stage unless models are given).
A later stage (e.g. ``twr``) registers itself here with :func:`register_stage`: the metric
names it reports and the ``module:function`` that makes it (imported only when a sweep of that
stage runs; the object implements :class:`qcar_jax.sweep.protocol.Stage`). Its YAML section
is validated by :mod:`qcar_jax.sweep.config`. The engine never branches on stage names.
"""

from __future__ import annotations

import dataclasses

PATHS = ("sprung", "unsprung")

# metric families every stage reports per path; names are f"{family}_{path}"
PER_PATH_METRICS = ("rms_error_pct", "db_reduction", "convergence_time_s", "wiener_rms_error_pct", "wiener_ratio")


@dataclasses.dataclass(frozen=True)
class StageInfo:
    """What the engine and the validator need to know about a stage.

    Attributes:
      name: the ``stage:`` value in the YAML.
      runner: ``"module:attribute"`` of a callable ``(sweep, dtype, tap_strategy)`` that returns a
        :class:`qcar_jax.sweep.protocol.Stage` (imported lazily).
      extra_metrics: metric names beyond the per-path families (selectable by ``metric.name``).
      default_metric: ``metric.name`` when the sweep file gives none.
    """

    name: str
    runner: str
    extra_metrics: tuple[str, ...] = ()
    default_metric: str = "rms_error_pct_max"
    full_car_metrics: tuple[str, ...] = ()
    full_car_default_metric: str = "rms_error_pct_max"

    def metric_names(self) -> tuple[str, ...]:
        per_path = tuple(f"{m}_{p}" for m in PER_PATH_METRICS for p in PATHS)
        worst = tuple(f"{m}_max" for m in ("rms_error_pct", "wiener_ratio", "convergence_time_s"))
        return per_path + worst + ("db_reduction_min",) + self.extra_metrics

    def full_car_metric_names(self) -> tuple[str, ...]:
        """The metrics a ``plant.preset: full_car`` sweep of this stage may select by (per
        channel :data:`FULL_CAR_CHANNELS`, and their worst: ``*_max`` / ``*_min``)."""
        return self.full_car_metrics


STAGES: dict[str, StageInfo] = {}

# the full car's channels (qcar_jax.common.plant_numpy.FULL_CAR_OUTPUTS) and actuators (CORNERS)
FULL_CAR_CHANNELS = tuple(f"{k}_{c}" for k in ("sprung", "unsprung") for c in ("fl", "fr", "rl", "rr"))
FULL_CAR_CORNERS = ("fl", "fr", "rl", "rr")


def _per_channel(families, worst=("max",)) -> tuple[str, ...]:
    return tuple(f"{m}_{c}" for m in families for c in FULL_CAR_CHANNELS) + tuple(f"{m}_{w}" for m in families for w in worst)


# stage id on the full car: the validation error per output (rms_error_pct_<o>) and per path
# (rms_error_pct_<o>_from_<corner>), their worst (rms_error_pct_max: the worst output,
# rms_error_pct_max_path: the worst of the 32 paths), the running a-priori error
FULL_CAR_ID_METRICS = (_per_channel(("rms_error_pct", "running_rms_error_pct"))
                       + tuple(f"rms_error_pct_{o}_from_{c}" for o in FULL_CAR_CHANNELS for c in FULL_CAR_CORNERS)
                       + ("rms_error_pct_max_path",))
FULL_CAR_CONTROL_METRICS = (_per_channel(("rms_error_pct", "wiener_rms_error_pct", "wiener_ratio", "convergence_time_s"))
                            + _per_channel(("db_reduction",), ("min",)) + ("id_rms_error_pct_max", "id_rms_error_pct_max_path"))
FULL_CAR_TWR_METRICS = _per_channel(("rms_error_pct",)) + _per_channel(("db_reduction",), ("min",)) + ("rig_time_s", "n_iter")


def register_stage(info: StageInfo) -> None:
    """Add (or replace) a stage."""
    STAGES[info.name] = info


# id / control: the vectorised stages of qcar_jax.sweep.stages, or, when plant.effects turns any
# rig effect on, the same experiments closed around the rig-like plant (sweep/effects_stage.py)
# identification quality: the final models held fixed on fresh excitation (qcar_jax.common.validation);
# the running a-priori error keeps its own name (rms_error_pct_<path> is its alias, docs/sweeps.md)
ID_QUALITY_METRICS = ("validation_rms_error_pct", "misalignment_db", "running_rms_error_pct")


def _with_max(families) -> tuple[str, ...]:
    return tuple(f"{m}_{p}" for m in families for p in PATHS) + tuple(f"{m}_max" for m in families)


# recording B's metrics (new_recording: prepare on A, evaluate on B; stages control and twr)
NEW_RECORDING_METRICS = tuple(f"new_recording_{m}_{p}" for m in ("rms_error_pct", "db_reduction", "convergence_time_s")
                              for p in PATHS) + ("new_recording_rms_error_pct_max",)


register_stage(StageInfo("id", "qcar_jax.sweep.stage_select:id_stage",
                         extra_metrics=_with_max(ID_QUALITY_METRICS),
                         default_metric="validation_rms_error_pct_max",
                         full_car_metrics=FULL_CAR_ID_METRICS, full_car_default_metric="rms_error_pct_max_path"))
register_stage(
    StageInfo(
        "control",
        "qcar_jax.sweep.stage_select:control_stage",
        extra_metrics=_with_max(tuple(f"id_{m}" for m in ID_QUALITY_METRICS))
        + tuple(f"wiener_joint_rms_error_pct_{p}" for p in PATHS) + NEW_RECORDING_METRICS,
        full_car_metrics=FULL_CAR_CONTROL_METRICS,
    )
)
register_stage(
    StageInfo(
        "twr",
        "qcar_jax.sweep.stage_select:twr_stage",
        extra_metrics=("rig_time_s", "n_iter", "drive_rms", "coherence_band_mean_sprung", "coherence_band_mean_unsprung")
        + NEW_RECORDING_METRICS,
        full_car_metrics=FULL_CAR_TWR_METRICS,
    )
)
