"""pygatt's BGAPI backend: a Silicon Labs BLED112 dongle serving several tags."""

from __future__ import annotations

import os
import threading
from typing import Any

from uwb2mav.ble.transports._pygatt import PygattTransport, address_type_enum, translate
from uwb2mav.ble.transports.base import Adapter, AdapterUnavailable

HINT = ("plug in a BLED112 dongle and name its port (ble://bgapi?port=/dev/ttyACM0, scan --port), "
        "or use another backend: ble://gatttool (BlueZ) or ble://bumble?transport=usb:0")


class BgapiTransport(PygattTransport):
    def __init__(self, address: str, adapter: BgapiAdapter) -> None:
        super().__init__(address)
        self._adapter = adapter

    def _connect_device(self, timeout_s: float, address_type: str) -> Any:
        return self._adapter.connect(self.address, timeout_s, address_type)


def find_dongle(serial_port: str | None) -> str:
    """The dongle's serial port: ``serial_port`` if it exists, else the first BLED112 on USB.

    Raises AdapterUnavailable (with what to do) when there is none.
    """
    if serial_port is not None:
        if not os.path.exists(serial_port):
            raise AdapterUnavailable(f"bgapi: serial port {serial_port} does not exist: {HINT}")
        return serial_port
    try:
        from pygatt.backends.bgapi.bgapi import BLED112_PRODUCT_ID, BLED112_VENDOR_ID
        from pygatt.backends.bgapi.util import find_usb_serial_devices

        found = find_usb_serial_devices(vendor_id=BLED112_VENDOR_ID, product_id=BLED112_PRODUCT_ID)
    except Exception as exc:  # pyserial's port listing failing on this platform
        raise AdapterUnavailable(f"bgapi: cannot list serial ports ({exc}): {HINT}") from None
    if not found:
        raise AdapterUnavailable(f"bgapi: no BLED112 dongle found on USB: {HINT}")
    return str(found[0].port_name)


class BgapiAdapter(Adapter):
    """One BGAPI backend (one serial port) shared by every tag's transport.

    A missing port or dongle is refused at construction (AdapterUnavailable); a dongle
    that is there but fails to start is a transient error, retried by the acquisition.
    """

    name = "bgapi"

    def __init__(self, serial_port: str | None = None, reset_adapter: bool = True) -> None:
        from pygatt.backends import BGAPIBackend

        self.serial_port = find_dongle(serial_port)
        self.backend = BGAPIBackend(serial_port=self.serial_port)
        self._reset = reset_adapter
        self._started = False
        self._lock = threading.Lock()

    def _start(self, address: str) -> None:
        if self._started:
            return
        try:
            self.backend.start(reset=self._reset)
        except Exception as exc:  # serial and BGAPI errors of many types
            if not os.path.exists(self.serial_port):
                raise AdapterUnavailable(f"bgapi: serial port {self.serial_port} is gone: {HINT}") from None
            raise translate(exc, address, "start BGAPI adapter") from None
        self._started = True

    def connect(self, address: str, timeout_s: float, address_type: str = "random") -> Any:
        kind = address_type_enum(address_type)
        with self._lock:
            self._start(address)
            return self.backend.connect(address, timeout=timeout_s, address_type=kind)

    def scan(self, timeout_s: float = 5.0) -> list[tuple[str, str | None]]:
        with self._lock:
            self._start(self.serial_port)
            try:
                found = self.backend.scan(timeout=timeout_s)
            except Exception as exc:  # BGAPI errors
                raise translate(exc, self.serial_port, "scan") from None
        return [(d["address"].upper(), d.get("name")) for d in found]

    def transport(self, address: str) -> BgapiTransport:
        return BgapiTransport(address, self)

    def close(self) -> None:
        if self._started:
            self._started = False
            self.backend.stop()
