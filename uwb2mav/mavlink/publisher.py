"""MAVLink messages of a solved frame: each vehicle's pose, and the ground-station view.

Pose covariance (21 floats, row-major upper triangle of the 6x6 x, y, z, roll, pitch,
yaw matrix): x and y from the localization covariance rotated into NED, z from the
configured source, attitude variances small, since the attitude is the vehicle's own.
ArduPilot folds x, y and z variance into one error figure, so z_variance_m2 must stay
small (a huge value would spoil x and y).

Velocity (tracker only, ``with_velocity``): the horizontal velocity goes into NED by the same
heading rotation as the position, vertical from the vehicle's own LOCAL_POSITION_NED (or 0
with VZ_VARIANCE). ODOMETRY carries its twist in ``child_frame_id`` (MAVLink common.xml):
- ArduPilot accepts only child ``MAV_FRAME_BODY_FRD`` and turns the velocity to NED with the
  message's own quaternion (GCS_Common.cpp handle_odometry: ``vel = q * vel``), so the NED
  velocity is rotated into the body frame by the inverse of that quaternion; the angular rates
  stay NaN (finite ones route the message to ArduPilot's body-twist path). ArduPilot weighs it
  with VISO_VEL_M_NSE, not the covariance.
- PX4 takes child ``MAV_FRAME_LOCAL_FRD`` as velocity in the same earth-fixed frame as the
  position (mavlink_receiver.cpp: VELOCITY_FRAME_FRD), so the velocity and its covariance go
  there untouched by roll and pitch, and the large vertical variance stays on z.
Without velocity (frame estimator) the message is exactly as before: NaN velocity, child
``MAV_FRAME_BODY_FRD``.

Ground-station mapping (standard messages only):
- DEBUG_VECT name "UWB<k>": node k's x, y in the relative frame (m), z = its flag bits;
- DEBUG_FLOAT_ARRAY name "UWBCOV", array_id k: [cov_xx, cov_xy, cov_yy (m^2), flags,
  residual RMS (m), frame time (s)];
- NAMED_VALUE_FLOAT "uwb_rms" (residual RMS, m), "uwb_hz" (solved frames per second),
  "uwb_drop" (frames without a solution), "t<i>_hz" and "t<i>_gaps" per tag i (network order).
"""

from __future__ import annotations

import functools
import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from uwb2mav.mavlink.frames import (
    DEBUG_FLOAT_ARRAY,
    DEBUG_VECT,
    NAMED_VALUE_FLOAT,
    ODOMETRY,
    VISION_POSITION_ESTIMATE,
    Message,
)
from uwb2mav.mavlink.mav import mavlink
from uwb2mav.mavlink.ned import covariance_to_ned, euler_to_quaternion, ned_rotation, relative_to_ned
from uwb2mav.solver.localization import Solution

ATTITUDE_VARIANCE = 0.05**2
"""rad^2 reported for roll, pitch and yaw, which come from the vehicle itself."""
VZ_VARIANCE = 100.0
"""m^2/s^2 for a vertical velocity the bridge does not measure (it sends 0)."""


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
    velocity: tuple[float, float, float] | None = None
    """North, east, down velocity (m/s), or None (sent as NaN)."""
    velocity_covariance: np.ndarray | None = None
    """(3, 3) NED velocity covariance, m^2/s^2."""


def with_velocity(pose: Pose, velocity_xy: np.ndarray, covariance_xy: np.ndarray, heading_rad: float,
                  v_down: float | None = None) -> Pose:
    """``pose`` with the relative-frame velocity (m/s) and its 2x2 covariance put into NED by the
    frame heading; vertical velocity ``v_down`` (NED, m/s) when known, else 0 with VZ_VARIANCE."""
    vn, ve, _ = relative_to_ned(np.asarray(velocity_xy, dtype=float), 0.0, heading_rad)
    cov = np.zeros((3, 3))
    cov[:2, :2] = covariance_to_ned(np.asarray(covariance_xy, dtype=float), heading_rad)
    cov[2, 2] = VZ_VARIANCE if v_down is None else 0.25
    vd = 0.0 if v_down is None else float(v_down)
    return replace(pose, velocity=(float(vn), float(ve), vd), velocity_covariance=cov)


def _upper(cov3: np.ndarray) -> list[float]:
    """21-float upper triangle of a 6x6 twist covariance from its 3x3 linear block (rates 0)."""
    full = np.zeros((6, 6))
    full[:3, :3] = cov3
    return [float(full[i, j]) for i in range(6) for j in range(i, 6)]


def quaternion_matrix(q: list[float]) -> np.ndarray:
    """Rotation (body to NED) of a MAVLink quaternion [w, x, y, z]."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@functools.lru_cache(maxsize=16)
def _rotation(heading_rad: float) -> tuple[float, float, float, float]:
    """``ned_rotation(heading_rad)`` as plain floats (a, b, c, d) of [[a, b], [c, d]]."""
    (a, b), (c, d) = ned_rotation(heading_rad).tolist()
    return a, b, c, d


def pose_of(solution: Solution, node: int, heading_rad: float, z_up: float, z_variance: float,
            attitude: tuple[float, float, float], reset_counter: int) -> Pose:
    """The pose of ``node``: relative_to_ned and covariance_to_ned worked out in scalars (a
    2x2 numpy product costs more than the rest of the pose)."""
    return pose_of_row(solution.positions[node].tolist(), solution.covariances[node].tolist(), heading_rad, z_up,
                       z_variance, attitude, reset_counter)


def pose_of_row(xy: list[float], cov_xy: list[list[float]], heading_rad: float, z_up: float, z_variance: float,
                attitude: tuple[float, float, float], reset_counter: int) -> Pose:
    """``pose_of`` from a node's row of ``Solution.positions`` and of ``Solution.covariances``
    as lists (a frame's ``tolist()`` once for every vehicle)."""
    a, b, c, d = _rotation(heading_rad)
    x, y = xy
    (sxx, sxy), (syx, syy) = cov_xy
    north, east, down = a * x + b * y, c * x + d * y, -float(z_up)
    ax, ay = a * sxx + b * syx, a * sxy + b * syy  # first row of R S
    cov = [0.0] * 21
    cov[0], cov[1], cov[6] = ax * a + ay * b, ax * c + ay * d, (c * sxx + d * syx) * c + (c * sxy + d * syy) * d
    cov[11] = z_variance
    cov[15] = cov[18] = cov[20] = ATTITUDE_VARIANCE
    return Pose(north, east, down, cov, attitude, reset_counter % 256)


def _odometry_fields(pose: Pose, profile: str) -> tuple[int, tuple[float, float, float], list[float], list[float]]:
    """ODOMETRY's child frame, velocity, quaternion and velocity covariance of ``pose``."""
    nan = float("nan")
    q = euler_to_quaternion(*pose.attitude)
    child = mavlink.MAV_FRAME_BODY_FRD
    v = (nan, nan, nan)
    v_cov = [nan] + [0.0] * 20
    if pose.velocity is not None and pose.velocity_covariance is not None:
        v_ned, c_ned = np.asarray(pose.velocity), pose.velocity_covariance
        if profile == "px4":
            child = mavlink.MAV_FRAME_LOCAL_FRD
            v_out, c_out = v_ned, c_ned
        else:
            rot = quaternion_matrix(q).T  # NED to body: ArduPilot turns it back with q
            v_out, c_out = rot @ v_ned, rot @ c_ned @ rot.T
        v = (float(v_out[0]), float(v_out[1]), float(v_out[2]))
        v_cov = _upper(c_out)
    return child, v, q, v_cov


def odometry(mav: Any, pose: Pose, profile: str, time_usec: int) -> Any:
    nan = float("nan")
    child, v, q, v_cov = _odometry_fields(pose, profile)
    return mav.odometry_encode(
        time_usec, mavlink.MAV_FRAME_LOCAL_FRD, child,
        pose.north, pose.east, pose.down, q, v[0], v[1], v[2], nan, nan, nan,
        pose.covariance, v_cov, pose.reset_counter,
        mavlink.MAV_ESTIMATOR_TYPE_VISION, 100,
    )


def odometry_payload(pose: Pose, profile: str, time_usec: int) -> bytes:
    """``odometry``'s message as its packed payload (``frames``; fields in wire order)."""
    if pose.velocity is None or pose.velocity_covariance is None:  # the frame estimator's: no twist
        return b"".join((_ODOMETRY_HEAD.pack(time_usec, pose.north, pose.east, pose.down,
                                             *euler_to_quaternion(*pose.attitude)),
                         _NO_TWIST, _COV21.pack(*pose.covariance), _NO_TWIST_COV,
                         _ODOMETRY_TAIL.pack(mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_BODY_FRD,
                                             pose.reset_counter, mavlink.MAV_ESTIMATOR_TYPE_VISION, 100)))
    nan = float("nan")
    child, v, q, v_cov = _odometry_fields(pose, profile)
    return ODOMETRY.format.pack(time_usec, pose.north, pose.east, pose.down, *q, *v, nan, nan, nan,
                                *pose.covariance, *v_cov, mavlink.MAV_FRAME_LOCAL_FRD, child, pose.reset_counter,
                                mavlink.MAV_ESTIMATOR_TYPE_VISION, 100)


_ODOMETRY_HEAD, _COV21, _ODOMETRY_TAIL = struct.Struct("<Qfff4f"), struct.Struct("<21f"), struct.Struct("<BBBBb")
"""ODOMETRY's payload in three parts (``ODOMETRY.format`` is "<Qfff4fffffff21f21fBBBBb"): time,
position and quaternion; ... the pose covariance ...; frame ids, reset counter, estimator, quality."""
_NO_TWIST = struct.pack("<6f", *[float("nan")] * 6)
"""Velocity and angular rates of a pose without velocity: NaN."""
_NO_TWIST_COV = _COV21.pack(float("nan"), *[0.0] * 20)
"""Velocity covariance of a pose without velocity: NaN first (unknown), zeros."""
assert _ODOMETRY_HEAD.size + len(_NO_TWIST) + 2 * _COV21.size + _ODOMETRY_TAIL.size == ODOMETRY.size


_POSE_COV21 = "2f16xf16xf12xf8xf4xf"
"""The pose covariance of a frame pose (``pose_of_row``) as struct codes: its only entries that
are not always zero are 0, 1 and 6 (x and y), 11 (z) and 15, 18 and 20 (attitude); a float32
zero is four zero bytes, so the others are pad bytes."""
_ODOMETRY_FRAME_POSE = struct.Struct(f"<Qfff4f6f{_POSE_COV21}f80xBBBBb")
"""ODOMETRY of a pose without velocity: time, position, quaternion, the NaN twist, the pose
covariance, the velocity covariance (NaN, then zeros), frame ids, reset counter, estimator, quality."""
_VPE_FRAME_POSE = struct.Struct(f"<Qffffff{_POSE_COV21}B")
assert _ODOMETRY_FRAME_POSE.size == ODOMETRY.size and _VPE_FRAME_POSE.size == VISION_POSITION_ESTIMATE.size

FramePosePayload = Callable[[list[float], list[list[float]], float, tuple[float, float, float], int, int], bytes]
"""``(xy, cov_xy, z_up, attitude, reset_counter, time_usec) -> payload`` (``frame_pose_payload``)."""


def frame_pose_payload(profile: str, message: str, heading_rad: float, z_variance: float,
                       ) -> tuple[Message, FramePosePayload]:
    """The message a vehicle of ``profile`` gets for a frame pose, and a packer of its payload
    straight from a node's rows of ``Solution.positions`` and ``Solution.covariances`` (as lists):
    ``pose_payload(pose_of_row(xy, cov_xy, heading_rad, z_up, z_variance, attitude, reset_counter),
    profile, message, time_usec)``, the same bytes, in one struct call and without the Pose."""
    a, b, c, d = _rotation(heading_rad)
    att = ATTITUDE_VARIANCE
    nan = math.nan
    if profile == "ardupilot" and message == "vision_position_estimate":
        vpe = _VPE_FRAME_POSE.pack

        def vpe_payload(xy: list[float], cov_xy: list[list[float]], z_up: float,
                        attitude: tuple[float, float, float], reset_counter: int, time_usec: int) -> bytes:
            x, y = xy
            (sxx, sxy), (syx, syy) = cov_xy
            ax, ay = a * sxx + b * syx, a * sxy + b * syy
            return vpe(time_usec, a * x + b * y, c * x + d * y, -float(z_up), *attitude, ax * a + ay * b,
                       ax * c + ay * d, (c * sxx + d * syx) * c + (c * sxy + d * syy) * d, z_variance, att, att, att,
                       reset_counter % 256)
        return VISION_POSITION_ESTIMATE, vpe_payload
    odometry = _ODOMETRY_FRAME_POSE.pack
    local, body = mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_BODY_FRD
    vision = mavlink.MAV_ESTIMATOR_TYPE_VISION

    cos, sin = math.cos, math.sin

    def odometry_payload(xy: list[float], cov_xy: list[list[float]], z_up: float,
                         attitude: tuple[float, float, float], reset_counter: int, time_usec: int) -> bytes:
        x, y = xy
        (sxx, sxy), (syx, syy) = cov_xy
        ax, ay = a * sxx + b * syx, a * sxy + b * syy
        roll, pitch, yaw = attitude  # euler_to_quaternion, written out
        cr, sr = cos(roll / 2), sin(roll / 2)
        cp, sp = cos(pitch / 2), sin(pitch / 2)
        cy, sy = cos(yaw / 2), sin(yaw / 2)
        return odometry(time_usec, a * x + b * y, c * x + d * y, -float(z_up),
                        cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                        cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
                        nan, nan, nan, nan, nan, nan, ax * a + ay * b, ax * c + ay * d,
                        (c * sxx + d * syx) * c + (c * sxy + d * syy) * d, z_variance, att, att, att, nan,
                        local, body, reset_counter % 256, vision, 100)
    return ODOMETRY, odometry_payload


def vision_position_estimate(mav: Any, pose: Pose, time_usec: int) -> Any:
    roll, pitch, yaw = pose.attitude
    return mav.vision_position_estimate_encode(time_usec, pose.north, pose.east, pose.down, roll, pitch, yaw,
                                               pose.covariance, pose.reset_counter)


def vision_position_estimate_payload(pose: Pose, time_usec: int) -> bytes:
    """``vision_position_estimate``'s message as its packed payload (``frames``)."""
    return VISION_POSITION_ESTIMATE.format.pack(time_usec, pose.north, pose.east, pose.down, *pose.attitude,
                                                *pose.covariance, pose.reset_counter)


def pose_message(mav: Any, pose: Pose, profile: str, message: str, time_usec: int | None = None) -> Any:
    t = int(time.time() * 1e6) if time_usec is None else time_usec
    if profile == "ardupilot" and message == "vision_position_estimate":
        return vision_position_estimate(mav, pose, t)
    return odometry(mav, pose, profile, t)


def pose_payload(pose: Pose, profile: str, message: str, time_usec: int | None = None) -> tuple[Message, bytes]:
    """``pose_message`` as (message, packed payload) for ``MavLink.send_payload``: the same bytes
    on the wire without pymavlink's message object."""
    t = int(time.time() * 1e6) if time_usec is None else time_usec
    if profile == "ardupilot" and message == "vision_position_estimate":
        return VISION_POSITION_ESTIMATE, vision_position_estimate_payload(pose, t)
    return ODOMETRY, odometry_payload(pose, profile, t)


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


def ground_station_payloads(solution: Solution, frame_t: float,
                            health: dict[str, float]) -> list[tuple[Message, bytes]]:
    """``ground_station_messages`` as (message, packed payload) pairs for ``MavLink.send_payload``."""
    t_usec = int(time.time() * 1e6)
    out = []
    vect, floats, named = DEBUG_VECT.format.pack, DEBUG_FLOAT_ARRAY.format.pack, NAMED_VALUE_FLOAT.format.pack
    rms = float(solution.residual_rms)
    for k, ((x, y), cov, flags) in enumerate(zip(solution.positions.tolist(), solution.covariances.tolist(),
                                                 solution.flags.tolist(), strict=True)):
        f = float(int(flags))
        out.append((DEBUG_VECT, vect(t_usec, x, y, f, f"UWB{k}".encode())))
        data = [cov[0][0], cov[0][1], cov[1][1], f, rms, float(frame_t)]
        data = [v if math.isfinite(v) else float("nan") for v in data]
        out.append((DEBUG_FLOAT_ARRAY, floats(t_usec, k, b"UWBCOV", *data, *_ZEROS52)))
    boot_ms = int(time.monotonic() * 1000) & 0xFFFFFFFF
    for name, value in health.items():
        out.append((NAMED_VALUE_FLOAT, named(boot_ms, float(value), name.encode()[:10])))
    return out


_ZEROS52 = (0.0,) * 52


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
