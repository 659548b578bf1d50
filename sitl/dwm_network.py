"""A simulated DWM1001 network: true positions in, Location Data notification bytes out.

Error model of one tag-anchor range between nodes i and j at true distance d (metres)::

    d_m = slope_ij * d + b_i + b_j + N(0, sigma^2) [+ NLOS burst] [+ gross outlier]

where d is the 3-D slant distance between the two antennas whenever the positions carry a
height (``PositionsFn`` returning (N, 3), z up: static heights with ``static_positions(xy,
heights)``, vehicles climbing with ``climbing``, or a closed-loop world's vehicles), since
two-way ranging measures the time of flight along the line of sight (DW1000 User Manual,
two-way ranging); quantised to the DW1000's 4.69 mm step, encoded with the project's encoder, and cut to
ATT MTU - 3 bytes, as a real notification is. Every tag draws from its own generator
seeded from (seed, tag UWB address), so a tag's stream is the same whether it is produced
alone (behind an emulated gatttool) or with the others.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from uwb2mav.ble.dwm1001 import (
    DEFAULT_ATT_MTU,
    RANGE_STEP_M,
    Distance,
    LocationData,
    LocationDataMode,
    Position,
    encode_location_data,
)
from uwb2mav.network import Device, Network, Pair, pair

PositionsFn = Callable[[float], np.ndarray]
"""Maps simulation time (s) to the true (N, 2) or (N, 3) node positions in metres."""


@dataclass(frozen=True)
class ErrorModel:
    """Ranging errors; metres unless stated."""

    sigma_m: float = 0.03
    quantise: bool = True
    node_offsets_m: dict[int, float] = field(default_factory=dict)
    """Per-node additive bias b_i (antenna delay); a range i-j gets b_i + b_j."""
    pair_slopes: dict[Pair, float] = field(default_factory=dict)
    """Per-pair scale factor m (1 when absent)."""
    nlos_probability: float = 0.0
    """Chance per range of starting an NLOS burst."""
    nlos_bias_m: float = 0.3
    nlos_burst_s: float = 0.5
    outlier_probability: float = 0.0
    """Chance per range of a gross outlier, uniform in [-2, +5] m, clipped at zero."""
    dropout_probability: float = 0.0
    """Chance per entry that an anchor is missing from a notification."""
    gap_probability: float = 0.0
    """Chance per notification of starting a BLE gap."""
    gap_s: float = 0.5

    @staticmethod
    def biased(network: Network, seed: int, offset_range_m: tuple[float, float] = (0.05, 0.15),
               slope_range: tuple[float, float] = (0.998, 1.006), **kwargs: float) -> ErrorModel:
        """Random per-node offsets and per-pair slopes, as uncalibrated modules show."""
        rng = np.random.default_rng([seed, 0xB1A5])
        offsets = {n.id: float(rng.uniform(*offset_range_m)) for n in network.nodes}
        slopes = {e: float(rng.uniform(*slope_range)) for e in network.measurable_edges()}
        return ErrorModel(node_offsets_m=offsets, pair_slopes=slopes, **kwargs)


@dataclass
class SimulatedTag:
    """One DWM1001 tag: ranges to up to four anchors on other nodes, at ``rate_hz``."""

    network: Network
    device: Device
    positions: PositionsFn
    errors: ErrorModel
    seed: int
    rate_hz: float = 10.0
    jitter_s: float = 0.005
    mode: LocationDataMode = LocationDataMode.DISTANCES
    mtu: int = DEFAULT_ATT_MTU
    t0: float = 0.0

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng([self.seed, self.device.uwb_address])
        # PANS ranges a tag to at most four anchors: take the next four nodes round the ring
        others = [a for a in self.network.anchors if a.node != self.device.node]
        others.sort(key=lambda a: (a.node - self.device.node) % self.network.n_nodes)
        self.anchors = others[:4]
        self.next_t = self.t0 + float(self.rng.uniform(0, 1.0 / self.rate_hz))
        self._nlos_until: dict[int, float] = {}
        self._gap_until = -math.inf

    def _range(self, t: float, anchor: Device, truth: np.ndarray) -> Distance | None:
        e = self.errors
        rng = self.rng
        # Every draw happens on every call so the stream stays aligned whatever the options.
        u_drop, u_nlos, u_out = rng.random(), rng.random(), rng.random()
        noise, outlier = rng.normal(), rng.uniform(-2, 5)
        if u_drop < e.dropout_probability:
            return None
        i, j = self.device.node, anchor.node
        d = float(np.linalg.norm(truth[i] - truth[j]))
        measured = e.pair_slopes.get(pair(i, j), 1.0) * d
        measured += e.node_offsets_m.get(i, 0.0) + e.node_offsets_m.get(j, 0.0)
        measured += e.sigma_m * noise
        if u_nlos < e.nlos_probability:
            self._nlos_until[anchor.uwb_address] = t + e.nlos_burst_s
        if t < self._nlos_until.get(anchor.uwb_address, -math.inf):
            measured += e.nlos_bias_m
        if u_out < e.outlier_probability:
            measured += outlier
        measured = max(measured, 0.0)
        if e.quantise:
            measured = round(measured / RANGE_STEP_M) * RANGE_STEP_M
        quality = 100 if d < 30 else 50
        return Distance(anchor.uwb_address, measured, quality)

    def true_location(self, t: float) -> np.ndarray:
        return np.asarray(self.positions(t), dtype=float)

    def notification_at(self, t: float) -> bytes | None:
        """The notification value the tag sends at ``t`` (None during a BLE gap)."""
        truth = self.true_location(t)
        u_gap = self.rng.random()
        entries = [self._range(t, a, truth) for a in self.anchors]
        if t < self._gap_until:
            return None
        if u_gap < self.errors.gap_probability:
            self._gap_until = t + self.errors.gap_s
            return None
        distances = tuple(d for d in entries if d is not None)
        position = None
        if self.mode != LocationDataMode.DISTANCES:
            p = truth[self.device.node]
            z = float(p[2]) if p.shape[0] > 2 else 0.0
            position = Position(float(p[0]), float(p[1]), z, 100)
        if self.mode == LocationDataMode.POSITION:
            data = LocationData.of(position, None)
        else:
            data = LocationData.of(position, distances)
        return encode_location_data(data)[: self.mtu - 3]

    def step(self, now: float) -> list[tuple[float, bytes]]:
        """Every notification due up to ``now``, with its send time."""
        out = []
        while self.next_t <= now:
            t = self.next_t
            value = self.notification_at(t)
            if value is not None:
                out.append((t, value))
            period = 1.0 / self.rate_hz
            self.next_t = t + period + float(self.rng.uniform(-self.jitter_s, self.jitter_s))
        return out


def static_positions(xy: np.ndarray | list[list[float]],
                     heights: np.ndarray | list[float] | None = None) -> PositionsFn:
    """Nodes standing still at ``xy`` (N, 2) metres, at ``heights`` (N,) metres (z up) when given."""
    arr = np.asarray(xy, dtype=float)
    if heights is not None:
        arr = np.c_[arr[:, :2], np.asarray(heights, dtype=float)]
    return lambda _t: arr


def climbing(xy: np.ndarray | list[list[float]], heights: np.ndarray | list[float],
             climb_ms: dict[int, float], top_m: float = 5.0, start_s: float = 0.0) -> PositionsFn:
    """Nodes at ``xy`` (N, 2) and ``heights`` (N,), metres; each node in ``climb_ms`` climbs at that
    rate (m/s, up positive) from ``start_s`` until it reaches ``top_m`` metres, then holds there."""
    base = np.c_[np.asarray(xy, dtype=float)[:, :2], np.asarray(heights, dtype=float)]

    def at(t: float) -> np.ndarray:
        out = base.copy()
        for k, rate in climb_ms.items():
            out[k, 2] = min(base[k, 2] + rate * max(t - start_s, 0.0), top_m)
        return out

    return at


@dataclass
class SimulatedNetwork:
    """Every tag of ``network`` simulated against ``positions``."""

    network: Network
    positions: PositionsFn
    errors: ErrorModel = field(default_factory=ErrorModel)
    seed: int = 0
    rate_hz: float = 10.0
    mode: LocationDataMode = LocationDataMode.DISTANCES
    mtu: int = 247

    def __post_init__(self) -> None:
        self.tags = {
            t.ble_address: SimulatedTag(self.network, t, self.positions, self.errors, self.seed,
                                        self.rate_hz, mode=self.mode, mtu=self.mtu)
            for t in self.network.tags
        }

    def step(self, now: float) -> list[tuple[float, str, bytes]]:
        """Notifications of all tags due up to ``now``: (time, tag BLE address, value), time-sorted."""
        out = [(t, addr, v) for addr, tag in self.tags.items() for t, v in tag.step(now)]
        out.sort(key=lambda x: x[0])
        return out
