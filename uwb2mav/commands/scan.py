"""``uwb2mav scan``: find DWM1001 devices and show their role, mode and update rate."""

from __future__ import annotations

import argparse

from uwb2mav.ble import dwm1001 as dwm
from uwb2mav.ble.transports import Adapter, Transport, available_backends, open_adapter
from uwb2mav.ble.transports.base import ConnectFailed
from uwb2mav.cli import example_parser, seconds
from uwb2mav.errors import CodecError, RuntimeFailure, TransportError
from uwb2mav.network import Network, load_network


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = example_parser(sub, "scan", "find DWM1001 devices and show role, location-data mode and rate",
                       "uwb2mav scan --network examples/paper-square.toml")
    p.add_argument("--network", help="read the devices of this network file instead of scanning")
    p.add_argument("--backend", default="gatttool", choices=available_backends(),
                   help="gatttool (BlueZ; scanning needs hcitool), bgapi (BLED112 dongle), bumble (USB HCI dongle)")
    p.add_argument("--hci", default="hci0", help="HCI device of the gatttool backend")
    p.add_argument("--port", help="serial port of the bgapi backend (default: the first BLED112 found)")
    p.add_argument("--transport", default="usb:0", help="bumble transport of the bumble backend (usb:0, serial:...)")
    p.add_argument("--timeout", type=seconds, default=5.0, help="scan and connect timeout, seconds")
    return p


def describe(transport: object) -> dict[str, str]:
    """Read the network-node characteristics of a connected device."""
    info: dict[str, str] = {}
    readers = [
        ("role", dwm.OPERATION_MODE_UUID, lambda v: _opmode(dwm.decode_operation_mode(v))),
        ("location data mode", dwm.LOCATION_DATA_MODE_UUID,
         lambda v: dwm.decode_location_data_mode(v).name.lower().replace("_", " ")),
        ("update rate", dwm.UPDATE_RATE_UUID, lambda v: _rate(dwm.decode_update_rate(v))),
        ("uwb address", dwm.DEVICE_INFO_UUID, lambda v: f"0x{dwm.decode_device_info(v).uwb_address:04x}"),
    ]
    for label, uuid, fmt in readers:
        try:
            info[label] = fmt(transport.read(uuid))  # type: ignore[attr-defined]
        except (TransportError, CodecError) as exc:
            info[label] = f"? ({exc})"
    return info


def _opmode(m: dwm.OperationMode) -> str:
    extra = []
    if m.role == "anchor" and m.initiator:
        extra.append("initiator")
    if m.role == "tag":
        extra.append("location engine " + ("on" if m.location_engine else "off"))
    return f"{m.role}, UWB {m.uwb_mode}" + (f", {', '.join(extra)}" if extra else "")


def _rate(r: dwm.UpdateRate) -> str:
    return f"{1000 / r.normal_ms:.1f} Hz moving, {1000 / r.stationary_ms:.1f} Hz stationary"


def backend_options(args: argparse.Namespace) -> dict[str, object]:
    """The open_adapter options of ``--backend`` from the command line."""
    if args.backend == "gatttool":
        return {"hci_device": args.hci}
    if args.backend == "bgapi":
        return {"serial_port": args.port}
    if args.backend == "bumble":
        return {"transport": args.transport}
    return {}


def scan_devices(adapter: Adapter, network: Network | None, timeout_s: float) -> int:
    """Describe the devices of ``network`` (or the DWM1001s advertising nearby); return 0.

    Raises RuntimeFailure (exit 4) when no device is found, or none of them could be read.
    """
    if network is not None:
        targets = [(d.ble_address, f"node {d.node} {d.role} {d.label}", d.address_type)
                   for d in network.devices if d.ble_address]
    else:
        targets = [(a, n or "", None) for a, n in adapter.scan(timeout_s) if n and n.startswith("DW")]
        if not targets:
            raise RuntimeFailure(f"no DWM1001 device (a BLE name starting with DW) advertised within {timeout_s:g} s; "
                                 "are the boards powered with BLE on and in range? (--timeout to wait longer)")
    failures = 0
    for address, label, address_type in targets:
        transport = adapter.transport(address)
        try:
            connect_either(transport, timeout_s, address_type)
            info = describe(transport)
        except TransportError as exc:
            print(f"{address}  {label}: {exc}")
            failures += 1
            continue
        finally:
            transport.close()
        print(f"{address}  {label}")
        for k, v in info.items():
            print(f"    {k:<20} {v}")
    if targets and failures == len(targets):
        which = "the device" if len(targets) == 1 else f"none of the {len(targets)} devices"
        raise RuntimeFailure(f"{which} could not be read (the errors above); powered, in range, and not held by "
                             "another central such as the phone app?")
    return 0


def connect_either(transport: Transport, timeout_s: float, address_type: str | None) -> None:
    """Connect with ``address_type``, or when unset as random and, if refused, as public."""
    try:
        transport.connect(timeout_s, address_type or "random")
    except ConnectFailed as exc:
        if address_type is not None or not exc.refused:
            raise
        transport.connect(timeout_s, "public")
        print(f'{transport.address}: connected as a public address; set address_type = "public" in the network file')


def run(args: argparse.Namespace) -> int:
    network = load_network(args.network) if args.network else None
    adapter = open_adapter(args.backend, **backend_options(args))
    try:
        return scan_devices(adapter, network, args.timeout)
    finally:
        adapter.close()
