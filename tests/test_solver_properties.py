"""Property test of the localizer on random networks: any subset of edges, any gauge, fixed
and free nodes, ranges corrupted at random. Nothing raises, and no node is returned with
flags 0 and an error beyond max(0.3 m, 6x its Cramer-Rao bound).

Ground truth in the solver's frame is built here from the rules documented in
``problem.Gauge``, without the solver: the relative frame (to_gauge), translated to a single
fixed node, or the surveyed frame itself. Where the gauge's side rule is a convention (a node
ranging only to the two nodes of the side line is on its positive side, as ``positive_y``
is, with ``same_side``), the truth is drawn to follow it; a node that loses all its other ranges in a frame
falls under that convention too, so there either its true position or its reflection
across the line passes.

A gross error on an edge that no other range checks (its redundancy is nil, a node's only
two ranges say) cannot be seen by any estimator; gross corruptions go only on edges between
nodes with four or more ranges each, where the test has redundancy to work with, and whose
redundancy number in the frame (1 - h_e, the share of an error on the edge that shows in its
own residual, from the true geometry) is at least MIN_REDUNDANCY: below it the ranges are as
consistent with the fault as with the truth (a 1 m error on an edge of redundancy 0.005 leaves
a 0.15 sigma residual), and the frame fits equally well with the error spread over its nodes.
Nor does a corruption go where it turns the frame into a clean frame of another layout: where
one end of the edge, reflected across the line of two of its neighbours, more than 0.3 m from
its true place, leaves a frame that fits every range (the corrupted one included) once its
nodes are re-placed, so closely that the integrity test at its false-alarm rate passes it at
the expected noise (misfit plus degrees of freedom below its chi-square threshold; ``_absorbed``). The
ranges are then those of a network with that node at the reflected place, measured without
fault, and no test on them can tell (the redundancy number is the linear form of this; this
is its nonlinear form, the other intersection of two range circles).

UWB2MAV_PROPERTY_EXAMPLES sets the number of examples (40 by default).
"""

from __future__ import annotations

import os

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares
from scipy.special import chdtri

from uwb2mav.solver.batch import solve_batch
from uwb2mav.solver.flags import MIRROR_CHI2
from uwb2mav.solver.geometry import to_gauge
from uwb2mav.solver.integrity import P_FALSE_ALARM
from uwb2mav.solver.localization import Localizer, crlb, solve

SIGMA = 0.03
BAD_VALUES = (float("nan"), float("inf"), 0.0, -1.5, 1e6)
MIN_REDUNDANCY = 0.2


def _redundancy(points: np.ndarray, edges: list, held: list[int]) -> np.ndarray:
    """(E,) 1 - diag(J J^+) of the range Jacobian at ``points``, without the ``held`` nodes'
    coordinates (the projection onto J's column space does not depend on the gauge)."""
    n = len(points)
    jac = np.zeros((len(edges), 2 * n))
    for k, (i, j) in enumerate(edges):
        d = points[i] - points[j]
        u = d / np.linalg.norm(d)
        jac[k, 2 * i:2 * i + 2] = u
        jac[k, 2 * j:2 * j + 2] = -u
    keep = [c for c in range(2 * n) if c // 2 not in held]
    jac = jac[:, keep]
    hat = jac @ np.linalg.pinv(jac, rcond=1e-9)
    return 1.0 - np.diag(hat)


def _absorbed(points: np.ndarray, edges: list, edge: tuple, value: float, held: list[int]) -> bool:
    """True when an end k of ``edge``, reflected across the line of two of its neighbours in
    ``edges`` and re-placed, lands more than 0.3 m from its true place and the whole frame
    then fits every range (``edge`` at ``value`` metres, the others their true lengths) so
    well that the frame's chi-square test, at its false-alarm rate, misses it at the expected
    noise (misfit / sigma^2 + dof below the test's threshold): first k alone against its
    neighbours (Gauss-Newton), then, where that misfit is below 10 MIRROR_CHI2 sigma^2, every
    node but the ``held`` ones (scipy's least_squares on the model written here)."""
    true = {e: float(np.linalg.norm(points[e[0]] - points[e[1]])) for e in edges}
    true[edge] = value
    ei = np.array([e[0] for e in edges])
    ej = np.array([e[1] for e in edges])
    lengths = np.array([true[e] for e in edges])
    free = np.ones(len(points), dtype=bool)
    free[held] = False
    for k in edge:
        near = sorted({j for e in edges for j in e if k in e and j != k})
        wanted = np.array([true[(min(k, j), max(k, j))] for j in near])
        for ai, a in enumerate(near):
            for b in near[ai + 1:]:
                if np.linalg.norm(points[a] - points[b]) < 1e-9:
                    continue
                there = _reflect(points[k], points[a], points[b])
                for _ in range(10):
                    diff = there - points[near]
                    length = np.maximum(np.linalg.norm(diff, axis=1), 1e-9)
                    there = there - np.linalg.lstsq(diff / length[:, None], length - wanted, rcond=None)[0]
                miss = np.linalg.norm(points[near] - there, axis=1) - wanted
                if not (np.linalg.norm(there - points[k]) > 0.3 and miss @ miss < 10 * MIRROR_CHI2 * SIGMA**2):
                    continue
                start = points.copy()
                start[k] = there

                def residuals(x: np.ndarray, start: np.ndarray = start) -> np.ndarray:
                    p = start.copy()
                    p[free] = x.reshape(-1, 2)
                    return np.linalg.norm(p[ei] - p[ej], axis=1) - lengths

                fit = least_squares(residuals, start[free].reshape(-1))
                dof = len(edges) - 2 * int(free.sum()) + (0 if held else 3)
                if dof > 0 and 2 * fit.cost / SIGMA**2 + dof < chdtri(dof, P_FALSE_ALARM):
                    return True
    return False


def _reflect(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = (b - a) / np.linalg.norm(b - a)
    rel = p - a
    return a + 2 * (rel @ d) * d - rel


def _left(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    d, rel = b - a, p - a
    return bool(d[0] * rel[1] - d[1] * rel[0] > 0)


def scenario(n: int, seed: int, density: float, n_fixed: int, frames: int, corrupt_p: float,
             same_side: bool) -> dict:
    """One scenario from the strategy's draws (also used by ``benchmarks/property_failures.py``)."""
    rng = np.random.default_rng(seed)
    size = 2.0 + 1.5 * np.sqrt(n)
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform(0, size, 2)
        if all(np.hypot(*(p - q)) > 0.4 for q in pts):
            pts.append(p)
    truth = np.array(pts)
    all_edges = [(i, j) for i in range(n) for j in range(i + 1, n)]
    edges = [e for e in all_edges if rng.random() < density]
    origin, x_axis, positive_y = (int(k) for k in rng.permutation(n)[:3])
    fixed_nodes = sorted(int(k) for k in rng.permutation(n)[: min(n_fixed, n)])
    return {"same_side": same_side, "n": n, "truth": truth, "edges": edges, "gauge": (origin, x_axis, positive_y),
            "fixed_nodes": fixed_nodes, "frames": frames, "corrupt_p": corrupt_p, "seed": seed}


@st.composite
def scenarios(draw: st.DrawFn) -> dict:
    n = draw(st.integers(3, 16))
    seed = draw(st.integers(0, 2**32 - 1))
    density = draw(st.floats(0.25, 1.0))
    n_fixed = draw(st.sampled_from([0, 0, 1, 2, 3, 4]))
    frames = draw(st.integers(1, 5))
    corrupt_p = draw(st.sampled_from([0.0, 0.05, 0.15]))
    same_side = draw(st.booleans())
    return scenario(n, seed, density, n_fixed, frames, corrupt_p, same_side)


def frames_of(sc: dict) -> tuple[list[dict], np.ndarray, dict | None, tuple[int, int, int], tuple | None]:
    """Frames, the truth in the solver's frame, the fixed positions, the gauge used and the
    side line."""
    n, truth, edges = sc["n"], sc["truth"].copy(), sc["edges"]
    origin, x_axis, positive_y = sc["gauge"]
    rng = np.random.default_rng(sc["seed"] + 1)
    fixed_nodes = sc["fixed_nodes"]
    fixed = None
    if len(fixed_nodes) >= 2:
        line = None
        pts = truth[fixed_nodes]
        far = int(np.argmax(np.hypot(*(pts - pts[0]).T)))
        d = pts[far] - pts[0]
        off = np.abs((pts - pts[0]) @ np.array([-d[1], d[0]]) / np.linalg.norm(d))
        if off.max() <= 1e-6 * max(np.linalg.norm(d), 1.0) and positive_y not in fixed_nodes:
            line = (fixed_nodes[0], fixed_nodes[far])
        frame_truth = truth
    else:
        if len(fixed_nodes) == 1:
            f = fixed_nodes[0]
            if f == x_axis:
                origin, x_axis = f, origin
            elif f == positive_y:
                origin, positive_y = f, origin
            else:
                origin = f
        frame_truth = to_gauge(truth, origin, x_axis, positive_y)
        if len(fixed_nodes) == 1:
            frame_truth = frame_truth + sc["truth"][fixed_nodes[0]]
        line = (origin, x_axis)
    if len(fixed_nodes) >= 2:
        fixed = {k: (float(frame_truth[k, 0]), float(frame_truth[k, 1])) for k in fixed_nodes}
    elif len(fixed_nodes) == 1:
        fixed = {fixed_nodes[0]: (float(frame_truth[fixed_nodes[0], 0]), float(frame_truth[fixed_nodes[0], 1]))}
    if line is not None:
        a, b = frame_truth[line[0]], frame_truth[line[1]]
        if len(fixed_nodes) >= 2 and not _left(frame_truth[positive_y], a, b):
            free = [k for k in range(n) if k not in fixed_nodes]
            frame_truth[free] = [_reflect(frame_truth[k], a, b) for k in free]
        neighbours = {k: {j for e in edges for j in e if k in e and j != k} for k in range(n)}
        for k in range(n):
            if k not in line and neighbours[k] and neighbours[k] <= set(line) and not _left(frame_truth[k], a, b):
                frame_truth[k] = _reflect(frame_truth[k], a, b)
    frames = []
    for _ in range(sc["frames"]):
        frame = {}
        valid = []
        for i, j in edges:
            if rng.random() < 0.1:
                continue  # this frame lost the range
            d = float(np.linalg.norm(frame_truth[i] - frame_truth[j]) + rng.normal(0, SIGMA))
            if rng.random() < sc["corrupt_p"] / 2:
                d = BAD_VALUES[int(rng.integers(len(BAD_VALUES)))]
            else:
                valid.append((i, j))
            frame[(i, j)] = d
        degree = np.bincount(np.array(valid, dtype=int).reshape(-1), minlength=n) if valid else np.zeros(n, int)
        held = fixed_nodes if len(fixed_nodes) >= 2 else []
        redundancy = _redundancy(frame_truth, valid, held) if valid and sc["corrupt_p"] else None
        for k, (i, j) in enumerate(valid):
            if degree[i] >= 4 and degree[j] >= 4 and rng.random() < sc["corrupt_p"] / 2 \
                    and redundancy[k] >= MIN_REDUNDANCY:
                fault = float(rng.uniform(0.5, 3.0))
                if not _absorbed(frame_truth, valid, (i, j),
                                 float(np.linalg.norm(frame_truth[i] - frame_truth[j])) + fault, held):
                    frame[(i, j)] += fault
        frames.append({((j, i) if rng.random() < 0.3 else (i, j)): d for (i, j), d in frame.items()})
    return frames, frame_truth, fixed, (origin, x_axis, positive_y), line


def gross_errors(positions: np.ndarray, flags: np.ndarray, used: tuple, truth: np.ndarray, gauge: tuple,
                 fixed: dict | None, line: tuple | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(nodes with flags 0 and an error beyond the limit, their errors, their limits), metres."""
    good = (flags == 0) & np.isfinite(positions).all(axis=1)
    if not good.any():
        return np.zeros(0, dtype=int), np.zeros(0), np.zeros(0)
    bound = crlb(truth, list(used), SIGMA, gauge[0], gauge[1], fixed=fixed) if used else np.full(len(truth), np.inf)
    err = np.hypot(*(positions - truth).T)
    if line is not None:
        for k in range(len(truth)):
            neighbours = {j for e in used for j in e if k in e and j != k}
            if k not in line and neighbours and neighbours <= set(line):
                there = _reflect(truth[k], truth[line[0]], truth[line[1]])
                err[k] = min(err[k], float(np.hypot(*(positions[k] - there))))
    limit = np.maximum(0.3, 6 * bound)
    bad = good & (err > limit)
    return np.flatnonzero(bad), err[bad], limit[bad]


def _check(positions: np.ndarray, flags: np.ndarray, used: tuple, truth: np.ndarray, gauge: tuple,
           fixed: dict | None, line: tuple | None) -> None:
    bad, err, limit = gross_errors(positions, flags, used, truth, gauge, fixed, line)
    assert not len(bad), (bad, err, limit)


def used_edges(frame: dict, excluded: tuple = (), positions: np.ndarray | None = None) -> tuple:
    """The frame's valid edges less ``excluded``; with ``positions`` (N, 2), only those between
    located nodes (an edge to a node that is not located enters no solution)."""
    out = []
    located = None if positions is None else np.isfinite(positions).all(axis=1)
    for (i, j), d in frame.items():
        key = (min(i, j), max(i, j))
        if np.isfinite(d) and 0 < d <= 300 and key not in excluded and (located is None or located[[i, j]].all()):
            out.append(key)
    return tuple(sorted(out))


PROPERTY_SETTINGS = settings(max_examples=int(os.environ.get("UWB2MAV_PROPERTY_EXAMPLES", "40")), deadline=None,
                             derandomize=True, suppress_health_check=[HealthCheck.too_slow])
"""Examples per property (UWB2MAV_PROPERTY_EXAMPLES, 40 in make test), the same on every run."""


@PROPERTY_SETTINGS
@given(scenarios())
def test_never_raises(sc: dict) -> None:
    frames, _, fixed, _, _ = frames_of(sc)
    n = sc["n"]
    origin, x_axis, positive_y = sc["gauge"]
    loc = Localizer(n, origin, x_axis, positive_y, fixed=fixed, same_side=sc["same_side"])
    for frame in frames:
        one = solve(frame, n, origin=origin, x_axis=x_axis, positive_y=positive_y, fixed=fixed)
        for sol in (one, loc.solve(frame)):
            assert sol.positions.shape == (n, 2) and sol.flags.shape == (n,)
            located = np.isfinite(sol.positions).all(axis=1)
            assert ((sol.flags & 1) != 0).tolist() == (~located).tolist()  # UNDERDETERMINED: NaN, and only then
            assert np.isnan(sol.covariances[~located]).all()
    batch = solve_batch(frames, n, origin, x_axis, positive_y, fixed=fixed)
    assert batch.positions.shape == (len(frames), n, 2)


@PROPERTY_SETTINGS
@given(scenarios())
def test_never_an_unflagged_gross_error(sc: dict) -> None:
    frames, truth, fixed, gauge, line = frames_of(sc)
    n = sc["n"]
    origin, x_axis, positive_y = sc["gauge"]
    same = sc["same_side"]
    if not same:
        line = None  # no convention: a node ranging to the base line alone is MIRROR
    loc = Localizer(n, origin, x_axis, positive_y, fixed=fixed, same_side=same)
    for frame in frames:
        one = solve(frame, n, origin=origin, x_axis=x_axis, positive_y=positive_y, fixed=fixed, same_side=same)
        _check(one.positions, one.flags, one.edges, truth, gauge, fixed, line)
        tracked = loc.solve(frame)
        _check(tracked.positions, tracked.flags, tracked.edges, truth, gauge, fixed, line)
    batch = solve_batch(frames, n, origin, x_axis, positive_y, fixed=fixed, same_side=same)
    for k, frame in enumerate(frames):
        # the batch's per-frame edges are the valid ones between located nodes, less any
        # exclusion (counted, not listed)
        used = used_edges(frame, tuple(batch.excluded), batch.positions[k])
        _check(batch.positions[k], batch.flags[k], used, truth, gauge, fixed, line)
