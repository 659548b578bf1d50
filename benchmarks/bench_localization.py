"""Localization speed and integrity, ratios against baselines run in the same process.

1. Per-frame time, 4 nodes, six edges: joint (the Localizer, warm-started from the previous
   frame, as the bridge runs it) against the paper's seed method, both as ``mode="seed"``
   and as a plain implementation written here (one ``least_squares(method="trf")`` per
   node from its two ranges, nothing else); the ratio is against the faster of the two.
   The three run in interleaved rounds, each method's best round counting.
   Target: >= 5x. Run with the default environment and again with every BLAS pool limited
   to one thread (threadpoolctl), the baselines included.
2. The integrity checks' share of the per-frame time (chi-square test, observability, flip
   search): the same frames with them replaced by no-ops, in interleaved rounds. Target:
   <= 30 %.
3. Batch throughput (solve_batch) against the per-frame seed loop. Target: >= 50x.
4. Per-frame joint time for 8, 16, 32, 64 fully connected nodes (target < 10 ms at 64) and a
   256-node range-limited mesh (edges < 8 m, density as the 32-node one below), warm
   (target < 10 ms) and cold (target < 200 ms). Warm: the Localizer's steady state, every
   frame started from the previous one's solution (the start-up frame is not timed: it is
   the cold case). Cold: ``solve`` without a start (all fresh starts), in a process that
   has solved the same edge set before (its layout is cached, its last factor is not). Wall time and CPU time: on
   a shared machine the CPU time is the one that says what the solver costs. The 256-node mesh takes the banded
   path (``solver.banded``: banded Cholesky, covariance blocks from the selected inverse); the 64-node full
   mesh has no band and stays dense.
5. Long runs, 10 000 frames each (solve_batch, the Localizer's path): near-collinear 5 nodes
   (full mesh), 6 nodes with 40 % of the edges missing, 32 nodes with edges < 8 m in a 20 m
   square. Unflagged gross errors (error > max(0.3 m, 6x CRLB)), RMSE/CRLB of the published
   (flags 0) positions, fraction of node-frames published. Targets: 0, <= 1.1.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from unittest import mock

import numpy as np
from scipy.optimize import least_squares
from threadpoolctl import threadpool_limits

from benchmarks.timing import best_of
from sitl.layouts import layout
from uwb2mav.solver import integrity, joint, problem
from uwb2mav.solver.batch import solve_batch
from uwb2mav.solver.localization import Localizer, crlb, solve

SIGMA = 0.03


def frames_for(truth: np.ndarray, count: int, seed: int, edges: list | None = None) -> tuple[list, list]:
    n = len(truth)
    edges = edges if edges is not None else [(i, j) for i in range(n) for j in range(i + 1, n)]
    rng = np.random.default_rng(seed)
    true = np.array([np.linalg.norm(truth[i] - truth[j]) for i, j in edges])
    return [dict(zip(edges, true + rng.normal(0, SIGMA, len(edges)), strict=True)) for _ in range(count)], edges


def plain_seed(frame: dict, n: int) -> np.ndarray:
    """The paper's method, plainly: node 1 at (d01, 0), every other node from its ranges to
    nodes 0 and 1 by one trf solve from a point above the axis."""
    d01 = frame[(0, 1)]
    out = np.zeros((n, 2))
    out[1] = (d01, 0.0)
    for k in range(2, n):
        d0, d1 = frame[(0, k)], frame[(1, k)]

        def residuals(p: np.ndarray, d0: float = d0, d1: float = d1) -> np.ndarray:
            return np.array([np.hypot(p[0], p[1]) - d0, np.hypot(p[0] - d01, p[1]) - d1])

        out[k] = least_squares(residuals, np.array([0.5 * d01, d01]), method="trf").x
    return out


def per_frame_time(frames: list, fn: Callable[[dict], object], rounds: int = 3,
                   clock: Callable[[], float] = time.perf_counter) -> float:
    best = float("inf")
    for _ in range(rounds):
        t0 = clock()
        for f in frames:
            fn(f)
        best = min(best, clock() - t0)
    return best / len(frames)


def joint_time(frames: list, n: int, truth: np.ndarray, clock: Callable[[], float] = time.perf_counter,
               rounds: int = 3) -> float:
    """Per-frame time of the Localizer on ``frames`` after a start-up solve of the first one
    (not timed: its cost is the cold one, reported apart), best of ``rounds`` runs, seconds."""
    best = float("inf")
    for _ in range(rounds):
        loc = Localizer(n)
        loc.solve(frames[0])
        t0 = clock()
        for f in frames:
            loc.solve(f)
        best = min(best, clock() - t0)
    return best / len(frames)


def rmse(est: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(((est - truth) ** 2).sum(-1).mean(0))[1:].mean())


ROUNDS = 5
"""Interleaved rounds of the per-frame comparison: each method's best round counts, so a load
spike on the shared machine in one method's run does not decide the ratio."""


def per_frame_section(label: str) -> float:
    truth = layout("square", 4)
    frames, edges = frames_for(truth, 400, 0)
    def methods(clock: Callable[[], float]) -> dict[str, Callable[[], float]]:
        return {
            "joint": lambda: joint_time(frames, 4, truth, clock, rounds=1),
            "seed": lambda: per_frame_time(frames, lambda f: solve(f, 4, "seed"), rounds=1, clock=clock),
            "plain": lambda: per_frame_time(frames, lambda f: plain_seed(f, 4), rounds=1, clock=clock),
        }

    best = {(clock, name): float("inf") for clock in (time.perf_counter, time.process_time) for name in methods(clock)}
    for _ in range(ROUNDS):
        for clock in (time.perf_counter, time.process_time):
            for name, run in methods(clock).items():
                best[clock, name] = min(best[clock, name], run())
    joint_t, seed_t, plain_t = (best[time.perf_counter, name] for name in ("joint", "seed", "plain"))
    cpu_joint = best[time.process_time, "joint"]
    cpu_base = min(best[time.process_time, "seed"], best[time.process_time, "plain"])
    loc = Localizer(4)
    est = np.array([loc.solve(f).positions for f in frames])
    plain = np.array([plain_seed(f, 4) for f in frames])
    bound = float(crlb(truth, edges, SIGMA)[1:].mean())
    base = min(seed_t, plain_t)
    print(f"per frame, 4 nodes, 6 edges, {label} (CRLB mean {bound * 100:.2f} cm; best of {ROUNDS} interleaved "
          "rounds):")
    print(f"  joint (Localizer)     {joint_t * 1e6:8.0f} us   RMSE {rmse(est, truth) * 100:.2f} cm")
    print(f"  seed, mode='seed'     {seed_t * 1e6:8.0f} us")
    print(f"  seed, plain           {plain_t * 1e6:8.0f} us   RMSE {rmse(plain, truth) * 100:.2f} cm")
    print(f"  faster seed / joint   {base / joint_t:.1f}x  (target >= 5x)")
    print(f"  by CPU time (process_time, every thread): joint {cpu_joint * 1e6:.0f} us, faster seed "
          f"{cpu_base * 1e6:.0f} us, {cpu_base / cpu_joint:.1f}x")
    return joint_t


def integrity_share() -> None:
    truth = layout("square", 4)
    frames, _ = frames_for(truth, 400, 3)
    full = bare = float("inf")
    for _ in range(ROUNDS):  # interleaved, as the per-frame comparison
        full = min(full, joint_time(frames, 4, truth, rounds=1))
        with mock.patch.object(integrity, "passes", lambda *a: None), \
                mock.patch.object(integrity, "passes_floats", lambda *a: None), \
                mock.patch.object(integrity, "unobservable", lambda *a: None), \
                mock.patch.object(joint, "not_unique", lambda layout: np.zeros(layout.n_nodes, dtype=bool)):
            bare = min(bare, joint_time(frames, 4, truth, rounds=1))
    print(f"\nintegrity checks: {full * 1e6:.0f} us a frame with, {bare * 1e6:.0f} us without: "
          f"{100 * (full - bare) / full:.0f} % of the per-frame time (target <= 30 %)")


def batch_section() -> None:
    truth = layout("square", 4)
    many, _ = frames_for(truth, 3000, 1)
    batch_t = seed_t = float("inf")
    for _ in range(3):  # interleaved rounds, best of each
        batch_t = min(batch_t, best_of(lambda: solve_batch(many, 4), repeat=1) / len(many))
        seed_t = min(seed_t, per_frame_time(many[:300], lambda f: solve(f, 4, "seed"), rounds=1))
    print(f"\nbatch, 4 nodes: {batch_t * 1e6:.1f} us/frame, {seed_t / batch_t:.0f}x the per-frame seed loop "
          "(target >= 50x)")


def range_limited(n: int, size: float, reach: float, seed: int) -> tuple[np.ndarray, list]:
    truth = layout("random", n, size_m=size, seed=seed)
    edges = [(i, j) for i in range(n) for j in range(i + 1, n) if np.linalg.norm(truth[i] - truth[j]) < reach]
    return truth, edges


def size_section() -> None:
    print("\nper frame, joint (Localizer): warm (steady state, from the previous frame's solution) and cold")
    print("(solve() without a start: every fresh start); wall best of 3, and CPU time (process_time) best of 3:")
    print(f"  {'nodes':>5} {'edges':>6} {'warm ms':>8} {'cpu ms':>7} {'cold ms':>8} {'cpu ms':>7}")
    for n in (8, 16, 32, 64):
        truth_n = layout("random", n, size_m=2.0 * np.sqrt(n), seed=n)
        frames_n, edges_n = frames_for(truth_n, 30 if n < 64 else 12, n)
        _size_row(str(n), frames_n, n, truth_n, len(edges_n), "   (target: warm < 10 ms)" if n == 64 else "")
    truth, edges = range_limited(256, 40.0, 8.0, 256)
    frames, _ = frames_for(truth, 10, 7, edges)
    _size_row("256", frames, 256, truth, len(edges), "   (mesh, edges < 8 m in 40 m; targets: warm < 10, cold < 200)")


def _size_row(label: str, frames: list, n: int, truth: np.ndarray, edges: int, note: str) -> None:
    warm = joint_time(frames, n, truth)
    warm_cpu = joint_time(frames, n, truth, time.process_time)
    cold = min(_cold(f, n, time.perf_counter) for f in frames[:3])
    cold_cpu = min(_cold(f, n, time.process_time) for f in frames[:3])
    print(f"  {label:>5} {edges:>6} {warm * 1e3:8.2f} {warm_cpu * 1e3:7.2f} {cold * 1e3:8.1f} {cold_cpu * 1e3:7.1f}"
          + note)


def _cold(frame: dict, n: int, clock: Callable[[], float]) -> float:
    problem.clear_factor_cache()  # no factor kept from an earlier solve of these edges
    return _timed(lambda: solve(frame, n), clock)


def _timed(fn: Callable[[], object], clock: Callable[[], float] = time.perf_counter) -> float:
    t0 = clock()
    fn()
    return clock() - t0


def long_run(name: str, truth: np.ndarray, edges: list, frames: int = 10_000) -> None:
    data, _ = frames_for(truth, frames, 11, edges)
    t0 = time.perf_counter()
    sol = solve_batch(data, len(truth), same_side=False)
    took = time.perf_counter() - t0
    bound = crlb(truth, edges, SIGMA)
    good = sol.good_mask
    err = np.hypot(*(np.nan_to_num(sol.positions) - truth).transpose(2, 0, 1))
    gross = good & (err > np.maximum(0.3, 6 * bound))
    free = bound > 0
    published = good[:, free]
    rmse_node = np.sqrt(np.array([(err[good[:, k], k] ** 2).mean() if good[:, k].any() else np.nan
                                  for k in range(len(truth))]))
    ratio = np.nanmax(rmse_node[free] / bound[free]) if published.any() else float("nan")
    print(f"  {name:<34} {int(gross.sum()):>6} {ratio:>14.2f} {100 * published.mean():>10.1f} %"
          f" {took:7.1f} s")


def long_section() -> None:
    print("\n10 000 frames each (solve_batch):")
    print(f"  {'network':<34} {'gross':>6} {'max RMSE/CRLB':>14} {'published':>12} {'time':>8}")
    collinear = np.array([[0.0, 0.0], [12.0, 0.0], [3.0, 0.35], [6.0, -0.3], [9.0, 0.4]])
    long_run("near-collinear 5 nodes", collinear, [(i, j) for i in range(5) for j in range(i + 1, 5)])
    six = layout("random", 6, size_m=6.0, seed=6)
    rng = np.random.default_rng(40)
    all6 = [(i, j) for i in range(6) for j in range(i + 1, 6)]
    keep = sorted(rng.choice(len(all6), size=9, replace=False).tolist())
    long_run("6 nodes, 40 % of edges missing", six, [all6[k] for k in keep])
    truth, edges = range_limited(32, 20.0, 8.0, 32)
    long_run(f"32 nodes, edges < 8 m ({len(edges)})", truth, edges)


def main() -> None:
    per_frame_section("default environment")
    with threadpool_limits(limits=1):
        per_frame_section("BLAS limited to 1 thread")
    integrity_share()
    batch_section()
    size_section()
    long_section()


if __name__ == "__main__":
    main()
