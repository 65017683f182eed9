"""The quarter-car plant against scipy.signal and analytic results."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from qcar_jax import plant
from qcar_jax.plant import G, QuarterCarParams, StateSpace


@pytest.fixture(scope="module")
def thesis():
    return QuarterCarParams.thesis()


def _np(ss):
    return tuple(np.asarray(m) for m in ss[:4])


def test_thesis_preset_values(thesis):
    # Table 2 read physically: 540 lb sprung, 90 lb unsprung, 1480 lbf/in, k_u = 5 k_s, zeta 0.4
    assert thesis.m_s == pytest.approx(540 * 0.45359237, rel=1e-12)
    assert thesis.m_u == pytest.approx(90 * 0.45359237, rel=1e-12)
    assert thesis.k_s == pytest.approx(1480 * 4.4482216152605 / 0.0254, rel=1e-12)
    assert thesis.k_u == pytest.approx(5 * thesis.k_s, rel=1e-12)
    assert thesis.c_s == pytest.approx(2 * 0.4 * np.sqrt(thesis.k_s * thesis.m_s), rel=1e-12)


def test_continuous_model_matches_newton(thesis):
    """Outputs equal the accelerations of Newton's law for an arbitrary state, in G."""
    c = plant.continuous_ss(thesis)
    x = np.array([0.01, -0.3, 0.002, 0.7])  # [z-y, zdot, y-x_in, ydot]
    zdd = (-thesis.k_s * x[0] - thesis.c_s * (x[1] - x[3])) / thesis.m_s
    ydd = (thesis.k_s * x[0] + thesis.c_s * (x[1] - x[3]) - thesis.k_u * x[2]) / thesis.m_u
    np.testing.assert_allclose(np.asarray(c.C) @ x, [zdd / G, ydd / G], rtol=1e-12)
    # a road velocity u only moves the tire deflection: d(y - x_in)/dt = ydot - u
    np.testing.assert_allclose(np.asarray(c.A) @ x + np.asarray(c.B)[:, 0] * 0.5,
                               [x[1] - x[3], zdd, x[3] - 0.5, ydd], rtol=1e-12)


def test_static_gain_is_zero(thesis):
    """A constant road velocity gives zero steady acceleration (accelerometers see no DC)."""
    h = np.asarray(plant.frequency_response(plant.continuous_ss(thesis), jnp.array([1e-6])))
    assert np.all(np.abs(h) < 1e-4)


@pytest.mark.parametrize("method,scipy_method", [("tustin", "bilinear"), ("zoh", "zoh")])
@pytest.mark.parametrize("fs", [1000.0, 250.0])
def test_discretize_matches_scipy(thesis, method, scipy_method, fs):
    c = plant.continuous_ss(thesis)
    d = plant.discretize(c, fs, method)
    ref = scipy.signal.cont2discrete(_np(c), 1 / fs, method=scipy_method)
    for ours, theirs in zip(_np(d), ref[:4]):
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-10 * max(1.0, np.abs(theirs).max()))
    assert d.dt == pytest.approx(1 / fs)


def test_discretize_jits(thesis):
    f = jax.jit(lambda p: plant.discretize(plant.continuous_ss(p), 1000.0, "zoh").A)
    np.testing.assert_allclose(f(thesis), plant.discretize(plant.continuous_ss(thesis), 1000.0, "zoh").A, rtol=1e-12)


def test_simulate_matches_scipy_dlsim(thesis):
    d = plant.discretize(plant.continuous_ss(thesis), 1000.0, "tustin")
    u = np.random.default_rng(1).standard_normal(2000) * 0.1
    _, y_ref, _ = scipy.signal.dlsim((*_np(d), 1e-3), u)
    np.testing.assert_allclose(np.asarray(plant.simulate(d, u)), y_ref, rtol=1e-9, atol=1e-12)


def test_simulate_block_by_block_equals_one_shot(thesis):
    d = plant.discretize(plant.continuous_ss(thesis), 1000.0, "tustin")
    u = np.random.default_rng(2).standard_normal(1500)
    y1, x1 = plant.simulate(d, u[:700], return_state=True)
    y2 = plant.simulate(d, u[700:], x0=x1)
    np.testing.assert_allclose(np.concatenate([y1, y2]), plant.simulate(d, u), rtol=1e-12, atol=1e-14)


def test_zoh_matches_continuous_lsim_for_held_input(thesis):
    """ZOH is exact for a piecewise-constant input: compare with scipy's continuous lsim."""
    c = plant.continuous_ss(thesis)
    fs, n = 1000.0, 400
    u = np.random.default_rng(3).standard_normal(n)
    t_fine = np.arange(n * 20) / (fs * 20)
    u_fine = np.repeat(u, 20)
    _, y_fine, _ = scipy.signal.lsim(_np(c), u_fine, t_fine, interp=False)
    y = np.asarray(plant.simulate(plant.discretize(c, fs, "zoh"), u))
    np.testing.assert_allclose(y, y_fine[::20], rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("discrete", [False, True])
def test_frequency_response_matches_scipy(thesis, discrete):
    c = plant.continuous_ss(thesis)
    f = np.geomspace(0.5, 400, 300)
    for j in range(2):
        if discrete:
            d = plant.discretize(c, 1000.0, "tustin")
            A, B, C, D = _np(d)
            _, h = scipy.signal.dfreqresp(scipy.signal.dlti(A, B, C[j : j + 1], D[j : j + 1], dt=1e-3), w=2 * np.pi * f / 1000.0)
            ours = plant.frequency_response(d, f)
        else:
            A, B, C, D = _np(c)
            _, h = scipy.signal.freqresp(scipy.signal.lti(A, B, C[j : j + 1], D[j : j + 1]), w=2 * np.pi * f)
            ours = plant.frequency_response(c, f)
        np.testing.assert_allclose(np.asarray(ours)[:, j], h, rtol=1e-9)


def test_impulse_response_matches_scipy(thesis):
    d = plant.discretize(plant.continuous_ss(thesis), 1000.0, "tustin")
    A, B, C, D = _np(d)
    _, (h,) = scipy.signal.dimpulse((A, B, C, D, 1e-3), n=300)
    np.testing.assert_allclose(np.asarray(plant.impulse_response(d, 300)), h, rtol=1e-9, atol=1e-14)


def test_resonances_of_thesis_preset(thesis):
    """Ours: 5.13 Hz sprung, 29.8 Hz unsprung (|H| peaks, continuous). Thesis Fig 5-2 reports
    5.3 / 26 Hz; the rig's FIR model (Fig 6-17) 5.2 / 29 Hz."""
    r = plant.resonances(plant.continuous_ss(thesis))
    assert r["sprung"] == pytest.approx(5.13, abs=0.05)
    assert r["unsprung"] == pytest.approx(29.8, abs=0.2)
    assert abs(r["sprung"] - 5.3) < 0.5 and abs(r["unsprung"] - 26) < 5
    modes = plant.modes(plant.continuous_ss(thesis))
    # cross-check with the eigenvalues of the undamped 2-dof system
    K = np.array([[thesis.k_s, -thesis.k_s], [-thesis.k_s, thesis.k_s + thesis.k_u]])
    M = np.diag([thesis.m_s, thesis.m_u])
    wn = np.sqrt(np.sort(np.linalg.eigvals(np.linalg.solve(M, K)).real)) / (2 * np.pi)
    assert len(modes) == 2
    assert modes[0]["natural_hz"] == pytest.approx(wn[0], rel=0.15)


def test_resonance_of_single_mode_is_analytic():
    """Sprung path with a rigid tire and light damping: peak of acceleration/velocity
    transmissibility tends to sqrt(k_s/m_s)/(2 pi)."""
    p = QuarterCarParams(m_s=100.0, m_u=1.0, k_s=4e4, k_u=1e9, c_s=20.0)
    r = plant.resonances(plant.continuous_ss(p), f_min=1.0, f_max=50.0)
    assert r["sprung"] == pytest.approx(np.sqrt(4e4 / 100) / (2 * np.pi), rel=2e-3)


def test_float32_600s_agrees_with_float64(thesis):
    from qcar_jax import signals

    fs, n = 1000.0, 600_000
    u64 = np.asarray(signals.band_limited_noise(jax.random.PRNGKey(0), n, [{"order": 4, "cutoff_hz": 60}], 0.05, fs))
    d64 = plant.discretize(plant.continuous_ss(thesis), fs, "tustin")
    y64 = np.asarray(plant.simulate(d64, u64))
    d32 = StateSpace(*(jnp.asarray(m, jnp.float32) for m in d64[:4]), d64.dt)
    y32 = np.asarray(plant.simulate(d32, jnp.asarray(u64, jnp.float32)))
    assert y32.dtype == np.float32
    rel = np.sqrt(np.mean((y32 - y64) ** 2, axis=0)) / np.sqrt(np.mean(y64**2, axis=0))
    assert np.all(rel < 1e-4), rel


def test_vmap_over_params_equals_loop(thesis):
    ks = jnp.array([0.8, 1.0, 1.3]) * thesis.k_s
    batch = thesis.replace(k_s=ks, m_s=jnp.full(3, thesis.m_s), m_u=jnp.full(3, thesis.m_u),
                           k_u=jnp.full(3, thesis.k_u), c_s=jnp.full(3, thesis.c_s))
    u = jnp.asarray(np.random.default_rng(4).standard_normal(500))

    def run(p):
        return plant.simulate(plant.discretize(plant.continuous_ss(p), 1000.0, "tustin"), u)

    yb = jax.vmap(run)(batch)
    run_one = jax.jit(run)  # the loop's runs: one compile (eager, every small op compiles)
    for i in range(3):
        np.testing.assert_allclose(yb[i], run_one(thesis.replace(k_s=float(ks[i]))), rtol=1e-10, atol=1e-13)


def test_vmap_over_inputs_equals_loop(thesis):
    d = plant.discretize(plant.continuous_ss(thesis), 1000.0, "tustin")
    U = jnp.asarray(np.random.default_rng(5).standard_normal((4, 300)))
    yb = jax.vmap(lambda u: plant.simulate(d, u))(U)
    for i in range(4):
        np.testing.assert_allclose(yb[i], plant.simulate(d, U[i]), rtol=1e-12, atol=1e-13)


def test_dt_is_static_metadata_not_a_leaf(thesis):
    """dt travels in the tree structure (python-control / equinox style): the leaves are the
    four matrices, jit sees dt as a Python float, a traced dt is refused, and a vmap over a
    batch of plants (stacked matrices, one dt) equals the loop over them."""
    d = plant.discretize(plant.continuous_ss(thesis), 1000.0, "tustin")
    assert isinstance(d.dt, float) and d.dt == 1e-3
    leaves, tree = jax.tree_util.tree_flatten(d)
    assert len(leaves) == 4
    assert jax.tree_util.tree_unflatten(tree, leaves).dt == 1e-3
    seen = []
    jax.jit(lambda ss: seen.append(type(ss.dt)) or ss.A)(d)
    assert seen == [float]
    with pytest.raises(ValueError, match="dt"):
        jax.jit(lambda dt: StateSpace(d.A, d.B, d.C, d.D, dt).A)(1e-3)
    with pytest.raises(ValueError, match="dt"):
        StateSpace(d.A, d.B, d.C, d.D, -1.0)
    # the tuple view the NamedTuple had: unpacking, slicing, _replace
    a, b, c, dd, dt = d
    assert all(x is y for x, y in zip((a, b, c, dd), d.matrices)) and dt == d.dt and len(d) == 5
    assert all(x is y for x, y in zip(d[:4], (d.A, d.B, d.C, d.D)))
    assert d._replace(dt=2e-3).dt == 2e-3 and d._replace(dt=2e-3).A is d.A
    ks = np.array([0.8, 1.3]) * thesis.k_s
    plants = [plant.discretize(plant.continuous_ss(thesis.replace(k_s=float(k))), 1000.0, "tustin") for k in ks]
    batch = jax.tree_util.tree_map(lambda *m: jnp.stack(m), *plants)
    assert batch.dt == 1e-3 and batch.A.shape == (2, 4, 4)
    u = jnp.asarray(np.random.default_rng(7).standard_normal(300))
    yb = jax.vmap(lambda ss: plant.simulate(ss, u))(batch)
    for i, p in enumerate(plants):
        np.testing.assert_allclose(yb[i], plant.simulate(p, u), rtol=1e-12, atol=1e-14)


def test_grad_wrt_k_s_matches_finite_difference(thesis):
    u = jnp.asarray(np.random.default_rng(6).standard_normal(800) * 0.1)

    def stat(k_s):
        p = thesis.replace(k_s=k_s)
        y = plant.simulate(plant.discretize(plant.continuous_ss(p), 1000.0, "tustin"), u)
        return jnp.mean(y[:, 0] ** 2)

    g = jax.jit(jax.grad(stat))(thesis.k_s)
    stat_jit = jax.jit(stat)  # the two difference points: one compile
    h = thesis.k_s * 1e-5
    fd = (stat_jit(thesis.k_s + h) - stat_jit(thesis.k_s - h)) / (2 * h)
    assert g == pytest.approx(float(fd), rel=1e-5)


def test_from_imperial_and_damping_ratio():
    p = QuarterCarParams.from_imperial(100, 20, 100, 500, c_s_lbf_s_per_in=5)
    assert p.c_s == pytest.approx(5 * 4.4482216152605 / 0.0254)
    q = QuarterCarParams.from_damping_ratio(100.0, 10.0, 1e4, 5e4, 0.5)
    assert q.c_s == pytest.approx(2 * 0.5 * np.sqrt(1e4 * 100))


@pytest.mark.parametrize("field", ["m_s", "m_u", "k_s", "k_u"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan")])
def test_non_positive_params_rejected(thesis, field, value):
    with pytest.raises(ValueError, match=field):
        thesis.replace(**{field: value})


def test_bad_inputs_rejected(thesis):
    with pytest.raises(ValueError, match="c_s"):
        thesis.replace(c_s=-1.0)
    c = plant.continuous_ss(thesis)
    with pytest.raises(ValueError, match="fs"):
        plant.discretize(c, 0.0)
    with pytest.raises(ValueError, match="method"):
        plant.discretize(c, 1000.0, "euler")
    d = plant.discretize(c, 1000.0)
    with pytest.raises(ValueError, match="u must be 1-D"):
        plant.simulate(d, np.zeros((10, 2)))
    with pytest.raises(ValueError, match="x0"):
        plant.simulate(d, np.zeros(10), x0=np.zeros(3))
    with pytest.raises(ValueError, match="discrete"):
        plant.simulate(c, np.zeros(10))
    with pytest.raises(ValueError, match="zeta"):
        QuarterCarParams.from_damping_ratio(1.0, 1.0, 1.0, 1.0, -0.1)


@pytest.mark.parametrize("n", [1, 2, 5])
def test_with_input_delay_shifts_the_response(thesis, n):
    """Against scipy: the delayed model's output is the plain model's, n samples later."""
    d = plant.discretize(plant.continuous_ss(thesis), 1000.0, "tustin")
    u = np.random.default_rng(7).standard_normal(400)
    _, y_ref, _ = scipy.signal.dlsim((*_np(d), 1e-3), u)
    y = np.asarray(plant.simulate(plant.with_input_delay(d, n), u))
    np.testing.assert_allclose(y[n:], y_ref[:-n], rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(y[:n], 0.0)
    h = np.asarray(plant.frequency_response(plant.with_input_delay(d, n), [10.0]))
    h0 = np.asarray(plant.frequency_response(d, [10.0]))
    np.testing.assert_allclose(h, h0 * np.exp(-2j * np.pi * 10.0 * n / 1000.0), rtol=1e-9)
    assert plant.with_input_delay(d, 0) is d
    with pytest.raises(ValueError, match="input delay"):
        plant.with_input_delay(d, -1)
