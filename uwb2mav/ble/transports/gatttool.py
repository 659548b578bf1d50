"""pygatt's GATTTool backend: BlueZ ``gatttool -I``, one process (and device) per tag.

pygatt's backend is used through a subclass that fixes what a real adapter exposes:

- Its receiver's disconnect patterns start with ``.*``, and pexpect compiles patterns with
  ``re.DOTALL``: a ``Notification handle = ...`` line sharing a read with GLib's
  ``Invalid file descriptor`` warning (printed when the peer drops the link) is swallowed.
  ``_Receiver`` anchors every pattern on its own text, so the earliest match in the buffer
  (pexpect's rule) is the notification, and no printed notification is lost.
- It waits out the whole connect timeout on an error answer. BlueZ prints one at once:
  ``connect error: <strerror> (<errno>)`` (btio's asynchronous ``connect_cb``, BlueZ 5.4x),
  ``connect: <strerror> (<errno>)`` (btio ``bt_io_connect`` failing synchronously, e.g. the
  kernel's EBUSY for a second LE connect in flight), or ``connect to <addr>: ...`` (newer
  btio). ``_Backend.connect`` raises ConnectFailed with the errno as soon as one arrives.
- Its ``start()`` calls ``stop()`` on a half-started backend (AttributeError on ``_receiver``),
  and ``stop()`` loops for ever sending ``exit`` to a process that does not exit.
- Children outlive their parent. ``gatttool`` is spawned with ``prctl(PR_SET_PDEATHSIG,
  SIGKILL)`` (Linux): the kernel kills it when the thread that spawned it ends, SIGKILL of
  the whole process included. Elsewhere the children are only closed on a clean exit.
"""

from __future__ import annotations

import ctypes
import logging
import os
import re
import shlex
import shutil
import signal
import threading
import time
from typing import Any

from uwb2mav.ble.transports._pygatt import PygattTransport, address_type_enum, translate
from uwb2mav.ble.transports.base import Adapter, AdapterUnavailable, ConnectFailed
from uwb2mav.errors import TransportError

log = logging.getLogger(__name__)

INSTALL_HINT = ("install BlueZ (Debian/Ubuntu: sudo apt-get install bluez), or read the tags without BlueZ: "
                "ble://bumble?transport=usb:0 (pip install 'uwb2mav[bumble]') or ble://bgapi?port=/dev/ttyACM0")

CONNECT_ERROR_PATTERNS = [
    r"connect error: [^\r\n]*?\((\d+)\)",
    r"connect: [^\r\n]*?\((\d+)\)",
    r"connect to [0-9A-Fa-f:]{17}: [^\r\n]*?\((\d+)\)",
]
"""The three forms in which BlueZ's gatttool prints a failed connect (see the module docstring)."""

BUSY_RETRY_S = 0.05
"""Pause before asking again after EBUSY within one connect attempt."""

_PR_SET_PDEATHSIG = 1
try:
    _PRCTL: Any = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):  # not Linux
    _PRCTL = None


def die_with_parent_hook() -> Any:
    """A preexec function: the child gets SIGKILL when the spawning thread ends (Linux only)."""
    parent = os.getpid()

    def hook() -> None:
        if _PRCTL is not None:
            _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        if os.getppid() != parent:  # the parent died before prctl took effect
            os._exit(1)

    return hook


def _receiver_class() -> Any:
    import pexpect
    from pygatt.backends.gatttool.gatttool import GATTToolReceiver

    class _Receiver(GATTToolReceiver):
        """pygatt's receiver with patterns that cannot swallow a neighbouring line."""

        def __init__(self, connection: Any, parent_aliveness: threading.Event) -> None:
            super().__init__(connection, parent_aliveness)
            ev = self._event_vector
            ev["disconnected"]["patterns"] = [r"Invalid file descriptor", r"Disconnected"]
            ev["connect"]["patterns"] = [r"Connection successful.*?\[LE\]>"]
            ev["connect_error"] = {"patterns": CONNECT_ERROR_PATTERNS, "event": threading.Event(),
                                   "before": None, "after": None, "match": None, "callback": []}

        def run(self) -> None:
            pairs = [(p, e) for e in self._event_vector.values() for p in e["patterns"]]
            patterns = [p for p, _ in pairs]
            while self._parent_aliveness.is_set():
                try:
                    index = self._connection.expect(patterns, timeout=0.1)
                except pexpect.TIMEOUT:
                    continue
                except (pexpect.EOF, OSError, ValueError):  # gatttool ended or was closed under us
                    self._event_vector["disconnected"]["event"].set()
                    for clb in self._event_vector["disconnected"]["callback"]:
                        clb(self._event_vector["disconnected"])
                    break
                event = pairs[index][1]
                event["before"] = self._connection.before
                event["after"] = self._connection.after
                event["match"] = self._connection.match
                event["event"].set()
                for clb in event["callback"]:
                    clb(event)

    return _Receiver


def _backend_class() -> Any:
    import pexpect
    from pygatt.backends.gatttool.device import GATTToolBLEDevice
    from pygatt.backends.gatttool.gatttool import GATTToolBackend
    from pygatt.exceptions import NotConnectedError

    receiver_cls = _receiver_class()

    class _Backend(GATTToolBackend):
        def __init__(self, hci_device: str, cli_options: str | None) -> None:
            super().__init__(hci_device=hci_device, cli_options=cli_options)
            self._answer = threading.Event()

        def start(self, reset_on_start: bool = False, initialization_timeout: float = 3) -> None:
            self.stop()
            self._running.set()
            if reset_on_start:
                self.reset()
            args = [*shlex.split(self._cli_options or ""), "-i", self._hci_device, "-I"]
            program = shutil.which("gatttool")
            if program is None:
                self._running.clear()
                raise AdapterUnavailable(f"gatttool not found on PATH: {INSTALL_HINT}")
            try:
                con = pexpect.spawn(program, args, preexec_fn=die_with_parent_hook(), timeout=None)
            except pexpect.ExceptionPexpect as exc:
                self._running.clear()
                raise AdapterUnavailable(f"cannot run gatttool ({exc}): {INSTALL_HINT}") from None
            # pexpect sleeps 50 ms before every send by default (for password prompts that echo);
            # gatttool needs no such pause, and a reconnect sends several lines.
            con.delaybeforesend = None
            self._con = con
            try:
                con.expect(r"\[LE\]>", timeout=initialization_timeout)
            except (pexpect.TIMEOUT, pexpect.EOF):
                said = (con.before or b"").decode(errors="replace").strip()
                self.stop()
                raise TransportError(f"gatttool did not show its prompt: {said or 'no output'}") from None
            self._receiver = receiver_cls(con, self._running)
            self._receiver.register_callback("disconnected", self._disconnect)
            for event in ("notification", "indication"):
                self._receiver.register_callback(event, self._handle_notification_string)
            for event in ("connect", "connect_error"):
                self._receiver.register_callback(event, lambda _e: self._answer.set())
            self._receiver.start()

        def stop(self) -> None:
            self._connected_device = None
            self._running.clear()
            con, self._con = self._con, None
            receiver, self._receiver = self._receiver, None
            if con is not None:
                try:
                    if con.isalive():
                        con.sendline("exit")
                        deadline = time.monotonic() + 1.0
                        while con.isalive() and time.monotonic() < deadline:
                            time.sleep(0.02)
                except OSError:
                    pass
                con.close(force=True)
            if receiver is not None and receiver is not threading.current_thread():
                receiver.join(1.0)

        @property
        def alive(self) -> bool:
            return self._con is not None and self._receiver is not None and self._con.isalive()

        def sendline(self, command: str) -> None:
            con = self._con
            if con is None:
                raise NotConnectedError("gatttool is not running")
            with self._send_lock:
                con.sendline(command)

        def connect(self, address: str, timeout: float = 10.0, address_type: Any = None,
                    auto_reconnect: bool = False) -> Any:
            receiver = self._receiver
            if receiver is None:
                raise NotConnectedError("gatttool is not running")
            kind = address_type.name if address_type is not None else "random"
            self.sendline("sec-level low")
            self._address = address
            self._auto_reconnect = False
            for event in ("connect", "connect_error", "disconnected"):
                receiver.clear(event)
            self._answer.clear()
            self.sendline(f"connect {address} {kind}")
            if not self._answer.wait(timeout):
                self.sendline("disconnect")  # abandon the attempt, so that a late answer cannot count
                raise NotConnectedError(f"Timed out connecting to {address} after {timeout} seconds.")
            if not receiver.is_set("connect"):
                match = receiver.last_value("connect_error", "match")
                raise ConnectFailed(f"{address}: {match.group(0).decode(errors='replace')}", int(match.group(1)))
            self._connected_device = GATTToolBLEDevice(address, self)
            return self._connected_device

        def disconnect(self, device: Any = None, *args: Any, **kwargs: Any) -> None:
            self._auto_reconnect = False
            receiver = self._receiver
            if (self._connected_device is not None and receiver is not None
                    and not receiver.is_set("disconnected") and self._con is not None):
                try:
                    self.sendline("disconnect")
                except OSError:
                    pass
            self._connected_device = None

        def discover_characteristics(self, device: Any = None, timeout: float = 5, quiet_s: float = 0.4) -> Any:
            """Like pygatt's, without its fixed extra second: done when no line came for ``quiet_s``."""
            if device is not None and device is not self._connected_device:
                raise NotConnectedError()
            self._characteristics = {}
            receiver = self._receiver
            if receiver is None:
                raise NotConnectedError("gatttool is not running")
            if self._save_charecteristic_callback not in receiver._event_vector["discover"]["callback"]:
                receiver.register_callback("discover", self._save_charecteristic_callback)
            self.sendline("characteristics")
            deadline = time.monotonic() + timeout
            seen, quiet_since = 0, time.monotonic()
            while time.monotonic() < deadline:
                time.sleep(0.05)
                if len(self._characteristics) != seen:
                    seen, quiet_since = len(self._characteristics), time.monotonic()
                elif seen and time.monotonic() - quiet_since >= quiet_s:
                    break
            if not self._characteristics:
                raise NotConnectedError("Characteristic discovery failed")
            return self._characteristics

    return _Backend


_BACKEND: Any = None


def backend_class() -> Any:
    """The GATTTool backend subclass (built on first use, so pygatt is imported lazily)."""
    global _BACKEND
    if _BACKEND is None:
        _BACKEND = _backend_class()
    return _BACKEND


class GattToolTransport(PygattTransport):
    write_timeout = {"timeout": 3.0}

    def __init__(self, address: str, adapter: GattToolAdapter, reset: bool) -> None:
        super().__init__(address)
        self._adapter = adapter
        self.backend = backend_class()(adapter.hci_device, adapter.cli_options)
        self._reset = reset

    @property
    def connected(self) -> bool:
        dev = self._device
        return dev is not None and self.backend._connected_device is dev and self.backend.alive

    def _connect_device(self, timeout_s: float, address_type: str) -> Any:
        kind = address_type_enum(address_type)
        if not self.backend.alive:
            try:
                self.backend.start(reset_on_start=self._reset)
            except TransportError:
                raise
            except Exception as exc:  # pexpect and OS errors of a transient start
                self.backend.stop()
                raise translate(exc, self.address, "start gatttool") from None
            self._reset = False
        with self._adapter.connect_lock:
            deadline = time.monotonic() + timeout_s
            while True:
                try:
                    return self.backend.connect(self.address, timeout=max(0.1, deadline - time.monotonic()),
                                                address_type=kind)
                except ConnectFailed as exc:
                    # EBUSY while this process holds the slot: another program's connect, or the
                    # kernel still cancelling the last attempt; it clears within milliseconds.
                    if not exc.busy or time.monotonic() + BUSY_RETRY_S >= deadline:
                        raise
                    time.sleep(BUSY_RETRY_S)

    def close(self) -> None:
        self.disconnect()
        try:
            self.backend.stop()
        except Exception as exc:  # the gatttool process may have died already
            log.debug("%s: stop gatttool: %s", self.address, exc)


class GattToolAdapter(Adapter):
    """Spawns one ``gatttool -I`` per tag; only the first may reset the adapter.

    ``reset_adapter`` restarts bluetoothd and resets the HCI device (needs sudo) before
    the first connection; later connections never reset, since a reset drops the others.
    LE connects are serialised on ``connect_lock``: one in flight on the adapter.
    """

    name = "gatttool"

    def __init__(self, hci_device: str = "hci0", reset_adapter: bool = False, cli_options: str | None = None) -> None:
        if shutil.which("gatttool") is None:
            raise AdapterUnavailable(f"gatttool not found on PATH: {INSTALL_HINT}")
        self.hci_device = hci_device
        self._reset_pending = reset_adapter
        self.cli_options = cli_options

    def transport(self, address: str) -> GattToolTransport:
        reset, self._reset_pending = self._reset_pending, False
        return GattToolTransport(address, self, reset)

    def scan(self, timeout_s: float = 5.0) -> list[tuple[str, str | None]]:
        """``hcitool lescan`` through pygatt (needs root or cap_net_raw on hcitool)."""
        from pygatt.backends import GATTToolBackend

        if shutil.which("hcitool") is None:
            raise AdapterUnavailable(
                "scanning with the gatttool backend needs hcitool (BlueZ; Debian/Ubuntu: sudo apt-get install "
                "bluez, plus sudo setcap 'cap_net_raw,cap_net_admin+eip' $(which hcitool)); or list the devices "
                "with --network N.toml, or scan with --backend bumble --transport usb:0")
        try:
            found = GATTToolBackend(hci_device=self.hci_device).scan(timeout=timeout_s)
        except Exception as exc:  # pexpect and BLEError alike
            raise translate(exc, self.hci_device, "scan") from None
        return [(d["address"].upper(), d.get("name")) for d in found]


def errno_of(text: str) -> int | None:
    """The errno of a BlueZ connect error line, if ``text`` is one."""
    for pattern in CONNECT_ERROR_PATTERNS:
        m = re.search(pattern, text)
        if m:
            return int(m.group(1))
    return None
