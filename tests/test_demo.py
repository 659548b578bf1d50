"""``uwb2mav demo`` end to end, judged by where the nodes are, not by what it prints.

The demo runs in this process with its bridge writing a positions file (the bridge's own
``positions_out``), which is parsed here. Shapes are compared by their sorted pairwise
distances, which do not depend on the frame's gauge or on which vehicle took which slot, so
the check holds whatever order the mission flies in; the formations are read from the
mission file itself.
"""

from __future__ import annotations

import math
import tomllib
import warnings
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest

import uwb2mav.commands.demo as demo
from uwb2mav.bridge import Bridge
from uwb2mav.cli import main

TOLERANCE_M = 0.15
"""Per pairwise distance, for the median of a second of frames (the CRLB is 3 to 7 cm a frame)."""


def _capture_positions(monkeypatch: pytest.MonkeyPatch, path: Path) -> None:
    class RecordingBridge(Bridge):
        def __init__(self, config, source, positions_out=None, live_clock=False) -> None:  # noqa: ANN001
            super().__init__(config, source, positions_out or path, live_clock)

    monkeypatch.setattr(demo, "Bridge", RecordingBridge)


def _frames(path: Path, n_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame times (s) and (F, N, 2) positions, NaN where a node is flagged."""
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    times = np.unique(data[:, 0])
    pos = np.full((len(times), n_nodes, 2), np.nan)
    index = np.searchsorted(times, data[:, 0])
    good = data[:, 7] == 0
    pos[index[good], data[good, 1].astype(int)] = data[good, 2:4]
    return times, pos


def _distances(xy: np.ndarray) -> np.ndarray:
    return np.sort([math.dist(xy[i], xy[j]) for i, j in combinations(range(len(xy)), 2)])


def _shape(formation: dict) -> np.ndarray:
    """Corner positions of a mission formation (any placement: only distances are compared)."""
    if formation["shape"] == "square":
        a = b = formation["side_m"]
    elif formation["shape"] == "rectangle":
        a, b = formation["length_m"], formation["width_m"]
    else:
        pytest.skip(f"formation shape {formation['shape']!r} not modelled by this test")
    return np.array([[0.0, 0.0], [a, 0.0], [0.0, b], [a, b]])


def _median_window(pos: np.ndarray, end: int, frames: int = 10) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a node flagged in every frame of the window: NaN
        return np.nanmedian(pos[max(0, end - frames):end], axis=0)


def test_hover_demo_positions_are_the_square(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                             capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "positions.csv"
    _capture_positions(monkeypatch, out)
    assert main(["demo", "--duration", "4", "--quiet", "--hover"]) == 0
    assert "summary:" in capsys.readouterr().out
    _, pos = _frames(out, 4)
    assert len(pos) >= 30
    final = _median_window(pos, len(pos))
    square = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0], [3.0, 3.0]])  # the demo's 3 m square, in its gauge
    np.testing.assert_allclose(final, square, atol=0.1)


def test_demo_px4_five_vehicles_hover_on_their_circle(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    out = tmp_path / "positions.csv"
    _capture_positions(monkeypatch, out)
    assert main(["demo", "--duration", "3", "--quiet", "--vehicles", "5", "--flavour", "px4", "--hover"]) == 0
    _, pos = _frames(out, 5)
    final = _median_window(pos, len(pos))
    assert np.isfinite(final).all()
    # five nodes on a 3 m circle: chords 2 * 3 * sin(36 deg) = 3.527 m (5 of them), 2 * 3 * sin(72 deg) = 5.706 m
    expected = np.array([3.526712] * 5 + [5.706339] * 5)
    np.testing.assert_allclose(_distances(final), expected, atol=TOLERANCE_M)


def test_demo_mission_reaches_every_formation_in_order(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Each formation is held at some frame after the previous one, and the last is still held
    when LAND is commanded (the frames of the second before it: the flight's arrival and hold,
    not where the mocks' landing takes the vehicles)."""
    import uwb2mav.flight as flight_module

    out = tmp_path / "positions.csv"
    _capture_positions(monkeypatch, out)
    flights: list[flight_module.FormationFlight] = []

    class Recorded(flight_module.FormationFlight):
        def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003
            super().__init__(*args, **kwargs)
            flights.append(self)

    monkeypatch.setattr(flight_module, "FormationFlight", Recorded)
    assert main(["demo", "--quiet"]) == 0
    mission = tomllib.loads(Path(demo.default_mission_path()).read_text())
    formations = [_shape(f) for f in mission["formations"]]
    times, pos = _frames(out, 4)
    errors = np.array([[np.max(np.abs(_distances(_median_window(pos, i + 1, 5)) - _distances(shape)))
                        if np.isfinite(_median_window(pos, i + 1, 5)).all() else np.inf
                        for shape in formations] for i in range(len(pos))])
    at = -1
    for k in range(len(formations)):  # each formation held at some frame after the previous one
        later = np.flatnonzero(errors[at + 1:, k] < TOLERANCE_M)
        assert later.size, f"formation {k} ({mission['formations'][k]['shape']}) never reached after frame {at}"
        at = at + 1 + int(later[0])
    (flight,) = flights
    land = next(when for when, what in flight.log.events if what.startswith("landing "))
    before = int(np.searchsorted(times, land))  # frame times and flight events: both time.monotonic()
    held = errors[max(0, before - 10):before, -1]
    assert held.size and held.max() < TOLERANCE_M, f"the last formation was {held.max():.2f} m off at LAND"
    assert [a.what for _, a in flight.log.arrivals] == [f["shape"] for f in mission["formations"]]
    assert times[-1] - times[0] > 10.0
