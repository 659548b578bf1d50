"""Network descriptions for simulations."""

from __future__ import annotations

from uwb2mav.network import Network, load_network_dict


def compound_network(n_nodes: int, name: str = "") -> Network:
    """Every node an anchor and a tag (and a vehicle with system id node + 1)."""
    nodes = []
    for k in range(n_nodes):
        nodes.append({
            "id": k, "name": f"uav{k}", "mavlink_system_id": k + 1,
            "devices": [
                {"role": "anchor", "uwb_address": f"0x{0x2000 + k:04x}"},
                {"role": "tag", "uwb_address": f"0x{0x3000 + k:04x}",
                 "ble_address": f"D1:00:00:00:{k // 256:02X}:{k % 256:02X}"},
            ],
        })
    return load_network_dict({"format": "uwb2mav-network", "version": 1, "name": name or f"{n_nodes} compound nodes",
                              "nodes": nodes})
