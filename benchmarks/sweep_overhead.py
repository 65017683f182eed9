"""Where an end-to-end ``qcar sweep`` of a large control grid spends its time — one run.

    python -m benchmarks.sweep_overhead                  # 1024 configurations × 20 s
    python -m benchmarks.sweep_overhead --duration 600   # the issue's 1024 × 600 s case

The sweep (:func:`sweep_config`): the thesis plant, FxLMS at §5.3 sizes (controller 350,
models 150) with the fast kernels, 16 steps × 4 delays × 4 ID steps × 4 seeds = 1024
configurations in 16 signal groups (seed × ID model), 4 signal sets (seed). It runs
``qcar sweep`` in this process (``qcar_jax.cli.main``: the engine, the floors, the traces of
the best rows and every output file) and reads the run's ``summary.json``: setup, the
identification and control phases (each phase's first chunk separately: it compiles), the
Wiener floors, the traces and the outputs, each as a share of the total. In the same process
it times the parallel numba loop (``prange``, all cores) at the control sizes, so the control
phase's config-samples/s is stated against it. The load average is recorded.
Merged under ``"sweep_overhead"`` into ``benchmarks/results.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time


def sweep_config(duration_s: float, out_dir: str) -> dict:
    return {
        "name": "bench-sweep-overhead",
        "stage": "control",
        "plant": {"preset": "thesis", "method": "tustin"},
        "fs": 1000,
        "duration_s": float(duration_s),
        "precision": "float32",
        "id": {"excitation": {"filters": [{"order": 4, "cutoff_hz": 60}], "rms": 0.05}, "n_taps": 150,
               "mu_normalized": 0.1, "duration_s": min(10.0, float(duration_s))},
        "control": {"desired": {"filters": [{"order": 4, "cutoff_hz": 50}], "rms": 0.05, "plant_method": "zoh"},
                    "reference": "unsprung", "variant": "fxlms", "n_taps": 350, "delay": 115,
                    "mu_normalized": 0.1, "mu_ratio_sprung_raw": 2.0},
        "engine": {"kernel": "fast"},
        "parameters": {
            "control.mu_normalized": {"min": 0.01, "max": 0.3, "num": 16, "scale": "log"},
            "control.delay": {"values": [100, 115, 130, 150]},
            "id.mu_normalized": {"values": [0.05, 0.1, 0.2, 0.4]},
            "seed": {"values": [0, 1, 2, 3]},
        },
        "metric": {"name": "rms_error_pct_max", "goal": "minimize"},
        "output": {"dir": out_dir, "plots": False},
    }


def numba_parallel_rate(n: int, configs: int = 16) -> dict:
    import numpy as np

    from benchmarks import baselines
    from benchmarks import run as bench

    prob = bench.fxlms_problem(n, 350, 150, 115)
    mus = bench.fxlms_mus(prob, configs).astype(np.float32)
    A, B, C, D = (np.asarray(m, float) for m in prob["dss"][:4])
    args = [a.astype(np.float32) for a in (prob["r"], prob["f"], prob["dd"], A, B, C, D)]
    baselines.fxlms_numba(*[np.ascontiguousarray(a[..., :64]) if i < 2 else (np.ascontiguousarray(a[:64]) if i == 2 else a)
                            for i, a in enumerate(args)], 350, mus[:2], parallel=True)
    best = float("inf")
    for _ in range(2):
        t = time.perf_counter()
        baselines.fxlms_numba(*args, 350, mus, parallel=True)
        best = min(best, time.perf_counter() - t)
    return {"configs": configs, "samples": n, "threads": baselines.numba_threads(),
            "config_samples_per_s": configs * n / best}


class CompileLog:
    """XLA backend compilations (count, seconds, per function name) while it is installed:
    JAX's ``/jax/core/compile/backend_compile_duration`` monitoring event (a cache miss
    of a jitted function compiles once; a hit records nothing)."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.events: list = []
        self.active = False

    def __call__(self, event, duration, **kw):
        if self.active and event == self.EVENT:
            self.events.append((str(kw.get("fun_name", "?")), float(duration)))

    def install(self) -> "CompileLog":
        import jax

        jax.monitoring.register_event_duration_secs_listener(self)
        self.active = True
        return self

    def summary(self, top: int = 6) -> dict:
        by: dict = {}
        for name, d in self.events:
            c, s = by.get(name, (0, 0.0))
            by[name] = (c + 1, s + d)
        big = sorted(by.items(), key=lambda kv: -kv[1][1])[:top]
        return {"count": len(self.events), "seconds": round(sum(d for _, d in self.events), 3),
                "largest": [{"function": k, "count": c, "seconds": round(s, 3)} for k, (c, s) in big]}


def summarize(summary: dict, n_control: int, numba: dict) -> dict:
    t = summary["timings"]
    chunks = summary["engine"]["chunks"]
    total = t["total_s"] + t.get("traces_s", 0.0) + t.get("outputs_s", 0.0)
    parts = {k: t.get(k, 0.0) for k in ("setup_s", "identification_s", "control_s", "wiener_s", "traces_s", "outputs_s")}
    out = {"seconds": parts, "end_to_end_s": total, "share": {k: v / total for k, v in parts.items()}}
    for phase in ("identification", "control"):
        ch = [c for c in chunks if c["phase"] == phase]
        if not ch:
            continue
        rest = ch[1:]
        out[phase] = {"chunks": len(ch), "configs_per_chunk": ch[0]["configs"], "first_chunk_s": ch[0]["seconds"],
                      "other_chunks_s": sum(c["seconds"] for c in rest)}
        if "groups" in ch[0]:
            out[phase]["groups_per_chunk"] = ch[0]["groups"]
        if phase == "control":
            samples = sum(c["configs"] * c["samples"] for c in ch)
            out[phase]["config_samples_per_s"] = samples / t["control_s"]
            if rest:
                out[phase]["config_samples_per_s_after_compile"] = (
                    sum(c["configs"] * c["samples"] for c in rest) / sum(c["seconds"] for c in rest))
    out["numba_parallel"] = numba
    ctl = out["control"]
    ctl["vs_numba_parallel"] = ctl["config_samples_per_s"] / numba["config_samples_per_s"]
    if "config_samples_per_s_after_compile" in ctl:
        ctl["after_compile_vs_numba_parallel"] = ctl["config_samples_per_s_after_compile"] / numba["config_samples_per_s"]
    out["end_to_end_config_samples_per_s"] = n_control * 1024 / total  # control samples per end-to-end second
    return out


def code_version() -> str | None:
    """The checkout's short commit (``+`` when it has uncommitted changes), or None outside git."""
    import subprocess

    here = os.path.dirname(os.path.abspath(__file__))
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here, capture_output=True,
                               text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if rev.returncode != 0:
        return None
    return rev.stdout.strip() + ("+" if dirty.stdout.strip() else "")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.sweep_overhead", description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="control duration per configuration, s (default 20)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results.json"))
    args = ap.parse_args(argv)
    if not args.duration >= 1.0:
        ap.error(f"--duration: at least 1 s, got {args.duration}")

    import yaml

    import qcar_jax

    qcar_jax.use_cpu_cores(None)  # as `qcar sweep` does
    from benchmarks.run import machine_info
    from benchmarks.scaling import merge_results
    from qcar_jax.cli import main as qcar

    load0 = [round(v, 2) for v in os.getloadavg()]
    n = int(round(args.duration * 1000))
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = os.path.join(tmp, "run")
        path = os.path.join(tmp, "sweep.yaml")
        with open(path, "w", encoding="utf-8") as fh:
            yaml.safe_dump(sweep_config(args.duration, run_dir), fh)
        compiles = CompileLog().install()
        t = time.perf_counter()
        rc = qcar(["sweep", path, "--quiet"])
        wall = time.perf_counter() - t
        compiles.active = False
        if rc != 0:
            print(f"qcar sweep failed (exit {rc})", file=sys.stderr)
            return 1
        with open(os.path.join(run_dir, "summary.json"), encoding="utf-8") as fh:
            summary = json.load(fh)
    numba = numba_parallel_rate(min(n, 20000))
    res = {"created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": machine_info(), "code": code_version(),
           "configurations": 1024, "control_samples": n, "command_wall_s": wall,
           **summarize(summary, n, numba), "compilations": compiles.summary(),
           "load_avg": {"start": load0, "end": [round(v, 2) for v in os.getloadavg()]}}
    merge_results(args.out, "sweep_overhead", res)
    s = res["share"]
    print(f"qcar sweep 1024 × {args.duration:g} s: {res['end_to_end_s']:.1f} s — " + ", ".join(
        f"{k[:-2]} {100 * v:.0f} %" for k, v in s.items()))
    c = res["control"]
    print(f"  control: {c['chunks']} chunks of {c['configs_per_chunk']}, first {c['first_chunk_s']:.1f} s (compiles); "
          f"{c['config_samples_per_s'] / 1e6:.2f} M config-samples/s = {c['vs_numba_parallel']:.2f}× parallel numba "
          f"({numba['config_samples_per_s'] / 1e6:.2f} M)" + (
              f"; after the compile {c['config_samples_per_s_after_compile'] / 1e6:.2f} M = "
              f"{c['after_compile_vs_numba_parallel']:.2f}×" if "config_samples_per_s_after_compile" in c else ""))
    cl = res["compilations"]
    print(f"  XLA compilations during the sweep: {cl['count']}, {cl['seconds']:.1f} s; largest: " + ", ".join(
        f"{e['function']} ×{e['count']} {e['seconds']:.1f} s" for e in cl["largest"][:3]))
    print(f"  load {res['load_avg']}; wrote {args.out} (sweep_overhead)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
