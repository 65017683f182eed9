"""The four notebooks in fast mode against issue 8's budget: all of them within 180 s of wall time.

    python -m benchmarks.notebooks      # about 1–3 min on 2 cores

Executes each notebook as ``tests/test_notebooks.py`` does, through the same code
(``notebooks/_run.py``: a fresh kernel of this interpreter, ``QCAR_FAST=1``, ``MPLBACKEND=Agg``,
a temporary ``TMPDIR``, every figure drawn at the end), without the test's checks. Records per
notebook the wall seconds (kernel start to shutdown), the CPU seconds (the kernel's own plus its
finished subprocesses') and the figures drawn; the total wall time against :data:`BUDGET_S`; the
machine, package versions, the load average before and after, and ``XLA_FLAGS`` (the test suite
runs XLA at -O0 with the classic emitters, tests/conftest.py; this benchmark runs with the flags
of its own environment, XLA's defaults unless set). Merged under ``"notebooks"`` into
``benchmarks/results.json`` (atomically, every other key kept); ``python -m
benchmarks.readme_table`` puts its line into README. Prints a table and "met" / "not met".
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import pathlib
import sys
import tempfile
import time

KEY = "notebooks"
BUDGET_S = 180.0  # issue 8: the four notebooks in fast mode within 3 minutes
NB_DIR = pathlib.Path(__file__).resolve().parents[1] / "notebooks"


def notebook_runner():
    """``notebooks/_run.py``, the execution code the notebook test uses (loaded by path)."""
    spec = importlib.util.spec_from_file_location("qcar_notebooks_run", NB_DIR / "_run.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def summarize(per_notebook: dict[str, dict], budget_s: float = BUDGET_S) -> dict:
    """Totals of ``{name: {"wall_s", "cpu_s", "figures"}}`` and whether the wall total is within budget."""
    wall = sum(r["wall_s"] for r in per_notebook.values())
    cpu = sum(r["cpu_s"] for r in per_notebook.values())
    return {"total_wall_s": wall, "total_cpu_s": cpu, "budget_s": budget_s, "met": wall <= budget_s}


def measure(names: list[str]) -> dict[str, dict]:
    """Execute each notebook once in fast mode, in order: ``{name: {"wall_s", "cpu_s", "figures"}}``."""
    run = notebook_runner()
    out = {}
    with tempfile.TemporaryDirectory(prefix="qcar-bench-nb-") as tmp:
        specs = run.kernel_specs(pathlib.Path(tmp) / "kernels")
        for name in names:
            work = pathlib.Path(tmp) / name
            work.mkdir()
            r = run.execute(name, work, specs)
            out[name] = {"wall_s": r.wall_s, "cpu_s": r.cpu_s, "figures": r.figures}
            print(f"  {name:<30s} {r.wall_s:6.1f} s wall {r.cpu_s:6.1f} s CPU {r.figures:3d} figures", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.notebooks", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results.json"),
                    help=f"results file (key {KEY!r} is merged in)")
    args = ap.parse_args(argv)

    from benchmarks.run import machine_info
    from benchmarks.scaling import merge_results

    names = notebook_runner().names()
    machine = machine_info()
    load0 = [round(v, 2) for v in os.getloadavg()]
    print(f"notebooks in fast mode on {machine['cpu']} ({machine['cpu_count']} cores), load {load0}", flush=True)
    from nbclient.exceptions import CellExecutionError, CellTimeoutError, DeadKernelError

    try:
        per = measure(names)
    except (CellExecutionError, CellTimeoutError, DeadKernelError) as exc:  # a notebook failed: say so, write nothing
        first = str(exc).strip().splitlines()
        print(f"error: a notebook failed in fast mode: {type(exc).__name__}: {first[-1] if first else ''}",
              file=sys.stderr)
        return 1
    res = {"created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": machine,
           "xla_flags": os.environ.get("XLA_FLAGS", ""), "notebooks": per, **summarize(per),
           "load_avg": {"start": load0, "end": [round(v, 2) for v in os.getloadavg()]}}
    merge_results(args.out, KEY, res)
    print(f"  {'total':<30s} {res['total_wall_s']:6.1f} s wall {res['total_cpu_s']:6.1f} s CPU")
    print(f"budget (issue 8): {res['budget_s']:.0f} s wall for all four — "
          f"{'met' if res['met'] else 'not met'}; load {res['load_avg']}; wrote {args.out} ({KEY})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
