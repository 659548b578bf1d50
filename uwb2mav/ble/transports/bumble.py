"""A Transport on bumble, a complete BLE stack in Python.

One controller serves several tags at once: a USB HCI dongle opened by bumble's transport
name (``usb:0``, ``serial:/dev/ttyUSB0``, ...), or, in tests and simulations, a controller
on an in-process ``LocalLink`` shared with simulated peripherals. bumble runs on an asyncio
loop in a thread of its own; the Transport methods block on it.

Choose it over pygatt for several tags on one adapter (GATTTool runs one process per
tag), without BlueZ, and with explicit MTU control. A USB dongle must be detached from the
kernel's Bluetooth driver and readable by the user: a udev rule such as
``SUBSYSTEM=="usb", ATTR{idVendor}=="0a12", ATTR{idProduct}=="0001", MODE="0666"`` and
``hciconfig hci0 down`` (or ``rmmod btusb``) before starting.
"""

from __future__ import annotations

import asyncio
import functools
import threading
import time
from collections.abc import Coroutine
from typing import Any, TypeVar

from uwb2mav.ble.transports.base import ADDRESS_TYPES, Adapter, AdapterUnavailable, NotificationCallback, Transport
from uwb2mav.errors import TransportError

T = TypeVar("T")


class BumbleAdapter(Adapter):
    name = "bumble"

    def __init__(self, transport: str | None = None, link: Any = None, address: str = "F0:F0:F0:F0:F0:F0",
                 timeout_s: float = 10.0) -> None:
        if (transport is None) == (link is None):
            raise TransportError("bumble transport: give a transport name (usb:0) or a LocalLink, not both")
        self.timeout_s = timeout_s
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="bumble", daemon=True)
        self._thread.start()
        self._hci: Any = None
        self.device = self.run(self._open(transport, link, address))
        self._aconnect = self.run(self._lock())

    @staticmethod
    async def _lock() -> asyncio.Lock:
        """A controller makes one LE connection at a time: connects queue on this."""
        return asyncio.Lock()

    async def _open(self, transport: str | None, link: Any, address: str) -> Any:
        from bumble.device import Device
        from bumble.hci import Address
        from bumble.host import Host
        from bumble.transport import open_transport
        from bumble.transport.common import AsyncPipeSink

        if link is not None:
            controller = _link_controller_class()("uwb2mav", link=link, public_address=address)
            device = Device(address=Address(address), host=Host(controller, AsyncPipeSink(controller)))
        else:
            try:
                self._hci = await open_transport(transport)  # type: ignore[arg-type]
            except Exception as exc:  # bumble raises many kinds for a missing or busy dongle
                raise AdapterUnavailable(
                    f"bumble: cannot open {transport} ({exc.__class__.__name__}: {exc}): plug in a USB HCI dongle "
                    "free of the kernel's driver (sudo hciconfig hci0 down) and readable by your user, name it "
                    "(usb:0, usb:VID:PID, serial:/dev/ttyUSB0), or use ble://gatttool (BlueZ)") from None
            device = Device.with_hci("uwb2mav", Address(address), self._hci.source, self._hci.sink)
        await device.power_on()
        return device

    def run(self, coro: Coroutine[Any, Any, T], timeout_s: float | None = None) -> T:
        """Run ``coro`` on the bumble loop and wait for it."""
        future = asyncio.run_coroutine_threadsafe(coro, self.loop)
        try:
            return future.result(timeout_s or self.timeout_s)
        except TimeoutError:
            future.cancel()
            raise TransportError("bumble: operation timed out") from None

    def transport(self, address: str) -> BumbleTransport:
        return BumbleTransport(address, self)

    def scan(self, timeout_s: float = 5.0) -> list[tuple[str, str | None]]:
        """Active LE scan for ``timeout_s``: (address, complete local name or None) per advertiser."""
        from bumble.core import AdvertisingData

        found: dict[str, str | None] = {}

        def on_advertisement(adv: Any) -> None:
            name = adv.data.get(AdvertisingData.COMPLETE_LOCAL_NAME)
            address = str(adv.address).split("/")[0].upper()
            if name is not None or address not in found:
                found[address] = name.decode(errors="replace") if isinstance(name, bytes) else name

        async def go() -> None:
            self.device.on("advertisement", on_advertisement)
            try:
                await self.device.start_scanning(filter_duplicates=False)
                await asyncio.sleep(timeout_s)
                await self.device.stop_scanning()
            finally:
                self.device.remove_listener("advertisement", on_advertisement)

        try:
            self.run(go(), timeout_s + 5.0)
        except TransportError:
            raise
        except Exception as exc:  # HCI errors of the controller
            raise TransportError(f"bumble: scan failed: {exc.__class__.__name__}: {exc}") from None
        return sorted(found.items())

    @property
    def closed(self) -> bool:
        return not self.loop.is_running()

    def close(self) -> None:
        if self.closed:
            return

        async def shutdown() -> None:
            try:
                await asyncio.wait_for(self.device.power_off(), 2.0)
            except Exception:  # already gone
                pass
            if self._hci is not None:
                await self._hci.close()
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

        try:
            self.run(shutdown(), 5.0)
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(timeout=3.0)


@functools.cache
def _link_controller_class() -> type:
    """bumble's in-process ``Controller`` with LE Create Connection Cancel as the Core spec has
    it (Vol 4, Part E, 7.8.13), which bumble's own leaves out (it answers success and keeps
    the connection pending, so every later connect is refused with Command Disallowed): the
    pending connection ends, Command Complete says success, and an LE Connection Complete
    event follows with status Unknown Connection Identifier (0x02), which ends the host's
    connect. With no connection pending, the command is disallowed (0x0C). A real controller
    behind ``usb:0`` does this itself; the class is used only on a ``LocalLink``."""
    from bumble import hci
    from bumble.controller import Controller

    class LinkController(Controller):
        def on_hci_le_create_connection_cancel_command(self, _command: Any) -> Any:
            pending = self.pending_le_connection
            if pending is None:
                return hci.HCI_StatusReturnParameters(hci.HCI_ErrorCode.COMMAND_DISALLOWED_ERROR)
            self.pending_le_connection = None
            event = hci.HCI_LE_Connection_Complete_Event(
                status=hci.HCI_ErrorCode.UNKNOWN_CONNECTION_IDENTIFIER_ERROR, connection_handle=0,
                role=hci.Role.CENTRAL, peer_address_type=pending.peer_address.address_type,
                peer_address=pending.peer_address, connection_interval=0, peripheral_latency=0,
                supervision_timeout=0, central_clock_accuracy=0)
            asyncio.get_running_loop().call_soon(self.send_hci_packet, event)  # after the Command Complete
            return hci.HCI_StatusReturnParameters(hci.HCI_ErrorCode.SUCCESS)

    return LinkController


class BumbleTransport(Transport):
    def __init__(self, address: str, adapter: BumbleAdapter) -> None:
        super().__init__(address)
        self.adapter = adapter
        self._connection: Any = None
        self._peer: Any = None
        self._chars: dict[str, Any] = {}
        self._callbacks: dict[str, Any] = {}

    @property
    def connected(self) -> bool:
        return self._connection is not None

    def _forget(self, *_args: Any) -> None:
        self._connection = None
        self._peer = None

    def connect(self, timeout_s: float = 10.0, address_type: str = "random") -> None:
        if address_type not in ADDRESS_TYPES:
            raise TransportError(f"address type {address_type!r}: expected one of {', '.join(ADDRESS_TYPES)}")

        async def go() -> None:
            from bumble.core import UUID
            from bumble.device import Peer
            from bumble.hci import Address

            kind = Address.RANDOM_DEVICE_ADDRESS if address_type == "random" else Address.PUBLIC_DEVICE_ADDRESS
            from bumble.core import PhysicalTransport
            from bumble.core import TimeoutError as BumbleTimeout
            from bumble.hci import HCI_Error, HCI_ErrorCode

            peer_address = Address(self.address, kind)
            async with self.adapter._aconnect:
                try:
                    connection = await self.adapter.device.connect(peer_address, timeout=timeout_s)
                except BumbleTimeout:  # the controller was told to cancel the create-connection
                    raise TransportError(f"{self.address}: connect failed: no answer within {timeout_s:g} s (out of "
                                         "range, powered off, or connected to another central)") from None
                except HCI_Error as exc:
                    # the connection completed just as the timeout sent its cancel, which the controller
                    # then disallows (Core spec Vol 4, Part E, 7.8.13): the connection is there to use
                    connection = self.adapter.device.find_connection_by_bd_addr(peer_address, PhysicalTransport.LE)
                    if exc.error_code != HCI_ErrorCode.COMMAND_DISALLOWED_ERROR or connection is None:
                        raise
            connection.on("disconnection", self._forget)
            peer = Peer(connection)
            await peer.discover_services()
            await peer.discover_characteristics()
            self._chars = {}
            for uuid in self._known_uuids():
                found = peer.get_characteristics_by_uuid(UUID(uuid))
                if found:
                    self._chars[uuid] = found[0]
            self._connection, self._peer = connection, peer

        try:
            self.adapter.run(go(), 2 * timeout_s + 5)
        except TransportError:
            raise
        except Exception as exc:  # bumble's connection and ATT errors
            raise TransportError(f"{self.address}: connect failed: {exc.__class__.__name__}: {exc}") from None

    @staticmethod
    def _known_uuids() -> list[str]:
        from uwb2mav.ble import dwm1001 as dwm

        return [dwm.LOCATION_DATA_UUID, dwm.LOCATION_DATA_MODE_UUID, dwm.OPERATION_MODE_UUID, dwm.UPDATE_RATE_UUID,
                dwm.DEVICE_INFO_UUID, dwm.NETWORK_ID_UUID]

    def _char(self, uuid: str) -> Any:
        if self._peer is None:
            raise TransportError(f"{self.address}: not connected")
        char = self._chars.get(uuid)
        if char is None:
            raise TransportError(f"{self.address}: no characteristic {uuid}")
        return char

    def _call(self, what: str, coro: Coroutine[Any, Any, T]) -> T:
        try:
            return self.adapter.run(coro)
        except TransportError:
            raise
        except Exception as exc:  # ATT errors, disconnection mid-request
            raise TransportError(f"{self.address}: {what} failed: {exc.__class__.__name__}: {exc}") from None

    def request_mtu(self, mtu: int) -> int | None:
        if self._peer is None:
            raise TransportError(f"{self.address}: not connected")
        return int(self._call("MTU exchange", self._peer.request_mtu(mtu)))

    def subscribe(self, uuid: str, callback: NotificationCallback) -> None:
        char = self._char(uuid)

        def on_value(value: bytes) -> None:
            callback(bytes(value), time.monotonic(), time.time())

        self._callbacks[uuid] = on_value
        self._call(f"subscribe to {uuid}", self._peer.subscribe(char, on_value))

    def resubscribe(self, uuid: str) -> None:
        char = self._char(uuid)
        on_value = self._callbacks.get(uuid)

        async def again() -> None:
            await self._peer.unsubscribe(char, on_value)
            await self._peer.subscribe(char, on_value)

        self._call(f"resubscribe to {uuid}", again())

    def read(self, uuid: str) -> bytes:
        char = self._char(uuid)
        return bytes(self._call(f"read {uuid}", self._peer.read_value(char)))

    def write(self, uuid: str, value: bytes) -> None:
        char = self._char(uuid)
        self._call(f"write {uuid}", self._peer.write_value(char, value, with_response=True))

    def disconnect(self) -> None:
        connection, self._connection, self._peer = self._connection, None, None
        if connection is None:
            return
        try:
            self.adapter.run(connection.disconnect(), 3.0)
        except Exception:  # the link may already be gone
            pass
