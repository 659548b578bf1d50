"""Straight-line Python kernels of small layouts: the Gauss-Newton predictor without numpy.

On a problem of a few nodes each numpy call costs about a microsecond whatever its size, and
one Gauss-Newton step takes a dozen of them; the same step written out for one layout, float
by float (edge vectors, lengths, unit vectors, residuals, J^T J, J^T r, their Cholesky
solve), runs in a few microseconds. ``kernels(layout, scaled)`` writes and compiles that code
once per layout (``UNROLL_PARAMS`` parameters at most, and only once the layout has been
solved ``UNROLL_AFTER`` times: a layout seen once is not worth its compilation); ``predict``
runs ``joint.predict``'s algorithm on it, step for step (the same steps, halvings and
stopping rules; the sums are taken in another order, so the iterates agree to rounding).

The code is generated from the layout's index arrays only (which coordinate of which node
each parameter is, the gauge's constants), never from data.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from uwb2mav.solver.problem import Layout, Objective

UNROLL_PARAMS = 24
"""Layouts with more parameters keep the numpy path (the code grows as parameters^3)."""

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

    ``point(x, m, s)`` -> (cost, gg, g, n, r, u, l): at parameters ``x`` (list of K floats)
    with measured lengths ``m`` (E) and edge scales ``s`` (E, or None when the layout was
    compiled unscaled): the cost r^T r, the gradient's squared norm, J^T r (K), J^T J
    (K * K, row-major), scaled residuals (E), unit vectors times the scale (2E, x and y of
    each edge in turn), lengths (E).
    ``solve(n, g)`` -> (-N^-1 g as K floats, or None where N is not positive definite).
    """

    point: Callable[..., tuple]
    solve: Callable[..., tuple | None]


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


@lru_cache(maxsize=128)
def _compiled(layout: Layout, scaled: bool) -> Kernels:
    namespace: dict = {"sqrt": math.sqrt}
    exec(compile(_point_source(layout, scaled) + _solve_source(layout.n_params), f"<unrolled {id(layout)}>", "exec"),
         namespace)
    return Kernels(namespace["point"], namespace["solve"])


def _point_source(layout: Layout, scaled: bool) -> str:
    k = layout.n_params
    colmap = layout.colmap.tolist()
    const = layout.const.tolist()
    edges = layout.edges

    def coord(c: int) -> str:
        return f"x{colmap[c]}" if colmap[c] < k else repr(const[c])

    xs = ", ".join(f"x{p}" for p in range(k))
    ms = ", ".join(f"m{e}" for e in range(len(edges)))
    lines = ["def point(x, m, s):", f"    {xs}, = x", f"    {ms}, = m"]
    if scaled:
        lines.append(f"    {', '.join(f's{e}' for e in range(len(edges)))}, = s")
    normal: dict[tuple[int, int], list[str]] = {}
    grad: dict[int, list[str]] = {}
    for e, (i, j) in enumerate(edges):
        lines.append(f"    dx = {coord(2 * i)} - {coord(2 * j)}")
        lines.append(f"    dy = {coord(2 * i + 1)} - {coord(2 * j + 1)}")
        lines.append(f"    l{e} = sqrt(dx * dx + dy * dy)")
        lines.append(f"    q = l{e} if l{e} > {TINY!r} else {TINY!r}")
        if scaled:
            lines.append(f"    ux{e} = dx / q * s{e}")
            lines.append(f"    uy{e} = dy / q * s{e}")
            lines.append(f"    r{e} = (l{e} - m{e}) * s{e}")
        else:
            lines.append(f"    ux{e} = dx / q")
            lines.append(f"    uy{e} = dy / q")
            lines.append(f"    r{e} = l{e} - m{e}")
        entries = [(colmap[c], name, sign) for c, name, sign in
                   ((2 * i, f"ux{e}", 1), (2 * i + 1, f"uy{e}", 1), (2 * j, f"ux{e}", -1), (2 * j + 1, f"uy{e}", -1))
                   if colmap[c] < k]
        for p, a, sa in entries:
            grad.setdefault(p, []).append(f"{'+' if sa > 0 else '-'} {a} * r{e}")
            for q, b, sb in entries:
                if q >= p:
                    normal.setdefault((p, q), []).append(f"{'+' if sa * sb > 0 else '-'} {a} * {b}")
    for (p, q), terms in sorted(normal.items()):
        lines.append(f"    n{p}_{q} = {_sum(terms)}")
    for p in range(k):
        lines.append(f"    g{p} = {_sum(grad.get(p, []))}")
    flat = ", ".join(f"n{min(p, q)}_{max(p, q)}" if (min(p, q), max(p, q)) in normal else "0.0"
                     for p in range(k) for q in range(k))
    for p in range(k):
        for q in range(p, k):
            if (p, q) not in normal:
                lines.append(f"    n{p}_{q} = 0.0")
    e_all = range(len(edges))
    lines += [
        f"    cost = {' + '.join(f'r{e} * r{e}' for e in e_all)}",
        f"    gg = {' + '.join(f'g{p} * g{p}' for p in range(k))}",
        f"    return (cost, gg, ({', '.join(f'g{p}' for p in range(k))},), ({flat},),",
        f"            ({', '.join(f'r{e}' for e in e_all)},), ({', '.join(f'ux{e}, uy{e}' for e in e_all)},),",
        f"            ({', '.join(f'l{e}' for e in e_all)},))",
        "",
    ]
    return "\n".join(lines)


def _sum(terms: list[str]) -> str:
    if not terms:
        return "0.0"
    text = " ".join(terms)
    return text[2:] if text.startswith("+ ") else text


def _solve_source(k: int) -> str:
    """-N^-1 g by Cholesky, N = L L^T; None where a pivot is not positive (or not a number)."""
    lines = ["def solve(n, g):", f"    {', '.join(f'a{p}_{q}' for p in range(k) for q in range(k))}, = n",
             f"    {', '.join(f'g{p}' for p in range(k))}, = g"]
    for j in range(k):
        lines.append(f"    t = a{j}_{j}{''.join(f' - c{j}_{i} * c{j}_{i}' for i in range(j))}")
        lines.append("    if not t > 0.0:")
        lines.append("        return None")
        lines.append(f"    c{j}_{j} = sqrt(t)")
        for i in range(j + 1, k):
            lines.append(f"    c{i}_{j} = (a{j}_{i}{''.join(f' - c{i}_{m} * c{j}_{m}' for m in range(j))}) / c{j}_{j}")
    for i in range(k):
        lines.append(f"    y{i} = (-g{i}{''.join(f' - c{i}_{m} * y{m}' for m in range(i))}) / c{i}_{i}")
    for i in reversed(range(k)):
        lines.append(f"    z{i} = (y{i}{''.join(f' - c{m}_{i} * z{m}' for m in range(i + 1, k))}) / c{i}_{i}")
    lines.append(f"    return ({', '.join(f'z{i}' for i in range(k))},)")
    lines.append("")
    return "\n".join(lines)


def predict(objective: Objective, kern: Kernels, x: np.ndarray, gtol: float, step_done: float,
            steps: int = 20) -> tuple[np.ndarray, np.ndarray | None, float]:
    """``joint.predict`` (linear loss) on the layout's kernels: (point, J^T J there when it
    converged else None, cost); the converged point's geometry kept on ``objective``."""
    m = objective.measured.tolist()
    s = None if objective.scale is None else objective.scale.tolist()
    point, solve = kern.point, kern.solve
    limit = (gtol / 2) ** 2  # the 2-norm bounds trf's infinity norm
    xl = x.tolist()
    here = point(xl, m, s)
    cost = here[0]
    for _ in range(steps):
        if here[1] < limit:
            return _finish(objective, xl, here, here[3], cost)
        step = solve(here[3], here[2])
        if step is None:
            break
        size = max(map(abs, step))
        if not math.isfinite(size):
            break
        if size < step_done:
            # quadratic convergence: the gradient after this step is far below gtol
            xl = [a + b for a, b in zip(xl, step, strict=True)]
            there = point(xl, m, s)
            return _finish(objective, xl, there, here[3], there[0])
        for _halving in range(4):
            trial = [a + b for a, b in zip(xl, step, strict=True)]
            there = point(trial, m, s)
            if there[0] <= cost * (1 + COST_ROUNDING):
                break
            step = [v / 2 for v in step]
        else:
            break
        xl, here, cost = trial, there, there[0]
    return np.array(xl), None, cost


def _finish(objective: Objective, xl: list[float], at: tuple, normal: tuple, cost: float
            ) -> tuple[np.ndarray, np.ndarray, float]:
    k = len(xl)
    x = np.array(xl)
    objective.keep(x, np.array(at[4]), np.array(at[5]).reshape(-1, 2), np.array(at[6]))
    return x, np.array(normal).reshape(k, k), cost
