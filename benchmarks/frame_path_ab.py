"""Interleaved A/B of what the bridge does per notification and per frame outside the solver:
this tree's ``uwb2mav`` against another git revision's, in one process, on the same notifications.

``python -m benchmarks.frame_path_ab [REV] [SECONDS] [PAUSE_MS]`` (REV default ``9422b4c``,
SECONDS of simulated session per scenario, default 60; PAUSE_MS of sleep before each side's
turn at each notification, default 1.25, the 20x replay's spacing, so that each notification
meets caches about as cold as in the replay): the revision's package is exported as ``benchmarks.fit_ab.export`` does
(``uwb2mav_ab``), and two bridges, old and new, get the same notifications; each notification
goes through ``NotificationDecoder.decode`` and ``Bridge.feed`` on one side and then the other,
alternating which goes first from frame to frame. Each side's thread CPU time (``time.thread_time``) is taken over
the decode and the feed, less the time inside ``Bridge._solve`` (the solver, the same code on
both sides unless the revision's solver differs). Per frame the figure adds up every
notification since the previous frame closed (what the loop spends per frame, the CPU share);
the closing notification's alone, and its part up to the end of ``publish`` (the poses out:
what the latency counts), outside the solve. Printed: p50 / p99 / mean, old and new,
and the new/old ratio of the means and the medians; then, in a second instrumented pass, the
same split by stage (exclusive thread CPU per stage: decode, assemble, horizontal, publish,
ground station, positions CSV, the rest).

Both sides run on one fake clock (``time.time`` and ``time.monotonic`` replaced before either
package is imported: the frame's time plus 3 ms, so the live-clock lag is used), their vehicle
links send over real UDP to sockets of this process, and the vehicles' ATTITUDE and
LOCAL_POSITION_NED are handed to each link as its reader would. Asserted on every frame: the
same HorizontalRanges (ranges in the same order, sigmas, inconsistent edges), the same solution,
and the same datagrams on every vehicle and ground-station socket, byte for byte; at the end the
same positions CSV bytes and the same BridgeStats counts.

Scenarios: "bench" is ``bench_bridge``'s (four compound vehicles on the 3 m square, live heights
at 0 m, one ground station at 2 Hz); "heights" has three vehicles and a ground module, one
vehicle on the network's height, one climbing at 1 m/s from 0.5 m to 4.5 m (so that its
ranges turn inconsistent) and one whose LOCAL_POSITION_NED stops for 1.5 s (stale heights).
"""

from __future__ import annotations

import gc
import importlib
import math
import socket
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType, SimpleNamespace
from typing import Any

import numpy as np

_CLOCK = [1000.0]
"""The fake clock's monotonic reading, seconds; ``time.time`` is it plus ``_EPOCH``."""
_EPOCH = 1.7e9
time.monotonic = lambda: _CLOCK[0]  # type: ignore[assignment]
time.time = lambda: _CLOCK[0] + _EPOCH  # type: ignore[assignment]

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from benchmarks.fit_ab import export  # noqa: E402
from sitl.dwm_network import ErrorModel, SimulatedNetwork, climbing, static_positions  # noqa: E402
from sitl.layouts import layout  # noqa: E402
from sitl.networks import compound_network  # noqa: E402

SQUARE = layout("square", 4)
LAG_S = 0.003
"""The fake monotonic clock stands this far after each notification's time (seconds)."""


class Side:
    """One tree's decoder and bridge, with its sockets and timers."""

    def __init__(self, pkg: ModuleType, scenario: str, tmp: Path, label: str) -> None:
        root = pkg.__name__
        bridge_mod = importlib.import_module(f"{root}.bridge")
        cfg_mod = importlib.import_module(f"{root}.bridge_config")
        net_mod = importlib.import_module(f"{root}.network")
        dec_mod = importlib.import_module(f"{root}.ble.decoding")
        vehicles = (0, 1, 2, 3) if scenario == "bench" else (0, 1, 2)
        self.network = net_mod.load_network_dict(compound_network(4, vehicles=vehicles).to_dict())
        self.rx = []
        links = []
        for k in vehicles:
            rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            rx.bind(("127.0.0.1", 0))
            rx.setblocking(False)
            self.rx.append(rx)
            extra: dict[str, Any] = {}
            if scenario == "heights":
                extra = [{"height_source": "network"}, {"takeoff_height_m": 0.5}, {"takeoff_height_m": 1.0}][k]
            links.append(cfg_mod.VehicleLink(k, f"udpout:127.0.0.1:{rx.getsockname()[1]}", k + 1, "ardupilot",
                                             "odometry", **extra))
        gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gcs.bind(("127.0.0.1", 0))
        gcs.setblocking(False)
        self.rx.append(gcs)
        config = cfg_mod.BridgeConfig(self.network, None, "bench://", tuple(links),
                                      (cfg_mod.GroundStation(f"udpout:127.0.0.1:{gcs.getsockname()[1]}"),))
        self.csv = tmp / f"{label}.csv"
        self.decoder = dec_mod.NotificationDecoder(self.network)
        source = SimpleNamespace(tag_stats=self.decoder.stats, close=lambda: None)
        self.bridge = bridge_mod.Bridge(config, source, positions_out=self.csv)
        self.vehicles = vehicles
        self.solve_cpu = 0.0
        self.flats: list[Any] = []
        solve, horizontal = self.bridge._solve, self.bridge.horizontal

        def timed_solve(flat: Any) -> Any:
            t0 = time.thread_time()
            try:
                return solve(flat)
            finally:
                self.solve_cpu += time.thread_time() - t0

        def kept_horizontal(*args: Any) -> Any:
            flat = horizontal(*args)
            self.flats.append(flat)
            return flat

        self.published = 0.0
        """Thread CPU time at the end of the last ``publish`` (the poses out)."""
        publish = self.bridge.publish

        def timed_publish(solution: Any) -> None:
            publish(solution)
            self.published = time.thread_time()

        self.bridge._solve = timed_solve
        self.bridge.horizontal = kept_horizontal
        self.bridge.publish = timed_publish
        self.solutions: list[Any] = []
        self.bridge.listeners.append(lambda frame, sol: self.solutions.append(sol))
        self._parsers = {k: mavlink.MAVLink(None, srcSystem=k + 1, srcComponent=1) for k in vehicles}

    def push(self, note: Any) -> None:
        """One notification through the decoder and the bridge."""
        self.bridge.feed(self.decoder.decode(note))

    def telemetry(self, t: float, scenario: str) -> None:
        """Each vehicle's ATTITUDE and LOCAL_POSITION_NED at range time ``t``, as a reader hands them on."""
        for k in self.vehicles:
            mav = self._parsers[k]
            z, vz = 0.0, 0.0
            if scenario == "heights":
                if k == 1:
                    z, vz = -min(t, 4.0), -1.0 if t < 4.0 else 0.0
                if k == 2 and 3.0 <= t % 6.0 < 4.5:
                    continue  # its telemetry pauses: stale heights
            boot = int(t * 1000) & 0xFFFFFFFF
            for msg in (mav.attitude_encode(boot, 0.01, -0.02, 0.3 + 0.01 * k, 0.0, 0.0, 0.0),
                        mav.local_position_ned_encode(boot, SQUARE[k, 0], -SQUARE[k, 1], z, 0.0, 0.0, vz)):
                parsed = mav.decode(bytearray(msg.pack(mav)))
                parsed._timestamp = time.time()
                self.bridge.vehicle_links[k]._dispatch(parsed)

    def datagrams(self) -> list[list[bytes]]:
        out = []
        for rx in self.rx:
            got = []
            while True:
                try:
                    got.append(rx.recv(4096))
                except BlockingIOError:
                    break
            out.append(got)
        return out

    def close(self) -> None:
        self.bridge.close()
        for rx in self.rx:
            rx.close()


def _same_flat(a: Any, b: Any) -> None:
    assert list(a.ranges.items()) == list(b.ranges.items()), (a.ranges, b.ranges)
    assert list(a.sigmas.items()) == list(b.sigmas.items()), (a.sigmas, b.sigmas)
    assert tuple(a.inconsistent) == tuple(b.inconsistent), (a.inconsistent, b.inconsistent)


def _same_solution(a: Any, b: Any) -> None:
    assert np.array_equal(a.positions, b.positions, equal_nan=True)
    assert np.array_equal(a.covariances, b.covariances, equal_nan=True)
    assert np.array_equal(a.flags, b.flags) and a.success == b.success


def _stats(bridge: Any) -> dict[str, Any]:
    s = bridge.stats
    return {"frames": s.frames, "solved": s.solved, "dropped": s.dropped, "sent": s.sent, "withheld": s.withheld,
            "inconsistent": s.inconsistent, "live": s.live_heights, "stale": s.stale_heights,
            "why": s.withheld_why, "flags": (s.flags.frames, s.flags.withheld, s.flags.reasons)}


class Stages:
    """Exclusive thread CPU per stage (a stack: entering a stage pauses the one around it)."""

    def __init__(self) -> None:
        self.stack: list[str] = []
        self.mark = 0.0
        self.now: dict[str, float] = {}

    def wrap(self, name: str, fn: Callable) -> Callable:
        def timed(*args: Any, **kwargs: Any) -> Any:
            t = time.thread_time()
            if self.stack:
                self.now[self.stack[-1]] = self.now.get(self.stack[-1], 0.0) + t - self.mark
            self.stack.append(name)
            self.mark = t
            try:
                return fn(*args, **kwargs)
            finally:
                t = time.thread_time()
                top = self.stack.pop()
                self.now[top] = self.now.get(top, 0.0) + t - self.mark
                self.mark = t
        return timed


STAGES = ["decode", "assemble", "horizontal", "solve", "publish", "ground station", "positions CSV", "other"]


def _instrument(side: Side, stages: Stages) -> None:
    b = side.bridge
    side.push = stages.wrap("other", side.push)  # type: ignore[method-assign]
    side.decoder.decode = stages.wrap("decode", side.decoder.decode)
    b.assembler.push_all = stages.wrap("assemble", b.assembler.push_all)
    b.assembler.node_ranges = stages.wrap("assemble", b.assembler.node_ranges)
    b.horizontal = stages.wrap("horizontal", b.horizontal)
    b._solve = stages.wrap("solve", b._solve)
    b.publish = stages.wrap("publish", b.publish)
    b.publish_ground = stages.wrap("ground station", b.publish_ground)
    b.positions.write = stages.wrap("positions CSV", b.positions.write)


def _notes(scenario: str, seconds: float) -> list[tuple[float, str, bytes]]:
    network = compound_network(4)
    if scenario == "heights":
        positions = climbing(SQUARE, [0.0, 0.5, 1.0, 0.0], {1: 1.0}, top_m=4.5)
    else:
        positions = static_positions(SQUARE)
    sim = SimulatedNetwork(network, positions, ErrorModel(), seed=1)
    return sim.step(seconds)


def run(old: ModuleType, new: ModuleType, scenario: str, seconds: float, pause_s: float,
        instrumented: bool) -> dict[str, Any]:
    """One interleaved pass; per side the per-frame outside-solver CPU (all notifications, and the
    closing one) and, when ``instrumented``, the per-frame stage split."""
    notes = _notes(scenario, seconds)
    ranges_mod = [importlib.import_module(f"{p.__name__}.ranges") for p in (old, new)]
    with tempfile.TemporaryDirectory() as tmp:
        sides = [Side(old, scenario, Path(tmp), "old"), Side(new, scenario, Path(tmp), "new")]
        stages = [Stages(), Stages()]
        if instrumented:
            for side, st in zip(sides, stages, strict=True):
                _instrument(side, st)
        per_frame: list[list[float]] = [[], []]
        closing: list[list[float]] = [[], []]
        to_poses: list[list[float]] = [[], []]
        stage_rows: list[list[dict[str, float]]] = [[], []]
        pending = [0.0, 0.0]
        frames = 0
        next_telemetry = 0.0
        gc.collect()
        gc.freeze()
        try:
            for index, (when, addr, value) in enumerate(notes):
                _CLOCK[0] = when + LAG_S
                if when >= next_telemetry:  # the vehicles' 10 Hz streams, read between notifications
                    for side in sides:
                        side.telemetry(when, scenario)
                    next_telemetry = when + 0.1
                closed = [0, 0]
                for s in ((0, 1) if frames % 2 else (1, 0)):  # per frame: a frame's notifications in one order
                    side = sides[s]
                    note = ranges_mod[s].Notification(when, when, addr, value)
                    before = len(side.solutions)
                    side.solve_cpu = 0.0
                    if pause_s:  # each side after its own idle time, as the bridge meets each notification
                        time.sleep(pause_s)
                    t0 = time.thread_time()
                    side.push(note)
                    spent = time.thread_time() - t0 - side.solve_cpu
                    pending[s] += spent
                    closed[s] = len(side.solutions) - before
                    if closed[s]:
                        if index > 40:  # past start-up (cold solves, first frames)
                            per_frame[s].append(pending[s])
                            closing[s].append(spent)
                            to_poses[s].append(side.published - t0 - side.solve_cpu)
                            if instrumented:
                                row = dict(stages[s].now)
                                row["other"] = row.get("other", 0.0)
                                stage_rows[s].append(row)
                        pending[s] = 0.0
                    stages[s].now = {}
                assert closed[0] == closed[1], (index, closed)
                if closed[0]:
                    frames += closed[0]
                    a, b = sides
                    for fa, fb in zip(a.flats[-closed[0]:], b.flats[-closed[0]:], strict=True):
                        _same_flat(fa, fb)
                    for sa, sb in zip(a.solutions[-closed[0]:], b.solutions[-closed[0]:], strict=True):
                        _same_solution(sa, sb)
                    del a.flats[:], b.flats[:], a.solutions[:-1], b.solutions[:-1]
                da, db = sides[0].datagrams(), sides[1].datagrams()
                assert da == db, (index, da, db)
        finally:
            gc.unfreeze()
        stats = [_stats(s.bridge) for s in sides]
        assert stats[0] == stats[1], stats
        for side in sides:
            side.close()
        assert sides[0].csv.read_bytes() == sides[1].csv.read_bytes()
        sent = sum(stats[1]["sent"].values())
    return {"frames": frames, "sent": sent, "per_frame": per_frame, "closing": closing, "to_poses": to_poses,
            "stages": stage_rows, "stats": stats[1]}


def _line(name: str, old: list[float], new: list[float]) -> str:
    o, n = np.array(old) * 1e6, np.array(new) * 1e6
    return (f"  {name:22s} old p50 {np.median(o):6.1f} p99 {np.percentile(o, 99):6.1f} mean {o.mean():6.1f} us | "
            f"new p50 {np.median(n):6.1f} p99 {np.percentile(n, 99):6.1f} mean {n.mean():6.1f} us | "
            f"new/old p50 {np.median(n) / np.median(o):4.2f}, mean {n.mean() / o.mean():4.2f}, paired p50 "
            f"{np.median(n / np.maximum(o, 1e-3)):4.2f}")


def report(scenario: str, out: dict[str, Any], instrumented: bool) -> None:
    if not instrumented:
        print(f"{scenario}: {out['frames']} frames, {out['sent']} poses sent; same HorizontalRanges, solutions, "
              f"datagrams (vehicles and ground station), positions CSV and stats on both sides")
        print(_line("per frame, outside solve", *out["per_frame"]))
        print(_line("closing notification", *out["closing"]))
        print(_line("  of it to the poses out", *out["to_poses"]))
        s = out["stats"]
        print(f"  live heights {s['live']}, stale heights {s['stale']}, inconsistent {s['inconsistent']}, "
              f"withheld {s['why']}")
        return
    print(f"{scenario}, instrumented (exclusive thread CPU per stage, closing notification of each frame):")
    rows = out["stages"]
    for name in STAGES:
        if name == "solve":
            continue
        print(_line(name, [r.get(name, 0.0) for r in rows[0]], [r.get(name, 0.0) for r in rows[1]]))


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    rev = args[0] if args else "9422b4c"
    seconds = float(args[1]) if len(args) > 1 else 60.0
    pause_s = (float(args[2]) if len(args) > 2 else 1.25) / 1e3
    import os

    load = os.getloadavg()
    print(f"A/B {rev} (old) against this tree (new); {seconds:g} s per scenario, {pause_s * 1e3:g} ms between "
          f"notifications; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    new = importlib.import_module("uwb2mav")
    from uwb2mav.solver.threads import single_thread

    with tempfile.TemporaryDirectory() as tmp, single_thread():
        old = export(rev, Path(tmp))
        for scenario in ("bench", "heights"):
            report(scenario, run(old, new, scenario, seconds, pause_s, False), False)
        for scenario in ("bench",):
            report(scenario, run(old, new, scenario, seconds / 2, pause_s, True), True)
    assert math.isfinite(_CLOCK[0])


if __name__ == "__main__":
    main()
