"""``uwb2mav record``: stream every tag of a network into a recording."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from uwb2mav.ble.acquisition import WatchdogPolicy
from uwb2mav.ble.dwm1001 import LocationDataMode
from uwb2mav.cli import check_output, example_parser, seconds
from uwb2mav.errors import UsageError
from uwb2mav.io.recording import RecordingWriter
from uwb2mav.io.sources import open_source
from uwb2mav.network import load_network
from uwb2mav.signals import StopFlag
from uwb2mav.stats import TagStats


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = example_parser(sub, "record", "record raw Location Data notifications of every tag (JSON Lines)",
                       "uwb2mav record --network examples/paper-square.toml --out session.jsonl --duration 120")
    p.add_argument("--network", required=True, help="network file (TOML)")
    p.add_argument("--out", required=True, help="recording to write (.jsonl); an existing one needs --force")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--duration", type=seconds, help="seconds to record, > 0 (default: until Ctrl-C)")
    p.add_argument("--source", default="ble://gatttool",
                   help="range source spec: ble://gatttool?hci=hci0, ble://bgapi?port=/dev/ttyACM0, "
                        "ble://bumble?transport=usb:0, sim://square?seed=1, simble://square")
    p.add_argument("--set-mode", choices=[m.name.lower() for m in LocationDataMode],
                   help="write this Location Data Mode to every tag after connecting")
    p.add_argument("--stall-timeout", type=seconds, default=1.0, help="resubscribe after this many silent seconds")
    p.add_argument("--mtu", type=int, default=247, help="ATT MTU to request (0: keep the default 23)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def check_args(args: argparse.Namespace) -> None:
    if args.set_mode and not args.source.startswith("ble:"):
        raise UsageError(f"--set-mode writes the mode to the tags over BLE; --source {args.source} is not a ble:// "
                         "source (simulated and recorded sources do not take it)")
    check_output(args.out, args.force, "--out")


def progress_line(elapsed: float, stats: dict[str, TagStats]) -> str:
    parts = [f"{elapsed:6.1f}s"]
    for addr, s in stats.items():
        part = f"{addr[-5:]} {s.count:5d} {s.rate_hz:4.1f}Hz gaps {len(s.gaps)} err {s.decode_errors}"
        if s.empty or s.position_only:
            part += f" empty {s.empty} pos-only {s.position_only}"
        parts.append(part)
    return " | ".join(parts)


def run(args: argparse.Namespace) -> int:
    network = load_network(args.network)
    mode = LocationDataMode[args.set_mode.upper()] if args.set_mode else None
    policy = WatchdogPolicy(stall_timeout_s=args.stall_timeout, mtu=args.mtu)
    writer = RecordingWriter(args.out, network)
    try:
        source = open_source(args.source, network, tap=writer.write, policy=policy, set_mode=mode)
    except BaseException:
        writer.close()
        Path(args.out).unlink(missing_ok=True)  # it holds the header alone: no recording was made
        raise
    start = time.monotonic()
    next_report = start + 1.0
    try:
        with StopFlag() as stop:
            while not stop.is_set():
                now = time.monotonic()
                if args.duration is not None and now - start >= args.duration:
                    break
                if source.recv(0.1) is None:
                    break
                if not args.quiet and now >= next_report:
                    next_report = now + 1.0
                    print(progress_line(now - start, source.tag_stats), file=sys.stderr, flush=True)
    finally:
        source.close()
        writer.close()
    stats = source.tag_stats
    print(f"recorded {writer.count} notifications to {args.out}")
    for addr, s in stats.items():
        print(f"  {addr}: {s.count} notifications, {s.rate_hz:.2f} Hz, {len(s.gaps)} gaps, "
              f"{s.reconnects} reconnects, {s.decode_errors} decode errors, {s.empty} empty, "
              f"{s.position_only} position-only")
        if s.position_only:
            print(f"  {addr}: in position mode (no distances): run with --set-mode distances")
    return 0
