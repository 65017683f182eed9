"""Multi-channel TWR (issue #19, qcar_jax.twr_multi) against references we did not write:
scipy.signal.csd per matrix entry, plant.frequency_response_matrix, numpy.linalg.pinv / lstsq per
bin, the quarter car's qcar_jax.twr for one input, and the full car on an ISO 8608 class-C road."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from qcar_jax import plant, signals, twr, twr_multi
from qcar_jax.spec.signals import Iso8608Road
from qcar_jax.studies import four_post
from qcar_jax.sweep import signals_np


def test_spectral_matrices_equal_scipy_csd():
    rng = np.random.default_rng(0)
    n, fs, nper = 4000, 500.0, 256
    u = rng.standard_normal((n, 3))
    u[:, 1] += 0.5 * u[:, 0]  # correlated inputs: the off-diagonal terms are not ~0
    y = np.stack([scipy.signal.lfilter([1.0, 0.5], [1.0, -0.3], u[:, 0]) + u[:, 2],
                  scipy.signal.lfilter([0.2, -0.4, 0.1], [1.0], u[:, 1])], axis=1)
    f, suu, syu, syy = (np.asarray(a) for a in twr_multi.spectral_matrices(u, y, fs, nper))
    for i in range(3):
        for j in range(3):
            fr, ref = scipy.signal.csd(u[:, j], u[:, i], fs=fs, nperseg=nper)
            np.testing.assert_allclose(suu[:, i, j], ref, rtol=1e-10, atol=1e-14)
        for o in range(2):
            _, ref = scipy.signal.csd(u[:, i], y[:, o], fs=fs, nperseg=nper)
            np.testing.assert_allclose(syu[:, o, i], ref, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(f, fr)
    np.testing.assert_allclose(syy, scipy.signal.welch(y, fs=fs, nperseg=nper, axis=0)[1], rtol=1e-10, atol=1e-14)


def test_one_input_is_the_quarter_car_twr():
    rng = np.random.default_rng(1)
    x = rng.standard_normal(3000)
    y = np.stack([scipy.signal.lfilter([0.6, 0.3], [1.0, -0.2], x), scipy.signal.lfilter([1.0, -0.5, 0.2], [1.0], x)], 1)
    y = y + 0.05 * rng.standard_normal(y.shape)
    a = twr_multi.h1_estimate(x[:, None], y, 1000.0, 128)
    b = twr.h1_estimate(x, y, 1000.0, 128)
    np.testing.assert_allclose(a.frf[:, :, 0], b.frf, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(a.coherence, b.coherence, rtol=1e-9, atol=1e-12)
    kw = dict(band_hz=(20.0, 300.0), regularization=1e-2, rcond=0.05, taper_hz=10.0)
    ga = twr_multi.inverse_gain(a.frf, a.freqs_hz, weights=np.array([0.3, 1.0]), **kw)
    gb = twr.inverse_gain(b.frf, b.freqs_hz, weights=(0.3, 1.0), **kw)
    np.testing.assert_allclose(ga[:, 0, :], gb, rtol=1e-9, atol=1e-12)


@pytest.fixture(scope="module")
def frf_case():
    rng = np.random.default_rng(2)
    n_f = 40
    H = rng.standard_normal((n_f, 8, 4)) + 1j * rng.standard_normal((n_f, 8, 4))
    H[5] *= np.array([1.0, 1.0, 1.0, 1e-3])[None, :]  # one ill-conditioned bin
    return np.linspace(0.0, 100.0, n_f), H


def test_pinv_per_bin_equals_numpy_pinv(frf_case):
    f, H = frf_case
    g = np.asarray(twr_multi.inverse_gain(H, f, band_hz=(0.0, 100.0), regularization=0.0, rcond=0.0))
    np.testing.assert_allclose(g, np.linalg.pinv(H), rtol=1e-9, atol=1e-12)


def test_tikhonov_equals_lstsq_and_truncation_drops_small_directions(frf_case):
    f, H = frf_case
    w = np.linspace(0.2, 1.0, 8)
    reg, band = 1e-2, (10.0, 90.0)
    g = np.asarray(twr_multi.inverse_gain(H, f, weights=w, band_hz=band, regularization=reg))
    inside = (f >= band[0]) & (f <= band[1])
    peak = max(np.linalg.svd(np.sqrt(w)[:, None] * H[k], compute_uv=False)[0] for k in np.flatnonzero(inside))
    for k in range(len(f)):
        if not inside[k]:
            assert np.all(g[k] == 0)
            continue
        # argmin ||sqrt(W)(H G - I)||^2 + lam ||G||^2: the stacked least-squares problem
        A = np.vstack([np.sqrt(w)[:, None] * H[k], np.sqrt(reg) * peak * np.eye(4)])
        B = np.vstack([np.diag(np.sqrt(w)), np.zeros((4, 8))])
        ref = np.linalg.lstsq(A, B, rcond=None)[0]
        np.testing.assert_allclose(g[k], ref, rtol=1e-8, atol=1e-12)
    # truncation: the bin with a 1e-3 column loses that direction
    gt = np.asarray(twr_multi.inverse_gain(H, f, band_hz=(0.0, 100.0), regularization=0.0, rcond=0.01))
    peak_all = max(np.linalg.svd(H[k], compute_uv=False)[0] for k in range(len(f)))
    U, s, Vh = np.linalg.svd(H[5], full_matrices=False)
    keep = s >= 0.01 * peak_all
    assert keep.sum() == 3
    np.testing.assert_allclose(gt[5], (Vh[keep].conj().T / s[keep]) @ U[:, keep].conj().T, rtol=1e-9, atol=1e-12)


def test_kernel_apply_is_the_per_bin_matrix_product():
    rng = np.random.default_rng(3)
    nper, n = 64, 640
    f = np.fft.rfftfreq(nper)
    gain = rng.standard_normal((len(f), 2, 3)) + 1j * rng.standard_normal((len(f), 2, 3))
    gain[0].imag = 0
    gain[-1].imag = 0
    k = np.asarray(twr_multi.inverse_kernel(gain, nper))
    s = rng.standard_normal((n, 3))
    c = np.asarray(twr_multi.apply_inverse(k, s))
    # direct two-sided convolution: c_i[k] = sum_o sum_j K_io[j + L//2] s_o[k - j]
    ref = np.zeros((n, 2))
    for i in range(2):
        for o in range(3):
            full = np.convolve(s[:, o], k[:, i, o])
            ref[:, i] += full[nper // 2 : nper // 2 + n]
    np.testing.assert_allclose(c, ref, rtol=0, atol=1e-10)


@pytest.fixture(scope="module")
def full_car_200hz():
    """The full car as the rig (tustin, one sample of delay) at 200 Hz, identified with 240 s of
    simultaneous white excitation on the four pans (0.05 m/s each)."""
    fs, nper = 200.0, 2048
    dss = four_post.rig_model(four_post.IdentificationSetup(fs=fs))
    est, _, _ = twr_multi.identify_frf(jax.random.PRNGKey(0), dss, int(240 * fs), signals.cascade_sos([], fs), 0.05, nper)
    return fs, nper, dss, est


def test_h1_matches_the_models_frf_matrix_on_noise_free_data(full_car_200hz):
    _, _, dss, est = full_car_200hz
    f = np.asarray(est.freqs_hz)
    H, Ht = np.asarray(est.frf), np.asarray(plant.frequency_response_matrix(dss, jnp.asarray(f)))
    peak = np.abs(Ht).max(axis=(0, 2))[None, :, None]  # each output's largest |H| over f and inputs
    low, mid = (f >= 0.5) & (f < 2.0), (f >= 2.0) & (f <= 90.0)
    # noise-free: what is left is Welch's leakage (the body modes ring ~0.4 s in 10 s segments)
    assert np.max(np.abs(H[mid] - Ht[mid]) / peak) < 0.02
    assert np.max(np.abs(H[low] - Ht[low]) / peak) < 0.05
    assert np.min(np.asarray(est.coherence)[mid]) > 0.99


def test_iterations_on_a_class_c_road(full_car_200hz):
    fs, nper, dss, est = full_car_200hz
    road = Iso8608Road(speed_m_s=20.0, duration_s=60.0, iso8608_class="C", seed=1)
    desired = signals_np.road_response(road, plant.FullCarParams.full_car(), fs)  # zoh, no delay
    band = (0.2, 80.0)
    w = four_post.relative_weights(desired)  # equal weight on each channel's relative error
    k = twr_multi.inverse_kernel(twr_multi.inverse_gain(est.frf, est.freqs_hz, weights=w, band_hz=band,
                                                        regularization=1e-4, taper_hz=0.1), nper)
    res = twr_multi.iterate(dss, desired, k, alpha=1.0, n_iter=6)
    pct = np.asarray(res.rms_error_pct)
    assert not bool(res.diverged)
    assert np.all(pct[-1] < pct[0]) and np.all(pct[2] < pct[1])
    # measured (200 Hz): sprung 0.88-1.05 %, in band 0.59-0.68 % on every channel; the wheels'
    # whole-band 14.5-15.2 % is the desired content above 80 Hz, which the tustin rig (a zero at
    # fs/2) cannot follow — the zoh desired responses can
    assert np.max(pct[-1, :4]) < 1.5, pct[-1]
    assert np.max(pct[-1, 4:]) < 16.0, pct[-1]
    in_band = four_post.band_limited_error_pct(np.asarray(res.error), desired, fs, band)
    assert np.max(in_band) < 1.0, in_band


def test_bad_shapes_are_named():
    dss = four_post.rig_model(four_post.IdentificationSetup(fs=100.0))
    with pytest.raises(ValueError, match=r"desired must be \(n, 8\)"):
        twr_multi.iterate(dss, np.zeros((100, 2)), np.zeros((16, 4, 8)))
    with pytest.raises(ValueError, match=r"kernel must be \(L, 4, 8\)"):
        twr_multi.iterate(dss, np.zeros((100, 8)), np.zeros((16, 8, 4)))
    with pytest.raises(ValueError, match="frf must be"):
        twr_multi.inverse_gain(np.zeros((5, 8)), np.arange(5.0))
