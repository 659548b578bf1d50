"""pygatt's BGAPI backend: a Silicon Labs BLED112 dongle serving several tags."""

from __future__ import annotations

import threading
from typing import Any

from uwb2mav.ble.transports._pygatt import PygattTransport, translate
from uwb2mav.ble.transports.base import Adapter


class BgapiTransport(PygattTransport):
    def __init__(self, address: str, adapter: BgapiAdapter) -> None:
        super().__init__(address)
        self._adapter = adapter

    def _connect_device(self, timeout_s: float) -> Any:
        return self._adapter.connect(self.address, timeout_s)


class BgapiAdapter(Adapter):
    """One BGAPI backend (one serial port) shared by every tag's transport."""

    name = "bgapi"

    def __init__(self, serial_port: str | None = None, reset_adapter: bool = True) -> None:
        from pygatt.backends import BGAPIBackend

        self.backend = BGAPIBackend(serial_port=serial_port)
        self._reset = reset_adapter
        self._started = False
        self._lock = threading.Lock()

    def connect(self, address: str, timeout_s: float) -> Any:
        with self._lock:
            if not self._started:
                try:
                    self.backend.start(reset=self._reset)
                except Exception as exc:  # serial and BGAPI errors of many types
                    raise translate(exc, address, "start BGAPI adapter") from None
                self._started = True
            return self.backend.connect(address, timeout=timeout_s)

    def scan(self, timeout_s: float = 5.0) -> list[tuple[str, str | None]]:
        with self._lock:
            if not self._started:
                self.backend.start(reset=self._reset)
                self._started = True
            found = self.backend.scan(timeout=timeout_s)
        return [(d["address"].upper(), d.get("name")) for d in found]

    def transport(self, address: str) -> BgapiTransport:
        return BgapiTransport(address, self)

    def close(self) -> None:
        if self._started:
            self._started = False
            self.backend.stop()
