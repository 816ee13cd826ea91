"""The SPRING tick compiled with numba (extra ``fast``): imported only by
``index.spring_kernel``, never when numba is absent.

``step`` is ``SpringBank._costs`` then ``SpringBank._advance_numpy`` (numpy, the
reference) in one call: the local costs in the same fixed order (per cell, the
squared differences summed over the D columns left to right), then one pass
over the flat cells with the same floating-point operations in the same order:
the cumulative sum, the running minimum of ``a_j - S_{j-1}`` and
``d = (S + run) - pen`` are sequential in numpy as well (``np.cumsum`` and
``np.minimum.accumulate`` are plain left-to-right loops), and numba compiles
without fast-math (no fused multiply-add either), so every d, s and L is bit
for bit the numpy one (tested). ``run`` is the catch-up replay: ``step`` over
many frames in one call, so a small bank stepped 90 times pays one Python call
instead of ~25 numpy calls per tick. ``advance`` / ``run_costs`` take the local
costs computed by the caller (``exact_cost`` banks).

Arguments are the bank's full arrays (not slices: a slice is a Python call)
with the cells in use ``n`` and the patterns ``p``. Reports come back as
parallel arrays (slot, distance, start, end, path length, tick), in tick
order and slot order within a tick, as ``_advance_numpy`` returns them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "advance",
    "best_ends",
    "best_positions",
    "costs",
    "count_motions",
    "keep_cells",
    "knn_hits",
    "path_scores",
    "run",
    "run_costs",
    "run_joins",
    "set_cells",
    "step",
]


@njit(cache=True, nogil=True)
def _tick(c, t, c0, n, p0, p, first, dead, pen, d, s, ln, start, m, eps, dmin, ts, te, lmin, out, k):
    # a_i = min(d(t-1, i) + pen, d(t-1, i-1)) (vertical wins ties), a = 0 at a pattern's first cell
    # (star, start t); then the min-plus scan over the flat cells as SpringBank._advance_numpy does it.
    # Only cells c0..n-1 and patterns p0..p-1 (a block of patterns being caught up), c[i - c0] the
    # cost input of cell i: the scan starts at c0 as a bank holding only that block would.
    inf = np.inf
    prev_d = 0.0  # d(t-1, i-1), s, L: the old values of the cell before, overwritten by now
    prev_s = 0
    prev_l = 0
    s_prev = 0.0  # S_i, the cumulative sum of c + pen over the flat cells (dead ones too, as numpy)
    run = np.inf
    # the start tick and L - j of the cell j where the running minimum was last lowered or a pattern
    # starts: j only ever moves to the current cell, so two scalars stand for numpy's a_s[j], a_l[j]
    s_j = 0
    l_j = 0
    for i in range(c0, n):
        di, si, li = d[i], s[i], ln[i]
        if dead[i]:
            # A dead cell adds its cost (0) and stale penalty to S, as in numpy, and is inf; its own s, L and
            # any lowering of the running minimum it causes cannot reach a live cell: the next live cell is a
            # pattern's first, where a = 0 and -S_{i-1} is the minimum (S never decreases).
            ci = 0.0 + pen[i]
            s_prev = ci if i == c0 else s_prev + ci
            d[i] = inf
            prev_d, prev_s, prev_l = di, si, li
            continue
        ci = c[i - c0] + pen[i]
        s_im1 = s_prev  # S_{i-1}
        s_cum = ci if i == c0 else s_im1 + ci
        s_prev = s_cum
        a = di + pen[i]
        sa, la = si, li
        if i > c0 and a > prev_d:
            a, sa, la = prev_d, prev_s, prev_l
        start_cell = first[i]
        if start_cell:
            a, sa, la = 0.0, t, 0
        prev_d, prev_s, prev_l = di, si, li
        if i == c0:
            run = a
            s_j, l_j = sa, la - i
        else:
            v = a - s_im1
            if v < run or start_cell:
                if v < run:
                    run = v
                s_j, l_j = sa, la - i
        d[i] = (s_cum + run) - pen[i]
        s[i] = s_j
        ln[i] = l_j + i + 1

    for r in range(p0, p):
        a0, mr = start[r], m[r]
        if np.isfinite(dmin[r]) and dmin[r] <= eps[r]:  # the report rule: nothing live can beat it
            beat = False
            for i in range(a0, a0 + mr):
                if d[i] < dmin[r] and s[i] <= te[r]:
                    beat = True
                    break
            if not beat:
                out[0, k], out[1, k], out[2, k], out[3, k], out[4, k], out[5, k] = r, dmin[r], ts[r], te[r], lmin[r], t
                k += 1
                for i in range(a0, a0 + mr):
                    if s[i] <= te[r]:
                        d[i] = inf
                dmin[r] = inf
        last = a0 + mr - 1  # the candidate rule
        de = d[last]
        if de <= eps[r] and de < dmin[r]:
            dmin[r] = de
            ts[r] = s[last]
            te[r] = t
            lmin[r] = ln[last]
    return k


_BLOCK = 256  # cells whose sums are kept in a small buffer (2 KB, in L1) while the D columns stream by


@njit(cache=True, nogil=True)
def costs(yt, x, c0, n, out):
    """Local costs of cells c0..n-1 into ``out[: n - c0]``: ``sqrt(sum_k (y_ik - x_k)^2)``,
    the squares summed over k = 0..D-1 in that order, in float64 (``yt`` (D, >= n) the cells,
    float32 or float64; ``x`` (D,) float64). ``SpringBank._costs`` does the same operations.
    Blocks of cells, two columns at a time: each inner loop runs over contiguous 1-d row slices
    (what lets LLVM vectorize it: the 2-d indexing of a row did not, 3x slower), ``acc`` stays in
    L1, and per cell the order is still ((acc + e_k^2) + e_k+1^2): the same bits."""
    acc = np.empty(_BLOCK)
    d_ = yt.shape[0]
    for b0 in range(c0, n, _BLOCK):
        w = min(_BLOCK, n - b0)
        a = acc[:w]
        r0 = yt[0, b0 : b0 + w]
        x0 = x[0]
        for i in range(w):
            e0 = np.float64(r0[i]) - x0
            a[i] = e0 * e0
        k = 1
        while k + 1 < d_:
            r0 = yt[k, b0 : b0 + w]
            r1 = yt[k + 1, b0 : b0 + w]
            x0 = x[k]
            x1 = x[k + 1]
            for i in range(w):
                e0 = np.float64(r0[i]) - x0
                e1 = np.float64(r1[i]) - x1
                a[i] = (a[i] + e0 * e0) + e1 * e1
            k += 2
        if k < d_:
            r0 = yt[k, b0 : b0 + w]
            x0 = x[k]
            for i in range(w):
                e0 = np.float64(r0[i]) - x0
                a[i] += e0 * e0
        o = out[b0 - c0 : b0 - c0 + w]
        for i in range(w):
            o[i] = math.sqrt(a[i])


@njit(cache=True, nogil=True)
def step(x, yt, t, c0, n, p0, p, first, dead, pen, d, s, ln, start, m, eps, dmin, ts, te, lmin):
    """One tick of frame ``x`` (D,): ``costs`` then the SPRING advance; returns the reports,
    (6, R) float64: slot, d_min, t_start, t_end, path length, tick. Cells ``c0..n-1`` and
    patterns ``p0..p-1`` only (0, 0: the whole bank); dead cells cost 0."""
    c = np.empty(n - c0)
    costs(yt, x, c0, n, c)
    return advance(c, t, c0, n, p0, p, first, dead, pen, d, s, ln, start, m, eps, dmin, ts, te, lmin)


@njit(cache=True, nogil=True)
def advance(c, t, c0, n, p0, p, first, dead, pen, d, s, ln, start, m, eps, dmin, ts, te, lmin):
    """One tick with the local costs ``c`` (>= n - c0,) given (``c[i - c0]`` cell i's); reports as ``step``."""
    out = np.empty((6, p), dtype=np.float64)
    k = _tick(c, t, c0, n, p0, p, first, dead, pen, d, s, ln, start, m, eps, dmin, ts, te, lmin, out, 0)
    return out[:, :k]


@njit(cache=True, nogil=True)
def run(xs, yt, ticks, c0, n, p0, p, first, dead, pen, d, s, ln, start, m, eps, dmin, ts, te, lmin):
    """``step`` over frames ``xs`` (T, D) at ``ticks`` (T,); the reports in tick order."""
    c = np.empty(n - c0)
    out = np.empty((6, p * xs.shape[0]), dtype=np.float64)
    k = 0
    for f in range(xs.shape[0]):
        costs(yt, xs[f], c0, n, c)
        k = _tick(c, ticks[f], c0, n, p0, p, first, dead, pen, d, s, ln, start, m, eps, dmin, ts, te, lmin, out, k)
    return out[:, :k]


@njit(cache=True, nogil=True)
def run_joins(xs, yt, ticks, joins, ends, c0, p0, first, dead, pen, d, s, ln, start, m, eps, dmin, ts, te, lmin):
    """The catch-up replay of ``SpringBank.add_caught_up`` in one call: ``run`` of frames
    ``joins[g]`` .. ``joins[g + 1] - 1`` (the last group: to the end of ``xs``) over cells
    ``c0 .. ends[g] - 1`` and patterns ``p0 .. p0 + g``, for g = 0 .. q - 1 in turn (``joins``
    ascending, (q,)); the same ticks, hence reports, as those q ``run`` calls."""
    q = joins.size
    c = np.empty(max(ends[q - 1] - c0, 0) if q else 0)
    out = np.empty((6, q * xs.shape[0]), dtype=np.float64)  # a report per pattern per tick at most
    k = 0
    for g in range(q):
        b = joins[g + 1] if g + 1 < q else xs.shape[0]
        n = ends[g]
        for f in range(joins[g], b):
            costs(yt, xs[f], c0, n, c)
            k = _tick(c, ticks[f], c0, n, p0, p0 + g + 1, first, dead, pen, d, s, ln, start, m, eps, dmin, ts, te,
                      lmin, out, k)  # fmt: skip
    return out[:, :k]


@njit(cache=True, nogil=True)
def run_costs(cs, ticks, c0, n, p0, p, first, dead, pen, d, s, ln, start, m, eps, dmin, ts, te, lmin):
    """``advance`` over frames at ``ticks`` (T,) with their local costs ``cs`` (T, >= n - c0)."""
    out = np.empty((6, p * cs.shape[0]), dtype=np.float64)
    k = 0
    for f in range(cs.shape[0]):
        k = _tick(cs[f], ticks[f], c0, n, p0, p, first, dead, pen, d, s, ln, start, m, eps, dmin, ts, te, lmin, out, k)
    return out[:, :k]


@njit(cache=True, nogil=True)
def set_cells(slots, start, m, owner, dead, first, d, cslot):
    """The cells of patterns ``slots`` (each ``start[r] .. start[r] + m[r] - 1``) given to slot
    ``owner[j]`` of ``slots[j]``: live (``cslot`` the owner) when ``owner[j] >= 0``; else dead (dead
    and first True, d inf, cslot -1). ``SpringBank.remove_patterns`` in one call, not ~10 fancy-indexed ones."""
    for j in range(slots.size):
        a = start[slots[j]]
        b = a + m[slots[j]]
        o = owner[j]
        if o >= 0:
            cslot[a:b] = o
        else:
            dead[a:b] = True
            first[a:b] = True
            d[a:b] = np.inf
            cslot[a:b] = -1


@njit(cache=True, nogil=True)
def best_positions(p, start, m, d, s, ln, min_path, warp, tick):
    """``SpringBank.best_positions`` over the flat cells: per pattern the first
    cell minimizing d / max(L, 1) among cells with L >= ``min_path`` (and, with
    ``warp`` > 0, within the warp limit); (i, score, start tick), inf when none."""
    pos = np.zeros(p, dtype=np.int64)
    score = np.full(p, np.inf)
    st = np.zeros(p, dtype=np.int64)
    for r in range(p):
        a0 = start[r]
        best = np.inf
        bi = 0
        for i in range(m[r]):
            c = a0 + i
            if ln[c] < min_path:
                continue
            if warp > 0.0:
                nf = tick - s[c] + 1
                if not (nf * warp >= i + 1 and (i + 1) * warp >= nf):
                    continue
            v = d[c] / max(ln[c], 1)
            if v < best:
                best = v
                bi = i
        pos[r] = bi
        score[r] = best
        st[r] = s[a0 + bi]
    return pos, score, st


@njit(cache=True, nogil=True)
def keep_cells(cells, n, yt, d, s, ln, cpen, first, dead, cslot):
    """``SpringBank._keep_cells``: the cells at indices ``cells`` (in that order) moved to the front of
    ``yt`` (D, >= n) and every per-cell array, the rest of the ``n`` in use reset to free cells (yt 0,
    d inf, s and L 0, penalty 0, first and dead True, slot -1). Ascending ``cells`` (a squeeze) move in
    place, row by row; any other order (a compaction in slot order) goes through a copy."""
    k = cells.size
    ascending = True
    for j in range(1, k):
        if cells[j] <= cells[j - 1]:
            ascending = False
            break
    if ascending:
        for r in range(yt.shape[0]):
            for j in range(k):
                yt[r, j] = yt[r, cells[j]]
        for j in range(k):
            i = cells[j]
            d[j], s[j], ln[j], cpen[j] = d[i], s[i], ln[i], cpen[i]
            first[j], dead[j], cslot[j] = first[i], dead[i], cslot[i]
    else:
        tmp = np.empty(k, dtype=yt.dtype)
        for r in range(yt.shape[0]):
            for j in range(k):
                tmp[j] = yt[r, cells[j]]
            yt[r, :k] = tmp
        d[:k], s[:k], ln[:k], cpen[:k] = d[cells], s[cells], ln[cells], cpen[cells]
        first[:k], dead[:k], cslot[:k] = first[cells], dead[cells], cslot[cells]
    for r in range(yt.shape[0]):
        yt[r, k:n] = 0.0
    d[k:n] = np.inf
    s[k:n] = 0
    ln[k:n] = 0
    cpen[k:n] = 0.0
    first[k:n] = True
    dead[k:n] = True
    cslot[k:n] = -1


@njit(cache=True, nogil=True)
def path_scores(n, d, s, cslot, start, m, per_cell, frac):
    """``SpringBank.path_scores``: over cells 0..n-1 holding a path (finite d, live) at least ``frac`` of
    their pattern in (i + 1 >= frac * m), in cell order, ``d / ((i + 1) * per_cell[slot])`` and the
    path's start tick; the float operations of the numpy code."""
    score = np.empty(n)
    st = np.empty(n, dtype=np.int64)
    k = 0
    for c in range(n):
        r = cslot[c]
        if r < 0 or not np.isfinite(d[c]):
            continue
        cells = c - start[r] + 1
        if cells >= frac * m[r]:
            score[k] = d[c] / (cells * per_cell[r])
            st[k] = s[c]
            k += 1
    return score[:k], st[:k]


@njit(cache=True, nogil=True)
def knn_hits(idx, pose_motion, motion_n, group, group_n, cap, per, pose_patterns, first_pose):
    """``StreamMatcher._hits`` after the search (the matcher's gating, here beside the bank it feeds):
    of the kNN poses ``idx`` (K,) nearest first (< 0 or >= N: no pose), those of the first ``cap`` distinct
    motions (0: all), a motion not yet a candidate (``motion_n`` 0) skipped when its copy group
    ``group[motion]`` would exceed ``per`` candidate motions (0: no cap; ``group_n`` the group's
    count); then the patterns ``pose_patterns[pose]`` (-1 padded) of those poses, each once, in
    (pose, column) order, and the cell of the first pose hitting each (pose - ``first_pose``).
    Returns (hits, cells), int64 each. Linear searches: K is ~16 and the hits ~50."""
    nk = idx.size
    keep = np.zeros(nk, dtype=np.bool_)
    seen = np.empty(nk, dtype=np.int64)  # distinct motions so far and whether each is kept
    seen_ok = np.empty(nk, dtype=np.bool_)
    tg = np.empty(nk, dtype=np.int64)  # copy groups of new motions kept, and how many
    tc = np.empty(nk, dtype=np.int64)
    ns = nt = kept = 0
    for j in range(nk):
        pose = idx[j]
        if pose < 0 or pose >= pose_motion.size:  # no pose (-1 padding, or N: a search's "none")
            continue
        if cap == 0 and per == 0:
            keep[j] = True
            continue
        mo = pose_motion[pose]
        q = 0
        while q < ns and seen[q] != mo:
            q += 1
        if q < ns:
            keep[j] = seen_ok[q]
            continue
        ok = cap == 0 or kept < cap
        if ok and per != 0 and motion_n[mo] == 0:
            g = group[mo]
            u = 0
            while u < nt and tg[u] != g:
                u += 1
            ok = group_n[g] + (tc[u] if u < nt else 0) < per
            if ok:
                if u < nt:
                    tc[u] += 1
                else:
                    tg[nt] = g
                    tc[nt] = 1
                    nt += 1
        seen[ns] = mo
        seen_ok[ns] = ok
        ns += 1
        if ok:
            kept += 1
        keep[j] = ok
    k = pose_patterns.shape[1]
    hits = np.empty(nk * k, dtype=np.int64)
    cells = np.empty(nk * k, dtype=np.int64)
    nh = 0
    for j in range(nk):
        if not keep[j]:
            continue
        pose = idx[j]
        for c in range(k):
            h = pose_patterns[pose, c]
            if h < 0:
                continue
            q = 0
            while q < nh and hits[q] != h:
                q += 1
            if q == nh:
                hits[nh] = h
                cells[nh] = pose - first_pose[h]
                nh += 1
    return hits[:nh], cells[:nh]


@njit(cache=True, nogil=True)
def count_motions(keys, motion, motion_n, group, group_n, d):
    """``StreamMatcher._count``: patterns ``keys`` counted in (d = 1) or out (d = -1) of their motions'
    candidate counts ``motion_n``, and a motion that became or stopped being a candidate in or out of
    its copy group's ``group_n``, key after key."""
    for j in range(keys.size):
        mo = motion[keys[j]]
        n = motion_n[mo]
        motion_n[mo] = n + d
        if (n == 0) != (n + d == 0):
            group_n[group[mo]] += d


@njit(cache=True, nogil=True)
def best_ends(g, yy, xx, pen, has_pen, m, w, d, best):
    """``SpringBank._best_ends_rows`` over a chunk of frames, from the caller's matrix product
    ``g`` (T, p * w) = frames @ cells.T: for every row r, the cells i < m[r] of its state ``d``
    (p, w) stepped frame by frame and ``best[r]`` lowered to d at its last cell. Cell (r, i) is
    column r * w + i; its local cost is made here as numpy makes it, the same operations in the
    same order: ``sqrt(max((yy - 2 g) + xx, 0))`` (``yy`` (p * w,) the cells' squared norms,
    ``xx`` (T,) the frames'). The sum is never -0.0 (xx >= +0), so max(., 0) is unambiguous. The
    same bits as numpy while the products stay finite (values below ~1e154, as scaled features are);
    past that numpy's inf - inf gives NaN where this may not.
    Then the recurrence, numpy's operations in its order: ``a_i = min(d_i + pen, d_{i-1}) -
    S_{i-1}`` (a_0 = 0), ``S`` the cumulative sum of ``c + pen`` (of ``c`` when no row has a
    penalty), ``d_i = (S_i + min(a_0..a_i)) - pen``. Padded cells (i >= m[r]) are neither
    costed nor read by valid ones and stay as they are (numpy keeps them at inf)."""
    n_t = g.shape[0]
    p = d.shape[0]
    for t in range(n_t):
        x2 = xx[t]
        for r in range(p):
            pr = pen[r]
            j0 = r * w
            s_prev = 0.0  # S_{i-1}
            run = 0.0  # min(a_0..a_i); a_0 = 0
            prev_old = 0.0  # d(t-1, i-1)
            for i in range(m[r]):
                c2 = (yy[j0 + i] - 2.0 * g[t, j0 + i]) + x2
                c = math.sqrt(c2) if c2 > 0.0 else 0.0
                if has_pen:
                    c = c + pr
                old = d[r, i]
                s_i = s_prev + c if i > 0 else c
                if i > 0:
                    v = old + pr
                    a = (v if v < prev_old else prev_old) - s_prev
                    if a < run:
                        run = a
                d[r, i] = (s_i + run) - pr
                prev_old = old
                s_prev = s_i
            e = d[r, m[r] - 1]
            if e < best[r]:
                best[r] = e
