"""The README and examples say what the command line does: exit codes, source schemes, sim://
options, the systemd unit and the mavlink-router example, and `make demo` says what it installs."""

from __future__ import annotations

import configparser
import re
import shlex
from pathlib import Path

from uwb2mav import cli
from uwb2mav.bridge_config import config_search_path, load_bridge_config

from .cli_util import EXAMPLES, REPO

README = (REPO / "README.md").read_text()


def _section(title: str) -> str:
    start = README.index(f"## {title}")
    end = README.find("\n## ", start + 3)
    return README[start:end if end > 0 else None]


def test_readme_exit_codes_match_the_cli() -> None:
    rows = dict(re.findall(r"^\| (\d+) \| ([^|]+) \|$", _section("Command line"), re.M))
    assert set(rows) == {"0", "1", "2", "3", "4", "130"}
    assert (cli.EXIT_OK, cli.EXIT_BUG, cli.EXIT_USAGE, cli.EXIT_INPUT, cli.EXIT_RUNTIME) == (0, 1, 2, 3, 4)
    assert "bug" in rows["1"] and "usage" in rows["2"] and "input file" in rows["3"] and "runtime" in rows["4"]


def test_readme_lists_five_source_schemes_and_every_sim_option() -> None:
    text = _section("Command line")
    for scheme in ("ble://", "replay://", "csv://", "sim://", "simble://"):
        assert f"`{scheme}" in text, scheme
    source = (REPO / "sitl" / "source.py").read_text()
    options = set(re.findall(r'_num\(query, "(\w+)"', source)) | set(re.findall(r'query\.get\("(\w+)"', source))
    assert {"seed", "size", "sigma", "speed", "duration", "bias_seed", "mtu"} <= options
    sim_row = next(ln for ln in text.splitlines() if ln.startswith("| `sim://"))
    for option in options:
        assert f"`{option}`" in sim_row or f"{option}=" in sim_row, option
    record_help = next(a.help for a in cli.build_parser()._subparsers._group_actions[0].choices["record"]._actions
                       if a.dest == "source")
    for scheme in ("ble://gatttool", "ble://bgapi", "ble://bumble", "sim://", "simble://"):
        assert scheme in record_help


def test_systemd_unit_runs_a_valid_command_line() -> None:
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # type: ignore[assignment]
    unit.read(EXAMPLES / "uwb2mav.service")
    argv = shlex.split(unit["Service"]["ExecStart"])
    assert argv[0].endswith("/uwb2mav") and argv[1] == "run"
    args = cli.build_parser().parse_args(argv[1:])
    assert args.config is None and args.log_file  # the config comes from the search path
    assert unit["Service"]["KillSignal"] == "SIGTERM"
    assert set(unit["Service"]["RestartPreventExitStatus"].split()) == {str(cli.EXIT_USAGE), str(cli.EXIT_INPUT)}
    assert Path("/etc/uwb2mav") in config_search_path()
    assert "uwb2mav.service" in _section("Deployment")


def test_mavlink_router_example_matches_its_bridge_config() -> None:
    router = configparser.ConfigParser(strict=False, interpolation=None, inline_comment_prefixes=("#",))
    router.read(EXAMPLES / "mavlink-router.conf")
    endpoint = router["UdpEndpoint uwb2mav"]
    assert endpoint["Mode"] == "Server"  # the bridge sends first; the router answers its address
    config = load_bridge_config(EXAMPLES / "bridge-mavlink-router.toml")
    (vehicle,) = config.vehicles
    assert vehicle.link == f"udpout:{endpoint['Address']}:{endpoint['Port']}"
    uart = router["UartEndpoint flightcontroller"]
    assert uart["Device"].startswith("/dev/") and int(uart["Baud"]) == 921600
    assert "mavlink-router.conf" in _section("Deployment")


def test_make_demo_says_what_it_installs() -> None:
    lines = (REPO / "Makefile").read_text().splitlines()
    install = next(i for i, ln in enumerate(lines) if "pip install" in ln)
    recipe = lines[next(i for i in range(install, -1, -1) if lines[i].startswith("$(STAMP):")):install]
    assert any(ln.strip().startswith("@echo") and "Installing" in ln for ln in recipe)


def test_help_shows_defaults() -> None:
    help_text = " ".join(cli.build_parser()._subparsers._group_actions[0].choices["monitor"].format_help().split())
    assert "(default: udpin:0.0.0.0:14560)" in help_text and "(default: 254)" in help_text
    assert "(default: False)" not in help_text and "(default: None)" not in help_text
