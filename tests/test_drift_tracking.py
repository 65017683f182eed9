"""Issue 18, the drifting rig: the floor of the plant of each time (checked against numpy lstsq and a
per-bin least-squares drive) and FxLMS with drift tracking (checked against a per-sample numpy loop)."""

import numpy as np
import pytest
import scipy.signal

from qcar_jax import plant
from qcar_jax.common import wiener
from qcar_jax.common.validation import fir_output
from qcar_jax.spec.compare import DriftTracking
from qcar_jax.studies import compare, scenarios

FS = 1000.0
P0 = plant.QuarterCarParams.thesis()


def _noise(n, seed, fc=50.0, rms=0.05):
    x = scipy.signal.lfilter(*scipy.signal.butter(4, fc, fs=FS), np.random.default_rng(seed).normal(size=n))
    return x * rms / np.sqrt(np.mean(x**2))


def _rig(**rel):
    return scenarios.Rig(P0, FS, drift=scenarios.check_drift({**rel, "duration_s": 10.0}, "plant.drift"))


def _record(n=4000, seed=1):
    """A target recorded on the undrifted rig: the road input through its plant, the input faded out
    over its last 40 % so that the record ends at rest (as the compare's faded records do)."""
    rig = scenarios.Rig(P0, FS)
    x = _noise(n, seed)
    k = int(0.4 * n)
    x[-k:] *= np.concatenate([0.5 * (1 + np.cos(np.linspace(0, np.pi, k // 2))), np.zeros(k - k // 2)])
    return np.asarray(rig.simulate(x, 0.0), float)


# --------------------------------------------------------------------------- the floor


def _lstsq_floor(h, d, n_taps, delay, c):
    """Independent reference: the joint FIR floor by numpy lstsq on the explicit regression matrix."""
    r = d[:, 1]
    n = d.shape[0]
    rows, rhs = [], []
    for i in range(2):
        g = np.convolve(h[i], r)[:n]
        G = np.stack([np.concatenate([np.zeros(j), g[: n - j]]) for j in range(n_taps)], axis=1)
        t = np.concatenate([np.zeros(delay), d[: n - delay, i]])
        rows.append(np.sqrt(c[i]) * G)
        rhs.append(np.sqrt(c[i]) * t)
    w = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)[0]
    out = []
    for i in range(2):
        g = np.convolve(h[i], r)[:n]
        y = np.convolve(g, w)[:n]
        t = np.concatenate([np.zeros(delay), d[: n - delay, i]])
        out.append(100 * np.sqrt(np.mean((t - y) ** 2) / np.mean(t**2)))
    return np.array(out)


def test_fir_floor_of_a_drifted_segment_matches_numpy_lstsq_and_rises_with_the_damper_drift():
    d = _record(3000)
    c = 1.0 / np.mean(d**2, axis=0)
    floors = []
    for rel in (0.0, -0.1, -0.3):
        rig = _rig(c_s=rel) if rel else scenarios.Rig(P0, FS)
        h = scenarios.plant_impulse(rig, 9.5, 3000)  # the segment at 9.5 s: c_s at 95 % of the drift
        ref = _lstsq_floor(h, d, 120, 40, c)
        got = scenarios.floors_over_time(rig, d, "unsprung", c, [9.5], n_taps=120, delay=40, impulse_taps=3000)
        # Floors.joint is loaded Cholesky + refinement: within 2 % (relative) above the exact lstsq floor
        assert np.all(got["fir_floor_pct"][0] >= ref * (1 - 1e-6)), (got, ref)
        np.testing.assert_allclose(got["fir_floor_pct"][0], ref, rtol=0.02)
        floors.append(ref)
    # a softer damper on the rig than on the car the target was recorded with: the floor rises, monotonically
    assert np.all(floors[0] < floors[1]) and np.all(floors[1] < floors[2]), floors


def _per_bin_lstsq_bound(h, d, c):
    """Independent reference of single_input_bound: per FFT bin, numpy lstsq of the weighted 2×1 system."""
    nfft = d.shape[0] + h.shape[1]
    H = np.fft.rfft(h, nfft, axis=1)
    D = np.fft.rfft(d.T, nfft, axis=1)
    sq = np.sqrt(c)
    E = np.empty_like(D)
    for k in range(H.shape[1]):
        u = np.linalg.lstsq((sq * H[:, k])[:, None], sq * D[:, k], rcond=None)[0]
        E[:, k] = D[:, k] - H[:, k] * u[0]
    return 100 * np.sqrt(np.sum(np.abs(E) ** 2, axis=1) / np.sum(np.abs(D) ** 2, axis=1))


def test_single_input_bound_matches_per_bin_lstsq_and_the_physics_of_the_drift():
    d = _record(3000)
    c = np.array([1.0, 3.0]) / np.mean(d**2, axis=0)
    for rel in ({"c_s": -0.3}, {"k_u": -0.2}):
        h = scenarios.plant_impulse(_rig(**rel), 9.5, 2000)
        np.testing.assert_allclose(wiener.single_input_bound(h, d, c), _per_bin_lstsq_bound(h, d, c), rtol=1e-6)
    # the undrifted plant reproduces its own record (up to the impulse response's truncation)
    h0 = scenarios.plant_impulse(scenarios.Rig(P0, FS), 0.0, 2000)
    assert np.all(wiener.single_input_bound(h0, d, c) < 1e-3)
    # tyre drift (k_u) leaves the sprung / unsprung ratio, so the bound, unchanged; damper drift does not
    b_ku = scenarios.floors_over_time(_rig(k_u=-0.2), d, "unsprung", c, [9.5], impulse_taps=2000)["single_input_bound_pct"][0]
    b_cs = scenarios.floors_over_time(_rig(c_s=-0.3), d, "unsprung", c, [9.5], impulse_taps=2000)["single_input_bound_pct"][0]
    assert np.all(b_ku < 1e-3), b_ku
    assert np.all(b_cs > 1.0), b_cs
    # no FIR controller beats the bound (same weighting)
    h = scenarios.plant_impulse(_rig(c_s=-0.3), 9.5, 3000)
    ref = _lstsq_floor(h, d, 120, 40, c)
    assert np.sum(c * np.mean(d**2, 0) * b_cs**2) <= np.sum(c * np.mean(d**2, 0) * ref**2) * (1 + 1e-6)


# --------------------------------------------------------------------------- tracking


def _numpy_track(rig, d, models, n_taps, delay, mu, t0, w0, tracking, resolve):
    """Per-sample numpy loop of modified FxLMS with drift tracking (fxlms_track's documented steps)."""
    n, L = d.shape[0], models.shape[1]
    blk = int(round(tracking.refresh_s * FS))
    seg, (A, B, C, D) = rig.schedule(t0, n)
    r = d[:, 1]
    m = models.copy()
    w = w0.copy()
    x = np.zeros(A.shape[1])
    R = np.zeros(n_taps)
    U = np.zeros(L)  # drives, newest first (the modified error's and the models' LMS tap line)
    e_out, y_out, u_out = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n)
    pending = []
    next_resolve = tracking.resolve_s
    for a in range(0, n, blk):
        b = min(n, a + blk)
        for p in list(pending):
            if p[0] <= a / FS + 1e-9:
                w = p[1].copy()
                pending.remove(p)
        f = np.stack([np.convolve(m[i], r)[:n] for i in range(2)])  # the filtered reference of the current models
        F = np.zeros((2, n_taps))
        for j in range(n_taps):
            if a - 1 - j >= 0:
                F[:, j] = f[:, a - 1 - j]
        drives, resp = [], []
        for k in range(a, b):
            R = np.concatenate([[r[k]], R[:-1]])
            F = np.concatenate([f[:, k : k + 1], F[:, :-1]], axis=1)
            u = w @ R
            s = seg[k]
            y = C[s] @ x + D[s][:, 0] * u
            x = A[s] @ x + B[s][:, 0] * u
            dd = d[k - delay] if k >= delay else np.zeros(2)
            U = np.concatenate([[u], U[:-1]])
            e = dd - y
            e_mod = dd - (y - m @ U) - F @ w
            w = w + (mu * e_mod) @ F
            e_out[k], y_out[k], u_out[k] = e, y, u
            drives.append(u)
            resp.append(y)
        # NLMS re-identification on the block's drive and response (its own tap line, from rest)
        for k in range(a, b):
            X = np.array([u_out[k - j] if k - j >= 0 else 0.0 for j in range(L)])
            yhat = m @ X
            m = m + (tracking.model_mu_normalized / (1e-6 + X @ X)) * np.outer(y_out[k] - yhat, X)
        if tracking.resolve_s is not None and b / FS >= next_resolve - 1e-9 and b < n:
            pending.append((b / FS + tracking.resolve_latency_s, resolve(m)))
            next_resolve += tracking.resolve_s
    return w, e_out, y_out, u_out, m


def test_fxlms_track_equals_a_per_sample_numpy_loop():
    rig = _rig(c_s=-0.3, k_u=-0.2)
    d = _record(1300, 5)
    rig0 = scenarios.Rig(P0, FS)
    models = 0.9 * np.asarray(plant.impulse_response(rig0.plant0, 40), float).T  # 10 % off, and the rig drifts
    n_taps, delay = 24, 8
    mu = np.array([1e-4, 4e-4])
    w0 = np.random.default_rng(3).normal(size=n_taps) * 1e-3
    tracking = DriftTracking(model_mu_normalized=0.3, refresh_s=0.27, resolve_s=0.5, resolve_latency_s=0.2)

    def resolve(m):  # any off-line solve: here a deterministic function of the models (numpy, ridge LS on them)
        return _lstsq_w(m, d, n_taps, delay)

    ref = _numpy_track(rig, d, models, n_taps, delay, mu, 3.0, w0, tracking, resolve)
    got = scenarios.fxlms_track(rig, d, models, n_taps, delay, mu, t0=3.0, w0=w0, tracking=tracking, variant="modified", resolve=resolve)
    np.testing.assert_allclose(got.error, ref[1], rtol=1e-7, atol=1e-11)
    np.testing.assert_allclose(got.drive, ref[3], rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(got.weights, ref[0], rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(got.models, ref[4], rtol=1e-7, atol=1e-12)
    # resolves at 0.54 s (after 2 blocks) and 1.08 s; the first applied at the next boundary ≥ 0.74 s (0.81 s),
    # the second's due time (1.28 s) is past the end of the run
    assert [round(q["taken_s"], 3) for q in got.resolves] == [0.54, 1.08]
    assert got.resolves[0]["applied_s"] == pytest.approx(0.81) and got.resolves[1]["applied_s"] is None


def _lstsq_w(m, d, n_taps, delay):
    n = d.shape[0]
    r = d[:, 1]
    rows, rhs = [], []
    for i in range(2):
        g = np.convolve(m[i], r)[:n]
        rows.append(np.stack([np.concatenate([np.zeros(j), g[: n - j]]) for j in range(n_taps)], axis=1) / np.sqrt(np.mean(d[:, i] ** 2)))
        rhs.append(np.concatenate([np.zeros(delay), d[: n - delay, i]]) / np.sqrt(np.mean(d[:, i] ** 2)))
    G, t = np.concatenate(rows), np.concatenate(rhs)
    GtG = G.T @ G  # ridge-loaded (1e-3 of the mean eigenvalue): a well-conditioned solve, so that the two
    return np.linalg.solve(GtG + 1e-3 * np.trace(GtG) / n_taps * np.eye(n_taps), G.T @ t)  # runs' 1e-12 model differences stay small


def test_fxlms_track_default_resolve_by_conjugate_gradients_equals_direct_solves():
    """The default re-solve (conjugate gradients from the previous solution) gives the run that a
    direct Wiener solve at every re-solve gives, and reports its iterations."""
    from qcar_jax.common import warmstart

    rig = _rig(k_u=-0.2)
    d = _record(1500, 8)
    models = np.asarray(plant.impulse_response(scenarios.Rig(P0, FS).plant0, 60), float).T
    n_taps, delay, mu = 40, 10, np.array([2e-4, 6e-4])
    c = np.array([1.0, 0.5])
    tracking = DriftTracking(model_mu_normalized=0.3, refresh_s=0.25, resolve_s=0.5, resolve_latency_s=0.0)
    kw = dict(t0=1.0, tracking=tracking, variant="modified", path_weights=c)
    got = scenarios.fxlms_track(rig, d, models, n_taps, delay, mu, **kw)
    ref = scenarios.fxlms_track(rig, d, models, n_taps, delay, mu, **kw,
                                resolve=lambda m: warmstart.wiener_controller(m, d, n_taps, delay, path_weights=c))
    assert len(got.resolves) == 2 and all(q["converged"] and 0 < q["iterations"] <= 60 for q in got.resolves)
    assert all(q["applied_s"] is not None for q in got.resolves)
    np.testing.assert_allclose(got.error, ref.error, rtol=1e-5, atol=1e-7 * np.abs(ref.error).max())
    np.testing.assert_allclose(got.weights, ref.weights, rtol=1e-5, atol=1e-6 * np.abs(ref.weights).max())


def test_fxlms_track_with_tracking_off_is_fxlms_adapt():
    rig = _rig(c_s=-0.3)
    d = _record(2500, 6)
    models = np.asarray(plant.impulse_response(rig.plant0, 80), float).T
    mu = np.array([5e-4, 2e-3])
    off = DriftTracking(model_mu_normalized=0.0, refresh_s=0.7, resolve_s=None)
    for variant in ("fxlms", "modified"):
        w, e, y = scenarios.fxlms_adapt(rig, d, models, 50, 15, mu, t0=4.0, variant=variant, block_s=1.1)
        got = scenarios.fxlms_track(rig, d, models, 50, 15, mu, t0=4.0, tracking=off, variant=variant)
        np.testing.assert_allclose(got.error, e, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(got.weights, w, rtol=1e-9, atol=1e-12)
        assert got.resolves == []
    with pytest.raises(ValueError, match="fxlms or modified"):
        scenarios.fxlms_track(rig, d, models, 50, 15, mu, t0=4.0, tracking=off, variant="prewhitened")


def test_model_reidentification_follows_the_drifted_plant_in_the_drive_band():
    """On a tyre drift (k_u −20 %) the re-identified models predict the measured response of the
    drifted rig better than the start models (in the band of the drive)."""
    rig = scenarios.Rig(P0, FS, drift=scenarios.check_drift({"k_u": -0.2, "duration_s": 1.0}, "plant.drift"))
    d = _record(12000, 7)
    rig0 = scenarios.Rig(P0, FS)
    models = np.asarray(plant.impulse_response(rig0.plant0, 300), float).T
    from qcar_jax.common import warmstart

    w0 = warmstart.wiener_controller(models, d[:4000], 400, 100)
    mu = np.full(2, 1e-12)  # the controller held (practically) fixed: the models' ID alone
    tr = scenarios.fxlms_track(rig, d, models, 400, 100, mu, t0=2.0, w0=w0, variant="modified",
                               tracking=DriftTracking(model_mu_normalized=0.2, refresh_s=2.0, resolve_s=None))
    u, y = tr.drive[-4000:], tr.response[-4000:]
    before = np.sqrt(np.mean((y - fir_output(models, u).T) ** 2, axis=0))
    after = np.sqrt(np.mean((y - fir_output(tr.models_at[-2], u).T) ** 2, axis=0))  # models from before this block
    # measured: 0.0120 -> 0.0094 G sprung (its 300-tap model is truncated: the sprung tail is long), 0.054 -> 0.016 G unsprung
    assert after[0] < 0.85 * before[0] and after[1] < 0.35 * before[1], (before, after)


def test_tracking_settings_in_the_compare_schema():
    base = {"schema": "qcar-compare/1", "identification": {"duration_s": 20.0},
            "cases": [{"name": "a", "desired": {"generate": {"duration_s": 10.0}}, "plant": {"drift": {"k_u": -0.1, "duration_s": 100.0}},
                       "twr": {"common": {"nperseg": 1024}}}]}

    def with_variant(v):  # (a variant of the top-level section: its errors are named there)
        raw = {**base, "fxlms": {"variants": [v]}}
        return compare.validate(raw)

    cfg = with_variant({"init": "wiener", "tracking": {"resolve_s": 30.0}})
    t = cfg.cases[0].fxlms.variants[0].tracking
    assert t == DriftTracking(model_mu_normalized=0.1, refresh_s=10.0, resolve_s=30.0, resolve_latency_s=30.0)
    assert cfg.cases[0].fxlms.variants[0].to_dict()["tracking"]["resolve_s"] == 30.0
    assert with_variant({}).cases[0].fxlms.variants[0].tracking is None
    with pytest.raises(ValueError, match=r"^fxlms\.variants\[0\]\.tracking\.refresh_s: must be a number > 0"):
        with_variant({"tracking": {"refresh_s": 0}})
    with pytest.raises(ValueError, match=r"^fxlms\.variants\[0\]\.tracking\.resolve_latncy_s: unknown key \(did you mean 'resolve_latency_s'\?\)"):
        with_variant({"tracking": {"resolve_latncy_s": 1}})
    with pytest.raises(ValueError, match=r"^fxlms\.variants\[0\]\.tracking: drift tracking runs with variant fxlms or modified"):
        with_variant({"variant": "prewhitened", "tracking": {}})
