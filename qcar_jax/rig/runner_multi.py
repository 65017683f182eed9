"""The multi-channel rig runner: N command channels (actuators), M measurement channels
(accelerometers) — the full car's four pans and eight accelerometers (issue #19).

idle → hold → control → ramp-down → stopped, one sample at a time, from a
``qcar-rig-settings-multi/1`` file (:class:`qcar_jax.spec.rig_settings.MultiRigSettings`) and
its ``best_models.npz`` ``(M, N, L)``. Plain numpy (no JAX). What differs from the one-actuator
runner (:mod:`qcar_jax.rig.runner`, unchanged):

* **no identification on the rig**: the models come from the settings' ``best_models.npz``
  (identified off-line, or by the sweep); the filtered-reference powers P_f,o, hence the raw
  steps ``μ_o = μ_n,o / (N · P_f,o)``, are computed from the desired record through those models
  before the backend opens (:meth:`MultiRunner.plan`);
* per sample: read M channels, :func:`qcar_jax.rig.fxlms_multi.command` (N drives),
  per-actuator leaky integrator and stroke / velocity limits, write N displacements, then
  :func:`~qcar_jax.rig.fxlms_multi.adapt`;
* the actuator chain, the limits and the faults are **per actuator / per channel**, the state is
  one: a fault on any channel — a non-finite or over-range accelerometer, a diverging error
  channel, sustained clipping of one actuator, lost samples, a non-finite drive — starts the
  ramp-down of **all** actuators together, each faded from where it is by the same raised
  cosine over ``ramp_down_s`` (velocity-limited per actuator). So do SIGINT / SIGTERM / SIGHUP
  and, after any exception in the loop, the error ramp (on the backend's clock, each backend or
  log call tried once per sample), as in the one-actuator runner. The log keeps every sample.

Actuator reality as :mod:`qcar_jax.rig.runner`: drive [m/s] → ``x_k = λ x_{k−1} + v_k/fs``,
limited to ±stroke and ±velocity·dt per sample (anti-windup), per actuator; limits from the
settings' ``limits`` (per actuator) or, where null, the run's :class:`~qcar_jax.rig.runner.RigOptions`.

Backends (:mod:`qcar_jax.rig.backends`): ``read() -> (seq, y (M,)) | None``,
``write(displacements (N,))`` — :class:`~qcar_jax.rig.backends.MultiSimBackend`,
:class:`~qcar_jax.rig.backends.MultiUDPBackend`, :class:`~qcar_jax.rig.backends.MultiDAQmxBackend`.

Log columns (:func:`log_columns`): ``seq, t_s, state``, then per measurement channel c
``c_g``, ``target_c_g`` (d_{k−Δ}), ``error_c_g``; per command channel a ``drive_a_m_s``,
``displacement_a_m``, ``clip_a`` (bits as :data:`qcar_jax.rig.runner.CLIP_STROKE` …); then
``lost, compute_us, latency_us, write_us, wall_s``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import time

import numpy as np

from qcar_jax.common.io import short_repr
from qcar_jax.rig import fxlms_multi
from qcar_jax.rig.log import STATES, LogWriter
from qcar_jax.rig.runner import (
    CLIP_DRIVE,
    CLIP_STROKE,
    CLIP_VELOCITY,
    CONTROL,
    FAULTS,
    HOLD,
    IDLE,
    MAX_RUN_SAMPLES,
    MIN_DESIRED_S,
    RAMP_DOWN,
    STOPPED,
    RigError,
    RigOptions,
    stop_signals_caught,
)
from qcar_jax.spec.rig_settings import MultiRigSettings

__all__ = ["MultiPlan", "MultiRunner", "log_columns", "filtered_reference_power"]


def log_columns(measurements, commands) -> tuple[str, ...]:
    """The multi-channel log's columns (the module docstring)."""
    cols = ["seq", "t_s", "state"]
    cols += [f"{c}_g" for c in measurements]
    cols += [f"target_{c}_g" for c in measurements]
    cols += [f"error_{c}_g" for c in measurements]
    cols += [f"drive_{a}_m_s" for a in commands]
    cols += [f"displacement_{a}_m" for a in commands]
    cols += [f"clip_{a}" for a in commands]
    cols += ["lost", "compute_us", "latency_us", "write_us", "wall_s"]
    return tuple(cols)


def filtered_reference_power(models, r, error_index) -> np.ndarray:
    """``P_f,o = Σ_{i,r} mean(f_o,i,r²)`` ``(n_e,)``, ``f_o,i,r = ĥ_oi ∗ r_r`` (causal, zero initial
    state) for ``models (M, N, L)`` and references ``r (n, n_ref)`` (as :func:`qcar_jax.fxlms_multi.filtered_reference_power`)."""
    import scipy.signal

    n = r.shape[0]
    out = np.zeros(len(error_index))
    for j, o in enumerate(error_index):
        for i in range(models.shape[1]):
            f = scipy.signal.fftconvolve(r, models[o, i][:, None], axes=0)[:n]
            out[j] += float(np.sum(np.mean(f**2, axis=0)))
    return out


@dataclasses.dataclass
class MultiPlan:
    """The signals and constants of a run, fixed before it starts.

    ``desired (n_c, M)`` G as played (ramp-in included); ``reference (n_c, n_ref)``;
    ``mu (n_e,)`` raw steps; ``filtered_reference_power (n_e,)``; ``desired_power (M,)`` of the
    record; ``models (M, N, L)``; ``w0 (N, n_ref, n_taps)`` or None; per actuator ``stroke_m``,
    ``velocity_m_s``, ``drive_limit`` (None: none) ``(N,)``."""

    fs: float
    n_idle: int
    n_hold: int
    n_control: int
    n_ramp_down: int
    n_stopped: int
    desired: np.ndarray
    reference: np.ndarray
    mu: np.ndarray
    filtered_reference_power: np.ndarray
    desired_power: np.ndarray
    models: np.ndarray
    w0: np.ndarray | None
    stroke_m: np.ndarray
    velocity_m_s: np.ndarray
    drive_limit: np.ndarray | None


def _ramp_in(n: int, n_ramp: int) -> np.ndarray:
    env = np.ones(n)
    m = min(n_ramp, n)
    if m > 0:
        env[:m] = 0.5 * (1.0 - np.cos(np.pi * (np.arange(m) + 1) / (m + 1)))
    return env


class MultiRunner:
    """Drive one multi-channel rig run (see the module docstring).

    Args:
      settings: :class:`~qcar_jax.spec.rig_settings.MultiRigSettings` or its mapping / file.
      backend: a multi-channel backend (``read() -> (seq, y (M,))``, ``write(x (N,))``).
      desired: ``(n, M)`` desired responses [G], one column per measurement channel.
      models: ``(M, N, L)`` identified paths (``best_models.npz``; L = identification.n_taps).
      options: :class:`~qcar_jax.rig.runner.RigOptions` (the identification fields are unused).
      log_path: the sample log (None: a temporary file, removed after the summary).
      init_weights: ``(N, n_ref, n_taps)`` for ``control.init: file``.
    """

    def __init__(self, settings, backend, desired, models, options: RigOptions | None = None, log_path=None,
                 log_header: dict | None = None, init_weights=None):
        self.spec = MultiRigSettings.from_rig(settings)
        self.settings = self.spec.to_rig()
        self.backend = backend
        self.options = options or RigOptions()
        self.log_path = None if log_path is None else os.fspath(log_path)
        self.log_header = log_header or {}
        fs = float(self.spec.fs)
        bfs = float(getattr(backend, "fs", fs))
        if abs(bfs - fs) > 1e-9 * fs:
            raise ValueError(f"fs: the settings say {fs:g} Hz but the backend runs at {bfs:g} Hz")
        self.plan = self._make_plan(np.asarray(desired, dtype=float), models, init_weights)
        self._stop_signal = None

    # ------------------------------------------------------------------ planning
    def _make_plan(self, desired, models, init_weights) -> MultiPlan:
        sp, o = self.spec, self.options
        fs = float(sp.fs)
        M, N = len(sp.measurements), len(sp.commands)
        if desired.ndim != 2 or desired.shape[1] != M or desired.shape[0] < 1:
            raise ValueError(f"desired must have shape (n, {M}) (one column per measurement channel {list(sp.measurements)}) in G, got {desired.shape}")
        if not np.all(np.isfinite(desired)):
            raise ValueError("desired contains non-finite values")
        n_min = max(sp.n_taps + sp.delay, int(math.ceil(MIN_DESIRED_S * fs)))
        if desired.shape[0] < n_min:
            raise ValueError(f"desired: {desired.shape[0]} samples is too short; at least {n_min} (control.n_taps + control.delay and {MIN_DESIRED_S:g} s)")
        if not np.any(desired):
            raise ValueError("desired: the signal is all zeros")
        models = np.array(models, dtype=float)
        if models.shape != (M, N, sp.id_n_taps):
            raise ValueError(f"models must have shape ({M}, {N}, identification.n_taps={sp.id_n_taps}), got {models.shape}")
        n_c = int(round((o.control_duration_s if o.control_duration_s is not None else desired.shape[0] / fs) * fs))
        if not 1 <= n_c <= MAX_RUN_SAMPLES:
            raise ValueError(f"control duration (--duration, default the desired signal's length) is {n_c} samples; 1 to {MAX_RUN_SAMPLES}")
        mix = sp.reference_mix
        reps = -(-n_c // desired.shape[0])
        played = np.tile(desired, (reps, 1))[:n_c] * _ramp_in(n_c, int(round(o.ramp_s * fs)))[:, None]
        ref = played @ mix
        err = sp.error_index
        p_f = filtered_reference_power(models, desired @ mix, err)  # the record through the models
        if np.any(p_f <= 0):
            raise ValueError("models: a filtered reference has zero power (models of zeros?); no step can be set")
        w0 = None
        if sp.init == "file":
            shape = (N, mix.shape[1], sp.n_taps)
            if init_weights is None:
                raise ValueError("control.init_file: init: file needs the controller's weights (qcar rig loads control.init_file)")
            w0 = np.array(init_weights, dtype=float)
            if w0.shape != shape or not np.all(np.isfinite(w0)):
                raise ValueError(f"control.init_file: the weights must be finite, of shape {shape}, got {w0.shape}")
        elif init_weights is not None:
            raise ValueError(f"control.init: init_weights are for init: file (init is {sp.init!r})")

        def per_act(v, default):
            return np.full(N, float(default)) if v is None else np.asarray(v, float)

        return MultiPlan(
            fs=fs, n_idle=int(round(o.idle_s * fs)), n_hold=max(1, int(round(o.hold_s * fs))), n_control=n_c,
            n_ramp_down=max(1, int(round(o.ramp_down_s * fs))), n_stopped=max(1, int(round(o.stopped_s * fs))),
            desired=played, reference=np.ascontiguousarray(ref), mu=sp.raw_steps(p_f), filtered_reference_power=p_f,
            desired_power=np.mean(desired**2, axis=0), models=models, w0=w0,
            stroke_m=per_act(sp.stroke_m, o.stroke_m), velocity_m_s=per_act(sp.velocity_m_s, o.velocity_limit_m_s),
            drive_limit=None if sp.drive_limit is None else np.asarray(sp.drive_limit, float))

    # ------------------------------------------------------------------ signals
    def request_stop(self, signum=signal.SIGINT) -> None:
        """Ask for an orderly ramp-down of every actuator (what SIGINT / SIGTERM / SIGHUP do)."""
        self._stop_signal = signum

    def _on_signal(self, signum, frame):
        self._stop_signal = signum

    # ------------------------------------------------------------------ the run
    def run(self) -> dict:
        """Run to the end (or a fault / signal / error); returns the summary dict (an error: a
        one-line :class:`~qcar_jax.rig.runner.RigError` after the ramp to zero, with the summary)."""
        self.faults: list[dict] = []
        self.stop_reason = None
        self.notes: list[str] = []
        self.error = None
        self.weights_at_fault = None  # (n_act, n_ref, n_taps) at the first fault in control
        loop = _MultiLoop(self)
        writer, log_path = self._open_backend_and_log()
        error = None
        with stop_signals_caught(self._on_signal):
            loop.t0_wall = time.perf_counter()
            try:
                loop.run(writer)
            except BaseException as exc:  # whatever failed, every actuator comes back to zero from where it is
                error = exc
                self.stop_reason = "error"
                self.error = {"state": STATES[loop.state], "seq": loop.last_seq, "t_s": loop.last_seq / self.plan.fs,
                              "command_m": loop.cmd.tolist(), "exception": type(exc).__name__,
                              "detail": " ".join(str(exc).split())[:200]}
                loop.ramp_after_error(writer)
            finally:
                self._close_after_run(writer, error, loop.counts)
        self.counts = loop.counts
        self.controller = None if loop.fx is None else fxlms_multi.weights_matrix(loop.fx.weights)
        self._compute = np.asarray(loop.compute)
        self._cpu = np.asarray(loop.cpu)
        self._cpu_states = np.asarray(loop.states_log[: len(loop.cpu)], dtype=np.int8)
        self._latency = np.asarray(loop.latency)
        self._states = np.asarray(loop.states_log, dtype=np.int8)
        wall_s = time.perf_counter() - loop.t0_wall
        if error is not None:
            if not isinstance(error, Exception):
                raise error
            e = self.error
            where = f"log {self.log_path}" if self.log_path is not None else "no log kept"
            msg = (f"stopped by an error in state {e['state']} at t = {e['t_s']:.3f} s: {e['exception']}: {e['detail']}; "
                   f"every actuator was ramped to zero from where it was ({where})")
            try:
                summary = self._finish(self._summary(wall_s), log_path)
                summary["error"] = e
            except Exception:  # noqa: BLE001 - the run is over and logged
                summary = None
            raise RigError(msg, summary) from error
        return self._finish(self._summary(wall_s), log_path)

    def _open_backend_and_log(self):
        pl, sp = self.plan, self.spec
        self.backend.open()
        try:
            if self.log_path is None:
                import tempfile

                fd, log_path = tempfile.mkstemp(prefix="qcar-rig-", suffix=".log")
                os.close(fd)
                os.remove(log_path)
            else:
                log_path = self.log_path
            header = {"fs": pl.fs, "settings": self.settings, "options": dataclasses.asdict(self.options),
                      "backend": type(self.backend).__name__, "measurements": list(sp.measurements),
                      "commands": list(sp.commands),
                      "plan": {"n_idle": pl.n_idle, "n_hold": pl.n_hold, "n_control": pl.n_control, "n_ramp_down": pl.n_ramp_down},
                      "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **self.log_header}
            writer = LogWriter(log_path, header, columns=log_columns(sp.measurements, sp.commands))
        except BaseException:
            self.backend.close()
            raise
        return writer, log_path

    def _close_after_run(self, writer, error, counts) -> None:
        def end_record():
            end = {"stop_reason": self.stop_reason or "completed", "faults": self.faults, "counts": counts, "rows": writer.rows_written}
            if error is not None:
                end["error"] = self.error
            writer.close(end)

        for what, step in (("closing the backend", self.backend.close), ("writing the log", writer.flush), ("writing the end record", end_record)):
            try:
                step()
            except Exception as exc:  # noqa: BLE001
                if error is None:
                    raise
                self.error.setdefault("also", []).append(f"{what}: {type(exc).__name__}: {short_repr(str(exc), 120)}")

    def _summary(self, wall_s: float) -> dict:
        from qcar_jax.rig.summary import percentiles

        pl, sp = self.plan, self.spec
        fault_counts = {k: 0 for k in FAULTS}
        for f in self.faults:
            fault_counts[f["reason"]] = fault_counts.get(f["reason"], 0) + 1
        err_names = [sp.measurements[i] for i in sp.error_index]
        return {
            "stop_reason": self.stop_reason or "completed",
            "faults": self.faults,
            "fault_counts": fault_counts,
            "notes": self.notes,
            "channels": {"commands": list(sp.commands), "measurements": list(sp.measurements), "error_channels": err_names},
            "mu": {"raw": dict(zip(err_names, pl.mu.tolist())), "normalized": dict(zip(err_names, sp.mu_normalized))},
            "powers": {"filtered_reference_power": dict(zip(err_names, pl.filtered_reference_power.tolist())),
                       "desired_power": dict(zip(sp.measurements, pl.desired_power.tolist())),
                       "tuned_at": self.settings.get("tuned_at")},
            "limits": {"stroke_m": dict(zip(sp.commands, pl.stroke_m.tolist())),
                       "velocity_m_s": dict(zip(sp.commands, pl.velocity_m_s.tolist())),
                       "drive_m_s": None if pl.drive_limit is None else dict(zip(sp.commands, pl.drive_limit.tolist()))},
            "timing": {"period_us": 1e6 / pl.fs, "compute_us": percentiles(self._compute), "latency_us": percentiles(self._latency),
                       "compute_us_by_state": {STATES[s]: percentiles(self._compute[self._states == s])
                                               for s in (HOLD, CONTROL) if np.any(self._states == s)},
                       "cpu_us_control": percentiles(self._cpu[self._cpu_states == CONTROL]),
                       "deadline_misses": self.counts["deadline_misses"], "wall_s": wall_s},
            "counts": self.counts,
            "backend": self.backend.stats(),
        }

    def _finish(self, summary: dict, log_path: str) -> dict:
        from qcar_jax.rig.log import read_log
        from qcar_jax.rig.summary import multi_control_metrics

        log = read_log(log_path)
        summary["metrics"] = {"control": multi_control_metrics(log, self.options.rms_window)}
        if self.log_path is None:
            os.remove(log_path)
        else:
            summary["log"] = log_path
        return summary


class _MultiLoop:
    """One run of :class:`MultiRunner`, sample by sample (fields readable after an exception).

    The control state has a short path (:meth:`fast_drives`, :meth:`fast_adapt_and_watch`): the
    drives are computed, integrated and checked against every bound at once — accelerometers
    inside their range and finite, drives inside the drive limit, displacements inside the
    stroke, steps inside the velocity limit, in one vector ``|z| ≤ z_lim`` — and, when all hold,
    the sample needs none of the limiting, clipping or fault logic, so it runs in a few
    preallocated in-place numpy calls (no allocation). Whenever one bound fails, the sample goes
    through the general path (:meth:`check_sensors`, :meth:`drive_source`, :meth:`limit_command`,
    :meth:`adapt_and_watch`) with the drives already computed: the same numbers and the same
    faults as every other state's samples."""

    def __init__(self, runner: MultiRunner):
        o, pl, sp = runner.options, runner.plan, runner.spec
        self.runner, self.options, self.plan, self.backend = runner, o, pl, runner.backend
        self.dt = dt = 1.0 / pl.fs
        self.M, self.N = M, N = len(sp.measurements), len(sp.commands)
        self.meas, self.cmds = sp.measurements, sp.commands
        self.err_idx = np.asarray(sp.error_index, dtype=np.intp)
        self.lam = math.exp(-2.0 * math.pi * o.drift_corner_hz * dt)
        self.stroke = pl.stroke_m
        self.dx_max = pl.velocity_m_s * dt
        self.arange = o.accel_range_g
        g = 0.5 * (1.0 + np.cos(np.pi * (np.arange(pl.n_ramp_down) + 1) / pl.n_ramp_down))
        g[-1] = 0.0
        self.rd_gain = g
        self.delay = sp.delay
        self.leak = sp.leakage
        self.max_burst = int(o.max_lost_burst)
        self.period_ns = int(round(1e9 * dt))
        self.counts = {"samples": 0, "lost": 0, "lost_bursts": 0, "silences": 0, "clipped_stroke": 0, "clipped_velocity": 0,
                       "clipped_drive": 0, "deadline_misses": 0}
        self.clipped_by_actuator = {a: 0 for a in self.cmds}
        self.counts["clipped_by_actuator"] = self.clipped_by_actuator
        self.state, self.state_start, self.end_of_state = IDLE, 0, pl.n_idle
        self.fx = None
        self.adapting = True
        self.ramp_from = None
        self.src_start = 0
        self.ramp_j = 0
        self.x_int = np.zeros(N)
        self.cmd = np.zeros(N)
        self.zero_m = np.zeros(M)
        self.last_seq = -1
        self.seq0 = None
        self.t_last_sample = 0.0
        self.t0_wall = 0.0
        self.compute: list[float] = []
        self.latency: list[float] = []
        self.cpu: list[float] = []  # the sample's thread CPU time [µs] (immune to preemption; the write call included)
        self.states_log: list[int] = []
        # watchdog (per error channel; clipping per actuator)
        self.a_w, self.a_m, self.a_c = dt / o.watch_tau_s, dt / o.watch_min_tau_s, dt / o.clip_tau_s
        self.clip_decay = 1.0 - self.a_c
        self.thr = 10.0 ** (o.divergence_db / 10.0)
        self.r_floor = 10.0 ** (o.divergence_floor_db / 10.0)
        self.n_watch = int(round((o.ramp_s + o.watch_delay_s) * pl.fs))
        n_e = self.n_e = self.err_idx.size
        self.all_err = bool(np.array_equal(self.err_idx, np.arange(M)))
        # the log row; targets and errors adjacent: row[sl_te] = [d_{k−Δ} (M), e (M)]
        self.row = row = np.zeros(3 + 3 * M + 3 * N + 5)
        self.sl_y, self.sl_t, self.sl_e = slice(3, 3 + M), slice(3 + M, 3 + 2 * M), slice(3 + 2 * M, 3 + 3 * M)
        b = 3 + 3 * M
        self.sl_v, self.sl_x, self.sl_c = slice(b, b + N), slice(b + N, b + 2 * N), slice(b + 2 * N, b + 3 * N)
        self.i_tail = b + 3 * N
        self.row_y, self.row_t, self.row_e = row[self.sl_y], row[self.sl_t], row[self.sl_e]
        self.row_v, self.row_x = row[self.sl_v], row[self.sl_x]
        self.row_te, self.row_vx, self.row_c = row[3 + M : 3 + 3 * M], row[b : b + 2 * N], row[self.sl_c]
        self.clip_logged = False  # the row's clip bits are not all zero
        # smoothed squares of the signal d and the error e per error channel: es = [d² (n_e), e² (n_e)];
        # powers (2, 2 n_e): row 0 over watch_tau_s, row 1 over watch_min_tau_s (each [signal, error])
        self.es = np.empty(2 * n_e)
        self.te_index = np.concatenate((self.err_idx, M + self.err_idx))  # es from row_te
        self.powers = np.zeros((2, 2 * n_e))
        self.alpha = np.repeat([[self.a_w], [self.a_m]], 2 * n_e, axis=1)
        self.d_powers = np.empty((2, 2 * n_e))
        p4 = self.powers.reshape(4, n_e)  # rows: fast signal, fast error, slow signal, slow error
        self.p_signal, self.p_error = p4[0::2], p4[1::2]  # (2, n_e): [fast, slow]
        self.sig = np.empty((2, n_e))
        self.ratio = np.empty((2, n_e))  # [error/signal now (fast), error/signal over the slow average]
        self.ratio_now, self.ratio_base = self.ratio
        self.rmin = np.full(n_e, math.inf)
        self.r_limit = np.empty(n_e)
        self.bad = np.empty(n_e, dtype=bool)
        self.none_bad = np.zeros(n_e, dtype=bool).tobytes()
        self.clip_ema = np.zeros(N)
        # the short path's bounds: z = [y (M), u (N), x (N), Δx (N)] within z_lim, all at once
        big = np.finfo(float).max
        lim_u = np.full(N, big) if pl.drive_limit is None else np.minimum(pl.drive_limit, big)
        self.z = np.zeros(M + 3 * N)
        self.z_y, self.z_u, self.z_x, self.z_dx = (self.z[:M], self.z[M : M + N], self.z[M + N : M + 2 * N],
                                                   self.z[M + 2 * N :])
        self.z_ux = self.z[M : M + 2 * N]
        self.z_lim = np.concatenate((np.full(M, np.nextafter(self.arange, 0.0)), lim_u, np.minimum(self.stroke, big),
                                     np.minimum(self.dx_max, big)))
        self.z_abs = np.empty_like(self.z)
        self.z_ok = np.empty(self.z.size, dtype=bool)
        self.z_all_ok = np.ones(self.z.size, dtype=bool).tobytes()  # z_ok when every bound holds (one bytes compare)
        self.scratch_n = np.empty(N)
        self.cmd_buf = np.zeros(N)
        # |d| ≤ max|desired| and |y| < range: e = d − y is finite on the short path without a check
        self.e_always_finite = bool(float(np.max(np.abs(pl.desired))) + self.arange < big)

    # ------------------------------------------------------------------ the loop
    def run(self, writer) -> None:
        backend, counts = self.backend, self.counts
        perf, cpu = time.perf_counter_ns, time.thread_time_ns
        dt, period_ns, t0_wall = self.dt, self.period_ns, self.t0_wall
        row, tail, shape_m = self.row, self.i_tail, (self.M,)
        self.t_last_sample = perf() / 1e9
        while True:
            sample = backend.read()
            now_ns = perf()
            cpu_in = cpu()
            if sample is None:
                if self.on_silence(now_ns):
                    break
                continue
            seq, y, lost_now = self.receive(sample, now_ns)
            self.advance(seq)
            st = self.state
            pushed = st == CONTROL and y.shape == shape_m
            if pushed and self.fast_drives(seq, y):
                t_write = perf()
                backend.write(self.cmd)
                t_written = perf()
                self.fast_adapt_and_watch(seq, y)
                t_done = perf()
                self.row_y[:] = y
                self.row_vx[:] = self.z_ux
                if self.clip_logged:
                    self.row_c.fill(0.0)
                    self.clip_logged = False
            else:  # the general path (the drives already computed in control)
                y_ok = self.check_sensors(seq, y)
                j, v, clip = self.drive_source(seq, self.z_u.copy() if pushed else None)
                st = self.state
                clip = self.limit_command(v, st, clip)
                t_write = perf()
                backend.write(self.cmd)
                t_written = perf()
                self.adapt_and_watch(seq, j, st, v, y_ok, clip)
                t_done = perf()
                self.row_y[:] = y
                self.row_v[:] = v
                self.row_x[:] = self.cmd
                self.row_c[:] = clip
                self.clip_logged = bool(clip.any())
            self.cpu.append((cpu() - cpu_in) * 1e-3)
            w_ns = t_written - t_write
            if t_done - now_ns > period_ns:
                counts["deadline_misses"] += 1
            c_us = (t_done - now_ns - w_ns) * 1e-3
            l_us = (t_written - now_ns) * 1e-3
            self.compute.append(c_us)
            self.latency.append(l_us)
            self.states_log.append(st)
            row[0], row[1], row[2] = seq, seq * dt, st
            row[tail], row[tail + 1], row[tail + 2], row[tail + 3], row[tail + 4] = (
                max(lost_now, 0), c_us, l_us, w_ns * 1e-3, now_ns * 1e-9 - t0_wall)
            writer.append_array(row)
            writer.maybe_flush()
            if self.progress_ramp(seq, st):
                break

    def on_silence(self, now_ns: int) -> bool:
        """Nothing within the backend's timeout: ramping, the ramp goes on; active, a silence
        over ``max_silence_s`` is a fault. True when the run is over."""
        self.counts["silences"] += 1
        if self.state == RAMP_DOWN:
            self.ramp_j += max(1, int(round(getattr(self.backend, "timeout_s", self.dt) * self.plan.fs)))
            if self.ramp_j >= self.plan.n_ramp_down:
                self.state, self.state_start = STOPPED, self.last_seq + 1
                self.x_int[:] = 0.0
                self.cmd[:] = 0.0
            self.backend.write(self.cmd)
        elif self.state == STOPPED:
            return True
        else:
            silent_for = now_ns / 1e9 - self.t_last_sample
            if silent_for > self.options.max_silence_s:
                self.fault("lost_samples", self.last_seq, f"no sample for {silent_for * 1e3:.0f} ms")
        return False

    def receive(self, sample, now_ns: int):
        seq, y = sample
        if self.seq0 is None:
            self.seq0 = seq
        seq -= self.seq0
        self.t_last_sample = now_ns / 1e9
        lost_now = seq - self.last_seq - 1
        before = self.last_seq
        self.last_seq = seq
        self.counts["samples"] += 1
        if lost_now > 0:
            self.counts["lost"] += lost_now
            self.counts["lost_bursts"] += 1
            if self.state == RAMP_DOWN:
                self.ramp_j += lost_now
            elif lost_now > self.max_burst and self.state != STOPPED:
                self.fault("lost_samples", seq, f"{lost_now} consecutive samples lost before sample {seq}")
            elif self.state == CONTROL:  # the tap lines advance over them (no adaptation)
                zn = np.zeros(self.N)
                for k in range(before + 1, seq):
                    jk = k - self.state_start
                    if 0 <= jk < self.plan.n_control:
                        fxlms_multi.drives(self.fx, self.plan.reference[jk], self.scratch_n)
                        fxlms_multi.adapt(self.fx, zn, self.zero_m, self.zero_m, self.plan.mu, 0.0, False)
        return seq, np.asarray(y, dtype=float), lost_now

    # ------------------------------------------------------------------ states
    def advance(self, seq: int) -> None:
        r = self.runner
        if r._stop_signal is not None and self.state not in (RAMP_DOWN, STOPPED):
            if r.stop_reason is None:
                r.stop_reason = "signal"
                r.notes.append(f"stopped by signal {signal.Signals(r._stop_signal).name}")
            self.begin_ramp_down(seq)
        while self.state not in (RAMP_DOWN, STOPPED) and seq >= self.end_of_state:
            pl = self.plan
            if self.state == IDLE:
                self._enter(HOLD, pl.n_hold)
            elif self.state == HOLD:
                sp = r.spec
                self.fx = fxlms_multi.init(sp.n_taps, pl.models, sp.error_index, n_ref=pl.reference.shape[1],
                                           variant=sp.variant, w0=pl.w0)
                self._enter(CONTROL, pl.n_control)
            else:  # CONTROL done
                r.stop_reason = r.stop_reason or "completed"
                self.begin_ramp_down(seq)

    def _enter(self, state: int, n: int) -> None:
        self.state, self.state_start, self.end_of_state = state, self.end_of_state, self.end_of_state + n

    def fault(self, reason: str, seq: int, detail: str) -> None:
        """Record a fault (the first one's weights kept), then ramp every actuator down."""
        r = self.runner
        r.faults.append({"reason": reason, "state": STATES[self.state], "seq": seq, "t_s": seq * self.dt, "detail": detail})
        r.stop_reason = "fault"
        if self.state == CONTROL and r.weights_at_fault is None:
            r.weights_at_fault = fxlms_multi.weights_matrix(self.fx.weights)
        self.begin_ramp_down(seq)

    def begin_ramp_down(self, seq: int) -> None:
        if self.state in (RAMP_DOWN, STOPPED):
            return
        self.ramp_from, self.src_start = self.state, self.state_start
        self.adapting = False
        self.state, self.state_start, self.ramp_j = RAMP_DOWN, seq, 0

    # ------------------------------------------------------------------ one control sample, the short path
    def fast_drives(self, seq: int, y: np.ndarray) -> bool:
        """Control: push the references and compute the drives into ``z_u``; integrate them
        (``x = λ x_int + u·dt``) and check every bound at once. True (the command set, ``cmd`` =
        ``x_int`` = x, nothing clipped): the sample needs no limiting. False: nothing but the
        tap line has changed; the general path takes the sample from the drives in ``z_u``."""
        np.copyto(self.z_y, y)
        u, x = self.z_u, self.z_x
        fxlms_multi.drives(self.fx, self.plan.reference[seq - self.state_start], u)
        np.multiply(self.x_int, self.lam, out=self.scratch_n)  # as limit_command: λ·x_int + v·dt
        np.multiply(u, self.dt, out=x)
        np.add(self.scratch_n, x, out=x)
        np.subtract(x, self.cmd, out=self.z_dx)
        np.less_equal(np.abs(self.z, out=self.z_abs), self.z_lim, out=self.z_ok)  # NaN: False
        if self.z_ok.tobytes() != self.z_all_ok:
            return False
        cmd = self.cmd_buf
        np.copyto(cmd, x)
        self.cmd = self.x_int = cmd
        return True

    def fast_adapt_and_watch(self, seq: int, y: np.ndarray) -> None:
        """After :meth:`fast_drives`: one FxLMS step on d_{k−Δ} (targets and errors straight into
        the log row), then the watchdog — what :meth:`adapt_and_watch` does with no clip bits."""
        j = seq - self.state_start
        jd = j - self.delay
        np.copyto(self.row_t, self.plan.desired[jd] if jd >= 0 else self.zero_m)
        e = fxlms_multi.adapt(self.fx, self.z_u, y, self.row_t, self.plan.mu, self.leak, self.adapting, out=self.row_e)
        if not self.e_always_finite and not np.all(np.isfinite(e)):
            self.fault("non_finite", seq, "adaptation error is not finite")
            return
        if self.watch(seq, j):
            self.clip_ema *= self.clip_decay  # decaying: no new clipping fault possible

    # ------------------------------------------------------------------ one sample, the general path
    def check_sensors(self, seq: int, y: np.ndarray) -> np.ndarray:
        """A non-finite or over-range channel is a fault (named); returns the readings to adapt on."""
        if y.shape != (self.M,):
            raise ValueError(f"the backend returned {y.shape} measurements, expected ({self.M},)")
        if np.abs(y).max() < self.arange:  # the usual case in two operations (NaN compares False)
            return y
        finite = np.isfinite(y)
        if not finite.all():
            if self.state < RAMP_DOWN:
                bad = [self.meas[i] for i in np.flatnonzero(~finite)]
                self.fault("non_finite", seq, f"accelerometer {', '.join(bad)} read a non-finite value")
            return np.where(finite, y, 0.0)
        over = np.abs(y) >= self.arange
        if over.any() and self.state < RAMP_DOWN:
            i = int(np.flatnonzero(over)[0])
            self.fault("over_range", seq, f"accelerometer {self.meas[i]} read {y[i]:.3g} G, range ±{self.arange:g} G")
        return y

    def drive_source(self, seq: int, u=None):
        """The drives ``(N,)`` [m/s] before the limits: the controller's (control; the frozen
        controller while ramping down from control), else 0; the drive-limit clip bits.
        ``u``: the controller's unlimited drives of this sample when already computed (the
        references then already pushed)."""
        st, pl = self.state, self.plan
        j = seq - self.state_start
        clip = np.zeros(self.N, dtype=np.int64)
        if st == CONTROL:
            if u is None:
                u = fxlms_multi.drives(self.fx, pl.reference[j], np.empty(self.N))
            v, dclip = fxlms_multi.clip_drive(u, pl.drive_limit)
            if dclip is not None:
                clip[dclip] |= CLIP_DRIVE
            if not np.all(np.isfinite(v)):
                bad = [self.cmds[i] for i in np.flatnonzero(~np.isfinite(v))]
                self.fault("non_finite", seq, f"controller output for {', '.join(bad)} is not finite")
                v = np.zeros(self.N)
            return j, v, clip
        if st == RAMP_DOWN and self.ramp_from == CONTROL:
            js = seq - self.src_start
            if 0 <= js < pl.n_control:
                if u is None:
                    u = fxlms_multi.drives(self.fx, pl.reference[js], np.empty(self.N))
                v, _ = fxlms_multi.clip_drive(u, pl.drive_limit)
                return j, np.where(np.isfinite(v), v, 0.0), clip
        return j, np.zeros(self.N), clip

    def limit_command(self, v, st: int, clip):
        """Per actuator: integrate (leaky), fade (ramp-down: the same gain for all) or zero
        (stopped), limit stroke and velocity (anti-windup); sets ``cmd`` [m]. Returns the clip bits."""
        x_new = self.lam * self.x_int + v * self.dt
        if st == RAMP_DOWN:
            target = (self.rd_gain[self.ramp_j] if self.ramp_j < self.plan.n_ramp_down else 0.0) * x_new
        elif st == STOPPED:
            target = np.zeros(self.N)
        else:
            target = x_new
        over = np.abs(target) > self.stroke
        if over.any():
            target = np.clip(target, -self.stroke, self.stroke)
            clip[over] |= CLIP_STROKE
        dx = target - self.cmd
        fast = np.abs(dx) > self.dx_max
        if fast.any():
            target = self.cmd + np.clip(dx, -self.dx_max, self.dx_max)
            clip[fast] |= CLIP_VELOCITY
        self.cmd = target
        self.x_int = x_new if st == RAMP_DOWN else (np.zeros(self.N) if st == STOPPED else target)
        return clip

    def adapt_and_watch(self, seq, j, st, v, y, clip) -> None:
        """Control: one FxLMS step on d_{k−Δ}, then the watchdog (per error channel, per
        actuator). Writes the logged targets and errors ``(M,)`` each into the log row."""
        if clip.any():
            self._count_clips(clip)
        if st != CONTROL:
            self.row_te.fill(0.0)
            return
        jd = j - self.delay
        self.row_t[:] = self.plan.desired[jd] if jd >= 0 else self.zero_m
        e = fxlms_multi.adapt(self.fx, v, y, self.row_t, self.plan.mu, self.leak, self.adapting, out=self.row_e)
        if self.state != CONTROL:  # a fault this sample: no watching
            return
        if not np.all(np.isfinite(e)):
            self.fault("non_finite", seq, "adaptation error is not finite")
            return
        if not self.watch(seq, j):
            return
        if not clip.any():  # decaying: no new fault possible
            self.clip_ema *= self.clip_decay
            return
        self.clip_ema += self.a_c * (((clip & (CLIP_STROKE | CLIP_VELOCITY)) != 0) - self.clip_ema)
        hot = self.clip_ema > self.options.clip_fraction
        if hot.any():
            a = self.cmds[int(np.flatnonzero(hot)[0])]
            self.fault("clipping", seq, f"actuator {a}: {self.clip_ema.max() * 100:.0f}% of recent samples hit its stroke or velocity limit")

    def watch(self, seq: int, j: int) -> bool:
        """The divergence watchdog on this sample's targets and errors (in the log row): the
        error and signal powers of every error channel smoothed over ``watch_tau_s`` and
        ``watch_min_tau_s``; after ``n_watch`` samples, an error/signal ratio ``divergence_db``
        above its running minimum (of the slow average) is a fault. False after a fault."""
        es, pw, dp = self.es, self.powers, self.d_powers
        if self.all_err:
            np.multiply(self.row_te, self.row_te, out=es)
        else:
            np.take(self.row_te, self.te_index, out=es, mode="clip")
            np.multiply(es, es, out=es)
        np.subtract(es, pw, out=dp)  # both averages: P += α (es − P)
        np.multiply(dp, self.alpha, out=dp)
        np.add(pw, dp, out=pw)
        if j < self.n_watch:
            return True
        sig, rmin, base = self.sig, self.rmin, self.ratio_base
        np.maximum(self.p_signal, self.options.signal_floor_g2, out=sig)
        np.divide(self.p_error, sig, out=self.ratio)
        np.maximum(base, self.r_floor, out=base)
        np.minimum(rmin, base, out=rmin)
        np.greater(self.ratio_now, np.multiply(rmin, self.thr, out=self.r_limit), out=self.bad)
        if self.bad.tobytes() == self.none_bad:
            return True
        c = self.meas[self.err_idx[int(np.flatnonzero(self.bad)[0])]]
        o = self.options
        self.fault("divergence", seq, f"{c} error power rose {o.divergence_db:g} dB above its running minimum "
                                      f"(relative to the signal's power; minimum of the {o.watch_min_tau_s:g} s average)")
        return False

    def _count_clips(self, clip) -> None:
        c = self.counts
        c["clipped_stroke"] += int(np.count_nonzero(clip & CLIP_STROKE))
        c["clipped_velocity"] += int(np.count_nonzero(clip & CLIP_VELOCITY))
        c["clipped_drive"] += int(np.count_nonzero(clip & CLIP_DRIVE))
        for i in np.flatnonzero(clip):
            self.clipped_by_actuator[self.cmds[i]] += 1

    def progress_ramp(self, seq: int, st: int) -> bool:
        if st == RAMP_DOWN:
            self.ramp_j += 1
            if self.ramp_j >= self.plan.n_ramp_down:
                self.state, self.state_start = STOPPED, seq + 1
        elif st == STOPPED:
            if seq - self.state_start + 1 >= self.plan.n_stopped and not self.cmd.any():
                return True
        return False

    # ------------------------------------------------------------------ after an exception
    def ramp_after_error(self, writer) -> None:
        """Fade every actuator from where it is to zero by the ramp-down's raised cosine
        (velocity-limited per actuator; then at the velocity limit until zero), on the backend's
        clock, and hold zero for ``stopped_s``, logging each sample; every backend / log call
        may fail again and the ramp goes on (paced by the wall clock when reads fail)."""
        pl, backend, dt = self.plan, self.backend, self.dt
        n_rd = pl.n_ramp_down
        x0 = np.where(np.isfinite(self.cmd), self.cmd, 0.0)
        cmd = x0.copy()
        n_max = n_rd + int(math.ceil(float(np.max(np.abs(x0) / self.dx_max)))) + pl.n_stopped + 1
        perf = time.perf_counter_ns
        row = self.row
        seq, j, zero_run = self.last_seq, 0, 0

        def log_row(state, ys, lost, c_us, l_us, w_us, t_ns):
            row[:] = 0.0
            row[0], row[1], row[2] = seq, seq * dt, state
            row[self.sl_y] = ys
            row[self.sl_x] = cmd
            k = self.i_tail
            row[k], row[k + 1], row[k + 2], row[k + 3], row[k + 4] = lost, c_us, l_us, w_us, t_ns * 1e-9 - self.t0_wall
            try:
                writer.append_array(row)
                writer.maybe_flush()
            except Exception:  # noqa: BLE001 - the log failing must not stop the ramp
                pass

        if self.last_seq >= 0 and writer.rows_written + writer.pending_rows < self.counts["samples"]:
            try:  # the sample being processed when it failed: the command held for it
                backend.write(cmd)
            except Exception:  # noqa: BLE001
                pass
            log_row(RAMP_DOWN, np.full(self.M, np.nan), 0, 0.0, 0.0, 0.0, perf())
            self.states_log.append(RAMP_DOWN)
            self.compute.append(0.0)
            self.latency.append(0.0)
        for _ in range(n_max):
            t_in = perf()
            try:
                sample = backend.read()
                failed = False
            except Exception:  # noqa: BLE001 - keep ramping on the wall clock
                sample, failed = None, True
                time.sleep(dt)
            lost = 0
            if sample is None:
                ys = np.full(self.M, np.nan)
                seq += 1
                j += 1 if failed else max(1, int(round(getattr(backend, "timeout_s", dt) * pl.fs)))
            else:
                s_raw, ys = sample
                if self.seq0 is None:
                    self.seq0 = s_raw
                new = s_raw - self.seq0
                lost = max(0, new - seq - 1)
                seq = max(new, seq + 1)
                j += 1 + lost
                self.counts["samples"] += 1
            target = x0 * float(self.rd_gain[j - 1]) if j - 1 < n_rd else np.zeros(self.N)
            cmd = cmd + np.clip(target - cmd, -self.dx_max, self.dx_max)
            self.cmd = cmd
            t_w = perf()
            try:
                backend.write(cmd)
            except Exception:  # noqa: BLE001
                pass
            t_done = perf()
            state = RAMP_DOWN if j < n_rd or cmd.any() else STOPPED
            zero_run = zero_run + 1 if state == STOPPED else 0
            c_us = (t_w - t_in) * 1e-3
            self.compute.append(c_us)
            self.latency.append((t_done - t_in) * 1e-3)
            self.states_log.append(state)
            log_row(state, np.asarray(ys, float), lost, c_us, (t_done - t_in) * 1e-3, (t_done - t_w) * 1e-3, t_done)
            if zero_run >= pl.n_stopped:
                break
