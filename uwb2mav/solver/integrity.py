"""Integrity monitoring of one solved frame, as GNSS receivers do it (RAIM with fault
detection and exclusion), and the observability of the frame as a whole.

- Detection: the sum of squared normalised residuals, sum (r_e / sigma_e)^2, against the
  chi-square quantile of the frame's redundancy (edges minus parameters) at a false-alarm
  probability of ``P_FALSE_ALARM``. Edges a robust loss has all but discarded (IRLS weight
  below ``ROBUST_KEPT``) are left out of the sum and of the redundancy.
- Exclusion: with two or more redundant edges, the edge with the largest standardised
  residual r_e / (sigma_e sqrt(redundancy number)) is the first suspect; the frame is
  solved again without each of the ``CANDIDATES`` worst suspects and tested again. Of the
  exclusions that pass, the best fit is kept; where another one that passes puts nodes
  elsewhere, the ranges cannot tell which edge is at fault and those nodes are flagged
  INCONSISTENT. When no single exclusion passes, the worst suspect goes and the search runs
  again (up to ``MAX_EXCLUDED`` edges); the nodes of the edges then excluded are flagged
  INCONSISTENT too (two faults can mask each other). An end of an excluded edge left with
  at most one range more than its free coordinates is INCONSISTENT as well
  (``joint._unchecked``): a second fault on its remaining ranges would fit as well. When
  nothing passes, every free node of the frame is INCONSISTENT.
- Observability: the rank of J^T W J with the gauge fixed. A node along the null space
  (it can move without changing any edge length) is not located.

The redundancy number of edge e is 1 - h_e, h_e = w_e j_e (J^T W J)^-1 j_e^T (the hat
matrix's diagonal): how much of an error on that edge shows in its own residual. An edge
with redundancy 0 (a node's only two ranges, say) hides any error on it from every test.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np
from scipy.linalg.lapack import dpotrf
from scipy.special import chdtri

from uwb2mav.solver.problem import LARGE_PARAMS, Layout, spd_factor

P_FALSE_ALARM = 1e-3
"""Probability that a frame of fault-free Gaussian ranges fails the test."""

ROBUST_KEPT = 0.5
"""With a robust loss, edges whose IRLS weight is below this count as excluded by the loss."""

MAX_EXCLUDED = 2
"""Most edges the exclusion removes from one frame."""

CANDIDATES = 8
"""Suspects tried per exclusion round, by standardised residual."""

RANK_TOL = 1e-9
"""Smallest eigenvalue of the unit-diagonal J^T W J, relative to 1, that counts as rank."""


@lru_cache(maxsize=1024)
def chi2_limit(dof: int) -> float:
    """The test's threshold on sum (r / sigma)^2 for ``dof`` redundant edges."""
    return float(chdtri(dof, P_FALSE_ALARM))


def statistic(scaled: np.ndarray, sigma: float, weights: np.ndarray | None) -> tuple[float, int]:
    """(sum of squared normalised residuals, edges counted) for residuals already multiplied
    by sigma / sigma_e; ``weights`` the robust loss's IRLS weights (None: linear loss)."""
    z = scaled / sigma
    if weights is None:
        return float(z @ z), len(z)
    kept = weights >= ROBUST_KEPT
    zk = z[kept]
    return float(zk @ zk), int(kept.sum())


def passes(scaled: np.ndarray, sigma: float, weights: np.ndarray | None, n_params: int) -> bool | None:
    """True when the frame passes the test, False when it fails, None when it has no
    redundancy (nothing to test)."""
    total, used = statistic(scaled, sigma, weights)
    dof = used - n_params
    if dof <= 0:
        return None
    return total <= chi2_limit(dof)


FLOAT_MARGIN = 1e-9
"""``passes_floats`` sums in floats where the sum is farther than this (relative) from the limit;
nearer, as ``passes`` does (numpy's dot sums in another order)."""


def passes_floats(scaled: Sequence[float], sigma: float, dof: int) -> bool | None:
    """``passes`` of the linear loss from a list of residuals times sigma / sigma_e, with
    ``dof`` edges minus parameters: the same verdict."""
    if dof <= 0:
        return None
    limit = chi2_limit(dof)
    total = 0.0
    for r in scaled:
        z = r / sigma
        total += z * z
    if abs(total - limit) <= FLOAT_MARGIN * limit:
        total = statistic(np.array(scaled), sigma, None)[0]
    return total <= limit


def redundancy_numbers(layout: Layout, u: np.ndarray, param_inv: np.ndarray,
                       weights: np.ndarray | None) -> np.ndarray:
    """(E,) 1 - h_e from the edges' (weight-scaled) unit vectors and (J^T W J)^-1."""
    k = layout.n_params
    padded = np.zeros((k + 1, k + 1))
    padded[:k, :k] = np.triu(param_inv) + np.triu(param_inv, 1).T
    ci, cj = layout.ci, layout.cj
    block = (padded[ci[:, :, None], ci[:, None, :]] + padded[cj[:, :, None], cj[:, None, :]]
             - padded[ci[:, :, None], cj[:, None, :]] - padded[cj[:, :, None], ci[:, None, :]])
    h = np.einsum("ei,eij,ej->e", u, block, u)
    if weights is not None:
        h = h * weights
    return np.clip(1.0 - h, 0.0, 1.0)


def standardised(scaled: np.ndarray, sigma: float, redundancy: np.ndarray) -> np.ndarray:
    """|r_e| / (sigma_e sqrt(redundancy_e)); zero where the redundancy is (nearly) zero."""
    hidden = redundancy < 1e-6
    return np.where(hidden, 0.0, np.abs(scaled) / (sigma * np.sqrt(np.where(hidden, 1.0, redundancy))))


def unobservable(layout: Layout, normal: np.ndarray) -> np.ndarray | None:
    """(N,) nodes that move along the null space of J^T W J (gauge fixed); None at full rank."""
    k = layout.n_params
    if k == 0:
        return None
    diag = normal.diagonal().copy()
    if k >= LARGE_PARAMS:  # the factor is kept for the covariance and the next frame's steps
        factor = spd_factor(normal, layout)
        if factor.ok and factor.min_pivot() > RANK_TOL:
            return None
        d = factor.d
        unit = normal * d[:, None] * d[None, :]
    elif (diag > 0).all():
        d = 1.0 / np.sqrt(diag)
        unit = normal * d[:, None] * d[None, :]
        chol, status = dpotrf(unit)
        if status == 0 and chol.diagonal().min() ** 2 > RANK_TOL:
            return None
    else:
        d = 1.0 / np.sqrt(np.where(diag > 0, diag, 1.0))
        unit = normal * d[:, None] * d[None, :]
    sym = np.triu(unit) + np.triu(unit, 1).T
    vals, vecs = np.linalg.eigh(sym)
    null = vecs[:, vals < max(RANK_TOL, 1e-12 * vals.max(initial=0.0))]
    weak = np.zeros(k, dtype=bool)
    if null.shape[1]:
        weak = (null**2).sum(axis=1) > 1e-6
    weak |= diag <= 0
    if not weak.any():
        return None
    nodes = np.zeros(layout.n_nodes, dtype=bool)
    coord = np.flatnonzero(layout.free)[weak]
    nodes[coord // 2] = True
    return nodes
