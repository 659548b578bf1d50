"""Interleaved A/B of the whole bridge: this tree's ``uwb2mav`` against another git revision's,
in one process, on the same notifications, in real time.

``python -m benchmarks.bridge_ab REV [SECONDS] [--repeat N] [--warmup S] [--gap MS]``
(SECONDS default 20, the measured span; ``--repeat`` measures N such spans back to back and
prints each one's loop ratio, a direct view of the noise; ``--warmup`` the seconds fed first and
left out of the figures, default 3; ``--gap`` ``GAP_S``). A 20 s run takes about 30 s.

Why interleaved: this machine's speed varies up to 2x between runs (other work on its 2
cores, frequency, caches), so two ``bench_bridge`` runs, one per version, compare the
machine's moods more than the code. Here the two bridges live in one process and take
turns on the same thread, notification by notification, over the same wall seconds: the
machine's state is the same for both, and what differs is the code. The figures are thread
CPU time (``time.thread_time``), not wall time: the wall time of a call measures the
scheduler as much as the call.

Set-up, as ``bench_bridge``'s real-time CPU part (``_bridge``, ``cpu_share``), twice: REV's
``uwb2mav`` is exported (``git archive``, ``fit_ab.export``) as ``uwb2mav_ab``; each version
gets a Bridge of the four compound nodes on the 3 m square, its own four mock vehicles
(``sitl.vehicle``, in a child process at nice 10, streaming as ArduPilot Copter does:
``ARDUPILOT_COPTER_STREAMS`` until the bridge sets the rates), a ground-station socket and a
positions CSV in a temporary directory, started (its LinkHub reads the links). Both are fed
the same simulated notifications (``SimulatedNetwork``, 4 tags x 10 Hz, seed 2), paced in
real time on the monotonic clock. Each notification is decoded by each version's own
``NotificationDecoder`` and handed to ``Bridge.feed``; then that bridge's ``tick`` (the live
clock: one ``time.monotonic()`` reading per notification for both, so both close the same
frames even when this thread falls behind) and ``hub.read_due`` run, as ``Bridge._loop``
does after each batch (and after an idle 50 ms wait without one), inside ``single_thread``
as ``Bridge.run`` holds it. Which bridge goes first alternates separately for the notifications
that close a frame (predicted from the new bridge's frame assembler) and for the others, so
that each version goes first on half of each kind (plain alternation would lock onto the four
notifications of a frame: every closing one would go to the same bridge first); the second
turn comes ``GAP_S`` after the first, so that both start from a sleep as the loop does.

Measured per bridge, thread CPU time of each call:
- ``frame``: decode + feed of a notification that closed a frame (assembly, heights, solve,
  4 poses, ground station, positions CSV): the frame's latency in CPU time; with the
  paired ratio (the same frame, old and new);
- ``notification``: decode + feed of one that closed none;
- ``read_due``: the loop's link reads (receive, decode, dispatch the vehicles' messages);
- ``tick``: the live clock (closes frames only when the notifications pause);
- the loop thread's share of a core: the sum of all of them over the measured wall seconds;
- the bridge's own threads (the hub's, standing by while ``read_due`` is called, and the
  stream keeper's): CPU from ``/proc/self/task/<tid>/schedstat`` (nanoseconds; ``stat``'s
  10 ms ticks where it is missing), told apart by native thread id (both hubs have one name).
p50 / p99 / p99.9 / mean per kind and bridge, new/old ratios, and each version's p50 going
first and second (what the order still does). Wall time of the calls is not reported.

Noise floor (REV = HEAD, the same code twice; 2-core machine at load 1.3-2.3, 20 s blocks):
the loop's new/old 0.98-1.04 per block, the frame p50 1.00-1.07, the other kinds' p50
0.97-1.09; the notifications alike in both, their p99 differ by up to 40 % and p99.9 more
(a few hundred samples: read a tail from ``--repeat``). The package imported last runs some
2 % faster (the layout of its objects in memory, say): here the tree's ``uwb2mav`` is imported
first, so the new side measures 1-3 % slower than the same code exported (0.97 with the
export imported first): read a gain under some 4 % as none. Back to back (``--gap 0``) the
second turn runs on the first's warm caches (its frames cost 35 % less) and the loop's
share is a quarter lower; the ratios are as noisy.

Asserted (after the figures, AssertionError otherwise): the same number of frames, each
frame at the same time with identical flags, positions within ``POSITION_TOL`` and
covariances within ``COVARIANCE_TOL`` of the node's largest entry (from ``Bridge.listeners``);
the positions CSVs read back from disk with the same rows (times, nodes, flags equal, x and y
within their printed precision); and the same number of poses sent. The vehicle telemetry each
bridge reads is its own (two fleets), so heights and attitudes are equal only because the mock
vehicles stand still at the same places.

Fall-backs for an older REV: no ``single_thread`` (nothing held), no ``tick`` or no hub
(``read_due``) (not called, and said so), no ``listeners`` (``handle_frame`` wrapped), no
``quiet_streams`` on ``VehicleLink`` (left out).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib
import math
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from benchmarks import fit_ab
from benchmarks.bench_bridge import SQUARE, Vehicles
from benchmarks.fit_ab import ALIAS, export
from sitl.dwm_network import ErrorModel, SimulatedNetwork, static_positions
from sitl.networks import compound_network

POSITION_TOL = 1e-9
"""Largest difference of a published position between the versions, metres."""
COVARIANCE_TOL = 1e-9
"""Largest difference of a covariance entry, relative to the node's largest entry."""
SETTLE_FRAMES = 20
"""Frames after one with a vehicle's telemetry late on one side that are held only to the
solver's own tolerances (``fit_ab.POSITION_TOL``, ``fit_ab.COVARIANCE_TOL``): the frames
without that vehicle's ranges left a different warm start behind, and trf stops within its
gtol of the minimum from either."""
CSV_TOL = 1.5e-6
"""Largest difference of x or y in the CSVs read back (printed to 1e-6 m: two values within
``POSITION_TOL`` may round to neighbouring steps)."""
IDLE_S = 0.05
"""The loop's idle wait (``Bridge.run``'s ``timeout_s``): with no notification for this long it
wakes and reads the links anyway."""
GAP_S = 0.01
"""Sleep between the first bridge's turn and the second's, seconds: back to back, the second
runs on the caches the first just warmed (its frames cost some 35 % less CPU than the
first's), while the bridge in the field wakes from a sleep (some 25 ms at 4 tags x 10 Hz) for
each notification; with the sleep both turns start cold."""
KINDS = ("frame", "notification", "read_due", "tick")


def _pkg(name: str, *paths: str) -> ModuleType | None:
    """The first of ``name.path`` that imports, else None."""
    for path in paths:
        try:
            return importlib.import_module(f"{name}.{path}")
        except ImportError:
            continue
    return None


def _thread_cpu(tid: int) -> float:
    """CPU seconds so far of this process's thread ``tid`` (native id); NaN if unreadable."""
    try:
        with open(f"/proc/self/task/{tid}/schedstat", encoding="ascii") as fh:
            return int(fh.read().split()[0]) * 1e-9
    except (OSError, ValueError, IndexError):
        pass
    try:
        with open(f"/proc/self/task/{tid}/stat", encoding="ascii") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


class Side:
    """One version's bridge with its vehicles, ground-station socket, decoder and timings."""

    def __init__(self, label: str, package: str, tmp: Path, vehicles: Vehicles) -> None:
        self.label = label
        self.package = package
        self.vehicles = vehicles
        bridge_mod = importlib.import_module(f"{package}.bridge")
        config_mod = importlib.import_module(f"{package}.bridge_config")
        decoding = _pkg(package, "ble.decoding", "decoding")
        sources = _pkg(package, "io.sources", "sources")
        ranges = importlib.import_module(f"{package}.ranges")
        threads = _pkg(package, "solver.threads")
        if decoding is None or sources is None:
            raise RuntimeError(f"bridge_ab: {package} has no NotificationDecoder or RangeSource where expected")
        self.notification = ranges.Notification
        self.single_thread: Callable[[], Any] = getattr(threads, "single_thread", contextlib.nullcontext)
        self.notes: list[str] = []
        if threads is None or not hasattr(threads, "single_thread"):
            self.notes.append("no single_thread: BLAS pools as they come")
        new_network = compound_network(4)
        try:
            network = importlib.import_module(f"{package}.network").load_network_dict(new_network.to_dict())
        except Exception:  # noqa: BLE001  (an older format: the new one, duck-typed)
            network = new_network
        self.decoder = decoding.NotificationDecoder(network)

        class NoSource(sources.RangeSource):
            """The bridge is fed by ``feed``; its loop never reads a source."""

            def __init__(self) -> None:
                self.network = network

            def _recv_internal(self, timeout_s: float | None) -> None:
                return None

        fields = {f.name for f in dataclasses.fields(config_mod.VehicleLink)}
        extra = {"quiet_streams": False} if "quiet_streams" in fields else {}
        links = tuple(config_mod.VehicleLink(k, f"udpout:127.0.0.1:{p}", k + 1, vehicles.flavour, "odometry", **extra)
                      for k, p in enumerate(vehicles.ports))
        self.gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.gcs.bind(("127.0.0.1", 0))
        self.gcs.setblocking(False)
        self.gcs_datagrams = 0
        config = config_mod.BridgeConfig(network, None, "bench://", links,
                                         (config_mod.GroundStation(f"udpout:127.0.0.1:{self.gcs.getsockname()[1]}"),))
        self.csv = tmp / f"positions-{label}.csv"
        self.bridge = bridge_mod.Bridge(config, NoSource(), positions_out=self.csv)
        self.solved: list[tuple[float, Any, tuple, int, int]] = []
        """Per frame not yet compared: (time, Solution, the nodes whose live height was stale,
        poses sent, poses withheld for want of a fresh ATTITUDE)."""
        stats = self.bridge.stats
        last = [{}, 0, 0]

        def record(frame: Any, sol: Any) -> None:
            stale = dict(getattr(stats, "stale_heights", {}))
            sent, no_attitude = sum(stats.sent.values()), getattr(stats, "withheld_why", {}).get("no ATTITUDE", 0)
            grew = tuple(sorted(k for k, v in stale.items() if v != last[0].get(k, 0)))
            self.solved.append((frame.t, sol, grew, sent - last[1], no_attitude - last[2]))
            last[:] = [stale, sent, no_attitude]

        if hasattr(self.bridge, "listeners"):
            self.bridge.listeners.append(record)
        else:
            self.notes.append("no listeners: handle_frame wrapped")
            inner = self.bridge.handle_frame

            def handle_frame(frame: Any) -> Any:
                sol = inner(frame)
                record(frame, sol)
                return sol

            self.bridge.handle_frame = handle_frame
        before = {t.native_id for t in threading.enumerate()}
        self.bridge.start()
        self.threads = {t.native_id: t.name for t in threading.enumerate() if t.native_id not in before}
        """The bridge's own threads (native id: name), started by ``start``."""
        self.hub = getattr(self.bridge, "hub", None)
        self.read_due: Callable[[], Any] | None = getattr(self.hub, "read_due", None)
        if self.read_due is None:
            self.notes.append("no LinkHub.read_due: its reader threads read")
        self.tick: Callable[[float], Any] | None = getattr(self.bridge, "tick", None)
        if self.tick is None:
            self.notes.append("no Bridge.tick")
        self.samples: dict[str, list[float]] = {k: [] for k in KINDS}
        self.went_first: dict[str, list[bool]] = {k: [] for k in KINDS}
        self.is_first = False
        self.measuring: int | None = None
        """Index of the measured block the calls fall in (None: warm-up, not recorded)."""
        self.by_tick = 0
        self.spent = 0.0
        """Thread CPU seconds of every call so far (measured or not; idle wake-ups' feeds too)."""
        self.first = {"frame": 0, "notification": 0}

    def wait_ready(self, deadline: float) -> None:
        """Until every vehicle's ATTITUDE has arrived, then past the hub's start-up reading."""
        states = self.bridge.vehicle_states.values()
        while any(s.attitude_rpy(0.5) is None for s in states):
            if time.monotonic() > deadline:
                raise RuntimeError(f"bridge_ab: {self.label}: no ATTITUDE from the mock vehicles within the deadline")
            time.sleep(0.05)
        if self.hub is not None and hasattr(self.hub, "started"):
            time.sleep(max(self.hub.started + getattr(self.hub, "STARTUP_S", 0.0) + 0.5 - time.monotonic(), 0.0))

    def _record(self, kind: str, value: float) -> None:
        if self.measuring is not None:
            self.samples[kind].append(value)
            self.went_first[kind].append(self.is_first)

    def step(self, value: tuple[float, str, bytes] | None, now: float, t0: float) -> int:
        """One loop iteration: the notification ``value`` (send time from ``t0`` on the monotonic
        clock, tag, bytes; None: an idle wake-up) decoded and fed, ``tick(now)``, ``read_due``.
        Returns the frames the notification closed."""
        clock = time.thread_time
        c0 = clock()
        if value is None:
            closed = self.bridge.feed([])
        else:
            when, addr, payload = value
            closed = self.bridge.feed(self.decoder.decode(self.notification(t0 + when, time.time(), addr, payload)))
        c1 = clock()
        ticked = self.tick(now) if self.tick is not None else []
        c2 = clock()
        if self.read_due is not None:
            self.read_due()
        c3 = clock()
        if value is not None or closed:
            self._record("frame" if closed else "notification", c1 - c0)
        if self.tick is not None:
            self._record("tick", c2 - c1)
        if self.read_due is not None:
            self._record("read_due", c3 - c2)
        self.spent += c3 - c0
        self.by_tick += len(ticked)
        return len(closed)

    def thread_cpu(self) -> dict[int, float]:
        return {tid: _thread_cpu(tid) for tid in self.threads}

    def drain_gcs(self) -> None:
        try:
            while True:
                self.gcs.recv(65536)
                self.gcs_datagrams += 1
        except BlockingIOError:
            pass

    def rx(self) -> int:
        """Datagrams' messages arrived on the vehicle links so far (decoded or skipped)."""
        return sum(getattr(s, "received", 0) + getattr(s, "rejected", 0) + getattr(s, "skipped", 0)
                   for s in (link.stats for link in self.bridge.vehicle_links.values()))


def _compare(a: Any, b: Any) -> tuple[float, float, str | None]:
    """(position difference, relative covariance difference, what differs otherwise) of two Solutions."""
    fa, fb = np.asarray(a.flags), np.asarray(b.flags)
    if not np.array_equal(fa, fb):
        return 0.0, 0.0, f"flags {fa.tolist()} != {fb.tolist()}"
    pa, pb = np.asarray(a.positions, float), np.asarray(b.positions, float)
    ca, cb = np.asarray(a.covariances, float), np.asarray(b.covariances, float)
    if not (np.array_equal(np.isnan(pa), np.isnan(pb)) and np.array_equal(np.isnan(ca), np.isnan(cb))):
        return 0.0, 0.0, "NaN patterns differ"
    dp = float(np.nan_to_num(np.abs(pa - pb)).max(initial=0.0))
    scale = np.abs(np.nan_to_num(ca)).max(axis=(-2, -1), keepdims=True) + 1e-300
    dc = float((np.abs(np.nan_to_num(ca) - np.nan_to_num(cb)) / scale).max(initial=0.0))
    return dp, dc, None


def _read_csv(path: Path) -> np.ndarray:
    return np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def _rev(rev: str) -> str:
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", rev], capture_output=True, text=True)
    return out.stdout.strip() or rev


def _dirty() -> bool:
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "uwb2mav"], capture_output=True, text=True)
    return bool(out.stdout.strip())


def _pct(v: np.ndarray) -> tuple[float, float, float, float]:
    return (float(np.percentile(v, 50)), float(np.percentile(v, 99)), float(np.percentile(v, 99.9)),
            float(v.mean()))


def _vehicle_pair() -> tuple[Vehicles, Vehicles]:
    """Two fleets on distinct ports (each picks its free ports itself, so a second pick could
    repeat the first's before its child has bound them)."""
    first = Vehicles("ardupilot", "ArduPilot Copter")
    for _ in range(5):
        second = Vehicles("ardupilot", "ArduPilot Copter")
        if not set(second.ports) & set(first.ports):
            return first, second
        second.stop()
    raise RuntimeError("bridge_ab: no two distinct sets of free UDP ports")


def run(rev: str, seconds: float, repeat: int, warmup: float, gap: float = GAP_S) -> None:
    load = os.getloadavg()
    wall_start = time.monotonic()
    print(f"machine: {os.cpu_count()} cores, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(f"bridge_ab: old = {rev} ({_rev(rev)}) as {ALIAS}, new = this tree ({_rev('HEAD')}"
          f"{' + uncommitted changes in uwb2mav/' if _dirty() else ''}); ArduPilot Copter streams, 4 tags x 10 Hz "
          f"in real time; {repeat} x {seconds:g} s measured after {warmup:g} s of warm-up; {gap * 1e3:g} ms between "
          f"the turns")
    with tempfile.TemporaryDirectory() as tmp:
        export(rev, Path(tmp) / "export")
        fleets = _vehicle_pair()
        sides = [Side("old", ALIAS, Path(tmp), fleets[0]), Side("new", "uwb2mav", Path(tmp), fleets[1])]
        try:
            deadline = time.monotonic() + 30.0
            for side in sides:
                side.wait_ready(deadline)
            for side in sides:
                for note in side.notes:
                    print(f"    {side.label}: {note}")
            blocks, diff = _feed(sides, seconds, repeat, warmup, gap)
        finally:
            for side in sides:
                side.bridge.close()
                side.drain_gcs()
                side.gcs.close()
        received = [side.vehicles.stop() for side in sides]
        csvs = [_read_csv(side.csv) for side in sides]
    _report(sides, blocks, diff, received, csvs)
    print(f"  the run took {time.monotonic() - wall_start:.1f} s wall")
    _assert_same(sides, diff, csvs)


def _feed(sides: list[Side], seconds: float, repeat: int, warmup: float,
          gap: float) -> tuple[list[dict[str, Any]], dict]:
    """Feed both bridges in real time. Returns per measured block its wall span and, per side,
    the loop's CPU sum, the vehicle messages arrived and each bridge thread's CPU at its ends;
    and the largest differences of the solutions (``_check_pending``)."""
    sim = SimulatedNetwork(compound_network(4), static_positions(SQUARE), ErrorModel(), seed=2)
    total = warmup + seconds * repeat
    notes = sim.step(total)
    diff: dict[str, Any] = {"bad": [], "late": [], "since_late": math.inf,
                            "max": (0.0, 0.0), "settling": (0.0, 0.0)}
    blocks: list[dict[str, Any]] = []

    def mark(key: str, now: float) -> None:
        blocks[-1].update({f"t{key}": now, f"rx{key}": [s.rx() for s in sides],
                           f"threads{key}": [s.thread_cpu() for s in sides]})

    frames_closed = since = k = 0
    turns = {"frame": 0, "notification": 0}
    t0 = last_wake = time.monotonic() + 0.2
    gcs_next = t0 + 1.0
    current: int | None = None
    with contextlib.ExitStack() as stack:
        for side in sides:
            stack.enter_context(side.single_thread())
        while True:
            now = time.monotonic()
            elapsed = now - t0
            block = None if elapsed < warmup else min(int((elapsed - warmup) // seconds), repeat)
            if block != current:
                if current is not None:
                    mark("1", now)
                if block is not None and block < repeat:
                    blocks.append({"loop": [0.0, 0.0]})
                    mark("0", now)
                current = block
            if block == repeat:
                break
            next_at = t0 + notes[k][0] if k < len(notes) else math.inf
            wake_at = min(next_at, last_wake + IDLE_S)
            if now < wake_at:
                time.sleep(wake_at - now)
                continue
            value = None
            if now >= next_at:
                value, k = notes[k], k + 1
            last_wake = now
            kind = _expected(sides[1], value, t0) if value is not None else None
            if kind is None:
                order = sides if (frames_closed + since) % 2 == 0 else sides[::-1]
            else:
                lead = sides[0].first[kind] - sides[1].first[kind]
                order = sides[::-1] if lead > 0 or (lead == 0 and turns[kind] % 2) else sides
                turns[kind] += 1
            for side in sides:
                side.measuring, side.is_first = block, side is order[0]
            before = [s.spent for s in sides]
            closed = order[0].step(value, now, t0)
            if gap > 0:
                time.sleep(gap)
            order[1].step(value, now, t0)
            if block is not None:
                for j, s in enumerate(sides):
                    blocks[block]["loop"][j] += s.spent - before[j]
            if value is not None:
                order[0].first["frame" if closed else "notification"] += 1
                frames_closed, since = (frames_closed + 1, 0) if closed else (frames_closed, since + 1)
            _check_pending(sides, diff)
            if now >= gcs_next:
                for s in sides:
                    s.drain_gcs()
                gcs_next = now + 1.0
    return blocks, diff


def _expected(side: Side, value: tuple[float, str, bytes], t0: float) -> str | None:
    """Whether the notification will close a frame ("frame") or not ("notification"), from the
    new bridge's frame assembler (a range later than the next frame's time closes it); None
    where the assembler keeps that elsewhere."""
    next_t = getattr(side.bridge.assembler, "_next_t", False)
    if next_t is False:
        return None
    return "frame" if next_t is not None and t0 + value[0] > next_t else "notification"


def _check_pending(sides: list[Side], diff: dict[str, Any]) -> None:
    """Compare the frames both bridges solved since the last call (outside the timed calls)."""
    old, new = sides[0].solved, sides[1].solved
    n = min(len(old), len(new))
    for (ta, a, *telemetry_a), (tb, b, *telemetry_b) in zip(old[:n], new[:n], strict=True):
        if ta != tb:
            diff["bad"].append(f"frame time {ta} != {tb}")
            continue
        if (telemetry_a[0], telemetry_a[2]) != (telemetry_b[0], telemetry_b[2]):
            diff["late"].append(ta)  # a vehicle's telemetry late on one side only: not the code's doing
            diff["since_late"] = 0
            continue
        if telemetry_a[1] != telemetry_b[1]:
            diff["bad"].append(f"frame t={ta:.3f}: poses sent {telemetry_a[1]} != {telemetry_b[1]}")
        dp, dc, what = _compare(a, b)
        settling = diff["since_late"] < SETTLE_FRAMES
        diff["since_late"] += 1
        key = "settling" if settling else "max"
        diff[key] = (max(diff[key][0], dp), max(diff[key][1], dc))
        tol = (fit_ab.POSITION_TOL, fit_ab.COVARIANCE_TOL) if settling else (POSITION_TOL, COVARIANCE_TOL)
        if what is not None or dp > tol[0] or dc > tol[1]:
            diff["bad"].append(f"frame t={ta:.3f}: {what or f'position diff {dp:.2e} m, covariance {dc:.2e}'}")
    del old[:n], new[:n]


def _report(sides: list[Side], blocks: list[dict[str, Any]], diff: dict[str, Any], received: list[list[int]],
            csvs: list[np.ndarray]) -> None:
    old, new = sides
    wall = sum(b["t1"] - b["t0"] for b in blocks)
    stats = [s.bridge.stats for s in sides]
    sent = [sum(st.sent.values()) for st in stats]
    rx = [sum(b["rx1"][j] - b["rx0"][j] for b in blocks) / wall for j in range(2)]
    print(f"  results: {stats[0].frames} / {stats[1].frames} frames (old / new), {sent[0]} / {sent[1]} poses sent, "
          f"received by the vehicles {sum(received[0])} / {sum(received[1])}; largest difference of a position "
          f"{diff['max'][0]:.1e} m, of a covariance {diff['max'][1]:.1e} (relative); {len(diff['bad'])} frames "
          f"differ, {len(diff['late'])} had a vehicle's telemetry late on one side"
          + (f" (the {SETTLE_FRAMES} frames after each such: up to {diff['settling'][0]:.1e} m, "
             f"{diff['settling'][1]:.1e})" if diff["late"] else ""))
    print(f"  CSV rows {len(csvs[0])} / {len(csvs[1])}; ground-station datagrams {old.gcs_datagrams} / "
          f"{new.gcs_datagrams}; vehicle messages in {rx[0]:.0f} / {rx[1]:.0f} per s; frames closed by tick "
          f"{old.by_tick} / {new.by_tick}")
    print(f"  who went first: old on {old.first['frame']} closing and {old.first['notification']} other "
          f"notifications, new on {new.first['frame']} and {new.first['notification']}")
    print(f"  thread CPU per call over {wall:.1f} s measured, microseconds: p50 / p99 / p99.9 / mean")
    if diff["late"]:
        print(f"    (with {len(diff['late'])} frames of late telemetry on one side, the two did unequal work in those)")
    for kind in KINDS:
        a, b = (np.asarray(s.samples[kind]) * 1e6 for s in sides)
        if not len(a) or not len(b):
            print(f"    {kind:12s} old {len(a)} calls, new {len(b)}: nothing to compare")
            continue
        pa, pb = _pct(a), _pct(b)
        ratio = " ".join(f"{y / x:5.2f}" if x > 0 else "  nan" for x, y in zip(pa, pb, strict=True))
        paired = ""
        if kind == "frame" and len(a) == len(b):
            paired = f"; paired (same frame) p50 {np.median(b / np.maximum(a, 1e-3)):4.2f}"
        print(f"    {kind:12s} n {len(a):5d}  old {pa[0]:7.1f} {pa[1]:7.1f} {pa[2]:7.1f} {pa[3]:7.1f}  "
              f"new {pb[0]:7.1f} {pb[1]:7.1f} {pb[2]:7.1f} {pb[3]:7.1f}  new/old {ratio}{paired}")
        order = []
        for s, v in zip(sides, (a, b), strict=True):
            first = np.asarray(s.went_first[kind], bool)
            if first.any() and (~first).any():
                order.append(f"{s.label} {np.median(v[first]):.1f} / {np.median(v[~first]):.1f}")
        if order:
            print(f"    {'':12s} p50 going first / second: {', '.join(order)}")
    if min(len(s.samples["frame"]) for s in sides) < 1000:
        print("    (under 1000 frames: their p99.9 is about the largest; longer runs for the tail)")
    loop = [sum(b["loop"][j] for b in blocks) / wall for j in range(2)]
    threads: list[dict[int, float]] = [{}, {}]
    for b in blocks:
        for j in range(2):
            for tid, v in b["threads1"][j].items():
                threads[j][tid] = threads[j].get(tid, 0.0) + (v - b["threads0"][j].get(tid, 0.0))
    own = [sum(v for v in t.values() if v == v) / wall for t in threads]
    print(f"  loop thread (all calls above): old {100 * loop[0]:.3f} %, new {100 * loop[1]:.3f} % of a core, "
          f"new/old {loop[1] / loop[0]:.3f}")
    for j, s in enumerate(sides):
        parts = ", ".join(f"{s.threads[tid]} ({tid}) {100 * v / wall:.3f} %" for tid, v in sorted(threads[j].items()))
        print(f"    {s.label} bridge threads: {parts or 'none'}")
    print(f"  loop + bridge threads: old {100 * (loop[0] + own[0]):.3f} %, new {100 * (loop[1] + own[1]):.3f} %, "
          f"new/old {(loop[1] + own[1]) / (loop[0] + own[0]):.3f}")
    if len(blocks) > 1:
        per = []
        for b in blocks:
            span = b["t1"] - b["t0"]
            per.append(f"{b['loop'][1] / b['loop'][0]:.3f} ({100 * b['loop'][0] / span:.2f} / "
                       f"{100 * b['loop'][1] / span:.2f} %)")
        print(f"  loop new/old per block (old / new % of a core): {', '.join(per)}")
    print(f"  mock vehicles' processes (nice 10): {fleet_cpu(sides)}")


def fleet_cpu(sides: list[Side]) -> str:
    return " / ".join(f"{getattr(s.vehicles, 'cpu_s', float('nan')):.2f} s CPU" for s in sides)


def _assert_same(sides: list[Side], diff: dict[str, Any], csvs: list[np.ndarray]) -> None:
    old, new = sides
    problems = list(diff["bad"][:10])
    if old.bridge.stats.frames != new.bridge.stats.frames:
        problems.append(f"frames {old.bridge.stats.frames} != {new.bridge.stats.frames}")
    if old.solved or new.solved:
        problems.append(f"unpaired solutions: {len(old.solved)} old, {len(new.solved)} new")
    sent = [sum(s.bridge.stats.sent.values()) for s in sides]
    late = diff["late"]
    if sent[0] != sent[1] and not late:
        problems.append(f"poses sent {sent[0]} != {sent[1]}")
    if len(late) > old.bridge.stats.frames / 2:
        problems.append(f"{len(late)} of {old.bridge.stats.frames} frames had a vehicle's telemetry late on one side")
    a, b = csvs
    if a.shape != b.shape:
        problems.append(f"CSV rows {a.shape} != {b.shape}")
    else:
        keep = ~np.isin(np.round(a[:, 0], 6), np.round(late, 6))
        if not np.array_equal(a[:, [0, 1]], b[:, [0, 1]]) or not np.array_equal(a[keep, 7], b[keep, 7]):
            problems.append("CSV times, nodes or flags differ")
        d = np.nan_to_num(np.abs(a[keep, 2:4] - b[keep, 2:4])).max(initial=0.0)
        if d > CSV_TOL:
            problems.append(f"CSV positions differ by {d:.2e} m")
    assert not problems, "bridge_ab: the versions published different results: " + "; ".join(problems)
    print(f"  same results: frames, flags, positions within {POSITION_TOL:g} m and covariances within "
          f"{COVARIANCE_TOL:g} (listeners), the CSVs read back (x, y within {CSV_TOL:g} m), poses sent per frame"
          + (f"; {len(late)} frames not compared: a vehicle's ATTITUDE or LOCAL_POSITION_NED was late on one side "
             f"only (its mock vehicles' process, at nice 10, starved), so it withheld a pose or left a node's ranges "
             f"out" if late else ""))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bridge_ab", description=__doc__.split("\n")[0])
    parser.add_argument("rev", help="git revision of the old uwb2mav (e.g. main, 9422b4c, HEAD)")
    parser.add_argument("seconds", nargs="?", type=float, default=20.0, help="measured seconds per block (20)")
    parser.add_argument("--repeat", type=int, default=1, help="measured blocks, back to back (1)")
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds fed first and not measured (3)")
    parser.add_argument("--gap", type=float, default=GAP_S * 1e3,
                        help=f"ms between the two bridges' turns ({GAP_S * 1e3:g}; 0: back to back)")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    run(args.rev, args.seconds, max(args.repeat, 1), max(args.warmup, 0.0), max(args.gap, 0.0) / 1e3)


if __name__ == "__main__":
    main()
