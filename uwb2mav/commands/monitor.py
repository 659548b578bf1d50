"""``uwb2mav monitor``: the ground-side live view of a bridge's monitoring link."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from uwb2mav.cli import example_parser
from uwb2mav.mavlink.mav import MavLink
from uwb2mav.mavlink.publisher import decode_ground_station


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = example_parser(sub, "monitor", "live table of node positions, covariances, flags and link health",
                       "uwb2mav monitor --link udpin:0.0.0.0:14560")
    p.add_argument("--link", default="udpin:0.0.0.0:14560", help="pymavlink connection string")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--system-id", type=int, default=254, help="this ground station's system id")
    p.add_argument("--plot", action="store_true", help="live formation plot (plot extra)")
    return p


def render(view: dict[str, Any]) -> str:
    lines = [f"{'node':>4} {'x m':>8} {'y m':>8} {'sd_x cm':>8} {'sd_y cm':>8} {'flags':>5}"]
    for k, node in sorted(view.get("nodes", {}).items()):
        cov = node.get("cov")
        sdx = (cov[0, 0] ** 0.5 * 100) if cov is not None else float("nan")
        sdy = (cov[1, 1] ** 0.5 * 100) if cov is not None else float("nan")
        lines.append(f"{k:>4} {node.get('x', float('nan')):8.3f} {node.get('y', float('nan')):8.3f} "
                     f"{sdx:8.2f} {sdy:8.2f} {node.get('flags', -1):>5}")
    health = view.get("health", {})
    if health:
        lines.append("  ".join(f"{k} {v:.3g}" for k, v in sorted(health.items())))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    view: dict[str, Any] = {}
    link = MavLink(args.link, args.system_id, source_component=190, name="monitor")
    link.on_message(lambda msg: decode_ground_station(msg, view))
    link.start(heartbeat_hz=0)
    plot = None
    if args.plot:
        from uwb2mav.plots import pyplot

        plt = pyplot()
        plt.ion()
        plot = plt.subplots()
    start = time.monotonic()
    tty = sys.stdout.isatty()
    try:
        while args.duration is None or time.monotonic() - start < args.duration:
            time.sleep(0.5)
            if tty:
                sys.stdout.write("\x1b[H\x1b[J")
            print(render(view), flush=True)
            if plot is not None:
                fig, ax = plot
                ax.clear()
                for k, node in view.get("nodes", {}).items():
                    ax.plot(node.get("x"), node.get("y"), "o")
                    ax.annotate(str(k), (node.get("x"), node.get("y")))
                ax.set_aspect("equal")
                fig.canvas.draw_idle()
                fig.canvas.flush_events()
    except KeyboardInterrupt:
        pass
    finally:
        link.close()
    return 0
