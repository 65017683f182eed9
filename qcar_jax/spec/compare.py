"""``qcar compare`` settings (no JAX): a comparison file (``qcar-compare/1``) as frozen values.

:func:`qcar_jax.studies.compare.load` / ``validate`` check the file on the schema kit and return
a :class:`CompareSpec`: top-level settings and the cases, each with its own fully merged
identification, FxLMS and TWR sections (a case's TWR variants hold
:class:`~qcar_jax.spec.twr.TwrSettings`). ``to_dict`` gives a value as ``compare.json`` echoes it.

Units: road velocity in m/s, responses in G, durations in s, frequencies in Hz; per-path pairs
are (sprung, unsprung).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from qcar_jax.common import channels
from qcar_jax.common.io import join_key, short_repr
from qcar_jax.common.plant_numpy import FULL_CAR_OUTPUTS
from qcar_jax.spec import twr as twr_spec
from qcar_jax.spec.limits import MAX_FILTER_ORDER, MAX_ITERATIONS, MAX_RUN_SAMPLES, MAX_TAPS
from qcar_jax.spec.plant import PlantSpec
from qcar_jax.spec.schema import Bool, Custom, Filters, List, Number, Section, SpecError, Str
from qcar_jax.spec.signals import ROAD, Butterworth, Iso8608Road, ShapedNoise, butterworths
from qcar_jax.spec.twr import TwrSettings

__all__ = [
    "FULL_CAR",
    "FULL_CAR_SECTIONS",
    "PRESETS",
    "SCHEMA",
    "CompareCase",
    "ComparePlant",
    "CompareSpec",
    "DesiredFile",
    "DriftTracking",
    "FullCarCase",
    "FullCarFxlmsIdentification",
    "FullCarFxlmsSettings",
    "FullCarFxlmsVariant",
    "FullCarIdentification",
    "FullCarTwrVariant",
    "FxlmsIdentification",
    "FxlmsSettings",
    "FxlmsVariant",
    "GeneratedDesired",
    "Identification",
    "NewRecording",
    "QuickSizes",
    "TwrVariant",
    "desired_from_mapping",
]

SCHEMA = "qcar-compare/1"


def _pair(v) -> tuple:
    return tuple(float(x) for x in v)


def _plain(v):
    """A value as a file holds it: tuples as lists."""
    return list(v) if isinstance(v, tuple) else v


@dataclasses.dataclass(frozen=True)
class GeneratedDesired:
    """``desired: {generate: ...}``: Gaussian noise shaped by ``filters`` (RMS ``rms`` m/s, a
    raised-cosine fade of ``fade_s`` at both ends), ``duration_s`` long, from ``seed``, through
    the continuous plant (``source: continuous_zoh``) or the rig model (``rig``), then
    optionally low-passed by ``lowpass`` (``zero_phase``: forward-backward)."""

    filters: tuple[Butterworth, ...] = (Butterworth(4, 50.0),)
    rms: float = 0.05
    duration_s: float = 60.0
    source: str = "continuous_zoh"
    lowpass: tuple[Butterworth, ...] | None = None
    zero_phase: bool = False
    seed: int = 1
    fade_s: float = 1.0

    @classmethod
    def from_mapping(cls, g: Mapping) -> GeneratedDesired:
        return cls(butterworths(g["filters"]), float(g["rms"]), float(g["duration_s"]), g["source"],
                   None if g["lowpass"] is None else butterworths(g["lowpass"]), bool(g["zero_phase"]), int(g["seed"]), float(g["fade_s"]))

    def filter_dicts(self) -> list[dict]:
        return [f.to_dict() for f in self.filters]

    def lowpass_dicts(self) -> list[dict] | None:
        return None if self.lowpass is None else [f.to_dict() for f in self.lowpass]


@dataclasses.dataclass(frozen=True)
class DesiredFile:
    """``desired: {file: PATH}``: a recorded desired response (.npy (n, 2), .npz holding
    ``desired``, or .csv with 2 columns) [G]; ``path`` absolute."""

    path: str


def desired_from_mapping(d: Mapping) -> GeneratedDesired | DesiredFile:
    """A validated ``{generate: {...}}`` or ``{file: PATH}``."""
    return DesiredFile(d["file"]) if "file" in d else GeneratedDesired.from_mapping(d["generate"])


@dataclasses.dataclass(frozen=True)
class Identification:
    """The one identification record both methods use (TWR's keys and defaults): the
    ``excitation``, ``duration_s`` of it, the ``validation_s`` FxLMS then spends validating its
    models (rig time), the noise ``seed``, and sensor noise ``noise_rms`` [G] (or per path)."""

    excitation: ShapedNoise
    duration_s: float
    validation_s: float
    seed: int
    noise_rms: float | tuple[float, float]

    @classmethod
    def from_mapping(cls, c: Mapping) -> Identification:
        nz = c["noise_rms"]
        return cls(ShapedNoise.from_mapping(c["excitation"]), float(c["duration_s"]), float(c["validation_s"]), int(c["seed"]),
                   float(nz) if not isinstance(nz, (list, tuple)) else _pair(nz))


@dataclasses.dataclass(frozen=True)
class FxlmsIdentification:
    """LMS identification of the FxLMS models on the shared record: ``n_taps``, the step
    ``mu_normalized`` (sprung, unsprung) — raw μ = μ_n / (n_taps · P_x) unless ``normalized``
    (NLMS: μ_n itself) —, ``leakage``."""

    n_taps: int
    mu_normalized: tuple[float, float]
    normalized: bool
    leakage: float

    @classmethod
    def from_mapping(cls, c: Mapping) -> FxlmsIdentification:
        return cls(int(c["n_taps"]), _pair(c["mu_normalized"]), bool(c["normalized"]), float(c["leakage"]))


@dataclasses.dataclass(frozen=True)
class DriftTracking:
    """``tracking`` of an FxLMS variant: follow a drifting rig during control, at no extra rig time
    (:func:`qcar_jax.studies.scenarios.fxlms_track`).

    * ``model_mu_normalized``: NLMS step of the secondary-path models' on-line re-identification
      from the drive u the plant receives and the measured response y (an LMS running alongside
      the controller; no auxiliary noise, so the models are corrected only where the drive has
      power — the band the controller works in). 0 = models fixed.
    * ``refresh_s`` [s]: how often the models FxLMS filters its reference with (and the modified
      error's model) are replaced by the re-identified ones.
    * ``resolve_s`` [s] or None: every ``resolve_s`` the warm-start Wiener controller is
      re-computed off-line from the current models and the desired record; FxLMS continues from
      it. The rig keeps running with the old controller while it computes: the new one is
      applied ``resolve_latency_s`` [s] after the models were taken (at the next refresh), so the
      compute time is charged as staleness, not as extra rig time.
    """

    model_mu_normalized: float = 0.1
    refresh_s: float = 10.0
    resolve_s: float | None = 60.0
    resolve_latency_s: float = 30.0

    @classmethod
    def from_mapping(cls, t: Mapping | None) -> DriftTracking | None:
        if t is None:
            return None
        return cls(float(t["model_mu_normalized"]), float(t["refresh_s"]), None if t["resolve_s"] is None else float(t["resolve_s"]),
                   float(t["resolve_latency_s"]))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class FxlmsVariant:
    """One FxLMS controller: ``variant`` (fxlms | modified | prewhitened), ``n_taps``, ``delay``
    [samples], ``mu_normalized`` (sprung, unsprung), ``reference`` (a path name or weights),
    ``leakage``, ``power_normalization`` (``{floor | floor_ratio[, cutoff_hz, order]}`` as given,
    or None), ``drive_limit`` [m/s] or None, ``dac_delay`` [samples], ``init`` (zeros | wiener |
    file) with ``init_file`` (absolute, or None), its ``label``, and the drift ``tracking``
    (:class:`DriftTracking`, or None: off)."""

    variant: str
    n_taps: int
    delay: int
    mu_normalized: tuple[float, float]
    reference: str | tuple[float, float]
    leakage: float
    power_normalization: Mapping | None
    drive_limit: float | None
    dac_delay: int
    init: str
    init_file: str | None
    label: Any
    tracking: DriftTracking | None = None

    @classmethod
    def from_mapping(cls, v: Mapping) -> FxlmsVariant:
        out = dict(v)
        out["tracking"] = DriftTracking.from_mapping(v.get("tracking"))
        out["mu_normalized"] = _pair(v["mu_normalized"])
        out["reference"] = v["reference"] if isinstance(v["reference"], str) else _pair(v["reference"])
        out["power_normalization"] = None if v["power_normalization"] is None else dict(v["power_normalization"])
        return cls(**out)

    def to_dict(self) -> dict:
        """As ``compare.json`` echoes it (``settings``)."""
        out = {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}
        out["power_normalization"] = None if self.power_normalization is None else dict(self.power_normalization)
        out["tracking"] = None if self.tracking is None else self.tracking.to_dict()
        return out


@dataclasses.dataclass(frozen=True)
class FxlmsSettings:
    """A case's FxLMS side: the models' identification, ``passes`` over the record, the variants."""

    id: FxlmsIdentification
    passes: int
    variants: tuple[FxlmsVariant, ...]

    @classmethod
    def from_mapping(cls, c: Mapping) -> FxlmsSettings:
        return cls(FxlmsIdentification.from_mapping(c["id"]), int(c["passes"]), tuple(FxlmsVariant.from_mapping(v) for v in c["variants"]))


@dataclasses.dataclass(frozen=True)
class TwrVariant:
    """One TWR variant: its ``label`` and ``config`` (the identification keys are the case's; the
    FRF update, ``config.frf_update`` / ``config.update_min_coherence``, is a TWR setting:
    :class:`~qcar_jax.spec.twr.TwrSettings`)."""

    label: Any
    config: TwrSettings

    @property
    def frf_update(self) -> bool:
        """Whether the FRF is re-estimated from each playback (``config.frf_update``)."""
        return self.config.frf_update

    @classmethod
    def from_mapping(cls, v: Mapping) -> TwrVariant:
        return cls(v["label"], v["config"])


@dataclasses.dataclass(frozen=True)
class NewRecording:
    """``new_recording``: each method is prepared on the case's recording A (identification,
    then ``prepare_playbacks`` playbacks / passes of A, not counted), then replicates ``desired``.

    The same keys in ``qcar compare`` (``desired`` in compare's form, :class:`GeneratedDesired` |
    :class:`DesiredFile`) and in a sweep (``desired`` in the form of ``control.desired``, None:
    ``control.desired``'s; ``seed``: its noise realisation, None: the configuration's seed + 1;
    :mod:`qcar_jax.sweep.config`)."""

    desired: Any
    prepare_playbacks: int = 2
    seed: int | None = None  # (a sweep's: compare's generate has its own seed)

    @classmethod
    def from_mapping(cls, c: Mapping | None) -> NewRecording | None:
        return None if c is None else cls(desired_from_mapping(c["desired"]), int(c["prepare_playbacks"]))


@dataclasses.dataclass(frozen=True)
class CompareCase:
    """One comparison: ``name``, ``title``, ``key`` (where the file writes it: ``cases[2]``, for
    run-time errors), the ``desired`` response, the merged sections, the plant's ``drift``
    (:func:`qcar_jax.spec.drift.check_drift`'s mapping, or None: a constant rig), the
    optional ``new_recording``, and the ``rig_plant``: the rig-like plant
    (:class:`~qcar_jax.spec.plant.PlantSpec` from ``plant.effects`` / ``plant.twin``, validated by
    :data:`qcar_jax.spec.plant.PLANT`), or None: the compare's linear plant."""

    name: str
    title: str
    key: str
    desired: GeneratedDesired | DesiredFile
    identification: Identification
    fxlms: FxlmsSettings
    twr: tuple[TwrVariant, ...]
    drift: Mapping | None = None
    new_recording: NewRecording | None = None
    rig_plant: PlantSpec | None = None

    @classmethod
    def from_mapping(cls, c: Mapping) -> CompareCase:
        rp = c.get("rig_plant")
        return cls(c["name"], c["title"], c["key"], desired_from_mapping(c["desired"]), Identification.from_mapping(c["identification"]),
                   FxlmsSettings.from_mapping(c["fxlms"]), tuple(TwrVariant.from_mapping(v) for v in c["twr"]), c["drift"],
                   NewRecording.from_mapping(c["new_recording"]), None if rp is None else PlantSpec.from_mapping(rp))

    @property
    def needs_scenarios(self) -> bool:
        """Whether the scenario runner is needed: a drifting rig, a new recording, an FRF update, drift
        tracking or the rig-like plant."""
        return self.drift is not None or self.new_recording is not None or any(v.frf_update for v in self.twr) \
            or any(v.tracking is not None for v in self.fxlms.variants) or self.rig_plant is not None


@dataclasses.dataclass(frozen=True)
class ComparePlant:
    """The simulated rig: ``preset`` (thesis), discretised by ``method`` (tustin | zoh), with
    the default ``drift`` of the cases (or None) and their default rig-like plant ``rig``
    (from ``effects`` / ``twin``; :class:`CompareCase` ``rig_plant``), or None."""

    preset: str = "thesis"
    method: str = "tustin"
    drift: Mapping | None = None
    rig: PlantSpec | None = None

    def to_dict(self) -> dict:
        out = {"preset": self.preset, "method": self.method, "drift": self.drift}
        if self.rig is not None:
            out["rig_like"] = dataclasses.asdict(self.rig)
        return out


@dataclasses.dataclass(frozen=True)
class QuickSizes:
    """``quick:`` — the sizes ``--quick`` shrinks every case to (a smoke test)."""

    desired_duration_s: float = 4.0
    id_duration_s: float = 8.0
    passes: int = 3
    n_iter: int = 3
    nperseg: int = 512
    window_s: float = 1.0


@dataclasses.dataclass(frozen=True)
class CompareSpec:
    """A validated comparison file (:func:`qcar_jax.studies.compare.validate`)."""

    name: str
    description: str
    fs: float
    plant: ComparePlant
    window_s: float
    thresholds_pct: tuple[float, ...]
    quick: QuickSizes
    cases: tuple[CompareCase | FullCarCase, ...]
    schema: str = SCHEMA

    @classmethod
    def from_mapping(cls, c: Mapping) -> CompareSpec:
        p = c["plant"]
        rig = p.get("rig")
        return cls(c["name"], c["description"], float(c["fs"]),
                   ComparePlant(p["preset"], p["method"], p["drift"], None if rig is None else PlantSpec.from_mapping(rig)),
                   float(c["window_s"]), tuple(float(t) for t in c["thresholds_pct"]), QuickSizes(**c["quick"]),
                   tuple(FullCarCase.from_mapping(x) if x.get("preset") == FULL_CAR else CompareCase.from_mapping(x) for x in c["cases"]))


# --------------------------------------------------------------------------- the full car (issue #19 item 5)
# ``plant: {preset: full_car}`` (top level or per case): the four-post full car, 4 pans, 8 channels
# (:data:`qcar_jax.common.plant_numpy.FULL_CAR_OUTPUTS`). A full-car case has its own sections below —
# one definition each: the frozen dataclass (its defaults) and the schema-kit Section built from them.

PRESETS = ("thesis", "full_car")
FULL_CAR = "full_car"
FULL_CAR_EXCITATION_MODES = ("simultaneous", "sequential")
FULL_CAR_TWR_WEIGHTS = ("relative", "equal")
FULL_CAR_MU_WEIGHTINGS = ("equal", "relative")
# what a full-car case does not run (the quarter car's scenario keys), named in the error
FULL_CAR_UNSUPPORTED = {"new_recording": "a new recording", "plant.drift": "a drifting rig",
                        "plant.effects": "the rig-like plant", "plant.twin": "a digital twin"}


@dataclasses.dataclass(frozen=True)
class FullCarIdentification:
    """The full car's one identification record, shared by both methods: shaped noise
    (``excitation``: Butterworth cascade, RMS [m/s] per pan) on the four pans, ``mode``
    simultaneous (mutually uncorrelated, all at once — what TWR's H1 of the 8 × 4 matrix needs) or
    sequential (one pan at a time, ``gap_s`` of silence between them), ``duration_s`` long, from
    ``seed``, with white sensor noise ``noise_rms`` [G] on every channel; FxLMS then holds its models
    on ``validation_s`` of fresh simultaneous excitation (rig time, charged)."""

    excitation: ShapedNoise = ShapedNoise((Butterworth(8, 250.0),), 0.05)  # noqa: RUF009 (frozen)
    duration_s: float = 120.0
    validation_s: float = 10.0
    seed: int = 0
    noise_rms: float = 0.0
    mode: str = "simultaneous"
    gap_s: float = 0.0

    @classmethod
    def from_mapping(cls, c: Mapping) -> FullCarIdentification:
        return cls(ShapedNoise.from_mapping(c["excitation"]), float(c["duration_s"]), float(c["validation_s"]), int(c["seed"]),
                   float(c["noise_rms"]), c["mode"], float(c["gap_s"]))

    def gap_samples(self, fs: float) -> int:
        return round(self.gap_s * fs) if self.mode == "sequential" else 0


@dataclasses.dataclass(frozen=True)
class FullCarFxlmsIdentification:
    """Multi-input LMS (:func:`qcar_jax.lms_multi.identify`) of the 32 FIR paths on the shared
    record: ``n_taps``, unit-free ``mu_normalized`` (every output; raw μ_oi = μ_n / (n_taps · P_i),
    P_i the pan's mean square while it plays; NLMS with ``normalized``), ``leakage``."""

    n_taps: int = 1500
    mu_normalized: float = 0.25
    normalized: bool = False
    leakage: float = 0.0

    @classmethod
    def from_mapping(cls, c: Mapping) -> FullCarFxlmsIdentification:
        return cls(int(c["n_taps"]), float(c["mu_normalized"]), bool(c["normalized"]), float(c["leakage"]))


@dataclasses.dataclass(frozen=True)
class FullCarFxlmsVariant:
    """One multi-channel FxLMS controller (:mod:`qcar_jax.fxlms_multi`): ``variant`` (fxlms | modified
    | prewhitened), ``n_taps`` N, ``delay`` Δ [samples], ``reference`` (a channel selection: a group
    ``unsprung`` / ``sprung`` / ``all`` or a list of names, :mod:`qcar_jax.common.channels`),
    ``error_channels`` (a selection), ``mu_normalized`` μ_n per error channel (one number for all, or
    a tuple of (channel, μ_n) pairs — channels not named get 0) and ``mu_weighting``: ``equal`` (as
    given) or ``relative`` (μ_n,o ∝ P_f,o / P̄_o scaled so the largest is the given number: raw steps
    ∝ 1/P̄_o, the fixed point weighs relative errors alike — one number only), ``leakage``,
    ``drive_limit`` [m/s] or None, ``dac_delay`` [samples], ``init`` zeros | wiener (the
    multi-channel Wiener controller on the identified models and the desired record,
    :func:`qcar_jax.common.wiener_multi.warm_start`; off-line, no rig time), its ``label``."""

    label: Any = None
    variant: str = "modified"
    n_taps: int = 400
    delay: int = 100
    reference: str | tuple[str, ...] = "unsprung"
    error_channels: str | tuple[str, ...] = "all"
    mu_normalized: float | tuple[tuple[str, float], ...] = 0.001
    mu_weighting: str = "equal"
    leakage: float = 0.0
    drive_limit: float | None = None
    dac_delay: int = 0
    init: str = "zeros"

    @classmethod
    def from_mapping(cls, v: Mapping) -> FullCarFxlmsVariant:
        out = dict(v)
        for k in ("reference", "error_channels"):
            out[k] = out[k] if isinstance(out[k], str) else tuple(out[k])
        mu = out["mu_normalized"]
        out["mu_normalized"] = tuple((str(k), float(x)) for k, x in mu.items()) if isinstance(mu, Mapping) else float(mu)
        return cls(**out)

    def to_dict(self) -> dict:
        out = {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}
        if isinstance(self.mu_normalized, tuple):
            out["mu_normalized"] = dict(self.mu_normalized)
        return out

    def mu_per_channel(self, names, error_index) -> list[float]:
        """μ_n of each error channel ``error_index`` (indices into ``names``), before ``mu_weighting``."""
        if isinstance(self.mu_normalized, float):
            return [self.mu_normalized] * len(error_index)
        given = dict(self.mu_normalized)
        return [given.get(names[i], 0.0) for i in error_index]


@dataclasses.dataclass(frozen=True)
class FullCarFxlmsSettings:
    """A full-car case's FxLMS side: the models' identification, ``passes`` over the record, the variants."""

    id: FullCarFxlmsIdentification
    passes: int
    variants: tuple[FullCarFxlmsVariant, ...]

    @classmethod
    def from_mapping(cls, c: Mapping) -> FullCarFxlmsSettings:
        return cls(FullCarFxlmsIdentification.from_mapping(c["id"]), int(c["passes"]),
                   tuple(FullCarFxlmsVariant.from_mapping(v) for v in c["variants"]))


@dataclasses.dataclass(frozen=True)
class FullCarTwrVariant:
    """One multi-channel TWR variant (:mod:`qcar_jax.twr_multi`): H1 of the 8 × 4 FRF matrix from the
    shared record (Welch ``nperseg`` / ``noverlap`` / ``window``), the regularised weighted
    pseudo-inverse per bin (``regularization`` λ / σ_peak², ``rcond``, ``band_hz``, ``taper_hz``,
    ``min_coherence``; output ``weights``: ``relative`` = 1 / mean square of each desired channel,
    largest 1 — every channel's relative error alike —, ``equal``, or (channel, w) pairs, channels not
    named 0), then ``n_iter`` playbacks ``u_{k+1} = clip(u_k + α H⁺ e_k)`` (``alpha``,
    ``initial_gain``, ``drive_limit`` [m/s]); ``overhead_s_per_iteration`` rig time per playback [s].
    The keys and defaults the quarter car's TWR has are :class:`~qcar_jax.spec.twr.TwrSettings`'."""

    label: Any
    alpha: float
    regularization: float
    rcond: float
    initial_gain: float
    drive_limit: float | None
    band_hz: tuple[float, float]
    taper_hz: float
    min_coherence: float
    nperseg: int
    noverlap: int
    window: str | tuple[float, ...]
    n_iter: int
    overhead_s_per_iteration: float
    weights: str | tuple[tuple[str, float], ...] = "relative"

    @classmethod
    def from_mapping(cls, v: Mapping) -> FullCarTwrVariant:
        out = dict(v)
        out["band_hz"] = _pair(out["band_hz"])
        out["window"] = out["window"] if isinstance(out["window"], str) else _pair(out["window"])
        w = out["weights"]
        out["weights"] = w if isinstance(w, str) else tuple((str(k), float(x)) for k, x in w.items())
        return cls(**out)

    def to_dict(self) -> dict:
        out = {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}
        if not isinstance(self.weights, str):
            out["weights"] = dict(self.weights)
        return out

    @property
    def drive_limit_or_inf(self) -> float:
        return float("inf") if self.drive_limit is None else float(self.drive_limit)


@dataclasses.dataclass(frozen=True)
class FullCarCase:
    """One full-car comparison: ``name``, ``title``, ``key`` (``cases[2]``), the ``desired`` road
    (:class:`~qcar_jax.spec.signals.Iso8608Road`: the plant's response to it, the zoh model without
    delay; the pan velocities faded in and out over ``fade_s`` [s] (raised cosine,
    ``desired.fade_s``) so the record starts and ends near rest and loops without a jump), the shared
    ``identification``, the FxLMS and TWR sides. ``preset`` is ``full_car``."""

    name: str
    title: str
    key: str
    desired: Any
    identification: FullCarIdentification
    fxlms: FullCarFxlmsSettings
    twr: tuple[FullCarTwrVariant, ...]
    fade_s: float = 1.0
    preset: str = FULL_CAR

    @classmethod
    def from_mapping(cls, c: Mapping) -> FullCarCase:
        return cls(c["name"], c["title"], c["key"], Iso8608Road.from_mapping(c["desired"]["road"]),
                   FullCarIdentification.from_mapping(c["identification"]), FullCarFxlmsSettings.from_mapping(c["fxlms"]),
                   tuple(FullCarTwrVariant.from_mapping(v) for v in c["twr"]), float(c["desired"]["fade_s"]))


def _full_car_duration(default):
    def fn(value, path, ctx):

        v = Number(gt=0, unit="s")(value, path, ctx)
        if not v * ctx.fs <= MAX_RUN_SAMPLES:
            raise SpecError(path, f"{v:g} s at fs = {ctx.fs:g} Hz is {v * ctx.fs:.3g} samples, more than the {MAX_RUN_SAMPLES} allowed per run")
        return v

    return Custom(fn, default)


def _selection(default, what):
    """A channel selection of the full car (:func:`qcar_jax.common.channels.select`), checked here."""

    def fn(value, path, ctx):

        if not (isinstance(value, str) or (isinstance(value, list) and all(isinstance(x, str) for x in value))):
            raise SpecError(path, f"must be a channel group ('all', 'sprung', 'unsprung') or a list of channel names "
                                  f"{list(FULL_CAR_OUTPUTS)}, got {short_repr(value)}")
        try:
            channels.select(value, FULL_CAR_OUTPUTS, what)
        except ValueError as exc:
            raise SpecError(path, str(exc).removeprefix(f"{what}: ")) from None
        return value

    return Custom(fn, default)


def _per_channel(what_number, default):
    """A number (every channel), or ``{channel: number}`` (full-car channel names; the others 0)."""

    def fn(value, path, ctx):

        if isinstance(value, Mapping):
            if not value:
                raise SpecError(path, f"must name at least one channel of {list(FULL_CAR_OUTPUTS)}")
            out = {}
            for k, x in value.items():
                if k not in FULL_CAR_OUTPUTS:
                    raise SpecError(join_key(path, k), f"unknown channel; channels: {list(FULL_CAR_OUTPUTS)}")
                out[k] = what_number(x, join_key(path, k), ctx)
            if not any(v > 0 for v in out.values()):
                raise SpecError(path, "at least one channel must be > 0")
            return out
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return what_number(value, path, ctx)
        raise SpecError(path, f"must be a number or a mapping {{channel: number}} of {list(FULL_CAR_OUTPUTS)}, got {short_repr(value)}")

    return Custom(fn, default)


def _twr_weights(value, path, ctx):
    """TWR output ``weights``: ``relative`` | ``equal`` | ``{channel: w >= 0}``."""
    if isinstance(value, str):
        return Str(choices=FULL_CAR_TWR_WEIGHTS)(value, path, ctx)
    return _per_channel(Number(ge=0), None)(value, path, ctx)


def _build_full_car_sections():
    """The schema-kit Sections of a full-car case (defaults: the dataclasses above)."""

    idd = FullCarIdentification()

    def id_check(out, raw, path, ctx):
        if out["mode"] == "simultaneous" and out["gap_s"] != 0:
            raise SpecError(join_key(path, "gap_s"), "only with mode: sequential (the silence between pans)")

    identification = Section({
        "excitation": Section({"filters": Filters(idd.excitation.to_dict()["filters"], min_len=0, max_order=MAX_FILTER_ORDER, as_given=True),
                               "rms": Number(idd.excitation.rms, gt=0, unit="m/s")}),
        "duration_s": _full_car_duration(idd.duration_s),
        "validation_s": _full_car_duration(idd.validation_s),
        "seed": Number(idd.seed, integer=True, ge=0),
        "noise_rms": Number(idd.noise_rms, ge=0, unit="G"),
        "mode": Str(idd.mode, choices=FULL_CAR_EXCITATION_MODES),
        "gap_s": Number(idd.gap_s, ge=0, unit="s"),
    }, check=id_check)

    fid = FullCarFxlmsIdentification()
    fv = FullCarFxlmsVariant()

    def variant_check(out, raw, path, ctx):
        if out["delay"] >= out["n_taps"]:
            raise SpecError(join_key(path, "delay"), f"must be < n_taps ({out['n_taps']}), got {out['delay']}")
        if out["mu_weighting"] == "relative" and isinstance(out["mu_normalized"], Mapping):
            raise SpecError(join_key(path, "mu_weighting"), "relative takes one mu_normalized (the largest channel's), not a mapping")
        if out["label"] is None:
            out["label"] = f"FxLMS {out['variant']} N={out['n_taps']} Δ={out['delay']} init={out['init']}"

    variant = Section({
        "label": Custom(lambda v, p, c: v if v is None else str(v), fv.label),
        "variant": Str(fv.variant, choices=("fxlms", "modified", "prewhitened")),
        "n_taps": Number(fv.n_taps, integer=True, ge=1, le=MAX_TAPS),
        "delay": Number(fv.delay, integer=True, ge=0, le=MAX_TAPS, unit="samples"),
        "reference": _selection(fv.reference, "reference"),
        "error_channels": _selection(fv.error_channels, "error_channels"),
        "mu_normalized": _per_channel(Number(ge=0), fv.mu_normalized),
        "mu_weighting": Str(fv.mu_weighting, choices=FULL_CAR_MU_WEIGHTINGS),
        "leakage": Number(fv.leakage, ge=0),
        "drive_limit": Number(fv.drive_limit, gt=0, nullable=True, unit="m/s"),
        "dac_delay": Number(fv.dac_delay, integer=True, ge=0, le=MAX_TAPS, unit="samples"),
        "init": Str(fv.init, choices=("zeros", "wiener")),
    }, check=variant_check)
    fxlms = Section({
        "id": Section({"n_taps": Number(fid.n_taps, integer=True, ge=1, le=MAX_TAPS),
                       "mu_normalized": Number(fid.mu_normalized, gt=0), "normalized": Bool(fid.normalized),
                       "leakage": Number(fid.leakage, ge=0)}),
        "passes": Number(10, integer=True, ge=1, le=MAX_ITERATIONS),
        "variants": List(variant, [{}], what="FxLMS variants"),
    })
    twr_keys = ("alpha", "regularization", "rcond", "initial_gain", "drive_limit", "band_hz", "taper_hz", "min_coherence",
                "nperseg", "noverlap", "window", "n_iter", "overhead_s_per_iteration")
    twr_fields = {"label": Custom(lambda v, p, c: v if v is None else str(v), None), **{k: twr_spec.FIELDS[k] for k in twr_keys},
                  "weights": Custom(_twr_weights, "relative")}
    def desired_check(out, raw, path, ctx):
        if 2 * out["fade_s"] >= out["road"]["duration_s"]:
            raise SpecError(join_key(path, "fade_s"), f"must be < road.duration_s / 2 = {out['road']['duration_s'] / 2:g} s, "
                                                      f"got {out['fade_s']:g}")

    desired = Section({"road": ROAD, "fade_s": Number(FullCarCase.fade_s, ge=0, unit="s")}, check=desired_check)
    return {"identification": identification, "fxlms": fxlms, "twr_fields": twr_fields, "desired": desired}


FULL_CAR_SECTIONS = _build_full_car_sections()
"""``identification``, ``fxlms``, ``desired`` (``{road: ...}``) Sections and the TWR variant's fields of a
full-car case (:func:`qcar_jax.studies.compare.validate` merges a case over the top-level sections first)."""
