"""Multi-channel TWR / RPC drive iteration (issue #19 item 5): the full car's 8 × 4 FRF matrix.

The quarter car's method (:mod:`qcar_jax.twr`, thesis §2.2.1) with a matrix per frequency bin:

1. **H1 estimate** of the ``n_outputs × n_inputs`` FRF matrix from an identification record
   with mutually uncorrelated excitation on every actuator (:func:`qcar_jax.lms_multi.excitation`,
   simultaneous): Welch spectral matrices

       S_uu[f] = E[U Uᴴ]  (n_inputs × n_inputs),   S_yu[f] = E[Y Uᴴ]  (n_outputs × n_inputs),

   per bin ``H = S_yu S_uu⁻¹`` (unbiased by output noise, as the single-input H1), and the
   multiple coherence ``γ²_o = (H S_uy)_oo / S_yy,oo`` per output. Entry by entry
   ``S_yu[f, o, i]`` = ``scipy.signal.csd(u_i, y_o)`` and ``S_uu[f, i, j]`` = ``csd(u_j, u_i)``.
2. **Regularised weighted pseudo-inverse** per bin, by SVD: with output weights ``w_o ≥ 0``
   (``W = diag(w)``) and ``√W H = U Σ Vᴴ``,

       H⁺ = V diag(φ(σ_k)) Uᴴ √W,   φ(σ) = σ / (σ² + λ)  where σ ≥ rcond · σ_peak, else 0,

   ``λ = regularization · σ_peak²``, ``σ_peak`` the largest singular value over the bins in
   ``band_hz``. This is the Tikhonov solution ``argmin_G ‖√W (H G − I)‖² + λ ‖G‖²`` =
   ``(HᴴWH + λI)⁻¹ HᴴW`` (tested against ``numpy.linalg.lstsq`` of the stacked system) with
   the directions of singular value below ``rcond · σ_peak`` truncated; ``λ = rcond = 0`` is the
   Moore–Penrose pseudo-inverse of √W H times √W (``numpy.linalg.pinv``). With one input it is
   exactly :func:`qcar_jax.twr.inverse_gain` (σ² = Σ w |H|²). Outside the band the inverse is
   zero (a raised-cosine ``taper_hz`` outside each edge); bins where the weighted multiple
   coherence is below ``min_coherence`` are zeroed.
3. **Drive and iteration**: the inverse's two-sided FIR kernel (``nperseg`` taps, zero lag at
   ``nperseg // 2``, non-causal: offline) convolved with the desired responses gives
   ``u_1 = clip(g · H⁺ y_d)``, then ``u_{k+1} = clip(u_k + α · H⁺ (y_d − y_k))``, each playback
   from rest — :func:`qcar_jax.twr.iterate`'s loop with a matrix kernel.

Units: drives are pan velocities [m/s] ``(n, n_inputs)``; responses and errors [G]
``(n, n_outputs)``; frequencies [Hz]. Everything is JAX (jit / vmap over α, λ, rcond, gains,
records); the full car's axes are :data:`qcar_jax.plant.CORNERS` and
:data:`qcar_jax.plant.FULL_CAR_OUTPUTS`.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax import lms_multi, twr
from qcar_jax import plant as _plant
from qcar_jax.spec.twr import window_weights
from qcar_jax.twr import playback_setup, welch_segments

__all__ = [
    "MimoFRFEstimate",
    "MimoTWRResult",
    "apply_inverse",
    "h1_estimate",
    "identify_frf",
    "inverse_gain",
    "inverse_kernel",
    "iterate",
    "relative_output_weights",
    "spectral_matrices",
]


class MimoFRFEstimate(NamedTuple):
    """H1 estimate of the FRF matrix.

    Attributes:
      freqs_hz: ``(n_f,)``, ``n_f = nperseg // 2 + 1``.
      frf: ``(n_f, n_outputs, n_inputs)`` complex H [G per (m/s)].
      coherence: ``(n_f, n_outputs)`` multiple coherence of each output with all inputs, [0, 1].
      input_spectra: ``(n_f, n_inputs, n_inputs)`` S_uu [(m/s)²/Hz].
      cross_spectra: ``(n_f, n_outputs, n_inputs)`` S_yu [G·(m/s)/Hz].
      output_psd: ``(n_f, n_outputs)`` S_yy [G²/Hz].
    """

    freqs_hz: jax.Array
    frf: jax.Array
    coherence: jax.Array
    input_spectra: jax.Array
    cross_spectra: jax.Array
    output_psd: jax.Array


def spectral_matrices(u, y, fs: float, nperseg: int, noverlap: int | None = None, window="hann",
                      detrend: bool = True):
    """Welch spectral matrices, one-sided, density scaling (as :func:`qcar_jax.twr.cross_spectra`).

    Args:
      u: ``(n, n_inputs)`` inputs. y: ``(n, n_outputs)`` outputs. fs [Hz], nperseg, noverlap
      (default ``nperseg // 2``), window, detrend: as :func:`qcar_jax.twr.cross_spectra`.

    Returns ``(freqs_hz (n_f,), S_uu (n_f, I, I), S_yu (n_f, O, I), S_yy (n_f, O))`` with
    ``S_uu[f, i, j] = E[U_i conj(U_j)]`` (= ``scipy.signal.csd(u_j, u_i)``) and
    ``S_yu[f, o, i] = E[Y_o conj(U_i)]`` (= ``csd(u_i, y_o)``).
    """
    if not (float(fs) > 0):
        raise ValueError(f"fs must be > 0 Hz, got {fs!r}")
    u, y = jnp.asarray(u), jnp.asarray(y)
    if u.ndim != 2 or y.ndim != 2 or u.shape[0] != y.shape[0]:
        raise ValueError(f"u must be (n, n_inputs) and y (n, n_outputs) with the same n, got {u.shape} and {y.shape}")
    welch_segments(u[:, :1], nperseg, noverlap)  # checks nperseg / noverlap against the record
    nperseg = int(nperseg)
    noverlap = nperseg // 2 if noverlap is None else int(noverlap)
    w_np = window_weights(window, nperseg)
    scale = np.ones(nperseg // 2 + 1) / (float(fs) * float(np.sum(w_np**2)))
    scale[1 : (nperseg + 1) // 2] *= 2.0  # one-sided: double all but DC (and Nyquist, n even)
    dtype = jnp.result_type(u.dtype, y.dtype, jnp.float32)
    suu, syu, syy = _spectral_core(u.astype(dtype), y.astype(dtype), jnp.asarray(w_np, dtype), jnp.asarray(scale, dtype),
                                   nperseg, noverlap, bool(detrend))
    freqs = jnp.asarray(np.fft.rfftfreq(nperseg, 1.0 / float(fs)), dtype)
    return freqs, suu, syu, syy


@functools.partial(jax.jit, static_argnames=("nperseg", "noverlap", "detrend"))
def _spectral_core(u, y, w, scale, nperseg, noverlap, detrend):
    us = welch_segments(u, nperseg, noverlap)  # (S, L, I)
    ys = welch_segments(y, nperseg, noverlap)  # (S, L, O)
    if detrend:
        us = us - jnp.mean(us, axis=1, keepdims=True)
        ys = ys - jnp.mean(ys, axis=1, keepdims=True)
    U = jnp.fft.rfft(us * w[None, :, None], axis=1)  # (S, n_f, I)
    Y = jnp.fft.rfft(ys * w[None, :, None], axis=1)  # (S, n_f, O)
    suu = jnp.mean(U[..., :, None] * jnp.conj(U[..., None, :]), axis=0)
    syu = jnp.mean(Y[..., :, None] * jnp.conj(U[..., None, :]), axis=0)
    syy = jnp.mean(jnp.abs(Y) ** 2, axis=0)
    return suu * scale[:, None, None], syu * scale[:, None, None], syy * scale[:, None]


def h1_estimate(u, y, fs: float, nperseg: int, noverlap: int | None = None, window="hann") -> MimoFRFEstimate:
    """H1 FRF matrix ``H = S_yu S_uu⁻¹`` per bin and the multiple coherences (pure JAX).

    Needs the inputs mutually uncorrelated enough for ``S_uu`` to be invertible in every bin
    of interest (simultaneous independent excitation; one actuator at a time also works).
    """
    f, suu, syu, syy = spectral_matrices(u, y, fs, nperseg, noverlap, window)
    frf, coh = _h1_core(suu, syu, syy)
    return MimoFRFEstimate(f, frf, coh, suu, syu, syy)


@jax.jit
def _h1_core(suu, syu, syy):
    # H S_uu = S_yu  <=>  S_uuᵀ Hᵀ = S_yuᵀ
    frf = jnp.swapaxes(jnp.linalg.solve(jnp.swapaxes(suu, -1, -2), jnp.swapaxes(syu, -1, -2)), -1, -2)
    explained = jnp.real(jnp.einsum("foi,foi->fo", frf, jnp.conj(syu)))  # (H S_uy)_oo
    tiny = jnp.finfo(syy.dtype).tiny
    return frf, jnp.clip(explained / jnp.maximum(syy, tiny), 0.0, 1.0)


def identify_frf(key, dss: _plant.StateSpace, n: int, excitation_sos, excitation_rms, nperseg: int,
                 noverlap: int | None = None, window="hann", noise_rms=0.0):
    """Excite the (simulated) rig from rest with simultaneous, mutually uncorrelated shaped noise
    on every actuator (:func:`qcar_jax.lms_multi.excitation`, RMS ``excitation_rms`` m/s each),
    add white measurement noise of RMS ``noise_rms`` [G] (scalar or per output), estimate H1.

    Returns ``(MimoFRFEstimate, u (n, n_inputs), y (n, n_outputs))``.
    """
    k_u, k_n = jax.random.split(key)
    dtype = jnp.result_type(dss.A.dtype, jnp.float32)
    u = lms_multi.excitation(k_u, n, dss.B.shape[1], excitation_sos, excitation_rms, dtype=dtype)
    y = _plant.simulate(dss, u)
    y = y + jnp.asarray(noise_rms, dtype) * jax.random.normal(k_n, y.shape, dtype=dtype)
    return h1_estimate(u, y, 1.0 / dss.dt, nperseg, noverlap, window), u, y


# --------------------------------------------------------------------------- inversion
def relative_output_weights(desired) -> np.ndarray:
    """Output weights ``1 / mean square`` of each desired channel ``(n, O)``, largest 1 (numpy):
    the least-squares inverse then weighs every channel's *relative* error alike (the quarter
    car's ``both``; the four-post study's and a full-car sweep's)."""
    w = 1.0 / np.mean(np.asarray(desired, float) ** 2, axis=0)
    return w / w.max()


def _band_mask(f, band_hz, taper_hz):
    band = jnp.asarray(band_hz, f.dtype)
    lo, hi = band[0], band[1]
    inside = (f >= lo) & (f <= hi)
    taper_hz = jnp.asarray(taper_hz, f.dtype)
    dist = jnp.maximum(lo - f, f - hi)
    t = jnp.clip(dist / jnp.maximum(taper_hz, jnp.finfo(f.dtype).tiny), 0.0, 1.0)
    roll = jnp.where(taper_hz > 0, 0.5 * (1.0 + jnp.cos(jnp.pi * t)), 0.0)
    return inside, jnp.where(inside, 1.0, roll)


def inverse_gain(frf, freqs_hz, *, weights=None, band_hz=(0.5, 100.0), regularization=1e-3, rcond=0.0,
                 taper_hz=0.0, coherence=None, min_coherence=0.0):
    """Regularised weighted pseudo-inverse of the FRF matrix per bin (the module docstring's H⁺).

    Args:
      frf: ``(n_f, n_outputs, n_inputs)`` complex. freqs_hz: ``(n_f,)``.
      weights: ``(n_outputs,)`` output weights ≥ 0 (None: all 1).
      band_hz: ``[f_lo, f_hi]``; regularization: λ / σ_peak² (≥ 0); rcond: singular values below
        ``rcond · σ_peak`` are dropped; taper_hz: raised-cosine roll-off outside the band [Hz].
      coherence: ``(n_f, n_outputs)`` or None; with ``min_coherence`` > 0, bins whose weighted
        mean coherence is below it are zeroed.

    Returns ``(n_f, n_inputs, n_outputs)`` complex: the drive correction ``U = G E`` per bin.
    All arguments may be traced.
    """
    frf = jnp.asarray(frf)
    if frf.ndim != 3:
        raise ValueError(f"frf must be (n_f, n_outputs, n_inputs), got shape {frf.shape}")
    rdt = jnp.real(frf).dtype
    w = jnp.ones((frf.shape[1],), rdt) if weights is None else jnp.asarray(weights, rdt)
    return _inverse_gain_core(frf, jnp.asarray(freqs_hz, rdt), w, jnp.asarray(band_hz, rdt), regularization, rcond,
                              taper_hz, coherence, min_coherence)


@jax.jit
def _inverse_gain_core(frf, f, w, band_hz, regularization, rcond, taper_hz, coherence, min_coherence):
    rdt = f.dtype
    sw = jnp.sqrt(w)
    U, s, Vh = jnp.linalg.svd(sw[None, :, None] * frf, full_matrices=False)  # (n_f,O,K), (n_f,K), (n_f,K,I)
    inside, mask = _band_mask(f, band_hz, taper_hz)
    peak = jnp.max(jnp.where(inside, s[:, 0], 0.0))  # σ_peak (the largest singular value in band)
    lam = jnp.asarray(regularization, rdt) * peak**2
    keep = s >= jnp.asarray(rcond, rdt) * peak
    phi = jnp.where(keep, s / jnp.maximum(s**2 + lam, jnp.finfo(rdt).tiny), 0.0)  # (n_f, K)
    if coherence is not None:
        coh = jnp.sum(w * jnp.asarray(coherence, rdt), axis=-1) / jnp.maximum(jnp.sum(w), jnp.finfo(rdt).tiny)
        mask = jnp.where(coh >= jnp.asarray(min_coherence, rdt), mask, 0.0)
    g = jnp.einsum("fki,fk,fok->fio", jnp.conj(Vh), phi, jnp.conj(U)) * sw[None, None, :]
    return g * mask[:, None, None]


# the two-sided FIR kernel (nperseg, n_inputs, n_outputs) of the gains (n_f, I, O), zero lag at
# nperseg // 2: the quarter car's, per entry (its inverse real FFT runs along the bin axis)
inverse_kernel = twr.inverse_kernel


def apply_inverse(kernel, signal):
    """Drives ``(n, n_inputs)``: ``c_i[k] = Σ_o Σ_j K_io[j + L//2] · s_o[k − j]`` (linear,
    non-causal FFT convolution of ``signal (n, n_outputs)`` with ``kernel (L, I, O)``)."""
    kernel, signal = jnp.asarray(kernel), jnp.asarray(signal)
    n, L = signal.shape[0], kernel.shape[0]
    nfft = 1 << int(math.ceil(math.log2(n + L - 1)))
    S = jnp.fft.rfft(signal, nfft, axis=0)  # (n_f, O)
    K = jnp.fft.rfft(kernel, nfft, axis=0)  # (n_f, I, O)
    full = jnp.fft.irfft(jnp.einsum("fio,fo->fi", K, S), nfft, axis=0)
    c0 = L // 2
    return full[c0 : c0 + n].astype(signal.dtype)


# --------------------------------------------------------------------------- iteration
class MimoTWRResult(NamedTuple):
    """Outcome of :func:`iterate`.

    Attributes:
      drive ``(n, I)`` the last drive played [m/s]; next_drive ``(n, I)``; response ``(n, O)``
      the last response [G]; error ``(n, O)`` desired − response; rms_error_pct ``(n_iter, O)``
      per playback and output, RMS(e)/RMS(desired)·100 over the last ``window`` samples;
      drive_rms ``(n_iter, I)``, drive_peak ``(n_iter, I)`` [m/s]; diverged ``()`` bool (error
      above ``divergence_pct`` on any output, or non-finite: the drive is then frozen).
    """

    drive: jax.Array
    next_drive: jax.Array
    response: jax.Array
    error: jax.Array
    rms_error_pct: jax.Array
    drive_rms: jax.Array
    drive_peak: jax.Array
    diverged: jax.Array


def iterate(dss: _plant.StateSpace, desired, kernel, *, alpha=1.0, n_iter: int = 8, initial_gain=1.0,
            drive_limit=jnp.inf, window: int | None = None, divergence_pct=1e3) -> MimoTWRResult:
    """Iterative drive correction on a (simulated) multi-actuator rig, from rest at every playback.

    ``u_1 = clip(g · K⋆y_d)``; for k = 1 … n_iter: play ``u_k`` → ``y_k``, ``e_k = y_d − y_k``,
    ``u_{k+1} = clip(u_k + α · K⋆e_k)``; ``K`` the inverse kernel ``(L, I, O)``, clip to
    ``±drive_limit`` [m/s] (scalar or per actuator).

    Args:
      dss: discrete plant (the rig), ``I`` inputs, ``O`` outputs. desired: ``(n, O)`` [G].
      alpha, initial_gain, drive_limit, divergence_pct: may be traced. n_iter: static.
      window: samples for the metrics (default: the whole playback).
    """
    n_out, n_in = dss.C.shape[0], dss.B.shape[1]
    desired, kernel, alpha, lim, u1, window = playback_setup(dss, desired, kernel, alpha=alpha, n_iter=n_iter,
                                                             initial_gain=initial_gain, drive_limit=drive_limit,
                                                             window=window, kernel_shape=(n_in, n_out), inverse=apply_inverse)
    n, dtype = desired.shape[0], desired.dtype
    ref = jnp.sqrt(jnp.mean(desired[-window:] ** 2, axis=0))

    def body(carry, _):
        u, _, _, _, div = carry
        y = _plant.simulate(dss, u)
        e = desired - y
        pct = 100.0 * jnp.sqrt(jnp.mean(e[-window:] ** 2, axis=0)) / ref
        div = div | ~jnp.all(jnp.isfinite(e)) | jnp.any(~(pct <= divergence_pct))
        u_next = jnp.clip(u + alpha * apply_inverse(kernel, e), -lim, lim)
        u_next = jnp.where(div | ~jnp.all(jnp.isfinite(u_next)), u, u_next)
        return (u_next, u, y, e, div), (pct, jnp.sqrt(jnp.mean(u**2, axis=0)), jnp.max(jnp.abs(u), axis=0))

    zeros = jnp.zeros((n, n_out), dtype)
    init = (u1, u1, zeros, zeros, jnp.asarray(False))
    (u_next, u_last, y, e, div), (pct, urms, upeak) = jax.lax.scan(body, init, None, length=int(n_iter))
    return MimoTWRResult(u_last, u_next, y, e, pct, urms, upeak, div)
