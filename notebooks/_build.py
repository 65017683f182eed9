"""Build the notebooks from their reviewable sources.

The sources are plain Python files in the "percent" format (``notebooks/src/NN_name.py``):
``# %%`` starts a code cell (``# %% tags=["parameters"]`` tags it), ``# %% [markdown]`` a
Markdown cell whose lines are comments. They also run as ordinary scripts. This script writes
``notebooks/NN_name.ipynb`` (nbformat 4, no outputs, stable cell ids) from each source:

    python notebooks/_build.py           # (re)write every notebook
    python notebooks/_build.py --check   # exit 1 if a notebook differs from its source

Edit the source, then rebuild; ``tests/test_notebooks.py`` checks that they agree.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pathlib
import re
import sys

HERE = pathlib.Path(__file__).resolve().parent
SRC = HERE / "src"

_MARKER = re.compile(r"^# %%(?P<md> \[markdown\])?(?P<rest>.*)$")
_TAGS = re.compile(r"tags\s*=\s*(\[[^\]]*\])")


def sources() -> list[pathlib.Path]:
    """The notebook sources, in order."""
    return sorted(SRC.glob("[0-9][0-9]_*.py"))


def target(source: pathlib.Path) -> pathlib.Path:
    return HERE / (source.stem + ".ipynb")


def _strip_blank(lines: list[str]) -> list[str]:
    while lines and not lines[0].strip():
        lines = lines[1:]
    while lines and not lines[-1].strip():
        lines = lines[:-1]
    return lines


def parse(text: str) -> list[dict]:
    """Percent-format text → ``[{"cell_type", "source", "tags"}]`` (text before the first marker is dropped)."""
    cells: list[dict] = []
    for line in text.splitlines():
        m = _MARKER.match(line)
        if m:
            tags_m = _TAGS.search(m.group("rest"))
            tags = json.loads(tags_m.group(1)) if tags_m else []
            cells.append(
                {"cell_type": "markdown" if m.group("md") else "code", "lines": [], "tags": tags}
            )
        elif cells:
            cells[-1]["lines"].append(line)
    out = []
    for c in cells:
        lines = c["lines"]
        if c["cell_type"] == "markdown":
            bad = [ln for ln in lines if ln.strip() and not ln.startswith("#")]
            if bad:
                raise ValueError(f"markdown cell line is not a comment: {bad[0]!r}")
            lines = [ln[2:] if ln.startswith("# ") else ln[1:] for ln in lines]
        lines = _strip_blank(lines)
        if lines:
            out.append({"cell_type": c["cell_type"], "source": "\n".join(lines), "tags": c["tags"]})
    return out


def build(source: pathlib.Path) -> str:
    """The ``.ipynb`` JSON text for one source (deterministic: same source, same bytes)."""
    import nbformat
    from nbformat import v4

    nb = v4.new_notebook()
    nb.metadata = {
        "kernelspec": {
            "display_name": "Python 3 (ipykernel)",
            "language": "python",
            "name": "python3",
        },
        "language_info": {"name": "python"},
    }
    for i, c in enumerate(parse(source.read_text(encoding="utf-8"))):
        cell_id = hashlib.sha1(f"{source.stem}:{i}".encode()).hexdigest()[:8]
        if c["cell_type"] == "markdown":
            cell = v4.new_markdown_cell(c["source"], id=cell_id)
        else:
            cell = v4.new_code_cell(c["source"], id=cell_id)
        if c["tags"]:
            cell.metadata["tags"] = c["tags"]
        nb.cells.append(cell)
    nbformat.validate(nb)
    return nbformat.writes(nb, version=4) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--check", action="store_true", help="only check that the notebooks match their sources"
    )
    args = ap.parse_args(argv)
    stale = []
    for src in sources():
        text = build(src)
        dst = target(src)
        if args.check:
            if not dst.exists() or dst.read_text(encoding="utf-8") != text:
                stale.append(dst.name)
        else:
            from qcar_jax.common.io import write_text_atomic

            write_text_atomic(dst, text)
            print(f"wrote {dst.relative_to(HERE.parent)}")
    if stale:
        print("out of date (run python notebooks/_build.py): " + ", ".join(stale), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
