"""True motion for simulations: formations flown on the formations package's ruckig plans,
and a harness that runs the frame solver and the tracker side by side on the same ranges.

``FormationMotion`` chains ``formations.trajectory.plan`` moves (jerk-limited, synchronised,
as the mission runner flies them) with holds between them; it is a ``PositionsFn`` for
``SimulatedNetwork``. ``fly`` simulates the DWM1001 network against it in simulated time
(no sleeping), decodes the notifications with the project's decoder, and feeds the same
ranges to the bridge's frame path (FrameAssembler, Localizer) and to a Tracker, scoring
each against the truth in the relative frame: frames at their frame time (the bridge
publishes a frame when it closes), the tracker at every publication tick, predicted to it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from formations.trajectory import Limits, Plan, plan
from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.network import Network
from uwb2mav.ranges import Notification
from uwb2mav.solver.assembler import Frame, FrameAssembler
from uwb2mav.solver.geometry import to_gauge
from uwb2mav.solver.heights import horizontal_ranges
from uwb2mav.solver.localization import Localizer, Solution
from uwb2mav.solver.tracking import Tracker, TrackerConfig

from .dwm_network import ErrorModel, PositionsFn, SimulatedNetwork


@dataclass
class FormationMotion:
    """Nodes flying from ``start`` (N, 2) through ``legs`` [(goal (N, 2), hold_s), ...]; the
    first ``lead_s`` seconds they hold at the start. Metres, seconds, relative frame."""

    start: np.ndarray
    legs: list[tuple[np.ndarray, float]]
    limits: Limits = field(default_factory=Limits)
    lead_s: float = 1.0
    altitude_m: float = 2.0

    def __post_init__(self) -> None:
        self.start = np.asarray(self.start, dtype=float)
        self.segments: list[tuple[float, Plan | None, np.ndarray]] = [(0.0, None, self.start)]
        t, here = self.lead_s, self.start
        self.phases: list[tuple[str, float, float]] = [("hold", 0.0, t)]
        z = np.full((len(here), 1), self.altitude_m)
        for k, (goal, hold) in enumerate(self.legs):
            goal = np.asarray(goal, dtype=float)
            p = plan(np.c_[here, z], np.c_[goal, z], self.limits)
            self.segments.append((t, p, goal))
            self.phases.append((f"move {k + 1}", t, t + p.duration_s))
            t += p.duration_s
            self.segments.append((t, None, goal))
            self.phases.append((f"hold {k + 1}", t, t + hold))
            t += hold
            here = goal
        self.duration_s = t

    def world(self, t: float) -> np.ndarray:
        """(N, 2) true positions at ``t``."""
        for t0, p, goal in reversed(self.segments):
            if t >= t0:
                return goal.copy() if p is None else p.at(t - t0)[0][:, :2]
        return self.start.copy()

    def __call__(self, t: float) -> np.ndarray:
        return self.world(t)

    def phase(self, t: float) -> str:
        for name, t0, t1 in self.phases:
            if t0 <= t < t1:
                return name
        return "end"


def shuttle(start: np.ndarray, movers: list[int], offset: np.ndarray, repeats: int, hold_s: float) -> list:
    """Legs moving ``movers`` by ``offset`` (2,) and back, ``repeats`` times."""
    out = []
    away = np.asarray(start, dtype=float).copy()
    away[movers] += offset
    for _ in range(repeats):
        out += [(away, hold_s), (np.asarray(start, dtype=float), hold_s)]
    return out


@dataclass
class Flight:
    """What ``fly`` measured. Errors (S, N, 2) in metres against the truth in the relative frame."""

    frame_t: np.ndarray
    frame_err: np.ndarray
    """Frame solutions at their frame time; NaN where a node was not good."""
    track_t: np.ndarray
    track_err: np.ndarray
    """Tracker estimates predicted to each publication time; NaN where not good."""
    track_vel_err: np.ndarray
    frame_vel_err: np.ndarray
    """Velocity from differencing consecutive frame solutions (what a receiver of positions
    could do), at the midpoint time."""
    track_sigma: np.ndarray
    """(S, N) sqrt(trace) of the tracker's position covariance."""
    modes: np.ndarray
    """(S, N) the tracker's motion level per node (0 steady, 1 manoeuvre)."""
    tracker: Tracker
    ranges: int
    track_cpu_s: float
    frame_cpu_s: float
    frames: int

    @staticmethod
    def rmse(err: np.ndarray, mask: np.ndarray | None = None, nodes: slice | list[int] | None = None) -> float:
        """Node-mean RMSE over the samples in ``mask`` (NaN samples left out)."""
        e = err if mask is None else err[mask]
        if nodes is not None:
            e = e[:, nodes]
        per_node = np.sqrt(np.nanmean((e**2).sum(-1), axis=0))
        return float(np.nanmean(per_node))


def relative_truth(positions: PositionsFn, t: float, network: Network) -> np.ndarray:
    g = network.gauge
    return to_gauge(np.asarray(positions(t), dtype=float)[:, :2], g.origin, g.x_axis, g.positive_y)


def fly(network: Network, positions: PositionsFn, duration_s: float, errors: ErrorModel | None = None,
        seed: int = 0, config: TrackerConfig | None = None, publish_hz: float = 20.0, period_s: float = 0.1,
        staleness_s: float = 0.15, sigma_m: float = 0.03, static: tuple[int, ...] = (),
        heights: Sequence[float] | None = None, height_sigmas: Sequence[float] | None = None) -> Flight:
    """Simulate ``duration_s`` seconds and score both estimators (see the module docstring).

    ``heights`` (N,) metres, z up, with ``height_sigmas`` (N,) metres (default zero): the
    nodes' heights as the bridge knows them (``positions`` must then give (N, 3)); the frame
    path reduces each frame's slant ranges to horizontal with them
    (``uwb2mav.solver.heights``), the tracker fuses slant ranges (``Tracker.set_heights``)."""
    errors = errors or ErrorModel(sigma_m=sigma_m)
    sim = SimulatedNetwork(network, positions, errors, seed=seed)
    decoder = NotificationDecoder(network)
    assembler = FrameAssembler(network, period_s, staleness_s)
    g = network.gauge
    localizer = Localizer(network.n_nodes, g.origin, g.x_axis, g.positive_y, "joint", "linear",
                          network.frame_sigma(sigma_m))
    tracker = Tracker(network, config or TrackerConfig(sigma_m=sigma_m), static=static)
    n = network.n_nodes
    if heights is not None:
        height_sigmas = list(height_sigmas) if height_sigmas is not None else [0.0] * n
        tracker.set_heights(list(heights), height_sigmas)

    def solve(frame: Frame) -> Solution:
        edges = assembler.node_ranges(frame)
        counts = assembler.node_counts(frame)
        edge_sigma = {e: sigma_m / math.sqrt(counts[e]) for e in edges}
        if heights is None:
            return localizer.solve(edges, sigma=edge_sigma)
        flat = horizontal_ranges(edges, list(heights), height_sigmas, edge_sigma)  # type: ignore[arg-type]
        return localizer.solve(flat.ranges, sigma=flat.sigmas)

    frame_t, frame_err, frame_pos = [], [], []
    track_t, track_err, track_vel, track_sigma, modes = [], [], [], [], []
    next_pub = None
    dt_pub = 1.0 / publish_hz
    n_ranges = 0
    cpu_track = cpu_frame = 0.0

    def truth_vel(t: float) -> np.ndarray:
        h = 1e-3
        return (relative_truth(positions, t + h, network) - relative_truth(positions, t - h, network)) / (2 * h)

    def publish_until(t_now: float) -> None:
        nonlocal next_pub
        while next_pub is not None and next_pub <= t_now:
            est = tracker.estimate(next_pub)
            ok = est.flags == 0
            truth = relative_truth(positions, next_pub, network)
            track_t.append(next_pub)
            track_err.append(np.where(ok[:, None], est.positions - truth, np.nan))
            track_vel.append(np.where(ok[:, None], est.velocities - truth_vel(next_pub), np.nan))
            track_sigma.append(np.sqrt(np.trace(est.covariances, axis1=1, axis2=2)))
            modes.append(tracker.mode.copy())
            next_pub += dt_pub

    step = 0.01
    t_sim = 0.0
    while t_sim < duration_s:
        t_sim += step
        for t, addr, value in sim.step(t_sim):
            ranges = decoder.decode(Notification(t, t, addr, value))
            if not ranges:
                continue
            if next_pub is None:
                next_pub = math.ceil(t / dt_pub) * dt_pub
            publish_until(t)
            for r in ranges:
                for frame in assembler.push(r):
                    c0 = time.perf_counter()
                    sol = solve(frame)
                    c1 = time.perf_counter()
                    tracker.observe_frame(frame.t, sol)
                    cpu_frame += c1 - c0
                    cpu_track += time.perf_counter() - c1
                    truth = relative_truth(positions, frame.t, network)
                    frame_t.append(frame.t)
                    frame_pos.append(np.where(sol.good_mask[:, None], sol.positions, np.nan))
                    frame_err.append(frame_pos[-1] - truth)
            c0 = time.perf_counter()
            tracker.push(ranges)
            cpu_track += time.perf_counter() - c0
            n_ranges += len(ranges)
    fp = np.array(frame_pos).reshape(-1, n, 2)
    ft = np.array(frame_t)
    fvel = np.full_like(fp, np.nan)
    if len(ft) > 1:
        diff = (fp[1:] - fp[:-1]) / np.diff(ft)[:, None, None]
        mids = (ft[1:] + ft[:-1]) / 2
        fvel[1:] = diff - np.array([truth_vel(t) for t in mids])
    return Flight(ft, np.array(frame_err).reshape(-1, n, 2), np.array(track_t),
                  np.array(track_err).reshape(-1, n, 2), np.array(track_vel).reshape(-1, n, 2), fvel,
                  np.array(track_sigma).reshape(-1, n), np.array(modes).reshape(-1, n), tracker, n_ranges,
                  cpu_track, cpu_frame, len(ft))
