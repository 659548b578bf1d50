"""Relative-frame geometry: the gauge, classical MDS, trilateration.

The relative frame: node ``origin`` at (0, 0), node ``x_axis`` on +x, node ``positive_y``
at y > 0. Right-handed, metres.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from functools import lru_cache

import numpy as np

from uwb2mav.network import Pair


def to_gauge(points: np.ndarray, origin: int = 0, x_axis: int = 1, positive_y: int = 2) -> np.ndarray:
    """Translate, rotate and (if needed) mirror ``points`` (N, >=2) into the relative frame."""
    p = np.array(points, dtype=float)[:, :2]
    p -= p[origin]
    ang = np.arctan2(p[x_axis, 1], p[x_axis, 0])
    c, s = np.cos(ang), np.sin(ang)
    p = p @ np.array([[c, -s], [s, c]])
    if positive_y < len(p) and positive_y not in (origin, x_axis) and p[positive_y, 1] < 0:
        p[:, 1] *= -1
    p[origin] = 0.0
    p[x_axis, 1] = 0.0
    return p


def classical_mds(distances: np.ndarray) -> np.ndarray:
    """2D coordinates (N, 2) from a complete (N, N) distance matrix, up to a rigid motion."""
    n = distances.shape[0]
    j = np.eye(n) - np.ones((n, n)) / n
    b = -0.5 * j @ (distances**2) @ j
    vals, vecs = np.linalg.eigh(b)
    top = np.argsort(vals)[::-1][:2]
    return vecs[:, top] * np.sqrt(np.clip(vals[top], 0.0, None))


def circle_intersections(pa: np.ndarray, ra: float, pb: np.ndarray, rb: float) -> tuple[np.ndarray, np.ndarray]:
    """The two points at distance ``ra`` from ``pa`` and ``rb`` from ``pb``.

    When the circles do not meet (noisy ranges) the radii are treated as best they can: the
    point on the line between the centres, returned twice.
    """
    ax, ay = float(pa[0]), float(pa[1])
    dx, dy = float(pb[0]) - ax, float(pb[1]) - ay
    d = float(np.hypot(dx, dy))
    if d < 1e-9:
        return pa + np.array([ra, 0.0]), pa + np.array([ra, 0.0])
    a = (ra**2 - rb**2 + d**2) / (2 * d)
    h2 = ra**2 - a**2
    h = math.sqrt(h2) if h2 > 0 else 0.0
    bx, by = ax + a * dx / d, ay + a * dy / d
    px, py = -dy / d, dx / d
    return np.array([bx + h * px, by + h * py]), np.array([bx - h * px, by - h * py])


def neighbour_map(ranges: Mapping[Pair, float], usable: np.ndarray) -> dict[int, dict[int, float]]:
    """{node: {neighbour: metres}} over the edges between usable nodes."""
    neighbours: dict[int, dict[int, float]] = {k: {} for k in range(len(usable))}
    for (i, j), d in ranges.items():
        if usable[i] and usable[j]:
            neighbours[i][j] = d
            neighbours[j][i] = d
    return neighbours


def grow(pos: np.ndarray, neighbours: dict[int, dict[int, float]], usable: np.ndarray) -> np.ndarray:
    """Place usable nodes outward from the located rows of ``pos`` (N, 2; NaN: not yet), one
    circle intersection at a time: each from its two best-spread located neighbours, on the
    side a third neighbour prefers, else on the +y side. Unplaceable nodes stay NaN.

    The next node is the lowest-numbered one with the most located neighbours; its pair is
    the first farthest-apart one in its neighbours' order; the side, the smaller sum of
    squared misfits to the others, summed in that order."""
    pos = pos.copy()
    n = len(pos)
    order = [np.fromiter(neighbours[k], dtype=int, count=len(neighbours[k])) for k in range(n)]
    dist = [np.fromiter(neighbours[k].values(), dtype=float, count=len(neighbours[k])) for k in range(n)]
    located = ~np.isnan(pos[:, 0])
    sizes = [len(o) for o in order]
    src = np.repeat(np.arange(n), sizes)
    dst = np.concatenate(order) if n else np.zeros(0, dtype=int)
    # located neighbours of each open node; closed nodes far below any count
    score = np.bincount(src[located[dst]], minlength=n)
    score[~(np.asarray(usable, dtype=bool) & ~located)] = -2 * n - 2
    while True:
        k = int(np.argmax(score)) if n else 0
        if not n or score[k] < 2:
            return pos
        nb = order[k]
        seen = located[nb]
        known = nb[seen]
        pts = pos[known]
        first, second = _pairs(len(known))
        spread = np.hypot(pts[first, 0] - pts[second, 0], pts[first, 1] - pts[second, 1])
        best = int(np.argmax(spread))
        ai, bi = int(first[best]), int(second[best])
        a, b = int(known[ai]), int(known[bi])
        ranges_k = neighbours[k]
        c1, c2 = circle_intersections(pos[a], ranges_k[a], pos[b], ranges_k[b])
        if len(known) > 2:
            sides = np.array([c1, c2])
            terms = (np.hypot(sides[:, :1] - pts[:, 0], sides[:, 1:] - pts[:, 1]) - dist[k][seen]) ** 2
            terms[:, [ai, bi]] = 0.0  # adds nothing: the sums run over the other neighbours, in order
            misfit = np.add.accumulate(terms, axis=1)[:, -1]
            pos[k] = c1 if misfit[0] <= misfit[1] else c2
        else:
            pos[k] = c1 if c1[1] >= c2[1] else c2
        located[k] = True
        score[k] = -2 * n - 2
        score[nb] += 1


def trilaterate(ranges: Mapping[Pair, float], n_nodes: int, origin: int, x_axis: int, positive_y: int,
                usable: np.ndarray, seeds_wanted: int = 1) -> list[np.ndarray]:
    """Initial positions in the relative frame by circle intersections (``grow``).

    From the gauge nodes when they share a range, and from the edges in the most triangles;
    each result moved into the gauge (which needs ``origin`` and ``x_axis`` placed). Returns
    the start that places the most nodes first, then up to ``seeds_wanted`` - 1 others that
    place as many (another growth order can choose other sides, another local minimum).
    Nodes that cannot be placed stay NaN.
    """
    neighbours = neighbour_map(ranges, usable)
    best = np.full((n_nodes, 2), np.nan)
    others: list[np.ndarray] = []
    seeds = _seed_edges(neighbours, n_nodes, origin, x_axis, seeds_wanted)
    for a, b in seeds:
        pos = np.full((n_nodes, 2), np.nan)
        pos[a] = 0.0
        pos[b] = (neighbours[a][b], 0.0)
        pos = grow(pos, neighbours, usable)
        placed = np.isfinite(pos[:, 0])
        if not (placed[origin] and placed[x_axis]) or np.hypot(*(pos[x_axis] - pos[origin])) < 1e-9:
            continue
        out = np.full((n_nodes, 2), np.nan)
        out[placed] = to_gauge(pos[placed], _index_in(placed, origin), _index_in(placed, x_axis),
                               _index_in(placed, positive_y))
        count, best_count = placed.sum(), np.isfinite(best[:, 0]).sum()
        if count > best_count:
            if best_count:
                others.append(best)
            best = out
        elif count == best_count and not any(np.allclose(out, o, atol=1e-6, equal_nan=True)
                                             for o in [best, *others]):
            others.append(out)
        if placed[usable].all() and len(others) + 1 >= seeds_wanted:
            break
    full = np.isfinite(best[:, 0]).sum()
    return [best] + [o for o in others if np.isfinite(o[:, 0]).sum() == full][: seeds_wanted - 1]


@lru_cache(maxsize=128)
def _pairs(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i < j) of m items in row-major order."""
    return np.triu_indices(m, 1)


def _seed_edges(neighbours: dict[int, dict[int, float]], n_nodes: int, origin: int, x_axis: int,
                seeds_wanted: int) -> list[Pair]:
    """The edges ``trilaterate`` grows from, in order: the gauge edge when it was ranged, then
    the edges in the most triangles."""
    seeds: list[Pair] = [(origin, x_axis)] if x_axis in neighbours[origin] else []
    return seeds + [e for e in _most_triangles(neighbours, n_nodes, max(3, 2 * seeds_wanted)) if e not in seeds]


def _most_triangles(neighbours: dict[int, dict[int, float]], n_nodes: int, count: int) -> list[Pair]:
    """The ``count`` edges (a < b) in the most triangles, ties by (a, b) descending."""
    adjacency = np.zeros((n_nodes, n_nodes), dtype=bool)
    for a, row in neighbours.items():
        adjacency[a, list(row)] = True
    first, second = np.nonzero(np.triu(adjacency, 1))
    shared = np.count_nonzero(adjacency[first] & adjacency[second], axis=1)
    order = np.lexsort((-second, -first, -shared))[:count]
    return [(int(first[i]), int(second[i])) for i in order]


def _index_in(mask: np.ndarray, node: int) -> int:
    """Index of ``node`` among the True entries of ``mask``; len(mask) when absent."""
    return int(np.count_nonzero(mask[:node])) if mask[node] else len(mask)


def surveyed_start(ranges: Mapping[Pair, float], fixed: dict[int, tuple[float, float]],
                   usable: np.ndarray) -> np.ndarray:
    """Initial positions in the surveyed frame: fixed nodes at their positions, the rest
    grown from them (``grow``); NaN where nothing places a node."""
    pos = np.full((len(usable), 2), np.nan)
    for node, xy in fixed.items():
        pos[node] = xy
    return grow(pos, neighbour_map(ranges, usable), usable)


def reflect_across(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(…, 2) points reflected across the line through a and b."""
    d = (b - a) / max(float(np.hypot(*(b - a))), 1e-12)
    rel = points - a
    along = rel @ d
    return a + 2 * along[..., None] * d - rel


def mds_map(ranges: Mapping[Pair, float], usable: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MDS-MAP (Shang et al. 2003): distances of unmeasured pairs from shortest paths through
    measured ones, then classical MDS. Returns (M, 2) coordinates, up to a rigid motion and a
    reflection, for the returned (M,) node ids (the usable ones the measured edges connect
    to the first of them)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import shortest_path

    nodes = np.flatnonzero(usable)
    index = {int(k): i for i, k in enumerate(nodes)}
    rows, cols, vals = [], [], []
    for (i, j), d in ranges.items():
        if i in index and j in index:
            rows += [index[i], index[j]]
            cols += [index[j], index[i]]
            vals += [d, d]
    m = len(nodes)
    graph = coo_matrix((vals, (rows, cols)), shape=(m, m)).tocsr()
    dist = shortest_path(graph, directed=False)
    reach = np.isfinite(dist[0])
    sub = dist[np.ix_(reach, reach)]
    return classical_mds(sub), nodes[reach]


def align(points: np.ndarray, targets: np.ndarray, reflect: bool) -> np.ndarray:
    """``points`` (M, 2) moved by the rigid motion (with a reflection first when ``reflect``)
    that best maps its first K rows onto ``targets`` (K, 2), least squares (Kabsch)."""
    p = points * np.array([1.0, -1.0]) if reflect else points
    k = len(targets)
    pc, tc = p[:k].mean(axis=0), targets.mean(axis=0)
    h = (p[:k] - pc).T @ (targets - tc)
    u, _, vt = np.linalg.svd(h)
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    return (p - pc) @ r + tc
