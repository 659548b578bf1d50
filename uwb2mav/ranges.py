"""Plain data that flows from acquisition into the pipeline."""

from __future__ import annotations

from typing import NamedTuple


class Notification(NamedTuple):
    """One raw Location Data notification as it left the BLE stack."""

    t_mono: float
    """Receive time, seconds on the monotonic clock of the process that received it."""
    t_wall: float
    """Receive time, seconds since the Unix epoch."""
    tag_ble: str
    """BLE address of the tag that sent it (upper case)."""
    payload: bytes


class Range(NamedTuple):
    """One tag-anchor range, uncalibrated."""

    t: float
    """Receive time, seconds (monotonic clock, or the recording's clock on replay)."""
    tag: int
    """16-bit UWB address of the tag."""
    anchor: int
    """16-bit UWB address of the anchor."""
    distance_m: float
    quality: int
