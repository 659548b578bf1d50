"""The bridge on the wire to mock vehicles that check what an autopilot checks, with a frame
heading that is not zero, vehicles at height, and expectations written out here: literal
numbers, or a second, simple implementation in this file (never the product's ned helpers).

Layout (relative frame, metres): the quadrilateral, node 0 (0, 0), node 1 (3, 0), node 2
(0.9, 2.7), node 3 (3.75, 3.45). Heading 30 degrees: north = x cos h + y sin h, east =
x sin h - y cos h, so node 1 is at (2.598076, 1.5) NED, node 2 at (2.129423, -1.888269),
node 3 at (4.972595, -1.112788).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from sitl.dwm_network import ErrorModel, SimulatedNetwork, static_positions
from sitl.ekf_checks import POSE_MESSAGES
from sitl.source import SimulatedNotifications
from sitl.vehicle import Fleet, MockVehicle, free_udp_ports
from uwb2mav.bridge import Bridge
from uwb2mav.bridge_config import BridgeConfig, VehicleLink
from uwb2mav.io.sources import DecodedSource
from uwb2mav.solver.flags import NodeFlag

from .conftest import SentPoses

LAYOUT = np.array([[0.0, 0.0], [3.0, 0.0], [0.9, 2.7], [3.75, 3.45]])
NED_30 = {0: (0.0, 0.0), 1: (2.598076, 1.5), 2: (2.129423, -1.888269), 3: (4.972595, -1.112788)}
"""LAYOUT at heading 30 degrees, worked out by hand."""
YAW = 0.7
"""Every vehicle's own NED yaw, radians (40.1 degrees)."""
NOISE_FREE = ErrorModel(sigma_m=0.0, quantise=False)


def rotation(heading_deg: float) -> np.ndarray:
    """Relative (x, y) to (north, east): the test's own two lines, from the README's formula."""
    h = math.radians(heading_deg)
    return np.array([[math.cos(h), math.sin(h)], [math.sin(h), -math.cos(h)]])


def yaw_of(msg) -> float:  # noqa: ANN001
    if msg.get_type() == "VISION_POSITION_ESTIMATE":
        return float(msg.yaw)
    w, x, y, z = msg.q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def covariance_of(msg) -> np.ndarray:  # noqa: ANN001
    c = msg.covariance if msg.get_type() == "VISION_POSITION_ESTIMATE" else msg.pose_covariance
    return np.array([[c[0], c[1]], [c[1], c[6]]])


class RecordingVehicle(MockVehicle):
    """A mock vehicle that also keeps every pose message it handled."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.poses: list = []

    def handle(self, msg) -> None:  # noqa: ANN001
        if msg.get_type() in POSE_MESSAGES:
            self.poses.append(msg)
        super().handle(msg)


class Rig:
    """Mock vehicles at their true NED positions (by ``rotation``), a bridge wired to them."""

    def __init__(self, network, heading_deg: float, nodes: tuple[int, ...] = (0, 1, 2, 3),  # noqa: ANN001
                 flavour: str = "ardupilot", message: str = "odometry", z_m: float = 0.0,
                 layout_xyz: np.ndarray | None = None, errors: ErrorModel = NOISE_FREE, seconds: float = 3.0,
                 seed: int = 1) -> None:
        self.network = network
        self.heading_deg = heading_deg
        rot = rotation(heading_deg)
        xyz = layout_xyz if layout_xyz is not None else np.c_[LAYOUT, np.zeros(4)]
        ports = free_udp_ports(len(nodes))
        self.vehicles = {k: RecordingVehicle(20 + k, port, flavour, position_ned=(*(rot @ xyz[k, :2]), 0.0),
                                             yaw_rad=YAW)
                         for k, port in zip(nodes, ports, strict=True)}
        self.fleet = Fleet(list(self.vehicles.values())).start()
        # the vehicles stand at their take-off points, which are at the layout's heights
        links = tuple(VehicleLink(k, f"udpout:127.0.0.1:{v.port}", v.system_id, flavour, message,
                                  takeoff_height_m=float(xyz[k, 2]))
                      for k, v in self.vehicles.items())
        self.config = BridgeConfig(network, None, "sim://", links, heading_rad=math.radians(heading_deg), z_m=z_m,
                                   z_variance_m2=0.0004)
        sim = SimulatedNetwork(network, static_positions(xyz), errors, seed=seed)
        self.source = DecodedSource(SimulatedNotifications(sim, speed=1.0, duration_s=seconds), network)
        self.bridge = Bridge(self.config, self.source).start()
        self.sent = SentPoses(self.bridge)
        """The frames each vehicle got its pose for (every good frame but those with a stale ATTITUDE)."""
        self.solutions: list = []
        self.fused_errors: dict[int, list[float]] = {k: [] for k in self.vehicles}
        """Each vehicle's |estimate - truth| (m) at every frame after the tenth, while poses stream."""
        self.bridge.listeners.append(self._on_frame)

    def _on_frame(self, frame, sol) -> None:  # noqa: ANN001
        self.solutions.append(sol)
        if frame.index > 10:
            for k, v in self.vehicles.items():
                self.fused_errors[k].append(float(np.hypot(*(v.estimate[:2] - v.true_pos[:2]))))

    def wait_for_attitude(self) -> None:
        deadline = time.monotonic() + 60.0
        while not all(self.bridge.vehicle_links[k].latest(v.system_id, "ATTITUDE") is not None
                      for k, v in self.vehicles.items()):
            assert time.monotonic() < deadline, "no ATTITUDE from the vehicles"
            time.sleep(0.05)

    def run(self, min_poses: int | None = None) -> None:
        """Until the source ends, or (``min_poses``) until every vehicle was sent that many poses."""
        self.wait_for_attitude()
        if min_poses is None:
            self.bridge.run(lambda: False)
        else:
            sent = self.bridge.stats.sent
            self.bridge.run(lambda: all(sent.get(k, 0) >= min_poses for k in self.vehicles), duration_s=60.0)
        deadline = time.monotonic() + 30.0
        while any(len(v.poses) < self.bridge.stats.sent.get(k, 0) for k, v in self.vehicles.items()):
            assert time.monotonic() < deadline, "poses sent but never received"
            time.sleep(0.05)

    def close(self) -> None:
        self.bridge.close()
        self.fleet.stop()


@pytest.mark.parametrize("flavour,message", [("ardupilot", "odometry"), ("ardupilot", "vision_position_estimate"),
                                             ("px4", "odometry")])
def test_heading_height_attitude_and_covariance_on_the_wire(paper_network, flavour: str, message: str) -> None:
    rig = Rig(paper_network, 30.0, flavour=flavour, message=message, z_m=1.5, seconds=120.0)
    try:
        rig.run(min_poses=20)
    finally:
        rig.close()
    rot = rotation(30.0)
    rig.sent.assert_withheld_only_for_stale_attitude()  # on an idle machine none is withheld
    for k, v in rig.vehicles.items():
        good = [s for s in rig.solutions if s.good(k)]
        assert len(v.poses) == len(rig.sent.sent[k]) >= 20
        assert len(rig.sent.sent[k]) + len(rig.sent.withheld_ages[k]) == len(good)
        for msg, sol in zip(v.poses, rig.sent.sent[k], strict=True):
            assert msg.get_type() == ("VISION_POSITION_ESTIMATE" if message != "odometry" else "ODOMETRY")
            assert abs(msg.x - NED_30[k][0]) < 0.01 and abs(msg.y - NED_30[k][1]) < 0.01, (k, msg.x, msg.y)
            assert msg.z == pytest.approx(-1.5)
            assert abs(math.remainder(yaw_of(msg) - YAW, 2 * math.pi)) < 1e-3
            expected = rot @ sol.covariances[k] @ rot.T
            np.testing.assert_allclose(covariance_of(msg), expected, rtol=1e-4, atol=1e-9)
            c = msg.covariance if message != "odometry" else msg.pose_covariance
            assert c[11] == pytest.approx(0.0004)
        assert v.poses[0].reset_counter == 1  # the localizer's first initialisation
        counts = v.ekf_checks.counts
        assert counts["poses"] == len(v.poses)
        for bad in ("innovation_rejected", "covariance_inconsistent", "yaw_mismatch", "jump_without_reset",
                    "time_not_monotonic"):
            assert counts[bad] == 0, (k, bad, dict(counts))
        assert np.median(rig.fused_errors[k]) < 0.01  # the vehicle fused where it is


def test_node_1_covariance_lies_along_the_frame_x_axis(paper_network) -> None:
    """Node 1 is pinned to y = 0, so its covariance is a line along the frame's x axis: at 30
    degrees, along (cos 30, sin 30) north-east. Swapping north and east turns it by 90 degrees."""
    rig = Rig(paper_network, 30.0, nodes=(1,), seconds=120.0)
    try:
        rig.run(min_poses=8)
    finally:
        rig.close()
    msgs = rig.vehicles[1].poses
    assert len(msgs) >= 8
    for msg in msgs:
        cov = covariance_of(msg)
        assert cov[0, 0] > 0 and cov[0, 0] == pytest.approx(3 * cov[1, 1], rel=1e-3)  # cos^2 30 = 3 sin^2 30
        assert cov[0, 1] == pytest.approx(math.sqrt(3) * cov[1, 1], rel=1e-3)  # cos 30 sin 30 = sqrt 3 sin^2 30


def test_mirror_flagged_node_gets_nothing(paper_network) -> None:
    # without the paper's same-side convention, node 3 (two neighbours) starts MIRROR
    network = dataclasses.replace(paper_network, gauge=dataclasses.replace(paper_network.gauge, same_side=False))
    rig = Rig(network, 30.0, nodes=(3,), seconds=2.0)
    try:
        rig.run()
    finally:
        rig.close()
    # node 3 has two neighbours and no frame can tell its side: MIRROR on every frame, no pose
    assert len(rig.solutions) >= 10
    assert all(int(sol.flags[3]) & NodeFlag.MIRROR for sol in rig.solutions)
    assert rig.vehicles[3].poses == []


def test_reset_counter_bumps_with_a_reinitialised_localizer(paper_network) -> None:
    """The localizer loses every range for a frame, then finds the nodes elsewhere: the jump
    must come with a new reset_counter, which the vehicle takes as a reset, not an error."""
    rig = Rig(paper_network, 30.0, nodes=(2, 3), seconds=0.1)
    moved = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0], [3.0, 3.0]])

    def edges(xy: np.ndarray) -> dict:
        return {(i, j): float(np.hypot(*(xy[i] - xy[j]))) for i, j in paper_network.measurable_edges()}

    try:
        rig.wait_for_attitude()
        for frame in [edges(LAYOUT)] * 12 + [{}] + [edges(moved)] * 12:
            rig.bridge.publish(rig.bridge.localizer.solve(frame))
            time.sleep(0.1)
        deadline = time.monotonic() + 10.0
        while any(len(v.poses) < rig.bridge.stats.sent.get(k, 0) for k, v in rig.vehicles.items()):
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        rig.close()
    for v in rig.vehicles.values():
        counters = [m.reset_counter for m in v.poses]
        assert counters[0] == 1 and counters[-1] == 2 and sorted(set(counters)) == [1, 2]
        counts = v.ekf_checks.counts
        assert counts["resets"] == 1 and counts["jump_without_reset"] == 0, dict(counts)
    rot = rotation(30.0)
    for k, v in rig.vehicles.items():  # after the reset the estimate follows the new poses
        np.testing.assert_allclose([v.poses[-1].x, v.poses[-1].y], rot @ moved[k], atol=0.01)


def test_companion_heartbeat_at_1_hz_and_lost_when_the_bridge_stops(paper_network) -> None:
    rig = Rig(paper_network, 30.0, nodes=(2,), seconds=0.1)
    v = rig.vehicles[2]
    try:
        deadline = time.monotonic() + 20.0
        while v.ekf_checks.counts["heartbeats"] < 6:
            assert time.monotonic() < deadline, dict(v.ekf_checks.counts)
            time.sleep(0.05)
        assert v.ekf_checks.counts["heartbeat_late"] <= 1  # gaps under PX4's 1.5 s (one stall of a loaded machine)
    finally:
        rig.bridge.close()
    deadline = time.monotonic() + 15.0
    try:
        while v.ekf_checks.counts["heartbeat_lost"] == 0:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        rig.fleet.stop()
    assert v.ekf_checks.counts["heartbeat_lost"] == 1


def test_mixed_heights_ground_nodes_at_0_vehicles_at_z_m(paper_network) -> None:
    """Nodes 0 and 1 stand on the ground; nodes 2 and 3 are vehicles standing on 1.5 m
    platforms (``takeoff_height_m``, their LOCAL_POSITION_NED z 0), the bridge's z_m: their
    slant ranges to the ground nodes are reduced with those heights, so they are placed at
    their horizontal positions (taken as horizontal, node 2 was 0.39 m out)."""
    xyz = np.c_[LAYOUT, [0.0, 0.0, 1.5, 1.5]]
    rig = Rig(paper_network, 30.0, nodes=(2, 3), z_m=1.5, layout_xyz=xyz, seconds=120.0)
    try:
        rig.run(min_poses=5)
    finally:
        rig.close()
    for k, v in rig.vehicles.items():
        assert len(v.poses) >= 5
        last = v.poses[-1]
        assert math.hypot(last.x - NED_30[k][0], last.y - NED_30[k][1]) < 0.05, (k, last.x, last.y)
