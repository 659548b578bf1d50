"""The transport contract every BLE backend implements."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable

from uwb2mav.errors import TransportError

NotificationCallback = Callable[[bytes, float, float], None]
"""Called with (payload, receive time on the monotonic clock, receive wall time)."""


class Transport(ABC):
    """One BLE connection to one DWM1001 device, known by its BLE address.

    Methods block; errors are raised as TransportError. Callbacks run on a backend thread.
    """

    def __init__(self, address: str) -> None:
        self.address = address.upper()

    @property
    @abstractmethod
    def connected(self) -> bool: ...

    @abstractmethod
    def connect(self, timeout_s: float = 10.0) -> None: ...

    @abstractmethod
    def request_mtu(self, mtu: int) -> int | None:
        """Exchange the ATT MTU; return the agreed value, or None if the backend cannot."""

    @abstractmethod
    def subscribe(self, uuid: str, callback: NotificationCallback) -> None:
        """Enable notifications of characteristic ``uuid`` (writes its CCCD)."""

    @abstractmethod
    def resubscribe(self, uuid: str) -> None:
        """Write the CCCD again without re-registering the callback (stalled stream)."""

    @abstractmethod
    def read(self, uuid: str) -> bytes: ...

    @abstractmethod
    def write(self, uuid: str, value: bytes) -> None: ...

    @abstractmethod
    def disconnect(self) -> None:
        """Drop the connection; never raises for an already-lost link."""

    def close(self) -> None:
        """Release every resource (processes, threads). The default disconnects."""
        self.disconnect()


class Adapter(ABC):
    """A BLE adapter that hands out transports to devices."""

    name: str = "?"

    @abstractmethod
    def transport(self, address: str) -> Transport: ...

    def scan(self, timeout_s: float = 5.0) -> list[tuple[str, str | None]]:
        """Advertising devices as (BLE address, name); backends that cannot scan raise."""
        raise TransportError(f"the {self.name} transport cannot scan; list the devices in a network file")

    def close(self) -> None:
        """Release the adapter; transports it gave out must already be closed."""

    def __enter__(self) -> Adapter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
