"""XLA's own per-operation times inside one FxLMS kernel run (jax.profiler), one device.

    python -m benchmarks.kernel_profile                    # thesis rig sizes, 128 configurations
    python -m benchmarks.kernel_profile --taps 350,150,115 # §5.3 sizes

Runs :func:`qcar_jax.kernels.fxlms_sweep` once to compile, then once under
``jax.profiler.trace`` (a Perfetto trace, no extra package), and sums the duration of every
XLA operation by name over the run (the scan's body runs once per block). The names are
XLA's: ``ynn_fusion.*`` are YNNPACK dot fusions, ``wrapped_add.*`` standalone adds, and so on;
which is which is in the optimised HLO (``XLA_FLAGS=--xla_dump_to=DIR``, the
``*_fxlms_core*after_optimizations.txt`` file). Writes the largest operations under
``"kernel_profile"`` into ``benchmarks/results.json``, with the load average.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import sys
import tempfile
import time


def profile(n: int, L: int, l_id: int, delay: int, C: int, T: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from benchmarks import run as bench
    from qcar_jax.kernels import fxlms_sweep
    from qcar_jax.plant import StateSpace

    prob = bench.fxlms_problem(n, L, l_id, delay)
    f32 = np.float32
    dss = prob["dss"]
    dss32 = StateSpace(*(np.asarray(m, f32) for m in dss[:4]), dss.dt)
    mus = bench.fxlms_mus(prob, C).astype(f32)
    acc_fn = bench.FinalWindowSq(n - n // 4)

    def run():
        return fxlms_sweep(prob["r"].astype(f32), prob["desired"].astype(f32), dss32, prob["models"].astype(f32), L,
                           np.full(C, delay), mus, block=T, accumulate=acc_fn,
                           acc0=jnp.zeros((C, 2, 2), jnp.float32), devices=1)

    jax.block_until_ready(run())
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            jax.block_until_ready(run())
        wall = time.perf_counter() - t
        files = glob.glob(os.path.join(tmp, "**", "perfetto_trace.json.gz"), recursive=True)
        if not files:
            raise RuntimeError("jax.profiler wrote no perfetto trace")
        with gzip.open(files[0]) as fh:
            trace = json.load(fh)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    total, count = collections.Counter(), collections.Counter()
    for e in events:
        name = e.get("name", "")
        if e.get("ph") != "X" or name.startswith(("$", "ThunkExecutor", "while", "end: ")) or "Pjit" in name \
                or "Executable" in name or name in ("shard_args",):
            continue
        total[name] += e.get("dur", 0.0) * 1e-6
        count[name] += 1
    leaf = sum(total.values())
    nb = n // T
    top = [{"op": k, "seconds": v, "share": v / leaf, "calls": count[k]} for k, v in total.most_common(25)]
    return {"problem": {"samples": n, "n_taps": L, "l_id": l_id, "delay": delay, "configs": C, "block": T,
                        "blocks": nb, "devices": 1},
            "profiled_wall_s": wall, "ops_total_s": leaf, "top_ops": top}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.kernel_profile", description=__doc__.split("\n\n")[0])
    ap.add_argument("--taps", default="1700,700,550", help="controller, model taps, delay (default 1700,700,550)")
    ap.add_argument("--configs", type=int, default=128, help="configurations on the one device (default 128)")
    ap.add_argument("--block", type=int, default=24, help="block size T (default 24, the kernel's)")
    ap.add_argument("--samples", type=int, default=2400, help="signal length (default 2400)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results.json"))
    args = ap.parse_args(argv)
    try:
        L, l_id, delay = (int(v) for v in args.taps.split(","))
    except ValueError:
        ap.error(f"--taps: three integers 'controller,models,delay' expected, got {args.taps!r}")
    from benchmarks.run import machine_info
    from benchmarks.scaling import merge_results

    load0 = [round(v, 2) for v in os.getloadavg()]
    res = profile(args.samples, L, l_id, delay, args.configs, args.block)
    res.update(created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), machine=machine_info(),
               load_avg={"start": load0, "end": [round(v, 2) for v in os.getloadavg()]})
    merge_results(args.out, "kernel_profile", res)
    print(f"{res['problem']}: XLA ops {res['ops_total_s'] * 1e3:.1f} ms in a {res['profiled_wall_s'] * 1e3:.1f} ms run; "
          f"load {res['load_avg']}")
    for r in res["top_ops"][:15]:
        print(f"  {100 * r['share']:5.1f} %  {r['seconds'] * 1e3:8.2f} ms  {r['calls']:6d}×  {r['op']}")
    print(f"wrote {args.out} (kernel_profile)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
