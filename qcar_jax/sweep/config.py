"""Sweep files: YAML loading, validation ("did you mean"), and Cartesian grid expansion.

Pure python + numpy + yaml (no JAX). The format is documented in ``docs/sweeps.md``.
Every error is a :class:`SweepError` (a ``ValueError``) whose message starts with the full key
of the offending value in the one error-path syntax of :mod:`qcar_jax.spec.schema`, e.g.
``parameters["control.n_taps"].values[2]: must be an integer >= 1`` (:func:`load_sweep`: after
the file's name). An axis key names a setting by its dotted path as the file format has it
(``id.excitation.filters.0.cutoff_hz``; ``filters[0]`` is read as well).

A validated sweep is a :class:`Sweep`: the normalised base configuration (defaults filled),
the axes, and one row of overrides per configuration. ``Sweep.column(path)`` gives the
effective value of any setting for every configuration; ``Sweep.settings(i)`` the whole
nested configuration of row ``i``.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import math
import os
import re
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import yaml

from qcar_jax.common.io import (
    MAX_CONFIG_FILE_BYTES,
    decode_text,
    load_yaml_bounded,
    read_bytes_bounded,
    short_repr,
)
from qcar_jax.spec import full_car
from qcar_jax.spec.compare import NewRecording
from qcar_jax.spec.fields import reference
from qcar_jax.spec import twr as twr_spec
from qcar_jax.spec.limits import (  # (docs/sweeps.md "Limits"; re-exported)
    MAX_FILTER_ORDER,
    MAX_ITERATIONS,
    MAX_RUN_SAMPLES,
    MAX_TAPS,
)
from qcar_jax.spec.plant import PLANT, PlantSpec, twin_variants  # (the plant section; its home is spec/plant.py)
from qcar_jax.spec.schema import (
    Bool,
    Ctx,
    Custom,
    Filters,
    Number,
    Section,
    SpecError,
    Str,
    V,
    did_you_mean,
    join_key,
    setting_key,
    setting_parts,
    type_name,
)
from qcar_jax.spec.sweep import (
    AGGREGATES,
    ENGINE,
    GOALS,
    GRID,
    OUTPUT,
    EngineSpec,
    GridSpec,
    MetricSpec,
    OutputSpec,
)
from qcar_jax.sweep import recorded
from qcar_jax.sweep.registry import STAGES

__all__ = [
    "DEFAULT_MAX_CONFIGS",
    "MAX_FILTER_ORDER",
    "MAX_RUN_SAMPLES",
    "MAX_TAPS",
    "SCHEDULES",
    "Axis",
    "Sweep",
    "SweepError",
    "load_sweep",
    "parse_memory",
    "parse_sweep",
    "run_length",
    "setting_path",
    "split_path",
]

DEFAULT_MAX_CONFIGS = 100_000


SweepError = SpecError  # the sweep's name for it (one class: every settings error is a SpecError)


# --------------------------------------------------------------------------- composite settings
# the filter check best.yaml makes too (qcar_jax.spec.fields)
_filters = Filters(max_order=MAX_FILTER_ORDER)


def _file_path(value, path, ctx: Ctx) -> str:
    if not isinstance(value, str) or not value:
        raise SweepError(path, f"must be a file path, got {short_repr(value)}")
    return value if os.path.isabs(value) else os.path.normpath(os.path.join(ctx.base_dir, value))


def _signal(kind: str, nullable: bool = False):
    """``id.excitation`` / ``control.desired``: shaped noise, or a recorded file (``nullable``: or null)."""
    noise_fields = {
        "filters": Custom(_filters),
        "rms": Number(gt=0, unit="m/s"),
    }
    if kind == "desired":
        noise_fields["plant_method"] = Str("zoh", choices=("zoh", "tustin"))
    file_fields = {"file": Custom(_file_path), "scale": Number(1.0, gt=0)}
    if kind == "excitation":
        file_fields["column"] = Str(None, nullable=True)
    else:
        file_fields["columns"] = Custom(_two_strings, None)

    def fn(value, path, ctx):
        if value is None and nullable:
            return None
        if kind == "desired" and isinstance(value, Mapping) and "road" in value:
            if not full_car.is_full_car(ctx.preset):
                raise SweepError(join_key(path, "road"), "an ISO 8608 road desired is the full car's (plant.preset: full_car); "
                                                         "the quarter car's is {filters, rms, plant_method} or {file: PATH}")
            return Section({"road": full_car.ROAD_DESIRED})(value, path, ctx)
        if not isinstance(value, Mapping):
            raise SweepError(path, f"must be a mapping: either {{filters, rms}} (shaped noise) or {{file: PATH}}, got {short_repr(value)}")
        if "file" in value:
            value = {k: v for k, v in value.items() if k != "n_samples"}  # re-validating a normalised spec
            out = Section(file_fields)(value, path, ctx)
            where = join_key(path, "file")
            if kind == "excitation":
                data = _reraise(lambda: recorded.load_excitation(out["file"], out["column"], where), where)
            else:
                data = _reraise(lambda: recorded.load_desired(out["file"], out["columns"], where), where)
            out["n_samples"] = int(data.shape[0])
            return out
        return Section(noise_fields)(value, path, ctx)

    return fn


def _reraise(fn, where: str):
    """``fn()``; its ValueError (whose message starts with ``where``) as a SweepError at ``where``."""
    try:
        return fn()
    except SweepError:
        raise
    except (ValueError, FileNotFoundError) as exc:
        msg = str(exc)
        raise SweepError(where, msg[len(where) + 2:] if msg.startswith(where + ": ") else msg) from None


def _two_strings(value, path, ctx):
    if value is None:
        return None
    if not (isinstance(value, list) and len(value) == 2 and all(isinstance(v, str) for v in value)):
        raise SweepError(path, f"must be a list of two column names [sprung, unsprung], got {short_repr(value)}")
    return list(value)


def _id_mu_normalized(value, path, ctx):
    """``id.mu_normalized``: the quarter car's (:func:`_mu_normalized`) or the full car's
    (:func:`qcar_jax.spec.full_car.id_mu_normalized`)."""
    return (full_car.id_mu_normalized if full_car.is_full_car(ctx.preset) else _mu_normalized)(value, path, ctx)


def _control_mu_normalized(value, path, ctx):
    """``control.mu_normalized``: the quarter car's or the full car's (per error channel)."""
    return (full_car.control_mu_normalized if full_car.is_full_car(ctx.preset) else _mu_normalized)(value, path, ctx)


def _reference(value, path, ctx):
    """``control.reference``: the quarter car's (:func:`qcar_jax.spec.fields.reference`) or the
    full car's (a channel selection or mixing matrix, :func:`qcar_jax.spec.full_car.reference`)."""
    return (full_car.reference if full_car.is_full_car(ctx.preset) else reference)(value, path, ctx)


def _full_car_only(out, raw, path, ctx, keys):
    """Drop the full car's ``keys`` of a quarter car's section when not given (its normalised
    mapping is the one before them); refuse them when given."""
    if full_car.is_full_car(ctx.preset):
        return
    for k in keys:
        if out.get(k) is not None:
            raise SweepError(join_key(path, k), "applies to plant.preset: full_car only")
        out.pop(k, None)


def _mu_normalized(value, path, ctx):
    """A positive number, or {sprung: x, unsprung: y}."""
    if isinstance(value, Mapping):
        return Section({"sprung": Number(gt=0), "unsprung": Number(gt=0)})(value, path, ctx)
    return Number(gt=0)(value, path, ctx)


def _models(value, path, ctx):
    if value is None:
        return None
    if isinstance(value, Mapping):
        value = {k: v for k, v in value.items() if k != "n_taps"}  # re-validating a normalised spec
    out = Section({"file": Custom(_file_path)})(value, path, ctx)
    where = join_key(path, "file")
    m = _reraise(lambda: recorded.load_models(out["file"], where), where)
    out["n_taps"] = int(m.shape[1])
    return out


def _init(value, path, ctx):
    """``control.init``: one of :data:`qcar_jax.common.warmstart.INITS` (imported here: warmstart
    imports this package's wiener module)."""
    from qcar_jax.common.warmstart import INITS

    return Str(choices=INITS)(value, path, ctx)


def _init_file(value, path, ctx):
    """``control.init_file``: an ``.npz`` holding ``weights`` (``init: file``), or null."""
    if value is None:
        return None
    out = _file_path(value, path, ctx)
    if not os.path.isfile(out):
        raise SweepError(path, f"no such file: {out}")
    return out


def _power_normalization(value, path, ctx):
    """``{floor: G²}`` or ``{floor_ratio: x}`` (a fraction of the desired response's mean square;
    amplitude-independent). The step is μ_n · P̄ / (N · P_f) either way (qcar_jax.spec.stepsize)."""
    if value is None:
        return None
    out = Section({"floor": Number(None, gt=0, nullable=True, unit="G^2"),
                   "floor_ratio": Number(None, gt=0, nullable=True)})(value, path, ctx)
    if (out["floor"] is None) == (out["floor_ratio"] is None):
        raise SweepError(path, f"give exactly one of floor (G^2) or floor_ratio (a fraction of the desired response's mean square), got {short_repr(value)}")
    return out


# optax schedules a sweep may name: YAML name -> optax attribute. Arguments named
# *_steps / transition_begin may be given in seconds as *_s / transition_begin_s.
SCHEDULES = {
    "constant": "constant_schedule",
    "exponential_decay": "exponential_decay",
    "linear": "linear_schedule",
    "polynomial": "polynomial_schedule",
    "cosine_decay": "cosine_decay_schedule",
    "piecewise_constant": "piecewise_constant_schedule",
    "warmup_exponential_decay": "warmup_exponential_decay_schedule",
    "warmup_cosine_decay": "warmup_cosine_decay_schedule",
    "linear_onecycle": "linear_onecycle_schedule",
    "cosine_onecycle": "cosine_onecycle_schedule",
}
_SECONDS_ARGS = {"transition_steps": "transition_s", "decay_steps": "decay_s", "warmup_steps": "warmup_s",
                 "transition_begin": "transition_begin_s"}


def schedule_arguments(name: str) -> dict[str, bool]:
    """Argument names (seconds forms included) of the optax schedule ``name`` -> required?"""
    import inspect

    import optax

    sig = inspect.signature(getattr(optax, SCHEDULES[name]))
    out = {}
    for arg, p in sig.parameters.items():
        required = p.default is inspect.Parameter.empty and arg != "init_value"
        if arg == "boundaries_and_scales":
            out["boundaries_s"] = True
            out["scales"] = True
            continue
        out[arg] = required and arg not in _SECONDS_ARGS
        if arg in _SECONDS_ARGS:
            out[_SECONDS_ARGS[arg]] = False
            out[arg] = False
            out[f"__either__{arg}"] = required
    return out


def _mu_schedule(value, path, ctx):
    """``constant`` (or null), or ``{name: {arg: value}}`` naming an optax schedule (a multiplier on μ)."""
    if value is None or value == "constant":
        return "constant"
    if isinstance(value, str):
        raise SweepError(path, f"must be 'constant' or a mapping {{schedule_name: {{args}}}}, got {short_repr(value)}{did_you_mean(value, SCHEDULES)}; schedules: {list(SCHEDULES)}")
    if not isinstance(value, Mapping) or len(value) != 1:
        raise SweepError(path, f"must be 'constant' or a one-key mapping {{schedule_name: {{args}}}}, got {short_repr(value)}")
    (name, args), = value.items()
    if name not in SCHEDULES:
        raise SweepError(join_key(path, name), f"unknown schedule{did_you_mean(name, SCHEDULES)}; allowed: {list(SCHEDULES)}")
    p = join_key(path, name)
    args = {} if args is None else args
    if not isinstance(args, Mapping):
        raise SweepError(p, f"must be a mapping of schedule arguments, got {short_repr(args)}")
    known = schedule_arguments(name)
    visible = [k for k in known if not k.startswith("__")]
    out = {}
    for k, v in args.items():
        if k not in visible:
            raise SweepError(join_key(p, k), f"unknown argument of optax.{SCHEDULES[name]}{did_you_mean(k, visible)}; allowed: {visible}")
        if k == "boundaries_s" or k == "scales":
            if not isinstance(v, list) or not v:
                raise SweepError(join_key(p, k), f"must be a non-empty list of numbers, got {short_repr(v)}")
            out[k] = [Number(ge=0)(x, join_key(join_key(p, k), i), ctx) for i, x in enumerate(v)]
        elif k == "staircase":
            out[k] = Bool()(v, join_key(p, k), ctx)
        elif k.endswith("_s") or k in _SECONDS_ARGS:
            out[k] = Number(ge=0)(v, join_key(p, k), ctx)
        else:
            out[k] = Number()(v, join_key(p, k), ctx)
    for k, req in known.items():
        if k.startswith("__either__"):
            arg = k[len("__either__"):]
            if req and arg not in out and _SECONDS_ARGS[arg] not in out:
                raise SweepError(join_key(p, _SECONDS_ARGS[arg]), "missing (required; or give it in samples as " + arg + ")")
        elif req and k not in out:
            raise SweepError(join_key(p, k), "missing (required)")
    if ("boundaries_s" in out) != ("scales" in out) or ("boundaries_s" in out and len(out["boundaries_s"]) != len(out["scales"])):
        raise SweepError(p, "boundaries_s and scales must be lists of the same length")
    return {name: out}


def _id_check(out, raw, path, ctx):
    _full_car_only(out, raw, path, ctx, ("mode", "gap_s"))


def _control_check(out, raw, path, ctx):
    _full_car_only(out, raw, path, ctx, ("error_channels",))
    for key in ("mu_ratio_sprung", "mu_ratio_sprung_raw"):
        if isinstance(out["mu_normalized"], dict) and out[key] is not None:
            raise SweepError(join_key(path, key),
                             f"give either mu_normalized as a number with {key}, or mu_normalized as {{sprung, unsprung}}")
    if out["mu_ratio_sprung"] is not None and out["mu_ratio_sprung_raw"] is not None:
        raise SweepError(join_key(path, "mu_ratio_sprung_raw"), "give mu_ratio_sprung (normalised) or mu_ratio_sprung_raw, not both")


ID = Section({
    "excitation": Custom(_signal("excitation"), {"filters": [{"order": 4, "cutoff_hz": 60.0, "btype": "low"}], "rms": 0.05}),
    "n_taps": Number(150, integer=True, ge=1, le=MAX_TAPS),
    "mu_normalized": Custom(_id_mu_normalized, 0.2),
    "normalized": Bool(False),
    "eps": Number(1e-6, gt=0),
    "leakage": Number(0.0, ge=0),
    "duration_s": Number(None, gt=0, nullable=True, unit="s"),
    "mu_schedule": Custom(_mu_schedule, "constant"),
    # the final models held fixed on fresh excitation (qcar_jax.common.validation); charged as rig time
    "validation_s": Number(10.0, gt=0, unit="s"),
    # its shaping: null = id.excitation's (a new realisation; a recorded file: phase-randomised)
    "validation_excitation": Custom(_signal("excitation", nullable=True), None),
    # the full car's (spec/full_car.py): simultaneous | sequential excitation, the sequential gap [s]
    "mode": Str(None, choices=full_car.MODES, nullable=True),
    "gap_s": Number(None, ge=0, nullable=True, unit="s"),
}, check=_id_check)

_NEW_RECORDING = NewRecording(None)  # (the defaults: compare's)
NEW_RECORDING = Section({  # compare's keys (qcar_jax.spec.compare.NewRecording), desired in control.desired's form
    "desired": Custom(_signal("desired", nullable=True), None),  # null: control.desired's (same spectrum)
    "seed": Number(None, integer=True, ge=0, nullable=True),  # null: the configuration's seed + 1 (another realisation)
    "prepare_playbacks": Number(_NEW_RECORDING.prepare_playbacks, integer=True, ge=1, le=MAX_ITERATIONS),
}, nullable=True, sweepable=False)

CONTROL = Section({
    "desired": Custom(_signal("desired"), {"filters": [{"order": 4, "cutoff_hz": 50.0, "btype": "low"}], "rms": 0.05, "plant_method": "zoh"}),
    "models": Custom(_models, None),
    "reference": Custom(_reference, "unsprung"),
    "variant": Str("fxlms", choices=("fxlms", "modified", "prewhitened")),
    "n_taps": Number(350, integer=True, ge=1, le=MAX_TAPS),
    "delay": Number(115, integer=True, ge=0, le=MAX_TAPS, unit="samples"),
    "mu_normalized": Custom(_control_mu_normalized, 0.1),
    "mu_ratio_sprung": Number(None, gt=0, nullable=True),
    "mu_ratio_sprung_raw": Number(None, gt=0, nullable=True),
    "mu_schedule": Custom(_mu_schedule, "constant"),
    "leakage": Number(0.0, ge=0),
    "power_normalization": Custom(_power_normalization, None),
    "drive_limit": Number(None, gt=0, nullable=True, unit="m/s"),
    "dac_delay": Number(0, integer=True, ge=0, le=MAX_TAPS, unit="samples"),
    # warm start (qcar_jax.common.warmstart): zeros | wiener (from the identified models) | file (init_file)
    "init": Custom(_init, "zeros"),
    "init_file": Custom(_init_file, None),
    "error_channels": Custom(full_car.error_channels, None),  # the full car's (a channel selection; null: all)
}, check=_control_check)

# stage: twr — TwrSettings' fields (qcar_jax.spec.twr: the defaults, the checks), but seed:
# null (the configuration's seed) and the sweep's excitation filters (at least one, normalised)
TWR = Section({
    **twr_spec.FIELDS,
    "excitation": Section({
        "filters": Custom(_filters, _filters(twr_spec.FIELDS["excitation"].fields["filters"].default, "twr.excitation.filters", Ctx())),
        "rms": twr_spec.FIELDS["excitation"].fields["rms"],
    }),
    "seed": Number(None, integer=True, ge=0, nullable=True),  # null: the configuration's seed
}, check=twr_spec.check)


def _over(value, path, ctx):
    """``metric.over``: the axes a ``robust`` aggregate takes the worst case over."""
    if value is None:
        return None
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise SweepError(path, f"must be a non-empty list of axis paths (e.g. [seed, plant.effects.friction_n]), got {short_repr(value)}")
    value = [setting_path(v) for v in value]
    if len(set(value)) != len(value):
        raise SweepError(path, f"has repeated paths {short_repr(value)}")
    return value

_METRIC_DEFAULT = MetricSpec("")

# top-level keys that configure the run rather than a configuration (never axes)
RUN_KEYS = ("name", "description", "stage", "fs", "precision", "parameters", "baseline", "metric", "output", "engine", "grid")


def _top_fields(stage: str | None, preset: str | None = None) -> dict[str, V]:
    fc = full_car.is_full_car(preset)
    metric_names = (STAGES[stage].full_car_metric_names() if fc else STAGES[stage].metric_names()) if stage in STAGES else ()
    default_metric = STAGES[stage].default_metric if stage in STAGES else "rms_error_pct_max"
    if fc and stage in STAGES:
        default_metric = STAGES[stage].full_car_default_metric
    return {
        "name": Str(pattern=r"[A-Za-z0-9][A-Za-z0-9_.\-]*", sweepable=False),
        "description": Str("", sweepable=False),
        "stage": Str(choices=tuple(STAGES), sweepable=False),
        "fs": Number(1000.0, gt=0, sweepable=False, unit="Hz"),
        "duration_s": Number(None, gt=0, nullable=True, unit="s"),
        "precision": Str("float32", choices=("float32", "float64"), sweepable=False),
        "seed": Number(0, integer=True, ge=0),
        "plant": PLANT,
        "id": ID,
        "control": CONTROL,
        "parameters": Custom(lambda v, p, c: v, {}, sweepable=False),  # validated separately
        "baseline": Custom(lambda v, p, c: v, None, sweepable=False),  # validated separately
        "metric": Section({  # (MetricSpec's defaults; the stage's metric names)
            "name": Str(default_metric, choices=metric_names, sweepable=False),
            "goal": Str(_METRIC_DEFAULT.goal, choices=GOALS, sweepable=False),
            "aggregate": Str(_METRIC_DEFAULT.aggregate, choices=AGGREGATES, sweepable=False),
            "tolerance": Number(_METRIC_DEFAULT.tolerance, ge=0, sweepable=False),
            "over": Custom(_over, _METRIC_DEFAULT.over, sweepable=False),  # aggregate: robust only
        }, sweepable=False),
        "output": OUTPUT,
        "engine": ENGINE,
        "grid": GRID,
        "new_recording": NEW_RECORDING,  # stages control and twr: prepare on recording A, evaluate on B
        **({"twr": TWR} if stage == "twr" else {}),
    }


def _validate_config(raw, ctx: Ctx) -> dict:
    """Validate a whole (raw or normalised) configuration -> normalised nested dict."""
    if not isinstance(raw, Mapping):
        raise SweepError("", f"a sweep file must be a YAML mapping, got {type_name(raw)}")
    stage = raw.get("stage")
    plant = raw.get("plant")
    preset = plant.get("preset", PlantSpec.preset) if isinstance(plant, Mapping) else PlantSpec.preset
    preset = preset if isinstance(preset, str) else None
    fields = _top_fields(stage if isinstance(stage, str) else None, preset)
    if "stage" not in raw:
        known = list(_top_fields(None)) + ["twr"]
        unknown = [k for k in raw if k not in known]
        if unknown:  # a misspelt stage (stgae) is reported as what it is
            raise SweepError(join_key("", unknown[0]), f"unknown key{did_you_mean(unknown[0], known)}; allowed: {known}")
        raise SweepError("stage", f"missing (required): one of {list(STAGES)}")
    Str(choices=tuple(STAGES))(stage, "stage", ctx)
    ctx.fs = Number(1000.0, gt=0)(raw.get("fs", 1000.0), "fs", ctx)
    ctx.preset = preset
    if full_car.is_full_car(preset):
        ctl = raw.get("control")
        if ctl is None or isinstance(ctl, Mapping) and "desired" not in ctl:  # the full car's default desired: a road
            raw = {**raw, "control": {**(ctl or {}), "desired": copy.deepcopy(full_car.DEFAULT_ROAD)}}
    cfg = Section(fields)(raw, "", ctx)
    _check_lengths(cfg, raw)
    if full_car.is_full_car(preset):
        full_car.check_sweep(cfg)
    _check_new_recording(cfg)
    return cfg


def _check_new_recording(cfg: dict) -> None:
    """``new_recording`` (dropped when null, so a sweep without it is normalised as before)."""
    nr = cfg.pop("new_recording", None)
    if nr is None:
        if str(cfg["metric"]["name"]).startswith("new_recording_"):
            raise SweepError("metric.name", f"{cfg['metric']['name']} is recording B's: give new_recording (prepare on A, evaluate on B)")
        return
    if cfg["stage"] not in ("control", "twr"):
        raise SweepError("new_recording", f"applies to stages control and twr (prepare on recording A, evaluate on B), not {cfg['stage']}")
    if cfg["stage"] == "control" and cfg["control"]["mu_schedule"] != "constant":
        raise SweepError("new_recording", "runs with control.mu_schedule: constant (a schedule would restart on each record)")
    des = nr["desired"] if nr["desired"] is not None else cfg["control"]["desired"]
    if "file" in des and cfg["duration_s"] is None and "file" not in cfg["control"]["desired"]:
        raise SweepError("new_recording.desired", "a recorded B needs duration_s (B is played for the run length of A)")
    cfg["new_recording"] = nr


def new_recording(sweep: Sweep):
    """The sweep's ``new_recording`` as :class:`qcar_jax.spec.compare.NewRecording` (desired: a
    validated ``control.desired``-form mapping or None), or None."""
    nr = sweep.config.get("new_recording")
    return None if nr is None else NewRecording(nr["desired"], int(nr["prepare_playbacks"]), nr["seed"])


def _check_lengths(cfg: dict, raw) -> None:
    """Run lengths: with a recorded file the length is the file's unless a duration is given."""
    fs = cfg["fs"]
    exc = cfg["id"]["excitation"]
    if "file" in exc and cfg["id"]["duration_s"] is not None:
        if round(cfg["id"]["duration_s"] * fs) > exc["n_samples"]:
            raise SweepError("id.duration_s", f"{cfg['id']['duration_s']:g} s is longer than id.excitation.file ({exc['n_samples']} samples at fs = {fs:g} Hz)")
    runs = {"id": ("id.duration_s", cfg["id"]["duration_s"], exc, 60.0),
            "control": ("duration_s", cfg["duration_s"], cfg["control"]["desired"], 600.0)}
    for which in {"id": ("id",), "control": ("id", "control"), "twr": ("control",)}.get(cfg["stage"], ()):
        key, duration, signal, default_s = runs[which]
        recorded_n = signal["n_samples"] if isinstance(signal, Mapping) and "file" in signal else None
        n = (duration if duration is not None else default_s) * fs if duration is not None or recorded_n is None else recorded_n
        if not n <= MAX_RUN_SAMPLES:
            given = f"{duration:g} s" if duration is not None else (
                "the recorded file" if recorded_n is not None else f"the default {default_s:g} s")
            raise SweepError(key, f"{given} at fs = {fs:g} Hz is {n:.3g} samples, more than the {MAX_RUN_SAMPLES} allowed per run")
    des = cfg["control"]["desired"]
    if cfg["stage"] == "id" and isinstance(raw, Mapping) and raw.get("duration_s") is not None:
        raise SweepError("duration_s", "is the control run length; a stage id sweep uses id.duration_s")
    if "file" in des and cfg["duration_s"] is not None:
        if round(cfg["duration_s"] * fs) > des["n_samples"]:
            raise SweepError("duration_s", f"{cfg['duration_s']:g} s is longer than control.desired.file ({des['n_samples']} samples at fs = {fs:g} Hz)")


# --------------------------------------------------------------------------- paths
def split_path(path: str) -> list:
    """``"id.excitation.filters.0.cutoff_hz"`` (or ``filters[0]``) -> ``["id", "excitation", "filters", 0, "cutoff_hz"]``."""
    return setting_parts(path)


def setting_path(path: str) -> str:
    """A setting path in the sweep file's dotted form: ``"id.excitation.filters[0].cutoff_hz"``
    -> ``"id.excitation.filters.0.cutoff_hz"`` (unchanged when written so)."""
    return ".".join(str(p) for p in split_path(path))


def _dotted(prefix: str, key) -> str:
    return f"{prefix}.{key}" if prefix else str(key)


_MISSING = object()


def get_path(tree, parts, default=_MISSING):
    node = tree
    for p in parts:
        if isinstance(p, int) and isinstance(node, list) and 0 <= p < len(node) or isinstance(node, Mapping) and p in node:
            node = node[p]
        else:
            if default is _MISSING:
                raise KeyError(p)
            return default
    return node


def set_path(tree, parts, value):
    """Return a copy of ``tree`` with ``value`` at ``parts`` (containers on the way copied)."""
    if not parts:
        return value
    head, rest = parts[0], parts[1:]
    if isinstance(tree, list):
        out = list(tree)
        out[head] = set_path(out[head], rest, value)
        return out
    out = dict(tree) if isinstance(tree, Mapping) else {}
    out[head] = set_path(out.get(head), rest, value)
    return out


def sweepable_paths(cfg: dict) -> list[str]:
    """Every dotted path an axis may sweep: the settings of a configuration, leaves and nodes."""
    out = []

    def walk(node, prefix):
        if isinstance(node, Mapping):
            for k, v in node.items():
                if k == "n_samples":
                    continue
                p = _dotted(prefix, k)
                out.append(p)
                walk(v, p)
        elif isinstance(node, list) and node and all(isinstance(x, Mapping) for x in node):
            for i, v in enumerate(node):
                p = _dotted(prefix, i)
                out.append(p)
                walk(v, p)

    for key, val in cfg.items():
        if key in RUN_KEYS:
            continue
        out.append(key)
        walk(val, key)
    return out


# --------------------------------------------------------------------------- axes
@dataclasses.dataclass(frozen=True)
class Axis:
    """One swept setting: its dotted ``path`` and its normalised ``values`` (in order)."""

    path: str
    values: tuple
    spec: dict


def _axis_length(spec, where: str) -> int | None:
    """The number of values an axis spec asks for (None when the spec is malformed: then
    :func:`_axis_values` reports it)."""
    if not isinstance(spec, Mapping):
        return None
    if isinstance(spec.get("values"), list):
        return len(spec["values"])
    if "num" in spec:
        return Number(integer=True, ge=1)(spec["num"], join_key(where, "num"), Ctx())
    return None


def _axis_values(path: str, spec, where: str, field_check: Callable) -> list:
    """Expand a W&B-style axis spec (``values`` | ``value`` | ``min``/``max``/``num``[/``scale``])."""
    if not isinstance(spec, Mapping):
        raise SweepError(where, f"must be a mapping: {{values: [...]}} or {{min, max, num, scale: log|linear}}, got {short_repr(spec)}")
    allowed = ("values", "value", "min", "max", "num", "scale")
    for k in spec:
        if k not in allowed:
            raise SweepError(join_key(where, k), f"unknown key{did_you_mean(k, allowed)}; allowed: {list(allowed)}")
    if "values" in spec or "value" in spec:
        if any(k in spec for k in ("min", "max", "num", "scale")) or ("values" in spec and "value" in spec):
            raise SweepError(where, "give either values (or value) or min/max/num[/scale], not both")
        if "value" in spec:
            vals = [spec["value"]]
            return [field_check(vals[0], join_key(where, "value"))]
        vals = spec["values"]
        if not isinstance(vals, list):
            raise SweepError(join_key(where, "values"), f"must be a list, got {short_repr(vals)}")
        if not vals:
            raise SweepError(join_key(where, "values"), "is empty: an axis needs at least one value")
        out = [field_check(v, join_key(join_key(where, "values"), i)) for i, v in enumerate(vals)]
        return out
    missing = [k for k in ("min", "max", "num") if k not in spec]
    if missing:
        raise SweepError(join_key(where, missing[0]), "missing: an axis is {values: [...]} or {min, max, num[, scale]}")
    lo = field_check(spec["min"], join_key(where, "min"))
    hi = field_check(spec["max"], join_key(where, "max"))
    if isinstance(lo, bool) or not isinstance(lo, (int, float)):
        raise SweepError(where, "min/max/num applies to numeric settings only; use values: [...]")
    num = Number(integer=True, ge=1)(spec["num"], join_key(where, "num"), Ctx())
    scale = Str("linear", choices=("linear", "log"))(spec.get("scale", "linear"), join_key(where, "scale"), Ctx())
    if hi < lo:
        raise SweepError(join_key(where, "max"), f"must be >= min ({short_repr(lo)}), got {short_repr(hi)}")
    if num > 1 and lo == hi:
        raise SweepError(join_key(where, "num"), f"is {num} but min == max; use num: 1 or values: [...]")
    if scale == "log":
        if lo <= 0:
            raise SweepError(join_key(where, "min"), f"must be > 0 for scale: log, got {short_repr(lo)}")
        vals = np.geomspace(lo, hi, num) if num > 1 else np.array([lo])
    else:
        vals = np.linspace(lo, hi, num) if num > 1 else np.array([lo])
    if isinstance(lo, int):
        ints = dict.fromkeys(np.round(vals).astype(int).tolist())  # de-duplicated in order, linear time
        return [field_check(v, where) for v in ints]
    return [field_check(float(v), where) for v in vals.tolist()]


# --------------------------------------------------------------------------- the sweep
@dataclasses.dataclass
class Sweep:
    """A validated sweep: base configuration, axes, and one override row per configuration.

    Attributes:
      config: normalised base configuration (defaults filled, file paths absolute).
      axes: the swept settings, in file order (the grid is their Cartesian product).
      rows: per configuration, ``{path: value}`` overrides of ``config``; grid rows first,
        then the baseline rows (one per seed value) when the file defines a baseline.
      is_baseline: per configuration.
      dropped: combinations removed by ``grid.skip_invalid`` (with the reason), if any.
      source: the sweep file (or None); sha256: hash of its bytes (or of the YAML text).
      raw: the file's mapping as read.
      metric, engine_spec, output, grid: the run-level sections (:mod:`qcar_jax.spec.sweep`;
        ``config`` holds them too, as the file's normalised mapping).
    """

    config: dict
    axes: list[Axis]
    rows: list[dict]
    is_baseline: list[bool]
    baseline_label: str | None
    dropped: list[str]
    source: str | None
    sha256: str
    raw: dict
    metric: MetricSpec
    engine_spec: EngineSpec
    output: OutputSpec
    grid: GridSpec

    @property
    def name(self) -> str:
        return self.config["name"]

    @property
    def stage(self) -> str:
        return self.config["stage"]

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def axis_paths(self) -> list[str]:
        return [a.path for a in self.axes]

    def value(self, i: int, path: str):
        """Effective value of setting ``path`` in configuration ``i``."""
        return _resolve(self.config, self.rows[i], split_path(path))

    def column(self, path: str) -> list:
        """Effective value of ``path`` for every configuration (a list of length ``len(self)``)."""
        parts = split_path(path)
        related = set()
        for row in self.rows:
            related.update(q for q in row if _related(split_path(q), parts))
        if not related:
            v = get_path(self.config, parts)
            return [v] * len(self.rows)
        return [_resolve(self.config, row, parts) for row in self.rows]

    def settings(self, i: int) -> dict:
        """The full nested configuration of row ``i``."""
        cfg = copy.deepcopy(self.config)
        for q, v in self.rows[i].items():
            cfg = set_path(cfg, split_path(q), copy.deepcopy(v))
        return cfg

    def group_key(self, i: int) -> tuple:
        """Identifies configuration ``i`` up to its seed (rows differing only in seed share it)."""
        return (self.is_baseline[i],) + tuple(
            (q, freeze(v)) for q, v in sorted(self.rows[i].items()) if q != "seed"
        )


def freeze(v):
    if isinstance(v, Mapping):
        return tuple((k, freeze(x)) for k, x in sorted(v.items()))
    if isinstance(v, list):
        return tuple(freeze(x) for x in v)
    return v


def _related(q: list, p: list) -> bool:
    n = min(len(q), len(p))
    return q[:n] == p[:n]


def _resolve(base, row: dict, parts: list):
    node = get_path(base, parts, None)
    for q, v in row.items():
        qp = split_path(q)
        if qp == parts:
            node = v
        elif qp[: len(parts)] == parts:
            node = set_path(node, qp[len(parts):], v)
        elif parts[: len(qp)] == qp:
            node = get_path(v, parts[len(qp):], None)
    return node


def parse_memory(text) -> int:
    """``"2GB"``, ``"500MB"``, ``"1.5GiB"``, ``"4096"`` (bytes) -> bytes."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([kKmMgGtT]?)(i?)[bB]?\s*", str(text)[:100])
    if not m:
        raise ValueError(f"--max-memory: must look like 500MB or 2GB, got {short_repr(text)}")
    num, unit, binary = float(m.group(1)), m.group(2).upper(), m.group(3)
    base = 1024 if binary else 1000
    mult = {"": 1, "K": base, "M": base**2, "G": base**3, "T": base**4}[unit]
    if not num * mult < 2**62:
        raise ValueError(f"--max-memory: must be below 4 EiB, got {short_repr(text)}")
    out = int(num * mult)
    if out <= 0:
        raise ValueError(f"--max-memory: must be > 0, got {short_repr(text)}")
    return out


def load_sweep(path: str, *, max_configs: int = DEFAULT_MAX_CONFIGS, precision: str | None = None) -> Sweep:
    """Read and validate a sweep file. Raises :class:`SweepError` naming the file and the offending key."""
    try:
        data = read_bytes_bounded(path, max_bytes=MAX_CONFIG_FILE_BYTES, what="sweep file")
        raw = load_yaml_bounded(decode_text(data, f"sweep file {path}"), path)
    except ValueError as exc:  # (the message names the file)
        raise SweepError("", str(exc)) from None
    try:
        return parse_sweep(raw, base_dir=os.path.dirname(os.path.abspath(path)), source=path,
                           sha256=hashlib.sha256(data).hexdigest(), max_configs=max_configs, precision=precision)
    except SweepError as exc:
        raise exc.in_file(path) from None


def parse_sweep(raw, *, base_dir: str = ".", source: str | None = None, sha256: str | None = None,
                max_configs: int = DEFAULT_MAX_CONFIGS, precision: str | None = None) -> Sweep:
    """Validate an already-parsed sweep mapping (relative file paths resolve from ``base_dir``)."""
    if sha256 is None:
        sha256 = hashlib.sha256(yaml.safe_dump(raw, sort_keys=True).encode()).hexdigest()
    ctx = Ctx(base_dir=base_dir)
    if isinstance(raw, Mapping) and precision is not None:
        raw = dict(raw, precision=precision)
    cfg = _validate_config(raw, ctx)
    if cfg["output"]["dir"] is None:
        cfg["output"]["dir"] = os.path.join("runs", cfg["name"])
    paths = sweepable_paths(cfg)

    def checker(path):
        parts = split_path(path)

        def check(value, where):
            try:
                full = _validate_config(set_path(cfg, parts, value), Ctx(base_dir=base_dir))
            except SweepError as exc:
                raise _relocated(exc, path, where) from None
            return get_path(full, parts)

        return check

    # axes
    params = cfg["parameters"]
    if params is None:
        params = {}
    if not isinstance(params, Mapping):
        raise SweepError("parameters", f"must be a mapping of dotted setting paths to axes, got {short_repr(params)}")
    axes: list[Axis] = []
    for key, spec in params.items():
        where = join_key("parameters", key)
        path = setting_path(key) if isinstance(key, str) else key
        if not isinstance(path, str) or path not in paths:
            if isinstance(path, str) and path.split(".")[0] in RUN_KEYS:
                raise SweepError(where, f"{path.split('.')[0]!r} configures the run and cannot be swept")
            raise SweepError(where, f"unknown setting{did_you_mean(key, paths)}; an axis names a setting by its dotted path, e.g. control.mu_normalized")
        validator = _validator_at(path)
        if validator is not None and not validator.sweepable:
            raise SweepError(where, "cannot be swept")
        for other in axes:
            if _related(split_path(other.path), split_path(path)):
                raise SweepError(where, f"overlaps axis {other.path!r}: an axis may not sweep a setting inside another axis")
        n_grid = math.prod(len(a.values) for a in axes)
        n_values = _axis_length(spec, where)  # the grid is bounded before any value is made
        if n_values is not None and n_grid * n_values > max_configs:
            raise SweepError("parameters", f"the grid has at least {n_grid * n_values} configurations ({where} has "
                             f"{n_values} values), more than --max-configs {max_configs}")
        values = _axis_values(path, spec, where, checker(path))
        if len({repr(freeze(v)) for v in values}) != len(values):
            raise SweepError(where, f"has repeated values {short_repr(values)}")
        axes.append(Axis(path, tuple(values), dict(spec)))

    metric = MetricSpec.from_mapping(cfg["metric"])
    if full_car.is_full_car(cfg["plant"]["preset"]):
        for a in axes:
            if a.path == "plant":
                raise SweepError(join_key("parameters", a.path), "a full-car sweep sweeps the plant's parameters "
                                 "(plant.k_s_front, ...), not the whole plant section")
    if cfg["plant"].get("variants") is not None:
        axes.append(_variants_axis(cfg, axes, metric, max_configs))
    _check_metric_over(metric, cfg, axes)
    n_grid = math.prod(len(a.values) for a in axes)
    # baseline
    bl = cfg["baseline"]
    base_rows: list[dict] = []
    label = None
    if bl is not None:
        if not isinstance(bl, Mapping):
            raise SweepError("baseline", f"must be a mapping {{label: text, settings: {{dotted.path: value}}}}, got {short_repr(bl)}")
        for k in bl:
            if k not in ("label", "settings"):
                raise SweepError(join_key("baseline", k), f"unknown key{did_you_mean(k, ('label', 'settings'))}; allowed: ['label', 'settings']")
        label = Str("baseline")(bl.get("label", "baseline"), "baseline.label", ctx)
        sets = bl.get("settings") or {}
        if not isinstance(sets, Mapping):
            raise SweepError("baseline.settings", f"must be a mapping of dotted setting paths to values, got {short_repr(sets)}")
        joint = cfg
        keys = {}  # setting path -> the key as written
        for key, value in sets.items():
            where = join_key("baseline.settings", key)
            path = setting_path(key) if isinstance(key, str) else key
            if not isinstance(path, str) or path not in paths:
                raise SweepError(where, f"unknown setting{did_you_mean(key, paths)}")
            keys[path] = key
            joint = set_path(joint, split_path(path), value)
        try:  # the baseline's settings are validated together (they may depend on each other)
            full = _validate_config(joint, Ctx(base_dir=base_dir))
        except SweepError as exc:
            inside = [p for p in keys if _within(exc.path, p)]
            if inside:
                raise _relocated(exc, inside[0], join_key("baseline.settings", keys[inside[0]])) from None
            raise _relocated(exc, "", "baseline.settings") from None
        fixed = {path: get_path(full, split_path(path)) for path in keys}
        seed_axis = next((a for a in axes if a.path == "seed"), None)
        seeds = seed_axis.values if seed_axis else [fixed.get("seed", cfg["seed"])]
        for s in seeds:
            row = dict(fixed)
            if seed_axis is not None:
                row["seed"] = s
            base_rows.append(row)
    total = n_grid + len(base_rows)
    if total > max_configs:
        raise SweepError("parameters", f"the grid has {total} configurations, more than --max-configs {max_configs}")
    rows = [dict(zip((a.path for a in axes), combo)) for combo in itertools.product(*(a.values for a in axes))]
    is_baseline = [False] * len(rows) + [True] * len(base_rows)
    rows += base_rows
    sweep = Sweep(cfg, axes, rows, is_baseline, label, [], source, sha256, raw if isinstance(raw, dict) else {},
                  metric, EngineSpec.from_mapping(cfg["engine"]), OutputSpec.from_mapping(cfg["output"]), GridSpec.from_mapping(cfg["grid"]))
    _check_combinations(sweep)
    return sweep


def _within(error_path: str, setting: str) -> bool:
    """Whether an error's key path is the setting ``setting`` (dotted) or inside it."""
    own = setting_key(setting)
    return error_path == own or error_path.startswith(own) and error_path[len(own)] in ".["


def _relocated(exc: SweepError, setting: str, where: str) -> SweepError:
    """An error found validating a configuration in which ``setting`` holds the value the file
    names ``where`` (an axis value, a baseline setting): at or inside the setting it is named
    from ``where`` (``parameters["control.mu_normalized"].values[0].unsprung``); elsewhere
    (a constraint with another setting) ``where: <its path>: ...``."""
    own = setting_key(setting) if setting else None
    if own is not None and _within(exc.path, setting):
        return SweepError(where + exc.path[len(own):], exc.detail)
    return SweepError(where, f"{exc.path}: {exc.detail}" if exc.path else exc.detail)


def _check_metric_over(m: MetricSpec, cfg: dict, axes: list) -> None:
    """``metric.over`` names axes (or ``seed``) and goes with ``aggregate: robust`` only."""
    paths = [a.path for a in axes]
    if m.aggregate == "robust":
        if m.over is None:
            raise SweepError("metric.over", "missing: aggregate: robust needs over: [seed, plant.effects.<field>, ...] (axes to take the worst case over)")
        for i, p in enumerate(m.over):
            if p != "seed" and p not in paths:
                raise SweepError(join_key("metric.over", i), f"{short_repr(p)} is not an axis of this sweep{did_you_mean(p, paths)}; axes: {paths}")
    elif m.over is not None:
        raise SweepError("metric.over", f"applies to aggregate: robust only (aggregate is {m.aggregate!r})")


def _variants_axis(cfg: dict, axes: list, metric: MetricSpec, max_configs: int) -> Axis:
    """``plant.variants: {from_twin: N}``: the axis ``plant`` over the twin and N plants drawn
    from its uncertainty (:func:`qcar_jax.spec.plant.twin_variants`), for ``aggregate: robust``
    with ``plant`` in ``metric.over`` (the worst case over the variants)."""
    for a in axes:
        if a.path == "plant" or a.path.startswith("plant."):
            raise SweepError(join_key("parameters", a.path), "cannot be swept with plant.variants (the variants are the sweep's "
                             "plant axis); remove the axis or plant.variants")
    if metric.aggregate != "robust":
        raise SweepError("plant.variants", f"needs metric: {{aggregate: robust, over: [seed, plant]}} (the worst case over the "
                         f"variants), got aggregate {metric.aggregate!r}")
    if "plant" not in (metric.over or ()):
        raise SweepError("metric.over", f"plant.variants needs plant in over (the worst case over the variants), got {short_repr(metric.over)}")
    n = cfg["plant"]["variants"]["from_twin"] + 1
    n_grid = math.prod(len(a.values) for a in axes)
    if n_grid * n > max_configs:
        raise SweepError("plant.variants.from_twin", f"the grid has {n_grid * n} configurations ({n} plants x {n_grid}), "
                         f"more than --max-configs {max_configs}")
    values = twin_variants(cfg["plant"], "plant")
    return Axis("plant", tuple(values), {"variants": dict(cfg["plant"]["variants"])})


def _validator_at(path: str) -> V | None:
    node: Any = Section(_top_fields(None))
    for p in split_path(path):
        if isinstance(node, Section) and p in node.fields:
            node = node.fields[p]
        else:
            return node if isinstance(node, V) else None
    return node


def _check_combinations(sweep: Sweep) -> None:
    """Constraints between settings, over every configuration (vectorised)."""
    cfg = sweep.config
    fs = cfg["fs"]
    n = len(sweep)
    problems: list[tuple[str, np.ndarray, str]] = []

    def col(path):
        return sweep.column(path)

    def where_of(*paths):
        return paths  # named at report time, from the offending configuration (see _where)

    # identification length
    id_len = np.array([run_length(d, e, fs, 60.0) for d, e in zip(col("id.duration_s"), col("id.excitation"))])
    id_taps = np.array(col("id.n_taps"))
    bad = id_taps > id_len
    needs_id = sweep.stage == "id" or (sweep.stage == "control" and any(m is None for m in col("control.models")))
    if needs_id and bad.any():
        problems.append((where_of("id.n_taps"), bad, f"n_taps longer than the identification data ({int(id_len[bad][0])} samples)"))
    if sweep.stage == "control":
        c_len = np.array([run_length(d, e, fs, 600.0) for d, e in zip(col("duration_s"), col("control.desired"))])
        taps = np.array(col("control.n_taps"))
        delay = np.array(col("control.delay"))
        bad = taps > c_len
        if bad.any():
            problems.append((where_of("control.n_taps"), bad, f"n_taps longer than the control data ({int(c_len[bad][0])} samples)"))
        bad = delay >= taps
        if bad.any():
            problems.append((where_of("control.delay", "control.n_taps"), bad,
                             ("a delay no FIR of that length can use: the delay must be < control.n_taps "
                             "(a causal FIR of n taps places the delayed inverse at lags 0..n-1)")))
        ratio = col("control.mu_ratio_sprung")
        raw_ratio = col("control.mu_ratio_sprung_raw")
        mun = col("control.mu_normalized")
        bad = np.array([isinstance(m, dict) and (r is not None or q is not None) for m, r, q in zip(mun, ratio, raw_ratio)])
        if bad.any():
            problems.append((where_of("control.mu_ratio_sprung", "control.mu_normalized"), bad,
                             "give mu_ratio_sprung / mu_ratio_sprung_raw only with a numeric mu_normalized"))
        bad = np.array([r is not None and q is not None for r, q in zip(ratio, raw_ratio)])
        if bad.any():
            problems.append((where_of("control.mu_ratio_sprung", "control.mu_ratio_sprung_raw"), bad,
                             "give mu_ratio_sprung (normalised) or mu_ratio_sprung_raw, not both"))
        problems += _init_problems(col("control.init"), col("control.init_file"), taps)
    if not problems:
        return
    def _where(paths, i):
        out = []
        for p in paths:
            if sweep.is_baseline[i] and p in sweep.rows[i]:
                out.append(join_key("baseline.settings", p))
            elif p in sweep.axis_paths:
                out.append(join_key("parameters", p))
            else:
                out.append(setting_key(p))
        return " / ".join(out)

    if sweep.grid.skip_invalid:
        drop = np.zeros(n, bool)
        for paths, bad, why in problems:
            drop |= bad
            sweep.dropped.append(f"{_where(paths, int(np.flatnonzero(bad)[0]))}: {why} ({int(bad.sum())} configurations)")
        keep = ~drop
        if not keep.any():
            paths, bad, why = problems[0]
            raise SweepError(_where(paths, int(np.flatnonzero(bad)[0])), f"{why}; grid.skip_invalid left no configuration")
        sweep.rows = [r for r, k in zip(sweep.rows, keep) if k]
        sweep.is_baseline = [b for b, k in zip(sweep.is_baseline, keep) if k]
        return
    paths, bad, why = problems[0]
    i = int(np.flatnonzero(bad)[0])
    example = dict(sweep.rows[i]) or "(the base settings)"
    raise SweepError(_where(paths, i), f"{why}; {int(bad.sum())} of {n} configurations, e.g. {example}. "
                     "Fix the values, or set grid: {skip_invalid: true} to drop such combinations")


def _init_problems(inits, files, taps) -> list:
    """``control.init`` / ``control.init_file`` per configuration: a file exactly with ``init:
    file``, holding ``weights`` of ``control.n_taps`` taps (each distinct file read once)."""
    from qcar_jax.common.model_files import load_controller

    out = []
    bad = np.array([(i == "file") != (f is not None) for i, f in zip(inits, files)])
    if bad.any():
        out.append((("control.init_file", "control.init"), bad,
                    "init: file needs control.init_file (an .npz holding 'weights'), and init_file is only for init: file"))
    lengths: dict = {}
    for f in dict.fromkeys(f for i, f in zip(inits, files) if i == "file" and f is not None):
        try:
            lengths[f] = load_controller(f).shape[0]
        except ValueError as exc:
            raise SweepError("control.init_file", str(exc)) from None
    bad = np.array([i == "file" and f is not None and lengths[f] != L for i, f, L in zip(inits, files, taps)])
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        out.append((("control.init_file", "control.n_taps"), bad,
                    f"the controller in {files[k]} has {lengths[files[k]]} taps, not control.n_taps"))
    return out


def run_length(duration_s, signal, fs: float, default_s: float) -> int:
    """Samples of a run: ``duration_s``, else a recorded signal file's length, else ``default_s``."""
    if duration_s is not None:
        return round(duration_s * fs)
    if isinstance(signal, Mapping) and "file" in signal:
        return int(signal["n_samples"])
    return round(default_s * fs)



def run_samples(sweep: Sweep, i: int, which: str) -> int:
    """Number of samples of configuration ``i``'s ``"id"`` or ``"control"`` run."""
    fs = sweep.config["fs"]
    if which == "id":
        return run_length(sweep.value(i, "id.duration_s"), sweep.value(i, "id.excitation"), fs, 60.0)
    return run_length(sweep.value(i, "duration_s"), sweep.value(i, "control.desired"), fs, 600.0)
