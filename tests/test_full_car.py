"""The 7-DOF full car (issue #19) against an independent derivation and the quarter car.

The reference model here is built differently from the one under test: absolute coordinates
q = [z, θ, φ, y_FL, y_FR, y_RL, y_RR], assembled element by element (each spring / damper /
anti-roll bar a connectivity vector in q and in the road displacements x), M q'' + C q' + K q =
K_r x, and the FRF taken from that second-order form, H(s) = s · Out (M s² + C s + K)⁻¹ K_r
(velocity input U = s X; accelerations s² Q), in G. The model under test uses deflection
states and first-order matrices (qcar_jax.common.plant_numpy.full_car_matrices).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from qcar_jax import plant
from qcar_jax.common import plant_numpy
from qcar_jax.plant import FullCarParams, G, QuarterCarParams

FREQS = np.geomspace(0.05, 300.0, 400)


# --------------------------------------------------------------------------- the reference
def corner_geometry(p):
    """Corner (x forward, y left) positions from the CG, order FL, FR, RL, RR."""
    return [(p.a, p.track_front / 2), (p.a, -p.track_front / 2), (-p.b, p.track_rear / 2), (-p.b, -p.track_rear / 2)]


def absolute_model(p: FullCarParams):
    """(M, C, K, K_r, Out) of M q'' + C q' + K q = K_r x; accelerations = Out q''."""
    n = 7
    mount = []  # body vertical position at each mount, as a row over q
    for x_i, y_i in corner_geometry(p):
        row = np.zeros(n)
        row[0], row[1], row[2] = 1.0, x_i, y_i
        mount.append(row)
    wheel = [np.eye(n)[3 + i] for i in range(4)]
    road = [np.eye(4)[i] for i in range(4)]
    axle = ["front", "front", "rear", "rear"]
    val = dataclasses.asdict(p)
    K, C, K_r = np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, 4))

    def element(stiff, damp, e, r):
        # extension = e.q - r.x ; force on q = -grad(energy) = -(k e (e.q - r.x))
        nonlocal K, C, K_r
        K += stiff * np.outer(e, e)
        C += damp * np.outer(e, e)
        K_r += stiff * np.outer(e, r)

    for i in range(4):
        element(val[f"k_s_{axle[i]}"], val[f"c_s_{axle[i]}"], mount[i] - wheel[i], np.zeros(4))  # suspension
        element(val[f"k_u_{axle[i]}"], 0.0, wheel[i], road[i])  # tyre
    for ax, (l, r), t in (("front", (0, 1), p.track_front), ("rear", (2, 3), p.track_rear)):
        rel_roll = ((mount[l] - wheel[l]) - (mount[r] - wheel[r])) / t  # axle's relative roll angle
        element(val[f"k_roll_{ax}"], 0.0, rel_roll, np.zeros(4))
    M = np.diag([p.m_s, p.i_pitch, p.i_roll, p.m_u_front, p.m_u_front, p.m_u_rear, p.m_u_rear])
    Out = np.vstack(mount + wheel)
    return M, C, K, K_r, Out


def reference_frf(p: FullCarParams, freqs) -> np.ndarray:
    M, C, K, K_r, Out = absolute_model(p)
    out = []
    for f in freqs:
        s = 2j * np.pi * f
        out.append(s * Out @ np.linalg.solve(M * s**2 + C * s + K, K_r) / G)
    return np.array(out)


@jax.jit
def _frf(p, freqs):
    return plant.frequency_response_matrix(plant.continuous_ss(p), freqs)


def frf(p, freqs=FREQS) -> np.ndarray:
    """The model under test's FRF, jitted: one compile per parameter type and grid (CI time)."""
    return np.asarray(_frf(p, jnp.asarray(freqs, jnp.float64)))


def assert_close(ours, ref, rel=1e-9):
    np.testing.assert_allclose(ours, ref, rtol=rel, atol=rel * np.abs(ref).max())


@pytest.fixture(scope="module")
def car():
    return FullCarParams.full_car()


def point_mass_car(m_front, m_rear, *, a, track_front=1.55, track_rear=1.55, **kw):
    """A body made of a point mass per corner (m_front at each front corner, m_rear at each
    rear one; b from the CG condition m_front a = m_rear b): its mass and inertias."""
    b = m_front * a / m_rear
    m_s = 2 * m_front + 2 * m_rear
    i_pitch = 2 * m_front * a**2 + 2 * m_rear * b**2
    i_roll = 2 * m_front * (track_front / 2) ** 2 + 2 * m_rear * (track_rear / 2) ** 2
    return FullCarParams(m_s=m_s, i_pitch=i_pitch, i_roll=i_roll, a=a, b=b, track_front=track_front,
                         track_rear=track_rear, **kw)


# --------------------------------------------------------------------------- the preset
def test_preset_values_are_the_issues(car):
    assert car.as_dict() == {
        "m_s": 1200.0, "i_pitch": 1800.0, "i_roll": 450.0, "a": 1.2, "b": 1.5,
        "track_front": 1.55, "track_rear": 1.55, "m_u_front": 45.0, "m_u_rear": 40.0,
        "k_s_front": 22000.0, "k_s_rear": 20000.0, "c_s_front": 1800.0, "c_s_rear": 1600.0,
        "k_u_front": 200000.0, "k_u_rear": 200000.0, "k_roll_front": 0.0, "k_roll_rear": 0.0,
    }
    assert car.wheelbase == pytest.approx(2.7)
    assert plant.output_names(car) == ("sprung_fl", "sprung_fr", "sprung_rl", "sprung_rr",
                                       "unsprung_fl", "unsprung_fr", "unsprung_rl", "unsprung_rr")


def test_shapes(car):
    c = plant.continuous_ss(car)
    assert c.A.shape == (15, 15) and c.B.shape == (15, 4) and c.C.shape == (8, 15) and c.D.shape == (8, 4)
    assert frf(car).shape == (len(FREQS), 8, 4)


def test_bad_parameter_is_named():
    with pytest.raises(ValueError, match="k_s_rear must be > 0"):
        FullCarParams.full_car().replace(k_s_rear=-1.0)
    with pytest.raises(ValueError, match="k_roll_front must be >= 0"):
        FullCarParams.full_car().replace(k_roll_front=-5.0)


# --------------------------------------------------------------------------- acceptance
@pytest.mark.parametrize("changes", [
    {},
    {"k_roll_front": 25000.0, "k_roll_rear": 9000.0},
    {"track_rear": 1.60, "k_u_rear": 180000.0, "a": 1.05, "i_roll": 520.0, "k_roll_front": 4000.0},
])
def test_frf_matrix_equals_absolute_coordinate_model(car, changes):
    p = car.replace(**changes)
    assert_close(frf(p), reference_frf(p, FREQS), rel=1e-9)


def test_reference_is_not_trivially_equal(car):
    """The comparison can fail: a 1 % change of one parameter moves the FRF far beyond 1e-9."""
    other = reference_frf(car.replace(c_s_rear=car.c_s_rear * 1.01), FREQS)
    assert np.abs(frf(car) - other).max() > 1e-4 * np.abs(other).max()


def test_front_axle_inputs_reduce_to_front_quarter_cars():
    """A body of point masses per corner (the inertias they imply, front and rear corners
    different), driven axle by axle (both wheels of an axle alike, the other axle at rest or
    moving differently): each corner is the quarter car of its own mass, spring, damper,
    wheel and tyre, to 1e-9."""
    kw = {"m_u_front": 45.0, "m_u_rear": 40.0, "k_s_front": 22000.0, "k_s_rear": 20000.0, "c_s_front": 1800.0,
          "c_s_rear": 1600.0, "k_u_front": 200000.0, "k_u_rear": 190000.0}
    p = point_mass_car(330.0, 270.0, a=1.2, **kw)
    h = frf(p)
    q_front = np.asarray(plant.frequency_response(plant.continuous_ss(QuarterCarParams(
        m_s=330.0, m_u=45.0, k_s=22000.0, k_u=200000.0, c_s=1800.0)), jnp.asarray(FREQS)))
    q_rear = np.asarray(plant.frequency_response(plant.continuous_ss(QuarterCarParams(
        m_s=270.0, m_u=40.0, k_s=20000.0, k_u=190000.0, c_s=1600.0)), jnp.asarray(FREQS)))
    for alpha, beta in ((1.0, 0.0), (0.0, 1.0), (0.7, -1.3)):
        u = np.array([alpha, alpha, beta, beta])
        y = h @ u
        per_corner = np.array([alpha, alpha, beta, beta])
        expect_sprung = np.stack([q_front[:, 0], q_front[:, 0], q_rear[:, 0], q_rear[:, 0]], 1) * per_corner
        expect_unsprung = np.stack([q_front[:, 1], q_front[:, 1], q_rear[:, 1], q_rear[:, 1]], 1) * per_corner
        assert_close(y, np.concatenate([expect_sprung, expect_unsprung], axis=1))


def test_identical_corners_decouple_into_quarter_cars():
    """Four identical corners and a point-mass body: any road that does not warp the car
    (εᵀu = 0) gives every corner exactly the quarter car's response; a pure warp leaves the
    body still and each wheel bouncing between its suspension and tyre (k_s + k_u), to 1e-9."""
    qc = QuarterCarParams(m_s=300.0, m_u=42.0, k_s=21000.0, k_u=200000.0, c_s=1700.0)
    p = point_mass_car(300.0, 300.0, a=1.35, m_u_front=42.0, m_u_rear=42.0, k_s_front=21000.0, k_s_rear=21000.0,
                       c_s_front=1700.0, c_s_rear=1700.0, k_u_front=200000.0, k_u_rear=200000.0)
    h = frf(p)
    hq = np.asarray(plant.frequency_response(plant.continuous_ss(qc), jnp.asarray(FREQS)))
    J = np.array([[1, p.a, p.track_front / 2], [1, p.a, -p.track_front / 2],
                  [1, -p.b, p.track_rear / 2], [1, -p.b, -p.track_rear / 2]])
    for u in J.T:  # heave, pitch, roll patterns: a basis of the warp-free inputs
        assert_close(h @ u, np.concatenate([np.outer(hq[:, 0], u), np.outer(hq[:, 1], u)], axis=1))
    eps = np.array([1 / p.track_front, -1 / p.track_front, -1 / p.track_rear, 1 / p.track_rear])
    s = 2j * np.pi * FREQS
    wheel_on_fixed_body = s * qc.k_u / (qc.m_u * s**2 + qc.c_s * s + qc.k_s + qc.k_u) / G
    expect = np.concatenate([np.zeros((len(FREQS), 4)), np.outer(wheel_on_fixed_body, eps)], axis=1)
    np.testing.assert_allclose(h @ eps, expect, rtol=1e-9, atol=1e-9 * np.abs(expect).max())


# --------------------------------------------------------------------------- model properties
def test_seven_modes_and_the_warp_null_mode(car):
    c = plant.continuous_ss(car)
    ms = plant.modes(c)
    assert len(ms) == 7
    labels = [m["label"] for m in plant.full_car_modes(car)]
    assert labels[:3] == ["body heave", "body pitch", "body roll"]
    assert sorted(labels[3:]) == sorted(f"{ax} wheel hop ({ph})" for ax in ("front", "rear") for ph in ("in phase", "anti-phase"))
    for m, n in zip(ms, plant.full_car_modes(car)):
        assert m["natural_hz"] == pytest.approx(n["natural_hz"], rel=1e-12)
    # body modes near 1.2-1.7 Hz, wheel hop near sqrt((k_s+k_u)/m_u)/2pi = 11-12 Hz
    assert all(1.0 < m["natural_hz"] < 2.0 for m in ms[:3])
    assert all(10.0 < m["natural_hz"] < 12.5 for m in ms[3:])
    # exactly one zero eigenvalue: the road's warp held by the springs, unseen by the outputs
    A, C = np.asarray(c.A), np.asarray(c.C)
    lam, vec = np.linalg.eig(A)
    k = int(np.argmin(np.abs(lam)))
    assert abs(lam[k]) < 1e-9 and np.sort(np.abs(lam))[1] > 1.0
    assert np.abs(C @ vec[:, k]).max() < 1e-10


def test_static_gain_is_zero(car):
    assert np.abs(frf(car, [1e-6])).max() < 1e-4


def test_numpy_twin_equals_jax(car):
    ours = [np.asarray(m) for m in plant.continuous_ss(car).matrices]
    twin = plant_numpy.full_car_ss()
    for a, b in zip(ours, twin):
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-12)
    over = plant_numpy.full_car_ss({"k_roll_rear": 7000.0})
    np.testing.assert_allclose(over[0], np.asarray(plant.continuous_ss(car.replace(k_roll_rear=7000.0)).A), rtol=1e-14)


@pytest.mark.parametrize("method,scipy_method", [("tustin", "bilinear"), ("zoh", "zoh")])
def test_discretize_matches_scipy(car, method, scipy_method):
    c = plant.continuous_ss(car)
    d = plant.discretize(c, 1000.0, method)
    ref = scipy.signal.cont2discrete(tuple(np.asarray(m) for m in c.matrices), 1e-3, method=scipy_method)
    for ours, theirs in zip(d.matrices, ref[:4]):
        np.testing.assert_allclose(np.asarray(ours), theirs, rtol=0, atol=1e-10 * max(1.0, np.abs(theirs).max()))
    twin = plant_numpy.discretize(plant_numpy.full_car_ss(), 1000.0, method)
    for ours, theirs in zip(d.matrices, twin):
        np.testing.assert_allclose(np.asarray(ours), theirs, rtol=0, atol=1e-10 * max(1.0, np.abs(theirs).max()))


def test_discrete_frf_tends_to_continuous_at_low_frequency(car):
    c = plant.continuous_ss(car)
    d = plant.discretize(c, 1000.0, "zoh")
    f = np.array([0.5, 1.3, 5.0])
    hd = np.asarray(plant.frequency_response_matrix(d, jnp.asarray(f)))
    hc = frf(car, f)
    # zoh: H_d(e^{jwT}) = H_c(jw) e^{-jwT/2} (1 + O((wT)^2)) for a smooth H_c
    np.testing.assert_allclose(hd, hc * np.exp(-1j * np.pi * f * 1e-3)[:, None, None], rtol=2e-3, atol=2e-3 * np.abs(hc).max())


def test_input_delay_delays_every_input(car):
    d = plant.discretize(plant.continuous_ss(car), 1000.0, "tustin")
    dd = plant.with_input_delay(d, 3)
    assert dd.A.shape == (15 + 12, 15 + 12) and dd.B.shape == (27, 4) and dd.D.shape == (8, 4)
    f = np.array([0.7, 11.0, 120.0])
    z3 = np.exp(-2j * np.pi * f * 3e-3)[:, None, None]
    np.testing.assert_allclose(np.asarray(plant.frequency_response_matrix(dd, jnp.asarray(f))),
                               np.asarray(plant.frequency_response_matrix(d, jnp.asarray(f))) * z3, rtol=1e-9, atol=1e-12)
    rng = np.random.default_rng(3)
    u = rng.standard_normal((400, 4)) * 0.05
    y, yd = np.asarray(plant.simulate(d, u)), np.asarray(plant.simulate(dd, u))
    np.testing.assert_allclose(yd[3:], y[:-3], rtol=1e-9, atol=1e-12)
    assert np.all(yd[:3] == 0)


def test_simulate_superposes_impulse_responses_and_matches_numpy(car):
    d = plant.discretize(plant.continuous_ss(car), 1000.0, "zoh")
    rng = np.random.default_rng(0)
    u = rng.standard_normal((300, 4)) * 0.05
    y = np.asarray(plant.simulate(d, u))
    h = np.asarray(plant.impulse_response(d, 300))  # (n, 8, 4)
    conv = sum(scipy.signal.lfilter(h[:, i, j], [1.0], u[:, j])[:, None] * np.eye(8)[i] for i in range(8) for j in range(4))
    np.testing.assert_allclose(y, conv, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(plant_numpy.simulate(tuple(np.asarray(m) for m in d.matrices), u), y, rtol=1e-9, atol=1e-13)
    with pytest.raises(ValueError, match=r"u must have shape \(n_samples, 4\)"):
        plant.simulate(d, u[:, 0])


def test_resonances_per_output(car):
    r = plant.resonances(plant.continuous_ss(car))
    assert list(r) == list(plant.FULL_CAR_OUTPUTS)
    assert r["sprung_fl"] == pytest.approx(r["sprung_fr"], rel=1e-9)
    assert all(1.0 < r[f"sprung_{c}"] < 2.0 for c in plant.CORNERS)
    assert all(10.0 < r[f"unsprung_{c}"] < 12.5 for c in plant.CORNERS)


def test_quarter_car_is_unchanged():
    """The generalised functions give the quarter car's old shapes ((n, 2) FRF, 4 + n states)."""
    qc = QuarterCarParams.thesis()
    d = plant.discretize(plant.continuous_ss(qc), 1000.0, "tustin")
    assert plant.frequency_response(d, jnp.asarray([1.0, 10.0])).shape == (2, 2)
    dd = plant.with_input_delay(d, 2)
    assert dd.A.shape == (6, 6) and dd.B.shape == (6, 1)
    np.testing.assert_array_equal(np.asarray(dd.B)[:, 0], [0, 0, 0, 0, 0, 1])
    assert plant.impulse_response(d, 5).shape == (5, 2)
    assert list(plant.resonances(d)) == ["sprung", "unsprung"]


def test_params_are_a_pytree_vmap_jit_and_grad(car):
    """As the quarter car: a batch of parameters vmaps, the model jits, gradients flow (checked
    against a central difference)."""
    import jax

    f = jnp.asarray([1.3, 10.9])

    def gain(k_s_front):
        p = car.replace(k_s_front=k_s_front)
        h = plant.frequency_response_matrix(plant.continuous_ss(p), f)
        return jnp.sum(jnp.abs(h) ** 2)

    g = jax.jit(jax.grad(gain))(22000.0)
    gain_jit = jax.jit(gain)
    fd = (gain_jit(22000.0 + 1.0) - gain_jit(22000.0 - 1.0)) / 2.0
    assert float(g) == pytest.approx(float(fd), rel=1e-6)
    batch = jax.tree_util.tree_map(lambda v: jnp.full((3,), v), car)
    batch = dataclasses.replace(batch, k_roll_front=jnp.array([0.0, 1e4, 3e4]))
    A = jax.vmap(lambda p: plant.continuous_ss(p).A)(batch)
    assert A.shape == (3, 15, 15)
    np.testing.assert_allclose(np.asarray(A[1]), np.asarray(plant.continuous_ss(car.replace(k_roll_front=1e4)).A), rtol=1e-14)


def test_float32_run_on_a_road_does_not_drift(car):
    """The warp state integrates the road's warp (a random walk), yet the outputs never see it:
    a 100 s float32 run on a class-D road agrees with float64 to 1e-4 of the RMS, as well at the
    end as at the start (measured over 600 s on class C: 2e-5 at both ends)."""
    from qcar_jax.common import road

    d = plant.discretize(plant.continuous_ss(car), 1000.0, "tustin")
    u = road.wheel_velocities(1024e-6, 20.0, 100_000, 1000.0, car.wheelbase, seed=0, coherence=0.0)
    y64 = np.asarray(plant.simulate(d, jnp.asarray(u)))
    d32 = plant.StateSpace(*(jnp.asarray(m, jnp.float32) for m in d.matrices), d.dt)
    y32 = np.asarray(plant.simulate(d32, jnp.asarray(u, jnp.float32)))
    assert y32.dtype == np.float32
    scale = y64.std(axis=0)
    for part in (slice(0, 10_000), slice(-10_000, None)):
        err = np.sqrt(np.mean((y32[part] - y64[part]) ** 2, axis=0)) / scale
        assert err.max() < 1e-4
