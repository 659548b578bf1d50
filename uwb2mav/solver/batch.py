"""Many frames solved together, for replays and reports.

Frames with the same set of measured edges share one problem layout; within it, frames
are taken in chunks of ``chunk`` consecutive frames, every frame of a chunk starting from
the last solution of the chunk before (the first chunk from a per-frame ``solve``). Each
chunk is one vectorised damped Gauss-Newton iteration over all its frames (iteratively
reweighted for robust losses), each frame until its gradient is below ``gtol``, the test
that ends trf per frame: the same minimiser, to about 1e-8 m. A frame that does not
converge is solved with the per-frame path. Covariances and flags are computed for all frames at once with the
same functions as the per-frame path.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from uwb2mav.errors import LocalizationError
from uwb2mav.network import Pair
from uwb2mav.solver.flags import NodeFlag, geometry_flags
from uwb2mav.solver.localization import GTOL, LOSSES, ROBUST_SCALE, solve
from uwb2mav.solver.losses import irls_weights, robust_cost
from uwb2mav.solver.problem import Layout, check_gauge, node_blocks, normalise_ranges, problem_for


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

    @property
    def good_mask(self) -> np.ndarray:
        return (self.flags == 0) & np.isfinite(self.positions).all(axis=-1)


def _evaluate(layout: Layout, x: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals (F, E), Jacobians (F, E, K) and edge lengths (F, E) for parameters x (F, K)."""
    diff = layout.edge_vectors(x)
    norm = np.sqrt(np.einsum("fij,fij->fi", diff, diff))
    return norm - measured, layout.jacobian(diff / np.maximum(norm, 1e-9)[..., None]), norm


def _gauss_newton(layout: Layout, x: np.ndarray, measured: np.ndarray, loss: str, scale: float,
                  gtol: float, max_iter: int) -> tuple[np.ndarray, np.ndarray]:
    """Damped Gauss-Newton on every frame at once, each frame until its gradient J^T W r is below
    ``gtol`` (trf's own first test); returns (x, converged)."""
    x = x.copy()
    frames, k = x.shape
    damping = np.full(frames, 1e-9)
    r, jac, _ = _evaluate(layout, x, measured)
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
        r_t, jac_t, _ = _evaluate(layout, trial, measured[idx])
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
                positive_y: int = 2, loss: str = "linear", sigma: float = 0.03, initial: np.ndarray | None = None,
                chunk: int = 256, gtol: float = GTOL, max_iter: int = 60) -> BatchSolution:
    """Solve every frame of ``frames`` ({(i, j): metres} each) in the gauge of ``solve``."""
    check_gauge(n_nodes, origin, x_axis, positive_y)
    if loss not in LOSSES:
        raise LocalizationError(f"loss: one of {', '.join(LOSSES)}, got {loss!r}")
    count = len(frames)
    positions = np.full((count, n_nodes, 2), np.nan)
    covariances = np.full((count, n_nodes, 2, 2), np.nan)
    flags = np.full((count, n_nodes), int(NodeFlag.UNDERDETERMINED))
    rms = np.full(count, np.nan)
    clean = [normalise_ranges(f, n_nodes) for f in frames]
    groups: dict[tuple[Pair, ...], list[int]] = {}
    for index, f in enumerate(clean):
        groups.setdefault(tuple(sorted(f)), []).append(index)
    scale = ROBUST_SCALE[loss] * sigma
    fallbacks = 0
    measured_of: dict[tuple[Pair, ...], np.ndarray] = {}
    previous = None if initial is None else np.asarray(initial, dtype=float)
    for edges_all, members in groups.items():
        layout, usable, edges = problem_for(edges_all, n_nodes, origin, x_axis)
        if layout is None:
            for index in members:
                positions[index, origin] = 0.0
            continue
        measured_all = measured_of[edges_all] = np.array([[clean[i][e] for e in edges] for i in members])
        first = solve(clean[members[0]], n_nodes, "joint", origin, x_axis, positive_y, previous, loss, sigma)
        start = layout.pack(np.nan_to_num(first.positions))
        prior = first.positions
        for lo in range(0, len(members), chunk):
            rows = np.arange(lo, min(lo + chunk, len(members)))
            measured = measured_all[rows]
            x0 = np.repeat(start[None], len(rows), axis=0)
            x, converged = _gauss_newton(layout, x0, measured, loss, scale, gtol, max_iter)
            pos = layout.unpack(x)
            pos[:, ~usable] = np.nan
            r, jac, fitted = _evaluate(layout, x, measured)
            w = irls_weights(r, loss, scale)
            normal = (jac * w[..., None]).transpose(0, 2, 1) @ jac
            try:
                param_cov = np.linalg.inv(normal) * sigma**2
            except np.linalg.LinAlgError:
                param_cov = np.linalg.pinv(normal) * sigma**2
            cov = node_blocks(layout, param_cov)
            flip = usable[positive_y] & (pos[:, positive_y, 1] < 0)
            pos[flip, :, 1] *= -1
            cov[flip, :, 0, 1] *= -1
            cov[flip, :, 1, 0] *= -1
            index = np.asarray(members)[rows]
            positions[index], covariances[index] = pos, cov
            rms[index] = np.sqrt(np.mean(r**2, axis=1))
            for k in np.flatnonzero(~converged):
                fallbacks += 1
                sol = solve(clean[index[k]], n_nodes, "joint", origin, x_axis, positive_y, prior, loss, sigma)
                positions[index[k]], covariances[index[k]], rms[index[k]] = sol.positions, sol.covariances, \
                    sol.residual_rms
            prior = positions[index[-1]]
            start = layout.pack(np.nan_to_num(prior))
        previous = positions[members[-1]]
    priors = _tracked_priors(positions, initial)
    for edges_all, members in groups.items():
        layout, usable, edges = problem_for(edges_all, n_nodes, origin, x_axis)
        if layout is None:
            continue
        idx = np.asarray(members)
        measured = measured_of[edges_all]
        pos = np.nan_to_num(positions[idx])
        fitted = np.linalg.norm(pos[:, layout.ei] - pos[:, layout.ej], axis=-1)
        group_flags = np.where(usable, 0, int(NodeFlag.UNDERDETERMINED))[None].repeat(len(idx), axis=0)
        group_flags |= geometry_flags(pos, layout, fitted, measured, positive_y, sigma, priors[idx])
        flags[idx] = group_flags
    return BatchSolution(positions, covariances, flags, rms, fallbacks)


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
