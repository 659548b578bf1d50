"""Relative 2D localization of N nodes from calibrated ranges, with scipy's trf.

Frame (``problem.Gauge``): node ``origin`` at (0, 0), node ``x_axis`` on +x (its x is free),
node ``positive_y`` at y > 0, metres; or, with surveyed ``fixed`` nodes, their frame.
``solve`` is the public entry point:

- mode ``seed``: the paper's method. Node ``x_axis`` at (d, 0); every other node from its
  ranges to ``origin`` and ``x_axis`` alone, one small ``least_squares(method="trf")`` each.
- mode ``joint`` (``joint``): one trf problem over every measured edge, analytic Jacobian,
  warm start from ``initial`` (else classical MDS or trilateration), optional robust loss,
  weighted by each edge's sigma; then observability and integrity (``integrity``).

Every frame returns a Solution; only a programming error raises (LocalizationError). A
node is flagged (``NodeFlag``) when it is not located, may be mirrored, sits in
near-collinear geometry, or its frame failed the integrity test in a way the redundancy
cannot resolve. Flagged nodes carry their estimate (NaN when none) but must not be passed
on as good.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from uwb2mav.errors import LocalizationError
from uwb2mav.network import Pair
from uwb2mav.solver.flags import (
    NodeFlag,
    geometry_flags,
    spread_gauge_mirror,
    spread_mirror,
    steady_nodes,
    undecided_side,
)
from uwb2mav.solver.integrity import unobservable
from uwb2mav.solver.joint import (
    GTOL,
    ROBUST_SCALE,
    Checked,
    Problem,
    _problem_for,
    flags_of,
    solve_checked,
    warm_fit,
    warm_plan,
)
from uwb2mav.solver.problem import (
    MAX_RANGE_M,
    Gauge,
    Objective,
    covariances,
    inverse_spd,
    layout_for,
    make_gauge,
    node_blocks,
    normal_equations,
    normalise_ranges,
)
from uwb2mav.solver.smallframe import SMALL_NODES, _Arrays, _bits, finish_flags_list, plan, quiet_tests, solution_flags
from uwb2mav.solver.threads import single_thread

__all__ = ["LOSSES", "ROBUST_SCALE", "GTOL", "MAX_RANGE_M", "NodeFlag", "Solution", "solve", "crlb", "Localizer"]

log = logging.getLogger(__name__)

LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")

_AMBIGUOUS = int(NodeFlag.MIRROR | NodeFlag.INCONSISTENT)
_MIRROR = int(NodeFlag.MIRROR)
_CONVERGED = "`gtol` termination condition is satisfied."
_FLOAT = np.dtype(np.float64)

_SEED_GUESS = (0.5, 1.0)
"""Cold start of the seed method, as fractions of d(origin, x_axis): a point above the axis."""

Fixed = Mapping[int, tuple[float, float]]
"""Surveyed positions {node: (x, y)}, metres."""

SigmaSpec = float | Mapping[Pair, float] | Sequence[float] | np.ndarray
"""One ranging sigma for every edge, one per pair, or one per range in sorted(ranges) order; metres."""

_warned_uncalibrated = False


@dataclass(frozen=True)
class Solution:
    """Result of one ``solve``; positions in the gauge's frame, metres."""

    positions: np.ndarray
    """(N, 2); NaN rows for nodes that could not be located."""
    covariances: np.ndarray
    """(N, 2, 2) position covariance from the Jacobian at the solution, m^2; NaN for nodes not
    located, zero for fixed coordinates."""
    flags: np.ndarray
    """(N,) NodeFlag bits per node."""
    residual_rms: float
    """RMS of range residuals over the edges used, metres."""
    edges: tuple[Pair, ...]
    """Edges that entered the solution."""
    residuals: np.ndarray = field(repr=False)
    """(len(edges),) fitted minus measured distance, metres."""
    success: bool = True
    status: str = ""
    nfev: int = 0
    mode: str = "joint"
    refused: tuple[Pair, ...] = ()
    """Pairs whose range was refused at the door (not finite, <= 0 or > max_range_m)."""
    excluded: tuple[Pair, ...] = ()
    """Edges the integrity monitor excluded as faulty."""
    integrity: bool | None = None
    """The frame's chi-square test after any exclusion: True passed, False failed (its nodes
    are INCONSISTENT), None no redundancy to test."""

    def good(self, node: int) -> bool:
        """True when ``node`` was located and carries no flag."""
        return int(self.flags[node]) == 0 and bool(np.isfinite(self.positions[node]).all())

    @property
    def good_mask(self) -> np.ndarray:
        return (self.flags == 0) & np.isfinite(self.positions).all(axis=1)


def edge_sigmas(sigma: SigmaSpec, ranges: Mapping[Pair, float],
                clean: Mapping[Pair, float]) -> tuple[float, dict[Pair, float] | None]:
    """(reference sigma, per-edge sigma of the clean edges or None when one for all)."""
    if type(sigma) is dict and len(clean) < 8:
        return _few_sigmas(sigma, clean)
    if isinstance(sigma, (int, float, np.floating, np.integer)):
        value = float(sigma)
        if not (value > 0 and math.isfinite(value)):
            raise LocalizationError(f"sigma: a positive standard deviation in metres, got {sigma}")
        return value, None
    per: dict[Pair, float] = {}
    if isinstance(sigma, Mapping):
        for key in clean:
            value = sigma.get(key, sigma.get((key[1], key[0])))  # type: ignore[arg-type]
            if value is None:
                raise LocalizationError(f"sigma: no standard deviation for pair {key}")
            per[key] = float(value)
    else:
        values = np.asarray(sigma, dtype=float).reshape(-1)
        keys = sorted(ranges)
        if len(values) != len(keys):
            raise LocalizationError(f"sigma: one value or one per range in sorted(ranges) ({len(keys)}), "
                                    f"got {len(values)}")
        for (i, j), value in zip(keys, values, strict=True):
            key = (min(i, j), max(i, j))
            if key in clean:
                per[key] = float(value)
    bad = [k for k, v in per.items() if not (v > 0 and math.isfinite(v))]
    if bad:
        raise LocalizationError(f"sigma: positive standard deviations in metres, got {per[bad[0]]} for {bad[0]}")
    if not per:
        return 1.0, None
    ref = float(np.sqrt(np.mean(np.square(list(per.values())))))
    return ref, per


_ABSENT = object()


def _few_sigmas(sigma: dict[Pair, float], clean: Mapping[Pair, float]) -> tuple[float, dict[Pair, float] | None]:
    """``edge_sigmas`` of a {pair: metres} for fewer than 8 clean edges, in plain floats: the
    same reference sigma to the bit (numpy's mean of fewer than 8 values is their sum in
    order, divided by the count)."""
    per: dict[Pair, float] = {}
    total = 0.0
    bad = None
    for key in clean:
        value = sigma.get(key, _ABSENT)
        if value is _ABSENT:
            value = sigma.get((key[1], key[0]))
        if value is None:
            raise LocalizationError(f"sigma: no standard deviation for pair {key}")
        value = per[key] = float(value)  # type: ignore[arg-type]
        if not (value > 0 and math.isfinite(value)) and bad is None:
            bad = key
        total += value * value
    if bad is not None:
        raise LocalizationError(f"sigma: positive standard deviations in metres, got {per[bad]} for {bad}")
    if not per:
        return 1.0, None
    return math.sqrt(total / len(per)), per


def _check_loss(loss: str, calibrated: bool | None) -> None:
    global _warned_uncalibrated
    if loss not in LOSSES:
        raise LocalizationError(f"loss: one of {', '.join(LOSSES)}, got {loss!r}")
    if loss != "linear" and calibrated is False and not _warned_uncalibrated:
        _warned_uncalibrated = True
        log.warning("robust loss %r on uncalibrated ranges: their biases (tens of cm) reach the loss's knee, "
                    "so it discards good ranges; calibrate first or use loss='linear'", loss)


def solve(
    ranges: Mapping[Pair, float],
    n_nodes: int,
    mode: str = "joint",
    origin: int = 0,
    x_axis: int = 1,
    positive_y: int = 2,
    initial: np.ndarray | None = None,
    loss: str = "linear",
    sigma: SigmaSpec = 0.03,
    fixed: Fixed | None = None,
    max_range_m: float = MAX_RANGE_M,
    calibrated: bool | None = None,
    same_side: bool = True,
) -> Solution:
    """Positions of ``n_nodes`` nodes from calibrated ``ranges`` {(i, j): metres}.

    ``initial`` (N, 2) warm-starts the solver (rows may be NaN) and, where it is given,
    picks the side of a mirror ambiguity. ``sigma`` is the ranging standard deviation in
    metres: one value, {pair: metres}, or one per range in ``sorted(ranges)`` order; it
    weights the edges and scales covariances, flags, the integrity test and the robust
    loss. ``fixed`` {node: (x, y)} holds surveyed nodes (see ``problem.Gauge`` for the
    frame). Ranges that are not finite or outside (0, ``max_range_m``] are refused (listed
    in ``Solution.refused``). ``calibrated``: whether the ranges are calibrated (False warns
    once when a robust loss runs on them; None: not said). ``same_side``: the paper's
    assumption that nodes ranging only to origin and x_axis are on positive_y's side
    (``problem.Gauge.same_side``).
    """
    gauge = fixed_gauge(n_nodes, origin, x_axis, positive_y, fixed, same_side, mode)
    gauge, clean, refused, ref, per, initial = _prepare(ranges, n_nodes, origin, x_axis, positive_y, initial,
                                                        loss, sigma, gauge, max_range_m, calibrated, mode)
    with single_thread():
        if mode == "seed":
            return _solve_seed(clean, n_nodes, origin, x_axis, positive_y, initial, ref, refused)
        problem = Problem(clean, per, ref, gauge, loss)
        return _solve_joint(problem, initial, initial, initial is None, refused)


def fixed_gauge(n_nodes: int, origin: int, x_axis: int, positive_y: int, fixed: Fixed | None, same_side: bool,
                mode: str) -> Gauge:
    """The Gauge of these settings; LocalizationError on bad ones."""
    if mode not in ("joint", "seed"):
        raise LocalizationError(f"mode: 'joint' or 'seed', got {mode!r}")
    if mode == "seed" and fixed:
        raise LocalizationError("fixed: surveyed nodes need mode 'joint' (the seed method has no fixed nodes)")
    return make_gauge(n_nodes, origin, x_axis, positive_y, fixed, same_side)


def _prepare(ranges: Mapping[Pair, float], n_nodes: int, origin: int, x_axis: int, positive_y: int,
             initial: np.ndarray | None, loss: str, sigma: SigmaSpec, fixed: Fixed | None | Gauge, max_range_m: float,
             calibrated: bool | None, mode: str):  # noqa: ANN202
    if isinstance(fixed, Gauge):
        gauge = fixed
    else:
        gauge = fixed_gauge(n_nodes, origin, x_axis, positive_y, fixed, False, mode)
    _check_loss(loss, calibrated)
    if not max_range_m > 0:
        raise LocalizationError(f"max_range_m: a positive distance in metres, got {max_range_m}")
    if initial is not None:
        initial = np.asarray(initial, dtype=float)
        if initial.shape != (n_nodes, 2):
            raise LocalizationError(f"initial: shape ({n_nodes}, 2), got {initial.shape}")
    clean, refused = normalise_ranges(ranges, n_nodes, max_range_m)
    ref, per = edge_sigmas(sigma, ranges, clean)
    return gauge, clean, refused, ref, per, initial


def unlocated(gauge: Gauge, mode: str, status: str, refused: tuple[Pair, ...] = ()) -> Solution:
    """Every node UNDERDETERMINED with NaN positions and covariances (surveyed nodes at their
    positions)."""
    n = gauge.n_nodes
    pos = np.full((n, 2), np.nan)
    cov = np.full((n, 2, 2), np.nan)
    flags = np.full(n, int(NodeFlag.UNDERDETERMINED))
    if gauge.surveyed:
        for node, x, y in gauge.fixed:
            pos[node], cov[node], flags[node] = (x, y), 0.0, 0
    return Solution(pos, cov, flags, float("nan"), (), np.zeros(0), False, status, 0, mode, refused)


def _solve_joint(problem: Problem, warm: np.ndarray | None, prior: np.ndarray | None, fresh: bool,
                 refused: tuple[Pair, ...]) -> Solution:
    prior = usable_prior(prior, problem.gauge)
    checked = solve_checked(problem, warm, fresh, prior)
    if checked is None:
        return unlocated(problem.gauge, "joint", "gauge nodes not located", refused)
    return solution_of(problem, checked, prior, refused)


def usable_prior(prior: np.ndarray | None, gauge: Gauge) -> np.ndarray | None:
    """``prior`` without the rows of the nodes that define the frame: the gauge holds them
    where they are, so their tracked position cannot tell a reflection of theirs."""
    if prior is None or not gauge.defining:
        return prior
    out = np.array(prior, dtype=float)
    out[list(gauge.defining)] = np.nan
    return out


def solution_of(problem: Problem, checked: Checked, prior: np.ndarray | None,
                refused: tuple[Pair, ...]) -> Solution:
    """The Solution of a checked fit; ``prior`` picks the side of mirror ambiguities."""
    result = checked.fit
    layout = result.layout
    if layout.n_nodes <= SMALL_NODES:
        flags = solution_flags(result, problem.sigma, problem.gauge.positive_y, checked.inconsistent, prior)
    else:
        flags = _array_flags(problem, checked, prior)
    residuals = result.residuals
    rms = math.sqrt(float(residuals @ residuals) / len(residuals)) if len(residuals) else float("nan")
    cov = result.covariances
    if layout.missing:
        cov[~layout.located] = np.nan
    return Solution(result.positions, cov, flags, rms, result.edges, residuals, result.status > 0,
                    result.message, result.nfev, "joint", refused, checked.excluded, checked.tested)


def _array_flags(problem: Problem, checked: Checked, prior: np.ndarray | None) -> np.ndarray:
    """``solution_of``'s flags on the array path (any number of nodes)."""
    result = checked.fit
    flags = flags_of(problem, result, prior)
    flags |= np.where(checked.inconsistent, int(NodeFlag.INCONSISTENT), 0)
    defining = problem.gauge.defining
    layout = result.layout
    if layout.n_params:
        flags |= np.where(undecided_side(result.positions[None], result.covariances[None], layout)[0],
                          int(NodeFlag.MIRROR), 0)
    if (flags & int(NodeFlag.MIRROR | NodeFlag.INCONSISTENT | NodeFlag.DEGENERATE)).any():
        sigma_e = problem.sigma if result.scale is None else problem.sigma / result.scale
        steady = steady_nodes(layout, result.positions, result.measured, sigma_e)
        if defining and (flags[list(defining)] & int(NodeFlag.MIRROR | NodeFlag.DEGENERATE)).any():
            flags = spread_gauge_mirror(flags, defining, layout.located & layout.free.reshape(-1, 2).any(axis=1),
                                        steady)
        flags = spread_mirror(flags, layout, steady)
    return flags


def _seed_node(d0: float, d1: float, x1: float, x0: np.ndarray) -> np.ndarray:
    def cost(p: np.ndarray) -> np.ndarray:
        return np.array([np.hypot(p[0], p[1]) - d0, np.hypot(p[0] - x1, p[1]) - d1])

    return least_squares(cost, x0, method="trf").x  # type: ignore[no-any-return]


def _solve_seed(ranges: dict[Pair, float], n_nodes: int, origin: int, x_axis: int, positive_y: int,
                initial: np.ndarray | None, sigma: float, refused: tuple[Pair, ...] = ()) -> Solution:
    """The paper's method: node x_axis on the axis at its measured distance, then each other
    node from its two ranges to origin and x_axis alone."""
    positions = np.full((n_nodes, 2), np.nan)
    positions[origin] = 0.0
    flags = np.full(n_nodes, int(NodeFlag.UNDERDETERMINED))
    flags[origin] = 0
    base = (min(origin, x_axis), max(origin, x_axis))
    if base not in ranges:
        cov = np.full((n_nodes, 2, 2), np.nan)
        cov[origin] = 0.0
        return Solution(positions, cov, flags, float("nan"), (), np.zeros(0), False,
                        "no range between origin and x_axis", 0, "seed", refused)
    x1 = ranges[base]
    positions[x_axis] = (x1, 0.0)
    flags[x_axis] = 0
    used: list[Pair] = [base]
    for k in range(n_nodes):
        if k in (origin, x_axis):
            continue
        e0, e1 = (min(k, origin), max(k, origin)), (min(k, x_axis), max(k, x_axis))
        if e0 not in ranges or e1 not in ranges:
            continue
        guess = initial[k] if initial is not None and np.isfinite(initial[k]).all() else np.array(_SEED_GUESS) * x1
        positions[k] = _seed_node(ranges[e0], ranges[e1], x1, guess)
        flags[k] = 0
        used += [e0, e1]
    if positions[positive_y, 1] < 0:
        positions[:, 1] *= -1
    edges = tuple(sorted(set(used)))
    fitted = np.array([np.linalg.norm(positions[i] - positions[j]) for i, j in edges])
    residuals = fitted - np.array([ranges[e] for e in edges])
    usable = flags == 0
    gauge = make_gauge(n_nodes, origin, x_axis, positive_y, None)
    layout = layout_for(n_nodes, edges, gauge, tuple(int(k) for k in np.flatnonzero(usable)))
    objective = Objective(layout, np.array([ranges[e] for e in edges]))
    r, u, _ = objective.geometry(layout.pack(positions))
    cov = covariances(layout, normal_equations(layout, u, r, None)[0], sigma)
    flags |= geometry_flags(positions[None], layout, fitted[None], np.array([ranges[e] for e in edges])[None],
                             positive_y, sigma, None if initial is None else initial[None])[0]
    return Solution(positions, cov, flags, float(np.sqrt(np.mean(residuals**2))), edges, residuals, True,
                    "seed", 0, "seed", refused)


def crlb(positions: np.ndarray, edges: list[Pair] | tuple[Pair, ...], sigma: float | Sequence[float],
         origin: int = 0, x_axis: int = 1, fixed: Fixed | None = None) -> np.ndarray:
    """Per-node Cramer-Rao bound on position RMSE (metres) in the gauge of ``solve``.

    Fisher information: sum over edges of u u^T / sigma_e^2 on the pair's coordinates, with
    the gauge's constant coordinates removed (origin x, y and x_axis y; or, with ``fixed``
    nodes, theirs: a fixed node's bound is 0, and two or more leave no other gauge).
    ``sigma`` is one standard deviation for every edge or one per edge (in ``edges`` order),
    metres. With a rank-deficient information matrix, the nodes along its null space get inf.
    """
    positions = np.asarray(positions, dtype=float)
    n = positions.shape[0]
    edges_t = tuple((min(i, j), max(i, j)) for i, j in edges)
    try:
        sigmas = np.broadcast_to(np.asarray(sigma, dtype=float), (len(edges_t),))
    except ValueError:
        raise LocalizationError(f"sigma: one value or one per edge ({len(edges_t)}), got {np.size(sigma)}") from None
    if not (sigmas > 0).all():
        raise LocalizationError(f"sigma: positive standard deviations in metres, got {sigma}")
    third = next((k for k in range(n) if k not in (origin, x_axis)), 2)  # the side does not change the bound
    gauge = make_gauge(n, origin, x_axis, third, fixed)
    with single_thread():
        layout = layout_for(n, edges_t, gauge, tuple(range(n)))
        if layout.n_params == 0:
            return np.zeros(n)
        pos = positions.copy()
        for node, x, y in gauge.fixed:
            pos[node] = (x, y)
        objective = Objective(layout, np.zeros(len(edges_t)))
        jac = objective.jacobian(layout.pack(pos)) / sigmas[:, None]
        info = jac.T @ jac
        weak = unobservable(layout, info)
        if weak is not None:
            keep = tuple(int(k) for k in np.flatnonzero(~weak))
            sub_edges = tuple(e for e in edges_t if not weak[e[0]] and not weak[e[1]])
            sub_sigmas = sigmas[[k for k, e in enumerate(edges_t) if not weak[e[0]] and not weak[e[1]]]]
            bound = np.full(n, np.inf)
            if sub_edges and all(r in keep for r in gauge.roots):
                layout = layout_for(n, sub_edges, gauge, keep)
                objective = Objective(layout, np.zeros(len(sub_edges)))
                jac = objective.jacobian(layout.pack(pos)) / sub_sigmas[:, None]
                info = jac.T @ jac
                if unobservable(layout, info) is None:
                    blocks = node_blocks(layout, inverse_spd(info))
                    bound[list(keep)] = np.sqrt(np.clip(blocks[keep, 0, 0] + blocks[keep, 1, 1], 0.0, None))
            for node in gauge.fixed_nodes:
                bound[node] = 0.0
            if not gauge.surveyed:
                bound[gauge.origin] = 0.0
            return bound
        blocks = node_blocks(layout, inverse_spd(info))
    return np.sqrt(np.clip(blocks[:, 0, 0] + blocks[:, 1, 1], 0.0, None))


class Localizer:
    """Per-frame solving with the previous solution as the warm start.

    A node whose side of its neighbours' line the ranges cannot tell (two neighbours only)
    is flagged MIRROR until a frame places it unambiguously; from then on the warm start
    keeps it on that side and the flag stays off, unless it crosses over. A side picked by
    nothing but the solver's first guess is never trusted. When the edge set changes or the
    integrity test fails, the frame is solved from fresh starts too, and a warm start that
    fits worse does not survive. Re-initialises (``resets`` counts it) when the solver
    fails, so that a bad frame never poisons the next.

    ``refused`` and ``excluded`` count, per pair, the ranges refused at the door and the
    edges the integrity monitor excluded.

    The warm path (``_warm_solve``): a frame of a small network (``SMALL_NODES``) with the
    last frame's pairs, in the same order and all accepted, the linear loss and a layout on
    its unrolled kernels, is solved without the general path's arrays: ``joint.warm_fit``
    (the predictor from the warm start, the covariance blocks, the side rule's check, the
    test) and the small-frame flags (``smallframe``, the per-node tests compiled per layout)
    on Python floats, one array made for the Solution at the end. Every number is the one the
    general path computes (the same operations in the same order); a frame that would leave
    that path anywhere (a range refused, the predictor stopping short, J^T J near rank
    deficiency, the side rule moving a node, a failed test) is handed, untouched, to the
    general path. ``tests/test_solver_warm.py`` and ``benchmarks.fit_ab`` compare the two.
    """

    def __init__(self, n_nodes: int, origin: int = 0, x_axis: int = 1, positive_y: int = 2,
                 mode: str = "joint", loss: str = "linear", sigma: SigmaSpec = 0.03, fixed: Fixed | None = None,
                 max_range_m: float = MAX_RANGE_M, calibrated: bool | None = None, same_side: bool = True) -> None:
        self.gauge = fixed_gauge(n_nodes, origin, x_axis, positive_y, fixed, same_side, mode)
        _check_loss(loss, calibrated)
        if not max_range_m > 0:
            raise LocalizationError(f"max_range_m: a positive distance in metres, got {max_range_m}")
        self.n_nodes = n_nodes
        self.keys = (origin, x_axis, positive_y)
        self.mode = mode
        self.loss = loss
        self.sigma = sigma
        self.fixed = dict(fixed) if fixed else None
        self.max_range_m = max_range_m
        self.calibrated = calibrated
        self.previous: np.ndarray | None = None
        self.confirmed = np.zeros(n_nodes, dtype=bool)
        """Nodes whose tracked side came from an unambiguous frame."""
        self._edges: frozenset[Pair] | None = None
        self._undefining = np.ones(n_nodes, dtype=bool)
        """Nodes that do not define the frame: a prior can pick their side (``usable_prior``)."""
        self._undefining[list(self.gauge.defining)] = False
        self._ambiguous = np.zeros(n_nodes, dtype=bool)
        """Nodes the last fresh solve found other equally good places for; MIRROR while the
        edge set stays."""
        self._any_ambiguous = False
        self._undefining_list = self._undefining.tolist()
        self._warm_keys: tuple[Pair, ...] | None = None
        """The last frame's clean pairs in their order, while ``_edges`` is their set (``_warm_edges``)."""
        self._warm_edges: frozenset[Pair] | None = None
        self._warm_plan: tuple | None = None
        """(``joint.WarmPlan``, ``smallframe.Plan``, its ``quiet_tests`` unweighted and weighted) of
        the last warm frame's layout."""
        self._warm_capable = n_nodes <= SMALL_NODES
        """Whether frames may take the warm path at all (``_warm_solve``)."""
        self._warm_never: tuple[Pair, ...] | None = None
        """Pairs whose layout never takes the warm path (too large, a node not located)."""
        self._warm_order: tuple[object, object, list[int] | None] = (None, None, None)
        """(``_warm_keys``, the layout's edges, where each edge is among the pairs; None: in order)."""
        self._tracked: tuple[list[bool] | None, list[bool]] = (None, [])
        """(``confirmed`` as a list, the nodes a prior holds: confirmed and not defining the frame)."""
        self.resets = 0
        self.refused: Counter[Pair] = Counter()
        self.excluded: Counter[Pair] = Counter()

    def solve(self, ranges: Mapping[Pair, float], sigma: SigmaSpec | None = None) -> Solution:
        """Solve one frame {(i, j): metres}; ``sigma`` (as for ``solve``) overrides the
        Localizer's for this frame (edges ranged from one end or both, say)."""
        if self._edges is not None and self._edges is self._warm_edges and self.previous is not None \
                and self.mode == "joint" and self.loss == "linear" and self.max_range_m > 0:
            sol = self._warm_solve(ranges, sigma)
            if sol is not None:
                return sol
        origin, x_axis, positive_y = self.keys
        if self.previous is None:
            self.resets += 1
            self.confirmed[:] = False
        gauge = self.gauge
        _check_loss(self.loss, None)
        if not self.max_range_m > 0:
            raise LocalizationError(f"max_range_m: a positive distance in metres, got {self.max_range_m}")
        clean, refused = normalise_ranges(ranges, self.n_nodes, self.max_range_m)
        ref, per = edge_sigmas(self.sigma if sigma is None else sigma, ranges, clean)
        if refused:
            self.refused.update(refused)
        with single_thread():
            if self.mode == "seed":
                sol = _solve_seed(clean, self.n_nodes, origin, x_axis, positive_y, self.previous, ref, refused)
            else:
                edges = frozenset(clean)
                fresh = self.previous is None or edges != self._edges
                self._edges = edges
                if self._warm_capable:
                    self._warm_keys = tuple(clean)
                    self._warm_edges = edges if self._warm_keys != self._warm_never else None
                prior = None
                if self.previous is not None:  # usable_prior of the confirmed rows
                    prior = np.where((self.confirmed & self._undefining)[:, None], self.previous, np.nan)
                problem = Problem(clean, per, ref, gauge, self.loss)
                checked = solve_checked(problem, self.previous, fresh, prior)
                if checked is None:
                    sol = unlocated(gauge, "joint", "gauge nodes not located", refused)
                else:
                    if fresh or checked.excluded:
                        self._ambiguous = checked.fit.mirror
                        self._any_ambiguous = bool(self._ambiguous.any())
                    if self._any_ambiguous:
                        checked.fit.mirror = checked.fit.mirror | self._ambiguous
                    sol = solution_of(problem, checked, prior, refused)
        if sol.excluded:
            self.excluded.update(sol.excluded)
        if sol.success:
            confirmed = (sol.flags & _AMBIGUOUS) == 0
            if math.isfinite(np.add.reduce(sol.positions, axis=None)):  # every node located: the sum is finite
                self.previous = sol.positions.copy()
                self.confirmed = confirmed
            else:
                keep = np.isfinite(sol.positions).all(axis=1)
                prev = self.previous if self.previous is not None else np.full((self.n_nodes, 2), np.nan)
                self.previous = np.where(keep[:, None], sol.positions, prev)
                self.confirmed = np.where(keep, confirmed, self.confirmed)
        else:
            self.previous = None
            self._edges = None
        return sol

    def _warm_inputs(self, ranges: Mapping[Pair, float], keys: tuple[Pair, ...],
                     sigma: SigmaSpec) -> tuple[list[float], list[float] | None, float] | None:
        """``normalise_ranges`` and ``edge_sigmas`` of a frame whose pairs are ``keys`` in that
        order (the last frame's clean pairs): (ranges, per-edge sigmas or None, reference sigma)
        in ``keys`` order, the same numbers; None where a pair differs, a range would be refused
        or a sigma is not a plain positive one (the general path then says what is wrong)."""
        high = self.max_range_m
        values = []
        try:
            if type(sigma) is dict:
                sigmas = []
                total = 0.0
                for (key, d), want in zip(ranges.items(), keys, strict=True):
                    value = float(d)
                    if key != want or not 0.0 < value <= high:
                        return None
                    values.append(value)
                    s = sigma.get(key, _ABSENT)
                    if s is _ABSENT:
                        s = sigma.get((key[1], key[0]))
                    if s is None:
                        return None
                    s = float(s)  # type: ignore[arg-type]
                    if not (s > 0 and math.isfinite(s)):
                        return None
                    total += s * s
                    sigmas.append(s)
                if len(sigmas) < 8:  # as _few_sigmas
                    return values, sigmas, math.sqrt(total / len(sigmas))
                return values, sigmas, float(np.sqrt(np.mean(np.square(sigmas))))
            if isinstance(sigma, (int, float, np.floating, np.integer)):
                ref = float(sigma)
                if not (ref > 0 and math.isfinite(ref)):
                    return None
                for (key, d), want in zip(ranges.items(), keys, strict=True):
                    value = float(d)
                    if key != want or not 0.0 < value <= high:
                        return None
                    values.append(value)
                return values, None, ref
        except (TypeError, ValueError):
            return None
        return None

    def _warm_solve(self, ranges: Mapping[Pair, float], sigma: SigmaSpec | None) -> Solution | None:
        """``solve``'s Solution and state of a warm frame with the last frame's pairs in the same
        order, every range accepted, on a small layout's unrolled kernels (``joint.warm_fit``):
        the same numbers, with the flags from Python floats (``smallframe``) and the arrays made
        once, at the end; None, with nothing changed, where the frame takes the general path."""
        keys = self._warm_keys
        prev = self.previous
        if keys is None or len(ranges) != len(keys) or type(prev) is not np.ndarray or prev.dtype is not _FLOAT \
                or prev.shape != (self.n_nodes, 2):
            return None
        got = self._warm_inputs(ranges, keys, self.sigma if sigma is None else sigma)
        if got is None:
            return None
        ranged, sigmas, ref = got
        layout, _, edges = _problem_for(keys, self.gauge)
        plans = self._warm_plan
        if plans is None or plans[0].layout is not layout:
            made = None if layout is None or layout.n_nodes > SMALL_NODES else warm_plan(layout)
            if made is None:
                self._warm_never = keys
                return None
            fp = plan(layout, self.gauge.positive_y)
            plans = self._warm_plan = (made, fp, quiet_tests(fp, False), quiet_tests(fp, True))
        wp, fp = plans[0], plans[1]
        order = self._warm_order
        if order[0] is not keys or order[1] is not edges:
            if sorted(keys) != list(edges):
                return None
            where = {key: i for i, key in enumerate(keys)}
            perm = [where[e] for e in edges]
            order = self._warm_order = (keys, edges, None if perm == list(range(len(perm))) else perm)
        perm = order[2]
        flat = prev.reshape(-1).tolist()
        if not math.isfinite(sum(flat)):
            return None
        if perm is None:  # the pairs came sorted
            measured = ranged
            scale = None if sigmas is None else tuple([ref / s for s in sigmas])
        else:
            measured = [ranged[i] for i in perm]
            scale = None if sigmas is None else tuple([ref / sigmas[i] for i in perm])
        confirmed = self.confirmed.tolist()
        if confirmed != self._tracked[0]:
            self._tracked = (confirmed, [c and u for c, u in zip(confirmed, self._undefining_list, strict=True)])
        tracked = self._tracked[1]
        got = warm_fit(wp, wp.pack(flat), measured, scale, ref, tracked)
        if got is None:
            return None
        values, rows, inverse, verdict, parts = got
        k = wp.k
        kk = k + k * k
        e = len(edges)
        scaled = values[kk:kk + e]
        lengths = values[kk + 3 * e:kk + 4 * e]
        c = inverse[1]
        cov = [[[c[i], c[i + 1]], [c[i + 2], c[i + 3]]] for i in range(0, len(c), 4)]
        n2 = 2 * self.n_nodes
        # positions, covariances and residuals: disjoint views of one array
        whole = np.array([*[v for row in rows for v in row], *c,
                          *(scaled if scale is None else [r / s for r, s in zip(scaled, scale, strict=True)])])
        positions = whole[:n2].reshape(-1, 2)
        covariances = whole[n2:3 * n2].reshape(-1, 2, 2)
        residuals = whole[3 * n2:]

        limit: list = []  # the BLAS limit, from the first array test on (the rest is floats and tiny arrays)

        def arrays() -> _Arrays:
            if not limit:
                limit.append(single_thread())
                limit[0].__enter__()
            s = None if scale is None else np.array(scale)
            return _Arrays(positions, np.array(lengths), np.array(measured), None if s is None else s**2,
                           covariances, positions, s)

        def prior() -> list[complex | None]:
            return [complex(flat[2 * k], flat[2 * k + 1]) if t else None for k, t in enumerate(tracked)]

        try:
            flags = _bits(layout, fp, rows, lengths, measured, None if scale is None else [v * v for v in scale], ref,
                          prior, cov, arrays, plans[2 if scale is None else 3])  # type: ignore[arg-type]
            for node, on in enumerate(parts):
                if on and not tracked[node]:
                    flags[node] |= _MIRROR
            if self._any_ambiguous:
                for node, on in enumerate(self._ambiguous.tolist()):
                    if on:
                        flags[node] |= _MIRROR
            out, final = finish_flags_list(layout, fp, flags, rows, cov, ref, arrays)  # type: ignore[arg-type]
        finally:
            if limit:
                limit[0].__exit__(None, None, None)
        sol = object.__new__(Solution)
        sol.__dict__.update(positions=positions, covariances=covariances, flags=out,
                            residual_rms=math.sqrt(float(residuals.dot(residuals)) / e) if e else float("nan"),
                            edges=edges, residuals=residuals, success=True, status=_CONVERGED, nfev=1, mode="joint",
                            refused=(), excluded=(), integrity=verdict)
        self.previous = positions.copy()
        if final is None or [not f & _AMBIGUOUS for f in final] != confirmed:
            self.confirmed = (out & _AMBIGUOUS) == 0  # else the same as before
        return sol
