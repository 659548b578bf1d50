"""``uwb2mav calibrate``: fit range calibration from recordings at surveyed placements."""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import numpy as np

from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.cli import check_output, example_parser
from uwb2mav.io.recording import RecordingReader
from uwb2mav.network import Network, load_network
from uwb2mav.plots import PlotUnavailable, calibration_curves
from uwb2mav.solver.calibration import (
    PlacementSamples,
    collect_samples,
    fit,
    load_reference,
    placement_means,
    save_calibration,
    score_models,
)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = example_parser(sub, "calibrate",
                       "fit per-pair range calibration (d_c = (d_m - q) / m) from surveyed placements",
                       "uwb2mav calibrate --network net.toml --reference ref.toml cal-1m.jsonl cal-2m.jsonl "
                       "--out cal.toml --plot curves.png")
    p.add_argument("recordings", nargs="+",
                   help="recordings, one per placement (matched to the --reference file's placements by file name)")
    p.add_argument("--network", required=True, help="network file (TOML)")
    p.add_argument("--reference", required=True,
                   help="true node-pair distances and/or positions of each placement (TOML, format uwb2mav-reference)")
    p.add_argument("--out", required=True, help="calibration file to write (an existing one needs --force)")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--model", choices=("pair", "node"), default="pair",
                   help="pair: the paper's line per tag-anchor pair; node: one offset per device, jointly")
    p.add_argument("--fit-slope", action="store_true", help="node model: also fit one shared slope")
    p.add_argument("--plot", help="draw measured versus reference with the fitted lines (PNG)")
    return p


LARGE_RESIDUAL_M = 0.10
"""A pair whose per-sample residual RMS exceeds this (m) is warned about: ranging noise is about 3 cm."""

SAME_FRACTION = 0.2
"""Two placements of one pair whose mean measured distances differ by less than this fraction of the
difference of their reference distances (more than ``SAME_REFERENCE_M`` apart) look like one placement
recorded twice: a ranging slope is close to 1."""

SAME_REFERENCE_M = 0.05


def check_args(args: argparse.Namespace) -> None:
    check_output(args.out, args.force, "--out")
    if args.plot:
        check_output(args.plot, True, "--plot")


def format_table(header: list[str], rows: list[list[str]], left: set[int] | None = None) -> list[str]:
    """Columns padded to their widest cell; right-aligned except the columns in ``left``."""
    left = left or set()
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def line(cells: list[str]) -> str:
        return "  ".join(c.ljust(w) if i in left else c.rjust(w)
                         for i, (c, w) in enumerate(zip(cells, widths, strict=True))).rstrip()

    return [line(header), *(line(r) for r in rows)]


def placement_warnings(paths: list[str], samples: list[PlacementSamples], network: Network) -> list[str]:
    """Warnings for placements that look identical: the same bytes, or the same mean distances
    although their reference distances differ."""
    out = []
    digest_of: dict[str, str] = {}
    groups: dict[str, list[str]] = {}
    for path in paths:
        digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
        digest_of[Path(path).name] = digest
        groups.setdefault(digest, []).append(path)
    for group in groups.values():
        if len(group) > 1:
            out.append(f"{', '.join(group)} are one recording ({len(group)} files with identical bytes): each "
                       "placement needs its own recording")
    for i, a in enumerate(samples):
        for b in samples[i + 1:]:
            da, db = digest_of.get(Path(a.name).name), digest_of.get(Path(b.name).name)
            if da is not None and da == db:
                continue
            same, compared = 0, 0
            for key in set(a.measured) & set(b.measured):
                edge = network.edge(*key)
                if edge is None or not a.measured[key] or not b.measured[key]:
                    continue
                compared += 1
                d_ref = abs(a.truth[edge] - b.truth[edge])
                d_mean = abs(np.mean(a.measured[key]) - np.mean(b.measured[key]))
                if d_ref > SAME_REFERENCE_M and d_mean < SAME_FRACTION * d_ref:
                    same += 1
            if same:
                out.append(f"placements {a.name} and {b.name}: {same} of {compared} pairs measured about the same "
                           f"mean distance (they differ by less than {SAME_FRACTION:.0%} of what the reference "
                           "distances say): were the nodes moved between the recordings?")
    return out


def run(args: argparse.Namespace) -> int:
    network = load_network(args.network)
    placements = load_reference(args.reference, network)
    ranges_by_recording = {}
    for path in args.recordings:
        decoder = NotificationDecoder(network)
        ranges = []
        for note in RecordingReader(path, strict=False):
            ranges.extend((r.tag, r.anchor, r.distance_m) for r in decoder.decode(note))
        ranges_by_recording[path] = ranges
    samples = collect_samples(placements, network, ranges_by_recording)
    for w in placement_warnings(args.recordings, samples, network):
        print(f"warning: {w}", file=sys.stderr)
    cal = fit(samples, network, args.model, args.fit_slope)
    warnings: list[str] = []
    print(f"{args.model} model from {len(samples)} placements")
    rows = []
    large = []
    for c in sorted(cal.pairs.values(), key=lambda c: (c.tag, c.anchor)):
        edge = network.edge(c.tag, c.anchor)
        assert edge is not None
        rows.append([f"{c.tag:#06x}", f"{c.anchor:#06x}", f"{edge[0]}-{edge[1]}", f"{c.slope:.4f}",
                     f"{c.intercept:.4f}", f"{c.residual_rms_m:.4f}", ", ".join(f"{r:g}" for r in c.reference_m),
                     str(sum(c.samples))])
        if c.residual_rms_m > LARGE_RESIDUAL_M:
            large.append(c)
    if large:
        worst = max(large, key=lambda c: c.residual_rms_m)
        warnings.append(f"{len(large)} of {len(cal.pairs)} pairs have a large residual (> {LARGE_RESIDUAL_M:g} m; "
                        f"ranging noise is about 0.03 m), the largest tag {worst.tag:#06x} / anchor "
                        f"{worst.anchor:#06x} with residual {worst.residual_rms_m:.3f} m: check the placements, "
                        "the reference distances and the line of sight")
    for line in format_table(["tag", "anchor", "nodes", "slope", "intercept m", "residual m", "refs m", "samples"],
                             rows, left={6}):
        print(line)
    if cal.model == "node":
        print("device offsets: " + ", ".join(f"{a:#06x} {o:+.4f} m" for a, o in sorted(cal.offsets_m.items()))
              + (f"; shared slope {cal.slope:.4f}" if args.fit_slope else ""))
    score_rows = []
    for s in score_models(samples, network, args.fit_slope):
        held = f"{s.heldout_rms_m:.4f}" if s.heldout_rms_m is not None else (
            "n/a (one placement)" if len(samples) == 1 else "n/a (no fold could be fitted)")
        train = "cannot fit" if np.isnan(s.train_rms_m) else f"{s.train_rms_m:.4f}"
        score_rows.append([s.model, train, held])
    print()
    for line in format_table(["model", "train residual m", "held-out error m"], score_rows, left={0}):
        print(line)
    print("(train residual: RMS of every sample about the fitted line, ranging noise included; held-out error: "
          "each placement left out in turn, its calibrated mean distance against the reference, so noise "
          "averages out and it can be the smaller)")
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    save_calibration(cal, args.out)
    print(f"\nwrote {args.out}")
    if args.plot:
        rows_plot = {}
        for key, entries in sorted(placement_means(samples, network).items()):
            c = cal.pairs[key]
            rows_plot[f"tag {key[0]:#06x} / anchor {key[1]:#06x}"] = (
                [e[0] for e in entries], [e[1] for e in entries], c.slope, c.intercept)
        try:
            calibration_curves(rows_plot, args.plot)
            print(f"wrote {args.plot}")
        except PlotUnavailable as exc:
            print(f"no plot: {exc}")
    return 0
