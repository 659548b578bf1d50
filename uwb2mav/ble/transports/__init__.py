"""BLE transports: one public contract, backends imported lazily by name.

``open_adapter("gatttool")`` (BlueZ gatttool through pygatt, one process per tag),
``open_adapter("bgapi", serial_port=...)`` (pygatt BGAPI, several tags on one dongle),
``open_adapter("bumble", transport="usb:0")`` (bumble's own BLE stack; the ``bumble`` extra).
Third-party backends register under the ``uwb2mav.transports`` entry-point group.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any

from uwb2mav.ble.transports.base import Adapter, AdapterUnavailable, ConnectFailed, NotificationCallback, Transport
from uwb2mav.errors import TransportError

_BUILTIN = {
    "gatttool": "uwb2mav.ble.transports.gatttool:GattToolAdapter",
    "bgapi": "uwb2mav.ble.transports.bgapi:BgapiAdapter",
    "bumble": "uwb2mav.ble.transports.bumble:BumbleAdapter",
}


def available_backends() -> list[str]:
    names = set(_BUILTIN)
    names.update(ep.name for ep in entry_points(group="uwb2mav.transports"))
    return sorted(names)


def open_adapter(kind: str, **options: Any) -> Adapter:
    """Open the BLE adapter of backend ``kind`` with backend-specific ``options``."""
    target = _BUILTIN.get(kind)
    if target is None:
        for ep in entry_points(group="uwb2mav.transports"):
            if ep.name == kind:
                return ep.load()(**options)
        raise TransportError(
            f"unknown BLE transport {kind!r} (expected one of {', '.join(available_backends())})"
        )
    module_name, _, attr = target.partition(":")
    cls = getattr(importlib.import_module(module_name), attr)
    return cls(**options)


__all__ = ["Adapter", "AdapterUnavailable", "ConnectFailed", "NotificationCallback", "Transport",
           "available_backends", "open_adapter"]
