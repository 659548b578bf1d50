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
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntFlag
from functools import lru_cache

import numpy as np
from scipy.linalg.lapack import dposv, dpotrf, dpotri
from scipy.optimize import least_squares

from .errors import LocalizationError
from .geometry import classical_mds, to_gauge, trilaterate
from .losses import irls_weights, robust_cost
from .network import Pair

LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")
ROBUST_SCALE = {"linear": 1.0, "soft_l1": 2.0, "huber": 2.0, "cauchy": 2.0, "arctan": 3.0}
"""Robust losses leave the quadratic regime at ROBUST_SCALE[loss] * sigma. soft_l1 and huber
grow linearly beyond it, so an NLOS range still pulls; cauchy and arctan (bounded: its
weights fall as 1/z^2) all but ignore ranges many sigma off, arctan with a wider knee to
keep its efficiency on clean data."""
MIRROR_CHI2 = 9.0
"""A reflection whose cost rises by less than this many sigma^2 fits 'nearly as well'."""
DEGENERATE_RATIO = 0.02
"""Smallest/largest eigenvalue of a node's range information below this: near-collinear."""
_SEED_GUESS = (0.5, 1.0)
"""Cold start of the seed method, as fractions of d(origin, x_axis): a point above the axis."""


class NodeFlag(IntFlag):
    NONE = 0
    UNDERDETERMINED = 1
    """Fewer than two edges to located nodes (one for the x-axis node): not located."""
    MIRROR = 2
    """Its reflection across the line of its neighbours fits nearly as well, and no prior picks the side."""
    DEGENERATE = 4
    """Its ranges come from nearly one direction (near-collinear geometry)."""
    NOT_CONVERGED = 8
    """The solver stopped without converging."""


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


@dataclass(frozen=True)
class _Layout:
    """Index arrays of one (node count, edge set, gauge) combination; cached."""

    n_nodes: int
    edges: tuple[Pair, ...]
    origin: int
    x_axis: int
    ei: np.ndarray
    ej: np.ndarray
    colmap: np.ndarray
    """(2N,) parameter column of each coordinate (node*2 + axis), n_params where fixed."""
    n_params: int
    free: np.ndarray
    """(2N,) bool: coordinate is a parameter."""
    ci: np.ndarray
    cj: np.ndarray
    inc_node: np.ndarray
    """Each edge seen from both ends: the node, its neighbour and the edge index."""
    inc_other: np.ndarray
    inc_edge: np.ndarray
    degree: np.ndarray
    incidence: np.ndarray
    """(2E, N) 0/1 matrix: incidence row r belongs to node inc_node[r]."""
    normal_index: np.ndarray
    """(E, 4, 4) flat (K+1)^2 positions that edge e's u u^T entries add to in J^T J:
    blocks (i, i), (j, j), (i, j), (j, i)."""
    normal_sign: np.ndarray
    """(4, 1) +1 for the diagonal blocks, -1 for the cross blocks."""

    def incidence_sum(self, values: np.ndarray) -> np.ndarray:
        """Sum (F, Q, 2E) per-incidence quantities into (Q, F, N) per-node totals."""
        frames, quantities, width = values.shape
        flat = values.reshape(frames * quantities, width) @ self.incidence  # one 2-D product: no gufunc loop
        return flat.reshape(frames, quantities, -1).transpose(1, 0, 2)

    def unpack(self, x: np.ndarray) -> np.ndarray:
        full = np.zeros(2 * self.n_nodes)
        full[self.free] = x
        return full.reshape(self.n_nodes, 2)

    def pack(self, positions: np.ndarray) -> np.ndarray:
        return positions.reshape(-1)[self.free]


@lru_cache(maxsize=256)
def _layout(n_nodes: int, edges: tuple[Pair, ...], origin: int, x_axis: int, active: tuple[int, ...]) -> _Layout:
    colmap = np.full(2 * n_nodes, -1)
    k = 0
    for node in active:
        if node == origin:
            continue
        colmap[2 * node] = k
        k += 1
        if node != x_axis:
            colmap[2 * node + 1] = k
            k += 1
    free = colmap >= 0
    colmap = np.where(free, colmap, k)
    ei = np.array([e[0] for e in edges], dtype=int)
    ej = np.array([e[1] for e in edges], dtype=int)
    ci = np.stack([colmap[2 * ei], colmap[2 * ei + 1]], axis=1) if len(edges) else np.zeros((0, 2), int)
    cj = np.stack([colmap[2 * ej], colmap[2 * ej + 1]], axis=1) if len(edges) else np.zeros((0, 2), int)
    inc_node = np.concatenate([ei, ej])
    inc_other = np.concatenate([ej, ei])
    inc_edge = np.concatenate([np.arange(len(edges))] * 2)
    degree = np.bincount(inc_node, minlength=n_nodes)
    incidence = np.zeros((len(inc_node), n_nodes))
    incidence[np.arange(len(inc_node)), inc_node] = 1.0
    size = k + 1
    blocks = [(ci, ci), (cj, cj), (ci, cj), (cj, ci)]
    normal_index = np.stack([(a[:, :, None] * size + b[:, None, :]).reshape(-1, 4) for a, b in blocks], axis=1)
    normal_sign = np.array([[1.0], [1.0], [-1.0], [-1.0]])
    return _Layout(n_nodes, edges, origin, x_axis, ei, ej, colmap, k, free, ci, cj, inc_node, inc_other, inc_edge,
                   degree, incidence, normal_index.reshape(-1), normal_sign)


class _Objective:
    """Residuals and analytic Jacobian of the joint problem, from one geometry pass.

    trf asks for the residuals and then the Jacobian at the same point; the last
    evaluation is kept for that.
    """

    def __init__(self, layout: _Layout, measured: np.ndarray) -> None:
        self.layout = layout
        self.measured = measured
        self._rows = np.arange(len(measured))[:, None]
        self._x: np.ndarray | None = None
        self._last: tuple[np.ndarray, np.ndarray] = (measured, measured)

    def geometry(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(residuals, unit vectors from j to i) of every edge at ``x``."""
        lay = self.layout
        p = np.zeros(2 * lay.n_nodes)
        p[lay.free] = x
        p = p.reshape(lay.n_nodes, 2)
        diff = p[lay.ei] - p[lay.ej]
        norm = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        return norm - self.measured, diff / np.maximum(norm, 1e-9)[:, None]

    def evaluate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(residuals, Jacobian) at ``x``: fitted minus measured distance, and its derivative."""
        if self._x is not None and np.array_equal(x, self._x):
            return self._last
        lay = self.layout
        r, u = self.geometry(x)
        jac = np.zeros((len(self.measured), lay.n_params + 1))
        # an edge's two nodes never share a column, except the spare one that collects the
        # fixed gauge coordinates and is dropped
        jac[self._rows, lay.ci] = u
        jac[self._rows, lay.cj] = -u
        self._x = x.copy()
        self._last = (r, jac[:, : lay.n_params])
        return self._last

    def residuals(self, x: np.ndarray) -> np.ndarray:
        return self.evaluate(x)[0]

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        return self.evaluate(x)[1]


def _normalise(ranges: Mapping[Pair, float], n_nodes: int) -> dict[Pair, float]:
    """Keys as (smaller, larger) node ids; self-pairs, negative and non-finite distances dropped."""
    out: dict[Pair, float] = {}
    for (i, j), d in ranges.items():
        if i < j:
            key = (i, j)
        elif j < i:
            key = (j, i)
        else:
            continue
        if 0.0 <= d < math.inf:
            out[key] = float(d)
    if out and (min(i for i, _ in out) < 0 or max(j for _, j in out) >= n_nodes):
        bad = next(e for e in out if e[0] < 0 or e[1] >= n_nodes)
        raise LocalizationError(f"range between nodes {bad[0]} and {bad[1]}: node ids must be in 0..{n_nodes - 1}")
    return out


def _check_gauge(n_nodes: int, origin: int, x_axis: int, positive_y: int) -> None:
    if n_nodes < 3:
        raise LocalizationError(f"n_nodes: at least 3 nodes, got {n_nodes}")
    for name, node in (("origin", origin), ("x_axis", x_axis), ("positive_y", positive_y)):
        if not 0 <= node < n_nodes:
            raise LocalizationError(f"{name}: a node id in 0..{n_nodes - 1}, got {node}")
    if len({origin, x_axis, positive_y}) != 3:
        raise LocalizationError("origin, x_axis and positive_y must be three different nodes")


def _located_set(ranges: Mapping[Pair, float], n_nodes: int, origin: int, x_axis: int) -> np.ndarray:
    """Nodes with enough edges to other such nodes; pruned until stable."""
    usable = np.ones(n_nodes, dtype=bool)
    if not ranges:
        return ~usable
    ends = np.array(list(ranges), dtype=int)
    need = np.full(n_nodes, 2)
    need[[x_axis, origin]] = 1
    if (np.bincount(ends.reshape(-1), minlength=n_nodes) >= need).all():
        return usable
    while True:
        live = ends[usable[ends[:, 0]] & usable[ends[:, 1]]]
        count = np.bincount(live.reshape(-1), minlength=n_nodes)
        drop = usable & (count < need)
        if not drop.any():
            return usable
        usable &= ~drop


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
    _check_gauge(n_nodes, origin, x_axis, positive_y)
    if loss not in LOSSES:
        raise LocalizationError(f"loss: one of {', '.join(LOSSES)}, got {loss!r}")
    if not sigma > 0:
        raise LocalizationError(f"sigma: a positive standard deviation in metres, got {sigma}")
    if initial is not None:
        initial = np.asarray(initial, dtype=float)
        if initial.shape != (n_nodes, 2):
            raise LocalizationError(f"initial: shape ({n_nodes}, 2), got {initial.shape}")
    clean = _normalise(ranges, n_nodes)
    if mode == "seed":
        return _solve_seed(clean, n_nodes, origin, x_axis, positive_y, initial, sigma)
    if mode != "joint":
        raise LocalizationError(f"mode: 'joint' or 'seed', got {mode!r}")
    return _solve_joint(clean, n_nodes, origin, x_axis, positive_y, initial, loss, sigma)


def _solve_joint(ranges: dict[Pair, float], n_nodes: int, origin: int, x_axis: int, positive_y: int,
                 initial: np.ndarray | None, loss: str, sigma: float) -> Solution:
    usable = _located_set(ranges, n_nodes, origin, x_axis)
    edges = tuple(sorted(e for e in ranges if usable[e[0]] and usable[e[1]]))
    flags = np.where(usable, 0, int(NodeFlag.UNDERDETERMINED)).astype(int)
    active = tuple(int(k) for k in np.flatnonzero(usable))
    if not usable[origin] or not usable[x_axis] or not edges:
        nan = np.full((n_nodes, 2), np.nan)
        nan[origin] = 0.0
        return Solution(nan, np.zeros((n_nodes, 2, 2)), np.full(n_nodes, int(NodeFlag.UNDERDETERMINED)),
                        float("nan"), (), np.zeros(0), False, "gauge nodes not located", 0, "joint")
    layout = _layout(n_nodes, edges, origin, x_axis, active)
    measured = np.array([ranges[e] for e in edges])
    if initial is None:
        start = _initial_positions(ranges, n_nodes, origin, x_axis, positive_y, usable)
    else:
        start = initial
        if np.isnan(start[usable]).any():
            fresh = _initial_positions(ranges, n_nodes, origin, x_axis, positive_y, usable)
            start = np.where(np.isnan(start), fresh, start)
    objective = _Objective(layout, measured)
    x0 = layout.pack(start)
    normal = None
    if initial is not None:
        x0, normal = _predict(objective, x0, loss, ROBUST_SCALE[loss] * sigma)
    # robust costs flatten near the optimum, where trf's default relative-cost test stops early
    tight = {} if loss == "linear" else {"ftol": 1e-12, "xtol": 1e-12}
    result = least_squares(objective.residuals, x0, jac=objective.jacobian, method="trf", loss=loss,
                           f_scale=ROBUST_SCALE[loss] * sigma, **tight)
    positions = layout.unpack(result.x)
    positions[~usable] = np.nan
    if normal is None or not np.array_equal(result.x, x0):
        r_final, u_final = objective.geometry(result.x)
        weights = irls_weights(r_final, loss, ROBUST_SCALE[loss] * sigma)
        normal = _normal_equations(layout, u_final, r_final, weights)[0]
    cov = _covariances(layout, normal, sigma, usable)
    if usable[positive_y] and positions[positive_y, 1] < 0:
        positions[:, 1] *= -1
        cov[:, 0, 1] *= -1
        cov[:, 1, 0] *= -1
    residuals = result.fun
    flags |= _geometry_flags(positions[None], layout, (measured + residuals)[None], measured[None], usable,
                             positive_y, sigma, None if initial is None else initial[None])[0]
    if result.status <= 0:
        flags |= int(NodeFlag.NOT_CONVERGED)
    return Solution(positions, cov, flags, math.sqrt(residuals @ residuals / len(residuals)), edges, residuals,
                    result.status > 0, result.message, int(result.nfev), "joint")


GTOL = 1e-8
"""trf's gradient tolerance: it stops at once where the (weighted) gradient J^T rho' r is below it."""


DENSE_LIMIT = 40
"""Problems with at most this many parameters form J densely: the product beats the scatter."""


def _normal_equations(layout: _Layout, u: np.ndarray, r: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """J^T W J and J^T W r from the edges' unit vectors.

    Small problems form J and multiply. Large ones assemble without J: each edge adds
    w u u^T to the blocks of its two nodes (minus on the cross blocks), O(edges) where the
    dense product costs O(edges * parameters^2).
    """
    k = layout.n_params + 1
    if layout.n_params <= DENSE_LIMIT:
        jac = np.zeros((len(u), k))
        rows = np.arange(len(u))[:, None]
        jac[rows, layout.ci] = u
        jac[rows, layout.cj] = -u
        jac = jac[:, :-1]
        jw = jac.T * w
        return jw @ jac, jw @ r
    outer = (u[:, :, None] * u[:, None, :] * w[:, None, None]).reshape(-1, 4)
    normal = np.bincount(layout.normal_index, weights=(outer[:, None, :] * layout.normal_sign).reshape(-1),
                         minlength=k * k).reshape(k, k)[:-1, :-1]
    wr = (w * r)[:, None] * u
    grad = np.bincount(layout.ci.reshape(-1), weights=wr.reshape(-1), minlength=k)
    grad -= np.bincount(layout.cj.reshape(-1), weights=wr.reshape(-1), minlength=k)
    return normal, grad[:-1]


def _predict(objective: _Objective, x: np.ndarray, loss: str, scale: float,
             steps: int = 20) -> tuple[np.ndarray, np.ndarray | None]:
    """Gauss-Newton steps (reweighted for robust losses) from a warm start on this frame's
    ranges: the predictor.

    From the previous frame's solution a few steps bring the gradient below trf's gtol, so
    trf confirms convergence on its first check instead of iterating itself. A step is
    halved until it lowers the cost; four halvings without that end the prediction.
    Returns the point and, when it converged there, J^T W J at it (the covariance reuses it).
    """
    r, u = objective.geometry(x)
    cost = robust_cost(r, loss, scale)
    for _ in range(steps):
        normal, grad = _normal_equations(objective.layout, u, r, irls_weights(r, loss, scale))
        if np.max(np.abs(grad)) < GTOL / 2:
            return x, normal
        _, step, info = dposv(normal, -grad)
        if info != 0:
            break
        for _halving in range(4):
            trial = x + step
            r_trial, u_trial = objective.geometry(trial)
            cost_trial = robust_cost(r_trial, loss, scale)
            if cost_trial < cost:
                break
            step = step / 2
        else:
            break
        x, r, u, cost = trial, r_trial, u_trial, cost_trial
    return x, None


def _inverse_spd(info: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive-definite matrix; pseudo-inverse when it is singular."""
    chol, status = dpotrf(info)
    if status == 0:
        inv, status = dpotri(chol)
        if status == 0:
            return np.triu(inv) + np.triu(inv, 1).T
    return np.linalg.pinv(info)


def _node_blocks(layout: _Layout, param_cov: np.ndarray) -> np.ndarray:
    """(..., N, 2, 2) per-node blocks of (..., K, K) parameter covariances; zero for fixed
    gauge coordinates."""
    k = layout.n_params
    padded = np.zeros(param_cov.shape[:-2] + (k + 1, k + 1))
    padded[..., :k, :k] = param_cov
    cols = layout.colmap.reshape(layout.n_nodes, 2)
    return padded[..., cols[:, :, None], cols[:, None, :]]


def _covariances(layout: _Layout, normal: np.ndarray, sigma: float, usable: np.ndarray) -> np.ndarray:
    """Per-node position covariance sigma^2 (J^T W J)^-1 (W: the loss's IRLS weights, all ones
    for the linear loss), m^2; NaN for nodes not located."""
    cov = _node_blocks(layout, _inverse_spd(normal) * sigma**2)
    cov[~usable] = np.nan
    return cov


def _geometry_flags(positions: np.ndarray, layout: _Layout, fitted: np.ndarray, measured: np.ndarray,
                    usable: np.ndarray, positive_y: int, sigma: float, initial: np.ndarray | None) -> np.ndarray:
    """MIRROR and DEGENERATE bits per node, from its own edges, for F frames at once.

    ``positions`` (F, N, 2); ``fitted`` and ``measured`` (F, E) edge lengths; ``initial``
    (F, N, 2) or None. DEGENERATE: the eigenvalues of the sum of u u^T over a node's edges
    differ by more than 1/DEGENERATE_RATIO. MIRROR: reflecting the node across the line
    that best fits its neighbours raises its cost by less than MIRROR_CHI2 sigma^2, and
    neither the gauge nor a prior in ``initial`` picks the side. Returns (F, N).
    """
    n = layout.n_nodes
    frames = positions.shape[0]
    flags = np.zeros((frames, n), dtype=int)
    k, other, edge = layout.inc_node, layout.inc_other, layout.inc_edge
    if not len(k):
        return flags
    pn = positions[:, other]
    diff = positions[:, k] - pn
    u = diff / np.maximum(fitted[:, edge], 1e-9)[..., None]
    candidates = usable.copy()
    candidates[[layout.origin, layout.x_axis]] = False
    # one product sums every per-incidence quantity a pass needs into per-node totals
    a, b, c, sx, sy = layout.incidence_sum(np.stack(
        [u[..., 0] ** 2, u[..., 0] * u[..., 1], u[..., 1] ** 2, pn[..., 0], pn[..., 1]], axis=1))
    half_trace, rad = (a + c) / 2, np.hypot((a - c) / 2, b)
    degenerate = (half_trace - rad) < DEGENERATE_RATIO * (half_trace + rad)
    flags |= np.where(candidates & degenerate, int(NodeFlag.DEGENERATE), 0)
    safe = np.maximum(layout.degree, 1)
    cx, cy = sx / safe, sy / safe
    dx, dy = pn[..., 0] - cx[:, k], pn[..., 1] - cy[:, k]
    sxy, sxx, syy = layout.incidence_sum(np.stack([dx * dy, dx * dx, dy * dy], axis=1))
    theta = 0.5 * np.arctan2(2 * sxy, sxx - syy)
    ux, uy = np.cos(theta), np.sin(theta)
    rx, ry = positions[..., 0] - cx, positions[..., 1] - cy
    along = rx * ux + ry * uy
    mx, my = cx + 2 * along * ux - rx, cy + 2 * along * uy - ry
    here = fitted[:, edge] - measured[:, edge]
    there = np.hypot(mx[:, k] - pn[..., 0], my[:, k] - pn[..., 1]) - measured[:, edge]
    rise = layout.incidence_sum((there**2 - here**2)[:, None])[0]
    ambiguous = candidates & (layout.degree >= 2) & (rise < MIRROR_CHI2 * sigma**2)
    if positive_y < n and set(other[k == positive_y].tolist()) <= {layout.origin, layout.x_axis}:
        ambiguous[:, positive_y] = False  # the gauge's own rule picks its side
    if initial is not None:
        side = ux * ry - uy * rx
        prior = ux * (initial[..., 1] - cy) - uy * (initial[..., 0] - cx)
        ambiguous &= ~(side * prior > 0)  # stays on the side it was tracked on
    flags |= np.where(ambiguous, int(NodeFlag.MIRROR), 0)
    return flags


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
    layout = _layout(n_nodes, edges, origin, x_axis, tuple(int(k) for k in np.flatnonzero(usable)))
    objective = _Objective(layout, np.array([ranges[e] for e in edges]))
    r, u = objective.geometry(layout.pack(positions))
    cov = _covariances(layout, _normal_equations(layout, u, r, np.ones(len(edges)))[0], sigma, usable)
    flags |= _geometry_flags(positions[None], layout, fitted[None], np.array([ranges[e] for e in edges])[None],
                             usable, positive_y, sigma, None if initial is None else initial[None])[0]
    return Solution(positions, cov, flags, float(np.sqrt(np.mean(residuals**2))), edges, residuals, True,
                    "seed", 0, "seed")


def crlb(positions: np.ndarray, edges: list[Pair] | tuple[Pair, ...], sigma: float, origin: int = 0,
         x_axis: int = 1) -> np.ndarray:
    """Per-node Cramer-Rao bound on position RMSE (metres) in the gauge of ``solve``.

    Fisher information: sum over edges of u u^T / sigma^2 on the pair's coordinates, with
    the gauge coordinates (origin x, y and x_axis y) removed. Nodes without information get inf.
    """
    positions = np.asarray(positions, dtype=float)
    n = positions.shape[0]
    edges_t = tuple((min(i, j), max(i, j)) for i, j in edges)
    layout = _layout(n, edges_t, origin, x_axis, tuple(range(n)))
    objective = _Objective(layout, np.zeros(len(edges_t)))
    jac = objective.jacobian(layout.pack(positions))
    info = jac.T @ jac / sigma**2
    if np.linalg.matrix_rank(info) < layout.n_params:
        bound = np.full(n, np.inf)
        bound[origin] = 0.0
        return bound
    blocks = _node_blocks(layout, _inverse_spd(info))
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
        _check_gauge(n_nodes, origin, x_axis, positive_y)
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
