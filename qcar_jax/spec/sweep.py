"""A sweep's run-level settings (no JAX): what to select by (``metric:``), how to run
(``engine:``), what to write (``output:``), which combinations to keep (``grid:``).

Frozen values the sweep engine, its outputs and ``qcar tune`` read (``Sweep.metric``,
``Sweep.engine_spec``, ``Sweep.output``, ``Sweep.grid``), built by
:func:`qcar_jax.sweep.config.parse_sweep` from the sections the schema kit validated
(:data:`ENGINE`, :data:`OUTPUT`, :data:`GRID` here, with the dataclasses' defaults; the
``metric:`` section in :mod:`qcar_jax.sweep.config`, whose metric names depend on the stage).
None of them is an axis (they configure the run, not a configuration).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

from qcar_jax.spec.limits import MAX_RUN_SAMPLES, MAX_TAPS
from qcar_jax.spec.schema import Bool, Number, Section, Str

__all__ = ["AGGREGATES", "ENGINE", "GOALS", "GRID", "OUTPUT", "EngineSpec", "GridSpec", "MetricSpec", "OutputSpec"]

GOALS = ("minimize", "maximize")
AGGREGATES = ("max_over_seeds", "mean_over_seeds", "median_over_seeds", "min_over_seeds", "robust")


def _from_mapping(cls, cfg: Mapping):
    return cls(**{f.name: cfg[f.name] for f in dataclasses.fields(cls)})


def _default(cls, name: str):
    return next(f.default for f in dataclasses.fields(cls) if f.name == name)


@dataclasses.dataclass(frozen=True)
class MetricSpec:
    """``metric:`` — the selection. ``name``: a results column of the stage; ``goal``:
    minimize | maximize; ``aggregate``: how a configuration's seeds (and, for ``robust``, the
    ``over`` axes' variants: the worst case) reduce to one value; ``tolerance``: values within
    it of the best tie (the tie broken by convergence time); ``over``: axis paths (``robust``
    only), else None."""

    name: str
    goal: str = "minimize"
    aggregate: str = "max_over_seeds"
    tolerance: float = 0.0
    over: tuple[str, ...] | None = None

    @classmethod
    def from_mapping(cls, cfg: Mapping) -> MetricSpec:
        over = cfg["over"]
        return cls(cfg["name"], cfg["goal"], cfg["aggregate"], float(cfg["tolerance"]), None if over is None else tuple(over))

    def to_dict(self) -> dict:
        """As the sweep file writes it (``summary.json``'s ``metric``)."""
        return {"name": self.name, "goal": self.goal, "aggregate": self.aggregate, "tolerance": self.tolerance,
                "over": None if self.over is None else list(self.over)}


@dataclasses.dataclass(frozen=True)
class EngineSpec:
    """``engine:`` — how the runs are computed (never changes a result beyond rounding).

    Attributes:
      tap_strategy: auto | masked | grouped (configurations of different tap counts).
      kernel: auto | scan | fast (:mod:`qcar_jax.kernels` where eligible).
      block: samples per scan block of the streaming accumulator.
      window_s: block length of the running-error curve [s] (``metrics.convergence_time_s``'s ``block_s``).
      convergence_window_s: its smoothing window [s]; None = the metrics module's default.
      final_window: samples at the end of a run the final metrics are taken over.
      segment_s: length of one scan segment [s] (a checkpoint of the streaming state).
      max_chunk: most configurations in one batch.
    """

    tap_strategy: str = "auto"
    kernel: str = "auto"
    block: int = 64
    window_s: float = 0.1
    convergence_window_s: float | None = None
    final_window: int = 10000
    segment_s: float = 60.0
    max_chunk: int = 4096

    @classmethod
    def from_mapping(cls, cfg: Mapping) -> EngineSpec:
        return _from_mapping(cls, cfg)


@dataclasses.dataclass(frozen=True)
class OutputSpec:
    """``output:`` — ``dir`` (default ``runs/<name>``), ``plots``, ``keep_best`` (traces kept
    for the best configurations), ``detail_s`` (the detail plot's span [s])."""

    dir: str
    plots: bool = True
    keep_best: int = 3
    detail_s: float = 2.0

    @classmethod
    def from_mapping(cls, cfg: Mapping) -> OutputSpec:
        return _from_mapping(cls, cfg)


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """``grid:`` — ``skip_invalid``: drop the combinations that break a constraint between
    settings (reported) instead of refusing the sweep."""

    skip_invalid: bool = False

    @classmethod
    def from_mapping(cls, cfg: Mapping) -> GridSpec:
        return _from_mapping(cls, cfg)


ENGINE = Section({
    "tap_strategy": Str(_default(EngineSpec, "tap_strategy"), choices=("auto", "masked", "grouped"), sweepable=False),
    "kernel": Str(_default(EngineSpec, "kernel"), choices=("auto", "scan", "fast"), sweepable=False),
    "block": Number(_default(EngineSpec, "block"), integer=True, ge=1, le=MAX_TAPS, sweepable=False),
    "window_s": Number(_default(EngineSpec, "window_s"), gt=0, sweepable=False, unit="s"),
    "convergence_window_s": Number(_default(EngineSpec, "convergence_window_s"), gt=0, nullable=True, sweepable=False, unit="s"),
    "final_window": Number(_default(EngineSpec, "final_window"), integer=True, ge=1, le=MAX_RUN_SAMPLES, sweepable=False, unit="samples"),
    "segment_s": Number(_default(EngineSpec, "segment_s"), gt=0, sweepable=False, unit="s"),
    "max_chunk": Number(_default(EngineSpec, "max_chunk"), integer=True, ge=1, le=1_000_000, sweepable=False),
}, sweepable=False)

OUTPUT = Section({
    "dir": Str(None, nullable=True, sweepable=False),  # null: runs/<name> (parse_sweep)
    "plots": Bool(_default(OutputSpec, "plots"), sweepable=False),
    "keep_best": Number(_default(OutputSpec, "keep_best"), integer=True, ge=1, le=100, sweepable=False),
    "detail_s": Number(_default(OutputSpec, "detail_s"), gt=0, sweepable=False, unit="s"),
}, sweepable=False)

GRID = Section({"skip_invalid": Bool(_default(GridSpec, "skip_invalid"), sweepable=False)}, sweepable=False)

assert list(ENGINE.fields) == [f.name for f in dataclasses.fields(EngineSpec)]
assert list(OUTPUT.fields) == [f.name for f in dataclasses.fields(OutputSpec)]
