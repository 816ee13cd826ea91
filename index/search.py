"""Offline retrieval: per-pose kNN -> candidate motions -> DTW -> CCA -> distance.

The two-stage query of the thesis (method.md 1.6):

1. every query pose looks up its ``knn_k`` nearest database poses in the
   kd-tree; the motions owning them are the candidates (the neighbour count is
   doubled until there are at least ``k`` candidates or the database is used up);
2. each candidate Y is aligned in time to the query X by DTW (boundary,
   monotonic, continuous steps; local cost the L2 distance of scaled feature
   vectors), giving aligned sequences X', Y' of the path length L;
3. CCA between X' and Y' gives projections A, B (``cca_projections``);
   d_s(x, y) = ||x A - y B||, S1 = mean_t d_s(x'_t, y'_t) over the L aligned
   frames, S2 = mean_t d_s(x'_t - x'_{t+1}, y'_t - y'_{t+1}) over the L-1
   frame differences, S = (S1 + S2) / 2.

We divide by the path length (the thesis sums) so that long clips are not
penalised against short ones of the same class; DTW itself minimises the
plain sum of local costs.

DTW is vectorized per query row with the min-plus scan of method.md (SPRING
section): with a_j = min(D(i-1, j), D(i-1, j-1)) and prefix sums S_j of the
row's local costs, D(i, j) = S_j + min_{k<=j}(a_k - S_{k-1}), one
``np.minimum.accumulate``. All candidates of one query are processed together
as a padded (C, m_max) batch; the step taken into every cell is kept as int8
so paths are traced back for every candidate at once.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

# Step codes stored per DTW cell: which predecessor the cell's minimum came from.
_DIAG, _UP, _LEFT = 0, 1, 2
# Bytes of int8 step codes allowed per DTW batch before candidates are split.
_MAX_STEP_BYTES = 64 * 2**20

CCA_COMPONENTS = 10
CCA_REG = 0.1


# ---------------------------------------------------------------------------
# DTW


def _dtw_batch(x: np.ndarray, ys: Sequence[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    """DTW of x (n, D) against each y_c (m_c, D); returns total costs (C,) and
    paths, each (L_c, 2) int64 rows (i, j) from (0, 0) to (n-1, m_c-1)."""
    n = x.shape[0]
    c_count = len(ys)
    lengths = np.array([len(y) for y in ys], dtype=np.int64)
    m_max = int(lengths.max())
    d = x.shape[1]
    ypad = np.zeros((c_count, m_max, d), dtype=np.float64)
    valid = np.arange(m_max)[None, :] < lengths[:, None]
    for c, y in enumerate(ys):  # copy per candidate (tens), not per frame
        ypad[c, : len(y)] = y
    yflat = ypad.reshape(-1, d)
    y2 = np.einsum("ij,ij->i", yflat, yflat)
    x2 = np.einsum("ij,ij->i", x, x)
    steps = np.empty((n, c_count, m_max), dtype=np.int8)
    inf = np.inf
    prev = None
    for i in range(n):
        # Local costs of row i against every candidate frame, (C, m_max).
        sq = x2[i] + y2 - 2.0 * (yflat @ x[i])
        cost = np.sqrt(np.maximum(sq, 0.0)).reshape(c_count, m_max)
        cost[~valid] = 0.0  # padding: never reached through the end cell
        s = np.cumsum(cost, axis=1)
        if prev is None:
            row = s
            steps[0] = _LEFT
            steps[0, :, 0] = _DIAG  # origin
        else:
            diag = np.empty_like(prev)
            diag[:, 0] = inf
            diag[:, 1:] = prev[:, :-1]
            a = np.minimum(prev, diag)
            s_prev = np.empty_like(s)
            s_prev[:, 0] = 0.0
            s_prev[:, 1:] = s[:, :-1]
            run = np.minimum.accumulate(a - s_prev, axis=1)
            row = s + run
            # Predecessor: left if the running minimum came from an earlier
            # column (strictly), else diag/up, preferring diag on ties.
            from_left = run < (a - s_prev)
            step = np.where(diag <= prev, _DIAG, _UP).astype(np.int8)
            step[from_left] = _LEFT
            steps[i] = step
        prev = row
    totals = prev[np.arange(c_count), lengths - 1]
    # Trace every candidate's path back at once.
    ii = np.full(c_count, n - 1, dtype=np.int64)
    jj = lengths - 1
    trace_i = [ii.copy()]
    trace_j = [jj.copy()]
    alive = (ii > 0) | (jj > 0)
    while alive.any():
        st = steps[ii, np.arange(c_count), jj]
        di = np.where(alive & (st != _LEFT), 1, 0)
        dj = np.where(alive & (st != _UP), 1, 0)
        ii = ii - di
        jj = jj - dj
        trace_i.append(np.where(alive, ii, -1))
        trace_j.append(np.where(alive, jj, -1))
        alive = (ii > 0) | (jj > 0)
    ti = np.stack(trace_i[::-1], axis=1)
    tj = np.stack(trace_j[::-1], axis=1)
    paths = []
    for c in range(c_count):
        keep = ti[c] >= 0
        paths.append(np.stack([ti[c, keep], tj[c, keep]], axis=1))
    return totals, paths


def dtw_batch(x: np.ndarray, ys: Sequence[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    """DTW of one sequence against many.

    x : (n, D) query features; ys : list of (m_c, D) sequences.
    Returns (costs (C,) float64, paths list of (L_c, 2) int64 index pairs
    (i into x, j into y_c), from (0, 0) to (n-1, m_c-1)). The cost is the sum
    of L2 local costs along the optimal boundary/monotonic/continuous path;
    on ties the diagonal step is preferred, then the step in x, then in y.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or len(x) == 0:
        raise ValueError(f"DTW needs a non-empty (n, D) query, got shape {x.shape}")
    ys = [np.asarray(y, dtype=np.float64) for y in ys]
    for y in ys:
        if y.ndim != 2 or len(y) == 0 or y.shape[1] != x.shape[1]:
            raise ValueError(f"DTW needs non-empty (m, {x.shape[1]}) sequences, got shape {y.shape}")
    if not ys:
        return np.zeros(0), []
    # Split the batch so the step table stays bounded.
    order = np.argsort([len(y) for y in ys])
    costs = np.empty(len(ys))
    paths: list[Any] = [None] * len(ys)
    start = 0
    while start < len(order):
        stop = start + 1
        while stop < len(order) and len(x) * (stop + 1 - start) * len(ys[order[stop]]) <= _MAX_STEP_BYTES:
            stop += 1
        sel = order[start:stop]
        c, p = _dtw_batch(x, [ys[s] for s in sel])
        costs[sel] = c
        for s, pp in zip(sel, p):
            paths[s] = pp
        start = stop
    return costs, paths


def dtw_path(x: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    """DTW of x (n, D) and y (m, D): (total L2 cost, path (L, 2) of (i, j))."""
    costs, paths = dtw_batch(x, [y])
    return float(costs[0]), paths[0]


# ---------------------------------------------------------------------------
# CCA


def cca_projections(
    x: np.ndarray, y: np.ndarray, n_components: int = CCA_COMPONENTS, reg: float = CCA_REG
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Regularized CCA between paired frames x (L, Dx) and y (L, Dy).

    Covariances are shrunk towards a multiple of the identity:
    C_xx(r) = (1 - r) C_xx + r (tr C_xx / Dx) I, same for y, r = ``reg`` in [0, 1].
    r = 0 is plain CCA (needs L well above D), r = 1 makes the projections
    orthonormal rotations of the cross-covariance's singular vectors (keeps
    the features' scale). The canonical directions are the top singular
    vectors of C_xx^{-1/2} C_xy C_yy^{-1/2}.

    Returns (A (Dx, c), B (Dy, c), mean_x, mean_y, correlations (c,)),
    c = min(n_components, Dx, Dy); project with (x - mean_x) @ A.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 2 or y.ndim != 2 or len(x) != len(y) or len(x) < 2:
        raise ValueError(f"CCA needs paired (L, D) arrays with L >= 2, got {x.shape} and {y.shape}")
    if not 0.0 <= reg <= 1.0:
        raise ValueError(f"CCA regularization must be in [0, 1], got {reg}")
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    n = len(x)
    cxx = xc.T @ xc / n
    cyy = yc.T @ yc / n
    cxy = xc.T @ yc / n

    def inv_sqrt(c: np.ndarray) -> np.ndarray:
        dim = c.shape[0]
        tr = np.trace(c) / dim
        if tr <= 0:
            tr = 1.0
        cr = (1.0 - reg) * c + reg * tr * np.eye(dim)
        w, v = np.linalg.eigh(cr)
        w = np.maximum(w, tr * 1e-12)
        return (v / np.sqrt(w)) @ v.T

    wx = inv_sqrt(cxx)
    wy = inv_sqrt(cyy)
    u, s, vt = np.linalg.svd(wx @ cxy @ wy)
    c = min(n_components, x.shape[1], y.shape[1])
    a = wx @ u[:, :c]
    b = wy @ vt[:c].T
    return a, b, mx, my, s[:c]


def cca_distance(
    x_aligned: np.ndarray, y_aligned: np.ndarray, n_components: int = CCA_COMPONENTS, reg: float = CCA_REG
) -> tuple[float, float, float]:
    """Distance of two time-aligned sequences (L, D) after CCA.

    Returns (S, S1, S2): S1 = mean over the L frames of ||x'_t A - y'_t B||,
    S2 = the same over the L-1 frame differences, S = (S1 + S2) / 2.
    With reg = None... see ``cca_projections`` for the projection.
    """
    a, b, mx, my, _ = cca_projections(x_aligned, y_aligned, n_components, reg)
    px = (x_aligned - mx) @ a
    py = (y_aligned - my) @ b
    s1 = float(np.linalg.norm(px - py, axis=1).mean())
    if len(px) > 1:
        s2 = float(np.linalg.norm(np.diff(px, axis=0) - np.diff(py, axis=0), axis=1).mean())
    else:
        s2 = 0.0
    return 0.5 * (s1 + s2), s1, s2


def _pad(seqs: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Stack (L_c, D) arrays into (C, L_max, D) zero-padded plus a (C, L_max) mask."""
    lengths = np.array([len(a) for a in seqs])
    out = np.zeros((len(seqs), int(lengths.max()), seqs[0].shape[1]))
    for c, a in enumerate(seqs):  # per candidate (tens), not per frame
        out[c, : len(a)] = a
    return out, np.arange(out.shape[1])[None, :] < lengths[:, None]


@dataclass(frozen=True)
class DistanceParams:
    """How the distance S of two DTW-aligned sequences is computed.

    spatial : "cca" (project both with regularized CCA first, method.md 1.6)
        or "none" (compare the scaled features directly)
    velocity : include S2, the frame-difference term: S = (S1 + S2) / 2;
        False: S = S1
    norm : "n+m" (divide the sums by the two clips' lengths added) or "path"
        (by the path length L, and L - 1 for S2); either way long clips are
        not penalised for their length
    n_components, reg : CCA components and shrinkage (``cca_projections``)
    """

    # Defaults chosen on the HDM05 all-in protocol (docs/retrieval.md): CCA
    # and the S2 term both lowered R-precision there; n+m beat path length.
    spatial: str = "none"
    velocity: bool = False
    norm: str = "n+m"
    n_components: int = CCA_COMPONENTS
    reg: float = CCA_REG

    def __post_init__(self) -> None:
        if self.spatial not in ("cca", "none"):
            raise ValueError(f"unknown spatial alignment {self.spatial!r}; choose cca or none")
        if self.norm not in ("n+m", "path"):
            raise ValueError(f"unknown normalization {self.norm!r}; choose n+m or path")
        if not 0.0 <= self.reg <= 1.0:
            raise ValueError(f"CCA regularization must be in [0, 1], got {self.reg}")
        if self.n_components < 1:
            raise ValueError("CCA needs at least one component")

    def to_dict(self) -> dict:
        return {
            "spatial": self.spatial,
            "velocity": self.velocity,
            "norm": self.norm,
            "cca_components": self.n_components,
            "cca_reg": self.reg,
        }


DEFAULT_DISTANCE = DistanceParams()


def _batched_svd(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """U and V^T of stacked matrices (C, p, q). LAPACK's divide-and-conquer
    driver occasionally fails to converge on rank-deficient matrices (e.g. a
    joint angle component that is always zero); those are redone one by one
    with the slower but robust gesvd driver."""
    try:
        u, _, vt = np.linalg.svd(m)
        return u, vt
    except np.linalg.LinAlgError:
        import scipy.linalg

        pairs = [scipy.linalg.svd(a, lapack_driver="gesvd") for a in m]
        return np.stack([p[0] for p in pairs]), np.stack([p[2] for p in pairs])


def _cca_batch(x: np.ndarray, y: np.ndarray, mask: np.ndarray, n_components: int, reg: float) -> np.ndarray:
    """Projected differences (C, L_max, c) of padded aligned pairs (C, L_max, D)
    after regularized CCA per pair (zero on padding)."""
    m = mask[..., None].astype(np.float64)
    n = m.sum(axis=1)  # (C, 1)
    if np.any(n < 2):
        raise ValueError("CCA needs aligned sequences of at least 2 frames")
    mx = (x * m).sum(1) / n
    my = (y * m).sum(1) / n
    xc = (x - mx[:, None]) * m
    yc = (y - my[:, None]) * m
    xt = np.swapaxes(xc, 1, 2)
    cxx = (xt @ xc) / n[:, :, None]
    cyy = (np.swapaxes(yc, 1, 2) @ yc) / n[:, :, None]
    cxy = (xt @ yc) / n[:, :, None]

    def inv_sqrt(c: np.ndarray) -> np.ndarray:
        dim = c.shape[-1]
        tr = np.trace(c, axis1=1, axis2=2) / dim
        tr = np.where(tr > 0, tr, 1.0)[:, None, None]
        cr = (1.0 - reg) * c + reg * tr * np.eye(dim)
        w, v = np.linalg.eigh(cr)
        w = np.maximum(w, tr[:, :, 0] * 1e-12)
        return (v / np.sqrt(w)[:, None, :]) @ np.swapaxes(v, 1, 2)

    wx = inv_sqrt(cxx)
    wy = inv_sqrt(cyy)
    u, vt = _batched_svd(wx @ cxy @ wy)
    k = min(n_components, x.shape[2], y.shape[2])
    a = wx @ u[:, :, :k]
    b = wy @ np.swapaxes(vt[:, :k], 1, 2)
    return xc @ a - yc @ b


def aligned_distance_batch(
    xs: Sequence[np.ndarray],
    ys: Sequence[np.ndarray],
    params: DistanceParams = DEFAULT_DISTANCE,
    lengths_nm: np.ndarray | None = None,
) -> np.ndarray:
    """Distance S (C,) of DTW-aligned pairs xs[c], ys[c] (L_c, D), all at once.

    lengths_nm : (C,) n + m of the original clips, needed for norm "n+m".
    """
    x, mask = _pad([np.asarray(a, dtype=np.float64) for a in xs])
    y, _ = _pad([np.asarray(a, dtype=np.float64) for a in ys])
    if params.spatial == "cca":
        diff = _cca_batch(x, y, mask, params.n_components, params.reg)
    else:
        diff = (x - y) * mask[..., None]
    path_len = mask.sum(1).astype(np.float64)
    sum1 = np.linalg.norm(diff, axis=2).sum(1)
    sum2 = (np.linalg.norm(np.diff(diff, axis=1), axis=2) * mask[:, 1:]).sum(1)
    if params.norm == "path":
        s1 = sum1 / path_len
        s2 = sum2 / np.maximum(path_len - 1, 1)
    else:
        if lengths_nm is None:
            raise ValueError("norm 'n+m' needs the clip lengths")
        s1 = sum1 / lengths_nm
        s2 = sum2 / lengths_nm
    return 0.5 * (s1 + s2) if params.velocity else s1


def cca_distance_batch(
    xs: Sequence[np.ndarray], ys: Sequence[np.ndarray], n_components: int = CCA_COMPONENTS, reg: float = CCA_REG
) -> np.ndarray:
    """``cca_distance(xs[c], ys[c])[0]`` for every pair c at once, (C,): the
    same regularized CCA and S = (S1 + S2) / 2 over path length, with
    covariances, eigendecompositions and SVDs stacked over the pairs."""
    return aligned_distance_batch(xs, ys, DistanceParams("cca", True, "path", n_components, reg))


def plain_distance(x_aligned: np.ndarray, y_aligned: np.ndarray) -> tuple[float, float, float]:
    """Like ``cca_distance`` without the spatial alignment (identity projections)."""
    s1 = float(np.linalg.norm(x_aligned - y_aligned, axis=1).mean())
    s2 = (
        float(np.linalg.norm(np.diff(x_aligned, axis=0) - np.diff(y_aligned, axis=0), axis=1).mean())
        if len(x_aligned) > 1
        else 0.0
    )
    return 0.5 * (s1 + s2), s1, s2


# ---------------------------------------------------------------------------
# Query


def candidate_motions(
    index,
    query_scaled: np.ndarray,
    knn_k: int,
    min_count: int = 1,
    exclude: Iterable[int] | None = None,
    searcher: Any = None,
) -> tuple[np.ndarray, int]:
    """Motions owning any of the ``knn_k`` nearest poses of any query pose.

    Poses of excluded motions are not neighbours at all: the tree is asked
    for ``knn_k`` + (their pose count) neighbours and they are dropped, so
    each query pose keeps exactly its ``knn_k`` nearest allowed poses (a
    query that is itself in the database does not crowd out its neighbours).
    The neighbour count is doubled until at least ``min_count`` motions are
    found or every allowed pose is a neighbour. Returns (sorted motion
    indices, the neighbour count finally used). ``searcher``: an
    ``index.neighbours`` searcher over ``index.scaled`` used instead of the
    index's exact kd-tree.
    """
    excluded = np.zeros(index.n_motions, dtype=bool)
    if exclude is not None:
        ex = np.fromiter((int(e) for e in exclude), dtype=np.int64)
        excluded[ex] = True
    counts = np.diff(index.motion_start)
    n_excluded_poses = int(counts[excluded].sum())
    allowed_poses = index.n_poses - n_excluded_poses
    need = min(min_count, int((~excluded).sum()))
    q = np.atleast_2d(query_scaled)
    k = max(1, int(knn_k))
    while True:
        k_eff = min(k, allowed_poses)
        if k_eff <= 0:
            return np.zeros(0, dtype=np.int64), 0
        kq = min(k_eff + n_excluded_poses, index.n_poses)
        _, idx = index.knn(q, kq) if searcher is None else searcher.query(q, kq)
        own = index.pose_motion[idx]
        ok = ~excluded[own]
        # first k_eff allowed neighbours of every row (neighbours come sorted)
        keep = ok & (np.cumsum(ok, axis=1) <= k_eff)
        owners = np.unique(own[keep])
        if len(owners) >= need or k_eff >= allowed_poses:
            return owners.astype(np.int64), k_eff
        k *= 2


def rank_motions(
    index, query_scaled: np.ndarray, motion_ids: Sequence[int], params: DistanceParams = DEFAULT_DISTANCE
) -> np.ndarray:
    """Distance S (one per motion in ``motion_ids``) of the scaled query
    (T, D) to each listed database motion: DTW path, then ``params``."""
    motion_ids = list(motion_ids)
    if not motion_ids:
        return np.zeros(0)
    q = np.asarray(query_scaled, dtype=np.float64)
    ys = [index.motion_features(i, scaled=True) for i in motion_ids]
    _, paths = dtw_batch(q, ys)
    xas = [q[p[:, 0]] for p in paths]
    yas = [np.asarray(y, dtype=np.float64)[p[:, 1]] for y, p in zip(ys, paths)]
    nm = np.array([len(q) + len(y) for y in ys], dtype=np.float64)
    return aligned_distance_batch(xas, yas, params, nm)


def query_motion(
    index,
    query_features_raw: np.ndarray,
    k: int = 10,
    knn_k: int = 16,
    exclude: Iterable[int] | None = None,
    params: DistanceParams = DEFAULT_DISTANCE,
    return_all: bool = False,
    searcher: Any = None,
) -> list[dict]:
    """The k database motions most similar to a query motion, best first.

    index : TorqueIndex
    query_features_raw : (T, D) raw features computed with the index's config
    k : motions to return; knn_k : neighbours per query pose for the candidates
    exclude : motion indices never returned (e.g. the query itself)
    params : how S is computed (DistanceParams; the default is the setting
        chosen on the HDM05 all-in evaluation, docs/retrieval.md)
    return_all : return every candidate ranked, not only the best k
    searcher : an ``index.neighbours`` searcher over ``index.scaled`` for the
        kNN stage (default: the index's exact kd-tree)
    Returns a list of dicts: motion (name), label, source, distance (S), index
    (motion index in the database).
    """
    q = np.asarray(query_features_raw)
    if q.ndim != 2 or q.shape[1] != index.n_dims:
        raise ValueError(f"query features must be (T, {index.n_dims}), got shape {q.shape}")
    if len(q) == 0:
        raise ValueError("query has no frames")
    qs = index.scale_features(q)
    cands, _ = candidate_motions(index, qs, knn_k, min_count=k, exclude=exclude, searcher=searcher)
    dist = rank_motions(index, qs, cands, params)
    order = np.argsort(dist, kind="stable")
    if not return_all:
        order = order[:k]
    results = []
    for o in order:
        m = index.motions[int(cands[o])]
        results.append(
            {
                "motion": m.get("name"),
                "label": m.get("label"),
                "source": m.get("source"),
                "distance": float(dist[o]),
                "index": int(cands[o]),
            }
        )
    return results
