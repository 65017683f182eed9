"""Settings fields that a sweep file and ``best.yaml`` share, as validators of the kit
(:mod:`qcar_jax.spec.schema`, whose ``Filters`` checks their noise-filter cascades): the same
value passes or fails the same check in both.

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
    V,
    did_you_mean,
    join_key,
)
from qcar_jax.spec.stepsize import PATHS

__all__ = ["Steps", "reference"]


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
