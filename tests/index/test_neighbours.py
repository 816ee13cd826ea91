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
