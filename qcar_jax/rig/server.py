"""``qcar rig-sim-server``: a simulated rig target behind the UDP protocol, on 127.0.0.1 only —
and the reference implementation of what a lab target must check (docs/rig.md, "Threat model").

It plays the real-time box of the lab: it owns the sample clock, and on each tick k it

1. takes the newest command received so far (from the host's answer to sample k−1, ideally),
2. limits it to its **own** stroke (±``stroke_m``) and velocity (``velocity_limit_m_s``) —
   whatever the host sends —, steps the plant with it and samples the two accelerations,
3. sends ``(k, sprung, unsprung, applied_cmd_seq, status)`` to the host.

Sessions (:mod:`qcar_jax.rig.wire`): the first valid ``hello`` starts a session with a fresh
random session nonce; from then on only datagrams from that host's address that carry the
session nonce (and, with a shared ``key``, a valid HMAC-SHA256) count. A second hello while
the session runs is refused (``busy``) and changes nothing; a hello whose key does not match
is refused with the reason. Non-finite commands are rejected.

``pacing="realtime"`` ticks on the wall clock at fs; ``pacing="fast"`` runs lock-step (each
tick waits up to ``cmd_timeout_s`` for the answer to the previous sample), so a whole run takes
only as long as the computation. Like a real target it protects the hardware on its own: when
the host is silent for ``host_timeout_s`` it ramps its held command to zero over
``safety_ramp_s``; a ``bye`` from the host ends the session the same way (ramp to zero, then
stop); after ``idle_timeout_s`` of silence or ``max_duration_s`` it stops.

Test hooks: ``drop_samples`` / ``drop_commands`` (probabilities of losing a datagram in each
direction, seeded) and ``stall_at`` / ``stall_s`` (stop answering at a sample for a while).
"""

from __future__ import annotations

import json
import math
import random
import select
import socket
import sys
import time

from qcar_jax.rig import wire

__all__ = ["serve"]


def serve(
    plant,
    port: int = 0,
    fs: float = 1000.0,
    pacing: str = "realtime",
    *,
    key: bytes | None = None,
    stroke_m: float = 0.0762,
    velocity_limit_m_s: float = 1.0,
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

    ``announce(port)`` is called once the socket is bound (the CLI prints the port). A port
    that cannot be bound raises ``ValueError`` naming it.
    """
    if pacing not in ("realtime", "fast"):
        raise ValueError(f"pacing must be 'realtime' or 'fast', got {pacing!r}")
    for name, p in (("drop_samples", drop_samples), ("drop_commands", drop_commands)):
        if not 0.0 <= p < 1.0:
            raise ValueError(f"{name} must be a probability in [0, 1), got {p!r}")
    for name, v in (("stroke_m", stroke_m), ("velocity_limit_m_s", velocity_limit_m_s), ("safety_ramp_s", safety_ramp_s)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    rng = random.Random(seed)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(("127.0.0.1", int(port)))
    except OSError as exc:
        sock.close()
        raise ValueError(f"--port {port}: cannot listen on udp://127.0.0.1:{port}: {exc.strerror or exc}") from None
    bound = sock.getsockname()[1]
    if announce is not None:
        announce(bound)
    stats = {
        "port": bound,
        "authenticated": key is not None,
        "samples": 0,
        "samples_dropped": 0,
        "commands": 0,
        "commands_dropped": 0,
        "commands_late": 0,
        "commands_limited": 0,
        "datagrams_rejected": 0,
        "hellos_refused": 0,
        "overruns": 0,
        "safety_ramps": 0,
        "stalled_s": 0.0,
        "end": None,
    }
    dt = 1.0 / fs
    dx_max = velocity_limit_m_s * dt
    velocity = getattr(plant, "input", "velocity") == "velocity"
    t_start = time.monotonic()
    try:
        # wait for a host: the first valid hello starts the session
        sock.settimeout(0.1)
        client = host_nonce = None
        while client is None:
            if time.monotonic() - t_start > idle_timeout_s:
                stats["end"] = "no host"
                return stats
            try:
                data, addr = sock.recvfrom(wire.MAX_DATAGRAM)
            except TimeoutError:
                continue
            hello = wire.unpack_hello(data, key)
            if hello is None:
                stats["datagrams_rejected"] += 1
                continue
            nonce, refusal = hello
            if refusal is not None:
                stats["hellos_refused"] += 1
                _send(sock, wire.pack_refuse(nonce, refusal), addr)
                continue
            client, host_nonce = addr, nonce
        session = wire.Session(wire.new_nonce(), key)
        welcome = wire.pack_welcome(host_nonce, session.nonce, key)
        _send(sock, welcome, client)
        sock.setblocking(False)
        plant.reset()
        requested = applied_x = prev_x = 0.0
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

        def on_hello(data, addr):
            """A hello during the session: the same host again (our welcome was lost) gets it
            again; anyone else is refused and changes nothing."""
            nonce, refusal = data
            if addr == client and refusal is None and nonce == host_nonce:
                _send(sock, welcome, client)
                return
            stats["hellos_refused"] += 1
            _send(sock, wire.pack_refuse(nonce, refusal or wire.REFUSE_BUSY), addr)

        def drain(wait_s: float, want: int):
            """Read commands; wait up to ``wait_s`` for one with seq >= ``want``."""
            nonlocal requested, applied, newest, t_host, bye, holding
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
                    data, addr = sock.recvfrom(wire.MAX_DATAGRAM)
                except (BlockingIOError, ConnectionRefusedError):
                    return
                hello = wire.unpack_hello(data, key)
                if hello is not None:
                    on_hello(hello, addr)
                    continue
                msg = session.unpack_command(data) if addr == client else None
                if msg is None:  # another sender, another session, forged, damaged
                    stats["datagrams_rejected"] += 1
                    continue
                seq, x, flags = msg
                if flags & wire.CMD_BYE:
                    bye = True
                    return
                if not math.isfinite(x):
                    stats["datagrams_rejected"] += 1
                    continue
                if drop_commands and rng.random() < drop_commands:
                    stats["commands_dropped"] += 1
                    continue
                stats["commands"] += 1
                t_host = time.monotonic()
                if seq > newest:
                    newest = seq
                    requested = x
                    holding = False

        ending = False  # after bye: ramp to zero, then stop
        while True:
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
                    status |= wire.STATUS_OVERRUN
                    stats["overruns"] += 1
                if not ending:
                    drain(0.0, k - 1)
            elif not ending:
                drain(cmd_timeout_s if k > 0 else 0.0, k - 1)
            if bye and not ending:
                ending = True
                stats["end"] = "bye"
                holding, hold_from, hold_k = True, applied_x, 0
            if not ending and k > 0 and newest < k - 1:
                stats["commands_late"] += 1
            # safety: a silent host (or bye) -> ramp the held command to zero
            silent = time.monotonic() - t_host
            if ending or silent > host_timeout_s:
                if not holding:
                    holding = True
                    hold_from = applied_x
                    hold_k = 0
                    stats["safety_ramps"] += 1
                hold_k += 1
                requested = hold_from * max(0.0, 1.0 - hold_k / n_safety)
                status |= wire.STATUS_HOLDING
                if ending and applied_x == 0.0 and requested == 0.0:
                    break
                if not ending and silent > idle_timeout_s:
                    stats["end"] = "host silent"
                    break
            # the target's own limits, whatever the host asked for
            x = min(stroke_m, max(-stroke_m, requested))
            x = min(applied_x + dx_max, max(applied_x - dx_max, x))
            if x != requested:
                status |= wire.STATUS_LIMITED
                stats["commands_limited"] += 1
            applied_x = x
            applied = newest
            if velocity:
                u = (applied_x - prev_x) * fs
                prev_x = applied_x
            else:
                u = applied_x
            ys, yu = plant.step(u)
            stats["samples"] += 1
            if drop_samples and rng.random() < drop_samples:
                stats["samples_dropped"] += 1
            elif not ending:
                _send(sock, session.pack_sample(k, ys, yu, applied, status), client)
            k += 1
        stats["final_command_m"] = applied_x
        return stats
    finally:
        sock.close()


def _send(sock, data: bytes, addr) -> None:
    try:
        sock.sendto(data, addr)
    except OSError:
        pass


def main_print(stats: dict) -> None:
    print(json.dumps({"rig-sim-server": stats}), flush=True)
    sys.stdout.flush()
