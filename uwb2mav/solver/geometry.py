"""Relative-frame geometry: the gauge, classical MDS, trilateration.

The relative frame: node ``origin`` at (0, 0), node ``x_axis`` on +x, node ``positive_y``
at y > 0. Right-handed, metres.
"""

from __future__ import annotations

from collections.abc import Mapping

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
    d_vec = pb - pa
    d = float(np.hypot(*d_vec))
    if d < 1e-9:
        return pa + np.array([ra, 0.0]), pa + np.array([ra, 0.0])
    a = (ra**2 - rb**2 + d**2) / (2 * d)
    h2 = ra**2 - a**2
    h = np.sqrt(h2) if h2 > 0 else 0.0
    base = pa + a * d_vec / d
    perp = np.array([-d_vec[1], d_vec[0]]) / d
    return base + h * perp, base - h * perp


def trilaterate(ranges: Mapping[Pair, float], n_nodes: int, origin: int, x_axis: int, positive_y: int,
                usable: np.ndarray) -> np.ndarray:
    """Initial positions built outward from the gauge nodes, one circle intersection at a time.

    Node ``x_axis`` goes to (d, 0); each further node is placed from its two best-spread
    located neighbours, on the side a third neighbour prefers, else on the +y side. Nodes
    that cannot be placed stay NaN.
    """
    pos = np.full((n_nodes, 2), np.nan)
    pos[origin] = 0.0
    neighbours: dict[int, dict[int, float]] = {k: {} for k in range(n_nodes)}
    for (i, j), d in ranges.items():
        if usable[i] and usable[j]:
            neighbours[i][j] = d
            neighbours[j][i] = d
    if x_axis in neighbours[origin]:
        pos[x_axis] = (neighbours[origin][x_axis], 0.0)
    located = {k for k in range(n_nodes) if not np.isnan(pos[k, 0])}
    while True:
        best = None
        for k in range(n_nodes):
            if k in located or not usable[k]:
                continue
            known = [j for j in neighbours[k] if j in located]
            if len(known) >= 2 and (best is None or len(known) > len(best[1])):
                best = (k, known)
        if best is None:
            break
        k, known = best
        # the neighbour pair whose centres are farthest apart gives the best-conditioned fix
        a, b = max(((a, b) for ai, a in enumerate(known) for b in known[ai + 1:]),
                   key=lambda ab: float(np.hypot(*(pos[ab[0]] - pos[ab[1]]))))
        c1, c2 = circle_intersections(pos[a], neighbours[k][a], pos[b], neighbours[k][b])
        others = [j for j in known if j not in (a, b)]
        if others:
            ranges_k = neighbours[k]
            misfit = [sum((np.hypot(*(c - pos[j])) - ranges_k[j]) ** 2 for j in others) for c in (c1, c2)]
            pos[k] = c1 if misfit[0] <= misfit[1] else c2
        else:
            pos[k] = c1 if c1[1] >= c2[1] else c2
        located.add(k)
    if positive_y < n_nodes and not np.isnan(pos[positive_y, 1]) and pos[positive_y, 1] < 0:
        pos[:, 1] *= -1
    return pos
