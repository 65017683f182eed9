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

from qcar_jax.common.io import atomic_path, load_yaml_bounded, read_text_bounded, short_repr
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
from qcar_jax.spec import schedules
from qcar_jax.spec.fields import Steps, reference
from qcar_jax.spec.schema import (
    REQUIRED,
    Bool,
    Ctx,
    Custom,
    Filters,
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
        buf = io.StringIO()
        buf.write(f"# rig settings ({SCHEMA}); read by `qcar rig --settings FILE`\n")
        yaml.safe_dump(self.to_rig(), buf, sort_keys=False, default_flow_style=None, width=100)
        return buf.getvalue()

    def dump(self, path: str | os.PathLike) -> None:
        """Write :meth:`dumps` to ``path`` atomically."""
        text = self.dumps()
        with atomic_path(path) as tmp:
            with open(tmp, "w", encoding="utf-8") as fh:
                fh.write(text)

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
