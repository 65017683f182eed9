"""A tune problem's settings (no JAX): the ``tune:`` section of a tune file (``docs/tuning.md``).

:class:`TuneSettings` is the frozen value ``qcar tune`` reads (:mod:`qcar_jax.tune.command`):
every key with its default, once. :func:`parse_tune` is its one validator (the schema kit:
errors name ``tune.<key>``, with "did you mean" for a misspelt key); ``to_dict()`` is the form
``tune.json`` records as its ``"options"``.

Sizes are bounded before anything is allocated: ``starts`` <= :data:`MAX_STARTS`,
``iterations`` <= :data:`MAX_ITERATIONS`, ``seeds`` <= :data:`MAX_SEEDS` entries,
``checkpoint_chunk`` <= the per-run bound. Per-path pairs are [sprung, unsprung].
"""

from __future__ import annotations

import dataclasses

from qcar_jax.common.io import did_you_mean, join_key, short_repr
from qcar_jax.spec.limits import MAX_RUN_SAMPLES
from qcar_jax.spec.schema import Ctx, Custom, List, Number, Section, SpecError, Str

__all__ = ["FIELDS", "MAX_ITERATIONS", "MAX_SEEDS", "MAX_STARTS", "METRICS", "TUNABLE", "TuneSettings", "parse_tune"]

MAX_STARTS = 1024
MAX_ITERATIONS = 100_000
MAX_SEEDS = 1000
METRICS = ("final_window", "time_weighted")
# the settings a stage's tune may move (``tune.params``)
TUNABLE = {
    "control": ("control.mu_normalized", "control.leakage", "control.power_normalization.floor", "control.reference"),
    "id": ("id.mu_normalized", "id.leakage"),
}


@dataclasses.dataclass(frozen=True)
class TuneSettings:
    """``tune:`` — what to tune and how (Adam on log-parameters, several starts at once).

    Attributes:
      start: a sweep's ``best.yaml`` to start from (an absolute path once loaded), or None
        (the sweep's base values); a file may write ``sweep`` = this sweep's own
        ``output.dir/best.yaml``.
      params: the settings tuned, out of :data:`TUNABLE` of the stage (None before
        :func:`parse_tune` fills ``[<stage>.mu_normalized]``).
      metric: final_window | time_weighted (the error power minimised, in dB).
      path_weights: the metric's weights [sprung, unsprung] (>= 0, not both 0).
      seeds: the seeds averaged over; None = the sweep's ``seed`` axis, else its seed.
      duration_s: the tuned stage's run length [s]; None = the sweep's.
      starts: how many starts (the first is the start point).
      spread: the extra starts' log-parameters are moved by up to ±log(spread) (an angle ±0.5 rad).
      iterations: Adam steps.
      learning_rate: Adam's, in log-parameter units (0.1 ≈ 10 % a step).
      explode_db: a step that raises the metric by more than this [dB] is rejected.
      lr_decay: the learning-rate factor after a rejected step (< 1).
      min_learning_rate: the learning rate is not decayed below this.
      checkpoint_chunk: samples per ``jax.checkpoint`` block; 0 = no checkpointing.
    """

    start: str | None = None
    params: tuple[str, ...] | None = None
    metric: str = "final_window"
    path_weights: tuple[float, float] = (0.5, 0.5)
    seeds: tuple[int, ...] | None = None
    duration_s: float | None = None
    starts: int = 4
    spread: float = 2.0
    iterations: int = 30
    learning_rate: float = 0.1
    explode_db: float = 3.0
    lr_decay: float = 0.5
    min_learning_rate: float = 1e-3
    checkpoint_chunk: int = 1000

    @classmethod
    def from_mapping(cls, cfg) -> TuneSettings:
        """From a mapping :data:`FIELDS` validated (every key given)."""
        out = dict(cfg)
        for key in ("params", "path_weights", "seeds"):
            out[key] = None if out[key] is None else tuple(out[key])
        return cls(**out)

    def to_dict(self) -> dict:
        """The settings as a plain mapping (lists for tuples): ``tune.json``'s ``"options"``."""
        return {f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v for f in dataclasses.fields(self)}

    def overridden(self, *, iterations: int | None = None, starts: int | None = None) -> TuneSettings:
        """These settings with the command line's ``--iterations`` / ``--starts`` (None: kept),
        bounded as the file's keys are (a :class:`SpecError` names the flag)."""
        if iterations is not None and not 0 <= iterations <= MAX_ITERATIONS:
            raise SpecError("--iterations", f"must be an integer in [0, {MAX_ITERATIONS}], got {iterations}")
        if starts is not None and not 1 <= starts <= MAX_STARTS:
            raise SpecError("--starts", f"must be an integer in [1, {MAX_STARTS}], got {starts}")
        return dataclasses.replace(self, iterations=self.iterations if iterations is None else int(iterations),
                                   starts=self.starts if starts is None else int(starts))

    @property
    def chunk(self) -> int | None:
        """``checkpoint_chunk`` as the gradient code takes it: None for no checkpointing."""
        return None if self.checkpoint_chunk == 0 else self.checkpoint_chunk


# --------------------------------------------------------------------------- the validator
def _params(value, path, ctx, stage: str) -> list:
    """``params``: settings out of :data:`TUNABLE` (a name or a list; null = ``<stage>.mu_normalized``)."""
    allowed = TUNABLE[stage]
    params = [f"{stage}.mu_normalized"] if value is None else [value] if isinstance(value, str) else value
    if not isinstance(params, list) or not params:
        raise SpecError(path, f"must be a non-empty list of settings out of {list(allowed)}, got {short_repr(value)}")
    for i, p in enumerate(params):
        if p not in allowed:
            raise SpecError(join_key(path, i) if isinstance(value, list) else path,
                            f"{short_repr(p)} cannot be tuned in a stage {stage} sweep{did_you_mean(p, allowed)}; allowed: {list(allowed)}")
    if len(set(params)) != len(params):
        raise SpecError(path, f"has repeated entries {short_repr(params)}")
    return list(params)


def _path_weights(value, path, ctx) -> list[float]:
    if not (isinstance(value, list) and len(value) == 2):
        raise SpecError(path, f"must be [w_sprung, w_unsprung], both >= 0 and not both 0, got {short_repr(value)}")
    w = [Number(ge=0, le=1e300)(v, join_key(path, i), ctx) for i, v in enumerate(value)]
    if not sum(w) > 0:
        raise SpecError(path, f"must be [w_sprung, w_unsprung], both >= 0 and not both 0, got {short_repr(value)}")
    return w


def _seeds(value, path, ctx):
    if isinstance(value, list) and len(value) > MAX_SEEDS:  # (counted before any entry is checked)
        raise SpecError(path, f"has {len(value)} seeds, more than the {MAX_SEEDS} allowed")
    return List(Number(integer=True, ge=0), nullable=True, what="integers >= 0")(value, path, ctx)


_D = TuneSettings()


def fields(stage: str) -> dict:
    """Every field of :class:`TuneSettings` with its validator and (from the dataclass) its
    default, for a tune of the sweep stage ``stage`` (id | control: what ``params`` allows)."""
    return {
        "start": Str(_D.start, nullable=True),  # a best.yaml, or "sweep"
        "params": Custom(lambda v, p, c: _params(v, p, c, stage), _D.params),
        "metric": Str(_D.metric, choices=METRICS),
        "path_weights": Custom(_path_weights, list(_D.path_weights)),
        "seeds": Custom(_seeds, _D.seeds),
        "duration_s": Number(_D.duration_s, gt=0, nullable=True, unit="s"),
        "starts": Number(_D.starts, integer=True, ge=1, le=MAX_STARTS),
        "spread": Number(_D.spread, ge=1),
        "iterations": Number(_D.iterations, integer=True, ge=0, le=MAX_ITERATIONS),
        "learning_rate": Number(_D.learning_rate, gt=0),
        "explode_db": Number(_D.explode_db, gt=0),
        "lr_decay": Number(_D.lr_decay, gt=0),
        "min_learning_rate": Number(_D.min_learning_rate, gt=0),
        "checkpoint_chunk": Number(_D.checkpoint_chunk, integer=True, ge=0, le=MAX_RUN_SAMPLES, unit="samples"),
    }


FIELDS = fields("control")
assert list(FIELDS) == [f.name for f in dataclasses.fields(TuneSettings)]


def _section(stage: str) -> Section:
    def check(out, raw, path, ctx):
        if not out["lr_decay"] < 1:
            raise SpecError(join_key(path, "lr_decay"), f"must be < 1, got {short_repr(out['lr_decay'])}")
        if out["params"] is None:
            out["params"] = _params(None, join_key(path, "params"), ctx, stage)

    return Section(fields(stage), check=check)


def parse_tune(raw, stage: str, where: str = "tune") -> TuneSettings:
    """Validated tune settings of a stage ``stage`` (id | control) sweep: the defaults overlaid
    with the mapping ``raw`` (None: all defaults); ``params`` filled with
    ``[<stage>.mu_normalized]`` when not given.

    Raises :class:`~qcar_jax.spec.schema.SpecError` naming ``tune.<key>``, what is allowed,
    and "did you mean" for a misspelt key.
    """
    if stage not in TUNABLE:
        raise ValueError(f"stage {stage!r} cannot be tuned; allowed: {list(TUNABLE)}")
    return TuneSettings.from_mapping(_section(stage)(raw, where, Ctx()))
