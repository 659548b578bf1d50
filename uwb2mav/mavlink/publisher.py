"""MAVLink messages of a solved frame: each vehicle's pose, and the ground-station view.

Pose covariance (21 floats, row-major upper triangle of the 6x6 x, y, z, roll, pitch,
yaw matrix): x and y from the localization covariance rotated into NED, z from the
configured source, attitude variances small, since the attitude is the vehicle's own.
ArduPilot folds x, y and z variance into one error figure, so z_variance_m2 must stay
small (a huge value would spoil x and y).

Ground-station mapping (standard messages only):
- DEBUG_VECT name "UWB<k>": node k's x, y in the relative frame (m), z = its flag bits;
- DEBUG_FLOAT_ARRAY name "UWBCOV", array_id k: [cov_xx, cov_xy, cov_yy (m^2), flags,
  residual RMS (m), frame time (s)];
- NAMED_VALUE_FLOAT "uwb_rms" (residual RMS, m), "uwb_hz" (solved frames per second),
  "uwb_drop" (frames without a solution), "t<i>_hz" and "t<i>_gaps" per tag i (network order).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from uwb2mav.mavlink.mav import mavlink
from uwb2mav.mavlink.ned import covariance_to_ned, euler_to_quaternion, relative_to_ned
from uwb2mav.solver.localization import Solution

ATTITUDE_VARIANCE = 0.05**2
"""rad^2 reported for roll, pitch and yaw, which come from the vehicle itself."""


@dataclass(frozen=True)
class Pose:
    """One vehicle's pose for one frame, in its local NED frame."""

    north: float
    east: float
    down: float
    covariance: list[float]
    """21-element upper triangle, see the module docstring."""
    attitude: tuple[float, float, float]
    """roll, pitch, yaw (rad), from the vehicle's ATTITUDE."""
    reset_counter: int


def pose_of(solution: Solution, node: int, heading_rad: float, z_up: float, z_variance: float,
            attitude: tuple[float, float, float], reset_counter: int) -> Pose:
    north, east, down = relative_to_ned(solution.positions[node], z_up, heading_rad)
    c = covariance_to_ned(solution.covariances[node], heading_rad)
    cov = [0.0] * 21
    cov[0], cov[1], cov[6] = float(c[0, 0]), float(c[0, 1]), float(c[1, 1])
    cov[11] = z_variance
    cov[15] = cov[18] = cov[20] = ATTITUDE_VARIANCE
    return Pose(north, east, down, cov, attitude, reset_counter % 256)


def odometry(mav: Any, pose: Pose, profile: str, time_usec: int) -> Any:
    nan = float("nan")
    q = euler_to_quaternion(*pose.attitude)
    return mav.odometry_encode(
        time_usec, mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_BODY_FRD,
        pose.north, pose.east, pose.down, q, nan, nan, nan, nan, nan, nan,
        pose.covariance, [nan] + [0.0] * 20, pose.reset_counter,
        mavlink.MAV_ESTIMATOR_TYPE_VISION, 100,
    )


def vision_position_estimate(mav: Any, pose: Pose, time_usec: int) -> Any:
    roll, pitch, yaw = pose.attitude
    return mav.vision_position_estimate_encode(time_usec, pose.north, pose.east, pose.down, roll, pitch, yaw,
                                               pose.covariance, pose.reset_counter)


def pose_message(mav: Any, pose: Pose, profile: str, message: str, time_usec: int | None = None) -> Any:
    t = int(time.time() * 1e6) if time_usec is None else time_usec
    if profile == "ardupilot" and message == "vision_position_estimate":
        return vision_position_estimate(mav, pose, t)
    return odometry(mav, pose, profile, t)


def attitude_of(msg: Any) -> tuple[float, float, float] | None:
    """(roll, pitch, yaw) of an ATTITUDE message, None without one."""
    if msg is None:
        return None
    return float(msg.roll), float(msg.pitch), float(msg.yaw)


def ground_station_messages(mav: Any, solution: Solution, frame_t: float, health: dict[str, float]) -> list[Any]:
    t_usec = int(time.time() * 1e6)
    out = []
    for k in range(solution.positions.shape[0]):
        x, y = (float(v) for v in solution.positions[k])
        flags = int(solution.flags[k])
        out.append(mav.debug_vect_encode(f"UWB{k}".encode(), t_usec, x, y, float(flags)))
        cov = solution.covariances[k]
        data = [float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 1]), float(flags), float(solution.residual_rms),
                float(frame_t)]
        data = [v if math.isfinite(v) else float("nan") for v in data] + [0.0] * (58 - len(data))
        out.append(mav.debug_float_array_encode(t_usec, b"UWBCOV", k, data))
    boot_ms = int(time.monotonic() * 1000) & 0xFFFFFFFF
    for name, value in health.items():
        out.append(mav.named_value_float_encode(boot_ms, name.encode()[:10], float(value)))
    return out


def decode_ground_station(msg: Any, view: dict[str, Any]) -> None:
    """Fold one monitoring message into ``view`` (nodes: {k: {...}}, health: {...})."""
    kind = msg.get_type()
    nodes = view.setdefault("nodes", {})
    if kind == "DEBUG_VECT":
        name = msg.name if isinstance(msg.name, str) else msg.name.decode()
        if name.startswith("UWB") and name[3:].isdigit():
            node = nodes.setdefault(int(name[3:]), {})
            node.update(x=msg.x, y=msg.y, flags=int(msg.z))
    elif kind == "DEBUG_FLOAT_ARRAY":
        name = msg.name if isinstance(msg.name, str) else msg.name.decode()
        if name == "UWBCOV":
            node = nodes.setdefault(int(msg.array_id), {})
            node.update(cov=np.array([[msg.data[0], msg.data[1]], [msg.data[1], msg.data[2]]]),
                        flags=int(msg.data[3]), t=msg.data[5])
    elif kind == "NAMED_VALUE_FLOAT":
        name = msg.name if isinstance(msg.name, str) else msg.name.decode()
        view.setdefault("health", {})[name] = msg.value
