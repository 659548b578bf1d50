"""Vehicle-to-slot assignment minimising the sum of squared distances.

With every vehicle on a straight line to its slot and all sharing one progress s(t)
(Phase-synchronised trajectories), the Hungarian assignment on squared distances keeps
vehicles apart when start and goal spacings are large enough (the CAPT result); the
predicted minimum separation along those lines is computed exactly and checked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from .errors import FormationError


def min_separation_shared_progress(start: np.ndarray, goal: np.ndarray) -> tuple[float, tuple[int, int], float]:
    """Exact minimum horizontal distance between vehicles moving p_i(s) = a_i + s (b_i - a_i),
    s in [0, 1]. Returns (distance m, the pair, s at the minimum)."""
    a, b = np.asarray(start, dtype=float)[:, :2], np.asarray(goal, dtype=float)[:, :2]
    n = len(a)
    if n < 2:
        return float("inf"), (0, 0), 0.0
    da = a[:, None] - a[None]
    dd = (b - a)[:, None] - (b - a)[None]
    denom = np.einsum("ijk,ijk->ij", dd, dd)
    s = np.where(denom > 1e-18, -np.einsum("ijk,ijk->ij", da, dd) / np.maximum(denom, 1e-18), 0.0)
    s = np.clip(s, 0.0, 1.0)
    gap = np.linalg.norm(da + s[..., None] * dd, axis=-1) + np.eye(n) * 1e12
    i, j = np.unravel_index(np.argmin(gap), gap.shape)
    return float(gap[i, j]), (int(i), int(j)), float(s[i, j])


@dataclass(frozen=True)
class Assignment:
    slot_of: np.ndarray
    """slot_of[v] is the slot of vehicle v."""
    goals: np.ndarray
    """(N, 3) goal of each vehicle."""
    cost_m2: float
    min_separation_m: float
    closest_pair: tuple[int, int]


def assign(start: np.ndarray, slots: np.ndarray, separation_floor_m: float,
           fixed: dict[int, int] | None = None) -> Assignment:
    """Assign vehicles at ``start`` (N, 3) to ``slots`` (M >= N, 3).

    ``fixed`` pins vehicle -> slot (the frame's gauge vehicles). Raises FormationError when
    the straight-line motion would bring two vehicles closer than ``separation_floor_m``.
    """
    start, slots = np.asarray(start, dtype=float), np.asarray(slots, dtype=float)
    if not (np.isfinite(start).all() and np.isfinite(slots).all()):
        raise FormationError("start positions and slots must be finite")
    if len(slots) < len(start):
        raise FormationError(f"{len(slots)} slots cannot hold {len(start)} vehicles")
    cost = ((start[:, None, :] - slots[None, :, :]) ** 2).sum(-1)
    for v, s in (fixed or {}).items():
        cost[v, :] = np.inf
        cost[v, s] = 0.0
        cost[[u for u in range(len(start)) if u != v], s] = np.inf
    rows, cols = linear_sum_assignment(np.where(np.isinf(cost), 1e18, cost))
    slot_of = np.empty(len(start), dtype=int)
    slot_of[rows] = cols
    goals = slots[slot_of]
    gap, pair, s = min_separation_shared_progress(start, goals)
    if gap < separation_floor_m:
        raise FormationError(f"vehicles {pair[0]} and {pair[1]} would pass {gap:.2f} m apart (at {100 * s:.0f} % "
                             f"of the move), below the separation floor {separation_floor_m:.2f} m")
    return Assignment(slot_of, goals, float(((start - goals) ** 2).sum()), gap, pair)
