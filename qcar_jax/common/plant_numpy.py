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
    "thesis_params",
    "continuous_ss",
    "discretize",
    "LinearQuarterCar",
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
    """Discrete model over ``u (n,)`` road velocity [m/s] → ``(n, 2)`` [sprung, unsprung] G."""
    A, B, C, D = (np.asarray(m, float) for m in dss)
    u = np.asarray(u, float)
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
