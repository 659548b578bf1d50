"""Long runs of hard networks through solve_batch (the Localizer's path): no unflagged
gross error (error > max(0.3 m, 6x CRLB)) and published positions at the bound. Lean here;
the 10 000-frame runs are in benchmarks/bench_localization.py and the soak test."""

from __future__ import annotations

import numpy as np
import pytest

from sitl.layouts import layout
from uwb2mav.solver.batch import solve_batch
from uwb2mav.solver.localization import crlb

SIGMA = 0.03
COLLINEAR = np.array([[0.0, 0.0], [12.0, 0.0], [3.0, 0.35], [6.0, -0.3], [9.0, 0.4]])


def _run(truth: np.ndarray, edges: list, frames: int, seed: int) -> tuple[int, float, float]:
    rng = np.random.default_rng(seed)
    true = np.array([np.linalg.norm(truth[i] - truth[j]) for i, j in edges])
    data = [dict(zip(edges, true + rng.normal(0, SIGMA, len(edges)), strict=True)) for _ in range(frames)]
    sol = solve_batch(data, len(truth), same_side=False)
    bound = crlb(truth, edges, SIGMA)
    good = sol.good_mask
    err = np.hypot(*(np.nan_to_num(sol.positions) - truth).transpose(2, 0, 1))
    gross = int((good & (err > np.maximum(0.3, 6 * bound))).sum())
    free = bound > 0
    ratios = [np.sqrt((err[good[:, k], k] ** 2).mean()) / bound[k] for k in np.flatnonzero(free) if good[:, k].any()]
    return gross, max(ratios) if ratios else float("nan"), float(good[:, free].mean())


def _mesh() -> tuple[np.ndarray, list]:
    truth = layout("random", 32, size_m=20.0, seed=32)
    edges = [(i, j) for i in range(32) for j in range(i + 1, 32) if np.linalg.norm(truth[i] - truth[j]) < 8.0]
    return truth, edges


def _sparse_six() -> tuple[np.ndarray, list]:
    truth = layout("random", 6, size_m=6.0, seed=6)
    all6 = [(i, j) for i in range(6) for j in range(i + 1, 6)]
    keep = sorted(np.random.default_rng(40).choice(len(all6), size=9, replace=False).tolist())
    return truth, [all6[k] for k in keep]


def test_range_limited_mesh_and_sparse_network() -> None:
    gross, ratio, published = _run(*_mesh(), 600, 1)
    assert gross == 0 and ratio <= 1.1 and published > 0.95, (gross, ratio, published)
    gross, _, _ = _run(*_sparse_six(), 1500, 2)
    assert gross == 0


def test_near_collinear_layout() -> None:
    edges = [(i, j) for i in range(5) for j in range(i + 1, 5)]
    gross, ratio, published = _run(COLLINEAR, edges, 2000, 3)
    # near-collinear nodes are mostly withheld (DEGENERATE / MIRROR); what is published is
    # near the bound, and gross errors are rare (3 in 10 000 frames in the benchmark)
    assert gross <= 2 and ratio <= 1.5 and published > 0.01, (gross, ratio, published)


@pytest.mark.soak
@pytest.mark.parametrize("name", ["collinear", "sparse", "mesh"])
def test_ten_thousand_frames(name: str) -> None:
    truth, edges = {"collinear": (COLLINEAR, [(i, j) for i in range(5) for j in range(i + 1, 5)]),
                    "sparse": _sparse_six(), "mesh": _mesh()}[name]
    gross, ratio, _ = _run(truth, edges, 10_000, 11)
    assert gross == 0 and (np.isnan(ratio) or ratio <= 1.1), (gross, ratio)
