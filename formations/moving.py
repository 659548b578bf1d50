"""A moving formation: a virtual centre following a path, the formation rigid around it.

The centre moves along a polyline of waypoints at ``speed_ms`` (with a jerk-limited start
and stop from one ruckig instance over the path length), and the formation turns to face
the direction of travel. Turning swings the outer slots: a slot at radius R moves at
|v_centre| + omega R, so the heading rate is capped at omega_max = (V - |v_centre|) / R, V the
vehicles' speed limit, which keeps every vehicle within V.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory

from .errors import FormationError
from .trajectory import Limits


@dataclass
class MovingFormation:
    """Slots (N, 3) relative to the centre, in the formation's own axes (x forward)."""

    slots: np.ndarray
    waypoints: np.ndarray
    """(K, 2) centre path in the relative frame, metres."""
    speed_ms: float
    limits: Limits
    altitude_m: float = 2.0

    def __post_init__(self) -> None:
        self.slots = np.asarray(self.slots, dtype=float)
        self.waypoints = np.asarray(self.waypoints, dtype=float)
        if len(self.waypoints) < 2 or not np.isfinite(self.waypoints).all():
            raise FormationError("a moving formation needs at least two finite waypoints")
        self.radius_m = float(np.linalg.norm(self.slots[:, :2], axis=1).max())
        if self.speed_ms >= self.limits.max_speed_ms:
            raise FormationError(f"centre speed {self.speed_ms} m/s leaves no margin to turn under the vehicles' "
                                 f"limit {self.limits.max_speed_ms} m/s")
        self.max_yaw_rate = (self.limits.max_speed_ms - self.speed_ms) / max(self.radius_m, 1e-6)
        seg = np.diff(self.waypoints, axis=0)
        self._cum = np.r_[0.0, np.cumsum(np.linalg.norm(seg, axis=1))]
        self.length_m = float(self._cum[-1])
        inp = InputParameter(1)
        inp.current_position = [0.0]
        inp.current_velocity = [0.0]
        inp.current_acceleration = [0.0]
        inp.target_position = [self.length_m]
        inp.target_velocity = [0.0]
        inp.target_acceleration = [0.0]
        inp.max_velocity = [self.speed_ms]
        inp.max_acceleration = [self.limits.max_accel_ms2 / 2]
        inp.max_jerk = [self.limits.max_jerk_ms3 / 2]
        self._progress = Trajectory(1)
        if Ruckig(1).calculate(inp, self._progress) != Result.Working:
            raise FormationError("ruckig could not plan the centre's progress along the path")
        self._headings = self._rate_capped_headings()

    @property
    def duration_s(self) -> float:
        return float(self._progress.duration)

    def _centre(self, s: float) -> tuple[np.ndarray, float]:
        k = int(np.clip(np.searchsorted(self._cum, s, side="right") - 1, 0, len(self._cum) - 2))
        a, b = self.waypoints[k], self.waypoints[k + 1]
        frac = (s - self._cum[k]) / max(self._cum[k + 1] - self._cum[k], 1e-12)
        return a + frac * (b - a), math.atan2(b[1] - a[1], b[0] - a[0])

    def _rate_capped_headings(self, dt: float = 0.02) -> np.ndarray:
        times = np.arange(0.0, self.duration_s + dt, dt)
        out = np.empty(len(times))
        heading = self._centre(0.0)[1]
        for i, t in enumerate(times):
            s = self._progress.at_time(float(t))[0][0]
            wanted = self._centre(s)[1]
            step = (wanted - heading + math.pi) % (2 * math.pi) - math.pi
            heading += float(np.clip(step, -self.max_yaw_rate * dt, self.max_yaw_rate * dt))
            out[i] = heading
        return out

    def heading_at(self, t: float) -> float:
        i = int(np.clip(round(t / 0.02), 0, len(self._headings) - 1))
        return float(self._headings[i])

    def at(self, t: float) -> np.ndarray:
        """(N, 3) slot positions at ``t`` seconds: centre plus the slots turned to the heading."""
        t = min(max(t, 0.0), self.duration_s)
        s = self._progress.at_time(t)[0][0]
        centre, _ = self._centre(s)
        psi = self.heading_at(t)
        c, sn = math.cos(psi), math.sin(psi)
        xy = self.slots[:, :2] @ np.array([[c, sn], [-sn, c]]) + centre
        return np.c_[xy, np.full(len(xy), self.altitude_m)]
