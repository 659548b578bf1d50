"""``uwb2mav replay``: the bridge loop fed from a recording."""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from uwb2mav.bridge_config import load_bridge_config
from uwb2mav.cli import check_output, example_parser, speed
from uwb2mav.errors import UsageError
from uwb2mav.io.sources import bad_records_line, open_source, unknown_tag_lines
from uwb2mav.signals import StopFlag

if TYPE_CHECKING:
    from uwb2mav.bridge import Bridge


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = example_parser(sub, "replay", "run the bridge from a recording, at real time or as fast as possible",
                       "uwb2mav replay examples/demo-session.jsonl --config examples/bridge-demo.toml "
                       "--speed max --vehicles sitl")
    p.add_argument("recording", help="recording (.jsonl, .jsonl.gz) written by record or run --record; a CSV "
                                     "range log is replayed by run --source csv://FILE")
    p.add_argument("--config", required=True, help="bridge config (TOML): network, calibration, localization, "
                                                   "vehicles; its source is ignored")
    p.add_argument("--speed", default="1", type=speed,
                   help="1 = real time, N = N times faster (finite, > 0), max = no waiting")
    p.add_argument("--positions-out", help="write every solved frame as CSV (t,node,x,y,cov_xx,cov_xy,cov_yy,flags; "
                                           "overwritten if it exists)")
    p.add_argument("--vehicles", choices=("config", "sitl"), default="config",
                   help="sitl: start mock vehicles for the config's [[vehicles]] and send to them instead")
    return p


def _wait_for_attitude(bridge: Bridge, should_stop: Callable[[], bool], timeout_s: float = 10.0) -> None:
    """Hold the replay until every mock vehicle streams its ATTITUDE (no pose goes out without it)."""
    from uwb2mav.bridge import ATTITUDE_MAX_AGE_S

    deadline = time.monotonic() + timeout_s
    states = [bridge.vehicle_states[v.node] for v in bridge.config.vehicles]
    while not should_stop() and time.monotonic() < deadline:
        if all(s.attitude_rpy(ATTITUDE_MAX_AGE_S) is not None for s in states):
            return
        time.sleep(0.02)


def check_args(args: argparse.Namespace) -> None:
    name = args.recording.lower()
    if name.endswith((".csv", ".csv.gz")):
        raise UsageError(f"{args.recording}: replay reads recordings (.jsonl) only; replay a range log with "
                         f"uwb2mav run --config {args.config} --source 'csv://{args.recording}?speed=max'")
    if args.positions_out:
        check_output(args.positions_out, True, "--positions-out")


def run(args: argparse.Namespace) -> int:
    config = load_bridge_config(args.config)
    from uwb2mav.bridge import Bridge  # the solver loads once the config is known to be good

    fleet = None
    if args.vehicles == "sitl":
        from sitl.vehicle import Fleet, MockVehicle, free_udp_ports

        ports = free_udp_ports(len(config.vehicles))
        mocks = [MockVehicle(v.system_id, port, v.profile) for v, port in zip(config.vehicles, ports, strict=True)]
        fleet = Fleet(mocks).start()
        config = dataclasses.replace(config, vehicles=tuple(
            dataclasses.replace(v, link=f"udpout:127.0.0.1:{port}") for v, port in zip(config.vehicles, ports,
                                                                                       strict=True)))
    source = open_source(f"replay://{args.recording}?speed={args.speed}", config.network)
    bridge = Bridge(config, source, args.positions_out).start()
    try:
        with StopFlag() as stop:
            if fleet is not None:
                _wait_for_attitude(bridge, stop.is_set)
            stats = bridge.run(stop.is_set)
        time.sleep(0.3)  # let the last datagrams land
    finally:
        bridge.close()
        if fleet is not None:
            fleet.stop()
    print(f"replayed {args.recording}: {stats.frames} frames, {stats.solved} solved, {stats.dropped} dropped")
    bad = bad_records_line(source)
    if bad:
        print(bad)
    for line in unknown_tag_lines(source, config.network.source):
        print(line)
    for v in config.vehicles:
        line = f"  vehicle node {v.node} (system {v.system_id}): {stats.sent.get(v.node, 0)} poses sent, " \
               f"{stats.withheld.get(v.node, 0)} withheld"
        if fleet is not None:
            c = fleet.by_sysid(v.system_id).counters
            line += f"; received {sum(c.received.values())} messages, fused {c.odometry_fused} poses"
        print(line)
    if stats.flags is not None:
        print("frames withheld per node, and why (flag counts):")
        names = {n.id: n.name for n in config.network.nodes}
        for text in stats.flags.lines(names):
            print(f"  {text}")
    for (i, j), count in sorted(stats.inconsistent.items()):
        print(f"  pair {i}-{j}: {count} ranges shorter than the height difference, dropped")
    if args.positions_out:
        print(f"wrote {args.positions_out}")
    return 0
