"""The rig-settings file ``best.yaml`` (schema ``qcar-rig-settings/1``) as typed settings.

:class:`RigSettings` (frozen dataclasses: :class:`IdSettings`, :class:`ControlSettings` with a
:class:`~qcar_jax.spec.stepsize.StepSize` each, :class:`TunedAt`, :class:`Provenance`) is the
one form: ``RigSettings.from_rig(mapping_or_path)`` reads a file (or its mapping) and
``.to_rig()`` gives the mapping a file holds (``.dump(path)`` writes it). A sweep and ``qcar
tune`` build one from the configuration they selected; ``qcar rig`` reads one. ``load`` /
``loads`` / ``validate`` / ``dump`` / ``dumps`` are the mapping forms of the same two steps.
Pure python + yaml + numpy (no JAX), so ``qcar rig`` stays light. Every error is a
:class:`~qcar_jax.spec.schema.SpecError` (a ``ValueError``) whose message starts with the full
dotted key of the offending value and says what is allowed; the checks a sweep makes on the
same settings hold here too (:mod:`qcar_jax.spec.fields`; ``control.delay < control.n_taps``,
``identification.n_taps`` at most the identification data).

Layout (defaults marked *default*)::

    schema: qcar-rig-settings/1
    fs: 1000.0                                  # Hz
    identification:
      excitation: {filters: [{order: 4, cutoff_hz: 60}], rms: 0.05}  # rms road velocity, m/s
      n_taps: 150
      mu_normalized: {sprung: 0.2, unsprung: 0.2}   # mu = mu_n / (n_taps * P_x); one number: both paths
      normalized: false                         # default; true = NLMS (mu_n is the NLMS step)
      leakage: 0.0                              # default
      duration_s: 60.0                          # default
      validation_s: 10.0                        # default; then the models held fixed on fresh noise
      validation_excitation: null               # default (= excitation's shaping); or {filters, rms}
    control:
      variant: fxlms                            # default; fxlms | modified | ...
      reference: unsprung                       # default; unsprung | sprung | [w_s, w_u]
      n_taps: 350
      delay: 115                                # samples
      mu_normalized: {sprung: 0.01, unsprung: 0.2}  # mu_i = mu_n,i / (n_taps * P_f,i); one number: both paths
      mu_schedule: constant                     # default; or an optax schedule {name: {args}}
                                                # (seconds forms: transition_s, ...; see spec.schedules)
      leakage: 0.0                              # default
      power_normalization: null                 # default; or {floor: 0.002 | floor_ratio: 0.05[, cutoff_hz: 0.3, order: 2]}
                                                # (then mu_i = mu_n,i * P̄_i / (n_taps * P_f,i), P̄ the desired's mean square)
      drive_limit: null                         # default; m/s of road velocity
      init: zeros                               # default; zeros | wiener | file (qcar_jax.common.warmstart)
      init_file: null                           # init: file only: an .npz holding weights (n_taps,);
                                                # relative to this file's folder (init_file_path)
    tuned_at:                                   # optional
      excitation_power: 0.0025                  # (m/s)^2
      filtered_reference_power: {sprung: 1.0e-6, unsprung: 4.0e-5}
      desired_power: {sprung: 1.0e-4, unsprung: 4.0e-4}   # G^2
    metrics: {rms_error_pct_sprung: 1.2, ...}   # optional, name -> number
    provenance: {sweep: name, sweep_sha256: hex, package_version: 0.1.0, created: ISO-8601}

``best_models.npz`` beside ``best.yaml`` holds ``models`` ``(2, L_id)`` [sprung, unsprung]
(:func:`qcar_jax.common.model_files.load_models` / ``dump_models``, re-exported here).
"""
from __future__ import annotations

import copy
import dataclasses
import io
import os
from collections.abc import Mapping
from typing import Any

import numpy as np
import yaml

from qcar_jax.common.io import did_you_mean, load_yaml_bounded, read_text_bounded, short_repr, write_text_atomic
from qcar_jax.common.model_files import (  # the model / controller files beside best.yaml (re-exported)
    MAX_MODELS_BYTES,
    MODELS_FILE,
    dump_controller,
    dump_models,
    load_controller,
    load_models,
)
from qcar_jax.common.validation import DEFAULT_VALIDATION_S
from qcar_jax.common.warmstart import INITS
from qcar_jax.spec import schedules, stepsize
from qcar_jax.spec.fields import Steps, reference
from qcar_jax.spec.schema import (
    REQUIRED,
    Bool,
    Ctx,
    Custom,
    Filters,
    List,
    Number,
    Section,
    SpecError,
    Str,
    join_key,
)
from qcar_jax.spec.stepsize import PATHS, StepSize

SCHEMA = "qcar-rig-settings/1"

# Bounds: every size is checked before anything is allocated from it.
MAX_FS_HZ = 20_000.0  # the rig loop is a python loop: 1 kHz, with room to spare
MAX_TAPS = 20_000  # per FIR (identification model, controller); the thesis rig used 700 and 1700
MAX_DURATION_S = 3600.0  # identification
MAX_RUN_SAMPLES = 4_000_000  # samples of any phase (about 66 min at 1 kHz)
MAX_FILTER_ORDER = 16
MAX_FILTERS = 8
MAX_RMS_M_S = 10.0  # excitation rms road velocity
MAX_SETTINGS_BYTES = 1 << 20  # a settings file is a few hundred bytes
MAX_VALUES = 100_000  # values in one settings mapping (YAML aliases can repeat a node)

__all__ = [
    "SCHEMA",
    "ControlSettings",
    "Excitation",
    "Filter",
    "IdSettings",
    "PowerNormalization",
    "Provenance",
    "RigSettings",
    "TunedAt",
    "validate",
    "load",
    "loads",
    "dump",
    "dumps",
    "example",
    "load_models",
    "dump_models",
    "load_controller",
    "dump_controller",
    "init_file_path",
    "models_path",
    "MAX_TAPS",
    "MAX_FS_HZ",
    "MAX_DURATION_S",
    "MAX_RUN_SAMPLES",
    "MAX_MODELS_BYTES",
    "MODELS_FILE",
    "MULTI_SCHEMA",
    "MultiRigSettings",
    "FULL_CAR_COMMANDS",
    "full_car_best",
    "settings_schema",
]


# --------------------------------------------------------------------------- the typed settings
@dataclasses.dataclass(frozen=True)
class Filter:
    """One Butterworth section of the excitation's shaping; ``btype`` None: not written (low)."""

    order: int
    cutoff_hz: float
    btype: str | None = None

    def to_rig(self) -> dict:
        out = {"order": int(self.order), "cutoff_hz": float(self.cutoff_hz)}
        if self.btype is not None:
            out["btype"] = self.btype
        return out


@dataclasses.dataclass(frozen=True)
class Excitation:
    """Shaped white noise: a cascade of ``filters`` (at least one), scaled to ``rms`` m/s of road velocity."""

    filters: tuple[Filter, ...]
    rms: float

    @classmethod
    def from_rig(cls, m: Mapping) -> Excitation:
        return cls(tuple(Filter(f["order"], f["cutoff_hz"], f.get("btype")) for f in m["filters"]), m["rms"])

    def to_rig(self) -> dict:
        return {"filters": [f.to_rig() for f in self.filters], "rms": float(self.rms)}


@dataclasses.dataclass(frozen=True)
class IdSettings:
    """``identification``: LMS (or NLMS) of both paths on shaped noise, then a validation segment."""

    excitation: Excitation
    n_taps: int
    step: StepSize  # mu_normalized: mu = mu_n / (n_taps * P_x), or the NLMS step itself
    normalized: bool = False  # NLMS
    leakage: float = 0.0
    duration_s: float = 60.0  # adapting [s]
    validation_s: float = DEFAULT_VALIDATION_S  # then the models held fixed on fresh noise [s]
    validation_excitation: Excitation | None = None  # its shaping (None: the excitation's)

    def raw_steps(self, excitation_power) -> np.ndarray:
        """Raw steps ``(2,)`` [sprung, unsprung] for the excitation's mean square P_x [(m/s)²]."""
        return np.asarray(self.step.raw(self.n_taps, excitation_power, nlms=self.normalized), float)

    def to_rig(self) -> dict:
        v = self.validation_excitation
        return {
            "excitation": self.excitation.to_rig(),
            "validation_s": float(self.validation_s),
            "validation_excitation": None if v is None else v.to_rig(),
            "n_taps": int(self.n_taps),
            "mu_normalized": self.step.to_mapping(),
            "normalized": bool(self.normalized),
            "leakage": float(self.leakage),
            "duration_s": float(self.duration_s),
        }


@dataclasses.dataclass(frozen=True)
class PowerNormalization:
    """The FxLMS error divided by max(P_env,k, floor): ``floor`` [G²] or ``floor_ratio`` (of P̄);
    the envelope's low-pass ``cutoff_hz`` / ``order`` (None: not written, the defaults 0.3 Hz / 2)."""

    floor: float | None = None
    floor_ratio: float | None = None
    cutoff_hz: float | None = None
    order: int | None = None

    def to_rig(self) -> dict:
        out = {k: getattr(self, k) for k in ("floor", "floor_ratio") if getattr(self, k) is not None}
        if self.cutoff_hz is not None:
            out["cutoff_hz"] = float(self.cutoff_hz)
        if self.order is not None:
            out["order"] = int(self.order)
        return out


@dataclasses.dataclass(frozen=True)
class ControlSettings:
    """``control``: FxLMS (``variant``) from ``init`` on the desired response."""

    n_taps: int
    delay: int  # samples, < n_taps
    step: StepSize  # mu_normalized: mu_i = mu_n,i [* P̄_i] / (n_taps * P_f,i)
    variant: str = "fxlms"
    reference: str | tuple[float, float] = "unsprung"  # a path, or [w_sprung, w_unsprung]
    mu_schedule: Any = "constant"  # "constant" or {schedule: {args}} (qcar_jax.spec.schedules)
    leakage: float = 0.0
    power_normalization: PowerNormalization | None = None
    drive_limit: float | None = None  # m/s of road velocity
    init: str = "zeros"  # zeros | wiener | file (qcar_jax.common.warmstart)
    init_file: str | None = None  # init: file only; relative to the settings file's folder

    def raw_steps(self, filtered_reference_power, desired_power=None) -> np.ndarray:
        """Raw steps ``(2,)`` for the filtered references' mean squares P_f,i (and, power-normalised,
        the desired responses' P̄_i [G²], which the step then refers to)."""
        pbar = None if self.power_normalization is None else desired_power
        return np.asarray(self.step.raw(self.n_taps, filtered_reference_power, pbar), float)

    def to_rig(self) -> dict:
        ref = self.reference if isinstance(self.reference, str) else [float(w) for w in self.reference]
        return {
            "variant": self.variant,
            "reference": ref,
            "n_taps": int(self.n_taps),
            "delay": int(self.delay),
            "mu_normalized": self.step.to_mapping(),
            "mu_schedule": copy.deepcopy(self.mu_schedule),
            "leakage": float(self.leakage),
            "power_normalization": None if self.power_normalization is None else self.power_normalization.to_rig(),
            "drive_limit": None if self.drive_limit is None else float(self.drive_limit),
            "init": self.init,
            "init_file": self.init_file,
        }


def _paths(values) -> dict | None:
    return None if values is None else {p: float(v) for p, v in zip(PATHS, values)}


@dataclasses.dataclass(frozen=True)
class TunedAt:
    """The signal powers of the simulation the settings were tuned on (None: not recorded)."""

    excitation_power: float | None = None  # (m/s)²
    filtered_reference_power: tuple[float, float] | None = None  # [sprung, unsprung]
    desired_power: tuple[float, float] | None = None  # G² [sprung, unsprung]

    def to_rig(self) -> dict:
        out: dict[str, Any] = {}
        if self.excitation_power is not None:
            out["excitation_power"] = float(self.excitation_power)
        for key in ("filtered_reference_power", "desired_power"):
            if getattr(self, key) is not None:
                out[key] = _paths(getattr(self, key))
        return out


_PROV_KEYS = ("sweep", "sweep_sha256", "package_version", "created")


@dataclasses.dataclass(frozen=True)
class Provenance:
    """Where the settings come from (None: not recorded)."""

    sweep: str | None = None
    sweep_sha256: str | None = None
    package_version: str | None = None
    created: str | None = None  # ISO-8601 UTC

    def to_rig(self) -> dict:
        return {k: getattr(self, k) for k in _PROV_KEYS if getattr(self, k) is not None}


@dataclasses.dataclass(frozen=True)
class RigSettings:
    """The rig-settings file ``qcar-rig-settings/1``: checked on construction (a
    :class:`~qcar_jax.spec.schema.SpecError` naming the dotted key)."""

    fs: float  # Hz
    identification: IdSettings
    control: ControlSettings
    tuned_at: TunedAt | None = None
    metrics: Mapping | None = None  # name -> number | string | bool | null
    provenance: Provenance | None = None
    _rig: dict = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "_rig", _validate(self._mapping()))

    # ---- the file's form
    @classmethod
    def from_rig(cls, source) -> RigSettings:
        """From a ``best.yaml`` path (errors name the file) or its mapping (errors name the key)."""
        if isinstance(source, RigSettings):
            return source
        if isinstance(source, (str, os.PathLike)):
            path = os.fspath(source)
            text = read_text_bounded(path, MAX_SETTINGS_BYTES)  # (its errors name the file)
            obj = _parse(text, path)
            return _with_source(path, lambda: cls._of_valid(_validate(obj)))
        return cls._of_valid(_validate(source))

    def to_rig(self) -> dict:
        """The mapping ``best.yaml`` holds: canonical key order, defaults filled, plain python values."""
        return copy.deepcopy(self._rig)

    def dumps(self) -> str:
        """The YAML text of :meth:`to_rig`."""
        return _settings_text(f"rig settings ({SCHEMA})", self.to_rig())

    def dump(self, path: str | os.PathLike) -> None:
        """Write :meth:`dumps` to ``path`` atomically."""
        write_text_atomic(path, self.dumps())

    def replace(self, **changes) -> RigSettings:
        """A copy with fields replaced (checked again)."""
        return dataclasses.replace(self, **changes)

    # ---- internals
    def _mapping(self) -> dict:
        out: dict[str, Any] = {"schema": SCHEMA, "fs": self.fs, "identification": self.identification.to_rig(),
                               "control": self.control.to_rig()}
        if self.tuned_at is not None:
            out["tuned_at"] = self.tuned_at.to_rig()
        if self.metrics is not None:
            out["metrics"] = dict(self.metrics)
        if self.provenance is not None:
            out["provenance"] = self.provenance.to_rig()
        return out

    @classmethod
    def _of_valid(cls, m: dict) -> RigSettings:
        """From a validated mapping."""
        i, c = m["identification"], m["control"]
        ve = i["validation_excitation"]
        ident = IdSettings(Excitation.from_rig(i["excitation"]), i["n_taps"], StepSize.of(i["mu_normalized"]),
                           i["normalized"], i["leakage"], i["duration_s"], i["validation_s"],
                           None if ve is None else Excitation.from_rig(ve))
        pn = c["power_normalization"]
        ref = c["reference"] if isinstance(c["reference"], str) else tuple(c["reference"])
        ctrl = ControlSettings(c["n_taps"], c["delay"], StepSize.of(c["mu_normalized"]), c["variant"], ref,
                               c["mu_schedule"], c["leakage"], None if pn is None else PowerNormalization(**pn),
                               c["drive_limit"], c["init"], c["init_file"])
        t = m.get("tuned_at")
        tuned = None if t is None else TunedAt(
            t.get("excitation_power"),
            None if "filtered_reference_power" not in t else tuple(t["filtered_reference_power"][p] for p in PATHS),
            None if "desired_power" not in t else tuple(t["desired_power"][p] for p in PATHS))
        p = m.get("provenance")
        return cls(m["fs"], ident, ctrl, tuned, m.get("metrics"), None if p is None else Provenance(**p))


# --------------------------------------------------------------------------- the schema (validator kit)
def _plain(obj, budget=None):
    """numpy scalars / arrays / tuples -> plain python for yaml.safe_dump.

    At most ``MAX_VALUES`` values in all: YAML aliases can make a small file a huge tree."""
    budget = [MAX_VALUES] if budget is None else budget
    budget[0] -= 1
    if budget[0] < 0:
        raise ValueError(f"settings: more than {MAX_VALUES} values (repeated YAML aliases?); a settings file holds a few dozen")
    if isinstance(obj, Mapping):
        return {str(k): _plain(v, budget) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        if obj.size > MAX_VALUES:
            raise ValueError(f"settings: an array of {obj.size} values; at most {MAX_VALUES}")
        return _plain(obj.tolist(), budget)
    if isinstance(obj, (list, tuple)):
        return [_plain(v, budget) for v in obj]
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    return obj


def _schema(value, path, ctx):
    if value != SCHEMA:
        raise SpecError(path, f"must be {SCHEMA!r}, got {short_repr(value)}")
    return SCHEMA


def _fs(value, path, ctx: Ctx):
    """``fs`` [Hz]; the filters and cutoffs after it are checked against it (``ctx.fs``)."""
    ctx.fs = Number(gt=0, le=MAX_FS_HZ)(value, path, ctx)
    return ctx.fs


def _path_values(value, path, ctx) -> dict:
    """``{sprung: x, unsprung: y}`` (each >= 0); one number is both paths'."""
    v = Steps(ge=0)(value, path, ctx)
    return dict(v) if isinstance(v, Mapping) else {p: v for p in PATHS}


def _variant(value, path, ctx):
    if not isinstance(value, str) or not value.strip():
        raise SpecError(path, f"must be a non-empty string such as 'fxlms' or 'modified', got {short_repr(value)}")
    return value


def _schedule(value, path, ctx):
    try:
        return schedules.check(value, path)
    except SpecError:
        raise
    except ValueError as exc:  # schedules.check names the key: "control.mu_schedule.x.y: ..."
        where, _, rest = str(exc).partition(": ")
        raise SpecError(where, rest) from None


_PN = Section({"floor": Number(None, gt=0, nullable=True), "floor_ratio": Number(None, gt=0, nullable=True),
               "cutoff_hz": Number(None, gt=0, nullable=True), "order": Number(None, integer=True, ge=1, le=MAX_FILTER_ORDER, nullable=True)})


def _power_normalization(value, path, ctx):
    if value is None:
        return None
    pn = _PN(value, path, ctx)
    given = [k for k in ("floor", "floor_ratio") if pn[k] is not None]
    if len(given) != 1:
        raise SpecError(path, "give exactly one of floor (G^2) or floor_ratio (a fraction of the desired response's mean "
                              f"square), got {short_repr(value)}")
    if pn["cutoff_hz"] is not None and not pn["cutoff_hz"] < ctx.fs / 2:
        raise SpecError(join_key(path, "cutoff_hz"), f"must be below fs/2 = {ctx.fs / 2:g} Hz, got {pn['cutoff_hz']:g}")
    out = {given[0]: pn[given[0]]}
    out.update({k: pn[k] for k in ("cutoff_hz", "order") if k in value and pn[k] is not None})
    return out


def _init_file(value, path, ctx):
    if value is not None and not (isinstance(value, str) and value):
        raise SpecError(path, f"must be a path to an .npz holding 'weights', or null, got {short_repr(value)}")
    return value


def _metrics(value, path, ctx):
    if value is None:
        return None
    if not isinstance(value, Mapping):
        raise SpecError(path, f"must be a mapping name -> number, got {short_repr(value)}")
    out = {}
    for key, val in value.items():
        if not (val is None or isinstance(val, (bool, str, int, float))):  # NaN / inf allowed: a metric may be undefined
            raise SpecError(join_key(path, key), f"must be a number, string, bool or null, got {short_repr(val)}")
        out[str(key)] = val
    return out


def _provenance(value, path, ctx):
    if value is None:
        return None
    p = Section({k: Custom(lambda v, w, c: v, None) for k in _PROV_KEYS})(value, path, ctx)
    out = {}
    for key in _PROV_KEYS:
        if key in value:
            val = p[key]
            if not isinstance(val, (str, int, float)) or isinstance(val, bool):
                raise SpecError(join_key(path, key), f"must be a string, got {short_repr(val)}")
            out[key] = str(val)
    return out


def _required(section: Section) -> Section:
    section.default = REQUIRED
    return section


def _excitation(nullable=False) -> Section:
    """Shaped noise ``{filters, rms}`` (rms road velocity, m/s): the sweep's filter check, the rig's bounds."""
    return Section({"filters": Filters(max_order=MAX_FILTER_ORDER, max_sections=MAX_FILTERS, fill_btype=False),
                    "rms": Number(gt=0, le=MAX_RMS_M_S)}, nullable=nullable)


def _id_check(out, raw, path, ctx):
    n = out["duration_s"] * ctx.fs
    if n > MAX_RUN_SAMPLES:
        raise SpecError(join_key(path, "duration_s"), f"duration_s x fs must be at most {MAX_RUN_SAMPLES} samples, "
                                                      f"got {out['duration_s']:g} s at {ctx.fs:g} Hz")
    if out["n_taps"] > round(n):
        raise SpecError(join_key(path, "n_taps"), f"must be at most the identification data, duration_s x fs = {round(n)} "
                                                  f"samples, got {out['n_taps']}")


def _control_check(out, raw, path, ctx):
    if out["init"] == "file" and out["init_file"] is None:
        raise SpecError(join_key(path, "init_file"), "init: file needs a path to an .npz holding 'weights'")
    if out["init"] != "file" and out["init_file"] is not None:
        raise SpecError(join_key(path, "init_file"), f"only with init: file (init is {out['init']!r})")
    if out["delay"] >= out["n_taps"]:
        raise SpecError(join_key(path, "delay"), f"must be < control.n_taps = {out['n_taps']} (a causal FIR of n taps places "
                                                 f"the delayed inverse at lags 0..n-1), got {out['delay']}")


_SETTINGS = Section({
    "schema": Custom(_schema),
    "fs": Custom(_fs),
    # (the key order of the file as written)
    "identification": _required(Section({
        "excitation": _required(_excitation()),
        "validation_s": Number(DEFAULT_VALIDATION_S, gt=0, le=MAX_DURATION_S),
        "validation_excitation": _excitation(nullable=True),
        "n_taps": Number(integer=True, ge=1, le=MAX_TAPS),
        "mu_normalized": Custom(lambda v, p, c: _path_values(v, p, c)),
        "normalized": Bool(False),
        "leakage": Number(0.0, ge=0),
        "duration_s": Number(60.0, gt=0, le=MAX_DURATION_S),
    }, check=_id_check)),
    "control": _required(Section({
        "variant": Custom(_variant, "fxlms"),
        "reference": Custom(reference, "unsprung"),
        "n_taps": Number(integer=True, ge=1, le=MAX_TAPS),
        "delay": Number(integer=True, ge=0, le=MAX_TAPS),
        "mu_normalized": Custom(lambda v, p, c: _path_values(v, p, c)),
        "mu_schedule": Custom(_schedule, "constant"),
        "leakage": Number(0.0, ge=0),
        "power_normalization": Custom(_power_normalization, None),
        "drive_limit": Number(None, gt=0, nullable=True),
        "init": Str("zeros", choices=INITS),
        "init_file": Custom(_init_file, None),
    }, check=_control_check)),
    "tuned_at": Section({"excitation_power": Number(None, ge=0, nullable=True),
                         "filtered_reference_power": Custom(_path_values, None),
                         "desired_power": Custom(_path_values, None)}, nullable=True),
    "metrics": Custom(_metrics, None),
    "provenance": Custom(_provenance, None),
})


def _validate(obj) -> dict:
    """The normalised mapping of a settings mapping (defaults filled; absent optional parts dropped)."""
    out = _SETTINGS(_plain(obj), "", Ctx())
    if out["tuned_at"] is not None:
        out["tuned_at"] = {k: v for k, v in out["tuned_at"].items() if v is not None}
    return {k: v for k, v in out.items() if v is not None or k not in ("tuned_at", "metrics", "provenance")}



def _settings_text(what: str, mapping: dict) -> str:
    """A settings file's YAML text: a header line naming ``what`` it is, then ``mapping`` in its key order."""
    buf = io.StringIO()
    buf.write(f"# {what}; read by `qcar rig --settings FILE`\n")
    yaml.safe_dump(mapping, buf, sort_keys=False, default_flow_style=None, width=100)
    return buf.getvalue()

def _parse(text: str, source: str):
    """The YAML of a settings file (aliases bounded, duplicate keys refused); errors start with ``source``."""
    obj = load_yaml_bounded(text, source, max_nodes=MAX_VALUES)
    if obj is None:
        raise ValueError(f"{source}: empty settings file")
    return obj


def _with_source(source: str, fn):
    """``fn()``, its ``ValueError`` prefixed with ``source`` (the file)."""
    try:
        return fn()
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None


# --------------------------------------------------------------------------- mapping forms
def validate(obj: Mapping) -> dict:
    """Check a settings mapping against ``qcar-rig-settings/1``; return a normalised copy
    (:meth:`RigSettings.from_rig` then :meth:`RigSettings.to_rig`).

    Defaults are filled in, numbers become python floats/ints, ``mu_normalized`` given as one
    number becomes ``{sprung: x, unsprung: x}``. Raises ``SpecError`` naming the dotted key.
    """
    return RigSettings.from_rig(obj).to_rig()


def loads(text: str, source: str = "<settings>") -> dict:
    """Parse and validate YAML text. ``source`` names the file in error messages."""
    obj = _parse(text, source)
    return _with_source(source, lambda: RigSettings.from_rig(obj).to_rig())


def load(path: str | os.PathLike) -> dict:
    """Read and validate ``best.yaml`` (a regular UTF-8 file of at most ``MAX_SETTINGS_BYTES``).

    Raises ``FileNotFoundError`` / ``ValueError``, naming the file."""
    return RigSettings.from_rig(os.fspath(path)).to_rig()


def dumps(settings) -> str:
    """Validated settings (a mapping or :class:`RigSettings`) as YAML text (canonical key order, defaults filled in)."""
    return RigSettings.from_rig(settings).dumps()


def dump(settings, path: str | os.PathLike) -> None:
    """Validate and write ``settings`` to ``path`` atomically (nothing written on error)."""
    RigSettings.from_rig(settings).dump(path)


def example() -> dict:
    """The example of the brief, validated (a starting point for tests and docs)."""
    return validate(
        {
            "schema": SCHEMA,
            "fs": 1000.0,
            "identification": {
                "excitation": {"filters": [{"order": 4, "cutoff_hz": 60}], "rms": 0.05},
                "n_taps": 150,
                "mu_normalized": {"sprung": 0.2, "unsprung": 0.2},
                "normalized": False,
                "leakage": 0.0,
                "duration_s": 60.0,
            },
            "control": {
                "variant": "fxlms",
                "reference": "unsprung",
                "n_taps": 350,
                "delay": 115,
                "mu_normalized": {"sprung": 0.01, "unsprung": 0.2},
                "mu_schedule": "constant",
                "leakage": 0.0,
                "power_normalization": None,
                "drive_limit": None,
            },
        }
    )


def init_file_path(settings_path: str | os.PathLike, init_file: str) -> str:
    """``control.init_file`` as a path: relative ones are relative to the settings file's folder."""
    return init_file if os.path.isabs(init_file) else os.path.join(os.path.dirname(os.path.abspath(settings_path)), init_file)


def models_path(settings_path: str | os.PathLike) -> str:
    """``best_models.npz`` beside a settings file."""
    return os.path.join(os.path.dirname(os.path.abspath(settings_path)), MODELS_FILE)


# =========================================================================== the multi-channel rig (issue #19)
MULTI_SCHEMA = "qcar-rig-settings-multi/1"
MULTI_VARIANTS = ("fxlms", "modified")  # what the numpy multi-channel runner implements (qcar_jax.rig.fxlms_multi)
MULTI_INITS = ("zeros", "file")
MAX_CHANNELS = 64
FULL_CAR_COMMANDS = ("fl", "fr", "rl", "rr")  # the four corners' pan actuators (qcar_jax.common.plant_numpy.CORNERS)


@dataclasses.dataclass(frozen=True)
class MultiRigSettings:
    """The multi-channel rig-settings file ``qcar-rig-settings-multi/1`` (the full car: 4
    command channels, 8 measurement channels), checked on construction (a
    :class:`~qcar_jax.spec.schema.SpecError` naming the dotted key). Layout (*default*)::

        schema: qcar-rig-settings-multi/1
        fs: 1000.0                                   # Hz
        channels:
          commands: [fl, fr, rl, rr]                 # actuator (pan) channels, in the models' input order
          measurements: [sprung_fl, ..., unsprung_rr]  # accelerometer channels, the models' output order
        identification:
          n_taps: 700                                # L of best_models.npz (n_meas, n_cmd, L); the runner
                                                     # reads the models (no identification on the rig here)
        control:
          variant: modified                          # fxlms | modified
          reference: unsprung                        # measurement channels (a group, names or indices)
                                                     # or a mixing matrix: n_meas rows of n_ref numbers
          error_channels: all                        # default; the channels whose errors adapt W
          n_taps: 300                                # per controller path (n_cmd x n_ref paths)
          delay: 100                                 # samples, < n_taps
          mu_normalized: 0.003                       # one per error channel {name: mu_n}, or one for all:
                                                     # mu_o = mu_n,o / (n_taps * P_f,o), P_f,o = sum_{i,r} mean(f_oir^2)
          leakage: 0.0                               # default
          init: zeros                                # default; zeros | file
          init_file: null                            # init: file: an .npz with weights (n_cmd, n_ref, n_taps)
        limits:                                      # per actuator: one number, or {fl: x, ...}; null: the run's
          drive_m_s: null                            #   option (qcar rig --stroke-mm / --velocity-limit; no drive limit)
          stroke_m: null
          velocity_m_s: null
        tuned_at: {filtered_reference_power: {sprung_fl: ...}, desired_power: {...}}   # optional, per error / measured channel
        metrics: {rms_error_pct_sprung_fl: 1.2, ...}  # optional
        provenance: {sweep: name, ...}               # optional

    ``best_models.npz`` beside it: ``models (n_meas, n_cmd, L)``, ``names`` (the measurement
    channels), ``commands`` (:func:`qcar_jax.common.model_files.load_multi_models`)."""

    fs: float
    commands: tuple[str, ...]
    measurements: tuple[str, ...]
    id_n_taps: int
    n_taps: int
    delay: int
    mu_normalized: tuple[float, ...]  # one per error channel
    variant: str = "modified"
    reference: Any = "unsprung"  # selection or mixing matrix (tuple of rows)
    error_channels: Any = "all"
    leakage: float = 0.0
    init: str = "zeros"
    init_file: str | None = None
    drive_limit: tuple[float, ...] | None = None  # m/s per actuator
    stroke_m: tuple[float, ...] | None = None
    velocity_m_s: tuple[float, ...] | None = None
    tuned_at: Mapping | None = None
    metrics: Mapping | None = None
    provenance: Provenance | None = None
    _rig: dict = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "_rig", _validate_multi(self._mapping()))

    # ---- derived
    @property
    def error_index(self) -> tuple[int, ...]:
        """The error channels' indices among the measurements."""
        from qcar_jax.common.channels import select

        return select(self.error_channels, self.measurements, "control.error_channels")

    @property
    def reference_mix(self) -> np.ndarray:
        """The reference mixing matrix ``(n_meas, n_ref)`` (:func:`qcar_jax.common.channels.reference_mix`)."""
        from qcar_jax.common.channels import reference_mix

        ref = self.reference if isinstance(self.reference, str) else list(self.reference)
        if isinstance(ref, list) and ref and isinstance(ref[0], (list, tuple)):
            ref = np.asarray(ref, float)
        return reference_mix(ref, self.measurements)

    def raw_steps(self, filtered_reference_power) -> np.ndarray:
        """Raw steps ``(n_e,)`` μ_o = μ_n,o / (n_taps · P_f,o) for the error channels' powers."""
        return np.asarray(stepsize.raw_step(np.asarray(self.mu_normalized, float), self.n_taps,
                                            np.asarray(filtered_reference_power, float)), float)

    # ---- the file's form
    @classmethod
    def from_rig(cls, source) -> MultiRigSettings:
        """From a ``best.yaml`` path (errors name the file) or its mapping (errors name the key)."""
        if isinstance(source, MultiRigSettings):
            return source
        if isinstance(source, (str, os.PathLike)):
            path = os.fspath(source)
            obj = _parse(read_text_bounded(path, MAX_SETTINGS_BYTES), path)
            return _with_source(path, lambda: cls._of_valid(_validate_multi(obj)))
        return cls._of_valid(_validate_multi(source))

    def to_rig(self) -> dict:
        return copy.deepcopy(self._rig)

    def dumps(self) -> str:
        """The YAML text of :meth:`to_rig`."""
        return _settings_text(f"multi-channel rig settings ({MULTI_SCHEMA})", self.to_rig())

    def dump(self, path: str | os.PathLike) -> None:
        """Write :meth:`dumps` to ``path`` atomically."""
        write_text_atomic(path, self.dumps())

    def replace(self, **changes) -> MultiRigSettings:
        return dataclasses.replace(self, **changes)

    def _mapping(self) -> dict:
        def per_act(v):
            return None if v is None else {c: float(x) for c, x in zip(self.commands, v)}

        err = self.error_index_unchecked()
        ref = self.reference if isinstance(self.reference, str) else [list(r) if isinstance(r, (list, tuple)) else r for r in self.reference]
        ec = self.error_channels if isinstance(self.error_channels, str) else list(self.error_channels)
        mu = self.mu_normalized
        mu_map = {self.measurements[o]: float(m) for o, m in zip(err, mu)} if err is not None and len(err) == len(mu) else list(mu)
        out: dict[str, Any] = {
            "schema": MULTI_SCHEMA, "fs": self.fs,
            "channels": {"commands": list(self.commands), "measurements": list(self.measurements)},
            "identification": {"n_taps": self.id_n_taps},
            "control": {"variant": self.variant, "reference": ref, "error_channels": ec, "n_taps": self.n_taps,
                        "delay": self.delay, "mu_normalized": mu_map, "leakage": self.leakage, "init": self.init,
                        "init_file": self.init_file},
            "limits": {"drive_m_s": per_act(self.drive_limit), "stroke_m": per_act(self.stroke_m),
                       "velocity_m_s": per_act(self.velocity_m_s)},
        }
        if self.tuned_at is not None:
            out["tuned_at"] = copy.deepcopy(dict(self.tuned_at))
        if self.metrics is not None:
            out["metrics"] = dict(self.metrics)
        if self.provenance is not None:
            out["provenance"] = self.provenance.to_rig()
        return out

    def error_index_unchecked(self):
        try:
            return self.error_index
        except (ValueError, TypeError):
            return None

    @classmethod
    def _of_valid(cls, m: dict) -> MultiRigSettings:
        ch, c, lim = m["channels"], m["control"], m["limits"]
        meas = tuple(ch["measurements"])

        def per_act(v):
            return None if v is None else tuple(v[a] for a in ch["commands"])

        ref = c["reference"] if isinstance(c["reference"], str) else tuple(tuple(r) if isinstance(r, list) else r for r in c["reference"])
        ec = c["error_channels"] if isinstance(c["error_channels"], str) else tuple(c["error_channels"])
        mu = tuple(c["mu_normalized"].values())
        p = m.get("provenance")
        return cls(m["fs"], tuple(ch["commands"]), meas, m["identification"]["n_taps"], c["n_taps"], c["delay"], mu,
                   c["variant"], ref, ec, c["leakage"], c["init"], c["init_file"], per_act(lim["drive_m_s"]),
                   per_act(lim["stroke_m"]), per_act(lim["velocity_m_s"]), m.get("tuned_at"), m.get("metrics"),
                   None if p is None else Provenance(**p))


def _multi_schema(value, path, ctx):
    if value != MULTI_SCHEMA:
        raise SpecError(path, f"must be {MULTI_SCHEMA!r}, got {short_repr(value)}")
    return MULTI_SCHEMA


def _names(value, path, ctx):
    names = List(Str(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$"), max_len=MAX_CHANNELS, what="channel names")(value, path, ctx)
    if len(set(names)) != len(names):
        raise SpecError(path, f"a channel is named twice: {names}")
    return names


def _multi_channels_check(out, raw, path, ctx):
    ctx.commands, ctx.measurements = tuple(out["commands"]), tuple(out["measurements"])


def _selection(what):
    def check(value, path, ctx):
        from qcar_jax.common.channels import select

        if not (isinstance(value, str) or isinstance(value, list)):
            raise SpecError(path, f"must be a channel group ('all', 'sprung', 'unsprung') or a list of channel names, "
                                  f"got {short_repr(value)}")
        try:
            idx = select(value, ctx.measurements, what)
        except ValueError as exc:
            raise SpecError(path, str(exc).partition(": ")[2]) from None
        return value if isinstance(value, str) else [ctx.measurements[i] for i in idx]
    return check


def _multi_reference(value, path, ctx):
    """A selection of measurement channels, or a mixing matrix (n_meas rows of n_ref numbers)."""
    if isinstance(value, list) and value and all(isinstance(r, list) for r in value):
        rows = [List(Number(), what="numbers")(r, join_key(path, i), ctx) for i, r in enumerate(value)]
        n = len(ctx.measurements)
        if len(rows) != n or len({len(r) for r in rows}) != 1:
            raise SpecError(path, f"a mixing matrix has one row per measurement channel ({n}) of n_ref numbers each, "
                                  f"got {len(rows)} rows of lengths {sorted({len(r) for r in rows})}")
        if not np.any(np.asarray(rows)):
            raise SpecError(path, "the mixing matrix is all zeros")
        return rows
    out = _selection("control.reference")(value, path, ctx)
    return out


def _multi_mu(value, path, ctx):
    """μ_n: one number (every error channel), or {channel: μ_n} over exactly the error channels."""
    from qcar_jax.common.channels import select

    err = [ctx.measurements[i] for i in select(ctx.error_channels, ctx.measurements, "control.error_channels")]
    if isinstance(value, Mapping):
        extra = [k for k in value if k not in err]
        if extra:
            raise SpecError(join_key(path, extra[0]), f"not an error channel; error channels: {err}")
        missing = [k for k in err if k not in value]
        if missing:
            raise SpecError(join_key(path, missing[0]), "missing: give mu_normalized for every error channel (or one number for all)")
        out = {k: Number(ge=0)(value[k], join_key(path, k), ctx) for k in err}
    else:
        v = Number(ge=0)(value, path, ctx)
        out = {k: v for k in err}
    if not any(v > 0 for v in out.values()):
        raise SpecError(path, "must be > 0 for at least one error channel")
    return out


def _per_actuator(value, path, ctx):
    """One number > 0 (every actuator) or {actuator: number > 0} over exactly the commands; null: the run's option."""
    if value is None:
        return None
    cmds = ctx.commands
    if isinstance(value, Mapping):
        for k in value:
            if k not in cmds:
                raise SpecError(join_key(path, k), f"not a command channel; commands: {list(cmds)}")
        missing = [k for k in cmds if k not in value]
        if missing:
            raise SpecError(join_key(path, missing[0]), f"missing: give one value per command channel {list(cmds)} (or one number for all)")
        return {k: Number(gt=0)(value[k], join_key(path, k), ctx) for k in cmds}
    v = Number(gt=0)(value, path, ctx)
    return {k: v for k in cmds}


def _multi_control_check(out, raw, path, ctx):
    if out["delay"] >= out["n_taps"]:
        raise SpecError(join_key(path, "delay"), f"must be < control.n_taps = {out['n_taps']}, got {out['delay']}")
    if out["init"] == "file" and out["init_file"] is None:
        raise SpecError(join_key(path, "init_file"), "init: file needs a path to an .npz holding 'weights' (n_cmd, n_ref, n_taps)")
    if out["init"] != "file" and out["init_file"] is not None:
        raise SpecError(join_key(path, "init_file"), f"only with init: file (init is {out['init']!r})")


def _error_channels(value, path, ctx):
    out = _selection("control.error_channels")(value, path, ctx)
    ctx.error_channels = out
    return out


def _multi_tuned_at(value, path, ctx):
    if value is None:
        return None
    if not isinstance(value, Mapping):
        raise SpecError(path, f"must be a mapping {{filtered_reference_power: {{channel: x}}, desired_power: {{channel: x}}}}, got {short_repr(value)}")
    out = {}
    for key, v in value.items():
        if key not in ("filtered_reference_power", "desired_power"):
            raise SpecError(join_key(path, key), f"unknown key{did_you_mean(str(key), ('filtered_reference_power', 'desired_power'))}; "
                                                 "allowed: ['filtered_reference_power', 'desired_power']")
        if not isinstance(v, Mapping):
            raise SpecError(join_key(path, key), f"must be a mapping channel -> power, got {short_repr(v)}")
        for ch in v:
            if ch not in ctx.measurements:
                raise SpecError(join_key(join_key(path, key), ch), f"unknown channel{did_you_mean(str(ch), ctx.measurements)}; channels: {list(ctx.measurements)}")
        out[key] = {ch: Number(ge=0)(v[ch], join_key(join_key(path, key), ch), ctx) for ch in v}
    return out


_MULTI_SETTINGS = Section({
    "schema": Custom(_multi_schema),
    "fs": Custom(_fs),
    "channels": _required(Section({"commands": Custom(_names), "measurements": Custom(_names)}, check=_multi_channels_check)),
    "identification": _required(Section({"n_taps": Number(integer=True, ge=1, le=MAX_TAPS)})),
    "control": _required(Section({
        "variant": Str("modified", choices=MULTI_VARIANTS),
        "reference": Custom(_multi_reference, "unsprung"),
        "error_channels": Custom(_error_channels, "all"),
        "n_taps": Number(integer=True, ge=1, le=MAX_TAPS),
        "delay": Number(integer=True, ge=0, le=MAX_TAPS),
        "mu_normalized": Custom(_multi_mu),
        "leakage": Number(0.0, ge=0),
        "init": Str("zeros", choices=MULTI_INITS),
        "init_file": Custom(_init_file, None),
    }, check=_multi_control_check)),
    "limits": Section({"drive_m_s": Custom(_per_actuator, None), "stroke_m": Custom(_per_actuator, None),
                       "velocity_m_s": Custom(_per_actuator, None)}),
    "tuned_at": Custom(_multi_tuned_at, None),
    "metrics": Custom(_metrics, None),
    "provenance": Custom(_provenance, None),
})


def _validate_multi(obj) -> dict:
    """The normalised mapping of a multi-channel settings mapping (defaults filled)."""
    ctx = Ctx()
    ctx.error_channels = "all"
    out = _MULTI_SETTINGS(_plain(obj), "", ctx)
    return {k: v for k, v in out.items() if v is not None or k not in ("tuned_at", "metrics", "provenance")}


def settings_schema(source) -> str:
    """The ``schema`` of a settings file or mapping (:data:`SCHEMA` or :data:`MULTI_SCHEMA`), checked; errors name the file."""
    if isinstance(source, (RigSettings, MultiRigSettings)):
        return SCHEMA if isinstance(source, RigSettings) else MULTI_SCHEMA
    if isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        obj = _parse(read_text_bounded(path, MAX_SETTINGS_BYTES), path)
        where = f"{path}: schema"
    else:
        obj, where = source, "schema"
    value = obj.get("schema") if isinstance(obj, Mapping) else None
    if value not in (SCHEMA, MULTI_SCHEMA):
        raise ValueError(f"{where}: must be {SCHEMA!r} (one actuator) or {MULTI_SCHEMA!r} (several), got {short_repr(value)}")
    return value


def full_car_best(out_dir, *, models, n_taps: int, delay: int, mu_normalized, fs: float = 1000.0,
                  variant: str = "modified", reference="unsprung", error_channels="all", leakage: float = 0.0,
                  weights=None, drive_limit=None, stroke_m=None, velocity_m_s=None, tuned_at=None, metrics=None,
                  provenance=None) -> MultiRigSettings:
    """Export a full-car controller configuration as ``out_dir/best.yaml`` (``qcar-rig-settings-multi/1``)
    + ``best_models.npz`` (+ ``best_controller.npz`` when ``weights`` are given: ``init: file``).

    Args:
      out_dir: the folder (made if absent). Every file is written atomically; ``best.yaml`` (the
        file ``qcar rig --settings`` reads) last, so a reader never sees settings without their models.
      models: ``(8, 4, L)`` the identified (or true) command → sensor paths [G per m/s], rows
        :data:`qcar_jax.common.plant_numpy.FULL_CAR_OUTPUTS`, columns FL, FR, RL, RR, *including*
        the rig's one-sample read-then-write delay (as identification on the rig measures them).
      n_taps, delay: the controller's taps per path and its delay Δ [samples].
      mu_normalized: unit-free μ_n, one number or one per error channel (a sequence in the error
        channels' order, or a mapping channel -> μ_n).
      fs: Hz. variant: ``fxlms | modified``. reference: a selection of the 8 channels or a mixing
        matrix (8, n_ref). error_channels: a selection (default all).
      weights: ``(4, n_ref, n_taps)`` the controller to start from (e.g. the sweep's final
        weights or :func:`qcar_jax.common.wiener_multi.warm_start`), or None (``init: zeros``).
      drive_limit, stroke_m, velocity_m_s: per-actuator limits (a number, a sequence of 4, or
        None: the rig run's options).
      tuned_at: ``{filtered_reference_power: {channel: P_f,o}, desired_power: {channel: P̄_o}}`` or None.
      metrics: name -> number (e.g. ``rms_error_pct_sprung_fl``); provenance: a mapping of
        :class:`Provenance`'s fields.

    Returns the settings written (checked before anything is written: a
    :class:`~qcar_jax.spec.schema.SpecError` naming the key, and no file)."""
    from qcar_jax.common.model_files import MULTI_CONTROLLER_FILE, dump_multi_controller, dump_multi_models
    from qcar_jax.common.plant_numpy import FULL_CAR_OUTPUTS

    models = np.asarray(models, dtype=float)
    if models.ndim != 3 or models.shape[:2] != (8, 4):
        raise SpecError("models", f"must have shape (8, 4, L) (full-car output, corner, tap), got {models.shape}")
    if not np.all(np.isfinite(models)):
        raise SpecError("models", "contain non-finite values")
    cmds = FULL_CAR_COMMANDS

    def per_act(v):
        if v is None:
            return None
        v = np.broadcast_to(np.asarray(v, float), (4,))
        return {c: float(x) for c, x in zip(cmds, v)}

    if isinstance(mu_normalized, Mapping):
        mu = dict(mu_normalized)
    elif np.ndim(mu_normalized) == 0:
        mu = float(mu_normalized)
    else:
        from qcar_jax.common.channels import select

        err = select(error_channels if isinstance(error_channels, str) else list(error_channels), FULL_CAR_OUTPUTS, "error_channels")
        vals = np.asarray(mu_normalized, float)
        if vals.shape != (len(err),):
            raise SpecError("control.mu_normalized", f"must be one number or {len(err)} (one per error channel), got shape {vals.shape}")
        mu = {FULL_CAR_OUTPUTS[i]: float(v) for i, v in zip(err, vals)}
    ref = reference.tolist() if isinstance(reference, np.ndarray) else reference
    mapping = {
        "schema": MULTI_SCHEMA, "fs": float(fs),
        "channels": {"commands": list(cmds), "measurements": list(FULL_CAR_OUTPUTS)},
        "identification": {"n_taps": int(models.shape[2])},
        "control": {"variant": variant, "reference": ref,
                    "error_channels": error_channels if isinstance(error_channels, str) else list(error_channels),
                    "n_taps": int(n_taps), "delay": int(delay), "mu_normalized": mu, "leakage": float(leakage),
                    "init": "zeros" if weights is None else "file",
                    "init_file": None if weights is None else MULTI_CONTROLLER_FILE},
        "limits": {"drive_m_s": per_act(drive_limit), "stroke_m": per_act(stroke_m), "velocity_m_s": per_act(velocity_m_s)},
    }
    if tuned_at is not None:
        mapping["tuned_at"] = tuned_at
    if metrics is not None:
        mapping["metrics"] = metrics
    if provenance is not None:
        mapping["provenance"] = dict(provenance)
    spec = MultiRigSettings.from_rig(mapping)
    if weights is not None:
        w = np.asarray(weights, float)
        shape = (4, spec.reference_mix.shape[1], spec.n_taps)
        if w.shape != shape or not np.all(np.isfinite(w)):
            raise SpecError("weights", f"must be finite, of shape {shape} (corner, reference, tap), got {w.shape}")
    os.makedirs(out_dir, exist_ok=True)
    dump_multi_models(os.path.join(out_dir, MODELS_FILE), models, FULL_CAR_OUTPUTS, cmds)
    if weights is not None:
        dump_multi_controller(os.path.join(out_dir, MULTI_CONTROLLER_FILE), weights)
    spec.dump(os.path.join(out_dir, "best.yaml"))
    return spec
