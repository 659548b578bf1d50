"""``uwb2mav inspect``: what a recording holds, per tag and per node pair."""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np

from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.cli import example_parser
from uwb2mav.errors import RecordingError
from uwb2mav.io.recording import RecordingReader
from uwb2mav.io.sources import write_range_log
from uwb2mav.network import Network, load_network, load_network_dict
from uwb2mav.ranges import Range


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = example_parser(sub, "inspect", "per-tag counts, rates, gaps, decode errors and per-pair distance statistics",
                       "uwb2mav inspect session.jsonl --csv ranges.csv")
    p.add_argument("recording", help="recording (.jsonl) written by record or run")
    p.add_argument("--network", help="network file (default: the one in the recording's header)")
    p.add_argument("--csv", help="also write the decoded ranges as a CSV range log")
    return p


def recording_network(reader: RecordingReader, override: str | None) -> Network:
    if override:
        return load_network(override)
    if reader.network_dict is None:
        raise RecordingError(f"{reader.path}: the header holds no network; pass --network")
    return load_network_dict(reader.network_dict, f"{reader.path} (header)")


def decode_recording(reader: RecordingReader, network: Network) -> tuple[NotificationDecoder, list[Range]]:
    decoder = NotificationDecoder(network)
    ranges: list[Range] = []
    for note in reader:
        ranges.extend(decoder.decode(note))
    return decoder, ranges


def run(args: argparse.Namespace) -> int:
    reader = RecordingReader(args.recording, strict=False)
    network = recording_network(reader, args.network)
    decoder, ranges = decode_recording(reader, network)
    print(f"{args.recording}: software {reader.header.get('software')}, "
          f"{sum(s.count for s in decoder.stats.values())} notifications, {len(ranges)} ranges")
    if reader.torn_tail:
        print("  last line torn (the recorder stopped while writing it); skipped")
    if reader.bad_lines:
        print(f"  {reader.bad_lines} malformed lines skipped")
    for addr, n in decoder.unknown_tags.items():
        print(f"  {addr}: {n} notifications from a tag not in the network")
    print(f"\n{'tag':<18} {'node':>4} {'count':>6} {'rate Hz':>8} {'gaps':>5} {'longest s':>9} "
          f"{'decode err':>10} {'truncated':>9} {'empty':>6} {'pos-only':>8}")
    for addr, s in decoder.stats.items():
        dev = network.device_by_ble(addr)
        node = dev.node if dev else -1
        print(f"{addr:<18} {node:>4} {s.count:>6} {s.rate_hz:>8.2f} {len(s.gaps):>5} {s.longest_gap_s:>9.2f} "
              f"{s.decode_errors:>10} {s.truncated:>9} {s.empty:>6} {s.position_only:>8}")
    for addr, s in decoder.stats.items():
        if s.position_only:
            print(f"  {addr}: {s.position_only} values in position mode (no distances): "
                  "record with --set-mode distances")
    by_pair: dict[tuple[int, int, int, int], list[float]] = defaultdict(list)
    for r in ranges:
        edge = network.edge(r.tag, r.anchor)
        if edge is not None:
            by_pair[(*edge, r.tag, r.anchor)].append(r.distance_m)
    print(f"\n{'pair':<6} {'tag':>6} {'anchor':>6} {'n':>6} {'mean m':>8} {'std m':>7} {'min m':>7} {'max m':>7}")
    for (i, j, tag, anchor), values in sorted(by_pair.items()):
        v = np.asarray(values)
        print(f"{i}-{j:<4} {tag:>#6x} {anchor:>#6x} {v.size:>6} {v.mean():>8.3f} {v.std():>7.3f} "
              f"{v.min():>7.3f} {v.max():>7.3f}")
    if args.csv:
        n = write_range_log(args.csv, ranges)
        print(f"\nwrote {n} ranges to {args.csv}")
    return 0
