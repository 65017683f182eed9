"""TWR / RPC settings (no JAX): every knob of the FRF-inverse iterative drive correction
(:mod:`qcar_jax.twr`) with its default, once.

:class:`TwrSettings` is the frozen value the TWR code reads (:func:`qcar_jax.twr.twr_sweep`,
the sweep's ``stage: twr``, ``qcar compare``); :func:`parse_twr` is its one validator (the
schema kit: :data:`FIELDS`, whose defaults are the dataclass's, and :func:`check`, the
constraints between keys). A sweep's ``twr:`` section is :data:`FIELDS` too (with the sweep's
``seed: null`` = the configuration's seed), so both name a bad value the same way.

Units: drive = road velocity [m/s]; noise in G; frequencies in Hz; durations in s; per-path
pairs are [sprung, unsprung].
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from qcar_jax.common.io import join_key, short_repr
from qcar_jax.spec.limits import MAX_FILTER_ORDER, MAX_ITERATIONS, MAX_RUN_SAMPLES
from qcar_jax.spec.schema import Bool, Ctx, Custom, Filters, Number, Section, SpecError, Str, V
from qcar_jax.spec.signals import Butterworth, ShapedNoise

__all__ = ["FIELDS", "REFERENCES", "TwrSettings", "check", "noise_rms", "parse_twr", "window_weights"]

REFERENCES = ("unsprung", "sprung", "both")


def _pair(value) -> tuple:
    return tuple(float(v) for v in value)


@dataclasses.dataclass(frozen=True)
class TwrSettings:
    """One TWR configuration (validated: :func:`parse_twr`).

    Attributes:
      alpha: learning factor of the correction ``u_{n+1} = u_n + α · H⁻¹ e_n`` (> 0).
      regularization: Tikhonov λ relative to the in-band peak of ``Σ w|H|²`` (>= 0).
      rcond: relative |H| threshold below which bins are not inverted (>= 0).
      initial_gain: scale ``g`` of the first drive ``u_1 = g · H⁻¹ y_d`` (> 0).
      drive_limit: |u| clip [m/s]; None = no limit.
      reference: ``"unsprung"`` | ``"sprung"`` | ``"both"`` | weights (w_sprung, w_unsprung).
      band_hz: (f_lo, f_hi) band of interest of the inverse [Hz].
      taper_hz: raised-cosine roll-off outside the band edges [Hz] (0: hard edges).
      min_coherence: bins whose weighted coherence is below this are not inverted.
      nperseg: FRF resolution fs / nperseg; also the inverse kernel length [samples].
      noverlap: Welch overlap [samples]; None = ``nperseg // 2`` (:func:`parse_twr` resolves it).
      window: a scipy window name, or ``nperseg`` weights.
      id_duration_s: identification excitation length [s].
      excitation: the identification excitation (thesis §5.2.2: 4th-order 60 Hz, 0.05 m/s).
      noise_rms: measurement noise on the identification record [G], or (sprung, unsprung).
      n_iter: playbacks.
      seed: identification noise seed.
      overhead_s_per_iteration: off-line compute / file transfer per iteration (rig time) [s].
      frf_update: re-estimate the FRF from each playback's drive and response (H1, as commercial
        RPC iterations do) and rebuild the inverse before the next correction
        (:func:`qcar_jax.sim.drift.twr_playbacks`).
      update_min_coherence: with ``frf_update``, only bins whose playback coherence is at least
        this on both paths are replaced (in [0, 1]).
    """

    alpha: float = 1.0
    regularization: float = 1e-3
    rcond: float = 0.0
    initial_gain: float = 1.0
    drive_limit: float | None = None
    reference: str | tuple[float, float] = "unsprung"
    band_hz: tuple[float, float] = (0.5, 100.0)
    taper_hz: float = 5.0
    min_coherence: float = 0.0
    nperseg: int = 4096
    noverlap: int | None = None
    window: str | tuple[float, ...] = "hann"
    id_duration_s: float = 60.0
    excitation: ShapedNoise = ShapedNoise((Butterworth(4, 60.0),), 0.05)  # noqa: RUF009 (frozen: shared safely)
    noise_rms: float | tuple[float, float] = 0.0
    n_iter: int = 8
    seed: int = 0
    overhead_s_per_iteration: float = 0.0
    frf_update: bool = False
    update_min_coherence: float = 0.9

    @classmethod
    def from_mapping(cls, cfg: Mapping) -> TwrSettings:
        """From a mapping :data:`FIELDS` validated (every key given)."""
        out = dict(cfg)
        out["reference"] = out["reference"] if isinstance(out["reference"], str) else _pair(out["reference"])
        out["band_hz"] = _pair(out["band_hz"])
        out["window"] = out["window"] if isinstance(out["window"], str) else _pair(np.asarray(out["window"], float))
        out["excitation"] = ShapedNoise.from_mapping(out["excitation"])
        out["noise_rms"] = float(out["noise_rms"]) if np.ndim(out["noise_rms"]) == 0 else _pair(out["noise_rms"])
        return cls(**out)

    def to_dict(self) -> dict:
        """The settings as a plain mapping (lists for pairs; the form files hold and
        :func:`parse_twr` reads back)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.to_dict() if isinstance(v, ShapedNoise) else list(v) if isinstance(v, tuple) else v
        return out

    def id_samples_at(self, fs: float) -> int:
        """The identification record's length at ``fs`` [samples]."""
        return round(self.id_duration_s * fs)

    @property
    def drive_limit_or_inf(self) -> float:
        """``drive_limit`` [m/s], ``inf`` for none (the JAX code's clip bound)."""
        return np.inf if self.drive_limit is None else float(self.drive_limit)

    @property
    def noise_rms_pair(self) -> np.ndarray:
        """``noise_rms`` per path ``(2,)`` [G]."""
        return np.broadcast_to(np.asarray(self.noise_rms, float), (2,))


# --------------------------------------------------------------------------- the validator


def window_weights(window, nperseg: int) -> np.ndarray:
    """The ``(nperseg,)`` weights of a window: a scipy name (``"hann"`` = the periodic Hann of
    ``scipy.signal.get_window``) or an array of ``nperseg`` weights (``ValueError`` otherwise)."""
    import scipy.signal

    if isinstance(window, str):
        name = "hann" if window in ("hann", "hann_periodic") else window
        return np.asarray(scipy.signal.get_window(name, nperseg), float)
    w = np.asarray(window, float)
    if w.shape != (nperseg,):
        raise ValueError(f"window must be a name or an array of shape ({nperseg},), got shape {w.shape}")
    return w


def _reference(value, path, ctx):
    """``reference``: a path name, or weights [w_sprung, w_unsprung] (two numbers >= 0, not both 0)."""
    if isinstance(value, str):
        return Str(choices=REFERENCES)(value, path, ctx)
    if isinstance(value, (list, tuple, np.ndarray)) and len(value) == 2:
        w = [Number(ge=0)(v, join_key(path, i), ctx) for i, v in enumerate(value)]
        if w[0] == 0 and w[1] == 0:
            raise SpecError(path, "weights [w_sprung, w_unsprung] must not both be 0")
        return w
    raise SpecError(path, f"must be 'unsprung', 'sprung', 'both' or weights [w_sprung, w_unsprung], got {short_repr(value)}")


def _band(value, path, ctx):
    if not (isinstance(value, (list, tuple, np.ndarray)) and len(value) == 2):
        raise SpecError(path, f"must be [f_lo, f_hi] in Hz, got {short_repr(value)}")
    lo, hi = (Number(ge=0)(v, join_key(path, i), ctx) for i, v in enumerate(value))
    if not lo < hi <= ctx.fs / 2:
        raise SpecError(path, f"must satisfy 0 <= f_lo < f_hi <= fs/2 = {ctx.fs / 2:g} Hz, got {short_repr(value)}")
    return [lo, hi]


def _noise_rms(value, path, ctx):
    """A number >= 0 [G], or one per path [sprung, unsprung]."""
    if isinstance(value, (list, tuple, np.ndarray)):
        if len(value) != 2:
            raise SpecError(path, f"must be a number >= 0 or [sprung, unsprung] in G, got {short_repr(value)}")
        return [Number(ge=0)(v, join_key(path, i), ctx) for i, v in enumerate(value)]
    return Number(ge=0)(value, path, ctx)


def _window(value, path, ctx):
    """A scipy window name or an array of ``nperseg`` weights (both checked by :func:`check`)."""
    if isinstance(value, (str, list, tuple, np.ndarray)):
        return value
    raise SpecError(path, f"must be a window name (e.g. hann) or an array of nperseg weights, got {short_repr(value)}")


_DEFAULTS = TwrSettings().to_dict()

noise_rms: V = Custom(_noise_rms, _DEFAULTS["noise_rms"])
"""``noise_rms`` (G, a number or [sprung, unsprung]): also the compare's identification key."""

# every field of TwrSettings, its validator and (from the dataclass) its default
FIELDS: dict[str, V] = {
    "alpha": Number(_DEFAULTS["alpha"], gt=0),
    "regularization": Number(_DEFAULTS["regularization"], ge=0),
    "rcond": Number(_DEFAULTS["rcond"], ge=0),
    "initial_gain": Number(_DEFAULTS["initial_gain"], gt=0),
    "drive_limit": Number(_DEFAULTS["drive_limit"], gt=0, nullable=True, unit="m/s"),
    "reference": Custom(_reference, _DEFAULTS["reference"]),
    "band_hz": Custom(_band, _DEFAULTS["band_hz"]),
    "taper_hz": Number(_DEFAULTS["taper_hz"], ge=0, unit="Hz"),
    "min_coherence": Number(_DEFAULTS["min_coherence"], ge=0, le=1),
    "nperseg": Number(_DEFAULTS["nperseg"], integer=True, ge=8, le=MAX_RUN_SAMPLES, unit="samples"),
    "noverlap": Number(_DEFAULTS["noverlap"], integer=True, ge=0, le=MAX_RUN_SAMPLES, nullable=True, unit="samples"),
    "window": Custom(_window, _DEFAULTS["window"]),
    "id_duration_s": Number(_DEFAULTS["id_duration_s"], gt=0, unit="s"),
    "excitation": Section({
        "filters": Filters(_DEFAULTS["excitation"]["filters"], min_len=0, max_order=MAX_FILTER_ORDER, as_given=True),
        "rms": Number(_DEFAULTS["excitation"]["rms"], gt=0, unit="m/s"),
    }),
    "noise_rms": noise_rms,
    "n_iter": Number(_DEFAULTS["n_iter"], integer=True, ge=1, le=MAX_ITERATIONS),
    "seed": Number(_DEFAULTS["seed"], integer=True, ge=0),
    "overhead_s_per_iteration": Number(_DEFAULTS["overhead_s_per_iteration"], ge=0, unit="s"),
    "frf_update": Bool(_DEFAULTS["frf_update"]),
    "update_min_coherence": Number(_DEFAULTS["update_min_coherence"], ge=0, le=1),
}
assert list(FIELDS) == [f.name for f in dataclasses.fields(TwrSettings)]


def check(out: dict, raw, path: str, ctx: Ctx) -> None:
    """The constraints between keys of a validated section ``out`` (a ``Section`` check):
    the identification record within the per-run bound and at least ``nperseg`` long,
    ``noverlap < nperseg``, the window a scipy name or ``nperseg`` weights."""
    n_samples = out["id_duration_s"] * ctx.fs
    if not n_samples <= MAX_RUN_SAMPLES:
        raise SpecError(join_key(path, "id_duration_s"), f"{out['id_duration_s']:g} s at fs = {ctx.fs:g} Hz is "
                        f"{n_samples:.3g} samples, more than the {MAX_RUN_SAMPLES} allowed per run")
    n_id = round(n_samples)
    if out["nperseg"] > n_id:
        raise SpecError(join_key(path, "nperseg"), f"must be <= the identification record ({n_id} samples = "
                        f"id_duration_s * fs), got {out['nperseg']}")
    if out["noverlap"] is not None and out["noverlap"] >= out["nperseg"]:
        raise SpecError(join_key(path, "noverlap"), f"must be < nperseg ({out['nperseg']}), got {out['noverlap']}")
    try:
        window_weights(out["window"], out["nperseg"])
    except ValueError as exc:
        why = (f"unknown window name {short_repr(out['window'])} (scipy.signal.get_window)" if isinstance(out["window"], str)
               else str(exc).removeprefix("window "))
        raise SpecError(join_key(path, "window"), why) from None


SECTION = Section(FIELDS, check=check)


def parse_twr(cfg: Mapping | TwrSettings | None = None, fs: float = 1000.0, where: str = "") -> TwrSettings:
    """Validated TWR settings at sample rate ``fs`` [Hz]: the defaults overlaid with ``cfg``
    (a mapping of :data:`FIELDS` keys, or settings to re-check at this ``fs``); unknown keys
    are errors; ``noverlap: null`` becomes ``nperseg // 2``.

    Raises :class:`~qcar_jax.spec.schema.SpecError` (a ``ValueError``) naming the offending key
    under ``where`` (``twr.alpha``, ``cases[0].twr.variants[1].alpha``), what is allowed, and
    "did you mean" for a misspelt key.
    """
    if isinstance(cfg, TwrSettings):
        cfg = cfg.to_dict()
    out = SECTION(dict(cfg or {}), where, Ctx(fs=fs))
    if out["noverlap"] is None:
        out["noverlap"] = out["nperseg"] // 2
    return TwrSettings.from_mapping(out)
