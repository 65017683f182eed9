"""``best.yaml`` of a selected configuration: its settings as :class:`~qcar_jax.spec.rig_settings.RigSettings`.

The one builder for ``qcar sweep`` (either stage) and ``qcar tune``: the ``id`` section becomes
``identification``, the ``control`` section ``control``; the file itself is written by
``RigSettings.dump`` (``to_rig``), which checks it. What the schema cannot carry is said in
``notes`` and written as close as possible (docs/rig-settings.md, "How a sweep fills it").
"""

from __future__ import annotations

import datetime

from qcar_jax.spec import schedules
from qcar_jax.spec.rig_settings import (
    ControlSettings,
    Excitation,
    Filter,
    IdSettings,
    PowerNormalization,
    Provenance,
    RigSettings,
    TunedAt,
)
from qcar_jax.spec.stepsize import ScalarRule, StepSize
from qcar_jax.sweep.config import run_length

__all__ = ["DEFAULT_EXCITATION", "control_rule", "provenance", "rig_settings", "rig_validation_settings"]

# what a recorded-file excitation becomes (the rig excites with shaped noise)
DEFAULT_EXCITATION = Excitation((Filter(4, 60.0),), 0.05)


def control_rule(c: dict) -> ScalarRule:
    """The scalar → per-path rule of a validated ``control`` section (its ``mu_ratio_sprung`` /
    ``mu_ratio_sprung_raw``; :meth:`qcar_jax.spec.stepsize.StepSize.of`)."""
    return ScalarRule.sweep_control(c.get("mu_ratio_sprung"), c.get("mu_ratio_sprung_raw"))


def _excitation(exc: dict) -> Excitation:
    return Excitation(tuple(Filter(f["order"], f["cutoff_hz"], f.get("btype")) for f in exc["filters"]), exc["rms"])


def rig_validation_settings(idc: dict) -> dict:
    """``identification.validation_s`` / ``validation_excitation`` from a validated ``id`` section
    (a recorded validation file has no rig form: None = the excitation's shaping)."""
    v = idc["validation_excitation"]
    return {"validation_s": float(idc["validation_s"]),
            "validation_excitation": None if v is None or "file" in v else _excitation(v)}


def provenance(name: str, sha256: str) -> Provenance:
    from qcar_jax import __version__

    return Provenance(name, sha256, __version__, datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"))


def rig_settings(s: dict, *, provenance: Provenance, notes: list, control_step: StepSize | None = None,
                 tuned_at: TunedAt | None = None, metrics: dict | None = None) -> RigSettings:
    """``best.yaml`` of one configuration ``s`` (a validated sweep configuration: ``fs``, ``id``,
    ``control``, ``duration_s``).

    ``control_step``: the control μ_n per path as run (a raw-ratio rule resolved with the run's
    powers); None: ``control.mu_normalized`` by the section's rule. ``notes`` gets what the
    schema cannot carry."""
    fs = float(s["fs"])
    idc, c = s["id"], s["control"]
    exc = idc["excitation"]
    if "file" in exc:
        notes.append("id.excitation is a recorded file; best.yaml's identification.excitation uses the default "
                     "shaped noise (4th-order 60 Hz, rms 0.05 m/s), since the rig runner excites with shaped noise")
        excitation = DEFAULT_EXCITATION
    else:
        excitation = _excitation(exc)
    if idc["mu_schedule"] != "constant":
        notes.append("id.mu_schedule has no rig-settings field; best.yaml's identification runs at constant mu_normalized")
    ident = IdSettings(excitation, int(idc["n_taps"]), StepSize.of(idc["mu_normalized"]), bool(idc["normalized"]),
                       float(idc["leakage"]), run_length(idc["duration_s"], exc, fs, 60.0) / fs,
                       **rig_validation_settings(idc))
    if control_step is None:
        rule = control_rule(c)
        if rule.needs_powers:  # stage id: no control run, no filtered-reference powers
            notes.append("control.mu_ratio_sprung_raw needs the filtered-reference powers of a control run; best.yaml's "
                         f"control.mu_normalized.sprung uses the normalised ratio {ScalarRule.sweep_control().sprung_ratio:g}")
            rule = ScalarRule.sweep_control()
        control_step = StepSize.of(c["mu_normalized"], rule)
    pn = c["power_normalization"]
    ref = c["reference"] if isinstance(c["reference"], str) else tuple(float(w) for w in c["reference"])
    ctrl = ControlSettings(
        int(c["n_taps"]), int(c["delay"]), control_step, c["variant"], ref,
        schedules.rig_form(c["mu_schedule"], "control.mu_schedule"), float(c["leakage"]),
        None if pn is None else PowerNormalization(**{k: float(v) for k, v in pn.items() if v is not None}),
        None if c["drive_limit"] is None else float(c["drive_limit"]), c.get("init", "zeros"), c.get("init_file"))
    return RigSettings(fs, ident, ctrl, tuned_at, metrics, provenance)
