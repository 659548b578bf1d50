"""The examples and the documentation agree with the code: every example file passes its checker,
docs/config-reference.md lists exactly the keys the checkers read, the README's TOML snippets
load, its command lines parse, and examples/rtls_simulation.py makes a recording the RTLS bridge
config locates the tags in."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
import tomllib
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from uwb2mav import cli, tomlcheck
from uwb2mav.bridge_config import load_bridge_config
from uwb2mav.mission import load_mission
from uwb2mav.network import load_network
from uwb2mav.report import load_truth
from uwb2mav.solver.calibration import load_calibration, load_reference

from .cli_util import EXAMPLES, REPO

README = (REPO / "README.md").read_text()
REFERENCE = (REPO / "docs" / "config-reference.md").read_text()
NETWORK = EXAMPLES / "paper-square.toml"

LOADERS: dict[str, Callable[[Path], object]] = {
    "uwb2mav-network": load_network,
    "uwb2mav-bridge": load_bridge_config,
    "uwb2mav-mission": load_mission,
    "uwb2mav-calibration": lambda p: load_calibration(p, load_network(NETWORK)),
    "uwb2mav-reference": lambda p: load_reference(p, load_network(NETWORK)),
    "uwb2mav-truth": lambda p: load_truth(p, load_network(NETWORK)),
}


def test_every_example_file_passes_its_checker() -> None:
    seen = set()
    for path in sorted(EXAMPLES.glob("*.toml")):
        fmt = tomllib.loads(path.read_text())["format"]
        LOADERS[fmt](path)
        seen.add(fmt)
    assert seen == set(LOADERS)


# --- docs/config-reference.md against the checkers ---------------------------------------------------
DATA_TABLES = ("distances", "positions", "tag_latency_s")
"""Tables whose keys are data (node pairs, node ids, tag addresses), not names a user looks up."""


def _extra_files(tmp: Path) -> list[Path]:
    """Files that reach the keys the examples do not: every formation shape, the node calibration model."""
    (tmp / "slots.csv").write_text("x,y\n0,0\n3,0\n0,3\n3,3\n")
    mission = tmp / "all-shapes.toml"
    mission.write_text('format = "uwb2mav-mission"\nversion = 1\n' + "".join(
        f'[[formations]]\nshape = "{shape}"\n{body}\n' for shape, body in (
            ("square", "side_m = 3.0"), ("rectangle", "length_m = 4.0\nwidth_m = 3.0"), ("line", "spacing_m = 2.0"),
            ("grid", "spacing_m = 2.0"), ("polygon", "radius_m = 2.0"), ("file", 'file = "slots.csv"'),
            ("moving", "side_m = 3.0\nspeed_ms = 0.5\nwaypoints = [[0.0, 0.0], [2.0, 0.0]]"))))
    node_cal = tmp / "node-cal.toml"
    node_cal.write_text('format = "uwb2mav-calibration"\nversion = 1\nmodel = "node"\nslope = 1.0\n'
                        '[[devices]]\nuwb_address = "0x1a00"\noffset_m = 0.1\n'
                        '[[pairs]]\ntag = "0x1a01"\nanchor = "0x1b00"\nslope = 1.0\nintercept = 0.1\n')
    reference = tmp / "distances.toml"
    reference.write_text('format = "uwb2mav-reference"\nversion = 1\n[[placements]]\nrecording = "cal-1m.jsonl"\n'
                         'distances = { "0-1" = 1.0 }\n')
    return [mission, node_cal, reference]


def _checker_keys(tmp: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, set[tuple[str, str]]]:
    """Per file format, every (table, key) the checkers read while loading the examples (a bridge
    config's network and calibration count under their own formats)."""
    keys: dict[str, set[tuple[str, str]]] = defaultdict(set)
    formats: dict[str, str | None] = {}
    original = tomlcheck.Table.raw

    def format_of(source: str) -> str | None:
        if source not in formats:
            path = Path(source)
            formats[source] = tomllib.loads(path.read_text()).get("format") if path.is_file() else None
        return formats[source]

    def raw(self: tomlcheck.Table, name: str, default: object = ...) -> object:
        table = re.sub(r"\[\d+\]", "[]", self.path)
        fmt = format_of(self.source)
        if fmt is not None and not table.endswith(DATA_TABLES):
            keys[fmt].add((table, name))
        return original(self, name, default)

    monkeypatch.setattr(tomlcheck.Table, "raw", raw)
    for path in [*sorted(EXAMPLES.glob("*.toml")), *_extra_files(tmp)]:
        LOADERS[tomllib.loads(path.read_text())["format"]](path)
    return keys


def _documented_keys() -> dict[str, set[tuple[str, str]]]:
    """Per file format, the (table, key) rows of docs/config-reference.md."""
    out: dict[str, set[tuple[str, str]]] = defaultdict(set)
    fmt = ""
    for line in REFERENCE.splitlines():
        heading = re.match(r'## .*\(`format = "([\w-]+)"`\)', line)
        if heading:
            fmt = heading.group(1)
            continue
        if not (fmt and line.startswith("| `")):
            continue
        first = line.split("|")[1]
        names = re.findall(r"`([^`]+)`", first)
        table = ""
        if names and names[0].startswith("["):
            table = names.pop(0).strip("[]").replace(".", "[].") + ("[]" if names and first.count("[[") else "")
        for name in names:
            out[fmt].add((table, name))
    return out


def _tables(keys: set[tuple[str, str]]) -> set[str]:
    """The names of the tables among ``keys`` (``vehicles`` for ``vehicles[]``)."""
    return {part.rstrip("[]") for table, _ in keys for part in table.split(".") if table}


def test_config_reference_names_exactly_the_keys_the_checkers_read(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    read = _checker_keys(tmp_path, monkeypatch)
    documented = _documented_keys()
    assert set(documented) == set(LOADERS)
    problems = []
    for fmt in LOADERS:
        tables = _tables(read[fmt])
        for table, name in sorted(read[fmt]):
            if name in ("format", "version") or (table == "" and name in tables) or name in tables:
                continue
            if (table, name) not in documented[fmt]:
                problems.append(f"{fmt}: {table}.{name} is read by the checker but not in docs/config-reference.md")
        for table, name in sorted(documented[fmt]):
            if (table, name) not in read[fmt]:
                problems.append(f"{fmt}: {table}.{name} is in docs/config-reference.md but no checker reads it")
    assert not problems, "\n".join(problems)


def test_unknown_keys_are_refused_naming_the_key(tmp_path: Path) -> None:
    """What the reference promises: a key it does not list is refused, with file and key in the message."""
    cfg = tmp_path / "bridge.toml"
    text = (EXAMPLES / "bridge-demo.toml").read_text().replace("[localization]", "[localization]\nbatch_s = 0.06")
    cfg.write_text(text.replace('"paper-', f'"{EXAMPLES}/paper-'))
    with pytest.raises(tomlcheck.ConfigError, match=r"bridge\.toml: localization\.batch_s: no such key"):
        load_bridge_config(cfg)


# --- the README ------------------------------------------------------------------------------------------
def test_readme_toml_snippets_load_in_a_bridge_config(tmp_path: Path) -> None:
    blocks = re.findall(r"```toml\n(.*?)```", README, re.S)
    assert blocks
    for k, block in enumerate(blocks):
        path = tmp_path / f"snippet{k}.toml"
        path.write_text(f'format = "uwb2mav-bridge"\nversion = 1\nnetwork = "{NETWORK}"\n{block}\n'
                        '[[vehicles]]\nnode = 0\nlink = "udpout:127.0.0.1:14551"\n')
        load_bridge_config(path)


def _command_lines() -> list[str]:
    """Every ``uwb2mav ...`` command of the README's code blocks and of the examples' comments."""
    inside, block_lines = False, []
    docs = "\n".join(path.read_text() for path in sorted((REPO / "docs").glob("*.md")))
    for line in (README + "\n" + docs).splitlines():
        if line.strip().startswith("```"):
            inside = not inside
        elif inside:
            block_lines.append(line)
    text = "\n".join(block_lines)
    for path in EXAMPLES.iterdir():
        if path.suffix in (".toml", ".py", ".service", ".conf"):
            text += "\n" + path.read_text().replace("\\\\\n", " ").replace("\\\n", " ")
    lines = []
    for line in text.splitlines():
        line = line.lstrip("# ").split("  #")[0]
        for part in re.split(r"\s&&?\s", line):
            part = part.strip()
            if part.startswith(("uwb2mav ", "ExecStart=/opt/uwb2mav/bin/uwb2mav ")):
                args = part.split("uwb2mav ", 1)[1]
                if args.split()[0] in cli.COMMANDS:  # not prose such as "uwb2mav (the bridge)"
                    lines.append(args)
    return lines


def test_readme_and_example_command_lines_parse() -> None:
    lines = _command_lines()
    assert len(lines) >= 8
    parser = cli.build_parser()
    for line in lines:
        try:
            parser.parse_args(shlex.split(line))
        except SystemExit:
            pytest.fail(f"uwb2mav {line}: the command line does not parse")


def _anchors(markdown: str) -> set[str]:
    """GitHub's anchors of the headings: lower case, punctuation dropped, spaces to hyphens."""
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
            for h in re.findall(r"^#+ (.+)$", markdown, re.M)}


def test_readme_links_and_paths_exist() -> None:
    docs = [("README.md", REPO / "README.md")] + [(f"docs/{p.name}", p) for p in sorted((REPO / "docs").glob("*.md"))]
    for doc, path in docs:
        text = path.read_text()
        for target in re.findall(r"\]\(([^)\s]+)\)", text) + re.findall(r"^\[[^]]+\]: (\S+)$", text, re.M):
            if "://" in target:
                continue
            file, _, anchor = target.partition("#")
            linked = (path.parent / file) if file else path
            assert linked.exists(), f"{doc}: broken link {target}"
            if anchor:
                assert anchor in _anchors(linked.read_text()), f"{doc}: no heading for #{anchor} in {file}"
    for path in set(re.findall(r"`((?:examples|docs|tests|uwb2mav|sitl|formations|benchmarks|tools)/[\w./-]+)`",
                               README)):
        assert (REPO / path.rstrip(".")).exists(), f"README.md names {path}, which does not exist"


# --- the surveyed-anchor examples, end to end without hardware -----------------------------------------
@pytest.mark.parametrize(("config", "extra", "tags"), [
    ("bridge-rtls.toml", [], [4, 5, 6]),
    ("bridge-two-copters.toml", ["--network", str(EXAMPLES / "two-copters.toml"), "--tags", "2,3;4,3.5"], [2, 3]),
])
def test_rtls_simulation_example_records_what_its_config_locates(tmp_path: Path, config: str, extra: list[str],
                                                                 tags: list[int]) -> None:
    from uwb2mav.io.offline import solve_recording

    out = tmp_path / "rtls.jsonl"
    proc = subprocess.run([sys.executable, str(EXAMPLES / "rtls_simulation.py"), str(out), "--duration", "5", *extra],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    truth = {int(m[0]): (float(m[1]), float(m[2]))
             for m in re.findall(r"node (\d+) \([\w-]+\): true position ([-\d.]+), ([-\d.]+) m", proc.stdout)}
    assert sorted(truth) == tags
    bridge = load_bridge_config(EXAMPLES / config)
    assert sorted(v.node for v in bridge.vehicles) == tags
    sol = solve_recording(out, bridge.network, sigma=0.03).solution
    good = sol.flags[:, tags[0]:] == 0
    assert good.mean() > 0.95 and len(sol.positions) >= 40
    for k, (x, y) in truth.items():
        mean = sol.positions[good[:, k - tags[0]], k].mean(axis=0)
        assert np.hypot(mean[0] - x, mean[1] - y) < 0.03, (k, mean, (x, y))  # 3 cm noise, 40+ frames
    anchors = bridge.network.fixed_positions()
    assert np.allclose(sol.positions[:, :tags[0]], [anchors[k] for k in range(tags[0])], atol=1e-9)


def test_two_copter_mission_checks_from_the_simulated_start() -> None:
    """The mission example passes the check the flight runs before its first command, from the
    positions the simulation example puts the copters at; its slots stay 3 m or more off the
    anchors' line, as its comment says."""
    from uwb2mav.mission import check_mission

    bridge = load_bridge_config(EXAMPLES / "bridge-two-copters.toml")
    mission = load_mission(EXAMPLES / "two-copters-mission.toml")
    steps = check_mission(mission, [2, 3], bridge.network.gauge, np.array([[2.0, 3.0], [4.0, 3.5]]))
    assert len(steps) == 2
    for step in steps:
        assert step.goals[:, 1].min() >= 3.0 and np.allclose(step.goals[:, 2], mission.altitude_m)


def test_readme_rmse_table_is_what_its_commands_print(tmp_path: Path) -> None:
    """The README's evaluation commands, run as written (examples/ made absolute), print its table."""
    section = README[README.index("## Evaluation reports"):README.index("## Simulation")]
    block = section[section.index("```\n") + 4:]
    block = block[:block.index("```")]
    commands = [line for line in block.splitlines() if line.startswith("uwb2mav ")]
    assert [c.split()[1] for c in commands] == ["record", "record", "record", "report"]
    printed = ""
    for command in commands:
        argv = shlex.split(command.replace("examples/", f"{EXAMPLES}/"))[1:]
        proc = subprocess.run([sys.executable, "-m", "uwb2mav.cli", *argv, "-q"], capture_output=True, text=True,
                              timeout=300, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
        printed = proc.stdout
    rows = [line for line in section.splitlines()
            if line.startswith("| ") and ("(calibrated)" in line or "(uncalibrated)" in line)]
    assert len(rows) == 8
    for row in rows:
        assert row in printed, row
    assert (REPO / "docs" / "rmse.md").read_text() == (tmp_path / "report" / "rmse.md").read_text()
