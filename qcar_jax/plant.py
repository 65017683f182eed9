"""The linear two-mass quarter-car model of the thesis (§5.1, Appendix C), and the 7-DOF
full car of a four-post rig (issue #19, :class:`FullCarParams`).

Input: road (tire-pan) **velocity** in m/s. Outputs: ``[sprung, unsprung]``
**acceleration in G** (standard gravity, 9.80665 m/s²), always in that column order.
The full car: four inputs (pan velocity under FL, FR, RL, RR [m/s]) and eight outputs
(:data:`FULL_CAR_OUTPUTS`: body acceleration at the four suspension mounts, then the four
unsprung accelerations [G]); its equations are
:func:`qcar_jax.common.plant_numpy.full_car_matrices` (one home, numpy and JAX). Every
function below takes either model; an output axis is ``n_outputs`` (2 or 8), an input axis
``n_inputs`` (1 or 4).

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
from qcar_jax.common import plant_numpy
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

CORNERS = plant_numpy.CORNERS
FULL_CAR_OUTPUTS = plant_numpy.FULL_CAR_OUTPUTS
QUARTER_CAR_OUTPUTS = ("sprung", "unsprung")

__all__ = [
    "CORNERS",
    "FULL_CAR_OUTPUTS",
    "G",
    "QUARTER_CAR_OUTPUTS",
    "FullCarParams",
    "QuarterCarParams",
    "frequency_response_matrix",
    "full_car_modes",
    "output_names",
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


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FullCarParams:
    """Physical constants of the 7-DOF full car (body heave, pitch, roll; four unsprung
    masses), SI units; per-axle values apply to both wheels of that axle.

    Attributes:
      m_s: body (sprung) mass [kg]; i_pitch, i_roll: body pitch / roll inertia about the CG
        [kg m²] (principal axes).
      a, b: CG to front / rear axle [m] (wheelbase a + b); track_front, track_rear [m].
      m_u_front, m_u_rear: unsprung mass per wheel [kg].
      k_s_front, k_s_rear: suspension stiffness per wheel [N/m]; c_s_front, c_s_rear: its
        damping [N s/m].
      k_u_front, k_u_rear: tyre stiffness [N/m] (no tyre damping, as the quarter car).
      k_roll_front, k_roll_rear: anti-roll bar roll stiffness [N m/rad] per axle (0: none).

    ``FullCarParams.full_car()`` is the ``full_car`` preset (documented there). A JAX pytree
    like :class:`QuarterCarParams`. The equations:
    :func:`qcar_jax.common.plant_numpy.full_car_matrices`.
    """

    m_s: float
    i_pitch: float
    i_roll: float
    a: float
    b: float
    track_front: float
    track_rear: float
    m_u_front: float
    m_u_rear: float
    k_s_front: float
    k_s_rear: float
    c_s_front: float
    c_s_rear: float
    k_u_front: float
    k_u_rear: float
    k_roll_front: float = 0.0
    k_roll_rear: float = 0.0

    _NONNEGATIVE = ("c_s_front", "c_s_rear", "k_roll_front", "k_roll_rear")

    def __post_init__(self):
        for f in dataclasses.fields(self):
            check = check_nonnegative if f.name in self._NONNEGATIVE else check_positive
            check(f.name, getattr(self, f.name))

    @classmethod
    def full_car(cls) -> FullCarParams:
        """The ``full_car`` preset, a generic mid-size sedan (issue #19): body 1200 kg, pitch
        inertia 1800 kg m², roll inertia 450 kg m², CG 1.2 m behind the front axle and 1.5 m
        ahead of the rear, track 1.55 m front and rear, unsprung 45 kg front / 40 kg rear per
        wheel, suspension 22 / 20 kN/m and 1800 / 1600 N s/m front / rear, tyres 200 kN/m (no
        tyre damping), no anti-roll bars (:func:`qcar_jax.common.plant_numpy.full_car_params`)."""
        return cls(**plant_numpy.full_car_params())

    @property
    def wheelbase(self) -> float:
        """``a + b`` [m]: the rear wheels see the front track delayed by wheelbase / speed."""
        return self.a + self.b

    def replace(self, **changes) -> FullCarParams:
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self)}


def output_names(ss_or_params) -> tuple[str, ...]:
    """The output (column) names of a model or its parameters: ``("sprung", "unsprung")`` for
    the quarter car, :data:`FULL_CAR_OUTPUTS` for the full car."""
    if isinstance(ss_or_params, FullCarParams):
        return FULL_CAR_OUTPUTS
    if isinstance(ss_or_params, QuarterCarParams):
        return QUARTER_CAR_OUTPUTS
    n_out = ss_or_params.C.shape[0]
    if n_out == 2:
        return QUARTER_CAR_OUTPUTS
    if n_out == 8:
        return FULL_CAR_OUTPUTS
    return tuple(f"y{i}" for i in range(n_out))


@functools.partial(jax.tree_util.register_dataclass, data_fields=["A", "B", "C", "D"], meta_fields=["dt"])
@dataclasses.dataclass(frozen=True)
class StateSpace:
    """x' = A x + B u (continuous) or x[k+1] = A x[k] + B u[k] (discrete); y = C x + D u.

    Shapes: A ``(n_states, n_states)``, B ``(n_states, n_inputs)``, C ``(n_outputs, n_states)``,
    D ``(n_outputs, n_inputs)`` (the quarter car: 1 input, 2 outputs; the full car: 4, 8). ``dt`` is the sample period in s, or ``None`` for continuous time.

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


def continuous_ss(params: QuarterCarParams | FullCarParams) -> StateSpace:
    """Continuous-time model; input road velocity [m/s], outputs [sprung, unsprung] in G
    (a :class:`FullCarParams`: 4 pan velocities in, :data:`FULL_CAR_OUTPUTS` out, 15 states,
    :func:`qcar_jax.common.plant_numpy.full_car_matrices`)."""
    if isinstance(params, FullCarParams):
        return StateSpace(*plant_numpy.full_car_matrices(params, jnp), None)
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
    return _discretize(ss, float(1.0 / fs), method)


@functools.partial(jax.jit, static_argnames=("dt", "method"))
def _discretize(ss: StateSpace, dt: float, method: str) -> StateSpace:
    """:func:`discretize` of a checked continuous model at step ``dt`` [s] (one compile per shape)."""
    A, B, C, D = (jnp.asarray(m) for m in ss.matrices)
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
      u: ``(n_samples,)`` road velocity [m/s] (a one-input model), or ``(n_samples, n_inputs)``
        (the full car: the pan velocities FL, FR, RL, RR).
      x0: ``(n_states,)`` initial state, zeros by default.
      return_state: also return the final state (so block-by-block equals one shot).

    Returns:
      ``(n_samples, n_outputs)`` accelerations in G ([sprung, unsprung]; the full car's
      :data:`FULL_CAR_OUTPUTS`), and the final state ``(n_states,)`` when ``return_state``.
    """
    _check_discrete(dss)
    u = jnp.asarray(u)
    A, B, C, D = dss.A, dss.B, dss.C, dss.D
    m = B.shape[1]
    if m == 1:
        if u.ndim != 1:
            raise ValueError(f"u must be 1-D (n_samples,), got shape {u.shape}")
    elif u.ndim != 2 or u.shape[1] != m:
        raise ValueError(f"u must have shape (n_samples, {m}) (one column per input), got shape {u.shape}")
    n = A.shape[0]
    dtype = jnp.result_type(A.dtype, u.dtype)
    if x0 is None:
        x0 = jnp.zeros((n,), dtype=dtype)
    else:
        x0 = jnp.asarray(x0, dtype=dtype)
        if x0.shape != (n,):
            raise ValueError(f"x0 must have shape ({n},), got {x0.shape}")
    y, xf = _simulate(A, B, C, D, x0, u.astype(dtype))
    return (y, xf) if return_state else y


@jax.jit
def _simulate(A, B, C, D, x0, u):
    """:func:`simulate` of checked arguments: ``(y, x_final)`` (one compile per shape)."""
    m = B.shape[1]
    if m == 1:
        b = B[:, 0]
        d = D[:, 0]

        def step(x, uk):
            y = C @ x + d * uk
            return A @ x + b * uk, y
    else:

        def step(x, uk):
            y = C @ x + D @ uk
            return A @ x + B @ uk, y

    xf, y = jax.lax.scan(step, x0, u)
    return y, xf


def with_input_delay(dss: StateSpace, n: int) -> StateSpace:
    """The discrete model behind ``n`` samples of pure input delay: y_k = P(u_{k−n}).

    States ``[x, q_1 … q_n]`` with q_1 the oldest held input: x' = A x + B q_1,
    q_i' = q_{i+1}, q_n' = u, y = C x + D q_1 (each q_i holds all ``n_inputs`` inputs). The
    delay line is appended to the state (``n_states + n · n_inputs`` states), so it simulates,
    vmaps and differentiates like any other model. A rig loop that reads the sensors, then
    computes and writes the command, acts one sample late: ``qcar rig`` is ``n = 1``.
    """
    _check_discrete(dss)
    n = int(n)
    if n < 0:
        raise ValueError(f"n (input delay) must be an integer >= 0 samples, got {n!r}")
    if n == 0:
        return dss
    return _with_input_delay(dss, n)


@functools.partial(jax.jit, static_argnames=("n",))
def _with_input_delay(dss: StateSpace, n: int) -> StateSpace:
    A, B, C, D = (jnp.asarray(m) for m in dss.matrices)
    ns, m = B.shape
    nq = n * m
    dt = A.dtype
    top = jnp.concatenate([A, B, jnp.zeros((ns, nq - m), dt)], axis=1)
    shift = jnp.concatenate([jnp.zeros((nq, ns), dt), jnp.eye(nq, nq, m, dtype=dt)], axis=1)
    A2 = jnp.concatenate([top, shift], axis=0)
    B2 = jnp.zeros((ns + nq, m), dt).at[ns + nq - m :, :].set(jnp.eye(m, dtype=dt))  # newest input enters the end
    C2 = jnp.concatenate([C, D, jnp.zeros((C.shape[0], nq - m), dt)], axis=1)
    return StateSpace(A2, B2, C2, jnp.zeros_like(D), dss.dt)


def frequency_response(ss: StateSpace, freqs_hz: Signal) -> jax.Array:
    """Complex frequency response ``(n_freqs, 2)`` [G per (m/s)], continuous or discrete.

    A model with several inputs (the full car) gives its FRF matrix
    ``(n_freqs, n_outputs, n_inputs)`` (:func:`frequency_response_matrix`).
    """
    h = frequency_response_matrix(ss, freqs_hz)
    return h[:, :, 0] if h.shape[2] == 1 else h


def frequency_response_matrix(ss: StateSpace, freqs_hz: Signal) -> jax.Array:
    """Complex FRF matrix ``(n_freqs, n_outputs, n_inputs)`` [G per (m/s)]: entry ``[k, i, j]``
    is output i's response to input j at ``freqs_hz[k]``; continuous or discrete."""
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
        return C @ x + D

    return jax.vmap(one)(s)


def impulse_response(dss: StateSpace, n: int) -> PathSignals:
    """First ``n`` samples of the discrete impulse response ``(n, 2)`` (unit sample at k=0);
    a several-input model: ``(n, n_outputs, n_inputs)``, column j the response to input j."""
    _check_discrete(dss)
    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n!r}")
    return _impulse_response(dss, int(n))


@functools.partial(jax.jit, static_argnames=("n",))
def _impulse_response(dss: StateSpace, n: int):
    m = dss.B.shape[1]
    if m == 1:
        u = jnp.zeros((int(n),), dtype=dss.A.dtype).at[0].set(1.0)
        return simulate(dss, u)
    pulses = jnp.zeros((m, int(n), m), dtype=dss.A.dtype).at[jnp.arange(m), 0, jnp.arange(m)].set(1.0)
    return jnp.stack([simulate(dss, p) for p in pulses], axis=2)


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


def full_car_modes(params: FullCarParams) -> list[dict]:
    """The full car's 7 modes (:func:`modes` of its continuous model), each named by where its
    kinetic energy is: ``"label"`` is ``"body heave"``, ``"body pitch"``, ``"body roll"``,
    ``"front wheel hop (in phase)"`` / ``"(anti-phase)"`` or the same for ``"rear"`` — the
    degree of freedom (a wheel pair counted together) holding most of the mode's kinetic
    energy — and ``"share"`` that fraction (numpy, eager)."""
    A = np.asarray(continuous_ss(params).A, dtype=float)
    lam, vec = np.linalg.eig(A)
    p = params.as_dict()
    m_u = [p["m_u_front"]] * 2 + [p["m_u_rear"]] * 2
    inertia = np.array([p["m_s"], p["i_pitch"], p["i_roll"]] + m_u)
    out = []
    for s, v in zip(lam, vec.T):
        if s.imag <= 1e-9:
            continue
        vel = np.concatenate([v[4:7], v[11:15]])  # [zdot, thetadot, phidot, ydot x4]
        energy = inertia * np.abs(vel) ** 2
        groups = {"body heave": energy[0], "body pitch": energy[1], "body roll": energy[2],
                  "front wheel hop": energy[3] + energy[4], "rear wheel hop": energy[5] + energy[6]}
        label = max(groups, key=groups.get)
        if label.endswith("wheel hop"):
            left, right = (vel[3], vel[4]) if label.startswith("front") else (vel[5], vel[6])
            label += " (in phase)" if np.real(left * np.conj(right)) > 0 else " (anti-phase)"
        wn = abs(s)
        out.append({"natural_hz": wn / (2 * np.pi), "damped_hz": s.imag / (2 * np.pi), "zeta": -s.real / wn,
                    "label": label, "share": float(max(groups.values()) / energy.sum())})
    return sorted(out, key=lambda m: m["natural_hz"])


def resonances(ss: StateSpace, f_min: float = 0.5, f_max: float | None = None) -> dict[str, float]:
    """Peak frequency [Hz] of |H| per output, ``{"sprung": f, "unsprung": f}``.

    A several-input model (the full car): per output (:func:`output_names`), the peak of
    its row's RMS over the inputs ``√(Σ_j |H_ij|² / n_inputs)``.
    Found on a dense log grid and refined by a parabola through the peak (numpy, eager).
    """
    if f_max is None:
        f_max = 200.0 if ss.dt is None else 0.45 / ss.dt
    f = np.geomspace(f_min, f_max, 20000)
    h = np.asarray(frequency_response_matrix(ss, jnp.asarray(f)))
    mag = np.sqrt(np.mean(np.abs(h) ** 2, axis=2))
    out = {}
    for j, name in enumerate(output_names(ss)):
        i = int(np.argmax(mag[:, j]))
        i = min(max(i, 1), len(f) - 2)
        lf = np.log(f[i - 1 : i + 2])
        lm = np.log(mag[i - 1 : i + 2, j])
        den = lm[0] - 2 * lm[1] + lm[2]
        off = 0.5 * (lm[0] - lm[2]) / den if den != 0 else 0.0
        out[name] = float(np.exp(lf[1] + off * (lf[2] - lf[1])))
    return out
