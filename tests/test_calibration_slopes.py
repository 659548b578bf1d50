"""Calibration against simulated surveys whose pairs have slopes other than 1 and biases of
their own: fitted values and the corrected positions against the known truth, literal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sitl.dwm_network import ErrorModel
from sitl.scenarios import record_simulation
from uwb2mav.cli import main
from uwb2mav.io.offline import solve_recording
from uwb2mav.network import load_network
from uwb2mav.solver.calibration import Calibration, PairCalibration, load_calibration

from .conftest import EXAMPLES

OFFSETS = {0: 0.11, 1: 0.05, 2: 0.16, 3: 0.08}
SLOPES = {(0, 1): 1.04, (0, 2): 0.97, (1, 2): 1.025, (0, 3): 0.985, (1, 3): 1.05}
"""Per node pair; a pair's bias is OFFSETS[i] + OFFSETS[j]: 0.16, 0.27, 0.21, 0.19, 0.13 m."""
QUAD = np.array([[0.0, 0.0], [3.0, 0.0], [0.9, 2.7], [3.75, 3.45]])


def _square(side: float) -> np.ndarray:
    return np.array([[0.0, 0.0], [side, 0.0], [0.0, side], [side, side]])


@pytest.fixture(scope="module")
def survey(tmp_path_factory: pytest.TempPathFactory) -> dict:
    net = load_network(EXAMPLES / "paper-square.toml")
    tmp = tmp_path_factory.mktemp("slopes")
    errors = ErrorModel(node_offsets_m=OFFSETS, pair_slopes=SLOPES)
    lines = ['format = "uwb2mav-reference"', "version = 1"]
    names = []
    for k, side in enumerate((1.0, 2.0, 3.0, 4.0)):
        name = f"cal-{side:.0f}m.jsonl"
        record_simulation(tmp / name, net, _square(side), errors, seed=70 + k, duration_s=10.0)
        lines += ["[[placements]]", f'recording = "{name}"', "[placements.positions]"]
        lines += [f'"{i}" = [{x}, {y}]' for i, (x, y) in enumerate(_square(side))]
        names.append(str(tmp / name))
    (tmp / "ref.toml").write_text("\n".join(lines) + "\n")
    record_simulation(tmp / "test.jsonl", net, QUAD, errors, seed=90, duration_s=15.0)
    uniform = ErrorModel(node_offsets_m=OFFSETS, pair_slopes=dict.fromkeys(SLOPES, 1.03))
    uniform_names = []
    for k, side in enumerate((1.0, 2.0, 3.0, 4.0)):
        name = f"cal-{side:.0f}m.jsonl"
        (tmp / "uniform").mkdir(exist_ok=True)
        record_simulation(tmp / "uniform" / name, net, _square(side), uniform, seed=80 + k, duration_s=10.0)
        uniform_names.append(str(tmp / "uniform" / name))
    return {"net": net, "tmp": tmp, "recordings": names, "uniform": uniform_names}


def _calibrate(survey: dict, recordings: list[str], out: Path, *args: str) -> Calibration:
    code = main(["calibrate", "--network", str(EXAMPLES / "paper-square.toml"), "--reference",
                 str(survey["tmp"] / "ref.toml"), *recordings, "--out", str(out), *args])
    assert code == 0
    return load_calibration(out, survey["net"])


def test_correct_divides_by_the_slope() -> None:
    cal = Calibration("pair", {(0x1A01, 0x1B00): PairCalibration(0x1A01, 0x1B00, 0.96, 0.12)})
    assert cal.correct(0x1A01, 0x1B00, 3.0) == pytest.approx(3.0)  # (3.0 - 0.12) / 0.96
    assert cal.correct(0x1A01, 0x1B00, 1.08) == pytest.approx(1.0)
    assert cal.correct(0x1A01, 0x1C01, 1.08) == 1.08  # a pair it does not cover


def test_pair_model_recovers_each_pairs_slope_and_bias(survey: dict, tmp_path: Path) -> None:
    net = survey["net"]
    cal = _calibrate(survey, survey["recordings"], tmp_path / "cal.toml")
    assert len(cal.pairs) == 5
    for c in cal.pairs.values():
        i, j = sorted((net.device_by_uwb(c.tag).node, net.device_by_uwb(c.anchor).node))
        assert c.slope == pytest.approx(SLOPES[(i, j)], abs=0.005), (i, j, c.slope)
        assert c.intercept == pytest.approx(OFFSETS[i] + OFFSETS[j], abs=0.015), (i, j, c.intercept)


def test_calibrated_positions_land_on_the_truth(survey: dict, tmp_path: Path) -> None:
    net = survey["net"]
    cal = _calibrate(survey, survey["recordings"], tmp_path / "cal.toml")
    test = survey["tmp"] / "test.jsonl"

    def bias(calibration: Calibration | None) -> np.ndarray:
        """Distance of each node's mean solved position from the truth (frame noise averages out)."""
        pos = solve_recording(test, net, calibration).solution.positions
        return np.linalg.norm(np.nanmean(pos, axis=0) - QUAD, axis=-1)

    calibrated, raw = bias(cal), bias(None)
    assert np.all(calibrated < 0.02), calibrated
    # uncalibrated, node 1 sits at about 1.04 * 3 + 0.16 = 3.28 m
    assert raw[1] == pytest.approx(0.28, abs=0.03), raw


def test_node_model_fits_one_shared_slope(survey: dict, tmp_path: Path) -> None:
    net = survey["net"]
    cal = _calibrate(survey, survey["uniform"], tmp_path / "node.toml", "--model", "node", "--fit-slope")
    assert cal.model == "node" and cal.slope == pytest.approx(1.03, abs=0.005)
    for c in cal.pairs.values():
        i, j = sorted((net.device_by_uwb(c.tag).node, net.device_by_uwb(c.anchor).node))
        assert c.slope == pytest.approx(1.03, abs=0.005)
        assert c.intercept == pytest.approx(OFFSETS[i] + OFFSETS[j], abs=0.015)
    assert cal.correct(0x1A01, 0x1B00, 1.03 * 3.0 + OFFSETS[0] + OFFSETS[1]) == pytest.approx(3.0, abs=0.02)
