"""The rig-settings schema ``qcar-rig-settings/1``: load, validate and dump ``best.yaml``.

A sweep writes the settings it selected (``dump``); the rig runner reads them (``load``).
Pure python + yaml + numpy (no JAX), so ``qcar rig`` stays light. Every error is a
``ValueError`` whose message starts with the dotted YAML path of the offending key.

Layout (``validate`` fills the defaults marked *default*)::

    schema: qcar-rig-settings/1
    fs: 1000.0                                  # Hz
    identification:
      excitation: {filters: [{order: 4, cutoff_hz: 60}], rms: 0.05}  # rms road velocity, m/s
      n_taps: 150
      mu_normalized: {sprung: 0.2, unsprung: 0.2}   # mu = mu_n / (n_taps * P_x)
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
      mu_normalized: {sprung: 0.01, unsprung: 0.2}  # mu_i = mu_n,i / (n_taps * P_f,i)
      mu_schedule: constant                     # default; or an optax schedule {name: {args}}
                                                # (seconds forms: transition_s, ...; see rig.schedules)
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
(:func:`load_models` / :func:`dump_models`).
"""

from __future__ import annotations

import difflib
import io
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import yaml

from qcar_jax.common.io import atomic_path, read_bytes_bounded, read_text_bounded, short_repr
from qcar_jax.spec import schedules
from qcar_jax.common.validation import DEFAULT_VALIDATION_S

SCHEMA = "qcar-rig-settings/1"
PATHS = ("sprung", "unsprung")
REFERENCES = ("unsprung", "sprung")
MODELS_FILE = "best_models.npz"

# Bounds: every size is checked before anything is allocated from it.
MAX_FS_HZ = 20_000.0  # the rig loop is a python loop: 1 kHz, with room to spare
MAX_TAPS = 20_000  # per FIR (identification model, controller); the thesis rig used 700 and 1700
MAX_DURATION_S = 3600.0  # identification
MAX_RUN_SAMPLES = 4_000_000  # samples of any phase (about 66 min at 1 kHz)
MAX_FILTER_ORDER = 16
MAX_FILTERS = 8
MAX_RMS_M_S = 10.0  # excitation rms road velocity
MAX_SETTINGS_BYTES = 1 << 20  # a settings file is a few hundred bytes
MAX_MODELS_BYTES = 64 << 20
MAX_VALUES = 100_000  # values in one settings mapping (YAML aliases can repeat a node)

__all__ = [
    "SCHEMA",
    "validate",
    "load",
    "loads",
    "dump",
    "dumps",
    "example",
    "load_models",
    "dump_models",
    "init_file_path",
    "models_path",
    "MAX_TAPS",
    "MAX_FS_HZ",
    "MAX_DURATION_S",
    "MAX_RUN_SAMPLES",
]

_TOP_KEYS = ("schema", "fs", "identification", "control", "tuned_at", "metrics", "provenance")
_ID_KEYS = ("excitation", "n_taps", "mu_normalized", "normalized", "leakage", "duration_s", "validation_s",
            "validation_excitation")
_CTRL_KEYS = (
    "variant",
    "reference",
    "n_taps",
    "delay",
    "mu_normalized",
    "mu_schedule",
    "leakage",
    "power_normalization",
    "drive_limit",
    "init",
    "init_file",
)
_TUNED_KEYS = ("excitation_power", "filtered_reference_power", "desired_power")
_PROV_KEYS = ("sweep", "sweep_sha256", "package_version", "created")


# --------------------------------------------------------------------------- helpers


def _fail(where: str, msg: str):
    raise ValueError(f"{where}: {msg}")


def _mapping(obj, where: str) -> Mapping:
    if not isinstance(obj, Mapping):
        _fail(where, f"must be a mapping, got {type(obj).__name__} {short_repr(obj)}")
    return obj


def _check_keys(obj: Mapping, allowed: Sequence[str], where: str, required: Sequence[str] = ()) -> None:
    for key in obj:
        if key not in allowed:
            name = str(key) if len(str(key)) <= 60 else str(key)[:57] + "..."
            near = difflib.get_close_matches(name, allowed, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            _fail(f"{where}.{name}" if where else name, f"unknown key{hint}; allowed: {', '.join(allowed)}")
    for key in required:
        if key not in obj:
            _fail(f"{where}.{key}" if where else str(key), "missing required key")


def _number(obj, where: str, *, positive=False, nonnegative=False, allow_none=False, maximum=None):
    if obj is None and allow_none:
        return None
    if isinstance(obj, bool) or not isinstance(obj, (int, float, np.integer, np.floating)):
        _fail(where, f"must be a number, got {short_repr(obj)}")
    try:
        val = float(obj)
    except OverflowError:  # an integer beyond float range
        val = math.inf
    if not math.isfinite(val):
        _fail(where, f"must be a finite number, got {short_repr(obj)}")
    if positive and not val > 0:
        _fail(where, f"must be > 0, got {short_repr(obj)}")
    if nonnegative and not val >= 0:
        _fail(where, f"must be >= 0, got {short_repr(obj)}")
    if maximum is not None and val > maximum:
        _fail(where, f"must be <= {maximum:g}, got {short_repr(obj)}")
    return val


def _integer(obj, where: str, *, minimum: int, maximum: int | None = None):
    allowed = f"an integer >= {minimum}" if maximum is None else f"an integer in [{minimum}, {maximum}]"
    if isinstance(obj, bool) or not isinstance(obj, (int, np.integer)):
        if isinstance(obj, (float, np.floating)) and math.isfinite(obj) and float(obj).is_integer():
            obj = int(obj)
        else:
            _fail(where, f"must be {allowed}, got {short_repr(obj)}")
    if int(obj) < minimum or (maximum is not None and int(obj) > maximum):
        _fail(where, f"must be {allowed}, got {short_repr(obj)}")
    return int(obj)


def _bool(obj, where: str) -> bool:
    if not isinstance(obj, (bool, np.bool_)):
        _fail(where, f"must be true or false, got {short_repr(obj)}")
    return bool(obj)


def _per_path(obj, where: str, *, positive=False, nonnegative=True) -> dict:
    """{sprung: x, unsprung: y}; a single number is accepted for both paths."""
    if not isinstance(obj, Mapping):
        val = _number(obj, where, positive=positive, nonnegative=nonnegative)
        return {"sprung": val, "unsprung": val}
    _check_keys(obj, PATHS, where, required=PATHS)
    return {p: _number(obj[p], f"{where}.{p}", positive=positive, nonnegative=nonnegative) for p in PATHS}


def _filters(obj, where: str, fs: float) -> list:
    if not isinstance(obj, Sequence) or isinstance(obj, (str, bytes)):
        _fail(where, f"must be a list of filter specs {{order, cutoff_hz[, btype]}}, got {short_repr(obj)}")
    if len(obj) > MAX_FILTERS:
        _fail(where, f"at most {MAX_FILTERS} filter sections, got {len(obj)}")
    out = []
    for i, spec in enumerate(obj):
        w = f"{where}[{i}]"
        spec = _mapping(spec, w)
        _check_keys(spec, ("order", "cutoff_hz", "btype"), w, required=("order", "cutoff_hz"))
        order = _integer(spec["order"], f"{w}.order", minimum=1, maximum=MAX_FILTER_ORDER)
        cutoff = _number(spec["cutoff_hz"], f"{w}.cutoff_hz", positive=True)
        if not cutoff < fs / 2:
            _fail(f"{w}.cutoff_hz", f"must be in (0, fs/2) = (0, {fs / 2:g}) Hz, got {cutoff!r}")
        btype = spec.get("btype", "low")
        if not isinstance(btype, str) or btype not in ("low", "high"):
            _fail(f"{w}.btype", f"must be 'low' or 'high', got {short_repr(btype)}")
        item = {"order": order, "cutoff_hz": cutoff}
        if "btype" in spec:
            item["btype"] = btype
        out.append(item)
    return out


def _reference(obj, where: str):
    if isinstance(obj, str):
        if obj not in REFERENCES:
            _fail(where, f"must be 'unsprung', 'sprung' or a [w_sprung, w_unsprung] list, got {short_repr(obj)}")
        return obj
    if isinstance(obj, Sequence) and not isinstance(obj, (str, bytes)) and len(obj) == 2:
        w = [_number(v, f"{where}[{i}]") for i, v in enumerate(obj)]
        if w[0] == 0 and w[1] == 0:
            _fail(where, "mixing weights must not both be zero")
        return w
    _fail(where, f"must be 'unsprung', 'sprung' or a [w_sprung, w_unsprung] list, got {short_repr(obj)}")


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


# --------------------------------------------------------------------------- public API


def validate(obj: Mapping) -> dict:
    """Check a settings mapping against ``qcar-rig-settings/1``; return a normalised copy.

    Defaults are filled in, numbers become python floats/ints, ``mu_normalized`` given as one
    number becomes ``{sprung: x, unsprung: x}``. Raises ``ValueError`` naming the dotted key.
    """
    obj = _mapping(_plain(obj), "settings")
    _check_keys(obj, _TOP_KEYS, "", required=("schema", "fs", "identification", "control"))
    if obj["schema"] != SCHEMA:
        _fail("schema", f"must be {SCHEMA!r}, got {short_repr(obj['schema'])}")
    fs = _number(obj["fs"], "fs", positive=True, maximum=MAX_FS_HZ)
    out: dict[str, Any] = {"schema": SCHEMA, "fs": fs}

    ident = _mapping(obj["identification"], "identification")
    _check_keys(ident, _ID_KEYS, "identification", required=("excitation", "n_taps", "mu_normalized"))
    val_exc = ident.get("validation_excitation")
    out["identification"] = {
        "excitation": _excitation(ident["excitation"], "identification.excitation", fs),
        "validation_s": _number(ident.get("validation_s", DEFAULT_VALIDATION_S), "identification.validation_s",
                                positive=True, maximum=MAX_DURATION_S),
        "validation_excitation": None if val_exc is None else _excitation(val_exc, "identification.validation_excitation", fs),
        "n_taps": _integer(ident["n_taps"], "identification.n_taps", minimum=1, maximum=MAX_TAPS),
        "mu_normalized": _per_path(ident["mu_normalized"], "identification.mu_normalized"),
        "normalized": _bool(ident.get("normalized", False), "identification.normalized"),
        "leakage": _number(ident.get("leakage", 0.0), "identification.leakage", nonnegative=True),
        "duration_s": _number(ident.get("duration_s", 60.0), "identification.duration_s", positive=True, maximum=MAX_DURATION_S),
    }
    if out["identification"]["duration_s"] * fs > MAX_RUN_SAMPLES:
        _fail("identification.duration_s", f"duration_s x fs must be at most {MAX_RUN_SAMPLES} samples, got {out['identification']['duration_s']:g} s at {fs:g} Hz")

    ctrl = _mapping(obj["control"], "control")
    _check_keys(ctrl, _CTRL_KEYS, "control", required=("n_taps", "delay", "mu_normalized"))
    variant = ctrl.get("variant", "fxlms")
    if not isinstance(variant, str) or not variant.strip():
        _fail("control.variant", f"must be a non-empty string such as 'fxlms' or 'modified', got {short_repr(variant)}")
    pn = ctrl.get("power_normalization", None)
    if pn is not None:
        w = "control.power_normalization"
        pn = _mapping(pn, w)
        _check_keys(pn, ("floor", "floor_ratio", "cutoff_hz", "order"), w)
        given = [k for k in ("floor", "floor_ratio") if pn.get(k) is not None]
        if len(given) != 1:
            _fail(w, f"give exactly one of floor (G^2) or floor_ratio (a fraction of the desired response's mean square), got {short_repr(pn)}")
        out_pn = {given[0]: _number(pn[given[0]], f"{w}.{given[0]}", positive=True)}
        if "cutoff_hz" in pn:
            out_pn["cutoff_hz"] = _number(pn["cutoff_hz"], f"{w}.cutoff_hz", positive=True)
            if not out_pn["cutoff_hz"] < fs / 2:
                _fail(f"{w}.cutoff_hz", f"must be below fs/2 = {fs / 2:g} Hz, got {pn['cutoff_hz']!r}")
        if "order" in pn:
            out_pn["order"] = _integer(pn["order"], f"{w}.order", minimum=1, maximum=MAX_FILTER_ORDER)
        pn = out_pn
    out["control"] = {
        "variant": variant,
        "reference": _reference(ctrl.get("reference", "unsprung"), "control.reference"),
        "n_taps": _integer(ctrl["n_taps"], "control.n_taps", minimum=1, maximum=MAX_TAPS),
        "delay": _integer(ctrl["delay"], "control.delay", minimum=0, maximum=MAX_TAPS),
        "mu_normalized": _per_path(ctrl["mu_normalized"], "control.mu_normalized"),
        "mu_schedule": schedules.check(ctrl.get("mu_schedule", "constant"), "control.mu_schedule"),
        "leakage": _number(ctrl.get("leakage", 0.0), "control.leakage", nonnegative=True),
        "power_normalization": pn,
        "drive_limit": _number(ctrl.get("drive_limit", None), "control.drive_limit", positive=True, allow_none=True),
        "init": ctrl.get("init", "zeros"),
        "init_file": ctrl.get("init_file", None),
    }
    from qcar_jax.common.warmstart import check_init

    check_init(out["control"]["init"], out["control"]["init_file"], "control")
    if out["control"]["delay"] >= out["control"]["n_taps"]:
        _fail("control.delay", f"must be < control.n_taps = {out['control']['n_taps']} (a causal FIR of n taps places the delayed inverse at lags 0..n-1), got {out['control']['delay']}")

    if obj.get("tuned_at") is not None:
        t = _mapping(obj["tuned_at"], "tuned_at")
        _check_keys(t, _TUNED_KEYS, "tuned_at")
        tuned = {}
        if "excitation_power" in t:
            tuned["excitation_power"] = _number(t["excitation_power"], "tuned_at.excitation_power", nonnegative=True)
        for key in ("filtered_reference_power", "desired_power"):
            if key in t:
                tuned[key] = _per_path(t[key], f"tuned_at.{key}")
        out["tuned_at"] = tuned
    if obj.get("metrics") is not None:
        m = _mapping(obj["metrics"], "metrics")
        metrics = {}
        for key, val in m.items():
            if isinstance(val, (bool, str)) or val is None:
                metrics[str(key)] = val
            elif isinstance(val, (int, float)):
                metrics[str(key)] = val  # NaN / inf allowed: a metric may be undefined
            else:
                _fail(f"metrics.{key}", f"must be a number, string, bool or null, got {short_repr(val)}")
        out["metrics"] = metrics
    if obj.get("provenance") is not None:
        p = _mapping(obj["provenance"], "provenance")
        _check_keys(p, _PROV_KEYS, "provenance")
        prov = {}
        for key in _PROV_KEYS:
            if key in p:
                val = p[key]
                if not isinstance(val, (str, int, float)) or isinstance(val, bool):
                    _fail(f"provenance.{key}", f"must be a string, got {short_repr(val)}")
                prov[key] = str(val)
        out["provenance"] = prov
    return out


def loads(text: str, source: str = "<settings>") -> dict:
    """Parse and validate YAML text. ``source`` names the file in error messages."""
    try:
        obj = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"{source}: not valid YAML: {' '.join(str(exc).split())[:300]}") from None
    except (ValueError, RecursionError) as exc:  # e.g. an integer of more than 4300 digits, deep nesting
        raise ValueError(f"{source}: not usable YAML: {short_repr(str(exc), 200)}") from None
    if obj is None:
        raise ValueError(f"{source}: empty settings file")
    try:
        return validate(obj)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None


def load(path: str | os.PathLike) -> dict:
    """Read and validate ``best.yaml`` (a regular UTF-8 file of at most ``MAX_SETTINGS_BYTES``).

    Raises ``FileNotFoundError`` / ``ValueError``, naming the file."""
    path = os.fspath(path)
    return loads(read_text_bounded(path, MAX_SETTINGS_BYTES), source=path)


def dumps(settings: Mapping) -> str:
    """Validated settings as YAML text (canonical key order, defaults filled in)."""
    s = validate(settings)
    buf = io.StringIO()
    buf.write(f"# rig settings ({SCHEMA}); read by `qcar rig --settings FILE`\n")
    yaml.safe_dump(s, buf, sort_keys=False, default_flow_style=None, width=100)
    return buf.getvalue()


def dump(settings: Mapping, path: str | os.PathLike) -> None:
    """Validate and write ``settings`` to ``path`` atomically (nothing written on error)."""
    text = dumps(settings)
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)


def _excitation(value, where: str, fs: float) -> dict:
    """Shaped noise ``{filters, rms}`` (rms road velocity, m/s)."""
    exc = _mapping(value, where)
    _check_keys(exc, ("filters", "rms"), where, required=("filters", "rms"))
    return {"filters": _filters(exc["filters"], f"{where}.filters", fs),
            "rms": _number(exc["rms"], f"{where}.rms", positive=True, maximum=MAX_RMS_M_S)}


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


def _load_npz_array(path, key: str, max_values: int) -> np.ndarray:
    """Array ``key`` of an ``.npz`` as float64 (bounded read, no pickles; errors name the file)."""
    import zipfile

    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no {key} file {path}")
    data = read_bytes_bounded(path, MAX_MODELS_BYTES)
    try:
        z = np.load(io.BytesIO(data), allow_pickle=False)
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable .npz file: {short_repr(str(exc), 120)}") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: not a .npz archive (expected an array named {key!r})")
    with z:
        if key not in z.files:
            raise ValueError(f"{path}: no array {key!r} (found {short_repr(z.files)})")
        info = z.zip.getinfo(f"{key}.npy")
        if info.file_size > 8 * max_values + 4096:
            raise ValueError(f"{path}: array {key!r} is {info.file_size} bytes uncompressed; at most {max_values} float64 values")
        try:
            raw = z[key]
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            why = "an object array (pickled Python objects are not loaded)" if "allow_pickle" in str(exc) else short_repr(str(exc), 120)
            raise ValueError(f"{path}: array {key!r} cannot be read: {why}") from None
        if raw.dtype.kind not in "iuf":
            raise ValueError(f"{path}: array {key!r} must hold real numbers (float64), got dtype {raw.dtype}")
        return np.asarray(raw, dtype=float)


def load_models(path: str | os.PathLike, n_taps: int | None = None) -> np.ndarray:
    """``models`` ``(2, L_id)`` float64 [sprung, unsprung] from an ``.npz``.

    ``n_taps``: when given, the length must match (``identification.n_taps``). The file must be
    a regular file of at most ``MAX_MODELS_BYTES``; arrays are loaded with
    ``allow_pickle=False`` (an object array is an error naming the key and the file).
    """
    path = os.fspath(path)
    models = _load_npz_array(path, "models", 2 * MAX_TAPS)
    if models.ndim != 2 or models.shape[0] != 2:
        raise ValueError(f"{path}: models must have shape (2, L_id) [sprung, unsprung], got {models.shape}")
    if n_taps is not None and models.shape[1] != n_taps:
        raise ValueError(f"{path}: models have {models.shape[1]} taps but identification.n_taps is {n_taps}")
    if not np.all(np.isfinite(models)):
        raise ValueError(f"{path}: models contain non-finite values")
    return models


def load_controller(path: str | os.PathLike, n_taps: int | None = None) -> np.ndarray:
    """Controller ``weights`` ``(n_taps,)`` float64 [m/s per G] from an ``.npz`` (``controller.npz``
    of ``qcar rig``, ``best_controller.npz`` of a sweep); ``n_taps`` must match when given
    (``control.n_taps``). Same file rules as :func:`load_models`."""
    path = os.fspath(path)
    w = _load_npz_array(path, "weights", MAX_TAPS)
    if w.ndim != 1:
        raise ValueError(f"{path}: weights must have shape (n_taps,), got {w.shape}")
    if n_taps is not None and w.shape[0] != n_taps:
        raise ValueError(f"{path}: weights have {w.shape[0]} taps but control.n_taps is {n_taps}")
    if not np.all(np.isfinite(w)):
        raise ValueError(f"{path}: weights contain non-finite values")
    return w


def dump_controller(path: str | os.PathLike, weights) -> None:
    """Write controller ``weights`` ``(n_taps,)`` to an ``.npz`` atomically."""
    w = np.asarray(weights, dtype=float)
    if w.ndim != 1:
        raise ValueError(f"weights must have shape (n_taps,), got {w.shape}")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, weights=w)


def dump_models(path: str | os.PathLike, models) -> None:
    """Write ``models`` ``(2, L_id)`` to an ``.npz`` atomically."""
    models = np.asarray(models, dtype=float)
    if models.ndim != 2 or models.shape[0] != 2:
        raise ValueError(f"models must have shape (2, L_id) [sprung, unsprung], got {models.shape}")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, models=models)
