from __future__ import annotations

import subprocess

from .conftest import uwb2mav_cmd


def test_hover_demo_prints_the_summary() -> None:
    proc = subprocess.run(uwb2mav_cmd("demo", "--duration", "4", "--quiet", "--hover"), capture_output=True,
                          text=True, timeout=90)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "summary: 4 ardupilot vehicles" in out
    rows = [line.split() for line in out.splitlines() if line.split()[:1] in (["1"], ["2"], ["3"])]
    assert len(rows) == 3
    for row in rows:
        rmse, bound, sent, fused = float(row[1]), float(row[2]), int(row[3]), int(row[4])
        assert rmse < 2.5 * bound and sent >= 30 and fused >= 0.9 * sent


def test_demo_px4_five_vehicles_hover() -> None:
    proc = subprocess.run(uwb2mav_cmd("demo", "--duration", "3", "--quiet", "--vehicles", "5", "--flavour", "px4",
                                      "--hover"), capture_output=True, text=True, timeout=90)
    assert proc.returncode == 0, proc.stderr
    assert "summary: 5 px4 vehicles" in proc.stdout


def test_demo_flies_square_rectangle_square() -> None:
    proc = subprocess.run(uwb2mav_cmd("demo", "--quiet"), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert "flight: done" in out and "mission complete" in out
    moves = [line for line in out.splitlines() if "moving to" in line]
    assert [m.split("moving to ")[1].split(":")[0] for m in moves] == ["square", "rectangle", "square"]
    assert all("phase synchronisation" in m for m in moves)
