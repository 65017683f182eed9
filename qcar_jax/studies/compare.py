"""``qcar compare FILE.yaml [--out DIR] [--quick]``: FxLMS against the industry batch method.

Both methods work on the same simulated rig, the same desired response (generated, or
read from a file) and the same identification record (one shaped-noise excitation: LMS
identifies the FIR models FxLMS needs, Welch/H1 the FRF TWR inverts). What is compared is
replication error against **rig time used**:

* TWR / RPC (:mod:`qcar_jax.twr`): identification + n × (playback length + overhead), one
  point per playback (the error of that playback, whole record);
* FxLMS (:mod:`qcar_jax.fxlms`): identification + adaptation time, the desired record
  looped ``passes`` times; the error over consecutive ``window_s`` windows (running
  curve) and over each full pass (the like-for-like number against a TWR playback).

RMS error % = RMS(e)/RMS(desired)·100 (:func:`qcar_jax.metrics.rms_error_pct`), dB
reduction = 10·log10(P_desired/P_error); FxLMS' error is against its delayed desired
d(k − Δ), TWR's against d(k) (off-line, non-causal).

Writes ``compare.json`` (everything), ``compare.md`` (tables) and ``compare.png`` (one
figure: a row per case, sprung | unsprung) into ``--out`` (default
``runs/compare-<name>``), each atomically (:func:`write_outputs`). The YAML schema is documented
in ``sweeps/compare_thesis.yaml``; the command's arguments are :mod:`qcar_jax.cli.compare`'s.
JAX is imported only inside :func:`run_comparison`.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
from collections.abc import Mapping

from qcar_jax.common.io import (
    MAX_DATA_FILE_BYTES,
    join_key,
    load_yaml_bounded,
    read_text_bounded,
    short_repr,
)
from qcar_jax.common.validation import DEFAULT_VALIDATION_S
from qcar_jax.spec import twr as twr_spec
from qcar_jax.spec.compare import (
    FULL_CAR,
    FULL_CAR_SECTIONS,
    FULL_CAR_UNSUPPORTED,
    PRESETS,
    SCHEMA,
    CompareCase,
    CompareSpec,
    DesiredFile,
    DriftTracking,
    FullCarCase,
    FxlmsVariant,
    GeneratedDesired,
    QuickSizes,
)
from qcar_jax.spec.limits import MAX_FILTER_ORDER, MAX_ITERATIONS, MAX_RUN_SAMPLES, MAX_TAPS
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
    did_you_mean,
    split_key,
    type_name,
)
from qcar_jax.spec.stepsize import StepSize
from qcar_jax.sweep.config import CONTROL  # the sweep's control.reference (no JAX import)

PATHS = ("sprung", "unsprung")

DESIRED_KEYS = ("generate", "file")
SOURCES = ("continuous_zoh", "rig")
TABLE_THRESHOLDS = (5.0, 2.0, 1.0)  # the per-method table (rig time to reach on both paths)
# twr.* keys the compare sets itself (shared with FxLMS: the same identification record)
TWR_OWNED = ("id_duration_s", "excitation", "seed", "noise_rms")
STREAM_RIG_NOISE = 7  # the rig-like plant's sensor noise: fold_in(PRNGKey(identification.seed), 7)


# --------------------------------------------------------------------------- validation


def _duration(default=REQUIRED):
    """A duration [s] > 0 whose run (× fs) stays within the sweep's per-run bound."""

    def fn(value, path, ctx):
        v = Number(gt=0, unit="s")(value, path, ctx)
        if not v * ctx.fs <= MAX_RUN_SAMPLES:
            raise SpecError(path, f"{v:g} s at fs = {ctx.fs:g} Hz is {v * ctx.fs:.3g} samples, more than the {MAX_RUN_SAMPLES} allowed per run")
        return v

    return Custom(fn, default)


def _merge(base, over):
    """Recursive dict merge (lists and scalars in ``over`` replace)."""
    if isinstance(base, Mapping) and isinstance(over, Mapping):
        out = dict(base)
        for k, v in over.items():
            out[k] = _merge(base[k], v) if k in base else copy.deepcopy(v)
        return out
    return copy.deepcopy(over)


def _mu_pair(value, path, ctx):
    """``μ_n``: a number > 0 (both paths), or ``{sprung, unsprung}`` (each >= 0) -> [sprung, unsprung]."""
    if isinstance(value, Mapping):
        pair = Section({p: Number(ge=0) for p in PATHS})(value, path, ctx)
        return [pair["sprung"], pair["unsprung"]]
    return list(StepSize.of(Number(gt=0)(value, path, ctx)).values)  # one number: both paths (the one rule)


def _file_name(value, path, ctx):
    if not isinstance(value, str) or not value or any(c in value for c in "/\\") or value.startswith("."):
        raise SpecError(path, f"must be a non-empty file-name-safe string, got {short_repr(value)}")
    return value


def _schema(value, path, ctx):
    if value != SCHEMA:
        raise SpecError(path, f"must be {SCHEMA!r}, got {short_repr(value)}")
    return value


def _text(value, path, ctx):
    return str(value)


def _label(value, path, ctx):
    if value is not None and (isinstance(value, bool) or not isinstance(value, (str, int, float))):
        raise SpecError(path, f"must be a text, got {type_name(value)} {short_repr(value)}")
    return value


def _section_mapping(value, path, ctx):
    """A top-level default section: a mapping (null = none), checked key by key inside each case."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise SpecError(path, f"must be a mapping, got {type_name(value)} {short_repr(value)}")
    return value


def _drift(value, path, ctx):
    from qcar_jax.spec.drift import check_drift

    return check_drift(value, path)


def _excitation(value, path, ctx):
    return Section({"filters": Filters(min_len=0, as_given=True), "rms": Number(gt=0, unit="m/s")})(value, path, ctx)


def _desired_file(value, path, ctx):
    if not isinstance(value, str) or not value:
        raise SpecError(path, f"must be a path (.npy (n, 2), .npz with 'desired', or .csv), got {short_repr(value)}")
    p = value if os.path.isabs(value) else os.path.join(ctx.base_dir, value)
    if not os.path.exists(p):
        raise SpecError(path, f"no such file: {p}")
    if not os.path.isfile(p):
        raise SpecError(path, f"{p} is not a regular file")
    if os.path.getsize(p) > MAX_DATA_FILE_BYTES:
        raise SpecError(path, f"{p} is more than the {MAX_DATA_FILE_BYTES} bytes allowed")
    return p


def _generate_check(out, raw, path, ctx):
    if 2 * out["fade_s"] >= out["duration_s"]:
        raise SpecError(join_key(path, "fade_s"), f"must be < duration_s / 2 = {out['duration_s'] / 2:g} s, got {short_repr(raw.get('fade_s', out['fade_s']))}")


_GENERATED = GeneratedDesired()  # (the defaults)
GENERATE = Section({
    "filters": Filters(_GENERATED.filter_dicts(), min_len=0, as_given=True),
    "rms": Number(_GENERATED.rms, gt=0, unit="m/s"),
    "duration_s": _duration(_GENERATED.duration_s),
    "source": Str(_GENERATED.source, choices=SOURCES),
    "lowpass": Filters(_GENERATED.lowpass_dicts(), min_len=0, nullable=True, as_given=True),
    "zero_phase": Bool(_GENERATED.zero_phase),
    "seed": Number(_GENERATED.seed, integer=True, ge=0),
    "fade_s": Number(_GENERATED.fade_s, ge=0, unit="s"),
}, check=_generate_check)


def _desired(value, path, ctx):
    """``desired``: ``{generate: {...}}`` or ``{file: PATH}`` (exactly one)."""
    des = Section({"generate": Custom(lambda v, p, c: v, None), "file": Custom(lambda v, p, c: v, None)})(value, path, ctx)
    given = [k for k in DESIRED_KEYS if k in value]
    if len(given) != 1:
        raise SpecError(path, f"give exactly one of 'generate' or 'file', got {given or 'neither'}")
    if given[0] == "generate":
        return {"generate": GENERATE(des["generate"], join_key(path, "generate"), ctx)}
    return {"file": _desired_file(des["file"], join_key(path, "file"), ctx)}


# the shared identification record: TWR's (its keys and defaults: TwrSettings'), and FxLMS' validation segment
_TWR_ID = twr_spec.TwrSettings()
IDENTIFICATION = Section({
    "excitation": Custom(_excitation, _TWR_ID.excitation.to_dict()),
    "duration_s": _duration(_TWR_ID.id_duration_s),
    "validation_s": _duration(DEFAULT_VALIDATION_S),
    "seed": twr_spec.FIELDS["seed"],
    "noise_rms": twr_spec.noise_rms,  # G, on the identification record
})


def _fxlms_id_check(out, raw, path, ctx):
    if not all(m > 0 for m in out["mu_normalized"]):
        raise SpecError(join_key(path, "mu_normalized"), "both paths need a step > 0 for identification")


def _power_normalization(value, path, ctx):
    """``{floor: G² | floor_ratio: x[, cutoff_hz, order]}`` (:func:`qcar_jax.fxlms.control`) -> the keys given, checked."""
    if value is None:
        return None
    out = Section({"floor": Number(None, gt=0, nullable=True, unit="G^2"), "floor_ratio": Number(None, gt=0, nullable=True),
                   "cutoff_hz": Number(0.3, gt=0, unit="Hz"), "order": Number(2, integer=True, ge=1, le=MAX_FILTER_ORDER)})(value, path, ctx)
    given = [k for k in ("floor", "floor_ratio") if out[k] is not None]
    if len(given) != 1:
        raise SpecError(path, f"give exactly one of floor (G^2) or floor_ratio (a fraction of the desired response's mean square), got {short_repr(value)}")
    return {k: out[k] for k in value}


def _variant_check(out, raw, path, ctx):
    """``init`` / ``init_file`` together (:func:`qcar_jax.common.warmstart.init_problem`), a step
    on at least one path, and the default label."""
    from qcar_jax.common import warmstart

    problem = warmstart.init_problem(out["init"], out["init_file"])
    if problem is not None:
        raise SpecError(join_key(path, problem[0]), problem[1])
    if out["init"] == "file":
        fpath = out["init_file"] if os.path.isabs(out["init_file"]) else os.path.join(ctx.base_dir, out["init_file"])
        if not os.path.isfile(fpath):
            raise SpecError(join_key(path, "init_file"), f"no such file: {fpath}")
        out["init_file"] = fpath
    if not any(m > 0 for m in out["mu_normalized"]):
        raise SpecError(join_key(path, "mu_normalized"), "at least one path must have a step > 0")
    if out["tracking"] is not None and out["variant"] == "prewhitened":
        raise SpecError(join_key(path, "tracking"), "drift tracking runs with variant fxlms or modified, not prewhitened (its whitening is fitted once)")
    if out["label"] is None:
        out["label"] = f"FxLMS {out['variant']} N={out['n_taps']} Δ={out['delay']} μn={out['mu_normalized']}"


def _init_file(value, path, ctx):
    if value is not None and not isinstance(value, str):
        raise SpecError(path, f"must be the path of an .npz holding 'weights' or null, got {short_repr(value)}")
    return value


FXLMS_VARIANT = Section({  # (in the order compare.json echoes them)
    "variant": Str("fxlms", choices=("fxlms", "modified", "prewhitened")),
    "n_taps": Number(350, integer=True, ge=1, le=MAX_TAPS),
    "delay": Number(115, integer=True, ge=0, le=MAX_TAPS, unit="samples"),
    "mu_normalized": Custom(_mu_pair, [0.02, 0.02]),
    "reference": CONTROL.fields["reference"],  # the sweep's control.reference ("unsprung" by default)
    "leakage": Number(0.0, ge=0),
    "power_normalization": Custom(_power_normalization, None),
    "drive_limit": Number(None, gt=0, nullable=True, unit="m/s"),
    "dac_delay": Number(0, integer=True, ge=0, le=MAX_TAPS, unit="samples"),
    "init": Custom(lambda v, p, c: v, "zeros"),  # with init_file: warmstart.init_problem (the check)
    "init_file": Custom(_init_file, None),
    "label": Custom(_label, None),
    "tracking": Section({  # spec.compare.DriftTracking (defaults there); null = off
        "model_mu_normalized": Number(DriftTracking.model_mu_normalized, ge=0, le=2),
        "refresh_s": Number(DriftTracking.refresh_s, gt=0, unit="s"),
        "resolve_s": Number(DriftTracking.resolve_s, gt=0, nullable=True, unit="s"),
        "resolve_latency_s": Number(DriftTracking.resolve_latency_s, ge=0, unit="s"),
    }, nullable=True),
}, check=_variant_check)

FXLMS = Section({
    "id": Section({
        "n_taps": Number(150, integer=True, ge=1, le=MAX_TAPS),
        "mu_normalized": Custom(_mu_pair, [0.2, 0.2]),
        "normalized": Bool(False),
        "leakage": Number(0.0, ge=0),
    }, check=_fxlms_id_check),
    "passes": Number(10, integer=True, ge=1, le=MAX_ITERATIONS),
    "variants": List(FXLMS_VARIANT, [{}], what="FxLMS variants"),
})

def _twr(value, path, ctx, idc: dict) -> list:
    """``twr: {common: {...}, variants: [{...}, ...]}`` -> per variant ``{label, config}`` (``config``:
    the :class:`~qcar_jax.spec.twr.TwrSettings` of common + variant + the shared identification,
    ``frf_update`` / ``update_min_coherence`` included). A key that comes from ``common`` is named there."""
    tw = Section({"common": Custom(_section_mapping, {}), "variants": List(Custom(_section_mapping), [{}], what="TWR variants")})(value, path, ctx)
    common = tw["common"]
    out = []
    for vi, v in enumerate(tw["variants"]):
        vw = join_key(join_key(path, "variants"), vi)
        merged = {**common, **v}

        def where_written(key, vw=vw, v=v):
            return join_key(vw if key in v else join_key(path, "common"), key)

        label = _label(merged.pop("label", None), where_written("label"), ctx)
        owned = [k for k in merged if k in TWR_OWNED]
        if owned:
            raise SpecError(where_written(owned[0]), "is set by the shared 'identification' section, not per TWR variant")
        tc = {**merged, "id_duration_s": float(idc["duration_s"]), "excitation": idc["excitation"], "seed": idc["seed"],
              "noise_rms": idc["noise_rms"]}
        try:
            tc = twr_spec.parse_twr(tc, ctx.fs, where=vw)
        except SpecError as exc:  # a key of common (not overridden by the variant) is named there
            keys, n = split_key(exc.path), len(split_key(vw) or ())
            if keys is not None and len(keys) > n and keys[n] not in v and keys[n] in common:
                raise SpecError(_extend(join_key(path, "common"), keys[n:]), exc.detail) from None
            raise
        ref = tc.reference if isinstance(tc.reference, str) else list(tc.reference)
        out.append({"label": label or f"TWR α={tc.alpha:g} λ={tc.regularization:g} ref={ref}" + (" FRF update" if tc.frf_update else ""),
                    "config": tc})
    return out


def _extend(path: str, keys) -> str:
    for k in keys:
        path = join_key(path, k)
    return path


def _case_name(value, path, ctx):
    if not isinstance(value, str) or not value:
        raise SpecError(path, f"must be a unique non-empty string, got {short_repr(value)}")
    return value


CASE = Section({
    "name": Custom(_case_name),
    "title": Custom(_text, None),
    "desired": Custom(_desired),
    "identification": Custom(_section_mapping, {}),  # merged over the top-level section, then checked
    "fxlms": Custom(_section_mapping, {}),
    "twr": Custom(_section_mapping, {}),
    # each key given replaces the top-level plant's (drift; effects / twin: the rig-like plant)
    "plant": Section({"drift": Custom(lambda v, p, c: v, None), "effects": Custom(lambda v, p, c: v, None),
                      "twin": Custom(lambda v, p, c: v, None), "preset": Str(None, choices=PRESETS, nullable=True)}),
    "new_recording": Section({"desired": Custom(_desired), "prepare_playbacks": Number(2, integer=True, ge=1, le=MAX_ITERATIONS)}, nullable=True),
})

_QUICK = QuickSizes()  # (the defaults)
TOP = Section({
    "schema": Custom(_schema, SCHEMA),
    "name": Custom(_file_name, "compare"),
    "description": Custom(_text, ""),
    "fs": Number(1000.0, gt=0, le=1e6, unit="Hz"),
    "plant": Section({"preset": Str("thesis", choices=PRESETS), "method": Str("tustin", choices=("tustin", "zoh")),
                      "drift": Custom(_drift, None),
                      # the rig-like plant: checked by spec.plant.PLANT in rig_plant() (the sweep's plant: schema)
                      "effects": Custom(lambda v, p, c: v, None), "twin": Custom(lambda v, p, c: v, None)}),
    "identification": Custom(_section_mapping, {}),  # the cases' defaults: checked inside each case
    "window_s": Number(10.0, gt=0, unit="s"),
    "thresholds_pct": List(Number(gt=0), [20.0, 10.0, 5.0, 2.0, 1.0], what="percentages"),
    "fxlms": Custom(_section_mapping, {}),
    "twr": Custom(_section_mapping, {}),
    "cases": Custom(lambda v, p, c: v),  # checked one by one below
    "quick": Section({
        "desired_duration_s": _duration(_QUICK.desired_duration_s),
        "id_duration_s": _duration(_QUICK.id_duration_s),
        "passes": Number(_QUICK.passes, integer=True, ge=1, le=MAX_ITERATIONS),
        "n_iter": Number(_QUICK.n_iter, integer=True, ge=1, le=MAX_ITERATIONS),
        "nperseg": Number(_QUICK.nperseg, integer=True, ge=1, le=MAX_RUN_SAMPLES),
        "window_s": Number(_QUICK.window_s, gt=0, unit="s"),
    }),
})


def _written_in_case(case_raw: Mapping, keys: list) -> bool:
    """Whether the value at ``keys`` (section, key, ...) of a case's merged section is the
    case's own (mappings merge key by key over the top-level section; a list or a scalar the case
    gives replaces the top-level one whole)."""
    node = case_raw
    for k in keys:
        if not isinstance(node, Mapping):
            return True
        if k not in node:
            return False
        node = node[k]
    return True


def _in_case(check, case_raw: Mapping, where: str, section: str):
    """``check()`` of a case's merged ``section``; an error at a value the case does not write
    itself is named where the file writes it: in the top-level section."""
    try:
        return check()
    except SpecError as exc:
        keys, own = split_key(exc.path), split_key(where)
        if keys is None or own is None or keys[:len(own) + 1] != own + [section]:
            raise
        rest = keys[len(own):]
        if _written_in_case(case_raw, rest):
            raise
        raise SpecError(_extend("", rest), exc.detail) from None


def rig_plant(effects, twin, method: str, path: str, ctx) -> dict | None:
    """The rig-like plant of ``plant: {effects: ..., twin: FILE}`` (as written; None: absent), checked
    by the sweep's one definition, :data:`qcar_jax.spec.plant.PLANT`, at ``path`` (errors name
    ``<path>.effects.<field>`` / ``<path>.twin``): with ``twin`` the twin's plant, ``effects``
    fields merged onto the twin's (the sweep's meaning); without, the thesis quarter car
    discretised by ``method`` with those effects and no input delay (the compare's linear plant has
    none). Returns the validated mapping (:class:`~qcar_jax.spec.plant.PlantSpec` fields), or None
    when neither is given."""
    from qcar_jax.spec.plant import PLANT

    if effects is None and twin is None:
        return None
    raw = {"twin": twin} if twin is not None else {"preset": "thesis", "method": method, "input_delay_samples": 0}
    if effects is not None:
        raw["effects"] = effects
    return PLANT(raw, path, ctx)


def _case_rig_plant(top: Mapping, case_plant: Mapping, top_rig, where: str, ctx):
    """A case's rig-like plant: the top-level one unless the case writes ``plant.effects`` or
    ``plant.twin`` (each key it writes replaces the top-level's)."""
    if not any(k in case_plant for k in ("effects", "twin")):
        return top_rig
    eff = case_plant["effects"] if "effects" in case_plant else top.get("effects")
    twin = case_plant["twin"] if "twin" in case_plant else top.get("twin")
    return rig_plant(eff, twin, top["method"], _extend(where, ("plant",)), ctx)


def _check_rig_like(where: str, rp, fx) -> None:
    """What the rig-like plant does not run: the prewhitened variant (no rig-like loop)."""
    if rp is None:
        return
    from qcar_jax.sim.loop import LOOP_VARIANTS

    for vi, v in enumerate(fx["variants"]):
        if v["variant"] not in LOOP_VARIANTS:
            raise SpecError(_extend(where, ("fxlms", "variants", vi, "variant")),
                            f"{v['variant']!r} has no rig-like-plant loop; with plant.effects / plant.twin use one of {list(LOOP_VARIANTS)}")


def validate(raw, *, base_dir: str = ".") -> CompareSpec:
    """Check a comparison definition and fill in defaults; a :class:`SpecError` (``ValueError``)
    names the key (a case's value from a top-level section by that section's key).

    Returns the :class:`~qcar_jax.spec.compare.CompareSpec`: top-level settings, and the cases
    each with its own fully merged identification / FxLMS / TWR sections.
    """
    ctx = Ctx(base_dir=base_dir)
    if isinstance(raw, Mapping):
        ctx.fs = TOP.fields["fs"](raw.get("fs", 1000.0), "fs", ctx)
    cfg = TOP(raw, "", ctx)
    top_plant = cfg["plant"]
    top_rig = rig_plant(top_plant["effects"], top_plant["twin"], top_plant["method"], "plant", ctx)
    cases_raw = List(Custom(lambda v, p, c: v), what="cases")(cfg["cases"], "cases", ctx)
    cases, names = [], set()
    for ci, c_raw in enumerate(cases_raw):
        where = join_key("cases", ci)
        if case_preset(c_raw, top_plant["preset"], where, ctx) == FULL_CAR:
            c = full_car_case(cfg, c_raw, where, ctx)
            if c["name"] in names:
                raise SpecError(join_key(where, "name"), f"must be a unique non-empty string, got {short_repr(c['name'])} again")
            names.add(c["name"])
            cases.append(c)
            continue
        c = CASE(c_raw, where, ctx)
        if c["name"] in names:
            raise SpecError(join_key(where, "name"), f"must be a unique non-empty string, got {short_repr(c['name'])} again")
        names.add(c["name"])
        idc = _in_case(lambda: IDENTIFICATION(_merge(cfg["identification"], c["identification"]), join_key(where, "identification"), ctx),
                       c_raw, where, "identification")
        fx = _in_case(lambda: FXLMS(_merge(cfg["fxlms"], c["fxlms"]), join_key(where, "fxlms"), ctx), c_raw, where, "fxlms")
        tv = _in_case(lambda: _twr(_merge(cfg["twr"], c["twr"]), join_key(where, "twr"), ctx, idc), c_raw, where, "twr")
        nr = c["new_recording"]
        drift = _drift(c_raw["plant"]["drift"], _extend(where, ("plant", "drift")), ctx) if "drift" in (c_raw.get("plant") or {}) \
            else cfg["plant"]["drift"]
        rp = _case_rig_plant(top_plant, c_raw.get("plant") or {}, top_rig, where, ctx)
        _check_rig_like(where, rp, fx)
        cases.append({"name": c["name"], "title": c["name"] if c["title"] is None else c["title"], "key": where,
                      "desired": c["desired"], "identification": idc, "fxlms": fx, "twr": tv, "drift": drift, "new_recording": nr,
                      "rig_plant": rp})
    return CompareSpec.from_mapping({"name": cfg["name"], "description": cfg["description"], "fs": cfg["fs"],
                                     "plant": {**top_plant, "rig": top_rig},
                                     "window_s": cfg["window_s"], "thresholds_pct": cfg["thresholds_pct"], "quick": cfg["quick"],
                                     "cases": cases})


def case_preset(c_raw, top_preset: str, where: str, ctx) -> str:
    """A case's plant preset: its ``plant.preset`` if it writes one, else the top-level one."""
    p = c_raw.get("plant") if isinstance(c_raw, Mapping) else None
    if isinstance(p, Mapping) and "preset" in p:
        return Str(choices=PRESETS)(p["preset"], _extend(where, ("plant", "preset")), ctx)
    return top_preset


FULL_CAR_CASE = Section({
    "name": Custom(_case_name),
    "title": Custom(_text, None),
    "desired": FULL_CAR_SECTIONS["desired"],
    "identification": Custom(_section_mapping, {}),
    "fxlms": Custom(_section_mapping, {}),
    "twr": Custom(_section_mapping, {}),
    "plant": Section({"preset": Str(FULL_CAR, choices=PRESETS), "drift": Custom(lambda v, p, c: v, None),
                      "effects": Custom(lambda v, p, c: v, None), "twin": Custom(lambda v, p, c: v, None)}),
    "new_recording": Custom(lambda v, p, c: v, None),
})


def full_car_case(cfg: Mapping, c_raw, where: str, ctx) -> dict:
    """A ``full_car`` case checked (the mapping :class:`~qcar_jax.spec.compare.FullCarCase` reads): its
    sections merged over the top-level ones and checked by
    :data:`~qcar_jax.spec.compare.FULL_CAR_SECTIONS` (an error at a top-level value is named there);
    the quarter car's scenario keys (a drifting rig, the rig-like plant, a new recording) are errors."""
    c = FULL_CAR_CASE(c_raw, where, ctx)
    top_plant = cfg["plant"]
    for key, what in FULL_CAR_UNSUPPORTED.items():
        parts = key.split(".")
        in_case = c.get(parts[0]) if len(parts) == 1 else c["plant"].get(parts[1])
        if in_case is not None:
            raise SpecError(_extend(where, parts), f"the full car runs no {what} (the quarter car's scenario); remove it")
        if len(parts) == 2 and top_plant.get(parts[1]) is not None:
            raise SpecError(key, f"the full car case {where} ({c['name']!r}) runs no {what}; set it per quarter-car case instead")
    sec = FULL_CAR_SECTIONS
    idc = _in_case(lambda: sec["identification"](_merge(cfg["identification"], c["identification"]), join_key(where, "identification"), ctx),
                   c_raw, where, "identification")
    fx = _in_case(lambda: sec["fxlms"](_merge(cfg["fxlms"], c["fxlms"]), join_key(where, "fxlms"), ctx), c_raw, where, "fxlms")
    tv = _in_case(lambda: _full_car_twr(_merge(cfg["twr"], c["twr"]), join_key(where, "twr"), ctx, idc), c_raw, where, "twr")
    return {"name": c["name"], "title": c["name"] if c["title"] is None else c["title"], "key": where, "preset": FULL_CAR,
            "desired": c["desired"], "identification": idc, "fxlms": fx, "twr": tv}


def _full_car_twr(value, path, ctx, idc: dict) -> list:
    """A full-car case's ``twr: {common: {...}, variants: [...]}`` -> the variants' checked mappings
    (:class:`~qcar_jax.spec.compare.FullCarTwrVariant` fields); a key from ``common`` is named there."""
    fields = FULL_CAR_SECTIONS["twr_fields"]
    tw = Section({"common": Custom(_section_mapping, {}), "variants": List(Custom(_section_mapping), [{}], what="TWR variants")})(value, path, ctx)
    common = tw["common"]
    n_id = round(idc["duration_s"] * ctx.fs)
    out = []
    for vi, v in enumerate(tw["variants"]):
        vw = join_key(join_key(path, "variants"), vi)
        merged = {**common, **v}

        def where_written(key, vw=vw, v=v):
            return join_key(vw if key in v else join_key(path, "common"), key)

        for key in merged:
            if key in TWR_OWNED:
                raise SpecError(where_written(key), "is set by the shared 'identification' section, not per TWR variant")
            if key not in fields:
                raise SpecError(where_written(key), f"unknown key{did_you_mean(key, fields)}; allowed: {list(fields)}")
        r = {k: f(merged[k], where_written(k), ctx) if k in merged else copy.deepcopy(f.default) for k, f in fields.items()}
        if r["nperseg"] > n_id:
            raise SpecError(where_written("nperseg"), f"must be <= the identification record ({n_id} samples = identification.duration_s * fs), "
                            f"got {r['nperseg']}")
        if r["noverlap"] is None:
            r["noverlap"] = r["nperseg"] // 2
        elif r["noverlap"] >= r["nperseg"]:
            raise SpecError(where_written("noverlap"), f"must be < nperseg ({r['nperseg']}), got {r['noverlap']}")
        try:
            twr_spec.window_weights(r["window"], r["nperseg"])
        except ValueError as exc:
            raise SpecError(where_written("window"), str(exc).removeprefix("window ")) from None
        if r["label"] is None:
            r["label"] = f"TWR α={r['alpha']:g} λ={r['regularization']:g} weights={r['weights'] if isinstance(r['weights'], str) else 'given'}"
        out.append(r)
    return out


def load(path: str) -> CompareSpec:
    """Read and :func:`validate` a comparison YAML file (a regular UTF-8 file of at most 4 MiB);
    every error names the file."""
    raw = load_yaml_bounded(read_text_bounded(path, what="compare file"), path)
    try:
        return validate(raw, base_dir=os.path.dirname(os.path.abspath(path)))
    except SpecError as exc:
        raise exc.in_file(path) from None


def apply_quick(cfg: CompareSpec) -> CompareSpec:
    """Shrink every case for a smoke run (``--quick``): short records, few passes."""
    q = cfg.quick

    def quick_case(c):
        if isinstance(c, FullCarCase):
            from qcar_jax.studies import compare_full_car

            return compare_full_car.quick_case(c, q)
        return _quick_case(c, q)

    return dataclasses.replace(cfg, window_s=min(cfg.window_s, q.window_s), cases=tuple(quick_case(c) for c in cfg.cases))


def _quick_desired(des, q: QuickSizes):
    if not isinstance(des, GeneratedDesired):
        return des
    duration_s = min(des.duration_s, q.desired_duration_s)
    return dataclasses.replace(des, duration_s=duration_s, fade_s=min(des.fade_s, 0.1 * duration_s))


def _quick_case(c: CompareCase, q: QuickSizes) -> CompareCase:
    idc = dataclasses.replace(c.identification, duration_s=min(c.identification.duration_s, q.id_duration_s))
    nr = c.new_recording
    if nr is not None:
        nr = dataclasses.replace(nr, desired=_quick_desired(nr.desired, q), prepare_playbacks=min(nr.prepare_playbacks, q.n_iter))
    twr = []
    for v in c.twr:
        tc = v.config
        nperseg = min(tc.nperseg, q.nperseg)
        noverlap = tc.noverlap if nperseg == tc.nperseg and tc.noverlap < nperseg else nperseg // 2
        twr.append(dataclasses.replace(v, config=dataclasses.replace(tc, id_duration_s=idc.duration_s, n_iter=min(tc.n_iter, q.n_iter),
                                                                    nperseg=nperseg, noverlap=noverlap)))
    return dataclasses.replace(c, identification=idc, desired=_quick_desired(c.desired, q), new_recording=nr,
                               fxlms=dataclasses.replace(c.fxlms, passes=min(c.fxlms.passes, q.passes)), twr=tuple(twr))


# --------------------------------------------------------------------------- signals


def desired_response(des: GeneratedDesired | DesiredFile, key: str, rig, continuous, fs: float,
                     quick_limit_s: float | None = None):
    """The desired ``(n, 2)`` [sprung, unsprung] in G (numpy float64); ``key`` names the
    setting in errors (``cases[0].desired``).

    ``generate``: Gaussian noise shaped by ``filters`` (RMS ``rms`` m/s, raised-cosine
    fades of ``fade_s`` at both ends so the record starts and ends at rest), through the
    continuous plant (``source: continuous_zoh``: exact for a sample-and-hold input, like
    MATLAB ``lsim``, §5.3.2) or the rig model itself (``source: rig``: data recorded on
    the rig, §6.4.2), then optionally low-passed (``lowpass``; ``zero_phase`` = forward-
    backward). ``file``: .npy ``(n, 2)``, .npz holding ``desired``, or .csv (2 columns).
    """
    import jax
    import numpy as np
    import scipy.signal

    from qcar_jax import plant, signals
    from qcar_jax.studies.desired import noise_through_plant

    where = join_key(key, "file")
    if isinstance(des, DesiredFile):
        path = des.path
        try:
            if path.endswith(".npz"):
                with np.load(path) as z:
                    if "desired" not in z:
                        raise ValueError(f"{path}: .npz must hold an array named 'desired'")
                    d = np.asarray(z["desired"], float)
            elif path.endswith(".npy"):
                d = np.asarray(np.load(path), float)
            elif path.endswith(".csv"):
                d = np.loadtxt(path, delimiter=",", ndmin=2)
            else:
                raise ValueError(f"{path}: desired file must be .npy, .npz or .csv")
        except UnicodeDecodeError:
            raise ValueError(f"{where}: {path} is not UTF-8 text") from None
        except (OSError, ValueError) as exc:  # never echo the file's contents (a numpy parse error quotes them)
            why = str(exc) if str(exc).startswith(path) else f"{path}: cannot be read as a numeric array ({type(exc).__name__})"
            raise ValueError(f"{where}: {why}") from None
        if d.ndim != 2 or d.shape[1] != 2 or d.shape[0] < 16 or not np.all(np.isfinite(d)):
            raise ValueError(f"{where}: need a finite (n >= 16, 2) array [sprung, unsprung] in G, got shape {d.shape}")
        if quick_limit_s is not None:
            d = d[: max(16, int(quick_limit_s * fs))]
        return d
    src = plant.discretize(continuous, fs, "zoh") if des.source == "continuous_zoh" else rig
    d = np.asarray(noise_through_plant(jax.random.PRNGKey(des.seed), int(round(des.duration_s * fs)), des.filter_dicts(), des.rms,
                                       fs, src, fade_s=des.fade_s), float)
    if des.lowpass:
        sos = signals.cascade_sos(des.lowpass_dicts(), fs)
        d = scipy.signal.sosfiltfilt(sos, d, axis=0) if des.zero_phase else scipy.signal.sosfilt(sos, d, axis=0)
    return d


# --------------------------------------------------------------------------- the two methods


def _block_metrics(error, desired, block: int, fs: float):
    """RMS error % and dB reduction ``(n_blocks, 2)`` of consecutive ``block``-sample blocks
    (:func:`qcar_jax.metrics.rms_error_pct` / ``db_reduction`` of each whole block)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from qcar_jax import metrics

    n_blocks = error.shape[0] // block
    if n_blocks == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    e = jnp.asarray(error[: n_blocks * block]).reshape(n_blocks, block, 2)
    d = jnp.asarray(desired[: n_blocks * block]).reshape(n_blocks, block, 2)
    pct = jax.vmap(lambda a, b: metrics.rms_error_pct(a, b, window=None))(e, d)
    db = jax.vmap(lambda a, b: metrics.db_reduction(a, b, fs, window=None))(e, d)
    return np.asarray(pct, float), np.asarray(db, float)


def run_fxlms(case: CompareCase, rig, desired, x_id, y_id, fs: float, window_s: float, validation_record=None) -> dict:
    """LMS identification on the shared record, then each FxLMS variant over ``passes`` loops."""
    import jax.numpy as jnp
    import numpy as np

    from qcar_jax import fxlms, lms, metrics
    from qcar_jax.common import validation
    from qcar_jax.spec import stepsize

    fx = case.fxlms
    fid = fx.id
    x = jnp.asarray(x_id)
    y = jnp.asarray(y_id)
    p_x = float(np.mean(np.asarray(x_id) ** 2))
    mu_id = stepsize.raw_step(np.asarray(fid.mu_normalized, float), fid.n_taps, p_x, nlms=fid.normalized)
    ident = lms.identify_plant(x, y, jnp.asarray(mu_id), fid.n_taps, normalized=fid.normalized, leakage=fid.leakage)
    models = np.asarray(ident.weights)
    id_pct = np.asarray(metrics.rms_error_pct(ident.error, y, window=int(10 * fs)), float)
    n = desired.shape[0]
    passes = fx.passes
    d_loop = np.tile(desired, (passes, 1))
    t_id = x_id.shape[0] / fs  # identification, then the validation segment (both rig time)
    out = {"models_running_rms_error_pct_last_10s": id_pct, "variants": []}
    if validation_record is not None:
        x_v, y_v = validation_record
        out["models_validation_rms_error_pct"] = validation.validation_rms_error_pct(models, x_v, y_v)
        t_id += x_v.shape[0] / fs
    win = max(1, int(round(window_s * fs)))
    for v in fx.variants:
        ref = v.reference if isinstance(v.reference, str) else jnp.asarray(v.reference, float)
        r = fxlms.reference_signal(jnp.asarray(d_loop), ref)
        p_f = np.asarray(jnp.mean(fxlms.filtered_reference(r, jnp.asarray(models)) ** 2, axis=0), float)
        mu_nv = np.asarray(v.mu_normalized, float)
        pbar = None if v.power_normalization is None else np.mean(d_loop**2, axis=0)
        mu = np.asarray(stepsize.raw_step(mu_nv, v.n_taps, p_f, pbar), float)
        w0 = initial_weights(v, models, desired, mu)
        res = fxlms.control(
            jnp.asarray(d_loop), rig, jnp.asarray(models), v.n_taps, v.delay, jnp.asarray(mu),
            reference=ref, leakage=v.leakage, power_normalization=v.power_normalization,
            drive_limit=v.drive_limit, dac_delay=v.dac_delay, variant=v.variant,
            w0=None if w0 is None else jnp.asarray(w0),
        )
        e = np.asarray(res.error, float)
        dd = e + np.asarray(res.response, float)  # the delayed desired d(k − Δ)
        w_pct, w_db = _block_metrics(e, dd, win, fs)
        w_t = t_id + np.arange(1, w_pct.shape[0] + 1) * win / fs
        p_pct, p_db = _block_metrics(e, dd, n, fs)
        p_t = t_id + np.arange(1, passes + 1) * n / fs
        div = np.asarray(res.diverged)
        out["variants"].append({
            "label": v.label, "settings": v, "mu": mu, "filtered_reference_power": p_f,
            "window_rig_time_s": np.asarray(w_t), "window_rms_error_pct": np.asarray(w_pct), "window_db_reduction": np.asarray(w_db),
            "pass_rig_time_s": np.asarray(p_t), "pass_rms_error_pct": np.asarray(p_pct), "pass_db_reduction": np.asarray(p_db),
            "diverged": bool(np.any(div)) or not np.all(np.isfinite(e)),
        })
    return out


def initial_weights(v: FxlmsVariant, models, desired, mu):
    """W₀ of an FxLMS variant (``init``; :mod:`qcar_jax.common.warmstart`): None (zeros), the Wiener
    controller on the identified ``models`` and the ``desired`` record (path weights: the raw
    steps ``mu``, over P̄ with power normalisation — eq 23's fixed point), or a file's."""
    from qcar_jax.common import warmstart

    c = warmstart.step_path_weights(mu, desired, v.power_normalization is not None)
    ref = v.reference if isinstance(v.reference, str) else list(v.reference)
    return warmstart.initial_controller(v.init, v.n_taps, init_file=v.init_file, models=models, desired=desired,
                                        delay=v.delay, reference=ref, path_weights=c)


def floor_weights(v: FxlmsVariant, mu, record):
    """The path weights of a variant's floor (and of its re-computed Wiener controller): its raw
    steps ``mu``, over P̄ with power normalisation (eq 23's fixed point)."""
    import numpy as np

    mu = np.asarray(mu, float)
    return mu if v.power_normalization is None else mu / np.mean(np.asarray(record, float) ** 2, axis=0)


def _metrics_pct_db(error, desired):
    import numpy as np

    pct = 100.0 * np.sqrt(np.mean(error**2, axis=0) / np.mean(desired**2, axis=0))
    return pct, -20.0 * np.log10(pct / 100.0)


def run_scenario_case(case: CompareCase, rig_s, x_id, y_id, validation_record, desired_a, desired_b, fs: float, window_s: float) -> tuple:
    """One case on a :class:`qcar_jax.studies.scenarios.Rig` (drifting or not; recording A, then B when
    ``new_recording``): every TWR variant (FRF update or not) and FxLMS variant (any ``init``).

    Rig time runs from the start of identification; with ``new_recording`` the reported times
    are on B (from its first playback / pass), the preparation on A — identification, the
    validation segment and ``prepare_playbacks`` × the record for every method — not counted.
    Returns ``(twr list, fxlms dict)`` in the shapes :func:`run_twr` / :func:`run_fxlms` give.
    """
    import jax.numpy as jnp
    import numpy as np

    from qcar_jax import fxlms, lms, metrics, twr
    from qcar_jax.common import validation
    from qcar_jax.spec import stepsize
    from qcar_jax.studies import scenarios

    nr = case.new_recording
    rig_like = isinstance(rig_s, scenarios.EffectsRig)
    t_id = x_id.shape[0] / fs
    n_a = desired_a.shape[0]
    prep = nr.prepare_playbacks if nr else 0
    target = desired_b if nr else desired_a
    tw_out = []
    for v in case.twr:
        tc = v.config
        est = twr.h1_estimate(jnp.asarray(x_id), jnp.asarray(y_id), fs, tc.nperseg, tc.noverlap, tc.window)
        f = np.asarray(est.freqs_hz)
        inb = (f >= tc.band_hz[0]) & (f <= tc.band_hz[1])
        coh = np.asarray(est.coherence)[inb].mean(axis=0)
        t0 = t_id
        if prep:
            pa = scenarios.twr_playbacks(rig_s, desired_a, est, tc, t0=t0, n_iter=prep)
            est, t0 = pa["frf"], float(pa["rig_time_s"][-1])
        r = scenarios.twr_playbacks(rig_s, target, est, tc, t0=t0, n_iter=tc.n_iter)
        pct = r["rms_error_pct"]
        times = r["rig_time_s"] - (t0 if nr else 0.0)
        tw_out.append({"label": v.label, "config": tc, "frf_update": v.frf_update, "rms_error_pct": pct,
                       "db_reduction": -20.0 * np.log10(pct / 100.0), "drive_rms": r["drive_rms"], "rig_time_s": times,
                       "diverged": r["diverged"], "coherence_band_mean": coh})
    # FxLMS: LMS models from the same identification record, validated on the fresh segment
    fid = case.fxlms.id
    p_x = float(np.mean(x_id**2))
    mu_id = stepsize.raw_step(np.asarray(fid.mu_normalized, float), fid.n_taps, p_x, nlms=fid.normalized)
    ident = lms.identify_plant(jnp.asarray(x_id), jnp.asarray(y_id), jnp.asarray(mu_id), fid.n_taps, normalized=fid.normalized, leakage=fid.leakage)
    models = np.asarray(ident.weights, float)
    x_v, y_v = validation_record
    out = {"models_running_rms_error_pct_last_10s": np.asarray(metrics.rms_error_pct(ident.error, jnp.asarray(y_id), window=int(10 * fs)), float),
           "models_validation_rms_error_pct": validation.validation_rms_error_pct(models, x_v, y_v), "variants": []}
    if rig_like:  # what the sensors read on the rig at rest, relative to the desired: no method measures below it
        out["sensor_noise_floor_pct"] = sensor_noise_floor_pct(rig_s, target)
        # what one drive can reach through the linear models (the first variant's path weights): the record was
        # made on the linear car, and the rig-like plant's linearisation has another sprung / unsprung ratio
        from qcar_jax.common import wiener

        v0 = case.fxlms.variants[0]
        out["models_single_input_bound_pct"] = wiener.single_input_bound(models, target, floor_weights(v0, steps_of(v0, models, target), target))
    t0 = t_id + x_v.shape[0] / fs
    passes = case.fxlms.passes
    floor_cache = {}
    win = max(1, int(round(window_s * fs)))
    for v in case.fxlms.variants:
        ref = v.reference if isinstance(v.reference, str) else jnp.asarray(v.reference, float)

        def steps(record):
            r = fxlms.reference_signal(jnp.asarray(record), ref)
            p_f = np.asarray(jnp.mean(fxlms.filtered_reference(r, jnp.asarray(models)) ** 2, axis=0), float)
            pbar = None if v.power_normalization is None else np.mean(record**2, axis=0)
            return np.asarray(stepsize.raw_step(np.asarray(v.mu_normalized, float), v.n_taps, p_f, pbar), float), p_f

        kw = dict(reference=ref, leakage=v.leakage, power_normalization=v.power_normalization, drive_limit=v.drive_limit, variant=v.variant)
        mu_a, _ = steps(desired_a)
        w0 = initial_weights(v, models, desired_a, mu_a)
        tc0 = t0
        if prep:
            w0, _, _ = scenarios.fxlms_adapt(rig_s, np.tile(desired_a, (prep, 1)), models, v.n_taps, v.delay, mu_a, t0=tc0, w0=w0, **kw)
            tc0 += prep * n_a / fs
        mu, p_f = steps(target)
        loop = np.tile(target, (passes, 1))
        track = None
        if v.tracking is None:
            w, e, y, u = scenarios.fxlms_adapt(rig_s, loop, models, v.n_taps, v.delay, mu, t0=tc0, w0=w0, return_drive=True, **kw)
        else:
            tr = scenarios.fxlms_track(rig_s, loop, models, v.n_taps, v.delay, mu, t0=tc0, w0=w0, tracking=v.tracking, record=target,
                                       path_weights=floor_weights(v, mu, target), **kw)
            w, e, y, u = tr.weights, tr.error, tr.response, tr.drive
            track = {"resolves": tr.resolves, "resolve_latency_s": v.tracking.resolve_latency_s}
            if not rig_like:  # (the rig-like plant has no impulse response to compare the models with)
                t_end = tc0 + loop.shape[0] / fs
                h_end = scenarios.plant_impulse(rig_s, t_end - 0.5 / fs, models.shape[1])
                track.update(models_final_misalignment_db=validation.misalignment_db(tr.models, h_end),
                             models_initial_misalignment_db=validation.misalignment_db(models, h_end))
        dd = e + y
        w_pct, w_db = _block_metrics(e, dd, win, fs)
        n = target.shape[0]
        p_pct, p_db = _block_metrics(e, dd, n, fs)
        base = 0.0 if nr else tc0
        div = np.asarray(metrics.diverged(jnp.asarray(e), jnp.asarray(dd)))
        # the limiting terms: the floor of this N, Δ on the rig at the start (and, drifting, the end) of
        # control (true plant), and the bound of any drive over the run (every window)
        c_w = floor_weights(v, mu, target)
        t_end = tc0 + loop.shape[0] / fs
        ends = (tc0,) if rig_s.constant or rig_like else (tc0, t_end - 0.5 / fs)  # (models' floor: no plant of time t)
        key = (v.n_taps, v.delay, tuple(np.round(c_w / np.max(c_w), 12)), ref if isinstance(ref, str) else tuple(np.asarray(ref)), ends)
        if key not in floor_cache:
            if rig_like:  # no impulse response: the floor on the identified models, and the models' error under this drive
                floor_cache[key] = scenarios.floor_on_models(models, target, v.reference, c_w, v.n_taps, v.delay)[None]
            else:
                floor_cache[key] = scenarios.floors_over_time(rig_s, target, v.reference, c_w, ends, n_taps=v.n_taps, delay=v.delay)["fir_floor_pct"]
        floor = floor_cache[key]
        limits = {"wiener_floor_pct": floor[0]}
        if rig_like:
            limits = {"models_floor_pct": floor[0], "model_error_control_pct": model_error_pct(models, u, y, target)}
        w_t_abs = tc0 + np.arange(1, w_pct.shape[0] + 1) * win / fs
        bound = scenarios.floors_over_time(rig_s, target, v.reference, c_w, w_t_abs - win / (2 * fs))["single_input_bound_pct"] \
            if not (rig_s.constant or rig_like) else None
        out["variants"].append({
            "label": v.label, "settings": v, "mu": mu, "filtered_reference_power": p_f, "final_weights": w, **limits,
            **({} if rig_s.constant or rig_like else {"wiener_floor_end_pct": floor[-1], "window_single_input_bound_pct": bound}),
            **({} if track is None else {"tracking": track}),
            "window_rig_time_s": base + np.arange(1, w_pct.shape[0] + 1) * win / fs, "window_rms_error_pct": w_pct, "window_db_reduction": w_db,
            "pass_rig_time_s": base + np.arange(1, passes + 1) * n / fs, "pass_rms_error_pct": p_pct, "pass_db_reduction": p_db,
            "diverged": bool(np.any(div)) or not np.all(np.isfinite(e)),
        })
    return tw_out, out


def steps_of(v: FxlmsVariant, models, record):
    """The raw steps ``(2,)`` of an FxLMS variant on ``record (n, 2)`` with ``models (2, L)``
    (:func:`qcar_jax.spec.stepsize.raw_step` against the filtered reference's power)."""
    import jax.numpy as jnp
    import numpy as np

    from qcar_jax import fxlms
    from qcar_jax.spec import stepsize

    ref = v.reference if isinstance(v.reference, str) else jnp.asarray(v.reference, float)
    r = fxlms.reference_signal(jnp.asarray(record), ref)
    p_f = np.asarray(jnp.mean(fxlms.filtered_reference(r, jnp.asarray(models)) ** 2, axis=0), float)
    pbar = None if v.power_normalization is None else np.mean(np.asarray(record) ** 2, axis=0)
    return np.asarray(stepsize.raw_step(np.asarray(v.mu_normalized, float), v.n_taps, p_f, pbar), float)


def sensor_noise_floor_pct(rig_s, record):
    """RMS of what the rig-like plant's sensors read at rest (zero drive: the noise through the
    sensor chain) over one ``record (n, 2)`` length, in % of the record's RMS per path ``(2,)``."""
    import numpy as np

    d = np.asarray(record, float)
    y0 = np.asarray(rig_s.simulate(np.zeros(d.shape[0]), 0.0), float)
    return 100.0 * np.sqrt(np.mean(y0**2, axis=0) / np.mean(d**2, axis=0))


def model_error_pct(models, drive, response, record):
    """The FIR ``models (2, L)``' error under a control run's ``drive (n,)``: RMS of ``response − models ∗
    drive`` over the last ``record`` length, in % of the ``record (m, 2)``'s RMS per path ``(2,)`` —
    the part of the measured response (sensor noise included) the linear models do not explain."""
    import numpy as np

    from qcar_jax.common.validation import fir_output

    d = np.asarray(record, float)
    m = d.shape[0]
    pred = fir_output(np.asarray(models, float), np.asarray(drive, float)).T
    r = np.asarray(response, float)[-m:] - pred[-m:]
    return 100.0 * np.sqrt(np.mean(r**2, axis=0) / np.mean(d**2, axis=0))


def run_twr(case: CompareCase, rig, desired) -> list[dict]:
    """Every TWR variant of the case, through :func:`qcar_jax.twr.twr_sweep` (one vmap per shape group)."""
    from qcar_jax import twr

    res = twr.twr_sweep([v.config for v in case.twr], dss=rig, desired=desired)
    return [{"label": v.label, **r} for v, r in zip(case.twr, res, strict=True)]


# --------------------------------------------------------------------------- summary


def _time_to(times, pct, thr):
    """First rig time at which the error is at or below ``thr`` (None if never)."""
    import numpy as np

    ok = np.nonzero(np.asarray(pct) <= thr)[0]
    return float(times[ok[0]]) if ok.size else None


def summarise(case_out: dict, thresholds) -> dict:
    """Best variant per method (lowest final max-path error), time to thresholds, winners."""
    import numpy as np

    def worst_final(pct):
        p = np.asarray(pct)[-1]
        return float(np.max(p)) if np.all(np.isfinite(p)) else math.inf

    tw = case_out["twr"]
    fx = case_out["fxlms"]["variants"]
    bt = min(range(len(tw)), key=lambda i: worst_final(tw[i]["rms_error_pct"]))
    bf = min(range(len(fx)), key=lambda i: worst_final(fx[i]["pass_rms_error_pct"]))
    t, f = tw[bt], fx[bf]
    rows = []
    for thr in thresholds:
        row = {"threshold_pct": thr}
        for j, p in enumerate(PATHS):
            tt = _time_to(t["rig_time_s"], t["rms_error_pct"][:, j], thr)
            tf = _time_to(f["window_rig_time_s"], f["window_rms_error_pct"][:, j], thr) if len(f["window_rig_time_s"]) else None
            row[f"twr_s_{p}"] = tt
            row[f"fxlms_s_{p}"] = tf
            row[f"winner_{p}"] = ("tie" if tt == tf else "TWR" if (tf is None or (tt is not None and tt < tf)) else "FxLMS") if (tt, tf) != (None, None) else "neither"
        rows.append(row)
    # like for like: playback n of TWR vs pass n of FxLMS (same rig-time span)
    m = min(len(t["rig_time_s"]), len(f["pass_rig_time_s"]))
    per_pass = []
    for k in range(m):
        per_pass.append({"n": k + 1, "twr_rig_time_s": float(t["rig_time_s"][k]), "fxlms_rig_time_s": float(f["pass_rig_time_s"][k]),
                         **{f"twr_pct_{p}": float(t["rms_error_pct"][k, j]) for j, p in enumerate(PATHS)},
                         **{f"fxlms_pct_{p}": float(f["pass_rms_error_pct"][k, j]) for j, p in enumerate(PATHS)}})
    # the same rig-time budget for both: the shorter of the two runs
    budget = min(float(t["rig_time_s"][-1]), float(f["window_rig_time_s"][-1]) if len(f["window_rig_time_s"]) else math.inf)
    it = np.nonzero(np.asarray(t["rig_time_s"]) <= budget + 1e-9)[0]
    iw = np.nonzero(np.asarray(f["window_rig_time_s"]) <= budget + 1e-9)[0]
    at_budget = {"rig_time_s": budget}
    for j, p in enumerate(PATHS):
        te = float(t["rms_error_pct"][it[-1], j]) if it.size else None
        fe = float(f["window_rms_error_pct"][iw[-1], j]) if iw.size else None
        at_budget[f"twr_pct_{p}"] = te
        at_budget[f"fxlms_pct_{p}"] = fe
        at_budget[f"winner_{p}"] = "neither" if te is None and fe is None else "TWR" if fe is None or (te is not None and te < fe) else "FxLMS"
    return {"best_twr": t["label"], "best_fxlms": f["label"], "thresholds": rows, "per_pass": per_pass, "at_budget": at_budget,
            "twr_final_pct": t["rms_error_pct"][-1], "twr_final_rig_time_s": float(t["rig_time_s"][-1]),
            "fxlms_final_pct": f["pass_rms_error_pct"][-1], "fxlms_final_rig_time_s": float(f["pass_rig_time_s"][-1]),
            "twr_final_db": t["db_reduction"][-1], "fxlms_final_db": f["pass_db_reduction"][-1]}


def _curves(case_out):
    """(label, kind, times (k,), pct (k, 2)) per method: TWR playbacks, FxLMS windows."""
    import numpy as np

    out = [(v["label"], "TWR", np.asarray(v["rig_time_s"], float), np.asarray(v["rms_error_pct"], float)) for v in case_out["twr"]]
    out += [(v["label"], "FxLMS", np.asarray(v["window_rig_time_s"], float), np.asarray(v["window_rms_error_pct"], float)) for v in case_out["fxlms"]["variants"]]
    return out


def method_table(case_out: dict, thresholds=(5.0, 2.0, 1.0)) -> list[dict]:
    """Per method: rig time to reach each threshold on BOTH paths (max of the two ≤ it), whether it
    then holds (every later point ≤ it), the error at the end of TWR's 2nd playback (equal rig
    time), the final and the best error per path, and for FxLMS the limiting terms (the Wiener
    floor of its N, Δ on the true plant; the models' validation error)."""
    import numpy as np

    tw0 = case_out["twr"][0]["rig_time_s"]
    t2 = float(tw0[min(1, len(tw0) - 1)])
    rows = []
    for label, kind, t, p in _curves(case_out):
        worst = np.where(np.all(np.isfinite(p), axis=1), np.max(p, axis=1), np.inf) if len(t) else np.zeros(0)
        r = {"method": label, "kind": kind}
        for thr in thresholds:
            ok = np.nonzero(worst <= thr)[0]
            r[f"t_{thr:g}"] = float(t[ok[0]]) if ok.size else None
            r[f"holds_{thr:g}"] = bool(ok.size and np.all(worst[ok[0]:] <= thr))
        at = np.nonzero(t <= t2 + 1e-9)[0]
        r["t_equal_s"] = t2
        r["at_equal_pct"] = p[at[-1]].tolist() if at.size else None
        r["final_pct"] = p[-1].tolist() if len(t) else None
        r["final_t_s"] = float(t[-1]) if len(t) else None
        r["best_pct"] = np.nanmin(np.where(np.isfinite(p), p, np.nan), axis=0).tolist() if len(t) else None
        if "sensor_noise_floor_pct" in case_out["fxlms"]:  # the rig-like plant
            r["sensor_noise_pct"] = np.asarray(case_out["fxlms"]["sensor_noise_floor_pct"], float).tolist()
            r["models_bound_pct"] = np.asarray(case_out["fxlms"]["models_single_input_bound_pct"], float).tolist()
            if kind == "TWR" and len(t) >= 2:
                r["last_change_pct"] = (p[-1] - p[-2]).tolist()
        if kind == "FxLMS":
            v = next(x for x in case_out["fxlms"]["variants"] if x["label"] == label)
            for k in ("models_floor_pct", "model_error_control_pct"):
                if k in v:
                    r[k] = np.asarray(v[k], float).tolist()
            if "wiener_floor_pct" in v:
                r["floor_pct"] = np.asarray(v["wiener_floor_pct"], float).tolist()
            if "wiener_floor_end_pct" in v:
                r["floor_end_pct"] = np.asarray(v["wiener_floor_end_pct"], float).tolist()
            r["model_validation_pct"] = np.asarray(case_out["fxlms"]["models_validation_rms_error_pct"], float).tolist()
            if "tracking" in v:
                rs = v["tracking"]["resolves"]
                r["tracking"] = {"resolves": len(rs), "applied": sum(q["applied_s"] is not None for q in rs),
                                 "compute_s_max": max((q["compute_s"] for q in rs), default=None),
                                 "iterations_max": max((q.get("iterations", 0) for q in rs), default=None),
                                 "all_converged": all(q.get("converged", True) for q in rs),
                                 "latency_s": v["tracking"]["resolve_latency_s"]}
                if "models_final_misalignment_db" in v["tracking"]:
                    r["tracking"]["models_misalignment_db"] = [np.asarray(v["tracking"]["models_initial_misalignment_db"], float).tolist(),
                                                               np.asarray(v["tracking"]["models_final_misalignment_db"], float).tolist()]
        r.update(_bound_terms(case_out, t))
        rows.append(r)
    return rows


def _bound_terms(case_out: dict, t) -> dict:
    """On a drifting rig: the single-input bound (any drive, the first FxLMS variant's path weights)
    at a method's last point ``t[-1]`` and the rig time from which it exceeds 1 % on a path."""
    import numpy as np

    v = next((x for x in case_out["fxlms"]["variants"] if "window_single_input_bound_pct" in x), None)
    if v is None or not len(t):
        return {}
    bt, b = np.asarray(v["window_rig_time_s"], float), np.asarray(v["window_single_input_bound_pct"], float)
    over = np.nonzero(np.max(b, axis=1) > 1.0)[0]
    at = np.argmin(np.abs(bt - t[-1]))
    return {"bound_final_pct": b[at].tolist(), "bound_over_1_s": float(bt[over[0]]) if over.size else None}


def _pair(v):
    return "—" if v is None else f"{_fmt(float(v[0]))} / {_fmt(float(v[1]))}"


def method_table_markdown(cases: list[dict], thresholds=(5.0, 2.0, 1.0)) -> list[str]:
    """The table users look at: one row per (scenario, method)."""
    head = "| scenario | method | " + " | ".join(f"≤ {t:g} % both [s]" for t in thresholds) + \
        " | error at TWR's 2nd playback (t) s / u % | final (t) s / u % | best s / u % | limiting terms |"
    lines = [head, "|---|---|" + "---:|" * len(thresholds) + "---|---|---|---|"]
    for c in cases:
        for r in c["method_table"]:
            cells = []
            for t in thresholds:
                v = r[f"t_{t:g}"]
                cells.append("not reached" if v is None else f"{v:g}" + ("" if r[f"holds_{t:g}"] else " (not held)"))
            lim = []
            if "floor_pct" in r:
                lim.append(f"floor {_pair(r['floor_pct'])}" + (f" → {_pair(r['floor_end_pct'])} at the end" if "floor_end_pct" in r else ""))
            if "bound_final_pct" in r:
                lim.append(f"any drive ≥ {_pair(r['bound_final_pct'])} at its end" +
                           (f", > 1 % from {r['bound_over_1_s']:g} s" if r["bound_over_1_s"] is not None else ""))
            if "models_floor_pct" in r:
                lim.append(f"floor on the models {_pair(r['models_floor_pct'])}")
            if "model_validation_pct" in r:
                lim.append(f"models {_fmt(r['model_validation_pct'][0], '.3f')} / {_fmt(r['model_validation_pct'][1], '.3f')} %")
            if "model_error_control_pct" in r:
                lim.append(f"models under the control drive {_pair(r['model_error_control_pct'])} %")
            if "last_change_pct" in r:
                lim.append(f"converged: last playback {_fmt(r['last_change_pct'][0], '+.2f')} / {_fmt(r['last_change_pct'][1], '+.2f')} %")
            if "models_bound_pct" in r:
                lim.append(f"any drive through the models ≥ {_pair(r['models_bound_pct'])} %")
            if "sensor_noise_pct" in r:
                lim.append(f"sensor noise {_pair(r['sensor_noise_pct'])} %")
            if "tracking" in r:
                tr = r["tracking"]
                cg = "" if not tr.get("iterations_max") else \
                    f", ≤ {tr['iterations_max']} CG steps{'' if tr.get('all_converged', True) else ', not all converged'}"
                txt = (f"tracking: {tr['applied']} Wiener re-solves applied (≤ {_fmt(tr['compute_s_max'], '.1f')} s compute each{cg}, "
                       f"charged {tr['latency_s']:g} s)")
                if "models_misalignment_db" in tr:
                    mis = tr["models_misalignment_db"]
                    txt += (f", models vs the final plant {_fmt(mis[0][0], '.0f')} / {_fmt(mis[0][1], '.0f')} → "
                            f"{_fmt(mis[1][0], '.0f')} / {_fmt(mis[1][1], '.0f')} dB")
                lim.append(txt)
            lim = "; ".join(lim)
            lines.append(f"| {c.get('scenario', c['name'])} | {r['method']} | " + " | ".join(cells) +
                         f" | {_pair(r['at_equal_pct'])} ({r['t_equal_s']:g} s) | {_pair(r['final_pct'])} ({_fmt(r['final_t_s'], 'g')} s) | {_pair(r['best_pct'])} | {lim} |")
    return lines


def _fmt(v, spec=".2f"):
    if v is None:
        return "—"
    if isinstance(v, float) and not math.isfinite(v):
        return "diverged"
    return format(v, spec)


def markdown(result: dict) -> str:
    lines = [f"# qcar compare: {result['name']}", ""]
    if result["description"]:
        lines += [result["description"], ""]
    full = [c for c in result["cases"] if c.get("kind") == "full_car"]
    if full:  # the four-post full car's cases: their own sections (a quarter-car file's text stays as it was)
        from qcar_jax.studies import compare_full_car

        lines += [f"Rig: full_car (four-post, 7-DOF), {result['plant']['method']} at {result['fs']:g} Hz, no input delay. "
                  "RMS error % = RMS(e)/RMS(desired)·100 per channel; rig time = identification + TWR: n × playback (+ overhead) "
                  "| FxLMS: validation segment + adaptation time." +
                  (" **--quick: smoke-test sizes, numbers not meaningful.**" if result["quick"] else ""), ""]
        for c in full:
            lines += compare_full_car.markdown_case(c)
        quarter = [c for c in result["cases"] if c.get("kind") != "full_car"]
        if not quarter:
            return "\n".join(lines)
        result = {**result, "cases": quarter}
    lines += [f"Rig: {result['plant']['preset']} quarter car, {result['plant']['method']} at {result['fs']:g} Hz. "
              "RMS error % = RMS(e)/RMS(desired)·100 per path [sprung / unsprung]; rig time = identification + "
              "TWR: n × playback (+ overhead) | FxLMS: validation segment + adaptation time. FxLMS windows: "
              f"{result['window_s']:g} s." + (" **--quick: smoke-test sizes, numbers not meaningful.**" if result["quick"] else ""), ""]
    lines += ["## Per method: rig time to reach an error on both paths, error at equal rig time", "",
              "Rig time from the start of identification (new recording: from the start of recording B; its preparation on A "
              "— identification + validation + the same A budget for every method — not counted). TWR points = playbacks (whole "
              "record); FxLMS = its windows. *not held*: a later point is above it again. Limiting terms (FxLMS): the Wiener floor "
              "of its N, Δ on the true plant at the start of control (drifting: and at its end), and the LMS models' validation error. "
              "Drifting rig: *any drive* is the single-input bound on the plant of that time (per FFT bin the least-squares drive, "
              "non-causal, of any length; FxLMS' path weights) — what no method, TWR included, can beat: a drift of c_s, k_s or m_s "
              "changes the ratio of the sprung to the unsprung response, so one actuator can no longer reproduce both paths of a record "
              "made on the undrifted car. *tracking*: models re-identified on line from the drive and the response, the Wiener "
              "controller re-computed from them and applied after the latency charged (compute time on this machine shown). "
              "Rig-like plant: *sensor noise* = what its sensors read at rest, in % of the desired (every method's measured error "
              "contains it); *floor on the models* = the Wiener floor of the N, Δ through the identified models (the rig-like plant "
              "has no impulse response); *models under the control drive* = RMS(y − P̂∗u) over the last pass (what the linear models "
              "do not explain: nonlinearity and noise); *any drive through the models* = the single-input bound on the identified "
              "models (the record was made on the linear car); TWR *converged*: the change of its last playback.", ""]
    lines += method_table_markdown(result["cases"], TABLE_THRESHOLDS) + [""]
    for c in result["cases"]:
        s = c["summary"]
        lines += [f"## {c['title']} (`{c['name']}`)", "",
                  f"Desired record {c['record_s']:g} s, RMS [{c['desired_rms'][0]:.4g}, {c['desired_rms'][1]:.4g}] G; "
                  f"identification {c['id_s']:g} s (shared; FxLMS also spends {c['validation_s']:g} s validating its models). "
                  f"LMS models held fixed on the validation segment: "
                  f"{_fmt(float(c['fxlms']['models_validation_rms_error_pct'][0]))} / {_fmt(float(c['fxlms']['models_validation_rms_error_pct'][1]))} % "
                  f"(running a-priori error over the last 10 s of ID: "
                  f"{_fmt(float(c['fxlms']['models_running_rms_error_pct_last_10s'][0]))} / {_fmt(float(c['fxlms']['models_running_rms_error_pct_last_10s'][1]))} %); "
                  f"H1 mean coherence in band: {_fmt(float(c['twr'][0]['coherence_band_mean'][0]), '.3f')} / {_fmt(float(c['twr'][0]['coherence_band_mean'][1]), '.3f')}.", "",
                  *_rig_plant_lines(c),
                  "| method | rig time [s] | RMS error % sprung | unsprung | dB reduction sprung | unsprung | diverged |",
                  "|---|---:|---:|---:|---:|---:|---|"]
        for v in c["twr"]:
            p, d = v["rms_error_pct"][-1], v["db_reduction"][-1]
            lines.append(f"| {v['label']} | {v['rig_time_s'][-1]:g} | {_fmt(float(p[0]))} | {_fmt(float(p[1]))} | {_fmt(float(d[0]), '.1f')} | {_fmt(float(d[1]), '.1f')} | {'yes' if v['diverged'] else 'no'} |")
        for v in c["fxlms"]["variants"]:
            p, d = v["pass_rms_error_pct"][-1], v["pass_db_reduction"][-1]
            lines.append(f"| {v['label']} | {v['pass_rig_time_s'][-1]:g} | {_fmt(float(p[0]))} | {_fmt(float(p[1]))} | {_fmt(float(d[0]), '.1f')} | {_fmt(float(d[1]), '.1f')} | {'yes' if v['diverged'] else 'no'} |")
        lines += ["", f"Best TWR: {s['best_twr']}; best FxLMS: {s['best_fxlms']}. Per playback / pass (same rig-time span):", "",
                  "| n | rig time [s] | TWR sprung % | TWR unsprung % | FxLMS sprung % | FxLMS unsprung % |", "|---:|---:|---:|---:|---:|---:|"]
        for r in s["per_pass"]:
            lines.append(f"| {r['n']} | {r['twr_rig_time_s']:g} | {_fmt(r['twr_pct_sprung'])} | {_fmt(r['twr_pct_unsprung'])} | {_fmt(r['fxlms_pct_sprung'])} | {_fmt(r['fxlms_pct_unsprung'])} |")
        b = s["at_budget"]
        lines += ["", f"Same rig-time budget ({b['rig_time_s']:g} s): sprung TWR {_fmt(b['twr_pct_sprung'])} % vs FxLMS "
                  f"{_fmt(b['fxlms_pct_sprung'])} % → **{b['winner_sprung']}**; unsprung TWR {_fmt(b['twr_pct_unsprung'])} % vs FxLMS "
                  f"{_fmt(b['fxlms_pct_unsprung'])} % → **{b['winner_unsprung']}** (FxLMS: its last {result['window_s']:g} s window).", ""]
        lines += ["Rig time to reach an RMS error (TWR: end of the first playback at or below it; FxLMS: end of the first window):", "",
                  "| error ≤ | TWR sprung [s] | FxLMS sprung [s] | winner | TWR unsprung [s] | FxLMS unsprung [s] | winner |", "|---:|---:|---:|---|---:|---:|---|"]
        for r in s["thresholds"]:
            lines.append(f"| {r['threshold_pct']:g} % | {_fmt(r['twr_s_sprung'], 'g')} | {_fmt(r['fxlms_s_sprung'], 'g')} | {r['winner_sprung']} | "
                         f"{_fmt(r['twr_s_unsprung'], 'g')} | {_fmt(r['fxlms_s_unsprung'], 'g')} | {r['winner_unsprung']} |")
        lines.append("")
    return "\n".join(lines)


def _rig_plant_lines(c: dict) -> list[str]:
    """A case's rig-like plant in words (none: [])."""
    rp = c.get("rig_plant")
    if rp is None:
        return []
    from qcar_jax.common.effects_numpy import FLAG_DEFAULTS

    eff = rp.get("effects") or {}
    on = [k if isinstance(eff[k], bool) else f"{k} {eff[k]}" for k in FLAG_DEFAULTS if eff.get(k)]
    src = f"the twin {rp['twin']}" if rp.get("twin") else f"preset {eff.get('preset', 'ideal')}"
    noise = c["fxlms"].get("sensor_noise_floor_pct")
    return [(f"Rig-like plant ({src}; qcar_jax.sim.effects, RK4): {', '.join(on) or 'every effect off'}; input delay "
             f"{rp.get('input_delay_samples', 0)} samples. Sensors at rest read {_pair(noise)} % of the desired (RMS): "
             "no measured error goes below it."), ""]


def figure(result: dict):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    n = len(result["cases"])
    fig, axes = plt.subplots(n, 2, figsize=(12, 3.6 * n), squeeze=False)
    for i, c in enumerate(result["cases"]):
        if c.get("kind") == "full_car":
            from qcar_jax.studies import compare_full_car

            compare_full_car.figure_row(axes[i], c, result["window_s"], i == n - 1)
            continue
        for j, p in enumerate(PATHS):
            ax = axes[i, j]
            for k, v in enumerate(c["fxlms"]["variants"]):
                y = np.asarray(v["window_rms_error_pct"])[:, j] if len(v["window_rig_time_s"]) else []
                ax.plot(v["window_rig_time_s"], y, "-", color=f"C{k}", lw=1.2, label=v["label"])
            for k, v in enumerate(c["twr"]):
                ax.plot(v["rig_time_s"], np.asarray(v["rms_error_pct"])[:, j], "o--", color=f"C{k + len(c['fxlms']['variants'])}", ms=5, label=v["label"])
            ax.axvline(c["id_s"], color="0.5", lw=0.8, ls=":")
            ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
            ax.set_title(f"{c['title']} — {p}", fontsize=10)
            ax.set_ylabel("RMS error [%]")
            if i == n - 1:
                ax.set_xlabel("rig time used [s] (identification + playbacks / adaptation)")
            if j == 1:
                ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"qcar compare {result['name']}: replication error vs rig time (TWR points = playbacks; FxLMS lines = {result['window_s']:g} s windows)", fontsize=11)
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------- command


def run_comparison(cfg: CompareSpec, *, quick: bool = False, log=print) -> dict:
    """Run every case of a validated comparison; returns the result dict (numpy arrays inside;
    ``compare.json`` once :func:`_jsonable`)."""
    import time

    import jax
    import numpy as np

    from qcar_jax import plant, signals, twr

    if quick:
        cfg = apply_quick(cfg)
    fs = cfg.fs
    params = plant.QuarterCarParams.thesis()
    cont = plant.continuous_ss(params)
    rig = plant.discretize(cont, fs, cfg.plant.method)
    quick_limit_s = cfg.quick.desired_duration_s if quick else None
    out_cases = []
    for c in cfg.cases:
        if isinstance(c, FullCarCase):  # the four-post full car: its own runner (multi-channel TWR and FxLMS)
            from qcar_jax.studies import compare_full_car

            out_cases.append(compare_full_car.run_case(c, fs, cfg.plant.method, cfg.window_s, log=log))
            continue
        t0 = time.time()
        params_c, cont_c, rig_c, effects_c = params, cont, rig, None
        if c.rig_plant is not None:  # the rig-like plant: its quarter car (a twin's own) and effects
            from qcar_jax.sim.effects import rig_of_plant

            params_c, effects_c = rig_of_plant(c.rig_plant)
            cont_c = plant.continuous_ss(params_c)
            rig_c = plant.discretize(cont_c, fs, effects_c.method)
        d = desired_response(c.desired, join_key(c.key, "desired"), rig_c, cont_c, fs, quick_limit_s)
        idc = c.identification
        n_id = int(round(idc.duration_s * fs))
        sos = signals.cascade_sos(idc.excitation.filter_dicts(), fs)
        nz = np.broadcast_to(np.asarray(idc.noise_rms, float), (2,))
        nperseg0 = c.twr[0].config.nperseg
        if n_id < max(v.config.nperseg for v in c.twr):
            raise ValueError(f"{c.key}.identification.duration_s: gives {n_id} samples, fewer than a TWR nperseg")
        # the shared identification record: exactly the one twr_sweep draws from the same seed
        _, x_id, y_id = twr.identify_frf(jax.random.PRNGKey(idc.seed), rig_c, n_id, sos, idc.excitation.rms, nperseg0, noise_rms=nz)
        x_id, y_id = np.asarray(x_id, float), np.asarray(y_id, float)
        # the validation segment: fresh excitation of the same shaping, another key
        n_v = max(1, int(round(idc.validation_s * fs)))
        _, x_v, y_v = twr.identify_frf(jax.random.fold_in(jax.random.PRNGKey(idc.seed), 1), rig_c, n_v, sos,
                                       idc.excitation.rms, min(nperseg0, n_v), noise_rms=nz)
        log(f"[{c.name}] desired {d.shape[0] / fs:g} s, identification {n_id / fs:g} s")
        if c.needs_scenarios:
            from qcar_jax.studies import scenarios

            if effects_c is not None:  # the sensor noise: a function of rig time, from the identification's seed
                rig_s = scenarios.EffectsRig(params_c, effects_c, fs, jax.random.fold_in(jax.random.PRNGKey(idc.seed), STREAM_RIG_NOISE),
                                             drift=c.drift)
            else:
                rig_s = scenarios.Rig(params, fs, cfg.plant.method, drift=c.drift)
            x_v, y_v = np.asarray(x_v, float), np.asarray(y_v, float)
            if c.drift is not None or effects_c is not None:
                # the same excitation (and identification noise) on the rig of its time / the rig-like plant
                y_id = np.asarray(rig_s.simulate(x_id, 0.0), float) + (y_id - np.asarray(plant.simulate(rig_c, jax.numpy.asarray(x_id)), float))
                y_v = np.asarray(rig_s.simulate(x_v, n_id / fs), float) + (y_v - np.asarray(plant.simulate(rig_c, jax.numpy.asarray(x_v)), float))
            d_b = None
            if c.new_recording is not None:
                d_b = desired_response(c.new_recording.desired, join_key(join_key(c.key, "new_recording"), "desired"), rig_c, cont_c, fs,
                                       quick_limit_s)
            tw, fx = run_scenario_case(c, rig_s, x_id, y_id, (x_v, y_v), d, d_b, fs, cfg.window_s)
            if d_b is not None:
                d = d_b
            log(f"[{c.name}] scenario done ({time.time() - t0:.1f} s)")
        else:
            tw = run_twr(c, rig, d)
            log(f"[{c.name}] TWR done ({time.time() - t0:.1f} s)")
            fx = run_fxlms(c, rig, d, x_id, y_id, fs, cfg.window_s, (np.asarray(x_v, float), np.asarray(y_v, float)))
            log(f"[{c.name}] FxLMS done ({time.time() - t0:.1f} s)")
        co = {"name": c.name, "title": c.title, "record_s": d.shape[0] / fs, "id_s": n_id / fs, "validation_s": n_v / fs,
              "desired_rms": np.sqrt(np.mean(d**2, axis=0)), "twr": tw, "fxlms": fx, "compute_s": time.time() - t0,
              "scenario": scenario_label(c),
              "rig_plant": None if c.rig_plant is None else dataclasses.asdict(c.rig_plant),
              "time_origin": "start of recording B" if c.new_recording is not None else "start of identification",
              "drift": c.drift}
        co["summary"] = summarise(co, cfg.thresholds_pct)
        co["method_table"] = method_table(co, TABLE_THRESHOLDS)
        out_cases.append(co)
    return {"schema": SCHEMA, "name": cfg.name, "description": cfg.description, "fs": fs, "plant": cfg.plant.to_dict(),
            "window_s": cfg.window_s, "quick": quick, "cases": out_cases}


def scenario_label(case: CompareCase) -> str:
    """The table's scenario: ``new recording``, ``drifting rig (...)``, ``rig-like plant`` (with the
    twin's file name: ``rig-like plant (twin twin.yaml)``), else ``same recording``."""
    if case.new_recording is not None:
        return "new recording" + (" on the rig-like plant" if case.rig_plant is not None else "")
    if case.drift is not None:
        return drift_label(case.drift) + (" on the rig-like plant" if case.rig_plant is not None else "")
    if case.rig_plant is not None:
        return "rig-like plant" + (f" (twin {os.path.basename(case.rig_plant.twin)})" if case.rig_plant.twin else "")
    return "same recording"


def drift_label(drift) -> str:
    """``drifting rig (c_s −30 %, k_u −10 % / 600 s)``."""
    parts = ", ".join(f"{k} {'−' if r < 0 else '+'}{abs(r) * 100:g} %" for k, r in drift["rel"].items())
    return f"drifting rig ({parts} / {drift['duration_s']:g} s)"


def _jsonable(obj):
    """compare.json's content: the result without its large arrays, in strict JSON."""
    from qcar_jax.common.io import strict_json

    def drop_arrays(o):
        if dataclasses.is_dataclass(o) and hasattr(o, "to_dict"):  # settings echoed (TwrSettings, FxlmsVariant)
            return drop_arrays(o.to_dict())
        if isinstance(o, dict):
            return {k: drop_arrays(v) for k, v in o.items() if k not in ("final_drive", "final_weights", "frf")}
        if isinstance(o, (list, tuple)):
            return [drop_arrays(v) for v in o]
        return o

    return strict_json(drop_arrays(obj))


OUTPUT_FILES = ("compare.json", "compare.md", "compare.png")


def default_out_dir(cfg: CompareSpec, quick: bool = False) -> str:
    """Where a comparison writes when no folder is named: ``runs/compare-<name>[-quick]``."""
    return os.path.join("runs", "compare-" + cfg.name + ("-quick" if quick else ""))


def write_outputs(out_dir: str, result: dict) -> str:
    """Write :data:`OUTPUT_FILES` of a :func:`run_comparison` result into ``out_dir`` (made if
    missing), each atomically; returns ``compare.md``'s text."""
    from qcar_jax.common.io import atomic_path, write_json_atomic, write_text_atomic

    md = markdown(result)
    fig = figure(result)
    os.makedirs(out_dir, exist_ok=True)
    write_json_atomic(os.path.join(out_dir, "compare.json"), _jsonable(result))
    write_text_atomic(os.path.join(out_dir, "compare.md"), md)
    with atomic_path(os.path.join(out_dir, "compare.png")) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    return md
