"""The rig's chunked on-disk sample log.

One file, written append-only::

    b"QCARLOG1\\n"
    header:  b"QHDR" | uint32 length | uint32 crc32 | JSON (columns, fs, settings, ...)
    chunk:   b"QCK1" | uint32 n_rows | uint32 n_cols | uint32 crc32(payload) | payload
             (n_rows × n_cols float64 little-endian, row-major) ...
    end:     b"QEND" | uint32 length | uint32 crc32 | JSON (stop reason, summary)

Rows are buffered in memory and written as one chunk when ``chunk_rows`` rows are pending or
``flush_interval_s`` has passed (at least once a second by default), each chunk with one
``os.write`` so a crash loses at most the rows since the last chunk. :func:`read_log` reads
every complete chunk; a truncated or corrupt last chunk (a crash mid-write) is reported in
``LogData.problems`` and skipped, not fatal. A missing end record means the run did not stop
in order (``LogData.complete`` is False).
"""

from __future__ import annotations

import array
import json
import os
import struct
import time
import zlib
from typing import NamedTuple

import numpy as np

__all__ = ["COLUMNS", "STATES", "LogWriter", "LogData", "read_log", "LOG_NAME"]

MAGIC = b"QCARLOG1\n"
LOG_NAME = "rig.log"
_REC = struct.Struct("<4sII")  # tag, length, crc (header / end)
_CHUNK = struct.Struct("<4sIII")  # tag, n_rows, n_cols, crc

#: columns of every row, in order (all float64)
COLUMNS = (
    "seq",  # target sample counter
    "t_s",  # seq / fs [s]
    "state",  # STATES index
    "sprung_g",  # measured sprung acceleration [G]
    "unsprung_g",  # measured unsprung acceleration [G]
    "target_sprung_g",  # control: delayed desired d_{k−Δ}; identify: model output ŷ
    "target_unsprung_g",
    "error_sprung_g",  # control: d_{k−Δ} − y; identify: y − ŷ (the adaptation errors)
    "error_unsprung_g",
    "drive_m_s",  # road-velocity drive before integration [m/s] (excitation or controller output)
    "displacement_m",  # displacement command sent to the actuator [m]
    "clip",  # bit 1: stroke limit, bit 2: velocity limit, bit 4: drive limit
    "lost",  # samples lost just before this one
    "compute_us",  # the loop's own compute for this sample: sample in → all work done, less the write call [µs]
    "latency_us",  # sample in → command written (write call included) [µs]
    "write_us",  # the backend's write call [µs]
    "wall_s",  # wall clock since the start [s]
)
STATES = ("idle", "identify", "hold", "control", "ramp_down", "stopped")


class LogWriter:
    """Append rows to a chunked log file (see module docstring).

    ``append(row)`` takes a tuple of ``len(COLUMNS)`` floats (cheap: an ``array`` extend);
    ``maybe_flush(now)`` writes the pending chunk when it is full or old; ``close(end)`` writes
    the last chunk and the end record.
    """

    def __init__(self, path, header: dict, chunk_rows: int = 1000, flush_interval_s: float = 1.0, fsync: bool = False):
        self.path = os.fspath(path)
        self.n_cols = len(COLUMNS)
        self.chunk_rows = int(chunk_rows)
        self.flush_interval_s = float(flush_interval_s)
        self.fsync = fsync
        self.rows_written = 0
        self.chunks_written = 0
        self._buf = array.array("d")
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        body = json.dumps({"columns": list(COLUMNS), "states": list(STATES), **header}, default=_json_default).encode()
        self._write(MAGIC + _REC.pack(b"QHDR", len(body), zlib.crc32(body)) + body)
        self._last_flush = time.monotonic()

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        if self.fsync:
            os.fsync(self._fd)

    def append(self, row) -> None:
        self._buf.extend(row)

    @property
    def pending_rows(self) -> int:
        return len(self._buf) // self.n_cols

    def maybe_flush(self, now: float | None = None) -> bool:
        """Write the pending rows if ``chunk_rows`` are pending or ``flush_interval_s`` passed."""
        n = len(self._buf)
        if n >= self.chunk_rows * self.n_cols:
            self.flush()
            return True
        if n:
            now = time.monotonic() if now is None else now
            if now - self._last_flush >= self.flush_interval_s:
                self.flush()
                return True
        return False

    def flush(self) -> None:
        n_vals = len(self._buf)
        self._last_flush = time.monotonic()
        if n_vals == 0:
            return
        if n_vals % self.n_cols:
            raise RuntimeError("log buffer holds a partial row")
        payload = self._buf.tobytes() if _LITTLE else np.frombuffer(self._buf, dtype=float).astype("<f8").tobytes()
        n_rows = n_vals // self.n_cols
        self._write(_CHUNK.pack(b"QCK1", n_rows, self.n_cols, zlib.crc32(payload)) + payload)
        self._buf = array.array("d")
        self.rows_written += n_rows
        self.chunks_written += 1

    def close(self, end: dict | None = None) -> None:
        if self._fd is None:
            return
        self.flush()
        body = json.dumps(end or {}, default=_json_default).encode()
        self._write(_REC.pack(b"QEND", len(body), zlib.crc32(body)) + body)
        os.close(self._fd)
        self._fd = None

    def abandon(self) -> None:
        """Close without an end record (used by tests to imitate a crash)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


_LITTLE = struct.pack("=d", 1.0) == struct.pack("<d", 1.0)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


class LogData(NamedTuple):
    """What :func:`read_log` found.

    ``header`` (dict), ``data`` ``(n_rows, n_cols)`` float64, ``columns``, ``end`` (dict or
    None), ``complete`` (end record present and nothing truncated), ``problems`` (list of
    human-readable strings, e.g. a truncated last chunk), ``chunks`` (complete chunks read).
    """

    header: dict
    data: np.ndarray
    columns: tuple
    end: dict | None
    complete: bool
    problems: list
    chunks: int

    def column(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]


def resolve_log_path(path) -> str:
    """A log file, or a run directory holding ``rig.log``."""
    path = os.fspath(path)
    if os.path.isdir(path):
        path = os.path.join(path, LOG_NAME)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no rig log at {path}")
    return path


def read_log(path) -> LogData:
    """Read a rig log, tolerating a truncated or corrupt tail (reported in ``problems``).

    Raises ``ValueError`` only when the file is not a rig log at all (bad magic or header).
    """
    path = resolve_log_path(path)
    with open(path, "rb") as fh:
        raw = fh.read()
    if not raw.startswith(MAGIC):
        raise ValueError(f"{path}: not a qcar rig log (bad magic)")
    off = len(MAGIC)
    if len(raw) < off + _REC.size:
        raise ValueError(f"{path}: truncated header")
    tag, length, crc = _REC.unpack_from(raw, off)
    body = raw[off + _REC.size : off + _REC.size + length]
    if tag != b"QHDR" or len(body) != length or zlib.crc32(body) != crc:
        raise ValueError(f"{path}: corrupt header")
    header = json.loads(body)
    columns = tuple(header.get("columns", COLUMNS))
    off += _REC.size + length
    blocks, problems, end = [], [], None
    n_chunks = 0
    while off < len(raw):
        tag = raw[off : off + 4]
        if tag == b"QCK1":
            if len(raw) - off < _CHUNK.size:
                problems.append(f"truncated last chunk at byte {off}: incomplete chunk header ({len(raw) - off} bytes)")
                break
            _, n_rows, n_cols, crc = _CHUNK.unpack_from(raw, off)
            size = n_rows * n_cols * 8
            payload = raw[off + _CHUNK.size : off + _CHUNK.size + size]
            if len(payload) < size:
                problems.append(
                    f"truncated last chunk at byte {off}: {len(payload)} of {size} bytes "
                    f"({n_rows} rows declared, {len(payload) // (8 * max(n_cols, 1))} complete rows dropped)"
                )
                break
            if zlib.crc32(payload) != crc or n_cols != len(columns):
                problems.append(f"corrupt chunk at byte {off} ({n_rows} rows): checksum or width mismatch; skipped")
            else:
                blocks.append(np.frombuffer(payload, dtype="<f8").reshape(n_rows, n_cols))
                n_chunks += 1
            off += _CHUNK.size + size
        elif tag == b"QEND":
            if len(raw) - off < _REC.size:
                problems.append(f"truncated end record at byte {off}")
                break
            _, length, crc = _REC.unpack_from(raw, off)
            body = raw[off + _REC.size : off + _REC.size + length]
            if len(body) != length or zlib.crc32(body) != crc:
                problems.append(f"truncated or corrupt end record at byte {off}")
                break
            end = json.loads(body)
            off += _REC.size + length
            if off < len(raw):
                problems.append(f"{len(raw) - off} unexpected bytes after the end record")
            break
        else:
            problems.append(f"unrecognised data at byte {off} ({len(raw) - off} bytes); stopped reading")
            break
    data = np.concatenate(blocks) if blocks else np.zeros((0, len(columns)))
    if end is None and not problems:
        problems.append("no end record: the run did not stop in order (crash or kill)")
    return LogData(header, data, columns, end, end is not None and not problems, problems, n_chunks)
