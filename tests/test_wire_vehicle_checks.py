"""The mock vehicles' external-navigation checks (sitl/ekf_checks.py), each met by a sender
that breaks it, over real UDP. Expected values are literal."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from sitl.vehicle import MockVehicle, free_udp_ports
from uwb2mav.mavlink.mav import mavlink, mavutil

NAN = float("nan")


def _quat_yaw(yaw: float) -> list[float]:
    """[w, x, y, z] of a pure yaw rotation, written out here (not the product's helper)."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _cov(var_n: float, var_e: float, cov_ne: float = 0.0, var_d: float = 1e-4) -> list[float]:
    c = [0.0] * 21
    c[0], c[1], c[6], c[11] = var_n, cov_ne, var_e, var_d
    c[15] = c[18] = c[20] = 0.0025
    return c


class Sender:
    """A companion computer talking to a mock vehicle stepped by hand."""

    def __init__(self, flavour: str, yaw: float = 0.0, position=(1.0, 1.0, 0.0)) -> None:
        port = free_udp_ports(1)[0]
        self.v = MockVehicle(9, port, flavour, position_ned=position, yaw_rad=yaw)
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=245, source_component=191)
        self.usec = 1_000_000
        self.reset = 0

    def step(self, seconds: float, dt: float = 0.01) -> None:
        for _ in range(int(round(seconds / dt))):
            self.v.step(dt)

    def deliver(self, msg: object) -> None:
        """Send one message and step the vehicle until it has handled it (deadline 5 s)."""
        before = sum(self.v.counters.received.values())
        self.conn.mav.send(msg)
        deadline = time.monotonic() + 5.0
        while sum(self.v.counters.received.values()) == before:
            assert time.monotonic() < deadline, "message never arrived"
            time.sleep(0.001)
            self.v.step(0.01)

    def odometry(self, n: float, e: float, cov: list[float], yaw: float | None = None, usec: int | None = None,
                 reset: int | None = None) -> None:
        self.usec += 100_000
        q = _quat_yaw(self.v.yaw if yaw is None else yaw)
        self.deliver(self.conn.mav.odometry_encode(
            self.usec if usec is None else usec, mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_BODY_FRD,
            n, e, 0.0, q, NAN, NAN, NAN, NAN, NAN, NAN, cov, [NAN] * 21, self.reset if reset is None else reset,
            mavlink.MAV_ESTIMATOR_TYPE_VISION, 100))

    def settle(self, n: float = 1.0, e: float = 1.0, var: float = 1e-4, count: int = 8) -> None:
        for _ in range(count):
            self.odometry(n, e, _cov(var, var))
            self.step(0.1)

    def heartbeat(self, kind: int = mavlink.MAV_TYPE_ONBOARD_CONTROLLER) -> None:
        self.deliver(self.conn.mav.heartbeat_encode(kind, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                    mavlink.MAV_STATE_ACTIVE))

    def close(self) -> None:
        self.v.close()
        self.conn.close()


@pytest.fixture(params=["ardupilot", "px4"])
def sender(request: pytest.FixtureRequest):
    s = Sender(request.param)
    yield s
    s.close()


def test_pose_far_outside_its_sigma_is_gated_and_not_fused(sender: Sender) -> None:
    s = sender
    s.settle()
    counts = s.v.ekf_checks.counts
    assert counts["innovation_rejected"] == 0 and s.v.counters.odometry_fused >= 4
    fused = s.v.counters.odometry_fused
    s.odometry(1.4, 1.0, _cov(1e-4, 1e-4))  # 40 cm away, claiming 1 cm
    assert counts["innovation_rejected"] == 1
    assert s.v.counters.odometry_fused == fused
    assert abs(s.v.estimate[0] - 1.0) < 1e-9  # not fused: the estimate did not move
    s.odometry(1.4, 1.0, _cov(0.04, 0.04))  # the same 40 cm claiming 20 cm passes a 5-sigma gate
    assert counts["innovation_rejected"] == 1
    assert abs(s.v.estimate[0] - 1.4) < 1e-6


def test_px4_gates_per_axis_ardupilot_on_the_summed_error() -> None:
    """East claimed tight, north loose, error east: PX4 (per axis) rejects, ArduPilot (one
    posErr from the diagonal sum) accepts."""
    results = {}
    for flavour in ("ardupilot", "px4"):
        s = Sender(flavour)
        try:
            s.settle(var=1e-4)
            s.odometry(1.0, 1.25, _cov(0.09, 1e-4))
            results[flavour] = s.v.ekf_checks.counts["innovation_rejected"]
        finally:
            s.close()
    assert results == {"ardupilot": 0, "px4": 1}


def test_covariance_that_does_not_cover_the_true_error_is_counted(sender: Sender) -> None:
    s = sender
    s.settle()  # at the true position (1, 1)
    counts = s.v.ekf_checks.counts
    assert counts["covariance_inconsistent"] == 0
    # 3 cm north error; covariance long north-east/south-west, thin across: honest if the error lies along it
    s.odometry(1.03, 1.0, _cov(0.0005, 0.0005, 0.0))
    assert counts["covariance_inconsistent"] == 0
    s.odometry(1.03, 1.03, _cov(0.0005, 0.0005, 0.000499))  # error along the long axis
    assert counts["covariance_inconsistent"] == 0
    s.odometry(1.03, 0.97, _cov(0.0005, 0.0005, 0.000499))  # across it: the cross term's sign matters
    assert counts["covariance_inconsistent"] == 1


def test_yaw_on_every_message_against_the_vehicles_own() -> None:
    s = Sender("ardupilot", yaw=0.7)
    try:
        s.settle()
        counts = s.v.ekf_checks.counts
        assert counts["yaw_mismatch"] == 0
        s.odometry(1.0, 1.0, _cov(1e-4, 1e-4), yaw=0.7 + math.radians(8))
        assert counts["yaw_mismatch"] == 0
        s.odometry(1.0, 1.0, _cov(1e-4, 1e-4), yaw=0.0)  # an identity quaternion
        assert counts["yaw_mismatch"] == 1
        s.odometry(1.0, 1.0, _cov(1e-4, 1e-4), yaw=0.7 - math.radians(12))
        assert counts["yaw_mismatch"] == 2
        s.deliver(s.conn.mav.vision_position_estimate_encode(s.usec + 100_000, 1.0, 1.0, 0.0, 0.0, 0.0, 0.2,
                                                             _cov(1e-4, 1e-4), 0))
        assert counts["yaw_mismatch"] == 3
    finally:
        s.close()


def test_jump_without_reset_counter_is_an_error_a_bump_resets(sender: Sender) -> None:
    s = sender
    s.settle()
    counts = s.v.ekf_checks.counts
    s.odometry(3.0, 1.0, _cov(1e-4, 1e-4))
    assert counts["jump_without_reset"] == 1 and counts["innovation_rejected"] == 1
    assert abs(s.v.estimate[0] - 1.0) < 1e-9
    s.odometry(3.0, 1.0, _cov(1e-4, 1e-4), reset=1)
    assert counts["resets"] == 1 and counts["jump_without_reset"] == 1
    assert abs(s.v.estimate[0] - 3.0) < 1e-6  # the reset moved the estimate
    s.step(0.1)
    s.odometry(3.0, 1.0, _cov(1e-4, 1e-4), reset=1)  # and the gate now works round the new estimate
    assert counts["innovation_rejected"] == 1 and counts["resets"] == 1


def test_time_usec_must_increase_per_link(sender: Sender) -> None:
    s = sender
    s.settle()
    counts = s.v.ekf_checks.counts
    fused = s.v.counters.odometry_fused
    s.odometry(1.0, 1.0, _cov(1e-4, 1e-4), usec=s.usec - 500_000)
    s.odometry(1.0, 1.0, _cov(1e-4, 1e-4), usec=s.usec - 100_000)  # the same stamp as the last
    assert counts["time_not_monotonic"] == 2 and s.v.counters.odometry_fused == fused
    s.odometry(1.0, 1.0, _cov(1e-4, 1e-4))
    assert counts["time_not_monotonic"] == 2 and s.v.counters.odometry_fused == fused + 1


def test_companion_heartbeat_late_and_lost(sender: Sender) -> None:
    s = sender
    counts = s.v.ekf_checks.counts
    s.heartbeat(mavlink.MAV_TYPE_GCS)  # not a companion: not watched
    s.step(4.0)
    assert counts["heartbeats"] == 0 and counts["heartbeat_lost"] == 0
    for _ in range(4):
        s.heartbeat()
        s.step(1.0)
    assert counts["heartbeats"] == 4 and counts["heartbeat_late"] == 0 and counts["heartbeat_lost"] == 0
    s.step(2.5)  # 3.5 s since the last one
    assert counts["heartbeat_lost"] == 1 and s.v.ekf_checks.heartbeat_lost
    s.step(3.0)
    assert counts["heartbeat_lost"] == 1  # one event per loss
    s.heartbeat()
    assert counts["heartbeat_regained"] == 1 and not s.v.ekf_checks.heartbeat_lost
    for _ in range(3):  # 0.5 Hz: never lost for 3 s, but late every time
        s.step(2.0)
        s.heartbeat()
    assert counts["heartbeat_late"] == 4 and counts["heartbeat_lost"] == 1


def test_nan_covariance_and_nan_quaternion_are_not_judged() -> None:
    s = Sender("ardupilot", yaw=0.4)
    try:
        s.settle()
        cov = [NAN] + [0.0] * 20
        s.usec += 100_000
        s.deliver(s.conn.mav.odometry_encode(s.usec, mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_BODY_FRD,
                                             1.0, 1.0, 0.0, [NAN] * 4, NAN, NAN, NAN, NAN, NAN, NAN, cov,
                                             [NAN] * 21, 0, mavlink.MAV_ESTIMATOR_TYPE_VISION, 100))
        counts = s.v.ekf_checks.counts
        assert counts["yaw_mismatch"] == 0 and counts["covariance_inconsistent"] == 0
        assert np.isfinite(s.v.ekf_checks.last_test_ratio)
    finally:
        s.close()
