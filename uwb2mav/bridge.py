"""The pipeline loop: source -> frame assembler -> calibration -> localization -> publisher.

The same loop serves live BLE, replays and simulations; only the RangeSource differs.
Each vehicle gets its own pose on its own link, once per solved frame, and only while its
node is located and unflagged (never old data dressed as new). Ground stations get every
node and the health figures at their own rate.

Each frame's slant ranges are reduced to horizontal distances with every node's height (the
network file's, or a vehicle's live LOCAL_POSITION_NED; see ``bridge_config``) before the
2-D solve, each edge with its own sigma; nodes with surveyed positions are held there.
"""

from __future__ import annotations

import functools
import gc
import logging
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import IO, Any

from uwb2mav.bridge_config import BridgeConfig
from uwb2mav.io.offline import FlagCounts
from uwb2mav.io.sources import RangeSource
from uwb2mav.mavlink.mav import LinkHub, MavLink
from uwb2mav.mavlink.publisher import frame_pose_payload, ground_station_payloads, pose_of, pose_payload, with_velocity
from uwb2mav.mavlink.telemetry import (
    GROUND_STATION_MESSAGES,
    VEHICLE_MESSAGES,
    StreamKeeper,
    VehicleState,
    streams_for,
)
from uwb2mav.network import Pair
from uwb2mav.ranges import Range
from uwb2mav.solver.assembler import Frame, FrameAssembler
from uwb2mav.solver.heights import HorizontalRanges, HorizontalReducer
from uwb2mav.solver.localization import Localizer, Solution
from uwb2mav.solver.threads import single_thread
from uwb2mav.solver.tracking import Tracker, TrackEstimate

LIVE_HEIGHT_TIMEOUT_S = 1.0
"""A vehicle whose last LOCAL_POSITION_NED is older than this (seconds) has no known height:
its ranges are left out of the frame (so its pose is withheld) until telemetry returns."""

LIVE_HEIGHT_CARRY_S = 0.25
"""A live height is carried with its LOCAL_POSITION_NED's vz over at most this long (seconds:
a little over two periods of the 10 Hz stream the bridge asks for); beyond that the vehicle
may have stopped, and the height stays where the carry ended."""

log = logging.getLogger(__name__)

ATTITUDE_MAX_AGE_S = 0.5
"""A pose goes out only with the vehicle's own ATTITUDE at most this old (seconds)."""
POSITIONS_HEADER = "t,node,x,y,cov_xx,cov_xy,cov_yy,flags"
_ROW_OF = "%%s,%d,%%.6f,%%.6f,%%.3e,%%.3e,%%.3e,%%d"
"""The positions row (``POSITIONS_HEADER``) of node ``% k``, without the end of line: the time
given already formatted (``%.6f``), x and y ``%.6f``, the covariances ``%.3e``, the flags ``%d``."""

_WITHHELD_REASONS = {"no LOCAL_POSITION_NED": "NO_LOCAL_POSITION"}
"""Publisher withholding reasons counted beside the flags in the per-node withheld-frame figures (the
localization could not place the vehicle in 3-D); the others are in ``BridgeStats.withheld_why``."""


@dataclass
class BridgeStats:
    frames: int = 0
    solved: int = 0
    dropped: int = 0
    """Frames whose solve failed or had too few ranges."""
    sent: dict[int, int] = field(default_factory=dict)
    """Pose messages sent per vehicle node."""
    withheld: dict[int, int] = field(default_factory=dict)
    """Frames in which a vehicle's node was flagged or unlocated, so nothing was sent."""
    flags: FlagCounts | None = None
    """Per node: frames withheld and why (flag names; ``NO_LOCAL_POSITION`` for a vehicle
    without the telemetry its published z needs)."""
    inconsistent: dict[Pair, int] = field(default_factory=dict)
    """Per node pair: frames that dropped its range as shorter than the pair's height difference."""
    live_heights: dict[int, int] = field(default_factory=dict)
    """Per vehicle node: frames solved with its live height (the rest used its take-off height)."""
    stale_heights: dict[int, int] = field(default_factory=dict)
    """Per vehicle node: frames without it, its LOCAL_POSITION_NED older than LIVE_HEIGHT_TIMEOUT_S."""
    withheld_why: dict[str, int] = field(default_factory=dict)
    """Withheld poses by reason ("no ATTITUDE", "unlocated or flagged", ...)."""
    started: float = field(default_factory=time.monotonic)
    tracked: int = 0
    """Publication ticks served by the tracker (estimator = "tracker")."""
    fallback: int = 0
    """Frames published from the frame solve because the tracker had not converged."""


class PositionsWriter:
    """``t,node,x,y,cov_xx,cov_xy,cov_yy,flags`` per node per frame, each frame's rows in one
    write to the file (unbuffered: a crash loses at most the frame in flight); with ``tracked``
    (estimator = "tracker") one more column, ``tracked``: 1 for the tracker's estimate at a
    publication tick, 0 for a frame solution published as the fall-back. UTF-8, lines ended by
    ``os.linesep`` (as a text file)."""

    def __init__(self, path: str | Path, tracked: bool = False) -> None:
        self._fh: IO[bytes] = Path(path).open("wb", buffering=0)
        self._formats: dict[tuple[int, str], str] = {}
        self._write_all((POSITIONS_HEADER + (",tracked" if tracked else "") + os.linesep).encode())

    def write(self, t: float, solution: Solution, tracked: bool | None = None,
              rows: tuple[list, list, list] | None = None) -> None:
        """The frame's rows, in one write: one ``%`` over the frame, with the time formatted once
        and the node numbers in the format (as the per-value formats), its operands picked by a
        function made once per node count (``_row_values``). ``rows``: the solution's positions,
        covariances and flags as lists (``tolist()``), when the caller has them already."""
        tail = os.linesep if tracked is None else f",{int(tracked)}{os.linesep}"
        positions, covariances, flags = rows if rows is not None else (
            solution.positions.tolist(), solution.covariances.tolist(), solution.flags.tolist())
        fmt = self._formats.get((len(flags), tail))
        if fmt is None:
            fmt = self._formats[(len(flags), tail)] = "".join(_ROW_OF % k + tail for k in range(len(flags)))
        self._write_all((fmt % _row_values(len(flags))(f"{t:.6f}", positions, covariances, flags)).encode())

    def _write_all(self, data: bytes) -> None:
        done = self._fh.write(data) or 0
        while done < len(data):  # a raw write may take less than it was given
            done += self._fh.write(data[done:]) or 0

    def close(self) -> None:
        self._fh.close()


@functools.cache
def _row_values(n: int) -> Callable[[str, list, list, list], tuple]:
    """For ``n`` nodes, the operands of ``PositionsWriter``'s frame format in one tuple display:
    per node the time, x, y, cov_xx, cov_xy, cov_yy and the flags as an int."""
    items = ", ".join(f"stamp, p[{k}][0], p[{k}][1], c[{k}][0][0], c[{k}][0][1], c[{k}][1][1], int(f[{k}])"
                      for k in range(n))
    scope: dict[str, Any] = {}
    exec(f"def values(stamp, p, c, f):\n    return ({items},)\n", scope)  # noqa: S102 - from the fixed template
    return scope["values"]  # type: ignore[no-any-return]


class Bridge:
    """Runs the pipeline for one BridgeConfig and RangeSource."""

    def __init__(self, config: BridgeConfig, source: RangeSource, positions_out: str | Path | None = None,
                 live_clock: bool = False) -> None:
        self.config = config
        self.source = source
        self.network = config.network
        self.assembler = FrameAssembler(self.network, config.period_s, config.staleness_s)
        g = self.network.gauge
        fixed = self.network.fixed_positions()
        self.frame_sigma = self.network.frame_sigma(config.sigma_m)
        self.localizer = Localizer(self.network.n_nodes, g.origin, g.x_axis, g.positive_y, config.mode,
                                   config.loss, self.frame_sigma,
                                   fixed=fixed or None, calibrated=config.calibration is not None,
                                   same_side=g.same_side)
        self.pair_sigma = {e: config.sigma_m / math.sqrt(c) for e, c in self.network.edge_counts().items()}
        self.stats = BridgeStats(flags=FlagCounts(self.network.n_nodes))
        self.live_clock = live_clock
        self.positions = PositionsWriter(positions_out, config.estimator == "tracker") if positions_out else None
        self.correct = config.calibration.correct if config.calibration is not None else None
        allow = set(config.allow_sysids) if config.allow_sysids is not None else None
        self.vehicle_links: dict[int, MavLink] = {
            v.node: MavLink(v.link, config.system_id, signing_key=config.signing_key, allow_sysids=allow,
                            name=f"vehicle{v.node}", accept=VEHICLE_MESSAGES)
            for v in config.vehicles
        }
        self.vehicle_states: dict[int, VehicleState] = {
            v.node: VehicleState(self.vehicle_links[v.node], v.system_id, f"{v.node} (system {v.system_id})")
            for v in config.vehicles
        }
        self.streams = StreamKeeper(self.vehicle_states, {v.node: streams_for(v.profile) for v in config.vehicles},
                                    quiet={v.node: v.quiet_streams for v in config.vehicles})
        self.gcs_links = [MavLink(g.link, config.system_id, signing_key=config.signing_key, allow_sysids=allow,
                                  name=f"gcs{i}", accept=GROUND_STATION_MESSAGES)
                          for i, g in enumerate(config.ground_stations)]
        self.hub: LinkHub | None = None
        self.shared_reader = True
        """``start`` reads every link from one ``LinkHub`` thread (False: a reader and a heartbeat
        thread per link)."""
        self._gcs_next = [0.0] * len(self.gcs_links)
        self._gcs_due = 0.0
        """The earliest of ``_gcs_next``: no ground station is due before it."""
        self.listeners: list[Callable[[Frame, Solution], None]] = []
        self.last_solution: Solution | None = None
        self.last_frame: Frame | None = None
        self._solved_times: list[float] = []
        self._unknown_heights: set[int] = set()
        self._withheld_said: set[tuple[int, str]] = set()
        self.tracker: Tracker | None = None
        self.estimate_listeners: list[Callable[[TrackEstimate], None]] = []
        """Called with every tracker estimate published (estimator = "tracker", converged)."""
        if config.estimator == "tracker":
            self.tracker = Tracker(self.network, replace(config.tracking, sigma_m=config.sigma_m), self.correct,
                                   config.static_nodes)
        self._next_publish: float | None = None
        self._network_heights = self.network.heights()
        self._network_sigmas = self.network.height_sigmas()
        self._live_vehicles = [(v.node, v.takeoff_height_m, v.height_sigma_m, self.vehicle_links[v.node].latest,
                                v.system_id) for v in config.vehicles if v.height_source == "vehicle"]
        """Per vehicle with a live height: node, take-off height, its sigma, its link's ``latest``, system id."""
        live_nodes = {v[0] for v in self._live_vehicles}
        self._fixed_unknown = {k for k, h in enumerate(self._network_heights)
                               if k not in live_nodes and not math.isfinite(h)}
        """Nodes whose network height is not finite (and never live): their ranges are always left out."""
        self._senders = [(v.node, self.vehicle_links[v.node], self.vehicle_states[v.node], v.system_id,
                          *frame_pose_payload(v.profile, v.message, config.heading_rad, config.z_variance_m2))
                         for v in config.vehicles]
        """Per vehicle: node, link, state, system id, pose message and its payload packer."""
        self._rows_of: Solution | None = None
        self._scale_of: dict[Pair, int] | None = None
        self._reduce = HorizontalReducer()
        """``horizontal_ranges``, with the height terms kept while the heights stay."""
        self._scale: dict[Pair, float] = {}
        self._rows: tuple[list, list, list] = ([], [], [])

    def start(self) -> Bridge:
        """Start reading the links (one ``LinkHub`` thread for all, with their heartbeats); everything
        alive now (modules, configuration, links) moves out of the garbage collector's view
        (``gc.freeze``), so that a full collection in the loop walks only what the loop made
        (about 20 ms per collection otherwise); ``close`` undoes it."""
        links = [*self.vehicle_links.values(), *self.gcs_links]
        if self.shared_reader:
            self.hub = LinkHub(links, self.config.heartbeat_hz).start()
        else:
            for link in links:
                link.start(self.config.heartbeat_hz)
        self.streams.start()
        gc.freeze()
        return self

    # --- the loop ----------------------------------------------------------------------
    def feed(self, ranges: list[Range]) -> list[tuple[Frame, Solution]]:
        """Push ranges through the pipeline; return the frames solved on the way."""
        done = []
        for frame in self.assembler.push_all(ranges):
            done.append((frame, self.handle_frame(frame)))
        if self.tracker is not None and ranges:
            self.publish_tracked(ranges[0].t)
            self.tracker.push(ranges)
        return done

    def tick(self, now: float) -> list[tuple[Frame, Solution]]:
        """Close frames due by ``now`` on the range clock (live sources, when ranges pause)."""
        due = self.assembler.next_t
        t = now - self.config.staleness_s
        done = [] if due is None or t < due else [(f, self.handle_frame(f)) for f in self.assembler.advance(t)]
        if self.tracker is not None:
            self.publish_tracked(now)
        return done

    def node_heights(self) -> tuple[list[float], list[float], set[int]]:
        """Every node's height and its standard deviation now, metres (z up), and the vehicle
        nodes whose height is live: the network file's height, or for a vehicle with
        ``height_source = "vehicle"`` its take-off height minus its latest LOCAL_POSITION_NED z
        carried forward to now with that message's vz for up to ``LIVE_HEIGHT_CARRY_S`` (its
        take-off height until the first one arrives; NaN when the latest is older than
        ``LIVE_HEIGHT_TIMEOUT_S``)."""
        heights, sigmas, (_, live), _ = self._heights_unknown()
        return heights, sigmas, live

    def _heights_unknown(self) -> tuple[list[float], list[float], tuple[set[int], set[int]], list[float]]:
        """``node_heights`` with each node's climb rate (m/s, up; 0 unless live), and the nodes
        whose height is unknown (not finite) beside the live ones: (heights, sigmas, (unknown,
        live), rates)."""
        heights, sigmas = self._network_heights.copy(), self._network_sigmas.copy()
        rates = [0.0] * len(heights)
        live: set[int] = set()
        unknown: set[int] = set()
        isfinite = math.isfinite
        now = time.time()
        for node, takeoff, height_sigma, latest, system_id in self._live_vehicles:
            base = takeoff if takeoff is not None else heights[node]
            sigmas[node] = height_sigma
            lpn = latest(system_id, "LOCAL_POSITION_NED")
            if lpn is None:
                heights[node] = base
                if not isfinite(base):
                    unknown.add(node)
                continue
            z, vz = float(lpn.z), float(lpn.vz)
            age = now - float(getattr(lpn, "_timestamp", now))
            if not (age <= LIVE_HEIGHT_TIMEOUT_S and isfinite(z)):
                heights[node] = math.nan
                unknown.add(node)
                continue
            if not isfinite(vz):
                vz = 0.0
            h = heights[node] = base - z - vz * min(max(age, 0.0), LIVE_HEIGHT_CARRY_S)
            rates[node] = -vz if age < LIVE_HEIGHT_CARRY_S else 0.0
            live.add(node)
            if not isfinite(h):
                unknown.add(node)
        return heights, sigmas, (unknown, live), rates

    @cached_property
    def _edge_counts(self) -> dict[Pair, int]:
        return self.network.edge_counts()

    def _frame_ages(self, frame: Frame) -> dict[Pair, float]:
        """Per node pair of ``frame``, how long before now its range was measured (seconds: the
        mean age of its device pairs at the frame's time, plus the time since the frame's time
        when the range clock is this machine's monotonic clock, as for live sources)."""
        lag = time.monotonic() - frame.t
        lag = lag if 0.0 <= lag <= self.config.staleness_s + self.config.period_s else 0.0
        return {e: lag + age for e, age in self.assembler.node_ages(frame).items()}

    def _frame_scale(self, frame: Frame) -> dict[Pair, float]:
        """Per node pair of ``frame`` ranged by fewer device pairs than the network can range it
        with, the factor on its network sigma: sqrt(network count / frame count) (a PANS tag
        ranges at most four anchors, so a pair the network could range from both ends may have
        been ranged from one); worked out once per set of device pairs."""
        ranged = self.assembler._counts_of(frame)
        if ranged is not self._scale_of:
            counts = self._edge_counts
            self._scale = {e: math.sqrt(counts[e] / n) for e, n in ranged.items() if counts.get(e, n) > n}
            self._scale_of = ranged
        return self._scale

    def horizontal(self, edges: dict[Pair, float], frame: Frame | None = None) -> HorizontalRanges:
        """A frame's slant ranges reduced to horizontal with the nodes' heights now, or with
        ``frame`` at each range's own time (a climbing vehicle's height moved since) and with
        each edge's sigma for the device pairs that ranged it; the ranges of a vehicle whose
        height is unknown (stale telemetry) are left out. The ranges' ages are worked out only
        when a node climbs (``horizontal_ranges`` uses them only then)."""
        heights, sigmas, (unknown, live), rates = self._heights_unknown()
        stats = self.stats
        counted = stats.live_heights
        for node in live:
            counted[node] = counted.get(node, 0) + 1
        if self._fixed_unknown:
            unknown |= self._fixed_unknown
        if unknown:
            unknown = set(sorted(unknown))  # the order the per-node comprehension made (stats order)
            counted = stats.stale_heights
            for node in unknown:
                counted[node] = counted.get(node, 0) + 1
            edges = {e: d for e, d in edges.items() if e[0] not in unknown and e[1] not in unknown}
            heights = [0.0 if k in unknown else h for k, h in enumerate(heights)]
        ages, scale = None, {}
        if frame is not None:
            scale = self._frame_scale(frame)
            if any(rates):
                ages = self._frame_ages(frame)
        pair_sigma = self.pair_sigma
        if not scale and edges.keys() <= pair_sigma.keys():
            edge_sigma: Mapping[Pair, float] = pair_sigma  # the same values, looked up per edge
        else:
            sigma_m = self.config.sigma_m
            edge_sigma = {e: pair_sigma.get(e, sigma_m) * scale.get(e, 1.0) for e in edges}
        flat = self._reduce(edges, heights, sigmas, edge_sigma, rates, ages)
        if flat.inconsistent:
            counted = stats.inconsistent
            for e in flat.inconsistent:
                counted[e] = counted.get(e, 0) + 1
        self._unknown_heights = unknown
        return flat

    def _solve(self, flat: HorizontalRanges) -> Solution:
        return self.localizer.solve(flat.ranges, sigma=flat.sigmas)

    def handle_frame(self, frame: Frame) -> Solution:
        stats = self.stats
        stats.frames += 1
        edges = self.assembler.node_ranges(frame, self.correct)
        solution = self._solve(self.horizontal(edges, frame))
        if solution.success:
            stats.solved += 1
            self._solved_times.append(frame.t)
            if len(self._solved_times) > 50:
                del self._solved_times[:-50]
        else:
            stats.dropped += 1
        self.last_frame, self.last_solution = frame, solution
        if self.tracker is None or self.track_frame(frame, solution):
            self.publish(solution)
        if stats.flags is not None:  # after the poses went out (a node's withholding is counted once either way)
            if self._all_good(solution):
                stats.flags.frames += 1  # FlagCounts.add of a frame with every node good
            else:
                stats.flags.add(solution.flags, solution.positions)
            for node in self._unknown_heights:
                stats.flags.count(node, "HEIGHT_STALE")
        if self.gcs_links and time.monotonic() >= self._gcs_due:
            self.publish_ground(frame, solution)
        if self.positions is not None and self.tracker is None:  # the tracker's are in track_frame, publish_tracked
            self.positions.write(frame.t, solution, rows=self._rows_for(solution))
        for listener in self.listeners:
            listener(frame, solution)
        return solution

    def _rows_for(self, solution: Solution) -> tuple[list, list, list]:
        """``solution``'s positions, covariances and flags as lists (``tolist()``), once a frame
        for the flag counts, the poses and the positions file."""
        if self._rows_of is not solution:
            self._rows = (solution.positions.tolist(), solution.covariances.tolist(), solution.flags.tolist())
            self._rows_of = solution
        return self._rows

    def _all_good(self, solution: Solution) -> bool:
        """Every node located (finite x and y) and unflagged."""
        positions, _, flags = self._rows_for(solution)
        if any(flags):
            return False
        isfinite = math.isfinite
        for x, y in positions:
            if not (isfinite(x) and isfinite(y)):
                return False
        return True

    def publish(self, solution: Solution) -> None:
        """Each vehicle's pose (``good`` nodes only, with a fresh ATTITUDE); the frame's rows are
        read from numpy once for all vehicles (``_rows_for``), each pose is packed from its rows in
        one step (``frame_pose_payload``), and the poses carry one time stamp."""
        cfg = self.config
        reset = self.localizer.resets
        positions, covariances, flags = self._rows_for(solution)
        success = solution.success
        isfinite = math.isfinite
        time_usec = int(time.time() * 1e6)
        now = time.monotonic()
        vehicle_z = cfg.z_source == "vehicle"
        sent = self.stats.sent
        for node, link, state, system_id, message, payload in self._senders:
            xy = positions[node]
            if not (success and flags[node] == 0 and isfinite(xy[0]) and isfinite(xy[1])):  # Solution.good_mask
                self._withhold(node, "unlocated or flagged")
                continue
            attitude = state.attitude  # VehicleState.attitude_rpy(ATTITUDE_MAX_AGE_S), on the frame's clock
            arrived = state.arrived.get("ATTITUDE")
            if attitude is None or arrived is None or now - arrived > ATTITUDE_MAX_AGE_S:
                self._withhold(node, "no ATTITUDE")  # never a made-up attitude: the EKF would take its yaw
                continue
            z_up = cfg.z_m
            if vehicle_z:
                lpn = link.latest(system_id, "LOCAL_POSITION_NED")
                if lpn is None:
                    self._withhold(node, "no LOCAL_POSITION_NED")
                    continue
                z_up = -float(lpn.z)
            rpy = (float(attitude.roll), float(attitude.pitch), float(attitude.yaw))
            if link.send_payload(message, payload(xy, covariances[node], z_up, rpy, reset, time_usec)):
                sent[node] = sent.get(node, 0) + 1

    def _withhold(self, node: int, why: str) -> None:
        self.stats.withheld[node] = self.stats.withheld.get(node, 0) + 1
        self.stats.withheld_why[why] = self.stats.withheld_why.get(why, 0) + 1
        if self.stats.flags is not None and why in _WITHHELD_REASONS:
            self.stats.flags.withhold(node, _WITHHELD_REASONS[why])
        if (node, why) not in self._withheld_said and why != "unlocated or flagged":
            self._withheld_said.add((node, why))
            log.warning("vehicle %d: pose withheld: %s (none received, or none for %.1f s)", node, why,
                        ATTITUDE_MAX_AGE_S)

    # --- tracker (estimator = "tracker") ------------------------------------------------
    def track_frame(self, frame: Frame, solution: Solution) -> bool:
        """Show the tracker a frame solution; True when the frame itself must be published
        (the tracker has not converged: the fall-back), and then it goes to the positions file."""
        assert self.tracker is not None
        self.tracker.observe_frame(frame.t, solution)
        if self.tracker.converged:
            return False
        self.stats.fallback += 1
        if self.positions is not None:
            self.positions.write(frame.t, solution, tracked=False)
        return True

    def publish_tracked(self, now: float) -> None:
        """Publish every tick of the publish_hz clock due by ``now`` (range clock, seconds), each
        predicted to its own tick, from ranges received before it; and give the tracker the
        nodes' heights now (``node_heights``) for the ranges that follow."""
        assert self.tracker is not None
        heights, sigmas, _ = self.node_heights()  # the ranges pushed next are slant ranges at these
        self.tracker.set_heights(heights, sigmas)
        period = 1.0 / self.config.publish_hz
        if self._next_publish is None:
            self._next_publish = now
        if now - self._next_publish > 1.0:
            self._next_publish = now  # after a pause, no burst of stale ticks
        while self._next_publish <= now:
            tick = self._next_publish
            self._next_publish = tick + period
            if self.tracker.converged:
                self.stats.tracked += 1
                est = self.tracker.estimate(tick)
                self.publish_estimate(est)
                if self.positions is not None:
                    self.positions.write(tick, est.solution(), tracked=True)
                for listener in self.estimate_listeners:
                    listener(est)

    def publish_estimate(self, est: TrackEstimate) -> None:
        """Each vehicle's pose and velocity from a tracker estimate (nothing for a flagged node)."""
        cfg = self.config
        solution = est.solution()
        for v in cfg.vehicles:
            link = self.vehicle_links[v.node]
            if not est.good(v.node):
                self._withhold(v.node, "unlocated or flagged")
                continue
            attitude = self.vehicle_states[v.node].attitude_rpy(ATTITUDE_MAX_AGE_S)
            if attitude is None:  # never a made-up attitude: the EKF would take its yaw
                self._withhold(v.node, "no ATTITUDE")
                continue
            z_up, v_down = cfg.z_m, None
            if cfg.z_source == "vehicle":
                lpn = link.latest(v.system_id, "LOCAL_POSITION_NED")
                if lpn is None:
                    self._withhold(v.node, "no LOCAL_POSITION_NED")
                    continue
                z_up, v_down = -float(lpn.z), float(lpn.vz)
            pose = pose_of(solution, v.node, cfg.heading_rad, z_up, cfg.z_variance_m2, attitude,
                           self.tracker.resets if self.tracker is not None else 0)
            pose = with_velocity(pose, est.velocities[v.node], est.velocity_covariances[v.node], cfg.heading_rad,
                                 v_down)
            if link.send_payload(*pose_payload(pose, v.profile, v.message)):
                self.stats.sent[v.node] = self.stats.sent.get(v.node, 0) + 1

    def health(self) -> dict[str, float]:
        sol = self.last_solution
        times = self._solved_times
        rate = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else 0.0
        out = {"uwb_rms": sol.residual_rms if sol is not None else float("nan"), "uwb_hz": rate,
               "uwb_drop": float(self.stats.dropped)}
        stats = self.source.tag_stats
        for i, tag in enumerate(self.network.tags):
            s = stats.get(tag.ble_address or "")
            if s is not None:
                out[f"t{i}_hz"] = s.rate_hz
                out[f"t{i}_gaps"] = float(len(s.gaps))
                out[f"t{i}_empty"] = float(s.empty)
                out[f"t{i}_pos"] = float(s.position_only)
        if self.tracker is not None:
            out["uwb_trk"] = 1.0 if self.tracker.converged else 0.0
            out["uwb_fb"] = float(self.stats.fallback)
            out["uwb_gated"] = float(self.tracker.stats.rejected)
            out["uwb_trst"] = float(self.tracker.stats.resets)
        return out

    def publish_ground(self, frame: Frame, solution: Solution) -> None:
        if not self.gcs_links:
            return
        now = time.monotonic()
        if now < self._gcs_due:
            return
        health = None
        for i, (link, station) in enumerate(zip(self.gcs_links, self.config.ground_stations, strict=True)):
            if now < self._gcs_next[i]:
                continue
            self._gcs_next[i] = now + 1.0 / station.rate_hz
            health = health or self.health()
            for message, payload in ground_station_payloads(solution, frame.t, health):
                link.send_payload(message, payload)
        self._gcs_due = min(self._gcs_next)

    def run(self, should_stop: Callable[[], bool], duration_s: float | None = None,
            timeout_s: float = 0.05) -> BridgeStats:
        """Loop until ``should_stop()``, the source ends, or ``duration_s`` passes. The BLAS
        pools stay at one thread for the whole loop (``single_thread``, which every solve asks
        for anyway: set once here, not twice per frame at about 25 us)."""
        with single_thread():
            return self._loop(should_stop, duration_s, timeout_s)

    def _loop(self, should_stop: Callable[[], bool], duration_s: float | None, timeout_s: float) -> BridgeStats:
        start = time.monotonic()
        while not should_stop():
            if duration_s is not None and time.monotonic() - start >= duration_s:
                break
            wait = min(timeout_s, 1.0 / self.config.publish_hz) if self.tracker is not None else timeout_s
            batch = self.source.recv(wait)
            if batch is None:
                break
            self.feed(batch)
            if self.live_clock:
                self.tick(time.monotonic())
            if self.hub is not None:  # the links read on this thread's wake-ups, after the poses went out
                self.hub.read_due()
        return self.stats

    def close(self) -> None:
        self.streams.stop()
        if self.hub is not None:
            self.hub.stop()
        if self.source is not None:
            self.source.close()
        for link in [*self.vehicle_links.values(), *self.gcs_links]:
            link.close()
        if self.positions is not None:
            self.positions.close()
        gc.unfreeze()  # let the collector see them again (nanobind objects, say, before the interpreter exits)
