"""LinkHub lent wake-ups: while another thread calls ``read_due`` the hub's own thread reads
nothing (it stands by) and the messages are still read, with their arrival times; when the
calls stop, the hub's thread reads again by itself."""

from __future__ import annotations

import threading
import time

from sitl.vehicle import free_udp_ports
from uwb2mav.mavlink.mav import LinkHub, MavLink, mavutil
from uwb2mav.mavlink.telemetry import VEHICLE_MESSAGES

from .conftest import wait_until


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
        assert wait_until(lambda: all(link.latest(k + 1, "ATTITUDE") is not None for k, link in enumerate(links)))
        assert hub.drains > 0 and hub.lent == 0  # alone, the hub's thread reads
        helping.set()
        assert wait_until(lambda: hub.lent >= 3)
        own = hub.drains
        newest = [link.latest(k + 1, "ATTITUDE").time_boot_ms for k, link in enumerate(links)]
        assert wait_until(lambda: hub.lent >= 30)
        assert hub.drains == own  # stood by: every read was lent
        assert all(link.latest(k + 1, "ATTITUDE").time_boot_ms > newest[k] for k, link in enumerate(links))
        assert all(abs(time.time() - link.latest(k + 1, "ATTITUDE")._timestamp) < 2.0 for k, link in enumerate(links))
        helping.clear()
        lent = hub.lent
        assert wait_until(lambda: hub.drains > own + 3)  # after STANDBY_S without help, the hub reads again
        assert hub.lent == lent
        newest = [link.latest(k + 1, "ATTITUDE").time_boot_ms for k, link in enumerate(links)]
        assert wait_until(lambda: all(link.latest(k + 1, "ATTITUDE").time_boot_ms > newest[k]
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


def test_datagrams_whole_frames_or_not_read_as_the_frame_cutter_reads_them() -> None:
    """A datagram of one frame takes the short path, anything else (two frames, junk before one,
    a frame cut in two datagrams) the frame cutter: the same messages either way."""
    port = free_udp_ports(1)[0]
    peer = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=3, source_component=1)
    link = MavLink(f"udpout:127.0.0.1:{port}", 245, accept=VEHICLE_MESSAGES)
    try:
        link.send_heartbeat()
        assert wait_until(lambda: peer.recv_msg() is not None)
        mav = peer.mav
        att = [bytes(mav.attitude_encode(k, 0.0, 0.0, 0.1 * k, 0, 0, 0).pack(mav)) for k in range(6)]
        imu = bytes(mav.highres_imu_encode(0, *[0.0] * 13, 0, 0).pack(mav))  # not in VEHICLE_MESSAGES: skipped
        target = link.conn.port.getsockname()
        for datagram in (att[0], imu, att[1] + att[2], b"\x01\x02" + att[3], att[4][:7], att[4][7:], att[5] + imu):
            peer.port.sendto(datagram, target)
        got = []
        link._handlers[:] = [got.append]
        assert wait_until(lambda: (link.poll(), len(got) == 6 and link.stats.skipped == 2)[1])
        assert [round(m.yaw, 3) for m in got] == [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
        assert link.stats.bad_bytes == 2 and link.stats.rejected == 0 and not link._rxbuf
        assert all(abs(time.time() - m._timestamp) < 5.0 for m in got)
    finally:
        link.close()
        peer.close()
