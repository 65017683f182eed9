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

from qcar_jax.spec.plant import PlantSpec
from qcar_jax.spec.signals import Butterworth, ShapedNoise, butterworths
from qcar_jax.spec.twr import TwrSettings

__all__ = ["SCHEMA", "CompareCase", "ComparePlant", "CompareSpec", "DesiredFile", "FxlmsIdentification", "FxlmsSettings",
           "FxlmsVariant", "DriftTracking", "GeneratedDesired", "Identification", "NewRecording", "QuickSizes", "TwrVariant", "desired_from_mapping"]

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
    cases: tuple[CompareCase, ...]
    schema: str = SCHEMA

    @classmethod
    def from_mapping(cls, c: Mapping) -> CompareSpec:
        p = c["plant"]
        rig = p.get("rig")
        return cls(c["name"], c["description"], float(c["fs"]),
                   ComparePlant(p["preset"], p["method"], p["drift"], None if rig is None else PlantSpec.from_mapping(rig)),
                   float(c["window_s"]), tuple(float(t) for t in c["thresholds_pct"]), QuickSizes(**c["quick"]),
                   tuple(CompareCase.from_mapping(x) for x in c["cases"]))
