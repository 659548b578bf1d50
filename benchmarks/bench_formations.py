"""Formation planning: assignment plus one synchronised ruckig plan, and the streamer's tick.

Targets: assignment + planning below 5 ms at 64 vehicles. The baseline printed beside each
is the cost of one ruckig calculate for a single vehicle in the same run. The streamer's
tick is sampling the plan plus, per vehicle, the NED conversion, encoding and sending of
one SET_POSITION_TARGET_LOCAL_NED on its own loopback link.
"""

from __future__ import annotations

import numpy as np

from benchmarks.timing import best_of
from formations import shapes
from formations.assignment import assign
from formations.trajectory import Limits, plan
from sitl.networks import compound_network
from sitl.vehicle import free_udp_ports
from uwb2mav.bridge import Bridge
from uwb2mav.bridge_config import BridgeConfig, VehicleLink
from uwb2mav.flight import FormationFlight, Mission


def main() -> None:
    one = best_of(lambda: plan(np.zeros((1, 3)), np.ones((1, 3)), Limits()), repeat=50)
    print(f"baseline: one vehicle's plan {one * 1e6:.0f} us")
    print(f"{'vehicles':>8} {'assign+plan ms':>15} {'x baseline':>10} {'tick us':>8}  (tick: 4 and 16 vehicles)")
    for n in (4, 16, 64):
        start = shapes.grid(n, 2.0, altitude_m=2.0)
        goal = shapes.polygon(n, max(4.0, 0.5 * n), centre=(1.0, 0.5), altitude_m=2.0, min_separation_m=1.0)

        def plan_all(start: np.ndarray = start, goal: np.ndarray = goal) -> object:
            a = assign(start, goal, 0.8)
            return plan(start, a.goals, Limits())

        t = best_of(plan_all, repeat=10)
        tick = streamer_tick(plan_all(), n) if n <= 16 else float("nan")
        note = "   (target < 5 ms)" if n == 64 else ""
        print(f"{n:>8} {t * 1e3:15.2f} {t / one:10.1f} {tick * 1e6:8.1f}{note}")


def streamer_tick(p: object, n: int) -> float:
    """Seconds per streaming tick for n vehicles, through FormationFlight.send_setpoint."""
    network = compound_network(n)
    vehicles = tuple(VehicleLink(k, f"udpout:127.0.0.1:{port}", k + 1, "ardupilot", "odometry")
                     for k, port in enumerate(free_udp_ports(n)))
    bridge = Bridge(BridgeConfig(network, None, "bench://", vehicles, heartbeat_hz=0.0), None)  # type: ignore[arg-type]
    flight = FormationFlight(bridge, Mission(()))

    def tick() -> None:
        for k in range(20):
            pos, vel, acc = p.at(0.05 * k)  # type: ignore[attr-defined]
            for i in range(n):
                flight.send_setpoint(i, pos[i], vel[i], acc[i])

    seconds = best_of(tick, repeat=5) / 20
    for link in bridge.vehicle_links.values():
        link.close()
    return seconds


if __name__ == "__main__":
    main()
