"""The ``qcar`` command line.

Each subcommand is a module of this package (``qcar_jax.cli.<command>``) exposing
``add_arguments(parser)`` and ``run(args) -> int``: it parses, calls its library (the work
itself lives in the layer below: ``studies/``, ``sweep/``, ``tune/``, ``rig/``) and prints. Only
a command's ``run`` sets JAX's process-wide flags (``jax_enable_x64``). Modules are imported
only when their subcommand runs, so e.g. ``qcar rig`` never imports JAX. Exit status 2 means
bad input.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "plant": ("qcar_jax.cli.plant", "print the quarter-car model, its resonances, and a Bode plot"),
    "calibrate-rig": ("qcar_jax.cli.calibrate_rig", "rig-like plant vs the thesis' rig (Tables 3-5) and robust selection; write report.md, results.json"),
    "tune": ("qcar_jax.cli.tune", "tune a sweep's step sizes etc. by gradient descent (optax Adam, multi-start); write best.yaml"),
    "reproduce": ("qcar_jax.cli.reproduce", "rerun the thesis simulation study (ID + FxLMS control); write results.json, report.md, figures"),
    "sweep": ("qcar_jax.cli.sweep", "run a YAML-defined vectorised sweep; write results.csv, summary.json, best.yaml, plots"),
    "rig": ("qcar_jax.cli.rig", "drive the rig at 1 kHz from best.yaml: identify, hold, control, safety, log"),
    "rig-sim-server": ("qcar_jax.cli.rig_sim_server", "play the simulated rig over UDP on 127.0.0.1 (for qcar rig --backend udp)"),
    "rig-log": ("qcar_jax.cli.rig_log", "summarize a rig log: RMS errors, dB reductions, timing, faults; plot"),
    "compare": ("qcar_jax.cli.compare", "FxLMS vs the industry batch method (TWR/RPC FRF-inverse iteration): error vs rig time"),
    "fit-plant": ("qcar_jax.cli.fit_plant", "fit m_s, m_u, k_s, k_u, c_s to recorded input/acceleration data"),
    "fit-rig": ("qcar_jax.cli.fit_rig", "fit a digital twin of the rig (quarter car + rig effects) to qcar rig logs; write twin.yaml, fit.md"),
    "study": ("qcar_jax.cli.study", "the acceptance studies (twin-study, four-post, four-post-control, rig-full-car-timing): write their results files"),
}


class UsageError(Exception):
    """Bad input from the user: printed as one message, exit status 2."""


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``qcar`` parser. Only ``command``'s module is imported (for its arguments), so
    one subcommand never pays for — or breaks on — another's imports."""
    from qcar_jax import __version__

    parser = argparse.ArgumentParser(prog="qcar", description="Quarter-car rig: LMS identification and FxLMS control in JAX.")
    parser.add_argument("--version", action="version", version=f"qcar-jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module)
        if name == command:
            importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in COMMANDS else None)
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    try:
        return int(importlib.import_module(args._module).run(args) or 0)
    except (UsageError, ValueError, FileNotFoundError) as exc:
        print(f"qcar {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:  # a path the user named cannot be written or read (permissions, a full disk)
        print(f"qcar {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"qcar {args.command}: interrupted", file=sys.stderr)
        return 130


def _one_line(exc: BaseException, limit: int = 2000) -> str:
    """An error message on one line, at most ``limit`` characters."""
    text = " ".join(str(exc).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."

