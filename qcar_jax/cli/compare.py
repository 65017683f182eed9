"""``qcar compare FILE.yaml [--out DIR] [--quick]``: FxLMS against the industry batch method
(TWR/RPC FRF-inverse iteration), error vs rig time (:mod:`qcar_jax.studies.compare`); writes
compare.json, compare.md, compare.png."""

from __future__ import annotations

import argparse
import os


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE.yaml", help="comparison definition (see sweeps/compare_thesis.yaml)")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/compare-<name>)")
    p.add_argument("--quick", action="store_true", help="short signals and few iterations (smoke test; numbers not meaningful)")


def run(args) -> int:
    from qcar_jax.studies import compare

    cfg = compare.load(args.file)
    out = args.out or compare.default_out_dir(cfg, args.quick)
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out: {out} exists and is not a folder")
    result = compare.run_comparison(cfg, quick=args.quick)
    md = compare.write_outputs(out, result)
    print(md)
    print(f"written: {out}/compare.json, compare.md, compare.png")
    return 0
