"""Speed of the exact block kernels against per-sample baselines, measured side by side.

    python -m benchmarks.run            # full run (a few minutes on 2 cores)
    python -m benchmarks.run --quick    # short signals, fewer repeats (< 1 min)
    JAX_PLATFORMS=cuda python -m benchmarks.run   # the same on a GPU (jax[cuda12] installed)

Reports config-samples/s (configurations × samples per second of wall time) for

* the new kernels (:func:`qcar_jax.kernels.fxlms_sweep`, :func:`qcar_jax.kernels.lms_sweep`)
  at 1, 64, 256 and 1024 configurations, compile time separate from run time;
* the straightforward vmapped ``lax.scan`` (:mod:`qcar_jax.fxlms` / :mod:`qcar_jax.lms`),
  a plain numpy per-sample loop, the numba ``fastmath`` per-sample loop **with ``prange`` over
  configurations on all cores** (the headline peer) and the same loop serial, and (LMS) padasip
  — the parallel loop is checked against the serial one and numpy before anything is timed;
* four suites (``--suites``): the §5.3 sizes (FxLMS controller 350, models 150, delay 115; LMS
  150 taps) at 1–1024 configurations and the thesis rig sizes (controller 1700, models 700,
  delay 550; LMS 700 taps) at 256;
* nominal FLOP/s (FxLMS 6·N, LMS 4·L flop per config-sample: the drive dot product and the
  weight update(s)) and the fraction of a 4096² float32 matmul measured in the same run;
* float32 accuracy: the kernel's final-window RMS error (%) against a float64 per-sample
  loop of the same configurations.

The kernels run with their default ``devices=None``: the configurations split over all local
devices, and on a CPU the benchmark first makes one device per core
(:func:`qcar_jax.use_cpu_cores`; ``--devices N`` to choose), so the kernel uses the same cores
as the matmul peak it is compared with; a 256-configuration row on one device is reported
beside it. Every method is timed best-of-the-same-number of runs.

Writes ``benchmarks/results.json`` (atomically): machine (CPU model, cores), package versions,
load average before/after the run and each suite; ``python -m benchmarks.readme_table``
regenerates README's performance table from it. Timings on a shared machine are noisy: the
ratios measured in the same run are the meaningful numbers; the load average is recorded.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time

import numpy as np

FS = 1000.0


# ----------------------------------------------------------------------------- helpers


def _timed(fn, reps: int):
    """(first-call seconds, best steady-state seconds, last result) of ``fn()``."""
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


def _timed_np(fn, reps: int):
    best = float("inf")
    out = None
    for _ in range(reps):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def _bench_numba(name: str, call, n_configs: int, n: int, reps: int) -> dict:
    """Serial and ``prange``-parallel numba loops (``call(parallel)``), timed alternately
    (best of ``reps`` each, so both see the same load): ``{"serial", "parallel", "threads"}``."""
    from benchmarks import baselines

    best = {False: float("inf"), True: float("inf")}
    for _ in range(reps):
        for par in (False, True):
            t = time.perf_counter()
            call(par)
            best[par] = min(best[par], time.perf_counter() - t)
    out = {"threads": baselines.numba_threads(), "fastmath": True}
    for par, key in ((False, "serial"), (True, "parallel")):
        out[key] = {
            "configs": n_configs,
            "run_s": best[par],
            "config_samples_per_s": n_configs * n / best[par],
        }
        print(
            f"  {name} numba ({key}{', %d threads' % out['threads'] if par else ''}, fastmath): "
            f"{out[key]['config_samples_per_s'] / 1e6:8.2f} M config-samples/s",
            flush=True,
        )
    return out


def package_versions() -> dict:
    """Installed versions of the packages the timings depend on (None: not installed)."""
    from importlib import metadata

    out = {}
    for pkg in ("jax", "jaxlib", "numpy", "numba", "llvmlite", "padasip"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def machine_info() -> dict:
    import jax

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "jax": jax.__version__,
        "versions": package_versions(),
        "devices": [str(d) for d in jax.devices()],
        "backend": jax.default_backend(),
    }


def matmul_peak(n: int, reps: int) -> dict:
    """Best float32 n×n matmul rate in GFLOP/s."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda a: a @ a)
    _first, best, _ = _timed(lambda: f(a), reps)
    return {"n": n, "seconds": best, "gflops": 2.0 * n**3 / best / 1e9}


@dataclasses.dataclass(frozen=True)
class FinalWindowSq:
    """Accumulator: per-config sums of e² and of the desired² over samples ≥ ``start``."""

    start: int

    def __call__(self, acc, k0, err, aux):
        import jax.numpy as jnp

        e = err if err.ndim == 3 else err[..., None]
        d = aux["desired"]
        d = d[None, :, None] if d.ndim == 1 else d
        k = k0 + jnp.arange(e.shape[1])
        w = (k >= self.start)[None, :, None]
        # jnp.square, not e * e: XLA rewrites Σ e·e into a (slow, batched) dot on CPU
        return acc + jnp.stack(
            [
                jnp.sum(jnp.where(w, jnp.square(e), 0.0), axis=1),
                jnp.sum(jnp.where(w, jnp.square(jnp.broadcast_to(d, e.shape)), 0.0), axis=1),
            ],
            axis=-1,
        )


def _rms_pct_from_acc(acc):
    acc = np.asarray(acc, float)
    return 100.0 * np.sqrt(acc[..., 0] / acc[..., 1])


def _rms_pct(err, desired, start):
    e = np.asarray(err, float)[start:]
    d = np.asarray(desired, float)[start:]
    return 100.0 * np.sqrt(np.sum(e * e, axis=0) / np.sum(d * d, axis=0))


# ----------------------------------------------------------------------------- problems


def thesis_plant():
    from qcar_jax import plant

    return plant.discretize(plant.continuous_ss(plant.QuarterCarParams.thesis()), FS, "tustin")


def fxlms_problem(n: int, n_taps: int = 350, l_id: int = 150, delay: int = 115):
    """Thesis-size control problem (§5.3): desired = 4-pole 50 Hz noise through the plant."""
    import jax

    from qcar_jax import plant, signals

    dss = thesis_plant()
    road = np.asarray(
        signals.band_limited_noise(
            jax.random.PRNGKey(1), n, [{"order": 4, "cutoff_hz": 50}], 0.05, FS
        ),
        float,
    )
    desired = np.asarray(plant.simulate(dss, road), float)  # (n, 2) G
    models = np.asarray(plant.impulse_response(dss, l_id), float).T  # (2, L_id)
    r = desired[:, 1]
    f = np.stack([np.convolve(r, models[i])[:n] for i in range(2)])
    dd = np.concatenate([np.zeros((delay, 2)), desired[: n - delay]])
    power = np.mean(f**2, axis=1)
    return {
        "dss": dss,
        "desired": desired,
        "models": models,
        "r": r,
        "f": f,
        "dd": dd,
        "power": power,
        "n_taps": n_taps,
        "delay": delay,
    }


def fxlms_mus(prob, n_configs: int):
    """Unit-free steps μ_n,unsprung ∈ [0.005, 0.2] (log), sprung ratio 0.05 → raw (C, 2)."""
    mu_n = np.geomspace(0.005, 0.2, n_configs) if n_configs > 1 else np.array([0.05])
    mu_n2 = np.stack([0.05 * mu_n, mu_n], axis=1)
    return mu_n2 / (prob["n_taps"] * prob["power"][None, :])


def lms_problem(n: int, n_taps: int = 150):
    """Thesis ID problem (§5.2): 4th-order 60 Hz noise into the plant, unsprung output."""
    import jax

    from qcar_jax import plant, signals

    dss = thesis_plant()
    x = np.asarray(
        signals.band_limited_noise(
            jax.random.PRNGKey(2), n, [{"order": 4, "cutoff_hz": 60}], 0.05, FS
        ),
        float,
    )
    d = np.asarray(plant.simulate(dss, x), float)[:, 1]
    return {"x": x, "d": d, "n_taps": n_taps, "power": float(np.mean(x**2))}


def lms_mus(prob, n_configs: int):
    mu_n = np.geomspace(0.01, 0.5, n_configs) if n_configs > 1 else np.array([0.1])
    return mu_n / (prob["n_taps"] * prob["power"])


# ----------------------------------------------------------------------------- suites


def _rate_row(Cn, best, first, rate, nominal, res, n_dev) -> dict:
    return {
        "configs": Cn,
        "devices": n_dev,
        "run_s": best,
        "compile_s": max(first - best, 0.0),
        "config_samples_per_s": rate,
        "gflops_nominal": rate * nominal / 1e9,
        "diverged": int(np.sum(np.asarray(res[2].diverged))),
    }


def _bench_kernel(name, run_kernel, mus_for, configs, reps, n, nominal, one_device=True):
    """Time ``run_kernel(C, mus, devices)`` at each configuration count (default devices) and
    (``one_device``) once at 256 configurations on one device:
    ``(rows, one-device row or None, {C: (mus, result)})``."""
    from qcar_jax.kernels import _devices

    rows, accs, one = [], {}, None
    for Cn, devs in [(c, None) for c in configs] + ([(256, 1)] if one_device else []):
        mus = mus_for(Cn)
        first, best, res = _timed(lambda Cn=Cn, mus=mus, devs=devs: run_kernel(Cn, mus, devs), reps)
        rate = Cn * n / best
        row = _rate_row(Cn, best, first, rate, nominal, res, len(_devices.resolve(devs, Cn)))
        print(
            f"  {name} kernel  C={Cn:5d} on {row['devices']} device(s): {rate / 1e6:8.2f} M "
            f"config-samples/s  (run {best:.3f} s, compile {first - best:.1f} s)",
            flush=True,
        )
        if devs is not None:
            one = row
            continue
        accs[Cn] = (mus, res)
        rows.append(row)
    return rows, one, accs


def _kernel_kw(fn, block, sub):
    """The block / sub-block arguments: the given ones, else the kernel's own defaults."""
    import inspect

    sig = inspect.signature(fn).parameters
    return {"block": block or sig["block"].default, "sub": sub or sig["sub"].default}


def bench_fxlms(
    n: int,
    configs,
    reps: int,
    *,
    block: int | None,
    sub: int | None,
    scan_configs,
    numba_configs: int,
    numpy_samples: int,
    n_taps: int = 350,
    l_id: int = 150,
    delay: int = 115,
    one_device: bool = True,
) -> dict:
    import jax.numpy as jnp

    from benchmarks import baselines
    from qcar_jax.kernels import fxlms_sweep
    from qcar_jax.plant import StateSpace

    prob = fxlms_problem(n, n_taps, l_id, delay)
    kernel_kw = _kernel_kw(fxlms_sweep, block, sub)
    block, sub = kernel_kw["block"], kernel_kw["sub"]
    L = prob["n_taps"]
    f32 = np.float32
    dss = prob["dss"]
    dss32 = StateSpace(*(np.asarray(m, f32) for m in dss[:4]), dss.dt)
    A, B, C, D = (np.asarray(m, float) for m in dss[:4])
    start = n - min(n // 4, 10000)
    acc_fn = FinalWindowSq(start)
    nominal = 6 * L
    out = {
        "problem": {
            "samples": n,
            "n_taps": L,
            "l_id": prob["models"].shape[1],
            "delay": prob["delay"],
            "block": block,
            "sub": sub,
            "flop_per_config_sample": nominal,
            "final_window": n - start,
        }
    }
    def run_kernel(Cn, mus, devs):
        return fxlms_sweep(
            prob["r"].astype(f32),
            prob["desired"].astype(f32),
            dss32,
            prob["models"].astype(f32),
            L,
            np.full(Cn, prob["delay"]),
            mus,
            **kernel_kw,
            accumulate=acc_fn,
            acc0=jnp.zeros((Cn, 2, 2), jnp.float32),
            return_info=True,
            devices=devs,
        )

    rows, one, accs = _bench_kernel("fxlms", run_kernel, lambda Cn: fxlms_mus(prob, Cn).astype(f32),
                                    configs, reps, n, nominal, one_device)
    out["kernel_one_device"] = one
    out["kernel"] = rows
    # straightforward vmapped scan
    scan_rows = []
    for Cn in scan_configs:
        mus = fxlms_mus(prob, Cn).astype(f32)
        run = baselines.fxlms_scan(
            prob["r"].astype(f32),
            prob["f"].astype(f32),
            prob["dd"].astype(f32),
            dss32,
            prob["models"].astype(f32),
            L,
            mus,
        )
        first, best, _ = _timed(lambda run=run, mus=mus: run(jnp.asarray(mus)), reps)
        scan_rows.append(
            {
                "configs": Cn,
                "run_s": best,
                "compile_s": max(first - best, 0.0),
                "config_samples_per_s": Cn * n / best,
            }
        )
        print(
            f"  fxlms vmapped scan C={Cn:5d}: {Cn * n / best / 1e6:8.2f} M config-samples/s",
            flush=True,
        )
    out["scan"] = scan_rows
    # numba loops, serial and prange over configurations (all cores)
    if baselines.numba is not None:
        mus = fxlms_mus(prob, numba_configs).astype(f32)
        args = [a.astype(f32) for a in (prob["r"], prob["f"], prob["dd"], A, B, C, D)]
        warm = [
            np.ascontiguousarray(a[..., :64] if i < 2 else (a[:64] if i == 2 else a))
            for i, a in enumerate(args)
        ]
        for par in (False, True):  # compile outside the timing
            baselines.fxlms_numba(*warm, L, mus[:2], parallel=par)
        out["numba"] = _bench_numba(
            "fxlms", lambda par: baselines.fxlms_numba(*args, L, mus, parallel=par), numba_configs, n, reps
        )
    else:
        out["numba"] = None
    # numpy per-sample loop
    m = numpy_samples
    mu1 = fxlms_mus(prob, 1)[0]
    best, _ = _timed_np(
        lambda: baselines.fxlms_numpy(
            prob["r"][:m], prob["f"][:, :m], prob["dd"][:m], A, B, C, D, L, mu1
        ),
        1,
    )
    out["numpy"] = {"configs": 1, "samples": m, "run_s": best, "config_samples_per_s": m / best}
    print(f"  fxlms numpy loop: {m / best / 1e6:8.3f} M samples/s", flush=True)
    # float32 accuracy of the final-window RMS error against a float64 per-sample loop
    Cn = 256 if 256 in accs else max(accs)
    mus, res = accs[Cn]
    pick = np.unique(np.linspace(0, Cn - 1, 4).astype(int))
    got = _rms_pct_from_acc(res[1])[pick]
    if baselines.numba is not None:
        _, E64 = baselines.fxlms_numba(
            prob["r"], prob["f"], prob["dd"], A, B, C, D, L, mus[pick].astype(float)
        )
    else:  # pragma: no cover
        E64 = np.stack(
            [
                baselines.fxlms_numpy(
                    prob["r"], prob["f"], prob["dd"], A, B, C, D, L, mus[c].astype(float)
                )[1]
                for c in pick
            ]
        )
    want = np.stack([_rms_pct(E64[j], prob["dd"], start) for j in range(len(pick))])
    rel = np.abs(got - want) / np.abs(want)
    out["accuracy_float32"] = {
        "configs": pick.tolist(),
        "rms_error_pct_kernel_f32": got.tolist(),
        "rms_error_pct_loop_f64": want.tolist(),
        "max_rel_diff": float(np.max(rel)),
    }
    print(
        f"  fxlms float32 final-window RMS error vs float64 loop: max rel diff {np.max(rel):.2e}",
        flush=True,
    )
    return out


def bench_lms(
    n: int,
    configs,
    reps: int,
    *,
    block: int | None,
    sub: int | None,
    scan_configs,
    numba_configs: int,
    numpy_samples: int,
    n_taps: int = 150,
    one_device: bool = True,
) -> dict:
    import jax.numpy as jnp

    from benchmarks import baselines
    from qcar_jax.kernels import lms_sweep

    prob = lms_problem(n, n_taps)
    kernel_kw = _kernel_kw(lms_sweep, block, sub)
    block, sub = kernel_kw["block"], kernel_kw["sub"]
    L = prob["n_taps"]
    f32 = np.float32
    x32, d32 = prob["x"].astype(f32), prob["d"].astype(f32)
    start = n - min(n // 4, 10000)
    acc_fn = FinalWindowSq(start)
    nominal = 4 * L
    out = {
        "problem": {
            "samples": n,
            "n_taps": L,
            "block": block,
            "sub": sub,
            "flop_per_config_sample": nominal,
            "final_window": n - start,
        }
    }
    def run_kernel(Cn, mus, devs):
        return lms_sweep(
            x32,
            d32,
            mus,
            L,
            **kernel_kw,
            accumulate=acc_fn,
            acc0=jnp.zeros((Cn, 1, 2), jnp.float32),
            return_info=True,
            devices=devs,
        )

    rows, one, accs = _bench_kernel("lms", run_kernel, lambda Cn: lms_mus(prob, Cn).astype(f32),
                                    configs, reps, n, nominal, one_device)
    out["kernel_one_device"] = one
    out["kernel"] = rows
    scan_rows = []
    for Cn in scan_configs:
        mus = lms_mus(prob, Cn).astype(f32)
        run = baselines.lms_scan(x32, d32, mus, L)
        first, best, _ = _timed(
            lambda run=run, mus=mus: run(jnp.asarray(x32), jnp.asarray(d32), jnp.asarray(mus)), reps
        )
        scan_rows.append(
            {
                "configs": Cn,
                "run_s": best,
                "compile_s": max(first - best, 0.0),
                "config_samples_per_s": Cn * n / best,
            }
        )
        print(
            f"  lms vmapped scan C={Cn:5d}: {Cn * n / best / 1e6:8.2f} M config-samples/s",
            flush=True,
        )
    out["scan"] = scan_rows
    if baselines.numba is not None:
        mus = lms_mus(prob, numba_configs).astype(f32)
        for par in (False, True):  # compile outside the timing
            baselines.lms_numba(
                np.ascontiguousarray(x32[:64]), np.ascontiguousarray(d32[:64]), mus[:2], L, parallel=par
            )
        out["numba"] = _bench_numba(
            "lms", lambda par: baselines.lms_numba(x32, d32, mus, L, parallel=par), numba_configs, n, reps
        )
    else:
        out["numba"] = None
    m = numpy_samples
    mu1 = float(lms_mus(prob, 1)[0])
    best, _ = _timed_np(lambda: baselines.lms_numpy(prob["x"][:m], prob["d"][:m], mu1, L), 1)
    out["numpy"] = {"configs": 1, "samples": m, "run_s": best, "config_samples_per_s": m / best}
    print(f"  lms numpy loop: {m / best / 1e6:8.3f} M samples/s", flush=True)
    if baselines.padasip is not None:
        best, _ = _timed_np(lambda: baselines.lms_padasip(prob["x"][:m], prob["d"][:m], mu1, L), 1)
        out["padasip"] = {
            "configs": 1,
            "samples": m,
            "run_s": best,
            "config_samples_per_s": m / best,
        }
        print(f"  lms padasip: {m / best / 1e6:8.3f} M samples/s", flush=True)
    else:
        out["padasip"] = None
    Cn = 256 if 256 in accs else max(accs)
    mus, res = accs[Cn]
    pick = np.unique(np.linspace(0, Cn - 1, 4).astype(int))
    got = _rms_pct_from_acc(res[1])[pick, 0]
    want = []
    for c in pick:
        if baselines.numba is not None:
            _, e = baselines.lms_numba(prob["x"], prob["d"], np.array([float(mus[c])]), L)
            e = e[0]
        else:  # pragma: no cover
            _, e = baselines.lms_numpy(prob["x"], prob["d"], float(mus[c]), L)
        want.append(_rms_pct(e, prob["d"], start))
    want = np.array(want)
    rel = np.abs(got - want) / np.abs(want)
    out["accuracy_float32"] = {
        "configs": pick.tolist(),
        "rms_error_pct_kernel_f32": got.tolist(),
        "rms_error_pct_loop_f64": want.tolist(),
        "max_rel_diff": float(np.max(rel)),
    }
    print(
        f"  lms float32 final-window RMS error vs float64 loop: max rel diff {np.max(rel):.2e}",
        flush=True,
    )
    return out


def _at(rows, configs):
    for r in rows:
        if r["configs"] == configs:
            return r
    return rows[-1]


# the suites: result key -> (bench function, size keywords, label)
SUITES = {
    "fxlms": ("fxlms", {}, "FxLMS §5.3 sizes: controller 350, models 150, delay 115"),
    "lms": ("lms", {}, "LMS §5.2 size: 150 taps"),
    "fxlms_thesis_rig": (
        "fxlms",
        {"n_taps": 1700, "l_id": 700, "delay": 550},
        "FxLMS at thesis rig sizes: controller 1700, models 700, delay 550",
    ),
    "lms_thesis_rig": ("lms", {"n_taps": 700}, "LMS identification at thesis rig size, 700 taps"),
}


def summarize(res: dict) -> dict:
    """Per suite: the 256-configuration kernel rate and its ratios against the baselines
    measured in the same run — first of all the parallel (``prange``, all cores) numba loop."""
    peak = res["matmul_peak"]["gflops"]
    s = {}
    for name in SUITES:
        r = res.get(name)
        if r is None:
            continue
        k256 = _at(r["kernel"], 256)
        rate = k256["config_samples_per_s"]
        entry = {
            "label": SUITES[name][2],
            "kernel_configs": k256["configs"],
            "kernel_devices": k256.get("devices", 1),
            "kernel_config_samples_per_s": rate,
            "fraction_of_matmul_peak": k256["gflops_nominal"] / peak,
        }
        nb = r.get("numba")
        if nb:
            entry["numba_threads"] = nb["threads"]
            entry["numba_parallel_config_samples_per_s"] = nb["parallel"]["config_samples_per_s"]
            entry["numba_serial_config_samples_per_s"] = nb["serial"]["config_samples_per_s"]
            entry["speedup_vs_numba_parallel"] = rate / nb["parallel"]["config_samples_per_s"]
            entry["speedup_vs_numba_serial"] = rate / nb["serial"]["config_samples_per_s"]
            # numba does the same nominal flops per config-sample as the kernel, so a kernel at
            # 100 % of the matmul peak would be (peak / numba's GFLOP/s) times the parallel loop
            nb_gflops = nb["parallel"]["config_samples_per_s"] * r["problem"]["flop_per_config_sample"] / 1e9
            entry["numba_parallel_gflops_nominal"] = nb_gflops
            entry["numba_parallel_fraction_of_matmul_peak"] = nb_gflops / peak
            entry["speedup_vs_numba_parallel_at_matmul_peak"] = peak / nb_gflops
        if r.get("scan"):
            entry["speedup_vs_scan"] = rate / _at(r["scan"], 256)["config_samples_per_s"]
        if r.get("kernel_one_device"):
            one = r["kernel_one_device"]
            entry["one_device_config_samples_per_s"] = one["config_samples_per_s"]
            entry["one_device_fraction_of_matmul_peak"] = one["gflops_nominal"] / peak
            if nb:
                entry["one_device_speedup_vs_numba_parallel"] = (
                    one["config_samples_per_s"] / nb["parallel"]["config_samples_per_s"]
                )
        entry["speedup_vs_numpy"] = rate / r["numpy"]["config_samples_per_s"]
        if r.get("padasip"):
            entry["speedup_vs_padasip"] = rate / r["padasip"]["config_samples_per_s"]
        entry["float32_metric_max_rel_diff"] = r["accuracy_float32"]["max_rel_diff"]
        for k in r["kernel"]:
            k["fraction_of_matmul_peak"] = k["gflops_nominal"] / peak
        s[name] = entry

    def ratio(name):
        return s.get(name, {}).get("speedup_vs_numba_parallel")

    crit = {}
    # issue 21: against the parallel numba loop on all cores, 256 configurations
    for key, name in (
        ("fxlms_thesis_rig_256_ge_3x_numba_parallel", "fxlms_thesis_rig"),
        ("lms_256_ge_3x_numba_parallel", "lms"),
        ("lms_thesis_rig_256_ge_3x_numba_parallel", "lms_thesis_rig"),
        ("fxlms_256_ge_3x_numba_parallel", "fxlms"),
    ):
        if ratio(name) is not None:
            crit[key] = ratio(name) >= 3.0
    crit["float32_metrics_within_1e-5"] = max(e["float32_metric_max_rel_diff"] for e in s.values()) <= 1e-5
    s["criteria"] = crit
    return s


def print_table(res: dict) -> None:
    peak = res["matmul_peak"]["gflops"]
    m = res["machine"]
    print()
    print(
        f"machine: {m['cpu']} ({m['cpu_count']} cpus), {m['backend']}; versions {m.get('versions')}; "
        f"load avg {res['load_avg']['start']} -> {res['load_avg']['end']}"
    )
    print(f"matmul {res['matmul_peak']['n']}² float32: {peak:.1f} GFLOP/s")
    for name in SUITES:
        r = res.get(name)
        if r is None:
            continue
        print(f"\n{name}: {r['problem']}")
        print(
            f"  {'method':30s} {'configs':>8s} {'M cfg-samples/s':>16s} {'GFLOP/s':>9s} {'% peak':>7s} {'compile s':>10s}"
        )
        rows = list(r["kernel"]) + ([r["kernel_one_device"]] if r.get("kernel_one_device") else [])
        for k in rows:
            label = f"block kernel, {k.get('devices', 1)} device(s)"
            print(
                f"  {label:30s} {k['configs']:8d} {k['config_samples_per_s'] / 1e6:16.2f} {k['gflops_nominal']:9.1f} "
                f"{100 * k['gflops_nominal'] / peak:7.1f} {k['compile_s']:10.1f}"
            )
        for k in r["scan"]:
            print(f"  {'vmapped lax.scan':30s} {k['configs']:8d} {k['config_samples_per_s'] / 1e6:16.2f}")
        if r.get("numba"):
            nb = r["numba"]
            for key, label in (
                ("parallel", f"numba prange, {nb['threads']} threads"),
                ("serial", "numba, serial"),
            ):
                print(
                    f"  {label:30s} {nb[key]['configs']:8d} {nb[key]['config_samples_per_s'] / 1e6:16.2f}"
                )
        print(f"  {'numpy per-sample loop':30s} {1:8d} {r['numpy']['config_samples_per_s'] / 1e6:16.3f}")
        if r.get("padasip"):
            print(f"  {'padasip FilterLMS':30s} {1:8d} {r['padasip']['config_samples_per_s'] / 1e6:16.3f}")
    print("\nsummary (256 configurations; headline: kernel / parallel numba):")
    for k, v in res["summary"].items():
        if k == "criteria":
            continue
        print(
            f"  {k:18s} kernel {v['kernel_config_samples_per_s'] / 1e6:7.2f} M  "
            f"{v.get('speedup_vs_numba_parallel', float('nan')):5.2f}x parallel numba  "
            f"({v.get('speedup_vs_numba_serial', float('nan')):5.2f}x serial)  "
            f"{100 * v['fraction_of_matmul_peak']:4.1f} % of matmul peak"
        )
    print(f"  criteria: {res['summary']['criteria']}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.run", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--quick", action="store_true", help="short signals and few repeats (< 1 min)")
    ap.add_argument(
        "--out",
        default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results.json"),
        help="results file",
    )
    ap.add_argument(
        "--block",
        type=int,
        default=None,
        help="kernel block size T (default: the kernels' default)",
    )
    ap.add_argument(
        "--sub",
        type=int,
        default=None,
        help="kernel sub-block size (default: the kernels' default)",
    )
    ap.add_argument(
        "--devices",
        type=int,
        default=None,
        help="CPU devices for the kernels (default: one per core, qcar_jax.use_cpu_cores); "
        "ignored on a GPU",
    )
    ap.add_argument(
        "--suites",
        default=",".join(SUITES),
        help=f"comma-separated suites to run (default all: {','.join(SUITES)})",
    )
    args = ap.parse_args(argv)
    suites = [x.strip() for x in args.suites.split(",") if x.strip()]
    bad = [x for x in suites if x not in SUITES]
    if bad or not suites:
        ap.error(f"--suites: unknown suite {bad[0] if bad else '(none)'!r}; allowed: {', '.join(SUITES)}")

    import qcar_jax

    qcar_jax.use_cpu_cores(args.devices)  # before JAX starts: one host device per core
    import jax

    from benchmarks import baselines

    block, sub = args.block, args.sub
    if args.quick:
        n_fx, n_lms, reps, configs, scan_c, nb_c, np_m = (
            4096,
            4096,
            2,
            (1, 64, 256, 1024),
            (64,),
            8,
            1000,
        )
    else:
        n_fx, n_lms, reps, configs, scan_c, nb_c, np_m = (
            30000,
            30000,
            5,
            (1, 64, 256, 1024),
            (64, 256),
            16,
            3000,
        )
    res = {
        "schema": "qcar-bench/1",
        "quick": bool(args.quick),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": machine_info(),
        "load_avg": {"start": [round(v, 2) for v in os.getloadavg()]},
    }
    print(
        f"benchmarks ({'quick' if args.quick else 'full'}) on {res['machine']['cpu']}, jax {jax.__version__} {jax.default_backend()}",
        flush=True,
    )
    res["baseline_check"] = baselines.check_baselines(np.random.default_rng(0))
    res["matmul_peak"] = matmul_peak(4096, 2 if args.quick else 4)
    print(f"  matmul 4096² float32: {res['matmul_peak']['gflops']:.1f} GFLOP/s", flush=True)
    kw = {
        "block": block,
        "sub": sub,
        "numba_configs": nb_c,
    }
    for name in suites:
        kind, size, label = SUITES[name]
        print(f"{name}: {label}", flush=True)
        load0 = [round(v, 2) for v in os.getloadavg()]
        thesis = bool(size)
        bench = bench_fxlms if kind == "fxlms" else bench_lms
        res[name] = bench(
            n_fx if kind == "fxlms" else n_lms,
            (256,) if thesis else configs,
            reps,
            scan_configs=() if thesis else scan_c,
            numpy_samples=np_m // 3 if thesis else np_m,
            one_device=not thesis,
            **kw,
            **size,
        )
        res[name]["load_avg"] = {"start": load0, "end": [round(v, 2) for v in os.getloadavg()]}
    # the peak again at the end: report the better of the two (the machine may be shared)
    again = matmul_peak(4096, 2)
    if again["gflops"] > res["matmul_peak"]["gflops"]:
        res["matmul_peak"] = again
    res["load_avg"]["end"] = [round(v, 2) for v in os.getloadavg()]
    res["summary"] = summarize(res)
    for name in SUITES:  # a suite not run this time leaves no stale numbers behind
        res.setdefault(name, None)
    # keep what other benchmark scripts recorded in the same file (benchmarks.scaling: "scaling")
    from benchmarks.scaling import merge_results

    for key, value in res.items():
        merge_results(args.out, key, value)
    print_table(res)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
