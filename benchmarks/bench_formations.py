"""Formation planning: assignment plus one synchronised ruckig plan, the streamer's tick, and
the setpoint rate the mock vehicles receive over a 60 s mission at stream_hz = 20 (target
19-21 Hz, on whatever else the machine is doing; the clock is a deadline clock).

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
    rates = setpoint_rates()
    print(f"setpoint rate at stream_hz = 20 over a 60 s hold, per vehicle (received by the mock): "
          f"{' '.join(f'{r:.2f}' for r in rates)} Hz (target 19-21)")


def setpoint_rates(hold_s: float = 60.0) -> list[float]:
    """Setpoints per second each mock vehicle accepted while four vehicles held a square."""
    import tempfile
    import time
    from pathlib import Path

    from sitl.closed_loop import build_world
    from sitl.layouts import layout
    from uwb2mav.flight import load_mission
    from uwb2mav.io.sources import DecodedSource
    from uwb2mav.network import load_network

    root = Path(__file__).resolve().parent.parent
    net = load_network(root / "examples" / "paper-square.toml")
    world = build_world(net, layout("square", 4), ekf_start_s=1.0)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "hold.toml"
        path.write_text('format = "uwb2mav-mission"\nversion = 1\nstream_hz = 20.0\n[[formations]]\n'
                        f'shape = "square"\nside_m = 3.0\ncentre = [1.5, 1.5]\nhold_s = {hold_s}\n')
        mission = load_mission(path)
    counts: dict[int, list[tuple[float, int]]] = {}
    with world.fleet:
        source = DecodedSource(world.simulated_notifications(seed=3, duration_s=hold_s + 60.0), net)
        bridge = Bridge(world.bridge_config(), source).start()
        flight = FormationFlight(bridge, mission).start()
        while not any(w.startswith("holding") for _, w in flight.log.events) and not flight.done.is_set():
            bridge.feed(source.recv(0.05) or [])
        for v in world.fleet.vehicles:
            counts[v.system_id] = [(time.monotonic(), v.counters.setpoints_accepted)]
        t_end = time.monotonic() + hold_s - 2.0
        bridge.run(lambda: time.monotonic() >= t_end or flight.done.is_set())
        for v in world.fleet.vehicles:
            counts[v.system_id].append((time.monotonic(), v.counters.setpoints_accepted))
        bridge.run(flight.done.is_set)
        flight.stop()
        bridge.close()
    return [(c[1][1] - c[0][1]) / (c[1][0] - c[0][0]) for c in counts.values()]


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
