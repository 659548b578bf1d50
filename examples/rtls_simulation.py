"""Record a simulated session of a set-up with surveyed anchors (``rtls-4-anchors.toml``), no hardware needed.

The ``sim://`` source places every node on a built-in layout and ignores surveyed positions, so
it cannot stand in for these set-ups. This script simulates the network file itself: the
anchors at their surveyed ``position`` and height ``z``, each tag at a true position of your
choice and its ``height_m``, PANS ranging (each tag to at most four anchors, 3-D slant
distances, 3 cm noise, 10 Hz), and writes the notifications as a recording::

    python examples/rtls_simulation.py rtls.jsonl --duration 30
    uwb2mav inspect rtls.jsonl
    uwb2mav replay rtls.jsonl --config examples/bridge-rtls.toml --speed max --vehicles sitl \\
        --positions-out rtls-positions.csv

Another network file with surveyed anchors and one tag node after them each (``--tags`` gives
their true positions)::

    python examples/rtls_simulation.py two.jsonl --network examples/two-copters.toml --tags "2,3;4,3.5"
    uwb2mav replay two.jsonl --config examples/bridge-two-copters.toml --speed max --vehicles sitl

The tags' true positions (metres, in the surveyed frame) are printed, to compare with the
positions file.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from sitl.dwm_network import ErrorModel, static_positions
from sitl.scenarios import record_simulation
from uwb2mav.network import load_network

NETWORK = Path(__file__).resolve().parent / "rtls-4-anchors.toml"
TAGS_XY = "3,2.5;6.5,5;4.5,6"
"""True positions of the tags of rtls-4-anchors.toml (nodes 4, 5, 6), metres in the surveyed frame."""


def _points(text: str) -> list[tuple[float, float]]:
    """``"x,y;x,y"`` as points; argparse turns the ValueError into a usage message."""
    points = []
    for item in text.split(";"):
        x, y = item.split(",")
        points.append((float(x), float(y)))
    return points


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", help="recording to write (.jsonl)")
    p.add_argument("--duration", type=float, default=30.0, help="seconds of ranging (default: 30)")
    p.add_argument("--seed", type=int, default=1, help="noise seed (default: 1)")
    p.add_argument("--network", default=str(NETWORK), help="network file: surveyed nodes first, then the tags' "
                                                           "nodes (default: rtls-4-anchors.toml)")
    p.add_argument("--tags", type=_points, default=None,
                   help=f'true tag positions "x,y;x,y;..." in metres, one per node after the surveyed ones '
                        f'(default for rtls-4-anchors.toml: "{TAGS_XY}")')
    args = p.parse_args(argv)
    net = load_network(args.network)
    tags = args.tags if args.tags is not None else _points(TAGS_XY)
    fixed = net.fixed_positions()
    if sorted(fixed) != list(range(len(fixed))):
        p.error(f"{args.network}: the surveyed nodes must come first (ids 0..{len(fixed) - 1})")
    anchors = [fixed[k] for k in sorted(fixed)]
    xy = np.array(anchors + tags, dtype=float)
    if len(xy) != net.n_nodes:
        p.error(f"{args.network} has {net.n_nodes} nodes; {len(anchors)} surveyed ones and {len(tags)} "
                "--tags positions make " + str(len(xy)))
    path = record_simulation(args.out, net, static_positions(xy, np.asarray(net.heights())),
                             ErrorModel(sigma_m=0.03), seed=args.seed, duration_s=args.duration)
    print(f"wrote {path}: {args.duration:g} s of {Path(args.network).name}")
    for node, (x, y) in enumerate(tags, start=len(anchors)):
        print(f"  node {node} ({net.nodes[node].name}): true position {x:.2f}, {y:.2f} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
