"""Formation geometry, assignment and planning, standalone."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from formations import shapes
from formations.assignment import assign, min_separation_shared_progress
from formations.errors import FormationError
from formations.trajectory import Limits, check_plan, plan, sampled_min_separation


def test_shapes() -> None:
    sq = shapes.square(4, 3.0, centre=(1.5, 1.5), altitude_m=2.0)
    assert sq.tolist() == [[0, 0, 2], [3, 0, 2], [0, 3, 2], [3, 3, 2]]
    rect = shapes.rectangle(8, 4.0, 2.0, min_separation_m=1.0)
    assert len(rect) == 8 and shapes.check_separation(rect, 1.0) == pytest.approx(math.hypot(1.0, 0.5))
    assert np.allclose(np.linalg.norm(shapes.polygon(6, 2.0)[:, :2], axis=1), 2.0)
    assert len(shapes.grid(7, 1.5)) == 7
    line = shapes.line(3, 2.0, heading_rad=math.pi / 2)
    assert np.allclose(line[:, 0], 0.0) and np.allclose(line[:, 1], [-2, 0, 2])
    with pytest.raises(FormationError, match="at least 4 vehicles"):
        shapes.square(3, 3.0)
    with pytest.raises(FormationError, match="below the minimum separation"):
        shapes.polygon(20, 1.0, min_separation_m=1.0)
    with pytest.raises(FormationError, match="finite"):
        shapes.line(3, float("nan"))


def test_slots_from_file(tmp_path) -> None:
    path = tmp_path / "slots.toml"
    path.write_text("slots = [[0, 0, 2], [2, 0, 2], [1, 1.5]]\n")
    assert shapes.slots_from_file(path, 3).tolist() == [[0, 0, 2], [2, 0, 2], [1, 1.5, 0]]
    with pytest.raises(FormationError, match="cannot hold 4"):
        shapes.slots_from_file(path, 4)


def test_anchored_keeps_shape_and_fixes_frame() -> None:
    slots = shapes.square(4, 2.0, centre=(5, 5), heading_rad=0.4, altitude_m=1.0)
    moved = shapes.anchored(slots, 0, 1)
    assert np.allclose(moved[0, :2], 0) and abs(moved[1, 1]) < 1e-12 and moved[1, 0] > 0
    d = lambda s: np.linalg.norm(s[:, None] - s[None], axis=-1)  # noqa: E731
    assert np.allclose(d(moved), d(slots))


def test_assignment_minimises_and_reports_separation() -> None:
    start = np.array([[0, 0, 2], [10, 0, 2], [0, 10, 2], [10, 10, 2]], float)
    slots = start[[3, 2, 1, 0]] + 0.5
    a = assign(start, slots, 1.0)
    assert np.allclose(a.goals, start + 0.5)
    # swapping two vehicles head-on would collide: the floor refuses such a forced plan
    with pytest.raises(FormationError, match="would pass 0.00 m apart"):
        assign(start[:2], start[:2], 1.0, fixed={0: 1, 1: 0})


def test_exact_separation_matches_sampling() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 10, (6, 3)), rng.uniform(0, 10, (6, 3))
    exact, _, _ = min_separation_shared_progress(a, b)
    s = np.linspace(0, 1, 20001)[:, None, None]
    path = a[None, :, :2] + s * (b - a)[None, :, :2]
    sampled = (np.linalg.norm(path[:, :, None] - path[:, None], axis=-1) + np.eye(6) * 1e9).min()
    assert exact == pytest.approx(sampled, abs=1e-3) and exact <= sampled + 1e-12


def test_phase_plan_straight_lines_arrive_together_within_limits() -> None:
    start = shapes.square(4, 3.0, centre=(1.5, 1.5), altitude_m=2.0)
    goal = shapes.rectangle(4, 6.0, 3.0, centre=(3.0, 1.5), altitude_m=3.0)
    limits = Limits(max_speed_ms=1.0, max_accel_ms2=0.8)
    p = plan(start, goal, limits)
    assert p.synchronisation == "phase"
    check_plan(p, limits, 0.8)
    ts = np.linspace(0, p.duration_s, 200)
    for t in ts:
        pos, vel, _ = p.at(float(t))
        assert np.linalg.norm(vel[:, :2], axis=1).max() <= 1.0 + 1e-6
        # on the straight line from start to goal, the same fraction of the way for everyone
        frac = (pos - start)[[1, 3], 0] / (goal - start)[[1, 3], 0]
        assert np.allclose(frac, frac[0], atol=1e-6)
    assert np.allclose(p.at(p.duration_s)[0], goal)
    assert p.min_separation_m == pytest.approx(sampled_min_separation(p), abs=1e-3)


def test_moving_start_falls_back_to_time_sync() -> None:
    start = shapes.line(3, 2.0, altitude_m=2.0)
    goal = shapes.line(3, 2.0, centre=(0, 4), altitude_m=2.0)
    p = plan(start, goal, Limits(), start_velocity=np.array([[0.5, 0, 0], [0, 0, 0], [0, 0.3, 0]]))
    assert p.synchronisation == "time"
    assert np.allclose(p.at(p.duration_s)[0], goal, atol=1e-6)


def test_ruckig_guards() -> None:
    start = shapes.line(2, 2.0)
    with pytest.raises(FormationError, match=r"start and goal must both be \(N, 3\)"):
        plan(start, start[:1], Limits())
    with pytest.raises(FormationError, match="limit max_speed_ms"):
        plan(start, start, Limits(max_speed_ms=0.0))
    residual = np.full((2, 3), 1e-12)
    assert plan(start, start + 1.0, Limits(), start_velocity=residual).synchronisation == "phase"


def test_refused_before_anything_is_sent() -> None:
    start = np.array([[0, 0, 2], [4, 0, 2]], float)
    goal = start[[1, 0]] + np.array([0, 0.3, 0])
    p = plan(start, goal, Limits())
    with pytest.raises(FormationError, match="below the floor"):
        check_plan(p, Limits(), 1.0)
    fast = Limits(max_speed_ms=5.0)
    p = plan(start, start + [[10, 0, 0], [10, 0, 0]], fast)
    with pytest.raises(FormationError, match="above 1.0 m/s"):
        check_plan(p, Limits(max_speed_ms=1.0), 0.5)


def test_sixteen_vehicles() -> None:
    start = shapes.grid(16, 2.0, altitude_m=2.0)
    goal = shapes.polygon(16, 8.0, centre=(1.0, 0.5), altitude_m=2.0, min_separation_m=2.0)
    a = assign(start, goal, 0.8)
    p = plan(start, a.goals, Limits())
    assert p.synchronisation == "phase"
    check_plan(p, Limits(), 0.8)
    assert p.min_separation_m == pytest.approx(a.min_separation_m) and p.min_separation_m >= 0.8
    assert p.min_separation_m == pytest.approx(sampled_min_separation(p, 0.01), abs=0.01)
    t0 = time.thread_time()  # this thread's CPU time: what a loaded machine's other work does not stretch
    assign(start, goal, 0.8)
    assert time.thread_time() - t0 < 1.0  # sanity, not a benchmark: a search that blows up still fails


def test_moving_formation_rigid_and_within_limits() -> None:
    from formations.moving import MovingFormation

    slots = shapes.square(4, 3.0)
    limits = Limits(max_speed_ms=1.5, max_accel_ms2=1.0, max_jerk_ms3=2.0)
    mf = MovingFormation(slots, [[0, 0], [10, 0], [10, 10]], speed_ms=0.8, limits=limits)
    assert mf.max_yaw_rate == pytest.approx((1.5 - 0.8) / (1.5 * math.sqrt(2)))
    dt = 0.02
    prev = mf.at(0.0)
    ref = np.linalg.norm(prev[:, None, :2] - prev[None, :, :2], axis=-1)
    worst = 0.0
    for t in np.arange(dt, mf.duration_s, dt):
        now = mf.at(float(t))
        d = np.linalg.norm(now[:, None, :2] - now[None, :, :2], axis=-1)
        assert np.allclose(d, ref, atol=1e-9)  # rigid
        worst = max(worst, float(np.linalg.norm(now[:, :2] - prev[:, :2], axis=1).max() / dt))
        prev = now
    assert worst <= 1.5 * 1.02  # the turn at the corner never pushes a vehicle past the limit
    assert np.allclose(mf.at(mf.duration_s)[:, :2].mean(axis=0), [10, 10], atol=1e-6)
    with pytest.raises(FormationError, match="no margin to turn"):
        MovingFormation(slots, [[0, 0], [5, 0]], speed_ms=1.5, limits=limits)
