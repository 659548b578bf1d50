"""The setpoint streamer's checks, driven tick by tick (no clock, no network)."""

from __future__ import annotations

import numpy as np

from uwb2mav.flight_setpoints import Setpoint, SetpointStreamer, constant


class Recorder:
    def __init__(self, fence_m: float = 5.0) -> None:
        self.sent: list[tuple[int, Setpoint]] = []
        self.fence_m = fence_m
        self.problem: str | None = None
        self.where = {0: np.array([1.0, 1.0, 2.0]), 1: np.array([-1.0, 0.5, 2.0])}

    def send(self, node: int, sp: Setpoint) -> bool:
        self.sent.append((node, sp))
        return True

    def check(self, node: int, sp: Setpoint) -> str | None:
        r = float(np.hypot(*sp.pos[:2]))
        return f"vehicle {node}: {r:.1f} m out" if r > self.fence_m else None

    def streamer(self) -> SetpointStreamer:
        return SetpointStreamer(20.0, self.send, self.check, self.where.get, lambda: self.problem)


def moving_out(node: int) -> object:
    return lambda now: Setpoint(np.array([now, 0.0, 2.0]), np.array([1.0, 0.0, 0.0]), np.zeros(3))


def test_a_setpoint_outside_the_fence_is_never_sent_and_everyone_holds() -> None:
    rec = Recorder(fence_m=5.0)
    s = rec.streamer()
    s.set_all({0: moving_out(0), 1: constant(np.array([-1.0, 0.5, 2.0]))})
    for t in (1.0, 2.0, 4.9):
        s.tick(t)
    assert s.fault is None and len(rec.sent) == 6
    s.tick(5.5)  # vehicle 0's plan now leaves the 5 m fence
    assert s.fault == "vehicle 0: 5.5 m out" and s.holding_since is not None
    last = {node: sp for node, sp in rec.sent[-2:]}
    assert np.allclose(last[0].pos, rec.where[0]) and not last[0].vel.any()  # held where it is
    assert np.allclose(last[1].pos, rec.where[1])
    assert all(np.hypot(*sp.pos[:2]) <= 5.0 for _, sp in rec.sent)


def test_a_watched_problem_holds_every_vehicle_on_the_same_tick() -> None:
    rec = Recorder(fence_m=50.0)
    s = rec.streamer()
    s.set_all({0: moving_out(0), 1: moving_out(1)})
    s.tick(1.0)
    rec.problem = "vehicle 1: rebooted"
    s.tick(1.05)
    assert s.hold_reason == "vehicle 1: rebooted" and s.fault is None
    held = rec.sent[-2:]
    assert [node for node, _ in held] == [0, 1]
    assert all(np.allclose(sp.pos, rec.where[node]) and not sp.vel.any() for node, sp in held)
    s.tick(3.0)  # still holding, not following the plan
    assert all(np.allclose(sp.pos, rec.where[node]) for node, sp in rec.sent[-2:])
    s.set(1, None)
    s.tick(3.05)
    assert [node for node, _ in rec.sent[-1:]] == [0] and s.streaming(0) and not s.streaming(1)
