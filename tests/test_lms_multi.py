"""Multi-input LMS (issue #19, qcar_jax.lms_multi) against a per-sample numpy loop of the same
equation, block-by-block = one shot, the excitation generators, the per-path validation error,
and convergence on the full car to its true impulse responses."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from qcar_jax import lms, lms_multi, plant
from qcar_jax.common import excitation, validation
from qcar_jax.spec import stepsize


def numpy_multi_lms(u, d, mu, n_taps, normalized=False, eps=1e-6, leakage=0.0, w0=None, n_active=None):
    """One sample at a time: X_i newest first; e_o = d_o − Σ_i W_oiᵀX_i;
    W_oi ← (1 − μ_oi,k·leakage) W_oi + μ_oi,k e_o X_i, μ_oi,k = μ_oi or μ_oi/(eps + Σ_j X_jᵀX_j);
    taps beyond n_active held at 0."""
    n, n_in = u.shape
    n_out = d.shape[1]
    mu = np.broadcast_to(np.asarray(mu, float), (n_out, n_in))
    w = np.zeros((n_out, n_in, n_taps)) if w0 is None else np.array(w0, float)
    keep = np.ones(n_taps) if n_active is None else (np.arange(n_taps) < n_active).astype(float)
    w = w * keep
    X = np.zeros((n_in, n_taps))
    err, out = np.zeros((n, n_out)), np.zeros((n, n_out))
    for k in range(n):
        X[:, 1:] = X[:, :-1].copy()
        X[:, 0] = u[k]
        Xm = X * keep
        for o in range(n_out):
            out[k, o] = sum(w[o, i] @ Xm[i] for i in range(n_in))
            err[k, o] = d[k, o] - out[k, o]
        energy = np.sum(Xm * Xm)
        for o in range(n_out):
            for i in range(n_in):
                m = mu[o, i] / (eps + energy) if normalized else mu[o, i]
                w[o, i] = ((1.0 - m * leakage) * w[o, i] + m * err[k, o] * Xm[i]) * keep
    return w, err, out


@pytest.fixture(scope="module")
def small():
    """3 outputs, 2 inputs: coloured inputs, FIR paths + a little noise."""
    rng = np.random.default_rng(1)
    n, n_in, n_out = 400, 2, 3
    b, a = scipy.signal.butter(3, 0.3)
    u = scipy.signal.lfilter(b, a, rng.standard_normal((n, n_in)), axis=0)
    h = rng.standard_normal((n_out, n_in, 8)) * np.exp(-np.arange(8) / 3.0)
    d = np.stack([sum(scipy.signal.lfilter(h[o, i], 1, u[:, i]) for i in range(n_in)) for o in range(n_out)], axis=1)
    return u, d + 0.01 * rng.standard_normal(d.shape)


@pytest.mark.parametrize("kw", [
    dict(),
    dict(normalized=True, eps=1e-3),
    dict(leakage=0.3),
    dict(normalized=True, eps=1e-2, leakage=0.1, n_active=4),
], ids=["lms", "nlms", "lms-leak", "nlms-leak-active"])
def test_matches_numpy_loop(small, kw):
    u, d = small
    n_taps = 6
    p = np.mean(u**2, axis=0)
    if kw.get("normalized"):
        mu = np.array([[0.3, 0.2], [0.5, 0.1], [0.25, 0.4]])
    else:
        mu = np.asarray(lms_multi.raw_steps(np.array([0.1, 0.05, 0.08]), n_taps, p))
    w0 = np.linspace(-0.1, 0.1, 3 * 2 * n_taps).reshape(3, 2, n_taps)
    w_ref, e_ref, y_ref = numpy_multi_lms(u, d, mu, n_taps, w0=w0, **kw)
    res = lms_multi.identify(u, d, mu, n_taps, w0=w0, **kw)
    np.testing.assert_allclose(res.weights, w_ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(res.error, e_ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(res.output, y_ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(res.input_power, p, rtol=1e-12)


def test_one_input_one_output_is_the_quarter_car_lms(small):
    u, d = small
    mu = 0.02
    a = lms_multi.identify(u[:, :1], d[:, :1], mu, 10, leakage=0.1)
    b = lms.identify(u[:, 0], d[:, 0], mu, 10, leakage=0.1)
    np.testing.assert_allclose(a.weights[0, 0], b.weights, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.error[:, 0], b.error, rtol=0, atol=1e-12)


def test_block_by_block_equals_one_shot(small):
    u, d = small
    n_taps = 7
    mu = lms_multi.raw_steps(0.1, n_taps, jnp.mean(jnp.asarray(u) ** 2, axis=0))
    mu = jnp.broadcast_to(mu, (3, 2))
    params = lms_multi.make_params(mu, n_taps, leakage=0.05, dtype=jnp.float64)
    one, out_one = lms_multi.run(lms_multi.init(3, 2, n_taps, jnp.float64), u, d, params)
    state, errs = lms_multi.init(3, 2, n_taps, jnp.float64), []
    for lo, hi in [(0, 37), (37, 38), (38, 250), (250, 400)]:
        state, out = lms_multi.run(state, u[lo:hi], d[lo:hi], params)
        errs.append(out.error)
    np.testing.assert_array_equal(np.asarray(state.weights), np.asarray(one.weights))
    np.testing.assert_array_equal(np.asarray(state.taps), np.asarray(one.taps))
    np.testing.assert_array_equal(np.concatenate(errs), np.asarray(out_one.error))


def test_vmaps_over_step_sizes(small):
    u, d = small
    mus = jnp.array([0.005, 0.01, 0.02])
    batched = jax.vmap(lambda m: lms_multi.identify(u, d, m, 5).weights)(mus)
    for k, m in enumerate(np.asarray(mus)):
        np.testing.assert_allclose(batched[k], lms_multi.identify(u, d, float(m), 5).weights, rtol=0, atol=1e-13)


def test_raw_steps_are_the_packages_conversion():
    p = np.array([0.01, 0.02, 0.0, 0.04])
    mu = np.asarray(lms_multi.raw_steps(np.array([0.1, 0.2]), 50, p))
    assert mu.shape == (2, 4)
    for o, mun in enumerate([0.1, 0.2]):
        for i in range(4):
            assert mu[o, i] == pytest.approx(float(stepsize.raw_step(mun, 50, p[i])), rel=1e-12)
    assert np.all(mu[:, 2] == 0.0)  # zero power: the path does not adapt


def test_bad_input_is_named():
    u, d = np.zeros((10, 4)), np.zeros((10, 8))
    with pytest.raises(ValueError, match="mu must broadcast"):
        lms_multi.identify(u, d, np.ones(3), 4)
    with pytest.raises(ValueError, match="w0 must have shape"):
        lms_multi.identify(u, d, 0.1, 4, w0=np.zeros((8, 4, 3)))
    with pytest.raises(ValueError, match="u must be"):
        lms_multi.identify(u[:5], d, 0.1, 4)


def test_divergence_is_reported_not_raised(small):
    u, d = small
    res = lms_multi.identify(u, d, 50.0, 6)
    assert np.all(np.asarray(res.diverged))


# --------------------------------------------------------------------------- excitation
def test_simultaneous_excitation_is_shaped_uncorrelated_and_scaled():
    fs, n = 1000.0, 200_000
    filt = [{"order": 4, "cutoff_hz": 60.0}]
    u = excitation.simultaneous_noise(n, 4, filt, 0.05, fs, seed=3)
    assert u.shape == (n, 4)
    np.testing.assert_allclose(np.sqrt(np.mean(u**2, axis=0)), 0.05, rtol=1e-12)
    corr = np.corrcoef(u.T)
    assert np.max(np.abs(corr - np.eye(4))) < 0.02  # independent streams: |ρ| ~ 1/sqrt(n / correlation length)
    # shaping: each column is white noise of its own stream through the cascade (scipy.sosfilt), rescaled
    w = np.random.default_rng([3, 0, 2]).standard_normal(n)
    ref = scipy.signal.sosfilt(scipy.signal.butter(4, 60.0, fs=fs, output="sos"), w)
    np.testing.assert_allclose(u[:, 2], ref * 0.05 / np.sqrt(np.mean(ref**2)), rtol=0, atol=1e-14)
    # one actuator's noise does not depend on how many there are
    np.testing.assert_array_equal(excitation.simultaneous_noise(n, 2, filt, 0.05, fs, seed=3), u[:, :2])


def test_sequential_excitation_one_actuator_at_a_time():
    n, gap = 10_003, 500
    u = excitation.sequential_noise(n, 4, [], 0.1, 1000.0, seed=1, gap_samples=gap)
    segs = excitation.segments(n, 4, gap)
    assert segs[0] == (0, 2125) and segs[1] == (2625, 4750) and segs[-1] == (7875, n)
    active = np.abs(u) > 0
    assert np.all(active.sum(axis=1) <= 1)
    for i, (lo, hi) in enumerate(segs):
        assert np.all(active[lo:hi, i])
        assert np.sqrt(np.mean(u[lo:hi, i] ** 2)) == pytest.approx(0.1, rel=1e-12)
        assert not np.any(np.delete(active, slice(lo, hi), axis=0)[:, i])
    with pytest.raises(ValueError, match="too short"):
        excitation.sequential_noise(10, 4, [], 0.1, 1000.0, gap_samples=5)
    with pytest.raises(ValueError, match="mode must be"):
        excitation.excitation("interleaved", 100, 4, [], 0.1, 1000.0)


def test_jax_excitation_matches_the_definition():
    from qcar_jax import signals

    key = jax.random.PRNGKey(7)
    sos = signals.cascade_sos([{"order": 4, "cutoff_hz": 60.0}], 1000.0)
    u = np.asarray(lms_multi.excitation(key, 20_000, 4, sos, 0.05, dtype=jnp.float64))
    np.testing.assert_allclose(np.sqrt(np.mean(u**2, axis=0)), 0.05, rtol=1e-12)
    assert np.max(np.abs(np.corrcoef(u.T) - np.eye(4))) < 0.1
    w = np.asarray(jax.random.normal(jax.random.split(key, 4)[1], (20_000,), jnp.float64))
    ref = scipy.signal.sosfilt(sos, w)
    np.testing.assert_allclose(u[:, 1], ref * 0.05 / np.sqrt(np.mean(ref**2)), rtol=0, atol=1e-12)
    seq = np.asarray(lms_multi.excitation(key, 1000, 4, sos, 0.05, mode="sequential", gap_samples=20, dtype=jnp.float64))
    for i, (lo, hi) in enumerate(excitation.segments(1000, 4, 20)):
        assert np.all(seq[lo:hi, i] != 0) and np.sqrt(np.mean(seq[lo:hi, i] ** 2)) == pytest.approx(0.05, rel=1e-12)
        assert np.count_nonzero(seq[:, i]) == hi - lo


# --------------------------------------------------------------------------- validation
def test_path_validation_against_direct_convolution():
    rng = np.random.default_rng(4)
    n, L = 3000, 12
    u = rng.standard_normal((n, 2))
    h = rng.standard_normal((3, 2, L))
    contrib = np.stack([np.stack([scipy.signal.lfilter(h[o, i], 1, u[:, i]) for i in range(2)], axis=1)
                        for o in range(3)], axis=1)  # (n, O, I)
    w = h.copy()
    w[1, 0] *= 1.02  # a 2 % gain error on one path
    w[2, 1, 0] += 0.5
    per_path = validation.path_validation_rms_error_pct(w, u, contrib)
    assert per_path.shape == (3, 2)
    assert per_path[1, 0] == pytest.approx(2.0, rel=1e-9)
    expected = 100 * np.sqrt(np.mean((0.5 * u[:, 1]) ** 2) / np.mean(contrib[:, 2, 1] ** 2))
    assert per_path[2, 1] == pytest.approx(expected, rel=1e-9)
    assert np.all(np.delete(per_path.ravel(), [2, 5]) < 1e-10)
    per_out = validation.mimo_validation_rms_error_pct(w, u, contrib.sum(axis=2))
    e1 = 0.02 * contrib[:, 1, 0]
    assert per_out[1] == pytest.approx(100 * np.sqrt(np.mean(e1**2) / np.mean(contrib[:, 1].sum(1) ** 2)), rel=1e-9)
    assert per_out[0] < 1e-10
    w[0, 0, 3] = np.nan
    assert np.isnan(validation.path_validation_rms_error_pct(w, u, contrib)[0, 0])
    names = validation.path_metric_names(plant.FULL_CAR_OUTPUTS, plant.CORNERS)
    assert names[0][3] == "rms_error_pct_sprung_fl_from_rr" and names[7][0] == "rms_error_pct_unsprung_rr_from_fl"


# --------------------------------------------------------------------------- the full car
@pytest.fixture(scope="module")
def full_car_100hz():
    """The full car at 100 Hz (tustin, one sample of delay): its slowest paths fit in 300 taps,
    so a test converges in seconds; the acceptance run (1 kHz, 2500 taps) is in docs/four_post.md."""
    from qcar_jax.studies import four_post

    fs = 100.0
    dss = four_post.rig_model(four_post.IdentificationSetup(fs=fs))  # tustin, one sample of delay
    h = np.transpose(np.asarray(plant.impulse_response(dss, 300)), (1, 2, 0))  # (8, 4, 300)
    return fs, dss, h


# 200 s at 100 Hz (CI time; was 300 s): measured with the tests' seeds, 20 000 samples give
# simultaneous -58.6 dB on the strong paths (bound -40), -36 dB worst (bound -10), 0.05 % validation
# (bound 0.5); sequential -60.8 dB (bound -40), 0.12 % per path (bound 1). One shape for all three
# full-car tests (the four-post study too): one compile of the identification scan.
FULL_CAR_SAMPLES = 20_000


def _misalignment_db(w, h):
    return 10 * np.log10(np.sum((w - h) ** 2, axis=-1) / np.sum(h**2, axis=-1))


def test_full_car_simultaneous_converges_to_the_impulse_responses(full_car_100hz):
    fs, dss, h = full_car_100hz
    n, L, rms = FULL_CAR_SAMPLES, 300, 0.05
    u = excitation.simultaneous_noise(n, 4, [], rms, fs, seed=0)
    y = np.asarray(plant.simulate(dss, jnp.asarray(u)))
    mu = lms_multi.raw_steps(jnp.full((8,), 0.25), L, jnp.full((4,), rms**2))
    res = lms_multi.identify(u, y, mu, L)
    mis = _misalignment_db(np.asarray(res.weights), h)
    strong = np.ones((8, 4), bool)
    strong[4:] = np.eye(4, dtype=bool)  # the unsprung outputs' cross paths are ~1/170 of their direct path
    assert np.max(mis[strong]) < -40.0, mis
    assert np.max(mis) < -10.0, mis
    uv = excitation.simultaneous_noise(2000, 4, [], rms, fs, seed=0, stream=4)
    yv = np.asarray(plant.simulate(dss, jnp.asarray(uv)))
    assert np.max(validation.mimo_validation_rms_error_pct(np.asarray(res.weights), uv, yv)) < 0.5


def test_full_car_sequential_identifies_every_path(full_car_100hz):
    from qcar_jax.studies import four_post

    fs, dss, h = full_car_100hz
    n, L, rms = FULL_CAR_SAMPLES, 300, 0.05
    u = excitation.sequential_noise(n, 4, [], rms, fs, seed=0, gap_samples=L)
    y = np.asarray(plant.simulate(dss, jnp.asarray(u)))
    mu = lms_multi.raw_steps(jnp.full((8,), 0.8), L, jnp.full((4,), rms**2))
    w = np.asarray(lms_multi.identify(u, y, mu, L).weights)
    assert np.max(_misalignment_db(w, h)) < -40.0
    uv = excitation.simultaneous_noise(2000, 4, [], rms, fs, seed=0, stream=4)
    per_path = validation.path_validation_rms_error_pct(w, uv, four_post.path_contributions(dss, uv))
    assert np.max(per_path) < 1.0, per_path


def test_four_post_study_reports_every_path_by_name():
    from qcar_jax.studies import four_post

    setup = four_post.IdentificationSetup(fs=100.0, n_taps=300, duration_s=FULL_CAR_SAMPLES / 100.0, gap_s=3.0, filters=(),
                                          mu_normalized=0.8, validation_s=20.0)
    res = four_post.identification_acceptance(setup)
    names = [n for row in validation.path_metric_names(plant.FULL_CAR_OUTPUTS, plant.CORNERS) for n in row]
    assert list(res["per_path"]) == names and len(names) == 32
    assert list(res["per_output"]) == [f"rms_error_pct_{o}" for o in plant.FULL_CAR_OUTPUTS]
    assert res["paths_within_1pct"] == 32 and res["max_per_path_pct"] == max(res["per_path"].values())
    assert not any(res["diverged"])
