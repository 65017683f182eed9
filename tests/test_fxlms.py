"""FxLMS (eq 23) against a plain per-sample numpy loop, and a known-answer inverse."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import scipy.signal

from qcar_jax import fxlms, plant

from _scipy_refs import impulse, thesis_plants


def fir_plant(h_sprung, h_unsprung):
    """A discrete StateSpace whose two outputs are FIR filters of the input (shift register)."""
    h = np.stack([h_sprung, h_unsprung])
    m = h.shape[1] - 1
    A = np.eye(m, k=-1)
    B = np.zeros((m, 1))
    B[0, 0] = 1.0
    return plant.StateSpace(A, B, h[:, 1:], h[:, :1], 1e-3)


def numpy_fxlms(
    desired,
    ss,
    models,
    N,
    delay,
    mu,
    *,
    ref=None,
    leakage=0.0,
    floor=None,
    drive_limit=None,
    dac_delay=0,
    variant="fxlms",
    schedule=None,
    fs=1000.0,
):
    """Eq 23 one sample at a time (thesis conventions, see qcar_jax.fxlms docstring)."""
    A, B, C, D = (np.asarray(m, float) for m in ss[:4])
    n = desired.shape[0]
    r = desired[:, 1] if ref is None else ref
    f = np.stack([np.convolve(r, models[i])[:n] for i in range(2)], axis=1)
    d_del = np.zeros_like(desired)
    d_del[delay:] = desired[: n - delay]
    if floor is None:
        scale = np.ones_like(d_del)
    else:
        sos = scipy.signal.butter(2, 0.3, fs=fs, output="sos")
        env = np.stack([scipy.signal.sosfilt(sos, d_del[:, i] ** 2) for i in range(2)], axis=1)
        scale = 1.0 / np.maximum(env, floor)
    W = np.zeros(N)
    R = np.zeros(N)
    F = np.zeros((2, N))
    x = np.zeros(A.shape[0])
    dac = [0.0] * dac_delay
    U = np.zeros(models.shape[1])
    E = np.zeros((n, 2))
    Y = np.zeros((n, 2))
    drive = np.zeros(n)
    for k in range(n):
        R = np.r_[r[k], R[:-1]]
        F = np.concatenate([f[k][:, None], F[:, :-1]], axis=1)
        u = W @ R
        if drive_limit is not None:
            u = min(max(u, -drive_limit), drive_limit)
        drive[k] = u
        if dac_delay:
            u_in = dac[-1]
            dac = [u] + dac[:-1]
        else:
            u_in = u
        y = C @ x + D[:, 0] * u_in
        x = A @ x + B[:, 0] * u_in
        e = d_del[k] - y
        E[k], Y[k] = e, y
        if variant == "modified":
            U = np.r_[u_in, U[:-1]]
            e_ad = d_del[k] - y + models @ U - F @ W
        else:
            e_ad = e
        m = np.asarray(mu, float) * (1.0 if schedule is None else float(schedule(k)))
        W = (
            (1.0 - leakage * m.sum()) * W
            + (m[0] * scale[k, 0] * e_ad[0]) * F[0]
            + (m[1] * scale[k, 1] * e_ad[1]) * F[1]
        )
    return W, E, drive, Y, f


@pytest.fixture(scope="module")
def rig():
    """Tustin quarter car, short shaped desired signal, imperfect FIR models."""
    fs = 1000.0
    dss, zss = thesis_plants(fs)
    rng = np.random.default_rng(0)
    n = 1200
    b, a = scipy.signal.butter(4, 50, fs=fs)
    u = 0.01 * scipy.signal.lfilter(b, a, rng.standard_normal(n))
    desired = np.asarray(plant.simulate(zss, u))
    models = impulse(dss, 40).T * 1.05  # 5 % gain error, truncated
    f = np.stack([np.convolve(desired[:, 1], models[i])[:n] for i in range(2)], axis=1)
    pf = np.mean(f**2, axis=0)
    N = 24
    mu = np.array([2.0, 1.0]) * 0.1 / (N * pf[1])  # thesis raw ratio 2:1, mu_n,unsprung = 0.1
    return dict(dss=dss, desired=desired, models=models, N=N, mu=mu, pf=pf)


CASES = {
    "plain": dict(),
    "leak-pn-dac": dict(leakage=0.3, floor=2e-3, dac_delay=1, mu_factor=2e-3),
    "limit-schedule": dict(
        drive_limit=2e-3, schedule=lambda k: 0.5 ** (jnp.asarray(k, jnp.float64) / 300.0)
    ),
    "modified": dict(variant="modified", leakage=0.1),
}


@pytest.mark.parametrize("name", list(CASES))
def test_matches_numpy_eq23(rig, name):
    kw = dict(CASES[name])
    delay = 7
    mu = rig["mu"] * kw.pop("mu_factor", 1.0)
    W, E, drive, Y, f = numpy_fxlms(
        rig["desired"], rig["dss"], rig["models"], rig["N"], delay, mu, **kw
    )
    floor = kw.pop("floor", None)
    schedule = kw.pop("schedule", None)
    res = fxlms.control(
        rig["desired"],
        rig["dss"],
        rig["models"],
        rig["N"],
        delay,
        mu,
        power_normalization=None if floor is None else {"floor": floor},
        mu_schedule=schedule,
        **kw,
    )
    scale = np.max(np.abs(Y))
    np.testing.assert_allclose(res.error, E, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(res.response, Y, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(res.drive, drive, rtol=0, atol=1e-9 * np.max(np.abs(drive)))
    np.testing.assert_allclose(res.weights, W, rtol=0, atol=1e-9 * np.max(np.abs(W)))
    np.testing.assert_allclose(res.filtered_reference, f, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.filtered_reference_power, rig["pf"], rtol=1e-12)
    pbar = 1.0 if floor is None else np.mean(rig["desired"] ** 2, axis=0)  # power-normalised: mu_n = mu N P_f / P̄
    np.testing.assert_allclose(res.mu_normalized, mu * rig["N"] * rig["pf"] / pbar, rtol=1e-12)
    assert np.max(np.abs(W)) > 0 and not np.any(np.asarray(res.diverged))
    if name == "limit-schedule":
        assert np.max(np.abs(drive)) == pytest.approx(2e-3)  # the limit was active


def test_optax_schedule_is_applied_per_sample(rig):
    args = (rig["desired"], rig["dss"], rig["models"], 8, 4)
    halved = fxlms.control(*args, 0.5 * rig["mu"])
    sched = fxlms.control(*args, rig["mu"], mu_schedule=optax.constant_schedule(0.5))
    np.testing.assert_allclose(sched.error, halved.error, atol=1e-15)
    late = fxlms.control(
        *args, rig["mu"], mu_schedule=optax.piecewise_constant_schedule(1.0, {600: 0.0})
    )
    full = fxlms.control(*args, rig["mu"])
    np.testing.assert_allclose(late.error[:601], full.error[:601], atol=1e-15)
    assert not np.allclose(late.error[700:], full.error[700:])


def test_error_is_desired_for_k_below_delay(rig):
    res = fxlms.control(rig["desired"], rig["dss"], rig["models"], 8, 30, rig["mu"])
    np.testing.assert_allclose(res.error[:30], -res.response[:30], atol=0)
    np.testing.assert_allclose(res.error[30:] + res.response[30:], rig["desired"][:-30], atol=1e-15)


@pytest.mark.parametrize("variant", ["fxlms", "modified", "prewhitened"])
def test_exact_model_of_minimum_phase_fir_gives_delayed_inverse(variant):
    h = np.array([1.0, 0.4, 0.1])  # zeros at |z| = 0.32: minimum phase
    assert np.all(np.abs(np.roots(h)) < 1)
    ss = fir_plant(0.5 * h, h)
    rng = np.random.default_rng(3)
    n = 20000
    s = rng.standard_normal(n)
    desired = np.stack([0.5 * np.convolve(s, h)[:n], np.convolve(s, h)[:n]], axis=1)
    models = np.stack([0.5 * h, h])
    N, delay = 40, 5
    pf = np.mean(np.convolve(desired[:, 1], h)[:n] ** 2)
    mu = np.array([0.0, 0.3 / (N * pf)])
    res = fxlms.control(desired, ss, models, N, delay, mu, variant=variant)
    inv = scipy.signal.lfilter([1.0], h, np.r_[1.0, np.zeros(N - delay - 1)])  # causal inverse 1/H
    want = np.r_[np.zeros(delay), inv]
    np.testing.assert_allclose(res.weights, want, atol=1e-6)
    assert float(jnp.max(jnp.abs(res.error[-500:]))) < 1e-6


def test_vmap_over_mu_equals_loop(rig):
    args = (rig["desired"], rig["dss"], rig["models"], rig["N"], 5)
    factors = jnp.array([0.3, 1.0, 1.5])
    batched = jax.jit(jax.vmap(lambda m: fxlms.control(*args, m * rig["mu"]).error))(factors)
    for i, m in enumerate(np.asarray(factors)):
        np.testing.assert_allclose(
            batched[i], fxlms.control(*args, m * rig["mu"]).error, atol=1e-14
        )


def test_vmap_over_delay_and_n_active_equals_exact_runs(rig):
    d, ss, mdl, mu = rig["desired"], rig["dss"], rig["models"], rig["mu"]
    out = jax.vmap(lambda dl, na: fxlms.control(d, ss, mdl, 30, dl, mu, n_active=na).weights)(
        jnp.array([3, 9]), jnp.array([12, 30])
    )
    np.testing.assert_allclose(
        out[0, :12], fxlms.control(d, ss, mdl, 12, 3, mu).weights, atol=1e-14
    )
    np.testing.assert_array_equal(np.asarray(out[0, 12:]), 0.0)
    np.testing.assert_allclose(out[1], fxlms.control(d, ss, mdl, 30, 9, mu).weights, atol=1e-14)


def test_block_by_block_equals_one_shot(rig):
    d, ss, mdl = rig["desired"], rig["dss"], rig["models"]
    inputs, _, wh = fxlms.prepare(d, mdl, 6, variant="modified", dtype=jnp.float64)
    params = fxlms.make_params(ss, mdl, rig["mu"], 16, whitening=wh, dtype=jnp.float64)
    s0 = fxlms.init(16, ss, mdl, dac_delay=1, dtype=jnp.float64)
    s_full, o_full = fxlms.run(s0, inputs, params, variant="modified")
    first = jax.tree_util.tree_map(lambda a: a[:500], inputs)
    rest = jax.tree_util.tree_map(lambda a: a[500:], inputs)
    s1, o1 = fxlms.run(s0, first, params, variant="modified")
    s2, o2 = fxlms.run(s1, rest, params, variant="modified")
    np.testing.assert_allclose(s2.weights, s_full.weights, atol=1e-15)
    np.testing.assert_allclose(np.concatenate([o1.error, o2.error]), o_full.error, atol=1e-15)


def test_setup_then_run_equals_control(rig):
    """fxlms.setup → run → FxLMSResult.from_run is what control returns (control jits the same
    pieces), with every option that setup handles: w0 masked to n_active, power
    normalisation, leakage, the modified variant's drive history, a DAC delay."""
    d, ss, mdl, N = rig["desired"], rig["dss"], rig["models"], rig["N"]
    kw = dict(leakage=0.1, power_normalization={"floor_ratio": 0.2}, variant="modified", dac_delay=1,
              w0=np.full(N, 1e-3), n_active=20, drive_limit=0.5)
    s = fxlms.setup(d, ss, mdl, N, 5, rig["mu"], **kw)
    np.testing.assert_array_equal(np.asarray(s.state.weights[20:]), 0.0)
    np.testing.assert_array_equal(np.asarray(s.state.weights[:20]), 1e-3)
    final, out = fxlms.run(s.state, s.inputs, s.params, variant="modified")
    got = fxlms.FxLMSResult.from_run(s, final, out)
    want = fxlms.control(d, ss, mdl, N, 5, rig["mu"], **kw)
    for name, a, b in zip(want._fields, got, want):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15, err_msg=name)


@pytest.mark.parametrize("pn", [None, {"floor": 1e-3}])
def test_setup_turns_mu_normalized_into_raw_steps_by_hand(rig, pn):
    """μ_n given to setup reaches the raw step μ_n·[P̄]/(N·P_f) with P_f = mean((P̂_i ∗ r)²)
    and P̄ = mean(d_i²) computed here in numpy, and is reported back as μ_n."""
    d, ss, mdl, N = rig["desired"], rig["dss"], rig["models"], rig["N"]
    n = d.shape[0]
    f = np.stack([np.convolve(d[:, 1], mdl[i])[:n] for i in range(2)], axis=1)
    pf = np.mean(f**2, axis=0)
    mu_n = np.array([0.02, 0.1])
    want = mu_n / (N * pf) if pn is None else mu_n * np.mean(d**2, axis=0) / (N * pf)
    s = fxlms.setup(d, ss, mdl, N, 5, mu_normalized=mu_n, power_normalization=pn)
    np.testing.assert_allclose(s.params.mu, want, rtol=1e-12)
    np.testing.assert_allclose(s.filtered_reference_power, pf, rtol=1e-12)
    assert (s.desired_power is None) == (pn is None)
    final, out = fxlms.run(s.state, s.inputs, s.params)
    np.testing.assert_allclose(fxlms.FxLMSResult.from_run(s, final, out).mu_normalized, mu_n, rtol=1e-12)
    with pytest.raises(ValueError, match="exactly one of mu"):
        fxlms.setup(d, ss, mdl, N, 5, want, mu_normalized=mu_n)
    with pytest.raises(ValueError, match="exactly one of mu"):
        fxlms.setup(d, ss, mdl, N, 5)
    with pytest.raises(ValueError, match="mu_normalized"):
        fxlms.setup(d, ss, mdl, N, 5, mu_normalized=np.array([-1.0, 1.0]))


def test_reference_options(rig):
    d = rig["desired"]
    np.testing.assert_array_equal(fxlms.reference_signal(d), d[:, 1])
    np.testing.assert_array_equal(fxlms.reference_signal(d, "sprung"), d[:, 0])
    np.testing.assert_allclose(
        fxlms.reference_signal(d, np.array([0.25, 0.75])), 0.25 * d[:, 0] + 0.75 * d[:, 1]
    )
    r = np.sin(np.arange(len(d)))
    res = fxlms.control(d, rig["dss"], rig["models"], 8, 2, rig["mu"], reference=r)
    np.testing.assert_allclose(res.reference, r)
    want = numpy_fxlms(d, rig["dss"], rig["models"], 8, 2, rig["mu"], ref=r)[1]
    np.testing.assert_allclose(res.error, want, atol=1e-12)


def test_huge_mu_diverges_flagged_not_raised(rig):
    res = fxlms.control(rig["desired"], rig["dss"], rig["models"], rig["N"], 5, rig["mu"] * 1e4)
    assert np.all(np.asarray(res.diverged))


def test_float32_inputs_give_float32(rig):
    res = fxlms.control(
        rig["desired"].astype(np.float32),
        rig["dss"],
        rig["models"].astype(np.float32),
        8,
        3,
        rig["mu"],
    )
    assert res.error.dtype == jnp.float32 and res.weights.dtype == jnp.float32


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(n_taps=0), "n_taps"),
        (dict(delay=-1), "delay"),
        (dict(delay=2.5), "delay"),
        (dict(mu=np.array([0.0, 0.0])), "mu"),
        (dict(mu=np.array([-1.0, 1.0])), "mu"),
        (dict(mu=np.ones(3)), "mu"),
        (dict(desired=np.ones((50, 3))), "desired"),
        (dict(models=np.ones((3, 10))), "models"),
        (dict(models=np.ones(10)), "models"),
        (dict(reference="wheel"), "reference"),
        (dict(reference=np.ones(7)), "reference"),
        (dict(variant="rls"), "variant"),
        (dict(leakage=-1.0), "leakage"),
        (dict(drive_limit=0.0), "drive_limit"),
        (dict(dac_delay=-1), "dac_delay"),
        (dict(power_normalization={"flor": 1.0}), "power_normalization"),
        (dict(w0=np.zeros(3)), "w0"),
        (dict(n_active=99), "n_active"),
        (dict(plant="tustin"), "plant"),
    ],
)
def test_bad_input_names_argument(rig, kw, match):
    args = dict(
        desired=np.ones((50, 2)),
        plant=rig["dss"],
        models=np.ones((2, 10)),
        n_taps=8,
        delay=3,
        mu=np.array([1.0, 1.0]),
    )
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        fxlms.control(**args)


# --------------------------------------------------------------------------- unit-free PN steps
def test_power_normalised_step_is_unit_free_in_amplitude():
    """Power-normalised FxLMS: the same mu_n and floor_ratio give the same relative error at
    x0.1, x1 and x10 desired-signal amplitude (float64), with the one step conversion
    (qcar_jax.spec.stepsize) that the sweep and the rig runner use."""
    from qcar_jax.spec import stepsize

    p = plant.QuarterCarParams.thesis()
    dss = plant.discretize(plant.continuous_ss(p), 1000.0, "tustin")
    rng = np.random.default_rng(0)
    road = scipy.signal.lfilter(*scipy.signal.butter(4, 50.0, fs=1000.0), rng.standard_normal(6000)) * 0.05
    d1 = np.asarray(plant.simulate(dss, jnp.asarray(road, jnp.float64)))
    models = np.asarray(plant.impulse_response(dss, 120)).T  # (2, 120)
    errs = {}
    for amp in (0.1, 1.0, 10.0):
        d = jnp.asarray(amp * d1, jnp.float64)
        _, f, _ = fxlms.prepare(d, jnp.asarray(models), 20)
        pf = np.asarray(jnp.mean(f**2, axis=0))
        pbar = np.asarray(fxlms.desired_power(d))
        mu = stepsize.raw_step(np.array([0.001, 0.01]), 60, pf, pbar)
        res = fxlms.control(d, dss, jnp.asarray(models), 60, 20, jnp.asarray(mu),
                            power_normalization={"floor_ratio": 0.05})
        np.testing.assert_allclose(np.asarray(res.mu_normalized), [0.001, 0.01], rtol=1e-12)
        e = np.asarray(res.error)
        errs[amp] = 100 * np.sqrt(np.mean(e[-2000:] ** 2, 0)) / np.sqrt(np.mean(np.asarray(d)[-2000:] ** 2, 0))
    assert np.all(np.isfinite(errs[1.0])) and np.all(errs[1.0] < 100)
    np.testing.assert_allclose(errs[0.1], errs[1.0], rtol=1e-6)
    np.testing.assert_allclose(errs[10.0], errs[1.0], rtol=1e-6)


def test_stepsize_conversion_round_trip_and_zero_power():
    from qcar_jax.spec import stepsize

    mu = stepsize.raw_step(np.array([0.2, 0.5]), 100, np.array([2.0, 0.0]), np.array([4.0, 1.0]))
    np.testing.assert_allclose(mu, [0.2 * 4.0 / (100 * 2.0), 0.0])  # zero power: step 0
    back = stepsize.normalized_step(mu, 100, np.array([2.0, 0.0]), np.array([4.0, 1.0]))
    np.testing.assert_allclose(back, [0.2, 0.0])
    np.testing.assert_allclose(stepsize.raw_step(0.3, 10, 0.5), 0.3 / 5.0)
    assert stepsize.power_floor({"floor_ratio": 0.1}, np.array([2.0, 4.0])).tolist() == [0.2, 0.4]
    assert stepsize.power_floor({"floor": 0.003}, np.array([2.0, 4.0])) == 0.003
    j = stepsize.raw_step(jnp.asarray([0.2]), 10, jnp.asarray([2.0]))
    assert isinstance(j, jax.Array)
