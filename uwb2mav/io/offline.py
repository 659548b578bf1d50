"""Recordings to frames to positions, without a live loop (calibration, replay analysis, reports)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.io.recording import RecordingReader
from uwb2mav.network import Network, Pair
from uwb2mav.ranges import Range
from uwb2mav.solver.assembler import FrameAssembler
from uwb2mav.solver.batch import BatchSolution, solve_batch
from uwb2mav.solver.calibration import Calibration


def recording_ranges(path: str | Path, network: Network) -> tuple[list[Range], NotificationDecoder]:
    """Every range of a recording, decoded (bad notifications counted in the decoder)."""
    decoder = NotificationDecoder(network)
    ranges: list[Range] = []
    for note in RecordingReader(path, strict=False):
        ranges.extend(decoder.decode(note))
    return ranges, decoder


def assemble(ranges: Iterable[Range], network: Network, calibration: Calibration | None = None,
             period_s: float = 0.1, staleness_s: float = 0.15) -> tuple[np.ndarray, list[dict[Pair, float]]]:
    """Frame times (s) and the calibrated node-pair distances of every frame."""
    assembler = FrameAssembler(network, period_s, staleness_s)
    correct = calibration.correct if calibration is not None else None
    times, frames = [], []
    for r in ranges:
        for frame in assembler.push(r):
            times.append(frame.t)
            frames.append(assembler.node_ranges(frame, correct))
    return np.asarray(times), frames


@dataclass(frozen=True)
class Track:
    """Positions of every frame of a run."""

    t: np.ndarray
    """(F,) frame times, seconds on the recording's clock."""
    solution: BatchSolution


def solve_recording(path: str | Path, network: Network, calibration: Calibration | None = None,
                    loss: str = "linear", sigma: float = 0.03) -> Track:
    """Every frame of a recording solved; ``sigma`` is one range's standard deviation, metres."""
    ranges, _ = recording_ranges(path, network)
    times, frames = assemble(ranges, network, calibration)
    g = network.gauge
    return Track(times, solve_batch(frames, network.n_nodes, g.origin, g.x_axis, g.positive_y, loss,
                                    network.frame_sigma(sigma)))
