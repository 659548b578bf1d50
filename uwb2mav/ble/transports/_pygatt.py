"""Shared pieces of the pygatt-based transports."""

from __future__ import annotations

import logging
import re
import time
from typing import Any

from uwb2mav.ble.transports.base import ADDRESS_TYPES, NotificationCallback, Transport
from uwb2mav.errors import TransportError

log = logging.getLogger(__name__)


def translate(exc: Exception, address: str, action: str) -> TransportError:
    """A TransportError naming the device, the action and pygatt's error, its long floats cut
    to centiseconds ("Timed out connecting to X after 4.999997346996679 seconds" -> "5.00")."""
    said = re.sub(r"\d+\.\d{3,}", lambda m: f"{float(m.group()):.2f}", str(exc))
    return TransportError(f"{address}: {action} failed: {exc.__class__.__name__}: {said}")


def address_type_enum(address_type: str) -> Any:
    """pygatt's BLEAddressType member for "random" or "public"."""
    from pygatt.backends import BLEAddressType

    if address_type not in ADDRESS_TYPES:
        raise TransportError(f"address type {address_type!r}: expected one of {', '.join(ADDRESS_TYPES)}")
    return BLEAddressType[address_type]


class PygattTransport(Transport):
    """A Transport over a pygatt BLEDevice; subclasses supply the backend."""

    backend: Any
    write_timeout: dict[str, float] = {}
    """Extra keyword for pygatt writes (GATTTool waits 30 s for an answer by default)."""

    def __init__(self, address: str) -> None:
        super().__init__(address)
        self._device: Any = None
        self._handles: dict[Any, Any] | None = None
        self._callbacks: dict[str, NotificationCallback] = {}

    @property
    def connected(self) -> bool:
        return self._device is not None and getattr(self._device, "_connected", True)

    def _connect_device(self, timeout_s: float, address_type: str) -> Any:
        raise NotImplementedError

    def connect(self, timeout_s: float = 10.0, address_type: str = "random") -> None:
        import pygatt

        try:
            self._device = self._connect_device(timeout_s, address_type)
            if self._handles is not None:
                # Handles of a device's GATT table do not change between connections;
                # reusing them skips pygatt's discovery pass.
                self._device._characteristics = dict(self._handles)
            else:
                self._handles = dict(self._device.discover_characteristics())
        except (pygatt.exceptions.BLEError, OSError) as exc:
            self._drop_device()
            raise translate(exc, self.address, "connect") from None
        except TransportError:
            self._drop_device()
            raise

    def _drop_device(self) -> None:
        self._device = None

    def _require(self) -> Any:
        if self._device is None:
            raise TransportError(f"{self.address}: not connected")
        return self._device

    def request_mtu(self, mtu: int) -> int | None:
        import pygatt

        dev = self._require()
        try:
            return int(dev.exchange_mtu(mtu))
        except NotImplementedError:
            return None
        except (pygatt.exceptions.BLEError, ValueError) as exc:
            log.warning("%s: MTU exchange failed (%s); staying at the default MTU", self.address, exc)
            return None

    def subscribe(self, uuid: str, callback: NotificationCallback) -> None:
        """Register the callback, then write the CCCD.

        pygatt's own ``subscribe`` holds the device lock while it waits for the write's answer,
        and its notification dispatch takes the same lock: a notification printed before the
        answer would stall the receiver until the write times out. Registering directly avoids that.
        """
        import pygatt

        dev = self._require()
        self._callbacks[uuid] = callback

        def on_value(_handle: int, value: bytearray) -> None:
            callback(bytes(value), time.monotonic(), time.time())

        try:
            handle = dev.get_handle(uuid)
            dev._callbacks[handle].add(on_value)
            dev.char_write_handle(handle + 1, bytearray(b"\x01\x00"), wait_for_response=True, **self.write_timeout)
        except pygatt.exceptions.BLEError as exc:
            raise translate(exc, self.address, f"subscribe to {uuid}") from None

    def resubscribe(self, uuid: str) -> None:
        import pygatt

        dev = self._require()
        try:
            handle = dev.get_handle(uuid)
            dev.char_write_handle(
                handle + 1, bytearray(b"\x01\x00"), wait_for_response=True, **self.write_timeout
            )
        except pygatt.exceptions.BLEError as exc:
            raise translate(exc, self.address, f"resubscribe to {uuid}") from None

    def read(self, uuid: str) -> bytes:
        import pygatt

        dev = self._require()
        try:
            return bytes(dev.char_read(uuid))
        except pygatt.exceptions.BLEError as exc:
            raise translate(exc, self.address, f"read {uuid}") from None

    def write(self, uuid: str, value: bytes) -> None:
        import pygatt

        dev = self._require()
        try:
            dev.char_write(uuid, bytearray(value), wait_for_response=True)
        except pygatt.exceptions.BLEError as exc:
            raise translate(exc, self.address, f"write {uuid}") from None

    def disconnect(self) -> None:
        dev, self._device = self._device, None
        if dev is None:
            return
        try:
            dev.disconnect()
        except Exception as exc:  # the link may already be gone; nothing to recover
            log.debug("%s: disconnect: %s", self.address, exc)
