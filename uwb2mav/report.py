"""Evaluation reports: the paper's RMSE table and figures from any set of runs.

A run is a recording (solved here, with and without the calibration) or a positions file
written by ``run``/``replay``. The truth file gives every node's true position per run::

    format = "uwb2mav-truth"
    version = 1
    [[runs]]
    run = "square.jsonl"        # matched by file name, else by stem (square.csv)
    name = "Square"             # the table's row label (default: the file name)
    frame = "relative"          # or "raw": any coordinates, brought into the gauge here
    positions = { "0" = [0.0, 0.0], "1" = [3.0, 0.0], "2" = [0.0, 3.0], "3" = [3.0, 3.0] }

With two or more surveyed nodes in the network the output is in the surveyed frame, so
``raw`` positions are taken as they are. Scores cover published frames only: a node's frame
that is flagged or unlocated is withheld, counted by reason (``FlagCounts``), never scored.
"""

from __future__ import annotations

import base64
import csv
import html
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uwb2mav.errors import ConfigError, RecordingError
from uwb2mav.io.offline import (
    FlagCounts,
    assemble,
    horizontal_frames,
    recording_ranges,
    solver_options,
)
from uwb2mav.network import Network, Pair
from uwb2mav.solver.batch import solve_batch
from uwb2mav.solver.calibration import Calibration
from uwb2mav.solver.geometry import to_gauge
from uwb2mav.solver.heights import horizontal_sigma
from uwb2mav.solver.localization import crlb
from uwb2mav.tomlcheck import Table, check_format, load_toml

TRUTH_FORMAT = "uwb2mav-truth"


@dataclass(frozen=True)
class TruthRun:
    name: str
    positions: np.ndarray
    """(N, 2) in the relative frame."""


def load_truth(path: str | Path, network: Network) -> dict[str, TruthRun]:
    root = Table(load_toml(path), str(path))
    check_format(root, TRUTH_FORMAT, (1,))
    g = network.gauge
    out = {}
    for rt in root.tables("runs"):
        run = Path(rt.str("run")).name
        frame = rt.str("frame", "relative", choices=("relative", "raw"))
        pos_t = rt.table("positions")
        xy = np.full((network.n_nodes, 2), np.nan)
        for key, value in pos_t.data.items():
            pos_t.raw(key)
            if not key.isdigit() or int(key) >= network.n_nodes:
                raise pos_t.error(key, f"a node id of the network (0..{network.n_nodes - 1})")
            if not (isinstance(value, list) and len(value) in (2, 3)):
                raise pos_t.error(key, "[x, y] in metres")
            xy[int(key)] = value[:2]
        missing = [k for k in range(network.n_nodes) if np.isnan(xy[k]).any()]
        if missing:
            raise pos_t.error(str(missing[0]), f"a true position for every node (missing: {missing})")
        if frame == "raw" and not network.surveyed_frame:
            xy = to_gauge(xy, g.origin, g.x_axis, g.positive_y)
        out[run] = TruthRun(rt.str("name", run), xy)
        rt.reject_unknown()
    root.reject_unknown()
    return out


@dataclass
class RunResult:
    """Estimates of one run under one treatment (calibrated, uncalibrated, or as recorded)."""

    name: str
    variant: str
    t: np.ndarray
    positions: np.ndarray
    """(F, N, 2); NaN where not located or flagged."""
    truth: np.ndarray
    errors: list[np.ndarray] = field(default_factory=list)
    """Per node: Euclidean errors of its good frames, metres."""
    rmse: np.ndarray = field(default_factory=lambda: np.zeros(0))
    bound: np.ndarray = field(default_factory=lambda: np.zeros(0))
    flags: FlagCounts | None = None
    """Per node: frames withheld from the scores, and why."""

    @property
    def label(self) -> str:
        return f"{self.name} ({self.variant})" if self.variant else self.name

    def score(self, bound: np.ndarray) -> None:
        diff = np.linalg.norm(self.positions - self.truth[None], axis=-1)
        self.errors = [diff[np.isfinite(diff[:, k]), k] for k in range(self.truth.shape[0])]
        self.rmse = np.array([np.sqrt(np.mean(e**2)) if e.size else np.nan for e in self.errors])
        self.bound = bound


class Progress:
    """A one-line progress bar on stderr (only on a terminal)."""

    def __init__(self, label: str, total: int) -> None:
        self.label, self.total, self.done = label, max(total, 1), 0
        self.tty = sys.stderr.isatty()

    def advance(self, n: int = 1) -> None:
        self.done += n
        if self.tty and (self.done % 200 == 0 or self.done >= self.total):
            width = 30
            filled = int(width * min(self.done / self.total, 1.0))
            sys.stderr.write(f"\r{self.label:<24} [{'#' * filled}{'.' * (width - filled)}] "
                             f"{100 * self.done / self.total:5.1f} %")
            if self.done >= self.total:
                sys.stderr.write("\n")
            sys.stderr.flush()


def _good_positions(positions: np.ndarray, flags: np.ndarray) -> np.ndarray:
    out = positions.copy()
    out[flags != 0] = np.nan
    return out


def solve_run(path: Path, network: Network, calibration: Calibration | None,
              sigma: float) -> tuple[np.ndarray, np.ndarray, FlagCounts]:
    """Frame times, good positions of a recording (slant ranges reduced with the network's
    heights), and the frames withheld per node."""
    ranges, _ = recording_ranges(path, network)
    counts: list[dict[Pair, int]] = []
    times, slant = assemble(ranges, network, calibration, counts=counts)
    if not slant:
        raise RecordingError(f"{path}: no frames (no ranges of this network's tag-anchor pairs)")
    flat = horizontal_frames(slant, network, sigma, counts)
    frames = flat.frames
    options = solver_options(network, flat.sigmas, network.frame_sigma(sigma))
    g = network.gauge
    progress = Progress(f"solving {path.name}", len(frames))
    counts = FlagCounts(network.n_nodes)
    chunks = []
    step = 500
    previous = None
    for lo in range(0, len(frames), step):
        part = solve_batch(frames[lo:lo + step], network.n_nodes, g.origin, g.x_axis, g.positive_y,
                           initial=previous, **options)
        previous = part.positions[-1]
        counts.add_frames(part.flags, part.positions)
        chunks.append(_good_positions(part.positions, part.flags))
        progress.advance(len(frames[lo:lo + step]))
    return times, np.concatenate(chunks), counts


def read_positions(path: Path, n_nodes: int) -> tuple[np.ndarray, np.ndarray, FlagCounts]:
    """A positions file: frame times, good positions (F, N, 2), and the frames withheld per node."""
    rows: dict[float, np.ndarray] = {}
    bits: dict[float, np.ndarray] = {}
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None or header[:4] != ["t", "node", "x", "y"]:
            raise RecordingError(f"{path}:1: expected the header t,node,x,y,cov_xx,cov_xy,cov_yy,flags")
        for row in reader:
            try:
                t, node, x, y, flags = float(row[0]), int(row[1]), float(row[2]), float(row[3]), int(row[7])
            except (ValueError, IndexError):
                raise RecordingError(
                    f"{path}:{reader.line_num}: expected t,node,x,y,cov_xx,cov_xy,cov_yy,flags") from None
            if not 0 <= node < n_nodes:
                raise RecordingError(f"{path}:{reader.line_num}: node {node} is not in the network (0..{n_nodes - 1})")
            frame = rows.setdefault(t, np.full((n_nodes, 2), np.nan))
            bits.setdefault(t, np.zeros(n_nodes, dtype=np.int64))[node] = flags
            if flags == 0:
                frame[node] = (x, y)
    if not rows:
        raise RecordingError(f"{path}: no frames")
    times = np.array(sorted(rows))
    positions = np.array([rows[t] for t in times])
    counts = FlagCounts(n_nodes)
    counts.add_frames(np.array([bits[t] for t in times]), positions)
    return times, positions, counts


def layout_bound(network: Network, truth_xy: np.ndarray, sigma: float) -> np.ndarray:
    """Per node, the CRLB (metres) of the horizontal solve at the true layout: each edge's
    sigma is one range's ``sigma`` over sqrt(its count), reduced to horizontal with the
    network's heights (``horizontal_sigma``); surveyed nodes are held when the solver can."""
    heights, height_sigmas = network.heights(), network.height_sigmas()
    edges = network.measurable_edges()
    sigmas = []
    for (i, j), s in zip(edges, network.edge_sigmas(sigma), strict=True):
        dz = heights[i] - heights[j]
        slant = float(np.hypot(np.linalg.norm(truth_xy[i] - truth_xy[j]), dz))
        sigmas.append(horizontal_sigma(slant, dz, s, height_sigmas[i] ** 2 + height_sigmas[j] ** 2) if dz else s)
    fixed = network.fixed_positions()
    extra = {"fixed": fixed} if fixed else {}
    return crlb(truth_xy, edges, sigmas, network.gauge.origin, network.gauge.x_axis, **extra)


def evaluate(runs: list[Path], network: Network, truth: dict[str, TruthRun], calibration: Calibration | None,
             sigma: float = 0.03) -> list[RunResult]:
    results = []
    for path in runs:
        # by file name, else by stem: square.csv, the positions of a replay of square.jsonl
        entry = truth.get(path.name) or next((v for k, v in truth.items() if Path(k).stem == path.stem), None)
        if entry is None:
            raise ConfigError("<truth>", "runs", f"an entry with run = {path.name!r} (or the same stem)")
        bound = layout_bound(network, entry.positions, sigma)
        if path.suffix == ".csv":
            variants = [("", *read_positions(path, network.n_nodes))]
        else:
            variants = [("uncalibrated" if calibration else "", *solve_run(path, network, None, sigma))]
            if calibration is not None:
                variants.insert(0, ("calibrated", *solve_run(path, network, calibration, sigma)))
        for variant, t, pos, counts in variants:
            result = RunResult(entry.name, variant, t, pos, entry.positions, flags=counts)
            result.score(bound)
            results.append(result)
    return results


def table_rows(results: list[RunResult]) -> tuple[list[str], list[list[str]]]:
    n = results[0].truth.shape[0]
    header = ["Configuration", *[f"Node {k}" for k in range(n)], "Node mean"]
    rows = []
    for r in results:
        cells = [f"{r.rmse[k]:.3f} ({r.bound[k]:.3f})" for k in range(n)]
        rows.append([r.label, *cells, f"{np.nanmean(r.rmse):.3f} ({np.mean(r.bound):.3f})"])
    for variant in dict.fromkeys(r.variant for r in results):
        group = [r for r in results if r.variant == variant]
        mean = np.nanmean([r.rmse for r in group], axis=0)
        mean_bound = np.mean([r.bound for r in group], axis=0)
        rows.append([f"Configuration mean{f' ({variant})' if variant else ''}",
                     *[f"{mean[k]:.3f} ({mean_bound[k]:.3f})" for k in range(n)],
                     f"{np.nanmean(mean):.3f} ({np.mean(mean_bound):.3f})"])
    return header, rows


TABLE_CAPTION = ("RMSE in metres per node over published frames only (a node's frame that is flagged or "
                 "unlocated is withheld and not scored; see the withheld frames below), with the Cramer-Rao "
                 "bound of the layout in brackets.")


def withheld_rows(results: list[RunResult]) -> tuple[list[str], list[list[str]]]:
    """Per run and node: withheld frames of all frames, and the reasons (flag counts)."""
    n = results[0].truth.shape[0]
    header = ["Configuration", *[f"Node {k}" for k in range(n)]]
    rows = []
    for r in results:
        if r.flags is None:
            continue
        cells = []
        for k in range(n):
            why = ", ".join(f"{name} {c}" for name, c in sorted(r.flags.reasons[k].items(), key=lambda x: -x[1]))
            cells.append(f"{r.flags.withheld[k]} / {r.flags.frames}" + (f" ({why})" if why else ""))
        rows.append([r.label, *cells])
    return header, rows


def markdown_table(results: list[RunResult]) -> str:
    header, rows = table_rows(results)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    text = TABLE_CAPTION + "\n\n" + "\n".join(lines) + "\n"
    w_header, w_rows = withheld_rows(results)
    if w_rows:
        text += ("\nFrames withheld per node (not published, not scored) of all frames, with the reasons "
                 "(flag counts; a frame can carry several):\n\n")
        text += "\n".join(["| " + " | ".join(w_header) + " |", "|" + "---|" * len(w_header),
                            *["| " + " | ".join(r) + " |" for r in w_rows]]) + "\n"
    return text


def write_tables(results: list[RunResult], out: Path) -> None:
    (out / "rmse.md").write_text(markdown_table(results))
    header, _ = table_rows(results)
    n = results[0].truth.shape[0]
    with (out / "rmse.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["configuration", "variant", *[f"node{k}_rmse_m" for k in range(n)],
                    *[f"node{k}_crlb_m" for k in range(n)], "node_mean_rmse_m", "frames"])
        for r in results:
            w.writerow([r.name, r.variant, *[f"{v:.6f}" for v in r.rmse], *[f"{v:.6f}" for v in r.bound],
                        f"{np.nanmean(r.rmse):.6f}", len(r.t)])
    summary = {
        "runs": [{"name": r.name, "variant": r.variant, "frames": int(len(r.t)),
                  "rmse_m": [None if np.isnan(v) else float(v) for v in r.rmse],
                  "crlb_m": [float(v) for v in r.bound],
                  "p95_m": [float(np.percentile(e, 95)) if e.size else None for e in r.errors],
                  "max_m": [float(e.max()) if e.size else None for e in r.errors],
                  "withheld": r.flags.as_dict() if r.flags is not None else None} for r in results],
        "scored": "published frames only: a node's frame that is flagged or unlocated is withheld",
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in text.lower()).strip("-")


NODE_STYLES = ("-", "--", "-.", ":")
"""Line styles by node, so series on top of each other (two nodes at one x) stay visible."""


def node_colour(k: int) -> str:
    """Node k's colour in every figure (matplotlib's tab10 cycle)."""
    return f"C{k % 10}"


def _variant_text(variant: str) -> str:
    if variant == "calibrated":
        return "calibrated ranges"
    if variant == "uncalibrated":
        return "uncalibrated ranges"
    return "positions as published by run/replay" if not variant else variant


def draw_figures(results: list[RunResult], out: Path) -> dict[str, list[Path]]:
    """PNG figures per run (configuration): scatter, box plot, CDF, x over time.

    Node k has colour ``node_colour(k)`` in every figure; the CDF draws calibrated runs solid and
    uncalibrated dashed; titles say which treatment a figure shows.
    """
    from uwb2mav.plots import pyplot

    plt = pyplot()
    figures: dict[str, list[Path]] = {}
    by_name: dict[str, list[RunResult]] = {}
    for r in results:
        by_name.setdefault(r.name, []).append(r)
    for name, group in by_name.items():
        main = group[0]
        slug = _slug(name)
        paths = []
        n = main.truth.shape[0]
        fig, ax = plt.subplots(figsize=(5, 5))
        for k in range(n):
            ax.plot(main.positions[:, k, 0], main.positions[:, k, 1], ".", ms=2, color=node_colour(k), alpha=0.6,
                    label=f"node {k} estimates")
        ax.plot(main.truth[:, 0], main.truth[:, 1], "o", mfc="none", mec="black", ms=12, label="reference")
        for k, (x, y) in enumerate(main.truth):
            ax.annotate(f"node {k}", (x, y), textcoords="offset points", xytext=(8, 8), color=node_colour(k))
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"{main.label}: estimated positions", fontsize=10)
        ax.legend(loc="best", fontsize=7)
        paths.append(_save(fig, out / f"{slug}-positions.png", plt))
        fig, ax = plt.subplots(figsize=(5, 4))
        box = ax.boxplot([e * 100 for e in main.errors], tick_labels=[f"node {k}" for k in range(n)],
                         patch_artist=True)
        for k, patch in enumerate(box["boxes"]):
            patch.set_facecolor(node_colour(k))
            patch.set_alpha(0.5)
        ax.set_ylabel("Euclidean error (cm)")
        ax.set_title(f"{main.label}: error per node", fontsize=10)
        paths.append(_save(fig, out / f"{slug}-boxplot.png", plt))
        fig, ax = plt.subplots(figsize=(5, 4))
        for r in group:
            for k, e in enumerate(r.errors):
                if e.size and k != 0:
                    xs = np.sort(e) * 100
                    ax.step(xs, np.arange(1, xs.size + 1) / xs.size, where="post", color=node_colour(k),
                            ls="--" if r.variant == "uncalibrated" else "-",
                            label=f"node {k}{f' ({r.variant})' if r.variant else ''}")
        ax.set_xlabel("Euclidean error (cm)")
        ax.set_ylabel("empirical CDF")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
        ax.set_title(f"{name}: error CDF" + (" (solid calibrated, dashed uncalibrated)" if len(group) > 1 else ""),
                     fontsize=10)
        paths.append(_save(fig, out / f"{slug}-cdf.png", plt))
        fig, ax = plt.subplots(figsize=(6, 3.5))
        t = main.t - main.t[0]
        for k in range(n):
            ax.plot(t, main.positions[:, k, 0], lw=2.4 - 1.6 * k / max(n - 1, 1), ls=NODE_STYLES[k % len(NODE_STYLES)],
                    color=node_colour(k), alpha=0.85, zorder=n - k, label=f"node {k}")
            ax.axhline(main.truth[k, 0], color=node_colour(k), lw=0.5, ls=":")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("x (m)")
        ax.set_title(f"{main.label}: x estimates", fontsize=10)
        ax.legend(fontsize=7, ncol=4)
        paths.append(_save(fig, out / f"{slug}-x.png", plt))
        figures[name] = paths
    return figures


def figure_captions(results: list[RunResult], figures: dict[str, list[Path]]) -> dict[Path, str]:
    """One caption per figure, saying which treatment (calibrated, uncalibrated, as published) it shows."""
    captions: dict[Path, str] = {}
    for name, paths in figures.items():
        group = [r for r in results if r.name == name]
        main = _variant_text(group[0].variant) if group else ""
        every = ", ".join(_variant_text(r.variant) for r in group)
        for p in paths:
            kind = p.stem.rsplit("-", 1)[-1]
            what = {"positions": "estimated positions against the reference", "boxplot": "error per node",
                    "cdf": "error CDF per node (node 0 is the origin)", "x": "x estimate over time, dotted: truth"}
            captions[p] = f"{name}: {what.get(kind, kind)}; {every if kind == 'cdf' else main}."
    return captions


def _save(fig: Any, path: Path, plt: Any) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_html(results: list[RunResult], figures: dict[str, list[Path]], out: Path,
               settings: dict[str, str] | None = None) -> Path:
    """The report page: the inputs and settings (``settings``: label -> value), the RMSE table and
    every figure with a caption."""
    header, rows = table_rows(results)
    captions = figure_captions(results, figures)
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>uwb2mav report</title>",
             "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}td:first-child{text-align:left}"
             "figure{display:inline-block;width:48%;margin:1%;vertical-align:top}img{max-width:100%}"
             "figcaption{font-size:0.85em;color:#333}</style></head><body>",
             "<h1>uwb2mav evaluation report</h1>"]
    if settings:
        parts.append("<h2>Inputs and settings</h2><table class='settings'>")
        parts += [f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in settings.items()]
        parts.append("</table>")
    parts += [f"<p>{html.escape(TABLE_CAPTION)}</p><table><tr>",
              "".join(f"<th>{html.escape(h)}</th>" for h in header), "</tr>"]
    for row in rows:
        parts.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>")
    parts.append("</table>")
    w_header, w_rows = withheld_rows(results)
    if w_rows:
        parts.append("<p>Frames withheld per node (not published, not scored), with the reasons:</p><table><tr>"
                     + "".join(f"<th>{html.escape(h)}</th>" for h in w_header) + "</tr>")
        parts += ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in w_rows]
        parts.append("</table>")
    for name, paths in figures.items():
        parts.append(f"<h2>{html.escape(name)}</h2>")
        for p in paths:
            data = base64.b64encode(p.read_bytes()).decode()
            parts.append(f"<figure><img alt='{html.escape(p.stem)}' src='data:image/png;base64,{data}'>"
                         f"<figcaption>{html.escape(captions.get(p, p.stem))}</figcaption></figure>")
    parts.append("</body></html>")
    path = out / "report.html"
    path.write_text("\n".join(parts))
    return path
