"""``uwb2mav demo``: the pipeline on the built-in simulation, no hardware."""

from __future__ import annotations

import argparse
from collections import defaultdict
from importlib.resources import files

import numpy as np

from ..cli import example_parser
from ..network import load_network


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = example_parser(sub, "demo", "run acquisition on the built-in simulation and summarise it",
                       "uwb2mav demo --duration 10 --layout square")
    p.add_argument("--network", help="network file (default: the paper's four-node layout)")
    p.add_argument("--layout", default="square", help="square, rectangle, quadrilateral, circle, random")
    p.add_argument("--duration", type=float, default=10.0, help="simulated seconds")
    p.add_argument("--speed", default="max", help="1 for real time, or max")
    p.add_argument("--seed", type=int, default=1)
    return p


def default_network_path() -> str:
    return str(files("uwb2mav").joinpath("data/paper-square.toml"))


def run(args: argparse.Namespace) -> int:
    from sitl.source import open_sim_source, true_positions

    network = load_network(args.network or default_network_path())
    spec = f"sim://{args.layout}?seed={args.seed}&speed={args.speed}&duration={args.duration}"
    truth = true_positions(spec, network)
    by_pair: dict[tuple[int, int], list[float]] = defaultdict(list)
    with open_sim_source(spec, network) as source:
        for batch in source:
            for r in batch:
                edge = network.edge(r.tag, r.anchor)
                if edge:
                    by_pair[edge].append(r.distance_m)
        stats = source.tag_stats
    print(f"simulated {args.duration:.0f} s of the '{network.name}' network, layout {args.layout}")
    for addr, s in stats.items():
        print(f"  tag {addr}: {s.count} notifications, {s.rate_hz:.2f} Hz, {s.decode_errors} decode errors")
    print(f"\n{'pair':<6} {'n':>5} {'true m':>8} {'mean m':>8} {'std m':>7}")
    for (i, j), v in sorted(by_pair.items()):
        a = np.asarray(v)
        true = float(np.linalg.norm(truth[i] - truth[j]))
        print(f"{i}-{j:<4} {a.size:>5} {true:>8.3f} {a.mean():>8.3f} {a.std():>7.3f}")
    return 0
