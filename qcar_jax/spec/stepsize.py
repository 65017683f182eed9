"""Unit-free step sizes: :class:`StepSize` (μ_n per path) and the one μ_n ↔ μ conversion.

No JAX import; the conversion works on numpy and JAX arrays alike (traced ones included), so
the JAX core, the sweep engine and its kernels' callers, ``qcar tune``, the studies and the
numpy rig runner all call the same two functions, :func:`raw_step` and :func:`normalized_step`.

An LMS/FxLMS update ``W ← W + μ·s_k·e_k·X_k`` has a raw step μ whose good values depend on
signal amplitudes, so settings travel as the unit-free ``μ_n``:

* LMS identification and plain FxLMS: ``μ = μ_n / (L · P)`` with L the filter length and P
  the mean square of the filter's input (the excitation x; the filtered reference f_i);
* FxLMS with **power normalisation**, whose adaptation error is divided by
  ``max(P_env,k, floor)`` (units G²): ``μ = μ_n · P̄ / (L · P)`` with ``P̄`` the mean square
  of the desired response of that path over its record. Then ``μ·s_k`` is dimensionless in
  the signal amplitude, so multiplying the desired response by any factor gives the same
  relative error — provided the floor scales too: give it as ``floor_ratio`` (a fraction of
  P̄) rather than an absolute ``floor`` in G² (:func:`power_floor`);
* NLMS identification (``normalized: true``): μ_n *is* the NLMS step (``nlms=True``: no
  conversion either way).

**Zero power** (the one policy, everywhere): where a power ``P`` (or, power-normalised, ``P̄``)
is not a finite number > 0 — a path switched off, a silent filtered reference or desired
response, a broken (NaN) record — the raw step is 0, never inf/NaN and never an error: a
silent input leaves the weights where they are whatever μ is. The inverse gives μ_n = 0 there
too, so ``normalized_step(raw_step(μ_n)) = μ_n`` wherever the powers are finite and > 0.

**One number → one μ_n per path** (:meth:`StepSize.of`, the one rule; ``docs/sweeps.md``,
``docs/rig-settings.md``): a mapping ``{sprung, unsprung}`` is taken as given; a single number
is the unsprung path's μ_n, and the sprung path gets

* the same number (:data:`EQUAL`): ``id.mu_normalized`` of a sweep, ``mu_normalized`` of
  ``best.yaml`` (both sections), ``qcar compare``, ``qcar tune``'s identification;
* ``ratio ×`` it, by the sweep's ``control`` section (:meth:`ScalarRule.sweep_control`):
  ``control.mu_ratio_sprung`` (default :data:`DEFAULT_MU_RATIO_SPRUNG` = 0.05), or with
  ``control.mu_ratio_sprung_raw`` the sprung μ_n whose *raw* step is that ratio times the
  unsprung raw step at the run's powers (the thesis' μ_sprung = 2·μ_unsprung).

Per path is per output channel: :class:`StepSize` holds a tuple of values with their channel
names (``("sprung", "unsprung")`` for the quarter car), so a rig of more channels is more
names; the conversion broadcasts over them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

__all__ = ["DEFAULT_MU_RATIO_SPRUNG", "EQUAL", "PATHS", "ScalarRule", "StepSize", "normalized_step", "power_floor",
           "raw_step"]

PATHS = ("sprung", "unsprung")
#: normalised μ_n,sprung / μ_n,unsprung of a sweep's ``control`` section when one number is
#: given without a ratio (≈ the thesis' raw ratio 2 on the thesis plant)
DEFAULT_MU_RATIO_SPRUNG = 0.05


def _xp(*arrays):
    """The array namespace of the inputs (numpy unless one is a JAX array)."""
    for a in arrays:
        ns = getattr(a, "__array_namespace__", None)
        if ns is not None and type(a).__module__.startswith("jax"):
            return ns()
    import numpy

    return numpy


def _select(xp, nlms, if_nlms, otherwise):
    """``if_nlms`` where ``nlms`` (a python bool or a boolean array, traced or not), else ``otherwise``."""
    if isinstance(nlms, bool):
        return xp.asarray(if_nlms) if nlms else otherwise
    return xp.where(xp.asarray(nlms), xp.asarray(if_nlms), otherwise)


def _usable(xp, power):
    """Where a power is a finite number > 0 (the zero-power policy: elsewhere the step is 0)."""
    return xp.isfinite(power) & (power > 0)


def raw_step(mu_n, n_taps, power, normalization_power=None, *, nlms=False):
    """Raw step ``μ = μ_n · [P̄] / (n_taps · power)``; 0 where a power is not finite and > 0; μ_n itself for NLMS.

    Args:
      mu_n: unit-free step(s), any shape (broadcasts), e.g. ``(2,)`` [sprung, unsprung].
      n_taps: filter length L.
      power: mean square of the filter input (the excitation, or the filtered reference f_i).
      normalization_power: ``P̄``, the mean square of the desired response per path, when the
        FxLMS error is power-normalised; None otherwise.
      nlms: the filter is NLMS (μ_n is its step): no conversion. A bool or a boolean array.
    """
    xp = _xp(mu_n, power, normalization_power, nlms)
    p = xp.asarray(power)
    ok = _usable(xp, p)
    if normalization_power is None:
        num = xp.asarray(mu_n) * 1.0
    else:
        pb = xp.asarray(normalization_power)
        ok = ok & _usable(xp, pb)
        num = xp.asarray(mu_n) * xp.where(ok, pb, 0.0)
    safe = xp.where(ok, p, 1.0)
    return _select(xp, nlms, mu_n, xp.where(ok, num / (n_taps * safe), 0.0 * num))


def relative_error_steps(mu_n: float, filtered_power, desired_power):
    """μ_n per error channel of a multi-channel FxLMS whose raw steps are ∝ 1/P̄_o (P̄_o the
    desired's mean square on channel o), the largest μ_n being ``mu_n``: μ_n,o = μ_n · r_o /
    max(r), r_o = P_f,o / P̄_o (``filtered_power`` P_f,o). The update's fixed point (exact
    models) then weighs every channel's *relative* error alike — the multi-channel Wiener
    floor's default weighting (the four-post study's rule, and a full-car sweep's)."""
    import numpy as np

    ratio = np.asarray(filtered_power, float) / np.asarray(desired_power, float)
    return mu_n * ratio / np.max(ratio)


def normalized_step(mu, n_taps, power, normalization_power=None, *, nlms=False):
    """Inverse of :func:`raw_step`: ``μ_n = μ · n_taps · power [/ P̄]`` (0 where a power is not
    finite and > 0); μ for NLMS."""
    xp = _xp(mu, power, normalization_power, nlms)
    p = xp.asarray(power)
    ok = _usable(xp, p)
    out = xp.asarray(mu) * n_taps * xp.where(ok, p, 0.0)
    if normalization_power is not None:
        pb = xp.asarray(normalization_power)
        ok = ok & _usable(xp, pb)
        out = out / xp.where(ok, pb, 1.0)
    return _select(xp, nlms, mu, xp.where(ok, out, 0.0 * out))


def power_floor(power_normalization: Mapping, normalization_power):
    """The absolute envelope floor [G²] of a power-normalisation setting: ``floor`` as given,
    or ``floor_ratio · P̄`` (P̄ the mean square of the desired response per path)."""
    if power_normalization.get("floor_ratio") is not None:
        xp = _xp(normalization_power)
        return power_normalization["floor_ratio"] * xp.asarray(normalization_power)
    return power_normalization["floor"]


# --------------------------------------------------------------------------- one number -> per path
@dataclasses.dataclass(frozen=True)
class ScalarRule:
    """What a single μ_n means for the sprung path (the unsprung path takes the number itself).

    ``sprung_ratio``: μ_n,sprung = sprung_ratio · μ_n. ``sprung_raw_ratio`` (instead): the
    sprung μ_n whose raw step is ``sprung_raw_ratio`` × the unsprung raw step — it depends on
    the powers of the run, so :meth:`StepSize.of` needs them.
    """

    sprung_ratio: float = 1.0
    sprung_raw_ratio: float | None = None

    @classmethod
    def sweep_control(cls, mu_ratio_sprung=None, mu_ratio_sprung_raw=None) -> ScalarRule:
        """The rule of a sweep's ``control`` section: ``mu_ratio_sprung`` (normalised; default
        :data:`DEFAULT_MU_RATIO_SPRUNG`) or ``mu_ratio_sprung_raw`` (raw), not both."""
        if mu_ratio_sprung is not None and mu_ratio_sprung_raw is not None:
            raise ValueError("give mu_ratio_sprung (normalised) or mu_ratio_sprung_raw, not both")
        if mu_ratio_sprung_raw is not None:
            return cls(sprung_raw_ratio=float(mu_ratio_sprung_raw))
        return cls(sprung_ratio=float(DEFAULT_MU_RATIO_SPRUNG if mu_ratio_sprung is None else mu_ratio_sprung))

    @property
    def needs_powers(self) -> bool:
        return self.sprung_raw_ratio is not None


EQUAL = ScalarRule()  # one number: the same μ_n on every path


@dataclasses.dataclass(frozen=True)
class StepSize:
    """Unit-free steps μ_n, one per output channel (``names``; the quarter car: sprung, unsprung).

    ``values`` are finite numbers ≥ 0 (0: that path does not adapt). Build one from what a
    user writes with :meth:`of` (the one scalar → per-path rule) or from raw steps with
    :meth:`from_raw`; :meth:`raw` gives the raw steps on a given run.
    """

    values: tuple[float, ...]
    names: tuple[str, ...] = PATHS

    def __post_init__(self):
        values = tuple(float(v) for v in self.values)
        names = tuple(str(n) for n in self.names)
        if len(values) != len(names) or not names:
            raise ValueError(f"StepSize: {len(values)} values for the {len(names)} channels {list(names)}")
        if len(set(names)) != len(names):
            raise ValueError(f"StepSize: channel names must be distinct, got {list(names)}")
        for n, v in zip(names, values):
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"StepSize: {n}: mu_n must be a finite number >= 0, got {v!r}")
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "names", names)

    # ---- the one rule
    @classmethod
    def of(cls, value, rule: ScalarRule = EQUAL, *, n_taps=None, power=None, normalization_power=None,
           names: Sequence[str] = PATHS) -> StepSize:
        """μ_n per path from a setting: a mapping ``{name: μ_n}`` as given, or one number by ``rule``
        (see the module docstring). A raw-ratio rule needs ``n_taps`` and the powers of the run
        (``power`` and, power-normalised, ``normalization_power``, one per path)."""
        if isinstance(value, StepSize):
            return value
        names = tuple(names)
        if isinstance(value, Mapping):
            if set(value) != set(names):
                raise ValueError(f"mu_normalized: need exactly the keys {list(names)}, got {list(value)}")
            return cls(tuple(value[n] for n in names), names)
        if names != PATHS:
            raise ValueError(f"mu_normalized: one number is defined for the channels {list(PATHS)}; give {list(names)} one by one")
        mu = float(value)
        if not rule.needs_powers:
            return cls((rule.sprung_ratio * mu, mu), names)
        if n_taps is None or power is None:
            raise ValueError("mu_ratio_sprung_raw: the sprung step needs the run's powers (n_taps, power)")
        import numpy as np

        p = np.broadcast_to(np.asarray(power, float), (2,))
        pbar = None if normalization_power is None else np.broadcast_to(np.asarray(normalization_power, float), (2,))
        raw_u = raw_step(mu, n_taps, p[1], None if pbar is None else pbar[1])
        sprung = normalized_step(rule.sprung_raw_ratio * raw_u, n_taps, p[0], None if pbar is None else pbar[0])
        return cls((float(sprung), mu), names)

    @classmethod
    def from_raw(cls, mu, n_taps, power, normalization_power=None, *, nlms=False, names: Sequence[str] = PATHS) -> StepSize:
        """The μ_n of raw steps ``mu`` (one per channel) on a run with these powers."""
        import numpy as np

        mun = np.broadcast_to(np.asarray(normalized_step(np.asarray(mu, float), n_taps, np.asarray(power, float),
                                                          None if normalization_power is None else np.asarray(normalization_power, float),
                                                          nlms=nlms), float), (len(tuple(names)),))
        return cls(tuple(float(v) for v in mun), tuple(names))

    # ---- use
    def raw(self, n_taps, power, normalization_power=None, *, nlms=False):
        """Raw steps ``(n_channels,)`` on a run: :func:`raw_step` of these μ_n (``power``,
        ``normalization_power``: one per channel or one for all; numpy or JAX arrays)."""
        return raw_step(self.array(), n_taps, power, normalization_power, nlms=nlms)

    def array(self):
        """``(n_channels,)`` float64 numpy array of μ_n."""
        import numpy as np

        return np.array(self.values, dtype=float)

    def __getitem__(self, name: str) -> float:
        try:
            return self.values[self.names.index(name)]
        except ValueError:
            raise KeyError(f"no channel {name!r}; channels: {list(self.names)}") from None

    @property
    def sprung(self) -> float:
        return self["sprung"]

    @property
    def unsprung(self) -> float:
        return self["unsprung"]

    def to_mapping(self) -> dict[str, float]:
        """``{name: μ_n}`` (the form ``best.yaml`` writes)."""
        return dict(zip(self.names, self.values))
