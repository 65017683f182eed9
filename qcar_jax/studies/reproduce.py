"""What ``qcar reproduce`` does (its arguments: :mod:`qcar_jax.cli.reproduce`): rerun the
thesis' simulation study (§5.2 identification, §5.3 control).

Study (thesis settings unless noted):

1. Plant: Table 2 read physically, Tustin at 1 kHz (§5.1.3).
2. Identification (§5.2): 4th-order 60 Hz Butterworth noise (road velocity, RMS 0.05 m/s —
   the thesis does not state its amplitude), 150 taps, the same μ on both paths (so the same
   μ_n: both paths see the same input power). μ_n is chosen from a log grid (all grid points
   run at once under ``vmap``) by the **rule**: the grid point whose convergence times best
   match the thesis' (≈30 s sprung, ≈50 s unsprung) in least squares on log time.
3. Control (§5.3): desired = 4-pole 50 Hz noise through the *continuous* plant (exact ZOH
   sampling of it, i.e. ``lsim``), scaled to 3 mG RMS unsprung (Fig 5-16); the controller's
   plant is the Tustin model, its models the identified 150-tap FIRs; 350 taps, Δ = 115,
   raw μ_sprung = 2·μ_unsprung, 600 s. μ_n,unsprung is chosen from a grid by the **rule**:
   the smallest final RMS error (sum over both paths) — "the usual tuning parameters were
   adjusted to improve the convergence and results" (§5.3.3). The modified and prewhitened
   FxLMS variants are run the same way for comparison.
4. Floors and evidence: Wiener bounds (same taps, same delay, same data, final window),
   impulse-response energy beyond the ID filter length, the inverse band of controller ∗
   plant (Fig 5-23).

Outputs (each written atomically): ``DIR/results.json`` (stable keys, see
:func:`run_study`), ``DIR/report.md`` and PNG figures ``DIR/fig_5_06_….png`` …
``DIR/fig_5_23_….png`` (:func:`write_outputs`). The study runs in float64 (as the thesis'
MATLAB did): JAX's x64 mode must be on (``qcar reproduce`` turns it on; :func:`run_study` refuses
without it).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time

from qcar_jax.studies import thesis

PATHS = ("sprung", "unsprung")
# the thesis' simulation results and settings (qcar_jax.studies.thesis), as results.json["thesis"]
THESIS = {
    "id": {
        p: {"rms_error_pct": float(thesis.ID_SIM["rms_error_pct"][p]), "db_reduction": float(thesis.ID_SIM["db_reduction"][p]),
            "convergence_time_s": thesis.ID_CONVERGENCE_S[p]}
        for p in PATHS
    },
    "control": {
        **{p: {"rms_error_pct": float(thesis.CONTROL_SIM["rms_error_pct"][p]),
               "db_reduction": float(thesis.CONTROL_SIM["db_reduction"][p]), "convergence_time_s": None}
           for p in PATHS},
        "inverse_band_hz": list(thesis.INVERSE_BAND_HZ),
    },
    "resonances_hz": dict(thesis.RESONANCES_HZ),
    "settings": thesis.SIMULATION_SETTINGS,
    "notes": thesis.TABLES_NOTES,
}


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """Everything the study depends on (recorded in ``results.json["settings"]``)."""

    fs: float = 1000.0
    seed: int = 0
    id_duration_s: float = 300.0
    id_filters: tuple = ({"order": 4, "cutoff_hz": 60.0},)
    id_rms: float = 0.05  # m/s road velocity
    id_taps: int = 150
    id_validation_s: float = 10.0  # the final models held fixed on fresh excitation (qcar_jax.common.validation)
    id_mu_grid: tuple = (0.001, 0.002, 0.003, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5)
    control_duration_s: float = 600.0
    desired_filters: tuple = ({"order": 4, "cutoff_hz": 50.0},)
    desired_unsprung_rms_g: float = 0.003
    control_taps: int = 350
    delay: int = 115
    raw_mu_ratio_sprung_to_unsprung: float = 2.0
    control_mu_grid: tuple = (0.03, 0.06, 0.1, 0.15, 0.2)
    modified_mu_grid: tuple = (0.1, 0.3, 0.6, 1.0, 1.5)
    prewhitened_mu_grid: tuple = (0.03, 0.1, 0.2, 0.3)
    window: int = 10000  # samples of the converged section (§6.3.3)
    figures: bool = True

    @classmethod
    def quick(cls) -> "StudyConfig":
        """A shortened study for CI (< 60 s on 2 cores): 30 s ID, 60 s control, small grids."""
        return cls(
            id_duration_s=30.0,
            id_mu_grid=(0.02, 0.1, 0.5),
            control_duration_s=60.0,
            control_mu_grid=(0.06, 0.15),
            modified_mu_grid=(0.3, 1.0),
            prewhitened_mu_grid=(0.1,),
        )

    def validate(self) -> None:
        for name in (
            "fs",
            "id_duration_s",
            "id_rms",
            "control_duration_s",
            "desired_unsprung_rms_g",
            "raw_mu_ratio_sprung_to_unsprung",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        for name in ("id_taps", "control_taps", "window"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if not isinstance(self.delay, int) or self.delay < 0:
            raise ValueError(f"delay must be an integer >= 0, got {self.delay!r}")
        for name in ("id_mu_grid", "control_mu_grid", "modified_mu_grid", "prewhitened_mu_grid"):
            g = getattr(self, name)
            if len(g) < 1 or not all(v > 0 for v in g):
                raise ValueError(
                    f"{name} must be a non-empty list of positive normalised steps, got {g!r}"
                )
        n_id = int(round(self.id_duration_s * self.fs))
        n_c = int(round(self.control_duration_s * self.fs))
        if min(n_id, n_c) < max(self.window, int(3 * self.fs)):
            raise ValueError(
                f"id_duration_s and control_duration_s must cover the window ({self.window} samples) and 3 s"
            )


# --------------------------------------------------------------------------- the study
def _f(x):
    """JSON-safe float (None for NaN/inf)."""
    x = float(x)
    return x if math.isfinite(x) else None


def _per_path(rms, db, conv):
    return {
        p: {
            "rms_error_pct": _f(rms[i]),
            "db_reduction": _f(db[i]),
            "convergence_time_s": None if conv is None else _f(conv[i]),
        }
        for i, p in enumerate(PATHS)
    }


def _log_match(times, targets):
    t = [max(float(v), 0.1) for v in times]
    return sum(math.log(a / b) ** 2 for a, b in zip(t, targets))


def run_study(cfg: StudyConfig, progress=None):
    """Run the study; returns ``(results, arrays)``.

    ``results`` (JSON-ready) has the stable keys ``id``, ``control``, ``resonances_hz``,
    ``wiener``, ``thesis``, ``settings`` plus ``variants``, ``evidence``, ``runtime_s``;
    ``arrays`` holds the time series and filters the figures need.

    The steps (float64): the plant models (:func:`_plant_models`), identification on the μ_n
    grid and the rule's pick (:func:`_identification`) with its evidence (Wiener floor,
    impulse-response tail, validation: :func:`_identification_evidence`), the desired
    response (:func:`_desired_response`), FxLMS per variant on its grid
    (:func:`_control_variant`), the Wiener controller (:func:`_wiener_controller`); then the
    results (:func:`_results`).
    """
    import jax

    cfg.validate()
    if not jax.config.jax_enable_x64:  # a process-wide flag: the command's to set
        raise ValueError("reproduce needs float64 (jax_enable_x64): call jax.config.update('jax_enable_x64', True) "
                         "before any array, or run `qcar reproduce`")
    say = progress or (lambda msg: None)
    t_start = time.perf_counter()
    timings = {}
    models = _plant_models(cfg.fs)
    k_id, k_des = jax.random.split(jax.random.PRNGKey(cfg.seed))

    t0 = time.perf_counter()
    ident = _identification(cfg, models["dss"], k_id)
    ident.update(_identification_evidence(cfg, models["dss"], k_id, ident))
    timings["identification_s"] = time.perf_counter() - t0
    id_val, id_rms = ident["validation_rms_error_pct"], ident["rms"]
    say(
        f"identification: mu_n = {ident['mu_n']:g}, validation error {id_val[0]:.2f} / {id_val[1]:.2f} % "
        f"(running {id_rms[0]:.2f} / {id_rms[1]:.2f} %) "
        f"({timings['identification_s']:.1f} s)"
    )

    t0 = time.perf_counter()
    desired = _desired_response(cfg, models["zss"], k_des)
    p_f = _filtered_reference_power(desired, ident["models"])
    runs = {}
    for variant, gvals in (
        ("fxlms", cfg.control_mu_grid),
        ("modified", cfg.modified_mu_grid),
        ("prewhitened", cfg.prewhitened_mu_grid),
    ):
        runs[variant] = _control_variant(cfg, variant, gvals, desired, models["dss"], ident["models"], p_f)
        r = runs[variant]
        say(
            f"control ({variant}): mu_n,unsprung = {gvals[r['g']]:g}, RMS error {r['rms'][0]:.2f} / "
            f"{r['rms'][1]:.2f} % ({r['runtime_s']:.1f} s)"
        )
    timings["control_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    wc, wq = _wiener_controller(cfg, desired, models["dss"], runs["fxlms"]["best"].mu)
    timings["wiener_s"] = time.perf_counter() - t0

    results = _results(cfg, models, ident, desired, p_f, runs, wc, wq)
    results["runtime_s"] = {
        **{k: round(v, 2) for k, v in timings.items()},
        "total_s": round(time.perf_counter() - t_start, 2),
    }
    arrays = dict(
        fs=cfg.fs,
        x=ident["x"],
        y=ident["y"],
        e_id=ident["error"],
        models=ident["models"],
        h_true=ident["h_true"],
        css=models["css"],
        dss=models["dss"],
        desired=desired,
        runs=runs,
        wiener_control=wc,
        wiener_iq=wq,
        id_conv=ident["conv_grid"],
    )
    return results, arrays


def _plant_models(fs: float) -> dict:
    """The thesis plant (Table 2 read physically): ``params``, continuous ``css``, ``dss``
    (Tustin: the controller's and identification's plant) and ``zss`` (exact ZOH sampling of
    the continuous model: the desired response's), ``resonances_hz``."""
    import jax

    from qcar_jax import plant

    params = plant.QuarterCarParams.thesis()
    css = plant.continuous_ss(params)
    disc = jax.jit(plant.discretize, static_argnums=(1, 2))  # one compile instead of op by op
    return {
        "params": params,
        "css": css,
        "dss": disc(css, fs, "tustin")._replace(dt=1.0 / fs),
        "zss": disc(css, fs, "zoh")._replace(dt=1.0 / fs),
        "resonances_hz": plant.resonances(css),
    }


def _identification(cfg: StudyConfig, dss, k_id) -> dict:
    """LMS identification of both paths at every grid μ_n at once (``vmap``), then the rule's
    pick: the grid point whose convergence times best match the thesis' (least squares on log
    time). Returns the excitation ``x``, response ``y``, power ``p_x``, the grid's metrics and
    the picked run (``mu_n``, ``models``, ``error``, ``rms``, ``db``, ``frozen``, ``mu``)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from qcar_jax import lms, metrics, plant, signals
    from qcar_jax.spec.stepsize import raw_step

    fs, W, L = cfg.fs, cfg.window, cfg.id_taps
    n_id = int(round(cfg.id_duration_s * fs))
    x = signals.band_limited_noise(k_id, n_id, list(cfg.id_filters), cfg.id_rms, fs, dtype=jnp.float64)
    y = plant.simulate(dss, x)

    @jax.jit
    def id_batch(x, y, mu_n):
        def one(m):
            r = lms.identify_plant(x, y, raw_step(m, L, jnp.mean(x**2)), L)

            def fir(h):
                return jnp.convolve(x, h, precision=jax.lax.Precision.HIGHEST)[: x.shape[0]]

            frozen = y - jax.vmap(fir, out_axes=1)(r.weights)  # the final model, held fixed
            return (
                r,
                metrics.convergence_time_s(r.error, fs, final_window=W),
                metrics.rms_error_pct(r.error, y, W),
                metrics.db_reduction(r.error, y, fs, W),
                metrics.rms_error_pct(frozen, y, W),
            )

        return jax.vmap(one)(mu_n)

    id_all, id_conv, grid_rms, grid_db, grid_frozen = (
        jax.tree_util.tree_map(np.asarray, o) for o in id_batch(x, y, jnp.asarray(cfg.id_mu_grid, jnp.float64))
    )
    targets = [THESIS["id"][p]["convergence_time_s"] for p in PATHS]
    scores = [_log_match(id_conv[g], targets) for g in range(len(cfg.id_mu_grid))]
    g_id = int(np.argmin(scores))
    picked = jax.tree_util.tree_map(lambda a: a[g_id], id_all)
    return {
        "x": np.asarray(x),
        "y": np.asarray(y),
        "p_x": float(jnp.mean(x**2)),
        "g": g_id,
        "mu_n": float(cfg.id_mu_grid[g_id]),
        "mu": picked.mu,
        "models": picked.weights,
        "error": picked.error,
        "conv_grid": id_conv,
        "rms_grid": grid_rms,
        "frozen_grid": grid_frozen,
        "rms": grid_rms[g_id],
        "db": grid_db[g_id],
        "frozen": grid_frozen[g_id],
    }


def _identification_evidence(cfg: StudyConfig, dss, k_id, ident: dict) -> dict:
    """What bounds the identification: the Wiener floor of ``id_taps`` on the same data
    (``wiener``), the true impulse response ``h_true`` and its energy beyond the filter
    (``tail``), the response RMS ``id_rms_g``, and the picked models held fixed on a fresh
    realisation of the same shaping (``validation_rms_error_pct``, ``misalignment_db``)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import scipy.signal

    from qcar_jax import metrics, plant, signals
    from qcar_jax.common import validation

    fs, L = cfg.fs, cfg.id_taps
    y_np = ident["y"]
    num, den = scipy.signal.ss2tf(*(np.asarray(m, float) for m in dss[:4]))
    impulse = np.r_[1.0, np.zeros(19999)]
    h_true = np.stack([scipy.signal.lfilter(num[i], den, impulse) for i in range(2)], axis=1)
    x_v = signals.band_limited_noise(jax.random.fold_in(k_id, 1), int(round(cfg.id_validation_s * fs)),
                                     list(cfg.id_filters), cfg.id_rms, fs, dtype=jnp.float64)
    y_v = np.asarray(plant.simulate(dss, x_v))
    models = np.asarray(ident["models"])
    return {
        "wiener": metrics.wiener_bound(ident["x"], y_np, L, window=cfg.window),
        "id_rms_g": np.sqrt(np.mean(y_np**2, axis=0)),
        "h_true": h_true,
        "tail": np.sum(h_true[L:] ** 2, axis=0) / np.sum(h_true**2, axis=0),
        "validation_rms_error_pct": validation.validation_rms_error_pct(models, np.asarray(x_v), y_v),
        "misalignment_db": validation.misalignment_db(models, h_true.T),
    }


def _desired_response(cfg: StudyConfig, zss, k_des):
    """The desired response ``(n, 2)`` [G] (numpy): ``desired_filters`` noise through the
    continuous plant (exact ZOH sampling, as ``lsim``, §5.3.2), scaled to
    ``desired_unsprung_rms_g`` unsprung (Fig 5-16)."""
    import jax.numpy as jnp
    import numpy as np

    from qcar_jax.studies.desired import noise_through_plant

    n_c = int(round(cfg.control_duration_s * cfg.fs))
    des = noise_through_plant(k_des, n_c, list(cfg.desired_filters), 1.0, cfg.fs, zss, dtype=jnp.float64)
    des = des * (cfg.desired_unsprung_rms_g / jnp.sqrt(jnp.mean(des[:, 1] ** 2)))
    return np.asarray(des)


def _filtered_reference_power(desired, models):
    """``P_f (2,)``: mean square of the reference (desired unsprung) through each model."""
    import numpy as np

    n_c = desired.shape[0]
    return np.array([np.mean(np.convolve(desired[:, 1], models[i])[:n_c] ** 2) for i in range(2)])


def _thesis_step(cfg: StudyConfig, mu_n_unsprung, p_f):
    """The thesis' control step rule: raw μ_sprung = ratio · raw μ_unsprung (``p_f``: the
    filtered-reference powers [sprung, unsprung])."""
    from qcar_jax.spec.stepsize import ScalarRule, StepSize

    rule = ScalarRule(sprung_raw_ratio=cfg.raw_mu_ratio_sprung_to_unsprung)
    return StepSize.of(mu_n_unsprung, rule, n_taps=cfg.control_taps, power=p_f)


def _control_variant(cfg: StudyConfig, variant: str, grid_vals, desired, dss, models, p_f) -> dict:
    """FxLMS ``variant`` at every μ_n,unsprung of ``grid_vals`` at once (raw μ_sprung = ratio ·
    μ_unsprung), then the rule's pick: the smallest sum of final RMS errors among the runs that
    did not diverge. Returns the picked run ``best`` (index ``g``), its metrics, the grid's, the
    μ_n pair, the inverse quality ``iq`` and ``runtime_s``."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from qcar_jax import fxlms, metrics
    from qcar_jax.spec.stepsize import raw_step

    tv = time.perf_counter()
    fs, W, N, delay = cfg.fs, cfg.window, cfg.control_taps, cfg.delay
    ratio = cfg.raw_mu_ratio_sprung_to_unsprung
    mu_u = raw_step(jnp.asarray(grid_vals, jnp.float64), N, p_f[1])
    mus = jnp.stack([ratio * mu_u, mu_u], axis=1)  # the thesis' rule in raw units, for the whole grid at once

    @jax.jit
    def batch(des, models, mus):
        def one(m):
            r = fxlms.control(des, dss, models, N, delay, m, variant=variant)
            d_del = r.error + r.response
            return (
                r,
                metrics.rms_error_pct(r.error, d_del, W),
                metrics.db_reduction(r.error, d_del, fs, W),
                metrics.convergence_time_s(r.error, fs, final_window=W),
                metrics.time_to_reduction_s(r.error, d_del, fs, 10.0),
                metrics.time_to_reduction_s(r.error, d_del, fs, 20.0),
                metrics.diverged(r.error, d_del, W),
            )

        return jax.vmap(one)(mus)

    out, rms, db, conv, t10, t20, div = (
        jax.tree_util.tree_map(np.asarray, o) for o in batch(desired, jnp.asarray(models), mus)
    )
    score = np.where(div.any(axis=1) | ~np.isfinite(rms).all(axis=1), np.inf, rms.sum(axis=1))
    g = int(np.argmin(score))
    best = jax.tree_util.tree_map(lambda a: a[g], out)
    run = dict(
        g=g,
        best=best,
        rms=rms[g],
        db=db[g],
        conv=conv[g],
        t10=t10[g],
        t20=t20[g],
        rms_grid=rms,
        conv_grid=conv,
        div_grid=div,
        grid=list(grid_vals),
        mu_n=_thesis_step(cfg, grid_vals[g], p_f).array(),
    )
    run["iq"] = metrics.inverse_quality(best.weights, dss, delay, fs, path="unsprung")
    run["runtime_s"] = time.perf_counter() - tv
    return run


def _wiener_controller(cfg: StudyConfig, desired, dss, mu_raw):
    """The least-squares controllers (per path and joint, path-weighted by the raw steps
    ``mu_raw``: the FxLMS fixed point) of the same taps and delay, and the joint one's inverse quality."""
    from qcar_jax import metrics

    wc = metrics.wiener_control(desired, dss, cfg.control_taps, cfg.delay, window=cfg.window, path_weights=mu_raw)
    wq = metrics.inverse_quality(wc.joint.weights, dss, cfg.delay, cfg.fs, path="unsprung")
    return wc, wq


# --------------------------------------------------------------------------- results
def _variant_results(r: dict) -> dict:
    """The results block of one control variant's run (:func:`_control_variant`)."""
    blk = _per_path(r["rms"], r["db"], r["conv"])
    for i, p in enumerate(PATHS):
        blk[p]["time_to_10db_s"] = _f(r["t10"][i])
        blk[p]["time_to_20db_s"] = _f(r["t20"][i])
    return {
        **blk,
        "inverse_band_hz": [_f(b) for b in r["iq"].band_hz],
        "mu": {p: _f(r["best"].mu[i]) for i, p in enumerate(PATHS)},
        "mu_normalized": {p: _f(r["mu_n"][i]) for i, p in enumerate(PATHS)},
        "mu_normalized_grid_unsprung": r["grid"],
        "grid_rms_error_pct": {p: [_f(v) for v in r["rms_grid"][:, i]] for i, p in enumerate(PATHS)},
        "grid_diverged": [bool(d) for d in r["div_grid"].any(axis=1)],
        "runtime_s": r["runtime_s"],
    }


def _identification_results(ident: dict) -> dict:
    return {
        **{
            p: {
                "rms_error_pct": _f(ident["rms"][i]),
                "db_reduction": _f(ident["db"][i]),
                "convergence_time_s": _f(ident["conv_grid"][ident["g"], i]),
                "frozen_model_rms_error_pct": _f(ident["frozen"][i]),
                "validation_rms_error_pct": _f(ident["validation_rms_error_pct"][i]),
                "misalignment_db": _f(ident["misalignment_db"][i]),
            }
            for i, p in enumerate(PATHS)
        },
        "mu": _f(ident["mu"][0]),
        "mu_normalized": ident["mu_n"],
    }


def _wiener_results(ident: dict, wc, wq) -> dict:
    return {
        "id": _per_path(ident["wiener"].rms_error_pct, ident["wiener"].db_reduction, None),
        "control": {
            **_per_path(wc.per_path.rms_error_pct, wc.per_path.db_reduction, None),
            "inverse_band_hz": [_f(b) for b in wq.band_hz],
            "joint": {
                p: {"rms_error_pct": _f(wc.joint.rms_error_pct[i]), "db_reduction": _f(wc.joint.db_reduction[i])}
                for i, p in enumerate(PATHS)
            },
        },
    }


def _settings_results(cfg: StudyConfig, models: dict, ident: dict, desired, p_f) -> dict:
    import numpy as np

    return {
        **{k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()},
        "plant": {
            "params": models["params"].as_dict(),
            "control_plant": "tustin",
            "desired_from": "zoh (exact sampling of the continuous model)",
        },
        "id_rule": "mu_n from id_mu_grid minimising sum_i log^2(t_conv,i / t_thesis,i), t_thesis = "
        + ", ".join(f"{THESIS['id'][p]['convergence_time_s']:g} s {p}" for p in PATHS),
        "control_rule": "mu_n,unsprung from the grid minimising the sum of final RMS errors; raw mu_sprung = ratio * mu_unsprung",
        "excitation_power": ident["p_x"],
        "filtered_reference_power": {p: _f(p_f[i]) for i, p in enumerate(PATHS)},
        "desired_rms_g": {p: _f(np.sqrt(np.mean(desired[:, i] ** 2))) for i, p in enumerate(PATHS)},
        "id_response_rms_g": {p: _f(ident["id_rms_g"][i]) for i, p in enumerate(PATHS)},
    }


def _evidence_results(cfg: StudyConfig, ident: dict, p_f, fx: dict) -> dict:
    from qcar_jax.spec.stepsize import normalized_step

    thesis_mu = THESIS["settings"]
    return {
        "impulse_tail_energy_fraction_beyond_id_taps": {p: _f(ident["tail"][i]) for i, p in enumerate(PATHS)},
        "id_grid": {
            "mu_normalized": list(cfg.id_mu_grid),
            "convergence_time_s": {p: [_f(v) for v in ident["conv_grid"][:, i]] for i, p in enumerate(PATHS)},
            "rms_error_pct": {p: [_f(v) for v in ident["rms_grid"][:, i]] for i, p in enumerate(PATHS)},
            "frozen_model_rms_error_pct": {p: [_f(v[i]) for v in ident["frozen_grid"]] for i, p in enumerate(PATHS)},
        },
        "control_mu_normalized_ratio_sprung_to_unsprung": _f(_thesis_step(cfg, 1.0, p_f).sprung),
        "thesis_raw_mu_in_our_units": {  # μ_n = μ · L · P of the thesis' raw steps on our signals
            "id_mu_normalized": _f(normalized_step(thesis_mu["id"]["mu"], cfg.id_taps, ident["p_x"])),
            "control_mu_normalized": {
                p: _f(normalized_step(thesis_mu["control"]["mu"][p], cfg.control_taps, p_f[i])) for i, p in enumerate(PATHS)
            },
        },
        "inverse_max_abs_phase_deg_in_band": _f(fx["iq"].max_abs_phase_deg_in_band),
    }


def _results(cfg: StudyConfig, models: dict, ident: dict, desired, p_f, runs: dict, wc, wq) -> dict:
    """``results.json`` (without ``runtime_s``): see :func:`run_study`."""
    ctrl = _variant_results(runs["fxlms"])
    return {
        "id": _identification_results(ident),
        "control": {k: ctrl[k] for k in ("sprung", "unsprung", "inverse_band_hz", "mu", "mu_normalized")},
        "resonances_hz": {p: _f(models["resonances_hz"][p]) for p in PATHS},
        "wiener": _wiener_results(ident, wc, wq),
        "thesis": THESIS,
        "settings": _settings_results(cfg, models, ident, desired, p_f),
        "variants": {
            "fxlms": ctrl,
            "modified": _variant_results(runs["modified"]),
            "prewhitened": _variant_results(runs["prewhitened"]),
        },
        "evidence": _evidence_results(cfg, ident, p_f, runs["fxlms"]),
    }


# --------------------------------------------------------------------------- figures
def _savefig(fig, path):
    from qcar_jax.common.io import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    import matplotlib.pyplot as plt

    plt.close(fig)


class _Figures:
    """Where the figures go: ``save(fig, name)`` writes ``out_dir/name`` (atomically) and
    keeps the name; ``power_db`` is the thesis' power envelope (2-pole 0.3 Hz) in dB;
    ``stride`` thins a time axis to at most 40 000 points."""

    def __init__(self, out_dir, fs: float):
        import scipy.signal

        self.out_dir, self.fs = out_dir, fs
        self.names: list[str] = []
        self._env_sos = scipy.signal.butter(2, 0.3, fs=fs, output="sos")

    def save(self, fig, name: str) -> None:
        _savefig(fig, os.path.join(self.out_dir, name))
        self.names.append(name)

    def finish(self, fig, ax, name: str, *, legend_fontsize: float, **labels) -> None:
        """Label ``ax`` (``xlabel``, ``ylabel``, ``title``), add its legend, lay out and save."""
        ax.set(**labels)
        ax.legend(fontsize=legend_fontsize)
        fig.tight_layout()
        self.save(fig, name)

    def power_db(self, a):
        import numpy as np
        import scipy.signal

        return 10 * np.log10(np.maximum(scipy.signal.sosfilt(self._env_sos, a**2, axis=0), 1e-30))

    @staticmethod
    def stride(n: int, max_pts: int = 40000) -> int:
        return max(1, n // max_pts)


def make_figures(out_dir, results, arrays) -> list[str]:
    """Write PNGs like Figs 5-6 … 5-11 and 5-17 … 5-23; returns the file names.

    The figures: identification (:func:`_identification_figures`), control
    (:func:`_control_figures`), the variants' error-power reduction
    (:func:`_variants_figure`) and the ID μ_n selection (:func:`_mu_selection_figure`).
    """
    import matplotlib

    matplotlib.use("Agg")

    figs = _Figures(out_dir, arrays["fs"])
    _identification_figures(figs, arrays)
    _control_figures(figs, arrays)
    _variants_figure(figs, results, arrays)
    _mu_selection_figure(figs, results)
    return figs.names


def _signal_and_error_figures(figs: _Figures, t, signal, error, which, labels, title: str, file: str) -> None:
    """One figure per ``(fig_no, path index)`` of ``which``: the signal and its error over
    time (``labels``, ``title`` and ``file`` formatted with the path)."""
    import matplotlib.pyplot as plt

    s = figs.stride(len(t))
    for fig_no, i in which:
        fig, ax = plt.subplots(figsize=(8, 3.5))
        ax.plot(t[::s], signal[::s, i], lw=0.4, label=labels[0].format(path=PATHS[i]))
        ax.plot(t[::s], error[::s, i], lw=0.4, label=labels[1].format(path=PATHS[i]))
        ax.set(
            xlabel="time [s]",
            ylabel="acceleration [G]",
            title=f"Fig {fig_no.replace('_', '-')}: " + title.format(path=PATHS[i]),
        )
        ax.legend(loc="upper right", fontsize=8)
        fig.tight_layout()
        figs.save(fig, f"fig_{fig_no}_{file}_{PATHS[i]}.png")


def _power_figures(figs: _Figures, t, signal, error, which, labels, title: str, file: str) -> None:
    """One figure per ``(fig_no, path index)`` of ``which``: the power envelopes [dB] of the
    signal and of its error (the axis from just under the error's floor to above the signal)."""
    import matplotlib.pyplot as plt
    import numpy as np

    s = figs.stride(len(t))
    p_sig, p_err = figs.power_db(signal), figs.power_db(error)
    for fig_no, i in which:
        fig, ax = plt.subplots(figsize=(8, 3.5))
        ax.plot(t[::s], p_sig[::s, i], label=labels[0].format(path=PATHS[i]))
        ax.plot(t[::s], p_err[::s, i], label=labels[1].format(path=PATHS[i]))
        lo = np.percentile(p_err[len(t) // 4 :, i], 1) - 10
        ax.set_ylim(lo, p_sig[:, i].max() + 5)
        ax.set(
            xlabel="time [s]",
            ylabel="power [dB re 1 G²]",
            title=f"Fig {fig_no.replace('_', '-')}: " + title.format(path=PATHS[i]),
        )
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        figs.save(fig, f"fig_{fig_no}_{file}_{PATHS[i]}.png")


def _identification_figures(figs: _Figures, arrays) -> None:
    """Figs 5-6/5-7 (ID error), 5-8/5-9 (its power), 5-10 (weights vs the impulse response),
    5-11 (frequency responses)."""
    import matplotlib.pyplot as plt
    import numpy as np

    from qcar_jax import metrics, plant

    fs = figs.fs
    y, e = arrays["y"], arrays["e_id"]
    t = np.arange(y.shape[0]) / fs
    _signal_and_error_figures(figs, t, y, e, (("5_06", 0), ("5_07", 1)), ("{path} acceleration", "model error"),
                              "{path} ID error convergence", "id_error")
    _power_figures(figs, t, y, e, (("5_08", 0), ("5_09", 1)), ("{path} accel. power", "error power"),
                   "{path} signal and error power (2-pole 0.3 Hz)", "id_power")
    models, h = arrays["models"], arrays["h_true"]
    L = models.shape[1]
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for i, c in ((1, "C1"), (0, "C0")):
        ax.plot(models[i], c + "o", ms=2.5, label=f"{PATHS[i]} FIR weights")
        ax.plot(
            h[: int(1.5 * L), i],
            c + "-",
            lw=0.8,
            label=f"{PATHS[i]} discretised SS impulse response",
        )
    ax.axvline(L - 0.5, color="k", lw=0.6, ls=":")
    figs.finish(fig, ax, "fig_5_10_id_weights.png", legend_fontsize=7, xlabel="sample", ylabel="G per (m/s)",
                title="Fig 5-10: impulse response vs converged ID weights")
    f = np.geomspace(0.3, 450, 800)
    hs = np.asarray(plant.frequency_response(arrays["dss"], f))
    hm = metrics.fir_frequency_response(models, f, fs)
    fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    for i, c in ((0, "C0"), (1, "C1")):
        a1.semilogx(f, 20 * np.log10(np.abs(hs[:, i])), c, label=f"SS {PATHS[i]}")
        a1.semilogx(f, 20 * np.log10(np.abs(hm[:, i])), c + "--", label=f"{PATHS[i]} ID model")
        a2.semilogx(f, np.degrees(np.angle(hs[:, i])), c)
        a2.semilogx(f, np.degrees(np.angle(hm[:, i])), c + "--")
    a1.set(ylabel="|H| [dB re 1 G/(m/s)]", title="Fig 5-11: model vs ID FIR frequency responses")
    a1.legend(fontsize=7)
    a2.set(xlabel="frequency [Hz]", ylabel="phase [deg]")
    for a in (a1, a2):
        a.grid(alpha=0.3, which="both")
    fig.tight_layout()
    figs.save(fig, "fig_5_11_id_frf.png")


def _control_figures(figs: _Figures, arrays) -> None:
    """Figs 5-17/5-18 (desired response and error), 5-19 (0.5 s of desired vs actual),
    5-20/5-21 (their power), 5-22 (weights), 5-23 (controller ∗ plant / delay) of the FxLMS run."""
    import matplotlib.pyplot as plt
    import numpy as np

    fs = figs.fs
    fx = arrays["runs"]["fxlms"]["best"]
    d_del = fx.error + fx.response
    tc = np.arange(d_del.shape[0]) / fs
    _signal_and_error_figures(figs, tc, d_del, fx.error, (("5_17", 1), ("5_18", 0)), ("desired {path} response", "{path} error"),
                              "{path} desired response and error (FxLMS)", "control_error")
    k0 = max(0, min(int(550 * fs), len(tc) - int(0.5 * fs)))
    if len(tc) < int(550.5 * fs):
        k0 = len(tc) - int(0.5 * fs)
    sl = slice(k0, k0 + int(0.5 * fs))
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for i, c in ((1, "C1"), (0, "C0")):
        ax.plot(tc[sl], d_del[sl, i], c + "-", lw=1.2, label=f"desired {PATHS[i]}")
        ax.plot(tc[sl], fx.response[sl, i], c + "--", lw=1.0, label=f"actual {PATHS[i]}")
    figs.finish(fig, ax, "fig_5_19_control_sample.png", legend_fontsize=7, xlabel="time [s]", ylabel="acceleration [G]",
                title="Fig 5-19: desired vs actual response (0.5 s)")
    _power_figures(figs, tc, d_del, fx.error, (("5_20", 1), ("5_21", 0)), ("desired {path} response", "{path} error"),
                   "{path} signal and error power", "control_power")
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(fx.weights, lw=0.9, label="FxLMS controller")
    ax.plot(
        arrays["wiener_control"].joint.weights, lw=0.6, ls="--", label="Wiener (joint) controller"
    )
    figs.finish(fig, ax, "fig_5_22_control_weights.png", legend_fontsize=8, xlabel="tap", ylabel="m/s per G",
                title="Fig 5-22: converged control weights")
    _inverse_figure(figs, arrays)


def _inverse_figure(figs: _Figures, arrays) -> None:
    """Fig 5-23: |W·P/z^-Δ| and its phase for every variant and the Wiener controller, the
    ±1 dB band of the FxLMS one marked."""
    import matplotlib.pyplot as plt
    import numpy as np

    iq = arrays["runs"]["fxlms"]["iq"]
    iqm = arrays["runs"]["modified"]["iq"]
    iqp = arrays["runs"]["prewhitened"]["iq"]
    fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    a1.semilogx(iq.freqs_hz, iq.magnitude_db, label="FxLMS")
    a1.semilogx(iqm.freqs_hz, iqm.magnitude_db, lw=0.8, label="modified FxLMS")
    a1.semilogx(iqp.freqs_hz, iqp.magnitude_db, lw=0.8, label="prewhitened FxLMS")
    a1.semilogx(
        arrays["wiener_iq"].freqs_hz, arrays["wiener_iq"].magnitude_db, "k:", lw=0.8, label="Wiener"
    )
    a1.axhspan(-1, 1, color="g", alpha=0.1)
    lo, hi = iq.band_hz
    if np.isfinite(lo):
        for a in (a1, a2):
            a.axvline(lo, color="g", lw=0.6)
            a.axvline(hi, color="g", lw=0.6)
    a1.set_ylim(-30, 10)
    a1.set(
        ylabel="|W·P/z^-Δ| [dB]",
        title=f"Fig 5-23: controller ∗ plant / delay (±1 dB band {lo:.1f}–{hi:.1f} Hz)",
    )
    a1.legend(fontsize=8)
    a2.semilogx(iq.freqs_hz, iq.phase_deg)
    a2.semilogx(iqm.freqs_hz, iqm.phase_deg, lw=0.8)
    a2.semilogx(iqp.freqs_hz, iqp.phase_deg, lw=0.8)
    a2.set(xlabel="frequency [Hz]", ylabel="phase [deg]")
    for a in (a1, a2):
        a.grid(alpha=0.3, which="both")
    fig.tight_layout()
    figs.save(fig, "fig_5_23_inverse_frf.png")


def _variants_figure(figs: _Figures, results, arrays) -> None:
    """The error-power reduction of each FxLMS variant's picked run in 1 s blocks, against
    the Wiener floor and the thesis."""
    import matplotlib.pyplot as plt
    import numpy as np

    fs = figs.fs
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for v, c in (("fxlms", "C0"), ("modified", "C1"), ("prewhitened", "C2")):
        b = arrays["runs"][v]["best"]
        dd = b.error + b.response
        nb = dd.shape[0] // int(fs)
        pe_b = (b.error[: nb * int(fs)] ** 2).reshape(nb, int(fs), 2).mean(axis=1)
        pd_b = (dd[: nb * int(fs)] ** 2).reshape(nb, int(fs), 2).mean(axis=1)
        red = 10 * np.log10(pd_b / pe_b)
        for i, ax in ((1, axs[0]), (0, axs[1])):
            ax.plot(
                np.arange(nb) + 0.5,
                red[:, i],
                c,
                lw=0.8,
                label=f"{v} (μ_n,u = {arrays['runs'][v]['grid'][arrays['runs'][v]['g']]:g})",
            )
    for i, ax in ((1, axs[0]), (0, axs[1])):
        ax.axhline(
            results["wiener"]["control"][PATHS[i]]["db_reduction"],
            color="k",
            ls=":",
            lw=0.8,
            label="Wiener floor",
        )
        ax.axhline(
            THESIS["control"][PATHS[i]]["db_reduction"], color="r", ls="--", lw=0.6, label="thesis"
        )
        ax.set(xlabel="time [s]", title=f"{PATHS[i]}: error-power reduction (1 s blocks)")
        ax.grid(alpha=0.3)
    axs[0].set_ylabel("10·log10(P_desired / P_error) [dB]")
    axs[0].legend(fontsize=7)
    fig.tight_layout()
    figs.save(fig, "fig_control_variants.png")


def _mu_selection_figure(figs: _Figures, results) -> None:
    """Identification over the μ_n grid: convergence times against the thesis', running and
    frozen-model errors against the Wiener floor; the picked μ_n marked."""
    import matplotlib.pyplot as plt

    ev = results["evidence"]["id_grid"]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    for p, c in (("sprung", "C0"), ("unsprung", "C1")):
        a1.semilogx(ev["mu_normalized"], ev["convergence_time_s"][p], c + "o-", label=f"{p}")
        a1.axhline(THESIS["id"][p]["convergence_time_s"], color=c, ls=":", lw=0.8)
        a2.loglog(ev["mu_normalized"], ev["rms_error_pct"][p], c + "o-", label=f"{p} running error")
        a2.loglog(
            ev["mu_normalized"],
            ev["frozen_model_rms_error_pct"][p],
            c + "s--",
            label=f"{p} frozen model",
        )
        a2.axhline(results["wiener"]["id"][p]["rms_error_pct"], color=c, ls=":", lw=0.8)
    a1.axvline(results["id"]["mu_normalized"], color="k", lw=0.6)
    a1.set(
        xlabel="μ_n", ylabel="convergence time [s]", title="ID: convergence time (dotted: thesis)"
    )
    a2.set(xlabel="μ_n", ylabel="RMS error [%]", title="ID: error vs μ_n (dotted: Wiener floor)")
    a1.legend(fontsize=8)
    a2.legend(fontsize=7)
    fig.tight_layout()
    figs.save(fig, "fig_mu_selection.png")


# --------------------------------------------------------------------------- report
def _divergence_sentence(fx, mod) -> str:
    def first_div(blk):
        bad = [m for m, d in zip(blk["mu_normalized_grid_unsprung"], blk["grid_diverged"]) if d]
        return min(bad) if bad else None

    a, b = first_div(fx), first_div(mod)
    fa = (
        f"diverged from μ_n,u = {a:g} on the grid"
        if a is not None
        else "did not diverge on the grid"
    )
    fb = f"diverged from μ_n,u = {b:g}" if b is not None else "did not diverge on the grid"
    return (
        f"- Standard FxLMS {fa}: the secondary path (plant and model) delays the gradient, which caps the "
        f"step. The modified variant takes that delay out of the update; it {fb}, and its best step is "
        f"{mod['mu_normalized']['unsprung']:.3g} vs {fx['mu_normalized']['unsprung']:.3g}."
    )


def _unsprung_id_sentence(r, w) -> str:
    ours, floor = r["id"]["unsprung"]["rms_error_pct"], w["id"]["unsprung"]["rms_error_pct"]
    theirs = r["thesis"]["id"]["unsprung"]["rms_error_pct"]
    rel = "below" if ours < theirs else "above"
    return (
        f"- **Unsprung**: ours {_n(ours)} % ({rel} the thesis' {theirs:g} %) against a Wiener floor of {_n(floor)} %: "
        "the path is short, so a noise-free simulation could reach the floor; what is left is slow LMS "
        f"convergence at the μ_n = {r['id']['mu_normalized']:g} that matches the thesis' convergence times "
        "(larger μ_n converge further, see the grid in `evidence.id_grid`)."
    )


def _sci(x: float) -> str:
    """``x`` in short scientific notation: 2e-4, 2.6e-8."""
    mantissa, exponent = f"{x:.1e}".split("e")
    return f"{float(mantissa):g}e{int(exponent)}"


def _n(v, fmt="{:.2f}"):
    return "—" if v is None else fmt.format(v)


def render_report(results, figures, quick: bool) -> str:
    """The markdown report: thesis vs ours, with the evidence for the differences."""
    r, th, w, ev = results, results["thesis"], results["wiener"], results["evidence"]
    st = r["settings"]
    mod = r["variants"]["modified"]
    th_mu = th["settings"]
    th_band = "–".join(f"{b:g}" for b in th["control"]["inverse_band_hz"])
    lines = [
        "# Reproduction of the thesis' simulation study (§5.2, §5.3)",
        "",
        f"Generated by `qcar reproduce{' --quick' if quick else ''}` in {r['runtime_s']['total_s']:.1f} s"
        + (" — **quick mode: shortened signals and grids, not the full study**." if quick else "."),
        f"ID {st['id_duration_s']:g} s, control {st['control_duration_s']:g} s at {st['fs']:g} Hz, seed {st['seed']}; "
        "float64; plant = Table 2 read physically (sprung 540 lb, unsprung 90 lb), Tustin at 1 kHz; desired "
        "responses from the continuous model (exact ZOH sampling).",
        "",
        "## Step sizes (the thesis' raw μ do not transfer)",
        "",
        "| study | thesis raw μ | ours raw μ | ours μ_n = μ·L·P | rule |",
        "|---|---|---|---|---|",
        f"| ID (both paths, L = {st['id_taps']}) | {_sci(th_mu['id']['mu'])} | {r['id']['mu']:.3g} | {r['id']['mu_normalized']:g} | "
        f"best match of the thesis' convergence times ({th['id']['sprung']['convergence_time_s']:g} s / "
        f"{th['id']['unsprung']['convergence_time_s']:g} s) on a log grid |",
        f"| control sprung (L = {st['control_taps']}) | {_sci(th_mu['control']['mu']['sprung'])} | {r['control']['mu']['sprung']:.3g} | "
        f"{r['control']['mu_normalized']['sprung']:.3g} | raw μ_s = 2 μ_u (thesis) |",
        f"| control unsprung | {_sci(th_mu['control']['mu']['unsprung'])} | {r['control']['mu']['unsprung']:.3g} | {r['control']['mu_normalized']['unsprung']:.3g} | "
        "smallest final RMS error on the grid |",
        "",
        f"The thesis' raw ratio μ_sprung = 2·μ_unsprung is a normalised ratio μ_n,s/μ_n,u = "
        f"2·P_f,s/P_f,u = **{ev['control_mu_normalized_ratio_sprung_to_unsprung']:.3f}** on this plant "
        f"(P_f = mean square of the filtered reference: {st['filtered_reference_power']['sprung']:.3g} vs "
        f"{st['filtered_reference_power']['unsprung']:.3g} G²·(G/(m/s))² here): the sprung error adapts the controller "
        "about 20× more weakly than the unsprung error.",
        f"Read in our units (excitation RMS {math.sqrt(st['excitation_power']):.3g} m/s; desired unsprung RMS "
        f"{st['desired_rms_g']['unsprung'] * 1000:.1f} mG as in Fig 5-16), the thesis' raw steps would be μ_n = "
        f"{ev['thesis_raw_mu_in_our_units']['id_mu_normalized']:.2g} (ID) and "
        f"{ev['thesis_raw_mu_in_our_units']['control_mu_normalized']['unsprung']:.2g} (control, unsprung) — far too "
        "small to adapt in 50 s / 600 s. Its signal amplitudes and units are not recorded (the model is imperial), "
        "so only the normalised form carries over; we pick μ_n by the rules above.",
        "",
        "## Identification (Table 3, simulation; Figs 5-6 … 5-11)",
        "",
        f"Model quality is the final models held fixed on {st['id_validation_s']:g} s of fresh excitation "
        "(validation error, what the control stage gets); the running a-priori error is shown, labelled, beside it.",
        "",
        "| | thesis | ours: validation error (frozen model, fresh data) | running error (adapting) | "
        "frozen model on the ID record | Wiener floor (150 taps) |",
        "|---|---|---|---|---|---|",
    ]
    for p in PATHS:
        lt = "<1" if p == "sprung" else f"{th['id'][p]['rms_error_pct']:g}"
        lines.append(
            f"| RMS error % {p} | {lt} | {_n(r['id'][p]['validation_rms_error_pct'])} | {_n(r['id'][p]['rms_error_pct'])} | "
            f"{_n(r['id'][p]['frozen_model_rms_error_pct'])} | {_n(w['id'][p]['rms_error_pct'])} |"
        )
    for p in PATHS:
        lines.append(f"| misalignment {p} [dB] | | {_n(r['id'][p]['misalignment_db'], '{:.1f}')} | | | |")
    for p in PATHS:
        lines.append(
            f"| error-power reduction {p} [dB] | ~{th['id'][p]['db_reduction']:g} | | "
            f"{_n(r['id'][p]['db_reduction'], '{:.1f}')} | | {_n(w['id'][p]['db_reduction'], '{:.1f}')} |"
        )
    for p in PATHS:
        lines.append(
            f"| convergence time {p} [s] | ~{th['id'][p]['convergence_time_s']:g} | | "
            f"{_n(r['id'][p]['convergence_time_s'], '{:.1f}')} | | |"
        )
    tail = ev["impulse_tail_energy_fraction_beyond_id_taps"]
    lines += [
        "",
        "Why ours differ:",
        "",
        f"- **The sprung path cannot be modelled by 150 taps.** {100 * tail['sprung']:.2f} % of the energy of the sprung "
        f"impulse response lies beyond tap {st['id_taps']} (unsprung {100 * tail['unsprung']:.4f} %): the body mode "
        f"(≈{r['resonances_hz']['sprung']:.1f} Hz, ζ ≈ 0.31) rings for ~0.5 s. The least-squares optimum of that length "
        f"on the same data leaves {_n(w['id']['sprung']['rms_error_pct'])} % RMS error — no LMS tuning can get a fixed "
        "150-tap model below that, so the thesis' '<1 %' sprung figure cannot be reproduced with this plant and "
        "these taps (its model evidently had a faster-decaying or relatively weaker slow sprung response: Figs 5-6/5-7 "
        "plot the sprung/unsprung ID responses on ±3 G / ±6 G axes, i.e. about 1:2; ours are "
        f"{st['id_response_rms_g']['sprung'] / st['id_response_rms_g']['unsprung']:.2f}:1 in RMS).",
        _unsprung_id_sentence(r, w),
        "- **Running error vs model quality (a non-Wiener effect).** The thesis' metric is the running a-priori "
        "error. When the filter is too short, a fast LMS partly tracks the truncated tail, so the running error can "
        "sit *below* the fixed-filter Wiener floor while the frozen final model — the one the controller uses — is "
        "worse; see `fig_mu_selection.png` and `evidence.id_grid` (running error falls, frozen-model error rises "
        "with μ_n).",
        "- **Convergence times**: ours use the first time after which the 5 s error power stays within 3 dB of its "
        "final value; the thesis read them from Figs 5-6/5-7 by eye. Over the μ_n grid they run from "
        + ", ".join(
            f"{m:g}: {_n(a, '{:.0f}')} / {_n(b, '{:.0f}')} s"
            for m, a, b in zip(
                ev["id_grid"]["mu_normalized"],
                ev["id_grid"]["convergence_time_s"]["sprung"],
                ev["id_grid"]["convergence_time_s"]["unsprung"],
            )
        )
        + " (sprung / unsprung): the sprung path reaches its truncation floor sooner than the unsprung path reaches "
        "its much lower one, the same order as in the thesis.",
        "",
        "## Control (Tables 4, 5, simulation; Figs 5-17 … 5-23)",
        "",
        "| | thesis | ours FxLMS (eq 23) | modified FxLMS | prewhitened FxLMS | Wiener floor per path | "
        "Wiener joint (μ-weighted) |",
        "|---|---|---|---|---|---|---|",
    ]
    V = [r["variants"][v] for v in ("fxlms", "modified", "prewhitened")]

    def row(label, thesis_cell, key, fmt="{:.2f}", wiener=True):
        def cell(val):  # times below the 2 s window's resolution read as "<1"
            return (
                "<1" if key.startswith("time_to") and val is not None and val < 1 else _n(val, fmt)
            )

        cells = [cell(v[p][key]) for v in V]
        wcells = (
            [_n(w["control"][p].get(key), fmt), _n(w["control"]["joint"][p].get(key), fmt)]
            if wiener
            else ["", ""]
        )
        return f"| {label} | {thesis_cell} | " + " | ".join(cells + wcells) + " |"

    for p in PATHS:
        lines.append(
            row(f"RMS error % {p}", f"{th['control'][p]['rms_error_pct']:g}", "rms_error_pct")
        )
    for p in PATHS:
        lines.append(
            row(
                f"error-power reduction {p} [dB]",
                f"~{th['control'][p]['db_reduction']:g}",
                "db_reduction",
                "{:.1f}",
            )
        )
    for p in PATHS:
        lines.append(
            row(
                f"convergence time (±3 dB of final) {p} [s]",
                "'very rapidly'",
                "convergence_time_s",
                "{:.1f}",
                False,
            )
        )
    for p in PATHS:
        lines.append(
            row(
                f"time to a lasting 20 dB reduction {p} [s] (2 s windows)",
                "",
                "time_to_20db_s",
                "{:.1f}",
                False,
            )
        )
    for p in PATHS:
        lines.append(
            row(
                f"time to a lasting 10 dB reduction {p} [s] (2 s windows)",
                "",
                "time_to_10db_s",
                "{:.1f}",
                False,
            )
        )

    def band_cell(b):
        return f"{_n(b[0], '{:.1f}')}–{_n(b[1], '{:.1f}')}"

    band = r["control"]["inverse_band_hz"]
    lines += [
        f"| inverse ±1 dB band [Hz] | {th_band} | "
        + " | ".join(band_cell(v["inverse_band_hz"]) for v in V)
        + f" | | {band_cell(w['control']['inverse_band_hz'])} |",
        "| μ_n (sprung, unsprung) | — | "
        + " | ".join(
            f"{v['mu_normalized']['sprung']:.3g}, {v['mu_normalized']['unsprung']:.3g}" for v in V
        )
        + " | | |",
        "",
        "Grid of μ_n,unsprung (RMS error % sprung / unsprung over the last window; ∞ = diverged):",
        "",
    ]
    for name, blk in zip(("FxLMS", "modified", "prewhitened"), V):
        cells = []
        for g, m in enumerate(blk["mu_normalized_grid_unsprung"]):
            a, b = blk["grid_rms_error_pct"]["sprung"][g], blk["grid_rms_error_pct"]["unsprung"][g]
            cells.append(
                f"{m:g}: " + ("∞" if blk["grid_diverged"][g] or a is None else f"{a:.2f} / {b:.2f}")
            )
        lines.append(f"- {name}: " + "; ".join(cells))
    lines += [
        "",
        "Why ours differ:",
        "",
        f"- The residual is set by the controller length and delay on this plant: the per-path Wiener floor "
        f"(350 taps, Δ = 115, true plant, same data) is {_n(w['control']['sprung']['rms_error_pct'])} % sprung and "
        f"{_n(w['control']['unsprung']['rms_error_pct'])} % unsprung; FxLMS gets to "
        f"{_n(r['control']['sprung']['rms_error_pct'])} / {_n(r['control']['unsprung']['rms_error_pct'])} % in "
        f"{st['control_duration_s']:g} s. One controller serves both paths, so the sprung path pays for the unsprung "
        "reference: its joint floor (μ-weighted, the FxLMS fixed point with exact models) is "
        f"{_n(w['control']['joint']['sprung']['rms_error_pct'])} %.",
        _divergence_sentence(r["variants"]["fxlms"], mod),
        "- Convergence: the 3 dB criterion is strict — the low-frequency modes of the controller (where the "
        "desired signal has little power) keep improving slowly for the whole run, so the error is still creeping "
        "down at the end; the time to a lasting 20 dB reduction is the better measure of 'very rapidly'. The "
        "prewhitened variant (a fixed 16th-order whitening filter on each filtered reference and error) removes "
        "most of the eigenvalue spread and gets there fastest; its inverse band is wider because the whitened "
        "objective weights the error by 1/S_f, i.e. emphasises frequencies where the reference is weak.",
        f"- The ID models are imperfect (sprung truncation above); FxLMS tolerates it, and the inverse is flat "
        f"within ±1 dB over {_n(band[0], '{:.1f}')}–{_n(band[1], '{:.1f}')} Hz (max |phase| in band "
        f"{_n(ev['inverse_max_abs_phase_deg_in_band'], '{:.1f}')}°), against {th_band} Hz in the thesis. Below the band "
        "the desired signal has little power (the plant's velocity→acceleration gain vanishes at DC); above the "
        "band the 4-pole 50 Hz desired spectrum has rolled off, so the controller is not asked to invert there. The "
        "Wiener controller's band is the reach of 350 taps with Δ = 115 on these data.",
        "",
        "## Resonances",
        "",
        "| | thesis (Fig 5-2) | ours (|H| peak of the continuous model) |",
        "|---|---|---|",
        f"| sprung [Hz] | {th['resonances_hz']['sprung']:g} | {r['resonances_hz']['sprung']:.2f} |",
        f"| unsprung [Hz] | {th['resonances_hz']['unsprung']:g} | {r['resonances_hz']['unsprung']:.2f} |",
        "",
        "## Figures",
        "",
    ]
    lines += [f"- [{f}]({f})" for f in figures] or ["(figures disabled)"]
    lines += ["", f"Runtimes [s]: {r['runtime_s']}", ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------- outputs
def write_outputs(out_dir, results, arrays, quick: bool, figures: bool = True) -> list[str]:
    """Write figures, ``report.md`` and ``results.json`` (last) into ``out_dir``."""
    from qcar_jax.common.io import write_json_atomic, write_text_atomic

    names = make_figures(out_dir, results, arrays) if figures else []
    write_text_atomic(os.path.join(out_dir, "report.md"), render_report(results, names, quick))
    write_json_atomic(os.path.join(out_dir, "results.json"), results)
    return names
