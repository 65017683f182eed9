"""``new_recording:`` in a sweep (issue 18 item 3): prepare on recording A, evaluate on recording B
(another realisation of the same spectrum, or a file), metrics on B in ``new_recording_*`` columns.

References: the one-call algorithms on B, independent of the sweep's batched scan —
:func:`qcar_jax.fxlms.control` from rest with the weights the passes over A left
(control), :func:`qcar_jax.twr.twr_sweep` on B with the same identification (twr) — and B's
signal from :func:`qcar_jax.sweep.signals_np.desired_response` with the seed it names.
"""

import jax.numpy as jnp
import numpy as np
import pytest
import yaml

BASE = """
name: nr-test
stage: STAGE
fs: 1000.0
precision: float64
duration_s: 1.5
plant: {preset: thesis}
id: {n_taps: 32, mu_normalized: 0.2, duration_s: 1.0}
control: {n_taps: 16, delay: 5, mu_normalized: 0.05}
engine: {final_window: 400}
output: {dir: OUT, plots: false}
"""


def _doc(tmp_path, stage, nr):
    doc = yaml.safe_load(BASE.replace("STAGE", stage).replace("OUT", str(tmp_path / stage)))
    doc["new_recording"] = nr
    if stage == "twr":
        del doc["id"]
        doc["twr"] = {"n_iter": 3, "nperseg": 256, "id_duration_s": 1.0}
    return doc


def _desired_b(sweep, seed):
    from qcar_jax.spec.plant import PlantSpec
    from qcar_jax.spec.signals import desired_spec
    from qcar_jax.sweep import signals_np

    return signals_np.desired_response(desired_spec(sweep.config["control"]["desired"]), PlantSpec.from_mapping(sweep.config["plant"]),
                                       seed, 1500, 1000.0)


def _pct(e, d, w=400):
    return 100 * np.sqrt(np.mean(e[-w:] ** 2, axis=0) / np.mean(d[-w:] ** 2, axis=0))


@pytest.mark.parametrize("prepare", [1, 2])
def test_control_prepared_on_a_replicates_b_from_a_s_weights(tmp_path, prepare):
    from qcar_jax import fxlms
    from qcar_jax.sweep import parse_sweep, run_sweep, signals_np

    sweep = parse_sweep(_doc(tmp_path, "control", {"seed": 7, "prepare_playbacks": prepare}))
    res = run_sweep(sweep)
    st, rows = res.stage, res.rows
    tr = st.trace(0)  # A's last pass (the existing columns are A's)
    d_a = tr["desired"]
    d_del = np.concatenate([np.zeros((5, 2)), d_a[:-5]])
    np.testing.assert_allclose([rows["rms_error_pct_sprung"][0], rows["rms_error_pct_unsprung"][0]], _pct(tr["error"], d_del), rtol=1e-9)
    # B by hand: the same seed-0 models and raw steps, from rest, with A's final weights
    d_b = _desired_b(sweep, 7)
    assert not np.allclose(d_b, d_a)
    s = st.signals(st.jobs[0].group)
    plant_ss = signals_np.state_space(tuple(jnp.asarray(m) for m in s["mats"]), 1000.0)
    rb = fxlms.control(jnp.asarray(d_b), plant_ss, jnp.asarray(s["models"]), 16, 5, jnp.asarray(tr["mu"]),
                       w0=jnp.asarray(tr["weights"]))
    want = _pct(np.asarray(rb.error), np.concatenate([np.zeros((5, 2)), d_b[:-5]]))
    got = [rows["new_recording_rms_error_pct_sprung"][0], rows["new_recording_rms_error_pct_unsprung"][0]]
    np.testing.assert_allclose(got, want, rtol=1e-9)
    assert rows["new_recording_rms_error_pct_max"][0] == pytest.approx(max(want), rel=1e-9)


def test_twr_prepared_on_a_replicates_b_with_a_s_identification(tmp_path):
    from qcar_jax import twr
    from qcar_jax.sweep import parse_sweep, run_sweep

    sweep = parse_sweep(_doc(tmp_path, "twr", {}))  # defaults: control.desired's spectrum, seed 0 + 1
    res = run_sweep(sweep)
    st, rows = res.stage, res.rows
    dss, _ = st.signals(0)
    want = twr.twr_sweep([st.cfgs[0]], dss=dss, desired=jnp.asarray(_desired_b(sweep, 1)), metrics_window=400)[0]
    np.testing.assert_allclose([rows["new_recording_rms_error_pct_sprung"][0], rows["new_recording_rms_error_pct_unsprung"][0]],
                               want["rms_error_pct"][-1], rtol=1e-9)
    assert rows["new_recording_rig_time_s"][0] == pytest.approx(3 * 1.5, rel=1e-12)  # B's playbacks, from its first


@pytest.mark.parametrize("stage, nr, message", [
    ("id", {"seed": 3}, "new_recording: applies to stages control and twr"),
    ("control", {"prepare_playbacks": 0}, "new_recording.prepare_playbacks: must be an integer >= 1"),
    ("control", {"sed": 3}, "new_recording.sed: unknown key (did you mean 'seed'?)"),
])
def test_bad_new_recording_keys_name_the_key(tmp_path, stage, nr, message):
    from qcar_jax.spec.schema import SpecError
    from qcar_jax.sweep import parse_sweep

    doc = _doc(tmp_path, stage, nr)
    if stage == "id":
        del doc["duration_s"]
    with pytest.raises(SpecError) as exc:
        parse_sweep(doc)
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_selection_on_recording_b(tmp_path):
    """``metric.name: new_recording_rms_error_pct_max`` selects on B (the row with B's lowest error);
    without new_recording it is refused naming metric.name."""
    from qcar_jax.spec.schema import SpecError
    from qcar_jax.sweep import parse_sweep, run_sweep, write_outputs

    doc = _doc(tmp_path, "control", {"seed": 7, "prepare_playbacks": 1})
    doc["parameters"] = {"control.mu_normalized": {"values": [0.002, 0.05]}}
    doc["metric"] = {"name": "new_recording_rms_error_pct_max"}
    res = run_sweep(parse_sweep(doc))
    b = res.rows["new_recording_rms_error_pct_max"]
    assert b[0] != pytest.approx(b[1], rel=1e-3)
    write_outputs(res, str(tmp_path / "out"), plots=False, log=lambda *a: None)
    import json

    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["selection"]["value"] == pytest.approx(float(np.min(b)), rel=1e-6)
    del doc["new_recording"]
    with pytest.raises(SpecError, match=r"^metric\.name: new_recording_rms_error_pct_max is recording B's"):
        parse_sweep(doc)
