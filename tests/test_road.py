"""ISO 8608 road input (issue #19 item 2): PSD, class values, left/right coherence, rear delay,
the typed settings and the plant's response to the road."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from qcar_jax import plant
from qcar_jax.common import road
from qcar_jax.spec.schema import SpecError
from qcar_jax.spec.signals import Iso8608Road, parse_road
from qcar_jax.sweep import signals_np

FS = 1000.0
WHEELBASE = 2.7

# ISO 8608:2016 Table 1 (w = 2), G_d(n0) at n0 = 0.1 cycles/m in 1e-6 m^3: lower limit, geometric mean, upper limit
ISO_TABLE = {"A": (None, 16, 32), "B": (32, 64, 128), "C": (128, 256, 512), "D": (512, 1024, 2048),
             "E": (2048, 4096, 8192), "F": (8192, 16384, 32768), "G": (32768, 65536, 131072), "H": (131072, 262144, None)}


def test_class_values_are_the_standards_geometric_means():
    assert list(road.ISO8608_CLASSES) == list(ISO_TABLE)
    for c, (lo, mean, hi) in ISO_TABLE.items():
        assert road.ISO8608_CLASSES[c] == pytest.approx(mean * 1e-6, rel=1e-12)
        if lo is not None and hi is not None:
            assert np.sqrt(lo * hi) == pytest.approx(mean)
    assert road.N0 == 0.1
    assert road.displacement_psd(0.2, 256e-6) == pytest.approx(64e-6)  # (n/n0)^-2
    assert road.displacement_psd([0.05, 1.0], 16e-6) == pytest.approx([64e-6, 0.16e-6])


@pytest.mark.parametrize("cls,speed", [("C", 20.0), ("A", 8.0), ("E", 33.0)])
def test_psd_matches_iso8608(cls, speed):
    """Welch over 8 seeds × 100 s, nperseg 2048 (≈ 780 averages: ≈ 4 % per bin): the road's
    displacement PSD read back from every wheel's velocity, G_d(n) = P_vel(f) v / (2π f)² at
    n = f / v, is the standard's G_d(n0)(n/n0)^-2 within 20 % in every bin of 0.5..400 Hz and
    within 2 % on average."""
    g0 = road.ISO8608_CLASSES[cls]
    psds = []
    for seed in range(8):
        u = road.wheel_velocities(g0, speed, 100_000, FS, WHEELBASE, seed=seed, coherence=0.3)
        f, p = scipy.signal.welch(u, fs=FS, nperseg=2048, axis=0)
        psds.append(p)
    p = np.mean(psds, axis=0)  # (n_freqs, 4)
    band = (f >= 0.5) & (f <= 400.0)
    n = f[band] / speed
    g_d = p[band] * speed / (2 * np.pi * f[band, None]) ** 2
    ratio = g_d / road.displacement_psd(n, g0)[:, None]
    assert np.abs(ratio - 1).max() < 0.2
    np.testing.assert_allclose(ratio.mean(axis=0), 1.0, atol=0.02)
    # the flat velocity PSD it implies, and the variance of white noise with it over 0..fs/2
    assert road.velocity_psd(g0, speed) == pytest.approx((2 * np.pi * 0.1) ** 2 * g0 * speed)
    np.testing.assert_allclose(np.var(u, axis=0), road.velocity_psd(g0, speed) * FS / 2, rtol=0.03)


def test_psd_test_can_fail():
    """Twice the roughness is far outside the tolerance above (the check is not vacuous)."""
    u = road.track_velocity(2 * 256e-6, 20.0, 100_000, FS, seed=0)
    f, p = scipy.signal.welch(u, fs=FS, nperseg=2048)
    band = (f >= 0.5) & (f <= 400.0)
    ratio = p[band] * 20.0 / (2 * np.pi * f[band]) ** 2 / road.displacement_psd(f[band] / 20.0, 256e-6)
    assert ratio.mean() > 1.9


@pytest.mark.parametrize("coherence", [0.0, 0.3, 0.8])
def test_left_right_coherence(coherence):
    """scipy.signal.coherence of the left and right tracks (front and rear axles) over
    0.5..400 Hz, 200 s, nperseg 1024 (≈ 390 segments: estimator bias (1 − γ²)²/K < 0.003)
    is the setting within 0.02 on average, 0.15 in every bin."""
    u = road.wheel_velocities(256e-6, 20.0, 200_000, FS, WHEELBASE, seed=4, coherence=coherence)
    for left, right in ((0, 1), (2, 3)):
        f, c = scipy.signal.coherence(u[:, left], u[:, right], fs=FS, nperseg=1024)
        band = (f >= 0.5) & (f <= 400.0)
        assert c[band].mean() == pytest.approx(coherence, abs=0.02)
        assert np.abs(c[band] - coherence).max() < 0.15


def test_full_coherence_is_one_track():
    u = road.wheel_velocities(256e-6, 20.0, 5000, FS, WHEELBASE, seed=1, coherence=1.0)
    np.testing.assert_allclose(u[:, 1], u[:, 0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(u[:, 3], u[:, 2], rtol=0, atol=1e-12)


def test_rear_is_front_delayed_by_wheelbase_over_speed_integer():
    """2.7 m at 27 m/s = 100 samples: the rear wheels play the front's samples 100 later
    (exactly, to rounding), and the cross-correlation peaks at lag 100."""
    u = road.wheel_velocities(256e-6, 27.0, 20_000, FS, WHEELBASE, seed=2, coherence=0.5)
    np.testing.assert_allclose(u[100:, 2], u[:-100, 0], rtol=0, atol=1e-12 * np.abs(u).max())
    np.testing.assert_allclose(u[100:, 3], u[:-100, 1], rtol=0, atol=1e-12 * np.abs(u).max())
    for front, rear in ((0, 2), (1, 3)):
        xc = scipy.signal.correlate(u[:, rear], u[:, front], mode="full")
        lags = scipy.signal.correlation_lags(len(u), len(u), mode="full")
        assert lags[np.argmax(xc)] == 100


def test_rear_fractional_delay():
    """2.7 m at 23 m/s = 117.391 samples: the cross-correlation peaks at lag 117 and, refined
    by a parabola through it, within 0.15 sample of 117.391; the cross-spectrum's phase slope
    gives the delay within 0.01 sample."""
    speed = 23.0
    delay = WHEELBASE / speed * FS
    u = road.wheel_velocities(256e-6, speed, 100_000, FS, WHEELBASE, seed=3, coherence=0.0)
    xc = scipy.signal.correlate(u[:, 2], u[:, 0], mode="full")
    lags = scipy.signal.correlation_lags(len(u), len(u), mode="full")
    i = int(np.argmax(xc))
    assert lags[i] == round(delay)
    y0, y1, y2 = xc[i - 1], xc[i], xc[i + 1]
    refined = lags[i] + 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)
    assert refined == pytest.approx(delay, abs=0.15)
    f, pxy = scipy.signal.csd(u[:, 0], u[:, 2], fs=FS, nperseg=4096)
    band = (f > 1.0) & (f < 300.0)
    phase = np.unwrap(np.angle(pxy[band]))
    slope = np.polyfit(2 * np.pi * f[band], phase, 1)[0]  # x2 = x1 delayed: phase = -w tau
    assert -slope * FS == pytest.approx(delay, abs=0.01)


def test_rear_is_delayed_not_independent():
    """With independent left/right tracks, the rear-left still correlates only with the front-left."""
    u = road.wheel_velocities(256e-6, 27.0, 20_000, FS, WHEELBASE, seed=5, coherence=0.0)
    r = np.corrcoef(u[100:, 2], u[:-100, 1])[0, 1]
    assert abs(r) < 0.05


def test_quarter_car_track_is_the_front_left_wheel():
    one = road.track_velocity(1024e-6, 15.0, 3000, FS, seed=7)
    four = road.wheel_velocities(1024e-6, 15.0, 3000, FS, WHEELBASE, seed=7, coherence=0.4)
    np.testing.assert_array_equal(one, four[:, 0])
    assert one.shape == (3000,) and four.shape == (3000, 4)
    # seeds give different roads
    assert not np.allclose(one, road.track_velocity(1024e-6, 15.0, 3000, FS, seed=8))


def test_generator_rejects_bad_arguments():
    with pytest.raises(ValueError, match="speed_m_s must be > 0"):
        road.track_velocity(1e-6, 0.0, 10, FS)
    with pytest.raises(ValueError, match=r"left_right_coherence must be in \[0, 1\]"):
        road.wheel_velocities(1e-6, 10.0, 10, FS, WHEELBASE, coherence=1.2)


# --------------------------------------------------------------------------- settings
def test_parse_road_defaults_and_class():
    r = parse_road({"iso8608_class": "C", "speed_m_s": 20, "duration_s": 600}, fs=FS)
    assert r == Iso8608Road(speed_m_s=20.0, duration_s=600.0, iso8608_class="C", seed=0, left_right_coherence=0.0)
    assert r.roughness == pytest.approx(256e-6)
    assert r.n_samples(FS) == 600_000
    r2 = parse_road({"roughness_m3": 1e-4, "speed_m_s": 10, "duration_s": 1, "seed": 3, "left_right_coherence": 0.5})
    assert r2.roughness == 1e-4 and r2.seed == 3
    assert parse_road(r2.to_dict()) == r2


@pytest.mark.parametrize("cfg,key,msg", [
    ({"iso8608_class": "Z", "speed_m_s": 20, "duration_s": 1}, "desired.road.iso8608_class", "must be one of"),
    ({"speed_m_s": 20, "duration_s": 1}, "desired.road", "exactly one of iso8608_class"),
    ({"iso8608_class": "C", "roughness_m3": 1e-6, "speed_m_s": 20, "duration_s": 1}, "desired.road", "got both"),
    ({"iso8608_class": "C", "duration_s": 1}, "desired.road.speed_m_s", "missing"),
    ({"iso8608_class": "C", "speed_m_s": -1, "duration_s": 1}, "desired.road.speed_m_s", "> 0"),
    ({"iso8608_class": "C", "speed_m_s": 20, "duration_s": 1, "left_right_coherence": 1.5},
     "desired.road.left_right_coherence", "<= 1"),
    ({"iso8608_class": "C", "speed_m_s": 20, "duration_s": 1, "coherence": 0.5}, "desired.road.coherence", "unknown key"),
    ({"iso8608_class": "C", "speed_m_s": 20, "duration_s": 1e9}, "desired.road.duration_s", "allowed per run"),
    ({"iso8608_class": "C", "speed_m_s": 20, "duration_s": 1e-5}, "desired.road.duration_s", "at least one sample"),
])
def test_parse_road_errors_name_the_key(cfg, key, msg):
    with pytest.raises(SpecError) as e:
        parse_road(cfg, fs=FS, where="desired.road")
    assert e.value.path == key and msg in str(e.value) and "\n" not in str(e.value)


# --------------------------------------------------------------------------- the plant on the road
@jax.jit
def _zoh_response(params, u):
    """The ZOH plant's response, compiled once per parameter type (eager, every small op compiles)."""
    return plant.simulate(plant.discretize(plant.continuous_ss(params), FS, "zoh"), u)


def test_road_response_is_the_zoh_plants_response():
    spec = parse_road({"iso8608_class": "D", "speed_m_s": 20, "duration_s": 2, "seed": 1, "left_right_coherence": 0.6})
    car = plant.FullCarParams.full_car()
    u = signals_np.road_velocity(spec, FS, car)
    assert u.shape == (2000, 4)
    np.testing.assert_array_equal(u, road.wheel_velocities(spec.roughness, 20.0, 2000, FS, car.wheelbase, 1, 0.6))
    y = signals_np.road_response(spec, car, FS)
    ref = np.asarray(_zoh_response(car, jnp.asarray(u)))
    np.testing.assert_allclose(y, ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
    qc = plant.QuarterCarParams.thesis()
    uq = signals_np.road_velocity(spec, FS)
    np.testing.assert_array_equal(uq, u[:, 0])
    yq = signals_np.road_response(spec, qc, FS)
    refq = np.asarray(_zoh_response(qc, jnp.asarray(uq)))
    np.testing.assert_allclose(yq, refq, rtol=1e-7, atol=1e-9 * np.abs(refq).max())
