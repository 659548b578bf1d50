"""Exception hierarchy of uwb2mav: one root, split by the phase that failed."""

from __future__ import annotations


class Uwb2MavError(Exception):
    """Root of every error uwb2mav raises on purpose."""


class ConfigError(Uwb2MavError):
    """A configuration file (network, calibration, bridge, reference) is invalid.

    The message names the file, the key and what was expected.
    """

    def __init__(self, source: str, key: str, expected: str) -> None:
        self.source = source
        self.key = key
        self.expected = expected
        super().__init__(f"{source}: {key}: {expected}")


class CodecError(Uwb2MavError):
    """A DWM1001 characteristic value does not follow its layout."""


class TruncatedNotification(CodecError):
    """A Location Data value is shorter than its own count byte promises."""


class RecordingError(Uwb2MavError):
    """A recording or range log cannot be read or written.

    The message names the file and line.
    """


class TransportError(Uwb2MavError):
    """A BLE transport failed to connect, subscribe or talk to a device."""


class CalibrationError(Uwb2MavError):
    """Calibration data cannot support the requested fit."""


class LocalizationError(Uwb2MavError):
    """Inputs to the localizer are unusable (unknown nodes, bad gauge, ...)."""


class UsageError(Uwb2MavError):
    """The command line asks for something impossible (exit code 2): a bad option value, a
    missing config, an output that exists without ``--force``."""


class RuntimeFailure(Uwb2MavError):
    """A run started but failed (exit code 4): no vehicle answered, a mission failed, a device
    could not be reached. Subclass it for the failures of a phase (e.g. missions)."""


class OptionError(UsageError):
    """A command-line option's value is invalid; the message names the option and what was expected."""


class MissionError(RuntimeFailure):
    """A mission failed or was aborted while running: ``uwb2mav run`` exits 4.

    The message names the vehicle (node and system id) and the step that failed.
    """

    def __init__(self, message: str, node: int | None = None, step: str = "") -> None:
        self.node = node
        self.step = step
        where = ", ".join(([f"vehicle {node}"] if node is not None else []) + ([f"step {step!r}"] if step else []))
        super().__init__(f"{where}: {message}" if where else message)


class MissionPlanError(Uwb2MavError):
    """A mission cannot be flown with these vehicles where they are (slots, separation,
    geofence, limits, vehicle count, files); found before any command is sent."""
