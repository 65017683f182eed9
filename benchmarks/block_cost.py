"""Where the FxLMS block kernel's time goes, against the GEMMs it cannot avoid — one run.

    python -m benchmarks.block_cost                 # thesis rig sizes, 256 configurations
    python -m benchmarks.block_cost --quick         # shorter signal, fewer repeats
    python -m benchmarks.block_cost --blocks 24,48  # block sizes T to compare

Per block of T samples the kernel's nominal flops (6·N per config-sample) are two GEMMs
against the (N × C) weight matrix: the drives ``u = R·W`` ((T×N)·(N×C)) and the update
``W + F·g`` ((N×2T)·(2T×C)). Everything else — tap-matrix gathers, the sliding Gram, the
in-block triangular solve, the plant's free response, divergence checks, the accumulator —
is what a pure-GEMM kernel would not pay. For each block size this script times, on the same
cores and in the same process:

* the kernel (:func:`qcar_jax.kernels.fxlms_sweep`, all devices as :mod:`benchmarks.run`);
* a "GEMM-only kernel": a ``lax.scan`` over the same blocks doing just those two GEMMs at
  the kernel's per-device shapes (each device its share of the configurations, all devices
  at once), the update depending on the drives as in the kernel;
* the parallel numba loop (``prange``, all cores) — the headline peer of benchmarks.run;
* the filtered references f = P̂ ∗ r: the kernel's banded-Toeplitz GEMM against XLA's
  convolution (what the kernel used before).

Reported: the GEMMs' share of the kernel's time, the GEMM-only rate and its ratio to parallel
numba (with these GEMMs, the most any restructuring of the rest could give), and the load
average. Merged under ``"block_cost"`` into ``benchmarks/results.json``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def _best(fn, reps: int) -> float:
    import jax

    jax.block_until_ready(fn())
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best


def gemm_only(devices, n: int, L: int, C: int, T: int, P: int = 2):
    """A callable running, on every device at once, ``n // T`` blocks of the kernel's two GEMMs
    for that device's share of ``C`` configurations (float32)."""
    import jax
    import jax.numpy as jnp
    from jax import lax

    per = -(-C // len(devices))
    key = jax.random.PRNGKey(0)

    @jax.jit
    def run(R, F, W):
        def body(W, _):
            u = R @ W  # (T, C)
            g = jnp.concatenate([u] * P, axis=0) * 1e-6  # (P·T, C): the update depends on u
            return W + F @ g, None

        W, _ = lax.scan(body, W, None, length=n // T)
        return W

    args = [
        tuple(
            jax.device_put(a, d)
            for a in (
                jax.random.normal(key, (T, L), jnp.float32),
                jax.random.normal(key, (L, P * T), jnp.float32) * 1e-3,
                jax.random.normal(key, (L, per), jnp.float32),
            )
        )
        for d in devices
    ]
    return lambda: [run(*a) for a in args]


def measure(n: int, blocks, reps: int, numba_configs: int, C: int = 256) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from benchmarks import baselines
    from benchmarks import run as bench
    from qcar_jax.kernels import _devices, fxlms_sweep
    from qcar_jax.kernels.fxlms_block import filtered_references
    from qcar_jax.plant import StateSpace

    L, l_id, delay = 1700, 700, 550
    prob = bench.fxlms_problem(n, L, l_id, delay)
    f32 = np.float32
    dss = prob["dss"]
    dss32 = StateSpace(*(np.asarray(m, f32) for m in dss[:4]), dss.dt)
    mus = bench.fxlms_mus(prob, C).astype(f32)
    acc_fn = bench.FinalWindowSq(n - n // 4)
    devs = _devices.resolve(None, C)
    out = {"problem": {"samples": n, "n_taps": L, "l_id": l_id, "delay": delay, "configs": C,
                       "devices": len(devs), "flop_per_config_sample": 6 * L},
           "load_avg": {"start": [round(v, 2) for v in os.getloadavg()]}}
    rows = []
    for T in blocks:
        def kernel(T=T):
            return fxlms_sweep(prob["r"].astype(f32), prob["desired"].astype(f32), dss32,
                               prob["models"].astype(f32), L, np.full(C, delay), mus, block=T,
                               accumulate=acc_fn, acc0=jnp.zeros((C, 2, 2), jnp.float32))

        gem = gemm_only(devs, n, L, C, T)
        # alternate kernel and GEMM-only runs so both see the same load
        tk = tg = float("inf")
        kernel(), jax.block_until_ready(gem())  # compile
        for _ in range(reps):
            tk = min(tk, _timed_once(kernel))
            tg = min(tg, _timed_once(gem))
        rows.append({
            "block": T,
            "kernel_config_samples_per_s": C * n / tk,
            "gemm_only_config_samples_per_s": C * (n // T) * T / tg,
            "gemm_share_of_kernel_time": (tg * n / ((n // T) * T)) / tk,
        })
        print(f"  block {T}: kernel {rows[-1]['kernel_config_samples_per_s'] / 1e6:.2f} M, GEMMs alone "
              f"{rows[-1]['gemm_only_config_samples_per_s'] / 1e6:.2f} M config-samples/s "
              f"(GEMMs {100 * rows[-1]['gemm_share_of_kernel_time']:.0f} % of the kernel's time)", flush=True)
    out["blocks"] = rows
    # the parallel numba loop, the same problem
    A, B, Cm, D = (np.asarray(m, float) for m in dss[:4])
    args = [a.astype(f32) for a in (prob["r"], prob["f"], prob["dd"], A, B, Cm, D)]
    nb_mus = mus[:: max(1, C // numba_configs)][:numba_configs]
    baselines.fxlms_numba(*[np.ascontiguousarray(a[..., :64]) if i < 2 else (np.ascontiguousarray(a[:64]) if i == 2 else a)
                            for i, a in enumerate(args)], L, nb_mus[:2], parallel=True)
    tn = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        baselines.fxlms_numba(*args, L, nb_mus, parallel=True)
        tn = min(tn, time.perf_counter() - t)
    numba_rate = len(nb_mus) * n / tn
    out["numba_parallel"] = {"configs": len(nb_mus), "threads": baselines.numba_threads(),
                             "config_samples_per_s": numba_rate}
    print(f"  numba prange ({baselines.numba_threads()} threads): {numba_rate / 1e6:.2f} M config-samples/s", flush=True)
    for r in rows:
        r["kernel_vs_numba_parallel"] = r["kernel_config_samples_per_s"] / numba_rate
        r["gemm_only_vs_numba_parallel"] = r["gemm_only_config_samples_per_s"] / numba_rate
    # filtered references: the kernel's GEMM form against XLA's convolution (one device)
    r32 = jnp.asarray(prob["r"], jnp.float32)
    m32 = jnp.asarray(prob["models"], jnp.float32)
    conv = jax.jit(lambda r, h: jax.vmap(lambda k: jnp.convolve(r, k, precision=jax.lax.Precision.HIGHEST)[: r.shape[0]])(h))
    gemm = jax.jit(filtered_references)
    out["filtered_references"] = {"conv_s": _best(lambda: conv(r32, m32), reps),
                                  "gemm_s": _best(lambda: gemm(r32, m32), reps)}
    peak = bench.matmul_peak(4096, 2)
    out["matmul_peak"] = peak
    for r in rows:
        for k in ("kernel", "gemm_only"):
            r[f"{k}_fraction_of_matmul_peak"] = r[f"{k}_config_samples_per_s"] * 6 * L / 1e9 / peak["gflops"]
    out["load_avg"]["end"] = [round(v, 2) for v in os.getloadavg()]
    return out


def _timed_once(fn) -> float:
    import jax

    t = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.block_cost", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2400 samples, 2 repeats")
    ap.add_argument("--blocks", default="24,48", help="comma-separated block sizes T (default 24,48)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results.json"))
    args = ap.parse_args(argv)
    try:
        blocks = [int(b) for b in args.blocks.split(",") if b.strip()]
    except ValueError:
        ap.error(f"--blocks: comma-separated integers expected, got {args.blocks!r}")
    if not blocks or min(blocks) < 1:
        ap.error(f"--blocks: block sizes must be >= 1, got {args.blocks!r}")

    import qcar_jax

    qcar_jax.use_cpu_cores(None)
    from benchmarks.run import machine_info
    from benchmarks.scaling import merge_results

    n, reps = (2400, 2) if args.quick else (6000, 5)
    res = {"created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "quick": args.quick,
           "machine": machine_info(), **measure(n, blocks, reps, numba_configs=16)}
    merge_results(args.out, "block_cost", res)
    fr = res["filtered_references"]
    print(f"  filtered references ({n} samples, 2 × 700 taps): XLA convolution {fr['conv_s'] * 1e3:.1f} ms, "
          f"GEMM {fr['gemm_s'] * 1e3:.1f} ms; load {res['load_avg']}")
    print(f"wrote {args.out} (block_cost)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
