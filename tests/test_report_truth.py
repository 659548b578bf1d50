"""``uwb2mav report`` on sessions with per-pair slopes and biases, against errors computed
here without the report's solving path: the sessions are replayed through the bridge
(``replay --positions-out``), the CSV is parsed with numpy, and the RMSE against the literal
true layout is worked out in this file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sitl.dwm_network import ErrorModel
from sitl.scenarios import record_simulation
from sitl.vehicle import free_udp_ports
from uwb2mav.cli import main
from uwb2mav.network import load_network
from uwb2mav.solver.calibration import Calibration, PairCalibration, save_calibration

from .conftest import EXAMPLES

OFFSETS = {0: 0.09, 1: 0.14, 2: 0.06, 3: 0.12}
SLOPES = {(0, 1): 1.035, (0, 2): 0.975, (1, 2): 1.02, (0, 3): 0.98, (1, 3): 1.045}
TRUTH = {
    "square": [[0.0, 0.0], [3.0, 0.0], [0.0, 3.0], [3.0, 3.0]],
    "rectangle": [[0.0, 0.0], [4.5, 0.0], [0.0, 3.0], [4.5, 3.0]],
}


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict:
    net = load_network(EXAMPLES / "paper-square.toml")
    tmp = tmp_path_factory.mktemp("truth")
    errors = ErrorModel(node_offsets_m=OFFSETS, pair_slopes=SLOPES)
    runs = {shape: record_simulation(tmp / f"{shape}.jsonl", net, np.array(xy), errors, seed=60 + k, duration_s=12.0)
            for k, (shape, xy) in enumerate(TRUTH.items())}
    pairs = {}
    for t in net.tags:
        for a in net.anchors:
            edge = net.edge(t.uwb_address, a.uwb_address)
            if edge:
                pairs[(t.uwb_address, a.uwb_address)] = PairCalibration(
                    t.uwb_address, a.uwb_address, SLOPES[edge], OFFSETS[edge[0]] + OFFSETS[edge[1]])
    cal = save_calibration(Calibration("pair", pairs), tmp / "cal.toml")
    lines = ['format = "uwb2mav-truth"', "version = 1"]
    for shape, xy in TRUTH.items():
        lines += ["[[runs]]", f'run = "{shape}.jsonl"', f'name = "{shape.capitalize()}"', 'frame = "relative"',
                  "[runs.positions]"] + [f'"{k}" = [{x}, {y}]' for k, (x, y) in enumerate(xy)]
    truth = tmp / "truth.toml"
    truth.write_text("\n".join(lines) + "\n")
    config = tmp / "bridge.toml"
    config.write_text(f'format = "uwb2mav-bridge"\nversion = 1\nnetwork = "{EXAMPLES / "paper-square.toml"}"\n'
                      f'calibration = "{cal}"\n[[ground_stations]]\nlink = "udpout:127.0.0.1:{free_udp_ports(1)[0]}"\n')
    return {"net": net, "tmp": tmp, "runs": runs, "cal": cal, "truth": truth, "config": config}


def _direct_rmse(sessions: dict, shape: str, tmp: Path) -> np.ndarray:
    """Per node RMSE of the bridge's unflagged positions against the literal truth."""
    csv = tmp / f"{shape}.csv"
    assert main(["replay", str(sessions["runs"][shape]), "--config", str(sessions["config"]), "--speed", "max",
                 "--positions-out", str(csv)]) == 0
    data = np.loadtxt(csv, delimiter=",", skiprows=1)  # t,node,x,y,cov_xx,cov_xy,cov_yy,flags
    truth = np.array(TRUTH[shape])
    out = []
    for k in range(4):
        rows = data[(data[:, 1] == k) & (data[:, 7] == 0)]
        assert len(rows) > 80
        out.append(np.sqrt(np.mean((rows[:, 2] - truth[k, 0]) ** 2 + (rows[:, 3] - truth[k, 1]) ** 2)))
    return np.array(out)


def test_report_rmse_matches_errors_computed_without_it(sessions: dict, tmp_path: Path) -> None:
    out = tmp_path / "report"
    assert main(["report", *map(str, sessions["runs"].values()), "--network", str(EXAMPLES / "paper-square.toml"),
                 "--calibration", str(sessions["cal"]), "--truth", str(sessions["truth"]), "--out", str(out)]) == 0
    runs = json.loads((out / "summary.json").read_text())["runs"]
    for shape in TRUTH:
        direct = _direct_rmse(sessions, shape, tmp_path)
        reported = next(r for r in runs if r["name"] == shape.capitalize() and r["variant"] == "calibrated")
        np.testing.assert_allclose(reported["rmse_m"], direct, atol=0.004, err_msg=shape)
        assert direct[0] == 0.0 and np.all(direct[1:] < 0.09), direct  # calibrated: a few cm, at the CRLB's scale
        raw = next(r for r in runs if r["name"] == shape.capitalize() and r["variant"] == "uncalibrated")
        # uncalibrated, node 1 sits at slope * d01 + bias: 1.035 * 3 + 0.23 = 3.335 m (square)
        assert raw["rmse_m"][1] > 0.25 if shape == "square" else raw["rmse_m"][1] > 0.3, raw["rmse_m"]
