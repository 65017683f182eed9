"""``plant.drift``: relative linear drift of the rig's physical parameters over rig time (no JAX).

``{c_s: -0.3, k_u: -0.1, ..., duration_s: 1800, segment_s: 1.0}``: each named parameter of
m_s, m_u, k_s, k_u, c_s changes by the given fraction (> −1) linearly over ``duration_s`` of
rig time from the start of identification, then stays; the simulation holds it constant over
``segment_s`` (:class:`qcar_jax.sim.drift.DriftingRig`). ``qcar compare``'s ``plant.drift`` and a
sweep's ``plant.drift`` (:mod:`qcar_jax.spec.plant`) are both checked here.
"""

from __future__ import annotations

from qcar_jax.common.io import short_repr
from qcar_jax.spec.schema import Ctx, Custom, Number, Section, SpecError

__all__ = ["DRIFT_PARAMS", "DRIFT_KEYS", "check_drift", "drift_mapping", "drift_setting"]

DRIFT_PARAMS = ("m_s", "m_u", "k_s", "k_u", "c_s")
DRIFT_KEYS = DRIFT_PARAMS + ("duration_s", "segment_s")


def _relative_change(value, path, ctx):
    if value is None:
        return None
    try:
        return Number(gt=-1)(value, path, ctx)
    except SpecError:
        raise SpecError(path, f"must be a relative change > -1 (e.g. -0.3 = 30 % less), got {short_repr(value)}") from None


_SPEC = Section({
    **{k: Custom(_relative_change, None) for k in DRIFT_PARAMS},
    "duration_s": Number(gt=0, unit="s"),
    "segment_s": Number(1.0, gt=0, unit="s"),
})


def check_drift(drift, where: str) -> dict | None:
    """Validate a ``plant.drift`` mapping (None = a constant rig) ->
    ``{duration_s, segment_s, rel: {param: change}}``; a :class:`SpecError` names the key under ``where``."""
    if drift is None:
        return None
    s = _SPEC(drift, where, Ctx())
    rel = {k: s[k] for k in DRIFT_PARAMS if s[k] is not None}
    if not rel:
        raise SpecError(where, f"give at least one of {list(DRIFT_PARAMS)} (relative change over duration_s)")
    return {"duration_s": s["duration_s"], "segment_s": s["segment_s"], "rel": rel}


def drift_mapping(drift: dict | None) -> dict | None:
    """:func:`check_drift`'s result written back in the key form (``{c_s: -0.3, duration_s: 1800,
    segment_s: 1.0}``), which :func:`check_drift` accepts again (a validated sweep section keeps it)."""
    if drift is None:
        return None
    return {**drift["rel"], "duration_s": drift["duration_s"], "segment_s": drift["segment_s"]}


def drift_setting(value, path, ctx) -> dict | None:
    """``plant.drift`` as a :class:`~qcar_jax.spec.schema.Custom` validator: :func:`check_drift`
    (the one definition, shared with ``qcar compare``), kept in the key form (:func:`drift_mapping`)."""
    return drift_mapping(check_drift(value, path))
