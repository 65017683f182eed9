"""Signal tools against scipy.signal."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from qcar_jax import signals

RIG_EXCITATION = [{"order": 1, "cutoff_hz": 4.0}, {"order": 4, "cutoff_hz": 85.0}]


@pytest.mark.parametrize("order,cutoff,btype", [(1, 4.0, "low"), (4, 60.0, "low"), (2, 0.3, "low"), (2, 0.5, "high")])
def test_butter_matches_scipy(order, cutoff, btype):
    b, a = signals.butter(order, cutoff, 1000.0, btype)
    rb, ra = scipy.signal.butter(order, cutoff, btype=btype, fs=1000.0)
    np.testing.assert_allclose(b, rb, rtol=1e-12)
    np.testing.assert_allclose(a, ra, rtol=1e-12)


def test_cascade_is_product_of_responses():
    b, a = signals.cascade(RIG_EXCITATION, 1000.0)
    f = np.array([1.0, 4.0, 40.0, 85.0, 200.0])
    _, h = scipy.signal.freqz(b, a, worN=f, fs=1000.0)
    _, h1 = scipy.signal.freqz(*scipy.signal.butter(1, 4.0, fs=1000.0), worN=f, fs=1000.0)
    _, h2 = scipy.signal.freqz(*scipy.signal.butter(4, 85.0, fs=1000.0), worN=f, fs=1000.0)
    np.testing.assert_allclose(h, h1 * h2, rtol=1e-10)
    # the rig excitation crosses -20 dB near 40 Hz (§6.3.2)
    assert -22 < 20 * np.log10(abs(h[2])) < -18
    sos = signals.cascade_sos(RIG_EXCITATION, 1000.0)
    _, hs = scipy.signal.sosfreqz(sos, worN=f, fs=1000.0)
    np.testing.assert_allclose(hs, h, rtol=1e-9)


@pytest.mark.parametrize("filters", [[{"order": 4, "cutoff_hz": 60.0}], RIG_EXCITATION, [{"order": 2, "cutoff_hz": 5.0, "btype": "high"}]])
def test_lfilter_matches_scipy(filters):
    b, a = signals.cascade(filters, 1000.0)
    x = np.random.default_rng(0).standard_normal(4000)
    np.testing.assert_allclose(np.asarray(signals.lfilter(b, a, x)), scipy.signal.lfilter(b, a, x), rtol=0, atol=1e-10)


def test_lfilter_fir_and_state_in_state_out():
    b = np.array([0.5, -0.2, 0.1, 0.05])
    x = np.random.default_rng(1).standard_normal(1000)
    np.testing.assert_allclose(np.asarray(signals.lfilter(b, [1.0], x)), scipy.signal.lfilter(b, [1.0], x), atol=1e-12)
    b, a = signals.cascade(RIG_EXCITATION, 1000.0)
    zi = scipy.signal.lfilter_zi(b, a) * 0.3
    y, zf = signals.lfilter(b, a, x, zi=zi)
    ry, rzf = scipy.signal.lfilter(b, a, x, zi=zi)
    np.testing.assert_allclose(y, ry, atol=1e-10)
    np.testing.assert_allclose(zf, rzf, atol=1e-10)
    # block by block equals one shot
    z = np.zeros(len(a) - 1)
    parts = []
    for chunk in np.split(x, [137, 500, 501]):
        yc, z = signals.lfilter(b, a, chunk, zi=z)
        parts.append(np.asarray(yc))
    np.testing.assert_allclose(np.concatenate(parts), scipy.signal.lfilter(b, a, x), atol=1e-10)


def test_sosfilt_matches_scipy_with_state():
    sos = signals.cascade_sos(RIG_EXCITATION, 1000.0)
    x = np.random.default_rng(2).standard_normal(3000)
    zi = np.random.default_rng(3).standard_normal((sos.shape[0], 2))
    y, zf = signals.sosfilt(sos, x, zi=zi)
    ry, rzf = scipy.signal.sosfilt(sos, x, zi=zi)
    np.testing.assert_allclose(y, ry, atol=1e-10)
    np.testing.assert_allclose(zf, rzf, atol=1e-10)


def test_band_limited_noise_rms_and_spectrum():
    fs = 1000.0
    x = np.asarray(signals.band_limited_noise(jax.random.PRNGKey(0), 200_000, [{"order": 4, "cutoff_hz": 60.0}], 0.7, fs))
    assert np.sqrt(np.mean(x**2)) == pytest.approx(0.7, rel=1e-9)
    f, p = scipy.signal.welch(x, fs=fs, nperseg=2048)
    # 4th-order Butterworth: -3 dB at 60 Hz, about -48 dB one octave above 120 Hz... relative to passband
    pb = p[(f > 5) & (f < 30)].mean()
    at60 = p[np.argmin(abs(f - 60))]
    at240 = p[np.argmin(abs(f - 240))]
    assert 10 * np.log10(at60 / pb) == pytest.approx(-3.0, abs=1.0)
    assert 10 * np.log10(at240 / pb) < -40
    # reproducible from the key
    y = signals.band_limited_noise(jax.random.PRNGKey(0), 200_000, [{"order": 4, "cutoff_hz": 60.0}], 0.7, fs)
    np.testing.assert_array_equal(x, np.asarray(y))


def test_power_envelope_db_of_sine_and_against_scipy():
    fs = 1000.0
    t = np.arange(60_000) / fs
    x = 2.0 * np.sin(2 * np.pi * 10 * t)  # mean power A^2/2 = 2 -> 3.01 dB
    env = np.asarray(signals.power_envelope_db(x, fs, 0.3, 2))
    assert env[-1] == pytest.approx(10 * np.log10(2.0), abs=0.1)
    ref = scipy.signal.sosfilt(scipy.signal.butter(4, 0.1, fs=fs, output="sos"), x**2)
    np.testing.assert_allclose(np.asarray(signals.power_envelope(x, fs, 0.1, 4)), ref, rtol=1e-8, atol=1e-12)
    two = np.stack([x, 0.5 * x], axis=1)
    env2 = np.asarray(signals.power_envelope_db(two, fs))
    np.testing.assert_allclose(env2[-1, 0] - env2[-1, 1], 20 * np.log10(2.0), atol=1e-6)


def test_lfilter_jit_and_grad():
    b, a = signals.butter(2, 20.0, 1000.0)
    x = jnp.asarray(np.random.default_rng(4).standard_normal(500))
    f = jax.jit(lambda g: jnp.sum(signals.lfilter(b, a, g * x) ** 2))
    g = jax.grad(f)(1.5)
    assert float(g) == pytest.approx(2 * 1.5 * float(jnp.sum(signals.lfilter(b, a, x) ** 2)), rel=1e-9)


def test_bad_inputs():
    with pytest.raises(ValueError, match="cutoff_hz"):
        signals.butter(4, 600.0, 1000.0)
    with pytest.raises(ValueError, match="order"):
        signals.butter(0, 60.0, 1000.0)
    with pytest.raises(ValueError, match="btype"):
        signals.butter(2, 60.0, 1000.0, "band")
    with pytest.raises(ValueError, match="fs"):
        signals.butter(2, 60.0, -1.0)
    with pytest.raises(ValueError, match=r"filters\[0\].*unknown"):
        signals.cascade([{"order": 2, "cutof_hz": 3}], 1000.0)
    with pytest.raises(ValueError, match="x must be 1-D"):
        signals.lfilter([1.0], [1.0], np.zeros((3, 3)))
    with pytest.raises(ValueError, match="zi"):
        signals.lfilter([1.0, 0.5], [1.0], np.zeros(5), zi=np.zeros(3))
    with pytest.raises(ValueError, match="rms"):
        signals.band_limited_noise(jax.random.PRNGKey(0), 10, [], 0.0)
