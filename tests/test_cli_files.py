"""Every bad input file or argument gets one line naming the file (or option), the line or key, the
value and what was expected, with the documented exit code, and never a traceback.

The corpus runs the real command line, several at a time, on files written to a temp dir.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from .cli_util import EXAMPLES, cli, error_line, good_rows, range_log, write_bridge, write_network

NET_TEXT = (EXAMPLES / "paper-square.toml").read_text()
HEADER = 'format = "uwb2mav-network"\nversion = 1\n'


@dataclass
class Case:
    name: str
    args: list[str]
    code: int
    expect: list[str]
    """Fragments the error line must hold."""
    cwd: Path | None = None
    env: dict[str, str] | None = None


def _net(tmp: Path, name: str, text: str) -> str:
    path = tmp / name
    path.write_text(text)
    return str(path)


def _bridge_text(tmp: Path, body: str, header: bool = True) -> str:
    net = write_network(tmp)
    lines = ['format = "uwb2mav-bridge"', "version = 1"] if header else []
    return "\n".join([*lines, f'network = "{net}"', 'source = "sim://square"', body]) + "\n"


def _cfg(tmp: Path, name: str, body: str, header: bool = True) -> str:
    path = tmp / name
    path.write_text(_bridge_text(tmp, body, header))
    return str(path)


def corpus(tmp: Path) -> list[Case]:
    net = str(write_network(tmp))
    out = str(tmp / "out.jsonl")
    rec = ["record", "--network"]
    cases: list[Case] = []

    def add(name: str, args: list[str], code: int, *expect: str, **kw: object) -> None:
        cases.append(Case(name, args, code, list(expect), **kw))  # type: ignore[arg-type]

    # network files
    add("network missing", [*rec, str(tmp / "nope.toml"), "--out", out], 3, "nope.toml", "no such file")
    (tmp / "netdir").mkdir()
    add("network is a directory", [*rec, str(tmp / "netdir"), "--out", out], 3, "netdir", "not a directory")
    (tmp / "binary.toml").write_bytes(b"format = 1\n\x89PNG\r\n\x1a\n\xff\xfe\x00")
    add("network binary", [*rec, str(tmp / "binary.toml"), "--out", out], 3, "binary.toml", "line 2", "UTF-8")
    add("network syntax", [*rec, _net(tmp, "syntax.toml", "nodes = ["), "--out", out], 3, "syntax.toml", "valid TOML")
    add("network no format", [*rec, _net(tmp, "nofmt.toml", NET_TEXT.replace('format = "uwb2mav-network"\n', "")),
                              "--out", out], 3, "nofmt.toml", "format", 'add the line  format = "uwb2mav-network"')
    add("network no version", [*rec, _net(tmp, "nover.toml", NET_TEXT.replace("version = 1\n", "")), "--out", out],
        3, "nover.toml", "version", "add the line  version = 1")
    add("network wrong format", [*rec, _net(tmp, "wrongfmt.toml", NET_TEXT.replace("uwb2mav-network", "uwb2mav-net")),
                                 "--out", out], 3, "wrongfmt.toml", "format", "'uwb2mav-net'")
    add("network version 9", [*rec, _net(tmp, "v9.toml", NET_TEXT.replace("version = 1", "version = 9")),
                              "--out", out], 3, "v9.toml", "version", "got 9")
    add("network unknown key", [*rec, _net(tmp, "unk.toml", NET_TEXT.replace("[gauge]", "colour = 1\n[gauge]")),
                                "--out", out], 3, "unk.toml", "colour", "no such key")
    add("network duplicate address", [*rec, _net(tmp, "dup.toml", NET_TEXT.replace("0x1b00", "0x1a00")),
                                      "--out", out], 3, "dup.toml", "uwb_address", "0x1a00")
    # bridge configs
    v = '[[vehicles]]\nnode = {n}\nlink = "{link}"\n'
    link_a, link_b = "udpout:127.0.0.1:39001", "udpout:127.0.0.1:39002"
    two = v.format(n=0, link=link_a) + v.format(n=1, link=link_b)
    add("bridge no format", ["run", "--config", _cfg(tmp, "b-nofmt.toml", two, header=False)], 3, "b-nofmt.toml",
        'add the line  format = "uwb2mav-bridge"')
    add("bridge no version", ["run", "--config", _cfg(tmp, "b-nover.toml", 'format = "uwb2mav-bridge"\n' + two,
                                                      header=False)], 3, "version", "add the line  version = 1")
    add("two vehicles one link", ["run", "--config", _cfg(tmp, "b-link.toml", v.format(n=0, link=link_a)
                                                          + v.format(n=1, link=link_a))], 3,
        "b-link.toml", "vehicles[1].link", "one vehicle or ground station per link", link_a)
    add("two vehicles one system id", ["run", "--config", _cfg(tmp, "b-sysid.toml", two.replace(
        "node = 1\n", "node = 1\nsystem_id = 1\n"))], 3, "vehicles[1].system_id", "unique", "1")
    add("bridge system id of a vehicle", ["run", "--config", _cfg(tmp, "b-own.toml", "[mavlink]\nsystem_id = 2\n"
                                                                  + two)], 3, "vehicles[1].system_id",
        "the bridge's own")
    add("no vehicles", ["run", "--config", _cfg(tmp, "b-none.toml", "")], 3, "b-none.toml", "at least one")
    add("link without scheme", ["run", "--config", _cfg(tmp, "b-noscheme.toml", v.format(n=0, link="127.0.0.1:15051"))],
        3, "vehicles[0].link", "explicit link", "'127.0.0.1:15051'")
    add("link bad port", ["run", "--config", _cfg(tmp, "b-port.toml", v.format(n=0, link="udpout:127.0.0.1:99999"))],
        3, "vehicles[0].link", "port 1..65535")
    add("serial bad baud", ["run", "--config", _cfg(tmp, "b-baud.toml", v.format(n=0, link="/dev/ttyUSB0,fast"))],
        3, "vehicles[0].link", "baud rate")
    good_cfg = _cfg(tmp, "good.toml", v.format(n=0, link=link_a))
    add("--link without =", ["run", "--config", good_cfg, "--link", "udpout:127.0.0.1:1"], 2, "--link", "NODE=SPEC")
    add("--link unknown node", ["run", "--config", good_cfg, "--link", "7=udpout:127.0.0.1:39003"], 2,
        "--link 7=udpout:127.0.0.1:39003", "node", "0..3")
    add("--link no scheme", ["run", "--config", good_cfg, "--link", "1=localhost:39004"], 2, "--link 1=localhost",
        "explicit link")
    add("--gcs on a vehicle's link", ["run", "--config", good_cfg, "--gcs", link_a], 2, "--gcs", "per link")
    add("--source unknown scheme", ["run", "--config", good_cfg, "--source", "foo://x"], 2, "--source", "foo://",
        "ble://")
    add("--source csv without path", ["run", "--config", good_cfg, "--source", "csv://"], 2, "--source",
        "a file name after csv://")
    add("--source csv speed nan", ["run", "--config", good_cfg, "--source", f"csv://{tmp}/r.csv?speed=nan"], 2,
        "speed", "finite positive")
    add("--baudrate too small", ["run", "--config", good_cfg, "--baudrate", "12"], 2, "--baudrate", "1200")
    add("run --duration nan", ["run", "--config", good_cfg, "--duration", "nan"], 2, "--duration", "seconds")
    (tmp / "home").mkdir()
    add("run without a config anywhere", ["run"], 2, "no --config given", "bridge.toml", cwd=tmp / "home",
        env={"HOME": str(tmp / "home"), "XDG_CONFIG_HOME": str(tmp / "home" / ".config")})
    add("signing key missing", ["run", "--config", _cfg(tmp, "b-key.toml", '[mavlink]\nsigning_key = "nokey"\n'
                                                        + v.format(n=0, link=link_a))], 3, "nokey")
    # data files
    add("csv is a directory", ["run", "--config", good_cfg, "--source", f"csv://{tmp / 'netdir'}"], 3, "netdir",
        "directory")
    (tmp / "header.csv").write_text("time,a,b\n1,2,3\n")
    add("csv bad header", ["run", "--config", good_cfg, "--source", f"csv://{tmp / 'header.csv'}"], 3,
        "header.csv:1", "t,tag,anchor,distance_m,quality", "'time,a,b'")
    add("csv missing", ["run", "--config", good_cfg, "--source", f"csv://{tmp / 'gone.csv'}"], 3, "gone.csv",
        "no such range log")
    (tmp / "hello.jsonl").write_text("hello\n")
    add("recording not JSON", ["replay", str(tmp / "hello.jsonl"), "--config", good_cfg], 3, "hello.jsonl:1",
        "JSON header", "'hello'")
    (tmp / "empty.jsonl").write_text("")
    add("recording empty", ["replay", str(tmp / "empty.jsonl"), "--config", good_cfg], 3, "empty.jsonl:1", "empty")
    (tmp / "bin.jsonl").write_bytes(b"\xff\xd8\xff\xe0" * 50)
    add("recording binary", ["replay", str(tmp / "bin.jsonl"), "--config", good_cfg], 3, "bin.jsonl:1", "UTF-8")
    (tmp / "v2.jsonl").write_text('{"format": "uwb2mav-recording", "version": 2}\n')
    add("recording version 2", ["replay", str(tmp / "v2.jsonl"), "--config", good_cfg], 3, "v2.jsonl:1",
        "version", "got 2")
    (tmp / "broken.gz").write_bytes(b"\x1f\x8b\x08\x00garbage")
    add("recording broken gzip", ["replay", str(tmp / "broken.gz"), "--config", good_cfg], 3, "broken.gz")
    mission = (EXAMPLES / "demo-mission.toml").read_text().replace('format = "uwb2mav-mission"\n', "")
    add("mission no format", ["run", "--config", good_cfg, "--mission", _net(tmp, "m.toml", mission)], 3,
        "m.toml", 'add the line  format = "uwb2mav-mission"')
    cal = (EXAMPLES / "paper-calibration.toml").read_text().replace("version = 1\n", "")
    _net(tmp, "cal.toml", cal)
    add("calibration no version", ["run", "--config", _cfg(tmp, "b-cal.toml", 'calibration = "cal.toml"\n'
                                                           + v.format(n=0, link=link_a))], 3, "cal.toml",
        "add the line  version = 1")
    ref = _net(tmp, "ref.toml", (EXAMPLES / "paper-reference.toml").read_text().replace(
        'format = "uwb2mav-reference"\n', ""))
    add("reference no format", ["calibrate", "--network", net, "--reference", ref, str(tmp / "hello.jsonl"),
                                "--out", str(tmp / "c.toml")], 3, "ref.toml", 'format = "uwb2mav-reference"')
    truth = _net(tmp, "truth.toml", (EXAMPLES / "paper-truth.toml").read_text().replace("version = 1\n", ""))
    runs = range_log(tmp / "square.csv", good_rows(2))
    add("truth no version", ["report", str(runs), "--network", net, "--truth", truth, "--out", str(tmp / "rep")], 3,
        "truth.toml", "add the line  version = 1")
    # arguments
    existing = tmp / "exists.jsonl"
    existing.write_text("keep me\n")
    add("record --out exists", [*rec, net, "--out", str(existing)], 2, "--out", "exists", "--force")
    add("record --out in a missing directory", [*rec, net, "--out", str(tmp / "no" / "dir" / "s.jsonl")], 2,
        "--out", "does not exist")
    add("record --out a directory", [*rec, net, "--out", str(tmp / "netdir")], 2, "--out", "directory")
    for value in ("-5", "0", "nan", "inf"):
        add(f"record --duration {value}", [*rec, net, "--out", out, "--duration", value], 2, "--duration",
            f"'{value}'")
    add("record --stall-timeout 0", [*rec, net, "--out", out, "--stall-timeout", "0"], 2, "--stall-timeout")
    for value in ("nan", "inf", "0"):
        add(f"replay --speed {value}", ["replay", str(tmp / "hello.jsonl"), "--config", good_cfg, "--speed", value],
            2, "--speed", "finite positive")
    add("monitor --duration -1", ["monitor", "--duration", "-1"], 2, "--duration")
    add("monitor --link without scheme", ["monitor", "--link", "foo"], 2, "--link", "explicit link", "'foo'")
    add("replay --positions-out a directory", ["replay", str(tmp / "hello.jsonl"), "--config", good_cfg,
                                               "--positions-out", str(tmp / "netdir")], 2, "--positions-out",
        "directory")
    add("demo --duration 0", ["demo", "--duration", "0"], 2, "--duration")
    add("demo --gcs without scheme", ["demo", "--gcs", "127.0.0.1:14560", "--duration", "1"], 2, "--gcs",
        "explicit link")
    add("report --sigma nan", ["report", str(runs), "--network", net, "--truth", truth, "--out", str(tmp / "r"),
                               "--sigma", "nan"], 2, "--sigma")
    add("report --out a file", ["report", str(runs), "--network", net, "--truth", truth, "--out", str(existing)], 2,
        "--out", "directory")
    add("--max-line-bytes 10", ["run", "--config", good_cfg, "--max-line-bytes", "10"], 2, "--max-line-bytes")
    add("--log-file in a missing directory", ["run", "--config", good_cfg, "--log-file",
                                              str(tmp / "no" / "x.log")], 2, "--log-file", "x.log")
    add("unknown command", ["fly"], 2, "invalid choice")
    add("scan with no BLED112 dongle", ["scan", "--backend", "bgapi", "--port", str(tmp / "ttyACM9")], 4,
        "BLED112", "ttyACM9")
    return cases


def test_corpus_of_bad_inputs_gives_one_line_errors_and_documented_codes(tmp_path: Path) -> None:
    cases = corpus(tmp_path)
    assert len(cases) >= 40
    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 2)) as pool:
        procs = list(pool.map(lambda c: cli(*c.args, cwd=c.cwd, env=c.env, timeout=120), cases))
    failures = []
    for case, proc in zip(cases, procs, strict=True):
        problems = []
        if "Traceback" in proc.stderr or "Traceback" in proc.stdout:
            problems.append("traceback")
        if proc.returncode != case.code:
            problems.append(f"exit {proc.returncode}, expected {case.code}")
        lines = [ln for ln in proc.stderr.splitlines() if ": error:" in ln]
        if len(lines) != 1:
            problems.append(f"{len(lines)} error lines")
        else:
            missing = [f for f in case.expect if f not in lines[0]]
            if missing:
                problems.append(f"missing {missing}")
        if problems:
            failures.append(f"{case.name}: {'; '.join(problems)}\n    {proc.stderr.strip()[-600:]}")
    assert not failures, "\n".join(failures)


def test_record_refuses_to_overwrite_without_force(tmp_path: Path) -> None:
    net = write_network(tmp_path)
    out = tmp_path / "s.jsonl"
    out.write_text("an earlier session\n")
    proc = cli("record", "--network", str(net), "--out", str(out), "--source", "sim://square?speed=max&duration=1")
    assert proc.returncode == 2 and "--force" in error_line(proc)
    assert out.read_text() == "an earlier session\n"
    forced = cli("record", "--network", str(net), "--out", str(out), "--source", "sim://square?speed=max&duration=1",
                 "--force", "-q")
    assert forced.returncode == 0, forced.stderr
    assert out.read_text().startswith('{"format":"uwb2mav-recording"')


def test_record_leaves_no_file_when_its_source_cannot_open(tmp_path: Path) -> None:
    net = write_network(tmp_path)
    out = tmp_path / "s.jsonl"
    proc = cli("record", "--network", str(net), "--out", str(out), "--source", f"ble://bgapi?port={tmp_path}/none")
    assert proc.returncode == 4 and "serial port" in error_line(proc)
    assert not out.exists()


def test_scan_timeout_is_checked() -> None:
    proc = cli("scan", "--timeout", "-1")
    assert proc.returncode == 2 and "--timeout" in error_line(proc) and "seconds" in error_line(proc)


def test_example_files_carry_format_and_version() -> None:
    for path in EXAMPLES.glob("*.toml"):
        head = path.read_text()
        assert 'format = "uwb2mav-' in head and "\nversion = " in head, path


def test_common_options_at_any_position(tmp_path: Path) -> None:
    cfg = write_bridge(tmp_path, f"csv://{range_log(tmp_path / 'r.csv', good_rows(5))}", vehicles=(0,))
    before, after = tmp_path / "before.log", tmp_path / "after.log"
    first = cli("-v", "--log-file", str(before), "run", "-v", "--config", str(cfg))  # -v twice: debug
    second = cli("run", "--config", str(cfg), "-vv", "--log-file", str(after))
    for proc, log in ((first, before), (second, after)):
        assert proc.returncode == 0, proc.stderr
        assert " DEBUG uwb2mav.commands.run: vehicle node 0: system 1" in proc.stderr
        assert " DEBUG uwb2mav.commands.run: vehicle node 0" in log.read_text()
    quiet = cli("-q", "run", "--config", str(cfg))
    assert quiet.returncode == 0 and quiet.stderr == "" and "frames 4 " in quiet.stdout
    for argv in (["--version"], ["run", "--version"], ["monitor", "--version"]):
        version = cli(*argv)
        assert version.returncode == 0 and version.stdout.startswith("uwb2mav ")
