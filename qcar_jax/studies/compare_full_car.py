"""``qcar compare`` on the four-post full car (``plant: {preset: full_car}``; issue #19 item 5).

Multi-channel TWR (:mod:`qcar_jax.twr_multi`) and multi-channel FxLMS (:mod:`qcar_jax.fxlms_multi`)
side by side, with the quarter car's rig-time accounting (:mod:`qcar_jax.studies.compare`):

* one identification record (:func:`identification_record`): shaped noise on the four pans
  (simultaneous, mutually uncorrelated — or sequential), the rig's 8 responses plus sensor noise;
  TWR estimates the 8 × 4 FRF matrix from it (H1), FxLMS identifies its 32 FIR paths from it
  (multi-input LMS) and then holds them on ``validation_s`` of fresh excitation (charged);
* TWR: identification + n × (playback + overhead), one point per playback (the error of that
  playback over the whole record);
* FxLMS: identification + validation + adaptation, the desired record looped ``passes`` times,
  one point per pass and per ``window_s`` window;
* per channel (:data:`qcar_jax.plant.FULL_CAR_OUTPUTS`) RMS error % = 100 · RMS(e_o) / RMS(d_o);
  FxLMS' error is against its delayed desired d(k − Δ), TWR's against d(k) (off-line, non-causal);
* FxLMS' limiting term: the multi-channel Wiener floor of its N, Δ, references and error channels
  on the true plant over the record (:func:`qcar_jax.common.wiener_multi.floor`), and the models'
  validation error per channel and per path.

The rig is the ``full_car`` preset discretised by ``plant.method`` (no input delay, as the quarter
car's compare); the desired responses are the zoh model's response to the case's ISO 8608 road
(:func:`road_desired`: its pan velocities faded in and out, so the looped record has no jump). Float precision: JAX's default (float32 under
``qcar compare``; float64 where ``jax_enable_x64`` is set, as in the tests).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from qcar_jax.common.plant_numpy import FULL_CAR_OUTPUTS
from qcar_jax.spec.compare import FullCarCase, FullCarFxlmsVariant, FullCarTwrVariant, QuickSizes

__all__ = ["STREAM_VALIDATION", "block_pct", "figure_row", "fxlms_variant", "identification_record", "identify_models",
           "markdown_case", "quick_case", "rig", "run_case", "twr_variant", "twr_weights"]

STREAM_VALIDATION = 1  # the validation record: fold_in(PRNGKey(identification.seed), 1), as the quarter car's
GROUPS = (("sprung", slice(0, 4)), ("unsprung", slice(4, 8)))


def rig(method: str, fs: float):
    """``(params, mats, dss)``: the ``full_car`` preset, its discrete matrices (numpy, float64) and the
    :class:`qcar_jax.plant.StateSpace` of them (the rig in every loop)."""
    import jax.numpy as jnp

    from qcar_jax import plant
    from qcar_jax.common import plant_numpy

    params = plant.FullCarParams.full_car()
    mats = plant_numpy.discretize(plant_numpy.full_car_ss(params.as_dict()), fs, method)
    dtype = jnp.result_type(float)
    return params, mats, plant.StateSpace(*(jnp.asarray(m, dtype) for m in mats), 1.0 / fs)


def identification_record(idc, dss, fs: float, n: int, key):
    """``(u (n, 4), y (n, 8))``: the shared record from ``key`` — ``key`` split as
    :func:`qcar_jax.twr_multi.identify_frf` splits it (the excitation, the sensor noise), so a
    simultaneous record is exactly identify_frf's."""
    import jax
    import jax.numpy as jnp

    from qcar_jax import lms_multi, plant, signals

    k_u, k_n = jax.random.split(key)
    dtype = jnp.result_type(dss.A.dtype, jnp.float32)
    sos = signals.cascade_sos(idc.excitation.filter_dicts(), fs)
    u = lms_multi.excitation(k_u, n, dss.B.shape[1], sos, idc.excitation.rms, mode=idc.mode, gap_samples=idc.gap_samples(fs),
                             dtype=dtype)
    y = plant.simulate(dss, u)
    y = y + jnp.asarray(idc.noise_rms, dtype) * jax.random.normal(k_n, y.shape, dtype=dtype)
    return np.asarray(u), np.asarray(y)


def validation_record(idc, dss, fs: float, key):
    """``(u_v, y_v)``: ``validation_s`` of fresh simultaneous excitation (same shaping, noise) — the
    start of a fresh record as long as the identification's (one compiled shape for both)."""
    import jax

    vid = dataclasses.replace(idc, mode="simultaneous", gap_s=0.0)
    n_v = max(8, round(idc.validation_s * fs))
    u, y = identification_record(vid, dss, fs, max(n_v, round(idc.duration_s * fs)), jax.random.fold_in(key, STREAM_VALIDATION))
    return u[:n_v], y[:n_v]


def twr_weights(v: FullCarTwrVariant, desired) -> np.ndarray:
    """The inverse's output weights ``(8,)``: ``relative`` = 1 / mean square of each desired channel
    (largest 1; :func:`qcar_jax.studies.four_post.relative_weights`), ``equal`` = ones, or as given."""
    from qcar_jax.studies.four_post import relative_weights

    if v.weights == "relative":
        return relative_weights(desired)
    if v.weights == "equal":
        return np.ones(len(FULL_CAR_OUTPUTS))
    given = dict(v.weights)
    return np.array([given.get(c, 0.0) for c in FULL_CAR_OUTPUTS])


def twr_variant(v: FullCarTwrVariant, dss, desired, u_id, y_id, fs: float, t_id_s: float) -> dict:
    """One TWR variant on the record: H1, the weighted regularised pseudo-inverse, ``n_iter`` playbacks
    (:func:`qcar_jax.twr_multi.iterate`); rig time after playback k = ``t_id_s`` + k · (record + overhead)."""
    import jax.numpy as jnp

    from qcar_jax import twr_multi

    est = twr_multi.h1_estimate(u_id, y_id, fs, v.nperseg, v.noverlap, v.window if isinstance(v.window, str) else np.asarray(v.window))
    gain = twr_multi.inverse_gain(est.frf, est.freqs_hz, weights=twr_weights(v, desired), band_hz=v.band_hz,
                                  regularization=v.regularization, rcond=v.rcond, taper_hz=v.taper_hz,
                                  coherence=est.coherence if v.min_coherence > 0 else None, min_coherence=v.min_coherence)
    kernel = twr_multi.inverse_kernel(gain, v.nperseg)
    res = twr_multi.iterate(dss, jnp.asarray(desired), kernel, alpha=v.alpha, n_iter=v.n_iter, initial_gain=v.initial_gain,
                            drive_limit=v.drive_limit_or_inf)
    f = np.asarray(est.freqs_hz)
    inb = (f >= v.band_hz[0]) & (f <= v.band_hz[1])
    n = desired.shape[0]
    pct = np.asarray(res.rms_error_pct, float)
    return {"label": v.label, "settings": v, "rms_error_pct": pct, "db_reduction": -20.0 * np.log10(pct / 100.0),
            "drive_rms": np.asarray(res.drive_rms, float),
            "rig_time_s": t_id_s + np.arange(1, v.n_iter + 1) * (n / fs + v.overhead_s_per_iteration),
            "diverged": bool(res.diverged) or not np.all(np.isfinite(pct)),
            "coherence_band_mean": np.asarray(est.coherence)[inb].mean(axis=0)}


def identify_models(fid, u_id, y_id):
    """The 32 FIR paths ``(8, 4, L)`` by multi-input LMS on the record (:func:`qcar_jax.lms_multi.identify`):
    raw steps μ_oi = μ_n / (L · P_i), P_i pan i's mean square while it plays."""
    import jax.numpy as jnp

    from qcar_jax import lms_multi

    u = np.asarray(u_id)
    p = np.array([np.mean(u[u[:, i] != 0, i] ** 2) for i in range(u.shape[1])])
    mu = lms_multi.raw_steps(jnp.full((y_id.shape[1],), fid.mu_normalized), fid.n_taps, jnp.asarray(p))
    res = lms_multi.identify(jnp.asarray(u_id), jnp.asarray(y_id), mu, fid.n_taps, normalized=fid.normalized, leakage=fid.leakage)
    return np.asarray(res.weights, float)


def mu_normalized_of(v: FullCarFxlmsVariant, filtered_power, desired, error_index) -> np.ndarray:
    """μ_n per error channel: as given (``equal``), or ``relative`` —
    :func:`qcar_jax.studies.four_post_control.relative_error_steps` (the largest is ``mu_normalized``)."""
    from qcar_jax.studies.four_post_control import relative_error_steps

    mu_n = np.asarray(v.mu_per_channel(FULL_CAR_OUTPUTS, error_index), float)
    if v.mu_weighting == "relative":
        p_bar = np.mean(np.asarray(desired, float) ** 2, axis=0)[list(error_index)]
        return relative_error_steps(float(v.mu_normalized), filtered_power, p_bar)
    return mu_n


def block_pct(error, ref, block: int) -> np.ndarray:
    """RMS error % ``(n_blocks, n_out)`` of consecutive ``block``-sample blocks: 100 · RMS(e) / RMS(ref) per block."""
    e, d = np.asarray(error, float), np.asarray(ref, float)
    nb = e.shape[0] // block
    if nb == 0:
        return np.zeros((0, e.shape[1]))
    e = e[: nb * block].reshape(nb, block, -1)
    d = d[: nb * block].reshape(nb, block, -1)
    with np.errstate(invalid="ignore", over="ignore"):
        return 100.0 * np.sqrt(np.mean(e**2, axis=1) / np.mean(d**2, axis=1))


def fxlms_variant(v: FullCarFxlmsVariant, dss, models, desired, passes: int, fs: float, t0_s: float, window_s: float) -> dict:
    """One FxLMS variant: W₀ (zeros, or the Wiener controller on the models), :func:`qcar_jax.fxlms_multi.setup`,
    the per-channel raw steps from μ_n (:func:`mu_normalized_of`), then :func:`qcar_jax.fxlms_multi.run`
    over ``passes`` loops of the record; rig time from ``t0_s`` (identification + validation)."""
    import jax.numpy as jnp

    from qcar_jax import fxlms_multi
    from qcar_jax.common import channels, wiener_multi
    from qcar_jax.spec import stepsize

    names = FULL_CAR_OUTPUTS
    ref = v.reference if isinstance(v.reference, str) else list(v.reference)
    err_sel = v.error_channels if isinstance(v.error_channels, str) else list(v.error_channels)
    err = channels.select(err_sel, names, "error_channels")
    dtype = dss.A.dtype
    w0 = None
    if v.init == "wiener":
        w0 = wiener_multi.warm_start(models, desired, v.n_taps, v.delay, reference=ref, error_channels=err_sel)
    loop = np.tile(np.asarray(desired, float), (passes, 1))
    s = fxlms_multi.setup(jnp.asarray(loop, dtype), dss, jnp.asarray(models, dtype), v.n_taps, v.delay, mu_normalized=1.0,
                          reference=ref, error_channels=err_sel, leakage=v.leakage, drive_limit=v.drive_limit, dac_delay=v.dac_delay,
                          variant=v.variant, w0=None if w0 is None else jnp.asarray(w0, dtype), dtype=dtype)
    p_f = np.asarray(s.filtered_reference_power, float)
    mu_n = mu_normalized_of(v, p_f, desired, err)
    s = s._replace(params=s.params._replace(mu=jnp.asarray(stepsize.raw_step(mu_n, v.n_taps, p_f), dtype)))
    final, outs = _jitted_run()(s.state, s.inputs, s.params, variant=v.variant)
    e = np.asarray(outs.error, float)
    dd = np.asarray(s.inputs.desired_delayed, float)
    n = desired.shape[0]
    win = max(1, round(window_s * fs))
    w_pct = block_pct(e, dd, win)
    p_pct = block_pct(e, dd, n)
    last = fxlms_multi.channel_metrics(e[-n:], dd[-n:], names, fs=fs, window=None)
    return {"label": v.label, "settings": v, "mu_normalized": mu_n, "mu": np.asarray(s.params.mu, float), "filtered_reference_power": p_f,
            "error_channels": [names[i] for i in err], "final_weights": np.asarray(final.weights),
            "window_rig_time_s": t0_s + np.arange(1, w_pct.shape[0] + 1) * win / fs, "window_rms_error_pct": w_pct,
            "pass_rig_time_s": t0_s + np.arange(1, passes + 1) * n / fs, "pass_rms_error_pct": p_pct,
            "pass_db_reduction": -20.0 * np.log10(p_pct / 100.0),
            "diverged_channels": [c for c in names if last[f"diverged_{c}"]],
            "diverged": bool(last["diverged_any"]) or not np.all(np.isfinite(e))}


def road_desired(c: FullCarCase, params, fs: float) -> np.ndarray:
    """The desired responses ``(n, 8)`` [G]: the zoh model (no delay) driven by the road's pan velocities
    (:func:`qcar_jax.sweep.signals_np.road_velocity`) faded over ``c.fade_s`` at both ends
    (:func:`qcar_jax.studies.desired.fade_ends`); ``fade_s = 0`` is :func:`~qcar_jax.sweep.signals_np.road_response`."""
    from qcar_jax.common import plant_numpy
    from qcar_jax.studies.desired import fade_ends
    from qcar_jax.sweep import signals_np

    u = fade_ends(np.array(signals_np.road_velocity(c.desired, fs, params), float), round(c.fade_s * fs))
    return plant_numpy.simulate(plant_numpy.discretize(plant_numpy.full_car_ss(params.as_dict()), fs, "zoh"), u)


@functools.lru_cache(maxsize=1)
def _jitted_run():
    """:func:`qcar_jax.fxlms_multi.run` jitted once per process (compiled once per variant and shape)."""
    import jax

    from qcar_jax import fxlms_multi

    return jax.jit(fxlms_multi.run, static_argnames="variant")


def run_case(c: FullCarCase, fs: float, method: str, window_s: float, log=print) -> dict:
    """One full-car case (see the module docstring): the result dict :func:`markdown_case` reads."""
    import time

    import jax

    from qcar_jax.common import validation, wiener_multi
    from qcar_jax.studies.four_post import path_contributions

    t0 = time.time()
    params, mats, dss = rig(method, fs)
    desired = road_desired(c, params, fs)
    idc = c.identification
    n_id = round(idc.duration_s * fs)
    key = jax.random.PRNGKey(idc.seed)
    u_id, y_id = identification_record(idc, dss, fs, n_id, key)
    u_v, y_v = validation_record(idc, dss, fs, key)
    t_id = n_id / fs
    log(f"[{c.name}] full car: desired {desired.shape[0] / fs:g} s, identification {t_id:g} s ({idc.mode})")
    tw = [twr_variant(v, dss, desired, u_id, y_id, fs, t_id) for v in c.twr]
    log(f"[{c.name}] TWR done ({time.time() - t0:.1f} s)")
    models = identify_models(c.fxlms.id, u_id, y_id)
    y_v_clean = path_contributions(dss, u_v)  # each pan's contribution alone (noise-free), for the per-path error
    fx = {"models_validation_rms_error_pct": validation.mimo_validation_rms_error_pct(models, u_v, y_v),
          "models_path_validation_rms_error_pct": validation.path_validation_rms_error_pct(models, u_v, y_v_clean),
          "variants": []}
    log(f"[{c.name}] LMS models done ({time.time() - t0:.1f} s)")
    t0_fx = t_id + u_v.shape[0] / fs
    floors = {}
    for v in c.fxlms.variants:
        out = fxlms_variant(v, dss, models, desired, c.fxlms.passes, fs, t0_fx, window_s)
        key_f = (v.n_taps, v.delay, str(v.reference), str(v.error_channels), v.dac_delay)
        if key_f not in floors:
            ref = v.reference if isinstance(v.reference, str) else list(v.reference)
            err = v.error_channels if isinstance(v.error_channels, str) else list(v.error_channels)
            floors[key_f] = wiener_multi.floor(desired, v.n_taps, v.delay, plant=mats, dac_delay=v.dac_delay, reference=ref,
                                               error_channels=err).rms_error_pct
        out["wiener_floor_pct"] = np.asarray(floors[key_f], float)
        fx["variants"].append(out)
        log(f"[{c.name}] {v.label} done ({time.time() - t0:.1f} s)")
    co = {"kind": "full_car", "name": c.name, "title": c.title, "channels": list(FULL_CAR_OUTPUTS), "road": c.desired.to_dict(), "fade_s": c.fade_s,
          "record_s": desired.shape[0] / fs, "id_s": t_id, "validation_s": u_v.shape[0] / fs, "id_mode": idc.mode,
          "desired_rms": np.sqrt(np.mean(desired**2, axis=0)), "twr": tw, "fxlms": fx, "compute_s": time.time() - t0,
          "scenario": "full car, same recording"}
    co["summary"] = summarise(co)
    return co


def _worst(pct) -> float:
    p = np.asarray(pct, float)
    return float(np.max(p)) if p.size and np.all(np.isfinite(p)) else float("inf")


def summarise(co: dict) -> dict:
    """Best TWR / FxLMS (lowest final worst-channel error) and the like-for-like table: playback n of
    TWR against pass n of FxLMS (per channel), and the worst channel at the shorter run's end."""
    tw, fx = co["twr"], co["fxlms"]["variants"]
    bt = min(range(len(tw)), key=lambda i: _worst(tw[i]["rms_error_pct"][-1]))
    bf = min(range(len(fx)), key=lambda i: _worst(fx[i]["pass_rms_error_pct"][-1]))
    t, f = tw[bt], fx[bf]
    m = min(len(t["rig_time_s"]), len(f["pass_rig_time_s"]))
    per_pass = [{"n": k + 1, "twr_rig_time_s": float(t["rig_time_s"][k]), "fxlms_rig_time_s": float(f["pass_rig_time_s"][k]),
                 "twr_pct": [float(x) for x in t["rms_error_pct"][k]], "fxlms_pct": [float(x) for x in f["pass_rms_error_pct"][k]]}
                for k in range(m)]
    return {"best_twr": t["label"], "best_fxlms": f["label"], "per_pass": per_pass,
            "twr_final_pct": t["rms_error_pct"][-1], "fxlms_final_pct": f["pass_rms_error_pct"][-1]}


def quick_case(c: FullCarCase, q: QuickSizes) -> FullCarCase:
    """``--quick``: a short road, a short record, few passes / playbacks, a short FFT."""
    road = dataclasses.replace(c.desired, duration_s=min(c.desired.duration_s, q.desired_duration_s))
    fade_s = min(c.fade_s, 0.1 * road.duration_s)
    idc = dataclasses.replace(c.identification, duration_s=min(c.identification.duration_s, q.id_duration_s),
                              validation_s=min(c.identification.validation_s, q.id_duration_s))
    twr = []
    for v in c.twr:
        nperseg = min(v.nperseg, q.nperseg)
        noverlap = v.noverlap if nperseg == v.nperseg else nperseg // 2
        twr.append(dataclasses.replace(v, n_iter=min(v.n_iter, q.n_iter), nperseg=nperseg, noverlap=noverlap))
    fx = dataclasses.replace(c.fxlms, passes=min(c.fxlms.passes, q.passes),
                             id=dataclasses.replace(c.fxlms.id, n_taps=min(c.fxlms.id.n_taps, 200)))
    return dataclasses.replace(c, desired=road, fade_s=fade_s, identification=idc, twr=tuple(twr), fxlms=fx)


# --------------------------------------------------------------------------- report


def _f(v, spec=".2f") -> str:
    v = float(v)
    return "diverged" if not np.isfinite(v) else format(v, spec)


def _row(cells) -> str:
    return "| " + " | ".join(cells) + " |"


def markdown_case(c: dict) -> list[str]:
    """A full-car case's section of ``compare.md``: the final errors per channel (with the floor), then per
    playback / pass per channel."""
    names = c["channels"]
    fx = c["fxlms"]
    mv = np.asarray(fx["models_validation_rms_error_pct"], float)
    mp = np.asarray(fx["models_path_validation_rms_error_pct"], float)
    coh = np.asarray(c["twr"][0]["coherence_band_mean"], float)
    road = c["road"]
    cls = road.get("iso8608_class") or f"G_d(n0) = {road.get('roughness_m3'):g} m³"
    lines = [f"## {c['title']} (`{c['name']}`)", "",
             (f"Full car (8 channels, 4 pans). Desired: the zoh model's response to an ISO 8608 class-{cls} road at "
              f"{road['speed_m_s']:g} m/s, {c['record_s']:g} s (seed {road.get('seed', 0)}, left/right coherence "
              f"{road.get('left_right_coherence', 0.0):g}; pan velocities faded over {c['fade_s']:g} s at both ends); RMS {_f(min(c['desired_rms']), '.3g')}–{_f(max(c['desired_rms']), '.3g')} G. "
              f"Identification {c['id_s']:g} s ({c['id_mode']}, shared; FxLMS also spends {c['validation_s']:g} s validating its models). "
              f"LMS models held fixed on the validation record: per channel {_f(mv.min(), '.3f')}–{_f(mv.max(), '.3f')} %, "
              f"per path ≤ {_f(mp.max(), '.2f')} % ({int(np.sum(mp <= 1.0))}/{mp.size} paths ≤ 1 %). "
              f"H1 mean multiple coherence in band: {_f(coh.min(), '.4f')}–{_f(coh.max(), '.4f')}."), "",
             ("RMS error % per channel at the end of each method's run (TWR: its last playback, whole record; FxLMS: its last "
              "pass, against d(k − Δ)); *Wiener floor*: the least-squares fixed controller of the variant's N, Δ, references "
              "and error channels on the true plant over the record — what no FxLMS of that size goes below."), "",
             _row(["method", "rig time [s]", *names, "worst", "diverged"]), "|---|---:|" + "---:|" * len(names) + "---:|---|"]
    for v in c["twr"]:
        p = v["rms_error_pct"][-1]
        lines.append(_row([v["label"], f"{v['rig_time_s'][-1]:g}", *(_f(x) for x in p), _f(_worst(p)), "yes" if v["diverged"] else "no"]))
    for v in fx["variants"]:
        p = v["pass_rms_error_pct"][-1]
        div = ", ".join(v["diverged_channels"]) if v["diverged_channels"] else ("yes" if v["diverged"] else "no")
        lines.append(_row([v["label"], f"{v['pass_rig_time_s'][-1]:g}", *(_f(x) for x in p), _f(_worst(p)), div]))
        fl = v["wiener_floor_pct"]
        s = v["settings"]
        lines.append(_row([f"↳ Wiener floor (N={s.n_taps}, Δ={s.delay})", "—", *(_f(x) for x in fl), _f(_worst(fl)), "—"]))
    lines += ["", f"Best TWR: {c['summary']['best_twr']}; best FxLMS: {c['summary']['best_fxlms']}.", ""]
    for v in c["twr"]:
        lines += [f"{v['label']} — per playback:", "", _row(["playback", "rig time [s]", *names]), "|---:|---:|" + "---:|" * len(names)]
        for k, (t, p) in enumerate(zip(v["rig_time_s"], v["rms_error_pct"], strict=True)):
            lines.append(_row([str(k + 1), f"{t:g}", *(_f(x) for x in p)]))
        lines.append("")
    for v in fx["variants"]:
        lines += [f"{v['label']} — per pass:", "", _row(["pass", "rig time [s]", *names]), "|---:|---:|" + "---:|" * len(names)]
        for k, (t, p) in enumerate(zip(v["pass_rig_time_s"], v["pass_rms_error_pct"], strict=True)):
            lines.append(_row([str(k + 1), f"{t:g}", *(_f(x) for x in p)]))
        lines.append("")
    return lines


def figure_row(axes, c: dict, window_s: float, last_row: bool) -> None:
    """Two panels of a full-car case: the worst sprung and the worst unsprung channel vs rig time
    (FxLMS windows as lines, TWR playbacks as points, each variant's Wiener floor dashed)."""
    nfx = len(c["fxlms"]["variants"])
    for ax, (group, sl) in zip(axes, GROUPS, strict=True):
        for k, v in enumerate(c["fxlms"]["variants"]):
            y = np.max(np.asarray(v["window_rms_error_pct"])[:, sl], axis=1) if len(v["window_rig_time_s"]) else []
            ax.plot(v["window_rig_time_s"], y, "-", color=f"C{k}", lw=1.2, label=v["label"])
            ax.axhline(float(np.max(np.asarray(v["wiener_floor_pct"])[sl])), color=f"C{k}", lw=0.8, ls="--")
        for k, v in enumerate(c["twr"]):
            ax.plot(v["rig_time_s"], np.max(np.asarray(v["rms_error_pct"])[:, sl], axis=1), "o--", color=f"C{k + nfx}", ms=5,
                    label=v["label"])
        ax.axvline(c["id_s"], color="0.5", lw=0.8, ls=":")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        ax.set_title(f"{c['title']} — worst {group} channel (dashed: Wiener floors)", fontsize=10)
        ax.set_ylabel("RMS error [%]")
        if last_row:
            ax.set_xlabel("rig time used [s] (identification + playbacks / adaptation)")
    axes[1].legend(fontsize=7, loc="upper right")
