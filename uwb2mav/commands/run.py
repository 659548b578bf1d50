"""``uwb2mav run``: the bridge from a config file, until Ctrl-C or SIGTERM.

With ``--mission`` the run lasts as long as the mission: it ends when every vehicle has
landed and disarmed. A first SIGINT/SIGTERM lands every vehicle (poses keep going out
until the last one is disarmed, bounded by the landing timeout), a second exits at once.
Exit codes: 0 mission flown (or ``--check`` passed), 3 mission cannot be flown, 4 mission
failed or aborted (the message names the vehicle and the step).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable
from types import FrameType
from typing import TYPE_CHECKING, Any

from uwb2mav.bridge_config import VehicleLink, config_search_path, find_config, load_bridge_config
from uwb2mav.cli import check_output, example_parser, int_in, seconds
from uwb2mav.errors import ConfigError, MissionPlanError, OptionError, UsageError
from uwb2mav.io.recording import RecordingWriter
from uwb2mav.io.sources import bad_records_line, open_source, unknown_tag_lines
from uwb2mav.signals import StopFlag

log = logging.getLogger(__name__)


HEARTBEAT_GRACE_S = 3.0
"""A vehicle that sent no HEARTBEAT this long after start is warned about (autopilots send 1 Hz)."""


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = example_parser(sub, "run", "run the bridge: ranges in, each vehicle's relative position out over MAVLink",
                       "uwb2mav run --config examples/bridge-demo.toml --link 0=udpout:127.0.0.1:14551 "
                       "--gcs udpout:127.0.0.1:14560")
    p.add_argument("--config", help="bridge config (TOML); default: the first bridge.toml in "
                                    + ", ".join(str(d) for d in config_search_path()))
    p.add_argument("--source", help="override the config's range source spec (ble://, replay://, csv://, sim://, "
                                    "simble://)")
    p.add_argument("--link", action="append", default=[], metavar="NODE=SPEC",
                   help="the vehicle on NODE talks on SPEC (udpout:HOST:PORT, tcp:HOST:PORT, /dev/ttyAMA0,921600): "
                        "replaces its [[vehicles]] link or adds the vehicle (system id from the network file); "
                        "repeatable")
    p.add_argument("--gcs", action="append", default=[], metavar="SPEC",
                   help="add a ground-station link (like MAVProxy's --out); repeatable")
    p.add_argument("--baudrate", type=int_in(1200, 12_000_000), metavar="BAUD",
                   help="baud rate of serial links that name none (/dev/ttyAMA0 -> /dev/ttyAMA0,BAUD)")
    p.add_argument("--record", help="also record raw notifications to this .jsonl (an existing one needs --force)")
    p.add_argument("--force", action="store_true", help="overwrite --record and --positions-out if they exist")
    p.add_argument("--positions-out", help="write every solved frame: t,node,x,y,cov_xx,cov_xy,cov_yy,flags "
                                           "(an existing one needs --force)")
    p.add_argument("--duration", type=seconds, help="stop after this many seconds (default: until Ctrl-C/SIGTERM)")
    p.add_argument("--mission", help="fly this mission (TOML: formations with hold times and limits)")
    p.add_argument("--check", action="store_true",
                   help="with --mission: wait for the vehicles, check the whole mission, send nothing, exit 0/3/4")
    return p


def check_args(args: argparse.Namespace) -> None:
    if args.config is None:
        found = find_config()
        if found is None:
            raise UsageError("no --config given and no bridge.toml in "
                             + ", ".join(str(d) for d in config_search_path()))
        args.config = str(found)
        logging.getLogger(__name__).info("using the bridge config %s", found)
    if args.record:
        check_output(args.record, args.force, "--record")
    if args.positions_out:
        check_output(args.positions_out, args.force, "--positions-out")


if TYPE_CHECKING:
    from uwb2mav.bridge import Bridge
    from uwb2mav.flight import FormationFlight, Mission


class HeartbeatWatch:
    """Which vehicles have sent a HEARTBEAT on their link; warns once per vehicle after ``grace_s``."""

    def __init__(self, bridge: Bridge, grace_s: float = HEARTBEAT_GRACE_S) -> None:
        self.bridge = bridge
        self.grace_s = grace_s
        self.start = time.monotonic()
        self.warned: set[int] = set()

    def silent(self) -> list[VehicleLink]:
        """Vehicles without any HEARTBEAT from their system id so far."""
        links = self.bridge.vehicle_links
        return [v for v in self.bridge.config.vehicles if links[v.node].latest(v.system_id, "HEARTBEAT") is None]

    def check(self, now: float) -> None:
        if now - self.start < self.grace_s:
            return
        for v in self.silent():
            if v.node not in self.warned:
                self.warned.add(v.node)
                log.warning("vehicle node %d (system %d) on %s: no HEARTBEAT within %.0f s; is the link right, "
                            "the autopilot on and its port's protocol MAVLink 2?",
                            v.node, v.system_id, v.link, self.grace_s)

    def status(self) -> str:
        if time.monotonic() - self.start < self.grace_s:
            return ""
        silent = self.silent()
        return " no heartbeat: " + " ".join(f"v{v.node}" for v in silent) if silent else ""


def status_line(bridge: Bridge, watch: HeartbeatWatch | None = None) -> str:
    s = bridge.stats
    sent = " ".join(f"v{k}:{n}" for k, n in sorted(s.sent.items()))
    rms = bridge.last_solution.residual_rms if bridge.last_solution is not None else float("nan")
    return (f"frames {s.frames} solved {s.solved} dropped {s.dropped} rms {rms * 100:.1f} cm sent {sent}"
            + (watch.status() if watch is not None else ""))


def run(args: argparse.Namespace) -> int:
    config = load_bridge_config(args.config, args.source, args.link, args.gcs, args.baudrate)
    from uwb2mav.bridge import Bridge  # the solver loads once the inputs are known to be good

    log.info("%s: source %s, %d vehicles, %d ground stations", config.path, config.source, len(config.vehicles),
             len(config.ground_stations))
    for v in config.vehicles:
        log.debug("vehicle node %d: system %d, %s, %s on %s", v.node, v.system_id, v.profile, v.message, v.link)
    from uwb2mav.flight import load_mission

    mission = load_mission(args.mission) if args.mission else None  # every file read before anything starts
    writer = RecordingWriter(args.record, config.network) if args.record else None
    try:
        source = open_source(config.source, config.network, tap=writer.write if writer else None)
    except ConfigError as exc:
        if writer is not None:
            writer.close()
        if args.source:
            raise OptionError(f"--source: {exc}") from None
        raise
    live = config.source.startswith("ble:")
    try:
        bridge = Bridge(config, source, args.positions_out, live_clock=live).start()
    except BaseException:
        source.close()
        if writer is not None:
            writer.close()
        raise
    if mission is not None:
        try:
            return run_mission(args, bridge, mission)
        finally:
            bridge.close()
            if writer is not None:
                writer.close()
    start = time.monotonic()
    next_report = start + 1.0
    watch = HeartbeatWatch(bridge)
    try:
        with StopFlag() as stop:
            def should_stop() -> bool:
                nonlocal next_report
                now = time.monotonic()
                watch.check(now)
                if not args.quiet and now >= next_report:
                    next_report = now + 1.0
                    print(status_line(bridge, watch), file=sys.stderr, flush=True)
                return stop.is_set()

            bridge.run(should_stop, args.duration)
    finally:
        bridge.close()
        if writer is not None:
            writer.close()
    print(status_line(bridge, watch))
    bad = bad_records_line(source)
    if bad:
        print(bad)
    for line in unknown_tag_lines(source, config.network.source):
        print(line)
    for v in watch.silent():
        print(f"vehicle node {v.node} (system {v.system_id}) on {v.link}: no HEARTBEAT received")
    return 0


def run_mission(args: argparse.Namespace, bridge: Bridge, mission: Mission) -> int:
    """The mission part of ``run``: fly (or ``--check``) it, then the exit code."""
    from uwb2mav.flight import FormationFlight

    flight = FormationFlight(bridge, mission)
    next_report = time.monotonic() + 1.0
    watch = HeartbeatWatch(bridge)

    def status() -> None:
        nonlocal next_report
        now = time.monotonic()
        watch.check(now)
        if not args.quiet and now >= next_report:
            next_report = now + 1.0
            print(status_line(bridge, watch) + f" flight {flight.state}", file=sys.stderr, flush=True)

    code = fly_mission(bridge, flight, args.duration, status, check_only=args.check)
    print(status_line(bridge, watch))
    return code


class MissionSignals:
    """SIGINT/SIGTERM while a mission runs: the first lands every vehicle (poses keep flowing
    until the last is disarmed), the second stops at once."""

    def __init__(self, flight: FormationFlight) -> None:
        self.flight = flight
        self.count = 0
        self._previous: dict[int, Any] = {}

    def _handler(self, signum: int, _frame: FrameType | None) -> None:
        self.count += 1
        name = signal.Signals(signum).name
        if self.count == 1:
            print(f"uwb2mav: {name}: landing every vehicle (again to exit at once)", file=sys.stderr, flush=True)
            self.flight.abort(f"{name} received")
        else:
            print(f"uwb2mav: {name} again: exiting now", file=sys.stderr, flush=True)

    @property
    def hard(self) -> bool:
        return self.count >= 2

    def __enter__(self) -> MissionSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def fly_mission(bridge: Bridge, flight: FormationFlight, duration_s: float | None = None,
                status: Callable[[], None] | None = None, check_only: bool = False) -> int:
    """Run the bridge while ``flight`` flies (or only checks) its mission; the exit code.

    0: flown (or checked) and every vehicle landed and disarmed; 3: the mission cannot be
    flown (``--check`` or the check before the first command); 4: it failed or was aborted
    (a signal, ``duration_s``, a vehicle lost), the vehicles landed when they could.
    """
    flight.start(check_only=check_only)
    start = time.monotonic()
    with MissionSignals(flight) as signals:
        def should_stop() -> bool:
            if status is not None:
                status()
            if duration_s is not None and time.monotonic() - start >= duration_s:
                flight.abort(f"--duration {duration_s:g} s reached")
            return flight.done.is_set() or signals.hard

        bridge.run(should_stop)
        if not flight.done.is_set() and not signals.hard:
            flight.abort("the range source ended")
            flight.done.wait(flight.mission.timeouts.land_s)
    flight.stop()
    for line in flight.report():
        print(line)
    if flight.state in ("done", "checked"):
        print(f"mission {flight.state}")
        return 0
    print(f"uwb2mav: mission {flight.state}: {flight.error}", file=sys.stderr)
    return 3 if isinstance(flight.error, MissionPlanError) else 4
