"""The ``qcar`` command line.

Each subcommand lives beside the feature it drives: a module exposing
``add_arguments(parser)`` and ``run(args) -> int``. Modules are imported only when their
subcommand runs, so e.g. ``qcar rig`` never imports JAX. Exit status 2 means bad input.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "plant": ("qcar_jax.plant_cli", "print the quarter-car model, its resonances, and a Bode plot"),
}


class UsageError(Exception):
    """Bad input from the user: printed as one message, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    from qcar_jax import __version__

    parser = argparse.ArgumentParser(prog="qcar", description="Quarter-car rig: LMS identification and FxLMS control in JAX.")
    parser.add_argument("--version", action="version", version=f"qcar-jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module)
        importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    try:
        return int(importlib.import_module(args._module).run(args) or 0)
    except (UsageError, ValueError, FileNotFoundError) as exc:
        print(f"qcar {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"qcar {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
