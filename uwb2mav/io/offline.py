"""Recordings to frames to positions, without a live loop (calibration, replay analysis, reports).

Offline paths have no vehicle telemetry, so every node's height is the network file's
(``Node.height``); slant ranges are reduced to horizontal with ``uwb2mav.solver.heights``
before the solve, and nodes with surveyed positions are held there.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.io.recording import RecordingReader
from uwb2mav.network import Network, Pair
from uwb2mav.ranges import Range
from uwb2mav.solver.assembler import FrameAssembler
from uwb2mav.solver.batch import BatchSolution, solve_batch
from uwb2mav.solver.calibration import Calibration
from uwb2mav.solver.flags import NodeFlag
from uwb2mav.solver.heights import horizontal_ranges

"""True once the solver holds surveyed nodes itself (``fixed=``) and takes per-edge sigmas."""


def recording_ranges(path: str | Path, network: Network) -> tuple[list[Range], NotificationDecoder]:
    """Every range of a recording, decoded (bad notifications counted in the decoder)."""
    decoder = NotificationDecoder(network)
    ranges: list[Range] = []
    for note in RecordingReader(path, strict=False):
        ranges.extend(decoder.decode(note))
    return ranges, decoder


def assemble(ranges: Iterable[Range], network: Network, calibration: Calibration | None = None,
             period_s: float = 0.1, staleness_s: float = 0.15,
             counts: list[dict[Pair, int]] | None = None) -> tuple[np.ndarray, list[dict[Pair, float]]]:
    """Frame times (s) and the calibrated node-pair (slant) distances of every frame; with
    ``counts``, each frame's device pairs per node pair are appended to it
    (``FrameAssembler.node_counts``)."""
    assembler = FrameAssembler(network, period_s, staleness_s)
    correct = calibration.correct if calibration is not None else None
    times, frames = [], []
    for r in ranges:
        for frame in assembler.push(r):
            times.append(frame.t)
            frames.append(assembler.node_ranges(frame, correct))
            if counts is not None:
                counts.append(assembler.node_counts(frame))
    return np.asarray(times), frames


@dataclass(frozen=True)
class HorizontalFrames:
    """Frames reduced to the horizontal plane with the network file's heights."""

    frames: list[dict[Pair, float]]
    """Per frame {(i, j): horizontal metres}, inconsistent edges dropped."""
    sigmas: dict[Pair, float]
    """Per pair, the largest standard deviation of its horizontal distance over the frames, metres."""
    inconsistent: dict[Pair, int]
    """Per pair, how many frames dropped it (slant range shorter than the height difference)."""


def horizontal_frames(frames: Iterable[Mapping[Pair, float]], network: Network, sigma: float,
                      counts: Sequence[Mapping[Pair, int]] | None = None) -> HorizontalFrames:
    """Every frame's slant ranges to horizontal with the network's heights; ``sigma`` is one
    range's standard deviation (metres), divided by sqrt(count) for pairs ranged from both ends:
    with ``counts`` (per frame, ``assemble``) the device pairs that ranged it in that frame,
    else every pair the network file lets range it."""
    pair_sigma = {e: sigma / math.sqrt(c) for e, c in network.edge_counts().items()}
    heights, height_sigmas = network.heights(), network.height_sigmas()
    out, worst, bad = [], {}, {}
    for k, f in enumerate(frames):
        if counts is None:
            edge_sigma = {e: pair_sigma.get(e, sigma) for e in f}
        else:
            edge_sigma = {e: sigma / math.sqrt(counts[k].get(e, 1)) for e in f}
        reduced = horizontal_ranges(f, heights, height_sigmas, edge_sigma)
        out.append(reduced.ranges)
        for e, s in reduced.sigmas.items():
            worst[e] = max(worst.get(e, 0.0), s)
        for e in reduced.inconsistent:
            bad[e] = bad.get(e, 0) + 1
    return HorizontalFrames(out, worst, bad)


def solver_options(network: Network, sigmas: Mapping[Pair, float], frame_sigma: float) -> dict[str, Any]:
    """Keyword arguments for ``solve``/``solve_batch``: the surveyed nodes and the per-edge sigmas
    (``frame_sigma`` for an edge the mapping lacks)."""
    fixed = network.fixed_positions()
    return {"sigma": dict(sigmas) if sigmas else frame_sigma, "same_side": network.gauge.same_side,
            **({"fixed": fixed} if fixed else {})}


@dataclass(frozen=True)
class Track:
    """Positions of every frame of a run."""

    t: np.ndarray
    """(F,) frame times, seconds on the recording's clock."""
    solution: BatchSolution
    inconsistent: dict[Pair, int] = field(default_factory=dict)
    """Per pair, frames that dropped it as inconsistent with the heights."""


def solve_recording(path: str | Path, network: Network, calibration: Calibration | None = None,
                    loss: str = "linear", sigma: float = 0.03) -> Track:
    """Every frame of a recording solved; ``sigma`` is one range's standard deviation, metres."""
    ranges, _ = recording_ranges(path, network)
    counts: list[dict[Pair, int]] = []
    times, frames = assemble(ranges, network, calibration, counts=counts)
    flat = horizontal_frames(frames, network, sigma, counts)
    g = network.gauge
    options = solver_options(network, flat.sigmas, network.frame_sigma(sigma))
    return Track(times, solve_batch(flat.frames, network.n_nodes, g.origin, g.x_axis, g.positive_y, loss,
                                    **options), flat.inconsistent)


FLAG_NAMES = tuple(f for f in NodeFlag if f.value and (f.value & (f.value - 1)) == 0)
"""The single-bit flags, in bit order."""


@dataclass
class FlagCounts:
    """Per node: frames seen, frames withheld (not published), and why, by reason name.

    A reason is a NodeFlag name, ``UNLOCATED`` (no position, no flag) or one the caller adds
    (``NO_LOCAL_POSITION``: the bridge had no height telemetry for a vehicle). A frame can carry
    several reasons, so the reasons of a node may add up to more than its withheld frames.
    """

    n_nodes: int
    frames: int = 0
    withheld: list[int] = field(default_factory=list)
    reasons: list[dict[str, int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.withheld = self.withheld or [0] * self.n_nodes
        self.reasons = self.reasons or [{} for _ in range(self.n_nodes)]

    def add(self, flags: np.ndarray, positions: np.ndarray) -> None:
        """One frame: (N,) flag bits and (N, 2) positions (``add_frames`` of one frame, in plain
        Python: the bridge calls it on every frame)."""
        bits = np.asarray(flags, dtype=np.int64).tolist()
        located = np.isfinite(positions).all(axis=-1).tolist()
        self.frames += 1
        for k in range(self.n_nodes):
            f = bits[k]
            if f == 0 and located[k]:
                continue
            self.withheld[k] += 1
            for flag in FLAG_NAMES if f else ():
                if f & flag.value:
                    self.count(k, str(flag.name))
            if not f:
                self.count(k, "UNLOCATED")

    def add_frames(self, flags: np.ndarray, positions: np.ndarray) -> None:
        """Many frames: (F, N) flag bits and (F, N, 2) positions."""
        flags = np.asarray(flags, dtype=np.int64)
        located = np.isfinite(positions).all(axis=-1)
        self.frames += flags.shape[0]
        for k in range(self.n_nodes):
            bad = (flags[:, k] != 0) | ~located[:, k]
            self.withheld[k] += int(bad.sum())
            for flag in FLAG_NAMES:
                hits = int(((flags[:, k] & int(flag)) != 0).sum())
                if hits:
                    self.count(k, str(flag.name), hits)
            unlocated = int(((flags[:, k] == 0) & ~located[:, k]).sum())
            if unlocated:
                self.count(k, "UNLOCATED", unlocated)

    def withhold(self, node: int, reason: str) -> None:
        """A frame of ``node`` that ``add`` counted as good but was withheld for ``reason``."""
        self.withheld[node] += 1
        self.count(node, reason)

    def count(self, node: int, reason: str, n: int = 1) -> None:
        self.reasons[node][reason] = self.reasons[node].get(reason, 0) + n

    def lines(self, names: Mapping[int, str] | None = None) -> list[str]:
        """One line per node: ``node 2 (left): 12 of 300 frames withheld (MIRROR 10, UNDERDETERMINED 2)``."""
        out = []
        for k in range(self.n_nodes):
            label = f"node {k}" + (f" ({names[k]})" if names and k in names else "")
            why = ", ".join(f"{r} {c}" for r, c in sorted(self.reasons[k].items(), key=lambda x: (-x[1], x[0])))
            out.append(f"{label}: {self.withheld[k]} of {self.frames} frames withheld" + (f" ({why})" if why else ""))
        return out

    def as_dict(self) -> list[dict[str, Any]]:
        return [{"node": k, "frames": self.frames, "withheld": self.withheld[k], "reasons": dict(self.reasons[k])}
                for k in range(self.n_nodes)]
