"""Record a simulated session of the RTLS set-up of ``rtls-4-anchors.toml``, no hardware needed.

The ``sim://`` source places every node on a built-in layout and ignores surveyed positions, so
it cannot stand in for this set-up. This script simulates the network file itself: the four
anchors at their surveyed ``position`` and height ``z``, each tag at a true position of your
choice and its ``height_m``, PANS ranging (each tag to its four anchors, 3-D slant distances,
3 cm noise, 10 Hz), and writes the notifications as a recording::

    python examples/rtls_simulation.py rtls.jsonl --duration 30
    uwb2mav inspect rtls.jsonl
    uwb2mav replay rtls.jsonl --config examples/bridge-rtls.toml --speed max --vehicles sitl \\
        --positions-out rtls-positions.csv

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
TAGS_XY = ((3.0, 2.5), (6.5, 5.0), (4.5, 6.0))
"""True positions of the tags (nodes 4, 5, 6), metres in the surveyed frame."""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", help="recording to write (.jsonl)")
    p.add_argument("--duration", type=float, default=30.0, help="seconds of ranging (default: 30)")
    p.add_argument("--seed", type=int, default=1, help="noise seed (default: 1)")
    args = p.parse_args(argv)
    net = load_network(NETWORK)
    fixed = net.fixed_positions()
    anchors = [fixed[k] for k in sorted(fixed)]
    xy = np.array(anchors + list(TAGS_XY), dtype=float)
    if len(xy) != net.n_nodes:
        p.error(f"{NETWORK.name} has {net.n_nodes} nodes; this script places {len(anchors)} anchors "
                f"and {len(TAGS_XY)} tags")
    path = record_simulation(args.out, net, static_positions(xy, np.asarray(net.heights())),
                             ErrorModel(sigma_m=0.03), seed=args.seed, duration_s=args.duration)
    print(f"wrote {path}: {args.duration:g} s of {NETWORK.name}")
    for node, (x, y) in enumerate(TAGS_XY, start=len(anchors)):
        print(f"  node {node} ({net.nodes[node].name}): true position {x:.2f}, {y:.2f} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
