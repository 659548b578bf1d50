"""The setpoint stream: one SET_POSITION_TARGET_LOCAL_NED per vehicle per tick, on a deadline clock.

Ticks are due at t0 + k / stream_hz (not "sleep a period after the work"), so the rate holds
at ``stream_hz`` however long a tick's work takes; a tick more than one period late is
dropped and counted rather than sent in a burst. Each vehicle streams from its own source
(a function of time giving position, velocity, acceleration and yaw in the relative frame)
or not at all. Before a setpoint goes out it is checked against the geofence (radius and
ceiling) and the vehicle's LOCAL_POSITION_NED-to-pose offset against its bound; a failed
check holds every vehicle and is reported as ``fault``. ``watch`` runs every tick too: a
problem it names holds every vehicle on that same tick.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Setpoint:
    """Relative frame: metres, m/s, m/s^2, z up; yaw radians counter-clockwise from +x or None."""

    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    yaw: float | None = None


Source = Callable[[float], Setpoint]


def constant(pos: np.ndarray, yaw: float | None = None) -> Source:
    sp = Setpoint(np.asarray(pos, dtype=float).copy(), np.zeros(3), np.zeros(3), yaw)
    return lambda _now: sp


class SetpointStreamer:
    """Streams to each vehicle from its source at ``hz``; ``send(node, setpoint)`` does the sending.

    ``check(node, setpoint)`` returns a reason to refuse the setpoint (geofence, offset) or
    None; ``measured(node)`` is the vehicle's position now (relative frame, or None);
    ``watch()`` names a problem with the flying vehicles (or None).
    """

    def __init__(self, hz: float, send: Callable[[int, Setpoint], bool],
                 check: Callable[[int, Setpoint], str | None], measured: Callable[[int], np.ndarray | None],
                 watch: Callable[[], str | None]) -> None:
        self.period = 1.0 / hz
        self._send, self._check, self._measured, self._watch = send, check, measured, watch
        self._sources: dict[int, Source] = {}
        self._since: dict[int, float] = {}
        self._lock = threading.Lock()
        self.holding_since: float | None = None
        self.hold_reason = ""
        self.fault: str | None = None
        self.late_ticks = 0
        self.ticks = 0
        self.sent: dict[int, deque[float]] = {}
        self.sent_total: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="setpoints", daemon=True)

    # --- sources ------------------------------------------------------------------------
    def set(self, node: int, source: Source | None) -> None:
        with self._lock:
            if source is None:
                self._sources.pop(node, None)
                self._since.pop(node, None)
            else:
                self._since.setdefault(node, time.monotonic())
                self._sources[node] = source

    def set_all(self, sources: dict[int, Source]) -> None:
        with self._lock:
            for node, source in sources.items():
                self._since.setdefault(node, time.monotonic())
                self._sources[node] = source
            self.holding_since = None
            self.hold_reason = ""

    def streaming(self, node: int) -> bool:
        return node in self._sources

    def streaming_for(self, node: int) -> float:
        """Seconds ``node`` has been streamed to without a break (0 when not)."""
        since = self._since.get(node)
        return 0.0 if since is None else time.monotonic() - since

    def hold(self, reason: str) -> None:
        """Every streamed vehicle holds where it is now, with zero velocity."""
        with self._lock:
            for node in list(self._sources):
                pos = self._measured(node)
                if pos is None or not np.isfinite(pos).all():
                    last = self._sources[node](time.monotonic())
                    pos = last.pos
                yaw = self._sources[node](time.monotonic()).yaw
                self._sources[node] = constant(pos, yaw)
            if self.holding_since is None:
                self.holding_since = time.monotonic()
            self.hold_reason = reason
        log.warning("flight: holding every vehicle: %s", reason)

    def rate_hz(self, node: int, window_s: float = 2.0) -> float:
        """Setpoints sent to ``node`` per second over the last ``window_s``."""
        times = [t for t in self.sent.get(node, ()) if t >= time.monotonic() - window_s]
        if len(times) < 2:
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])

    # --- the clock ---------------------------------------------------------------------
    def start(self) -> SetpointStreamer:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        due = time.monotonic()
        while not self._stop.is_set():
            due += self.period
            delay = due - time.monotonic()
            if delay > 0:
                if self._stop.wait(delay):
                    break
            elif delay < -self.period:  # a stall: re-anchor the clock, drop the missed ticks, send this one
                self.late_ticks += 1
                due = time.monotonic()
            try:
                self.tick(time.monotonic())
            except Exception:  # the stream must outlive any one bad tick
                log.exception("flight: setpoint tick failed")

    def tick(self, now: float) -> None:
        self.ticks += 1
        problem = self._watch()
        if problem is not None and self.holding_since is None:
            self.hold(problem)
        with self._lock:
            sources = list(self._sources.items())
        out: list[tuple[int, Setpoint]] = []
        for node, source in sources:
            sp = source(now)
            why = self._check(node, sp)
            if why is not None:
                if self.fault is None:
                    self.fault = why
                    log.error("flight: %s", why)
                if self.holding_since is None:
                    self.hold(why)
                sp = self._sources.get(node, source)(now)  # the hold goes out even outside the fence
            out.append((node, sp))
        for node, sp in out:
            if self._send(node, sp):
                self.sent.setdefault(node, deque(maxlen=400)).append(now)
                self.sent_total[node] = self.sent_total.get(node, 0) + 1
