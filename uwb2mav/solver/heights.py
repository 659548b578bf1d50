"""Slant ranges to horizontal distances with each node's height, before the 2-D solve.

A UWB range is the 3-D slant distance s between two antennas. With node heights z_i, z_j
(metres, z up, one vertical datum for all nodes) and dz = z_i - z_j, the horizontal distance
is h = sqrt(s^2 - dz^2). Its standard deviation, to first order in the range noise sigma
and the heights' standard deviations s_i, s_j (independent)::

    dh/ds = s / h,   dh/d(dz) = -dz / h
    sigma_h^2 = (s^2 sigma^2 + dz^2 (s_i^2 + s_j^2)) / h^2

so an edge between nodes at one height keeps its sigma (h = s), and an edge far steeper than
it is long gets little weight. The first-order form diverges as h -> 0, where h^2 = s^2 - dz^2
is known to about 2 sqrt(v) with v = s^2 sigma^2 + dz^2 (s_i^2 + s_j^2): the denominator h^2
is floored at sqrt(v) (so sigma_h never exceeds v^(1/4)), which is where the linearisation
stops holding.

Heights change while a vehicle climbs: at 1 m/s the 0.05-0.1 s between a range and the
height it is reduced with is 5-10 cm of dz, which a steep edge (dz/h = 2) doubles in h. With
``climb_rates`` (m/s, up) and each edge's ``ages`` (seconds before the heights' time), each
range is reduced with the heights at its own time, z_k - rate_k * age.

A slant range shorter than |dz| has no horizontal distance: it is an inconsistent edge (the
range or a height is wrong), dropped from the frame and reported, never turned into a NaN.
A range that is not positive (0 mm from a decoder, a negative one from a bad calibration)
or infinite is passed on as it is, with its sigma, so that the solver refuses it at its door
and counts it per pair (``Solution.refused``) as it does without heights; a NaN has no
ordering and is an inconsistent edge.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from uwb2mav.errors import LocalizationError
from uwb2mav.network import Pair

__all__ = ["HorizontalRanges", "HorizontalReducer", "horizontal_ranges", "horizontal_sigma"]


@dataclass(frozen=True)
class HorizontalRanges:
    """One frame's ranges reduced to the horizontal plane."""

    ranges: dict[Pair, float]
    """{(i, j): horizontal distance, metres}, without the inconsistent edges."""
    sigmas: dict[Pair, float]
    """{(i, j): standard deviation of that horizontal distance, metres}."""
    inconsistent: tuple[Pair, ...]
    """Edges whose slant range was shorter than the pair's height difference (dropped)."""

    def sigma_array(self) -> list[float]:
        """The sigmas aligned with ``sorted(self.ranges)`` (the solver's edge order), metres."""
        return [self.sigmas[e] for e in sorted(self.ranges)]


def horizontal_sigma(slant_m: float, dz_m: float, sigma_m: float, height_var_m2: float) -> float:
    """Standard deviation (metres) of sqrt(slant^2 - dz^2) for a range of standard deviation
    ``sigma_m`` and a height difference of variance ``height_var_m2`` (s_i^2 + s_j^2), to first
    order; see the module docstring for the floor near h = 0. Requires slant >= |dz|; a
    zero range between nodes at one height keeps ``sigma_m``."""
    h2 = slant_m * slant_m - dz_m * dz_m
    v = slant_m * slant_m * sigma_m * sigma_m + dz_m * dz_m * height_var_m2
    floor = max(h2, math.sqrt(v))
    return math.sqrt(v / floor) if floor > 0.0 else sigma_m


def horizontal_ranges(ranges: Mapping[Pair, float], heights: Sequence[float], height_sigmas: Sequence[float],
                      sigma: float | Mapping[Pair, float], climb_rates: Sequence[float] | None = None,
                      ages: Mapping[Pair, float] | None = None) -> HorizontalRanges:
    """Reduce slant ``ranges`` {(i, j): metres} with per-node ``heights`` (metres, z up) and
    their standard deviations ``height_sigmas`` (metres).

    ``sigma`` is the slant ranges' standard deviation (metres): one value, or one per pair
    (pairs ranged from both ends average to less). With ``climb_rates`` (per node, m/s, up
    positive) and ``ages`` ({(i, j): seconds}, how long before the heights' time each range was
    measured; missing pairs 0), each edge uses the heights at its range's time. Returns the
    horizontal distances, their per-edge standard deviations, and the edges dropped as inconsistent.
    """
    n = len(heights)
    if len(height_sigmas) != n:
        raise LocalizationError(f"height_sigmas: one per node ({n}), got {len(height_sigmas)}")
    if climb_rates is not None and len(climb_rates) != n:
        raise LocalizationError(f"climb_rates: one per node ({n}), got {len(climb_rates)}")
    rates = list(climb_rates) if climb_rates is not None and ages and any(climb_rates) else None
    age_of = ages or {}
    per_edge = isinstance(sigma, Mapping)
    sqrt = math.sqrt
    out: dict[Pair, float] = {}
    sigmas: dict[Pair, float] = {}
    bad: list[Pair] = []
    for e, slant in ranges.items():
        i, j = e
        if not (0 <= i < n and 0 <= j < n):
            raise LocalizationError(f"ranges: pair ({i}, {j}) names a node outside 0..{n - 1}")
        s_e = sigma[e] if per_edge else sigma  # type: ignore[index]
        s_i, s_j = height_sigmas[i], height_sigmas[j]
        dz = heights[i] - heights[j]
        if rates is not None:
            dz -= (rates[i] - rates[j]) * age_of.get(e, 0.0)
        if (dz == 0.0 and s_i == 0.0 and s_j == 0.0) or slant <= 0.0 or slant == math.inf:
            out[e], sigmas[e] = slant, s_e  # the same plane, or not a range (the solver refuses it)
            continue
        if not slant >= abs(dz):  # also refuses NaN
            bad.append(e)
            continue
        h2 = slant * slant - dz * dz  # horizontal_sigma's, written out: the same operations
        out[e] = sqrt(h2)
        v = slant * slant * s_e * s_e + dz * dz * (s_i ** 2 + s_j ** 2)
        root = sqrt(v)
        sigmas[e] = sqrt(v / (root if root > h2 else h2))
    return HorizontalRanges(out, sigmas, tuple(sorted(bad)))


class HorizontalReducer:
    """``horizontal_ranges`` for a stream of frames: while the heights and their sigmas stay
    the same, no node climbs (no ``climb_rates``, or all zero) and the frame has the same edges
    in the same order as the last, each edge's height terms (dz^2, dz^2 (s_i^2 + s_j^2), |dz|,
    and whether it keeps its slant and sigma) are the last frame's, and only the terms of the
    slant are worked out: the same operations on the same values, so the same floats."""

    def __init__(self) -> None:
        self._heights: tuple[float, ...] | None = None
        self._sigmas: tuple[float, ...] = ()
        self._keys: tuple[Pair, ...] = ()
        self._terms: list[tuple[float, float, float, bool]] = []

    def __call__(self, ranges: Mapping[Pair, float], heights: Sequence[float], height_sigmas: Sequence[float],
                 sigma: float | Mapping[Pair, float], climb_rates: Sequence[float] | None = None,
                 ages: Mapping[Pair, float] | None = None) -> HorizontalRanges:
        if climb_rates is not None and (len(climb_rates) != len(heights) or ages and any(climb_rates)):
            self._heights = None
            return horizontal_ranges(ranges, heights, height_sigmas, sigma, climb_rates, ages)
        keys, h, hs = tuple(ranges), tuple(heights), tuple(height_sigmas)
        if keys != self._keys or h != self._heights or hs != self._sigmas:
            self._terms = _height_terms(keys, h, hs)
            self._keys, self._heights, self._sigmas = keys, h, hs
        per_edge = isinstance(sigma, Mapping)
        sqrt = math.sqrt
        out: dict[Pair, float] = {}
        sigmas: dict[Pair, float] = {}
        bad: list[Pair] = []
        for (e, slant), (dzdz, dz_var, dz_abs, same) in zip(ranges.items(), self._terms, strict=True):
            s_e = sigma[e] if per_edge else sigma  # type: ignore[index]
            if same or slant <= 0.0 or slant == math.inf:
                out[e], sigmas[e] = slant, s_e
                continue
            if not slant >= dz_abs:  # also refuses NaN
                bad.append(e)
                continue
            h2 = slant * slant - dzdz
            out[e] = sqrt(h2)
            v = slant * slant * s_e * s_e + dz_var
            root = sqrt(v)
            sigmas[e] = sqrt(v / (root if root > h2 else h2))
        return HorizontalRanges(out, sigmas, tuple(sorted(bad)))


def _height_terms(keys: tuple[Pair, ...], heights: tuple[float, ...],
                  height_sigmas: tuple[float, ...]) -> list[tuple[float, float, float, bool]]:
    """Per edge of ``keys``: dz^2, dz^2 (s_i^2 + s_j^2), |dz|, and True when dz and both sigmas
    are zero (the slant and its sigma stay), as ``horizontal_ranges`` works them out."""
    n = len(heights)
    if len(height_sigmas) != n:
        raise LocalizationError(f"height_sigmas: one per node ({n}), got {len(height_sigmas)}")
    terms = []
    for i, j in keys:
        if not (0 <= i < n and 0 <= j < n):
            raise LocalizationError(f"ranges: pair ({i}, {j}) names a node outside 0..{n - 1}")
        s_i, s_j = height_sigmas[i], height_sigmas[j]
        dz = heights[i] - heights[j]
        terms.append((dz * dz, dz * dz * (s_i ** 2 + s_j ** 2), abs(dz), dz == 0.0 and s_i == 0.0 and s_j == 0.0))
    return terms
