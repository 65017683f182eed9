"""The rig runner end to end on the sim backend: equality with the JAX simulation of the same
settings, watchdog faults and their ramp-down, actuator limits, the log, SIGINT, the CLI."""

import json
import signal
import subprocess
import sys
import time

import jax.numpy as jnp
import numpy as np
import scipy.signal
import pytest

from qcar_jax import fxlms as jfx
from qcar_jax import lms as jlms
from qcar_jax import plant
from qcar_jax.spec import rig_settings as settings
from qcar_jax.rig import backends
from qcar_jax.common import plant_numpy
from qcar_jax.rig.log import COLUMNS, STATES, LogWriter, read_log
from qcar_jax.rig.runner import RigOptions, Runner

FS = 1000.0
QCAR = [sys.executable, "-m", "qcar_jax.cli"]


def small_settings(**control):
    s = settings.example()
    s["identification"].update(n_taps=64, duration_s=4.0)
    s["control"].update(n_taps=128, delay=20, mu_normalized={"sprung": 0.01, "unsprung": 0.05})
    s["control"].update(control)
    return settings.validate(s)


def desired(n, seed=11):
    return plant_numpy.simulated_desired(n, FS, np.random.default_rng(seed))


def run_sim(s, des, tmp_path, plant_obj=None, models=None, **opts):
    be = backends.SimBackend(plant_obj or plant_numpy.LinearQuarterCar(FS), FS, "fast")
    r = Runner(s, be, des, RigOptions(**opts), models=models, log_path=tmp_path / "rig.log")
    summary = r.run()
    return r, summary, read_log(tmp_path / "rig.log")


def delayed_plant():
    dss = plant.discretize(plant.continuous_ss(plant.QuarterCarParams.thesis()), FS, "tustin")
    A, B, C, D = (np.asarray(m) for m in dss[:4])
    Aa = np.zeros((5, 5))
    Aa[:4, :4] = A
    Aa[:4, 4] = B[:, 0]
    Ba = np.zeros((5, 1))
    Ba[4, 0] = 1.0
    return plant.StateSpace(jnp.asarray(Aa), jnp.asarray(Ba), jnp.asarray(np.hstack([C, D])), jnp.zeros((2, 1)), dss.dt)


# --------------------------------------------------------------------------- end to end


def test_sim_run_equals_jax_simulation_of_the_same_settings(tmp_path):
    """Pure integrator (no drift removal): the rig run is exactly the JAX pipeline
    identify_plant → control on the same signals, with μ from the powers measured in the run."""
    s = small_settings()
    des = desired(6000)
    r, summ, log = run_sim(s, des, tmp_path, drift_corner_hz=0.0, hold_s=3.0)
    assert summ["stop_reason"] == "completed" and not summ["faults"]
    pl = r.plan
    aug = delayed_plant()
    y = plant.simulate(aug, jnp.asarray(pl.excitation))
    na = pl.n_id_adapt  # then the validation segment (10 s default), the models held fixed
    assert pl.n_id == na + 10000
    ident = jlms.identify_plant(jnp.asarray(pl.excitation[:na]), y[:na], jnp.asarray(pl.mu_id), 64)
    np.testing.assert_allclose(r.models, np.asarray(ident.weights), rtol=0, atol=1e-9 * np.max(np.abs(r.models)))
    np.testing.assert_allclose(pl.excitation_power, float(np.asarray(ident.input_power)[0]), rtol=1e-12)
    # the rig's own validation error: the final models, held fixed, on the fresh segment (scipy reference)
    yv = np.asarray(y)[na:]
    model = np.stack([scipy.signal.lfilter(r.models[p], [1.0], pl.excitation)[na:] for p in range(2)], 1)
    want = 100 * np.sqrt(np.sum((yv - model) ** 2, 0) / np.sum(yv**2, 0))
    got = [summ["metrics_flat"][f"id_validation_rms_error_pct_{p}"] for p in ("sprung", "unsprung")]
    np.testing.assert_allclose(got, want, rtol=1e-6)
    # ... and the log's end record carries it
    assert log.end["id_validation_rms_error_pct"]["unsprung"] == pytest.approx(got[1])
    ctrl = jfx.control(jnp.asarray(pl.desired), aug, ident.weights, 128, 20, jnp.asarray(r.mu_control), dac_delay=0)
    np.testing.assert_allclose(r.filtered_reference_power, np.asarray(ctrl.filtered_reference_power), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(ctrl.mu_normalized), [0.01, 0.05], rtol=1e-9)
    np.testing.assert_allclose(r.controller, np.asarray(ctrl.weights), rtol=0, atol=1e-9 * np.max(np.abs(r.controller)))
    # final errors: the log's control rows against the JAX errors
    rows = log.column("state") == STATES.index("control")
    e_rig = np.stack([log.column("error_sprung_g")[rows], log.column("error_unsprung_g")[rows]], axis=1)
    np.testing.assert_allclose(e_rig, np.asarray(ctrl.error), rtol=0, atol=1e-9 * np.max(np.abs(des)))
    d_del = np.asarray(ctrl.error + ctrl.response)[-6000:]
    rms_jax = 100 * np.sqrt(np.mean(np.asarray(ctrl.error)[-6000:] ** 2, 0) / np.mean(d_del**2, 0))
    m = summ["metrics"]["control"]
    np.testing.assert_allclose([m["rms_error_pct_sprung"], m["rms_error_pct_unsprung"]], rms_jax, rtol=1e-9)
    from qcar_jax import metrics

    e_j, d_j = ctrl.error, ctrl.error + ctrl.response
    np.testing.assert_allclose([m["rms_error_pct_sprung"], m["rms_error_pct_unsprung"]], np.asarray(metrics.rms_error_pct(e_j, d_j)), rtol=1e-9)
    np.testing.assert_allclose([m["db_reduction_sprung"], m["db_reduction_unsprung"]], np.asarray(metrics.db_reduction(e_j, d_j, FS)), rtol=1e-9)
    assert m["rms_error_pct_unsprung"] < 50  # it controls
    # the command is the integral of the drive (no clipping happened)
    assert summ["counts"]["clipped_stroke"] == summ["counts"]["clipped_velocity"] == 0


def test_default_actuator_chain_matches_the_ideal_run(tmp_path):
    """With drift removal (0.1 Hz) and limits on, the final errors stay close to the ideal run."""
    s = small_settings()
    des = desired(6000)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    _, ideal, _ = run_sim(s, des, tmp_path / "a", drift_corner_hz=0.0, hold_s=1.0)
    _, real, log = run_sim(s, des, tmp_path / "b", hold_s=1.0)
    for p in ("sprung", "unsprung"):
        a, b = ideal["metrics"]["control"][f"rms_error_pct_{p}"], real["metrics"]["control"][f"rms_error_pct_{p}"]
        assert abs(a - b) < 0.1 * a, (p, a, b)
    x = log.column("displacement_m")
    assert np.max(np.abs(x)) < 0.0762
    # the displacement stays centred (the drift removal at work): mean well below its rms
    assert abs(np.mean(x)) < np.std(x)


def test_models_given_skip_identification(tmp_path):
    s = small_settings()
    des = desired(3000)
    car = plant_numpy.LinearQuarterCar(FS)
    x = plant_numpy.shaped_noise(5000, [{"order": 4, "cutoff_hz": 60}], 0.05, FS, np.random.default_rng(0))
    y = np.array([car.step(0.0 if k == 0 else x[k - 1]) for k in range(5000)])
    from qcar_jax.rig import lms

    st, _, _ = lms.run(x, y, np.array([0.2, 0.2]) / (64 * np.mean(x**2)), 64)
    r, summ, log = run_sim(s, des, tmp_path, models=st.weights)
    assert summ["metrics"]["identify"] is None
    assert np.sum(log.column("state") == STATES.index("identify")) == 0
    assert summ["stop_reason"] == "completed"
    np.testing.assert_array_equal(r.models, st.weights)


# --------------------------------------------------------------------------- faults


class Injecting:
    """The linear plant, misbehaving from sample ``at`` on."""

    input = "velocity"

    def __init__(self, at, kind):
        self.car = plant_numpy.LinearQuarterCar(FS)
        self.at, self.kind = at, kind

    def reset(self):
        self.car.reset()
        self.k = 0

    def step(self, u):
        ys, yu = self.car.step(u)
        self.k += 1
        if self.k <= self.at:
            return ys, yu
        if self.kind == "nan":
            return float("nan"), yu
        if self.kind == "over_range":
            return ys, 12.0
        return -ys, -yu  # "flip": the plant changes sign — the models become wrong by 180°


def _control_start(s, des):
    r = Runner(s, backends.SimBackend(plant_numpy.LinearQuarterCar(FS), FS, "fast"), des, RigOptions())
    return r.plan.n_idle + r.plan.n_id + r.plan.n_hold


@pytest.mark.parametrize(
    "kind,reason,offset",
    [("flip", "divergence", 2500), ("over_range", "over_range", 1000), ("nan", "non_finite", 1000), ("nan", "non_finite", -2000)],
    ids=["divergence-in-control", "over-range", "nan-in-control", "nan-in-identify"],
)
def test_watchdog_fault_ramps_down_within_half_a_second(tmp_path, kind, reason, offset):
    s = small_settings()
    des = desired(8000)
    at = _control_start(s, des) + offset
    r, summ, log = run_sim(s, des, tmp_path, plant_obj=Injecting(at, kind))
    assert summ["stop_reason"] == "fault"
    assert [f["reason"] for f in summ["faults"]] == [reason]
    assert summ["fault_counts"][reason] == 1
    f = summ["faults"][0]
    assert f["seq"] >= at
    seq = log.column("seq")
    st = log.column("state")
    x = log.column("displacement_m")
    after = seq >= f["seq"]
    i0 = np.flatnonzero(after)[0]
    assert abs(x[i0 - 1]) > 0  # it was driving when the fault came
    assert set(st[i0 + 1 :].astype(int)) <= {STATES.index("ramp_down"), STATES.index("stopped")}
    zero = np.flatnonzero((np.abs(x) == 0) & after)
    first_zero = zero[0]
    assert np.all(x[first_zero:] == 0)  # and stays there
    assert (seq[first_zero] - f["seq"]) / FS <= 0.5
    assert np.all(np.isfinite(x))
    assert log.complete and log.end["stop_reason"] == "fault"
    # the fault froze the weights: the final ones are those of the fault sample
    (phase, w_fault), = r.weights_at_fault.items()
    assert phase == f["state"]
    np.testing.assert_array_equal(r.controller if phase == "control" else r.id_weights, w_fault)
    if reason == "divergence":
        # the error really was growing, and the watchdog caught it before the limits did
        e = log.column("error_unsprung_g")
        converged = np.mean(e[(seq > at - 500) & (seq <= at)] ** 2)
        at_fault = np.mean(e[(seq > f["seq"] - 50) & (seq <= f["seq"])] ** 2)
        assert at_fault > 100 * converged
        assert summ["fault_counts"]["clipping"] == 0


def test_sustained_clipping_faults_and_clips_are_counted(tmp_path):
    s = small_settings()
    des = desired(3000)
    r, summ, log = run_sim(s, des, tmp_path, stroke_m=0.0005)  # ±0.5 mm: the excitation cannot fit
    assert summ["faults"][0]["reason"] == "clipping"
    assert summ["faults"][0]["state"] == "identify"
    x = log.column("displacement_m")
    assert np.max(np.abs(x)) <= 0.0005 + 1e-15
    clip = log.column("clip").astype(int)
    assert summ["counts"]["clipped_stroke"] == np.sum(clip & 1) > 0


def test_velocity_limit_is_enforced_and_counted(tmp_path):
    s = small_settings()
    r, summ, log = run_sim(s, desired(2000), tmp_path, velocity_limit_m_s=0.08, clip_fraction=1.0)
    x = log.column("displacement_m")
    assert np.max(np.abs(np.diff(x))) * FS <= 0.08 * (1 + 1e-9)
    assert summ["counts"]["clipped_velocity"] > 0
    assert summ["counts"]["clipped_velocity"] == np.sum((log.column("clip").astype(int) & 2) > 0)


class SlowOnce(plant_numpy.LinearQuarterCar):
    """A loop that falls 40 ms behind once: the hardware clock runs on, samples are lost."""

    def __init__(self, at):
        super().__init__(FS)
        self.at = at

    def reset(self):
        super().reset()
        self.k = 0

    def step(self, u):
        self.k += 1
        if self.k == self.at:
            time.sleep(0.04)
        return super().step(u)


def test_burst_of_lost_samples_faults_realtime(tmp_path):
    s = small_settings()
    be = backends.SimBackend(SlowOnce(150), FS, "realtime")
    r = Runner(s, be, desired(1000), RigOptions(), log_path=tmp_path / "rig.log")
    summ = r.run()
    assert summ["faults"][0]["reason"] == "lost_samples"
    assert summ["counts"]["lost"] >= 30
    assert summ["backend"]["lost"] == summ["counts"]["lost"]
    log = read_log(tmp_path / "rig.log")
    assert log.column("lost").sum() == summ["counts"]["lost"]


# --------------------------------------------------------------------------- the log


def test_log_truncated_last_chunk_is_detected_not_fatal(tmp_path, capsys):
    path = tmp_path / "rig.log"
    w = LogWriter(path, {"fs": FS}, chunk_rows=100)
    rows = np.arange(350 * len(COLUMNS), dtype=float).reshape(350, len(COLUMNS))
    for row in rows:
        w.append(tuple(row))
        w.maybe_flush()
    w.close({"stop_reason": "completed"})
    full = read_log(path)
    assert full.complete and full.problems == [] and full.chunks == 4
    np.testing.assert_array_equal(full.data, rows)
    raw = path.read_bytes()
    # a crash mid-write of the last chunk: drop the end record and half of the last chunk
    cut = raw[: raw.rfind(b"QEND")]
    last = cut.rfind(b"QCK2")
    (tmp_path / "crash.log").write_bytes(cut[: last + (len(cut) - last) // 2])
    log = read_log(tmp_path / "crash.log")
    assert not log.complete and log.end is None
    assert len(log.problems) == 1 and "truncated last chunk" in log.problems[0]
    np.testing.assert_array_equal(log.data, rows[:300])
    # only the chunk header survived
    (tmp_path / "crash2.log").write_bytes(cut[: last + 6])
    log2 = read_log(tmp_path / "crash2.log")
    assert "truncated last chunk" in log2.problems[0] and log2.data.shape == (300, len(COLUMNS))
    # a flipped byte inside a chunk: that chunk is skipped, the rest read
    bad = bytearray(raw)
    i = raw.find(b"QCK2", raw.find(b"QCK2") + 1) + 40
    bad[i] ^= 0xFF
    (tmp_path / "corrupt.log").write_bytes(bytes(bad))
    log3 = read_log(tmp_path / "corrupt.log")
    assert "corrupt chunk" in log3.problems[0] and log3.data.shape == (250, len(COLUMNS))
    # the CLI reports it and exits 1 (not a crash)
    from qcar_jax.cli import main

    capsys.readouterr()
    assert main(["rig-log", "summarize", str(tmp_path / "crash.log")]) == 1
    out = capsys.readouterr()
    assert "truncated last chunk" in out.out and "INCOMPLETE" in out.out
    with pytest.raises(ValueError, match="not a qcar rig log"):
        (tmp_path / "junk.log").write_bytes(b"hello")
        read_log(tmp_path / "junk.log")


def test_log_flushes_at_least_once_a_second(tmp_path):
    path = tmp_path / "rig.log"
    w = LogWriter(path, {"fs": FS}, chunk_rows=10**6, flush_interval_s=0.2)
    w.append(tuple(range(len(COLUMNS))))
    assert not w.maybe_flush()
    time.sleep(0.25)
    assert w.maybe_flush()
    assert read_log(path).data.shape == (1, len(COLUMNS))  # on disk while the writer is still open
    w.abandon()


# --------------------------------------------------------------------------- CLI, signals


@pytest.fixture()
def settings_file(tmp_path):
    s = small_settings()
    s["identification"]["duration_s"] = 2.5
    path = tmp_path / "best.yaml"
    settings.dump(s, path)
    return path


def test_cli_rig_sim_writes_summary_and_log(tmp_path, settings_file, capsys):
    from qcar_jax.cli import main

    out_dir = tmp_path / "run"
    # in-process (a fresh process without JAX: test_rig_cli_runs_without_jax; signals: test_signal_leaves_...)
    rc = main(["rig", "--settings", str(settings_file), "--fast", "--duration", "3", "--log", str(out_dir)])
    out = capsys.readouterr()
    assert rc == 0, out.err
    summ = json.loads((out_dir / "summary.json").read_text())
    assert summ["stop_reason"] == "completed"
    for key in ("rms_error_pct_sprung", "rms_error_pct_unsprung", "db_reduction_sprung", "db_reduction_unsprung", "id_rms_error_pct_sprung"):
        assert np.isfinite(summ["metrics_flat"][key])
    assert summ["timing"]["compute_us"]["n"] == summ["counts"]["samples"]
    assert set(summ["fault_counts"]) == {"divergence", "non_finite", "over_range", "clipping", "lost_samples"}
    assert "RMS error" in out.out and "p99" in out.out
    assert settings.load(out_dir / "settings.yaml") == settings.load(settings_file)
    models = settings.load_models(out_dir / "models.npz", 64)
    assert models.shape == (2, 64)
    log = read_log(out_dir)
    assert log.complete and log.data.shape[0] == summ["counts"]["samples"]
    assert main(["rig-log", "summarize", str(out_dir), "--plot", str(tmp_path / "p.png")]) == 0
    printed = capsys.readouterr().out
    assert (tmp_path / "p.png").stat().st_size > 10000
    assert f"RMS error sprung {summ['metrics']['control']['rms_error_pct_sprung']:.2f} %" in printed
    assert "deadline misses" in printed and "latency p50" in printed


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--ramp-down-s", "0.8"], "--ramp-down-s: must be a finite number in (0, 0.5] s"),
        (["--backend", "udp"], "--desired: required with --backend udp"),
        (["--desired", "nope.csv"], "no such file"),
        (["--plant", "wobbly"], "--plant: unknown plant"),
        (["--stroke-mm", "-1"], "--stroke-mm: must be"),
        (["--id-duration", "1.5"], "identification.duration_s (--id-duration) = 1.5 s must exceed twice the ramp"),
        (["--models", "missing.npz"], "no models file"),
    ],
)
def test_cli_rig_bad_input_exits_2(tmp_path, settings_file, extra, message, capsys):
    from qcar_jax.cli import main

    rc = main(["rig", "--settings", str(settings_file), "--fast", "--log", str(tmp_path / "r")] + extra)
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "r" / "rig.log").exists()


def test_cli_rig_desired_file_csv_and_npy(tmp_path, settings_file):
    from qcar_jax.cli.rig import load_desired

    d = desired(500)
    np.save(tmp_path / "d.npy", d)
    np.testing.assert_array_equal(load_desired(str(tmp_path / "d.npy")), d)
    with open(tmp_path / "d.csv", "w") as fh:
        fh.write("time_s,unsprung_g,sprung_g\n")
        for k, row in enumerate(d):
            fh.write(f"{k / FS},{float(row[1])!r},{float(row[0])!r}\n")
    np.testing.assert_array_equal(load_desired(str(tmp_path / "d.csv")), d)
    (tmp_path / "bad.csv").write_text("a,b,c\n1,2,3\n")
    with pytest.raises(ValueError, match="no columns 'sprung' and 'unsprung'"):
        load_desired(str(tmp_path / "bad.csv"))
    np.save(tmp_path / "bad.npy", np.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"must be \(n, 2\)"):
        load_desired(str(tmp_path / "bad.npy"))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_leaves_a_complete_readable_log(tmp_path, settings_file, sig):
    out_dir = tmp_path / "run"
    # fast pacing: a real-time run on a loaded VM may fault on lost samples before the signal
    cmd = QCAR + ["rig", "--settings", str(settings_file), "--fast", "--duration", "120", "--log", str(out_dir)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        log_file = out_dir / "rig.log"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # wait until the loop has written ≥ 1 chunk
            if log_file.exists() and log_file.stat().st_size > 20000:
                break
            time.sleep(0.05)
        time.sleep(0.3)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stderr
    log = read_log(out_dir)
    assert log.complete and log.problems == []
    assert log.end["stop_reason"] == "signal"
    seq = log.column("seq")
    np.testing.assert_array_equal(seq, np.arange(seq.shape[0]))  # every sample is there
    st = log.column("state").astype(int)
    assert st[-1] == STATES.index("stopped")
    assert log.column("displacement_m")[-1] == 0.0
    i_rd = np.flatnonzero(st == STATES.index("ramp_down"))
    assert i_rd.size and (seq[-1] - seq[i_rd[0]]) / FS <= 0.5
    summ = json.loads((out_dir / "summary.json").read_text())
    assert summ["stop_reason"] == "signal" and summ["counts"]["samples"] == seq.shape[0]


def test_rig_cli_runs_without_jax(tmp_path, settings_file):
    """Importing every rig module and running ``qcar rig`` end to end loads no JAX (nor optax)."""
    code = (
        "import sys\n"
        "import qcar_jax.spec.rig_settings, qcar_jax.rig, qcar_jax.rig.runner, qcar_jax.cli.rig, qcar_jax.rig.backends\n"
        "import qcar_jax.rig.server, qcar_jax.rig.summary, qcar_jax.cli.rig_log, qcar_jax.cli.rig_sim_server\n"
        "import qcar_jax.rig.lms, qcar_jax.rig.fxlms, qcar_jax.spec.schedules, qcar_jax.common.plant_numpy, qcar_jax.rig.log\n"
        "from qcar_jax.cli import main\n"
        f"rc = main(['rig', '--settings', {str(settings_file)!r}, '--fast', '--duration', '0.5', '--id-duration', '2.5', '--log', {str(tmp_path / 'r')!r}, '--quiet'])\n"
        "bad = sorted(m for m in sys.modules if m == 'jax' or m.startswith(('jax.', 'jaxlib', 'optax')))\n"
        "assert rc == 0, rc\n"
        "assert not bad, bad[:5]\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")


def test_sim_run_prewhitened_with_options_equals_the_numpy_kernel(tmp_path):
    """The runner's control phase (prewhitened, power normalisation, leakage, a schedule) is the
    per-sample kernel fxlms.run on the same signals (itself equal to JAX, test_rig_steps)."""
    from qcar_jax.rig import fxlms

    s = small_settings(variant="prewhitened", leakage=0.01, power_normalization={"floor": 0.05},
                       mu_schedule={"exponential_decay": {"transition_s": 2.0, "decay_rate": 0.5}},
                       mu_normalized={"sprung": 0.0005, "unsprung": 0.005})  # pn scales the error by ~1/P
    des = desired(4000)
    r, summ, log = run_sim(s, des, tmp_path, drift_corner_hz=0.0, hold_s=3.0)
    assert summ["stop_reason"] == "completed"
    pl = r.plan
    assert pl.scale is not None and r.whitening.shape == (2, 17)
    car = plant_numpy.LinearQuarterCar(FS)
    st, drive, err, _ = fxlms.run(pl.desired, car.step, r.models, 128, 20, r.mu_control, variant="prewhitened",
                                  leakage=0.01, scale=pl.scale, mu_factor=pl.mu_factor, whitening=r.whitening)
    np.testing.assert_allclose(r.controller, st.weights, rtol=0, atol=1e-9 * np.max(np.abs(st.weights)))
    rows = log.column("state") == STATES.index("control")
    np.testing.assert_allclose(log.column("drive_m_s")[rows], drive, rtol=0, atol=1e-9 * np.max(np.abs(drive)))
    np.testing.assert_allclose(pl.mu_factor[[0, 2000, 3999]], [1.0, 0.5, 0.5 ** 1.9995], rtol=1e-12)


def test_power_normalised_rig_steps_are_unit_free(tmp_path):
    """The rig's power-normalised FxLMS (floor_ratio) gives the same control error % at x0.1 and
    x1 desired amplitude: its raw step is mu_n * P̄ / (N * P_f) (qcar_jax.spec.stepsize)."""
    from qcar_jax.spec import stepsize

    s = small_settings(power_normalization={"floor_ratio": 0.2}, mu_normalized={"sprung": 0.002, "unsprung": 0.01})
    base = desired(6000)
    pct = []
    for k, amp in enumerate((0.1, 1.0)):
        d = tmp_path / f"a{k}"
        d.mkdir()
        r, summ, _ = run_sim(s, amp * base, d, drift_corner_hz=0.0, hold_s=3.0)
        assert summ["stop_reason"] == "completed" and not summ["faults"]
        want = stepsize.raw_step(np.array([0.002, 0.01]), 128, r.filtered_reference_power, np.mean((amp * base) ** 2, 0))
        np.testing.assert_allclose(r.mu_control, want, rtol=1e-12)
        pct.append([summ["metrics_flat"][f"rms_error_pct_{p}"] for p in ("sprung", "unsprung")])
    assert np.all(np.isfinite(pct)) and np.all(np.asarray(pct) < 100)
    np.testing.assert_allclose(pct[0], pct[1], rtol=1e-6)
