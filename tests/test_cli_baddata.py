"""One bad-data policy for range logs and recordings, through the CLI on files in a temp dir:
skip, count per reason, report once with the line number (at most 200 characters of it),
``--strict`` fatal, bounded line length, gzip read transparently."""

from __future__ import annotations

import gzip
import json
import math
import re
from pathlib import Path

import numpy as np

from sitl.dwm_network import ErrorModel
from sitl.scenarios import record_simulation
from sitl.vehicle import free_udp_ports
from uwb2mav.network import load_network

from .cli_util import ANCHOR0, ANCHOR1, EXAMPLES, TAG0, TAG2, cli, error_line, good_rows, range_log, write_bridge

SQUARE = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0], [3.0, 3.0]])

BAD_ROWS = {
    # reason counted -> rows that must land in it
    "not a number": ["1.001,0x1a01,0x1b00,abc,100"],
    "bad distance": [f"1.002,0x1a01,0x1b00,{d},100" for d in ("nan", "inf", "-3.0", "0.0", "1e6")],
    "unknown address": ["1.003,0x9999,0x1b00,3.0,100"],
    "tag and anchor on one node": [f"1.004,0x{TAG0:04x},0x{ANCHOR0:04x},0.05,100"],
    "time went backwards": [f"0.5,0x{TAG2:04x},0x{ANCHOR1:04x},4.2,100"],
    "time not finite": [f"nan,0x{TAG2:04x},0x{ANCHOR1:04x},4.2,100"],
    "wrong field count": ["1.005,0x1a01,0x1b00,3.0"],
}


def _bad_log(tmp: Path) -> Path:
    rows = good_rows(10)
    for bad in BAD_ROWS.values():
        rows += bad
    rows += good_rows(10, t0=1.1)
    path = range_log(tmp / "ranges.csv", rows)
    with path.open("ab") as fh:
        fh.write(b"1.05,0x1a01,0x1b00,3.0,\xff\xfe100\n")  # invalid UTF-8
        fh.write(b"1.06," + b"9" * 5000 + b",0x1b00,3.0,100\n")  # longer than --max-line-bytes 1024
        fh.write("\n".join(good_rows(10, t0=2.2)).encode() + b"\n")
    return path


def _run_csv(tmp: Path, log: Path, *extra: str) -> tuple:
    cfg = write_bridge(tmp, "ble://gatttool")
    port = free_udp_ports(1)[0]
    pos = tmp / "positions.csv"
    proc = cli("run", "--config", str(cfg), "--source", f"csv://{log}", "--link", f"1=udpout:127.0.0.1:{port}",
               "--positions-out", str(pos), "--max-line-bytes", "1024", *extra)
    return proc, pos


def test_csv_bad_rows_are_skipped_counted_and_reported_once(tmp_path: Path) -> None:
    log = _bad_log(tmp_path)
    proc, pos = _run_csv(tmp_path, log)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    _check_warnings(proc.stderr, log)
    summary = next(ln for ln in proc.stdout.splitlines() if "bad records skipped" in ln)
    counts = {reason: len(rows) for reason, rows in BAD_ROWS.items()}
    counts.update({"invalid UTF-8": 1, "line too long": 1})
    assert f"{sum(counts.values())} bad records skipped" in summary
    for reason, n in counts.items():
        assert re.search(rf"\b{n} {re.escape(reason)} \(first at line \d+\)", summary), (reason, summary)
    # every solved position near the truth: no 1e6 m range was solved, no zero range pulled a node
    rows = [r.split(",") for r in pos.read_text().splitlines()[1:]]
    assert len(rows) >= 4 * 20
    for r in rows:
        if int(r[7]) == 0:
            k = int(r[1])
            assert math.hypot(float(r[2]) - SQUARE[k, 0], float(r[3]) - SQUARE[k, 1]) < 0.05, r


def _check_warnings(stderr: str, log: Path) -> None:
    """One warning per reason, with the line number and at most 200 characters of the line."""
    warnings = [ln for ln in stderr.splitlines() if "ranges.csv:" in ln and "skipped" in ln]
    reasons = [re.search(r"ranges\.csv:\d+: ([^:]+):", ln).group(1) for ln in warnings]
    assert sorted(reasons) == sorted([*BAD_ROWS, "invalid UTF-8", "line too long"])  # once per reason
    assert all(len(ln) < 200 + 400 for ln in warnings)
    long_line = next(ln for ln in warnings if "line too long" in ln)
    assert "(this one has 5021)" in long_line and "9" * 201 not in long_line
    bad_distance = next(ln for ln in warnings if "bad distance" in ln)
    line_no = int(re.search(r"ranges\.csv:(\d+):", bad_distance).group(1))
    assert log.read_text(errors="replace").splitlines()[line_no - 1] == BAD_ROWS["bad distance"][0]


def test_csv_strict_makes_the_first_bad_row_fatal(tmp_path: Path) -> None:
    log = _bad_log(tmp_path)
    proc, _ = _run_csv(tmp_path, log, "--strict")
    assert proc.returncode == 3
    line = error_line(proc)
    first_bad = len(good_rows(10)) + 2
    assert f"ranges.csv:{first_bad}: not a number" in line and "--strict" in line


def test_csv_gzip_reads_like_the_plain_file(tmp_path: Path) -> None:
    plain = range_log(tmp_path / "r.csv", good_rows(30))
    packed = tmp_path / "r.csv.gz"
    packed.write_bytes(gzip.compress(plain.read_bytes()))
    outputs = []
    for log in (plain, packed):
        proc, pos = _run_csv(tmp_path, log, "--force")
        assert proc.returncode == 0, proc.stderr
        outputs.append(pos.read_text())
    assert outputs[0] == outputs[1] and outputs[0].count("\n") > 4 * 25


def _recording(tmp: Path) -> Path:
    net = load_network(EXAMPLES / "paper-square.toml")
    return record_simulation(tmp / "s.jsonl", net, SQUARE, ErrorModel(), seed=2, duration_s=3.0)


def test_recording_bad_lines_are_counted_and_gzip_replays(tmp_path: Path) -> None:
    rec = _recording(tmp_path)
    lines = rec.read_bytes().splitlines(keepends=True)
    good = json.loads(lines[5])
    nan_time = json.dumps({**good, "t_mono": float("nan")}).replace("NaN", "NaN").encode() + b"\n"
    backwards = json.dumps({**good, "t_mono": good["t_mono"] - 100.0}).encode() + b"\n"
    broken = [lines[0], b'{"t_wall": 1, "t_mono": \xff\xfe}\n', *lines[1:20], nan_time, *lines[20:40], backwards,
              b"x" * 100_000 + b"\n", *lines[40:]]
    bad = tmp_path / "bad.jsonl.gz"
    bad.write_bytes(gzip.compress(b"".join(broken)))
    cfg = write_bridge(tmp_path, "ble://gatttool", vehicles=(0, 1))
    proc = cli("replay", str(bad), "--config", str(cfg), "--speed", "max", "-q")
    assert proc.returncode == 0, proc.stderr
    summary = next(ln for ln in proc.stdout.splitlines() if "bad records skipped" in ln)
    assert "4 bad records skipped" in summary
    for reason in ("invalid UTF-8 (first at line 2)", "time not finite", "time went backwards", "line too long"):
        assert reason in summary, summary
    frames = int(re.search(r"(\d+) frames", proc.stdout).group(1))
    assert frames >= 25  # everything around the bad lines was used
    strict = cli("replay", str(bad), "--config", str(cfg), "--speed", "max", "--strict")
    assert strict.returncode == 3
    assert "bad.jsonl.gz:2: invalid UTF-8" in error_line(strict)
