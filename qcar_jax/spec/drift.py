"""``plant.drift``: relative linear drift of the rig's physical parameters over rig time (no JAX).

``{c_s: -0.3, k_u: -0.1, ..., duration_s: 1800, segment_s: 1.0}``: each named parameter of
m_s, m_u, k_s, k_u, c_s changes by the given fraction (> −1) linearly over ``duration_s`` of
rig time from the start of identification, then stays; the simulation holds it constant over
``segment_s`` (:class:`qcar_jax.studies.scenarios.Rig`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

__all__ = ["DRIFT_PARAMS", "DRIFT_KEYS", "check_drift"]

DRIFT_PARAMS = ("m_s", "m_u", "k_s", "k_u", "c_s")
DRIFT_KEYS = DRIFT_PARAMS + ("duration_s", "segment_s")


def check_drift(drift, where: str) -> dict | None:
    """Validate a ``plant.drift`` mapping (None = a constant rig); ValueError names the key."""
    if drift is None:
        return None
    if not isinstance(drift, Mapping):
        raise ValueError(f"{where}: must be a mapping of {list(DRIFT_KEYS)}, got {drift!r}")
    unknown = [k for k in drift if k not in DRIFT_KEYS]
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; allowed: {list(DRIFT_KEYS)}")
    out = {"duration_s": drift.get("duration_s"), "segment_s": drift.get("segment_s", 1.0), "rel": {}}
    for k in ("duration_s", "segment_s"):
        v = out[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"{where}.{k}: must be a number > 0 [s], got {v!r}")
        out[k] = float(v)
    for k in DRIFT_PARAMS:
        if k in drift:
            v = drift[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= -1:
                raise ValueError(f"{where}.{k}: must be a relative change > -1 (e.g. -0.3 = 30 % less), got {v!r}")
            out["rel"][k] = float(v)
    if not out["rel"]:
        raise ValueError(f"{where}: give at least one of {list(DRIFT_PARAMS)} (relative change over duration_s)")
    return out
