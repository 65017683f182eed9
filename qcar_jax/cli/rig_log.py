"""``qcar rig-log summarize LOG [--plot FILE] [--json]``: what a rig log says.

``LOG`` is a ``rig.log`` file or the run directory holding it. Prints RMS errors, dB
reductions, deadline misses, latency percentiles, faults; a truncated last chunk (a crash
mid-write) is reported, not fatal, and so is a corrupt chunk anywhere (skipped: every complete
chunk after it is still read). Exit status 0 (1 when the log is not complete, 2 when LOG is not
a rig log).
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    s = sub.add_parser("summarize", help="print the run's metrics, timing and faults", description="print the run's metrics, timing and faults")
    s.add_argument("log", metavar="LOG", help="rig.log or the run directory holding it")
    s.add_argument("--plot", metavar="FILE.png", help="plot desired vs actual and the error power")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args) -> int:
    import json
    import os

    from qcar_jax.rig.log import read_log
    from qcar_jax.rig.summary import format_multi_summary, format_summary, plot, summarize, summarize_multi

    if args.plot:
        folder = os.path.dirname(os.path.abspath(args.plot))
        if not os.path.isdir(folder):
            raise ValueError(f"--plot {args.plot}: no such directory {folder}")
        if os.path.isdir(args.plot):
            raise ValueError(f"--plot {args.plot}: is a directory; give a file name such as {os.path.join(args.plot, 'summary.png')}")
    log = read_log(args.log)
    multi = "commands" in log.header  # a multi-channel runner's log (qcar_jax.rig.runner_multi)
    if multi and args.plot:
        raise ValueError(f"--plot: not for a multi-channel log ({args.log}); the summary and --json are")
    s = summarize_multi(log) if multi else summarize(log)
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        print(f"log: {args.log} ({s['rows']} samples in {s['chunks']} chunks, {'complete' if s['complete'] else 'INCOMPLETE'})")
        print(format_multi_summary(s) if multi else format_summary(s))
    if args.plot:
        plot(log, args.plot)
        print(f"plot written to {args.plot}")
    return 0 if log.complete else 1
