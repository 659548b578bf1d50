"""``uwb2mav record`` and ``inspect`` against emulated gatttool tags, through real pygatt."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from uwb2mav.commands.inspect import decode_recording, recording_network
from uwb2mav.io.recording import RecordingReader
from uwb2mav.network import save_network

from .conftest import assert_undisturbed, two_tag_network, uwb2mav_cmd

TRUTH = np.array([[0.0, 0.0], [4.0, 0.0], [1.0, 3.0], [3.5, 2.5]])


def _write_network(tmp: Path) -> Path:
    return save_network(two_tag_network(), tmp / "net.toml")


def _record(tmp: Path, env: dict[str, str], notifications: int, *extra: str) -> subprocess.CompletedProcess:
    """Run ``record`` until the recording holds ``notifications`` (180 s deadline), then stop it with SIGTERM."""
    out = tmp / "session.jsonl"
    proc = subprocess.Popen(
        uwb2mav_cmd("record", "--network", str(_write_network(tmp)), "--out", str(out),
                    "--stall-timeout", "0.5", *extra),
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline = time.monotonic() + 180
        while not out.exists() or out.read_text().count("\n") < notifications + 1:
            assert time.monotonic() < deadline and proc.poll() is None, f"recorded too few: {proc.poll()}"
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)


def _pair_means(path: Path) -> tuple[dict, dict]:
    reader = RecordingReader(path)
    net = recording_network(reader, None)
    decoder, ranges = decode_recording(reader, net)
    by_pair: dict[tuple[int, int], list[float]] = defaultdict(list)
    for r in ranges:
        by_pair[net.edge(r.tag, r.anchor)].append(r.distance_m)
    return decoder.stats, {k: np.asarray(v) for k, v in by_pair.items()}


def test_record_two_tags_matches_truth(tmp_path: Path, emulated_ble) -> None:
    emulated_ble.scenario(two_tag_network(), TRUTH, seed=7, errors={"sigma_m": 0.03})
    proc = _record(tmp_path, emulated_ble.env, 2 * 25)
    assert proc.returncode == 0, proc.stderr
    stats, by_pair = _pair_means(tmp_path / "session.jsonl")
    assert set(by_pair) == {(0, 2), (1, 2), (0, 3), (1, 3)}
    for (i, j), values in by_pair.items():
        true = np.linalg.norm(TRUTH[i] - TRUTH[j])
        assert values.size >= 15
        # mean within 4 standard errors of the 3 cm noise (plus half a 4.69 mm step); spread near sigma
        assert abs(values.mean() - true) < 4 * 0.03 / np.sqrt(values.size) + 0.0025
        assert 0.015 < values.std() < 0.05
    for s in stats.values():
        assert s.decode_errors == 0
        assert 9.0 < s.rate_hz < 11.0


def test_dropped_connection_is_reconnected_and_gap_shows(tmp_path: Path, emulated_ble) -> None:
    emulated_ble.scenario(two_tag_network(), TRUTH, seed=2, connect_delay_s=0.3,
                          faults={"D0:00:00:00:00:03": {"drop_after_s": 1.0}})
    proc = _record(tmp_path, emulated_ble.env, 2 * 45)
    assert proc.returncode == 0, proc.stderr
    assert "1 reconnects" in proc.stdout
    stats, _ = _pair_means(tmp_path / "session.jsonl")
    dropped, steady = stats["D0:00:00:00:00:03"], stats["D0:00:00:00:00:02"]
    # the drop is seen at once (GLib's warning), so the gap is one period plus a 0.3 s connect, not a watchdog wait
    assert len(dropped.gaps) == 1 and 0.3 < dropped.gaps[0][1] < 3.0
    assert dropped.last_t - dropped.gaps[0][0] - dropped.gaps[0][1] > 0.5  # streaming again after the gap
    assert_undisturbed(steady, 0.5)
    shown = subprocess.run(uwb2mav_cmd("inspect", str(tmp_path / "session.jsonl")),
                           capture_output=True, text=True, env=emulated_ble.env, timeout=180)
    assert shown.returncode == 0, shown.stderr
    row = next(line for line in shown.stdout.splitlines() if line.startswith("D0:00:00:00:00:03"))
    assert row.split()[4] == "1"  # gaps column


def test_stalled_stream_is_resubscribed(tmp_path: Path, emulated_ble) -> None:
    emulated_ble.scenario(two_tag_network(), TRUTH, seed=4, faults={"D0:00:00:00:00:02": {"stall_after_s": 1.0}})
    proc = _record(tmp_path, emulated_ble.env, 2 * 40)
    assert proc.returncode == 0, proc.stderr
    stats, _ = _pair_means(tmp_path / "session.jsonl")
    stalled = stats["D0:00:00:00:00:02"]
    assert len(stalled.gaps) == 1 and 0.4 < stalled.gaps[0][1] < 1.5
    assert "0 reconnects" in next(line for line in proc.stdout.splitlines() if "D0:00:00:00:00:02" in line)


def test_sigkill_leaves_a_readable_recording(tmp_path: Path, emulated_ble) -> None:
    emulated_ble.scenario(two_tag_network(), TRUTH, seed=5)
    out = tmp_path / "session.jsonl"
    proc = subprocess.Popen(uwb2mav_cmd("record", "--network", str(_write_network(tmp_path)), "--out", str(out),
                                        "--quiet"), env=emulated_ble.env, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (not out.exists() or out.read_text().count("\n") < 25):
            time.sleep(0.1)
        lines_before = out.read_text().count("\n")
        assert lines_before >= 25
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    reader = RecordingReader(out)
    notes = list(reader)
    assert len(notes) >= lines_before - 1
    assert reader.bad_lines == 0


def test_sigterm_stops_cleanly(tmp_path: Path, emulated_ble) -> None:
    emulated_ble.scenario(two_tag_network(), TRUTH, seed=6)
    out = tmp_path / "session.jsonl"
    proc = subprocess.Popen(uwb2mav_cmd("record", "--network", str(_write_network(tmp_path)), "--out", str(out),
                                        "--quiet"), env=emulated_ble.env, stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and (not out.exists() or out.read_text().count("\n") < 10):
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    stdout, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0
    assert "recorded" in stdout
    reader = RecordingReader(out)
    assert len(list(reader)) >= 9 and not reader.torn_tail


@pytest.mark.parametrize("cmd", ["scan", "record", "inspect", "demo"])
def test_help_shows_an_example(cmd: str) -> None:
    proc = subprocess.run(uwb2mav_cmd(cmd, "--help"), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0
    assert "example:\n  uwb2mav " + cmd in proc.stdout


def test_scan_reads_known_devices(tmp_path: Path, emulated_ble) -> None:
    emulated_ble.scenario(two_tag_network(), TRUTH)
    proc = subprocess.run(uwb2mav_cmd("scan", "--network", str(_write_network(tmp_path)), "--timeout", "3"),
                          capture_output=True, text=True, env=emulated_ble.env, timeout=240)
    assert proc.returncode == 0, proc.stderr
    assert "D0:00:00:00:00:02" in proc.stdout
    assert "tag, UWB active, location engine on" in proc.stdout
    assert "distances" in proc.stdout and "10.0 Hz moving" in proc.stdout
    assert "0x0b03" in proc.stdout


def test_position_mode_shows_in_record_and_inspect(tmp_path: Path, emulated_ble) -> None:
    emulated_ble.scenario(two_tag_network(), TRUTH, seed=8, mode=0)
    proc = _record(tmp_path, emulated_ble.env, 2 * 12)
    assert proc.returncode == 0, proc.stderr
    assert "--set-mode distances" in proc.stderr  # the acquisition's warning, once per tag
    assert proc.stderr.count("Location Data Mode 0") == 2
    line = next(x for x in proc.stdout.splitlines() if x.startswith("  D0:00:00:00:00:02: "))
    assert int(line.split(" empty, ")[1].split()[0]) >= 10  # the position-only count
    assert "run with --set-mode distances" in proc.stdout
    shown = subprocess.run(uwb2mav_cmd("inspect", str(tmp_path / "session.jsonl")),
                           capture_output=True, text=True, env=emulated_ble.env, timeout=180)
    row = next(x for x in shown.stdout.splitlines() if x.startswith("D0:00:00:00:00:03"))
    assert int(row.split()[-1]) >= 10 and int(row.split()[-2]) == 0  # pos-only, empty
    assert "record with --set-mode distances" in shown.stdout
