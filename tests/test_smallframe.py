"""The scalar flags of small frames (``solver.smallframe``) against the array path they stand
in for: the same frames through both must give the same flags, bit for bit, in every kind of
frame that sets one (MIRROR, DEGENERATE, INCONSISTENT, UNDERDETERMINED, the side test)."""

from __future__ import annotations

import numpy as np
import pytest

from uwb2mav.solver import localization, smallframe
from uwb2mav.solver.flags import NodeFlag, geometry_flags
from uwb2mav.solver.localization import Localizer
from uwb2mav.solver.problem import layout_for, make_gauge

SQUARE = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0], [3.0, 3.0]])
COLLINEAR = np.array([[0.0, 0.0], [4.0, 0.0], [2.0, 3.0], [1.0, 0.12], [3.0, -0.08]])
SIDE = np.array([[0.0, 0.0], [3.0, 0.0], [1.5, 0.03], [1.0, 2.5], [2.2, -2.0]])


def _frames(truth: np.ndarray, count: int, seed: int, sigma: float, drop: float = 0.0,
            outliers: float = 0.0) -> list[dict]:
    rng = np.random.default_rng(seed)
    n = len(truth)
    out = []
    for _ in range(count):
        frame = {}
        for i in range(n):
            for j in range(i + 1, n):
                if rng.random() < drop:
                    continue
                d = float(np.hypot(*(truth[i] - truth[j])) + rng.normal(0.0, sigma))
                frame[(i, j)] = d + (float(rng.uniform(0.5, 2.0)) if rng.random() < outliers else 0.0)
        out.append(frame)
    return out


CASES = [
    ("square, dropped edges", SQUARE, {"same_side": False}, 0.02, 0.2, 0.0),
    ("square, outliers", SQUARE, {}, 0.02, 0.0, 0.1),
    ("near-collinear", COLLINEAR, {}, 0.03, 0.05, 0.0),
    ("positive_y near the side line", SIDE, {}, 0.03, 0.05, 0.0),
    ("surveyed", SQUARE, {"fixed": {0: (0.0, 0.0), 1: (3.0, 0.0)}}, 0.02, 0.15, 0.0),
]


@pytest.mark.parametrize(("name", "truth", "keys", "sigma", "drop", "outliers"), CASES, ids=[c[0] for c in CASES])
def test_localizer_flags_match_the_array_path(monkeypatch: pytest.MonkeyPatch, name: str, truth: np.ndarray,
                                              keys: dict, sigma: float, drop: float, outliers: float) -> None:
    frames = _frames(truth, 40, 7, sigma, drop, outliers)
    n = len(truth)
    scalar = Localizer(n, sigma=sigma, **keys)
    array = Localizer(n, sigma=sigma, **keys)
    seen = 0
    for k, frame in enumerate(frames):
        a = scalar.solve(frame)
        monkeypatch.setattr(localization, "SMALL_NODES", 0)
        b = array.solve(frame)
        monkeypatch.setattr(localization, "SMALL_NODES", smallframe.SMALL_NODES)
        assert a.flags.tolist() == b.flags.tolist(), f"frame {k}"
        np.testing.assert_allclose(a.covariances, b.covariances, rtol=1e-12, atol=1e-18)  # fits' rounding
        seen |= int(np.bitwise_or.reduce(a.flags))
    assert seen, f"{name}: no frame set a flag, so nothing was compared"


def test_every_flag_was_compared(monkeypatch: pytest.MonkeyPatch) -> None:
    """The cases above, together, set every bit the scalar path decides or passes on."""
    seen = 0
    for _, truth, keys, sigma, drop, outliers in CASES:
        loc = Localizer(len(truth), sigma=sigma, **keys)
        for frame in _frames(truth, 40, 7, sigma, drop, outliers):
            seen |= int(np.bitwise_or.reduce(loc.solve(frame).flags))
    for bit in (NodeFlag.MIRROR, NodeFlag.DEGENERATE, NodeFlag.INCONSISTENT, NodeFlag.UNDERDETERMINED):
        assert seen & int(bit), bit


def test_geometry_bits_match_geometry_flags() -> None:
    """Random geometries of 3 to 8 nodes, some nodes nearly on their neighbours' line, with
    priors, weights and covariances large enough that the curvature bound often fails."""
    rng = np.random.default_rng(3)
    hits = {int(NodeFlag.MIRROR): 0, int(NodeFlag.DEGENERATE): 0}
    for _ in range(150):
        n = int(rng.integers(3, 9))
        truth = rng.uniform(0.0, 6.0, (n, 2))
        if rng.random() < 0.5:
            truth[rng.integers(2, n), 1] = rng.normal(0.0, 0.05)  # near the x axis, among others on it
            truth[: min(n, 3), 1] = rng.normal(0.0, 0.02, min(n, 3))
        edges = tuple((i, j) for i in range(n) for j in range(i + 1, n) if rng.random() < 0.7)
        frame = {e: float(np.hypot(*(truth[e[0]] - truth[e[1]])) + rng.normal(0, 0.03)) for e in edges}
        sol = localization.solve(frame, n, sigma=0.03)
        if not sol.success or not len(sol.edges):
            continue
        layout = layout_for(n, sol.edges, make_gauge(n, 0, 1, 2, None),
                                         tuple(int(k) for k in np.flatnonzero(np.isfinite(sol.positions).all(1))))
        pos = np.nan_to_num(sol.positions)
        fitted = np.hypot(*(pos[layout.ei] - pos[layout.ej]).T)
        measured = np.array([frame[e] for e in sol.edges])
        weights = rng.uniform(0.5, 2.0, len(sol.edges)) if rng.random() < 0.5 else None
        cov = np.nan_to_num(sol.covariances) * float(rng.choice([1.0, 30.0, 300.0]))
        prior = None
        if rng.random() < 0.5:
            prior = pos + rng.normal(0.0, 0.5, pos.shape)
            prior[rng.random(n) < 0.3] = np.nan
        want = geometry_flags(pos[None], layout, fitted[None], measured[None], 2, 0.03,
                              None if prior is None else prior[None], weights, cov[None])[0]
        got = smallframe.geometry_bits(layout, pos, fitted, measured, 2, 0.03, prior, weights, cov)
        assert got == want.tolist()
        for bit in hits:
            hits[bit] += int((want & bit).any())
    assert all(count > 3 for count in hits.values()), hits


def test_compiled_per_node_tests_give_the_loops_floats() -> None:
    """``quiet_tests`` against ``_per_node`` and ``_surely_linear`` on random frames of 3 to 8
    nodes: the same bits, sizes, candidates and curvature bound, float for float."""
    rng = np.random.default_rng(11)
    compared = candidates = 0
    for _ in range(120):
        n = int(rng.integers(3, 9))
        truth = rng.uniform(0.0, 6.0, (n, 2))
        if rng.random() < 0.5:
            truth[rng.integers(2, n), 1] = rng.normal(0.0, 0.05)
        edges = tuple((i, j) for i in range(n) for j in range(i + 1, n) if rng.random() < 0.7)
        frame = {e: float(np.hypot(*(truth[e[0]] - truth[e[1]])) + rng.normal(0, 0.03)) for e in edges}
        sol = localization.solve(frame, n, sigma=0.03)
        if not sol.success or not len(sol.edges):
            continue
        located = tuple(int(k) for k in np.flatnonzero(np.isfinite(sol.positions).all(1)))
        layout = layout_for(n, sol.edges, make_gauge(n, 0, 1, 2, None), located)
        p = smallframe.plan(layout, 2)
        if not p.runs:
            continue
        pos = np.nan_to_num(sol.positions).tolist()
        fit = np.hypot(*(np.array(pos)[layout.ei] - np.array(pos)[layout.ej]).T).tolist()
        meas = [frame[e] for e in sol.edges]
        cov = (np.nan_to_num(sol.covariances) * float(rng.choice([1.0, 300.0]))).tolist()
        for weighted in (False, True):
            w = rng.uniform(0.5, 2.0, len(meas)).tolist() if weighted else None
            band = float(rng.choice([3.0, 3e3])) * 0.03**2  # wide: candidates too
            out, sizes, cand, z, linear = smallframe.quiet_tests(p, weighted)(pos, fit, meas, w, band, cov)
            want = smallframe._per_node(p, pos, fit, meas, w, band, [0] * n)
            assert (out, sizes, cand, z) == want
            if p.redundant:
                assert linear == smallframe._surely_linear(cov, fit, w, p, sizes)
            assert smallframe.quiet_tests(p, weighted)(pos, fit, meas, w, band, None)[4] is True
            compared += 1
            candidates += len(cand)
    assert compared > 100 and candidates > 20
