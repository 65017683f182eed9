"""Signal tools: Butterworth designs and cascades, a JAX ``lfilter`` / ``sosfilt`` with
state in and state out, band-limited noise, and power envelopes in dB.

Filter *design* happens at configuration time in numpy/scipy (the coefficients are
constants of a run); *filtering* is a ``lax.scan`` so it jit/vmap/grad-s and runs on any
device. A filter spec is a mapping ``{"order": int, "cutoff_hz": float, "btype": "low"}``
(``btype`` optional: ``low`` | ``high``), and a cascade is a list of them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal

__all__ = [
    "butter",
    "butter_sos",
    "cascade",
    "cascade_sos",
    "lfilter",
    "sosfilt",
    "band_limited_noise",
    "power_envelope",
    "power_envelope_db",
]

_BTYPES = ("low", "high")


def _check_design(order, cutoff_hz, fs, btype) -> None:
    if not isinstance(order, (int, np.integer)) or isinstance(order, bool) or order < 1:
        raise ValueError(f"order must be an integer >= 1, got {order!r}")
    if not (fs > 0):
        raise ValueError(f"fs must be > 0 Hz, got {fs!r}")
    if not (0 < cutoff_hz < fs / 2):
        raise ValueError(f"cutoff_hz must be in (0, fs/2) = (0, {fs / 2:g}) Hz, got {cutoff_hz!r}")
    if btype not in _BTYPES:
        raise ValueError(f"btype must be one of {_BTYPES}, got {btype!r}")


def butter(order: int, cutoff_hz: float, fs: float, btype: str = "low") -> tuple[np.ndarray, np.ndarray]:
    """Digital Butterworth ``(b, a)`` (numpy float64), as ``scipy.signal.butter``."""
    _check_design(order, cutoff_hz, fs, btype)
    b, a = scipy.signal.butter(order, cutoff_hz, btype=btype, fs=fs)
    return np.asarray(b, float), np.asarray(a, float)


def butter_sos(order: int, cutoff_hz: float, fs: float, btype: str = "low") -> np.ndarray:
    """Digital Butterworth in second-order sections ``(n_sections, 6)``."""
    _check_design(order, cutoff_hz, fs, btype)
    return np.asarray(scipy.signal.butter(order, cutoff_hz, btype=btype, fs=fs, output="sos"), float)


def _spec_args(spec: Mapping, where: str):
    if not isinstance(spec, Mapping):
        raise ValueError(f"{where} must be a mapping with keys order, cutoff_hz[, btype], got {spec!r}")
    unknown = set(spec) - {"order", "cutoff_hz", "btype"}
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: order, cutoff_hz, btype")
    for key in ("order", "cutoff_hz"):
        if key not in spec:
            raise ValueError(f"{where}: missing key {key!r}")
    return spec["order"], float(spec["cutoff_hz"]), spec.get("btype", "low")


def cascade(filters: Sequence[Mapping], fs: float) -> tuple[np.ndarray, np.ndarray]:
    """Transfer function ``(b, a)`` of a cascade of Butterworth specs (product of polynomials).

    The rig excitation of §6.3.2 is ``[{"order": 1, "cutoff_hz": 4}, {"order": 4, "cutoff_hz": 85}]``.
    """
    b, a = np.array([1.0]), np.array([1.0])
    for i, spec in enumerate(filters):
        order, cutoff, btype = _spec_args(spec, f"filters[{i}]")
        bi, ai = butter(order, cutoff, fs, btype)
        b, a = np.polymul(b, bi), np.polymul(a, ai)
    return b, a


def cascade_sos(filters: Sequence[Mapping], fs: float) -> np.ndarray:
    """The same cascade in second-order sections ``(n_sections, 6)`` (numerically robust)."""
    if len(filters) == 0:
        return np.array([[1.0, 0.0, 0.0, 1.0, 0.0, 0.0]])
    sections = []
    for i, spec in enumerate(filters):
        order, cutoff, btype = _spec_args(spec, f"filters[{i}]")
        sections.append(butter_sos(order, cutoff, fs, btype))
    return np.concatenate(sections, axis=0)


def lfilter(b, a, x, zi=None):
    """IIR filter of a 1-D signal, as ``scipy.signal.lfilter``.

    Direct form II transposed in a ``lax.scan``.

    Args:
      b: ``(nb,)`` numerator. a: ``(na,)`` denominator (``a[0] != 0``).
      x: ``(n,)`` signal.
      zi: ``(max(na, nb) - 1,)`` initial state, or None for zero state.

    Returns:
      ``y (n,)`` when ``zi`` is None, else ``(y, zf)`` with the final state, so filtering
      block by block (passing ``zf`` on as ``zi``) equals filtering in one shot.
    """
    b = jnp.atleast_1d(jnp.asarray(b))
    a = jnp.atleast_1d(jnp.asarray(a))
    x = jnp.asarray(x)
    if b.ndim != 1 or a.ndim != 1:
        raise ValueError("b and a must be 1-D coefficient arrays")
    if x.ndim != 1:
        raise ValueError(f"x must be 1-D (n,), got shape {x.shape}")
    n = max(a.shape[0], b.shape[0])
    dtype = jnp.result_type(b.dtype, a.dtype, x.dtype, jnp.float32)
    m = n - 1
    if zi is None:
        z0 = jnp.zeros((m,), dtype)
    else:
        z0 = jnp.asarray(zi, dtype)
        if z0.shape != (m,):
            raise ValueError(f"zi must have shape ({m},), got {z0.shape}")
    y, zf = _lfilter(b.astype(dtype), a.astype(dtype), x.astype(dtype), z0)
    return y if zi is None else (y, zf)


@jax.jit
def _lfilter(b, a, x, z0):
    """:func:`lfilter` of checked arguments, all of one dtype: ``(y, zf)`` (one compile per shape)."""
    n, dtype = z0.shape[0] + 1, x.dtype
    b = jnp.zeros((n,), dtype).at[: b.shape[0]].set(b)
    a = jnp.zeros((n,), dtype).at[: a.shape[0]].set(a)
    b, a = b / a[0], a / a[0]
    if n == 1:
        return b[0] * x, z0

    def step(z, xk):
        yk = b[0] * xk + z[0]
        znew = jnp.concatenate([z[1:], jnp.zeros((1,), dtype)]) + b[1:] * xk - a[1:] * yk
        return znew, yk

    zf, y = jax.lax.scan(step, z0, x)
    return y, zf


def sosfilt(sos, x, zi=None):
    """Cascade of second-order sections, as ``scipy.signal.sosfilt``.

    Args:
      sos: ``(n_sections, 6)`` rows ``[b0, b1, b2, a0, a1, a2]``.
      x: ``(n,)`` signal. zi: ``(n_sections, 2)`` or None.

    Returns ``y`` or ``(y, zf)`` as :func:`lfilter`.
    """
    sos = jnp.asarray(sos)
    x = jnp.asarray(x)
    if sos.ndim != 2 or sos.shape[1] != 6:
        raise ValueError(f"sos must have shape (n_sections, 6), got {sos.shape}")
    if x.ndim != 1:
        raise ValueError(f"x must be 1-D (n,), got shape {x.shape}")
    dtype = jnp.result_type(sos.dtype, x.dtype, jnp.float32)
    ns = sos.shape[0]
    if zi is None:
        z0 = jnp.zeros((ns, 2), dtype)
    else:
        z0 = jnp.asarray(zi, dtype)
        if z0.shape != (ns, 2):
            raise ValueError(f"zi must have shape ({ns}, 2), got {z0.shape}")
    y, zf = _sosfilt(sos.astype(dtype), x.astype(dtype), z0)
    return y if zi is None else (y, zf)


@jax.jit
def _sosfilt(sos, x, z0):
    """:func:`sosfilt` of checked arguments, all of one dtype: ``(y, zf)`` (one compile per shape)."""
    b = sos[:, :3] / sos[:, 3:4]
    a = sos[:, 3:] / sos[:, 3:4]

    def step(z, xk):
        def section(v, args):
            bi, ai, zi_ = args
            yk = bi[0] * v + zi_[0]
            z1 = bi[1] * v - ai[1] * yk + zi_[1]
            z2 = bi[2] * v - ai[2] * yk
            return yk, jnp.stack([z1, z2])

        yk, znew = jax.lax.scan(section, xk, (b, a, z))
        return znew, yk

    zf, y = jax.lax.scan(step, z0, x)
    return y, zf


def band_limited_noise(key, n: int, filters: Sequence[Mapping], rms: float, fs: float = 1000.0, dtype=None):
    """Gaussian white noise shaped by a Butterworth cascade, scaled to sample RMS ``rms``.

    Args:
      key: ``jax.random`` key. n: number of samples. filters: list of filter specs.
      rms: target RMS of the returned signal (its units are the caller's: m/s for a road
        velocity excitation). fs: sample rate [Hz].

    Returns ``(n,)`` array.
    """
    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n!r}")
    if not (float(rms) > 0):
        raise ValueError(f"rms must be > 0, got {rms!r}")
    sos = cascade_sos(filters, fs)
    dtype = dtype or jnp.zeros(()).dtype
    w = jax.random.normal(key, (int(n),), dtype=dtype)
    y = sosfilt(jnp.asarray(sos, dtype), w)
    return y * (rms / jnp.sqrt(jnp.mean(y**2)))


def power_envelope(x, fs: float, cutoff_hz: float = 0.3, order: int = 2):
    """The squared signal low-passed by a Butterworth of ``order`` at ``cutoff_hz`` (linear power).

    ``x`` is ``(n,)`` or ``(n, channels)``; filtered along axis 0.
    """
    x = jnp.asarray(x)
    if x.ndim not in (1, 2):
        raise ValueError(f"x must be (n,) or (n, channels), got shape {x.shape}")
    return _power_envelope(x, jnp.asarray(butter_sos(order, cutoff_hz, fs), x.dtype))


@jax.jit
def _power_envelope(x, sos):
    sq = x**2
    if sq.ndim == 1:
        return sosfilt(sos.astype(sq.dtype), sq)
    return jax.vmap(lambda c: sosfilt(sos.astype(sq.dtype), c), in_axes=1, out_axes=1)(sq)


def power_envelope_db(x, fs: float, cutoff_hz: float = 0.3, order: int = 2, floor: float = 1e-30):
    """Power envelope in dB: 10·log10 of :func:`power_envelope` (floored to stay finite).

    The thesis shows 2-pole 0.3 Hz in simulation (§5.2.3) and 4th-order 0.1 Hz on the rig
    (§6.3.3).
    """
    p = power_envelope(x, fs, cutoff_hz, order)
    return 10.0 * jnp.log10(jnp.maximum(p, floor))
