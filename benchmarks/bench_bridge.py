"""The bridge end to end.

1. Processing latency from notification bytes in to MAVLink bytes out, 4 nodes: the time
   from handing the notification that closes a frame to the decoder until the last pose
   datagram of that frame has been written to its socket (frame assembly's own wait, up
   to one period, is by design and not counted). p50 and p99; target p99 < 2 ms.
2. CPU share of the bridge loop at 4 tags x 10 Hz in real time (its thread's CPU time over
   wall time; the simulated radios run in another thread). Target < 3 % of a core.

Both with the default environment (no thread variables: OpenBLAS's pool as it comes) and
with every BLAS pool limited to one thread (threadpoolctl); the per-frame solve limits its
own pools either way (uwb2mav/solver/threads.py).
"""

from __future__ import annotations

import queue
import threading
import time

import numpy as np
from threadpoolctl import threadpool_limits

from sitl.dwm_network import ErrorModel, SimulatedNetwork, static_positions
from sitl.layouts import layout
from sitl.networks import compound_network
from sitl.vehicle import free_udp_ports
from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.bridge import Bridge
from uwb2mav.bridge_config import BridgeConfig, VehicleLink
from uwb2mav.io.sources import RangeSource
from uwb2mav.ranges import Notification, Range


class QueueSource(RangeSource):
    """Ranges pushed by another thread."""

    def __init__(self, network, decoder: NotificationDecoder) -> None:  # noqa: ANN001
        self.network = network
        self.decoder = decoder
        self.queue: queue.SimpleQueue[Notification | None] = queue.SimpleQueue()

    def _recv_internal(self, timeout_s: float | None) -> list[Range] | None:
        try:
            note = self.queue.get(timeout=timeout_s)
        except queue.Empty:
            return []
        return None if note is None else self.decoder.decode(note)


def _config(network, ports):  # noqa: ANN001, ANN202
    vehicles = tuple(VehicleLink(k, f"udpout:127.0.0.1:{p}", k + 1, "ardupilot", "odometry")
                     for k, p in enumerate(ports))
    return BridgeConfig(network, None, "bench://", vehicles, heartbeat_hz=0.0)


def latency(label: str) -> None:
    network = compound_network(4)
    sim = SimulatedNetwork(network, static_positions(layout("square", 4)), ErrorModel(), seed=1)
    notes = sim.step(120.0)
    decoder = NotificationDecoder(network)
    bridge = Bridge(_config(network, free_udp_ports(4)), QueueSource(network, decoder))
    bridge.start()
    time.sleep(0.05)
    samples = []
    for when, addr, value in notes:
        t0 = time.perf_counter()
        solved = bridge.feed(decoder.decode(Notification(when, when, addr, value)))
        t1 = time.perf_counter()
        if solved:
            samples.append((t1 - t0) / len(solved))
    bridge.close()
    lat = np.array(samples[10:]) * 1e3
    print(f"[{label}] latency, notification in -> 4 poses out ({len(lat)} frames): "
          f"p50 {np.percentile(lat, 50):.3f} ms, "
          f"p99 {np.percentile(lat, 99):.3f} ms  (target p99 < 2 ms)")


def cpu_share(label: str, seconds: float = 10.0) -> None:
    network = compound_network(4)
    sim = SimulatedNetwork(network, static_positions(layout("square", 4)), ErrorModel(), seed=2)
    decoder = NotificationDecoder(network)
    source = QueueSource(network, decoder)
    bridge = Bridge(_config(network, free_udp_ports(4)), source).start()

    def radios() -> None:
        start = time.monotonic()
        while (now := time.monotonic() - start) < seconds:
            for when, addr, value in sim.step(now):
                source.queue.put(Notification(start + when, time.time(), addr, value))
            time.sleep(0.005)
        source.queue.put(None)

    producer = threading.Thread(target=radios)
    cpu0, wall0 = time.thread_time(), time.monotonic()
    producer.start()
    stats = bridge.run(lambda: False)
    cpu, wall = time.thread_time() - cpu0, time.monotonic() - wall0
    producer.join()
    bridge.close()
    print(f"[{label}] CPU, 4 tags x 10 Hz for {wall:.1f} s: {stats.frames} frames, bridge thread {cpu:.3f} s "
          f"CPU = {100 * cpu / wall:.2f} % of a core (target < 3 %)")


def main() -> None:
    latency("default environment")
    cpu_share("default environment")
    with threadpool_limits(limits=1):
        latency("BLAS 1 thread")
        cpu_share("BLAS 1 thread")


if __name__ == "__main__":
    main()
