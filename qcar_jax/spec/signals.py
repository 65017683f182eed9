"""Signal settings (no JAX): a Butterworth filter spec and shaped noise (filters + RMS).

The validator of a cascade is :class:`qcar_jax.spec.schema.Filters`; these are the frozen
values it describes, turned back into the ``{order, cutoff_hz[, btype]}`` mappings
:func:`qcar_jax.signals.cascade_sos` and the output files take by ``to_dict``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping

__all__ = ["Butterworth", "ShapedNoise", "butterworths"]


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
