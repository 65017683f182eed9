"""A digital twin's parameters (numpy only, no JAX): the identifiable combinations of the
quarter car, the box a fitted parameter is kept in, and plants drawn from a twin's uncertainty.

``qcar fit-rig`` (:mod:`qcar_jax.studies.fit_rig`) fits the four ratios :data:`LINEAR_RATIOS`
(the common scale is fixed: ``fit.fix`` of the twin) and the rig effects, each kept in
:func:`parameter_bounds`; ``plant.variants: {from_twin: N}`` (:mod:`qcar_jax.spec.plant`) draws
N plants with :func:`draw_variants` for the sweep's ``aggregate: robust``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

__all__ = ["FITTED_EFFECTS", "LINEAR_RATIOS", "draw_variants", "drawn_parameters", "linear_params", "parameter_bounds"]

LINEAR_RATIOS = ("k_s/m_s", "c_s/m_s", "m_u/m_s", "k_u/m_s")  # what the data determine [1/s², 1/s, -, 1/s²]
#: the effect parameters ``qcar fit-rig`` may fit (log-parameters, with a std when fitted)
FITTED_EFFECTS = ("actuator_hz", "actuator_zeta", "actuator_velocity_limit", "friction_n", "damper_asymmetry",
                  "spring_cubic", "tire_preload_scale", "highpass_hz", "lowpass_hz")


def parameter_bounds(name: str, fs: float, start: float) -> tuple[float, float]:
    """The box a fitted parameter is kept in [its unit]: physically plausible, and where the RK4
    integration and the sensor filters stay well defined (``lowpass_hz`` below fs/2); a ratio
    within a factor 10 of ``start``."""
    if name in LINEAR_RATIOS:
        return start / 10.0, start * 10.0
    return {
        "actuator_hz": (5.0, 0.4 * fs),
        "actuator_zeta": (0.05, 5.0),
        "actuator_velocity_limit": (0.01, 100.0),
        "friction_n": (1e-3, 1e4),
        "damper_asymmetry": (1e-4, 0.95),
        "spring_cubic": (1e-2, 1e6),
        "tire_preload_scale": (0.05, 20.0),
        "highpass_hz": (1e-3, 0.1 * fs),
        "lowpass_hz": (1.0, 0.45 * fs),
    }[name]


def linear_params(ratios: Mapping, fix) -> dict:
    """m_s, m_u, k_s, k_u, c_s [SI] of the four ratios and the fixed scale ``fix = (name, value)``
    (works on numpy and traced values)."""
    a, b, mu, q = (ratios[k] for k in LINEAR_RATIOS)
    name, value = fix
    m_s = {"total_mass": value / (1.0 + mu), "m_s": value, "m_u": value / mu, "k_s": value / a,
           "k_u": value / q, "c_s": value / b}[name]
    return {"m_s": m_s, "m_u": mu * m_s, "k_s": a * m_s, "k_u": q * m_s, "c_s": b * m_s}


def drawn_parameters(uncertainty: Mapping, held=()) -> list[str]:
    """The twin's parameters a variant draws: the four ratios and the fitted effect values that
    carry a finite std (in the twin's ``uncertainty``), less ``held``. Everything else — what
    the fit fixed, the delay, the noise floor, the model constants — is held at the twin's."""
    out = []
    for name in (*LINEAR_RATIOS, *FITTED_EFFECTS):
        u = uncertainty.get(name)
        if name in held or not isinstance(u, Mapping):
            continue
        std = u.get("std")
        if isinstance(std, (int, float)) and not isinstance(std, bool) and math.isfinite(std) and std >= 0:
            out.append(name)
    return out


def draw_variants(twin: Mapping, n: int, seed: int, held=()) -> list[dict]:
    """``n`` plant mappings (the sweep's ``plant:`` schema, not yet validated) drawn from the
    twin document ``twin`` (a ``qcar-twin/1`` mapping: ``plant``, ``uncertainty``, ``fit.fix``,
    ``fit.fs``).

    Each drawn parameter (:func:`drawn_parameters`) is Gaussian, mean the twin's value, std the
    twin's std, independent of the others (the twin holds per-parameter stds, not their
    covariance), clipped to :func:`parameter_bounds`; m_s ... c_s follow from the drawn ratios
    and the twin's fixed scale (``fit.fix``), so e.g. a fixed total mass stays exact. Draws of
    ``numpy.random.default_rng(seed)``, one vector per variant in order. Raises ValueError
    (naming the twin's key) when the document lacks what a draw needs."""
    plant, unc, fit = twin.get("plant"), twin.get("uncertainty"), twin.get("fit")
    if not isinstance(plant, Mapping) or not isinstance(unc, Mapping) or not isinstance(fit, Mapping):
        raise ValueError("the twin file needs plant:, uncertainty: and fit: (as qcar fit-rig writes them)")
    fix = fit.get("fix")
    if not isinstance(fix, Mapping) or len(fix) != 1:
        raise ValueError("fit.fix: the twin file must name the one fixed scale, e.g. {total_mass: 285.8}")
    fix = next(iter(fix.items()))
    fs = float(fit.get("fs", 1000.0))
    names = drawn_parameters(unc, held)
    if not all(k in names or k in held for k in LINEAR_RATIOS):
        missing = [k for k in LINEAR_RATIOS if k not in names and k not in held]
        raise ValueError(f"uncertainty.{missing[0]}: the twin file must give the value and std of the four ratios {list(LINEAR_RATIOS)}")
    value = {k: float(unc[k]["value"]) for k in names}
    std = {k: float(unc[k]["std"]) for k in names}
    ratios0 = {k: float(unc[k]["value"]) for k in LINEAR_RATIOS}
    lo = np.array([parameter_bounds(k, fs, value[k])[0] for k in names])
    hi = np.array([parameter_bounds(k, fs, value[k])[1] for k in names])
    mean = np.array([value[k] for k in names])
    sd = np.array([std[k] for k in names])
    rng = np.random.default_rng(seed)
    effects0 = dict(plant.get("effects") or {})
    out = []
    for _ in range(int(n)):
        x = np.clip(mean + sd * rng.standard_normal(len(names)), lo, hi)
        vals = dict(zip(names, (float(v) for v in x)))
        ratios = {k: vals.get(k, ratios0[k]) for k in LINEAR_RATIOS}
        variant = {k: v for k, v in plant.items() if k not in ("m_s", "m_u", "k_s", "k_u", "c_s", "zeta", "effects", "twin", "variants")}
        variant.update({k: float(v) for k, v in linear_params(ratios, fix).items()}, preset=None)
        if effects0:
            variant["effects"] = {**effects0, **{k: v for k, v in vals.items() if k in FITTED_EFFECTS}}
        out.append(variant)
    return out
