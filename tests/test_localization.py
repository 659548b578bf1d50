"""Localization accuracy against known truth and the Cramer-Rao bound."""

from __future__ import annotations

import numpy as np
import pytest

from sitl.layouts import layout
from uwb2mav.errors import LocalizationError
from uwb2mav.solver.batch import solve_batch
from uwb2mav.solver.geometry import to_gauge
from uwb2mav.solver.localization import Localizer, NodeFlag, crlb, solve

SIGMA = 0.03
SIX = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
FIVE = SIX[:5]  # the paper's: no 2-3 range


def simulate(truth: np.ndarray, edges: list, frames: int, seed: int, sigma: float = SIGMA,
             outlier_p: float = 0.0, outlier_m: float = 0.3) -> list[dict]:
    rng = np.random.default_rng(seed)
    true = np.array([np.linalg.norm(truth[i] - truth[j]) for i, j in edges])
    noise = rng.normal(0, sigma, (frames, len(edges)))
    noise += (rng.random((frames, len(edges))) < outlier_p) * outlier_m
    return [dict(zip(edges, true + row, strict=True)) for row in noise]


def rmse(estimates: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.sqrt(((estimates - truth) ** 2).sum(-1).mean(0))


@pytest.mark.parametrize("shape", ["square", "rectangle", "quadrilateral"])
@pytest.mark.parametrize("edges", [SIX, FIVE], ids=["six-edges", "paper-five-edges"])
def test_joint_rmse_within_ten_percent_of_crlb(shape: str, edges: list) -> None:
    truth = layout(shape, 4)
    frames = simulate(truth, edges, 2000, seed=hash((shape, len(edges))) % 1000)
    loc = Localizer(4)
    est = np.array([loc.solve(f).positions for f in frames])
    bound = crlb(truth, edges, SIGMA)
    ratio = rmse(est, truth)[1:] / bound[1:]
    assert np.all(np.abs(ratio - 1) < 0.10), ratio
    assert rmse(est, truth)[0] == 0.0


def test_seed_mode_is_the_paper_method() -> None:
    truth = layout("square", 4)
    frames = simulate(truth, FIVE, 300, seed=2)
    for f in frames:
        sol = solve(f, 4, mode="seed")
        assert sol.positions[1, 1] == 0.0
        assert sol.positions[1, 0] == pytest.approx(f[(0, 1)])
        assert np.all(sol.positions[0] == 0.0)
        # each free node fits its two ranges to nodes 0 and 1 exactly (two equations, two unknowns)
        for k in (2, 3):
            assert np.linalg.norm(sol.positions[k]) == pytest.approx(f[(0, k)], abs=1e-6)
            assert np.linalg.norm(sol.positions[k] - sol.positions[1]) == pytest.approx(f[(1, k)], abs=1e-6)
    # with all six edges, joint uses the sixth and beats seed, which ignores it
    frames6 = simulate(truth, SIX, 1000, seed=3)
    seed = np.array([solve(f, 4, mode="seed").positions for f in frames6])
    joint = np.array([solve(f, 4, initial=truth).positions for f in frames6])
    assert rmse(joint, truth)[2:].mean() < 0.9 * rmse(seed, truth)[2:].mean()


def test_noise_free_sixteen_nodes_fully_connected() -> None:
    truth = layout("random", 16, size_m=10.0, seed=4)
    edges = [(i, j) for i in range(16) for j in range(i + 1, 16)]
    exact = {e: float(np.linalg.norm(truth[e[0]] - truth[e[1]])) for e in edges}
    sol = solve(exact, 16)  # first frame: classical MDS, then trf
    assert sol.success
    np.testing.assert_allclose(sol.positions, truth, atol=1e-6)
    assert np.all(sol.flags == 0)
    frames = simulate(truth, edges, 300, seed=5)
    est = np.array([solve(f, 16, initial=truth).positions for f in frames])
    ratio = rmse(est, truth)[1:] / crlb(truth, edges, SIGMA)[1:]
    assert 0.8 < ratio.mean() < 1.1


def test_robust_loss_against_nlos_outliers() -> None:
    truth = layout("circle", 8, size_m=3.0)
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8)]
    frames = simulate(truth, edges, 1500, seed=6, outlier_p=0.05, outlier_m=0.3)
    bound = crlb(truth, edges, SIGMA)
    plain = solve_batch(frames, 8, loss="linear")
    robust = solve_batch(frames, 8, loss="arctan")
    ratio_plain = rmse(plain.positions, truth)[1:] / bound[1:]
    ratio_robust = rmse(robust.positions, truth)[1:] / bound[1:]
    assert np.all(ratio_robust < 1.25), ratio_robust
    assert np.all(ratio_plain > 1.8), ratio_plain  # without it the outliers double the error


def test_no_mirror_flip_from_noisy_initial_guesses() -> None:
    rng = np.random.default_rng(7)
    for shape, edges in (("square", SIX), ("quadrilateral", FIVE)):
        truth = layout(shape, 4)
        frames = simulate(truth, edges, 5000, seed=8)
        worst = 0.0
        for f in frames:
            guess = truth + rng.normal(0, 0.5, truth.shape)
            worst = max(worst, float(np.abs(solve(f, 4, initial=guess).positions - truth).max()))
        assert worst < 0.3, (shape, worst)  # a flip would put a node metres away


def test_flags() -> None:
    truth = np.array([[0, 0], [4, 0], [1, 3], [3, 2.5], [2, 0.001]])
    d = {e: float(np.linalg.norm(truth[e[0]] - truth[e[1]])) for e in
         [(0, 1), (0, 2), (1, 2), (0, 3), (1, 3), (2, 3), (0, 4), (1, 4)]}
    sol = solve(d, 5)
    assert sol.flags[4] & NodeFlag.DEGENERATE  # on the line between its only neighbours
    assert sol.flags[3] == 0 and sol.flags[2] == 0
    # node 3 with two neighbours (1 and 2) and no prior: its mirror image fits as well
    sol5 = solve({e: v for e, v in d.items() if e not in [(0, 3)]}, 5)
    assert sol5.flags[3] & NodeFlag.MIRROR
    assert not sol5.good(3)
    tracked = solve({e: v for e, v in d.items() if e not in [(0, 3)]}, 5, initial=truth)
    assert not tracked.flags[3] & NodeFlag.MIRROR
    np.testing.assert_allclose(tracked.positions[3], truth[3], atol=1e-6)
    # ranging only to origin and x_axis: the paper's convention puts it on positive_y's side;
    # without the convention it could be on either
    base = solve({e: v for e, v in d.items() if e not in [(2, 3)]}, 5)
    assert base.flags[3] == 0
    np.testing.assert_allclose(base.positions[3], truth[3], atol=1e-6)
    base = solve({e: v for e, v in d.items() if e not in [(2, 3)]}, 5, same_side=False)
    assert base.flags[3] & NodeFlag.MIRROR
    # a node with one range cannot be located; the rest still solve
    part = {(0, 1): 4.0, (0, 2): d[(0, 2)], (1, 2): d[(1, 2)], (2, 3): d[(2, 3)]}
    sol = solve(part, 5)
    assert sol.flags[3] & NodeFlag.UNDERDETERMINED and sol.flags[4] & NodeFlag.UNDERDETERMINED
    assert np.isnan(sol.positions[3]).all()
    np.testing.assert_allclose(sol.positions[:3], truth[:3], atol=1e-6)
    assert sol.good(2) and not sol.good(3)
    assert np.isnan(sol.covariances[3:]).all() and np.isfinite(sol.covariances[:3]).all()
    warm = solve(part, 5, initial=truth)  # the warm-started path marks them the same way
    assert np.isnan(warm.covariances[3:]).all() and warm.flags[3] & NodeFlag.UNDERDETERMINED


def test_crlb_takes_one_sigma_per_edge() -> None:
    truth = layout("square", 4)
    same = crlb(truth, SIX, [SIGMA] * 6)
    np.testing.assert_allclose(same, crlb(truth, SIX, SIGMA))
    np.testing.assert_allclose(crlb(truth, SIX, SIGMA / np.sqrt(2)), same / np.sqrt(2))
    worse = crlb(truth, SIX, [SIGMA] * 5 + [10 * SIGMA])  # a noisy (2, 3) edge: nodes 2 and 3 lose the most
    assert (worse >= same - 1e-12).all() and worse[3] > same[3] * 1.05
    with pytest.raises(LocalizationError, match="one per edge"):
        crlb(truth, SIX, [SIGMA] * 5)


def test_covariance_matches_crlb_and_gauge() -> None:
    truth = layout("rectangle", 4)
    exact = {e: float(np.linalg.norm(truth[e[0]] - truth[e[1]])) for e in SIX}
    sol = solve(exact, 4)
    bound = crlb(truth, SIX, SIGMA)
    np.testing.assert_allclose(np.sqrt(np.trace(sol.covariances, axis1=1, axis2=2)), bound, rtol=1e-6)
    assert np.all(sol.covariances[0] == 0.0)
    assert sol.covariances[1, 1, 1] == 0.0 and sol.covariances[1, 0, 0] > 0


def test_gauge_and_input_validation() -> None:
    truth = layout("square", 4)
    exact = {e: float(np.linalg.norm(truth[e[0]] - truth[e[1]])) for e in SIX}
    # a different gauge gives the same shape in its own frame
    sol = solve(exact, 4, origin=3, x_axis=2, positive_y=0)
    np.testing.assert_allclose(sol.positions, to_gauge(truth, 3, 2, 0), atol=1e-6)
    with pytest.raises(LocalizationError, match="three different nodes"):
        solve(exact, 4, origin=0, x_axis=1, positive_y=1)
    with pytest.raises(LocalizationError, match="loss"):
        solve(exact, 4, loss="l2")
    with pytest.raises(LocalizationError, match="node ids must be in 0..3"):
        solve({(0, 7): 1.0, **exact}, 4)
    with pytest.raises(LocalizationError, match="initial"):
        solve(exact, 4, initial=np.zeros((3, 2)))


@pytest.mark.parametrize("loss, n", [("linear", 4), ("soft_l1", 4), ("huber", 4), ("arctan", 8)])
def test_batch_agrees_with_per_frame(loss: str, n: int) -> None:
    # arctan is not convex: with four nodes and one redundant range a frame can have two
    # minima, and which one a solver reaches depends on where it starts; eight nodes leave none
    truth = layout("quadrilateral", 4) if n == 4 else layout("circle", n)
    edges = [(i, j) for i in range(n) for j in range(i + 1, n)]
    rng = np.random.default_rng(9)
    frames = []
    for f in range(600):
        moved = truth.copy()
        moved[2:] += np.c_[0.3 * np.sin(f / 50 + np.arange(n - 2)), 0.2 * np.cos(f / 40 + np.arange(n - 2))]
        frame = {e: float(np.linalg.norm(moved[e[0]] - moved[e[1]]) + rng.normal(0, SIGMA)) for e in edges}
        if f % 7 == 0:
            del frame[(2, 3)]
        frames.append(frame)
    loc = Localizer(n, loss=loss)
    per = [loc.solve(f) for f in frames]
    batch = solve_batch(frames, n, loss=loss)
    np.testing.assert_allclose(batch.positions, np.array([s.positions for s in per]), atol=1e-6)
    np.testing.assert_array_equal(batch.flags, np.array([s.flags for s in per]))
    np.testing.assert_allclose(batch.residual_rms, [s.residual_rms for s in per], atol=1e-6)
    np.testing.assert_allclose(batch.covariances, np.array([s.covariances for s in per]), rtol=1e-4, atol=1e-12)
