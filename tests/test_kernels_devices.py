"""The sweep kernels split over several devices give the one-device answer.

Runs in a subprocess with 2 forced host CPU devices (the device count is fixed when JAX
starts). Reference: the same kernel on one device (whose equality to the per-sample loops
is tested in test_kernels.py); float64, so equal to rounding.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent(
    r"""
    import json, sys
    import qcar_jax
    assert qcar_jax.use_cpu_cores(2) == 2
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from qcar_jax import kernels, plant
    from qcar_jax.kernels import _devices

    out = {"n_devices": len(jax.local_devices())}
    rng = np.random.default_rng(3)
    n, C = 700, 40
    dss = plant.discretize(plant.continuous_ss(plant.QuarterCarParams.thesis()), 1000.0, "tustin")
    r = rng.standard_normal(n) * 0.1
    desired = np.asarray(plant.simulate(dss, rng.standard_normal(n) * 0.05))
    models = np.asarray(plant.impulse_response(dss, 30)).T
    mu = np.stack([rng.uniform(0.0, 0.02, C), rng.uniform(0.01, 0.2, C)], axis=1)
    delay = rng.integers(0, 12, C)
    n_active = rng.choice([20, 32, 40], C)

    def rel(a, b):
        a, b = np.asarray(a, float), np.asarray(b, float)
        return float(np.max(np.abs(a - b)) / max(np.max(np.abs(a)), 1e-300))

    def acc_fn(acc, k0, err, aux):
        return acc + jnp.sum(jnp.square(err), axis=1)

    # FxLMS: per-configuration delays, leakage and lengths, traces and an accumulator
    kw = dict(leakage=np.linspace(0.0, 1e-3, C), n_active=n_active, block=16, return_info=True)
    W1, tr1, i1 = kernels.fxlms_sweep(r, desired, dss, models, 40, delay, mu, devices=1, **kw)
    W2, tr2, i2 = kernels.fxlms_sweep(r, desired, dss, models, 40, delay, mu, devices=None, **kw)
    out["fx_devices"] = [d.id for d in tr2.devices()]
    out["fx_w"] = rel(W1, W2)
    out["fx_traces"] = rel(tr1, tr2)
    out["fx_info"] = bool(np.array_equal(i1.diverged, i2.diverged) and np.array_equal(i1.diverged_at, i2.diverged_at))
    acc0 = jnp.zeros((C, 2))
    _, a1 = kernels.fxlms_sweep(r, desired, dss, models, 40, 5, mu, devices=1, accumulate=acc_fn, acc0=acc0)
    _, a2 = kernels.fxlms_sweep(r, desired, dss, models, 40, 5, mu, devices=2, accumulate=acc_fn, acc0=acc0)
    out["fx_acc"] = rel(a1, a2)

    # LMS with NLMS, and a diverging configuration inside the second device's part
    x = rng.standard_normal(n)
    d = np.convolve(x, rng.standard_normal(12) * 0.3)[:n]
    mu_l = np.geomspace(0.005, 0.5, C)
    mu_l[-3] = 40.0
    W1, e1, i1 = kernels.lms_sweep(x, d, mu_l, 24, devices=1, block=32, return_info=True)
    W2, e2, i2 = kernels.lms_sweep(x, d, mu_l, 24, devices=None, block=32, return_info=True)
    ok = ~np.asarray(i1.diverged)
    out["lms_w"] = rel(np.asarray(W1)[ok], np.asarray(W2)[ok])
    out["lms_err"] = rel(np.asarray(e1)[ok], np.asarray(e2)[ok])
    out["lms_diverged"] = [int(np.sum(i1.diverged)), int(np.sum(i2.diverged)), bool(np.asarray(i2.diverged)[-3])]
    out["lms_info"] = bool(np.array_equal(i1.diverged_at, i2.diverged_at))

    # when the split is not possible: few configurations, traced inputs, scalar acc leaf
    out["few"] = len(_devices.resolve(None, 20))
    out["scalar_acc"] = len(_devices.resolve(None, C, acc0={"a": jnp.zeros((C,)), "b": jnp.zeros(())}))
    g = jax.grad(lambda m: jnp.sum(kernels.lms_sweep(x, d, m, 24, block=32)[0] ** 2))(jnp.asarray(mu_l[:C - 5]))
    out["grad_finite"] = bool(np.all(np.isfinite(np.asarray(g))))
    try:
        kernels.lms_sweep(x, d, mu_l, 24, devices=3)
        out["bad"] = None
    except ValueError as exc:
        out["bad"] = str(exc)
    print("RESULT " + json.dumps(out))
    """
)


@pytest.fixture(scope="module")
def result():
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join(
        f for f in env.get("XLA_FLAGS", "").split() if "force_host_platform_device_count" not in f
    )
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(l for l in proc.stdout.splitlines() if l.startswith("RESULT "))
    return json.loads(line[len("RESULT ") :])


def test_two_devices_are_used(result):
    assert result["n_devices"] == 2
    assert result["fx_devices"] == [0]  # results are gathered on the first device


def test_fxlms_split_equals_one_device(result):
    assert result["fx_w"] < 1e-12
    assert result["fx_traces"] < 1e-12
    assert result["fx_acc"] < 1e-12
    assert result["fx_info"]


def test_lms_split_equals_one_device_and_contains_divergence(result):
    assert result["lms_w"] < 1e-12
    assert result["lms_err"] < 1e-12
    n1, n2, flagged = result["lms_diverged"]
    assert n1 == n2 >= 1 and flagged
    assert result["lms_info"]


def test_split_falls_back_to_one_device(result):
    assert result["few"] == 1  # 20 configurations: fewer than 16 per device on 2 devices
    assert result["scalar_acc"] == 1  # an accumulator leaf without a configuration axis
    assert result["grad_finite"]  # traced inputs (grad) run on one device


def test_bad_device_count_names_the_argument(result):
    assert result["bad"] is not None and "devices" in result["bad"] and "2" in result["bad"]


def test_use_cpu_cores_after_jax_started():
    import jax

    import qcar_jax

    if "force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        pytest.skip("XLA_FLAGS already fixes the device count")
    have = len(jax.devices("cpu"))  # starts the backend in this process
    assert qcar_jax.use_cpu_cores(have) == have
    with pytest.raises(RuntimeError, match="before JAX starts"):
        qcar_jax.use_cpu_cores(have + 2)
    assert qcar_jax.use_cpu_cores(have + 2, strict=False) == have
    assert "force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", "")
    with pytest.raises(ValueError, match="n must be >= 1"):
        qcar_jax.use_cpu_cores(0)
