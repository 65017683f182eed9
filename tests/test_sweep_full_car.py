"""``qcar sweep`` on ``plant.preset: full_car`` (issue #19 item 6): each stage's numbers equal
direct runs of the multi-channel modules (float64, 1e-9), and the settings errors name the key.

Tiny on purpose (CI time): a second or two of signal, 16-tap filters, two configurations per stage.
"""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qcar_jax import fxlms_multi, lms_multi, metrics, plant, signals, twr_multi
from qcar_jax.common import excitation, plant_numpy, validation, wiener_multi
from qcar_jax.spec.signals import Iso8608Road
from qcar_jax.sweep import signals_np
from qcar_jax.sweep.config import SweepError, parse_sweep
from qcar_jax.sweep.engine import run_sweep

FS = 1000.0
OUT, CORNERS = plant_numpy.FULL_CAR_OUTPUTS, plant_numpy.CORNERS
ID = {"excitation": {"filters": [{"order": 4, "cutoff_hz": 100.0}], "rms": 0.05}, "n_taps": 16, "duration_s": 1.0,
      "validation_s": 0.5, "mu_normalized": 0.05}


def _rig():
    """The rig a full-car sweep simulates by default (tustin, one sample of command delay), built
    here from the numpy model and plant.with_input_delay."""
    mats = plant_numpy.discretize(plant_numpy.full_car_ss(), FS, "tustin")
    return plant.with_input_delay(plant.StateSpace(*(jnp.asarray(m, jnp.float64) for m in mats), 1.0 / FS), 1)


def _identify(seed, mu_n_per_input, idc=ID):
    n, L, rms = round(idc["duration_s"] * FS), idc["n_taps"], idc["excitation"]["rms"]
    u = excitation.simultaneous_noise(n, 4, idc["excitation"]["filters"], rms, FS, seed=seed, stream=0)
    y = plant_numpy.simulate(tuple(np.asarray(m) for m in _rig().matrices), u)
    mu = np.asarray(mu_n_per_input, float)[None, :] / (L * rms**2) * np.ones((8, 1))
    return lms_multi.identify(jnp.asarray(u), jnp.asarray(y), jnp.asarray(mu), L)


def _sweep(stage, extra):
    raw = {"name": f"fc-{stage}", "stage": stage, "plant": {"preset": "full_car"}, "precision": "float64", "id": dict(ID),
           "engine": {"final_window": 500}, **copy.deepcopy(extra)}
    return parse_sweep(raw)


PER_INPUT = {"fl": 0.1, "fr": 0.05, "rl": 0.05, "rr": 0.1}


def test_id_sweep_equals_lms_multi_and_validation():
    per_input = PER_INPUT
    sw = _sweep("id", {"parameters": {"id.mu_normalized": {"values": [0.05, per_input]}}})
    res = run_sweep(sw)
    nv = round(ID["validation_s"] * FS)
    uv = excitation.simultaneous_noise(nv, 4, ID["excitation"]["filters"], 0.05, FS, seed=0, stream=4)
    mats = tuple(np.asarray(m) for m in _rig().matrices)
    contrib = np.stack([plant_numpy.simulate(mats, uv * (np.arange(4) == i)) for i in range(4)], axis=2)
    for row, mun in enumerate([[0.05] * 4, [per_input[c] for c in CORNERS]]):
        direct = _identify(0, mun)
        w = np.asarray(direct.weights)
        np.testing.assert_allclose(res.stage.trace(row)["models"], w, rtol=1e-9, atol=1e-14)
        per_out = validation.mimo_validation_rms_error_pct(w, uv, contrib.sum(axis=2))
        per_path = validation.path_validation_rms_error_pct(w, uv, contrib)
        got = np.array([res.rows[f"rms_error_pct_{o}"][row] for o in OUT])
        np.testing.assert_allclose(got, per_out, rtol=1e-9)
        got_path = np.array([[res.rows[f"rms_error_pct_{o}_from_{c}"][row] for c in CORNERS] for o in OUT])
        np.testing.assert_allclose(got_path, per_path, rtol=1e-9)
        assert res.rows["rms_error_pct_max_path"][row] == pytest.approx(per_path.max(), rel=1e-12)
        assert res.rows["rms_error_pct_max"][row] == pytest.approx(per_out.max(), rel=1e-12)
    assert not res.rows["diverged"].any()
    assert res.stage.rig_settings(0, {}) is None  # no best.yaml for the full car yet


def test_control_sweep_equals_fxlms_multi_and_floor(tmp_path):
    n_taps, dur, delay = 16, 1.5, 4
    # two identifications (the id test's: one vmapped compilation for both tests), one controller each
    sw = _sweep("control", {"duration_s": dur, "control": {"n_taps": n_taps, "delay": delay, "variant": "modified",
                                                           "mu_normalized": 0.002},
                            "parameters": {"id.mu_normalized": {"values": [0.05, PER_INPUT]}}})
    res = run_sweep(sw)
    road = Iso8608Road(speed_m_s=20.0, duration_s=dur, iso8608_class="C", seed=0)
    desired = signals_np.road_response(road, plant.FullCarParams.full_car(), FS, "zoh")
    dss = _rig()
    want_mu = []
    for row, mun in enumerate([[0.05] * 4, [PER_INPUT[c] for c in CORNERS]]):
        models = np.asarray(_identify(0, mun).weights)
        np.testing.assert_allclose(res.stage.trace(row)["models"], models, rtol=1e-9, atol=1e-14)
        s = fxlms_multi.setup(desired, dss, models, n_taps, delay, mu_normalized=1.0, variant="modified")
        p_f = np.asarray(s.filtered_reference_power)
        ratio = p_f / np.mean(desired**2, axis=0)
        mu = 0.002 * ratio / ratio.max() / (n_taps * p_f)  # the relative rule: raw steps ∝ 1 / P̄_o
        direct = fxlms_multi.control(desired, dss, models, n_taps, delay, mu=mu, variant="modified")
        pct = np.asarray(metrics.rms_error_pct(direct.error, direct.desired_delayed, 500))
        got = np.array([res.rows[f"rms_error_pct_{o}"][row] for o in OUT])
        np.testing.assert_allclose(got, pct, rtol=1e-9)
        np.testing.assert_allclose(res.stage.trace(row)["weights"], np.asarray(direct.weights), rtol=1e-9, atol=1e-14)
        fl = wiener_multi.floor(desired, n_taps, delay, plant=tuple(np.asarray(x) for x in dss.matrices), window=500)
        got = np.array([res.rows[f"wiener_rms_error_pct_{o}"][row] for o in OUT])
        np.testing.assert_allclose(got, fl.rms_error_pct, rtol=1e-9)
        assert res.rows["rms_error_pct_max"][row] == pytest.approx(pct.max(), rel=1e-12)
        want_mu.append(0.002 * ratio / ratio.max())
    # the selected row as the multi-channel rig's best.yaml: its models, final controller and μ_n per channel
    from qcar_jax.common import model_files
    from qcar_jax.spec import rig_settings as rs

    best = 1  # (write_outputs hands the selected row to write_extra; these tiny runs count as diverged)
    files = res.stage.write_extra(str(tmp_path), best, res.stage.trace(best), {k: res.rows[k][best] for k in res.rows})
    assert files == ["best.yaml", "best_models.npz", "best_controller.npz"]
    spec = rs.MultiRigSettings.from_rig(tmp_path / "best.yaml")
    assert spec.n_taps == n_taps and spec.delay == delay and spec.init == "file" and spec.error_index == tuple(range(8))
    assert spec.mu_normalized == pytest.approx(want_mu[best], rel=1e-9)
    np.testing.assert_array_equal(model_files.load_multi_models(tmp_path / "best_models.npz", OUT, rs.FULL_CAR_COMMANDS),
                                  res.stage.trace(best)["models"])
    np.testing.assert_array_equal(model_files.load_multi_controller(tmp_path / "best_controller.npz", (4, 4, n_taps)),
                                  res.stage.trace(best)["weights"])


def test_twr_sweep_equals_twr_multi():
    sw = _sweep("twr", {"duration_s": 1.0, "twr": {"id_duration_s": 2.0, "nperseg": 256, "n_iter": 2, "band_hz": [0.5, 100.0]},
                        "parameters": {"twr.alpha": {"values": [0.5, 1.0]}}})
    res = run_sweep(sw)
    dss = _rig()
    road = Iso8608Road(speed_m_s=20.0, duration_s=1.0, iso8608_class="C", seed=0)
    desired = signals_np.road_response(road, plant.FullCarParams.full_car(), FS, "zoh")
    sos = signals.cascade_sos([{"order": 4, "cutoff_hz": 60.0, "btype": "low"}], FS)  # the twr.excitation default
    w = 1.0 / np.mean(desired**2, axis=0)

    @jax.jit  # (one compilation instead of an op-by-op run: CI time)
    def direct(alpha):
        est, _, _ = twr_multi.identify_frf(jax.random.PRNGKey(0), dss, 2000, sos, 0.05, 256)
        g = twr_multi.inverse_gain(est.frf, est.freqs_hz, weights=w / w.max(), band_hz=(0.5, 100.0), regularization=1e-3,
                                   taper_hz=5.0)  # (the twr defaults)
        return twr_multi.iterate(dss, desired, twr_multi.inverse_kernel(g, 256), alpha=alpha, n_iter=2, window=500)

    for row, alpha in enumerate([0.5, 1.0]):
        pct = np.asarray(direct(alpha).rms_error_pct)
        for k in range(2):
            got = np.array([res.rows[f"rms_error_pct_{o}_playback_{k + 1}"][row] for o in OUT])
            np.testing.assert_allclose(got, pct[k], rtol=1e-9)
        assert res.rows["rig_time_s"][row] == pytest.approx(2.0 + 2 * 1.0)


@pytest.mark.parametrize("extra, key", [
    ({"plant": {"preset": "full_car", "k_s": 2e4}}, "plant.k_s"),
    ({"plant": {"preset": "full_car", "effects": "rig-like"}}, "plant.effects"),
    ({"plant": {"preset": "full_car", "drift": {"c_s": -0.3, "duration_s": 10}}}, "plant.drift"),
    ({"engine": {"kernel": "fast"}}, "engine.kernel"),
    ({"control": {"mu_normalized": {"sprung_fl": 0.1}}}, "control.mu_normalized"),
    ({"control": {"error_channels": ["sprung_xx"]}}, "control.error_channels"),
    ({"control": {"desired": {"filters": [{"order": 4, "cutoff_hz": 50}], "rms": 0.05}}}, "control.desired"),
    ({"metric": {"name": "rms_error_pct_sprung"}}, "metric.name"),
    ({"id": {**ID, "mu_normalized": {"fl": 0.1}}}, "id.mu_normalized.fr"),
    ({"plant": {"preset": "thesis", "k_s_front": 2e4}}, "plant.k_s_front"),
    ({"plant": {"preset": "thesis"}, "id": {**ID, "mode": "sequential"}}, "id.mode"),
    ({"plant": {"preset": "thesis"}, "control": {"desired": {"road": {"speed_m_s": 20, "iso8608_class": "C"}}}},
     "control.desired.road"),
])
def test_bad_keys_are_named(extra, key):
    raw = {"name": "bad", "stage": "control", "plant": {"preset": "full_car"}, "id": dict(ID), "duration_s": 1.0, **extra}
    with pytest.raises(SweepError) as exc:
        parse_sweep(raw)
    assert exc.value.path == key, str(exc.value)
    assert "\n" not in str(exc.value)


def test_quarter_car_settings_unchanged_by_the_full_car_keys():
    sw = parse_sweep({"name": "qc", "stage": "control", "duration_s": 1.0, "id": dict(ID)})
    assert "mode" not in sw.config["id"] and "gap_s" not in sw.config["id"]
    assert "error_channels" not in sw.config["control"]
    assert not any(k.endswith(("_front", "_rear")) or k in ("i_pitch", "i_roll", "a", "b") for k in sw.config["plant"])
