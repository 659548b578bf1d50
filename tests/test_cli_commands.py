"""What a new user meets at the command line: every option explains itself, an overwrite needs
--force wherever the help says so, a range log given to replay says how to replay it, and a scan
that reaches no device exits with the runtime-failure code, not the internal-error one."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from uwb2mav import cli
from uwb2mav.errors import RuntimeFailure
from uwb2mav.network import load_network_dict

from .cli_util import EXAMPLES, error_line, good_rows, range_log, write_bridge
from .cli_util import cli as run_cli
from .conftest import tag_network, tag_positions


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    return cli.build_parser()._subparsers._group_actions[0].choices  # type: ignore[union-attr]


def test_every_option_and_argument_has_help() -> None:
    missing = []
    for name, parser in _subparsers().items():
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction) or action.help == argparse.SUPPRESS:
                continue
            label = action.option_strings[-1] if action.option_strings else action.dest
            if not action.help:
                missing.append(f"{name} {label}")
    assert not missing, f"options without help: {missing}"


def test_run_positions_out_is_kept_without_force(tmp_path: Path) -> None:
    cfg = write_bridge(tmp_path, f"csv://{range_log(tmp_path / 'r.csv', good_rows(5))}?speed=max", vehicles=(0,))
    pos = tmp_path / "p.csv"
    pos.write_text("the positions of an earlier flight\n")
    refused = run_cli("run", "--config", str(cfg), "--positions-out", str(pos))
    assert refused.returncode == 2 and "--positions-out" in error_line(refused) and "--force" in error_line(refused)
    assert pos.read_text() == "the positions of an earlier flight\n"
    forced = run_cli("run", "--config", str(cfg), "--positions-out", str(pos), "--force", "-q")
    assert forced.returncode == 0, forced.stderr
    assert pos.read_text().startswith("t,node,x,y,cov_xx,cov_xy,cov_yy,flags\n")


@pytest.mark.parametrize("name", ["ranges.csv", "ranges.csv.gz"])
def test_replay_of_a_range_log_says_how_to_replay_it(tmp_path: Path, name: str) -> None:
    log = tmp_path / name
    log.write_text("t,tag,anchor,distance_m,quality\n")
    proc = run_cli("replay", str(log), "--config", str(EXAMPLES / "bridge-demo.toml"))
    line = error_line(proc)
    assert proc.returncode == 2
    assert "recordings (.jsonl)" in line and f"--source 'csv://{log}?speed=max'" in line and "uwb2mav run" in line


def test_scan_that_reads_no_device_is_a_runtime_failure(capsys: pytest.CaptureFixture[str]) -> None:
    """The network names a tag that is not there; bumble's real stack times the connect out."""
    from sitl.bumble_source import BumbleWorld
    from sitl.dwm_network import static_positions
    from uwb2mav.commands.scan import scan_devices

    present = tag_network(1)
    data = present.to_dict()
    data["nodes"][2]["devices"][0]["ble_address"] = "D0:00:00:00:02:00"  # not advertised by the world
    absent = load_network_dict(data, "absent.toml")
    world = BumbleWorld(present, static_positions(np.asarray(tag_positions(1))))
    try:
        assert scan_devices(world.adapter, present, 1.0) == 0
        with pytest.raises(RuntimeFailure, match="the device could not be read"):
            scan_devices(world.adapter, absent, 1.0)
    finally:
        world.close()
    out = capsys.readouterr().out
    assert "D0:00:00:00:02:00  node 2 tag 0x0b00: " in out and "tag, UWB active" in out
    assert cli.exit_code(RuntimeFailure("x")) == cli.EXIT_RUNTIME == 4


def test_output_into_a_closed_pipe_is_not_an_error() -> None:
    """``uwb2mav inspect s.jsonl | head -1``: the reader leaves early; no traceback, no error line."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "uwb2mav.cli", "inspect", str(EXAMPLES / "demo-session.jsonl")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # before the command writes anything
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == 0, err
    assert "Traceback" not in err and "error" not in err.lower(), err


def test_report_of_a_node_never_published_shows_nan_without_a_warning(tmp_path: Path) -> None:
    """Node 3 flagged on every frame (as the uncalibrated real RTLS data with the default sigma): its
    RMSE is NaN in the table and its frames are counted as withheld; numpy's empty-mean warning is
    not passed on to the user."""
    truth = {0: (0.0, 0.0), 1: (3.0, 0.0), 2: (0.0, 3.0), 3: (3.0, 3.0)}
    rows = ["t,node,x,y,cov_xx,cov_xy,cov_yy,flags"]
    for f in range(10):
        for node, (x, y) in truth.items():
            flags = 16 if node == 3 else 0  # INCONSISTENT
            rows.append(f"{0.1 * f:.1f},{node},{x + 0.01:.3f},{y:.3f},1e-4,0,1e-4,{flags}")
    (tmp_path / "square.csv").write_text("\n".join(rows) + "\n")
    proc = run_cli("report", str(tmp_path / "square.csv"), "--network", str(EXAMPLES / "paper-square.toml"),
                   "--truth", str(EXAMPLES / "paper-truth.toml"), "--out", str(tmp_path / "rep"))
    assert proc.returncode == 0, proc.stderr
    assert "Warning" not in proc.stderr, proc.stderr
    row = next(ln for ln in proc.stdout.splitlines() if ln.startswith("| Square |"))
    cells = [c.strip() for c in row.split("|")]
    assert cells[5].startswith("nan") and cells[2].startswith("0.010")  # node 0: the 1 cm put in
    assert "10 / 10 (INCONSISTENT 10)" in proc.stdout


def test_replay_with_another_network_names_the_tags_it_dropped() -> None:
    """The paper-square recording replayed with the RTLS config: none of its tags is in that network."""
    proc = run_cli("replay", str(EXAMPLES / "demo-session.jsonl"), "--config", str(EXAMPLES / "bridge-rtls.toml"),
                   "--speed", "max", "-q")
    assert proc.returncode == 0, proc.stderr
    assert "0 frames" in proc.stdout
    for tag, count in (("C4:0B:3A:1D:00:01", 200), ("C4:0B:3A:1D:00:02", 199), ("C4:0B:3A:1D:00:03", 199)):
        assert f"{tag}: {count} notifications from a tag not in {EXAMPLES / 'rtls-4-anchors.toml'}" in proc.stdout
    assert "another network file" in proc.stdout
    same = run_cli("replay", str(EXAMPLES / "demo-session.jsonl"), "--config", str(EXAMPLES / "bridge-demo.toml"),
                   "--speed", "max", "-q")
    assert same.returncode == 0 and "not in" not in same.stdout and "199 frames" in same.stdout


def test_record_set_mode_on_a_source_that_cannot_take_it_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "s.jsonl"
    proc = run_cli("record", "--network", str(EXAMPLES / "paper-square.toml"), "--out", str(out), "--source",
                   "sim://square?speed=max&duration=1", "--set-mode", "distances")
    assert proc.returncode == 2 and "--set-mode" in error_line(proc) and "not a ble:// source" in error_line(proc)
    assert not out.exists()


@pytest.mark.parametrize(("vehicles", "expected"), [("2", "--vehicles 2: at least 3"),
                                                    ("5", "--vehicles 5: the built-in mission flies four")])
def test_demo_refuses_what_it_cannot_fly_in_the_usual_error_form(vehicles: str, expected: str) -> None:
    proc = run_cli("demo", "--vehicles", vehicles, "--quiet")
    assert proc.returncode == 2
    assert error_line(proc).startswith(f"uwb2mav demo: error: {expected}")


def test_mission_error_names_only_what_it_knows() -> None:
    from uwb2mav.errors import MissionError

    assert str(MissionError("no answer", None, "ready")) == "step 'ready': no answer"
    assert str(MissionError("no answer", 2, "ready")) == "vehicle 2, step 'ready': no answer"
    assert str(MissionError("no answer", 2)) == "vehicle 2: no answer"
    assert str(MissionError("no answer")) == "no answer"
