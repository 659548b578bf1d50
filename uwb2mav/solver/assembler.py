"""Frames from asynchronous ranges: the latest range per tag-anchor pair, one frame per period.

Tags report at their own times; a frame at time t holds, for every tag-anchor pair, the
latest range received in (t - staleness, t]. Frames come every ``period_s`` on the range
clock, driven by the ranges themselves (replay) or by ``advance`` (live loops).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from uwb2mav.network import Network, Pair
from uwb2mav.ranges import Range

DevicePair = tuple[int, int]
"""(tag UWB address, anchor UWB address)."""


@dataclass(frozen=True)
class Frame:
    """Ranges valid at time ``t`` (seconds, range clock)."""

    t: float
    index: int
    ranges: dict[DevicePair, float]
    """Latest uncalibrated distance per tag-anchor pair, metres."""
    ages: dict[DevicePair, float]
    """Age of each of those ranges at ``t``, seconds."""


class FrameAssembler:
    """Turns a time-ordered range stream into frames."""

    def __init__(self, network: Network, period_s: float = 0.1, staleness_s: float = 0.15) -> None:
        if period_s <= 0 or staleness_s <= 0:
            raise ValueError("period_s and staleness_s must be positive")
        self.network = network
        self.period_s = period_s
        self.staleness_s = staleness_s
        self._latest: dict[DevicePair, tuple[float, float]] = {}
        self._next_t: float | None = None
        self._index = 0
        self._pairs: dict[DevicePair, Pair | None] = {}
        self._counted: tuple[Frame, _Plan] | None = None
        """The last frame given to ``node_ranges`` and its plan."""
        self._plans: dict[tuple[DevicePair, ...], _Plan] = {}
        self._last_plan: _Plan | None = None
        self.unknown_pairs = 0
        self.late_ranges = 0

    def edge(self, pair: DevicePair) -> Pair | None:
        """Node pair of a tag-anchor pair (None: unknown device or co-located)."""
        if pair not in self._pairs:
            self._pairs[pair] = self.network.edge(*pair)
        return self._pairs[pair]

    @property
    def next_t(self) -> float | None:
        """When the next frame closes (range clock, seconds; None before the first range):
        ``advance`` to an earlier time closes none."""
        return self._next_t

    def push(self, r: Range) -> list[Frame]:
        """Add one range; return the frames that closed before it."""
        frames = self.advance(r.t) if self._next_t is not None and r.t > self._next_t else []
        key = (r.tag, r.anchor)
        if self.edge(key) is None:
            self.unknown_pairs += 1
            return frames
        previous = self._latest.get(key)
        if previous is not None and r.t < previous[0]:
            self.late_ranges += 1
            return frames
        self._latest[key] = (r.t, r.distance_m)
        if self._next_t is None:
            self._next_t = r.t + self.period_s
        return frames

    def push_all(self, ranges: list[Range]) -> list[Frame]:
        """``push`` of each of ``ranges`` in turn (one notification's, say); every frame closed on
        the way, in order. The same as pushing them one by one, in one call."""
        if not ranges:
            return []
        frames: list[Frame] = []
        latest, pairs = self._latest, self._pairs
        next_t = self._next_t
        for r in ranges:
            t = r[0]
            if next_t is not None and t > next_t:
                frames += self.advance(t)
                next_t = self._next_t
            key = (r[1], r[2])
            e = pairs[key] if key in pairs else self.edge(key)
            if e is None:
                self.unknown_pairs += 1
                continue
            previous = latest.get(key)
            if previous is not None and t < previous[0]:
                self.late_ranges += 1
                continue
            latest[key] = (t, r[3])
            if next_t is None:
                next_t = self._next_t = t + self.period_s
        return frames

    def advance(self, t: float) -> list[Frame]:
        """Close every frame due at or before ``t`` (frames strictly before the last range)."""
        frames: list[Frame] = []
        if self._next_t is None:
            return frames
        if t - self._next_t > 100 * self.period_s:
            # a long silence: skip ahead rather than emit thousands of empty frames
            skipped = math.floor((t - self._next_t) / self.period_s) - 1
            self._next_t += skipped * self.period_s
            self._index += skipped
        stale, latest = self.staleness_s, self._latest
        while self._next_t <= t:
            ft = self._next_t
            ranges, ages = {}, {}
            for key, (rt, d) in latest.items():
                age = ft - rt
                if 0 <= age < stale:
                    ranges[key] = d
                    ages[key] = age
            frames.append(Frame(ft, self._index, ranges, ages))
            self._index += 1
            self._next_t = ft + self.period_s
        return frames

    def _plan(self, keys: tuple[DevicePair, ...]) -> _Plan:
        """The fold of a frame whose device pairs are ``keys`` (in that order), made once per key set."""
        plan = self._last_plan
        if plan is not None and plan.keys == keys:  # the same key objects frame after frame: identity compares
            return plan
        plan = self._plans.get(keys)
        if plan is None:
            if len(self._plans) >= _PLANS_KEPT:
                self._plans.clear()
            plan = self._plans[keys] = _Plan(keys, self.edge)
        self._last_plan = plan
        return plan

    def _counts_of(self, frame: Frame) -> dict[Pair, int]:
        """``node_counts`` without the copy (the plan's own dict: read it, do not change it)."""
        memo = self._counted
        if memo is not None and memo[0] is frame:
            return memo[1].counts
        return self._plan(tuple(frame.ranges)).counts

    def node_counts(self, frame: Frame) -> dict[Pair, int]:
        """Per node pair of ``frame``, how many device pairs ranged it (1 or 2 for compound
        nodes: a PANS tag ranges at most four anchors, so a pair the network could range from
        both ends may have been ranged from one). The frame's averaged distance has standard
        deviation sigma / sqrt(count) for one range's sigma."""
        return dict(self._counts_of(frame))

    def node_ages(self, frame: Frame) -> dict[Pair, float]:
        """Per node pair of ``frame``, the mean age (seconds at the frame's time) of the device
        pairs that ranged it (``Frame.ages``, summed in its order)."""
        memo = self._counted
        plan = memo[1] if memo is not None and memo[0] is frame else self._plan(tuple(frame.ranges))
        if tuple(frame.ages) != plan.keys:  # not the frame ``advance`` makes (ages of other pairs)
            plan = self._plan(tuple(frame.ages))
        return plan.fold(list(frame.ages.values()))

    def node_ranges(self, frame: Frame, correct: Callable[[int, int, float], float] | None = None) -> dict[Pair, float]:
        """Node-pair distances of a frame, each device pair corrected by ``correct``
        (tag, anchor, metres) -> metres; several device pairs on one node pair are averaged
        (summed in the frame's order, then divided by their count)."""
        ranges = frame.ranges
        plan = self._plan(tuple(ranges))
        self._counted = (frame, plan)
        if correct is None:
            return plan.fold(list(ranges.values()))
        return plan.fold([correct(tag, anchor, d) for (tag, anchor), d in ranges.items()])


_PLANS_KEPT = 512
"""Key sets whose plans a FrameAssembler keeps (then it starts over)."""


class _Plan:
    """How the device pairs of a frame, in their order, fold into node pairs: per node pair in
    the order of its first device pair, the positions of its device pairs."""

    __slots__ = ("keys", "edges", "counts")

    def __init__(self, keys: tuple[DevicePair, ...], edge: Callable[[DevicePair], Pair | None]) -> None:
        self.keys = keys
        where: dict[Pair, list[int]] = {}
        for k, key in enumerate(keys):
            e = edge(key)
            if e is not None:
                where.setdefault(e, []).append(k)
        self.edges = [(e, idx[0], idx[1] if len(idx) > 1 else -1, tuple(idx[2:])) for e, idx in where.items()]
        """(node pair, first position, second position or -1, the further positions)."""
        self.counts = {e: len(idx) for e, idx in where.items()}

    def fold(self, values: list[float]) -> dict[Pair, float]:
        """Per node pair, the mean of its device pairs' ``values`` (aligned with ``keys``), summed
        from 0.0 in the keys' order: the same floats as summing them one by one."""
        out: dict[Pair, float] = {}
        for e, a, b, rest in self.edges:
            if b < 0:
                out[e] = (0.0 + values[a]) / 1
            elif not rest:
                out[e] = (0.0 + values[a] + values[b]) / 2
            else:
                total = 0.0 + values[a] + values[b]
                for k in rest:
                    total += values[k]
                out[e] = total / (2 + len(rest))
        return out
