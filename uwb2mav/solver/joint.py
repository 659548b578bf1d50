"""The joint solve of one frame: every measured edge in one trf problem, from one or more
starts, then observability, integrity (``integrity``) and flags.

Starts: the warm start (the previous frame's solution, gaps filled from a fresh start), and
when asked for (cold frames, a changed edge set, a failed test) fresh ones: classical MDS or
trilateration from the current ranges, and that start with each node of two neighbours
reflected across their line. Each start runs the Gauss-Newton predictor; the lowest cost
wins, except that the warm start is kept while it fits within MIRROR_CHI2 sigma^2 of the
best (its side of an ambiguity is the tracked one). Fresh solves then re-solve the best
fit's flips (``flips``: nodes of few neighbours, and pieces of the graph on one side of the
line of two nodes, reflected across it), again from a flip that fits better; a light solve
(warm start, changed edge set) flips only the nodes no prior holds, and is done again with
every start where the warm start loses. Where a fresh start wins, nodes that another start
or flip within that band puts elsewhere are MIRROR (a tracked node not, where the fit is
the nearer of the two to its prior).

``warm_fit`` is ``solve_checked`` of the commonest frame, in Python floats: warm, the same
edge set, a small layout on its unrolled kernels (``unrolled``); it hands any other frame
back (the Localizer's warm path).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.linalg.lapack import dposv
from scipy.optimize import least_squares

from uwb2mav.network import Pair
from uwb2mav.solver import flips, integrity, unrolled
from uwb2mav.solver.flags import MIRROR_CHI2, NodeFlag, geometry_flags, side_nodes
from uwb2mav.solver.geometry import (
    _seed_edges,
    align,
    circle_intersections,
    classical_mds,
    mds_map,
    neighbour_map,
    reflect_across,
    surveyed_start,
    to_gauge,
    trilaterate,
)
from uwb2mav.solver.losses import irls_weights, robust_cost
from uwb2mav.solver.problem import (
    LARGE_PARAMS,
    Gauge,
    Layout,
    Objective,
    gradient,
    inverse_spd,
    normal_equations,
    parameter_covariance,
    problem_for,
    recent_factor,
    spd_factor,
)

GTOL = 1e-8
"""trf's gradient tolerance: it stops at once where the (weighted) gradient J^T rho' r is below it."""

STEP_DONE = 1e-9
"""A Gauss-Newton step this small (metres) ends the predictor: the next would be ~1e-18."""

ROBUST_SCALE = {"linear": 1.0, "soft_l1": 2.0, "huber": 2.0, "cauchy": 2.0, "arctan": 3.0}
"""Robust losses leave the quadratic regime at ROBUST_SCALE[loss] * sigma_e. soft_l1 and huber
grow linearly beyond it, so an NLOS range still pulls; cauchy and arctan (bounded: its
weights fall as 1/z^2) all but ignore ranges many sigma off, arctan with a wider knee to
keep its efficiency on clean data."""

FRESH_STARTS = 4
"""Starts from the ranges alone that a fresh solve tries (MDS, trilateration in other orders)."""

MAX_MIRROR_STARTS = 16
"""Most reflected fresh starts per frame (nodes with two or three neighbours)."""


@dataclass
class Problem:
    """One frame's inputs: clean ranges, per-edge sigma, the gauge and the solver settings."""

    ranges: dict[Pair, float]
    sigmas: dict[Pair, float] | None
    """Per-edge sigma, metres; None: ``sigma`` for every edge."""
    sigma: float
    """The reference sigma: residuals are scaled by sigma / sigma_e, metres."""
    gauge: Gauge
    loss: str

    def without(self, edges: set[Pair]) -> Problem:
        return Problem({e: d for e, d in self.ranges.items() if e not in edges}, self.sigmas, self.sigma,
                       self.gauge, self.loss)

    def scale_of(self, edges: tuple[Pair, ...]) -> np.ndarray | None:
        if self.sigmas is None:
            return None
        return np.array([self.sigma / self.sigmas[e] for e in edges])


@dataclass
class Fit:
    """A solved frame before flags; positions in the gauge's frame, metres."""

    layout: Layout
    edges: tuple[Pair, ...]
    measured: np.ndarray
    scale: np.ndarray | None
    x: np.ndarray
    positions: np.ndarray
    scaled: np.ndarray
    """(E,) residuals times sigma / sigma_e."""
    u: np.ndarray
    normal: np.ndarray
    weights: np.ndarray | None
    """IRLS weights of a robust loss at the solution; None for the linear loss."""
    cost: float
    status: int
    message: str
    nfev: int
    dropped: np.ndarray
    """(N,) nodes left out: no start could place them, or not observable."""
    from_warm: bool
    mirror: np.ndarray
    """(N,) nodes another start within the equal-fit band puts elsewhere."""
    lengths: np.ndarray
    """(E,) fitted edge lengths, metres."""
    covariances: np.ndarray = field(default=None)  # type: ignore[assignment]

    @property
    def residuals(self) -> np.ndarray:
        return self.scaled if self.scale is None else self.scaled / self.scale


def _cost(r: np.ndarray, loss: str, scale: float) -> float:
    return float(r @ r) if loss == "linear" else float(robust_cost(r, loss, scale))


def predict(objective: Objective, x: np.ndarray, loss: str, scale: float,
            steps: int = 20) -> tuple[np.ndarray, np.ndarray | None, float]:
    """Gauss-Newton steps (reweighted for robust losses) from a start on this frame's ranges:
    the predictor.

    From the previous frame's solution a few steps bring the gradient below trf's gtol, so
    trf confirms convergence on its first check instead of iterating itself. A step is
    halved until it lowers the cost (or leaves it equal within rounding, ``COST_ROUNDING``);
    four halvings without that end the prediction. Large problems (``LARGE_PARAMS``) reuse
    one factor over several steps (``_predict_chord``); small ones with the linear loss run
    the same steps on the layout's straight-line kernels where ``fit`` set them
    (``Objective.kernels``, ``unrolled``).
    Returns the point, J^T W J at it when it converged there (else None), and its cost.
    """
    if objective.layout.n_params >= LARGE_PARAMS:
        return _predict_chord(objective, x, loss, scale, steps)
    if objective.kernels is not None and loss == "linear":
        return unrolled.predict(objective, objective.kernels, x, GTOL, STEP_DONE, steps)  # type: ignore[arg-type]
    r, u, lengths = objective.geometry(x)
    cost = _cost(r, loss, scale)
    for _ in range(steps):
        normal, grad = normal_equations(objective.layout, u, r,
                                         None if loss == "linear" else irls_weights(r, loss, scale))
        if grad @ grad < (GTOL / 2) ** 2:  # the 2-norm bounds trf's infinity norm
            objective.keep(x, r, u, lengths)
            return x, normal, cost
        _, step, info = dposv(normal, -grad)
        size = np.abs(step).max()  # NaN when any is
        if info != 0 or not math.isfinite(size):
            break
        if size < STEP_DONE:
            # quadratic convergence: the gradient after this step is far below gtol
            x = x + step
            r, u, lengths = objective.geometry(x)
            objective.keep(x, r, u, lengths)
            return x, normal, _cost(r, loss, scale)
        lowered = _descend(objective, x, step, cost, loss, scale, 4)
        if lowered is None:
            break
        x, r, u, lengths, cost = lowered
    return x, None, cost


def _descend(objective: Objective, x: np.ndarray, step: np.ndarray, cost: float, loss: str, scale: float,
             halvings: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float] | None:
    """x + step, the step halved up to ``halvings`` - 1 times until the cost is not worse (within
    COST_ROUNDING): (point, scaled residuals, unit vectors, lengths, cost), None when none is."""
    for _halving in range(halvings):
        trial = x + step
        r, u, lengths = objective.geometry(trial)
        cost_trial = _cost(r, loss, scale)
        if cost_trial <= cost * (1 + COST_ROUNDING):
            return trial, r, u, lengths, cost_trial
        step = step / 2
    return None


COST_ROUNDING = 1e-12
"""A step whose cost is within this fraction of the current one is not worse: near the minimum
the cost's rounding (edges times the machine epsilon) hides a decrease of the last digits."""

CHORD_GAIN = 0.1
"""A step from a kept factor must shrink the gradient's norm at least by this factor, else the
next step refactors at the current point."""


def _predict_chord(objective: Objective, x: np.ndarray, loss: str, scale: float,
                   steps: int) -> tuple[np.ndarray, np.ndarray | None, float]:
    """``predict`` for large problems: the Cholesky factor of J^T W J is kept over steps (the
    chord method; Gauss-Newton itself converges linearly, at the residuals' size over the
    edges' length), starting from this layout's last factor (``recent_factor``: the previous
    frame's solution, which is this frame's warm start; or another start's) and made again
    where a step gains less than CHORD_GAIN or fails to lower the cost (and kept as the
    layout's). At most ``steps`` factorisations."""
    layout = objective.layout
    r, u, lengths = objective.geometry(x)
    cost = _cost(r, loss, scale)
    factor = recent_factor(layout)
    here = False  # the factor is J^T W J at x
    made = 0
    last = math.inf
    for _ in range(3 * steps):
        weights = None if loss == "linear" else irls_weights(r, loss, scale)
        grad = gradient(layout, u, r, weights)
        size = float(grad @ grad)
        if np.abs(grad).max() < GTOL / 2:  # trf's own test (the infinity norm), with the same margin
            objective.keep(x, r, u, lengths)
            return x, normal_equations(layout, u, r, weights)[0], cost
        for _attempt in range(2):
            if factor is None or (not here and size > CHORD_GAIN**2 * last):
                if made == steps:
                    return x, None, cost
                factor = spd_factor(normal_equations(layout, u, r, weights)[0], layout)  # the next start's too
                made += 1
                here = True
                if not factor.ok:
                    return x, None, cost
            step = factor.solve(-grad)
            if not np.isfinite(step).all():
                return x, None, cost
            if here and np.abs(step).max() < STEP_DONE:
                x = x + step
                r, u, lengths = objective.geometry(x)
                objective.keep(x, r, u, lengths)
                weights = None if loss == "linear" else irls_weights(r, loss, scale)
                return x, normal_equations(layout, u, r, weights)[0], _cost(r, loss, scale)
            lowered = _descend(objective, x, step, cost, loss, scale, 4 if here else 1)
            if lowered is not None:
                break
            if here:
                return x, None, cost
            factor = None  # a kept factor's step failed: refactor here and try again
        x, r, u, lengths, cost = lowered  # type: ignore[misc]
        last = size
        here = False
    return x, None, cost


def fresh_start(problem: Problem, usable: np.ndarray, wanted: int = 1) -> list[np.ndarray]:
    """Starts from this frame's ranges alone, in the gauge's frame, best first (up to
    ``wanted``: other growth orders); NaN rows where nothing places a node."""
    g = problem.gauge
    ranges = problem.ranges
    if g.surveyed:
        starts = [surveyed_start(ranges, {f[0]: (f[1], f[2]) for f in g.fixed}, usable)]
        if wanted > 1:
            starts += _mds_map_surveyed(problem, usable)
        return starts[:wanted]
    n = g.n_nodes
    nodes = np.flatnonzero(usable)
    pts = None
    if len(nodes) >= 3 and all((int(a), int(b)) in ranges for ai, a in enumerate(nodes) for b in nodes[ai + 1:]):
        dmat = np.zeros((len(nodes), len(nodes)))
        for ai, a in enumerate(nodes):
            for bi in range(ai + 1, len(nodes)):
                dmat[ai, bi] = dmat[bi, ai] = ranges[(int(a), int(nodes[bi]))]
        index = {int(k): i for i, k in enumerate(nodes)}
        rel = classical_mds(dmat)
        if np.hypot(*(rel[index[g.x_axis]] - rel[index[g.origin]])) > 1e-9:
            pts = np.full((n, 2), np.nan)
            pts[nodes] = to_gauge(rel, index[g.origin], index[g.x_axis], index.get(g.positive_y, len(nodes)))
    starts = [pts] if pts is not None else []
    if pts is None or wanted > 1:
        tri = _trilaterate_small if n <= SMALL_TRILATERATION else trilaterate
        starts += tri(ranges, n, g.origin, g.x_axis, g.positive_y, usable, wanted - len(starts))
    if pts is None and wanted > 1:
        starts[1:1] = _mds_map_relative(problem, usable)
    if g.fixed:
        starts = [s + np.array(g.fixed[0][1:]) for s in starts]
    return starts[:wanted]


SMALL_TRILATERATION = 8
"""Most nodes whose trilateration (``geometry.trilaterate``) runs on ``_trilaterate_small``."""


def _grow_small(pos: list[tuple[float, float] | None], neighbours: dict[int, dict[int, float]],
                usable: np.ndarray) -> list[tuple[float, float] | None]:
    """``geometry.grow`` in Python floats, with the same choices and the same roundings (numpy's
    hypot, squares as products, misfits summed in the neighbours' order); ``pos``: N (x, y)
    or None (not yet located)."""
    pos = list(pos)
    n = len(pos)
    order = [list(neighbours[k]) for k in range(n)]
    located = [p is not None for p in pos]
    closed = -2 * n - 2
    score = [sum(located[m] for m in order[k]) if usable[k] and not located[k] else closed for k in range(n)]
    hypot = np.hypot
    while n:
        top = max(score)
        k = score.index(top)
        if top < 2:
            break
        nb = order[k]
        ranges_k = neighbours[k]
        known = [m for m in nb if located[m]]
        pts = [pos[m] for m in known]
        best, ai, bi = -1.0, 0, 1
        for i in range(len(known)):
            xi, yi = pts[i]  # type: ignore[misc]
            for j in range(i + 1, len(known)):
                xj, yj = pts[j]  # type: ignore[misc]
                spread = float(hypot(xi - xj, yi - yj))
                if spread > best:
                    best, ai, bi = spread, i, j
        a, b = known[ai], known[bi]
        c1, c2 = circle_intersections(pos[a], ranges_k[a], pos[b], ranges_k[b])  # type: ignore[arg-type]
        s1, s2 = (float(c1[0]), float(c1[1])), (float(c2[0]), float(c2[1]))
        if len(known) > 2:
            misfit = []
            for sx, sy in (s1, s2):
                total = 0.0
                for i, m in enumerate(known):
                    if i == ai or i == bi:
                        term = 0.0
                    else:
                        px, py = pts[i]  # type: ignore[misc]
                        r = float(hypot(sx - px, sy - py)) - ranges_k[m]
                        term = r * r
                    total = term if i == 0 else total + term
                misfit.append(total)
            pos[k] = s1 if misfit[0] <= misfit[1] else s2
        else:
            pos[k] = s1 if s1[1] >= s2[1] else s2
        located[k] = True
        score[k] = closed
        for m in nb:
            score[m] += 1
    return pos


def _same_start(a: list[float], b: list[float]) -> bool:
    """``np.allclose(a, b, atol=1e-6, equal_nan=True)`` of two flattened starts, in floats."""
    for x, y in zip(a, b, strict=True):
        if x == y or (x != x and y != y):
            continue
        if not (math.isfinite(x) and math.isfinite(y) and abs(x - y) <= 1e-6 + 1e-5 * abs(y)):
            return False
    return True


def _trilaterate_small(ranges: dict[Pair, float], n_nodes: int, origin: int, x_axis: int, positive_y: int,
                       usable: np.ndarray, seeds_wanted: int = 1) -> list[np.ndarray]:
    """``geometry.trilaterate`` of a small frame, bit for bit, its growth on ``_grow_small``."""
    neighbours = neighbour_map(ranges, usable)
    best = np.full((n_nodes, 2), np.nan)
    others: list[np.ndarray] = []
    seeds = _seed_edges(neighbours, n_nodes, origin, x_axis, seeds_wanted)
    use = [bool(u) for u in usable]
    best_count, best_flat, flat = 0, best.ravel().tolist(), []
    for a, b in seeds:
        start: list[tuple[float, float] | None] = [None] * n_nodes
        start[a] = (0.0, 0.0)
        start[b] = (float(neighbours[a][b]), 0.0)
        grown = _grow_small(start, neighbours, use)  # type: ignore[arg-type]
        pos = np.array([p if p is not None else (math.nan, math.nan) for p in grown])
        placed = np.isfinite(pos[:, 0])
        if not (placed[origin] and placed[x_axis]) or np.hypot(*(pos[x_axis] - pos[origin])) < 1e-9:
            continue
        out = np.full((n_nodes, 2), np.nan)
        marks = placed.tolist()
        out[placed] = to_gauge(pos[placed], *(sum(marks[:k]) if marks[k] else n_nodes
                                              for k in (origin, x_axis, positive_y)))
        count = sum(marks)
        if count > best_count:
            if best_count:
                others.append(best)
                flat.append(best_flat)
            best, best_count, best_flat = out, count, out.ravel().tolist()
        elif count == best_count:
            mine = out.ravel().tolist()
            if not any(_same_start(mine, o) for o in [best_flat, *flat]):
                others.append(out)
                flat.append(mine)
        if placed[usable].all() and len(others) + 1 >= seeds_wanted:
            break
    full = np.isfinite(best[:, 0]).sum()
    return [best] + [o for o in others if np.isfinite(o[:, 0]).sum() == full][: seeds_wanted - 1]


def _mds_map_relative(problem: Problem, usable: np.ndarray) -> list[np.ndarray]:
    g = problem.gauge
    rel, nodes = mds_map(problem.ranges, usable)
    index = {int(k): i for i, k in enumerate(nodes)}
    if g.origin not in index or g.x_axis not in index or not usable[nodes].all():
        return []
    if np.hypot(*(rel[index[g.x_axis]] - rel[index[g.origin]])) < 1e-9:
        return []
    pts = np.full((g.n_nodes, 2), np.nan)
    pts[nodes] = to_gauge(rel, index[g.origin], index[g.x_axis], index.get(g.positive_y, len(nodes)))
    return [pts]


def _mds_map_surveyed(problem: Problem, usable: np.ndarray) -> list[np.ndarray]:
    g = problem.gauge
    rel, nodes = mds_map(problem.ranges, usable)
    fixed = [f for f in g.fixed if f[0] in set(nodes.tolist())]
    if len(fixed) < 2:
        return []
    order = [int(np.flatnonzero(nodes == f[0])[0]) for f in fixed]
    rest = [i for i in range(len(nodes)) if i not in order]
    stacked = rel[order + rest]
    targets = np.array([f[1:] for f in fixed])
    out = []
    for reflect in (False, True):
        moved = align(stacked, targets, reflect)
        pts = np.full((g.n_nodes, 2), np.nan)
        pts[nodes[order + rest]] = moved
        pts[[f[0] for f in fixed]] = targets
        out.append(pts)
    return out


def apply_side(positions: np.ndarray, cov: np.ndarray | None, layout: Layout,
               tracked: np.ndarray | None = None) -> None:
    """The gauge's side rule, in place: reflect everything so that ``positive_y`` is on the
    left of the gauge's line, then each ``side_nodes`` node still on its right alone, unless
    ``tracked`` (N,) says a prior holds its side."""
    gauge = layout.gauge
    line = gauge.side_line
    if line is None:
        return
    located = layout.located
    ax, ay = positions[line[0]].tolist()
    bx, by = positions[line[1]].tolist()
    dx, dy = bx - ax, by - ay
    if not dx * dx + dy * dy > 0:
        return
    py = gauge.positive_y
    swap = False
    if 0 <= py < gauge.n_nodes and located[py]:
        px, pyy = positions[py].tolist()
        swap = dx * (pyy - ay) - dy * (px - ax) < 0
    others, some = _side_nodes(layout)
    if some and tracked is not None:
        others = others & ~tracked
        some = bool(others.any())
    if not swap and not some:
        return
    a = np.array([ax, ay])
    d = np.array([dx, dy])
    unit = d / math.sqrt(float(d @ d))
    flip = 2 * np.outer(unit, unit) - np.eye(2)
    if swap:
        positions[located] = reflect_across(positions[located], a, a + unit)
        if cov is not None:
            cov[:] = flip @ cov @ flip
    for node in np.flatnonzero(others):
        rel = positions[node] - a
        if d[0] * rel[1] - d[1] * rel[0] < 0:
            positions[node] = reflect_across(positions[node], a, a + unit)
            if cov is not None:
                cov[node] = flip @ cov[node] @ flip


@lru_cache(maxsize=256)
def _side_nodes(layout: Layout) -> tuple[np.ndarray, bool]:
    """``side_nodes(layout)`` and whether it holds any node; once per layout."""
    nodes = side_nodes(layout)
    return nodes, bool(nodes.any())


def _mirror_starts(start: np.ndarray, layout: Layout) -> list[np.ndarray]:
    """``start`` with one node of two or three neighbours reflected across the line of two of
    its neighbours (the other intersection of their range circles), up to MAX_MIRROR_STARTS
    starts, fewest neighbours first."""
    out: list[np.ndarray] = []
    few = (layout.degree >= 2) & (layout.degree <= 3) & layout.located & ~layout.pinned & ~side_nodes(layout)
    nodes = np.flatnonzero(few)
    for node in nodes[np.argsort(layout.degree[nodes], kind="stable")]:
        others = layout.inc_other[layout.inc_node == node]
        for ai in range(len(others)):
            for bi in range(ai + 1, len(others)):
                a, b = start[others[ai]], start[others[bi]]
                if not (np.isfinite(a).all() and np.isfinite(b).all()) or np.hypot(*(a - b)) < 1e-9:
                    continue
                alt = start.copy()
                alt[node] = reflect_across(start[node], a, b)
                out.append(alt)
                if len(out) >= MAX_MIRROR_STARTS:
                    return out
    return out


@lru_cache(maxsize=256)
def not_unique(layout: Layout) -> np.ndarray:
    """(N,) located free nodes whose placement the edge graph does not make unique.

    Unique (a sufficient test; Eren et al. 2004, trilateration graphs are globally rigid):
    the nodes the frame holds (fixed nodes; or origin, x_axis and a node adjacent to both,
    whose side the side rule picks), then every node with three or more neighbours already
    unique, repeatedly; and a node placed by the side rule alone (``positive_y`` or, under
    ``same_side``, a node ranging to the side line's two nodes only). Any other node may have
    another placement that fits as well (a flip of the part it is in: a graph that is rigid
    but not redundantly rigid is not globally rigid, Hendrickson 1992). In the relative
    frame, where ``positive_y`` does not become unique, nothing is (the frame's side is its).
    """
    n = layout.n_nodes
    gauge = layout.gauge
    located = layout.located
    adjacency: list[set[int]] = [set() for _ in range(n)]
    for i, j in layout.edges:
        adjacency[i].add(j)
        adjacency[j].add(i)
    unique = np.zeros(n, dtype=bool)
    line = gauge.side_line
    if gauge.surveyed:
        unique[list(gauge.fixed_nodes)] = True
        if gauge.mirror_line is not None:  # collinear fixed nodes: the side rule needs positive_y
            py = gauge.positive_y
            if line is not None and located[py] and len(adjacency[py] & set(gauge.fixed_nodes)) >= 2:
                unique[py] = True
            elif line is None or not unique[py]:
                unique[:] = False
                unique[list(gauge.fixed_nodes)] = True
                _grow_unique(unique, adjacency, located)
                out = located & layout.free.reshape(-1, 2).any(axis=1)
                out.flags.writeable = False
                return out  # nothing picks the side: every free node may be mirrored
    else:
        o, x, py = gauge.origin, gauge.x_axis, gauge.positive_y
        base = adjacency[o] & adjacency[x] & set(np.flatnonzero(located).tolist())
        if x in adjacency[o] and base:
            third = py if py in base else min(base)
            unique[[o, x, third]] = True
        elif x in adjacency[o] and located[py] and adjacency[py] <= {o, x} and adjacency[py]:
            unique[[o, x, py]] = True
        else:
            # no triangle on the base: any triangle whose trilateration reaches the gauge nodes
            for a in np.flatnonzero(located)[:64]:
                for b in adjacency[a]:
                    if b <= a:
                        continue
                    for c in adjacency[a] & adjacency[b]:
                        if c <= b:
                            continue
                        trial = np.zeros(n, dtype=bool)
                        trial[[a, b, c]] = True
                        _grow_unique(trial, adjacency, located)
                        if trial[[o, x, py]].all():
                            unique = trial
                            break
                    if unique.any():
                        break
                if unique.any():
                    break
    convention = side_nodes(layout)
    if unique.any():
        unique |= convention & located
        if line is not None and 0 <= gauge.positive_y < n and located[gauge.positive_y] \
                and adjacency[gauge.positive_y] and adjacency[gauge.positive_y] <= set(line) \
                and unique[list(line)].all():
            unique[gauge.positive_y] = True
        _grow_unique(unique, adjacency, located)
    if not gauge.surveyed and not unique[gauge.positive_y]:
        unique[:] = False
        unique[[gauge.origin, gauge.x_axis]] = True
    out = located & layout.free.reshape(-1, 2).any(axis=1) & ~unique
    if not gauge.surveyed and (min(gauge.origin, gauge.x_axis), max(gauge.origin, gauge.x_axis)) in layout.edges:
        out[gauge.x_axis] = False  # its x is its range to the origin
    out.flags.writeable = False
    return out


GLOBAL_TEST_NODES = 40
"""Layouts with more located nodes are judged by trilateration alone (``not_unique``)."""

_unique_cache: dict[int, tuple[Layout, np.ndarray]] = {}


def ambiguous_nodes(layout: Layout, u: np.ndarray, param_inv: np.ndarray | None,
                    weights: np.ndarray | None) -> np.ndarray:
    """(N,) nodes whose placement may not be unique: ``not_unique``, unless the whole graph
    is globally rigid (Jackson and Jordan 2005: in the plane, 3-connected and redundantly
    rigid; redundantly rigid when every edge's redundancy number is positive). Judged once
    per layout (the answer is the graph's, for generic positions). ``param_inv`` (J^T W J)^-1
    is read only up to GLOBAL_TEST_NODES located nodes (None above)."""
    hit = _unique_cache.get(id(layout))
    if hit is not None and hit[0] is layout:
        return hit[1]
    out = not_unique(layout)
    located = [int(k) for k in np.flatnonzero(layout.located)]
    if out.any() and 4 <= len(located) <= GLOBAL_TEST_NODES and len(layout.edges) > layout.n_params:
        core = _core(layout, located)
        if core is not None:
            red = integrity.redundancy_numbers(layout, u, param_inv, weights)
            inside = np.array([i in core and j in core for i, j in layout.edges])
            if (red[inside] > 1e-6).all() and _three_connected(layout, sorted(core)) \
                    and _spare_edge(layout, u, param_inv, weights, inside):
                out = out.copy()
                out[list(core)] = False
                out.flags.writeable = False
    if len(_unique_cache) > 256:
        _unique_cache.clear()
    _unique_cache[id(layout)] = (layout, out)
    return out


def _spare_edge(layout: Layout, u: np.ndarray, param_inv: np.ndarray, weights: np.ndarray | None,
                inside: np.ndarray) -> bool:
    """True when the core stays redundantly rigid without any one of its edges (``inside``):
    every edge's redundancy number after the removal of edge e, r_f - M_ef^2 / M_ee (M = I - H,
    H the weighted hat matrix), stays positive. Global rigidity (generic) makes the
    realization unique for exact ranges; with noisy ones, another realization that fits
    every range but one within noise is ruled out only if the graph is globally rigid
    without that range too (else one coincidence in that range's length hides it)."""
    jac = layout.jacobian(u)
    sym = np.triu(param_inv) + np.triu(param_inv, 1).T
    hat = jac @ sym @ jac.T
    if weights is not None:
        root = np.sqrt(weights)
        hat = hat * root[:, None] * root[None, :]
    m = (np.eye(len(hat)) - hat)[np.ix_(inside, inside)]
    diag = np.diagonal(m)
    if not (diag > 1e-6).all():
        return False
    after = diag[None, :] - m * m / diag[:, None]
    np.fill_diagonal(after, np.inf)
    return bool((after > 1e-6).all())


def _core(layout: Layout, located: list[int]) -> set[int] | None:
    """The located nodes left once nodes of two or fewer ranges are stripped, repeatedly (each
    such node can flip; its ranges check nothing else); None when that strips a node the
    frame needs or leaves fewer than four."""
    gauge = layout.gauge
    if gauge.surveyed:
        needed = set(gauge.fixed_nodes)
        if gauge.mirror_line is not None:
            needed.add(gauge.positive_y)
    else:
        needed = {gauge.origin, gauge.x_axis, gauge.positive_y}
    core = set(located)
    adjacency: dict[int, set[int]] = {k: set() for k in located}
    for i, j in layout.edges:
        adjacency[i].add(j)
        adjacency[j].add(i)
    changed = True
    while changed:
        changed = False
        for k in list(core):
            if len(adjacency[k] & core) <= 2:
                if k in needed and not gauge.surveyed:
                    return None
                if k not in set(gauge.fixed_nodes):
                    core.discard(k)
                    changed = True
    if len(core) < 4 or not needed <= core:
        return None
    return core


def _three_connected(layout: Layout, nodes: list[int]) -> bool:
    adjacency: dict[int, set[int]] = {k: set() for k in nodes}
    members = set(nodes)
    for i, j in layout.edges:
        if i in members and j in members:
            adjacency[i].add(j)
            adjacency[j].add(i)

    def connected_without(cut: set[int]) -> bool:
        rest = [k for k in nodes if k not in cut]
        seen, stack = {rest[0]}, [rest[0]]
        while stack:
            for m in adjacency[stack.pop()]:
                if m not in seen and m not in cut:
                    seen.add(m)
                    stack.append(m)
        return len(seen) == len(rest)

    return all(connected_without({a, b}) for ai, a in enumerate(nodes) for b in nodes[ai + 1:])


def _grow_unique(unique: np.ndarray, adjacency: list[set[int]], located: np.ndarray) -> None:
    count = np.zeros(len(unique), dtype=int)
    for k in np.flatnonzero(unique):
        for m in adjacency[k]:
            count[m] += 1
    queue = [k for k in range(len(unique)) if located[k] and not unique[k] and count[k] >= 3]
    while queue:
        k = queue.pop()
        if unique[k]:
            continue
        unique[k] = True
        for m in adjacency[k]:
            count[m] += 1
            if located[m] and not unique[m] and count[m] >= 3:
                queue.append(m)


FLIP_ROUNDS = 3
"""Most rounds of flips (``flips``) from the best fit so far, while one fits better."""


def _flip_results(objective: Objective, layout: Layout, results: list, loss: str, f_scale: float,
                  wanted: np.ndarray | None = None, band: float | None = None,
                  prior: np.ndarray | None = None) -> list[tuple[np.ndarray, np.ndarray | None, float, bool]]:
    """The predictor from each flip of the best result, repeated from a flip that fits
    better (a local minimum left); every flip's result, for the equal-fit comparison.
    ``wanted`` (N,): only flips that move one of these nodes (None: any), or that bring a
    node nearer to its ``prior`` (N, 2; NaN rows: none); ``band``: the screen of a large
    layout's single-node flips (``flips.candidates``)."""
    movable = layout.located & ~layout.pinned
    out: list[tuple[np.ndarray, np.ndarray | None, float, bool]] = []
    if wanted is not None and prior is None and not (wanted & movable).any():
        return out
    x, cost = min(((r[0], r[2]) for r in results), key=lambda r: r[1])
    for _round in range(FLIP_ROUNDS):
        found = []
        for alt in flips.candidates(layout.unpack(x), layout, movable, objective.measured,
                                    None if objective.scale is None else objective.scale**2, wanted=wanted,
                                    band=band, prior=prior):
            xa, normal, ca = predict(objective, layout.pack(alt), loss, f_scale)
            found.append((xa, normal, ca, False))
        out += found
        better = min(found, key=lambda r: r[2], default=None)
        if better is None or not better[2] < cost * (1 - 1e-9) - 1e-12:
            break
        x, cost = better[0], better[2]
    return out


def fit(problem: Problem, warm: np.ndarray | None, fresh: bool,
        drop: frozenset[int] = frozenset(), tracked: np.ndarray | None = None,
        thorough: bool | None = None, flip: bool = True, prior: np.ndarray | None = None) -> Fit | None:
    """Solve ``problem`` from the warm start and (``fresh`` or no warm start) fresh starts:
    one, or with ``thorough`` (default: when there is no warm start) all of them (other
    growth orders, MDS-MAP, reflected nodes); None when no frame can be fixed (a gauge node
    not located). ``tracked`` (N,): nodes
    whose side a prior holds (``apply_side``). ``flip``: on fresh solves, also re-solve the
    best fit's flips (``flips``); a light one (not ``thorough``, with ``tracked``) only those
    of untracked nodes, or that bring a node nearer to its ``prior`` (N, 2; the tracked
    positions): a fit that left a node's tracked side no longer holds it there."""
    g = problem.gauge
    keys = tuple(e for e in problem.ranges if e[0] not in drop and e[1] not in drop) if drop else tuple(problem.ranges)
    layout, usable, edges = _problem_for(keys, g)
    if layout is None:
        return None
    measured = np.fromiter(map(problem.ranges.__getitem__, edges), dtype=float, count=len(edges))
    scale = problem.scale_of(edges)
    objective = Objective(layout, measured, scale)
    if problem.loss == "linear":
        objective.kernels = unrolled.kernels(layout, scale is not None)
    f_scale = ROBUST_SCALE[problem.loss] * problem.sigma
    starts: list[tuple[np.ndarray, bool]] = []
    cold = None
    placed = False  # every start places every usable node
    if warm is not None:
        start = warm
        if np.isnan(start[usable] if layout.missing else start).any():
            cold = fresh_start(problem, usable)[0]
            start = np.where(np.isnan(start), cold, start)
        else:
            placed = True
        starts.append((start, True))
    if thorough is None:
        thorough = warm is None
    if warm is None or fresh:
        placed = False
        colds = fresh_start(problem, usable, FRESH_STARTS if fresh and thorough else 1)
        cold = colds[0]
        starts += [(c, False) for c in colds]
        if fresh:
            if thorough:
                starts += [(alt, False) for alt in _mirror_starts(cold, layout)]
            line = g.mirror_line
            if line is not None and g.side_line is None:
                for start, _ in list(starts):
                    alt = start.copy()
                    free = layout.located & ~layout.pinned
                    alt[free] = reflect_across(start[free], start[line[0]], start[line[1]])
                    starts.append((alt, False))
    if not placed:
        unplaced = usable & np.isnan(starts[0][0]).any(axis=1)
        if unplaced.any():
            return fit(problem, warm, fresh, drop | frozenset(int(k) for k in np.flatnonzero(unplaced)), tracked,
                       thorough, flip, prior)
        starts = [s for s in starts if not np.isnan(s[0][usable]).any()]
    results = []
    for start, is_warm in starts:
        x0 = layout.pack(start)
        if layout.n_params == 0:
            results.append((x0, None, _cost(objective.geometry(x0)[0], problem.loss, f_scale), is_warm))
            continue
        x, normal, cost = predict(objective, x0, problem.loss, f_scale)
        results.append((x, normal, cost, is_warm))
    band = MIRROR_CHI2 * problem.sigma**2
    if fresh and flip and layout.n_params:
        # a light solve (the warm start holds the tracked sides) flips only the untracked nodes
        wanted = None if thorough or tracked is None else ~tracked
        results += _flip_results(objective, layout, results, problem.loss, f_scale, wanted, band,
                                 None if wanted is None else prior)
    chosen = best = 0 if len(results) == 1 else min(range(len(results)), key=lambda i: results[i][2])
    if results[0][3] and results[0][2] <= results[best][2] + band:
        chosen = 0
    x, normal, _, from_warm = results[chosen]
    status, message, nfev = 1, "", 0
    if layout.n_params:
        if normal is None:
            tight = {} if problem.loss == "linear" else {"ftol": 1e-12, "xtol": 1e-12}
            result = least_squares(objective.residuals, x, jac=objective.jacobian, bounds=layout.bounds,
                                   method="trf", x_scale=layout.unit_scale, loss=problem.loss, f_scale=f_scale,
                                   **tight)
            if not np.isfinite(result.x).all():
                result.x = x
                result.status = 0
            status, message, nfev = int(result.status), str(result.message), int(result.nfev)
            if not np.array_equal(result.x, x):
                normal = None
            x = result.x
        else:
            status, message, nfev = 1, "`gtol` termination condition is satisfied.", 1
    scaled, u, lengths = objective.final_geometry(x)
    weights = None if problem.loss == "linear" else irls_weights(scaled, problem.loss, f_scale)
    if normal is None and layout.n_params:
        normal = normal_equations(layout, u, scaled, weights)[0]
    if normal is None:
        normal = np.zeros((0, 0))
    small = None
    kept = objective.kernel_normal
    if kept is not None and kept[0] is normal:
        # full rank on the kernels' own factor: what integrity.unobservable would find
        small = unrolled.covariance(objective.kernels, kept[1], problem.sigma,  # type: ignore[arg-type]
                                    integrity.RANK_TOL * RANK_MARGIN)
    if small is None:
        weak = integrity.unobservable(layout, normal)
        if weak is not None:
            return fit(problem, warm, fresh, drop | frozenset(int(k) for k in np.flatnonzero(weak)), tracked,
                       thorough, flip, prior)
        param_inv, cov = parameter_covariance(layout, normal)
        cov *= problem.sigma**2
    else:
        inverse, cov = small
        hit = _unique_cache.get(id(layout))
        # ambiguous_nodes reads it only on a layout's first solve
        param_inv = None if hit is not None and hit[0] is layout \
            else np.array(inverse).reshape(layout.n_params, layout.n_params)
    positions = layout.unpack(x)
    if layout.missing:
        positions[~layout.located] = np.nan
    if param_inv is None and small is None and np.count_nonzero(layout.located) <= GLOBAL_TEST_NODES:
        param_inv = inverse_spd(normal)  # the global-rigidity test's redundancy numbers
    apply_side(positions, cov, layout, tracked)
    parts = ambiguous_nodes(layout, u, param_inv, weights) if layout.n_params else not_unique(layout)
    mirror = parts.copy() if tracked is None else parts & ~tracked
    if len(results) > 1:
        cost_chosen = results[chosen][2]
        for i, (xa, _, ca, _) in enumerate(results):
            if i == chosen or ca > cost_chosen + band:
                continue
            alt = layout.unpack(xa)
            apply_side(alt, None, layout, tracked)
            dist = np.hypot(*(alt - positions).T)
            spread = np.sqrt(np.clip(np.trace(cov, axis1=1, axis2=2), 0.0, None))
            elsewhere = layout.located & (dist > np.maximum(0.05, 3 * spread))
            if from_warm and prior is not None:
                # the tracked side holds where the fit is the nearer of the two to the prior
                elsewhere &= ~(tracked & (np.hypot(*(positions - prior).T) < np.hypot(*(alt - prior).T)))
            mirror |= elsewhere
        if from_warm and tracked is not None and prior is None:
            mirror &= ~tracked  # the tracked side holds
    dropped = ~layout.located
    if drop:
        dropped[list(drop)] = True
    out = Fit(layout, edges, measured, scale, x, positions, scaled, u, normal, weights,
              _cost(scaled, problem.loss, f_scale), status, message, nfev, dropped, from_warm, mirror, lengths)
    out.covariances = cov
    return out


RANK_MARGIN = 1.001
"""``_small_inverse`` takes a matrix as of full rank where ``integrity.unobservable``'s test would
with this margin (its own factorisation rounds differently; nearer the limit it decides)."""

_GRADIENT_LIMIT = (GTOL / 2) ** 2
"""The squared gradient norm ``unrolled.predict`` stops at, as ``predict`` passes it."""



@dataclass(frozen=True, eq=False)
class WarmPlan:
    """What ``warm_fit`` needs of a layout, as Python values (``warm_plan``)."""

    layout: Layout
    k: int
    """Parameters."""
    free: tuple[int, ...]
    """The coordinate (node * 2 + axis) of each parameter, in order (``Layout.pack``)."""
    coords: tuple[tuple[int, float, int, float], ...]
    """Per node: x's parameter (-1: a constant) and the constant, then y's (``Layout.unpack``)."""
    side: tuple[int, int, int] | None
    """``apply_side``'s line and ``positive_y`` (-1 where it takes no part); None: no side rule."""
    side_nodes: tuple[int, ...]
    """``flags.side_nodes``."""
    dof: int
    """Edges minus parameters: the integrity test's redundancy."""
    parts: list = field(default_factory=lambda: [None, None])
    """[``ambiguous_nodes``'s array, its ``tolist()``], the last seen."""

    def pack(self, flat: list[float]) -> tuple[float, ...]:
        """``Layout.pack`` of the positions' ``reshape(-1).tolist()``, as a tuple."""
        return tuple([flat[c] for c in self.free])


def warm_plan(layout: Layout) -> WarmPlan | None:
    """The layout's WarmPlan; None where ``warm_fit`` does not apply: a node not located, or
    no unrolled kernels for it (``unrolled.UNROLL_PARAMS``)."""
    k = layout.n_params
    if layout.missing or layout.edge_blocks is None or not 0 < k <= unrolled.UNROLL_PARAMS:
        return None
    free = tuple(np.flatnonzero(layout.free).tolist())
    colmap, const = layout.colmap.tolist(), layout.const.tolist()
    if [colmap[c] for c in free] != list(range(k)):
        return None
    coords = tuple((colmap[2 * n] if colmap[2 * n] < k else -1, const[2 * n],
                    colmap[2 * n + 1] if colmap[2 * n + 1] < k else -1, const[2 * n + 1])
                   for n in range(layout.n_nodes))
    g = layout.gauge
    line = g.side_line
    side = None
    if line is not None:
        py = g.positive_y
        side = (line[0], line[1], py if 0 <= py < g.n_nodes and layout.located[py] else -1)
    return WarmPlan(layout, k, free, coords, side, tuple(np.flatnonzero(_side_nodes(layout)[0]).tolist()),
                    len(layout.edges) - k)


def warm_fit(plan: WarmPlan, start: tuple[float, ...], measured: list[float], scale: tuple[float, ...] | None,
             sigma: float, tracked: list[bool]) -> tuple | None:
    """``solve_checked`` of a warm frame that keeps its edge set (``fresh`` off, the linear loss)
    on the layout's unrolled kernels, in floats: the predictor from ``start`` (the warm start's
    parameters), the covariance, the side rule's check and the integrity test.

    ``measured`` and ``scale`` (sigma / sigma_e; None: one sigma) per edge in ``Layout.edges``
    order; ``sigma`` the reference sigma, metres; ``tracked`` (N) the nodes a prior holds.
    Returns (the kernels' values (``unrolled.Kernels.run``), positions as N [x, y] lists,
    ``Kernels.blocks``'s answer, the test's verdict (True, or None without redundancy),
    ``ambiguous_nodes`` as N bools), the same numbers ``solve_checked`` gives the frame; None,
    with nothing changed, where that frame would take another way (the predictor stops
    short, J^T J is not clearly of full rank, the side rule moves a node, the test fails, a
    layout not yet on its kernels or judged by ``ambiguous_nodes``): ``solve_checked`` then."""
    layout = plan.layout
    kern = unrolled.ready(layout, scale is not None)
    if kern is None:
        return None
    hit = _unique_cache.get(id(layout))
    if hit is None or hit[0] is not layout:
        return None
    last = kern.last[0]
    prev = last[2] if last is not None and last[0] == start and last[1] == scale else None
    status, values, _ = kern.run(start, measured, scale, _GRADIENT_LIMIT, STEP_DONE, 20, prev)
    if status == 2:
        return None
    k = plan.k
    kk = k + k * k
    inverse = kern.blocks(values[k:kk], sigma * sigma)
    if inverse is None or not inverse[0] > integrity.RANK_TOL * RANK_MARGIN:
        return None
    rows = [[values[cx] if cx >= 0 else vx, values[cy] if cy >= 0 else vy] for cx, vx, cy, vy in plan.coords]
    if plan.side is not None:
        a, b, py = plan.side
        ax, ay = rows[a]
        bx, by = rows[b]
        dx, dy = bx - ax, by - ay
        if dx * dx + dy * dy > 0:
            if py >= 0:
                px, pyy = rows[py]
                if dx * (pyy - ay) - dy * (px - ax) < 0:
                    return None
            for node in plan.side_nodes:
                if not tracked[node]:
                    return None
    verdict = integrity.passes_floats(values[kk:kk + len(measured)], sigma, plan.dof)
    if verdict is False:
        return None
    parts = plan.parts
    if parts[0] is not hit[1]:
        parts[0], parts[1] = hit[1], hit[1].tolist()
    if status == 0:
        kern.last[0] = (values[:k], scale, values)
    return values, rows, inverse, verdict, parts[1]



_last_problem: list = [None]


def _problem_for(keys: tuple[Pair, ...], gauge: Gauge) -> tuple[Layout | None, np.ndarray, tuple[Pair, ...]]:
    """``problem_for``, the last answer kept for the same keys and gauge object (one tuple,
    read and replaced whole)."""
    last = _last_problem[0]
    if last is not None and last[1] is gauge and last[0] == keys:
        return last[2]  # type: ignore[no-any-return]
    out = problem_for(keys, gauge)
    _last_problem[0] = (keys, gauge, out)
    return out


def flags_of(problem: Problem, result: Fit, prior: np.ndarray | None) -> np.ndarray:
    """UNDERDETERMINED, MIRROR, DEGENERATE and NOT_CONVERGED bits of a fit."""
    layout = result.layout
    pos = np.where(layout.located[:, None], result.positions, 0.0)
    fitted = result.lengths
    weights = None if result.scale is None else result.scale**2
    flags = geometry_flags(pos[None], layout, fitted[None], result.measured[None], problem.gauge.positive_y,
                           problem.sigma, None if prior is None else prior[None], weights,
                           result.covariances[None])[0]
    if result.mirror.any():
        flags |= np.where(result.mirror, int(NodeFlag.MIRROR), 0)
    if result.dropped.any():
        flags |= np.where(result.dropped, int(NodeFlag.UNDERDETERMINED), 0)
    if result.status <= 0:
        flags |= np.where(layout.located, int(NodeFlag.NOT_CONVERGED), 0)
    return flags


@dataclass
class Checked:
    """A fit after the integrity test and any exclusion."""

    fit: Fit
    excluded: tuple[Pair, ...]
    inconsistent: np.ndarray
    """(N,) nodes the exclusion could not clear."""
    tested: bool | None
    """Outcome of the final test: True passed, False failed, None no redundancy."""


def _test(result: Fit, sigma: float) -> bool | None:
    return integrity.passes(result.scaled, sigma, result.weights, result.layout.n_params)


def solve_checked(problem: Problem, warm: np.ndarray | None, fresh: bool,
                  prior: np.ndarray | None = None) -> Checked | None:
    """``fit``, then the integrity test; on failure fresh starts, then exclusion. ``prior``
    (N, 2; NaN rows: none) holds the tracked sides. A light fresh solve (warm start, changed
    edge set) where the warm start lost is done again with every start, as a cold frame is:
    the frame's other realizations are then as unknown as on a cold one."""
    tracked = None if prior is None else np.isfinite(prior).all(axis=1)
    result = fit(problem, warm, fresh, tracked=tracked, prior=prior)
    if result is None:
        return None
    light = warm is not None  # the fit was not thorough
    if light and fresh and not result.from_warm and result.layout.n_params:
        again = fit(problem, warm, True, tracked=tracked, thorough=True, prior=prior)
        if again is not None:
            result, light = again, False
    n = problem.gauge.n_nodes
    verdict = _test(result, problem.sigma)
    if verdict is not False:
        return Checked(result, (), np.zeros(n, dtype=bool), verdict)
    if light:
        again = fit(problem, warm, True, tracked=tracked, thorough=True, prior=prior)
        if again is not None:
            result = again
            verdict = _test(result, problem.sigma)
            if verdict is not False:
                return Checked(result, (), np.zeros(n, dtype=bool), verdict)
    return _exclude(problem, result, tracked, prior)


def _suspects(result: Fit, sigma: float) -> np.ndarray:
    layout = result.layout
    inv = inverse_spd(result.normal)
    red = integrity.redundancy_numbers(layout, result.u, inv, result.weights)
    std = integrity.standardised(result.scaled, sigma, red)
    order = np.argsort(-std)
    return order[std[order] > 0][: integrity.CANDIDATES]


def _spread_inconsistent(layout: Layout, inconsistent: np.ndarray) -> np.ndarray:
    """(N,) ``inconsistent`` and, repeatedly, every free node that ranges to one of them and
    to fewer than three others: its place (its side of the line of two) rests on theirs."""
    out = inconsistent.copy()
    free = layout.located & layout.free.reshape(-1, 2).any(axis=1)
    adjacency: list[list[int]] = [[] for _ in range(layout.n_nodes)]
    for i, j in layout.edges:
        adjacency[i].append(j)
        adjacency[j].append(i)
    changed = True
    while changed:
        changed = False
        for k in np.flatnonzero(free & ~out):
            near = adjacency[k]
            if any(out[m] for m in near) and sum(1 for m in near if not out[m]) < 3:
                out[k] = True
                changed = True
    return out


def _unchecked(layout: Layout, edge: Pair) -> np.ndarray:
    """(N,) the ends of an excluded ``edge`` left with at most one range more than free
    coordinates. The frame had a fault, so a second one is as live a hypothesis as the
    first (``integrity.MAX_EXCLUDED``): without one more of its ranges such a node fits its
    rest exactly at another place too (the other intersection of two range circles), and
    the test after the exclusion cannot tell which."""
    out = np.zeros(layout.n_nodes, dtype=bool)
    coords = layout.free.reshape(-1, 2).sum(axis=1)
    for k in edge:
        out[k] = bool(layout.located[k] and coords[k] > 0 and layout.degree[k] <= coords[k] + 1)
    return out


def _exclude(problem: Problem, failed: Fit, tracked: np.ndarray | None, prior: np.ndarray | None = None) -> Checked:
    n = problem.gauge.n_nodes
    excluded: list[Pair] = []
    current, base = failed, problem
    for _round in range(integrity.MAX_EXCLUDED):
        if len(current.edges) - current.layout.n_params < 2:
            break
        passing: list[tuple[Pair, Fit]] = []
        for e in _suspects(current, problem.sigma):
            edge = current.edges[int(e)]
            # from where the fault had pulled the frame, and from the ranges without the edge
            trial = fit(base.without({edge}), current.positions, True, tracked=tracked, thorough=False, flip=False,
                        prior=prior)
            if trial is not None and _test(trial, problem.sigma) is not False:
                passing.append((edge, trial))
        if passing:
            edge, chosen = min(passing, key=lambda p: p[1].cost)
            inconsistent = np.zeros(n, dtype=bool)
            for _, other in passing:
                both = chosen.layout.located & other.layout.located
                dist = np.hypot(*(np.nan_to_num(other.positions) - np.nan_to_num(chosen.positions)).T)
                spread = np.sqrt(np.clip(np.trace(np.nan_to_num(chosen.covariances), axis1=1, axis2=2), 0, None))
                inconsistent |= both & (dist > np.maximum(0.05, 3 * spread))
            if excluded:
                # several faults: which ones the redundancy cannot tell for the nodes they touch
                for i, j in (*excluded, edge):
                    inconsistent[[i, j]] = True
                inconsistent &= chosen.layout.free.reshape(-1, 2).any(axis=1)
            else:
                inconsistent |= _unchecked(chosen.layout, edge)
            if inconsistent.any():
                inconsistent = _spread_inconsistent(chosen.layout, inconsistent)
            # the trials started where the fault had pulled the frame: fresh starts and flips
            refined = fit(base.without({edge}), chosen.positions, True, tracked=tracked, thorough=False, prior=prior)
            if refined is not None and refined.layout is chosen.layout:
                if refined.cost < chosen.cost and _test(refined, problem.sigma) is not False:
                    refined.mirror |= chosen.mirror
                    chosen = refined
                else:
                    chosen.mirror |= refined.mirror
            return Checked(chosen, (*excluded, edge), inconsistent, True)
        # no single exclusion clears it: take out the worst suspect and try again
        suspects = _suspects(current, problem.sigma)
        if not len(suspects):
            break
        edge = current.edges[int(suspects[0])]
        trial = fit(base.without({edge}), current.positions, False, tracked=tracked, prior=prior)
        if trial is None:
            break
        excluded.append(edge)
        base, current = base.without({edge}), trial
    movable = failed.layout.free.reshape(-1, 2).any(axis=1)
    return Checked(failed, (), movable, False)
