"""``uwb2mav report``: the paper's RMSE table and figures from recordings or positions files."""

from __future__ import annotations

import argparse
from pathlib import Path

from uwb2mav.cli import example_parser
from uwb2mav.network import load_network
from uwb2mav.plots import PlotUnavailable
from uwb2mav.report import draw_figures, evaluate, load_truth, markdown_table, write_html, write_tables
from uwb2mav.solver.calibration import load_calibration


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = example_parser(sub, "report", "RMSE table (with the CRLB), figures, HTML and JSON from runs against truth",
                       "uwb2mav report square.jsonl rectangle.jsonl --network net.toml --calibration cal.toml "
                       "--truth truth.toml --out report/")
    p.add_argument("runs", nargs="+", help="recordings (.jsonl) or positions files (.csv) from run/replay")
    p.add_argument("--network", required=True)
    p.add_argument("--calibration", help="calibration file: recordings are solved with and without it")
    p.add_argument("--truth", required=True, help="true node positions per run (TOML)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--sigma", type=float, default=0.03, help="ranging standard deviation for the CRLB, metres")
    return p


def run(args: argparse.Namespace) -> int:
    network = load_network(args.network)
    calibration = load_calibration(args.calibration, network) if args.calibration else None
    truth = load_truth(args.truth, network)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = evaluate([Path(r) for r in args.runs], network, truth, calibration, args.sigma)
    write_tables(results, out)
    print(markdown_table(results))
    try:
        figures = draw_figures(results, out)
    except PlotUnavailable as exc:
        print(f"no figures or HTML page: {exc}; the tables are in {out}")
        return 0
    page = write_html(results, figures, out)
    print(f"wrote {out / 'rmse.md'}, {out / 'rmse.csv'}, {out / 'summary.json'}, "
          f"{sum(len(v) for v in figures.values())} figures and {page}")
    return 0
