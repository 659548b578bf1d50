"""Network descriptions for simulations."""

from __future__ import annotations

from collections.abc import Collection

from uwb2mav.network import Network, load_network_dict


def compound_network(n_nodes: int, name: str = "", vehicles: Collection[int] | None = None) -> Network:
    """Every node an anchor and a tag; the nodes in ``vehicles`` (default: all) are vehicles with
    system id node + 1, the others ground modules (no system id, at the default height 0 m)."""
    nodes = []
    for k in range(n_nodes):
        vehicle = vehicles is None or k in vehicles
        nodes.append({
            "id": k, "name": f"uav{k}" if vehicle else f"ground{k}",
            **({"mavlink_system_id": k + 1} if vehicle else {}),
            "devices": [
                {"role": "anchor", "uwb_address": f"0x{0x2000 + k:04x}"},
                {"role": "tag", "uwb_address": f"0x{0x3000 + k:04x}",
                 "ble_address": f"D1:00:00:00:{k // 256:02X}:{k % 256:02X}"},
            ],
        })
    return load_network_dict({"format": "uwb2mav-network", "version": 1, "name": name or f"{n_nodes} compound nodes",
                              "nodes": nodes})
