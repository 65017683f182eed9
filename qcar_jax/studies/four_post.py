"""Four-post (full car) measurements of issue #19: the multi-channel identification's acceptance.

:func:`identification_acceptance` identifies the full car's 32 FIR paths (8 outputs × 4
actuators, :mod:`qcar_jax.lms_multi`) on the simulated rig — the ``full_car`` preset,
discretised as the rig model is by default (tustin, one sample of command delay, 1 kHz) — and
judges the final models on a fresh validation record (:mod:`qcar_jax.common.validation`):
per output ``rms_error_pct_<output>`` and per path ``rms_error_pct_<output>_from_<corner>``.

:func:`twr_measurement` runs the multi-channel TWR (:mod:`qcar_jax.twr_multi`) on the same rig
against an ISO 8608 class-C road at 20 m/s.

Run ``qcar study four-post [id] [--seed N] [--mode simultaneous|sequential]
[--out FILE.json]``: it prints the 32 per-path numbers and writes them (with the setup) to
``FILE.json``; ``qcar study four-post twr [--out FILE.json]`` the TWR's
per-iteration errors. The numbers in docs/four_post.md come from these commands.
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

__all__ = ["IdentificationSetup", "TwrSetup", "band_limited_error_pct", "identification_acceptance", "main",
           "path_contributions", "relative_weights", "rig_model", "twr_measurement"]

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


def relative_weights(desired) -> np.ndarray:
    """Output weights ``1 / mean square`` of each desired channel, largest 1
    (:func:`qcar_jax.twr_multi.relative_output_weights`, its home)."""
    from qcar_jax import twr_multi

    return twr_multi.relative_output_weights(desired)


def band_limited_error_pct(error, desired, fs: float, band_hz) -> np.ndarray:
    """Per channel ``100 · RMS(B e) / RMS(B y_d)``, ``B`` the ideal (FFT-mask) band-pass
    ``band_hz = (lo, hi)`` [Hz] over the whole record: the error where the drive can act."""
    e, d = np.asarray(error, float), np.asarray(desired, float)
    f = np.fft.rfftfreq(e.shape[0], 1.0 / fs)
    m = ((f >= band_hz[0]) & (f <= band_hz[1]))[:, None]
    eb = np.fft.irfft(np.fft.rfft(e, axis=0) * m, e.shape[0], axis=0)
    db = np.fft.irfft(np.fft.rfft(d, axis=0) * m, d.shape[0], axis=0)
    return 100.0 * np.sqrt(np.mean(eb**2, axis=0) / np.mean(db**2, axis=0))


@dataclasses.dataclass(frozen=True)
class TwrSetup:
    """The multi-channel TWR measurement: H1 from ``id_s`` of simultaneous shaped noise on the
    four pans (``filters``, ``rms`` m/s each; Welch ``nperseg``), the inverse in ``band_hz`` with
    Tikhonov ``regularization`` (relative to σ_peak²) and ``taper_hz``, output weights
    :func:`relative_weights` (``relative_weights``; else all 1), ``n_iter`` playbacks with
    learning factor ``alpha``, on an ISO 8608 road (``road_class`` at ``speed_m_s`` for
    ``road_s``, ``road_seed``) whose desired responses are the zoh model's (no delay); the rig is
    :func:`rig_model` (tustin, one sample of delay)."""

    id_s: float = 120.0
    filters: tuple = ()
    rms: float = 0.05
    nperseg: int = 4096
    band_hz: tuple = (0.2, 490.0)
    regularization: float = 1e-4
    taper_hz: float = 0.1
    relative_weights: bool = True
    alpha: float = 1.0
    n_iter: int = 8
    road_class: str = "C"
    speed_m_s: float = 20.0
    road_s: float = 60.0
    road_seed: int = 1
    fs: float = 1000.0
    seed: int = 0


def twr_measurement(setup: TwrSetup = TwrSetup()) -> dict:
    """H1 of the 8 × 4 FRF matrix, its regularised pseudo-inverse, ``n_iter`` playbacks; returns
    the per-iteration per-channel RMS error [%] (whole band, and in ``band_hz``), the H1 error
    against the model's FRF matrix, and the desired responses' energy share above the band."""
    from qcar_jax import signals, twr_multi
    from qcar_jax.spec.signals import Iso8608Road
    from qcar_jax.sweep import signals_np

    fs = setup.fs
    dss = rig_model(IdentificationSetup(fs=fs))
    sos = signals.cascade_sos(list(setup.filters), fs)
    est, _, _ = twr_multi.identify_frf(jax.random.PRNGKey(setup.seed), dss, int(round(setup.id_s * fs)), sos,
                                       setup.rms, setup.nperseg)
    f = np.asarray(est.freqs_hz)
    h_true = np.asarray(plant.frequency_response_matrix(dss, jnp.asarray(f)))
    peak = np.abs(h_true).max(axis=(0, 2))[None, :, None]
    h1_err = np.abs(np.asarray(est.frf) - h_true) / peak
    road = Iso8608Road(speed_m_s=setup.speed_m_s, duration_s=setup.road_s, iso8608_class=setup.road_class,
                       seed=setup.road_seed)
    desired = signals_np.road_response(road, plant.FullCarParams.full_car(), fs)
    weights = relative_weights(desired) if setup.relative_weights else None
    gain = twr_multi.inverse_gain(est.frf, est.freqs_hz, weights=weights, band_hz=setup.band_hz,
                                  regularization=setup.regularization, taper_hz=setup.taper_hz)
    res = twr_multi.iterate(dss, desired, twr_multi.inverse_kernel(gain, setup.nperseg), alpha=setup.alpha,
                            n_iter=setup.n_iter)
    pct = np.asarray(res.rms_error_pct)
    in_band = band_limited_error_pct(np.asarray(res.error), desired, fs, setup.band_hz)
    spec = np.abs(np.fft.rfft(desired, axis=0)) ** 2
    above = 100.0 * spec[np.fft.rfftfreq(desired.shape[0], 1.0 / fs) > setup.band_hz[1]].sum(axis=0) / spec.sum(axis=0)
    outputs = plant.FULL_CAR_OUTPUTS
    bands = {"0.5-2": (0.5, 2.0), "2-90": (2.0, 90.0), "90-300": (90.0, 300.0)}
    return {
        "setup": dataclasses.asdict(setup),
        "rms_error_pct_by_iteration": {o: [float(v) for v in pct[:, j]] for j, o in enumerate(outputs)},
        "final": {f"rms_error_pct_{o}": float(pct[-1, j]) for j, o in enumerate(outputs)},
        "final_in_band": {f"rms_error_pct_{o}": float(in_band[j]) for j, o in enumerate(outputs)},
        "desired_energy_pct_above_band": {o: float(above[j]) for j, o in enumerate(outputs)},
        "h1_max_error_rel_row_peak": {k: float(h1_err[(f >= lo) & (f <= hi)].max()) for k, (lo, hi) in bands.items()},
        "diverged": bool(res.diverged),
    }


def _table(result: dict) -> str:
    outputs, inputs = plant.FULL_CAR_OUTPUTS, plant.CORNERS
    names = validation.path_metric_names(outputs, inputs)
    lines = ["output \\ from  " + "  ".join(f"{c:>7}" for c in inputs) + "   per output"]
    for o, out in enumerate(outputs):
        row = "  ".join(f"{result['per_path'][names[o][i]]:7.3f}" for i in range(len(inputs)))
        lines.append(f"{out:<14} {row}   {result['per_output'][f'rms_error_pct_{out}']:7.3f}")
    return "\n".join(lines)


def main(argv=None, prog: str = "qcar study four-post") -> int:
    p = argparse.ArgumentParser(prog=prog,
                                description="The full car's 32-path identification, validated per path (issue #19).")
    p.add_argument("what", nargs="?", choices=("id", "twr"), default="id",
                   help="id: the 32-path identification (default); twr: the multi-channel TWR on a class-C road")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mode", choices=excitation.MODES, default=IdentificationSetup.mode)
    p.add_argument("--mu-normalized", type=float, default=IdentificationSetup.mu_normalized)
    p.add_argument("--band-hz", type=float, nargs=2, default=TwrSetup.band_hz, metavar=("LO", "HI"),
                   help="twr: the inverse's band [Hz]")
    p.add_argument("--out", default=None, help="write the result as JSON to this file")
    args = p.parse_args(argv)
    if not jax.config.jax_enable_x64:  # the process-wide flag is the command's (qcar study four-post) to set
        print("four_post: error: needs float64: run it as `qcar study four-post ...`", file=sys.stderr)
        return 2
    if args.what == "twr":
        result = twr_measurement(TwrSetup(seed=args.seed, band_hz=tuple(args.band_hz)))
        for o in plant.FULL_CAR_OUTPUTS:
            it = " ".join(f"{v:6.3f}" for v in result["rms_error_pct_by_iteration"][o])
            print(f"{o:<12} {it}   in band {result['final_in_band'][f'rms_error_pct_{o}']:.3f} %, "
                  f"desired above band {result['desired_energy_pct_above_band'][o]:.3f} % of energy")
        print("H1 max |error| / the output's peak |H|:", {k: f"{v:.2e}" for k, v in result["h1_max_error_rel_row_peak"].items()})
        _write(args.out, result)
        return 0
    setup = IdentificationSetup(seed=args.seed, mode=args.mode, mu_normalized=args.mu_normalized,
                                gap_s=IdentificationSetup.gap_s if args.mode == "sequential" else 0.0)
    result = identification_acceptance(setup)
    print(_table(result))
    print(f"max per path {result['max_per_path_pct']:.3f} %, {result['paths_within_1pct']}/32 paths <= 1 %, "
          f"max per output {result['max_per_output_pct']:.3f} %; compute {result['identification_compute_s']:.1f} s")
    _write(args.out, result)
    return 0


def _write(path, result: dict) -> None:
    if not path:
        return
    import os

    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(result, f, indent=2)
    os.replace(tmp, path)

