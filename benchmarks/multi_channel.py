"""Speed of the multi-channel (full car) block kernels against their peers, measured side by side.

    python -m benchmarks.multi_channel            # full-car thesis-like sizes (several minutes on 2 cores)
    python -m benchmarks.multi_channel --quick    # small sizes, a smoke run (not for the README)

Two problems on the full car (``plant.FullCarParams.full_car()``, Tustin at 1 kHz), float32:

* identification, :func:`qcar_jax.kernels.lms_multi_sweep`: 8 outputs × 4 inputs × 700 taps,
  simultaneous uncorrelated low-passed noise on the four actuators, one μ per path and
  configuration;
* control, :func:`qcar_jax.kernels.fxlms_multi_sweep` (variant ``fxlms``): controller
  4 actuators × 4 references (the unsprung desired responses) × 400 taps, models 8 × 4 × 700
  (the plant's impulse response), all 8 error channels, delay 200, one μ per error channel
  and configuration;

at 64 and 256 configurations, each against

* the vmapped ``lax.scan`` of :mod:`qcar_jax.lms_multi` / :mod:`qcar_jax.fxlms_multi`, split
  over the same devices as the kernel (one contiguous part per device, dispatched together);
* a numba ``fastmath`` per-sample loop of the same equations with ``prange`` over
  configurations on all cores (the headline peer) and the same loop serial (timed
  alternately), on fewer configurations (a per-configuration loop's rate does not depend on
  how many there are once every thread has one).

The peers are checked before anything is timed: numba (float64) against the kernel and the
scan on a few configurations; the float32 kernel's final-window RMS error % per channel
against the float64 numba loop. Rates are config-samples/s (configurations × samples per
second of wall time); nominal FLOP/s (FxLMS 2·n_act·n_ref·N·(1 + n_e), LMS 4·n_out·n_in·L per
config-sample) against a 4096² float32 matmul measured in the same run.

Merges key ``multi_channel`` into ``benchmarks/results.json`` (machine, versions, load
average before/after each problem); ``python -m benchmarks.readme_table`` puts it into README.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

try:  # optional extra "bench"
    import numba
except ImportError:  # pragma: no cover - reported in results.json
    numba = None

FS = 1000.0
KEY = "multi_channel"


# ----------------------------------------------------------------------------- numba peers

if numba is not None:

    @numba.njit(fastmath=True, cache=False)
    def _lms_multi_numba_one(u, d, mu, n_taps, e_out, zero):
        # qcar_jax.lms_multi's equations (LMS, one μ per path); doubled circular tap buffers:
        # xb[i, h : h + L] is [u_i,k, u_i,k−1, ...] (newest first), a view LLVM vectorises
        L = n_taps
        n, n_in = u.shape
        n_out = d.shape[1]
        W = np.zeros((n_out, n_in, L), u.dtype)
        xb = np.zeros((n_in, 2 * L), u.dtype)
        h = 0
        for k in range(n):
            h = h - 1 if h > 0 else L - 1
            for i in range(n_in):
                xb[i, h] = u[k, i]
                xb[i, h + L] = u[k, i]
            for o in range(n_out):
                acc = zero
                for i in range(n_in):
                    w = W[o, i]
                    xw = xb[i, h : h + L]
                    for j in range(L):
                        acc += w[j] * xw[j]
                eo = d[k, o] - acc
                e_out[k, o] = eo
                for i in range(n_in):
                    g = mu[o, i] * eo
                    w = W[o, i]
                    xw = xb[i, h : h + L]
                    for j in range(L):
                        w[j] += g * xw[j]
        return W

    @numba.njit(fastmath=True, cache=False)
    def _fxlms_multi_numba_one(r, f, dd, A, B, C, D, eidx, n_taps, mu, e_out, zero):
        # qcar_jax.fxlms_multi's equations (variant fxlms, dac_delay 0, no drive limit);
        # f (n, n_e, n_act, n_ref) filtered references, dd (n, n_out) the delayed desired
        N = n_taps
        n, n_ref = r.shape
        n_e, n_act = f.shape[1], f.shape[2]
        n_out, ns = C.shape
        W = np.zeros((n_act, n_ref, N), r.dtype)
        rb = np.zeros((n_ref, 2 * N), r.dtype)
        fb = np.zeros((n_e, n_act, n_ref, 2 * N), r.dtype)
        x = np.zeros(ns, r.dtype)
        xn = np.zeros(ns, r.dtype)
        u = np.zeros(n_act, r.dtype)
        e = np.zeros(n_out, r.dtype)
        g = np.zeros(n_e, r.dtype)
        h = 0
        for k in range(n):
            h = h - 1 if h > 0 else N - 1
            for q in range(n_ref):
                rb[q, h] = r[k, q]
                rb[q, h + N] = r[k, q]
            for a in range(n_e):
                for i in range(n_act):
                    for q in range(n_ref):
                        v = f[k, a, i, q]
                        fb[a, i, q, h] = v
                        fb[a, i, q, h + N] = v
            for i in range(n_act):
                acc = zero
                for q in range(n_ref):
                    w = W[i, q]
                    rw = rb[q, h : h + N]
                    for j in range(N):
                        acc += w[j] * rw[j]
                u[i] = acc
            for o in range(n_out):
                acc = dd[k, o]
                for m in range(ns):
                    acc -= C[o, m] * x[m]
                for i in range(n_act):
                    acc -= D[o, i] * u[i]
                e[o] = acc
                e_out[k, o] = acc
            for m in range(ns):
                acc = zero
                for q in range(ns):
                    acc += A[m, q] * x[q]
                for i in range(n_act):
                    acc += B[m, i] * u[i]
                xn[m] = acc
            for m in range(ns):
                x[m] = xn[m]
            for a in range(n_e):
                g[a] = mu[a] * e[eidx[a]]
            for i in range(n_act):
                for q in range(n_ref):
                    w = W[i, q]
                    for a in range(n_e):
                        fw = fb[a, i, q, h : h + N]
                        ga = g[a]
                        for j in range(N):
                            w[j] += ga * fw[j]
        return W

    @numba.njit(fastmath=True, parallel=True, cache=False)
    def _lms_multi_numba_prange(u, d, mus, n_taps, W, E, zero):
        for c in numba.prange(mus.shape[0]):
            W[c] = _lms_multi_numba_one(u, d, mus[c], n_taps, E[c], zero)

    @numba.njit(fastmath=True, parallel=True, cache=False)
    def _fxlms_multi_numba_prange(r, f, dd, A, B, C, D, eidx, n_taps, mus, W, E, zero):
        for c in numba.prange(mus.shape[0]):
            W[c] = _fxlms_multi_numba_one(r, f, dd, A, B, C, D, eidx, n_taps, mus[c], E[c], zero)


def _need_numba():
    if numba is None:
        raise RuntimeError("numba is not installed (pip install 'qcar-jax[bench]')")


def lms_multi_numba(u, d, mus, n_taps, *, parallel: bool = False):
    """numba (fastmath) multi-input LMS over configurations ``mus (C, n_out, n_in)`` raw steps:
    weights ``(C, n_out, n_in, L)``, errors ``(C, n, n_out)``; serial, or with ``parallel=True``
    the same loop under ``numba.prange`` over configurations (all cores)."""
    _need_numba()
    u = np.ascontiguousarray(u)
    d = np.ascontiguousarray(d, u.dtype)
    mus = np.ascontiguousarray(mus, u.dtype)
    C, n_out, n_in = mus.shape
    W = np.zeros((C, n_out, n_in, n_taps), u.dtype)
    E = np.zeros((C, len(u), n_out), u.dtype)
    zero = u.dtype.type(0)
    if parallel:
        with numba.parallel_chunksize(1):  # dynamic scheduling: a busy core delays no batch
            _lms_multi_numba_prange(u, d, mus, n_taps, W, E, zero)
        return W, E
    for c in range(C):
        W[c] = _lms_multi_numba_one(u, d, mus[c], n_taps, E[c], zero)
    return W, E


def fxlms_multi_numba(r, f, dd, plant_matrices, error_index, n_taps, mus, *, parallel: bool = False):
    """numba (fastmath) multi-channel FxLMS over configurations ``mus (C, n_e)``: references
    ``r (n, n_ref)``, filtered references ``f (n, n_e, n_act, n_ref)``, delayed desired
    ``dd (n, n_out)``, plant ``(A, B, C, D)``; weights ``(C, n_act, n_ref, N)``, errors
    ``(C, n, n_out)``."""
    _need_numba()
    dt = np.asarray(r).dtype
    r, f, dd = (np.ascontiguousarray(a, dt) for a in (r, f, dd))
    A, B, Cm, D = (np.ascontiguousarray(m, dt) for m in plant_matrices)
    eidx = np.asarray(error_index, np.int64)
    mus = np.ascontiguousarray(mus, dt)
    n_act, n_ref = B.shape[1], r.shape[1]
    W = np.zeros((len(mus), n_act, n_ref, n_taps), dt)
    E = np.zeros((len(mus), len(r), Cm.shape[0]), dt)
    zero = dt.type(0)
    if parallel:
        with numba.parallel_chunksize(1):
            _fxlms_multi_numba_prange(r, f, dd, A, B, Cm, D, eidx, n_taps, mus, W, E, zero)
        return W, E
    for c in range(len(mus)):
        W[c] = _fxlms_multi_numba_one(r, f, dd, A, B, Cm, D, eidx, n_taps, mus[c], E[c], zero)
    return W, E


# ----------------------------------------------------------------------------- vmapped scans


def lms_multi_scan(n_out: int, n_in: int, n_taps: int):
    """The vmapped ``lax.scan`` of :func:`qcar_jax.lms_multi.run` (LMS): ``run(u, d, mus)`` →
    (weights ``(C, n_out, n_in, L)``, errors ``(C, n, n_out)``), jitted."""
    import jax

    from qcar_jax import lms_multi as lm

    @jax.jit
    def run(u, d, mus):
        def one(mu):
            p = lm.make_params(mu, n_taps, dtype=u.dtype)
            final, out = lm.run(lm.init(n_out, n_in, n_taps, u.dtype), u, d, p)
            return final.weights, out.error

        return jax.vmap(one)(mus)

    return run


def fxlms_multi_scan():
    """The vmapped ``lax.scan`` of :func:`qcar_jax.fxlms_multi.run` (variant fxlms) over the
    error channels' raw steps: ``run(setup.inputs, setup.state, setup.params, mus (C, n_e))`` →
    (weights ``(C, n_act, n_ref, N)``, errors ``(C, n, n_out)``), jitted."""
    import jax

    from qcar_jax import fxlms_multi as fm

    @jax.jit
    def run(inputs, state, params, mus):
        def one(mu):
            final, out = fm.run(state, inputs, params._replace(mu=mu))
            return final.weights, out.error

        return jax.vmap(one)(mus)

    return run


def split_over_devices(fn, shared: tuple, mus, devices):
    """``fn(*shared, mus_part)`` for contiguous parts of ``mus`` on each device, dispatched
    before any is awaited (as the kernels' ``devices=``); the parts' outputs as a list."""
    import jax

    parts = np.array_split(np.arange(len(mus)), len(devices))
    outs = []
    for idx, dev in zip(parts, devices):
        args = jax.device_put(shared, dev)
        outs.append(fn(*args, jax.device_put(mus[idx[0] : idx[-1] + 1], dev)))
    return jax.block_until_ready(outs)


# ----------------------------------------------------------------------------- problems


def full_car_plant(dtype=np.float64):
    from qcar_jax import plant

    dss = plant.discretize(plant.continuous_ss(plant.FullCarParams.full_car()), FS, "tustin")
    return plant.StateSpace(*(np.asarray(m, dtype) for m in dss[:4]), dss.dt)


def _lowpassed_noise(rng, n: int, k: int, taps: int = 25) -> np.ndarray:
    """``(n, k)`` mutually uncorrelated noise through a Hann-window FIR low-pass (~40 Hz at 1 kHz),
    unit RMS per column [m/s]."""
    h = np.hanning(taps + 2)[1:-1]
    x = np.stack([np.convolve(rng.standard_normal(n + taps), h)[taps : taps + n] for _ in range(k)], axis=1)
    return x / np.sqrt(np.mean(x**2, axis=0))


def _simulate(ss, u) -> np.ndarray:
    """Plant response ``(n, n_out)`` to ``u (n, n_in)`` (zero initial state, float64 numpy)."""
    A, B, C, D = (np.asarray(m, float) for m in ss[:4])
    x = np.zeros(A.shape[0])
    y = np.zeros((len(u), C.shape[0]))
    for k in range(len(u)):
        y[k] = C @ x + D @ u[k]
        x = A @ x + B @ u[k]
    return y


def lms_problem(n: int, n_taps: int = 700, seed: int = 0):
    """Identification: ``u (n, 4)`` excitation [m/s], ``d (n, 8)`` the full car's response [G]
    plus 1 % noise."""
    rng = np.random.default_rng(seed)
    ss = full_car_plant()
    u = 0.05 * _lowpassed_noise(rng, n, 4)
    d = _simulate(ss, u)
    d += 0.01 * np.std(d, axis=0) * rng.standard_normal(d.shape)
    return {"u": u, "d": d, "n_taps": n_taps, "samples": n}


def lms_mus(prob, n_configs: int, seed: int = 1) -> np.ndarray:
    """``(C, 8, 4)`` raw steps: μ_n log-uniform in [0.005, 0.05] per output and configuration,
    μ_oi = μ_n,o / (L · P_i) (:func:`qcar_jax.lms_multi.raw_steps`' conversion)."""
    rng = np.random.default_rng(seed)
    mu_n = np.exp(rng.uniform(np.log(0.005), np.log(0.05), (n_configs, prob["d"].shape[1], 1)))
    power = np.mean(prob["u"] ** 2, axis=0)
    return mu_n / (prob["n_taps"] * power[None, None, :])


def fxlms_problem(n: int, n_taps: int = 400, l_models: int = 700, delay: int = 200, seed: int = 2):
    """Control: desired = the full car's response to low-passed noise on the four pans; models
    the plant's 700-tap impulse response; references the four unsprung desired responses."""
    from qcar_jax import fxlms_multi as fm
    from qcar_jax import plant
    from qcar_jax.common import channels

    rng = np.random.default_rng(seed)
    ss = full_car_plant()
    desired = _simulate(ss, 0.05 * _lowpassed_noise(rng, n, 4))
    models = np.moveaxis(np.asarray(plant.impulse_response(ss, l_models)), 0, -1)  # (8, 4, L_m)
    names = channels.default_names(desired.shape[1])
    mix = channels.reference_mix("unsprung", names)
    err = tuple(range(desired.shape[1]))
    f = np.asarray(fm.filtered_references(models, desired @ mix))  # (n, n_e, n_act, n_ref)
    dd = np.zeros_like(desired)
    dd[delay:] = desired[: n - delay]
    return {"plant": ss, "desired": desired, "models": models, "mix": mix, "error_index": err, "f": f, "dd": dd,
            "n_taps": n_taps, "l_models": l_models, "delay": delay, "samples": n}


def fxlms_mus(prob, n_configs: int, seed: int = 3) -> np.ndarray:
    """``(C, 8)`` raw steps: μ_n log-uniform in [0.002, 0.02] per error channel and
    configuration, μ_o = μ_n,o / (N · P_f,o) (:mod:`qcar_jax.fxlms_multi`'s conversion)."""
    rng = np.random.default_rng(seed)
    p_f = np.sum(np.mean(prob["f"] ** 2, axis=0), axis=(1, 2))
    mu_n = np.exp(rng.uniform(np.log(0.002), np.log(0.02), (n_configs, len(p_f))))
    return mu_n / (prob["n_taps"] * p_f[None])


# ----------------------------------------------------------------------------- timing


def _best(fn, reps: int):
    """(first-call seconds, best of ``reps`` further calls, last result)."""
    import jax

    t = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return first, best, out


def _numba_rates(call, n_configs: int, n: int, reps: int) -> dict:
    """Serial and prange loops timed alternately (best of ``reps`` each; compiled first)."""
    call(False)
    call(True)
    best = {False: float("inf"), True: float("inf")}
    for _ in range(reps):
        for par in (False, True):
            t = time.perf_counter()
            call(par)
            best[par] = min(best[par], time.perf_counter() - t)
    return {
        "threads": int(numba.get_num_threads()),
        "configs": n_configs,
        "serial": {"run_s": best[False], "config_samples_per_s": n_configs * n / best[False]},
        "parallel": {"run_s": best[True], "config_samples_per_s": n_configs * n / best[True]},
    }


def _row(C, first, best, n, flop, devices) -> dict:
    rate = C * n / best
    return {"configs": C, "devices": devices, "run_s": best, "first_call_s": first, "compile_s": max(0.0, first - best),
            "config_samples_per_s": rate, "gflops_nominal": rate * flop / 1e9}


def _rel(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def _final_rms_pct(E, dd, start) -> np.ndarray:
    """``(C, n_out)`` RMS error % of the samples ≥ ``start`` (``E (C, n, n_out)``, ``dd (n, n_out)``)."""
    e = np.asarray(E, float)[:, start:]
    return 100 * np.sqrt(np.sum(e**2, axis=1) / np.sum(np.asarray(dd, float)[start:] ** 2, axis=0)[None])


def bench_lms(n: int, configs, reps: int, numba_configs: int, block: int | None) -> dict:
    import jax
    import jax.numpy as jnp

    from benchmarks.run import FinalWindowSq
    from qcar_jax.kernels import lms_multi_sweep

    prob = lms_problem(n)
    u, d, L = prob["u"], prob["d"], prob["n_taps"]
    n_out, n_in = d.shape[1], u.shape[1]
    flop = 4 * n_out * n_in * L
    start = n - n // 4
    kw = {} if block is None else {"block": block}
    devs = jax.local_devices()
    u32, d32 = u.astype(np.float32), d.astype(np.float32)
    out = {"problem": {"samples": n, "n_outputs": n_out, "n_inputs": n_in, "n_taps": L, "block": block or 32,
                       "flop_per_config_sample": flop, "final_window": n - start}}
    # checks first: float64 numba == kernel == scan on 3 configurations
    mus3 = lms_mus(prob, 3)
    W_nb, E_nb = lms_multi_numba(u, d, mus3, L)
    W_k, E_k = lms_multi_sweep(u, d, mus3, L, devices=1, **kw)
    out["check"] = {"numba_vs_kernel_weights_rel": _rel(W_nb, W_k), "numba_vs_kernel_errors_rel": _rel(E_nb, E_k)}
    scan = lms_multi_scan(n_out, n_in, L)
    rows, scan_rows = [], []
    for C in configs:
        mus = lms_mus(prob, C).astype(np.float32)
        acc0 = jnp.zeros((C, n_out, 2), jnp.float32)
        first, best, (W, acc) = _best(lambda mus=mus, acc0=acc0: lms_multi_sweep(u32, d32, mus, L, accumulate=FinalWindowSq(start),
                                                             acc0=acc0, **kw), reps)
        rows.append(_row(C, first, best, n, flop, len(devs)))
        print(f"  LMS kernel {C:4d} configs: {rows[-1]['config_samples_per_s'] / 1e6:7.3f} M config-samples/s "
              f"(compile {rows[-1]['compile_s']:.1f} s)", flush=True)
        first, best, parts = _best(lambda mus=mus: split_over_devices(scan, (u32, d32), mus, devs), reps)
        scan_rows.append(_row(C, first, best, n, flop, len(devs)))
        W_s = np.concatenate([np.asarray(p[0]) for p in parts])
        scan_rows[-1]["kernel_vs_scan_weights_rel"] = _rel(W, W_s)
        print(f"  LMS vmapped scan {C:4d}: {scan_rows[-1]['config_samples_per_s'] / 1e6:7.3f} M config-samples/s "
              f"(weights vs kernel {scan_rows[-1]['kernel_vs_scan_weights_rel']:.1e})", flush=True)
        if C == max(configs):
            pct32 = 100 * np.sqrt(np.asarray(acc[..., 0], float) / np.asarray(acc[..., 1], float))
            _, E64 = lms_multi_numba(u, d, lms_mus(prob, C)[:4], L)
            pct64 = _final_rms_pct(E64, d, start)
            out["accuracy_float32"] = {"configs": 4, "max_rel_diff": float(np.max(np.abs(pct32[:4] - pct64) / pct64)),
                                       "rms_error_pct_range": [float(pct64.min()), float(pct64.max())]}
    out["kernel"], out["scan"] = rows, scan_rows
    mus_nb = lms_mus(prob, numba_configs).astype(np.float32)
    out["numba"] = _numba_rates(lambda par: lms_multi_numba(u32, d32, mus_nb, L, parallel=par), numba_configs, n, reps)
    print(f"  LMS numba prange ({out['numba']['threads']} threads): "
          f"{out['numba']['parallel']['config_samples_per_s'] / 1e6:7.3f} M, serial "
          f"{out['numba']['serial']['config_samples_per_s'] / 1e6:7.3f} M", flush=True)
    return out


def bench_fxlms(n: int, configs, reps: int, numba_configs: int, block: int | None) -> dict:
    import jax
    import jax.numpy as jnp

    from benchmarks.run import FinalWindowSq
    from qcar_jax import fxlms_multi as fm
    from qcar_jax import plant
    from qcar_jax.kernels import fxlms_multi_sweep

    prob = fxlms_problem(n)
    ss, desired, models, mix, err = prob["plant"], prob["desired"], prob["models"], prob["mix"], prob["error_index"]
    N, delay = prob["n_taps"], prob["delay"]
    n_out, n_act = np.shape(ss.D)
    n_ref, n_e = mix.shape[1], len(err)
    flop = 2 * n_act * n_ref * N * (1 + n_e)
    start = n - n // 4
    kw = {} if block is None else {"block": block}
    devs = jax.local_devices()
    out = {"problem": {"samples": n, "n_act": n_act, "n_ref": n_ref, "n_taps": N, "n_outputs": n_out,
                       "error_channels": n_e, "l_models": prob["l_models"], "delay": delay, "block": block or 32,
                       "flop_per_config_sample": flop, "final_window": n - start}}
    ref = desired @ mix
    f32 = np.float32
    ss32 = plant.StateSpace(*(np.asarray(m, f32) for m in ss[:4]), ss.dt)
    r32, des32, mod32 = ref.astype(f32), desired.astype(f32), models.astype(f32)
    # checks first: float64 numba == kernel on 2 configurations (float64 when x64 is on)
    mus2 = fxlms_mus(prob, 2)
    W_nb, E_nb = fxlms_multi_numba(ref, prob["f"], prob["dd"], ss[:4], err, N, mus2)
    if jax.config.jax_enable_x64:
        W_k, E_k = fxlms_multi_sweep(ref, desired, ss, models, N, delay, mus2, devices=1, **kw)
        out["check"] = {"numba_vs_kernel_weights_rel": _rel(W_nb, W_k), "numba_vs_kernel_errors_rel": _rel(E_nb, E_k)}
    s = fm.setup(des32, ss32, mod32, N, delay, np.ones(n_e, f32), reference=mix, dtype=jnp.float32)
    scan = fxlms_multi_scan()
    rows, scan_rows = [], []
    for C in configs:
        mus = fxlms_mus(prob, C).astype(f32)
        acc0 = jnp.zeros((C, n_out, 2), jnp.float32)
        first, best, (W, acc) = _best(lambda mus=mus, acc0=acc0: fxlms_multi_sweep(r32, des32, ss32, mod32, N, delay, mus,
                                                               accumulate=FinalWindowSq(start), acc0=acc0, **kw), reps)
        rows.append(_row(C, first, best, n, flop, len(devs)))
        print(f"  FxLMS kernel {C:4d} configs: {rows[-1]['config_samples_per_s'] / 1e6:7.3f} M config-samples/s "
              f"(compile {rows[-1]['compile_s']:.1f} s)", flush=True)
        first, best, parts = _best(lambda mus=mus: split_over_devices(scan, (s.inputs, s.state, s.params), mus, devs), reps)
        scan_rows.append(_row(C, first, best, n, flop, len(devs)))
        W_s = np.concatenate([np.asarray(p[0]) for p in parts])
        scan_rows[-1]["kernel_vs_scan_weights_rel"] = _rel(W, W_s)
        print(f"  FxLMS vmapped scan {C:4d}: {scan_rows[-1]['config_samples_per_s'] / 1e6:7.3f} M config-samples/s "
              f"(weights vs kernel {scan_rows[-1]['kernel_vs_scan_weights_rel']:.1e})", flush=True)
        if C == max(configs):
            pct32 = 100 * np.sqrt(np.asarray(acc[..., 0], float) / np.asarray(acc[..., 1], float))
            _, E64 = fxlms_multi_numba(ref, prob["f"], prob["dd"], ss[:4], err, N, fxlms_mus(prob, C)[:4])
            pct64 = _final_rms_pct(E64, prob["dd"], start)
            out["accuracy_float32"] = {"configs": 4, "max_rel_diff": float(np.max(np.abs(pct32[:4] - pct64) / pct64)),
                                       "rms_error_pct_range": [float(pct64.min()), float(pct64.max())]}
    out["kernel"], out["scan"] = rows, scan_rows
    mus_nb = fxlms_mus(prob, numba_configs).astype(f32)
    f_32, dd32 = prob["f"].astype(f32), prob["dd"].astype(f32)
    out["numba"] = _numba_rates(
        lambda par: fxlms_multi_numba(r32, f_32, dd32, ss32[:4], err, N, mus_nb, parallel=par), numba_configs, n, reps)
    print(f"  FxLMS numba prange ({out['numba']['threads']} threads): "
          f"{out['numba']['parallel']['config_samples_per_s'] / 1e6:7.3f} M, serial "
          f"{out['numba']['serial']['config_samples_per_s'] / 1e6:7.3f} M", flush=True)
    return out


def summarize(res: dict) -> dict:
    """Per problem at the largest configuration count: kernel rate and its ratios against the
    vmapped scan and the parallel / serial numba loops measured in the same run."""
    peak = res["matmul_peak"]["gflops"]
    s = {}
    for name in ("fxlms", "lms"):
        r = res[name]
        k = max(r["kernel"], key=lambda row: row["configs"])
        sc = next(row for row in r["scan"] if row["configs"] == k["configs"])
        nb = r["numba"]
        s[name] = {
            "configs": k["configs"],
            "devices": k["devices"],
            "kernel_config_samples_per_s": k["config_samples_per_s"],
            "kernel_fraction_of_matmul_peak": k["gflops_nominal"] / peak,
            "scan_config_samples_per_s": sc["config_samples_per_s"],
            "numba_threads": nb["threads"],
            "numba_parallel_config_samples_per_s": nb["parallel"]["config_samples_per_s"],
            "numba_serial_config_samples_per_s": nb["serial"]["config_samples_per_s"],
            "speedup_vs_scan": k["config_samples_per_s"] / sc["config_samples_per_s"],
            "speedup_vs_numba_parallel": k["config_samples_per_s"] / nb["parallel"]["config_samples_per_s"],
            "speedup_vs_numba_serial": k["config_samples_per_s"] / nb["serial"]["config_samples_per_s"],
            "float32_metric_max_rel_diff": r["accuracy_float32"]["max_rel_diff"],
        }
    return s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.multi_channel", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short signals, few configurations (a smoke run)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results.json"),
                    help="results file (key 'multi_channel' is merged in)")
    ap.add_argument("--block", type=int, default=None, help="kernel block size T (default: the kernels' default)")
    ap.add_argument("--devices", type=int, default=None,
                    help="CPU devices for the kernels and scans (default: one per core, qcar_jax.use_cpu_cores)")
    args = ap.parse_args(argv)
    if args.block is not None and args.block < 1:
        ap.error(f"--block must be an integer >= 1, got {args.block}")
    _need_numba()
    import qcar_jax

    qcar_jax.use_cpu_cores(args.devices)  # before JAX starts: one host device per core
    import jax

    from benchmarks.run import machine_info, matmul_peak

    jax.config.update("jax_enable_x64", True)  # the float64 checks; the timed runs are float32
    n, configs, reps, nb_c = (600, (16, 32), 1, 4) if args.quick else (2000, (64, 256), 1, 32)
    res = {"quick": bool(args.quick), "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           "machine": machine_info(), "load_avg": {"start": [round(v, 2) for v in os.getloadavg()]}}
    print(f"multi-channel benchmarks ({'quick' if args.quick else 'full'}) on {res['machine']['cpu']}, "
          f"{len(jax.local_devices())} {jax.default_backend()} device(s)", flush=True)
    res["matmul_peak"] = matmul_peak(4096, 2)
    print(f"  matmul 4096² float32: {res['matmul_peak']['gflops']:.1f} GFLOP/s", flush=True)
    for name, bench in (("fxlms", bench_fxlms), ("lms", bench_lms)):
        load0 = [round(v, 2) for v in os.getloadavg()]
        res[name] = bench(n, configs, reps, nb_c, args.block)
        res[name]["load_avg"] = {"start": load0, "end": [round(v, 2) for v in os.getloadavg()]}
    again = matmul_peak(4096, 2)
    if again["gflops"] > res["matmul_peak"]["gflops"]:
        res["matmul_peak"] = again
    res["load_avg"]["end"] = [round(v, 2) for v in os.getloadavg()]
    res["summary"] = summarize(res)
    for name, e in res["summary"].items():
        print(f"  {name}: kernel {e['kernel_config_samples_per_s'] / 1e6:.3f} M = {e['speedup_vs_numba_parallel']:.2f}x "
              f"parallel numba, {e['speedup_vs_numba_serial']:.2f}x serial, {e['speedup_vs_scan']:.2f}x vmapped scan, "
              f"{100 * e['kernel_fraction_of_matmul_peak']:.0f} % of matmul peak", flush=True)
    from benchmarks.scaling import merge_results

    merge_results(args.out, KEY, res)
    print(f"wrote {args.out} (key {KEY!r})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
