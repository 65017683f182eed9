"""Small I/O helpers shared by every writer and reader: atomic files (temp file + rename),
bounded reads of files the user names."""

from __future__ import annotations

import contextlib
import json
import os
import stat
import tempfile


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path in the same folder; on success rename it onto ``path``.

    On an exception the temporary file is removed and ``path`` is left as it was, so a
    reader never sees a truncated file.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise


def write_text_atomic(path, text: str) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)


def write_json_atomic(path, obj, indent: int = 2) -> None:
    write_text_atomic(path, json.dumps(obj, indent=indent, sort_keys=False, default=_json_default) + "\n")


def short_repr(obj, limit: int = 80) -> str:
    """``repr(obj)`` cut to about ``limit`` characters, for error messages: a value the user
    gave (a 400-digit integer, a YAML alias bomb) is never printed whole."""
    import reprlib

    r = reprlib.Repr()
    r.maxstring = r.maxother = r.maxlong = limit
    r.maxlist = r.maxtuple = r.maxdict = r.maxset = 6
    r.maxlevel = 3
    try:
        text = r.repr(obj)
    except ValueError:  # an integer beyond Python's str conversion limit
        text = f"<an integer of about {obj.bit_length() * 0.30103:.0f} digits>" if isinstance(obj, int) else f"<{type(obj).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def read_bytes_bounded(path, max_bytes: int, label: str | None = None) -> bytes:
    """The bytes of a regular file of at most ``max_bytes``.

    ``label`` (default: the path) starts every message. A missing file raises
    ``FileNotFoundError``; a directory, device, FIFO or socket, an unreadable file or one larger
    than ``max_bytes`` raises ``ValueError`` — before anything is read, so ``/dev/zero`` or a
    huge file costs nothing.
    """
    path = os.fspath(path)
    label = path if label is None else label
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))  # a FIFO must not block the open
    except FileNotFoundError:
        raise FileNotFoundError(f"{label}: no such file") from None
    except OSError as exc:
        raise ValueError(f"{label}: cannot open: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = "a directory" if stat.S_ISDIR(st.st_mode) else "a device, FIFO or socket"
            raise ValueError(f"{label}: not a regular file ({kind})")
        if st.st_size > max_bytes:
            raise ValueError(f"{label}: {st.st_size} bytes is larger than the {max_bytes} bytes allowed")
        parts, left = [], max_bytes + 1
        while left > 0:
            part = os.read(fd, min(left, 1 << 20))
            if not part:
                break
            parts.append(part)
            left -= len(part)
        data = b"".join(parts)
    except OSError as exc:
        raise ValueError(f"{label}: cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if len(data) > max_bytes:
        raise ValueError(f"{label}: larger than the {max_bytes} bytes allowed")
    return data


def decode_text(data: bytes, label: str) -> str:
    """UTF-8 text (a leading byte-order mark is dropped); ``ValueError`` naming ``label`` and the
    first offending byte otherwise."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{label}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start})") from None


def read_text_bounded(path, max_bytes: int, label: str | None = None) -> str:
    """:func:`read_bytes_bounded` decoded as UTF-8 (:func:`decode_text`)."""
    label = os.fspath(path) if label is None else label
    return decode_text(read_bytes_bounded(path, max_bytes, label), label)


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
