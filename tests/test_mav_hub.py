"""LinkHub lent wake-ups: while another thread calls ``read_due`` the hub's own thread reads
nothing (it stands by) and the messages are still read, with their arrival times; when the
calls stop, the hub's thread reads again by itself. A drain's poll rounds, and links of every
kind read by the hub (udpout, udpin, TCP)."""

from __future__ import annotations

import select
import socket
import threading
import time

from sitl.vehicle import free_udp_ports
from uwb2mav.mavlink.mav import LinkHub, MavLink, mavlink, mavutil
from uwb2mav.mavlink.telemetry import VEHICLE_MESSAGES, VehicleState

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


def _pair(link: MavLink, peer) -> tuple:  # noqa: ANN001
    """The link's socket address, once the peer (a udpin connection) has heard it: where its datagrams go."""
    link.send_heartbeat()
    assert wait_until(lambda: peer.recv_msg() is not None)
    return link.conn.port.getsockname()


def test_one_drain_reads_a_burst_longer_than_a_poll_round_on_every_link() -> None:
    """Each poll round reads one datagram of each ready link: a drain goes on until nothing waits,
    so what had arrived when it began is all read by it, in order, skipped frames counted; a burst
    beyond ``ROUNDS`` datagrams a link is finished by the next drain."""
    ports = free_udp_ports(3)
    peers = [mavutil.mavlink_connection(f"udpin:127.0.0.1:{p}", source_system=k + 1, source_component=1)
             for k, p in enumerate(ports)]
    links = [MavLink(f"udpout:127.0.0.1:{p}", 245, accept=VEHICLE_MESSAGES, name=f"l{k}") for k, p in enumerate(ports)]
    states = [VehicleState(link, k + 1) for k, link in enumerate(links)]
    hub = LinkHub(links, heartbeat_hz=0.0)  # its thread not started: only read_due reads
    try:
        targets = [_pair(link, peer) for link, peer in zip(links, peers, strict=True)]
        got: list[list] = [[] for _ in links]
        for link, mine in zip(links, got, strict=True):
            link.on_message(mine.append)
        imu = bytes(peers[0].mav.highres_imu_encode(0, *[0.0] * 13, 0, 0).pack(peers[0].mav))
        sizes = (12, 3, 0)
        begun = time.time()
        for k, (peer, target) in enumerate(zip(peers, targets, strict=True)):
            for i in range(sizes[k]):
                peer.port.sendto(bytes(peer.mav.attitude_encode(i, 0.0, 0.0, 0.01 * i, 0, 0, 0).pack(peer.mav)), target)
                if k == 0 and i % 4 == 1:
                    peer.port.sendto(imu, target)
        assert wait_until(lambda: select.select([links[0].conn.port], [], [], 0)[0])
        assert hub.read_due() and hub.lent == 1
        late = [[] for _ in links]
        for link, mine, rest in zip(links, got, late, strict=True):
            link._handlers[-1] = rest.append
            assert wait_until(lambda link=link, mine=mine, rest=rest, n=sizes[links.index(link)]:
                              (link.poll(), len(mine) + len(rest) == n)[1])
            assert all(m._timestamp >= begun for m in rest)  # left over only what came after the drain began
        assert len(got[0]) > 1  # more than one round
        for k, (mine, rest) in enumerate(zip(got, late, strict=True)):
            assert [m.time_boot_ms for m in mine + rest] == list(range(sizes[k]))
        assert links[0].stats.skipped_ids == {mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: 3}
        assert [s.attitude.time_boot_ms if s.attitude else None for s in states] == [11, 2, None]
        burst = LinkHub.ROUNDS + 5
        got[0].clear()
        links[0]._handlers[-1] = got[0].append
        for i in range(burst):
            peers[0].port.sendto(bytes(peers[0].mav.attitude_encode(i, 0.0, 0.0, 0.0, 0, 0, 0).pack(peers[0].mav)),
                                 targets[0])
        assert wait_until(lambda: select.select([links[0].conn.port], [], [], 0)[0])
        hub.read_due()
        assert len(got[0]) <= LinkHub.ROUNDS
        assert wait_until(lambda: (hub.read_due(), len(got[0]) == burst)[1])
        assert [m.time_boot_ms for m in got[0]] == list(range(burst))
    finally:
        for link in links:
            link.close()
        for peer in peers:
            peer.close()


def test_a_udpin_link_read_by_the_hub_answers_every_peer_that_spoke() -> None:
    port = free_udp_ports(1)[0]
    link = MavLink(f"udpin:127.0.0.1:{port}", 245, accept=VEHICLE_MESSAGES, name="in")
    hub = LinkHub([link], heartbeat_hz=0.0)
    peers = [mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=k + 1, source_component=1)
             for k in range(2)]
    try:
        def heard_back(peer) -> bool:  # noqa: ANN001
            link.send_heartbeat()
            time.sleep(0.01)
            m = peer.recv_msg()
            return m is not None and m.get_srcSystem() == 245

        for k, peer in enumerate(peers):
            peer.mav.send(peer.mav.heartbeat_encode(2, 3, 0, 0, 4))
            assert wait_until(lambda k=k: (hub.read_due(), link.latest(k + 1, "HEARTBEAT") is not None)[1])
            assert len(link.conn.clients) == k + 1
            assert wait_until(lambda peer=peer: heard_back(peer))
        assert wait_until(lambda: heard_back(peers[0]))  # the first one still answered
    finally:
        link.close()
        for peer in peers:
            peer.close()


def test_a_tcp_link_read_by_the_hub_goes_through_the_frame_cutter() -> None:
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    link = MavLink(f"tcp:127.0.0.1:{server.getsockname()[1]}", 245, accept=VEHICLE_MESSAGES, name="tcp")
    state = VehicleState(link, 3)
    hub = LinkHub([link], heartbeat_hz=0.0)
    conn, _ = server.accept()
    try:
        sender = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
        att = [bytes(sender.attitude_encode(k + 1, 0.5, 0.5, 0.1 * k, 0.1, 0.1, 0.1).pack(sender)) for k in range(3)]
        imu = bytes(sender.highres_imu_encode(0, *[0.0] * 13, 0, 0).pack(sender))
        stream = att[0] + imu + att[1] + att[2]
        assert len(att[0]) == 40  # not trimmed: the first 20 bytes are half a frame
        got = []
        link.on_message(got.append)
        conn.sendall(stream[:20])
        assert wait_until(lambda: (hub.read_due(), link.stats.skipped == 0 and len(link._rxbuf) == 20)[1])
        conn.sendall(stream[20:])
        assert wait_until(lambda: (hub.read_due(), len(got) == 3)[1])
        assert [round(m.yaw, 3) for m in got] == [0.0, 0.1, 0.2] and link.stats.skipped == 1
        assert state.attitude is got[-1] and state.age("ATTITUDE") < 5.0
    finally:
        link.close()
        conn.close()
        server.close()
