"""Real ranges: the LIAS-CUHKSZ planar static recordings (8 surveyed anchors, 3 tags on a trolley).

The data stays in the shared folder (``$UWB2MAV_SHARED``, else ``<repo>/../shared``, else
``/work/shared``; see ``realdata/lias-planar/README.md``) and the tests skip without it.
Anchors are held at their surveyed positions; the tags' ranges are slant distances (anchors
at about 1.04 m, tags at 0.972 m) and are reduced to horizontal with those heights. The pair
calibration is fitted on the yaw 0/120/240 runs with the project's calibration code, true
distances from the surveyed positions, and tested on the 60/180/300 runs; the RMSE is pooled
over every tag-epoch of the test runs.
"""

from __future__ import annotations

import csv
import gzip
import math
import os
from pathlib import Path

import numpy as np
import pytest

from uwb2mav.network import Network, load_network_dict
from uwb2mav.solver.calibration import Calibration, PlacementSamples, fit_pair_model
from uwb2mav.solver.heights import horizontal_ranges

ROOT = Path(__file__).resolve().parent.parent
TRAIN_YAWS = (0, 120, 240)
TEST_YAWS = (60, 180, 300)
SIGMA_M = 0.03
TAG_HEIGHT_SIGMA_M = 0.01
"""The README's uncertainty of the borrowed tag height."""
ANCHOR_HEIGHT_SIGMA_M = 0.002
CALIBRATED_MAX_M = 0.058
UNCALIBRATED_MAX_M = 0.1635
"""16.3 cm at the precision the issue states it (one decimal): a plain solver gets 16.30 cm."""


def _shared() -> Path:
    env = os.environ.get("UWB2MAV_SHARED")
    for candidate in ([Path(env)] if env else []) + [ROOT.parent / "shared", Path("/work/shared")]:
        if (candidate / "realdata" / "lias-planar" / "runs.csv").is_file():
            return candidate / "realdata" / "lias-planar"
    pytest.skip("the shared real-data folder (realdata/lias-planar) is not there")


def _network(folder: Path, tag_height: float) -> Network:
    """Anchors 0..7 as fixed nodes at their surveyed x, y, z; tags as nodes 8..10 at ``tag_height``."""
    nodes = []
    with (folder / "anchors.csv").open() as fh:
        for a in csv.DictReader(fh):
            nodes.append({"id": int(a["anchor"]), "name": f"anchor{a['anchor']}",
                          "position": [float(a["x_m"]), float(a["y_m"])], "z": float(a["z_m"]),
                          "height_sigma_m": ANCHOR_HEIGHT_SIGMA_M,
                          "devices": [{"role": "anchor", "uwb_address": a["uwb_address"]}]})
    for j in range(3):
        nodes.append({"id": len(nodes), "name": f"tag{j}", "height_m": tag_height,
                      "height_sigma_m": TAG_HEIGHT_SIGMA_M,
                      "devices": [{"role": "tag", "uwb_address": f"0x0c0{j}",
                                   "ble_address": f"C4:00:00:00:0C:0{j}"}]})
    return load_network_dict({"format": "uwb2mav-network", "version": 1, "name": "lias-planar 2022-08-14",
                              "nodes": nodes}, str(folder / "anchors.csv"))


@pytest.fixture(scope="module")
def data() -> dict:
    folder = _shared()
    with (folder / "runs.csv").open() as fh:
        runs = list(csv.DictReader(fh))
    heights = {float(r["tag_z_m"]) for r in runs}
    assert len(heights) == 1, "the README gives one tag height for every run"
    net = _network(folder, heights.pop())
    epochs: dict[str, list[list[tuple[int, int, float]]]] = {}
    for r in runs:
        by_t: dict[str, list[tuple[int, int, float]]] = {}
        with gzip.open(folder / "ranges" / f"{r['run']}.csv.gz", "rt") as fh:
            for row in csv.DictReader(fh):
                by_t.setdefault(row["t"], []).append((int(row["tag"], 16), int(row["anchor"], 16),
                                                      float(row["distance_m"])))
        assert len(by_t) == int(r["samples"])
        epochs[r["run"]] = list(by_t.values())
    truth = {r["run"]: {8 + j: (float(r[f"tag{j}_x_m"]), float(r[f"tag{j}_y_m"])) for j in range(3)} for r in runs}
    train = [r["run"] for r in runs if int(r["yaw_deg"]) in TRAIN_YAWS]
    test = [r["run"] for r in runs if int(r["yaw_deg"]) in TEST_YAWS]
    return {"net": net, "epochs": epochs, "truth": truth, "train": train, "test": test}


def _true_slants(net: Network, tags_xy: dict[int, tuple[float, float]]) -> dict[tuple[int, int], float]:
    """True 3-D anchor-tag distances from the surveyed anchors and the surveyed trolley pose."""
    fixed, z = net.fixed_positions(), net.heights()
    return {(a, t): math.dist((*fixed[a], z[a]), (*xy, z[t])) for a in fixed for t, xy in tags_xy.items()}


def _calibration(data: dict) -> Calibration:
    net = data["net"]
    samples = []
    for run in data["train"]:
        ps = PlacementSamples(run, _true_slants(net, data["truth"][run]))
        for epoch in data["epochs"][run]:
            for tag, anchor, d in epoch:
                ps.measured[(tag, anchor)].append(d)
        samples.append(ps)
    return fit_pair_model(samples, net)


def _range_sigma(data: dict, calibration: Calibration) -> float:
    """One range's standard deviation after calibration, measured on the training runs (metres):
    the spread of calibrated minus true slant distances, the figure a user reads off a survey."""
    net = data["net"]
    errors = []
    for run in data["train"]:
        true = _true_slants(net, data["truth"][run])
        errors += [calibration.correct(tag, anchor, d) - true[net.edge(tag, anchor)]
                   for epoch in data["epochs"][run] for tag, anchor, d in epoch]
    return float(np.sqrt(np.mean(np.square(errors))))


def _frames(data: dict, calibration: Calibration | None, sigma_m: float = SIGMA_M) -> tuple[list, list, list]:
    """Per test epoch: horizontal ranges, their sigmas, and the true tag positions."""
    net = data["net"]
    heights, height_sigmas = net.heights(), net.height_sigmas()
    frames, sigmas, truth = [], [], []
    for run in data["test"]:
        for epoch in data["epochs"][run]:
            slant = {}
            for tag, anchor, d in epoch:
                slant[net.edge(tag, anchor)] = calibration.correct(tag, anchor, d) if calibration else d
            flat = horizontal_ranges(slant, heights, height_sigmas, sigma_m)
            assert flat.inconsistent == ()
            frames.append(flat.ranges)
            sigmas.append(flat.sigmas)
            truth.append(data["truth"][run])
    return frames, sigmas, truth


def _gauss_newton(anchors: np.ndarray, distances: np.ndarray) -> np.ndarray:
    """A plain least-squares fix of one tag from its anchors (the prototype, not the product)."""
    x = anchors.mean(axis=0)
    for _ in range(30):
        diff = x - anchors
        r = np.linalg.norm(diff, axis=1)
        step = np.linalg.lstsq(diff / r[:, None], distances - r, rcond=None)[0]
        x = x + step
        if np.linalg.norm(step) < 1e-10:
            break
    return x


def _pooled_rmse(estimates: list[dict[int, np.ndarray]], truth: list[dict[int, tuple[float, float]]]) -> float:
    errors = [math.dist(est[t], xy) for est, tru in zip(estimates, truth, strict=True) for t, xy in tru.items()]
    return math.sqrt(sum(e * e for e in errors) / len(errors))


def test_data_conversion_with_a_plain_solver(data: dict) -> None:
    """The ranges, heights, calibration samples and truth are converted right: a plain
    Gauss-Newton with the anchors held gets the issue's figures."""
    fixed = data["net"].fixed_positions()
    cal = _calibration(data)
    rmse = {}
    for name, calibration in (("calibrated", cal), ("uncalibrated", None)):
        frames, _, truth = _frames(data, calibration)
        estimates = []
        for f in frames:
            est = {}
            for t in range(8, 11):
                anchors = sorted(a for a, tt in f if tt == t)
                est[t] = _gauss_newton(np.array([fixed[a] for a in anchors]), np.array([f[(a, t)] for a in anchors]))
            estimates.append(est)
        rmse[name] = _pooled_rmse(estimates, truth)
    print(f"lias-planar, plain solver, anchors fixed: tag RMSE {rmse} over {3 * len(frames)} tag-epochs")
    assert rmse["calibrated"] <= CALIBRATED_MAX_M, rmse
    assert rmse["uncalibrated"] <= UNCALIBRATED_MAX_M, rmse
    assert rmse["calibrated"] < 0.5 * rmse["uncalibrated"]


def test_fixed_anchors_calibrated_and_uncalibrated_tag_rmse(data: dict) -> None:
    """The acceptance figure, from the project's path: the network's surveyed anchors held by
    the solver, the project's pair calibration, the project's height reduction."""
    from uwb2mav.solver.batch import solve_batch

    net = data["net"]
    g = net.gauge
    fixed = net.fixed_positions()
    rmse, published = {}, {}
    calibration = _calibration(data)
    range_sigma = _range_sigma(data, calibration)
    assert 0.02 < range_sigma < 0.1, range_sigma
    for name, cal, sigma_m in (("calibrated", calibration, range_sigma), ("uncalibrated", None, SIGMA_M)):
        frames, sigmas, truth = _frames(data, cal, sigma_m)
        edge_sigma: dict[tuple[int, int], float] = {}
        for frame_sigmas in sigmas:  # one epoch lacks a range: take every frame's edges
            for e, s in frame_sigmas.items():
                edge_sigma[e] = max(edge_sigma.get(e, 0.0), s)
        sol = solve_batch(frames, net.n_nodes, g.origin, g.x_axis, g.positive_y, sigma=edge_sigma,  # type: ignore[call-arg]
                          fixed=fixed)
        np.testing.assert_allclose(sol.positions[:, :8], np.array([fixed[a] for a in range(8)])[None].repeat(
            len(frames), axis=0), atol=1e-9)  # anchors are held where they were surveyed
        tags = sol.positions[:, 8:]
        assert np.isfinite(tags).all(), "every tag of every epoch located"
        rmse[name] = _pooled_rmse([{8 + j: p[j] for j in range(3)} for p in tags], truth)
        published[name] = float((sol.flags[:, 8:] == 0).mean())
    print(f"lias-planar, anchors fixed: tag RMSE {rmse}, published fraction {published}, "
          f"calibrated range sigma {range_sigma:.3f} m")
    assert rmse["calibrated"] <= CALIBRATED_MAX_M, rmse
    assert rmse["uncalibrated"] <= UNCALIBRATED_MAX_M, rmse
