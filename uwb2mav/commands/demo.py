"""``uwb2mav demo``: the whole pipeline on the built-in simulation, no hardware.

Mock ArduPilot vehicles on loopback UDP, a simulated DWM1001 network ranging between
their true positions, and the bridge in between: notification bytes in, MAVLink out.
The mission ends with every vehicle landed and disarmed; signals and exit codes as for
``uwb2mav run --mission`` (0 flown, 3 cannot be flown, 4 failed or aborted).
"""

from __future__ import annotations

import argparse
import sys
import time
from importlib.resources import files

import numpy as np

from uwb2mav.bridge import Bridge
from uwb2mav.bridge_config import GroundStation, link_problem
from uwb2mav.cli import example_parser, seconds
from uwb2mav.errors import UsageError
from uwb2mav.io.sources import DecodedSource
from uwb2mav.network import load_network
from uwb2mav.solver.geometry import to_gauge
from uwb2mav.solver.localization import crlb


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = example_parser(sub, "demo", "fly mock vehicles on the bridge and a simulated UWB network: square, "
                       "rectangle, square", "uwb2mav demo --vehicles 4")
    p.add_argument("--vehicles", type=int, default=4, help="number of vehicles (4: the paper's layout)")
    p.add_argument("--flavour", choices=("ardupilot", "px4"), default="ardupilot",
                   help="the mock autopilots' rules and messages")
    p.add_argument("--duration", type=seconds, default=45.0, help="at most this many seconds (real time)")
    p.add_argument("--hover", action="store_true", help="no mission: the vehicles stay where they are")
    p.add_argument("--mission", help="mission file (default: square, rectangle, square; 4 vehicles)")
    p.add_argument("--seed", type=int, default=1, help="seed of the simulated ranges' noise")
    p.add_argument("--check", action="store_true", help="only check the mission against the vehicles; send nothing")
    p.add_argument("--ekf-start", type=float, default=3.0,
                   help="seconds the mock autopilots' EKF needs external navigation before it has a position")
    p.add_argument("--quiet", action="store_true", help="no live table")
    p.add_argument("--gcs", action="append", default=[], metavar="SPEC",
                   help="also send the ground-station view here (udpout:127.0.0.1:14560 for "
                        "`uwb2mav monitor`); repeatable")
    p.add_argument("--estimator", choices=("frame", "tracker"), default="frame",
                   help="what the bridge publishes (the summary shows both errors either way)")
    return p


def demo_ground_stations(specs: list[str]) -> tuple[GroundStation, ...]:
    """``--gcs`` links, checked like a bridge config's."""
    for spec in specs:
        problem = link_problem(spec)
        if problem is not None:
            raise UsageError(f"--gcs: expected {problem}")
    return tuple(GroundStation(spec, 2.0) for spec in specs)


def default_network_path() -> str:
    return str(files("uwb2mav").joinpath("data/paper-square.toml"))


def default_mission_path() -> str:
    return str(files("uwb2mav").joinpath("data/demo-mission.toml"))


def live_table(bridge: Bridge, truth: np.ndarray) -> str:
    sol = bridge.last_solution
    lines = [f"{'node':>4} {'x m':>7} {'y m':>7} {'err cm':>7} {'sd cm':>6} {'flags':>5} {'sent':>5}"]
    if sol is None:
        return "waiting for the first frame"
    for k in range(sol.positions.shape[0]):
        x, y = sol.positions[k]
        err = np.linalg.norm(sol.positions[k] - truth[k]) * 100
        sd = np.sqrt(np.trace(sol.covariances[k])) * 100
        lines.append(f"{k:>4} {x:7.3f} {y:7.3f} {err:7.1f} {sd:6.1f} {int(sol.flags[k]):>5} "
                     f"{bridge.stats.sent.get(k, 0):>5}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from sitl.closed_loop import build_world
    from sitl.layouts import layout
    from sitl.networks import compound_network

    if args.vehicles < 3:
        raise UsageError(f"--vehicles {args.vehicles}: at least 3 are needed to fix the relative frame")
    if not args.hover and args.vehicles != 4 and args.mission is None:
        raise UsageError(f"--vehicles {args.vehicles}: the built-in mission flies four; pass --hover or --mission")
    network = load_network(default_network_path()) if args.vehicles == 4 else compound_network(args.vehicles)
    xy = layout("square" if args.vehicles == 4 else "circle", args.vehicles, 3.0)
    world = build_world(network, xy, args.flavour, ekf_start_s=args.ekf_start)
    g = network.gauge
    truth = to_gauge(xy, g.origin, g.x_axis, g.positive_y)
    errors: list[np.ndarray] = []
    with world.fleet:
        config = world.bridge_config(profile=args.flavour, ground_stations=demo_ground_stations(args.gcs),
                                     estimator=args.estimator)
        margin = 0.0 if args.hover else 120.0  # the mission's landing outlasts --duration
        notes = world.simulated_notifications(seed=args.seed, speed=1.0, duration_s=args.duration + margin)
        side = TrackingScore(network)
        source = DecodedSource(notes, network, tap=side.tap)
        bridge = Bridge(config, source).start()
        side.attach(bridge, lambda: world_truth(world, g))

        def score(frame, sol) -> None:  # noqa: ANN001
            if frame.index >= 10:
                errors.append(np.where(sol.good_mask[:, None], sol.positions - truth, np.nan))

        flight = None
        if not args.hover:
            from uwb2mav.flight import FormationFlight, load_mission

            flight = FormationFlight(bridge, load_mission(args.mission or default_mission_path()))
        else:
            bridge.listeners.append(score)
        next_print = time.monotonic() + 1.0
        tty = sys.stdout.isatty() and not args.quiet

        def should_stop() -> bool:
            nonlocal next_print
            if not args.quiet and time.monotonic() >= next_print:
                next_print += 1.0
                table = live_table(bridge, world_truth(world, g))
                if tty:
                    sys.stdout.write("\x1b[H\x1b[J")
                phase = f", flight: {flight.state}" if flight is not None else ""
                print(f"t = {notes.sim_time:5.1f} s{phase}\n{table}", flush=True)
            return flight is not None and flight.done.is_set()

        code = 0
        if flight is not None:
            from uwb2mav.commands.run import fly_mission

            bridge.listeners.append(lambda frame, sol: errors.append(
                np.where(sol.good_mask[:, None], sol.positions - world_truth(world, g), np.nan)))
            code = fly_mission(bridge, flight, args.duration, lambda: should_stop() and None, args.check)
        else:
            bridge.run(should_stop)
        stats = bridge.stats
        time.sleep(0.2)
        bridge.close()
    err = np.array(errors)
    rmse = np.sqrt(np.nanmean((err**2).sum(-1), axis=0))
    bound = crlb(truth, network.measurable_edges(), network.edge_sigmas(0.03))
    elapsed = time.monotonic() - stats.started
    print(f"\nsummary: {args.vehicles} {args.flavour} vehicles, {elapsed:.0f} s, {stats.frames} frames, "
          f"{stats.solved} solved")
    print(f"{'node':>4} {'RMSE cm':>8} {'CRLB cm':>8} {'poses sent':>10} {'fused':>6} {'fused err cm':>12} "
          f"{'armed':>5} {'alt m':>5} {'pose gap armed s':>16}")
    for k in range(network.n_nodes):
        v = world.vehicle(k)
        fused_err = np.linalg.norm(v.estimate[:2] - v.true_pos[:2]) * 100
        print(f"{k:>4} {rmse[k] * 100:8.2f} {bound[k] * 100:8.2f} {stats.sent.get(k, 0):>10} "
              f"{v.counters.odometry_fused:>6} {fused_err:12.2f} {'yes' if v.armed else 'no':>5} "
              f"{-v.true_pos[2]:5.2f} {v.max_pose_gap_armed_s:16.2f}")
    print(side.summary())
    for addr, s in source.tag_stats.items():
        print(f"tag {addr}: {s.rate_hz:.2f} Hz, {len(s.gaps)} gaps, {s.decode_errors} decode errors")
    if flight is not None:
        print(f"\nflight: {flight.state}, {flight.log.setpoints_sent} setpoints sent, {flight.log.pauses} pauses")
        for when, what in flight.log.events:
            print(f"  {when - stats.started:6.1f} s  {what}")
    return code


class TrackingScore:
    """The tracker's error beside the frames': the bridge's own tracker (estimator = "tracker")
    or one fed the same notifications, scored at every frame against the truth."""

    def __init__(self, network) -> None:  # noqa: ANN001
        from uwb2mav.ble.decoding import NotificationDecoder
        from uwb2mav.solver.tracking import Tracker

        self.decoder = NotificationDecoder(network)
        self.tracker = Tracker(network)
        self.own = True
        self.errors: list[np.ndarray] = []

    def tap(self, note) -> None:  # noqa: ANN001
        if self.own:
            self.tracker.push(self.decoder.decode(note))

    def attach(self, bridge: Bridge, truth) -> None:  # noqa: ANN001
        if bridge.tracker is not None:
            self.tracker, self.own = bridge.tracker, False

        def score(frame, sol) -> None:  # noqa: ANN001
            if self.own:
                self.tracker.observe_frame(frame.t, sol)
            if self.tracker.converged:
                est = self.tracker.estimate(max(frame.t, self.tracker.t))
                self.errors.append(np.where((est.flags == 0)[:, None], est.positions - truth(), np.nan))

        bridge.listeners.append(score)

    def summary(self) -> str:
        if not self.errors:
            return "tracking: not converged"
        err = np.array(self.errors)
        rmse = np.sqrt(np.nanmean((err**2).sum(-1), axis=0)) * 100
        s = self.tracker.stats
        return (f"tracking RMSE cm per node: {' '.join(f'{v:.2f}' for v in rmse)} "
                f"(mean {np.nanmean(rmse[1:]):.2f}; {s.rejected} ranges gated, {s.resets} starts)")


def world_truth(world, gauge) -> np.ndarray:  # noqa: ANN001
    """True node positions in the relative frame the bridge solves in."""
    return to_gauge(world.true_positions()[:, :2], gauge.origin, gauge.x_axis, gauge.positive_y)
