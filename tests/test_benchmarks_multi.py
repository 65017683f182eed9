"""The multi-channel benchmark's peers (benchmarks.multi_channel) and its README lines: the numba
loops (serial and prange) equal the lax.scan of qcar_jax.lms_multi / qcar_jax.fxlms_multi on a
small case (2 inputs, 3 outputs, a few taps); no timing here."""

import jax
import numpy as np
import pytest

from benchmarks import multi_channel as mc
from benchmarks import readme_table
from qcar_jax import fxlms_multi as fm
from qcar_jax import lms_multi as lm
from qcar_jax import plant

needs_numba = pytest.mark.skipif(mc.numba is None, reason="numba not installed (bench extra)")


def rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(np.asarray(b))))


@needs_numba
def test_numba_multi_lms_equals_the_scan():
    rng = np.random.default_rng(7)
    n, L = 200, 5
    u = rng.standard_normal((n, 2))
    d = np.stack([np.convolve(u[:, 0], rng.standard_normal(4))[:n] + np.convolve(u[:, 1], rng.standard_normal(4))[:n]
                  for _ in range(3)], axis=1)
    mus = rng.uniform(0.005, 0.03, (3, 3, 2))
    W_p, E_p = mc.lms_multi_numba(u, d, mus, L, parallel=True)
    W_s, E_s = mc.lms_multi_numba(u, d, mus, L)
    assert rel(W_p, W_s) < 1e-12 and rel(E_p, E_s) < 1e-12
    W_r, E_r = mc.lms_multi_scan(3, 2, L)(u, d, mus)  # the benchmark's vmapped scan
    for c in range(3):
        ref = lm.identify(u, d, mus[c], L)
        assert rel(W_p[c], ref.weights) < 1e-10 and rel(E_p[c], ref.error) < 1e-10
        assert rel(W_r[c], ref.weights) < 1e-12 and rel(E_r[c], ref.error) < 1e-12


@needs_numba
def test_numba_multi_fxlms_equals_the_scan():
    rng = np.random.default_rng(8)
    A = rng.standard_normal((4, 4))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    ss = plant.StateSpace(A, rng.standard_normal((4, 2)), rng.standard_normal((3, 4)),
                          0.3 * rng.standard_normal((3, 2)), 1e-3)
    models = np.moveaxis(np.asarray(plant.impulse_response(ss, 6)), 0, -1)
    n, N, delay, err = 200, 5, 2, (0, 2)
    desired = rng.standard_normal((n, 3))
    mix = np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]])
    mus = rng.uniform(0.002, 0.01, (3, 2))
    s = fm.setup(desired, ss, models, N, delay, mus[0], reference=mix, error_channels=err)
    f = np.asarray(s.inputs.regressor)  # (n, n_e, n_act, n_ref)
    dd = np.asarray(s.inputs.desired_delayed)
    W_p, E_p = mc.fxlms_multi_numba(desired @ mix, f, dd, ss[:4], err, N, mus, parallel=True)
    W_s, _ = mc.fxlms_multi_numba(desired @ mix, f, dd, ss[:4], err, N, mus)
    assert rel(W_p, W_s) < 1e-12
    W_r, E_r = mc.fxlms_multi_scan()(s.inputs, s.state, s.params, jax.numpy.asarray(mus))
    for c in range(3):
        assert rel(W_p[c], W_r[c]) < 1e-10 and rel(E_p[c], E_r[c]) < 1e-10


def test_readme_lines_come_from_the_results():
    def entry(k, sc, par, ser):
        return {"configs": 256, "devices": 2, "kernel_config_samples_per_s": k, "scan_config_samples_per_s": sc,
                "numba_threads": 2, "numba_parallel_config_samples_per_s": par,
                "numba_serial_config_samples_per_s": ser, "speedup_vs_scan": k / sc,
                "speedup_vs_numba_parallel": k / par, "speedup_vs_numba_serial": k / ser,
                "kernel_fraction_of_matmul_peak": 0.42, "float32_metric_max_rel_diff": 2.5e-7}

    res = {"created": "2026-01-02T03:04:05Z", "quick": False,
           "load_avg": {"start": [1.0, 1.0, 1.0], "end": [2.0, 1.5, 1.0]}, "matmul_peak": {"n": 4096, "gflops": 30.0},
           "fxlms": {"problem": {"n_act": 4, "n_ref": 4, "n_taps": 400, "n_outputs": 8, "l_models": 700,
                                 "error_channels": 8, "delay": 200, "samples": 2000}},
           "lms": {"problem": {"n_outputs": 8, "n_inputs": 4, "n_taps": 700, "samples": 2000}},
           "summary": {"fxlms": entry(3e5, 1e5, 1.5e5, 0.8e5), "lms": entry(1e5, 2e5, 2e5, 1e5)}}
    text = "\n".join(readme_table.multi_channel_lines(res))
    assert "FxLMS 4×4×400 controller, models 8×4×700, 8 error channels, delay 200" in text
    assert "0.3 M (2 devices)" in text and "| 3.00× |" in text and "**2.00×**" in text
    assert "**0.50×** — **the parallel numba loop is faster**" in text and "42 %" in text
    assert "[1.0, 1.0, 1.0] before" in text and "30 GFLOP/s" in text
    assert readme_table.multi_channel_lines(None) == []
