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
the caller scales (``TorqueIndex.scale_features``), ``sqrt(sum_k (y_k - x_k)^2)``
with the squares summed over the D columns in a fixed order (k = 0..D-1), so
that the numpy code and the compiled kernel, which computes it inside its tick,
give the same bits, and a replay (``run``) the same bits as stepping frame by
frame. The cells are stored column-major, (D, cells), in ``cell_dtype``
(float32 for an index's scaled poses: half the memory a tick streams through,
the values exact); the arithmetic is float64. ``exact_cost=True`` computes
``|y - x|`` with numpy's einsum instead (another summation order, for tests).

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
from collections.abc import Hashable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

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


def _calibration_kernel():
    """The compiled kernel for ``best_ends`` (a calibration runs it for seconds to minutes), or
    None: numpy, the same bits. In "auto" mode it is loaded now, not in the background as for a
    live tick: numpy meanwhile would be most of the run."""
    k = spring_kernel.get()
    if k is None and spring_kernel.mode() == "auto":
        k = spring_kernel.load()
    return k


class _EndsGroup(NamedTuple):
    """A group of slots as ``SpringBank.best_ends`` scores them: cells y (p * w, D) float64, their
    |y|^2 (p * w,), pad (p, w) bool, step penalties (p,) float64, has_pen, lengths m (p,)."""

    y: np.ndarray
    yy: np.ndarray
    pad: np.ndarray
    pen: np.ndarray
    has_pen: bool
    m: np.ndarray


def _part(arrays: tuple | None, a: int, b: int | None) -> tuple | None:
    """Each array of ``arrays`` cut to [a:b] (None stays None)."""
    return None if arrays is None else tuple(x[a:b] for x in arrays)


class SpringBank:
    """SPRING state for many patterns over one stream.

    Parameters
    ----------
    dim : feature dimension D
    capacity : initial number of pattern slots (grows by doubling)
    exact_cost : compute |y - x| with numpy's einsum (another summation order)
    cells : initial number of cell slots (default 32 per pattern slot; the
        total length of the patterns to come saves regrowing)
    cell_dtype : float64 (default) or float32: how the pattern cells are
        stored; a float32 bank refuses pattern values float32 cannot hold
        exactly (an index's scaled poses are float32: nothing is rounded)
    reserve : cell slots allocated up front beyond ``cells``: what a bank is
        expected to hold, so that it does not regrow (copy every cell array)
        in the middle of a stream. Where compactions happen (hence the cell
        order and every bit) still follows ``cells``, as without it.

    Storage. Every pattern's cells lie back to back in one flat array of
    cells (no padding to the longest pattern: a bank of 8 s and 1 s patterns
    does not pay 8 s for each); the per-pattern values (threshold, candidate
    match) are in slot order, the order of ``keys``. A removed pattern's
    cells stay dead in place until they outnumber the live ones, then the
    cells are compacted.
    """

    def __init__(
        self,
        dim: int,
        capacity: int = 16,
        exact_cost: bool = False,
        cells: int | None = None,
        cell_dtype: type | np.dtype = np.float64,
        reserve: int = 0,
    ):
        if dim < 1:
            raise SpringError(f"feature dimension must be >= 1, got {dim}")
        self.cell_dtype = np.dtype(cell_dtype)
        if self.cell_dtype not in (np.float32, np.float64):
            raise SpringError(f"cell_dtype must be float32 or float64, got {self.cell_dtype}")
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
        ncell = max(int(cells), 1) if cells else cap * 32
        self._alloc_cells(max(ncell, int(reserve)))
        self._vcap = ncell  # the layout follows ``cells`` alone: ``reserve`` changes no bit
        #: True: ticks leave dead cells in place; ``housekeeping`` drops them (the same reports either way)
        self.defer_squeeze = False

    # ------------------------------------------------------------------ storage
    _SQUEEZE_MIN = 64  # dead cells before a tick squeezes them out (and at least a third of the cells)
    _CELL = {  # per cell: dtype, fill of a free cell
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
        # column-major: a tick reads the cells a column at a time; each row 16 values longer than the
        # capacity, so that the D rows (read side by side) are not a power of two apart in memory, which
        # maps them onto the same cache sets (a tick 2x slower at capacity 16384)
        yt = np.zeros((self.dim, cap + 16), dtype=self.cell_dtype)
        if n:
            yt[:, :n] = self._yt[:, :n]
        self._yt = yt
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
        kern = spring_kernel.get()
        if kern is not None:  # one compiled pass (numpy's fancy indexing of the (D, N) cells took ~1 ms at 300k)
            kern.keep_cells(np.ascontiguousarray(cells, dtype=np.int64), self._n, self._yt, self._d, self._s,
                            self._len, self._cpen, self._first, self._dead, self._cslot)  # fmt: skip
            return
        k = len(cells)
        self._yt[:, :k] = self._yt[:, cells]  # fancy indexing copies first
        self._yt[:, k : self._n] = 0.0
        for name in self._CELL:
            arr = getattr(self, name)
            arr[:k] = arr[cells]
            arr[k : self._n] = self._CELL[name][1]

    def _wants_squeeze(self) -> bool:
        """Enough dead cells (``_SQUEEZE_MIN``, and a third of the cells) to drop them."""
        return self._n_dead >= self._SQUEEZE_MIN and 3 * self._n_dead > self._n

    def housekeeping(self) -> bool:
        """The squeeze a tick would have made (dead cells dropped, no bit changes), made now: what a
        caller with ``defer_squeeze`` runs off its hot path (after publishing a batch's reports).
        Returns whether cells were dropped (none while a dead cell carries a step penalty).
        Ticks in between pay for the dead cells' costs only."""
        if not self._keys or not self._wants_squeeze():
            return False
        return self._squeeze()

    def _squeeze(self) -> bool:
        """Drop the dead cells, the live ones keeping their order: a tick then
        costs the live cells only. Only when every dead cell's penalty is 0:
        a dead cell adds exactly 0 to the scan's running sum and cannot lower
        its minimum at the next pattern's first cell (see ``_advance_numpy``),
        so every d, s, L comes out bit for bit as with the dead cells there.
        Returns whether it dropped them."""
        n = self._n
        dead = self._dead[:n]
        if self._cpen[:n][dead].any():
            return False
        live = ~dead
        keep = np.flatnonzero(live)
        self._keep_cells(keep)
        p = len(self._keys)
        self._start[:p] = (np.cumsum(live) - 1)[self._start[:p]]
        self._n, self._n_dead = len(keep), 0
        self._grid_cache = None
        return True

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
    def _y(self) -> np.ndarray:
        """The cells as rows, (capacity + 16, D): a transposed view of the column-major ``_yt``."""
        return self._yt.T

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
        return self._yt[:, a : a + int(self._m[r])].T.astype(np.float64)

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
        self._check_fits(key, y)
        eps = float(eps)
        if math.isnan(eps):  # a negative eps is allowed: the pattern never reports
            raise SpringError(f"pattern {key!r}: eps is NaN")
        penalty = float(penalty)
        if not penalty >= 0 or math.isinf(penalty):
            raise SpringError(f"pattern {key!r}: penalty must be finite and >= 0, got {penalty}")
        self._append(key, y, eps, penalty)

    def add_patterns(
        self,
        keys: list[Hashable],
        ys: np.ndarray,
        lengths: np.ndarray,
        eps: np.ndarray,
        penalty: np.ndarray | None = None,
    ) -> None:
        """Add many patterns at once: ``keys`` (q,), their cells back to back in
        ``ys`` (sum(lengths), D; float32 is stored widened, as ``add_pattern``
        widens it), ``lengths`` (q,) m each, ``eps`` and ``penalty`` (q,) as
        ``add_pattern`` takes them. The bank ends up exactly as
        after ``add_pattern`` of each in turn (the same cell layout, hence the
        same bits), without a Python call per pattern."""
        keys = list(keys)
        q = len(keys)
        m = np.asarray(lengths, dtype=np.int64).reshape(-1)
        y = np.asarray(ys)
        if y.dtype not in (np.float32, np.float64):  # float32 (an index's scaled poses) is widened as it is stored
            y = y.astype(np.float64)
        if m.size != q:
            raise SpringError(f"add_patterns: {q} keys but {m.size} lengths")
        if not q:
            return
        if len(set(keys)) != q or any(k in self._slot for k in keys):
            dup = next(k for i, k in enumerate(keys) if k in self._slot or k in keys[:i])
            raise SpringError(f"pattern {dup!r} is already in the bank")
        if (m < 1).any() or y.ndim != 2 or y.shape != (int(m.sum()), self.dim):
            raise SpringError(f"add_patterns: expected cells of shape ({int(m.sum())}, {self.dim}), got {y.shape}")
        self._check_fits(keys[0] if q == 1 else "add_patterns", y)
        if not np.isfinite(y).all():
            raise SpringError("add_patterns: patterns contain NaN or inf")
        eps = np.asarray(eps, dtype=np.float64).reshape(-1)
        pen = np.zeros(q) if penalty is None else np.asarray(penalty, dtype=np.float64).reshape(-1)
        if eps.size != q or pen.size != q:
            raise SpringError(f"add_patterns: {q} keys need {q} eps and penalties")
        if np.isnan(eps).any():
            raise SpringError("add_patterns: an eps is NaN")
        if not ((pen >= 0) & np.isfinite(pen)).all():
            raise SpringError("add_patterns: penalties must be finite and >= 0")
        self._append_block(keys, y, m, eps, pen)

    def _check_fits(self, key: Hashable, y: np.ndarray) -> None:
        """A float32 bank stores only values float32 holds exactly (the costs must not change)."""
        if self.cell_dtype == np.float32 and y.dtype != np.float32 and not np.array_equal(y.astype(np.float32), y):
            raise SpringError(f"pattern {key!r}: values not exact in float32 (this bank stores float32 cells)")

    def _append_block(
        self,
        keys: list[Hashable],
        y: np.ndarray,
        m: np.ndarray,
        eps: np.ndarray,
        pen: np.ndarray,
        cells: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
        slots: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """``_append`` of each pattern in turn, in (at most) two block copies:
        ``_append`` compacts at most once in a row of appends (nothing dies in
        between), and where it would is found on the counts alone. ``cells``:
        the patterns' (d, s, L) per cell, ``slots``: their (d_min, t_s, t_e,
        L_min) (adopting caught-up state); default a fresh column."""
        vn, vcap, vdead = self._vn, self._vcap, self._vdead
        cut = len(keys)  # patterns appended before the compaction (all: none)
        for r, mr in enumerate(m.tolist()):
            if vn + mr > vcap:
                if vdead > max(256, vn - vdead):
                    cut, vn, vdead = r, vn - vdead, 0
                if vn + mr > vcap:
                    vcap = max(2 * vcap, vn + mr)
            vn += mr
        c_cut = int(m[:cut].sum())
        self._write_block(keys[:cut], y[:c_cut], m[:cut], eps[:cut], pen[:cut], _part(cells, 0, c_cut),
                          _part(slots, 0, cut))  # fmt: skip
        if cut < len(keys):
            self._compact()
            self._write_block(keys[cut:], y[c_cut:], m[cut:], eps[cut:], pen[cut:], _part(cells, c_cut, None),
                              _part(slots, cut, None))  # fmt: skip
        self._vcap = vcap

    def _write_block(self, keys, y, m, eps, pen, cells, slots) -> None:
        """Lay out patterns after the cells in use (no compaction: ``_append_block`` decides)."""
        q = len(keys)
        if not q:
            return
        p, a = len(self._keys), self._n
        total = int(m.sum())
        b = a + total
        if p + q > len(self._m):
            self._alloc_slots(max(2 * len(self._m), p + q))
        if b > len(self._d):
            self._alloc_cells(max(2 * len(self._d), b))
        start = a + np.cumsum(m) - m
        self._yt[:, a:b] = y.T
        if cells is None:
            self._d[a:b] = np.inf
            self._s[a:b] = 0
            self._len[a:b] = 0
        else:
            self._d[a:b], self._s[a:b], self._len[a:b] = cells
        self._cpen[a:b] = np.repeat(pen, m)
        self._first[a:b] = False
        self._first[start] = True
        self._dead[a:b] = False
        self._cslot[a:b] = np.repeat(np.arange(p, p + q), m)
        self._n = b
        self._vn += total
        self._start[p : p + q] = start
        self._m[p : p + q] = m
        self._eps[p : p + q] = eps
        self._pen[p : p + q] = pen
        if slots is None:
            self._dmin[p : p + q] = np.inf
            self._ts[p : p + q] = self._te[p : p + q] = self._lmin[p : p + q] = 0
        else:
            self._dmin[p : p + q], self._ts[p : p + q], self._te[p : p + q], self._lmin[p : p + q] = slots
        self._keys.extend(keys)
        self._slot.update((key, p + r) for r, key in enumerate(keys))
        self._grid_cache = None

    def _append(self, key: Hashable, y: np.ndarray, eps: float, penalty: float) -> int:
        """Add a checked pattern; returns its slot."""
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
        self._yt[:, a:b] = y.T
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

    def remove_patterns(self, keys: Iterable[Hashable]) -> None:
        """``remove_pattern`` of each of ``keys`` in turn (pending candidates
        discarded), with the same resulting slot order, in a few array
        operations instead of a Python call each."""
        keys = list(keys)
        if not keys:
            return
        rows = [self._index(k) for k in keys]
        if len(set(rows)) != len(rows):
            dup = next(k for i, k in enumerate(keys) if k in keys[:i])
            raise SpringError(f"no pattern {dup!r} in the bank")  # as the second remove_pattern would say
        ra = np.asarray(rows, dtype=np.int64)
        kern = spring_kernel.get()
        if kern is not None:  # one compiled pass over their cells
            kern.set_cells(ra, self._start, self._m, np.full(ra.size, -1, dtype=np.int64), self._dead, self._first,
                           self._d, self._cslot)  # fmt: skip
        else:
            cells = self._cells(ra)
            self._dead[cells] = True
            self._first[cells] = True
            self._d[cells] = np.inf
            self._cslot[cells] = -1
        gone = int(self._m[ra].sum())
        self._n_dead += gone
        self._vdead += gone
        # the swap-removes on slot numbers alone: perm[r] = the old slot now at r
        perm = list(range(len(self._keys)))
        where: dict[int, int] = {}  # old slot -> where it is now, for the moved ones only
        for r0 in rows:
            r, last = where.pop(r0, r0), len(perm) - 1
            moved = perm.pop()
            if r != last:
                perm[r] = moved
                where[moved] = r
        old_keys = self._keys
        self._keys = [old_keys[r] for r in perm]
        for k in keys:
            del self._slot[k]
        if not self._keys:
            self._n = self._n_dead = self._vn = self._vdead = 0
            self._grid_cache = None
            return
        pa = np.asarray(perm, dtype=np.int64)
        changed = np.flatnonzero(pa != np.arange(len(perm)))
        if changed.size:
            for name in self._SLOT:
                arr = getattr(self, name)
                arr[changed] = arr[pa[changed]]
            for r in changed.tolist():
                self._slot[self._keys[r]] = r
            if kern is not None:
                kern.set_cells(changed, self._start, self._m, changed, self._dead, self._first, self._d, self._cslot)
            else:
                self._cslot[self._cells(changed)] = np.repeat(changed, self._m[changed])
        self._grid_cache = None

    def adopt(self, other: SpringBank) -> None:
        """Move every pattern of ``other`` (with its full SPRING state) into
        this bank. Both must have stepped the same last tick (or ``other``
        none at all): used to add patterns that were caught up on history."""
        if other.dim != self.dim:
            raise SpringError(f"cannot adopt a bank of dimension {other.dim} into {self.dim}")
        if other.cell_dtype != self.cell_dtype:
            raise SpringError(f"cannot adopt a bank of {other.cell_dtype} cells into one of {self.cell_dtype}")
        if other._t_last is not None and other._t_last != self._t_last:
            raise SpringError(f"cannot adopt a bank at tick {other._t_last} into one at tick {self._t_last}")
        for key in other._keys:
            if key in self._slot:
                raise SpringError(f"pattern {key!r} is already in the bank")
        q, n = len(other._keys), other._n
        m = other._m[:q]
        if not other._n_dead and np.array_equal(other._start[:q], np.cumsum(m) - m):
            # other's cells in slot order: the pattern-by-pattern append (which may compact this bank
            # once) as at most two block copies
            self._append_block(list(other._keys), other._yt[:, :n].T, m.copy(), other._eps[:q].copy(),
                               other._pen[:q].copy(), (other._d[:n], other._s[:n], other._len[:n]),
                               (other._dmin[:q], other._ts[:q], other._te[:q], other._lmin[:q]))  # fmt: skip
            return
        self._adopt_each(other)

    def _adopt_each(self, other: SpringBank) -> None:
        """``adopt`` pattern by pattern (each may grow or compact this bank)."""
        for r, key in enumerate(other._keys):
            a, m = int(other._start[r]), int(other._m[r])
            cells = slice(a, a + m)
            n = self._append(key, other._yt[:, cells].T, float(other._eps[r]), float(other._pen[r]))
            b = int(self._start[n])
            self._d[b : b + m] = other._d[cells]
            self._s[b : b + m] = other._s[cells]
            self._len[b : b + m] = other._len[cells]
            for name in ("_dmin", "_ts", "_te", "_lmin"):
                getattr(self, name)[n] = getattr(other, name)[r]

    # ------------------------------------------------------------------ stepping
    def _costs(self, x: np.ndarray, c0: int = 0, n: int | None = None) -> np.ndarray:
        """(N,) Euclidean distance of ``x`` (D,) float64 to every cell in use (dead cells 0); cells c0..n-1
        only when given (each cell's arithmetic is its own: a block gets the same values)."""
        n = self._n if n is None else n
        if self.exact_cost:
            y = self._yt[:, c0:n].T
            c = np.sqrt(np.einsum("nd,nd->n", y - x, y - x))
        else:
            c = self._costs_block(x[None, :], c0, n)[0]
        if self._n_dead:
            c[self._dead[c0:n]] = 0.0
        return c

    def _costs_block(self, xs: np.ndarray, c0: int, n: int) -> np.ndarray:
        """(T, n - c0) local costs of frames ``xs`` (T, D) to cells c0..n-1, the operations of the
        compiled ``costs``: the squared differences, float64, summed over D in order k = 0..D-1
        (a loop, not ``np.add.reduce``: that sums pairwise when its axis ends up innermost, e.g. N = 1)."""
        e = np.subtract(self._yt[None, :, c0:n], xs[:, :, None], dtype=np.float64)  # (T, D, N)
        np.multiply(e, e, out=e)
        c = e[:, 0].copy()
        for k in range(1, self.dim):
            c += e[:, k]
        return np.sqrt(c, out=c)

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
        return self._step(x, t)

    def _step(self, x: np.ndarray, t: int) -> list[Match]:
        """``step`` of a checked frame (float64 (D,), finite, t after the last tick)."""
        self._t_last = t
        if not self._keys:
            return []
        if not self.defer_squeeze and self._wants_squeeze():
            self._squeeze()  # a third of the cells are dead: drop them (no bit changes)
        k = spring_kernel.get()
        if k is not None:
            if self.exact_cost:
                return self._kernel_matches(k.advance(self._costs(x), t, *self._kernel_args()))
            # the kernel computes SpringBank._costs itself (the same operations), then advances
            return self._kernel_matches(k.step(x, self._yt, t, *self._kernel_args()))
        return self._advance_numpy(self._costs(x), t)

    def _kernel_args(self, c0: int = 0, n: int | None = None, p0: int = 0, p: int | None = None) -> tuple:
        """The bank's state as the compiled kernel takes it (full arrays, changed in place): cells
        c0..n-1 and patterns p0..p-1 (default all in use)."""
        n = self._n if n is None else n
        p = len(self._keys) if p is None else p
        return (c0, n, p0, p, self._first, self._dead, self._cpen, self._d, self._s, self._len,
                self._start, self._m, self._eps, self._dmin, self._ts, self._te, self._lmin)  # fmt: skip

    def _kernel_matches(self, out: np.ndarray) -> list[Match]:
        """The compiled kernel's reports (6, R) as Matches."""
        if not out.shape[1]:
            return []
        keys, m = self._keys, self._m
        return [Match(keys[int(r)], d, int(a), int(b), int(m[int(r)]), int(ln)) for r, d, a, b, ln, _ in out.T.tolist()]

    def _advance_numpy(
        self, c: np.ndarray, t: int, c0: int = 0, n: int | None = None, p0: int = 0, p: int | None = None
    ) -> list[Match]:
        """One tick over the flat cells with local costs ``c`` (N,), in numpy: the
        reference the compiled kernel (``index._spring_jit``) follows op for op.
        Only cells c0..n-1 (``c`` theirs) and patterns p0..p-1 when given: a block
        of patterns stepped as a bank holding only them would step them."""
        n = self._n if n is None else n
        p = len(self._keys) if p is None else p
        starts = self._start[p0:p] - c0  # each pattern's first cell, in the block
        dp, sp, lp, pen = self._d[c0:n], self._s[c0:n], self._len[c0:n], self._cpen[c0:n]
        n -= c0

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
            d[self._dead[c0 : c0 + n]] = np.inf

        reports: list[Match] = []
        dmin, eps = self._dmin[p0:p], self._eps[p0:p]
        m_all, te_all = self._m[p0:p], self._te[p0:p]
        pend = np.flatnonzero(np.isfinite(dmin) & (dmin <= eps))  # holds a candidate
        if pend.size:
            cells = self._cells(pend + p0) - c0
            owner = np.repeat(np.arange(pend.size), m_all[pend])
            beat = (d[cells] < dmin[pend][owner]) & (s[cells] <= te_all[pend][owner])
            done = np.bincount(owner[beat], minlength=pend.size) == 0
            for k in np.flatnonzero(done):
                r = int(pend[k])
                reports.append(self._pending_at(p0 + r))
                a0, m = int(starts[r]), int(m_all[r])
                seg = slice(a0, a0 + m)
                d[seg][s[seg] <= te_all[r]] = np.inf
                dmin[r] = np.inf

        last = starts + m_all - 1
        d_end = d[last]
        cand = np.flatnonzero((d_end <= eps) & (d_end < dmin))
        if cand.size:
            dmin[cand] = d_end[cand]
            self._ts[p0 + cand] = s[last[cand]]
            self._te[p0 + cand] = t
            self._lmin[p0 + cand] = ln[last[cand]]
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
        if self._keys:  # the local costs of a chunk of frames as one matrix product (the cells do not change)
            out = self._replay(xs, np.asarray(ts, dtype=np.int64), 0, self._n, 0, len(self._keys))
        self._t_last = ts[-1]
        return out

    def add_caught_up(
        self,
        keys: list[Hashable],
        ys: np.ndarray,
        lengths: np.ndarray,
        eps: np.ndarray,
        penalty: np.ndarray | None,
        xs: np.ndarray,
        ts: np.ndarray,
        joins: np.ndarray,
    ) -> list[Match]:
        """Add patterns (as ``add_patterns``) caught up on past frames ``xs``
        (T, D) at ticks ``ts`` (T,), increasing, none after the bank's last
        tick: pattern j takes part from frame ``joins[j]`` on (``joins``
        ascending; T: it joins after them), the bank's other patterns not at
        all. Returns the reports of the replay, in order. The same as filling
        a fresh bank (``add_pattern`` each at its join, ``run`` in between)
        and ``adopt``-ing it, bit for bit (the scan over the new cells starts
        at their first, as in a bank of their own), without building it."""
        keys = list(keys)
        xs = np.asarray(xs, dtype=np.float64)
        if not xs.size:  # no frames (any shape): (0, D), the one layout the compiled replay takes
            xs = xs.reshape(0, self.dim)
        ts = np.asarray(ts, dtype=np.int64).reshape(-1)
        joins = np.asarray(joins, dtype=np.int64).reshape(-1)
        q = len(keys)
        if joins.size != q or (q and ((np.diff(joins) < 0).any() or joins[0] < 0 or joins[-1] > len(xs))):
            raise SpringError(f"add_caught_up: need {q} ascending joins within the {len(xs)} frames")
        if len(xs) and (xs.ndim != 2 or xs.shape[1] != self.dim or len(ts) != len(xs)):
            raise SpringError(f"add_caught_up: expected frames ({len(ts)}, {self.dim}), got {xs.shape}")
        if len(xs) and not np.isfinite(xs).all():
            raise SpringError("add_caught_up: frames contain NaN or inf")
        if len(ts) and ((np.diff(ts) <= 0).any() or (self._t_last is not None and ts[-1] > self._t_last)):
            raise SpringError(f"add_caught_up: ticks must increase and end by the bank's last tick {self._t_last}")
        p0 = len(self._keys)
        self.add_patterns(keys, ys, lengths, eps, penalty)
        return self._catch_up(p0, xs, ts, joins)

    def _add_caught_up(
        self,
        keys: list[Hashable],
        ys: np.ndarray,
        lengths: np.ndarray,
        eps: np.ndarray,
        penalty: np.ndarray,
        xs: np.ndarray,
        ts: np.ndarray,
        joins: np.ndarray,
    ) -> list[Match]:
        """``add_caught_up`` of arguments known good, unchecked (a matcher's catch-up each frame, where
        the ~20 checks cost as much as the replay): ``keys`` new and distinct, ``ys`` float32 or float64
        finite (sum(lengths), D) values this bank holds exactly, ``lengths`` int64 >= 1, ``eps`` and
        ``penalty`` (q,) float64 (eps not NaN, penalty finite >= 0), ``xs`` float64 finite (T, D),
        ``ts`` int64 increasing up to the last tick, ``joins`` int64 ascending in 0..T."""
        p0 = len(self._keys)
        if not keys:
            return []
        self._append_block(list(keys), ys, lengths, eps, penalty)
        return self._catch_up(p0, xs, ts, joins)

    def _catch_up(self, p0: int, xs: np.ndarray, ts: np.ndarray, joins: np.ndarray) -> list[Match]:
        """The replay of ``add_caught_up``: the patterns from slot ``p0`` on, just added, over ``xs``."""
        q = len(self._keys) - p0
        if not q:
            return []
        c0 = int(self._start[p0])  # after any compaction: the new cells are the last ones, in order
        ends = c0 + np.cumsum(self._m[p0 : p0 + q])
        k = spring_kernel.get()
        if k is not None and not self.exact_cost:  # every join group in one compiled call
            args = self._kernel_args(c0, 0, p0, 0)
            xs, ts = np.ascontiguousarray(xs, dtype=np.float64), np.ascontiguousarray(ts, dtype=np.int64)
            joins = np.ascontiguousarray(joins, dtype=np.int64)
            return self._kernel_matches(k.run_joins(xs, self._yt, ts, joins, ends, c0, p0, *args[4:]))
        out: list[Match] = []
        jl = joins.tolist()
        for g in range(q):
            a, b = jl[g], jl[g + 1] if g + 1 < q else len(xs)
            if b > a:  # patterns 0..g are in: replay the frames until the next one joins
                out += self._replay(xs[a:b], ts[a:b], c0, int(ends[g]), p0, p0 + g + 1)
        return out

    def _replay(self, xs: np.ndarray, ts: np.ndarray, c0: int, n: int, p0: int, p: int) -> list[Match]:
        """``run`` over checked frames for cells c0..n-1 and patterns p0..p-1 only (``_t_last`` untouched)."""
        k = spring_kernel.get()
        if k is not None and not self.exact_cost:  # the costs inside the kernel, frame after frame
            xs, ts = np.ascontiguousarray(xs), np.ascontiguousarray(ts)  # one compiled signature
            return self._kernel_matches(k.run(xs, self._yt, ts, *self._kernel_args(c0, n, p0, p)))
        out: list[Match] = []
        chunk = max(1, (1 << 20) // max((n - c0) * self.dim, 1))  # the (T, D, N) squares of a chunk: <= 8 MB
        for a in range(0, len(xs), chunk):
            xc = xs[a : a + chunk]
            tc = ts[a : a + chunk]
            if self.exact_cost:
                cs = np.array([self._costs(x, c0, n) for x in xc])
                if k is not None:
                    out.extend(self._kernel_matches(k.run_costs(cs, tc, *self._kernel_args(c0, n, p0, p))))
                    continue
            else:
                cs = self._costs_block(xc, c0, n)
                if self._n_dead:
                    cs[:, self._dead[c0:n]] = 0.0
            for c, t in zip(cs, tc.tolist()):
                out.extend(self._advance_numpy(c, t, c0, n, p0, p))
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
        return self.best_ends_many([xs], group)[0]

    def best_ends_many(self, xss: Sequence[np.ndarray], group: int = 64) -> np.ndarray:
        """(Q, P) ``best_ends`` of each of the Q frame arrays ``xss`` (each (T_q, D)): the same
        numbers, each group's cells gathered once for all Q (a calibration scores one bank
        against many queries)."""
        xss = [np.asarray(xs, dtype=np.float64) for xs in xss]
        for xs in xss:
            if xs.ndim != 2 or xs.shape[1] != self.dim:
                raise SpringError(f"expected frames of shape (T, {self.dim}), got {xs.shape}")
            if not np.isfinite(xs).all():
                raise SpringError("frames contain NaN or inf")
        p = len(self._keys)
        best = np.empty((len(xss), p))
        if p == 0:
            return best
        order = np.argsort(self._m[:p], kind="stable")  # similar lengths together: little padding
        kern = _calibration_kernel()
        for g in range(0, p, group):
            rows = order[g : g + group]
            group_cells = self._best_ends_cells(rows)
            for q, xs in enumerate(xss):
                best[q, rows] = self._best_ends_rows(group_cells, xs, kern)
        return best

    def _best_ends_cells(self, rows: np.ndarray) -> _EndsGroup:
        """What ``_best_ends_rows`` needs of slots ``rows``, the same for every query: their cells
        (p * w, D) float64 C-ordered (0 where padded, w their longest length), |y|^2, the padding,
        the penalties and lengths."""
        p, w = len(rows), int(self._m[rows].max())
        ar = np.arange(w)
        pad = ar[None, :] >= self._m[rows, None]
        cell = self._start[rows, None] + np.minimum(ar[None, :], self._m[rows, None] - 1)
        # (p, w, D) C-ordered float64, as the rows were before the cells went column-major: the same BLAS call
        y = np.ascontiguousarray(np.moveaxis(self._yt[:, cell], 0, -1), dtype=np.float64)
        y[pad] = 0.0
        y = y.reshape(p * w, self.dim)
        # |y|^2 per cell (0 where padded) from these contiguous float64 rows: computed here, the one
        # place that expands with it, instead of kept per cell by every add on the live path
        yy = np.einsum("ij,ij->i", y, y)
        pen = np.ascontiguousarray(self._pen[rows], dtype=np.float64)
        return _EndsGroup(y, yy, pad, pen, bool(pen.any()), self._m[rows])

    def _best_ends_rows(self, g: _EndsGroup, xs: np.ndarray, kern: Any) -> np.ndarray:
        """``best_ends`` for the slots of ``g`` (``_best_ends_cells``), over their longest length."""
        p, w = g.pad.shape
        d = np.full((p, w), np.inf)
        best = np.full(p, np.inf)
        chunk = max(1, (1 << 22) // (p * w))  # local costs of many frames at once: one matrix product
        for t0 in range(0, len(xs), chunk):
            xc = xs[t0 : t0 + chunk]
            gram = xc @ g.y.T
            xx = np.einsum("td,td->t", xc, xc)
            if kern is not None:  # the local costs and the recurrence in one pass, numpy's operations: the same bits
                kern.best_ends(gram, g.yy, xx, g.pen, g.has_pen, g.m, w, d, best)
            else:
                d = self._best_ends_numpy(g, gram, xx, d, best)
        return best

    @staticmethod
    def _best_ends_numpy(
        g: _EndsGroup, gram: np.ndarray, xx: np.ndarray, d: np.ndarray, best: np.ndarray
    ) -> np.ndarray:
        """The numpy recurrence of one chunk of frames (the compiled kernel's reference): lowers
        ``best`` in place and returns the state d after the chunk."""
        p, w = g.pad.shape
        pen = g.pen[:, None]
        last = g.m - 1
        ar_p = np.arange(p)
        a = np.empty((p, w))
        c2 = g.yy[None, :] - 2.0 * gram + xx[:, None]
        cs = np.sqrt(np.maximum(c2, 0.0)).reshape(len(xx), p, w)
        cs[:, g.pad] = 0.0
        for c in cs:
            a[:, 0] = 0.0
            if w > 1:
                np.minimum(d[:, 1:] + pen, d[:, :-1], out=a[:, 1:])
            s_cum = np.cumsum(c + pen if g.has_pen else c, axis=1)
            a[:, 1:] -= s_cum[:, :-1]
            d = s_cum + np.minimum.accumulate(a, axis=1) - pen
            d[g.pad] = np.inf
            np.minimum(best, d[ar_p, last], out=best)
        return d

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

    def path_cells(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The live cells holding a path (finite d) at the last tick, flat in
        cell order: d, s, the cell's slot and its position i (0-based) in the
        pattern, each (K,): ``cell_state`` without the cells at inf."""
        n = self._n
        idx = np.flatnonzero(np.isfinite(self._d[:n]))
        slot = self._cslot[idx]
        if (slot < 0).any():  # dead cells are inf; never let one through
            idx, slot = idx[slot >= 0], slot[slot >= 0]
        return self._d[idx], self._s[idx], slot, idx - self._start[slot]

    def path_scores(self, frac: float, per_cell: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The live paths at least ``frac`` of their pattern in: per live cell i (0-based) holding a
        path (finite d) with ``i + 1 >= frac * m``, ``d / ((i + 1) * per_cell[slot])`` and its start
        tick, each (K,), cell order; ``per_cell`` (P,) a divisor per cell of each slot's pattern (the
        matcher's: normalized like a match over the cells covered so far). What ``path_cells`` gives,
        reduced in one compiled pass with the kernel loaded."""
        p = len(self._keys)
        per_cell = np.ascontiguousarray(per_cell, dtype=np.float64)
        if per_cell.shape != (p,):
            raise SpringError(f"path_scores: expected {p} divisors, got shape {per_cell.shape}")
        k = spring_kernel.get()
        if k is not None:
            return k.path_scores(self._n, self._d, self._s, self._cslot, self._start, self._m, per_cell, float(frac))
        d, s, slot, pos = self.path_cells()
        cells = pos + 1
        ok = cells >= frac * self._m[slot]
        return d[ok] / (cells[ok] * per_cell[slot[ok]]), s[ok]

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
