"""A one-line progress bar with ETA (stderr), silent when ``quiet``."""

from __future__ import annotations

import math
import sys
import time


def _fmt_s(s: float) -> str:
    if math.isnan(s) or math.isinf(s):
        return "--"
    s = round(s)
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{(s % 3600) // 60:02d}m"


class Progress:
    """Progress over ``total`` units of work (config-samples), redrawn at most every 0.2 s.

    The ETA extrapolates the rate since the first unit of work completed (so the first
    compilation does not inflate it for the rest of the run).
    """

    def __init__(self, total: float, *, quiet: bool = False, stream=None, width: int = 28):
        self.total = max(float(total), 1.0)
        self.quiet = quiet
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.start = time.perf_counter()
        self._first = None  # (time, done) when work first advanced
        self._last_draw = 0.0
        self.done = 0.0
        self.label = ""
        self._drawn = False
        try:
            self._tty = bool(self.stream.isatty())
        except (AttributeError, ValueError):
            self._tty = False
        self._last_decile = -1

    def update(self, done: float, label: str | None = None, force: bool = False) -> None:
        now = time.perf_counter()
        if done > self.done and self._first is None:
            self._first = (now, done)
        self.done = max(self.done, float(done))
        if label is not None:
            self.label = label
        if self.quiet or (not force and now - self._last_draw < 0.2):
            return
        frac = min(1.0, self.done / self.total)
        if not self._tty:  # a log file: one plain line per 10 %
            decile = int(frac * 10)
            if decile <= self._last_decile:
                return
            self._last_decile = decile
        self._last_draw = now
        eta = float("nan")
        if self._first is not None and self.done > self._first[1]:
            rate = (self.done - self._first[1]) / max(now - self._first[0], 1e-9)
            eta = (self.total - self.done) / rate
        elif frac >= 1.0:
            eta = 0.0
        n = round(frac * self.width)
        bar = "#" * n + "." * (self.width - n)
        line = f"[{bar}] {100 * frac:5.1f}%  elapsed {_fmt_s(now - self.start)}  ETA {_fmt_s(eta)}  {self.label[:60]}"
        self.stream.write(f"\r{line:<120s}" if self._tty else line + "\n")
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        if not self.quiet:
            self.update(self.done, force=True)
            if self._drawn and self._tty:
                self.stream.write("\n")
                self.stream.flush()
