"""Tracking moving nodes: one extended Kalman filter over every node's 2-D position and
velocity, fed each range at its own time.

State, in the relative frame of the frame solver (metres, m/s): the gauge-reduced position
coordinates of ``solve`` (node ``origin`` is not in the state, node ``x_axis`` has its x
only, every other node x and y), followed by one velocity per position coordinate. The
gauge therefore holds by construction at every instant: the origin sits at (0, 0) with zero
velocity, the x-axis node stays on +x, and ``positive_y`` keeps the sign it was initialised
with (a crossing is an integrity failure that re-initialises the filter).

Motion model per node: static nodes (``static``) have no velocity; the others are at one of
three levels. Hovering: the velocity is held at zero (no velocity state, no process noise), so
a still node averages every range it gets. Steady: constant velocity driven by white
acceleration of spectral density ``hover_psd_m2s3`` (m^2/s^3), for straight flight.
Manoeuvring: the same with ``accel_psd_m2s3``. A node leaves hover or steady flight when a
score test on its own innovations passes ``detect_chi2`` (the information-weighted sum of its
edges' innovations over ``detect_tau_s``, Huber-clipped at ``score_clip`` sigma, gated ones at
``gated_clip`` sigma; chi-square with two degrees of freedom under the steady model). A
formation starts and stops together, so then every moving node changes to the manoeuvre
level, and the ranges of the last ``lookback_s`` are fused again from a snapshot at that level
(the lag built up while the test gathered evidence does not stay in the state). A node
returns to the steady level once its velocity has stayed within max(``steady_sigmas`` sigma,
``steady_speed_ms``) of one value for ``hover_hold_s``, and to hover once that velocity is
indistinguishable from zero.

Measurements: each range r (tag, anchor, metres, calibrated by ``correct``) at
``r.t - latency`` (receive time less the tag's configured latency), sigma ``sigma_m`` (one
range's standard deviation: both directions of a compound pair are fused on their own). A
range is the slant distance sqrt(dx^2 + dy^2 + dz^2), dz the pair's height difference from
the heights the caller gives (``set_heights``: the bridge's ``node_heights()``, as the frame
solver uses), the heights' variance times (dz / r)^2 added to the range's; a range shorter
than |dz| is refused and counted (``stats.inconsistent``); all heights zero, the plane.
The filter never runs backwards: a range older than the state (another tag's latency) is
fused through the constant-velocity retrodiction p(t) = p - (t_state - t) v. Ranges are
fused as the sequence of scalar updates they equal, each gated by its chi-square
(``gate_chi2``, one dof; rejected ranges, NLOS and outliers, are counted) and beyond
``huber_k`` sigma down-weighted (a Huber update, so an NLOS range inside the gate moves the
state little), but computed for a notification (on networks of more than ``BATCH_TAGS``
tags, for ``batch_s`` of them, about one 20 Hz publication interval) at once in the space
of its m ranges (H has at most 8 nonzeros a row); the
ranges up to the first one beyond huber_k sigma are exact as they stand, that one's variance
is chosen (or its row cut) and S factorised again; then the state takes one update and the
covariance one rank-m BLAS update (``_update``, ``_decide``). H stays sparse: H P and
H P H^T are sparse-dense products (4 or 8 rows of P a range), W = L^-1 H P one triangular
solve. A batching filter holds its state as of a reference time, the positions moved back
along the velocities, so that a prediction only adds the process noise, moved back the same
way (a 2 x 2 block per coordinate, no pass over P: ``_predict``, ``_materialize``). The cost
per update is then mostly fixed (tens of numpy and LAPACK calls, and the rank-m update of P),
so large networks fuse few large batches: the publisher's ``estimate`` calls close them, and a
frame's check does not.

Starting and falling back: the filter starts from ``init_frames`` good frame solutions
(``observe_frame``, every node flags 0) within ``init_span_s``: a straight-line fit per
coordinate gives position and velocity, and a node whose velocity is indistinguishable from
zero starts hovering. It starts over (``resets``, ``stats.reset_reasons``) when
(1) it diverges: the mean NIS of the accepted ranges over ``window_s`` exceeds
``divergence_nis``, or more than ``max_reject_fraction`` of the ranges are gated;
(2) it disagrees with the frame solve: a node good in ``confirm_frames`` consecutive frames
lies outside the chi-square bound of both covariances (plus the motion inside a frame);
(3) no range arrived for ``gap_s``; (4) ``positive_y`` crossed the x axis.
Until ``settle_s`` after a start ``converged`` is False and callers fall back to frames.

Why an EKF and not a sliding-window least squares: the problem is mildly nonlinear (range
noise over range, 0.03/3 = 1 %, so the linearisation error is below 0.1 mm), where the EKF
with a time-ordered stream is as accurate as a window re-solve and keeps each update at
O(n^2) for n states. A window of W frames re-solves a problem W times as large on every
frame (a 10-frame window at 32 nodes: a 1220-parameter least squares per frame, against the
frame solve's 61), and needs the same motion model to bridge the ranges' different times.
Measured in ``benchmarks/bench_tracking.py`` (four compound nodes, 3 cm noise): 1.01 cm one
second after start against a bound of 0.96 cm, 0.41 cm after ten seconds against 0.30 cm, so
a window could gain little. Its cost there (all the tracker's work, frames and 20 Hz
estimates included) is printed beside the frame solve's.

``estimate(t)`` predicts to any time without changing the filter.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.blas import dgemm, dtrsm, dtrsv
from scipy.linalg.lapack import dpotrf

from uwb2mav.errors import LocalizationError
from uwb2mav.network import Network
from uwb2mav.ranges import Range
from uwb2mav.solver.flags import NodeFlag
from uwb2mav.solver.localization import Solution
from uwb2mav.solver.problem import check_gauge
from uwb2mav.solver.threads import single_thread


def _csr_matvecs_dense(n_row: int, n_col: int, n_vecs: int, ptr: np.ndarray, cols: np.ndarray, vals: np.ndarray,
                       x: np.ndarray, y: np.ndarray) -> None:
    """y += A x, A (n_row, n_col) in CSR (``ptr``, ``cols``, ``vals``; repeated columns add up),
    x (n_col, n_vecs) and y (n_row, n_vecs) flat C-ordered: scipy's kernel, done densely."""
    a = np.zeros((n_row, n_col))
    np.add.at(a, (np.repeat(np.arange(n_row), np.diff(ptr)), cols), vals)
    y.reshape(n_row, n_vecs)[:] += a @ x.reshape(n_col, n_vecs)


try:  # scipy's own kernel of csr_matrix @ dense (scipy.sparse._sparsetools, in every scipy release)
    from scipy.sparse._sparsetools import csr_matvecs as _csr_matvecs
except ImportError:  # pragma: no cover
    _csr_matvecs = _csr_matvecs_dense

__all__ = ["TrackerConfig", "TrackEstimate", "Tracker", "TrackerStats"]

HOVER, MOVING = 0, 1
_UNSEEN = object()
BATCH_TAGS = 8
"""Networks with more tags than this fuse their ranges in batches (``TrackerConfig.batch_s``)."""
BATCH_S = 0.06
"""Their default batch span, seconds: a little over a 20 Hz publication interval, so that
the publisher's ``estimate`` calls close the batches and no batch of a few ranges follows a
full one (each update has a fixed cost besides its cost per range)."""
REFILTER_STEP_S = 0.05
MATERIALIZE_S = 0.5
"""A filter that batches its ranges brings its state to its time (``Tracker._materialize``)
once it is held this far behind; one that does not, at every update (its state is small)."""
"""A refilter (``Tracker._refilter``) fuses the history in batches of at most this span."""


@dataclass(frozen=True)
class TrackerConfig:
    """Tuning of the tracker; SI units (metres, seconds)."""

    sigma_m: float = 0.03
    """One range's standard deviation."""
    accel_psd_m2s3: float = 0.6
    """White-acceleration spectral density while a node manoeuvres."""
    hover_psd_m2s3: float = 1e-6
    """White-acceleration spectral density in steady (straight, constant-velocity) flight."""
    gate_chi2: float = 16.0
    """Innovation gate, chi-square with one dof (16: 4 sigma)."""
    huber_k: float = 2.5
    """Innovations beyond huber_k sigma (inside the gate) are down-weighted."""
    latency_s: float = 0.0
    """Range measurement time before its receive time, every tag."""
    tag_latency_s: Mapping[int, float] = field(default_factory=dict)
    """Per-tag override of latency_s, by tag UWB address."""
    detect_tau_s: float = 0.2
    detect_chi2: float = 16.0
    score_clip: float = 3.0
    gated_clip: float = 1.5
    hover_hold_s: float = 0.6
    steady_sigmas: float = 2.5
    steady_speed_ms: float = 0.05
    """A manoeuvring node returns to the steady level when its velocity has stayed within
    max(steady_sigmas * its sigma, steady_speed_ms) of one value for hover_hold_s."""
    hover_velocity_sigma_ms: float = 0.02
    """Velocity standard deviation at a start (nodes start hovering)."""
    manoeuvre_velocity_sigma_ms: float = 0.4
    """Velocity standard deviation added when a node starts to manoeuvre."""
    manoeuvre_position_sigma_m: float = 0.03
    """Position standard deviation added then (the lag built up before detection)."""
    lookback_s: float = 0.5
    """On a manoeuvre, the ranges of the last lookback_s are fused again at the manoeuvre level."""
    snapshot_s: float = 0.1
    batch_s: float | None = None
    """Ranges are held back and fused as one update per batch of this span (range time; each
    ``estimate`` fuses those held; a frame's check does not wait for them): the state is
    predicted to the batch's first range, the later ones are fused as p + (t - t_state) v
    with the process noise over that interval added to their variance, and the motion-level
    and integrity checks run once a batch. None: ``BATCH_S`` with more than ``BATCH_TAGS``
    tags (at 32 tags and 20 Hz publication, one batch per publication, about 64 ranges),
    else 0 (one update per notification: few tags, 25 ms apart at 4, gain nothing from
    batching)."""
    window_s: float = 2.0
    divergence_nis: float = 4.0
    max_reject_fraction: float = 0.3
    confirm_frames: int = 5
    init_frames: int = 3
    init_span_s: float = 0.45
    """A start needs init_frames good frame solutions within init_span_s."""
    consistency_chi2: float = 18.4
    gap_s: float = 0.5
    settle_s: float = 0.3
    max_position_sigma_m: float = 0.3
    """A node whose position sigma exceeds this is not good."""

    def check(self) -> None:
        for name in ("sigma_m", "accel_psd_m2s3", "hover_psd_m2s3", "gate_chi2", "detect_tau_s", "window_s",
                     "gap_s", "max_position_sigma_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise LocalizationError(f"tracker {name}: a positive number, got {value}")
        for name, value in (("latency_s", self.latency_s), *((f"tag_latency_s[0x{k:04x}]", v)
                                                              for k, v in self.tag_latency_s.items())):
            if not (math.isfinite(value) and 0 <= value < 1.0):
                raise LocalizationError(f"tracker {name}: a latency in [0, 1) s, got {value}")

    def latency(self, tag: int) -> float:
        return self.tag_latency_s.get(tag, self.latency_s)


@dataclass
class TrackerStats:
    ranges: int = 0
    """Ranges fused or gated while the filter ran."""
    accepted: int = 0
    rejected: int = 0
    """Ranges the chi-square gate refused (NLOS, outliers)."""
    skipped: int = 0
    """Ranges that arrived while the filter waited for a start, or named unknown devices or a
    node of unknown height."""
    inconsistent: int = 0
    """Ranges refused as shorter than their pair's height difference."""
    resets: int = 0
    reset_reasons: dict[str, int] = field(default_factory=dict)
    manoeuvres: int = 0
    """Hover-to-manoeuvre changes, all nodes."""


@dataclass(frozen=True)
class TrackEstimate:
    """The filter's state predicted to ``t`` (range clock, seconds); relative frame."""

    t: float
    positions: np.ndarray
    """(N, 2) metres."""
    velocities: np.ndarray
    """(N, 2) m/s."""
    covariances: np.ndarray
    """(N, 2, 2) position covariance, m^2."""
    velocity_covariances: np.ndarray
    """(N, 2, 2) m^2/s^2."""
    flags: np.ndarray
    """(N,) NodeFlag bits: NOT_CONVERGED while the filter settles or is not running,
    UNDERDETERMINED for a node without recent ranges or with a position sigma above the limit."""
    converged: bool
    range_ages: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(N,) seconds from each node's latest range fused to ``t``: how far the estimate is a
    prediction (zero for the origin, which needs none)."""

    def good(self, node: int) -> bool:
        return int(self.flags[node]) == 0

    def solution(self) -> Solution:
        """The estimate as a frame ``Solution`` (for the publisher and the positions file)."""
        return Solution(self.positions, self.covariances, self.flags, float("nan"), (), np.zeros(0),
                        self.converged, "tracker", 0, "tracker")


def _whiten(L: np.ndarray, G: np.ndarray) -> np.ndarray:
    """W = L^-1 G for lower-triangular L (m, m) and G (m, N) C-ordered: the right-sided
    triangular solve W^T = G^T L^-T on G's transpose, which BLAS reads in place."""
    return dtrsm(1.0, L, G.T, side=1, lower=1, trans_a=1).T


class Tracker:
    """The filter; feed it ranges (``push``) and frame solutions (``observe_frame``) in time order."""

    def __init__(self, network: Network, config: TrackerConfig | None = None,
                 correct: Callable[[int, int, float], float] | None = None,
                 static: Iterable[int] = ()) -> None:
        self.network = network
        self.config = config or TrackerConfig()
        self.config.check()
        g = network.gauge
        n = network.n_nodes
        check_gauge(n, g.origin, g.x_axis, g.positive_y)
        self.n_nodes = n
        self.gauge = (g.origin, g.x_axis, g.positive_y)
        self.correct = correct
        self.static = frozenset(int(k) for k in static)
        self.stats = TrackerStats()
        batch = self.config.batch_s
        self._batch_s = batch if batch is not None else (BATCH_S if len(network.tags) > BATCH_TAGS else 0.0)
        self._lag_s = MATERIALIZE_S if self._batch_s else 0.0
        # coordinate index of (node, axis): -1 for the gauge's fixed ones
        col = np.full((n, 2), -1)
        k = 0
        for node in range(n):
            if node == g.origin:
                continue
            col[node, 0] = k
            k += 1
            if node != g.x_axis:
                col[node, 1] = k
                k += 1
        self.col = col
        self.k = k
        self._pcols = [col[node][col[node] >= 0] for node in range(n)]
        self._one_coord = (col >= 0).sum(1) == 1
        self._monitored = ((col >= 0).sum(1) > 0) & ~np.isin(np.arange(n), list(self.static))
        self._can_move = self._monitored.copy()
        """Nodes that may manoeuvre: neither static nor the origin."""
        self._paxes = [np.flatnonzero(col[node] >= 0) for node in range(n)]
        self.coord_node = np.array([node for node in range(n) for a in range(2) if col[node, a] >= 0])
        self.moves = np.array([node not in self.static for node in self.coord_node])
        self._edges: dict[tuple[int, int], tuple[int, int] | None] = {}
        self.initialised = False
        self._frames: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.t = -math.inf
        self._t0 = -math.inf
        """The time the state is held as of (``_predict``)."""
        self.t_init = -math.inf
        self.t_last = -math.inf
        # state and covariance live in buffers with one more entry, a state held at zero (its
        # row and column of P zero) that the gauge's fixed coordinates index: every node then
        # has two position and two velocity indices and the updates need no per-node branches
        dummy = 2 * k
        self._pc = np.where(col >= 0, col, dummy)
        self._vc = np.where(col >= 0, col + k, dummy)
        self._xb = np.zeros(2 * k + 1)
        self._Pb = np.zeros((2 * k + 1, 2 * k + 1))
        self.x = self._xb[:dummy]
        self.P = self._Pb[:dummy, :dummy]
        self._Pflat = self._Pb.reshape(-1)
        self._qb = np.zeros(2 * k + 1)
        self._qb3 = np.zeros(2 * k + 1)
        c, nb = np.arange(k), 2 * k + 1
        self._q_index = np.concatenate((c * (nb + 1), c * nb + k + c, (k + c) * nb + c, (k + c) * (nb + 1)))
        """Flat indices in the buffer of P of the process noise: position, the two cross terms, velocity."""
        self._z = np.zeros(n)
        self._zvar = np.zeros(n)
        self._zl = [0.0] * n
        self._zs = [0.0] * n
        self._flat = True
        # per node pair (i, j) the state indices of p_i, p_j, v_i, v_j: one gather per range
        pair = np.empty((n, n, 8), dtype=np.intp)
        pair[:, :, 0:2] = self._pc[:, None, :]
        pair[:, :, 2:4] = self._pc[None, :, :]
        pair[:, :, 4:6] = self._vc[:, None, :]
        pair[:, :, 6:8] = self._vc[None, :, :]
        self._pair_flat = pair.reshape(n * n, 8)
        four = np.concatenate((self._pc, self._vc), axis=1)  # (n, 4): p_x, p_y, v_x, v_y
        self._blk_rows, self._blk_cols = four[:, :, None], four[:, None, :]
        self._uu_a, self._uu_b = np.array([0, 0, 1]), np.array([0, 1, 1])
        self._pow5 = np.array([1.0, 1.0, 2.0, 2.0, 2.0])
        """The powers of a decay factor that a score row (g_x, g_y, i_xx, i_xy, i_yy) takes."""
        self._fast_nis = min(self.config.huber_k**2, self.config.gate_chi2)
        self._grow(4 * len(network.tags))
        self._reset_monitors()

    def _grow(self, m: int) -> None:
        """Room for batches of up to ``m`` ranges: their variances and H's row pointers."""
        self._r0 = np.full(m, self.config.sigma_m**2)
        self._ptr = {nnz: np.arange(0, (m + 1) * nnz, nnz, dtype=np.intp) for nnz in (4, 8)}

    # --- bookkeeping ----------------------------------------------------------------------
    def _reset_monitors(self) -> None:
        n = self.n_nodes
        self.mode = np.full(n, HOVER)
        self.frozen = np.zeros(n, dtype=bool)
        self.score5 = np.zeros((n, 5))
        """Per node the decayed score (g_x, g_y) and its information (i_xx, i_xy, i_yy)."""
        self.t_score = self.t
        """The time every node's score is decayed to."""
        self.quiet_since = np.full(n, math.inf)
        self.v_ref = np.zeros((n, 2))
        self.node_last = np.full(n, self.t)
        self._nis_sum = self._nis_weight = self._reject_weight = self._total_weight = 0.0
        self._t_window = self.t
        self._disagree = np.zeros(n, dtype=int)
        self._touched = np.zeros(n, dtype=bool)
        """Nodes with ranges fused since the last ``_monitor``."""
        self._snapshots: list[tuple[float, np.ndarray, np.ndarray, np.ndarray, int]] = []
        self._history: list[tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        """The batches fused since the oldest snapshot: (first time, i, j, metres, times)."""
        self._snap_t = -math.inf
        self._pi: list[int] = []
        self._pj: list[int] = []
        self._pd: list[float] = []
        self._pt: list[float] = []
        """The ranges held back for the next batch: nodes i, j, metres, time."""
        self._t_first = -math.inf
        self._t_pending = -math.inf
        self._set_q(np.where(self.moves, self.config.hover_psd_m2s3, 0.0))

    @property
    def converged(self) -> bool:
        """Started, and settle_s of ranges since (those held back for the next batch count)."""
        return self.initialised and max(self.t, self._t_pending) - self.t_init >= self.config.settle_s

    @property
    def resets(self) -> int:
        return self.stats.resets

    def _edge(self, tag: int, anchor: int) -> tuple[int, int] | None:
        key = (tag, anchor)
        if key not in self._edges:
            e = self.network.edge(tag, anchor)
            if e is not None:
                t_dev, a_dev = self.network.device_by_uwb(tag), self.network.device_by_uwb(anchor)
                e = (t_dev.node, a_dev.node)  # type: ignore[union-attr]
            self._edges[key] = e
        return self._edges[key]

    def _stop(self, reason: str) -> None:
        if self.initialised:
            self.stats.reset_reasons[reason] = self.stats.reset_reasons.get(reason, 0) + 1
        self.initialised = False
        self.stats.skipped += len(self._pd)
        self._pi, self._pj, self._pd, self._pt = [], [], [], []

    # --- starting from a frame ------------------------------------------------------------
    def observe_frame(self, t: float, solution: Solution) -> None:
        """A frame solution at ``t``: starts the filter, or checks it against the frame. When the
        filter batches its ranges (``batch_s``), the check leaves those held back for their
        batch (a gross check over ``confirm_frames`` frames needs none of the last batch's
        ranges, and one more update a frame would cost as much as the batch)."""
        if not self._batch_s:
            self.flush()
        good = bool(solution.success) and bool(solution.good_mask.all())
        if self.initialised and t - max(self.t_last, self._t_pending) > self.config.gap_s:
            self._stop("gap")
        if not self.initialised:
            self._frames = [f for f in self._frames if t - f[0] <= self.config.init_span_s] if good else []
            if good:
                self._frames.append((t, solution.positions.copy(), solution.covariances.copy()))
                if len(self._frames) >= self.config.init_frames:
                    self._start()
            return
        pos, vel, cov, _ = self._predicted(t)
        good = solution.good_mask
        speed2 = (vel**2).sum(-1)
        tol = speed2 * 0.1**2 + 1e-8  # a frame mixes 100 ms of motion
        d = np.where(good[:, None], pos - solution.positions, 0.0)
        cov = cov + np.where(good[:, None, None], solution.covariances, 0.0)
        a_, b_, c_ = cov[:, 0, 0] + tol, cov[:, 0, 1], cov[:, 1, 1] + tol
        chi2 = (c_ * d[:, 0] ** 2 - 2 * b_ * d[:, 0] * d[:, 1] + a_ * d[:, 1] ** 2) / (a_ * c_ - b_ * b_)
        bad = good & (chi2 > self.config.consistency_chi2)
        self._disagree = np.where(bad, self._disagree + 1, 0)
        if (self._disagree >= self.config.confirm_frames).any():
            self._stop("frame disagrees")
            self._frames = []

    def _start(self) -> None:
        """Start from the good frames of the last init_span_s: per coordinate a straight-line fit
        (position at the last frame, velocity); a velocity indistinguishable from zero starts the
        node at the steady level with zero velocity, any other at the manoeuvre level."""
        cfg = self.config
        k = self.k
        ts = np.array([f[0] for f in self._frames])
        pos = np.array([f[1] for f in self._frames])
        covs = np.array([f[2] for f in self._frames])
        t = float(ts[-1])
        dt = ts - t
        m = len(ts)
        design = np.c_[np.ones(m), dt]
        inv = np.linalg.inv(design.T @ design)
        coef = inv @ design.T @ pos.reshape(m, -1)  # (2, N*2): position at t, velocity
        p_fit, v_fit = coef[0].reshape(-1, 2), coef[1].reshape(-1, 2)
        mean_cov = covs.mean(axis=0)
        self.x[:] = 0.0
        self.P[:] = 0.0
        self._reset_monitors()
        moving, hovering = [], []
        for node in range(self.n_nodes):
            cols = self.col[node]
            used = [a for a in range(2) if cols[a] >= 0]
            if not used:
                continue
            c = mean_cov[node][np.ix_(used, used)]
            v = v_fit[node, used]
            v_cov = c * inv[1, 1]
            try:
                stat = float(v @ np.linalg.solve(v_cov + 1e-12 * np.eye(len(used)), v))
            except np.linalg.LinAlgError:
                stat = 0.0
            if node not in self.static and stat > cfg.detect_chi2:
                moving.append(node)
                p_here, p_cov = p_fit[node, used], c * inv[0, 0]
                self.x[k + cols[used]] = v
                self.P[np.ix_(k + cols[used], k + cols[used])] = v_cov
            else:
                p_here, p_cov = pos[:, node][:, used].mean(axis=0), c / m
                if node not in self.static:
                    self.P[k + cols[used], k + cols[used]] = cfg.hover_velocity_sigma_ms**2
                    hovering.append(node)
            self.x[cols[used]] = p_here
            self.P[np.ix_(cols[used], cols[used])] = 2.0 * p_cov
        self.t = self.t_init = self.t_last = self._t0 = t
        self.node_last[:] = t
        self.t_score = t
        self._t_window = t
        self._manoeuvre(np.array(moving, dtype=np.intp), count=False)
        self._freeze(np.array(hovering, dtype=np.intp))
        self._set_q()
        self._frames = []
        self.initialised = True
        self.stats.resets += 1

    # --- the filter -----------------------------------------------------------------------
    def _predict(self, dt: float) -> None:
        """Constant-velocity prediction by ``dt`` >= 0 seconds from ``t``, in place: x = F x,
        P = F P F^T + Q, F = F(dt) = [[I, dt I], [0, I]]. The state is held as of ``_t0``
        (x~ = F(t0 - t) x, P~ = F(t0 - t) P F(t0 - t)^T: the positions moved back along the
        velocities), where the prediction is P~ += F(t0 - t') Q F(t0 - t')^T, t' = t + dt: a
        2 x 2 block per coordinate, no pass over P (``_materialize`` brings the state to t).
        Coordinates without a velocity (hovering, static) have zero velocity and zero velocity
        rows, so they do not change, and no process noise."""
        if dt <= 0 or not len(self._active):
            return
        T = self.t + dt - self._t0
        cross = dt * (0.5 * dt - T)
        coef = np.array((dt * (dt * dt / 3.0 - T * dt + T * T), cross, cross, dt))
        self._Pflat[self._q_index] += np.multiply.outer(coef, self._q).ravel()

    def _materialize(self) -> None:
        """The state held as of ``_t0`` (``_predict``) brought to ``t``: x = F(T) x~,
        P = F(T) P~ F(T)^T, T = t - t0, as a row operation on the whole matrix and a column
        operation on its position block (the rest of those columns is the transpose of rows
        already done). Needed before the state is changed other than by an update."""
        T = self.t - self._t0
        self._t0 = self.t
        if not T or not math.isfinite(T) or not self._moving:  # (no velocity state: F is the identity)
            return
        k = self.k
        xb, Pb = self._xb, self._Pb
        xb[:k] += T * xb[k: 2 * k]
        Pb[:k] += T * Pb[k: 2 * k]  # F P, then (F P) F^T: its first k columns, by symmetry
        Pb[:k, :k] += T * Pb[:k, k: 2 * k]
        Pb[k:, :k] = Pb[:k, k:].T

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """The state vector and covariance at ``t`` (copies; gauge-reduced coordinates, positions
        then velocities: ``col``)."""
        self._materialize()
        return self.x.copy(), self.P.copy()

    def set_heights(self, heights_m: Sequence[float], sigmas_m: Sequence[float]) -> None:
        """Every node's height (metres, z up, one datum) and its standard deviation, for the
        ranges fused from now on: a range is the slant distance sqrt(dx^2 + dy^2 + dz^2) with dz
        the pair's height difference, its variance raised by (dz / range)^2 (s_i^2 + s_j^2). A
        node whose height is NaN (unknown) has its ranges skipped; a range shorter than the
        pair's |dz| is refused (``stats.inconsistent``). Default: every node at 0 m, exact."""
        n = self.n_nodes
        if len(heights_m) != n or len(sigmas_m) != n:
            raise LocalizationError(f"tracker heights: one height and one sigma per node ({n}), got "
                                    f"{len(heights_m)} and {len(sigmas_m)}")
        if list(heights_m) == self._zl and list(sigmas_m) == self._zs:
            return
        self._zs = list(sigmas_m)
        z = np.asarray(heights_m, dtype=float)
        sz = np.asarray(sigmas_m, dtype=float)
        known = np.isfinite(z)
        self._zl = z.tolist()
        self._z = np.where(known, z, 0.0)
        self._zvar = np.where(known & np.isfinite(sz), sz * sz, 0.0)
        self._flat = not (self._z.any() or self._zvar.any())

    def push(self, ranges: Iterable[Range]) -> None:
        """Fuse ranges (time-ordered by receive time); one notification's share one update."""
        edges, correct, stats, zl = self._edges, self.correct, self.stats, self._zl
        isfinite, inf = math.isfinite, math.inf
        ii: list[int] = []
        jj: list[int] = []
        dd: list[float] = []
        t0 = tag0 = None
        for t, tag, anchor, d, _ in ranges:
            if t != t0 or tag != tag0:
                if dd:
                    self._fuse(t0, tag0, ii, jj, dd)  # type: ignore[arg-type]
                    ii, jj, dd = [], [], []
                t0, tag0 = t, tag
            e = edges.get((tag, anchor), _UNSEEN)
            if e is _UNSEEN:
                e = self._edge(tag, anchor)
            if e is None or not (d > 0 and d < inf):
                stats.skipped += 1
                continue
            if correct is not None:
                d = correct(tag, anchor, d)
            i, j = e  # type: ignore[misc]
            dz = zl[i] - zl[j]
            if dz:
                if not isfinite(dz):
                    stats.skipped += 1
                    continue
                if d < abs(dz):
                    stats.inconsistent += 1
                    continue
            ii.append(i)
            jj.append(j)
            dd.append(d)
        if dd:
            self._fuse(t0, tag0, ii, jj, dd)  # type: ignore[arg-type]

    def _fuse(self, t: float, tag: int, ii: list[int], jj: list[int], dd: list[float]) -> None:
        """One notification's usable ranges (received at ``t`` from ``tag``): held back for the
        next batch, which they may close first."""
        cfg = self.config
        stats = self.stats
        t_meas = t - cfg.latency(tag)
        if not self.initialised:
            stats.skipped += len(dd)
            return
        t_last = self.t_last if self.t_last > self._t_pending else self._t_pending
        if t_meas - t_last > cfg.gap_s:
            self.flush()
            self._stop("gap")
            stats.skipped += len(dd)
            return
        if not self._pd:
            self._t_first = t_meas
        elif t_meas - self._t_first > self._batch_s:
            self.flush()
            self._t_first = t_meas
        self._pi += ii
        self._pj += jj
        self._pd += dd
        self._pt += [t_meas] * len(dd)
        if t_meas > self._t_pending:
            self._t_pending = t_meas

    def flush(self) -> None:
        """Fuse the ranges held back (at most batch_s of them: ``push`` defers them to fuse
        them as one update); ``estimate`` calls it, and ``observe_frame`` when the filter does
        not batch."""
        if not self._pd:
            return
        i, j = np.array(self._pi, dtype=np.intp), np.array(self._pj, dtype=np.intp)
        dist, times = np.array(self._pd), np.array(self._pt)
        self._pi, self._pj, self._pd, self._pt = [], [], [], []
        cfg = self.config
        t_meas = self._t_first
        if t_meas - self._snap_t >= cfg.snapshot_s:
            self._snapshots.append((self.t, self._t0, self.x.copy(), self.P.copy(),
                                    np.stack([self.mode, self.frozen]), len(self._history)))
            self._snap_t = t_meas
            while len(self._snapshots) > 2 and self._snapshots[1][0] < t_meas - cfg.lookback_s:
                drop = self._snapshots[1][5]
                del self._snapshots[0]
                del self._history[:drop]
                self._snapshots = [(*a[:5], a[5] - drop) for a in self._snapshots]
        self._history.append((t_meas, i, j, dist, times))
        t_last = float(times.max())
        with single_thread():  # small matrices: BLAS threads only wait for each other
            self._apply(t_meas, i, j, dist, times, t_last=t_last)
            if self._monitor(t_last):
                self._refilter()

    def _apply(self, t_meas: float, i: np.ndarray, j: np.ndarray, dist: np.ndarray, times: np.ndarray,
               replay: bool = False, t_last: float | None = None) -> None:
        """Fuse the ranges between nodes i and j, ``dist`` metres, measured at ``times``
        (seconds, the first ``t_meas``, the latest ``t_last``), the state predicted first to the
        middle of their span (a batch's ranges on either side of the state's time: half the
        span to bridge through the velocity, at most)."""
        if t_last is None:
            t_last = float(times.max())
        t_mid = 0.5 * (t_meas + t_last)
        if t_mid > self.t:
            self._predict(t_mid - self.t)
            self.t = t_mid
            if self.t - self._t0 > self._lag_s:
                self._materialize()
        self.t_last = max(self.t_last, t_last)
        self._update(i, j, dist, times, replay, t_last)

    def _refilter(self) -> None:
        """A manoeuvre began inside the last lookback_s: fuse that stretch again from the
        snapshot before it, at the manoeuvre level, so that the lag the steady level built up
        while the test gathered evidence does not stay in the state."""
        if not self._snapshots:
            return
        t0, t_ref, x0, P0, mode0, start = self._snapshots[0]
        mode_now = self.mode.copy()
        self.x[:], self.P[:], self.t, self._t0 = x0, P0, t0, t_ref
        self.mode, self.frozen = mode0[0].copy(), mode0[1].astype(bool)
        self._manoeuvre(np.flatnonzero((mode_now == MOVING) & (self.mode != MOVING)), count=False)
        self._set_q()
        # the stretch is fused again in batches of min(2.5 batch_s, REFILTER_STEP_S) (one update
        # each, every range at its own time through the velocity), batches merged, never split
        hist = self._history[start:]
        step = min(2.5 * self._batch_s, REFILTER_STEP_S)
        a = 0
        while a < len(hist):
            t0 = hist[a][0]
            b = a + 1
            while b < len(hist) and hist[b][0] - t0 <= step:
                b += 1
            if b == a + 1:
                _, i, j, dist, times = hist[a]
            else:
                i, j, dist, times = (np.concatenate([h[c] for h in hist[a:b]]) for c in (1, 2, 3, 4))
            self._apply(t0, i, j, dist, times, replay=True)
            a = b
        self._snapshots = []
        self._history = []
        self._snap_t = -math.inf

    def _update(self, i: np.ndarray, j: np.ndarray, dist: np.ndarray, times: np.ndarray,
                replay: bool = False, t_last: float | None = None) -> None:
        """Ranges between nodes i and j, ``dist`` metres, measured at ``times`` (seconds, in
        time order, the latest ``t_last``) fused as the sequence of scalar updates they equal, each gated on its
        innovation given the ranges before it and beyond huber_k sigma down-weighted (its
        variance inflated so that it pulls as one at huber_k sigma would: an NLOS range inside
        the gate moves the state little), but carried out in the space of the m ranges. With
        L L^T = S = H P H^T + R, the whitened innovations e = L^-1 nu are those sequential
        ones (row a of L^-1 depends on the ranges up to a only), and the sequence equals one
        update with the variances it chose: so the first range beyond huber_k sigma is
        decided (its R inflated, or its row cut when gated), S factorised again
        (``_decide``), and so on; then one update, x += e^T W and P -= W^T W (W = L^-1 H P,
        one BLAS call: P stays symmetric)."""
        cfg = self.config
        m = len(dist)
        u, G, S, nu = self._gains(i, j, dist, times)
        L, info = dpotrf(S, lower=1, clean=0)  # L^-1 products read its lower triangle only
        rejected, scores, nis_acc = 0, None, np.zeros(0)
        W = None
        if info == 0:
            e = dtrsv(L, nu, lower=1)
            sd = L.diagonal().copy()
            nis_acc = e * e
            if float(nis_acc.max()) <= self._fast_nis:  # every range within huber_k sigma (the common case)
                W = _whiten(L, G)
                kept = slice(None)
            else:
                kept, e, sd, W, nis_acc, rejected, scores, decided = self._decide(S, nu, G, L, e, sd, u, replay)
        if W is not None:
            if W.shape[1] == len(self._xb):
                self._xb += e @ W
                dgemm(-1.0, W, W, 1.0, self._Pb.T, trans_a=1, overwrite_c=1)  # Pb -= W^T W in place
            else:  # no velocity state anywhere: the position block only (``_gains``)
                k = W.shape[1]
                self._xb[:k] += e @ W
                self._Pb[:k, :k] -= W.T @ W
        if not replay:  # (a replay's ranges were fused before: node_last holds their times)
            np.maximum.at(self.node_last, i, times)
            np.maximum.at(self.node_last, j, times)
            t_meas = float(times.max()) if t_last is None else t_last
            # each range's terms decayed from its own time to t_meas
            age = np.exp((times - t_meas) / cfg.detect_tau_s) if times[0] != t_meas else None
            if W is not None:
                # score terms: the clipped innovation over its variance along u, and the information
                inv_s = 1.0 / sd
                uk = u[kept]
                terms = np.empty((len(e), 5))
                clip = cfg.score_clip
                if scores is None:  # every range kept and none decided: the decay with the weights
                    if age is not None:
                        inv_s *= age
                    age = None
                np.multiply((np.maximum(np.minimum(e, clip), -clip) * inv_s)[:, None], uk, out=terms[:, :2])
                np.multiply(uk[:, self._uu_a] * uk[:, self._uu_b], (inv_s * inv_s)[:, None], out=terms[:, 2:])
                if scores is None:
                    scores = terms
                else:  # the decided ranges keep the terms of their innovation before the decision
                    scores[kept] = np.where(decided[kept][:, None], scores[kept], terms)
            if scores is None:
                scores = np.zeros((m, 5))
            if age is not None:
                scores *= age[:, None] ** self._pow5
            # every node's score decayed to t_meas (decays compose: a node's score is only read
            # right after its own ranges, so decaying the others early changes nothing)
            decay = math.exp((self.t_score - t_meas) / cfg.detect_tau_s)
            self.t_score = t_meas
            self.score5 *= decay**self._pow5
            np.add.at(self.score5, i, scores)
            scores[:, :2] *= -1.0
            np.add.at(self.score5, j, scores)
            self._touched[i] = True
            self._touched[j] = True
            stats = self.stats
            stats.ranges += m
            stats.accepted += m - rejected
            stats.rejected += rejected
            # the integrity window: decayed sums of the accepted ranges' NIS and of the gated
            decay = math.exp(-(t_meas - self._t_window) / cfg.window_s)
            self._t_window = t_meas
            self._nis_sum = self._nis_sum * decay + float(nis_acc.sum())
            self._nis_weight = self._nis_weight * decay + len(nis_acc)
            self._reject_weight = self._reject_weight * decay + rejected
            self._total_weight = self._total_weight * decay + m

    def _decide(self, S: np.ndarray, nu: np.ndarray, G: np.ndarray, L: np.ndarray, e: np.ndarray,
                sd: np.ndarray, u: np.ndarray, replay: bool) -> tuple:
        """Some range is beyond huber_k sigma. In range order, the first one not yet decided is
        Huber-weighted (its variance S_aa raised by s (|e_a| / huber_k - 1), s its conditional
        variance, the sequential update's inflation) or, beyond the gate, cut out (its row and
        column of S made those of a unit-variance range independent of the others, its
        innovation and H P row zero: it then moves nothing); S is then factorised again, which
        leaves the ranges before it as they were (e by a triangular solve; L inverted once, at
        the end, for W). Returns the rows kept, their final e, sd and
        W, the accepted ranges' NIS, the count rejected, the decided ranges' score terms
        (m, 5) (those of their innovation before the decision; zero rows for the others) and
        which ranges were decided (m,)."""
        cfg = self.config
        m = len(nu)
        huber2 = cfg.huber_k**2
        decided = np.zeros(m, dtype=bool)
        gated = np.zeros(m, dtype=bool)
        nis_dec: list[float] = []
        scores = np.zeros((m, 5))
        S = S.copy()
        nu = nu.copy()
        n_ok = m  # ranges fused: all, or those before a factorisation that failed
        while True:
            bad = np.flatnonzero((e * e > huber2) & ~decided)
            if not len(bad):
                break
            a = int(bad[0])
            nis, s_a = float(e[a] ** 2), float(sd[a])
            ok = nis <= cfg.gate_chi2
            if not replay:
                clip = cfg.score_clip if ok else cfg.gated_clip
                w = min(max(float(e[a]), -clip), clip) / s_a
                ux, uy = u[a].tolist()
                s2 = s_a * s_a
                scores[a] = (w * ux, w * uy, ux * ux / s2, ux * uy / s2, uy * uy / s2)
            decided[a] = True
            if ok:
                S[a, a] += s_a * s_a * (math.sqrt(nis) / cfg.huber_k - 1.0)
                nis_dec.append(nis)
            else:
                gated[a] = True
                S[a, :] = 0.0
                S[:, a] = 0.0
                S[a, a] = 1.0
                nu[a] = 0.0
            Lr, info = dpotrf(S, lower=1, clean=0)
            if info != 0:  # the ranges before this one only, as they were
                n_ok = a
                if ok:
                    nis_dec.pop()
                decided[a] = False
                break
            L = Lr
            e, sd = dtrsv(L, nu, lower=1), L.diagonal().copy()
        kept = np.flatnonzero(~gated[:n_ok])
        W = _whiten(L, G)
        if len(kept) < m:  # a cut range's column of L is zero but for its own row: its W row is its own
            W, e, sd = W[kept], e[kept], sd[kept]
        plain = ~decided[kept]
        nis_acc = np.concatenate(((e * e)[plain], nis_dec))
        return kept, e, sd, W, nis_acc, int(gated.sum()), scores, decided

    def _gains(self, i: np.ndarray, j: np.ndarray, dist: np.ndarray, times: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For ranges between nodes i and j (m,), ``dist`` metres at ``times``: the measurement
        gradients u (m, 2) of range over the first node's position, H P (m, N), the
        innovations' covariance S = H P H^T + R (m, m) and the innovations nu (m,). A range at
        time t sees p + (t - t_state) v, and the process noise over |t - t_state| adds to its
        variance; a height difference dz makes it a slant range, with (dz / r)^2 of the
        heights' variance added. Each row of H has 4 nonzeros (both positions), 8 when the
        ranges are not at the state's time and some node moves (both velocities too). With no
        velocity state anywhere (every node hovering or static: their velocity rows of P are
        zero), H P has nonzero columns for the positions only, and G holds those (m, k)."""
        m = len(dist)
        xb, Pb = self._xb, self._Pb
        back = times - self._t0  # the state is held as of t0 (``_predict``)
        moving = self._moving and (back[0] != 0.0 or bool(back.any()))
        idx = self._pair_flat.take(i * self.n_nodes + j, axis=0)  # (m, 8): p_i, p_j, v_i, v_j
        xs = xb[idx]
        dx = xs[:, :2] - xs[:, 2:4]
        if moving:
            dx += back[:, None] * (xs[:, 4:6] - xs[:, 6:])
        else:
            idx = idx[:, :4]
        if m > len(self._r0):
            self._grow(2 * m)
        R = self._r0[:m]
        if self._flat:
            r = np.hypot(dx[:, 0], dx[:, 1])
        else:
            dz = self._z[i] - self._z[j]
            r = np.sqrt((dx * dx).sum(1) + dz * dz)  # slant range predicted, metres
            R = R + (dz / r) ** 2 * (self._zvar[i] + self._zvar[j])
        hv = np.empty((m, 8 if moving else 4))
        u = np.divide(dx, r[:, None], out=hv[:, :2])
        np.negative(u, out=hv[:, 2:4])
        if moving:
            np.multiply(hv[:, :4], back[:, None], out=hv[:, 4:])
            h4 = hv[:, :4]
            ab3 = np.abs(times - self.t) ** 3  # the process noise from the state's time: q |dt|^3 / 3
            R = R + ab3 * np.einsum("ij,ij,ij->i", self._qb3[idx[:, :4]], h4, h4)
        # H sparse (m, N), 4 or 8 nonzeros a row (a row's entries at the gauge's fixed
        # coordinates all index the dummy, whose row of P is zero): H P and H (H P)^T as
        # sparse-dense products, 4 or 8 rows of P (of (H P)^T) a range
        nb = len(xb)
        nnz = idx.shape[1]
        ptr = self._ptr[nnz][: m + 1]
        cols, vals = idx.ravel(), hv.ravel()
        G = np.zeros((m, nb))
        _csr_matvecs(m, nb, nb, ptr, cols, vals, Pb.ravel(), G.ravel())  # (m, N) = H P
        S = np.zeros((m, m))
        _csr_matvecs(m, nb, m, ptr, cols, vals, np.ascontiguousarray(G.T).ravel(), S.ravel())  # H P H^T
        if not self._moving:  # every velocity held at zero (rows and columns of P zero): the positions' block
            G = G[:, : self.k]  # (m, k): H P's only nonzero columns
        S.reshape(-1)[:: m + 1] += R
        return u, G, S, dist - r

    def _monitor(self, t: float) -> bool:
        """Integrity and motion-level checks after an update; True when a manoeuvre began."""
        cfg = self.config
        if self._nis_weight > 20 and self._nis_sum / self._nis_weight > cfg.divergence_nis:
            self._stop("divergence")
            return False
        if self._total_weight > 20 and self._reject_weight / self._total_weight > cfg.max_reject_fraction:
            self._stop("gated")
            return False
        _, _, positive_y = self.gauge
        cy = self.col[positive_y, 1]
        if self.x[cy] + (self.t - self._t0) * self.x[self.k + cy] < 0:
            self._stop("mirror")
            return False
        touched = self._touched & self._monitored
        self._touched[:] = False
        if not touched.any():
            return False
        changed = started = False
        steady = self.mode == HOVER
        hov = touched & steady
        mov = touched & ~steady
        xb, Pb = self._xb, self._Pb
        if hov.any():
            # every node's score statistic (those not hovering are not read): the x-axis node has
            # its x only, the projection of its score
            gx, gy, ixx, ixy, iyy = self.score5.T
            det = ixx * iyy - ixy * ixy
            n = self.n_nodes
            two = np.divide(iyy * gx * gx - 2 * ixy * gx * gy + ixx * gy * gy, det, out=np.zeros(n),
                            where=det > 1e-12 * np.maximum(ixx * iyy, 1e-300))
            one = np.divide(gx * gx, ixx, out=np.zeros(n), where=ixx > 0)
            stat = np.where(self._one_coord, one, two)
            if (hov & (stat > cfg.detect_chi2)).any():
                # a formation starts and stops together: every moving node changes level
                self._manoeuvre(np.flatnonzero(steady & self._can_move))
                changed = started = True
                mov[:] = False
            else:
                cand = np.flatnonzero(hov & ~self.frozen)
                if len(cand):
                    vi = self._vc[cand]
                    v = xb[vi]
                    slow = np.abs(v).max(1) < cfg.steady_speed_ms  # (a faster one stays steady)
                    if slow.any():
                        cand, vi, v = cand[slow], vi[slow], v[slow]
                        B = Pb[vi[:, :, None], vi[:, None, :]]
                        B[:, 1, 1] += self._one_coord[cand]  # the dummy's zero variance: v_y = 0 over 1
                        a_, b_, d_ = B[:, 0, 0], B[:, 0, 1], B[:, 1, 1]
                        det = a_ * d_ - b_ * b_
                        maha = np.divide(d_ * v[:, 0] ** 2 - 2 * b_ * v[:, 0] * v[:, 1] + a_ * v[:, 1] ** 2, det,
                                         out=np.full(len(cand), np.inf), where=det > 0)
                        still = cand[maha < 2.0]
                        if len(still):
                            self._freeze(still)
                            changed = True
        if mov.any():
            # back to the steady level once the velocity has held still (any velocity) for hover_hold_s
            mov = np.flatnonzero(mov)
            vi = self._vc[mov]
            v = xb[vi]
            spread = np.maximum(cfg.steady_sigmas * np.sqrt(Pb[vi, vi].sum(1)), cfg.steady_speed_ms)
            quiet = self.quiet_since[mov]
            moved = ~np.isfinite(quiet) | (np.abs(v - self.v_ref[mov]).max(1) > spread)
            if moved.any():
                self.quiet_since[mov[moved]] = t
                self.v_ref[mov[moved]] = v[moved]
                quiet = self.quiet_since[mov]
            level = mov[~moved & (t - quiet >= cfg.hover_hold_s)]
            if len(level):
                self.mode[level] = HOVER
                self.score5[level] = 0.0
                changed = True
        if changed:
            self._set_q()
        return started

    def _mahalanobis(self, v: np.ndarray, idx: np.ndarray) -> float:
        """v^T P[idx, idx]^-1 v for one or two coordinates, in closed form (no LAPACK)."""
        P = self.P
        if len(idx) == 1:
            var = float(P[idx[0], idx[0]])
            return float(v[0] ** 2 / var) if var > 0 else math.inf
        a, b, d = float(P[idx[0], idx[0]]), float(P[idx[0], idx[1]]), float(P[idx[1], idx[1]])
        det = a * d - b * b
        if det <= 0:
            return math.inf
        return (d * v[0] ** 2 - 2 * b * v[0] * v[1] + a * v[1] ** 2) / det

    def _set_q(self, q: np.ndarray | None = None) -> None:
        """Process noise per position coordinate (m^2/s^3, zero: no velocity state) from the
        nodes' motion levels, or ``q``."""
        if q is None:
            cfg = self.config
            psd = np.where(self.mode == MOVING, cfg.accel_psd_m2s3, cfg.hover_psd_m2s3)
            psd[self.frozen] = 0.0
            q = np.where(self.moves, psd[self.coord_node], 0.0)
        self._q = q
        self._qb[: self.k] = q
        self._qb3[: self.k] = q / 3.0
        self._active = np.flatnonzero(q > 0)
        self._moving = bool(len(self._active))

    def _freeze(self, nodes: int | np.ndarray) -> None:
        """A steady node (or nodes) whose velocity is indistinguishable from zero hovers: its
        velocity is held at zero (no velocity state, no process noise) until a manoeuvre starts,
        so that it averages its ranges as a still node would."""
        self._materialize()
        cols = self.col[nodes].ravel()
        vel = self.k + cols[cols >= 0]
        self.frozen[nodes] = True
        self.x[vel] = 0.0
        self.P[vel, :] = 0.0
        self.P[:, vel] = 0.0

    def _manoeuvre(self, nodes: int | np.ndarray, count: bool = True) -> None:
        """Node or nodes start to manoeuvre (the manoeuvre level, their uncertainty raised)."""
        nodes = np.atleast_1d(nodes)
        if not len(nodes):
            return
        self._materialize()
        cfg = self.config
        cols = self.col[nodes].ravel()
        cols = cols[cols >= 0]
        self.mode[nodes] = MOVING
        self.frozen[nodes] = False
        self.stats.manoeuvres += len(nodes) if count else 0
        self.quiet_since[nodes] = math.inf
        self.P[self.k + cols, self.k + cols] += cfg.manoeuvre_velocity_sigma_ms**2
        self.P[cols, cols] += cfg.manoeuvre_position_sigma_m**2

    # --- output ---------------------------------------------------------------------------
    def estimate(self, t: float | None = None) -> TrackEstimate:
        """Positions, velocities and covariances predicted to ``t`` (default: the filter's time);
        the filter itself is left as it is (the ranges held back for a batch are fused first)."""
        self.flush()
        return self._estimate(t)

    def _predicted(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every node's position, velocity (N, 2) and their covariances (N, 2, 2) predicted to
        ``t`` (no earlier than the filter's time): each node's blocks of the constant-velocity
        prediction F P F^T + Q, nothing else, from one gather of every node's 4 x 4 block."""
        dt = t - self.t if math.isfinite(self.t) and t > self.t else 0.0
        dF = dt + self.t - self._t0 if math.isfinite(self._t0) else 0.0  # the state is held as of t0
        xb = self._xb
        blk = self._Pb[self._blk_rows, self._blk_cols]
        vel = xb[self._vc]
        pos = xb[self._pc]
        if dF:
            pos += dF * vel
            vcov = blk[:, 2:, 2:].copy()
            B = blk[:, :2, 2:]
            cov = B + B.transpose(0, 2, 1)
            cov *= dF
            cov += blk[:, :2, :2]
            cov += (dF * dF) * vcov
            if dt:
                q = self._qb[self._pc]
                cov.reshape(-1, 4)[:, ::3] += q * (dt**3 / 3)
                vcov.reshape(-1, 4)[:, ::3] += q * dt
        else:
            cov, vcov = blk[:, :2, :2], blk[:, 2:, 2:]
        return pos, vel, cov, vcov

    def _estimate(self, t: float | None) -> TrackEstimate:
        t = self.t if t is None else t
        pos, vel, cov, vcov = self._predicted(t)
        converged = self.converged
        ages = t - self.node_last
        bad = ages > self.config.gap_s  # no recent range (the origin needs none)
        bad[self.gauge[0]] = False
        bad |= cov[:, 0, 0] + cov[:, 1, 1] > self.config.max_position_sigma_m**2
        flags = np.where(bad, int(NodeFlag.UNDERDETERMINED), 0)
        if not converged:
            flags |= int(NodeFlag.NOT_CONVERGED)
        if not self.initialised:
            pos[:] = np.nan
            vel[:] = np.nan
        np.maximum(ages, 0.0, out=ages)
        ages[self.gauge[0]] = 0.0
        return TrackEstimate(t, pos, vel, cov, vcov, flags, converged, ages)
