"""``monitor`` on a pseudo-terminal, watching a real bridge (``run``) on loopback UDP."""

from __future__ import annotations

import os
import pty
import re
import select
import subprocess
import sys
import threading
import time
from pathlib import Path

from sitl.vehicle import free_udp_ports
from uwb2mav.commands.monitor import MonitorView, flag_names
from uwb2mav.network import load_network

from .cli_util import EXAMPLES, cli, write_bridge, write_network
from .conftest import runqueue_wait_s

ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


class PtyReader:
    """Collects a pty's output with the monotonic time each chunk arrived."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.chunks: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.fd], [], [], 0.05)
            if not ready:
                continue
            try:
                data = os.read(self.fd, 65536)
            except OSError:
                return
            if not data:
                return
            self.chunks.append((time.monotonic(), ANSI.sub("", data.decode(errors="replace"))))

    def first(self, pattern: str, after: float = 0.0, timeout_s: float = 30.0) -> float | None:
        """Time of the first chunk at or after ``after`` matching ``pattern`` (waiting up to ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for t, text in list(self.chunks):
                if t >= after and re.search(pattern, text):
                    return t
            time.sleep(0.05)
        return None

    def text(self) -> str:
        return "".join(t for _, t in self.chunks)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)


def test_monitor_shows_stale_within_two_seconds_after_the_bridge_stops(tmp_path: Path) -> None:
    port = free_udp_ports(1)[0]
    net = write_network(tmp_path)
    master, slave = pty.openpty()
    monitor = subprocess.Popen([sys.executable, "-m", "uwb2mav.cli", "monitor", "--link", f"udpin:127.0.0.1:{port}",
                                "--network", str(net), "--duration", "60"], stdin=slave, stdout=slave, stderr=slave,
                               close_fds=True)
    os.close(slave)
    reader = PtyReader(master)
    bridge = None
    try:
        assert reader.first(rf"listening on udpin:127\.0\.0\.1:{port}") is not None, reader.text()
        cfg = write_bridge(tmp_path, "sim://square?seed=1&speed=1", gcs=[f"udpout:127.0.0.1:{port}"])
        bridge = subprocess.Popen([sys.executable, "-m", "uwb2mav.cli", "run", "--config", str(cfg), "-q"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        live = reader.first(r"\n\s+3 .* live\s+ok")
        assert live is not None, reader.text()[-2000:]
        assert reader.first(r"heartbeat \d+\.\d s ago, ok", after=live) is not None
        screen = reader.text()
        assert re.search(r"tags: node 0 \(t0\) \d+\.\d Hz \d+ gaps, node 2 \(t1\) .*, node 3 \(t2\) ", screen), \
            screen[-1500:]
        assert re.search(r"uwb_rms \d+\.\d cm \(residual\)", screen)
        assert "e-" not in screen.split("uwb_rms")[-1][:30]
        bridge.terminate()
        bridge.communicate(timeout=30)
        stopped, waited = time.monotonic(), runqueue_wait_s(monitor.pid)
        stale = reader.first(r"\n\s+3 .* stale", after=stopped, timeout_s=10)
        assert stale is not None, reader.text()[-1500:]
        waited = runqueue_wait_s(monitor.pid) - waited
        print(f"monitor: stale {stale - stopped:.2f} s after the bridge exited ({waited:.2f} s waiting for a CPU)")
        # STALE_S (1.5 s) after the last message plus one 0.25 s refresh; a monitor that judged the age
        # by its own refreshes or by a heartbeat period too long would take 2.5 s or more
        assert stale - stopped - waited < 2.0, (stale - stopped, waited)
        assert reader.first("STALE", after=stopped, timeout_s=10) is not None
    finally:
        if bridge is not None and bridge.poll() is None:
            bridge.kill()
        monitor.terminate()
        monitor.wait(timeout=30)
        reader.stop()
        os.close(master)
    assert monitor.returncode == 0


def test_monitor_plot_without_display_says_so(tmp_path: Path) -> None:
    port = free_udp_ports(1)[0]
    proc = cli("monitor", "--link", f"udpin:127.0.0.1:{port}", "--duration", "0.6", "--plot")
    assert proc.returncode == 0, proc.stderr
    assert "--plot: no display" in proc.stderr and "showing the table only" in proc.stderr
    assert f"listening on udpin:127.0.0.1:{port}" in proc.stdout
    assert "bridge: no HEARTBEAT yet" in proc.stdout
    assert f"--gcs udpout:HOST:{port}" in proc.stdout and "only one program receives on a UDP port" in proc.stdout


def test_flag_names_and_health_by_node() -> None:
    assert flag_names(0) == "ok"
    assert flag_names(1) == "unlocated"
    assert flag_names(2 | 4) == "mirror?+collinear"
    assert flag_names(8 | 64) == "not-converged+0x40"
    view = MonitorView(load_network(EXAMPLES / "paper-square.toml"))
    # the example network's tags in file order sit on nodes 0, 2, 3
    assert [view.health_label(f"t{i}_hz") for i in range(3)] == [("node 0", "hz"), ("node 2", "hz"),
                                                                 ("node 3", "hz")]
    assert MonitorView().health_label("t1_gaps") == ("tag #1", "gaps")
    assert view.health_label("uwb_rms") is None


def test_demo_sends_the_ground_station_view_with_gcs(tmp_path: Path) -> None:
    import socket

    from pymavlink import mavutil

    port = free_udp_ports(1)[0]
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    try:
        proc = subprocess.Popen([sys.executable, "-m", "uwb2mav.cli", "demo", "--hover", "--duration", "4",
                                 "--quiet", "--gcs", f"udpout:127.0.0.1:{port}"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        names: set[str] = set()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not {"UWB0", "UWB3"} <= names:
            msg = conn.recv_match(type="DEBUG_VECT", blocking=True, timeout=1.0)
            if msg is not None:
                names.add(msg.name if isinstance(msg.name, str) else msg.name.decode())
        out, err = proc.communicate(timeout=60)
    finally:
        conn.close()
        socket.setdefaulttimeout(None)
    assert {"UWB0", "UWB1", "UWB2", "UWB3"} <= names
    assert proc.returncode == 0, err
