"""Simulated DWM1001 tags as BLE peripherals on a real BLE stack (bumble).

Each tag is a bumble Device on a shared ``LocalLink`` serving the network-node service at
its real UUIDs and value layouts (Location Data read and notify, Location Data Mode,
Operation Mode, Update Rate, Device Info), advertising as ``DW<uwb address>``, and
notifying Location Data from a SimulatedTag at its update rate. Writing Location Data Mode
changes what it sends, as the firmware does. Faults on demand: ``disconnect``,
``stall`` (stop notifying until re-subscribed), ``hang`` (stop notifying for a time while
the link stays up and CCCD writes are still answered, as when the application hangs but
the nRF52's SoftDevice keeps serving ATT: a resubscribe does not cure it; with
``survives_reconnect=False`` a new connection does), ``reboot`` into another mode,
``refuse_mtu`` (stay at 23).

Every coroutine runs on the loop of the BumbleAdapter that shares the link.
"""

from __future__ import annotations

import asyncio
from typing import Any

from bumble.controller import Controller
from bumble.core import AdvertisingData
from bumble.device import Device
from bumble.gatt import Characteristic, CharacteristicValue, Service
from bumble.hci import Address
from bumble.host import Host
from bumble.transport.common import AsyncPipeSink

from uwb2mav.ble import dwm1001 as dwm

from .dwm_network import SimulatedTag

R, W, N = Characteristic.Properties.READ, Characteristic.Properties.WRITE, Characteristic.Properties.NOTIFY
RW = Characteristic.READABLE | Characteristic.WRITEABLE


class DwmPeripheral:
    """One simulated tag on ``link``; ``start`` on the adapter's loop."""

    def __init__(self, link: Any, tag: SimulatedTag) -> None:
        self.tag = tag
        self.address = tag.device.ble_address or "C0:00:00:00:00:00"
        self.controller = Controller(f"dwm-{self.address}", link=link, public_address=self.address)
        self.device = Device(address=Address(self.address), host=Host(self.controller, AsyncPipeSink(self.controller)))
        self.device.name = f"DW{tag.device.uwb_address:04X}"
        self.device.advertising_data = bytes(AdvertisingData([
            (AdvertisingData.FLAGS, bytes([0x06])),
            (AdvertisingData.COMPLETE_LOCAL_NAME, self.device.name.encode()),
        ]))
        self.location = Characteristic(dwm.LOCATION_DATA_UUID, R | N, Characteristic.READABLE, b"")
        self.mode_char = Characteristic(dwm.LOCATION_DATA_MODE_UUID, R | W, RW,
                                        CharacteristicValue(read=lambda _c: dwm.encode_location_data_mode(
                                            self.tag.mode), write=self._write_mode))
        op = dwm.encode_operation_mode(dwm.OperationMode(role="tag"))
        info = dwm.encode_device_info(dwm.DeviceInfo(0xDECA000000000000 | tag.device.uwb_address, 0x2A,
                                                     0x01030001, 0x01030001, 0, 0, 0))
        self.device.add_service(Service(dwm.NETWORK_NODE_SERVICE_UUID, [
            Characteristic(dwm.OPERATION_MODE_UUID, R | W, RW, op),
            self.mode_char,
            self.location,
            Characteristic(dwm.UPDATE_RATE_UUID, R | W, RW, dwm.encode_update_rate(dwm.UpdateRate())),
            Characteristic(dwm.DEVICE_INFO_UUID, R, Characteristic.READABLE, info),
        ]))
        self.stalled = False
        self.hung_until = 0.0
        self._hang_ends_on_disconnect = False
        self.notified = 0
        self._task: asyncio.Task | None = None
        self._advertising: asyncio.Task | None = None
        self._stopping = False
        self.t0 = 0.0
        self.device.on("connection", self._on_connection)

    def _write_mode(self, _connection: Any, value: bytes) -> None:
        self.tag.mode = dwm.decode_location_data_mode(value)

    def _on_connection(self, connection: Any) -> None:
        connection.on("disconnection", self._readvertise)

    def _readvertise(self, *_args: Any) -> None:
        if self._hang_ends_on_disconnect:
            self.hung_until = 0.0
        if not self._stopping:
            self._advertising = asyncio.get_running_loop().create_task(self.device.start_advertising())

    async def start(self) -> None:
        await self.device.power_on()
        await self.device.start_advertising()
        self.t0 = asyncio.get_running_loop().time()
        self.tag.next_t = self.tag.t0 = 0.0
        self._task = asyncio.get_running_loop().create_task(self._notify_loop())

    async def _notify_loop(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(max(0.0, self.tag.next_t - (loop.time() - self.t0)))
            for _t, value in self.tag.step(loop.time() - self.t0):
                self.location.value = value
                if self.stalled or loop.time() < self.hung_until:
                    continue
                if self.device.connections:
                    await self.device.notify_subscribers(self.location, value)
                    self.notified += 1

    # --- faults ---------------------------------------------------------------------------
    async def disconnect(self) -> None:
        for connection in list(self.device.connections.values()):
            await connection.disconnect()

    def stall(self) -> None:
        """Stop notifying until the central writes the CCCD again."""
        self.stalled = True

        def resume(*_args: Any) -> None:
            self.stalled = False

        self.device.gatt_server.once("characteristic_subscription", resume)

    def hang(self, duration_s: float, survives_reconnect: bool = True) -> None:
        """Notify nothing for ``duration_s`` (or until the link ends, without ``survives_reconnect``)."""
        self.hung_until = asyncio.get_running_loop().time() + duration_s
        self._hang_ends_on_disconnect = not survives_reconnect

    def reboot(self, mode: dwm.LocationDataMode) -> None:
        self.tag.mode = mode

    def refuse_mtu(self) -> None:
        self.device.gatt_server.max_mtu = dwm.DEFAULT_ATT_MTU

    async def stop(self) -> None:
        """Stop notifying and disconnect, without advertising again: a command still in flight at
        the adapter's shutdown would have its answer arrive for a cancelled request."""
        self._stopping = True
        if self._task is not None:
            self._task.cancel()
        if self._advertising is not None and not self._advertising.done():
            try:
                await asyncio.wait_for(self._advertising, 1.0)
            except Exception:  # the controller may be gone
                pass
        for connection in list(self.device.connections.values()):
            try:
                await asyncio.wait_for(connection.disconnect(), 1.0)
            except Exception:  # the central may already have gone
                pass
