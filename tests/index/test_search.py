"""DTW against a brute-force reference, CCA on a known linear relation, and
the two-stage query on real sample clips."""

from __future__ import annotations

import numpy as np
import pytest

from torquematch.index.search import (
    candidate_motions,
    cca_distance,
    cca_projections,
    dtw_batch,
    dtw_path,
    query_motion,
)
from torquematch.index.store import TorqueIndex


def _brute_dtw(x: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    """O(nm) textbook DTW; ties prefer diagonal, then the step in x, then in y."""
    n, m = len(x), len(y)
    c = np.linalg.norm(x[:, None] - y[None], axis=2)
    d = np.full((n + 1, m + 1), np.inf)
    d[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            d[i, j] = c[i - 1, j - 1] + min(d[i - 1, j - 1], d[i - 1, j], d[i, j - 1])
    i, j = n, m
    path = [(i - 1, j - 1)]
    while (i, j) != (1, 1):
        steps = [(d[i - 1, j - 1], i - 1, j - 1), (d[i - 1, j], i - 1, j), (d[i, j - 1], i, j - 1)]
        k = int(np.argmin([s[0] for s in steps]))
        i, j = steps[k][1], steps[k][2]
        path.append((i - 1, j - 1))
    return float(d[n, m]), np.array(path[::-1])


def test_dtw_matches_brute_force_distance_and_path():
    rng = np.random.default_rng(7)
    for _ in range(12):
        n = int(rng.integers(1, 25))
        x = rng.normal(size=(n, 4))
        ys = [rng.normal(size=(int(rng.integers(1, 25)), 4)) for _ in range(5)]
        costs, paths = dtw_batch(x, ys)
        for y, c, p in zip(ys, costs, paths):
            bc, bp = _brute_dtw(x, y)
            assert c == pytest.approx(bc, rel=1e-9)
            np.testing.assert_array_equal(p, bp)
            # boundary, monotonic, continuous
            assert tuple(p[0]) == (0, 0) and tuple(p[-1]) == (n - 1, len(y) - 1)
            steps = np.diff(p, axis=0)
            assert np.all((steps >= 0) & (steps <= 1)) and np.all(steps.sum(1) >= 1)
            # the cost is the sum of local costs along the path
            assert c == pytest.approx(np.linalg.norm(x[p[:, 0]] - y[p[:, 1]], axis=1).sum(), rel=1e-9)


def test_dtw_of_time_warped_copy_is_zero():
    t = np.linspace(0, 1, 40)
    x = np.stack([np.sin(6 * t), np.cos(3 * t)], axis=1)
    y = np.repeat(x, 2, axis=0)  # every frame twice
    cost, path = dtw_path(x, y)
    # local costs come from |x|^2 + |y|^2 - 2 x.y: exact zeros become ~1e-8
    assert cost == pytest.approx(0.0, abs=1e-6) and len(path) == 80


def test_dtw_rejects_bad_shapes():
    with pytest.raises(ValueError, match="non-empty"):
        dtw_path(np.zeros((0, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"\(m, 3\)"):
        dtw_path(np.zeros((5, 3)), np.zeros((4, 2)))


def test_cca_recovers_a_linear_relation():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 5))
    mix = rng.normal(size=(5, 5))
    y = x @ mix + np.array([1.0, -2.0, 0.5, 3.0, 0.0])
    a, b, mx, my, corr = cca_projections(x, y, n_components=5, reg=0.0)
    np.testing.assert_allclose(corr, 1.0, atol=1e-8)
    np.testing.assert_allclose((x - mx) @ a, (y - my) @ b, atol=1e-6)
    s, s1, s2 = cca_distance(x, y, n_components=5, reg=0.0)
    assert s < 1e-6 and s1 < 1e-6 and s2 < 1e-6
    # an unrelated sequence is far, and a noisy relation in between
    z = rng.normal(size=(400, 5))
    far = cca_distance(x, z, n_components=5, reg=0.0)[0]
    mid = cca_distance(x, y + 0.5 * rng.normal(size=y.shape), n_components=5, reg=0.0)[0]
    assert 0.1 < mid < far
    # only one direction related: the first canonical correlation finds it
    w = np.column_stack([x[:, 0] * 2.0 + 1.0, rng.normal(size=(400, 3))])
    _, _, _, _, c2 = cca_projections(x, w, n_components=2, reg=0.0)
    assert c2[0] == pytest.approx(1.0, abs=1e-8) and c2[1] < 0.3


def test_cca_regularization_bounds():
    x = np.random.default_rng(1).normal(size=(20, 3))
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        cca_projections(x, x, reg=1.5)
    with pytest.raises(ValueError, match="L >= 2"):
        cca_projections(x[:1], x[:1])


@pytest.fixture(scope="module")
def sample_index(sample_dir):
    return _sample_index(sample_dir)


def _sample_index(sample_dir, feature_set="T30"):
    from torquematch.index.build import compute_features
    from torquematch.index.features import FeatureConfig

    files = (
        sorted((sample_dir / "hdm05").glob("*squat*.amc"))
        + sorted((sample_dir / "hdm05").glob("*kick*.amc"))
        + sorted((sample_dir / "hdm05").glob("*rotateArms*.amc"))
    )
    cfg = FeatureConfig(feature_set=feature_set)
    feats, recs, rep = compute_features([], cfg, jobs=1, progress=None, files=[(f, str(f)) for f in files])
    assert not rep.skipped
    return TorqueIndex.from_features(feats, recs, cfg, scaling="group"), feats


def test_clip_in_database_returns_itself_first(sample_index):
    index, feats = sample_index
    assert index.n_motions == 9
    for q in (0, 4, 8):
        res = query_motion(index, feats[q], k=3, knn_k=8)
        assert res[0]["index"] == q and res[0]["motion"] == index.motions[q]["name"]
        assert res[0]["distance"] < 1e-3 < res[1]["distance"]
        assert [r["distance"] for r in res] == sorted(r["distance"] for r in res)
        assert set(res[0]) >= {"motion", "label", "source", "distance", "index"}
    # excluded motions never come back
    res = query_motion(index, feats[0], k=3, exclude=[0])
    assert all(r["index"] != 0 for r in res) and len(res) == 3


def test_candidates_widen_until_k_motions(sample_index):
    index, feats = sample_index
    q = index.scale_features(feats[0][:2])  # two poses, one neighbour each: too few motions
    few, used = candidate_motions(index, q, knn_k=1, min_count=1)
    assert used == 1 and len(few) <= 2
    many, used = candidate_motions(index, q, knn_k=1, min_count=8)
    assert len(many) >= 8 and used > 1
    res = query_motion(index, feats[0][:2], k=9, knn_k=1)
    assert len(res) == 9 and sorted(r["index"] for r in res) == list(range(9))
    with pytest.raises(ValueError, match=r"\(T, 30\)"):
        query_motion(index, feats[0][:, :10])


def test_batched_cca_equals_pairwise():
    from torquematch.index.search import cca_distance_batch

    rng = np.random.default_rng(5)
    xs = [rng.normal(size=(int(rng.integers(3, 40)), 6)) for _ in range(7)]
    ys = [x @ rng.normal(size=(6, 6)) + rng.normal(size=x.shape) for x in xs]
    for reg in (0.0, 0.3, 1.0):
        batch = cca_distance_batch(xs, ys, n_components=4, reg=reg)
        single = [cca_distance(x, y, n_components=4, reg=reg)[0] for x, y in zip(xs, ys)]
        np.testing.assert_allclose(batch, single, rtol=1e-9, atol=1e-10)


def test_excluded_motion_does_not_crowd_out_neighbours(sample_index):
    index, feats = sample_index
    q = index.motion_features(0)  # the query is motion 0 itself, excluded
    got, used = candidate_motions(index, q, knn_k=1, min_count=1, exclude=[0])
    assert used == 1
    # brute force: each query pose's nearest pose among motions other than 0
    allowed = index.pose_motion != 0
    d = np.linalg.norm(q[:, None, :].astype(np.float64) - index.scaled[None, allowed], axis=2)
    owners = np.unique(index.pose_motion[allowed][np.argmin(d, axis=1)])
    np.testing.assert_array_equal(got, owners)
    assert 0 not in got
