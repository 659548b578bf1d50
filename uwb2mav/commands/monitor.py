"""``uwb2mav monitor``: the ground-side live view of a bridge's monitoring link.

The table shows, per node, the last position, its standard deviations, flag names and the
age of the last message; above it, the age of the bridge's HEARTBEAT. Anything older than
``STALE_S`` is marked ``stale``, so a stopped bridge is visible within two seconds.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import threading
import time
from typing import Any

from uwb2mav.cli import example_parser, int_in, seconds
from uwb2mav.errors import OptionError
from uwb2mav.mavlink.mav import MavLink, mavlink
from uwb2mav.network import Network, load_network
from uwb2mav.signals import StopFlag
from uwb2mav.tomlcheck import link_problem

# The link is opened before the solver's modules (scipy) load, so the monitor listens within half a
# second of starting; decode_ground_station and NodeFlag are imported after that.

STALE_S = 1.5
"""A node's data or the bridge's heartbeat older than this (s) is shown as stale: the bridge sends
heartbeats at 1 Hz and the ground-station view at 2 Hz by default."""

REFRESH_S = 0.25
"""Screen refresh period on a terminal (s); once a second when the output is not a terminal."""

FLAG_NAMES = {"UNDERDETERMINED": "unlocated", "MIRROR": "mirror?", "DEGENERATE": "collinear",
              "NOT_CONVERGED": "not-converged"}
"""Short names of the NodeFlag bits (uwb2mav.solver.flags)."""


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = example_parser(sub, "monitor", "live table of node positions, covariances, flags, ages and link health",
                       "uwb2mav monitor --link udpin:0.0.0.0:14560 --network examples/paper-square.toml")
    p.add_argument("--link", default="udpin:0.0.0.0:14560",
                   help="pymavlink connection string the bridge's [[ground_stations]] link sends to")
    p.add_argument("--network", help="network file: health figures by node number instead of tag index")
    p.add_argument("--duration", type=seconds, help="stop after this many seconds (default: until Ctrl-C)")
    p.add_argument("--system-id", type=int_in(1, 255), default=254, help="this ground station's system id")
    p.add_argument("--plot", action="store_true", help="live formation plot (needs matplotlib and a display)")
    return p


def check_args(args: argparse.Namespace) -> None:
    problem = link_problem(args.link)
    if problem is not None:
        raise OptionError(f"--link: expected {problem}")


def flag_names(flags: int) -> str:
    """``ok`` or the names of the set NodeFlag bits, ``+``-joined."""
    from uwb2mav.solver.flags import NodeFlag

    if flags < 0:
        return "?"
    bits = {NodeFlag[key]: name for key, name in FLAG_NAMES.items()}
    names = [name for bit, name in bits.items() if flags & bit]
    unknown = flags & ~sum(bits)
    if unknown:
        names.append(f"0x{unknown:x}")
    return "+".join(names) or "ok"


class MonitorView:
    """What the monitoring link said, with the receive time of each part (monotonic seconds)."""

    def __init__(self, network: Network | None = None) -> None:
        self.view: dict[str, Any] = {}
        self.node_rx: dict[int, float] = {}
        self.heartbeat_rx: float | None = None
        self.bridge_sysid: int | None = None
        self.messages = 0
        self.network = network
        self._lock = threading.Lock()
        from uwb2mav.mavlink.publisher import decode_ground_station

        self._decode = decode_ground_station

    def handle(self, msg: Any) -> None:
        now = time.monotonic()
        kind = msg.get_type()
        with self._lock:
            if kind == "HEARTBEAT":
                if msg.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER:
                    self.heartbeat_rx = now
                    self.bridge_sysid = msg.get_srcSystem()
                return
            self.messages += 1
            self._decode(msg, self.view)
            if kind in ("DEBUG_VECT", "DEBUG_FLOAT_ARRAY"):
                name = msg.name if isinstance(msg.name, str) else msg.name.decode()
                if kind == "DEBUG_VECT" and name.startswith("UWB") and name[3:].isdigit():
                    self.node_rx[int(name[3:])] = now
                elif name == "UWBCOV":
                    self.node_rx[int(msg.array_id)] = now

    def health_label(self, name: str) -> tuple[str, str] | None:
        """(who, what) of a per-tag health name ``t<i>_hz``/``t<i>_gaps``; None for other names."""
        head, _, what = name.partition("_")
        if not (head.startswith("t") and head[1:].isdigit() and what in ("hz", "gaps")):
            return None
        i = int(head[1:])
        tags = self.network.tags if self.network is not None else []
        who = f"node {tags[i].node}" if i < len(tags) else f"tag #{i}"
        return who, what

    def render(self, listen: str, now: float | None = None) -> str:
        now = time.monotonic() if now is None else now
        with self._lock:
            return self._render(listen, now)

    def _render(self, listen: str, now: float) -> str:
        if self.heartbeat_rx is None:
            bridge = f"bridge: no HEARTBEAT yet on {listen}"
            if listen.startswith("udpin:"):
                port = listen.rsplit(":", 1)[-1]
                bridge += (f" (the bridge sends here with --gcs udpout:HOST:{port} or a [[ground_stations]] link; "
                           "only one program receives on a UDP port)")
        else:
            age = now - self.heartbeat_rx
            state = "STALE (bridge stopped or link lost)" if age > STALE_S else "ok"
            bridge = f"bridge: system {self.bridge_sysid}, heartbeat {age:.1f} s ago, {state}"
        lines = [bridge]
        nodes = self.view.get("nodes", {})
        if not nodes:
            lines.append(f"waiting for the bridge's UWB messages on {listen} (DEBUG_VECT UWB<k>, "
                         "DEBUG_FLOAT_ARRAY UWBCOV); Ctrl-C to stop")
            return "\n".join(lines)
        lines.append(f"{'node':>4} {'x m':>8} {'y m':>8} {'sd_x cm':>8} {'sd_y cm':>8} {'age s':>6}  "
                     f"{'state':<5}  flags")
        for k, node in sorted(nodes.items()):
            cov = node.get("cov")
            sdx = math.sqrt(cov[0, 0]) * 100 if cov is not None and cov[0, 0] >= 0 else math.nan
            sdy = math.sqrt(cov[1, 1]) * 100 if cov is not None and cov[1, 1] >= 0 else math.nan
            age = now - self.node_rx[k] if k in self.node_rx else math.nan
            state = "stale" if not age <= STALE_S else "live"
            lines.append(f"{k:>4} {node.get('x', math.nan):8.3f} {node.get('y', math.nan):8.3f} {sdx:8.1f} "
                         f"{sdy:8.1f} {age:6.1f}  {state:<5}  {flag_names(int(node.get('flags', -1)))}")
        lines.extend(self._health_lines())
        return "\n".join(lines)

    def _health_lines(self) -> list[str]:
        health = self.view.get("health", {})
        if not health:
            return []
        parts = []
        if "uwb_rms" in health:
            parts.append(f"uwb_rms {health['uwb_rms'] * 100:.1f} cm (residual)")
        if "uwb_hz" in health:
            parts.append(f"uwb_hz {health['uwb_hz']:.1f} solved frames/s")
        if "uwb_drop" in health:
            parts.append(f"uwb_drop {health['uwb_drop']:.0f} frames without a solution")
        per: dict[str, dict[str, float]] = {}
        for name, value in health.items():
            label = self.health_label(name)
            if label is not None:
                per.setdefault(f"{label[0]} ({name.partition('_')[0]})", {})[label[1]] = value
            elif name not in ("uwb_rms", "uwb_hz", "uwb_drop"):
                parts.append(f"{name} {value:.3g}")
        lines = ["health: " + ", ".join(parts)] if parts else []
        if per:
            lines.append("tags: " + ", ".join(f"{who} {v.get('hz', math.nan):.1f} Hz {v.get('gaps', 0):.0f} gaps"
                                              for who, v in sorted(per.items())))
            if self.network is None and any(who.startswith("tag") for who in per):
                lines.append("(tag #i is the network file's i-th tag; pass --network to see node numbers)")
        return lines


def display_problem() -> str | None:
    """Why a live plot cannot be shown here, or None."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display (DISPLAY and WAYLAND_DISPLAY are unset)"
    return None


def run(args: argparse.Namespace) -> int:
    network = load_network(args.network) if args.network else None
    link = MavLink(args.link, args.system_id, source_component=190, name="monitor")  # listening from here on
    print(f"listening on {args.link} for the bridge's HEARTBEAT and ground-station messages", flush=True)
    try:
        state = MonitorView(network)
        plot = open_plot() if args.plot else None
        link.on_message(state.handle)
        link.start(heartbeat_hz=0)
        start = time.monotonic()
        tty = sys.stdout.isatty()
        period = REFRESH_S if tty else 1.0
        with StopFlag() as stop:
            while not stop.is_set() and (args.duration is None or time.monotonic() - start < args.duration):
                time.sleep(period)
                text = state.render(args.link)
                if tty:
                    sys.stdout.write("\x1b[H\x1b[J")
                print(text, flush=True)
                if plot is not None:
                    draw(plot, state.view)
    finally:
        link.close()
    return 0


def open_plot() -> Any:
    """A live figure, or None after saying why there can be none."""
    from uwb2mav.plots import PlotUnavailable, pyplot

    problem = display_problem()
    if problem is None:
        try:
            plt = pyplot(interactive=True)
            plt.ion()
            return plt.subplots()
        except PlotUnavailable as exc:
            problem = str(exc)
    print(f"--plot: {problem}; showing the table only", file=sys.stderr)
    return None


def draw(plot: Any, view: dict[str, Any]) -> None:
    fig, ax = plot
    ax.clear()
    for k, node in view.get("nodes", {}).items():
        ax.plot(node.get("x"), node.get("y"), "o")
        ax.annotate(str(k), (node.get("x"), node.get("y")))
    ax.set_aspect("equal")
    fig.canvas.draw_idle()
    fig.canvas.flush_events()
