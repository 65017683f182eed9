"""Rig effects (issue 11) against the linear model, analytic cases, scipy, and the numpy port."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.signal

from qcar_jax import fxlms, plant, signals
from qcar_jax.sim.effects import (
    RigEffects,
    butter_sections,
    make_rig,
    robust,
    select_robust,
    simulate_rig,
)
from qcar_jax.sim.loop import control_on_rig
from qcar_jax.plant import G, QuarterCarParams
from qcar_jax.common import effects_numpy
from qcar_jax.common.effects_numpy import NumpyRigPlant

FS = 1000.0


@pytest.fixture(scope="module")
def qc():
    return QuarterCarParams.thesis()


@pytest.fixture(scope="module")
def drive():
    """60 Hz band-limited road velocity, 0.05 m/s rms, 1500 samples."""
    return np.asarray(
        signals.band_limited_noise(
            jax.random.PRNGKey(0), 1500, [{"order": 4, "cutoff_hz": 60.0}], 0.05
        )
    )


@jax.jit
def _trace_jit(params, eff, u):
    rig = make_rig(params, eff, FS, dtype=u.dtype)

    def body(s, uk):
        s, y = rig.step(s, uk)
        return s, (y, s.x)

    return jax.lax.scan(body, rig.state0, u)[1]


def _trace(params, eff, u):
    """Outputs (n, 2) G and the state after each sample (n, n_x)."""
    y, xs = _trace_jit(params, eff, jnp.asarray(u, jnp.float64))
    return np.asarray(y), np.asarray(xs)


# ---------------------------------------------------------------- presets and validation


def test_presets_and_single_source():
    ideal, rig = RigEffects.ideal(), RigEffects.rig_like()
    assert ideal == RigEffects() and ideal.is_linear and ideal.enabled == ()
    assert set(rig.enabled) == set(effects_numpy.FLAG_DEFAULTS)
    # the dataclass defaults are the numpy module's numbers (one source of truth)
    assert rig.as_dict() == effects_numpy.resolve_effects("rig_like")
    assert ideal.as_dict() == effects_numpy.resolve_effects(None)
    assert RigEffects.from_dict({"preset": "rig_like", "friction_n": 20}) == rig.replace(
        friction_n=20.0
    )
    # thesis bounds: friction below 10 lbf, ±10 G sensors, actuator at 150 Hz
    assert (
        rig.friction_n < 10 * 4.4482216152605 and rig.range_g == 10.0 and rig.actuator_hz == 150.0
    )


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"friction_n": -1.0}, "friction_n"),
        ({"delay_samples": 1.5}, "delay_samples"),
        ({"actuator": 1}, "actuator"),
        ({"method": "euler"}, "method"),
        ({"substeps": 0}, "substeps"),
        ({"noise_rms_g": [0.1, 0.2, 0.3]}, "noise_rms_g"),
        ({"actuator_hz": 0.0}, "actuator_hz"),
    ],
)
def test_bad_effects_raise_naming_the_field(kwargs, word):
    with pytest.raises(ValueError, match=word):
        RigEffects(**kwargs)


def test_bad_inputs_raise(qc, drive):
    with pytest.raises(ValueError, match="unknown key"):
        RigEffects.from_dict({"preset": "rig_like", "fricton_n": 3})
    with pytest.raises(ValueError, match="preset"):
        RigEffects.from_dict({"preset": "track"})
    with pytest.raises(ValueError, match="key"):
        simulate_rig(qc, RigEffects(sensor_noise=True), drive)
    with pytest.raises(ValueError, match="lowpass_hz"):
        simulate_rig(qc, RigEffects(lowpass_order=2, lowpass_hz=600.0), drive)
    with pytest.raises(ValueError, match="u must be 1-D"):
        simulate_rig(qc, RigEffects.ideal(), drive[:, None])
    with pytest.raises(ValueError, match="params.k_s"):
        NumpyRigPlant({"m_s": 1.0, "m_u": 1.0, "k_s": -1.0, "k_u": 1.0, "c_s": 1.0})


# ---------------------------------------------------------------- effects off = linear model


@pytest.mark.parametrize("method", ["tustin", "zoh"])
def test_ideal_is_exactly_the_linear_model(qc, drive, method):
    y = simulate_rig(qc, RigEffects.ideal(method), drive, FS)
    ref = plant.simulate(plant.discretize(plant.continuous_ss(qc), FS, method), drive)
    np.testing.assert_array_equal(np.asarray(y), np.asarray(ref))
    # every switch of rig_like turned off is the ideal model too
    off = RigEffects.rig_like(
        **{
            k: (0 if not isinstance(v, bool) else False)
            for k, v in effects_numpy.FLAG_DEFAULTS.items()
        },
        method=method,
    )
    assert off.is_linear
    np.testing.assert_array_equal(np.asarray(simulate_rig(qc, off, drive, FS)), np.asarray(ref))


def test_rk4_path_converges_to_the_exact_zoh_model(qc, drive):
    """The nonlinear integrator with no effect equals the matrix-exponential ZOH model to 1e-9."""
    ref = np.asarray(plant.simulate(plant.discretize(plant.continuous_ss(qc), FS, "zoh"), drive))
    y = np.asarray(simulate_rig(qc, RigEffects(integrator="rk4", substeps=16), drive, FS))
    assert np.max(np.abs(y - ref)) / np.max(np.abs(ref)) < 1e-9


@pytest.fixture(scope="module")
def rk4_linear(qc, drive):
    return np.asarray(simulate_rig(qc, RigEffects(integrator="rk4"), drive, FS))


@pytest.mark.parametrize(
    "neutral",
    [
        {"friction": True, "friction_n": 0.0},
        {"asymmetric_damping": True, "damper_asymmetry": 0.0},
        {"progressive_spring": True, "spring_cubic": 0.0},
        {"liftoff": True, "tire_preload_scale": 1000.0},
        {"sensor_noise": True, "noise_rms_g": 0.0},
        {"sensor_clip": True, "range_g": 1e6},
    ],
    ids=lambda d: next(iter(d)),
)
def test_each_effect_switched_on_but_neutral_equals_it_off(qc, drive, rk4_linear, neutral):
    key = jax.random.PRNGKey(1)
    y = np.asarray(simulate_rig(qc, RigEffects(integrator="rk4", **neutral), drive, FS, key))
    np.testing.assert_allclose(y, rk4_linear, rtol=0, atol=1e-12 * np.max(np.abs(rk4_linear)))


# ---------------------------------------------------------------- analytic cases


def test_actuator_step_response_is_the_analytic_second_order():
    """A displacement-command step through the servo loop: x_a(t) = X0·(1 − e^{−ζωt}(cos ω_d t + ζ/√(1−ζ²) sin ω_d t))."""
    qc = QuarterCarParams.thesis()
    eff = RigEffects(
        actuator=True,
        actuator_velocity_limit=math.inf,
        substeps=8,
        actuator_hz=150.0,
        actuator_zeta=0.7,
    )
    x0, n = 1e-3, 100
    u = np.zeros(n)
    u[0] = x0 * FS  # one sample of velocity = a command step of x0
    _, xs = _trace(qc, eff, u)
    x_a = x0 - xs[:, 4]  # state 4 = x_c − x_a
    w, z = 2 * np.pi * 150.0, 0.7
    wd = w * np.sqrt(1 - z * z)
    t = (np.arange(n) + 1) / FS
    ref = x0 * (1 - np.exp(-z * w * t) * (np.cos(wd * t) + z / np.sqrt(1 - z * z) * np.sin(wd * t)))
    np.testing.assert_allclose(x_a, ref, rtol=0, atol=3e-6 * x0)
    np.testing.assert_allclose(
        xs[:, 5], np.gradient(ref, 1 / FS), rtol=0, atol=0.05 * np.max(np.abs(xs[:, 5]))
    )


def test_actuator_velocity_limit_and_transport_delay(qc, drive):
    eff = RigEffects(actuator=True, actuator_velocity_limit=0.2)
    u = np.zeros(200)
    u[0] = 0.05 * FS  # a 50 mm command step: far beyond the small-signal regime
    _, xs = _trace(qc, eff, u)
    assert 0.98 * 0.2 < np.max(xs[:, 5]) < 0.2  # the pan slews at (just under) the valve limit
    # a transport delay of d samples shifts the whole response by d samples, exactly
    y0 = np.asarray(simulate_rig(qc, RigEffects(actuator=True), drive, FS))
    y3 = np.asarray(simulate_rig(qc, RigEffects(actuator=True, delay_samples=3), drive, FS))
    np.testing.assert_array_equal(y3[:3], 0.0)
    np.testing.assert_allclose(y3[3:], y0[:-3], rtol=0, atol=1e-15)


def test_friction_stick_slip_threshold(qc):
    """Quasi-static pan motion x_in = X(1 − cos 2πft) at 0.5 Hz: the sprung mass stays stuck
    while the suspension force k_eq·x_in < F_c (peak 2·k_eq·X), and breaks away at F_c."""
    f_c, v0 = 8 * 4.4482216152605, 1e-5
    eff = RigEffects(friction=True, friction_n=f_c, friction_velocity=v0, substeps=16)
    k_eq = qc.k_s * qc.k_u / (qc.k_s + qc.k_u)
    x_star = f_c / (2 * k_eq)
    t = (np.arange(2000) + 0.5) / FS
    for ratio in (0.8, 2.0):
        x_amp = ratio * x_star
        u = 2 * np.pi * 0.5 * x_amp * np.sin(2 * np.pi * 0.5 * t)
        _, xs = _trace(qc, eff, u)
        vz = xs[:, 1]
        f_susp = -(qc.k_s * xs[:, 0] + qc.c_s * (xs[:, 1] - xs[:, 3]))  # force on the sprung mass
        if ratio < 1:
            # stuck: only the tanh creep v0·atanh(F/F_c) (< 1.5 v0), while the pan moves at ~20 v0
            assert np.max(np.abs(u)) > 15 * v0
            assert np.max(np.abs(vz)) < 1.5 * v0
            assert np.max(np.abs(f_susp)) < f_c
        else:
            moving = np.abs(vz) > 20 * v0
            assert moving.any()
            k = int(np.argmax(moving))
            assert 0.98 * f_c < abs(f_susp[k]) < 1.15 * f_c  # breakaway at the Coulomb force
            assert np.all(np.abs(vz[:k]) < 20 * v0)


def test_liftoff_only_when_the_tire_force_would_go_negative(qc):
    """Tire force W − k_u(y − x_in) (W the static load): the lift-off model equals the linear
    one until the linear tire force first goes negative, and in flight ÿ feels −W instead."""
    scale = 0.3
    eff = RigEffects(liftoff=True, tire_preload_scale=scale)
    lin = RigEffects(integrator="rk4")
    n = 1500
    env = np.linspace(0.0, 1.0, n)
    u = env * np.asarray(
        signals.band_limited_noise(
            jax.random.PRNGKey(3), n, [{"order": 4, "cutoff_hz": 40.0}], 0.15
        )
    )
    w = scale * (qc.m_s + qc.m_u) * G
    y_lin, x_lin = _trace(qc, lin, u)
    y_lo, x_lo = _trace(qc, eff, u)
    tension = w - qc.k_u * x_lin[:, 2] < 0  # state after sample k
    assert tension.any() and not tension[:200].any()
    k1 = int(np.argmax(tension))  # the first interval that ends in tension is k1
    np.testing.assert_allclose(
        y_lo[: k1 + 1], y_lin[: k1 + 1], rtol=0, atol=1e-10
    )  # outputs use the state before the step
    assert np.max(np.abs(y_lo[k1 + 2 :] - y_lin[k1 + 2 :])) > 1e-3
    # the unsprung acceleration of the lift-off trajectory, from its own states: contact vs flight
    xs = np.vstack([np.zeros((1, 4)), x_lo[:-1]])  # state at the start of each sample
    spring = qc.k_s * xs[:, 0] + qc.c_s * (xs[:, 1] - xs[:, 3])
    contact = w - qc.k_u * xs[:, 2]
    expected = np.where(contact > 0, spring - qc.k_u * xs[:, 2], spring - w) / qc.m_u / G
    assert (contact < 0).sum() > 5
    np.testing.assert_allclose(y_lo[:, 1], expected, rtol=1e-9, atol=1e-12)


def test_asymmetric_damping_jacks_the_car_down(qc):
    """Periodic steady state: mean sprung acceleration 0 ⇒ k_s⟨δ⟩ = −c_s·a·⟨v·tanh(v/v_d)⟩ (v = δ̇),
    i.e. a stiffer rebound pulls the body down (⟨δ⟩ < 0)."""
    a, vd = 0.4, 0.02
    eff = RigEffects(asymmetric_damping=True, damper_asymmetry=a, damper_velocity=vd)
    f, n = 8.0, 4000
    t = np.arange(n) / FS
    u = 0.1 * np.sin(2 * np.pi * f * t)
    _, xs = _trace(qc, eff, u)
    per = int(FS / f)
    last = slice(n - 20 * per, n)  # 20 whole periods after 1.5 s of settling
    v = xs[last, 1] - xs[last, 3]
    mean_defl = np.mean(xs[last, 0])
    predicted = -qc.c_s * a * np.mean(v * np.tanh(v / vd)) / qc.k_s
    assert mean_defl < 0
    assert mean_defl == pytest.approx(predicted, rel=0.02)


def _reference_rig(qc, cfg, u, fs):
    """Independent per-sample reference: the documented equations integrated by scipy's DOP853."""
    dt = 1.0 / fs
    w = cfg["tire_preload_scale"] * (qc.m_s + qc.m_u) * G
    om, zeta, vlim = (
        2 * np.pi * cfg["actuator_hz"],
        cfg["actuator_zeta"],
        cfg["actuator_velocity_limit"],
    )

    def acc(x):
        ds, vz, dtire, vy = x[:4]
        fk = qc.k_s * ds * (1 + cfg["spring_cubic"] * ds**2)
        v = vz - vy
        fc = qc.c_s * v * (1 + cfg["damper_asymmetry"] * np.tanh(v / cfg["damper_velocity"]))
        ff = cfg["friction_n"] * np.tanh(vz / cfg["friction_velocity"])
        ft = max(w - qc.k_u * dtire, 0.0) - w
        return (-fk - fc - ff) / qc.m_s, (fk + fc + ft) / qc.m_u

    def rhs(_t, x):
        zdd, ydd = acc(x)
        va = x[5]
        return [
            x[1] - x[3],
            zdd,
            x[3] - va,
            ydd,
            -va,
            2 * zeta * om * (vlim * np.tanh(om / (2 * zeta) * x[4] / vlim) - va),
        ]

    x = np.zeros(6)
    line = [0.0] * cfg["delay_samples"]
    out = []
    for uk in u:
        zdd, ydd = acc(x)
        out.append([zdd / G, ydd / G])
        line.append(uk)
        x[4] += dt * line.pop(0)
        x = scipy.integrate.solve_ivp(rhs, (0.0, dt), x, method="DOP853", rtol=1e-11, atol=1e-14).y[
            :, -1
        ]
    return np.array(out)


def test_mechanical_effects_match_an_independent_ode_solution(qc):
    cfg = {
        "actuator_hz": 150.0,
        "actuator_zeta": 0.7,
        "actuator_velocity_limit": 0.3,
        "delay_samples": 2,
        "friction_n": 35.0,
        "friction_velocity": 1e-3,
        "damper_asymmetry": 0.4,
        "damper_velocity": 0.02,
        "spring_cubic": 400.0,
        "tire_preload_scale": 0.4,
    }
    flags = dict(
        actuator=True, friction=True, asymmetric_damping=True, progressive_spring=True, liftoff=True
    )
    u = np.asarray(
        signals.band_limited_noise(
            jax.random.PRNGKey(4), 300, [{"order": 4, "cutoff_hz": 40.0}], 0.12
        )
    )
    ref = _reference_rig(qc, cfg, u, FS)
    assert np.abs(ref[:, 1]).max() > 1.0  # a real workout: G-level accelerations (with lift-off)
    # the kinks of max(0, ·) cost RK4 its fourth order, but it converges to the reference
    # (measured: 4e-5, 1.4e-5, 1.7e-6, 1.2e-6, 1.2e-7 of the peak at 4, 8, 16, 32, 64 substeps)
    for substeps, tol in ((8, 3e-5), (64, 3e-7)):
        y = np.asarray(simulate_rig(qc, RigEffects(substeps=substeps, **flags, **cfg), u, FS))
        np.testing.assert_allclose(y, ref, rtol=0, atol=tol * np.max(np.abs(ref)))


# ---------------------------------------------------------------- accelerometer chain


@pytest.mark.parametrize("order", [1, 2, 3, 4, 5])
@pytest.mark.parametrize("btype", ["low", "high"])
def test_butter_sections_equal_scipy(order, btype):
    cutoff = 80.0 if btype == "low" else 0.7
    x = np.random.default_rng(order).standard_normal(3000)
    ref = scipy.signal.sosfilt(
        scipy.signal.butter(order, cutoff, btype=btype, fs=FS, output="sos"), x
    )
    for sos in (
        np.array(butter_sections(order, cutoff, FS, btype, jnp.float64)),
        effects_numpy.butter_sections(order, cutoff, FS, btype),
    ):
        np.testing.assert_allclose(
            scipy.signal.sosfilt(sos, x), ref, rtol=0, atol=1e-10 * np.max(np.abs(ref))
        )


def test_sensor_chain_equals_scipy_filters_clip_and_noise(qc, drive, rk4_linear):
    a_true = rk4_linear
    eff = RigEffects(
        integrator="rk4", lowpass_order=4, lowpass_hz=100.0, highpass_order=1, highpass_hz=0.5
    )
    y = np.asarray(simulate_rig(qc, eff, drive, FS))
    sos = np.vstack(
        [
            scipy.signal.butter(4, 100.0, fs=FS, output="sos"),
            scipy.signal.butter(1, 0.5, btype="high", fs=FS, output="sos"),
        ]
    )
    np.testing.assert_allclose(
        y, scipy.signal.sosfilt(sos, a_true, axis=0), rtol=0, atol=1e-10 * np.max(np.abs(a_true))
    )
    # range clipping
    rng = 0.3 * np.max(np.abs(a_true))
    y = np.asarray(
        simulate_rig(qc, RigEffects(integrator="rk4", sensor_clip=True, range_g=rng), drive, FS)
    )
    np.testing.assert_allclose(y, np.clip(a_true, -rng, rng), rtol=0, atol=1e-12)
    # additive noise floor [sprung, unsprung], given sequence or from a key
    rms = np.array([0.01, 0.02])
    eff = RigEffects(integrator="rk4", sensor_noise=True, noise_rms_g=rms)
    n = np.random.default_rng(0).standard_normal((drive.shape[0], 2))
    y = np.asarray(simulate_rig(qc, eff, drive, FS, noise=n))
    np.testing.assert_allclose(y - a_true, rms * n, rtol=0, atol=1e-12)
    y = np.asarray(simulate_rig(qc, eff, drive, FS, jax.random.PRNGKey(7)))
    np.testing.assert_allclose(np.std(y - a_true, axis=0), rms, rtol=0.06)


# ---------------------------------------------------------------- numpy port, state, transforms


@pytest.fixture(scope="module")
def rig_like_run(qc, drive):
    noise = np.random.default_rng(5).standard_normal((drive.shape[0], 2))
    eff = RigEffects.rig_like(tire_preload_scale=0.5)  # some lift-off in this short run too
    y, sf = simulate_rig(qc, eff, drive * 3.0, FS, noise=noise, return_state=True)
    return eff, noise, np.asarray(y), sf


def test_numpy_port_equals_jax_with_every_effect_on(qc, drive, rig_like_run):
    eff, noise, y, _ = rig_like_run
    port = NumpyRigPlant(qc, eff, FS, noise=noise)
    assert port.input == "velocity"
    y_np = port.simulate(drive * 3.0)
    np.testing.assert_allclose(y_np, y, rtol=0, atol=1e-9)
    port.reset()  # reset: same run again
    np.testing.assert_allclose([port.step(u) for u in drive[:50] * 3.0], y[:50], rtol=0, atol=1e-9)
    # a preset name / YAML-style mapping gives the same plant
    assert (
        NumpyRigPlant(qc.as_dict(), {"preset": "rig_like", "tire_preload_scale": 0.5}, FS).e
        == eff.as_dict()
    )


@pytest.mark.parametrize("method", ["tustin", "zoh"])
def test_numpy_port_ideal_equals_the_linear_model(qc, drive, method):
    ref = np.asarray(plant.simulate(plant.discretize(plant.continuous_ss(qc), FS, method), drive))
    np.testing.assert_allclose(
        NumpyRigPlant(qc, RigEffects.ideal(method), FS).simulate(drive), ref, rtol=0, atol=1e-12
    )


def test_block_by_block_equals_one_shot(qc, drive, rig_like_run):
    eff, noise, y, sf = rig_like_run
    u = drive * 3.0
    y1, s1 = simulate_rig(qc, eff, u[:700], FS, noise=noise[:700], return_state=True)
    y2, s2 = simulate_rig(qc, eff, u[700:], FS, noise=noise[700:], state=s1, return_state=True)
    np.testing.assert_array_equal(np.concatenate([y1, y2]), y)
    np.testing.assert_array_equal(np.asarray(s2.x), np.asarray(sf.x))


def test_gradients_match_finite_differences_and_vmap_matches_a_loop(qc, drive):
    u = jnp.asarray(drive[:300])
    base = RigEffects.rig_like(sensor_noise=False)

    def loss(vals):
        eff = base.replace(
            friction_n=vals[0], damper_asymmetry=vals[1], actuator_hz=vals[2], spring_cubic=vals[3]
        )
        return jnp.mean(simulate_rig(qc, eff, u, FS) ** 2)

    v = jnp.array([base.friction_n, base.damper_asymmetry, base.actuator_hz, base.spring_cubic])
    g = np.asarray(jax.grad(loss)(v))
    fd = []
    for i in range(4):
        h = 1e-5 * float(v[i])
        fd.append((float(loss(v.at[i].add(h))) - float(loss(v.at[i].add(-h)))) / (2 * h))
    np.testing.assert_allclose(g, fd, rtol=1e-4)
    assert np.all(np.abs(g) > 0)
    frictions = jnp.array([0.0, 20.0, 44.0])
    batched = jax.vmap(lambda fn: simulate_rig(qc, base.replace(friction_n=fn), u, FS))(frictions)
    for i, fn in enumerate([0.0, 20.0, 44.0]):
        np.testing.assert_allclose(
            batched[i], simulate_rig(qc, base.replace(friction_n=fn), u, FS), rtol=0, atol=1e-12
        )


# ---------------------------------------------------------------- closed loop and selection


@pytest.mark.parametrize("variant", ["fxlms", "modified"])
def test_control_on_ideal_rig_equals_fxlms_control(qc, variant):
    dss = plant.discretize(plant.continuous_ss(qc), FS)
    x = signals.band_limited_noise(
        jax.random.PRNGKey(2), 3000, [{"order": 4, "cutoff_hz": 50.0}], 0.05
    )
    d = plant.simulate(dss, x)
    models = np.asarray(plant.impulse_response(dss, 80)).T
    f = fxlms.filtered_reference(d[:, 1], jnp.asarray(models))
    mu = 0.05 / (48 * jnp.mean(f**2, axis=0))
    a = fxlms.control(d, dss, models, 48, 16, mu, dac_delay=1, variant=variant)
    b = control_on_rig(d, qc, RigEffects.ideal(), models, 48, 16, mu, dac_delay=1, variant=variant)
    np.testing.assert_array_equal(np.asarray(b.error), np.asarray(a.error))
    np.testing.assert_array_equal(np.asarray(b.weights), np.asarray(a.weights))
    assert np.std(np.asarray(a.error)[-500:, 1]) < 0.5 * np.std(
        np.asarray(d)[:, 1]
    )  # it did converge
    with pytest.raises(ValueError, match="variant"):
        control_on_rig(d, qc, RigEffects.ideal(), models, 48, 16, mu, variant="prewhitened")


def test_control_on_rig_takes_fxlms_setup_options(qc):
    """control_on_rig's keywords are fxlms.setup's: n_active, w0 (masked), leakage and power
    normalisation reach the run as they do in fxlms.control (ideal rig: the same numbers)."""
    dss = plant.discretize(plant.continuous_ss(qc), FS)
    x = signals.band_limited_noise(jax.random.PRNGKey(5), 2000, [{"order": 4, "cutoff_hz": 50.0}], 0.05)
    d = plant.simulate(dss, x)
    models = np.asarray(plant.impulse_response(dss, 60)).T
    f = fxlms.filtered_reference(d[:, 1], jnp.asarray(models))
    mu = 0.02 * jnp.mean(d**2, axis=0) / (40 * jnp.mean(f**2, axis=0))  # μ_n = 0.02, power-normalised
    kw = dict(n_active=25, w0=np.full(40, 1e-4), leakage=1e-3, power_normalization={"floor_ratio": 0.5})
    a = fxlms.control(d, dss, models, 40, 16, mu, **kw)
    b = control_on_rig(d, qc, RigEffects.ideal(), models, 40, 16, mu, **kw)
    np.testing.assert_array_equal(np.asarray(b.weights[25:]), 0.0)
    for name in ("weights", "error", "drive", "mu", "mu_normalized", "filtered_reference_power"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=1e-9, atol=1e-10, err_msg=name)  # G, m/s: rounding only
    assert not np.any(np.asarray(a.diverged))
    np.testing.assert_allclose(a.mu_normalized, 0.02, rtol=1e-12)


def test_robust_aggregate_is_worst_case_and_never_picks_a_diverged_config():
    errors = np.array([[1.0, 50.0, 3.0], [5.0, 6.0, 7.0], [2.0, np.nan, 2.0], [0.5, 4.0, 4.5]])
    diverged = np.array([[False] * 3, [False] * 3, [False] * 3, [False, False, True]])
    np.testing.assert_array_equal(robust(errors, diverged), [50.0, 7.0, np.inf, np.inf])
    assert (
        select_robust(errors, diverged) == 1
    )  # best worst case; rows 2 (nan) and 3 (diverged) excluded
    assert int(np.argmin(errors[:, 0])) == 3  # the nominal choice would have been the diverging one
    with pytest.raises(ValueError, match="diverged"):
        select_robust(errors, np.ones_like(diverged))


def test_control_on_rig_like_reports_divergence_instead_of_crashing(qc):
    dss = plant.discretize(plant.continuous_ss(qc), FS)
    x = signals.band_limited_noise(
        jax.random.PRNGKey(2), 1500, [{"order": 4, "cutoff_hz": 50.0}], 0.05
    )
    d = plant.simulate(dss, x)
    models = np.asarray(plant.impulse_response(dss, 80)).T
    f = fxlms.filtered_reference(d[:, 1], jnp.asarray(models))
    mu = 1e-3 / (48 * jnp.mean(f**2, axis=0))
    eff = RigEffects.rig_like()
    ok = control_on_rig(d, qc, eff, models, 48, 16, mu, key=jax.random.PRNGKey(0))
    assert np.all(np.isfinite(np.asarray(ok.error))) and np.max(np.abs(np.asarray(ok.drive))) < 1.0
    bad = control_on_rig(d, qc, eff, models, 48, 16, mu * 1e4, key=jax.random.PRNGKey(0))
    assert np.all(np.asarray(bad.diverged))


def test_calibration_metrics_and_report_formatting():
    from qcar_jax.studies import calibrate

    e = np.column_stack([np.full(100, 0.1), np.full(100, 0.5)])
    d = np.column_stack([np.full(100, 1.0), np.full(100, 1.0)])
    pct, db = calibrate._pct(e, d, 50)
    np.testing.assert_allclose(pct, [10.0, 50.0])
    np.testing.assert_allclose(db, [20.0, 10 * np.log10(4.0)])
    entry = {
        "rms_error_pct": {"sprung": 7.0, "unsprung": 9.0},
        "db_reduction": {"sprung": 20.0, "unsprung": 18.0},
        "diverged": False,
        "mu_normalized": 0.01,
        "variant": "fxlms",
    }
    block = {
        "rms_error_pct": {"sprung": 1.0, "unsprung": 2.0},
        "db_reduction": {"sprung": 40.0, "unsprung": 30.0},
    }
    ctrl = {
        "desired_rms_g": {"sprung": 0.3, "unsprung": 0.4},
        "desired_peak_g": {"sprung": 1.0, "unsprung": 1.5},
        "grid": [entry],
        "best": entry,
        "sim_tuned": entry,
    }
    res = {
        "runtime_s": 1.0,
        "seed": 0,
        "config": {"window": 100, "desired": {"lowpass_hz": [15.0]}},
        "effects": {"rig": {"friction": True}},
        "sim": {"id": block, "control_15hz": ctrl},
        "rig": {
            "id": block,
            "control_15hz": dict(
                ctrl, best=dict(entry, rms_error_pct={"sprung": 21.0, "unsprung": 36.0})
            ),
        },
    }
    text = calibrate.report_markdown(res)
    assert "| control 15 Hz (Table 4) | unsprung | 8.4 | 9.00 | 36.2 | 36.0 | 4.3 | 4.0 |" in text
    assert "| ID (Table 3) | unsprung | 2.3 | 2.00 | 16.9 | 2.0 | 7.3 | 1.0 |" in text
    from qcar_jax.common.io import strict_json

    assert strict_json({"a": [math.inf, 1.0, np.float32(2.0)], "b": np.array([np.nan])}) == {"a": [None, 1.0, 2.0], "b": [None]}
    assert calibrate.plant_variants()["ideal"].is_linear


def test_robust_score_is_goal_aware_and_shared_with_the_sweep():
    """common.robust.score: the worst case by goal (max to minimise, min to maximise), NaN (or the
    given value) for a group with a diverged or non-finite member; the sweep's group value and
    sim.effects.robust are that rule."""
    from qcar_jax.common import robust as cr
    from qcar_jax.sweep import robust as sr

    v = np.array([[3.0, 9.0, 4.0], [2.0, 5.0, np.inf], [1.0, 2.0, 3.0]])
    div = np.array([[False] * 3, [False] * 3, [False, True, False]])
    np.testing.assert_array_equal(cr.score(v, div, reduce=cr.WORST["minimize"], axis=1), [9.0, np.nan, np.nan])
    np.testing.assert_array_equal(cr.score(v, div, reduce=cr.WORST["maximize"], axis=1, ineligible=-np.inf), [3.0, -np.inf, -np.inf])
    np.testing.assert_array_equal(cr.robust(v, div), [9.0, np.inf, np.inf])
    assert robust is cr.robust and select_robust is cr.select_robust  # sim.effects re-exports the one rule
    assert sr.group_value(v[0], div[0], sr.aggregate_fn("robust", "maximize")) == 3.0
    assert sr.group_value(v[0], div[0], sr.aggregate_fn("mean_over_seeds", "minimize")) == pytest.approx(16.0 / 3)
    assert math.isnan(sr.group_value(v[2], div[2], sr.aggregate_fn("robust", "minimize")))
