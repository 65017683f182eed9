"""The UDP backend across two processes (qcar rig-sim-server ↔ qcar rig) with injected
packet loss and a stalled target, the wire format, and the NI-DAQmx adapter on a fake driver."""

import json
import subprocess
import sys
import time
import types

import numpy as np
import pytest

from qcar_jax.spec import rig_settings as settings
from qcar_jax.rig import backends
from qcar_jax.common import plant_numpy
from qcar_jax.rig.log import STATES, read_log
from qcar_jax.rig.runner import RigOptions, Runner

FS = 1000.0
QCAR = [sys.executable, "-m", "qcar_jax.cli"]


@pytest.fixture()
def settings_file(tmp_path):
    s = settings.example()
    s["identification"].update(n_taps=64, duration_s=2.5)
    s["control"].update(n_taps=128, delay=20, mu_normalized={"sprung": 0.01, "unsprung": 0.05})
    path = tmp_path / "best.yaml"
    settings.dump(s, path)
    return path


def start_server(*extra):
    proc = subprocess.Popen(QCAR + ["rig-sim-server", "--port", "0", "--idle-timeout", "60", "--max-duration", "120", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()  # "listening on 127.0.0.1:PORT"
    assert line.startswith("listening on 127.0.0.1:"), (line, proc.stderr.read() if proc.poll() is not None else "")
    return proc, int(line.strip().rsplit(":", 1)[1])


def finish(proc, timeout=30):
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, out, err


def server_stats(out):
    return json.loads(out.strip().splitlines()[-1])["rig-sim-server"]


def test_udp_two_processes_with_packet_loss(tmp_path, settings_file):
    server, port = start_server("--fast", "--drop-samples", "0.01", "--drop-commands", "0.01")
    rig = subprocess.run(
        QCAR + ["rig", "--settings", str(settings_file), "--backend", "udp", "--port", str(port), "--fast",
                "--desired", "synthetic", "--duration", "3", "--log", str(tmp_path / "run"), "--quiet"],
        capture_output=True, text=True, timeout=120,
    )
    rc, out, err = finish(server)
    assert rig.returncode == 0, rig.stdout + rig.stderr
    assert rc == 0, err
    st = server_stats(out)
    assert st["end"] == "bye"
    assert st["samples_dropped"] > 0 and st["commands_dropped"] > 0
    summ = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summ["stop_reason"] == "completed"
    b = summ["backend"]
    # every sample the target dropped is counted as lost by the host (the last ones may be
    # dropped after the host said bye)
    assert 0 < summ["counts"]["lost"] <= st["samples_dropped"]
    assert b["lost"] == summ["counts"]["lost"]
    assert b["received"] + b["lost"] >= summ["counts"]["samples"]
    assert b["commands_not_applied"] >= st["commands_dropped"] * 0.5
    log = read_log(tmp_path / "run")
    assert log.complete
    seq = log.column("seq")
    assert np.all(np.diff(seq) >= 1) and int(np.sum(np.diff(seq) - 1)) == summ["counts"]["lost"]
    m = summ["metrics"]["control"]
    assert m["rms_error_pct_unsprung"] < 60  # it still controls through the losses
    # compared with the same run on the in-process sim backend (no losses): same ballpark
    from qcar_jax.cli.rig import make_plant

    des = plant_numpy.simulated_desired(3000, FS, np.random.default_rng(1), rms=0.05)  # what --desired synthetic made
    runner = Runner(settings.load(settings_file), backends.SimBackend(make_plant("linear", FS, 0.0, 2), FS, "fast"), des,
                    RigOptions(control_duration_s=3.0))
    ms = runner.run()["metrics"]["control"]
    assert abs(m["rms_error_pct_unsprung"] - ms["rms_error_pct_unsprung"]) < 0.5 * ms["rms_error_pct_unsprung"]


def test_udp_stalled_target_faults_and_everything_stops(tmp_path, settings_file):
    server, port = start_server("--fast", "--stall-at", "1500", "--stall-s", "1.5")
    t0 = time.monotonic()
    rig = subprocess.run(
        QCAR + ["rig", "--settings", str(settings_file), "--backend", "udp", "--port", str(port), "--fast",
                "--desired", "synthetic", "--duration", "3", "--log", str(tmp_path / "run"), "--quiet"],
        capture_output=True, text=True, timeout=120,
    )
    rc, out, err = finish(server)
    assert time.monotonic() - t0 < 60
    assert rig.returncode == 3, rig.stdout + rig.stderr  # stopped by a fault
    assert rc == 0, err
    st = server_stats(out)
    assert st["end"] == "bye" and st["stalled_s"] == 1.5
    summ = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert [f["reason"] for f in summ["faults"]] == ["lost_samples"]
    assert summ["faults"][0]["state"] == "identify"
    assert summ["counts"]["silences"] >= 1
    log = read_log(tmp_path / "run")
    assert log.complete and log.end["stop_reason"] == "fault"
    assert log.column("seq")[-1] == 1499  # nothing after the stall reached the host


def test_wire_format_round_trip():
    from qcar_jax.rig import wire

    sess = wire.Session(wire.new_nonce())
    data = sess.pack_sample(7, 0.25, -1.5, 6, wire.STATUS_OVERRUN)
    assert sess.unpack_sample(data) == (7, 0.25, -1.5, 6, wire.STATUS_OVERRUN)
    assert sess.unpack_sample(b"junk") is None
    assert sess.unpack_command(sess.pack_command(9, -0.001, wire.CMD_BYE)) == (9, -0.001, wire.CMD_BYE)
    assert sess.unpack_command(data) is None  # a sample is not a command
    assert wire.Session(wire.new_nonce()).unpack_sample(data) is None  # another session's sample


def test_udp_backend_without_target_fails_cleanly():
    be = backends.UDPBackend("127.0.0.1", 9, connect_timeout_s=0.3)
    with pytest.raises(ConnectionError, match="no rig target answered"):
        be.open()


# --------------------------------------------------------------------------- NI-DAQmx on a fake driver


def make_fake_nidaqmx(late_at=()):
    """Just enough of the ``nidaqmx`` package: tasks with channels, a sample-clock timing
    namespace, HW-timed single-point read/write — with a plant behind them: the AI task reads
    the accelerometer volts (0.5 V/G) of the plant driven by the AO volts (10 V per 76.2 mm)."""
    drv = types.SimpleNamespace(
        constants=types.SimpleNamespace(AcquisitionType=types.SimpleNamespace(HW_TIMED_SINGLE_POINT="HWTSP")),
        tasks=[],
        volts_out=[],
        plant=plant_numpy.LinearQuarterCar(FS),
        x_prev=0.0,
        last_v=0.0,
    )

    class Channels:
        def __init__(self, task):
            self.task = task

        def add_ai_voltage_chan(self, ch, min_val, max_val):
            self.task.channels.append(("ai", ch, min_val, max_val))

        def add_ao_voltage_chan(self, ch, min_val, max_val):
            self.task.channels.append(("ao", ch, min_val, max_val))

    class Timing:
        def __init__(self, task):
            self.task = task

        def cfg_samp_clk_timing(self, rate, source="", sample_mode=None):
            self.task.clock = (rate, source, sample_mode)

    class Task:
        def __init__(self):
            self.channels, self.clock, self.started, self.closed, self.k = [], None, False, False, 0
            self.ai_channels = self.ao_channels = Channels(self)
            self.timing = Timing(self)
            drv.tasks.append(self)

        def start(self):
            self.started = True

        def stop(self):
            self.started = False

        def close(self):
            self.closed = True

        def wait_for_next_sample_clock(self, timeout):
            self.k += 1
            return self.k in late_at

        def read(self):
            x = drv.last_v / (10.0 / 0.0762)
            v = (x - drv.x_prev) * FS
            drv.x_prev = x
            ys, yu = drv.plant.step(v)
            return [ys * 0.5, yu * 0.5]

        def write(self, v):
            drv.last_v = v
            drv.volts_out.append(v)

    drv.Task = Task
    return drv


def test_daqmx_backend_runs_the_rig_on_a_fake_driver(tmp_path):
    drv = make_fake_nidaqmx(late_at={50, 51})
    be = backends.DAQmxBackend(ai_channels=("Dev3/ai0", "Dev3/ai1"), ao_channel="Dev3/ao1", fs=FS, driver=drv)
    s = settings.example()
    s["identification"].update(n_taps=32, duration_s=2.5, validation_s=0.5)
    s["control"].update(n_taps=64, delay=10, mu_normalized={"sprung": 0.01, "unsprung": 0.05})
    s = settings.validate(s)
    r = Runner(s, be, plant_numpy.simulated_desired(1500, FS, np.random.default_rng(0)), RigOptions(), log_path=tmp_path / "rig.log")
    summ = r.run()
    assert summ["stop_reason"] == "completed"
    ai, ao = drv.tasks
    assert ai.channels == [("ai", "Dev3/ai0", -10.0, 10.0), ("ai", "Dev3/ai1", -10.0, 10.0)]
    assert ao.channels == [("ao", "Dev3/ao1", -10.0, 10.0)]
    assert ai.clock == (FS, "", "HWTSP")
    assert ao.clock == (FS, "/Dev3/ai/SampleClock", "HWTSP")  # AO on the AI sample clock
    assert ai.closed and ao.closed and not ai.started
    assert summ["backend"]["late"] == 2  # is_late of wait_for_next_sample_clock is counted
    log = read_log(tmp_path / "rig.log")
    x = log.column("displacement_m")
    # volts written: 0 V before start, the displacement commands × 10 V / 76.2 mm, 0 V on close
    np.testing.assert_allclose(drv.volts_out[1:-1], x * (10.0 / 0.0762), rtol=1e-12)
    assert drv.volts_out[0] == 0.0 and drv.volts_out[-1] == 0.0
    # the accelerations come back in G (volts / 0.5 V/G): the loop closes and controls
    assert summ["metrics"]["control"]["rms_error_pct_unsprung"] < 60
    assert np.sum(log.column("state") == STATES.index("identify")) == 3000  # 2.5 s adapting + 0.5 s validation


def test_daqmx_backend_without_driver_says_how_to_install(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_nidaqmx(name, *a, **k):
        if name.startswith("nidaqmx"):
            raise ImportError("No module named 'nidaqmx'")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_nidaqmx)
    with pytest.raises(ImportError, match="pip install nidaqmx"):
        backends.DAQmxBackend().open()
