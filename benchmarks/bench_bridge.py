"""The bridge end to end, publishing to mock autopilots in another process over real UDP.

Set-up: four compound nodes on the 3 m square, every node a vehicle; four mock vehicles
(``sitl.vehicle``) run in a child process (as real autopilots are outside the bridge's
process) and stream their ATTITUDE and LOCAL_POSITION_NED, so every solved frame really sends
four ODOMETRY datagrams (a pose goes out only with a fresh ATTITUDE) and the bridge's link
reader runs as in the field; one ground station link gets the node view and the health
figures at 2 Hz; the positions CSV is written to a temporary file.

What the vehicles stream decides the readers' cost, so each figure names it:
- "mock": the mock's own defaults (``sitl.vehicle.DEFAULT_RATES``, 26 messages a second, the
  streams the bridge reads and no others): what this benchmark used before; lighter than PX4.
- "ArduPilot Copter": only HEARTBEAT until asked (every MAVn_* rate defaults to 0), then what
  the bridge asks for (36 a second).
- "PX4 onboard": PX4's default streams on an onboard-mode port (``PX4_ONBOARD_STREAMS``, some
  350 a second: ATTITUDE at 100 Hz, HIGHRES_IMU and ATTITUDE_QUATERNION at 50 Hz, ODOMETRY
  and LOCAL_POSITION_NED at 30 Hz ...), less what the bridge's rate requests lower; with
  ``quiet_streams`` the bridge asks it to stop the rest.
"before" runs the previous reader in the same process as the baseline: a pymavlink
``recv_match`` thread and a heartbeat thread per link, every message decoded, and the rates
asked only for a stream that is missing; "after" is the bridge as it is (``LinkHub``: one
thread, only the messages read are decoded, the rates set once a vehicle is heard; in the
real-time run the loop reads the links on its own wake-ups, ``LinkHub.read_due``, and the
hub's thread stands by; the replays call ``Bridge.feed`` directly, so there the hub's thread
reads).

0. The publish encoder (``encoder``): a frame's 4 ODOMETRY through pymavlink against the
   bridge's own frames (``uwb2mav.mavlink.frames``, byte for byte the same), interleaved.
1. Latency, notification bytes in to pose datagrams out: from handing the notification that
   closes a frame to the decoder until the last pose datagram of that frame has been written
   to its socket (frame assembly's own wait, up to one period, is by design and not counted).
   The simulated session is replayed at ``SPEEDUP`` times real time (the bridge idles between
   notifications as it does live). Reported: wall-clock p50 / p99 / p99.9, and the bridge
   thread's own CPU time for the frame (``time.thread_time``) at the same percentiles: on a
   2-core machine shared with other work the wall tail measures the scheduler (time the
   thread was runnable but not running), the CPU tail measures the bridge. Target p99 < 2 ms.
   Frames that waited more than 1 ms are told apart by the thread's context switches during
   them (``/proc/thread-self/status``): involuntary ones are the scheduler's preemption,
   voluntary ones alone a wait for the GIL, a lock or I/O.
2. Stage breakdown (a second, instrumented replay, exclusive wall time per stage, p50 and
   p99 and share of the mean): decode, assemble, horizontal reduction, fit, integrity (test,
   re-solves, exclusion; a warm frame on the small-layout path, ``joint.warm_fit``, counts its
   test under fit), solution/flags, publish (4 poses), ground station, positions CSV, the rest;
   and the garbage collector's pauses during the plain replay.
   Once more with field errors (entries missing from notifications, gross outliers): a frame
   whose integrity test fails is solved again from fresh starts, and that tail is the solver's.
3. CPU share at 4 tags x 10 Hz in real time: the bridge loop thread's CPU time over wall
   time, and the whole bridge process's (loop, MAVLink readers and heartbeats; the simulated
   radios' thread excluded). Target < 3 % of a core. The same run gives the latency in real
   time (fewer frames, measured from the loop taking the closing notification off its queue):
   with 100 ms between frames the caches are colder than in the faster replay, and each frame
   costs more CPU.

Both with the default environment (no thread variables: OpenBLAS's pool as it comes) and
with every BLAS pool limited to one thread (threadpoolctl); the per-frame solve limits its
own pools either way (uwb2mav/solver/threads.py).

Parts can be run alone: ``BENCH_BRIDGE_PARTS=cpu BENCH_BRIDGE_STREAMS="ArduPilot Copter"
python -m benchmarks bench_bridge`` (``_selected``).
"""

from __future__ import annotations

import gc
import multiprocessing
import os
import queue
import socket
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from sitl.dwm_network import ErrorModel, SimulatedNetwork, static_positions
from sitl.layouts import layout
from sitl.networks import compound_network
from sitl.vehicle import ARDUPILOT_COPTER_STREAMS, PX4_ONBOARD_STREAMS, free_udp_ports
from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.bridge import Bridge
from uwb2mav.bridge_config import BridgeConfig, GroundStation, VehicleLink
from uwb2mav.io.sources import RangeSource
from uwb2mav.mavlink.mav import MavLink
from uwb2mav.ranges import Notification, Range
from uwb2mav.solver import joint, localization
from uwb2mav.solver.threads import single_thread

SPEEDUP = 20.0
"""Replay speed of the latency runs (times real time): a frame every 5 ms."""
LATENCY_S = 100.0
"""Simulated seconds replayed for the latency percentiles (1000 frames)."""
BREAKDOWN_S = 40.0
"""Simulated seconds replayed, instrumented, for the stage breakdown."""
REAL_TIME_S = 20.0
"""Seconds of the real-time run (CPU share, and latency with the caches as cold as live)."""
SQUARE = layout("square", 4)
STREAMS: dict[str, dict[str, float] | None] = {"mock": None, "ArduPilot Copter": ARDUPILOT_COPTER_STREAMS,
                                               "PX4 onboard": PX4_ONBOARD_STREAMS}
"""What the mock vehicles stream from boot (None: the mock's DEFAULT_RATES)."""


class QueueSource(RangeSource):
    """Ranges pushed by another thread."""

    def __init__(self, network, decoder: NotificationDecoder) -> None:  # noqa: ANN001
        self.network = network
        self.decoder = decoder
        self.queue: queue.SimpleQueue[Notification | None] = queue.SimpleQueue()
        self.picked = (0.0, 0.0)
        """perf_counter and thread_time when the loop took the last notification."""

    def _recv_internal(self, timeout_s: float | None) -> list[Range] | None:
        try:
            note = self.queue.get(timeout=timeout_s)
        except queue.Empty:
            return []
        self.picked = (time.perf_counter(), time.thread_time())
        return None if note is None else self.decoder.decode(note)


def _vehicles(ports: list[int], pipe: Any, flavour: str, streams: str) -> None:
    """Child process: mock vehicles at the layout's NED positions until told to stop; sends
    back how many pose messages each received."""
    from sitl.vehicle import Fleet, MockVehicle

    os.nice(10)  # the autopilots run on their own hardware: they must not take the bridge's core here
    fleet = Fleet([MockVehicle(k + 1, p, flavour, position_ned=(SQUARE[k, 0], -SQUARE[k, 1], 0.0),
                               default_streams=STREAMS[streams])
                   for k, p in enumerate(ports)], rate_hz=50.0).start()
    pipe.recv()
    fleet.stop()
    pipe.send([v.counters.received.get("ODOMETRY", 0) for v in fleet.vehicles])
    pipe.send(time.process_time())


class Vehicles:
    """Four mock vehicles in a child process, listening on free loopback ports."""

    def __init__(self, flavour: str = "ardupilot", streams: str = "mock") -> None:
        self.flavour = flavour
        self.ports = free_udp_ports(4)
        ctx = multiprocessing.get_context("spawn")
        self._pipe, child = ctx.Pipe()
        self._proc = ctx.Process(target=_vehicles, args=(self.ports, child, flavour, streams), daemon=True)
        self._proc.start()

    def stop(self) -> list[int]:
        """Stop them; the pose messages each received."""
        self._pipe.send("stop")
        received = self._pipe.recv() if self._pipe.poll(10.0) else []
        self.cpu_s = self._pipe.recv() if self._pipe.poll(5.0) else float("nan")
        """The child process's CPU time, seconds."""
        self._proc.join(5.0)
        return received


def _pymavlink_reader(link: MavLink) -> None:
    """The baseline reader: pymavlink's own ``recv_match`` loop, every message decoded."""
    while not link._stop.is_set():
        try:
            msg = link.conn.recv_match(blocking=True, timeout=0.2)
        except (OSError, ValueError):
            time.sleep(0.05)
            continue
        if msg is not None:
            link._dispatch(msg)


def _bridge(vehicles: Vehicles, gcs_port: int, csv: Path, source_of: Callable, reader: str = "after",
            quiet: bool = False) -> Bridge:
    network = compound_network(4)
    links = tuple(VehicleLink(k, f"udpout:127.0.0.1:{p}", k + 1, vehicles.flavour, "odometry", quiet_streams=quiet)
                  for k, p in enumerate(vehicles.ports))
    config = BridgeConfig(network, None, "bench://", links, (GroundStation(f"udpout:127.0.0.1:{gcs_port}"),))
    bridge = Bridge(config, source_of(network), positions_out=csv)
    if reader == "after":
        bridge.start()
    else:  # the baseline: a reader and a heartbeat thread per link, rates asked only when missing
        for link in [*bridge.vehicle_links.values(), *bridge.gcs_links]:
            link.accept = None
            link.start(config.heartbeat_hz, reader=False)
            threading.Thread(target=_pymavlink_reader, args=(link,), daemon=True).start()
        now = time.monotonic()
        bridge.streams._asked = {(k, name): now for k, streams in bridge.streams.streams.items() for name in streams}
        bridge.streams.start()
        gc.freeze()
    deadline = time.monotonic() + 20.0
    while any(s.attitude_rpy(0.5) is None for s in bridge.vehicle_states.values()):
        if time.monotonic() > deadline:
            raise RuntimeError("bench_bridge: no ATTITUDE from the mock vehicles within 20 s")
        time.sleep(0.05)
    return bridge


def _rx(bridge: Bridge) -> tuple[int, int]:
    """Messages arrived on the bridge's vehicle links so far: (all, decoded)."""
    links = bridge.vehicle_links.values()
    decoded = sum(link.stats.received + link.stats.rejected for link in links)
    return decoded + sum(link.stats.skipped for link in links), decoded


def _thread_cpu() -> dict[str, float]:
    """CPU seconds so far of each thread of this process, by thread name (Linux; else empty)."""
    names = {t.native_id: t.name for t in threading.enumerate()}
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    out: dict[str, float] = {}
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/stat", encoding="ascii") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        name = names.get(int(tid), tid)
        name = "reader" if "_pymavlink_reader" in name else "heartbeat" if name.startswith("hb-") else name
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def _pct(values: list[float] | np.ndarray, scale: float = 1e3) -> str:
    v = np.asarray(values) * scale
    return (f"p50 {np.percentile(v, 50):.3f}, p99 {np.percentile(v, 99):.3f}, "
            f"p99.9 {np.percentile(v, 99.9):.3f}, max {v.max():.3f} ms")


class Stages:
    """Exclusive wall time per named stage of the frame being processed (a stack: entering a
    stage pauses the one around it)."""

    def __init__(self) -> None:
        self.stack: list[str] = []
        self.mark = 0.0
        self.now: dict[str, float] = defaultdict(float)
        self.frames: list[dict[str, float]] = []
        self._fits = 0

    def enter(self, name: str) -> None:
        t = time.perf_counter()
        if self.stack:
            self.now[self.stack[-1]] += t - self.mark
        self.stack.append(name)
        self.mark = t

    def leave(self) -> None:
        t = time.perf_counter()
        self.now[self.stack.pop()] += t - self.mark
        self.mark = t

    def wrap(self, name: str | Callable[[], str], fn: Callable) -> Callable:
        def timed(*args: Any, **kwargs: Any) -> Any:
            self.enter(name if isinstance(name, str) else name())
            try:
                return fn(*args, **kwargs)
            finally:
                self.leave()
        return timed

    def fit_name(self) -> str:
        """The first top-level fit of a frame is the solve; later ones (and those inside the
        exclusion) belong to the integrity monitor."""
        if self.stack and self.stack[-1] in ("fit", "integrity"):
            return self.stack[-1]
        self._fits += 1
        return "fit" if self._fits == 1 else "integrity"

    def frame_done(self) -> None:
        self.frames.append(dict(self.now))
        self.now.clear()
        self._fits = 0

    def drop(self) -> None:
        self.now.clear()
        self._fits = 0


def _instrument(bridge: Bridge, decoder: NotificationDecoder, stages: Stages) -> Callable[[], None]:
    """Stage timers around the bridge's parts; returns the undo."""
    undo = []

    def patch(obj: Any, attr: str, name: str | Callable[[], str]) -> None:
        original = getattr(obj, attr, None)
        if original is None:  # the solver changed shape: its time stays in the stage around it
            return
        setattr(obj, attr, stages.wrap(name, original))
        undo.append((obj, attr, original, isinstance(obj, type) or hasattr(obj, "__file__")))

    patch(decoder, "decode", "decode")
    patch(bridge.assembler, "push", "assemble")
    patch(bridge.assembler, "push_all", "assemble")
    patch(bridge.assembler, "node_ranges", "assemble")
    patch(bridge, "horizontal", "horizontal")
    patch(bridge, "publish", "publish")
    patch(bridge, "publish_ground", "ground station")
    patch(bridge.positions, "write", "positions CSV")
    patch(bridge.localizer, "solve", "solution/flags")
    patch(joint, "fit", stages.fit_name)
    patch(localization, "warm_fit", "fit")  # the warm path: the fit with its covariance and test, in floats
    patch(joint, "_test", "integrity")
    patch(joint, "_exclude", "integrity")
    patch(localization, "solve_checked", "solution/flags")

    def restore() -> None:
        for obj, attr, original, is_module in reversed(undo):
            if is_module:
                setattr(obj, attr, original)
            else:
                delattr(obj, attr)
    return restore


def _switches() -> tuple[int, int]:
    """This thread's (voluntary, involuntary) context switches so far (Linux; else zeros):
    voluntary ones are waits (for the GIL, a lock, I/O), involuntary ones preemption by the
    scheduler."""
    try:
        with open("/proc/thread-self/status", encoding="ascii") as fh:
            text = fh.read()
    except OSError:
        return 0, 0
    fields = dict(line.split(":\t") for line in text.splitlines() if "ctxt_switches" in line)
    return int(fields.get("voluntary_ctxt_switches", 0)), int(fields.get("nonvoluntary_ctxt_switches", 0))


def _replay(bridge: Bridge, decoder: NotificationDecoder, notes: list, stages: Stages | None = None,
            ) -> tuple[list[float], list[float], int, list[tuple[int, int]]]:
    """Feed ``notes`` paced at SPEEDUP; per closing notification its wall and thread-CPU time
    to the end of ``publish`` and the context switches during its ``feed`` (read outside the
    timed span); and the count of notifications that closed more than one frame."""
    published = [0.0, 0.0]
    inner = bridge.publish

    def publish(solution: Any) -> None:
        inner(solution)
        published[0], published[1] = time.perf_counter(), time.thread_time()

    saved = bridge.__dict__.get("publish")
    bridge.publish = publish  # type: ignore[method-assign]
    walls, cpus, multi, switches = [], [], 0, []
    limit = single_thread()  # as Bridge.run holds it around its loop
    limit.__enter__()
    start = time.perf_counter()
    first = notes[0][0]
    for when, addr, value in notes:
        delay = start + (when - first) / SPEEDUP - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        note = Notification(when, when, addr, value)
        v0, i0 = _switches() if stages is None else (0, 0)
        t0, c0 = time.perf_counter(), time.thread_time()
        if stages is not None:
            stages.enter("other")
        solved = bridge.feed(decoder.decode(note))
        if stages is not None:
            stages.leave()
        if not solved:
            if stages is not None:
                stages.drop()
            continue
        multi += len(solved) > 1
        walls.append(published[0] - t0)
        cpus.append(published[1] - c0)
        v1, i1 = _switches() if stages is None else (0, 0)
        switches.append((v1 - v0, i1 - i0))
        if stages is not None:
            stages.frame_done()
    limit.__exit__(None, None, None)
    if saved is None:
        del bridge.publish
    else:
        bridge.publish = saved  # type: ignore[method-assign]
    return walls, cpus, multi, switches


def latency(label: str, errors: ErrorModel | None = None, flavour: str = "ardupilot", streams: str = "mock",
            reader: str = "after") -> None:
    network = compound_network(4)
    sim = SimulatedNetwork(network, static_positions(SQUARE), errors or ErrorModel(), seed=1)
    notes = sim.step(LATENCY_S + BREAKDOWN_S)
    split = next(i for i, n in enumerate(notes) if n[0] > LATENCY_S)
    decoder = NotificationDecoder(network)
    vehicles = Vehicles(flavour, streams)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    label = f"{label}; {streams} streams, {reader}"
    with tempfile.TemporaryDirectory() as tmp:
        bridge = _bridge(vehicles, gcs.getsockname()[1], Path(tmp) / "positions.csv",
                         lambda net: QueueSource(net, decoder), reader)
        pauses: list[float] = []
        gc_start: list[float] = []

        def on_gc(phase: str, info: dict) -> None:
            if phase == "start":
                gc_start.append(time.perf_counter())
            elif gc_start:
                pauses.append(time.perf_counter() - gc_start.pop())

        sent0 = sum(bridge.stats.sent.values())
        verdicts: list[bool | None] = []
        inner_solve = bridge.localizer.solve

        def solve(*args: Any, **kwargs: Any) -> Any:
            sol = inner_solve(*args, **kwargs)
            verdicts.append(sol.integrity if not sol.excluded else False)
            return sol

        bridge.localizer.solve = solve  # type: ignore[method-assign]
        gc_before = [g["collections"] for g in gc.get_stats()]
        gc.callbacks.append(on_gc)
        walls, cpus, multi, switches = _replay(bridge, decoder, notes[:split])
        gc.callbacks.remove(on_gc)
        by_generation = [g["collections"] - b for g, b in zip(gc.get_stats(), gc_before, strict=True)]
        del bridge.localizer.solve
        frames = len(walls)
        sent = sum(bridge.stats.sent.values()) - sent0
        stages = Stages()
        restore = _instrument(bridge, decoder, stages)
        try:
            _replay(bridge, decoder, notes[split:], stages)
        finally:
            restore()
        bridge.close()
    received = vehicles.stop()
    gcs.close()
    w, c, sw = np.array(walls[10:]), np.array(cpus[10:]), np.array(switches[10:]).reshape(-1, 2)
    slow = (w - c) > 1e-3
    print(f"[{label}] latency, notification in -> 4 poses out ({len(w)} frames, {sent} poses sent for {frames} "
          f"frames, received by the vehicles {received}; {multi} notifications closed 2+ frames):")
    print(f"    wall        {_pct(w)}  (target p99 < 2 ms)")
    print(f"    thread CPU  {_pct(c)}")
    print(f"    waiting (wall - CPU) p99 {np.percentile(w - c, 99) * 1e3:.3f} ms; {slow.sum()} frames waited > 1 ms: "
          f"{(slow & (sw[:, 1] > 0)).sum()} preempted by the scheduler, {(slow & (sw[:, 1] == 0)).sum()} only "
          f"blocked (GIL, lock, I/O)")
    print(f"    GC: {len(pauses)} collections (per generation {by_generation}), longest "
          f"{max(pauses, default=0.0) * 1e3:.3f} ms, total {sum(pauses) * 1e3:.1f} ms; mock vehicles' process "
          f"(nice 10) {vehicles.cpu_s:.2f} s CPU")
    print(f"    frames whose integrity test failed (re-solved from fresh starts, or an edge excluded): "
          f"{sum(v is False for v in verdicts)} of {len(verdicts)}")
    _print_stages(stages.frames[10:])


def _print_stages(frames: list[dict[str, float]]) -> None:
    names = ["decode", "assemble", "horizontal", "fit", "integrity", "solution/flags", "publish",
             "ground station", "positions CSV", "other"]
    table = np.array([[f.get(n, 0.0) for n in names] for f in frames]) * 1e3
    total = table.sum(axis=1)
    print(f"    stages ({len(frames)} instrumented frames, exclusive wall ms; total p50 "
          f"{np.percentile(total, 50):.3f}, p99 {np.percentile(total, 99):.3f}):")
    for k, n in enumerate(names):
        col = table[:, k]
        print(f"      {n:15s} p50 {np.percentile(col, 50):7.3f}  p99 {np.percentile(col, 99):7.3f}  "
              f"mean share {100 * col.mean() / total.mean():5.1f} %")


def cpu_share(label: str, flavour: str = "ardupilot", streams: str = "mock", reader: str = "after",
              quiet: bool = False, seconds: float = REAL_TIME_S) -> None:
    network = compound_network(4)
    sim = SimulatedNetwork(network, static_positions(SQUARE), ErrorModel(), seed=2)
    decoder = NotificationDecoder(network)
    vehicles = Vehicles(flavour, streams)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    with tempfile.TemporaryDirectory() as tmp:
        source = QueueSource(network, decoder)
        bridge = _bridge(vehicles, gcs.getsockname()[1], Path(tmp) / "positions.csv", lambda net: source, reader,
                         quiet)
        if quiet:  # let the stop requests go out before measuring
            deadline = time.monotonic() + 15.0
            while time.monotonic() < deadline and any(
                    set(link.stats.skipped_ids) - set(bridge.streams.silenced[k])
                    for k, link in bridge.vehicle_links.items()):
                time.sleep(0.2)
            time.sleep(1.0)
        if bridge.hub is not None:  # past the hub's start-up reading (every datagram as it comes)
            time.sleep(max(bridge.hub.started + bridge.hub.STARTUP_S + 0.5 - time.monotonic(), 0.0))
        radio_cpu = [0.0]

        def radios() -> None:
            c0 = time.thread_time()
            start = time.monotonic()
            while (now := time.monotonic() - start) < seconds:
                for when, addr, value in sim.step(now):
                    source.queue.put(Notification(start + when, time.time(), addr, value))
                time.sleep(0.005)
            source.queue.put(None)
            radio_cpu[0] = time.thread_time() - c0

        frames: list[tuple[float, float]] = []
        publish = bridge.publish

        def timed_publish(solution: Any) -> None:
            publish(solution)
            frames.append((time.perf_counter() - source.picked[0], time.thread_time() - source.picked[1]))

        bridge.publish = timed_publish  # type: ignore[method-assign]
        producer = threading.Thread(target=radios)
        hub0 = (bridge.hub.wakeups, bridge.hub.drains, bridge.hub.lent) if bridge.hub is not None else None
        sent0 = sum(bridge.stats.sent.values())
        rx0 = _rx(bridge)
        threads0 = _thread_cpu()
        cpu0, proc0, wall0 = time.thread_time(), time.process_time(), time.monotonic()
        producer.start()
        stats = bridge.run(lambda: False)
        cpu, wall = time.thread_time() - cpu0, time.monotonic() - wall0
        producer.join()
        proc = time.process_time() - proc0 - radio_cpu[0]
        threads = {k: v - threads0.get(k, 0.0) for k, v in _thread_cpu().items()}
        rx = [b - a for a, b in zip(rx0, _rx(bridge), strict=True)]
        hub = None if hub0 is None or bridge.hub is None else [
            (b - a) / wall for a, b in zip(hub0, (bridge.hub.wakeups, bridge.hub.drains, bridge.hub.lent), strict=True)]
        sent = sum(stats.sent.values()) - sent0
        bridge.close()
    vehicles.stop()
    gcs.close()
    print(f"[{label}; {streams} streams, {reader}{', quiet_streams' if quiet else ''}] CPU, 4 tags x 10 Hz for "
          f"{wall:.1f} s: {stats.frames} frames, {sent} poses sent; {rx[0] / wall:.0f} messages/s in from the "
          f"vehicles, {rx[1] / wall:.0f}/s decoded")
    print(f"    bridge loop thread {cpu:.3f} s = {100 * cpu / wall:.2f} % of a core (target < 3 %); whole bridge "
          f"process (loop, readers, heartbeats) {100 * proc / wall:.2f} %")
    others = ", ".join(f"{k} {100 * v / wall:.2f} %" for k, v in sorted(threads.items())
                       if v > 0 and k not in ("MainThread", producer.name) and not k.isdigit())  # digits: ended
    print(f"    other threads (all of each kind, 10 ms ticks): {others or 'none'}")
    if hub is not None:
        print(f"    LinkHub: its thread woke {hub[0]:.1f}/s and read {hub[1]:.1f}/s; the loop read for it "
              f"(read_due) {hub[2]:.1f}/s")
    w, c = np.array(frames[5:]).T
    print(f"    latency in real time ({len(w)} frames; from the loop taking the notification): wall {_pct(w)}")
    print(f"    latency in real time, thread CPU: {_pct(c)}; {((w - c) > 1e-3).sum()} frames waited > 1 ms")


def encoder(rounds: int = 3000) -> None:
    """The 4 poses of a frame sent with pymavlink (``pose_message``, ``MavLink.send``) and with
    the bridge's own frames (``pose_payload``, ``MavLink.send_payload``, ``Bridge.publish``'s
    way), interleaved in one process over real UDP to a socket that is drained between rounds;
    warm, and with a 10 ms sleep between rounds (caches as cold as between frames)."""
    from uwb2mav.mavlink.publisher import pose_message, pose_of, pose_of_row, pose_payload
    from uwb2mav.solver.localization import Solution

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    links = [MavLink(f"udpout:127.0.0.1:{rx.getsockname()[1]}", 255) for _ in range(4)]
    sol = Solution(SQUARE.astype(float), np.tile(np.eye(2) * 0.01, (4, 1, 1)), np.zeros(4, dtype=int), 0.02, (),
                   np.zeros(0))

    def pymavlink_way() -> None:
        for k, link in enumerate(links):
            link.send(pose_message(link.mav, pose_of(sol, k, 0.3, 1.0, 0.01, (0.01, 0.02, 0.3), 0), "ardupilot",
                                   "odometry"))

    def own_frames() -> None:
        rows, t = (sol.positions.tolist(), sol.covariances.tolist()), int(time.time() * 1e6)
        for k, link in enumerate(links):
            pose = pose_of_row(rows[0][k], rows[1][k], 0.3, 1.0, 0.01, (0.01, 0.02, 0.3), 0)
            link.send_payload(*pose_payload(pose, "ardupilot", "odometry", t))

    for pause in (0.0, 0.01):
        times: dict[str, list[float]] = {"pymavlink": [], "own frames": []}
        for r in range(rounds if pause == 0 else rounds // 10):
            pair = (("pymavlink", pymavlink_way), ("own frames", own_frames))
            for name, fn in pair if r % 2 else pair[::-1]:
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
            try:
                while True:
                    rx.recv(4096)
            except BlockingIOError:
                pass
            if pause:
                time.sleep(pause)
        a, b = (np.percentile(times[n], 50) for n in ("pymavlink", "own frames"))
        print(f"[publish encoder, 4 ODOMETRY, {'warm' if pause == 0 else 'a 10 ms sleep between'}] pymavlink p50 "
              f"{a * 1e6:.1f} us, own frames p50 {b * 1e6:.1f} us: {a / b:.2f}x")
    for link in links:
        link.close()
    rx.close()


def _selected() -> tuple[set[str], set[str] | None, set[str]]:
    """What ``main`` runs: the parts (``BENCH_BRIDGE_PARTS``, comma-separated among latency,
    errors, cpu, blas1, encoder; default all), the streams flavours (``BENCH_BRIDGE_STREAMS``, names of
    ``STREAMS``; default all) and the readers (``BENCH_BRIDGE_READERS``: before, after)."""
    parts = {p.strip() for p in os.environ.get("BENCH_BRIDGE_PARTS", "encoder,latency,errors,cpu,blas1").split(",")}
    streams = os.environ.get("BENCH_BRIDGE_STREAMS")
    readers = {r.strip() for r in os.environ.get("BENCH_BRIDGE_READERS", "before,after").split(",")}
    return parts, None if streams is None else {s.strip() for s in streams.split(",")}, readers


def main() -> None:
    """Everything by default (some 9 minutes); ``_selected`` names the switches that run a part."""
    parts, streams_on, readers = _selected()

    def wanted(streams: str, reader: str = "after") -> bool:
        return (streams_on is None or streams in streams_on) and reader in readers

    load = os.getloadavg()
    print(f"machine: {os.cpu_count()} cores, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    if "encoder" in parts:
        encoder()
    for streams, flavour in (("mock", "ardupilot"), ("PX4 onboard", "px4")):
        for reader in ("before", "after"):
            if "latency" in parts and wanted(streams, reader):
                latency("default environment", flavour=flavour, streams=streams, reader=reader)
    if "errors" in parts and wanted("mock"):
        latency("default environment, field errors: 5 % of entries missing, 0.5 % outliers",
                ErrorModel(dropout_probability=0.05, outlier_probability=0.005))
    for streams, flavour in (("mock", "ardupilot"), ("ArduPilot Copter", "ardupilot"), ("PX4 onboard", "px4")):
        for reader in ("before", "after"):
            if "cpu" in parts and wanted(streams, reader):
                cpu_share("default environment", flavour, streams, reader)
    if "cpu" in parts and wanted("PX4 onboard"):
        cpu_share("default environment", "px4", "PX4 onboard", "after", quiet=True)
    if "blas1" in parts and wanted("PX4 onboard"):
        with threadpool_limits(limits=1):
            latency("BLAS 1 thread", flavour="px4", streams="PX4 onboard")
            cpu_share("BLAS 1 thread", "px4", "PX4 onboard")


if __name__ == "__main__":
    main()
