"""The network file: nodes, their DWM1001 devices, MAVLink system ids and the gauge.

Example (TOML)::

    format = "uwb2mav-network"
    version = 1
    [gauge]
    origin = 0
    x_axis = 1
    positive_y = 2
    [[nodes]]
    id = 0
    name = "lead"
    mavlink_system_id = 1
    [[nodes.devices]]
    role = "tag"
    ble_address = "C4:0B:3A:1D:00:01"
    uwb_address = "0x1a01"
    address_type = "random"   # optional, tags only: "random" (default) or "public"

Node-level keys besides ``id``, ``name`` and ``mavlink_system_id`` (all metres):

- ``position = [x, y]``: a surveyed (fixed) node, in a frame of the user's choosing; the
  solver holds it there. With two or more fixed nodes they define the frame (the output is in
  the surveyed frame) and ``[gauge]`` is optional.
- ``z``: a fixed node's surveyed height, in the same frame (z up).
- ``height_m``: the height of a node that is not surveyed (a module on a tripod, a vehicle's
  parked height); a node has ``z`` or ``height_m``, not both. Without either it is at 0.
- ``height_sigma_m``: the standard deviation of that height (default ``HEIGHT_SIGMA_M``).

Ranges are 3-D slant distances; heights turn them into horizontal ones before the 2-D solve
(``uwb2mav.solver.heights``). Vehicles' heights can come live from the vehicle instead
(bridge config, ``[[vehicles]] height_source``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from uwb2mav.tomlcheck import Table, check_format, load_toml

NETWORK_FORMAT = "uwb2mav-network"
NETWORK_VERSIONS = (1,)
HEIGHT_SIGMA_M = 0.02
"""Default standard deviation of a configured or surveyed node height, metres."""
_BLE_ADDRESS = re.compile(r"^[0-9A-Fa-f]{2}(:[0-9A-Fa-f]{2}){5}$")

Pair = tuple[int, int]
"""An unordered node pair, always stored as (smaller id, larger id)."""


def pair(i: int, j: int) -> Pair:
    return (i, j) if i < j else (j, i)


@dataclass(frozen=True)
class Device:
    """One DWM1001 module."""

    node: int
    role: str
    """'anchor' or 'tag'."""
    uwb_address: int
    """16-bit UWB address (low 16 bits of the module's node id)."""
    ble_address: str | None = None
    """BLE address, upper case; required for tags (the bridge connects to them)."""
    address_type: str | None = None
    """BLE address type of a tag, "random" or "public"; None when the file does not say
    (connect as random, the DWM1001's random static address, and fall back to public once)."""

    @property
    def label(self) -> str:
        return f"0x{self.uwb_address:04x}"


@dataclass(frozen=True)
class Node:
    id: int
    name: str
    devices: tuple[Device, ...]
    mavlink_system_id: int | None = None
    position: tuple[float, float] | None = None
    """Surveyed (x, y) in metres, in the user's frame; None for a free node."""
    z: float | None = None
    """Surveyed height of a fixed node, metres (z up)."""
    height_m: float | None = None
    """Configured height of a node that is not surveyed, metres (z up)."""
    height_sigma_m: float = HEIGHT_SIGMA_M
    """Standard deviation of ``z`` or ``height_m``, metres."""

    @property
    def fixed(self) -> bool:
        return self.position is not None

    @property
    def height(self) -> float:
        """The node's height from the network file (``z``, else ``height_m``, else 0), metres."""
        if self.z is not None:
            return self.z
        return self.height_m if self.height_m is not None else 0.0


@dataclass(frozen=True)
class Gauge:
    """The node ids that fix the relative frame."""

    origin: int = 0
    x_axis: int = 1
    positive_y: int = 2
    same_side: bool = False
    """Nodes that range only to ``origin`` and ``x_axis`` are taken on ``positive_y``'s side of
    their line (the paper's layouts: a square or rectangle of four nodes with five ranges). Off,
    such a node is flagged MIRROR until a range to a third node confirms its side."""


@dataclass(frozen=True)
class Network:
    nodes: tuple[Node, ...]
    gauge: Gauge = field(default_factory=Gauge)
    name: str = ""
    source: str = "<memory>"

    def __post_init__(self) -> None:
        by_uwb: dict[int, Device] = {}
        by_ble: dict[str, Device] = {}
        for node in self.nodes:
            for dev in node.devices:
                by_uwb[dev.uwb_address] = dev
                if dev.ble_address:
                    by_ble[dev.ble_address] = dev
        object.__setattr__(self, "_by_uwb", by_uwb)
        object.__setattr__(self, "_by_ble", by_ble)

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def devices(self) -> list[Device]:
        return [d for n in self.nodes for d in n.devices]

    @property
    def tags(self) -> list[Device]:
        return [d for d in self.devices if d.role == "tag"]

    @property
    def anchors(self) -> list[Device]:
        return [d for d in self.devices if d.role == "anchor"]

    def fixed_positions(self) -> dict[int, tuple[float, float]]:
        """Surveyed nodes: node id -> (x, y) in metres, in the user's frame."""
        return {n.id: n.position for n in self.nodes if n.position is not None}

    @property
    def surveyed_frame(self) -> bool:
        """True when two or more fixed nodes define the frame (the gauge is then unused)."""
        return len(self.fixed_positions()) >= 2

    def heights(self) -> list[float]:
        """Per node (by id), its height from the network file (``Node.height``), metres."""
        return [n.height for n in self.nodes]

    def height_sigmas(self) -> list[float]:
        """Per node (by id), the standard deviation of its network-file height, metres."""
        return [n.height_sigma_m for n in self.nodes]

    def device_by_uwb(self, address: int) -> Device | None:
        return self._by_uwb.get(address)  # type: ignore[attr-defined]

    def device_by_ble(self, address: str) -> Device | None:
        return self._by_ble.get(address.upper())  # type: ignore[attr-defined]

    def edge(self, tag_uwb: int, anchor_uwb: int) -> Pair | None:
        """The node pair a tag-anchor range measures; None when either device is unknown, has
        the other role, or both sit on one node."""
        tag = self._by_uwb.get(tag_uwb)  # type: ignore[attr-defined]
        anchor = self._by_uwb.get(anchor_uwb)  # type: ignore[attr-defined]
        if tag is None or anchor is None or tag.node == anchor.node or tag.role != "tag" or anchor.role != "anchor":
            return None
        return pair(tag.node, anchor.node)

    def measurable_edges(self) -> list[Pair]:
        """Every node pair some tag-anchor combination of this network can range."""
        return sorted(self.edge_counts())

    def edge_counts(self) -> dict[Pair, int]:
        """How many tag-anchor combinations range each node pair (two when both nodes carry a
        tag and an anchor); a frame averages them, so that edge's noise falls by sqrt(count)."""
        counts: dict[Pair, int] = {}
        for t in self.tags:
            for a in self.anchors:
                if t.node != a.node:
                    counts[pair(t.node, a.node)] = counts.get(pair(t.node, a.node), 0) + 1
        return counts

    def frame_sigma(self, sigma: float) -> float:
        """The standard deviation (metres) of a frame's averaged edge distance, from one range's
        ``sigma``: sigma / sqrt(count) when every measurable edge is ranged ``count`` times,
        else ``sigma`` (conservative for the edges ranged more often)."""
        counts = set(self.edge_counts().values())
        return sigma / math.sqrt(counts.pop()) if len(counts) == 1 else sigma

    def edge_sigmas(self, sigma: float) -> list[float]:
        """Per measurable edge (in ``measurable_edges`` order), the ranging standard deviation of
        a frame's averaged distance: ``sigma`` (one range, metres) / sqrt(count)."""
        counts = self.edge_counts()
        return [sigma / math.sqrt(counts[e]) for e in self.measurable_edges()]

    def to_dict(self) -> dict[str, Any]:
        """Plain data for recording headers; load_network_dict reads it back."""
        return {
            "format": NETWORK_FORMAT,
            "version": NETWORK_VERSIONS[-1],
            "name": self.name,
            "gauge": {
                "origin": self.gauge.origin,
                "x_axis": self.gauge.x_axis,
                "positive_y": self.gauge.positive_y,
                "same_side": self.gauge.same_side,
            },
            "nodes": [
                {
                    "id": n.id,
                    "name": n.name,
                    **({"mavlink_system_id": n.mavlink_system_id} if n.mavlink_system_id else {}),
                    **_node_geometry(n),
                    "devices": [
                        {
                            "role": d.role,
                            "uwb_address": d.label,
                            **({"ble_address": d.ble_address} if d.ble_address else {}),
                            **({"address_type": d.address_type} if d.address_type else {}),
                        }
                        for d in n.devices
                    ],
                }
                for n in self.nodes
            ],
        }


def _node_geometry(node: Node) -> dict[str, Any]:
    """The optional position and height keys of a node, as the network file spells them."""
    out: dict[str, Any] = {}
    if node.position is not None:
        out["position"] = list(node.position)
    if node.z is not None:
        out["z"] = node.z
    if node.height_m is not None:
        out["height_m"] = node.height_m
    if node.height_sigma_m != HEIGHT_SIGMA_M:
        out["height_sigma_m"] = node.height_sigma_m
    return out


def _position(table: Table, name: str) -> tuple[float, float] | None:
    value = table.raw(name, None)
    if value is None:
        return None
    if (not isinstance(value, list) or len(value) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
        hint = " (give the height as z = ...)" if isinstance(value, list) and len(value) == 3 else ""
        raise table.error(name, f"[x, y]: two finite numbers in metres{hint}, got {value!r}")
    return (float(value[0]), float(value[1]))


def _node_heights(nt: Table, position: tuple[float, float] | None) -> tuple[float | None, float | None, float]:
    z = nt.float("z", None, lo=-1000.0, hi=10000.0)
    if z is not None and position is None:
        raise nt.error("z", "a surveyed position = [x, y] with it (z is a fixed node's height; "
                            "give a free node's height as height_m)")
    height = nt.float("height_m", None, lo=-1000.0, hi=10000.0)
    if height is not None and z is not None:
        raise nt.error("height_m", "either z (surveyed) or height_m, not both")
    sigma = nt.float("height_sigma_m", HEIGHT_SIGMA_M, lo=0.0, hi=100.0)
    return z, height, sigma


def _uwb_address(table: Table, name: str) -> int:
    value = table.raw(name)
    if isinstance(value, str):
        try:
            value = int(value, 16 if value.lower().startswith("0x") else 10)
        except ValueError:
            raise table.error(name, f"a 16-bit address like '0x1a2b', got {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 0xFFFF:
        raise table.error(name, f"a 16-bit address (0x0000..0xffff), got {value!r}")
    return value


def load_network(path: str | Path) -> Network:
    """Read and validate a network file."""
    return load_network_dict(load_toml(path), str(path))


def load_network_dict(data: dict[str, Any], source: str = "<network>") -> Network:
    root = Table(data, source)
    check_format(root, NETWORK_FORMAT, NETWORK_VERSIONS)
    name = root.str("name", "")
    node_tables = root.tables("nodes")
    if len(node_tables) < 2:
        raise root.error("nodes", "at least two [[nodes]]")
    nodes: list[Node] = []
    ids: set[int] = set()
    uwb_seen: dict[int, str] = {}
    ble_seen: dict[str, str] = {}
    sysids: dict[int, str] = {}
    table_of: dict[int, Table] = {}
    for nt in node_tables:
        node_id = nt.int("id", lo=0, hi=len(node_tables) - 1)
        if node_id in ids:
            raise nt.error("id", f"a unique node id; {node_id} appears twice")
        ids.add(node_id)
        table_of[node_id] = nt
        node_name = nt.str("name", f"node{node_id}")
        sysid = nt.int("mavlink_system_id", None, lo=1, hi=255)
        if sysid is not None:
            if sysid in sysids:
                raise nt.error("mavlink_system_id", f"a unique system id; {sysid} is also {sysids[sysid]}")
            sysids[sysid] = nt.key("mavlink_system_id")
        devices: list[Device] = []
        dev_tables = nt.tables("devices")
        if not dev_tables:
            raise nt.error("devices", "at least one [[nodes.devices]]")
        for dt in dev_tables:
            role = dt.str("role", choices=("anchor", "tag"))
            uwb = _uwb_address(dt, "uwb_address")
            if uwb in uwb_seen:
                raise dt.error("uwb_address", f"a unique UWB address; 0x{uwb:04x} is also {uwb_seen[uwb]}")
            uwb_seen[uwb] = dt.key("uwb_address")
            ble = dt.str("ble_address", None)
            if ble is not None:
                if not _BLE_ADDRESS.match(ble):
                    raise dt.error("ble_address", f"an address like 'C4:0B:3A:1D:00:01', got {ble!r}")
                ble = ble.upper()
                if ble in ble_seen:
                    raise dt.error("ble_address", f"a unique BLE address; {ble} is also {ble_seen[ble]}")
                ble_seen[ble] = dt.key("ble_address")
            elif role == "tag":
                raise dt.error("ble_address", "a BLE address (a tag is read over BLE)")
            address_type = dt.str("address_type", None, choices=("random", "public"))
            if address_type is not None and role != "tag":
                raise dt.error("address_type", "no address_type on an anchor (only tags are connected to)")
            dt.reject_unknown()
            devices.append(Device(node_id, role, uwb, ble, address_type))
        position = _position(nt, "position")
        z, height, height_sigma = _node_heights(nt, position)
        nt.reject_unknown()
        nodes.append(Node(node_id, node_name, tuple(devices), sysid, position, z, height, height_sigma))
    nodes.sort(key=lambda n: n.id)
    fixed = [n for n in nodes if n.position is not None]
    for k, a in enumerate(fixed):
        for b in fixed[k + 1:]:
            if math.dist(a.position, b.position) < 1e-3:  # type: ignore[arg-type]
                raise table_of[b.id].error(
                    "position", f"a surveyed position apart from node {a.id}'s (both at {list(a.position)})")  # type: ignore[arg-type]
    # with two or more surveyed nodes the survey fixes the frame: the gauge keys are optional
    gt = root.table("gauge", optional=True)
    n = len(nodes)
    gauge = Gauge(
        origin=gt.int("origin", 0, lo=0, hi=n - 1),
        x_axis=gt.int("x_axis", 1, lo=0, hi=n - 1),
        positive_y=gt.int("positive_y", 2 if n > 2 else 1, lo=0, hi=n - 1),
        same_side=gt.bool("same_side", False),
    )
    gt.reject_unknown()
    if n > 2 and len({gauge.origin, gauge.x_axis, gauge.positive_y}) != 3:
        raise gt.error("positive_y", "three distinct nodes for origin, x_axis and positive_y")
    if gauge.origin == gauge.x_axis:
        raise gt.error("x_axis", "a node other than the origin")
    root.reject_unknown()
    network = Network(tuple(nodes), gauge, name, source)
    if not network.tags:
        raise root.error("nodes", "at least one device with role 'tag'")
    if not network.anchors:
        raise root.error("nodes", "at least one device with role 'anchor'")
    return network


def save_network(network: Network, path: str | Path) -> Path:
    """Write ``network`` as a network file (TOML) that load_network reads back."""
    g = network.gauge
    lines = [f'format = "{NETWORK_FORMAT}"', f"version = {NETWORK_VERSIONS[-1]}", f"name = {_quote(network.name)}",
             "", "[gauge]", f"origin = {g.origin}", f"x_axis = {g.x_axis}", f"positive_y = {g.positive_y}"]
    lines += ["same_side = true"] if g.same_side else []
    for n in network.nodes:
        lines += ["", "[[nodes]]", f"id = {n.id}", f"name = {_quote(n.name)}"]
        if n.mavlink_system_id is not None:
            lines.append(f"mavlink_system_id = {n.mavlink_system_id}")
        for key, value in _node_geometry(n).items():
            lines.append(f"{key} = {[float(v) for v in value] if isinstance(value, list) else float(value)!r}")
        for d in n.devices:
            lines += ["  [[nodes.devices]]", f'  role = "{d.role}"', f'  uwb_address = "{d.label}"']
            if d.ble_address:
                lines.append(f'  ble_address = "{d.ble_address}"')
            if d.address_type:
                lines.append(f'  address_type = "{d.address_type}"')
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def _quote(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'
