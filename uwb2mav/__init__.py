"""uwb2mav: relative UWB localization of DWM1001 nodes, bridged to MAVLink.

The names below are the public API; the sub-packages are the pipeline's stages and may change:

- ``uwb2mav.ble``: bytes in (DWM1001 codec, transports, acquisition);
- ``uwb2mav.io``: range sources and recording files;
- ``uwb2mav.solver``: frames to positions (assembler, calibration, localization);
- ``uwb2mav.mavlink``: MAVLink out (links, NED conversion, publisher);
- ``uwb2mav.bridge`` and ``uwb2mav.flight`` above them, ``uwb2mav.cli`` on top.

Names are imported on first use (PEP 562), so ``import uwb2mav`` stays cheap and does not load
pymavlink or scipy until they are needed.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_API: dict[str, str] = {
    # localization
    "solve": "uwb2mav.solver.localization",
    "crlb": "uwb2mav.solver.localization",
    "Localizer": "uwb2mav.solver.localization",
    "Solution": "uwb2mav.solver.localization",
    "NodeFlag": "uwb2mav.solver.flags",
    "solve_batch": "uwb2mav.solver.batch",
    "horizontal_ranges": "uwb2mav.solver.heights",
    "HorizontalRanges": "uwb2mav.solver.heights",
    "FrameAssembler": "uwb2mav.solver.assembler",
    "Frame": "uwb2mav.solver.assembler",
    # tracking
    "Tracker": "uwb2mav.solver.tracking",
    "TrackerConfig": "uwb2mav.solver.tracking",
    "TrackEstimate": "uwb2mav.solver.tracking",
    # calibration
    "Calibration": "uwb2mav.solver.calibration",
    "PairCalibration": "uwb2mav.solver.calibration",
    "load_calibration": "uwb2mav.solver.calibration",
    "save_calibration": "uwb2mav.solver.calibration",
    # network
    "Network": "uwb2mav.network",
    "load_network": "uwb2mav.network",
    # ranges and sources
    "Range": "uwb2mav.ranges",
    "Notification": "uwb2mav.ranges",
    "RangeSource": "uwb2mav.io.sources",
    "open_source": "uwb2mav.io.sources",
    "RecordingReader": "uwb2mav.io.recording",
    "RecordingWriter": "uwb2mav.io.recording",
    # codec
    "LocationData": "uwb2mav.ble.dwm1001",
    "decode_location_data": "uwb2mav.ble.dwm1001",
    "encode_location_data": "uwb2mav.ble.dwm1001",
    # MAVLink frame conversion
    "relative_to_ned": "uwb2mav.mavlink.ned",
    "ned_to_relative": "uwb2mav.mavlink.ned",
    # the bridge and flight
    "Bridge": "uwb2mav.bridge",
    "BridgeConfig": "uwb2mav.bridge_config",
    "load_bridge_config": "uwb2mav.bridge_config",
    "FormationFlight": "uwb2mav.flight",
    "Mission": "uwb2mav.flight",
    "load_mission": "uwb2mav.flight",
    # errors
    "Uwb2MavError": "uwb2mav.errors",
    "ConfigError": "uwb2mav.errors",
    "CodecError": "uwb2mav.errors",
    "TruncatedNotification": "uwb2mav.errors",
    "RecordingError": "uwb2mav.errors",
    "TransportError": "uwb2mav.errors",
    "CalibrationError": "uwb2mav.errors",
    "LocalizationError": "uwb2mav.errors",
    "MissionError": "uwb2mav.errors",
    "MissionPlanError": "uwb2mav.errors",
    "UsageError": "uwb2mav.errors",
    "RuntimeFailure": "uwb2mav.errors",
}

__all__ = [
    "__version__",
    "solve",
    "crlb",
    "Localizer",
    "Solution",
    "NodeFlag",
    "solve_batch",
    "horizontal_ranges",
    "HorizontalRanges",
    "FrameAssembler",
    "Frame",
    "Tracker",
    "TrackerConfig",
    "TrackEstimate",
    "Calibration",
    "PairCalibration",
    "load_calibration",
    "save_calibration",
    "Network",
    "load_network",
    "Range",
    "Notification",
    "RangeSource",
    "open_source",
    "RecordingReader",
    "RecordingWriter",
    "LocationData",
    "decode_location_data",
    "encode_location_data",
    "relative_to_ned",
    "ned_to_relative",
    "Bridge",
    "BridgeConfig",
    "load_bridge_config",
    "FormationFlight",
    "Mission",
    "load_mission",
    "Uwb2MavError",
    "ConfigError",
    "CodecError",
    "TruncatedNotification",
    "RecordingError",
    "TransportError",
    "CalibrationError",
    "LocalizationError",
    "MissionError",
    "MissionPlanError",
    "UsageError",
    "RuntimeFailure",
]

if TYPE_CHECKING:  # pragma: no cover - static view of the lazy names
    from uwb2mav.ble.dwm1001 import LocationData, decode_location_data, encode_location_data
    from uwb2mav.bridge import Bridge
    from uwb2mav.bridge_config import BridgeConfig, load_bridge_config
    from uwb2mav.errors import (
        CalibrationError,
        CodecError,
        ConfigError,
        LocalizationError,
        MissionError,
        MissionPlanError,
        RecordingError,
        RuntimeFailure,
        TransportError,
        TruncatedNotification,
        UsageError,
        Uwb2MavError,
    )
    from uwb2mav.flight import FormationFlight, Mission, load_mission
    from uwb2mav.io.recording import RecordingReader, RecordingWriter
    from uwb2mav.io.sources import RangeSource, open_source
    from uwb2mav.mavlink.ned import ned_to_relative, relative_to_ned
    from uwb2mav.network import Network, load_network
    from uwb2mav.ranges import Notification, Range
    from uwb2mav.solver.assembler import Frame, FrameAssembler
    from uwb2mav.solver.batch import solve_batch
    from uwb2mav.solver.calibration import Calibration, PairCalibration, load_calibration, save_calibration
    from uwb2mav.solver.flags import NodeFlag
    from uwb2mav.solver.localization import Localizer, Solution, crlb, solve
    from uwb2mav.solver.tracking import Tracker, TrackerConfig, TrackEstimate


def __getattr__(name: str) -> Any:
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'uwb2mav' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
