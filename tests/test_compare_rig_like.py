"""qcar compare on the rig-like plant (issue 18): plant.effects / plant.twin in a compare file.

The compare's rig-like rig (:class:`qcar_jax.studies.scenarios.EffectsRig`) against independent
references: the numpy port of the rig-like plant (:class:`qcar_jax.common.effects_numpy.NumpyRigPlant`,
a per-sample python loop) for the open-loop response, and open-loop replay of the drive FxLMS
applied for the closed loop; bad effects / twin keys are one-line errors naming the key; a
--quick run with a rig-like case writes its row.
"""

import copy
import json

import jax
import numpy as np
import pytest
import yaml

from qcar_jax import plant
from qcar_jax.common.effects_numpy import NumpyRigPlant
from qcar_jax.sim.effects import RigEffects, simulate_rig
from qcar_jax.spec.schema import SpecError
from qcar_jax.studies import compare, scenarios

FS = 1000.0
QC = plant.QuarterCarParams.thesis()


def _drive(n, seed=3, cutoff=40.0, rms=0.05):
    from qcar_jax import signals

    return np.asarray(signals.band_limited_noise(jax.random.PRNGKey(seed), n, [{"order": 4, "cutoff_hz": cutoff}], rms, FS), float)


@pytest.fixture(scope="module")
def rig():
    return scenarios.EffectsRig(QC, RigEffects.rig_like(), FS, jax.random.PRNGKey(11), noise_block_s=0.25)


def _drift(**rel):
    return scenarios.check_drift({**rel, "duration_s": 2.0, "segment_s": 0.25}, "plant.drift")


def test_a_drifting_rig_like_plant_without_effects_is_the_drifting_linear_rig():
    """Ideal effects (the linear plant): the drifting rig-like rig equals the drifting linear
    :class:`scenarios.Rig` (tested against per-sample numpy loops), segment for segment."""
    drift = _drift(c_s=-0.3, k_u=-0.2)
    ideal = scenarios.EffectsRig(QC, RigEffects.ideal(), FS, jax.random.PRNGKey(0), drift=drift)
    lin = scenarios.Rig(QC, FS, "tustin", drift=drift)
    u = _drive(1200, seed=5)
    t0 = 0.3  # the record crosses five segment edges
    y = np.asarray(ideal.simulate(u, t0), float)
    ref = np.asarray(lin.simulate(u, t0), float)
    scale = np.max(np.abs(ref))
    np.testing.assert_allclose(y, ref, rtol=0, atol=2e-5 * scale)
    still = np.asarray(scenarios.Rig(QC, FS, "tustin").simulate(u, t0), float)
    assert np.max(np.abs(still - ref)) > 1e-2 * scale  # the drift is there to be followed


def test_a_drifting_rig_like_plant_runs_each_segment_with_its_parameters_and_fxlms_closes_the_loop_through_it(rig):
    drift = _drift(k_s=0.4, c_s=-0.3)
    dr = scenarios.EffectsRig(QC, RigEffects.rig_like(), FS, rig.key, noise_block_s=0.25, drift=drift)
    n, t0 = 500, 1.0  # two segments (edge at 1.25 s), equal lengths: one compiled chunk shape
    u = _drive(n, seed=7)
    y = np.asarray(dr.simulate(u, t0), float)
    noise = np.asarray(dr.noise(t0, n), float)
    # by hand: the numpy port, its parameters switched at 1.25 s (each segment's middle value)
    port = NumpyRigPlant(QC, RigEffects.rig_like(), FS, noise=noise)
    ys = []
    for k in range(n):
        t = t0 + k / FS
        s = np.floor(t / 0.25 + 1e-9)
        frac = min((s + 0.5) * 0.25 / 2.0, 1.0)
        q = QC.replace(k_s=QC.k_s * (1 + 0.4 * frac), c_s=QC.c_s * (1 - 0.3 * frac))
        port.p = tuple(float(getattr(q, k)) for k in ("m_s", "m_u", "k_s", "k_u", "c_s"))  # the port's parameters
        ys.append(port.step(float(u[k])))
    ys = np.array(ys)
    scale = np.max(np.abs(ys))
    np.testing.assert_allclose(y, ys, rtol=0, atol=1e-5 * scale)
    assert np.max(np.abs(y - np.asarray(rig.simulate(u, t0), float))) > 1e-2 * scale
    # FxLMS on it: the closed-loop response equals the open-loop replay of the drive it applied
    d = y  # a record to replicate (n, 2) [G]
    models = np.asarray(plant.impulse_response(dr.plant0, 100), float).T
    w, e, resp, drv = scenarios.fxlms_adapt(dr, d, models, 32, 8, np.array([1e-3, 3e-3]), t0=t0, return_drive=True, block_s=0.25)
    replay = np.asarray(dr.simulate(drv, t0), float)
    np.testing.assert_allclose(resp, replay, rtol=0, atol=1e-5 * np.max(np.abs(replay)))
    assert np.all(np.isfinite(w)) and np.max(np.abs(w)) > 0


def test_rig_like_response_equals_the_numpy_port_and_chunks_join(rig):
    n, t0 = 1200, 3.1234  # starts inside a noise block: the noise is a function of rig time (n: the next test's, one compile)
    u = _drive(n)
    y = np.asarray(rig.simulate(u, t0), float)
    noise = np.asarray(rig.noise(t0, n), float)
    port = NumpyRigPlant(QC, RigEffects.rig_like(), FS, noise=noise)
    y_np = np.array([port.step(float(v)) for v in u])
    scale = np.max(np.abs(y_np))
    assert scale > 0.1 and np.std(noise) > 0.9  # a real drive, real noise
    np.testing.assert_allclose(y, y_np, rtol=0, atol=1e-6 * scale)  # float32 / float64 JAX vs numpy float64
    # two chunks with the state carried: the same response and the same noise (rig time, not call order)
    a = n // 2
    y1, s1 = rig.simulate(u[:a], t0, return_state=True)
    y2 = rig.simulate(u[a:], t0 + a / FS, x0=s1)
    np.testing.assert_allclose(np.concatenate([np.asarray(y1), np.asarray(y2)]), y, rtol=0, atol=1e-6 * scale)
    np.testing.assert_array_equal(np.asarray(rig.noise(t0 + a / FS, n - a)), noise[a:])
    # another rig time, other noise: what the sensors read at rest is that noise through the sensor chain
    y0 = np.asarray(rig.simulate(np.zeros(n), 100.0), float)
    ref = np.asarray(simulate_rig(QC, RigEffects.rig_like(), np.zeros(n), FS, noise=np.asarray(rig.noise(100.0, n))), float)
    np.testing.assert_allclose(y0, ref, rtol=0, atol=1e-9)
    assert 0.5e-3 < np.std(y0[200:, 0]) < 5e-3  # 0.005 G white noise through the 100 Hz low-pass (≈ 0.45×)


def test_fxlms_on_the_rig_like_rig_is_the_rig_in_the_loop(rig):
    """The closed loop's response is the rig-like plant's response to the drive it applied
    (replayed open loop through :meth:`EffectsRig.simulate` at the same rig time), and it equals
    :func:`qcar_jax.sim.loop.control_on_rig` (one scan from rest) though run in blocks."""
    from qcar_jax import lms
    from qcar_jax.sim.loop import control_on_rig

    n, t0 = 1200, 7.0
    d = np.asarray(plant.simulate(rig.plant0, jax.numpy.asarray(_drive(n, seed=5, cutoff=20.0))), float)
    x = _drive(n, seed=6, cutoff=200.0)
    models = np.asarray(lms.identify_plant(x, rig.simulate(x, 0.0), np.array([0.01, 0.01]), 64).weights, float)
    mu = np.array([2e-3, 2e-3])
    w, e, y, u = scenarios.fxlms_adapt(rig, d, models, 48, 12, mu, t0=t0, variant="modified", block_s=0.6, return_drive=True)
    assert np.all(np.isfinite(e)) and np.std(u) > 1e-3
    y_open = np.asarray(rig.simulate(u, t0), float)
    scale = np.max(np.abs(y_open))
    np.testing.assert_allclose(y, y_open, rtol=0, atol=1e-5 * scale)
    dd = np.concatenate([np.zeros((12, 2)), d[:-12]])
    np.testing.assert_allclose(e, dd - y, rtol=0, atol=1e-5 * scale)
    ref = control_on_rig(jax.numpy.asarray(d), QC, RigEffects.rig_like(), jax.numpy.asarray(models), 48, 12, jax.numpy.asarray(mu),
                         fs=FS, variant="modified", noise=rig.noise(t0, n))
    np.testing.assert_allclose(y, np.asarray(ref.response), rtol=0, atol=1e-5 * scale)
    np.testing.assert_allclose(w, np.asarray(ref.weights), rtol=1e-4, atol=1e-6 * np.max(np.abs(w)))


BASE = {
    "schema": "qcar-compare/1",
    "name": "rl",
    # identification, validation and records all 1 s: one signal length, so the run's many small
    # jitted / eager ops compile once per shape, not once per length
    "identification": {"excitation": {"filters": [{"order": 4, "cutoff_hz": 200.0}], "rms": 0.05}, "duration_s": 1.0, "validation_s": 1.0},
    "window_s": 0.5,
    "fxlms": {"id": {"n_taps": 100, "mu_normalized": 0.5}, "passes": 2,
              "variants": [{"label": "warm", "variant": "modified", "n_taps": 60, "delay": 20, "mu_normalized": 0.05, "init": "wiener"}]},
    "twr": {"common": {"nperseg": 512, "n_iter": 2, "band_hz": [0.5, 100.0]}, "variants": [{"label": "TWR"}]},
    "cases": [{"name": "lin", "desired": {"generate": {"duration_s": 1.0, "seed": 1, "fade_s": 0.1}}},
              {"name": "rl", "desired": {"generate": {"duration_s": 1.0, "seed": 1, "fade_s": 0.1}}, "plant": {"effects": "rig-like"}}],
}


def _load_error(tmp_path, raw) -> SpecError:
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump(raw))
    with pytest.raises(SpecError) as e:
        compare.load(str(f))
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{f}: {e.value.path}: "), msg
    return e.value


@pytest.mark.parametrize("where, value, key, words", [
    (("cases", 1, "plant", "effects"), {"preset": "rig-like", "frction_n": 3}, "cases[1].plant.effects.frction_n",
     "did you mean 'friction_n'"),
    (("cases", 1, "plant", "effects"), {"preset": "rig-lik"}, "cases[1].plant.effects.preset", "must be one of"),
    (("cases", 1, "plant", "effects"), 3, "cases[1].plant.effects", "must be a preset name"),
    (("plant", "effects"), {"preset": "rig-like", "noise_rms_g": -1}, "plant.effects.noise_rms_g", "noise_rms_g"),
    (("cases", 1, "plant", "twin"), "nope.yaml", "cases[1].plant.twin", "no such twin file"),
    (("plant", "twin"), "bad_twin.yaml", "plant.twin", "not a twin file"),
    (("cases", 1, "plant", "drift"), {"c_z": -0.1, "duration_s": 10.0}, "cases[1].plant.drift.c_z", "did you mean 'c_s'"),
    (("cases", 1, "fxlms"), {"variants": [{"variant": "prewhitened"}]}, "cases[1].fxlms.variants[0].variant", "no rig-like-plant loop"),
])
def test_a_bad_rig_like_plant_is_a_one_line_error_naming_the_key(tmp_path, where, value, key, words):
    (tmp_path / "bad_twin.yaml").write_text("schema: something-else\n")
    raw = copy.deepcopy(BASE)
    o = raw
    for k in where[:-1]:
        o = o[k] if isinstance(o, list) else o.setdefault(k, {})
    o[where[-1]] = value
    e = _load_error(tmp_path, raw)
    assert e.path == key and words in e.detail, str(e)


def test_qcar_compare_with_a_bad_twin_exits_2_with_one_line(tmp_path, capsys):
    from qcar_jax.cli import main

    raw = copy.deepcopy(BASE)
    raw["cases"][1]["plant"] = {"twin": "nope.yaml"}
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump(raw))
    assert main(["compare", str(f), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"qcar compare: error: {f}: cases[1].plant.twin: no such twin file {tmp_path / 'nope.yaml'}", err
    assert not (tmp_path / "out").exists()


def test_the_twin_and_the_effects_keys_resolve_as_in_the_sweep(tmp_path):
    from qcar_jax.spec.plant import PlantSpec

    (tmp_path / "twin.yaml").write_text(yaml.safe_dump({"schema": "qcar-twin/1", "plant": {
        "preset": None, "m_s": 300.0, "m_u": 40.0, "k_s": 2.0e4, "k_u": 2.0e5, "c_s": 1500.0, "input_delay_samples": 1,
        "effects": {"preset": "rig-like", "friction_n": 12.0, "sensor_noise": False}}}))
    raw = copy.deepcopy(BASE)
    raw["cases"][1]["plant"] = {"twin": "twin.yaml", "effects": {"damper_asymmetry": 0.1}}  # merged onto the twin's
    raw["cases"].append({"name": "top", "desired": {"generate": {"duration_s": 1.0, "fade_s": 0.1}}})
    raw["plant"] = {"effects": {"preset": "rig-like", "friction_n": 5.0}}
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump(raw))
    cfg = compare.load(str(f))
    lin, tw, top = cfg.cases
    assert lin.rig_plant == top.rig_plant == cfg.plant.rig and isinstance(top.rig_plant, PlantSpec)
    assert top.rig_plant.effects["friction_n"] == 5.0 and top.rig_plant.input_delay_samples == 0 and top.needs_scenarios
    assert tw.rig_plant.twin == str(tmp_path / "twin.yaml") and tw.rig_plant.m_s == 300.0 and tw.rig_plant.input_delay_samples == 1
    assert (tw.rig_plant.effects["friction_n"], tw.rig_plant.effects["damper_asymmetry"], tw.rig_plant.effects["sensor_noise"]) == (12.0, 0.1, False)
    assert compare.scenario_label(tw) == "rig-like plant (twin twin.yaml)"
    # the sweep reads the same plant: section the same way (one definition)
    from qcar_jax.sim.effects import rig_of_plant

    p, eff = rig_of_plant(tw.rig_plant)
    assert (p.m_s, p.c_s, eff.delay_samples, eff.friction_n) == (300.0, 1500.0, 3, 12.0)  # twin delay 2 + input delay 1


def test_a_quick_compare_with_a_rig_like_case_runs(tmp_path):
    from qcar_jax.cli import main

    raw = copy.deepcopy(BASE)
    raw["cases"] = raw["cases"][1:]
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump(raw))
    out = tmp_path / "out"
    assert main(["compare", str(f), "--out", str(out), "--quick"]) == 0
    res = json.loads((out / "compare.json").read_text())
    c = res["cases"][0]
    assert c["scenario"] == "rig-like plant" and c["rig_plant"]["effects"]["preset"] == "rig_like"
    noise = np.asarray(c["fxlms"]["sensor_noise_floor_pct"])
    assert noise.shape == (2,) and np.all((noise > 0.05) & (noise < 10))
    rows = {r["method"]: r for r in c["method_table"]}
    assert set(rows) == {"TWR", "warm"}
    tw = np.asarray(c["twr"][0]["rms_error_pct"])
    assert tw.shape == (2, 2) and np.all(np.isfinite(tw)) and np.all(tw > noise * 0.9)  # nothing measures below the noise
    assert rows["TWR"]["sensor_noise_pct"] == pytest.approx(noise.tolist())
    w = rows["warm"]
    assert all(len(w[k]) == 2 and np.all(np.isfinite(w[k])) for k in ("models_floor_pct", "model_error_control_pct", "best_pct"))
    assert "floor_pct" not in w  # no true-plant floor on the rig-like plant
    bound = np.asarray(c["fxlms"]["models_single_input_bound_pct"])
    assert bound.shape == (2,) and np.all(bound >= 0) and w["models_bound_pct"] == pytest.approx(bound.tolist())
    assert rows["TWR"]["last_change_pct"] == pytest.approx((tw[1] - tw[0]).tolist())
    md = (out / "compare.md").read_text()
    assert "| rig-like plant | warm |" in md and "sensor noise" in md and "Rig-like plant (preset rig_like" in md
