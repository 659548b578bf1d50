"""``uwb2mav run``: the bridge from a config file, until Ctrl-C or SIGTERM."""

from __future__ import annotations

import argparse
import sys
import time

from uwb2mav.bridge import Bridge
from uwb2mav.bridge_config import load_bridge_config
from uwb2mav.cli import example_parser
from uwb2mav.io.recording import RecordingWriter
from uwb2mav.io.sources import open_source
from uwb2mav.signals import StopFlag


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = example_parser(sub, "run", "run the bridge: ranges in, each vehicle's relative position out over MAVLink",
                       "uwb2mav run --config examples/bridge-demo.toml --positions-out positions.csv")
    p.add_argument("--config", required=True, help="bridge config (TOML)")
    p.add_argument("--source", help="override the config's range source spec")
    p.add_argument("--record", help="also record raw notifications to this .jsonl")
    p.add_argument("--positions-out", help="write every solved frame: t,node,x,y,cov_xx,cov_xy,cov_yy,flags")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--mission", help="fly this mission (TOML: formations with hold times and limits)")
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
    bridge = Bridge(config, source, args.positions_out, live_clock=live).start()
    flight = None
    if args.mission:
        from uwb2mav.flight import FormationFlight, load_mission

        flight = FormationFlight(bridge, load_mission(args.mission)).start()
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
        if flight is not None:
            flight.stop()
        bridge.close()
        if writer is not None:
            writer.close()
    print(status_line(bridge))
    if flight is not None:
        print(f"flight: {flight.state}" + (f" ({flight.error})" if flight.error else ""))
    return 0
