"""Helpers for the tests that drive ``uwb2mav`` as a subprocess on files in a temp dir."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from sitl.vehicle import free_udp_ports

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"

# (BLE address, UWB address) of the example network's tags; anchors 0x1a00 (node 0), 0x1b00 (node 1)
TAG0, TAG2, TAG3 = 0x1A01, 0x1C01, 0x1D01
ANCHOR0, ANCHOR1 = 0x1A00, 0x1B00


def cli(*args: str, cwd: Path | None = None, env: dict[str, str] | None = None, timeout: float = 90,
        stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    """Run ``uwb2mav ARGS`` in a fresh interpreter and wait for it."""
    full_env = {**os.environ, **(env or {})}
    full_env.pop("DISPLAY", None)
    return subprocess.run([sys.executable, "-m", "uwb2mav.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, env=full_env, input=stdin)


def error_line(proc: subprocess.CompletedProcess[str]) -> str:
    """The one ``uwb2mav CMD: error: ...`` line of stderr (asserting there is exactly one, and no traceback)."""
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ": error:" in ln]
    assert len(lines) == 1, proc.stderr
    return lines[0]


def write_network(tmp: Path) -> Path:
    path = tmp / "net.toml"
    path.write_text((EXAMPLES / "paper-square.toml").read_text())
    return path


def write_bridge(tmp: Path, source: str, vehicles: Sequence[int] = (), gcs: Sequence[str] = (),
                 extra: str = "", name: str = "bridge.toml", header: bool = True) -> Path:
    """A bridge config beside a copy of the example network, vehicles on free loopback ports."""
    net = write_network(tmp)
    ports = free_udp_ports(len(vehicles)) if vehicles else []
    lines = ['format = "uwb2mav-bridge"', "version = 1"] if header else []
    lines += [f'network = "{net}"', f'source = "{source}"', extra]
    for node, port in zip(vehicles, ports, strict=True):
        lines += ["[[vehicles]]", f"node = {node}", f'link = "udpout:127.0.0.1:{port}"']
    for spec in gcs:
        lines += ["[[ground_stations]]", f'link = "{spec}"']
    path = tmp / name
    path.write_text("\n".join(lines) + "\n")
    return path


def range_log(path: Path, rows: Sequence[str]) -> Path:
    """A range log with the header and ``rows`` (each ``t,tag,anchor,distance_m,quality``)."""
    path.write_text("t,tag,anchor,distance_m,quality\n" + "".join(r + "\n" for r in rows))
    return path


def good_rows(n: int, t0: float = 0.0) -> list[str]:
    """``n`` frames of the example square (3 m side) ranged by every tag-anchor pair, 0.1 s apart."""
    pairs = [(TAG0, ANCHOR1, 3.0), (TAG2, ANCHOR0, 3.0), (TAG2, ANCHOR1, 4.243), (TAG3, ANCHOR0, 4.243),
             (TAG3, ANCHOR1, 3.0)]
    return [f"{t0 + 0.1 * i + 0.001 * j:.3f},0x{tag:04x},0x{anchor:04x},{d},100"
            for i in range(n) for j, (tag, anchor, d) in enumerate(pairs)]
