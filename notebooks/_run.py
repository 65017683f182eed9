"""Execute a notebook in fast mode in a fresh kernel of this interpreter, and time it.

The one home of the notebook-execution code that ``tests/test_notebooks.py`` and
``python -m benchmarks.notebooks`` share (both load this file by path, like ``_build.py``):

* :func:`kernel_specs` writes a kernel spec to a folder pointing at ``sys.executable``, so no
  installed Jupyter kernel is needed or used;
* :func:`execute` runs ``notebooks/NAME.ipynb`` with nbclient in a fresh kernel with
  :data:`FAST_ENV` (``QCAR_FAST=1``, ``MPLBACKEND=Agg``, one BLAS thread) and ``TMPDIR`` set to a
  given folder, appends the caller's extra cells (the test's checks) and one cell that draws every
  figure and reports the kernel's CPU seconds (its own plus its finished subprocesses'), and returns
  a :class:`NotebookRun`: wall seconds (kernel start to shutdown), CPU seconds, figures drawn.
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import time
from typing import NamedTuple

HERE = pathlib.Path(__file__).resolve().parent

# the kernel's environment on top of the caller's (a shared 2-core machine: a threaded BLAS
# thrashes, numpy QR of the Wiener floors 10x slower)
FAST_ENV = {"QCAR_FAST": "1", "MPLBACKEND": "Agg", "OPENBLAS_NUM_THREADS": "1"}
DROP_ENV = ("JAX_ENABLE_X64",)  # the notebooks choose their precision themselves

# the last cell: draw every figure (a plot that fails to render fails the run), report CPU seconds
DRAW_AND_TIME = """
import json as _json, resource as _r
import matplotlib.pyplot as _plt
_n = _plt.get_fignums()
for _f in _n:
    _plt.figure(_f).canvas.draw()
_self, _kids = _r.getrusage(_r.RUSAGE_SELF), _r.getrusage(_r.RUSAGE_CHILDREN)
print(_json.dumps({"figures": len(_n), "cpu_s": _self.ru_utime + _self.ru_stime + _kids.ru_utime + _kids.ru_stime}))
"""


class NotebookRun(NamedTuple):
    """One fast-mode execution: ``wall_s`` (kernel start to shutdown), ``cpu_s`` (the kernel's
    user + system seconds, its finished subprocesses included), ``figures`` (drawn at the end),
    ``notebook`` (the executed nbformat node, outputs included)."""

    name: str
    wall_s: float
    cpu_s: float
    figures: int
    notebook: object


def names() -> list[str]:
    """The notebooks, in order (``NN_name`` without ``.ipynb``)."""
    return sorted(p.stem for p in HERE.glob("[0-9][0-9]_*.ipynb"))


def kernel_specs(folder: str | os.PathLike):
    """A kernel spec manager that knows exactly one kernel, ``python3`` = this interpreter
    (its spec written under ``folder``)."""
    from ipykernel.kernelspec import write_kernel_spec
    from jupyter_client.kernelspec import KernelSpecManager

    path = pathlib.Path(folder) / "python3"
    write_kernel_spec(str(path))  # argv: [sys.executable, -m, ipykernel_launcher, -f, {connection_file}]
    spec = json.loads((path / "kernel.json").read_text())
    if spec["argv"][0] != sys.executable:
        raise RuntimeError(f"kernel spec {path} runs {spec['argv'][0]}, not {sys.executable}")
    return KernelSpecManager(kernel_dirs=[str(folder)], ensure_native_kernel=False)


def kernel_env(tmpdir: str | os.PathLike) -> dict[str, str]:
    """This process's environment with :data:`FAST_ENV`, ``TMPDIR=tmpdir``, :data:`DROP_ENV` removed."""
    env = {k: v for k, v in os.environ.items() if k not in DROP_ENV}
    env.update(FAST_ENV, TMPDIR=str(tmpdir))
    return env


def execute(
    name: str,
    workdir: str | os.PathLike,
    specs,
    extra_cells: tuple[str, ...] = (),
    timeout_s: float = 150.0,
) -> NotebookRun:
    """Run ``notebooks/<name>.ipynb`` top to bottom in fast mode, then ``extra_cells``, then
    :data:`DRAW_AND_TIME`, in a fresh kernel from ``specs`` (:func:`kernel_specs`); ``workdir``
    (existing, empty) holds the kernel's sockets and is its ``TMPDIR``. A cell that raises
    raises ``nbclient.exceptions.CellExecutionError`` here; ``timeout_s`` is per cell."""
    import nbclient
    import nbformat
    from jupyter_client import KernelManager

    workdir = pathlib.Path(workdir)
    nb = nbformat.read(HERE / f"{name}.ipynb", as_version=4)
    for source in (*extra_cells, DRAW_AND_TIME):
        nb.cells.append(nbformat.v4.new_code_cell(source))
    posix = os.name == "posix"  # local (ipc) sockets there, not TCP
    km = KernelManager(
        kernel_name="python3",
        kernel_spec_manager=specs,
        transport="ipc" if posix else "tcp",
        ip=str(workdir / "kernel") if posix else "127.0.0.1",
    )
    client = nbclient.NotebookClient(
        nb, km=km, timeout=timeout_s, startup_timeout=120, resources={"metadata": {"path": str(HERE)}}
    )
    t0 = time.perf_counter()
    try:
        client.execute(env=kernel_env(workdir))
    finally:
        if km.has_kernel:
            km.shutdown_kernel(now=True)
    wall = time.perf_counter() - t0
    streams = [o for o in nb.cells[-1].outputs if o.get("output_type") == "stream"]
    info = json.loads(streams[-1]["text"].strip().splitlines()[-1])
    return NotebookRun(name, wall, float(info["cpu_s"]), int(info["figures"]), nb)
