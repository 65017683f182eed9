"""I/O backends of the rig runner behind one small protocol.

A backend owns the sample clock. Per sample the runner calls::

    sample = backend.read()      # wait for the next sample clock; (seq, sprung_g, unsprung_g) or None
    backend.write(displacement_m)   # the actuator displacement command for the next sample

``seq`` is the target's sample counter (0, 1, 2, …); a jump means samples were lost (the
runner counts them). ``None`` means nothing arrived within the backend's timeout (the runner
counts the silence). ``open()`` / ``close()`` bracket a run; ``stats()`` returns the
backend's own counters (lost, late, timeouts, …) for the summary.

Timing convention (every backend, and the JAX simulation with ``dac_delay=1``): the command
written after sample k is applied by the target from sample k+1 on; the accelerations of
sample k respond to the commands up to k−1.

Backends:

* :class:`SimBackend` — a numpy plant (any object with ``reset()`` / ``step(u)``, see
  :mod:`qcar_jax.common.plant_numpy`) paced in real time at ``fs`` or, with ``pacing="fast"``,
  as fast as the loop runs.
* :class:`UDPBackend` — one datagram per sample each way with a real-time target
  (``qcar rig-sim-server`` plays one) after a session handshake, optionally authenticated
  with a shared key (:mod:`qcar_jax.rig.wire`); sequence numbers, timeouts, loss counting.
* :class:`DAQmxBackend` — NI-DAQmx hardware-timed single-point I/O (import-guarded; tested
  against a fake driver).
"""

from __future__ import annotations

import socket
import time
from typing import Protocol

from qcar_jax.common.io import short_repr
from qcar_jax.rig import wire

__all__ = ["Backend", "SimBackend", "UDPBackend", "DAQmxBackend", "plant_from_file", "MultiSimBackend", "MultiUDPBackend",
           "MultiDAQmxBackend", "parse_channel_list"]


class Backend(Protocol):
    fs: float

    def open(self) -> None: ...

    def read(self) -> tuple[int, float, float] | None: ...

    def write(self, displacement_m: float) -> None: ...

    def close(self) -> None: ...

    def stats(self) -> dict: ...


# --------------------------------------------------------------------------- sim


def plant_from_file(path: str, fs: float, noise_g: float = 0.0, seed: int = 0):
    """The sim backend's plant from a plant file (``qcar rig --plant FILE.yaml``): the file's
    quarter car and effects (the sweep's ``plant:`` schema, a twin file too) as
    :class:`~qcar_jax.common.effects_numpy.NumpyRigPlant`. The file's ``input_delay_samples``
    (the sweep's model of the rig's read-then-write delay) is not added: the runner's loop
    makes that delay itself. ``noise_g`` > 0 overrides the sensor noise floor [G rms]."""
    from qcar_jax.common.effects_numpy import NumpyRigPlant
    from qcar_jax.spec.plant import load_plant_file

    spec = load_plant_file(path)
    if spec.effects is None:
        effects = {"preset": "ideal", "method": spec.method}
    else:
        effects = {k: v for k, v in spec.effects.items() if k != "preset"}
    if noise_g > 0:
        effects.update(sensor_noise=True, noise_rms_g=float(noise_g))
    return NumpyRigPlant(spec.physical_parameters(), effects, fs=fs, seed=seed)


class SimBackend:
    """A numpy plant behind the backend protocol.

    Args:
      plant: object with ``reset()``, ``step(u) -> (sprung_g, unsprung_g)`` and optionally
        ``input`` = ``"velocity"`` (the default, the project's plant convention: u is road
        velocity [m/s], so the displacement command is differentiated,
        ``v_k = (x_k − x_{k−1})·fs``) or ``"displacement"`` (u is the command in m).
        :class:`~qcar_jax.common.plant_numpy.LinearQuarterCar` and
        :class:`~qcar_jax.common.effects_numpy.NumpyRigPlant` both take velocity.
      fs: sample rate [Hz].
      pacing: ``"realtime"`` (sleep to each tick of a wall clock; a loop that falls a whole
        tick behind loses samples, as with a hardware clock) or ``"fast"`` (no waiting).
    """

    def __init__(self, plant, fs: float = 1000.0, pacing: str = "fast"):
        if pacing not in ("realtime", "fast"):
            raise ValueError(f"pacing must be 'realtime' or 'fast', got {pacing!r}")
        self.plant = plant
        self.fs = float(fs)
        self.pacing = pacing
        self._velocity = getattr(plant, "input", "velocity") == "velocity"
        self._seq = -1
        self._cmd = 0.0
        self._prev_cmd = 0.0
        self.lost = 0
        self._t0 = None

    def open(self) -> None:
        self.plant.reset()
        self._seq = -1
        self._cmd = self._prev_cmd = 0.0
        self.lost = 0
        self._t0 = None  # the clock starts at the first read

    def _plant_step(self):
        if self._velocity:
            u = (self._cmd - self._prev_cmd) * self.fs
            self._prev_cmd = self._cmd
        else:
            u = self._cmd
        return self.plant.step(u)

    def read(self):
        if self.pacing == "realtime":
            if self._t0 is None:
                self._t0 = time.perf_counter()
            dt = 1.0 / self.fs
            target = self._t0 + (self._seq + 1) * dt
            now = time.perf_counter()
            if now < target:
                if target - now > 3e-4:
                    time.sleep(target - now - 2e-4)
                while time.perf_counter() < target:
                    pass
            else:
                # ticks the hardware clock produced while the loop was busy: the plant ran on
                # with the held command and those samples are gone
                missed = int((now - target) / dt)
                for _ in range(missed):
                    self._seq += 1
                    self._plant_step()
                self.lost += missed
        self._seq += 1
        s, u = self._plant_step()
        return self._seq, s, u

    def write(self, displacement_m: float) -> None:
        self._cmd = float(displacement_m)

    def close(self) -> None:
        pass

    def stats(self) -> dict:
        return {"backend": "sim", "pacing": self.pacing, "samples": self._seq + 1, "lost": self.lost}


# --------------------------------------------------------------------------- udp


class UDPBackend:
    """Host side of the one-datagram-per-sample protocol (:mod:`qcar_jax.rig.wire`).

    ``open`` performs the session handshake (hello with a fresh nonce until the target's
    welcome echoes it; a refusal — busy with another host, key mismatch — is a
    ``ConnectionError`` saying so), then waits for the first sample. The target owns the clock:
    each tick it samples the accelerometers and sends ``(seq, sprung, unsprung, applied,
    status)``; the host answers with the command for that ``seq``; the target applies the
    newest command it has from its next tick on. ``read`` returns the next sample of this
    session with a higher ``seq`` (older, duplicated, foreign or forged datagrams are dropped
    and counted), or None after ``timeout_s`` of silence.

    Args: ``host``, ``port`` of the target; ``fs`` [Hz]; ``timeout_s`` per read;
    ``connect_timeout_s`` for the handshake and the first sample; ``key``: the shared key
    (bytes, :func:`qcar_jax.rig.wire.load_key`) or None.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 15000, fs: float = 1000.0, timeout_s: float = 0.05, connect_timeout_s: float = 5.0, key: bytes | None = None):
        self.host, self.port, self.fs = host, int(port), float(fs)
        self.timeout_s = float(timeout_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.key = key
        self._sock = None
        self._session = None
        self._last_seq = -1
        self._last_sent = -1
        self.received = 0
        self.lost = 0
        self.stale = 0
        self.rejected = 0
        self.timeouts = 0
        self.commands_not_applied = 0
        self.target_overruns = 0
        self.target_limited = 0
        self._last_applied = -1
        self._pending = None

    def _handshake(self, sock, deadline: float) -> wire.Session:
        host_nonce = wire.new_nonce()
        hello = wire.pack_hello(host_nonce, self.key)
        sock.settimeout(0.05)
        while True:
            try:
                sock.send(hello)
                data = sock.recv(wire.MAX_DATAGRAM)
            except TimeoutError:
                data = None
            except ConnectionRefusedError:  # ICMP: nothing listens there (yet)
                data = None
                time.sleep(0.05)
            if data is not None:
                session_nonce = wire.unpack_welcome(data, host_nonce, self.key)
                if session_nonce is not None:
                    return wire.Session(session_nonce, self.key)
                reason = wire.unpack_refuse(data, host_nonce)
                if reason is not None:
                    raise ConnectionError(f"the rig target at udp://{self.host}:{self.port} refused the session: {wire.REFUSE_REASONS.get(reason, f'reason {reason}')}")
                self.rejected += 1
            if time.monotonic() > deadline:
                raise ConnectionError(f"no rig target answered at udp://{self.host}:{self.port} within {self.connect_timeout_s:g} s")

    def open(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.connect((self.host, self.port))  # the kernel drops datagrams from any other address
            deadline = time.monotonic() + self.connect_timeout_s
            session = self._handshake(sock, deadline)
            # the first sample of the session
            while True:
                try:
                    data = sock.recv(self._max_datagram)
                except (TimeoutError, ConnectionRefusedError):
                    data = None
                if data is not None and self._unpack(session, data) is not None:
                    self._pending = data
                    break
                if time.monotonic() > deadline:
                    raise ConnectionError(f"the rig target at udp://{self.host}:{self.port} accepted the session but sent no sample within {self.connect_timeout_s:g} s")
        except BaseException:
            sock.close()
            raise
        sock.settimeout(self.timeout_s)
        self._sock, self._session = sock, session

    def read(self):
        sock = self._sock
        session = self._session
        while True:
            if self._pending is not None:
                data, self._pending = self._pending, None
            else:
                try:
                    data = sock.recv(self._max_datagram)
                except TimeoutError:
                    self.timeouts += 1
                    return None
                except ConnectionRefusedError:
                    # the target's port is closed (ICMP); treat as silence
                    self.timeouts += 1
                    time.sleep(self.timeout_s)
                    return None
            msg = self._unpack(session, data)
            if msg is None:
                self.rejected += 1
                continue
            if msg[0] <= self._last_seq:
                self.stale += 1
                continue
            seq, applied, status = msg[0], msg[-2], msg[-1]
            if self._last_seq >= 0:
                self.lost += seq - self._last_seq - 1
            self._last_seq = seq
            self.received += 1
            if status & wire.STATUS_OVERRUN:
                self.target_overruns += 1
            if status & wire.STATUS_LIMITED:
                self.target_limited += 1
            if applied < seq - 1 and self._last_sent >= seq - 1:
                # the command answering seq−1 did not reach the target in time
                self.commands_not_applied += 1
            self._last_applied = applied
            return self._reading(msg)

    def write(self, displacement_m: float) -> None:
        self._last_sent = self._last_seq
        try:
            self._sock.send(self._pack(self._last_seq, displacement_m, 0))
        except ConnectionRefusedError:
            pass

    def close(self) -> None:
        if self._sock is not None:
            for _ in range(3):
                try:
                    self._sock.send(self._pack(max(self._last_seq, 0), self._rest, wire.CMD_BYE))
                except OSError:
                    pass
            self._sock.close()
            self._sock = None

    # the datagrams of the one-actuator protocol (MultiUDPBackend: the multi-channel ones)
    _max_datagram = wire.MAX_DATAGRAM
    _rest = 0.0  # the command of a bye

    def _unpack(self, session, data):
        return session.unpack_sample(data)

    def _reading(self, msg):
        return msg[0], msg[1], msg[2]

    def _pack(self, seq, displacement, flags):
        return self._session.pack_command(seq, displacement, flags)

    def stats(self) -> dict:
        return {
            "backend": "udp",
            "target": f"{self.host}:{self.port}",
            "authenticated": self.key is not None,
            "received": self.received,
            "lost": self.lost,
            "stale": self.stale,
            "rejected": self.rejected,
            "timeouts": self.timeouts,
            "commands_not_applied": self.commands_not_applied,
            "target_overruns": self.target_overruns,
            "target_limited": self.target_limited,
        }


# --------------------------------------------------------------------------- NI-DAQmx


def _import_nidaqmx():
    try:
        import nidaqmx
        import nidaqmx.constants
    except ImportError as exc:  # pragma: no cover - depends on the lab machine
        raise ImportError(
            "the daqmx backend needs NI-DAQmx and its Python API: install the NI-DAQmx driver, "
            "then `pip install nidaqmx`"
        ) from exc
    return nidaqmx


class DAQmxBackend:
    """NI-DAQmx hardware-timed single-point I/O (a PCI/PXI/cDAQ card with a sample clock).

    Two tasks on one device: analog input (the two accelerometers) clocked at ``fs`` in
    ``HW_TIMED_SINGLE_POINT`` mode, and analog output (the actuator's external displacement
    command) on the input's sample clock. Each ``read`` waits for the next sample clock
    (``wait_for_next_sample_clock``; a late return counts a missed deadline), then reads one
    sample per channel; ``write`` writes one value.

    Args:
      ai_channels: two physical channels ``(sprung, unsprung)``, e.g. ``("Dev1/ai0", "Dev1/ai1")``.
      ao_channel: the command output, e.g. ``"Dev1/ao0"``.
      fs: sample rate [Hz].
      sensitivity_v_per_g: accelerometer chain sensitivity (PCB 333B40: ≈0.5 V/G, §6.1.1),
        a number or ``(sprung, unsprung)``.
      volts_per_m: command scaling of the servo controller (default ±10 V = ±3 in stroke).
      ai_range_v / ao_range_v: channel ranges [V].
      driver: the ``nidaqmx`` module (default: imported on ``open``); tests pass a fake.
    """

    def __init__(
        self,
        ai_channels=("Dev1/ai0", "Dev1/ai1"),
        ao_channel: str = "Dev1/ao0",
        fs: float = 1000.0,
        sensitivity_v_per_g=0.5,
        volts_per_m: float = 10.0 / 0.0762,
        ai_range_v: float = 10.0,
        ao_range_v: float = 10.0,
        timeout_s: float = 0.1,
        driver=None,
    ):
        if len(ai_channels) != 2:
            raise ValueError(f"ai_channels must name two channels (sprung, unsprung), got {ai_channels!r}")
        self.ai_channels = tuple(ai_channels)
        self.ao_channel = ao_channel
        self.fs = float(fs)
        sens = sensitivity_v_per_g if isinstance(sensitivity_v_per_g, (tuple, list)) else (sensitivity_v_per_g,) * 2
        if not all(float(s) > 0 for s in sens):
            raise ValueError(f"sensitivity_v_per_g must be > 0, got {sensitivity_v_per_g!r}")
        self.sensitivity = (float(sens[0]), float(sens[1]))
        self.volts_per_m = float(volts_per_m)
        self.ai_range_v = float(ai_range_v)
        self.ao_range_v = float(ao_range_v)
        self.timeout_s = float(timeout_s)
        self._driver = driver
        self._ai = self._ao = None
        self._seq = -1
        self.late = 0
        self.ao_clipped = 0

    def open(self) -> None:
        nidaqmx = self._driver if self._driver is not None else _import_nidaqmx()
        const = nidaqmx.constants
        ai = nidaqmx.Task()
        ao = nidaqmx.Task()
        try:
            for ch in self.ai_channels:
                ai.ai_channels.add_ai_voltage_chan(ch, min_val=-self.ai_range_v, max_val=self.ai_range_v)
            ai.timing.cfg_samp_clk_timing(self.fs, sample_mode=const.AcquisitionType.HW_TIMED_SINGLE_POINT)
            ao.ao_channels.add_ao_voltage_chan(self.ao_channel, min_val=-self.ao_range_v, max_val=self.ao_range_v)
            dev = self.ai_channels[0].split("/")[0]
            ao.timing.cfg_samp_clk_timing(
                self.fs, source=f"/{dev}/ai/SampleClock", sample_mode=const.AcquisitionType.HW_TIMED_SINGLE_POINT
            )
            ao.write(0.0)
            ao.start()
            ai.start()
        except BaseException:
            ai.close()
            ao.close()
            raise
        self._ai, self._ao = ai, ao
        self._seq = -1

    def read(self):
        is_late = self._ai.wait_for_next_sample_clock(timeout=self.timeout_s)
        if is_late:
            self.late += 1
        v = self._ai.read()
        self._seq += 1
        return self._seq, float(v[0]) / self.sensitivity[0], float(v[1]) / self.sensitivity[1]

    def write(self, displacement_m: float) -> None:
        v = displacement_m * self.volts_per_m
        if not -self.ao_range_v <= v <= self.ao_range_v:
            self.ao_clipped += 1
            v = max(-self.ao_range_v, min(self.ao_range_v, v))
        self._ao.write(v)

    def close(self) -> None:
        for task in (self._ao, self._ai):
            if task is not None:
                try:
                    if task is self._ao:
                        task.write(0.0)
                    task.stop()
                finally:
                    task.close()
        self._ai = self._ao = None

    def stats(self) -> dict:
        return {"backend": "daqmx", "samples": self._seq + 1, "late": self.late, "ao_clipped": self.ao_clipped}


# =========================================================================== several channels (the full car)
# The multi-channel protocol of qcar_jax.rig.runner_multi: read() -> (seq, y (M,)) | None,
# write(displacements (N,)); the same clock and timing convention as above.


class MultiSimBackend:
    """A numpy multi-input plant behind the multi-channel protocol (the full car:
    :class:`~qcar_jax.common.plant_numpy.LinearFullCar`, ``step(u (N,)) -> y (M,)``, input road
    velocity: the displacement commands are differentiated, ``v_k = (x_k − x_{k−1})·fs``).
    ``pacing`` as :class:`SimBackend`. ``fault_at``: test hook ``{sample: channel}`` — that
    measurement channel reads NaN at that sample (an accelerometer cable pulled)."""

    def __init__(self, plant, fs: float = 1000.0, pacing: str = "fast", fault_at: dict | None = None):
        if pacing not in ("realtime", "fast"):
            raise ValueError(f"pacing must be 'realtime' or 'fast', got {pacing!r}")
        self.plant = plant
        self.fs = float(fs)
        self.pacing = pacing
        self.fault_at = dict(fault_at or {})
        self.n_inputs = int(plant.n_inputs)
        self._seq = -1
        self.lost = 0
        self._t0 = None
        self.commands: list = []  # every displacement vector written [m] (tests)

    def open(self) -> None:
        import numpy as np

        self.plant.reset()
        self._seq = -1
        self._cmd = np.zeros(self.n_inputs)
        self._prev = np.zeros(self.n_inputs)
        self.lost = 0
        self._t0 = None

    def _plant_step(self):
        u = (self._cmd - self._prev) * self.fs
        self._prev = self._cmd
        return self.plant.step(u)

    def read(self):
        if self.pacing == "realtime":
            if self._t0 is None:
                self._t0 = time.perf_counter()
            dt = 1.0 / self.fs
            target = self._t0 + (self._seq + 1) * dt
            now = time.perf_counter()
            if now < target:
                if target - now > 3e-4:
                    time.sleep(target - now - 2e-4)
                while time.perf_counter() < target:
                    pass
            else:
                missed = int((now - target) / dt)
                for _ in range(missed):
                    self._seq += 1
                    self._plant_step()
                self.lost += missed
        self._seq += 1
        y = self._plant_step()
        if self._seq in self.fault_at:
            y = y.copy()
            y[self.fault_at[self._seq]] = float("nan")
        return self._seq, y

    def write(self, displacements_m) -> None:
        import numpy as np

        self._cmd = np.array(displacements_m, dtype=float)
        self.commands.append(self._cmd)

    def close(self) -> None:
        pass

    def stats(self) -> dict:
        return {"backend": "sim", "pacing": self.pacing, "samples": self._seq + 1, "lost": self.lost, "channels_in": self.n_inputs}


class MultiUDPBackend(UDPBackend):
    """:class:`UDPBackend` with the multi-channel datagrams of :mod:`qcar_jax.rig.wire`
    (``n_measurements`` accelerations in, ``n_commands`` displacements out, per sample)."""

    _max_datagram = wire.MAX_MULTI_DATAGRAM

    def __init__(self, n_measurements: int, n_commands: int, **kw):
        super().__init__(**kw)
        self.n_measurements, self.n_commands = int(n_measurements), int(n_commands)
        self._rest = [0.0] * self.n_commands

    def _unpack(self, session, data):
        return wire.unpack_multi_sample(session, data, self.n_measurements)

    def _reading(self, msg):
        return msg[0], msg[1]

    def _pack(self, seq, displacements, flags):
        return wire.pack_multi_command(self._session, seq, displacements, flags)

    def stats(self) -> dict:
        return {**super().stats(), "channels": {"measurements": self.n_measurements, "commands": self.n_commands}}


def parse_channel_list(text: str, flag: str, kind: str, n_expected: int) -> tuple[str, ...]:
    """NI-DAQmx physical channels from ``text``: comma-separated names and ranges
    (``Dev1/ai0:7`` = ``Dev1/ai0`` … ``Dev1/ai7``; ``Dev1/ai0:3, Dev1/ai8:11``), each
    ``DEVICE/<kind>N``; exactly ``n_expected`` of them, none twice, all on one device (one
    sample clock). A ``ValueError`` naming ``flag`` otherwise."""
    import re

    pat = re.compile(rf"^([A-Za-z][A-Za-z0-9_]*)/{kind}(\d+)(?::(\d+))?$")
    out = []
    for part in (p.strip() for p in str(text).split(",")):
        m = pat.match(part)
        if not m:
            raise ValueError(f"{flag}: {short_repr(part)} is not a channel DEVICE/{kind}N or a range DEVICE/{kind}N:M "
                             f"(e.g. Dev1/{kind}0:{max(0, n_expected - 1)})")
        dev, lo = m.group(1), int(m.group(2))
        hi = lo if m.group(3) is None else int(m.group(3))
        if hi < lo:
            raise ValueError(f"{flag}: the range {part} runs backwards; write DEVICE/{kind}LOW:HIGH")
        out += [f"{dev}/{kind}{i}" for i in range(lo, hi + 1)]
        if len(out) > 1024:
            raise ValueError(f"{flag}: more than 1024 channels")
    if len(set(out)) != len(out):
        dup = next(c for c in out if out.count(c) > 1)
        raise ValueError(f"{flag}: channel {dup} is listed twice")
    devices = sorted({c.split("/")[0] for c in out})
    if len(devices) > 1:
        raise ValueError(f"{flag}: the channels are on several devices {devices}; one device (one sample clock) only")
    if len(out) != n_expected:
        raise ValueError(f"{flag}: {len(out)} channels ({', '.join(out)}), but the settings have {n_expected}")
    return tuple(out)


class MultiDAQmxBackend(DAQmxBackend):
    """:class:`DAQmxBackend` with ``M`` accelerometer inputs and ``N`` command outputs on one
    device's sample clock (channel lists: :func:`parse_channel_list`); ``read`` returns
    ``(seq, y (M,))`` [G] (each channel divided by its sensitivity), ``write`` takes ``(N,)`` [m]
    (each scaled by ``volts_per_m``, clipped to ±``ao_range_v`` and counted per channel).

    Args: ``ai_channels (M,)``, ``ao_channels (N,)``, ``fs``; ``sensitivity_v_per_g`` a number
    or ``(M,)``; ``volts_per_m`` a number or ``(N,)``; ranges, timeout, ``driver`` as the base."""

    def __init__(self, ai_channels, ao_channels, fs: float = 1000.0, sensitivity_v_per_g=0.5,
                 volts_per_m=10.0 / 0.0762, ai_range_v: float = 10.0, ao_range_v: float = 10.0,
                 timeout_s: float = 0.1, driver=None):
        import numpy as np

        self.ai_channels, self.ao_channels = tuple(ai_channels), tuple(ao_channels)
        if not self.ai_channels or not self.ao_channels:
            raise ValueError("ai_channels and ao_channels must each name at least one channel")
        self.ao_channel = self.ao_channels[0]
        self.fs = float(fs)
        sens = np.broadcast_to(np.asarray(sensitivity_v_per_g, float), (len(self.ai_channels),))
        vpm = np.broadcast_to(np.asarray(volts_per_m, float), (len(self.ao_channels),))
        if not (np.all(sens > 0) and np.all(np.isfinite(sens))):
            raise ValueError(f"sensitivity_v_per_g must be > 0 per input channel, got {sensitivity_v_per_g!r}")
        if not (np.all(vpm > 0) and np.all(np.isfinite(vpm))):
            raise ValueError(f"volts_per_m must be > 0 per output channel, got {volts_per_m!r}")
        self.sensitivity, self.volts_per_m = sens.copy(), vpm.copy()
        self.ai_range_v, self.ao_range_v = float(ai_range_v), float(ao_range_v)
        self.timeout_s = float(timeout_s)
        self._driver = driver
        self._ai = self._ao = None
        self._seq = -1
        self.late = 0
        self.ao_clipped_by_channel = [0] * len(self.ao_channels)

    @property
    def ao_clipped(self) -> int:
        return sum(self.ao_clipped_by_channel)

    def open(self) -> None:
        nidaqmx = self._driver if self._driver is not None else _import_nidaqmx()
        const = nidaqmx.constants
        ai, ao = nidaqmx.Task(), nidaqmx.Task()
        try:
            for ch in self.ai_channels:
                ai.ai_channels.add_ai_voltage_chan(ch, min_val=-self.ai_range_v, max_val=self.ai_range_v)
            ai.timing.cfg_samp_clk_timing(self.fs, sample_mode=const.AcquisitionType.HW_TIMED_SINGLE_POINT)
            for ch in self.ao_channels:
                ao.ao_channels.add_ao_voltage_chan(ch, min_val=-self.ao_range_v, max_val=self.ao_range_v)
            dev = self.ai_channels[0].split("/")[0]
            ao.timing.cfg_samp_clk_timing(self.fs, source=f"/{dev}/ai/SampleClock",
                                          sample_mode=const.AcquisitionType.HW_TIMED_SINGLE_POINT)
            ao.write([0.0] * len(self.ao_channels))
            ao.start()
            ai.start()
        except BaseException:
            ai.close()
            ao.close()
            raise
        self._ai, self._ao = ai, ao
        self._seq = -1

    def read(self):
        import numpy as np

        if self._ai.wait_for_next_sample_clock(timeout=self.timeout_s):
            self.late += 1
        v = np.asarray(self._ai.read(), dtype=float)
        self._seq += 1
        return self._seq, v / self.sensitivity

    def write(self, displacements_m) -> None:
        import numpy as np

        v = np.asarray(displacements_m, dtype=float) * self.volts_per_m
        over = np.abs(v) > self.ao_range_v
        if over.any():
            for i in np.flatnonzero(over):
                self.ao_clipped_by_channel[i] += 1
            v = np.clip(v, -self.ao_range_v, self.ao_range_v)
        self._ao.write(v.tolist())

    def close(self) -> None:
        for task in (self._ao, self._ai):
            if task is not None:
                try:
                    if task is self._ao:
                        task.write([0.0] * len(self.ao_channels))
                    task.stop()
                finally:
                    task.close()
        self._ai = self._ao = None

    def stats(self) -> dict:
        return {"backend": "daqmx", "samples": self._seq + 1, "late": self.late, "ao_clipped": self.ao_clipped,
                "ao_clipped_by_channel": dict(zip(self.ao_channels, self.ao_clipped_by_channel))}
