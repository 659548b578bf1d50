from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from uwb2mav.mavlink.ned import (
    covariance_to_ned,
    euler_to_quaternion,
    ned_to_relative,
    quaternion_to_euler,
    relative_to_ned,
    yaw_from_ned,
    yaw_to_ned,
)

finite = st.floats(-1e3, 1e3)


def test_heading_zero_is_the_documented_flip() -> None:
    assert relative_to_ned(np.array([3.0, 2.0]), 1.5, 0.0) == (3.0, -2.0, -1.5)


def test_heading_rotates_the_x_axis_onto_the_bearing() -> None:
    # x axis bearing 90 degrees: along x is east; the relative +y (left of x) is north
    n, e, _ = relative_to_ned(np.array([1.0, 0.0]), 0.0, math.radians(90))
    assert (n, e) == pytest.approx((0.0, 1.0))
    n, e, _ = relative_to_ned(np.array([0.0, 1.0]), 0.0, math.radians(90))
    assert (n, e) == pytest.approx((1.0, 0.0))


@given(finite, finite, finite, st.floats(-7, 7))
def test_round_trip(x: float, y: float, z: float, heading: float) -> None:
    back = ned_to_relative(*relative_to_ned(np.array([x, y]), z, heading), heading)
    assert back == pytest.approx((x, y, z), abs=1e-9)


@given(st.floats(-7, 7))
def test_covariance_keeps_its_trace_and_flips_xy(heading: float) -> None:
    cov = np.array([[4.0, 1.0], [1.0, 2.0]])
    out = covariance_to_ned(cov, heading)
    assert np.trace(out) == pytest.approx(6.0)
    assert np.linalg.det(out) == pytest.approx(7.0)
    if heading == 0:
        assert out[0, 1] == -1.0


@given(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_quaternion_round_trip(roll: float, pitch: float, yaw: float) -> None:
    q = euler_to_quaternion(roll, pitch, yaw)
    assert sum(v * v for v in q) == pytest.approx(1.0)
    assert quaternion_to_euler(q) == pytest.approx((roll, pitch, yaw), abs=1e-9)


@given(st.floats(-7, 7), st.floats(-7, 7))
def test_yaw_points_along_the_converted_direction(yaw: float, heading: float) -> None:
    n, e, _ = relative_to_ned(np.array([math.cos(yaw), math.sin(yaw)]), 0.0, heading)
    psi = yaw_to_ned(yaw, heading)
    assert -math.pi <= psi <= math.pi
    assert (math.cos(psi), math.sin(psi)) == pytest.approx((n, e), abs=1e-9)
    back = yaw_from_ned(psi, heading)
    assert math.cos(back - yaw) == pytest.approx(1.0)
