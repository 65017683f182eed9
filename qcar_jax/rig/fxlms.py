"""Per-sample Filtered-X LMS in plain numpy (the rig's hot path; eqs 10, 22, 23).

The same equations as :mod:`qcar_jax.fxlms` (a ``lax.scan``), one sample at a time, split
in two so the command leaves as early as possible:

* :func:`command` — ``R_k = [r_k … r_{k−N+1}]``, ``u_k = W_kᵀR_k`` clipped to ±``drive_limit``;
  the runner writes ``u_k`` (integrated to a displacement) right after;
* :func:`adapt` — filtered references ``f_{i,k} = (P̂_i ∗ r)_k`` from a ring of r,
  errors ``e_{i,k} = d_{i,k−Δ} − y_{i,k}``, and
  ``W_{k+1} = (1 − leakage·Σ_i μ_{i,k}) W_k + Σ_i μ_{i,k} s_{i,k} ε_{i,k} F_{i,k}``
  where ``ε = e`` (``fxlms``), the modified error
  ``ε_i = d_{i,k−Δ} − (y_{i,k} − (P̂_i ∗ u)_k) − W_kᵀF_{i,k}`` (``modified``), or its whitened form
  with the regressor ``V_i = A_i ∗ f_i`` (``prewhitened``; A_i from :func:`whitening_filter`).

On the rig, ``y_k`` read at tick k answers the commands up to k−1, and the identified models
include that one-sample delay (identification pairs the excitation written at tick k with
the sample read at tick k). So the rig is :func:`qcar_jax.fxlms.control` with
``dac_delay=0`` on a plant that contains the sample delay (see ``tests/test_rig_steps.py``).

Every tap line is a doubled ring buffer (each sample written at ``p`` and ``p + N``) so a
tap vector is the contiguous view ``buf[p : p + N]``. State in → state out; the arrays of the
state passed in are updated in place (the returned state shares them).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "VARIANTS",
    "FxLMSState",
    "init",
    "command",
    "adapt",
    "step",
    "run",
    "reference_signal",
    "filtered_reference",
    "whitening_filter",
    "power_envelope",
]

VARIANTS = ("fxlms", "modified", "prewhitened")


class FxLMSState(NamedTuple):
    """Controller state.

    ``weights (N,)``; ``ref (2N,)`` ring of r and ``reg (2, 2N)`` ring of the regressor
    (f_i, or v_i when prewhitened), both at ``pos``; ``mref (2L,)`` ring of r for the model
    filter and ``drive (2L,)`` ring of applied drives, at ``mpos``; ``fhist``, ``dhist``,
    ``rhist`` ``(2, 2(p+1))`` rings of f, d_Δ and y − P̂∗u for the whitening filter, at
    ``wpos``; ``models (2, L)``; ``whitening (2, p+1)`` or None; ``variant``; ``k`` samples done.
    """

    weights: np.ndarray
    ref: np.ndarray
    reg: np.ndarray
    pos: int
    mref: np.ndarray
    drive: np.ndarray
    mpos: int
    fhist: np.ndarray
    dhist: np.ndarray
    rhist: np.ndarray
    wpos: int
    models: np.ndarray
    whitening: np.ndarray | None
    variant: str
    k: int


def init(n_taps: int, models, *, variant: str = "fxlms", whitening=None, w0=None, dtype=np.float64) -> FxLMSState:
    """Zero tap lines; ``models (2, L_id)`` (copied); ``w0 (n_taps,)`` or zeros.

    ``whitening (2, p+1)`` is required for ``variant="prewhitened"`` (see :func:`whitening_filter`).
    """
    if variant not in VARIANTS:
        raise ValueError(f"control.variant must be one of {VARIANTS}, got {variant!r}")
    n = int(n_taps)
    if n < 1:
        raise ValueError(f"control.n_taps must be >= 1, got {n_taps!r}")
    models = np.array(models, dtype=dtype, copy=True)
    if models.ndim != 2 or models.shape[0] != 2 or models.shape[1] < 1:
        raise ValueError(f"models must have shape (2, L_id), got {models.shape}")
    L = models.shape[1]
    if variant == "prewhitened":
        if whitening is None:
            raise ValueError("variant 'prewhitened' needs whitening filters (2, p+1)")
        whitening = np.array(whitening, dtype=dtype, copy=True)
        if whitening.ndim != 2 or whitening.shape[0] != 2:
            raise ValueError(f"whitening must have shape (2, p+1), got {whitening.shape}")
        q = whitening.shape[1]
    else:
        whitening = None
        q = 1
    w = np.zeros(n, dtype) if w0 is None else np.array(w0, dtype=dtype, copy=True)
    if w.shape != (n,):
        raise ValueError(f"w0 must have shape ({n},), got {w.shape}")
    return FxLMSState(
        weights=w,
        ref=np.zeros(2 * n, dtype),
        reg=np.zeros((2, 2 * n), dtype),
        pos=0,
        mref=np.zeros(2 * L, dtype),
        drive=np.zeros(2 * L, dtype),
        mpos=0,
        fhist=np.zeros((2, 2 * q), dtype),
        dhist=np.zeros((2, 2 * q), dtype),
        rhist=np.zeros((2, 2 * q), dtype),
        wpos=0,
        models=models,
        whitening=whitening,
        variant=variant,
        k=0,
    )


def command(state: FxLMSState, r: float, drive_limit: float | None = None):
    """Push the reference sample r_k and compute the drive.

    Returns ``(state, u_k, clipped)``: ``u_k = W_kᵀR_k`` [m/s], clipped to ±``drive_limit``
    (``clipped`` True when it was).
    """
    n = state.weights.shape[0]
    p = state.pos - 1 if state.pos > 0 else n - 1
    ref = state.ref
    ref[p] = r
    ref[p + n] = r
    L = state.models.shape[1]
    q = state.mpos - 1 if state.mpos > 0 else L - 1
    mref = state.mref
    mref[q] = r
    mref[q + L] = r
    u = float(state.weights @ ref[p : p + n])
    clipped = False
    if drive_limit is not None and not -drive_limit <= u <= drive_limit:
        u = drive_limit if u > 0 else -drive_limit
        clipped = True
    s = state
    return tuple.__new__(FxLMSState, (s[0], s[1], s[2], p, s[4], s[5], q, s[7], s[8], s[9], s[10], s[11], s[12], s[13], s[14])), u, clipped


def adapt(state: FxLMSState, u_applied: float, y, d_delayed, mu, scale=None, leakage: float = 0.0, enabled: bool = True):
    """Filter the reference, form the errors and update the weights (after :func:`command`).

    Args:
      u_applied: the drive sent this sample (the ``u_k`` of :func:`command`) [m/s].
      y: ``(2,)`` measured [sprung, unsprung] accelerations of this sample [G].
      d_delayed: ``(2,)`` desired accelerations d_{k−Δ} [G] (0 for k < Δ).
      mu: ``(2,)`` raw steps μ_{i,k} (schedule applied).
      scale: ``(2,)`` power-normalisation factors 1/max(P_k, floor), or None.
      leakage: ≥ 0. enabled: False holds the weights (every tap line still advances).

    Returns ``(state, e)``, ``e = (e_sprung, e_unsprung) = d_{k−Δ} − y`` (the reported error).
    """
    models = state.models
    L = models.shape[1]
    q = state.mpos
    f = models @ state.mref[q : q + L]
    n = state.weights.shape[0]
    p = state.pos
    reg = state.reg
    y0, y1 = float(y[0]), float(y[1])
    d0, d1 = float(d_delayed[0]), float(d_delayed[1])
    e0, e1 = d0 - y0, d1 - y1
    variant = state.variant
    wpos = state.wpos
    if variant == "prewhitened":
        wh = state.whitening
        m = wh.shape[1]
        wpos = wpos - 1 if wpos > 0 else m - 1
        _push2(state.fhist, wpos, m, f[0], f[1])
        fh = state.fhist
        reg_k = (float(wh[0] @ fh[0, wpos : wpos + m]), float(wh[1] @ fh[1, wpos : wpos + m]))
    else:
        reg_k = f
    reg[0, p] = reg[0, p + n] = reg_k[0]
    reg[1, p] = reg[1, p + n] = reg_k[1]
    F = reg[:, p : p + n]
    w = state.weights
    if variant == "fxlms":
        ea0, ea1 = e0, e1
    else:
        drive = state.drive
        drive[q] = u_applied
        drive[q + L] = u_applied
        pred = models @ drive[q : q + L]
        r0, r1 = y0 - pred[0], y1 - pred[1]
        fw = F @ w
        if variant == "modified":
            ea0, ea1 = d0 - r0 - fw[0], d1 - r1 - fw[1]
        else:
            wh = state.whitening
            m = wh.shape[1]
            _push2(state.dhist, wpos, m, d0, d1)
            _push2(state.rhist, wpos, m, r0, r1)
            dh, rh = state.dhist, state.rhist
            w0, w1 = wh[0], wh[1]
            ea0 = float(w0 @ dh[0, wpos : wpos + m]) - float(w0 @ rh[0, wpos : wpos + m]) - fw[0]
            ea1 = float(w1 @ dh[1, wpos : wpos + m]) - float(w1 @ rh[1, wpos : wpos + m]) - fw[1]
    if enabled:
        m0, m1 = float(mu[0]), float(mu[1])
        if scale is not None:
            c0, c1 = m0 * float(scale[0]) * ea0, m1 * float(scale[1]) * ea1
        else:
            c0, c1 = m0 * ea0, m1 * ea1
        if leakage:
            w *= 1.0 - leakage * (m0 + m1)
        w += np.array((c0, c1)) @ F
    s = state
    new = tuple.__new__(FxLMSState, (s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8], s[9], wpos, s[11], s[12], s[13], s[14] + 1))
    return new, (e0, e1)


def _push2(buf, pos, m, a, b):
    buf[0, pos] = buf[0, pos + m] = a
    buf[1, pos] = buf[1, pos + m] = b


def step(state: FxLMSState, r: float, y, d_delayed, mu, *, scale=None, leakage: float = 0.0, drive_limit=None, enabled: bool = True):
    """:func:`command` then :func:`adapt`; returns ``(state, u_k, e_k (2,))``."""
    state, u, _ = command(state, r, drive_limit)
    state, e = adapt(state, u, y, d_delayed, mu, scale, leakage, enabled)
    return state, u, e


def run(desired, plant_step, models, n_taps: int, delay: int, mu, *, reference="unsprung", variant="fxlms", leakage=0.0, drive_limit=None, scale=None, mu_factor=None, whitening=None, w0=None):
    """Closed loop over a block (offline use, tests): the plant answers through ``plant_step``.

    Args:
      desired: ``(n, 2)`` G. plant_step: callable ``u -> (y_s, y_u)`` advancing the plant one
        sample; it is called *before* the command of the same sample, so the response of
        sample k answers the drives up to k−1 (the rig's timing).
      mu: ``(2,)`` raw steps. scale: ``(n, 2)`` power-normalisation factors or None.
      mu_factor: ``(n,)`` schedule multipliers or None.

    Returns ``(state, drive (n,), error (n, 2), response (n, 2))``.
    """
    desired = np.asarray(desired, dtype=float)
    n = desired.shape[0]
    r = reference_signal(desired, reference)
    state = init(n_taps, models, variant=variant, whitening=whitening, w0=w0)
    mu = np.broadcast_to(np.asarray(mu, dtype=float), (2,))
    drive = np.zeros(n)
    err = np.zeros((n, 2))
    resp = np.zeros((n, 2))
    u_prev = 0.0
    zero = np.zeros(2)
    for k in range(n):
        y = np.asarray(plant_step(u_prev), dtype=float)
        state, u, _ = command(state, r[k], drive_limit)
        dd = desired[k - delay] if k >= delay else zero
        m = mu if mu_factor is None else mu * mu_factor[k]
        state, e = adapt(state, u, y, dd, m, None if scale is None else scale[k], leakage)
        drive[k], err[k], resp[k] = u, e, y
        u_prev = u
    return state, drive, err, resp


# --------------------------------------------------------------------------- offline helpers (numpy)


def reference_signal(desired, reference="unsprung") -> np.ndarray:
    """The controller input r ``(n,)`` from ``desired (n, 2)``: ``"unsprung"``, ``"sprung"`` or
    ``[w_sprung, w_unsprung]`` (r = desired @ w)."""
    desired = np.asarray(desired, dtype=float)
    if isinstance(reference, str):
        if reference == "unsprung":
            return desired[:, 1].copy()
        if reference == "sprung":
            return desired[:, 0].copy()
        raise ValueError(f"control.reference must be 'unsprung', 'sprung' or [w_sprung, w_unsprung], got {reference!r}")
    w = np.asarray(reference, dtype=float)
    if w.shape != (2,):
        raise ValueError(f"control.reference weights must have shape (2,), got {w.shape}")
    return desired @ w


def filtered_reference(r, models) -> np.ndarray:
    """``f_i = P̂_i ∗ r`` ``(n, 2)`` (causal FIR, zero initial state; FFT convolution)."""
    import scipy.signal

    r = np.asarray(r, dtype=float)
    models = np.asarray(models, dtype=float)
    n = r.shape[0]
    return np.stack([scipy.signal.fftconvolve(r, models[i])[:n] for i in range(2)], axis=1)


def whitening_filter(f, order: int = 16, loading: float = 1e-3) -> np.ndarray:
    """Prediction-error filter ``(order + 1,)`` whitening ``f (n,)``, scaled to keep its power
    (the same construction as :func:`qcar_jax.fxlms.whitening_filter`)."""
    import scipy.signal

    f = np.asarray(f, dtype=float)
    n = f.shape[0]
    lags = np.array([f[: n - m] @ f[m:] for m in range(order + 1)]) / n
    tiny = np.finfo(float).tiny
    col = lags[:order].copy()
    col[0] = lags[0] * (1.0 + loading) + tiny
    idx = np.abs(np.arange(order)[:, None] - np.arange(order)[None, :])
    c = np.linalg.solve(col[idx], lags[1 : order + 1])
    a = np.concatenate([[1.0], -c])
    v = scipy.signal.lfilter(a, [1.0], f)
    gain = np.sqrt(np.mean(f**2) / (np.mean(v**2) + tiny))
    return a * gain


def power_envelope(x, fs: float, cutoff_hz: float = 0.3, order: int = 2) -> np.ndarray:
    """Squared signal low-passed by a causal Butterworth (zero initial state), along axis 0."""
    import scipy.signal

    sos = scipy.signal.butter(int(order), float(cutoff_hz), fs=fs, output="sos")
    return scipy.signal.sosfilt(sos, np.asarray(x, dtype=float) ** 2, axis=0)
