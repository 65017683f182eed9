"""Recorded signals for sweeps: CSV (a header row names the columns) or ``.npy`` files.

Pure numpy (no JAX). Every loader raises ``ValueError`` whose message starts with the YAML
path of the key that named the file, so a bad file is reported like any other bad input.
Loaded arrays are cached by (absolute path, columns, modification time).
"""

from __future__ import annotations

import csv
import functools
import os

import numpy as np

__all__ = ["load_desired", "load_excitation", "load_models", "read_columns"]


def _fail(where: str, msg: str):
    raise ValueError(f"{where}: {msg}")


def read_columns(path: str, where: str) -> dict[str, np.ndarray]:
    """All columns of a CSV file with a header row, as float64 arrays keyed by header name."""
    return dict(_read_csv_cached(os.path.abspath(path), os.path.getmtime(path), where))


@functools.lru_cache(maxsize=16)
def _read_csv_cached(path: str, mtime: float, where: str):
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError) as exc:
        _fail(where, f"cannot read {path}: {exc}")
    rows = [r for r in rows if any(c.strip() for c in r)]
    if len(rows) < 2:
        _fail(where, f"{path}: a CSV needs a header row naming the columns and at least one data row")
    header = [h.strip() for h in rows[0]]
    if any(_is_number(h) for h in header):
        _fail(where, f"{path}: the first row must be a header naming the columns, got {rows[0]!r}")
    if len(set(header)) != len(header):
        _fail(where, f"{path}: duplicate column names in header {header!r}")
    data = np.empty((len(rows) - 1, len(header)))
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            _fail(where, f"{path}: line {i} has {len(row)} fields, the header has {len(header)}")
        try:
            data[i - 2] = [float(c) for c in row]
        except ValueError:
            _fail(where, f"{path}: line {i} is not all numbers: {row!r}")
    if not np.all(np.isfinite(data)):
        _fail(where, f"{path}: contains non-finite values")
    return tuple((h, data[:, j]) for j, h in enumerate(header))


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _open(path: str, where: str) -> str:
    if not isinstance(path, str) or not path:
        _fail(where, f"must be a file path (.csv or .npy), got {path!r}")
    if not os.path.isfile(path):
        _fail(where, f"file not found: {path}")
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".csv", ".npy", ".npz"):
        _fail(where, f"{path}: unsupported file type {ext!r}; allowed: .csv (with a header row), .npy")
    return ext


def _load_npy(path: str, where: str) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is bad input
        _fail(where, f"cannot read {path}: {exc}")
    if isinstance(arr, np.lib.npyio.NpzFile):
        _fail(where, f"{path}: expected a .npy array, got an .npz archive")
    if arr.dtype.kind not in "iuf":
        _fail(where, f"{path}: expected a numeric array, got dtype {arr.dtype}")
    arr = np.asarray(arr, float)
    if not np.all(np.isfinite(arr)):
        _fail(where, f"{path}: contains non-finite values")
    return arr


def load_excitation(path: str, column: str | None, where: str) -> np.ndarray:
    """Road velocity [m/s] ``(n,)`` from a CSV column (``column``, or the only column) or a ``(n,)`` .npy."""
    ext = _open(path, where)
    if ext == ".csv":
        cols = read_columns(path, where)
        if column is None:
            if len(cols) != 1:
                _fail(where, f"{path} has columns {list(cols)}; name one with 'column:'")
            column = next(iter(cols))
        if column not in cols:
            _fail(where, f"{path} has no column {column!r}; columns: {list(cols)}")
        x = cols[column]
    elif ext == ".npy":
        if column is not None:
            _fail(where, "'column' applies to CSV files only")
        x = _load_npy(path, where)
        if x.ndim == 2 and 1 in x.shape:
            x = x.reshape(-1)
        if x.ndim != 1:
            _fail(where, f"{path}: an excitation must have shape (n,), got {x.shape}")
    else:
        _fail(where, f"{path}: an excitation must be .csv or .npy")
    if x.shape[0] < 2:
        _fail(where, f"{path}: needs at least 2 samples, got {x.shape[0]}")
    return x


def load_desired(path: str, columns: list[str] | None, where: str) -> np.ndarray:
    """Desired [sprung, unsprung] acceleration [G] ``(n, 2)`` from CSV columns or an ``(n, 2)`` .npy."""
    ext = _open(path, where)
    if ext == ".csv":
        cols = read_columns(path, where)
        names = list(columns) if columns is not None else ["sprung", "unsprung"]
        missing = [c for c in names if c not in cols]
        if missing:
            _fail(where, f"{path} has no column(s) {missing}; columns: {list(cols)} "
                  "(name the [sprung, unsprung] columns with 'columns: [a, b]')")
        d = np.stack([cols[c] for c in names], axis=1)
    elif ext == ".npy":
        if columns is not None:
            _fail(where, "'columns' applies to CSV files only")
        d = _load_npy(path, where)
        if d.ndim != 2 or d.shape[1] != 2:
            _fail(where, f"{path}: a desired response must have shape (n, 2) [sprung, unsprung], got {d.shape}")
    else:
        _fail(where, f"{path}: a desired response must be .csv or .npy")
    if d.shape[0] < 2:
        _fail(where, f"{path}: needs at least 2 samples, got {d.shape[0]}")
    return d


def load_models(path: str, where: str) -> np.ndarray:
    """Identified FIR models ``(2, L_id)`` [sprung, unsprung] from ``.npz`` (key ``models``) or ``.npy``."""
    ext = _open(path, where)
    if ext == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                if "models" not in z:
                    _fail(where, f"{path}: an .npz needs an array named 'models', has {list(z.keys())}")
                m = np.asarray(z["models"], float)
        except ValueError:
            raise
        except Exception as exc:  # noqa: BLE001
            _fail(where, f"cannot read {path}: {exc}")
    elif ext == ".npy":
        m = _load_npy(path, where)
    else:
        _fail(where, f"{path}: models must be .npz (key 'models') or .npy")
    if m.ndim != 2 or m.shape[0] != 2 or m.shape[1] < 1:
        _fail(where, f"{path}: models must have shape (2, L_id) [sprung, unsprung], got {m.shape}")
    if not np.all(np.isfinite(m)):
        _fail(where, f"{path}: models contain non-finite values")
    return m
