"""Peak memory of a 600 s thesis-size FxLMS gradient, with and without checkpointing.

Thesis size (§5.3.3): controller 350 taps, delay 115, identified models 150 taps, 600 s at
1 kHz (600 000 samples), power normalisation off, metric = final-window error power (dB)
w.r.t. log μ_n of both paths. Each case runs in its own subprocess so that its peak RSS
(``resource.getrusage(RUSAGE_SELF).ru_maxrss``) is its own; XLA's compile-time estimate
(``compiled.memory_analysis()``) is printed too, before anything runs, so a case that would
not fit can be skipped with ``--no-run``.

    python benchmarks/tune_memory.py [--seconds 600] [--chunk 1000] [--dtype float32] [--no-run-plain]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def case(seconds: float, chunk: int | None, dtype: str, run: bool) -> dict:
    import resource

    import jax

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from qcar_jax import plant, signals
    from qcar_jax.tune import gradients as tune

    fs = 1000.0
    n = int(seconds * fs)
    dt = jnp.float64 if dtype == "float64" else jnp.float32
    p = plant.QuarterCarParams.thesis()
    dss = plant.discretize(plant.continuous_ss(p), fs)
    dss = dss._replace(
        A=dss.A.astype(dt), B=dss.B.astype(dt), C=dss.C.astype(dt), D=dss.D.astype(dt)
    )
    models = jnp.asarray(plant.impulse_response(dss, 150)).T.astype(dt)
    u = signals.band_limited_noise(
        jax.random.PRNGKey(0), n, [{"order": 4, "cutoff_hz": 50.0}], 0.05, fs, dtype=dt
    )
    desired = plant.simulate(plant.discretize(plant.continuous_ss(p), fs, "zoh"), u).astype(dt)
    hyper = {"log_mu_n": jnp.log(jnp.array([0.005, 0.1], dt))}  # stable: about -19 dB after 60 s

    def f(h, d):
        return tune.control_metric(
            h, d, dss, models, n_taps=350, delay=115, fs=fs, window=10000, chunk=chunk
        )

    t0 = time.perf_counter()
    compiled = jax.jit(jax.value_and_grad(f)).lower(hyper, desired).compile()
    t_compile = time.perf_counter() - t0
    ma = compiled.memory_analysis()
    out = {
        "seconds": seconds,
        "chunk": chunk,
        "dtype": dtype,
        "compile_s": round(t_compile, 2),
        "xla_temp_bytes": int(getattr(ma, "temp_size_in_bytes", -1)),
        "xla_argument_bytes": int(getattr(ma, "argument_size_in_bytes", -1)),
        "xla_output_bytes": int(getattr(ma, "output_size_in_bytes", -1)),
    }
    if run:
        t0 = time.perf_counter()
        value, grad = compiled(hyper, desired)
        jax.block_until_ready(grad)
        out["run_s"] = round(time.perf_counter() - t0, 2)
        out["value_db"] = float(value)
        out["grad"] = [float(g) for g in grad["log_mu_n"]]
    out["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--chunk", type=int, default=1000)
    ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    ap.add_argument(
        "--no-run-plain", action="store_true", help="only compile the unchunked case (no run)"
    )
    ap.add_argument("--case", choices=("plain", "chunked"), help=argparse.SUPPRESS)
    ap.add_argument("--no-run", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.case:
        res = case(
            args.seconds, None if args.case == "plain" else args.chunk, args.dtype, not args.no_run
        )
        print(json.dumps(res))
        return 0
    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", ""))
    for name in ("chunked", "plain"):
        cmd = [
            sys.executable,
            __file__,
            "--case",
            name,
            "--seconds",
            str(args.seconds),
            "--chunk",
            str(args.chunk),
            "--dtype",
            args.dtype,
        ]
        if name == "plain" and args.no_run_plain:
            cmd.append("--no-run")
        r = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
        if r.returncode != 0:
            print(f"{name}: failed (exit {r.returncode}): {r.stderr[-2000:]}")
            continue
        res = json.loads(r.stdout.strip().splitlines()[-1])
        gib = 1024**3
        print(
            f"{name:8s} chunk={res['chunk']}: XLA temp {res['xla_temp_bytes'] / gib:.3f} GiB, "
            f"peak RSS {res['peak_rss_bytes'] / gib:.3f} GiB, compile {res['compile_s']} s, "
            f"run {res.get('run_s', 'not run')} s  {json.dumps(res)}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
