"""Long runs of hard networks through solve_batch (the Localizer's path): no unflagged
gross error (error > max(0.3 m, 6x CRLB)) and published positions at the bound (RMSE/CRLB
<= 1.1), with the fraction published. Lean here; the 10 000-frame runs are the soak test
(``pytest -m soak -s tests/test_solver_long.py``) and benchmarks/bench_localization.py."""

from __future__ import annotations

import numpy as np
import pytest

from sitl.layouts import layout
from uwb2mav.solver.batch import solve_batch
from uwb2mav.solver.localization import crlb

SIGMA = 0.03
COLLINEAR = np.array([[0.0, 0.0], [12.0, 0.0], [3.0, 0.35], [6.0, -0.3], [9.0, 0.4]])


def _run(truth: np.ndarray, edges: list, frames: int, seed: int) -> tuple[int, float, np.ndarray]:
    """(unflagged gross errors, max over nodes of the published positions' RMSE/CRLB (NaN:
    nothing published), (N,) fraction of frames each node is published (NaN for nodes the
    gauge holds))."""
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
    published = np.where(free, good.mean(axis=0), np.nan)
    return gross, max(ratios) if ratios else float("nan"), published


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
    assert gross == 0 and ratio <= 1.1 and np.nanmean(published) > 0.95, (gross, ratio, published)
    gross, ratio, _ = _run(*_sparse_six(), 1500, 2)
    assert gross == 0 and (np.isnan(ratio) or ratio <= 1.1), (gross, ratio)


def test_near_collinear_layout() -> None:
    """Nodes 2-4 sit 0.3-0.4 m off a 12 m line with a 0.2 m bound across it: their ranges'
    curvature over that sigma is far beyond CURVATURE_LIMIT, so they are DEGENERATE in every
    frame; the x-axis node, whose coordinate is its range to the origin, is published at its
    bound."""
    gross, ratio, published = _run(COLLINEAR, [(i, j) for i in range(5) for j in range(i + 1, 5)], 2000, 3)
    assert gross == 0 and ratio <= 1.1, (gross, ratio, published)
    assert published[1] > 0.95 and (published[2:] < 0.001).all(), published


@pytest.mark.soak
@pytest.mark.parametrize("name", ["collinear", "sparse", "mesh"])
@pytest.mark.parametrize("seed", [11, 12])
def test_ten_thousand_frames(name: str, seed: int) -> None:
    """The acceptance runs: 0 unflagged gross errors and RMSE/CRLB <= 1.1 over what is
    published; the published fraction is printed (``pytest -s``)."""
    truth, edges = {"collinear": (COLLINEAR, [(i, j) for i in range(5) for j in range(i + 1, 5)]),
                    "sparse": _sparse_six(), "mesh": _mesh()}[name]
    gross, ratio, published = _run(truth, edges, 10_000, seed)
    print(f"\n{name}, seed {seed}, 10 000 frames: {gross} unflagged gross errors, max RMSE/CRLB of the "
          f"published {ratio:.3f}, published {100 * np.nanmean(published):.1f} % of node-frames "
          f"(per node: {np.round(100 * published, 1).tolist()} %)")
    assert gross == 0 and (np.isnan(ratio) or ratio <= 1.1), (gross, ratio)
