"""The bridge's per-frame shortcuts against the general code they stand in for: the one-frame
FlagCounts.add against add_frames, the scalar pose_of against the ned module's matrices, and
the positions CSV read back from disk."""

from __future__ import annotations

import csv
import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from uwb2mav.bridge import POSITIONS_HEADER, PositionsWriter
from uwb2mav.io.offline import FlagCounts
from uwb2mav.mavlink.ned import covariance_to_ned, relative_to_ned
from uwb2mav.mavlink.publisher import pose_of
from uwb2mav.solver.localization import Solution

N = 5
frames = st.lists(st.tuples(st.lists(st.integers(0, 31), min_size=N, max_size=N),
                            st.lists(st.booleans(), min_size=N, max_size=N)), min_size=1, max_size=20)


@given(frames)
def test_one_frame_add_counts_as_add_frames(seq: list[tuple[list[int], list[bool]]]) -> None:
    one, many = FlagCounts(N), FlagCounts(N)
    for bits, located in seq:
        positions = np.where(np.array(located)[:, None], 1.0, np.nan) * np.ones((N, 2))
        one.add(np.array(bits), positions)
        many.add_frames(np.array(bits)[None], positions[None])
    assert one.as_dict() == many.as_dict()
    assert [list(r) for r in one.reasons] == [list(r) for r in many.reasons]  # same order in reports


@given(st.floats(-4.0, 4.0), st.floats(-50.0, 50.0), st.floats(-50.0, 50.0), st.floats(1e-5, 1.0),
       st.floats(1e-5, 1.0), st.floats(-0.99, 0.99), st.floats(-3.0, 3.0))
def test_scalar_pose_matches_the_ned_matrices(heading: float, x: float, y: float, sx: float, sy: float,
                                              rho: float, z: float) -> None:
    cxy = rho * math.sqrt(sx * sy)
    positions = np.array([[0.0, 0.0], [x, y]])
    covariances = np.array([np.zeros((2, 2)), [[sx, cxy], [cxy, sy]]])
    sol = Solution(positions, covariances, np.zeros(2, dtype=int), 0.01, ((0, 1),), np.zeros(1))
    pose = pose_of(sol, 1, heading, z, 0.01, (0.0, 0.0, 0.0), 0)
    north, east, down = relative_to_ned(positions[1], z, heading)
    c = covariance_to_ned(covariances[1], heading)
    assert math.isclose(pose.north, north, abs_tol=1e-12) and math.isclose(pose.east, east, abs_tol=1e-12)
    assert pose.down == down
    got = [pose.covariance[0], pose.covariance[1], pose.covariance[6]]
    assert np.allclose(got, [c[0, 0], c[0, 1], c[1, 1]], rtol=1e-12, atol=1e-14)  # rounding of either way


def test_positions_csv_reads_back(tmp_path) -> None:  # noqa: ANN001
    positions = np.array([[0.0, 0.0], [3.000001, -0.25], [np.nan, np.nan]])
    covariances = np.array([np.zeros((2, 2)), [[4.4e-4, -1.25e-5], [-1.25e-5, 9.0e-4]], np.full((2, 2), np.nan)])
    sol = Solution(positions, covariances, np.array([0, 2, 1]), 0.01, ((0, 1),), np.zeros(1))
    path = tmp_path / "positions.csv"
    writer = PositionsWriter(path)
    writer.write(12.5, sol)
    writer.close()
    rows = list(csv.reader(path.open(encoding="utf-8")))
    assert ",".join(rows[0]) == POSITIONS_HEADER
    assert rows[1:] == [
        ["12.500000", "0", "0.000000", "0.000000", "0.000e+00", "0.000e+00", "0.000e+00", "0"],
        ["12.500000", "1", "3.000001", "-0.250000", "4.400e-04", "-1.250e-05", "9.000e-04", "2"],
        ["12.500000", "2", "nan", "nan", "nan", "nan", "nan", "1"],
    ]
