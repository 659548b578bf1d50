"""pygatt's GATTTool backend: BlueZ ``gatttool -I``, one process (and device) per tag."""

from __future__ import annotations

import logging
from typing import Any

from uwb2mav.ble.transports._pygatt import PygattTransport, translate
from uwb2mav.ble.transports.base import Adapter

log = logging.getLogger(__name__)


class GattToolTransport(PygattTransport):
    write_timeout = {"timeout": 3.0}

    def __init__(self, address: str, hci_device: str, reset: bool, cli_options: str | None) -> None:
        super().__init__(address)
        from pygatt.backends import GATTToolBackend

        self.backend = GATTToolBackend(hci_device=hci_device, cli_options=cli_options)
        self._reset = reset
        self._started = False

    def _connect_device(self, timeout_s: float) -> Any:
        if not self._started:
            try:
                self.backend.start(reset_on_start=self._reset)
            except Exception as exc:  # pexpect raises its own types when gatttool is absent
                raise translate(exc, self.address, "start gatttool") from None
            self._started = True
        return self.backend.connect(self.address, timeout=timeout_s)

    def close(self) -> None:
        self.disconnect()
        if self._started:
            self._started = False
            try:
                self.backend.stop()
            except Exception as exc:  # the gatttool process may have died already
                log.debug("%s: stop gatttool: %s", self.address, exc)


class GattToolAdapter(Adapter):
    """Spawns one ``gatttool -I`` per tag; only the first may reset the adapter.

    ``reset_adapter`` restarts bluetoothd and resets the HCI device (needs sudo) before
    the first connection; later connections never reset, since a reset drops the others.
    """

    name = "gatttool"

    def __init__(self, hci_device: str = "hci0", reset_adapter: bool = False, cli_options: str | None = None) -> None:
        self.hci_device = hci_device
        self._reset_pending = reset_adapter
        self.cli_options = cli_options

    def transport(self, address: str) -> GattToolTransport:
        reset, self._reset_pending = self._reset_pending, False
        return GattToolTransport(address, self.hci_device, reset, self.cli_options)

    def scan(self, timeout_s: float = 5.0) -> list[tuple[str, str | None]]:
        """``hcitool lescan`` through pygatt (needs root or cap_net_raw on hcitool)."""
        from pygatt.backends import GATTToolBackend

        try:
            found = GATTToolBackend(hci_device=self.hci_device).scan(timeout=timeout_s)
        except Exception as exc:  # pexpect and BLEError alike
            raise translate(exc, self.hci_device, "scan") from None
        return [(d["address"].upper(), d.get("name")) for d in found]
