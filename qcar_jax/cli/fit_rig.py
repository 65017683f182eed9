"""``qcar fit-rig``: a digital twin of the rig from ``qcar rig`` logs (:mod:`qcar_jax.studies.fit_rig`);
writes ``twin.yaml`` (the sweep's ``plant:`` schema with ``effects``, uncertainties, residual) and,
beside it, ``fit.md`` and ``fit.png``."""

from __future__ import annotations

import argparse
import math
import os
import sys

from qcar_jax.studies.fit import FIX_NAMES, THESIS_CORNER_MASS_KG


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", metavar="LOG_DIR", help="qcar rig run folders (or their rig.log); their identification stretch is fitted")
    p.add_argument("--out", required=True, metavar="TWIN.yaml", help="the twin to write (fit.md and fit.png go beside it)")
    p.add_argument("--effects", default="rig_like", metavar="PRESET|FILE.yaml",
                   help="the structure: which effects the rig has, filter orders, model constants and prior values "
                        "(a preset, or a YAML file with a plant.effects-style mapping; default rig_like)")
    p.add_argument("--fix", metavar="NAME=VALUE", default=f"total_mass={THESIS_CORNER_MASS_KG:.4f}",
                   help=f"the scale the data cannot determine, SI: one of {', '.join(FIX_NAMES)} (default: the thesis' 630 lb corner)")
    p.add_argument("--max-delay", type=int, default=4, metavar="SAMPLES", help="candidate transport delays 0..N beyond the protocol's one sample (default 4)")
    p.add_argument("--starts", type=int, default=2, help="starts per candidate delay (default 2)")
    p.add_argument("--adam-steps", type=int, default=10, help="Adam steps of the multi-start exploration (default 10)")
    p.add_argument("--lm-iterations", type=int, default=30, help="Levenberg-Marquardt iterations of the refinement at most (default 30)")
    p.add_argument("--segment-s", type=float, default=4.0, help="scored window length [s] (default 4)")
    p.add_argument("--warmup-s", type=float, default=1.0, help="unscored lead-in of each window, simulated from rest [s] (default 1)")
    p.add_argument("--max-rel-std", type=float, default=0.03, help="fix a parameter whose relative std exceeds this (default 0.03)")
    p.add_argument("--seed", type=int, default=0, help="seed of the extra starts (default 0)")
    p.add_argument("--quiet", action="store_true", help="print only the result")


def _effects_arg(text: str):
    """``--effects``: a preset name, or a YAML file whose mapping (or its ``effects`` /
    ``plant.effects``) is a plant.effects mapping."""
    from qcar_jax.common.effects_numpy import PRESETS, resolve_effects
    from qcar_jax.common.io import load_yaml_bounded, read_text_bounded

    if text in PRESETS or text == "rig-like":
        return text.replace("-", "_")
    if not os.path.isfile(text):
        raise ValueError(f"--effects: {text!r} is neither a preset ({', '.join(PRESETS)}) nor a file")
    raw = load_yaml_bounded(read_text_bounded(text, what="effects file"), f"--effects {text}")
    if isinstance(raw, dict) and "plant" in raw and isinstance(raw["plant"], dict):
        raw = raw["plant"].get("effects", raw["plant"])
    elif isinstance(raw, dict) and "effects" in raw:
        raw = raw["effects"]
    if not isinstance(raw, dict):
        raise ValueError(f"--effects {text}: must hold a mapping of effect fields (as plant.effects)")
    try:
        return resolve_effects({("preset" if k == "preset" else k): (v.replace("-", "_") if k == "preset" and isinstance(v, str) else v)
                                for k, v in raw.items()})
    except ValueError as exc:
        raise ValueError(f"--effects {text}: {exc}") from None


def _check(flag: str, value, low, integer: bool = False):
    if integer and (isinstance(value, bool) or not isinstance(value, int)):
        raise ValueError(f"{flag}: must be an integer, got {value!r}")
    if not (math.isfinite(value) and value >= low):
        raise ValueError(f"{flag}: must be {'an integer' if integer else 'a finite number'} >= {low:g}, got {value!r}")


def run(args) -> int:
    from qcar_jax.cli.fit_plant import parse_fix

    fix = parse_fix(args.fix)
    for flag, v, low, integer in (("--max-delay", args.max_delay, 0, True), ("--starts", args.starts, 1, True),
                                  ("--adam-steps", args.adam_steps, 0, True), ("--lm-iterations", args.lm_iterations, 1, True),
                                  ("--segment-s", args.segment_s, 0.05, False), ("--warmup-s", args.warmup_s, 0.0, False),
                                  ("--max-rel-std", args.max_rel_std, 1e-6, False)):
        _check(flag, v, low, integer)
    if args.max_delay > 64:
        raise ValueError(f"--max-delay: at most 64 samples, got {args.max_delay}")
    out = args.out
    if not out.endswith((".yaml", ".yml")):
        raise ValueError(f"--out {out}: the twin is a YAML file (name it *.yaml)")
    folder = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(folder):
        raise ValueError(f"--out {out}: the folder {folder} does not exist")
    if os.path.isdir(out):
        raise ValueError(f"--out {out}: is a directory")
    effects = _effects_arg(args.effects)

    import jax

    jax.config.update("jax_enable_x64", True)  # a parameter fit wants float64; set before any array

    from qcar_jax.studies import fit_rig

    recs = fit_rig.load_logs(args.logs)
    say = None if args.quiet else (lambda msg: print(f"  {msg}", flush=True))
    res = fit_rig.fit_rig(recs, effects=effects, fix=fix, max_delay=args.max_delay, starts=args.starts,
                          adam_steps=args.adam_steps, lm_iterations=args.lm_iterations, segment_s=args.segment_s,
                          warmup_s=args.warmup_s, max_rel_std=args.max_rel_std, seed=args.seed, progress=say)
    md, png = fit_rig.write_twin(res, out)
    print(f"qcar fit-rig: {res.info['n_samples']} samples in {res.seconds:.1f} s; residual "
          f"{res.residual['sprung']['pct']:.2f} % sprung, {res.residual['unsprung']['pct']:.2f} % unsprung; "
          f"delay {res.parameters['delay_samples']['value']} samples")
    print(f"  fitted: {', '.join(k for k in res.identifiable)}")
    print(f"  fixed:  {', '.join(res.fixed)}")
    print(f"wrote {out}, {md}, {png}")
    sys.stdout.flush()
    return 0
