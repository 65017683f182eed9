"""Identification excitation for a rig of several actuators (numpy, no JAX; the rig runner can use it).

Two ways of exciting an N-actuator rig (the full car: N = 4 wheel pans, FL, FR, RL, RR):

* **simultaneous** (:func:`simultaneous_noise`): every actuator plays its own shaped noise at
  once, the N streams mutually uncorrelated (independent noise streams, the same shaping and
  RMS as the quarter car's :class:`qcar_jax.spec.signals.ShapedNoise`). A multi-input LMS
  (:mod:`qcar_jax.lms_multi`) separates the paths because the inputs are uncorrelated; every
  path is excited for the whole record.
* **sequential** (:func:`sequential_noise`): one actuator at a time, the record split into N
  equal consecutive segments, actuator i playing in segment i and the others at 0, with
  ``gap_samples`` of silence between segments. Each path sees 1/N of the record, but each
  output's error then comes from one input only, so a weak path (the full car's unsprung
  cross paths are ~1/170 of the direct one) is not buried under the strong paths' residual.
  The gap should be at least the model length (n_taps): while input i's tap line still holds
  its last samples, its weights keep adapting, and an error made of input i+1's not yet
  learned contribution would then corrupt them.

Units: the excitation is a pan (road) velocity [m/s]; ``rms`` is each actuator's sample RMS
over its playing time. Noise streams: ``numpy.random.default_rng([seed, stream, i])`` for
actuator i (``stream`` lets a caller keep the identification, validation, … records apart,
as :mod:`qcar_jax.sweep.signals_np` does with its stream numbers); one actuator's noise does
not depend on how many actuators there are.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from qcar_jax.common.plant_numpy import shaped_noise

__all__ = ["MODES", "excitation", "segments", "sequential_noise", "simultaneous_noise"]

MODES = ("simultaneous", "sequential")


def _check(n_samples, n_inputs, rms, fs):
    if isinstance(n_samples, bool) or int(n_samples) != n_samples or int(n_samples) < 1:
        raise ValueError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    if isinstance(n_inputs, bool) or int(n_inputs) != n_inputs or int(n_inputs) < 1:
        raise ValueError(f"n_inputs must be an integer >= 1, got {n_inputs!r}")
    if not (np.isfinite(rms) and rms > 0):
        raise ValueError(f"rms must be a finite number > 0 (m/s), got {rms!r}")
    if not (np.isfinite(fs) and fs > 0):
        raise ValueError(f"fs must be a finite number > 0 (Hz), got {fs!r}")


def _stream(seed: int, stream: int, i: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(stream), int(i)])


def simultaneous_noise(n_samples: int, n_inputs: int, filters: Sequence[Mapping], rms: float, fs: float,
                       seed: int = 0, stream: int = 0) -> np.ndarray:
    """``(n_samples, n_inputs)`` pan velocities [m/s]: column i is Gaussian white noise of its own
    stream through the Butterworth cascade ``filters`` (``{order, cutoff_hz[, btype]}``; empty:
    white), scaled to sample RMS ``rms`` [m/s]. The columns are mutually uncorrelated."""
    _check(n_samples, n_inputs, rms, fs)
    return np.stack([shaped_noise(int(n_samples), list(filters), float(rms), float(fs), _stream(seed, stream, i))
                     for i in range(int(n_inputs))], axis=1)


def segments(n_samples: int, n_inputs: int, gap_samples: int = 0) -> list[tuple[int, int]]:
    """The sequential excitation's ``[(start, stop), ...]`` sample ranges, one per input:
    ``n_seg = (n_samples − (n_inputs − 1)·gap_samples) // n_inputs`` samples each, input i from
    ``i·(n_seg + gap_samples)``; the last segment also takes the remainder."""
    n, m, g = int(n_samples), int(n_inputs), int(gap_samples)
    if g < 0:
        raise ValueError(f"gap_samples must be an integer >= 0, got {gap_samples!r}")
    seg = (n - (m - 1) * g) // m
    if seg < 1:
        raise ValueError(f"n_samples ({n}) is too short for {m} sequential segments with {g}-sample gaps")
    out = [(i * (seg + g), i * (seg + g) + seg) for i in range(m)]
    out[-1] = (out[-1][0], n)
    return out


def sequential_noise(n_samples: int, n_inputs: int, filters: Sequence[Mapping], rms: float, fs: float,
                     seed: int = 0, stream: int = 0, gap_samples: int = 0) -> np.ndarray:
    """``(n_samples, n_inputs)`` [m/s], one actuator at a time: over segment i
    (:func:`segments`) column i holds actuator i's shaped noise (its own stream, sample RMS
    ``rms`` over the segment), every other column 0; all columns 0 in the gaps."""
    _check(n_samples, n_inputs, rms, fs)
    out = np.zeros((int(n_samples), int(n_inputs)))
    for i, (lo, hi) in enumerate(segments(n_samples, n_inputs, gap_samples)):
        out[lo:hi, i] = shaped_noise(hi - lo, list(filters), float(rms), float(fs), _stream(seed, stream, i))
    return out


def excitation(mode: str, n_samples: int, n_inputs: int, filters: Sequence[Mapping], rms: float, fs: float,
               seed: int = 0, stream: int = 0, gap_samples: int = 0) -> np.ndarray:
    """:func:`simultaneous_noise` or :func:`sequential_noise` by ``mode`` (one of :data:`MODES`;
    ``gap_samples`` is the sequential one's)."""
    if mode == "simultaneous":
        return simultaneous_noise(n_samples, n_inputs, filters, rms, fs, seed, stream)
    if mode == "sequential":
        return sequential_noise(n_samples, n_inputs, filters, rms, fs, seed, stream, gap_samples)
    raise ValueError(f"mode must be one of {list(MODES)}, got {mode!r}")
