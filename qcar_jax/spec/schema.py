"""The settings schema kit (no JAX): one error type and one set of validators for every file
a user writes or a command exports (sweep files, ``best.yaml``, compare and tune files), and
for the commands' flags.

A validator ``v(value, path, ctx) -> normalised value`` checks one value and names it by its
full key ``path`` in every error (:class:`SpecError`); :class:`Section` checks a mapping's
keys ("did you mean" for typos) and fills defaults.

**One error-path syntax** (:func:`join_key`): mapping keys joined by dots, list indices in
brackets, a key that is not a plain name (it holds a dot, a bracket, a quote or a space, or
is empty) quoted in brackets; a command-line flag is named as written::

    control.mu_normalized
    id.excitation.filters[0].cutoff_hz
    parameters["control.delay"].values[1]
    cases[2].twr.frf_resolution_hz
    --stroke-mm

A sweep *setting path* (an axis key such as ``id.excitation.filters.0.cutoff_hz``, the sweep
file's own format) is shown in that syntax by :func:`setting_key`. An error may also name the
file it comes from (``SpecError.source``): ``sweeps/x.yaml: control.delay: must be ...``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import re
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from qcar_jax.common.io import did_you_mean, join_key, short_repr

__all__ = ["REQUIRED", "Bool", "Ctx", "Custom", "Filters", "List", "Number", "Section", "SpecError", "Str", "V", "did_you_mean",
           "join_key", "key_path", "setting_key", "setting_parts", "split_key", "type_name"]


class SpecError(ValueError):
    """Bad settings input: ``path`` is the full key of the offending value (:func:`join_key`'s
    syntax; "" for the whole document), ``detail`` what is wrong with it, ``source`` the file
    (or None). ``str()`` is ``"source: path: detail"`` (the parts that are given)."""

    def __init__(self, path: str, message: str, *, source: str | None = None):
        path = str(path)
        if len(path) > 200:  # a key can be any string of the file
            path = path[:197] + "..."
        if len(message) > 2000:
            message = message[:1997] + "..."
        self.path, self.detail, self.source = path, message, source
        text = f"{path}: {message}" if path else message
        super().__init__(f"{source}: {text}" if source else text)

    def in_file(self, source: str) -> SpecError:
        """This error naming the file ``source`` (itself when it names a file already)."""
        if self.source is not None:
            return self
        return SpecError(self.path, self.detail, source=source)


def key_path(*keys) -> str:
    """:func:`join_key` over ``keys``: ``key_path("id", "excitation", "filters", 0)`` ->
    ``'id.excitation.filters[0]'``."""
    out = ""
    for k in keys:
        out = join_key(out, k)
    return out


_KEY_TOKEN = re.compile(r'\.?([^.\[\]"\'\s]+)|\[(\d+)\]|\[("(?:[^"\\]|\\.)*")\]')


def split_key(path: str) -> list | None:
    """The keys and list indices of an error path (the inverse of :func:`key_path`):
    ``'cases[0].twr["a.b"]'`` -> ``["cases", 0, "twr", "a.b"]``; None when ``path`` is not in
    that syntax (a truncated path, a non-string YAML key)."""
    out: list = []
    pos = 0
    while pos < len(path):
        m = _KEY_TOKEN.match(path, pos)
        if m is None or (pos == 0 and path.startswith(".")) or (pos > 0 and m.group(1) is not None and path[pos] != "."):
            return None
        name, index, quoted = m.groups()
        out.append(name if name is not None else int(index) if index is not None else json.loads(quoted))
        pos = m.end()
    return out


_SETTING_PART = re.compile(r"([^.\[\]]*)((?:\[\d+\])*)")


def setting_parts(path: str) -> list:
    """A sweep setting path -> its keys and list indices: ``"id.excitation.filters.0.cutoff_hz"``
    (the sweep file's form) or ``"id.excitation.filters[0].cutoff_hz"`` ->
    ``["id", "excitation", "filters", 0, "cutoff_hz"]``."""
    out: list = []
    for part in str(path).split("."):
        m = _SETTING_PART.fullmatch(part)
        if m is None or (m.group(2) and not m.group(1)):
            out.append(int(part) if part.isdigit() else part)
            continue
        name, idx = m.group(1), m.group(2)
        out.append(int(name) if name.isdigit() else name)
        out += [int(i) for i in re.findall(r"\d+", idx)]
    return out


def setting_key(path: str) -> str:
    """A sweep setting path in the error-path syntax: ``"id.excitation.filters.0.cutoff_hz"`` ->
    ``'id.excitation.filters[0].cutoff_hz'`` (an axis *key* of ``parameters:`` is named as
    written instead: ``parameters["id.excitation.filters.0.cutoff_hz"]``)."""
    return key_path(*setting_parts(path))


# --------------------------------------------------------------------------- validators
REQUIRED = object()


@dataclasses.dataclass
class Ctx:
    """What validators need beyond the value: the sweep file's folder, the sample rate, and the
    plant preset a sweep's sections are read for (``plant.preset``; None: not a sweep's)."""

    base_dir: str = "."
    fs: float = 1000.0
    preset: str | None = None


class V:
    """A validator: ``v(value, path, ctx) -> normalised value``; ``default`` or REQUIRED."""

    default: Any = REQUIRED
    sweepable: bool = True

    def __call__(self, value, path: str, ctx: Ctx):  # pragma: no cover - interface
        raise NotImplementedError


def type_name(value) -> str:
    return "null" if value is None else type(value).__name__


class Number(V):
    def __init__(self, default=REQUIRED, *, integer=False, gt=None, ge=None, le=None, nullable=False,
                 sweepable=True, unit=""):
        self.default, self.integer, self.gt, self.ge, self.le = default, integer, gt, ge, le
        self.nullable, self.sweepable, self.unit = nullable, sweepable, unit

    def describe(self) -> str:
        s = "an integer" if self.integer else "a number"
        if self.gt is not None:
            s += f" > {self.gt:g}"
        if self.ge is not None:
            s += f" >= {self.ge:g}"
        if self.le is not None:
            s += f"{' and' if self.gt is not None or self.ge is not None else ''} <= {self.le:g}"
        if self.nullable:
            s += " or null"
        return s

    def __call__(self, value, path, ctx):
        if value is None and self.nullable:
            return None
        if isinstance(value, str):  # YAML 1.1 reads 1e-3 as a string
            try:
                value = float(value)
            except ValueError:
                raise SpecError(path, f"must be {self.describe()}, got the string {short_repr(value)}") from None
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise SpecError(path, f"must be {self.describe()}, got {type_name(value)} {short_repr(value)}")
        if isinstance(value, int) and abs(value) > 2**63:
            raise SpecError(path, f"must be {self.describe()}, got an integer of {value.bit_length()} bits")
        if not math.isfinite(float(value)):
            raise SpecError(path, f"must be {self.describe()}, got {short_repr(value)}")
        if self.integer:
            if float(value) != int(value):
                raise SpecError(path, f"must be {self.describe()}, got {short_repr(value)}")
            value = int(value)
        else:
            value = float(value)
        if (self.gt is not None and not value > self.gt) or (self.ge is not None and not value >= self.ge) or (
            self.le is not None and not value <= self.le
        ):
            raise SpecError(path, f"must be {self.describe()}, got {short_repr(value)}")
        return value


class Bool(V):
    def __init__(self, default=REQUIRED, sweepable=True):
        self.default, self.sweepable = default, sweepable

    def __call__(self, value, path, ctx):
        if not isinstance(value, bool):
            raise SpecError(path, f"must be true or false, got {type_name(value)} {short_repr(value)}")
        return value


class Str(V):
    def __init__(self, default=REQUIRED, *, choices=None, pattern=None, sweepable=True, nullable=False):
        self.default, self.choices, self.pattern = default, choices, pattern
        self.sweepable, self.nullable = sweepable, nullable

    def __call__(self, value, path, ctx):
        if value is None and self.nullable:
            return None
        if not isinstance(value, str):
            allowed = f"one of {list(self.choices)}" if self.choices else "a string"
            raise SpecError(path, f"must be {allowed}, got {type_name(value)} {short_repr(value)}")
        if self.choices is not None and value not in self.choices:
            raise SpecError(path, f"must be one of {list(self.choices)}, got {short_repr(value)}{did_you_mean(value, self.choices)}")
        if self.pattern is not None and not re.fullmatch(self.pattern, value):
            raise SpecError(path, f"must match {self.pattern} (letters, digits, - _ .), got {short_repr(value)}")
        return value


class Section(V):
    """A mapping with known keys: unknown keys are errors with a "did you mean"."""

    def __init__(self, fields: dict[str, V], *, nullable=False, sweepable=True, check=None):
        self.fields, self.nullable, self.sweepable, self.check = fields, nullable, sweepable, check
        self.default = None if nullable else {}

    def __call__(self, value, path, ctx):
        if value is None:
            if self.nullable:
                return None
            value = {}
        if not isinstance(value, Mapping):
            raise SpecError(path, f"must be a mapping with keys {list(self.fields)}, got {type_name(value)} {short_repr(value)}")
        out = {}
        for key in value:
            if key not in self.fields:
                raise SpecError(join_key(path, key), f"unknown key{did_you_mean(key, self.fields)}; allowed: {list(self.fields)}")
        for key, v in self.fields.items():
            p = join_key(path, key)
            if key in value:
                out[key] = v(value[key], p, ctx)
            elif v.default is REQUIRED:
                raise SpecError(p, "missing (required)")
            elif isinstance(v, Section) and v.default is not None:
                out[key] = v({}, p, ctx)
            else:
                out[key] = copy.deepcopy(v.default)
        if self.check is not None:
            self.check(out, value, path, ctx)
        return out


class Custom(V):
    def __init__(self, fn: Callable, default=REQUIRED, sweepable=True):
        self.fn, self.default, self.sweepable = fn, default, sweepable

    def __call__(self, value, path, ctx):
        return self.fn(value, path, ctx)


class List(V):
    """A list whose entries ``item`` checks (each named ``path[i]``), of ``min_len`` to
    ``max_len`` entries; ``what`` describes an entry in the error ("numbers", "filter specs")."""

    def __init__(self, item: V, default=REQUIRED, *, min_len=1, max_len=None, nullable=False, sweepable=True,
                 what="values"):
        self.item, self.default, self.min_len, self.max_len = item, default, min_len, max_len
        self.nullable, self.sweepable, self.what = nullable, sweepable, what

    def __call__(self, value, path, ctx):
        if value is None and self.nullable:
            return None
        if not isinstance(value, list) or len(value) < self.min_len:
            size = "a non-empty list" if self.min_len == 1 else f"a list of at least {self.min_len}" if self.min_len else "a list"
            raise SpecError(path, f"must be {size} of {self.what}{' or null' if self.nullable else ''}, "
                                  f"got {type_name(value)} {short_repr(value)}")
        if self.max_len is not None and len(value) > self.max_len:
            raise SpecError(path, f"has {len(value)} entries, more than the {self.max_len} allowed")
        return [self.item(v, join_key(path, i), ctx) for i, v in enumerate(value)]


class Filters(V):
    """A cascade of Butterworth filters: a list of ``{order, cutoff_hz, btype: low | high}``
    sections (``cutoff_hz`` below fs/2 = ``ctx.fs / 2``), ``min_len`` to ``max_sections`` of
    them, each of order at most ``max_order`` (None: unbounded); ``nullable``: or null.

    Returns the sections with ``btype`` filled in (``fill_btype=False``: left absent where not
    given — absent means low), or (``as_given``) copies of the sections as written, for settings
    a command echoes into its output files unchanged.
    """

    def __init__(self, default=REQUIRED, *, min_len=1, max_order=None, max_sections=None, fill_btype=True,
                 nullable=False, as_given=False, sweepable=True):
        self.default, self.min_len, self.max_order, self.max_sections = default, min_len, max_order, max_sections
        self.fill_btype, self.nullable, self.as_given, self.sweepable = fill_btype, nullable, as_given, sweepable
        self.spec = Section({
            "order": Number(integer=True, ge=1, le=max_order),
            "cutoff_hz": Number(gt=0, unit="Hz"),
            "btype": Str("low" if fill_btype else None, choices=("low", "high"), nullable=not fill_btype),
        })

    def __call__(self, value, path, ctx):
        if value is None and self.nullable:
            return None
        if not isinstance(value, list) or len(value) < self.min_len:
            size = "a non-empty list" if self.min_len else "a list"
            raise SpecError(path, f"must be {size} of filter specs {{order, cutoff_hz, btype}}"
                                  f"{' or null' if self.nullable else ''}, got {short_repr(value)}")
        if self.max_sections is not None and len(value) > self.max_sections:
            raise SpecError(path, f"at most {self.max_sections} filter sections, got {len(value)}")
        out = []
        for i, f in enumerate(value):
            where = join_key(path, i)
            s = self.spec(f, where, ctx)
            if not s["cutoff_hz"] < ctx.fs / 2:
                raise SpecError(join_key(where, "cutoff_hz"), f"must be below fs/2 = {ctx.fs / 2:g} Hz, got {s['cutoff_hz']:g}")
            if s["btype"] is None:
                del s["btype"]
            out.append(dict(f) if self.as_given else s)
        return out
