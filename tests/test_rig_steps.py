"""The rig's per-sample numpy steps against plain loops of the equations and the JAX kernels.

Parity target: 1e-9 in float64 (conftest enables x64). The rig's timing — the response read at
tick k answers the commands up to k−1 — is the JAX kernel with ``dac_delay=0`` on a plant
augmented by one sample of delay (its models, identified on the rig, include that delay).
"""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import scipy.signal

from qcar_jax import fxlms as jfx
from qcar_jax import lms as jlms
from qcar_jax import plant
from qcar_jax.rig import fxlms, lms
from qcar_jax.common import plant_numpy
from qcar_jax.spec import schedules

FS = 1000.0


def _excitation(n, seed=0):
    rng = np.random.default_rng(seed)
    return plant_numpy.shaped_noise(n, [{"order": 4, "cutoff_hz": 60.0}], 0.05, FS, rng)


def _jax_plant():
    return plant.discretize(plant.continuous_ss(plant.QuarterCarParams.thesis()), FS, "tustin")


def _delayed_plant(dss):
    """``z⁻¹ · P`` as a StateSpace: one extra state holds the previous input."""
    A, B, C, D = (np.asarray(m) for m in dss[:4])
    n = A.shape[0]
    Aa = np.zeros((n + 1, n + 1))
    Aa[:n, :n] = A
    Aa[:n, n] = B[:, 0]
    Ba = np.zeros((n + 1, 1))
    Ba[n, 0] = 1.0
    Ca = np.hstack([C, D])
    return plant.StateSpace(jnp.asarray(Aa), jnp.asarray(Ba), jnp.asarray(Ca), jnp.zeros((2, 1)), dss.dt)


# --------------------------------------------------------------------------- numpy plant


def test_numpy_plant_equals_jax_plant():
    dss = _jax_plant()
    ours = plant_numpy.discretize(plant_numpy.continuous_ss(), FS, "tustin")
    for a, b in zip(ours, dss[:4]):
        np.testing.assert_allclose(a, np.asarray(b), rtol=1e-12, atol=1e-15)
    zoh = plant_numpy.discretize(plant_numpy.continuous_ss(), FS, "zoh")
    ref = scipy.signal.cont2discrete(plant_numpy.continuous_ss(), 1 / FS, "zoh")
    for a, b in zip(zoh, ref[:4]):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-14)
    u = _excitation(3000)
    y_ref = np.asarray(plant.simulate(dss, jnp.asarray(u)))
    np.testing.assert_allclose(plant_numpy.simulate(ours, u), y_ref, rtol=1e-9, atol=1e-12)
    car = plant_numpy.LinearQuarterCar(FS)
    y_step = np.array([car.step(uk) for uk in u])
    np.testing.assert_allclose(y_step, y_ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(list(plant_numpy.thesis_params().values()), list(plant.QuarterCarParams.thesis().as_dict().values()), rtol=1e-14)


def test_sensor_noise_of_the_sim_plant():
    quiet, noisy = plant_numpy.LinearQuarterCar(FS), plant_numpy.LinearQuarterCar(FS, noise_g=0.01, seed=3)
    u = _excitation(4000)
    diff = np.array([noisy.step(v) for v in u]) - np.array([quiet.step(v) for v in u])
    np.testing.assert_allclose(np.std(diff, axis=0), [0.01, 0.01], rtol=0.05)
    assert abs(np.corrcoef(diff.T)[0, 1]) < 0.05  # independent per channel
    noisy.reset()
    quiet = plant_numpy.LinearQuarterCar(FS)
    again = np.array([noisy.step(v) for v in u[:10]]) - np.array([quiet.step(v) for v in u[:10]])
    np.testing.assert_array_equal(again, diff[:10])  # reset replays the same noise


# --------------------------------------------------------------------------- LMS


def _lms_loop(x, d, mu, L, normalized=False, eps=1e-6, leakage=0.0):
    """Plain per-sample loop of eq 21 for several paths sharing x (no ring buffers)."""
    n, P = d.shape
    W = np.zeros((P, L))
    e = np.zeros((n, P))
    for k in range(n):
        X = np.zeros(L)
        m = min(L, k + 1)
        X[:m] = x[k::-1][:m]
        for i in range(P):
            y = W[i] @ X
            e[k, i] = d[k, i] - y
            mk = mu[i] / (eps + X @ X) if normalized else mu[i]
            W[i] = (1 - mk * leakage) * W[i] + mk * e[k, i] * X
    return W, e


@pytest.mark.parametrize("normalized,leakage", [(False, 0.0), (True, 0.0), (False, 0.5)])
def test_lms_step_equals_plain_loop_and_jax(normalized, leakage):
    n, L = 1500, 40
    x = _excitation(n, 1)
    d = plant_numpy.simulate(plant_numpy.discretize(plant_numpy.continuous_ss(), FS), x)
    p_x = np.mean(x**2)
    mu = np.array([0.3, 0.1]) if normalized else np.array([0.3, 0.1]) / (L * p_x)
    state, y, e = lms.run(x, d, mu, L, normalized=normalized, leakage=leakage)
    W_ref, e_ref = _lms_loop(x, d, mu, L, normalized, leakage=leakage)
    scale = np.max(np.abs(W_ref))
    np.testing.assert_allclose(state.weights, W_ref, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(e, e_ref, rtol=0, atol=1e-9 * np.max(np.abs(d)))
    res = jlms.identify_plant(jnp.asarray(x), jnp.asarray(d), jnp.asarray(mu), L, normalized=normalized, leakage=leakage)
    np.testing.assert_allclose(state.weights, np.asarray(res.weights), rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(e, np.asarray(res.error), rtol=0, atol=1e-9 * np.max(np.abs(d)))
    np.testing.assert_allclose(y + e, d, atol=1e-15)


def test_lms_state_in_state_out_block_equals_one_shot():
    x = _excitation(900, 2)
    d = np.stack([x, 0.5 * np.roll(x, 3)], axis=1)
    mu = np.array([0.05, 0.05])
    full, _, e_full = lms.run(x, d, mu, 16)
    st, _, e1 = lms.run(x[:400], d[:400], mu, 16)
    snap = lms.copy_state(st)
    st, _, e2 = lms.run(x[400:], d[400:], mu, 16, state=st)
    np.testing.assert_array_equal(full.weights, st.weights)
    np.testing.assert_array_equal(e_full, np.concatenate([e1, e2]))
    assert not np.array_equal(snap.weights, st.weights)  # the snapshot is independent


def test_lms_recovers_a_known_fir():
    h = np.array([0.0, 0.5, -0.25, 0.125, 0.02])
    x = np.random.default_rng(3).standard_normal(6000)
    d = scipy.signal.lfilter(h, [1.0], x)[:, None]
    st, _, _ = lms.run(x, d, np.array([0.02]), 5)
    np.testing.assert_allclose(st.weights[0], h, atol=1e-8)


# --------------------------------------------------------------------------- FxLMS


def _fxlms_loop(desired, models, N, delay, mu, dss):
    """Plain loop of eq 23 on the rig's timing (the plant answers u up to k−1)."""
    A, B, C, D = (np.asarray(m) for m in dss[:4])
    n = desired.shape[0]
    r = desired[:, 1]
    f = np.stack([np.convolve(r, models[i])[:n] for i in range(2)], axis=1)
    W = np.zeros(N)
    x = np.zeros(A.shape[0])
    u_prev = 0.0
    e = np.zeros((n, 2))
    for k in range(n):
        y = C @ x + D[:, 0] * u_prev
        x = A @ x + B[:, 0] * u_prev
        R = np.zeros(N)
        m = min(N, k + 1)
        R[:m] = r[k::-1][:m]
        u = W @ R
        dd = desired[k - delay] if k >= delay else np.zeros(2)
        e[k] = dd - y
        for i in range(2):
            F = np.zeros(N)
            F[:m] = f[k::-1, i][:m]
            W = W + mu[i] * e[k, i] * F
        u_prev = u
    return W, e


@pytest.fixture(scope="module")
def control_case():
    n, L, N, delay = 3000, 48, 64, 12
    dss = _jax_plant()
    car = plant_numpy.LinearQuarterCar(FS)
    x = _excitation(6000, 4)
    y_id = np.array([car.step(0.0 if k == 0 else x[k - 1]) for k in range(x.shape[0])])  # rig timing
    st, _, _ = lms.run(x, y_id, np.array([0.2, 0.2]) / (L * np.mean(x**2)), L)
    models = st.weights
    desired = plant_numpy.simulated_desired(n, FS, np.random.default_rng(7))
    r = desired[:, 1]
    f = fxlms.filtered_reference(r, models)
    p_f = np.mean(f**2, axis=0)
    mu = np.array([0.01, 0.1]) / (N * p_f)
    return {"n": n, "N": N, "delay": delay, "dss": dss, "models": models, "desired": desired, "mu": mu, "f": f}


def _rig_run(c, **kw):
    car = plant_numpy.LinearQuarterCar(FS)
    return fxlms.run(c["desired"], car.step, c["models"], c["N"], c["delay"], c["mu"], **kw)


def test_fxlms_step_equals_plain_loop(control_case):
    c = control_case
    st, drive, err, resp = _rig_run(c)
    W_ref, e_ref = _fxlms_loop(c["desired"], c["models"], c["N"], c["delay"], c["mu"], c["dss"])
    np.testing.assert_allclose(st.weights, W_ref, rtol=0, atol=1e-9 * np.max(np.abs(W_ref)))
    np.testing.assert_allclose(err, e_ref, rtol=0, atol=1e-9 * np.max(np.abs(c["desired"])))
    # it does control: the error power falls well below the desired power at the end
    tail = slice(-1000, None)
    assert np.mean(err[tail, 1] ** 2) < 0.3 * np.mean(c["desired"][tail, 1] ** 2)


def test_filtered_reference_equals_jax(control_case):
    # (the whitening filter and the power envelope are checked through the prewhitened and
    # power-normalised control runs below, where JAX computes its own)
    c = control_case
    r = c["desired"][:, 1]
    ref = np.asarray(jfx.filtered_reference(jnp.asarray(r), jnp.asarray(c["models"])))
    np.testing.assert_allclose(c["f"], ref, rtol=0, atol=1e-12 * np.max(np.abs(c["f"])))


CASES = [
    ("fxlms", {}),
    ("fxlms", {"leakage": 0.05, "drive_limit": 0.02, "power_normalization": {"floor": 0.05}, "schedule": {"exponential_decay": {"transition_s": 1.0, "decay_rate": 0.5}}}),
    ("modified", {"power_normalization": {"floor": 0.05, "cutoff_hz": 0.5, "order": 2}}),
    ("prewhitened", {}),
]


@pytest.mark.parametrize("variant,opts", CASES, ids=["fxlms", "fxlms-leak-limit-pn-schedule", "modified-pn", "prewhitened"])
def test_fxlms_variants_equal_jax_control(control_case, variant, opts):
    c = control_case
    n, delay = c["n"], c["delay"]
    pn = opts.get("power_normalization")
    scale = None
    if pn is not None:
        d_del = np.zeros_like(c["desired"])
        d_del[delay:] = c["desired"][:-delay]
        scale = 1.0 / np.maximum(fxlms.power_envelope(d_del, FS, pn.get("cutoff_hz", 0.3), pn.get("order", 2)), pn["floor"])
    mu = c["mu"]
    if pn is not None:
        mu = mu * np.mean(c["desired"] ** 2, axis=0)  # the error is divided by ~P_desired
    mult = schedules.multipliers(opts.get("schedule", "constant"), n, FS)
    wh = None
    if variant == "prewhitened":
        wh = np.stack([fxlms.whitening_filter(c["f"][:, i], 16, 1e-3) for i in range(2)])
    car = plant_numpy.LinearQuarterCar(FS)
    st, drive, err, resp = fxlms.run(
        c["desired"], car.step, c["models"], c["N"], delay, mu, variant=variant, leakage=opts.get("leakage", 0.0), drive_limit=opts.get("drive_limit"), scale=scale, mu_factor=mult, whitening=wh
    )
    mj = jnp.asarray(mult)
    res = jfx.control(
        jnp.asarray(c["desired"]), _delayed_plant(c["dss"]), jnp.asarray(c["models"]), c["N"], delay, jnp.asarray(mu),
        leakage=opts.get("leakage", 0.0), drive_limit=opts.get("drive_limit"), power_normalization=pn, variant=variant,
        dac_delay=0, mu_schedule=None if "schedule" not in opts else (lambda k: mj[k]),
    )
    w_ref = np.asarray(res.weights)
    np.testing.assert_allclose(st.weights, w_ref, rtol=0, atol=1e-9 * np.max(np.abs(w_ref)))
    np.testing.assert_allclose(err, np.asarray(res.error), rtol=0, atol=1e-9 * np.max(np.abs(c["desired"])))
    np.testing.assert_allclose(drive, np.asarray(res.drive), rtol=0, atol=1e-9 * np.max(np.abs(drive)))
    assert np.all(np.isfinite(st.weights)) and np.mean(err[-500:] ** 2) < np.mean(c["desired"][-500:] ** 2)  # converging, not diverged
    if opts.get("drive_limit"):
        assert np.max(np.abs(drive)) <= opts["drive_limit"] + 1e-15
        assert np.any(np.abs(drive) == opts["drive_limit"])  # the limit was active


def test_fxlms_state_in_state_out_and_hold(control_case):
    c = control_case
    st = fxlms.init(c["N"], c["models"])
    rng = np.random.default_rng(0)
    r = rng.standard_normal(50)
    y = rng.standard_normal((50, 2))
    for k in range(50):
        st, u, _ = fxlms.command(st, r[k])
        st, _ = fxlms.adapt(st, u, y[k], y[k] * 0.5, c["mu"], enabled=(k < 25))
    w25 = st.weights.copy()
    st2, u, _ = fxlms.command(st, 0.3)
    st2, _ = fxlms.adapt(st2, u, (0.1, 0.2), (0.0, 0.0), c["mu"], enabled=False)
    np.testing.assert_array_equal(st2.weights, w25)
    assert st2.k == 51


# --------------------------------------------------------------------------- schedules vs optax

SCHEDULE_CASES = [
    ({"exponential_decay": {"transition_s": 0.3, "decay_rate": 0.1}}, optax.exponential_decay(1.0, 300, 0.1)),
    ({"exponential_decay": {"transition_steps": 100, "decay_rate": 0.5, "transition_begin_s": 0.2, "staircase": True, "end_value": 0.2}},
     optax.exponential_decay(1.0, 100, 0.5, transition_begin=200, staircase=True, end_value=0.2)),
    ({"exponential_decay": {"transition_s": 0.1, "decay_rate": 0.5, "end_value_ratio": 0.05}},  # the sweep's form
     optax.exponential_decay(1.0, 100, 0.5, end_value=0.05)),
    ({"linear": {"end_value": 0.1, "transition_s": 0.5, "transition_begin_s": 0.1}}, optax.linear_schedule(1.0, 0.1, 500, 100)),
    ({"polynomial": {"init_value": 2.0, "end_value": 0.1, "power": 2.0, "transition_s": 0.5}}, optax.polynomial_schedule(2.0, 0.1, 2.0, 500)),
    ({"cosine_decay": {"decay_s": 0.6, "alpha": 0.1}}, optax.cosine_decay_schedule(1.0, 600, 0.1)),
    ({"piecewise_constant": {"boundaries_s": [0.2, 0.5], "scales": [0.5, 0.1]}}, optax.piecewise_constant_schedule(1.0, {200: 0.5, 500: 0.1})),
    ({"warmup_exponential_decay": {"init_value": 0.1, "peak_value": 1.0, "warmup_s": 0.1, "transition_s": 0.2, "decay_rate": 0.3}},
     optax.warmup_exponential_decay_schedule(0.1, 1.0, 100, 200, 0.3)),
    ({"warmup_cosine_decay": {"init_value": 0.0, "peak_value": 1.0, "warmup_s": 0.1, "decay_s": 0.8, "end_value": 0.05}},
     optax.warmup_cosine_decay_schedule(0.0, 1.0, 100, 800, 0.05)),
    ({"linear_onecycle": {"transition_s": 0.8, "peak_value": 1.0}}, optax.linear_onecycle_schedule(800, 1.0)),
    ({"cosine_onecycle": {"transition_s": 0.8, "peak_value": 1.0}}, optax.cosine_onecycle_schedule(800, 1.0)),
    ({"constant": {"value": 0.5}}, optax.constant_schedule(0.5)),
]


@pytest.mark.parametrize("spec,ref", SCHEDULE_CASES, ids=[next(iter(s)) + str(i) for i, (s, _) in enumerate(SCHEDULE_CASES)])
def test_schedules_equal_optax(spec, ref):
    n = 1000
    ours = schedules.multipliers(spec, n, FS)
    theirs = np.asarray(jax.vmap(lambda k: jnp.asarray(ref(k), float))(jnp.arange(n)), dtype=float)
    np.testing.assert_allclose(ours, theirs, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize(
    "spec,key",
    [
        ({"exponential_decay": {"decay_rate": 0.1}}, "control.mu_schedule.exponential_decay.transition_steps"),
        ({"exponential_decay": {"decay_rate": 0.1, "transition_s": 1, "transiton_begin_s": 2}}, "transiton_begin_s"),
        ({"exponental_decay": {}}, "did you mean 'exponential_decay'"),
        ({"linear": {"end_value": "x", "transition_s": 1}}, "control.mu_schedule.linear.end_value"),
        ("cosine", "control.mu_schedule"),
    ],
)
def test_schedule_errors_name_the_key(spec, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.").replace("(", r"\(")):
        schedules.check(spec)


def test_hold_work_slices_equal_one_shot(control_case):
    """The runner's sliced hold-phase computation equals the one-shot filtered-reference power
    and whitening filters (which equal the JAX kernel's, above)."""
    from types import SimpleNamespace

    from qcar_jax.rig.runner import _HoldWork

    c = control_case
    r = np.concatenate([c["desired"][:, 1]] * 4)  # several slices
    hw = _HoldWork(SimpleNamespace(reference=r), c["models"], {"variant": "prewhitened"})
    hw.SLICE = 1000
    ticks = 0
    while not hw.done:
        hw.slice()
        ticks += 1
    assert ticks == 2 * 12
    f = fxlms.filtered_reference(r, c["models"])
    np.testing.assert_allclose(hw.power, np.mean(f**2, axis=0), rtol=1e-12)
    ref = np.stack([fxlms.whitening_filter(f[:, i], 16, 1e-3) for i in range(2)])
    np.testing.assert_allclose(hw.whitening, ref, rtol=1e-10, atol=1e-13)
