"""Nearest-neighbour search over pose features: one small interface, several
structures, scipy.spatial style (arrays in, arrays out).

    searcher = build(features, "pca")          # features (N, D) scaled poses
    dist, idx = searcher.query(x, k)           # x (n, D) -> (n, k), (n, k)

``dist`` is float64 Euclidean distance in the features' units, ``idx`` int64
row numbers into ``features``, each row sorted nearest first; k is clamped to
N. A row can come back short only from a ``cover`` search with a ``bound``
(or faiss): padded with inf / -1, never with N. Every searcher has ``nbytes``
(memory it holds beyond the caller's array, roughly) and ``name``.

Methods (``METHODS``):

* ``exact``: scipy cKDTree, exact (what ``TorqueIndex.knn`` used to do).
* ``eps``: cKDTree with ``eps`` > 0: a returned k-th neighbour is at most
  (1 + eps) times farther than the true one.
* ``pca``: cKDTree over a PCA projection to ``n_components`` dimensions
  asking for ``candidates`` x k neighbours there, re-ranked by exact distance
  in all D dimensions. An orthogonal projection never lengthens a distance,
  so a row is provably exact when its k-th exact distance is at most the
  largest projected distance among its candidates; ``query(..., certify=True)``
  widens the search for the rows where this fails until it holds, which
  makes ``pca`` exact (the bound is what the tests check).
* ``cover``: two levels. ``cover_poses`` groups the poses (a greedy radius
  cover, at most ``cap`` poses per group: the index's near-duplicate poses
  share one; optionally ``refine`` k-means passes after it); a cKDTree over
  the group centres only (several times fewer: the representatives of a
  greedy cover, the group means of a refined one) is asked for ``reps_k`` of
  them with ``eps``, their member poses are re-ranked by exact distance
  (compiled with numba when the ``fast`` extra is installed: the same rows
  bit for bit as numpy, ties broken by pose index; compiled, the tree search
  and the re-rank are one call, ``_cover_jit.search``, which walks cKDTree's
  own tree as its query does: the same centres). ``query(...,
  certify=True)`` is exact (triangle inequality: every true neighbour's
  group centre lies within the k-th distance found plus the largest
  member-to-centre distance). The matcher's default (``MatcherConfig.search``),
  with the cover stored in the .tqm by ``build``.
* ``auto`` (``build``'s default): ``hnsw`` when faiss-cpu is installed, else ``eps``
  with eps = 0.5 (``resolve_method`` says which).
* ``hnsw``: faiss-cpu HNSW graph (optional extra ``torquematch[ann]``),
  imported only when asked for; ``MissingDependency`` says how to install it.

``exact`` and ``eps`` take ``leafsize`` and ``rotate`` (the tree over the
data turned onto its principal axes, distances unchanged).

``WarmStart(searcher, motion_start)`` adds ``query_warm(x, k, prev)`` for
live streams: frame t's search starts from frame t-1's neighbours and their
successors in their motions (an upper bound for the kd-tree, extra
candidates for any searcher); with eps = 0 it returns the plain query's
neighbours. The matcher keeps each stream's last neighbours
(``MatcherConfig.search_warm``).

The kNN only gates which patterns SPRING looks at (SPRING re-scores exactly),
so an approximate search is allowed if it keeps the neighbours that matter;
docs/retrieval.md "Candidate search at scale" has the measurements
(tools/bench_scale.py).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from .errors import TorquematchError

#: The method ``build`` uses when none is named: "auto" = faiss HNSW when
#: faiss-cpu is installed, else cKDTree with eps = 0.5 (``resolve_method``).
#: Chosen on the 300k-pose measurements in docs/retrieval.md: no kd-tree
#: setting reached 20x the exact query at recall@16 >= 0.95 on T30 features.
DEFAULT_METHOD = "auto"
#: Settings of "auto": HNSW graph links and search width, kd-tree eps.
AUTO_HNSW = {"m": 16, "ef_search": 128}
AUTO_EPS = 0.5
#: kd-tree leaf size (points per leaf) of ``exact`` and ``eps``. 32, not scipy's 16: with
#: eps 0.5 on live streams of held-out clips it was as fast or faster at every size measured
#: (1M poses: 1.31 vs 1.48 CPU ms per query) at a higher recall@16 (docs/retrieval.md 5b.1).
KD_LEAFSIZE = 32
#: Default PCA settings: dimensions kept and candidates per wanted neighbour.
PCA_COMPONENTS = 10
PCA_CANDIDATES = 4


class MissingDependency(TorquematchError):
    """An optional search library is not installed."""


class Searcher(Protocol):
    name: str
    nbytes: int

    def query(self, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]: ...


class _KnnAlias:
    """``knn(x, k)``, the same call as ``query``: the name ``TorqueIndex.knn``
    and the matcher's pose search use, so a searcher drops in for them."""

    def knn(self, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        return self.query(x, k)  # type: ignore[attr-defined]


def _as_queries(x: np.ndarray, d: int) -> np.ndarray:
    q = np.asarray(x, dtype=np.float64)
    if q.ndim == 1:
        q = q[None]
    if q.ndim != 2 or q.shape[1] != d:
        raise ValueError(f"queries must be (n, {d}), got shape {np.shape(x)}")
    return q


def _tree_query(tree: Any, q: np.ndarray, k: int, eps: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    # A list k keeps the (n, k) shape even for k == 1 (cKDTree squeezes int k = 1).
    dist, idx = tree.query(q, k=[i + 1 for i in range(k)], eps=eps)
    return np.asarray(dist, dtype=np.float64), np.asarray(idx, dtype=np.int64)


class KDTreeSearcher(_KnnAlias):
    """scipy cKDTree over all D dimensions; ``eps`` = 0 is exact.

    ``rotate``: build the tree over the data turned onto its principal axes
    (all D of them, so every distance is kept, to rounding): the first splits
    then cut the directions of most variance. ``tree_space(q)`` maps queries
    into the tree's coordinates."""

    def __init__(self, features: np.ndarray, eps: float = 0.0, leafsize: int = KD_LEAFSIZE, rotate: bool = False):
        from scipy.spatial import cKDTree

        self.data = np.asarray(features)
        self.eps = float(eps)
        self.rotate = bool(rotate)
        self.name = ("exact" if self.eps == 0 else f"eps={self.eps:g}") + (" rotated" if self.rotate else "")
        self.mean = self.axes = None
        pts = self.data
        if self.rotate:
            x = self.data.astype(np.float64)
            self.mean = x.mean(axis=0)
            w, v = np.linalg.eigh(np.cov(x - self.mean, rowvar=False).reshape(x.shape[1], x.shape[1]))
            self.axes = np.ascontiguousarray(v[:, np.argsort(w)[::-1]])  # (D, D), most variance first
            pts = np.ascontiguousarray((x - self.mean) @ self.axes)
        self.tree = cKDTree(pts, leafsize=leafsize, balanced_tree=False, copy_data=False)
        # cKDTree keeps a float64 copy of the data plus its index array and nodes.
        self.nbytes = int(self.data.size * 8 + len(self.data) * 8 * 2)

    def tree_space(self, q: np.ndarray) -> np.ndarray:
        """Queries (n, D) float64 in the tree's coordinates (turned when ``rotate``)."""
        return q if self.axes is None else (q - self.mean) @ self.axes

    def query(self, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        q = self.tree_space(_as_queries(x, self.data.shape[1]))
        return _tree_query(self.tree, q, int(max(1, min(k, len(self.data)))), self.eps)


class PCASearcher(_KnnAlias):
    """kd-tree over the first ``n_components`` principal axes, ``candidates``
    x k candidates per query re-ranked exactly in all D dimensions."""

    def __init__(
        self,
        features: np.ndarray,
        n_components: int = PCA_COMPONENTS,
        candidates: float = PCA_CANDIDATES,
        leafsize: int = 16,
    ):
        from scipy.spatial import cKDTree

        self.data = np.asarray(features)
        n, d = self.data.shape
        self.n_components = int(max(1, min(n_components, d)))
        self.candidates = float(max(1.0, candidates))
        self.name = f"pca{self.n_components}x{self.candidates:g}"
        x = self.data.astype(np.float64)
        self.mean = x.mean(axis=0)
        # Principal axes from the D x D covariance (cheap for N >> D).
        cov = np.cov(x - self.mean, rowvar=False).reshape(d, d)
        w, v = np.linalg.eigh(cov)
        self.axes = np.ascontiguousarray(v[:, np.argsort(w)[::-1][: self.n_components]])  # (D, c)
        self.projected = (x - self.mean) @ self.axes
        self.tree = cKDTree(self.projected, leafsize=leafsize, balanced_tree=False, copy_data=False)
        self.nbytes = int(self.projected.nbytes + n * 8 * 2)

    def query(self, x: np.ndarray, k: int, certify: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(dist, idx), each (n, k), exact distances; ``certify`` makes the
        result exact (rows whose bound fails are asked again with more
        candidates)."""
        q = _as_queries(x, self.data.shape[1])
        n_data = len(self.data)
        k = int(max(1, min(k, n_data)))
        qp = (q - self.mean) @ self.axes
        kc = int(min(n_data, max(k, round(self.candidates * k))))
        dist, idx = np.empty((len(q), k)), np.empty((len(q), k), dtype=np.int64)
        rows = np.arange(len(q))
        while len(rows):
            pd, cand = _tree_query(self.tree, qp[rows], kc)
            d, i = self._rerank(q[rows], cand, k)
            dist[rows], idx[rows] = d, i
            if not certify or kc >= n_data:
                break
            # Exact when the k-th true distance is within the projected radius searched.
            rows = rows[d[:, -1] > pd[:, -1]]
            kc = min(n_data, kc * 4)
        return dist, idx

    def _rerank(self, q: np.ndarray, cand: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        diff = self.data[cand] - q[:, None, :]  # (n, kc, D)
        d2 = np.einsum("nkd,nkd->nk", diff, diff)
        if k < cand.shape[1]:
            part = np.argpartition(d2, k - 1, axis=1)[:, :k]
            d2 = np.take_along_axis(d2, part, axis=1)
            cand = np.take_along_axis(cand, part, axis=1)
        order = np.argsort(d2, axis=1, kind="stable")
        return np.sqrt(np.take_along_axis(d2, order, axis=1)), np.take_along_axis(cand, order, axis=1)


class HNSWSearcher(_KnnAlias):
    """faiss-cpu HNSW (IndexHNSWFlat, L2): ``m`` links per node, ``ef_search``
    candidates kept while searching."""

    def __init__(
        self, features: np.ndarray, m: int = 16, ef_construction: int = 64, ef_search: int = 48, threads: int | None = 1
    ):
        try:
            import faiss
        except ImportError:
            raise MissingDependency("method 'hnsw' needs faiss-cpu: pip install 'torquematch[ann]'") from None
        if threads is not None:
            # Process-wide OpenMP setting. One thread: the daemon runs one core per
            # process and OpenMP workers spinning on a busy machine cost more than they give.
            faiss.omp_set_num_threads(int(threads))
        self.data = np.ascontiguousarray(features, dtype=np.float32)
        d = self.data.shape[1]
        self.index = faiss.IndexHNSWFlat(d, int(m))
        self.index.hnsw.efConstruction = int(ef_construction)
        self.index.hnsw.efSearch = int(ef_search)
        self.index.add(self.data)
        self.name = f"hnsw-m{m}-ef{ef_search}"
        # Stored vectors (float32) plus about 2 m links of 4 bytes per node.
        self.nbytes = int(self.data.nbytes + len(self.data) * 2 * m * 4)

    def to_bytes(self) -> np.ndarray:
        """The built graph as a uint8 array (faiss's own format), for storing
        beside the features so that a load does not rebuild it."""
        import faiss

        return np.asarray(faiss.serialize_index(self.index), dtype=np.uint8)

    @classmethod
    def from_bytes(
        cls, features: np.ndarray, blob: np.ndarray, ef_search: int = 48, threads: int | None = 1
    ) -> HNSWSearcher:
        """A searcher from ``to_bytes`` output over the same ``features``."""
        try:
            import faiss
        except ImportError:
            raise MissingDependency("method 'hnsw' needs faiss-cpu: pip install 'torquematch[ann]'") from None
        if threads is not None:
            faiss.omp_set_num_threads(int(threads))
        self = cls.__new__(cls)
        self.data = np.ascontiguousarray(features, dtype=np.float32)
        self.index = faiss.deserialize_index(np.asarray(blob, dtype=np.uint8))
        if self.index.ntotal != len(self.data) or self.index.d != self.data.shape[1]:
            raise ValueError(
                f"stored HNSW graph holds {self.index.ntotal} x {self.index.d}, the features are {self.data.shape}"
            )
        self.index.hnsw.efSearch = int(ef_search)
        m = int(self.index.hnsw.nb_neighbors(1))
        self.name = f"hnsw-m{m}-ef{ef_search}"
        self.nbytes = int(self.data.nbytes + len(self.data) * 2 * m * 4)
        return self

    def query(self, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        q = np.ascontiguousarray(_as_queries(x, self.data.shape[1]), dtype=np.float32)
        k = int(max(1, min(k, len(self.data))))
        d2, idx = self.index.search(q, k)
        return np.sqrt(np.maximum(d2, 0.0)).astype(np.float64), idx.astype(np.int64)


def next_poses(motion_start: np.ndarray) -> np.ndarray:
    """(N,) int64: the pose that follows each pose in its motion, the last
    pose of a motion mapping to itself. motion_start (M+1,) as in TorqueIndex."""
    starts = np.asarray(motion_start, dtype=np.int64)
    n = int(starts[-1]) if len(starts) else 0
    nxt = np.arange(1, n + 1, dtype=np.int64)
    ends = starts[1:] - 1
    ends = ends[(ends >= 0) & (np.diff(starts) > 0)]
    nxt[ends] = ends
    return nxt


def merge_candidates(
    q: np.ndarray, points: np.ndarray, dist: np.ndarray, idx: np.ndarray, cand: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """The k best of a search result and extra candidates, by exact distance.

    q (n, D) queries in the space of ``points`` (N, D); dist, idx (n, k') a
    search result (idx N or -1 where missing); cand (n, m) pose indices (-1:
    none). Returns (dist, idx) (n, k), nearest first, each pose once; missing
    entries are inf / -1. Never worse than the result alone: every true
    neighbour present in either input is kept."""
    n_pts = len(points)
    c = np.asarray(cand, dtype=np.int64)
    ok = (c >= 0) & (c < n_pts)
    diff = points[np.where(ok, c, 0)] - q[:, None, :]
    dc = np.where(ok, np.sqrt(np.einsum("nmd,nmd->nm", diff, diff)), np.inf)
    all_i = np.concatenate([np.asarray(idx, dtype=np.int64), np.where(ok, c, -1)], axis=1)
    all_d = np.concatenate([np.asarray(dist, dtype=np.float64), dc], axis=1)
    all_d[(all_i < 0) | (all_i >= n_pts)] = np.inf
    # Each pose once: sort by pose, void the repeats, then order by (distance, pose).
    by_pose = np.argsort(all_i, axis=1, kind="stable")
    si = np.take_along_axis(all_i, by_pose, axis=1)
    sd = np.take_along_axis(all_d, by_pose, axis=1)
    sd[:, 1:][si[:, 1:] == si[:, :-1]] = np.inf
    order = np.lexsort((si, sd), axis=1)[:, :k]
    out_d = np.take_along_axis(sd, order, axis=1)
    out_i = np.take_along_axis(si, order, axis=1)
    out_i[~np.isfinite(out_d)] = -1
    return out_d, out_i


class WarmStart(_KnnAlias):
    """Temporal warm start around any searcher: a stream's frame t has its k
    nearest poses close to the successors (in their motions) of frame t-1's.

    ``query_warm(x, k, prev)`` takes each query row's previous neighbours
    ``prev`` (n, m) (-1: none), makes the candidates prev, next(prev), ...
    (``steps`` successors), and computes their exact distances. For a kd-tree
    base (``bound``) the k-th best distinct candidate r is an upper bound on
    the k-th neighbour, so the tree is asked with ``distance_upper_bound``
    just above r (it prunes every cell beyond r from the start); the result is
    then the k best of what the tree returns and the candidates. With eps = 0
    that is exactly the plain query's k nearest (the tests check it on real
    streams); with eps > 0 the (1 + eps) guarantee of the k-th distance
    holds and the candidates can only add true neighbours. Other bases are
    queried as usual and merged with the candidates. ``query(x, k)`` is the
    base's plain query (a stream's first frame)."""

    def __init__(self, base: Any, motion_start: np.ndarray, steps: int = 2, bound: bool = True):
        self.base = base
        self.next_pose = next_poses(motion_start)
        self.steps = int(max(0, steps))
        # Candidate distances in the kd-tree's own coordinates (its float64 copy), else the base's data.
        self.kdtree = isinstance(base, KDTreeSearcher)
        self.bound = bool(bound) and self.kdtree
        self.points = np.asarray(base.tree.data) if self.kdtree else np.asarray(base.data)
        if len(self.next_pose) != len(self.points):
            raise ValueError(f"motion_start covers {len(self.next_pose)} poses, the searcher {len(self.points)}")
        self.name = f"{base.name} warm" + ("" if self.bound else " (merge)")
        self.nbytes = int(base.nbytes + self.next_pose.nbytes)

    def query(self, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        return self.base.query(x, k)

    def candidates(self, prev: np.ndarray) -> np.ndarray:
        """(n, m * (steps + 1)): prev (n, m) and its successors, -1 kept."""
        p = np.atleast_2d(np.asarray(prev, dtype=np.int64))
        p = np.where((p >= 0) & (p < len(self.next_pose)), p, -1)
        out, cur = [p], p
        for _ in range(self.steps):
            cur = np.where(cur >= 0, self.next_pose[np.maximum(cur, 0)], -1)
            out.append(cur)
        return np.concatenate(out, axis=1)

    def query_warm(self, x: np.ndarray, k: int, prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """(dist, idx) (n, k) of queries x (n, D) given each row's previous
        neighbours prev (n, m) (-1 where none; None: plain query)."""
        if prev is None:
            return self.query(x, k)
        x = _as_queries(x, self.points.shape[1])
        q = self.base.tree_space(x) if self.kdtree else x
        k = int(max(1, min(k, len(self.points))))
        cand = self.candidates(prev)
        if len(cand) != len(q):
            raise ValueError(f"prev has {len(cand)} rows, the queries {len(q)}")
        if not self.bound:
            dist, idx = self.base.query(x, k)
            return merge_candidates(q, self.points, dist, idx, cand, k)
        # The k-th best distinct candidate: an upper bound on the k-th neighbour.
        cd, ci = merge_candidates(q, self.points, np.empty((len(q), 0)), np.empty((len(q), 0), np.int64), cand, k)
        r = cd[:, -1]
        dist = np.empty((len(q), k))
        idx = np.empty((len(q), k), dtype=np.int64)
        tree, eps, ks = self.base.tree, self.base.eps, [i + 1 for i in range(k)]
        for j in range(len(q)):
            # Just above r: the tree keeps strictly closer points and its sums may round differently.
            ub = r[j] * (1 + 1e-9) + 1e-12 if np.isfinite(r[j]) else np.inf
            d, i = tree.query(q[j], k=ks, eps=eps, distance_upper_bound=ub)
            dist[j], idx[j] = d, i
        full = np.isfinite(dist[:, -1])
        if eps == 0 and full.all():  # exact: the tree found the k nearest itself
            return dist, idx
        return merge_candidates(q, self.points, dist, idx, np.concatenate([ci, cand], axis=1), k)

    def knn_warm(self, x: np.ndarray, k: int, prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """``query_warm`` under the matcher's name for it."""
        return self.query_warm(x, k, prev)


#: Default two-level ("cover") settings (docs/retrieval.md 5b.2, 5b.3): the greedy
#: cover's radius in scaled feature units and its cap of poses per group, then
#: COVER_REFINE k-means (Lloyd) passes that move each pose to its nearest group
#: mean (0: none; a refined cover is searched by its group means, a greedy one by
#: its representative poses); a query asks the kd-tree for COVER_REPS groups with
#: eps COVER_EPS. The refined cover (radius 1, 4 passes) reaches a higher recall
#: and speed but costs 2-3x the build time and was 2 clips worse on the 300k live
#: pass (48 against 50 of 61), so it is an option, not the default.
COVER_RADIUS = 0.5
COVER_CAP = 32
COVER_REFINE = 0
COVER_REPS = 32
COVER_EPS = 1.0


def cover_centers(features: np.ndarray, rep_of: np.ndarray, n_groups: int) -> np.ndarray:
    """(R, D) float64: the mean of each group's poses (rep_of (N,) in [0, R), no group empty).
    One sparse (R x N) product in the features' dtype (float32: ~0.1 s at 1M poses), not a
    float64 copy of every pose."""
    import scipy.sparse as sp

    x = np.asarray(features)
    rep_of = np.asarray(rep_of, dtype=np.int64)
    order = np.argsort(rep_of, kind="stable")
    start = np.searchsorted(rep_of[order], np.arange(n_groups + 1))
    size = np.diff(start)
    w = np.repeat(1.0 / np.maximum(size, 1), size).astype(x.dtype if x.dtype.kind == "f" else np.float64)
    m = sp.csr_matrix((w, order, start), shape=(n_groups, len(x)))
    return np.asarray(m @ x, dtype=np.float64)


#: Threads of the greedy cover's tree queries (``cover_poses``; capped at the machine's cores). One:
#: ``build`` runs the cover on a thread of its own beside the calibration's --jobs threads, and the
#: cover (seconds) ends long before the calibration, so more threads would only compete with it.
COVER_WORKERS = 1
#: Poses whose balls one round of the greedy cover asks for at once (walked one by one after).
_COVER_BATCH = 256


#: Poses from which a cover waits for the compiled kernel's load in "auto" mode (~1 s, a few seconds
#: saved per 100k poses); below, a kernel not loaded yet is not waited for: numpy (the same cover).
_COVER_WAIT_MIN = 50_000


def _cover_build_kernel(n: int = _COVER_WAIT_MIN) -> Any:
    """The compiled greedy cover (``_cover_jit``: ``greedy``, ``balls``, ``claim``) for n poses, or
    None: numpy. "numba" mode: loaded now; "auto": the loaded kernel, else (its load started in
    the background) numpy for fewer than ``_COVER_WAIT_MIN`` poses, and for more this waits for
    the load (a cover of them is seconds of work; in a build the calibration has started it)."""
    from . import spring_kernel

    if spring_kernel.mode() == "numpy":
        return None
    kern = spring_kernel.cover()
    if kern is None and n >= _COVER_WAIT_MIN:
        spring_kernel.load()
        kern = spring_kernel.cover()
    return kern


def _next_batch(rep_of: np.ndarray, order: np.ndarray, pos: int) -> tuple[np.ndarray, int]:
    """The next ``_COVER_BATCH`` poses of ``order`` from ``pos`` on that are not covered yet (read
    from a window 8 times as long) and the position after the window's last one used."""
    window = order[pos : pos + 8 * _COVER_BATCH]
    free = np.flatnonzero(rep_of[window] < 0)[:_COVER_BATCH]
    pos += int(free[-1]) + 1 if len(free) == _COVER_BATCH else len(window)
    return window[free], pos


def _greedy_numpy(
    tree: Any, x: np.ndarray, order: np.ndarray, cap: int, radius: float, workers: int
) -> tuple[np.ndarray, np.ndarray]:
    """``cover_poses``'s greedy cover with cKDTree's ``query`` (the reference): (reps, rep_of)."""
    n = len(x)
    rep_of = np.full(n, -1, dtype=np.int64)
    reps: list[int] = []
    ks = [i + 1 for i in range(cap)]
    pos = 0
    while pos < n:
        # The next uncovered poses in the order, their balls asked in one tree call; walked one by
        # one below, a pose an earlier one of the batch covered is skipped (same result as one at a time).
        todo, pos = _next_batch(rep_of, order, pos)
        if not len(todo):
            continue
        d, nb = tree.query(x[todo], k=ks, distance_upper_bound=radius, workers=workers)
        for i, di, ni in zip(todo.tolist(), d, nb):
            if rep_of[i] >= 0:
                continue
            ni = ni[np.isfinite(di)]
            ni = ni[rep_of[ni] < 0]
            rep_of[ni] = len(reps)
            rep_of[i] = len(reps)  # itself, also when rounding put it just outside its own ball
            reps.append(i)
    return np.asarray(reps, dtype=np.int64), rep_of


def _greedy_compiled(
    kern: Any, tree: Any, x: np.ndarray, order: np.ndarray, cap: int, radius: float, workers: int
) -> tuple[np.ndarray, np.ndarray]:
    """``_greedy_numpy`` compiled: with one worker the whole cover in one call (``kern.greedy``),
    else the same batches, each one's balls asked from ``kern.balls`` (the batch split between
    ``workers`` threads: it holds no interpreter lock) and walked by ``kern.claim``. The same
    (reps, rep_of), bit for bit, either way."""
    from concurrent.futures import ThreadPoolExecutor

    n = len(x)
    flat = flat_tree(tree, x)
    pts = np.ascontiguousarray(x)
    ub2 = radius * radius  # cKDTree squares its distance_upper_bound so (p = 2)
    rep_of = np.full(n, -1, dtype=np.int64)
    reps = np.empty(n, dtype=np.int64)
    nb = np.empty((_COVER_BATCH, cap), dtype=np.int64)
    cnt = np.empty(_COVER_BATCH, dtype=np.int64)
    n_reps, pos = 0, 0

    if workers == 1:  # the whole cover in one call: no batches, the interpreter lock left once
        n_reps = kern.greedy(pts, order, *flat, ub2, cap, rep_of, reps)
        return reps[:n_reps].copy(), rep_of

    def run(todo: np.ndarray, a: int, b: int) -> None:
        kern.balls(pts, todo[a:b], *flat, ub2, nb[a:b], cnt[a:b])

    with ThreadPoolExecutor(max_workers=workers) as pool:
        while pos < n:
            todo, pos = _next_batch(rep_of, order, pos)
            if not len(todo):
                continue
            cuts = np.linspace(0, len(todo), workers + 1).astype(int)
            for f in [pool.submit(run, todo, a, b) for a, b in zip(cuts[:-1], cuts[1:])]:
                f.result()
            n_reps = kern.claim(todo, nb, cnt, rep_of, reps, n_reps)
    return reps[:n_reps].copy(), rep_of


def cover_poses(
    features: np.ndarray,
    radius: float = COVER_RADIUS,
    cap: int = COVER_CAP,
    seed: int = 0,
    refine: int = COVER_REFINE,
    workers: int = COVER_WORKERS,
) -> tuple[np.ndarray, np.ndarray]:
    """Group the poses for the two-level search: (reps (R,) int64 pose indices, rep_of (N,) int64).

    First a greedy radius cover: poses are visited in a fixed pseudo-random order
    (``seed``); a pose not yet covered becomes a representative and takes the
    uncovered ones among its ``cap`` nearest poses within ``radius``. So every pose
    is within ``radius`` of its representative ``reps[rep_of[i]]`` and no group has
    more than ``cap`` + 1 members (+1: the representative itself, when its ``cap``
    nearest are all other copies of it; dense regions, e.g. standing still, get many small
    groups instead of one huge one). Cost: one kd-tree query per representative.

    Then ``refine`` k-means (Lloyd) passes: every pose moves to the group whose mean
    is nearest (a kd-tree over the R means, one k = 1 query per pose), the means
    are recomputed; a group left empty is dropped. The greedy groups are lopsided
    (a representative is the first pose of its ball, often at its edge, and half the
    groups are single poses); the refined ones are compact, so the few groups nearest
    a query hold more of its true neighbours (docs/retrieval.md 5b.3). The radius
    then holds only before refining; the cap holds after it too (a group over it,
    e.g. the copies of one repeated pose, is split into chunks of ``cap``); each
    group's representative becomes its member nearest the group mean.

    The greedy cover's tree queries run in ``workers`` threads (at most the machine's cores),
    compiled when numba is there (the ``fast`` extra: ``_cover_jit.balls`` walks cKDTree's own
    tree as its query does, ``claim`` the batch; about twice as fast per thread), else cKDTree's
    own ``query``: the same cover, bit for bit, either way and for any ``workers``."""
    from scipy.spatial import cKDTree

    x = np.asarray(features)
    n = len(x)
    tree = cKDTree(x, leafsize=KD_LEAFSIZE, balanced_tree=False)
    cap = int(max(1, min(cap, n)))
    order = np.random.default_rng(seed).permutation(n)
    workers = int(max(1, min(workers, os.cpu_count() or 1)))
    kern = _cover_build_kernel(n) if n else None
    if kern is not None:
        rep_arr, rep_of = _greedy_compiled(kern, tree, x, order, cap, float(radius), workers)
    else:
        rep_arr, rep_of = _greedy_numpy(tree, x, order, cap, float(radius), workers)
    if refine <= 0 or n == 0:
        return rep_arr, rep_of
    del tree
    centers = cover_centers(x, rep_of, len(rep_arr))
    for _ in range(int(refine)):
        _, rep_of = cKDTree(centers, leafsize=16, balanced_tree=False).query(x, k=1)
        used = np.flatnonzero(np.bincount(rep_of, minlength=len(centers)))
        renum = np.full(len(centers), -1, dtype=np.int64)
        renum[used] = np.arange(len(used))
        rep_of = renum[np.asarray(rep_of, dtype=np.int64)]
        centers = cover_centers(x, rep_of, len(used))
    # A pose repeated many times (standing still) fills many greedy groups of `cap`, all with one
    # mean, and the k = 1 pass sends them all to the first: split a group over the cap again, into
    # chunks of `cap` in pose order, so that no query re-ranks thousands of poses.
    size = np.bincount(rep_of, minlength=len(centers))
    if (size > cap).any():
        by_group = np.argsort(rep_of, kind="stable")
        g = rep_of[by_group]
        chunk = (np.arange(n) - np.searchsorted(g, g)) // cap  # rank within the group // cap
        _, renum = np.unique(g * (n // cap + 1) + chunk, return_inverse=True)
        rep_of = np.empty(n, dtype=np.int64)
        rep_of[by_group] = renum.reshape(-1)
        centers = cover_centers(x, rep_of, int(rep_of.max()) + 1)
    # each group's member nearest its mean stands for it (the file format's representative pose)
    d2 = np.empty(n)
    for a in range(0, n, 1 << 16):
        diff = x[a : a + (1 << 16)] - centers[rep_of[a : a + (1 << 16)]]
        d2[a : a + (1 << 16)] = np.einsum("nd,nd->n", diff, diff)
    by = np.lexsort((np.arange(n), d2, rep_of))
    first = by[np.searchsorted(rep_of[by], np.arange(len(centers)))]
    return first.astype(np.int64), rep_of


def check_cover(reps: np.ndarray, rep_of: np.ndarray, n: int) -> None:
    """Raise ValueError unless (reps, rep_of) is a cover of n poses: rep_of (n,)
    in [0, R), reps (R,) distinct pose indices each its own representative."""
    reps, rep_of = np.asarray(reps), np.asarray(rep_of)
    if reps.ndim != 1 or rep_of.shape != (n,) or (n and not len(reps)):
        raise ValueError(f"cover arrays have shapes {reps.shape}, {rep_of.shape} for {n} poses")
    if n and (reps.min() < 0 or reps.max() >= n or rep_of.min() < 0 or rep_of.max() >= len(reps)):
        raise ValueError("cover arrays point outside the poses or representatives")
    if np.any(rep_of[reps] != np.arange(len(reps))):
        raise ValueError("a representative does not belong to its own group")


def cover_kernel() -> Any:
    """The compiled cover re-rank (``index._cover_jit``) or None: use numpy. Loaded with the SPRING
    kernel and following its mode (``spring_kernel.cover``)."""
    from . import spring_kernel

    return spring_kernel.cover()


def flat_tree(tree: Any, points: np.ndarray) -> tuple:
    """scipy cKDTree ``tree`` (over ``points`` (R, D), the array it was built from) as the flat
    arrays of ``_cover_jit.search``, which walks this very tree as cKDTree's
    ``query`` does (same nodes visited, same neighbours, bit for bit):

    (tcols, tidx, sdim, split, less, greater, lo, hi, blo, bhi, mins, maxes, leafmax): the points
    in leaf order (tidx (R,) their numbers), each leaf's block column by column (leaf [lo, hi):
    tcols[lo * D + c * (hi - lo) + p], ``points``' dtype: float32 poses are exact in float64);
    per node in depth-first order (root 0) its split dimension (-1: a leaf), split value,
    children, point range and the bounds [blo, bhi] of its cell along its split dimension (the
    cell cKDTree's query measures: the data's bounds cut by the splits above); the data's
    bounds; the largest leaf."""
    nodes, stack = [], [tree.tree]
    while stack:  # depth-first, lesser child first
        nd = stack.pop()
        nodes.append(nd)
        if nd.split_dim != -1:
            stack += [nd.greater, nd.lesser]
    num = {id(nd): i for i, nd in enumerate(nodes)}
    inner = [nd.split_dim != -1 for nd in nodes]
    sdim = np.array([nd.split_dim for nd in nodes], dtype=np.int64)
    split = np.array([nd.split for nd in nodes], dtype=np.float64)
    less = np.array([num[id(nd.lesser)] if i else -1 for nd, i in zip(nodes, inner)], dtype=np.int64)
    greater = np.array([num[id(nd.greater)] if i else -1 for nd, i in zip(nodes, inner)], dtype=np.int64)
    lo = np.array([nd.start_idx for nd in nodes], dtype=np.int64)
    hi = np.array([nd.end_idx for nd in nodes], dtype=np.int64)
    mins = np.asarray(tree.mins, dtype=np.float64).copy()
    maxes = np.asarray(tree.maxes, dtype=np.float64).copy()
    blo, bhi = np.zeros(len(nodes)), np.zeros(len(nodes))
    cells = [(0, mins, maxes)]
    while cells:
        j, cl, ch = cells.pop()
        d = sdim[j]
        if d < 0:
            continue
        blo[j], bhi[j] = cl[d], ch[d]
        h2, l2 = ch.copy(), cl.copy()
        h2[d] = l2[d] = split[j]
        cells += [(less[j], cl, h2), (greater[j], l2, ch)]
    tidx = np.asarray(tree.indices, dtype=np.int64).copy()
    pts = np.asarray(points)[tidx]
    n_dim = pts.shape[1]
    tcols = np.empty(pts.size, dtype=pts.dtype)
    for j in np.flatnonzero(sdim == -1):
        tcols[lo[j] * n_dim : hi[j] * n_dim] = pts[lo[j] : hi[j]].T.reshape(-1)
    leafmax = int(max(1, (hi - lo)[sdim == -1].max(initial=1)))
    return tcols, tidx, sdim, split, less, greater, lo, hi, blo, bhi, mins, maxes, leafmax


class CoverSearcher(_KnnAlias):
    """Two-level search: a kd-tree over the group centres of a cover of the poses
    (``cover_poses``), expanded to the groups' poses, re-ranked exactly.

    The index is full of near-duplicate poses (consecutive frames, time-warped
    copies), so R is several times smaller than N. ``query`` asks the tree for
    the ``reps_k`` nearest group centres (kd-tree ``eps``), takes all their
    members and returns the k nearest of those by exact distance, ties broken
    by pose index (the compiled query of the ``fast`` extra, tree search and
    re-rank in one call over ``flat_tree``'s copy of the tree, and the numpy one
    give the same rows bit for bit).

    ``centers``: "mean" the mean of each group's poses, computed here from
    ``rep_of`` (not stored); "reps" the representative poses themselves; None
    (default): "mean" for a refined cover (``refine`` > 0: its groups are
    k-means cells), "reps" for a greedy one (each group a ball round its
    representative).

    ``certify=True`` makes it exact: with U the k-th distance found (an upper
    bound on the true k-th neighbour distance) and every member within
    ``r_max`` of its centre, every true neighbour's centre is within U + r_max
    of the query (triangle inequality); the rows are searched again over all
    those centres.

    ``bound`` (optional): only poses within this distance count; the centre
    search stops at ``bound`` + r_max, so a frame far from every pose returns
    early with a short row (padded -1 / inf). ``cover`` = (reps, rep_of) from
    ``cover_poses`` (stored in the .tqm by ``build``), computed here when None
    (with ``radius``, ``cap``, ``refine``). ``certify`` (constructor): every
    ``query`` certifies."""

    def __init__(
        self,
        features: np.ndarray,
        radius: float = COVER_RADIUS,
        cap: int = COVER_CAP,
        reps_k: int = COVER_REPS,
        eps: float = COVER_EPS,
        bound: float | None = None,
        cover: tuple[np.ndarray, np.ndarray] | None = None,
        leafsize: int = 16,
        certify: bool = False,
        refine: int = COVER_REFINE,
        centers: str | None = None,
    ):
        from scipy.spatial import cKDTree

        if centers is None:
            centers = "mean" if refine > 0 else "reps"
        if centers not in ("mean", "reps"):
            raise ValueError(f"centers must be 'mean' or 'reps', got {centers!r}")
        self.data = np.ascontiguousarray(features)
        n, d = self.data.shape
        if cover is None:
            cover = cover_poses(self.data, radius, cap, refine=refine)
        reps, rep_of = (np.asarray(a, dtype=np.int64) for a in cover)
        check_cover(reps, rep_of, n)
        self.reps, self.rep_of = reps, rep_of
        self.reps_k = int(max(1, min(reps_k, len(reps))))
        self.eps = float(eps)
        self.bound = None if bound is None else float(bound)
        self.certify = bool(certify)
        # members of group j: order[start[j]:start[j + 1]]
        self.order = np.argsort(rep_of, kind="stable")
        self.start = np.searchsorted(rep_of[self.order], np.arange(len(reps) + 1))
        self.size = np.diff(self.start)
        self.centers = cover_centers(self.data, rep_of, len(reps)) if centers == "mean" else None
        self._grouped: np.ndarray | None = None  # the poses in group order, for the compiled re-rank
        pts = self.centers if self.centers is not None else self.data[reps].astype(np.float64)
        self._ks = [i + 1 for i in range(self.reps_k)]  # a list k keeps cKDTree's (n, k) shape
        self.tree = cKDTree(pts, leafsize=leafsize, balanced_tree=False)
        # the compiled search's copy of the tree (flat_tree), made on first use or by warm; its
        # points in the poses' dtype when that is exact (float32 representatives), else float64
        self._tree_pts = self.data[reps] if self.centers is None and self.data.dtype == np.float32 else pts
        self._flat: tuple | None = None
        self._epsfac = 1.0 / ((1.0 + self.eps) * (1.0 + self.eps))  # cKDTree's, as it computes it
        usual = "mean" if refine > 0 else "reps"  # what a cover made this way is searched by
        self.name = (
            f"cover r{radius:g} cap{cap}"
            + (f" refine{refine}" if refine > 0 else "")
            + f" k'{self.reps_k} eps{self.eps:g}"
            + (f" on {centers}" if centers != usual else "")
            + (f" bound {self.bound:g}" if self.bound is not None else "")
            + (" certified" if self.certify else "")
        )
        # the centres (the tree uses them in place), reps/order/start, rep_of and the sort's scratch
        self._nbytes = int(pts.nbytes + len(reps) * 8 * 3 + n * 8 * 2)

    @property
    def nbytes(self) -> int:
        """Memory held beyond the caller's array, with the compiled search's copies once made (``warm``)."""
        flat = 0 if self._flat is None else sum(a.nbytes for a in self._flat[:-1])
        return self._nbytes + (0 if self._grouped is None else int(self._grouped.nbytes)) + flat

    @functools.cached_property
    def r_max(self) -> float:
        """The largest member-to-centre distance, widened for its rounding (certify needs an
        upper bound); only ``bound`` and ``certify`` read it, so it is computed on their first
        use, not at start-up (a pass over every pose, in blocks: no copy of them all)."""
        pts = self.tree.data
        r2, step = 0.0, 1 << 16
        for a in range(0, len(self.data), step):
            diff = self.data[a : a + step].astype(np.float64) - pts[self.rep_of[a : a + step]]
            r2 = max(r2, float(np.einsum("nd,nd->n", diff, diff).max()))
        return float(np.sqrt(r2) * (1 + 1e-5) + 1e-6)

    def warm(self) -> None:
        """Ready the compiled re-rank before the first query: start its load (``cover_kernel``;
        in the background in "auto" mode) and make the poses' copy in group order now, not
        inside the first live frame. Nothing in "numpy" mode or without numba (the ``fast``
        extra): no copy is held then."""
        import importlib.util

        from . import spring_kernel

        if (
            spring_kernel.mode() == "numpy"
            or spring_kernel.status()["error"] is not None
            or importlib.util.find_spec("numba") is None
        ):
            return
        cover_kernel()
        self._grouped_rows()
        self._flat_tree()

    def _grouped_rows(self) -> np.ndarray:
        """The poses in group order (a group's members adjacent), the compiled re-rank's; made once."""
        if self._grouped is None:
            self._grouped = np.ascontiguousarray(self.data[self.order])
        return self._grouped

    def _flat_tree(self) -> tuple:
        """The kd-tree as the compiled search's flat arrays (``flat_tree``); made once."""
        if self._flat is None:
            self._flat = flat_tree(self.tree, self._tree_pts)
        return self._flat

    def _search(self, kern: Any, q: np.ndarray, k: int, ub: float) -> tuple[np.ndarray, np.ndarray]:
        """The plain query compiled in one call (``_cover_jit.search``): the same centres as
        ``self.tree.query`` (it walks the same tree the same way), then ``_expand``'s re-rank."""
        bound2 = np.inf if self.bound is None else self.bound**2
        d2 = np.empty((len(q), k))
        idx = np.empty((len(q), k), dtype=np.int64)
        kern.search(*self._flat_tree(), self.reps_k, self._epsfac, ub * ub, self._grouped_rows(),
                    np.ascontiguousarray(q), self.start, self.order, bound2, d2, idx)  # fmt: skip
        return np.sqrt(d2), idx

    def _expand(self, q: np.ndarray, groups: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest members (exact distances, ties by pose index) of each row's groups
        (n, m) int64 (a number >= R or < 0: none): compiled when the ``fast`` extra is there."""
        bound2 = np.inf if self.bound is None else self.bound**2
        kern = cover_kernel()
        if kern is not None:
            d2 = np.empty((len(q), k))
            idx = np.empty((len(q), k), dtype=np.int64)
            # C-contiguous arguments: one compiled signature per data dtype, no compile on a new layout
            q, groups = np.ascontiguousarray(q), np.ascontiguousarray(groups)
            # made on first use (or by warm): a numpy-only searcher never holds the copy
            kern.expand(self._grouped_rows(), q, groups, self.start, self.order, bound2, d2, idx)
        else:
            d2, idx = self._expand_numpy(q, groups, k, bound2)
        return np.sqrt(d2), idx

    def _expand_numpy(self, q: np.ndarray, groups: np.ndarray, k: int, bound2: float) -> tuple[np.ndarray, np.ndarray]:
        """``_cover_jit.expand`` in numpy: squared distances (n, k) (inf: none) and poses (-1)."""
        n, n_reps = len(q), len(self.reps)
        g = np.where((groups >= 0) & (groups < n_reps), groups, n_reps)
        sizes = np.append(self.size, 0)[g]  # (n, m); the padding group has no members
        lens = sizes.sum(axis=1)
        width = max(int(lens.max(initial=0)), k)
        cand = np.full((n, width), -1, dtype=np.int64)
        starts = np.append(self.start[:-1], 0)[g]
        for j in range(n):
            if lens[j]:
                # members of the row's groups, back to back (no Python loop over them)
                s, m = starts[j], sizes[j]
                flat = np.repeat(s - (np.cumsum(m) - m), m) + np.arange(lens[j])
                cand[j, : lens[j]] = self.order[flat]
        ok = cand >= 0
        diff = self.data[np.where(ok, cand, 0)].astype(np.float64) - q[:, None, :]
        # summed over the columns left to right, as the compiled loop does (bit for bit the same)
        d2 = diff[..., 0] * diff[..., 0]
        for c in range(1, diff.shape[2]):
            d2 += diff[..., c] * diff[..., c]
        d2[~ok | (d2 > bound2)] = np.inf
        o = np.lexsort((cand, d2), axis=1)[:, :k]  # by distance, then pose index
        d2, cand = np.take_along_axis(d2, o, axis=1), np.take_along_axis(cand, o, axis=1)
        cand[~np.isfinite(d2)] = -1
        return d2, cand

    def query(self, x: np.ndarray, k: int, certify: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(dist, idx), each (n, k) for queries x (n, D), nearest first; a short
        row (only with ``bound``) is padded with inf / -1. ``certify``: exact
        (None: the searcher's ``certify`` setting)."""
        certify = self.certify if certify is None else certify
        q = _as_queries(x, self.data.shape[1])
        k = int(max(1, min(k, len(self.data))))
        ub = np.inf if self.bound is None else self.bound + self.r_max
        kern = cover_kernel()
        if kern is not None:
            dist, idx = self._search(kern, q, k, ub)
        else:
            _, ri = self.tree.query(q, k=self._ks, eps=self.eps, distance_upper_bound=ub)
            dist, idx = self._expand(q, np.asarray(ri, dtype=np.int64), k)
        if certify:
            u = dist[:, -1]  # inf where a row is short: then every centre (within the bound)
            radius = np.minimum(u, np.inf if self.bound is None else self.bound) + self.r_max
            rows = [np.asarray(self.tree.query_ball_point(q[j], radius[j]), dtype=np.int64) for j in range(len(q))]
            groups = np.full((len(q), max(map(len, rows), default=0)), -1, dtype=np.int64)
            for j, r in enumerate(rows):
                groups[j, : len(r)] = r
            dist, idx = self._expand(q, groups, k)
        return dist, idx


METHODS: dict[str, Callable[..., Any]] = {
    "exact": lambda f, **kw: KDTreeSearcher(f, eps=0.0, **kw),
    "eps": lambda f, eps=1.0, **kw: KDTreeSearcher(f, eps=eps, **kw),
    "pca": PCASearcher,
    "cover": CoverSearcher,
    "hnsw": HNSWSearcher,
}


def have_faiss() -> bool:
    """True when the optional faiss-cpu is importable."""
    import importlib.util

    return importlib.util.find_spec("faiss") is not None


def resolve_method(method: str = DEFAULT_METHOD) -> tuple[str, dict]:
    """(method, settings) that ``build(features, method)`` uses; "auto"
    becomes ("hnsw", AUTO_HNSW) with faiss-cpu, else ("eps", {"eps": AUTO_EPS})."""
    if method != "auto":
        return method, {}
    return ("hnsw", dict(AUTO_HNSW)) if have_faiss() else ("eps", {"eps": AUTO_EPS})


def build(features: np.ndarray, method: str = DEFAULT_METHOD, **params: Any) -> Searcher:
    """A searcher over ``features`` (N, D); ``params`` go to the method's class
    (``eps``, ``leafsize``, ``n_components``, ``candidates``, ``m``, ``ef_search`` ...).
    method: one of METHODS or "auto" (``resolve_method``)."""
    method, defaults = resolve_method(method)
    params = {**defaults, **params}
    if method not in METHODS:
        raise ValueError(f"unknown search method {method!r}; choose one of {', '.join(METHODS)}")
    f = np.asarray(features)
    if f.ndim != 2 or len(f) == 0:
        raise ValueError(f"search needs non-empty (N, D) features, got shape {f.shape}")
    return METHODS[method](f, **params)


def recall_at_k(found: np.ndarray, exact: np.ndarray) -> float:
    """Mean fraction of the exact neighbours (n, k) present in ``found`` (n, k')."""
    hits = [len(np.intersect1d(a, b, assume_unique=True)) for a, b in zip(found, exact)]
    return float(np.sum(hits) / exact.size)


def benchmark_methods() -> list[tuple[str, Callable[[np.ndarray], Any]]]:
    """(label, features -> searcher) of the settings tools/bench_scale.py
    compares; exact cKDTree first (it is the recall reference)."""
    out: list[tuple[str, Callable[[np.ndarray], Any]]] = [("exact cKDTree", lambda f: build(f, "exact"))]
    out.append(("exact cKDTree leafsize 64", lambda f: build(f, "exact", leafsize=64)))
    out.append(("cKDTree eps 0.5 leafsize 16", lambda f: build(f, "eps", eps=0.5, leafsize=16)))
    for eps in (0.5, 0.75, 1.0, 2.0):
        out.append((f"cKDTree eps {eps:g}", lambda f, eps=eps: build(f, "eps", eps=eps)))
    for c, m in ((8, 4), (12, 8)):
        out.append(
            (f"PCA-{c} kd-tree, {m}k re-ranked", lambda f, c=c, m=m: build(f, "pca", n_components=c, candidates=m))
        )
    # efSearch is a query-time setting: one graph per features array serves every ef.
    graphs: dict[int, Any] = {}

    def hnsw(f: np.ndarray, ef: int) -> Any:
        if id(f) not in graphs:
            graphs.clear()
            graphs[id(f)] = build(f, "hnsw", m=16, ef_search=ef)
        g = graphs[id(f)]
        g.index.hnsw.efSearch = ef
        g.name = f"hnsw-m16-ef{ef}"
        return g

    for i, ef in enumerate((32, 64, 128)):
        label = f"faiss HNSW M16 ef{ef}" + (" (same graph)" if i else "")
        out.append((label, lambda f, ef=ef: hnsw(f, ef)))
    return out
