"""Hostile and careless input to the rig side (issue 17): `qcar rig`, `qcar rig-sim-server`,
`qcar rig-log`, the settings file, the UDP protocol, the log. Each test is one category; its
cases assert the exit status, a one-line message naming the key / flag / file, no traceback,
nothing partial left behind, a ramp (not a step) of the actuator command, and no log lost."""

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib

import numpy as np
import pytest

from qcar_jax.spec import rig_settings as settings
from qcar_jax.cli import main
from qcar_jax.rig import backends, fxlms, lms, wire
from qcar_jax.common import plant_numpy
from qcar_jax.rig.log import COLUMNS, STATES, LogWriter, read_log
from qcar_jax.rig.runner import RigError, RigOptions, Runner
from qcar_jax.rig.server import serve

FS = 1000.0
QCAR = [sys.executable, "-m", "qcar_jax.cli"]
RAMP_DOWN, STOPPED = STATES.index("ramp_down"), STATES.index("stopped")


def small_settings():
    s = settings.example()
    s["identification"].update(n_taps=64, duration_s=2.5, validation_s=0.5)
    s["control"].update(n_taps=128, delay=20, mu_normalized={"sprung": 0.01, "unsprung": 0.05})
    return settings.validate(s)


@pytest.fixture()
def settings_file(tmp_path):
    path = tmp_path / "best.yaml"
    settings.dump(small_settings(), path)
    return path


def one_line_error(err: str, prefix: str, *needles: str) -> str:
    """The message is one line, starts with the command's prefix, names what it must name."""
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(prefix), lines[0]
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


# --------------------------------------------------------------------------- 1. an exception in the loop


class RaisingPlant(plant_numpy.LinearQuarterCar):
    """The sim backend's read fails once, at plant step ``at`` (a driver error)."""

    def __init__(self, at):
        super().__init__(FS)
        self.at = at

    def reset(self):
        super().reset()
        self.k = 0

    def step(self, u):
        self.k += 1
        if self.k == self.at:
            raise OSError(5, "Input/output error")
        return super().step(u)


def _inject(monkeypatch, state, how):
    """Make the run fail in ``state``; returns the plant."""
    n_idle = 200
    if how == "backend":
        at = {"identify": n_idle + 1500, "control": n_idle + 2500 + 500 + 500 + 1500}[state]  # idle, ID, validation, hold
        return RaisingPlant(at)
    calls = {"n": 0}
    if state == "identify":  # the LMS step fails in the middle of identification
        real = lms.step

        def bad(*a, **k):
            calls["n"] += 1
            if calls["n"] == 1500:
                raise MemoryError("injected")
            return real(*a, **k)

        monkeypatch.setattr(lms, "step", bad)
    elif state == "hold":  # the switch to control fails (the n_taps 1e9 case)
        def bad_init(*a, **k):
            raise MemoryError("injected: cannot allocate the controller")

        monkeypatch.setattr(fxlms, "init", bad_init)
    else:  # the controller output fails in the middle of control
        real = fxlms.command

        def bad_cmd(*a, **k):
            calls["n"] += 1
            if calls["n"] == 1500:
                raise OverflowError("injected")
            return real(*a, **k)

        monkeypatch.setattr(fxlms, "command", bad_cmd)
    return plant_numpy.LinearQuarterCar(FS)


@pytest.mark.parametrize("state,how", [("identify", "compute"), ("hold", "compute"), ("control", "compute"),
                                       ("identify", "backend"), ("control", "backend")])
def test_exception_in_the_loop_ramps_the_command_to_zero(tmp_path, monkeypatch, state, how):
    plant = _inject(monkeypatch, state, how)
    opts = RigOptions(ramp_down_s=0.25)
    r = Runner(small_settings(), backends.SimBackend(plant, FS, "fast"), plant_numpy.simulated_desired(3000, FS, np.random.default_rng(1)),
               opts, log_path=tmp_path / "rig.log")
    with pytest.raises(RigError) as ei:
        r.run()
    msg = str(ei.value)
    assert "\n" not in msg and f"in state {state}" in msg and "ramped to zero" in msg
    assert ei.value.summary is not None and ei.value.summary["stop_reason"] == "error"
    log = read_log(tmp_path / "rig.log")
    # the log is complete: end record with the reason, every sample up to the end
    assert log.complete and log.problems == []
    assert log.end["stop_reason"] == "error" and log.end["error"]["state"] == state
    seq, st, x = log.column("seq"), log.column("state").astype(int), log.column("displacement_m")
    gaps = np.diff(seq)
    assert np.all(gaps >= 1) and int(np.sum(gaps - 1)) == (1 if how == "backend" else 0)  # a failed read loses that sample
    # the command: where it was at the error, then a raised-cosine ramp to exactly zero
    i0 = int(np.flatnonzero(st == RAMP_DOWN)[0])
    assert set(st[i0:].tolist()) <= {RAMP_DOWN, STOPPED} and st[-1] == STOPPED
    x0 = x[i0]  # the command held at the error
    assert abs(x0) > 1e-6, x0  # the actuator had moved
    before = np.abs(np.diff(x[i0 - 100 : i0]))
    assert abs(x0 - x[i0 - 1]) <= 1.5 * before.max() + 1e-12  # no jump at the error
    n_rd = int(round(opts.ramp_down_s * FS))
    steps = np.abs(np.diff(x[i0:]))
    assert steps.max() <= abs(x0) * np.pi / (2 * n_rd) * 1.001 + 1e-15  # a raised-cosine ramp, not a step
    assert steps.max() < 0.05 * abs(x0)
    first_zero = i0 + int(np.flatnonzero(x[i0:] == 0.0)[0])
    assert (seq[first_zero] - seq[i0 - 1]) / FS <= opts.ramp_down_s + 2 / FS
    assert np.all(x[first_zero:] == 0.0)
    assert np.sum(st == STOPPED) >= int(round(opts.stopped_s * FS))


def test_exception_in_the_loop_cli_exits_3_with_one_line(tmp_path, settings_file):
    code = (
        "import sys\n"
        "from qcar_jax.rig import fxlms\n"
        "real = fxlms.command\n"
        "n = [0]\n"
        "def bad(*a, **k):\n"
        "    n[0] += 1\n"
        "    if n[0] == 800:\n"
        "        raise MemoryError('injected')\n"
        "    return real(*a, **k)\n"
        "fxlms.command = bad\n"
        "from qcar_jax.cli import main\n"
        f"sys.exit(main(['rig', '--settings', {str(settings_file)!r}, '--fast', '--duration', '2', '--log', {str(tmp_path / 'run')!r}, '--quiet']))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 3, out.stderr
    one_line_error(out.stderr, "qcar rig: error: stopped by an error in state control", "MemoryError", "ramped to zero")
    summ = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summ["stop_reason"] == "error" and summ["error"]["exception"] == "MemoryError"
    log = read_log(tmp_path / "run")
    assert log.complete and log.end["stop_reason"] == "error"
    assert log.column("displacement_m")[-1] == 0.0


# --------------------------------------------------------------------------- 4. signals


@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGINT, signal.SIGTERM], ids=["SIGHUP", "SIGINT", "SIGTERM"])
def test_signal_ramps_down_and_keeps_every_sample(tmp_path, settings_file, sig):
    out_dir = tmp_path / "run"
    cmd = QCAR + ["rig", "--settings", str(settings_file), "--fast", "--duration", "120", "--log", str(out_dir)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        log_file = out_dir / "rig.log"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # identification well under way, the actuator moving
            if log_file.exists() and log_file.stat().st_size > 200_000:
                break
            time.sleep(0.05)
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    log = read_log(out_dir)
    assert log.complete and log.end["stop_reason"] == "signal"
    seq, st, x = log.column("seq"), log.column("state").astype(int), log.column("displacement_m")
    np.testing.assert_array_equal(seq, np.arange(seq.shape[0]))  # nothing lost
    i0 = int(np.flatnonzero(st == RAMP_DOWN)[0])
    assert abs(x[i0 - 1]) > 0 and x[-1] == 0.0
    assert np.max(np.abs(np.diff(x[i0 - 1 :]))) <= 1e-3 + 1e-12  # within the velocity limit: no step
    summ = json.loads((out_dir / "summary.json").read_text())
    assert f"stopped by signal {signal.Signals(sig).name}" in summ["notes"]


# --------------------------------------------------------------------------- 1, 6, 8, 10: settings files

BOMB = "".join(f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 9 if i else ['x'] * 9)}]\n" for i in range(9))


def _settings_text(**edits):
    import yaml

    s = small_settings()
    for dotted, v in edits.items():
        node = s
        keys = dotted.split(".")
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = v
    return yaml.safe_dump(s)


SETTINGS_CASES = {
    "n_taps-1e9": (lambda p: p.write_text(_settings_text(**{"control.n_taps": 1_000_000_000})), "control.n_taps: must be an integer >= 1 and <= 20000, got 1000000000"),
    "n_taps-400-digits": (lambda p: p.write_text(_settings_text(**{"control.n_taps": 10**400})), "control.n_taps: must be an integer >= 1 and <= 20000, got an integer of 1329 bits"),
    "id-n_taps-1e9": (lambda p: p.write_text(_settings_text(**{"identification.n_taps": 10**9})), "identification.n_taps"),
    "delay-ge-n_taps": (lambda p: p.write_text(_settings_text(**{"control.delay": 128})), "control.delay: must be < control.n_taps = 128"),
    "delay-1e6": (lambda p: p.write_text(_settings_text(**{"control.delay": 10**6})), "control.delay"),
    "fs-1e9": (lambda p: p.write_text(_settings_text(fs=1e9)), "fs: must be a number > 0 and <= 20000, got 1000000000"),
    "duration-1e9": (lambda p: p.write_text(_settings_text(**{"identification.duration_s": 1e9})), "identification.duration_s: must be a number > 0 and <= 3600, got 1000000000"),
    "filter-order": (lambda p: p.write_text(_settings_text(**{"identification.excitation.filters": [{"order": 10**6, "cutoff_hz": 60}]})), "identification.excitation.filters[0].order: must be an integer >= 1 and <= 16"),
    "rms-inf": (lambda p: p.write_text(_settings_text().replace("rms: 0.05", "rms: .inf")), "identification.excitation.rms: must be a number > 0 and <= 10, got inf"),
    "typo": (lambda p: p.write_text(_settings_text().replace("delay:", "dealy:")), "control.dealy: unknown key (did you mean 'delay'?)"),
    "alias-bomb": (lambda p: p.write_text(_settings_text() + BOMB), "expands to more than 100000 nodes"),  # 9**9 leaves, 1 kB of YAML
    "not-utf8": (lambda p: p.write_bytes(b"schema: qcar-rig-settings/1\nfs: 1000\n# \xff\xfe\n"), "not UTF-8 text"),
    "huge": (lambda p: p.write_bytes(b"#" * (2 << 20)), "larger than the 1048576 bytes allowed"),
    "directory": (lambda p: p.mkdir(), "not a regular file (a directory)"),
    "missing": (lambda p: None, "no such file"),
}


@pytest.mark.parametrize("case", list(SETTINGS_CASES))
def test_bad_settings_file_exit_2_naming_file_and_key(tmp_path, capsys, case):
    make, needle = SETTINGS_CASES[case]
    p = tmp_path / "best.yaml"
    make(p)
    t0 = time.monotonic()
    rc = main(["rig", "--settings", str(p), "--fast", "--log", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc == 2
    line = one_line_error(err, "qcar rig: error:", needle)
    assert str(p) in line
    assert len(line) < 400
    assert time.monotonic() - t0 < 10  # nothing expanded or allocated from the values
    assert not (tmp_path / "run").exists()


def test_dev_zero_as_settings_file(tmp_path, capsys):
    rc = main(["rig", "--settings", "/dev/zero", "--fast", "--log", str(tmp_path / "run")])
    assert rc == 2
    one_line_error(capsys.readouterr().err, "qcar rig: error:", "/dev/zero", "not a regular file")
    assert not (tmp_path / "run").exists()


# --------------------------------------------------------------------------- 3, 5, 6, 8, 10: flags and files


def _csv(path, rows, header="sprung,unsprung"):
    path.write_text(header + "\n" + "".join(f"{a},{b}\n" for a, b in rows))
    return str(path)


def _private(path, data: bytes):
    path.write_bytes(data)
    os.chmod(path, 0o600)
    return str(path)


FLAG_CASES = {
    # item 6: actuator and signal flags: finite and in range, naming the flag and the range
    "stroke-1e9": (lambda t: ["--stroke-mm", "1e9"], "--stroke-mm: must be a finite number in (0, 250]"),
    "stroke-nan": (lambda t: ["--stroke-mm", "nan"], "--stroke-mm: must be a finite number"),
    "stroke-neg": (lambda t: ["--stroke-mm", "-1"], "--stroke-mm: must be"),
    "noise-nan": (lambda t: ["--noise-g", "nan"], "--noise-g: must be a finite number in [0, 10]"),
    "noise-neg": (lambda t: ["--noise-g", "-0.1"], "--noise-g: must be"),
    "velocity-inf": (lambda t: ["--velocity-limit", "inf"], "--velocity-limit: must be a finite number in (0, 5]"),
    "accel-range-0": (lambda t: ["--accel-range-g", "0"], "--accel-range-g: must be"),
    "ramp-down-0.8": (lambda t: ["--ramp-down-s", "0.8"], "--ramp-down-s: must be a finite number in (0, 0.5] s"),
    "duration-1e9": (lambda t: ["--duration", "1e9"], "--duration: must be a finite number in (0, 3600]"),
    "id-duration-1e9": (lambda t: ["--id-duration", "1e9"], "--id-duration: must be a finite number in (0, 3600]"),
    "seed-negative": (lambda t: ["--seed", "-1"], "--seed: must be an integer in [0,"),
    "desired-rms-nan": (lambda t: ["--desired-rms", "nan"], "--desired-rms: must be"),
    "max-lost-burst-0": (lambda t: ["--max-lost-burst", "0"], "--max-lost-burst: must be an integer in [1, 100000]"),
    # item 6: a desired signal too short for the controller
    "desired-3-rows": (lambda t: ["--desired", _csv(t / "d.csv", [(0.1, 0.2), (0.0, 0.1), (-0.1, 0.0)])], "samples is too short; at least 500 samples"),
    "desired-zeros": (lambda t: ["--desired", _csv(t / "d.csv", [(0.0, 0.0)] * 600)], "the signal is all zeros"),
    "desired-not-utf8": (lambda t: ["--desired", str((t / "d.csv").write_bytes(b"sprung,unsprung\n0.1,\xff\n") and t / "d.csv")], "not UTF-8 text"),
    "desired-object-npy": (lambda t: ["--desired", str(np.save(t / "d.npy", np.array([[1, "a"]] * 600, dtype=object), allow_pickle=True) or t / "d.npy")], "object array"),
    "desired-bad-value": (lambda t: ["--desired", _csv(t / "d.csv", [(0.1, 0.2)] * 3 + [("x", 1)])], "line 5: a non-numeric"),
    "desired-dev-zero": (lambda t: ["--desired", "/dev/zero"], "--desired /dev/zero: not a regular file"),
    # item 10: object-dtype models
    "models-object": (lambda t: ["--models", str(np.savez(t / "m.npz", models=np.array([[1, "a"], [2, "b"]], dtype=object)) or t / "m.npz")], "array 'models' cannot be read: an object array"),
    "models-dev-zero": (lambda t: ["--models", "/dev/zero"], "/dev/zero: not a regular file"),
    # item 8: udp target address
    "port-99999": (lambda t: ["--backend", "udp", "--desired", _csv(t / "d.csv", [(0.1, 0.2)] * 600), "--port", "99999"], "--port: must be an integer in [1, 65535]"),
    "host-unresolvable": (lambda t: ["--backend", "udp", "--desired", _csv(t / "d.csv", [(0.1, 0.2)] * 600), "--host", "no-such-host.invalid"], "--host: cannot resolve 'no-such-host.invalid'"),
    "udp-timeout-0": (lambda t: ["--backend", "udp", "--desired", _csv(t / "d.csv", [(0.1, 0.2)] * 600), "--udp-timeout", "0"], "--udp-timeout: must be"),
    # item 5: key files
    "key-missing": (lambda t: ["--backend", "udp", "--desired", _csv(t / "d.csv", [(0.1, 0.2)] * 600), "--key-file", str(t / "nokey")], "no such file"),
    "key-short": (lambda t: ["--backend", "udp", "--desired", _csv(t / "d.csv", [(0.1, 0.2)] * 600), "--key-file", _private(t / "k", b"short\n")], "a key needs at least 16 bytes"),
    "key-world-readable": (lambda t: ["--backend", "udp", "--desired", _csv(t / "d.csv", [(0.1, 0.2)] * 600), "--key-file", str((t / "k").write_bytes(b"0" * 32) and t / "k")], "other users can read"),
    "key-with-sim": (lambda t: ["--key-file", _private(t / "k", b"0" * 32)], "--key-file: only with --backend udp"),
    # item 3 / 8: --log at a file
    "log-is-a-file": (lambda t: ["--log", str((t / "f").write_text("x") and t / "f")], "exists and is not a directory"),
}


@pytest.mark.parametrize("case", list(FLAG_CASES))
def test_bad_flags_exit_2_naming_the_flag(tmp_path, settings_file, capsys, case):
    make, needle = FLAG_CASES[case]
    extra = make(tmp_path)
    argv = ["rig", "--settings", str(settings_file), "--fast", "--log", str(tmp_path / "run")] + extra
    before = sorted(os.listdir(tmp_path))
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    one_line_error(err, "qcar rig: error:", needle)
    assert sorted(os.listdir(tmp_path)) == before  # nothing written, no run directory


# --------------------------------------------------------------------------- 3. run directories


def test_log_dir_of_an_earlier_run_is_refused_unless_overwrite(tmp_path, settings_file, capsys):
    run = tmp_path / "run"
    args = ["rig", "--settings", str(settings_file), "--fast", "--duration", "0.6", "--log", str(run), "--quiet"]
    assert main(args) == 0
    capsys.readouterr()
    first = {n: (run / n).read_bytes() for n in os.listdir(run)}
    assert set(first) == {"rig.log", "summary.json", "settings.yaml", "models.npz", "controller.npz"}
    rc = main(args)
    assert rc == 2
    one_line_error(capsys.readouterr().err, "qcar rig: error:", f"--log {run}", "an earlier run (rig.log", "--overwrite")
    assert {n: (run / n).read_bytes() for n in os.listdir(run)} == first  # untouched
    # a bad input with --overwrite changes nothing either
    assert main(args + ["--overwrite", "--stroke-mm", "nan"]) == 2
    assert {n: (run / n).read_bytes() for n in os.listdir(run)} == first
    # --overwrite: a fresh run, no file of the earlier one left
    (run / "rig.log").unlink()
    target = tmp_path / "precious.txt"
    target.write_text("keep me")
    os.symlink(target, run / "rig.log")  # a planted symlink is replaced, its target untouched
    capsys.readouterr()
    assert main(args + ["--overwrite", "--seed", "3"]) == 0
    assert target.read_text() == "keep me"
    assert not os.path.islink(run / "rig.log")
    log = read_log(run)
    assert log.complete and log.header["options"]["seed"] == 3


def test_log_writer_never_follows_or_truncates(tmp_path):
    target = tmp_path / "precious.txt"
    target.write_text("keep me")
    os.symlink(target, tmp_path / "rig.log")
    with pytest.raises(FileExistsError, match="never overwritten"):
        LogWriter(tmp_path / "rig.log", {"fs": FS})
    assert target.read_text() == "keep me"
    (tmp_path / "old.log").write_text("earlier run")
    with pytest.raises(FileExistsError):
        LogWriter(tmp_path / "old.log", {"fs": FS})
    assert (tmp_path / "old.log").read_text() == "earlier run"


def test_empty_existing_log_dir_is_used(tmp_path, settings_file, capsys):
    run = tmp_path / "run"
    run.mkdir()
    assert main(["rig", "--settings", str(settings_file), "--fast", "--duration", "0.6", "--log", str(run), "--quiet"]) == 0
    assert read_log(run).complete


# --------------------------------------------------------------------------- 5. the UDP session


class RecordingPlant:
    """Records the displacement the target applies each tick; reads zero."""

    input = "displacement"

    def __init__(self):
        self.applied = []

    def reset(self):
        self.applied.clear()

    def step(self, u):
        self.applied.append(u)
        return 0.0, 0.0


def start_target(plant, **kw):
    """``serve`` in a thread on a free loopback port; returns (thread, port, stats dict)."""
    ports, stats = [], {}
    kw.setdefault("idle_timeout_s", 3.0)
    kw.setdefault("max_duration_s", 20.0)
    th = threading.Thread(target=lambda: stats.update(serve(plant, port=0, fs=FS, pacing="fast", announce=ports.append, **kw)), daemon=True)
    th.start()
    deadline = time.monotonic() + 5
    while not ports and time.monotonic() < deadline:
        time.sleep(0.01)
    return th, ports[0], stats


def drive(port, commands, n, key=None):
    """A host session of ``n`` samples answering each with ``commands(k)``."""
    be = backends.UDPBackend("127.0.0.1", port, fs=FS, timeout_s=0.2, connect_timeout_s=3.0, key=key)
    be.open()
    try:
        for k in range(n):
            if be.read() is not None:
                be.write(commands(k))
    finally:
        be.close()
    return be


def rogue_socket():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(1.0)
    return s


@pytest.mark.parametrize("case", ["second-hello-refused", "forged-commands-ignored", "target-limits", "keyed-session",
                                  "key-required", "keys-differ", "first-hello-claims-then-host-told"])
def test_udp_session(case, tmp_path):
    plant = RecordingPlant()
    key = b"k" * 32 if case in ("keyed-session", "key-required", "keys-differ") else None
    th, port, stats = start_target(plant, key=key, stroke_m=0.0762, velocity_limit_m_s=1.0)
    try:
        if case in ("second-hello-refused", "forged-commands-ignored", "keyed-session"):
            rogue = rogue_socket()
            replies = []

            def small(k):
                if k == 300:  # while the session runs: a second hello, forged commands
                    nonce = wire.new_nonce()
                    rogue.sendto(wire.pack_hello(nonce, None), ("127.0.0.1", port))
                    try:
                        replies.append(wire.unpack_refuse(rogue.recv(wire.MAX_DATAGRAM), nonce))
                    except TimeoutError:
                        replies.append(None)
                    forged = wire.Session(wire.new_nonce(), None)
                    for j in range(50):
                        rogue.sendto(forged.pack_command(10**6 + j, 0.05), ("127.0.0.1", port))
                        rogue.sendto(b"QCC2" + b"\0" * 36, ("127.0.0.1", port))
                return 0.001 * np.sin(2 * np.pi * k / 200)

            be = drive(port, small, 1000, key=key)
            rogue.close()
            th.join(10)
            assert stats["end"] == "bye"
            assert replies == [wire.REFUSE_KEY_REQUIRED if key else wire.REFUSE_BUSY]
            assert stats["hellos_refused"] == 1 and stats["datagrams_rejected"] >= 100
            u = np.asarray(plant.applied)
            assert np.max(np.abs(u)) <= 0.001 + 1e-12  # nothing of the rogue's 50 mm arrived
            assert be.received >= 900 and stats["commands"] >= 900
            assert stats["authenticated"] is (key is not None)
        elif case == "target-limits":  # a host gone wrong: ±50 mm square wave
            drive(port, lambda k: 0.05 if (k // 100) % 2 else -0.05, 1000)
            th.join(10)
            u = np.asarray(plant.applied)
            assert np.max(np.abs(u)) <= 0.0762 + 1e-12
            assert np.max(np.abs(np.diff(u))) <= 1.0 / FS * (1 + 1e-9)  # the target's own velocity limit
            assert stats["commands_limited"] > 100
            assert stats["final_command_m"] == 0.0 and u[-1] == 0.0  # bye: ramped to zero
        elif case == "key-required":
            with pytest.raises(ConnectionError, match="requires a shared key"):
                backends.UDPBackend("127.0.0.1", port, connect_timeout_s=2.0).open()
            drive(port, lambda k: 0.0, 50, key=key)  # the keyed host still gets its session
            th.join(10)
            assert stats["end"] == "bye" and stats["hellos_refused"] == 1
        elif case == "keys-differ":
            with pytest.raises(ConnectionError, match="keys differ"):
                backends.UDPBackend("127.0.0.1", port, connect_timeout_s=2.0, key=b"x" * 32).open()
            drive(port, lambda k: 0.0, 50, key=key)
            th.join(10)
            assert stats["end"] == "bye"
        else:  # without a key the first hello wins the session; the real host is told why
            rogue = rogue_socket()
            nonce = wire.new_nonce()
            rogue.sendto(wire.pack_hello(nonce, None), ("127.0.0.1", port))
            session = wire.unpack_welcome(rogue.recv(wire.MAX_DATAGRAM), nonce, None)
            assert session is not None
            with pytest.raises(ConnectionError, match="in a session with another host"):
                backends.UDPBackend("127.0.0.1", port, connect_timeout_s=2.0).open()
            # the rogue's ±50 mm commands are held to the target's limits
            sess = wire.Session(session)
            for k in range(300):
                try:
                    seq = sess.unpack_sample(rogue.recv(wire.MAX_DATAGRAM))[0]
                except (TimeoutError, TypeError):
                    continue
                rogue.sendto(sess.pack_command(seq, 0.05 if (k // 50) % 2 else -0.05), ("127.0.0.1", port))
            rogue.sendto(sess.pack_command(seq, 0.0, wire.CMD_BYE), ("127.0.0.1", port))
            rogue.close()
            th.join(10)
            u = np.asarray(plant.applied)
            assert np.max(np.abs(np.diff(u))) <= 1.0 / FS * (1 + 1e-9) and np.max(np.abs(u)) <= 0.0762
            assert u[-1] == 0.0
    finally:
        th.join(15)
    assert not th.is_alive()  # everything stops by itself


def test_udp_no_target_exit_1_and_nothing_kept(tmp_path, settings_file, capsys):
    quiet = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    quiet.bind(("127.0.0.1", 0))  # a port where nobody answers
    try:
        rc = main(["rig", "--settings", str(settings_file), "--backend", "udp", "--port", str(quiet.getsockname()[1]),
                   "--desired", _csv(tmp_path / "d.csv", [(0.1, 0.2)] * 600), "--log", str(tmp_path / "run"), "--quiet"])
    finally:
        quiet.close()
    assert rc == 1
    one_line_error(capsys.readouterr().err, "qcar rig: error:", "no rig target answered at udp://127.0.0.1:")
    assert not (tmp_path / "run").exists()  # no half-made run directory


def test_udp_keyed_run_end_to_end(tmp_path, settings_file):
    """qcar rig ↔ qcar rig-sim-server, both with --key-file: the run completes."""
    key = _private(tmp_path / "key", b"0123456789abcdef0123456789abcdef\n")
    server = subprocess.Popen(QCAR + ["rig-sim-server", "--port", "0", "--fast", "--key-file", key, "--idle-timeout", "60", "--max-duration", "120"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = server.stdout.readline()
        assert line.startswith("listening on 127.0.0.1:"), server.stderr.read() if server.poll() is not None else line
        port = line.strip().rsplit(":", 1)[1]
        rig = subprocess.run(QCAR + ["rig", "--settings", str(settings_file), "--backend", "udp", "--port", port, "--fast", "--key-file", key,
                                     "--desired", "synthetic", "--duration", "1", "--log", str(tmp_path / "run"), "--quiet"],
                             capture_output=True, text=True, timeout=120)
        out, err = server.communicate(timeout=30)
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()
    assert rig.returncode == 0, rig.stderr
    st = json.loads(out.strip().splitlines()[-1])["rig-sim-server"]
    assert st["end"] == "bye" and st["authenticated"] and st["datagrams_rejected"] == 0
    summ = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summ["stop_reason"] == "completed" and summ["backend"]["authenticated"]


# --------------------------------------------------------------------------- 8. rig-sim-server


def test_sim_server_port_in_use_exit_2(capsys):
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        port = busy.getsockname()[1]
        rc = main(["rig-sim-server", "--port", str(port), "--idle-timeout", "1"])
    finally:
        busy.close()
    assert rc == 2
    one_line_error(capsys.readouterr().err, "qcar rig-sim-server: error:", f"--port {port}", "cannot listen")


@pytest.mark.parametrize("extra,needle", [(["--port", "99999"], "--port: must be an integer in [0, 65535]"),
                                          (["--stroke-mm", "1e9"], "--stroke-mm: must be"),
                                          (["--fs", "nan"], "--fs: must be"),
                                          (["--noise-g", "inf"], "--noise-g: must be"),
                                          (["--drop-samples", "1"], "--drop-samples: must be")])
def test_sim_server_bad_flags_exit_2(capsys, extra, needle):
    assert main(["rig-sim-server", *extra]) == 2
    one_line_error(capsys.readouterr().err, "qcar rig-sim-server: error:", needle)


# --------------------------------------------------------------------------- 9. rig-log after damage


def _rows(n):
    return np.arange(n * len(COLUMNS), dtype=float).reshape(n, len(COLUMNS))


def _write_log(path, rows, chunk_rows=100):
    w = LogWriter(path, {"fs": FS}, chunk_rows=chunk_rows)
    for row in rows:
        w.append(tuple(row))
        w.maybe_flush()
    w.close({"stop_reason": "completed"})
    return path.read_bytes()


def _old_format_log(rows, chunk_rows=100):
    """A log as written before the chunk header checksum (QCK1)."""
    body = json.dumps({"columns": list(COLUMNS), "states": list(STATES), "fs": FS}).encode()
    out = b"QCARLOG1\n" + struct.pack("<4sII", b"QHDR", len(body), zlib.crc32(body)) + body
    for i in range(0, len(rows), chunk_rows):
        payload = rows[i : i + chunk_rows].astype("<f8").tobytes()
        out += struct.pack("<4sIII", b"QCK1", len(rows[i : i + chunk_rows]), len(COLUMNS), zlib.crc32(payload)) + payload
    end = json.dumps({"stop_reason": "completed"}).encode()
    return out + struct.pack("<4sII", b"QEND", len(end), zlib.crc32(end)) + end


def _nth(raw, tag, n):
    i = -1
    for _ in range(n):
        i = raw.find(tag, i + 1)
    return i


@pytest.mark.parametrize("case", ["header-rows", "header-tag", "payload", "garbage-inserted", "old-format-header", "old-format-payload", "old-format-intact"])
def test_log_reader_resynchronises_after_a_corrupt_chunk(tmp_path, case, capsys):
    rows = _rows(1000)
    path = tmp_path / "rig.log"
    if case.startswith("old-format"):
        raw = bytearray(_old_format_log(rows))
        tag = b"QCK1"
    else:
        raw = bytearray(_write_log(path, rows))
        path.unlink()
        tag = b"QCK2"
    at = _nth(raw, tag, 3)  # the third of ten chunks
    expect = np.concatenate([rows[:200], rows[300:]])
    if case in ("header-rows", "old-format-header"):
        raw[at + 4 : at + 8] = struct.pack("<I", 0x7FFFFFFF)  # n_rows: huge
    elif case == "header-tag":
        raw[at + 1] ^= 0xFF
    elif case in ("payload", "old-format-payload"):
        raw[at + 100] ^= 0xFF
    elif case == "garbage-inserted":
        raw[at:at] = os.urandom(777)
        expect = rows
    else:
        expect = rows
    path.write_bytes(bytes(raw))
    log = read_log(path)
    np.testing.assert_array_equal(log.data, expect)  # every complete chunk after the damage is read
    assert log.end == {"stop_reason": "completed"}
    if case == "old-format-intact":
        assert log.complete and log.problems == []
        return
    assert not log.complete and len(log.problems) == 1
    assert "skipped" in log.problems[0] and f"byte {at}" in log.problems[0]
    assert main(["rig-log", "summarize", str(path)]) == 1
    out = capsys.readouterr().out
    assert "INCOMPLETE" in out and "skipped" in out


@pytest.mark.parametrize("what,needle", [("dev-zero", "not a regular file"), ("not-a-log", "not a qcar rig log"),
                                         ("empty-dir", "no rig log at"), ("plot-dir-missing", "--plot")])
def test_rig_log_bad_input_exit_2(tmp_path, capsys, what, needle):
    if what == "dev-zero":
        argv = ["rig-log", "summarize", "/dev/zero"]
    elif what == "not-a-log":
        (tmp_path / "x.log").write_bytes(b"hello" * 100)
        argv = ["rig-log", "summarize", str(tmp_path / "x.log")]
    elif what == "empty-dir":
        argv = ["rig-log", "summarize", str(tmp_path)]
    else:
        _write_log(tmp_path / "rig.log", _rows(10))
        argv = ["rig-log", "summarize", str(tmp_path), "--plot", "/nonexistent/dir/p.png"]
    assert main(argv) == 2
    one_line_error(capsys.readouterr().err, "qcar rig-log: error:", needle)
