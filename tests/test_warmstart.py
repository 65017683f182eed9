"""Warm start (control.init): the model-based Wiener controller and controller files."""

import numpy as np
import pytest

from qcar_jax.spec import rig_settings as settings
from qcar_jax.common import warmstart


def _regression(x, L):
    n = x.shape[0]
    X = np.zeros((n, L))
    for j in range(L):
        X[j:, j] = x[: n - j]
    return X


def test_wiener_controller_equals_weighted_lstsq_of_the_explicit_regression():
    rng = np.random.default_rng(3)
    n, L, delay = 600, 24, 7
    models = rng.normal(size=(2, 9)) * np.exp(-0.3 * np.arange(9))
    desired = rng.normal(size=(n, 2)) * [0.3, 1.2]
    c = np.array([2.0, 0.5])
    w = warmstart.wiener_controller(models, desired, L, delay, reference="unsprung", path_weights=c)
    r = desired[:, 1]
    rows, rhs = [], []
    for i in range(2):
        g = np.convolve(r, models[i])[:n]
        t = np.zeros(n)
        t[delay:] = desired[: n - delay, i]
        rows.append(np.sqrt(c[i] / c.max()) * _regression(g, L))
        rhs.append(np.sqrt(c[i] / c.max()) * t)
    ref = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    np.testing.assert_allclose(w, ref, rtol=1e-6, atol=1e-9 * np.abs(ref).max())


def _weighted_lstsq(models, desired, L, delay, c):
    n = desired.shape[0]
    r = desired[:, 1]
    rows, rhs = [], []
    for i in range(2):
        t = np.zeros(n)
        t[delay:] = desired[: n - delay, i]
        rows.append(np.sqrt(c[i] / c.max()) * _regression(np.convolve(r, models[i])[:n], L))
        rhs.append(np.sqrt(c[i] / c.max()) * t)
    return np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]


def test_wiener_resolve_from_a_previous_solution_equals_lstsq_on_the_new_models():
    """Drift tracking's re-solve: conjugate gradients from the solution on other (older) models,
    preconditioned by its factor, reach the explicit weighted lstsq of the new models."""
    rng = np.random.default_rng(5)
    n, L, delay = 800, 30, 6
    decay = np.exp(-0.25 * np.arange(12))
    old = rng.normal(size=(2, 12)) * decay
    new = old * (1 + 0.2 * rng.normal(size=old.shape))  # models 20 % (per tap) away
    desired = rng.normal(size=(n, 2)) * [0.4, 1.1]
    c = np.array([1.5, 0.7])
    before = warmstart.wiener_solution(old, desired, L, delay, path_weights=c)
    again = warmstart.wiener_solution(new, desired, L, delay, path_weights=c, previous=before)
    ref = _weighted_lstsq(new, desired, L, delay, c)
    assert again.converged and 0 < again.iterations <= 30
    np.testing.assert_allclose(again.weights, ref, rtol=1e-5, atol=1e-6 * np.abs(ref).max())
    assert np.abs(before.weights - ref).max() > 1e-2 * np.abs(ref).max()  # the start was not already the answer
    with pytest.raises(ValueError, match="previous solution has 30 taps, need 31"):
        warmstart.wiener_solution(new, desired, L + 1, delay, path_weights=c, previous=before)


def test_wiener_controller_default_weights_are_inverse_desired_power_and_mixing_reference():
    rng = np.random.default_rng(4)
    models = rng.normal(size=(2, 5))
    desired = rng.normal(size=(300, 2)) * [0.1, 2.0]
    p = np.mean(desired**2, axis=0)
    a = warmstart.wiener_controller(models, desired, 12, 3, reference=[0.5, 0.5])
    b = warmstart.wiener_controller(models, desired, 12, 3, reference=[0.5, 0.5], path_weights=1 / p)
    np.testing.assert_allclose(a, b, rtol=1e-10)
    assert not np.allclose(a, warmstart.wiener_controller(models, desired, 12, 3, reference=[0.5, 0.5], path_weights=[1, 1]))


def test_wiener_on_exact_models_reaches_the_true_plant_floor():
    """With the plant's own impulse response as models, W₀ reaches the joint Wiener floor of metrics."""
    import jax

    from qcar_jax import metrics, plant
    from qcar_jax.common import validation

    fs = 1000.0
    rig = plant.discretize(plant.continuous_ss(plant.QuarterCarParams.thesis()), fs, "tustin")
    rng = np.random.default_rng(5)
    import scipy.signal

    s = scipy.signal.lfilter(*scipy.signal.butter(4, 50.0, fs=fs), rng.normal(size=4000)) * 0.05
    d = np.asarray(plant.simulate(rig, jax.numpy.asarray(s)), float)
    models = validation.impulse_response(tuple(np.asarray(m, float) for m in rig[:4]), 4000)
    c = 1 / np.mean(d**2, axis=0)
    w = warmstart.wiener_controller(models, d, 120, 40, path_weights=c)
    ref = metrics.wiener_control(d, rig, 120, 40, window=None, path_weights=c).joint
    # the loop error of W₀ on the true plant equals the floor's
    g = np.stack([np.convolve(d[:, 1], models[i])[: d.shape[0]] for i in range(2)], axis=1)
    t = np.zeros_like(d)
    t[40:] = d[:-40]
    e = t - np.stack([np.convolve(g[:, i], w)[: d.shape[0]] for i in range(2)], axis=1)
    pct = 100 * np.sqrt(np.mean(e**2, axis=0) / np.mean(t**2, axis=0))
    # loaded normal equations: at or just above the exact lstsq floor, never below it
    assert np.all(pct >= ref.rms_error_pct * (1 - 1e-9))
    assert np.all(pct <= ref.rms_error_pct * 1.03), (pct, ref.rms_error_pct)


def test_warm_started_fxlms_first_samples_equal_the_fixed_controller():
    """fxlms.control(w0=W₀) with a vanishing step plays exactly P ∗ (W₀ ∗ r)."""
    import jax.numpy as jnp

    from qcar_jax import fxlms, plant

    rig = plant.discretize(plant.continuous_ss(plant.QuarterCarParams.thesis()), 1000.0, "tustin")
    rng = np.random.default_rng(6)
    d = rng.normal(size=(500, 2)) * 0.01
    models = rng.normal(size=(2, 30)) * 0.1
    w0 = warmstart.wiener_controller(models, d, 40, 10)
    res = fxlms.control(jnp.asarray(d), rig, jnp.asarray(models), 40, 10, jnp.asarray([0.0, 1e-30]), w0=jnp.asarray(w0))
    u = np.convolve(d[:, 1], w0)[:500]
    y = np.asarray(plant.simulate(rig, jnp.asarray(u)), float)
    np.testing.assert_allclose(np.asarray(res.drive), u, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(res.response), y, rtol=1e-8, atol=1e-12)


def test_initial_controller_file_and_errors(tmp_path):
    w = np.linspace(-1, 1, 17)
    p = tmp_path / "c.npz"
    settings.dump_controller(p, w)
    np.testing.assert_array_equal(warmstart.initial_controller("file", 17, init_file=str(p)), w)
    assert warmstart.initial_controller("zeros", 17) is None
    with pytest.raises(ValueError, match="has 17 taps but control.n_taps is 16|weights have 17 taps"):
        warmstart.initial_controller("file", 16, init_file=str(p))
    np.savez(tmp_path / "m.npz", models=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="no array 'weights'"):
        settings.load_controller(tmp_path / "m.npz")
    with pytest.raises(FileNotFoundError):
        settings.load_controller(tmp_path / "none.npz")
    with pytest.raises(ValueError, match=r"x\.init: must be one of zeros \| wiener \| file"):
        warmstart.check_init("warm", None, "x")
    with pytest.raises(ValueError, match=r"x\.init_file"):
        warmstart.check_init("file", None, "x")
    with pytest.raises(ValueError, match=r"x\.init_file: only with init: file"):
        warmstart.check_init("wiener", "a.npz", "x")
