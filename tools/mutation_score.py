"""Mutation score of the last ``mutmut run`` (``make mutate``), from mutmut's own result files.

Prints killed, survived, timed out and untested mutants per module and overall, the score
(killed and timed out over all mutants that some test ran), and every survivor's name
(``mutmut show NAME`` prints its diff).
"""

from __future__ import annotations

import json
import sys
from collections import Counter, defaultdict
from pathlib import Path

from mutmut.stats import status_by_exit_code


def main(root: str = "mutants") -> int:
    metas = sorted(Path(root).rglob("*.py.meta"))
    if not metas:
        print(f"no mutmut results under {root}/: run `make mutate`", file=sys.stderr)
        return 1
    per_module: dict[str, Counter[str]] = defaultdict(Counter)
    survivors: list[str] = []
    for meta in metas:
        module = str(meta.relative_to(root))[: -len(".meta")]
        for name, code in json.loads(meta.read_text())["exit_code_by_key"].items():
            kind = status_by_exit_code[code]
            if kind == "survived":
                survivors.append(name)
            per_module[module][kind] += 1
    total: Counter[str] = Counter()
    print(f"{'module':40} {'killed':>7} {'survived':>8} {'timeout':>7} {'no tests':>8} {'score':>6}")
    for module, c in per_module.items():
        total.update(c)
        tested = c["killed"] + c["survived"] + c["timeout"]
        score = (c["killed"] + c["timeout"]) / tested if tested else float("nan")
        print(f"{module:40} {c['killed']:7d} {c['survived']:8d} {c['timeout']:7d} {c['no tests']:8d} {score:6.1%}")
    tested = total["killed"] + total["survived"] + total["timeout"]
    score = (total["killed"] + total["timeout"]) / tested if tested else float("nan")
    print(f"{'all':40} {total['killed']:7d} {total['survived']:8d} {total['timeout']:7d} {total['no tests']:8d} "
          f"{score:6.1%}")
    other = {k: v for k, v in total.items() if k not in ("killed", "survived", "timeout", "no tests")}
    if other:
        print(f"other outcomes: {other}")
    print(f"\nsurvivors ({len(survivors)}):")
    for name in survivors:
        print(f"  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
