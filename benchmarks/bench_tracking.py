"""Tracking: accuracy against the simulator's truth and cost, the tracker beside the frame solve.

Network: four compound nodes on the 3 m square (sitl.networks.compound_network), 3 cm range
noise, fixed seeds, simulated time. RMSE: node mean over nodes 1-3 (node 0 is the origin),
tracker at its 20 Hz publication ticks (predicted to them), frames at their frame time (when
the bridge publishes them). Velocity of the frame path: consecutive frames differenced.

1. Hover: RMSE 1 s and 10 s after start (bounds: per-frame CRLB / sqrt(frames)). Targets
   <= 1.2 cm and <= 0.5 cm.
2. Moving formation (nodes 1-3 shuttle 6 m / 18 m along x and back, ruckig-planned): RMSE while
   moving at 1 m/s (<= 3.5 cm) and 3 m/s (<= 6 cm), velocity RMSE at 1 m/s (<= 0.15 m/s), each
   against the frame path on the same ranges (ratio printed).
3. The demo mission's manoeuvres (square, rectangle, square; 1 m/s, 1 m/s^2, 2 m/s^3; 3 s
   holds): RMSE per phase (<= 5 cm).
4. 5 % NLOS outliers (+0.3 m): RMSE against the clean run (within 20 %), hovering and at 1 m/s.
5. The 32-node network circling: tracker against frames (the batched updates' accuracy).
6. Cost: per range update at 4 nodes (<= 0.2 ms), per 100 ms frame at 32 nodes (<= 2 ms),
   each with the frame solve's per-frame time in the same run. The tracker's cost is all its
   work once converged (ranges, frame checks, one estimate per 20 Hz publication tick), CPU
   time (``time.process_time``: the machine's other load does not count, its cache effects
   do); per frame, over the range time it covers, so that it holds every range the network
   delivered (about 128 a frame at 32 nodes: 32 tags, 4 ranges each). Each case runs
   ``COST_RUNS`` times; the run where the tracker cost least is printed, with that run's frame
   solve (the machine's other load slows both, unevenly across runs). Set
   OPENBLAS_NUM_THREADS=1 for the frame solve's figure on a busy machine.

``python -m benchmarks.bench_tracking ab REV [REPS]``: the tracker at git revision REV against
the working tree's on the same calls, alternated in one process (``ab``), for speed work that
must not change an estimate.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass

import numpy as np

from formations.trajectory import Limits
from sitl.dwm_network import ErrorModel, SimulatedNetwork, static_positions
from sitl.layouts import layout
from sitl.motion import Flight, FormationMotion, fly, shuttle
from sitl.networks import compound_network
from sitl.source import SimulatedNotifications
from uwb2mav.io.sources import DecodedSource
from uwb2mav.solver.assembler import FrameAssembler
from uwb2mav.solver.localization import Localizer, crlb
from uwb2mav.solver.tracking import Tracker

NODES = slice(1, None)
COST_RUNS = 3
"""Runs of each cost case; the cheapest is printed."""
SQUARE = layout("square", 4)
NLOS = ErrorModel(nlos_probability=0.05, nlos_bias_m=0.3, nlos_burst_s=0.05)


def rms(values: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def at(f: Flight, seconds: float) -> float:
    return Flight.rmse(f.track_err, np.abs(f.track_t - seconds) < 0.03, NODES)


def hover(net) -> None:  # noqa: ANN001
    bound = float(crlb(SQUARE, net.measurable_edges(), net.edge_sigmas(0.03))[NODES].mean())
    one = [at(fly(net, static_positions(SQUARE), 1.2, seed=s), 1.1) for s in range(20)]
    ten, clean, dirty = [], [], []
    for s in range(6):
        f = fly(net, static_positions(SQUARE), 10.4, seed=s)
        g = fly(net, static_positions(SQUARE), 10.4, seed=s, errors=NLOS)
        ten.append(at(f, 10.1))
        clean.append(Flight.rmse(f.track_err, f.track_t > 1.1, NODES))
        dirty.append(Flight.rmse(g.track_err, g.track_t > 1.1, NODES))
    print(f"hover (per-frame CRLB {bound * 100:.2f} cm): RMSE at 1 s {rms(one) * 100:.2f} cm "
          f"(bound {bound / np.sqrt(10) * 100:.2f}, target <= 1.2), at 10 s {rms(ten) * 100:.2f} cm "
          f"(bound {bound / 10 * 100:.2f}, target <= 0.5)")
    print(f"hover, 5 % NLOS +0.3 m: {rms(dirty) * 100:.2f} cm against {rms(clean) * 100:.2f} cm clean "
          f"({rms(dirty) / rms(clean):.2f}x, target <= 1.2x)")


def moving(net) -> None:  # noqa: ANN001
    print("\nmoving formation, RMSE while moving (3 seeds):")
    print(f"  {'speed':>6} {'tracker cm':>10} {'frames cm':>9} {'ratio':>6} {'vel m/s':>8} {'frame-diff m/s':>14} "
          f"{'NLOS cm':>8}")
    for speed, target in ((1.0, 3.5), (3.0, 6.0)):
        lim = Limits(max_speed_ms=speed, max_accel_ms2=speed, max_jerk_ms3=2 * speed)
        motion = FormationMotion(SQUARE, shuttle(SQUARE, [1, 2, 3], np.array([6.0 * speed, 0.0]), 1, 2.0), lim)
        rows = []
        for seed in (1, 2, 3):
            f = fly(net, motion, motion.duration_s, seed=seed)
            g = fly(net, motion, motion.duration_s, seed=seed, errors=NLOS)
            mt = np.array([motion.phase(t).startswith("move") for t in f.track_t])
            mf = np.array([motion.phase(t).startswith("move") for t in f.frame_t])
            mg = np.array([motion.phase(t).startswith("move") for t in g.track_t])
            rows.append((Flight.rmse(f.track_err, mt, NODES), Flight.rmse(f.frame_err, mf, NODES),
                         Flight.rmse(f.track_vel_err, mt, NODES), Flight.rmse(f.frame_vel_err, mf, NODES),
                         Flight.rmse(g.track_err, mg, NODES)))
        r = np.sqrt(np.mean(np.square(rows), axis=0))
        print(f"  {speed:>4.0f} m/s {r[0] * 100:10.2f} {r[1] * 100:9.2f} {r[1] / r[0]:5.1f}x {r[2]:8.3f} {r[3]:14.3f} "
              f"{r[4] * 100:8.2f}   (targets: <= {target} cm" + (", <= 0.15 m/s)" if speed == 1.0 else ")"))


def mission(net) -> None:  # noqa: ANN001
    # examples/demo-mission.toml: square 3 m, rectangle 4.5 x 3 m, square; node 0 at the origin, node 1 on +x
    rectangle = np.array([[0, 0], [4.5, 0], [0, 3], [4.5, 3]], dtype=float)
    lim = Limits(max_speed_ms=1.0, max_accel_ms2=1.0, max_jerk_ms3=2.0)
    motion = FormationMotion(SQUARE, [(rectangle, 3.0), (SQUARE, 3.0)], lim)
    flights = [fly(net, motion, motion.duration_s, seed=s) for s in (1, 2, 3)]
    print("\ndemo mission manoeuvres, RMSE per phase (3 seeds; target <= 5 cm):")
    for name, t0, t1 in motion.phases:
        if t1 <= 1.1:
            continue  # the lead-in, before the tracker has started
        tr = rms([Flight.rmse(f.track_err, (f.track_t >= max(t0, 1.1)) & (f.track_t < t1), NODES) for f in flights])
        fr = rms([Flight.rmse(f.frame_err, (f.frame_t >= max(t0, 1.1)) & (f.frame_t < t1), NODES) for f in flights])
        print(f"  {name:<8} {t1 - t0:5.1f} s  tracker {tr * 100:5.2f} cm   frames {fr * 100:5.2f} cm")


def _batches(net, positions, seconds: float) -> list:  # noqa: ANN001
    sim = SimulatedNetwork(net, positions, ErrorModel(), seed=7)
    return [b for b in DecodedSource(SimulatedNotifications(sim, speed=None, duration_s=seconds), net) if b]


def _xy(n: int) -> np.ndarray:
    return SQUARE if n == 4 else layout("random", n, size_m=2.0 * np.sqrt(n), seed=n)


def _circling(xy: np.ndarray):  # noqa: ANN202
    """Every node but the origin circles at 0.5 m/s (radius 0.5 m, 1 rad/s), each at its own phase."""
    phase = np.arange(len(xy))[:, None] * 0.7

    def positions(t: float) -> np.ndarray:
        offset = 0.5 * np.c_[np.cos(t + phase), np.sin(t + phase)]
        offset[0] = 0.0
        return xy + offset

    return positions


@dataclass(frozen=True)
class Cost:
    per_range_s: float
    """The tracker's CPU time per range while it ran converged."""
    per_frame_s: float
    """Its CPU time per 100 ms of range time while converged: the ranges of one frame, the
    frame's check and two 20 Hz estimates."""
    ranges_per_frame: float
    """Ranges the network delivered per 100 ms over that time (every one pushed)."""
    network_ranges_per_frame: float
    """Ranges per 100 ms over the whole run (the simulated network's rate, a cross-check)."""
    solve_s: float
    """The frame solve's CPU time per frame."""
    resets: int


class _Solved:
    """The network's notifications of a run (``cost``'s: the 4-node one 3 s, the 32-node one
    4 s; ``moving``: ``_circling``), each with the frame solutions it completed, solved when
    the iteration reaches it (between the tracker's calls, as in the bridge); the solves' CPU
    time and count add up in ``solve_s`` and ``frames``."""

    def __init__(self, n: int, moving: bool) -> None:
        self.net = compound_network(n)
        xy = _xy(n)
        self.batches = _batches(self.net, _circling(xy) if moving else static_positions(xy), 3.0 if n == 4 else 4.0)
        self.solve_s = 0.0
        self.frames = 0

    def __iter__(self):  # noqa: ANN204
        """(frame solutions (t, Solution), notification, the next notification or None)."""
        g = self.net.gauge
        assembler = FrameAssembler(self.net)
        localizer = Localizer(self.net.n_nodes, g.origin, g.x_axis, g.positive_y, sigma=self.net.frame_sigma(0.03))
        for batch, after in zip(self.batches, [*self.batches[1:], None], strict=True):
            solved = []
            for r in batch:
                for frame in assembler.push(r):
                    edges, counts = assembler.node_ranges(frame), assembler.node_counts(frame)
                    t0 = time.process_time()
                    sigma = {e: 0.03 / math.sqrt(counts[e]) for e in edges}
                    solved.append((frame.t, localizer.solve(edges, sigma=sigma)))
                    self.solve_s += time.process_time() - t0
                    self.frames += 1
            yield solved, batch, after


def _drive(tracker: Tracker, steps) -> tuple[float, float, int, list]:  # noqa: ANN001
    """The calls the bridge makes of the tracker, over ``steps`` (``_Solved``'s items): each
    frame checked (``observe_frame``), every notification pushed, an estimate at every 20 Hz
    publication tick. Returns, once the tracker has converged, its CPU time, the range time it
    covers (each notification counts until the next one arrives), the ranges pushed, and the
    estimates given."""
    spent = live_s = 0.0
    ranges = 0
    tick = -math.inf
    estimates = []
    for solved, batch, after in steps:
        live = tracker.converged and after is not None
        t0 = time.process_time()
        for t, sol in solved:
            tracker.observe_frame(t, sol)
        tracker.push(batch)
        if live and batch[0].t >= tick:
            estimates.append(tracker.estimate(batch[0].t))
            tick = batch[0].t + 0.05
        if live:
            spent += time.process_time() - t0
            ranges += len(batch)
            live_s += after[0].t - batch[0].t
    return spent, live_s, ranges, estimates


def cost(n: int, moving: bool = False) -> Cost:
    """The tracker's cost, all its work as the bridge asks for it once it has converged
    (``_drive``), the frames solved in between. Per frame: that CPU time over the range time it
    covers, divided into 100 ms frames, so that every range the network produced in that time
    is in the figure. ``moving``: ``_circling``."""
    run = _Solved(n, moving)
    tracker = Tracker(run.net)
    track_t, live_s, ranges, _ = _drive(tracker, run)
    batches = run.batches
    network_rate = sum(len(b) for b in batches) / (batches[-1][0].t - batches[0][0].t) * 0.1
    return Cost(track_t / ranges, track_t / live_s * 0.1, ranges / live_s * 0.1, network_rate,
                run.solve_s / run.frames, tracker.stats.resets)


def accuracy32() -> None:
    """The 32-node network circling (``_circling``), tracker against frames: the batched updates
    (``TrackerConfig.batch_s``) must not cost accuracy."""
    net = compound_network(32)
    xy = _xy(32)
    flights = [fly(net, _circling(xy), 4.0, seed=s) for s in (1, 2)]
    tr = rms([Flight.rmse(f.track_err, f.track_t > 1.5, NODES) for f in flights])
    fr = rms([Flight.rmse(f.frame_err, f.frame_t > 1.5, NODES) for f in flights])
    vel = rms([Flight.rmse(f.track_vel_err, f.track_t > 1.5, NODES) for f in flights])
    print(f"\n32 nodes circling at 0.5 m/s (2 seeds, after 1.5 s): tracker {tr * 100:.2f} cm, frames {fr * 100:.2f} cm "
          f"({fr / tr:.1f}x), tracker velocity {vel:.3f} m/s")


def ab(rev: str = "HEAD", reps: int = 7) -> None:
    """Interleaved A/B: the tracker at git revision ``rev`` against the working tree's, on the
    same recorded calls (``_drive``'s: every notification pushed, each frame checked, the 20 Hz
    estimates; the frames solved once, before, not in between), alternated ``reps``
    times; CPU time per 100 ms frame, best of each, and the median of the pairs' ratios. The
    two trackers' estimates must agree to 1e-9 m and m/s, flags equal.
    ``python -m benchmarks.bench_tracking ab [rev] [reps]``."""
    import importlib.util
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    import uwb2mav.solver.tracking as tracking

    source = subprocess.run(["git", "show", f"{rev}:uwb2mav/solver/tracking.py"], check=True, capture_output=True,
                            text=True, cwd=Path(__file__).resolve().parents[1]).stdout
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "tracking_ab_old.py"
        path.write_text(source)
        spec = importlib.util.spec_from_file_location("tracking_ab_old", path)
        old = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
        sys.modules["tracking_ab_old"] = old
        spec.loader.exec_module(old)  # type: ignore[union-attr]
    print(f"tracker at {rev} (old) against the working tree (new), CPU time per 100 ms frame, best of {reps}:")
    for n, moving in ((32, True), (32, False), (4, True), (4, False)):
        run = _Solved(n, moving)
        steps = list(run)  # solved once, before any tracker runs
        times: dict[str, list[float]] = {"old": [], "new": []}
        given: dict[str, list] = {}
        for _ in range(reps):
            for name, module in (("old", old), ("new", tracking)):
                spent, live_s, _, given[name] = _drive(module.Tracker(run.net), steps)
                times[name].append(spent / live_s * 0.1)
        ea, eb = given["old"], given["new"]
        assert len(ea) == len(eb)
        dp = max(float(np.nanmax(np.abs(x.positions - y.positions))) for x, y in zip(ea, eb, strict=True))
        dv = max(float(np.nanmax(np.abs(x.velocities - y.velocities))) for x, y in zip(ea, eb, strict=True))
        same = all(np.array_equal(x.flags, y.flags) for x, y in zip(ea, eb, strict=True))
        assert dp < 1e-9 and dv < 1e-9 and same, (dp, dv, same)
        to, tn = min(times["old"]), min(times["new"])
        pairs = float(np.median(np.array(times["new"]) / np.array(times["old"])))
        print(f"  {n:>2} nodes {'moving' if moving else 'still':>6}: old {to * 1e3:.3f} ms, new {tn * 1e3:.3f} ms, "
              f"new/old {tn / to:.3f} (median of pairs {pairs:.3f}); estimates within {dp:.1e} m, {dv:.1e} m/s, "
              "flags equal")


def main() -> None:
    net = compound_network(4)
    hover(net)
    moving(net)
    mission(net)
    accuracy32()
    print(f"\ncost (same run, CPU time, the cheapest of {COST_RUNS} runs; frame solve = joint Localizer per 100 ms "
          "frame):")
    for (n, target), flying in itertools.product(((4, "<= 0.2 ms per range"), (32, "<= 2 ms per frame")),
                                                 (False, True)):
        c = min((cost(n, flying) for _ in range(COST_RUNS)), key=lambda c: c.per_frame_s)
        print(f"  {n:>2} nodes {'moving' if flying else 'still':>6}: tracker {c.per_range_s * 1e6:6.1f} us per range, "
              f"{c.per_frame_s * 1e3:6.2f} ms per frame ({c.ranges_per_frame:.0f} ranges a frame, network "
              f"{c.network_ranges_per_frame:.0f}); frame solve {c.solve_s * 1e3:6.2f} ms per frame; "
              f"tracker/frame {c.per_frame_s / c.solve_s:.2f}x; resets {c.resets}  (target {target})")


if __name__ == "__main__":
    import sys

    if sys.argv[1:2] == ["ab"]:
        ab(*sys.argv[2:3], *(int(a) for a in sys.argv[3:4]))
    else:
        main()
