"""The transport contract every BLE backend implements."""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Callable

from uwb2mav.errors import TransportError

NotificationCallback = Callable[[bytes, float, float], None]
"""Called with (payload, receive time on the monotonic clock, receive wall time)."""

ADDRESS_TYPES = ("random", "public")
"""BLE address types a connect can name; DWM1001 (nRF52) modules use random static addresses."""


_LOCK_CREATION = threading.Lock()


class ConnectSlot:
    """A first-come first-served lock: the adapter's one LE connect in flight.

    Linux before the hci_sync rework (net/bluetooth/hci_conn.c ``hci_connect_le``: "the
    controller supports only one LE connection attempt at a time, we return -EBUSY if there
    is any connection attempt running") refuses a second connect; newer kernels queue it.
    Serialising here serves both, and in arrival order, so that no tag waits behind repeats.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._next = 0
        self._serving = 0

    @property
    def waiting(self) -> int:
        """Connects queued behind the one in flight."""
        with self._cond:
            return max(0, self._next - self._serving - 1)

    def __enter__(self) -> ConnectSlot:
        with self._cond:
            ticket = self._next
            self._next += 1
            while ticket != self._serving:
                self._cond.wait()
        return self

    def __exit__(self, *exc: object) -> None:
        with self._cond:
            self._serving += 1
            self._cond.notify_all()


class AdapterUnavailable(TransportError):
    """The adapter cannot work at all (program, dongle or serial port missing): retrying cannot help.

    The message says what to install or which option to use.
    """


class ConnectFailed(TransportError):
    """The controller or the peer answered a connect with an error (``errno`` as BlueZ prints it).

    ``errno`` 16 (EBUSY): another LE connect is in flight on the adapter; 111 (ECONNREFUSED):
    the peer refused, e.g. for the wrong address type.
    """

    def __init__(self, message: str, errno: int | None = None) -> None:
        super().__init__(message)
        self.errno = errno

    @property
    def refused(self) -> bool:
        return self.errno == 111

    @property
    def busy(self) -> bool:
        return self.errno == 16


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
    def connect(self, timeout_s: float = 10.0, address_type: str = "random") -> None:
        """Connect with ``address_type`` ("random" or "public"); raise ConnectFailed on an error answer."""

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
    _connect_lock: ConnectSlot | None = None

    @property
    def connect_lock(self) -> ConnectSlot:
        """Held for each LE connect: one in flight per adapter (older kernels answer a second with EBUSY)."""
        with _LOCK_CREATION:
            if self._connect_lock is None:
                self._connect_lock = ConnectSlot()
            return self._connect_lock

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
