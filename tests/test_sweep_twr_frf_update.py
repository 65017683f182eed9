"""``twr.frf_update`` in a sweep's ``stage: twr`` (issue 18): the FRF re-estimated from each
playback, the one update ``qcar compare`` runs (:func:`qcar_jax.sim.drift.twr_playbacks`), read
from the one home of the setting (:class:`qcar_jax.spec.twr.TwrSettings`).

Reference: the compare's scenario runner's calls made here by hand — ``scenarios.Rig`` (the
compare's rig: its own JAX discretisation), ``twr_identify`` then ``twr_playbacks`` from the end
of identification (with ``new_recording``: ``prepare_playbacks`` playbacks of A, then B from the
FRF they leave, as ``studies.compare.run_scenario_case``) — against the sweep's rows (float64).
"""

import numpy as np
import pytest
import yaml

from qcar_jax.common import plant_numpy

FS = 1000.0
DRIFT = {"c_s": -0.5, "k_u": -0.3, "duration_s": 4.0, "segment_s": 0.5}
TWR = {"n_iter": 2, "nperseg": 256, "id_duration_s": 1.0, "overhead_s_per_iteration": 0.3, "update_min_coherence": 0.8}
BASE = """
name: frf-update
stage: twr
fs: 1000.0
precision: float64
duration_s: 1.5
plant: {preset: thesis}
engine: {final_window: 400}
output: {dir: OUT, plots: false}
"""


def _sweep(tmp_path, name, drift=None, twr=None, extra=None):
    from qcar_jax.sweep import parse_sweep

    doc = yaml.safe_load(BASE.replace("OUT", str(tmp_path / name)))
    if drift is not None:
        doc["plant"]["drift"] = drift
    doc["twr"] = {**TWR, **(twr or {})}
    doc.update(extra or {})
    return parse_sweep(doc)


def _direct(stage, cfg, drift, desired, desired_b=None, prep=0):
    """The compare's scenario calls: ``(rms % of the last playback (2,), rig times (n_iter,))``."""
    from qcar_jax import plant
    from qcar_jax.spec.drift import check_drift
    from qcar_jax.studies import scenarios
    from qcar_jax.sim import drift as sim_drift

    rig = scenarios.Rig(plant.QuarterCarParams(**plant_numpy.thesis_params()), FS, "tustin",
                        drift=None if drift is None else check_drift(dict(drift), "plant.drift"), input_delay=1)
    est, _, _ = sim_drift.twr_identify(rig, cfg)
    t0 = cfg.id_duration_s
    if prep:
        pa = scenarios.twr_playbacks(rig, desired, est, cfg, t0=t0, n_iter=prep)
        est, t0 = pa["frf"], float(pa["rig_time_s"][-1])
    r = scenarios.twr_playbacks(rig, desired if desired_b is None else desired_b, est, cfg, t0=t0, n_iter=cfg.n_iter,
                                metrics_window=400)
    return r["rms_error_pct"][-1], r["rig_time_s"] - (t0 if prep else 0.0)


def _row(rows, i, prefix=""):
    return np.array([rows[f"{prefix}rms_error_pct_sprung"][i], rows[f"{prefix}rms_error_pct_unsprung"][i]])


def test_sweep_rows_with_frf_update_equal_the_compare_scenario_runs_on_a_drifting_rig_and_a_new_recording(tmp_path):
    from qcar_jax.sweep import run_sweep

    res = run_sweep(_sweep(tmp_path, "drift", drift=DRIFT, twr={"frf_update": True}, extra={"new_recording": {"prepare_playbacks": 1}}))
    st = res.stage
    d_a, d_b = np.asarray(st.signals(0)[1], float), np.asarray(st.desired_b(0), float)
    (cfg,) = st.cfgs
    assert cfg.frf_update and cfg.update_min_coherence == 0.8
    pct, times = _direct(st, cfg, DRIFT, d_a)
    np.testing.assert_allclose(_row(res.rows, 0), pct, rtol=1e-9)
    np.testing.assert_allclose(res.rows["rig_time_s"][0], times[-1], rtol=1e-12)
    pct_b, times_b = _direct(st, cfg, DRIFT, d_a, d_b, prep=1)
    np.testing.assert_allclose(_row(res.rows, 0, "new_recording_"), pct_b, rtol=1e-9)
    np.testing.assert_allclose(res.rows["new_recording_rig_time_s"][0], times_b[-1], rtol=1e-12)


def test_frf_update_on_a_constant_plant_runs_one_by_one_beside_the_vectorised_configurations(tmp_path):
    from qcar_jax import twr
    from qcar_jax.sweep import run_sweep

    res = run_sweep(_sweep(tmp_path, "const", twr={"alpha": 0.7}, extra={"parameters": {"twr.frf_update": {"values": [False, True]}}}))
    st = res.stage
    d = np.asarray(st.signals(0)[1], float)
    pct, _ = _direct(st, st.cfgs[1], None, d)
    np.testing.assert_allclose(_row(res.rows, 1), pct, rtol=1e-9)
    # the update acts (unsprung: TWR's reference path) though the plant is constant: the FRF of the
    # playbacks replaces the identified one
    assert res.rows["rms_error_pct_unsprung"][1] != pytest.approx(res.rows["rms_error_pct_unsprung"][0], rel=1e-6)
    # the other configuration is twr_sweep's (vectorised), which refuses an FRF update itself
    dss, dj = st.signals(0)
    with pytest.raises(ValueError, match=r"^configs\[0\]\.frf_update: twr_sweep iterates on the identified FRF only"):
        twr.twr_sweep([st.cfgs[1]], dss=dss, desired=dj)


@pytest.mark.parametrize("twr, message", [
    ({"frf_update": "yes"}, r"^twr\.frf_update: must be true or false"),
    ({"update_min_coherence": 1.5}, r"^twr\.update_min_coherence: must be"),
])
def test_bad_frf_update_values_name_the_key(tmp_path, twr, message):
    from qcar_jax.spec.schema import SpecError

    with pytest.raises(SpecError, match=message):
        _sweep(tmp_path, "bad", twr=twr)
