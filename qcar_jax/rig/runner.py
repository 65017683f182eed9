"""The rig runner: idle → identify → hold → control → ramp-down → stopped, one sample at a time.

Per sample the runner reads both accelerometers from the backend (which owns the sample
clock), computes the drive, integrates it to a displacement command and writes it, then
adapts and watches. Plain numpy / python floats throughout (no JAX).

States (``STATES`` in :mod:`qcar_jax.rig.log`):

* **idle** — command 0 for ``idle_s``.
* **identify** — shaped noise per ``identification.excitation`` (ramped in and out over
  ``ramp_s``), LMS/NLMS on both paths. The raw step is ``μ = μ_n / (n_taps · P_x)`` with
  ``P_x`` the mean square of the excitation actually played (ramps included)
  (:meth:`qcar_jax.spec.rig_settings.IdSettings.raw_steps`, the one conversion of
  :mod:`qcar_jax.spec.stepsize`). The LMS pairs
  the excitation written at tick k with the sample read at tick k, so the models include the
  rig's sample delay.
* **hold** — weights frozen, command held (it decays with the drift removal). Meanwhile the
  filtered reference of the desired signal through the identified models is computed in
  slices (``P_f,i``: the powers measured on *this* rig; whitening filters when prewhitened);
  the control steps are ``μ_i = μ_n,i / (n_taps · P_f,i)``
  (:meth:`qcar_jax.spec.rig_settings.ControlSettings.raw_steps`).
* **control** — FxLMS (``control.variant``) on the desired response (ramped in over
  ``ramp_s``), step multipliers from ``control.mu_schedule``.
* **ramp_down** — weights frozen; the displacement command is faded to zero by a raised
  cosine over ``ramp_down_s`` (≤ 0.5 s) — after the control phase, on a fault, or on
  SIGINT/SIGTERM/SIGHUP.

Whatever else goes wrong inside the loop — any exception, in any state — the runner fades the
command to zero from where it is over ``ramp_down_s`` on the backend's clock (weights, watchdog
and adaptation abandoned), logs those samples, writes the end record with stop reason
``error`` and the exception, and raises :class:`RigError` (one line).
* **stopped** — command 0 for ``stopped_s``, then the run ends.

Actuator reality: the model input is road *velocity*; the actuator takes a *displacement*.
The drive is integrated by a leaky integrator ``x_k = λ x_{k−1} + v_k/fs`` with
``λ = exp(−2π f_c / fs)`` (``drift_corner_hz`` f_c; 0 = pure integrator) so offsets cannot
walk the actuator off its stroke. The command is limited to ±``stroke_m`` (±3 in = ±76.2 mm,
Appendix B) and to ``velocity_limit_m_s`` per sample; the integrator is held at the limited
value (anti-windup). Every clipped sample is counted.

Watchdog → fault (freeze, ramp down, record why): non-finite values; an accelerometer beyond
±``accel_range_g`` (±10 G, §6.1.1); the adaptation error power, relative to the signal's
power (both smoothed over ``watch_tau_s``), rising ``divergence_db`` above the running
minimum of the same ratio smoothed over the longer ``watch_min_tau_s`` (the minimum floored at
``divergence_floor_db``, −40 dB). The baseline is the slow ratio because the minimum of a
noisy short-window estimate is biased low and keeps falling with run length: a converged
prewhitened FxLMS on a 0.2 s window swings ±10 dB, so its lucky dips once set a baseline
20 dB under a later ordinary excursion (a false fault); sustained clipping (smoothed clip fraction above ``clip_fraction``); a burst of lost
samples (``max_lost_burst``) or ``max_silence_s`` without a sample.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import math
import os
import signal
import threading
import time

import numpy as np

from qcar_jax.common.io import short_repr
from qcar_jax.common.plant_numpy import shaped_noise
from qcar_jax.rig import fxlms, lms
from qcar_jax.rig.log import STATES, LogWriter
from qcar_jax.spec import schedules, stepsize
from qcar_jax.spec.rig_settings import RigSettings

__all__ = ["RigOptions", "Runner", "RigError", "Plan", "FAULTS", "STOP_SIGNALS", "min_desired_samples", "stop_signals_caught", "IDLE", "IDENTIFY", "HOLD", "CONTROL", "RAMP_DOWN", "STOPPED"]

IDLE, IDENTIFY, HOLD, CONTROL, RAMP_DOWN, STOPPED = range(6)
FAULTS = ("divergence", "non_finite", "over_range", "clipping", "lost_samples")
CLIP_STROKE, CLIP_VELOCITY, CLIP_DRIVE = 1, 2, 4
#: signals that start the orderly ramp-down (SIGHUP: the terminal or the SSH session closed)
STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))
MIN_DESIRED_S = 0.5  # a desired signal shorter than this (or than the controller) is rejected
MAX_RUN_SAMPLES = 4_000_000  # samples of any phase (about 66 min at 1 kHz); as qcar_jax.spec.rig_settings


class RigError(RuntimeError):
    """The loop stopped on an exception, after ramping the command to zero and finishing the log.

    ``summary``: the run's summary dict when it could still be made (else None)."""

    def __init__(self, message: str, summary: dict | None = None):
        super().__init__(message)
        self.summary = summary


def min_desired_samples(settings: dict) -> int:
    """The shortest desired signal a run accepts [samples]: ``control.n_taps + control.delay``
    (the controller's tap line filled and the delayed error defined) and at least
    ``MIN_DESIRED_S`` of signal."""
    ctrl = settings["control"]
    return max(int(ctrl["n_taps"]) + int(ctrl["delay"]), int(math.ceil(MIN_DESIRED_S * float(settings["fs"]))))


@dataclasses.dataclass(frozen=True)
class RigOptions:
    """Everything about a rig run that is not in the settings file (CLI flags in brackets).

    Lengths in s, displacement in m, velocity in m/s, accelerations in G.
    """

    stroke_m: float = 0.0762  # [--stroke-mm] ±3 in, Appendix B
    velocity_limit_m_s: float = 1.0  # [--velocity-limit]
    drift_corner_hz: float = 0.1  # [--drift-corner-hz] leaky-integrator corner; 0 = pure integrator
    ramp_s: float = 1.0  # [--ramp-s] drive ramp in/out
    ramp_down_s: float = 0.25  # [--ramp-down-s] stop / fault ramp, ≤ 0.5
    idle_s: float = 0.2
    hold_s: float = 0.5  # [--hold-s]
    stopped_s: float = 0.05
    id_duration_s: float | None = None  # [--id-duration] overrides identification.duration_s
    control_duration_s: float | None = None  # [--duration] default: the desired signal's length
    accel_range_g: float = 10.0  # [--accel-range-g]
    divergence_db: float = 20.0  # [--divergence-db]
    watch_tau_s: float = 0.2
    watch_min_tau_s: float = 2.0  # smoothing of the ratio whose running minimum is the divergence baseline
    watch_delay_s: float = 1.0  # after a phase's ramp-in, before the running minimum is tracked
    clip_fraction: float = 0.2
    clip_tau_s: float = 0.5
    max_lost_burst: int = 20
    max_silence_s: float = 0.05
    signal_floor_g2: float = 1e-10  # power floor of the watchdog's signal reference
    divergence_floor_db: float = -40.0  # the running minimum is not tracked below this (error re signal)
    nlms_eps: float = 1e-6
    rms_window: int = 10000  # samples of the final window for RMS metrics (§6.3.3)
    seed: int = 0  # [--seed] excitation noise

    #: field -> (low, high, low allowed): the sane range of each number (None: unbounded)
    RANGES = {
        "stroke_m": (0.0, 0.25, False),  # ≤ 250 mm
        "velocity_limit_m_s": (0.0, 5.0, False),
        "drift_corner_hz": (0.0, 10.0, True),
        "ramp_s": (0.0, 60.0, True),
        "ramp_down_s": (0.0, 0.5, False),  # a fault must reach zero within 0.5 s
        "idle_s": (0.0, 60.0, True),
        "hold_s": (0.0, 600.0, True),
        "stopped_s": (0.0, 60.0, True),
        "id_duration_s": (0.0, 3600.0, False),
        "control_duration_s": (0.0, 3600.0, False),
        "accel_range_g": (0.0, 1000.0, False),
        "divergence_db": (0.0, 200.0, False),
        "watch_tau_s": (0.0, 600.0, False),
        "watch_min_tau_s": (0.0, 3600.0, False),
        "watch_delay_s": (0.0, 3600.0, True),
        "clip_fraction": (0.0, 1.0, False),
        "clip_tau_s": (0.0, 600.0, False),
        "max_silence_s": (0.0, 10.0, False),
        "signal_floor_g2": (0.0, None, False),
        "divergence_floor_db": (None, None, False),
        "nlms_eps": (0.0, None, False),
    }
    INT_RANGES = {"max_lost_burst": (1, 100_000), "rms_window": (1, MAX_RUN_SAMPLES), "seed": (0, 2**63 - 1)}

    def __post_init__(self):
        for name, (lo, hi, lo_ok) in self.RANGES.items():
            v = getattr(self, name)
            if v is None and name in ("id_duration_s", "control_duration_s"):
                continue
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            ok = ok and (lo is None or v > lo or (lo_ok and v == lo)) and (hi is None or v <= hi)
            if not ok:
                low = "" if lo is None else (f"[{lo:g}" if lo_ok else f"({lo:g}")
                rng = f"a finite number in {low}, {hi:g}]" if hi is not None else (f"a finite number {'>=' if lo_ok else '>'} {lo:g}" if lo is not None else "a finite number")
                why = " s (a fault must reach zero within 0.5 s)" if name == "ramp_down_s" else ""
                raise ValueError(f"{name} must be {rng}{why}, got {short_repr(v)}")
        for name, (lo, hi) in self.INT_RANGES.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {short_repr(v)}")


def _ramp_in(n: int, n_ramp: int) -> np.ndarray:
    """Raised-cosine fade-in over the first ``n_ramp`` of ``n`` samples."""
    env = np.ones(n)
    m = min(n_ramp, n)
    if m > 0:
        env[:m] = 0.5 * (1.0 - np.cos(np.pi * (np.arange(m) + 1) / (m + 1)))
    return env


@dataclasses.dataclass
class Plan:
    """The signals of a run, fixed before it starts (inspectable by tests).

    ``excitation (n_id,)`` m/s (ramps included): ``n_id_adapt`` samples the LMS adapts on, then
    the validation segment (fresh noise, the models held fixed); ``excitation_power`` the mean
    square of the adapting part; ``mu_id (2,)`` raw ID steps; ``desired (n_c, 2)`` G as played (ramp-in included);
    ``reference (n_c,)``; ``mu_factor (n_c,)`` schedule multipliers; ``scale (n_c, 2)``
    power-normalisation factors or None; models given up front skip identification.
    """

    fs: float
    n_idle: int
    n_id: int
    n_hold: int
    n_control: int
    n_ramp_down: int
    n_stopped: int
    excitation: np.ndarray
    excitation_power: float
    mu_id: np.ndarray
    desired: np.ndarray
    reference: np.ndarray
    mu_factor: np.ndarray
    scale: np.ndarray | None
    models: np.ndarray | None
    n_id_adapt: int = 0
    desired_power: np.ndarray | None = None  # (2,) mean square of the desired record [G²]
    record: np.ndarray | None = None  # (n, 2) the desired record [G] (control.init: wiener solves on it)
    w0: np.ndarray | None = None  # (n_taps,) control.init: file's controller [m/s per G]


def _validation_pct(sums) -> dict | None:
    """``{path: 100·sqrt(Σe²/Σy²)}`` of the validation segment (None when it had no samples)."""
    e0, e1, y0, y1 = sums
    if y0 <= 0 and y1 <= 0:
        return None
    pct = [100.0 * math.sqrt(e / y) if y > 0 else float("nan") for e, y in ((e0, y0), (e1, y1))]
    return dict(zip(("sprung", "unsprung"), pct))


class Runner:
    """Drive one rig run.

    Args:
      settings: the rig settings: a :class:`~qcar_jax.spec.rig_settings.RigSettings`, or a
        ``qcar-rig-settings/1`` mapping (read through ``RigSettings.from_rig``; ``self.settings``
        is its normalised mapping, ``self.spec`` the typed form).
      backend: a :class:`qcar_jax.rig.backends.Backend` (opened and closed by :meth:`run`).
      desired: ``(n, 2)`` [sprung, unsprung] desired response in G at ``fs``.
      options: :class:`RigOptions`.
      models: ``(2, L_id)`` identified models to use instead of identifying (skips identify).
      log_path: file for the sample log (None: no log).
      log_header: extra JSON-able metadata for the log header.
      init_weights: ``(n_taps,)`` the controller to start from with ``control.init: file``
        (``qcar rig`` loads ``control.init_file``); with ``wiener`` the runner solves for it
        during hold (:mod:`qcar_jax.common.warmstart`, a worker thread; hold lasts until it is done).
    """

    def __init__(self, settings: dict, backend, desired, options: RigOptions | None = None, models=None, log_path=None,
                 log_header: dict | None = None, init_weights=None):
        self.spec = RigSettings.from_rig(settings)
        self.settings = settings = self.spec.to_rig()
        self.backend = backend
        self.options = options or RigOptions()
        self.log_path = None if log_path is None else os.fspath(log_path)
        self.log_header = log_header or {}
        fs = float(settings["fs"])
        bfs = float(getattr(backend, "fs", fs))
        if abs(bfs - fs) > 1e-9 * fs:
            raise ValueError(f"fs: the settings say {fs:g} Hz but the backend runs at {bfs:g} Hz")
        variant = settings["control"]["variant"]
        if variant not in fxlms.VARIANTS:
            raise ValueError(f"control.variant: {variant!r} is not supported by the rig runner; supported: {', '.join(fxlms.VARIANTS)}")
        self.plan = self._make_plan(np.asarray(desired, dtype=float), models)
        self.plan.w0 = _initial_weights(settings["control"], init_weights)
        self._stop_signal = None

    # ------------------------------------------------------------------ planning
    def _make_plan(self, desired, models) -> Plan:
        s, o = self.settings, self.options
        fs = float(s["fs"])
        ident, ctrl = s["identification"], s["control"]
        if desired.ndim != 2 or desired.shape[1] != 2 or desired.shape[0] < 1:
            raise ValueError(f"desired must have shape (n, 2) [sprung, unsprung] in G, got {desired.shape}")
        if not np.all(np.isfinite(desired)):
            raise ValueError("desired contains non-finite values")
        n_min = min_desired_samples(s)
        if desired.shape[0] < n_min:
            raise ValueError(f"desired: {desired.shape[0]} samples is too short; at least {n_min} samples ({n_min / fs:g} s at {fs:g} Hz): "
                             f"control.n_taps + control.delay = {ctrl['n_taps'] + ctrl['delay']} and at least {MIN_DESIRED_S:g} s")
        if not np.any(desired):
            raise ValueError("desired: the signal is all zeros")
        n_ramp = int(round(o.ramp_s * fs))
        if models is not None:
            models = np.array(models, dtype=float)
            if models.shape != (2, ident["n_taps"]):
                raise ValueError(f"models must have shape (2, identification.n_taps={ident['n_taps']}), got {models.shape}")
            n_id = n_id_adapt = 0
            exc = np.zeros(0)
            p_x = float("nan")
            mu_id = np.zeros(2)
        else:
            dur = o.id_duration_s if o.id_duration_s is not None else ident["duration_s"]
            n_id_adapt = int(round(dur * fs))
            n_val = max(1, int(round(ident["validation_s"] * fs)))
            n_id = n_id_adapt + n_val
            if n_id > MAX_RUN_SAMPLES:
                raise ValueError(f"identification.duration_s (--id-duration) = {dur:g} s is {n_id} samples at {fs:g} Hz; at most {MAX_RUN_SAMPLES}")
            if n_id_adapt < 2 * n_ramp + 1:
                raise ValueError(f"identification.duration_s (--id-duration) = {dur:g} s must exceed twice the ramp (--ramp-s) = 2 × {o.ramp_s:g} s")
            rng = np.random.default_rng(o.seed)
            exc = shaped_noise(n_id_adapt, ident["excitation"]["filters"], ident["excitation"]["rms"], fs, rng)
            v_exc = ident["validation_excitation"] or ident["excitation"]  # fresh noise: the next draws
            exc = np.concatenate([exc, shaped_noise(n_val, v_exc["filters"], v_exc["rms"], fs, rng)])
            env = _ramp_in(n_id, n_ramp) * _ramp_in(n_id, n_ramp)[::-1]
            exc = exc * env
            p_x = float(np.mean(exc[:n_id_adapt] ** 2))
            mu_id = self.spec.identification.raw_steps(p_x)
        n_c = int(round((o.control_duration_s if o.control_duration_s is not None else desired.shape[0] / fs) * fs))
        if n_c < 1:
            raise ValueError("control duration must be at least one sample")
        if n_c > MAX_RUN_SAMPLES:
            raise ValueError(f"control duration (--duration, default the desired signal's length) is {n_c} samples at {fs:g} Hz; at most {MAX_RUN_SAMPLES}")
        desired_power = np.mean(desired**2, axis=0)  # P̄ of the record (the power-normalised step's unit)
        reps = -(-n_c // desired.shape[0])
        played = np.tile(desired, (reps, 1))[:n_c] * _ramp_in(n_c, n_ramp)[:, None]
        ref = fxlms.reference_signal(played, ctrl["reference"])
        mu_factor = schedules.multipliers(ctrl["mu_schedule"], n_c, fs)
        pn = ctrl["power_normalization"]
        scale = None
        if pn is not None:
            delay = ctrl["delay"]
            d_del = np.zeros_like(played)
            if delay < n_c:
                d_del[delay:] = played[: n_c - delay]
            env = fxlms.power_envelope(d_del, fs, pn.get("cutoff_hz", 0.3), pn.get("order", 2))
            scale = 1.0 / np.maximum(env, stepsize.power_floor(pn, desired_power))
        return Plan(
            fs=fs,
            n_idle=int(round(o.idle_s * fs)),
            n_id=n_id,
            n_hold=max(1, int(round(o.hold_s * fs))),
            n_control=n_c,
            n_ramp_down=max(1, int(round(o.ramp_down_s * fs))),
            n_stopped=max(1, int(round(o.stopped_s * fs))),
            excitation=exc,
            excitation_power=p_x,
            mu_id=np.asarray(mu_id, dtype=float),
            desired=played,
            reference=ref,
            mu_factor=mu_factor,
            scale=scale,
            models=models,
            n_id_adapt=n_id_adapt,
            desired_power=desired_power,
            record=desired,
        )

    def _steps(self, power) -> np.ndarray:
        """Raw control steps μ ``(2,)`` for filtered-reference powers ``power`` (eq 23's units)."""
        return self.spec.control.raw_steps(power, self.plan.desired_power)

    # ------------------------------------------------------------------ signals
    def request_stop(self, signum=signal.SIGINT) -> None:
        """Ask for an orderly ramp-down (what SIGINT / SIGTERM / SIGHUP do)."""
        self._stop_signal = signum

    def _on_signal(self, signum, frame):
        self._stop_signal = signum

    # ------------------------------------------------------------------ the run
    def run(self) -> dict:
        """Run to the end (or a fault / signal); returns the summary dict.

        The steps: the run's results reset and its per-sample machine set up at rest
        (:class:`_SampleLoop`); the backend opened, then the log; with the stop signals caught
        and the garbage collector off, the sample loop (idle → identify → validate → hold →
        control → ramp-down → stopped); after any exception in it, the ramp to zero from where
        the command was (:meth:`_ramp_after_error`); in every case the backend closed and the
        log finished with its end record (:meth:`_close_after_run`); then the summary.
        """
        self._reset_results()
        loop = _SampleLoop(self)
        writer, log_path = self._open_backend_and_log()
        error = None
        with _stop_signals_caught(self._on_signal):
            loop.t0_wall = time.perf_counter()
            try:
                loop.run(writer)
            except BaseException as exc:  # whatever failed, the actuator comes back to zero from where it is
                error = exc
                self._record_error(exc, loop)
                self._ramp_after_error(loop.cmd, loop.last_seq, loop.seq0, writer, loop.counts,
                                       (loop.compute, loop.latency, loop.states_log), loop.t0_wall)
            finally:
                self._close_after_run(writer, error, loop.counts)
        self._keep_results(loop)
        wall_s = time.perf_counter() - loop.t0_wall
        if error is not None:
            self._raise_after_error(error, wall_s, log_path)
        return self._finish(self._summary(wall_s), log_path)

    def _reset_results(self) -> None:
        """The run's outward results at their starting values (read by the summary and the log's end record)."""
        self.faults: list[dict] = []
        self.stop_reason = None
        self.mu_control = np.zeros(2)
        self.initial_controller = None  # W₀ control started from (control.init wiener | file), or None (zeros)
        self.filtered_reference_power = np.full(2, np.nan)
        self.whitening = None
        self.weights_at_fault: dict = {}
        self.notes: list[str] = []
        self.validation_rms_error_pct = None
        self.error = None

    def _open_backend_and_log(self):
        """Open the backend, then create the log (a fresh temporary file when no ``log_path``
        is given); if the log cannot be created the backend is closed again. Returns
        ``(writer, log path)``."""
        pl = self.plan
        backend = self.backend
        backend.open()  # may raise (no target, no driver): then nothing has been written
        try:
            if self.log_path is None:
                import tempfile

                fd, log_path = tempfile.mkstemp(prefix="qcar-rig-", suffix=".log")
                os.close(fd)
                os.remove(log_path)  # the writer creates it exclusively
            else:
                log_path = self.log_path
            header = {
                "fs": pl.fs,
                "settings": self.settings,
                "options": dataclasses.asdict(self.options),
                "backend": type(self.backend).__name__,
                "plan": {"n_idle": pl.n_idle, "n_id": pl.n_id, "n_id_adapt": pl.n_id_adapt, "n_hold": pl.n_hold, "n_control": pl.n_control, "n_ramp_down": pl.n_ramp_down},
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                **self.log_header,
            }
            writer = LogWriter(log_path, header)
        except BaseException:
            backend.close()
            raise
        return writer, log_path

    def _record_error(self, exc: BaseException, loop: _SampleLoop) -> None:
        """``self.error``: where the loop was when ``exc`` stopped it (for the log and the message)."""
        dt = 1.0 / self.plan.fs
        self.error = {"state": STATES[loop.state], "seq": loop.last_seq, "t_s": loop.last_seq * dt, "command_m": loop.cmd,
                      "exception": type(exc).__name__, "detail": " ".join(str(exc).split())[:200]}
        self.stop_reason = "error"

    def _keep_results(self, loop: _SampleLoop) -> None:
        """What the run leaves on the runner: counts, models, final weights, per-sample timing."""
        self.counts = loop.counts
        self.models = loop.models
        if loop.hold_work is not None and loop.hold_work.worker is not None:
            loop.hold_work.worker.close()
        self.controller = None if loop.fx_state is None else loop.fx_state.weights.copy()
        self.id_weights = None if loop.id_state is None else loop.id_state.weights.copy()
        self._compute = np.asarray(loop.compute)
        self._latency = np.asarray(loop.latency)
        self._states = np.asarray(loop.states_log, dtype=np.int8)

    def _raise_after_error(self, error: BaseException, wall_s: float, log_path: str):
        """After the ramp: a KeyboardInterrupt / SystemExit again as it was, any other
        exception as a one-line :class:`RigError` carrying the summary (when it can be made)."""
        if not isinstance(error, Exception):  # KeyboardInterrupt, SystemExit: after the ramp, as they were
            raise error
        e = self.error
        where = f"log {self.log_path}" if self.log_path is not None else "no log kept"
        message = (f"stopped by an error in state {e['state']} at t = {e['t_s']:.3f} s: {e['exception']}: {e['detail']}; "
                   f"the command was ramped to zero from {e['command_m'] * 1e3:.3g} mm ({where})")
        try:
            summary = self._finish(self._summary(wall_s), log_path)
            summary["error"] = e
        except Exception:  # noqa: BLE001 - the run is over and logged; the summary is a bonus
            summary = None
        raise RigError(message, summary) from error

    def _finish(self, summary: dict, log_path: str) -> dict:
        """Add the metrics read back from the log to ``summary``."""
        from qcar_jax.rig.log import read_log
        from qcar_jax.rig.summary import phase_metrics

        o = self.options
        log = read_log(log_path)
        metrics = {"identify": phase_metrics(log, "identify", o.rms_window), "control": phase_metrics(log, "control", o.rms_window)}
        summary["metrics"] = metrics
        flat = {}
        for phase, prefix in (("control", ""), ("identify", "id_")):
            for key, val in (metrics[phase] or {}).items():
                if key.startswith(("rms_error_pct", "db_reduction")):
                    flat[prefix + key] = val
        if self.validation_rms_error_pct is not None:  # the rig's own models, held fixed, on the rig
            metrics["identify"] = dict(metrics["identify"] or {})
            for path, val in self.validation_rms_error_pct.items():
                metrics["identify"][f"validation_rms_error_pct_{path}"] = val
                flat[f"id_validation_rms_error_pct_{path}"] = val
        summary["metrics_flat"] = flat
        if self.log_path is None:
            os.remove(log_path)
        else:
            summary["log"] = log_path
        return summary

    def _close_after_run(self, writer, error, counts: dict) -> None:
        """Close the backend, then finish the log with the end record. After an error in the
        loop a failure here is recorded in the error, not raised over it."""

        def end_record():
            end = {"stop_reason": self.stop_reason or "completed", "faults": self.faults, "counts": counts, "rows": writer.rows_written}
            if error is not None:
                end["error"] = self.error
            if self.validation_rms_error_pct is not None:  # the rig's models, held fixed, on the rig
                end["id_validation_rms_error_pct"] = self.validation_rms_error_pct
            writer.close(end)

        steps = (("closing the backend", self.backend.close), ("writing the log", writer.flush), ("writing the end record", end_record))
        for what, step in steps:
            try:
                step()
            except Exception as exc:  # noqa: BLE001
                if error is None:
                    raise
                self.error.setdefault("also", []).append(f"{what}: {type(exc).__name__}: {short_repr(str(exc), 120)}")

    def _ramp_after_error(self, cmd: float, last_seq: int, seq0, writer, counts: dict, timing_lists, t0_wall: float) -> float:
        """After an exception in the loop: fade the command from ``cmd`` to zero by the raised
        cosine of the ramp-down over ``ramp_down_s`` (velocity-limited; then at the velocity
        limit until it is zero), on the backend's clock, and hold 0 for ``stopped_s`` — logging
        each sample. Every backend or log call may fail again: it is tried once per sample and
        the ramp goes on regardless (paced by the wall clock when the backend cannot read).
        Returns the last command written."""
        pl, o = self.plan, self.options
        backend = self.backend
        dt = 1.0 / pl.fs
        n_rd = pl.n_ramp_down
        dx_max = o.velocity_limit_m_s * dt
        x0 = cmd if math.isfinite(cmd) else 0.0
        gains = 0.5 * (1.0 + np.cos(np.pi * (np.arange(n_rd) + 1) / n_rd))
        gains[-1] = 0.0
        n_max = n_rd + int(math.ceil(abs(x0) / dx_max)) + pl.n_stopped + 1
        silence_ticks = max(1, int(round(getattr(backend, "timeout_s", dt) * pl.fs)))
        compute, latency, states_log = timing_lists
        j = 0
        zero_run = 0
        seq = last_seq
        perf = time.perf_counter_ns

        def log_row(row):
            try:
                writer.append(row)
                writer.maybe_flush()
            except Exception:  # noqa: BLE001 - the log failing must not stop the ramp
                pass

        if last_seq >= 0 and writer.rows_written + writer.pending_rows < counts["samples"]:
            # the sample being processed when it failed: the command is held for it
            try:
                backend.write(cmd)
            except Exception:  # noqa: BLE001
                pass
            log_row((last_seq, last_seq * dt, RAMP_DOWN, math.nan, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0, cmd, 0, 0, 0.0, 0.0, 0.0, perf() * 1e-9 - t0_wall))
            states_log.append(RAMP_DOWN)
            compute.append(0.0)
            latency.append(0.0)
        for _ in range(n_max):
            t_in = perf()
            read_failed = False
            try:
                sample = backend.read()
            except Exception:  # noqa: BLE001 - keep ramping on the wall clock
                sample, read_failed = None, True
                time.sleep(dt)
            lost = 0
            if sample is None:
                ys = yu = math.nan
                seq += 1
                j += 1 if read_failed else silence_ticks
            else:
                s_raw, ys, yu = sample
                if seq0 is None:
                    seq0 = s_raw
                new = s_raw - seq0
                lost = max(0, new - seq - 1)
                seq = max(new, seq + 1)
                j += 1 + lost
                counts["samples"] += 1
            target = x0 * float(gains[j - 1]) if j - 1 < n_rd else 0.0
            dx = target - cmd
            clip = 0
            if dx > dx_max:
                target, clip = cmd + dx_max, CLIP_VELOCITY
            elif dx < -dx_max:
                target, clip = cmd - dx_max, CLIP_VELOCITY
            cmd = target
            t_w = perf()
            try:
                backend.write(cmd)
            except Exception:  # noqa: BLE001 - a target that holds the last command ramps on its own silence timeout
                pass
            t_done = perf()
            state = RAMP_DOWN if j < n_rd or cmd != 0.0 else STOPPED
            zero_run = zero_run + 1 if state == STOPPED else 0
            c_us = (t_done - t_in - (t_done - t_w)) * 1e-3
            compute.append(c_us)
            latency.append((t_done - t_in) * 1e-3)
            states_log.append(state)
            log_row((seq, seq * dt, state, ys, yu, 0.0, 0.0, 0.0, 0.0, 0.0, cmd, clip, lost, c_us, (t_done - t_in) * 1e-3, (t_done - t_w) * 1e-3, t_done * 1e-9 - t0_wall))
            if zero_run >= pl.n_stopped:
                break
        return cmd

    # ------------------------------------------------------------------ summary
    def _summary(self, wall_s: float) -> dict:
        from qcar_jax.rig.summary import percentiles

        pl = self.plan
        fault_counts = {k: 0 for k in FAULTS}
        for f in self.faults:  # (a hold fault, warm_start, is counted when it happens)
            fault_counts[f["reason"]] = fault_counts.get(f["reason"], 0) + 1
        timing = {
            "period_us": 1e6 / pl.fs,
            "compute_us": percentiles(self._compute),
            "latency_us": percentiles(self._latency),
            "compute_us_by_state": {STATES[s]: percentiles(self._compute[self._states == s]) for s in (IDENTIFY, CONTROL) if np.any(self._states == s)},
            "deadline_misses": self.counts["deadline_misses"],
            "wall_s": wall_s,
        }
        ctrl = self.settings["control"]
        tuned = self.settings.get("tuned_at") or {}
        ratio = {}
        if tuned.get("excitation_power") and np.isfinite(pl.excitation_power):
            ratio["excitation_power"] = pl.excitation_power / tuned["excitation_power"]
        for key, ours in (("filtered_reference_power", self.filtered_reference_power), ("desired_power", np.mean(pl.desired**2, axis=0))):
            if key in tuned:
                ratio[key] = {p: (float(ours[i]) / tuned[key][p] if tuned[key][p] > 0 else float("nan")) for i, p in enumerate(("sprung", "unsprung"))}
        return {
            "stop_reason": self.stop_reason or "completed",
            "faults": self.faults,
            "fault_counts": fault_counts,
            "notes": self.notes,
            "control_init": ctrl.get("init", "zeros"),  # zeros | wiener | file (settings control.init)
            "mu": {
                "identification": {"raw": {"sprung": float(pl.mu_id[0]), "unsprung": float(pl.mu_id[1])}, "normalized": self.settings["identification"]["mu_normalized"], "nlms": self.settings["identification"]["normalized"]},
                "control": {"raw": {"sprung": float(self.mu_control[0]), "unsprung": float(self.mu_control[1])}, "normalized": ctrl["mu_normalized"]},
            },
            "powers": {
                "excitation_power": pl.excitation_power,
                "filtered_reference_power": {"sprung": float(self.filtered_reference_power[0]), "unsprung": float(self.filtered_reference_power[1])},
                "desired_power": {"sprung": float(np.mean(pl.desired[:, 0] ** 2)), "unsprung": float(np.mean(pl.desired[:, 1] ** 2))},
                "tuned_at": self.settings.get("tuned_at"),
                "ratio_to_tuned_at": ratio,
            },
            "timing": timing,
            "counts": self.counts,
            "backend": self.backend.stats(),
        }


@contextlib.contextmanager
def _stop_signals_caught(handler):
    """While the loop runs: SIGINT / SIGTERM / SIGHUP call ``handler`` (main thread only; the
    loop then ramps down in order) and the garbage collector is off (no pauses at 1 kHz)."""
    old_handlers = {}
    if threading.current_thread() is threading.main_thread():
        for sig in STOP_SIGNALS:
            old_handlers[sig] = signal.signal(sig, handler)
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
        if gc_was_enabled:
            gc.enable()


stop_signals_caught = _stop_signals_caught  # (the multi-channel runner's too: qcar_jax.rig.runner_multi)


class _Watchdog:
    """The adaptation watchdog of the phase that adapts (identify, control): exponentially
    smoothed powers of the adaptation errors and of their signals (``watch_tau_s``, and the
    slow ``watch_min_tau_s`` whose running minimum is the divergence baseline), and of the
    fraction of samples that hit the stroke or velocity limit (``clip_tau_s``). See the module
    docstring; :meth:`reset` at the start of each adapting phase."""

    def __init__(self, o: RigOptions, fs: float):
        dt = 1.0 / fs
        self.a_w = dt / o.watch_tau_s
        self.a_m = dt / o.watch_min_tau_s
        self.a_c = dt / o.clip_tau_s
        self.thr = 10.0 ** (o.divergence_db / 10.0)
        self.floor = o.signal_floor_g2
        self.r_floor = 10.0 ** (o.divergence_floor_db / 10.0)
        self.n_watch = int(round((o.ramp_s + o.watch_delay_s) * fs))  # samples into the phase before the minimum is tracked
        self.reset()

    def reset(self) -> None:
        self.pe0 = self.pe1 = self.ps0 = self.ps1 = 0.0
        self.qe0 = self.qe1 = self.qs0 = self.qs1 = 0.0  # slow (watch_min_tau_s) powers of the baseline
        self.rmin0 = self.rmin1 = math.inf
        self.clip_ema = 0.0

    def diverging(self, j: int, e0: float, e1: float, s0: float, s1: float) -> str | None:
        """Take sample ``j`` of the phase (errors ``e``, signals ``s`` [G], finite); the path
        (``sprung`` | ``unsprung``) whose error power rose ``divergence_db`` above its running
        minimum (relative to its signal's power), else None."""
        a_w, a_m = self.a_w, self.a_m
        self.pe0 += a_w * (e0 * e0 - self.pe0)
        self.pe1 += a_w * (e1 * e1 - self.pe1)
        self.ps0 += a_w * (s0 * s0 - self.ps0)
        self.ps1 += a_w * (s1 * s1 - self.ps1)
        self.qe0 += a_m * (e0 * e0 - self.qe0)
        self.qe1 += a_m * (e1 * e1 - self.qe1)
        self.qs0 += a_m * (s0 * s0 - self.qs0)
        self.qs1 += a_m * (s1 * s1 - self.qs1)
        if j < self.n_watch:
            return None
        floor, r_floor, thr = self.floor, self.r_floor, self.thr
        r0 = self.pe0 / (self.ps0 if self.ps0 > floor else floor)
        r1 = self.pe1 / (self.ps1 if self.ps1 > floor else floor)
        b0 = self.qe0 / (self.qs0 if self.qs0 > floor else floor)
        b1 = self.qe1 / (self.qs1 if self.qs1 > floor else floor)
        if b0 < self.rmin0:
            self.rmin0 = b0 if b0 > r_floor else r_floor
        if b1 < self.rmin1:
            self.rmin1 = b1 if b1 > r_floor else r_floor
        if r0 > thr * self.rmin0 or r1 > thr * self.rmin1:
            return "sprung" if r0 > thr * self.rmin0 else "unsprung"
        return None

    def clipping(self, clip: int) -> float:
        """Take one sample's clip bits; the smoothed fraction of samples at a limit."""
        self.clip_ema += self.a_c * ((1.0 if clip & (CLIP_STROKE | CLIP_VELOCITY) else 0.0) - self.clip_ema)
        return self.clip_ema


class _SampleLoop:
    """One run of :class:`Runner`, sample by sample: the states of the module docstring, the
    actuator chain (leaky integrator, stroke and velocity limits), adaptation and watchdog.

    Made at rest before the backend opens (the plan's signals as lists, the ID filter); each
    sample of :meth:`run` reads the backend, then :meth:`receive` (sample counter, lost
    samples), :meth:`advance` (the state transitions on the sample clock: :meth:`_end_idle`,
    :meth:`_end_identify`, :meth:`_end_hold`, :meth:`_end_control`), :meth:`check_sensors`,
    :meth:`drive_source`, :meth:`limit_command`, the write, :meth:`adapt_and_watch`, the log
    row and :meth:`progress_ramp`. Faults and the stop reason go to the runner's outward
    results (``faults``, ``stop_reason``, ``notes``, ...). Its fields stay readable after an
    exception (state, last sample, command) for the ramp to zero.
    """

    def __init__(self, runner: Runner):
        o, pl = runner.options, runner.plan
        self.runner = runner
        self.options = o
        self.plan = pl
        self.backend = runner.backend
        fs = pl.fs
        self.dt = dt = 1.0 / fs
        ident, ctrl = runner.settings["identification"], runner.settings["control"]
        self.ctrl = ctrl

        # --- constants of the hot path
        self.lam = math.exp(-2.0 * math.pi * o.drift_corner_hz * dt)
        self.stroke = o.stroke_m
        self.dx_max = o.velocity_limit_m_s * dt
        self.arange = o.accel_range_g
        rd_gain = 0.5 * (1.0 + np.cos(np.pi * (np.arange(pl.n_ramp_down) + 1) / pl.n_ramp_down))
        rd_gain[-1] = 0.0
        self.rd_gain = rd_gain.tolist()
        self.exc = pl.excitation.tolist()
        self.ref = pl.reference.tolist()
        self.des_s, self.des_u = pl.desired[:, 0].tolist(), pl.desired[:, 1].tolist()
        self.mu_factor = pl.mu_factor.tolist()
        self.scale = pl.scale
        self.delay = ctrl["delay"]
        self.drive_limit = ctrl["drive_limit"]
        self.c_leak = ctrl["leakage"]
        self.id_norm = ident["normalized"]
        self.id_leak = ident["leakage"]
        self.eps = o.nlms_eps
        self.mu_id = pl.mu_id
        self.max_burst = int(o.max_lost_burst)
        self.period_ns = int(round(1e9 * dt))
        self.silence_ticks = max(1, int(round(getattr(self.backend, "timeout_s", dt) * fs)))

        # --- run state
        self.counts = {"samples": 0, "lost": 0, "lost_bursts": 0, "silences": 0, "clipped_stroke": 0, "clipped_velocity": 0, "clipped_drive": 0, "deadline_misses": 0}
        self.state = IDLE
        self.state_start = 0
        self.end_of_state = pl.n_idle
        self.id_state = lms.init(ident["n_taps"]) if pl.n_id else None
        self.val_sums = [0.0, 0.0, 0.0, 0.0]  # Σe² sprung, unsprung, Σy² sprung, unsprung over the validation segment
        self.models = pl.models
        self.fx_state = None
        self.hold_work = None
        self.adapting = True
        self.ramp_from = None  # state whose source the ramp-down keeps playing
        self.src_start = 0  # ... from this sample of that state's source
        self.ramp_j = 0
        self.x_int = 0.0
        self.cmd = 0.0
        self.watch = _Watchdog(o, fs)
        self.last_seq = -1
        self.seq0 = None
        self.t_last_sample = 0.0
        self.t0_wall = 0.0
        self.compute: list[float] = []
        self.latency: list[float] = []
        self.states_log: list[int] = []

    # ------------------------------------------------------------------ the loop
    def run(self, writer) -> None:
        """Read, act and log every sample until stopped (after the ramp-down, ``stopped_s`` at
        zero); exceptions propagate (the runner ramps to zero then)."""
        backend = self.backend
        append = writer.append
        maybe_flush = writer.maybe_flush
        compute, latency, states_log = self.compute, self.latency, self.states_log
        counts = self.counts
        perf = time.perf_counter_ns
        dt, period_ns, t0_wall = self.dt, self.period_ns, self.t0_wall
        self.t_last_sample = perf() / 1e9
        while True:
            sample = backend.read()
            now_ns = perf()
            if sample is None:
                if self.on_silence(now_ns):
                    break
                continue
            seq, ys, yu, lost_now = self.receive(sample, now_ns)
            self.advance(seq)
            ys_ok, yu_ok = self.check_sensors(seq, ys, yu)
            j, v, clip = self.drive_source(seq)
            st_cmd = self.state
            clip = self.limit_command(v, st_cmd, clip)
            t_write = perf()
            backend.write(self.cmd)
            t_written = perf()
            t0, t1, e0, e1 = self.adapt_and_watch(seq, j, st_cmd, v, ys_ok, yu_ok, clip)
            if clip:
                self.count_clips(clip)
            t_done = perf()
            w_ns = t_written - t_write
            if t_done - now_ns > period_ns:
                counts["deadline_misses"] += 1
            c_us = (t_done - now_ns - w_ns) * 1e-3
            l_us = (t_written - now_ns) * 1e-3
            compute.append(c_us)
            latency.append(l_us)
            states_log.append(st_cmd)
            append((seq, seq * dt, st_cmd, ys, yu, t0, t1, e0, e1, v, self.cmd, clip, lost_now if lost_now > 0 else 0, c_us, l_us, w_ns * 1e-3, now_ns * 1e-9 - t0_wall))
            maybe_flush()
            if self.progress_ramp(seq, st_cmd):
                break

    def on_silence(self, now_ns: int) -> bool:
        """Nothing from the target within the backend's timeout: ramping, the ramp goes on on
        our own clock (the target also ramps on silence); in an active state a silence longer
        than ``max_silence_s`` is a fault. True when the run is over (stopped)."""
        self.counts["silences"] += 1
        state = self.state
        if state == RAMP_DOWN:
            self.ramp_j += self.silence_ticks
            if self.ramp_j >= self.plan.n_ramp_down:
                self.state, self.state_start = STOPPED, self.last_seq + 1
                self.x_int = self.cmd = 0.0
            self.backend.write(self.cmd)
        elif state == STOPPED:
            return True
        else:
            silent_for = now_ns / 1e9 - self.t_last_sample
            if silent_for > self.options.max_silence_s:
                self.fault("lost_samples", self.last_seq, f"no sample for {silent_for * 1e3:.0f} ms")
        return False

    def receive(self, sample, now_ns: int):
        """Take a sample ``(target seq, sprung_g, unsprung_g)``: the run's sample counter (from 0),
        and the samples lost before it. Returns ``(seq, sprung_g, unsprung_g, lost)``."""
        seq, ys, yu = sample
        if self.seq0 is None:
            self.seq0 = seq
        seq -= self.seq0
        self.t_last_sample = now_ns / 1e9
        lost_now = seq - self.last_seq - 1
        last_seq_before = self.last_seq
        self.last_seq = seq
        self.counts["samples"] += 1
        if lost_now > 0:
            self.on_lost(lost_now, last_seq_before, seq)
        return seq, ys, yu, lost_now

    def on_lost(self, lost_now: int, last_seq_before: int, seq: int) -> None:
        """``lost_now`` samples lost before ``seq``: counted; ramping, the ramp skips them; a
        burst over ``max_lost_burst`` is a fault; else the tap lines advance over them (no
        adaptation, no command)."""
        counts = self.counts
        counts["lost"] += lost_now
        counts["lost_bursts"] += 1
        state = self.state
        if state == RAMP_DOWN:
            self.ramp_j += lost_now
        elif lost_now > self.max_burst and state != STOPPED:
            self.fault("lost_samples", seq, f"{lost_now} consecutive samples lost before sample {seq}")
        elif state == IDENTIFY or state == CONTROL:
            pl, zero2 = self.plan, (0.0, 0.0)
            for k in range(last_seq_before + 1, seq):
                jk = k - self.state_start
                if state == IDENTIFY and 0 <= jk < pl.n_id:
                    self.id_state, _, _ = lms.step(self.id_state, self.exc[jk], zero2, self.mu_id, adapt=False)
                elif state == CONTROL and 0 <= jk < pl.n_control:
                    self.fx_state, u_k, _ = fxlms.command(self.fx_state, self.ref[jk], self.drive_limit)
                    self.fx_state, _ = fxlms.adapt(self.fx_state, u_k, zero2, zero2, zero2, None, 0.0, False)

    # ------------------------------------------------------------------ states
    def advance(self, seq: int) -> None:
        """The state transitions on the sample clock: a stop signal starts the ramp-down; each
        state that has run its length ends (hold: once its work is done)."""
        r = self.runner
        if r._stop_signal is not None and self.state not in (RAMP_DOWN, STOPPED):
            if r.stop_reason is None:
                r.stop_reason = "signal"
                r.notes.append(f"stopped by signal {signal.Signals(r._stop_signal).name}")
            self.begin_ramp_down(seq)
        while self.state not in (RAMP_DOWN, STOPPED) and seq >= self.end_of_state:
            state = self.state
            if state == IDLE:
                self._end_idle()
            elif state == IDENTIFY:
                self._end_identify()
            elif state == HOLD:
                if not self._end_hold(seq):
                    break
            elif state == CONTROL:
                self._end_control(seq)

    def _enter(self, state: int, n: int) -> None:
        """Start ``state`` where the last one ended, for ``n`` samples."""
        self.state, self.state_start, self.end_of_state = state, self.end_of_state, self.end_of_state + n

    def _end_idle(self) -> None:
        """idle → identify (or → hold with the given models)."""
        pl = self.plan
        if pl.n_id:
            self._enter(IDENTIFY, pl.n_id)
            self.watch.reset()
        else:
            self._enter(HOLD, pl.n_hold)
            self.hold_work = _HoldWork(pl, self.models, self.ctrl, self.runner._steps)

    def _end_identify(self) -> None:
        """identify (and its validation segment) → hold: the models are the final weights; the
        validation error of the segment they were held fixed on."""
        pl = self.plan
        self.models = self.id_state.weights.copy()
        self.runner.validation_rms_error_pct = _validation_pct(self.val_sums)
        self._enter(HOLD, pl.n_hold)
        self.hold_work = _HoldWork(pl, self.models, self.ctrl, self.runner._steps)

    def _end_hold(self, seq: int) -> bool:
        """hold → control once the hold work is done: the control steps from the filtered
        reference powers measured here, the initial controller, the FxLMS state. False while
        the work is still going (hold is extended sample by sample) or on a warm-start fault."""
        r, pl, ctrl, hw = self.runner, self.plan, self.ctrl, self.hold_work
        if not hw.done:
            self.end_of_state = seq + 1  # wait for the slices to finish
            return False
        r.filtered_reference_power = hw.power
        r.whitening = hw.whitening
        if hw.error is not None:
            self.fault("warm_start", seq, hw.error)
            return False
        mu_c = r._steps(hw.power)
        if np.any(hw.power <= 0):
            r.notes.append("a filtered reference has zero power (model of zeros?); its step is 0")
        if hw.solve_s is not None:
            r.notes.append(f"control.init: wiener solved in {hw.solve_s:.3g} s during hold "
                           f"({max(0.0, (seq - self.state_start - pl.n_hold) / pl.fs):.3g} s beyond hold_s)")
        r.mu_control = mu_c
        w0 = hw.w0 if hw.w0 is not None else pl.w0
        r.initial_controller = None if w0 is None else np.array(w0, float)
        self.fx_state = fxlms.init(ctrl["n_taps"], self.models, variant=ctrl["variant"], whitening=hw.whitening, w0=w0)
        self._enter(CONTROL, pl.n_control)
        self.watch.reset()
        return True

    def _end_control(self, seq: int) -> None:
        """control → ramp-down: the run completed."""
        r = self.runner
        r.stop_reason = r.stop_reason or "completed"
        self.begin_ramp_down(seq)

    def fault(self, reason: str, seq: int, detail: str) -> None:
        """Record a fault (and the weights at the first one), then ramp down."""
        r, state = self.runner, self.state
        r.faults.append({"reason": reason, "state": STATES[state], "seq": seq, "t_s": seq * self.dt, "detail": detail})
        r.stop_reason = "fault"
        if state in (IDENTIFY, CONTROL) and not r.weights_at_fault:
            w = self.id_state.weights if state == IDENTIFY else self.fx_state.weights
            r.weights_at_fault = {STATES[state]: w.copy()}
        self.begin_ramp_down(seq)

    def begin_ramp_down(self, seq: int) -> None:
        """Freeze the weights and fade the command out, still playing the current state's source."""
        if self.state in (RAMP_DOWN, STOPPED):
            return
        self.ramp_from = self.state
        self.src_start = self.state_start
        self.adapting = False
        self.state = RAMP_DOWN
        self.state_start = seq
        self.ramp_j = 0

    # ------------------------------------------------------------------ one sample
    def check_sensors(self, seq: int, ys: float, yu: float):
        """Non-finite or over-range accelerometer readings are faults (before the ramp-down).
        Returns the readings ``(sprung, unsprung)`` [G] to adapt on (zeros when not finite)."""
        arange = self.arange
        if math.isfinite(ys) and math.isfinite(yu):
            if (ys >= arange or ys <= -arange or yu >= arange or yu <= -arange) and self.state < RAMP_DOWN:
                self.fault("over_range", seq, f"accelerometer read {ys:.3g}, {yu:.3g} G, range ±{arange:g} G")
            return ys, yu
        if self.state < RAMP_DOWN:
            self.fault("non_finite", seq, f"accelerometer read {ys!r}, {yu!r}")
        return 0.0, 0.0

    def drive_source(self, seq: int):
        """The drive for this sample before the command goes out [m/s]: the excitation
        (identify), the controller's output (control; its drive-limit clip bit), the source of
        the state being ramped down, else 0. Returns ``(j = sample of the state, drive, clip bits)``."""
        state, pl = self.state, self.plan
        j = seq - self.state_start
        v = 0.0
        clip = 0
        if state == IDENTIFY:
            v = self.exc[j]
        elif state == CONTROL:
            self.fx_state, v, dclip = fxlms.command(self.fx_state, self.ref[j], self.drive_limit)
            if dclip:
                clip |= CLIP_DRIVE
            if not math.isfinite(v):
                self.fault("non_finite", seq, f"controller output {v!r}")
                v = 0.0
        elif state == RAMP_DOWN:
            js = seq - self.src_start
            if self.ramp_from == IDENTIFY:
                v = self.exc[js] if 0 <= js < pl.n_id else 0.0
            elif self.ramp_from == CONTROL and 0 <= js < pl.n_control:
                self.fx_state, v, _ = fxlms.command(self.fx_state, self.ref[js], self.drive_limit)
                if not math.isfinite(v):
                    v = 0.0
        return j, v, clip

    def limit_command(self, v: float, st_cmd: int, clip: int) -> int:
        """Integrate the drive ``v`` (leaky), fade it (ramp-down) or zero it (stopped), limit
        stroke and velocity (anti-windup: the integrator holds the limited value); sets
        ``cmd`` [m]. Returns the clip bits."""
        x_new = self.lam * self.x_int + v * self.dt
        if st_cmd == RAMP_DOWN:
            target = (self.rd_gain[self.ramp_j] if self.ramp_j < self.plan.n_ramp_down else 0.0) * x_new
        elif st_cmd == STOPPED:
            target = 0.0
        else:
            target = x_new
        stroke, dx_max, cmd = self.stroke, self.dx_max, self.cmd
        if target > stroke:
            target, clip = stroke, clip | CLIP_STROKE
        elif target < -stroke:
            target, clip = -stroke, clip | CLIP_STROKE
        dx = target - cmd
        if dx > dx_max:
            target, clip = cmd + dx_max, clip | CLIP_VELOCITY
        elif dx < -dx_max:
            target, clip = cmd - dx_max, clip | CLIP_VELOCITY
        self.cmd = target
        self.x_int = x_new if st_cmd == RAMP_DOWN else (0.0 if st_cmd == STOPPED else target)
        return clip

    def adapt_and_watch(self, seq: int, j: int, st_cmd: int, v: float, ys: float, yu: float, clip: int):
        """After the command is out: adapt (identify: LMS, the validation segment held fixed;
        control: FxLMS; hold: a slice of the hold work) and watch the adapting state. Returns
        the logged targets and errors ``(t0, t1, e0, e1)``."""
        t0 = t1 = e0 = e1 = 0.0
        if st_cmd == IDENTIFY:
            t0, t1, e0, e1 = self._adapt_identify(j, v, ys, yu)
            s0, s1 = ys, yu
        elif st_cmd == CONTROL:
            t0, t1, e0, e1 = self._adapt_control(j, v, ys, yu)
            s0, s1 = t0, t1
        elif st_cmd == HOLD:
            self.hold_work.slice()
        if (st_cmd == IDENTIFY or st_cmd == CONTROL) and self.state == st_cmd:
            if not (math.isfinite(e0) and math.isfinite(e1)):
                self.fault("non_finite", seq, "adaptation error is not finite")
            else:
                which = self.watch.diverging(j, e0, e1, s0, s1)
                if which is not None:
                    o = self.options
                    self.fault("divergence", seq, f"{which} error power rose {o.divergence_db:g} dB above its running minimum (relative to the signal's power; minimum of the {o.watch_min_tau_s:g} s average)")
            clip_ema = self.watch.clipping(clip)
            if clip_ema > self.options.clip_fraction and self.state < RAMP_DOWN:
                self.fault("clipping", seq, f"{clip_ema * 100:.0f}% of recent samples hit the stroke or velocity limit")
        return t0, t1, e0, e1

    def _adapt_identify(self, j: int, v: float, ys: float, yu: float):
        """One LMS step of both paths on the excitation ``v`` just written; on the validation
        segment (after ``n_id_adapt``) the models are held fixed and its error sums kept.
        Returns ``(model output sprung, unsprung, error sprung, unsprung)``."""
        frozen = j >= self.plan.n_id_adapt  # the validation segment: the models held fixed
        self.id_state, yhat, err = lms.step(self.id_state, v, (ys, yu), self.mu_id, normalized=self.id_norm, eps=self.eps,
                                            leakage=self.id_leak, adapt=self.adapting and not frozen)
        t0, t1 = float(yhat[0]), float(yhat[1])
        e0, e1 = float(err[0]), float(err[1])
        if frozen:
            val = self.val_sums
            val[0] += e0 * e0
            val[1] += e1 * e1
            val[2] += ys * ys
            val[3] += yu * yu
        return t0, t1, e0, e1

    def _adapt_control(self, j: int, v: float, ys: float, yu: float):
        """One FxLMS step on the delayed desired response (the step times the schedule's
        multiplier). Returns ``(target sprung, unsprung, error sprung, unsprung)``."""
        t0 = t1 = 0.0
        jd = j - self.delay
        if jd >= 0:
            t0, t1 = self.des_s[jd], self.des_u[jd]
        mu_k = self.runner.mu_control * self.mu_factor[j]
        self.fx_state, err = fxlms.adapt(self.fx_state, v, (ys, yu), (t0, t1), mu_k, None if self.scale is None else self.scale[j],
                                         self.c_leak, self.adapting)
        return t0, t1, float(err[0]), float(err[1])

    def count_clips(self, clip: int) -> None:
        counts = self.counts
        if clip & CLIP_STROKE:
            counts["clipped_stroke"] += 1
        if clip & CLIP_VELOCITY:
            counts["clipped_velocity"] += 1
        if clip & CLIP_DRIVE:
            counts["clipped_drive"] += 1

    def progress_ramp(self, seq: int, st_cmd: int) -> bool:
        """After the sample: the ramp-down advances (then → stopped); stopped ends the run
        after ``stopped_s`` at zero. True when the run is over."""
        if st_cmd == RAMP_DOWN:
            self.ramp_j += 1
            if self.ramp_j >= self.plan.n_ramp_down:
                self.state, self.state_start = STOPPED, seq + 1
        elif st_cmd == STOPPED:
            if seq - self.state_start + 1 >= self.plan.n_stopped and self.cmd == 0.0:
                return True
        return False


def _initial_weights(ctrl: dict, init_weights):
    """``control.init: file``'s controller ``(n_taps,)`` (checked), else None; ValueError naming the key."""
    init = ctrl.get("init", "zeros")
    if init != "file":
        if init_weights is not None:
            raise ValueError(f"control.init: init_weights are for init: file (init is {init!r})")
        return None
    if init_weights is None:
        raise ValueError("control.init_file: init: file needs the controller's weights (qcar rig loads control.init_file)")
    w = np.array(init_weights, dtype=float)
    if w.shape != (ctrl["n_taps"],) or not np.all(np.isfinite(w)):
        raise ValueError(f"control.init_file: the weights must be {ctrl['n_taps']} finite numbers (control.n_taps), got shape {w.shape}")
    return w


class _WienerWorker:
    """``control.init: wiener`` solved off the 1 kHz loop: a daemon thread runs
    :func:`qcar_jax.common.warmstart.wiener_controller` on the identified models and the desired record
    (numpy only; path weights the raw steps, eq 23's fixed point). The interpreter's switch
    interval is cut to 0.2 ms while it runs so the loop thread gets the GIL back promptly."""

    SWITCH_S = 2e-4

    def __init__(self, models, record, ctrl: dict, mu):
        from qcar_jax.common import warmstart

        self.w0 = None
        self.error = None
        self.solve_s = None
        c = warmstart.step_path_weights(mu, record, ctrl["power_normalization"] is not None)
        ref = ctrl["reference"] if isinstance(ctrl["reference"], str) else list(ctrl["reference"])

        def solve():
            t0 = time.perf_counter()
            try:
                self.w0 = warmstart.wiener_controller(models, record, ctrl["n_taps"], ctrl["delay"], reference=ref, path_weights=c)
            except (ValueError, np.linalg.LinAlgError) as exc:
                self.error = f"control.init: wiener: the least-squares controller cannot be computed: {exc}"
            self.solve_s = time.perf_counter() - t0

        import sys

        self._switch = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch, self.SWITCH_S))
        self._thread = threading.Thread(target=solve, name="qcar-wiener", daemon=True)
        self._thread.start()

    @property
    def done(self) -> bool:
        if self._thread.is_alive():
            return False
        self.close()
        return True

    def close(self) -> None:
        """Restore the switch interval (the thread, a daemon, is left to finish on its own)."""
        if self._switch is not None:
            import sys

            sys.setswitchinterval(self._switch)
            self._switch = None


class _HoldWork:
    """Slices of work done while holding, a few hundred µs per tick: the filtered reference
    through the new models (its power P_f,i) and, for the prewhitened variant, the whitening
    filters (:func:`qcar_jax.rig.fxlms.whitening_filter`, computed from lag sums accumulated
    slice by slice, then a second pass for the power of the whitened signal)."""

    SLICE = 4096
    ORDER = 16  # whitening order and diagonal loading: the JAX kernel's defaults
    LOADING = 1e-3

    def __init__(self, plan: Plan, models, ctrl, steps=None):
        self.plan, self.ctrl, self.steps = plan, ctrl, steps
        self.worker = None  # control.init: wiener, started once P_f is known
        self.w0 = None
        self.error = None
        self.solve_s = None
        self.r = plan.reference
        self.models = np.asarray(models, dtype=float)
        self.n = self.r.shape[0]
        self.pos = 0
        self.prewhiten = ctrl["variant"] == "prewhitened"
        self.f = np.empty((self.n, 2)) if self.prewhiten else None
        self.sumsq = np.zeros(2)
        self.lags = np.zeros((2, self.ORDER + 1))
        self.a = None
        self.zi = None
        self.vsq = np.zeros(2)
        self.whitening = None
        self.power = np.full(2, np.nan)
        self.done = False
        self._signals_done = False

    def slice(self) -> None:
        if self.done:
            return
        if not self._signals_done:
            self._signal_slice()
            self._signals_done, self.done = self.done, False
            if not self._signals_done:
                return
            if self.ctrl.get("init", "zeros") != "wiener":
                self.done = True
                return
            self.worker = _WienerWorker(self.models, self.plan.record, self.ctrl, self.steps(self.power))
            return
        if self.worker.done:
            self.w0, self.error, self.solve_s = self.worker.w0, self.worker.error, self.worker.solve_s
            self.done = True

    def _signal_slice(self) -> None:
        import scipy.signal

        n, s = self.n, self.pos
        e = min(n, s + self.SLICE)
        if self.a is None:
            L = self.models.shape[1]
            lo = max(0, s - (L - 1))
            seg = self.r[lo:e]
            for i in range(2):
                fi = scipy.signal.fftconvolve(seg, self.models[i])[s - lo : e - lo]
                self.sumsq[i] += float(fi @ fi)
                if self.prewhiten:
                    self.f[s:e, i] = fi
                    f = self.f[:, i]
                    for m in range(self.ORDER + 1):
                        t0 = max(s, m)
                        if t0 < e:
                            self.lags[i, m] += float(f[t0:e] @ f[t0 - m : e - m])
            self.pos = e
            if e >= n:
                self.power = self.sumsq / n
                if not self.prewhiten:
                    self.done = True
                    return
                # solve the normal equations (as fxlms.whitening_filter), then measure A ∗ f
                tiny = np.finfo(float).tiny
                p = self.ORDER
                idx = np.abs(np.arange(p)[:, None] - np.arange(p)[None, :])
                a = np.empty((2, p + 1))
                for i in range(2):
                    lags = self.lags[i] / n
                    col = lags[:p].copy()
                    col[0] = lags[0] * (1.0 + self.LOADING) + tiny
                    a[i] = np.concatenate([[1.0], -np.linalg.solve(col[idx], lags[1 : p + 1])])
                self.a = a
                self.zi = np.zeros((2, p))
                self.pos = 0
            return
        for i in range(2):
            v, self.zi[i] = scipy.signal.lfilter(self.a[i], [1.0], self.f[s:e, i], zi=self.zi[i])
            self.vsq[i] += float(v @ v)
        self.pos = e
        if e >= n:
            tiny = np.finfo(float).tiny
            gain = np.sqrt(self.sumsq / n / (self.vsq / n + tiny))
            self.whitening = self.a * gain[:, None]
            self.f = None
            self.done = True
