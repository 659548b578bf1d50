"""What a real autopilot reads in an external-navigation pose, as a mock vehicle's checks.

A mock vehicle feeds every pose message (ODOMETRY, VISION_POSITION_ESTIMATE) and every
HEARTBEAT it receives to one ``ExternalNavChecks``, with its own clock (seconds), its current
position estimate and yaw (NED, metres and radians). ``on_pose`` answers whether the pose may
be fused; ``counts`` says why not, and what else the autopilot would have noticed. Each rule
names where the real autopilot has it:

- **Innovation gate scaled by the reported variance.** ArduPilot EKF3
  (``libraries/AP_NavEKF3/AP_NavEKF3_PosVelFusion.cpp``, ``FuseVelPosNED``): the horizontal
  test ratio is ``(innov_n^2 + innov_e^2) / (max(0.01 * EK3_POS_I_GATE, 1)^2 * (varInnov_n +
  varInnov_e))`` with ``varInnov = P + R`` and the position fused only below 1; for external
  navigation ``R = posErr^2`` (``extNavDataDelayed.posErr``, constrained to 0.01..10 m), and
  ArduPilot's ODOMETRY handler folds the pose covariance into that one figure,
  ``posErr = sqrt(cov[0] + cov[6] + cov[11])``. EKF3 has no separate external-nav gate: the
  ``EK3_POS_I_GATE`` percentage (default 500, five standard deviations; ``_gpsPosInnovGate``
  in ``AP_NavEKF3.cpp``) is the one applied. PX4 EKF2
  (``src/modules/ekf2/EKF/aid_sources/external_vision/ev_pos_control.cpp``, ``updateEvPos``):
  per axis, ``innov^2 / (gate^2 * (P + max(posVar, 0.01^2)))`` with ``gate =
  max(EKF2_EVP_GATE, 1)`` (default 5; ``EKF2_EV_GATE`` in releases before v1.14), ``posVar``
  from ``pose_covariance[0]`` and ``[6]`` (``mavlink_receiver.cpp``). A pose over the gate
  is not fused and counts ``innovation_rejected``. The mock's state variance ``P`` is the
  last fused pose's variance (the vehicle calls ``fused``) growing by ``STATE_VARIANCE_GROWTH``
  m^2/s, since between poses its estimate follows the true motion; before the first fused
  pose there is no gate. A moving vehicle's gate widens by its speed times
  ``LATENCY_ALLOWANCE_S`` (the EKFs compare at the pose's time of validity, the mock at arrival).
- **Covariance against the truth** (the twin's own oracle, not an autopilot rule: a mock
  knows where it really is). A pose whose error against the true position is outside its
  full 2x2 north-east covariance, NEES above the chi-square(2) 99.9 % point, counts
  ``covariance_inconsistent``; with an honest covariance that is one pose in a thousand.
  Neither EKF reads the cross term (PX4 drops it, ArduPilot sums the diagonal), so this is
  what sees a rotated, swapped or sign-flipped covariance.
- **Attitude on every message.** ArduPilot refuses to arm while the external yaw differs
  from its own by more than 10 degrees (``AP_VisualOdom_Backend`` pre-arm check, "yaw
  differs from AHRS"); PX4 EKF2 rejects an EV heading outside its innovation gate. Every pose
  whose yaw (from ``q`` for ODOMETRY, ``yaw`` for VISION_POSITION_ESTIMATE) differs from the
  vehicle's by more than ``YAW_LIMIT_RAD`` counts ``yaw_mismatch``; a NaN quaternion (no
  attitude) is not compared.
- **reset_counter.** PX4 EKF2 (``ev_control.cpp``): ``ev_reset = (ev_sample.reset_counter !=
  _ev_sample_prev.reset_counter)``, and on a reset the horizontal position is reset to the
  measurement instead of fused through the gate; ArduPilot's visual-odometry backends treat
  a changed counter as a position reset likewise. A changed counter counts ``resets`` and
  the pose is taken whatever its innovation; a horizontal jump above ``JUMP_M`` from the
  estimate without a changed counter counts ``jump_without_reset`` (and is gated as usual).
- **time_usec monotonic per link.** PX4's EKF2 takes external-vision samples into a time
  buffer only in increasing order (``estimator_interface.cpp``, ``setExtVisionData``); a
  pose whose ``time_usec`` is not after the previous one's counts ``time_not_monotonic``
  and is dropped. ``time_usec`` 0 is unstamped: PX4's timesync stamps it on arrival.
- **Companion heartbeat.** PX4's mavlink receiver marks ``heartbeat_type_onboard_controller``
  per link (``TelemetryStatus.msg``, ``HEARTBEAT_TIMEOUT_US`` 1.5 s) and the commander reports
  "Onboard controller lost"/"regained" (``Commander.cpp``, ``_onboard_controller_lost``);
  ArduPilot tracks every heartbeat's source in ``GCS_MAVLINK::handle_heartbeat``. Here a
  companion (MAV_TYPE_ONBOARD_CONTROLLER) heard once and then silent for
  ``HEARTBEAT_TIMEOUT_S`` (3 s, the project's limit) counts one ``heartbeat_lost`` event
  until it is heard again (``heartbeat_regained``); every gap between two companion
  heartbeats longer than PX4's 1.5 s (the link's onboard controller flagged absent) counts
  ``heartbeat_late``, which a 1 Hz sender never sees.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

import numpy as np

from uwb2mav.mavlink.mav import mavlink

EK3_POS_I_GATE = 500
"""ArduPilot's default, percent of a standard deviation."""
EKF2_EVP_GATE = 5.0
"""PX4's default, standard deviations."""
STATE_VARIANCE_GROWTH = 0.01
"""m^2/s added to the mock's own position variance between fused poses."""
NEES_LIMIT = 13.8155
"""chi-square, two degrees of freedom, 99.9 %."""
NEES_FLOOR_M2 = 1e-6
"""Added to the covariance's diagonal before inverting (a degenerate covariance is legal)."""
YAW_LIMIT_RAD = math.radians(10.0)
JUMP_M = 0.5
LATENCY_ALLOWANCE_S = 0.5
"""Both EKFs fuse a pose against the state at its time of validity (delayed horizon, EKF2_EV_DELAY,
VISO_DELAY_MS); the mock compares with its current estimate, so for a moving vehicle the gate
and the jump limit widen by its speed times this, to be no stricter than they are."""
HEARTBEAT_TIMEOUT_S = 3.0
HEARTBEAT_LATE_S = 1.5
"""PX4's telemetry_status HEARTBEAT_TIMEOUT_US."""
POSE_MESSAGES = ("ODOMETRY", "VISION_POSITION_ESTIMATE")


def _wrap(angle: float) -> float:
    return math.remainder(angle, 2 * math.pi)


def _yaw_of(msg: Any) -> float | None:
    if msg.get_type() == "VISION_POSITION_ESTIMATE":
        return float(msg.yaw) if math.isfinite(msg.yaw) else None
    w, x, y, z = (float(v) for v in msg.q)
    if not all(math.isfinite(v) for v in (w, x, y, z)):
        return None
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class ExternalNavChecks:
    """The checks of one vehicle's one link; ``counts`` holds every event by name."""

    def __init__(self, flavour: str = "ardupilot") -> None:
        if flavour not in ("ardupilot", "px4"):
            raise ValueError("flavour: 'ardupilot' or 'px4'")
        self.flavour = flavour
        self.counts: Counter[str] = Counter()
        self.last_nees: float = float("nan")
        self.last_test_ratio: float = float("nan")
        self._state_var = np.array([math.inf, math.inf])
        """north, east variance of the mock's estimate (m^2); infinite before the first pose"""
        self._state_t = -math.inf
        self._reset_counter: int | None = None
        self._time_usec: int | None = None
        self._heartbeat_t: float | None = None
        self._heartbeat_lost = False
        self._pending = np.array([math.inf, math.inf])
        self._truth_prev: tuple[float, np.ndarray] | None = None

    # --- heartbeats --------------------------------------------------------------------
    def on_heartbeat(self, msg: Any, t: float) -> None:
        """A HEARTBEAT heard at vehicle time ``t`` (s); only a companion's counts."""
        if int(msg.type) != mavlink.MAV_TYPE_ONBOARD_CONTROLLER:
            return
        self.counts["heartbeats"] += 1
        if self._heartbeat_t is not None and t - self._heartbeat_t > HEARTBEAT_LATE_S:
            self.counts["heartbeat_late"] += 1
        if self._heartbeat_lost:
            self.counts["heartbeat_regained"] += 1
            self._heartbeat_lost = False
        self._heartbeat_t = t

    def tick(self, t: float) -> None:
        """Call every step: notices a companion heartbeat silent for HEARTBEAT_TIMEOUT_S."""
        if self._heartbeat_t is not None and not self._heartbeat_lost and t - self._heartbeat_t > HEARTBEAT_TIMEOUT_S:
            self._heartbeat_lost = True
            self.counts["heartbeat_lost"] += 1

    @property
    def heartbeat_lost(self) -> bool:
        return self._heartbeat_lost

    # --- poses ---------------------------------------------------------------------------
    def on_pose(self, msg: Any, t: float, estimate_ned: np.ndarray, yaw_rad: float,
                true_ned: np.ndarray | None = None) -> bool:
        """True when the pose may be fused. ``estimate_ned``/``true_ned``: the vehicle's
        estimate and true position (NED, m); ``yaw_rad``: its own yaw (NED, rad)."""
        c = self.counts
        c["poses"] += 1
        pos = np.array([float(msg.x), float(msg.y)])
        cov = [float(v) for v in msg.covariance] if msg.get_type() == "VISION_POSITION_ESTIMATE" \
            else [float(v) for v in msg.pose_covariance]
        time_usec = int(msg.usec) if msg.get_type() == "VISION_POSITION_ESTIMATE" else int(msg.time_usec)
        if time_usec:
            if self._time_usec is not None and time_usec <= self._time_usec:
                c["time_not_monotonic"] += 1
                return False
            self._time_usec = time_usec
        yaw = _yaw_of(msg)
        if yaw is not None and abs(_wrap(yaw - yaw_rad)) > YAW_LIMIT_RAD:
            c["yaw_mismatch"] += 1
        if true_ned is not None and math.isfinite(cov[0]):
            self._nees(pos - np.asarray(true_ned[:2], dtype=float), cov)
        reset = int(msg.reset_counter)
        bumped = self._reset_counter is not None and reset != self._reset_counter
        self._reset_counter = reset
        innov = pos - np.asarray(estimate_ned[:2], dtype=float)
        obs_var = self._obs_variance(cov)
        lag = self._speed(t, true_ned) * LATENCY_ALLOWANCE_S
        self._pending = obs_var
        if bumped:
            c["resets"] += 1
            return True
        if float(np.hypot(*innov)) > JUMP_M + lag and math.isfinite(self._state_var[0]):
            c["jump_without_reset"] += 1
        state_var = self._state_var + STATE_VARIANCE_GROWTH * max(t - self._state_t, 0.0)
        if not math.isfinite(state_var[0]):
            return True
        var_innov = state_var + obs_var + lag**2
        if self.flavour == "ardupilot":
            gate = max(0.01 * EK3_POS_I_GATE, 1.0)
            ratio = float(innov @ innov) / (gate**2 * float(var_innov.sum()))
        else:
            gate = max(EKF2_EVP_GATE, 1.0)
            ratio = float(np.max(innov**2 / (gate**2 * var_innov)))
        self.last_test_ratio = ratio
        if ratio >= 1.0:
            c["innovation_rejected"] += 1
            return False
        return True

    def _speed(self, t: float, true_ned: np.ndarray | None) -> float:
        """Horizontal speed (m/s) of the true position between this pose and the last."""
        if true_ned is None:
            return 0.0
        now = np.asarray(true_ned[:2], dtype=float).copy()
        prev, self._truth_prev = self._truth_prev, (t, now)
        if prev is None or t <= prev[0]:
            return 0.0
        return float(np.hypot(*(now - prev[1]))) / (t - prev[0])

    def _obs_variance(self, cov: list[float]) -> np.ndarray:
        """Per-axis (north, east) observation variance, m^2, as the flavour's EKF reads it."""
        if not math.isfinite(cov[0]):
            return np.array([0.1**2, 0.1**2])
        if self.flavour == "ardupilot":
            pos_err = math.sqrt(max(cov[0] + cov[6] + cov[11], 0.0))
            r = min(max(pos_err, 0.01), 10.0) ** 2
            return np.array([r, r])
        return np.maximum(np.array([cov[0], cov[6]]), 0.01**2)

    def fused(self, t: float) -> None:
        """The vehicle fused the pose ``on_pose`` last passed: its estimate now carries that
        pose's variance."""
        self._state_var = self._pending.copy()
        self._state_t = t

    def _nees(self, err: np.ndarray, cov: list[float]) -> None:
        c2 = np.array([[cov[0], cov[1]], [cov[1], cov[6]]]) + NEES_FLOOR_M2 * np.eye(2)
        try:
            nees = float(err @ np.linalg.solve(c2, err))
        except np.linalg.LinAlgError:
            nees = math.inf
        self.last_nees = nees
        if not nees <= NEES_LIMIT:
            self.counts["covariance_inconsistent"] += 1
