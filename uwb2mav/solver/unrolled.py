"""Straight-line Python kernels of small layouts: the Gauss-Newton predictor without numpy.

On a problem of a few nodes each numpy call costs about a microsecond whatever its size, and
one Gauss-Newton step takes a dozen of them; the same step written out for one layout, float
by float (edge vectors, lengths, unit vectors, residuals, J^T J, J^T r, their Cholesky
solve, the halvings), runs in a few microseconds. ``kernels(layout, scaled)`` writes and
compiles that code once per layout (``UNROLL_PARAMS`` parameters at most, and only once the
layout has been solved ``UNROLL_AFTER`` times: a layout seen once is not worth its
compilation). ``predict`` runs ``joint.predict``'s algorithm on it, step for step: the same
steps, halvings and stopping rules, with the sums taken in another order, so that the
iterates agree to rounding. ``covariance`` inverts the converged J^T J the same way and
gives the nodes' covariance blocks, where the matrix is clearly of full rank (``joint.fit``
then skips ``integrity.unobservable``, which would find nothing); ``Kernels.blocks`` gives the
blocks alone (the Localizer's warm path, ``joint.warm_fit``, which asks ``ready`` for the
kernels without counting a use).

The code is generated from the layout's index arrays only (which coordinate of which node
each parameter is, the gauge's constants), never from data.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from uwb2mav.solver.problem import Layout, Objective

UNROLL_PARAMS = 10
"""Layouts with more parameters keep the numpy path: the Cholesky code grows as parameters^3,
and a full mesh of seven nodes (11 parameters, 21 edges) is where the two cost the same."""

UNROLL_AFTER = 2
"""A layout's kernels are compiled on its solve after this many (a one-off layout is not)."""

TINY = 1e-9
"""Edges shorter than this (metres) take it as their length in the unit vector, as
``problem.Objective.geometry`` does."""

COST_ROUNDING = 1e-12
"""As ``joint.COST_ROUNDING``."""


@dataclass(frozen=True)
class Kernels:
    """A layout's compiled kernels.

    ``run(x, m, s, limit, step_done, steps, prev)`` -> (status, values, cost): the predictor
    from parameters ``x`` (K floats) with measured lengths ``m`` (E) and edge scales ``s`` (E;
    None when compiled unscaled); ``prev``: None, or the ``values`` of a run that converged
    at this very ``x`` with these ``s`` (status 0). Status 0: converged (the gradient's squared norm below
    ``limit``); 1: converged by a last step below ``step_done`` (J^T J is then the one at the
    point before it, as in ``joint.predict``); ``values`` the point reached (K), J^T J
    (K * K, row-major), scaled residuals (E), unit vectors times the scale (2E, x and y of
    each edge in turn) and lengths (E), one flat tuple. Status 2: stopped, ``values`` the
    point alone.
    ``inverse(n, s2)`` -> (smallest pivot of the unit-diagonal Cholesky factor of N, squared;
    N^-1 as K * K floats, row-major; each node's 2 x 2 block of s2 N^-1, N * 4 floats, zero
    for fixed coordinates and NaN for nodes not located), None where N is not positive
    definite.
    """

    run: Callable[..., tuple]
    inverse: Callable[..., tuple | None]
    blocks: Callable[..., tuple | None]
    """``inverse`` without N^-1: (smallest pivot, the blocks), the same floats."""
    last: list = field(default_factory=lambda: [None])
    """[(x, s, values)] of the last run that converged by the gradient test: a next start at
    exactly that ``x`` (the previous frame's solution) with the same ``s`` passes ``values``
    as ``run``'s ``prev``, and the run takes its geometry and J^T J from it (the same numbers
    it would compute)."""


_uses: dict[int, tuple[Layout, int]] = {}


def kernels(layout: Layout, scaled: bool) -> Kernels | None:
    """The layout's kernels, or None where it keeps the numpy path (too large, not dense, or
    not yet used UNROLL_AFTER times)."""
    if layout.edge_blocks is None or not 0 < layout.n_params <= UNROLL_PARAMS:
        return None
    hit = _uses.get(id(layout))
    count = hit[1] + 1 if hit is not None and hit[0] is layout else 1
    if count <= UNROLL_AFTER:
        if len(_uses) > 1024:
            _uses.clear()
        _uses[id(layout)] = (layout, count)
        return None
    return _compiled(layout, scaled)


def ready(layout: Layout, scaled: bool) -> Kernels | None:
    """What ``kernels`` would give now, without counting a use: the compiled kernels where
    the layout's next ``kernels`` call returns them, else None (``joint.warm_fit`` leaves such
    a frame to ``joint.fit``, which counts it)."""
    if layout.edge_blocks is None or not 0 < layout.n_params <= UNROLL_PARAMS:
        return None
    hit = _uses.get(id(layout))
    count = hit[1] + 1 if hit is not None and hit[0] is layout else 1
    return _compiled(layout, scaled) if count > UNROLL_AFTER else None


@lru_cache(maxsize=128)
def _compiled(layout: Layout, scaled: bool) -> Kernels:
    namespace: dict = {"sqrt": math.sqrt, "inf": math.inf, "nan": math.nan}
    k = layout.n_params
    blocks = layout.block_index.reshape(-1).tolist()
    source = _run_source(layout, scaled) + _inverse_source(k, blocks) + _inverse_source(k, blocks, True)
    exec(compile(source, f"<unrolled {id(layout)}>", "exec"), namespace)
    return Kernels(namespace["run"], namespace["inverse"], namespace["blocks"])


def _run_source(layout: Layout, scaled: bool) -> str:
    """``Kernels.run``: ``joint.predict``'s loop, every coordinate, edge and matrix entry a
    local variable."""
    k = layout.n_params
    colmap = layout.colmap.tolist()
    const = layout.const.tolist()
    edges = layout.edges
    e_all = range(len(edges))

    def coord(c: int, point: str) -> str:
        return f"{point}{colmap[c]}" if colmap[c] < k else repr(const[c])

    def geometry(point: str, pad: str) -> list[str]:
        out = []
        for e, (i, j) in enumerate(edges):
            out.append(f"{pad}dx = {coord(2 * i, point)} - {coord(2 * j, point)}")
            out.append(f"{pad}dy = {coord(2 * i + 1, point)} - {coord(2 * j + 1, point)}")
            out.append(f"{pad}l{e} = sqrt(dx * dx + dy * dy)")
            out.append(f"{pad}q = l{e} if l{e} > {TINY!r} else {TINY!r}")
            if scaled:
                out += [f"{pad}ux{e} = dx / q * s{e}", f"{pad}uy{e} = dy / q * s{e}",
                        f"{pad}r{e} = (l{e} - m{e}) * s{e}"]
            else:
                out += [f"{pad}ux{e} = dx / q", f"{pad}uy{e} = dy / q", f"{pad}r{e} = l{e} - m{e}"]
        out.append(f"{pad}cost_t = {' + '.join(f'r{e} * r{e}' for e in e_all)}")
        return out

    normal: dict[tuple[int, int], list[str]] = {}
    grad: dict[int, list[str]] = {}
    for e, (i, j) in enumerate(edges):
        entries = [(colmap[c], name, sign) for c, name, sign in
                   ((2 * i, f"ux{e}", 1), (2 * i + 1, f"uy{e}", 1), (2 * j, f"ux{e}", -1), (2 * j + 1, f"uy{e}", -1))
                   if colmap[c] < k]
        for p, a, sa in entries:
            grad.setdefault(p, []).append(f"{'+' if sa > 0 else '-'} {a} * r{e}")
            for q, b, sb in entries:
                if q >= p:
                    normal.setdefault((p, q), []).append(f"{'+' if sa * sb > 0 else '-'} {a} * {b}")
    pad = " " * 8
    xs = ", ".join(f"x{p}" for p in range(k))
    ts = ", ".join(f"t{p}" for p in range(k))
    n_flat = ", ".join(f"n{min(p, q)}_{max(p, q)}" for p in range(k) for q in range(k))
    done = (f"({xs}, {n_flat}, {', '.join(f'r{e}' for e in e_all)}, {', '.join(f'ux{e}, uy{e}' for e in e_all)}, "
            f"{', '.join(f'l{e}' for e in e_all)}), cost")
    lines = ["def run(x, m, s, limit, step_done, steps, prev):", f"    {xs}, = x",
             f"    {', '.join(f'm{e}' for e in e_all)}, = m"]
    if scaled:
        lines.append(f"    {', '.join(f's{e}' for e in e_all)}, = s")
    # a start where the last run converged: its geometry and J^T J as they were
    lines += ["    if prev is not None:", f"        {done.rsplit(', cost', 1)[0][1:-1]}, = prev"]
    lines += [f"        r{e} = (l{e} - m{e}) * s{e}" if scaled else f"        r{e} = l{e} - m{e}" for e in e_all]
    lines += [f"        cost_t = {' + '.join(f'r{e} * r{e}' for e in e_all)}", "        fresh = False", "    else:"]
    lines += geometry("x", pad)
    lines += [f"{pad}fresh = True", "    cost = cost_t", "    for _ in range(steps):", f"{pad}if fresh:"]
    for p in range(k):
        for q in range(p, k):
            lines.append(f"{pad}    n{p}_{q} = {_sum(normal.get((p, q), []))}")
    lines.append(f"{pad}fresh = True")
    for p in range(k):
        lines.append(f"{pad}g{p} = {_sum(grad.get(p, []))}")
    lines += [f"{pad}if {' + '.join(f'g{p} * g{p}' for p in range(k))} < limit:",
              f"{pad}    return 0, {done}"]
    # Cholesky N = C C^T (a NaN pivot fails too), then C C^T d = -g
    for j in range(k):
        lines.append(f"{pad}t = n{j}_{j}{''.join(f' - c{j}_{i} * c{j}_{i}' for i in range(j))}")
        lines += [f"{pad}if not t > 0.0:", f"{pad}    return 2, ({xs},), cost"]
        lines.append(f"{pad}c{j}_{j} = sqrt(t)")
        for i in range(j + 1, k):
            lines.append(f"{pad}c{i}_{j} = (n{j}_{i}{''.join(f' - c{i}_{m} * c{j}_{m}' for m in range(j))}) / c{j}_{j}")
    for i in range(k):
        lines.append(f"{pad}y{i} = (-g{i}{''.join(f' - c{i}_{m} * y{m}' for m in range(i))}) / c{i}_{i}")
    for i in reversed(range(k)):
        lines.append(f"{pad}d{i} = (y{i}{''.join(f' - c{m}_{i} * d{m}' for m in range(i + 1, k))}) / c{i}_{i}")
    lines += [f"{pad}size = max({', '.join(f'abs(d{p})' for p in range(k))}{', 0.0' if k == 1 else ''})",
              f"{pad}if not size < inf:",
              f"{pad}    return 2, ({xs},), cost",
              f"{pad}last = size < step_done",
              f"{pad}for _halving in range(1 if last else 4):"]
    lines += [f"{pad}    t{p} = x{p} + d{p}" for p in range(k)]
    lines += geometry("t", pad + "    ")
    lines += [f"{pad}    if last or cost_t <= cost * {1 + COST_ROUNDING!r}:", f"{pad}        break"]
    lines += [f"{pad}    d{p} = d{p} / 2" for p in range(k)]
    lines += [f"{pad}else:", f"{pad}    return 2, ({xs},), cost",
              f"{pad}{xs}, = {ts},", f"{pad}cost = cost_t",
              f"{pad}if last:", f"{pad}    return 1, {done}",
              "    return 2, (" + xs + ",), cost", ""]
    return "\n".join(lines)


def _sum(terms: list[str]) -> str:
    if not terms:
        return "0.0"
    text = " ".join(terms)
    return text[2:] if text.startswith("+ ") else text


def _cholesky_lines(k: int) -> list[str]:
    lines = [f"    {', '.join(f'a{p}_{q}' for p in range(k) for q in range(k))}, = n"]
    for j in range(k):
        lines.append(f"    t = a{j}_{j}{''.join(f' - c{j}_{i} * c{j}_{i}' for i in range(j))}")
        lines.append("    if not t > 0.0:")
        lines.append("        return None")
        lines.append(f"    c{j}_{j} = sqrt(t)")
        for i in range(j + 1, k):
            lines.append(f"    c{i}_{j} = (a{j}_{i}{''.join(f' - c{i}_{m} * c{j}_{m}' for m in range(j))}) / c{j}_{j}")
    return lines


def _inverse_source(k: int, blocks: list[int], only_blocks: bool = False) -> str:
    """N = L L^T; W = L^-1 (lower); N^-1 = W^T W; the unit-diagonal factor's pivots L_jj^2 / N_jj;
    ``blocks`` the entries (upper triangle, flat) of each node's 2 x 2 block, K * K a zero and
    K * K + 1 a NaN. ``only_blocks``: ``Kernels.blocks``, without the rest of N^-1."""
    lines = [f"def {'blocks' if only_blocks else 'inverse'}(n, s2):", *_cholesky_lines(k)]
    wanted = {i for i in blocks if i < k * k}
    lines.append(f"    low = min({', '.join(f'c{j}_{j} * c{j}_{j} / a{j}_{j}' for j in range(k))})" if k > 1
                 else "    low = c0_0 * c0_0 / a0_0")
    for i in range(k):
        lines.append(f"    w{i}_{i} = 1.0 / c{i}_{i}")
        for j in range(i):
            lines.append(f"    w{i}_{j} = -({' + '.join(f'c{i}_{m} * w{m}_{j}' for m in range(j, i))}) * w{i}_{i}")
    for p in range(k):
        for q in range(p, k):
            if not only_blocks or p * k + q in wanted:
                lines.append(f"    v{p}_{q} = {' + '.join(f'w{m}_{p} * w{m}_{q}' for m in range(q, k))}")
    flat = ", ".join(f"v{min(p, q)}_{max(p, q)}" for p in range(k) for q in range(k))
    picked = ", ".join("0.0" if i == k * k else "nan" if i == k * k + 1 else f"v{i // k}_{i % k} * s2" for i in blocks)
    lines.append(f"    return low, ({picked},)" if only_blocks else f"    return low, ({flat},), ({picked},)")
    lines.append("")
    return "\n".join(lines)


def covariance(kern: Kernels, normal: tuple, sigma: float, rank_tol: float) -> tuple[tuple, np.ndarray] | None:
    """((J^T W J)^-1 as K * K floats, row-major; per-node covariance blocks sigma^2 (N, 2, 2),
    m^2: zero for fixed coordinates, NaN for nodes not located) from the kernels' J^T J (a
    tuple as ``run`` gives it), where the matrix is clearly of full rank: the smallest pivot
    of its unit-diagonal Cholesky factor, squared, above ``rank_tol``; None otherwise."""
    out = kern.inverse(normal, sigma * sigma)
    if out is None or not out[0] > rank_tol:
        return None
    return out[1], np.array(out[2]).reshape(-1, 2, 2)


def predict(objective: Objective, kern: Kernels, x: np.ndarray, gtol: float, step_done: float,
            steps: int = 20) -> tuple[np.ndarray, np.ndarray | None, float]:
    """``joint.predict`` (linear loss) on the layout's kernels: (point, J^T J there when it
    converged else None, cost); the converged point's geometry kept on ``objective`` (and
    J^T J as the kernels' tuple, ``Objective.kernel_normal``). The arrays are disjoint views of one."""
    start = tuple(x.tolist())
    s = None if objective.scale is None else tuple(objective.scale.tolist())
    last = kern.last[0]
    prev = last[2] if last is not None and last[0] == start and last[1] == s else None
    status, values, cost = kern.run(start, objective.measured.tolist(), s, (gtol / 2) ** 2,  # bounds trf's inf-norm
                                    step_done, steps, prev)
    if status == 2:
        return np.array(values), None, cost
    k = len(x)
    if status == 0:
        kern.last[0] = (values[:k], s, values)
    flat = np.array(values)
    e = len(objective.measured)
    kk = k + k * k
    point = flat[:k]
    objective.keep(point, flat[kk:kk + e], flat[kk + e:kk + 3 * e].reshape(-1, 2), flat[kk + 3 * e:])
    matrix = flat[k:kk].reshape(k, k)
    objective.kernel_normal = (matrix, values[k:kk])
    return point, matrix, cost
