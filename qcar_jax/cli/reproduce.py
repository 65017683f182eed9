"""``qcar reproduce [--out DIR] [--quick]``: rerun the thesis simulation study, ID + FxLMS
control (:mod:`qcar_jax.studies.reproduce`); writes results.json, report.md, figures."""

from __future__ import annotations

import argparse
import dataclasses
import os
import time


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out",
        default=os.path.join("runs", "reproduce"),
        metavar="DIR",
        help="output folder (default runs/reproduce)",
    )
    p.add_argument(
        "--quick", action="store_true", help="shortened study for CI (< 60 s on 2 cores)"
    )
    p.add_argument(
        "--seed", type=int, default=0, help="random seed of the excitation and desired signals"
    )
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def _out_folder(out) -> str:
    """``--out``, made if missing (a file there is bad input)."""
    out = os.fspath(out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out must be a folder, but {out!r} is a file")
    os.makedirs(out, exist_ok=True)
    return out


def run(args) -> int:
    from qcar_jax.common.io import write_json_atomic
    from qcar_jax.studies import reproduce

    out = _out_folder(args.out)
    cfg = reproduce.StudyConfig.quick() if args.quick else reproduce.StudyConfig()
    cfg = dataclasses.replace(cfg, seed=int(args.seed), figures=not args.no_figures)
    t0 = time.perf_counter()
    import jax

    with jax.enable_x64(True):  # the study computes in float64
        results, arrays = reproduce.run_study(cfg, progress=lambda m: print(m, flush=True))
        names = reproduce.write_outputs(out, results, arrays, args.quick, cfg.figures)
    results["runtime_s"]["with_outputs_s"] = round(time.perf_counter() - t0, 2)
    write_json_atomic(os.path.join(out, "results.json"), results)
    print(
        f"wrote {os.path.join(out, 'results.json')}, report.md and {len(names)} figures "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    return 0
