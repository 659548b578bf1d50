"""Relative 2D localization of N nodes from calibrated ranges, with scipy's trf.

Frame: node ``origin`` at (0, 0), node ``x_axis`` on +x (its x is free), node
``positive_y`` at y > 0; metres. ``solve`` is the public entry point:

- mode ``seed``: the paper's method. Node ``x_axis`` at (d, 0); every other node from its
  ranges to ``origin`` and ``x_axis`` alone, one small ``least_squares(method="trf")`` each.
- mode ``joint``: one trf problem over every measured edge, analytic Jacobian, warm start
  from ``initial`` (else classical MDS or trilateration), optional robust loss.

A node is flagged (``NodeFlag``) when it is under-determined, may be mirrored across the
line of its neighbours, or sits in near-collinear geometry. Flagged nodes carry their
estimate (NaN when none) but must not be passed on as good.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.lapack import dposv
from scipy.optimize import least_squares

from uwb2mav.errors import LocalizationError
from uwb2mav.network import Pair
from uwb2mav.solver.flags import NodeFlag, geometry_flags
from uwb2mav.solver.geometry import classical_mds, to_gauge, trilaterate
from uwb2mav.solver.losses import irls_weights, robust_cost
from uwb2mav.solver.problem import (
    Objective,
    check_gauge,
    covariances,
    inverse_spd,
    layout_for,
    node_blocks,
    normal_equations,
    normalise_ranges,
    problem_for,
)

__all__ = ["LOSSES", "ROBUST_SCALE", "GTOL", "NodeFlag", "Solution", "solve", "crlb", "Localizer"]

LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")

ROBUST_SCALE = {"linear": 1.0, "soft_l1": 2.0, "huber": 2.0, "cauchy": 2.0, "arctan": 3.0}
"""Robust losses leave the quadratic regime at ROBUST_SCALE[loss] * sigma. soft_l1 and huber
grow linearly beyond it, so an NLOS range still pulls; cauchy and arctan (bounded: its
weights fall as 1/z^2) all but ignore ranges many sigma off, arctan with a wider knee to
keep its efficiency on clean data."""

_SEED_GUESS = (0.5, 1.0)
"""Cold start of the seed method, as fractions of d(origin, x_axis): a point above the axis."""


@dataclass(frozen=True)
class Solution:
    """Result of one ``solve``; positions in the relative frame, metres."""

    positions: np.ndarray
    """(N, 2); NaN rows for nodes that could not be located."""
    covariances: np.ndarray
    """(N, 2, 2) position covariance from the Jacobian at the solution, m^2."""
    flags: np.ndarray
    """(N,) NodeFlag bits per node."""
    residual_rms: float
    """RMS of range residuals over the edges used, metres."""
    edges: tuple[Pair, ...]
    """Edges that entered the solution."""
    residuals: np.ndarray = field(repr=False)
    """(len(edges),) fitted minus measured distance, metres."""
    success: bool = True
    status: str = ""
    nfev: int = 0
    mode: str = "joint"

    def good(self, node: int) -> bool:
        """True when ``node`` was located and carries no flag."""
        return int(self.flags[node]) == 0 and bool(np.isfinite(self.positions[node]).all())

    @property
    def good_mask(self) -> np.ndarray:
        return (self.flags == 0) & np.isfinite(self.positions).all(axis=1)


def _initial_positions(ranges: dict[Pair, float], n_nodes: int, origin: int, x_axis: int, positive_y: int,
                       usable: np.ndarray) -> np.ndarray:
    nodes = np.flatnonzero(usable)
    complete = all((int(a), int(b)) in ranges for ai, a in enumerate(nodes) for b in nodes[ai + 1:])
    if complete and len(nodes) >= 3:
        dmat = np.zeros((len(nodes), len(nodes)))
        for ai, a in enumerate(nodes):
            for bi in range(ai + 1, len(nodes)):
                dmat[ai, bi] = dmat[bi, ai] = ranges[(int(a), int(nodes[bi]))]
        pts = np.full((n_nodes, 2), np.nan)
        pts[nodes] = classical_mds(dmat)
        index = {int(n): k for k, n in enumerate(nodes)}
        if origin in index and x_axis in index:
            py = positive_y if positive_y in index else origin
            sub = to_gauge(pts[nodes], index[origin], index[x_axis], index[py] if py != origin else index[x_axis])
            pts[nodes] = sub
            return pts
    return trilaterate(ranges, n_nodes, origin, x_axis, positive_y, usable)


def solve(
    ranges: Mapping[Pair, float],
    n_nodes: int,
    mode: str = "joint",
    origin: int = 0,
    x_axis: int = 1,
    positive_y: int = 2,
    initial: np.ndarray | None = None,
    loss: str = "linear",
    sigma: float = 0.03,
) -> Solution:
    """Relative positions of ``n_nodes`` nodes from calibrated ``ranges`` {(i, j): metres}.

    ``initial`` (N, 2) warm-starts the solver (rows may be NaN); ``sigma`` is the ranging
    standard deviation in metres, used for covariances, flags and the robust loss scale.
    """
    check_gauge(n_nodes, origin, x_axis, positive_y)
    if loss not in LOSSES:
        raise LocalizationError(f"loss: one of {', '.join(LOSSES)}, got {loss!r}")
    if not sigma > 0:
        raise LocalizationError(f"sigma: a positive standard deviation in metres, got {sigma}")
    if initial is not None:
        initial = np.asarray(initial, dtype=float)
        if initial.shape != (n_nodes, 2):
            raise LocalizationError(f"initial: shape ({n_nodes}, 2), got {initial.shape}")
    clean = normalise_ranges(ranges, n_nodes)
    if mode == "seed":
        return _solve_seed(clean, n_nodes, origin, x_axis, positive_y, initial, sigma)
    if mode != "joint":
        raise LocalizationError(f"mode: 'joint' or 'seed', got {mode!r}")
    return _solve_joint(clean, n_nodes, origin, x_axis, positive_y, initial, loss, sigma)


def _solve_joint(ranges: dict[Pair, float], n_nodes: int, origin: int, x_axis: int, positive_y: int,
                 initial: np.ndarray | None, loss: str, sigma: float) -> Solution:
    layout, usable, edges = problem_for(tuple(ranges), n_nodes, origin, x_axis)
    if layout is None:
        nan = np.full((n_nodes, 2), np.nan)
        nan[origin] = 0.0
        return Solution(nan, np.zeros((n_nodes, 2, 2)), np.full(n_nodes, int(NodeFlag.UNDERDETERMINED)),
                        float("nan"), (), np.zeros(0), False, "gauge nodes not located", 0, "joint")
    measured = np.array([ranges[e] for e in edges])
    if initial is None:
        start = _initial_positions(ranges, n_nodes, origin, x_axis, positive_y, usable)
    else:
        start = initial
        if math.isnan(start.sum()) and np.isnan(start[usable]).any():
            fresh = _initial_positions(ranges, n_nodes, origin, x_axis, positive_y, usable)
            start = np.where(np.isnan(start), fresh, start)
    objective = Objective(layout, measured)
    scale = ROBUST_SCALE[loss] * sigma
    x0 = layout.pack(start)
    normal = None
    if initial is not None:
        x0, normal = _predict(objective, x0, loss, scale)
    # robust costs flatten near the optimum, where trf's default relative-cost test stops early
    tight = {} if loss == "linear" else {"ftol": 1e-12, "xtol": 1e-12}
    result = least_squares(objective.residuals, x0, jac=objective.jacobian, bounds=layout.bounds, method="trf",
                           x_scale=layout.unit_scale, loss=loss, f_scale=scale, **tight)
    positions = layout.unpack(result.x)
    if layout.missing:
        positions[~usable] = np.nan
    if normal is None or not np.array_equal(result.x, x0):
        r_final, u_final, _ = objective.geometry(result.x)
        normal = normal_equations(layout, u_final, r_final,
                                   None if loss == "linear" else irls_weights(r_final, loss, scale))[0]
    cov = covariances(layout, normal, sigma)
    if usable[positive_y] and positions[positive_y, 1] < 0:
        positions[:, 1] *= -1
        cov[:, 0, 1] *= -1
        cov[:, 1, 0] *= -1
    residuals = result.fun
    flags = geometry_flags(positions[None], layout, (measured + residuals)[None], measured[None], positive_y,
                            sigma, None if initial is None else initial[None])[0]
    if layout.missing:
        flags[~usable] |= int(NodeFlag.UNDERDETERMINED)
    if result.status <= 0:
        flags |= int(NodeFlag.NOT_CONVERGED)
    return Solution(positions, cov, flags, math.sqrt(residuals @ residuals / len(residuals)), edges, residuals,
                    result.status > 0, result.message, int(result.nfev), "joint")


GTOL = 1e-8
"""trf's gradient tolerance: it stops at once where the (weighted) gradient J^T rho' r is below it."""


def _cost(r: np.ndarray, loss: str, scale: float) -> float:
    return float(r @ r) if loss == "linear" else float(robust_cost(r, loss, scale))


def _predict(objective: Objective, x: np.ndarray, loss: str, scale: float,
             steps: int = 20) -> tuple[np.ndarray, np.ndarray | None]:
    """Gauss-Newton steps (reweighted for robust losses) from a warm start on this frame's
    ranges: the predictor.

    From the previous frame's solution a few steps bring the gradient below trf's gtol, so
    trf confirms convergence on its first check instead of iterating itself. A step is
    halved until it lowers the cost; four halvings without that end the prediction.
    Returns the point and, when it converged there, J^T W J at it (the covariance reuses it).
    """
    r, u, _ = objective.geometry(x)
    cost = _cost(r, loss, scale)
    for _ in range(steps):
        normal, grad = normal_equations(objective.layout, u, r,
                                         None if loss == "linear" else irls_weights(r, loss, scale))
        if grad @ grad < (GTOL / 2) ** 2:  # the 2-norm bounds trf's infinity norm
            objective.keep(x, r, u)
            return x, normal
        _, step, info = dposv(normal, -grad)
        if info != 0:
            break
        for _halving in range(4):
            trial = x + step
            r_trial, u_trial, _ = objective.geometry(trial)
            cost_trial = _cost(r_trial, loss, scale)
            if cost_trial < cost:
                break
            step = step / 2
        else:
            break
        x, r, u, cost = trial, r_trial, u_trial, cost_trial
    return x, None


def _seed_node(d0: float, d1: float, x1: float, x0: np.ndarray) -> np.ndarray:
    def cost(p: np.ndarray) -> np.ndarray:
        return np.array([np.hypot(p[0], p[1]) - d0, np.hypot(p[0] - x1, p[1]) - d1])

    return least_squares(cost, x0, method="trf").x  # type: ignore[no-any-return]


def _solve_seed(ranges: dict[Pair, float], n_nodes: int, origin: int, x_axis: int, positive_y: int,
                initial: np.ndarray | None, sigma: float) -> Solution:
    """The paper's method: node x_axis on the axis at its measured distance, then each other
    node from its two ranges to origin and x_axis alone."""
    positions = np.full((n_nodes, 2), np.nan)
    positions[origin] = 0.0
    flags = np.full(n_nodes, int(NodeFlag.UNDERDETERMINED))
    flags[origin] = 0
    base = (min(origin, x_axis), max(origin, x_axis))
    if base not in ranges:
        return Solution(positions, np.zeros((n_nodes, 2, 2)), flags, float("nan"), (), np.zeros(0), False,
                        "no range between origin and x_axis", 0, "seed")
    x1 = ranges[base]
    positions[x_axis] = (x1, 0.0)
    flags[x_axis] = 0
    used: list[Pair] = [base]
    for k in range(n_nodes):
        if k in (origin, x_axis):
            continue
        e0, e1 = (min(k, origin), max(k, origin)), (min(k, x_axis), max(k, x_axis))
        if e0 not in ranges or e1 not in ranges:
            continue
        guess = initial[k] if initial is not None and np.isfinite(initial[k]).all() else np.array(_SEED_GUESS) * x1
        positions[k] = _seed_node(ranges[e0], ranges[e1], x1, guess)
        flags[k] = 0
        used += [e0, e1]
    if positions[positive_y, 1] < 0:
        positions[:, 1] *= -1
    edges = tuple(sorted(set(used)))
    fitted = np.array([np.linalg.norm(positions[i] - positions[j]) for i, j in edges])
    residuals = fitted - np.array([ranges[e] for e in edges])
    usable = flags == 0
    layout = layout_for(n_nodes, edges, origin, x_axis, tuple(int(k) for k in np.flatnonzero(usable)))
    objective = Objective(layout, np.array([ranges[e] for e in edges]))
    r, u, _ = objective.geometry(layout.pack(positions))
    cov = covariances(layout, normal_equations(layout, u, r, None)[0], sigma)
    flags |= geometry_flags(positions[None], layout, fitted[None], np.array([ranges[e] for e in edges])[None],
                             positive_y, sigma, None if initial is None else initial[None])[0]
    return Solution(positions, cov, flags, float(np.sqrt(np.mean(residuals**2))), edges, residuals, True,
                    "seed", 0, "seed")


def crlb(positions: np.ndarray, edges: list[Pair] | tuple[Pair, ...], sigma: float | Sequence[float],
         origin: int = 0, x_axis: int = 1) -> np.ndarray:
    """Per-node Cramer-Rao bound on position RMSE (metres) in the gauge of ``solve``.

    Fisher information: sum over edges of u u^T / sigma_e^2 on the pair's coordinates, with
    the gauge coordinates (origin x, y and x_axis y) removed. ``sigma`` is one standard
    deviation for every edge or one per edge (in ``edges`` order), metres. Nodes without
    information get inf.
    """
    positions = np.asarray(positions, dtype=float)
    n = positions.shape[0]
    edges_t = tuple((min(i, j), max(i, j)) for i, j in edges)
    try:
        sigmas = np.broadcast_to(np.asarray(sigma, dtype=float), (len(edges_t),))
    except ValueError:
        raise LocalizationError(f"sigma: one value or one per edge ({len(edges_t)}), got {np.size(sigma)}") from None
    if not (sigmas > 0).all():
        raise LocalizationError(f"sigma: positive standard deviations in metres, got {sigma}")
    layout = layout_for(n, edges_t, origin, x_axis, tuple(range(n)))
    objective = Objective(layout, np.zeros(len(edges_t)))
    jac = objective.jacobian(layout.pack(positions)) / sigmas[:, None]
    info = jac.T @ jac
    if np.linalg.matrix_rank(info) < layout.n_params:
        bound = np.full(n, np.inf)
        bound[origin] = 0.0
        return bound
    blocks = node_blocks(layout, inverse_spd(info))
    return np.sqrt(np.clip(blocks[:, 0, 0] + blocks[:, 1, 1], 0.0, None))


class Localizer:
    """Per-frame solving with the previous solution as the warm start.

    A node whose side of its neighbours' line the ranges cannot tell (two neighbours only)
    is flagged MIRROR on the frame that first places it; from then on the warm start keeps
    it on that side and the flag drops, unless it crosses over. Re-initialises (``resets``
    counts it) when the solver fails, so that a bad frame never poisons the next.
    """

    def __init__(self, n_nodes: int, origin: int = 0, x_axis: int = 1, positive_y: int = 2,
                 mode: str = "joint", loss: str = "linear", sigma: float = 0.03) -> None:
        check_gauge(n_nodes, origin, x_axis, positive_y)
        self.n_nodes = n_nodes
        self.gauge = (origin, x_axis, positive_y)
        self.mode = mode
        self.loss = loss
        self.sigma = sigma
        self.previous: np.ndarray | None = None
        self.resets = 0

    def solve(self, ranges: Mapping[Pair, float]) -> Solution:
        origin, x_axis, positive_y = self.gauge
        if self.previous is None:
            self.resets += 1
        sol = solve(ranges, self.n_nodes, self.mode, origin, x_axis, positive_y, self.previous, self.loss,
                    self.sigma)
        if sol.success:
            keep = np.isfinite(sol.positions).all(axis=1)
            prev = self.previous if self.previous is not None else np.full((self.n_nodes, 2), np.nan)
            self.previous = np.where(keep[:, None], sol.positions, prev)
        else:
            self.previous = None
        return sol
