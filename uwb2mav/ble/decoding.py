"""Notifications to ranges: the codec applied to a stream, with counting and warnings."""

from __future__ import annotations

import logging

from uwb2mav.ble.dwm1001 import RANGES_BY_SIZE, decode_location_data
from uwb2mav.errors import CodecError, TruncatedNotification
from uwb2mav.network import Network
from uwb2mav.ranges import Notification, Range
from uwb2mav.stats import DEFAULT_GAP_S, TagStats

log = logging.getLogger(__name__)


class NotificationDecoder:
    """Decodes Location Data notifications of known tags into ranges.

    Bad values are logged, counted per tag and dropped; a truncated value warns once per
    tag with the fix. Values with no distances (the tag in position mode, Location Data
    Mode 0) and empty values (no data yet) are counted and warn once per tag with the fix:
    empty ones after ``EMPTY_WARN_AFTER`` in a row, since a tag starts with a few.
    Notifications from BLE addresses not in the network are counted in ``unknown_tags``.
    """

    EMPTY_WARN_AFTER = 20


    def __init__(self, network: Network, gap_threshold_s: float = DEFAULT_GAP_S) -> None:
        self.network = network
        self.stats: dict[str, TagStats] = {
            t.ble_address: TagStats(t.ble_address, gap_threshold_s)  # type: ignore[misc]
            for t in network.tags
        }
        self._tag_uwb = {t.ble_address: t.uwb_address for t in network.tags}
        self._warned_truncation: set[str] = set()
        self._warned_position: set[str] = set()
        self._warned_empty: set[str] = set()
        self._empty_run: dict[str, int] = {}
        self.unknown_tags: dict[str, int] = {}

    def decode(self, note: Notification) -> list[Range]:
        """The ranges of one notification (a distances-mode value in one step, ``decode_ranges``;
        every other value through ``decode_location_data``)."""
        t, _, tag_ble, payload = note
        tag_uwb = self._tag_uwb.get(tag_ble)
        if tag_uwb is None:
            self.unknown_tags[tag_ble] = self.unknown_tags.get(tag_ble, 0) + 1
            return []
        stats = self.stats[tag_ble]
        gap = stats.arrival(t)
        if gap is not None:
            log.info("tag %s: %.2f s gap in notifications", tag_ble, gap)
        fast = RANGES_BY_SIZE.get(len(payload))  # decode_ranges
        if fast is not None:
            ranges = fast(payload, t, tag_uwb)
            if ranges is not None:
                self._empty_run[tag_ble] = 0
                return ranges
        return self._decode_other(note, stats, tag_uwb)

    def _decode_other(self, note: Notification, stats: TagStats, tag_uwb: int) -> list[Range]:
        """``decode`` of a value ``decode_ranges`` leaves: errors, empty and position values."""
        try:
            data = decode_location_data(note.payload)
        except TruncatedNotification as exc:
            stats.truncated += 1
            stats.decode_errors += 1
            if note.tag_ble not in self._warned_truncation:
                self._warned_truncation.add(note.tag_ble)
                log.warning("tag %s: %s", note.tag_ble, exc)
            return []
        except CodecError as exc:
            stats.decode_errors += 1
            log.warning("tag %s: bad notification %s: %s", note.tag_ble, note.payload.hex(), exc)
            return []
        if not data.addresses:
            if data.addresses is None and data.position is None:
                stats.empty += 1
                run = self._empty_run[note.tag_ble] = self._empty_run.get(note.tag_ble, 0) + 1
                if run >= self.EMPTY_WARN_AFTER and note.tag_ble not in self._warned_empty:
                    self._warned_empty.add(note.tag_ble)
                    log.warning("tag %s: %d empty Location Data values in a row: the tag ranges to no anchor "
                                "(check that its UWB is active, that an anchor is an initiator and that all share "
                                "one network id)", note.tag_ble, run)
                return []
            self._empty_run[note.tag_ble] = 0
            if data.addresses is None:
                stats.position_only += 1
                if note.tag_ble not in self._warned_position:
                    self._warned_position.add(note.tag_ble)
                    log.warning("tag %s: Location Data holds a position and no distances (Location Data Mode 0, "
                                "position): no ranges from this tag; run with --set-mode distances", note.tag_ble)
            return []
        self._empty_run[note.tag_ble] = 0
        t = note.t_mono
        columns = zip(data.addresses, data.distances_m, data.qualities, strict=True)  # type: ignore[arg-type]
        new = tuple.__new__  # Range's own __new__ is Python code: the same tuple without the call
        return [new(Range, (t, tag_uwb, a, d, q)) for a, d, q in columns]
