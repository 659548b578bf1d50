"""The per-frame Localizer and the paper's seed mode on noise-free ranges of a literal
layout: positions, flags, reset counting, the side a two-neighbour node is kept on.
Fast, so that ``make mutate`` can run them against every mutant of localization.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from uwb2mav.errors import LocalizationError
from uwb2mav.solver.flags import NodeFlag
from uwb2mav.solver.localization import Localizer, solve

QUAD = np.array([[0.0, 0.0], [3.0, 0.0], [0.9, 2.7], [3.75, 3.45]])
PAPER_EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3))


def ranges(xy: np.ndarray, edges: tuple[tuple[int, int], ...] = PAPER_EDGES) -> dict[tuple[int, int], float]:
    return {(i, j): math.dist(xy[i], xy[j]) for i, j in edges}


def test_seed_mode_places_each_node_from_its_two_ranges() -> None:
    sol = solve({**ranges(QUAD), (2, 3): 99.0}, 4, mode="seed")  # a sixth range the seed method never reads
    assert sol.success and sol.mode == "seed"
    np.testing.assert_allclose(sol.positions, QUAD, atol=1e-6)
    assert sol.edges == PAPER_EDGES
    assert sol.residual_rms < 1e-6 and np.abs(sol.residuals).max() < 1e-6
    assert sol.covariances.shape == (4, 2, 2)
    assert np.all(sol.covariances[0] == 0.0)
    assert sol.covariances[1][0, 0] > 0 and sol.covariances[1][1, 1] == pytest.approx(0.0, abs=1e-12)
    assert sol.covariances[3][0, 0] > 0 and sol.covariances[3][1, 1] > 0
    assert sol.flags[0] == sol.flags[1] == sol.flags[2] == 0


def test_seed_mode_without_the_base_range_or_a_nodes_second_range() -> None:
    missing_base = ranges(QUAD)
    del missing_base[(0, 1)]
    sol = solve(missing_base, 4, mode="seed")
    assert not sol.success and sol.status == "no range between origin and x_axis"
    assert np.isnan(sol.positions[1:]).all() and (sol.positions[0] == 0.0).all()
    assert all(int(f) & NodeFlag.UNDERDETERMINED for f in sol.flags[1:]) and sol.flags[0] == 0
    one_short = ranges(QUAD)
    del one_short[(1, 3)]
    sol = solve(one_short, 4, mode="seed")
    assert sol.success and int(sol.flags[3]) & NodeFlag.UNDERDETERMINED and np.isnan(sol.positions[3]).all()
    np.testing.assert_allclose(sol.positions[:3], QUAD[:3], atol=1e-6)
    assert sol.edges == ((0, 1), (0, 2), (1, 2))


def test_seed_mode_puts_the_positive_y_node_above_the_axis() -> None:
    below = QUAD * [1.0, -1.0]
    sol = solve(ranges(QUAD), 4, mode="seed", initial=below)  # every guess below the x axis
    np.testing.assert_allclose(sol.positions, QUAD, atol=1e-6)  # flipped back: node 2 has y > 0


def test_localizer_counts_resets_flags_mirror_once_and_keeps_the_side() -> None:
    loc = Localizer(4, 0, 1, 2, "joint", "linear", 0.021, same_side=False)
    assert loc.resets == 0 and loc.previous is None
    first = loc.solve(ranges(QUAD))
    assert loc.resets == 1 and first.success
    assert int(first.flags[3]) == NodeFlag.MIRROR and first.flags[2] == 0  # two neighbours, no prior yet
    np.testing.assert_allclose(first.positions, QUAD, atol=1e-6)
    second = loc.solve(ranges(QUAD))
    assert loc.resets == 1 and int(second.flags[3]) == NodeFlag.MIRROR  # no frame can tell its side
    moved = QUAD + [[0, 0], [0, 0], [0.05, -0.04], [-0.1, 0.08]]
    third = loc.solve(ranges(moved))
    np.testing.assert_allclose(third.positions, moved, atol=1e-6)  # node 3 kept on its side (y > 0)
    np.testing.assert_allclose(loc.previous, moved, atol=1e-6)
    failed = loc.solve({})
    assert not failed.success and loc.previous is None and loc.resets == 1
    again = loc.solve(ranges(QUAD))
    assert loc.resets == 2 and again.success and int(again.flags[3]) == NodeFlag.MIRROR


def test_localizer_keeps_a_node_it_could_not_place_this_frame() -> None:
    loc = Localizer(4, 0, 1, 2, "joint", "linear", 0.021)
    loc.solve(ranges(QUAD))
    partial = loc.solve(ranges(QUAD, ((0, 1), (0, 2), (1, 2))))
    assert partial.success and np.isnan(partial.positions[3]).all()
    np.testing.assert_allclose(loc.previous[3], QUAD[3], atol=1e-6)  # the last good place stays the warm start
    assert loc.resets == 1


def test_localizer_in_seed_mode_and_its_settings() -> None:
    loc = Localizer(4, mode="seed", sigma=0.05)
    g = loc.gauge
    assert (loc.n_nodes, (g.origin, g.x_axis, g.positive_y), loc.mode, loc.loss, loc.sigma) == \
        (4, (0, 1, 2), "seed", "linear", 0.05)
    sol = loc.solve(ranges(QUAD))
    assert sol.mode == "seed" and loc.resets == 1
    np.testing.assert_allclose(sol.positions, QUAD, atol=1e-6)
    tight = Localizer(4, mode="seed", sigma=0.01).solve(ranges(QUAD))
    np.testing.assert_allclose(sol.covariances[3], 25.0 * tight.covariances[3], rtol=1e-6)  # scales with sigma^2
    with pytest.raises(LocalizationError, match="three different nodes"):
        Localizer(4, 0, 0, 2)
