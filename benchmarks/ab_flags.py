"""Interleaved A/B of the per-frame solve's solution/flags stage: the package as it is against
the package of an earlier commit, in one process, on the same frames.

``python -m benchmarks.ab_flags [BASE] [--examples N] [--frames N] [--only TEXT]``: BASE (a git revision, default
``BASE``) is exported with ``git archive`` into a temporary directory and imported as
``uwb2mav_base`` (its own imports renamed), so both run side by side. Every frame goes to an
old and a new Localizer in turn (the order alternating), and each solve is timed with the
fit, the integrity test and the exclusion (``joint.fit``, ``joint._test``,
``joint._exclude``) taken out: what is left is the bridge benchmark's "solution/flags" stage.

Checked on every frame: identical flags, positions and covariances equal to 1e-12 relative
(NaN where NaN), the same residual RMS, edges, exclusions and integrity verdict. Scenarios:
the bridge's 4 compound nodes on the 3 m square (6 edges, per-edge sigma, ``same_side``
off), that frame with dropped edges (nodes left with two ranges: MIRROR, tracked sides),
with gross outliers (exclusion, INCONSISTENT), near-collinear geometry (DEGENERATE, the
curvature test), ``positive_y`` within noise of the side line (the side test), a surveyed
gauge, a robust loss, one scalar sigma, a 10-node network (the array path); then the
property test's seeded scenarios (``benchmarks.property_failures.draw``) through the
Localizer, ``solve`` and ``solve_batch`` (``--examples``, default 300). ``--frames``: frames
per scenario (default 1500); ``--only``: the scenarios whose name contains TEXT. Prints, per
scenario, the stage's p50 per frame, old and new, and their ratio.
"""

from __future__ import annotations

import importlib
import io
import re
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BASE = "8d90029"
"""The commit before the scalar flags path of small frames."""

SQUARE = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0], [3.0, 3.0]])
SIGMA = 0.03 / np.sqrt(2)
"""A frame's edge sigma on the bridge's compound nodes (each pair ranged from both ends), metres."""


def load_base(rev: str) -> Any:
    """The ``uwb2mav`` package of git revision ``rev``, imported as ``uwb2mav_base``."""
    data = subprocess.run(["git", "archive", rev, "uwb2mav"], cwd=ROOT, check=True, capture_output=True).stdout
    where = Path(tempfile.mkdtemp(prefix="uwb2mav_base_"))
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(where, filter="data")
    (where / "uwb2mav").rename(where / "uwb2mav_base")
    pattern = re.compile(r"^(\s*)(from|import) uwb2mav\b", re.MULTILINE)
    for path in (where / "uwb2mav_base").rglob("*.py"):
        text = path.read_text()
        path.write_text(pattern.sub(r"\1\2 uwb2mav_base", text))
    sys.path.insert(0, str(where))
    return importlib.import_module("uwb2mav_base")


class StageClock:
    """Time spent in a package's fit, test and exclusion, to take out of a solve's (and in the
    Localizer's warm-path fit and test, ``localization.warm_fit``, where the package has one)."""

    def __init__(self, joint: Any, localization: Any = None) -> None:
        self.inner = 0.0
        self.depth = 0
        for name in ("fit", "_test", "_exclude"):
            setattr(joint, name, self._wrap(getattr(joint, name)))
        if localization is not None and hasattr(localization, "warm_fit"):
            localization.warm_fit = self._wrap(localization.warm_fit)

    def _wrap(self, fn: Callable) -> Callable:
        def timed(*args: Any, **kwargs: Any) -> Any:
            if self.depth:
                return fn(*args, **kwargs)
            self.depth += 1
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.inner += time.perf_counter() - start
                self.depth -= 1
        return timed


def same(a: Any, b: Any, what: str) -> None:
    """Raise AssertionError unless the two solutions agree (flags exactly)."""
    if not np.array_equal(a.flags, b.flags):
        raise AssertionError(f"{what}: flags {a.flags.tolist()} != {b.flags.tolist()}")
    np.testing.assert_allclose(b.positions, a.positions, rtol=1e-12, atol=0, err_msg=f"{what}: positions")
    np.testing.assert_allclose(b.covariances, a.covariances, rtol=1e-12, atol=0, err_msg=f"{what}: covariances")
    for name in ("edges", "excluded", "integrity", "success", "refused"):
        if getattr(a, name) != getattr(b, name):
            raise AssertionError(f"{what}: {name} {getattr(a, name)} != {getattr(b, name)}")
    if not (a.residual_rms == b.residual_rms or (np.isnan(a.residual_rms) and np.isnan(b.residual_rms))):
        np.testing.assert_allclose(b.residual_rms, a.residual_rms, rtol=1e-12, err_msg=f"{what}: rms")


def frames_for(truth: np.ndarray, count: int, rng: np.random.Generator, sigma: float = SIGMA, drop: float = 0.0,
               outliers: float = 0.0, walk: float = 0.0) -> list[dict]:
    """Noisy full-mesh frames of ``truth`` (N, 2); each edge dropped with probability ``drop``,
    given a gross error (+0.5 to 2 m) with probability ``outliers``; the nodes random-walk by
    ``walk`` metres a frame."""
    n = len(truth)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    pos = truth.copy()
    out = []
    for _ in range(count):
        pos = pos + rng.normal(0.0, walk, pos.shape) if walk else pos
        frame = {}
        for i, j in pairs:
            if drop and rng.random() < drop:
                continue
            d = float(np.hypot(*(pos[i] - pos[j])) + rng.normal(0.0, sigma))
            if outliers and rng.random() < outliers:
                d += float(rng.uniform(0.5, 2.0))
            frame[(i, j)] = d
        out.append(frame)
    return out


def scenarios(count: int) -> list[tuple[str, dict, list[dict], Any]]:
    """(name, Localizer keywords, frames, per-frame sigma (None: the Localizer's)) per scenario."""
    rng = np.random.default_rng(2026)
    per_edge = {(i, j): SIGMA for i in range(4) for j in range(i + 1, 4)}
    bridge = {"n_nodes": 4, "sigma": SIGMA, "same_side": False}
    collinear = np.array([[0.0, 0.0], [4.0, 0.0], [2.0, 3.0], [1.0, 0.12], [3.0, -0.08]])
    side = np.array([[0.0, 0.0], [3.0, 0.0], [1.5, 0.03], [1.0, 2.5], [2.2, -2.0]])
    spread = rng.uniform(0, 12, (10, 2))
    return [
        ("bridge square, quiet", bridge, frames_for(SQUARE, count, rng), per_edge),
        ("bridge square, moving", bridge, frames_for(SQUARE, count, rng, walk=0.01), per_edge),
        ("dropped edges", bridge, frames_for(SQUARE, count, rng, drop=0.15), per_edge),
        ("outliers", bridge, frames_for(SQUARE, count, rng, outliers=0.05), per_edge),
        ("near-collinear", {"n_nodes": 5, "sigma": 0.03}, frames_for(collinear, count, rng, 0.03), None),
        ("positive_y near the side line", {"n_nodes": 5, "sigma": 0.03, "same_side": True},
         frames_for(side, count, rng, 0.03, drop=0.05), None),
        ("surveyed gauge", {"n_nodes": 4, "sigma": 0.03, "fixed": {0: (0.0, 0.0), 1: (3.0, 0.0)}},
         frames_for(SQUARE, count, rng, 0.03, drop=0.1), None),
        ("huber loss, outliers", {"n_nodes": 4, "sigma": 0.03, "loss": "huber"},
         frames_for(SQUARE, count, rng, 0.03, outliers=0.05), None),
        ("10 nodes (array path)", {"n_nodes": 10, "sigma": 0.05}, frames_for(spread, count // 4, rng, 0.05, 0.2), None),
    ]


def run_localizers(name: str, old: Any, new: Any, clocks: tuple[StageClock, StageClock], keywords: dict,
                   frames: list[dict], sigma: Any) -> tuple[float, float, float, float]:
    """Both Localizers over ``frames``, interleaved; (old stage p50, new stage p50, old solve
    p50, new solve p50) in microseconds."""
    locs = (old.solver.localization.Localizer(**keywords), new.solver.localization.Localizer(**keywords))
    stage: tuple[list[float], list[float]] = ([], [])
    whole: tuple[list[float], list[float]] = ([], [])
    for k, frame in enumerate(frames):
        sols = [None, None]
        for side in ((0, 1) if k % 2 else (1, 0)):
            clock = clocks[side]
            clock.inner = 0.0
            start = time.perf_counter()
            sols[side] = locs[side].solve(frame, sigma=sigma)
            took = time.perf_counter() - start
            stage[side].append(took - clock.inner)
            whole[side].append(took)
        same(sols[0], sols[1], f"{name}, frame {k}")
    return tuple(float(np.median(v)) * 1e6 for v in (*stage, *whole))  # type: ignore[return-value]


def property_examples(old: Any, new: Any, count: int) -> int:
    """The property test's first ``count`` seeded scenarios through the Localizer, ``solve``
    and ``solve_batch`` of both packages; returns the frames compared."""
    from benchmarks.property_failures import draw
    from tests.test_solver_properties import frames_of

    compared = 0
    for index in range(count):
        sc = draw(index)
        frames, _, fixed, _, _ = frames_of(sc)
        n = sc["n"]
        origin, x_axis, positive_y = sc["gauge"]
        keys = {"origin": origin, "x_axis": x_axis, "positive_y": positive_y, "fixed": fixed,
                "same_side": sc["same_side"]}
        locs = [pkg.solver.localization.Localizer(n, **keys) for pkg in (old, new)]
        for k, frame in enumerate(frames):
            what = f"example {index} frame {k}"
            same(*(loc.solve(frame) for loc in locs), f"{what} (Localizer)")
            same(*(pkg.solver.localization.solve(frame, n, **keys) for pkg in (old, new)), f"{what} (solve)")
            compared += 1
        batches = [pkg.solver.batch.solve_batch(frames, n, **keys) for pkg in (old, new)]
        for name in ("flags", "positions", "covariances"):
            a, b = getattr(batches[0], name), getattr(batches[1], name)
            if name == "flags":
                if not np.array_equal(a, b):
                    raise AssertionError(f"example {index} (solve_batch): flags differ")
            else:
                np.testing.assert_allclose(b, a, rtol=1e-12, atol=0, err_msg=f"example {index} (solve_batch) {name}")
    return compared


def main() -> int:
    options = {"--examples": "300", "--frames": "1500", "--only": ""}
    args = []
    argv = iter(sys.argv[1:])
    for arg in argv:
        if arg in options:
            options[arg] = next(argv)
        else:
            args.append(arg)
    examples, count = int(options["--examples"]), int(options["--frames"])
    rev = args[0] if args else BASE
    old = load_base(rev)
    new = importlib.import_module("uwb2mav")
    for pkg in (old, new):
        for module in ("localization", "joint", "batch", "threads"):
            importlib.import_module(f"{pkg.__name__}.solver.{module}")
    clocks = (StageClock(old.solver.joint, old.solver.localization),
              StageClock(new.solver.joint, new.solver.localization))
    print(f"solution/flags stage (solve minus fit, test, exclusion), p50 us per frame: {rev} against the tree")
    print(f"  {'scenario':34s} {'frames':>6s} {'old':>7s} {'new':>7s} {'new/old':>8s}   {'solve old':>9s} {'new':>7s}")
    with old.solver.threads.single_thread(), new.solver.threads.single_thread():
        for name, keywords, frames, sigma in scenarios(count):
            if options["--only"] not in name:
                continue
            a, b, wa, wb = run_localizers(name, old, new, clocks, keywords, frames, sigma)
            print(f"  {name:34s} {len(frames):6d} {a:7.1f} {b:7.1f} {b / a:8.3f}   {wa:9.1f} {wb:7.1f}")
        if examples:
            compared = property_examples(old, new, examples)
            print(f"  property scenarios: {examples} examples, {compared} frames through Localizer and solve, "
                  f"and solve_batch: identical flags, covariances within 1e-12")
    return 0


if __name__ == "__main__":
    sys.exit(main())
