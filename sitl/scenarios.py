"""Recorded simulations: a SimulatedNetwork written to disk as a real recording."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from uwb2mav.io.recording import RecordingWriter
from uwb2mav.network import Network

from .dwm_network import ErrorModel, PositionsFn, SimulatedNetwork, static_positions
from .source import SimulatedNotifications


def record_simulation(path: str | Path, network: Network, positions: np.ndarray | PositionsFn,
                      errors: ErrorModel | None = None, seed: int = 0, duration_s: float = 10.0,
                      mtu: int = 247) -> Path:
    """Simulate ``duration_s`` seconds of every tag and write the notifications as a recording."""
    fn = positions if callable(positions) else static_positions(positions)
    sim = SimulatedNetwork(network, fn, errors or ErrorModel(), seed=seed, mtu=mtu)
    notes = SimulatedNotifications(sim, speed=None, duration_s=duration_s)
    with RecordingWriter(path, network) as writer:
        while (note := notes.recv(None)) is not None:
            writer.write(note)  # type: ignore[arg-type]
    return Path(path)
