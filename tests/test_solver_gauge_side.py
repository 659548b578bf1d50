"""The gauge's side when ``positive_y`` sits within noise of the origin-x_axis line: the side
rule then picks the frame or its mirror image by noise alone, so the nodes that mirror moves
must be flagged, never published on the wrong side; in ``solve``, the Localizer and
``solve_batch`` alike (the batch tests the side on every frame, not on its group's first)."""

from __future__ import annotations

import numpy as np

from uwb2mav.solver.batch import solve_batch
from uwb2mav.solver.flags import NodeFlag
from uwb2mav.solver.localization import Localizer, crlb, solve

SIGMA = 0.03
TRUTH = np.array([[0.0, 0.0], [6.0, 0.0], [3.0, 0.02], [1.5, 3.0], [4.5, -2.5], [2.0, -3.5]])
"""Node 2 (positive_y) 2 cm above the line of nodes 0 and 1: far less than its sigma across it."""
EDGES = [(i, j) for i in range(6) for j in range(i + 1, 6)]


def _frames(count: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    true = np.array([np.linalg.norm(TRUTH[i] - TRUTH[j]) for i, j in EDGES])
    return [dict(zip(EDGES, true + rng.normal(0, SIGMA, len(EDGES)), strict=True)) for _ in range(count)]


def _gross(positions: np.ndarray, flags: np.ndarray, limit: np.ndarray) -> np.ndarray:
    good = (flags == 0) & np.isfinite(positions).all(axis=-1)
    return good & (np.hypot(*(np.nan_to_num(positions) - TRUTH).T) > limit)


def test_side_within_noise_is_flagged_not_guessed() -> None:
    frames = _frames(60, 3)
    limit = np.maximum(0.3, 6 * crlb(TRUTH, EDGES, SIGMA))
    loc = Localizer(6)
    mirrored = 0
    for frame in frames:
        for sol in (solve(frame, 6), loc.solve(frame)):
            assert not _gross(sol.positions, sol.flags, limit).any()
            mirrored += int(((sol.flags[3:] & int(NodeFlag.MIRROR)) != 0).all())
    batch = solve_batch(frames, 6)
    for k in range(len(frames)):
        assert not _gross(batch.positions[k], batch.flags[k], limit).any(), k
    # 2 cm from the line, the side is undecided on most frames; where an estimate lands beyond
    # 3 sigma of it the side is published, and then right (the checks above)
    assert mirrored >= 0.8 * 2 * len(frames)
    assert ((batch.flags[:, 3:] & int(NodeFlag.MIRROR)) != 0).all(axis=1).mean() >= 0.8


def test_side_decided_beyond_noise_is_published() -> None:
    truth = TRUTH.copy()
    truth[2, 1] = 2.5  # well above the line
    rng = np.random.default_rng(4)
    true = np.array([np.linalg.norm(truth[i] - truth[j]) for i, j in EDGES])
    frames = [dict(zip(EDGES, true + rng.normal(0, SIGMA, len(EDGES)), strict=True)) for _ in range(20)]
    batch = solve_batch(frames, 6)
    assert batch.good_mask[:, 2:].mean() > 0.9
    err = np.hypot(*(batch.positions - truth).transpose(2, 0, 1))
    assert (err[batch.good_mask] < 0.3).all()
