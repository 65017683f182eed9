"""Summarise a compile profile (tests/compile_profile.py): ``python .ci/compile_profile.py DIR [N]``.

Prints the suite's total trace / lower / XLA-compile seconds, the N tests with the most compile
time, and the function names compiled most often within one process.
"""

import json
import sys
from collections import defaultdict
from pathlib import Path


def main(argv: list[str]) -> int:
    if not argv:
        print("usage: python .ci/compile_profile.py PROFILE_DIR [N]", file=sys.stderr)
        return 2
    top = int(argv[1]) if len(argv) > 1 else 40
    tests: dict[str, dict] = {}
    names: dict[str, dict] = defaultdict(lambda: defaultdict(float))
    for path in sorted(Path(argv[0]).glob("*.json")):
        data = json.loads(path.read_text())
        tests.update(data["per_test"])
        for name, v in data["per_name"].items():
            for k, x in v.items():
                names[name][k] += x
    total = defaultdict(float)
    for v in tests.values():
        for k, x in v.items():
            total[k] += x
    print("suite: " + ", ".join(f"{k} {total[k + '_s']:.0f} s in {total[k + '_n']:.0f}" for k in ("trace", "lower", "compile")))
    cost = lambda v: v.get("trace_s", 0) + v.get("lower_s", 0) + v.get("compile_s", 0)  # noqa: E731
    print(f"\n{top} tests with the most trace+lower+compile seconds:")
    for node, v in sorted(tests.items(), key=lambda kv: -cost(kv[1]))[:top]:
        print(f"{cost(v):7.1f} s  {v.get('compile_n', 0):5.0f} compiles  {node}")
    print(f"\n{top} function names compiled most often (summed over processes):")
    for name, v in sorted(names.items(), key=lambda kv: -kv[1]["n"])[:top]:
        print(f"{v['n']:6.0f} x  {v['s']:7.1f} s  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
