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
from enum import IntFlag
from functools import lru_cache

import numpy as np
from scipy.linalg.lapack import dposv, dpotrf, dpotri
from scipy.optimize import Bounds, least_squares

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


@dataclass(frozen=True, eq=False)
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
    """Each edge seen from both ends: the node, its neighbour and the edge index; sorted by
    node, so that a node's incidences are one run."""
    inc_other: np.ndarray
    inc_edge: np.ndarray
    degree: np.ndarray
    safe_degree: np.ndarray
    """(N,) degree, at least 1 (a divisor)."""
    located: np.ndarray
    """(N,) bool: node is in the problem (the ``active`` nodes)."""
    missing: bool
    """Some node is not in the problem."""
    inc_start: np.ndarray
    """Where each node's run of incidences begins, for the nodes that have any."""
    inc_owner: np.ndarray
    """The nodes that have incidences (the located ones)."""
    normal_index: np.ndarray
    """(E, 4, 4) flat (K+1)^2 positions that edge e's u u^T entries add to in J^T J:
    blocks (i, i), (j, j), (i, j), (j, i)."""
    normal_sign: np.ndarray
    """(4, 1) +1 for the diagonal blocks, -1 for the cross blocks."""
    edge_map: np.ndarray | None
    """(K, 2E) for small problems (None above DENSE_LIMIT parameters): the edge vectors
    p_i - p_j are ``x @ edge_map`` (the fixed gauge coordinates are zero)."""
    edge_blocks: np.ndarray | None
    """(E, 2, K) the same map per edge: edge e's Jacobian row is u_e @ edge_blocks[e]."""
    block_index: np.ndarray
    """(N, 2, 2) flat index of each node's covariance entries in a (K, K) matrix, read from its
    upper triangle, then k * k for a zero (fixed gauge coordinate) and k * k + 1 for a NaN
    (node not located)."""
    bounds: Bounds
    """No bounds, as trf takes them, built once."""
    unit_scale: np.ndarray
    """(K,) ones: trf's default x_scale, built once."""

    def incidence_sum(self, values: np.ndarray) -> np.ndarray:
        """Sum (F, Q, 2E) per-incidence quantities (real or complex) into (Q, F, N) per-node
        totals; zero for nodes without edges."""
        runs = np.add.reduceat(values, self.inc_start, axis=-1)
        if len(self.inc_owner) < self.n_nodes:
            totals = np.zeros(values.shape[:-1] + (self.n_nodes,), dtype=values.dtype)
            totals[..., self.inc_owner] = runs
            runs = totals
        return runs.transpose(1, 0, 2)

    def unpack(self, x: np.ndarray) -> np.ndarray:
        """(..., N, 2) positions from (..., K) parameters; zero for fixed and unused coordinates."""
        full = np.zeros(x.shape[:-1] + (2 * self.n_nodes,))
        full[..., self.free] = x
        return full.reshape(x.shape[:-1] + (self.n_nodes, 2))

    def edge_vectors(self, x: np.ndarray) -> np.ndarray:
        """(..., E, 2) p_i - p_j of every edge (i, j) for (..., K) parameters, metres."""
        if self.edge_map is not None:
            return (x @ self.edge_map).reshape(x.shape[:-1] + (-1, 2))
        p = self.unpack(x)
        return p[..., self.ei, :] - p[..., self.ej, :]

    def jacobian(self, u: np.ndarray) -> np.ndarray:
        """(..., E, K) derivative of the edge lengths from the edges' (..., E, 2) unit vectors.

        One frame of a small problem: a product with the per-edge maps. Otherwise a scatter
        (it beats the product over many frames)."""
        if self.edge_blocks is not None and u.ndim == 2:
            return (u[:, None, :] @ self.edge_blocks)[:, 0, :]
        jac = np.zeros(u.shape[:-1] + (self.n_params + 1,))
        # an edge's two nodes never share a column, except the spare one that collects the
        # fixed gauge coordinates and is dropped
        rows = np.arange(len(self.edges))[:, None]
        jac[..., rows, self.ci] = u
        jac[..., rows, self.cj] = -u
        return jac[..., : self.n_params]

    def pack(self, positions: np.ndarray) -> np.ndarray:
        return positions.reshape(-1)[self.free]


DENSE_LIMIT = 40
"""Problems with at most this many parameters form J densely: the product beats the scatter."""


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
    order = np.argsort(inc_node, kind="stable")
    inc_node = inc_node[order]
    inc_other = np.concatenate([ej, ei])[order]
    inc_edge = np.concatenate([np.arange(len(edges))] * 2)[order]
    degree = np.bincount(inc_node, minlength=n_nodes)
    inc_owner = np.flatnonzero(degree)
    inc_start = np.searchsorted(inc_node, inc_owner)
    size = k + 1
    blocks = [(ci, ci), (cj, cj), (ci, cj), (cj, ci)]
    normal_index = np.stack([(a[:, :, None] * size + b[:, None, :]).reshape(-1, 4) for a, b in blocks], axis=1)
    normal_sign = np.array([[1.0], [1.0], [-1.0], [-1.0]])
    edge_blocks = edge_map = None
    if k <= DENSE_LIMIT:
        edge_blocks = np.zeros((len(edges), 2, size))
        rows = np.arange(len(edges))
        for axis in range(2):
            edge_blocks[rows, axis, ci[:, axis]] += 1.0
            edge_blocks[rows, axis, cj[:, axis]] -= 1.0
        edge_blocks = np.ascontiguousarray(edge_blocks[:, :, :k])
        edge_map = np.ascontiguousarray(edge_blocks.reshape(-1, k).T)
    cols = colmap.reshape(n_nodes, 2)
    low, high = np.minimum(cols[:, :, None], cols[:, None, :]), np.maximum(cols[:, :, None], cols[:, None, :])
    block_index = np.where(high < k, low * k + high, k * k)
    located = np.zeros(n_nodes, dtype=bool)
    located[list(active)] = True
    block_index[~located] = k * k + 1
    return _Layout(
        n_nodes=n_nodes, edges=edges, origin=origin, x_axis=x_axis, ei=ei, ej=ej, colmap=colmap, n_params=k,
        free=free, ci=ci, cj=cj, inc_node=inc_node, inc_other=inc_other, inc_edge=inc_edge, degree=degree,
        safe_degree=np.maximum(degree, 1), located=located, missing=not located.all(), inc_start=inc_start,
        inc_owner=inc_owner,
        normal_index=normal_index.reshape(-1), normal_sign=normal_sign, edge_map=edge_map, edge_blocks=edge_blocks,
        block_index=block_index, bounds=Bounds(_frozen(np.full(k, -np.inf)), _frozen(np.full(k, np.inf))),
        unit_scale=_frozen(np.ones(k)))


def _frozen(values: np.ndarray) -> np.ndarray:
    values.flags.writeable = False
    return values


class _Objective:
    """Residuals and analytic Jacobian of the joint problem, from one geometry pass.

    trf asks for the residuals and then the Jacobian at the same point; the last point's
    geometry is kept for that (the predictor hands over its final one the same way).
    """

    def __init__(self, layout: _Layout, measured: np.ndarray) -> None:
        self.layout = layout
        self.measured = measured
        self._x: np.ndarray | None = None
        self._r = self._u = self._jac = measured

    def geometry(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(residuals, unit vectors from j to i, lengths) of every edge at ``x``."""
        diff = self.layout.edge_vectors(x)
        norm = np.sqrt(np.einsum("...i,...i->...", diff, diff))
        return norm - self.measured, diff / np.maximum(norm, 1e-9)[..., None], norm

    def keep(self, x: np.ndarray, r: np.ndarray, u: np.ndarray) -> None:
        """Remember the geometry at ``x`` (not copied: the caller no longer changes it)."""
        self._x, self._r, self._u, self._jac = x, r, u, None

    def _at(self, x: np.ndarray) -> None:
        if self._x is None or not np.array_equal(x, self._x):
            r, u, _ = self.geometry(x)
            self.keep(x.copy(), r, u)

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """Fitted minus measured distance of every edge at ``x``, metres."""
        self._at(x)
        return self._r

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """(E, K) derivative of the residuals at ``x``."""
        self._at(x)
        if self._jac is None:
            self._jac = self.layout.jacobian(self._u)
        return self._jac


def _normalise(ranges: Mapping[Pair, float], n_nodes: int) -> dict[Pair, float]:
    """Keys as (smaller, larger) node ids; self-pairs, negative and non-finite distances dropped."""
    out: dict[Pair, float] = {}
    for key, d in ranges.items():
        i, j = key
        if i > j:
            i, j = j, i
            key = (i, j)
        elif i == j:
            continue
        if i < 0 or j >= n_nodes:
            raise LocalizationError(f"range between nodes {i} and {j}: node ids must be in 0..{n_nodes - 1}")
        if 0.0 <= d < math.inf:
            out[key] = float(d)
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


@lru_cache(maxsize=256)
def _problem(keys: tuple[Pair, ...], n_nodes: int, origin: int,
             x_axis: int) -> tuple[_Layout | None, np.ndarray, tuple[Pair, ...]]:
    """For one set of measured edges: the nodes that can be located (read-only mask), the
    edges among them (sorted) and their layout; layout None when the gauge nodes cannot be."""
    usable = _located_set(dict.fromkeys(keys, 0.0), n_nodes, origin, x_axis)
    usable.flags.writeable = False
    edges = tuple(sorted(e for e in keys if usable[e[0]] and usable[e[1]]))
    if not usable[origin] or not usable[x_axis] or not edges:
        return None, usable, ()
    return _layout(n_nodes, edges, origin, x_axis, tuple(int(k) for k in np.flatnonzero(usable))), usable, edges


def _solve_joint(ranges: dict[Pair, float], n_nodes: int, origin: int, x_axis: int, positive_y: int,
                 initial: np.ndarray | None, loss: str, sigma: float) -> Solution:
    layout, usable, edges = _problem(tuple(ranges), n_nodes, origin, x_axis)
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
    objective = _Objective(layout, measured)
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
        normal = _normal_equations(layout, u_final, r_final,
                                   None if loss == "linear" else irls_weights(r_final, loss, scale))[0]
    cov = _covariances(layout, normal, sigma)
    if usable[positive_y] and positions[positive_y, 1] < 0:
        positions[:, 1] *= -1
        cov[:, 0, 1] *= -1
        cov[:, 1, 0] *= -1
    residuals = result.fun
    flags = _geometry_flags(positions[None], layout, (measured + residuals)[None], measured[None], positive_y,
                            sigma, None if initial is None else initial[None])[0]
    if layout.missing:
        flags[~usable] |= int(NodeFlag.UNDERDETERMINED)
    if result.status <= 0:
        flags |= int(NodeFlag.NOT_CONVERGED)
    return Solution(positions, cov, flags, math.sqrt(residuals @ residuals / len(residuals)), edges, residuals,
                    result.status > 0, result.message, int(result.nfev), "joint")


GTOL = 1e-8
"""trf's gradient tolerance: it stops at once where the (weighted) gradient J^T rho' r is below it."""


def _normal_equations(layout: _Layout, u: np.ndarray, r: np.ndarray,
                      w: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """J^T W J and J^T W r from the edges' unit vectors; ``w`` None for unit weights.

    Small problems form J and multiply. Large ones assemble without J: each edge adds
    w u u^T to the blocks of its two nodes (minus on the cross blocks), O(edges) where the
    dense product costs O(edges * parameters^2).
    """
    if layout.edge_blocks is not None:
        jac = layout.jacobian(u)
        jw = jac.T if w is None else jac.T * w
        return jw @ jac, jw @ r
    k = layout.n_params + 1
    w = np.ones_like(r) if w is None else w
    outer = (u[:, :, None] * u[:, None, :] * w[:, None, None]).reshape(-1, 4)
    normal = np.bincount(layout.normal_index, weights=(outer[:, None, :] * layout.normal_sign).reshape(-1),
                         minlength=k * k).reshape(k, k)[:-1, :-1]
    wr = (w * r)[:, None] * u
    grad = np.bincount(layout.ci.reshape(-1), weights=wr.reshape(-1), minlength=k)
    grad -= np.bincount(layout.cj.reshape(-1), weights=wr.reshape(-1), minlength=k)
    return normal, grad[:-1]


def _cost(r: np.ndarray, loss: str, scale: float) -> float:
    return float(r @ r) if loss == "linear" else float(robust_cost(r, loss, scale))


def _predict(objective: _Objective, x: np.ndarray, loss: str, scale: float,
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
        normal, grad = _normal_equations(objective.layout, u, r,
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


def _inverse_spd(info: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive-definite matrix, valid in its upper triangle (the lower
    one may hold anything); the pseudo-inverse when the matrix is singular."""
    chol, status = dpotrf(info)
    if status == 0:
        inv, status = dpotri(chol)
        if status == 0:
            return inv  # type: ignore[no-any-return]
    return np.linalg.pinv(info)


def _node_blocks(layout: _Layout, param_cov: np.ndarray) -> np.ndarray:
    """(..., N, 2, 2) per-node blocks of (..., K, K) parameter covariances, read from their upper
    triangles; zero for fixed gauge coordinates, NaN for nodes outside the layout."""
    k = layout.n_params
    flat = np.empty(param_cov.shape[:-2] + (k * k + 2,))
    flat[..., : k * k] = param_cov.reshape(param_cov.shape[:-2] + (k * k,))
    flat[..., k * k] = 0.0
    flat[..., k * k + 1] = np.nan
    return flat[..., layout.block_index]


def _covariances(layout: _Layout, normal: np.ndarray, sigma: float) -> np.ndarray:
    """Per-node position covariance sigma^2 (J^T W J)^-1 (W: the loss's IRLS weights, all ones
    for the linear loss), m^2; NaN for nodes not located."""
    return _node_blocks(layout, _inverse_spd(normal)) * sigma**2


_COMPLEX = np.array([1.0, 1.0j])
"""(2,) positions @ _COMPLEX: x + iy."""


@lru_cache(maxsize=256)
def _flag_candidates(layout: _Layout, positive_y: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N,) masks of the nodes that can be DEGENERATE (located, not origin or x_axis) and MIRROR
    (also two or more neighbours, and not the positive_y node when the gauge alone places it),
    and the size of sum w^2 (see ``_geometry_flags``) above which a node is DEGENERATE."""
    degenerate = layout.located.copy()
    degenerate[[layout.origin, layout.x_axis]] = False
    mirror = degenerate & (layout.degree >= 2)
    neighbours = layout.inc_other[layout.inc_node == positive_y]
    if positive_y < layout.n_nodes and set(neighbours.tolist()) <= {layout.origin, layout.x_axis}:
        mirror[positive_y] = False
    # (degree - size) < ratio (degree + size), with the degree as the trace
    threshold = layout.degree * (1 - DEGENERATE_RATIO) / (1 + DEGENERATE_RATIO)
    return degenerate, mirror, threshold


def _geometry_flags(positions: np.ndarray, layout: _Layout, fitted: np.ndarray, measured: np.ndarray,
                    positive_y: int, sigma: float, initial: np.ndarray | None) -> np.ndarray:
    """MIRROR and DEGENERATE bits per node, from its own edges, for F frames at once.

    ``positions`` (F, N, 2); ``fitted`` and ``measured`` (F, E) edge lengths; ``initial``
    (F, N, 2) or None. DEGENERATE: the eigenvalues of the sum of u u^T over a node's edges
    differ by more than 1/DEGENERATE_RATIO. MIRROR: reflecting the node across the line
    that best fits its neighbours raises its cost by less than MIRROR_CHI2 sigma^2, and
    neither the gauge nor a prior in ``initial`` picks the side (the prior's side: the one
    whose point, the node or its reflection, is nearer to it). Returns (F, N).

    Points are complex, z = x + iy: with unit edge vectors w, sum w^2 = (a - c) + 2ib of the
    information sum [[a, b], [b, c]] (trace: the degree), so its size is the eigenvalue
    difference; the neighbours' scatter sum (z - c)^2 is e^(2i theta) times their spread
    along the best-fit line at angle theta, and the reflection across that line is
    c + e^(2i theta) conj(z - c).
    """
    frames, n = positions.shape[:2]
    k, other, edge = layout.inc_node, layout.inc_other, layout.inc_edge
    if not len(k):
        return np.zeros((frames, n), dtype=int)
    may_degenerate, may_mirror, threshold = _flag_candidates(layout, positive_y)
    z = positions @ _COMPLEX
    zn = z[:, other]
    sums = np.empty((frames, 3, len(k)), dtype=complex)
    np.divide(z[:, k] - zn, np.maximum(fitted, 1e-9)[:, edge], out=sums[:, 0])
    sums[:, 0] **= 2
    sums[:, 1] = zn
    np.multiply(zn, zn, out=sums[:, 2])
    spread, total, moment = layout.incidence_sum(sums)
    degenerate = may_degenerate & (np.abs(spread) > threshold)
    centre = total / layout.safe_degree
    scatter = moment - layout.degree * centre**2
    length = np.abs(scatter)
    flat = length == 0  # no best-fit line: reflect across the x direction
    mirrored = centre + (scatter + flat) / (length + flat) * np.conj(z - centre)
    here = (fitted - measured)[:, edge]
    there = np.abs(mirrored[:, k] - zn) - measured[:, edge]
    rise = layout.incidence_sum((there * there - here * here)[:, None])[0]
    ambiguous = may_mirror & (rise < MIRROR_CHI2 * sigma**2)
    if initial is not None:
        prior = initial @ _COMPLEX
        ambiguous &= ~(np.abs(prior - z) < np.abs(prior - mirrored))  # stays on the side it was tracked on
    return np.where(degenerate, int(NodeFlag.DEGENERATE), 0) | np.where(ambiguous, int(NodeFlag.MIRROR), 0)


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
    r, u, _ = objective.geometry(layout.pack(positions))
    cov = _covariances(layout, _normal_equations(layout, u, r, None)[0], sigma)
    flags |= _geometry_flags(positions[None], layout, fitted[None], np.array([ranges[e] for e in edges])[None],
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
    layout = _layout(n, edges_t, origin, x_axis, tuple(range(n)))
    objective = _Objective(layout, np.zeros(len(edges_t)))
    jac = objective.jacobian(layout.pack(positions)) / sigmas[:, None]
    info = jac.T @ jac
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
