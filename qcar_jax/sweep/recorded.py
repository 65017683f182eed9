"""Recorded signals for sweeps: CSV (a header row names the columns) or ``.npy`` files.

Pure numpy (no JAX). Every loader raises ``ValueError`` whose message starts with the YAML
path of the key that named the file, so a bad file is reported like any other bad input.
A message names the file, the line and the field, never the file's contents (a sweep may
name any file); only the column names of a file that parsed as a numeric table are listed.
Files must be regular files of at most ``MAX_DATA_FILE_BYTES`` (CSV: ``MAX_CSV_BYTES``).
Loaded arrays are cached by (absolute path, columns, modification time).
"""

from __future__ import annotations

import csv
import functools
import io
import os
import re

import numpy as np

from qcar_jax.common.io import MAX_CSV_BYTES, MAX_DATA_FILE_BYTES, read_text_bounded, short_repr

MAX_MODELS_BYTES = 16 * 2**20  # (2, L_id) float64 models, uncompressed

__all__ = ["load_desired", "load_excitation", "load_models", "read_columns"]


def _fail(where: str, msg: str):
    raise ValueError(f"{where}: {msg}")


def read_columns(path: str, where: str) -> dict[str, np.ndarray]:
    """All columns of a CSV file with a header row, as float64 arrays keyed by header name."""
    return dict(_read_csv_cached(os.path.abspath(path), os.path.getmtime(path), where))


@functools.lru_cache(maxsize=16)
def _read_csv_cached(path: str, mtime: float, where: str):
    try:
        text = read_text_bounded(path, MAX_CSV_BYTES, what="CSV file")
    except ValueError as exc:
        _fail(where, str(exc))
    try:
        rows = list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error as exc:
        _fail(where, f"{path}: not a CSV table ({exc})")
    rows = [r for r in rows if any(c.strip() for c in r)]
    if len(rows) < 2:
        _fail(where, f"{path}: a CSV needs a header row naming the columns and at least one data row")
    header = [h.strip() for h in rows[0]]
    if any(_is_number(h) for h in header):
        _fail(where, f"{path}: the first row must be a header naming the columns (field {next(j for j, h in enumerate(header, 1) if _is_number(h))} of it is a number)")
    if len(set(header)) != len(header):
        first = next(j for j, h in enumerate(header) if h in header[:j])
        _fail(where, f"{path}: duplicate column names in the header (fields {header.index(header[first]) + 1} and {first + 1})")
    data = np.empty((len(rows) - 1, len(header)))
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            _fail(where, f"{path}: data row {i} has {len(row)} fields, the header has {len(header)}")
        for j, c in enumerate(row):
            try:
                data[i - 2, j] = float(c)
            except ValueError:
                _fail(where, f"{path}: data row {i}, field {j + 1} is not a number")
    if not np.all(np.isfinite(data)):
        _fail(where, f"{path}: contains non-finite values")
    if not all(_NAME.fullmatch(h) for h in header):
        _fail(where, f"{path}: the header must name the columns with letters, digits and _ . - [ ] ( ) / spaces (up to 64 characters each)")
    return tuple((h, data[:, j]) for j, h in enumerate(header))


_NAME = re.compile(r"[^\W\d][\w .\-\[\]()/]{0,63}")


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _open(path: str, where: str) -> str:
    if not isinstance(path, str) or not path:
        _fail(where, f"must be a file path (.csv or .npy), got {short_repr(path)}")
    if not os.path.exists(path):
        _fail(where, f"file not found: {path}")
    if not os.path.isfile(path):
        _fail(where, f"{path} is not a regular file")
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".csv", ".npy", ".npz"):
        _fail(where, f"{path}: unsupported file type {ext[:20]!r}; allowed: .csv (with a header row), .npy")
    size = os.path.getsize(path)
    if size > MAX_DATA_FILE_BYTES:
        _fail(where, f"{path} is {size} bytes, more than the {MAX_DATA_FILE_BYTES} bytes allowed")
    return ext


def _load_npy(path: str, where: str) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is bad input
        _fail(where, f"cannot read {path} as a .npy array ({type(exc).__name__}: {str(exc)[:120]})")
    if isinstance(arr, np.lib.npyio.NpzFile):
        _fail(where, f"{path}: expected a .npy array, got an .npz archive")
    if arr.dtype.kind not in "iuf":
        _fail(where, f"{path}: expected a numeric array, got dtype {arr.dtype}")
    arr = np.asarray(arr, float)
    if not np.all(np.isfinite(arr)):
        _fail(where, f"{path}: contains non-finite values")
    return arr


def _load_signal(path: str, where: str, what: str, csv_key: str, csv_choice, from_csv, from_npy) -> np.ndarray:
    """A recorded signal (``what``: its name in errors) from a CSV file (``from_csv(columns)``,
    ``csv_key``: the YAML key choosing columns, ``csv_choice`` its value) or a .npy
    (``from_npy(array)``); at least 2 samples."""
    ext = _open(path, where)
    if ext == ".csv":
        x = from_csv(read_columns(path, where))
    elif ext == ".npy":
        if csv_choice is not None:
            _fail(where, f"'{csv_key}' applies to CSV files only")
        x = from_npy(_load_npy(path, where))
    else:
        _fail(where, f"{path}: {what} must be .csv or .npy")
    if x.shape[0] < 2:
        _fail(where, f"{path}: needs at least 2 samples, got {x.shape[0]}")
    return x


def load_excitation(path: str, column: str | None, where: str) -> np.ndarray:
    """Road velocity [m/s] ``(n,)`` from a CSV column (``column``, or the only column) or a ``(n,)`` .npy."""

    def from_csv(cols):
        name = column
        if name is None:
            if len(cols) != 1:
                _fail(where, f"{path} has columns {list(cols)}; name one with 'column:'")
            name = next(iter(cols))
        if name not in cols:
            _fail(where, f"{path} has no column {name!r}; columns: {list(cols)}")
        return cols[name]

    def from_npy(x):
        if x.ndim == 2 and 1 in x.shape:
            x = x.reshape(-1)
        if x.ndim != 1:
            _fail(where, f"{path}: an excitation must have shape (n,), got {x.shape}")
        return x

    return _load_signal(path, where, "an excitation", "column", column, from_csv, from_npy)


def load_desired(path: str, columns: list[str] | None, where: str) -> np.ndarray:
    """Desired [sprung, unsprung] acceleration [G] ``(n, 2)`` from CSV columns or an ``(n, 2)`` .npy."""

    def from_csv(cols):
        names = list(columns) if columns is not None else ["sprung", "unsprung"]
        missing = [c for c in names if c not in cols]
        if missing:
            _fail(where, f"{path} has no column(s) {missing}; columns: {list(cols)} "
                  "(name the [sprung, unsprung] columns with 'columns: [a, b]')")
        return np.stack([cols[c] for c in names], axis=1)

    def from_npy(d):
        if d.ndim != 2 or d.shape[1] != 2:
            _fail(where, f"{path}: a desired response must have shape (n, 2) [sprung, unsprung], got {d.shape}")
        return d

    return _load_signal(path, where, "a desired response", "columns", columns, from_csv, from_npy)


def load_models(path: str, where: str) -> np.ndarray:
    """Identified FIR models ``(2, L_id)`` [sprung, unsprung] from ``.npz`` (key ``models``) or ``.npy``."""
    ext = _open(path, where)
    if ext == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                if "models" not in z:
                    _fail(where, f"{path}: an .npz needs an array named 'models', has {len(z.files)} others")
                names = z.zip.namelist()
                size = z.zip.getinfo("models.npy" if "models.npy" in names else "models").file_size
                if size > MAX_MODELS_BYTES:
                    _fail(where, f"{path}: key 'models' is {size} bytes uncompressed, more than the {MAX_MODELS_BYTES} allowed")
                raw = z["models"]
        except ValueError as exc:
            if str(exc).startswith(where):
                raise
            _fail(where, f"{path}: key 'models' cannot be read ({str(exc)[:120]}); it must be a float array (2, L_id)")
        except Exception as exc:  # noqa: BLE001
            _fail(where, f"cannot read {path} as an .npz archive ({type(exc).__name__}: {str(exc)[:120]})")
        if raw.dtype.kind not in "iuf":
            _fail(where, f"{path}: key 'models' must be a numeric array, got dtype {raw.dtype}")
        m = np.asarray(raw, float)
    elif ext == ".npy":
        m = _load_npy(path, where)
    else:
        _fail(where, f"{path}: models must be .npz (key 'models') or .npy")
    if m.ndim != 2 or m.shape[0] != 2 or m.shape[1] < 1:
        _fail(where, f"{path}: models must have shape (2, L_id) [sprung, unsprung], got {m.shape}")
    if not np.all(np.isfinite(m)):
        _fail(where, f"{path}: models contain non-finite values")
    return m
