"""The joint problem's structure and algebra: which nodes and edges enter, which coordinates
are parameters, the edge vectors, Jacobian and normal equations, and covariance blocks.

Parameters: every located node's x and y, except the gauge's fixed ones (the origin's x and
y, the x-axis node's y), which are zero. A ``Layout`` is built once per (node count, edge
set, gauge, located nodes) and cached; the per-frame and batch paths share it.

Large problems (``LARGE_PARAMS`` parameters and more) write J^T W J block by block and
factor it once per frame (``SpdFactor``): the rank test, the covariance and the next frame's
Gauss-Newton steps use that one Cholesky factor. Where the mesh is range-limited, that factor
is banded (``banded.BandFactor``: reverse Cuthill-McKee order) and the covariance blocks come
from its selected inverse, not the whole inverse.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from scipy.linalg.lapack import dpotrf, dpotri, dpotrs
from scipy.optimize import Bounds

from uwb2mav.errors import LocalizationError
from uwb2mav.network import Pair
from uwb2mav.solver import banded

MAX_RANGE_M = 300.0
"""Default upper limit of a usable range, metres (the DWM1001 reaches far less)."""


def normalise_ranges(ranges: Mapping[Pair, float], n_nodes: int,
                     max_range_m: float = MAX_RANGE_M) -> tuple[dict[Pair, float], tuple[Pair, ...]]:
    """Keys as (smaller, larger) node ids, self-pairs dropped; and the pairs refused at the
    door: a distance that is not a finite number in (0, max_range_m] metres. A node id
    outside 0..n_nodes-1 is the caller's error (LocalizationError)."""
    out: dict[Pair, float] = {}
    refused: list[Pair] = []
    for key, d in ranges.items():
        i, j = key
        if i > j:
            i, j = j, i
            key = (i, j)
        elif i == j:
            continue
        if i < 0 or j >= n_nodes:
            raise LocalizationError(f"range between nodes {i} and {j}: node ids must be in 0..{n_nodes - 1}")
        try:
            value = float(d)
        except (TypeError, ValueError):
            refused.append(key)
            continue
        if 0.0 < value <= max_range_m:
            out[key] = value
        else:
            refused.append(key)
    return out, tuple(refused)


def check_gauge(n_nodes: int, origin: int, x_axis: int, positive_y: int) -> None:
    """Raise LocalizationError unless the gauge names three different nodes of ``n_nodes`` >= 3."""
    if n_nodes < 3:
        raise LocalizationError(f"n_nodes: at least 3 nodes, got {n_nodes}")
    for name, node in (("origin", origin), ("x_axis", x_axis), ("positive_y", positive_y)):
        if not 0 <= node < n_nodes:
            raise LocalizationError(f"{name}: a node id in 0..{n_nodes - 1}, got {node}")
    if len({origin, x_axis, positive_y}) != 3:
        raise LocalizationError("origin, x_axis and positive_y must be three different nodes")


@dataclass(frozen=True)
class Gauge:
    """How the output frame is fixed: which coordinates are constants, and the side rule.

    - No fixed node: node ``origin`` at (0, 0), node ``x_axis`` on +x, ``positive_y`` at y > 0.
    - One fixed node: it takes the origin's role, held at its surveyed (x, y); the x-axis
      node lies on the +x ray from it and ``positive_y`` above it (y greater than its y): the
      relative frame, translated to the surveyed point. Where the fixed node is itself
      ``x_axis`` or ``positive_y``, it swaps roles with ``origin``; any other fixed node
      simply replaces ``origin``.
    - Two or more fixed nodes: held at their surveyed positions; they alone define the
      frame (the output is in the surveyed frame) and the gauge keys are not used, except
      that when every fixed node lies on one line, ``positive_y`` (if it is a free node) is
      put on the left of that line (directed from the first fixed node to the farthest one),
      the reflection the ranges cannot tell.
    """

    n_nodes: int
    origin: int
    x_axis: int
    positive_y: int
    fixed: tuple[tuple[int, float, float], ...]
    """(node, x, y) sorted by node, metres."""
    same_side: bool = True
    """The paper's assumption: a node whose only ranges are to the two nodes of the side line
    (origin and x_axis) lies on ``positive_y``'s side of it (as in the paper's five-range
    square, where node 3 can range to nothing else). On by default, as the project has always
    solved it; a network where such a node could be on either side (tags that connect one
    after another, compound nodes) must turn it off, and the node is then MIRROR until a
    frame tells."""

    @cached_property
    def fixed_nodes(self) -> tuple[int, ...]:
        return tuple(f[0] for f in self.fixed)

    @cached_property
    def surveyed(self) -> bool:
        """Two or more fixed nodes: the frame is the surveyed one."""
        return len(self.fixed) >= 2

    @cached_property
    def pinned(self) -> tuple[tuple[int, float], ...]:
        """(coordinate index node * 2 + axis, value) of every constant coordinate."""
        if self.surveyed:
            return tuple(c for node, x, y in self.fixed for c in ((2 * node, x), (2 * node + 1, y)))
        x0, y0 = (self.fixed[0][1], self.fixed[0][2]) if self.fixed else (0.0, 0.0)
        return ((2 * self.origin, x0), (2 * self.origin + 1, y0), (2 * self.x_axis + 1, y0))

    @cached_property
    def defining(self) -> tuple[int, ...]:
        """Nodes whose placement defines the frame (``flags.spread_gauge_mirror``): with a
        survey, ``positive_y`` where the side rule uses it."""
        if self.surveyed:
            return (self.positive_y,) if self.side_line is not None else ()
        return (self.origin, self.x_axis, self.positive_y)

    @cached_property
    def need(self) -> np.ndarray:
        """(N,) edges a node needs to other located nodes to stay in the problem."""
        need = np.full(self.n_nodes, 2)
        if self.surveyed:
            need[list(self.fixed_nodes)] = 0
        else:
            need[[self.origin, self.x_axis]] = 1
            if self.fixed:
                need[self.origin] = 0
        return need

    @cached_property
    def roots(self) -> tuple[int, ...]:
        """Nodes that must be located for the frame to exist."""
        if self.surveyed:
            return ()
        return (self.x_axis,) if self.fixed else (self.origin, self.x_axis)

    @cached_property
    def mirror_line(self) -> tuple[int, int] | None:
        """Two fixed nodes whose line every fixed node lies on (a reflection across it fits
        any ranges equally); None when the fixed nodes span the plane, or without a survey."""
        if not self.surveyed:
            return None
        pts = np.array([f[1:] for f in self.fixed])
        far = int(np.argmax(np.hypot(*(pts - pts[0]).T)))
        d = pts[far] - pts[0]
        length = float(np.hypot(*d))
        off = np.abs((pts - pts[0]) @ np.array([-d[1], d[0]]) / length)
        if off.max() > 1e-6 * max(length, 1.0):
            return None
        return (self.fixed[0][0], self.fixed[far][0])

    @cached_property
    def side_line(self) -> tuple[int, int] | None:
        """The two nodes whose line ``positive_y`` must be left of (None: no side rule)."""
        if not self.surveyed:
            return (self.origin, self.x_axis)
        if self.positive_y in self.fixed_nodes or not 0 <= self.positive_y < self.n_nodes:
            return None
        return self.mirror_line

    def position(self, node: int) -> tuple[float, float] | None:
        for f in self.fixed:
            if f[0] == node:
                return f[1], f[2]
        return None


def make_gauge(n_nodes: int, origin: int, x_axis: int, positive_y: int,
               fixed: Mapping[int, tuple[float, float]] | None, same_side: bool = True) -> Gauge:
    """The Gauge for these keys and surveyed ``fixed`` positions {node: (x, y) metres};
    LocalizationError on bad keys (a programming or configuration error)."""
    items: list[tuple[int, float, float]] = []
    for node, xy in (fixed or {}).items():
        try:
            node_i = int(node)
            x, y = (float(v) for v in xy)
        except (TypeError, ValueError):
            raise LocalizationError(f"fixed[{node!r}]: a surveyed (x, y) in metres, got {xy!r}") from None
        if not 0 <= node_i < n_nodes:
            raise LocalizationError(f"fixed: node ids in 0..{n_nodes - 1}, got {node!r}")
        if not (math.isfinite(x) and math.isfinite(y)):
            raise LocalizationError(f"fixed[{node_i}]: finite metres, got {xy!r}")
        items.append((node_i, x, y))
    items.sort()
    if len({i[0] for i in items}) != len(items):
        raise LocalizationError("fixed: one position per node")
    if len(items) >= 2:
        if n_nodes < 2:
            raise LocalizationError(f"n_nodes: at least 2 nodes, got {n_nodes}")
        pts = np.array([i[1:] for i in items])
        if np.hypot(*(pts - pts[0]).T).max() == 0:
            raise LocalizationError("fixed: the surveyed positions must not all coincide")
        return Gauge(n_nodes, origin, x_axis, positive_y, tuple(items), bool(same_side))
    check_gauge(n_nodes, origin, x_axis, positive_y)
    if items:
        f = items[0][0]
        if f == x_axis:
            origin, x_axis = f, origin
        elif f == positive_y:
            origin, positive_y = f, origin
        else:
            origin = f
    return Gauge(n_nodes, origin, x_axis, positive_y, tuple(items), bool(same_side))


DENSE_LIMIT = 40
"""Problems with at most this many parameters form J densely: the product beats the scatter."""


@dataclass(frozen=True, eq=False)
class Layout:
    """Index arrays of one (node count, edge set, gauge) combination; cached."""

    n_nodes: int
    edges: tuple[Pair, ...]
    gauge: Gauge
    ei: np.ndarray
    ej: np.ndarray
    colmap: np.ndarray
    """(2N,) parameter column of each coordinate (node*2 + axis), n_params where fixed."""
    n_params: int
    free: np.ndarray
    """(2N,) bool: coordinate is a parameter."""
    const: np.ndarray
    """(2N,) value of every coordinate that is not a parameter (gauge or surveyed), metres."""
    pinned: np.ndarray
    """(N,) bool: some coordinate of the node is a constant."""
    edge_offset: np.ndarray | None
    """(2E,) the constants' share of the edge vectors, None when all are zero."""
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
        """(..., N, 2) positions from (..., K) parameters; the constants for fixed coordinates."""
        full = np.empty(x.shape[:-1] + (2 * self.n_nodes,))
        full[...] = self.const
        full[..., self.free] = x
        return full.reshape(x.shape[:-1] + (self.n_nodes, 2))

    def edge_vectors(self, x: np.ndarray) -> np.ndarray:
        """(..., E, 2) p_i - p_j of every edge (i, j) for (..., K) parameters, metres."""
        if self.edge_map is not None:
            flat = x @ self.edge_map
            if self.edge_offset is not None:
                flat += self.edge_offset
            return flat.reshape(x.shape[:-1] + (-1, 2))
        p = self.unpack(x)
        return p.take(self.ei, axis=-2) - p.take(self.ej, axis=-2)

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


@lru_cache(maxsize=256)
def layout_for(n_nodes: int, edges: tuple[Pair, ...], gauge: Gauge, active: tuple[int, ...]) -> Layout:
    const = np.zeros(2 * n_nodes)
    is_const = np.zeros(2 * n_nodes, dtype=bool)
    for coord, value in gauge.pinned:
        const[coord] = value
        is_const[coord] = True
    colmap = np.full(2 * n_nodes, -1)
    k = 0
    for node in active:
        for coord in (2 * node, 2 * node + 1):
            if not is_const[coord]:
                colmap[coord] = k
                k += 1
    free = colmap >= 0
    const[free] = 0.0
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
        edge_map = np.ascontiguousarray(edge_blocks.reshape(2 * len(edges), k).T)
    cols = colmap.reshape(n_nodes, 2)
    low, high = np.minimum(cols[:, :, None], cols[:, None, :]), np.maximum(cols[:, :, None], cols[:, None, :])
    block_index = np.where(high < k, low * k + high, k * k)
    located = np.zeros(n_nodes, dtype=bool)
    located[list(active)] = True
    block_index[~located] = k * k + 1
    pinned = is_const.reshape(n_nodes, 2).any(axis=1)
    cpos = const.reshape(n_nodes, 2)
    offset = (cpos[ei] - cpos[ej]).reshape(-1) if len(edges) else np.zeros(0)
    return Layout(
        n_nodes=n_nodes, edges=edges, gauge=gauge, ei=ei, ej=ej, colmap=colmap, n_params=k,
        free=free, const=_frozen(const), pinned=_frozen(pinned),
        edge_offset=_frozen(offset) if offset.any() else None, ci=ci, cj=cj, inc_node=inc_node,
        inc_other=inc_other, inc_edge=inc_edge, degree=degree,
        safe_degree=np.maximum(degree, 1), located=located, missing=not located.all(), inc_start=inc_start,
        inc_owner=inc_owner,
        normal_index=normal_index.reshape(-1), normal_sign=normal_sign, edge_map=edge_map, edge_blocks=edge_blocks,
        block_index=block_index, bounds=Bounds(_frozen(np.full(k, -np.inf)), _frozen(np.full(k, np.inf))),
        unit_scale=_frozen(np.ones(k)))


def _frozen(values: np.ndarray) -> np.ndarray:
    values.flags.writeable = False
    return values


class Objective:
    """Residuals and analytic Jacobian of the joint problem, from one geometry pass.

    trf asks for the residuals and then the Jacobian at the same point; the last point's
    geometry is kept for that (the predictor hands over its final one the same way).
    """

    def __init__(self, layout: Layout, measured: np.ndarray, scale: np.ndarray | None = None) -> None:
        self.layout = layout
        self.measured = measured
        self.scale = scale
        """(E,) sigma / sigma_e per edge (None: all ones): residuals and their unit vectors are
        multiplied by it, which weights the normal equations by its square."""
        self._x: np.ndarray | None = None
        self._r = self._u = self._jac = measured
        self._lengths: np.ndarray | None = None
        self.kernels: object | None = None
        """The layout's ``unrolled.Kernels`` where the predictor runs on them (set by the caller)."""
        self.kernel_normal: tuple | None = None
        """(J^T J, the same as the kernels' tuple) of the last point the kernels converged at."""

    def geometry(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(residuals, unit vectors from j to i, lengths) of every edge at ``x``; residuals and
        unit vectors times ``scale``."""
        diff = self.layout.edge_vectors(x)
        norm = np.sqrt(np.add.reduce(diff * diff, axis=-1))
        u = diff / np.maximum(norm, 1e-9)[..., None]
        if self.scale is None:
            return norm - self.measured, u, norm
        return (norm - self.measured) * self.scale, u * self.scale[:, None], norm

    def keep(self, x: np.ndarray, r: np.ndarray, u: np.ndarray, lengths: np.ndarray | None = None) -> None:
        """Remember the geometry at ``x`` (not copied: the caller no longer changes it)."""
        self._x, self._r, self._u, self._jac, self._lengths = x, r, u, None, lengths

    def final_geometry(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``geometry(x)``, taken from ``keep`` when it was given this very array with its lengths."""
        if x is self._x and self._lengths is not None:
            return self._r, self._u, self._lengths
        return self.geometry(x)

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


def located_set(keys: tuple[Pair, ...], gauge: Gauge) -> np.ndarray:
    """Nodes with enough edges to other such nodes (``Gauge.need``); pruned until stable."""
    n_nodes = gauge.n_nodes
    need = gauge.need
    usable = np.ones(n_nodes, dtype=bool)
    if not keys:
        return need == 0
    ends = np.array(keys, dtype=int)
    if (np.bincount(ends.reshape(-1), minlength=n_nodes) >= need).all():
        return usable
    while True:
        live = ends[usable[ends[:, 0]] & usable[ends[:, 1]]]
        count = np.bincount(live.reshape(-1), minlength=n_nodes)
        drop = usable & (count < need)
        if not drop.any():
            return usable
        usable &= ~drop


@lru_cache(maxsize=1024)
def problem_for(keys: tuple[Pair, ...], gauge: Gauge) -> tuple[Layout | None, np.ndarray, tuple[Pair, ...]]:
    """For one set of measured edges: the nodes that can be located (read-only mask), the
    edges among them (sorted) and their layout; layout None when the frame cannot be fixed
    (a gauge node not located) or nothing is left to solve."""
    usable = located_set(keys, gauge)
    if any(not usable[r] for r in gauge.roots):
        usable = np.zeros(gauge.n_nodes, dtype=bool)
    usable.flags.writeable = False
    edges = tuple(sorted(e for e in keys if usable[e[0]] and usable[e[1]]))
    if not usable.any() or (not edges and not gauge.surveyed):
        return None, usable, ()
    return layout_for(gauge.n_nodes, edges, gauge, tuple(int(k) for k in np.flatnonzero(usable))), usable, edges


def normal_equations(layout: Layout, u: np.ndarray, r: np.ndarray,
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
    if layout.n_params >= LARGE_PARAMS:
        return _normal_assigned(layout, u, r, w)
    k = layout.n_params + 1
    w = np.ones_like(r) if w is None else w
    outer = (u[:, :, None] * u[:, None, :] * w[:, None, None]).reshape(-1, 4)
    normal = np.bincount(layout.normal_index, weights=(outer[:, None, :] * layout.normal_sign).reshape(-1),
                         minlength=k * k).reshape(k, k)[:-1, :-1]
    wr = (w * r)[:, None] * u
    grad = np.bincount(layout.ci.reshape(-1), weights=wr.reshape(-1), minlength=k)
    grad -= np.bincount(layout.cj.reshape(-1), weights=wr.reshape(-1), minlength=k)
    return normal, grad[:-1]


def gradient(layout: Layout, u: np.ndarray, r: np.ndarray, w: np.ndarray | None) -> np.ndarray:
    """J^T W r alone (``normal_equations`` without the matrix)."""
    wr = r if w is None else w * r
    if layout.edge_blocks is not None:
        return layout.jacobian(u).T @ wr  # type: ignore[no-any-return]
    k = layout.n_params + 1
    wu = (wr[:, None] * u).reshape(-1)
    grad = np.bincount(layout.ci.reshape(-1), weights=wu, minlength=k)
    grad -= np.bincount(layout.cj.reshape(-1), weights=wu, minlength=k)
    return grad[:-1]


LARGE_PARAMS = 100
"""Problems with at least this many parameters share one Cholesky factor of J^T W J between the
rank test, the covariance and the next frame's Gauss-Newton steps (``SpdFactor``)."""


class SpdFactor:
    """Cholesky factor of a symmetric J^T W J scaled to unit diagonal, D N D = U^T U with
    D = diag(N)^-1/2: the rank test reads U's diagonal, and N^-1 = D (U^T U)^-1 D."""

    __slots__ = ("d", "chol", "ok")

    def __init__(self, normal: np.ndarray) -> None:
        diag = np.diag(normal).copy()
        self.ok = bool((diag > 0).all())
        self.d = 1.0 / np.sqrt(np.where(diag > 0, diag, 1.0))
        self.chol = None
        if self.ok:
            unit = np.multiply(normal, self.d[:, None], order="F")  # LAPACK's order: no copy on the way in
            unit *= self.d
            chol, status = dpotrf(unit, overwrite_a=1)
            self.ok = status == 0
            self.chol = chol

    def min_pivot(self) -> float:
        """Smallest pivot, diag(U)^2, of the unit-diagonal matrix (an upper bound on its smallest
        eigenvalue); 0 when the factorisation failed."""
        return float(np.diag(self.chol).min() ** 2) if self.ok else 0.0

    def solve(self, b: np.ndarray) -> np.ndarray:
        """N^-1 b."""
        return self.d * dpotrs(self.chol, self.d * b)[0]  # type: ignore[no-any-return]

    def inverse(self) -> np.ndarray | None:
        """N^-1, valid in its upper triangle; None when the factorisation failed."""
        if not self.ok:
            return None
        inv, status = dpotri(self.chol)
        if status != 0:
            return None
        inv *= self.d[:, None]
        inv *= self.d
        return inv  # type: ignore[no-any-return]


_recent: tuple[np.ndarray, SpdFactor | banded.BandFactor] | None = None
_by_layout: dict[int, tuple[Layout, SpdFactor | banded.BandFactor]] = {}
_BY_LAYOUT_KEPT = 8
_BY_LAYOUT_BYTES = 64_000_000
"""At most this many layouts' factors, and this many bytes of them, are kept."""


def spd_factor(normal: np.ndarray, layout: Layout | None = None) -> SpdFactor | banded.BandFactor:
    """The ``SpdFactor`` of ``normal``, reused when the last call factored the same array object;
    with ``layout``, also remembered as that layout's most recent factor (``recent_factor``), and
    banded (``banded.BandFactor``) where the layout's ordered band is narrow."""
    global _recent
    hit = _recent
    if hit is not None and hit[0] is normal:
        factor = hit[1]
    else:
        shape = banded.structure(layout) if layout is not None and layout.n_params >= LARGE_PARAMS else None
        factor = SpdFactor(normal) if shape is None else banded.BandFactor(normal, shape)
        _recent = (normal, factor)
    if layout is not None and factor.ok:
        if id(layout) not in _by_layout and (
                len(_by_layout) >= _BY_LAYOUT_KEPT
                or sum(f.chol.nbytes for _, f in _by_layout.values()) + factor.chol.nbytes > _BY_LAYOUT_BYTES):
            _by_layout.clear()
        _by_layout[id(layout)] = (layout, factor)
    return factor


def clear_factor_cache() -> None:
    """Forget every layout's last factor (``recent_factor``): the next solve starts as in a new process."""
    _by_layout.clear()


def recent_factor(layout: Layout) -> SpdFactor | banded.BandFactor | None:
    """The last ``SpdFactor`` made for a J^T W J of ``layout`` (at the last solution), or None."""
    hit = _by_layout.get(id(layout))
    return hit[1] if hit is not None and hit[0] is layout else None


@lru_cache(maxsize=64)
def _assembly(layout: Layout) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Flat (K+1)^2 positions for ``_normal_assigned``: each node's diagonal block (M, 4), read
    from its incidences (edge indices sorted by node, run starts); each edge's two cross
    blocks (E, 2, 4)."""
    k = layout.n_params + 1
    ci, cj = layout.ci, layout.cj
    cross = np.stack([(ci[:, :, None] * k + cj[:, None, :]).reshape(-1, 4),
                      (ci[:, :, None] + cj[:, None, :] * k).reshape(-1, 4)], axis=1)
    cols = layout.colmap.reshape(-1, 2)[layout.inc_owner]
    diag = (cols[:, :, None] * k + cols[:, None, :]).reshape(-1, 4)
    return diag, layout.inc_edge, layout.inc_start, cross


def _normal_assigned(layout: Layout, u: np.ndarray, r: np.ndarray,
                     w: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """``normal_equations`` of large problems: a node's diagonal block is the sum of w u u^T over
    its edges, an edge's cross blocks are its own -w u u^T alone, so both are written in place
    (no scatter-add over every entry)."""
    k = layout.n_params + 1
    diag, inc_edge, inc_start, cross = _assembly(layout)
    outer = (u[:, :, None] * u[:, None, :]).reshape(-1, 4)
    if w is not None:
        outer *= w[:, None]
    full = np.zeros(k * k)
    full[cross] = -outer[:, None, :]
    full[diag] = np.add.reduceat(outer.take(inc_edge, axis=0), inc_start, axis=0)
    return full.reshape(k, k)[:-1, :-1], gradient(layout, u, r, w)


def inverse_spd(info: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive-definite matrix, valid in its upper triangle (the lower
    one may hold anything); the pseudo-inverse when the matrix is singular. Large matrices
    (``LARGE_PARAMS``) reuse the ``SpdFactor`` of the rank test."""
    if info.size == 0:
        return info.copy()
    if info.shape[0] >= LARGE_PARAMS:
        inv = spd_factor(info).inverse()
        return inv if inv is not None else np.linalg.pinv(info)
    chol, status = dpotrf(info)
    if status == 0:
        inv, status = dpotri(chol)
        if status == 0:
            return inv  # type: ignore[no-any-return]
    return np.linalg.pinv(info)


@lru_cache(maxsize=64)
def _block_entries(layout: Layout) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """``Layout.block_index`` as (row, column) of the upper triangle, the entries that are
    parameters, and the others' values (0 fixed, NaN not located; None when there are none)."""
    k = layout.n_params
    index = layout.block_index
    inside = index < k * k
    safe = np.where(inside, index, 0)
    fill = None if inside.all() else np.where(index[~inside] == k * k, 0.0, np.nan)
    return safe // k, safe % k, inside, fill


def node_blocks(layout: Layout, param_cov: np.ndarray) -> np.ndarray:
    """(..., N, 2, 2) per-node blocks of (..., K, K) parameter covariances, read from their upper
    triangles; zero for fixed gauge coordinates, NaN for nodes outside the layout."""
    k = layout.n_params
    if k >= LARGE_PARAMS:  # gather without copying the whole matrix (in whatever memory order)
        rows, cols, inside, fill = _block_entries(layout)
        out = param_cov[..., rows, cols]
        if fill is not None:
            out[..., ~inside] = fill
        return out
    flat = np.empty(param_cov.shape[:-2] + (k * k + 2,))
    flat[..., : k * k] = param_cov.reshape(param_cov.shape[:-2] + (k * k,))
    flat[..., k * k] = 0.0
    flat[..., k * k + 1] = np.nan
    return flat[..., layout.block_index]


def parameter_covariance(layout: Layout, normal: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """(J^T W J)^-1 (valid in its upper triangle) and its per-node blocks (``node_blocks``).
    Where the layout's factor is banded, only the blocks, from the selected inverse: the
    matrix is then None."""
    if layout.n_params == 0:
        return normal, node_blocks(layout, np.zeros((0, 0)))
    if layout.n_params >= LARGE_PARAMS:
        factor = spd_factor(normal, layout)
        if isinstance(factor, banded.BandFactor):
            blocks = factor.node_blocks()
            if blocks is not None:
                return None, blocks
    inv = inverse_spd(normal)
    return inv, node_blocks(layout, inv)


def covariances(layout: Layout, normal: np.ndarray, sigma: float) -> np.ndarray:
    """Per-node position covariance sigma^2 (J^T W J)^-1 (W: the loss's IRLS weights, all ones
    for the linear loss, times the edges' relative weights), m^2; NaN for nodes not located."""
    if layout.n_params == 0:
        return node_blocks(layout, np.zeros((0, 0)))
    return node_blocks(layout, inverse_spd(normal)) * sigma**2
