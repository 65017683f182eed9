"""Small I/O helpers shared by every reader and writer: atomic files (temp file + rename),
size-bounded reads of input files, alias-bounded YAML, staged output folders, and short
reprs for error messages. Pure python (no numpy, no JAX): the rig runner uses it too.
"""

from __future__ import annotations

import contextlib
import json
import os
import reprlib
import stat
import tempfile

# input files a user names: a YAML definition is a few kB; a recorded signal a few 100 MB at most
MAX_CONFIG_FILE_BYTES = 4 * 2**20
MAX_DATA_FILE_BYTES = 1 * 2**30
MAX_CSV_BYTES = 256 * 2**20  # a parsed CSV takes several times its size in memory
# YAML nodes after alias expansion (a "billion laughs" document is refused before it is built)
MAX_YAML_NODES = 1_000_000
SHORT_REPR_CHARS = 80


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path in the same folder; on success rename it onto ``path``.

    On an exception the temporary file is removed and ``path`` is left as it was, so a
    reader never sees a truncated file.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    try:
        fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    except OSError as exc:  # name the file the user asked for, not the hidden temporary one
        raise type(exc)(exc.errno, f"cannot write {path}: {exc.strerror}") from None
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
    write_text_atomic(path, json.dumps(obj, indent=indent, sort_keys=False, default=json_default) + "\n")


def read_bytes_bounded(path, max_bytes: int = MAX_CONFIG_FILE_BYTES, label: str | None = None, *,
                       what: str | None = None) -> bytes:
    """The bytes of a regular file of at most ``max_bytes``.

    ``label`` (default: ``"<what> <path>"``, or the path) starts every message. A missing file raises
    ``FileNotFoundError``; a directory, device, FIFO or socket, an unreadable file or one larger
    than ``max_bytes`` raises ``ValueError`` — before anything is read, so ``/dev/zero`` or a
    huge file costs nothing.
    """
    path = os.fspath(path)
    label = _label(path, label, what)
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


def _label(path, label: str | None, what: str | None) -> str:
    if label is not None:
        return label
    return os.fspath(path) if what is None else f"{what} {os.fspath(path)}"


def decode_text(data: bytes, label: str) -> str:
    """UTF-8 text (a leading byte-order mark is dropped); ``ValueError`` naming ``label`` and the
    first offending byte otherwise."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{label}: not UTF-8 text (byte {exc.start}: 0x{data[exc.start]:02x})") from None


def read_text_bounded(path, max_bytes: int = MAX_CONFIG_FILE_BYTES, label: str | None = None, *,
                      what: str | None = None) -> str:
    """:func:`read_bytes_bounded` decoded as UTF-8 (:func:`decode_text`)."""
    label = _label(path, label, what)
    return decode_text(read_bytes_bounded(path, max_bytes, label), label)


def json_default(o):
    """``json.dumps``' ``default``: numpy scalars and arrays as python numbers and lists."""
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# --------------------------------------------------------------------------- short reprs
_SHORT = reprlib.Repr()
_SHORT.maxlevel, _SHORT.maxtuple, _SHORT.maxlist, _SHORT.maxdict = 3, 4, 4, 4
_SHORT.maxset = _SHORT.maxfrozenset = _SHORT.maxdeque = _SHORT.maxarray = 4
_SHORT.maxstring, _SHORT.maxlong, _SHORT.maxother = SHORT_REPR_CHARS, 40, SHORT_REPR_CHARS


def short_repr(value, limit: int = SHORT_REPR_CHARS) -> str:
    """``repr(value)`` for an error message: nested containers and long strings elided
    (bounded work, whatever the value), cut to about ``limit`` characters."""
    try:
        text = _SHORT.repr(value)
    except Exception:  # noqa: BLE001 - a repr must never be the error
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def load_yaml_bounded(text: str, where: str, *, max_nodes: int = MAX_YAML_NODES):
    """``yaml.safe_load(text)``, refusing documents whose alias expansion exceeds ``max_nodes``
    nodes (or is recursive) before anything is constructed. Errors are one-line ``ValueError``
    messages starting with ``where`` (the file)."""
    import yaml

    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)(text)  # libyaml when installed: ~8x faster
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        try:
            n = _expanded_nodes(node, max_nodes)
        except _RecursiveAlias:
            raise ValueError(f"{where}: the YAML has a recursive alias (an anchor used inside itself)") from None
        if n > max_nodes:
            raise ValueError(f"{where}: the YAML expands to more than {max_nodes} nodes through its aliases (*name); "
                             "write the values out or use fewer aliases")
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        raise ValueError(f"{where}: not valid YAML: {' '.join(str(exc).split())[:300]}") from None
    except RecursionError:
        raise ValueError(f"{where}: the YAML is nested too deeply") from None
    except ValueError as exc:
        if str(exc).startswith(where):
            raise
        raise ValueError(f"{where}: not valid YAML: {str(exc)[:200]}") from None  # e.g. a 5000-digit integer
    finally:
        loader.dispose()


class _RecursiveAlias(Exception):
    pass


def _expanded_nodes(root, limit: int) -> int:
    """Nodes of the YAML graph counted as the tree its aliases expand to (capped above ``limit``)."""
    import yaml

    sizes: dict[int, int] = {}
    active: set[int] = set()

    def size(node) -> int:
        key = id(node)
        if key in sizes:
            return sizes[key]
        if key in active:
            raise _RecursiveAlias
        if isinstance(node, yaml.ScalarNode):
            return 1
        active.add(key)
        total = 1
        children = node.value if isinstance(node, yaml.SequenceNode) else [c for kv in node.value for c in kv]
        for child in children:
            total += size(child)
            if total > limit:
                break
        active.discard(key)
        sizes[key] = total = min(total, limit + 1)
        return total

    return size(root)


# --------------------------------------------------------------------------- staged output folders
@contextlib.contextmanager
def staged_outputs(out_dir, *, owned, last: str):
    """Write a run's outputs into a hidden folder inside ``out_dir``, then swap them in.

    Yields the staging folder; the caller writes every output file there. On success every
    file of ``out_dir`` that ``owned(name)`` says the command writes is removed (the previous
    run's ``last`` file first), then the new files are moved in, ``last`` (the file that marks
    a complete set, e.g. ``summary.json``) last of all. On an exception the staging folder is removed and
    ``out_dir`` is left as it was: old and new outputs are never mixed.
    """
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    for nm in os.listdir(out_dir):  # a killed earlier run's staging folder
        if nm.startswith(".outputs-") and nm.endswith(".tmp"):
            _remove_tree(os.path.join(out_dir, nm))
    stage = tempfile.mkdtemp(prefix=".outputs-", suffix=".tmp", dir=out_dir)
    try:
        yield stage
        new = sorted(os.listdir(stage), key=lambda nm: nm == last)
        stale = [nm for nm in os.listdir(out_dir) if owned(nm) and os.path.isfile(os.path.join(out_dir, nm))]
        for nm in sorted(stale, key=lambda nm: nm != last):  # the old completion mark goes first
            with contextlib.suppress(FileNotFoundError):
                os.remove(os.path.join(out_dir, nm))
        for nm in new:  # and the new one comes last
            os.replace(os.path.join(stage, nm), os.path.join(out_dir, nm))
    finally:
        _remove_tree(stage)


def _remove_tree(path: str) -> None:
    import shutil

    shutil.rmtree(path, ignore_errors=True)
