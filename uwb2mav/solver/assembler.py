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
        self._counted: tuple[Frame, dict[Pair, int]] | None = None
        """The last frame given to ``node_ranges`` and its device pairs per node pair."""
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
        latest, pairs, edge = self._latest, self._pairs, self.edge
        for r in ranges:
            t = r[0]
            if self._next_t is not None and t > self._next_t:
                frames += self.advance(t)
            key = (r[1], r[2])
            e = pairs[key] if key in pairs else edge(key)
            if e is None:
                self.unknown_pairs += 1
                continue
            previous = latest.get(key)
            if previous is not None and t < previous[0]:
                self.late_ranges += 1
                continue
            latest[key] = (t, r[3])
            if self._next_t is None:
                self._next_t = t + self.period_s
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
        while self._next_t <= t:
            ft = self._next_t
            ranges, ages = {}, {}
            for key, (rt, d) in self._latest.items():
                age = ft - rt
                if 0 <= age < self.staleness_s:
                    ranges[key] = d
                    ages[key] = age
            frames.append(Frame(ft, self._index, ranges, ages))
            self._index += 1
            self._next_t = ft + self.period_s
        return frames

    def node_counts(self, frame: Frame) -> dict[Pair, int]:
        """Per node pair of ``frame``, how many device pairs ranged it (1 or 2 for compound
        nodes: a PANS tag ranges at most four anchors, so a pair the network could range from
        both ends may have been ranged from one). The frame's averaged distance has standard
        deviation sigma / sqrt(count) for one range's sigma. The counts of the frame last given
        to ``node_ranges`` are the ones it made on its way (the same dict: read it, do not change it)."""
        if self._counted is not None and self._counted[0] is frame:
            return self._counted[1]
        counts: dict[Pair, int] = {}
        pairs = self._pairs
        for key in frame.ranges:
            edge = pairs[key] if key in pairs else self.edge(key)
            if edge is not None:
                counts[edge] = counts.get(edge, 0) + 1
        return counts

    def node_ages(self, frame: Frame) -> dict[Pair, float]:
        """Per node pair of ``frame``, the mean age (seconds at the frame's time) of the device
        pairs that ranged it (``Frame.ages``, in its order)."""
        sums: dict[Pair, float] = {}
        counts: dict[Pair, int] = {}
        pairs = self._pairs
        for key, age in frame.ages.items():
            edge = pairs[key] if key in pairs else self.edge(key)
            if edge is None:
                continue
            if edge in sums:
                sums[edge] += age
                counts[edge] += 1
            else:
                sums[edge] = 0.0 + age
                counts[edge] = 1
        return {edge: total / counts[edge] for edge, total in sums.items()}

    def node_ranges(self, frame: Frame, correct: Callable[[int, int, float], float] | None = None) -> dict[Pair, float]:
        """Node-pair distances of a frame, each device pair corrected by ``correct``
        (tag, anchor, metres) -> metres; several device pairs on one node pair are averaged
        (summed in the frame's order, then divided by their count)."""
        sums: dict[Pair, float] = {}
        counts: dict[Pair, int] = {}
        pairs = self._pairs
        for key, d in frame.ranges.items():
            edge = pairs[key] if key in pairs else self.edge(key)
            if edge is None:
                continue
            value = correct(key[0], key[1], d) if correct is not None else d
            if edge in sums:
                sums[edge] += value
                counts[edge] += 1
            else:
                sums[edge] = 0.0 + value
                counts[edge] = 1
        self._counted = (frame, counts)
        return {edge: total / counts[edge] for edge, total in sums.items()}
