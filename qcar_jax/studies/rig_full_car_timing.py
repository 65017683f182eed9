"""Does the numpy rig runner hold 1 kHz on the full car? (issue #19 item 6: compute p99 ≤ 250 µs)

    OPENBLAS_NUM_THREADS=1 qcar study rig-full-car-timing --out docs/rig_full_car_timing.json

For each controller size N (``--taps``) and model length L (``--model-taps``): a multi-channel
settings file (:func:`qcar_jax.spec.rig_settings.full_car_best`: 4 references (the unsprung
desired responses) × 4 actuators × N taps, errors of all 8 channels, the true paths (8, 4, L)),
then ``--seconds`` of control by :class:`qcar_jax.rig.runner_multi.MultiRunner` on the linear full
car (:class:`qcar_jax.rig.backends.MultiSimBackend`, ``--pacing realtime``: the loop waits for
each 1 ms tick as on the rig) replaying an ISO 8608 class-C road at 20 m/s. Reported per size,
from the run's own timing (the summary's percentiles, :func:`qcar_jax.rig.summary.percentiles`):
the control state's compute time (sample in → all work done, less the write call) p50 / p99 /
p99.9 / max, latency p99, deadline misses, samples lost, and the thread CPU time per sample
(p50 / p99: what the loop itself costs, without the time the OS gave to other processes); the
machine (CPUs, load average before and after, BLAS threads). ``fits`` = compute p99 ≤ ``--budget-us``.
No JAX.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time

import numpy as np

__all__ = ["measure", "main"]


def _size(n_taps: int, model_taps: int, seconds: float, variant: str, pacing: str, seed: int) -> dict:
    from qcar_jax.common import plant_numpy
    from qcar_jax.common.road import full_car_road_response
    from qcar_jax.rig import backends
    from qcar_jax.rig.runner import RigOptions
    from qcar_jax.rig.runner_multi import MultiRunner
    from qcar_jax.spec.rig_settings import full_car_best

    fs = 1000.0
    models = plant_numpy.full_car_paths(model_taps, fs)
    desired = full_car_road_response(seconds, fs, seed)
    with tempfile.TemporaryDirectory(prefix="qcar-timing-") as d:
        spec = full_car_best(d, models=models, n_taps=n_taps, delay=min(100, n_taps // 3), mu_normalized=0.002, fs=fs,
                             variant=variant)
        opts = RigOptions(ramp_s=0.5, idle_s=0.1, hold_s=0.2, velocity_limit_m_s=5.0, stroke_m=0.25, accel_range_g=1000.0,
                          divergence_db=200.0, max_lost_burst=100_000, max_silence_s=10.0)
        be = backends.MultiSimBackend(plant_numpy.LinearFullCar(fs), fs, pacing=pacing)
        s = MultiRunner(spec, be, desired, models, opts).run()
    t = s["timing"]
    c = t["compute_us_by_state"]["control"]
    return {
        "n_taps": n_taps, "model_taps": model_taps, "variant": variant, "references": 4, "actuators": 4, "error_channels": 8,
        "control_s": seconds, "stop_reason": s["stop_reason"],
        "compute_us": {k: c[k] for k in ("p50", "p99", "p999", "max", "n")},
        "cpu_us": {k: t["cpu_us_control"][k] for k in ("p50", "p99", "p999", "max")},
        "latency_us_p99": t["latency_us"]["p99"], "deadline_misses": t["deadline_misses"],
        "lost_samples": s["counts"]["lost"], "rms_error_pct_max": s["metrics"]["control"].get("rms_error_pct_max"),
    }


def _one_actuator_reference(seconds: float, pacing: str) -> dict:
    """The one-actuator runner at the thesis' sizes (controller 1700 taps, models 2 × 700, delay 550,
    ``fxlms``, models given) under the same conditions: the machine's yardstick (docs/rig.md
    measured it at p50 11-16 µs, p99 27-110 µs on this VM at load 6-11)."""
    from qcar_jax.common import plant_numpy
    from qcar_jax.rig import backends
    from qcar_jax.rig.runner import RigOptions, Runner
    from qcar_jax.spec import rig_settings

    fs = 1000.0
    st = rig_settings.example()
    st["identification"].update(n_taps=700)
    st["control"].update(n_taps=1700, delay=550, variant="fxlms")
    car = plant_numpy.LinearQuarterCar(fs)
    A, B, C, D = car.dss
    models = np.zeros((2, 700))
    x = B[:, 0].copy()  # the paths behind the rig's one-sample delay
    for k in range(1, 700):
        models[:, k] = C @ x
        x = A @ x
    desired = plant_numpy.simulated_desired(int(round(seconds * fs)), fs, np.random.default_rng(1))
    opts = RigOptions(ramp_s=0.5, idle_s=0.1, hold_s=0.2, max_lost_burst=100_000, max_silence_s=10.0)
    s = Runner(st, backends.SimBackend(car, fs, pacing), desired, opts, models=models).run()
    c = s["timing"]["compute_us_by_state"]["control"]
    return {"n_taps": 1700, "model_taps": 700, "variant": "fxlms", "control_s": seconds,
            "compute_us": {k: c[k] for k in ("p50", "p99", "p999", "max", "n")}, "deadline_misses": s["timing"]["deadline_misses"]}


def measure(*, taps=(200, 300, 400), model_taps=(200, 400, 700), seconds=10.0, variant="modified", pacing="realtime",
            budget_us=250.0, seed=0) -> dict:
    """The grid of sizes (the module docstring); a JSON-able dict."""
    load0 = os.getloadavg() if hasattr(os, "getloadavg") else None
    t0 = time.time()
    rows = []
    for n in taps:
        for L in model_taps:
            r = _size(int(n), int(L), float(seconds), variant, pacing, seed)
            r["fits"] = bool(r["compute_us"]["p99"] <= budget_us)
            rows.append(r)
            print(f"N {n:4d}  L {L:4d}: compute p50 {r['compute_us']['p50']:7.1f} µs, p99 {r['compute_us']['p99']:8.1f} µs; "
                  f"cpu p99 {r['cpu_us']['p99']:7.1f} µs; misses {r['deadline_misses']}", flush=True)
    ref = _one_actuator_reference(float(seconds), pacing)
    print(f"one-actuator runner (N 1700, L 2 x 700, fxlms): compute p50 {ref['compute_us']['p50']:.1f} µs, "
          f"p99 {ref['compute_us']['p99']:.1f} µs", flush=True)
    load1 = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "one_actuator_reference": ref,
        "settings": {"fs": 1000.0, "road": "ISO 8608 class C, 20 m/s", "plant": "linear full car (zoh)", "variant": variant,
                     "pacing": pacing, "seconds_per_size": seconds, "budget_us": budget_us},
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "numpy": np.__version__, "load_average_before": load0, "load_average_after": load1,
                    "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS")},
        "sizes": rows,
        "fits": [[r["n_taps"], r["model_taps"]] for r in rows if r["fits"]],
        "wall_s": time.time() - t0,
    }


def _ints(text):
    try:
        v = [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"a comma-separated list of integers, got {text!r}") from None
    if not v or any(x < 1 or x > 5000 for x in v):
        raise argparse.ArgumentTypeError(f"integers in [1, 5000], got {text!r}")
    return v


def main(argv=None, prog: str = "qcar study rig-full-car-timing") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="results file (JSON), written atomically")
    p.add_argument("--taps", type=_ints, default=[200, 300, 400], help="controller taps N per path (default 200,300,400)")
    p.add_argument("--model-taps", type=_ints, default=[200, 400, 700], help="model length L (default 200,400,700)")
    p.add_argument("--seconds", type=float, default=10.0, help="control seconds per size (default 10)")
    p.add_argument("--variant", default="modified", choices=["fxlms", "modified"])
    p.add_argument("--pacing", default="realtime", choices=["realtime", "fast"])
    p.add_argument("--budget-us", type=float, default=250.0)
    a = p.parse_args(argv)
    if not 1.0 <= a.seconds <= 600.0:
        print(f"error: --seconds must be in [1, 600], got {a.seconds:g}", file=sys.stderr)
        return 2
    try:
        res = measure(taps=a.taps, model_taps=a.model_taps, seconds=a.seconds, variant=a.variant, pacing=a.pacing,
                      budget_us=a.budget_us)
    except KeyboardInterrupt:
        return 130
    res["command"] = ("OPENBLAS_NUM_THREADS=1 " if os.environ.get("OPENBLAS_NUM_THREADS") == "1" else "") + \
        "qcar study rig-full-car-timing " + " ".join(sys.argv[1:] if argv is None else argv)
    from qcar_jax.common.io import write_json_atomic

    folder = os.path.dirname(os.path.abspath(a.out))
    os.makedirs(folder, exist_ok=True)
    write_json_atomic(a.out, res)
    print(f"{a.out}: compute p99 <= {a.budget_us:g} µs at (N, L) = {res['fits']}")
    return 0
