"""Per-file test cost for the suite's scheduling order (tests/file_costs.json).

Usage: ``pytest --durations=0 -q > LOG; python .ci/file_costs.py LOG``. Sums the setup, call and
teardown seconds each test file took and writes tests/file_costs.json, which tests/conftest.py uses
to start the heaviest files first (xdist's ``--dist loadfile`` hands files out in collection order,
so a heavy file collected last would run alone at the end).
"""

import json
import re
import sys
from collections import defaultdict
from pathlib import Path

LINE = re.compile(r"^\s*([0-9.]+)s\s+(setup|call|teardown)\s+(\S+?\.py)::")


def file_costs(log_text: str) -> dict[str, float]:
    costs: dict[str, float] = defaultdict(float)
    for line in log_text.splitlines():
        m = LINE.match(line)
        if m:
            costs[m.group(3)] += float(m.group(1))
    return {k: round(v, 1) for k, v in sorted(costs.items(), key=lambda kv: -kv[1])}


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python .ci/file_costs.py PYTEST_DURATIONS_LOG", file=sys.stderr)
        return 2
    costs = file_costs(Path(argv[0]).read_text())
    if not costs:
        print(f"{argv[0]}: no '--durations=0' lines found", file=sys.stderr)
        return 2
    out = Path(__file__).resolve().parents[1] / "tests" / "file_costs.json"
    out.write_text(json.dumps(costs, indent=1) + "\n")
    print(f"wrote {out.name}: {len(costs)} files, {sum(costs.values()):.0f} s in all")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
