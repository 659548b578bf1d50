"""Per-node flags: a node that is not located, may be mirrored, or sits in near-collinear
geometry is marked, never passed on as good."""

from __future__ import annotations

from enum import IntFlag
from functools import lru_cache

import numpy as np

from uwb2mav.solver.problem import Layout


class NodeFlag(IntFlag):
    NONE = 0
    UNDERDETERMINED = 1
    """Not located: fewer than two edges to located nodes (one for the x-axis node), or not
    observable (the Jacobian, gauge fixed, loses rank along it)."""
    MIRROR = 2
    """Its reflection across the line of its neighbours fits nearly as well, and no prior picks the side."""
    DEGENERATE = 4
    """Its ranges come from nearly one direction (near-collinear geometry)."""
    NOT_CONVERGED = 8
    """The solver stopped without converging."""
    INCONSISTENT = 16
    """The frame's ranges disagree with their sigmas (the integrity test failed) and the
    redundancy does not tell which range is at fault; or other starts fit as well and put the
    node elsewhere."""


MIRROR_CHI2 = 9.0
"""A reflection whose cost rises by less than this many sigma^2 fits 'nearly as well'."""

DEGENERATE_RATIO = 0.02
"""Smallest/largest eigenvalue of a node's range information below this: near-collinear."""

_COMPLEX = np.array([1.0, 1.0j])
"""(2,) positions @ _COMPLEX: x + iy."""


@lru_cache(maxsize=256)
def side_nodes(layout: Layout) -> np.ndarray:
    """(N,) located nodes whose only neighbours are the two nodes of the gauge's side line
    (``Gauge.side_line``), when ``Gauge.same_side`` says so. Without a tracked side, the
    side rule places them as it places ``positive_y`` (the paper's convention: a node
    ranging only to origin and x_axis is on the positive side); with one, the tracked side
    holds."""
    out = np.zeros(layout.n_nodes, dtype=bool)
    line = layout.gauge.side_line
    if line is None or not layout.gauge.same_side:
        out.flags.writeable = False
        return out
    on_line = np.isin(layout.inc_other, line)
    off = np.bincount(layout.inc_node[~on_line], minlength=layout.n_nodes)
    out = layout.located & (layout.degree >= 1) & (off == 0)
    out[list(line)] = False
    if not (layout.degree[list(line)] > 0).all():
        out[:] = False
    out.flags.writeable = False
    return out


@lru_cache(maxsize=256)
def _flag_candidates(layout: Layout, positive_y: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N,) masks of the nodes that can be DEGENERATE (located, no coordinate held by the
    gauge or a survey) and MIRROR (also two or more neighbours, and not the positive_y node
    when the gauge's side rule alone places it), and the size of sum w^2 (see
    ``geometry_flags``) above which a node is DEGENERATE."""
    degenerate = layout.located & ~layout.pinned
    mirror = layout.located & (layout.degree >= 2)
    if layout.gauge.surveyed:
        mirror[list(layout.gauge.fixed_nodes)] = False
    line = layout.gauge.side_line
    if line is not None and 0 <= positive_y < layout.n_nodes:
        neighbours = layout.inc_other[layout.inc_node == positive_y]
        if set(neighbours.tolist()) <= set(line):
            mirror[positive_y] = False
    # (degree - size) < ratio (degree + size), with the degree as the trace
    threshold = layout.degree * (1 - DEGENERATE_RATIO) / (1 + DEGENERATE_RATIO)
    return degenerate, mirror, threshold


def geometry_flags(positions: np.ndarray, layout: Layout, fitted: np.ndarray, measured: np.ndarray,
                    positive_y: int, sigma: float, initial: np.ndarray | None,
                    weights: np.ndarray | None = None) -> np.ndarray:
    """MIRROR and DEGENERATE bits per node, from its own edges, for F frames at once.

    ``positions`` (F, N, 2); ``fitted`` and ``measured`` (F, E) edge lengths; ``initial``
    (F, N, 2) or None. DEGENERATE: the eigenvalues of the sum of u u^T over a node's edges
    differ by more than 1/DEGENERATE_RATIO. MIRROR: reflecting the node across the line
    that best fits its neighbours raises its cost by less than MIRROR_CHI2 sigma^2, and
    neither the gauge nor a prior in ``initial`` picks the side (the prior's side: the one
    whose point, the node or its reflection, is nearer to it; NaN rows: no prior).
    ``weights`` (E,): each edge's (sigma / sigma_e)^2, None for all ones. Returns (F, N).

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
    change = there * there - here * here
    if weights is not None:
        change *= weights[edge]
    rise = layout.incidence_sum(change[:, None])[0]
    ambiguous = may_mirror & (rise < MIRROR_CHI2 * sigma**2)
    if ambiguous.any() and not layout.gauge.surveyed:
        ambiguous &= ~_congruent(positions, layout, centre, scatter, ambiguous, sigma)
    convention = side_nodes(layout)
    if initial is not None:
        prior = initial @ _COMPLEX
        ambiguous &= ~(np.abs(prior - z) < np.abs(prior - mirrored))  # stays on the side it was tracked on
        if convention.any():
            ambiguous &= ~(convention & np.isnan(prior))
    elif convention.any():
        ambiguous &= ~convention
    ambiguous |= unsided(layout, positive_y)
    return np.where(degenerate, int(NodeFlag.DEGENERATE), 0) | np.where(ambiguous, int(NodeFlag.MIRROR), 0)


@lru_cache(maxsize=256)
def unsided(layout: Layout, positive_y: int) -> np.ndarray:
    """(N,) every located node off the side line when ``positive_y`` is not located: nothing
    then says which of the frame and its mirror image is meant."""
    out = np.zeros(layout.n_nodes, dtype=bool)
    line = layout.gauge.side_line
    if line is not None and 0 <= positive_y < layout.n_nodes and not layout.located[positive_y]:
        out = layout.located & ~layout.pinned
        out[list(line)] = False
    out.flags.writeable = False
    return out


def spread_gauge_mirror(flags: np.ndarray, gauge_nodes: tuple[int, ...], located: np.ndarray) -> np.ndarray:
    """``located``: the nodes that can move (located, with a free coordinate)."""
    """(..., N) flags with MIRROR on every located node where a gauge node is MIRROR or
    DEGENERATE: the other place that node fits (nearly) as well defines another frame, which
    moves every node."""
    if not gauge_nodes:
        return flags
    hit = (flags[..., list(gauge_nodes)] & int(NodeFlag.MIRROR | NodeFlag.DEGENERATE)).any(axis=-1)
    if not hit.any():
        return flags
    return flags | np.where(hit[..., None] & located, int(NodeFlag.MIRROR), 0)


def _congruent(positions: np.ndarray, layout: Layout, centre: np.ndarray, scatter: np.ndarray,
               candidates: np.ndarray, sigma: float) -> np.ndarray:
    """(F, N) candidates whose reflection is the whole layout's mirror image (every other
    located node within sigma of the line), which the gauge's side rule resolves."""
    out = np.zeros_like(candidates)
    z = positions @ _COMPLEX
    located = layout.located
    for f, k in zip(*np.nonzero(candidates), strict=True):
        length = abs(scatter[f, k])
        direction = np.sqrt(scatter[f, k] / length) if length > 0 else 1.0
        others = located.copy()
        others[k] = False
        off = np.abs(((z[f, others] - centre[f, k]) * np.conj(direction)).imag)
        out[f, k] = off.size == 0 or off.max() < sigma
    return out
