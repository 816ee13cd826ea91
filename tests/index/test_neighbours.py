"""The search structures of index.neighbours against brute force: shapes,
exactness where promised, the eps and PCA bounds, the optional faiss HNSW."""

from __future__ import annotations

import numpy as np
import pytest

from torquematch.index import neighbours


def _data(n: int = 3000, d: int = 12, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Correlated data (a few strong directions, like pose features) and queries near it."""
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(d, d)) * np.geomspace(3.0, 0.05, d)[:, None]
    x = (rng.normal(size=(n, d)) @ basis).astype(np.float32)
    q = x[rng.integers(0, n, 50)] + 0.1 * rng.normal(size=(50, d))
    return x, q


def _brute(x: np.ndarray, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    d = np.linalg.norm(q[:, None, :] - x[None].astype(np.float64), axis=2)
    idx = np.argsort(d, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(d, idx, axis=1), idx


@pytest.mark.parametrize("k", [1, 16])
def test_exact_kdtree_equals_brute_force(k):
    x, q = _data()
    dist, idx = neighbours.build(x, "exact").query(q, k)
    bd, bi = _brute(x, q, k)
    assert dist.shape == idx.shape == (len(q), k) and dist.dtype == np.float64 and idx.dtype == np.int64
    np.testing.assert_allclose(dist, bd, rtol=1e-5, atol=1e-5)
    assert neighbours.recall_at_k(idx, bi) == 1.0


def test_single_query_row_and_k_clamped():
    x, q = _data(n=10)
    dist, idx = neighbours.build(x, "pca", n_components=3).query(q[0], 50)
    assert dist.shape == (1, 10) and sorted(idx[0]) == list(range(10))
    with pytest.raises(ValueError, match="queries must be"):
        neighbours.build(x, "exact").query(np.zeros((2, 5)), 3)
    with pytest.raises(ValueError, match="unknown search method"):
        neighbours.build(x, "ball")


def test_eps_bound_holds():
    x, q = _data()
    eps = 1.0
    dist, _ = neighbours.build(x, "eps", eps=eps).query(q, 16)
    bd, _ = _brute(x, q, 16)
    # cKDTree's guarantee: the i-th returned neighbour is within (1 + eps) of the true i-th.
    assert np.all(dist <= (1 + eps) * bd + 1e-6)
    assert np.all(dist >= bd - 1e-6)


def test_pca_reranked_distances_are_exact_and_certify_makes_it_exact():
    x, q = _data()
    s = neighbours.build(x, "pca", n_components=3, candidates=1.5)
    bd, bi = _brute(x, q, 16)
    dist, idx = s.query(q, 16)
    # Re-ranking reports true full-dimensional distances of what it returns ...
    true = np.linalg.norm(x[idx].astype(np.float64) - q[:, None, :], axis=2)
    np.testing.assert_allclose(dist, true, rtol=1e-9)
    assert np.all(np.diff(dist, axis=1) >= 0)
    # ... and with 3 of 12 dimensions and few candidates it misses some neighbours,
    loose = neighbours.recall_at_k(idx, bi)
    assert loose < 1.0
    # which the projection's lower bound finds again.
    dist_c, idx_c = s.query(q, 16, certify=True)
    np.testing.assert_allclose(dist_c, bd, rtol=1e-5, atol=1e-5)


def test_pca_with_all_components_is_exact():
    x, q = _data()
    _, idx = neighbours.build(x, "pca", n_components=12, candidates=1).query(q, 8)
    _, bi = _brute(x, q, 8)
    assert neighbours.recall_at_k(idx, bi) == 1.0


def test_faiss_hnsw_recall():
    pytest.importorskip("faiss", reason="faiss-cpu not installed (optional extra torquematch[ann])")
    x, q = _data()
    dist, idx = neighbours.build(x, "hnsw", m=16, ef_search=64).query(q, 16)
    _, bi = _brute(x, q, 16)
    assert dist.shape == (len(q), 16)
    assert neighbours.recall_at_k(idx, bi) >= 0.9


def test_hnsw_without_faiss_says_how_to_install(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_faiss(name, *a, **kw):
        if name == "faiss":
            raise ImportError("no faiss")
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_faiss)
    with pytest.raises(neighbours.MissingDependency, match=r"torquematch\[ann\]"):
        neighbours.build(np.zeros((5, 3), dtype=np.float32), "hnsw")


def test_query_motion_with_a_searcher_gives_the_exact_result(sample_dir):
    from torquematch.index.build import compute_features
    from torquematch.index.features import FeatureConfig
    from torquematch.index.search import query_motion
    from torquematch.index.store import TorqueIndex

    cfg = FeatureConfig()
    feats, recs, _ = compute_features([sample_dir / "hdm05"], cfg, jobs=1, progress=None)
    index = TorqueIndex.from_features(feats, recs, cfg)
    exact = query_motion(index, feats[0], k=5, exclude=[0])
    s = neighbours.build(index.scaled, "pca", n_components=6)
    with_pca = query_motion(index, feats[0], k=5, exclude=[0], searcher=s)
    assert [r["index"] for r in with_pca] == [r["index"] for r in exact]


def test_faiss_hnsw_round_trips_through_bytes():
    pytest.importorskip("faiss", reason="faiss-cpu not installed (optional extra torquematch[ann])")
    from torquematch.index.neighbours import HNSWSearcher

    x, q = _data()
    s = neighbours.build(x, "hnsw", m=8, ef_search=32)
    blob = s.to_bytes()
    assert blob.dtype == np.uint8 and blob.ndim == 1
    again = HNSWSearcher.from_bytes(x, blob, ef_search=32)
    for a, b in zip(s.query(q, 8), again.query(q, 8)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="stored HNSW graph"):
        HNSWSearcher.from_bytes(x[:100], blob)


def test_auto_resolves_by_what_is_installed(monkeypatch):
    x, q = _data(n=500)
    monkeypatch.setattr(neighbours, "have_faiss", lambda: False)
    assert neighbours.resolve_method("auto") == ("eps", {"eps": neighbours.AUTO_EPS})
    s = neighbours.build(x)
    assert isinstance(s, neighbours.KDTreeSearcher) and s.eps == neighbours.AUTO_EPS
    assert neighbours.resolve_method("exact") == ("exact", {})
    monkeypatch.setattr(neighbours, "have_faiss", lambda: True)
    assert neighbours.resolve_method("auto")[0] == "hnsw"


# -- warm start from the previous frame (WarmStart) ---------------------------


def test_next_poses_stay_inside_their_motion():
    nxt = neighbours.next_poses(np.array([0, 3, 3, 5]))  # motions of 3, 0 and 2 poses
    assert nxt.tolist() == [1, 2, 2, 4, 4]


def test_merge_candidates_keeps_every_true_neighbour_once():
    x, q = _data(n=500)
    bd, bi = _brute(x, q, 8)
    # half the true neighbours from a "search", the rest (and repeats, and gaps) as candidates
    got_d, got_i = bd[:, :4].copy(), bi[:, :4].copy()
    cand = np.concatenate([bi[:, 2:], bi[:, :2], np.full((len(q), 3), -1)], axis=1)
    d, i = neighbours.merge_candidates(q, x, got_d, got_i, cand, 8)
    assert np.array_equal(i, bi) and np.allclose(d, bd, atol=1e-5)
    # too few distinct poses: the rest is missing (-1, inf), never a repeat
    d, i = neighbours.merge_candidates(q, x, got_d[:, :1], got_i[:, :1], got_i[:, :1], 3)
    assert np.all(i[:, 1:] == -1) and np.all(np.isinf(d[:, 1:])) and np.array_equal(i[:, 0], bi[:, 0])


def _walks(x: np.ndarray, starts: np.ndarray, n_streams: int = 6, frames: int = 60, seed: int = 1) -> np.ndarray:
    """(n_streams, frames, D) queries that walk along the data's motions with noise,
    like a stream moving through poses close to the index's."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_streams):
        m = rng.integers(0, len(starts) - 1)
        a, b = starts[m], starts[m + 1]
        t = np.clip(a + np.arange(frames) % (b - a), a, b - 1)
        out.append(x[t] + 0.2 * rng.normal(size=(frames, x.shape[1])))
    return np.stack(out)


@pytest.mark.parametrize("rotate", [False, True])
def test_warm_start_exact_equals_plain_query(rotate):
    x, _ = _data(n=4000)
    starts = np.arange(0, 4001, 100)  # 40 motions of 100 poses
    walks = _walks(x, starts)
    base = neighbours.build(x, "exact", rotate=rotate)
    warm = neighbours.WarmStart(base, starts)
    prev = None
    for t in range(walks.shape[1]):
        d0, i0 = base.query(walks[:, t], 16)
        d1, i1 = warm.query_warm(walks[:, t], 16, prev)
        np.testing.assert_allclose(d1, d0, rtol=1e-12, atol=1e-12)
        assert all(set(a) == set(b) for a, b in zip(i0, i1))
        prev = i1
    _, bi = _brute(x, walks[:, -1], 16)
    assert neighbours.recall_at_k(prev, bi) == 1.0
    assert warm.name == base.name + " warm"


def test_warm_start_with_eps_keeps_the_guarantee_and_adds_neighbours():
    x, _ = _data(n=4000)
    starts = np.arange(0, 4001, 100)
    walks = _walks(x, starts, seed=2)
    eps = 2.0
    base = neighbours.build(x, "eps", eps=eps)
    gains = []
    for bound in (True, False):
        warm = neighbours.WarmStart(base, starts, bound=bound)
        prev = None
        for t in range(walks.shape[1]):
            q = walks[:, t]
            bd, bi = _brute(x, q, 16)
            d1, i1 = warm.query_warm(q, 16, prev)
            # each returned distance true, the k-th within (1 + eps) of the true k-th, no pose twice
            np.testing.assert_allclose(d1, np.linalg.norm(x[i1].astype(np.float64) - q[:, None], axis=2), rtol=1e-6)
            assert np.all(d1[:, -1] <= (1 + eps) * bd[:, -1] + 1e-6)
            assert all(len(set(r)) == 16 for r in i1)
            if not bound:  # the merge alone: never fewer true neighbours than the plain eps query
                _, i0 = base.query(q, 16)
                gains.append(neighbours.recall_at_k(i1, bi) - neighbours.recall_at_k(i0, bi))
                assert gains[-1] >= 0
            prev = i1
    assert sum(gains) > 0  # and on a walk the successors do add some


def test_warm_start_refuses_a_mismatched_index():
    x, q = _data(n=100)
    with pytest.raises(ValueError, match="motion_start covers"):
        neighbours.WarmStart(neighbours.build(x, "exact"), np.array([0, 50]))
    warm = neighbours.WarmStart(neighbours.build(x, "exact"), np.array([0, 100]))
    with pytest.raises(ValueError, match="prev has"):
        warm.query_warm(q[:3], 4, np.zeros((2, 4), dtype=np.int64))
    d, i = warm.query_warm(q[:3], 4, None)  # no previous frame: the plain query
    assert i.shape == (3, 4)


def _real_streams(hdm05_dir, index_glob: list[str], stream_glob: str, every: int = 1, stream_every: int = 1):
    """(index, streams): a T30 index of the clips matching index_glob (every
    ``every``-th), and the scaled features of the clips matching stream_glob
    (another actor), each a stream of consecutive feature frames."""
    from torquematch.index.features import FeatureConfig, batch_features
    from torquematch.index.io import load_motion
    from torquematch.index.store import TorqueIndex

    cfg = FeatureConfig(feature_set="T30")
    files = sorted(p for g in index_glob for p in hdm05_dir.glob(g))[::every]
    feats = [batch_features(load_motion(p), cfg) for p in files]
    motions = [dict(name=p.stem, n_frames=len(f)) for p, f in zip(files, feats)]
    index = TorqueIndex.from_features(feats, motions, cfg)
    held = sorted(hdm05_dir.glob(stream_glob))[::stream_every]
    streams = [index.scale_features(batch_features(load_motion(p), cfg)) for p in held]
    return index, streams


def _check_warm_equals_plain(index, streams) -> int:
    base = neighbours.build(index.scaled, "exact")
    warm = neighbours.WarmStart(base, index.motion_start)
    n = 0
    for s in streams:
        prev = None
        for x in s:
            d0, i0 = base.query(x, 16)
            d1, i1 = warm.query_warm(x, 16, prev)
            np.testing.assert_allclose(d1, d0, rtol=1e-12, atol=1e-12)
            assert set(i1[0]) == set(i0[0])
            prev, n = i1, n + 1
    return n


def test_warm_start_equals_plain_on_real_sample_streams(sample_dir):
    index, streams = _real_streams(sample_dir / "hdm05", ["HDM_bd_*.amc", "HDM_bk_*.amc"], "HDM_dg_*.amc")
    assert _check_warm_equals_plain(index, streams) > 300


def test_warm_start_equals_plain_on_real_shared_streams(shared_data):
    hdm = shared_data / "hdm05"
    index, streams = _real_streams(hdm, ["HDM_bd_*.amc", "HDM_bk_*.amc"], "HDM_dg_*.amc", stream_every=6)
    assert index.n_poses > 6000 and _check_warm_equals_plain(index, streams) > 300


# -- the two-level "cover" search ---------------------------------------------------------------


def _dup_data(n: int = 2500, d: int = 12, seed: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """_data with near-duplicate runs (consecutive-frame-like walks), the structure the cover exploits."""
    x, q = _data(n // 5, d, seed)
    rng = np.random.default_rng(seed)
    walks = x[:, None, :] + np.cumsum(0.05 * rng.normal(size=(len(x), 5, d)), axis=1)
    return walks.reshape(-1, d).astype(np.float32), q


def test_cover_keeps_every_pose_within_radius_and_the_cap():
    x, _ = _dup_data()
    reps, rep_of = neighbours.cover_poses(x, radius=0.5, cap=8, refine=0)  # the greedy cover alone
    neighbours.check_cover(reps, rep_of, len(x))
    gap = np.linalg.norm(x.astype(np.float64) - x[reps][rep_of], axis=1)
    assert gap.max() <= 0.5 * (1 + 1e-6)
    assert np.bincount(rep_of).max() <= 8
    assert len(reps) < len(x) / 2  # the duplicates share representatives
    with pytest.raises(ValueError, match="own group"):
        bad = rep_of.copy()
        bad[reps[0]] = (rep_of[reps[0]] + 1) % len(reps)
        neighbours.check_cover(reps, bad, len(x))


def test_refined_cover_groups_are_tighter_and_valid():
    """k-means passes after the greedy cover: still a valid cover, each representative its group's
    member nearest the group mean, members nearer their mean than in the greedy groups, reproducible."""
    x, _ = _data(n=3000, d=6)  # smooth data: greedy balls overlap (the walks of _dup_data are groups already)
    greedy = neighbours.cover_poses(x, radius=1.0, cap=16, refine=0)
    reps, rep_of = neighbours.cover_poses(x, radius=1.0, cap=16, refine=3)
    neighbours.check_cover(reps, rep_of, len(x))
    xd = x.astype(np.float64)

    def spread(ro):
        c = neighbours.cover_centers(x, ro, int(ro.max()) + 1)
        np.testing.assert_allclose(c[0], xd[ro == 0].mean(axis=0), rtol=1e-5, atol=1e-5)
        return np.linalg.norm(xd - c[ro], axis=1), c

    d_greedy, _ = spread(greedy[1])
    d, c = spread(rep_of)
    assert d.mean() < 0.95 * d_greedy.mean()
    for g in range(0, len(reps), max(1, len(reps) // 50)):
        members = np.flatnonzero(rep_of == g)
        assert d[reps[g]] == d[members].min()
    again = neighbours.cover_poses(x, radius=1.0, cap=16, refine=3)
    np.testing.assert_array_equal(again[1], rep_of)
    np.testing.assert_array_equal(again[0], reps)


@pytest.mark.parametrize("centers", ["mean", "reps"])
def test_cover_centers_mean_or_reps_certify_exactly(centers):
    x, q = _dup_data()
    s = neighbours.build(x, "cover", radius=0.6, cap=16, reps_k=3, eps=1.0, centers=centers)
    assert s.tree.n == len(s.reps)
    bd, bi = _brute(x, q, 16)
    d1, i1 = s.query(q, 16, certify=True)
    np.testing.assert_allclose(d1, bd, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="centers"):
        neighbours.build(x, "cover", centers="median")


@pytest.mark.parametrize("refine", [0, 2])
def test_cover_compiled_rerank_equals_numpy_bit_for_bit(refine):
    """The numba re-rank (extra ``fast``) and the numpy one: the same poses and distances, ties
    (exactly repeated poses) broken the same way (by pose index), with a bound and certified too."""
    pytest.importorskip("numba")
    from torquematch.index import spring_kernel

    x, q = _dup_data()
    x[-200:] = x[:200]  # exact duplicates: equal distances
    q = np.vstack([q, x[:20].astype(np.float64)])
    old = spring_kernel.mode()
    try:
        for kw in ({}, {"bound": 1.5}):
            s = neighbours.build(x, "cover", radius=0.6, cap=16, reps_k=4, eps=1.0, refine=refine, **kw)
            out = {}
            for mode in ("numpy", "numba"):
                spring_kernel.set_mode(mode)
                out[mode] = [s.query(q, k) for k in (1, 16)] + [s.query(q, 16, certify=True)]
            assert neighbours.cover_kernel() is not None  # the compiled one did run
            for (d0, i0), (d1, i1) in zip(out["numpy"], out["numba"]):
                np.testing.assert_array_equal(i0, i1)
                np.testing.assert_array_equal(d0, d1)
            d, i = out["numba"][1]
            step = np.diff(np.where(np.isfinite(d), d, 1e300), axis=1)
            assert np.all(step >= 0) and np.all(np.isfinite(d) == (i >= 0))
            tie = (step == 0) & (i[:, 1:] >= 0)
            assert tie.any() and np.all(i[:, 1:][tie] > i[:, :-1][tie])  # ties: the lower pose first
    finally:
        spring_kernel.set_mode(old)


@pytest.mark.parametrize("leafsize", [2, 16])
def test_compiled_tree_search_returns_ckdtrees_neighbours(leafsize):
    """``_cover_jit.search``'s tree walk over ``flat_tree`` walks cKDTree's own tree as its query does:
    the same neighbour set for every row, at eps 0 and > 0, with an upper bound, and on heavy ties
    (repeated and rounded points: the same heap, so the same one of equal points is kept). Every
    point is its own group, and all kmax centres found are kept: the re-rank returns the walk's set."""
    pytest.importorskip("numba")
    from scipy.spatial import cKDTree

    from torquematch.index import _cover_jit

    rng = np.random.default_rng(4)
    x, q = _dup_data()
    tied = np.round(rng.normal(size=(1500, 5)), 1)
    tied[-300:] = tied[:300]
    for pts, qq in ((x.astype(np.float64), q), (x, q), (tied, np.round(rng.normal(size=(400, 5)), 1))):
        tree = cKDTree(np.asarray(pts, dtype=np.float64), leafsize=leafsize, balanced_tree=False)
        flat = neighbours.flat_tree(tree, pts)
        n = len(pts)
        singles = (np.ascontiguousarray(pts), np.arange(n + 1), np.arange(n))  # grouped rows, start, order
        for kmax, eps, ub in ((1, 0.0, np.inf), (16, 0.0, np.inf), (32, 1.0, np.inf), (40, 2.0, 1.5)):
            _, want = tree.query(qq, k=list(range(1, kmax + 1)), eps=eps, distance_upper_bound=ub)
            d2 = np.empty((len(qq), kmax))
            got = np.empty((len(qq), kmax), dtype=np.int64)
            _cover_jit.search(*flat, kmax, 1.0 / (1.0 + eps) ** 2, ub * ub, singles[0], np.ascontiguousarray(qq),
                              singles[1], singles[2], np.inf, d2, got)  # fmt: skip
            got[got < 0] = n  # none found: -1 here, cKDTree's n
            for a, b in zip(want, got):
                assert np.array_equal(np.sort(a), np.sort(b))


@pytest.mark.parametrize("k", [1, 16])
def test_cover_certified_equals_brute_force(k):
    x, q = _dup_data()
    # few representatives asked and a loose tree: the plain query misses neighbours, certify must not
    s = neighbours.build(x, "cover", radius=0.6, cap=16, reps_k=2, eps=2.0)
    bd, bi = _brute(x, q, k)
    d0, i0 = s.query(q, k)
    d1, i1 = s.query(q, k, certify=True)
    assert d1.shape == i1.shape == (len(q), k) and i1.dtype == np.int64
    np.testing.assert_allclose(d1, bd, rtol=1e-5, atol=1e-5)
    assert neighbours.recall_at_k(i1, bi) == 1.0
    assert np.all(d0 >= bd - 1e-6)  # the plain query's distances are exact ones of real poses
    if k == 16:
        assert neighbours.recall_at_k(i0, bi) < 1.0  # so the certified pass had something to fix


def test_cover_bound_pads_far_rows():
    x, q = _dup_data()
    far = np.vstack([q[:3], x[:1] + 1e3])  # the last row is far from every pose
    s = neighbours.build(x, "cover", radius=0.5, bound=2.0)
    d, i = s.query(far, 16)
    assert np.all(i[-1] == -1) and np.all(np.isinf(d[-1]))
    assert np.all((i[:-1] >= 0) == np.isfinite(d[:-1])) and np.all(d[np.isfinite(d)] <= 2.0)
    bd, bi = _brute(x, far[:-1], 16)
    d1, i1 = s.query(far, 16, certify=True)  # exact within the bound
    keep = bd <= 2.0
    np.testing.assert_allclose(d1[:-1][keep], bd[keep], rtol=1e-5, atol=1e-5)
    assert np.all(np.isinf(d1[:-1][~keep])) and np.all(i1[-1] == -1)


def _check_cover_on_streams(index, streams, min_recall: float) -> float:
    """Certified cover == exact kd-tree on every frame; the default's recall@16 at least min_recall."""
    exact = neighbours.build(index.scaled, "exact")
    cover = neighbours.cover_poses(index.scaled)
    plain = neighbours.build(index.scaled, "cover", cover=cover)
    sure = neighbours.build(index.scaled, "cover", cover=cover, certify=True)
    q = np.concatenate(streams).astype(np.float64)
    de, ie = exact.query(q, 17)
    untied = de[:, 16] - de[:, 15] > 1e-6  # the 16 nearest are one set unless the 16th ties the 17th
    de, ie = de[:, :16], ie[:, :16]
    dc, ic = sure.query(q, 16)
    np.testing.assert_allclose(dc, de, rtol=1e-6, atol=1e-6)
    assert untied.mean() > 0.5
    assert all(set(a) == set(b) for a, b, u in zip(ic, ie, untied) if u)
    _, ip = plain.query(q, 16)
    recall = neighbours.recall_at_k(ip, ie)
    assert recall >= min_recall, recall
    return recall


def test_cover_on_real_sample_streams(sample_dir):
    index, streams = _real_streams(sample_dir / "hdm05", ["HDM_bd_*.amc", "HDM_bk_*.amc"], "HDM_dg_*.amc")
    _check_cover_on_streams(index, streams, 0.9)


def test_cover_on_real_shared_streams(shared_data):
    hdm = shared_data / "hdm05"
    index, streams = _real_streams(hdm, ["HDM_bd_*.amc", "HDM_bk_*.amc"], "HDM_dg_*.amc", stream_every=6)
    assert index.n_poses > 6000
    _check_cover_on_streams(index, streams, 0.9)


def test_cover_round_trips_through_the_index_file(tmp_path, sample_dir):
    from torquematch.index.build import store_search_cover
    from torquematch.index.errors import IndexFileError
    from torquematch.index.store import load_index, save_index

    index, _ = _real_streams(sample_dir / "hdm05", ["HDM_bd_*.amc"], "HDM_dg_*.amc")
    old = save_index(index, tmp_path / "old.tqm")  # no cover: what an older build wrote
    loaded = load_index(old)
    assert loaded.search_cover is None and "search" not in loaded.metadata
    store_search_cover(index)
    new = load_index(save_index(index, tmp_path / "new.tqm"))
    for a, b in zip(new.search_cover, index.search_cover):
        np.testing.assert_array_equal(a, b)
    assert new.search_cover_settings == index.search_cover_settings
    # the matcher uses the stored cover, and computes the same one for the old file
    from torquematch.stream.matcher import MatcherConfig, prepare

    cfg = MatcherConfig(search="cover", search_cover_min_ratio=0)  # the sample is small: no ratio rule
    s_new, s_old = prepare(new, cfg).search, prepare(loaded, cfg).search
    assert s_new.reps is new.search_cover[0]
    np.testing.assert_array_equal(s_old.rep_of, s_new.rep_of)
    reps, rep_of = index.search_cover
    index.search_cover = (reps, np.where(rep_of == 0, len(reps), rep_of))  # a pose without a valid group
    with pytest.raises(IndexFileError, match="inconsistent kNN cover"):
        load_index(save_index(index, tmp_path / "bad.tqm"))


def test_an_edit_keeps_a_stored_cover_valid(sample_dir):
    """`add`/`remove` (edit.with_matching) redo the stored cover for the new poses."""
    from torquematch.index.build import store_search_cover
    from torquematch.index.edit import remove_motions, with_matching

    index, _ = _real_streams(sample_dir / "hdm05", ["HDM_bd_*.amc", "HDM_bk_*.amc"], "HDM_dg_*.amc")
    store_search_cover(index)
    new = with_matching(remove_motions(index, [index.motions[0]["name"]]), index)
    assert new.n_poses < index.n_poses and new.search_cover is not None
    neighbours.check_cover(*new.search_cover, new.n_poses)
    assert new.search_cover_settings == index.search_cover_settings


def test_an_edit_of_an_unrefined_cover_stays_unrefined(sample_dir):
    """A cover stored before the k-means passes (settings without "refine") is redone as it was."""
    from torquematch.index.build import store_search_cover

    index, _ = _real_streams(sample_dir / "hdm05", ["HDM_bd_*.amc"], "HDM_dg_*.amc")
    store_search_cover(index, {"radius": 0.5, "cap": 32, "seed": 0})
    assert index.search_cover_settings["refine"] == 0
    greedy = neighbours.cover_poses(index.scaled, 0.5, 32, refine=0)
    np.testing.assert_array_equal(index.search_cover[1], greedy[1])
    store_search_cover(index, {"radius": 1.0, "refine": 2})
    assert index.search_cover_settings["refine"] == 2
    refined = neighbours.cover_poses(index.scaled, 1.0, 32, refine=2)
    np.testing.assert_array_equal(index.search_cover[1], refined[1])


def test_cover_warm_makes_the_compiled_path_ready_outside_a_query():
    """``warm`` (serve's on_ready) makes the grouped rows before the first query; in "numpy"
    mode it holds no copy. The neighbours after it are the same as without it."""
    from torquematch.index import spring_kernel

    x, q = _dup_data()
    old = spring_kernel.mode()
    try:
        spring_kernel.set_mode("numpy")
        s = neighbours.build(x, "cover", radius=0.6, cap=16, reps_k=4, eps=1.0)
        s.warm()
        assert s._grouped is None
        before = s.query(q, 16)
        spring_kernel.set_mode("auto")
        s.warm()
        assert s._grouped is not None and s._grouped.shape == x.shape
        np.testing.assert_array_equal(s._grouped, x[s.order])
        after = s.query(q, 16)
        np.testing.assert_array_equal(before[1], after[1])
        np.testing.assert_array_equal(before[0], after[0])
    finally:
        spring_kernel.set_mode(old)


def test_refined_cover_keeps_the_cap_on_repeated_poses():
    """2,000 copies of one pose (standing still) fill many greedy groups with one mean; the
    k-means passes must not merge them into one group of 2,000 (each query would re-rank it)."""
    rng = np.random.default_rng(3)
    x = np.vstack([np.tile(rng.normal(size=(1, 6)), (2000, 1)), rng.normal(size=(3000, 6))]).astype(np.float32)
    for refine, most in ((0, 33), (2, 32)):  # greedy: + the representative itself, past its cap copies
        reps, rep_of = neighbours.cover_poses(x, radius=0.5, cap=32, refine=refine)
        neighbours.check_cover(reps, rep_of, len(x))
        assert np.bincount(rep_of).max() <= most
    s = neighbours.build(x, "cover", cover=(reps, rep_of), refine=2, reps_k=4)
    d, i = s.query(x[:5].astype(np.float64), 16, certify=True)
    exact = neighbours.build(x, "exact").query(x[:5].astype(np.float64), 16)
    np.testing.assert_allclose(d, exact[0], rtol=1e-6, atol=1e-6)


def _covers_by_mode(x: np.ndarray, **kw) -> dict:
    """``cover_poses(x, **kw)`` in "numpy" mode (cKDTree's query, one and two threads) and in
    "numba" mode (the compiled greedy cover, one and two threads)."""
    from torquematch.index import spring_kernel

    old = spring_kernel.mode()
    out = {}
    try:
        for mode in ("numpy", "numba"):
            spring_kernel.set_mode(mode)
            assert (neighbours._cover_build_kernel() is not None) == (mode == "numba")
            for workers in (1, 2):
                out[mode, workers] = neighbours.cover_poses(x, workers=workers, **kw)
    finally:
        spring_kernel.set_mode(old)
    return out


def _assert_same_covers(out: dict) -> None:
    want = out["numpy", 1]
    neighbours.check_cover(*want, len(want[1]))
    for key, (reps, rep_of) in out.items():
        assert reps.dtype == rep_of.dtype == np.int64, key
        np.testing.assert_array_equal(reps, want[0], err_msg=str(key))
        np.testing.assert_array_equal(rep_of, want[1], err_msg=str(key))


@pytest.mark.parametrize("refine", [0, 2])
def test_cover_poses_compiled_equals_numpy_on_ties(refine):
    """The compiled greedy cover (``_cover_jit.balls`` + ``claim``) gives cKDTree's cover bit for
    bit, in one thread or two: on near-duplicate walks, on 40 exact copies of some poses (more than
    ``cap`` at distance 0: which ``cap`` of them a ball takes is the neighbour heap's choice) and on
    rounded points (many equal distances, some exactly at the radius)."""
    pytest.importorskip("numba")
    x, _ = _dup_data()
    copies = np.vstack([x] + [x[:50]] * 40)
    rounded = np.round(np.random.default_rng(5).normal(size=(3000, 5)), 1).astype(np.float32)
    for pts, radius, cap in ((x, 0.5, 8), (copies, 0.5, 32), (rounded, 0.5, 16), (rounded.astype(np.float64), 1.0, 4)):
        out = _covers_by_mode(pts, radius=radius, cap=cap, refine=refine)
        _assert_same_covers(out)
    assert np.bincount(out["numba", 2][1]).max() > 1  # the balls did group poses


def test_cover_poses_compiled_equals_numpy_on_real_poses(shared_data):
    """The same on real T30 poses: HDM05 clips of two actors and a mirrored-like copy of a third of
    them with their frames reversed (exact duplicates, another order), the default radius and cap."""
    pytest.importorskip("numba")
    from torquematch.index.features import FeatureConfig, batch_features
    from torquematch.index.io import load_motion
    from torquematch.index.store import TorqueIndex

    cfg = FeatureConfig(feature_set="T30")
    files = sorted((shared_data / "hdm05").glob("HDM_b*.amc"))[::3]
    feats = [batch_features(load_motion(p), cfg) for p in files]
    feats += [f[::-1] for f in feats[::3]]
    index = TorqueIndex.from_features(feats, [dict(name=str(i), n_frames=len(f)) for i, f in enumerate(feats)], cfg)
    out = _covers_by_mode(index.scaled, radius=neighbours.COVER_RADIUS, cap=neighbours.COVER_CAP, seed=0, refine=0)
    _assert_same_covers(out)
    assert len(out["numba", 1][0]) < index.n_poses / 2
