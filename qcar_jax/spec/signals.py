"""Signal settings (no JAX): a Butterworth filter spec, shaped noise (filters + RMS), and the
sources of an excitation (shaped noise or a recorded road velocity) and of a desired response
(road noise through the plant, or a recording); an ISO 8608 random road (:class:`Iso8608Road`,
validated by :func:`parse_road`; made by :mod:`qcar_jax.common.road`).

The validator of a cascade is :class:`qcar_jax.spec.schema.Filters`; these are the frozen
values it describes, turned back into the ``{order, cutoff_hz[, btype]}`` mappings
:func:`qcar_jax.signals.cascade_sos` and the output files take by ``to_dict``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping

from qcar_jax.common.io import join_key
from qcar_jax.common.road import ISO8608_CLASSES
from qcar_jax.spec.limits import MAX_RUN_SAMPLES
from qcar_jax.spec.schema import Ctx, Number, Section, SpecError, Str

__all__ = ["ROAD", "Butterworth", "DesiredSpec", "ExcitationSpec", "Iso8608Road", "RecordedDesired", "RecordedExcitation",
           "RoadDesired", "ShapedNoise", "butterworths", "desired_spec", "excitation_spec", "parse_road"]


@dataclasses.dataclass(frozen=True)
class Butterworth:
    """One Butterworth filter: ``order`` (>= 1), ``cutoff_hz`` (< fs/2), ``btype`` ``"low"`` |
    ``"high"``, or None where the file did not write it (a low-pass; ``to_dict`` then leaves it
    out, so a command echoes the filter as it was written)."""

    order: int
    cutoff_hz: float
    btype: str | None = None

    @classmethod
    def from_mapping(cls, spec: Mapping) -> Butterworth:
        """From a validated ``{order, cutoff_hz[, btype]}`` mapping."""
        return cls(int(spec["order"]), float(spec["cutoff_hz"]), spec.get("btype"))

    def to_dict(self) -> dict:
        out = {"order": self.order, "cutoff_hz": self.cutoff_hz}
        if self.btype is not None:
            out["btype"] = self.btype
        return out


def butterworths(specs: Iterable[Mapping]) -> tuple[Butterworth, ...]:
    """Validated filter mappings -> a tuple of :class:`Butterworth`."""
    return tuple(Butterworth.from_mapping(f) for f in specs)


@dataclasses.dataclass(frozen=True)
class ShapedNoise:
    """Gaussian white noise through a Butterworth cascade (empty: white), scaled to ``rms``
    (road velocity, m/s)."""

    filters: tuple[Butterworth, ...]
    rms: float

    @classmethod
    def from_mapping(cls, spec: Mapping) -> ShapedNoise:
        """From a validated ``{filters: [...], rms}`` mapping."""
        return cls(butterworths(spec["filters"]), float(spec["rms"]))

    def filter_dicts(self) -> list[dict]:
        """The cascade as :func:`qcar_jax.signals.cascade_sos` takes it."""
        return [f.to_dict() for f in self.filters]

    def to_dict(self) -> dict:
        return {"filters": self.filter_dicts(), "rms": self.rms}


@dataclasses.dataclass(frozen=True)
class RecordedExcitation:
    """A recorded road velocity [m/s] (a CSV ``column`` — or its only column — or an ``(n,)``
    .npy ``file``, absolute), times ``scale``; ``n_samples``: its length once validated."""

    file: str
    column: str | None = None
    scale: float = 1.0
    n_samples: int | None = None


@dataclasses.dataclass(frozen=True)
class RoadDesired:
    """A desired response made as the rig would record it: ``road`` noise through the plant,
    discretised with ``plant_method`` (``"zoh"`` | ``"tustin"``; no input delay)."""

    road: ShapedNoise
    plant_method: str = "zoh"


@dataclasses.dataclass(frozen=True)
class RecordedDesired:
    """A recorded desired response [G] (CSV ``columns`` [sprung, unsprung] — default those
    names — or an ``(n, 2)`` .npy ``file``, absolute), times ``scale``; ``n_samples``: its length."""

    file: str
    columns: tuple[str, str] | None = None
    scale: float = 1.0
    n_samples: int | None = None


ExcitationSpec = ShapedNoise | RecordedExcitation
DesiredSpec = RoadDesired | RecordedDesired


def excitation_spec(spec: Mapping) -> ExcitationSpec:
    """A validated excitation mapping (``{filters, rms}`` or ``{file, ...}``) as its value."""
    if "file" in spec:
        return RecordedExcitation(spec["file"], spec.get("column"), float(spec.get("scale", 1.0)), spec.get("n_samples"))
    return ShapedNoise.from_mapping(spec)


def desired_spec(spec: Mapping) -> DesiredSpec:
    """A validated desired-response mapping (``{filters, rms, plant_method}`` or ``{file, ...}``) as its value."""
    if "file" in spec:
        cols = spec.get("columns")
        return RecordedDesired(spec["file"], None if cols is None else tuple(cols), float(spec.get("scale", 1.0)), spec.get("n_samples"))
    return RoadDesired(ShapedNoise.from_mapping(spec), spec.get("plant_method", "zoh"))


# --------------------------------------------------------------------------- ISO 8608 road
@dataclasses.dataclass(frozen=True)
class Iso8608Road:
    """An ISO 8608 random road driven at constant speed (validated: :func:`parse_road`; the
    signals: :func:`qcar_jax.common.road.track_velocity` / ``wheel_velocities``).

    Attributes:
      iso8608_class: ``"A"`` .. ``"H"`` — the class' G_d(n0) (geometric mean,
        :data:`qcar_jax.common.road.ISO8608_CLASSES`) — or None when ``roughness_m3`` is given.
      roughness_m3: G_d(n0) [m³] at n0 = 0.1 cycles/m, or None (then the class').
      speed_m_s: vehicle speed [m/s] (> 0): scales the velocity PSD and sets the rear delay
        wheelbase / speed.
      duration_s: record length [s].
      seed: noise seed (>= 0).
      left_right_coherence: magnitude-squared coherence of the left and right tracks, 0
        (independent) .. 1 (the same track), at every frequency; the quarter car's one track
        is the left one.
    """

    speed_m_s: float
    duration_s: float
    iso8608_class: str | None = None
    roughness_m3: float | None = None
    seed: int = 0
    left_right_coherence: float = 0.0

    def __post_init__(self):
        if (self.iso8608_class is None) == (self.roughness_m3 is None):
            raise ValueError("give exactly one of iso8608_class (A..H) and roughness_m3")

    @property
    def roughness(self) -> float:
        """G_d(n0) [m³]: ``roughness_m3``, or the class' geometric-mean value."""
        return float(self.roughness_m3) if self.roughness_m3 is not None else ISO8608_CLASSES[self.iso8608_class]

    def n_samples(self, fs: float) -> int:
        """The record's length at ``fs`` [samples]."""
        return round(self.duration_s * fs)

    @classmethod
    def from_mapping(cls, spec: Mapping) -> Iso8608Road:
        """From a mapping :data:`ROAD` validated."""
        return cls(**{f.name: spec[f.name] for f in dataclasses.fields(cls)})

    def to_dict(self) -> dict:
        """The settings as written (the keys given; :func:`parse_road` reads it back)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


def _check_road(out: dict, raw, path: str, ctx: Ctx) -> None:
    """Exactly one of ``iso8608_class`` and ``roughness_m3``; the record within the per-run bound."""
    if (out["iso8608_class"] is None) == (out["roughness_m3"] is None):
        which = "both" if out["iso8608_class"] is not None else "neither"
        raise SpecError(path, f"give exactly one of iso8608_class ({'|'.join(ISO8608_CLASSES)}) and roughness_m3 [m^3], "
                              f"got {which}")
    n = out["duration_s"] * ctx.fs
    if not n <= MAX_RUN_SAMPLES:
        raise SpecError(join_key(path, "duration_s"), f"{out['duration_s']:g} s at fs = {ctx.fs:g} Hz is {n:.3g} samples, "
                                                      f"more than the {MAX_RUN_SAMPLES} allowed per run")
    if round(n) < 1:
        raise SpecError(join_key(path, "duration_s"), f"must be at least one sample (1/fs = {1 / ctx.fs:g} s), "
                                                      f"got {out['duration_s']:g}")


_ROAD_DEFAULTS = {f.name: f.default for f in dataclasses.fields(Iso8608Road)}

ROAD = Section({
    "speed_m_s": Number(gt=0, unit="m/s"),
    "duration_s": Number(gt=0, unit="s"),
    "iso8608_class": Str(_ROAD_DEFAULTS["iso8608_class"], choices=tuple(ISO8608_CLASSES), nullable=True),
    "roughness_m3": Number(_ROAD_DEFAULTS["roughness_m3"], gt=0, nullable=True, unit="m^3"),
    "seed": Number(_ROAD_DEFAULTS["seed"], integer=True, ge=0),
    "left_right_coherence": Number(_ROAD_DEFAULTS["left_right_coherence"], ge=0, le=1),
}, check=_check_road)
assert list(ROAD.fields) == list(_ROAD_DEFAULTS)
"""The validator of a ``road:`` section (the defaults are :class:`Iso8608Road`'s)."""


def parse_road(cfg: Mapping | Iso8608Road, fs: float = 1000.0, where: str = "road") -> Iso8608Road:
    """Validated road settings at sample rate ``fs`` [Hz]. Raises
    :class:`~qcar_jax.spec.schema.SpecError` naming the offending key under ``where``
    (``desired.road.speed_m_s``), what is allowed, and "did you mean" for a misspelt key."""
    if isinstance(cfg, Iso8608Road):
        cfg = cfg.to_dict()
    if not isinstance(cfg, Mapping):
        raise SpecError(where, f"must be a mapping with keys {list(ROAD.fields)}, got {type(cfg).__name__}")
    return Iso8608Road.from_mapping(ROAD(dict(cfg), where, Ctx(fs=fs)))
