"""Sweep signals in numpy/scipy float64: plant matrices, shaped noise, plant responses.

Signals are made once per group in float64, independent of the sweep's precision, so a
float32 sweep and a float64 sweep see the same noise realisation (then cast). The plant model,
its discretisation and the noise shaping are the numpy plant's
(:mod:`qcar_jax.common.plant_numpy`, shared with the rig runner); this module adds the sweep's
vocabulary: a validated ``plant`` section, seeded noise streams, fast whole-record responses.
Noise streams: ``numpy.random.default_rng([seed, stream])`` with stream 0 = the ID
excitation, stream 1 = the road velocity behind the desired response, stream 4 = the ID validation
segment (streams 2 and 3: the rig-like plant's sensor noise, sweep/effects_stage.py).
"""

from __future__ import annotations

import numpy as np
import scipy.signal

from qcar_jax import plant
from qcar_jax.common import plant_numpy, road
from qcar_jax.spec.plant import PlantSpec
from qcar_jax.spec.signals import (
    DesiredSpec,
    ExcitationSpec,
    Iso8608Road,
    RecordedDesired,
    RecordedExcitation,
)
from qcar_jax.sweep import recorded

__all__ = ["desired_response", "discrete_matrices", "drifting_rig", "excitation", "full_car_params", "full_car_rig_matrices",
           "plant_params", "reference", "rig_matrices",
           "road_response", "road_velocity", "shaped_noise", "simulate"]

STREAM_EXCITATION = 0
STREAM_DESIRED = 1
STREAM_VALIDATION = 4  # the ID validation segment (2, 3: the rig-like plant's sensor noise)


def plant_params(spec: PlantSpec) -> plant.QuarterCarParams:
    """QuarterCarParams (python floats, SI) of the plant settings: the preset's, overridden by
    the parameters given (``zeta`` → ``c_s = 2 ζ √(k_s m_s)``; :meth:`PlantSpec.physical_parameters`)."""
    return plant.QuarterCarParams(**spec.physical_parameters())


def rig_matrices(spec: PlantSpec, fs: float):
    """The rig's discrete ``(A, B, C, D)`` float64: the linear plant discretised with
    ``spec.method`` behind ``spec.input_delay_samples`` of delay (the rig's one-sample command
    delay by default)."""
    return discrete_matrices(plant_params(spec), fs, spec.method, spec.input_delay_samples)


def full_car_params(spec: PlantSpec) -> plant.FullCarParams:
    """FullCarParams (python floats, SI) of a ``plant.preset: full_car`` section: the preset's,
    overridden by the parameters given (:meth:`PlantSpec.full_car_parameters`)."""
    return plant.FullCarParams(**spec.full_car_parameters())


def full_car_rig_matrices(spec: PlantSpec, fs: float):
    """The full car's discrete rig ``(A, B, C, D)`` float64 (4 pan velocities in, 8 accelerations
    out): the continuous model (:func:`qcar_jax.common.plant_numpy.full_car_ss`) discretised with
    ``spec.method`` behind ``spec.input_delay_samples`` of delay per actuator (as :func:`rig_matrices`)."""
    mats = plant_numpy.discretize(plant_numpy.full_car_ss(spec.full_car_parameters()), fs, spec.method)
    if spec.input_delay_samples:
        d = plant.with_input_delay(plant.StateSpace(*mats, 1.0 / fs), int(spec.input_delay_samples))
        return tuple(np.asarray(x, float) for x in d.matrices)
    return tuple(np.asarray(x, float) for x in mats)


def drifting_rig(spec: PlantSpec, fs: float, constant_too: bool = False):
    """The rig of a ``plant`` section with ``plant.drift`` as a :class:`qcar_jax.sim.drift.DriftingRig`
    (its matrices :func:`discrete_matrices` with ``spec.method`` and ``spec.input_delay_samples``,
    float64), or None for a constant plant (the LTI path, :func:`rig_matrices`) — with
    ``constant_too`` a constant plant's DriftingRig (drift None) instead."""
    if spec.drift is None and not constant_too:
        return None
    from qcar_jax.sim.drift import DriftingRig
    from qcar_jax.spec.drift import check_drift

    drift = None if spec.drift is None else check_drift(dict(spec.drift), "plant.drift")
    return DriftingRig(plant_params(spec), fs, spec.method, drift,
                       input_delay=spec.input_delay_samples,
                       matrices=lambda p: discrete_matrices(p, fs, spec.method, spec.input_delay_samples))


def discrete_matrices(p: plant.QuarterCarParams, fs: float, method: str, input_delay: int = 0):
    """Discretised ``(A, B, C, D)`` float64 (:func:`qcar_jax.common.plant_numpy.discretize`: tustin
    or zoh, equal to ``scipy.signal.cont2discrete``), optionally behind ``input_delay`` samples of
    pure delay (see :func:`qcar_jax.plant.with_input_delay`)."""
    Ad, Bd, Cd, Dd = plant_numpy.discretize(plant_numpy.continuous_ss(p.as_dict()), fs, method)
    if input_delay:
        d = plant.with_input_delay(plant.StateSpace(Ad, Bd, Cd, Dd, 1.0 / fs), int(input_delay))
        return tuple(np.asarray(x, float) for x in d.matrices)
    return Ad, Bd, Cd, Dd


def state_space(mats, fs: float) -> plant.StateSpace:
    A, B, C, D = mats
    return plant.StateSpace(A, B, C, D, 1.0 / fs)


def simulate(mats, u: np.ndarray) -> np.ndarray:
    """Discrete plant response ``(n, 2)`` to ``u (n,)``, zero initial state (float64).

    The state-space recursion is run as two transfer functions (``lfilter``), exact up to
    rounding for this 4-state model.
    """
    A, B, C, D = mats
    u = np.asarray(u, float)
    out = np.empty((u.shape[0], C.shape[0]))
    for i in range(C.shape[0]):
        b, a = scipy.signal.ss2tf(A, B, C[i : i + 1], D[i : i + 1])
        out[:, i] = scipy.signal.lfilter(b[0], a, u)
    return out


def shaped_noise(seed: int, stream: int, n: int, filters, rms: float, fs: float) -> np.ndarray:
    """Gaussian white noise through a Butterworth cascade, scaled to sample RMS ``rms``
    (:func:`qcar_jax.common.plant_numpy.shaped_noise`), from noise stream ``stream`` of ``seed``."""
    return plant_numpy.shaped_noise(n, filters, rms, fs, np.random.default_rng([int(seed), int(stream)]))


def excitation(exc: ExcitationSpec, seed: int, stream: int, n: int, fs: float, where: str) -> np.ndarray:
    """An excitation ``(n,)`` [m/s]: shaped noise (noise stream ``(seed, stream)``), or the first
    ``n`` samples of a recording times its scale (``where`` names the file's key in errors)."""
    if isinstance(exc, RecordedExcitation):
        return recorded.load_excitation(exc.file, exc.column, where)[:n] * exc.scale
    return shaped_noise(seed, stream, n, exc.filter_dicts(), exc.rms, fs)


def desired_response(des: DesiredSpec, plant_spec: PlantSpec, seed: int, n: int, fs: float) -> np.ndarray:
    """A desired response ``(n, 2)`` [G] (float64): the first ``n`` samples of a recording
    (``control.desired.file``) times its scale, or road noise (stream ``STREAM_DESIRED`` of
    ``seed``) through the plant discretised with ``des.plant_method`` (no input delay)."""
    if isinstance(des, RecordedDesired):
        cols = None if des.columns is None else list(des.columns)
        return recorded.load_desired(des.file, cols, "control.desired.file")[:n] * des.scale
    road = shaped_noise(seed, STREAM_DESIRED, n, des.road.filter_dicts(), des.road.rms, fs)
    return simulate(discrete_matrices(plant_params(plant_spec), fs, des.plant_method), road)


def road_velocity(spec: Iso8608Road, fs: float, params: plant.QuarterCarParams | plant.FullCarParams | None = None) -> np.ndarray:
    """The ISO 8608 road as pan velocity [m/s] (:mod:`qcar_jax.common.road`): ``(n,)``, one
    track, for the quarter car (``params`` None or :class:`~qcar_jax.plant.QuarterCarParams`);
    ``(n, 4)`` wheels FL, FR, RL, RR for a :class:`~qcar_jax.plant.FullCarParams` (the rear
    delayed by its wheelbase / speed)."""
    n = spec.n_samples(fs)
    if isinstance(params, plant.FullCarParams):
        return road.wheel_velocities(spec.roughness, spec.speed_m_s, n, fs, params.wheelbase, spec.seed,
                                     spec.left_right_coherence)
    return road.track_velocity(spec.roughness, spec.speed_m_s, n, fs, spec.seed)


def road_response(spec: Iso8608Road, params: plant.QuarterCarParams | plant.FullCarParams, fs: float,
                  method: str = "zoh") -> np.ndarray:
    """The plant's response ``(n, n_outputs)`` [G] to the road (:func:`road_velocity`): the
    continuous model discretised with ``method`` (zoh: as the desired responses today), no
    input delay, zero initial state, float64. The full car's is run as its state recursion
    (:func:`qcar_jax.common.plant_numpy.simulate`): its warp mode (a pole at z = 1 the outputs
    do not see) rules out a transfer-function filter."""
    u = road_velocity(spec, fs, params)
    if isinstance(params, plant.FullCarParams):
        mats = plant_numpy.discretize(plant_numpy.full_car_ss(params.as_dict()), fs, method)
        return plant_numpy.simulate(mats, u)
    return simulate(discrete_matrices(params, fs, method), u)


def reference(desired: np.ndarray, ref) -> np.ndarray:
    """Controller input r ``(n,)`` from ``desired (n, 2)`` (as :func:`qcar_jax.fxlms.reference_signal`)."""
    if ref == "unsprung":
        return desired[:, 1]
    if ref == "sprung":
        return desired[:, 0]
    return desired @ np.asarray(ref, float)
