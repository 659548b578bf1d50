"""The flags of one small solved frame (at most ``SMALL_NODES`` nodes) in plain Python floats.

On arrays of a few elements the array path's time (``flags.geometry_flags``,
``flags.undecided_side``, ``joint.flags_of``) is numpy's cost per call, not arithmetic: a
4-node frame spends some 70 us in about 80 calls. Here the same tests run over a plan of the
layout (each node's incidences, candidate masks and thresholds, made once per layout, which
is cached and stable from frame to frame while the edge set stays):

- the DEGENERATE shape test and the curvature bound (``flags._surely_linear``), and the
  MIRROR cost rise of each node's reflection across its neighbours' line, with the gauge's,
  the prior's and the convention's rules that clear it;
- the side test of ``flags.undecided_side``.

What a quiet frame does not reach runs on the array path, with the array functions
themselves: the curvature search (``flags.nonlinearity``) where the bound cannot clear a
node, ``undecided_side`` past its scalar first test, the ``steady_nodes`` of a frame that
still has a MIRROR candidate, and the spread rules (``spread_gauge_mirror``,
``spread_mirror``) of a frame with a MIRROR, INCONSISTENT or DEGENERATE bit. The formulas
are the array path's, in Python complex arithmetic (an edge's u^2 once for both its ends: it
is the same from either); they agree with numpy's to the last bit or two (numpy's SIMD loops
fuse multiply-adds and sum in another order), so a decision could differ only where a
statistic sits on its threshold to about 1e-16 relative. ``benchmarks.ab_flags`` and
``tests/test_smallframe.py`` compare the two paths. The per-node tests (``_per_node``) also
come compiled per plan as straight-line code (``quiet_tests``: the same floats, for the
Localizer's warm frames).
"""

from __future__ import annotations

import cmath
import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from uwb2mav.solver.flags import (
    CURVATURE_LIMIT,
    MIRROR_CHI2,
    NodeFlag,
    _flag_candidates,
    _side_tested,
    nonlinearity,
    side_nodes,
    spread_gauge_mirror,
    spread_mirror,
    steady_nodes,
    undecided_side,
    unsided,
)
from uwb2mav.solver.problem import Layout

SMALL_NODES = 8
"""Frames of at most this many nodes take the scalar path (``solution_flags``)."""

_DEGENERATE = int(NodeFlag.DEGENERATE)
_MIRROR = int(NodeFlag.MIRROR)
_UNDERDETERMINED = int(NodeFlag.UNDERDETERMINED)
_NOT_CONVERGED = int(NodeFlag.NOT_CONVERGED)
_INCONSISTENT = int(NodeFlag.INCONSISTENT)
_SPREAD = int(NodeFlag.MIRROR | NodeFlag.INCONSISTENT | NodeFlag.DEGENERATE)
_GAUGE_HIT = int(NodeFlag.MIRROR | NodeFlag.DEGENERATE)
_LIMIT2 = CURVATURE_LIMIT**2


@dataclass(frozen=True)
class Plan:
    """A layout's per-node structure for the scalar tests."""

    n: int
    edges: tuple[tuple[int, int], ...]
    """``Layout.edges``."""
    runs: tuple[tuple[int, tuple[tuple[int, int], ...], int, bool, bool, float], ...]
    """(node, its incidences (neighbour, edge) in the layout's order, degree, may be
    DEGENERATE, may be MIRROR, DEGENERATE threshold on |sum w^2|) of every node with edges."""
    redundant: tuple[tuple[int, int], ...]
    """(node, degree) of the nodes the curvature test applies to: may be DEGENERATE, more than
    two ranges."""
    convention: frozenset[int]
    """``flags.side_nodes``."""
    unsided: tuple[int, ...]
    """``flags.unsided``."""
    surveyed: bool
    located: tuple[int, ...]
    side: tuple[int, int, int] | None
    """(side line's two nodes, ``positive_y``) where ``undecided_side`` applies, else None."""
    defining: tuple[int, ...]
    """``Gauge.defining``."""


@lru_cache(maxsize=256)
def plan(layout: Layout, positive_y: int) -> Plan:
    """The scalar tests' structure of ``layout`` with ``positive_y`` (cached with it)."""
    may_degenerate, may_mirror, threshold = _flag_candidates(layout, positive_y)
    node, other, edge = layout.inc_node.tolist(), layout.inc_other.tolist(), layout.inc_edge.tolist()
    degree = layout.degree.tolist()
    runs = []
    for k in layout.inc_owner.tolist():
        incidences = tuple((o, e) for kk, o, e in zip(node, other, edge, strict=True) if kk == k)
        runs.append((k, incidences, degree[k], bool(may_degenerate[k]), bool(may_mirror[k]), float(threshold[k])))
    redundant = tuple((k, degree[k]) for k in range(layout.n_nodes) if may_degenerate[k] and degree[k] > 2)
    g = layout.gauge
    side = None
    if _side_tested(layout):
        line = g.side_line
        assert line is not None
        side = (line[0], line[1], g.positive_y)
    return Plan(layout.n_nodes, layout.edges, tuple(runs), redundant,
                frozenset(np.flatnonzero(side_nodes(layout)).tolist()),
                tuple(np.flatnonzero(unsided(layout, positive_y)).tolist()), g.surveyed,
                tuple(np.flatnonzero(layout.located).tolist()), side, g.defining)


def geometry_bits(layout: Layout, positions: np.ndarray, fitted: np.ndarray, measured: np.ndarray,
                  positive_y: int, sigma: float, initial: np.ndarray | None, weights: np.ndarray | None = None,
                  covariances: np.ndarray | None = None) -> list[int]:
    """``flags.geometry_flags`` of one frame, as a list of N ints.

    ``positions`` (N, 2) with finite rows for every located node, metres; ``fitted`` and
    ``measured`` (E,) edge lengths; ``initial`` (N, 2) or None; ``weights`` (E,) or None;
    ``covariances`` (N, 2, 2) m^2 or None."""
    return _bits(layout, plan(layout, positive_y), positions.tolist(), fitted.tolist(), measured.tolist(),
                 None if weights is None else weights.tolist(), sigma, initial,
                 None if covariances is None else covariances.tolist(),
                 lambda: _Arrays(positions, fitted, measured, weights, covariances))


@dataclass
class _Arrays:
    """A frame's arrays, for the tests that run on the array path."""

    positions: np.ndarray
    fitted: np.ndarray
    measured: np.ndarray
    weights: np.ndarray | None
    covariances: np.ndarray | None
    located: np.ndarray | None = None
    """(N, 2) the positions with NaN rows for nodes not located (``positions`` has zeros there)."""
    scale: np.ndarray | None = None
    """(E,) sigma / sigma_e, None: one sigma."""


def _bits(layout: Layout, p: Plan, pos: list, fit: list[float], meas: list[float], w: list[float] | None,
          sigma: float, initial: np.ndarray | list | Callable[[], list] | None, cov: list | None,
          arrays_of: Callable[[], _Arrays], quiet: Callable | None = None) -> list[int]:
    """``geometry_bits`` from the frame's ``tolist()``s (``cov`` None: no curvature test);
    ``initial`` (N, 2), its ``_complex_rows`` or a function that gives them; ``arrays_of`` gives the arrays where the
    array path takes over; ``quiet``: the plan's ``quiet_tests`` (for ``w`` None or not)."""
    out = [0] * p.n
    if not p.runs:
        return out
    band = MIRROR_CHI2 * sigma**2
    if quiet is not None:
        out, sizes, candidates, z, linear = quiet(pos, fit, meas, w, band, cov)
    else:
        out, sizes, candidates, z = _per_node(p, pos, fit, meas, w, band, out)
        linear = None
    return _rest(layout, p, out, sizes, candidates, z, fit, w, sigma, initial, cov, arrays_of, linear)


def _per_node(p: Plan, pos: list, fit: list[float], meas: list[float], w: list[float] | None, band: float,
              out: list[int]) -> tuple[list[int], list[float], list[tuple], list[complex]]:
    """The DEGENERATE shape test and the MIRROR cost rise of every node of the plan: (bits,
    each node's |sum w^2|, MIRROR candidates (node, centre, scatter, reflection), the nodes
    as x + iy)."""
    z = [complex(x, y) for x, y in pos]
    squares = [c * c for c in z]
    usq = []  # (u_e)^2 of every edge: the same from either end
    here = []  # squared residual of every edge
    for (i, j), d, m in zip(p.edges, fit, meas, strict=False):
        r = d - m
        here.append(r * r)
        u = (z[i] - z[j]) / (1e-9 if d < 1e-9 else d)
        usq.append(u * u)
    sizes = [0.0] * p.n
    candidates = []
    for k, incidences, deg, may_degenerate, may_mirror, threshold in p.runs:
        spread = total = moment = 0j
        for o, e in incidences:
            spread += usq[e]
            total += z[o]
            moment += squares[o]
        if may_degenerate:
            size = sizes[k] = abs(spread)
            if size > threshold:
                out[k] = _DEGENERATE
        if may_mirror:
            centre = total / deg
            scatter = moment - deg * (centre * centre)
            length = abs(scatter)
            turn = scatter / length if length != 0 else 1.0  # no best-fit line: reflect across x
            mirrored = centre + turn * (z[k] - centre).conjugate()
            rise = 0.0
            if w is None:
                for o, e in incidences:
                    there = abs(mirrored - z[o]) - meas[e]
                    rise += there * there - here[e]
            else:
                for o, e in incidences:
                    there = abs(mirrored - z[o]) - meas[e]
                    rise += (there * there - here[e]) * w[e]
            if rise < band:
                candidates.append((k, centre, scatter, mirrored))
    return out, sizes, candidates, z


_quiet: dict[tuple[int, bool], tuple[Plan, Callable]] = {}


def quiet_tests(p: Plan, weighted: bool) -> Callable:
    """``_per_node`` of the plan as straight-line code, compiled: the same operations in the
    same order (so the same floats), without the loops, and ``_surely_linear`` (True where
    ``cov`` is None); ``weighted``: for a ``w`` list (else None). Compiled once per plan, on
    its first use (warm frames: ``localization.Localizer``)."""
    hit = _quiet.get((id(p), weighted))
    if hit is not None and hit[0] is p:
        return hit[1]
    namespace: dict = {}
    exec(compile(_quiet_source(p, weighted), f"<quiet tests {id(p)}>", "exec"), namespace)
    if len(_quiet) > 256:
        _quiet.clear()
    _quiet[(id(p), weighted)] = (p, namespace["quiet"])
    return namespace["quiet"]  # type: ignore[no-any-return]


def _quiet_source(p: Plan, weighted: bool) -> str:
    n, e_all = p.n, range(len(p.edges))
    pad = "    "
    lines = ["def quiet(pos, fit, meas, w, band, cov):"]
    lines.append(f"{pad}{', '.join(f'(x{k}, y{k})' for k in range(n))}, = pos")
    lines.append(f"{pad}{', '.join(f'f{e}' for e in e_all)}, = fit")
    lines.append(f"{pad}{', '.join(f'm{e}' for e in e_all)}, = meas")
    if weighted:
        lines.append(f"{pad}{', '.join(f'w{e}' for e in e_all)}, = w")
    lines += [f"{pad}z{k} = complex(x{k}, y{k})" for k in range(n)]
    squared = sorted({o for _, incidences, _, _, may_mirror, _ in p.runs if may_mirror for o, _ in incidences})
    lines += [f"{pad}q{k} = z{k} * z{k}" for k in squared]
    spreads = {e for _, incidences, _, may_degenerate, _, _ in p.runs if may_degenerate for _, e in incidences}
    residuals = {e for _, incidences, _, _, may_mirror, _ in p.runs if may_mirror for _, e in incidences}
    for e, (i, j) in enumerate(p.edges):
        if e in residuals:
            lines += [f"{pad}r = f{e} - m{e}", f"{pad}h{e} = r * r"]
        if e in spreads:
            lines += [f"{pad}u = (z{i} - z{j}) / (1e-9 if f{e} < 1e-9 else f{e})", f"{pad}v{e} = u * u"]
    lines += [f"{pad}o{k} = 0" for k in range(n)]
    lines += [f"{pad}s{k} = 0.0" for k in range(n)]
    lines.append(f"{pad}cand = []")
    for k, incidences, deg, may_degenerate, may_mirror, threshold in p.runs:
        if may_degenerate:
            lines.append(f"{pad}s{k} = abs(0j{''.join(f' + v{e}' for _, e in incidences)})")
            lines += [f"{pad}if s{k} > {threshold!r}:", f"{pad}    o{k} = {_DEGENERATE}"]
        if may_mirror:
            lines.append(f"{pad}c = (0j{''.join(f' + z{o}' for o, _ in incidences)}) / {deg}")
            lines.append(f"{pad}sc = (0j{''.join(f' + q{o}' for o, _ in incidences)}) - {deg} * (c * c)")
            lines += [f"{pad}ln = abs(sc)", f"{pad}mr = c + (sc / ln if ln != 0 else 1.0) * (z{k} - c).conjugate()"]
            lines.append(f"{pad}rise = 0.0")
            for o, e in incidences:
                lines.append(f"{pad}t = abs(mr - z{o}) - m{e}")
                lines.append(f"{pad}rise += (t * t - h{e}) * w{e}" if weighted else f"{pad}rise += t * t - h{e}")
            lines += [f"{pad}if rise < band:", f"{pad}    cand.append(({k}, c, sc, mr))"]
    lines.append(f"{pad}lin = True")
    if p.redundant:
        lines += [f"{pad}if cov is not None:", f"{pad}    dm = min(fit)",
                  f"{pad}    ratio = max(w) / min(w)" if weighted else f"{pad}    ratio = 1.0"]
        for k, deg in p.redundant:
            lines += [f"{pad}    e{k} = dm * dm * (({deg} - s{k}) / 2)", f"{pad}    if not e{k} > 0:",
                      f"{pad}        lin = False"]
        lines.append(f"{pad}    if lin:")
        for k, deg in p.redundant:
            lines += [f"{pad}        c = cov[{k}]",
                      f"{pad}        if not (c[0][0] + c[1][1]) * (ratio * {deg}) < {_LIMIT2!r} * e{k}:",
                      f"{pad}            lin = False"]
    lines.append(f"{pad}return [{', '.join(f'o{k}' for k in range(n))}], [{', '.join(f's{k}' for k in range(n))}], "
                 f"cand, [{', '.join(f'z{k}' for k in range(n))}], lin")
    return "\n".join(lines) + "\n"


def _rest(layout: Layout, p: Plan, out: list[int], sizes: list[float], candidates: list[tuple], z: list[complex],
          fit: list[float], w: list[float] | None, sigma: float, initial: np.ndarray | list | Callable[[], list] | None,
          cov: list | None, arrays_of: Callable[[], _Arrays], linear: bool | None = None) -> list[int]:
    """``_bits`` after ``_per_node``: the curvature test, and the rules that clear a MIRROR
    candidate (congruent, the prior's side, the convention, the steady nodes); ``linear``:
    ``_surely_linear``'s answer where it is known."""
    if cov is not None and p.redundant and not (_surely_linear(cov, fit, w, p, sizes) if linear is None else linear):
        arrays = arrays_of()
        kappa = nonlinearity(arrays.positions[None], arrays.covariances[None], layout, arrays.fitted[None],
                             arrays.weights)[0].tolist()
        for k, _ in p.redundant:
            if kappa[k] > CURVATURE_LIMIT:
                out[k] |= _DEGENERATE
    if candidates and not p.surveyed:
        candidates = [c for c in candidates if not _congruent(z, p.located, c, sigma)]
    if candidates:
        if initial is None or type(initial) is list:
            prior = initial
        else:
            prior = initial() if callable(initial) else _complex_rows(initial)
        if prior is not None:
            # stays on the side it was tracked on
            candidates = [c for c in candidates
                          if not (prior[c[0]] is not None and abs(prior[c[0]] - z[c[0]]) < abs(prior[c[0]] - c[3]))]
            if p.convention:
                candidates = [c for c in candidates if not (c[0] in p.convention and prior[c[0]] is None)]
        elif p.convention:
            candidates = [c for c in candidates if c[0] not in p.convention]
    if candidates or p.unsided:
        ambiguous = {c[0] for c in candidates}
        ambiguous.update(p.unsided)
        arrays = arrays_of()
        weights = arrays.weights
        sigma_e = sigma if weights is None else sigma / np.sqrt(weights)
        steady = steady_nodes(layout, arrays.positions, arrays.measured, sigma_e).tolist()
        for k in ambiguous:
            if not steady[k]:
                out[k] |= _MIRROR
    return out


def _complex_rows(rows: np.ndarray) -> list[complex | None]:
    """x + iy of each row of (N, 2); None where a coordinate is not finite (no prior)."""
    out: list[complex | None] = []
    for x, y in rows.tolist():
        out.append(complex(x, y) if math.isfinite(x) and math.isfinite(y) else None)
    return out


def _surely_linear(cov: list, fit: list[float], w: list[float] | None, p: Plan, sizes: list[float]) -> bool:
    """``flags._surely_linear`` of one frame for the plan's redundant nodes (``sizes``: each
    node's |sum w^2|)."""
    d_min = min(fit)
    ratio = 1.0 if w is None else max(w) / min(w)
    denoms = []
    for k, deg in p.redundant:
        denom = d_min * d_min * ((deg - sizes[k]) / 2)
        if not denom > 0:
            return False
        denoms.append((k, deg, denom))
    for k, deg, denom in denoms:
        c = cov[k]
        if not (c[0][0] + c[1][1]) * (ratio * deg) < _LIMIT2 * denom:
            return False
    return True


def _congruent(z: list[complex], located: tuple[int, ...], candidate: tuple, sigma: float) -> bool:
    """``flags._congruent`` of one candidate: every other located node within sigma of the
    line its reflection is across."""
    k, centre, scatter, _ = candidate
    length = abs(scatter)
    direction = cmath.sqrt(scatter / length).conjugate() if length > 0 else 1.0
    off = [abs(((z[o] - centre) * direction).imag) for o in located if o != k]
    return not off or max(off) < sigma


def _side_close(p: Plan, pos: list, cov: list) -> bool:
    """``undecided_side``'s first test in floats: ``positive_y`` within sqrt(MIRROR_CHI2) of its
    sigma of the side line (False where the plan has no side test)."""
    if p.side is None:
        return False
    a, b, py = p.side
    (ax, ay), (bx, by), (px, py_) = pos[a], pos[b], pos[py]
    dx, dy = bx - ax, by - ay
    ll = dx * dx + dy * dy
    c = cov[py]
    if not ll > 0:
        return False
    h2 = (dx * (py_ - ay) - dy * (px - ax)) ** 2 / ll
    var = (dy * dy * c[0][0] - 2 * dx * dy * c[0][1] + dx * dx * c[1][1]) / ll
    return bool(h2 < MIRROR_CHI2 * var)


def side_undecided(layout: Layout, positions: np.ndarray, pos: list, covariances: np.ndarray,
                   cov: list) -> list[int] | None:
    """Nodes ``flags.undecided_side`` flags in this frame (None: none); ``pos`` and ``cov``
    the ``tolist()`` of ``positions`` (N, 2) and ``covariances`` (N, 2, 2)."""
    if not _side_close(plan(layout, layout.gauge.positive_y), pos, cov):
        return None
    hit = np.flatnonzero(undecided_side(positions[None], covariances[None], layout)[0]).tolist()
    return hit or None


def solution_flags(fit, sigma: float, positive_y: int, inconsistent: np.ndarray,  # noqa: ANN001
                   prior: np.ndarray | None) -> np.ndarray:
    """The (N,) flags ``localization.solution_of`` gives a checked fit (``joint.Fit``) of a
    small frame: ``joint.flags_of``, INCONSISTENT from ``inconsistent`` (N,), the side test,
    and the spread rules; ``sigma`` the frame's reference sigma, metres; ``prior`` (N, 2)
    picks the sides of mirror ambiguities."""
    layout = fit.layout
    located = layout.located
    positions = fit.positions
    pos = np.where(located[:, None], positions, 0.0) if layout.missing else positions
    rows = pos.tolist()
    cov = fit.covariances.tolist()
    scale = fit.scale
    w = None if scale is None else [s * s for s in scale.tolist()]

    def arrays() -> _Arrays:
        return _Arrays(pos, fit.lengths, fit.measured, None if scale is None else scale**2, fit.covariances,
                       positions, scale)

    p = plan(layout, positive_y)
    flags = _bits(layout, p, rows, fit.lengths.tolist(), fit.measured.tolist(), w, sigma, prior, cov, arrays)
    for mask, bit in ((fit.mirror, _MIRROR), (fit.dropped, _UNDERDETERMINED), (inconsistent, _INCONSISTENT)):
        marked = mask.tolist()
        if True in marked:
            for k, on in enumerate(marked):
                if on:
                    flags[k] |= bit
    if fit.status <= 0:
        for k in np.flatnonzero(located).tolist():
            flags[k] |= _NOT_CONVERGED
    return finish_flags(layout, p, flags, rows, cov, sigma, arrays)


def finish_flags(layout: Layout, p: Plan, flags: list[int], rows: list, cov: list, sigma: float,
                 arrays_of: Callable[[], _Arrays]) -> np.ndarray:
    """``solution_flags`` after the geometry, mirror, dropped, inconsistent and convergence
    bits (``flags``, N ints, changed in place): the side test and the spread rules; ``rows``
    and ``cov`` the positions (zero rows for nodes not located) and covariances as lists."""
    return finish_flags_list(layout, p, flags, rows, cov, sigma, arrays_of)[0]


def finish_flags_list(layout: Layout, p: Plan, flags: list[int], rows: list, cov: list, sigma: float,
                      arrays_of: Callable[[], _Arrays]) -> tuple[np.ndarray, list[int] | None]:
    """``finish_flags``, and ``flags`` where they are its answer (None where a spread rule ran)."""
    if layout.n_params and _side_close(p, rows, cov):
        arrays = arrays_of()
        for k in np.flatnonzero(undecided_side(arrays.located[None], arrays.covariances[None], layout)[0]).tolist():
            flags[k] |= _MIRROR
    out = np.array(flags)
    for f in flags:
        if f & _SPREAD:
            arrays = arrays_of()
            sigma_e = sigma if arrays.scale is None else sigma / arrays.scale
            steady = steady_nodes(layout, arrays.located, arrays.measured, sigma_e)
            defining = layout.gauge.defining
            if defining and any(flags[k] & _GAUGE_HIT for k in defining):
                out = spread_gauge_mirror(out, defining, layout.located & layout.free.reshape(-1, 2).any(axis=1),
                                          steady)
            return spread_mirror(out, layout, steady), None
    return out, flags
