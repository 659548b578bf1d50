"""The small-frame trilateration (``joint._trilaterate_small``) against ``geometry.trilaterate``:
the same starts bit for bit, on random frames with noise, outliers, missing edges, unusable
nodes and near-collinear layouts."""

from __future__ import annotations

import numpy as np

from uwb2mav.solver import joint
from uwb2mav.solver.geometry import trilaterate


def _frame(rng: np.random.Generator, t: int) -> tuple[dict, int, int, np.ndarray, int]:
    n = int(rng.integers(3, joint.SMALL_TRILATERATION + 1))
    pts = rng.uniform(0.0, 6.0, (n, 2))
    if t % 7 == 0:
        pts[:, 1] *= 1e-3  # near-collinear
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n) if t % 3 == 0 or rng.random() < 0.7]
    ranges = {p: float(np.hypot(*(pts[p[0]] - pts[p[1]])) + rng.normal(0.0, 0.03)
                       + (1.0 if rng.random() < 0.05 else 0.0)) for p in pairs}
    usable = np.ones(n, dtype=bool)
    if t % 5 == 0:
        usable[int(rng.integers(0, n))] = False
    return ranges, n, int(rng.integers(2, n)), usable, int(rng.integers(1, 5))


def test_small_trilateration_is_bit_identical() -> None:
    rng = np.random.default_rng(11)
    for t in range(600):
        ranges, n, positive_y, usable, wanted = _frame(rng, t)
        expected = trilaterate(ranges, n, 0, 1, positive_y, usable, wanted)
        got = joint._trilaterate_small(ranges, n, 0, 1, positive_y, usable, wanted)
        assert len(got) == len(expected)
        for a, b in zip(got, expected, strict=True):
            assert np.array_equal(a, b, equal_nan=True), (t, a, b)


def test_same_start_is_allclose() -> None:
    rng = np.random.default_rng(5)
    for t in range(3000):
        a = rng.normal(0.0, 1.0, (4, 2))
        b = a + rng.normal(0.0, 1e-6, (4, 2)) * int(rng.integers(0, 3))
        if t % 3 == 0:
            a[rng.integers(0, 4)] = np.nan
        if t % 4 == 0:
            b[rng.integers(0, 4)] = np.nan
        if t % 11 == 0:
            a[0, 0] = np.inf
        if t % 13 == 0:
            b[0, 0] = np.inf
        assert joint._same_start(a.ravel().tolist(), b.ravel().tolist()) == \
            np.allclose(a, b, atol=1e-6, equal_nan=True)
