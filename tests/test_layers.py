"""The package's architecture, checked from its source (ast, no imports run).

Layers, lowest first; a module may import from its own package or from a lower layer only:

  common (no JAX) ← spec (no JAX) ← core (plant, signals, lms, fxlms, fxlms_multi, metrics, twr, checks, types) ← kernels
  ← sim ← sweep ← tune, studies ← cli;  rig (no JAX) ← cli, with rig importing only common, spec.

Also: no import cycles between modules (lazy imports inside functions included), no module
importing another module's private (``_``) names, and the no-JAX layers never import JAX.
"""

from __future__ import annotations

import ast
import functools
import pathlib

import pytest

PKG = pathlib.Path(__file__).resolve().parents[1] / "qcar_jax"
CORE = {"plant", "signals", "lms", "lms_multi", "fxlms", "fxlms_multi", "metrics", "twr", "twr_multi", "checks", "types"}
RANK = {"common": 0, "spec": 1, "core": 2, "rig": 2, "kernels": 3, "sim": 4, "sweep": 5, "tune": 6, "studies": 6, "cli": 7}
NO_JAX = {"common", "spec", "rig"}


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        rel = p.relative_to(PKG.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


MODULES = _modules()


def layer(mod: str) -> str:
    parts = mod.split(".")
    if len(parts) == 1:
        return "root"
    return "core" if parts[1] in CORE else parts[1]


@functools.cache
def _nodes(path: pathlib.Path) -> tuple[ast.AST, ...]:
    """Every node of one source file (parsed and walked once for all the checks)."""
    return tuple(ast.walk(ast.parse(path.read_text())))


def _resolve(name: str) -> str | None:
    """The package module a dotted import name refers to (longest known prefix)."""
    parts = name.split(".")
    while parts:
        if ".".join(parts) in MODULES:
            return ".".join(parts)
        parts.pop()
    return None


def imports_of(mod: str) -> list[tuple[str, str | None, int]]:
    """(imported module, imported name or None, line) for every qcar_jax import in ``mod``."""
    nodes = _nodes(MODULES[mod])
    out = []
    for node in nodes:
        if isinstance(node, ast.Import):
            out += [(_resolve(a.name), None, node.lineno) for a in node.names if a.name.startswith("qcar_jax")]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("qcar_jax") and node.level == 0:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                if sub in MODULES:
                    out.append((sub, None, node.lineno))
                else:
                    out.append((_resolve(node.module), a.name, node.lineno))
    return [(m, n, line) for m, n, line in out if m is not None]


def test_every_module_is_in_a_known_layer():
    unknown = sorted(m for m in MODULES if layer(m) not in RANK and layer(m) != "root")
    assert not unknown, f"modules outside the layers {sorted(RANK)}: {unknown}"


def test_imports_flow_down_the_layers():
    bad = []
    for mod in MODULES:
        src = layer(mod)
        if src == "root":
            continue
        for dst_mod, _, line in imports_of(mod):
            dst = layer(dst_mod)
            if dst == "root" or dst == src:
                continue
            if RANK[dst] >= RANK[src] or (src == "rig" and dst not in ("common", "spec")):
                bad.append(f"{mod}:{line} ({src}) imports {dst_mod} ({dst})")
    assert not bad, "upward or sideways imports:\n" + "\n".join(bad)


def test_no_private_names_across_modules():
    bad = []
    for mod in MODULES:
        for dst_mod, name, line in imports_of(mod):
            if name and name.startswith("_") and not name.startswith("__") and dst_mod != mod:
                bad.append(f"{mod}:{line} imports {dst_mod}.{name}")
        nodes = _nodes(MODULES[mod])
        aliases = {}
        for node in nodes:
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("qcar_jax"):
                for a in node.names:
                    if f"{node.module}.{a.name}" in MODULES:
                        aliases[a.asname or a.name] = f"{node.module}.{a.name}"
        for node in nodes:
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                    and node.attr.startswith("_") and not node.attr.startswith("__") and aliases[node.value.id] != mod):
                bad.append(f"{mod}:{node.lineno} uses {aliases[node.value.id]}.{node.attr}")
    assert not bad, "private names used across modules:\n" + "\n".join(sorted(set(bad)))


def test_no_import_cycles():
    graph = {m: {d for d, _, _ in imports_of(m) if d != m and not m.startswith(d + ".") and d != "qcar_jax"} for m in MODULES}
    index, low, stack, on, sccs, counter = {}, {}, [], set(), [], [0]

    def strong(v):  # Tarjan
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                sccs.append(sorted(comp))

    for v in graph:
        if v not in index:
            strong(v)
    assert not sccs, f"import cycles: {sccs}"


@pytest.mark.parametrize("name", sorted(NO_JAX))
def test_no_jax_layers_never_import_jax(name):
    bad = []
    for mod, path in MODULES.items():
        if layer(mod) != name:
            continue
        for node in _nodes(path):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            bad += [f"{mod}:{node.lineno} imports {n}" for n in names if n.split(".")[0] in ("jax", "optax", "jaxlib")]
    assert not bad, "\n".join(bad)
