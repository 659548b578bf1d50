"""Interleaved A/B of the solver's fit stage: this tree's ``uwb2mav.solver`` against the one of
another git revision, in one process, on the same frames.

``python -m benchmarks.fit_ab [REV] [FRAMES] [EXAMPLES]`` (REV default ``HEAD``, FRAMES
default 2000, EXAMPLES default 0: also compare the property test's random networks,
``random_networks``):
the revision's ``uwb2mav`` package is exported (``git archive``) to a temporary directory
under another name (``uwb2mav_ab``), and both Localizers are fed the same frame sequence,
alternating which goes first. Per scenario it asserts the same results (flags and exclusions
equal, positions within ``POSITION_TOL``, covariances within ``COVARIANCE_TOL`` relative to
the node's largest entry) and prints the largest differences, and the thread CPU time per
frame of ``joint.fit`` (the bridge's "fit" stage: every fit call of the frame) and of the
whole ``Localizer.solve``, old and new, medians (and the solve's p99) over the frames, and their
ratio (the fit of a warm frame on the Localizer's warm path is ``localization.warm_fit``,
counted as its fit).

Scenarios: the bridge's four compound nodes on the 3 m square (every edge ranged from both
ends, one sigma, ``same_side`` off), the same square with per-edge sigmas (``same_side``
on), the bridge's own frame (per-edge sigmas, ``same_side`` off), eight nodes on a circle
with every edge, six nodes with edges dropping in and out (fresh solves on every changed
edge set), and two outlier scenarios: the bridge's frame and six nodes with every edge, one
edge of every tenth frame 1 m long (the frame fails the integrity test: the thorough fresh
re-solve, flips and, with six nodes, the exclusion of the edge), whose per-frame figures are
also printed over the outlier frames alone ("outlier frames").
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
    """Wraps a module's ``fit`` so that each call's thread CPU time adds up in ``spent``; and
    the Localizer's warm-path fit (``localization.warm_fit``) where the package has one (the
    warm frames' fit stage)."""

    def __init__(self, module: ModuleType, localization: ModuleType | None = None) -> None:
        self.patched: list[tuple[ModuleType, str, Callable[..., Any]]] = []
        self.spent = 0.0
        self.depth = 0
        self._wrap(module, "fit")
        if localization is not None and hasattr(localization, "warm_fit"):
            self._wrap(localization, "warm_fit")

    def _wrap(self, module: ModuleType, name: str) -> None:
        original: Callable[..., Any] = getattr(module, name)
        self.patched.append((module, name, original))

        def timed(*args: Any, **kwargs: Any) -> Any:
            if self.depth:
                return original(*args, **kwargs)
            self.depth += 1
            t0 = time.thread_time()
            try:
                return original(*args, **kwargs)
            finally:
                self.spent += time.thread_time() - t0
                self.depth -= 1

        setattr(module, name, timed)

    def restore(self) -> None:
        for module, name, original in self.patched:
            setattr(module, name, original)


OUTLIER_EVERY = 10
"""One frame in this many carries the outlier scenarios' +1 m range."""


def _with_outliers(seq: list[dict]) -> list[dict]:
    """``seq`` with one edge of every ``OUTLIER_EVERY``-th frame 1 m long, the edge taken in turn."""
    for k in range(OUTLIER_EVERY // 2, len(seq), OUTLIER_EVERY):
        keys = list(seq[k])
        seq[k][keys[(k // OUTLIER_EVERY) % len(keys)]] += 1.0
    return seq


def scenarios(frames: int) -> dict[str, tuple[dict[str, Any], list[dict], Any]]:
    """name -> (Localizer keyword arguments and n_nodes, frames, per-frame sigma); names that
    contain "outlier" carry ``_with_outliers``' faults."""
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
    out["bridge frame (per-edge sigma, same_side off)"] = (
        {"n_nodes": 4, "sigma": sigma, "same_side": False}, [noisy(square, pairs4, sigma) for _ in range(frames)],
        {p: sigma * (1.0 + 0.05 * (p[0] % 2)) for p in pairs4})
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
    out["bridge frame, +1 m outlier"] = (
        {"n_nodes": 4, "sigma": sigma, "same_side": False},
        _with_outliers([noisy(square, pairs4, sigma) for _ in range(frames)]),
        {p: sigma * (1.0 + 0.05 * (p[0] % 2)) for p in pairs4})
    out["6-node mesh, +1 m outlier"] = ({"n_nodes": 6, "sigma": 0.03},
                                        _with_outliers([noisy(six, pairs6, 0.03) for _ in range(frames // 2)]), None)
    return out


POSITION_TOL = 3e-8
"""Largest difference of a position, metres, or ``NOISE_SHARE`` of the node's sigma where that
is more: both stop at trf's gtol (a gradient below 5e-9), within ~1e-8 m of the minimum on
well-conditioned frames, and within gtol over the smallest eigenvalue of J^T J on degenerate
ones."""

NOISE_SHARE = 1e-4

COVARIANCE_TOL = 1e-6
"""Largest relative difference of a covariance entry (of the node's largest entry): the
inverse of J^T J is as accurate as its condition allows (1e-7 relative on a node with a
10 km sigma)."""


def compare(a: Any, b: Any) -> tuple[float, float, bool]:
    """(largest position difference over the tolerance, largest relative covariance
    difference, whether an exact tie went the other way) of two Solutions. A tie: both fit
    equally well (residual RMS within 1e-12 relative) and the positions or flags that differ
    are of nodes both flag MIRROR (the frame has two realizations that fit the ranges alike;
    which one the search keeps depends on the last bits of their costs, and the DEGENERATE
    bit on the one kept). AssertionError on any other difference of flags, exclusions or NaN
    patterns, or beyond the tolerances."""
    assert a.excluded == b.excluded, (a.excluded, b.excluded)
    assert np.array_equal(np.isnan(a.positions), np.isnan(b.positions))
    assert np.array_equal(np.isnan(a.covariances), np.isnan(b.covariances))
    sigma = np.sqrt(np.clip(np.nan_to_num(np.trace(a.covariances, axis1=1, axis2=2)), 0.0, None))
    limit = np.maximum(POSITION_TOL, NOISE_SHARE * sigma)
    dp = np.nan_to_num(np.hypot(*(a.positions - b.positions).T))
    over = dp > limit
    if over.any() or not np.array_equal(a.flags, b.flags):
        mirror = (a.flags & b.flags & 2) != 0
        differ = over | (a.flags != b.flags)
        assert (differ <= mirror).all() and abs(a.residual_rms - b.residual_rms) <= 1e-12 * a.residual_rms + 1e-15, \
            (dp, a.flags, b.flags, a.positions, b.positions)
        return float((dp / limit)[~differ].max(initial=0.0)), 0.0, True
    ca, cb = np.nan_to_num(a.covariances), np.nan_to_num(b.covariances)
    scale = np.abs(ca).max(axis=(-2, -1), keepdims=True) + 1e-300
    dc = float((np.abs(ca - cb) / scale).max())
    assert dc <= COVARIANCE_TOL, (dc, a.covariances, b.covariances)
    return float((dp / limit).max(initial=0.0)), dc, False


def _worse(worst: list, found: tuple[float, float, bool]) -> list:
    return [max(worst[0], found[0]), max(worst[1], found[1]), worst[2] + found[2]]


def _same(worst: list) -> str:
    return (f"same flags; positions within {worst[0]:.1e} of the tolerance (max({POSITION_TOL:g} m, "
            f"{NOISE_SHARE:g} sigma)), covariances within {worst[1]:.1e} relative; {worst[2]} exact mirror ties "
            "kept the other realization")


def run(old: ModuleType, frames: int) -> None:
    new_joint = importlib.import_module("uwb2mav.solver.joint")
    new_loc = importlib.import_module("uwb2mav.solver.localization")
    old_joint = importlib.import_module(f"{old.__name__}.solver.joint")
    old_loc = importlib.import_module(f"{old.__name__}.solver.localization")
    for name, (kwargs, seq, frame_sigma) in scenarios(frames).items():
        kwargs = dict(kwargs)
        n = kwargs.pop("n_nodes")
        locs = [old_loc.Localizer(n, **kwargs), new_loc.Localizer(n, **kwargs)]
        timers = [Timed(old_joint, old_loc), Timed(new_joint, new_loc)]
        fit_t: list[list[float]] = [[], []]
        solve_t: list[list[float]] = [[], []]
        worst = [0.0, 0.0, 0]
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
                    worst = _worse(worst, compare(sols[0], sols[1]))
        finally:
            for t in timers:
                t.restore()
        warm = slice(len(seq) // 10, None)
        fo, fn = (np.array(t[warm]) * 1e6 for t in fit_t)
        so, sn = (np.array(t[warm]) * 1e6 for t in solve_t)
        print(f"{name}: {len(seq)} frames; {_same(worst)}\n"
              f"  fit   p50 old {np.median(fo):6.1f} us, new {np.median(fn):6.1f} us; "
              f"mean old {fo.mean():6.1f}, new {fn.mean():6.1f}; paired ratio p50 {np.median(fo / fn):4.2f}\n"
              f"  solve p50 old {np.median(so):6.1f} us, new {np.median(sn):6.1f} us; "
              f"p99 old {np.percentile(so, 99):6.1f}, new {np.percentile(sn, 99):6.1f}; "
              f"paired ratio p50 {np.median(so / sn):4.2f}")
        if "outlier" in name:
            hit = np.arange(OUTLIER_EVERY // 2, len(seq), OUTLIER_EVERY)
            bo, bn = (np.array(t)[hit] * 1e6 for t in solve_t)
            print(f"  outlier frames ({len(hit)}): solve p50 old {np.median(bo):6.1f} us, new {np.median(bn):6.1f} us; "
                  f"p99 old {np.percentile(bo, 99):6.1f}, new {np.percentile(bn, 99):6.1f}; "
                  f"paired ratio p50 {np.median(bo / bn):4.2f}")


def random_networks(old: ModuleType, count: int) -> None:
    """The property test's random networks (``benchmarks.property_failures.draw``: 3-16 nodes,
    random edge subsets, gauges, fixed nodes, corruptions): ``solve`` and the Localizer fed
    the frames in sequence, old and new, with every small layout on the unrolled kernels from
    its first solve; AssertionError on any difference beyond the tolerances."""
    from benchmarks.property_failures import draw
    from tests.test_solver_properties import frames_of
    from uwb2mav.solver import unrolled

    new_loc = importlib.import_module("uwb2mav.solver.localization")
    old_loc = importlib.import_module(f"{old.__name__}.solver.localization")
    old_unrolled = importlib.import_module(f"{old.__name__}.solver.unrolled")
    saved, unrolled.UNROLL_AFTER = unrolled.UNROLL_AFTER, 0
    old_saved, old_unrolled.UNROLL_AFTER = old_unrolled.UNROLL_AFTER, 0  # both: else rounding apart
    worst = [0.0, 0.0, 0]
    solved = 0
    try:
        with single_thread():
            for index in range(count):
                sc = draw(index)
                frames, _, fixed, _, _ = frames_of(sc)
                n, (origin, x_axis, positive_y), same = sc["n"], sc["gauge"], sc["same_side"]
                locs = [m.Localizer(n, origin, x_axis, positive_y, fixed=fixed, same_side=same)
                        for m in (old_loc, new_loc)]
                for frame in frames:
                    pair = [m.solve(frame, n, origin=origin, x_axis=x_axis, positive_y=positive_y, fixed=fixed,
                                    same_side=same) for m in (old_loc, new_loc)]
                    tracked = [loc.solve(frame) for loc in locs]
                    for a, b in (pair, tracked):
                        worst = _worse(worst, compare(a, b))
                        solved += 1
    finally:
        unrolled.UNROLL_AFTER = saved
        old_unrolled.UNROLL_AFTER = old_saved
    print(f"random networks: {count} examples, {solved} solutions; {_same(worst)}")


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    rev = args[0] if args else "HEAD"
    frames = int(args[1]) if len(args) > 1 else 2000
    examples = int(args[2]) if len(args) > 2 else 0
    with tempfile.TemporaryDirectory() as tmp:
        old = export(rev, Path(tmp))
        if frames:
            run(old, frames)
        if examples:
            random_networks(old, examples)


if __name__ == "__main__":
    main()
