"""``plant.drift`` in a sweep (issue 18 item 2): every stage that simulates the plant sees the
plant of its rig time — the identification record (stage id), FxLMS' plant in the loop (stage
control), each TWR playback (stage twr) — and bad drift keys get compare's one-line errors.

Reference: a per-sample numpy loop written here, over matrices made here — the parameters of
each segment's middle ``p₀·(1 + rel·min(t/T, 1))``, ``scipy.signal.cont2discrete`` (bilinear) and
the rig's one-sample input delay as ``u_{k−1}`` — independent of qcar_jax.sim.drift's code.
"""

import numpy as np
import pytest
import scipy.signal
import yaml

from qcar_jax.common import plant_numpy

FS = 1000.0
DRIFT = {"c_s": -0.5, "k_u": -0.3, "m_s": 0.2, "duration_s": 2.0, "segment_s": 0.25}
BASE = """
name: drift-test
stage: STAGE
fs: 1000.0
precision: float64
plant: {preset: thesis}
id: {n_taps: 32, mu_normalized: 0.2, duration_s: 1.0, validation_s: 0.5}
control: {n_taps: 16, delay: 5, mu_normalized: 0.02}
engine: {final_window: 400}
output: {dir: OUT, plots: false}
"""


def _sweep(tmp_path, stage, drift=DRIFT, extra=None):
    from qcar_jax.sweep import parse_sweep

    doc = yaml.safe_load(BASE.replace("STAGE", stage).replace("OUT", str(tmp_path / stage)))
    if drift is not None:
        doc["plant"]["drift"] = drift
    if stage != "id":
        doc["duration_s"] = 1.5
    if stage == "twr":
        del doc["id"]
        doc["twr"] = {"n_iter": 3, "nperseg": 256, "id_duration_s": 1.0, "overhead_s_per_iteration": 0.3}
    doc.update(extra or {})
    return parse_sweep(doc)


def _mats_at(t):
    """The 4-state discrete plant of the segment holding rig time ``t`` (by hand)."""
    p0 = plant_numpy.thesis_params()
    s = np.floor(t / DRIFT["segment_s"] + 1e-9)
    frac = min((s + 0.5) * DRIFT["segment_s"] / DRIFT["duration_s"], 1.0)
    p = {k: v * (1.0 + DRIFT.get(k, 0.0) * frac) for k, v in p0.items()}
    A, B, C, D, _ = scipy.signal.cont2discrete(plant_numpy.continuous_ss(p), 1.0 / FS, method="bilinear")
    return A, B[:, 0], C, D[:, 0]


def _loop(u, t0):
    """Per-sample numpy loop: y_k = C_s x_k + D_s u_{k−1}, x_{k+1} = A_s x_k + B_s u_{k−1} (s: sample k's segment)."""
    x = np.zeros(4)
    y = np.empty((len(u), 2))
    prev = 0.0
    cache = {}
    for k, uk in enumerate(np.asarray(u, float)):
        t = t0 + k / FS
        key = np.floor(t / DRIFT["segment_s"] + 1e-9)
        if key not in cache:
            cache[key] = _mats_at(t)
        A, B, C, D = cache[key]
        y[k] = C @ x + D * prev
        x = A @ x + B * prev
        prev = uk
    return y


def _close(a, b, rel=1e-9):
    np.testing.assert_allclose(a, b, rtol=0, atol=rel * np.max(np.abs(b)))


def test_identification_record_is_the_drifting_plant_from_rig_time_zero(tmp_path):
    from qcar_jax.sweep import run_sweep

    res = run_sweep(_sweep(tmp_path, "id"))
    tr = res.stage.trace(0)
    want = _loop(tr["input"], 0.0)
    _close(tr["desired"], want)  # float64 segment-wise lfilter vs the per-sample loop: measured ~1e-15
    # and it differs from the constant plant's by far more than the tolerance (the drift acts)
    const = run_sweep(_sweep(tmp_path, "id", drift=None)).stage.trace(0)
    assert np.max(np.abs(const["desired"] - want)) > 1e-2 * np.max(np.abs(want))


def test_fxlms_in_the_loop_sees_the_plant_of_its_time(tmp_path):
    from qcar_jax.sweep import run_sweep

    sweep = _sweep(tmp_path, "control")
    res = run_sweep(sweep)
    tr = res.stage.trace(0)
    t0 = 1.0 + 0.5  # control starts after identification (1 s) and its validation segment (0.5 s)
    _close(tr["response"], _loop(tr["drive"], t0))  # the response is the drifting plant's to the drive
    d_del = np.concatenate([np.zeros((5, 2)), tr["desired"][:-5]])
    _close(tr["error"], d_del - tr["response"])
    # the batched scan (results.csv) runs the same loop: its final-window error equals the trace's
    w = 400
    pct = 100 * np.sqrt(np.mean(tr["error"][-w:] ** 2, axis=0) / np.mean(d_del[-w:] ** 2, axis=0))
    np.testing.assert_allclose([res.rows["rms_error_pct_sprung"][0], res.rows["rms_error_pct_unsprung"][0]], pct, rtol=1e-9)


def test_twr_playbacks_each_see_the_plant_of_their_time(tmp_path):
    from qcar_jax.sweep import run_sweep

    res = run_sweep(_sweep(tmp_path, "twr"))
    tr = res.stage.trace(0)
    t_last = 1.0 + 2 * (1.5 + 0.3)  # identification, then two playbacks (1.5 s + 0.3 s overhead) before the last
    want = _loop(tr["drive"], t_last)
    _close(tr["response"], want)
    w = 400
    d = tr["desired"]
    pct = 100 * np.sqrt(np.mean((d - want)[-w:] ** 2, axis=0) / np.mean(d[-w:] ** 2, axis=0))
    np.testing.assert_allclose([res.rows["rms_error_pct_sprung"][0], res.rows["rms_error_pct_unsprung"][0]], pct, rtol=1e-7)
    np.testing.assert_allclose(tr["twr"]["rig_time_s"], 1.0 + np.arange(1, 4) * 1.8, rtol=1e-12)


def test_a_zero_drift_gives_the_constant_plant_results(tmp_path):
    """The drifting path with every change 0 reproduces the constant (LTI) path."""
    from qcar_jax.sweep import run_sweep

    for stage in ("id", "control"):
        a = run_sweep(_sweep(tmp_path, stage, drift={"c_s": 0.0, "duration_s": 1.0})).rows
        b = run_sweep(_sweep(tmp_path, stage, drift=None)).rows
        for k in ("rms_error_pct_sprung", "rms_error_pct_unsprung"):
            np.testing.assert_allclose(a[k], b[k], rtol=1e-9)


@pytest.mark.parametrize("drift, message", [
    ({"c_z": -0.3, "duration_s": 10}, "plant.drift.c_z: unknown key (did you mean 'c_s'?)"),
    ({"c_s": -1.5, "duration_s": 10}, "plant.drift.c_s: must be a relative change > -1"),
    ({"c_s": -0.3}, "plant.drift.duration_s: "),
    ({"duration_s": 10}, "plant.drift: give at least one of"),
])
def test_bad_drift_keys_name_the_key_in_one_line(tmp_path, capsys, drift, message):
    from qcar_jax.cli import main

    doc = yaml.safe_load(BASE.replace("STAGE", "id").replace("OUT", str(tmp_path / "o")))
    doc["plant"]["drift"] = drift
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(doc))
    assert main(["sweep", str(f), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert f"{f}: {message}" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()

