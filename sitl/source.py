"""``sim://`` range source: a SimulatedNetwork behind the project's RangeSource contract.

Spec:
``sim://LAYOUT?size=3&seed=1&sigma=0.03&speed=1&duration=20&bias_seed=3&mtu=247``
(LAYOUT: square, rectangle, quadrilateral, circle, random). speed=max runs without
sleeping. ``bias_seed`` adds the per-node offsets and per-pair slopes of
``ErrorModel.biased(network, bias_seed)`` (examples/paper-calibration.toml corrects seed 3).
Registered under the ``uwb2mav.sources`` entry-point group.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from urllib.parse import parse_qs, urlsplit

import numpy as np

from uwb2mav.errors import ConfigError
from uwb2mav.io.sources import DecodedSource, NotificationSource
from uwb2mav.network import Network
from uwb2mav.ranges import Notification

from .dwm_network import ErrorModel, PositionsFn, SimulatedNetwork, static_positions
from .layouts import layout


class SimulatedNotifications(NotificationSource):
    """Notifications of a SimulatedNetwork, in real time (scaled by ``speed``) or at once.

    Times are ``start_mono + simulation time``; ``duration_s`` None runs forever.
    """

    def __init__(self, sim: SimulatedNetwork, speed: float | None = 1.0, duration_s: float | None = None,
                 step_s: float = 0.01) -> None:
        self.sim = sim
        self.speed = speed
        self.duration_s = duration_s
        self.step_s = step_s
        self._pending: deque[tuple[float, str, bytes]] = deque()
        self._sim_t = 0.0
        self._start = time.monotonic()
        self._wall0 = time.time()

    def start(self) -> None:
        self._start = time.monotonic()
        self._wall0 = time.time()

    @property
    def sim_time(self) -> float:
        return self._sim_t

    def recv(self, timeout_s: float | None) -> Notification | None | bool:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self._pending:
            if self.duration_s is not None and self._sim_t >= self.duration_s:
                return None
            if self.speed is None:
                self._sim_t += self.step_s
            else:
                target = (time.monotonic() - self._start) * self.speed
                if target < self._sim_t + self.step_s:
                    wait = (self._sim_t + self.step_s - target) / self.speed
                    if deadline is not None and time.monotonic() + wait > deadline:
                        time.sleep(max(0.0, deadline - time.monotonic()))
                        return False
                    time.sleep(wait)
                self._sim_t += self.step_s
            self._pending.extend(self.sim.step(self._sim_t))
        t, addr, value = self._pending.popleft()
        return Notification(self._start + t, self._wall0 + t, addr, value)


def _num(query: dict[str, str], key: str, default: float) -> float:
    try:
        return float(query.get(key, default))
    except ValueError:
        raise ConfigError("<sim source>", key, f"a number, got {query[key]!r}") from None


def open_sim_source(spec: str, network: Network, tap: Callable[[Notification], None] | None = None,
                    policy: object = None, positions: PositionsFn | None = None) -> DecodedSource:
    """``policy`` (the live watchdog's) is accepted for the plug-in signature and unused."""
    parts = urlsplit(spec)
    query = {k: v[-1] for k, v in parse_qs(parts.query).items()}
    seed = int(_num(query, "seed", 0))
    if positions is None:
        xy = layout(parts.netloc or "square", network.n_nodes, _num(query, "size", 3.0), seed)
        positions = static_positions(xy)
    sigma = _num(query, "sigma", 0.03)
    if "bias_seed" in query:
        errors = ErrorModel.biased(network, int(_num(query, "bias_seed", 0)), sigma_m=sigma)
    else:
        errors = ErrorModel(sigma_m=sigma)
    sim = SimulatedNetwork(network, positions, errors, seed=seed, mtu=int(_num(query, "mtu", 247)))
    speed_text = query.get("speed", "1")
    speed = None if speed_text == "max" else _num(query, "speed", 1.0)
    duration = query.get("duration")
    notes = SimulatedNotifications(sim, speed, float(duration) if duration else None)
    return DecodedSource(notes, network, tap)


def true_positions(spec: str, network: Network) -> np.ndarray:
    """The static true positions a ``sim://`` spec places the nodes at."""
    parts = urlsplit(spec)
    query = {k: v[-1] for k, v in parse_qs(parts.query).items()}
    return layout(parts.netloc or "square", network.n_nodes, _num(query, "size", 3.0), int(_num(query, "seed", 0)))
