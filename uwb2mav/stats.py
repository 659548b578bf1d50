"""Per-tag stream health: counts, rates, gaps, decode errors."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

DEFAULT_GAP_S = 0.25
"""An inter-arrival above this counts as a gap (2.5 periods at 10 Hz)."""


@dataclass
class TagStats:
    """Health of one tag's notification stream; times in seconds."""

    tag: str
    gap_threshold_s: float = DEFAULT_GAP_S
    count: int = 0
    decode_errors: int = 0
    truncated: int = 0
    empty: int = 0
    """Empty Location Data values (the tag has no data yet)."""
    position_only: int = 0
    """Values without distances: the tag is in Location Data Mode 0 (position)."""
    reconnects: int = 0
    resubscribes: int = 0
    first_t: float | None = None
    last_t: float | None = None
    gaps: list[tuple[float, float]] = field(default_factory=list)
    """(start time, duration) of every gap."""
    events: list[tuple[float, str]] = field(default_factory=list)
    """(monotonic time, what) of the acquisition's actions: streaming, resubscribe, reconnect."""

    MAX_EVENTS = 1000

    def event(self, what: str, t: float | None = None) -> None:
        """Note an acquisition action at monotonic time ``t`` (default now); the last MAX_EVENTS are kept."""
        self.events.append((time.monotonic() if t is None else t, what))
        if len(self.events) > self.MAX_EVENTS:
            del self.events[: len(self.events) - self.MAX_EVENTS]

    def arrival(self, t: float) -> float | None:
        """Count a notification received at ``t``; return the gap duration if it closes one."""
        gap = None
        if self.last_t is not None and t - self.last_t > self.gap_threshold_s:
            gap = t - self.last_t
            self.gaps.append((self.last_t, gap))
        if self.first_t is None:
            self.first_t = t
        self.last_t = t
        self.count += 1
        return gap

    @property
    def span_s(self) -> float:
        if self.first_t is None or self.last_t is None:
            return 0.0
        return self.last_t - self.first_t

    @property
    def rate_hz(self) -> float:
        """Mean notification rate over the stream, gaps included."""
        return (self.count - 1) / self.span_s if self.count > 1 and self.span_s > 0 else 0.0

    @property
    def longest_gap_s(self) -> float:
        return max((g for _, g in self.gaps), default=0.0)
