"""``uwb2mav report`` on three simulated sessions: table against direct errors, valid figures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sitl.dwm_network import ErrorModel
from sitl.layouts import layout
from sitl.scenarios import record_simulation
from uwb2mav.cli import main
from uwb2mav.errors import ConfigError, RecordingError
from uwb2mav.io.offline import solve_recording
from uwb2mav.network import load_network
from uwb2mav.solver.calibration import Calibration, PairCalibration, save_calibration
from uwb2mav.solver.geometry import to_gauge

from .conftest import EXAMPLES

OFFSETS = {0: 0.10, 1: 0.06, 2: 0.14, 3: 0.08}
SHAPES = ("square", "rectangle", "quadrilateral")


def _truth_file(path: Path, raw: bool = False) -> Path:
    lines = ['format = "uwb2mav-truth"', "version = 1"]
    for shape in SHAPES:
        xy = layout(shape, 4)
        if raw:  # surveyed in some other frame: rotated and shifted
            c, s = np.cos(0.7), np.sin(0.7)
            xy = xy @ np.array([[c, s], [-s, c]]) + [10.0, -4.0]
        lines += ["[[runs]]", f'run = "{shape}.jsonl"', f'name = "{shape.capitalize()}"',
                  f'frame = "{"raw" if raw else "relative"}"', "[runs.positions]"]
        lines += [f'"{k}" = [{float(x)!r}, {float(y)!r}]' for k, (x, y) in enumerate(xy)]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict:
    net = load_network(EXAMPLES / "paper-square.toml")
    tmp = tmp_path_factory.mktemp("report")
    biased = ErrorModel(node_offsets_m=OFFSETS)
    runs = [record_simulation(tmp / f"{shape}.jsonl", net, layout(shape, 4), biased, seed=40 + k, duration_s=60.0)
            for k, shape in enumerate(SHAPES)]
    pairs = {}
    for t in net.tags:
        for a in net.anchors:
            if net.edge(t.uwb_address, a.uwb_address):
                pairs[(t.uwb_address, a.uwb_address)] = PairCalibration(
                    t.uwb_address, a.uwb_address, 1.0, OFFSETS[t.node] + OFFSETS[a.node])
    cal = save_calibration(Calibration("pair", pairs), tmp / "cal.toml")
    return {"net": net, "tmp": tmp, "runs": runs, "cal": cal, "truth": _truth_file(tmp / "truth.toml")}


def _report(sessions: dict, out: Path, *extra: str) -> int:
    return main(["report", *map(str, sessions["runs"]), "--network", str(EXAMPLES / "paper-square.toml"),
                 "--truth", str(sessions["truth"]), "--out", str(out), *extra])


def test_table_matches_direct_errors_and_figures_are_valid(sessions: dict, tmp_path: Path) -> None:
    from matplotlib.image import imread

    out = tmp_path / "report"
    assert _report(sessions, out, "--calibration", str(sessions["cal"])) == 0
    summary = json.loads((out / "summary.json").read_text())
    by = {(r["name"], r["variant"]): r for r in summary["runs"]}
    net = sessions["net"]
    from uwb2mav.solver.calibration import load_calibration

    cal = load_calibration(sessions["cal"], net)
    for k, shape in enumerate(SHAPES):
        track = solve_recording(sessions["runs"][k], net, cal)
        pos = np.where((track.solution.flags == 0)[..., None], track.solution.positions, np.nan)
        err = np.linalg.norm(pos - to_gauge(layout(shape, 4))[None], axis=-1)
        direct = np.sqrt(np.nanmean(err**2, axis=0))
        np.testing.assert_allclose(by[(shape.capitalize(), "calibrated")]["rmse_m"], direct, atol=1e-9)
    table = (out / "rmse.md").read_text()
    assert "| Square (calibrated) |" in table and "Configuration mean (uncalibrated)" in table
    rows = (out / "rmse.csv").read_text().splitlines()
    assert rows[0].startswith("configuration,variant,node0_rmse_m") and len(rows) == 7
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) == 12
    for png in pngs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = imread(png)
        assert img.std() > 0.05  # not blank
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 12 and "Square (calibrated)" in page


def test_calibration_shows_in_rows_and_cdf(sessions: dict, tmp_path: Path) -> None:
    out = tmp_path / "r"
    assert _report(sessions, out, "--calibration", str(sessions["cal"])) == 0
    runs = json.loads((out / "summary.json").read_text())["runs"]
    for shape in SHAPES:
        cal = next(r for r in runs if r["name"] == shape.capitalize() and r["variant"] == "calibrated")
        raw = next(r for r in runs if r["name"] == shape.capitalize() and r["variant"] == "uncalibrated")
        for k in (1, 2, 3):
            assert cal["rmse_m"][k] < 0.6 * raw["rmse_m"][k]
            assert cal["p95_m"][k] < raw["p95_m"][k]  # the CDF reaches 95 % sooner
            assert cal["rmse_m"][k] < 1.25 * cal["crlb_m"][k]


def test_raw_truth_and_positions_files(sessions: dict, tmp_path: Path) -> None:
    raw_truth = _truth_file(tmp_path / "raw.toml", raw=True)
    positions = tmp_path / "square.csv"
    code = main(["replay", str(sessions["runs"][0]), "--config", str(EXAMPLES / "bridge-demo.toml"), "--speed",
                 "max", "--positions-out", str(positions), "--vehicles", "sitl"])
    assert code == 0
    out = tmp_path / "p"
    assert main(["report", str(positions), "--network", str(EXAMPLES / "paper-square.toml"), "--truth",
                 str(raw_truth), "--out", str(out)]) == 0
    run = json.loads((out / "summary.json").read_text())["runs"][0]
    # the demo config's calibration is for other offsets: this only checks the raw truth was brought into the gauge
    assert run["rmse_m"][0] == 0.0 and all(v < 0.5 for v in run["rmse_m"])


def test_errors(sessions: dict, tmp_path: Path) -> None:
    bad = tmp_path / "t.toml"
    bad.write_text('format = "uwb2mav-truth"\nversion = 1\n[[runs]]\nrun = "square.jsonl"\n'
                   '[runs.positions]\n"0" = [0, 0]\n"1" = [3, 0]\n"2" = [0, 3]\n')
    with pytest.raises(ConfigError, match=r"runs\[0\]\.positions\.3: a true position for every node"):
        _load(bad, sessions)
    bad.write_text(bad.read_text() + '"3" = [3, 3]\n"9" = [1, 1]\n')
    with pytest.raises(ConfigError, match=r"positions\.9: a node id of the network"):
        _load(bad, sessions)
    empty = tmp_path / "square.jsonl"
    empty.write_text(sessions["runs"][0].read_text().splitlines()[0] + "\n")
    from uwb2mav.report import evaluate, load_truth

    with pytest.raises(RecordingError, match="no frames"):
        evaluate([empty], sessions["net"], load_truth(sessions["truth"], sessions["net"]), None)


def _load(path: Path, sessions: dict) -> None:
    from uwb2mav.report import load_truth

    load_truth(path, sessions["net"])


def _late_tag_recording(src: Path, dst: Path, tag_ble: str, late_s: float) -> Path:
    """``src`` with every notification of ``tag_ble`` in its first ``late_s`` seconds removed:
    that tag connects late, as tags on real adapters do."""
    lines = src.read_text().splitlines()
    t0 = json.loads(lines[1])["t_mono"]
    kept = [lines[0]] + [ln for ln in lines[1:]
                         if not (json.loads(ln)["tag"] == tag_ble and json.loads(ln)["t_mono"] - t0 < late_s)]
    dst.write_text("\n".join(kept) + "\n")
    return dst


def _withheld_from_csv(path: Path, node: int) -> tuple[int, int]:
    """(frames in which ``node`` is flagged or has no position, frames) read from a positions file."""
    rows = [r.split(",") for r in path.read_text().splitlines()[1:]]
    mine = [r for r in rows if int(r[1]) == node]
    return sum(1 for r in mine if int(r[7]) != 0 or r[2] == "nan"), len(mine)


def test_replay_and_report_show_withheld_frames_per_node_by_flag(sessions: dict, tmp_path: Path, capsys) -> None:
    late = _late_tag_recording(sessions["runs"][0], tmp_path / "square.jsonl", "C4:0B:3A:1D:00:03", 2.0)
    positions = tmp_path / "square.csv"
    assert main(["replay", str(late), "--config", str(EXAMPLES / "bridge-demo.toml"), "--speed", "max",
                 "--positions-out", str(positions)]) == 0
    printed = capsys.readouterr().out
    line = next(ln for ln in printed.splitlines() if ln.strip().startswith("node 3 (right):"))
    withheld, frames = _withheld_from_csv(positions, 3)
    assert f"node 3 (right): {withheld} of {frames} frames withheld" in line
    # node 3's only tag is silent for 2 s (20 frames at 10 Hz): it has no ranges, so it is not located
    under = int(line.split("UNDERDETERMINED ")[1].split(")")[0].split(",")[0])
    assert 15 <= under <= withheld
    assert "frames withheld per node, and why" in printed
    out = tmp_path / "r"
    assert main(["report", str(positions), "--network", str(EXAMPLES / "paper-square.toml"), "--truth",
                 str(sessions["truth"]), "--out", str(out)]) == 0
    table = (out / "rmse.md").read_text()
    assert "published frames only" in table and "Frames withheld per node" in table
    run = json.loads((out / "summary.json").read_text())["runs"][0]
    assert run["withheld"][3]["withheld"] == withheld and run["withheld"][3]["frames"] == frames
    assert run["withheld"][3]["reasons"]["UNDERDETERMINED"] == under
    assert "published frames only" in (out / "report.html").read_text()
