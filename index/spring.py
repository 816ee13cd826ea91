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
    """

    def __init__(self, dim: int, capacity: int = 16, exact_cost: bool = False):
        if dim < 1:
            raise SpringError(f"feature dimension must be >= 1, got {dim}")
        self.dim = int(dim)
        self.exact_cost = bool(exact_cost)
        self._keys: list[Hashable] = []
        self._slot: dict[Hashable, int] = {}
        self._t_last: int | None = None
        self._alloc(max(int(capacity), 1), 1)

    # ------------------------------------------------------------------ storage
    def _alloc(self, cap: int, width: int) -> None:
        """(Re)allocate every per-slot array to ``cap`` slots x ``width`` cells,
        keeping the first len(keys) slots."""
        n = len(self._keys)
        old = getattr(self, "_y", None)
        y = np.zeros((cap, width, self.dim))
        yy = np.zeros((cap, width))
        pad = np.ones((cap, width), dtype=bool)
        d = np.full((cap, width), np.inf)
        s = np.zeros((cap, width), dtype=np.int64)
        ln = np.zeros((cap, width), dtype=np.int64)
        if old is not None and n:
            w = self._y.shape[1]
            y[:n, :w] = self._y[:n]
            yy[:n, :w] = self._yy[:n]
            pad[:n, :w] = self._pad[:n]
            d[:n, :w] = self._d[:n]
            s[:n, :w] = self._s[:n]
            ln[:n, :w] = self._len[:n]
        self._y, self._yy, self._pad, self._d, self._s, self._len = y, yy, pad, d, s, ln
        per_slot = {
            "_m": (np.int64, 0),
            "_eps": (np.float64, 0.0),
            "_pen": (np.float64, 0.0),
            "_dmin": (np.float64, np.inf),
            "_ts": (np.int64, 0),
            "_te": (np.int64, 0),
            "_lmin": (np.int64, 0),
        }
        for name, (dtype, fill) in per_slot.items():
            arr = np.full(cap, fill, dtype=dtype)
            if old is not None and n:
                arr[:n] = getattr(self, name)[:n]
            setattr(self, name, arr)
        self._ar = np.arange(width)

    @property
    def keys(self) -> list[Hashable]:
        """Pattern keys in slot order (the order of every per-pattern array)."""
        return list(self._keys)

    @property
    def n_patterns(self) -> int:
        return len(self._keys)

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
        m = y.shape[0]
        n = len(self._keys)
        cap, width = self._y.shape[:2]
        if n == cap or m > width:
            self._alloc(cap * 2 if n == cap else cap, max(width, m))
        self._y[n] = 0.0
        self._y[n, :m] = y
        self._yy[n] = 0.0
        self._yy[n, :m] = np.einsum("ij,ij->i", y, y)
        self._pad[n] = True
        self._pad[n, :m] = False
        self._d[n] = np.inf
        self._s[n] = 0
        self._len[n] = 0
        self._m[n] = m
        self._eps[n] = eps
        self._pen[n] = penalty
        self._dmin[n] = np.inf
        self._ts[n] = self._te[n] = self._lmin[n] = 0
        self._keys.append(key)
        self._slot[key] = n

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
        last = len(self._keys) - 1
        if r != last:  # swap-remove keeps live slots contiguous
            for name in ("_y", "_yy", "_pad", "_d", "_s", "_len", "_m", "_eps", "_pen", "_dmin", "_ts", "_te", "_lmin"):
                arr = getattr(self, name)
                arr[r] = arr[last]
            moved = self._keys[last]
            self._keys[r] = moved
            self._slot[moved] = r
        self._keys.pop()
        del self._slot[key]
        return out

    def adopt(self, other: SpringBank) -> None:
        """Move every pattern of ``other`` (with its full SPRING state) into
        this bank. Both must have stepped the same last tick (or ``other``
        none at all): used to add patterns that were caught up on history."""
        if other.dim != self.dim:
            raise SpringError(f"cannot adopt a bank of dimension {other.dim} into {self.dim}")
        if other._t_last is not None and other._t_last != self._t_last:
            raise SpringError(f"cannot adopt a bank at tick {other._t_last} into one at tick {self._t_last}")
        for r, key in enumerate(other._keys):
            m = int(other._m[r])
            self.add_pattern(key, other._y[r, :m], float(other._eps[r]), float(other._pen[r]))
            n = self._slot[key]
            self._d[n, :m] = other._d[r, :m]
            self._s[n, :m] = other._s[r, :m]
            self._len[n, :m] = other._len[r, :m]
            for name in ("_dmin", "_ts", "_te", "_lmin"):
                getattr(self, name)[n] = getattr(other, name)[r]

    # ------------------------------------------------------------------ stepping
    def local_costs(self, x: np.ndarray) -> np.ndarray:
        """(P, M) Euclidean distances from ``x`` (D,) to every pattern cell
        (padding cells 0)."""
        p = len(self._keys)
        y = self._y[:p]
        if self.exact_cost:
            c = np.sqrt(np.einsum("pmd,pmd->pm", y - x, y - x))
        else:
            # einsum, not BLAS: a matrix-vector product this small gains nothing
            # from BLAS threads and suffers badly from them on a busy machine
            c2 = self._yy[:p] - 2.0 * np.einsum("pmd,d->pm", y, x) + x @ x
            c = np.sqrt(np.maximum(c2, 0.0))
        c[self._pad[:p]] = 0.0
        return c

    def step(self, x: np.ndarray, t: int) -> list[Match]:
        """Advance every pattern by the stream frame ``x`` (D,) at tick ``t``
        (ticks strictly increasing, gaps allowed). Returns the reports of this
        tick, in slot order."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.dim,):
            raise SpringError(f"tick {t}: expected a feature vector of shape ({self.dim},), got {x.shape}")
        if not np.isfinite(x).all():
            raise SpringError(f"tick {t}: feature vector contains NaN or inf")
        t = int(t)
        if self._t_last is not None and t <= self._t_last:
            raise SpringError(f"tick {t} does not follow tick {self._t_last}")
        self._t_last = t
        p = len(self._keys)
        if p == 0:
            return []
        w = self._y.shape[1]
        c = self.local_costs(x)
        dp, sp, lp = self._d[:p], self._s[:p], self._len[:p]

        # a_i = min(d(t-1, i) + pen, d(t-1, i-1)), vertical wins ties; a_1 = star.
        pen = self._pen[:p, None]
        a = np.empty((p, w))
        a_s = np.empty((p, w), dtype=np.int64)
        a_l = np.empty((p, w), dtype=np.int64)
        a[:, 0], a_s[:, 0], a_l[:, 0] = 0.0, t, 0
        if w > 1:
            up = dp[:, 1:] + pen
            vert = up <= dp[:, :-1]
            a[:, 1:] = np.where(vert, up, dp[:, :-1])
            a_s[:, 1:] = np.where(vert, sp[:, 1:], sp[:, :-1])
            a_l[:, 1:] = np.where(vert, lp[:, 1:], lp[:, :-1])

        # With a horizontal penalty the scan runs on e = d + pen and costs
        # c + pen: e_i = (c_i + pen) + min(e_{i-1}, a_i); then d = e - pen.
        s_cum = np.cumsum(c + pen, axis=1) if self._pen[:p].any() else np.cumsum(c, axis=1)
        v = a.copy()
        v[:, 1:] -= s_cum[:, :-1]
        run = np.minimum.accumulate(v, axis=1)
        d = s_cum + run - pen
        lowered = np.ones((p, w), dtype=bool)
        lowered[:, 1:] = v[:, 1:] < run[:, :-1]
        j = np.maximum.accumulate(np.where(lowered, self._ar, 0), axis=1)
        s = np.take_along_axis(a_s, j, axis=1)
        ln = np.take_along_axis(a_l, j, axis=1) + (self._ar - j + 1)
        d[self._pad[:p]] = np.inf

        reports: list[Match] = []
        dmin, eps = self._dmin[:p], self._eps[:p]
        pend = np.flatnonzero(np.isfinite(dmin) & (dmin <= eps))  # holds a candidate
        if pend.size:
            te = self._te[pend]
            done = ((d[pend] >= dmin[pend, None]) | (s[pend] > te[:, None])).all(axis=1)
            for r in pend[done]:
                reports.append(self._pending_at(r))
                d[r, s[r] <= self._te[r]] = np.inf
                dmin[r] = np.inf

        ar_p = np.arange(p)
        last = self._m[:p] - 1
        d_end = d[ar_p, last]
        cand = np.flatnonzero((d_end <= eps) & (d_end < dmin))
        if cand.size:
            dmin[cand] = d_end[cand]
            self._ts[cand] = s[cand, last[cand]]
            self._te[cand] = t
            self._lmin[cand] = ln[cand, last[cand]]

        self._d[:p], self._s[:p], self._len[:p] = d, s, ln
        return reports

    def run(self, xs: np.ndarray, ts: Iterable[int] | None = None) -> list[Match]:
        """Step through frames ``xs`` (T, D) at ticks ``ts`` (default
        ``t_last + 1 ...``); returns all reports in order."""
        xs = np.asarray(xs, dtype=np.float64)
        if xs.ndim != 2:
            raise SpringError(f"expected frames of shape (T, {self.dim}), got {xs.shape}")
        if ts is None:
            t0 = 0 if self._t_last is None else self._t_last + 1
            ts = range(t0, t0 + len(xs))
        out: list[Match] = []
        for x, t in zip(xs, ts):
            out.extend(self.step(x, t))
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
        pad = self._pad[rows, :w]
        last = self._m[rows] - 1
        ar_p = np.arange(p)
        d = np.full((p, w), np.inf)
        a = np.empty((p, w))
        best = np.full(p, np.inf)
        y = self._y[rows, :w].reshape(p * w, self.dim)
        yy = self._yy[rows, :w].reshape(1, p * w)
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
        m = int(self._m[r])
        return self._d[r, :m].copy(), self._s[r, :m].copy(), self._len[r, :m].copy()

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Read-only views of the last column of every pattern: d, s, L, each
        (P, M) padded with d = inf, and the lengths m (P,). Slot order."""
        p = len(self._keys)
        views = (self._d[:p], self._s[:p], self._len[:p], self._m[:p])
        out = []
        for v in views:
            v = v.view()
            v.flags.writeable = False
            out.append(v)
        return tuple(out)

    def end_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(d(t, m), s(t, m), L(t, m)) per pattern, each (P,), slot order."""
        p = len(self._keys)
        last = self._m[:p] - 1
        ar = np.arange(p)
        return self._d[ar, last].copy(), self._s[ar, last].copy(), self._len[ar, last].copy()

    def pending_mask(self) -> np.ndarray:
        """(P,) bool: pattern holds a candidate not yet reported."""
        return np.isfinite(self._dmin[: len(self._keys)])

    def best_positions(self, min_path_length: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where in each pattern the stream is now.

        Returns ``(i, score, start)``, each (P,): the cell i (0-based) of the
        last column minimizing d(t, i) / L(t, i) among paths at least
        ``min_path_length`` cells long, that score (mean local cost along the
        path; inf when no such path) and the path's start tick."""
        p = len(self._keys)
        d, ln = self._d[:p], self._len[:p]
        with np.errstate(invalid="ignore", divide="ignore"):
            score = np.where(ln >= min_path_length, d / np.maximum(ln, 1), np.inf)
        i = np.argmin(score, axis=1) if p else np.zeros(0, dtype=np.int64)
        ar = np.arange(p)
        return i, score[ar, i], self._s[ar, i]
