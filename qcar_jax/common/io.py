"""Small I/O helpers shared by every reader and writer: atomic files (temp file + rename),
size-bounded reads of input files, alias-bounded YAML without duplicate keys, staged output
folders, and the pieces of error messages (short reprs, the key-path syntax
:func:`join_key`). Pure python (no numpy, no JAX): the rig runner uses it too.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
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


def strict_json(obj):
    """``obj`` with numpy arrays/scalars as python values and inf/nan as None (strict JSON), recursively."""
    import numpy as np

    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return strict_json(obj.tolist())
    if isinstance(obj, np.generic):
        return strict_json(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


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


# --------------------------------------------------------------------------- key paths
def did_you_mean(word: str, options) -> str:
    """``" (did you mean 'x'?)"`` for the option closest to a misspelt ``word``, else ``""``."""
    import difflib

    if not isinstance(word, str) or len(word) > 100:
        return ""
    close = difflib.get_close_matches(str(word), [str(o) for o in options], n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


_PLAIN_KEY = re.compile(r"[^.\[\]\"'\s]+")


def join_key(path: str, key) -> str:
    """The path of ``key`` inside ``path``, in the one error-path syntax of every settings
    error (``qcar_jax.spec.schema``): ``a.b`` for a plain name, ``a[0]`` for a list index,
    ``a["b.c"]`` for a key holding a dot (or a bracket, a quote, a space, or empty), ``a[null]``
    for a YAML key that is not a string."""
    if isinstance(key, str):
        if _PLAIN_KEY.fullmatch(key):
            return f"{path}.{key}" if path else key
        if len(key) > 200:
            key = key[:197] + "..."
        return f"{path}[{json.dumps(key, ensure_ascii=False)}]"
    if isinstance(key, int) and not isinstance(key, bool):
        return f"{path}[{key}]"
    text = "null" if key is None else "true" if key is True else "false" if key is False else short_repr(key, 60)
    return f"{path}[{text}]"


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
        _refuse_duplicate_keys(node, loader, where)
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


def _refuse_duplicate_keys(root, loader, where: str) -> None:
    """``ValueError`` ``"<where>: line N: duplicate key 'x' (first at line M)"`` (with the key's
    full path when it is nested: ``... duplicate key 'delay' at control.delay ...``) when a
    mapping of the document gives a key twice: YAML would keep the last one silently. A merge
    (``<<: *base``) may still be overridden. Each node is visited once (aliases share it)."""
    import yaml

    scalar = yaml.ScalarNode
    seen: set[int] = set()
    stack = [(root, "")]
    while stack:
        node, path = stack.pop()
        if id(node) in seen or isinstance(node, yaml.ScalarNode):
            continue
        seen.add(id(node))
        if isinstance(node, yaml.SequenceNode):
            nested = [(child, join_key(path, i)) for i, child in enumerate(node.value) if type(child) is not scalar]
            stack.extend(reversed(nested))
            continue
        first: dict = {}
        children = []
        for key_node, value_node in node.value:
            if not isinstance(key_node, yaml.ScalarNode) or key_node.tag == "tag:yaml.org,2002:merge":
                children.append((value_node, path))
                continue
            key = _scalar_key(loader, key_node)
            child_path = join_key(path, key)
            line = key_node.start_mark.line + 1
            if key in first:
                at = f" at {child_path}" if path else ""
                raise ValueError(f"{where}: line {line}: duplicate key {short_repr(key)}{at} (first at line {first[key]})")
            first[key] = line
            if not isinstance(value_node, yaml.ScalarNode):
                children.append((value_node, child_path))
        stack.extend(reversed(children))


def _scalar_key(loader, key_node):
    """The value a mapping key constructs to (``1`` and ``0x1`` are the same key), falling back
    on its text."""
    try:
        key = loader.construct_object(key_node)
        hash(key)
    except Exception:  # noqa: BLE001 - an unusual key is compared by its text
        return (key_node.tag, key_node.value)
    return key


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
