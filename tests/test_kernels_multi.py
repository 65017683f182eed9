"""The multi-channel block kernels (qcar_jax.kernels: lms_multi_sweep, fxlms_multi_sweep) against
the sample-by-sample lax.scan of qcar_jax.lms_multi / qcar_jax.fxlms_multi (themselves tested
against per-sample numpy loops): weights and errors to 1e-12 (relative to their largest value)
in float64, for several block sizes (one not dividing the length), NLMS, leakage, per-configuration
delays, an error-channel subset; float32 metrics to 1e-5; divergence contained per configuration.
Small problems: 2 inputs, 3 outputs, a few taps, a few hundred samples."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qcar_jax import fxlms_multi as fm
from qcar_jax import lms_multi as lm
from qcar_jax import plant
from qcar_jax.kernels import fxlms_multi_sweep, lms_multi_sweep

TOL = 1e-12


@jax.jit
def _vmapped_lms_scan(u, d, mus, leak, normalized):
    """The plain vmapped lax.scan of qcar_jax.lms_multi over configurations (6 taps)."""
    def one(mu, lk):
        p = lm.make_params(mu, 6, normalized=normalized, leakage=lk, dtype=u.dtype)
        final, out = lm.run(lm.init(3, 2, 6, u.dtype), u, d, p)
        return final.weights, out.error
    return jax.vmap(one)(mus, leak)


def rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(np.asarray(b))))


@pytest.fixture(scope="module")
def lms_case():
    rng = np.random.default_rng(11)
    n = 230
    u = np.stack([np.convolve(rng.standard_normal(n), [1.0, 0.5])[:n] for _ in range(2)], axis=1)
    h = rng.standard_normal((3, 2, 5)) * np.exp(-np.arange(5) / 2)
    d = np.stack([sum(np.convolve(u[:, i], h[o, i])[:n] for i in range(2)) for o in range(3)], axis=1)
    d += 0.05 * rng.standard_normal(d.shape)
    return u, d


def test_lms_multi_equals_scan_and_contains_divergence(lms_case):
    block = 7  # does not divide n = 230: a last, shorter block
    u, d = lms_case
    L = 6
    rng = np.random.default_rng(0)
    mus = rng.uniform(0.01, 0.05, (4, 3, 2))
    mus[2] = 40.0  # diverges; must not touch the others
    W, E, info = lms_multi_sweep(u, d, mus, L, block=block, return_info=True)
    assert W.shape == (4, 3, 2, L) and E.shape == (4, len(u), 3)
    np.testing.assert_array_equal(np.asarray(info.diverged), [False, False, True, False])
    assert 0 <= int(info.diverged_at[2]) < len(u) and np.all(np.asarray(info.diverged_at)[[0, 1, 3]] == -1)
    assert np.isnan(np.asarray(E[2, -1])).all()
    Wr, Er = _vmapped_lms_scan(jnp.asarray(u), jnp.asarray(d), jnp.asarray(mus), jnp.zeros(4), False)
    for c in (0, 1, 3):
        assert rel(W[c], Wr[c]) < TOL and rel(E[c], Er[c]) < TOL


def test_lms_multi_nlms_leakage_per_config(lms_case):
    u, d = lms_case
    L = 6
    mus = np.array([[0.1], [0.3], [0.2]])  # one NLMS step per configuration (0.7× on input 1)
    mus = np.broadcast_to(mus[:, :, None], (3, 3, 2)) * np.array([1.0, 0.7])
    leak = np.array([0.0, 0.05, 0.2])
    W, E = lms_multi_sweep(u, d, mus, L, normalized=True, leakage=leak, block=10)  # divides 230
    Wr, Er = _vmapped_lms_scan(jnp.asarray(u), jnp.asarray(d), jnp.asarray(mus), jnp.asarray(leak), True)
    for c in range(3):
        assert rel(W[c], Wr[c]) < TOL and rel(E[c], Er[c]) < TOL


@pytest.fixture(scope="module")
def fx_case():
    rng = np.random.default_rng(5)
    A = rng.standard_normal((4, 4))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    ss = plant.StateSpace(A, rng.standard_normal((4, 2)), rng.standard_normal((3, 4)),
                          0.3 * rng.standard_normal((3, 2)), 1e-3)
    models = np.moveaxis(np.asarray(plant.impulse_response(ss, 8)), 0, -1)
    models = models + 0.05 * rng.standard_normal(models.shape)  # imperfect identification
    n = 250
    desired = np.stack([np.convolve(rng.standard_normal(n), np.ones(3) / 3)[:n] for _ in range(3)], axis=1)
    mix = np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]])
    return ss, models, desired, mix


@functools.cache
def _scan_fn(fx_id, err):
    """fxlms_multi.setup + run (the lax.scan) vmapped over configurations' μ, Δ and leakage,
    jitted once per error-channel selection."""
    ss, models, desired, mix = _FX[fx_id]

    @jax.jit
    def run(mus, delays, leakage):
        def one(mu, delay, lk):
            s = fm.setup(desired, ss, models, 6, delay, mu, reference=mix, error_channels=err, leakage=lk)
            final, out = fm.run(s.state, s.inputs, s.params)
            return final.weights, out.error, s.inputs.desired_delayed
        return jax.vmap(one)(mus, delays, leakage)

    return run


_FX = {}


def _scan(fx_case, mus, delays, err, leakage):
    """(weights, errors, desired_delayed) of the scan per configuration."""
    _FX[id(fx_case)] = fx_case
    run = _scan_fn(id(fx_case), tuple(err))
    C = len(mus)
    return run(jnp.asarray(mus), jnp.broadcast_to(jnp.asarray(delays), (C,)), jnp.broadcast_to(jnp.asarray(leakage, float), (C,)))


@pytest.mark.parametrize("block,err,delays,leak", [
    (7, (0, 1, 2), 2, 0.0),  # shared delay, block not dividing n = 250
    (10, (1, 2), np.array([0, 3, 5]), np.array([0.0, 0.3, 1.0])),  # subset, per-config delays, leakage
])
def test_fxlms_multi_equals_scan(fx_case, block, err, delays, leak):
    ss, models, desired, mix = fx_case
    mus = np.random.default_rng(1).uniform(0.002, 0.02, (3, len(err)))
    W, E = fxlms_multi_sweep(desired @ mix, desired, ss, models, 6, delays, mus, error_channels=err, leakage=leak,
                             block=block)
    assert W.shape == (3, 2, 2, 6) and E.shape == (3, len(desired), 3)
    Wr, Er, _ = _scan(fx_case, mus, delays, err, leak)
    for c in range(3):
        assert rel(W[c], Wr[c]) < TOL and rel(E[c], Er[c]) < TOL


@dataclasses.dataclass(frozen=True)
class LastWindowSq:
    """Σ e² and Σ desired² per configuration and output over samples ≥ ``start``."""

    start: int

    def __call__(self, acc, k0, err, aux):
        w = (k0 + jnp.arange(err.shape[1]) >= self.start)[None, :, None]
        d = jnp.broadcast_to(aux["desired"], err.shape)
        return acc + jnp.stack([jnp.sum(jnp.where(w, jnp.square(err), 0.0), axis=1),
                                jnp.sum(jnp.where(w, jnp.square(d), 0.0), axis=1)], axis=-1)


def test_float32_metrics_match_float64_scan(fx_case):
    """The kernel in float32, metrics through ``accumulate``: per-channel RMS error % of the last
    100 samples equals the float64 scan's to 1e-5 (relative)."""
    ss, models, desired, mix = fx_case
    mus = np.array([[0.01, 0.01, 0.02], [0.02, 0.005, 0.01], [0.005, 0.02, 0.01]])
    f32 = np.float32
    ss32 = plant.StateSpace(*(np.asarray(m, f32) for m in ss[:4]), ss.dt)
    acc0 = jnp.zeros((3, 3, 2), jnp.float32)
    start = len(desired) - 100
    W, acc = fxlms_multi_sweep((desired @ mix).astype(f32), desired.astype(f32), ss32, models.astype(f32), 6, 1,
                               mus.astype(f32), block=10, accumulate=LastWindowSq(start), acc0=acc0)
    assert W.dtype == jnp.float32
    got = 100 * np.sqrt(np.asarray(acc[..., 0], float) / np.asarray(acc[..., 1], float))
    _, Er, dd = _scan(fx_case, mus, 1, (0, 1, 2), 0.0)
    want = 100 * np.sqrt(np.sum(np.asarray(Er)[:, start:] ** 2, axis=1) / np.sum(np.asarray(dd)[:, start:] ** 2, axis=1))
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_bad_input_names_the_argument(fx_case, lms_case):
    ss, models, desired, mix = fx_case
    u, d = lms_case
    with pytest.raises(ValueError, match="mu must have shape"):
        lms_multi_sweep(u, d, np.ones((2, 5)), 4)
    with pytest.raises(ValueError, match="same length"):
        lms_multi_sweep(u, d[:-1], np.ones(2), 4)
    with pytest.raises(ValueError, match="models must have shape"):
        fxlms_multi_sweep(desired @ mix, desired, ss, models[:2], 6, 0, np.ones((1, 3)))
    with pytest.raises(ValueError, match="error_channels"):
        fxlms_multi_sweep(desired @ mix, desired, ss, models, 6, 0, np.ones((1, 1)), error_channels=(5,))
    with pytest.raises(ValueError, match="delay"):
        fxlms_multi_sweep(desired @ mix, desired, ss, models, 6, -1, np.ones((1, 3)))
