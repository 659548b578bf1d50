"""Range calibration: d_c = (d_m - q) / m per tag-anchor pair.

Two models, both applied as a per-pair slope m and intercept q:

- ``pair`` (the paper's): d_m = m_c d_r + q_c fitted per tag-anchor pair by least squares
  through the mean measured distance at each reference distance (at least two distinct).
- ``node``: one offset per device (its antenna delay) and optionally one shared slope,
  d_m = m d_r + b_tag + b_anchor, fitted jointly from every pair of every placement, so
  one surveyed placement where all pairs are measured calibrates the whole network.
  Offsets are per device rather than per node because a compound node's anchor and tag
  are separate modules; with tag-anchor ranging only the device graph is bipartite, so
  b_tag + c and b_anchor - c fit equally well: the minimum-norm solution is stored, and
  every correction (which uses the sum) is unaffected.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uwb2mav.errors import CalibrationError, ConfigError
from uwb2mav.network import Network, Pair, pair
from uwb2mav.tomlcheck import Table, check_format, load_toml

CALIBRATION_FORMAT = "uwb2mav-calibration"
CALIBRATION_VERSIONS = (1,)
REFERENCE_FORMAT = "uwb2mav-reference"
MIN_SLOPE = 0.5
"""A fitted slope below this (a healthy one is within a few percent of 1) is refused."""

DevicePair = tuple[int, int]


@dataclass(frozen=True)
class PairCalibration:
    tag: int
    anchor: int
    slope: float
    intercept: float
    """Metres."""
    residual_rms_m: float = 0.0
    reference_m: tuple[float, ...] = ()
    samples: tuple[int, ...] = ()


@dataclass(frozen=True)
class Calibration:
    """Per tag-anchor pair corrections; pairs not in it pass through uncorrected."""

    model: str
    pairs: dict[DevicePair, PairCalibration]
    offsets_m: dict[int, float] = field(default_factory=dict)
    """Node model: offset per device UWB address."""
    slope: float = 1.0
    """Node model: the shared slope."""
    source: str = "<memory>"

    def correct(self, tag: int, anchor: int, distance_m: float) -> float:
        """Calibrated distance of one range, metres."""
        cal = self.pairs.get((tag, anchor))
        if cal is None:
            return distance_m
        return (distance_m - cal.intercept) / cal.slope

    def covers(self, tag: int, anchor: int) -> bool:
        return (tag, anchor) in self.pairs


IDENTITY = Calibration("pair", {})


# --- samples from placements ------------------------------------------------------------


@dataclass
class PlacementSamples:
    """Measured ranges of one placement, by tag-anchor pair, with the true node distances."""

    name: str
    truth: dict[Pair, float]
    measured: dict[DevicePair, list[float]] = field(default_factory=lambda: defaultdict(list))


def load_reference(path: str | Path, network: Network) -> dict[str, dict[Pair, float]]:
    """Reference file: for each placement (by recording file name) the true node-pair distances.

    ::

        format = "uwb2mav-reference"
        version = 1
        [[placements]]
        recording = "cal-2m.jsonl"
        distances = { "0-1" = 2.0, "0-2" = 2.0 }       # and/or
        positions = { "0" = [0.0, 0.0], "1" = [2.0, 0.0] }
    """
    root = Table(load_toml(path), str(path))
    check_format(root, REFERENCE_FORMAT, (1,))
    out: dict[str, dict[Pair, float]] = {}
    for pt in root.tables("placements"):
        name = Path(pt.str("recording")).name
        truth: dict[Pair, float] = {}
        dist = pt.table("distances", optional=True)
        for key in dist.data:
            try:
                i, j = (int(v) for v in key.split("-"))
            except ValueError:
                raise dist.error(key, "a node pair written 'i-j'") from None
            for node in (i, j):
                if not 0 <= node < network.n_nodes:
                    raise dist.error(key, f"node ids of the network (0..{network.n_nodes - 1})")
            truth[pair(i, j)] = dist.float(key, lo=0.0)
        pos = pt.table("positions", optional=True)
        xy: dict[int, np.ndarray] = {}
        for key, value in pos.data.items():
            pos.raw(key)
            if not key.isdigit() or not 0 <= int(key) < network.n_nodes:
                raise pos.error(key, f"a node id of the network (0..{network.n_nodes - 1})")
            if not (isinstance(value, list) and len(value) in (2, 3)
                    and all(isinstance(v, (int, float)) and math.isfinite(v) for v in value)):
                raise pos.error(key, "[x, y] in metres")
            xy[int(key)] = np.asarray(value[:2], dtype=float)
        for i in xy:
            for j in xy:
                if i < j:
                    truth.setdefault((i, j), float(np.linalg.norm(xy[i] - xy[j])))
        if not truth:
            raise pt.error("distances", "distances or positions for this placement")
        pt.reject_unknown()
        out[name] = truth
    root.reject_unknown()
    return out


def collect_samples(placements: Mapping[str, dict[Pair, float]], network: Network,
                    ranges_by_recording: Mapping[str, Iterable[tuple[int, int, float]]]) -> list[PlacementSamples]:
    """Group (tag, anchor, metres) ranges of each recording with its placement's truth.

    Raises CalibrationError for a recording without a placement and for a reference pair
    that no range of its recording measured.
    """
    out = []
    for name, ranges in ranges_by_recording.items():
        truth = placements.get(Path(name).name)
        if truth is None:
            raise CalibrationError(f"recording {name}: no [[placements]] entry with recording = {Path(name).name!r}")
        ps = PlacementSamples(Path(name).name, truth)
        for tag, anchor, d in ranges:
            edge = network.edge(tag, anchor)
            if edge is not None and edge in truth:
                ps.measured[(tag, anchor)].append(d)
        seen = {network.edge(t, a) for t, a in ps.measured}
        for edge in truth:
            if edge not in seen and edge in network.measurable_edges():
                raise CalibrationError(
                    f"pair {edge[0]}-{edge[1]} is in the reference for {ps.name} but no range of that recording "
                    "measured it"
                )
        out.append(ps)
    return out


def _pair_label(network: Network | None, tag: int, anchor: int) -> str:
    if network is None:
        return f"tag 0x{tag:04x} - anchor 0x{anchor:04x}"
    t, a = network.device_by_uwb(tag), network.device_by_uwb(anchor)
    nodes = f" (nodes {t.node}-{a.node})" if t and a else ""
    return f"tag 0x{tag:04x} - anchor 0x{anchor:04x}{nodes}"


PlacementMean = tuple[float, float, int, list[float]]
"""(reference m, mean measured m, sample count, samples)."""


def placement_means(samples: list[PlacementSamples], network: Network) -> dict[DevicePair, list[PlacementMean]]:
    """Per device pair: (reference, mean measured, count, samples) per placement."""
    out: dict[DevicePair, list[PlacementMean]] = defaultdict(list)
    for ps in samples:
        for key, values in ps.measured.items():
            edge = network.edge(*key)
            if edge is None or not values:
                continue
            out[key].append((ps.truth[edge], float(np.mean(values)), len(values), values))
    return out


def fit_pair_model(samples: list[PlacementSamples], network: Network) -> Calibration:
    """The paper's model: a line through the mean measurement at each reference distance."""
    pairs = {}
    for key, rows in sorted(placement_means(samples, network).items()):
        refs = np.array([r[0] for r in rows])
        if len(np.unique(np.round(refs, 6))) < 2:
            raise CalibrationError(
                f"{_pair_label(network, *key)}: fewer than two distinct reference distances "
                f"({', '.join(f'{r:.3f} m' for r in refs)}); place the pair at two or more distances"
            )
        means = np.array([r[1] for r in rows])
        slope, intercept = np.polyfit(refs, means, 1)
        if abs(slope) < MIN_SLOPE:
            raise CalibrationError(
                f"{_pair_label(network, *key)}: fitted slope {slope:.3f} is near zero (expected about 1); "
                "check the reference distances of its placements"
            )
        residuals = np.concatenate([np.asarray(r[3]) - (slope * r[0] + intercept) for r in rows])
        pairs[key] = PairCalibration(key[0], key[1], float(slope), float(intercept),
                                     float(np.sqrt(np.mean(residuals**2))),
                                     tuple(float(r[0]) for r in rows), tuple(int(r[2]) for r in rows))
    if not pairs:
        raise CalibrationError("no tag-anchor pair of the network was measured in the recordings")
    return Calibration("pair", pairs)


def fit_node_model(samples: list[PlacementSamples], network: Network, fit_slope: bool = False) -> Calibration:
    """Per-device offsets (and optionally one shared slope), fitted jointly."""
    means = placement_means(samples, network)
    if not means:
        raise CalibrationError("no tag-anchor pair of the network was measured in the recordings")
    devices = sorted({d for key in means for d in key})
    col = {d: k for k, d in enumerate(devices)}
    rows, rhs, weights = [], [], []
    for (tag, anchor), entries in means.items():
        for ref, mean, count, _ in entries:
            row = np.zeros(len(devices) + (1 if fit_slope else 0))
            row[col[tag]] = 1.0
            row[col[anchor]] = 1.0
            if fit_slope:
                row[-1] = ref
                rhs.append(mean)
            else:
                rhs.append(mean - ref)
            rows.append(row)
            weights.append(math.sqrt(count))
    a = np.array(rows) * np.array(weights)[:, None]
    b = np.array(rhs) * np.array(weights)
    solution, *_ = np.linalg.lstsq(a, b, rcond=None)
    slope = float(solution[-1]) if fit_slope else 1.0
    if abs(slope) < MIN_SLOPE:
        raise CalibrationError(f"node model: fitted shared slope {slope:.3f} is near zero (expected about 1)")
    offsets = {d: float(solution[col[d]]) for d in devices}
    pairs = {}
    for (tag, anchor), entries in means.items():
        q = offsets[tag] + offsets[anchor]
        residuals = np.concatenate([np.asarray(e[3]) - (slope * e[0] + q) for e in entries])
        pairs[(tag, anchor)] = PairCalibration(tag, anchor, slope, q, float(np.sqrt(np.mean(residuals**2))),
                                               tuple(float(e[0]) for e in entries), tuple(int(e[2]) for e in entries))
    return Calibration("node", pairs, offsets, slope)


def fit(samples: list[PlacementSamples], network: Network, model: str = "pair", fit_slope: bool = False) -> Calibration:
    if model == "pair":
        return fit_pair_model(samples, network)
    if model == "node":
        return fit_node_model(samples, network, fit_slope)
    raise CalibrationError(f"model: 'pair' or 'node', got {model!r}")


@dataclass(frozen=True)
class ModelScore:
    model: str
    train_rms_m: float
    """RMS of per-sample residuals against the fitted model."""
    heldout_rms_m: float | None
    """Leave-one-placement-out RMS error of calibrated mean distances; None with one placement
    or when no fold could be fitted."""


def _calibrated_error(cal: Calibration, ps: PlacementSamples, network: Network) -> list[float]:
    errors = []
    for (tag, anchor), values in ps.measured.items():
        if not cal.covers(tag, anchor) or not values:
            continue
        edge = network.edge(tag, anchor)
        errors.append(cal.correct(tag, anchor, float(np.mean(values))) - ps.truth[edge])  # type: ignore[index]
    return errors


def score_models(samples: list[PlacementSamples], network: Network, fit_slope: bool = False) -> list[ModelScore]:
    """Training residuals and held-out error of both models, for the report of ``calibrate``."""
    scores = []
    for model in ("pair", "node"):
        try:
            cal = fit(samples, network, model, fit_slope)
        except CalibrationError:
            scores.append(ModelScore(model, math.nan, None))
            continue
        train = np.concatenate([[c.residual_rms_m] * sum(c.samples) for c in cal.pairs.values()])
        errors: list[float] = []
        if len(samples) > 1:
            for k in range(len(samples)):
                rest = samples[:k] + samples[k + 1:]
                try:
                    errors += _calibrated_error(fit(rest, network, model, fit_slope), samples[k], network)
                except CalibrationError:
                    continue
        heldout = float(np.sqrt(np.mean(np.square(errors)))) if errors else None
        scores.append(ModelScore(model, float(np.sqrt(np.mean(train**2))), heldout))
    return scores


# --- the calibration file -----------------------------------------------------------------


def _hex(address: int) -> str:
    return f'"0x{address:04x}"'


def save_calibration(cal: Calibration, path: str | Path, note: str = "") -> Path:
    """Write ``cal`` as a versioned calibration file (TOML, ``format = "uwb2mav-calibration"``); returns the path."""
    lines = [
        f'format = "{CALIBRATION_FORMAT}"',
        f"version = {CALIBRATION_VERSIONS[-1]}",
        f'model = "{cal.model}"',
        f'created = "{time.strftime("%Y-%m-%dT%H:%M:%S%z")}"',
    ]
    if note:
        lines.append(f"note = {note!r}".replace("'", '"'))
    if cal.model == "node":
        lines.append(f"slope = {cal.slope!r}")
        for address, offset in sorted(cal.offsets_m.items()):
            lines += ["", "[[devices]]", f"uwb_address = {_hex(address)}", f"offset_m = {offset!r}"]
    for c in sorted(cal.pairs.values(), key=lambda c: (c.tag, c.anchor)):
        lines += [
            "", "[[pairs]]", f"tag = {_hex(c.tag)}", f"anchor = {_hex(c.anchor)}",
            f"slope = {c.slope!r}", f"intercept = {c.intercept!r}", f"residual_rms_m = {c.residual_rms_m!r}",
            f"reference_m = [{', '.join(repr(r) for r in c.reference_m)}]",
            f"samples = [{', '.join(str(n) for n in c.samples)}]",
        ]
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def _address(table: Table, key: str) -> int:
    value = table.str(key)
    try:
        address = int(value, 16)
    except ValueError:
        raise table.error(key, f"a UWB address like '0x1a01', got {value!r}") from None
    if not 0 <= address <= 0xFFFF:
        raise table.error(key, f"a 16-bit UWB address, got {value!r}")
    return address


def load_calibration(path: str | Path, network: Network | None = None) -> Calibration:
    """Read a calibration file; with ``network``, every pair must be a tag-anchor pair of it."""
    root = Table(load_toml(path), str(path))
    check_format(root, CALIBRATION_FORMAT, CALIBRATION_VERSIONS)
    model = root.str("model", choices=("pair", "node"))
    root.str("created", "")
    root.str("note", "")
    slope = root.float("slope", 1.0) if model == "node" else 1.0
    offsets = {}
    for dt in root.tables("devices", optional=True):
        offsets[_address(dt, "uwb_address")] = dt.float("offset_m")
        dt.reject_unknown()
    pairs = {}
    for pt in root.tables("pairs"):
        tag, anchor = _address(pt, "tag"), _address(pt, "anchor")
        m = pt.float("slope")
        if abs(m) < MIN_SLOPE:
            raise pt.error("slope", f"a slope near 1 (|slope| >= {MIN_SLOPE}), got {m}")
        refs = pt.raw("reference_m", [])
        counts = pt.raw("samples", [])
        if network is not None and network.edge(tag, anchor) is None:
            raise pt.error("tag", f"a tag-anchor pair of the network ({_pair_label(None, tag, anchor)} is not)")
        pairs[(tag, anchor)] = PairCalibration(tag, anchor, m, pt.float("intercept"), pt.float("residual_rms_m", 0.0),
                                               tuple(float(r) for r in refs), tuple(int(n) for n in counts))
        pt.reject_unknown()
    root.reject_unknown()
    if not pairs:
        raise ConfigError(str(path), "pairs", "at least one [[pairs]] entry")
    return Calibration(model, pairs, offsets, slope, str(path))
