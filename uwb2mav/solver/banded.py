"""Banded Cholesky factor and selected inverse of a large sparse J^T W J.

A range-limited mesh couples each node only to its neighbours, so its normal matrix is
sparse. Ordered by reverse Cuthill-McKee on the node graph (each node's x and y kept
together), its nonzeros lie in a band a fraction of the matrix wide; LAPACK's banded
Cholesky (``dpbtrf``) factors it in O(K b^2) where the dense one takes O(K^3 / 3).

The covariance needs only the 2x2 block of each node (and, for the redundancy numbers, the
blocks of each edge), not the whole inverse. Those entries lie in the factor's envelope
(row i's first nonzero column onwards), and the envelope of the inverse is computed on its
own from the factor (Takahashi, Fagan and Chen 1973; Erisman and Tinney 1975), here by
column blocks of ``SELINV_BLOCK`` so that each step is a few dense BLAS products:

    Z_KK = (L_KK L_KK^T)^-1 - Y^T Z_WK,  Z_WK = -Z_WW Y,  Y = L_WK L_KK^-1,

for the blocks K from last to first, W the rows below K that reach into it (the envelope).
Entries of the window outside the envelope are computed too but only ever multiplied by
the factor's exact zeros.

``structure(layout)`` says whether the band pays (``BAND_FRACTION``); ``BandFactor`` has
the interface of ``problem.SpdFactor`` (scaled to unit diagonal, ``ok``, ``min_pivot``,
``solve``, ``inverse``) plus ``node_blocks``, the covariance blocks from the selected inverse.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from functools import lru_cache
from typing import Protocol

import numpy as np
from scipy.linalg.lapack import dpbtrf, dpbtrs, dpotri, dtrtri
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import reverse_cuthill_mckee


class Layout(Protocol):
    """What this module reads of ``problem.Layout`` (not imported: problem imports this)."""

    n_nodes: int
    n_params: int
    edges: tuple[tuple[int, int], ...]
    ei: np.ndarray
    ej: np.ndarray
    colmap: np.ndarray
    located: np.ndarray
    ci: np.ndarray
    cj: np.ndarray
    block_index: np.ndarray

BAND_FRACTION = 0.5
"""The banded path is taken when the ordered band (below the diagonal) is at most this
fraction of the parameters. Banded factor plus selected inverse against dense factor plus
inverse, one thread: 0.2 against 0.26 ms at 117 parameters and a band of 0.48 of them, 0.4
against 1.0 ms at 197 and 0.33, 4.6 against 11.7 ms at 509 and 0.33; even near 0.7 at 125
parameters. A full mesh has no band and stays dense."""

SELINV_BLOCK = 32
"""Columns per step of the selected inverse (fewer: more Python steps; more: more of each
window computed in vain)."""


@dataclass(frozen=True, eq=False)
class Structure:
    """Where a layout's normal matrix lives in band storage, in reverse Cuthill-McKee order."""

    n_params: int
    band: int
    """Subdiagonals of the ordered matrix."""
    perm: np.ndarray
    """(K,) original parameter index at each ordered position."""
    rows: np.ndarray
    cols: np.ndarray
    """Lower-triangle pattern of the ordered J^T W J (ordered row >= column), as (row, column)
    of the original matrix's upper triangle (row <= column), where it is valid."""
    band_flat: np.ndarray
    """Flat position of each pattern entry in the (band + 1, K) lower band storage (F order)."""
    env_band: np.ndarray
    env_dense: np.ndarray
    """The envelope's entries: flat positions in band storage and in the dense (K, K) F-order
    factor."""
    steps: tuple[tuple[int, int, int], ...]
    """(start, end, window end) of each column block of the selected inverse."""
    block_flat: np.ndarray
    """Flat positions in the dense ordered inverse of ``node_blocks``' entries (0 where none)."""
    block_scale: tuple[np.ndarray, np.ndarray]
    """Original parameter (row, column) of each of those entries, for the diagonal scaling."""
    block_inside: np.ndarray
    block_fill: np.ndarray | None


def _pattern(layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """Every structural nonzero (row, column) of J^T W J, original parameter indices, once:
    each located node's own 2x2 block and each edge's cross blocks (an edge's two nodes never
    share a parameter)."""
    k = layout.n_params
    cols = layout.colmap.reshape(-1, 2)
    own = cols[layout.located]
    pairs = [np.stack(np.broadcast_arrays(own[:, :, None], own[:, None, :]), axis=-1).reshape(-1, 2)]
    for a, b in ((layout.ci, layout.cj), (layout.cj, layout.ci)):
        pairs.append(np.stack(np.broadcast_arrays(a[:, :, None], b[:, None, :]), axis=-1).reshape(-1, 2))
    both = np.concatenate(pairs)
    both = both[(both < k).all(axis=1)]
    return both[:, 0], both[:, 1]


@lru_cache(maxsize=64)
def structure(layout: Layout) -> Structure | None:
    """The band structure of ``layout``'s normal matrix; None when the band is wider than
    BAND_FRACTION of the parameters (the dense path is faster)."""
    k = layout.n_params
    n = layout.n_nodes
    if not len(layout.edges):
        return None
    ends = (np.concatenate([layout.ei, layout.ej]), np.concatenate([layout.ej, layout.ei]))
    graph = csr_matrix((np.ones(2 * len(layout.edges)), ends), shape=(n, n))
    order = reverse_cuthill_mckee(graph, symmetric_mode=True)
    cols = layout.colmap.reshape(-1, 2)[order].reshape(-1)
    perm = cols[cols < k]
    iperm = np.empty(k, dtype=int)
    iperm[perm] = np.arange(k)
    r, c = _pattern(layout)
    pr, pc = iperm[r], iperm[c]
    lower = pr >= pc
    r, c, pr, pc = r[lower], c[lower], pr[lower], pc[lower]
    band = int((pr - pc).max())
    if band > BAND_FRACTION * k:
        return None
    first = np.arange(k)  # each ordered row's first nonzero column
    np.minimum.at(first, pr, pc)
    lengths = np.arange(k) - first + 1
    env_r = np.repeat(np.arange(k), lengths)
    env_c = first[env_r] + np.arange(len(env_r)) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    last_row = np.zeros(k, dtype=int)  # deepest row whose envelope reaches back to each column
    np.maximum.at(last_row, first, np.arange(k))
    last_row = np.maximum.accumulate(last_row)
    steps = []
    for start in range(0, k, SELINV_BLOCK):
        end = min(start + SELINV_BLOCK, k)
        steps.append((start, end, max(end, int(last_row[end - 1]) + 1)))
    # the covariance blocks' entries (``problem.node_blocks``): upper triangle, then k * k for
    # a fixed coordinate (0) and k * k + 1 for a node not located (NaN)
    index = layout.block_index
    inside = index < k * k
    safe = np.where(inside, index, 0)
    brows, bcols = safe // k, safe % k
    fill = None if inside.all() else np.where(index[~inside] == k * k, 0.0, np.nan)
    prow, pcol = iperm[np.where(inside, brows, 0)], iperm[np.where(inside, bcols, 0)]
    return Structure(
        n_params=k, band=band, perm=perm, rows=np.minimum(r, c), cols=np.maximum(r, c),
        band_flat=(pr - pc) + pc * (band + 1),
        env_band=(env_r - env_c) + env_c * (band + 1), env_dense=env_r + env_c * k,
        steps=tuple(steps), block_flat=np.where(inside, prow + pcol * k, 0),
        block_scale=(np.where(inside, brows, 0), np.where(inside, bcols, 0)), block_inside=inside,
        block_fill=fill)


class BandFactor:
    """Banded Cholesky factor of a symmetric J^T W J scaled to unit diagonal, in the order of
    ``structure``: D P N P^T D = L L^T with D = diag(N)^-1/2 (``problem.SpdFactor``'s meaning)."""

    __slots__ = ("s", "d", "chol", "ok")

    def __init__(self, normal: np.ndarray, s: Structure) -> None:
        self.s = s
        diag = np.diag(normal)
        self.ok = bool((diag > 0).all())
        d = 1.0 / np.sqrt(np.where(diag > 0, diag, 1.0))
        self.d = d
        self.chol = None
        if self.ok:
            values = normal[s.rows, s.cols] * d[s.rows] * d[s.cols]
            ab = np.zeros((s.band + 1, s.n_params), order="F")
            ab.ravel(order="F")[s.band_flat] = values
            chol, status = dpbtrf(ab, lower=1, overwrite_ab=1)
            self.ok = status == 0
            self.chol = chol

    def min_pivot(self) -> float:
        """Smallest pivot, diag(L)^2, of the unit-diagonal ordered matrix; 0 when it failed."""
        return float(self.chol[0].min() ** 2) if self.ok else 0.0

    def solve(self, b: np.ndarray) -> np.ndarray:
        """N^-1 b."""
        s = self.s
        x = np.empty_like(b)
        x[s.perm] = dpbtrs(self.chol, (self.d * b)[s.perm], lower=1)[0]
        return self.d * x  # type: ignore[no-any-return]

    def _dense_factor(self, work: np.ndarray | None = None) -> np.ndarray:
        """The factor as a dense lower-triangular (K, K) F-order matrix, in ``work`` (zero
        outside the envelope) when given."""
        s = self.s
        k = s.n_params
        dense = np.zeros((k, k), order="F") if work is None else work
        dense.ravel(order="F")[s.env_dense] = self.chol.ravel(order="F")[s.env_band]
        return dense

    def selected_inverse(self) -> np.ndarray:
        """(K, K) F-order inverse of the ordered unit-diagonal matrix, exact on the factor's
        envelope (and its transpose); other entries hold no meaning."""
        s = self.s
        factor, z = _buffers(s)
        self._dense_factor(factor)
        z.fill(0.0)
        for start, end, stop in reversed(s.steps):
            inv, _ = dtrtri(factor[start:end, start:end], lower=1)
            block = inv.T @ inv
            if stop > end:
                y = factor[end:stop, start:end] @ inv
                zwk = z[end:stop, end:stop] @ y
                zwk *= -1.0
                z[end:stop, start:end] = zwk
                z[start:end, end:stop] = zwk.T
                block -= y.T @ zwk
            z[start:end, start:end] = block
        return z

    def node_blocks(self) -> np.ndarray | None:
        """(N, 2, 2) blocks of N^-1 per node (``problem.node_blocks``' layout: zero for fixed
        coordinates, NaN for nodes not located); None when the factorisation failed."""
        if not self.ok:
            return None
        s = self.s
        z = self.selected_inverse().ravel(order="F")  # a view of the thread's buffer
        rows, cols = s.block_scale
        out = z[s.block_flat] * self.d[rows] * self.d[cols]
        if s.block_fill is not None:
            out[~s.block_inside] = s.block_fill
        return out  # type: ignore[no-any-return]

    def inverse(self) -> np.ndarray | None:
        """N^-1 (all of it, original order), valid in its upper triangle; None when the
        factorisation failed."""
        if not self.ok:
            return None
        inv, status = dpotri(self._dense_factor(), lower=1)
        if status != 0:
            return None
        inv = np.tril(inv) + np.tril(inv, -1).T
        s = self.s
        iperm = np.empty(s.n_params, dtype=int)
        iperm[s.perm] = np.arange(s.n_params)
        out = inv[np.ix_(iperm, iperm)]
        out *= self.d[:, None]
        out *= self.d
        return out  # type: ignore[no-any-return]


_local = threading.local()


def _buffers(s: Structure) -> tuple[np.ndarray, np.ndarray]:
    """This thread's two (K, K) F-order work matrices for ``s`` (the dense factor, zero
    outside the envelope, and the selected inverse), made once: a fresh 2 MB array costs its
    page faults on every frame."""
    kept = getattr(_local, "kept", None)
    if kept is None or kept[0] is not s:
        k = s.n_params
        kept = (s, np.zeros((k, k), order="F"), np.zeros((k, k), order="F"))
        _local.kept = kept
    return kept[1], kept[2]
