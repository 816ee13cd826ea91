"""SPRING: subsequence DTW over a stream, for many patterns at once.

Sakurai, Faloutsos, Yamamuro, *Stream monitoring under the time warping
distance*, ICDE 2007. For a pattern y_1..y_m and the stream x_1..x_t:

* ``d(0, i) = inf`` for i >= 1; ``d(t, 0) = 0``, ``s(t, 0) = t`` (star
  padding: a match may start at any tick);
* ``d(t, i) = c(x_t, y_i) + min(d(t, i-1), d(t-1, i), d(t-1, i-1))``, the
  start ``s(t, i)`` copied from the cell giving the minimum (ties resolved in
  that order, as the ICDE pseudo code does);
* report rule (checked first): if ``d_min <= eps`` and for every i either
  ``d(t, i) >= d_min`` or ``s(t, i) > t_e``, report ``(d_min, t_s, t_e)``,
  then ``d_min = inf`` and ``d(t, i) = inf`` wherever ``s(t, i) <= t_e``;
* candidate rule (second): if ``d(t, m) <= eps`` and ``d(t, m) < d_min``,
  then ``d_min = d(t, m)``, ``t_s = s(t, m)``, ``t_e = t``.

Reported matches of one pattern are therefore disjoint, and a report waits
until no live path can still beat it.

Vectorization. All patterns sit in one padded ``(P, M)`` layout (M the
longest pattern); a tick is a handful of numpy operations over it, with no
Python loop over patterns or over i. The column update is a min-plus scan:
with ``a_1 = 0`` (star), ``a_i = min(d(t-1, i), d(t-1, i-1))`` and prefix
sums ``S_i = c_1 + ... + c_i`` (float64, per pattern),
``d(t, i) = S_i + min_{j <= i} (a_j - S_{j-1})`` (``np.minimum.accumulate``).
The minimizing j is where the running minimum was last *strictly* lowered
(``np.maximum.accumulate`` over those positions), which reproduces the
sequential tie order (the horizontal predecessor wins ties); start and path
length follow j. Padding cells carry zero cost and are reset to inf after the
scan, so they never influence a real cell (the scan is causal in i).

Local cost: Euclidean (not squared) distance between feature vectors, which
the caller scales (``TorqueIndex.scale_features``). By default it is computed
as ``sqrt(|y|^2 - 2 y.x + |x|^2)`` with one matrix-vector product;
``exact_cost=True`` uses ``|y - x|`` directly (slower, for tests).

Patterns can be added while the stream runs. A pattern added before tick t
starts with ``d(t-1, i) = inf``: it can only match segments starting at t or
later, exactly SPRING started at t. ``run`` over a history and ``adopt``
let a caller replay recent frames into newly added patterns (catch-up).

Optional step penalty (per pattern, default 0 = SPRING as published): a
constant added to every non-diagonal step, ``d(t, i) = c + min(d(t, i-1) +
pen, d(t-1, i) + pen, d(t-1, i-1))``, as dtaidistance's ``penalty``. It
keeps a pattern from matching a stream piece much shorter or longer than
itself (a 1 s hop squeezed onto 4 frames of a squat). The scan stays a
min-plus scan on ``e = d + pen`` with costs ``c + pen``.

Besides d and s, every cell carries the number of cells on its warping path
(``path length`` L, star cell excluded), so a match can be normalized by
either the pattern length m or the path length.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Iterable
from dataclasses import dataclass

import numpy as np

from . import spring_kernel
from .errors import SpringError

__all__ = ["Match", "SpringBank", "SpringError"]


@dataclass(frozen=True)
class Match:
    """One SPRING report.

    distance : sum of local costs along the optimal warping path (d_min)
    t_start, t_end : first and last stream tick of the match (inclusive)
    length : pattern length m (frames)
    path_length : number of cells on the warping path, max(m, n) <= L <= m+n-1
        with n = t_end - t_start + 1
    """

    key: Hashable
    distance: float
    t_start: int
    t_end: int
    length: int
    path_length: int

    @property
    def normalized(self) -> float:
        """distance / pattern length (the quantity the matcher thresholds)."""
        return self.distance / self.length


class SpringBank:
    """SPRING state for many patterns over one stream.

    Parameters
    ----------
    dim : feature dimension D
    capacity : initial number of pattern slots (grows by doubling)
    exact_cost : compute |y - x| directly instead of the BLAS expansion
    cells : initial number of cell slots (default 32 per pattern slot; the
        total length of the patterns to come saves regrowing)

    Storage. Every pattern's cells lie back to back in one flat array of
    cells (no padding to the longest pattern: a bank of 8 s and 1 s patterns
    does not pay 8 s for each); the per-pattern values (threshold, candidate
    match) are in slot order, the order of ``keys``. A removed pattern's
    cells stay dead in place until they outnumber the live ones, then the
    cells are compacted.
    """

    def __init__(self, dim: int, capacity: int = 16, exact_cost: bool = False, cells: int | None = None):
        if dim < 1:
            raise SpringError(f"feature dimension must be >= 1, got {dim}")
        self.dim = int(dim)
        self.exact_cost = bool(exact_cost)
        self._keys: list[Hashable] = []
        self._slot: dict[Hashable, int] = {}
        self._t_last: int | None = None
        self._n = 0  # cells in use (live and dead)
        self._n_dead = 0
        # The layout as if dead cells were only ever dropped by _compact (the slot-order compaction
        # when a pattern does not fit): cells in use, dead ones, capacity. _compact runs exactly when it
        # would have without _squeeze, so the live cells keep the order they always had (the float
        # rounding of the scan's running sums depends on that order, not on dead cells in between).
        self._vn = self._vdead = 0
        self._grid_cache: tuple[np.ndarray, np.ndarray] | None = None
        self._ar = np.arange(0)
        cap = max(int(capacity), 1)
        self._alloc_slots(cap)
        self._alloc_cells(max(int(cells), 1) if cells else cap * 32)
        self._vcap = len(self._d)

    # ------------------------------------------------------------------ storage
    _SQUEEZE_MIN = 64  # dead cells before a tick squeezes them out (and at least a third of the cells)
    _CELL = {  # per cell: dtype, fill of a free cell
        "_yy": (np.float64, 0.0),
        "_d": (np.float64, np.inf),
        "_s": (np.int64, 0),
        "_len": (np.int64, 0),
        "_cpen": (np.float64, 0.0),
        "_first": (np.bool_, True),  # first cell of a pattern (dead cells count as first: they reset nothing)
        "_dead": (np.bool_, True),
        "_cslot": (np.int64, -1),  # the slot owning the cell, -1 dead
    }
    _SLOT = {
        "_start": (np.int64, 0),
        "_m": (np.int64, 0),
        "_eps": (np.float64, 0.0),
        "_pen": (np.float64, 0.0),
        "_dmin": (np.float64, np.inf),
        "_ts": (np.int64, 0),
        "_te": (np.int64, 0),
        "_lmin": (np.int64, 0),
    }

    def _alloc_cells(self, cap: int) -> None:
        n = self._n
        y = np.zeros((cap, self.dim))
        if n:
            y[:n] = self._y[:n]
        self._y = y
        for name, (dtype, fill) in self._CELL.items():
            arr = np.full(cap, fill, dtype=dtype)
            if n:
                arr[:n] = getattr(self, name)[:n]
            setattr(self, name, arr)

    def _alloc_slots(self, cap: int) -> None:
        n = len(self._keys)
        for name, (dtype, fill) in self._SLOT.items():
            arr = np.full(cap, fill, dtype=dtype)
            if n:
                arr[:n] = getattr(self, name)[:n]
            setattr(self, name, arr)

    def _compact(self) -> None:
        """Drop the dead cells: live patterns' cells move together, in slot order."""
        p = len(self._keys)
        cells = self._cells(np.arange(p))
        self._keep_cells(cells)
        m = self._m[:p]
        self._start[:p] = np.cumsum(m) - m
        self._cslot[: len(cells)] = np.repeat(np.arange(p), m)
        self._n, self._n_dead = len(cells), 0
        self._vn, self._vdead = len(cells), 0
        self._grid_cache = None

    def _keep_cells(self, cells: np.ndarray) -> None:
        """Move the cells at indices ``cells`` (in that order) to the front of
        every per-cell array and reset the rest of the ``_n`` in use to free
        cells; the caller fixes ``_start``, ``_n`` and the dead counts."""
        for name in ("_y", *self._CELL):
            arr = getattr(self, name)
            kept = arr[cells]  # fancy indexing copies
            arr[: self._n] = self._CELL[name][1] if name != "_y" else 0.0
            arr[: len(cells)] = kept

    def _squeeze(self) -> None:
        """Drop the dead cells, the live ones keeping their order: a tick then
        costs the live cells only. Only when every dead cell's penalty is 0:
        a dead cell adds exactly 0 to the scan's running sum and cannot lower
        its minimum at the next pattern's first cell (see ``_advance_numpy``),
        so every d, s, L comes out bit for bit as with the dead cells there."""
        n = self._n
        dead = self._dead[:n]
        if self._cpen[:n][dead].any():
            return
        live = ~dead
        keep = np.flatnonzero(live)
        self._keep_cells(keep)
        p = len(self._keys)
        self._start[:p] = (np.cumsum(live) - 1)[self._start[:p]]
        self._n, self._n_dead = len(keep), 0
        self._grid_cache = None

    def _cells(self, slots: np.ndarray) -> np.ndarray:
        """Cell indices of ``slots``, pattern after pattern."""
        m = self._m[slots]
        if not m.size:
            return np.zeros(0, dtype=np.int64)
        off = np.repeat(self._start[slots] - (np.cumsum(m) - m), m)
        return np.arange(int(m.sum())) + off

    def _grid(self) -> tuple[np.ndarray, np.ndarray]:
        """(P, M) cell index of pattern row r, cell i (clipped) and the (P, M) padding mask."""
        if self._grid_cache is None:
            p = len(self._keys)
            m = self._m[:p]
            w = int(m.max()) if p else 1
            ar = np.arange(w)
            pad = ar[None, :] >= m[:, None]
            idx = self._start[:p, None] + np.minimum(ar[None, :], np.maximum(m[:, None] - 1, 0))
            self._grid_cache = (idx, pad)
        return self._grid_cache

    def _padded(self, flat: np.ndarray, fill) -> np.ndarray:
        idx, pad = self._grid()
        out = flat[idx]
        out[pad] = fill
        return out

    @property
    def keys(self) -> list[Hashable]:
        """Pattern keys in slot order (the order of every per-pattern array)."""
        return list(self._keys)

    @property
    def n_patterns(self) -> int:
        return len(self._keys)

    @property
    def n_cells(self) -> int:
        """Live cells: the sum of the pattern lengths (what a step costs)."""
        return self._n - self._n_dead

    @property
    def t_last(self) -> int | None:
        """The tick of the last ``step`` (None before the first)."""
        return self._t_last

    def __contains__(self, key: Hashable) -> bool:
        return key in self._slot

    def __len__(self) -> int:
        return len(self._keys)

    def lengths(self) -> np.ndarray:
        """(P,) pattern lengths m, slot order."""
        return self._m[: len(self._keys)].copy()

    def pattern(self, key: Hashable) -> np.ndarray:
        """The pattern (m, D) of ``key`` (a copy)."""
        r = self._index(key)
        a = int(self._start[r])
        return self._y[a : a + int(self._m[r])].copy()

    def add_pattern(self, key: Hashable, pattern: np.ndarray, eps: float, penalty: float = 0.0) -> None:
        """Add pattern ``(m, D)`` under ``key`` with report threshold ``eps``
        (on the unnormalized distance; ``inf`` allowed, negative: never
        reports, the bank then computes plain star-padded subsequence DTW).
        ``penalty`` (>= 0, default 0 = SPRING as published) is added to every
        non-diagonal step of this pattern's warping paths. Its column starts at
        inf: it can match only segments starting at the next tick or later."""
        if key in self._slot:
            raise SpringError(f"pattern {key!r} is already in the bank")
        y = np.asarray(pattern, dtype=np.float64)
        if y.ndim != 2 or y.shape[1] != self.dim or y.shape[0] < 1:
            raise SpringError(f"pattern {key!r}: expected shape (m >= 1, {self.dim}), got {y.shape}")
        if not np.all(np.isfinite(y)):
            raise SpringError(f"pattern {key!r}: contains NaN or inf")
        eps = float(eps)
        if math.isnan(eps):  # a negative eps is allowed: the pattern never reports
            raise SpringError(f"pattern {key!r}: eps is NaN")
        penalty = float(penalty)
        if not penalty >= 0 or math.isinf(penalty):
            raise SpringError(f"pattern {key!r}: penalty must be finite and >= 0, got {penalty}")
        self._append(key, y, np.einsum("ij,ij->i", y, y), eps, penalty)

    def _append(self, key: Hashable, y: np.ndarray, yy: np.ndarray, eps: float, penalty: float) -> int:
        """Add a checked pattern with its |y|^2 per cell; returns its slot."""
        m = y.shape[0]
        n = len(self._keys)
        if n == len(self._m):
            self._alloc_slots(2 * n)
        if self._vn + m > self._vcap:
            if self._vdead > max(256, self._vn - self._vdead):
                self._compact()
            if self._vn + m > self._vcap:
                self._vcap = max(2 * self._vcap, self._vn + m)
        if self._n + m > len(self._d):
            self._alloc_cells(max(2 * len(self._d), self._n + m))
        a, b = self._n, self._n + m
        self._vn += m
        self._y[a:b] = y
        self._yy[a:b] = yy
        self._d[a:b] = np.inf
        self._s[a:b] = 0
        self._len[a:b] = 0
        self._cpen[a:b] = penalty
        self._first[a:b] = False
        self._first[a] = True
        self._dead[a:b] = False
        self._cslot[a:b] = n
        self._n = b
        self._start[n] = a
        self._m[n] = m
        self._eps[n] = eps
        self._pen[n] = penalty
        self._dmin[n] = np.inf
        self._ts[n] = self._te[n] = self._lmin[n] = 0
        self._keys.append(key)
        self._slot[key] = n
        self._grid_cache = None
        return n

    def set_eps(self, key: Hashable, eps: float) -> None:
        """Change the report threshold of one pattern (takes effect next tick)."""
        self._eps[self._index(key)] = float(eps)

    def _index(self, key: Hashable) -> int:
        try:
            return self._slot[key]
        except KeyError:
            raise SpringError(f"no pattern {key!r} in the bank") from None

    def pending(self, key: Hashable) -> Match | None:
        """The candidate match of ``key`` not yet reported, if any."""
        return self._pending_at(self._index(key))

    def _pending_at(self, r: int) -> Match | None:
        if not np.isfinite(self._dmin[r]):
            return None
        return Match(
            self._keys[r], float(self._dmin[r]), int(self._ts[r]), int(self._te[r]), int(self._m[r]), int(self._lmin[r])
        )

    def remove_pattern(self, key: Hashable, flush: bool = False) -> Match | None:
        """Remove ``key``. With ``flush`` its pending candidate (if any) is
        returned as a final report (nothing can beat it any more once the
        pattern is gone); otherwise it is discarded."""
        r = self._index(key)
        out = self._pending_at(r) if flush else None
        a, m = int(self._start[r]), int(self._m[r])
        self._dead[a : a + m] = True
        self._first[a : a + m] = True
        self._d[a : a + m] = np.inf
        self._cslot[a : a + m] = -1
        self._n_dead += m
        self._vdead += m
        last = len(self._keys) - 1
        if r != last:  # swap-remove keeps the slots contiguous
            for name in self._SLOT:
                arr = getattr(self, name)
                arr[r] = arr[last]
            moved = self._keys[last]
            self._keys[r] = moved
            self._slot[moved] = r
            b = int(self._start[r])
            self._cslot[b : b + int(self._m[r])] = r
        self._keys.pop()
        del self._slot[key]
        if not self._keys:
            self._n = self._n_dead = self._vn = self._vdead = 0
        self._grid_cache = None
        return out

    def adopt(self, other: SpringBank) -> None:
        """Move every pattern of ``other`` (with its full SPRING state) into
        this bank. Both must have stepped the same last tick (or ``other``
        none at all): used to add patterns that were caught up on history."""
        if other.dim != self.dim:
            raise SpringError(f"cannot adopt a bank of dimension {other.dim} into {self.dim}")
        if other._t_last is not None and other._t_last != self._t_last:
            raise SpringError(f"cannot adopt a bank at tick {other._t_last} into one at tick {self._t_last}")
        for key in other._keys:
            if key in self._slot:
                raise SpringError(f"pattern {key!r} is already in the bank")
        p, q, n = len(self._keys), len(other._keys), other._n
        if not other._n_dead and self._vn + n <= self._vcap:
            # The common case (a catch-up bank): no compaction on the way, and other's cells in slot
            # order (nothing removed), so one block copy lays the cells out as pattern by pattern would.
            if p + q > len(self._m):
                self._alloc_slots(max(2 * len(self._m), p + q))
            if self._n + n > len(self._d):
                self._alloc_cells(max(2 * len(self._d), self._n + n))
            a, b = self._n, self._n + n
            self._vn += n
            for name in ("_y", "_yy", "_d", "_s", "_len", "_cpen", "_first"):
                getattr(self, name)[a:b] = getattr(other, name)[:n]
            self._dead[a:b] = False
            self._cslot[a:b] = other._cslot[:n] + p
            for name in self._SLOT:
                getattr(self, name)[p : p + q] = getattr(other, name)[:q]
            self._start[p : p + q] += a
            self._keys.extend(other._keys)
            self._slot.update((key, p + r) for r, key in enumerate(other._keys))
            self._n = b
            self._grid_cache = None
            return
        self._adopt_each(other)

    def _adopt_each(self, other: SpringBank) -> None:
        """``adopt`` pattern by pattern (each may grow or compact this bank)."""
        for r, key in enumerate(other._keys):
            a, m = int(other._start[r]), int(other._m[r])
            cells = slice(a, a + m)
            n = self._append(key, other._y[cells], other._yy[cells], float(other._eps[r]), float(other._pen[r]))
            b = int(self._start[n])
            self._d[b : b + m] = other._d[cells]
            self._s[b : b + m] = other._s[cells]
            self._len[b : b + m] = other._len[cells]
            for name in ("_dmin", "_ts", "_te", "_lmin"):
                getattr(self, name)[n] = getattr(other, name)[r]

    # ------------------------------------------------------------------ stepping
    def _costs(self, x: np.ndarray) -> np.ndarray:
        """(N,) Euclidean distance of ``x`` (D,) to every cell in use (dead cells 0)."""
        n = self._n
        y = self._y[:n]
        if self.exact_cost:
            c = np.sqrt(np.einsum("nd,nd->n", y - x, y - x))
        else:
            # einsum, not BLAS: a matrix-vector product this small gains nothing
            # from BLAS threads and suffers badly from them on a busy machine
            c2 = self._yy[:n] - 2.0 * np.einsum("nd,d->n", y, x) + x @ x
            c = np.sqrt(np.maximum(c2, 0.0, out=c2), out=c2)
        if self._n_dead:
            c[self._dead[:n]] = 0.0
        return c

    def local_costs(self, x: np.ndarray) -> np.ndarray:
        """(P, M) Euclidean distances from ``x`` (D,) to every pattern cell
        (padding cells 0)."""
        return self._padded(self._costs(np.asarray(x, dtype=np.float64)), 0.0)

    def _check_frame(self, x: np.ndarray, t: int) -> tuple[np.ndarray, int]:
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.dim,):
            raise SpringError(f"tick {t}: expected a feature vector of shape ({self.dim},), got {x.shape}")
        if not np.isfinite(x).all():
            raise SpringError(f"tick {t}: feature vector contains NaN or inf")
        t = int(t)
        if self._t_last is not None and t <= self._t_last:
            raise SpringError(f"tick {t} does not follow tick {self._t_last}")
        return x, t

    def step(self, x: np.ndarray, t: int) -> list[Match]:
        """Advance every pattern by the stream frame ``x`` (D,) at tick ``t``
        (ticks strictly increasing, gaps allowed). Returns the reports of this
        tick, in slot order."""
        x, t = self._check_frame(x, t)
        self._t_last = t
        if not self._keys:
            return []
        if self._n_dead >= self._SQUEEZE_MIN and 3 * self._n_dead > self._n:
            self._squeeze()  # a third of the cells are dead: drop them (no bit changes)
        k = spring_kernel.get()
        if k is not None:
            n = self._n
            if self.exact_cost:
                c, xx = self._costs(x), -1.0
            else:  # the kernel finishes SpringBank._costs' arithmetic itself (same operations)
                c, xx = np.einsum("nd,d->n", self._y[:n], x), float(x @ x)
            return self._kernel_matches(k.advance(c, xx, self._yy, t, *self._kernel_args()))
        return self._advance_numpy(self._costs(x), t)

    def _kernel_args(self) -> tuple:
        """The bank's state as the compiled kernel takes it (full arrays, changed in place)."""
        return (self._n, len(self._keys), self._first, self._dead, self._cpen, self._d, self._s, self._len,
                self._start, self._m, self._eps, self._dmin, self._ts, self._te, self._lmin)  # fmt: skip

    def _kernel_matches(self, out: np.ndarray) -> list[Match]:
        """The compiled kernel's reports (6, R) as Matches."""
        if not out.shape[1]:
            return []
        keys, m = self._keys, self._m
        return [Match(keys[int(r)], d, int(a), int(b), int(m[int(r)]), int(ln)) for r, d, a, b, ln, _ in out.T.tolist()]

    def _advance_numpy(self, c: np.ndarray, t: int) -> list[Match]:
        """One tick over the flat cells with local costs ``c`` (N,), in numpy: the
        reference the compiled kernel (``index._spring_jit``) follows op for op."""
        n = self._n
        p = len(self._keys)
        starts = self._start[:p]  # each pattern's first cell
        dp, sp, lp, pen = self._d[:n], self._s[:n], self._len[:n], self._cpen[:n]

        # a_i = min(d(t-1, i) + pen, d(t-1, i-1)), vertical wins ties; a_1 = star (0, start t).
        a = dp + pen
        a_s = sp.copy()
        a_l = lp.copy()
        diag = a[1:] > dp[:-1]  # the diagonal predecessor is strictly better
        np.copyto(a[1:], dp[:-1], where=diag)
        np.copyto(a_s[1:], sp[:-1], where=diag)
        np.copyto(a_l[1:], lp[:-1], where=diag)
        a[starts] = 0.0
        a_s[starts] = t
        a_l[starts] = 0

        # The min-plus scan e_i = (c_i + pen) + min(e_{i-1}, a_i) over all
        # cells at once: with S the running sum of c + pen over the flat array,
        # d_i = S_i + min_{j <= i} (a_j - S_{j-1}) - pen. The running minimum
        # needs no reset per pattern: at a pattern's first cell a_j = 0, and
        # every earlier j has a_j >= 0 and costs >= 0 in between, so nothing
        # before it can be lower (with float rounding too: the sum is monotone).
        c += pen
        s_cum = np.cumsum(c, out=c)
        v = a
        v[1:] -= s_cum[:-1]
        run = np.minimum.accumulate(v)
        lowered = np.empty(n, dtype=bool)
        lowered[0] = True
        np.less(v[1:], run[:-1], out=lowered[1:])
        lowered[starts] = True
        ar = self._arange(n)
        j = np.maximum.accumulate(np.where(lowered, ar, 0))
        d = np.add(s_cum, run, out=dp)
        d -= pen
        s = np.take(a_s, j, out=sp)
        ln = np.take(a_l, j, out=lp)
        ln -= j
        ln += ar
        ln += 1
        if self._n_dead:
            d[self._dead[:n]] = np.inf

        reports: list[Match] = []
        dmin, eps = self._dmin[:p], self._eps[:p]
        pend = np.flatnonzero(np.isfinite(dmin) & (dmin <= eps))  # holds a candidate
        if pend.size:
            cells = self._cells(pend)
            owner = np.repeat(np.arange(pend.size), self._m[pend])
            beat = (d[cells] < dmin[pend][owner]) & (s[cells] <= self._te[pend][owner])
            done = np.bincount(owner[beat], minlength=pend.size) == 0
            for k in np.flatnonzero(done):
                r = int(pend[k])
                reports.append(self._pending_at(r))
                a0, m = int(self._start[r]), int(self._m[r])
                seg = slice(a0, a0 + m)
                d[seg][s[seg] <= self._te[r]] = np.inf
                dmin[r] = np.inf

        last = starts + self._m[:p] - 1
        d_end = d[last]
        cand = np.flatnonzero((d_end <= eps) & (d_end < dmin))
        if cand.size:
            dmin[cand] = d_end[cand]
            self._ts[cand] = s[last[cand]]
            self._te[cand] = t
            self._lmin[cand] = ln[last[cand]]
        return reports

    def _arange(self, n: int) -> np.ndarray:
        """0 .. n-1, kept between ticks."""
        if len(self._ar) < n:
            self._ar = np.arange(max(n, 2 * len(self._ar)))
        return self._ar[:n]

    def run(self, xs: np.ndarray, ts: Iterable[int] | None = None) -> list[Match]:
        """Step through frames ``xs`` (T, D) at ticks ``ts`` (default
        ``t_last + 1 ...``); returns all reports in order. The same ticks as
        ``step`` one by one; the frames are checked once."""
        xs = np.asarray(xs, dtype=np.float64)
        if xs.ndim != 2:
            raise SpringError(f"expected frames of shape (T, {self.dim}), got {xs.shape}")
        if ts is None:
            t0 = 0 if self._t_last is None else self._t_last + 1
            ts = range(t0, t0 + len(xs))
        ts = [int(t) for t in ts]
        if len(ts) != len(xs):
            return [m for x, t in zip(xs, ts) for m in self.step(x, t)]  # the old zip semantics
        if not len(xs):
            return []
        self._check_frame(xs[0], ts[0])
        if xs.shape[1] != self.dim or not np.isfinite(xs).all() or any(b <= a for a, b in zip(ts, ts[1:])):
            return [m for x, t in zip(xs, ts) for m in self.step(x, t)]  # step names the bad tick
        out: list[Match] = []
        if not self._keys:
            self._t_last = ts[-1]
            return out
        # the local costs of a chunk of frames as one matrix product (the cells do not change during a run)
        n = self._n
        chunk = max(1, (1 << 21) // max(n, 1))
        for a in range(0, len(xs), chunk):
            xc = xs[a : a + chunk]
            k = spring_kernel.get()
            if k is not None:  # the whole chunk in one compiled call, which finishes the costs itself
                tc = np.asarray(ts[a : a + chunk], dtype=np.int64)
                if self.exact_cost:
                    dots, xx = np.array([self._costs(x) for x in xc]), np.full(len(xc), -1.0)
                else:
                    dots, xx = xc @ self._y[:n].T, np.einsum("td,td->t", xc, xc)
                out.extend(self._kernel_matches(k.run(dots, xx, self._yy, tc, *self._kernel_args())))
                self._t_last = int(tc[-1])
                continue
            if self.exact_cost:
                cs = [self._costs(x) for x in xc]
            else:
                c2 = self._yy[:n] - 2.0 * (xc @ self._y[:n].T) + np.einsum("td,td->t", xc, xc)[:, None]
                cs = np.sqrt(np.maximum(c2, 0.0, out=c2), out=c2)
                if self._n_dead:
                    cs[:, self._dead[:n]] = 0.0
            for c, t in zip(cs, ts[a : a + chunk]):
                self._t_last = t
                out.extend(self._advance_numpy(c, t))
        return out

    def best_ends(self, xs: np.ndarray, group: int = 64) -> np.ndarray:
        """(P,) ``min_t d(t, m)`` of every pattern over frames ``xs`` (T, D)
        streamed from a fresh start, slot order: plain star-padded
        subsequence DTW, the best whole-pattern distance anywhere in ``xs``.
        The bank's own state is untouched. The same recurrence as ``step``
        (penalty included) without starts, path lengths and reports, and
        the local costs of a chunk of frames as one matrix product, patterns
        in groups of ``group`` of similar length: what the calibration runs
        need."""
        xs = np.asarray(xs, dtype=np.float64)
        p = len(self._keys)
        if xs.ndim != 2 or xs.shape[1] != self.dim:
            raise SpringError(f"expected frames of shape (T, {self.dim}), got {xs.shape}")
        if not np.isfinite(xs).all():
            raise SpringError("frames contain NaN or inf")
        if p == 0:
            return np.zeros(0)
        best = np.empty(p)
        order = np.argsort(self._m[:p], kind="stable")  # similar lengths together: little padding
        for g in range(0, p, group):
            rows = order[g : g + group]
            best[rows] = self._best_ends_rows(rows, xs)
        return best

    def _best_ends_rows(self, rows: np.ndarray, xs: np.ndarray) -> np.ndarray:
        """``best_ends`` for the slots ``rows``, over their longest length."""
        p, w = len(rows), int(self._m[rows].max())
        pen = self._pen[rows, None]
        has_pen = bool(pen.any())
        ar = np.arange(w)
        pad = ar[None, :] >= self._m[rows, None]
        cell = self._start[rows, None] + np.minimum(ar[None, :], self._m[rows, None] - 1)
        last = self._m[rows] - 1
        ar_p = np.arange(p)
        d = np.full((p, w), np.inf)
        a = np.empty((p, w))
        best = np.full(p, np.inf)
        y = self._y[cell]
        y[pad] = 0.0
        y = y.reshape(p * w, self.dim)
        yy = np.where(pad, 0.0, self._yy[cell]).reshape(1, p * w)
        chunk = max(1, (1 << 22) // (p * w))  # local costs of many frames at once: one matrix product
        for t0 in range(0, len(xs), chunk):
            xc = xs[t0 : t0 + chunk]
            c2 = yy - 2.0 * (xc @ y.T) + np.einsum("td,td->t", xc, xc)[:, None]
            cs = np.sqrt(np.maximum(c2, 0.0)).reshape(len(xc), p, w)
            cs[:, pad] = 0.0
            for c in cs:
                a[:, 0] = 0.0
                if w > 1:
                    np.minimum(d[:, 1:] + pen, d[:, :-1], out=a[:, 1:])
                s_cum = np.cumsum(c + pen if has_pen else c, axis=1)
                a[:, 1:] -= s_cum[:, :-1]
                d = s_cum + np.minimum.accumulate(a, axis=1) - pen
                d[pad] = np.inf
                np.minimum(best, d[ar_p, last], out=best)
        return best

    def flush(self) -> list[Match]:
        """End of stream: report every pending candidate (no later tick can
        beat it) and clear them."""
        out = []
        for r in range(len(self._keys)):
            m = self._pending_at(r)
            if m is not None:
                out.append(m)
                self._dmin[r] = np.inf
        return out

    # ------------------------------------------------------------------ state
    def column(self, key: Hashable) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(d, s, L) of ``key`` at the last tick, each (m,): d(t, 1..m), start
        ticks and path lengths (after the report rule's reset)."""
        r = self._index(key)
        seg = slice(int(self._start[r]), int(self._start[r] + self._m[r]))
        return self._d[seg].copy(), self._s[seg].copy(), self._len[seg].copy()

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The last column of every pattern: d, s, L, each (P, M) padded with
        d = inf, and the lengths m (P,). Slot order. Read-only (copies)."""
        p = len(self._keys)
        if not p:
            return np.full((0, 1), np.inf), np.zeros((0, 1), np.int64), np.zeros((0, 1), np.int64), self._m[:0].copy()
        out = (self._padded(self._d, np.inf), self._padded(self._s, 0), self._padded(self._len, 0), self._m[:p].copy())
        for v in out:
            v.flags.writeable = False
        return out

    def cell_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The last column of every live cell, flat (no padding): d, s, L, the
        cell's slot and its position i (0-based) in the pattern, each (N,)."""
        n = self._n
        live = ~self._dead[:n]
        slot = self._cslot[:n][live]
        pos = np.flatnonzero(live) - self._start[slot]
        return self._d[:n][live], self._s[:n][live], self._len[:n][live], slot, pos

    def end_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(d(t, m), s(t, m), L(t, m)) per pattern, each (P,), slot order."""
        p = len(self._keys)
        last = self._start[:p] + self._m[:p] - 1
        return self._d[last].copy(), self._s[last].copy(), self._len[last].copy()

    def pending_arrays(self) -> tuple[list[Hashable], np.ndarray, np.ndarray]:
        """The pending candidates at once: their keys, distances d_min and start ticks, (Q,) each."""
        p = len(self._keys)
        r = np.flatnonzero(np.isfinite(self._dmin[:p]))
        return [self._keys[i] for i in r.tolist()], self._dmin[r], self._ts[r]

    def pending_mask(self) -> np.ndarray:
        """(P,) bool: pattern holds a candidate not yet reported."""
        return np.isfinite(self._dmin[: len(self._keys)])

    def best_positions(
        self, min_path_length: int = 1, max_warp: float | None = None, tick: int | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where in each pattern the stream is now.

        Returns ``(i, score, start)``, each (P,): the cell i (0-based) of the
        last column minimizing d(t, i) / L(t, i) among paths at least
        ``min_path_length`` cells long, that score (mean local cost along the
        path; inf when no such path) and the path's start tick. With
        ``max_warp``, only paths whose stream piece (``tick - start + 1``
        frames) is at most ``max_warp`` times longer or shorter than the
        ``i + 1`` pattern cells count (``tick``: the current tick)."""
        p = len(self._keys)
        if not p:
            z = np.zeros(0, dtype=np.int64)
            return z, np.zeros(0), z
        if max_warp is not None and tick is None:
            raise SpringError("best_positions: max_warp needs the current tick")
        k = spring_kernel.get()
        if k is not None:
            w = -1.0 if max_warp is None else float(max_warp)
            return k.best_positions(p, self._start, self._m, self._d, self._s, self._len, min_path_length, w, tick or 0)
        idx, pad = self._grid()
        d, ln, st = self._d[idx], self._len[idx], self._s[idx]
        valid = (ln >= min_path_length) & ~pad
        if max_warp is not None:
            n = tick - st + 1  # stream frames under each path
            cells = np.arange(1, idx.shape[1] + 1)
            valid &= (n * max_warp >= cells) & (cells * max_warp >= n)
        with np.errstate(invalid="ignore", divide="ignore"):
            score = np.where(valid, d / np.maximum(ln, 1), np.inf)
        i = np.argmin(score, axis=1)
        ar = np.arange(p)
        return i, score[ar, i], st[ar, i]
