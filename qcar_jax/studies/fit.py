"""Physical-parameter fitting of the quarter car to recorded data, and ``qcar fit-plant``.

Beyond the thesis (whose identification is FIR-only): fit m_s, m_u, k_s, k_u, c_s of
:class:`qcar_jax.plant.QuarterCarParams` to a recorded road-velocity input ``u`` [m/s] and
the two measured accelerations ``y`` [G], by gradient descent (optax L-BFGS) on the
output error of :func:`qcar_jax.plant.simulate`, through log-parameters so every
parameter stays positive. The starting point comes from the data's H1 frequency-response
estimate by a linear (Levy / Sanathanan–Koerner) rational fit of the model's structure.

**Identifiability.** With a prescribed road *motion* as input and *accelerations* as
outputs, multiplying all five parameters by one factor α leaves the equations of motion
(m_s z̈ = −k_s(z−y) − c_s(ż−ẏ), m_u ÿ = k_s(z−y) + c_s(ż−ẏ) − k_u(y−x_in)) unchanged: the
data determine only four combinations,

    k_s/m_s [1/s²],  c_s/m_s [1/s],  m_u/m_s [-],  k_u/m_s [1/s²]

(the Jacobian of the FRF w.r.t. the five log-parameters has rank 4; its null vector is
(1, 1, 1, 1, 1)/√5, checked in ``tests/test_fit.py``). One scale must be fixed from outside
the data. The default fixes the corner mass m_s + m_u (what a wheel scale measures) to the
thesis' 630 lb = 285.76 kg; ``fix=("m_s", value)`` etc. fixes another one instead.
"""

from __future__ import annotations

import csv
import functools
import io
import math
import os
from typing import NamedTuple

import numpy as np

from qcar_jax.common.plant_numpy import G, LB_KG

PARAM_NAMES = ("m_s", "m_u", "k_s", "k_u", "c_s")
FIX_NAMES = PARAM_NAMES + ("total_mass",)
CSV_HEADER = ("time_s", "road_velocity_m_s", "sprung_g", "unsprung_g")
THESIS_CORNER_MASS_KG = (540.0 + 90.0) * LB_KG  # §3.6: corner weight 630 lb

__all__ = [
    "FitResult",
    "Recording",
    "fit_plant",
    "h1_estimate",
    "identifiable_ratios",
    "initial_guess",
    "load_csv",
    "load_recording",
    "output_error_loss",
    "params_from_log",
]


# --------------------------------------------------------------------------- data


class Recording(NamedTuple):
    """A recorded test: ``road_velocity_m_s`` ``(n,)`` [m/s], ``accel_g`` ``(n, 2)``
    [sprung, unsprung] in G, sample rate ``fs`` [Hz], ``source`` (path, for reports)."""

    road_velocity_m_s: np.ndarray
    accel_g: np.ndarray
    fs: float
    source: str


def _fs_from_time(t: np.ndarray, where: str) -> float:
    if t.size < 2:
        raise ValueError(f"{where}: need at least 2 samples, got {t.size}")
    dt = np.diff(t)
    med = float(np.median(dt))
    if not med > 0:
        raise ValueError(f"{where}: column time_s must increase, median step is {med!r}")
    if np.max(np.abs(dt - med)) > 1e-3 * med + 1e-9:
        k = int(np.argmax(np.abs(dt - med)))
        raise ValueError(
            f"{where}: column time_s must be uniformly sampled; step at row {k + 2} is "
            f"{dt[k]!r} s, median {med!r} s"
        )
    fs = 1.0 / med
    return float(round(fs)) if abs(fs - round(fs)) < 1e-6 * fs else fs  # 1000.0000000001 -> 1000


def load_csv(path) -> Recording:
    """Read a CSV with the header ``time_s,road_velocity_m_s,sprung_g,unsprung_g``.

    The sample rate is 1 / (median step of ``time_s``); the steps must be uniform to 0.1 %.
    """
    from qcar_jax.common.io import MAX_CSV_BYTES, read_text_bounded

    path = os.fspath(path)
    text = read_text_bounded(path, max_bytes=MAX_CSV_BYTES, what="CSV file")  # UTF-8; a byte-order mark is fine
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = tuple(h.strip() for h in next(reader))
    except StopIteration:
        raise ValueError(f"{path}: empty file; expected the header {','.join(CSV_HEADER)}") from None
    except csv.Error as exc:
        raise ValueError(f"{path}: not a CSV table ({exc})") from None
    if header != CSV_HEADER:  # (the file's own text is not echoed)
        which = (f"field {next(j for j, (a, b) in enumerate(zip(header, CSV_HEADER), 1) if a != b)} differs"
                 if len(header) == len(CSV_HEADER) else f"it has {len(header)} fields")
        raise ValueError(f"{path}: header must be {','.join(CSV_HEADER)} ({which})")
    rows = []
    try:
        for i, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != 4:
                raise ValueError(f"{path}: row {i} has {len(row)} fields, expected 4 ({','.join(CSV_HEADER)})")
            for j, c in enumerate(row, 1):
                try:
                    float(c)
                except ValueError:
                    raise ValueError(f"{path}: row {i}, field {j} ({CSV_HEADER[j - 1]}) is not a number") from None
            rows.append([float(c) for c in row])
    except csv.Error as exc:
        raise ValueError(f"{path}: not a CSV table ({exc})") from None
    data = np.asarray(rows, dtype=float).reshape(-1, 4)
    for j, name in enumerate(CSV_HEADER):
        bad = ~np.isfinite(data[:, j])
        if bad.any():
            raise ValueError(f"{path}: column {name} has a non-finite value at row {int(np.argmax(bad)) + 2}")
    fs = _fs_from_time(data[:, 0], path)
    return Recording(data[:, 1].copy(), data[:, 2:4].copy(), fs, path)


def write_csv(path, rec: Recording) -> None:
    """Write ``rec`` in the :func:`load_csv` format (atomically)."""
    from qcar_jax.common.io import atomic_path

    n = rec.road_velocity_m_s.shape[0]
    t = np.arange(n) / rec.fs
    table = np.column_stack([t, rec.road_velocity_m_s, rec.accel_g])
    with atomic_path(path) as tmp:
        np.savetxt(tmp, table, delimiter=",", header=",".join(CSV_HEADER), comments="", fmt="%.10g")


def load_recording(path, *, input_delay: int | None = None, states=("identify",)) -> Recording:
    """A CSV (see :func:`load_csv`) or a rig log (file or run folder, see :func:`load_rig_log`).

    ``input_delay``: samples by which the accelerations lag the input column (default 0 for
    a CSV, 1 for a rig log); the returned input is shifted so that both are aligned.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"DATA {path!r} does not exist")
    if not (os.path.isfile(path) or os.path.isdir(path)):
        raise ValueError(f"DATA {path!r} is not a regular file (a device, FIFO or socket) or a rig-log folder")
    if os.path.isfile(path) and path.lower().endswith(".csv"):
        rec = load_csv(path)
        return _shift_input(rec, input_delay or 0)
    return load_rig_log(path, input_delay=1 if input_delay is None else input_delay, states=states)


def _shift_input(rec: Recording, delay: int) -> Recording:
    if delay < 0:
        raise ValueError(f"input_delay must be >= 0 samples, got {delay}")
    if delay == 0:
        return rec
    u = np.concatenate([np.zeros(delay), rec.road_velocity_m_s[:-delay]])
    return rec._replace(road_velocity_m_s=u)


def load_rig_log(path, *, input_delay: int = 1, states=("identify",)) -> Recording:
    """A rig log (``qcar_jax.rig.log``, read with its :func:`read_log`) as a Recording.

    The road velocity the actuator received is the derivative of the logged displacement
    command, ``v_k = (x_k − x_{k−1})·fs`` (clipping and the drift-removing integrator
    included). The sample read at tick k answers the command written at tick k − 1
    (``input_delay=1``, the rig protocol), so v is delayed by that much to align it with the
    accelerations. Rows whose state is in ``states`` are kept (default: the identification
    phase; all rows when none is in those states); of these, the longest run of consecutive
    sample numbers without lost samples is used.
    """
    from qcar_jax.rig import log as rig_log

    try:
        ld = rig_log.read_log(path)
    except ValueError as exc:
        raise ValueError(f"DATA {os.fspath(path)!r}: neither a .csv file nor a rig log ({exc})") from None
    where = f"DATA {os.fspath(path)!r}"
    need = ("seq", "state", "sprung_g", "unsprung_g", "displacement_m", "lost")
    missing = [c for c in need if c not in ld.columns]
    if missing:
        raise ValueError(f"{where}: the rig log lacks the columns {missing}")
    fs = float(ld.header.get("fs", 0.0))
    if not fs > 0:
        raise ValueError(f"{where}: the rig log header has no sample rate fs")
    if ld.data.shape[0] < 2:
        raise ValueError(f"{where}: the rig log holds {ld.data.shape[0]} rows")
    disp = ld.column("displacement_m")
    v = np.diff(disp, prepend=0.0) * fs
    if input_delay < 0:
        raise ValueError(f"input_delay must be >= 0 samples, got {input_delay}")
    if input_delay:
        v = np.concatenate([np.zeros(input_delay), v[:-input_delay]])
    names = list(ld.header.get("states", rig_log.STATES))
    bad = [s for s in states if s not in names]
    if bad:
        raise ValueError(f"states must be among {names}, got {bad}")
    codes = [names.index(s) for s in states]
    keep = np.isin(ld.column("state"), codes)
    if not keep.any():
        keep = np.ones(ld.data.shape[0], bool)
    seq = ld.column("seq")
    ok = keep & (ld.column("lost") == 0)
    # longest run of consecutive kept samples: segments split where seq jumps or a row is dropped
    brk = np.concatenate([[True], (np.diff(seq) != 1) | ~ok[1:] | ~ok[:-1]])
    seg = np.cumsum(brk) - 1
    lengths = np.bincount(seg[ok], minlength=seg[-1] + 1) if ok.any() else np.zeros(1, int)
    top = int(np.argmax(lengths))
    best_len = int(lengths[top])
    best = int(np.flatnonzero(seg == top)[0]) if best_len else 0
    if best_len < 16:
        raise ValueError(f"{where}: no usable stretch of consecutive samples in states {list(states)}")
    sl = slice(best, best + best_len)
    acc = np.column_stack([ld.column("sprung_g")[sl], ld.column("unsprung_g")[sl]])
    if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(v[sl]))):
        raise ValueError(f"{where}: non-finite samples in the selected stretch")
    return Recording(v[sl].copy(), acc, fs, os.fspath(path))


# --------------------------------------------------------------------------- frequency domain


def h1_estimate(u, y, fs: float, nperseg: int | None = None):
    """H1 estimate of the FRF from ``u`` ``(n,)`` to ``y`` ``(n, 2)``: H1 = P_uy / P_uu.

    Welch averaging (Hann windows, 50 % overlap, ``nperseg`` default ≈ 2 s of data, at most
    n/8). Returns ``(f (n_f,) Hz, H (n_f, 2) complex [G per m/s], coherence (n_f, 2))``.
    """
    import scipy.signal as ss

    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if nperseg is None:
        nperseg = int(min(2 ** round(math.log2(2 * fs)), max(64, 2 ** int(math.log2(max(u.size // 8, 64))))))
    f, puu = ss.welch(u, fs=fs, nperseg=nperseg)
    H = np.empty((f.size, 2), complex)
    coh = np.empty((f.size, 2))
    for j in range(2):
        _, puy = ss.csd(u, y[:, j], fs=fs, nperseg=nperseg)
        _, pyy = ss.welch(y[:, j], fs=fs, nperseg=nperseg)
        H[:, j] = puy / np.where(puu > 0, puu, np.inf)
        coh[:, j] = np.abs(puy) ** 2 / np.where(puu * pyy > 0, puu * pyy, np.inf)
    return f, H, coh


def identifiable_ratios(params) -> dict[str, float]:
    """The four combinations the data determine: k_s/m_s [1/s²], c_s/m_s [1/s],
    m_u/m_s [-], k_u/m_s [1/s²]."""
    p = params.as_dict() if hasattr(params, "as_dict") else dict(params)
    return {
        "k_s/m_s": p["k_s"] / p["m_s"],
        "c_s/m_s": p["c_s"] / p["m_s"],
        "m_u/m_s": p["m_u"] / p["m_s"],
        "k_u/m_s": p["k_u"] / p["m_s"],
    }


def check_fix(fix) -> tuple[str, float]:
    try:
        name, value = fix
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"fix must be (name, value) with name in {FIX_NAMES}, got {fix!r}") from None
    if name not in FIX_NAMES:
        raise ValueError(f"fix name must be one of {FIX_NAMES}, got {name!r}")
    if not (value > 0 and math.isfinite(value)):
        raise ValueError(f"fix value for {name} must be a positive finite number, got {value!r}")
    return name, value


def params_from_log(theta, fix):
    """QuarterCarParams from log-parameters ``theta`` ``(5,)`` [log m_s, log m_u, log k_s,
    log k_u, log c_s] (SI), rescaled as a whole so that the ``fix = (name, value)``
    constraint holds (the common scale is not identifiable). ``name`` is one of
    ``FIX_NAMES`` or its index there (which may be traced). Traceable."""
    import jax.numpy as jnp

    from qcar_jax.plant import QuarterCarParams

    name, value = fix
    p = jnp.exp(theta)
    index = FIX_NAMES.index(name) if isinstance(name, str) else name  # an int index may be traced
    ref = jnp.concatenate([p, (p[0] + p[1])[None]])[index]
    p = p * (value / ref)
    return QuarterCarParams(*(p[i] for i in range(5)))


def _scale_to_fix(p: np.ndarray, fix) -> np.ndarray:
    name, value = fix
    ref = p[0] + p[1] if name == "total_mass" else p[PARAM_NAMES.index(name)]
    return p * (value / ref)


def initial_guess(f, H, coh, fs: float, fix=("total_mass", THESIS_CORNER_MASS_KG), method: str = "tustin",
                  min_coherence: float = 0.9, iterations: int = 10):
    """Starting parameters from an FRF estimate (numpy, eager).

    The model's FRFs (times G, velocity input, s-domain) are

        H_s = s·q(b s + a)/Δ,   H_u = s·q(s² + b s + a)/Δ,
        Δ = s⁴ + b(1+r) s³ + (a(1+r) + q) s² + b q s + a q,

    with a = k_s/m_s, b = c_s/m_s, r = m_s/m_u, q = k_u/m_u. Writing Δ = s⁴ + d₃s³ + d₂s² +
    n₁s + n₀ (n₁ = qb, n₀ = qa), H·Δ = N is linear in (d₃, d₂, n₁, n₀, q): solved by weighted
    least squares over the frequencies with coherence ≥ ``min_coherence`` on both paths,
    re-weighted by 1/|Δ_prev·H| (Sanathanan–Koerner) so the residual approximates the
    relative FRF error. For ``method="tustin"`` s is the bilinear-warped j(2fs)tan(πf/fs),
    which makes the fit exact for a Tustin-discretised plant.
    """
    from qcar_jax.plant import QuarterCarParams

    fix = check_fix(fix)
    f = np.asarray(f, float)
    H = np.asarray(H, complex) * G
    coh = np.asarray(coh, float)
    sel = (f > 0) & (f < 0.45 * fs) & np.all(coh >= min_coherence, axis=1) & np.all(np.abs(H) > 0, axis=1)
    if sel.sum() < 8:
        raise ValueError(
            f"too few frequencies with coherence >= {min_coherence} on both paths ({int(sel.sum())}); "
            "the data do not excite the plant enough for a fit"
        )
    f, H, w = f[sel], H[sel], np.sqrt(coh[sel])
    s = 1j * 2 * fs * np.tan(np.pi * f / fs) if method == "tustin" else 2j * np.pi * f
    Hs, Hu = H[:, 0], H[:, 1]
    zero = np.zeros_like(s)
    rows_s = np.stack([Hs * s**3, Hs * s**2, Hs * s - s**2, Hs - s, zero], 1)
    rows_u = np.stack([Hu * s**3, Hu * s**2, Hu * s - s**2, Hu - s, -(s**3)], 1)
    rhs_s, rhs_u = -Hs * s**4, -Hu * s**4
    den = np.ones_like(s)
    v = None
    for _ in range(iterations):
        ws = w[:, 0] / np.abs(den * Hs)
        wu = w[:, 1] / np.abs(den * Hu)
        A = np.concatenate([rows_s * ws[:, None], rows_u * wu[:, None]])
        b = np.concatenate([rhs_s * ws, rhs_u * wu])
        Ar = np.concatenate([A.real, A.imag])
        br = np.concatenate([b.real, b.imag])
        scale = np.linalg.norm(Ar, axis=0)
        scale[scale == 0] = 1.0
        v = np.linalg.lstsq(Ar / scale, br, rcond=None)[0] / scale
        d3, d2, n1, n0, q = v
        den = s**4 + d3 * s**3 + d2 * s**2 + n1 * s + n0
    d3, d2, n1, n0, q = v
    q = abs(q)
    a = abs(n0 / q)
    bb = abs(n1 / q)
    r = d3 / bb - 1.0
    if not r > 0:  # fall back on the s² coefficient
        r = (d2 - q) / a - 1.0
    if not (r > 0 and math.isfinite(r)):
        r = 6.0  # a typical sprung/unsprung mass ratio
    p = np.array([1.0, 1.0 / r, a, q / r, bb])  # m_s = 1: m_u, k_s, k_u, c_s
    if not np.all(np.isfinite(p) & (p > 0)):
        raise ValueError("the frequency-domain initial guess failed (non-finite parameters); check the data")
    return QuarterCarParams(*(float(x) for x in _scale_to_fix(p, fix)))


# --------------------------------------------------------------------------- time domain


def output_error_loss(theta, u, y, fs: float, fix, method: str = "tustin", skip: int = 0, weights=None):
    """Normalised output error of the model with log-parameters ``theta`` ``(5,)``.

    ``sum_i mean_k≥skip (ŷ_i,k − y_i,k)² / mean_k≥skip y_i,k²`` over both paths, where ŷ =
    ``plant.simulate`` of ``u`` ``(n,)`` from rest and ``y`` ``(n, 2)`` is the data [G].
    The first ``skip`` samples (unknown initial state) are left out. Traceable.
    """
    import jax.numpy as jnp

    from qcar_jax import plant

    params = params_from_log(theta, fix)
    dss = plant.discretize(plant.continuous_ss(params), fs, method)
    yhat = plant.simulate(dss, u)
    e = (yhat - y)[skip:]
    p = jnp.mean(y[skip:] ** 2, axis=0) if weights is None else weights
    return jnp.sum(jnp.mean(e**2, axis=0) / p)


class FitResult(NamedTuple):
    """Outcome of :func:`fit_plant`.

    params: fitted QuarterCarParams (SI, floats). initial: the frequency-domain start.
    fixed: the ``(name, value)`` scale constraint. loss_history: ``(n_iter + 1,)`` normalised
    output error per iteration. rms_error_pct: ``(2,)`` RMS(ŷ − y)/RMS(y)·100 per path after
    the fit. iterations: L-BFGS iterations run. converged: stopped on tolerance, not on
    ``max_iter``.
    """

    params: object
    initial: object
    fixed: tuple
    loss_history: np.ndarray
    rms_error_pct: np.ndarray
    iterations: int
    converged: bool


@functools.lru_cache(maxsize=8)
def _lbfgs_functions(fs: float, method: str, skip: int):
    """Jitted L-BFGS step, loss and prediction for one (fs, method, skip): cached so fits of
    same-length data share one compilation. The fix is an argument ``(index, value)``."""
    import jax
    import optax

    from qcar_jax import plant

    def loss(theta, fix, u_, y_):
        return output_error_loss(theta, u_, y_, fs, fix, method, skip)

    solver = optax.lbfgs(linesearch=optax.scale_by_zoom_linesearch(max_linesearch_steps=30))

    @jax.jit
    def step(theta, state, fix, u_, y_):
        fn = lambda th: loss(th, fix, u_, y_)
        value, grad = optax.value_and_grad_from_state(fn)(theta, state=state)
        updates, state = solver.update(grad, state, theta, value=value, grad=grad, value_fn=fn)
        return optax.apply_updates(theta, updates), state

    @jax.jit
    def predict(theta, fix, u_):
        p = params_from_log(theta, fix)
        return plant.simulate(plant.discretize(plant.continuous_ss(p), fs, method), u_)

    return solver, step, jax.jit(loss), predict


def fit_plant(u, y, fs: float, *, fix=("total_mass", THESIS_CORNER_MASS_KG), method: str = "tustin",
              skip_s: float = 0.5, max_iter: int = 60, tol: float = 1e-10, init=None, nperseg=None) -> FitResult:
    """Fit QuarterCarParams to ``u`` ``(n,)`` [m/s] and ``y`` ``(n, 2)`` [G] sampled at ``fs``.

    Start: ``init`` (QuarterCarParams) or :func:`initial_guess` from the H1 estimate. Then
    optax L-BFGS (zoom line search) on :func:`output_error_loss` over log-parameters,
    with ``fix`` removing the one unidentifiable direction. Stops when the relative loss
    decrease of an iteration is below ``tol`` or after ``max_iter`` iterations. Uses the
    dtype of the inputs (enable x64 for float64 accuracy).
    """
    import jax.numpy as jnp

    from qcar_jax import plant

    fix = check_fix(fix)
    if method not in ("tustin", "zoh"):
        raise ValueError(f"method must be 'tustin' or 'zoh', got {method!r}")
    u = np.asarray(u)
    y = np.asarray(y)
    if u.ndim != 1 or y.ndim != 2 or y.shape != (u.shape[0], 2):
        raise ValueError(f"u must be (n,) and y (n, 2); got u {u.shape}, y {y.shape}")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ValueError("u and y must be finite")
    skip = int(round(skip_s * fs))
    if not 0 <= skip < u.shape[0] - 16:
        raise ValueError(f"skip_s={skip_s!r} leaves fewer than 16 of the {u.shape[0]} samples")
    if init is None:
        f, H, coh = h1_estimate(u, y, fs, nperseg)
        init = initial_guess(f, H, coh, fs, fix, method)
    dtype = jnp.result_type(jnp.asarray(u).dtype, float)
    uj, yj = jnp.asarray(u, dtype), jnp.asarray(y, dtype)
    fix_t = (jnp.asarray(FIX_NAMES.index(fix[0]), jnp.int32), jnp.asarray(fix[1], dtype))
    theta0 = jnp.log(jnp.asarray([getattr(init, k) for k in PARAM_NAMES], dtype))
    solver, step, loss_jit, predict = _lbfgs_functions(float(fs), method, skip)
    theta, state = theta0, solver.init(theta0)
    history = [float(loss_jit(theta0, fix_t, uj, yj))]
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        theta_new, state_new = step(theta, state, fix_t, uj, yj)
        val = float(loss_jit(theta_new, fix_t, uj, yj))
        if not math.isfinite(val):
            break
        theta, state = theta_new, state_new
        history.append(val)
        if history[-2] - val <= tol * max(history[-2], 1e-300):
            converged = True
            break
    params = params_from_log(theta, fix)
    params = plant.QuarterCarParams(**{k: float(getattr(params, k)) for k in PARAM_NAMES})
    yhat = np.asarray(predict(theta, fix_t, uj))
    e = (yhat - y)[skip:]
    rms = 100 * np.sqrt(np.mean(e**2, axis=0) / np.mean(y[skip:] ** 2, axis=0))
    return FitResult(params, init, fix, np.asarray(history), rms, it, converged)


UNITS = {"m_s": "kg", "m_u": "kg", "k_s": "N/m", "k_u": "N/m", "c_s": "N s/m", "total_mass": "kg"}  # SI units of the parameters


def _frf_numpy(dss, f) -> np.ndarray:
    """``(n_f, 2)`` complex FRF of a discrete model (numpy; as plant.frequency_response)."""
    A, B, C, D = (np.asarray(m, float) for m in dss[:4])
    z = np.exp(2j * np.pi * np.asarray(f) * dss.dt)
    x = np.linalg.solve(z[:, None, None] * np.eye(A.shape[0]) - A, np.broadcast_to(B, (z.size,) + B.shape))
    return (C @ x + D)[:, :, 0]


def frf_figure(f, H, coh, fitted, initial, fs: float, method: str):
    """Magnitude/phase of the data's H1 estimate vs the fitted (and initial) model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qcar_jax import plant

    sel = (f > 0) & (f <= 0.4 * fs)  # the Tustin model's zero at Nyquist would swamp the scale
    ff = f[sel]
    hf, hi = (_frf_numpy(plant.discretize(plant.continuous_ss(p), fs, method), ff) for p in (fitted, initial))
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(8, 8), gridspec_kw={"height_ratios": [3, 2, 1]})
    for j, (name, col) in enumerate((("sprung", "C0"), ("unsprung", "C1"))):
        hd = H[sel, j]
        axes[0].semilogx(ff, 20 * np.log10(np.abs(hd)), col, lw=0.8, alpha=0.6, label=f"{name}: data (H1)")
        axes[0].semilogx(ff, 20 * np.log10(np.abs(hf[:, j])), col, lw=2, ls="--", label=f"{name}: fit")
        axes[0].semilogx(ff, 20 * np.log10(np.abs(hi[:, j])), col, lw=1, ls=":", label=f"{name}: initial guess")
        axes[1].semilogx(ff, np.degrees(np.angle(hd)), col, lw=0.8, alpha=0.6)
        axes[1].semilogx(ff, np.degrees(np.angle(hf[:, j])), col, lw=2, ls="--")
        axes[2].semilogx(ff, coh[sel, j], col, lw=0.8)
    top = 20 * np.log10(max(np.abs(hf).max(), 1e-300))
    axes[0].set_ylim(top - 70.0, top + 10.0)
    axes[0].set_ylabel("|H| [dB re 1 G/(m/s)]")
    axes[0].legend(fontsize=7, ncol=2)
    axes[1].set_ylabel("phase [deg]")
    axes[2].set_ylabel("coherence")
    axes[2].set_ylim(0, 1.05)
    axes[2].set_xlabel("frequency [Hz]")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle("qcar fit-plant: FRF of the fitted model vs the data")
    fig.tight_layout()
    return fig


def fit_summary(res, rec, fix, method: str, skip_s: float) -> dict:
    """The content of ``fit.json``: fitted SI parameters, their identifiable ratios, resonances,
    output error, the optimisation's history and the data it came from."""
    from qcar_jax import plant

    return {
        **res.params.as_dict(),
        "units": {k: UNITS[k] for k in PARAM_NAMES},
        "fixed": {fix[0]: fix[1]},
        "identifiable": identifiable_ratios(res.params),
        "resonances_hz": plant.resonances(plant.continuous_ss(res.params)),
        "rms_error_pct": {"sprung": float(res.rms_error_pct[0]), "unsprung": float(res.rms_error_pct[1])},
        "initial_guess": res.initial.as_dict(),
        "loss_history": [float(v) for v in res.loss_history],
        "iterations": res.iterations,
        "converged": res.converged,
        "method": method,
        "fs": rec.fs,
        "n_samples": int(rec.accel_g.shape[0]),
        "skip_s": skip_s,
        "data": os.path.abspath(rec.source),
    }
