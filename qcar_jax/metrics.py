"""Convergence and quality metrics for identification and control runs.

Time-series metrics work on ``(n,)`` (→ scalar) or ``(n, c)`` (→ ``(c,)``, per column, e.g.
[sprung, unsprung]) and are ``jnp`` functions (jit/vmap-able; ``window`` and ``fs`` static):

* :func:`rms_error_pct` — RMS(e)/RMS(signal)·100 over the last ``window`` samples (§6.3.3);
* :func:`db_reduction` — signal power envelope over error power envelope in dB (§5.2.3);
* :func:`convergence_time_s` — first time after which the windowed error power stays within
  ``tol_db`` of its final value;
* :func:`time_to_reduction_s` — first time after which the windowed reduction stays ≥ N dB;
* :func:`diverged` — non-finite, or final error power above the signal's.

Frequency-domain and least-squares metrics are eager numpy (post-processing):

* :func:`fir_frequency_response`, :func:`inverse_quality` (controller ∗ plant / delay and its
  ±1 dB band, Fig 5-23);
* :func:`wiener_bound` / :func:`wiener_control` — the least-squares optimal *fixed* FIR of
  the same length (and delay) on the same data: no time-invariant filter of that length does
  better on that window. (A running LMS a-priori error can dip below it when the filter is
  too short for the plant: fast adaptation then tracks the truncated tail — a "non-Wiener"
  effect; the frozen final weights never beat it.)
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax import signals
from qcar_jax.types import Columns, Models, PathSignals, PathWeights, PerColumn, Weights

if TYPE_CHECKING:
    from qcar_jax.plant import StateSpace

__all__ = [
    "rms_error_pct",
    "db_reduction",
    "convergence_time_s",
    "time_to_reduction_s",
    "diverged",
    "fir_frequency_response",
    "InverseQuality",
    "inverse_quality",
    "WienerResult",
    "wiener_bound",
    "WienerControl",
    "wiener_control",
]


def _last(a, window):
    n = a.shape[0]
    w = n if window is None else max(1, min(int(window), n))
    return a[n - w :]


def _check_pair(error, signal, names=("error", "signal")):
    e = jnp.asarray(error)
    s = jnp.asarray(signal)
    if e.shape != s.shape:
        raise ValueError(
            f"{names[0]} and {names[1]} must have the same shape, got {e.shape} and {s.shape}"
        )
    if e.ndim not in (1, 2) or e.shape[0] < 1:
        raise ValueError(
            f"{names[0]} must be (n,) or (n, channels) with n >= 1, got shape {e.shape}"
        )
    return e, s


def _check_window(window):
    if window is not None and (
        isinstance(window, bool) or int(window) != window or int(window) < 1
    ):
        raise ValueError(f"window must be None or an integer >= 1 (samples), got {window!r}")


# --------------------------------------------------------------------------- time series
def rms_error_pct(error: Columns, response: Columns, window: int | None = 10000) -> PerColumn:
    """``100 · RMS(error) / RMS(response)`` over the last ``window`` samples (all when None or
    when the record is shorter). ``response`` is the reference signal (the desired or the
    measured response). ``(n,)`` → scalar, ``(n, c)`` → ``(c,)``."""
    _check_window(window)
    e, s = _check_pair(error, response, ("error", "response"))
    return _rms_error_pct(e, s, None if window is None else int(window))


@functools.partial(jax.jit, static_argnames=("window",))
def _rms_error_pct(e, s, window):
    pe = jnp.mean(_last(e, window) ** 2, axis=0)
    ps = jnp.mean(_last(s, window) ** 2, axis=0)
    return 100.0 * jnp.sqrt(pe / ps)


def db_reduction(
    error: Columns,
    signal: Columns,
    fs: float = 1000.0,
    window: int | None = 10000,
    cutoff_hz: float = 0.3,
    order: int = 2,
) -> PerColumn:
    """Error-power reduction in dB: ``10·log10(mean P_signal / mean P_error)`` over the last
    ``window`` samples, P the power envelopes (square low-passed by an ``order``-pole
    Butterworth at ``cutoff_hz``; 2-pole 0.3 Hz as §5.2.3, 4th-order 0.1 Hz on the rig).
    For stationary signals ≈ ``−20·log10(rms_error_pct/100)``."""
    _check_window(window)
    e, s = _check_pair(error, signal)
    pe = jnp.mean(_last(signals.power_envelope(e, fs, cutoff_hz, order), window), axis=0)
    ps = jnp.mean(_last(signals.power_envelope(s, fs, cutoff_hz, order), window), axis=0)
    return 10.0 * jnp.log10(ps / pe)


def convergence_time_s(
    error: Columns,
    fs: float = 1000.0,
    *,
    window_s: float = 5.0,
    final_window: int | None = 10000,
    tol_db: float = 3.0,
    block_s: float = 0.1,
) -> PerColumn:
    """Seconds until the error has converged: the first time after which the windowed error
    power stays within ``±tol_db`` of its final value.

    The windowed power is the mean of e² over a centred window of ``window_s`` seconds,
    evaluated every ``block_s`` seconds (the time resolution); the final value is the mean
    of e² over the last ``final_window`` samples. Returns 0 when it is within tolerance from
    the start. ``(n,)`` → scalar, ``(n, c)`` → ``(c,)``. Needs n ≥ window_s·fs. The 5 s default
    keeps the stationary fluctuation of a converged, low-frequency error (the sprung path's
    5 Hz tail) well inside ±3 dB; with 2 s windows a long record always shows some excursion.
    """
    e = jnp.asarray(error)
    if e.ndim not in (1, 2):
        raise ValueError(f"error must be (n,) or (n, channels), got shape {e.shape}")
    _check_window(final_window)
    smooth, half, block = _windowed_power(e, fs, window_s, block_s)
    final = jnp.mean(_last(e, final_window) ** 2, axis=0)
    bad = ~(jnp.abs(10.0 * jnp.log10(smooth / final)) <= tol_db)
    return _settled_time(bad, half, block, fs)


def _windowed_power(a, fs, window_s, block_s):
    """Centred moving mean of a² over ``window_s``, sampled every ``block_s``: ``(values, half,
    block)`` with values[j] centred on block j + half."""
    block = max(1, int(round(block_s * fs)))
    half = max(1, int(round(window_s * fs / block / 2)))
    n_blocks = a.shape[0] // block
    if n_blocks < 2 * half + 1:
        raise ValueError(
            f"error is too short ({a.shape[0]} samples) for window_s={window_s} s at fs={fs} Hz"
        )
    a2 = jnp.reshape(a[: n_blocks * block] ** 2, (n_blocks, block) + a.shape[1:]).mean(axis=1)
    kernel = jnp.ones((2 * half + 1,), a2.dtype) / (2 * half + 1)
    conv = lambda c: jnp.convolve(c, kernel, mode="valid")  # noqa: E731
    smooth = conv(a2) if a2.ndim == 1 else jax.vmap(conv, in_axes=1, out_axes=1)(a2)
    return smooth, half, block


def _settled_time(bad, half, block, fs):
    idx = jnp.arange(bad.shape[0]).reshape((-1,) + (1,) * (bad.ndim - 1))
    last_bad = jnp.max(jnp.where(bad, idx, -1), axis=0)
    # values[j] is centred on block j + half; settled from the next block on
    return jnp.where(last_bad < 0, 0, last_bad + half + 1) * (block / fs)


def time_to_reduction_s(
    error: Columns,
    signal: Columns,
    fs: float = 1000.0,
    db: float = 20.0,
    *,
    window_s: float = 2.0,
    block_s: float = 0.1,
) -> PerColumn:
    """Seconds until the error-power reduction ``10·log10(P_signal/P_error)`` (both as centred
    ``window_s`` means, every ``block_s``) reaches ``db`` and stays there to the end (NaN if it
    never does). 10 dB is "acceptable", 20 dB "excellent" (§5.2.3)."""
    e, s = _check_pair(error, signal)
    pe, half, block = _windowed_power(e, fs, window_s, block_s)
    ps, _, _ = _windowed_power(s, fs, window_s, block_s)
    bad = ~(10.0 * jnp.log10(ps / pe) >= db)
    t = _settled_time(bad, half, block, fs)
    return jnp.where(bad[-1], jnp.nan, t)


def diverged(error: Columns, signal: Columns, window: int | None = 10000) -> PerColumn:
    """True where the adaptation diverged: any non-finite error, or mean error power over the
    last ``window`` samples above the signal's power there. ``(n,)`` → scalar bool, ``(n, c)``
    → ``(c,)``. Never raises on non-finite data."""
    e, s = _check_pair(error, signal)
    return _diverged(e, s, None if window is None else int(window))


@functools.partial(jax.jit, static_argnames=("window",))
def _diverged(e, s, window):
    bad = ~jnp.all(jnp.isfinite(e), axis=0)
    pe = jnp.mean(_last(e, window) ** 2, axis=0)
    ps = jnp.mean(_last(s, window) ** 2, axis=0)
    return bad | ~(pe <= ps)


# --------------------------------------------------------------------------- frequency domain
def fir_frequency_response(weights: Weights | PathWeights, freqs_hz, fs: float = 1000.0) -> np.ndarray:
    """``H(f) = Σ_l w_l e^{−j2πfl/fs}``: ``weights (L,)`` → ``(n_f,)``, ``(c, L)`` → ``(n_f, c)``."""
    w = np.asarray(weights)
    f = np.asarray(freqs_hz, float)
    if w.ndim not in (1, 2) or w.shape[-1] < 1:
        raise ValueError(f"weights must be (L,) or (channels, L), got shape {w.shape}")
    if f.ndim != 1:
        raise ValueError(f"freqs_hz must be 1-D, got shape {f.shape}")
    E = np.exp(-2j * np.pi * np.outer(f, np.arange(w.shape[-1])) / fs)
    return E @ w if w.ndim == 1 else E @ w.T


class InverseQuality(NamedTuple):
    """Controller ∗ plant divided by the delay, ``G(f) = W(f)·P(f)·e^{+j2πfΔ/fs}``.

    ``freqs_hz (n_f,)``, ``response (n_f,)`` complex, ``magnitude_db``, ``phase_deg`` (n_f,),
    ``band_hz`` (lo, hi) — the widest (in octaves) contiguous band with |20·log10|G|| ≤ tol
    (NaN, NaN when none), ``max_abs_phase_deg_in_band``.
    """

    freqs_hz: np.ndarray
    response: np.ndarray
    magnitude_db: np.ndarray
    phase_deg: np.ndarray
    band_hz: tuple
    max_abs_phase_deg_in_band: float


_PATHS = {"sprung": 0, "unsprung": 1}


def inverse_quality(
    controller: Weights,
    plant: StateSpace | Models | Weights,
    delay,
    fs: float = 1000.0,
    *,
    freqs_hz=None,
    path="unsprung",
    tol_db: float = 1.0,
) -> InverseQuality:
    """How well ``controller`` inverts ``plant`` (Fig 5-23).

    Args:
      controller: ``(N,)`` FIR controller weights.
      plant: a :class:`~qcar_jax.plant.StateSpace` (continuous or discrete) or FIR model(s)
        ``(2, L)`` / ``(L,)``.
      delay: Δ in samples. path: ``"sprung"``, ``"unsprung"`` or 0/1 (the plant output).
      freqs_hz: evaluation grid (default 1000 log points 0.5 Hz … 0.45·fs).
      tol_db: half-width of the band around 0 dB.
    """
    from qcar_jax.plant import StateSpace, frequency_response

    w = np.asarray(controller, float)
    if w.ndim != 1 or w.shape[0] < 1:
        raise ValueError(f"controller must be (N,), got shape {w.shape}")
    if not (np.ndim(delay) == 0 and float(delay) >= 0):
        raise ValueError(f"delay must be a number of samples >= 0, got {delay!r}")
    j = _PATHS.get(path, path)
    if j not in (0, 1):
        raise ValueError(f"path must be 'sprung', 'unsprung', 0 or 1, got {path!r}")
    f = np.geomspace(0.5, 0.45 * fs, 1000) if freqs_hz is None else np.asarray(freqs_hz, float)
    if isinstance(plant, StateSpace):
        hp = np.asarray(frequency_response(plant, jnp.asarray(f)))[:, j]
    else:
        m = np.asarray(plant, float)
        if m.ndim == 2 and m.shape[0] == 2:
            m = m[j]
        if m.ndim != 1:
            raise ValueError(
                f"plant must be a StateSpace or FIR model(s) (2, L) / (L,), got shape {m.shape}"
            )
        hp = fir_frequency_response(m, f, fs)
    g = fir_frequency_response(w, f, fs) * hp * np.exp(2j * np.pi * f * float(delay) / fs)
    mag = 20 * np.log10(np.maximum(np.abs(g), 1e-300))
    phase = np.degrees(np.angle(g))
    ok = np.abs(mag) <= tol_db
    best, best_width = None, -1.0
    i = 0
    while i < len(f):
        if ok[i]:
            k = i
            while k + 1 < len(f) and ok[k + 1]:
                k += 1
            width = np.log2(f[k] / f[i]) if k > i else 0.0
            if width > best_width:
                best, best_width = (i, k), width
            i = k + 1
        else:
            i += 1
    if best is None:
        return InverseQuality(f, g, mag, phase, (float("nan"), float("nan")), float("nan"))
    lo, hi = best
    return InverseQuality(
        f, g, mag, phase, (float(f[lo]), float(f[hi])), float(np.max(np.abs(phase[lo : hi + 1])))
    )


# --------------------------------------------------------------------------- Wiener floors
def _lagged_gram(x, n_taps, start, stop):
    """Exact Σ_{k=start}^{stop−1} X_k X_kᵀ with X_k = [x_k … x_{k−L+1}], x = 0 before 0."""
    L = n_taps
    xp = np.concatenate([np.zeros(L), x])  # x_m = xp[m + L]
    seg = x[start:stop]
    row = np.array([seg @ xp[start - j + L : stop - j + L] for j in range(L)])
    a = xp[start - 1 - np.arange(L) + L]
    b = xp[stop - 1 - np.arange(L) + L]
    corr = np.outer(a, a) - np.outer(b, b)
    G = np.empty((L, L))
    G[0] = row
    for i in range(1, L):
        G[i, i:] = G[i - 1, i - 1 : -1] + corr[i - 1, i - 1 : -1]
    iu = np.triu_indices(L, 1)
    G[(iu[1], iu[0])] = G[iu]
    return G


def _lagged_cross(x, d, n_taps, start, stop):
    """Σ_{k=start}^{stop−1} d_k X_k  ``(n_taps,)``."""
    L = n_taps
    xp = np.concatenate([np.zeros(L), x])
    seg = d[start:stop]
    return np.array([seg @ xp[start - j + L : stop - j + L] for j in range(L)])


_EXPLICIT_MAX = 4e7  # entries of an explicit regression matrix we are willing to build


def _regression_rows(x, n_taps, start, stop):
    """Rows X_k (k = start…stop−1) of the regression matrix, ``(stop − start, n_taps)``."""
    from numpy.lib.stride_tricks import sliding_window_view

    xp = np.concatenate([np.zeros(n_taps - 1), x[:stop]])
    return sliding_window_view(xp[start:], n_taps)[:, ::-1]


def _ls_parts(x, d, n_taps, start, stop):
    """Least-squares pieces of one regression over k in [start, stop): ``(R, Qᵀd, ‖d‖²)``.

    Explicit Householder QR of the regression matrix when it is small enough (full precision),
    else the exact normal equations' Cholesky-like factor via eigh (condition number squared;
    fine for all but the sharpest spectra).
    """
    b = d[start:stop]
    if (stop - start) * n_taps <= _EXPLICIT_MAX:
        Q, R = np.linalg.qr(_regression_rows(x, n_taps, start, stop))
        return R, Q.T @ b, float(b @ b)
    G = _lagged_gram(x, n_taps, start, stop)
    p = _lagged_cross(x, d, n_taps, start, stop)
    lam, V = np.linalg.eigh(G)
    lam = np.maximum(lam, 0.0)
    R = np.sqrt(lam)[:, None] * V.T  # RᵀR = G
    keep = lam > 1e-300
    qtb = np.zeros_like(lam)
    qtb[keep] = (V.T @ p)[keep] / np.sqrt(lam[keep])  # Rᵀ(qtb) = p on the range of G
    return R, qtb, float(b @ b)


def _ls_solve(parts, weights):
    """min_W Σ_i c_i ‖R_i W − (Qᵀd)_i‖² (equivalently Σ_i c_i Σ_k (d_{i,k} − WᵀX_{i,k})²)."""
    A = np.concatenate([np.sqrt(c) * R for (R, _, _), c in zip(parts, weights)])
    b = np.concatenate([np.sqrt(c) * q for (_, q, _), c in zip(parts, weights)])
    return np.linalg.lstsq(A, b, rcond=None)[0]


def _fir(w, x):
    return np.convolve(x, w)[: x.shape[0]]


class WienerResult(NamedTuple):
    """Least-squares optimal fixed FIR on a window.

    ``weights (L,)`` [``(c, L)``], ``error (n,)`` [``(n, c)``] of that filter over the whole
    record, ``rms_error_pct`` and ``db_reduction`` (= −20·log10(rms%/100)) over the window.
    """

    weights: np.ndarray
    error: np.ndarray
    rms_error_pct: np.ndarray
    db_reduction: np.ndarray


def wiener_bound(x: Columns, d: Columns, n_taps: int, *, window: int | None = 10000) -> WienerResult:
    """The floor for an FIR of ``n_taps`` mapping ``x`` to ``d`` on the last ``window`` samples.

    Solves ``min_W Σ_{k in window} (d_k − WᵀX_k)²`` exactly (X_k newest first with the true
    history before the window, zeros before sample 0), in float64 numpy.

    Args:
      x: ``(n,)`` regressor, or ``(n, c)`` one regressor per column of ``d``.
      d: ``(n,)`` or ``(n, c)`` target(s).
      n_taps: filter length L. window: samples at the end (None = all).
    """
    from qcar_jax.checks import check_n_taps

    L = check_n_taps(n_taps)
    _check_window(window)
    x = np.asarray(x, float)
    d = np.asarray(d, float)
    if x.ndim not in (1, 2) or d.ndim not in (1, 2) or x.shape[0] != d.shape[0]:
        raise ValueError(
            f"x and d must be (n,) or (n, c) with the same n, got {x.shape} and {d.shape}"
        )
    if x.ndim == 2 and (d.ndim != 2 or x.shape[1] != d.shape[1]):
        raise ValueError(f"a 2-D x needs d of the same shape, got {x.shape} and {d.shape}")
    single = d.ndim == 1
    D = d[:, None] if single else d
    X = np.repeat(x[:, None], D.shape[1], axis=1) if x.ndim == 1 else x
    n = D.shape[0]
    start = 0 if window is None else max(0, n - int(window))
    ws, es = [], []
    for c in range(D.shape[1]):
        w = _ls_solve([_ls_parts(X[:, c], D[:, c], L, start, n)], [1.0])
        ws.append(w)
        es.append(D[:, c] - _fir(w, X[:, c]))
    W = np.stack(ws)
    E = np.stack(es, axis=1)
    pct = 100 * np.sqrt(np.mean(E[start:] ** 2, axis=0) / np.mean(D[start:] ** 2, axis=0))
    db = -20 * np.log10(pct / 100)
    if single:
        return WienerResult(W[0], E[:, 0], pct[0], db[0])
    return WienerResult(W, E, pct, db)


class WienerControl(NamedTuple):
    """Control floors: ``per_path`` — each path's own optimal controller (:class:`WienerResult`,
    weights ``(2, N)``; the lower bound for that path's error); ``joint`` — the single
    controller minimising Σ_i c_i·Σ_k e_{i,k}² (``path_weights`` c, e.g. the raw μ of eq 23,
    whose fixed point it is with exact models), or None; ``regressor (n, 2)`` g_i = P_i ∗ r."""

    per_path: WienerResult
    joint: WienerResult | None
    regressor: np.ndarray


def wiener_control(
    desired: PathSignals,
    plant: StateSpace,
    n_taps: int,
    delay: int,
    *,
    reference="unsprung",
    window: int | None = 10000,
    dac_delay: int = 0,
    path_weights=None,
) -> WienerControl:
    """The floor for an ``n_taps`` FIR controller with delay Δ on the *true* plant.

    With a fixed W the loop error is ``e_i = d_{i,·−Δ} − P_i ∗ W ∗ r = d_{i,·−Δ} − W ∗ g_i``,
    ``g_i = P_i ∗ r`` (the plant's response to the reference, after ``dac_delay``), so the
    optimal controller is a Wiener filter from g_i to the delayed desired signal.

    Args: as :func:`qcar_jax.fxlms.control` (``plant`` a discrete StateSpace), plus
      ``window`` (samples at the end) and ``path_weights (2,)`` for the joint solution.
    """
    import scipy.signal

    from qcar_jax.checks import check_n_taps

    L = check_n_taps(n_taps)
    des = np.asarray(desired, float)
    if des.ndim != 2 or des.shape[1] != 2:
        raise ValueError(f"desired must have shape (n, 2), got {des.shape}")
    if int(delay) != delay or delay < 0:
        raise ValueError(f"delay must be an integer >= 0, got {delay!r}")
    if getattr(plant, "dt", None) is None:
        raise ValueError("plant must be a discrete StateSpace (dt set)")
    if isinstance(reference, str):
        if reference not in _PATHS:
            raise ValueError(
                f"reference must be 'unsprung', 'sprung', a (2,) weight or an (n,) array, got {reference!r}"
            )
        r = des[:, _PATHS[reference]]
    else:
        ref = np.asarray(reference, float)
        if ref.shape == (2,) and des.shape[0] != 2:
            r = des @ ref
        elif ref.shape == (des.shape[0],):
            r = ref
        else:
            raise ValueError(
                f"reference must be 'unsprung', 'sprung', a (2,) weight or an (n,) array, got shape {ref.shape}"
            )
    r_in = np.concatenate([np.zeros(dac_delay), r[: len(r) - dac_delay]]) if dac_delay else r
    num, den = scipy.signal.ss2tf(*(np.asarray(m, float) for m in plant.matrices))
    g = np.stack([scipy.signal.lfilter(num[i], den, r_in) for i in range(2)], axis=1)
    d_del = np.zeros_like(des)
    d_del[int(delay) :] = des[: des.shape[0] - int(delay)]
    n = des.shape[0]
    start = 0 if window is None else max(0, n - int(window))
    parts = [_ls_parts(g[:, i], d_del[:, i], L, start, n) for i in range(2)]

    def result(w_per_path):
        E = np.stack([d_del[:, i] - _fir(w_per_path[i], g[:, i]) for i in range(2)], axis=1)
        pct = 100 * np.sqrt(np.mean(E[start:] ** 2, axis=0) / np.mean(d_del[start:] ** 2, axis=0))
        return E, pct, -20 * np.log10(pct / 100)

    W = np.stack([_ls_solve([parts[i]], [1.0]) for i in range(2)])
    E, pct, db = result(W)
    per = WienerResult(W, E, pct, db)
    joint = None
    if path_weights is not None:
        c = np.broadcast_to(np.asarray(path_weights, float), (2,))
        w = _ls_solve(parts, list(c))
        E, pct, db = result([w, w])
        joint = WienerResult(w, E, pct, db)
    return WienerControl(per, joint, g)
