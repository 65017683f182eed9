"""The thesis' published numbers, in one place: Tables 3–5 (identification and control, in
simulation and on the rig), the readings of its figures, and the settings of its simulation
study (§5.2, §5.3). ``qcar reproduce`` (:mod:`qcar_jax.studies.reproduce`) sets its simulation
results beside ours; ``qcar calibrate-rig`` (:mod:`qcar_jax.studies.calibrate`) sets the rig's
beside the rig-like plant's.

RMS error % = RMS(error) / RMS(signal) over the converged section; dB = the reduction of the
error power. Paths: ``sprung``, ``unsprung``.
"""

from __future__ import annotations

__all__ = ["CONTROL_SIM", "ID_CONVERGENCE_S", "ID_SIM", "INVERSE_BAND_HZ", "RESONANCES_HZ", "RIG", "SIMULATION_SETTINGS",
           "TABLES", "TABLES_NOTES"]

# Table 3 (simulation, §5.2): the sprung '<1 %' stored as 1.0 (an upper bound); dB read from
# Figs 5-8 / 5-9 ('nearly 60', 'nearly 30')
ID_SIM = {"rms_error_pct": {"unsprung": 2.3, "sprung": 1.0}, "db_reduction": {"unsprung": 30, "sprung": 60}}
# Tables 4 and 5 (simulation, §5.3; the same study for both): dB read from Figs 5-20 / 5-21 ('~22', '~23')
CONTROL_SIM = {"rms_error_pct": {"unsprung": 8.4, "sprung": 7.5}, "db_reduction": {"unsprung": 22, "sprung": 23}}
# the rig (§6.3, §6.4): identification (Table 3) and control on the data low-passed at 15 Hz
# (Table 4) and at 30 Hz (Table 5)
RIG = {
    "id": {"rms_error_pct": {"unsprung": 16.9, "sprung": 9.9}, "db_reduction": {"unsprung": 15, "sprung": 20}},
    "control_15hz": {"rms_error_pct": {"unsprung": 36.2, "sprung": 23.4}, "db_reduction": {"unsprung": 9, "sprung": 13}},
    "control_30hz": {"rms_error_pct": {"unsprung": 34.4, "sprung": 31.1}, "db_reduction": {"unsprung": 10, "sprung": 12}},
}
# Tables 3–5 side by side: {experiment: {sim | rig: RMS error %, sim_db | rig_db: dB}}
TABLES = {
    name: {"sim": dict(sim["rms_error_pct"]), "rig": dict(RIG[name]["rms_error_pct"]),
           "sim_db": dict(sim["db_reduction"]), "rig_db": dict(RIG[name]["db_reduction"])}
    for name, sim in (("id", ID_SIM), ("control_15hz", CONTROL_SIM), ("control_30hz", CONTROL_SIM))
}
TABLES_NOTES = ("Table 3: sprung ID error '<1 %' (stored as 1.0, an upper bound); dB values read "
                "from Figs 5-8, 5-9, 5-20, 5-21 ('nearly 60', 'nearly 30', '~22', '~23'); ID "
                "convergence 'about thirty' / 'up to about fifty' seconds (§5.2.3); the control "
                "convergence time is not stated ('very rapidly').")

ID_CONVERGENCE_S = {"sprung": 30.0, "unsprung": 50.0}  # §5.2.3, read from Figs 5-6 / 5-7
INVERSE_BAND_HZ = [3.0, 60.0]  # Fig 5-23: controller ∗ plant flat within ±1 dB
RESONANCES_HZ = {"sprung": 5.3, "unsprung": 26.0}  # Fig 5-2
# the simulation study's settings (raw μ in the thesis' own, unrecorded, signal units)
SIMULATION_SETTINGS = {
    "id": {"n_taps": 150, "mu": 2e-4, "excitation": "4th-order 60 Hz Butterworth noise"},
    "control": {
        "n_taps": 350,
        "delay": 115,
        "mu": {"sprung": 2.6e-8, "unsprung": 1.3e-8},
        "duration_s": 600.0,
    },
}
