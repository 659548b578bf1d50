"""Slant ranges to horizontal distances with node heights (uwb2mav.solver.heights)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from uwb2mav.errors import LocalizationError
from uwb2mav.solver.heights import horizontal_ranges, horizontal_sigma


def _slants(xyz: np.ndarray) -> dict[tuple[int, int], float]:
    n = len(xyz)
    return {(i, j): float(np.linalg.norm(xyz[i] - xyz[j])) for i in range(n) for j in range(i + 1, n)}


def test_exact_slants_reduce_to_the_true_horizontal_distances() -> None:
    rng = np.random.default_rng(4)
    xyz = np.c_[rng.uniform(0, 10, (6, 2)), [0.0, 0.0, 1.2, 2.5, 4.0, 5.0]]
    out = horizontal_ranges(_slants(xyz), list(xyz[:, 2]), [0.05] * 6, 0.03)
    assert out.inconsistent == ()
    for (i, j), h in out.ranges.items():
        assert h == pytest.approx(float(np.linalg.norm(xyz[i, :2] - xyz[j, :2])), abs=1e-12)


def test_one_height_leaves_ranges_and_sigmas_alone() -> None:
    ranges = {(0, 1): 3.0, (0, 2): 4.0, (1, 2): 5.0}
    out = horizontal_ranges(ranges, [1.5, 1.5, 1.5], [0.1, 0.1, 0.1], {(0, 1): 0.02, (0, 2): 0.03, (1, 2): 0.04})
    assert out.ranges == pytest.approx(ranges)
    assert out.sigmas == pytest.approx({(0, 1): 0.02, (0, 2): 0.03, (1, 2): 0.04})
    assert out.sigma_array() == pytest.approx([0.02, 0.03, 0.04])


@pytest.mark.parametrize("h, dz, sigma, s_i, s_j", [(6.0, 2.0, 0.03, 0.05, 0.0), (3.0, 4.0, 0.03, 0.1, 0.02),
                                                     (8.0, 0.5, 0.05, 0.2, 0.2)])
def test_propagated_sigma_matches_monte_carlo(h: float, dz: float, sigma: float, s_i: float, s_j: float) -> None:
    """The first-order sigma against the spread of sqrt(s^2 - dz^2) over noisy ranges and heights."""
    rng = np.random.default_rng(11)
    n = 200_000
    slant = math.hypot(h, dz) + sigma * rng.standard_normal(n)
    dz_noisy = dz + s_i * rng.standard_normal(n) - s_j * rng.standard_normal(n)
    spread = float(np.std(np.sqrt(slant**2 - dz_noisy**2)))
    predicted = horizontal_sigma(math.hypot(h, dz), dz, sigma, s_i**2 + s_j**2)
    assert predicted == pytest.approx(spread, rel=0.03)
    assert predicted > sigma  # a height difference only ever adds uncertainty


def test_sigma_stays_finite_where_the_horizontal_distance_vanishes() -> None:
    # a vehicle right above a ground module: h -> 0, where the first-order form diverges
    for h in (0.0, 1e-6, 0.01):
        s = horizontal_sigma(math.hypot(h, 3.0), 3.0, 0.03, 0.1**2)
        v = math.hypot(h, 3.0) ** 2 * 0.03**2 + 9.0 * 0.1**2
        assert math.isfinite(s) and s <= v**0.25 + 1e-12


def test_a_range_shorter_than_the_height_difference_is_an_inconsistent_edge() -> None:
    ranges = {(0, 1): 1.0, (0, 2): 5.0, (1, 2): float("nan"), (1, 3): 2.0}
    out = horizontal_ranges(ranges, [0.0, 3.0, 0.0, 3.0], [0.0, 0.1, 0.0, 0.1], 0.03)
    assert out.inconsistent == ((0, 1), (1, 2))
    assert set(out.ranges) == {(0, 2), (1, 3)}
    assert all(math.isfinite(v) for v in [*out.ranges.values(), *out.sigmas.values()])


def test_bad_inputs_raise_project_errors() -> None:
    with pytest.raises(LocalizationError, match="one per node"):
        horizontal_ranges({(0, 1): 2.0}, [0.0, 1.0], [0.1], 0.03)
    with pytest.raises(LocalizationError, match="outside 0..1"):
        horizontal_ranges({(0, 2): 2.0}, [0.0, 1.0], [0.1, 0.1], 0.03)
