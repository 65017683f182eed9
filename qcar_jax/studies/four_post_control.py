"""The four-post acceptance measurement (issue #19 item 4): multi-channel FxLMS on the full car
replaying an ISO 8608 road, against the multi-channel Wiener floor of the same sizes.

    qcar study four-post-control --out runs/four_post  # writes results.json
    qcar study four-post-control --out runs/four_post --export runs/four_post/rig  # + best.yaml for qcar rig

The run: the ``full_car`` preset, zoh at ``fs``; desired = the plant's response to an ISO 8608
road (:func:`qcar_jax.sweep.signals_np.road_response`: class, speed, duration, seed); the loop's
plant is the same zoh model behind the rig's one-sample DAC delay; the "identified" models are
the true command → sensor paths (DAC delay included) truncated to ``--model-taps`` (a stand-in
for multi-channel identification). The controller: references the four unsprung desired
responses, errors of all 8 outputs, ``--n-taps`` / ``--delay``, warm start ``init: wiener``
(:func:`qcar_jax.common.wiener_multi.warm_start` on the models over the first
``--warm-start-s`` of the record), then ``--variant`` FxLMS, the largest μ_n ``--mu-n``, per channel ∝ P_f,o / P̄_o
(:func:`relative_error_steps`).
``--export DIR`` writes the configuration for the multi-channel rig runner
(:func:`qcar_jax.spec.rig_settings.full_car_best`: ``best.yaml`` ``qcar-rig-settings-multi/1``,
``best_models.npz`` the models (8, 4, L), ``best_controller.npz`` the final weights as
``init: file``); ``qcar rig --settings DIR/best.yaml --backend sim`` then runs it.
Reported per channel over the last ``--window-s``: the RMS error % and dB, convergence time,
divergence (:func:`qcar_jax.fxlms_multi.channel_metrics`), the warm start's error held fixed
(the first window), and the Wiener floor (true plant, same window), and their ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

__all__ = ["measure", "main", "relative_error_steps"]


from qcar_jax.spec.stepsize import relative_error_steps  # (its home; re-exported here)


def measure(*, fs=1000.0, road_class="C", speed_m_s=20.0, duration_s=600.0, seed=0, n_taps=400, delay=100,
            model_taps=1000, variant="modified", mu_n=0.003, warm_start_s=60.0, window_s=10.0,
            dtype="float32", export_dir=None) -> dict:
    """The measurement (see the module docstring); returns the results as a JSON-able dict."""
    import jax

    if dtype == "float64" and not jax.config.jax_enable_x64:  # the process-wide flag is the command's to set
        raise ValueError("dtype float64 needs jax_enable_x64 (qcar study four-post-control sets it)")
    import jax.numpy as jnp

    from qcar_jax import fxlms_multi, plant
    from qcar_jax.common import plant_numpy, wiener_multi
    from qcar_jax.spec import stepsize
    from qcar_jax.spec.signals import Iso8608Road
    from qcar_jax.sweep import signals_np

    t0 = time.time()
    timing = {}
    params = plant.FullCarParams.full_car()
    spec = Iso8608Road(speed_m_s=speed_m_s, duration_s=duration_s, iso8608_class=road_class, seed=seed)
    desired = signals_np.road_response(spec, params, fs, "zoh")
    mats = plant_numpy.discretize(plant_numpy.full_car_ss(params.as_dict()), fs, "zoh")
    dss = plant.StateSpace(*(jnp.asarray(m) for m in mats), 1.0 / fs)
    models = np.moveaxis(np.asarray(plant.impulse_response(plant.with_input_delay(dss, 1), model_taps)), 0, -1)
    timing["desired_and_models_s"] = time.time() - t0
    window = int(round(window_s * fs))
    names = plant.FULL_CAR_OUTPUTS

    t = time.time()
    fl = wiener_multi.floor(desired, n_taps, delay, plant=mats, dac_delay=1, window=window)
    timing["floor_s"] = time.time() - t

    t = time.time()
    n_ws = int(round(warm_start_s * fs))
    w0 = wiener_multi.warm_start(models, desired[:n_ws], n_taps, delay)
    timing["warm_start_s"] = time.time() - t

    t = time.time()
    dt = jnp.float64 if dtype == "float64" else jnp.float32
    s = fxlms_multi.setup(desired.astype(dt), dss, models.astype(dt), n_taps, delay, mu_normalized=1.0, dac_delay=1,
                          variant=variant, w0=w0.astype(dt), dtype=dt)
    mu_per_channel = relative_error_steps(mu_n, np.asarray(s.filtered_reference_power), np.mean(desired**2, axis=0))
    s = s._replace(params=s.params._replace(mu=jnp.asarray(
        stepsize.raw_step(mu_per_channel, n_taps, np.asarray(s.filtered_reference_power)), dt)))
    final, outs = jax.jit(fxlms_multi.run, static_argnames="variant")(s.state, s.inputs, s.params, variant=variant)
    res = fxlms_multi.MultiResult.from_run(s, final, outs)
    jax.block_until_ready(res.error)
    timing["control_s"] = time.time() - t
    m = res.metrics(fs=fs, window=window)
    first = fxlms_multi.channel_metrics(np.asarray(res.error)[:window], np.asarray(res.desired_delayed)[:window],
                                        names, fs=fs, window=window)
    out = {
        "settings": {"fs": fs, "road": {"iso8608_class": road_class, "speed_m_s": speed_m_s, "duration_s": duration_s,
                                        "seed": seed, "left_right_coherence": 0.0},
                     "plant": "full_car (zoh), DAC delay 1 sample", "models": f"true paths, {model_taps} taps",
                     "n_taps": n_taps, "delay": delay, "reference": "unsprung", "error_channels": "all",
                     "variant": variant, "mu_normalized_max": mu_n,
                     "mu_normalized": dict(zip(names, (float(v) for v in np.asarray(res.mu_normalized)))), "init": f"wiener (models, first {warm_start_s} s)",
                     "window_s": window_s, "dtype": dtype},
        "channels": list(names),
        "metrics": m,
        "first_window_rms_error_pct": {c: first[f"rms_error_pct_{c}"] for c in names},
        "floor_rms_error_pct": {c: float(v) for c, v in zip(names, fl.rms_error_pct)},
        "ratio_to_floor": {c: m[f"rms_error_pct_{c}"] / float(v) for c, v in zip(names, fl.rms_error_pct)},
        "timing_s": {**timing, "total_s": time.time() - t0},
    }
    pct = np.array([m[f"rms_error_pct_{c}"] for c in names])
    ratio = np.array(list(out["ratio_to_floor"].values()))
    if export_dir is not None:
        from qcar_jax.spec.rig_settings import full_car_best

        p_f = np.asarray(s.filtered_reference_power, float)
        full_car_best(export_dir, models=models, n_taps=n_taps, delay=delay, mu_normalized=mu_per_channel, fs=fs,
                      variant=variant, reference="unsprung", error_channels="all", weights=np.asarray(res.weights, float),
                      tuned_at={"filtered_reference_power": dict(zip(names, p_f.tolist())),
                                "desired_power": dict(zip(names, np.mean(desired**2, axis=0).tolist()))},
                      metrics={k: v for k, v in m.items() if k.startswith("rms_error_pct")},
                      provenance={"sweep": "qcar study four-post-control", "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
        out["export"] = os.path.abspath(export_dir)
    out["acceptance"] = {"all_le_2_pct": bool(np.all(pct <= 2.0)), "all_within_1p5x_floor": bool(np.all(ratio <= 1.5)),
                         "max_rms_error_pct": float(np.max(pct)), "max_ratio_to_floor": float(np.max(ratio))}
    return out


def _positive(kind):
    def parse(text):
        v = kind(text)
        if not v > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
        return v
    return parse


def main(argv=None, prog: str = "qcar study four-post-control") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output directory (results.json)")
    p.add_argument("--road-class", default="C", choices=list("ABCDEFGH"))
    p.add_argument("--speed-m-s", type=_positive(float), default=20.0)
    p.add_argument("--duration-s", type=_positive(float), default=600.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-taps", type=_positive(int), default=400)
    p.add_argument("--delay", type=int, default=100)
    p.add_argument("--model-taps", type=_positive(int), default=1000)
    p.add_argument("--variant", default="modified", choices=["fxlms", "modified", "prewhitened"])
    p.add_argument("--mu-n", type=_positive(float), default=0.003)
    p.add_argument("--warm-start-s", type=_positive(float), default=60.0)
    p.add_argument("--window-s", type=_positive(float), default=10.0)
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    p.add_argument("--export", metavar="DIR", help="also write best.yaml + best_models.npz + best_controller.npz for qcar rig "
                   "(the multi-channel rig runner; variants fxlms | modified)")
    a = p.parse_args(argv)
    if a.export is not None and a.variant not in ("fxlms", "modified"):
        print(f"error: --export: the multi-channel rig runner runs fxlms | modified, not --variant {a.variant}", file=sys.stderr)
        return 2
    if not 0 <= a.delay < a.n_taps:
        print(f"error: --delay must be in [0, --n-taps), got {a.delay}", file=sys.stderr)
        return 2
    try:
        res = measure(road_class=a.road_class, speed_m_s=a.speed_m_s, duration_s=a.duration_s, seed=a.seed,
                      n_taps=a.n_taps, delay=a.delay, model_taps=a.model_taps, variant=a.variant, mu_n=a.mu_n,
                      warm_start_s=a.warm_start_s, window_s=a.window_s, dtype=a.dtype, export_dir=a.export)
    except KeyboardInterrupt:
        return 130
    res["command"] = "qcar study four-post-control " + " ".join(sys.argv[1:] if argv is None else argv)
    os.makedirs(a.out, exist_ok=True)
    path = os.path.join(a.out, "results.json")
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(res, f, indent=1)
    os.replace(tmp, path)
    acc = res["acceptance"]
    print(f"{path}: max RMS error {acc['max_rms_error_pct']:.2f} %, max ratio to the floor {acc['max_ratio_to_floor']:.2f}")
    return 0

