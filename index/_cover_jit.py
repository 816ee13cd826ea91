"""The cover search compiled with numba (extra ``fast``): imported only by
``index.spring_kernel``'s loader (``cover``, used by ``neighbours.cover_kernel``),
never when numba is absent.

``expand`` is ``CoverSearcher._expand_numpy`` in one call: for each query row,
every member of its groups (read from a copy of the poses in group order: the
random-row gathers were most of its time once the kd-tree had evicted them), the squared distance summed over the D
columns left to right in float64 (the numpy path sums the columns in the same
order, and numba compiles without fast-math, so no reordering and no fused
multiply-add: the distances are equal bit for bit), the k best kept by
(squared distance, pose index): the same neighbours, ties broken the same way.
A representative number >= R (cKDTree's padding) is skipped.

``search`` is the whole default query in one call: the kd-tree search over the
group centres and then ``expand``'s re-rank, row by row. The tree search walks
the very tree scipy's cKDTree built (its nodes flattened by
``neighbours.flat_tree``) with the same algorithm as cKDTree's ``query`` with
``eps`` and ``distance_upper_bound`` (scipy/spatial/ckdtree/src/query.cxx,
p = 2, not periodic): nodes visited nearest first from a binary heap, the far
child's distance updated from the parent's per-side distances, the k best in a
second heap, the same comparisons in the same order and the squared distances
summed as scipy sums them (four running sums over the columns, then the rest;
checked bit for bit against cKDTree's returned distances). So it returns the
same centres as ``cKDTree.query`` (ties and all: the same heap), without the
Python call, the k list, the result arrays or the group numbers' round trip
(tests/index/test_neighbours.py compares the two on real and tied data).

``balls`` and ``claim`` are ``neighbours.cover_poses``'s greedy cover compiled: ``balls`` asks
that same tree walk (``_tree_row``, eps 0, over the tree of all the poses) for each pose's ``cap``
nearest within the radius, as cKDTree's ``query`` answers it (the same poses, ties and all), and
``claim`` walks a batch of them in the cover's order as the Python loop does. ``balls`` holds no
interpreter lock, so a batch's queries run in several threads; ``greedy`` is the whole cover in
one call for one thread (no batches: no ball asked in vain, no return to Python).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["balls", "claim", "expand", "greedy", "search", "warm"]


@njit(cache=True, nogil=True, inline="always")
def _heap_push(pri, ref, n, p, r):  # pragma: no cover - compiled
    # cKDTree's heap (query.cxx): a binary min-heap on pri, sifted up while strictly smaller
    i = n
    pri[i] = p
    ref[i] = r
    while i > 0 and pri[i] < pri[(i - 1) // 2]:
        h = (i - 1) // 2
        pri[i], pri[h] = pri[h], pri[i]
        ref[i], ref[h] = ref[h], ref[i]
        i = h
    return n + 1


@njit(cache=True, nogil=True, inline="always")
def _heap_remove(pri, ref, n):  # pragma: no cover - compiled
    # removes the top: the last item moved to the top and sifted down as cKDTree's heap does it
    n -= 1
    pri[0] = pri[n]
    ref[0] = ref[n]
    i = 0
    j = 1
    k = 2
    while (j < n and pri[i] > pri[j]) or (k < n and pri[i] > pri[k]):
        if k < n and pri[j] > pri[k]:
            m = k
        else:
            m = j
        pri[i], pri[m] = pri[m], pri[i]
        ref[i], ref[m] = ref[m], ref[i]
        i = m
        j = 2 * i + 1
        k = 2 * i + 2
    return n


@njit(cache=True, nogil=True)
def _tree_row(
    x, tcols, tidx, sdim, split, less, greater, lo, hi, blo, bhi, mins, maxes, kmax, epsfac, ub2, w, out, prune=False
):  # pragma: no cover - compiled
    # cKDTree.query of one point x (D,) for its kmax nearest with eps (epsfac = 1 / (1 + eps)^2)
    # and squared upper bound ub2, over the flattened tree (neighbours.flat_tree). Writes the point
    # numbers found into out (kmax,) (len(tidx): none) and returns how many, or -1 when the work
    # arrays w were too small (the caller grows them and asks again). prune: a leaf whose points all
    # have a partial sum already >= the bound is left after those columns (_leaf_dists_below).
    #
    # cKDTree keeps per queued node its D per-side squared distances and copies them into every
    # far child; here a queued node is only (min distance, node): the one side a split changes is
    # the distance to the parent's cell along the split dimension, [blo, bhi] of the inner node,
    # recomputed with cKDTree's formula from the same numbers (so the same double, bit for bit).
    qp, qr, nbp, nbi, acc = w
    n_dim = len(x)
    cap = len(qp)
    m0 = 0.0
    for c in range(n_dim):
        m0 += _side(x[c], mins[c], maxes[c]) - 0.0
    cur = 0
    mcur = m0
    nq = 0  # node heap size
    nn = 0  # neighbour heap size (priority: minus the squared distance)
    ub = ub2
    while True:
        nd = cur
        if sdim[nd] == -1:
            a = lo[nd]
            npt = hi[nd] - a
            if prune:
                if not _leaf_dists_below(tcols, a * n_dim, npt, x, acc, ub):
                    npt = 0  # no point of the leaf can enter
            else:
                _leaf_dists(tcols, a * n_dim, npt, x, acc)
            for p in range(npt):
                d = acc[4, p]
                if d < ub:
                    if nn == kmax:
                        nn = _heap_remove(nbp, nbi, nn)
                    nn = _heap_push(nbp, nbi, nn, -d, tidx[a + p])
                    if nn == kmax:
                        ub = -nbp[0]
            if nq == 0:
                break
            cur = qr[0]
            mcur = qp[0]
            nq = _heap_remove(qp, qr, nq)
        else:
            if mcur > ub * epsfac:
                break  # the nearest node left is too far
            dim = sdim[nd]
            xd = x[dim]
            if xd < split[nd]:
                cur = less[nd]
                far = greater[nd]
                s = split[nd] - xd
            else:
                cur = greater[nd]
                far = less[nd]
                s = xd - split[nd]
            s = s * s
            mfar = mcur + (s - _side(xd, blo[nd], bhi[nd]))
            if mcur > mfar:
                cur, far = far, cur
                mcur, mfar = mfar, mcur
            if mfar <= ub * epsfac:
                if nq == cap:
                    return -1
                nq = _heap_push(qp, qr, nq, mfar, far)
    for a in range(kmax):
        out[a] = nbi[a] if a < nn else len(tidx)
    return nn


@njit(cache=True, nogil=True, inline="always")
def _side(x, lo, hi):  # pragma: no cover - compiled
    # cKDTree's squared distance from x to the interval [lo, hi] along one dimension
    s = 0.0
    t = x - hi
    if t > s:
        s = t
    else:
        t = lo - x
        if t > s:
            s = t
    return s * s


@njit(cache=True, nogil=True, inline="always")
def _acc_four(tcols, base, npt, x, c, acc):  # pragma: no cover - compiled
    # columns c..c+3 of a leaf's npt points (columns tcols[base + c * npt + p]) added into the four
    # running sums acc[0:4, :npt], as cKDTree sums them; vectorised over the points
    o = base + c * npt
    x0 = x[c]
    x1 = x[c + 1]
    x2 = x[c + 2]
    x3 = x[c + 3]
    for p in range(npt):
        t0 = np.float64(tcols[o + p]) - x0
        t1 = np.float64(tcols[o + npt + p]) - x1
        t2 = np.float64(tcols[o + 2 * npt + p]) - x2
        t3 = np.float64(tcols[o + 3 * npt + p]) - x3
        acc[0, p] += t0 * t0
        acc[1, p] += t1 * t1
        acc[2, p] += t2 * t2
        acc[3, p] += t3 * t3


@njit(cache=True, nogil=True, inline="always")
def _acc_rest(tcols, base, npt, x, c, acc):  # pragma: no cover - compiled
    # the four running sums added up in order into acc[4, :npt], then columns c.. one by one
    n_dim = len(x)
    for p in range(npt):
        acc[4, p] = acc[0, p] + acc[1, p] + acc[2, p] + acc[3, p]
    while c < n_dim:
        o = base + c * npt
        xc = x[c]
        for p in range(npt):
            t = np.float64(tcols[o + p]) - xc
            acc[4, p] += t * t
        c += 1


@njit(cache=True, nogil=True, inline="always")
def _acc_clear(npt, acc):  # pragma: no cover - compiled
    for p in range(npt):
        acc[0, p] = 0.0
        acc[1, p] = 0.0
        acc[2, p] = 0.0
        acc[3, p] = 0.0


@njit(cache=True, nogil=True, inline="always")
def _leaf_dists(tcols, base, npt, x, acc):  # pragma: no cover - compiled
    # squared distances of a leaf's npt points (columns tcols[base + c * npt + p]) to x into
    # acc[4, :npt], each summed as cKDTree sums it: four running sums over the columns in steps of
    # four (acc[0:4]), added up in order, then the remaining columns
    _acc_clear(npt, acc)
    c = 0
    while c + 4 <= len(x):
        _acc_four(tcols, base, npt, x, c, acc)
        c += 4
    _acc_rest(tcols, base, npt, x, c, acc)


@njit(cache=True, nogil=True, inline="always")
def _leaf_dists_below(tcols, base, npt, x, acc, ub):  # pragma: no cover - compiled
    # _leaf_dists (the same sums in the same order), but after each step of four columns it stops,
    # returning False, when every point's partial sum is already >= ub: sums of squares in floating
    # point only grow as terms are added (rounding is monotonic), so none of them can end < ub and
    # enter the neighbour heap; True: acc[4, :npt] holds the leaf's distances, as _leaf_dists leaves it
    _acc_clear(npt, acc)
    c = 0
    while c + 4 <= len(x):
        _acc_four(tcols, base, npt, x, c, acc)
        c += 4
        live = False
        for p in range(npt):
            if acc[0, p] + acc[1, p] + acc[2, p] + acc[3, p] < ub:  # summed as the total is
                live = True
                break
        if not live:
            return False
    _acc_rest(tcols, base, npt, x, c, acc)
    return True


@njit(cache=True, nogil=True)
def _work(cap, kmax, leafmax):  # pragma: no cover - compiled
    return (
        np.empty(cap),
        np.empty(cap, dtype=np.int64),
        np.empty(kmax),
        np.empty(kmax, dtype=np.int64),
        np.empty((5, leafmax)),
    )


@njit(cache=True, nogil=True, inline="always")
def _rerank_row(grouped, qj, groups, start, order, bound2, bd, bi):  # pragma: no cover - compiled
    # the k = len(bd) best members of the groups (m,) (>= R or < 0: none) of query qj, by (d2, pose)
    n_dim = len(qj)
    k = len(bd)
    n_reps = len(start) - 1
    for a in range(k):
        bd[a] = np.inf
        bi[a] = -1
    worst = np.inf  # bd[k - 1]
    for a in range(len(groups)):
        r = groups[a]
        if r < 0 or r >= n_reps:
            continue
        for p in range(start[r], start[r + 1]):
            i = order[p]
            s = 0.0
            for c in range(n_dim):
                t = np.float64(grouped[p, c]) - qj[c]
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


@njit(cache=True, nogil=True)
def expand(grouped, q, ri, start, order, bound2, d2_out, idx_out):  # pragma: no cover - compiled
    # grouped (N, D) float32/64: the poses in group order (row p is pose order[p]), so a group's
    # members are adjacent rows (a few cache lines, not one random row each); q (n, D) float64,
    # ri (n, m) int64 group numbers (>= R: none), start (R + 1,) and order (N,) int64 (members of
    # group r: rows start[r]:start[r + 1], poses order[start[r]:start[r + 1]]), bound2 the
    # largest squared distance kept (inf: all). Writes d2_out (n, k) float64 (inf: none) and
    # idx_out (n, k) int64 (-1: none), the k best of each row by (d2, pose) ascending.
    for j in range(len(q)):
        _rerank_row(grouped, q[j], ri[j], start, order, bound2, d2_out[j], idx_out[j])


@njit(cache=True, nogil=True)
def search(
    tcols,
    tidx,
    sdim,
    split,
    less,
    greater,
    lo,
    hi,
    blo,
    bhi,
    mins,
    maxes,
    leafmax,
    kmax,
    epsfac,
    ub2,
    grouped,
    q,
    start,
    order,
    bound2,
    d2_out,
    idx_out,
):  # pragma: no cover - compiled
    # the kmax centres cKDTree.query(q, k=kmax, eps, distance_upper_bound) finds for each row of q
    # (_tree_row), then expand's re-rank of their groups' members
    # (the centres' numbers are the group numbers): the default cover query in one call
    cap = 256
    w = _work(cap, kmax, leafmax)
    groups = np.empty(kmax, dtype=np.int64)
    for j in range(len(q)):
        while (
            _tree_row(
                q[j],
                tcols,
                tidx,
                sdim,
                split,
                less,
                greater,
                lo,
                hi,
                blo,
                bhi,
                mins,
                maxes,
                kmax,
                epsfac,
                ub2,
                w,
                groups,
            )
            < 0
        ):
            cap *= 4
            w = _work(cap, kmax, leafmax)
        _rerank_row(grouped, q[j], groups, start, order, bound2, d2_out[j], idx_out[j])


@njit(cache=True, nogil=True)
def _ball(
    q, tcols, tidx, sdim, split, less, greater, lo, hi, blo, bhi, mins, maxes, leafmax, ub2, w, nb
):  # pragma: no cover - compiled
    # the poses cKDTree.query(q, k=len(nb), distance_upper_bound=sqrt(ub2)) finds over the tree of
    # the poses (flat_tree), into nb (in the neighbour heap's order: the cover needs the set only);
    # returns (how many, the work arrays w: grown and kept when the node heap was too small)
    nn = _tree_row(q, tcols, tidx, sdim, split, less, greater, lo, hi, blo, bhi, mins, maxes, len(nb), 1.0, ub2, w,
                   nb, True)  # fmt: skip
    while nn < 0:  # the node heap was too small: grow it and ask again
        w = _work(4 * len(w[0]), len(nb), leafmax)
        nn = _tree_row(q, tcols, tidx, sdim, split, less, greater, lo, hi, blo, bhi, mins, maxes, len(nb), 1.0, ub2,
                       w, nb, True)  # fmt: skip
    return nn, w


@njit(cache=True, nogil=True, inline="always")
def _claim_one(i, nb, nn, rep_of, reps, n_reps):  # pragma: no cover - compiled
    # the uncovered pose i becomes group n_reps with its uncovered neighbours nb[:nn]; the new count
    for a in range(nn):
        if rep_of[nb[a]] < 0:
            rep_of[nb[a]] = n_reps
    rep_of[i] = n_reps  # itself, also when rounding put it just outside its own ball
    reps[n_reps] = i
    return n_reps + 1


@njit(cache=True, nogil=True)
def balls(
    x, rows, tcols, tidx, sdim, split, less, greater, lo, hi, blo, bhi, mins, maxes, leafmax, ub2, nb_out, n_out
):  # pragma: no cover - compiled
    # for each pose rows[j] of x (N, D): its ball (_ball, k = cap) into nb_out[j, :n_out[j]] (nb_out (n, cap) int64)
    w = _work(256, nb_out.shape[1], leafmax)
    q = np.empty(x.shape[1])
    for j in range(len(rows)):
        for c in range(len(q)):
            q[c] = x[rows[j], c]  # float64, as cKDTree converts its queries
        n_out[j], w = _ball(q, tcols, tidx, sdim, split, less, greater, lo, hi, blo, bhi, mins, maxes, leafmax, ub2, w,
                            nb_out[j])  # fmt: skip


@njit(cache=True, nogil=True)
def claim(rows, nb, cnt, rep_of, reps, n_reps):  # pragma: no cover - compiled
    # the greedy cover's walk over a batch: pose rows[j], when still uncovered, becomes group
    # n_reps with its uncovered neighbours nb[j, :cnt[j]] (balls); returns the new group count
    for j in range(len(rows)):
        if rep_of[rows[j]] < 0:
            n_reps = _claim_one(rows[j], nb[j], cnt[j], rep_of, reps, n_reps)
    return n_reps


@njit(cache=True, nogil=True)
def greedy(
    x, order, tcols, tidx, sdim, split, less, greater, lo, hi, blo, bhi, mins, maxes, leafmax, ub2, cap, rep_of, reps
):  # pragma: no cover - compiled
    # the whole greedy cover in one call, one pose at a time in the cover's order: an uncovered pose
    # order[t] becomes group n_reps with its uncovered neighbours among its ball (balls' query);
    # rep_of (N,) -1 on entry, reps (N,) filled up to the returned group count. The same groups as
    # balls + claim batch by batch (a ball asked in a batch for a pose covered meanwhile is unused)
    w = _work(256, cap, leafmax)
    nb = np.empty(cap, dtype=np.int64)
    q = np.empty(x.shape[1])
    n_reps = 0
    for t in range(len(order)):
        i = order[t]
        if rep_of[i] >= 0:
            continue
        for c in range(len(q)):
            q[c] = x[i, c]
        nn, w = _ball(q, tcols, tidx, sdim, split, less, greater, lo, hi, blo, bhi, mins, maxes, leafmax, ub2, w, nb)
        n_reps = _claim_one(i, nb, nn, rep_of, reps, n_reps)
    return n_reps


def warm() -> None:
    """Compile (the first time ever) or load numba's cached machine code for every signature the
    cover search uses: one call each on tiny arrays, for the dtypes a searcher passes (the tree's
    points float32 or float64 as the poses are, float64 for group means; the grouped poses as the
    poses are)."""
    i = np.zeros(1, dtype=np.int64)
    f = np.zeros(1)
    for tree_dt, pose_dt in ((np.float32, np.float32), (np.float64, np.float64), (np.float64, np.float32)):
        t = (np.zeros(1, tree_dt), i, i - 1, f, i, i, i, i + 1, f, f, f, f, 1)  # a one-leaf tree over one point
        g = np.zeros((1, 1), pose_dt)
        expand(g, np.zeros((1, 1)), i[None], np.array([0, 1]), i, np.inf, np.zeros((1, 1)), i[None].copy())
        search(*t, 1, 1.0, np.inf, g, np.zeros((1, 1)), np.array([0, 1]), i, np.inf, np.zeros((1, 1)), i[None].copy())
