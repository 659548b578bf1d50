"""Many frames solved together, for replays and reports.

Frames with the same set of measured edges share one problem layout; within it, frames
are taken in chunks of ``chunk`` consecutive frames, every frame of a chunk starting from
the last solution of the chunk before (the first chunk from a per-frame solve, with fresh
starts as the Localizer makes on a changed edge set). Each chunk is one vectorised damped
Gauss-Newton iteration over all its frames (iteratively reweighted for robust losses), each
frame until its gradient is below ``gtol``, the test that ends trf per frame: the same
minimiser, to about 1e-8 m. Every frame then takes the integrity test (``integrity``); a
frame that fails it, or does not converge, is solved with the per-frame path (fresh starts,
exclusion). Covariances and flags are computed for all frames at once with the same
functions as the per-frame path; the MIRROR flag follows a node's tracked side as the
Localizer does, and the gauge's side (``flags.undecided_side``) is tested on every frame.
A group's first frame is a fresh solve (the edge set changed); the nodes it finds ambiguous
stay MIRROR on the group's other frames, as on the Localizer's while the edge set stays.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from uwb2mav.errors import LocalizationError
from uwb2mav.network import Pair
from uwb2mav.solver import integrity
from uwb2mav.solver.flags import (
    NodeFlag,
    geometry_flags,
    side_nodes,
    spread_gauge_mirror,
    spread_mirror,
    steady_nodes,
    undecided_side,
)
from uwb2mav.solver.joint import GTOL, ROBUST_SCALE, Checked, Problem, solve_checked
from uwb2mav.solver.localization import Fixed, _check_loss, edge_sigmas, solution_of, unlocated
from uwb2mav.solver.losses import irls_weights, robust_cost
from uwb2mav.solver.problem import MAX_RANGE_M, Gauge, Layout, make_gauge, node_blocks, normalise_ranges, problem_for
from uwb2mav.solver.threads import single_thread


@dataclass(frozen=True)
class BatchSolution:
    """Per-frame results of ``solve_batch``; F frames, N nodes, metres."""

    positions: np.ndarray
    """(F, N, 2); NaN where a node could not be located."""
    covariances: np.ndarray
    """(F, N, 2, 2)."""
    flags: np.ndarray
    """(F, N) NodeFlag bits."""
    residual_rms: np.ndarray
    """(F,) RMS of range residuals, metres."""
    fallbacks: int
    """Frames that needed the per-frame path."""
    refused: Counter[Pair] = field(default_factory=Counter)
    """Ranges refused at the door, per pair."""
    excluded: Counter[Pair] = field(default_factory=Counter)
    """Edges the integrity monitor excluded, per pair."""

    @property
    def good_mask(self) -> np.ndarray:
        return (self.flags == 0) & np.isfinite(self.positions).all(axis=-1)


def _evaluate(layout: Layout, x: np.ndarray, measured: np.ndarray,
              scale: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals (F, E), Jacobians (F, E, K) and edge lengths (F, E) for parameters x (F, K);
    residuals and Jacobian rows times ``scale`` (E,) when given."""
    diff = layout.edge_vectors(x)
    norm = np.sqrt(np.einsum("fij,fij->fi", diff, diff))
    u = diff / np.maximum(norm, 1e-9)[..., None]
    if scale is None:
        return norm - measured, layout.jacobian(u), norm
    return (norm - measured) * scale, layout.jacobian(u * scale[:, None]), norm


def _gauss_newton(layout: Layout, x: np.ndarray, measured: np.ndarray, loss: str, scale: float,
                  gtol: float, max_iter: int, weights: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Damped Gauss-Newton on every frame at once, each frame until its gradient J^T W r is below
    ``gtol`` (trf's own first test); returns (x, converged)."""
    x = x.copy()
    frames, k = x.shape
    damping = np.full(frames, 1e-9)
    r, jac, _ = _evaluate(layout, x, measured, weights)
    cost = robust_cost(r, loss, scale)
    converged = np.zeros(frames, dtype=bool)
    going = np.ones(frames, dtype=bool)
    eye = np.eye(k)
    for _ in range(max_iter):
        idx = np.flatnonzero(going)
        w = irls_weights(r[idx], loss, scale)
        ja = jac[idx]
        jw_t = (ja * w[..., None]).transpose(0, 2, 1)
        normal = jw_t @ ja
        grad = (jw_t @ r[idx][..., None])[..., 0]
        done = np.max(np.abs(grad), axis=1) < gtol
        converged[idx[done]] = True
        scaled = normal + (damping[idx, None, None] * np.trace(normal, axis1=1, axis2=2)[:, None, None] / k) * eye
        try:
            step = -np.linalg.solve(scaled, grad[..., None])[..., 0]
        except np.linalg.LinAlgError:
            step = -(np.linalg.pinv(scaled) @ grad[..., None])[..., 0]
        trial = x[idx] + step
        r_t, jac_t, _ = _evaluate(layout, trial, measured[idx], weights)
        cost_t = robust_cost(r_t, loss, scale)
        better = (cost_t <= cost[idx]) & ~done
        take = idx[better]
        x[take], r[take], jac[take], cost[take] = trial[better], r_t[better], jac_t[better], cost_t[better]
        damping[idx] = np.where(better, np.maximum(damping[idx] / 10, 1e-12), damping[idx] * 10)
        going[idx[done | (damping[idx] > 1e3)]] = False  # converged, or stuck: left to the per-frame path
        if not going.any():
            break
    return x, converged


def solve_batch(frames: Sequence[Mapping[Pair, float]], n_nodes: int, origin: int = 0, x_axis: int = 1,
                positive_y: int = 2, loss: str = "linear", sigma: float | Mapping[Pair, float] = 0.03,
                initial: np.ndarray | None = None, chunk: int = 256, gtol: float = GTOL, max_iter: int = 60,
                fixed: Fixed | None = None, max_range_m: float = MAX_RANGE_M,
                calibrated: bool | None = None, same_side: bool = True) -> BatchSolution:
    """Solve every frame of ``frames`` ({(i, j): metres} each) as ``solve`` would, in order,
    the Localizer's way. ``sigma``: one value or {pair: metres}; ``fixed``, ``max_range_m``,
    ``calibrated`` and ``same_side`` as for ``solve``."""
    gauge = make_gauge(n_nodes, origin, x_axis, positive_y, fixed, same_side)
    _check_loss(loss, calibrated)
    if not isinstance(sigma, (int, float, np.floating, Mapping)):
        raise LocalizationError("sigma: one value or {pair: metres} for solve_batch")
    with single_thread():
        return _solve_batch(frames, gauge, loss, sigma, initial, chunk, gtol, max_iter, max_range_m)


def _solve_batch(frames: Sequence[Mapping[Pair, float]], gauge: Gauge, loss: str, sigma: float | Mapping[Pair, float],
                 initial: np.ndarray | None, chunk: int, gtol: float, max_iter: int,
                 max_range_m: float) -> BatchSolution:
    n_nodes = gauge.n_nodes
    count = len(frames)
    empty = unlocated(gauge, "joint", "")
    positions = np.repeat(empty.positions[None], count, axis=0)
    covariances = np.repeat(empty.covariances[None], count, axis=0)
    flags = np.repeat(empty.flags[None], count, axis=0)
    rms = np.full(count, np.nan)
    refused: Counter[Pair] = Counter()
    excluded: Counter[Pair] = Counter()
    clean = []
    for f in frames:
        c, bad = normalise_ranges(f, n_nodes, max_range_m)
        clean.append(c)
        refused.update(bad)
    groups: dict[tuple[Pair, ...], list[int]] = {}
    for index, f in enumerate(clean):
        groups.setdefault(tuple(sorted(f)), []).append(index)
    fallbacks = 0
    own = np.zeros(count, dtype=bool)
    """Frames whose flags come from their per-frame solve."""
    previous = None if initial is None else np.asarray(initial, dtype=float)

    def problem_of(index: int) -> Problem:
        ref, per = edge_sigmas(sigma, clean[index], clean[index])
        return Problem(clean[index], per, ref, gauge, loss)

    def per_frame(index: int, warm: np.ndarray | None, fresh: bool = False, ambiguous: np.ndarray | None = None,
                  checked: Checked | None = None) -> Checked | None:
        """Frame ``index`` the Localizer's way: ``fresh`` after a change of edge set; the
        nodes the group's fresh solve found ambiguous (``ambiguous``) stay MIRROR."""
        problem = problem_of(index)
        if checked is None:
            checked = solve_checked(problem, warm, fresh or warm is None)
        if checked is None:
            sol = unlocated(gauge, "joint", "")
        else:
            if ambiguous is not None and not checked.excluded:
                checked.fit.mirror = checked.fit.mirror | ambiguous
            sol = solution_of(problem, checked, None, ())
        positions[index], covariances[index], flags[index], rms[index] = (sol.positions, sol.covariances,
                                                                           sol.flags, sol.residual_rms)
        excluded.update(sol.excluded)
        own[index] = True
        return checked

    def carried(index: int) -> np.ndarray | None:
        """The warm start after frame ``index``: its located nodes, the rest as before (None
        when nothing is located)."""
        located = np.isfinite(positions[index]).all(axis=1)
        if previous is not None:
            out = np.where(located[:, None], positions[index], previous)
        else:
            out = positions[index]
        return out if np.isfinite(out).all(axis=1).any() else None

    group_data = {}
    for edges_all, members in groups.items():
        layout, usable, edges = problem_for(edges_all, gauge)
        if layout is None:
            continue
        problem = problem_of(members[0])
        scale = problem.scale_of(edges)
        f_scale = ROBUST_SCALE[loss] * problem.sigma
        measured_all = np.array([[clean[i][e] for e in edges] for i in members])
        first = solve_checked(problem, previous, True)
        ambiguous = first.fit.mirror if first is not None else np.zeros(n_nodes, dtype=bool)
        group_data[edges_all] = (layout, measured_all, scale, problem.sigma, ambiguous)
        simple = (first is not None and first.fit.layout is layout and not first.excluded
                  and layout.n_params > 0)
        if not simple:
            for m, index in enumerate(members):
                fallbacks += 1
                checked = per_frame(index, previous, m == 0, ambiguous, first if m == 0 else None)
                if m == 0 and checked is not None and not checked.excluded:
                    ambiguous = checked.fit.mirror
                previous = carried(index)
            continue
        start = layout.pack(first.fit.positions)  # after the side rule
        prior_x = start
        for lo in range(0, len(members), chunk):
            rows = np.arange(lo, min(lo + chunk, len(members)))
            measured = measured_all[rows]
            x0 = np.repeat(start[None], len(rows), axis=0)
            x, converged = _gauss_newton(layout, x0, measured, loss, f_scale, gtol, max_iter, scale)
            pos = layout.unpack(x)
            pos[:, ~layout.located] = np.nan
            r, jac, _ = _evaluate(layout, x, measured, scale)
            w = irls_weights(r, loss, f_scale)
            normal = (jac * w[..., None]).transpose(0, 2, 1) @ jac
            try:
                param_cov = np.linalg.inv(normal) * problem.sigma**2
            except np.linalg.LinAlgError:
                param_cov = np.linalg.pinv(normal) * problem.sigma**2
            cov = node_blocks(layout, param_cov)
            _side(pos, cov, layout, convention=False)
            index = np.asarray(members)[rows]
            positions[index], covariances[index] = pos, cov
            raw = r if scale is None else r / scale
            rms[index] = np.sqrt(np.mean(raw**2, axis=1))
            ok = converged & _passes(r, w, problem.sigma, layout.n_params, loss)
            for k in np.flatnonzero(~ok):
                fallbacks += 1
                warm = layout.unpack(x[k - 1] if k else prior_x)
                per_frame(int(index[k]), warm, False, ambiguous)
            prior_x = x[-1] if ok[-1] else layout.pack(np.nan_to_num(positions[index[-1]]))
            start = prior_x
        previous = carried(members[-1])
    _flag_all(positions, flags, own, groups, group_data, gauge, initial, covariances)
    return BatchSolution(positions, covariances, flags, rms, fallbacks, refused, excluded)


def _passes(r: np.ndarray, w: np.ndarray, sigma: float, n_params: int, loss: str) -> np.ndarray:
    """(F,) frames that pass the integrity test (or have no redundancy to test)."""
    z2 = (r / sigma) ** 2
    if loss == "linear":
        total, used = z2.sum(axis=1), np.full(len(r), r.shape[1])
    else:
        kept = w >= integrity.ROBUST_KEPT
        total, used = (z2 * kept).sum(axis=1), kept.sum(axis=1)
    dof = used - n_params
    limit = np.array([integrity.chi2_limit(int(d)) if d > 0 else np.inf for d in dof])
    return total <= limit


def _side(pos: np.ndarray, cov: np.ndarray, layout: Layout, convention: bool) -> None:
    """``joint.apply_side`` for (F, N, 2) positions and (F, N, 2, 2) covariances, in place;
    the ``side_nodes`` convention only when ``convention`` (a chunk's frames keep the sides of
    the start they share, which applied it)."""
    gauge = layout.gauge
    line = gauge.side_line
    if line is None:
        return
    py = gauge.positive_y
    a, b = pos[:, line[0]].copy(), pos[:, line[1]].copy()
    d = b - a
    unit = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    m = 2 * unit[:, :, None] * unit[:, None, :] - np.eye(2)

    def reflect(frames: np.ndarray, nodes: np.ndarray | slice) -> None:
        rel = pos[frames][:, nodes] - a[frames][:, None, :]
        pos[np.ix_(frames, np.arange(gauge.n_nodes)[nodes])] = a[frames][:, None, :] + np.einsum(
            "fij,fnj->fni", m[frames], rel)
        sub = cov[np.ix_(frames, np.arange(gauge.n_nodes)[nodes])]
        cov[np.ix_(frames, np.arange(gauge.n_nodes)[nodes])] = np.einsum("fij,fnjk,flk->fnil", m[frames], sub,
                                                                         m[frames])

    def right_of(node: int) -> np.ndarray:
        rel = pos[:, node] - a
        return d[:, 0] * rel[:, 1] - d[:, 1] * rel[:, 0] < 0

    if 0 <= py < gauge.n_nodes and layout.located[py]:
        flip = np.flatnonzero(right_of(py))
        if len(flip):
            reflect(flip, layout.located)
    for node in np.flatnonzero(side_nodes(layout) if convention else []):
        flip = np.flatnonzero(right_of(int(node)))
        if len(flip):
            reflect(flip, np.array([node]))


def _flag_all(positions: np.ndarray, flags: np.ndarray, own: np.ndarray, groups: dict, group_data: dict,
              gauge: Gauge, initial: np.ndarray | None, covariances: np.ndarray) -> None:
    """Flags of every frame not solved per frame, and MIRROR following tracked sides."""
    count, n = flags.shape
    priors = _tracked_priors(positions, initial)
    priors[:, list(gauge.defining)] = np.nan
    intrinsic = np.zeros((count, n), dtype=bool)
    tracked = np.zeros((count, n), dtype=bool)
    steady = np.zeros((count, n), dtype=bool)
    side = np.zeros((count, n), dtype=bool)
    layouts: list[Layout | None] = [None] * count
    """Nodes of frames whose side the side rule picks by noise alone (per frame)."""
    mirror = int(NodeFlag.MIRROR)
    for edges_all, members in groups.items():
        if edges_all not in group_data:
            continue
        layout, measured, scale, sigma, ambiguous = group_data[edges_all]
        idx = np.asarray(members)
        keep = ~own[idx]
        if not keep.any():
            continue
        idx, measured = idx[keep], measured[keep]
        pos = np.nan_to_num(positions[idx])
        fitted = np.linalg.norm(pos[:, layout.ei] - pos[:, layout.ej], axis=-1)
        weights = None if scale is None else scale**2
        base = np.where(layout.located, 0, int(NodeFlag.UNDERDETERMINED))[None].repeat(len(idx), axis=0)
        alone = geometry_flags(pos, layout, fitted, measured, gauge.positive_y, sigma, None, weights,
                               covariances[idx])
        with_prior = geometry_flags(pos, layout, fitted, measured, gauge.positive_y, sigma, priors[idx], weights)
        flags[idx] = base | (alone & ~mirror) | np.where(ambiguous, mirror, 0)[None]
        intrinsic[idx] = (alone & mirror) != 0
        tracked[idx] = (with_prior & mirror) != 0
        steady[idx] = steady_nodes(layout, pos, measured, sigma if scale is None else sigma / scale)
        side[idx] = undecided_side(pos, covariances[idx], layout)
        for f in idx:
            layouts[f] = layout
    intrinsic[own] = (flags[own] & mirror) != 0
    tracked[own] = intrinsic[own]
    located = np.isfinite(positions).all(axis=-1)
    movable = np.ones(n, dtype=bool)
    if gauge.surveyed:
        movable[list(gauge.fixed_nodes)] = False
    else:
        movable[gauge.origin] = False
    confirmed = np.zeros(n, dtype=bool)
    if initial is not None:
        confirmed = np.isfinite(np.asarray(initial, dtype=float)).all(axis=-1)
    # frames with nothing ambiguous change no flag and only confirm their located nodes: a
    # run of them is one OR; the per-frame rule runs on the others
    defining = list(gauge.defining)
    ambiguous_bits = int(NodeFlag.MIRROR | NodeFlag.INCONSISTENT)
    hot = intrinsic.any(axis=1) | side.any(axis=1) | ((flags & ambiguous_bits) != 0).any(axis=1)
    if defining:
        hot |= ((flags[:, defining] & int(NodeFlag.MIRROR | NodeFlag.DEGENERATE)) != 0).any(axis=1)
    quiet_from = 0
    for f in np.flatnonzero(hot).tolist():
        if f > quiet_from:
            confirmed = confirmed | located[quiet_from:f].any(axis=0)
        quiet_from = f + 1
        final = intrinsic[f] & ~(confirmed & ~tracked[f])
        if not own[f]:
            flags[f] |= np.where(final | side[f], mirror, 0)
            flags[f] = spread_gauge_mirror(flags[f], gauge.defining, located[f] & movable, steady[f])
            if layouts[f] is not None:
                flags[f] = spread_mirror(flags[f], layouts[f], steady[f])
        ambiguous = (flags[f] & ambiguous_bits) != 0
        confirmed = np.where(located[f], ~ambiguous, confirmed)


def _tracked_priors(positions: np.ndarray, initial: np.ndarray | None) -> np.ndarray:
    """For every frame, each node's last located position before it (``initial`` before the
    first), as the per-frame Localizer carries it."""
    frames, n = positions.shape[:2]
    start = np.full((n, 2), np.nan) if initial is None else np.asarray(initial, dtype=float)
    located = np.isfinite(positions).all(axis=-1)
    last = np.maximum.accumulate(np.where(located, np.arange(frames)[:, None], -1), axis=0)
    before = np.concatenate([np.full((1, n), -1), last[:-1]])  # last located frame strictly before
    history = np.concatenate([positions, start[None]])  # index -1: the start
    return history[before, np.arange(n)[None, :]]
