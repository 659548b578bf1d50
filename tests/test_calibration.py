"""Calibration fitted by ``uwb2mav calibrate`` from simulated surveyed placements."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sitl.dwm_network import ErrorModel
from sitl.layouts import layout
from sitl.scenarios import record_simulation
from uwb2mav.cli import main
from uwb2mav.errors import CalibrationError, ConfigError
from uwb2mav.io.offline import solve_recording
from uwb2mav.solver.calibration import (
    Calibration,
    PairCalibration,
    collect_samples,
    fit_pair_model,
    load_calibration,
    load_reference,
    save_calibration,
)
from uwb2mav.solver.geometry import to_gauge

OFFSETS = {0: 0.12, 1: 0.07, 2: 0.15, 3: 0.09}


def _reference(path: Path, placements: dict[str, np.ndarray]) -> Path:
    lines = ['format = "uwb2mav-reference"', "version = 1"]
    for name, xy in placements.items():
        lines += ["[[placements]]", f'recording = "{name}"', "[placements.positions]"]
        lines += [f'"{k}" = [{x}, {y}]' for k, (x, y) in enumerate(xy)]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def survey(tmp_path_factory: pytest.TempPathFactory, ) -> dict:
    from uwb2mav.network import load_network

    from .conftest import EXAMPLES

    net = load_network(EXAMPLES / "paper-square.toml")
    tmp = tmp_path_factory.mktemp("cal")
    biased = ErrorModel(node_offsets_m=OFFSETS)
    placements = {f"cal-{s}m.jsonl": layout("square", 4, size_m=float(s)) for s in (1, 2, 3, 4)}
    for k, (name, xy) in enumerate(placements.items()):
        record_simulation(tmp / name, net, xy, biased, seed=10 + k, duration_s=30.0)
    ref = _reference(tmp / "ref.toml", placements)
    test_xy = layout("quadrilateral", 4, size_m=3.0)
    record_simulation(tmp / "test-biased.jsonl", net, test_xy, biased, seed=99, duration_s=60.0)
    record_simulation(tmp / "test-clean.jsonl", net, test_xy, ErrorModel(), seed=99, duration_s=60.0)
    return {"net": net, "tmp": tmp, "ref": ref, "placements": placements, "truth": test_xy}


def _rmse(track, truth: np.ndarray) -> float:
    pos = track.solution.positions
    good = np.isfinite(pos).all(axis=(1, 2))
    err = np.sqrt(((pos[good] - to_gauge(truth)) ** 2).sum(-1).mean(0))
    return float(err[1:].mean())


def _calibrate(survey: dict, capsys: pytest.CaptureFixture, *args: str) -> tuple[Calibration, str]:
    tmp = survey["tmp"]
    out = tmp / f"cal-out-{len(list(tmp.glob('cal-out-*')))}.toml"
    recordings = [str(tmp / name) for name in survey["placements"]]
    code = main(["calibrate", "--network", str(Path(__file__).parent.parent / "examples/paper-square.toml"),
                 "--reference", str(survey["ref"]), *recordings, "--out", str(out), *args])
    assert code == 0
    return load_calibration(out, survey["net"]), capsys.readouterr().out


def test_pair_model_restores_unbiased_accuracy(survey: dict, capsys: pytest.CaptureFixture) -> None:
    cal, printed = _calibrate(survey, capsys)
    assert "pair model from 4 placements" in printed
    for c in cal.pairs.values():
        t, a = survey["net"].device_by_uwb(c.tag), survey["net"].device_by_uwb(c.anchor)
        assert c.intercept == pytest.approx(OFFSETS[t.node] + OFFSETS[a.node], abs=0.01)
        assert c.slope == pytest.approx(1.0, abs=0.01)
        assert c.reference_m and len(c.samples) == 4
    net, tmp = survey["net"], survey["tmp"]
    clean = _rmse(solve_recording(tmp / "test-clean.jsonl", net), survey["truth"])
    calibrated = _rmse(solve_recording(tmp / "test-biased.jsonl", net, cal), survey["truth"])
    raw = _rmse(solve_recording(tmp / "test-biased.jsonl", net), survey["truth"])
    assert calibrated < 1.10 * clean, (calibrated, clean)
    assert raw > 2.0 * clean, (raw, clean)


def test_node_model_from_placements(survey: dict, capsys: pytest.CaptureFixture) -> None:
    cal, printed = _calibrate(survey, capsys, "--model", "node")
    assert "node model" in printed and "held-out error m" in printed
    assert cal.model == "node"
    net, tmp = survey["net"], survey["tmp"]
    clean = _rmse(solve_recording(tmp / "test-clean.jsonl", net), survey["truth"])
    calibrated = _rmse(solve_recording(tmp / "test-biased.jsonl", net, cal), survey["truth"])
    assert calibrated < 1.10 * clean
    # the comparison table scores both models on held-out placements
    rows = {line.split()[0]: line.split() for line in printed.splitlines() if line.startswith(("pair ", "node "))}
    assert float(rows["pair"][2]) < 0.01 and float(rows["node"][2]) < 0.01


def test_one_surveyed_placement_calibrates_the_node_model(survey: dict) -> None:
    net, tmp = survey["net"], survey["tmp"]
    placements = load_reference(survey["ref"], net)
    from uwb2mav.io.offline import recording_ranges
    from uwb2mav.solver.calibration import fit_node_model

    ranges, _ = recording_ranges(tmp / "cal-3m.jsonl", net)
    samples = collect_samples(placements, net, {"cal-3m.jsonl": [(r.tag, r.anchor, r.distance_m) for r in ranges]})
    cal = fit_node_model(samples, net)
    for c in cal.pairs.values():
        t, a = net.device_by_uwb(c.tag), net.device_by_uwb(c.anchor)
        assert c.intercept == pytest.approx(OFFSETS[t.node] + OFFSETS[a.node], abs=0.01)
    with pytest.raises(CalibrationError, match=r"fewer than two distinct reference distances"):
        fit_pair_model(samples, net)


def test_plot_is_written(survey: dict, capsys: pytest.CaptureFixture) -> None:
    png = survey["tmp"] / "curves.png"
    _calibrate(survey, capsys, "--plot", str(png))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_reference_pair_without_data(survey: dict, tmp_path: Path) -> None:
    net = survey["net"]
    placements = {"cal-1m.jsonl": {(0, 1): 1.0, (1, 3): 1.0}}
    with pytest.raises(CalibrationError, match=r"pair 1-3 is in the reference for cal-1m\.jsonl"):
        collect_samples(placements, net, {"cal-1m.jsonl": [(0x1A01, 0x1B00, 1.1)]})
    with pytest.raises(CalibrationError, match="no \\[\\[placements\\]\\] entry"):
        collect_samples(placements, net, {"other.jsonl": []})


def test_slope_near_zero_is_refused(survey: dict) -> None:
    from uwb2mav.solver.calibration import PlacementSamples

    net = survey["net"]
    samples = []
    for ref in (1.0, 2.0, 3.0):
        ps = PlacementSamples(f"p{ref}", {(0, 1): ref})
        ps.measured[(0x1A01, 0x1B00)] = [2.0 + 0.01 * ref] * 10
        samples.append(ps)
    with pytest.raises(CalibrationError, match=r"tag 0x1a01 - anchor 0x1b00 \(nodes 0-1\): fitted slope 0\.010"):
        fit_pair_model(samples, net)


def test_file_round_trip_and_errors(tmp_path: Path, survey: dict) -> None:
    cal = Calibration("pair", {(0x1A01, 0x1B00): PairCalibration(0x1A01, 0x1B00, 1.01, 0.2, 0.03, (1.0, 2.0),
                                                                  (100, 100))})
    path = save_calibration(cal, tmp_path / "c.toml")
    back = load_calibration(path, survey["net"])
    assert back.pairs == cal.pairs
    assert back.correct(0x1A01, 0x1B00, 3.23) == pytest.approx((3.23 - 0.2) / 1.01)
    assert back.correct(0x1C01, 0x1B00, 3.0) == 3.0  # an uncalibrated pair passes through
    text = path.read_text()
    path.write_text(text.replace('anchor = "0x1b00"', 'anchor = "0x1c01"'))
    with pytest.raises(ConfigError, match=r"pairs\[0\]\.tag: a tag-anchor pair of the network"):
        load_calibration(path, survey["net"])
    path.write_text(text.replace("version = 1", "version = 5"))
    with pytest.raises(ConfigError, match="version"):
        load_calibration(path)
