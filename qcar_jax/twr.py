"""The industry baseline: FRF-inverse iterative drive correction (TWR / RPC "batch" method).

Thesis §2.2.1 describes what MTS RPC, LMS/Siemens TWR and their kin do offline:

1. excite the specimen with shaped white noise and estimate an FRF from input to response
   (here the H1 estimator, Welch cross / auto spectra, with the coherence);
2. invert the FRF (regularised: Tikhonov and/or an rcond threshold, inside a band of
   interest) and convolve the desired response with the inverse: first drive
   ``u_1 = g · H⁻¹ y_d`` (``g`` = ``initial_gain``, the "scale the drive to protect the
   equipment" step);
3. play the drive, record the response, form the error ``e_n = y_d − y_n`` and add a scaled
   correction: ``u_{n+1} = u_n + α · H⁻¹ e_n`` (learning factor ``α``); clip to the drive
   limit; repeat.

One actuator drives a 1×2 FRF ``H = [H_sprung, H_unsprung]``. The inverse is the
weighted least-squares one, per frequency bin

    U = Σ_i w_i conj(H_i) E_i / (Σ_i w_i |H_i|² + λ),     λ = regularization · max_band Σ w|H|²

so ``weights = (0, 1)`` is the single unsprung reference channel of the FxLMS controller
(the sprung error is reported, not used), ``(1, 0)`` the sprung one, and anything else
weights both outputs. Bins whose ``Σ w|H|²`` is below ``rcond² · max`` or whose coherence is
below ``min_coherence`` are not inverted; outside ``band_hz`` the inverse is zero (with an
optional raised-cosine ``taper_hz`` outside each edge). The inverse is applied as a two-sided
(non-causal: this is offline) FIR kernel of ``nperseg`` taps — the inverse FRF's impulse
response — by FFT convolution of the whole record.

The settings (every knob, its default and its validation) are
:class:`qcar_jax.spec.twr.TwrSettings` / :func:`~qcar_jax.spec.twr.parse_twr` (no JAX).
Everything after configuration is JAX: ``h1_estimate`` (a Welch implementation, equal to
``scipy.signal.csd`` / ``welch`` / ``coherence``), ``inverse_gain``, ``inverse_kernel``,
``apply_inverse``, and ``iterate`` (``lax.scan`` over iterations, each playback a
``lax.scan`` over samples); ``twr_pipeline`` chains identification → inversion →
iteration for one config and is ``vmap``-ed over α, regularisation, rcond, gains, limits,
weights, band edges and seeds by :func:`twr_batch`. :func:`twr_sweep` is the entry point for
a sweep engine: a list of settings in, per-iteration metrics per configuration out;
shape-changing keys (``nperseg``, ``noverlap``, ``id_duration_s``, excitation, ``n_iter``)
are grouped at Python level, one compilation per group.

Units: drive = road velocity [m/s]; responses / errors in G; frequencies in Hz; time in s.
Per-path arrays are ordered [sprung, unsprung].
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax import plant as _plant
from qcar_jax import signals as _signals
from qcar_jax.spec.twr import TwrSettings, parse_twr, window_weights

__all__ = [
    "FRFEstimate",
    "PlaybackSetup",
    "TWRResult",
    "apply_inverse",
    "convergence_iteration",
    "cross_spectra",
    "h1_estimate",
    "identify_frf",
    "inverse_gain",
    "inverse_kernel",
    "iterate",
    "playback_setup",
    "reference_weights",
    "static_signature",
    "twr_batch",
    "twr_pipeline",
    "twr_sweep",
    "welch_segments",
]

PATHS = ("sprung", "unsprung")


# --------------------------------------------------------------------------- spectra / H1


class FRFEstimate(NamedTuple):
    """H1 estimate of the 1×2 FRF from road velocity to [sprung, unsprung] acceleration.

    Attributes:
      freqs_hz: ``(n_f,)`` one-sided frequency grid, ``n_f = nperseg // 2 + 1``.
      frf: ``(n_f, 2)`` complex H1 = S_xy / S_xx [G per (m/s)].
      coherence: ``(n_f, 2)`` magnitude-squared coherence |S_xy|² / (S_xx S_yy), in [0, 1].
      input_psd: ``(n_f,)`` S_xx [(m/s)²/Hz].
      output_psd: ``(n_f, 2)`` S_yy [G²/Hz].
    """

    freqs_hz: jax.Array
    frf: jax.Array
    coherence: jax.Array
    input_psd: jax.Array
    output_psd: jax.Array


def _check_segmenting(n: int, nperseg, noverlap) -> tuple[int, int]:
    if not isinstance(nperseg, (int, np.integer)) or isinstance(nperseg, bool) or nperseg < 8:
        raise ValueError(f"nperseg must be an integer >= 8, got {nperseg!r}")
    nperseg = int(nperseg)
    noverlap = nperseg // 2 if noverlap is None else noverlap
    if not isinstance(noverlap, (int, np.integer)) or isinstance(noverlap, bool) or not (0 <= noverlap < nperseg):
        raise ValueError(f"noverlap must be an integer in [0, nperseg) = [0, {nperseg}), got {noverlap!r}")
    if n < nperseg:
        raise ValueError(f"the record ({n} samples) is shorter than nperseg = {nperseg}")
    return nperseg, int(noverlap)


def welch_segments(x, nperseg: int, noverlap: int | None = None):
    """Overlapping segments ``(n_seg, nperseg, ...)`` of ``x (n, ...)``, as Welch uses them.

    Segment ``i`` starts at ``i * (nperseg - noverlap)``; a tail shorter than a segment is
    dropped (``scipy.signal.csd``'s convention).
    """
    x = jnp.asarray(x)
    nperseg, noverlap = _check_segmenting(x.shape[0], nperseg, noverlap)
    return _segments(x, nperseg, noverlap)


@functools.partial(jax.jit, static_argnames=("nperseg", "noverlap"))
def _segments(x, nperseg: int, noverlap: int):
    step = nperseg - noverlap
    n_seg = (x.shape[0] - nperseg) // step + 1
    idx = np.arange(n_seg)[:, None] * step + np.arange(nperseg)[None, :]
    return x[idx]


def cross_spectra(x, y, fs: float, nperseg: int, noverlap: int | None = None, window="hann", detrend: bool = True):
    """Welch auto and cross spectral densities, one-sided, ``scaling='density'``.

    Args:
      x: ``(n,)`` input. y: ``(n,)`` or ``(n, c)`` outputs.
      fs: sample rate [Hz]. nperseg, noverlap (default ``nperseg // 2``), window (name or
      ``(nperseg,)`` array; ``"hann"`` is the periodic Hann of scipy): as scipy.
      detrend: subtract each segment's mean (scipy's ``detrend='constant'``).

    Returns:
      ``(freqs_hz (n_f,), S_xx (n_f,), S_xy (n_f, ...), S_yy (n_f, ...))`` with
      ``S_xy = E[conj(X) Y]`` — equal to ``scipy.signal.welch(x)``, ``csd(x, y)``,
      ``welch(y)`` with the same arguments.
    """
    if not (float(fs) > 0):
        raise ValueError(f"fs must be > 0 Hz, got {fs!r}")
    x = jnp.asarray(x)
    y = jnp.asarray(y)
    if x.ndim != 1:
        raise ValueError(f"x must be 1-D (n,), got shape {x.shape}")
    if y.ndim not in (1, 2) or y.shape[0] != x.shape[0]:
        raise ValueError(f"y must be (n,) or (n, c) with n = {x.shape[0]}, got shape {y.shape}")
    nperseg, noverlap = _check_segmenting(x.shape[0], nperseg, noverlap)
    w_np = window_weights(window, nperseg)
    dtype = jnp.result_type(x.dtype, y.dtype, jnp.float32)
    w = jnp.asarray(w_np, dtype)
    xs = welch_segments(x.astype(dtype), nperseg, noverlap)  # (S, L)
    ys = welch_segments(y.astype(dtype), nperseg, noverlap)  # (S, L[, c])
    if detrend:
        xs = xs - jnp.mean(xs, axis=1, keepdims=True)
        ys = ys - jnp.mean(ys, axis=1, keepdims=True)
    wy = w if y.ndim == 1 else w[:, None]
    X = jnp.fft.rfft(xs * w, axis=1)
    Y = jnp.fft.rfft(ys * wy, axis=1)
    Xb = X if y.ndim == 1 else X[..., None]
    sxx = jnp.mean(jnp.abs(X) ** 2, axis=0)
    sxy = jnp.mean(jnp.conj(Xb) * Y, axis=0)
    syy = jnp.mean(jnp.abs(Y) ** 2, axis=0)
    scale = np.ones(nperseg // 2 + 1) / (float(fs) * float(np.sum(w_np**2)))
    scale[1 : (nperseg + 1) // 2] *= 2.0  # one-sided: double all but DC (and Nyquist, n even)
    sc = jnp.asarray(scale, dtype)
    scb = sc if y.ndim == 1 else sc[:, None]
    freqs = jnp.asarray(np.fft.rfftfreq(nperseg, 1.0 / float(fs)), dtype)
    return freqs, sxx * sc, sxy * scb, syy * scb


def h1_estimate(x, y, fs: float, nperseg: int, noverlap: int | None = None, window="hann") -> FRFEstimate:
    """H1 FRF estimate ``S_xy / S_xx`` and coherence from input ``x (n,)`` and outputs ``y (n, 2)``.

    H1 is unbiased by output noise (it biases |H| low under input noise); the coherence
    says where the estimate can be trusted. Pure JAX (jit / vmap over records).
    """
    f, sxx, sxy, syy = cross_spectra(x, y, fs, nperseg, noverlap, window)
    y = jnp.asarray(y)
    sxx_b = sxx if y.ndim == 1 else sxx[:, None]
    tiny = jnp.finfo(sxx.dtype).tiny
    frf = sxy / jnp.maximum(sxx_b, tiny)
    coh = jnp.abs(sxy) ** 2 / jnp.maximum(sxx_b * syy, tiny)
    return FRFEstimate(f, frf, jnp.clip(coh, 0.0, 1.0), sxx, syy)


def identify_frf(
    key,
    dss: _plant.StateSpace,
    n: int,
    excitation_sos,
    excitation_rms: float,
    nperseg: int,
    noverlap: int | None = None,
    window="hann",
    noise_rms=0.0,
    simulate=None,
):
    """Excite the (simulated) rig with shaped noise from rest and estimate its FRF.

    Args:
      key: ``jax.random`` key (excitation and, if ``noise_rms > 0``, measurement noise).
      dss: discrete plant (the rig). n: excitation length [samples].
      excitation_sos: ``(n_sections, 6)`` shaping filter (``signals.cascade_sos``).
      excitation_rms: RMS of the road-velocity excitation [m/s].
      noise_rms: scalar or ``(2,)`` RMS of white measurement noise added to the
        responses [G].
      simulate: None (the LTI ``dss``), or ``x -> y (n, 2)``: another rig's response (e.g. a
        drifting rig, :class:`qcar_jax.sim.drift.DriftingRig`; ``dss`` then gives dtype and dt).

    Returns ``(FRFEstimate, x (n,), y (n, 2))``.
    """
    k_x, k_n = jax.random.split(key)
    dtype = jnp.result_type(dss.A.dtype, jnp.float32)
    w = jax.random.normal(k_x, (int(n),), dtype=dtype)
    x = _signals.sosfilt(jnp.asarray(excitation_sos, dtype), w)
    x = x * (excitation_rms / jnp.sqrt(jnp.mean(x**2)))
    y = _plant.simulate(dss, x) if simulate is None else simulate(x)
    y = y + jnp.asarray(noise_rms, dtype) * jax.random.normal(k_n, y.shape, dtype=dtype)
    fs = 1.0 / dss.dt
    return h1_estimate(x, y, fs, nperseg, noverlap, window), x, y


# --------------------------------------------------------------------------- inversion


def inverse_gain(
    frf,
    freqs_hz,
    *,
    weights=(0.0, 1.0),
    band_hz=(0.5, 100.0),
    regularization=1e-3,
    rcond=0.0,
    taper_hz=0.0,
    coherence=None,
    min_coherence=0.0,
):
    """Regularised weighted least-squares inverse of the 1×2 FRF, per frequency bin.

    Args:
      frf: ``(n_f, 2)`` complex [sprung, unsprung]. freqs_hz: ``(n_f,)``.
      weights: ``(2,)`` output weights ``w_i >= 0`` (``(0, 1)``: unsprung reference only).
      band_hz: ``(2,)`` ``[f_lo, f_hi]`` band of interest; the inverse is 1× inside.
      regularization: Tikhonov λ relative to the in-band peak of ``Σ w|H|²`` (``>= 0``).
      rcond: bins with ``Σ w|H|² < rcond² · peak`` are zeroed (relative |H| threshold).
      taper_hz: raised-cosine roll-off width outside each band edge [Hz] (0: hard edges).
      coherence: ``(n_f, 2)`` or None; with ``min_coherence`` > 0, bins where the weighted
        coherence ``Σ w γ² / Σ w`` is below it are zeroed.

    Returns:
      ``(n_f, 2)`` complex gains ``G_i`` with the drive-correction spectrum
      ``U = Σ_i G_i E_i``. All arguments may be traced (jit / vmap).
    """
    frf = jnp.asarray(frf)
    f = jnp.asarray(freqs_hz, dtype=jnp.real(frf).dtype)
    w = jnp.asarray(weights, dtype=f.dtype)
    band = jnp.asarray(band_hz, dtype=f.dtype)
    lo, hi = band[0], band[1]
    p = jnp.sum(w * jnp.abs(frf) ** 2, axis=-1)  # (n_f,)
    inside = (f >= lo) & (f <= hi)
    taper_hz = jnp.asarray(taper_hz, f.dtype)
    dist = jnp.maximum(lo - f, f - hi)  # > 0 outside the band
    t = jnp.clip(dist / jnp.maximum(taper_hz, jnp.finfo(f.dtype).tiny), 0.0, 1.0)
    roll = jnp.where(taper_hz > 0, 0.5 * (1.0 + jnp.cos(jnp.pi * t)), 0.0)
    mask = jnp.where(inside, 1.0, roll)
    peak = jnp.max(jnp.where(inside, p, 0.0))
    lam = jnp.asarray(regularization, f.dtype) * peak
    keep = p >= jnp.asarray(rcond, f.dtype) ** 2 * peak
    if coherence is not None:
        coh = jnp.sum(w * jnp.asarray(coherence, f.dtype), axis=-1) / jnp.maximum(jnp.sum(w), jnp.finfo(f.dtype).tiny)
        keep = keep & (coh >= jnp.asarray(min_coherence, f.dtype))
    den = jnp.maximum(p + lam, jnp.finfo(f.dtype).tiny)
    scale = jnp.where(keep, mask / den, 0.0)
    return w * jnp.conj(frf) * scale[:, None]


def inverse_kernel(gain, nperseg: int | None = None):
    """Two-sided FIR kernel ``(nperseg, 2)`` of the inverse gains (zero lag at ``nperseg // 2``).

    ``gain`` is ``(n_f, 2)`` on the one-sided grid of ``nperseg`` (``n_f = nperseg//2 + 1``);
    the kernel is its inverse real FFT, rotated so lags ``-nperseg//2 … nperseg - nperseg//2 - 1``
    run left to right (the inverse of a plant with delay / non-minimum phase is non-causal).
    """
    gain = jnp.asarray(gain)
    n_f = gain.shape[0]
    if nperseg is None:
        nperseg = 2 * (n_f - 1)
    if nperseg // 2 + 1 != n_f:
        raise ValueError(f"gain has {n_f} bins; nperseg must satisfy nperseg // 2 + 1 = {n_f}, got {nperseg}")
    return _kernel_of_gain(gain, int(nperseg))


@functools.partial(jax.jit, static_argnames=("nperseg",))
def _kernel_of_gain(gain, nperseg: int):
    g = jnp.fft.irfft(gain, n=nperseg, axis=0)
    return jnp.roll(g, nperseg // 2, axis=0)


def apply_inverse(kernel, signal):
    """Drive correction ``(n,)`` = Σ_i kernel_i ⋆ signal_i (linear, non-causal convolution).

    Args:
      kernel: ``(L, 2)`` from :func:`inverse_kernel` (zero lag at ``L // 2``).
      signal: ``(n, 2)`` error or desired response [G], zero outside the record.

    ``c[k] = Σ_i Σ_j kernel_i[j + L//2] · signal_i[k - j]``, by FFT (length >= n + L - 1).
    """
    kernel = jnp.asarray(kernel)
    signal = jnp.asarray(signal)
    n, L = signal.shape[0], kernel.shape[0]
    nfft = 1 << int(math.ceil(math.log2(n + L - 1)))
    spec = jnp.fft.rfft(signal, nfft, axis=0) * jnp.fft.rfft(kernel, nfft, axis=0)
    full = jnp.fft.irfft(jnp.sum(spec, axis=-1), nfft)
    c0 = L // 2
    return full[c0 : c0 + n].astype(signal.dtype)


# --------------------------------------------------------------------------- iteration


class TWRResult(NamedTuple):
    """Outcome of :func:`iterate` (one config; a leading batch axis after :func:`twr_batch`).

    Attributes:
      drive: ``(n,)`` the last drive played [m/s].
      next_drive: ``(n,)`` the drive the next iteration would play.
      response: ``(n, 2)`` the last response [G]. error: ``(n, 2)`` ``desired − response``.
      rms_error_pct: ``(n_iter, 2)`` per playback, RMS(e)/RMS(desired)·100 over the last
        ``window`` samples (``metrics.rms_error_pct``'s definition).
      db_reduction: ``(n_iter, 2)`` ``metrics.db_reduction`` over the same window (power
        envelopes, 2-pole 0.3 Hz: ≈ 10·log10(P_desired / P_error)).
      drive_rms: ``(n_iter,)`` RMS of each drive played [m/s]. drive_peak: ``(n_iter,)``.
      diverged: ``()`` bool — the error grew past ``divergence_pct`` or went non-finite; the
        drive is then frozen (a result, never an exception).
    """

    drive: jax.Array
    next_drive: jax.Array
    response: jax.Array
    error: jax.Array
    rms_error_pct: jax.Array
    db_reduction: jax.Array
    drive_rms: jax.Array
    drive_peak: jax.Array
    diverged: jax.Array


def _window_stats(error, desired, window: int, fs: float):
    """FxLMS' metrics (:mod:`qcar_jax.metrics`) of one playback: RMS error % and dB reduction."""
    from qcar_jax import metrics

    return metrics.rms_error_pct(error, desired, window), metrics.db_reduction(error, desired, fs, window)


class PlaybackSetup(NamedTuple):
    """What an iterative drive correction starts from (:func:`playback_setup`): ``desired (n, O)``
    [G], ``kernel`` and the scalars ``alpha``, ``drive_limit`` [m/s] in the loop's dtype, the
    first drive ``first_drive = clip(g · K⋆y_d)`` [m/s] and the metrics ``window`` [samples]."""

    desired: jax.Array
    kernel: jax.Array
    alpha: jax.Array
    drive_limit: jax.Array
    first_drive: jax.Array
    window: int


def playback_setup(dss: _plant.StateSpace, desired, kernel, *, alpha, n_iter: int, initial_gain, drive_limit,
                   window: int | None, columns: str = "(one column per output)", kernel_shape: tuple | None = None,
                   inverse=None) -> PlaybackSetup:
    """The argument checks and set-up of an iteration on ``dss`` (:func:`iterate`, and the
    multi-actuator :func:`qcar_jax.twr_multi.iterate`): ``desired`` must be ``(n, O)`` with ``O``
    the plant's outputs (``columns`` says what they are), ``kernel`` ``(L, *kernel_shape)`` when
    ``kernel_shape`` is given, ``n_iter >= 1``, ``window`` in ``[1, n]`` (None: ``n``); the dtype
    is the promotion of ``desired``'s, the plant's and float32. ``inverse(kernel, signal)``
    applies the kernel (default :func:`apply_inverse`). ``ValueError`` names a bad argument."""
    desired = jnp.asarray(desired)
    n_out = dss.C.shape[0]
    if desired.ndim != 2 or desired.shape[1] != n_out:
        raise ValueError(f"desired must be (n, {n_out}) {columns}, got shape {desired.shape}")
    if kernel_shape is not None and jnp.shape(kernel)[1:] != tuple(kernel_shape):
        raise ValueError(f"kernel must be (L, {', '.join(str(k) for k in kernel_shape)}), got shape {jnp.shape(kernel)}")
    if int(n_iter) < 1:
        raise ValueError(f"n_iter must be >= 1, got {n_iter!r}")
    n = desired.shape[0]
    window = n if window is None else int(window)
    if not (1 <= window <= n):
        raise ValueError(f"window must be in [1, {n}] samples, got {window}")
    dtype = jnp.result_type(desired.dtype, dss.A.dtype, jnp.float32)
    desired = desired.astype(dtype)
    kernel = jnp.asarray(kernel, dtype)
    lim = jnp.asarray(drive_limit, dtype)
    u1 = jnp.clip(jnp.asarray(initial_gain, dtype) * (inverse or apply_inverse)(kernel, desired), -lim, lim)
    return PlaybackSetup(desired, kernel, jnp.asarray(alpha, dtype), lim, u1, window)


def iterate(
    dss: _plant.StateSpace,
    desired,
    kernel,
    *,
    alpha=1.0,
    n_iter: int = 8,
    initial_gain=1.0,
    drive_limit=jnp.inf,
    window: int | None = None,
    divergence_pct=1e3,
):
    """Iterative drive correction on a (simulated) rig, from rest at every playback.

    ``u_1 = clip(g · K⋆y_d)``; for n = 1 … n_iter: play ``u_n`` → ``y_n``, ``e_n = y_d − y_n``,
    ``u_{n+1} = clip(u_n + α · K⋆e_n)`` with ``K`` the inverse kernel and ``clip`` to
    ``±drive_limit`` [m/s].

    Args:
      dss: discrete plant (the rig). desired: ``(n, 2)`` [G]. kernel: ``(L, 2)``.
      alpha, initial_gain, drive_limit, divergence_pct: scalars, may be traced.
      n_iter: number of playbacks (static). window: samples for the metrics (default: the
        whole playback).

    Returns a :class:`TWRResult`.
    """
    desired, kernel, alpha, lim, u1, window = playback_setup(dss, desired, kernel, alpha=alpha, n_iter=n_iter,
                                                             initial_gain=initial_gain, drive_limit=drive_limit,
                                                             window=window, columns="[sprung, unsprung]")
    n, dtype = desired.shape[0], desired.dtype

    def body(carry, _):
        u, _, _, _, div = carry
        y = _plant.simulate(dss, u)
        e = desired - y
        pct, db = _window_stats(e, desired, window, 1.0 / float(dss.dt))
        bad = ~jnp.all(jnp.isfinite(e)) | jnp.any(~(pct <= divergence_pct))
        div = div | bad
        u_next = jnp.clip(u + alpha * apply_inverse(kernel, e), -lim, lim)
        u_next = jnp.where(div | ~jnp.all(jnp.isfinite(u_next)), u, u_next)
        out = (pct, db, jnp.sqrt(jnp.mean(u**2)), jnp.max(jnp.abs(u)))
        return (u_next, u, y, e, div), out

    zeros2 = jnp.zeros((n, 2), dtype)
    init = (u1, u1, zeros2, zeros2, jnp.asarray(False))
    (u_next, u_last, y, e, div), (pct, db, urms, upeak) = jax.lax.scan(body, init, None, length=int(n_iter))
    return TWRResult(u_last, u_next, y, e, pct, db, urms, upeak, div)


# --------------------------------------------------------------------------- pipeline / sweeps


def reference_weights(reference, desired=None) -> np.ndarray:
    """Output weights ``(2,)`` [sprung, unsprung] for the least-squares inverse.

    ``"unsprung"`` → (0, 1) (the FxLMS controller's reference channel), ``"sprung"`` →
    (1, 0), ``"both"`` → 1 / mean-square of each desired path (equal weight on *relative*
    error; needs ``desired (n, 2)``), or an explicit pair of non-negative weights.
    """
    if isinstance(reference, str):
        if reference == "unsprung":
            return np.array([0.0, 1.0])
        if reference == "sprung":
            return np.array([1.0, 0.0])
        if reference == "both":
            if desired is None:
                raise ValueError("reference 'both' needs the desired response to set the weights")
            p = np.mean(np.asarray(desired, float) ** 2, axis=0)
            if not np.all(p > 0):
                raise ValueError("reference 'both': a desired path is all zeros")
            w = 1.0 / p
            return w / w.max()
        raise ValueError(f"reference must be 'unsprung', 'sprung', 'both' or [w_sprung, w_unsprung], got {reference!r}")
    w = np.asarray(reference, float)
    if w.shape != (2,) or not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w > 0):
        raise ValueError(f"reference weights must be two finite numbers >= 0, not both 0, got {reference!r}")
    return w


def twr_pipeline(
    key,
    params: Mapping,
    *,
    dss: _plant.StateSpace,
    desired,
    excitation_sos,
    id_samples: int,
    nperseg: int,
    noverlap: int | None,
    n_iter: int,
    window="hann",
    metrics_window: int | None = None,
):
    """Identification → regularised inverse → iterations for one config (pure JAX).

    Args:
      key: ``jax.random`` key of the identification record.
      params: mapping of scalars / small arrays that may be batched (traced):
        ``alpha``, ``regularization``, ``rcond``, ``initial_gain``, ``drive_limit`` [m/s,
        inf for none], ``weights (2,)``, ``band_hz (2,)``, ``taper_hz``, ``min_coherence``,
        ``excitation_rms`` [m/s], ``noise_rms`` (scalar or (2,), G).
      Keyword-only arguments are static (shapes) and constants.

    Returns ``(TWRResult, FRFEstimate)``.
    """
    est, _, _ = identify_frf(
        key, dss, id_samples, excitation_sos, params["excitation_rms"], nperseg, noverlap, window, params["noise_rms"]
    )
    gain = inverse_gain(
        est.frf,
        est.freqs_hz,
        weights=params["weights"],
        band_hz=params["band_hz"],
        regularization=params["regularization"],
        rcond=params["rcond"],
        taper_hz=params["taper_hz"],
        coherence=est.coherence,
        min_coherence=params["min_coherence"],
    )
    kernel = inverse_kernel(gain, nperseg)
    res = iterate(
        dss,
        desired,
        kernel,
        alpha=params["alpha"],
        n_iter=n_iter,
        initial_gain=params["initial_gain"],
        drive_limit=params["drive_limit"],
        window=metrics_window,
    )
    return res, est


def twr_batch(keys, params: Mapping, **static):
    """:func:`twr_pipeline` ``vmap``-ed over a leading batch axis of ``keys (B, ...)`` and
    every entry of ``params`` (each ``(B,)`` or ``(B, 2)``); ``static`` as in the pipeline.

    Returns ``(TWRResult, FRFEstimate)`` with a leading ``B`` axis.
    """
    return jax.vmap(lambda k, p: twr_pipeline(k, p, **static))(keys, params)


@functools.partial(
    jax.jit, static_argnames=("dt", "id_samples", "nperseg", "noverlap", "n_iter", "window", "metrics_window")
)
def _twr_batch_jit(keys, params, A, B, C, D, desired, excitation_sos, *, dt, window, **static):
    """:func:`twr_batch` compiled once per shape group (arrays are arguments, so a second
    sweep on the same shapes reuses the compilation)."""
    win = window if isinstance(window, str) else np.asarray(window, float)
    dss = _plant.StateSpace(A, B, C, D, dt)
    return twr_batch(keys, params, dss=dss, desired=desired, excitation_sos=excitation_sos, window=win, **static)


def static_signature(s: TwrSettings) -> tuple:
    """The shape-setting part of validated settings: settings with equal signatures share one
    compilation in :func:`twr_sweep` (a sweep engine groups its batches by it)."""
    return (s.nperseg, s.noverlap, repr(s.window), s.id_duration_s, repr(s.excitation.filters), s.n_iter)


def convergence_iteration(rms_error_pct, tol_db: float = 3.0) -> np.ndarray:
    """Per path, the first playback index (0-based) from which the error stays within
    ``±tol_db`` of its final value (the iteration analogue of
    :func:`qcar_jax.metrics.convergence_time_s`). ``(n_iter, 2)`` → ``(2,)`` int."""
    p = np.asarray(rms_error_pct, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.abs(20.0 * np.log10(p / p[-1]))
    bad = ~(off <= tol_db)
    idx = np.arange(p.shape[0])[:, None]
    last_bad = np.max(np.where(bad, idx, -1), axis=0)
    return last_bad + 1


def twr_sweep(
    configs: Sequence[TwrSettings | Mapping],
    *,
    dss: _plant.StateSpace,
    desired,
    metrics_window: int | None = None,
) -> list[dict]:
    """Run many TWR configs on one rig and one desired response; the sweep-engine entry point.

    Args:
      configs: :class:`~qcar_jax.spec.twr.TwrSettings`, or mappings of its fields (each
        checked by :func:`~qcar_jax.spec.twr.parse_twr` at the rig's rate; a bad one raises
        a ``ValueError`` named ``configs[i].<key>``). Keys
        that change shapes (``nperseg``, ``noverlap``, ``window``, ``id_duration_s``,
        ``excitation.filters``) split the list into groups, one jit compilation each;
        within a group everything else (``alpha``, ``regularization``, ``rcond``,
        ``initial_gain``, ``drive_limit``, ``reference``, ``band_hz``, ``taper_hz``,
        ``min_coherence``, ``excitation.rms``, ``noise_rms``, ``seed``) is a ``vmap`` axis.
        ``n_iter`` is a group key too, but a sweep over it is redundant: the metrics of
        every playback are returned.
      dss: discrete plant (the rig). desired: ``(n, 2)`` [G] [sprung, unsprung].
      metrics_window: samples at the end of each playback for the metrics (default all).

    Returns, in input order, one dict per config: ``config`` (the validated
    :class:`~qcar_jax.spec.twr.TwrSettings`), ``rms_error_pct``
    and ``db_reduction`` ``(n_iter, 2)`` numpy [sprung, unsprung] per playback,
    ``drive_rms`` / ``drive_peak`` ``(n_iter,)`` [m/s], ``rig_time_s (n_iter,)`` =
    identification + n × (playback + overhead), ``convergence_rig_time_s (2,)`` (rig time at
    the end of the playback :func:`convergence_iteration` names), ``diverged`` (bool),
    ``final_drive (n,)``, ``coherence_band_mean (2,)`` (mean coherence inside ``band_hz``).
    """
    if dss.dt is None:
        raise ValueError("dss must be a discrete StateSpace (the rig), use plant.discretize first")
    fs = 1.0 / float(dss.dt)
    desired = jnp.asarray(desired)
    if desired.ndim != 2 or desired.shape[1] != 2 or desired.shape[0] < 2:
        raise ValueError(f"desired must be (n, 2) [sprung, unsprung] in G, got shape {desired.shape}")
    if not bool(jnp.all(jnp.isfinite(desired))):
        raise ValueError("desired contains non-finite values")
    if len(configs) == 0:
        raise ValueError("configs is empty")
    cfgs = [parse_twr(c, fs, where=f"configs[{i}]") for i, c in enumerate(configs)]
    upd = [i for i, c in enumerate(cfgs) if c.frf_update]
    if upd:
        raise ValueError(f"configs[{upd[0]}].frf_update: twr_sweep iterates on the identified FRF only; a run with the FRF "
                         "update is qcar_jax.sim.drift.twr_playbacks (the sweep's stage twr routes it there)")
    n_play = desired.shape[0]
    t_play = n_play / fs
    groups: dict[tuple, list[int]] = {}
    for i, c in enumerate(cfgs):
        groups.setdefault(static_signature(c), []).append(i)
    results: list[dict | None] = [None] * len(cfgs)
    dtype = jnp.result_type(desired.dtype, dss.A.dtype, jnp.float32)
    for idxs in groups.values():
        c0 = cfgs[idxs[0]]
        n_iter = c0.n_iter
        sos = _signals.cascade_sos(c0.excitation.filter_dicts(), fs)
        static = dict(
            dt=float(dss.dt),
            id_samples=c0.id_samples_at(fs),
            nperseg=c0.nperseg,
            noverlap=c0.noverlap,
            n_iter=n_iter,
            window=c0.window,  # a name or a tuple of floats (hashable: a static argument)
            metrics_window=metrics_window,
        )
        sub = [cfgs[i] for i in idxs]
        params = {
            "alpha": [c.alpha for c in sub],
            "regularization": [c.regularization for c in sub],
            "rcond": [c.rcond for c in sub],
            "initial_gain": [c.initial_gain for c in sub],
            "drive_limit": [c.drive_limit_or_inf for c in sub],
            "weights": [reference_weights(c.reference, desired) for c in sub],
            "band_hz": [c.band_hz for c in sub],
            "taper_hz": [c.taper_hz for c in sub],
            "min_coherence": [c.min_coherence for c in sub],
            "excitation_rms": [c.excitation.rms for c in sub],
            "noise_rms": [c.noise_rms_pair for c in sub],
        }
        params = {k: jnp.asarray(np.asarray(v, float), dtype) for k, v in params.items()}
        keys = jnp.stack([jax.random.PRNGKey(c.seed) for c in sub])
        mats = [jnp.asarray(m, dtype) for m in dss.matrices]
        res, est = _twr_batch_jit(keys, params, *mats, desired.astype(dtype), jnp.asarray(sos, dtype), **static)
        res = jax.tree_util.tree_map(np.asarray, res)
        f = np.asarray(est.freqs_hz[0])
        coh = np.asarray(est.coherence)
        for j, i in enumerate(idxs):
            c = cfgs[i]
            lo, hi = c.band_hz
            inb = (f >= lo) & (f <= hi)
            rig_t = c.id_duration_s + np.arange(1, n_iter + 1) * (t_play + c.overhead_s_per_iteration)
            conv = np.minimum(convergence_iteration(res.rms_error_pct[j]), n_iter - 1)
            results[i] = {
                "config": c,
                "rms_error_pct": res.rms_error_pct[j],
                "db_reduction": res.db_reduction[j],
                "drive_rms": res.drive_rms[j],
                "drive_peak": res.drive_peak[j],
                "rig_time_s": rig_t,
                "convergence_rig_time_s": rig_t[conv],
                "diverged": bool(res.diverged[j]),
                "final_drive": res.drive[j],
                "coherence_band_mean": coh[j][inb].mean(axis=0) if inb.any() else np.full(2, np.nan),
            }
    return results  # type: ignore[return-value]
