"""Per-sample compute time of the rig runner at the thesis' rig sizes.

ID 700 taps × 2 paths (§6.3.3), controller 1700 taps, delay 550 (§6.4.3), sim backend in
``fast`` pacing (the loop runs back to back; every sample's compute is timed by the runner
itself: from the sample's arrival to the end of adaptation and watchdog). Prints p50 / p99 /
p99.9 / max per phase and the share of samples over the 1 ms period.

    python benchmarks/rig_timing.py [--id-s 20] [--control-s 20] [--variant fxlms]   # in the project venv

A shared VM shows rare multi-millisecond stalls (the process is descheduled); they are
counted, not hidden. For hard 1 kHz see docs/rig.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from qcar_jax.spec import rig_settings as settings
from qcar_jax.rig import backends
from qcar_jax.common import plant_numpy
from qcar_jax.rig.runner import RigOptions, Runner


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--id-s", type=float, default=20.0)
    ap.add_argument("--control-s", type=float, default=20.0)
    ap.add_argument("--variant", default="fxlms", choices=("fxlms", "modified", "prewhitened"))
    ap.add_argument("--json", metavar="FILE")
    a = ap.parse_args(argv)
    fs = 1000.0
    s = settings.example()
    s["identification"].update(
        n_taps=700,
        duration_s=a.id_s,
        excitation={
            "filters": [{"order": 1, "cutoff_hz": 4.0}, {"order": 4, "cutoff_hz": 85.0}],
            "rms": 0.05,
        },
    )
    s["control"].update(
        n_taps=1700, delay=550, variant=a.variant, mu_normalized={"sprung": 0.002, "unsprung": 0.02}
    )
    s = settings.validate(s)
    des = plant_numpy.simulated_desired(
        int(a.control_s * fs),
        fs,
        np.random.default_rng(1),
        filters=({"order": 1, "cutoff_hz": 4.0}, {"order": 4, "cutoff_hz": 50.0}),
    )
    runner = Runner(
        s,
        backends.SimBackend(plant_numpy.LinearQuarterCar(fs), fs, "fast"),
        des,
        RigOptions(hold_s=0.5),
    )
    summ = runner.run()
    t = summ["timing"]
    print(
        f"stop: {summ['stop_reason']}; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"
    )
    for name, p in t["compute_us_by_state"].items():
        print(
            f"{name:9s} compute p50 {p['p50']:6.1f} µs  p99 {p['p99']:6.1f} µs  p99.9 {p['p999']:8.1f} µs  max {p['max']:8.0f} µs  (n={p['n']})"
        )
    lat = t["latency_us"]
    print(f"latency (sample in → command out) p50 {lat['p50']:.1f} µs  p99 {lat['p99']:.1f} µs")
    n = t["compute_us"]["n"]
    print(
        f"deadline misses (compute > 1 ms): {t['deadline_misses']} of {n} ({100 * t['deadline_misses'] / n:.3f} %)"
    )
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(summ["timing"], fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
