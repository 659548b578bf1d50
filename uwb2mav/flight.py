"""Formation flight on top of the bridge: missions, the autopilot sequences, setpoint streaming.

A mission (TOML) is a sequence of formations with hold times and limits. The runner takes
off (ArduPilot: GUIDED, arm, takeoff; PX4: stream setpoints, OFFBOARD, arm), then for each
formation assigns vehicles to slots, plans one synchronised ruckig move, streams
SET_POSITION_TARGET_LOCAL_NED (frame LOCAL_NED, type_mask 3072: position, velocity and
acceleration; 2048 with yaw when the formation sets ``yaw_deg``, turned on its own ruckig
instance) to each vehicle on its own link, and keeps sending the final setpoint while it
holds. Setpoints are converted with the bridge's NED conversion and corrected for any
offset between the bridge's pose and the vehicle's own LOCAL_POSITION_NED.

Safety: every plan is checked (separation floor along the whole move, speed and
acceleration limits, geofence) before anything is sent. When a vehicle's localization goes
stale or its link drops, every vehicle holds (setpoint at its current position, zero
velocity) and the mission pauses; it re-plans from where the vehicles are once all recover.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from formations import shapes
from formations.assignment import assign
from formations.errors import FormationError
from formations.trajectory import Limits, Plan, check_plan, plan
from uwb2mav.bridge import Bridge
from uwb2mav.mavlink.mav import mavlink
from uwb2mav.mavlink.ned import ned_to_relative, relative_to_ned, yaw_from_ned, yaw_to_ned
from uwb2mav.tomlcheck import Table, check_format, load_toml

log = logging.getLogger(__name__)

MASK_POS_VEL_ACC = 3072
MASK_POS_VEL_ACC_YAW = 2048
HOVER_SPEED_MS = 0.1
"""Telemetry speeds below this are hover jitter: the move starts from rest (Phase synchronisation)."""
COPTER_GUIDED = 4
PX4_OFFBOARD = 6


@dataclass(frozen=True)
class FormationStep:
    shape: str
    params: dict[str, Any]
    hold_s: float
    yaw_rad: float | None = None
    """Heading every vehicle turns to, relative frame (counter-clockwise from +x); None: yaw
    left to the autopilot."""


@dataclass(frozen=True)
class Mission:
    steps: tuple[FormationStep, ...]
    altitude_m: float = 2.0
    separation_floor_m: float = 0.8
    stream_hz: float = 20.0
    geofence_radius_m: float = 30.0
    limits: Limits = field(default_factory=Limits)
    stale_s: float = 0.35
    link_timeout_s: float = 1.5


SHAPES = {"square": ("side_m",), "rectangle": ("length_m", "width_m"), "line": ("spacing_m",),
          "polygon": ("radius_m",), "grid": ("spacing_m",), "file": ("file",), "moving": ("side_m", "speed_ms")}


def load_mission(path: str | Path) -> Mission:
    """Read a mission file::

        format = "uwb2mav-mission"
        version = 1
        altitude_m = 2.0
        separation_floor_m = 0.8
        [limits]
        max_speed_ms = 1.0
        [[formations]]
        shape = "square"      # rectangle (length_m, width_m), line/grid (spacing_m), polygon (radius_m), file
        side_m = 3.0
        centre = [1.5, 1.5]
        heading_deg = 0.0
        yaw_deg = 90.0        # optional: every vehicle faces +y; without it yaw is left alone
        hold_s = 5.0
    """
    path = Path(path)
    root = Table(load_toml(path), str(path))
    check_format(root, "uwb2mav-mission", (1,))
    lt = root.table("limits", optional=True)
    defaults = Limits()
    limits = Limits(**{name: lt.float(name, getattr(defaults, name), lo=1e-6) for name in vars(defaults)})
    lt.reject_unknown()
    steps = []
    for ft in root.tables("formations"):
        shape = ft.str("shape", choices=tuple(SHAPES))
        params: dict[str, Any] = {}
        for key in SHAPES[shape]:
            params[key] = str(path.parent / ft.str(key)) if key == "file" else ft.float(key, lo=0.0)
        centre = ft.raw("centre", [0.0, 0.0])
        if not (isinstance(centre, list) and len(centre) == 2 and all(isinstance(c, (int, float)) for c in centre)):
            raise ft.error("centre", "[x, y] in metres")
        params["centre"] = (float(centre[0]), float(centre[1]))
        if shape == "moving":
            waypoints = ft.raw("waypoints")
            if not (isinstance(waypoints, list) and len(waypoints) >= 2
                    and all(isinstance(w, list) and len(w) == 2 for w in waypoints)):
                raise ft.error("waypoints", "a list of at least two [x, y] points in metres")
            params["waypoints"] = waypoints
        params["heading_rad"] = math.radians(ft.float("heading_deg", 0.0))
        yaw_deg = ft.float("yaw_deg", None, lo=-360.0, hi=360.0)
        steps.append(FormationStep(shape, params, ft.float("hold_s", 3.0, lo=0.0),
                                   None if yaw_deg is None else math.radians(yaw_deg)))
        ft.reject_unknown()
    mission = Mission(tuple(steps), root.float("altitude_m", 2.0, lo=0.3, hi=100.0),
                      root.float("separation_floor_m", 0.8, lo=0.1), root.float("stream_hz", 20.0, lo=10.0, hi=50.0),
                      root.float("geofence_radius_m", 30.0, lo=1.0), limits)
    root.reject_unknown()
    if not steps:
        raise root.error("formations", "at least one [[formations]] entry")
    return mission


def formation_slots(step: FormationStep, n: int, altitude_m: float, min_separation_m: float) -> np.ndarray:
    p = dict(step.params)
    common = {"centre": p.pop("centre"), "heading_rad": p.pop("heading_rad"), "altitude_m": altitude_m,
              "min_separation_m": min_separation_m}
    if step.shape == "file":
        return shapes.slots_from_file(p["file"], n, min_separation_m)
    return getattr(shapes, step.shape)(n, *p.values(), **common)  # type: ignore[no-any-return]


@dataclass
class FlightLog:
    """What the runner did, for tests and summaries (times in seconds, monotonic)."""

    events: list[tuple[float, str]] = field(default_factory=list)
    plans: list[tuple[float, Plan]] = field(default_factory=list)
    setpoints_sent: int = 0
    pauses: int = 0

    def add(self, what: str) -> None:
        self.events.append((time.monotonic(), what))
        log.info("flight: %s", what)


class FormationFlight:
    """Flies ``mission`` with the vehicles of ``bridge``; ``start`` runs it on its own thread."""

    def __init__(self, bridge: Bridge, mission: Mission) -> None:
        self.bridge = bridge
        self.mission = mission
        self.config = bridge.config
        self.nodes = [v.node for v in self.config.vehicles]
        self.gauge = self.config.network.gauge
        self.log = FlightLog()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="flight", daemon=True)
        self._last_good: dict[int, float] = {}
        self._last_pose_ned: dict[int, np.ndarray] = {}
        self.state = "idle"
        self.done = threading.Event()
        self.error: Exception | None = None
        bridge.listeners.append(self._on_solution)

    # --- inputs ------------------------------------------------------------------------------
    def _on_solution(self, _frame: Any, solution: Any) -> None:
        now = time.monotonic()
        for node in self.nodes:
            if solution.success and solution.good(node):
                self._last_good[node] = now
                n, e, _ = relative_to_ned(solution.positions[node], 0.0, self.config.heading_rad)
                self._last_pose_ned[node] = np.array([n, e])

    def _vehicle(self, node: int) -> Any:
        return next(v for v in self.config.vehicles if v.node == node)

    def _lpn(self, node: int) -> Any:
        v = self._vehicle(node)
        return self.bridge.vehicle_links[node].latest(v.system_id, "LOCAL_POSITION_NED")

    def healthy(self) -> bool:
        now = time.monotonic()
        for node in self.nodes:
            link = self.bridge.vehicle_links[node]
            if now - self._last_good.get(node, -math.inf) > self.mission.stale_s:
                return False
            if now - link.stats.last_rx > self.mission.link_timeout_s:
                return False
        return True

    def current_positions(self) -> np.ndarray:
        """(N, 3) vehicles in the relative frame (x, y from localization, z from the vehicle)."""
        sol = self.bridge.last_solution
        out = []
        for node in self.nodes:
            lpn = self._lpn(node)
            z = -float(lpn.z) if lpn is not None else 0.0
            xy = sol.positions[node] if sol is not None else np.full(2, np.nan)
            out.append([xy[0], xy[1], z])
        return np.array(out)

    def current_yaws(self) -> np.ndarray:
        """(N,) vehicle headings in the relative frame (radians, counter-clockwise from +x), from
        their ATTITUDE."""
        out = []
        for node in self.nodes:
            att = self.bridge.vehicle_links[node].latest(self._vehicle(node).system_id, "ATTITUDE")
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
    def _offset(self, node: int) -> np.ndarray:
        """Vehicle LOCAL_POSITION_NED minus the bridge's last pose for it (north, east)."""
        lpn, pose = self._lpn(node), self._last_pose_ned.get(node)
        if lpn is None or pose is None:
            return np.zeros(2)
        return np.array([lpn.x, lpn.y]) - pose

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

    def command(self, node: int, command: int, *params: float) -> None:
        v = self._vehicle(node)
        p = list(params) + [0.0] * (7 - len(params))
        link = self.bridge.vehicle_links[node]
        link.send(link.mav.command_long_encode(v.system_id, 1, command, 0, *p))

    def hold_all(self) -> None:
        for k, node in enumerate(self.nodes):
            pos = self.current_positions()[k]
            if np.isfinite(pos).all():
                self.send_setpoint(node, pos, np.zeros(3), np.zeros(3))

    # --- the sequence ------------------------------------------------------------------------
    def start(self) -> FormationFlight:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=3.0)

    def _sleep(self, seconds: float) -> bool:
        return not self._stop.wait(seconds)

    def _wait(self, condition: Any, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline:
                raise FormationError(f"timed out waiting for {what}")
            if not self._sleep(0.05):
                raise FormationError("stopped")

    def _run(self) -> None:
        try:
            self._wait(self.healthy, 15.0, "localization and telemetry from every vehicle")
            self.takeoff()
            for step in self.mission.steps:
                self.fly(step)
            self.state = "done"
            self.log.add("mission complete")
        except FormationError as exc:
            self.error = exc
            self.state = "failed"
            self.log.add(f"mission stopped: {exc}")
            self.hold_all()
        finally:
            self.done.set()

    def takeoff(self) -> None:
        self.state = "takeoff"
        alt = self.mission.altitude_m
        period = 1.0 / self.mission.stream_hz
        profiles = {self._vehicle(n).profile for n in self.nodes}
        if profiles == {"px4"}:
            start = self.current_positions()
            target = start.copy()
            target[:, 2] = alt
            for _ in range(int(self.mission.stream_hz)):  # > 2 Hz for a second before OFFBOARD
                for k, node in enumerate(self.nodes):
                    self.send_setpoint(node, start[k], np.zeros(3), np.zeros(3))
                self._sleep(period)
            for node in self.nodes:
                self.command(node, mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_OFFBOARD)
                self.command(node, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            self.log.add("PX4: OFFBOARD and armed")
            self._move(target, "takeoff")
            self._settle()
            return
        for node in self.nodes:
            self.command(node, mavlink.MAV_CMD_DO_SET_MODE, 1, COPTER_GUIDED)
        self._sleep(0.2)
        for node in self.nodes:
            self.command(node, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self._sleep(0.2)
        for node in self.nodes:
            self.command(node, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt)
        self.log.add("ArduPilot: GUIDED, armed, takeoff")
        self._wait(lambda: np.all(np.abs(self.current_positions()[:, 2] - alt) < 0.15), 20.0, "takeoff altitude")
        self._settle()

    def _settle(self) -> None:
        """Wait (up to 5 s) until every vehicle hovers, so the next move starts from rest."""
        try:
            self._wait(lambda: not self.current_velocities().any(), 5.0, "vehicles to settle")
        except FormationError:
            self.log.add("vehicles still moving; the next move starts from their velocities")

    def fly(self, step: FormationStep) -> None:
        if step.shape == "moving":
            self.fly_moving(step)
            return
        slots = formation_slots(step, len(self.nodes), self.mission.altitude_m, self.mission.separation_floor_m)
        if np.linalg.norm(slots[:, :2], axis=1).max() > self.mission.geofence_radius_m:
            raise FormationError(f"{step.shape}: a slot lies outside the {self.mission.geofence_radius_m} m geofence")
        start = self.current_positions()
        first = assign(start, slots, self.mission.separation_floor_m)
        k0, k1 = self.nodes.index(self.gauge.origin), self.nodes.index(self.gauge.x_axis)
        anchored = shapes.anchored(slots, int(first.slot_of[k0]), int(first.slot_of[k1]))
        fixed = {k0: int(first.slot_of[k0]), k1: int(first.slot_of[k1])}
        result = assign(start, anchored, self.mission.separation_floor_m, fixed)
        self._move(result.goals, step.shape, step.yaw_rad)
        self.state = "hold"
        self.log.add(f"holding {step.shape} for {step.hold_s:.1f} s")
        self._stream_final(result.goals, step.hold_s, step.yaw_rad)

    def fly_moving(self, step: FormationStep) -> None:
        """A square of ``side_m`` whose centre follows ``waypoints`` at ``speed_ms``.

        The relative frame is fixed by the origin and x-axis nodes, so they must be static
        (anchors on the ground, not vehicles): a formation cannot carry its own frame along.
        """
        from formations.moving import MovingFormation

        gauge_vehicles = {self.gauge.origin, self.gauge.x_axis} & set(self.nodes)
        if gauge_vehicles:
            raise FormationError(f"a moving formation needs a frame fixed by static nodes; node(s) "
                                 f"{sorted(gauge_vehicles)} fix the frame and are vehicles")
        p = step.params
        local = shapes.square(len(self.nodes), p["side_m"], altitude_m=self.mission.altitude_m,
                              min_separation_m=self.mission.separation_floor_m)
        moving = MovingFormation(local, np.asarray(p["waypoints"], dtype=float), p["speed_ms"], self.mission.limits,
                                 self.mission.altitude_m)
        start = moving.at(0.0)
        first = assign(self.current_positions(), start, self.mission.separation_floor_m)
        self._move(first.goals, "the moving formation's start", step.yaw_rad)
        order = first.slot_of
        period = 1.0 / self.mission.stream_hz
        self.state = "move"
        self.log.add(f"moving formation: {moving.length_m:.1f} m in {moving.duration_s:.1f} s")
        t0 = time.monotonic()
        while (t := time.monotonic() - t0) <= moving.duration_s:
            if not self.healthy():
                self._pause(step.yaw_rad is not None)
                t0 = time.monotonic() - t
            now, ahead = moving.at(t)[order], moving.at(t + period)[order]
            vel = (ahead - now) / period
            for k, node in enumerate(self.nodes):
                self.send_setpoint(node, now[k], vel[k], np.zeros(3), step.yaw_rad)
            if not self._sleep(period):
                raise FormationError("stopped")
        self._stream_final(moving.at(moving.duration_s)[order], step.hold_s, step.yaw_rad)

    def _move(self, goals: np.ndarray, what: str, yaw: float | None = None) -> None:
        """Fly every vehicle to ``goals`` (N, 3), turning to ``yaw`` (relative frame) unless None."""
        period = 1.0 / self.mission.stream_hz
        while True:
            start = self.current_positions()
            headings = {} if yaw is None else {"start_heading": self.current_yaws(),
                                               "goal_heading": np.full(len(self.nodes), yaw)}
            p = plan(start, goals, self.mission.limits, self.current_velocities(), **headings)
            check_plan(p, self.mission.limits, self.mission.separation_floor_m)
            self.log.plans.append((time.monotonic(), p))
            self.state = "move"
            turn = "" if yaw is None else f", turning to yaw {math.degrees(yaw):.0f} deg"
            self.log.add(f"moving to {what}: {p.duration_s:.1f} s, {p.synchronisation} synchronisation, "
                         f"closest pass {p.min_separation_m:.2f} m{turn}")
            t0 = time.monotonic()
            paused = False
            while (t := time.monotonic() - t0) <= p.duration_s + period:
                if not self.healthy():
                    paused = True
                    break
                pos, vel, acc = p.at(t)
                yaws = p.heading_at(t)
                for k, node in enumerate(self.nodes):
                    self.send_setpoint(node, pos[k], vel[k], acc[k], None if yaws is None else float(yaws[k]))
                if not self._sleep(period):
                    raise FormationError("stopped")
            if not paused:
                return
            self._pause(yaw is not None)

    def _pause(self, hold_yaw: bool = False) -> None:
        """Hold every vehicle where it is (and, with ``hold_yaw``, on its heading) until the inputs recover."""
        self.state = "paused"
        self.log.pauses += 1
        self.log.add("inputs stale or a link down: holding")
        period = 1.0 / self.mission.stream_hz
        hold = self.current_positions()
        yaws = self.current_yaws() if hold_yaw else None
        while not self.healthy():
            for k, node in enumerate(self.nodes):
                lpn = self._lpn(node)
                if lpn is not None:
                    off = self._offset(node)
                    x, y, _ = ned_to_relative(lpn.x - off[0], lpn.y - off[1], lpn.z, self.config.heading_rad)
                    hold[k, :2] = (x, y) if np.isfinite([x, y]).all() else hold[k, :2]
                if np.isfinite(hold[k]).all():
                    self.send_setpoint(node, hold[k], np.zeros(3), np.zeros(3),
                                       None if yaws is None else float(yaws[k]))
            if not self._sleep(period):
                raise FormationError("stopped")
        self.log.add("inputs recovered: resuming")

    def _stream_final(self, goals: np.ndarray, seconds: float, yaw: float | None = None) -> None:
        period = 1.0 / self.mission.stream_hz
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if not self.healthy():
                self._pause(yaw is not None)
                self._move(goals, "the held formation", yaw)
                continue
            for k, node in enumerate(self.nodes):
                self.send_setpoint(node, goals[k], np.zeros(3), np.zeros(3), yaw)
            if not self._sleep(period):
                raise FormationError("stopped")
