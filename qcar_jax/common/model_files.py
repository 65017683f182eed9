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

__all__ = ["MAX_FIR_TAPS", "MAX_MODELS_BYTES", "MODELS_FILE", "MULTI_CONTROLLER_FILE", "dump_controller", "dump_models",
           "dump_multi_controller", "dump_multi_models", "load_controller", "load_models", "load_multi_controller",
           "load_multi_models"]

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


def _fir_shape_error(path_prefix: str, key: str, shape: tuple, rows: int | None) -> str | None:
    """Why an array ``key`` of ``shape`` is not FIRs of ``rows`` paths (``(rows, L)``; None: one
    ``(L,)`` filter), or None when it is."""
    if rows is None:
        return None if len(shape) == 1 else f"{path_prefix}{key} must have shape (n_taps,), got {shape}"
    if len(shape) == 2 and shape[0] == rows:
        return None
    return f"{path_prefix}{key} must have shape ({rows}, L_id) [sprung, unsprung], got {shape}"


def _load_fir(path, key: str, rows: int | None, n_taps: int | None, taps_setting: str) -> np.ndarray:
    """FIR array ``key`` of an ``.npz`` (:func:`_fir_shape_error`'s shapes), finite, its length
    ``n_taps`` when given (``taps_setting`` names the setting in the error)."""
    path = os.fspath(path)
    a = _load_npz_array(path, key, (rows or 1) * MAX_FIR_TAPS)
    why = _fir_shape_error(f"{path}: ", key, a.shape, rows)
    if why is not None:
        raise ValueError(why)
    if n_taps is not None and a.shape[-1] != n_taps:
        raise ValueError(f"{path}: {key} have {a.shape[-1]} taps but {taps_setting} is {n_taps}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{path}: {key} contain non-finite values")
    return a


def _dump_fir(path, key: str, values, rows: int | None) -> None:
    """Write FIR array ``values`` as ``key`` of an ``.npz`` atomically (shape checked first)."""
    a = np.asarray(values, dtype=float)
    why = _fir_shape_error("", key, a.shape, rows)
    if why is not None:
        raise ValueError(why)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **{key: a})


def load_models(path: str | os.PathLike, n_taps: int | None = None) -> np.ndarray:
    """``models`` ``(2, L_id)`` float64 [sprung, unsprung] from an ``.npz``.

    ``n_taps``: when given, the length must match (``identification.n_taps``). The file must be
    a regular file of at most ``MAX_MODELS_BYTES``; arrays are loaded with
    ``allow_pickle=False`` (an object array is an error naming the key and the file).
    """
    return _load_fir(path, "models", 2, n_taps, "identification.n_taps")


def load_controller(path: str | os.PathLike, n_taps: int | None = None) -> np.ndarray:
    """Controller ``weights`` ``(n_taps,)`` float64 [m/s per G] from an ``.npz`` (``controller.npz``
    of ``qcar rig``, ``best_controller.npz`` of a sweep); ``n_taps`` must match when given
    (``control.n_taps``). Same file rules as :func:`load_models`."""
    return _load_fir(path, "weights", None, n_taps, "control.n_taps")


def dump_controller(path: str | os.PathLike, weights) -> None:
    """Write controller ``weights`` ``(n_taps,)`` to an ``.npz`` atomically."""
    _dump_fir(path, "weights", weights, None)


def dump_models(path: str | os.PathLike, models) -> None:
    """Write ``models`` ``(2, L_id)`` to an ``.npz`` atomically."""
    _dump_fir(path, "models", models, 2)


# --------------------------------------------------------------------------- multi-channel (the full car, issue #19)
MULTI_CONTROLLER_FILE = "best_controller.npz"  # beside a multi-channel best.yaml (control.init: file)


def _load_names(path, key: str, n: int) -> tuple[str, ...]:
    """String array ``key`` ``(n,)`` of an ``.npz`` (no pickles) as a tuple of names."""
    import zipfile

    data = read_bytes_bounded(os.fspath(path), MAX_MODELS_BYTES)
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            if key not in z.files:
                raise ValueError(f"{path}: no array {key!r} (found {short_repr(z.files)})")
            raw = z[key]
    except (OSError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable .npz file: {short_repr(str(exc), 120)}") from None
    except ValueError as exc:
        if "allow_pickle" in str(exc):
            raise ValueError(f"{path}: array {key!r} is an object array (pickled Python objects are not loaded)") from None
        raise
    if raw.dtype.kind != "U" or raw.shape != (n,):
        raise ValueError(f"{path}: {key} must be {n} channel names (a string array), got dtype {raw.dtype}, shape {raw.shape}")
    return tuple(str(x) for x in raw)


def load_multi_models(path: str | os.PathLike, measurements, commands, n_taps: int | None = None) -> np.ndarray:
    """``models`` ``(n_meas, n_cmd, L)`` float64 from a multi-channel ``best_models.npz``; its
    ``names`` (measurement channels) and ``commands`` (actuators) must equal those given (the
    settings' ``channels``), its length ``n_taps`` when given (``identification.n_taps``)."""
    path = os.fspath(path)
    measurements, commands = tuple(measurements), tuple(commands)
    shape = (len(measurements), len(commands))
    a = _load_npz_array(path, "models", shape[0] * shape[1] * MAX_FIR_TAPS)
    if a.ndim != 3 or a.shape[:2] != shape or a.shape[2] < 1:
        raise ValueError(f"{path}: models must have shape ({shape[0]}, {shape[1]}, L) (measurement, command, tap), got {a.shape}")
    if n_taps is not None and a.shape[2] != n_taps:
        raise ValueError(f"{path}: models have {a.shape[2]} taps but identification.n_taps is {n_taps}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{path}: models contain non-finite values")
    for key, want in (("names", measurements), ("commands", commands)):
        got = _load_names(path, key, len(want))
        if got != want:
            raise ValueError(f"{path}: {key} {list(got)} differ from the settings' channels {list(want)}")
    return a


def dump_multi_models(path: str | os.PathLike, models, measurements, commands) -> None:
    """Write ``models (n_meas, n_cmd, L)`` with the channel ``names`` and ``commands`` atomically."""
    a = np.asarray(models, dtype=float)
    measurements, commands = tuple(measurements), tuple(commands)
    if a.ndim != 3 or a.shape[:2] != (len(measurements), len(commands)):
        raise ValueError(f"models must have shape ({len(measurements)}, {len(commands)}, L), got {a.shape}")
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, models=a, names=np.array(measurements, dtype=str), commands=np.array(commands, dtype=str))


def load_multi_controller(path: str | os.PathLike, shape: tuple) -> np.ndarray:
    """Controller ``weights`` ``(n_act, n_ref, n_taps)`` [m/s per G] of a multi-channel rig
    (``shape`` must match: control.n_taps, the references, the commands)."""
    path = os.fspath(path)
    a = _load_npz_array(path, "weights", int(np.prod(shape)))
    if a.shape != tuple(shape):
        raise ValueError(f"{path}: weights must have shape {tuple(shape)} (command, reference, tap), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{path}: weights contain non-finite values")
    return a


def dump_multi_controller(path: str | os.PathLike, weights) -> None:
    """Write a multi-channel controller ``weights (n_act, n_ref, n_taps)`` atomically."""
    a = np.asarray(weights, dtype=float)
    if a.ndim != 3:
        raise ValueError(f"weights must have shape (n_act, n_ref, n_taps), got {a.shape}")
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, weights=a)
