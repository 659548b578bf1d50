"""The unrolled kernels of small layouts against the numpy predictor and covariance they stand in for."""

from __future__ import annotations

import numpy as np
import pytest

from uwb2mav.solver import integrity, joint, unrolled
from uwb2mav.solver.problem import Objective, make_gauge, parameter_covariance, problem_for


def _case(name: str) -> tuple:
    rng = np.random.default_rng(5)
    truth = np.array([[0.0, 0.0], [3.0, 0.0], [0.2, 2.8], [3.1, 3.2], [1.4, 5.0]])
    n = len(truth)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    fixed = None
    if name == "one fixed node":
        fixed = {0: (10.0, -4.0)}
        truth = truth + (10.0, -4.0)
    if name == "surveyed":
        fixed = {0: (0.0, 0.0), 1: (3.0, 0.0), 3: (3.1, 3.2)}
    if name == "node 4 missing":
        pairs = [p for p in pairs if 4 not in p]
    if name == "sparse":
        pairs = [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (2, 4), (3, 4)]
    gauge = make_gauge(n, 0, 1, 2, fixed, same_side=False)
    layout, _, edges = problem_for(tuple(pairs), gauge)
    measured = np.array([np.hypot(*(truth[i] - truth[j])) for i, j in edges]) + rng.normal(0, 0.03, len(edges))
    scale = rng.uniform(0.5, 2.0, len(edges)) if name == "per-edge sigma" else None
    start = truth + rng.normal(0, 0.1, truth.shape)
    return layout, measured, scale, layout.pack(start)


CASES = ["relative", "one fixed node", "surveyed", "node 4 missing", "sparse", "per-edge sigma"]


@pytest.mark.parametrize("name", CASES)
def test_kernels_take_the_numpy_predictors_steps(name: str) -> None:
    layout, measured, scale, x0 = _case(name)
    kern = unrolled._compiled(layout, scale is not None)
    plain = Objective(layout, measured, scale)
    x_ref, normal_ref, cost_ref = joint.predict(plain, x0, "linear", 1.0)
    fast = Objective(layout, measured, scale)
    fast.kernels = kern
    x, normal, cost = joint.predict(fast, x0, "linear", 1.0)
    assert normal_ref is not None and normal is not None
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(normal, normal_ref, rtol=1e-12, atol=1e-14)
    assert cost == pytest.approx(cost_ref, rel=1e-10, abs=1e-18)
    r, u, lengths = fast.final_geometry(x)
    r_ref, u_ref, lengths_ref = plain.final_geometry(x_ref)
    np.testing.assert_allclose(r, r_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(lengths, lengths_ref, rtol=0, atol=1e-12)
    # the converged gradient is trf's: below gtol
    jac = layout.jacobian(u)
    assert np.abs(jac.T @ r).max() < joint.GTOL


@pytest.mark.parametrize("name", CASES)
def test_kernel_covariance_is_the_inverse_of_the_normal_matrix(name: str) -> None:
    layout, measured, scale, x0 = _case(name)
    fast = Objective(layout, measured, scale)
    fast.kernels = unrolled._compiled(layout, scale is not None)
    _, normal, _ = joint.predict(fast, x0, "linear", 1.0)
    kept = fast.kernel_normal
    assert kept is not None and kept[0] is normal
    out = unrolled.covariance(fast.kernels, kept[1], 0.05, integrity.RANK_TOL)
    assert out is not None
    inverse, cov = out
    _, cov_ref = parameter_covariance(layout, normal)
    np.testing.assert_allclose(np.array(inverse).reshape(normal.shape) @ normal, np.eye(len(normal)), atol=1e-9)
    np.testing.assert_allclose(np.nan_to_num(cov), np.nan_to_num(cov_ref * 0.05**2), rtol=1e-9, atol=1e-15)
    assert np.array_equal(np.isnan(cov), np.isnan(cov_ref))


def test_singular_normal_matrix_is_left_to_the_general_path() -> None:
    layout, measured, scale, x0 = _case("relative")
    kern = unrolled._compiled(layout, False)
    k = layout.n_params
    singular = np.zeros((k, k))
    singular[: k - 1, : k - 1] = np.eye(k - 1)
    assert unrolled.covariance(kern, tuple(singular.reshape(-1).tolist()), 0.05, integrity.RANK_TOL) is None
    nearly = np.eye(k)  # two parameters that move together: full rank only to 1e-11
    nearly[0, 1] = nearly[1, 0] = 1 - 1e-11
    assert unrolled.covariance(kern, tuple(nearly.reshape(-1).tolist()), 0.05, integrity.RANK_TOL) is None


def test_kernels_only_for_small_layouts_seen_before() -> None:
    layout, _, _, _ = _case("sparse")
    unrolled._uses.pop(id(layout), None)
    assert [unrolled.kernels(layout, False) is None for _ in range(unrolled.UNROLL_AFTER + 1)] == \
        [True] * unrolled.UNROLL_AFTER + [False]
    n = 8
    big, _, _ = problem_for(tuple((i, j) for i in range(n) for j in range(i + 1, n)), make_gauge(n, 0, 1, 2, None))
    assert big.n_params > unrolled.UNROLL_PARAMS
    assert all(unrolled.kernels(big, False) is None for _ in range(unrolled.UNROLL_AFTER + 2))


@pytest.mark.parametrize("name", ["relative", "per-edge sigma"])
def test_a_start_at_the_last_solution_reuses_its_geometry_exactly(name: str) -> None:
    layout, measured, scale, x0 = _case(name)
    kern = unrolled._compiled(layout, scale is not None)
    first = Objective(layout, measured, scale)
    first.kernels = kern
    x1, _, _ = joint.predict(first, x0, "linear", 1.0)
    assert kern.last[0] is not None and kern.last[0][0] == tuple(x1.tolist())
    # the next frame's ranges, from the last solution: with the kept geometry and without
    again = measured + np.random.default_rng(1).normal(0, 0.03, len(measured))
    s = None if scale is None else tuple(scale.tolist())
    args = (tuple(x1.tolist()), again.tolist(), s, (joint.GTOL / 2) ** 2, joint.STEP_DONE, 20)
    with_prev = kern.run(*args, kern.last[0][2])
    without = kern.run(*args, None)
    assert with_prev == without
    assert with_prev[0] == 0


@pytest.mark.parametrize("name", CASES)
def test_blocks_are_the_inverses_blocks_to_the_bit(name: str) -> None:
    layout, measured, scale, x0 = _case(name)
    fast = Objective(layout, measured, scale)
    fast.kernels = kern = unrolled._compiled(layout, scale is not None)
    joint.predict(fast, x0, "linear", 1.0)
    normal = fast.kernel_normal[1]  # type: ignore[index]
    low, _, full = kern.inverse(normal, 0.05**2)  # type: ignore[misc]
    assert kern.blocks(normal, 0.05**2) == (low, full)
    singular = tuple(0.0 for _ in normal)
    assert kern.blocks(singular, 1.0) is None and kern.inverse(singular, 1.0) is None


def test_ready_gives_the_kernels_only_where_kernels_would_and_counts_nothing() -> None:
    gauge = make_gauge(4, 0, 1, 2, {0: (1.25, -7.5)})  # a layout no other test has used
    layout, _, _ = problem_for(((0, 1), (0, 2), (1, 2), (0, 3), (1, 3), (2, 3)), gauge)
    assert layout is not None
    answers = []
    for _ in range(unrolled.UNROLL_AFTER + 2):
        before = unrolled.ready(layout, False)
        for _ in range(3):
            assert unrolled.ready(layout, False) is before  # no use counted
        answers.append((before, unrolled.kernels(layout, False)))
    for ready, counted in answers:
        assert ready is None or ready is counted
    assert answers[-1][0] is not None and answers[-1][0] is answers[-1][1]
    assert [a[1] is None for a in answers] == [True] * unrolled.UNROLL_AFTER + [False, False]
