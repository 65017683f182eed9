"""qcar_jax.twr against references we did not write: scipy.signal (csd / welch / coherence /
freqz), a known FIR plant with its exact FRF, and the analytic fixed point of the iteration.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from qcar_jax import plant, signals, twr

FS = 1000.0
NPERSEG = 256


# ----------------------------------------------------------------- a known linear FIR plant
H_S = np.array([0.6, 0.3, -0.1, 0.05])  # sprung path, minimum phase
H_U = np.array([1.0, -0.5, 0.2, 0.1, -0.05])  # unsprung path, minimum phase


def fir_rig(h_s=H_S, h_u=H_U, fs=FS) -> plant.StateSpace:
    """Shift-register state space of two FIR paths sharing one input (x_k = [u_{k-1}, …])."""
    L = max(len(h_s), len(h_u))
    hs = np.zeros(L)
    hs[: len(h_s)] = h_s
    hu = np.zeros(L)
    hu[: len(h_u)] = h_u
    n = L - 1
    A = np.eye(n, k=-1)
    B = np.zeros((n, 1))
    B[0, 0] = 1.0
    C = np.stack([hs[1:], hu[1:]])
    D = np.array([[hs[0]], [hu[0]]])
    return plant.StateSpace(jnp.asarray(A), jnp.asarray(B), jnp.asarray(C), jnp.asarray(D), 1.0 / fs)


def exact_frf(freqs):
    _, hs = scipy.signal.freqz(H_S, worN=freqs, fs=FS)
    _, hu = scipy.signal.freqz(H_U, worN=freqs, fs=FS)
    return np.stack([hs, hu], axis=1)


@pytest.fixture(scope="module")
def fir_case():
    """A record whose desired response is exactly reachable: y_d = h ∗ s, s band-limited and
    zero in the first / last 2·NPERSEG samples (so linear = circular convolution)."""
    n = 16 * NPERSEG
    rng = np.random.default_rng(3)
    core = scipy.signal.sosfilt(scipy.signal.butter(6, 150.0, fs=FS, output="sos"), rng.standard_normal(n - 4 * NPERSEG))
    s = np.zeros(n)
    s[2 * NPERSEG : n - 2 * NPERSEG] = core * scipy.signal.windows.tukey(core.size, 0.2)
    yd = np.stack([np.convolve(H_S, s)[:n], np.convolve(H_U, s)[:n]], axis=1)
    return fir_rig(), s, yd


def test_fir_rig_is_the_fir_plant(fir_case):
    dss, s, yd = fir_case
    np.testing.assert_allclose(np.asarray(plant.simulate(dss, jnp.asarray(s))), yd, atol=1e-12)


# ----------------------------------------------------------------- spectra and H1 vs scipy
def test_cross_spectra_and_coherence_equal_scipy():
    rng = np.random.default_rng(0)
    x = rng.standard_normal(5000)
    y = np.stack([scipy.signal.lfilter([1, 0.5], [1, -0.3], x), scipy.signal.lfilter(H_U, [1.0], x)], 1)
    y += 0.2 * rng.standard_normal(y.shape)
    for noverlap in (None, 64):
        f, sxx, sxy, syy = twr.cross_spectra(x, y, FS, NPERSEG, noverlap)
        kw = dict(fs=FS, nperseg=NPERSEG, noverlap=noverlap)
        fr, pxx = scipy.signal.welch(x, **kw)
        np.testing.assert_allclose(np.asarray(f), fr)
        np.testing.assert_allclose(np.asarray(sxx), pxx, rtol=1e-10)
        est = twr.h1_estimate(x, y, FS, NPERSEG, noverlap)
        for j in range(2):
            _, pxy = scipy.signal.csd(x, y[:, j], **kw)
            _, pyy = scipy.signal.welch(y[:, j], **kw)
            _, coh = scipy.signal.coherence(x, y[:, j], **kw)
            np.testing.assert_allclose(np.asarray(sxy[:, j]), pxy, rtol=1e-10, atol=1e-14)
            np.testing.assert_allclose(np.asarray(syy[:, j]), pyy, rtol=1e-10)
            np.testing.assert_allclose(np.asarray(est.coherence[:, j]), coh, atol=1e-10)
            np.testing.assert_allclose(np.asarray(est.frf[:, j]), pxy / pxx, rtol=1e-10)


def test_h1_matches_true_frf_where_coherence_is_high():
    """The thesis rig (Tustin, 1 kHz) excited with the §5.2.2 noise and noisy sensors: where
    γ² > 0.95 the H1 estimate agrees with plant.frequency_response within its random error
    (Bendat & Piersol: ε = √((1 − γ²) / (2 n_d γ²)) with n_d averages; we allow 0.5 % + 6 ε,
    i.e. ≤ 7 % at γ² = 0.95 — seen: ≤ 4.4 ε over three seeds) and to < 1 % in the median;
    the noise makes the coherence drop where the excitation has no power."""
    rig = plant.discretize(plant.continuous_ss(plant.QuarterCarParams.thesis()), FS, "tustin")
    sos = signals.cascade_sos([{"order": 4, "cutoff_hz": 60.0}], FS)
    nps = 1024
    ident = jax.jit(lambda k: twr.identify_frf(k, rig, 40000, sos, 0.05, nps, noise_rms=jnp.array([0.002, 0.005]))[0])
    est = ident(jax.random.PRNGKey(0))
    f = np.asarray(est.freqs_hz)
    true = np.asarray(plant.frequency_response(rig, jnp.asarray(f)))
    coh = np.asarray(est.coherence)
    frf = np.asarray(est.frf)
    good = coh > 0.95
    band = (f >= 2.0) & (f <= 60.0)
    assert good[band].mean(axis=0).min() > 0.9  # the band of the excitation is well identified
    assert (coh[f > 200.0] < 0.5).all()  # no excitation, only noise: coherence collapses
    rel = np.abs(frf - true) / np.abs(true)
    n_d = (40000 - nps) // (nps // 2) + 1
    eps = np.sqrt((1 - coh) / (2 * n_d * coh))
    assert np.all(rel[good] <= 0.005 + 6 * eps[good])
    assert np.median(rel[good & band[:, None]]) < 0.01


def test_h1_of_fir_plant_equals_freqz():
    """Noise-free FIR plant, broadband input: H1 equals the exact FRF to 0.5 % of its peak
    at every bin (what is left is the segment-edge effect: a 5-tap FIR's output near a
    segment start depends on input before it, ~ taps / nperseg, averaged over 59 segments)."""
    rng = np.random.default_rng(1)
    x = rng.standard_normal(30 * NPERSEG)
    y = np.asarray(plant.simulate(fir_rig(), jnp.asarray(x)))
    est = twr.h1_estimate(x, y, FS, NPERSEG)
    true = exact_frf(np.asarray(est.freqs_hz))
    assert np.asarray(est.coherence).min() > 0.99
    np.testing.assert_allclose(np.asarray(est.frf), true, rtol=0, atol=5e-3 * np.abs(true).max())


# ----------------------------------------------------------------- the iteration on a known plant
def _grid_ratio(err, yd, n_sub):
    """|E(f)/Y(f)| on the FRF grid (every n_sub-th bin of the record's FFT)."""
    E = np.fft.rfft(err, axis=0)[::n_sub]
    Y = np.fft.rfft(yd, axis=0)[::n_sub]
    return E / Y


@pytest.fixture(scope="module")
def iterate_jit(fir_case):
    dss = fir_case[0]  # the plant's dt must be concrete (metrics design filters at fs)
    jitted = jax.jit(lambda yd, k, a, g: twr.iterate(dss, yd, k, alpha=a, n_iter=3, initial_gain=g))
    return lambda _dss, yd, k, a, g: jitted(yd, k, a, g)


def test_alpha1_exact_frf_converges_in_one_iteration_to_regularised_inverse(fir_case, iterate_jit):
    """α = 1, exact FRF, unsprung reference: after ONE playback the error spectrum on the
    FRF grid is E/Y_d = λ/(|H_u|² + λ) inside the band (the Wiener-like / Tikhonov residual)
    and 1 outside (nothing inverted there); the sprung path, reachable from the same drive,
    gets the same in-band residual."""
    dss, s, yd = fir_case
    n_sub = yd.shape[0] // NPERSEG
    fk = np.fft.rfftfreq(NPERSEG, 1.0 / FS)
    H = exact_frf(fk)
    band = (20.0, 300.0)
    reg = 1e-3
    G = twr.inverse_gain(jnp.asarray(H), jnp.asarray(fk), band_hz=band, regularization=reg)
    K = twr.inverse_kernel(G, NPERSEG)
    r = iterate_jit(dss, jnp.asarray(yd), K, 1.0, 1.0)
    inb = (fk >= band[0]) & (fk <= band[1])
    out = ~inb & (fk > 0) & (fk < FS / 2)
    p = np.abs(H[:, 1]) ** 2
    lam = reg * p[inb].max()
    ratio = _grid_ratio(np.asarray(yd) - np.asarray(plant.simulate(dss, r.drive)), yd, n_sub)
    # iteration 1's error, straight from the result of the first playback
    e1 = np.asarray(yd) - np.asarray(plant.simulate(dss, twr.apply_inverse(K, jnp.asarray(yd))))
    r1 = _grid_ratio(e1, yd, n_sub)
    np.testing.assert_allclose(r1[inb, 1], lam / (p[inb] + lam), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(r1[inb, 0], lam / (p[inb] + lam), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(r1[out], 1.0, atol=1e-9)
    # the recorded per-iteration metric of playback 1 is that error's RMS %
    pct1 = 100 * np.sqrt(np.mean(e1**2, axis=0) / np.mean(yd**2, axis=0))
    np.testing.assert_allclose(np.asarray(r.rms_error_pct[0]), pct1, rtol=1e-9)
    # playback n: (1 − HG)^n residual in band — already converged after one (λ small)
    np.testing.assert_allclose(ratio[inb, 1], (lam / (p[inb] + lam)) ** 3, rtol=1e-5, atol=1e-11)
    # full band, tiny λ: the first drive IS the signal that made y_d, and the error vanishes
    G = twr.inverse_gain(jnp.asarray(H), jnp.asarray(fk), band_hz=(0.0, FS / 2), regularization=1e-10)
    r = iterate_jit(dss, jnp.asarray(yd), twr.inverse_kernel(G, NPERSEG), 1.0, 1.0)
    u1 = np.asarray(twr.apply_inverse(twr.inverse_kernel(G, NPERSEG), jnp.asarray(yd)))
    assert np.sqrt(np.mean((u1 - s) ** 2) / np.mean(s**2)) < 1e-6
    assert np.asarray(r.rms_error_pct).max() < 1e-4


def test_learning_factor_and_initial_gain_follow_the_analytic_recursion(fir_case, iterate_jit):
    """e_n = (1 − αHG)^{n−1} (1 − g HG) y_d at every FRF bin (α = 0.5, g = 0.8, both
    outputs weighted): the update u_{n+1} = u_n + α H⁻¹ e_n exactly."""
    dss, _s, yd = fir_case
    n_sub = yd.shape[0] // NPERSEG
    fk = np.fft.rfftfreq(NPERSEG, 1.0 / FS)
    H = exact_frf(fk)
    w = np.array([2.0, 1.0])
    G = twr.inverse_gain(jnp.asarray(H), jnp.asarray(fk), weights=w, band_hz=(0.0, FS / 2), regularization=1e-2)
    K = twr.inverse_kernel(G, NPERSEG)
    alpha, g = 0.5, 0.8
    r = iterate_jit(dss, jnp.asarray(yd), K, alpha, g)
    hg = np.sum(H * np.asarray(G), axis=1)  # Σ_i H_i G_i per bin
    # the drive of playback 3 is u_3; its error ratio:
    ratio = _grid_ratio(np.asarray(r.error), yd, n_sub)
    pred = (1 - alpha * hg) ** 2 * (1 - g * hg)
    sel = (fk > 0) & (fk < FS / 2)
    for j in range(2):
        np.testing.assert_allclose(ratio[sel, j], pred[sel], rtol=1e-6, atol=1e-10)
    # the metric history decreases geometrically as predicted by Parseval on the grid
    assert np.all(np.diff(np.asarray(r.rms_error_pct), axis=0) < 0)
    assert not bool(r.diverged)


def test_divergence_is_flagged_not_raised(fir_case, iterate_jit):
    """α = 3 with an exact inverse over-corrects: |1 − α| = 2, the error doubles each pass
    and passes the 1000 % limit → flagged, drive frozen, all finite."""
    dss, _s, yd = fir_case
    fk = np.fft.rfftfreq(NPERSEG, 1.0 / FS)
    G = twr.inverse_gain(jnp.asarray(exact_frf(fk)), jnp.asarray(fk), band_hz=(0.0, FS / 2), regularization=1e-10)
    K = twr.inverse_kernel(G, NPERSEG)
    r = twr.iterate(dss, jnp.asarray(yd), K, alpha=3.0, n_iter=16, initial_gain=1.0 + 1e-3)
    pct = np.asarray(r.rms_error_pct)
    assert bool(r.diverged)
    assert np.all(np.isfinite(pct)) and np.all(np.isfinite(np.asarray(r.drive)))
    # 0.1 % → ×2 per pass: 0.1, 0.2, 0.4, … passes 1000 % at pass 15, then the drive is frozen
    np.testing.assert_allclose(pct[1:15, 1] / pct[:14, 1], 2.0, rtol=1e-4)
    assert pct[13, 1] < 1e3 < pct[14, 1]
    np.testing.assert_allclose(pct[15], pct[14], rtol=1e-12)


def test_drive_limit_clips():
    dss = fir_rig()
    yd = jnp.asarray(np.random.default_rng(0).standard_normal((1024, 2)))
    fk = np.fft.rfftfreq(NPERSEG, 1.0 / FS)
    K = twr.inverse_kernel(twr.inverse_gain(jnp.asarray(exact_frf(fk)), jnp.asarray(fk), band_hz=(0, 500)), NPERSEG)
    r = twr.iterate(dss, yd, K, alpha=1.0, n_iter=2, drive_limit=0.3)
    assert float(np.max(np.abs(np.asarray(r.drive)))) <= 0.3 + 1e-15
    np.testing.assert_allclose(np.asarray(r.drive_peak), 0.3)


def test_inverse_kernel_apply_is_noncausal_convolution():
    """apply_inverse == numpy full convolution with the kernel, re-centred at lag L//2."""
    rng = np.random.default_rng(2)
    k = rng.standard_normal((16, 2))
    x = rng.standard_normal((100, 2))
    got = np.asarray(twr.apply_inverse(jnp.asarray(k), jnp.asarray(x)))
    full = np.convolve(k[:, 0], x[:, 0]) + np.convolve(k[:, 1], x[:, 1])
    np.testing.assert_allclose(got, full[8 : 8 + 100], atol=1e-12)
    # the kernel of a pure one-sample delay's inverse (an advance) sits at lag −1
    g = np.exp(2j * np.pi * np.fft.rfftfreq(16))[:, None] * np.array([[0.0, 1.0]])
    kern = np.asarray(twr.inverse_kernel(jnp.asarray(g), 16))
    np.testing.assert_allclose(kern[:, 1], np.eye(16)[7], atol=1e-12)


def test_rcond_and_coherence_thresholds_zero_bins():
    fk = np.arange(129) * 4.0  # Hz
    H = np.stack([np.ones(129), np.where(fk > 250, 1e-3, 1.0)], axis=1).astype(complex)
    G = np.asarray(twr.inverse_gain(jnp.asarray(H), jnp.asarray(fk), band_hz=(0, 500), regularization=0.0, rcond=1e-2))
    np.testing.assert_allclose(G[fk <= 250, 1], 1.0)
    assert np.all(G[fk > 250] == 0)
    coh = np.stack([np.ones(129), np.where(fk < 100, 0.5, 1.0)], axis=1)
    G = np.asarray(twr.inverse_gain(jnp.asarray(H), jnp.asarray(fk), band_hz=(0, 500), coherence=coh, min_coherence=0.8))
    assert np.all(G[fk < 100] == 0) and np.all(G[(fk >= 100) & (fk <= 250), 1] != 0)
    # raised-cosine taper: 0.5 half way through the roll-off, zero beyond it
    G = np.asarray(twr.inverse_gain(jnp.ones((129, 2)) * jnp.array([0.0, 1.0]), jnp.asarray(fk), band_hz=(100, 200), regularization=0.0, taper_hz=48.0))
    np.testing.assert_allclose(G[fk == 224.0, 1], [0.5], atol=1e-12)
    np.testing.assert_allclose(G[fk == 76.0, 1], [0.5], atol=1e-12)
    assert np.all(G[fk > 250, 1] == 0) and np.all(G[(fk >= 100) & (fk <= 200), 1] == 1.0)


# ----------------------------------------------------------------- the sweep entry point
def test_twr_sweep_batches_and_groups_like_single_runs():
    """Two nperseg groups, a vmap over α / λ / seed inside the first: each config's metrics
    equal the same config run alone through identify → invert → iterate."""
    rig = plant.discretize(plant.continuous_ss(plant.QuarterCarParams.thesis()), FS, "tustin")
    record = jax.jit(lambda k: plant.simulate(rig, signals.band_limited_noise(k, 1000, [{"order": 4, "cutoff_hz": 40}], 0.05, FS)))
    yd = record(jax.random.PRNGKey(5))  # (one compile instead of op-by-op dispatch)
    base = {"id_duration_s": 2.0, "n_iter": 3, "band_hz": [1.0, 150.0], "excitation": {"filters": [{"order": 4, "cutoff_hz": 100}], "rms": 0.05}}
    cfgs = [
        {**base, "alpha": 1.0, "nperseg": 128, "reference": "both"},
        {**base, "alpha": 0.5, "regularization": 1e-2, "nperseg": 256, "seed": 1},
        {**base, "alpha": 1.0, "nperseg": 256},
    ]
    out = twr.twr_sweep(cfgs, dss=rig, desired=yd)
    assert [o["config"].alpha for o in out] == [1.0, 0.5, 1.0]

    @functools.partial(jax.jit, static_argnames="nperseg")
    def alone(key, sos, weights, band_hz, regularization, taper_hz, alpha, *, nperseg):
        """One config through identify → invert → iterate (one compile per nperseg)."""
        est, _, _ = twr.identify_frf(key, rig, 2000, sos, 0.05, nperseg)
        G = twr.inverse_gain(est.frf, est.freqs_hz, weights=weights, band_hz=band_hz, regularization=regularization, taper_hz=taper_hz)
        return twr.iterate(rig, yd, twr.inverse_kernel(G, nperseg), alpha=alpha, n_iter=3).rms_error_pct

    for c, o in zip(cfgs[:2], out[:2], strict=True):
        cc = twr.parse_twr(c, FS)
        sos = signals.cascade_sos(cc.excitation.filter_dicts(), FS)
        pct = alone(jax.random.PRNGKey(cc.seed), sos, twr.reference_weights(cc.reference, yd), jnp.asarray(cc.band_hz),
                    cc.regularization, cc.taper_hz, cc.alpha, nperseg=cc.nperseg)
        np.testing.assert_allclose(o["rms_error_pct"], np.asarray(pct), rtol=1e-8)
    for o in out:
        np.testing.assert_allclose(o["rig_time_s"], [3.0, 4.0, 5.0])
        assert o["rms_error_pct"].shape == (3, 2) and o["final_drive"].shape == (1000,)
        assert set(o["convergence_rig_time_s"]) <= {3.0, 4.0, 5.0}
    assert out[2]["rms_error_pct"][-1, 1] < 10.0  # it does replicate (unsprung reference)
    assert out[1]["rms_error_pct"][-1, 1] != out[2]["rms_error_pct"][-1, 1]


def test_convergence_iteration():
    p = np.array([[50.0, 40.0], [10.0, 1.2], [1.5, 1.1], [1.1, 1.0], [1.0, 1.0]])
    # sprung: 1.5 is +3.5 dB off the final 1.0 → converged from index 3; unsprung from 1
    np.testing.assert_array_equal(twr.convergence_iteration(p), [3, 1])
    np.testing.assert_array_equal(twr.convergence_iteration(p[:, ::-1], tol_db=4.0), [1, 2])


@pytest.mark.parametrize(
    "cfg, key",
    [
        ({"alpha": 0}, "alpha"),
        ({"alpha": "x"}, "alpha"),
        ({"nperseg": 4}, "nperseg"),
        ({"nperseg": 2048, "id_duration_s": 1.0}, "nperseg"),
        ({"band_hz": [50, 10]}, "band_hz"),
        ({"reference": "roof"}, "reference"),
        ({"reference": [0, 0]}, "reference"),
        ({"n_iter": 0}, "n_iter"),
        ({"bogus": 1}, "bogus"),
        ({"excitation": {"rms": -1}}, "excitation"),
        ({"min_coherence": 2}, "min_coherence"),
    ],
)
def test_bad_config_names_the_key(cfg, key):
    with pytest.raises(ValueError, match=key):
        twr.parse_twr(cfg, FS)


def test_bad_arrays():
    with pytest.raises(ValueError, match="nperseg"):
        twr.cross_spectra(np.zeros(100), np.zeros((100, 2)), FS, 256)
    with pytest.raises(ValueError, match="y must be"):
        twr.cross_spectra(np.zeros(1000), np.zeros((999, 2)), FS, 256)
    with pytest.raises(ValueError, match="desired"):
        twr.twr_sweep([{}], dss=fir_rig(), desired=np.zeros((100, 3)))
