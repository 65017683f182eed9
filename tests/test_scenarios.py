"""Drifting rig, TWR playbacks with FRF update, FxLMS on a time-varying rig (qcar_jax.studies.scenarios)."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from qcar_jax import fxlms, plant, twr
from qcar_jax.studies import scenarios

FS = 1000.0
P0 = plant.QuarterCarParams.thesis()


def _noise(n, seed, fc=50.0, rms=0.05):
    x = scipy.signal.lfilter(*scipy.signal.butter(4, fc, fs=FS), np.random.default_rng(seed).normal(size=n))
    return x * rms / np.sqrt(np.mean(x**2))


def test_constant_rig_simulates_as_plant_simulate():
    rig = scenarios.Rig(P0, FS)
    u = _noise(3000, 1)
    np.testing.assert_allclose(np.asarray(rig.simulate(u, 12.3)), np.asarray(plant.simulate(rig.plant0, jnp.asarray(u))), rtol=1e-6, atol=1e-9)


def test_drifting_rig_equals_segment_by_segment_simulation_with_the_state_carried():
    drift = scenarios.check_drift({"c_s": -0.3, "k_u": -0.1, "duration_s": 2.0, "segment_s": 0.5}, "plant.drift")
    rig = scenarios.Rig(P0, FS, drift=drift)
    u = _noise(3000, 2)
    t0 = 0.25  # blocks: [0.25, 0.5), [0.5, 1.0), ... in rig time
    y = np.asarray(rig.simulate(u, t0))
    x = jnp.zeros(4)
    parts, k = [], 0
    edges = [0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.25]
    for e in edges:
        n = int(round((e - t0) * FS)) - k
        t_mid = (np.floor((t0 + k / FS) / 0.5) + 0.5) * 0.5
        frac = min(t_mid / 2.0, 1.0)
        p = P0.replace(c_s=P0.c_s * (1 - 0.3 * frac), k_u=P0.k_u * (1 - 0.1 * frac))
        d = plant.discretize(plant.continuous_ss(p), FS, "tustin")
        yy, x = plant.simulate(d, jnp.asarray(u[k : k + n]), x, return_state=True)
        parts.append(np.asarray(yy))
        k += n
    np.testing.assert_allclose(y, np.concatenate(parts), rtol=1e-5, atol=1e-9)
    # after duration_s the rig stays at the drifted values
    assert rig.params_at(10.0).c_s == pytest.approx(P0.c_s * 0.7)
    assert rig.params_at(1.0).k_u == pytest.approx(P0.k_u * 0.95)


def test_check_drift_errors():
    with pytest.raises(ValueError, match=r"plant\.drift\.cs: unknown key \(did you mean 'c_s'\?\)"):
        scenarios.check_drift({"cs": 0.1, "duration_s": 1}, "plant.drift")
    with pytest.raises(ValueError, match=r"plant\.drift\.duration_s"):
        scenarios.check_drift({"c_s": 0.1}, "plant.drift")
    with pytest.raises(ValueError, match=r"plant\.drift\.k_s: must be a relative change > -1"):
        scenarios.check_drift({"k_s": -1.0, "duration_s": 5}, "plant.drift")


def test_fxlms_adapt_on_a_constant_rig_equals_fxlms_control():
    rig = scenarios.Rig(P0, FS)
    d = np.asarray(plant.simulate(rig.plant0, jnp.asarray(_noise(5000, 3))), float)
    models = np.asarray(plant.impulse_response(rig.plant0, 200), float).T
    w0 = np.random.default_rng(0).normal(size=60) * 1e-3
    mu = np.array([0.0, 2e-3])
    ref = fxlms.control(jnp.asarray(d), rig.plant0, jnp.asarray(models), 60, 20, jnp.asarray(mu), variant="modified", w0=jnp.asarray(w0))
    w, e, y = scenarios.fxlms_adapt(rig, d, models, 60, 20, mu, t0=5.0, w0=w0, variant="modified", block_s=1.7)
    np.testing.assert_allclose(e, np.asarray(ref.error), rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(w, np.asarray(ref.weights), rtol=1e-5, atol=1e-9)


def test_twr_playbacks_without_update_equal_twr_iterate_and_the_update_tracks_a_changed_rig():
    rig = scenarios.Rig(P0, FS)
    d = np.asarray(plant.simulate(rig.plant0, jnp.asarray(_noise(8192, 4))), float)
    cfg = twr.parse_twr({"nperseg": 1024, "n_iter": 3, "band_hz": [0.5, 100.0], "id_duration_s": 20.0}, FS)
    est, _, _ = twr.identify_frf(__import__("jax").random.PRNGKey(0), rig.plant0, 20000, scipy.signal.butter(4, 60.0, fs=FS, output="sos"), 0.05, 1024)
    out = scenarios.twr_playbacks(rig, d, est, cfg, t0=20.0, n_iter=3)
    gain = twr.inverse_gain(est.frf, est.freqs_hz, weights=(0.0, 1.0), band_hz=cfg.band_hz, regularization=cfg.regularization,
                            taper_hz=cfg.taper_hz, coherence=est.coherence)
    ref = twr.iterate(rig.plant0, d, twr.inverse_kernel(gain, 1024), n_iter=3)
    np.testing.assert_allclose(out["rms_error_pct"], np.asarray(ref.rms_error_pct), rtol=1e-4)
    np.testing.assert_allclose(out["rig_time_s"], 20.0 + 8.192 * np.arange(1, 4))
    # the rig is 40 % softer in damping than the FRF: the update brings playback 3 closer
    soft = scenarios.Rig(P0.replace(c_s=0.6 * P0.c_s), FS)
    plain = scenarios.twr_playbacks(soft, d, est, cfg, t0=0.0, n_iter=3)
    upd = scenarios.twr_playbacks(soft, d, est, twr.parse_twr({**cfg.to_dict(), "frf_update": True}, FS), t0=0.0, n_iter=3)
    np.testing.assert_allclose(upd["rms_error_pct"][0], plain["rms_error_pct"][0])
    # (unsprung reference: the unsprung path is the one TWR corrects)
    assert upd["rms_error_pct"][2, 1] < 0.2 * plain["rms_error_pct"][2, 1], (upd["rms_error_pct"], plain["rms_error_pct"])
