"""``qcar study NAME [ARGS ...]``: the measurement scripts behind the issue acceptance numbers
(each writes its results file), run in float64:

* ``twin-study`` — :mod:`qcar_jax.studies.twin_study` (the digital twin over random rigs, #20);
* ``four-post`` — :mod:`qcar_jax.studies.four_post` (full-car identification and TWR, #19);
* ``four-post-control`` — :mod:`qcar_jax.studies.four_post_control` (full-car FxLMS, #19);
* ``rig-full-car-timing`` — :mod:`qcar_jax.studies.rig_full_car_timing` (the numpy rig runner's
  compute time per sample on the full car, #19).

``qcar study NAME --help`` lists a study's own options. This command's ``run`` sets
``jax_enable_x64`` (the process-wide flag is a command's to set, never a library's).
"""

from __future__ import annotations

import argparse
import importlib

STUDIES = {
    "twin-study": "qcar_jax.studies.twin_study",
    "four-post": "qcar_jax.studies.four_post",
    "four-post-control": "qcar_jax.studies.four_post_control",
    "rig-full-car-timing": "qcar_jax.studies.rig_full_car_timing",
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", choices=sorted(STUDIES), help="which study")
    p.add_argument("args", nargs=argparse.REMAINDER, help="the study's options (qcar study NAME --help)")


def run(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    module = importlib.import_module(STUDIES[args.study])
    return int(module.main(list(args.args), prog=f"qcar study {args.study}") or 0)
