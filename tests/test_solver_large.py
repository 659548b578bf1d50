"""Large networks (problem.LARGE_PARAMS parameters and more) take their own numerical path: the
normal matrix written block by block, one Cholesky factor shared by the rank test, the
covariance and the next frame's chord steps. Checked here against independent algebra."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from sitl.layouts import layout
from uwb2mav.solver.localization import Localizer, crlb, solve
from uwb2mav.solver.problem import LARGE_PARAMS, make_gauge, normal_equations, problem_for

SIGMA = 0.03
N = 60


@pytest.fixture(scope="module")
def mesh() -> tuple[np.ndarray, list]:
    truth = layout("random", N, size_m=24.0, seed=5)
    edges = [(i, j) for i in range(N) for j in range(i + 1, N) if np.linalg.norm(truth[i] - truth[j]) < 8.0]
    return truth, edges


def frames(truth: np.ndarray, edges: list, count: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    true = np.array([np.linalg.norm(truth[i] - truth[j]) for i, j in edges])
    return [dict(zip(edges, true + rng.normal(0, SIGMA, len(edges)), strict=True)) for _ in range(count)]


def jacobian(positions: np.ndarray, edges: list) -> np.ndarray:
    """d(edge length)/d(x0, y0, x1, y1, ...) of every edge, written out, with the gauge's fixed
    coordinates (node 0's x and y, node 1's y) removed."""
    jac = np.zeros((len(edges), 2 * len(positions)))
    for row, (i, j) in enumerate(edges):
        d = positions[i] - positions[j]
        unit = d / np.linalg.norm(d)
        jac[row, 2 * i: 2 * i + 2] = unit
        jac[row, 2 * j: 2 * j + 2] = -unit
    return np.delete(jac, [0, 1, 3], axis=1)


def unpacked(x: np.ndarray) -> np.ndarray:
    pos = np.zeros((N, 2))
    pos[1, 0] = x[0]
    pos[2:] = x[1:].reshape(-1, 2)
    return pos


def fitted_minus_measured(x: np.ndarray, edges: list, frame: dict) -> np.ndarray:
    pos = unpacked(x)
    ends = np.array(edges)
    return np.linalg.norm(pos[ends[:, 0]] - pos[ends[:, 1]], axis=1) - np.array([frame[e] for e in edges])


def test_mesh_is_large(mesh: tuple[np.ndarray, list]) -> None:
    truth, edges = mesh
    lay, _, _ = problem_for(tuple(edges), make_gauge(N, 0, 1, 2, None))
    assert lay is not None and lay.n_params >= LARGE_PARAMS and lay.edge_blocks is None


def test_normal_matrix_blocks_equal_the_jacobian_product(mesh: tuple[np.ndarray, list]) -> None:
    truth, edges = mesh
    lay, _, sorted_edges = problem_for(tuple(edges), make_gauge(N, 0, 1, 2, None))
    rng = np.random.default_rng(1)
    pos = truth - truth[0] + rng.normal(0, 0.1, truth.shape)
    pos[0] = 0.0
    pos[1, 1] = 0.0
    diff = pos[lay.ei] - pos[lay.ej]
    u = diff / np.linalg.norm(diff, axis=1)[:, None]
    r = rng.normal(0, SIGMA, len(sorted_edges))
    w = rng.uniform(0.2, 1.0, len(sorted_edges))
    jac = jacobian(pos, list(sorted_edges))
    for weights in (None, w):
        normal, grad = normal_equations(lay, u, r, weights)
        jw = jac.T if weights is None else jac.T * weights
        np.testing.assert_allclose(normal, jw @ jac, rtol=0, atol=1e-12)
        np.testing.assert_allclose(grad, jw @ r, rtol=0, atol=1e-12)


def test_cold_and_warm_frames_reach_trfs_minimum_with_the_covariance_at_it(mesh: tuple[np.ndarray, list]) -> None:
    truth, edges = mesh
    data = frames(truth, edges, 3, seed=2)
    expected = to_relative(truth)
    bound = crlb(truth, edges, SIGMA)
    loc = Localizer(N)
    for k, frame in enumerate(data):
        sol = solve(frame, N) if k == 0 else loc.solve(frame)
        if k == 0:
            loc.solve(frame)
        assert sol.good_mask.all()
        # trf itself, from the truth, on the same ranges: the same minimum
        x0 = np.concatenate([[expected[1, 0]], expected[2:].reshape(-1)])
        ref = least_squares(fitted_minus_measured, x0, jac=lambda x, *_: jacobian(unpacked(x), edges),
                            args=(edges, frame), method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-12)
        got = np.concatenate([[sol.positions[1, 0]], sol.positions[2:].reshape(-1)])
        np.testing.assert_allclose(got, ref.x, rtol=0, atol=1e-6)
        assert np.hypot(*(sol.positions - expected).T).max() < max(0.3, 6 * bound.max())
        jac = jacobian(sol.positions, edges)
        cov = np.linalg.inv(jac.T @ jac) * SIGMA**2
        np.testing.assert_allclose(sol.covariances[1, 0, 0], cov[0, 0], rtol=1e-8)
        for node in (2, 17, N - 1):
            a = 2 * node - 3
            np.testing.assert_allclose(sol.covariances[node], cov[a:a + 2, a:a + 2], rtol=1e-8, atol=1e-14)


def to_relative(points: np.ndarray) -> np.ndarray:
    """The gauge's frame written out: node 0 at the origin, node 1 on +x, node 2 above."""
    p = points - points[0]
    ang = np.arctan2(p[1, 1], p[1, 0])
    c, s = np.cos(ang), np.sin(ang)
    p = p @ np.array([[c, -s], [s, c]])
    if p[2, 1] < 0:
        p[:, 1] *= -1
    return p
