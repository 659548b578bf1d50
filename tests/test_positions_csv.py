"""The positions CSV rows against the per-value format of ``POSITIONS_HEADER``'s columns (t and
x, y with 6 decimals, covariances in 3-digit exponent form, node and flags as integers), for any
float, NaN, infinities and signed zeros included, with and without the tracked column."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from uwb2mav.bridge import PositionsWriter
from uwb2mav.solver.localization import Solution

anyfloat = st.one_of(st.floats(), st.sampled_from([0.0, -0.0, math.nan, math.inf, -math.inf, 1e-300, 3.0000005]))


@settings(max_examples=100, deadline=None)
@given(t=st.floats(0, 1e9), rows=st.lists(st.tuples(anyfloat, anyfloat, anyfloat, anyfloat, anyfloat,
                                                     st.integers(0, 2**20)), min_size=1, max_size=6),
       tracked=st.sampled_from([None, True, False]))
def test_rows_are_the_columns_formats(tmp_path_factory, t: float, rows: list, tracked: bool | None) -> None:  # noqa: ANN001
    path = tmp_path_factory.mktemp("csv") / "positions.csv"
    positions = np.array([[r[0], r[1]] for r in rows])
    covariances = np.array([[[r[2], r[3]], [r[3], r[4]]] for r in rows])
    flags = np.array([r[5] for r in rows])
    writer = PositionsWriter(path, tracked=tracked is not None)
    writer.write(t, Solution(positions, covariances, flags, 0.0, (), np.zeros(0)), tracked)
    text = path.read_text(encoding="utf-8")  # flushed: read before close
    writer.close()
    tail = "" if tracked is None else f",{int(tracked)}"
    want = "".join(f"{t:.6f},{k},{format(x, '.6f')},{format(y, '.6f')},{format(a, '.3e')},{format(b, '.3e')},"
                   f"{format(c, '.3e')},{f}{tail}\n" for k, (x, y, a, b, c, f) in enumerate(rows))
    assert text.split("\n", 1)[1] == want
