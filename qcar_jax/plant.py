"""The linear two-mass quarter-car model of the thesis (§5.1, Appendix C).

Input: road (tire-pan) **velocity** in m/s. Outputs: ``[sprung, unsprung]``
**acceleration in G** (standard gravity, 9.80665 m/s²), always in that column order.

States (our choice, not the thesis'): deflection coordinates

    x = [z − y,  ż,  y − x_in,  ẏ]

(suspension deflection [m], sprung velocity [m/s], tire deflection [m], unsprung
velocity [m/s]). The thesis' absolute states [y, ẏ, z, ż, x_in] (eq 16) include the
road displacement, which random-walks under a velocity input and eats float32
precision over long runs; deflections stay bounded, so a 600 s float32 run agrees
with float64.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax.checks import check_nonnegative, check_positive, concrete_or_none
from qcar_jax.types import (
    FeedThrough,
    InputMatrix,
    OutputMatrix,
    PathSignals,
    Signal,
    StateMatrix,
    StateVector,
)

G = 9.80665  # m/s² per G
LB_KG = 0.45359237  # kg per lb (mass)
LBF_N = 4.4482216152605  # N per lbf
INCH_M = 0.0254  # m per inch

__all__ = [
    "G",
    "QuarterCarParams",
    "StateSpace",
    "continuous_ss",
    "discretize",
    "simulate",
    "frequency_response",
    "impulse_response",
    "with_input_delay",
    "resonances",
    "modes",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class QuarterCarParams:
    """Physical constants of the quarter car, SI units.

    Attributes:
      m_s: sprung mass [kg].
      m_u: unsprung mass [kg].
      k_s: suspension spring stiffness [N/m].
      k_u: tire stiffness [N/m].
      c_s: suspension damping [N·s/m].

    A JAX pytree: every field is a leaf, so a batch of parameters (fields of shape
    ``(batch,)``) can be ``vmap``-ed and gradients taken with respect to any field.
    """

    m_s: float
    m_u: float
    k_s: float
    k_u: float
    c_s: float

    def __post_init__(self):
        for name in ("m_s", "m_u", "k_s", "k_u"):
            check_positive(name, getattr(self, name))
        check_nonnegative("c_s", self.c_s)

    @classmethod
    def from_damping_ratio(
        cls, m_s: float, m_u: float, k_s: float, k_u: float, zeta: float
    ) -> "QuarterCarParams":
        """SI masses/stiffnesses and a suspension damping ratio ζ: c_s = 2ζ√(k_s m_s) (eq 18)."""
        check_positive("k_s", k_s)
        check_positive("m_s", m_s)
        check_nonnegative("zeta", zeta)
        return cls(m_s=m_s, m_u=m_u, k_s=k_s, k_u=k_u, c_s=2.0 * zeta * (k_s * m_s) ** 0.5)

    @classmethod
    def from_imperial(
        cls,
        sprung_lb: float,
        unsprung_lb: float,
        k_s_lbf_per_in: float,
        k_u_lbf_per_in: float,
        *,
        zeta: float | None = None,
        c_s_lbf_s_per_in: float | None = None,
    ) -> "QuarterCarParams":
        """Weights in lb (read as masses in lb), stiffnesses in lbf/in, and either a damping
        ratio ``zeta`` or a damping coefficient in lbf·s/in."""
        if (zeta is None) == (c_s_lbf_s_per_in is None):
            raise ValueError("give exactly one of zeta or c_s_lbf_s_per_in")
        for name, v in (
            ("sprung_lb", sprung_lb),
            ("unsprung_lb", unsprung_lb),
            ("k_s_lbf_per_in", k_s_lbf_per_in),
            ("k_u_lbf_per_in", k_u_lbf_per_in),
        ):
            check_positive(name, v)
        m_s = sprung_lb * LB_KG
        m_u = unsprung_lb * LB_KG
        k_s = k_s_lbf_per_in * LBF_N / INCH_M
        k_u = k_u_lbf_per_in * LBF_N / INCH_M
        if zeta is not None:
            return cls.from_damping_ratio(m_s, m_u, k_s, k_u, zeta)
        check_nonnegative("c_s_lbf_s_per_in", c_s_lbf_s_per_in)
        return cls(m_s=m_s, m_u=m_u, k_s=k_s, k_u=k_u, c_s=c_s_lbf_s_per_in * LBF_N / INCH_M)

    @classmethod
    def thesis(cls) -> "QuarterCarParams":
        """Table 2 of the thesis, read physically.

        Table 2 prints m_u = 540 lbf and m_s = 90 lbf; those labels are swapped. The rig's
        corner weight is 630 lb (§3.6; 625 lb measured), and only sprung = 540 lb,
        unsprung = 90 lb gives resonances near the reported ones (≈5.3 Hz and ≈26 Hz in
        Fig 5-2; the rig's FIR model shows 5.2 / 29 Hz in Fig 6-17) — the swapped reading
        puts the wheel-hop mode far below the body mode. k_s = 1480 lbf/in, k_u = 5 k_s,
        ζ = 0.4, c_s = 2ζ√(k_s m_s) (eq 18).
        """
        return cls.from_imperial(540.0, 90.0, 1480.0, 5 * 1480.0, zeta=0.4)

    def replace(self, **changes) -> "QuarterCarParams":
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self)}


@functools.partial(jax.tree_util.register_dataclass, data_fields=["A", "B", "C", "D"], meta_fields=["dt"])
@dataclasses.dataclass(frozen=True)
class StateSpace:
    """x' = A x + B u (continuous) or x[k+1] = A x[k] + B u[k] (discrete); y = C x + D u.

    Shapes: A ``(n_states, n_states)``, B ``(n_states, 1)``, C ``(2, n_states)``,
    D ``(2, 1)``. ``dt`` is the sample period in s, or ``None`` for continuous time.

    A JAX pytree whose leaves are the matrices; ``dt`` is static metadata (as python-control
    and equinox keep it): it is a Python float, part of the tree structure, so a jitted
    function compiles per sample period and a ``vmap`` over plants batches the matrices of
    plants that share one ``dt``. It indexes, slices and unpacks as the tuple
    ``(A, B, C, D, dt)`` (``ss[:4]`` are the matrices, also :attr:`matrices`);
    ``ss._replace(A=...)`` returns a copy with fields changed.
    """

    A: StateMatrix
    B: InputMatrix
    C: OutputMatrix
    D: FeedThrough
    dt: float | None = None

    def __post_init__(self):
        if self.dt is not None:
            dt = concrete_or_none(self.dt)
            if dt is None or dt.shape != () or not (np.isfinite(dt) and dt > 0):
                raise ValueError(
                    "dt must be None (continuous time) or a concrete sample period > 0 s "
                    f"(static: not a traced value), got {self.dt!r}"
                )
            object.__setattr__(self, "dt", float(dt))

    @property
    def matrices(self) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """``(A, B, C, D)``."""
        return (self.A, self.B, self.C, self.D)

    def _replace(self, **changes) -> StateSpace:
        return dataclasses.replace(self, **changes)

    def __iter__(self):
        return iter((self.A, self.B, self.C, self.D, self.dt))

    def __len__(self) -> int:
        return 5

    def __getitem__(self, index):
        return (self.A, self.B, self.C, self.D, self.dt)[index]


def continuous_ss(params: QuarterCarParams) -> StateSpace:
    """Continuous-time model; input road velocity [m/s], outputs [sprung, unsprung] in G."""
    m_s, m_u, k_s, k_u, c_s = (jnp.asarray(getattr(params, f)) for f in ("m_s", "m_u", "k_s", "k_u", "c_s"))
    zero = jnp.zeros_like(m_s)
    one = jnp.ones_like(m_s)
    # x = [z - y, zdot, y - x_in, ydot]
    row_zdd = jnp.stack([-k_s / m_s, -c_s / m_s, zero, c_s / m_s])
    row_ydd = jnp.stack([k_s / m_u, c_s / m_u, -k_u / m_u, -c_s / m_u])
    A = jnp.stack(
        [
            jnp.stack([zero, one, zero, -one]),
            row_zdd,
            jnp.stack([zero, zero, zero, one]),
            row_ydd,
        ]
    )
    B = jnp.stack([zero, zero, -one, zero])[:, None]
    C = jnp.stack([row_zdd, row_ydd]) / G
    D = jnp.zeros((2, 1), dtype=A.dtype)
    return StateSpace(A, B, C, D, None)


_METHODS = ("tustin", "zoh")


def discretize(ss: StateSpace, fs: float, method: str = "tustin") -> StateSpace:
    """Discretise a continuous model at sample rate ``fs`` [Hz].

    ``method``: ``"tustin"`` (bilinear, the thesis' §5.1.3) or ``"zoh"`` (exact for a
    piecewise-constant input, via the matrix exponential). Equal to
    ``scipy.signal.cont2discrete`` with ``"bilinear"`` / ``"zoh"``. Jit-able (``method`` static).
    """
    if ss.dt is not None:
        raise ValueError("ss must be a continuous-time StateSpace (dt=None)")
    check_positive("fs", fs)
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    A, B, C, D = (jnp.asarray(m) for m in ss.matrices)
    dt = 1.0 / fs
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    if method == "tustin":
        ima = eye - 0.5 * dt * A
        Ad = jnp.linalg.solve(ima, eye + 0.5 * dt * A)
        Bd = jnp.linalg.solve(ima, dt * B)
        Cd = jnp.linalg.solve(ima.T, C.T).T
        Dd = D + 0.5 * C @ Bd
    else:
        m = B.shape[1]
        blk = jnp.zeros((n + m, n + m), dtype=A.dtype)
        blk = blk.at[:n, :n].set(A * dt).at[:n, n:].set(B * dt)
        e = jax.scipy.linalg.expm(blk)
        Ad, Bd, Cd, Dd = e[:n, :n], e[:n, n:], C, D
    return StateSpace(Ad, Bd, Cd, Dd, dt)


def _check_discrete(dss: StateSpace, name: str = "dss") -> None:
    if dss.dt is None:
        raise ValueError(f"{name} must be a discrete StateSpace (dt set); use discretize() first")


def simulate(
    dss: StateSpace, u: Signal, x0: StateVector | None = None, *, return_state: bool = False
) -> PathSignals | tuple[PathSignals, StateVector]:
    """Run the discrete model over an input sequence.

    Args:
      dss: discrete StateSpace.
      u: ``(n_samples,)`` road velocity [m/s].
      x0: ``(n_states,)`` initial state, zeros by default.
      return_state: also return the final state (so block-by-block equals one shot).

    Returns:
      ``(n_samples, 2)`` [sprung, unsprung] acceleration in G (and the final state
      ``(n_states,)`` when ``return_state``).
    """
    _check_discrete(dss)
    u = jnp.asarray(u)
    if u.ndim != 1:
        raise ValueError(f"u must be 1-D (n_samples,), got shape {u.shape}")
    A, B, C, D = dss.A, dss.B, dss.C, dss.D
    n = A.shape[0]
    dtype = jnp.result_type(A.dtype, u.dtype)
    if x0 is None:
        x0 = jnp.zeros((n,), dtype=dtype)
    else:
        x0 = jnp.asarray(x0, dtype=dtype)
        if x0.shape != (n,):
            raise ValueError(f"x0 must have shape ({n},), got {x0.shape}")
    b = B[:, 0]
    d = D[:, 0]

    def step(x, uk):
        y = C @ x + d * uk
        return A @ x + b * uk, y

    xf, y = jax.lax.scan(step, x0, u.astype(dtype))
    return (y, xf) if return_state else y


def with_input_delay(dss: StateSpace, n: int) -> StateSpace:
    """The discrete model behind ``n`` samples of pure input delay: y_k = P(u_{k−n}).

    States ``[x, q_1 … q_n]`` with q_1 the oldest held input: x' = A x + B q_1,
    q_i' = q_{i+1}, q_n' = u, y = C x + D q_1. The delay line is appended to the state (``n_states + n`` states), so it simulates,
    vmaps and differentiates like any other model. A rig loop that reads the sensors, then
    computes and writes the command, acts one sample late: ``qcar rig`` is ``n = 1``.
    """
    _check_discrete(dss)
    n = int(n)
    if n < 0:
        raise ValueError(f"n (input delay) must be an integer >= 0 samples, got {n!r}")
    if n == 0:
        return dss
    A, B, C, D = (jnp.asarray(m) for m in dss.matrices)
    ns = A.shape[0]
    dt = A.dtype
    top = jnp.concatenate([A, B, jnp.zeros((ns, n - 1), dt)], axis=1)
    shift = jnp.concatenate([jnp.zeros((n, ns), dt), jnp.eye(n, n, 1, dtype=dt)], axis=1)
    A2 = jnp.concatenate([top, shift], axis=0)
    B2 = jnp.zeros((ns + n, 1), dt).at[ns + n - 1, 0].set(1.0)  # newest input enters the end
    C2 = jnp.concatenate([C, D, jnp.zeros((C.shape[0], n - 1), dt)], axis=1)
    return StateSpace(A2, B2, C2, jnp.zeros_like(D), dss.dt)


def frequency_response(ss: StateSpace, freqs_hz: Signal) -> jax.Array:
    """Complex frequency response ``(n_freqs, 2)`` [G per (m/s)], continuous or discrete."""
    f = jnp.asarray(freqs_hz)
    if f.ndim != 1:
        raise ValueError(f"freqs_hz must be 1-D, got shape {f.shape}")
    A, B, C, D = (jnp.asarray(m) for m in ss.matrices)
    w = 2 * jnp.pi * f
    s = 1j * w if ss.dt is None else jnp.exp(1j * w * ss.dt)
    n = A.shape[0]
    eye = jnp.eye(n, dtype=jnp.complex128 if A.dtype == jnp.float64 else jnp.complex64)

    def one(sk):
        x = jnp.linalg.solve(sk * eye - A, B.astype(eye.dtype))
        return (C @ x + D)[:, 0]

    return jax.vmap(one)(s)


def impulse_response(dss: StateSpace, n: int) -> PathSignals:
    """First ``n`` samples of the discrete impulse response ``(n, 2)`` (unit sample at k=0)."""
    _check_discrete(dss)
    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n!r}")
    u = jnp.zeros((int(n),), dtype=dss.A.dtype).at[0].set(1.0)
    return simulate(dss, u)


def modes(ss: StateSpace) -> list[dict[str, float]]:
    """Natural frequencies [Hz] and damping ratios of the oscillatory modes (numpy, eager).

    For a discrete model the eigenvalues are mapped back with s = ln(z)/dt.
    """
    A = np.asarray(ss.A, dtype=float)
    lam = np.linalg.eigvals(A)
    if ss.dt is not None:
        lam = np.log(lam.astype(complex)) / ss.dt
    out = []
    for s in lam:
        if s.imag > 1e-9:
            wn = abs(s)
            out.append({"natural_hz": wn / (2 * np.pi), "damped_hz": s.imag / (2 * np.pi), "zeta": -s.real / wn})
    return sorted(out, key=lambda m: m["natural_hz"])


def resonances(ss: StateSpace, f_min: float = 0.5, f_max: float | None = None) -> dict[str, float]:
    """Peak frequency [Hz] of |H| per output, ``{"sprung": f, "unsprung": f}``.

    Found on a dense log grid and refined by a parabola through the peak (numpy, eager).
    """
    if f_max is None:
        f_max = 200.0 if ss.dt is None else 0.45 / ss.dt
    f = np.geomspace(f_min, f_max, 20000)
    mag = np.abs(np.asarray(frequency_response(ss, jnp.asarray(f))))
    out = {}
    for j, name in enumerate(("sprung", "unsprung")):
        i = int(np.argmax(mag[:, j]))
        i = min(max(i, 1), len(f) - 2)
        lf = np.log(f[i - 1 : i + 2])
        lm = np.log(mag[i - 1 : i + 2, j])
        den = lm[0] - 2 * lm[1] + lm[2]
        off = 0.5 * (lm[0] - lm[2]) / den if den != 0 else 0.0
        out[name] = float(np.exp(lf[1] + off * (lf[2] - lf[1])))
    return out
