"""The linear quarter car in numpy, for the rig's ``sim`` backend and its signal generation.

A numpy twin of :mod:`qcar_jax.plant` (which imports JAX; the rig must not): same states
``[z − y, ż, y − x_in, ẏ]``, input road velocity [m/s], outputs [sprung, unsprung]
acceleration [G], same thesis parameters (Table 2 with the mass labels read physically).
Also: Butterworth-shaped noise and the simulated desired response (noise through the
continuous model, §5.3.2), all with numpy/scipy only.

Plant objects used by the sim backend follow a two-method protocol::

    plant.reset() -> None
    plant.step(u) -> (sprung_g, unsprung_g)    # apply u for one sample, return that sample's output
    plant.input   # "velocity" (u = road velocity in m/s; the default if absent) or
                  # "displacement" (u = actuator displacement command in m)

:class:`LinearQuarterCar` and :class:`qcar_jax.common.effects_numpy.NumpyRigPlant` are
``velocity`` plants; the sim backend differentiates the displacement command for them.

The 7-DOF full car (the four-post rig's plant, issue #19) is built here once,
:func:`full_car_matrices`, for any array module (numpy here; :mod:`qcar_jax.plant` passes
``jax.numpy``), so the JAX model and this numpy one are the same equations.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import scipy.linalg
import scipy.signal

G = 9.80665
LB_KG = 0.45359237
LBF_N = 4.4482216152605
INCH_M = 0.0254

__all__ = [
    "CORNERS",
    "FULL_CAR_OUTPUTS",
    "full_car_matrices",
    "full_car_params",
    "full_car_ss",
    "thesis_params",
    "continuous_ss",
    "discretize",
    "LinearQuarterCar",
    "LinearFullCar",
    "full_car_paths",
    "cascade_sos",
    "shaped_noise",
    "simulate",
    "simulated_desired",
]


def thesis_params() -> dict[str, float]:
    """Table 2 read physically (sprung 540 lb, unsprung 90 lb, k_s 1480 lbf/in, k_u = 5 k_s,
    ζ = 0.4, c_s = 2ζ√(k_s m_s)); SI: m_s, m_u [kg], k_s, k_u [N/m], c_s [N·s/m]."""
    m_s, m_u = 540.0 * LB_KG, 90.0 * LB_KG
    k_s = 1480.0 * LBF_N / INCH_M
    k_u = 5 * k_s
    return {"m_s": m_s, "m_u": m_u, "k_s": k_s, "k_u": k_u, "c_s": 2 * 0.4 * np.sqrt(k_s * m_s)}


CORNERS = ("fl", "fr", "rl", "rr")  # front left, front right, rear left, rear right
FULL_CAR_OUTPUTS = tuple(f"sprung_{c}" for c in CORNERS) + tuple(f"unsprung_{c}" for c in CORNERS)
"""The full car's output names, in the model's output order (issue #19)."""


def full_car_params() -> dict[str, float]:
    """The ``full_car`` preset: a generic mid-size sedan (issue #19), SI.

    body 1200 kg, pitch inertia 1800 kg m², roll inertia 450 kg m²; CG 1.2 m behind the front
    axle and 1.5 m ahead of the rear one (wheelbase 2.7 m); track 1.55 m front and rear;
    unsprung 45 kg per front wheel, 40 kg per rear wheel; suspension 22 kN/m / 1800 N s/m
    front, 20 kN/m / 1600 N s/m rear (per wheel); tyres 200 kN/m, no tyre damping; no
    anti-roll bars (roll stiffness 0 N m/rad front and rear)."""
    return {
        "m_s": 1200.0, "i_pitch": 1800.0, "i_roll": 450.0,
        "a": 1.2, "b": 1.5, "track_front": 1.55, "track_rear": 1.55,
        "m_u_front": 45.0, "m_u_rear": 40.0,
        "k_s_front": 22000.0, "k_s_rear": 20000.0,
        "c_s_front": 1800.0, "c_s_rear": 1600.0,
        "k_u_front": 200000.0, "k_u_rear": 200000.0,
        "k_roll_front": 0.0, "k_roll_rear": 0.0,
    }


def full_car_matrices(p, xp=np):
    """``(A (15,15), B (15,4), C (8,15), D (8,4))`` of the continuous 7-DOF full car.

    ``p``: any object or mapping with the :func:`full_car_params` names (attributes or keys);
    ``xp``: the array module (``numpy`` or ``jax.numpy``: only ``asarray``, ``stack``,
    ``concatenate``, ``zeros``, ``eye``, ``diag`` are used, so JAX can trace and differentiate it).

    Geometry (small angles): body heave z [m] up, pitch θ [rad] nose up, roll φ [rad] left
    side up; corner i sits at (x_i, y_i) from the CG, x forward, y left: FL (a, t_f/2),
    FR (a, −t_f/2), RL (−b, t_r/2), RR (−b, −t_r/2), so the body's vertical position there is
    ``z_i = z + x_i θ + y_i φ`` = ``(J q)_i`` with ``q = [z, θ, φ]``.

    States, the quarter car's per corner (corner order FL, FR, RL, RR)::

        x = [s (4): suspension deflections z_i − y_i [m],  q̇ (3): ż [m/s], θ̇, φ̇ [rad/s],
             t (4): tyre deflections y_i − x_in,i [m],   ẏ (4): unsprung velocities [m/s]]

    Input: pan (road) vertical velocity under each wheel [m/s]. Outputs: the body's vertical
    acceleration at the four suspension mounts ``J q̈``, then the four unsprung accelerations
    ``ÿ`` [G] (:data:`FULL_CAR_OUTPUTS`).

    Forces: on the body at corner i, ``f = −K s − C_s ṡ`` with ``K = diag(k_s) + K_arb``, the
    anti-roll bar of an axle adding ``(k_roll / t²) [[1, −1], [−1, 1]]`` on its two wheels
    (a bar of roll stiffness ``k_roll`` [N m/rad] resisting the axle's relative roll angle
    ``(s_L − s_R)/t``); ``M_b q̈ = Jᵀ f`` (``M_b = diag(m_s, i_pitch, i_roll)``, principal axes);
    ``m_u ÿ = −f − k_u t``; ``ṡ = J q̇ − ẏ``; ``ṫ = ẏ − u``.

    Eight deflections for a 7-DOF body: the combination ``εᵀ(s + t)``, ε = (1/t_f, −1/t_f,
    −1/t_r, 1/t_r) (the road's warp, which a rigid body cannot follow) has ``d/dt = −εᵀu``: A has
    one zero eigenvalue, whose mode (a static, self-balanced warp load) is invisible in every
    output. It is kept because it is physical: it is what the springs hold on a warped road.
    """
    def g(name):
        return xp.asarray(p[name] if isinstance(p, Mapping) else getattr(p, name))

    a, b, tf, tr = g("a"), g("b"), g("track_front"), g("track_rear")
    one = xp.ones_like(a)
    J = xp.stack([
        xp.stack([one, a, tf / 2]),
        xp.stack([one, a, -tf / 2]),
        xp.stack([one, -b, tr / 2]),
        xp.stack([one, -b, -tr / 2]),
    ])
    per_corner = lambda front, rear: xp.stack([g(front), g(front), g(rear), g(rear)])
    k_s, c_s = per_corner("k_s_front", "k_s_rear"), per_corner("c_s_front", "c_s_rear")
    k_u, m_u = per_corner("k_u_front", "k_u_rear"), per_corner("m_u_front", "m_u_rear")
    arb_f, arb_r = g("k_roll_front") / tf**2, g("k_roll_rear") / tr**2
    zero = xp.zeros_like(a)
    K = xp.diag(k_s) + xp.stack([
        xp.stack([arb_f, -arb_f, zero, zero]),
        xp.stack([-arb_f, arb_f, zero, zero]),
        xp.stack([zero, zero, arb_r, -arb_r]),
        xp.stack([zero, zero, -arb_r, arb_r]),
    ])
    Cs = xp.diag(c_s)
    mb_inv = 1.0 / xp.stack([g("m_s"), g("i_pitch"), g("i_roll")])
    # f = -K s - Cs (J qdot - ydot);  qdd = Mb^-1 J^T f;  ydd = Mu^-1 (-f - Ku t)
    f_rows = xp.concatenate([-K, -Cs @ J, xp.zeros((4, 4), dtype=J.dtype), Cs], axis=1)  # f = f_rows @ x
    ku_rows = xp.concatenate([xp.zeros((4, 7), dtype=J.dtype), xp.diag(k_u), xp.zeros((4, 4), dtype=J.dtype)], axis=1)
    qdd = mb_inv[:, None] * (J.T @ f_rows)
    ydd = (-f_rows - ku_rows) / m_u[:, None]
    z44 = xp.zeros((4, 4), dtype=J.dtype)
    eye4 = xp.eye(4, dtype=J.dtype)
    sdot = xp.concatenate([z44, J, z44, -eye4], axis=1)
    tdot = xp.concatenate([z44, xp.zeros((4, 3), dtype=J.dtype), z44, eye4], axis=1)
    A = xp.concatenate([sdot, qdd, tdot, ydd], axis=0)
    B = xp.concatenate([xp.zeros((7, 4), dtype=J.dtype), -eye4, xp.zeros((4, 4), dtype=J.dtype)], axis=0)
    C = xp.concatenate([J @ qdd, ydd], axis=0) / G
    D = xp.zeros((8, 4), dtype=J.dtype)
    return A, B, C, D


def full_car_ss(params: Mapping[str, float] | None = None):
    """``(A, B, C, D)`` of the continuous full car (numpy float64; :func:`full_car_matrices`),
    the ``full_car`` preset's parameters overridden by ``params``."""
    p = full_car_params() | ({} if params is None else {k: float(v) for k, v in dict(params).items()})
    return tuple(np.asarray(m, float) for m in full_car_matrices(p, np))


def continuous_ss(params: Mapping[str, float] | None = None):
    """``(A (4,4), B (4,1), C (2,4), D (2,1))`` of the continuous model (input road velocity)."""
    p = thesis_params() if params is None else dict(params)
    m_s, m_u, k_s, k_u, c_s = (float(p[k]) for k in ("m_s", "m_u", "k_s", "k_u", "c_s"))
    row_zdd = [-k_s / m_s, -c_s / m_s, 0.0, c_s / m_s]
    row_ydd = [k_s / m_u, c_s / m_u, -k_u / m_u, -c_s / m_u]
    A = np.array([[0.0, 1.0, 0.0, -1.0], row_zdd, [0.0, 0.0, 0.0, 1.0], row_ydd])
    B = np.array([[0.0], [0.0], [-1.0], [0.0]])
    C = np.array([row_zdd, row_ydd]) / G
    D = np.zeros((2, 1))
    return A, B, C, D


def discretize(ss, fs: float, method: str = "tustin"):
    """Discrete ``(A, B, C, D)`` at ``fs`` [Hz]: ``tustin`` (as :func:`qcar_jax.plant.discretize`)
    or ``zoh`` (exact for a piecewise-constant input)."""
    A, B, C, D = (np.asarray(m, float) for m in ss)
    dt = 1.0 / fs
    n = A.shape[0]
    if method == "tustin":
        eye = np.eye(n)
        ima = eye - 0.5 * dt * A
        Ad = np.linalg.solve(ima, eye + 0.5 * dt * A)
        Bd = np.linalg.solve(ima, dt * B)
        Cd = np.linalg.solve(ima.T, C.T).T
        Dd = D + 0.5 * C @ Bd
        return Ad, Bd, Cd, Dd
    if method == "zoh":
        m = B.shape[1]
        blk = np.zeros((n + m, n + m))
        blk[:n, :n] = A * dt
        blk[:n, n:] = B * dt
        e = scipy.linalg.expm(blk)
        return e[:n, :n], e[:n, n:], C.copy(), D.copy()
    raise ValueError(f"method must be 'tustin' or 'zoh', got {method!r}")


def simulate(dss, u) -> np.ndarray:
    """Discrete model over ``u (n,)`` road velocity [m/s] → ``(n, 2)`` [sprung, unsprung] G;
    a several-input model (the full car) takes ``u (n, n_inputs)`` → ``(n, n_outputs)``."""
    A, B, C, D = (np.asarray(m, float) for m in dss)
    u = np.asarray(u, float)
    if B.shape[1] > 1:
        if u.ndim != 2 or u.shape[1] != B.shape[1]:
            raise ValueError(f"u must have shape (n_samples, {B.shape[1]}) (one column per input), got shape {u.shape}")
        x = np.zeros(A.shape[0])
        states = np.empty((u.shape[0], A.shape[0]))
        for k in range(u.shape[0]):
            states[k] = x
            x = A @ x + B @ u[k]
        return states @ C.T + u @ D.T
    b, d = B[:, 0], D[:, 0]
    x = np.zeros(A.shape[0])
    states = np.empty((u.shape[0], A.shape[0]))
    for k, uk in enumerate(u.tolist()):
        states[k] = x
        x = A @ x + b * uk
    return states @ C.T + np.outer(u, d)


class LinearQuarterCar:
    """Discrete linear quarter car stepping one sample at a time (``input = "velocity"``).

    ``step(u)``: output ``y_k = C x_k + D u_k`` for road velocity ``u_k`` [m/s], then
    ``x_{k+1} = A x_k + B u_k``. ``noise_g``: rms of white sensor noise added to each output [G]
    (seeded by ``seed``).
    """

    input = "velocity"

    def __init__(self, fs: float = 1000.0, params: Mapping[str, float] | None = None, method: str = "tustin", noise_g: float = 0.0, seed: int = 0):
        self.fs = float(fs)
        self.params = thesis_params() if params is None else dict(params)
        A, B, C, D = discretize(continuous_ss(self.params), self.fs, method)
        self._A, self._b, self._C, self._d = A, B[:, 0].copy(), C, D[:, 0].copy()
        self.noise_g = float(noise_g)
        self._seed = seed
        self.reset()

    @property
    def dss(self):
        return self._A, self._b[:, None], self._C, self._d[:, None]

    def reset(self) -> None:
        self._x = np.zeros(self._A.shape[0])
        self._rng = np.random.default_rng(self._seed)

    def step(self, u: float):
        x = self._x
        y = self._C @ x + self._d * u
        self._x = self._A @ x + self._b * u
        if self.noise_g:
            y = y + self.noise_g * self._rng.standard_normal(2)
        return float(y[0]), float(y[1])


class LinearFullCar:
    """Discrete linear full car stepping one sample at a time (``input = "velocity"``): four pan
    velocities in [m/s] (FL, FR, RL, RR), the eight :data:`FULL_CAR_OUTPUTS` out [G].

    ``step(u (4,))``: ``y_k = C x_k + D u_k``, then ``x_{k+1} = A x_k + B u_k``; returns ``y``
    ``(8,)``. ``params``: overrides of :func:`full_car_params`. ``noise_g``: rms of white sensor
    noise per output [G] (seeded by ``seed``).
    """

    input = "velocity"
    n_inputs, n_outputs = 4, len(FULL_CAR_OUTPUTS)

    def __init__(self, fs: float = 1000.0, params: Mapping[str, float] | None = None, method: str = "zoh",
                 noise_g: float = 0.0, seed: int = 0):
        self.fs = float(fs)
        self.dss = discretize(full_car_ss(params), self.fs, method)
        self._A, self._B, self._C, self._D = self.dss
        self.noise_g = float(noise_g)
        self._seed = seed
        self.reset()

    def reset(self) -> None:
        self._x = np.zeros(self._A.shape[0])
        self._rng = np.random.default_rng(self._seed)

    def step(self, u) -> np.ndarray:
        x = self._x
        y = self._C @ x + self._D @ u
        self._x = self._A @ x + self._B @ u
        if self.noise_g:
            y = y + self.noise_g * self._rng.standard_normal(y.shape[0])
        return y


def full_car_paths(n_taps: int, fs: float = 1000.0, params: Mapping[str, float] | None = None, method: str = "zoh",
                   input_delay: int = 1) -> np.ndarray:
    """The full car's command → sensor FIR paths ``(8, 4, n_taps)`` [G per m/s]: the impulse
    responses of the discrete model behind ``input_delay`` samples (the rig's read-then-write
    delay: 1), truncated to ``n_taps`` (newest tap first, as identified models are)."""
    A, B, C, D = discretize(full_car_ss(params), fs, method)
    n = int(n_taps)
    out = np.zeros((C.shape[0], B.shape[1], n))
    d = int(input_delay)
    if d < n:
        out[:, :, d] = D
        x = B.copy()  # state after the impulse, one column per input
        for k in range(d + 1, n):
            out[:, :, k] = C @ x
            x = A @ x
    return out


def cascade_sos(filters: Sequence[Mapping], fs: float) -> np.ndarray:
    """Second-order sections of a Butterworth cascade (specs ``{order, cutoff_hz[, btype]}``)."""
    if len(filters) == 0:
        return np.array([[1.0, 0.0, 0.0, 1.0, 0.0, 0.0]])
    return np.concatenate(
        [scipy.signal.butter(int(f["order"]), float(f["cutoff_hz"]), btype=f.get("btype", "low"), fs=fs, output="sos") for f in filters]
    )


def shaped_noise(n: int, filters: Sequence[Mapping], rms: float, fs: float, rng: np.random.Generator) -> np.ndarray:
    """Gaussian white noise through a Butterworth cascade, scaled to sample RMS ``rms``; ``(n,)``."""
    w = rng.standard_normal(int(n))
    y = scipy.signal.sosfilt(cascade_sos(filters, fs), w)
    return y * (rms / np.sqrt(np.mean(y**2)))


def simulated_desired(n: int, fs: float, rng: np.random.Generator, filters=({"order": 4, "cutoff_hz": 50.0},), rms: float = 0.05, params=None, method: str = "zoh") -> np.ndarray:
    """Desired response ``(n, 2)`` [sprung, unsprung] G: shaped road-velocity noise (rms m/s)
    through the model discretised with ``zoh`` (the thesis used ``lsim`` on the continuous
    model, §5.3.2, so the controller sees a small model mismatch by construction)."""
    u = shaped_noise(n, list(filters), rms, fs, rng)
    return simulate(discretize(continuous_ss(params), fs, method), u)


def simulate_segments(seg, mats, u, x0=None, return_state: bool = False):
    """A piecewise-constant plant over ``u (n,)``: ``y_k = C_s x_k + D_s u_k``, ``x_{k+1} = A_s x_k +
    B_s u_k`` with ``s = seg[k]`` (float64; the state carried across segment edges).

    ``seg (n,)`` int, constant over runs (a new run = a new segment); ``mats`` the stacked
    ``(A (S, nx, nx), B (S, nx, 1), C (S, no, nx), D (S, no, 1))``; ``x0 (nx,)`` (default rest).
    Each run is exact up to rounding: its zero-state response and end state as transfer
    functions (``lfilter``, as :func:`qcar_jax.sweep.signals_np.simulate`), its zero-input response
    ``C A^k x0`` as the impulse response of ``(A, x0, C)``. Returns ``y (n, no)`` (and the final
    state with ``return_state``).
    """
    A, B, C, D = (np.asarray(m, float) for m in mats)
    u = np.asarray(u, float)
    seg = np.asarray(seg)
    nx, no = A.shape[1], C.shape[1]
    x = np.zeros(nx) if x0 is None else np.array(x0, float)
    y = np.empty((u.shape[0], no))
    starts = np.concatenate([[0], np.flatnonzero(np.diff(seg)) + 1, [u.shape[0]]]) if u.shape[0] else np.array([0, 0])
    for a, b in zip(starts[:-1], starts[1:]):
        s = int(seg[a])
        y[a:b], x = _lti_run(A[s], B[s][:, 0], C[s], D[s][:, 0], u[a:b], x)
    return (y, x) if return_state else y


def _lti_run(A, b, C, d, u, x0):
    """``(y (m, no), x_m)`` of one LTI run from state ``x0`` (see :func:`simulate_segments`)."""
    m, nx, no = u.shape[0], A.shape[0], C.shape[0]
    rows = np.vstack([C, np.eye(nx)])  # outputs, then the states (their value at sample m: the end state)
    feed = np.concatenate([d, np.zeros(nx)])
    upad = np.append(u, 0.0)
    out = np.empty((m + 1, no + nx))
    for i in range(no + nx):
        num, den = scipy.signal.ss2tf(A, b[:, None], rows[i : i + 1], feed[i : i + 1, None])
        out[:, i] = scipy.signal.lfilter(num[0], den, upad)
    y, x_end = out[:m, :no], out[m, no:]
    if np.any(x0 != 0):
        delta = np.zeros(m + 1)
        delta[0] = 1.0
        for i in range(no):  # impulse response of (A, x0, C_i, 0): h_{k+1} = C_i A^k x0
            num, den = scipy.signal.ss2tf(A, x0[:, None], C[i : i + 1], np.zeros((1, 1)))
            y[:, i] += scipy.signal.lfilter(num[0], den, delta)[1:]
        x_end = x_end + np.linalg.matrix_power(A, m) @ x0
    return y, x_end
