from __future__ import annotations

import copy
from pathlib import Path

import pytest

from uwb2mav.errors import ConfigError
from uwb2mav.network import load_network, load_network_dict

from .conftest import EXAMPLES


def test_paper_network(paper_network) -> None:
    net = paper_network
    assert net.n_nodes == 4
    assert len(net.tags) == 3 and len(net.anchors) == 2
    assert [d.role for d in net.nodes[0].devices] == ["anchor", "tag"]
    assert net.measurable_edges() == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3)]
    assert net.edge(0x1A01, 0x1B00) == (0, 1)
    assert net.edge(0x1A01, 0x1A00) is None  # co-located anchor and tag
    assert net.nodes[2].mavlink_system_id == 3
    assert load_network_dict(net.to_dict()) .measurable_edges() == net.measurable_edges()


def _base() -> dict:
    return load_network(EXAMPLES / "paper-square.toml").to_dict()


@pytest.mark.parametrize(
    "mutate, key, fragment",
    [
        (lambda d: d["nodes"][1]["devices"][0].update(uwb_address="0x1a00"), "nodes[1].devices[0].uwb_address",
         "unique UWB address"),
        (lambda d: d["nodes"][2]["devices"][0].pop("ble_address"), "nodes[2].devices[0].ble_address", "BLE address"),
        (lambda d: d["gauge"].update(positive_y=9), "gauge.positive_y", "0..3"),
        (lambda d: d["nodes"][3].update(id=2), "nodes[3].id", "unique node id"),
        (lambda d: d["nodes"][0]["devices"][0].update(role="relay"), "nodes[0].devices[0].role", "anchor, tag"),
        (lambda d: d["nodes"][0]["devices"][0].update(uwb_address="0x1ffff"), "nodes[0].devices[0].uwb_address",
         "16-bit"),
        (lambda d: d["nodes"][0].update(colour="red"), "nodes[0].colour", "unknown key"),
        (lambda d: d["nodes"][1].update(mavlink_system_id=1), "nodes[1].mavlink_system_id", "unique system id"),
        (lambda d: d.update(version=7), "version", "version this software reads"),
        (lambda d: d["gauge"].update(x_axis=0), "gauge", "distinct"),
    ],
)
def test_validation_names_key(mutate, key: str, fragment: str) -> None:
    data = copy.deepcopy(_base())
    mutate(data)
    with pytest.raises(ConfigError) as info:
        load_network_dict(data, "net.toml")
    msg = str(info.value)
    assert msg.startswith("net.toml: ")
    assert key in msg and fragment in msg


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="existing TOML file"):
        load_network(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("nodes = [")
    with pytest.raises(ConfigError, match="valid TOML"):
        load_network(bad)


def test_edge_counts_and_the_noise_of_averaged_edges(paper_network) -> None:
    from sitl.networks import compound_network

    assert set(paper_network.edge_counts().values()) == {1}  # every pair ranged by one tag-anchor combination
    assert paper_network.frame_sigma(0.03) == 0.03
    compound = compound_network(4)  # a tag and an anchor on every node: each pair is ranged from both ends
    assert compound.edge_counts() == {e: 2 for e in compound.measurable_edges()}
    assert compound.frame_sigma(0.03) == pytest.approx(0.03 / 2**0.5)
    assert compound.edge_sigmas(0.03) == pytest.approx([0.03 / 2**0.5] * 6)


def _rtls() -> dict:
    return load_network(EXAMPLES / "rtls-4-anchors.toml").to_dict()


def test_rtls_example_loads_with_surveyed_anchors_and_no_gauge() -> None:
    import tomllib

    assert "gauge" not in tomllib.loads((EXAMPLES / "rtls-4-anchors.toml").read_text())
    net = load_network(EXAMPLES / "rtls-4-anchors.toml")
    assert net.fixed_positions() == {0: (0.0, 0.0), 1: (10.0, 0.0), 2: (10.0, 8.0), 3: (0.0, 8.0)}
    assert net.surveyed_frame
    assert net.heights() == [2.0, 2.0, 2.0, 2.0, 0.15, 0.15, 0.15]
    assert net.height_sigmas()[:4] == [0.01] * 4
    assert all(n.fixed for n in net.nodes[:4]) and not any(n.fixed for n in net.nodes[4:])
    # PANS anchors never range each other: every measurable edge is a tag-anchor one
    assert net.measurable_edges() == [(a, t) for a in range(4) for t in range(4, 7)]


def test_positions_and_heights_round_trip(tmp_path: Path) -> None:
    from uwb2mav.network import save_network

    net = load_network(EXAMPLES / "rtls-4-anchors.toml")
    again = load_network_dict(net.to_dict())
    assert again.nodes == net.nodes
    saved = load_network(save_network(net, tmp_path / "net.toml"))
    assert saved.nodes == net.nodes
    plain = load_network(EXAMPLES / "paper-square.toml")
    assert plain.fixed_positions() == {} and not plain.surveyed_frame
    assert plain.heights() == [0.0] * 4  # nothing configured: every node at 0 m


@pytest.mark.parametrize(
    "mutate, key, fragment",
    [
        (lambda d: d["nodes"][0].update(position=[1.0]), "nodes[0].position", "[x, y]"),
        (lambda d: d["nodes"][0].update(position=[1.0, 2.0, 3.0]), "nodes[0].position", "z = ..."),
        (lambda d: d["nodes"][0].update(position=[1.0, "a"]), "nodes[0].position", "two finite numbers"),
        (lambda d: d["nodes"][0].update(position=[1.0, float("nan")]), "nodes[0].position", "finite"),
        (lambda d: d["nodes"][1].update(position=[0.0, 0.0]), "nodes[1].position", "apart from node 0"),
        (lambda d: d["nodes"][4].update(z=1.0), "nodes[4].z", "surveyed position"),
        (lambda d: d["nodes"][0].update(height_m=1.0), "nodes[0].height_m", "not both"),
        (lambda d: d["nodes"][4].update(height_m="high"), "nodes[4].height_m", "finite number"),
        (lambda d: d["nodes"][4].update(height_sigma_m=-0.1), "nodes[4].height_sigma_m", "[0.0, 100.0]"),
        (lambda d: d["nodes"][0].update(z=True), "nodes[0].z", "finite number"),
    ],
)
def test_position_and_height_errors_name_the_key(mutate, key: str, fragment: str) -> None:
    data = copy.deepcopy(_rtls())
    mutate(data)
    with pytest.raises(ConfigError) as info:
        load_network_dict(data, "rtls.toml")
    msg = str(info.value)
    assert msg.startswith("rtls.toml: ") and key in msg and fragment in msg, msg
