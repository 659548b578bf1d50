"""The banded path of large sparse meshes (``solver.banded``): reverse Cuthill-McKee order,
LAPACK's banded Cholesky and the selected inverse, checked against independent dense algebra
(the Jacobian written out here, numpy's inverse)."""

from __future__ import annotations

import numpy as np
import pytest

from uwb2mav.solver import banded, integrity
from uwb2mav.solver.localization import Localizer
from uwb2mav.solver.problem import (
    Objective,
    make_gauge,
    node_blocks,
    normal_equations,
    parameter_covariance,
    problem_for,
    recent_factor,
    spd_factor,
)

from .test_solver_large import to_relative

SIGMA = 0.03
N = 120


ANCHORS = (0, 35, 36, 59, 60, 119)
"""Surveyed nodes of the strip: its two far corners and four in the middle."""


@pytest.fixture(scope="module")
def strip() -> tuple[np.ndarray, list]:
    """120 nodes on a jittered 2.5 m grid, 24 x 5, a 60 m x 12 m strip, ranging to neighbours
    within 6 m: a narrow band."""
    rng = np.random.default_rng(3)
    gx, gy = np.meshgrid(np.arange(24) * 2.5, np.arange(5) * 2.5)
    truth = np.stack([gx.ravel(), gy.ravel()], axis=1) + rng.uniform(-0.6, 0.6, (N, 2))
    edges = [(i, j) for i in range(N) for j in range(i + 1, N) if np.linalg.norm(truth[i] - truth[j]) < 6.0]
    return truth, edges


def jacobian(positions: np.ndarray, edges: list, free: np.ndarray) -> np.ndarray:
    """d(edge length)/d(every coordinate), written out, then the constant coordinates dropped."""
    jac = np.zeros((len(edges), 2 * len(positions)))
    for row, (i, j) in enumerate(edges):
        d = positions[i] - positions[j]
        unit = d / np.linalg.norm(d)
        jac[row, 2 * i: 2 * i + 2] = unit
        jac[row, 2 * j: 2 * j + 2] = -unit
    return jac[:, free]


def frames(truth: np.ndarray, edges: list, count: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    true = np.array([np.linalg.norm(truth[i] - truth[j]) for i, j in edges])
    return [dict(zip(edges, true + rng.normal(0, SIGMA, len(edges)), strict=True)) for _ in range(count)]


def test_narrow_meshes_take_the_band_and_full_meshes_stay_dense(strip: tuple[np.ndarray, list]) -> None:
    truth, edges = strip
    lay, _, _ = problem_for(tuple(edges), make_gauge(N, 0, 1, 2, None))
    shape = banded.structure(lay)
    assert shape is not None and shape.band <= lay.n_params * banded.BAND_FRACTION
    full = [(i, j) for i in range(64) for j in range(i + 1, 64)]
    lay64, _, _ = problem_for(tuple(full), make_gauge(64, 0, 1, 2, None))
    assert banded.structure(lay64) is None


@pytest.mark.parametrize("surveyed", [False, True])
def test_factor_solve_and_selected_inverse_equal_dense_algebra(strip: tuple[np.ndarray, list], surveyed: bool) -> None:
    truth, edges = strip
    # one node keeps a single range: it is not located, its blocks are NaN
    last = 100
    kept = [e for e in edges if last not in e] + [next(e for e in edges if last in e)]
    fixed = {k: tuple(truth[k]) for k in ANCHORS} if surveyed else None
    gauge = make_gauge(N, 0, 1, 2, fixed)
    lay, usable, sorted_edges = problem_for(tuple(sorted(kept)), gauge)
    assert not usable[last]
    assert banded.structure(lay) is not None
    rng = np.random.default_rng(7)
    pos = truth + rng.normal(0, 0.05, truth.shape)
    if surveyed:
        pos[list(ANCHORS)] = truth[list(ANCHORS)]  # held at their surveyed places
    else:
        pos -= pos[0]
        pos[1, 1] = pos[0, 1]
    weights = rng.uniform(0.2, 1.0, len(sorted_edges))
    objective = Objective(lay, np.zeros(len(sorted_edges)))
    r, u, _ = objective.geometry(lay.pack(pos))
    normal, _ = normal_equations(lay, u, r, weights)
    jac = jacobian(pos, list(sorted_edges), lay.free)
    dense = np.linalg.inv(jac.T * weights @ jac)

    # only the upper triangle is read, as LAPACK's dense factor does
    normal = np.triu(normal) + np.tril(rng.normal(size=normal.shape), -1)
    factor = spd_factor(normal, lay)
    assert isinstance(factor, banded.BandFactor) and factor.ok
    b = rng.normal(size=lay.n_params)
    np.testing.assert_allclose(factor.solve(b), dense @ b, rtol=1e-9, atol=1e-12 * np.abs(dense @ b).max())
    scale = np.abs(dense).max()
    np.testing.assert_allclose(np.triu(factor.inverse()), np.triu(dense), rtol=0, atol=1e-10 * scale)
    inv, blocks = parameter_covariance(lay, normal)
    assert inv is None
    expected = node_blocks(lay, dense)
    assert np.isnan(blocks[last]).all() and np.isnan(expected[last]).all()
    np.testing.assert_allclose(blocks, expected, rtol=1e-9, atol=1e-12 * scale)
    if surveyed:
        np.testing.assert_array_equal(blocks[list(ANCHORS)], 0.0)


def test_a_node_on_the_line_of_its_two_neighbours_is_unobservable_on_the_band(strip: tuple[np.ndarray, list]) -> None:
    truth, edges = strip
    node = 60
    near = [e for e in edges if node in e]
    a, b = (e[0] if e[1] == node else e[1] for e in near[:2])
    pos = truth.copy()
    pos[node] = 0.5 * (pos[a] + pos[b])  # its two ranges pull along one line only
    kept = sorted([e for e in edges if node not in e] + [(min(node, a), max(node, a)), (min(node, b), max(node, b))])
    lay, usable, sorted_edges = problem_for(tuple(kept), make_gauge(N, 0, 1, 2, None))
    assert usable[node] and banded.structure(lay) is not None
    pos -= pos[0]
    pos[1, 1] = 0.0
    objective = Objective(lay, np.zeros(len(sorted_edges)))
    r, u, _ = objective.geometry(lay.pack(pos))
    normal, _ = normal_equations(lay, u, r, None)
    weak = integrity.unobservable(lay, normal)
    assert weak is not None and np.flatnonzero(weak).tolist() == [node]


@pytest.mark.parametrize("surveyed", [False, True])
def test_localizer_covariance_on_the_band_is_that_of_the_current_frame(strip: tuple[np.ndarray, list],
                                                                       surveyed: bool) -> None:
    """Cold and warm frames: every located node's covariance is sigma^2 (J^T J)^-1 of that
    frame's solution, J written out here; published nodes are within the gross-error bound."""
    truth, edges = strip
    fixed = {k: tuple(truth[k]) for k in ANCHORS} if surveyed else None
    data = frames(truth, edges, 3, seed=11)
    loc = Localizer(N, fixed=fixed)
    free = np.ones(2 * N, dtype=bool)
    if surveyed:
        free[[2 * k + a for k in ANCHORS for a in (0, 1)]] = False
        expected = truth
    else:
        free[[0, 1, 3]] = False
        expected = to_relative(truth)
    for frame in data:
        sol = loc.solve(frame)
        jac = jacobian(sol.positions, edges, free)
        cov = np.zeros((2 * N, 2 * N))
        cov[np.ix_(free, free)] = np.linalg.inv(jac.T @ jac) * SIGMA**2
        want = np.stack([cov[2 * k: 2 * k + 2, 2 * k: 2 * k + 2] for k in range(N)])
        np.testing.assert_allclose(sol.covariances, want, rtol=1e-8, atol=1e-14)
        lay, _, _ = problem_for(tuple(sorted(frame)), loc.gauge)
        assert isinstance(recent_factor(lay), banded.BandFactor)  # the band path ran
        good = sol.good_mask
        assert good.mean() > (0.9 if surveyed else 0.0)  # the relative frame: far nodes DEGENERATE
        spread = np.sqrt(np.trace(sol.covariances, axis1=1, axis2=2))
        assert (np.hypot(*(sol.positions - expected).T)[good] < np.maximum(0.3, 6 * spread[good])).all()
