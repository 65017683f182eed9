"""``stage: id | control | twr`` on the full car (``plant.preset: full_car``, issue #19 item 6).

The registry's runners (:mod:`qcar_jax.sweep.stage_select`) return these stages for a full-car
sweep and the quarter car's otherwise (whose results are unchanged). Each configuration runs the
multi-channel modules' own pieces, ``jax.vmap`` ped over the configurations of a batch (those
sharing every static size and option) — no copy of their equations:

* **id** (:class:`FullCarIdStage`): the excitation of :mod:`qcar_jax.common.excitation`
  (``id.mode`` simultaneous | sequential, noise streams ``[seed, 0, i]``) through the rig
  (:func:`qcar_jax.sweep.signals_np.full_car_rig_matrices`), then :func:`qcar_jax.lms_multi.run`
  (steps ``μ_oi = μ_n,i / (L · rms²)``, :func:`qcar_jax.lms_multi.raw_steps`). The final models
  are held fixed on a fresh validation record (simultaneous noise, streams ``[seed, 4, i]``,
  ``id.validation_s``; :mod:`qcar_jax.common.validation`), exactly as ``qcar study four-post``:
  ``rms_error_pct_<output>`` per output and ``rms_error_pct_<output>_from_<corner>`` per path,
  ``rms_error_pct_max`` (the worst output), ``rms_error_pct_max_path`` (the worst of the 32
  paths); ``running_rms_error_pct_<output>`` the a-priori error over the last
  ``engine.final_window`` samples of the identification.
* **control** (:class:`FullCarControlStage`): the identification above (once per distinct
  ``id`` settings × seed), then :func:`qcar_jax.fxlms_multi.setup` + :func:`~qcar_jax.fxlms_multi.run`
  on the rig against the ISO 8608 road's desired responses
  (:func:`qcar_jax.sweep.signals_np.road_response`, zoh, ``duration_s``), ``control.init:
  wiener`` the warm start on the identified models over the whole record
  (:func:`qcar_jax.common.wiener_multi.warm_start`). Per channel (:func:`qcar_jax.fxlms_multi.channel_metrics`,
  last ``engine.final_window`` samples): ``rms_error_pct_<c>``, ``db_reduction_<c>``,
  ``convergence_time_s_<c>``, ``diverged_<c>``; the multi-channel Wiener floor of the same
  size on the true rig (:func:`qcar_jax.common.wiener_multi.floor`, same window)
  ``wiener_rms_error_pct_<c>`` and ``wiener_ratio_<c>``; the worst of each (``*_max``,
  ``db_reduction_min``); the models' validation ``id_rms_error_pct_max`` / ``_max_path``.
* **twr** (:class:`FullCarTwrStage`): per configuration :func:`qcar_jax.twr_multi.identify_frf`
  (H1 of the 8 × 4 FRF matrix from ``twr.id_duration_s`` of simultaneous noise), the
  regularised pseudo-inverse (:func:`~qcar_jax.twr_multi.inverse_gain`, output weights
  :func:`~qcar_jax.twr_multi.relative_output_weights`), :func:`~qcar_jax.twr_multi.iterate`;
  ``rms_error_pct_<c>_playback_<k>`` after each playback k, ``rms_error_pct_<c>`` /
  ``db_reduction_<c>`` of the last, ``rig_time_s``.

No ``best.yaml`` / ``best_models.npz`` is written for the full car yet (the multi-channel rig
settings are another module's; :meth:`FullCarIdStage.trace` / :meth:`FullCarControlStage.trace`
give the selected row's settings and models).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from qcar_jax import fxlms_multi, lms_multi, metrics, twr_multi
from qcar_jax import plant as _plant
from qcar_jax.common import channels, excitation, plant_numpy, validation, wiener_multi
from qcar_jax.common.model_files import MODELS_FILE, MULTI_CONTROLLER_FILE
from qcar_jax.spec import full_car as spec_fc
from qcar_jax.spec import stepsize
from qcar_jax.spec.plant import PlantSpec
from qcar_jax.sweep import signals_np
from qcar_jax.sweep.config import Sweep, freeze
from qcar_jax.sweep.protocol import Batch, Phase, StageBase
from qcar_jax.sweep.stages import schedule_fn

__all__ = ["FullCarControlStage", "FullCarIdStage", "FullCarTwrStage", "is_full_car"]

OUTPUTS, CORNERS = plant_numpy.FULL_CAR_OUTPUTS, plant_numpy.CORNERS
STREAM_ID, STREAM_VALIDATION = signals_np.STREAM_EXCITATION, signals_np.STREAM_VALIDATION
NO_BEST_YAML = ("plant.preset full_car: best.yaml (the multi-channel rig settings) comes from stage control only; "
                "this stage's selected row's settings and models are in summary.json / the stage's trace")


def is_full_car(sweep: Sweep) -> bool:
    """Whether ``sweep`` runs the full car (``plant.preset: full_car``; every configuration alike)."""
    return spec_fc.is_full_car(sweep.config["plant"]["preset"])


@functools.lru_cache(maxsize=8)
def _rig(plant_key, fs: float):
    """The rig's discrete matrices (float64) of a frozen ``plant`` section."""
    return signals_np.full_car_rig_matrices(PlantSpec.from_mapping(dict(plant_key)), fs)


def _plant_spec(plant_cfg) -> PlantSpec:
    return PlantSpec.from_mapping(plant_cfg)


def _plain_list(x):
    """A YAML-able copy of a setting (tuples and arrays as lists)."""
    if isinstance(x, str):
        return x
    return np.asarray(x).tolist() if isinstance(x, np.ndarray) else [_plain_list(v) for v in x] if isinstance(x, (list, tuple)) else x


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def _per_channel(rows: dict, prefix: str, arr, names=OUTPUTS, suffix: str = "") -> None:
    arr = np.asarray(arr)
    for j, c in enumerate(names):
        rows[f"{prefix}_{c}{suffix}"] = arr[:, j]


def _nanmax(a, axis):
    a = np.asarray(a, float)
    return np.where(np.all(np.isfinite(a), axis=axis), np.max(np.where(np.isfinite(a), a, -np.inf), axis=axis), np.nan)


class _Base(StageBase):
    tap_strategy = None
    writes_best_yaml = False

    def __init__(self, sweep: Sweep, dtype, tap_strategy=None):
        super().__init__(sweep, dtype)
        if not self.writes_best_yaml:
            self.notes.append(NO_BEST_YAML)
        self.window = int(self.engine.final_window)

    def rig_settings(self, i: int, trace: dict):
        return None  # (the quarter car's RigSettings; the full car's best.yaml is FullCarControlStage.write_extra's)


# --------------------------------------------------------------------------- identification
class _IdRunner:
    """Identifications of ``items`` = [(FullCarId, seed, plant section)], batched by their
    static sizes; results per item: ``weights (8, 4, L)``, validation per output / path, the
    running error, divergence."""

    def __init__(self, items: list, fs: float, dtype, window: int):
        self.items, self.fs, self.dtype, self.window = items, fs, dtype, window
        self.l_max = max(it[0].n_taps for it in items)  # weights padded to it (batches of other L share the arrays)

    def signals(self, k: int):
        """``(u (n, 4) m/s, y (n, 8) G)`` float64 of item ``k``'s identification record."""
        idc, seed, plant_cfg = self.items[k]
        u = excitation.excitation(idc.mode, idc.n_samples, len(CORNERS), idc.filter_dicts(), idc.rms, self.fs, seed=seed,
                                  stream=STREAM_ID, gap_samples=idc.gap_samples)
        return u, plant_numpy.simulate(_rig(freeze(plant_cfg), self.fs), u)

    def validation_record(self, k: int):
        """``(u_v (n_v, 4), contributions (n_v, 8, 4))`` of item ``k`` (each input alone, from rest)."""
        idc, seed, plant_cfg = self.items[k]
        uv = excitation.simultaneous_noise(idc.validation_samples, len(CORNERS), idc.filter_dicts(), idc.rms, self.fs,
                                           seed=seed, stream=STREAM_VALIDATION)
        mats = _rig(freeze(plant_cfg), self.fs)
        contrib = np.stack([plant_numpy.simulate(mats, uv * (np.arange(len(CORNERS)) == i)) for i in range(len(CORNERS))],
                           axis=2)
        return uv, contrib

    def raw_steps(self, k: int) -> np.ndarray:
        """``(8, 4)`` raw steps of item ``k``: μ_n,i / (L · rms²) (NLMS: μ_n itself)."""
        idc = self.items[k][0]
        mun = np.broadcast_to(np.asarray(idc.mu_normalized, float)[None, :], (len(OUTPUTS), len(CORNERS)))
        if idc.normalized:
            return np.array(mun)
        return np.asarray(lms_multi.raw_steps(mun, idc.n_taps, np.full(len(CORNERS), idc.rms**2)), float)

    def batches(self) -> list[Batch]:
        keyed: dict = {}
        for k, (idc, _seed, plant_cfg) in enumerate(self.items):
            keyed.setdefault((idc.static_key(), freeze(plant_cfg)), []).append(k)
        out = []
        for ks in keyed.values():
            idc = self.items[ks[0]][0]
            n, L = idc.n_samples, idc.n_taps
            width = jnp.zeros((), self.dtype).dtype.itemsize
            cfg_bytes = width * (n * (len(CORNERS) + 3 * len(OUTPUTS)) + 2 * len(OUTPUTS) * len(CORNERS) * L) + 8 * n * 12
            out.append(Batch(f"full car id L={L} {idc.mode} n={n}", np.asarray(ks), np.arange(len(ks)), n, int(cfg_bytes),
                             0, self._run, kernel="scan"))
        return out

    def _run(self, jobs: np.ndarray, g_max: int, on_segment) -> dict:
        idc = self.items[int(jobs[0])][0]
        L, dt = idc.n_taps, self.dtype
        sig = [self.signals(int(k)) for k in jobs]
        u = jnp.asarray(np.stack([s[0] for s in sig]), dt)
        d = jnp.asarray(np.stack([s[1] for s in sig]), dt)
        mu = jnp.asarray(np.stack([self.raw_steps(int(k)) for k in jobs]), dt)
        params = lms_multi.make_params(mu, L, normalized=idc.normalized, eps=idc.eps, leakage=idc.leakage, dtype=dt)
        final, outs = _vmapped_id(lms_multi.init(len(OUTPUTS), len(CORNERS), L, dt), u, d, params)
        weights = np.asarray(final.weights, float)
        err = np.asarray(outs.error, float)
        padded = np.zeros(weights.shape[:3] + (self.l_max,))
        padded[..., :L] = weights
        e_cols, d_cols = _columns(err), _columns(np.stack([s[1] for s in sig]))  # every configuration's channels at once
        res = {"weights": padded, "validation": [], "per_path": [],
               "running": np.asarray(metrics.rms_error_pct(e_cols, d_cols, self.window), float).reshape(len(jobs), -1),
               "diverged": np.asarray(metrics.diverged(e_cols, d_cols, self.window), bool).reshape(len(jobs), -1).any(axis=1)
               | ~np.all(np.isfinite(weights), axis=(1, 2, 3))}
        for c, k in enumerate(jobs):
            uv, contrib = self.validation_record(int(k))
            res["validation"].append(validation.mimo_validation_rms_error_pct(weights[c], uv, contrib.sum(axis=2)))
            res["per_path"].append(validation.path_validation_rms_error_pct(weights[c], uv, contrib))
        on_segment(1, 1)
        return {k: np.asarray(v) for k, v in res.items()}


def _columns(x) -> np.ndarray:
    """``(C, n, k)`` → ``(n, C·k)``: every configuration's channels as columns (one metrics call)."""
    x = np.asarray(x)
    return np.moveaxis(x, 0, 1).reshape(x.shape[1], -1)


def _id_run(state, u, d, params):
    return lms_multi.run(state, u, d, params)


_ID_PARAM_AXES = lms_multi.MultiLMSParams(mu=0, leakage=None, eps=None, normalized=None, mask=None)
_vmapped_id = jax.jit(jax.vmap(_id_run, in_axes=(None, 0, 0, _ID_PARAM_AXES)))


def _id_items(sweep: Sweep):
    """``(items, item_of_row)``: the distinct identifications (FullCarId, seed, plant) of the rows."""
    index: dict = {}
    items, idx = [], []
    for i in range(len(sweep)):
        cfg = sweep.settings(i)
        item = (spec_fc.FullCarId.from_config(cfg), int(cfg["seed"]), cfg["plant"])
        key = (item[0], item[1], freeze(item[2]))
        if key not in index:
            index[key] = len(items)
            items.append(item)
        idx.append(index[key])
    return items, np.asarray(idx, int)


def _id_columns(rows: dict, r: dict, prefix: str = "") -> None:
    _per_channel(rows, f"{prefix}rms_error_pct", r["validation"])
    names = validation.path_metric_names(OUTPUTS, CORNERS, f"{prefix}rms_error_pct")
    for o in range(len(OUTPUTS)):
        for i in range(len(CORNERS)):
            rows[names[o][i]] = r["per_path"][:, o, i]
    rows[f"{prefix}rms_error_pct_max"] = _nanmax(r["validation"], axis=1)
    rows[f"{prefix}rms_error_pct_max_path"] = _nanmax(r["per_path"].reshape(len(r["per_path"]), -1), axis=1)


class FullCarIdStage(_Base):
    """``stage: id`` on the full car (see the module docstring)."""

    name = "id"

    def __init__(self, sweep: Sweep, dtype, tap_strategy: str | None = None):
        super().__init__(sweep, dtype)
        items, self.item_of = _id_items(sweep)
        self.runner = _IdRunner(items, self.fs, dtype, self.window)
        self._results = None

    def phases(self) -> list[Phase]:
        items = self.runner.items
        return [Phase("identification", len(items), float(sum(it[0].n_samples for it in items)), self.runner.batches,
                      self._done)]

    def _done(self, results: dict) -> None:
        self._results = {k: np.asarray(v)[self.item_of] for k, v in results.items()}

    def rows(self) -> dict[str, np.ndarray]:
        r = self._results
        rows: dict[str, np.ndarray] = {}
        _id_columns(rows, r)
        _per_channel(rows, "running_rms_error_pct", r["running"])
        rows["running_rms_error_pct_max"] = _nanmax(r["running"], axis=1)
        rows["convergence_time_s_max"] = np.full(len(self.sweep), np.nan)  # (no convergence time for an identification)
        rows["diverged"] = r["diverged"].astype(bool)
        return rows

    def trace(self, i: int) -> dict:
        """Configuration ``i``: its settings and final models ``(8, 4, L)`` [G per m/s] (for a
        multi-channel ``best.yaml`` / ``best_models.npz``; none is written yet)."""
        L = self.runner.items[self.item_of[i]][0].n_taps
        return {"kind": "full_car_id", "settings": self.sweep.settings(i), "models": self._results["weights"][i][..., :L]}


# --------------------------------------------------------------------------- control
def _control_run(state, inputs, params, variant, mu_schedule):
    return fxlms_multi.run(state, inputs, params, variant=variant, mu_schedule=mu_schedule)


@functools.lru_cache(maxsize=32)
def _vmapped_control(variant: str, mu_schedule):
    return jax.jit(jax.vmap(functools.partial(_control_run, variant=variant, mu_schedule=mu_schedule)))


class FullCarControlStage(_Base):
    """``stage: control`` on the full car (see the module docstring)."""

    name = "control"
    writes_best_yaml = True

    def __init__(self, sweep: Sweep, dtype, tap_strategy: str | None = None):
        super().__init__(sweep, dtype)
        items, self.item_of = _id_items(sweep)
        self.id_runner = _IdRunner(items, self.fs, dtype, self.window)
        self.cfgs = [sweep.settings(i) for i in range(len(sweep))]
        self.ctl = [spec_fc.FullCarControl.from_config(c) for c in self.cfgs]
        self.n_ref_max = max(self.n_ref(i) for i in range(len(sweep)))
        self.n_taps_max = max(c.n_taps for c in self.ctl)
        self._desired_cache: dict = {}
        self._floor_cache: dict = {}
        self._id = None
        self._results = None

    # ---- signals
    def desired(self, i: int) -> np.ndarray:
        """``(n, 8)`` [G] float64: the full car's (zoh, no delay) response to configuration ``i``'s road."""
        cfg, fc = self.cfgs[i], self.ctl[i]
        road = spec_fc.road_of(cfg["control"]["desired"], fc.n_samples / self.fs, cfg["seed"])
        key = (road, freeze(cfg["plant"]))
        if key not in self._desired_cache:
            params = signals_np.full_car_params(_plant_spec(cfg["plant"]))
            self._desired_cache = {key: signals_np.road_response(road, params, self.fs, "zoh")}  # one at a time
        return self._desired_cache[key]

    def models(self, i: int) -> np.ndarray:
        """``(8, 4, L)`` the models identified for configuration ``i`` [G per m/s]."""
        return self._id["weights"][self.item_of[i]][..., : self.id_runner.items[self.item_of[i]][0].n_taps]

    def setup(self, i: int) -> fxlms_multi.MultiSetup:
        """Configuration ``i``'s :func:`qcar_jax.fxlms_multi.setup` with its per-channel steps."""
        fc, cfg, dt = self.ctl[i], self.cfgs[i], self.dtype
        desired, models = self.desired(i), self.models(i)
        mats = _rig(freeze(cfg["plant"]), self.fs)
        dss = _plant.StateSpace(*(jnp.asarray(m, dt) for m in mats), 1.0 / self.fs)
        w0 = None
        if fc.init == "wiener":
            w0 = wiener_multi.warm_start(models, desired, fc.n_taps, fc.delay, reference=fc.reference,
                                         error_channels=fc.error_channels)
        s = fxlms_multi.setup(jnp.asarray(desired, dt), dss, jnp.asarray(models, dt), fc.n_taps, fc.delay, mu_normalized=1.0,
                              reference=fc.reference, error_channels=fc.error_channels, leakage=fc.leakage,
                              drive_limit=fc.drive_limit, dac_delay=fc.dac_delay, variant=fc.variant,
                              w0=None if w0 is None else jnp.asarray(w0, dt), dtype=dt)
        p_f = np.asarray(s.filtered_reference_power, float)
        mun = self.channel_mu_normalized(i, s)
        return s._replace(params=s.params._replace(mu=jnp.asarray(stepsize.raw_step(mun, fc.n_taps, p_f), dt)))

    def channel_mu_normalized(self, i: int, s: fxlms_multi.MultiSetup) -> np.ndarray:
        """Configuration ``i``'s unit-free μ_n per error channel (``s.error_channels`` order): the
        mapping's, or the relative rule of a number (:func:`qcar_jax.spec.stepsize.relative_error_steps`)."""
        fc, desired = self.ctl[i], self.desired(i)
        err = list(s.error_channels)
        if isinstance(fc.mu_normalized, dict):
            return np.array([fc.mu_normalized[OUTPUTS[o]] for o in err])
        p_f = np.asarray(s.filtered_reference_power, float)
        return stepsize.relative_error_steps(float(fc.mu_normalized), p_f, np.mean(desired[:, err] ** 2, axis=0))

    def write_extra(self, out_dir: str, best_i: int | None, trace: dict | None, metrics: dict) -> list[str]:
        """The selected configuration as the multi-channel rig's ``best.yaml`` + ``best_models.npz`` +
        ``best_controller.npz`` (:func:`qcar_jax.spec.rig_settings.full_car_best`: the identified
        models, the final controller as ``init: file``, μ_n per error channel and the powers it was
        tuned at). None where the rig runner cannot run the configuration (a note says why)."""
        from qcar_jax.spec.rig_settings import full_car_best

        if best_i is None or trace is None:
            return []
        fc = self.ctl[best_i]
        if fc.variant not in ("fxlms", "modified") or fc.mu_schedule not in (None, "constant"):
            self.notes.append(f"no best.yaml: the multi-channel rig runner runs control.variant fxlms | modified without "
                              f"control.mu_schedule (selected: {fc.variant}, schedule {fc.mu_schedule})")
            return []
        s = self.setup(best_i)
        err = [OUTPUTS[o] for o in s.error_channels]
        p_f = np.asarray(s.filtered_reference_power, float)
        desired_power = np.mean(self.desired(best_i)[:, list(s.error_channels)] ** 2, axis=0)
        full_car_best(
            out_dir, models=trace["models"], n_taps=fc.n_taps, delay=fc.delay,
            mu_normalized=dict(zip(err, self.channel_mu_normalized(best_i, s).tolist())), fs=self.fs, variant=fc.variant,
            reference=_plain_list(fc.reference), error_channels=err, leakage=fc.leakage, weights=np.asarray(trace["weights"], float),
            drive_limit=fc.drive_limit,
            tuned_at={"filtered_reference_power": dict(zip(err, p_f.tolist())), "desired_power": dict(zip(err, desired_power.tolist()))},
            metrics={k: float(v) for k, v in metrics.items() if k.startswith("rms_error_pct") and v is not None and np.isfinite(v)},
            provenance={"sweep": self.sweep.source or self.sweep.name})
        return ["best.yaml", MODELS_FILE, MULTI_CONTROLLER_FILE]

    # ---- phases
    def phases(self) -> list[Phase]:
        items = self.id_runner.items
        id_work = float(sum(it[0].n_samples for it in items))
        return [Phase("identification", len(items), id_work, self.id_runner.batches, self._id_done),
                Phase("control", len(self.sweep), float(sum(c.n_samples for c in self.ctl)), self._batches, self._done)]

    def _id_done(self, results: dict) -> None:
        self._id = {k: np.asarray(v) for k, v in results.items()}

    def n_ref(self, i: int) -> int:
        return channels.reference_mix(self.ctl[i].reference, OUTPUTS).shape[1]

    def static_key(self, i: int) -> tuple:
        fc, cfg = self.ctl[i], self.cfgs[i]
        return (fc.variant, fc.n_taps, fc.dac_delay, fc.n_samples, freeze(fc.reference), freeze(fc.error_channels),
                freeze(fc.mu_schedule), self.id_runner.items[self.item_of[i]][0].n_taps, freeze(cfg["plant"]))

    def _batches(self) -> list[Batch]:
        keyed: dict = {}
        for i in range(len(self.sweep)):
            keyed.setdefault(self.static_key(i), []).append(i)
        out = []
        width = jnp.zeros((), self.dtype).dtype.itemsize
        for rows in keyed.values():
            fc = self.ctl[rows[0]]
            n_e, n_ref = len(fc.error_index()), self.n_ref(rows[0])
            n = fc.n_samples
            cfg_bytes = width * n * (2 * n_e * len(CORNERS) * n_ref + 4 * len(OUTPUTS) + n_ref) + 8 * n * 3 * len(OUTPUTS)
            out.append(Batch(f"full car control {fc.variant} N={fc.n_taps} n={n}", np.asarray(rows), np.arange(len(rows)), n,
                             int(cfg_bytes), 0, self._run, kernel="scan"))
        return out

    def _run(self, jobs: np.ndarray, g_max: int, on_segment) -> dict:
        fc = self.ctl[int(jobs[0])]
        setups = [self.setup(int(i)) for i in jobs]
        fn = _vmapped_control(fc.variant, schedule_fn(fc.mu_schedule, self.fs))
        final, outs = fn(_stack([s.state for s in setups]), _stack([s.inputs for s in setups]),
                         _stack([s.params for s in setups]))
        err = np.asarray(outs.error, float)
        res = {k: [] for k in ("mu_normalized",)}
        names = [f"{c}:{o}" for c in range(len(jobs)) for o in OUTPUTS]  # every configuration's channels at once
        m = fxlms_multi.channel_metrics(_columns(err), _columns(np.stack([np.asarray(s.inputs.desired_delayed, float)
                                                                          for s in setups])),
                                        names, fs=self.fs, window=self.window, **self._conv_kw())
        for key, family in (("pct", "rms_error_pct"), ("db", "db_reduction"), ("conv", "convergence_time_s"), ("div", "diverged")):
            res[key] = [[m[f"{family}_{c}:{o}"] for o in OUTPUTS] for c in range(len(jobs))]
        for c, s in enumerate(setups):
            mun = np.full(len(OUTPUTS), np.nan)
            mun[list(s.error_channels)] = np.asarray(stepsize.normalized_step(s.params.mu, fc.n_taps, s.filtered_reference_power))
            res["mu_normalized"].append(mun)
        out = {k: np.asarray(v) for k, v in res.items()}
        w = np.asarray(final.weights, float)  # padded to the sweep's largest (n_ref, N): batches share the arrays
        out["weights"] = np.zeros(w.shape[:2] + (self.n_ref_max, self.n_taps_max))
        out["weights"][:, :, : w.shape[2], : w.shape[3]] = w
        on_segment(1, 1)
        return out

    def _conv_kw(self) -> dict:
        w = self.engine.convergence_window_s
        return {} if w is None else {"convergence_window_s": float(w)}

    def _done(self, results: dict) -> None:
        self._results = {k: np.asarray(v) for k, v in results.items()}

    def floor(self, i: int) -> np.ndarray:
        """``(8,)`` [%] the multi-channel Wiener floor of configuration ``i``'s size on the true rig."""
        fc, cfg = self.ctl[i], self.cfgs[i]
        road = spec_fc.road_of(cfg["control"]["desired"], fc.n_samples / self.fs, cfg["seed"])
        key = (road, freeze(cfg["plant"]), fc.n_taps, fc.delay, fc.dac_delay, freeze(fc.reference), freeze(fc.error_channels))
        if key not in self._floor_cache:
            fl = wiener_multi.floor(self.desired(i), fc.n_taps, fc.delay, plant=_rig(freeze(cfg["plant"]), self.fs),
                                    dac_delay=fc.dac_delay, window=self.window, reference=fc.reference,
                                    error_channels=fc.error_channels)
            self._floor_cache[key] = np.asarray(fl.rms_error_pct, float)
        return self._floor_cache[key]

    def rows(self) -> dict[str, np.ndarray]:
        r = self._results
        rows: dict[str, np.ndarray] = {}
        _per_channel(rows, "mu_normalized", r["mu_normalized"])
        _per_channel(rows, "rms_error_pct", r["pct"])
        _per_channel(rows, "db_reduction", r["db"])
        _per_channel(rows, "convergence_time_s", r["conv"])
        _per_channel(rows, "diverged", r["div"].astype(bool))
        floors = np.stack([self.floor(i) for i in range(len(self.sweep))])
        _per_channel(rows, "wiener_rms_error_pct", floors)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = r["pct"] / floors
        _per_channel(rows, "wiener_ratio", ratio)
        err = np.zeros((len(self.sweep), len(OUTPUTS)), bool)  # the worst over the error channels (those adapted)
        for i, fc in enumerate(self.ctl):
            err[i, list(fc.error_index())] = True

        def worst(x, sign=1.0):  # (NaN when an error channel's value is not finite)
            v = sign * np.asarray(x, float)
            ok = np.all(np.isfinite(v) | ~err, axis=1)
            return sign * np.where(ok, np.max(np.where(err, v, -np.inf), axis=1), np.nan)

        rows["rms_error_pct_max"] = worst(r["pct"])
        rows["wiener_rms_error_pct_max"] = worst(floors)
        rows["wiener_ratio_max"] = worst(ratio)
        rows["convergence_time_s_max"] = worst(r["conv"])
        rows["db_reduction_min"] = worst(r["db"], -1.0)
        idr = {k: v[self.item_of] for k, v in self._id.items()}
        rows["id_rms_error_pct_max"] = _nanmax(idr["validation"], axis=1)
        rows["id_rms_error_pct_max_path"] = _nanmax(idr["per_path"].reshape(len(self.sweep), -1), axis=1)
        rows["diverged"] = r["div"].any(axis=1) | idr["diverged"].astype(bool)
        return rows

    def trace(self, i: int) -> dict:
        """Configuration ``i``: its settings, identified models ``(8, 4, L)`` and final controller
        ``(4, n_ref, N)`` (for a multi-channel ``best.yaml``; none is written yet)."""
        w = self._results["weights"][i][:, : self.n_ref(i), : self.ctl[i].n_taps]
        return {"kind": "full_car_control", "settings": self.sweep.settings(i), "models": self.models(i), "weights": w}


# --------------------------------------------------------------------------- twr
class FullCarTwrStage(_Base):
    """``stage: twr`` on the full car (see the module docstring)."""

    name = "twr"

    def __init__(self, sweep: Sweep, dtype, tap_strategy: str | None = None):
        super().__init__(sweep, dtype)
        self.cfgs = [sweep.settings(i) for i in range(len(sweep))]
        self.n = [round((c["duration_s"] if c["duration_s"] is not None else 600.0) * self.fs) for c in self.cfgs]
        self.n_iter_max = max(c["twr"]["n_iter"] for c in self.cfgs)
        self._desired_cache: dict = {}
        self._results = None

    def desired(self, i: int) -> np.ndarray:
        """``(n, 8)`` [G] float64: the full car's (zoh) response to configuration ``i``'s road."""
        cfg = self.cfgs[i]
        road = spec_fc.road_of(cfg["control"]["desired"], self.n[i] / self.fs, cfg["seed"])
        key = (road, freeze(cfg["plant"]))
        if key not in self._desired_cache:
            params = signals_np.full_car_params(_plant_spec(cfg["plant"]))
            self._desired_cache = {key: signals_np.road_response(road, params, self.fs, "zoh")}
        return self._desired_cache[key]

    def static_key(self, i: int) -> tuple:
        t = self.cfgs[i]["twr"]
        return (t["nperseg"], t["noverlap"], freeze(t["window"]), t["n_iter"], round(t["id_duration_s"] * self.fs),
                freeze(t["excitation"]["filters"]), t["min_coherence"] > 0, self.n[i], freeze(self.cfgs[i]["plant"]))

    def phases(self) -> list[Phase]:
        work = float(sum(n * (c["twr"]["n_iter"] + 1) for n, c in zip(self.n, self.cfgs)))
        return [Phase("twr", len(self.sweep), work, self._batches, self._done)]

    def _batches(self) -> list[Batch]:
        keyed: dict = {}
        for i in range(len(self.sweep)):
            keyed.setdefault(self.static_key(i), []).append(i)
        out = []
        for key, rows in keyed.items():
            n, nperseg = self.n[rows[0]], key[0]
            cfg_bytes = 8 * (n * 40 + key[4] * 12 + nperseg * 32 * 4)
            out.append(Batch(f"full car twr n_iter={key[3]} nperseg={nperseg} n={n}", np.asarray(rows), np.arange(len(rows)),
                             n * (key[3] + 1), int(cfg_bytes), 0, self._run, kernel="twr"))
        return out

    def _run(self, jobs: np.ndarray, g_max: int, on_segment) -> dict:
        from qcar_jax import signals

        i0 = int(jobs[0])
        t0, dt = self.cfgs[i0]["twr"], self.dtype
        mats = _rig(freeze(self.cfgs[i0]["plant"]), self.fs)
        dss = _plant.StateSpace(*(jnp.asarray(m, dt) for m in mats), 1.0 / self.fs)
        sos = jnp.asarray(signals.cascade_sos(list(t0["excitation"]["filters"]), self.fs), dt)
        n_id, nperseg, n_iter = round(t0["id_duration_s"] * self.fs), int(t0["nperseg"]), int(t0["n_iter"])
        window = min(self.window, self.n[i0])
        use_coh = t0["min_coherence"] > 0

        def one(key, desired, weights, rms, noise, alpha, reg, rcond, gain, band, taper, min_coh, lim):
            est, _, _ = twr_multi.identify_frf(key, dss, n_id, sos, rms, nperseg, t0["noverlap"], t0["window"], noise_rms=noise)
            g = twr_multi.inverse_gain(est.frf, est.freqs_hz, weights=weights, band_hz=band, regularization=reg, rcond=rcond,
                                       taper_hz=taper, coherence=est.coherence if use_coh else None, min_coherence=min_coh)
            return twr_multi.iterate(dss, desired, twr_multi.inverse_kernel(g, nperseg), alpha=alpha, n_iter=n_iter,
                                     initial_gain=gain, drive_limit=lim, window=window)

        def col(f):
            return jnp.asarray(np.array([f(self.cfgs[int(j)]["twr"], int(j)) for j in jobs], float), dt)

        desired = np.stack([self.desired(int(j)) for j in jobs])
        seeds = [int(self.cfgs[int(j)]["seed"] if self.cfgs[int(j)]["twr"]["seed"] is None else self.cfgs[int(j)]["twr"]["seed"])
                 for j in jobs]
        res = jax.jit(jax.vmap(one))(
            jnp.stack([jax.random.PRNGKey(s) for s in seeds]), jnp.asarray(desired, dt),
            jnp.asarray(np.stack([twr_multi.relative_output_weights(d) for d in desired]), dt),
            col(lambda t, j: t["excitation"]["rms"]), col(lambda t, j: t["noise_rms"]), col(lambda t, j: t["alpha"]),
            col(lambda t, j: t["regularization"]), col(lambda t, j: t["rcond"]), col(lambda t, j: t["initial_gain"]),
            col(lambda t, j: t["band_hz"]), col(lambda t, j: t["taper_hz"]), col(lambda t, j: t["min_coherence"]),
            col(lambda t, j: np.inf if t["drive_limit"] is None else t["drive_limit"]))
        on_segment(1, 1)
        pct = np.full((len(jobs), self.n_iter_max, len(OUTPUTS)), np.nan)  # batches of other n_iter share the array
        pct[:, :n_iter] = np.asarray(res.rms_error_pct, float)
        return {"pct": pct, "diverged": np.asarray(res.diverged, bool)}

    def _done(self, results: dict) -> None:
        self._results = {k: np.asarray(v) for k, v in results.items()}

    def rows(self) -> dict[str, np.ndarray]:
        n_cfg = len(self.sweep)
        n_iter = np.array([c["twr"]["n_iter"] for c in self.cfgs])
        k_max = int(n_iter.max())
        pct = np.full((n_cfg, k_max, len(OUTPUTS)), np.nan)
        for i in range(n_cfg):  # (a batch's playbacks: its own n_iter; NaN beyond)
            pct[i, : n_iter[i]] = self._results["pct"][i][: n_iter[i]]
        last = pct[np.arange(n_cfg), n_iter - 1]
        rows: dict[str, np.ndarray] = {}
        _per_channel(rows, "rms_error_pct", last)
        with np.errstate(divide="ignore", invalid="ignore"):
            db = -20.0 * np.log10(last / 100.0)
        _per_channel(rows, "db_reduction", db)
        for k in range(k_max):
            _per_channel(rows, "rms_error_pct", pct[:, k], suffix=f"_playback_{k + 1}")
        rows["rms_error_pct_max"] = _nanmax(last, axis=1)
        rows["db_reduction_min"] = -_nanmax(-db, axis=1)
        rows["rig_time_s"] = np.array([c["twr"]["id_duration_s"] + c["twr"]["n_iter"] * (n / self.fs + c["twr"]["overhead_s_per_iteration"])
                                       for c, n in zip(self.cfgs, self.n)])
        rows["n_iter"] = n_iter
        rows["convergence_time_s_max"] = np.full(n_cfg, np.nan)
        rows["diverged"] = self._results["diverged"].astype(bool)
        return rows

    def trace(self, i: int) -> dict:
        """Configuration ``i``: its settings (no best_twr.yaml / best_drive.npy for the full car yet)."""
        return {"kind": "full_car_twr", "settings": self.sweep.settings(i)}
