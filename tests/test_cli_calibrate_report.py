"""``calibrate`` warnings and table layout, ``report`` figures and HTML, through the CLI."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from sitl.dwm_network import ErrorModel
from sitl.layouts import layout
from sitl.scenarios import record_simulation
from uwb2mav.network import load_network

from .cli_util import EXAMPLES, cli, write_network
from .test_calibration import _reference

SIZES = (1, 2, 3)


@pytest.fixture(scope="module")
def placements(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("placements")
    net = load_network(EXAMPLES / "paper-square.toml")
    xy = {f"cal-{s}m.jsonl": layout("square", 4, size_m=float(s)) for s in SIZES}
    for k, (name, pos) in enumerate(xy.items()):
        record_simulation(tmp / name, net, pos, ErrorModel(node_offsets_m={0: 0.1, 1: 0.05}), seed=20 + k,
                          duration_s=3.0)
    return {"tmp": tmp, "xy": xy, "net": write_network(tmp), "ref": _reference(tmp / "ref.toml", xy)}


def _table(stdout: str, first: str) -> list[str]:
    lines = stdout.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.split()[:1] == [first])
    end = next((i for i in range(start + 1, len(lines)) if not lines[i].strip() or lines[i].startswith("(")),
               len(lines))
    return lines[start:end]


def test_calibrate_table_lines_up_and_explains_the_scores(placements: dict) -> None:
    tmp = placements["tmp"]
    out = tmp / "cal.toml"
    proc = cli("calibrate", "--network", str(placements["net"]), "--reference", str(placements["ref"]),
               *[str(tmp / n) for n in placements["xy"]], "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "warning:" not in proc.stderr
    table = _table(proc.stdout, "tag")
    assert len(table) == 1 + 5  # the header and the five tag-anchor pairs
    header = table[0]
    for name in ("slope", "intercept m", "residual m", "samples"):
        end = header.index(name) + len(name)
        for row in table[1:]:  # right-aligned: every cell ends under its heading
            assert row[end - 1] != " " and (end == len(row) or row[end] == " "), (name, row)
    scores = _table(proc.stdout, "model")
    assert len({len(s) for s in scores}) == 1
    assert "held-out error: each placement left out in turn" in proc.stdout
    again = cli("calibrate", "--network", str(placements["net"]), "--reference", str(placements["ref"]),
                *[str(tmp / n) for n in placements["xy"]], "--out", str(out))
    assert again.returncode == 2 and "--force" in again.stderr


def test_calibrate_warns_about_identical_placements_and_large_residuals(placements: dict, tmp_path: Path) -> None:
    src = placements["tmp"] / "cal-2m.jsonl"
    for name in placements["xy"]:
        shutil.copy(src, tmp_path / name)  # one recording passed off as three placements
    proc = cli("calibrate", "--network", str(placements["net"]), "--reference", str(placements["ref"]),
               *[str(tmp_path / n) for n in placements["xy"]], "--out", str(tmp_path / "cal.toml"),
               "--model", "node")
    assert "Traceback" not in proc.stderr
    assert proc.returncode == 0, proc.stderr
    warnings = [ln for ln in proc.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 2, warnings
    assert "are one recording (3 files with identical bytes)" in warnings[0]
    assert re.search(r"5 of 5 pairs have a large residual .* residual \d\.\d+ m", warnings[1])


def test_calibrate_warns_when_moved_placements_measure_the_same(placements: dict, tmp_path: Path) -> None:
    tmp = placements["tmp"]
    names = list(placements["xy"])
    shutil.copy(tmp / names[0], tmp_path / names[0])
    shutil.copy(tmp / names[2], tmp_path / names[2])
    # the 2 m placement re-recorded without moving the nodes from 1 m: other bytes, same distances
    net = load_network(EXAMPLES / "paper-square.toml")
    record_simulation(tmp_path / names[1], net, placements["xy"][names[0]],
                      ErrorModel(node_offsets_m={0: 0.1, 1: 0.05}), seed=77, duration_s=3.0)
    proc = cli("calibrate", "--network", str(placements["net"]), "--reference", str(placements["ref"]),
               *[str(tmp_path / n) for n in names], "--out", str(tmp_path / "cal.toml"))
    assert proc.returncode == 0, proc.stderr
    warnings = [ln for ln in proc.stderr.splitlines() if ln.startswith("warning:")]
    expected = f"placements {names[0]} and {names[1]}: 5 of 5 pairs measured about the same mean"
    assert any(expected in w for w in warnings), warnings
    assert not any("identical bytes" in w for w in warnings)


def test_report_html_names_inputs_and_treatments(placements: dict, tmp_path: Path) -> None:
    tmp = placements["tmp"]
    net = placements["net"]
    cal = tmp_path / "cal.toml"
    fitted = cli("calibrate", "--network", str(net), "--reference", str(placements["ref"]),
                 *[str(tmp / n) for n in placements["xy"]], "--out", str(cal), "--plot", str(tmp_path / "curves.png"))
    assert fitted.returncode == 0, fitted.stderr
    truth = tmp_path / "truth.toml"
    truth.write_text('format = "uwb2mav-truth"\nversion = 1\n[[runs]]\nrun = "cal-3m.jsonl"\nname = "Square"\n'
                     '[runs.positions]\n"0" = [0.0, 0.0]\n"1" = [3.0, 0.0]\n"2" = [0.0, 3.0]\n"3" = [3.0, 3.0]\n')
    out = tmp_path / "report"
    proc = cli("report", str(tmp / "cal-3m.jsonl"), "--network", str(net), "--calibration", str(cal),
               "--truth", str(truth), "--out", str(out), "--sigma", "0.04")
    assert proc.returncode == 0, proc.stderr
    page = (out / "report.html").read_text()
    block = page[page.index("Inputs and settings"):page.index("RMSE in metres")]
    for needle in ("cal-3m.jsonl", str(net), str(cal), "pair model", str(truth), "0.04 m", "uwb2mav 0.1.0", "UTC"):
        assert needle in block, needle
    captions = re.findall(r"<figcaption>(.*?)</figcaption>", page)
    assert len(captions) == 4
    assert all("calibrated ranges" in c for c in captions)
    assert "uncalibrated ranges" in next(c for c in captions if "CDF" in c)
    missing = cli("report", str(tmp / "cal-1m.jsonl"), "--network", str(net), "--truth", str(truth), "--out",
                  str(out))
    assert missing.returncode == 3 and f"{truth}: runs: an entry with run = 'cal-1m.jsonl'" in missing.stderr


def test_figures_colour_each_node_alike_and_curves_have_y_equals_x(tmp_path: Path) -> None:
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from uwb2mav import plots, report

    seen: dict[str, list] = {}
    real_save = report._save

    def keep(fig, path, plt_):  # noqa: ANN001
        seen[Path(path).stem] = [(ln.get_label(), ln.get_color(), ln.get_linestyle(), ln.get_linewidth())
                                 for ax in fig.axes for ln in ax.get_lines()]
        return real_save(fig, path, plt_)

    rng = np.random.default_rng(1)
    truth = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0], [3.0, 3.0]])
    t = np.arange(50) * 0.1
    results = []
    for variant in ("calibrated", "uncalibrated"):
        pos = truth[None] + rng.normal(0, 0.03, (50, 4, 2))
        r = report.RunResult("Square", variant, t, pos, truth)
        r.score(np.full(4, 0.02))
        results.append(r)
    report._save = keep
    try:
        report.draw_figures(results, tmp_path)
    finally:
        report._save = real_save
    from matplotlib.colors import to_hex

    cdf = {label: to_hex(colour) for label, colour, *_ in seen["square-cdf"]}
    for k in (1, 2, 3):
        assert cdf[f"node {k} (calibrated)"] == cdf[f"node {k} (uncalibrated)"] == to_hex(report.node_colour(k))
    x_lines = {label: (to_hex(c), ls, lw) for label, c, ls, lw in seen["square-x"] if label.startswith("node")}
    assert len({v[1] for v in x_lines.values()}) == 4  # nodes 0 and 2 (same x) told apart by line style
    assert x_lines["node 0"][2] > x_lines["node 2"][2]  # and the one underneath drawn wider
    positions = {label: to_hex(c) for label, c, *_ in seen["square-positions"]}
    assert positions["node 3 estimates"] == to_hex(report.node_colour(3))
    plt.close("all")
    captured: dict = {}
    real_savefig = plt.Figure.savefig

    def grab(fig, *a, **kw):  # noqa: ANN001, ANN002, ANN003
        captured["lines"] = [(ln.get_label(), list(ln.get_xdata()), list(ln.get_ydata())) for ln in fig.axes[0].lines]
        return real_savefig(fig, *a, **kw)

    plt.Figure.savefig = grab
    try:
        plots.calibration_curves({"pair": ([1.0, 2.0, 3.0], [1.2, 2.2, 3.2], 1.0, 0.2)}, tmp_path / "c.png")
    finally:
        plt.Figure.savefig = real_savefig
    identity = next(ln for ln in captured["lines"] if ln[0].startswith("y = x"))
    assert identity[1] == identity[2] and min(identity[1]) <= 1.0 and max(identity[1]) >= 3.2
