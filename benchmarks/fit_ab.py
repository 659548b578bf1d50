"""Interleaved A/B of the solver's fit stage: this tree's ``uwb2mav.solver`` against the one of
another git revision, in one process, on the same frames.

``python -m benchmarks.fit_ab [REV] [FRAMES]`` (REV default ``HEAD``, FRAMES default 2000):
the revision's ``uwb2mav`` package is exported (``git archive``) to a temporary directory
under another name (``uwb2mav_ab``), and both Localizers are fed the same frame sequence,
alternating which goes first. Per scenario it asserts the same results (flags and exclusions
equal, positions within ``POSITION_TOL``, covariances within ``COVARIANCE_TOL`` relative to
the node's largest entry) and prints the largest differences, and the thread CPU time per
frame of ``joint.fit`` (the bridge's "fit" stage: every fit call of the frame) and of the
whole ``Localizer.solve``, old and new, medians over the frames, and their ratio.

Scenarios: the bridge's four compound nodes on the 3 m square (every edge ranged from both
ends, one sigma, ``same_side`` off), the same square with per-edge sigmas (``same_side``
on), eight nodes on a circle with every edge, and six nodes with edges dropping in and out
(fresh solves on every changed edge set).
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
from types import ModuleType
from typing import Any

import numpy as np

from sitl.layouts import layout
from uwb2mav.solver.threads import single_thread

ALIAS = "uwb2mav_ab"


def export(rev: str, into: Path) -> ModuleType:
    """The ``uwb2mav`` package of git revision ``rev``, importable as ``ALIAS``."""
    root = Path(__file__).resolve().parents[1]
    blob = subprocess.run(["git", "-C", str(root), "archive", rev, "uwb2mav"], check=True,
                          capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        tar.extractall(into, filter="data")
    pkg = into / ALIAS
    (into / "uwb2mav").rename(pkg)
    pattern = re.compile(r"\buwb2mav(?=[.\s])")
    for path in pkg.rglob("*.py"):
        path.write_text(pattern.sub(ALIAS, path.read_text()))
    sys.path.insert(0, str(into))
    return importlib.import_module(ALIAS)


class Timed:
    """Wraps a module's ``fit`` so that each call's thread CPU time adds up in ``spent``."""

    def __init__(self, module: ModuleType) -> None:
        self.module = module
        self.original: Callable[..., Any] = module.fit
        self.spent = 0.0
        self.depth = 0

        def fit(*args: Any, **kwargs: Any) -> Any:
            if self.depth:
                return self.original(*args, **kwargs)
            self.depth += 1
            t0 = time.thread_time()
            try:
                return self.original(*args, **kwargs)
            finally:
                self.spent += time.thread_time() - t0
                self.depth -= 1

        module.fit = fit

    def restore(self) -> None:
        self.module.fit = self.original


def scenarios(frames: int) -> dict[str, tuple[dict[str, Any], list[dict], Any]]:
    """name -> (Localizer keyword arguments and n_nodes, frames, per-frame sigma)."""
    rng = np.random.default_rng(7)
    out: dict[str, tuple[dict[str, Any], list[dict], Any]] = {}
    square = layout("square", 4)
    pairs4 = [(i, j) for i in range(4) for j in range(i + 1, 4)]
    sigma = 0.03 / np.sqrt(2)

    def noisy(pos: np.ndarray, pairs: list, s: float) -> dict:
        return {p: float(np.hypot(*(pos[p[0]] - pos[p[1]])) + rng.normal(0, s)) for p in pairs}

    out["bridge square"] = ({"n_nodes": 4, "sigma": sigma, "same_side": False},
                            [noisy(square, pairs4, sigma) for _ in range(frames)], None)
    out["square, per-edge sigma"] = ({"n_nodes": 4}, [noisy(square, pairs4, sigma) for _ in range(frames)],
                                     {p: sigma for p in pairs4})
    circle = layout("circle", 8)
    pairs8 = [(i, j) for i in range(8) for j in range(i + 1, 8)]
    out["8-node mesh"] = ({"n_nodes": 8, "sigma": 0.03}, [noisy(circle, pairs8, 0.03) for _ in range(frames // 2)],
                          None)
    six = layout("random", 6, 4.0, seed=3)
    pairs6 = [(i, j) for i in range(6) for j in range(i + 1, 6)]
    dropping = []
    for _ in range(frames // 4):
        frame = noisy(six, pairs6, 0.03)
        if rng.random() < 0.1:
            for p in rng.choice(len(pairs6), 2, replace=False):
                if pairs6[p] not in ((0, 1),):
                    frame.pop(pairs6[p])
        dropping.append(frame)
    out["6 nodes, edges dropping"] = ({"n_nodes": 6, "sigma": 0.03}, dropping, None)
    return out


POSITION_TOL = 3e-8
"""Largest difference of a position, metres: both stop at trf's gtol, within ~1e-9 m of the minimum."""

COVARIANCE_TOL = 1e-8
"""Largest relative difference of a covariance entry."""


def compare(a: Any, b: Any) -> tuple[float, float]:
    """(largest position difference, largest relative covariance difference) of two Solutions;
    AssertionError where flags, exclusions or NaN patterns differ, or beyond the tolerances."""
    assert np.array_equal(a.flags, b.flags), (a.flags, b.flags)
    assert a.excluded == b.excluded, (a.excluded, b.excluded)
    assert np.array_equal(np.isnan(a.positions), np.isnan(b.positions))
    assert np.array_equal(np.isnan(a.covariances), np.isnan(b.covariances))
    dp = float(np.nan_to_num(np.abs(a.positions - b.positions)).max())
    ca, cb = np.nan_to_num(a.covariances), np.nan_to_num(b.covariances)
    scale = np.abs(ca).max(axis=(-2, -1), keepdims=True) + 1e-300
    dc = float((np.abs(ca - cb) / scale).max())
    assert dp <= POSITION_TOL and dc <= COVARIANCE_TOL, (dp, dc, a.positions, b.positions)
    return dp, dc


def run(old: ModuleType, frames: int) -> None:
    new_joint = importlib.import_module("uwb2mav.solver.joint")
    new_loc = importlib.import_module("uwb2mav.solver.localization")
    old_joint = importlib.import_module(f"{old.__name__}.solver.joint")
    old_loc = importlib.import_module(f"{old.__name__}.solver.localization")
    for name, (kwargs, seq, frame_sigma) in scenarios(frames).items():
        kwargs = dict(kwargs)
        n = kwargs.pop("n_nodes")
        locs = [old_loc.Localizer(n, **kwargs), new_loc.Localizer(n, **kwargs)]
        timers = [Timed(old_joint), Timed(new_joint)]
        fit_t: list[list[float]] = [[], []]
        solve_t: list[list[float]] = [[], []]
        worst = [0.0, 0.0]
        try:
            with single_thread():
                for k, frame in enumerate(seq):
                    sols = [None, None]
                    for side in ((0, 1) if k % 2 else (1, 0)):
                        timers[side].spent = 0.0
                        t0 = time.thread_time()
                        sols[side] = locs[side].solve(frame, sigma=frame_sigma)
                        solve_t[side].append(time.thread_time() - t0)
                        fit_t[side].append(timers[side].spent)
                    worst = [max(w, d) for w, d in zip(worst, compare(sols[0], sols[1]), strict=True)]
        finally:
            for t in timers:
                t.restore()
        warm = slice(len(seq) // 10, None)
        fo, fn = (np.array(t[warm]) * 1e6 for t in fit_t)
        so, sn = (np.array(t[warm]) * 1e6 for t in solve_t)
        print(f"{name}: {len(seq)} frames; same flags, positions within {worst[0]:.1e} m, covariances within "
              f"{worst[1]:.1e}\n"
              f"  fit   p50 old {np.median(fo):6.1f} us, new {np.median(fn):6.1f} us; "
              f"mean old {fo.mean():6.1f}, new {fn.mean():6.1f}; paired ratio p50 {np.median(fo / fn):4.2f}\n"
              f"  solve p50 old {np.median(so):6.1f} us, new {np.median(sn):6.1f} us; "
              f"paired ratio p50 {np.median(so / sn):4.2f}")


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    rev = args[0] if args else "HEAD"
    frames = int(args[1]) if len(args) > 1 else 2000
    with tempfile.TemporaryDirectory() as tmp:
        old = export(rev, Path(tmp))
        run(old, frames)


if __name__ == "__main__":
    main()
