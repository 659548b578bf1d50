"""Mock MAVLink vehicles that follow ArduPilot or PX4 rules, over real UDP on loopback.

Each vehicle listens on ``udpin:127.0.0.1:<port>`` as system id N, component 1, and answers
whoever talks to it. Its true state (NED, metres) is kept apart from its estimate, which
comes from the external-navigation messages it fuses while they are fresh: a wrong pose
from the bridge really moves it wrongly. Between messages the estimate follows the true
motion (the IMU); without them it drifts.

Rules modelled (each has a test):
ArduPilot: SET_POSITION_TARGET_LOCAL_NED only in GUIDED; frames 1, 7, 8, 9, any other stops
the vehicle; type_mask position / +velocity / +acceleration, position+acceleration
without velocity rejected; velocity and acceleration lapse 3 s after the last setpoint;
ODOMETRY only with frame_id 20 and child_frame_id 12; external navigation unhealthy
300 ms after the last message; arming refused when the external yaw differs from its own by
more than 10 degrees (or external navigation is unhealthy).
PX4: frames 1 and 8; OFFBOARD refused unless setpoints already stream above 2 Hz; OFFBOARD
left 1 s after the last setpoint; vision fusion starts only after gaps below 200 ms and
stops after 400 ms; ODOMETRY with estimator_type MOCAP ignored.
Both, in the air: a yaw setpoint (type_mask without bit 0x400) is slewed to at 60 deg/s
(ArduPilot's ATC_SLEW_YAW default), a yaw rate alone is followed, neither holds the heading.

Commands, modes and the estimator's start (the rules the flight sequencing must meet):

- The EKF reports a horizontal position only ``ekf_start_s`` after external navigation
  became healthy (EKF3 waits for the IMU, the yaw alignment and a run of good ExtNav
  samples before it leaves constant-position mode). ArduPilot tells it in
  EKF_STATUS_REPORT (flags POS_HORIZ_REL/ABS and PRED_POS_HORIZ_REL/ABS set,
  CONST_POS_MODE clear) and in SYS_STATUS's MAV_SYS_STATUS_PREARM_CHECK health bit.
- ArduPilot DO_SET_MODE (ArduCopter/mode.cpp ``Copter::set_mode``): while disarmed any
  mode is accepted (``ignore_checks = !motors->armed()``, the arming checks guard the
  rest); armed, a mode that ``requires_GPS()`` (GUIDED, LOITER, AUTO, RTL) without
  ``position_ok()`` is refused with STATUSTEXT "Mode change to GUIDED failed: requires
  position". A refusal is acked MAV_RESULT_FAILED (GCS_MAVLink/GCS_Common.cpp
  ``_set_mode_common``); param1 without MAV_MODE_FLAG_CUSTOM_MODE_ENABLED is UNSUPPORTED.
  ``Copter::set_mode`` sends a HEARTBEAT at once after a change.
- ArduPilot arming (AP_Arming_Copter, GCS_Common ``handle_command_component_arm_disarm``):
  refused, acked MAV_RESULT_FAILED, with "Arm: Need Position Estimate" when the mode
  requires a position and the EKF has none, "Arm: ..." for the other checks. Disarming
  while flying is refused (FAILED) unless param2 is the force value 21196.
- ArduPilot NAV_TAKEOFF (ArduCopter/takeoff.cpp ``Mode::do_user_takeoff``): only armed,
  landed, in a mode with user takeoff (GUIDED here) and upwards, else MAV_RESULT_FAILED.
  In GUIDED a landed vehicle ignores position setpoints until a takeoff (mode_guided.cpp
  runs ``make_safe_ground_handling`` while ``is_disarmed_or_landed``).
- ArduPilot LAND (custom mode 9) descends at LAND_SPEED 0.5 m/s and disarms on touchdown;
  entered in the air with a position target (GUIDED), it lands at that target, as
  ``ModeLand::init`` keeps an active horizontal position controller (ArduCopter/mode_land.cpp);
  otherwise at the estimate of that moment. 10 s armed on the ground without a takeoff
  auto-disarms (DISARM_DELAY).
- PX4 DO_SET_MODE (commander/Commander.cpp ``handle_command`` VEHICLE_CMD_DO_SET_MODE):
  param2 main mode, param3 sub mode; a refused transition is acked
  VEHICLE_CMD_RESULT_TEMPORARILY_REJECTED (the STATUSTEXT PX4 adds, from
  ``print_reject_mode``, is worded differently by version; the mock's wording is its own and
  the flight acts on the ACK result only). OFFBOARD needs the offboard signal (setpoints
  above 2 Hz for the last second: "PX4 requires ... a continuous 2Hz proof of life ...
  valid after more than one second", PX4 user guide, flight_modes/offboard) and a local
  position. Arming: denied (VEHICLE_CMD_RESULT_DENIED, "Arming denied! Not landed" /
  "Disarming denied! Not landed") in the air without the 21196 force value; failed
  preflight checks (no local position) TEMPORARILY_REJECTED. NAV_LAND switches to
  AUTO_LAND ("Landing at current position"), descent at MPC_LAND_SPEED 0.7 m/s, disarm
  COM_DISARM_LAND 2 s after touchdown.
- Both: EXTENDED_SYS_STATE landed_state (ON_GROUND, TAKEOFF, IN_AIR, LANDING); a reboot
  (``reboot()`` or MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN when disarmed) comes back disarmed in
  the boot mode with the estimator restarted, boot time from 0 and message intervals set
  by SET_MESSAGE_INTERVAL forgotten. With ``stream_on_request`` only HEARTBEAT goes out
  until asked (ArduPilot Copter's MAVn_* / SRn_* rates all default to 0,
  libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp: ``ARDUPILOT_COPTER_STREAMS``). With
  ``default_streams`` the vehicle streams those messages at those rates from boot, those it
  does not model with zero fields: ``PX4_ONBOARD_STREAMS`` is what PX4 sends on a port in
  onboard mode (the default of TELEM2), some 350 messages a second.
- SET_MESSAGE_INTERVAL, as each autopilot handles it (``_set_interval``). ArduPilot
  (GCS_Common.cpp ``set_message_interval``): param2 as an integer; -1 stops the message, 0
  restores its stream's rate (0 when its MAVn_* rate is), below 1000 us is 1 ms, above 60 s
  is 60 s, else whole milliseconds; a message it has no sender for is DENIED. PX4
  (mavlink_receiver.cpp ``set_message_interval``): HEARTBEAT and messages without a stream
  FAILED; a negative interval stops the stream, 0 restores the mode's default rate.

Every command is recorded (``commands``) with the vehicle's state when it arrived and the
result it was answered with, so tests can check that no command came before its
precondition. ``max_pose_gap_armed_s`` is the longest time the vehicle was armed without
an external-navigation message.
"""

from __future__ import annotations

import math
import random
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uwb2mav.mavlink.mav import mavlink, mavutil
from uwb2mav.mavlink.ned import quaternion_to_euler

from .ekf_checks import POSE_MESSAGES, ExternalNavChecks

COPTER_MODES = {"STABILIZE": 0, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9}
COPTER_NEEDS_POSITION = {3, 4, 5, 6}
PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
PX4_AUTO_LAND = 6
FORCE_MAGIC = 21196

POS_IGNORE, VEL_IGNORE, ACC_IGNORE, YAW_IGNORE, YAW_RATE_IGNORE = 0x007, 0x038, 0x1C0, 0x400, 0x800
ARDUPILOT_FRAMES = {1, 7, 8, 9}
PX4_FRAMES = {1, 8}
EKF_POSITION_FLAGS = (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_VELOCITY_VERT
                      | mavlink.EKF_POS_HORIZ_REL | mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_POS_VERT_ABS
                      | mavlink.EKF_PRED_POS_HORIZ_REL | mavlink.EKF_PRED_POS_HORIZ_ABS)
EKF_NO_POSITION_FLAGS = mavlink.EKF_ATTITUDE | mavlink.EKF_POS_VERT_ABS | mavlink.EKF_CONST_POS_MODE
PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK
DEFAULT_RATES = {"LOCAL_POSITION_NED": 10.0, "ATTITUDE": 10.0, "SYS_STATUS": 1.0, "HEARTBEAT": 1.0,
                 "EKF_STATUS_REPORT": 2.0, "EXTENDED_SYS_STATE": 2.0}
MODELLED = frozenset(DEFAULT_RATES)
"""Messages the mock fills from its state; any other streamed message goes out with zero fields."""
ARDUPILOT_COPTER_STREAMS = {"HEARTBEAT": 1.0}
"""ArduPilot Copter's streams on any port before a request: every MAVn_* rate defaults to 0."""
PX4_ONBOARD_STREAMS = {
    "HEARTBEAT": 1.0, "TIMESYNC": 10.0, "HIGHRES_IMU": 50.0, "LOCAL_POSITION_NED": 30.0, "ATTITUDE": 100.0,
    "ALTITUDE": 10.0, "ODOMETRY": 30.0, "ATTITUDE_QUATERNION": 50.0, "ATTITUDE_TARGET": 10.0,
    "BATTERY_STATUS": 0.5, "ESTIMATOR_STATUS": 1.0, "EXTENDED_SYS_STATE": 5.0, "HOME_POSITION": 0.5,
    "NAV_CONTROLLER_OUTPUT": 10.0, "PING": 1.0, "POSITION_TARGET_LOCAL_NED": 10.0, "SERVO_OUTPUT_RAW": 10.0,
    "SYS_STATUS": 5.0, "SYSTEM_TIME": 1.0, "VFR_HUD": 10.0, "VIBRATION": 0.5}
"""PX4's default streams in onboard mode (src/modules/mavlink/mavlink_main.cpp
``configure_streams_to_default``, MAVLINK_MODE_ONBOARD) for a vehicle navigating on external
vision: those that send only on an event or for a sensor it lacks (camera, ADS-B, collision,
distance, optical flow, obstacle, ESC, mount, GPS, global position, RC, wind, debug) left out."""
ARDUPILOT_SENDERS = frozenset({
    "HEARTBEAT", "RAW_IMU", "SCALED_IMU2", "SCALED_IMU3", "SCALED_PRESSURE", "SCALED_PRESSURE2",
    "SCALED_PRESSURE3", "SYS_STATUS", "POWER_STATUS", "MEMINFO", "MISSION_CURRENT", "GPS_RAW_INT",
    "NAV_CONTROLLER_OUTPUT", "FENCE_STATUS", "POSITION_TARGET_GLOBAL_INT", "GLOBAL_POSITION_INT",
    "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW", "RC_CHANNELS", "ATTITUDE", "AHRS2", "PID_TUNING", "VFR_HUD",
    "AHRS", "WIND", "DISTANCE_SENSOR", "SYSTEM_TIME", "BATTERY_STATUS", "EKF_STATUS_REPORT", "VIBRATION",
    "EXTENDED_SYS_STATE", "ATTITUDE_QUATERNION", "HOME_POSITION", "GPS_GLOBAL_ORIGIN", "TIMESYNC"})
"""Messages ArduPilot has a sender for (its ap_message ids, the stream groups of
GCS_MAVLink_Parameters.cpp and a few more): SET_MESSAGE_INTERVAL for any other is DENIED."""


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


@dataclass
class Faults:
    """Per-vehicle link faults."""

    loss_percent: float = 0.0
    latency_s: float = 0.0
    down_from_s: float | None = None
    """Link down (nothing in or out) from this vehicle time..."""
    down_until_s: float | None = None


@dataclass
class Limits:
    max_speed_ms: float = 3.0
    max_accel_ms2: float = 3.0
    kp: float = 1.5
    kd: float = 2.2
    max_yaw_rate_rads: float = math.radians(60)
    """How fast a yaw setpoint is slewed to (ArduPilot's ATC_SLEW_YAW default)."""
    land_speed_ms: float | None = None
    """Descent speed in LAND / AUTO_LAND; None: LAND_SPEED 0.5 (ArduPilot), MPC_LAND_SPEED 0.7 (PX4)."""


@dataclass
class Counters:
    odometry_fused: int = 0
    odometry_ignored: int = 0
    setpoints_accepted: int = 0
    setpoints_rejected: int = 0
    stops: int = 0
    received: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class CommandRecord:
    """One command as the vehicle saw it (``t`` vehicle seconds, ``wall`` time.monotonic())."""

    t: float
    wall: float
    name: str
    params: tuple[float, ...]
    result: int
    mode: str
    armed: bool
    position_ok: bool
    landed: bool
    setpoint_rate_hz: float


class MockVehicle:
    """One simulated autopilot; call ``step`` regularly (a Fleet does)."""

    def __init__(self, system_id: int, port: int, flavour: str = "ardupilot",
                 position_ned: tuple[float, float, float] = (0.0, 0.0, 0.0), yaw_rad: float = 0.0,
                 rates_hz: dict[str, float] | None = None, limits: Limits | None = None,
                 faults: Faults | None = None, seed: int = 0, ekf_start_s: float = 3.0,
                 stream_on_request: bool = False, default_streams: dict[str, float] | None = None) -> None:
        if flavour not in ("ardupilot", "px4"):
            raise ValueError("flavour: 'ardupilot' or 'px4'")
        self.system_id = system_id
        self.port = port
        self.flavour = flavour
        self.limits = limits or Limits()
        self.faults = faults or Faults()
        self.ekf_start_s = ekf_start_s
        self.stream_on_request = stream_on_request
        self.default_streams = dict(default_streams) if default_streams is not None else None
        self._fillers: dict[str, Any] = {}
        self.arm_refusals = 0
        """Refuse this many more arming attempts with "Arm: Gyros inconsistent" (a cold IMU)."""
        self.rng = random.Random(seed * 1000 + system_id)
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=system_id,
                                               source_component=1)
        self.mav = self.conn.mav
        self._rates_override = dict(rates_hz or {})
        self.t = 0.0
        self.boot_t = 0.0
        self.reboots = 0
        self.true_pos = np.array(position_ned, dtype=float)
        self.true_vel = np.zeros(3)
        self.yaw = yaw_rad
        self.accel = np.zeros(3)
        self.counters = Counters()
        self.ekf_checks = ExternalNavChecks(self.flavour)
        """What the autopilot reads in each pose and companion heartbeat (sitl/ekf_checks.py)."""
        self.commands: list[CommandRecord] = []
        self.statustexts: list[str] = []
        self.max_pose_gap_armed_s = 0.0
        self._inbox: deque[tuple[float, Any]] = deque()
        self._outbox: deque[tuple[float, Any]] = deque()
        self.lock = threading.Lock()
        self._boot()

    def _boot(self) -> None:
        """Power-on state: disarmed in the boot mode, estimator restarting, default streams."""
        self.boot_t = self.t
        if self.default_streams is not None:
            self.rates = {"HEARTBEAT": 1.0, **self.default_streams}
        else:
            self.rates = {"HEARTBEAT": 1.0} if self.stream_on_request else dict(DEFAULT_RATES)
        self.rates.update(self._rates_override)
        self.boot_rates = dict(self.rates)
        """The streams after boot (what an interval of 0 restores)."""
        self._next_send = dict.fromkeys(self.rates, self.t)
        self.offset = np.zeros(3)
        """estimate minus truth"""
        self.armed = False
        self.mode = COPTER_MODES["LOITER"] if self.flavour == "ardupilot" else px4_custom_mode(PX4_MAIN["POSCTL"])
        self.target_pos: np.ndarray | None = None
        self.target_vel = np.zeros(3)
        self.target_acc = np.zeros(3)
        self.target_yaw: float | None = None
        """NED yaw setpoint, radians; None: hold the heading (or turn at target_yaw_rate)."""
        self.target_yaw_rate = 0.0
        self.last_setpoint_t = -math.inf
        self.setpoint_times: deque[float] = deque(maxlen=200)
        self.ev_times: deque[float] = deque(maxlen=10)
        self.ev_last_t = -math.inf
        self.ev_yaw: float | None = None
        self.ev_fusing = False
        self.ev_healthy_since: float | None = None
        self.taking_off = False
        self.landed_since: float | None = self.t if self.true_pos[2] >= -0.02 else None
        self.armed_at = -math.inf
        self.land_hold: np.ndarray | None = None

    def reboot(self) -> None:
        """Power-cycle the autopilot now (in the air it falls)."""
        with self.lock:
            self.reboots += 1
            self._boot()

    # --- modes and health -------------------------------------------------------------
    @property
    def mode_name(self) -> str:
        if self.flavour == "ardupilot":
            return next((k for k, v in COPTER_MODES.items() if v == self.mode), str(self.mode))
        main = (self.mode >> 16) & 0xFF
        if main == PX4_MAIN["AUTO"] and (self.mode >> 24) == PX4_AUTO_LAND:
            return "AUTO_LAND"
        return next((k for k, v in PX4_MAIN.items() if v == main), str(main))

    @property
    def estimate(self) -> np.ndarray:
        return self.true_pos + self.offset

    @property
    def landed(self) -> bool:
        """The landing detector: on the ground and still for at least 0.5 s."""
        return self.landed_since is not None and self.t - self.landed_since >= 0.5

    def ev_healthy(self) -> bool:
        if self.flavour == "ardupilot":
            return self.t - self.ev_last_t < 0.3
        return self.ev_fusing

    def position_ok(self) -> bool:
        """The EKF has a horizontal position: external navigation healthy for ``ekf_start_s``."""
        return (self.ev_healthy() and self.ev_healthy_since is not None
                and self.t - self.ev_healthy_since >= self.ekf_start_s)

    def _link_down(self) -> bool:
        f = self.faults
        return f.down_from_s is not None and f.down_from_s <= self.t < (f.down_until_s or math.inf)

    # --- messages in --------------------------------------------------------------------
    def _receive(self) -> None:
        while True:
            try:
                msg = self.conn.recv_msg()
            except (OSError, ValueError):
                break
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA" or self._link_down():
                continue
            if self.rng.random() * 100 < self.faults.loss_percent:
                continue
            self._inbox.append((self.t + self.faults.latency_s, msg))
        while self._inbox and self._inbox[0][0] <= self.t:
            self.handle(self._inbox.popleft()[1])

    def handle(self, msg: Any) -> None:
        kind = msg.get_type()
        c = self.counters
        c.received[kind] = c.received.get(kind, 0) + 1
        if kind in POSE_MESSAGES and not self.ekf_checks.on_pose(msg, self.t, self.estimate, self.yaw, self.true_pos):
            c.odometry_ignored += 1
            return
        if kind == "HEARTBEAT":
            self.ekf_checks.on_heartbeat(msg, self.t)
        if kind == "ODOMETRY":
            self._on_odometry(msg)
        elif kind == "VISION_POSITION_ESTIMATE":
            if self.flavour == "ardupilot":
                self._fuse(np.array([msg.x, msg.y, msg.z]), float(msg.yaw))
            else:
                c.odometry_ignored += 1
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(msg)
        elif kind == "COMMAND_LONG":
            if msg.target_system in (0, self.system_id):
                self._on_command(msg.command, [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5,
                                               msg.param6, msg.param7])
        elif kind == "COMMAND_INT":
            if msg.target_system in (0, self.system_id):
                self._on_command(msg.command, [msg.param1, msg.param2, msg.param3, msg.param4, msg.x / 1e7,
                                               msg.y / 1e7, msg.z])
        elif kind == "SET_MODE":
            if msg.target_system == self.system_id:
                result = self._set_mode(int(msg.custom_mode), int(msg.base_mode))
                self._ack(mavlink.MAVLINK_MSG_ID_SET_MODE, result)

    def _on_odometry(self, msg: Any) -> None:
        c = self.counters
        if self.flavour == "ardupilot":
            if msg.frame_id != mavlink.MAV_FRAME_LOCAL_FRD or msg.child_frame_id != mavlink.MAV_FRAME_BODY_FRD:
                c.odometry_ignored += 1
                return
        elif msg.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_MOCAP:
            c.odometry_ignored += 1
            return
        q = list(msg.q)
        yaw = quaternion_to_euler(q)[2] if all(math.isfinite(v) for v in q) else None
        self._fuse(np.array([msg.x, msg.y, msg.z]), yaw)

    def _fuse(self, ned: np.ndarray, yaw: float | None) -> None:
        gap = self.t - self.ev_last_t
        self.ev_last_t = self.t
        self.ev_times.append(self.t)
        self.ev_yaw = yaw
        if self.flavour == "px4" and not self.ev_fusing:
            times = list(self.ev_times)
            if len(times) >= 4 and max(np.diff(times[-4:])) < 0.2:
                self.ev_fusing = True
            else:
                self.counters.odometry_ignored += 1
                return
        if self.flavour == "px4" and gap > 0.4:
            self.counters.odometry_ignored += 1
            return
        # horizontal only: ArduPilot (EK3_SRC1_POSZ=1) and PX4 (EKF2_EV_CTRL=1) take height from the baro
        self.offset[:2] = ned[:2] - self.true_pos[:2]
        self.counters.odometry_fused += 1
        self.ekf_checks.fused(self.t)

    def _on_setpoint(self, msg: Any) -> None:
        c = self.counters
        if msg.target_system not in (0, self.system_id):
            return
        frame, mask = int(msg.coordinate_frame), int(msg.type_mask)
        use_pos = (mask & POS_IGNORE) != POS_IGNORE
        use_vel = (mask & VEL_IGNORE) != VEL_IGNORE
        use_acc = (mask & ACC_IGNORE) != ACC_IGNORE
        self.setpoint_times.append(self.t)  # PX4's offboard signal counts any setpoint, in any mode
        if self.flavour == "ardupilot":
            if self.mode != COPTER_MODES["GUIDED"]:
                c.setpoints_rejected += 1
                return
            if frame not in ARDUPILOT_FRAMES:
                c.setpoints_rejected += 1
                c.stops += 1
                self._hold()
                return
            if use_pos and use_acc and not use_vel:
                c.setpoints_rejected += 1
                return
        elif frame not in PX4_FRAMES:
            c.setpoints_rejected += 1
            return
        elif ((self.mode >> 16) & 0xFF) != PX4_MAIN["OFFBOARD"]:
            self.last_setpoint_t = self.t
            c.setpoints_rejected += 1  # kept as proof of life, not flown outside OFFBOARD
            return
        pos, vel, acc = (np.array(v, dtype=float) for v in
                         ([msg.x, msg.y, msg.z], [msg.vx, msg.vy, msg.vz], [msg.afx, msg.afy, msg.afz]))
        if frame in (8, 9):  # body frames: rotate by heading; positions relative to the vehicle
            cy, sy = math.cos(self.yaw), math.sin(self.yaw)
            rot = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
            pos, vel, acc = rot @ pos, rot @ vel, rot @ acc
        if frame in (7, 8, 9):
            pos = pos + self.estimate
        self.target_pos = pos if use_pos else None
        self.target_vel = vel if use_vel else np.zeros(3)
        self.target_acc = acc if use_acc else np.zeros(3)
        use_yaw, use_yaw_rate = not mask & YAW_IGNORE, not mask & YAW_RATE_IGNORE
        self.target_yaw = float(msg.yaw) if use_yaw and math.isfinite(msg.yaw) else None
        self.target_yaw_rate = float(msg.yaw_rate) if use_yaw_rate and not use_yaw else 0.0
        self.last_setpoint_t = self.t
        c.setpoints_accepted += 1

    def setpoint_rate(self) -> float:
        """Setpoints received in the last second (Hz)."""
        recent = [t for t in self.setpoint_times if self.t - t <= 1.0]
        return float(len(recent))

    def _offboard_signal(self) -> bool:
        """Setpoints above 2 Hz for the last second (PX4's offboard proof of life)."""
        times = [t for t in self.setpoint_times if self.t - t <= 1.05]
        return len(times) > 2 and times[0] <= self.t - 0.9 and float(np.diff([*times, self.t]).max()) < 0.5

    def _hold(self) -> None:
        self.target_pos = self.estimate.copy()
        self.target_vel = np.zeros(3)
        self.target_acc = np.zeros(3)

    def _ack(self, command: int, result: int) -> None:
        self._send(self.mav.command_ack_encode(command, result))

    def text(self, severity: int, text: str) -> None:
        """A STATUSTEXT, as the autopilot words it."""
        self.statustexts.append(text)
        self._send(self.mav.statustext_encode(severity, text.encode()[:50]))

    def _flying(self) -> bool:
        return self.armed and not self.landed

    def _set_mode(self, custom_mode: int, base_mode: int = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) -> int:
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if self.flavour == "ardupilot":
            name = next((k for k, v in COPTER_MODES.items() if v == custom_mode), None)
            if name is None:
                self.text(mavlink.MAV_SEVERITY_WARNING, f"No such mode {custom_mode}")
                return mavlink.MAV_RESULT_FAILED
            if self.armed and custom_mode in COPTER_NEEDS_POSITION and not self.position_ok():
                self.text(mavlink.MAV_SEVERITY_WARNING, f"Mode change to {name} failed: requires position")
                return mavlink.MAV_RESULT_FAILED
            if custom_mode == COPTER_MODES["LAND"]:
                # ModeLand::init (ArduCopter/mode_land.cpp) initialises the horizontal controller only
                # when it is not already active: from GUIDED in the air it keeps the position target
                # and lands there, not at the estimate of that instant (one pose's noise)
                flying_to = self.target_pos is not None and self.armed and not self.landed
                self.land_hold = (self.target_pos[:2] if flying_to else self.estimate[:2]).copy()
            elif custom_mode == COPTER_MODES["GUIDED"] and self.target_pos is None:
                self._hold()
        else:
            main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
            if main not in PX4_MAIN.values():
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            if main == PX4_MAIN["OFFBOARD"] and not (self._offboard_signal() and self.position_ok()):
                self.text(mavlink.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            if main == PX4_MAIN["AUTO"] and sub == PX4_AUTO_LAND:
                self.land_hold = self.estimate[:2].copy()
        changed = custom_mode != self.mode
        self.mode = custom_mode
        if changed:
            self._send(self.heartbeat())
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_command(self, command: int, p: list[float]) -> None:
        before = (self.mode_name, self.armed, self.position_ok(), self.landed, self.setpoint_rate())
        result = self._command(command, p)
        entry = mavlink.enums["MAV_CMD"].get(command)
        name = entry.name if entry is not None else str(command)
        self.commands.append(CommandRecord(self.t, time.monotonic(), name, tuple(p), result, *before))
        if result is not None:
            self._ack(command, result)

    def _command(self, command: int, p: list[float]) -> int | None:
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm(p[0] >= 0.5, int(round(p[1])) == FORCE_MAGIC)
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            custom = int(p[1]) if self.flavour == "ardupilot" else px4_custom_mode(int(p[1]), int(p[2]))
            return self._set_mode(custom, int(p[0]))
        if command == mavlink.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(abs(p[6]))
        if command == mavlink.MAV_CMD_NAV_LAND:
            if self.flavour == "ardupilot":
                return mavlink.MAV_RESULT_UNSUPPORTED  # Copter lands by mode (LAND), not by this command
            result = self._set_mode(px4_custom_mode(PX4_MAIN["AUTO"], PX4_AUTO_LAND))
            if result == mavlink.MAV_RESULT_ACCEPTED:
                self.text(mavlink.MAV_SEVERITY_INFO, "Landing at current position")
            return result
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(int(p[0]), float(p[1]))
        if command == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if self.armed:
                return mavlink.MAV_RESULT_FAILED
            if int(p[0]) == 1:
                self._ack(command, mavlink.MAV_RESULT_ACCEPTED)
                self._flush(force=True)
                self.reboots += 1
                self._boot()
                return None
            return mavlink.MAV_RESULT_UNSUPPORTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL by the autopilot's rules (see the module docstring)."""
        entry = mavlink.mavlink_map.get(msg_id)
        name = entry.msgname if entry is not None else None
        if self.flavour == "px4":
            streams = PX4_ONBOARD_STREAMS.keys() | MODELLED | self.boot_rates.keys()
            if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT or name is None or name not in streams:
                return mavlink.MAV_RESULT_FAILED
            if interval_us < -1e-5:
                rate = 0.0
            elif interval_us > 1e-5:
                rate = 1e6 / interval_us
            else:
                rate = self.boot_rates.get(name, 0.0)
        else:
            if name is None or name not in ARDUPILOT_SENDERS | self.boot_rates.keys():
                return mavlink.MAV_RESULT_DENIED
            us = int(interval_us)
            if us == 0:
                rate = self.boot_rates.get(name, 0.0)
            elif us == -1:
                rate = 0.0
            else:
                rate = 1000.0 / (1 if us < 1000 else 60000 if us > 60_000_000 else us // 1000)
        self.rates[name] = rate
        self._next_send.setdefault(name, self.t)
        return mavlink.MAV_RESULT_ACCEPTED

    def _filler(self, name: str) -> Any:
        """A message ``name`` with every field zero (or empty), for a stream the mock does not model."""
        msg = self._fillers.get(name)
        if msg is None:
            cls = mavlink.mavlink_map[getattr(mavlink, f"MAVLINK_MSG_ID_{name}")]
            types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
            lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
            msg = self._fillers[name] = cls(**{f: b"" if types[f] == "char" else [0] * lengths[f] if lengths[f] else 0
                                               for f in cls.fieldnames})
        return msg

    def _takeoff(self, alt: float) -> int:
        if self.flavour == "px4":
            return mavlink.MAV_RESULT_UNSUPPORTED  # AUTO_TAKEOFF is not modelled (the flight climbs in OFFBOARD)
        if not self.armed or not self.landed or self.mode != COPTER_MODES["GUIDED"] or alt <= -self.estimate[2]:
            return mavlink.MAV_RESULT_FAILED
        est = self.estimate
        self.target_pos = np.array([est[0], est[1], -alt])
        self.target_vel = np.zeros(3)
        self.target_acc = np.zeros(3)
        self.last_setpoint_t = self.t
        self.taking_off = True
        return mavlink.MAV_RESULT_ACCEPTED

    def _arm(self, arm: bool, force: bool = False) -> int:
        if not arm:
            if not self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if self._flying() and not force:
                if self.flavour == "px4":
                    self.text(mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied! Not landed")
                    return mavlink.MAV_RESULT_DENIED
                return mavlink.MAV_RESULT_FAILED
            self._disarm()
            return mavlink.MAV_RESULT_ACCEPTED
        if self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if self.flavour == "px4":
            if not self.landed:
                self.text(mavlink.MAV_SEVERITY_CRITICAL, "Arming denied! Not landed")
                return mavlink.MAV_RESULT_DENIED
            if not self.position_ok():
                self.text(mavlink.MAV_SEVERITY_CRITICAL, "Arming denied! Preflight checks have failed")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        else:
            if self.arm_refusals > 0:
                self.arm_refusals -= 1
                self.text(mavlink.MAV_SEVERITY_CRITICAL, "Arm: Gyros inconsistent")
                return mavlink.MAV_RESULT_FAILED
            if not self.ev_healthy():
                self.text(mavlink.MAV_SEVERITY_CRITICAL, "Arm: VisOdom: not healthy")
                return mavlink.MAV_RESULT_FAILED
            if self.mode in COPTER_NEEDS_POSITION and not self.position_ok():
                self.text(mavlink.MAV_SEVERITY_CRITICAL, "Arm: Need Position Estimate")
                return mavlink.MAV_RESULT_FAILED
            if self.ev_yaw is not None:
                diff = (self.ev_yaw - self.yaw + math.pi) % (2 * math.pi) - math.pi
                if abs(diff) > math.radians(10):
                    self.text(mavlink.MAV_SEVERITY_CRITICAL, "Arm: VisOdom: yaw differs from AHRS")
                    return mavlink.MAV_RESULT_FAILED
        self.armed = True
        self.armed_at = self.t
        self.taking_off = False
        self._send(self.heartbeat())
        if self.target_pos is None:
            self._hold()
        return mavlink.MAV_RESULT_ACCEPTED

    def _disarm(self) -> None:
        self.armed = False
        self.taking_off = False
        self.target_pos = None
        self.target_vel = np.zeros(3)
        self.target_acc = np.zeros(3)
        self._send(self.heartbeat())

    # --- dynamics and telemetry -----------------------------------------------------------
    def step(self, dt: float) -> None:
        with self.lock:
            self.t += dt
            self._receive()
            self.ekf_checks.tick(self.t)
            self._rules()
            self._dynamics(dt)
            self._telemetry()
            self._flush()

    def _landing(self) -> bool:
        if self.flavour == "ardupilot":
            return self.mode == COPTER_MODES["LAND"]
        return self.mode == px4_custom_mode(PX4_MAIN["AUTO"], PX4_AUTO_LAND)

    def _rules(self) -> None:
        since = self.t - self.last_setpoint_t
        if self.ev_healthy():
            if self.ev_healthy_since is None:
                self.ev_healthy_since = self.t
        else:
            self.ev_healthy_since = None
        if self.armed:
            self.max_pose_gap_armed_s = max(self.max_pose_gap_armed_s, self.t - max(self.ev_last_t, self.armed_at))
        on_ground = self.true_pos[2] >= -0.02 and abs(self.true_vel[2]) < 0.05
        if on_ground:
            if self.landed_since is None:
                self.landed_since = self.t
        else:
            self.landed_since = None
        if self.taking_off and self.true_pos[2] < -0.3:
            self.taking_off = False
        if self.flavour == "ardupilot" and since > 3.0 and (self.target_vel.any() or self.target_acc.any()):
            self.target_vel = np.zeros(3)
            self.target_acc = np.zeros(3)
            self.target_pos = self.estimate.copy()
        if self.flavour == "px4":
            if ((self.mode >> 16) & 0xFF) == PX4_MAIN["OFFBOARD"] and since > 1.0:
                self.mode = px4_custom_mode(PX4_MAIN["POSCTL"])
                self._hold()
            if self.ev_fusing and self.t - self.ev_last_t > 0.4:
                self.ev_fusing = False
        if self._landing() and self.armed:
            speed = self.limits.land_speed_ms or (0.5 if self.flavour == "ardupilot" else 0.7)
            hold = self.land_hold if self.land_hold is not None else self.estimate[:2]
            self.target_pos = np.array([hold[0], hold[1], self.estimate[2] + speed * 0.5])
            self.target_vel = np.array([0.0, 0.0, speed])
            self.target_acc = np.zeros(3)
            if self.landed and self.t - self.landed_since >= (0.5 if self.flavour == "ardupilot" else 2.0):
                self._disarm()
        elif (self.armed and self.landed and not self.taking_off
              and self.t - max(self.armed_at, self.landed_since or self.t) > 10.0):
            self._disarm()  # DISARM_DELAY / COM_DISARM_PRFLT: armed on the ground without taking off
        if not self.ev_healthy():
            self.offset = self.offset + self.rng.gauss(0, 0.002) * np.array([1.0, 1.0, 0.0])

    def _grounded(self) -> bool:
        """ArduPilot on the ground in GUIDED waits for a takeoff command; PX4 climbs on setpoints."""
        return (self.flavour == "ardupilot" and self.landed_since is not None and not self.taking_off
                and not self._landing())

    def _dynamics(self, dt: float) -> None:
        lim = self.limits
        if (not self.armed or self.target_pos is None and not self.target_vel.any()) or (
                self._grounded() and self.true_pos[2] >= -0.02):
            if self.true_pos[2] < 0:  # disarmed in the air: fall to the ground
                self.true_vel = np.array([0.0, 0.0, min(self.true_vel[2] + 9.81 * dt, 5.0)])
            else:
                self.true_vel = np.zeros(3)
        else:
            est = self.estimate
            err = (self.target_pos - est) if self.target_pos is not None else np.zeros(3)
            acc = self.target_acc + lim.kp * err + lim.kd * (self.target_vel - self.true_vel)
            norm = np.linalg.norm(acc)
            if norm > lim.max_accel_ms2:
                acc *= lim.max_accel_ms2 / norm
            self.accel = acc
            self.true_vel = self.true_vel + acc * dt
            speed = np.linalg.norm(self.true_vel[:2])
            if speed > lim.max_speed_ms:
                self.true_vel[:2] *= lim.max_speed_ms / speed
        if self.armed and self.true_pos[2] < 0:
            step = self.limits.max_yaw_rate_rads * dt
            if self.target_yaw is not None:
                turn = math.remainder(self.target_yaw - self.yaw, 2 * math.pi)
            else:
                turn = self.target_yaw_rate * dt
            self.yaw = math.remainder(self.yaw + max(-step, min(step, turn)), 2 * math.pi)
        self.true_pos = self.true_pos + self.true_vel * dt
        if self.true_pos[2] > 0:
            self.true_pos[2] = 0.0
            self.true_vel[2] = min(self.true_vel[2], 0.0)

    def _due(self, name: str) -> int:
        """How many ``name`` messages are due now (more than one when its rate exceeds the step rate)."""
        rate = self.rates.get(name, 0.0)
        due_at = self._next_send.get(name, self.t)
        if rate <= 0 or self.t < due_at:
            return 0
        period = 1.0 / rate
        count = 1 + int((self.t - due_at) / period)
        self._next_send[name] = self.t + period if count == 1 or count > 10 else due_at + count * period
        return min(count, 10)

    def heartbeat(self) -> Any:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        autopilot = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA if self.flavour == "ardupilot" else mavlink.MAV_AUTOPILOT_PX4
        state = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, autopilot, base, self.mode, state)

    def landed_state(self) -> int:
        if not self.armed or self.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self._landing():
            return mavlink.MAV_LANDED_STATE_LANDING
        if self.taking_off:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _telemetry(self) -> None:
        boot_ms = int((self.t - self.boot_t) * 1000)
        if self._due("HEARTBEAT"):
            self._send(self.heartbeat())
        if n := self._due("LOCAL_POSITION_NED"):
            e = self.estimate
            v = self.true_vel
            for _ in range(n):
                self._send(self.mav.local_position_ned_encode(boot_ms, e[0], e[1], e[2], v[0], v[1], v[2]))
        if n := self._due("ATTITUDE"):
            roll = math.atan2(self.accel[1], 9.81)
            pitch = -math.atan2(self.accel[0], 9.81)
            for _ in range(n):
                self._send(self.mav.attitude_encode(boot_ms, roll, pitch, self.yaw, 0.0, 0.0, 0.0))
        if self._due("SYS_STATUS"):
            health = PREARM if self.position_ok() and (self.flavour == "px4" or self.ev_healthy()) else 0
            self._send(self.mav.sys_status_encode(PREARM, PREARM, health, 500, 12600, -1, -1, 0, 0, 0, 0, 0, 0))
        if self._due("EKF_STATUS_REPORT") and self.flavour == "ardupilot":
            flags = EKF_POSITION_FLAGS if self.position_ok() else EKF_NO_POSITION_FLAGS
            self._send(self.mav.ekf_status_report_encode(flags, 0.1, 0.1, 0.1, 0.1, 0.0))
        if self._due("EXTENDED_SYS_STATE"):
            self._send(self.mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, self.landed_state()))
        for name in self.rates:
            if name not in MODELLED:
                for _ in range(self._due(name)):
                    self._send(self._filler(name))

    def _send(self, msg: Any) -> None:
        self._outbox.append((self.t + self.faults.latency_s, msg))

    def _flush(self, force: bool = False) -> None:
        while self._outbox and (force or self._outbox[0][0] <= self.t):
            msg = self._outbox.popleft()[1]
            if self._link_down() or self.rng.random() * 100 < self.faults.loss_percent:
                continue
            try:
                self.conn.mav.send(msg)
            except OSError:
                pass  # no peer has spoken yet (udpin), or it went away

    def close(self) -> None:
        self.conn.close()


class Fleet:
    """Steps several mock vehicles from one thread at ``rate_hz``, in real time."""

    def __init__(self, vehicles: list[MockVehicle], rate_hz: float = 100.0) -> None:
        self.vehicles = vehicles
        self.dt = 1.0 / rate_hz
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fleet", daemon=True)

    def by_sysid(self, sysid: int) -> MockVehicle:
        return next(v for v in self.vehicles if v.system_id == sysid)

    def start(self) -> Fleet:
        self._thread.start()
        return self

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            for v in self.vehicles:
                v.step(self.dt)
            next_t += self.dt
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.5:
                next_t = time.monotonic()

    def true_positions_ned(self) -> np.ndarray:
        return np.array([v.true_pos.copy() for v in self.vehicles])

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        for v in self.vehicles:
            v.close()

    def __enter__(self) -> Fleet:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def free_udp_ports(count: int) -> list[int]:
    """``count`` distinct loopback UDP ports free right now."""
    import socket

    socks, ports = [], []
    for _ in range(count):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports
