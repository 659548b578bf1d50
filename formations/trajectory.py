"""Synchronised jerk-limited trajectories for every vehicle at once, with ruckig.

One Ruckig instance over the x, y, z of all vehicles (3N degrees of freedom) with Phase
synchronisation: every vehicle moves on a straight line, all share one progress profile and
arrive together. When Phase is impossible (a moving start) Time synchronisation is used
instead, and ``Plan.synchronisation`` says so. Heading is a separate instance so that a slow
yaw cannot stretch the translation.

Per-axis limits are not a speed limit: a vehicle moving diagonally with 2 m/s per axis
flies at 2.8 m/s. The horizontal limits are therefore split along each vehicle's direction
of travel, v_x = V |cos a|, v_y = V |sin a| (likewise acceleration and jerk), so that on its
straight line the horizontal speed never exceeds V.

ruckig's traps are guarded: whole lists are assigned to its vectors (element assignment is
silently ignored), lengths are checked before calling it, residual velocities and
accelerations below 1e-9 are zeroed before planning (its "error in step 2"), and its
exceptions become FormationError.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Synchronization, Trajectory

from .assignment import min_separation_shared_progress
from .errors import FormationError

RESIDUAL = 1e-9
MIN_LIMIT = 1e-3
"""ruckig needs positive limits; an axis without motion gets this much."""


@dataclass(frozen=True)
class Limits:
    max_speed_ms: float = 1.5
    """Horizontal speed along the path."""
    max_accel_ms2: float = 1.0
    max_jerk_ms3: float = 2.0
    max_climb_ms: float = 1.0
    max_vert_accel_ms2: float = 1.0
    max_vert_jerk_ms3: float = 2.0
    max_yaw_rate: float = math.radians(45)
    max_yaw_accel: float = math.radians(90)
    max_yaw_jerk: float = math.radians(180)

    def check(self) -> None:
        for name, value in vars(self).items():
            if not (math.isfinite(value) and value > 0):
                raise FormationError(f"limit {name}: a positive finite number, got {value}")


def _vector(values: np.ndarray | list[float], n: int, what: str) -> list[float]:
    out = [float(v) for v in np.asarray(values, dtype=float).reshape(-1)]
    if len(out) != n:
        raise FormationError(f"{what}: {n} values expected, got {len(out)}")
    if not all(math.isfinite(v) for v in out):
        raise FormationError(f"{what}: finite values expected")
    return out


def _clean(values: np.ndarray) -> np.ndarray:
    out = np.array(values, dtype=float)
    out[np.abs(out) < RESIDUAL] = 0.0
    return out


@dataclass
class Plan:
    """Trajectories of N vehicles (relative frame, metres, z up) and their headings."""

    trajectory: Trajectory
    heading: Trajectory | None
    n_vehicles: int
    start: np.ndarray
    goal: np.ndarray
    synchronisation: str
    """'phase' (straight lines, shared progress) or 'time' (fallback)."""
    min_separation_m: float
    """Exact for phase, sampled at 20 ms otherwise."""

    @property
    def duration_s(self) -> float:
        d = self.trajectory.duration
        return max(d, self.heading.duration) if self.heading is not None else d

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, acceleration), each (N, 3), at ``t`` seconds (clamped to the plan)."""
        t = min(max(t, 0.0), self.trajectory.duration)
        p, v, a = self.trajectory.at_time(t)
        shape = (self.n_vehicles, 3)
        return np.reshape(p, shape), np.reshape(v, shape), np.reshape(a, shape)

    def heading_at(self, t: float) -> np.ndarray | None:
        if self.heading is None:
            return None
        p, _, _ = self.heading.at_time(min(max(t, 0.0), self.heading.duration))
        return np.asarray(p)


def plan(start: np.ndarray, goal: np.ndarray, limits: Limits, start_velocity: np.ndarray | None = None,
         start_acceleration: np.ndarray | None = None, start_heading: np.ndarray | None = None,
         goal_heading: np.ndarray | None = None) -> Plan:
    """Plan every vehicle from ``start`` to ``goal`` (N, 3) within ``limits``."""
    limits.check()
    start, goal = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
    if start.shape != goal.shape or start.ndim != 2 or start.shape[1] != 3:
        raise FormationError(f"start and goal must both be (N, 3), got {start.shape} and {goal.shape}")
    n = len(start)
    dofs = 3 * n
    vel = _clean(start_velocity if start_velocity is not None else np.zeros_like(start))
    acc = _clean(start_acceleration if start_acceleration is not None else np.zeros_like(start))
    delta = goal - start
    horizontal = np.linalg.norm(delta[:, :2], axis=1)
    cosines = np.where(horizontal[:, None] > 1e-9, np.abs(delta[:, :2]) / np.maximum(horizontal, 1e-9)[:, None],
                       math.sqrt(0.5))
    # an axis already moving faster than its share keeps room to brake from where it is
    vmax = np.maximum(np.c_[np.maximum(limits.max_speed_ms * cosines, MIN_LIMIT), np.full(n, limits.max_climb_ms)],
                      1.01 * np.abs(vel))
    amax = np.maximum(np.c_[np.maximum(limits.max_accel_ms2 * cosines, MIN_LIMIT),
                            np.full(n, limits.max_vert_accel_ms2)], 1.01 * np.abs(acc))
    jmax = np.c_[np.maximum(limits.max_jerk_ms3 * cosines, MIN_LIMIT), np.full(n, limits.max_vert_jerk_ms3)]
    moving = bool(np.any(vel) or np.any(acc))
    inp = InputParameter(dofs)
    inp.current_position = _vector(start, dofs, "start")
    inp.current_velocity = _vector(vel, dofs, "start velocity")
    inp.current_acceleration = _vector(acc, dofs, "start acceleration")
    inp.target_position = _vector(goal, dofs, "goal")
    inp.target_velocity = [0.0] * dofs
    inp.target_acceleration = [0.0] * dofs
    inp.max_velocity = _vector(vmax, dofs, "velocity limits")
    inp.max_acceleration = _vector(amax, dofs, "acceleration limits")
    inp.max_jerk = _vector(jmax, dofs, "jerk limits")
    traj = Trajectory(dofs)
    sync = "time" if moving else "phase"
    inp.synchronization = Synchronization.Time if moving else Synchronization.Phase
    result = _calculate(Ruckig(dofs), inp, traj)
    if sync == "phase" and result != Result.Working:
        inp.synchronization = Synchronization.Time
        sync = "time"
        result = _calculate(Ruckig(dofs), inp, traj)
    if result != Result.Working:
        raise FormationError(f"ruckig could not plan the move ({result})")
    heading = None
    if start_heading is not None and goal_heading is not None:
        heading = _plan_heading(np.asarray(start_heading, dtype=float), np.asarray(goal_heading, dtype=float),
                                limits)
    p = Plan(traj, heading, n, start, goal, sync, math.inf)
    p.min_separation_m = (min_separation_shared_progress(start, goal)[0] if sync == "phase"
                          else sampled_min_separation(p))
    return p


def _calculate(otg: Ruckig, inp: InputParameter, traj: Trajectory) -> Result:
    try:
        return otg.calculate(inp, traj)
    except RuntimeError as exc:  # RuckigError derives from RuntimeError
        raise FormationError(f"ruckig: {exc}") from None
    except ValueError as exc:  # a result code the binding has no name for (input rejected)
        raise FormationError(f"ruckig rejected the input ({exc})") from None


def _plan_heading(start: np.ndarray, goal: np.ndarray, limits: Limits) -> Trajectory:
    n = len(start)
    wrapped = start + (goal - start + np.pi) % (2 * np.pi) - np.pi
    inp = InputParameter(n)
    inp.current_position = _vector(start, n, "start heading")
    inp.current_velocity = [0.0] * n
    inp.current_acceleration = [0.0] * n
    inp.target_position = _vector(wrapped, n, "goal heading")
    inp.target_velocity = [0.0] * n
    inp.target_acceleration = [0.0] * n
    inp.max_velocity = [limits.max_yaw_rate] * n
    inp.max_acceleration = [limits.max_yaw_accel] * n
    inp.max_jerk = [limits.max_yaw_jerk] * n
    traj = Trajectory(n)
    if _calculate(Ruckig(n), inp, traj) != Result.Working:
        raise FormationError("ruckig could not plan the heading change")
    return traj


def sampled_min_separation(p: Plan, step_s: float = 0.02) -> float:
    best = math.inf
    for t in np.arange(0.0, p.trajectory.duration + step_s, step_s):
        pos, _, _ = p.at(float(t))
        d = np.linalg.norm(pos[:, None, :2] - pos[None, :, :2], axis=-1) + np.eye(p.n_vehicles) * 1e12
        best = min(best, float(d.min()))
    return best


def check_plan(p: Plan, limits: Limits, separation_floor_m: float, step_s: float = 0.02) -> None:
    """Refuse a plan that breaks separation or limits anywhere along it (sampled)."""
    if p.min_separation_m < separation_floor_m:
        raise FormationError(f"plan passes {p.min_separation_m:.2f} m apart, below the floor "
                             f"{separation_floor_m:.2f} m")
    for t in np.arange(0.0, p.trajectory.duration + step_s, step_s):
        _, vel, acc = p.at(float(t))
        speed = np.linalg.norm(vel[:, :2], axis=1).max()
        accel = np.linalg.norm(acc[:, :2], axis=1).max()
        if speed > limits.max_speed_ms * 1.001:
            raise FormationError(f"plan reaches {speed:.2f} m/s at t = {t:.2f} s, above {limits.max_speed_ms} m/s")
        if accel > limits.max_accel_ms2 * 1.001:
            raise FormationError(f"plan reaches {accel:.2f} m/s^2 at t = {t:.2f} s, above {limits.max_accel_ms2}")
