"""The rig's chunked on-disk sample log.

One file, written append-only::

    b"QCARLOG1\\n"
    header:  b"QHDR" | uint32 length | uint32 crc32 | JSON (columns, fs, settings, ..., log_format: 2)
    chunk:   b"QCK2" | uint32 n_rows | uint32 n_cols | uint32 crc32(payload) | uint32 crc32(the 16 bytes before)
             | payload (n_rows × n_cols float64 little-endian, row-major) ...
    end:     b"QEND" | uint32 length | uint32 crc32 | JSON (stop reason, summary)

Rows are buffered in memory and written as one chunk when ``chunk_rows`` rows are pending or
``flush_interval_s`` has passed (at least once a second by default), each chunk with one
``os.write`` so a crash loses at most the rows since the last chunk. The file is created with
``O_EXCL | O_NOFOLLOW``: an existing file or a symlink in its place is an error, never
truncated or followed.

:func:`read_log` reads every complete chunk. A chunk whose payload checksum fails is skipped
(its header checksum says how long it is); after a corrupt chunk header or unrecognised bytes
the reader resynchronises on the next record whose checksum verifies, so every complete chunk
after the damage is still read; each skip is reported in ``LogData.problems``. A truncated last
chunk (a crash mid-write) is reported, not fatal. A missing end record means the run did not
stop in order (``LogData.complete`` is False). Logs written before the header checksum
(``QCK1`` chunks: the same without the last uint32) still read.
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

from qcar_jax.common.io import json_default, read_bytes_bounded

__all__ = ["COLUMNS", "STATES", "LogWriter", "LogData", "read_log", "LOG_NAME", "MAX_LOG_BYTES"]

MAGIC = b"QCARLOG1\n"
LOG_NAME = "rig.log"
LOG_FORMAT = 2
MAX_LOG_BYTES = 4 << 30  # a 66 min phase at 1 kHz is about 0.5 GB
_REC = struct.Struct("<4sII")  # tag, length, crc (header / end)
_CHUNK1 = struct.Struct("<4sIII")  # tag, n_rows, n_cols, crc(payload) — logs before LOG_FORMAT 2
_CHUNK = struct.Struct("<4sIIII")  # tag, n_rows, n_cols, crc(payload), crc(the first 16 bytes)
_TAGS = (b"QCK2", b"QCK1", b"QEND")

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

    ``columns``: the row's column names (default :data:`COLUMNS`, the one-actuator rig's; the
    multi-channel runner names its own, written to the header so :func:`read_log` reads either).
    ``append(row)`` takes a tuple of ``len(columns)`` floats (cheap: an ``array`` extend),
    ``append_array(row)`` a float64 numpy row;
    ``maybe_flush(now)`` writes the pending chunk when it is full or old; ``close(end)`` writes
    the last chunk and the end record.
    """

    def __init__(self, path, header: dict, chunk_rows: int = 1000, flush_interval_s: float = 1.0, fsync: bool = False,
                 columns: tuple = COLUMNS):
        self.path = os.fspath(path)
        self.n_cols = len(columns)
        self.chunk_rows = int(chunk_rows)
        self.flush_interval_s = float(flush_interval_s)
        self.fsync = fsync
        self.rows_written = 0
        self.chunks_written = 0
        self._buf = array.array("d")
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        try:
            self._fd = os.open(self.path, flags, 0o644)
        except FileExistsError:
            raise FileExistsError(f"{self.path}: exists already (a rig log is never overwritten)") from None
        body = json.dumps({"columns": list(columns), "states": list(STATES), "log_format": LOG_FORMAT, **header}, default=json_default).encode()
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

    def append_array(self, row: np.ndarray) -> None:
        """Append a C-contiguous float64 row of ``n_cols`` values (a byte copy)."""
        self._buf.frombytes(row.tobytes())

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
        if n_vals % self.n_cols:  # an append interrupted by an exception: drop its values, keep the rows
            del self._buf[n_vals - n_vals % self.n_cols :]
            n_vals = len(self._buf)
        if n_vals == 0:
            return
        payload = self._buf.tobytes() if _LITTLE else np.frombuffer(self._buf, dtype=float).astype("<f8").tobytes()
        n_rows = n_vals // self.n_cols
        head = _CHUNK1.pack(b"QCK2", n_rows, self.n_cols, zlib.crc32(payload))
        self._write(head + struct.pack("<I", zlib.crc32(head)) + payload)
        self._buf = array.array("d")
        self.rows_written += n_rows
        self.chunks_written += 1

    def close(self, end: dict | None = None) -> None:
        if self._fd is None:
            return
        self.flush()
        body = json.dumps(end or {}, default=json_default).encode()
        self._write(_REC.pack(b"QEND", len(body), zlib.crc32(body)) + body)
        os.close(self._fd)
        self._fd = None

    def abandon(self) -> None:
        """Close without an end record (used by tests to imitate a crash)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


_LITTLE = struct.pack("=d", 1.0) == struct.pack("<d", 1.0)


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


class _Record(NamedTuple):
    kind: str  # "chunk" | "end" | "truncated" | "bad"
    size: int  # bytes of the whole record (for "chunk" / "end")
    rows: np.ndarray | None = None
    end: dict | None = None
    note: str = ""


def _parse_at(raw: bytes, off: int, n_cols_expected: int, old_format: bool) -> _Record:
    """The record starting at ``off``: verified, truncated (the file ends inside it) or bad."""
    tag = raw[off : off + 4]
    left = len(raw) - off
    if tag == b"QCK2":
        if left < _CHUNK.size:
            return _Record("truncated", 0, note=f"incomplete chunk header ({left} bytes)")
        _, n_rows, n_cols, crc, hcrc = _CHUNK.unpack_from(raw, off)
        if zlib.crc32(raw[off : off + 16]) != hcrc or n_cols != n_cols_expected:
            return _Record("bad", 0, note="chunk header checksum or width mismatch")
        size = n_rows * n_cols * 8
        payload = raw[off + _CHUNK.size : off + _CHUNK.size + size]
        if len(payload) < size:
            return _Record("truncated", 0, note=f"{len(payload)} of {size} bytes ({n_rows} rows declared, {len(payload) // (8 * n_cols)} complete rows dropped)")
        if zlib.crc32(payload) != crc:
            return _Record("chunk", _CHUNK.size + size, None, note=f"corrupt chunk at byte {off} ({n_rows} rows): payload checksum mismatch; skipped")
        return _Record("chunk", _CHUNK.size + size, np.frombuffer(payload, dtype="<f8").reshape(n_rows, n_cols))
    if tag == b"QCK1" and old_format:
        if left < _CHUNK1.size:
            return _Record("truncated", 0, note=f"incomplete chunk header ({left} bytes)")
        _, n_rows, n_cols, crc = _CHUNK1.unpack_from(raw, off)
        if n_cols != n_cols_expected:
            return _Record("bad", 0, note="chunk width mismatch")
        size = n_rows * n_cols * 8
        payload = raw[off + _CHUNK1.size : off + _CHUNK1.size + size]
        if len(payload) < size:
            return _Record("truncated", 0, note=f"{len(payload)} of {size} bytes ({n_rows} rows declared, {len(payload) // (8 * n_cols)} complete rows dropped)")
        if zlib.crc32(payload) != crc:  # no header checksum: payload or header, cannot tell
            return _Record("bad", 0, note="chunk checksum mismatch")
        return _Record("chunk", _CHUNK1.size + size, np.frombuffer(payload, dtype="<f8").reshape(n_rows, n_cols))
    if tag == b"QEND":
        if left < _REC.size:
            return _Record("truncated", 0, note="truncated end record")
        _, length, crc = _REC.unpack_from(raw, off)
        body = raw[off + _REC.size : off + _REC.size + length]
        if len(body) != length:
            return _Record("truncated", 0, note="truncated end record")
        if zlib.crc32(body) != crc:
            return _Record("bad", 0, note="corrupt end record")
        try:
            end = json.loads(body)
        except ValueError:
            return _Record("bad", 0, note="end record is not JSON")
        return _Record("end", _REC.size + length, end=end if isinstance(end, dict) else {"end": end})
    return _Record("bad", 0, note="unrecognised data")


def _next_valid(raw: bytes, start: int, n_cols: int, old_format: bool):
    """Offset and record of the first verified chunk or end record at or after ``start``."""
    tags = _TAGS if old_format else (b"QCK2", b"QEND")
    pos = {t: raw.find(t, start) for t in tags}
    while True:
        live = [p for p in pos.values() if p >= 0]
        if not live:
            return None, None
        off = min(live)
        rec = _parse_at(raw, off, n_cols, old_format)
        if rec.kind in ("chunk", "end") and (rec.rows is not None or rec.kind == "end"):
            return off, rec
        tag = raw[off : off + 4]
        pos[tag] = raw.find(tag, off + 1)


def read_log(path) -> LogData:
    """Read a rig log, tolerating damage (reported in ``problems``): a truncated tail, corrupt
    chunks (skipped), corrupt headers or unrecognised bytes (skipped up to the next record whose
    checksum verifies).

    Raises ``ValueError`` only when the file is not a rig log at all (bad magic or header),
    is not a regular file, or is larger than ``MAX_LOG_BYTES``.
    """
    path = resolve_log_path(path)
    raw = read_bytes_bounded(path, MAX_LOG_BYTES)
    if not raw.startswith(MAGIC):
        raise ValueError(f"{path}: not a qcar rig log (bad magic)")
    off = len(MAGIC)
    if len(raw) < off + _REC.size:
        raise ValueError(f"{path}: truncated header")
    tag, length, crc = _REC.unpack_from(raw, off)
    body = raw[off + _REC.size : off + _REC.size + length]
    if tag != b"QHDR" or len(body) != length or zlib.crc32(body) != crc:
        raise ValueError(f"{path}: corrupt header")
    try:
        header = json.loads(body)
    except ValueError:
        raise ValueError(f"{path}: corrupt header (not JSON)") from None
    if not isinstance(header, dict):
        raise ValueError(f"{path}: corrupt header (not a JSON object)")
    columns = tuple(header.get("columns", COLUMNS))
    old_format = header.get("log_format", 1) < 2
    off += _REC.size + length
    blocks, problems, end = [], [], None
    n_chunks = 0
    while off < len(raw):
        rec = _parse_at(raw, off, len(columns), old_format)
        if rec.kind == "chunk":
            if rec.rows is None:
                problems.append(rec.note)
            else:
                blocks.append(rec.rows)
                n_chunks += 1
            off += rec.size
            continue
        if rec.kind == "end":
            end = rec.end
            off += rec.size
            if off < len(raw):
                problems.append(f"{len(raw) - off} unexpected bytes after the end record")
            break
        # truncated or bad: is there a verified record further on?
        nxt, _ = _next_valid(raw, off + 1, len(columns), old_format)
        if nxt is None:
            if rec.kind == "truncated":
                problems.append(f"truncated last chunk at byte {off}: {rec.note}" if "end record" not in rec.note else f"{rec.note} at byte {off}")
            else:
                problems.append(f"{rec.note} at byte {off} ({len(raw) - off} bytes, no valid record after it); stopped reading")
            break
        problems.append(f"{rec.note} at byte {off}: skipped {nxt - off} bytes to the next valid record at byte {nxt}")
        off = nxt
    data = np.concatenate(blocks) if blocks else np.zeros((0, len(columns)))
    if end is None and not problems:
        problems.append("no end record: the run did not stop in order (crash or kill)")
    return LogData(header, data, columns, end, end is not None and not problems, problems, n_chunks)
