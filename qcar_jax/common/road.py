"""ISO 8608 random road as the rig's pan velocities (no JAX): one track for the quarter car,
four wheels (two tracks, the rear axle on the front's track later) for the full car.

ISO 8608 fits a road's vertical displacement PSD over spatial frequency n [cycles/m] as

    G_d(n) = G_d(n0) · (n / n0)^-2,    n0 = 0.1 cycles/m,

``G_d(n0)`` [m³] the roughness (a class A..H: :data:`ISO8608_CLASSES`). Driven at speed v
[m/s], temporal frequency f = v n and the displacement PSD in time is G_d(f / v) / v [m²/Hz];
the road's vertical **velocity** (what the rig's pans play, [m/s]) has PSD
(2πf)² G_d(f/v) / v = (2π n0)² G_d(n0) v — flat: white noise (:func:`velocity_psd`). So a
track is Gaussian white noise of variance ``velocity_psd · fs / 2`` (a one-sided PSD over
0..fs/2); the model holds over the whole band up to fs/2 (the standard's fit range,
0.011–2.83 cycles/m, is not imposed).

Left and right tracks share a part of their noise: right = ρ·left + √(1 − ρ²)·independent,
ρ = √coherence, so their magnitude-squared coherence (as ``scipy.signal.coherence`` estimates
it) is ``coherence`` at every frequency. The rear wheels run on the front's track delayed by
τ = wheelbase / speed (a band-limited, fractional-sample delay: the track is extended by the
road before the start, then delayed by a phase shift in the frequency domain; an integer
number of samples is an exact shift).

Noise streams: ``numpy.random.default_rng([seed, s])``, s = 0 the left track, 1 the right
track's own part, 2 and 3 the same for the road before the start (what the rear wheels see
first, drawn from the start backwards). The left track over the record is therefore the same
for every speed-independent setting: the quarter car's one track (:func:`track_velocity`) is
the full car's front-left wheel.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft

__all__ = ["ISO8608_CLASSES", "N0", "displacement_psd", "full_car_road_response", "track_velocity", "velocity_psd",
           "wheel_velocities"]

N0 = 0.1  # reference spatial frequency [cycles/m]

ISO8608_CLASSES = {c: 16e-6 * 4.0**i for i, c in enumerate("ABCDEFGH")}
"""G_d(n0) [m³] of the ISO 8608 road classes: the geometric mean of each class' range
(class A 16e-6, B 64e-6, C 256e-6, ... H 262144e-6; each class ×4, its limits ×2 and ÷2)."""

STREAM_LEFT, STREAM_RIGHT, STREAM_LEAD_LEFT, STREAM_LEAD_RIGHT = 0, 1, 2, 3


def displacement_psd(n, roughness_m3: float) -> np.ndarray:
    """ISO 8608 displacement PSD G_d(n) [m³] at spatial frequencies ``n`` [cycles/m]."""
    return roughness_m3 * (np.asarray(n, float) / N0) ** -2.0


def velocity_psd(roughness_m3: float, speed_m_s: float) -> float:
    """One-sided PSD [(m/s)²/Hz] of the road's vertical velocity at ``speed_m_s``: the constant
    (2π n0)² G_d(n0) v (see the module doc)."""
    return (2.0 * math.pi * N0) ** 2 * roughness_m3 * speed_m_s


def _check(roughness_m3, speed_m_s, n_samples, fs, coherence):
    for name, v in (("roughness_m3", roughness_m3), ("speed_m_s", speed_m_s), ("fs", fs)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be > 0, got {v!r}")
    if int(n_samples) != n_samples or n_samples < 1:
        raise ValueError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    if not 0.0 <= coherence <= 1.0:
        raise ValueError(f"left_right_coherence must be in [0, 1], got {coherence!r}")


def _white(seed: int, stream: int, n: int) -> np.ndarray:
    return np.random.default_rng([int(seed), int(stream)]).standard_normal(int(n))


def _tracks(roughness_m3, speed_m_s, n_samples, fs, seed, coherence, n_lead):
    """Left and right track velocities ``(n_lead + n_samples,)`` each [m/s]: the road before
    the start (``n_lead`` samples), then the record."""
    sigma = math.sqrt(velocity_psd(roughness_m3, speed_m_s) * fs / 2.0)
    left = np.concatenate([_white(seed, STREAM_LEAD_LEFT, n_lead)[::-1], _white(seed, STREAM_LEFT, n_samples)])
    own = np.concatenate([_white(seed, STREAM_LEAD_RIGHT, n_lead)[::-1], _white(seed, STREAM_RIGHT, n_samples)])
    rho = math.sqrt(coherence)
    right = rho * left + math.sqrt(max(0.0, 1.0 - coherence)) * own
    return sigma * left, sigma * right


def _delayed(x: np.ndarray, delay_samples: float) -> np.ndarray:
    """``x`` (odd length: every bin below Nyquist) delayed by ``delay_samples`` (band-limited,
    periodic: a linear phase in the frequency domain)."""
    n = x.shape[0]
    k = np.arange(n // 2 + 1)
    return scipy.fft.irfft(scipy.fft.rfft(x) * np.exp(-2j * np.pi * k * delay_samples / n), n)


def track_velocity(roughness_m3: float, speed_m_s: float, n_samples: int, fs: float, seed: int = 0) -> np.ndarray:
    """One track's vertical velocity ``(n_samples,)`` [m/s]: the quarter car's road (the same
    samples as :func:`wheel_velocities`' front-left wheel for this seed)."""
    _check(roughness_m3, speed_m_s, n_samples, fs, 0.0)
    left, _ = _tracks(roughness_m3, speed_m_s, int(n_samples), fs, seed, 0.0, 0)
    return left


def wheel_velocities(roughness_m3: float, speed_m_s: float, n_samples: int, fs: float, wheelbase_m: float,
                     seed: int = 0, coherence: float = 0.0) -> np.ndarray:
    """The four wheels' pan velocities ``(n_samples, 4)`` [m/s], columns FL, FR, RL, RR: the left
    and right tracks (magnitude-squared coherence ``coherence``), the rear wheels on them
    ``wheelbase_m / speed_m_s`` later."""
    _check(roughness_m3, speed_m_s, n_samples, fs, coherence)
    if not (math.isfinite(wheelbase_m) and wheelbase_m >= 0):
        raise ValueError(f"wheelbase_m must be >= 0, got {wheelbase_m!r}")
    n = int(n_samples)
    delay = wheelbase_m / speed_m_s * fs  # [samples]
    total = scipy.fft.next_fast_len(n + math.ceil(delay) + 1, real=True)
    while total % 2 == 0:  # odd: no Nyquist bin, so the fractional delay is exact in every bin
        total = scipy.fft.next_fast_len(total + 1, real=True)
    n_lead = total - n
    left, right = _tracks(roughness_m3, speed_m_s, n, fs, seed, coherence, n_lead)
    rear_left, rear_right = _delayed(left, delay), _delayed(right, delay)
    return np.stack([left[n_lead:], right[n_lead:], rear_left[n_lead:], rear_right[n_lead:]], axis=1)


def full_car_road_response(duration_s: float, fs: float, seed: int = 0, iso8608_class: str = "C", speed_m_s: float = 20.0,
                           coherence: float = 0.0) -> np.ndarray:
    """The ``full_car`` preset's response ``(n, 8)`` [G] (:data:`qcar_jax.common.plant_numpy.FULL_CAR_OUTPUTS`) to
    an ISO 8608 road (:func:`wheel_velocities`; zoh, zero initial state): the multi-channel rig's
    synthetic desired signal (``qcar rig --backend sim`` with a full-car settings file)."""
    from qcar_jax.common import plant_numpy

    p = plant_numpy.full_car_params()
    n = int(round(duration_s * fs))
    u = wheel_velocities(ISO8608_CLASSES[iso8608_class], speed_m_s, n, fs, p["a"] + p["b"], seed=seed, coherence=coherence)
    return plant_numpy.simulate(plant_numpy.discretize(plant_numpy.full_car_ss(), fs, "zoh"), u)
