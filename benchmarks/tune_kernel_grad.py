"""Gradients through the fast kernels (qcar_jax.kernels) vs the scans and central differences.

The kernels are pure JAX, so ``jax.grad`` goes through them as through the plain scans of
:mod:`qcar_jax.tune.gradients`. This script checks, in float64, that the gradient of the final-window
error power (dB) w.r.t. log μ_n per path, leakage and (FxLMS) the reference weights is the
same through ``kernels.fxlms_sweep`` / ``kernels.lms_sweep`` as through the scans, and equal
to central finite differences. It is not a test because compiling the kernels' reverse pass
takes ≈35 s of CPU even for a tiny problem.

    python benchmarks/tune_kernel_grad.py
"""

from __future__ import annotations

import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import scipy.signal

from qcar_jax import fxlms, kernels, plant
from qcar_jax.tune import gradients as tune

FS = 1000.0


def central_fd(f, hyper, rel=1e-5):
    flat, unravel = jax.flatten_util.ravel_pytree(hyper)
    f = jax.jit(f)
    out = []
    for i in range(flat.size):
        h = rel * (abs(float(flat[i])) or 1.0)
        e = jnp.zeros_like(flat).at[i].set(h)
        out.append((float(f(unravel(flat + e))) - float(f(unravel(flat - e)))) / (2 * h))
    return np.array(out)


def grad_flat(f, hyper):
    t0 = time.perf_counter()
    g = jax.jit(jax.grad(f))(hyper)
    return np.asarray(jax.flatten_util.ravel_pytree(g)[0]), time.perf_counter() - t0


def noise(seed, n, cutoff):
    b, a = scipy.signal.butter(4, cutoff, fs=FS)
    u = scipy.signal.lfilter(b, a, np.random.default_rng(seed).standard_normal(n))
    return 0.05 * u / np.sqrt(np.mean(u**2))


def main() -> int:
    p = plant.QuarterCarParams.thesis()
    dss = plant.discretize(plant.continuous_ss(p), FS)
    zoh = plant.discretize(plant.continuous_ss(p), FS, "zoh")
    n, taps, delay, window = 800, 16, 10, 300
    d = plant.simulate(zoh, jnp.asarray(noise(0, n, 50.0)))
    models = jnp.asarray(plant.impulse_response(dss, 32)).T
    d_del = fxlms.delayed(d, delay)

    def fx_scan(h):
        e, dd, _, _ = tune.control_run(h, d, dss, models, n_taps=taps, delay=delay, fs=FS)
        return tune.combine(tune.error_power_ratio(e, dd, "final_window", window)[None])

    def fx_kernel(h):
        r = fxlms.reference_signal(d, h["reference"])
        f = fxlms.filtered_reference(r, models)
        mu = jnp.exp(h["log_mu_n"]) / (taps * jnp.mean(f**2, axis=0))
        _, err = kernels.fxlms_sweep(
            r, d, dss, models, taps, delay, mu[None], leakage=h["leakage"], block=32
        )
        return tune.combine(tune.error_power_ratio(err[0], d_del, "final_window", window)[None])

    hf = {
        "log_mu_n": jnp.log(jnp.array([0.005, 0.1])),
        "leakage": jnp.array(0.3),
        "reference": jnp.array([0.3, 1.0]),
    }
    g_scan, _ = grad_flat(fx_scan, hf)
    g_kern, t = grad_flat(fx_kernel, hf)
    fd = central_fd(fx_kernel, hf)
    print(
        f"FxLMS (leakage, log mu_n s/u, reference w_s/w_u): kernel grad {g_kern} (compile+run {t:.1f} s)"
    )
    print(
        f"  scan grad {g_scan}; max |kernel - scan|/|scan| = {np.max(np.abs(g_kern - g_scan) / np.abs(g_scan)):.2e}; "
        f"max |kernel - FD|/|FD| = {np.max(np.abs(g_kern - fd) / np.abs(fd)):.2e}"
    )

    x = jnp.asarray(noise(1, n, 60.0))
    y = plant.simulate(dss, x)

    def id_scan(h):
        _, e = tune.id_run(h, x, y, taps)
        return tune.combine(tune.error_power_ratio(e, y, "final_window", window)[None])

    def id_kernel(h):
        mu = jnp.exp(h["log_mu_n"]) / (taps * jnp.mean(x**2))
        errs = [
            kernels.lms_sweep(x, y[:, i], mu[i : i + 1], taps, leakage=h["leakage"], block=32)[1][0]
            for i in range(2)
        ]
        return tune.combine(
            tune.error_power_ratio(jnp.stack(errs, axis=1), y, "final_window", window)[None]
        )

    hi = {"log_mu_n": jnp.log(jnp.array([0.05, 0.2])), "leakage": jnp.array(2e-4)}
    g_scan, _ = grad_flat(id_scan, hi)
    g_kern, t = grad_flat(id_kernel, hi)
    fd = central_fd(id_kernel, hi)
    print(f"LMS (leakage, log mu_n s/u): kernel grad {g_kern} (compile+run {t:.1f} s)")
    print(
        f"  scan grad {g_scan}; max |kernel - scan|/|scan| = {np.max(np.abs(g_kern - g_scan) / np.abs(g_scan)):.2e}; "
        f"max |kernel - FD|/|FD| = {np.max(np.abs(g_kern - fd) / np.abs(fd)):.2e}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
