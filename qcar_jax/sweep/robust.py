"""The ``robust`` selection aggregate: the worst case over seeds and plant variants.

``metric: {name: rms_error_pct_max, aggregate: robust, over: [seed, plant.effects.friction_n]}``
groups configurations by every setting *except* the ``over`` axes; a group's value is its
worst case over its members (the max for ``goal: minimize``, the min for ``maximize``), and a
group with a diverged member (any seed, any plant variant) is never selected (the rule of
every aggregate). The *nominal* variant is the first value of each non-seed ``over`` axis
(list the nominal plant first, e.g. ``friction_n: {values: [0, 20, 44]}``): :func:`summary`
records the pick on it alone next to the robust pick, and what the robust pick costs there.
The worst case and the eligibility rule are :mod:`qcar_jax.common.robust`'s (also
``qcar calibrate-rig``'s). Pure python + numpy.
"""

from __future__ import annotations

import math

import numpy as np

from qcar_jax.common.robust import WORST, score
from qcar_jax.sweep.config import Sweep, freeze

__all__ = ["aggregate_fn", "group_key", "group_value", "over_paths", "selection_groups", "summary"]


def over_paths(sweep: Sweep) -> tuple[str, ...]:
    """The axes a group spans: ``metric.over`` for ``robust``, else just ``seed``."""
    m = sweep.metric
    if m.aggregate == "robust":
        return tuple(dict.fromkeys(["seed", *m.over]))
    return ("seed",)


def group_key(sweep: Sweep, i: int, over) -> tuple:
    """Configuration ``i``'s settings up to the ``over`` axes (== ``Sweep.group_key`` for ``("seed",)``)."""
    return (sweep.is_baseline[i],) + tuple((q, freeze(v)) for q, v in sorted(sweep.rows[i].items()) if q not in over)


PLOT_AGGREGATES = {
    "max_over_seeds": np.max,
    "mean_over_seeds": np.mean,
    "median_over_seeds": np.median,
    "min_over_seeds": np.min,
    "robust": np.max,  # the worst case of a minimised metric (plots); select() uses robust.aggregate_fn (goal-aware)
}


def selection_groups(sweep: Sweep) -> tuple[np.ndarray, list[list[int]]]:
    """Rows grouped by their settings up to the seed (``robust``: up to the ``metric.over`` axes)."""
    over = over_paths(sweep)
    keys, members, gid = {}, [], np.empty(len(sweep), int)
    for i in range(len(sweep)):
        k = sweep.group_key(i) if over == ("seed",) else group_key(sweep, i, over)
        if k not in keys:
            keys[k] = len(members)
            members.append([])
        gid[i] = keys[k]
        members[keys[k]].append(i)
    return gid, members


def aggregate_fn(name: str, goal: str):
    """The reduction of a group's metric values for ``metric.aggregate`` ``name``."""
    if name == "robust":
        return WORST[goal]
    return {"max_over_seeds": np.max, "mean_over_seeds": np.mean, "median_over_seeds": np.median,
            "min_over_seeds": np.min}[name]


def group_value(values, diverged, agg) -> float:
    """A group's metric ``values`` reduced by ``agg`` (:func:`aggregate_fn`); NaN — never
    selected — when any member diverged or is not finite."""
    return float(score(values, diverged, reduce=agg))


def _num(x):
    return float(x) if x is not None and math.isfinite(float(x)) else None


def summary(sweep: Sweep, rows: dict, sel: dict, members: list[list[int]]) -> dict | None:
    """``summary.json``'s ``robust`` record: nominal vs robust pick (None unless ``robust``)."""
    m = sweep.metric
    if m.aggregate != "robust":
        return None
    over = [p for p in m.over if p != "seed"]
    nominal = {p: next(a.values[0] for a in sweep.axes if a.path == p) for p in over}
    vals = np.asarray(rows[m.name], float)
    div = np.asarray(rows["diverged"], bool)
    agg = aggregate_fn("robust", m.goal)
    sign = 1.0 if m.goal == "minimize" else -1.0

    def on_nominal(idx):
        nom = [i for i in idx if all(freeze(sweep.value(i, p)) == freeze(v) for p, v in nominal.items())]
        return (group_value(vals[nom], div[nom], agg) if nom else math.nan), nom

    table = []
    for g, idx in enumerate(members):
        v_nom, nom = on_nominal(idx)
        worst = group_value(vals[idx], div[idx], agg)
        table.append({"group": g, "nominal": v_nom, "worst_case": worst, "diverged_on_a_variant": bool(div[idx].any()),
                      "settings": {q: v for q, v in sweep.rows[idx[0]].items() if q not in ("seed", *over)},
                      "row": int(nom[0]) if nom else int(idx[0])})
    ok = [t for t in table if math.isfinite(t["nominal"])]
    nominal_pick = min(ok, key=lambda t: sign * t["nominal"]) if ok else None
    robust_pick = table[sel["group"]["group"]] if sel.get("group") else None

    def plain(t):
        if t is None:
            return None
        return {"settings": t["settings"], "row": t["row"], "on_nominal": _num(t["nominal"]),
                "worst_case": _num(t["worst_case"]), "diverged_on_a_variant": t["diverged_on_a_variant"]}

    cost = None
    if nominal_pick is not None and robust_pick is not None and math.isfinite(robust_pick["nominal"]):
        cost = sign * (robust_pick["nominal"] - nominal_pick["nominal"])
    return {
        "metric": m.name, "goal": m.goal, "over": list(m.over), "nominal_variant": nominal,
        "robust_pick": plain(robust_pick), "nominal_pick": plain(nominal_pick),
        "same_choice": bool(robust_pick is not None and nominal_pick is not None and robust_pick["group"] == nominal_pick["group"]),
        "cost_on_nominal": _num(cost),
        "n_groups_diverged_on_a_variant": sum(t["diverged_on_a_variant"] for t in table),
    }
