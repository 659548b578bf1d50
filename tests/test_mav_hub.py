"""LinkHub lent wake-ups: while another thread calls ``read_due`` the hub's own thread reads
nothing (it stands by) and the messages are still read, with their arrival times; when the
calls stop, the hub's thread reads again by itself."""

from __future__ import annotations

import threading
import time

from sitl.vehicle import free_udp_ports
from uwb2mav.mavlink.mav import LinkHub, MavLink, mavutil
from uwb2mav.mavlink.telemetry import VEHICLE_MESSAGES


def _wait(cond, timeout_s: float = 15.0) -> bool:  # noqa: ANN001
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_read_due_takes_over_the_reading_and_the_hub_resumes_when_it_stops() -> None:
    ports = free_udp_ports(2)
    peers = [mavutil.mavlink_connection(f"udpin:127.0.0.1:{p}", source_system=k + 1, source_component=1)
             for k, p in enumerate(ports)]
    links = [MavLink(f"udpout:127.0.0.1:{p}", 245, accept=VEHICLE_MESSAGES, name=f"l{k}") for k, p in enumerate(ports)]
    hub = LinkHub(links, heartbeat_hz=5.0, batch_s=0.02)
    hub.STANDBY_S = 3.0  # generous: a helper delayed by a loaded machine still counts as present
    hub.STARTUP_S = 0.0
    stop, helping = threading.Event(), threading.Event()
    boot = [0]

    def vehicles() -> None:  # each peer streams ATTITUDE with a rising boot time
        while not stop.is_set():
            boot[0] += 10
            for k, peer in enumerate(peers):
                peer.mav.send(peer.mav.attitude_encode(boot[0], 0.0, 0.0, float(k), 0, 0, 0))  # none before a client
                peer.recv_msg()  # the links' heartbeats make them the peer's clients
            time.sleep(0.01)

    def helper() -> None:
        while not stop.is_set():
            if helping.is_set():
                hub.read_due()
            time.sleep(0.01)

    threads = [threading.Thread(target=vehicles, daemon=True), threading.Thread(target=helper, daemon=True)]
    hub.start()
    for t in threads:
        t.start()
    try:
        assert _wait(lambda: all(link.latest(k + 1, "ATTITUDE") is not None for k, link in enumerate(links)))
        assert hub.drains > 0 and hub.lent == 0  # alone, the hub's thread reads
        helping.set()
        assert _wait(lambda: hub.lent >= 3)
        own = hub.drains
        newest = [link.latest(k + 1, "ATTITUDE").time_boot_ms for k, link in enumerate(links)]
        assert _wait(lambda: hub.lent >= 30)
        assert hub.drains == own  # stood by: every read was lent
        assert all(link.latest(k + 1, "ATTITUDE").time_boot_ms > newest[k] for k, link in enumerate(links))
        assert all(abs(time.time() - link.latest(k + 1, "ATTITUDE")._timestamp) < 2.0 for k, link in enumerate(links))
        helping.clear()
        lent = hub.lent
        assert _wait(lambda: hub.drains > own + 3)  # after STANDBY_S without help, the hub reads again
        assert hub.lent == lent
        newest = [link.latest(k + 1, "ATTITUDE").time_boot_ms for k, link in enumerate(links)]
        assert _wait(lambda: all(link.latest(k + 1, "ATTITUDE").time_boot_ms > newest[k]
                                 for k, link in enumerate(links)))
    finally:
        stop.set()
        for t in threads:
            t.join(2.0)
        hub.stop()
        for link in links:
            link.close()
        for peer in peers:
            peer.close()
