"""The simulated rig's plant settings (no JAX): a sweep's (and ``qcar tune``'s) ``plant:`` section.

:class:`PlantSpec` is the frozen value; :data:`PLANT` the section's validator (the sweep's
``plant:``, ``qcar rig --plant FILE``, and the ``plant`` of a twin file all go through it);
:func:`qcar_jax.sweep.signals_np.plant_params` / ``rig_matrices`` turn it into the quarter-car
parameters and the rig's discrete model (the one place that does).

``plant: {twin: twin.yaml}`` takes the plant from a digital twin written by ``qcar fit-rig``
(schema ``qcar-twin/1``; its ``plant`` mapping is validated by :data:`PLANT` as if written in
place); the path is resolved like the sweep's other files (relative to the sweep file's
folder). Keys given beside ``twin`` override the twin's (``effects`` fields are merged onto
the twin's effects), so a grid axis such as ``plant.effects.friction_n`` works on a twin.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Mapping

from qcar_jax.common.io import did_you_mean, short_repr
from qcar_jax.spec import full_car as _full_car_spec
from qcar_jax.spec.drift import drift_setting
from qcar_jax.spec.limits import MAX_TAPS
from qcar_jax.spec.schema import Ctx, Custom, Number, Section, SpecError, Str, join_key

__all__ = ["EFFECT_PRESETS", "MAX_TWIN_VARIANTS", "PARAMETERS", "PLANT", "TWIN_SCHEMA", "VARIANTS", "PlantSpec", "PlantVariants",
           "load_plant_file", "load_twin_plant", "twin_variants"]

TWIN_SCHEMA = "qcar-twin/1"  # the file qcar fit-rig writes
SweepError = SpecError

PARAMETERS = ("m_s", "m_u", "k_s", "k_u", "c_s")  # the quarter car's physical parameters (SI)
FULL_CAR_PARAMETERS = _full_car_spec.PARAMETERS  # the full car's (preset: full_car; m_s shared), SI
MAX_TWIN_VARIANTS = 1000  # plant.variants.from_twin at most


@dataclasses.dataclass(frozen=True)
class PlantVariants:
    """``plant.variants: {from_twin: N, seed: S}`` (with ``plant.twin``): ``from_twin`` plants
    drawn from the twin's uncertainty (:func:`twin_variants`; ``seed`` seeds the draw) for a
    sweep's ``aggregate: robust``; the sweep runs every configuration on the twin itself (the
    nominal variant, first) and on each drawn plant."""

    from_twin: int
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class PlantSpec:
    """The linear quarter car the sweep simulates, and its rig effects.

    Attributes:
      preset: ``"thesis"`` (the thesis rig's parameters, overridden by those given), ``"full_car"``
        (the 7-DOF full car of :func:`qcar_jax.common.plant_numpy.full_car_params`, overridden by
        the :data:`FULL_CAR_PARAMETERS` given; :meth:`full_car_parameters`), or None (then every
        quarter-car parameter is given).
      m_s, m_u: sprung / unsprung mass [kg]; k_s, k_u: suspension / tyre stiffness [N/m];
        c_s: damping [N s/m] — each None: the preset's.
      zeta: damping ratio ``c_s / (2 √(k_s m_s))`` instead of ``c_s`` (or None).
      method: discretisation of the rig model, ``"tustin"`` | ``"zoh"``.
      input_delay_samples: pure delay before the plant [samples] (``qcar rig`` reads the
        sensors, then writes the command: the plant acts one sample late).
      effects: the rig-like plant's effects (every :class:`qcar_jax.sim.effects.RigEffects`
        field resolved, with its ``preset``), or None: the linear plant.
      twin: the digital-twin file (``qcar fit-rig``) the other fields were read from (an
        absolute path), or None.
      variants: plants drawn from the twin's uncertainty (:class:`PlantVariants`), or None.
      drift: ``plant.drift`` (:mod:`qcar_jax.spec.drift`, key form ``{c_s: -0.3, ...,
        duration_s, segment_s}``): the parameters drift linearly over rig time from the start of
        identification (:class:`qcar_jax.sim.drift.DriftingRig`), or None: a constant plant.
      i_pitch … k_roll_rear: the full car's parameters (:data:`FULL_CAR_PARAMETERS` but m_s),
        each None: the ``full_car`` preset's.
    """

    preset: str | None = "thesis"
    m_s: float | None = None
    m_u: float | None = None
    k_s: float | None = None
    k_u: float | None = None
    c_s: float | None = None
    zeta: float | None = None
    method: str = "tustin"
    input_delay_samples: int = 1
    effects: Mapping | None = None
    twin: str | None = None
    variants: PlantVariants | None = None
    drift: Mapping | None = None
    i_pitch: float | None = None
    i_roll: float | None = None
    a: float | None = None
    b: float | None = None
    track_front: float | None = None
    track_rear: float | None = None
    m_u_front: float | None = None
    m_u_rear: float | None = None
    k_s_front: float | None = None
    k_s_rear: float | None = None
    c_s_front: float | None = None
    c_s_rear: float | None = None
    k_u_front: float | None = None
    k_u_rear: float | None = None
    k_roll_front: float | None = None
    k_roll_rear: float | None = None

    @classmethod
    def from_mapping(cls, spec: Mapping) -> PlantSpec:
        """From a validated ``plant`` section (``effects`` absent: the linear plant)."""
        vals = {f.name: spec.get(f.name, f.default) for f in dataclasses.fields(cls)}
        if isinstance(vals["variants"], Mapping):
            vals["variants"] = PlantVariants(**vals["variants"])
        return cls(**vals)

    def physical_parameters(self) -> dict[str, float]:
        """m_s, m_u, k_s, k_u, c_s [SI] (python floats): the preset's, overridden by those given
        (``zeta`` → ``c_s = 2 ζ √(k_s m_s)``)."""
        from qcar_jax.common.plant_numpy import thesis_params

        if self.is_full_car:
            raise SweepError("plant.preset", "full_car has no quarter-car parameters: this command runs the quarter car "
                             "(preset thesis); the full car runs in qcar sweep")
        vals = thesis_params() if self.preset == "thesis" else {}
        vals = {k: float(v) for k, v in vals.items() if k in PARAMETERS} | self.overrides()
        if self.zeta is not None:
            vals["c_s"] = 2.0 * float(self.zeta) * (vals["k_s"] * vals["m_s"]) ** 0.5
        return vals

    def overrides(self) -> dict[str, float]:
        """The physical parameters given (SI), ``zeta`` not resolved."""
        return {k: float(getattr(self, k)) for k in PARAMETERS if getattr(self, k) is not None}

    @property
    def is_full_car(self) -> bool:
        return self.preset == _full_car_spec.PRESET

    def full_car_parameters(self) -> dict[str, float]:
        """The full car's :data:`FULL_CAR_PARAMETERS` [SI] (python floats): the ``full_car``
        preset's, overridden by those given."""
        from qcar_jax.common.plant_numpy import full_car_params

        return full_car_params() | {k: float(getattr(self, k)) for k in FULL_CAR_PARAMETERS if getattr(self, k) is not None}


# --------------------------------------------------------------------------- the plant: section

def _plant_check(out, raw, path, ctx):
    full_only = [k for k in FULL_CAR_PARAMETERS if k != "m_s"]
    if out["preset"] == _full_car_spec.PRESET:
        for k in ("twin", "variants", "effects", "drift"):  # (check_sweep names them; a plant file refuses them here)
            if out.get(k) is not None:
                raise SweepError(join_key(path, k), f"{_full_car_spec.QUARTER_CAR_ONLY['plant.' + k]} (plant.preset: full_car)")
        for k in _full_car_spec.QUARTER_CAR_PARAMETERS:
            if out.get(k) is not None:
                raise SweepError(join_key(path, k), f"is a quarter-car parameter; the full car's are "
                                                    f"{', '.join(FULL_CAR_PARAMETERS)} (plant.preset: full_car)")
        for k in ("twin", "variants", "effects", "drift"):
            out.pop(k, None)
        return
    given = [k for k in full_only if out.get(k) is not None]
    if given:
        raise SweepError(join_key(path, given[0]), "is a full-car parameter: give it with plant.preset: full_car")
    for k in full_only:
        out.pop(k, None)  # the quarter car's plant mapping is exactly the one written
    if out.get("variants") is None:
        out.pop("variants", None)  # no variants: the plant mapping is exactly the one written
    elif out.get("twin") is None:
        raise SweepError(join_key(path, "variants"), "needs plant.twin: the variants are drawn from a twin's uncertainty "
                         "(plant: {twin: twin.yaml, variants: {from_twin: N}})")
    else:
        twin = load_twin_plant(out["twin"], path)
        given = [k for k in raw if k not in ("twin", "variants", "effects", "method", "input_delay_samples")
                 and out.get(k) != twin.get(k)]  # (a normalised plant re-validated repeats the twin's own values)
        if given:
            raise SweepError(join_key(path, given[0]), "cannot be given with plant.variants: the variants draw the quarter car "
                             "around the twin's own values (effects fields beside twin are held at the value given)")
    if out.get("twin") is not None:
        _twin_with_overrides(out, raw, path, ctx)
        return
    out.pop("twin", None)  # no twin: the plant mapping is exactly the one written
    if out["preset"] is None:
        missing = [k for k in ("m_s", "m_u", "k_s", "k_u") if out[k] is None]
        if out["c_s"] is None and out["zeta"] is None:
            missing.append("c_s (or zeta)")
        if missing:
            raise SweepError(join_key(path, missing[0].split()[0]), f"missing: with preset: null give all of m_s, m_u, k_s, k_u and c_s or zeta (missing {missing})")
    if out["c_s"] is not None and out["zeta"] is not None:
        raise SweepError(join_key(path, "zeta"), "give c_s or zeta, not both")
    if out.get("effects", 0) is None:
        del out["effects"]  # no effects section: the plant mapping is exactly the linear one's
    if out.get("drift", 0) is None:
        del out["drift"]  # no drift: the plant mapping is exactly the constant plant's (results unchanged)


EFFECT_PRESETS = {"ideal": "ideal", "rig-like": "rig_like", "rig_like": "rig_like"}


def _effects(value, path, ctx):
    """``plant.effects``: ``{preset: ideal | rig-like, <RigEffects field>: value, ...}`` (or a
    preset name) -> every field resolved (``qcar_jax.common.effects_numpy.resolve_effects``)."""
    if value is None:
        return None
    from qcar_jax.common import effects_numpy

    if isinstance(value, str):
        value = {"preset": value}
    if not isinstance(value, Mapping):
        raise SweepError(path, f"must be a preset name {list(EFFECT_PRESETS)} or a mapping {{preset, <field>: value}}, got {short_repr(value)}")
    spec = dict(value)
    preset = spec.get("preset", "ideal")
    if preset not in EFFECT_PRESETS:
        raise SweepError(join_key(path, "preset"), f"must be one of {list(EFFECT_PRESETS)}, got {short_repr(preset)}{did_you_mean(preset, EFFECT_PRESETS)}")
    spec["preset"] = EFFECT_PRESETS[preset]
    fields = effects_numpy.FIELDS
    for k in spec:
        if k != "preset" and k not in fields:
            raise SweepError(join_key(path, k), f"unknown key{did_you_mean(k, fields)}; allowed: preset, {', '.join(fields)}")
    for k, v in spec.items():  # YAML 1.1 reads 1e-3 as a string
        if isinstance(v, str) and k in effects_numpy.VALUE_DEFAULTS:
            try:
                spec[k] = float(v)
            except ValueError:
                raise SweepError(join_key(path, k), f"must be a number, got the string {short_repr(v)}") from None
    try:
        out = effects_numpy.resolve_effects(spec)
    except (ValueError, TypeError) as exc:
        msg = str(exc)
        m = re.match(r"effects\.([A-Za-z_]+)", msg)
        where = join_key(path, m.group(1)) if m and m.group(1) in fields else path
        raise SweepError(where, msg) from None
    return {"preset": spec["preset"], **out}





def _twin_path(value, path, ctx):
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise SweepError(path, f"must be the path of a twin file (qcar fit-rig --out), got {short_repr(value)}")
    return os.path.abspath(value if os.path.isabs(value) else os.path.join(ctx.base_dir, value))


def _twin_with_overrides(out, raw, path, ctx) -> None:
    """``plant: {twin: FILE, <key>: value, ...}``: the twin's plant, with the keys given beside
    ``twin`` overriding it (``effects`` fields merged onto the twin's effects). A grid axis over
    ``plant.effects.<field>`` on a twin is such an override."""
    twin = load_twin_plant(out["twin"], path)
    given = {k: out[k] for k in raw if k != "twin" and k in out}
    if "effects" in raw and raw["effects"] is not None and twin.get("effects") is not None:
        extra = raw["effects"]
        extra = {"preset": extra} if isinstance(extra, str) else dict(extra)
        base = dict(twin["effects"])
        if "preset" in extra and extra["preset"] != base.get("preset"):
            base = {}  # a preset named beside the twin starts the effects afresh
        given["effects"] = _effects({**base, **extra}, join_key(path, "effects"), ctx)
    if "zeta" in given and "c_s" not in given:
        given["c_s"] = None
    if "c_s" in given and "zeta" not in given:
        given["zeta"] = None
    merged = {**twin, **given}
    if merged.get("c_s") is not None and merged.get("zeta") is not None:
        raise SweepError(join_key(path, "zeta"), "give c_s or zeta, not both")
    if merged.get("effects", 0) is None:
        del merged["effects"]
    out.clear()
    out.update(merged)


def _read_yaml(file: str, where: str, what: str):
    """The YAML document in ``file`` (bounded, duplicate keys refused); errors name ``where``."""
    from qcar_jax.common.io import load_yaml_bounded, read_text_bounded

    if not os.path.isfile(file):
        raise SpecError(where, f"no such {what} {file}")
    try:
        return load_yaml_bounded(read_text_bounded(file, what=what), file)
    except (ValueError, OSError) as exc:
        raise SpecError(where, str(exc)) from None


def load_plant_file(file: str, label: str = "--plant") -> PlantSpec:
    """A plant file: a YAML mapping in the sweep's ``plant:`` schema (at the top level or under
    ``plant:``; a twin file from ``qcar fit-rig`` too). Errors name ``label`` and the file."""
    doc = _read_yaml(file, label, "plant file")
    if isinstance(doc, Mapping) and doc.get("schema") == TWIN_SCHEMA:
        doc = {"twin": os.path.abspath(file)}
    elif isinstance(doc, Mapping) and isinstance(doc.get("plant"), Mapping) and len(doc) == 1:
        doc = doc["plant"]
    if not isinstance(doc, Mapping):
        raise SpecError(label, f"{file}: must hold a mapping in the sweep's plant: schema (m_s, ..., effects)")
    try:
        spec = PlantSpec.from_mapping(PLANT(doc, "plant", Ctx(base_dir=os.path.dirname(os.path.abspath(file)))))
    except SpecError as exc:
        raise SpecError(label, f"{file}: {exc}") from None
    if spec.variants is not None:
        raise SpecError(label, f"{file}: plant.variants: draws plants for a sweep's aggregate: robust; a plant file is one plant (remove it)")
    if spec.drift is not None:
        raise SpecError(label, f"{file}: plant.drift: a plant file is a constant rig (drift is a sweep's scenario); remove it")
    return spec


def load_twin_plant(file: str, path: str = "plant") -> dict:
    """The validated ``plant`` mapping of a twin file (schema ``qcar-twin/1``), ``twin`` set to
    the file. Errors name ``<path>.twin`` and the file."""
    where = join_key(path, "twin")
    doc = _read_yaml(file, where, "twin file")
    if not isinstance(doc, Mapping) or doc.get("schema") != TWIN_SCHEMA:
        got = doc.get("schema") if isinstance(doc, Mapping) else type(doc).__name__
        raise SweepError(where, f"{file}: not a twin file (schema must be {TWIN_SCHEMA!r}, got {short_repr(got)}); write one with qcar fit-rig")
    plant = doc.get("plant")
    if not isinstance(plant, Mapping):
        raise SweepError(where, f"{file}: plant: must be a mapping (the sweep's plant: schema)")
    if "twin" in plant:
        raise SweepError(where, f"{file}: plant.twin: a twin file cannot point at another twin")
    if "drift" in plant:
        raise SweepError(where, f"{file}: plant.drift: a twin is a constant rig; give drift beside twin in the sweep's plant:")
    try:
        out = PLANT(plant, "plant", Ctx(base_dir=os.path.dirname(file)))
    except SpecError as exc:
        raise SweepError(where, f"{file}: {exc}") from None
    out["twin"] = file
    return out


def twin_variants(plant: Mapping, path: str = "plant") -> list[dict]:
    """The plants of ``plant.variants`` (``plant``: a validated ``plant`` section with ``twin``
    and ``variants``): the twin itself (the nominal variant, ``variants`` removed), then
    ``from_twin`` plants drawn from the twin's uncertainty by
    :func:`qcar_jax.common.twin.draw_variants` (the four ratios and the fitted effect values,
    Gaussian with the twin's std, clipped to the fit's bounds; what the fit fixed, the delay and
    the noise floor held; effects fields given beside ``twin`` held at the value given), each
    validated as a ``plant`` section. Errors name ``<path>.variants`` / ``<path>.twin``."""
    from qcar_jax.common.twin import draw_variants

    spec = plant["variants"]
    file = plant["twin"]
    doc = _read_yaml(file, join_key(path, "twin"), "twin file")
    twin_eff = (doc.get("plant") or {}).get("effects") or {}
    eff = plant.get("effects") or {}
    held = [k for k in eff if k in twin_eff and eff[k] != twin_eff[k]]  # given beside twin
    nominal = {k: v for k, v in plant.items() if k != "variants"}
    base = {**doc, "plant": {**doc["plant"], **{k: v for k, v in nominal.items() if k in ("method", "input_delay_samples")},
                             **({"effects": eff} if eff else {})}}
    try:
        drawn = draw_variants(base, spec["from_twin"], spec["seed"], held=held)
    except ValueError as exc:
        raise SweepError(join_key(path, "variants"), f"{file}: {exc}") from None
    out = [nominal]
    for i, v in enumerate(drawn):
        try:
            out.append(PLANT(v, path, Ctx(base_dir=os.path.dirname(file))))
        except SpecError as exc:
            raise SweepError(join_key(join_key(path, "variants"), "from_twin"), f"variant {i + 1} drawn from {file}: {exc}") from None
    return out


_PLANT = PlantSpec()  # (the defaults)
VARIANTS = Section({
    "from_twin": Number(integer=True, ge=1, le=MAX_TWIN_VARIANTS, sweepable=False),
    "seed": Number(PlantVariants.seed, integer=True, ge=0, le=2**63 - 1, sweepable=False),
}, nullable=True, sweepable=False)
PLANT = Section({
    "preset": Str(_PLANT.preset, choices=("thesis", _full_car_spec.PRESET), nullable=True, sweepable=False),
    "m_s": Number(None, gt=0, nullable=True, unit="kg"),
    "m_u": Number(None, gt=0, nullable=True, unit="kg"),
    "k_s": Number(None, gt=0, nullable=True, unit="N/m"),
    "k_u": Number(None, gt=0, nullable=True, unit="N/m"),
    "c_s": Number(None, ge=0, nullable=True, unit="N s/m"),
    "zeta": Number(None, ge=0, nullable=True),
    "method": Str(_PLANT.method, choices=("tustin", "zoh")),
    # qcar rig reads the sensors, then writes the command: on the rig the plant acts one sample late
    "input_delay_samples": Number(_PLANT.input_delay_samples, integer=True, ge=0, le=MAX_TAPS, unit="samples"),
    "effects": Custom(_effects, None),  # rig effects (docs/rig_effects.md); absent = the linear plant
    "twin": Custom(_twin_path, None, sweepable=False),  # a qcar fit-rig twin file: the whole plant from it
    "variants": VARIANTS,  # plants drawn from the twin's uncertainty (aggregate: robust)
    "drift": Custom(drift_setting, None, sweepable=False),  # relative linear drift over rig time (spec/drift.py)
    # the full car's parameters (preset: full_car; dropped from a quarter car's mapping)
    **{k: Number(None, ge=0 if k.startswith("k_roll") else None, gt=None if k.startswith("k_roll") else 0, nullable=True)
       for k in FULL_CAR_PARAMETERS if k != "m_s"},
}, check=_plant_check)

