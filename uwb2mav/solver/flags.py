"""Per-node flags: a node that is not located, may be mirrored, or sits in near-collinear
geometry is marked, never passed on as good.

Near-collinear geometry is judged two ways (``geometry_flags``): the shape of a node's range
directions alone (``DEGENERATE_RATIO``), and whether its linearised covariance can be
trusted at all (``nonlinearity``): where the ranges' curvature over the node's own
uncertainty is large, the estimate is in the nonlinear regime, the Cramer-Rao bound is not
reached and the published sigma would not cover the error.
"""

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
    """Its ranges come from nearly one direction (near-collinear geometry), or its linearised
    covariance is not to be trusted: the ranges' curvature over its sigma is too large
    (``flags.nonlinearity`` above ``CURVATURE_LIMIT``)."""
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

SIGMA_TOLERANCE = 0.1
"""Relative change of a node's linearised sigma tolerated across its confidence region: the
integrity target (RMSE within 1.1 of the Cramer-Rao bound on what is published)."""

REGION = 2.448
"""Radius of the 95 % confidence region of a 2-D position, in sigmas (sqrt of chi-square(2)'s
0.95 quantile, 5.991)."""

CURVATURE_LIMIT = SIGMA_TOLERANCE / REGION
"""Largest ``nonlinearity`` (dimensionless, ~0.041) of a node with redundant ranges that is
published: its linearised sigma then changes by at most SIGMA_TOLERANCE within its 95 %
region (and its ranges' second-order term stays below 5 % of the first-order one there)."""

_DIRECTIONS = np.exp(0.5j * np.pi * np.array([0.0, 0.5, 1.0, 1.5]))
"""cos + i sin of the angles from the major axis at which ``nonlinearity`` looks: 0, 45, 90, 135 deg."""

CURVATURE_CHUNK = 2048
"""Frames per block of the vectorised curvature sums (bounds their memory)."""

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
                    weights: np.ndarray | None = None, covariances: np.ndarray | None = None) -> np.ndarray:
    """MIRROR and DEGENERATE bits per node, from its own edges, for F frames at once.

    ``positions`` (F, N, 2); ``fitted`` and ``measured`` (F, E) edge lengths; ``initial``
    (F, N, 2) or None; ``covariances`` (F, N, 2, 2) the published ones, m^2 (None: no
    curvature test). DEGENERATE: the eigenvalues of the sum of u u^T over a node's edges
    differ by more than 1/DEGENERATE_RATIO, or the node has more ranges than coordinates and
    its ``nonlinearity`` exceeds CURVATURE_LIMIT (its linearised sigma would change by more
    than SIGMA_TOLERANCE within its 95 % region). A node with exactly two ranges is their
    circles' intersection: no fit pulls it along a near-line of neighbours (the fold where
    that intersection turns grazing is the eigenvalue test's, its reflection MIRROR's), and
    its curvature is that of sigma over its ranges' length (their intrinsic curvature is
    zero), which a vehicle well above the modules it ranges to reaches without harm.
    MIRROR: reflecting the node across the line that best fits its neighbours raises its
    cost by less than MIRROR_CHI2 sigma^2, and
    neither the gauge nor a prior in ``initial`` picks the side (the prior's side: the one
    whose point, the node or its reflection, is nearer to it; NaN rows: no prior), and it is
    not one of the ``steady_nodes`` (which its reflection does not move).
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
    if covariances is not None:
        redundant = may_degenerate & (layout.degree > 2)
        if redundant.any() and not _surely_linear(covariances, layout, spread, fitted, weights, redundant):
            degenerate |= redundant & (nonlinearity(positions, covariances, layout, fitted, weights)
                                       > CURVATURE_LIMIT)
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
    if ambiguous.any():
        sigma_e = sigma if weights is None else sigma / np.sqrt(weights)
        ambiguous &= ~steady_nodes(layout, positions, measured, sigma_e)
    return np.where(degenerate, int(NodeFlag.DEGENERATE), 0) | np.where(ambiguous, int(NodeFlag.MIRROR), 0)


def _surely_linear(covariances: np.ndarray, layout: Layout, spread: np.ndarray, fitted: np.ndarray,
                   weights: np.ndarray | None, nodes: np.ndarray) -> bool:
    """True when every node of ``nodes`` has ``nonlinearity`` below CURVATURE_LIMIT in every
    frame by a bound that needs no direction search: with a 1-sigma displacement delta,
    |delta|^2 <= trace(C), sum w a^2 <= |delta|^4 w_max deg / d_min^2 and sum w b^2 >= w_min
    |delta|^2 lambda_min (lambda_min of the node's sum u u^T: (deg - |spread|) / 2), so
    kappa^2 <= trace(C) (w_max / w_min) deg / (d_min^2 lambda_min). False when the bound
    cannot tell (then ``nonlinearity`` decides)."""
    low = (layout.degree - np.abs(spread)) / 2
    d_min = np.min(fitted, axis=-1, keepdims=True)
    denom = (d_min * d_min * low)[:, nodes]
    if not (denom > 0).all():
        return False
    ratio = 1.0 if weights is None else float(np.max(weights) / np.min(weights))
    trace = (covariances[..., 0, 0] + covariances[..., 1, 1])[:, nodes]
    return bool((trace * (ratio * layout.degree[nodes]) < CURVATURE_LIMIT**2 * denom).all())


def nonlinearity(positions: np.ndarray, covariances: np.ndarray, layout: Layout, fitted: np.ndarray,
                 weights: np.ndarray | None = None) -> np.ndarray:
    """(F, N) curvature of each node's range model over its own sigma (dimensionless); 0 for
    nodes without a free coordinate or edges.

    ``positions`` (F, N, 2) and ``covariances`` (F, N, 2, 2) in metres and m^2 (NaN blocks:
    not located); ``fitted`` (F, E) edge lengths, metres; ``weights`` (E,) each edge's
    (sigma / sigma_e)^2, None for all ones.

    Moving node k by delta (metres, its neighbours held) changes edge e's length by
    u_e.delta + (n_e.delta)^2 / (2 d_e) + ..., u_e the unit vector from the neighbour, n_e its
    normal, d_e the length. In range sigmas, velocity b_e = u_e.delta / sigma_e and
    acceleration a_e = (n_e.delta)^2 / (d_e sigma_e). For delta the node's 1-sigma
    displacement along a direction of its covariance ellipse (both principal axes and the
    two diagonals between them), kappa = max ||a|| / ||b||: Bates and Watts' curvature
    (1980, intrinsic and parameter-effects together) of the node's ranges, measured in the
    node's own sigmas. t sigmas along that direction the ranges change by t b + t^2 a / 2:
    the second-order term is t kappa / 2 of the first-order one, and the sensitivity ||b||,
    with it the linearised sigma, changes by a factor within 1 +- t kappa (a.b <= ||a|| ||b||).
    A node at distance h from the line of its neighbours, with sigma s across the line, has
    kappa ~ s / h: its covariance ellipse relative to the distance to the line. A direction
    no range sees (b = 0, a > 0) has infinite curvature.
    """
    frames, n = positions.shape[:2]
    k, other, edge = layout.inc_node, layout.inc_other, layout.inc_edge
    out = np.zeros((frames, n))
    if not len(k):
        return out
    w_inc = None if weights is None else np.asarray(weights, dtype=float)[edge]
    for lo in range(0, frames, CURVATURE_CHUNK):
        hi = min(lo + CURVATURE_CHUNK, frames)
        block = covariances[lo:hi].reshape(hi - lo, n, 4)
        c = np.where(np.isnan(block), 0.0, block)  # not located: no displacement
        # principal axes in closed form: e^(2i theta) = (half + i c01) / radius, theta the major
        # axis; variances mean +- radius
        half = (c[..., 0] - c[..., 3]) / 2
        mean = c[..., 0] - half
        rot = half + 1j * c[..., 1]
        radius = np.abs(rot)
        flat = radius == 0  # round or zero: any axes
        turn = np.sqrt((rot + flat) / (radius + flat))
        major, minor = np.sqrt(mean + radius), np.sqrt(np.maximum(mean - radius, 0.0))
        # 1-sigma displacements, x + iy: major axis, diagonal, minor axis, diagonal: (f, N, 4)
        delta = (major * turn)[..., None] * _DIRECTIONS.real + (1j * minor * turn)[..., None] * _DIRECTIONS.imag
        z = positions[lo:hi] @ _COMPLEX
        length = np.maximum(fitted[lo:hi], 1e-9)[:, edge]  # (f, 2E)
        local = delta[:, k].transpose(0, 2, 1) * np.conj((z[:, k] - z[:, other]) / length)[:, None, :]
        # local (f, 4, 2E): u.delta + i n.delta, metres
        sums = np.empty((hi - lo, 8, len(k)))
        np.square(local.real, out=sums[:, :4])
        across = np.square(local.imag)
        np.divide(across * across, (length * length)[:, None, :], out=sums[:, 4:])
        if w_inc is not None:
            sums *= w_inc
        totals = layout.incidence_sum(sums)  # (8, f, N)
        speed, accel = totals[:4], totals[4:]
        ratio = np.divide(accel, speed, out=np.full_like(accel, np.inf), where=speed > 0)
        ratio[accel <= 0] = 0.0
        out[lo:hi] = np.sqrt(ratio.max(axis=0))
    return out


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


def spread_gauge_mirror(flags: np.ndarray, gauge_nodes: tuple[int, ...], located: np.ndarray,
                        steady: np.ndarray | None = None) -> np.ndarray:
    """(..., N) flags with MIRROR on every node of ``located`` (the nodes that can move:
    located, with a free coordinate) where a node of ``gauge_nodes`` (``Gauge.defining``) is
    MIRROR or DEGENERATE: the other place that node fits (nearly) as well defines another
    frame, which moves every node.

    When the last of them alone is hit (``positive_y``, the side rule's node), the other
    frame is this one reflected across the side line, the line of the others (the relative
    frame's origin and x_axis; with a survey they are fixed): the nodes on that line stay
    where they are and keep their flags. Nor does another frame move the ``steady_nodes``
    (``steady``, (..., N) or None).
    """
    if not gauge_nodes:
        return flags
    bits = int(NodeFlag.MIRROR | NodeFlag.DEGENERATE)
    hit = (flags[..., list(gauge_nodes)] & bits) != 0
    if not hit.any():
        return flags
    anywhere = hit.any(axis=-1)
    moved = np.broadcast_to(located, flags.shape) & anywhere[..., None]
    if len(gauge_nodes) > 1:
        side_only = anywhere & ~hit[..., :-1].any(axis=-1)
        line = np.zeros(flags.shape[-1], dtype=bool)
        line[list(gauge_nodes[:-1])] = True
        moved = moved & ~(side_only[..., None] & line)
    if steady is not None:
        moved = moved & ~steady
    return flags | np.where(moved, int(NodeFlag.MIRROR), 0)


def steady_nodes(layout: Layout, positions: np.ndarray, measured: np.ndarray,
                 sigma_e: float | np.ndarray) -> np.ndarray:
    """(..., N) the x_axis node of a frame the gauge fixes (no survey) when its range to the
    origin is measured and fitted within REGION sigma_e: its coordinate is that range, so
    every other frame that fits the ranges keeps it there (within the fit's band, far below
    a gross error) whatever the gauge's other nodes do.

    ``positions`` (..., N, 2) metres; ``measured`` (..., E) ranges in ``layout.edges`` order;
    ``sigma_e`` one sigma or (E,), metres."""
    out = np.zeros(positions.shape[:-2] + (layout.n_nodes,), dtype=bool)
    g = layout.gauge
    index = _edge_index(layout)
    if g.surveyed or index < 0:
        return out
    sig = np.asarray(sigma_e, dtype=float)
    if sig.ndim:
        sig = sig[index]
    d = positions[..., g.x_axis, :] - positions[..., g.origin, :]
    out[..., g.x_axis] = np.abs(np.hypot(d[..., 0], d[..., 1]) - measured[..., index]) <= REGION * sig
    return out


@lru_cache(maxsize=256)
def _edge_index(layout: Layout) -> int:
    """Index of the origin-x_axis edge in ``layout.edges``; -1 when not measured."""
    g = layout.gauge
    pair = (min(g.origin, g.x_axis), max(g.origin, g.x_axis))
    return layout.edges.index(pair) if pair in layout.edges else -1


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


SIDE_MOVE = 0.05
"""A node that the reflection across the side line moves by less than this (metres), or than
3 of its sigmas, is not moved beyond noise (``undecided_side``)."""


@lru_cache(maxsize=256)
def _side_tested(layout: Layout) -> bool:
    """Whether ``undecided_side`` applies to the layout: a side line, its nodes and
    ``positive_y`` located, and ``positive_y`` ranging to some other node."""
    line = layout.gauge.side_line
    py = layout.gauge.positive_y
    if line is None or not 0 <= py < layout.n_nodes or not layout.located[py] or not layout.located[list(line)].all():
        return False
    return not set(layout.inc_other[layout.inc_node == py].tolist()) <= set(line)


def undecided_side(positions: np.ndarray, covariances: np.ndarray, layout: Layout) -> np.ndarray:
    """(F, N) the nodes of frames whose side is not decided beyond noise: ``positive_y``'s
    distance h from the gauge's side line (``Gauge.side_line``) within sqrt(MIRROR_CHI2) of
    its sigma across that line (h^2 < MIRROR_CHI2 n^T C n, n the line's normal: the fit moved
    onto the line costs less than that), so the frame's mirror image across the line, which
    fits every range as well, is as likely as not a few sigma away. Flagged: the located
    nodes that reflection moves by more than max(SIDE_MOVE, 3 sigma).

    The side rule can then only pick a side by noise; no prior can tell, since the side rule
    itself defines the frame. Not when ``positive_y`` ranges only to the line's two nodes
    (its side is the convention's, and the rest's side relative to it is the fold flags').
    ``positions`` (F, N, 2) metres; ``covariances`` (F, N, 2, 2) m^2, in the gauge's frame
    (the side line's nodes exact in it)."""
    frames, n = positions.shape[:2]
    out = np.zeros((frames, n), dtype=bool)
    if not _side_tested(layout):
        return out
    line = layout.gauge.side_line
    py = layout.gauge.positive_y
    if frames == 1:  # one frame (the per-frame path): the test in plain floats
        (ax, ay), (bx, by), (px, py_) = positions[0, line[0]], positions[0, line[1]], positions[0, py]
        dx, dy = bx - ax, by - ay
        ll = dx * dx + dy * dy
        c = covariances[0, py]
        if not ll > 0:
            return out
        h2 = (dx * (py_ - ay) - dy * (px - ax)) ** 2 / ll
        var = (dy * dy * c[0, 0] - 2 * dx * dy * c[0, 1] + dx * dx * c[1, 1]) / ll
        if not h2 < MIRROR_CHI2 * var:
            return out
    a, b = positions[:, line[0]], positions[:, line[1]]
    d = b - a
    length = np.hypot(d[:, 0], d[:, 1])
    ok = length > 0
    unit = d / np.where(ok, length, 1.0)[:, None]
    normal = np.stack([-unit[:, 1], unit[:, 0]], axis=1)
    h = np.einsum("fi,fi->f", normal, positions[:, py] - a)
    var = np.einsum("fi,fij,fj->f", normal, covariances[:, py], normal)
    undecided = ok & (h * h < MIRROR_CHI2 * np.nan_to_num(var, nan=np.inf))
    if not undecided.any():
        return out
    across = np.einsum("fi,fni->fn", normal, positions - a[:, None, :])
    var_k = np.einsum("fi,fnij,fj->fn", normal, np.nan_to_num(covariances), normal)
    moves = 2 * np.abs(across) > np.maximum(SIDE_MOVE, 3 * np.sqrt(np.clip(var_k, 0.0, None)))
    out = undecided[:, None] & moves & layout.located & np.isfinite(positions).all(axis=-1)
    return out


def spread_mirror(flags: np.ndarray, layout: Layout, steady: np.ndarray | None = None) -> np.ndarray:
    """(N,) ``flags`` with MIRROR also on every free node that ranges to a MIRROR or
    INCONSISTENT node and to fewer unflagged located nodes than it needs to be placed
    uniquely (one more than its free coordinates: three, or two for the x_axis node),
    repeatedly: its place rests on nodes that may be elsewhere, so it may be too. Not the
    ``steady_nodes`` (``steady`` (N,) or None), whose coordinate is their range to the
    origin."""
    bits = int(NodeFlag.MIRROR | NodeFlag.INCONSISTENT)
    hit = (flags & bits) != 0
    if not hit.any():
        return flags
    coords = layout.free.reshape(-1, 2).sum(axis=1)
    candidates = layout.located & (coords > 0) & ~hit
    if steady is not None:
        candidates &= ~steady
    if not candidates.any():
        return flags
    trusted = layout.located & (flags == 0)
    nodes, others = layout.inc_node, layout.inc_other
    out = flags.copy()
    while True:
        near_hit = np.bincount(nodes[hit[others]], minlength=layout.n_nodes) > 0
        good = np.bincount(nodes[trusted[others]], minlength=layout.n_nodes)
        new = candidates & near_hit & (good < coords + 1)
        if not new.any():
            return out
        out[new] |= int(NodeFlag.MIRROR)
        hit |= new
        trusted &= ~new
        candidates &= ~new
