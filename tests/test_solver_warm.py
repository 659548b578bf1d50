"""The Localizer's warm path (``Localizer._warm_solve``: a warm frame that keeps its pairs, on a
small layout's unrolled kernels, flags from Python floats) against the general path it stands
in for: the same frames through both give the same Solution and the same tracked state, float
for float, in quiet frames, moving ones, frames that fail the test, change their edge set,
carry MIRROR nodes, DEGENERATE ones or a surveyed gauge."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from uwb2mav.solver import unrolled
from uwb2mav.solver.flags import NodeFlag
from uwb2mav.solver.localization import Localizer, Solution

SQUARE = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0], [3.0, 3.0]])
COLLINEAR = np.array([[0.0, 0.0], [4.0, 0.0], [2.0, 3.0], [1.0, 0.12], [3.0, -0.08]])
SIGMA = 0.03 / np.sqrt(2)


def _frames(truth: np.ndarray, count: int, seed: int, sigma: float, drop: float = 0.0, outliers: float = 0.0,
            walk: float = 0.0, reverse: bool = False) -> list[dict]:
    rng = np.random.default_rng(seed)
    n = len(truth)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    if reverse:
        pairs = pairs[::-1]
    pos = truth.copy()
    out = []
    for _ in range(count):
        pos = pos + rng.normal(0.0, walk, pos.shape) if walk else pos
        frame = {}
        for i, j in pairs:
            if drop and rng.random() < drop:
                continue
            d = float(np.hypot(*(pos[i] - pos[j])) + rng.normal(0.0, sigma))
            frame[(i, j)] = d + (float(rng.uniform(0.5, 2.0)) if rng.random() < outliers else 0.0)
        out.append(frame)
    return out


def _same_state(a: Localizer, b: Localizer, what: str) -> None:
    assert (a.previous is None) == (b.previous is None), what
    if a.previous is not None:
        assert np.array_equal(a.previous, b.previous, equal_nan=True), what
    assert np.array_equal(a.confirmed, b.confirmed), what
    assert a.excluded == b.excluded and a.resets == b.resets and a.refused == b.refused, what


def _same(a: Solution, b: Solution, what: str) -> None:
    for name in ("positions", "covariances", "flags", "residuals"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and x.dtype == y.dtype, f"{what}: {name}"
        assert np.array_equal(x, y, equal_nan=name != "flags"), f"{what}: {name} {x} != {y}"
    assert a.residual_rms == b.residual_rms or (np.isnan(a.residual_rms) and np.isnan(b.residual_rms)), what
    for name in ("edges", "success", "status", "nfev", "mode", "refused", "excluded", "integrity"):
        assert getattr(a, name) == getattr(b, name), f"{what}: {name}"


CASES = [
    ("bridge square", SQUARE, {"sigma": SIGMA, "same_side": False}, "per-edge", {}),
    ("moving, one sigma", SQUARE, {"sigma": 0.03}, None, {"walk": 0.01}),
    ("pairs in another order", SQUARE, {"sigma": SIGMA, "same_side": False}, "per-edge", {"reverse": True}),
    ("outliers", SQUARE, {"sigma": 0.03}, None, {"outliers": 0.08}),
    ("dropped edges", SQUARE, {"sigma": SIGMA, "same_side": False}, "per-edge", {"drop": 0.12}),
    ("near-collinear", COLLINEAR, {"sigma": 0.03}, None, {"drop": 0.03}),
    ("surveyed gauge", SQUARE, {"sigma": 0.03, "fixed": {0: (0.0, 0.0), 1: (3.0, 0.0)}}, None, {}),
]


@pytest.mark.parametrize(("name", "truth", "keys", "per_edge", "kinds"), CASES, ids=[c[0] for c in CASES])
def test_warm_path_gives_the_general_paths_solutions(monkeypatch: pytest.MonkeyPatch, name: str, truth: np.ndarray,
                                                      keys: dict, per_edge: Any, kinds: dict) -> None:
    # kernels from a layout's first use: the two Localizers share the use counts, and a layout
    # whose count crosses UNROLL_AFTER between their solves would be solved on numpy by one
    monkeypatch.setattr(unrolled, "UNROLL_AFTER", 0)
    n = len(truth)
    sigma = keys["sigma"]
    frames = _frames(truth, 120, 3, sigma, **kinds)
    warm, general = Localizer(n, **keys), Localizer(n, **keys)
    general._warm_solve = lambda *args: None  # type: ignore[method-assign]
    taken = 0
    original = warm._warm_solve

    def counted(*args: Any) -> Solution | None:
        nonlocal taken
        out = original(*args)
        taken += out is not None
        return out

    warm._warm_solve = counted  # type: ignore[method-assign]
    seen = failed = 0
    for k, frame in enumerate(frames):
        frame_sigma = {p: sigma * (1.0 + 0.1 * ((p[0] + k) % 3)) for p in frame} if per_edge else None
        a, b = warm.solve(frame, sigma=frame_sigma), general.solve(frame, sigma=frame_sigma)
        _same(a, b, f"frame {k}")
        _same_state(warm, general, f"frame {k}")
        seen |= int(np.bitwise_or.reduce(a.flags))
        failed += a.integrity is False
    assert taken > len(frames) // (4 if kinds.get("drop") else 2), taken  # the warm path took its frames
    if name == "outliers":
        assert failed and seen & int(NodeFlag.INCONSISTENT)  # the failed frames went the general way
    if name == "dropped edges":
        assert seen & int(NodeFlag.MIRROR)


def test_warm_path_follows_an_assigned_warm_start(monkeypatch: pytest.MonkeyPatch) -> None:
    """A warm start set from outside (``previous``) is the one the next frame starts from."""
    monkeypatch.setattr(unrolled, "UNROLL_AFTER", 0)
    frames = _frames(SQUARE, 30, 5, SIGMA)
    warm, general = Localizer(4, sigma=SIGMA, same_side=False), Localizer(4, sigma=SIGMA, same_side=False)
    general._warm_solve = lambda *args: None  # type: ignore[method-assign]
    for k, frame in enumerate(frames):
        if k == 10:
            for loc in (warm, general):
                loc.previous = SQUARE + 0.05
        if k == 20:
            for loc in (warm, general):
                loc.previous = np.where(np.arange(4)[:, None] == 3, np.nan, SQUARE)
        _same(warm.solve(frame), general.solve(frame), f"frame {k}")
        _same_state(warm, general, f"frame {k}")
