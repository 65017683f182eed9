"""``qcar rig-sim-server``: play the simulated rig over UDP on 127.0.0.1 (see :mod:`qcar_jax.rig.server`).

Prints ``listening on 127.0.0.1:PORT`` once bound and, at the end, one JSON line with the
target's counters. Serves one host session, then exits (bye, host silent, or max duration).
It is also the reference of the checks a lab target must make (docs/rig.md): one session per
hello nonce, datagrams only from that host and session, the optional shared key (HMAC-SHA256),
its own stroke and velocity limits.
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", type=int, default=15000, help="UDP port on 127.0.0.1 (default 15000; 0 = any free port)")
    p.add_argument("--key-file", metavar="FILE", help="shared key: authenticate every datagram with HMAC-SHA256 (the host needs the same --key-file)")
    p.add_argument("--stroke-mm", type=float, default=76.2, help="the target's own stroke limit ± [mm] (default 76.2)")
    p.add_argument("--velocity-limit", type=float, default=1.0, metavar="M_S", help="the target's own velocity limit [m/s] (default 1.0)")
    p.add_argument("--fs", type=float, default=1000.0, help="sample rate [Hz] (default 1000)")
    p.add_argument("--fast", action="store_true", help="lock-step with the host instead of a real-time clock")
    p.add_argument("--plant", default="linear", help="plant: linear (default), ideal, rig_like")
    p.add_argument("--noise-g", type=float, default=0.0, help="rms sensor noise [G] (default 0)")
    p.add_argument("--seed", type=int, default=2, help="seed of the plant noise and the injected losses (default 2)")
    p.add_argument("--cmd-timeout", type=float, default=0.02, metavar="S", help="--fast: wait this long for each command (default 0.02)")
    p.add_argument("--host-timeout", type=float, default=0.1, metavar="S", help="ramp the command to zero after this much host silence (default 0.1)")
    p.add_argument("--idle-timeout", type=float, default=5.0, metavar="S", help="exit after this much host silence (default 5)")
    p.add_argument("--max-duration", type=float, default=3600.0, metavar="S", help="exit after this long in any case (default 3600)")
    g = p.add_argument_group("fault injection (tests)")
    g.add_argument("--drop-samples", type=float, default=0.0, metavar="P", help="probability of dropping each sample datagram")
    g.add_argument("--drop-commands", type=float, default=0.0, metavar="P", help="probability of ignoring each command datagram")
    g.add_argument("--stall-at", type=int, metavar="N", help="stop answering at sample N ...")
    g.add_argument("--stall-s", type=float, default=0.0, metavar="S", help="... for S seconds")


def run(args) -> int:
    from qcar_jax.cli.rig import check_range, make_plant
    from qcar_jax.rig.server import main_print, serve
    from qcar_jax.rig.wire import load_key

    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port: must be an integer in [0, 65535], got {args.port}")
    check_range("--fs", args.fs, 1.0, 20000.0)
    check_range("--noise-g", args.noise_g, 0.0, 10.0)
    check_range("--stroke-mm", args.stroke_mm, 0.0, 250.0, low_open=True)
    check_range("--velocity-limit", args.velocity_limit, 0.0, 5.0, low_open=True)
    for flag, v, hi in (("--cmd-timeout", args.cmd_timeout, 10.0), ("--host-timeout", args.host_timeout, 10.0), ("--idle-timeout", args.idle_timeout, 3600.0), ("--max-duration", args.max_duration, 86400.0)):
        check_range(flag, v, 0.0, hi, low_open=True)
    check_range("--stall-s", args.stall_s, 0.0, 60.0)
    for flag, v in (("--drop-samples", args.drop_samples), ("--drop-commands", args.drop_commands)):
        check_range(flag, v, 0.0, 0.99)
    if args.stall_at is not None and args.stall_at < 0:
        raise ValueError(f"--stall-at: must be an integer >= 0, got {args.stall_at}")
    key = load_key(args.key_file) if args.key_file else None
    plant = make_plant(args.plant, args.fs, args.noise_g, args.seed)
    stats = serve(
        plant,
        port=args.port,
        fs=args.fs,
        pacing="fast" if args.fast else "realtime",
        key=key,
        stroke_m=args.stroke_mm * 1e-3,
        velocity_limit_m_s=args.velocity_limit,
        cmd_timeout_s=args.cmd_timeout,
        host_timeout_s=args.host_timeout,
        idle_timeout_s=args.idle_timeout,
        max_duration_s=args.max_duration,
        drop_samples=args.drop_samples,
        drop_commands=args.drop_commands,
        stall_at=args.stall_at,
        stall_s=args.stall_s,
        seed=args.seed,
        announce=lambda port: print(f"listening on 127.0.0.1:{port}", flush=True),
    )
    main_print(stats)
    return 0
