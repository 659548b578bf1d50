"""``uwb2mav calibrate``: fit range calibration from recordings at surveyed placements."""

from __future__ import annotations

import argparse

import numpy as np

from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.cli import example_parser
from uwb2mav.io.recording import RecordingReader
from uwb2mav.network import load_network
from uwb2mav.plots import PlotUnavailable, calibration_curves
from uwb2mav.solver.calibration import (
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
    p.add_argument("recordings", nargs="+", help="recordings, one per placement (matched to REF by file name)")
    p.add_argument("--network", required=True)
    p.add_argument("--reference", required=True, help="true node-pair distances of each placement (TOML)")
    p.add_argument("--out", required=True, help="calibration file to write")
    p.add_argument("--model", choices=("pair", "node"), default="pair",
                   help="pair: the paper's line per tag-anchor pair; node: one offset per device, jointly")
    p.add_argument("--fit-slope", action="store_true", help="node model: also fit one shared slope")
    p.add_argument("--plot", help="draw measured versus reference with the fitted lines (PNG)")
    return p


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
    cal = fit(samples, network, args.model, args.fit_slope)
    print(f"{args.model} model from {len(samples)} placements")
    print(f"{'tag':>6} {'anchor':>6} {'nodes':>5} {'slope':>8} {'intercept m':>11} {'residual m':>10} "
          f"{'refs m':<24} samples")
    for c in sorted(cal.pairs.values(), key=lambda c: (c.tag, c.anchor)):
        edge = network.edge(c.tag, c.anchor)
        refs = ", ".join(f"{r:g}" for r in c.reference_m)
        print(f"{c.tag:#06x} {c.anchor:#06x} {edge[0]}-{edge[1]:<3} {c.slope:8.4f} {c.intercept:11.4f} "  # type: ignore[index]
              f"{c.residual_rms_m:10.4f} {refs:<24} {sum(c.samples)}")
    if cal.model == "node":
        print("device offsets: " + ", ".join(f"{a:#06x} {o:+.4f} m" for a, o in sorted(cal.offsets_m.items()))
              + (f"; shared slope {cal.slope:.4f}" if args.fit_slope else ""))
    print("\nmodel   train residual m   held-out error m")
    for s in score_models(samples, network, args.fit_slope):
        held = "n/a (one placement)" if s.heldout_rms_m is None else f"{s.heldout_rms_m:.4f}"
        train = "cannot fit" if np.isnan(s.train_rms_m) else f"{s.train_rms_m:.4f}"
        print(f"{s.model:<7} {train:>16}   {held}")
    save_calibration(cal, args.out)
    print(f"\nwrote {args.out}")
    if args.plot:
        rows = {}
        for key, entries in sorted(placement_means(samples, network).items()):
            c = cal.pairs[key]
            rows[f"tag {key[0]:#06x} / anchor {key[1]:#06x}"] = (
                [e[0] for e in entries], [e[1] for e in entries], c.slope, c.intercept)
        try:
            calibration_curves(rows, args.plot)
            print(f"wrote {args.plot}")
        except PlotUnavailable as exc:
            print(f"no plot: {exc}")
    return 0
