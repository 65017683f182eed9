"""The ``.npz`` model and controller files: ``best_models.npz`` / ``models.npz`` (identified FIR
models ``(2, L_id)`` [sprung, unsprung]) and ``best_controller.npz`` / ``controller.npz``
(controller ``weights (n_taps,)``).

No JAX (numpy + the bounded readers of :mod:`qcar_jax.common.io`): the sweep, ``qcar tune``, the
warm start and the numpy rig runner read and write them here. Reads are bounded
(``MAX_MODELS_BYTES``), arrays are loaded with ``allow_pickle=False`` and every error names the
file; writes are atomic.
"""

from __future__ import annotations

import io
import os

import numpy as np

from qcar_jax.common.io import atomic_path, read_bytes_bounded, short_repr

__all__ = ["MAX_FIR_TAPS", "MAX_MODELS_BYTES", "MODELS_FILE", "dump_controller", "dump_models", "load_controller",
           "load_models"]

MODELS_FILE = "best_models.npz"  # beside best.yaml
MAX_MODELS_BYTES = 64 << 20
MAX_FIR_TAPS = 20_000  # per FIR (identification model, controller): the rig's bound (qcar_jax.spec.rig_settings.MAX_TAPS)


def _load_npz_array(path, key: str, max_values: int) -> np.ndarray:
    """Array ``key`` of an ``.npz`` as float64 (bounded read, no pickles; errors name the file)."""
    import zipfile

    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no {key} file {path}")
    data = read_bytes_bounded(path, MAX_MODELS_BYTES)
    try:
        z = np.load(io.BytesIO(data), allow_pickle=False)
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable .npz file: {short_repr(str(exc), 120)}") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: not a .npz archive (expected an array named {key!r})")
    with z:
        if key not in z.files:
            raise ValueError(f"{path}: no array {key!r} (found {short_repr(z.files)})")
        info = z.zip.getinfo(f"{key}.npy")
        if info.file_size > 8 * max_values + 4096:
            raise ValueError(f"{path}: array {key!r} is {info.file_size} bytes uncompressed; at most {max_values} float64 values")
        try:
            raw = z[key]
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            why = "an object array (pickled Python objects are not loaded)" if "allow_pickle" in str(exc) else short_repr(str(exc), 120)
            raise ValueError(f"{path}: array {key!r} cannot be read: {why}") from None
        if raw.dtype.kind not in "iuf":
            raise ValueError(f"{path}: array {key!r} must hold real numbers (float64), got dtype {raw.dtype}")
        return np.asarray(raw, dtype=float)


def load_models(path: str | os.PathLike, n_taps: int | None = None) -> np.ndarray:
    """``models`` ``(2, L_id)`` float64 [sprung, unsprung] from an ``.npz``.

    ``n_taps``: when given, the length must match (``identification.n_taps``). The file must be
    a regular file of at most ``MAX_MODELS_BYTES``; arrays are loaded with
    ``allow_pickle=False`` (an object array is an error naming the key and the file).
    """
    path = os.fspath(path)
    models = _load_npz_array(path, "models", 2 * MAX_FIR_TAPS)
    if models.ndim != 2 or models.shape[0] != 2:
        raise ValueError(f"{path}: models must have shape (2, L_id) [sprung, unsprung], got {models.shape}")
    if n_taps is not None and models.shape[1] != n_taps:
        raise ValueError(f"{path}: models have {models.shape[1]} taps but identification.n_taps is {n_taps}")
    if not np.all(np.isfinite(models)):
        raise ValueError(f"{path}: models contain non-finite values")
    return models


def load_controller(path: str | os.PathLike, n_taps: int | None = None) -> np.ndarray:
    """Controller ``weights`` ``(n_taps,)`` float64 [m/s per G] from an ``.npz`` (``controller.npz``
    of ``qcar rig``, ``best_controller.npz`` of a sweep); ``n_taps`` must match when given
    (``control.n_taps``). Same file rules as :func:`load_models`."""
    path = os.fspath(path)
    w = _load_npz_array(path, "weights", MAX_FIR_TAPS)
    if w.ndim != 1:
        raise ValueError(f"{path}: weights must have shape (n_taps,), got {w.shape}")
    if n_taps is not None and w.shape[0] != n_taps:
        raise ValueError(f"{path}: weights have {w.shape[0]} taps but control.n_taps is {n_taps}")
    if not np.all(np.isfinite(w)):
        raise ValueError(f"{path}: weights contain non-finite values")
    return w


def dump_controller(path: str | os.PathLike, weights) -> None:
    """Write controller ``weights`` ``(n_taps,)`` to an ``.npz`` atomically."""
    w = np.asarray(weights, dtype=float)
    if w.ndim != 1:
        raise ValueError(f"weights must have shape (n_taps,), got {w.shape}")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, weights=w)


def dump_models(path: str | os.PathLike, models) -> None:
    """Write ``models`` ``(2, L_id)`` to an ``.npz`` atomically."""
    models = np.asarray(models, dtype=float)
    if models.ndim != 2 or models.shape[0] != 2:
        raise ValueError(f"models must have shape (2, L_id) [sprung, unsprung], got {models.shape}")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, models=models)
