"""The standard RTLS set-up: four anchors at surveyed positions, tags that range only to anchors
(stock PANS firmware), as in examples/rtls-4-anchors.toml."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sitl.dwm_network import ErrorModel, SimulatedNetwork, static_positions
from sitl.scenarios import record_simulation
from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.network import Network, load_network, load_network_dict
from uwb2mav.ranges import Notification
from uwb2mav.solver.heights import horizontal_sigma
from uwb2mav.solver.localization import crlb

from .conftest import EXAMPLES

TAGS_XY = np.array([[3.0, 2.5], [6.5, 5.0], [4.5, 6.0]])
"""True tag positions in the surveyed frame, metres (anchors at the corners of 10 m x 8 m)."""


def _network(exact_heights: bool = True) -> Network:
    """The example network; with ``exact_heights`` its height sigmas are 0 (the simulation's
    heights are exact, so the bound below is the true one)."""
    data = load_network(EXAMPLES / "rtls-4-anchors.toml").to_dict()
    if exact_heights:
        for node in data["nodes"]:
            node["height_sigma_m"] = 0.0
    return load_network_dict(data, "rtls-4-anchors.toml")


def _truth(net: Network) -> np.ndarray:
    """(N, 3) true positions: anchors where surveyed, tags at TAGS_XY, every node at its height."""
    fixed = net.fixed_positions()
    xy = np.array([fixed[k] for k in range(4)] + list(TAGS_XY))
    return np.c_[xy, net.heights()]


def _bound(net: Network, xyz: np.ndarray, sigma: float) -> np.ndarray:
    edges = net.measurable_edges()
    sig = net.height_sigmas()
    sigmas = [horizontal_sigma(float(np.linalg.norm(xyz[i] - xyz[j])), xyz[i, 2] - xyz[j, 2], s,
                               sig[i] ** 2 + sig[j] ** 2) for (i, j), s in zip(edges, net.edge_sigmas(sigma),
                                                                              strict=True)]
    return crlb(xyz[:, :2], edges, sigmas, fixed=net.fixed_positions())  # type: ignore[call-arg]


def test_tags_range_only_to_anchors_with_slant_distances() -> None:
    """The simulated PANS network: each tag reports its four anchors, never another tag, and the
    distances are 3-D slants (anchors at 2 m, tags at 0.15 m)."""
    net = _network()
    xyz = _truth(net)
    sim = SimulatedNetwork(net, static_positions(xyz[:, :2], xyz[:, 2]), ErrorModel(sigma_m=0.0, quantise=False))
    decoder = NotificationDecoder(net)
    seen: dict[tuple[int, int], list[float]] = {}
    for t, tag, value in sim.step(3.0):
        for r in decoder.decode(Notification(t, t, tag, value)):
            seen.setdefault(net.edge(r.tag, r.anchor), []).append(r.distance_m)
    assert sorted(seen) == net.measurable_edges()
    for (i, j), values in seen.items():
        slant = float(np.linalg.norm(xyz[i] - xyz[j]))
        assert np.allclose(values, slant, atol=1e-3)  # the encoder's millimetre
        assert slant - float(np.linalg.norm(xyz[i, :2] - xyz[j, :2])) > 0.15  # heights matter here


def test_fixed_anchors_tags_at_the_crlb(tmp_path: Path) -> None:
    """Four surveyed anchors and three tags ranging only to them, through the offline path
    (heights from the network file, anchors held): the tags' RMSE against the CRLB."""
    from uwb2mav.io.offline import solve_recording

    net = _network()
    xyz = _truth(net)
    path = record_simulation(tmp_path / "rtls.jsonl", net, static_positions(xyz[:, :2], xyz[:, 2]),
                             ErrorModel(sigma_m=0.03, quantise=False), seed=8, duration_s=60.0)
    track = solve_recording(path, net, sigma=0.03)
    sol = track.solution
    assert np.allclose(sol.positions[:, :4], xyz[None, :4, :2], atol=1e-9)  # held where surveyed
    good = sol.flags[:, 4:] == 0
    assert good.mean() > 0.95
    err = np.linalg.norm(sol.positions[:, 4:] - xyz[None, 4:, :2], axis=-1)
    rmse = np.sqrt(np.array([np.mean(err[good[:, k], k] ** 2) for k in range(3)]))
    bound = _bound(net, xyz, 0.03)[4:]
    print(f"RTLS tags: RMSE {rmse}, CRLB {bound}, ratio {rmse / bound}")
    assert np.all(rmse / bound <= 1.05), (rmse, bound)
    assert not (good & (err > np.maximum(0.3, 6 * bound[None]))).any()


def test_bridge_publishes_tags_in_the_surveyed_frame() -> None:
    """The live loop with the example network: the Localizer holds the anchors and the tags come
    out in the surveyed frame."""
    from sitl.source import SimulatedNotifications
    from uwb2mav.bridge import Bridge
    from uwb2mav.bridge_config import BridgeConfig
    from uwb2mav.io.sources import DecodedSource

    net = _network(exact_heights=False)
    xyz = _truth(net)
    sim = SimulatedNetwork(net, static_positions(xyz[:, :2], xyz[:, 2]), ErrorModel(), seed=9)
    source = DecodedSource(SimulatedNotifications(sim, speed=None, duration_s=5.0), net)
    bridge = Bridge(BridgeConfig(net, None, "sim://", ()), source)
    solutions = []
    bridge.listeners.append(lambda _f, sol: solutions.append(sol))
    bridge.run(lambda: False)
    bridge.close()
    late = [s for s in solutions[10:] if s.good_mask[4:].all()]
    assert len(late) > 0.9 * len(solutions[10:])
    est = np.mean([s.positions[4:] for s in late], axis=0)
    assert np.allclose(est, TAGS_XY, atol=0.03)


def test_rtls_bridge_example_loads() -> None:
    from uwb2mav.bridge_config import load_bridge_config

    cfg = load_bridge_config(EXAMPLES / "bridge-rtls.toml")
    assert cfg.network.surveyed_frame and [v.node for v in cfg.vehicles] == [4, 5, 6]
    assert [v.system_id for v in cfg.vehicles] == [1, 2, 3]  # from the network file
    assert [(v.height_source, v.takeoff_height_m) for v in cfg.vehicles] == [("vehicle", 0.15), ("vehicle", 0.15),
                                                                             ("network", None)]
