"""Step-size schedules in numpy: the optax schedules a sweep may name, as μ multipliers.

The sweep (and ``best.yaml``'s ``control.mu_schedule``) names an optax schedule as
``{name: {arg: value}}``; arguments counted in steps may instead be given in seconds
(``transition_s``, ``decay_s``, ``warmup_s``, ``transition_begin_s``, ``boundaries_s``;
steps = round(seconds · fs)). ``init_value`` defaults to 1 (the schedule multiplies μ).
The rig cannot import optax (it imports JAX), so the formulas of optax 0.2 are restated here;
``tests/test_rig_steps.py`` checks them against optax itself.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping

import numpy as np

from qcar_jax.common.io import short_repr

__all__ = ["SCHEDULES", "check", "multipliers", "rig_form", "sweep_form"]

_SECONDS = {"transition_steps": "transition_s", "decay_steps": "decay_s", "warmup_steps": "warmup_s", "transition_begin": "transition_begin_s"}

# name -> {arg: default}; _REQ marks a required argument (steps args: either form)
_REQ = object()
SCHEDULES: dict[str, dict] = {
    "constant": {"value": 1.0},
    "exponential_decay": {"init_value": 1.0, "transition_steps": _REQ, "decay_rate": _REQ, "transition_begin": 0, "staircase": False, "end_value": None},
    "linear": {"init_value": 1.0, "end_value": _REQ, "transition_steps": _REQ, "transition_begin": 0},
    "polynomial": {"init_value": 1.0, "end_value": _REQ, "power": _REQ, "transition_steps": _REQ, "transition_begin": 0},
    "cosine_decay": {"init_value": 1.0, "decay_steps": _REQ, "alpha": 0.0, "exponent": 1.0},
    "piecewise_constant": {"init_value": 1.0, "boundaries_s": None, "scales": None},
    "warmup_exponential_decay": {"init_value": 1.0, "peak_value": _REQ, "warmup_steps": _REQ, "transition_steps": _REQ, "decay_rate": _REQ, "transition_begin": 0, "staircase": False, "end_value": None},
    "warmup_cosine_decay": {"init_value": 1.0, "peak_value": _REQ, "warmup_steps": _REQ, "decay_steps": _REQ, "end_value": 0.0, "exponent": 1.0},
    "linear_onecycle": {"transition_steps": _REQ, "peak_value": _REQ, "pct_start": 0.3, "pct_final": 0.85, "div_factor": 25.0, "final_div_factor": 1e4},
    "cosine_onecycle": {"transition_steps": _REQ, "peak_value": _REQ, "pct_start": 0.3, "div_factor": 25.0, "final_div_factor": 1e4},
}


# ``end_value_ratio``: the end value as a ratio of the initial one (what the sweep writes; with
# ``init_value`` 1, the multiplier's default, it is ``end_value``)
_ALIASES = {"end_value_ratio": "end_value"}


def _allowed(name):
    spec = SCHEDULES[name]
    out = []
    for arg in spec:
        out.append(arg)
        if arg in _SECONDS:
            out.append(_SECONDS[arg])
        if arg == "end_value" and name in ("exponential_decay", "warmup_exponential_decay"):
            out.append("end_value_ratio")
    return out


def check(schedule, where: str = "control.mu_schedule"):
    """Validate and normalise a schedule spec: ``"constant"`` or ``{name: {args}}``.

    Raises ``ValueError`` naming ``where`` and the offending key.
    """
    if schedule is None or schedule == "constant":
        return "constant"
    if not isinstance(schedule, Mapping) or len(schedule) != 1:
        raise ValueError(f"{where}: must be 'constant' or a one-key mapping {{schedule_name: {{args}}}}, got {short_repr(schedule)}")
    (name, args), = schedule.items()
    if name not in SCHEDULES:
        near = difflib.get_close_matches(str(name), list(SCHEDULES), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise ValueError(f"{where}.{name}: unknown schedule{hint}; allowed: {', '.join(SCHEDULES)}")
    w = f"{where}.{name}"
    args = {} if args is None else args
    if not isinstance(args, Mapping):
        raise ValueError(f"{w}: must be a mapping of schedule arguments, got {short_repr(args)}")
    allowed = _allowed(name)
    out = {}
    for key, val in args.items():
        if key not in allowed:
            near = difflib.get_close_matches(str(key), allowed, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise ValueError(f"{w}.{key}: unknown argument{hint}; allowed: {', '.join(allowed)}")
        if key == "staircase":
            if not isinstance(val, bool):
                raise ValueError(f"{w}.{key}: must be true or false, got {short_repr(val)}")
            out[key] = val
        elif key in ("boundaries_s", "scales"):
            if not isinstance(val, (list, tuple)) or not 0 < len(val) <= MAX_LIST or not all(_is_num(v) and v >= 0 for v in val):
                raise ValueError(f"{w}.{key}: must be a non-empty list of at most {MAX_LIST} numbers >= 0, got {short_repr(val)}")
            out[key] = [float(v) for v in val]
        elif key in ("end_value", "end_value_ratio") and val is None:
            out[key] = None
        else:
            if not _is_num(val):
                raise ValueError(f"{w}.{key}: must be a number, got {short_repr(val)}")
            if (key in _SECONDS or key in _SECONDS.values()) and val < 0:
                raise ValueError(f"{w}.{key}: must be >= 0, got {short_repr(val)}")
            out[key] = float(val) if not isinstance(val, int) else val
            if key in _SECONDS or key in _SECONDS.values():
                if float(val) > 1e9:
                    raise ValueError(f"{w}.{key}: must be <= 1e9, got {short_repr(val)}")
    for arg, default in SCHEDULES[name].items():
        if default is _REQ and arg not in out and _SECONDS.get(arg) not in out:
            alt = f" (or {_SECONDS[arg]} in seconds)" if arg in _SECONDS else ""
            raise ValueError(f"{w}.{arg}: missing required argument{alt}")
        if arg in _SECONDS and arg in out and _SECONDS[arg] in out:
            raise ValueError(f"{w}: give {arg} or {_SECONDS[arg]}, not both")
    if "end_value" in out and "end_value_ratio" in out:
        raise ValueError(f"{w}: give end_value or end_value_ratio, not both")
    if ("boundaries_s" in out) != ("scales" in out) or len(out.get("boundaries_s", ())) != len(out.get("scales", ())):
        raise ValueError(f"{w}: boundaries_s and scales must be lists of the same length")
    return {name: out}


MAX_LIST = 1000  # boundaries_s / scales entries


def rig_form(schedule, where: str = "control.mu_schedule"):
    """A sweep's validated ``mu_schedule`` in ``best.yaml``'s words, checked (:func:`check`;
    ValueError naming ``where`` when the rig cannot run it).

    An ``exponential_decay`` from 1 with its times in seconds is written with
    ``end_value_ratio`` for ``end_value`` (the same value: the multiplier starts at 1); every
    other schedule as it is (the rig runs every schedule a sweep may name, times in seconds
    or in steps)."""
    if schedule is None or schedule == "constant":
        return "constant"
    (name, args), = schedule.items()
    if name == "exponential_decay" and args.get("init_value", 1.0) == 1.0 and "transition_steps" not in args \
            and "transition_begin" not in args:
        out = {"decay_rate": args["decay_rate"], "transition_s": args["transition_s"]}
        for key in ("transition_begin_s", "staircase"):
            if key in args:
                out[key] = args[key]
        if args.get("end_value") is not None:
            out["end_value_ratio"] = args["end_value"]
        schedule = {name: out}
    return check(schedule, where)


def sweep_form(schedule):
    """The inverse of :func:`rig_form`: a ``best.yaml`` schedule as a sweep's ``mu_schedule``
    (``end_value_ratio`` as ``end_value``, null arguments dropped)."""
    if schedule is None or schedule == "constant":
        return "constant"
    (name, args), = schedule.items()
    out = {k: v for k, v in args.items() if v is not None and k != "end_value_ratio"}
    if args.get("end_value_ratio") is not None:
        out["end_value"] = args["end_value_ratio"]
    return {name: out}


def _is_num(v) -> bool:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        return False
    try:
        return bool(np.isfinite(float(v)))
    except OverflowError:  # an integer beyond float range
        return False


def _resolve(name, args, fs):
    """Arguments with defaults filled and seconds converted to steps."""
    p = {}
    for arg, default in SCHEDULES[name].items():
        if arg in args:
            p[arg] = args[arg]
        elif arg == "end_value" and args.get("end_value_ratio") is not None:
            p[arg] = args["end_value_ratio"] * p.get("init_value", 1.0)
        elif arg in _SECONDS and _SECONDS[arg] in args:
            p[arg] = int(round(args[_SECONDS[arg]] * fs))
        else:
            p[arg] = default
    return p


def _polynomial(t, init, end, power, steps, begin):
    if steps <= 0:
        return np.full_like(t, init)
    begin = max(begin, 0)
    c = np.clip(t - begin, 0, steps)
    return (init - end) * (1 - c / steps) ** power + end


def _exponential(t, init, steps, rate, begin, staircase, end):
    if steps <= 0 or rate == 0:
        return np.full_like(t, init)
    begin = max(begin, 0)
    dc = t - begin
    p = dc / steps
    if staircase:
        p = np.floor(p)
    v = np.where(dc <= 0, init, init * np.power(rate, p))
    if end is not None:
        v = np.maximum(v, end) if rate < 1.0 else np.minimum(v, end)
    return v


def _cosine(t, init, steps, alpha, exponent):
    if not steps > 0:
        raise ValueError(f"cosine decay needs decay steps > 0, got {steps}")
    c = np.minimum(t, steps)
    cd = 0.5 * (1 + np.cos(np.pi * c / steps))
    return init * ((1 - alpha) * cd**exponent + alpha)


def _piecewise_interp(t, kind, init, bands):
    boundaries, scales = zip(*sorted(bands.items())) if bands else ((), ())
    bounds = np.array((0,) + tuple(boundaries), dtype=float)
    values = np.cumprod(np.array((init,) + tuple(scales), dtype=float))
    sizes = np.maximum(bounds[1:] - bounds[:-1], 1)
    out = np.zeros_like(t)
    for i in range(len(sizes)):
        ind = (bounds[i] <= t) & (t < bounds[i + 1])
        pct = (t - bounds[i]) / sizes[i]
        if kind == "linear":
            v = (values[i + 1] - values[i]) * pct + values[i]
        else:
            v = values[i + 1] + (values[i] - values[i + 1]) / 2.0 * (np.cos(np.pi * pct) + 1)
        out = out + np.where(ind, v, 0.0)
    return out + (bounds[-1] <= t) * values[-1]


def multipliers(schedule, n: int, fs: float) -> np.ndarray:
    """The μ multiplier at samples ``k = 0 … n−1`` of the control phase, ``(n,)`` float64."""
    schedule = check(schedule)
    t = np.arange(int(n), dtype=float)
    if schedule == "constant":
        return np.ones_like(t)
    (name, args), = schedule.items()
    p = _resolve(name, args, fs)
    if name == "constant":
        return np.full_like(t, p["value"])
    if name == "exponential_decay":
        return _exponential(t, p["init_value"], p["transition_steps"], p["decay_rate"], p["transition_begin"], p["staircase"], p["end_value"])
    if name == "linear":
        return _polynomial(t, p["init_value"], p["end_value"], 1, p["transition_steps"], p["transition_begin"])
    if name == "polynomial":
        return _polynomial(t, p["init_value"], p["end_value"], p["power"], p["transition_steps"], p["transition_begin"])
    if name == "cosine_decay":
        return _cosine(t, p["init_value"], p["decay_steps"], p["alpha"], p["exponent"])
    if name == "piecewise_constant":
        v = np.full_like(t, p["init_value"])
        if p["boundaries_s"]:
            bands = {}
            for b, s in zip(p["boundaries_s"], p["scales"], strict=True):
                bands[int(round(b * fs))] = s
            for thr, s in sorted(bands.items()):
                v = np.where(t >= thr, s * v, v)
        return v
    if name in ("warmup_exponential_decay", "warmup_cosine_decay"):
        w = p["warmup_steps"]
        first = _polynomial(t, p["init_value"], p["peak_value"], 1, w, 0)
        if name == "warmup_exponential_decay":
            second = _exponential(t - w, p["peak_value"], p["transition_steps"], p["decay_rate"], p["transition_begin"], p["staircase"], p["end_value"])
        else:
            alpha = 0.0 if p["peak_value"] == 0.0 else p["end_value"] / p["peak_value"]
            second = _cosine(t - w, p["peak_value"], p["decay_steps"] - w, alpha, p["exponent"])
        return np.where(t < w, first, second)
    if name == "linear_onecycle":
        T = p["transition_steps"]
        if T <= 0:
            raise ValueError("control.mu_schedule.linear_onecycle: transition steps must be > 0")
        bands = {int(p["pct_start"] * T): p["div_factor"], int(p["pct_final"] * T): 1.0 / p["div_factor"], T: 1.0 / p["final_div_factor"]}
        return _piecewise_interp(t, "linear", p["peak_value"] / p["div_factor"], bands)
    if name == "cosine_onecycle":
        T = p["transition_steps"]
        if T <= 0:
            raise ValueError("control.mu_schedule.cosine_onecycle: transition steps must be > 0")
        bands = {int(p["pct_start"] * T): p["div_factor"], int(T): 1.0 / (p["div_factor"] * p["final_div_factor"])}
        return _piecewise_interp(t, "cosine", p["peak_value"] / p["div_factor"], bands)
    raise ValueError(f"control.mu_schedule: unsupported schedule {name!r}")  # pragma: no cover
