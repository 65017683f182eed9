"""Sweep throughput on 1, 2 and 4 devices and on 2 processes (the ``qcar sweep`` engine).

    python -m benchmarks.scaling            # ~5 min on 2 shared cores
    python -m benchmarks.scaling --quick    # short signals (< 2 min)

Each case runs in a fresh subprocess (XLA's device count is fixed when JAX starts): the
same control sweep (ID phase + FxLMS phase, plain scan, float32) through
:func:`qcar_jax.sweep.engine.run_sweep` with the executor ``qcar sweep`` would build —

* ``devices_1``, ``devices_2``, ``devices_4``: one process,
  ``XLA_FLAGS=--xla_force_host_platform_device_count=N``, each chunk's configurations split
  over N devices (``engine.max_chunk`` configurations per device);
* ``processes_2``: two ``jax.distributed`` processes on 127.0.0.1, one device each, chunks
  dealt round-robin and gathered at the end of each phase.

Each case runs the sweep three times in the same process: the first compiles, the best of
the other two is reported.
Reported: config-samples/s (configurations × samples / wall seconds) of the control phase and
of both phases, and the speed-up over ``devices_1`` measured in the same run. Forced host
devices share the machine's cores: on a 2-core machine they cannot give more than 2×, and
less when other work shares the cores (the load average is recorded).

Merges its results under the ``"scaling"`` key of ``benchmarks/results.json`` (read, modify,
atomic rename; other keys are kept).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def sweep_config(quick: bool) -> dict:
    """The benchmark sweep: 64 control configurations (4 step sizes × 4 delays × 4 seeds)."""
    return {
        "name": "bench-scaling",
        "stage": "control",
        "precision": "float32",
        "duration_s": 4.0 if quick else 15.0,
        "id": {"n_taps": 60, "mu_normalized": 0.3, "duration_s": 2.0 if quick else 5.0},
        "control": {"n_taps": 120, "delay": 30, "mu_normalized": 0.1, "mu_ratio_sprung": 0.2},
        "engine": {"final_window": 2000, "kernel": "scan", "max_chunk": 16},
        "output": {"plots": False},
        "parameters": {
            "control.mu_normalized": {"values": [0.02, 0.05, 0.1, 0.2]},
            "control.delay": {"values": [20, 30, 40, 50]},
            "seed": {"values": [0, 1, 2, 3]},
        },
    }


WORKER = r"""
import json, sys, time
cfg = json.loads(sys.argv[1]); mode = sys.argv[2]
comm = None
if mode == "distributed":
    from qcar_jax.sweep import distributed as dist
    dist.initialize(sys.argv[3], 2, int(sys.argv[4]), timeout_s=120)
    comm = dist.Comm()
import jax
from qcar_jax.sweep import sharding
from qcar_jax.sweep.config import parse_sweep
from qcar_jax.sweep.engine import run_sweep
from qcar_jax.sweep.execution import Executor
mesh = sharding.local_mesh()
sweep = parse_sweep(cfg)
out = []
for rep in range(3):
    ex = Executor(mesh if mesh.size > 1 else None, None, comm)
    t, c = time.perf_counter(), time.process_time()
    res = run_sweep(sweep, executor=ex)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    out.append({"wall_s": wall, "cpu_s": cpu, "timings": res.timings, "chunks": len(res.chunks),
                "chunk_devices": sorted({c.get("devices", 1) for c in res.chunks})})
stage = res.stage
work = {"identification": float(sum(j.n for j in stage.id_runner.jobs)), "control": float(sum(j.n for j in stage.jobs))}
print("RESULT " + json.dumps({"devices": mesh.size, "process": jax.process_index(), "runs": out, "work": work}), flush=True)
"""


def _env(devices: int) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    flags = [
        f for f in env.get("XLA_FLAGS", "").split() if "force_host_platform_device_count" not in f
    ]
    flags.append(f"--xla_force_host_platform_device_count={devices}")
    env["XLA_FLAGS"] = " ".join(flags)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _parse(out: str) -> dict:
    for line in out.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError("worker printed no result:\n" + out[-3000:])


def _summarize(r: dict) -> dict:
    timed = min(r["runs"][1:], key=lambda x: x["timings"]["control_s"])  # best of the timed runs
    t = timed["timings"]
    w = r["work"]
    both = t["identification_s"] + t["control_s"]
    return {
        "control_config_samples_per_s": w["control"] / t["control_s"],
        "total_config_samples_per_s": (w["identification"] + w["control"]) / both,
        "control_s": round(t["control_s"], 3),
        "identification_s": round(t["identification_s"], 3),
        "first_run_wall_s": round(r["runs"][0]["wall_s"], 3),
        "timed_run_wall_s": round(timed["wall_s"], 3),
        # CPU seconds of the process (all threads) per wall second: < 1 means it did not get a
        # whole core (other load); a parallel run on an idle machine would approach the core count
        "timed_run_cpu_per_wall": round(timed["cpu_s"] / timed["wall_s"], 3),
        "chunks": timed["chunks"],
        "devices_per_chunk": timed["chunk_devices"],
    }


def run_case(cfg: dict, devices: int) -> dict:
    p = subprocess.run(
        [sys.executable, "-c", WORKER, json.dumps(cfg), "local"],
        check=False,
        env=_env(devices),
        capture_output=True,
        text=True,
        timeout=1800,
    )
    if p.returncode:
        raise RuntimeError(p.stdout[-2000:] + p.stderr[-3000:])
    return _summarize(_parse(p.stdout))


def run_two_processes(cfg: dict) -> dict:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-c",
                WORKER,
                json.dumps(cfg),
                "distributed",
                f"127.0.0.1:{port}",
                str(i),
            ],
            env=_env(1),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in (0, 1)
    ]
    outs = [p.communicate(timeout=1800) for p in procs]
    for p, (o, e) in zip(procs, outs):
        if p.returncode:
            raise RuntimeError(o[-2000:] + e[-3000:])
    r0, r1 = (_parse(o) for o, _ in outs)  # process 0's timings: its phases end after the gathers
    other = min(r1["runs"][1:], key=lambda x: x["timings"]["control_s"])
    return {
        **_summarize(r0),
        "processes": 2,
        "process_1_cpu_per_wall": round(other["cpu_s"] / other["wall_s"], 3),
    }


def merge_results(path: str, key: str, value: dict) -> None:
    """Set ``key`` in the JSON file at ``path`` keeping its other keys (locked read-modify-write,
    atomic rename)."""
    import fcntl

    from qcar_jax.common.io import write_json_atomic

    folder = os.open(
        os.path.dirname(os.path.abspath(path)), os.O_RDONLY
    )  # lock the folder: no lock file
    try:
        fcntl.flock(folder, fcntl.LOCK_EX)
        try:
            with open(path, encoding="utf-8") as fh:
                data = json.load(fh)
        except FileNotFoundError:
            data = {}
        data[key] = value
        write_json_atomic(path, data)
    finally:
        os.close(folder)  # releases the lock


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.scaling", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--quick", action="store_true", help="short signals (< 2 min)")
    ap.add_argument(
        "--out",
        default=os.path.join(HERE, "results.json"),
        help="results file (the 'scaling' key is replaced)",
    )
    args = ap.parse_args(argv)
    cfg = sweep_config(args.quick)
    res = {
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "quick": bool(args.quick),
        "cpu_count": os.cpu_count(),
        "load_avg_start": [round(v, 2) for v in os.getloadavg()],
        "sweep": {
            "configurations": 64,
            "control_samples": int(cfg["duration_s"] * 1000),
            "id_samples": int(cfg["id"]["duration_s"] * 1000),
            "control_n_taps": cfg["control"]["n_taps"],
            "max_chunk_per_device": cfg["engine"]["max_chunk"],
            "precision": cfg["precision"],
        },
        "note": (
            "forced host devices (XLA_FLAGS=--xla_force_host_platform_device_count) and local processes "
            "share this machine's CPU cores; speed-ups are bounded by the core count and by other load"
        ),
    }
    cases = {}
    for d in (1, 2, 4):
        print(f"  {d} device(s) ...", flush=True)
        cases[f"devices_{d}"] = run_case(cfg, d)
    print("  2 processes ...", flush=True)
    cases["processes_2"] = run_two_processes(cfg)
    base = cases["devices_1"]["control_config_samples_per_s"]
    for c in cases.values():
        c["speedup_vs_devices_1"] = round(c["control_config_samples_per_s"] / base, 3)
    res["cases"] = cases
    res["load_avg_end"] = [round(v, 2) for v in os.getloadavg()]
    merge_results(args.out, "scaling", res)
    print(
        f"{'case':14s} {'control cfg-samples/s':>22s} {'total cfg-samples/s':>20s} {'speed-up':>9s} {'CPU/wall':>9s}"
    )
    for k, c in cases.items():
        print(
            f"{k:14s} {c['control_config_samples_per_s']:22.4g} {c['total_config_samples_per_s']:20.4g} "
            f"{c['speedup_vs_devices_1']:9.2f} {c['timed_run_cpu_per_wall']:9.2f}"
        )
    print(
        f"load average {res['load_avg_start']} -> {res['load_avg_end']} on {os.cpu_count()} cores; wrote {args.out} ['scaling']"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
