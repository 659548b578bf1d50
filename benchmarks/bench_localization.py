"""Localization speed.

1. Per-frame time, 4 nodes, six edges: joint (warm-started from the previous frame, as the
   bridge runs it) against seed (the paper's method, cold start every frame) in the same run;
   seed warm-started is shown too. Target: joint >= 5x faster, as accurate or better.
2. Batch throughput (solve_batch) against the per-frame seed loop. Target: >= 50x.
3. Per-frame joint time for 8, 16, 32, 64 fully connected nodes. Target: < 10 ms at 32.
"""

from __future__ import annotations

import time

import numpy as np

from benchmarks.timing import best_of
from sitl.layouts import layout
from uwb2mav.solver.batch import solve_batch
from uwb2mav.solver.localization import crlb, solve

SIGMA = 0.03


def frames_for(truth: np.ndarray, count: int, seed: int) -> tuple[list, list]:
    n = len(truth)
    edges = [(i, j) for i in range(n) for j in range(i + 1, n)]
    rng = np.random.default_rng(seed)
    true = np.array([np.linalg.norm(truth[i] - truth[j]) for i, j in edges])
    return [dict(zip(edges, true + rng.normal(0, SIGMA, len(edges)), strict=True)) for _ in range(count)], edges


def per_frame(frames: list, n: int, mode: str, warm: bool, start: np.ndarray) -> tuple[float, np.ndarray]:
    prev = start if warm else None
    out = []
    t0 = time.perf_counter()
    for f in frames:
        sol = solve(f, n, mode, initial=prev)
        if warm:
            prev = sol.positions
        out.append(sol.positions)
    return (time.perf_counter() - t0) / len(frames), np.array(out)


def rmse(est: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(((est - truth) ** 2).sum(-1).mean(0))[1:].mean())


def main() -> None:
    truth = layout("square", 4)
    frames, edges = frames_for(truth, 600, 0)
    results = {}
    for label, mode, warm in (("joint", "joint", True), ("seed (paper, cold)", "seed", False),
                              ("seed, warm start", "seed", True)):
        best = min(per_frame(frames, 4, mode, warm, truth)[0] for _ in range(3))
        results[label] = (best, rmse(per_frame(frames, 4, mode, warm, truth)[1], truth))
    bound = float(crlb(truth, edges, SIGMA)[1:].mean())
    print(f"per frame, 4 nodes, 6 edges (CRLB mean {bound * 100:.2f} cm):")
    for label, (t, err) in results.items():
        print(f"  {label:<20} {t * 1e6:8.0f} us   RMSE {err * 100:.2f} cm")
    joint_t = results["joint"][0]
    print(f"  seed/joint time      {results['seed (paper, cold)'][0] / joint_t:.1f}x  (target >= 5x); "
          f"warm seed/joint {results['seed, warm start'][0] / joint_t:.1f}x")

    many, _ = frames_for(truth, 3000, 1)
    batch_t = best_of(lambda: solve_batch(many, 4), repeat=3) / len(many)
    seed_t = results["seed (paper, cold)"][0]
    print(f"\nbatch, 4 nodes: {batch_t * 1e6:.1f} us/frame, {seed_t / batch_t:.0f}x the per-frame seed loop "
          "(target >= 50x)")

    print("\nper frame, joint, fully connected:")
    print(f"  {'nodes':>5} {'edges':>6} {'time ms':>8}")
    for n in (8, 16, 32, 64):
        truth_n = layout("random", n, size_m=2.0 * np.sqrt(n), seed=n)
        frames_n, edges_n = frames_for(truth_n, 40 if n < 64 else 15, n)
        t, _ = per_frame(frames_n, n, "joint", True, truth_n)
        print(f"  {n:>5} {len(edges_n):>6} {t * 1e3:8.2f}" + ("   (target < 10 ms)" if n == 32 else ""))


if __name__ == "__main__":
    main()
