"""Model validation (qcar_jax.common.validation) against references we did not write, and the ID
sweep's reported validation error re-measured by an independent implementation."""

import csv
import os

import numpy as np
import pytest
import scipy.signal
import yaml

from qcar_jax import cli
from qcar_jax.common import validation

RNG = np.random.default_rng(7)


def test_fir_output_equals_lfilter():
    w = RNG.standard_normal((3, 2, 37))
    x = RNG.standard_normal(500)
    y = validation.fir_output(w, x)
    assert y.shape == (3, 2, 500)
    for i in range(3):
        for p in range(2):
            np.testing.assert_allclose(y[i, p], scipy.signal.lfilter(w[i, p], [1.0], x), rtol=0, atol=1e-11)


def test_validation_error_equals_plain_loop():
    w = RNG.standard_normal((2, 25))
    x = RNG.standard_normal(400)
    meas = np.stack([np.convolve(x, w[p])[:400] for p in range(2)], 1) + 0.1 * RNG.standard_normal((400, 2))
    got = validation.validation_rms_error_pct(w, x, meas)
    for p in range(2):  # per-sample loop of y_k = sum_j w_j x_{k-j}
        y = np.array([sum(w[p, j] * x[k - j] for j in range(25) if k - j >= 0) for k in range(400)])
        want = 100 * np.sqrt(np.mean((meas[:, p] - y) ** 2)) / np.sqrt(np.mean(meas[:, p] ** 2))
        assert got[p] == pytest.approx(want, rel=1e-10)


def test_exact_model_zero_error_and_nonfinite_is_nan():
    h = RNG.standard_normal((2, 30))
    x = RNG.standard_normal(300)
    meas = np.stack([scipy.signal.lfilter(h[p], [1.0], x) for p in range(2)], 1)
    got = validation.validation_rms_error_pct(np.stack([h, h.copy()]), x, meas)
    assert np.all(got < 1e-10)
    bad = h.copy()
    bad[1, 3] = np.nan
    got = validation.validation_rms_error_pct(bad, x, meas)
    assert got[0] < 1e-10 and np.isnan(got[1])


def test_misalignment_analytic():
    h = RNG.standard_normal((2, 50))
    # w = (1 + a) h  ->  ||w - h||^2 / ||h||^2 = a^2
    for a in (0.1, 0.01):
        got = validation.misalignment_db((1 + a) * h, h)
        np.testing.assert_allclose(got, 20 * np.log10(a), atol=1e-9)
    # truncation: h longer than the filter is cut to L; shorter is zero-padded
    got = validation.misalignment_db(h[:, :20] * 1.1, h)
    np.testing.assert_allclose(got, 20 * np.log10(0.1), atol=1e-9)
    got = validation.misalignment_db(np.pad(h, ((0, 0), (0, 10))) * 1.1, h)
    np.testing.assert_allclose(got, 20 * np.log10(0.1), atol=1e-9)
    # broadcast over configurations
    assert validation.misalignment_db(np.stack([h, 1.5 * h]), h[None]).shape == (2, 2)


def test_impulse_response_equals_lfilter_of_a_unit_impulse():
    from qcar_jax.spec.plant import PlantSpec
    from qcar_jax.sweep import signals_np

    mats = signals_np.discrete_matrices(signals_np.plant_params(PlantSpec()), 1000.0, "tustin", 1)
    h = validation.impulse_response(mats, 400)
    imp = np.zeros(400)
    imp[0] = 1.0
    for p in range(2):
        b, a = scipy.signal.ss2tf(*mats[:2], mats[2][p : p + 1], mats[3][p : p + 1])
        np.testing.assert_allclose(h[p], scipy.signal.lfilter(b[0], a, imp), rtol=1e-9, atol=1e-12)
    assert h[0, 0] == 0.0 and h[1, 0] == 0.0  # the one-sample input delay


def test_phase_randomized_keeps_spectrum_not_waveform():
    x = scipy.signal.lfilter(*scipy.signal.butter(4, 0.1), RNG.standard_normal(4096))
    z = validation.phase_randomized(x, 3)
    np.testing.assert_allclose(np.abs(np.fft.rfft(z)), np.abs(np.fft.rfft(x)), rtol=1e-9, atol=1e-9)
    assert np.sqrt(np.mean(z**2)) == pytest.approx(np.sqrt(np.mean(x**2)), rel=1e-9)
    assert abs(np.corrcoef(x, z)[0, 1]) < 0.2
    np.testing.assert_array_equal(z, validation.phase_randomized(x, 3))


def test_bad_shapes_name_the_argument():
    with pytest.raises(ValueError, match="measured"):
        validation.validation_rms_error_pct(np.ones((2, 5)), np.ones(10), np.ones((9, 2)))
    with pytest.raises(ValueError, match="h must"):
        validation.misalignment_db(np.ones((2, 5)), np.ones((3, 5)))
    with pytest.raises(ValueError, match="x must"):
        validation.fir_output(np.ones(3), np.ones((2, 2)))


# --------------------------------------------------------------------------- the ID sweep
ID_SWEEP = {
    "name": "idval",
    "stage": "id",
    "plant": {"preset": "thesis"},
    "id": {"n_taps": 120, "mu_normalized": 0.3, "duration_s": 6, "validation_s": 3},
    "parameters": {"id.mu_normalized": {"values": [0.05, 0.3, 1.0]}},
    "engine": {"final_window": 2000},
    "output": {"plots": False},
}


def _independent_validation(models, seed, stream, n, fs=1000.0):
    """Fresh thesis-shaped excitation and the thesis plant, built from scipy directly."""
    rng = np.random.default_rng([seed, stream])
    sos = scipy.signal.butter(4, 60.0, fs=fs, output="sos")
    x = scipy.signal.sosfilt(sos, rng.standard_normal(n))
    x *= 0.05 / np.sqrt(np.mean(x**2))
    m_s, m_u, k_s, k_u, c_s = 540 * 0.45359237, 90 * 0.45359237, None, None, None
    from qcar_jax.plant import QuarterCarParams

    p = QuarterCarParams.thesis()
    m_s, m_u, k_s, k_u, c_s = (float(getattr(p, f)) for f in ("m_s", "m_u", "k_s", "k_u", "c_s"))
    # absolute coordinates: z sprung, y unsprung, r road; state [z, z', y, y'], input r (the
    # road displacement = integral of the velocity input), outputs z'', y'' in G
    A = np.array([[0, 1, 0, 0], [-k_s / m_s, -c_s / m_s, k_s / m_s, c_s / m_s], [0, 0, 0, 1],
                  [k_s / m_u, c_s / m_u, -(k_s + k_u) / m_u, -c_s / m_u]])
    B = np.array([[0], [0], [0], [k_u / m_u]])
    C = A[[1, 3], :] / 9.80665
    D = B[[1, 3], :] / 9.80665
    # velocity input: integrate once (road displacement r = ∫ v dt) by appending an integrator state
    Ai = np.zeros((5, 5))
    Ai[:4, :4] = A
    Ai[:4, 4:] = B
    Bi = np.array([[0], [0], [0], [0], [1.0]])
    Ci = np.hstack([C, D])
    Ad, Bd, Cd, Dd, _ = scipy.signal.cont2discrete((Ai, Bi, Ci, np.zeros((2, 1))), 1 / fs, method="bilinear")
    u = np.concatenate([[0.0], x[:-1]])  # the rig loop's one-sample input delay
    _, y, _ = scipy.signal.dlsim((Ad, Bd, Cd, Dd, 1 / fs), u)
    model = np.stack([np.convolve(x, models[p])[:n] for p in range(2)], 1)
    return 100 * np.sqrt(np.mean((y - model) ** 2, 0)) / np.sqrt(np.mean(y**2, 0))


def test_id_sweep_validation_error_re_measured_independently(tmp_path):
    cfg = dict(ID_SWEEP, output={"plots": False, "dir": str(tmp_path / "run")})
    f = tmp_path / "s.yaml"
    f.write_text(yaml.safe_dump(cfg))
    assert cli.main(["sweep", str(f), "--quiet"]) == 0
    out = tmp_path / "run"
    with open(out / "results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    best = yaml.safe_load((out / "best.yaml").read_text())
    models = np.load(out / "best_models.npz")["models"]
    # the default ID metric is the validation error, and the running error keeps its own name
    sel = min(rows, key=lambda r: float(r["validation_rms_error_pct_max"]))
    for p in ("sprung", "unsprung"):
        assert best["metrics"][f"validation_rms_error_pct_{p}"] == pytest.approx(float(sel[f"validation_rms_error_pct_{p}"]))
        assert float(sel[f"running_rms_error_pct_{p}"]) == float(sel[f"rms_error_pct_{p}"])  # documented alias
    reported = np.array([float(sel[f"validation_rms_error_pct_{p}"]) for p in ("sprung", "unsprung")])
    # the same validation segment (seed 0, stream 4), another implementation of plant and FIR
    same = _independent_validation(models, 0, 4, 3000)
    np.testing.assert_allclose(same, reported, rtol=0.02)
    # a different fresh realisation: agreement within the 25 %
    other = _independent_validation(models, 11, 99, 3000)
    np.testing.assert_allclose(other, reported, rtol=0.25)
    # the running error is not what the models do held fixed (it tracks); the sweep now ranks
    # by the latter, so the large step no longer wins by tracking
    big = next(r for r in rows if float(r["id.mu_normalized"]) == 1.0)
    assert float(big["running_rms_error_pct_max"]) < float(big["validation_rms_error_pct_max"])
    assert not os.path.exists(out / "results.csv.tmp")


def test_id_grid_pick_meets_the_goal_on_fresh_data(tmp_path):
    """sweeps/id_grid.yaml's selection (README, docs/sweeps.md), re-run alone: <= 0.3 % validation
    error on both paths within 60 s of identification, near the recorded 0.0011 / 0.011 %."""
    src = os.path.join(os.path.dirname(__file__), "..", "sweeps", "id_grid.yaml")
    cfg = yaml.safe_load(open(src))
    cfg["parameters"] = {"seed": {"values": [0, 1]}}
    cfg["id"].update({"n_taps": 1200, "mu_normalized": 1.0})
    cfg["id"]["excitation"]["filters"][0]["cutoff_hz"] = 400
    cfg.pop("baseline")
    cfg["output"] = {"dir": str(tmp_path / "run"), "plots": False}
    f = tmp_path / "s.yaml"
    f.write_text(yaml.safe_dump(cfg))
    assert cli.main(["sweep", str(f), "--quiet"]) == 0
    with open(tmp_path / "run" / "results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    worst = {p: max(float(r[f"validation_rms_error_pct_{p}"]) for r in rows) for p in ("sprung", "unsprung")}
    assert worst["sprung"] <= 0.3 and worst["unsprung"] <= 0.3
    assert worst["sprung"] == pytest.approx(0.0011, rel=0.25)
    assert worst["unsprung"] == pytest.approx(0.0108, rel=0.25)
