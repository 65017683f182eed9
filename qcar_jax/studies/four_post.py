"""Four-post (full car) measurements of issue #19: the multi-channel identification's acceptance.

:func:`identification_acceptance` identifies the full car's 32 FIR paths (8 outputs × 4
actuators, :mod:`qcar_jax.lms_multi`) on the simulated rig — the ``full_car`` preset,
discretised as the rig model is by default (tustin, one sample of command delay, 1 kHz) — and
judges the final models on a fresh validation record (:mod:`qcar_jax.common.validation`):
per output ``rms_error_pct_<output>`` and per path ``rms_error_pct_<output>_from_<corner>``.

Run ``python -m qcar_jax.studies.four_post [--seed N] [--mode simultaneous|sequential]
[--out FILE.json]``: it prints the 32 per-path numbers and writes them (with the setup) to
``FILE.json``. The numbers in docs/four_post.md come from that command.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax import lms_multi, plant
from qcar_jax.common import excitation, plant_numpy, validation

__all__ = ["IdentificationSetup", "identification_acceptance", "main", "path_contributions", "rig_model"]

STREAM_ID, STREAM_VALIDATION = 0, 4  # as qcar_jax.sweep.signals_np numbers its noise streams


@dataclasses.dataclass(frozen=True)
class IdentificationSetup:
    """The identification run (defaults: the acceptance setting of docs/four_post.md).

    ``duration_s`` the whole identification record (gaps included) [s]; ``mode``
    simultaneous | sequential; ``gap_s`` the sequential silence between actuators [s];
    ``filters``/``rms`` each actuator's shaped noise (Butterworth cascade; pan velocity RMS,
    m/s); ``n_taps`` L; ``mu_normalized`` μ_n per input (``μ = μ_n / (L · rms²)``);
    ``validation_s`` the fresh validation record [s]; ``fs`` [Hz]; ``method`` /
    ``input_delay_samples`` the rig model's discretisation.
    """

    duration_s: float = 120.0
    mode: str = "sequential"
    gap_s: float = 2.5
    filters: tuple = ({"order": 8, "cutoff_hz": 250.0},)
    rms: float = 0.05
    n_taps: int = 2500
    mu_normalized: float = 0.8
    validation_s: float = 10.0
    fs: float = 1000.0
    method: str = "tustin"
    input_delay_samples: int = 1
    seed: int = 0


def rig_model(setup: IdentificationSetup) -> plant.StateSpace:
    """The simulated rig: the ``full_car`` preset, discretised, behind its command delay (float64;
    the numpy twin's matrices, equal to :func:`qcar_jax.plant.discretize`'s, built without JAX dispatch)."""
    mats = plant_numpy.discretize(plant_numpy.full_car_ss(), setup.fs, setup.method)
    return plant.with_input_delay(plant.StateSpace(*(jnp.asarray(m) for m in mats), 1.0 / setup.fs),
                                  setup.input_delay_samples)


def path_contributions(dss: plant.StateSpace, u) -> np.ndarray:
    """``(n, n_outputs, n_inputs)``: each output's response to each input column of ``u (n, n_inputs)``
    played alone, from rest (the paths' contributions ``c_oi``)."""
    u = np.asarray(u, float)
    cols = [np.asarray(plant.simulate(dss, jnp.asarray(u * (np.arange(u.shape[1]) == i)))) for i in range(u.shape[1])]
    return np.stack(cols, axis=2)


def identification_acceptance(setup: IdentificationSetup = IdentificationSetup()) -> dict:
    """Identify the 32 paths and validate them; returns a JSON-able dict with the setup, the
    per-output and per-path validation errors [%] (names as :mod:`qcar_jax.common.validation`),
    their maxima, and the identification's compute time [s]."""
    if not jax.config.jax_enable_x64:
        raise RuntimeError("identification_acceptance runs in float64: set JAX_ENABLE_X64=1 (the CLI entry does)")
    dss = rig_model(setup)
    fs = setup.fs
    n = int(round(setup.duration_s * fs))
    u = excitation.excitation(setup.mode, n, 4, setup.filters, setup.rms, fs, seed=setup.seed, stream=STREAM_ID,
                              gap_samples=int(round(setup.gap_s * fs)))
    y = np.asarray(plant.simulate(dss, jnp.asarray(u)))
    mu = lms_multi.raw_steps(jnp.full((y.shape[1],), setup.mu_normalized), setup.n_taps, jnp.full((4,), setup.rms**2))
    t0 = time.perf_counter()
    res = lms_multi.identify(u, y, mu, setup.n_taps)
    weights = np.asarray(res.weights)
    compute_s = time.perf_counter() - t0
    nv = int(round(setup.validation_s * fs))
    uv = excitation.simultaneous_noise(nv, 4, setup.filters, setup.rms, fs, seed=setup.seed, stream=STREAM_VALIDATION)
    contrib = path_contributions(dss, uv)
    per_output = validation.mimo_validation_rms_error_pct(weights, uv, contrib.sum(axis=2))
    per_path = validation.path_validation_rms_error_pct(weights, uv, contrib)
    outputs, inputs = plant.FULL_CAR_OUTPUTS, plant.CORNERS
    names = validation.path_metric_names(outputs, inputs)
    return {
        "setup": dataclasses.asdict(setup),
        "per_output": {f"rms_error_pct_{o}": float(v) for o, v in zip(outputs, per_output)},
        "per_path": {names[o][i]: float(per_path[o, i]) for o in range(len(outputs)) for i in range(len(inputs))},
        "max_per_output_pct": float(np.max(per_output)),
        "max_per_path_pct": float(np.max(per_path)),
        "paths_within_1pct": int(np.sum(per_path <= 1.0)),
        "diverged": [bool(v) for v in np.asarray(res.diverged)],
        "identification_compute_s": compute_s,
    }


def _table(result: dict) -> str:
    outputs, inputs = plant.FULL_CAR_OUTPUTS, plant.CORNERS
    names = validation.path_metric_names(outputs, inputs)
    lines = ["output \\ from  " + "  ".join(f"{c:>7}" for c in inputs) + "   per output"]
    for o, out in enumerate(outputs):
        row = "  ".join(f"{result['per_path'][names[o][i]]:7.3f}" for i in range(len(inputs)))
        lines.append(f"{out:<14} {row}   {result['per_output'][f'rms_error_pct_{out}']:7.3f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m qcar_jax.studies.four_post",
                                description="The full car's 32-path identification, validated per path (issue #19).")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mode", choices=excitation.MODES, default=IdentificationSetup.mode)
    p.add_argument("--mu-normalized", type=float, default=IdentificationSetup.mu_normalized)
    p.add_argument("--out", default=None, help="write the result as JSON to this file")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    setup = IdentificationSetup(seed=args.seed, mode=args.mode, mu_normalized=args.mu_normalized,
                                gap_s=IdentificationSetup.gap_s if args.mode == "sequential" else 0.0)
    result = identification_acceptance(setup)
    print(_table(result))
    print(f"max per path {result['max_per_path_pct']:.3f} %, {result['paths_within_1pct']}/32 paths <= 1 %, "
          f"max per output {result['max_per_output_pct']:.3f} %; compute {result['identification_compute_s']:.1f} s")
    if args.out:
        tmp = args.out + ".tmp"
        with open(tmp, "w") as f:
            json.dump(result, f, indent=2)
        import os

        os.replace(tmp, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
