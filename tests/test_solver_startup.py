"""Start-up: tags connect one after another, so the first frames hold some ranges only.

The simulated DWM1001 network (sitl/dwm_network.py) produces every tag's notifications; a
tag's notifications before its connection time are dropped, as a tag not yet connected
sends none. Frames go through the real decoder and frame assembler into the Localizer, with
each edge's sigma from how many of its two tags ranged it in the frame. For every order:
no exception, no node published (flags 0) with an error beyond max(0.3 m, 6x its CRLB), and
every node published within 1 s of the last tag's connection. Compound networks make no
assumption on which side of the base line a node is (``same_side=False``).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from sitl.dwm_network import ErrorModel, SimulatedNetwork, static_positions
from sitl.layouts import layout
from sitl.networks import compound_network
from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.network import Network
from uwb2mav.ranges import Notification
from uwb2mav.solver.assembler import FrameAssembler
from uwb2mav.solver.localization import Localizer, crlb

SIGMA = 0.03
STEP_S = 0.4
"""Time between two tags' connections, seconds."""


def _start_up(network: Network, truth: np.ndarray, order: tuple[int, ...], seed: int) -> float:
    """Replay a session with the tags connecting in ``order``; returns the delay from the
    last connection to the first frame with every node published, seconds."""
    sim = SimulatedNetwork(network, static_positions(truth), ErrorModel(sigma_m=SIGMA), seed=seed)
    tag_node = {t.ble_address: t.node for t in network.tags}
    up = {node: 0.2 + STEP_S * k for k, node in enumerate(order)}
    last = max(up.values())
    decoder = NotificationDecoder(network)
    assembler = FrameAssembler(network)
    n = network.n_nodes
    loc = Localizer(n, same_side=False)  # a tag up early ranges to the base nodes alone
    first_full = None
    for when, addr, value in sim.step(last + 2.0):
        if when < up[tag_node[addr]]:
            continue
        for r in decoder.decode(Notification(when, when, addr, value)):
            for frame in assembler.push(r):
                edges = assembler.node_ranges(frame)
                ends: dict = {}
                for pair in frame.ranges:
                    edge = assembler.edge(pair)
                    if edge is not None:
                        ends[edge] = ends.get(edge, 0) + 1
                sigma = {e: SIGMA / np.sqrt(ends[e]) for e in edges}
                sol = loc.solve(edges, sigma=sigma)
                good = sol.good_mask
                if good.any():
                    used = list(sol.edges)
                    bound = crlb(truth, used, [sigma[e] for e in used])
                    err = np.hypot(*(sol.positions - truth).T)
                    bad = good & (err > np.maximum(0.3, 6 * bound))
                    assert not bad.any(), (order, frame.t, np.flatnonzero(bad), err[bad])
                if first_full is None and frame.t > last and good.all():
                    first_full = frame.t
    assert first_full is not None, order
    return first_full - last


def test_paper_square_every_order_of_four_tags() -> None:
    network = compound_network(4)
    truth = layout("square", 4)
    delays = [_start_up(network, truth, order, seed=k) for k, order in
              enumerate(itertools.permutations(range(4)))]
    assert len(delays) == 24 and max(delays) <= 1.0, delays


@pytest.mark.parametrize("chunk", range(2))
def test_six_nodes_random_orders(chunk: int) -> None:
    network = compound_network(6)
    truth = layout("random", 6, size_m=6.0, seed=6)
    rng = np.random.default_rng(60 + chunk)
    delays = [_start_up(network, truth, tuple(int(k) for k in rng.permutation(6)), seed=100 * chunk + k)
              for k in range(25)]
    assert max(delays) <= 1.0, delays
