"""The relative frame to MAVLink's local NED, in one place.

Relative frame: x towards the x-axis node, y to its left, z up (right-handed), metres.
NED with the frame heading psi (the bearing of the origin -> x-axis line, clockwise from
north, radians): forward f = x and right r = -y rotate by psi, and down is -z::

    north = f cos(psi) - r sin(psi)
    east  = f sin(psi) + r cos(psi)
    down  = -z

With psi = 0 this is x_ned = x, y_ned = -y, z_ned = -z.
"""

from __future__ import annotations

import math

import numpy as np


def ned_rotation(heading_rad: float) -> np.ndarray:
    """2x2 matrix taking relative (x, y) to (north, east)."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    flip = np.array([[1.0, 0.0], [0.0, -1.0]])
    return np.array([[c, -s], [s, c]]) @ flip


def relative_to_ned(xy: np.ndarray, z_up: float, heading_rad: float) -> tuple[float, float, float]:
    """Relative-frame (x, y) in metres and height z up into local NED (north, east, down), in metres.

    ``heading_rad`` is the bearing of the relative frame's +x axis, clockwise from north.
    """
    north, east = ned_rotation(heading_rad) @ np.asarray(xy, dtype=float)
    return float(north), float(east), -float(z_up)


def ned_to_relative(north: float, east: float, down: float, heading_rad: float) -> tuple[float, float, float]:
    """Inverse of relative_to_ned: (x, y, z up)."""
    x, y = ned_rotation(heading_rad).T @ np.array([north, east])
    return float(x), float(y), -float(down)


def yaw_to_ned(yaw_rad: float, heading_rad: float) -> float:
    """NED yaw (clockwise from north, in (-pi, pi]) of a relative-frame yaw (counter-clockwise
    from +x, radians): psi - yaw, since y is to the left."""
    return math.remainder(heading_rad - yaw_rad, 2 * math.pi)


def yaw_from_ned(yaw_ned_rad: float, heading_rad: float) -> float:
    """Inverse of yaw_to_ned, the relative-frame yaw in (-pi, pi]: psi - yaw is its own inverse."""
    return yaw_to_ned(yaw_ned_rad, heading_rad)


def covariance_to_ned(cov_xy: np.ndarray, heading_rad: float) -> np.ndarray:
    """A 2x2 relative-frame covariance as a north-east covariance."""
    rot = ned_rotation(heading_rad)
    return rot @ np.asarray(cov_xy, dtype=float) @ rot.T


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> list[float]:
    """MAVLink quaternion [w, x, y, z] of ZYX Euler angles (radians)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def quaternion_to_euler(q: list[float] | tuple[float, ...]) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw
