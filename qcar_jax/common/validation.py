"""Model quality as a lab measures it: the identified FIR models held fixed, on fresh data.

Identification reports a *running* a-priori error while the weights adapt; a large step
drives it down by tracking the signal, not by learning the plant. What the control stage
needs is the quality of the **final** model, so every identification here is judged by

* ``validation_rms_error_pct`` — the final weights held fixed and run on a **validation
  segment** of fresh excitation (a new noise realisation with the same shaping): RMS of
  (measured − model output) over the segment, in % of the measured response's RMS;
* ``misalignment_db`` (simulation only) — ``10·log10(‖w − h‖² / ‖h‖²)`` against the plant's
  true impulse response ``h`` truncated to the filter length.

numpy/scipy only (no JAX), so the sweep, the studies and the numpy rig runner share one
definition. Weights follow the rest of the package: ``(paths, n_taps)`` newest tap first,
path order [sprung, unsprung].

A rig of several actuators (issue #19, the full car: weights ``(n_outputs, n_inputs, n_taps)``,
:mod:`qcar_jax.lms_multi`) is judged the same way on a validation record ``u (n, n_inputs)``:

* per output o, :func:`mimo_validation_rms_error_pct`: ``100 · RMS(y_o − Σ_i ĥ_oi ∗ u_i) /
  RMS(y_o)`` — the quarter car's number, columns ``rms_error_pct_<output>``;
* per path (o, i), :func:`path_validation_rms_error_pct`: ``100 · RMS(c_oi − ĥ_oi ∗ u_i) /
  RMS(c_oi)`` with ``c_oi = h_oi ∗ u_i`` the path's **contribution** — output o's response to
  input i's validation signal played alone, from rest (what a rig measures when the
  validation record is played one actuator at a time; in simulation, the plant run with the
  other inputs at 0, so ``c_oi`` has the true, untruncated impulse response). Columns
  ``rms_error_pct_<output>_from_<input>`` (:func:`path_metric_names`), e.g.
  ``rms_error_pct_sprung_fl_from_rr``: the model of the path from the rear-right actuator to
  the body acceleration at the front-left mount. Each path is judged against its own size, so
  a weak cross path is held to the same 1 % as a direct one.
"""

from __future__ import annotations

import numpy as np
import scipy.fft
import scipy.signal

__all__ = [
    "DEFAULT_VALIDATION_S",
    "fir_output",
    "mimo_validation_rms_error_pct",
    "path_metric_names",
    "path_outputs",
    "path_validation_rms_error_pct",
    "validation_rms_error_pct",
    "misalignment_db",
    "impulse_response",
    "phase_randomized",
]

DEFAULT_VALIDATION_S = 10.0  # s of fresh excitation after identification (charged as rig time)


def _as_weights(weights) -> np.ndarray:
    w = np.asarray(weights, float)
    if w.ndim < 1 or w.shape[-1] < 1:
        raise ValueError(f"weights must have shape (..., n_taps) with n_taps >= 1, got {w.shape}")
    return w


def fir_output(weights, x) -> np.ndarray:
    """Output of FIR filters ``weights (..., L)`` on ``x (n,)`` from rest: ``(..., n)``.

    ``y[k] = Σ_j w[j] x[k − j]`` (zeros before the start), i.e. ``scipy.signal.lfilter(w, 1, x)``
    for every filter, computed by one FFT of ``x`` and one per filter (float64).
    """
    w = _as_weights(weights)
    x = np.asarray(x, float)
    if x.ndim != 1 or x.shape[0] < 1:
        raise ValueError(f"x must be 1-D with at least one sample, got shape {x.shape}")
    n, L = x.shape[0], w.shape[-1]
    nfft = scipy.fft.next_fast_len(n + L - 1, real=True)
    X = scipy.fft.rfft(x, nfft)
    lead = w.shape[:-1]
    flat = w.reshape(-1, L)
    out = np.empty((flat.shape[0], n))
    step = max(1, int(2**27 // (16 * nfft)))  # bound the complex work array (~128 MiB)
    for i in range(0, flat.shape[0], step):
        W = scipy.fft.rfft(flat[i : i + step], nfft, axis=-1)
        out[i : i + step] = scipy.fft.irfft(W * X, nfft, axis=-1)[:, :n]
    return out.reshape(lead + (n,))


def validation_rms_error_pct(weights, x, measured) -> np.ndarray:
    """RMS error % of fixed models on a validation segment.

    Args:
      weights: ``(..., P, L)`` final model weights (held fixed), P paths.
      x: ``(n,)`` the validation excitation (the model input, e.g. pan velocity in m/s).
      measured: ``(n, P)`` the measured responses over the same segment (e.g. accelerations
        in G), the plant started from rest at the segment's start like the models.

    Returns ``(..., P)``: ``100 · RMS(measured − model output) / RMS(measured)`` per path (NaN
    where a model is non-finite, inf where the measured response is identically zero).
    """
    w = _as_weights(weights)
    m = np.asarray(measured, float)
    x = np.asarray(x, float)
    if m.ndim != 2 or m.shape[0] != x.shape[0] or m.shape[1] != w.shape[-2]:
        raise ValueError(
            f"measured must have shape (n={x.shape[0]}, P={w.shape[-2] if w.ndim > 1 else 1}), got {m.shape}"
        )
    finite = np.all(np.isfinite(w), axis=-1)
    y = fir_output(np.where(np.isfinite(w), w, 0.0), x)  # (..., P, n)
    err = m.T - y
    num = np.sqrt(np.mean(err**2, axis=-1))
    den = np.sqrt(np.mean(m**2, axis=0))
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 100.0 * num / den
    return np.where(finite, out, np.nan)


def _as_mimo(weights, x):
    w = np.asarray(weights, float)
    x = np.asarray(x, float)
    if w.ndim < 3 or w.shape[-1] < 1:
        raise ValueError(f"weights must have shape (..., n_outputs, n_inputs, n_taps), got {w.shape}")
    if x.ndim != 2 or x.shape[1] != w.shape[-2] or x.shape[0] < 1:
        raise ValueError(f"x must have shape (n, n_inputs={w.shape[-2]}), got {x.shape}")
    return w, x


def path_outputs(weights, x) -> np.ndarray:
    """Each path's model output ``ĥ_oi ∗ u_i`` from rest: ``weights (..., O, I, L)``, ``x (n, I)``
    → ``(..., n, O, I)`` (sum over the last axis: the models' outputs)."""
    w, x = _as_mimo(weights, x)
    ok = np.where(np.isfinite(w), w, 0.0)
    per_input = [fir_output(ok[..., i, :], x[:, i]) for i in range(x.shape[1])]  # each (..., O, n)
    return np.moveaxis(np.stack(per_input, axis=-1), -2, -3)  # (..., O, n, I) -> (..., n, O, I)


def _pct(err, ref, axis=-3):
    num = np.sqrt(np.mean(err**2, axis=axis))
    den = np.sqrt(np.mean(ref**2, axis=axis))
    with np.errstate(divide="ignore", invalid="ignore"):
        return 100.0 * num / den


def mimo_validation_rms_error_pct(weights, x, measured) -> np.ndarray:
    """Per output: ``100 · RMS(y_o − Σ_i ĥ_oi ∗ u_i) / RMS(y_o)`` of fixed models on a validation record.

    Args:
      weights: ``(..., O, I, L)`` final model weights. x: ``(n, I)`` validation excitation [m/s].
      measured: ``(n, O)`` the responses [G], the plant at rest at the record's start.

    Returns ``(..., O)`` (NaN where a model has non-finite weights).
    """
    w, x = _as_mimo(weights, x)
    m = np.asarray(measured, float)
    if m.shape != (x.shape[0], w.shape[-3]):
        raise ValueError(f"measured must have shape (n={x.shape[0]}, n_outputs={w.shape[-3]}), got {m.shape}")
    y = path_outputs(w, x).sum(axis=-1)  # (..., n, O)
    out = _pct(m - y, m, axis=-2)
    return np.where(np.all(np.isfinite(w), axis=(-2, -1)), out, np.nan)


def path_validation_rms_error_pct(weights, x, contributions) -> np.ndarray:
    """Per path: ``100 · RMS(c_oi − ĥ_oi ∗ u_i) / RMS(c_oi)`` (the module docstring's definition).

    Args:
      weights: ``(..., O, I, L)``. x: ``(n, I)`` validation excitation [m/s].
      contributions: ``(n, O, I)`` ``c_oi``: output o's response to input i's column of ``x``
        alone (the other inputs at 0), from rest [G].

    Returns ``(..., O, I)`` (NaN for a path with non-finite weights; inf for a path whose
    contribution is identically zero).
    """
    w, x = _as_mimo(weights, x)
    c = np.asarray(contributions, float)
    if c.shape != (x.shape[0],) + w.shape[-3:-1]:
        raise ValueError(f"contributions must have shape (n={x.shape[0]}, n_outputs, n_inputs) = "
                         f"{(x.shape[0],) + w.shape[-3:-1]}, got {c.shape}")
    out = _pct(c - path_outputs(w, x), c, axis=-3)
    return np.where(np.all(np.isfinite(w), axis=-1), out, np.nan)


def path_metric_names(outputs, inputs, prefix: str = "rms_error_pct") -> list[list[str]]:
    """``[[f"{prefix}_{o}_from_{i}" for i in inputs] for o in outputs]`` — the per-path column
    names (the full car: outputs :data:`qcar_jax.common.plant_numpy.FULL_CAR_OUTPUTS`, inputs
    :data:`~qcar_jax.common.plant_numpy.CORNERS`)."""
    return [[f"{prefix}_{o}_from_{i}" for i in inputs] for o in outputs]


def misalignment_db(weights, h) -> np.ndarray:
    """``10·log10(‖w − h_L‖² / ‖h_L‖²)`` per path, ``h_L`` = ``h`` truncated (or zero-padded) to L.

    Args:
      weights: ``(..., P, L)``.
      h: ``(..., P, M)`` true impulse responses (same units as w), broadcast against ``weights``
        (e.g. ``(P, M)`` for one plant).
    Returns ``(..., P)`` in dB (−inf for an exact model; NaN for non-finite weights).
    """
    w = _as_weights(weights)
    h = np.asarray(h, float)
    if h.ndim < 2 or h.shape[-2] != w.shape[-2]:
        raise ValueError(f"h must have shape (..., P={w.shape[-2]}, M), got {h.shape}")
    L = w.shape[-1]
    if h.shape[-1] >= L:
        hL = h[..., :L]
    else:
        hL = np.concatenate([h, np.zeros(h.shape[:-1] + (L - h.shape[-1],))], axis=-1)
    num = np.sum((w - hL) ** 2, axis=-1)
    den = np.sum(hL**2, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return 10.0 * np.log10(num / den)


def impulse_response(mats, n_taps: int) -> np.ndarray:
    """First ``n_taps`` samples of a discrete state-space model's impulse response ``(P, n_taps)``.

    ``mats = (A, B, C, D)`` (single input); sample 0 is D, sample k ≥ 1 is C A^{k−1} B — the
    FIR the identification converges to (units: output per input, e.g. G per m/s).
    """
    A, B, C, D = (np.asarray(m, float) for m in mats)
    _, h = scipy.signal.dimpulse((A, B, C, D, 1.0), n=int(n_taps))
    if B.shape[1] != 1:
        raise ValueError(f"impulse_response needs a single-input model, B has shape {B.shape}")
    return np.asarray(h[0], float).T


def phase_randomized(x, seed: int) -> np.ndarray:
    """A new realisation of a recorded signal ``x (n,)`` with the same amplitude spectrum.

    The validation excitation for a recorded (file) ID excitation, which cannot be redrawn:
    every FFT bin keeps its magnitude and gets a uniformly random phase (DC and Nyquist keep
    theirs), so shaping and RMS are the file's and the waveform is fresh.
    """
    x = np.asarray(x, float)
    n = x.shape[0]
    X = np.fft.rfft(x)
    rng = np.random.default_rng([int(seed), 0x5EED])
    Y = np.abs(X) * np.exp(1j * rng.uniform(0.0, 2.0 * np.pi, X.shape[0]))
    Y[0] = X[0]
    if n % 2 == 0:
        Y[-1] = X[-1]
    return np.fft.irfft(Y, n)
