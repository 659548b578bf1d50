"""The pipeline loop: source -> frame assembler -> calibration -> localization -> publisher.

The same loop serves live BLE, replays and simulations; only the RangeSource differs.
Each vehicle gets its own pose on its own link, once per solved frame, and only while its
node is located and unflagged (never old data dressed as new). Ground stations get every
node and the health figures at their own rate.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO

from uwb2mav.bridge_config import BridgeConfig
from uwb2mav.io.sources import RangeSource
from uwb2mav.mavlink.mav import MavLink
from uwb2mav.mavlink.publisher import attitude_of, ground_station_messages, pose_message, pose_of, with_velocity
from uwb2mav.ranges import Range
from uwb2mav.solver.assembler import Frame, FrameAssembler
from uwb2mav.solver.localization import Localizer, Solution
from uwb2mav.solver.tracking import Tracker, TrackEstimate

log = logging.getLogger(__name__)

POSITIONS_HEADER = "t,node,x,y,cov_xx,cov_xy,cov_yy,flags"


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
    started: float = field(default_factory=time.monotonic)
    tracked: int = 0
    """Publication ticks served by the tracker (estimator = "tracker")."""
    fallback: int = 0
    """Frames published from the frame solve because the tracker had not converged."""


class PositionsWriter:
    """``t,node,x,y,cov_xx,cov_xy,cov_yy,flags`` per node per frame, flushed per frame."""

    def __init__(self, path: str | Path) -> None:
        self._fh: IO[str] = Path(path).open("w", encoding="utf-8", buffering=1)
        self._fh.write(POSITIONS_HEADER + "\n")

    def write(self, t: float, solution: Solution) -> None:
        rows = []
        for k in range(solution.positions.shape[0]):
            x, y = solution.positions[k]
            c = solution.covariances[k]
            rows.append(f"{t:.6f},{k},{x:.6f},{y:.6f},{c[0, 0]:.3e},{c[0, 1]:.3e},{c[1, 1]:.3e},"
                        f"{int(solution.flags[k])}\n")
        self._fh.write("".join(rows))
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


class Bridge:
    """Runs the pipeline for one BridgeConfig and RangeSource."""

    def __init__(self, config: BridgeConfig, source: RangeSource, positions_out: str | Path | None = None,
                 live_clock: bool = False) -> None:
        self.config = config
        self.source = source
        self.network = config.network
        self.assembler = FrameAssembler(self.network, config.period_s, config.staleness_s)
        g = self.network.gauge
        self.localizer = Localizer(self.network.n_nodes, g.origin, g.x_axis, g.positive_y, config.mode,
                                   config.loss, self.network.frame_sigma(config.sigma_m))
        self.stats = BridgeStats()
        self.live_clock = live_clock
        self.positions = PositionsWriter(positions_out) if positions_out else None
        self.correct = config.calibration.correct if config.calibration is not None else None
        allow = set(config.allow_sysids) if config.allow_sysids is not None else None
        self.vehicle_links: dict[int, MavLink] = {
            v.node: MavLink(v.link, config.system_id, signing_key=config.signing_key, allow_sysids=allow,
                            name=f"vehicle{v.node}")
            for v in config.vehicles
        }
        self.gcs_links = [MavLink(g.link, config.system_id, signing_key=config.signing_key, allow_sysids=allow,
                                  name=f"gcs{i}") for i, g in enumerate(config.ground_stations)]
        self._gcs_next = [0.0] * len(self.gcs_links)
        self.listeners: list[Callable[[Frame, Solution], None]] = []
        self.last_solution: Solution | None = None
        self.last_frame: Frame | None = None
        self._solved_times: list[float] = []
        self.tracker: Tracker | None = None
        if config.estimator == "tracker":
            self.tracker = Tracker(self.network, replace(config.tracking, sigma_m=config.sigma_m), self.correct,
                                   config.static_nodes)
        self._next_publish: float | None = None

    def start(self) -> Bridge:
        for link in [*self.vehicle_links.values(), *self.gcs_links]:
            link.start(self.config.heartbeat_hz)
        return self

    # --- the loop ----------------------------------------------------------------------
    def feed(self, ranges: list[Range]) -> list[tuple[Frame, Solution]]:
        """Push ranges through the pipeline; return the frames solved on the way."""
        done = []
        for r in ranges:
            for frame in self.assembler.push(r):
                done.append((frame, self.handle_frame(frame)))
        if self.tracker is not None and ranges:
            self.publish_tracked(ranges[0].t)
            self.tracker.push(ranges)
        return done

    def tick(self, now: float) -> list[tuple[Frame, Solution]]:
        """Close frames due by ``now`` on the range clock (live sources, when ranges pause)."""
        done = [(f, self.handle_frame(f)) for f in self.assembler.advance(now - self.config.staleness_s)]
        if self.tracker is not None:
            self.publish_tracked(now)
        return done

    def handle_frame(self, frame: Frame) -> Solution:
        self.stats.frames += 1
        edges = self.assembler.node_ranges(frame, self.correct)
        solution = self.localizer.solve(edges)
        if solution.success:
            self.stats.solved += 1
            self._solved_times.append(frame.t)
            del self._solved_times[:-50]
        else:
            self.stats.dropped += 1
        self.last_frame, self.last_solution = frame, solution
        if self.tracker is None or self.track_frame(frame, solution):
            self.publish(solution)
        self.publish_ground(frame, solution)
        if self.positions is not None:
            self.positions.write(frame.t, solution)
        for listener in self.listeners:
            listener(frame, solution)
        return solution

    def publish(self, solution: Solution) -> None:
        cfg = self.config
        reset = self.localizer.resets
        for v in cfg.vehicles:
            link = self.vehicle_links[v.node]
            if not solution.success or not solution.good(v.node):
                self.stats.withheld[v.node] = self.stats.withheld.get(v.node, 0) + 1
                continue
            attitude = attitude_of(link.latest(v.system_id, "ATTITUDE")) or (0.0, 0.0, 0.0)
            z_up = cfg.z_m
            if cfg.z_source == "vehicle":
                lpn = link.latest(v.system_id, "LOCAL_POSITION_NED")
                if lpn is None:
                    self.stats.withheld[v.node] = self.stats.withheld.get(v.node, 0) + 1
                    continue
                z_up = -float(lpn.z)
            pose = pose_of(solution, v.node, cfg.heading_rad, z_up, cfg.z_variance_m2, attitude, reset)
            if link.send(pose_message(link.mav, pose, v.profile, v.message)):
                self.stats.sent[v.node] = self.stats.sent.get(v.node, 0) + 1

    # --- tracker (estimator = "tracker") ------------------------------------------------
    def track_frame(self, frame: Frame, solution: Solution) -> bool:
        """Show the tracker a frame solution; True when the frame itself must be published
        (the tracker has not converged: the fall-back)."""
        assert self.tracker is not None
        self.tracker.observe_frame(frame.t, solution)
        if self.tracker.converged:
            return False
        self.stats.fallback += 1
        return True

    def publish_tracked(self, now: float) -> None:
        """Publish every tick of the publish_hz clock due by ``now`` (range clock, seconds), each
        predicted to its own tick, from ranges received before it."""
        assert self.tracker is not None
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
                self.publish_estimate(self.tracker.estimate(tick))

    def publish_estimate(self, est: TrackEstimate) -> None:
        """Each vehicle's pose and velocity from a tracker estimate (nothing for a flagged node)."""
        cfg = self.config
        solution = est.solution()
        for v in cfg.vehicles:
            link = self.vehicle_links[v.node]
            if not est.good(v.node):
                self.stats.withheld[v.node] = self.stats.withheld.get(v.node, 0) + 1
                continue
            attitude = attitude_of(link.latest(v.system_id, "ATTITUDE")) or (0.0, 0.0, 0.0)
            z_up, v_down = cfg.z_m, None
            if cfg.z_source == "vehicle":
                lpn = link.latest(v.system_id, "LOCAL_POSITION_NED")
                if lpn is None:
                    self.stats.withheld[v.node] = self.stats.withheld.get(v.node, 0) + 1
                    continue
                z_up, v_down = -float(lpn.z), float(lpn.vz)
            pose = pose_of(solution, v.node, cfg.heading_rad, z_up, cfg.z_variance_m2, attitude,
                           self.tracker.resets if self.tracker is not None else 0)
            pose = with_velocity(pose, est.velocities[v.node], est.velocity_covariances[v.node], cfg.heading_rad,
                                 v_down)
            if link.send(pose_message(link.mav, pose, v.profile, v.message)):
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
        health = None
        for i, (link, station) in enumerate(zip(self.gcs_links, self.config.ground_stations, strict=True)):
            if now < self._gcs_next[i]:
                continue
            self._gcs_next[i] = now + 1.0 / station.rate_hz
            health = health or self.health()
            for msg in ground_station_messages(link.mav, solution, frame.t, health):
                link.send(msg)

    def run(self, should_stop: Callable[[], bool], duration_s: float | None = None,
            timeout_s: float = 0.05) -> BridgeStats:
        """Loop until ``should_stop()``, the source ends, or ``duration_s`` passes."""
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
        return self.stats

    def close(self) -> None:
        self.source.close()
        for link in [*self.vehicle_links.values(), *self.gcs_links]:
            link.close()
        if self.positions is not None:
            self.positions.close()
