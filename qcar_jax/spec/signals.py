"""Signal settings (no JAX): a Butterworth filter spec, shaped noise (filters + RMS), and the
sources of an excitation (shaped noise or a recorded road velocity) and of a desired response
(road noise through the plant, or a recording).

The validator of a cascade is :class:`qcar_jax.spec.schema.Filters`; these are the frozen
values it describes, turned back into the ``{order, cutoff_hz[, btype]}`` mappings
:func:`qcar_jax.signals.cascade_sos` and the output files take by ``to_dict``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping

__all__ = ["Butterworth", "DesiredSpec", "ExcitationSpec", "RecordedDesired", "RecordedExcitation", "RoadDesired", "ShapedNoise",
           "butterworths", "desired_spec", "excitation_spec"]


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
