"""``uwb2mav run``: the bridge from a config file, until Ctrl-C or SIGTERM.

With ``--mission`` the run lasts as long as the mission: it ends when every vehicle has
landed and disarmed. A first SIGINT/SIGTERM lands every vehicle (poses keep going out
until the last one is disarmed, bounded by the landing timeout), a second exits at once.
Exit codes: 0 mission flown (or ``--check`` passed), 3 mission cannot be flown, 4 mission
failed or aborted (the message names the vehicle and the step).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Callable
from types import FrameType
from typing import TYPE_CHECKING, Any

from uwb2mav.bridge import Bridge
from uwb2mav.bridge_config import load_bridge_config
from uwb2mav.cli import example_parser
from uwb2mav.errors import MissionPlanError
from uwb2mav.io.recording import RecordingWriter
from uwb2mav.io.sources import open_source
from uwb2mav.signals import StopFlag

if TYPE_CHECKING:
    from uwb2mav.flight import FormationFlight


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = example_parser(sub, "run", "run the bridge: ranges in, each vehicle's relative position out over MAVLink",
                       "uwb2mav run --config examples/bridge-demo.toml --positions-out positions.csv")
    p.add_argument("--config", required=True, help="bridge config (TOML)")
    p.add_argument("--source", help="override the config's range source spec")
    p.add_argument("--record", help="also record raw notifications to this .jsonl")
    p.add_argument("--positions-out", help="write every solved frame: t,node,x,y,cov_xx,cov_xy,cov_yy,flags")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--mission", help="fly this mission (TOML: formations with hold times and limits)")
    p.add_argument("--check", action="store_true",
                   help="with --mission: wait for the vehicles, check the whole mission, send nothing, exit 0/3/4")
    p.add_argument("--quiet", action="store_true")
    return p


def status_line(bridge: Bridge) -> str:
    s = bridge.stats
    sent = " ".join(f"v{k}:{n}" for k, n in sorted(s.sent.items()))
    rms = bridge.last_solution.residual_rms if bridge.last_solution is not None else float("nan")
    return f"frames {s.frames} solved {s.solved} dropped {s.dropped} rms {rms * 100:.1f} cm sent {sent}"


def run(args: argparse.Namespace) -> int:
    config = load_bridge_config(args.config, args.source)
    writer = RecordingWriter(args.record, config.network) if args.record else None
    source = open_source(config.source, config.network, tap=writer.write if writer else None)
    live = config.source.startswith("ble:")
    mission = None
    if args.mission:
        from uwb2mav.flight import load_mission

        mission = load_mission(args.mission)
    bridge = Bridge(config, source, args.positions_out, live_clock=live).start()
    if mission is not None:
        try:
            return run_mission(args, bridge, mission)
        finally:
            bridge.close()
            if writer is not None:
                writer.close()
    start = time.monotonic()
    next_report = start + 1.0
    try:
        with StopFlag() as stop:
            def should_stop() -> bool:
                nonlocal next_report
                now = time.monotonic()
                if not args.quiet and now >= next_report:
                    next_report = now + 1.0
                    print(status_line(bridge), file=sys.stderr, flush=True)
                return stop.is_set()

            bridge.run(should_stop, args.duration)
    finally:
        bridge.close()
        if writer is not None:
            writer.close()
    print(status_line(bridge))
    return 0


def run_mission(args: argparse.Namespace, bridge: Bridge, mission: object) -> int:
    """The mission part of ``run``: fly (or ``--check``) it, then the exit code."""
    from uwb2mav.flight import FormationFlight

    flight = FormationFlight(bridge, mission)  # type: ignore[arg-type]
    next_report = time.monotonic() + 1.0

    def status() -> None:
        nonlocal next_report
        if not args.quiet and time.monotonic() >= next_report:
            next_report = time.monotonic() + 1.0
            print(status_line(bridge) + f" flight {flight.state}", file=sys.stderr, flush=True)

    code = fly_mission(bridge, flight, args.duration, status, check_only=args.check)
    print(status_line(bridge))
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
