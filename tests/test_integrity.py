"""Frames a live network produces: missing gauge edges, refused values, faults, surveyed
anchors, weights. Accuracy against known truth and the Cramer-Rao bound."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from sitl.layouts import layout
from uwb2mav.errors import LocalizationError
from uwb2mav.solver import integrity
from uwb2mav.solver.batch import solve_batch
from uwb2mav.solver.localization import Localizer, NodeFlag, crlb, solve
from uwb2mav.solver.threads import controller, single_thread

SIGMA = 0.03
ANCHORS = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 8.0], [0.0, 8.0]])
TAGS = np.array([[3.0, 2.0], [6.0, 5.0], [8.0, 1.5]])
CHI2_2D_95 = 5.991  # (2.45 sigma)^2


def exact(truth: np.ndarray, edges: list) -> dict:
    return {e: float(np.linalg.norm(truth[e[0]] - truth[e[1]])) for e in edges}


def noisy(truth: np.ndarray, edges: list, frames: int, seed: int, sigma: float | np.ndarray = SIGMA) -> list[dict]:
    rng = np.random.default_rng(seed)
    true = np.array([np.linalg.norm(truth[i] - truth[j]) for i, j in edges])
    return [dict(zip(edges, true + rng.normal(0, 1, len(edges)) * sigma, strict=True)) for _ in range(frames)]


def full(n: int) -> list:
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def test_the_issue_frames_solve_without_raising() -> None:
    square = layout("square", 4)
    # no origin-x_axis range: still rigid (two triangles on 2-3), solved in the gauge
    sol = solve({(0, 2): 3.0, (0, 3): 4.243, (1, 2): 4.243, (1, 3): 3.0, (2, 3): 3.0}, 4)
    np.testing.assert_allclose(sol.positions, square, atol=2e-3)
    # node 3 alone ranges: the frame cannot be fixed
    sol = solve({(0, 3): 3.0, (1, 3): 4.243, (2, 3): 3.0}, 4)
    assert (sol.flags & NodeFlag.UNDERDETERMINED).all() and np.isnan(sol.positions).all()
    assert np.isnan(sol.covariances).all() and not sol.success
    # four ranges, five unknowns: the four-cycle flexes; only the x-axis node's x is fixed (its
    # range to the origin), the other two are not observable
    sol = solve({(0, 1): 3.0, (1, 3): 3.0, (2, 3): 3.0, (0, 2): 3.0}, 4)
    assert sol.good(1) and sol.positions[1] == pytest.approx([3.0, 0.0])
    assert (sol.flags[2:] & NodeFlag.UNDERDETERMINED).all() and np.isnan(sol.positions[2:]).all()
    assert np.isnan(sol.covariances[2:]).all()
    # empty; one range (the gauge pair alone is located); a node with one range
    assert not solve({}, 5).good_mask.any()
    for frame in ({(0, 1): 2.0}, {(0, 1): 2.0, (1, 2): 2.0}):
        out = solve(frame, 5)
        assert out.good_mask.tolist() == [True, True, False, False, False]
        assert out.positions[1] == pytest.approx([2.0, 0.0])
    # a disconnected part: nodes 3-4-5 range among themselves only
    truth = layout("random", 6, size_m=6.0, seed=3)
    edges = [(0, 1), (0, 2), (1, 2), (3, 4), (3, 5), (4, 5)]
    sol = solve(exact(truth, edges), 6)
    np.testing.assert_allclose(sol.positions[:3], truth[:3], atol=1e-6)
    assert (sol.flags[3:] & NodeFlag.UNDERDETERMINED).all() and sol.good_mask[:3].all()


def test_ranges_that_cannot_be_ranges_are_refused_and_counted() -> None:
    truth = layout("square", 4)
    clean = exact(truth, full(4))
    bad = dict(clean)
    bad[(0, 3)] = float("nan")
    bad[(1, 2)] = 0.0
    bad[(2, 3)] = -1.0
    sol = solve(bad, 4)
    assert set(sol.refused) == {(0, 3), (1, 2), (2, 3)}
    assert (0, 3) not in sol.edges
    loc = Localizer(4, max_range_m=10.0)
    for value in (float("inf"), 1e6, 11.0, 3.0):
        loc.solve({**clean, (3, 0): value})
    assert loc.refused[(0, 3)] == 3 and sum(loc.refused.values()) == 3
    batch = solve_batch([bad, clean, {**clean, (0, 1): 400.0}], 4)
    assert batch.refused == {(0, 3): 1, (1, 2): 1, (2, 3): 1, (0, 1): 1}
    assert batch.good_mask[1].all()
    with pytest.raises(LocalizationError, match="max_range_m"):
        solve(clean, 4, max_range_m=0.0)


def test_surveyed_anchors_locate_tags_at_the_bound() -> None:
    truth = np.vstack([ANCHORS, TAGS])
    fixed = {k: (float(x), float(y)) for k, (x, y) in enumerate(ANCHORS)}
    edges = [(a, t) for a in range(4) for t in range(4, 7)]  # stock PANS: tags to anchors only
    frames = noisy(truth, edges, 1500, seed=11)
    bound = crlb(truth, edges, SIGMA, fixed=fixed)
    assert (bound[:4] == 0).all()
    loc = Localizer(7, fixed=fixed)
    sols = [loc.solve(f) for f in frames]
    est = np.array([s.positions for s in sols])
    # a fault-free frame fails the test with probability 1e-3; where no exclusion is
    # unambiguous its tags are withheld
    assert np.mean([s.good_mask.all() for s in sols]) > 0.995
    np.testing.assert_array_equal(est[:, :4], np.repeat(ANCHORS[None], len(frames), axis=0))
    rmse = np.sqrt(((est - truth) ** 2).sum(-1).mean(0))
    ratio = rmse[4:] / bound[4:]
    assert (ratio <= 1.05).all(), ratio
    err = est[:, 4:] - truth[4:]
    cov = np.array([s.covariances[4:] for s in sols])
    maha = np.einsum("fni,fnij,fnj->fn", err, np.linalg.inv(cov), err)
    assert 0.93 < (maha < CHI2_2D_95).mean() < 0.97  # honest covariances
    batch = solve_batch(frames, 7, fixed=fixed)
    np.testing.assert_allclose(batch.positions, est, atol=1e-6)


def test_one_fixed_node_translates_the_relative_frame() -> None:
    truth = layout("quadrilateral", 4)
    d = exact(truth, full(4))
    rel = solve(d, 4)
    moved = solve(d, 4, fixed={0: (5.0, -2.0)})
    np.testing.assert_allclose(moved.positions, rel.positions + [5.0, -2.0], atol=1e-9)
    # the fixed node as x_axis swaps roles with the origin: x_axis node 0 on +x from node 1
    swapped = solve(d, 4, fixed={1: (1.0, 1.0)})
    assert swapped.positions[1] == pytest.approx([1.0, 1.0])
    assert swapped.positions[0, 1] == pytest.approx(1.0) and swapped.positions[0, 0] > 1.0
    np.testing.assert_allclose(crlb(truth, full(4), SIGMA, fixed={0: (0.0, 0.0)}), crlb(truth, full(4), SIGMA))


def test_two_fixed_nodes_frame_and_side() -> None:
    truth = np.array([[1.0, 1.0], [5.0, 1.0], [2.0, 4.0], [4.0, 3.5], [3.0, -1.0]])
    fixed = {0: (1.0, 1.0), 1: (5.0, 1.0)}
    d = exact(truth, full(5))
    sol = solve(d, 5, positive_y=2, fixed=fixed)
    np.testing.assert_allclose(sol.positions, truth, atol=1e-6)
    assert sol.good_mask.all()
    # positive_y fixed: nothing picks the side of the anchors' line, every free node MIRROR
    sol = solve(d, 5, positive_y=1, x_axis=2, fixed=fixed)
    assert (sol.flags[2:] & NodeFlag.MIRROR).all() and sol.good_mask[:2].all()


def test_single_fault_is_excluded_and_unresolvable_ones_flagged() -> None:
    truth = layout("random", 8, size_m=6.0, seed=5)
    d = exact(truth, full(8))
    d[(2, 5)] += 0.8  # NLOS
    sol = solve(d, 8)
    assert sol.excluded == ((2, 5),) and sol.integrity is True
    assert sol.good_mask.all()
    np.testing.assert_allclose(sol.positions, truth, atol=1e-6)
    # four nodes, six ranges: one redundant range shows a fault but cannot say which
    square = layout("square", 4)
    d4 = exact(square, full(4))
    d4[(2, 3)] += 0.5
    sol = solve(d4, 4)
    assert sol.integrity is False and not sol.excluded
    assert (sol.flags[1:] & NodeFlag.INCONSISTENT).all() and not sol.good_mask[1:].any()
    loc = Localizer(4)
    loc.solve(exact(square, full(4)))
    assert not loc.solve(d4).good_mask[1:].any()


def test_a_warm_start_on_the_mirror_side_does_not_survive() -> None:
    # node 3 first ranges to 1 and 2 only (two neighbours, off the base line): placed on
    # either side; when its range to 0 arrives the tracked side must go if it is wrong
    truth = layout("quadrilateral", 4)
    first = {e: v for e, v in exact(truth, full(4)).items() if e != (0, 3)}
    wrong = truth.copy()
    a, b = truth[1], truth[2]
    dvec = (b - a) / np.linalg.norm(b - a)
    rel = truth[3] - a
    wrong[3] = a + 2 * (rel @ dvec) * dvec - rel
    loc = Localizer(4)
    loc.previous = wrong  # as if the first frames had placed it on the wrong side
    sol = loc.solve(first)
    assert sol.flags[3] & NodeFlag.MIRROR  # not confirmed by any frame: never published
    frames = noisy(truth, full(4), 20, seed=3)
    sols = [loc.solve(f) for f in frames]
    est = np.array([s.positions for s in sols])
    assert np.abs(est - truth).max() < 0.2
    assert all(s.good_mask.all() for s in sols[1:])


def test_mixed_sigma_reaches_the_weighted_bound() -> None:
    truth = layout("random", 8, size_m=8.0, seed=8)
    edges = full(8)
    rng = np.random.default_rng(12)
    four = rng.random(len(edges)) < 0.5  # half the edges ranged four times: sigma / 2
    sig = np.where(four, SIGMA / 2, SIGMA)
    frames = noisy(truth, edges, 3000, seed=13, sigma=sig)
    per_pair = dict(zip(edges, sig.tolist(), strict=True))
    weighted = solve_batch(frames, 8, sigma=per_pair)
    plain = solve_batch(frames, 8, sigma=SIGMA)
    bound = crlb(truth, edges, sig)
    rmse_w = np.sqrt(((weighted.positions - truth) ** 2).sum(-1).mean(0))
    rmse_p = np.sqrt(((plain.positions - truth) ** 2).sum(-1).mean(0))
    ratio = rmse_w[1:].mean() / bound[1:].mean()
    assert abs(ratio - 1) < 0.02, ratio
    assert rmse_p[1:].mean() > 1.03 * rmse_w[1:].mean()  # one sigma for all loses accuracy
    # the per-frame path takes the same weights in all three forms
    f = frames[0]
    by_map = solve(f, 8, sigma=per_pair)
    by_array = solve(f, 8, sigma=[per_pair[k] for k in sorted(f)])
    np.testing.assert_allclose(by_map.positions, by_array.positions, atol=1e-12)
    np.testing.assert_allclose(by_map.positions, weighted.positions[0], atol=1e-6)
    scaled = solve(f, 8, sigma={k: 2 * v for k, v in per_pair.items()})
    np.testing.assert_allclose(scaled.positions, by_map.positions, atol=1e-9)
    np.testing.assert_allclose(scaled.covariances, 4 * by_map.covariances, rtol=1e-6)
    with pytest.raises(LocalizationError, match="one per range"):
        solve(f, 8, sigma=[SIGMA] * 3)
    with pytest.raises(LocalizationError, match="no standard deviation"):
        solve(f, 8, sigma={(0, 1): SIGMA})


def test_robust_loss_on_uncalibrated_ranges_warns_once(caplog: pytest.LogCaptureFixture) -> None:
    import uwb2mav.solver.localization as loc_module

    loc_module._warned_uncalibrated = False
    truth = layout("square", 4)
    with caplog.at_level(logging.WARNING, logger="uwb2mav.solver.localization"):
        solve(exact(truth, full(4)), 4, loss="arctan", calibrated=True)
        assert not caplog.records
        for _ in range(3):
            solve(exact(truth, full(4)), 4, loss="arctan", calibrated=False)
        Localizer(4, loss="cauchy", calibrated=False)
    assert len(caplog.records) == 1 and "uncalibrated" in caplog.records[0].message


def test_per_frame_solve_runs_on_one_blas_thread() -> None:
    with single_thread():
        inside = [i["num_threads"] for i in controller().info() if i["user_api"] == "blas"]
        with single_thread():
            pass
        again = [i["num_threads"] for i in controller().info() if i["user_api"] == "blas"]
    assert inside and all(n == 1 for n in inside) and again == inside


def test_covariances_are_honest_on_a_sparse_network() -> None:
    truth = layout("random", 10, size_m=8.0, seed=21)
    rng = np.random.default_rng(22)
    edges = [e for e in full(10) if rng.random() < 0.55]
    frames = noisy(truth, edges, 800, seed=23)
    batch = solve_batch(frames, 10)
    good = batch.good_mask[:, 2:]  # origin and x_axis have fixed coordinates
    assert good.mean() > 0.5
    err = np.nan_to_num(batch.positions[:, 2:] - truth[2:])
    cov = np.where(good[..., None, None], batch.covariances[:, 2:], np.eye(2))
    maha = np.einsum("fni,fnij,fnj->fn", err, np.linalg.inv(cov), err)
    inside = (maha[good] < CHI2_2D_95).mean()
    assert 0.93 < inside < 0.97, inside


def _range_curvature(node: np.ndarray, neighbours: np.ndarray, cov: np.ndarray, sigma: float) -> float:
    """Max over the covariance ellipse's principal axes and diagonals of |second difference|
    over |first difference| of the node's ranges (in range sigmas), by finite differences of
    the distances themselves."""
    vals, vecs = np.linalg.eigh(cov)
    axes = vecs * np.sqrt(vals)
    step = 1e-3
    best = 0.0
    for angle in np.radians([0.0, 45.0, 90.0, 135.0]):
        delta = axes @ np.array([np.cos(angle), np.sin(angle)])
        dist = [np.hypot(*(node + t * step * delta - neighbours).T) for t in (-1, 0, 1)]
        first = (dist[2] - dist[0]) / (2 * step) / sigma
        second = (dist[2] - 2 * dist[1] + dist[0]) / step**2 / sigma
        best = max(best, float(np.linalg.norm(second) / np.linalg.norm(first)))
    return best


def test_curvature_is_the_ranges_second_order_term_over_the_first() -> None:
    from uwb2mav.solver.flags import nonlinearity
    from uwb2mav.solver.problem import make_gauge, problem_for

    anchors = {0: (0.0, 0.0), 1: (4.0, 1.0), 2: (10.0, 0.0)}
    neighbours = np.array(list(anchors.values()))
    gauge = make_gauge(4, 0, 1, 3, anchors)
    layout_, _, edges = problem_for(((0, 3), (1, 3), (2, 3)), gauge)
    for h in (1.2, 3.0, 6.0):
        node = np.array([5.0, h])
        unit = (node - neighbours) / np.hypot(*(node - neighbours).T)[:, None]
        cov = np.linalg.inv(unit.T @ unit) * SIGMA**2
        positions = np.vstack([neighbours, node])[None]
        covariances = np.zeros((1, 4, 2, 2))
        covariances[0, 3] = cov
        fitted = np.hypot(*(node - neighbours).T)[None]
        kappa = nonlinearity(positions, covariances, layout_, fitted)[0]
        assert kappa[:3].tolist() == [0.0, 0.0, 0.0]  # fixed: no displacement
        assert kappa[3] == pytest.approx(_range_curvature(node, neighbours, cov, SIGMA), rel=1e-4)
    # near a line of neighbours (symmetric about the node): the sigma across the line over
    # the distance to it
    line = np.array([[0.0, 0.0], [2.0, 0.0], [8.0, 0.0], [10.0, 0.0]])
    node = np.array([5.0, 0.2])
    unit = (node - line) / np.hypot(*(node - line).T)[:, None]
    cov = np.linalg.inv(unit.T @ unit) * SIGMA**2
    positions = np.vstack([line, node])[None]
    covariances = np.zeros((1, 5, 2, 2))
    covariances[0, 4] = cov
    gauge = make_gauge(5, 0, 1, 4, {k: tuple(p) for k, p in enumerate(line)})
    layout_, _, _ = problem_for(tuple((k, 4) for k in range(4)), gauge)
    kappa = nonlinearity(positions, covariances, layout_, np.hypot(*(node - line).T)[None])[0, 4]
    assert kappa == pytest.approx(np.sqrt(cov[1, 1]) / 0.2, rel=0.03)


def test_a_node_in_the_ranges_nonlinear_regime_is_withheld() -> None:
    """A tag ranging to three anchors spread along x, 1.2 m off their line: its ranges' curvature
    over its sigma is beyond the limit, DEGENERATE on every frame (batch and Localizer alike);
    3 m off, published at the bound."""
    from uwb2mav.solver.flags import CURVATURE_LIMIT

    anchors = {0: (0.0, 0.0), 1: (4.0, 1.0), 2: (10.0, 0.0)}
    edges = [(0, 3), (1, 3), (2, 3)]
    for h, withheld in ((1.2, True), (3.0, False)):
        truth = np.array([*anchors.values(), (5.0, h)])
        data = noisy(truth, edges, 400, 7)
        sol = solve_batch(data, 4, positive_y=3, fixed=anchors)
        loc = Localizer(4, positive_y=3, fixed=anchors)
        per_frame = np.array([loc.solve(frame).flags for frame in data[:40]])
        np.testing.assert_array_equal(per_frame[:, 3], sol.flags[:40, 3])
        bound = crlb(truth, edges, SIGMA, fixed=anchors)[3]
        err = np.hypot(*(sol.positions[:, 3] - truth[3]).T)
        # the curvature at the truth, over the bound's ellipse, decides (finite differences)
        unit = (truth[3] - truth[:3]) / np.hypot(*(truth[3] - truth[:3]).T)[:, None]
        at_truth = _range_curvature(truth[3], truth[:3], np.linalg.inv(unit.T @ unit) * SIGMA**2, SIGMA)
        assert (at_truth > 1.5 * CURVATURE_LIMIT) if withheld else (at_truth < CURVATURE_LIMIT / 2), at_truth
        if withheld:
            assert (sol.flags[:, 3] & NodeFlag.DEGENERATE).all()
        else:
            assert sol.good_mask[:, 3].mean() > 0.99
            assert np.sqrt(np.mean(err[sol.good_mask[:, 3]] ** 2)) / bound <= 1.1


def test_the_curvature_screen_never_passes_a_node_beyond_the_limit() -> None:
    """``_surely_linear`` skips the direction search only when its bound is below the limit:
    over random layouts, edge subsets, weights and covariance scales (some far into the
    nonlinear regime), it never passes a frame where ``nonlinearity`` exceeds CURVATURE_LIMIT,
    and it does pass well-conditioned frames (the screen is worth having)."""
    from uwb2mav.solver.flags import _COMPLEX, CURVATURE_LIMIT, _surely_linear, nonlinearity
    from uwb2mav.solver.problem import make_gauge, problem_for

    rng = np.random.default_rng(5)
    passed = 0
    for trial in range(300):
        n = int(rng.integers(4, 9))
        truth = rng.uniform(0, 8, (n, 2))
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n) if rng.random() < 0.7]
        gauge = make_gauge(n, 0, 1, 2, None)
        lay, _, edges = problem_for(tuple(pairs), gauge)
        if lay is None or not len(lay.inc_node):
            continue
        fitted = np.array([np.hypot(*(truth[i] - truth[j])) for i, j in edges])[None]
        a = rng.normal(size=(n, 2, 2))
        cov = (a @ a.transpose(0, 2, 1) + 0.1 * np.eye(2)) * (10.0 ** rng.uniform(-7, -1))
        weights = rng.uniform(0.25, 4.0, len(edges)) if trial % 2 else None
        z = truth @ _COMPLEX
        k, other = lay.inc_node, lay.inc_other
        u2 = ((z[k] - z[other]) / fitted[0, lay.inc_edge]) ** 2
        spread = lay.incidence_sum(u2[None, None])[0]
        nodes = lay.degree > 2
        if not nodes.any():
            continue
        screen = _surely_linear(cov[None], lay, spread, fitted, weights, nodes)
        kappa = nonlinearity(truth[None], cov[None], lay, fitted, weights)[0]
        if screen:
            passed += 1
            assert kappa[nodes].max() < CURVATURE_LIMIT, (trial, kappa[nodes].max())
    assert passed > 30


def test_float_test_gives_the_array_tests_verdict() -> None:
    """``integrity.passes_floats`` (the warm path's test) against ``passes``, also with the sum
    scaled onto the limit, where the two sums' rounding could differ."""
    rng = np.random.default_rng(4)
    on_limit = 0
    for dof in (1, 2, 5, 9):
        limit = integrity.chi2_limit(dof)
        for _ in range(300):
            scaled = rng.normal(0.0, 0.03, dof + 5)
            if rng.random() < 0.4:
                scaled = scaled * np.sqrt(limit / float((scaled / 0.03) @ (scaled / 0.03)))
                on_limit += 1
            want = integrity.passes(scaled, 0.03, None, 5)
            assert integrity.passes_floats(scaled.tolist(), 0.03, dof) is want
    assert on_limit > 100
    assert integrity.passes_floats([0.01, 0.02], 0.03, 0) is None
