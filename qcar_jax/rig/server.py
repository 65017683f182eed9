"""``qcar rig-sim-server``: a simulated rig target behind the UDP protocol, on 127.0.0.1 only.

It plays the real-time box of the lab: it owns the sample clock, and on each tick k it

1. takes the newest command received so far (from the host's answer to sample k−1, ideally),
2. steps the plant with it and samples the two accelerations,
3. sends ``(k, sprung, unsprung, applied_cmd_seq, status)`` to the host.

``pacing="realtime"`` ticks on the wall clock at fs; ``pacing="fast"`` runs lock-step (each
tick waits up to ``cmd_timeout_s`` for the answer to the previous sample), so a whole run takes
only as long as the computation. Like a real target it protects the hardware on its own: when
the host is silent for ``host_timeout_s`` it ramps its held command to zero over
``safety_ramp_s``; after ``idle_timeout_s`` of silence, a ``bye`` from the host, or
``max_duration_s`` it stops.

Test hooks: ``drop_samples`` / ``drop_commands`` (probabilities of losing a datagram in each
direction, seeded) and ``stall_at`` / ``stall_s`` (stop answering at a sample for a while).
"""

from __future__ import annotations

import json
import random
import select
import socket
import sys
import time

from qcar_jax.rig.backends import (
    CMD_BYE,
    CMD_HELLO,
    STATUS_HOLDING,
    STATUS_OVERRUN,
    pack_sample,
    unpack_command,
)

__all__ = ["serve"]


def serve(
    plant,
    port: int = 0,
    fs: float = 1000.0,
    pacing: str = "realtime",
    *,
    cmd_timeout_s: float = 0.02,
    host_timeout_s: float = 0.1,
    safety_ramp_s: float = 0.25,
    idle_timeout_s: float = 5.0,
    max_duration_s: float = 3600.0,
    drop_samples: float = 0.0,
    drop_commands: float = 0.0,
    stall_at: int | None = None,
    stall_s: float = 0.0,
    seed: int = 0,
    announce=None,
) -> dict:
    """Serve one host session; returns the target's counters.

    ``announce(port)`` is called once the socket is bound (the CLI prints the port).
    """
    if pacing not in ("realtime", "fast"):
        raise ValueError(f"pacing must be 'realtime' or 'fast', got {pacing!r}")
    for name, p in (("drop_samples", drop_samples), ("drop_commands", drop_commands)):
        if not 0.0 <= p < 1.0:
            raise ValueError(f"{name} must be a probability in [0, 1), got {p!r}")
    rng = random.Random(seed)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", int(port)))
    bound = sock.getsockname()[1]
    if announce is not None:
        announce(bound)
    stats = {
        "port": bound,
        "samples": 0,
        "samples_dropped": 0,
        "commands": 0,
        "commands_dropped": 0,
        "commands_late": 0,
        "overruns": 0,
        "safety_ramps": 0,
        "stalled_s": 0.0,
        "end": None,
    }
    dt = 1.0 / fs
    velocity = getattr(plant, "input", "velocity") == "velocity"
    t_start = time.monotonic()
    try:
        # wait for a host
        sock.settimeout(0.1)
        client = None
        while client is None:
            if time.monotonic() - t_start > idle_timeout_s:
                stats["end"] = "no host"
                return stats
            try:
                data, addr = sock.recvfrom(64)
            except TimeoutError:
                continue
            msg = unpack_command(data)
            if msg is not None and msg[2] & CMD_HELLO:
                client = addr
        sock.setblocking(False)
        plant.reset()
        cmd = prev_cmd = 0.0
        applied = -1
        newest = -1
        t_host = time.monotonic()
        holding = False
        hold_from = 0.0
        hold_k = 0
        n_safety = max(1, int(round(safety_ramp_s * fs)))
        t0 = time.perf_counter()
        k = 0
        bye = False

        def drain(wait_s: float, want: int):
            """Read commands; wait up to ``wait_s`` for one with seq >= ``want``."""
            nonlocal cmd, applied, newest, t_host, bye, holding
            deadline = time.perf_counter() + wait_s
            while True:
                got_wanted = newest >= want
                remaining = deadline - time.perf_counter()
                if got_wanted or remaining <= 0:
                    r, _, _ = select.select([sock], [], [], 0)
                else:
                    r, _, _ = select.select([sock], [], [], remaining)
                if not r:
                    return
                try:
                    data, addr = sock.recvfrom(64)
                except BlockingIOError:
                    return
                if addr != client:
                    continue
                msg = unpack_command(data)
                if msg is None:
                    continue
                seq, x, flags = msg
                if flags & CMD_BYE:
                    bye = True
                    return
                if flags & CMD_HELLO:
                    continue
                if drop_commands and rng.random() < drop_commands:
                    stats["commands_dropped"] += 1
                    continue
                stats["commands"] += 1
                t_host = time.monotonic()
                if seq > newest:
                    newest = seq
                    cmd = x
                    holding = False

        while not bye:
            now = time.monotonic()
            if now - t_start > max_duration_s:
                stats["end"] = "max duration"
                break
            if stall_at is not None and k == stall_at and stall_s > 0:
                time.sleep(stall_s)
                stats["stalled_s"] += stall_s
                t0 += stall_s  # the clock resumes after the stall (its ticks are gone)
            status = 0
            if pacing == "realtime":
                target = t0 + k * dt
                lag = time.perf_counter() - target
                if lag < 0:
                    if -lag > 3e-4:
                        time.sleep(-lag - 2e-4)
                    while time.perf_counter() < target:
                        pass
                elif lag > dt:
                    status |= STATUS_OVERRUN
                    stats["overruns"] += 1
                drain(0.0, k - 1)
            else:
                drain(cmd_timeout_s if k > 0 else 0.0, k - 1)
            if bye:
                break
            if k > 0 and newest < k - 1:
                stats["commands_late"] += 1
            # safety: silent host -> ramp the held command to zero
            silent = time.monotonic() - t_host
            if silent > host_timeout_s:
                if not holding:
                    holding = True
                    hold_from = cmd
                    hold_k = 0
                    stats["safety_ramps"] += 1
                hold_k += 1
                cmd = hold_from * max(0.0, 1.0 - hold_k / n_safety)
                status |= STATUS_HOLDING
                if silent > idle_timeout_s:
                    stats["end"] = "host silent"
                    break
            applied = newest
            if velocity:
                u = (cmd - prev_cmd) * fs
                prev_cmd = cmd
            else:
                u = cmd
            ys, yu = plant.step(u)
            stats["samples"] += 1
            if drop_samples and rng.random() < drop_samples:
                stats["samples_dropped"] += 1
            else:
                try:
                    sock.sendto(pack_sample(k, ys, yu, applied, status), client)
                except OSError:
                    pass
            k += 1
        if bye and stats["end"] is None:
            stats["end"] = "bye"
        return stats
    finally:
        sock.close()


def main_print(stats: dict) -> None:
    print(json.dumps({"rig-sim-server": stats}), flush=True)
    sys.stdout.flush()
