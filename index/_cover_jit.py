"""The cover search's re-rank compiled with numba (extra ``fast``): imported only
by ``index.spring_kernel``'s loader (``cover``, used by ``neighbours.cover_kernel``),
never when numba is absent.

``expand`` is ``CoverSearcher._expand_numpy`` in one call: for each query row,
every member of its groups (read from a copy of the poses in group order: the
random-row gathers were most of its time once the kd-tree had evicted them), the squared distance summed over the D
columns left to right in float64 (the numpy path sums the columns in the same
order, and numba compiles without fast-math, so no reordering and no fused
multiply-add: the distances are equal bit for bit), the k best kept by
(squared distance, pose index): the same neighbours, ties broken the same way.
A representative number >= R (cKDTree's padding) is skipped.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["expand"]


@njit(cache=True, nogil=True)
def expand(grouped, q, ri, start, order, bound2, d2_out, idx_out):  # pragma: no cover - compiled
    # grouped (N, D) float32/64: the poses in group order (row p is pose order[p]), so a group's
    # members are adjacent rows (a few cache lines, not one random row each); q (n, D) float64,
    # ri (n, m) int64 group numbers (>= R: none), start (R + 1,) and order (N,) int64 (members of
    # group r: rows start[r]:start[r + 1], poses order[start[r]:start[r + 1]]), bound2 the
    # largest squared distance kept (inf: all). Writes d2_out (n, k) float64 (inf: none) and
    # idx_out (n, k) int64 (-1: none), the k best of each row by (d2, pose) ascending.
    n, m = ri.shape
    n_dim = q.shape[1]
    k = d2_out.shape[1]
    n_reps = len(start) - 1
    for j in range(n):
        bd = d2_out[j]
        bi = idx_out[j]
        for a in range(k):
            bd[a] = np.inf
            bi[a] = -1
        worst = np.inf  # bd[k - 1]
        for a in range(m):
            r = ri[j, a]
            if r < 0 or r >= n_reps:
                continue
            for p in range(start[r], start[r + 1]):
                i = order[p]
                s = 0.0
                for c in range(n_dim):
                    t = np.float64(grouped[p, c]) - q[j, c]
                    s += t * t
                    if s > worst:  # partial sums only grow: it cannot enter the k best
                        break
                if s > worst or s > bound2:
                    continue
                if s == worst and i > bi[k - 1]:
                    continue
                # insert (s, i) into the sorted k best
                b = k - 1
                while b > 0 and (bd[b - 1] > s or (bd[b - 1] == s and bi[b - 1] > i)):
                    bd[b] = bd[b - 1]
                    bi[b] = bi[b - 1]
                    b -= 1
                bd[b] = s
                bi[b] = i
                worst = bd[k - 1]
