"""Discrete flips of a solved frame: the other placements a sparse graph can fold into.

A frame solved from a few starts can land in a local minimum where part of the graph is
folded over a line, or it can find one of two placements that fit equally well. Both come
from reflections: a node of few neighbours reflected across the line of two of them, or the
connected piece of the graph on one side of the line through two nodes (``a``, ``b``)
reflected across it (a part held by nodes on or near that line: exactly so when ``a`` and
``b`` separate it from the rest, Hendrickson 1992; within the noise when the rest of its
anchors are near-collinear with them). Each such move, re-solved, is either a better fit
(the frame was in a local minimum), one that fits as well (the nodes it moves are
ambiguous), or a worse one.

In the relative frame a piece may hold the gauge's origin or x_axis node: it is folded all
the same and the frame put back on them (origin at its place, x_axis on the +x ray), the
same shape in the gauge. A light solve (warm start) tries only the moves of nodes no prior
holds, or that bring a node nearer to its prior (a fit that left its tracked side).

``candidates`` lists the moves from a solved frame, cheapest first; the solver re-solves
each (``joint.fit``). Only fresh solves (cold frames, a changed edge set, a failed test) run
them.
"""

from __future__ import annotations

import numpy as np

from uwb2mav.solver.geometry import reflect_across
from uwb2mav.solver.problem import Layout

FEW_NEIGHBOURS = 4
"""Nodes with up to this many neighbours are reflected alone across each pair of them."""

FOLD_NODES = 40
"""Layouts with up to this many located nodes are also tried folded over lines through two
nodes; larger ones only with single-node flips."""

MAX_FLIPS = 64
"""Most moves tried per solve."""

SCREEN_STEPS = 5
"""Gauss-Newton steps of a node re-placed alone (``_screen``)."""

ON_LINE = 1e-9
"""Two nodes closer than this (metres) define no line."""


def _adjacency(layout: Layout) -> list[set[int]]:
    adjacency: list[set[int]] = [set() for _ in range(layout.n_nodes)]
    for i, j in layout.edges:
        adjacency[i].add(j)
        adjacency[j].add(i)
    return adjacency


def _screen(positions: np.ndarray, layout: Layout, adjacency: list[set[int]], moves: list,
            measured: np.ndarray, weights: np.ndarray | None, band: float) -> list[np.ndarray]:
    """Single-node moves of a large layout, each node re-placed alone against its neighbours
    (held), a few Gauss-Newton steps for all at once: those whose own ranges then fit within
    ``band`` (metres^2, weighted) of where it was, as starts (N, 2) with the node there."""
    index = {e: i for i, e in enumerate(layout.edges)}
    width = FEW_NEIGHBOURS
    count = len(moves)
    near = np.zeros((count, width), dtype=int)
    dist = np.zeros((count, width))
    w = np.zeros((count, width))
    for m, (_, nodes, _a, _b) in enumerate(moves):
        k = nodes[0]
        for c, other in enumerate(sorted(adjacency[k])):
            e = index[(min(k, other), max(k, other))]
            near[m, c], dist[m, c] = other, measured[e]
            w[m, c] = 1.0 if weights is None else weights[e]
    nodes = np.array([mv[1][0] for mv in moves])
    lines = np.array([[mv[2], mv[3]] for mv in moves])
    anchors = positions[near]

    def misfit(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        diff = p[:, None, :] - anchors
        length = np.sqrt((diff**2).sum(axis=-1))
        return length - dist, diff / np.maximum(length, 1e-9)[..., None]

    before = (w * misfit(positions[nodes])[0] ** 2).sum(axis=1)
    p = np.array([reflect_across(positions[k], positions[a], positions[b]) for k, (a, b) in zip(nodes, lines,
                                                                                                strict=True)])
    for _ in range(SCREEN_STEPS):
        r, u = misfit(p)
        normal = np.einsum("md,mdi,mdj->mij", w, u, u) + 1e-12 * np.eye(2)
        grad = np.einsum("md,mdi,md->mi", w, u, r)
        p = p - np.linalg.solve(normal, grad[..., None])[..., 0]
    after = (w * misfit(p)[0] ** 2).sum(axis=1)
    out = []
    for m in np.flatnonzero(after < before + band):
        alt = positions.copy()
        alt[nodes[m]] = p[m]
        out.append(alt)
    return out


def _regauge(positions: np.ndarray, layout: Layout) -> None:
    """Move (N, 2) positions rigidly, in place, so that the relative frame's origin is back at
    its constant and the x_axis node on the +x ray from it (the same shape, in the gauge)."""
    g = layout.gauge
    o, x = g.origin, g.x_axis
    home = layout.const.reshape(-1, 2)[o]
    d = positions[x] - positions[o]
    length = float(np.hypot(*d))
    if not length > ON_LINE:
        return
    c, s = d / length
    rot = np.array([[c, s], [-s, c]])
    positions[:] = (positions - positions[o]) @ rot.T + home
    positions[x, 1] = home[1]


def candidates(positions: np.ndarray, layout: Layout, movable: np.ndarray, measured: np.ndarray,
               weights: np.ndarray | None = None, limit: int = MAX_FLIPS,
               wanted: np.ndarray | None = None, band: float | None = None,
               prior: np.ndarray | None = None) -> list[np.ndarray]:
    """Reflected copies of ``positions`` (N, 2, metres): each node with 3 to FEW_NEIGHBOURS
    neighbours across each pair of them, and (small layouts) each connected piece of movable
    nodes on one side of the line through two neighbours of a node, across that line. Up to
    ``limit``, those that break the ranges least first (sum of squared residuals against
    ``measured`` (E,) metres, times ``weights`` (E,) when given, before any re-solve).
    ``movable`` (N,): nodes a move may reflect (located, no coordinate held by the gauge);
    ``wanted`` (N,): only moves that reflect one of these (None: any), or that bring a node
    nearer to its ``prior`` (N, 2, metres; NaN rows: none). Layouts of more than
    FOLD_NODES located nodes try single-node moves only, and with ``band`` (metres^2) only
    those whose node, re-placed alone, fits its own ranges within it (``_screen``)."""
    adjacency = _adjacency(layout)
    n = layout.n_nodes
    moves: list[tuple[int, tuple[int, ...], int, int]] = []
    seen: set[tuple[tuple[int, ...], int, int]] = set()

    def toward_prior(nodes: tuple[int, ...], a: int, b: int) -> bool:
        idx = list(nodes)
        held = prior[idx]
        known = np.isfinite(held).all(axis=1)
        if not known.any():
            return False
        moved = reflect_across(positions[idx], positions[a], positions[b])
        there = np.hypot(*(moved - held).T)
        here = np.hypot(*(positions[idx] - held).T)
        return bool((known & (there < here)).any())

    def add(nodes: tuple[int, ...], a: int, b: int) -> None:
        key = (nodes, min(a, b), max(a, b))
        if key not in seen and (wanted is None or wanted[list(nodes)].any()
                                or (prior is not None and toward_prior(nodes, a, b))):
            seen.add(key)
            moves.append((len(nodes), nodes, a, b))

    located = int(layout.located.sum())
    pairs: set[tuple[int, int]] = set()
    for k in range(n):
        near = sorted(adjacency[k])
        if len(near) < 2 or (located > FOLD_NODES and not (movable[k] and 3 <= len(near) <= FEW_NEIGHBOURS)):
            continue
        for ai, a in enumerate(near):
            for b in near[ai + 1:]:
                if np.hypot(*(positions[a] - positions[b])) > ON_LINE:
                    pairs.add((a, b))
                    if movable[k] and 3 <= len(near) <= FEW_NEIGHBOURS:
                        add((k,), a, b)
    if located <= FOLD_NODES:
        everything = set(np.flatnonzero(layout.located).tolist())
        # the relative frame's held nodes fold too, the frame then put back on them (_regauge)
        held = layout.located & layout.pinned & ~movable if not layout.gauge.surveyed else None
        for a, b in sorted(pairs):
            d = positions[b] - positions[a]
            rel = positions - positions[a]
            side = np.sign(d[0] * rel[:, 1] - d[1] * rel[:, 0])
            for sign in (1.0, -1.0):
                for pool, with_held in ((movable, False), (held, True)):
                    if pool is None or (with_held and not (held & (side == sign)).any()):
                        continue
                    members = {int(k) for k in np.flatnonzero((movable | pool) & (side == sign))} - {a, b}
                    starts = [int(k) for k in np.flatnonzero(held & (side == sign)) if k not in (a, b)] \
                        if with_held else None
                    while members if starts is None else starts:
                        start = members.pop() if starts is None else starts.pop()
                        if start not in members and starts is not None:
                            continue
                        members.discard(start)
                        piece, stack = {start}, [start]
                        while stack:
                            for m in adjacency[stack.pop()]:
                                if m in members:
                                    members.discard(m)
                                    piece.add(m)
                                    stack.append(m)
                        if with_held and not held[list(piece)].any():
                            continue
                        if len(piece) > 1 and len(piece) + 2 < len(everything):
                            add(tuple(sorted(piece)), a, b)
    if not moves:
        return []
    if located > FOLD_NODES and band is not None:
        return _screen(positions, layout, adjacency, moves, measured, weights, band)[:limit]
    alts = np.repeat(positions[None], len(moves), axis=0)
    for m, (_, nodes, a, b) in enumerate(moves):
        idx = list(nodes)
        alts[m, idx] = reflect_across(positions[idx], positions[a], positions[b])
        if layout.pinned[idx].any():
            _regauge(alts[m], layout)
    vec = alts[:, layout.ei] - alts[:, layout.ej]
    miss = (np.sqrt((vec**2).sum(axis=-1)) - measured) ** 2
    if weights is not None:
        miss = miss * weights
    order = np.argsort(np.nan_to_num(miss.sum(axis=1), nan=np.inf), kind="stable")
    return list(alts[order[:limit]])
