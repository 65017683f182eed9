"""The full car in a sweep (``plant.preset: full_car``, issue #19): the settings beyond the
quarter car's, their validators and their typed values (no JAX).

A full-car sweep file uses the quarter car's sections (``plant``, ``id``, ``control``,
``twr``) with these differences (docs/sweeps.md, "Full car"):

* ``plant``: the full car's parameters (:data:`PARAMETERS`, SI: ``k_s_front``, ``m_u_rear``,
  ``k_roll_front`` …) override the preset's; the quarter car's (``m_u``, ``k_s``, ``k_u``,
  ``c_s``, ``zeta``) and the quarter-car-only options (:data:`QUARTER_CAR_ONLY`) are refused.
* ``id.mode``: ``simultaneous`` | ``sequential`` (:mod:`qcar_jax.common.excitation`);
  ``id.gap_s`` the sequential silence between actuators [s] (null: ``id.n_taps`` samples);
  ``id.mu_normalized``: one number, or one per input ``{fl, fr, rl, rr}``
  (μ_oi = μ_n,i / (L · P_i), :func:`qcar_jax.lms_multi.raw_steps`).
* ``control.desired``: ``{road: {iso8608_class | roughness_m3, speed_m_s, seed,
  left_right_coherence}}`` (:data:`ROAD_DESIRED`; the record is the control run, ``duration_s``
  long; ``seed`` null: the configuration's seed); the default is the four-post study's class-C
  road at 20 m/s. ``control.reference``: a channel selection or a mixing matrix
  (:mod:`qcar_jax.common.channels`, default ``unsprung``); ``control.error_channels``: a
  selection (default ``all``); ``control.mu_normalized``: one number — the largest μ_n, the
  channels' μ_n ∝ P_f,o / P̄_o (the study's rule,
  :func:`qcar_jax.studies.four_post_control.relative_error_steps`: every channel's *relative*
  error weighed alike) — or one per error channel ``{sprung_fl: x, …}`` (each as given).

The quarter car's keys ``id.mode``, ``id.gap_s`` and ``control.error_channels`` are dropped
from a quarter-car configuration when not given (so its normalised settings, and its results,
are those of before), and refused when given.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

from qcar_jax.common import channels
from qcar_jax.common.excitation import MODES
from qcar_jax.common.io import short_repr
from qcar_jax.common.plant_numpy import CORNERS, FULL_CAR_OUTPUTS, full_car_params
from qcar_jax.spec.schema import Ctx, Number, Section, SpecError, join_key
from qcar_jax.spec.signals import ROAD, Iso8608Road

__all__ = ["CORNERS", "DEFAULT_ROAD", "MODES", "OUTPUTS", "PARAMETERS", "PRESET", "QUARTER_CAR_ONLY", "QUARTER_CAR_PARAMETERS",
           "ROAD_DESIRED", "FullCarControl", "FullCarId", "check_sweep", "control_mu_normalized", "error_channels",
           "id_mu_normalized", "is_full_car", "reference", "road_of"]

PRESET = "full_car"
PARAMETERS = tuple(full_car_params())  # m_s, i_pitch, i_roll, a, b, track_front, ..., k_roll_rear (SI)
QUARTER_CAR_PARAMETERS = ("m_u", "k_s", "k_u", "c_s", "zeta")
OUTPUTS = FULL_CAR_OUTPUTS

# quarter-car-only options a full-car sweep refuses: setting path -> why (value not the default)
QUARTER_CAR_ONLY = {
    "plant.effects": "the rig-like plant (plant.effects) is the quarter car's only",
    "plant.drift": "a drifting plant (plant.drift) is the quarter car's only",
    "plant.twin": "a digital twin (plant.twin) is a quarter car",
    "plant.variants": "plant.variants draws quarter cars around a twin",
    "engine.kernel": "the block-exact kernel engine (engine.kernel: fast) is the quarter car's only; use auto or scan",
    "id.mu_schedule": "the multi-channel identification has a constant step (lms_multi); use constant",
    "id.validation_excitation": "the full car validates on a fresh realisation of id.excitation; remove it",
    "control.models": "a models file holds the quarter car's two paths; the full car identifies its 32 paths first",
    "control.power_normalization": "is the quarter car's; the full car's μ_n rule is control.mu_normalized's",
    "control.mu_ratio_sprung": "is the quarter car's; give control.mu_normalized per error channel instead",
    "control.mu_ratio_sprung_raw": "is the quarter car's; give control.mu_normalized per error channel instead",
    "new_recording": "is the quarter car's (stages control and twr) only so far",
}


def is_full_car(preset) -> bool:
    return preset == PRESET


# --------------------------------------------------------------------------- validators
def id_mu_normalized(value, path, ctx: Ctx):
    """``id.mu_normalized`` of the full car: a number > 0, or ``{fl, fr, rl, rr}`` (one per input)."""
    if isinstance(value, Mapping):
        return Section({c: Number(gt=0) for c in CORNERS})(value, path, ctx)
    return Number(gt=0)(value, path, ctx)


def control_mu_normalized(value, path, ctx: Ctx):
    """``control.mu_normalized`` of the full car: a number > 0 (the largest μ_n; the study's
    relative rule), or ``{<channel>: μ_n, ...}`` for the error channels (checked against
    ``control.error_channels`` by :func:`check_sweep`)."""
    if isinstance(value, Mapping):
        out = Section({c: Number(None, gt=0, nullable=True) for c in OUTPUTS})(value, path, ctx)
        return {c: v for c, v in out.items() if v is not None}
    return Number(gt=0)(value, path, ctx)


def _selection(value, path, what):
    if isinstance(value, str) or (isinstance(value, list) and all(isinstance(x, (str, int)) and not isinstance(x, bool)
                                                                  for x in value)):
        try:
            channels.select(value, OUTPUTS, what)
        except ValueError as exc:
            raise SpecError(path, str(exc).removeprefix(f"{what}: ")) from None
        return value
    raise SpecError(path, f"must be a channel group ('all', 'sprung', 'unsprung') or a list of channels {list(OUTPUTS)}, "
                          f"got {short_repr(value)}")


def error_channels(value, path, ctx: Ctx):
    """``control.error_channels``: a channel selection (:func:`qcar_jax.common.channels.select`), or null."""
    if value is None:
        return None
    return _selection(value, path, "error_channels")


def reference(value, path, ctx: Ctx):
    """``control.reference`` of the full car: a channel selection, or a mixing matrix
    ``(8, n_ref)`` (a list of 8 rows of numbers; reference r = desired @ mix[:, r])."""
    if isinstance(value, list) and value and all(isinstance(r, list) for r in value):
        rows = [[Number()(x, join_key(join_key(path, i), j), ctx) for j, x in enumerate(r)] for i, r in enumerate(value)]
        if len(rows) != len(OUTPUTS) or len({len(r) for r in rows}) != 1 or not rows[0]:
            raise SpecError(path, f"a mixing matrix must be {len(OUTPUTS)} rows (one per channel {list(OUTPUTS)}) of "
                                  f"n_ref >= 1 numbers each, got {short_repr(value)}")
        return rows
    return _selection(value, path, "reference")


_ROAD_FIELDS = {k: v for k, v in ROAD.fields.items() if k not in ("duration_s", "seed")}


def _check_road_desired(out, raw, path, ctx):
    if (out["iso8608_class"] is None) == (out["roughness_m3"] is None):
        which = "both" if out["iso8608_class"] is not None else "neither"
        raise SpecError(path, f"give exactly one of iso8608_class and roughness_m3 [m^3], got {which}")


ROAD_DESIRED = Section({
    **_ROAD_FIELDS,
    "seed": Number(None, integer=True, ge=0, nullable=True),  # null: the configuration's seed
}, check=_check_road_desired)
"""``control.desired.road`` of the full car: :data:`qcar_jax.spec.signals.ROAD`'s keys but
``duration_s`` (the control run's) and ``seed`` (null: the configuration's)."""

DEFAULT_ROAD = {"road": {"speed_m_s": 20.0, "iso8608_class": "C", "roughness_m3": None, "seed": None,
                         "left_right_coherence": 0.0}}
"""The full car's default ``control.desired``: the four-post study's class-C road at 20 m/s."""


def road_of(desired: Mapping, duration_s: float, seed: int) -> Iso8608Road:
    """The :class:`~qcar_jax.spec.signals.Iso8608Road` of a validated ``control.desired``
    ``{road: ...}``, ``duration_s`` long, seeded by its own seed or ``seed``."""
    r = desired["road"]
    return Iso8608Road(speed_m_s=float(r["speed_m_s"]), duration_s=float(duration_s), iso8608_class=r["iso8608_class"],
                       roughness_m3=r["roughness_m3"], seed=int(seed if r["seed"] is None else r["seed"]),
                       left_right_coherence=float(r["left_right_coherence"]))


# --------------------------------------------------------------------------- typed values
@dataclasses.dataclass(frozen=True)
class FullCarId:
    """One configuration's multi-channel identification (``id:`` of a full-car sweep).

    ``mode`` simultaneous | sequential; ``gap_samples`` the sequential gap; ``mu_normalized``
    one μ_n per input (FL, FR, RL, RR); ``n_taps`` L; ``n_samples`` the record (gaps
    included); ``validation_samples`` the fresh validation record; ``filters`` (each
    ``((key, value), ...)``, :meth:`filter_dicts`) / ``rms`` each actuator's shaped noise (m/s); ``normalized`` / ``eps`` / ``leakage`` as ``lms_multi``.
    """

    mode: str
    gap_samples: int
    mu_normalized: tuple
    n_taps: int
    n_samples: int
    validation_samples: int
    filters: tuple
    rms: float
    normalized: bool
    eps: float
    leakage: float

    @classmethod
    def from_config(cls, cfg: Mapping) -> FullCarId:
        """From a validated (full-car) configuration ``cfg``."""
        idc, fs = cfg["id"], cfg["fs"]
        mun = idc["mu_normalized"]
        mun = tuple(float(mun[c]) for c in CORNERS) if isinstance(mun, Mapping) else (float(mun),) * len(CORNERS)
        L = int(idc["n_taps"])
        gap = L if idc.get("gap_s") is None else round(idc["gap_s"] * fs)
        n = round((idc["duration_s"] if idc["duration_s"] is not None else 60.0) * fs)
        exc = idc["excitation"]
        return cls(idc.get("mode") or "simultaneous", gap if idc.get("mode") == "sequential" else 0, mun, L, int(n),
                   round(idc["validation_s"] * fs), tuple(tuple(sorted(f.items())) for f in exc["filters"]), float(exc["rms"]),
                   bool(idc["normalized"]), float(idc["eps"]), float(idc["leakage"]))

    def filter_dicts(self) -> list[dict]:
        """The excitation's Butterworth cascade as ``[{order, cutoff_hz, btype}, ...]``."""
        return [dict(f) for f in self.filters]

    def static_key(self) -> tuple:
        """What one vmapped scan shares (everything but μ_n and the seed)."""
        return (self.mode, self.gap_samples, self.n_taps, self.n_samples, self.validation_samples,
                self.filters, self.rms, self.normalized, self.eps, self.leakage)


@dataclasses.dataclass(frozen=True)
class FullCarControl:
    """One configuration's multi-channel FxLMS (``control:`` of a full-car sweep).

    ``reference`` a selection or mixing matrix; ``error_channels`` a selection;
    ``mu_normalized`` a number (the largest μ_n, relative rule) or ``{channel: μ_n}``;
    ``n_samples`` the run; the rest as :func:`qcar_jax.fxlms_multi.setup`.
    """

    reference: object
    error_channels: object
    mu_normalized: object
    variant: str
    n_taps: int
    delay: int
    leakage: float
    drive_limit: float | None
    dac_delay: int
    init: str
    mu_schedule: object
    n_samples: int

    @classmethod
    def from_config(cls, cfg: Mapping) -> FullCarControl:
        c, fs = cfg["control"], cfg["fs"]
        n = round((cfg["duration_s"] if cfg["duration_s"] is not None else 600.0) * fs)
        return cls(c["reference"], c.get("error_channels") or "all", c["mu_normalized"], c["variant"], int(c["n_taps"]),
                   int(c["delay"]), float(c["leakage"]), c["drive_limit"], int(c["dac_delay"]), c["init"],
                   c["mu_schedule"], int(n))

    def error_index(self) -> tuple:
        return channels.select(self.error_channels, OUTPUTS, "error_channels")


# --------------------------------------------------------------------------- the sweep's check
def _differs(cfg: Mapping, path: str) -> bool:
    from qcar_jax.spec.schema import setting_parts

    node = cfg
    for p in setting_parts(path):
        if not isinstance(node, Mapping) or p not in node:
            return False
        node = node[p]
    if path == "engine.kernel":
        return node == "fast"
    if path.endswith("mu_schedule"):
        return node not in (None, "constant")
    return node is not None


def check_sweep(cfg: Mapping) -> None:
    """A validated full-car configuration ``cfg``: refuse the quarter-car-only options and the
    quarter car's parameters (one-line errors naming the key); the per-channel μ_n covers the
    error channels; ``control.desired`` is a road."""
    for k in QUARTER_CAR_PARAMETERS:
        if cfg["plant"].get(k) is not None:
            raise SpecError(join_key("plant", k), f"is a quarter-car parameter; the full car's are {', '.join(PARAMETERS)} "
                                                  "(plant.preset: full_car)")
    for path, why in QUARTER_CAR_ONLY.items():
        if _differs(cfg, path):
            raise SpecError(path, f"{why} (plant.preset: full_car)")
    if "file" in cfg["id"]["excitation"]:
        raise SpecError("id.excitation.file", "the full car excites its four actuators with shaped noise {filters, rms} "
                                              "(plant.preset: full_car)")
    if cfg["control"]["init"] == "file":
        raise SpecError("control.init", "file holds a quarter-car controller; use zeros or wiener (plant.preset: full_car)")
    if "road" not in cfg["control"]["desired"]:
        raise SpecError("control.desired", "the full car's desired responses are an ISO 8608 road's: "
                                           "{road: {iso8608_class, speed_m_s, ...}} (plant.preset: full_car)")
    if cfg["stage"] == "twr":
        from qcar_jax.spec.twr import TwrSettings

        if cfg["twr"]["reference"] != TwrSettings().reference:
            raise SpecError("twr.reference", "is the quarter car's path weighting; the full car weighs every output by "
                                             "1 / its mean square (plant.preset: full_car)")
        if isinstance(cfg["twr"]["noise_rms"], list):
            raise SpecError("twr.noise_rms", "give one number [G] for every output (plant.preset: full_car)")
    mun = cfg["control"]["mu_normalized"]
    if isinstance(mun, Mapping):
        err = channels.select(cfg["control"].get("error_channels") or "all", OUTPUTS, "error_channels")
        missing = [OUTPUTS[i] for i in err if OUTPUTS[i] not in mun]
        extra = [c for c in mun if OUTPUTS.index(c) not in err]
        if missing or extra:
            raise SpecError("control.mu_normalized", f"give one μ_n per error channel {[OUTPUTS[i] for i in err]} "
                                                     f"(missing {missing}, not an error channel {extra})")
