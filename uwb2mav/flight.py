"""Formation flight on top of the bridge: a per-vehicle sequence driven by what each vehicle says.

Order of a mission (each step confirmed by the vehicle before the next; every vehicle
finishes a step before any starts the next, so nobody takes off alone):

1. ready: every vehicle located by the bridge, its HEARTBEAT, LOCAL_POSITION_NED and the
   requested streams arriving;
2. check: the whole mission planned from where the vehicles are (``check_mission``),
   before any command;
3. start (rules per autopilot in ``uwb2mav.mavlink.autopilots``): the estimator reports a
   horizontal position; PX4 gets setpoints for over a second; the flight mode (GUIDED /
   OFFBOARD) accepted in COMMAND_ACK and seen in HEARTBEAT; armed, seen in HEARTBEAT;
   climb (ArduPilot NAV_TAKEOFF, PX4 setpoints) seen in LOCAL_POSITION_NED;
4. the formations, streamed on a deadline clock (``uwb2mav.flight_setpoints``); each move
   confirmed: once its plan has run out, every vehicle within ``arrival_tolerance_m`` of its
   slot (horizontally by the bridge's published position, vertically by its altitude) for
   ``arrival_settle_s`` on fresh data, and only then the hold's clock starts (a vehicle not
   there in ``arrival_timeout_s``: ``on_arrival_timeout``, land all or go on with a warning);
5. the ending: LAND / AUTO_LAND, landed in EXTENDED_SYS_STATE, disarmed in HEARTBEAT.

Every command waits for its ACK (re-sent without one; a refusal is logged with the vehicle
and the command name and retried until the step's timeout). A failed step, an abort
(``abort``: a signal) or a vehicle lost in flight lands every vehicle that is armed;
``error`` then holds a MissionError naming the vehicle and step.

During the formations every flying vehicle is watched on each setpoint tick: one that
leaves the flight mode, disarms, reboots, goes silent, or whose pose goes stale (older than
``stale_s``: its last good published frame; with estimator = "tracker", the latest range the
published estimate fused, frames counting only while they are the fall-back) makes
every vehicle hold on that tick. A stale pose or link that comes back resumes the
mission; a vehicle that needs a new start is restarted (``on_vehicle_loss = "resume"``)
or makes all land (``"land"``); nothing comes back within ``recover_timeout_s``: all land.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formations.assignment import assign
from formations.errors import FormationError
from formations.trajectory import Plan, check_plan, plan
from uwb2mav.bridge import Bridge
from uwb2mav.errors import MissionError, MissionPlanError
from uwb2mav.flight_setpoints import Setpoint, SetpointStreamer, constant
from uwb2mav.mavlink.autopilots import Autopilot, autopilot_for
from uwb2mav.mavlink.mav import mavlink, result_name
from uwb2mav.mavlink.ned import ned_to_relative, relative_to_ned, yaw_from_ned, yaw_to_ned
from uwb2mav.mavlink.telemetry import VehicleState
from uwb2mav.mission import (
    SHAPES,
    CheckedStep,
    FormationStep,
    Mission,
    Timeouts,
    check_mission,
    formation_slots,
    load_mission,
    moving_formation,
    step_goals,
)

__all__ = ["SHAPES", "Arrival", "FlightLog", "FormationFlight", "FormationStep", "Mission", "Timeouts",
           "formation_slots", "load_mission"]

log = logging.getLogger(__name__)

MASK_POS_VEL_ACC = 3072
MASK_POS_VEL_ACC_YAW = 2048
HOVER_SPEED_MS = 0.1
"""Telemetry speeds below this are hover jitter: the move starts from rest (Phase synchronisation)."""
CLIMB_TOLERANCE_M = 0.2
OFFSET_GAIN = 0.1
"""Weight of each new pose in the smoothed offset (``_offset``): about 1 s at 10 poses a second."""
OFFSET_JUMP_M = 0.5
"""A raw offset this far from the smoothed one is a frame jump (an EKF reset), taken at once."""
LANDED = mavlink.MAV_LANDED_STATE_ON_GROUND


class Stopped(Exception):
    """The flight thread was told to stop at once (second signal)."""


@dataclass(frozen=True)
class Arrival:
    """One move's confirmation: ``what`` (the formation), seconds from the end of its plan to
    the confirmation (``wait_s``, settle time included), and at that moment the worst vehicle
    and its errors (metres: horizontal by the published position, vertical by altitude)."""

    what: str
    wait_s: float
    node: int
    horizontal_m: float
    vertical_m: float
    arrived: bool
    """False: ``arrival_timeout_s`` ran out (``node`` is the worst vehicle still out)."""

    def describe(self) -> str:
        def off(metres: float, how: str) -> str:
            return f"no fresh {how} position" if math.isnan(metres) else f"{metres:.2f} m off {how}"

        worst = (f"vehicle {self.node} worst, {off(self.horizontal_m, 'horizontal')}, "
                 f"{off(self.vertical_m, 'vertical')}")
        if self.arrived:
            return f"arrived at {self.what} {self.wait_s:.1f} s after its plan ended ({worst})"
        return f"not arrived at {self.what} {self.wait_s:.1f} s after its plan ended: {worst}"


@dataclass
class FlightLog:
    """What the runner did, for tests and summaries (times in seconds, monotonic)."""

    events: list[tuple[float, str]] = field(default_factory=list)
    plans: list[tuple[float, Plan]] = field(default_factory=list)
    setpoints_sent: int = 0
    pauses: int = 0
    confirmed: dict[int, dict[str, float]] = field(default_factory=dict)
    """node -> step name -> when the vehicle confirmed it (mode, armed, airborne, landed, disarmed)."""
    vehicle_events: dict[int, list[str]] = field(default_factory=dict)
    arrivals: list[tuple[float, Arrival]] = field(default_factory=list)
    """(when, the confirmation) for every move's arrival, in order."""

    def add(self, what: str, node: int | None = None, level: int = logging.INFO) -> None:
        self.events.append((time.monotonic(), what))
        if node is not None:
            self.vehicle_events.setdefault(node, []).append(what)
        log.log(level, "flight: %s", what)


class FormationFlight:
    """Flies ``mission`` with the vehicles of ``bridge``; ``start`` runs it on its own thread."""

    def __init__(self, bridge: Bridge, mission: Mission) -> None:
        self.bridge = bridge
        self.mission = mission
        self.config = bridge.config
        self.nodes = [v.node for v in self.config.vehicles]
        self.gauge = self.config.network.gauge
        self.log = FlightLog()
        self.autopilots: dict[int, Autopilot] = {v.node: autopilot_for(v.profile) for v in self.config.vehicles}
        self.states: dict[int, VehicleState] = bridge.vehicle_states
        self.streamer = SetpointStreamer(mission.stream_hz, self._send, self._check_setpoint, self.measured_position,
                                         self._watch_problem)
        self._kill = threading.Event()
        self._abort = threading.Event()
        self.abort_reason = ""
        self._thread = threading.Thread(target=self._run, name="flight", daemon=True)
        self._last_good: dict[int, float] = {}
        self._last_pose_ned: dict[int, np.ndarray] = {}
        self._last_good_xy: dict[int, np.ndarray] = {}
        """node -> its latest published frame position (relative frame, m): a flagged frame's is not one."""
        self._offsets: dict[int, np.ndarray] = {}
        """node -> the smoothed LOCAL_POSITION_NED-minus-pose offset (north, east; ``_offset``)."""
        self._published_estimate: tuple[Any, float] | None = None
        """estimator = "tracker": the latest estimate the bridge published and when it arrived
        (monotonic seconds); None while the bridge publishes frames (the fall-back)."""
        self.flying: set[int] = set()
        """Vehicles that completed their start and are not landing: the ones watched."""
        self._reboots: dict[int, int] = {}
        self.checked: list[CheckedStep] = []
        self._check_only = False
        self.state = "idle"
        self.done = threading.Event()
        self.error: Exception | None = None
        bridge.listeners.append(self._on_solution)
        bridge.estimate_listeners.append(self._on_estimate)

    # --- inputs ------------------------------------------------------------------------------
    def _on_solution(self, _frame: Any, solution: Any) -> None:
        """A frame solution: it counts as a pose only when it was published (frame mode, or the
        tracker's fall-back while it has not converged)."""
        tracker = self.bridge.tracker
        if tracker is not None and tracker.converged:
            return
        self._published_estimate = None
        now = time.monotonic()
        if not solution.success:
            return
        for node in np.flatnonzero(solution.good_mask):
            self._last_good_xy[int(node)] = solution.positions[node].copy()
        for node in self.nodes:
            if solution.good(node):
                self._last_good[node] = now
                n, e, _ = relative_to_ned(solution.positions[node], 0.0, self.config.heading_rad)
                self._last_pose_ned[node] = np.array([n, e])
                self._smooth_offset(node)

    def _on_estimate(self, est: Any) -> None:
        """A tracker estimate published (estimator = "tracker"): a good node's pose is as old as
        its latest range fused (an estimate predicted beyond it is that much older), so a
        tracker that predicts without ranges for more than stale_s makes the pose stale."""
        now = time.monotonic()
        self._published_estimate = (est, now)
        for node in self.nodes:
            if est.good(node):
                self._last_good[node] = now - float(est.range_ages[node])
                n, e, _ = relative_to_ned(est.positions[node], 0.0, self.config.heading_rad)
                self._last_pose_ned[node] = np.array([n, e])
                self._smooth_offset(node)

    def _vehicle(self, node: int) -> Any:
        return next(v for v in self.config.vehicles if v.node == node)

    def _lpn(self, node: int) -> Any:
        return self.states[node].lpn

    def pose_age(self, node: int) -> float:
        """Seconds since the data behind ``node``'s latest published pose: its good frame
        solution's arrival, or (tracker) the latest range its estimate fused; inf before one."""
        return time.monotonic() - self._last_good.get(node, -math.inf)

    def healthy(self) -> bool:
        return all(self.pose_age(n) <= self.mission.stale_s and self.states[n].age("HEARTBEAT")
                   <= self.mission.link_timeout_s for n in self.nodes)

    def current_positions(self) -> np.ndarray:
        """(N, 3) vehicles in the relative frame, metres: x, y as the bridge publishes them to
        the vehicles (``published_xy``), z from the vehicle's LOCAL_POSITION_NED."""
        xy = self.published_xy()
        out = []
        for node in self.nodes:
            lpn = self._lpn(node)
            z = -float(lpn.z) if lpn is not None else 0.0
            out.append([xy[node, 0], xy[node, 1], z])
        return np.array(out)

    def published_xy(self) -> np.ndarray:
        """(network nodes, 2) relative-frame positions (metres) the vehicles are being told:
        with estimator = "tracker" and the tracker converged, its latest published estimate
        predicted to now with its velocity (by the time since it arrived, at most stale_s),
        the latest frame solution for a node the estimate flags; otherwise (frame mode, the
        tracker's fall-back) each node's latest frame solution that was published (not flagged:
        a flagged node's position is not what the vehicle was told, and may be its mirror image),
        however old (``pose_age`` says). NaN where there is none."""
        n = self.config.network.n_nodes
        frame = np.full((n, 2), np.nan)
        for node, xy in self._last_good_xy.items():
            frame[node] = xy
        published = self._published_estimate
        if self.bridge.tracker is None or published is None:
            return frame
        est, arrived = published
        dt = min(max(time.monotonic() - arrived, 0.0), self.mission.stale_s)
        good = (est.flags == 0)[:, None]
        return np.where(good, est.positions + dt * est.velocities, frame)

    def measured_position(self, node: int) -> np.ndarray | None:
        """Where ``node`` is now (relative frame): its LOCAL_POSITION_NED moved by the pose offset."""
        lpn = self._lpn(node)
        if lpn is None:
            return None
        off = self._offset(node)
        x, y, z = ned_to_relative(lpn.x - off[0], lpn.y - off[1], lpn.z, self.config.heading_rad)
        return np.array([x, y, z], dtype=float)

    def current_yaws(self) -> np.ndarray:
        """(N,) vehicle headings in the relative frame (radians, counter-clockwise from +x), from
        their ATTITUDE."""
        out = []
        for node in self.nodes:
            att = self.states[node].attitude
            if att is None:
                raise FormationError(f"node {node}: no ATTITUDE from its vehicle, so no heading to turn from")
            out.append(yaw_from_ned(float(att.yaw), self.config.heading_rad))
        return np.array(out)

    def current_velocities(self) -> np.ndarray:
        out = []
        for node in self.nodes:
            lpn = self._lpn(node)
            if lpn is None:
                out.append([0.0, 0.0, 0.0])
                continue
            x, y, z = ned_to_relative(lpn.vx, lpn.vy, lpn.vz, self.config.heading_rad)
            out.append([x, y, z])
        vel = np.array(out)
        vel[np.linalg.norm(vel, axis=1) < HOVER_SPEED_MS] = 0.0
        return vel

    # --- outputs -----------------------------------------------------------------------------
    def _raw_offset(self, node: int) -> np.ndarray | None:
        """Vehicle LOCAL_POSITION_NED minus the bridge's last pose for it (north, east), now."""
        lpn, pose = self._lpn(node), self._last_pose_ned.get(node)
        if lpn is None or pose is None:
            return None
        return np.array([lpn.x, lpn.y]) - pose

    def _smooth_offset(self, node: int) -> None:
        """A new pose: move the smoothed offset ``OFFSET_GAIN`` of the way to the raw one (taken
        whole at first and after a jump of ``OFFSET_JUMP_M``)."""
        raw = self._raw_offset(node)
        if raw is None:
            return
        old = self._offsets.get(node)
        jump = old is None or float(np.linalg.norm(raw - old)) > OFFSET_JUMP_M
        self._offsets[node] = raw if jump else old + OFFSET_GAIN * (raw - old)

    def _offset(self, node: int) -> np.ndarray:
        """How far the vehicle's LOCAL_POSITION_NED frame lies from the bridge's (north, east),
        smoothed over about a second of poses. The raw difference of one LOCAL_POSITION_NED and
        one pose holds the noise of two different frames (the vehicle's estimate is the pose it
        fused last) and, moving, the speed times their difference in age: added raw to every
        setpoint it shakes the vehicles, and the spot a LAND keeps, by a frame's noise."""
        off = self._offsets.get(node)
        if off is None:
            raw = self._raw_offset(node)
            return np.zeros(2) if raw is None else raw
        return off.copy()

    def _check_setpoint(self, node: int, sp: Setpoint) -> str | None:
        m = self.mission
        if not np.isfinite(sp.pos).all():
            return f"vehicle {node}: setpoint is not finite"
        r = float(np.hypot(sp.pos[0], sp.pos[1]))
        if r > m.geofence_radius_m:
            return f"vehicle {node}: setpoint {r:.1f} m out, outside the {m.geofence_radius_m} m geofence"
        if sp.pos[2] > m.ceiling:
            return f"vehicle {node}: setpoint at {sp.pos[2]:.1f} m, above the {m.ceiling:.1f} m ceiling"
        raw = self._raw_offset(node)
        off = 0.0 if raw is None else float(np.linalg.norm(raw))
        if off > m.max_offset_m:
            return (f"vehicle {node}: its LOCAL_POSITION_NED is {off:.2f} m from its pose, more than "
                    f"max_offset_m = {m.max_offset_m}")
        return None

    def _send(self, node: int, sp: Setpoint) -> bool:
        self.send_setpoint(node, sp.pos, sp.vel, sp.acc, sp.yaw)
        return True

    def send_setpoint(self, node: int, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray,
                      yaw: float | None = None) -> None:
        """One setpoint in the relative frame (metres, m/s, m/s^2, z up; ``yaw`` radians
        counter-clockwise from +x, None to leave yaw alone), sent in the vehicle's NED."""
        heading = self.config.heading_rad
        n, e, d = relative_to_ned(pos[:2], pos[2], heading)
        off = self._offset(node)
        vn, ve, vd = relative_to_ned(vel[:2], vel[2], heading)
        an, ae, ad = relative_to_ned(acc[:2], acc[2], heading)
        link = self.bridge.vehicle_links[node]
        v = self._vehicle(node)
        msg = link.mav.set_position_target_local_ned_encode(
            int(time.monotonic() * 1000) & 0xFFFFFFFF, v.system_id, 1, mavlink.MAV_FRAME_LOCAL_NED,
            MASK_POS_VEL_ACC if yaw is None else MASK_POS_VEL_ACC_YAW, n + off[0], e + off[1], d, vn, ve, vd,
            an, ae, ad, 0.0 if yaw is None else yaw_to_ned(yaw, heading), 0.0)
        if link.send(msg):
            self.log.setpoints_sent += 1

    # --- control -----------------------------------------------------------------------------
    def start(self, check_only: bool = False) -> FormationFlight:
        """Run the mission on its own thread; ``check_only``: wait for the vehicles, check, stop."""
        self._check_only = check_only
        self._thread.start()
        return self

    def abort(self, reason: str = "aborted") -> None:
        """Stop the mission and land every armed vehicle (a first SIGINT/SIGTERM)."""
        if not self._abort.is_set():
            self.abort_reason = reason
            self._abort.set()
            self.log.add(f"abort: {reason}: landing every vehicle")

    def stop(self, timeout_s: float = 3.0) -> None:
        """Stop at once, landing or not (a second signal, or the end of a run)."""
        self._kill.set()
        self._abort.set()
        self._thread.join(timeout=timeout_s)
        self.streamer.stop()

    def airborne(self) -> list[int]:
        """Vehicles that are armed now (as their HEARTBEAT says)."""
        return [n for n in self.nodes if self.states[n].armed]

    def _sleep(self, seconds: float, abortable: bool = True) -> None:
        if self._kill.wait(seconds):
            raise Stopped
        if abortable and self._abort.is_set():
            raise MissionError(self.abort_reason or "aborted", step=self.state)

    def _wait(self, condition: Callable[[], bool], timeout_s: float, node: int | None, step: str,
              why: Callable[[], str] | None = None, abortable: bool = True) -> None:
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline:
                detail = f": {why()}" if why is not None else ""
                raise MissionError(f"timed out after {timeout_s:.0f} s{detail}", node, step)
            self._sleep(0.05, abortable)

    def _parallel(self, nodes: list[int], fn: Callable[[int], None]) -> None:
        """``fn(node)`` for every node at once; the first MissionError is raised after all end."""
        if len(nodes) <= 1:
            for node in nodes:
                fn(node)
            return
        with ThreadPoolExecutor(max_workers=len(nodes)) as pool:
            futures = [pool.submit(fn, node) for node in nodes]
        errors = [f.exception() for f in futures if f.exception() is not None]
        if errors:
            raise errors[0]  # type: ignore[misc]

    def _command(self, node: int, step: str, command: tuple[int, tuple[float, ...]], confirm: Callable[[], bool],
                 timeout_s: float, abortable: bool = True) -> None:
        """Send ``command`` until ACCEPTED and ``confirm()`` holds (HEARTBEAT), within ``timeout_s``."""
        state = self.states[node]
        link = self.bridge.vehicle_links[node]
        deadline = time.monotonic() + timeout_s
        while True:
            sent_at = time.monotonic()
            result = link.command(state.system_id, command[0], command[1], timeout_s=self.mission.timeouts.command_s)
            if result == mavlink.MAV_RESULT_ACCEPTED:
                try:
                    self._wait(confirm, 3.0, node, step, abortable=abortable)
                    self.log.confirmed.setdefault(node, {})[step] = time.monotonic()
                    self.log.add(f"vehicle {node}: {step} confirmed", node)
                    return
                except MissionError:
                    self.log.add(f"vehicle {node}: {step} accepted but not seen in HEARTBEAT", node)
            else:
                text = state.last_text(sent_at - 0.2)
                self.log.add(f"vehicle {node}: {step}: {result_name(result)}" + (f" ({text})" if text else ""), node)
            if time.monotonic() > deadline:
                text = state.last_text(sent_at - 0.2)
                raise MissionError(f"{result_name(result)}" + (f", vehicle said {text!r}" if text else ""), node, step)
            self._sleep(1.0, abortable)

    # --- the sequence ------------------------------------------------------------------------
    def _run(self) -> None:
        self.streamer.start()
        try:
            self.wait_ready()
            self.checked = self.check()
            if self._check_only:
                self.state = "checked"
                return
            self.start_vehicles(self.nodes)
            for i, step in enumerate(self.mission.steps, 1):
                self.state = f"formation {i} ({step.shape})"
                self.fly(step)
            if self.mission.end == "hold" and self.mission.end_hold_s > 0:
                self.log.add(f"end: holding for {self.mission.end_hold_s:.1f} s")
                self._hold_for(self.mission.end_hold_s)
            self.land_all("mission complete")
            self.state = "done"
            self.log.add("mission complete: every vehicle landed and disarmed")
        except (MissionError, MissionPlanError, FormationError) as exc:
            self.error = exc if not isinstance(exc, FormationError) else MissionError(str(exc), step=self.state)
            step = self.state
            final = "aborted" if self._abort.is_set() else "failed"
            self.log.add(f"mission stopped in {step}: {self.error}")
            self._land_after_failure()
            self.state = final
        except Stopped:
            self.state = "stopped"
            self.error = self.error or MissionError("stopped at once (second signal)", step=self.state)
        finally:
            self.streamer.stop()
            self.done.set()

    def _land_after_failure(self) -> None:
        if not self.airborne():
            return
        try:
            self.land_all("after the failure")
        except MissionError as exc:
            self.log.add(f"landing after the failure: {exc}")
        except Stopped:
            pass

    def wait_ready(self) -> None:
        self.state = "ready"
        t = self.mission.timeouts

        def missing() -> list[str]:
            out = []
            for node in self.nodes:
                s = self.states[node]
                what = [name for name, ok in (
                    ("localization", self.pose_age(node) <= self.mission.stale_s),
                    ("HEARTBEAT", s.age("HEARTBEAT") <= self.mission.link_timeout_s),
                    ("LOCAL_POSITION_NED", s.age("LOCAL_POSITION_NED") <= 1.0),
                    ("ATTITUDE", s.age("ATTITUDE") <= 1.0)) if not ok]
                what += [m for m in self.bridge.streams.missing(node) if m not in what]
                if what:
                    out.append(f"vehicle {node} (system {s.system_id}): no {', '.join(what)}")
            return out

        self._wait(lambda: not missing(), t.ready_s, None, "ready", lambda: "; ".join(missing()))
        for node in self.nodes:
            self._reboots[node] = self.states[node].reboots
        self.log.add("every vehicle located and reporting")

    def check(self) -> list[CheckedStep]:
        """Plan and check the whole mission from where the vehicles are now (no command sent)."""
        checked = check_mission(self.mission, self.nodes, self.gauge, self.current_positions()[:, :2])
        self.log.add(f"mission checked: {len(checked)} formations for {len(self.nodes)} vehicles")
        return checked

    def start_vehicles(self, nodes: list[int]) -> None:
        """Take ``nodes`` from the ground to the mission altitude, every step confirmed."""
        t = self.mission.timeouts
        alt = self.mission.altitude_m
        self.state = "start: position"

        def position_ok(node: int) -> Callable[[], bool]:
            return lambda: self.autopilots[node].position_ok(self.states[node])[0]

        self._parallel(nodes, lambda n: self._wait(position_ok(n), t.position_s, n, "estimator position",
                                                   lambda: self.autopilots[n].position_ok(self.states[n])[1]))
        for n in nodes:
            self.log.add(f"vehicle {n}: estimator has a position", n)
        ground = {n: self.measured_position(n) for n in nodes}
        pre = [n for n in nodes if self.autopilots[n].setpoints_before_mode]
        if pre:
            self.state = "start: setpoint stream"
            for n in pre:
                self.streamer.set(n, constant(ground[n]))
            self._wait(lambda: all(self.streamer.streaming_for(n) >= 1.2 and self.streamer.rate_hz(n, 1.0) > 2.0
                                   for n in pre), 5.0, pre[0], "setpoint stream")
        self.state = "start: mode"

        def mode(n: int) -> None:
            ap = self.autopilots[n]
            self._command(n, ap.flight_mode_name, ap.mode_command(),
                          lambda: self.states[n].custom_mode == ap.flight_mode(), t.mode_s)

        self._parallel(nodes, mode)
        self.state = "start: arm"
        self._parallel(nodes, lambda n: self._command(n, "arm", Autopilot.arm_command(True),
                                                      lambda: self.states[n].armed, t.arm_s))
        self.state = "start: takeoff"
        climbing = []
        for n in nodes:
            cmd = self.autopilots[n].takeoff_command(alt)
            if cmd is None:
                climbing.append(n)
        if climbing:
            start = np.array([ground[n] for n in climbing])
            goal = start.copy()
            goal[:, 2] = alt
            p = plan(start, goal, self.mission.limits)
            t0 = time.monotonic()
            for k, n in enumerate(climbing):
                self.streamer.set(n, self._plan_source(p, k, t0))

        def takeoff(n: int) -> None:
            cmd = self.autopilots[n].takeoff_command(alt)
            if cmd is not None:
                self._command(n, "takeoff", cmd, lambda: True, t.takeoff_s)

        self._parallel(nodes, takeoff)

        def climbed(n: int) -> bool:
            lpn = self.states[n].lpn
            return lpn is not None and -float(lpn.z) >= alt - CLIMB_TOLERANCE_M and self.states[n].armed

        self._parallel(nodes, lambda n: self._wait(lambda: climbed(n), t.takeoff_s, n, "climb",
                                                   lambda: f"at {self._height(n):.2f} m of {alt} m"))
        for n in nodes:
            pos = self.measured_position(n)
            assert pos is not None
            pos[2] = alt
            self.streamer.set(n, constant(pos))
            self.log.confirmed.setdefault(n, {})["airborne"] = time.monotonic()
            self.log.add(f"vehicle {n}: airborne at {alt:.1f} m", n)
            self._reboots[n] = self.states[n].reboots
            self.flying.add(n)
        self._settle()

    def _height(self, node: int) -> float:
        lpn = self.states[node].lpn
        return math.nan if lpn is None else -float(lpn.z)

    def _plan_source(self, p: Plan, k: int, t0: float, yaw: bool = False) -> Callable[[float], Setpoint]:
        def source(now: float) -> Setpoint:
            t = min(now - t0, p.duration_s)
            pos, vel, acc = p.at(t)
            yaws = p.heading_at(t) if yaw else None
            return Setpoint(pos[k], vel[k], acc[k], None if yaws is None else float(yaws[k]))
        return source

    def _settle(self) -> None:
        """Wait (up to 5 s) until every vehicle hovers, so the next move starts from rest."""
        deadline = time.monotonic() + 5.0
        while self.current_velocities().any():
            if time.monotonic() > deadline:
                self.log.add("vehicles still moving; the next move starts from their velocities")
                return
            self._sleep(0.05)

    # --- watching ----------------------------------------------------------------------------
    def problems(self) -> dict[int, str]:
        """node -> what is wrong with each flying vehicle now."""
        out = {}
        for node in sorted(self.flying):
            s = self.states[node]
            ap = self.autopilots[node]
            if s.reboots != self._reboots.get(node, s.reboots):
                out[node] = "rebooted"
            elif (silent := min(s.age(k) for k in ("HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE"))) \
                    > self.mission.link_timeout_s:
                out[node] = f"link lost ({silent:.1f} s without a message)"
            elif not s.armed:
                out[node] = "disarmed"
            elif s.custom_mode != ap.flight_mode():
                out[node] = f"left {ap.flight_mode_name} (now {ap.mode_name(s.custom_mode)})"
            elif self.pose_age(node) > self.mission.stale_s:
                out[node] = f"pose stale ({self.pose_age(node):.2f} s)"
        return out

    @staticmethod
    def _needs_restart(reason: str) -> bool:
        return reason in ("rebooted", "disarmed") or reason.startswith("left ")

    def _watch_problem(self) -> str | None:
        probs = self.problems()
        if not probs:
            return None
        node, reason = next(iter(probs.items()))
        return f"vehicle {node}: {reason}"

    def _checkpoint(self) -> bool:
        """Called while a formation runs: True when the flight had to pause (and has recovered)."""
        if self.streamer.fault is not None:
            raise MissionError(self.streamer.fault, step=self.state)
        if self.streamer.holding_since is None and not self.problems():
            return False
        self._recover()
        return True

    def _recover(self) -> None:
        if self.streamer.holding_since is None:
            self.streamer.hold("; ".join(f"vehicle {n}: {r}" for n, r in self.problems().items()))
        self.log.pauses += 1
        was = self.state
        self.state = "paused"
        first = self.problems()
        for node, reason in first.items():
            self.log.add(f"vehicle {node}: {reason}: every vehicle holds", node)
        deadline = time.monotonic() + self.mission.recover_timeout_s
        while True:
            if self.streamer.fault is not None:
                raise MissionError(self.streamer.fault, step=was)
            probs = self.problems()
            if not probs:
                break
            for node, reason in probs.items():
                if not self._needs_restart(reason):
                    continue
                if self.mission.on_vehicle_loss == "land":
                    raise MissionError(f"{reason} in flight; on_vehicle_loss = 'land'", node, was)
                self._restart(node, reason)
            if time.monotonic() > deadline:
                node, reason = next(iter(probs.items()))
                raise MissionError(f"{reason}, not recovered in {self.mission.recover_timeout_s:.0f} s", node, was)
            self._sleep(0.1)
        self.log.add("every vehicle back: resuming")
        self.streamer.holding_since = None
        self.state = was

    def _restart(self, node: int, reason: str) -> None:
        s = self.states[node]
        on_ground = not s.armed and (s.lpn is None or -float(s.lpn.z) < 0.15)
        if not on_ground:
            return
        self.log.add(f"vehicle {node}: {reason}, on the ground: running its start again", node)
        self.flying.discard(node)
        self.streamer.set(node, None)
        self.start_vehicles([node])

    # --- formations --------------------------------------------------------------------------
    def fly(self, step: FormationStep) -> None:
        if step.shape == "moving":
            self.fly_moving(step)
            return
        goals = step_goals(step, self.current_positions(), self.nodes, self.gauge, self.mission)
        self._move(goals, step.shape, step.yaw_rad)
        self._hold_for(step.hold_s, goals, step.yaw_rad, step.shape)

    def _hold_for(self, seconds: float, goals: np.ndarray | None = None, yaw: float | None = None,
                  what: str = "the formation") -> None:
        """Hold ``goals`` (already arrived at) for ``seconds``; without goals, hold whatever is
        streamed. A pause holds every vehicle where it is (in the formation, so the clock runs
        on); after it they go back to their slots and arrive again before the hold goes on."""
        if goals is not None:
            self.log.add(f"holding {what} for {seconds:.1f} s")
            self.streamer.set_all({n: constant(goals[k], yaw) for k, n in enumerate(self.nodes)})
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if self._checkpoint() and goals is not None:
                self._back_to(goals, f"the held {what}", yaw)
            self._sleep(0.05)

    def _back_to(self, goals: np.ndarray, what: str, yaw: float | None) -> None:
        """After a pause: every vehicle still within the arrival tolerance of its slot and hovering
        gets its slot again at once and is confirmed there; otherwise the move is flown again."""
        horizontal, vertical = self.arrival_errors(goals)
        near = np.fmax(horizontal, vertical) <= self.mission.arrival_tolerance_m  # NaN: not near
        if near.all() and not self.current_velocities().any():
            self.streamer.set_all({n: constant(goals[k], yaw) for k, n in enumerate(self.nodes)})
            if self._arrive(goals, what, time.monotonic()):
                return
        self._move(goals, what, yaw)
        self.streamer.set_all({n: constant(goals[k], yaw) for k, n in enumerate(self.nodes)})

    def fly_moving(self, step: FormationStep) -> None:
        """A square of ``side_m`` whose centre follows ``waypoints`` at ``speed_ms``.

        The relative frame is fixed by the origin and x-axis nodes, so they must be static
        (anchors on the ground, not vehicles): a formation cannot carry its own frame along.
        The move to its start and its final position are confirmed (arrival); the motion along
        the waypoints keeps its own timing.
        """
        moving = moving_formation(step, self.nodes, self.gauge, self.mission)
        first = assign(self.current_positions(), moving.at(0.0), self.mission.separation_floor_m)
        self._move(first.goals, "the moving formation's start", step.yaw_rad)
        order = first.slot_of
        period = 1.0 / self.mission.stream_hz
        self.log.add(f"moving formation: {moving.length_m:.1f} m in {moving.duration_s:.1f} s")
        t0 = time.monotonic()

        def source(k: int, base: float) -> Callable[[float], Setpoint]:
            def at(now: float) -> Setpoint:
                t = min(now - base, moving.duration_s)
                here, ahead = moving.at(t)[order], moving.at(t + period)[order]
                return Setpoint(here[k], (ahead[k] - here[k]) / period, np.zeros(3), step.yaw_rad)
            return at

        self.streamer.set_all({n: source(k, t0) for k, n in enumerate(self.nodes)})
        while (t := time.monotonic() - t0) <= moving.duration_s:
            if self._checkpoint():
                self._move(moving.at(t)[order], "the moving formation", step.yaw_rad, confirm=False)
                t0 = time.monotonic() - t
                self.streamer.set_all({n: source(k, t0) for k, n in enumerate(self.nodes)})
            self._sleep(0.05)
        final = moving.at(moving.duration_s)[order]
        self.streamer.set_all({n: constant(final[k], step.yaw_rad) for k, n in enumerate(self.nodes)})
        if not self._arrive(final, "the moving formation's end", time.monotonic()):
            self._back_to(final, "the moving formation's end", step.yaw_rad)
        self._hold_for(step.hold_s, final, step.yaw_rad, "moving formation")

    def _move(self, goals: np.ndarray, what: str, yaw: float | None = None, confirm: bool = True) -> None:
        """Fly every vehicle to ``goals`` (N, 3), turning to ``yaw`` (relative frame) unless None;
        ``confirm``: return only once they have arrived (``_arrive``). A pause on the way or
        while waiting re-plans from where the vehicles are then."""
        while True:
            start = self.current_positions()
            headings = {} if yaw is None else {"start_heading": self.current_yaws(),
                                               "goal_heading": np.full(len(self.nodes), yaw)}
            p = plan(start, goals, self.mission.limits, self.current_velocities(), **headings)
            check_plan(p, self.mission.limits, self.mission.separation_floor_m)
            self.log.plans.append((time.monotonic(), p))
            turn = "" if yaw is None else f", turning to yaw {math.degrees(yaw):.0f} deg"
            self.log.add(f"moving to {what}: {p.duration_s:.1f} s, {p.synchronisation} synchronisation, "
                         f"closest pass {p.min_separation_m:.2f} m{turn}")
            t0 = time.monotonic()
            self.streamer.set_all({n: self._plan_source(p, k, t0, yaw is not None) for k, n in enumerate(self.nodes)})
            paused = False
            while time.monotonic() - t0 <= p.duration_s + 1.0 / self.mission.stream_hz:
                if self._checkpoint():
                    paused = True
                    break
                self._sleep(0.02)
            if not paused and (not confirm or self._arrive(goals, what, t0 + p.duration_s)):
                return

    # --- arrival -----------------------------------------------------------------------------
    def arrival_errors(self, goals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per vehicle (N,), metres: the horizontal distance from its published position to its
        goal's x, y and the absolute difference of its LOCAL_POSITION_NED altitude and the goal's
        z; NaN where the data is not fresh (pose or LOCAL_POSITION_NED older than stale_s, the
        node flagged in what the bridge publishes now)."""
        xy = self.published_xy()
        sol = self.bridge.last_solution
        frames = self.bridge.tracker is None or self._published_estimate is None
        horizontal = np.full(len(self.nodes), np.nan)
        vertical = np.full(len(self.nodes), np.nan)
        for k, node in enumerate(self.nodes):
            s = self.states[node]
            if self.pose_age(node) > self.mission.stale_s or not np.isfinite(xy[node]).all() or (
                    frames and sol is not None and not sol.good(node)):
                continue
            horizontal[k] = float(np.hypot(*(xy[node] - goals[k, :2])))
            if s.lpn is not None and s.age("LOCAL_POSITION_NED") <= self.mission.stale_s:
                vertical[k] = abs(-float(s.lpn.z) - float(goals[k, 2]))
        return horizontal, vertical

    def _arrive(self, goals: np.ndarray, what: str, plan_end: float) -> bool:
        """Wait until every vehicle has been within ``arrival_tolerance_m`` of ``goals`` for
        ``arrival_settle_s``: True then, or after the timeout with ``on_arrival_timeout =
        "continue"`` (a warning naming the worst vehicle); a MissionError (all land) after the
        timeout with "land"; False when the flight had to pause meanwhile (the caller moves again)."""
        m = self.mission
        inside_since: dict[int, float] = {}
        deadline = max(plan_end, time.monotonic()) + m.arrival_timeout_s
        was = self.state
        self.state = f"{was}: arriving" if not was.endswith(": arriving") else was
        try:
            while True:
                if self._checkpoint():
                    return False
                now = time.monotonic()
                horizontal, vertical = self.arrival_errors(goals)
                err = np.fmax(horizontal, vertical)
                for k, node in enumerate(self.nodes):
                    if np.isfinite(horizontal[k]) and np.isfinite(vertical[k]) and err[k] <= m.arrival_tolerance_m:
                        inside_since.setdefault(node, now)
                    else:
                        inside_since.pop(node, None)
                settled = len(inside_since) == len(self.nodes) and \
                    now - max(inside_since.values()) >= m.arrival_settle_s
                if settled or now > deadline:
                    worst = int(np.argmax(np.where(np.isfinite(err), err, np.inf)))
                    arrival = Arrival(what, now - plan_end, self.nodes[worst], float(horizontal[worst]),
                                      float(vertical[worst]), settled)
                    self.log.arrivals.append((now, arrival))
                    break
                self._sleep(0.02)
        finally:
            self.state = was
        if arrival.arrived:
            self.log.add(arrival.describe())
            return True
        text = (f"{arrival.describe()}; more than arrival_tolerance_m = {m.arrival_tolerance_m} m after "
                f"arrival_timeout_s = {m.arrival_timeout_s:g} s")
        if m.on_arrival_timeout == "land":
            raise MissionError(f"{text}; on_arrival_timeout = 'land'", arrival.node, self.state)
        self.log.add(f"{text}; on_arrival_timeout = 'continue': going on", arrival.node, logging.WARNING)
        return True

    # --- the ending --------------------------------------------------------------------------
    def land_all(self, why: str) -> None:
        """Land every armed vehicle, wait for the landed state, disarm; poses keep flowing meanwhile."""
        self.state = "landing"
        t = self.mission.timeouts
        nodes = self.airborne()
        self.log.add(f"landing {len(nodes)} vehicles ({why})")
        self.flying.clear()

        def on_ground(n: int) -> bool:
            s = self.states[n]
            return s.landed_state == LANDED if s.landed_state is not None else (
                s.lpn is not None and -float(s.lpn.z) < 0.1)

        def land(n: int) -> None:
            ap = self.autopilots[n]
            s = self.states[n]
            if not on_ground(n):
                self._command(n, ap.land_mode_name, ap.land_command(), lambda: ap.in_land_mode(s.custom_mode),
                              t.mode_s, abortable=False)
                self.streamer.set(n, None)
                self._wait(lambda: on_ground(n) or not s.armed, t.land_s, n, "landing",
                           lambda: f"still at {self._height(n):.2f} m", abortable=False)
                self.log.confirmed.setdefault(n, {})["landed"] = time.monotonic()
                self.log.add(f"vehicle {n}: landed", n)
            self.streamer.set(n, None)
            if s.armed:
                self._command(n, "disarm", Autopilot.arm_command(False), lambda: not s.armed, t.arm_s,
                              abortable=False)
            self.log.confirmed.setdefault(n, {})["disarmed"] = time.monotonic()
            self.log.add(f"vehicle {n}: disarmed", n)

        self._parallel(nodes, land)
        for n in self.nodes:
            self.streamer.set(n, None)

    # --- the report --------------------------------------------------------------------------
    def report(self) -> list[str]:
        """One line per vehicle: its final state and what happened to it; then one per move's
        arrival (how long after its plan, the worst vehicle and its error)."""
        lines = []
        for node in self.nodes:
            s = self.states[node]
            ap = self.autopilots[node]
            done = ", ".join(self.log.confirmed.get(node, {}))
            said = "; ".join(self.log.vehicle_events.get(node, [])[-3:])
            lines.append(f"vehicle {node} (system {s.system_id}, {ap.name}): {'armed' if s.armed else 'disarmed'}, "
                         f"{ap.mode_name(s.custom_mode)}, {self.streamer.sent_total.get(node, 0)} setpoints; "
                         f"confirmed: {done or 'nothing'}" + (f"; last: {said}" if said else ""))
        lines += [f"arrival: {a.describe()}" for _, a in self.log.arrivals]
        return lines

