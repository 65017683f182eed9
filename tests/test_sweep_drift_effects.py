"""``plant.drift`` with ``plant.effects`` in a sweep (issue 18): the rig-like plant's quarter car
drifts over rig time from the start of identification, per drift segment, the rig state carried
across segment edges — the identification record (stage id), FxLMS' plant in the loop (stage
control) and each TWR playback (stage twr, which runs on the rig-like plant too).

Reference: the numpy port of the rig-like plant (:class:`qcar_jax.common.effects_numpy.NumpyRigPlant`,
a per-sample python loop, float64) with its parameters switched per segment by hand (each
segment's middle value ``p₀·(1 + rel·min(t/T, 1))``), fed the sensor noise of the sweep's stream
(``normal(fold_in(PRNGKey(seed), stream), (n, 2))``); the closed loop: the open-loop replay of
the drive FxLMS applied.
"""

import jax
import numpy as np
import yaml

from qcar_jax.common.effects_numpy import NumpyRigPlant

FS = 1000.0
SEG = 0.25
DRIFT = {"k_s": 0.4, "c_s": -0.5, "duration_s": 2.0, "segment_s": SEG}
BASE = """
name: drift-effects
stage: STAGE
fs: 1000.0
precision: float64
seed: 4
plant: {preset: thesis, effects: {preset: rig-like, substeps: 2}}
id: {n_taps: 32, mu_normalized: 0.2, duration_s: 1.0, validation_s: 0.25}
control: {n_taps: 16, delay: 5, mu_normalized: 0.02}
engine: {final_window: 400}
output: {dir: OUT, plots: false}
"""


def _sweep(tmp_path, stage, drift=DRIFT):
    from qcar_jax.sweep import parse_sweep

    doc = yaml.safe_load(BASE.replace("STAGE", stage).replace("OUT", str(tmp_path / stage)))
    if drift is not None:
        doc["plant"]["drift"] = drift
    if stage != "id":
        doc["duration_s"] = 1.0
    if stage == "twr":
        del doc["id"]
        # every record starts on a segment edge (0, 1.0, 2.25 s): one compiled segment length (250 samples)
        doc["twr"] = {"n_iter": 2, "nperseg": 256, "id_duration_s": 1.0, "overhead_s_per_iteration": 0.25}
    return parse_sweep(doc)


def _port_response(sweep, u, t0, stream, drifting=True, noise=None):
    """The numpy port, its quarter car switched per drift segment, the sweep's noise stream (or ``noise``)."""
    from qcar_jax.sim.effects import rig_of_plant
    from qcar_jax.spec.plant import PlantSpec

    qc, eff = rig_of_plant(PlantSpec.from_mapping(sweep.config["plant"]))
    if noise is None:
        noise = np.asarray(jax.random.normal(jax.random.fold_in(jax.random.PRNGKey(4), stream), (len(u), 2), jax.numpy.float64))
    port = NumpyRigPlant(qc, eff, FS, noise=noise)
    out = []
    for k, uk in enumerate(np.asarray(u, float)):
        s = np.floor((t0 + k / FS) / SEG + 1e-9)
        frac = min((s + 0.5) * SEG / DRIFT["duration_s"], 1.0) if drifting else 0.0
        q = qc.replace(k_s=qc.k_s * (1 + DRIFT["k_s"] * frac), c_s=qc.c_s * (1 + DRIFT["c_s"] * frac))
        port.p = tuple(float(getattr(q, k)) for k in ("m_s", "m_u", "k_s", "k_u", "c_s"))
        out.append(port.step(float(uk)))
    return np.array(out)


def _close(a, b, rel=1e-6):
    np.testing.assert_allclose(a, b, rtol=0, atol=rel * np.max(np.abs(b)))


def test_identification_record_on_the_drifting_rig_like_plant_is_the_port_switched_per_segment(tmp_path):
    from qcar_jax.sweep import run_sweep

    res = run_sweep(_sweep(tmp_path, "id"))
    tr = res.stage.trace(0)
    want = _port_response(res.stage.sweep, tr["input"], 0.0, stream=2)  # STREAM_ID_NOISE
    _close(tr["desired"], want)
    # the drift acts: the constant rig-like plant's record differs by far more than the tolerance
    const = _port_response(res.stage.sweep, tr["input"], 0.0, stream=2, drifting=False)
    assert np.max(np.abs(const - want)) > 1e-2 * np.max(np.abs(want))


def test_fxlms_on_the_drifting_rig_like_plant_sees_the_plant_of_its_time(tmp_path):
    from qcar_jax.sweep import run_sweep

    res = run_sweep(_sweep(tmp_path, "control"))
    tr = res.stage.trace(0)
    t0 = 1.0 + 0.25  # control starts after identification (1 s) and its validation segment (0.25 s)
    _close(tr["response"], _port_response(res.stage.sweep, tr["drive"], t0, stream=3))  # STREAM_CONTROL_NOISE
    d_del = np.concatenate([np.zeros((5, 2)), tr["desired"][:-5]])
    _close(tr["error"], d_del - tr["response"])
    w = 400
    pct = 100 * np.sqrt(np.mean(tr["error"][-w:] ** 2, axis=0) / np.mean(d_del[-w:] ** 2, axis=0))
    np.testing.assert_allclose([res.rows["rms_error_pct_sprung"][0], res.rows["rms_error_pct_unsprung"][0]], pct, rtol=1e-9)


def test_twr_playbacks_on_the_drifting_rig_like_plant_see_the_plant_and_noise_of_their_time(tmp_path):
    from qcar_jax.sweep import run_sweep

    res = run_sweep(_sweep(tmp_path, "twr"))
    st = res.stage
    tr = st.trace(0)
    n = tr["drive"].shape[0]
    t_last = 1.0 + 1 * (1.0 + 0.25)  # identification (1 s), then one playback (1 s + 0.25 s overhead) before the last
    noise = np.asarray(st.playback_rig(0).noise(t_last, n), float)  # the rig-time noise (tests/test_compare_rig_like.py)
    want = _port_response(st.sweep, tr["drive"], t_last, None, noise=noise)
    _close(tr["response"], want)
    w = 400
    d = tr["desired"]
    pct = 100 * np.sqrt(np.mean((d - want)[-w:] ** 2, axis=0) / np.mean(d[-w:] ** 2, axis=0))
    np.testing.assert_allclose([res.rows["rms_error_pct_sprung"][0], res.rows["rms_error_pct_unsprung"][0]], pct, rtol=1e-6)
    np.testing.assert_allclose(tr["twr"]["rig_time_s"], 1.0 + np.arange(1, 3) * 1.25, rtol=1e-12)
