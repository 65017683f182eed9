"""The multi-channel rig (issue #19 item 6): its settings file and exporter, the numpy
multi-channel FxLMS against the JAX scan, the runner on the full car (a fault on one channel
ramps every actuator down together; an exception likewise; the log keeps every sample), the
per-channel UDP datagrams end to end, the DAQmx channel lists, and `qcar rig` on an exported file.
Short signals and few taps throughout (CI time)."""

import math
import os
import socket
import threading
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qcar_jax import fxlms_multi as jax_multi
from qcar_jax import plant
from qcar_jax.common import model_files, plant_numpy, road
from qcar_jax.rig import backends, fxlms_multi, runner_multi, wire
from qcar_jax.rig.log import STATES, read_log
from qcar_jax.rig.runner import CLIP_DRIVE, CLIP_STROKE, CLIP_VELOCITY, RigError, RigOptions
from qcar_jax.spec import rig_settings as rs
from qcar_jax.spec.schema import SpecError

import _rig_multi_reference as reference_step  # the per-sample step before the single-call rewrite

FS = 1000.0
NAMES = plant_numpy.FULL_CAR_OUTPUTS
L, N, DELAY = 48, 24, 6
OPTS = RigOptions(ramp_s=0.1, idle_s=0.02, hold_s=0.02, stopped_s=0.02, ramp_down_s=0.05, watch_delay_s=0.2)


@pytest.fixture(scope="module")
def car():
    """Models (8, 4, L) (the true paths behind the one-sample delay), 1.2 s of road response."""
    models = plant_numpy.full_car_paths(L, FS)
    p = plant_numpy.full_car_params()
    u = road.wheel_velocities(road.ISO8608_CLASSES["C"], 20.0, 1200, FS, p["a"] + p["b"], seed=3, coherence=0.3)
    desired = plant_numpy.simulate(plant_numpy.discretize(plant_numpy.full_car_ss(), FS, "zoh"), u)
    return models, desired


@pytest.fixture(scope="module")
def settings(car, tmp_path_factory):
    d = tmp_path_factory.mktemp("fc")
    spec = rs.full_car_best(d, models=car[0], n_taps=N, delay=DELAY, mu_normalized=0.05, fs=FS)
    return d, spec


# --------------------------------------------------------------------------- settings + exporter
def test_exporter_round_trip_and_files(car, settings):
    d, spec = settings
    back = rs.MultiRigSettings.from_rig(d / "best.yaml")
    assert back == spec and rs.settings_schema(d / "best.yaml") == rs.MULTI_SCHEMA
    assert back.error_index == tuple(range(8)) and back.reference_mix.shape == (8, 4)
    np.testing.assert_array_equal(model_files.load_multi_models(d / "best_models.npz", NAMES, rs.FULL_CAR_COMMANDS, L), car[0])
    # the quarter-car example stays what it was
    assert rs.settings_schema(rs.example()) == rs.SCHEMA and rs.validate(rs.example()) == rs.example()
    # per-channel mu and per-actuator limits, written and read back
    w = np.random.default_rng(0).standard_normal((4, 4, N)) * 1e-3
    spec2 = rs.full_car_best(d / "b", models=car[0], n_taps=N, delay=DELAY, mu_normalized=np.linspace(0.01, 0.08, 8),
                             weights=w, stroke_m=[0.05, 0.05, 0.04, 0.04], drive_limit=0.5)
    back2 = rs.MultiRigSettings.from_rig(d / "b" / "best.yaml")
    assert back2.mu_normalized == pytest.approx(np.linspace(0.01, 0.08, 8), abs=1e-15)
    assert back2.stroke_m == (0.05, 0.05, 0.04, 0.04) and back2.drive_limit == (0.5,) * 4 and back2.init == "file"
    np.testing.assert_array_equal(model_files.load_multi_controller(d / "b" / "best_controller.npz", (4, 4, N)), w)
    assert spec2 == back2


@pytest.mark.parametrize("change, key", [
    ({"control": {"mu_normalized": {"sprung_fl": 0.1}}}, "control.mu_normalized.sprung_fr"),
    ({"control": {"error_channels": ["unsprung_fl", "bogus"]}}, "control.error_channels"),
    ({"control": {"delay": N}}, "control.delay"),
    ({"control": {"variant": "prewhitened"}}, "control.variant"),
    ({"limits": {"stroke_m": {"fl": 0.1, "fr": 0.1, "rl": 0.1}}}, "limits.stroke_m.rr"),
    ({"limits": {"velocity_m_s": {"front": 1.0}}}, "limits.velocity_m_s.front"),
    ({"channels": {"commands": ["fl", "fl"]}}, "channels.commands"),
    ({"control": {"reference": [[1.0, 0.0]] * 7}}, "control.reference"),
])
def test_settings_errors_name_the_key(settings, change, key):
    m = settings[1].to_rig()
    for section, values in change.items():
        m[section] = {**m[section], **values}
    with pytest.raises(SpecError) as exc:
        rs.MultiRigSettings.from_rig(m)
    assert str(exc.value).startswith(key + ":"), str(exc.value)


def test_models_file_must_match_the_channels(car, tmp_path):
    model_files.dump_multi_models(tmp_path / "m.npz", car[0], NAMES[::-1], rs.FULL_CAR_COMMANDS)
    with pytest.raises(ValueError, match="names .* differ from the settings' channels"):
        model_files.load_multi_models(tmp_path / "m.npz", NAMES, rs.FULL_CAR_COMMANDS)
    with pytest.raises(ValueError, match="have 48 taps but identification.n_taps is 50"):
        model_files.dump_multi_models(tmp_path / "n.npz", car[0], NAMES, rs.FULL_CAR_COMMANDS)
        model_files.load_multi_models(tmp_path / "n.npz", NAMES, rs.FULL_CAR_COMMANDS, 50)


# --------------------------------------------------------------------------- the numpy step = the JAX scan
def _filtered(models, r, err_idx):
    """f (n, n_e, n_act, n_ref) = ĥ_oi ∗ r_r by direct convolution (an independent reference)."""
    n = r.shape[0]
    return np.stack([[[np.convolve(r[:, q], models[o, i])[:n] for q in range(r.shape[1])] for i in range(models.shape[1])]
                     for o in err_idx]).transpose(3, 0, 1, 2)


@pytest.mark.parametrize("variant, leakage, error_channels", [("fxlms", 0.0, list(range(8))), ("modified", 1e-3, [0, 5, 6, 7])])
def test_numpy_multi_fxlms_equals_jax(car, variant, leakage, error_channels):
    """The rig's per-sample step in the loop the rig makes (the response read at tick k answers
    the commands up to k-1; models with that delay) = fxlms_multi.run (the JAX scan of
    fxlms_multi.step) with dac_delay=1, float64, to 1e-9 — errors, drives, final weights."""
    models, desired = car
    n = 300
    desired = desired[:n]
    mats = plant_numpy.discretize(plant_numpy.full_car_ss(), FS, "zoh")
    dss = plant.StateSpace(*(jnp.asarray(m) for m in mats), 1.0 / FS)
    w0 = np.random.default_rng(1).standard_normal((4, 4, N)) * 1e-3
    err = error_channels
    r = desired[:, 4:]  # the four unsprung desired responses
    f = _filtered(models, r, err)
    p_f = runner_multi.filtered_reference_power(models, r, err)
    np.testing.assert_allclose(p_f, np.sum(np.mean(f**2, axis=0), axis=(1, 2)), rtol=1e-12)
    mu = 0.2 / (N * p_f)  # μ_n = 0.2 per error channel
    d_del = np.concatenate([np.zeros((DELAY, 8)), desired[: n - DELAY]])
    inputs = jax_multi.MultiInputs(jnp.asarray(r), jnp.asarray(f), jnp.asarray(d_del), jnp.asarray(d_del[:, err]))
    params = jax_multi.make_params(dss, models[err], mu, err, leakage=leakage, drive_limit=0.05, dtype=jnp.float64)
    state = jax_multi.init(N, dss, 4, len(err), L, dac_delay=1, w0=w0, dtype=jnp.float64)
    final, out = jax.jit(jax_multi.run, static_argnames="variant")(state, inputs, params, variant=variant)

    st = fxlms_multi.init(N, models, err, n_ref=4, variant=variant, w0=w0)
    car_plant = plant_numpy.LinearFullCar(FS)
    u_prev = np.zeros(4)
    errs, drives = np.zeros((n, 8)), np.zeros((n, 4))
    for k in range(n):
        y = car_plant.step(u_prev)
        u, _ = fxlms_multi.command(st, r[k], np.full(4, 0.05))
        errs[k] = fxlms_multi.adapt(st, u, y, d_del[k], mu, leakage)
        drives[k] = u_prev = u
    assert np.max(np.abs(errs - np.asarray(out.error))) <= 1e-9 * np.max(np.abs(errs))
    assert np.max(np.abs(drives - np.asarray(out.drive))) <= 1e-9 * np.max(np.abs(drives))
    w = fxlms_multi.weights_matrix(st.weights)
    assert np.max(np.abs(w - np.asarray(final.weights))) <= 1e-9 * np.max(np.abs(w))
    assert np.any(np.abs(drives) == 0.05) and np.max(np.abs(w - w0)) > 1e-2 * np.max(np.abs(w0))  # limit hit, W adapted


def test_numpy_multi_step_equals_the_reference_step(car):
    """The single-call step (drives, filtered-reference ring, one matmul per stage) = the
    per-sample step it replaced (tests/_rig_multi_reference.py), float64, to 1e-12, over 2000
    samples with every option on: the modified error, an initial controller, drive limits that
    clip, leakage, a subset of error channels, held adaptation for 300 samples, models longer
    than the controller (L > N: one reference ring for both). (fxlms: the runner test below.)"""
    models, desired = car
    variant, mu_n, leakage, error_channels = "modified", 0.05, 2e-3, [0, 5, 6, 7]
    n = 2000
    reps = -(-n // desired.shape[0])
    d = np.tile(desired, (reps, 1))[:n]
    r = d[:, 4:]
    w0 = np.random.default_rng(2).standard_normal((4, 4, N)) * 1e-3
    mu = mu_n / (N * runner_multi.filtered_reference_power(models, r, error_channels))
    lim = np.array([0.3, 0.25, 0.35, 0.3])
    old = reference_step.init(N, models, error_channels, n_ref=4, variant=variant, w0=w0)
    new = fxlms_multi.init(N, models, error_channels, n_ref=4, variant=variant, w0=w0)
    plants = plant_numpy.LinearFullCar(FS), plant_numpy.LinearFullCar(FS)
    u_old = u_new = np.zeros(4)
    got = {k: np.zeros((n, m)) for k, m in (("e_old", 8), ("e_new", 8), ("u_old", 4), ("u_new", 4))}
    clips = 0
    e_out = np.empty(8)
    for k in range(n):
        dk = d[k - DELAY] if k >= DELAY else np.zeros(8)
        on = not 1000 <= k < 1300
        y_old, y_new = plants[0].step(u_old), plants[1].step(u_new)
        u_old, c_old = reference_step.command(old, r[k], lim)
        u_new, c_new = fxlms_multi.command(new, r[k], lim)
        np.testing.assert_array_equal(c_new, c_old)
        clips += int(c_old.sum())
        got["e_old"][k] = reference_step.adapt(old, u_old, y_old, dk, mu, leakage, on)
        got["e_new"][k] = fxlms_multi.adapt(new, u_new, y_new, dk, mu, leakage, on, out=e_out)
        got["u_old"][k], got["u_new"][k] = u_old, u_new
    for what in ("e", "u"):
        a, b = got[f"{what}_old"], got[f"{what}_new"]
        assert np.max(np.abs(b - a)) <= 1e-12 * np.max(np.abs(a)), what
    w_old, w_new = reference_step.weights_matrix(old.weights), fxlms_multi.weights_matrix(new.weights)
    assert np.max(np.abs(w_new - w_old)) <= 1e-12 * np.max(np.abs(w_old))
    assert 0.01 * n * 4 < clips < 0.5 * n * 4  # the limit clipped some samples, not most
    assert np.max(np.abs(w_old - w0)) > 1.0 * np.max(np.abs(w0))  # the controller adapted


# --------------------------------------------------------------------------- the runner: faults ramp every actuator
def _corner_series(log, spec, what):
    unit = {"displacement": "_m", "drive": "_m_s", "clip": ""}[what]
    return np.stack([log.column(f"{what}_{a}{unit}") for a in spec.commands], axis=1)


def _check_all_ramped(log, spec, backend, first_ramp_row, n_ramp, failed_write=None):
    x = _corner_series(log, spec, "displacement")
    assert np.all(np.abs(x[first_ramp_row - 1]) > 0)  # every actuator was away from zero ...
    assert np.all(x[first_ramp_row + n_ramp - 1 :] == 0.0)  # ... and all are at zero together, after the ramp
    assert np.all(np.abs(x[first_ramp_row + n_ramp // 2]) > 0)  # from where each was, not a jump
    # the log keeps every sample: contiguous seq, one row per sample, every command written logged
    seq = log.column("seq")
    np.testing.assert_array_equal(seq, np.arange(seq.size))
    cmds = list(backend.commands)
    if failed_write is not None:  # the write that raised, then written again (and logged once) by the error ramp
        np.testing.assert_array_equal(cmds[failed_write], cmds[failed_write + 1])
        del cmds[failed_write]
    np.testing.assert_array_equal(np.asarray(cmds), x)


def test_fault_on_one_channel_ramps_every_actuator(car, settings, tmp_path):
    models, desired = car
    spec = settings[1]
    k_fault = 700  # in control (idle 20 + hold 20 samples before it)
    be = backends.MultiSimBackend(plant_numpy.LinearFullCar(FS), FS, fault_at={k_fault: NAMES.index("unsprung_rl")})
    r = runner_multi.MultiRunner(spec, be, desired, models, OPTS, log_path=tmp_path / "rig.log")
    s = r.run()
    assert s["stop_reason"] == "fault" and len(s["faults"]) == 1
    f = s["faults"][0]
    assert (f["reason"], f["state"], f["seq"]) == ("non_finite", "control", k_fault) and "unsprung_rl" in f["detail"]
    log = read_log(tmp_path / "rig.log")
    assert log.complete and log.end["stop_reason"] == "fault" and log.data.shape[0] == s["counts"]["samples"]
    st = log.column("state")
    first = int(np.flatnonzero(st == STATES.index("ramp_down"))[0])
    assert first == k_fault
    _check_all_ramped(log, spec, be, first, r.plan.n_ramp_down)
    assert r.weights_at_fault.shape == (4, 4, N)


def test_exception_ramps_every_actuator(car, settings, tmp_path):
    models, desired = car

    class Failing(backends.MultiSimBackend):
        def write(self, x):
            super().write(x)
            if self._seq == 600:
                raise OSError("the DAC driver went away")

    be = Failing(plant_numpy.LinearFullCar(FS), FS)
    r = runner_multi.MultiRunner(settings[1], be, desired, models, OPTS, log_path=tmp_path / "rig.log")
    with pytest.raises(RigError, match="OSError: the DAC driver went away; every actuator was ramped to zero") as exc:
        r.run()
    log = read_log(tmp_path / "rig.log")
    assert log.complete and log.end["stop_reason"] == "error" and exc.value.summary["stop_reason"] == "error"
    # the failed sample's row, then the ramp: all four together to zero
    _check_all_ramped(log, settings[1], be, 601, r.plan.n_ramp_down, failed_write=600)


def test_stop_signal_ramps_every_actuator(car, settings, tmp_path):
    models, desired = car
    holder = {}

    class Stopping(backends.MultiSimBackend):
        def read(self):
            out = super().read()
            if out[0] == 650:
                holder["runner"].request_stop()  # what SIGINT / SIGTERM / SIGHUP do
            return out

    be = Stopping(plant_numpy.LinearFullCar(FS), FS)
    r = holder["runner"] = runner_multi.MultiRunner(settings[1], be, desired, models, OPTS, log_path=tmp_path / "rig.log")
    s = r.run()
    assert s["stop_reason"] == "signal" and s["faults"] == [] and "SIGINT" in s["notes"][0]
    _check_all_ramped(read_log(tmp_path / "rig.log"), settings[1], be, 650, r.plan.n_ramp_down)


def test_stroke_limit_per_actuator_faults_and_ramps_all(car, settings, tmp_path):
    models, desired = car
    spec = settings[1].replace(stroke_m=(0.05, 0.05, 2e-3, 0.05), mu_normalized=(0.3,) * 8)
    be = backends.MultiSimBackend(plant_numpy.LinearFullCar(FS), FS)
    r = runner_multi.MultiRunner(spec, be, desired, models, OPTS, log_path=tmp_path / "rig.log")
    s = r.run()
    assert s["stop_reason"] == "fault" and s["faults"][0]["reason"] == "clipping" and "actuator rl" in s["faults"][0]["detail"]
    x = _corner_series(read_log(tmp_path / "rig.log"), spec, "displacement")
    assert np.max(np.abs(x[:, 2])) <= 2e-3 and np.max(np.abs(x[:, [0, 1, 3]])) > 2e-3  # rl alone held to its stroke
    cba = s["counts"]["clipped_by_actuator"]
    assert cba["rl"] > 0 and cba["fl"] == cba["fr"] == cba["rr"] == 0
    assert np.all(x[-1] == 0.0)


@pytest.mark.parametrize("variant, mu_n, leakage, error_channels, drive_limit", [
    ("fxlms", 0.005, 0.0, NAMES, None), ("modified", 0.05, 1e-3, ("sprung_fl", "unsprung_fr", "unsprung_rl", "unsprung_rr"), 0.4)])
def test_runner_control_equals_the_offline_loop(car, settings, tmp_path, variant, mu_n, leakage, error_channels, drive_limit):
    """The runner in control (pure integrator: the sim backend's velocity is the drive) logs the
    errors and drives of the per-sample loop of the step it replaced (tests/_rig_multi_reference.py)
    on the same plan (steps, played desired, delay), to 1e-9 — also with the modified error,
    leakage, a subset of error channels and a drive limit that clips."""
    models, desired = car
    spec = settings[1].replace(variant=variant, mu_normalized=(mu_n,) * len(error_channels), leakage=leakage,
                               error_channels=tuple(error_channels), drive_limit=None if drive_limit is None else (drive_limit,) * 4)
    opts = OPTS.__class__(**{**OPTS.__dict__, "drift_corner_hz": 0.0, "rms_window": 500, "velocity_limit_m_s": 5.0, "stroke_m": 0.25,
                                         "accel_range_g": 100.0})
    be = backends.MultiSimBackend(plant_numpy.LinearFullCar(FS), FS)
    r = runner_multi.MultiRunner(spec, be, desired, models, opts, log_path=tmp_path / "rig.log")
    s = r.run()
    assert s["stop_reason"] == "completed", s["faults"]
    assert s["timing"]["compute_us_by_state"]["control"]["n"] == 1200
    log = read_log(tmp_path / "rig.log")
    rows = np.flatnonzero(log.column("state") == STATES.index("control"))
    e_log = np.stack([log.column(f"error_{c}_g")[rows] for c in NAMES], axis=1)
    v_log = _corner_series(log, spec, "drive")[rows]
    pl = r.plan
    st = reference_step.init(N, models, spec.error_index, n_ref=4, variant=variant)
    car_plant = plant_numpy.LinearFullCar(FS)
    u_prev = np.zeros(4)
    e_ref, v_ref = np.zeros((rows.size, 8)), np.zeros((rows.size, 4))
    clipped = 0
    for k in range(rows.size):
        y = car_plant.step(u_prev)
        u, c = reference_step.command(st, pl.reference[k], pl.drive_limit)
        clipped += 0 if c is None else int(c.sum())
        e_ref[k] = reference_step.adapt(st, u, y, pl.desired[k - DELAY] if k >= DELAY else np.zeros(8), pl.mu, leakage)
        v_ref[k] = u_prev = u
    assert s["counts"]["clipped_drive"] == clipped and (clipped > 0) == (drive_limit is not None)
    assert np.max(np.abs(e_log - e_ref)) <= 1e-9 * np.max(np.abs(e_ref))
    assert np.max(np.abs(v_log - v_ref)) <= 1e-9 * np.max(np.abs(v_ref))
    assert s["metrics"]["control"]["rms_error_pct_unsprung_fl"] == pytest.approx(
        100 * np.sqrt(np.mean(e_ref[-500:, 4] ** 2) / np.mean(pl.desired[rows.size - 500 - DELAY : rows.size - DELAY, 4] ** 2)), rel=1e-9)


def test_limit_chain_equals_a_per_sample_reference(car, settings, tmp_path):
    """Drive, stroke and velocity limits that clip some of the control samples (the runner's
    short path for the others): the logged displacements and clip bits are those of the
    actuator chain recomputed sample by sample from the logged drives (leaky integrator,
    stroke, then velocity limit; the integrator held at the limited value) — exactly; the
    drives never exceed the drive limit and carry its bit where they sit on it; the counts
    are the logged bits."""
    models, desired = car
    stroke, velocity, drive = 0.012, 0.35, 0.5
    spec = settings[1].replace(drive_limit=(drive,) * 4, stroke_m=(stroke,) * 4, velocity_m_s=(velocity,) * 4)
    opts = OPTS.__class__(**{**OPTS.__dict__, "clip_fraction": 1.0})  # clipping is counted, never a fault here
    be = backends.MultiSimBackend(plant_numpy.LinearFullCar(FS), FS)
    r = runner_multi.MultiRunner(spec, be, desired, models, opts, log_path=tmp_path / "rig.log")
    s = r.run()
    assert s["stop_reason"] == "completed", s["faults"]
    log = read_log(tmp_path / "rig.log")
    rows = np.flatnonzero(log.column("state") == STATES.index("control"))
    v, x = _corner_series(log, spec, "drive"), _corner_series(log, spec, "displacement")
    bits = _corner_series(log, spec, "clip").astype(np.int64)
    dt = 1.0 / FS
    lam = math.exp(-2.0 * math.pi * opts.drift_corner_hz * dt)  # as the runner: exact equality below
    cmd = x[rows[0] - 1].copy()  # hold: the integrator is the command
    for k in rows:
        want = np.zeros(4, dtype=np.int64)
        target = lam * cmd + v[k] * dt
        over = np.abs(target) > stroke
        target = np.where(over, np.clip(target, -stroke, stroke), target)
        want[over] |= CLIP_STROKE
        dx = target - cmd
        fast = np.abs(dx) > velocity * dt
        if fast.any():  # every actuator's command re-formed as cmd + Δx (the rounding of the runner)
            target = cmd + np.clip(dx, -velocity * dt, velocity * dt)
        want[fast] |= CLIP_VELOCITY
        want[np.abs(v[k]) == drive] |= CLIP_DRIVE
        np.testing.assert_array_equal(x[k], target)
        np.testing.assert_array_equal(bits[k], want)
        cmd = target
    assert np.max(np.abs(v[rows])) <= drive
    hit = bits[rows] != 0
    assert 0.05 < np.mean(hit.any(axis=1)) < 0.6  # both paths taken
    for bit, key in ((CLIP_STROKE, "clipped_stroke"), (CLIP_VELOCITY, "clipped_velocity"),
                     (CLIP_DRIVE, "clipped_drive")):
        assert s["counts"][key] == np.count_nonzero(bits & bit) > 0, key


def test_divergence_watchdog_equals_a_per_sample_reference(car, settings, tmp_path):
    """A controller made to diverge (large μ_n, a subset of error channels): the divergence fault
    comes at the sample, and names the channel, that the watchdog's definition gives when
    recomputed sample by sample from the logged targets and errors (error and signal powers
    smoothed over watch_tau_s and watch_min_tau_s; after the watch delay, the fast ratio more than
    divergence_db above the running minimum of the slow ratio, floored)."""
    models, desired = car
    err = ("sprung_fr", "unsprung_fl", "unsprung_rr")
    spec = settings[1].replace(mu_normalized=(3.0,) * 3, error_channels=err, variant="fxlms")
    opts = OPTS.__class__(**{**OPTS.__dict__, "divergence_db": 6.0, "accel_range_g": 1000.0, "stroke_m": 0.25,
                             "velocity_limit_m_s": 5.0, "clip_fraction": 1.0})
    be = backends.MultiSimBackend(plant_numpy.LinearFullCar(FS), FS)
    s = runner_multi.MultiRunner(spec, be, desired, models, opts, log_path=tmp_path / "rig.log").run()
    assert s["stop_reason"] == "fault" and s["faults"][0]["reason"] == "divergence", s["faults"]
    log = read_log(tmp_path / "rig.log")
    rows = np.flatnonzero(log.column("state") == STATES.index("control"))
    e = np.stack([log.column(f"error_{c}_g") for c in err], axis=1)[rows]
    t = np.stack([log.column(f"target_{c}_g") for c in err], axis=1)[rows]
    a_w, a_m = (1.0 / FS) / opts.watch_tau_s, (1.0 / FS) / opts.watch_min_tau_s
    n_watch = round((opts.ramp_s + opts.watch_delay_s) * FS)
    pe_w = ps_w = pe_m = ps_m = np.zeros(3)
    rmin = np.full(3, np.inf)
    first = None
    for k in range(rows.size):
        pe_w, ps_w = pe_w + a_w * (e[k] ** 2 - pe_w), ps_w + a_w * (t[k] ** 2 - ps_w)
        pe_m, ps_m = pe_m + a_m * (e[k] ** 2 - pe_m), ps_m + a_m * (t[k] ** 2 - ps_m)
        if k < n_watch:
            continue
        r_now = pe_w / np.maximum(ps_w, opts.signal_floor_g2)
        rmin = np.minimum(rmin, np.maximum(pe_m / np.maximum(ps_m, opts.signal_floor_g2), 10 ** (opts.divergence_floor_db / 10)))
        bad = r_now > 10 ** (opts.divergence_db / 10) * rmin
        if bad.any():
            first = (k, err[int(np.flatnonzero(bad)[0])])
            break
    assert first is not None and first[0] > n_watch + 10
    f = s["faults"][0]
    assert f["seq"] == rows[first[0]] and f["detail"].startswith(first[1])


def test_accelerometer_range_boundary(car, settings, tmp_path):
    """The largest value below accel_range_g on one channel is no fault (sample 650); |y| =
    accel_range_g is an over-range fault at that sample (700): the short path's bound is the
    general path's strict inequality."""
    models, desired = car
    rng = OPTS.accel_range_g
    spikes = {650: np.nextafter(rng, 0.0), 700: rng}

    class Spiking(backends.MultiSimBackend):
        def read(self):
            seq, y = super().read()
            if seq in spikes:
                y = y.copy()
                y[NAMES.index("sprung_rl")] = -spikes[seq]
            return seq, y

    be = Spiking(plant_numpy.LinearFullCar(FS), FS)
    s = runner_multi.MultiRunner(settings[1], be, desired, models, OPTS, log_path=tmp_path / "rig.log").run()
    log = read_log(tmp_path / "rig.log")
    assert [log.column("sprung_rl_g")[k] for k in spikes] == [-v for v in spikes.values()]
    assert len(s["faults"]) == 1
    f = s["faults"][0]
    assert (f["reason"], f["state"], f["seq"]) == ("over_range", "control", 700) and "sprung_rl" in f["detail"]


def test_timing_study_reads_the_compute_distribution_from_the_log(tmp_path):
    """`qcar study rig-full-car-timing`'s figures come from the log's compute_us of the control
    rows: percentiles as numpy's, the fractions over the budget and over 1000 µs, and the same
    without the samples that followed lost ones."""
    from qcar_jax.rig.log import LogWriter
    from qcar_jax.studies.rig_full_car_timing import compute_distribution

    cols = runner_multi.log_columns(NAMES, rs.FULL_CAR_COMMANDS)
    rng = np.random.default_rng(0)
    n = 5000
    data = np.zeros((n, len(cols)))
    state = np.where(np.arange(n) < 500, STATES.index("hold"), STATES.index("control"))
    data[:, cols.index("state")] = state
    data[:, cols.index("compute_us")] = rng.lognormal(np.log(120.0), 0.8, n)
    data[:, cols.index("lost")] = rng.random(n) < 0.05
    w = LogWriter(tmp_path / "rig.log", {"fs": FS}, columns=cols)
    for row in data:
        w.append_array(row)
    w.close({"stop_reason": "completed"})
    got = compute_distribution(tmp_path / "rig.log", 250.0)
    c = data[state == STATES.index("control"), cols.index("compute_us")]
    lost = data[state == STATES.index("control"), cols.index("lost")]
    assert got["n"] == 4500 and got["p99"] == pytest.approx(np.percentile(c, 99), rel=1e-12)
    assert got["frac_over_budget"] == pytest.approx(np.mean(c > 250.0)) and got["frac_over_1000_us"] == pytest.approx(np.mean(c > 1000.0))
    assert 0.0 < got["frac_over_1000_us"] < got["frac_over_budget"] < 0.5
    assert got["frac_after_loss"] == pytest.approx(np.mean(lost > 0)) and got["no_catch_up"]["n"] == np.count_nonzero(lost == 0)
    assert got["no_catch_up"]["p90"] == pytest.approx(np.percentile(c[lost == 0], 90), rel=1e-12)


# --------------------------------------------------------------------------- UDP: per-channel datagrams
def test_multi_datagrams_round_trip_and_reject():
    key = b"k" * 32
    sess = wire.Session(wire.new_nonce(), key)
    y = np.linspace(-1, 1, 8)
    d = wire.pack_multi_sample(sess, 7, y, 6, wire.STATUS_LIMITED)
    seq, vals, applied, status = wire.unpack_multi_sample(sess, d, 8)
    assert (seq, applied, status) == (7, 6, wire.STATUS_LIMITED) and np.array_equal(vals, y)
    assert wire.unpack_multi_sample(sess, d, 4) is None  # another channel count: dropped
    assert wire.unpack_multi_sample(wire.Session(sess.nonce, b"x" * 32), d, 8) is None  # another key
    forged = bytearray(d)
    forged[40] ^= 1
    assert wire.unpack_multi_sample(sess, bytes(forged), 8) is None
    c = wire.pack_multi_command(sess, 7, [0.001, -0.002, 0.0, 0.003], wire.CMD_BYE)
    assert wire.unpack_multi_command(sess, c, 4) == (7, (0.001, -0.002, 0.0, 0.003), wire.CMD_BYE)
    assert len(d) <= wire.MAX_MULTI_DATAGRAM


def _lockstep_target(sock, n_ticks, out):
    """A minimal multi-channel target: handshake, then per tick the newest command steps the full
    car (velocity = difference of displacements) and the 8 accelerations go out; stops on bye."""
    car_plant = plant_numpy.LinearFullCar(FS)
    data, host = sock.recvfrom(wire.MAX_DATAGRAM)
    nonce, why = wire.unpack_hello(data, None)
    sess = wire.Session(wire.new_nonce())
    sock.sendto(wire.pack_welcome(nonce, sess.nonce, None), host)
    x = x_prev = np.zeros(4)
    applied = -1
    sock.settimeout(0.5)
    for k in range(n_ticks):
        y = car_plant.step((x - x_prev) * FS)
        x_prev = x
        sock.sendto(wire.pack_multi_sample(sess, k, y, applied), host)
        try:
            while True:
                msg = wire.unpack_multi_command(sess, sock.recv(wire.MAX_MULTI_DATAGRAM), 4)
                if msg is not None:
                    break
        except TimeoutError:
            break
        if msg[2] & wire.CMD_BYE:
            break
        x, applied = np.array(msg[1]), msg[0]
        out.append(x)


def test_udp_multi_channel_run(car, settings, tmp_path):
    models, desired = car
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    received = []
    t = threading.Thread(target=_lockstep_target, args=(sock, 5000, received), daemon=True)
    t.start()
    be = backends.MultiUDPBackend(8, 4, host="127.0.0.1", port=sock.getsockname()[1], fs=FS, timeout_s=0.2)
    opts = OPTS.__class__(**{**OPTS.__dict__, "control_duration_s": 0.6, "max_silence_s": 0.5})
    s = runner_multi.MultiRunner(settings[1], be, desired, models, opts, log_path=tmp_path / "rig.log").run()
    t.join(5)
    sock.close()
    assert s["stop_reason"] == "completed" and s["backend"]["lost"] == 0
    log = read_log(tmp_path / "rig.log")
    x = _corner_series(log, settings[1], "displacement")
    np.testing.assert_array_equal(np.asarray(received), x[: len(received)])  # every command arrived, per channel
    assert len(received) == log.data.shape[0] and np.any(x != 0)
    y = np.stack([log.column(f"{c}_g") for c in NAMES], axis=1)
    assert np.all(np.isfinite(y)) and np.any(y != 0)


# --------------------------------------------------------------------------- DAQmx channel lists (no hardware)
@pytest.mark.parametrize("text, kind, n, want", [
    ("Dev1/ai0:7", "ai", 8, [f"Dev1/ai{i}" for i in range(8)]),
    ("Dev2/ai0:3, Dev2/ai8:11", "ai", 8, [f"Dev2/ai{i}" for i in (0, 1, 2, 3, 8, 9, 10, 11)]),
    ("Dev1/ao0,Dev1/ao1,Dev1/ao2,Dev1/ao3", "ao", 4, [f"Dev1/ao{i}" for i in range(4)]),
])
def test_channel_lists(text, kind, n, want):
    assert backends.parse_channel_list(text, "--daq-ai", kind, n) == tuple(want)


@pytest.mark.parametrize("text, n, why", [
    ("Dev1/ai0:6", 8, "7 channels"),
    ("Dev1/ai0:3,Dev1/ai3:6", 8, "Dev1/ai3 is listed twice"),
    ("Dev1/ai0:3,Dev2/ai0:3", 8, "several devices"),
    ("Dev1/ai7:0", 8, "runs backwards"),
    ("Dev1/ao0:7", 8, "is not a channel DEVICE/aiN"),
])
def test_channel_list_errors(text, n, why):
    with pytest.raises(ValueError, match=f"^--daq-ai: .*{why}"):
        backends.parse_channel_list(text, "--daq-ai", "ai", n)


def test_multi_daqmx_scaling_on_a_fake_driver():
    log = types.SimpleNamespace(written=[], channels=[])

    class Task:
        def __init__(self):
            self.ai_channels = self.ao_channels = types.SimpleNamespace(
                add_ai_voltage_chan=lambda ch, **k: log.channels.append(ch),
                add_ao_voltage_chan=lambda ch, **k: log.channels.append(ch))
            self.timing = types.SimpleNamespace(cfg_samp_clk_timing=lambda *a, **k: None)

        start = stop = close = lambda self: None

        def wait_for_next_sample_clock(self, timeout):
            return False

        def read(self):
            return [0.5 * (i + 1) for i in range(8)]

        def write(self, v):
            log.written.append(list(v))

    drv = types.SimpleNamespace(Task=Task, constants=types.SimpleNamespace(AcquisitionType=types.SimpleNamespace(HW_TIMED_SINGLE_POINT=1)))
    ai = backends.parse_channel_list("Dev1/ai0:7", "--daq-ai", "ai", 8)
    ao = backends.parse_channel_list("Dev1/ao0:3", "--daq-ao", "ao", 4)
    be = backends.MultiDAQmxBackend(ai, ao, FS, sensitivity_v_per_g=0.5, volts_per_m=100.0, driver=drv)
    be.open()
    seq, y = be.read()
    np.testing.assert_allclose(y, np.arange(1, 9))  # volts / (0.5 V/G)
    be.write([0.01, -0.02, 0.5, 0.0])  # 1 V, -2 V, 50 V (clipped to 10 V), 0 V
    be.close()
    assert log.channels == list(ai) + list(ao)
    assert log.written[1] == pytest.approx([1.0, -2.0, 10.0, 0.0]) and log.written[-1] == [0.0] * 4
    assert be.stats()["ao_clipped_by_channel"] == {"Dev1/ao0": 0, "Dev1/ao1": 0, "Dev1/ao2": 1, "Dev1/ao3": 0}


# --------------------------------------------------------------------------- qcar rig on an exported file
def test_qcar_rig_runs_an_exported_full_car(car, tmp_path, capsys):
    from qcar_jax.cli import main

    models, desired = car
    w = np.zeros((4, 4, N))
    rs.full_car_best(tmp_path / "exp", models=models, n_taps=N, delay=DELAY, mu_normalized=0.05, weights=w)
    np.save(tmp_path / "d.npy", desired)
    rc = main(["rig", "--settings", str(tmp_path / "exp" / "best.yaml"), "--backend", "sim", "--fast", "--desired",
               str(tmp_path / "d.npy"), "--log", str(tmp_path / "run"), "--ramp-s", "0.1", "--hold-s", "0.02", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "stop: completed" in out and "rms error" in out.lower()
    assert sorted(os.listdir(tmp_path / "run")) == ["controller.npz", "rig.log", "settings.yaml", "summary.json"]
    assert model_files.load_multi_controller(tmp_path / "run" / "controller.npz", (4, 4, N)).any()
    # qcar rig-log reads the multi-channel log: the same per-channel metrics as the run's summary
    import json

    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert main(["rig-log", "summarize", str(tmp_path / "run"), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["metrics"]["control"] == pytest.approx(summary["metrics"]["control"], rel=1e-12)
    assert again["samples_by_state"]["control"] == desired.shape[0] and again["stop_reason"] == "completed"
    # bad input: one line naming the flag, exit 2
    rc = main(["rig", "--settings", str(tmp_path / "exp" / "best.yaml"), "--backend", "sim", "--fast", "--desired-rms", "0.1",
               "--log", str(tmp_path / "run2")])
    assert rc == 2 and "--desired-rms: not with a multi-channel settings file" in capsys.readouterr().err
