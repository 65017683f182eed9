"""``qcar tune FILE.yaml [--out DIR]``: tune a sweep's step sizes etc. by gradient descent
(:mod:`qcar_jax.tune.command`); writes best.yaml, best_models.npz, tune_metric.png,
comparison.md, tune.json."""

from __future__ import annotations

import argparse
import os

from qcar_jax.spec.schema import SpecError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE.yaml",
                   help="a sweep file with an optional tune: section, or {sweep: SWEEP.yaml, tune: {...}} (docs/tuning.md)")
    p.add_argument("--out", metavar="DIR", help="output folder (default: <output.dir of the sweep>-tune, else runs/<name>-tune)")
    p.add_argument("--start", metavar="BEST.yaml", help="start from a sweep's best.yaml (overrides tune.start)")
    p.add_argument("--iterations", type=int, help="override tune.iterations")
    p.add_argument("--starts", type=int, help="override tune.starts")
    p.add_argument("--max-memory", default="2GB", metavar="SIZE",
                   help="refuse a tune whose gradient needs more memory (estimate), e.g. 500MB (default 2GB)")
    p.add_argument("--quiet", action="store_true", help="no per-iteration progress")


def run(args) -> int:
    from qcar_jax.sweep.config import parse_memory
    from qcar_jax.tune import command

    budget = parse_memory(args.max_memory)
    sweep, settings = command.load_tune_file(args.file, args.start)
    settings = settings.overridden(iterations=args.iterations, starts=args.starts)
    out_dir = args.out or command.default_out_dir(sweep)
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise SpecError("--out", f"{out_dir} exists and is not a directory")
    if sweep.config["precision"] == "float64":
        import jax

        jax.config.update("jax_enable_x64", True)  # the sweep asks for float64; before any array
    say = None if args.quiet else (lambda line: print(line, flush=True))
    result = command.tune_sweep(sweep, settings, max_memory=budget, where=args.file, say=say)
    command.write_outputs(out_dir, result)
    if not args.quiet:
        print(result.comparison_markdown())
        print(f"Wrote {', '.join(command.OUTPUT_FILES)} to {out_dir}")
    return 0
