"""The multi-channel Wiener floor (qcar_jax.common.wiener_multi) against numpy.linalg.lstsq on
the explicit regression matrix, and its regressors against direct simulation."""

import numpy as np
import pytest
import scipy.signal

from qcar_jax.common import channels
from qcar_jax.common import wiener_multi as wm


def explicit_rows(g, N, start, stop):
    """Rows X_o,k (k in [start, stop)) of the regression ``(stop − start, n_out, K·N)``, built
    entry by entry (zeros before sample 0)."""
    n, n_out = g.shape[:2]
    gf = g.reshape(n, n_out, -1)
    K = gf.shape[2]
    X = np.zeros((stop - start, n_out, K * N))
    for k in range(start, stop):
        for a in range(K):
            for j in range(min(N, k + 1)):
                X[k - start, :, a * N + j] = gf[k - j, :, a]
    return X


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(7)
    n, n_out, n_act, n_ref = 260, 3, 2, 2
    g = rng.standard_normal((n, n_out, n_act, n_ref))
    t = rng.standard_normal((n, n_out))
    return g, t


@pytest.mark.parametrize("N, start, stop", [(1, 0, 260), (6, 0, 260), (6, 40, 200), (9, 3, 260)])
def test_gram_cross_and_solution_equal_lstsq(problem, N, start, stop):
    g, t = problem
    c = np.array([0.5, 2.0, 1.3])
    X = explicit_rows(g, N, start, stop)
    G_ref = sum(c[o] * X[:, o].T @ X[:, o] for o in range(3))
    p_ref = sum(c[o] * X[:, o].T @ t[start:stop, o] for o in range(3))
    G = wm.block_gram(g, N, start, stop, c)
    p = wm.block_cross(g.reshape(g.shape[0], 3, -1), t, N, start, stop, c)
    np.testing.assert_allclose(G, G_ref, rtol=0, atol=1e-12 * np.abs(G_ref).max())
    np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-12 * np.abs(p_ref).max())
    W = wm.solve_controller(g, t, N, start, stop, c)
    A = np.concatenate([np.sqrt(c[o]) * X[:, o] for o in range(3)])
    b = np.concatenate([np.sqrt(c[o]) * t[start:stop, o] for o in range(3)])
    theta = np.linalg.lstsq(A, b, rcond=None)[0]
    np.testing.assert_allclose(W.reshape(-1), theta, rtol=0, atol=1e-9 * np.abs(theta).max())
    # the controller's output equals the regression's prediction
    y = wm.controller_output(W, g)[start:stop]
    np.testing.assert_allclose(y, np.einsum("kop,p->ko", X, theta), rtol=0, atol=1e-9 * np.abs(y).max())


def random_plant(rng, n_x=5, n_in=2, n_out=3):
    A = rng.standard_normal((n_x, n_x))
    A *= 0.8 / np.max(np.abs(np.linalg.eigvals(A)))
    return A, rng.standard_normal((n_x, n_in)), rng.standard_normal((n_out, n_x)), 0.2 * rng.standard_normal((n_out, n_in))


def test_floor_on_plant_equals_lstsq_and_channels_weighting():
    """``floor`` on a true state-space plant with a DAC delay, a mixed reference, two of three error
    channels and default weights 1/P̄: equals lstsq on explicitly simulated regressors."""
    rng = np.random.default_rng(2)
    mats = random_plant(rng)
    n, N, delay, dac, win = 240, 5, 3, 1, 150
    u = rng.standard_normal((n, 2))
    A, B, C, D = mats
    d = np.stack([scipy.signal.dlsim((A, B, C, D, 1.0), u)[1]], 0)[0]  # (n, 3)
    mix = np.array([[1.0, 0.0], [0.3, 1.0], [0.0, -0.5]])
    fl = wm.floor(d, N, delay, plant=mats, reference=mix, error_channels=["y0", 2], window=win, dac_delay=dac)
    # independent regressors: scipy's dlsim of each input alone, fed the delayed reference
    r = d @ mix
    rin = np.zeros_like(r)
    rin[dac:] = r[:-dac]
    g = np.zeros((n, 3, 2, 2))
    for i in range(2):
        for q in range(2):
            ui = np.zeros((n, 2))
            ui[:, i] = rin[:, q]
            g[:, :, i, q] = scipy.signal.dlsim((A, B, C, D, 1.0), ui)[1]
    np.testing.assert_allclose(wm.plant_regressors(mats, r, dac), g, rtol=0, atol=1e-12 * np.abs(g).max())
    t = np.zeros_like(d)
    t[delay:] = d[:-delay]
    start = n - win
    X = explicit_rows(g, N, start, n)
    err = [0, 2]
    c = 1.0 / np.mean(t[start:, err] ** 2, axis=0)
    A_ls = np.concatenate([np.sqrt(cj) * X[:, o] for cj, o in zip(c, err)])
    b_ls = np.concatenate([np.sqrt(cj) * t[start:, o] for cj, o in zip(c, err)])
    theta = np.linalg.lstsq(A_ls, b_ls, rcond=None)[0]
    np.testing.assert_allclose(fl.weights.reshape(-1), theta, rtol=0, atol=1e-9 * np.abs(theta).max())
    e = t[start:] - np.einsum("kop,p->ko", X, theta)
    pct = 100 * np.sqrt(np.mean(e**2, axis=0) / np.mean(t[start:] ** 2, axis=0))
    np.testing.assert_allclose(fl.rms_error_pct, pct, rtol=1e-8)
    assert fl.error_channels == (0, 2) and fl.names == ("y0", "y1", "y2")
    assert set(fl.as_dict()) == {"floor_rms_error_pct_y0", "floor_rms_error_pct_y1", "floor_rms_error_pct_y2"}


def test_fir_paths_equal_convolution_and_warm_start_is_the_models_floor():
    rng = np.random.default_rng(4)
    h = rng.standard_normal((3, 2, 7))
    r = rng.standard_normal((50, 2))
    g = wm.fir_regressors(h, r)
    ref = np.array([[[np.convolve(r[:, q], h[o, i])[:50] for q in range(2)] for i in range(2)] for o in range(3)])
    np.testing.assert_allclose(g, np.moveaxis(ref, -1, 0), rtol=0, atol=1e-12)
    d = rng.standard_normal((50, 3))
    w0 = wm.warm_start(h, d, 4, 2, reference=[0, 1])
    fl = wm.floor(d, 4, 2, paths=h, reference=["y0", "y1"])
    np.testing.assert_array_equal(w0, fl.weights)
    assert w0.shape == (2, 2, 4)


@pytest.mark.parametrize("sel, match", [
    ("wheel", "no channel in group 'wheel'"),
    (["y0", "y0"], "selected twice"),
    ([5], "out of range"),
    ([], "at least one"),
])
def test_channel_selection_errors_name_the_setting(sel, match):
    with pytest.raises(ValueError, match=match):
        channels.select(sel, ("y0", "y1", "y2"), "error_channels")


def test_full_car_groups():
    from qcar_jax.common.plant_numpy import FULL_CAR_OUTPUTS

    assert channels.select("unsprung", FULL_CAR_OUTPUTS) == (4, 5, 6, 7)
    assert channels.select("sprung", FULL_CAR_OUTPUTS) == (0, 1, 2, 3)
    mix = channels.reference_mix("unsprung", FULL_CAR_OUTPUTS)
    assert mix.shape == (8, 4) and np.array_equal(mix[4:], np.eye(4)) and not mix[:4].any()
