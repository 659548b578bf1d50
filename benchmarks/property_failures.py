"""The property test's checks (``tests/test_solver_properties.py``) on seeded examples, with
every failure listed and sorted by cause: ``python -m benchmarks.property_failures [count]
[first] [--verbose]``.

The examples come from the test's own ``scenario`` with parameters drawn here from a seeded
generator (example i from seed (SEED, i)): the same distribution as the hypothesis strategy,
without its stop at the first failure. For each of ``solve``, the Localizer fed the frames in
sequence and ``solve_batch``, an exception or a node with flags 0 whose error exceeds
max(0.3 m, 6x its CRLB) is a failure; its cause is guessed from the truth:

- ``raise``: the path raised;
- ``side``: the whole frame is the truth's mirror image across the side line (the
  ``positive_y`` node within noise of it);
- ``fold``: the failing nodes are the truth reflected across the line of two nodes;
- ``faults-N``: the frame has N >= 1 gross range corruptions (and neither of the above);
- ``other``.
"""

from __future__ import annotations

import sys
import time
import traceback
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.test_solver_properties import (  # noqa: E402
    frames_of,
    gross_errors,
    scenario,
    used_edges,
)
from uwb2mav.solver.batch import solve_batch  # noqa: E402
from uwb2mav.solver.localization import Localizer, solve  # noqa: E402

SEED = 13


def draw(index: int) -> dict:
    rng = np.random.default_rng((SEED, index))
    return scenario(int(rng.integers(3, 17)), int(rng.integers(0, 2**32)), float(rng.uniform(0.25, 1.0)),
                    int(rng.choice([0, 0, 1, 2, 3, 4])), int(rng.integers(1, 6)), float(rng.choice([0.0, 0.05, 0.15])),
                    bool(rng.integers(2)))


def _reflect(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = (b - a) / np.linalg.norm(b - a)
    rel = p - a
    return a + 2 * (rel @ d)[..., None] * d - rel


def _cause(positions: np.ndarray, bad: np.ndarray, limit: np.ndarray, truth: np.ndarray, frame: dict,
           line: tuple | None) -> str:
    located = np.isfinite(positions).all(axis=1)
    if line is not None:
        a, b = truth[line[0]], truth[line[1]]
        if np.linalg.norm(b - a) > 0:
            there = _reflect(truth[located], a, b)
            if (np.hypot(*(positions[located] - there).T) < 0.3).all():
                return "side"
    n = len(truth)
    for i in range(n):
        for j in range(i + 1, n):
            a, b = truth[i], truth[j]
            if np.linalg.norm(b - a) < 1e-6:
                continue
            there = _reflect(truth[bad], a, b)
            if (np.hypot(*(positions[bad] - there).T) < limit).all():
                return "fold"
    faults = sum(1 for (i, j), d in frame.items()
                 if np.isfinite(d) and 0 < d <= 300 and abs(d - np.linalg.norm(truth[i] - truth[j])) > 0.3)
    return f"faults-{faults}" if faults else "other"


def run(index: int) -> list[tuple[str, str, str]]:
    """(path, cause, detail) of every failure of example ``index``."""
    sc = draw(index)
    frames, truth, fixed, gauge, line = frames_of(sc)
    n = sc["n"]
    origin, x_axis, positive_y = sc["gauge"]
    same = sc["same_side"]
    if not same:
        line = None
    side_line = line
    if side_line is None and not fixed:
        side_line = (gauge[0], gauge[1])
    out = []

    def check(path: str, k: int, positions: np.ndarray, flags: np.ndarray, used: tuple) -> None:
        bad, err, limit = gross_errors(positions, flags, used, truth, gauge, fixed, line)
        if len(bad):
            cause = _cause(positions, bad, limit, truth, frames[k], side_line)
            out.append((path, cause, f"frame {k} nodes {bad.tolist()} err {np.round(err, 2).tolist()}"))

    try:
        loc = Localizer(n, origin, x_axis, positive_y, fixed=fixed, same_side=same)
        for k, frame in enumerate(frames):
            one = solve(frame, n, origin=origin, x_axis=x_axis, positive_y=positive_y, fixed=fixed, same_side=same)
            check("solve", k, one.positions, one.flags, one.edges)
            tracked = loc.solve(frame)
            check("localizer", k, tracked.positions, tracked.flags, tracked.edges)
        batch = solve_batch(frames, n, origin, x_axis, positive_y, fixed=fixed, same_side=same)
        for k, frame in enumerate(frames):
            used = used_edges(frame, tuple(batch.excluded), batch.positions[k])
            check("batch", k, batch.positions[k], batch.flags[k], used)
    except Exception:  # noqa: BLE001
        out.append(("any", "raise", traceback.format_exc(limit=-3)))
    return out


def describe(index: int) -> str:
    sc = draw(index)
    return (f"n={sc['n']} edges={len(sc['edges'])} gauge={sc['gauge']} fixed={sc['fixed_nodes']} "
            f"frames={sc['frames']} corrupt={sc['corrupt_p']} same_side={sc['same_side']}")


def main() -> int:
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    verbose = "--verbose" in sys.argv
    count = int(args[0]) if args else 2000
    first = int(args[1]) if len(args) > 1 else 0
    start = time.process_time()
    failing: dict[int, list] = {}
    for index in range(first, first + count):
        result = run(index)
        if result:
            failing[index] = result
            if verbose:
                print(index, describe(index), result, flush=True)
    causes: Counter[str] = Counter()
    for index, result in failing.items():
        causes.update({c for _, c, _ in result})
        print(f"example {index}: {describe(index)}")
        for path, cause, detail in result:
            print(f"    {path:9s} {cause:9s} {detail.strip()}")
    share = 100 * len(failing) / count
    print(f"{len(failing)} of {count} examples fail ({share:.2f} %); by cause (an example may have several): "
          f"{dict(sorted(causes.items()))}; {time.process_time() - start:.0f} s CPU")
    return 0


if __name__ == "__main__":
    sys.exit(main())
