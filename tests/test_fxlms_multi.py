"""Multi-channel FxLMS (qcar_jax.fxlms_multi) against a plain per-sample numpy loop of the same
equations, on a small random 2-input 3-output plant and on the full car; per-channel metrics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qcar_jax import fxlms_multi as fm
from qcar_jax import plant

jax.config.update("jax_enable_x64", True)


def random_plant(rng, n_x=4, n_in=2, n_out=3):
    """A stable random discrete plant (spectral radius 0.9) with feed-through."""
    A = rng.standard_normal((n_x, n_x))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    return plant.StateSpace(A, rng.standard_normal((n_x, n_in)), rng.standard_normal((n_out, n_x)),
                            0.3 * rng.standard_normal((n_out, n_in)), 1e-3)


def simulate_np(ss, u):
    """``y_k = C x_k + D u_k``, ``x_{k+1} = A x_k + B u_k`` from rest, ``u`` (n, n_in): ``(n, n_out)``
    (plant.simulate's recursion in numpy: test data without an eager JAX compile per shape)."""
    A, B, C, D = (np.asarray(m, float) for m in ss[:4])
    x = np.zeros(A.shape[0])
    y = np.zeros((u.shape[0], C.shape[0]))
    for k, uk in enumerate(u):
        y[k] = C @ x + D @ uk
        x = A @ x + B @ uk
    return y


def impulse(ss, L):
    """``(n_out, n_in, L)`` true FIR paths: the response to a unit sample on each input."""
    n_in = np.asarray(ss[1]).shape[1]
    pulses = np.zeros((n_in, L, n_in))
    pulses[np.arange(n_in), 0, np.arange(n_in)] = 1.0
    return np.stack([simulate_np(ss, p).T for p in pulses], axis=1)


def numpy_loop(desired, ss, models, N, delay, mu, mix, err, *, leakage=0.0, drive_limit=None, dac_delay=0,
               variant="fxlms", schedule=None, order=4, loading=1e-3, w0=None):
    """The module docstring's equations one sample at a time (float64, tap lines by np.r_)."""
    A, B, C, D = (np.asarray(m, float) for m in ss[:4])
    n, n_out = desired.shape
    n_act = B.shape[1]
    r = desired @ mix
    n_ref = r.shape[1]
    m_e = models[list(err)]
    L = models.shape[2]
    f = np.zeros((n, len(err), n_act, n_ref))
    for a, o in enumerate(err):
        for i in range(n_act):
            for q in range(n_ref):
                f[:, a, i, q] = np.convolve(r[:, q], models[o, i])[:n]
    d_del = np.zeros_like(desired)
    d_del[delay:] = desired[: n - delay]
    tgt = d_del[:, list(err)]
    wh = np.ones((len(err), 1))
    reg = f
    if variant == "prewhitened":
        wh = np.zeros((len(err), order + 1))
        for a in range(len(err)):
            cols = f[:, a].reshape(n, -1)
            lags = np.array([np.sum(cols[: n - m] * cols[m:]) for m in range(order + 1)]) / n
            T = np.array([[lags[abs(p - q)] for q in range(order)] for p in range(order)])
            T[np.diag_indices(order)] = lags[0] * (1 + loading)
            c = np.linalg.solve(T, lags[1:])
            aa = np.r_[1.0, -c]
            v = np.stack([np.convolve(cols[:, j], aa)[:n] for j in range(cols.shape[1])], 1)
            wh[a] = aa * np.sqrt(np.sum(cols**2) / np.sum(v**2))
        reg = np.zeros_like(f)
        for a in range(len(err)):
            for i in range(n_act):
                for q in range(n_ref):
                    reg[:, a, i, q] = np.convolve(f[:, a, i, q], wh[a])[:n]
            tgt[:, a] = np.convolve(tgt[:, a], wh[a])[:n]
    pf = np.sum(np.mean(f**2, axis=0), axis=(1, 2))
    W = np.zeros((n_act, n_ref, N)) if w0 is None else np.array(w0, float)
    R = np.zeros((n_ref, N))
    F = np.zeros((len(err), n_act, n_ref, N))
    x = np.zeros(A.shape[0])
    dac = np.zeros((n_act, dac_delay))
    U = np.zeros((n_act, L))
    res = np.zeros((len(err), wh.shape[1]))
    E = np.zeros((n, n_out))
    drive = np.zeros((n, n_act))
    lim = np.inf if drive_limit is None else np.broadcast_to(drive_limit, (n_act,))
    for k in range(n):
        R = np.concatenate([r[k][:, None], R[:, :-1]], axis=1)
        F = np.concatenate([reg[k][..., None], F[..., :-1]], axis=-1)
        u = np.array([sum(W[i, q] @ R[q] for q in range(n_ref)) for i in range(n_act)])
        u = np.clip(u, -lim, lim)
        drive[k] = u
        if dac_delay:
            u_in = dac[:, -1].copy()
            dac = np.concatenate([u[:, None], dac[:, :-1]], axis=1)
        else:
            u_in = u
        y = C @ x + D @ u_in
        x = A @ x + B @ u_in
        E[k] = d_del[k] - y
        if variant == "fxlms":
            e_ad = E[k, list(err)]
        else:
            U = np.concatenate([u[:, None], U[:, :-1]], axis=1)
            resid = y[list(err)] - np.array([sum(m_e[a, i] @ U[i] for i in range(n_act)) for a in range(len(err))])
            fw = np.array([np.sum(F[a] * W) for a in range(len(err))])
            if variant == "modified":
                e_ad = tgt[k] - resid - fw
            else:
                res = np.concatenate([resid[:, None], res[:, :-1]], axis=1)
                e_ad = tgt[k] - np.sum(wh * res, axis=1) - fw
        m = np.asarray(mu, float) * (1.0 if schedule is None else float(schedule(k)))
        W = (1.0 - leakage * m.sum()) * W + sum(m[a] * e_ad[a] * F[a] for a in range(len(err)))
    return W, E, drive, pf


def filtered_power(desired, models, mix, err):
    """P_f,o = Σ_{i,r} mean(f_o,i,r²) by direct convolution."""
    r = desired @ mix
    n = r.shape[0]
    return np.array([sum(np.mean(np.convolve(r[:, q], models[o, i])[:n] ** 2) for i in range(models.shape[1])
                         for q in range(r.shape[1])) for o in err])


@pytest.fixture(scope="module")
def small():
    rng = np.random.default_rng(3)
    ss = random_plant(rng)
    n = 400
    u = rng.standard_normal((n, 2)) * 0.5
    desired = simulate_np(ss, u)
    true = impulse(ss, 30)
    models = true * (1.0 + 0.05 * rng.standard_normal(true.shape))  # imperfect models
    return dict(ss=ss, desired=desired, models=models, N=12, delay=3)


CASES = {
    "fxlms": dict(),
    "fxlms-leak-limit-dac-schedule": dict(leakage=0.2, drive_limit=[0.4, 0.3], dac_delay=1,
                                          schedule=lambda k: 0.5 ** (jnp.asarray(k, jnp.float64) / 200.0)),
    "modified": dict(variant="modified", dac_delay=1),
    "prewhitened": dict(variant="prewhitened", leakage=0.05),
}


@pytest.mark.parametrize("name", list(CASES))
def test_small_system_matches_numpy_loop(small, name):
    kw = dict(CASES[name])
    schedule = kw.pop("schedule", None)
    s = small
    mix = np.array([[1.0, 0.0], [0.5, 0.2], [0.0, 1.0]])  # two references, a mix of all three outputs
    err = (0, 2)
    mu_n = np.array([0.3, 0.2])
    res = fm.control(s["desired"], s["ss"], s["models"], s["N"], s["delay"], mu_normalized=mu_n, reference=mix,
                     error_channels=[0, "y2"], mu_schedule=schedule, prewhiten_order=4, **kw)
    nkw = {k: v for k, v in kw.items() if k != "variant"}
    pf = filtered_power(s["desired"], s["models"], mix, err)
    mu = mu_n / (s["N"] * pf)
    W, E, drive, _ = numpy_loop(s["desired"], s["ss"], s["models"], s["N"], s["delay"], mu, mix, err,
                                variant=kw.get("variant", "fxlms"), schedule=schedule, **nkw)
    assert res.error.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(res.mu), mu, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(res.mu_normalized), mu_n, rtol=1e-12)
    scale = np.max(np.abs(E))
    np.testing.assert_allclose(np.asarray(res.error), E, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(np.asarray(res.drive), drive, rtol=0, atol=1e-10 * np.max(np.abs(drive)))
    np.testing.assert_allclose(np.asarray(res.weights), W, rtol=0, atol=1e-10 * np.max(np.abs(W)))
    assert np.max(np.abs(W)) > 0.01  # it adapted
    if "drive_limit" in kw:
        assert np.all(np.abs(np.asarray(res.drive)) <= np.asarray(kw["drive_limit"]) + 1e-15)
        assert np.any(np.isclose(np.abs(np.asarray(res.drive)), 0.4))  # the limit was reached


@pytest.fixture(scope="module")
def full_car():
    fs = 1000.0
    dss = plant.discretize(plant.continuous_ss(plant.FullCarParams.full_car()), fs, "zoh")
    rng = np.random.default_rng(0)
    n = 300
    u = 0.05 * rng.standard_normal((n, 4))
    desired = simulate_np(dss, u)
    models = impulse(plant.with_input_delay(dss, 1), 40)  # the paths the loop sees (DAC delay 1), truncated
    return dict(dss=dss, desired=desired, models=models)


@pytest.mark.parametrize("variant", ["fxlms", "modified", "prewhitened"])
def test_full_car_short_run_matches_numpy_loop(full_car, variant):
    s = full_car
    N, delay = 16, 4
    mu_n = np.linspace(0.1, 0.3, 8)
    res = fm.control(s["desired"], s["dss"], s["models"], N, delay, mu_normalized=mu_n, dac_delay=1,
                     variant=variant, leakage=0.01, drive_limit=0.2, prewhiten_order=4)
    mix = np.zeros((8, 4))
    mix[4:, :] = np.eye(4)  # default reference: the four unsprung desired responses
    pf = filtered_power(s["desired"], s["models"], mix, range(8))
    W, E, drive, _ = numpy_loop(s["desired"], s["dss"], s["models"], N, delay, mu_n / (N * pf), mix,
                                tuple(range(8)), variant=variant, leakage=0.01, drive_limit=0.2, dac_delay=1)
    assert res.names == plant.FULL_CAR_OUTPUTS
    np.testing.assert_allclose(np.asarray(res.error), E, rtol=0, atol=1e-10 * np.max(np.abs(E)))
    np.testing.assert_allclose(np.asarray(res.weights), W, rtol=0, atol=1e-10 * np.max(np.abs(W)))
    np.testing.assert_allclose(np.asarray(res.drive), drive, rtol=0, atol=1e-10 * np.max(np.abs(drive)))


def test_block_by_block_equals_one_shot_and_vmap_over_mu(small):
    s = small
    st = fm.setup(s["desired"], s["ss"], s["models"], s["N"], s["delay"], mu_normalized=0.2, variant="modified",
                  reference="all")
    run = jax.jit(fm.run, static_argnames="variant")
    final, out = run(st.state, st.inputs, st.params, variant="modified")
    half = jax.tree.map(lambda a: a[:200], st.inputs)  # two equal halves: one compiled block shape
    rest = jax.tree.map(lambda a: a[200:], st.inputs)
    mid, out1 = run(st.state, half, st.params, variant="modified")
    fin2, out2 = run(mid, rest, st.params, variant="modified")
    np.testing.assert_allclose(np.concatenate([out1.error, out2.error]), out.error, rtol=0, atol=1e-13)
    np.testing.assert_allclose(fin2.weights, final.weights, rtol=0, atol=1e-13)

    mus = jnp.array([0.05, 0.2, 0.4])

    def one(mu_n):
        t = fm.setup(s["desired"], s["ss"], s["models"], s["N"], s["delay"], mu_normalized=mu_n, variant="modified",
                     reference="all")
        return fm.run(t.state, t.inputs, t.params, variant="modified")[1].error

    batched = jax.jit(jax.vmap(one))(mus)
    one_jit = jax.jit(one)  # the unbatched run, compiled once for the three steps
    for b, m in enumerate(mus):
        np.testing.assert_allclose(batched[b], one_jit(m), rtol=0, atol=1e-12)


def test_wiener_controller_held_in_the_loop_gives_the_floor_and_metrics_per_channel(full_car):
    """The multi-channel Wiener floor's controller (true plant, DAC delay 1), loaded as w0 and held
    (a negligible step), leaves exactly the floor's error in the loop; the per-channel metrics are
    those of that error, by name."""
    from qcar_jax.common import wiener_multi

    s = full_car
    N, delay, win = 24, 6, 100
    fl = wiener_multi.floor(s["desired"], N, delay, plant=tuple(np.asarray(m) for m in s["dss"][:4]), window=win,
                            dac_delay=1)
    res = fm.control(s["desired"], s["dss"], s["models"], N, delay, mu_normalized=1e-12, dac_delay=1, w0=fl.weights)
    e = np.asarray(res.error)
    np.testing.assert_allclose(e, fl.error, rtol=0, atol=1e-9 * np.max(np.abs(fl.error)))
    m = res.metrics(fs=1000.0, window=win)
    assert {k for k in m if k.startswith("rms_error_pct_")} == (
        {f"rms_error_pct_{c}" for c in plant.FULL_CAR_OUTPUTS} | {"rms_error_pct_max"})
    for j, c in enumerate(plant.FULL_CAR_OUTPUTS):
        assert m[f"rms_error_pct_{c}"] == pytest.approx(fl.rms_error_pct[j], rel=1e-6)
        assert np.isfinite(m[f"db_reduction_{c}"])
        assert m[f"diverged_{c}"] is False
    assert m["rms_error_pct_max"] == pytest.approx(np.max(fl.rms_error_pct), rel=1e-6)
    assert np.max(fl.rms_error_pct) < 100.0  # the controller does something


def test_divergence_is_a_result_not_a_crash(small):
    s = small
    res = fm.control(s["desired"], s["ss"], s["models"], s["N"], s["delay"], mu_normalized=500.0, reference="all")
    m = res.metrics(fs=1000.0, window=100)
    assert m["diverged_any"] is True
    assert all(m[f"diverged_y{j}"] for j in range(3))


@pytest.mark.parametrize("kw, match", [
    (dict(reference="bogus"), "reference: no channel in group 'bogus'"),
    (dict(error_channels=["y7"]), "error_channels: unknown channel 'y7'"),
    (dict(variant="nope"), "variant must be one of"),
    (dict(drive_limit=-1.0), "drive_limit must be > 0"),
    (dict(reference=np.ones((2, 2))), r"reference: a mixing matrix must be a finite \(3, n_ref\)"),
])
def test_bad_input_names_argument(small, kw, match):
    s = small
    with pytest.raises(ValueError, match=match):
        fm.setup(s["desired"], s["ss"], s["models"], s["N"], s["delay"], mu_normalized=0.1, **{"reference": "all", **kw})
