"""A closed-loop world: mock vehicles, the simulated DWM1001 network flying with them, and
a bridge config wired to them.

The world frame is the relative frame of the starting layout (node 0 at the origin, node
1 on +x, z up); a vehicle's local NED is that frame with heading 0 (north = x, east = -y).
Heights follow the bridge's rule (``Bridge.node_heights``): a node that is not a vehicle stands
at its network-file height; a vehicle's antenna is at its node's network height (its take-off
height) plus its altitude above where it took off (minus its NED down), so the simulated radios
range the 3-D slant distances the bridge reduces with the vehicles' LOCAL_POSITION_NED.

``build_world(..., process=True)`` steps the vehicles in a child process (``sitl.fleet_process``),
as a flight controller runs on its own processor: a loaded machine then cannot freeze the world
by starving a fleet thread that shares the bridge's GIL.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from uwb2mav.bridge_config import BridgeConfig, GroundStation, VehicleLink
from uwb2mav.mavlink.ned import ned_to_relative
from uwb2mav.network import Network
from uwb2mav.solver.calibration import Calibration

from .dwm_network import ErrorModel, SimulatedNetwork
from .fleet_process import ProcessFleet, RemoteVehicle, VehicleSpec
from .source import SimulatedNotifications
from .vehicle import Faults, Fleet, MockVehicle, free_udp_ports


@dataclass
class World:
    network: Network
    fleet: Fleet | ProcessFleet
    node_of_vehicle: dict[int, int]
    """system id -> node"""
    fixed_xyz: np.ndarray
    """(N, 3) positions of nodes that are not vehicles (world frame, z up); a vehicle's row holds
    its take-off height."""

    def true_positions(self, _t: float = 0.0, ago_s: float = 0.0) -> np.ndarray:
        """(N, 3) true antenna positions in the world frame, z up, metres; ``ago_s`` seconds ago
        (the vehicles carried back along their velocity)."""
        out = self.fixed_xyz.copy()
        now = time.monotonic()
        for v in self.fleet.vehicles:
            k = self.node_of_vehicle[v.system_id]
            if isinstance(v, RemoteVehicle):  # its last step's state, carried to ago_s before now
                _, stepped, pos, vel = v.kinematics()
                ned = pos + vel * (now - ago_s - stepped)
            else:
                ned = v.true_pos - v.true_vel * ago_s
            x, y, up = ned_to_relative(*ned, 0.0)
            out[k] = (x, y, self.fixed_xyz[k, 2] + up)
        return out

    def vehicle(self, node: int) -> MockVehicle | RemoteVehicle:
        sysid = next(s for s, n in self.node_of_vehicle.items() if n == node)
        return self.fleet.by_sysid(sysid)

    def simulated_notifications(self, errors: ErrorModel | None = None, seed: int = 0, speed: float | None = 1.0,
                                duration_s: float | None = None) -> SimulatedNotifications:
        notes: SimulatedNotifications | None = None

        def at(t: float) -> np.ndarray:
            # a range is stamped at its simulated time; a busy loop may compute it later, after
            # the vehicles moved on: take them back to that time
            late = time.monotonic() - notes._start - t if notes is not None and speed == 1.0 else 0.0
            return self.true_positions(t, min(max(late, 0.0), 0.5))

        sim = SimulatedNetwork(self.network, at, errors or ErrorModel(), seed=seed)
        notes = SimulatedNotifications(sim, speed=speed, duration_s=duration_s)
        return notes

    def bridge_config(self, source: str = "sim://", profile: str = "ardupilot", calibration: Calibration | None = None,
                      ground_stations: tuple[GroundStation, ...] = (), **kwargs: object) -> BridgeConfig:
        vehicles = tuple(
            VehicleLink(self.node_of_vehicle[v.system_id], f"udpout:127.0.0.1:{v.port}", v.system_id, profile,
                        "odometry")
            for v in self.fleet.vehicles)
        return BridgeConfig(self.network, calibration, source, vehicles, ground_stations, **kwargs)  # type: ignore[arg-type]


def build_world(network: Network, layout_xy: np.ndarray, flavour: str = "ardupilot", altitude_m: float = 0.0,
                faults: dict[int, Faults] | None = None, rate_hz: float = 100.0, ekf_start_s: float = 3.0,
                stream_on_request: bool = False, process: bool = False) -> World:
    """A mock vehicle for every node with a MAVLink system id, at its layout position; its
    EKF has a position ``ekf_start_s`` after the poses start. ``process``: the fleet runs in a
    child process (``ProcessFleet``), else in a thread of this one (``Fleet``)."""
    nodes = [n for n in network.nodes if n.mavlink_system_id is not None]
    ports = free_udp_ports(len(nodes))
    fixed = np.c_[np.asarray(layout_xy, dtype=float)[:, :2], network.heights()]
    specs = []
    for node, port in zip(nodes, ports, strict=True):
        x, y = layout_xy[node.id]
        specs.append(VehicleSpec(node.mavlink_system_id, port, flavour, (float(x), float(-y), -altitude_m),  # type: ignore[arg-type]
                                 faults=(faults or {}).get(node.id), ekf_start_s=ekf_start_s,
                                 stream_on_request=stream_on_request))
    fleet = ProcessFleet(specs, rate_hz) if process else Fleet([s.build() for s in specs], rate_hz)
    return World(network, fleet, {n.mavlink_system_id: n.id for n in nodes}, fixed)  # type: ignore[misc]
