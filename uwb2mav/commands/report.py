"""``uwb2mav report``: the paper's RMSE table and figures from recordings or positions files."""

from __future__ import annotations

import argparse
import shlex
import sys
import warnings
from datetime import UTC, datetime
from pathlib import Path

from uwb2mav import __version__
from uwb2mav.cli import example_parser, positive_float
from uwb2mav.errors import ConfigError, UsageError
from uwb2mav.network import Network, load_network
from uwb2mav.plots import PlotUnavailable
from uwb2mav.report import TruthRun, draw_figures, evaluate, load_truth, markdown_table, write_html, write_tables
from uwb2mav.solver.calibration import Calibration, load_calibration


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = example_parser(sub, "report", "RMSE table (with the CRLB), figures, HTML and JSON from runs against truth",
                       "uwb2mav report square.jsonl rectangle.jsonl --network net.toml --calibration cal.toml "
                       "--truth truth.toml --out report/")
    p.add_argument("runs", nargs="+", help="recordings (.jsonl) or positions files (.csv) from run/replay")
    p.add_argument("--network", required=True, help="network file (TOML) of the runs")
    p.add_argument("--calibration", help="calibration file: recordings are solved with and without it")
    p.add_argument("--truth", required=True, help="true node positions per run (TOML)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--sigma", type=positive_float, default=0.03,
                   help="ranging standard deviation for the CRLB, metres (finite, > 0)")
    return p


def check_args(args: argparse.Namespace) -> None:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {args.out}: expected a directory, got a file")
    for run in args.runs:
        if Path(run).suffix not in (".jsonl", ".gz", ".csv"):
            raise UsageError(f"{run}: expected a recording (.jsonl, .jsonl.gz) or a positions file (.csv)")


def settings_block(args: argparse.Namespace, calibration: Calibration | None) -> dict[str, str]:
    """The inputs and settings shown at the top of report.html."""
    return {
        "runs": ", ".join(args.runs),
        "network": args.network,
        "calibration": (f"{args.calibration} ({calibration.model} model, {len(calibration.pairs)} pairs); recordings "
                        "are solved with and without it") if calibration is not None else "none (uncalibrated)",
        "truth": args.truth,
        "sigma (CRLB, one range)": f"{args.sigma:g} m",
        "software": f"uwb2mav {__version__}",
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
        "command": "uwb2mav " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else "uwb2mav report",
    }


def check_truth_covers(runs: list[str], truth: dict, truth_path: str) -> None:
    for run in runs:
        path = Path(run)
        if path.name not in truth and not any(Path(k).stem == path.stem for k in truth):
            raise ConfigError(truth_path, "runs", f"an entry with run = {path.name!r} (or the same stem); "
                                                  f"the file has {', '.join(sorted(truth)) or 'none'}")


def run(args: argparse.Namespace) -> int:
    network = load_network(args.network)
    calibration = load_calibration(args.calibration, network) if args.calibration else None
    truth = load_truth(args.truth, network)
    check_truth_covers(args.runs, truth, args.truth)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():  # a node that no frame published scores NaN, which the tables show
        warnings.filterwarnings("ignore", "Mean of empty slice", RuntimeWarning)
        return _write(args, out, network, truth, calibration)


def _write(args: argparse.Namespace, out: Path, network: Network, truth: dict[str, TruthRun],
           calibration: Calibration | None) -> int:
    results = evaluate([Path(r) for r in args.runs], network, truth, calibration, args.sigma)
    write_tables(results, out)
    print(markdown_table(results))
    try:
        figures = draw_figures(results, out)
    except PlotUnavailable as exc:
        print(f"no figures or HTML page: {exc}; the tables are in {out}")
        return 0
    page = write_html(results, figures, out, settings_block(args, calibration))
    print(f"wrote {out / 'rmse.md'}, {out / 'rmse.csv'}, {out / 'summary.json'}, "
          f"{sum(len(v) for v in figures.values())} figures and {page}")
    return 0
