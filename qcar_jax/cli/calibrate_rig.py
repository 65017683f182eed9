"""``qcar calibrate-rig``: the rig-like plant against the thesis' rig (Tables 3-5) and the
robust selection study (:mod:`qcar_jax.studies.calibrate`); writes report.md, results.json."""

from __future__ import annotations

import argparse
import os

from qcar_jax.studies import calibrate


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out",
        default="calibration",
        metavar="DIR",
        help="output folder for report.md and results.json (default: calibration)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="short signals and a one-point grid (a smoke run, seconds to a minute)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of all signals (default 0)")
    p.add_argument(
        "--no-robust", action="store_true", help="skip the robust-selection study (criterion 3)"
    )


def run(args) -> int:
    from qcar_jax.common.io import strict_json, write_json_atomic, write_text_atomic

    if not 0 <= args.seed < 2**32:
        raise ValueError(f"--seed: must be an integer in [0, 2**32), got {str(args.seed)[:40]}")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise ValueError(f"--out {args.out}: exists and is not a directory")
    cfg = calibrate.QUICK if args.quick else calibrate.FULL
    os.makedirs(args.out, exist_ok=True)
    import jax

    jax.config.update("jax_enable_x64", True)  # the calibration computes in float64; before any array
    res = calibrate.calibrate(cfg, seed=args.seed, robust_study=not args.no_robust)
    text = calibrate.report_markdown(res)
    write_json_atomic(os.path.join(args.out, "results.json"), strict_json(res))
    write_text_atomic(os.path.join(args.out, "report.md"), text)
    print(text)
    print(
        f"wrote {os.path.join(args.out, 'report.md')} and results.json ({res['runtime_s']:.0f} s)"
    )
    return 0
