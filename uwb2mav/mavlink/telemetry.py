"""What each vehicle says about itself, and asking it to say it.

``VehicleState`` folds one vehicle's messages (HEARTBEAT, EKF_STATUS_REPORT,
EXTENDED_SYS_STATE, SYS_STATUS, LOCAL_POSITION_NED, ATTITUDE, STATUSTEXT) into its latest
mode, arming, estimator flags, landed state and pose, with the monotonic time each arrived.
A reboot shows as the boot time (``time_boot_ms``) running backwards. STATUSTEXT is logged
with the vehicle's system id.

``StreamKeeper`` asks every vehicle for the messages the bridge and the flight read, at the
rates they need (MAV_CMD_SET_MESSAGE_INTERVAL), once it hears the vehicle, because ArduPilot
Copter streams nothing on a port whose MAVn_* / SRn_* rates are 0 (its default on every port,
libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp) and PX4 streams what its port's mode
says (onboard mode: ATTITUDE at 100 Hz, LOCAL_POSITION_NED at 30 Hz among some 30 others,
src/modules/mavlink/mavlink_main.cpp ``configure_streams_to_default``); it asks again when one
stops arriving or the vehicle rebooted (neither autopilot keeps an interval over a reboot).
With ``quiet`` it also asks the vehicle to stop (interval -1) every message its link skipped
undecoded (``VEHICLE_MESSAGES``: nothing here reads it). Both autopilots honour -1 for a
message they stream (ArduPilot ``GCS_MAVLINK::set_message_interval``: "minus-one is stop
sending"; PX4 ``MavlinkReceiver::set_message_interval``: a negative interval stops the
stream, HEARTBEAT refused). That is for a link of the bridge's own: a port shared with a
ground station through a router loses those messages for the station too.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Mapping
from typing import Any

from uwb2mav.mavlink.mav import MavLink, mavlink

log = logging.getLogger(__name__)

VEHICLE_MESSAGES = frozenset({"HEARTBEAT", "EKF_STATUS_REPORT", "EXTENDED_SYS_STATE", "SYS_STATUS",
                              "LOCAL_POSITION_NED", "ATTITUDE", "STATUSTEXT", "COMMAND_ACK"})
"""The messages read from a vehicle's link (``VehicleState``, commands' ACKs); a vehicle's
``MavLink`` decodes only these (``accept``)."""
GROUND_STATION_MESSAGES = frozenset({"HEARTBEAT", "COMMAND_ACK"})
"""The messages decoded from a ground station's link (nothing else is read from one)."""

NEEDED_STREAMS: dict[str, float] = {"ATTITUDE": 20.0, "LOCAL_POSITION_NED": 10.0, "EKF_STATUS_REPORT": 2.0,
                                    "EXTENDED_SYS_STATE": 2.0, "SYS_STATUS": 1.0}
"""Message -> rate (Hz) requested from an ArduPilot vehicle."""
PX4_STREAMS = {k: v for k, v in NEEDED_STREAMS.items() if k != "EKF_STATUS_REPORT"}
"""PX4 has no EKF_STATUS_REPORT (an ardupilotmega message); its SYS_STATUS pre-arm bit tells the same."""


def streams_for(profile: str) -> dict[str, float]:
    """The streams to request from a vehicle of publisher profile ``profile``."""
    return dict(PX4_STREAMS if profile == "px4" else NEEDED_STREAMS)


class VehicleState:
    """The latest of what system ``system_id`` sent on ``link`` (times: time.monotonic() of each
    message's arrival, from its ``_timestamp``, so a message read late is not taken for fresh).

    Updated without a lock: only the thread reading ``link`` updates it (one thread reads a link,
    ``MavLink``), and each attribute is replaced whole (a new message object, a new number), so
    a reader on another thread sees an old or a new value, never a part of one."""

    def __init__(self, link: MavLink, system_id: int, name: str = "") -> None:
        self.link = link
        self.system_id = system_id
        self.name = name or f"system {system_id}"
        self.arrived: dict[str, float] = {}
        self.custom_mode: int | None = None
        self.armed = False
        self.autopilot: int | None = None
        self.ekf_flags: int | None = None
        self.landed_state: int | None = None
        self.sensors_present = 0
        self.sensors_health = 0
        self.lpn: Any = None
        self.attitude: Any = None
        self.reboots = 0
        self._boot_ms: float | None = None
        self.statustexts: deque[tuple[float, str]] = deque(maxlen=50)
        link.on_message(self._on_message)

    def age(self, kind: str, now: float | None = None) -> float:
        """Seconds since the last ``kind`` from this vehicle (inf before any)."""
        t = self.arrived.get(kind)
        return math.inf if t is None else (time.monotonic() if now is None else now) - t

    def _on_message(self, msg: Any) -> None:
        try:  # get_srcSystem(), get_srcComponent(), get_type() without the calls: per message
            sysid, compid, stamp = msg._sys, msg._comp, msg._timestamp  # what MavLink sets on what it hands on
        except AttributeError:
            header = msg._header
            sysid, compid, stamp = header.srcSystem, header.srcComponent, getattr(msg, "_timestamp", None)
        if sysid != self.system_id or compid not in (1, 0):
            return
        kind = msg._type
        now, wall = self.link._clock  # taken when this read began
        if stamp is not None and stamp < wall:  # arrived before it was read (a batch): age it from its arrival
            now -= wall - stamp if wall - stamp < 1.0 else 1.0
        self.arrived[kind] = now
        if kind == "ATTITUDE" or kind == "LOCAL_POSITION_NED":
            if kind == "ATTITUDE":
                self.attitude = msg
            else:
                self.lpn = msg
            boot = float(msg.time_boot_ms)
            if self._boot_ms is not None and boot < self._boot_ms - 1000.0:
                self.reboots += 1
                log.warning("vehicle %s: rebooted (boot time %.1f s after %.1f s)", self.name, boot / 1e3,
                            self._boot_ms / 1e3)
            self._boot_ms = boot
        elif kind == "HEARTBEAT":
            if msg.type in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
                return
            self.custom_mode = int(msg.custom_mode)
            self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.autopilot = int(msg.autopilot)
        elif kind == "EKF_STATUS_REPORT":
            self.ekf_flags = int(msg.flags)
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = int(msg.landed_state)
        elif kind == "SYS_STATUS":
            self.sensors_present = int(msg.onboard_control_sensors_present)
            self.sensors_health = int(msg.onboard_control_sensors_health)
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            text = text.rstrip("\x00")
            self.statustexts.append((now, text))
            log.warning("vehicle %s (system %d): %s", self.name, self.system_id, text)

    def last_text(self, since: float = -math.inf) -> str:
        """The newest STATUSTEXT since ``since`` ("" when none)."""
        texts = [t for when, t in self.statustexts if when >= since]
        return texts[-1] if texts else ""

    def attitude_rpy(self, max_age_s: float) -> tuple[float, float, float] | None:
        """(roll, pitch, yaw) in radians from an ATTITUDE at most ``max_age_s`` old, else None."""
        att = self.attitude
        if att is None or self.age("ATTITUDE") > max_age_s:
            return None
        return float(att.roll), float(att.pitch), float(att.yaw)

    def prearm_ok(self) -> bool | None:
        """SYS_STATUS's MAV_SYS_STATUS_PREARM_CHECK health; None when the vehicle does not report it."""
        bit = mavlink.MAV_SYS_STATUS_PREARM_CHECK
        if not self.sensors_present & bit:
            return None
        return bool(self.sensors_health & bit)


class StreamKeeper:
    """Asks each vehicle for ``streams`` at their rates once it is heard, again when one stops
    or it reboots; with ``quiet`` (per vehicle key) asks it to stop what its link skips."""

    QUIET_PER_ROUND = 8
    """Stop requests sent per vehicle per round (the needed streams are asked first)."""

    def __init__(self, states: Mapping[int, VehicleState], streams: Mapping[int, Mapping[str, float]] | None = None,
                 period_s: float = 0.5, quiet: Mapping[int, bool] | None = None) -> None:
        self.states = states
        self.streams = {k: dict(NEEDED_STREAMS if streams is None else streams.get(k, {})) for k in states}
        self.period_s = period_s
        self.quiet = {k: bool(quiet.get(k, False)) if quiet is not None else False for k in states}
        self.requests: dict[int, int] = dict.fromkeys(states, 0)
        self.refused: dict[int, list[str]] = {k: [] for k in states}
        self.silenced: dict[int, dict[int, int | None]] = {k: {} for k in states}
        """Per vehicle: message id -> the MAV_RESULT of the request to stop it (None: no ACK)."""
        self._asked: dict[tuple[int, str], float] = {}
        self._reboots: dict[int, int] = dict.fromkeys(states, 0)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="streams", daemon=True)

    def start(self) -> StreamKeeper:
        if any(self.streams.values()):
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def confirmed(self, key: int) -> bool:
        """Every requested stream has arrived from vehicle ``key`` recently."""
        state = self.states[key]
        return all(state.age(name) <= self._allowed_gap(rate) for name, rate in self.streams[key].items())

    def missing(self, key: int) -> list[str]:
        state = self.states[key]
        return [name for name, rate in self.streams[key].items() if state.age(name) > self._allowed_gap(rate)]

    @staticmethod
    def _allowed_gap(rate_hz: float) -> float:
        return max(3.0 / rate_hz, 1.5)

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            for key, state in self.states.items():
                if state.age("HEARTBEAT") > 3.0:
                    continue  # nobody there to ask yet
                rebooted = state.reboots != self._reboots[key]
                self._reboots[key] = state.reboots
                if rebooted:
                    self.silenced[key].clear()
                for name, rate in self.streams[key].items():
                    if self._stop.is_set():
                        return
                    asked = self._asked.get((key, name), -math.inf)
                    stale = state.age(name) > self._allowed_gap(rate)
                    if not (rebooted or asked == -math.inf or (stale and time.monotonic() - asked > 2.0)):
                        continue
                    self._asked[(key, name)] = time.monotonic()
                    msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
                    self.requests[key] += 1
                    result = state.link.request_interval(state.system_id, msg_id, rate, timeout_s=0.5)
                    if result is not None and result != mavlink.MAV_RESULT_ACCEPTED:
                        self.refused[key].append(name)
                if self.quiet[key]:
                    self._quieten(key, state)

    def _quieten(self, key: int, state: VehicleState) -> None:
        """Ask the vehicle to stop up to QUIET_PER_ROUND of the messages its link skipped (each
        once per boot: a message it keeps sending after a refusal is not streamed, and costs
        only its skipping)."""
        done = self.silenced[key]
        todo = [m for m in list(state.link.stats.skipped_ids) if m not in done][:self.QUIET_PER_ROUND]
        for msg_id in todo:
            if self._stop.is_set():
                return
            self.requests[key] += 1
            done[msg_id] = state.link.request_interval(state.system_id, msg_id, 0.0, timeout_s=0.5)
