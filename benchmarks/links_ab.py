"""Interleaved A/B of the bridge's inbound MAVLink path: this tree's ``LinkHub`` + ``MavLink`` +
``VehicleState`` against those of another git revision, in one process, on the same datagrams.

``python -m benchmarks.links_ab bridge [REV] [RUNS]`` instead measures inside the real bridge
(``in_bridge``): not in one process, so only for confirmation.

``python -m benchmarks.links_ab [REV] [ROUNDS] [STREAMS]`` (REV default ``9422b4c``, ROUNDS
default 1500, STREAMS ``ardupilot`` (default) or ``px4``): the revision's ``uwb2mav`` package
is exported as ``fit_ab.export`` does. Four "vehicles" (plain UDP sockets on 127.0.0.1, system
ids 1-4) send real pymavlink-packed frames, one datagram each as an autopilot sends them, to
an old and a new link each (``udpout`` links, read by a hub of each code: ``read_due``, as the
bridge's loop calls it, some 44 times a second). Each round stands for one of the loop's
wake-ups (1/44 s of the vehicles' streams): the messages due in it go out to both sides, the
process sleeps ``PAUSE_S`` (caches about as cold as between the loop's wake-ups), then each
side drains, which first alternating. Streams: ``ardupilot``, what ArduPilot Copter sends once
the bridge's ``StreamKeeper`` asked (``NEEDED_STREAMS``) plus a skipped message; ``px4``, PX4's
onboard streams (``sitl.vehicle.PX4_ONBOARD_STREAMS``) with the needed ones at their requested
rates, the rest skipped undecoded.

Printed: the thread CPU time of a timed drain (``read_due``), p50 / p99 / mean, and per
message (a drain's CPU over the datagrams it read; rounds with none left out), old, new, and
the ratio new/old. The first rounds (up to 300, untimed) also hand every message to a recording
handler and assert that both sides saw the same messages (type, header, every field, frame
bytes) with arrival times within 50 ms of each other; the timed rounds run with the bridge's own
handlers only (``VehicleState``); at the end both sides' link counts (``skipped_ids`` ...) and
vehicle states must be the same.
"""

from __future__ import annotations

import importlib
import io
import os
import random
import socket
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from benchmarks.fit_ab import ALIAS, export

PAUSE_S = 0.01
"""Sleep between rounds (seconds)."""
DRAINS_HZ = 44.0
"""The bridge loop's ``read_due`` calls a second at 4 tags x 10 Hz (``bench_bridge``)."""
ARDUPILOT = {"ATTITUDE": 20.0, "LOCAL_POSITION_NED": 10.0, "EKF_STATUS_REPORT": 2.0, "EXTENDED_SYS_STATE": 2.0,
             "SYS_STATUS": 1.0, "HEARTBEAT": 1.0, "TIMESYNC": 1.0}


def _streams(kind: str) -> dict[str, float]:
    if kind == "ardupilot":
        return dict(ARDUPILOT)
    from sitl.vehicle import PX4_ONBOARD_STREAMS
    from uwb2mav.mavlink.telemetry import streams_for
    return {**PX4_ONBOARD_STREAMS, **streams_for("px4")}


def _encoder(mav: Any, name: str, rng: random.Random) -> bytes:
    """One frame of ``name`` packed by pymavlink, with random values for the modelled messages."""
    u = rng.uniform
    boot = int(time.monotonic() * 1000) & 0xFFFFFFFF
    if name == "ATTITUDE":
        msg = mav.attitude_encode(boot, u(-0.2, 0.2), u(-0.2, 0.2), u(-3, 3), u(-1, 1), 0.0, u(-1, 1))
    elif name == "LOCAL_POSITION_NED":
        msg = mav.local_position_ned_encode(boot, u(-5, 5), u(-5, 5), u(-3, 0), u(-1, 1), u(-1, 1), 0.0)
    elif name == "HEARTBEAT":
        msg = mav.heartbeat_encode(2, 3, 81 | rng.choice((0, 128)), rng.randrange(20), 4)
    elif name == "SYS_STATUS":
        msg = mav.sys_status_encode(1 << 28, 1 << 28, rng.choice((0, 1 << 28)), 500, 12600, -1, -1, 0, 0, 0, 0, 0, 0)
    elif name == "EKF_STATUS_REPORT":
        msg = mav.ekf_status_report_encode(rng.randrange(1 << 10), 0.1, 0.1, 0.1, 0.1, 0.0)
    elif name == "EXTENDED_SYS_STATE":
        msg = mav.extended_sys_state_encode(0, rng.randrange(5))
    else:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink
        cls = mavlink.mavlink_map[getattr(mavlink, f"MAVLINK_MSG_ID_{name}")]
        types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        msg = cls(**{f: b"" if types[f] == "char" else [0] * lengths[f] if lengths[f] else 0 for f in cls.fieldnames})
    return bytes(msg.pack(mav))


class Side:
    """Four links of one code's ``MavLink``, a ``LinkHub`` over them (its thread not started:
    only ``read_due`` reads) and a ``VehicleState`` each; every message a link hands its handlers
    is kept (``seen``)."""

    def __init__(self, mav: ModuleType, telemetry: ModuleType, vehicles: list[socket.socket]) -> None:
        self.links = [mav.MavLink(f"udpout:127.0.0.1:{v.getsockname()[1]}", 245, accept=telemetry.VEHICLE_MESSAGES,
                                  name=f"v{k}") for k, v in enumerate(vehicles)]
        self.states = [telemetry.VehicleState(link, k + 1) for k, link in enumerate(self.links)]
        self.seen: list[list[Any]] = [[] for _ in self.links]
        for link, seen in zip(self.links, self.seen, strict=True):
            link.on_message(seen.append)
            link.send_heartbeat()  # binds the link's socket: the vehicle's datagrams go there
        self.addrs = [link.conn.port.getsockname() for link in self.links]
        self.hub = mav.LinkHub(self.links, heartbeat_hz=0.0)
        self.cpu: list[float] = []

    def drain(self, timed: bool) -> None:
        t0 = time.thread_time()
        self.hub.read_due()
        if timed:
            self.cpu.append(time.thread_time() - t0)

    def unrecord(self) -> None:
        """Leave only the ``VehicleState`` handlers (the bridge's own) for the timed rounds."""
        for link, seen in zip(self.links, self.seen, strict=True):
            link._handlers.remove(seen.append)

    def close(self) -> None:
        for link in self.links:
            link.close()


def _compare_messages(old: Side, new: Side) -> int:
    """Both sides handed their handlers the same messages; the count compared."""
    count = 0
    for k, (a, b) in enumerate(zip(old.seen, new.seen, strict=True)):
        assert len(a) == len(b), f"vehicle {k + 1}: {len(a)} messages old, {len(b)} new"
        for x, y in zip(a, b, strict=True):
            assert x.get_type() == y.get_type() and x.to_dict() == y.to_dict(), (x, y)
            assert vars(x.get_header()) == vars(y.get_header()), (vars(x.get_header()), vars(y.get_header()))
            assert (x.get_crc(), x.get_msgId(), x.get_srcSystem(), x.get_srcComponent(), x.get_seq()) == \
                (y.get_crc(), y.get_msgId(), y.get_srcSystem(), y.get_srcComponent(), y.get_seq())
            assert bytes(x.get_msgbuf()) == bytes(y.get_msgbuf()) and bytes(x.get_payload()) == bytes(y.get_payload())
            assert abs(x._timestamp - y._timestamp) < 0.05
            count += 1
    return count


def _compare_states(old: Side, new: Side) -> None:
    """Both sides' links counted the same and their vehicle states ended the same."""
    for a, b in zip(old.links, new.links, strict=True):
        assert a.stats.skipped_ids == b.stats.skipped_ids and a.stats.by_type == b.stats.by_type
        assert (a.stats.received, a.stats.rejected, a.stats.skipped) == (b.stats.received, b.stats.rejected,
                                                                          b.stats.skipped)
    for a, b in zip(old.states, new.states, strict=True):
        for name in ("custom_mode", "armed", "autopilot", "ekf_flags", "landed_state", "sensors_present",
                     "sensors_health", "reboots"):
            assert getattr(a, name) == getattr(b, name), name
        assert a.lpn.to_dict() == b.lpn.to_dict() and a.attitude.to_dict() == b.attitude.to_dict()
        assert a.arrived.keys() == b.arrived.keys()
        assert all(abs(a.arrived[n] - b.arrived[n]) < 0.05 for n in a.arrived)


def _pct(values: np.ndarray) -> str:
    return f"p50 {np.percentile(values, 50):6.1f}  p99 {np.percentile(values, 99):6.1f}  mean {values.mean():6.1f} us"


def main(rev: str = "9422b4c", rounds: int = 1500, kind: str = "ardupilot") -> None:
    from uwb2mav.mavlink import mav as new_mav
    from uwb2mav.mavlink import telemetry as new_telemetry

    rng = random.Random(5)
    streams = _streams(kind)
    with tempfile.TemporaryDirectory() as tmp:
        export(rev, Path(tmp))
        old_mav = importlib.import_module(f"{ALIAS}.mavlink.mav")
        old_telemetry = importlib.import_module(f"{ALIAS}.mavlink.telemetry")
        vehicles = []
        for _ in range(4):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
            sock.setblocking(False)
            vehicles.append(sock)
        packers = [new_mav.mavlink.MAVLink(None, srcSystem=k + 1, srcComponent=1) for k in range(4)]
        old, new = Side(old_mav, old_telemetry, vehicles), Side(new_mav, new_telemetry, vehicles)
        phase = {(k, n): rng.random() / r for k in range(4) for n, r in streams.items()}
        counts: list[int] = []
        dt = 1.0 / DRAINS_HZ
        checked = min(300, rounds // 4)
        compared = 0
        for r in range(checked + rounds):
            if r == checked:  # the first rounds check every message, untimed; then only the bridge's handlers
                compared = _compare_messages(old, new)
                old.unrecord()
                new.unrecord()
            t0, t1 = r * dt, (r + 1) * dt
            sent = 0
            for k, vehicle in enumerate(vehicles):
                for name, rate in streams.items():
                    first = phase[(k, name)]
                    due = int(np.floor((t1 - first) * rate)) - int(np.floor((t0 - first) * rate))
                    for _ in range(due):
                        frame = _encoder(packers[k], name, rng)
                        vehicle.sendto(frame, old.addrs[k])
                        vehicle.sendto(frame, new.addrs[k])
                        sent += 1
            if r >= checked:
                counts.append(sent)
            time.sleep(PAUSE_S)
            for side in (old, new) if r % 2 else (new, old):
                side.drain(r >= checked)
        _compare_states(old, new)
        n = np.array(counts, dtype=float)
        print(f"[links A/B, {kind} streams, 4 vehicles, {rounds} timed drains, {n.sum() / rounds * DRAINS_HZ:.0f} "
              f"datagrams/s at {DRAINS_HZ:.0f} drains/s; {compared} decoded messages of {checked} untimed drains "
              f"compared equal, then the final states; old = {rev}; pause {PAUSE_S * 1e3:.0f} ms]")
        stats = {}
        for name, side in (("old", old), ("new", new)):
            cpu = np.array(side.cpu) * 1e6
            per = cpu[n > 0] / n[n > 0]
            stats[name] = cpu, per
            print(f"  {name}: drain {_pct(cpu)};  per message {_pct(per)}")
        (oc, op), (nc, np_) = stats["old"], stats["new"]

        def ratio(a: np.ndarray, b: np.ndarray, q: float) -> float:
            return float(np.percentile(a, q) / np.percentile(b, q))
        print(f"  new/old: drain p50 {ratio(nc, oc, 50):.2f}, p99 {ratio(nc, oc, 99):.2f}, mean "
              f"{nc.mean() / oc.mean():.2f}; per message p50 {ratio(np_, op, 50):.2f}, p99 {ratio(np_, op, 99):.2f}; "
              f"total CPU {nc.sum() / oc.sum():.2f}")
        old.close()
        new.close()
        for v in vehicles:
            v.close()


_IN_BRIDGE = """
import sys, time
import numpy as np
from uwb2mav.mavlink import mav
from benchmarks import bench_bridge
if __name__ == "__main__":
    cpu = []
    original = mav.LinkHub.read_due
    def read_due(self):
        t0 = time.thread_time()
        try:
            return original(self)
        finally:
            cpu.append(time.thread_time() - t0)
    mav.LinkHub.read_due = read_due
    flavour, streams = sys.argv[1:3]
    bench_bridge.cpu_share("read_due timed", flavour, streams, "after")
    c = np.array(cpu[50:]) * 1e6
    print(f"{len(c)} {np.percentile(c, 50):.1f} {np.percentile(c, 99):.1f} {c.mean():.1f}")
"""


def in_bridge(rev: str = "9422b4c", runs: int = 2) -> None:
    """The thread CPU time of each ``LinkHub.read_due`` call inside ``bench_bridge``'s real-time CPU
    run (4 tags x 10 Hz, mock vehicles in a child process; the first 50 calls left out), for the
    whole tree of git revision ``rev`` (``git archive``) and for this tree, each in a process of
    its own, alternating, ``runs`` times each, for ArduPilot Copter and PX4 onboard streams:
    p50 / p99 / mean (us) and the ratios of the medians over the runs."""
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp, tempfile.TemporaryDirectory() as here:
        blob = subprocess.run(["git", "-C", str(root), "archive", rev, "uwb2mav", "sitl", "benchmarks"], check=True,
                              capture_output=True).stdout
        with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
            tar.extractall(tmp, filter="data")
        script = Path(here) / "in_bridge.py"  # not in either tree: its folder comes first on sys.path
        script.write_text(_IN_BRIDGE)
        for flavour, streams in (("ardupilot", "ArduPilot Copter"), ("px4", "PX4 onboard")):
            got: dict[str, list[list[float]]] = {"old": [], "new": []}
            for r in range(2 * runs):
                name, tree = (("old", tmp), ("new", str(root)))[r % 2]
                out = subprocess.run([sys.executable, str(script), flavour, streams], cwd=tree, capture_output=True,
                                     text=True, env={**os.environ, "PYTHONPATH": tree}, timeout=300)
                got[name].append([float(v) for v in out.stdout.split("\n")[-2].split()])
            line = {n: np.median(np.array(v), axis=0) for n, v in got.items()}
            print(f"[read_due in the bridge, {streams}, {runs} runs each: calls, p50, p99, mean (us)] "
                  f"old {rev} {line['old'][1:].round(1).tolist()}  new {line['new'][1:].round(1).tolist()}  "
                  f"new/old p50 {line['new'][1] / line['old'][1]:.2f}, mean {line['new'][3] / line['old'][3]:.2f}")


if __name__ == "__main__":
    args = sys.argv[1:]
    if args and args[0] == "bridge":
        in_bridge(args[1] if len(args) > 1 else "9422b4c", int(args[2]) if len(args) > 2 else 2)
        sys.exit()
    main(args[0] if args else "9422b4c", int(args[1]) if len(args) > 1 else 1500,
         args[2] if len(args) > 2 else "ardupilot")
