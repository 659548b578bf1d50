"""Missions: a sequence of formations with hold times, limits, timeouts and an ending,
read from TOML and checked as a whole before any vehicle is commanded.

``check_mission`` plans every formation in turn from where the vehicles are (the first
from their take-off positions at the mission altitude, each next one from the previous
goals) and refuses the mission when any slot, separation, geofence, limit, file or
vehicle count is wrong. It is what ``--check`` runs, and what the flight runs before its
first command.

The relative frame is fixed by the gauge nodes (origin, x axis, +y). When those nodes are
vehicles, every formation is placed so that the origin vehicle's slot is at (0, 0) and the
x-axis vehicle's slot on +x; fixed (ground) gauge nodes leave the slots where they are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from formations import shapes
from formations.assignment import assign
from formations.errors import FormationError
from formations.trajectory import Limits, Plan, check_plan, plan
from uwb2mav.errors import MissionPlanError
from uwb2mav.network import Gauge
from uwb2mav.tomlcheck import Table, check_format, load_toml


@dataclass(frozen=True)
class FormationStep:
    shape: str
    params: dict[str, Any]
    hold_s: float
    yaw_rad: float | None = None
    """Heading every vehicle turns to, relative frame (counter-clockwise from +x); None: yaw
    left to the autopilot."""


@dataclass(frozen=True)
class Timeouts:
    """Seconds each step of a vehicle's start and landing may take before the mission fails."""

    ready_s: float = 20.0
    """localization, telemetry and requested streams from every vehicle"""
    position_s: float = 40.0
    """the autopilot's estimator reports a horizontal position"""
    mode_s: float = 10.0
    arm_s: float = 10.0
    takeoff_s: float = 25.0
    land_s: float = 40.0
    command_s: float = 1.0
    """one command's wait for its COMMAND_ACK (sent up to 3 times)"""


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
    end: str = "land"
    """"land": land at the last formation; "hold": hold it ``end_hold_s`` then land."""
    end_hold_s: float = 0.0
    on_vehicle_loss: str = "land"
    """A vehicle that left the flight mode, disarmed or rebooted: "land" all at once, or
    "resume" after its start sequence (others hold meanwhile, at most ``recover_timeout_s``)."""
    recover_timeout_s: float = 20.0
    arrival_tolerance_m: float = 0.25
    """A move has arrived when every vehicle is this close to its goal (m): horizontally by
    the bridge's published position, vertically by its LOCAL_POSITION_NED altitude. Below
    half the separation floor; a file without it gets 0.25 m or 0.4 x the floor, the smaller."""
    arrival_settle_s: float = 0.5
    """...and has stayed that close, on fresh data, for this long (s); then the hold starts."""
    arrival_timeout_s: float = 15.0
    """Longest wait for the arrival after a move's plan has run out (s)."""
    on_arrival_timeout: str = "land"
    """A vehicle not arrived within ``arrival_timeout_s``: "land" every vehicle (the mission
    fails, naming it), or "continue" with a logged warning naming it and its error."""
    max_offset_m: float = 1.0
    """Largest accepted difference between a vehicle's LOCAL_POSITION_NED and its pose."""
    ceiling_m: float | None = None
    """Highest setpoint altitude allowed (m); None: altitude_m + 1."""
    timeouts: Timeouts = field(default_factory=Timeouts)

    @property
    def ceiling(self) -> float:
        return self.ceiling_m if self.ceiling_m is not None else self.altitude_m + 1.0


SHAPES = {"square": ("side_m",), "rectangle": ("length_m", "width_m"), "line": ("spacing_m",),
          "polygon": ("radius_m",), "grid": ("spacing_m",), "file": ("file",), "moving": ("side_m", "speed_ms")}
MIN_VEHICLES = {"square": 4, "rectangle": 4, "moving": 4, "polygon": 3, "line": 1, "grid": 1, "file": 1}


def _point(t: Table, key: str, value: Any) -> tuple[float, float]:
    if not (isinstance(value, list) and len(value) == 2 and all(isinstance(c, (int, float)) for c in value)
            and all(math.isfinite(c) for c in value)):
        raise t.error(key, "[x, y] in metres, finite numbers")
    return float(value[0]), float(value[1])


def load_mission(path: str | Path) -> Mission:
    """Read a mission file::

        format = "uwb2mav-mission"
        version = 1
        altitude_m = 2.0
        separation_floor_m = 0.8
        end = "land"            # or "hold" (end_hold_s seconds at the last formation, then land)
        on_vehicle_loss = "land"  # or "resume" (after that vehicle's start sequence)
        arrival_tolerance_m = 0.25  # a move has arrived: every vehicle this close to its slot,
        arrival_settle_s = 0.5      # for this long; then the formation's hold_s starts
        arrival_timeout_s = 15.0    # after the move's plan ran out; then on_arrival_timeout:
        on_arrival_timeout = "land" # land every vehicle (the mission fails), or "continue"
        [limits]
        max_speed_ms = 1.0
        [timeouts]              # seconds: ready_s, position_s, mode_s, arm_s, takeoff_s, land_s
        position_s = 40.0
        [[formations]]
        shape = "square"      # rectangle (length_m, width_m), line/grid (spacing_m), polygon (radius_m), file
        side_m = 3.0
        centre = [1.5, 1.5]
        heading_deg = 0.0
        yaw_deg = 90.0        # optional: every vehicle faces +y; without it yaw is left alone
        hold_s = 5.0          # seconds in the formation, counted from its arrival

    Every move (each formation, a moving formation's start and its end) is flown as a
    planned trajectory and then confirmed: the hold's clock starts only once every vehicle
    is within ``arrival_tolerance_m`` of its slot, horizontally by the bridge's published
    position (what the vehicles are told, not the setpoint) and vertically by its altitude,
    and has stayed there ``arrival_settle_s`` on fresh data (pose and LOCAL_POSITION_NED
    newer than ``stale_s``). A pause during a hold (a vehicle lost) holds every vehicle where
    it is and the hold's clock runs on; after it every vehicle goes back to its slot (at once
    when it is still within the tolerance, else by a new move) and is confirmed there again.
    A vehicle still out after ``arrival_timeout_s`` has not followed its plan (too weak for
    the wind, a failing motor, an estimate that disagrees with the bridge); every separation
    the mission was checked for assumes the vehicles follow their plans, so by default
    (``on_arrival_timeout = "land"``) the mission fails there and every vehicle lands where it
    is, the error naming the vehicle and how far out it is. ``"continue"`` logs that as a
    warning and flies on (the next move is planned from where the vehicles really are): for
    shows where a ragged formation is acceptable.
    """
    path = Path(path)
    root = Table(load_toml(path), str(path))
    check_format(root, "uwb2mav-mission", (1,))
    lt = root.table("limits", optional=True)
    defaults = Limits()
    limits = Limits(**{name: lt.float(name, getattr(defaults, name), lo=1e-6) for name in vars(defaults)})
    lt.reject_unknown()
    tt = root.table("timeouts", optional=True)
    tdefaults = Timeouts()
    timeouts = Timeouts(**{name: tt.float(name, getattr(tdefaults, name), lo=0.1, hi=600.0)
                           for name in vars(tdefaults)})
    tt.reject_unknown()
    steps = []
    for ft in root.tables("formations"):
        shape = ft.str("shape", choices=tuple(SHAPES))
        params: dict[str, Any] = {}
        for key in SHAPES[shape]:
            if key == "file":
                file = path.parent / ft.str(key)
                if not file.is_file():
                    raise ft.error(key, f"an existing slots file ({file} not found)")
                params[key] = str(file)
            else:
                params[key] = ft.float(key, lo=0.0)
        params["centre"] = _point(ft, "centre", ft.raw("centre", [0.0, 0.0]))
        if shape == "moving":
            waypoints = ft.raw("waypoints")
            if not (isinstance(waypoints, list) and len(waypoints) >= 2):
                raise ft.error("waypoints", "a list of at least two [x, y] points in metres")
            params["waypoints"] = [list(_point(ft, "waypoints", w)) for w in waypoints]
        params["heading_rad"] = math.radians(ft.float("heading_deg", 0.0))
        yaw_deg = ft.float("yaw_deg", None, lo=-360.0, hi=360.0)
        steps.append(FormationStep(shape, params, ft.float("hold_s", 3.0, lo=0.0),
                                   None if yaw_deg is None else math.radians(yaw_deg)))
        ft.reject_unknown()
    altitude = root.float("altitude_m", 2.0, lo=0.3, hi=100.0)
    floor = root.float("separation_floor_m", 0.8, lo=0.1)
    mission = Mission(tuple(steps), altitude, floor,
                      root.float("stream_hz", 20.0, lo=10.0, hi=50.0), root.float("geofence_radius_m", 30.0, lo=1.0),
                      limits, end=root.str("end", "land", choices=("land", "hold")),
                      end_hold_s=root.float("end_hold_s", 0.0, lo=0.0, hi=3600.0),
                      on_vehicle_loss=root.str("on_vehicle_loss", "land", choices=("land", "resume")),
                      recover_timeout_s=root.float("recover_timeout_s", 20.0, lo=1.0, hi=600.0),
                      arrival_tolerance_m=root.float("arrival_tolerance_m", min(0.25, 0.4 * floor), lo=0.05,
                                                      hi=2.0),
                      arrival_settle_s=root.float("arrival_settle_s", 0.5, lo=0.0, hi=30.0),
                      arrival_timeout_s=root.float("arrival_timeout_s", 15.0, lo=1.0, hi=600.0),
                      on_arrival_timeout=root.str("on_arrival_timeout", "land", choices=("land", "continue")),
                      max_offset_m=root.float("max_offset_m", 1.0, lo=0.05),
                      ceiling_m=root.float("ceiling_m", None, lo=altitude), timeouts=timeouts)
    root.reject_unknown()
    if mission.arrival_tolerance_m >= mission.separation_floor_m / 2:
        raise root.error("arrival_tolerance_m", f"a number below half of separation_floor_m "
                         f"({mission.separation_floor_m / 2:g} m), got {mission.arrival_tolerance_m}")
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


def frame_anchored(slots: np.ndarray, slot_of: np.ndarray, nodes: list[int], gauge: Gauge) -> np.ndarray:
    """``slots`` moved (and turned) so that vehicles that fix the frame sit where the frame puts
    them: the origin vehicle at (0, 0), the x-axis vehicle on +x. ``slot_of[k]`` is the slot of
    vehicle ``nodes[k]``."""
    k0 = nodes.index(gauge.origin) if gauge.origin in nodes else None
    k1 = nodes.index(gauge.x_axis) if gauge.x_axis in nodes else None
    if k0 is not None and k1 is not None:
        return shapes.anchored(slots, int(slot_of[k0]), int(slot_of[k1]))
    out = np.array(slots, dtype=float)
    if k0 is not None:
        out[:, :2] -= out[int(slot_of[k0]), :2]
    elif k1 is not None:
        x, y = out[int(slot_of[k1]), :2]
        if math.hypot(x, y) < 1e-6:
            raise FormationError(f"node {gauge.x_axis} fixes the x axis and cannot fly to the origin")
        ang = -math.atan2(y, x)
        c, s = math.cos(ang), math.sin(ang)
        out[:, :2] = out[:, :2] @ np.array([[c, s], [-s, c]])
    return out


def step_goals(step: FormationStep, start: np.ndarray, nodes: list[int], gauge: Gauge, mission: Mission) -> np.ndarray:
    """(N, 3) goals of ``step`` for vehicles ``nodes`` starting at ``start`` (N, 3)."""
    n = len(nodes)
    need = MIN_VEHICLES.get(step.shape, 1)
    if n < need:
        raise FormationError(f"a {step.shape} needs at least {need} vehicles, the mission has {n}")
    slots = formation_slots(step, n, mission.altitude_m, mission.separation_floor_m)
    first = assign(start, slots, mission.separation_floor_m)
    anchored = frame_anchored(slots, first.slot_of, nodes, gauge)
    fixed = {k: int(first.slot_of[k]) for k, node in enumerate(nodes) if node in (gauge.origin, gauge.x_axis)}
    goals = assign(start, anchored, mission.separation_floor_m, fixed).goals
    check_goals(goals, nodes, gauge, mission, step.shape)
    return goals


def check_goals(goals: np.ndarray, nodes: list[int], gauge: Gauge, mission: Mission, what: str) -> None:
    if not np.isfinite(goals).all():
        raise FormationError(f"{what}: slots must be finite numbers")
    far = np.linalg.norm(goals[:, :2], axis=1)
    if far.max() > mission.geofence_radius_m:
        k = int(np.argmax(far))
        raise FormationError(f"{what}: vehicle {nodes[k]}'s slot lies {far[k]:.1f} m out, outside the "
                             f"{mission.geofence_radius_m} m geofence")
    if goals[:, 2].max() > mission.ceiling + 1e-9:
        raise FormationError(f"{what}: a slot lies above the {mission.ceiling:.1f} m ceiling")
    if gauge.positive_y in nodes:
        k = nodes.index(gauge.positive_y)
        if goals[k, 1] <= 0.1:
            raise FormationError(f"{what}: node {gauge.positive_y} fixes the frame's +y side and its slot is at "
                                 f"y = {goals[k, 1]:.2f} m; it must stay above y = 0.1 m")


@dataclass
class CheckedStep:
    step: FormationStep
    goals: np.ndarray
    plan: Plan | None


def check_mission(mission: Mission, nodes: list[int], gauge: Gauge, start_xy: np.ndarray) -> list[CheckedStep]:
    """Plan the whole mission for vehicles ``nodes`` at ``start_xy`` (N, 2, relative frame);
    raise MissionPlanError naming the formation and what is wrong."""
    start_xy = np.asarray(start_xy, dtype=float)
    if not np.isfinite(start_xy).all():
        bad = [nodes[k] for k in range(len(nodes)) if not np.isfinite(start_xy[k]).all()]
        raise MissionPlanError(f"vehicles {bad} are not located, so the mission cannot be checked")
    if not mission.steps:
        raise MissionPlanError("the mission has no formations")
    here = np.c_[start_xy, np.full(len(nodes), mission.altitude_m)]
    out: list[CheckedStep] = []
    for i, step in enumerate(mission.steps, 1):
        what = f"formation {i} ({step.shape})"
        try:
            if step.shape == "moving":
                goals, p = _check_moving(step, here, nodes, gauge, mission)
            else:
                goals = step_goals(step, here, nodes, gauge, mission)
                p = plan(here, goals, mission.limits)
                check_plan(p, mission.limits, mission.separation_floor_m)
        except FormationError as exc:
            raise MissionPlanError(f"{what}: {exc}") from None
        out.append(CheckedStep(step, goals, p))
        here = goals
    return out


def _check_moving(step: FormationStep, here: np.ndarray, nodes: list[int], gauge: Gauge,
                  mission: Mission) -> tuple[np.ndarray, Plan]:
    from formations.moving import MovingFormation

    moving = moving_formation(step, nodes, gauge, mission)
    first = assign(here, moving.at(0.0), mission.separation_floor_m)
    p = plan(here, first.goals, mission.limits)
    check_plan(p, mission.limits, mission.separation_floor_m)
    assert isinstance(moving, MovingFormation)
    for t in np.arange(0.0, moving.duration_s + 0.1, 0.1):
        check_goals(moving.at(float(t)), nodes, gauge, mission, "the moving formation")
    return moving.at(moving.duration_s)[first.slot_of], p


def moving_formation(step: FormationStep, nodes: list[int], gauge: Gauge, mission: Mission) -> Any:
    """The MovingFormation of a "moving" step; refused when vehicles fix the frame."""
    from formations.moving import MovingFormation

    gauge_vehicles = {gauge.origin, gauge.x_axis} & set(nodes)
    if gauge_vehicles:
        raise FormationError(f"a moving formation needs a frame fixed by static nodes; node(s) "
                             f"{sorted(gauge_vehicles)} fix the frame and are vehicles")
    if len(nodes) < MIN_VEHICLES["moving"]:
        raise FormationError(f"a moving formation needs at least 4 vehicles, the mission has {len(nodes)}")
    p = step.params
    local = shapes.square(len(nodes), p["side_m"], altitude_m=mission.altitude_m,
                          min_separation_m=mission.separation_floor_m)
    return MovingFormation(local, np.asarray(p["waypoints"], dtype=float), p["speed_ms"], mission.limits,
                           mission.altitude_m)
