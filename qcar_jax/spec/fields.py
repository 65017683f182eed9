"""Settings fields that a sweep file and ``best.yaml`` share, as validators of the kit
(:mod:`qcar_jax.spec.schema`): the same value passes or fails the same check in both.

* :class:`Filters` — a shaped-noise filter cascade ``[{order, cutoff_hz[, btype]}, ...]``;
* :class:`Steps` — ``mu_normalized`` as ``{sprung, unsprung}`` (each ≥ / > 0) or one number
  (kept as written: what one number means depends on the section, see
  :meth:`qcar_jax.spec.stepsize.StepSize.of`);
* :func:`reference` — the controller input ``control.reference``: a path, or mixing weights
  ``[w_sprung, w_unsprung]`` (not both 0).
"""

from __future__ import annotations

from collections.abc import Mapping

from qcar_jax.common.io import short_repr
from qcar_jax.spec.schema import (
    REQUIRED,
    Ctx,
    Number,
    Section,
    SpecError,
    Str,
    V,
    did_you_mean,
    join_key,
)
from qcar_jax.spec.stepsize import PATHS

__all__ = ["Filters", "Steps", "reference"]


class Filters(V):
    """A non-empty list of Butterworth sections ``{order, cutoff_hz, btype: low | high}``, each
    cutoff below ``ctx.fs / 2``.

    ``max_order``: the highest order of a section; ``max_sections``: the most sections (None:
    unbounded); ``fill_btype``: write ``btype: low`` where it is not given (else keep it absent,
    as ``best.yaml`` does: absent means low).
    """

    def __init__(self, default=REQUIRED, *, max_order: int, max_sections: int | None = None, fill_btype: bool = True,
                 sweepable: bool = True):
        self.default, self.max_order, self.max_sections = default, int(max_order), max_sections
        self.fill_btype, self.sweepable = fill_btype, sweepable

    def __call__(self, value, path: str, ctx: Ctx):
        if not isinstance(value, list) or not value:
            raise SpecError(path, f"must be a non-empty list of filter specs {{order, cutoff_hz, btype}}, got {short_repr(value)}")
        if self.max_sections is not None and len(value) > self.max_sections:
            raise SpecError(path, f"at most {self.max_sections} filter sections, got {len(value)}")
        spec = Section({
            "order": Number(integer=True, ge=1, le=self.max_order),
            "cutoff_hz": Number(gt=0),
            "btype": Str("low" if self.fill_btype else None, choices=("low", "high"), nullable=not self.fill_btype),
        })
        out = []
        for i, f in enumerate(value):
            where = join_key(path, i)
            s = spec(f, where, ctx)
            if not s["cutoff_hz"] < ctx.fs / 2:
                raise SpecError(join_key(where, "cutoff_hz"), f"must be below fs/2 = {ctx.fs / 2:g} Hz, got {s['cutoff_hz']:g}")
            if s["btype"] is None:
                del s["btype"]
            out.append(s)
        return out


class Steps(V):
    """``mu_normalized``: ``{sprung: x, unsprung: y}`` or one number; ``ge`` / ``gt`` bound each value."""

    def __init__(self, default=REQUIRED, *, gt=None, ge=None, sweepable: bool = True):
        self.default, self.gt, self.ge, self.sweepable = default, gt, ge, sweepable

    def __call__(self, value, path: str, ctx: Ctx):
        if isinstance(value, Mapping):
            return Section({p: Number(gt=self.gt, ge=self.ge) for p in PATHS})(value, path, ctx)
        return Number(gt=self.gt, ge=self.ge)(value, path, ctx)


def reference(value, path: str, ctx: Ctx):
    """``control.reference``: ``'unsprung'``, ``'sprung'`` or mixing weights ``[w_sprung, w_unsprung]``."""
    allowed = "'unsprung', 'sprung' or a mixing weight [w_sprung, w_unsprung]"
    if isinstance(value, str):
        if value not in PATHS:
            raise SpecError(path, f"must be {allowed}, got {short_repr(value)}{did_you_mean(value, PATHS)}")
        return value
    if isinstance(value, list) and len(value) == 2:
        w = [Number()(v, join_key(path, i), ctx) for i, v in enumerate(value)]
        if w[0] == 0 and w[1] == 0:
            raise SpecError(path, "mixing weights [w_sprung, w_unsprung] must not both be 0")
        return w
    raise SpecError(path, f"must be {allowed}, got {short_repr(value)}")
