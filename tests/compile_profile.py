"""Where the suite's time goes: JAX tracing / lowering / XLA compile seconds per test.

On when ``QCAR_TEST_COMPILE_PROFILE=DIR``: every test process (the xdist workers; not the CLI
subprocesses) writes ``DIR/<worker>.json`` at its end: per test node id the seconds and counts of
the three compile events JAX records (``/jax/core/compile/*``), and per compiled function name how
often it was compiled in that process (a name compiled many times with one shape points at a
function object made anew per call, which defeats JAX's in-memory cache). Summarise with
``python .ci/compile_profile.py DIR``.
"""

import json
import os
from collections import defaultdict
from pathlib import Path

import pytest

EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "compile",
}


class CompileProfile:
    def __init__(self, out_dir: Path):
        self.out_dir = out_dir
        self.current = "<collection>"
        self.per_test: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self.per_name: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))

    def listen(self, event: str, duration: float, **kwargs) -> None:
        kind = EVENTS.get(event)
        if kind is None:
            return
        test = self.per_test[self.current]
        test[kind + "_s"] += duration
        test[kind + "_n"] += 1
        if kind == "compile":
            name = self.per_name[str(kwargs.get("fun_name", "?"))]
            name["n"] += 1
            name["s"] += duration

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(self, item, nextitem):
        self.current = item.nodeid
        yield
        self.current = "<between tests>"

    def pytest_sessionfinish(self, session):
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        data = {"per_test": self.per_test, "per_name": self.per_name}
        (self.out_dir / f"{worker}.json").write_text(json.dumps(data, indent=1, sort_keys=True))


def register(config) -> None:
    out = os.environ.get("QCAR_TEST_COMPILE_PROFILE")
    if not out:
        return
    import jax

    profile = CompileProfile(Path(out))
    jax.monitoring.register_event_duration_secs_listener(profile.listen)
    config.pluginmanager.register(profile, "qcar-compile-profile")
