"""Does the numpy rig runner hold 1 kHz on the full car? (issue #19 item 6: compute p99 ≤ 250 µs)

    OPENBLAS_NUM_THREADS=1 qcar study rig-full-car-timing --out docs/rig_full_car_timing.json

For each controller size N (``--taps``) and model length L (``--model-taps``): a multi-channel
settings file (:func:`qcar_jax.spec.rig_settings.full_car_best`: 4 references (the unsprung
desired responses) × 4 actuators × N taps, errors of all 8 channels, the true paths (8, 4, L)),
then ``--seconds`` of control by :class:`qcar_jax.rig.runner_multi.MultiRunner` on the linear full
car (:class:`qcar_jax.rig.backends.MultiSimBackend`, ``--pacing realtime``: the loop waits for
each 1 ms tick as on the rig) replaying an ISO 8608 class-C road at 20 m/s. Reported per size,
from the run's own timing (the summary's percentiles, :func:`qcar_jax.rig.summary.percentiles`):
the control state's compute time (sample in → all work done, less the write call) p50 / p90 /
p99 / p99.9 / max and the fractions of samples over ``--budget-us`` and over 1000 µs (the
period), read from the run's log (every sample's ``compute_us``), latency p99, deadline misses,
samples lost, and the thread CPU time per sample (p50 / p99: what the loop itself costs, without
the time the OS gave to other processes), with the load average before and after each size; the
machine (CPUs, BLAS threads). ``fits`` = compute p99 ≤ ``--budget-us``. The one-actuator runner
at the thesis' sizes is measured the same way as a yardstick (``--no-reference``: not). No JAX.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time

import numpy as np

__all__ = ["measure", "compute_distribution", "main"]


def _load() -> list | None:
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


def _distribution(c: np.ndarray, budget_us: float) -> dict:
    from qcar_jax.rig.summary import percentiles

    out = percentiles(c)
    out["frac_over_budget"] = float(np.mean(c > budget_us)) if c.size else float("nan")
    out["frac_over_1000_us"] = float(np.mean(c > 1000.0)) if c.size else float("nan")
    return out


def compute_distribution(log_path, budget_us: float) -> dict:
    """The control state's compute time per sample [µs] from a rig log: p50 / p90 / p99 / p99.9 /
    max / mean / n and the fractions of samples over ``budget_us`` and over 1000 µs; the same
    (``no_catch_up``) over the samples not preceded by lost ones (a sample after a loss also
    advances the tap lines over every lost sample), with ``frac_after_loss``."""
    from qcar_jax.rig.log import STATES, read_log

    log = read_log(log_path)
    rows = log.column("state") == STATES.index("control")
    c, lost = log.column("compute_us")[rows], log.column("lost")[rows]
    out = _distribution(c, budget_us)
    out["frac_after_loss"] = float(np.mean(lost > 0)) if c.size else float("nan")
    out["no_catch_up"] = _distribution(c[lost == 0], budget_us)
    return out


def _size(n_taps: int, model_taps: int, seconds: float, variant: str, pacing: str, seed: int, budget_us: float) -> dict:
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
        load0 = _load()
        s = MultiRunner(spec, be, desired, models, opts, log_path=os.path.join(d, "rig.log")).run()
        load1 = _load()
        c = compute_distribution(os.path.join(d, "rig.log"), budget_us)
    t = s["timing"]
    return {
        "n_taps": n_taps, "model_taps": model_taps, "variant": variant, "references": 4, "actuators": 4, "error_channels": 8,
        "control_s": seconds, "stop_reason": s["stop_reason"], "load_average_before": load0, "load_average_after": load1,
        "compute_us": c,
        "cpu_us": {k: t["cpu_us_control"][k] for k in ("p50", "p99", "p999", "max")},
        "latency_us_p99": t["latency_us"]["p99"], "deadline_misses": t["deadline_misses"],
        "lost_samples": s["counts"]["lost"], "rms_error_pct_max": s["metrics"]["control"].get("rms_error_pct_max"),
    }


def _one_actuator_reference(seconds: float, pacing: str, budget_us: float) -> dict:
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
    with tempfile.TemporaryDirectory(prefix="qcar-timing-") as d:
        load0 = _load()
        s = Runner(st, backends.SimBackend(car, fs, pacing), desired, opts, models=models, log_path=os.path.join(d, "rig.log")).run()
        load1 = _load()
        c = compute_distribution(os.path.join(d, "rig.log"), budget_us)
    return {"n_taps": 1700, "model_taps": 700, "variant": "fxlms", "control_s": seconds, "load_average_before": load0,
            "load_average_after": load1, "compute_us": c, "deadline_misses": s["timing"]["deadline_misses"],
            "lost_samples": s["counts"]["lost"]}


def _line(c: dict, budget_us: float) -> str:
    q = c["no_catch_up"]
    return (f"compute p50 {c['p50']:7.1f} µs, p90 {c['p90']:7.1f}, p99 {c['p99']:8.1f}, p99.9 {c['p999']:8.1f}; "
            f"> {budget_us:g} µs {100 * c['frac_over_budget']:.2f} %, > 1000 µs {100 * c['frac_over_1000_us']:.2f} %; "
            f"{100 * c['frac_after_loss']:.1f} % after a loss; without those p99 {q['p99']:.1f}, "
            f"> {budget_us:g} µs {100 * q['frac_over_budget']:.2f} %")


def measure(*, taps=(200, 300, 400), model_taps=(200, 400, 700), seconds=10.0, variant="modified", pacing="realtime",
            budget_us=250.0, seed=0, reference=True) -> dict:
    """The grid of sizes (the module docstring); a JSON-able dict."""
    load0 = _load()
    t0 = time.time()
    rows = []
    for n in taps:
        for L in model_taps:
            r = _size(int(n), int(L), float(seconds), variant, pacing, seed, budget_us)
            r["fits"] = bool(r["compute_us"]["p99"] <= budget_us)
            rows.append(r)
            print(f"N {n:4d}  L {L:4d}: {_line(r['compute_us'], budget_us)}; cpu p99 {r['cpu_us']['p99']:7.1f} µs; "
                  f"misses {r['deadline_misses']}, lost {r['lost_samples']}; load {r['load_average_before'][0]:.1f} -> "
                  f"{r['load_average_after'][0]:.1f}", flush=True)
    ref = None
    if reference:
        ref = _one_actuator_reference(float(seconds), pacing, budget_us)
        print(f"one-actuator runner (N 1700, L 2 x 700, fxlms): {_line(ref['compute_us'], budget_us)}", flush=True)
    load1 = _load()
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
    p.add_argument("--no-reference", action="store_true", help="skip the one-actuator runner's yardstick run")
    a = p.parse_args(argv)
    if not 1.0 <= a.seconds <= 600.0:
        print(f"error: --seconds must be in [1, 600], got {a.seconds:g}", file=sys.stderr)
        return 2
    try:
        res = measure(taps=a.taps, model_taps=a.model_taps, seconds=a.seconds, variant=a.variant, pacing=a.pacing,
                      budget_us=a.budget_us, reference=not a.no_reference)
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
