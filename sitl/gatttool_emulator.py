"""An emulated BlueZ ``gatttool -I`` serving one simulated DWM1001 tag.

pygatt's GATTTool backend spawns ``gatttool -i hci0 -I`` in a pty; with the directory
returned by ``install_shim`` first on PATH it spawns this program instead, and meets the
bytes the real tool prints (bracketed-paste codes, the bracketed address prompt, coloured
errors, the exact message texts). The tag served is the one ``connect`` names, looked up
in the scenario file named by the UWB2MAV_SIM_SCENARIO environment variable (see
``Scenario``). Faults per tag: drop the connection or stall notifications after a time,
refuse a larger MTU, refuse connections for a while, hang (see ``TagFaults``).

Rules held as BlueZ and Linux hold them:

- One LE connect in flight per adapter. Linux's ``hci_connect_le`` (net/bluetooth/hci_conn.c)
  returns -EBUSY "since the controller supports only one LE connection attempt at a time";
  btio's ``bt_io_connect`` fails synchronously and gatttool's ``cmd_connect`` prints
  ``connect: Device or resource busy (16)`` (BlueZ 5.4x btio ``ERROR_FAILED(err, "connect",
  -err)``). Newer kernels queue LE connects on ``hci_cmd_sync_queue`` instead
  (``Scenario.kernel = "queue"``). The emulated gatttools of one adapter share the slot
  through a lock file beside the scenario file, as the kernel shares it between processes;
  ``disconnect`` during an attempt abandons it and frees the slot (``disconnect_io`` closes
  the socket, which cancels the create-connection).
- ``connect <addr> [type]`` (attrib/interactive.c ``cmd_connect``): the type defaults to
  ``public``; ``-t random`` / ``-b`` set it for a bare ``connect``; a connect while not
  disconnected is ignored. A peer that checks the type refuses the wrong one; the answer is
  asynchronous, from btio's ``connect_cb``: ``connect error: Connection refused (111)``.
  Emulated tags have the type of their address (top two bits 11: random static, else public)
  unless ``Scenario.address_types`` says otherwise.
- An absent peer answers nothing until the kernel gives up (``absent_timeout_s``), then
  ``connect error: Connection timed out (110)``; the slot stays taken meanwhile.
- A link dropped by the peer: ``channel_watcher`` → ``disconnect_io`` and GLib's warning
  ``(gatttool:PID): GLib-WARNING **: HH:MM:SS.mmm: Invalid file descriptor.`` after the prompt,
  as captured in pygatt issue #263. ``interleave_drop`` writes the last notification and the
  drop in one write, as a busy pty delivers them in one read.
"""

from __future__ import annotations

import fcntl
import json
import os
import random
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uwb2mav.ble import dwm1001 as dwm
from uwb2mav.network import Network, load_network_dict

from .dwm_network import ErrorModel, SimulatedTag, static_positions

SCENARIO_ENV = "UWB2MAV_SIM_SCENARIO"

COLOR_OFF = "\x1b[0m"
COLOR_RED = "\x1b[0;91m"
COLOR_BLUE = "\x1b[0;94m"
PASTE_ON = "\x1b[?2004h"
PASTE_OFF = "\x1b[?2004l\r"


@dataclass
class TagFaults:
    drop_after_s: float | None = None
    """Drop the link this long after notifications are first enabled."""
    stall_after_s: float | None = None
    """Stop notifying (link kept) this long after notifications are first enabled."""
    refuse_connect_s: float = 0.0
    """Connection attempts within this long after a drop fail."""
    mtu_max: int = 247
    """Largest ATT MTU the device agrees to; 23 refuses any exchange."""
    interleave_drop: bool = False
    """Print the drop in the same write as a notification (one read for pygatt's receiver)."""
    drop_every_s: list[float] | None = None
    """[lo, hi]: after every enabling of notifications, drop after a uniform draw from lo..hi s."""
    interleave_p: float = 0.0
    """With ``drop_every_s``: the chance that a drop is written together with a notification."""
    hang_after_s: float | None = None
    """The firmware hangs this long after notifications are first enabled: the link stays up and
    CCCD writes are answered, but nothing is notified (a stall that a resubscribe does not cure)."""
    hang_for_s: float = 6.0
    hang_survives_reconnect: bool = True
    """False: a new connection ends the hang (a hung connection rather than a hung device)."""


@dataclass
class Scenario:
    """What the emulated tags see: a network, true positions, an error model, faults."""

    network: dict[str, Any]
    positions: list[list[float]]
    seed: int = 0
    errors: dict[str, Any] = field(default_factory=dict)
    mode: int = int(dwm.LocationDataMode.DISTANCES)
    faults: dict[str, dict[str, Any]] = field(default_factory=dict)
    connect_delay_s: float = 0.05
    kernel: str = "ebusy"
    """"ebusy": a second LE connect on the adapter fails at once (older kernels); "queue": it waits."""
    address_types: dict[str, str] = field(default_factory=dict)
    """BLE address -> the only address type the tag accepts (default: by the address's top bits)."""
    absent_timeout_s: float = 20.0
    rate_hz: float = 10.0
    print_log: str | None = None
    """Append every printed notification here (address and hex, one a line)."""

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(asdict(self), indent=1))
        return path

    @staticmethod
    def load(path: str | Path) -> Scenario:
        return Scenario(**json.loads(Path(path).read_text()))


def install_shim(directory: str | Path, python: str = sys.executable) -> Path:
    """Write a ``gatttool`` executable into ``directory`` that runs this emulator."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    shim = directory / "gatttool"
    shim.write_text(f'#!/bin/sh\nexec "{python}" -m sitl.gatttool_emulator "$@"\n')
    shim.chmod(0o755)
    return directory


# (declaration handle, value handle, properties, uuid)
_TABLE = [
    (0x0002, 0x0003, 0x02, "00002a00-0000-1000-8000-00805f9b34fb"),
    (0x0010, 0x0011, 0x0A, dwm.OPERATION_MODE_UUID),
    (0x0012, 0x0013, 0x0A, dwm.NETWORK_ID_UUID),
    (0x0014, 0x0015, 0x0A, dwm.LOCATION_DATA_MODE_UUID),
    (0x0016, 0x0017, 0x12, dwm.LOCATION_DATA_UUID),
    (0x0019, 0x001A, 0x0A, dwm.UPDATE_RATE_UUID),
    (0x001B, 0x001C, 0x02, dwm.DEVICE_INFO_UUID),
]
_LOCATION_VALUE = 0x0017
_LOCATION_CCCD = 0x0018


def address_type_of(address: str) -> str:
    """Random static addresses have the two top bits set (Core spec Vol 6, Part B, 1.3.2.1)."""
    return "random" if int(address[:2], 16) >> 6 == 0b11 else "public"


class ConnectSlot:
    """The adapter's one LE connect in flight, shared by every emulated gatttool through flock."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._fd: int | None = None

    def try_take(self) -> bool:
        if self.path is None:
            return True
        fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return False
        self._fd = fd
        return True

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)


class Emulator:
    def __init__(self, scenario: Scenario | None, slot_path: Path | None = None,
                 default_type: str = "public", default_address: str | None = None) -> None:
        self.scenario = scenario
        self.slot = ConnectSlot(slot_path)
        self.default_type = default_type
        self.dst_type = default_type
        self.attempt = 0
        self.connection = 0
        self.hang_connection: int | None = None
        self.drop_at: float | None = None
        self.rng = random.Random(scenario.seed if scenario else 0)
        self.print_log = open(scenario.print_log, "a") if scenario and scenario.print_log else None  # noqa: SIM115
        self.network: Network | None = load_network_dict(scenario.network) if scenario else None
        self.lock = threading.Lock()
        self.out = sys.stdout.buffer
        self.address: str | None = default_address.upper() if default_address else None
        self.state = "disconnected"
        self.mtu = dwm.DEFAULT_ATT_MTU
        self.notifying = False
        self.stalled = False
        self.tag: SimulatedTag | None = None
        self.values: dict[int, bytes] = {}
        self.t_start = time.monotonic()
        self.enabled_at: float | None = None
        self.dropped_at: float | None = None
        self.faults = TagFaults()
        self.fault_fired = False
        self.running = True
        self.last_location = b""

    # --- output, as readline and gatttool's rl_printf produce it ---------------------------
    def prompt(self) -> str:
        addr = f"[{self.address or '':>17}]"
        if self.state == "connected":
            addr = f"{COLOR_BLUE}{addr}{COLOR_OFF}"
        return f"{addr}[LE]> "

    def write(self, text: str) -> None:
        self.out.write(text.encode())
        self.out.flush()

    def reply(self, text: str) -> None:
        """Output of a command, printed while readline is between lines."""
        self.write(text)

    def async_print(self, text: str) -> None:
        """rl_printf while the prompt is shown: clear the line, print, redraw the prompt."""
        with self.lock:
            self.write(f"\r\x1b[K{text}\n{self.prompt()}")

    def error(self, text: str) -> None:
        self.reply(f"{COLOR_RED}Error: {COLOR_OFF}{text}\n")

    def failed(self, text: str) -> None:
        self.reply(f"{COLOR_RED}Command Failed: {COLOR_OFF}{text}\n")

    # --- commands ---------------------------------------------------------------------------
    def now(self) -> float:
        return time.monotonic() - self.t_start

    def cmd_connect(self, args: list[str]) -> None:
        if self.state != "disconnected":
            return
        if args:
            self.address = args[0].upper()
            self.dst_type = args[1] if len(args) > 1 else "public"
        if self.address is None:
            self.error("Remote Bluetooth address required")
            return
        self.reply(f"Attempting to connect to {self.address}\n")
        self.attempt += 1
        attempt = self.attempt
        if not self.slot.try_take():
            if self.scenario is None or self.scenario.kernel != "queue":
                self.error("connect: Device or resource busy (16)")
                return
            self.state = "connecting"
            threading.Thread(target=self._queue_then_connect, args=(attempt,), daemon=True).start()
            return
        self.state = "connecting"
        threading.Thread(target=self._complete_connect, args=(attempt,), daemon=True).start()

    def _queue_then_connect(self, attempt: int) -> None:
        while not self.slot.try_take():
            if attempt != self.attempt or not self.running:
                return
            time.sleep(0.005)
        self._complete_connect(attempt)

    def _sleep_unless_abandoned(self, seconds: float, attempt: int) -> bool:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if attempt != self.attempt or self.state != "connecting":
                return False
            time.sleep(min(0.005, max(0.0, end - time.monotonic())))
        return attempt == self.attempt and self.state == "connecting"

    def _fail_connect(self, attempt: int, text: str) -> None:
        self.slot.release()  # the kernel frees the slot before the socket reports the error
        with self.lock:
            if attempt != self.attempt or self.state != "connecting":
                return
            self.state = "disconnected"
            self.write(f"\r\x1b[K{COLOR_RED}Error: {COLOR_OFF}{text}\n{self.prompt()}")

    def _complete_connect(self, attempt: int) -> None:
        try:
            sc = self.scenario
            if not self._sleep_unless_abandoned(sc.connect_delay_s if sc else 0.05, attempt):
                return
            dev = self.network.device_by_ble(self.address) if self.network and self.address else None
            if dev is None or dev.role != "tag":
                if self._sleep_unless_abandoned(sc.absent_timeout_s if sc else 20.0, attempt):
                    self._fail_connect(attempt, "connect error: Connection timed out (110)")
                return
            accepts = (sc.address_types if sc else {}).get(dev.ble_address or "") or address_type_of(self.address)
            refused = (
                self.dropped_at is not None and self.now() - self.dropped_at < self.faults.refuse_connect_s
            )
            if refused or self.dst_type != accepts:
                self._fail_connect(attempt, "connect error: Connection refused (111)")
                return
            self.slot.release()  # the LE connection is up before the socket reports it
            with self.lock:
                if attempt != self.attempt or self.state != "connecting":
                    return
                if self.tag is None or self.tag.device != dev:
                    self._load_tag(dev)
                self.state = "connected"
                self.connection += 1
                self.mtu = dwm.DEFAULT_ATT_MTU
                self.write(f"\r\x1b[KConnection successful\n{self.prompt()}")
        finally:
            self.slot.release()

    def _load_tag(self, dev: Any) -> None:
        sc = self.scenario
        assert sc is not None and self.network is not None
        errors = ErrorModel(**{k: v for k, v in sc.errors.items() if k not in ("node_offsets_m", "pair_slopes")},
                            node_offsets_m={int(k): v for k, v in sc.errors.get("node_offsets_m", {}).items()},
                            pair_slopes={tuple(int(x) for x in k.split("-")): v
                                         for k, v in sc.errors.get("pair_slopes", {}).items()})
        self.faults = TagFaults(**sc.faults.get(dev.ble_address, {}))
        self.tag = SimulatedTag(self.network, dev, static_positions(np.asarray(sc.positions)), errors,
                                sc.seed, mode=dwm.LocationDataMode(sc.mode), mtu=self.mtu, t0=self.now(),
                                rate_hz=sc.rate_hz)
        self.values = {
            0x0003: f"DW{dev.uwb_address:04X}".encode(),
            0x0011: dwm.encode_operation_mode(dwm.OperationMode(role="tag", uwb_mode="active")),
            0x0013: (0x1234).to_bytes(2, "little"),
            0x0015: dwm.encode_location_data_mode(dwm.LocationDataMode(sc.mode)),
            0x001A: dwm.encode_update_rate(dwm.UpdateRate(100, 100)),
            0x001C: dwm.encode_device_info(dwm.DeviceInfo(0xDECA000000000000 | dev.uwb_address,
                                                          0x2A, 0x01030001, 0x01030001, 0, 0, 0)),
        }

    def require_connection(self) -> bool:
        if self.state != "connected":
            self.failed("Disconnected")
            return False
        return True

    def cmd_characteristics(self, _args: list[str]) -> None:
        if not self.require_connection():
            return
        for decl, value, props, uuid in _TABLE:
            self.reply(f"handle: 0x{decl:04x}, char properties: 0x{props:02x}, "
                       f"char value handle: 0x{value:04x}, uuid: {uuid}\n")

    def _value(self, handle: int) -> bytes | None:
        if handle == _LOCATION_VALUE:
            return self.last_location
        if handle == _LOCATION_CCCD:
            return b"\x01\x00" if self.notifying else b"\x00\x00"
        return self.values.get(handle)

    @staticmethod
    def _hex(value: bytes) -> str:
        return "".join(f"{b:02x} " for b in value)

    def cmd_char_read_hnd(self, args: list[str]) -> None:
        if not self.require_connection():
            return
        if not args:
            self.error("Missing argument: handle")
            return
        try:
            handle = int(args[0], 0)
        except ValueError:
            self.error("Invalid handle: " + args[0])
            return
        value = self._value(handle)
        if value is None:
            self.error("Characteristic value/descriptor read failed: Invalid handle")
            return
        self.reply(f"Characteristic value/descriptor: {self._hex(value)}\n")

    def cmd_char_read_uuid(self, args: list[str]) -> None:
        if not self.require_connection():
            return
        if not args:
            self.error("Missing argument: UUID")
            return
        for _decl, handle, _props, uuid in _TABLE:
            if uuid == args[0].lower():
                self.reply(f"handle: 0x{handle:04x} \t value: {self._hex(self._value(handle) or b'')}\n")
                return
        self.error("Read characteristics by UUID failed: No attribute found within the given range")

    def cmd_char_write(self, args: list[str], request: bool) -> None:
        if not self.require_connection():
            return
        if len(args) < 2:
            self.error("Usage: char-write-req <handle> <new value>" if request else
                       "Usage: char-write-cmd <handle> <new value>")
            return
        try:
            handle = int(args[0], 0)
            value = bytes.fromhex(args[1])
        except ValueError:
            self.error("Invalid value")
            return
        self._apply_write(handle, value)
        if request:
            self.reply("Characteristic value was written successfully\n")

    def _apply_write(self, handle: int, value: bytes) -> None:
        if handle == _LOCATION_CCCD:
            self.notifying = value[:1] == b"\x01"
            self.stalled = False
            if self.notifying and self.enabled_at is None:
                self.enabled_at = self.now()
            if self.notifying and self.faults.drop_every_s:
                lo, hi = self.faults.drop_every_s
                self.drop_at = self.now() + self.rng.uniform(lo, hi)
        elif handle == 0x0015 and self.tag is not None:
            try:
                self.tag.mode = dwm.decode_location_data_mode(value)
                self.values[handle] = value
            except dwm.CodecError:
                pass
        elif handle in self.values:
            self.values[handle] = value

    def cmd_mtu(self, args: list[str]) -> None:
        if not self.require_connection():
            return
        try:
            wanted = int(args[0])
        except (IndexError, ValueError):
            self.error("Invalid value")
            return
        self.mtu = max(dwm.DEFAULT_ATT_MTU, min(wanted, self.faults.mtu_max))
        if self.tag is not None:
            self.tag.mtu = self.mtu
        self.reply(f"MTU was exchanged successfully: {self.mtu}\n")

    def cmd_disconnect(self, _args: list[str]) -> None:
        self.attempt += 1  # abandons a connect in flight
        self.state = "disconnected"
        self.notifying = False
        self.drop_at = None

    def handle(self, line: str) -> None:
        parts = line.split()
        if not parts:
            return
        cmd, args = parts[0], parts[1:]
        if cmd in ("exit", "quit"):
            self.running = False
            return
        handlers = {
            "connect": self.cmd_connect,
            "disconnect": self.cmd_disconnect,
            "characteristics": self.cmd_characteristics,
            "char-read-hnd": self.cmd_char_read_hnd,
            "char-read-uuid": self.cmd_char_read_uuid,
            "char-write-req": lambda a: self.cmd_char_write(a, True),
            "char-write-cmd": lambda a: self.cmd_char_write(a, False),
            "mtu": self.cmd_mtu,
            "sec-level": lambda a: None,
            "help": lambda a: self.reply(HELP),
        }
        fn = handlers.get(cmd)
        if fn is None:
            self.error(f"{cmd}: command not found")
            return
        fn(args)

    # --- the notification stream -------------------------------------------------------------
    def _drop_text(self) -> str:
        """What gatttool prints when the peer drops the link (see the module docstring)."""
        if self.drop_at is None:
            self.fault_fired = True
        self.state = "disconnected"
        self.notifying = False
        self.drop_at = None
        self.dropped_at = self.now()
        stamp = time.strftime("%H:%M:%S") + f".{int(time.time() * 1000) % 1000:03d}"
        return (f"\n(gatttool:{os.getpid()}): GLib-\x1b[1;33mWARNING\x1b[0m **: \x1b[34m{stamp}\x1b[0m: "
                f"Invalid file descriptor.\n{self.prompt()}")

    def _drop_due(self) -> bool:
        """Whether the link drops now (the one-off drop, or the next of a drop storm)."""
        if self.state != "connected":
            return False
        if self.drop_at is not None:
            return self.now() >= self.drop_at
        f = self.faults
        if self.enabled_at is None or self.fault_fired or f.drop_after_s is None:
            return False
        return self.now() - self.enabled_at >= f.drop_after_s

    def _hung(self) -> bool:
        f = self.faults
        if f.hang_after_s is None or self.enabled_at is None:
            return False
        since = self.now() - self.enabled_at
        if not f.hang_after_s <= since < f.hang_after_s + f.hang_for_s:
            return False
        if f.hang_survives_reconnect:
            return True
        if self.hang_connection is None:
            self.hang_connection = self.connection
        return self.hang_connection == self.connection

    def _stall_due(self) -> None:
        f = self.faults
        if self.enabled_at is None or self.stalled or f.stall_after_s is None or getattr(self, "_stall_fired", False):
            return
        if self.now() - self.enabled_at >= f.stall_after_s:
            self._stall_fired = True
            self.stalled = True

    def _notification_text(self, value: bytes) -> str:
        if self.print_log is not None:
            self.print_log.write(f"{self.address} {value.hex()}\n")
            self.print_log.flush()
        return f"\r\x1b[KNotification handle = 0x{_LOCATION_VALUE:04x} value: {self._hex(value)}\n{self.prompt()}"

    def notifier(self) -> None:
        while self.running:
            tag = self.tag
            if tag is None:
                time.sleep(0.02)
                continue
            delay = tag.next_t - self.now()
            if self.drop_at is not None:
                delay = min(delay, self.drop_at - self.now())
            if delay > 0:
                time.sleep(min(delay, 0.05))
                continue
            with self.lock:
                self._stall_due()
                texts = []
                for _t, value in (tag.step(self.now()) if self.now() >= tag.next_t else []):
                    self.last_location = value
                    if self.state == "connected" and self.notifying and not self.stalled and not self._hung():
                        texts.append(self._notification_text(value))
                drop = ""
                if self._drop_due() and (texts or not self.faults.interleave_drop):
                    drop = self._drop_text()
                together = bool(texts) and bool(drop) and (
                    self.faults.interleave_drop or self.rng.random() < self.faults.interleave_p)
                if drop and self.print_log is not None:
                    self.print_log.write("- drop with a notification\n" if together else "- drop\n")
                    self.print_log.flush()
                if together:
                    texts[-1] += drop
                    drop = ""
                for text in texts:
                    self.write(text)
                if drop:
                    self.write(drop)

    def run(self) -> int:
        try:
            import termios

            fd = sys.stdin.fileno()
            attrs = termios.tcgetattr(fd)
            attrs[3] &= ~termios.ECHO
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except (ImportError, OSError, ValueError):
            pass
        threading.Thread(target=self.notifier, daemon=True).start()
        while self.running:
            with self.lock:
                self.write(PASTE_ON + self.prompt())
            line = sys.stdin.readline()
            if not line:
                break
            line = line.rstrip("\r\n")
            with self.lock:
                self.write(f"{line}\n{PASTE_OFF}")
                self.handle(line)
        return 0


HELP = (
    "help                                           Show this help\n"
    "exit                                           Exit interactive mode\n"
    "quit                                           Exit interactive mode\n"
    "connect         [address [address type]]       Connect to a remote device\n"
    "disconnect                                     Disconnect from a remote device\n"
    "primary         [UUID]                         Primary Service Discovery\n"
    "included        [start hnd [end hnd]]          Find Included Services\n"
    "characteristics [start hnd [end hnd [UUID]]]   Characteristics Discovery\n"
    "char-desc       [start hnd] [end hnd]          Characteristics Descriptor Discovery\n"
    "char-read-hnd   <handle>                       Characteristics Value/Descriptor Read by handle\n"
    "char-read-uuid  <UUID> [start hnd] [end hnd]   Characteristics Value/Descriptor Read by UUID\n"
    "char-write-req  <handle> <new value>           Characteristic Value Write (Write Request)\n"
    "char-write-cmd  <handle> <new value>           Characteristic Value Write (No response)\n"
    "sec-level       [low | medium | high]          Set security level. Default: low\n"
    "mtu             <value>                        Exchange MTU for GATT/ATT\n"
)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "-I" not in argv and "--interactive" not in argv:
        sys.stderr.write("emulated gatttool: only interactive mode (-I) is supported\n")
        return 1
    path = os.environ.get(SCENARIO_ENV)
    scenario = Scenario.load(path) if path else None
    hci = _option(argv, "-i", "--adapter") or "hci0"
    slot = Path(path).with_name(f"{hci}.le-connect.lock") if path else None
    dst_type = _option(argv, "-t", "--addr-type") or "public"
    return Emulator(scenario, slot, dst_type, _option(argv, "-b", "--device")).run()


def _option(argv: list[str], short: str, long: str) -> str | None:
    for i, arg in enumerate(argv):
        if arg in (short, long) and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith(long + "="):
            return arg.split("=", 1)[1]
    return None


if __name__ == "__main__":
    sys.exit(main())
