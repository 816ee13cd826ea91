"""The .tqm index file: round trip and refusal of bad files."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from torquematch.index.errors import TorquematchError
from torquematch.index.store import (
    FORMAT_VERSION,
    IndexFileError,
    TorqueIndex,
    compute_scaling,
    feature_groups,
    load_index,
    write_index,
)


def _config(feature_set: str = "T30"):
    try:
        from torquematch.index.features import FeatureConfig
    except ImportError:
        return {"feature_set": feature_set, "rate_hz": 30.0, "body_mass_kg": 73.0}
    return FeatureConfig(feature_set=feature_set)


def _cfg_dict(cfg) -> dict:
    return dict(cfg) if isinstance(cfg, dict) else cfg.to_dict()


@pytest.fixture()
def small_index(tmp_path):
    rng = np.random.default_rng(3)
    # Per-joint magnitudes differing by two orders, as torques do.
    scale = np.repeat(np.array([0.5, 80.0, 3.0, 120.0, 1.0, 0.2, 40.0, 9.0, 2.0, 60.0]), 3)
    feats = [rng.normal(size=(n, 30)) * scale + 5.0 for n in (40, 55, 17)]
    motions = [
        {
            "name": f"m{i}",
            "label": lab,
            "actor": act,
            "source": f"/data/m{i}.bvh",
            "n_frames": 4 * len(f),
            "rate_hz": 120.0,
            "body": {"body_mass_kg": 73.0},
        }
        for i, (f, lab, act) in enumerate(zip(feats, ["walk", None, "run"], ["a", "b", "a"]))
    ]
    path = tmp_path / "db.tqm"
    cfg = _config()
    index = write_index(path, feats, motions, cfg, scaling="group")
    return path, feats, motions, cfg, index


def test_round_trip_exact(small_index):
    path, feats, motions, cfg, written = small_index
    ix = load_index(path, expect_config=cfg)
    assert ix.n_motions == 3 and ix.n_poses == sum(len(f) for f in feats)
    assert np.array_equal(ix.features, np.concatenate(feats).astype(np.float32))
    assert ix.features.dtype == np.float32 and ix.scaled.dtype == np.float32
    assert np.array_equal(ix.motion_start, [0, 40, 95, 112])
    assert np.array_equal(ix.pose_motion[38:42], [0, 0, 1, 1]) and ix.pose_frame[41] == 1
    assert np.array_equal(ix.offset, written.offset) and np.array_equal(ix.scale, written.scale)
    assert np.array_equal(ix.motion_features(1, scaled=False), feats[1].astype(np.float32))
    np.testing.assert_allclose(
        ix.motion_features(2), (feats[2].astype(np.float32) - ix.offset) / ix.scale, rtol=1e-5, atol=1e-5
    )
    assert ix.labels == ["walk", None, "run"]
    assert [m["name"] for m in ix.motions] == ["m0", "m1", "m2"]
    assert ix.motions[2]["actor"] == "a" and ix.motions[0]["rate_hz"] == 120.0 and ix.motions[1]["n_frames"] == 220
    assert ix.motions[0]["body"] == {"body_mass_kg": 73.0}
    meta = ix.metadata
    assert meta["format"] == "torquematch-index" and meta["format_version"] == FORMAT_VERSION
    assert meta["feature_config"] == json.loads(json.dumps(_cfg_dict(cfg)))
    assert meta["scaling"]["method"] == "group" and len(meta["scaling"]["scale"]) == 30
    assert "date_utc" in meta["build"] and len(meta["checksum_sha256"]) == 64
    # The stored scaling is applied to queries of any leading shape.
    q = np.stack([feats[0][:3], feats[1][:3]])
    assert ix.scale_features(q).shape == (2, 3, 30)


def test_knn_finds_database_poses(small_index):
    path, feats, *_ = small_index
    ix = load_index(path)
    d, i = ix.knn(ix.scaled[[5, 60]], 4)
    assert d.shape == (2, 4) and np.array_equal(i[:, 0], [5, 60]) and np.all(d[:, 0] < 1e-5)
    d1, i1 = ix.knn(ix.scaled[7], 1)
    assert d1.shape == (1,) and i1[0] == 7
    # brute force agreement
    q = ix.scaled[100] + 0.3
    dd, ii = ix.knn(q, 5)
    brute = np.argsort(np.linalg.norm(ix.scaled - q, axis=1))[:5]
    assert np.array_equal(ii, brute)
    # k larger than the database is clamped
    assert ix.knn(q, 10_000)[1].shape == (ix.n_poses,)


def test_group_scaling_keeps_vector_directions():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 6)) * np.array([1.0, 10.0, 100.0, 1.0, 1.0, 1.0])
    groups = np.array([0, 0, 0, 1, 1, 1])
    off, sc = compute_scaling(x, "group", groups)
    assert sc[0] == sc[1] == sc[2] and sc[3] == sc[4] == sc[5]
    np.testing.assert_allclose(sc[0], np.sqrt(x[:, :3].var(0).mean()))
    off_z, sc_z = compute_scaling(x, "zscore")
    np.testing.assert_allclose(sc_z, x.std(0))
    off_n, sc_n = compute_scaling(x, "none")
    assert np.all(sc_n == 1) and np.all(off_n == 0)
    # a constant dimension must not explode
    x[:, 5] = 2.0
    _, sc_c = compute_scaling(x, "zscore")
    assert np.isfinite(sc_c).all() and sc_c[5] == sc_c.max()


@pytest.mark.parametrize("rows", [1, 3, 1000, None])
def test_scaling_in_blocks_equals_numpy_mean_and_var_bit_for_bit(monkeypatch, rows):
    """compute_scaling's mean and variance, summed in blocks of ``_SCALE_ROWS`` rows, are numpy's
    ``mean(axis=0)`` and ``var(axis=0)`` of the float64 copy bit for bit: float32 and float64 poses
    whose columns span eight orders of magnitude (another summation order would show), N not a
    multiple of the block, the default block (N > 4096 rows) included."""
    from torquematch.index import store

    if rows is not None:
        monkeypatch.setattr(store, "_SCALE_ROWS", rows)
    rng = np.random.default_rng(3)
    for n in (1, 7, 9001):
        x = rng.normal(size=(n, 6)) * 10.0 ** np.arange(-4, 8, 2) + 10.0 ** np.arange(6)
        for feats in (x, x.astype(np.float32)):
            y = feats.astype(np.float64)
            for method in ("zscore", "group"):
                off, sc = compute_scaling(feats, method, np.array([0, 0, 1, 1, 2, 3]))
                assert np.array_equal(off, y.mean(axis=0))
                if method == "zscore":
                    want, top = np.sqrt(y.var(axis=0)), np.sqrt(y.var(axis=0)).max()
                    assert np.array_equal(sc, np.where(want > top * 1e-9, want, top if top > 0 else 1.0))
    # one column: numpy sums it pairwise (a 1-d reduction), not row after row
    for n in (7, 50_000):
        one = (rng.standard_normal((n, 1)) * 1e4 + 7).astype(np.float32)
        off, sc = compute_scaling(one, "zscore")
        y = one.astype(np.float64)
        assert np.array_equal(off, y.mean(axis=0)) and np.array_equal(sc, np.sqrt(y.var(axis=0)))


def test_feature_groups_of_vector_and_magnitude_sets():
    g = feature_groups("T30", 30)
    assert len(np.unique(g)) == 10 and np.all(g[0:3] == g[0])
    g5 = feature_groups("T5", 5)
    assert len(np.unique(g5)) == 5


def _rewrite(path, out, mutate):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    mutate(arrays)
    with open(out, "wb") as fh:
        np.savez(fh, **arrays)


def test_refuses_flipped_byte(small_index, tmp_path):
    path = small_index[0]
    data = bytearray(path.read_bytes())
    # flip a byte inside the features array (well past the zip and npy headers)
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("features.npy")
    pos = info.header_offset + 30 + len(info.filename) + 128 + 200
    data[pos] ^= 0xFF
    bad = tmp_path / "flipped.tqm"
    bad.write_bytes(bytes(data))
    with pytest.raises(IndexFileError, match="flipped.tqm.*corrupt"):
        load_index(bad)


def test_refuses_tampered_arrays_by_checksum(small_index, tmp_path):
    path = small_index[0]
    bad = tmp_path / "tampered.tqm"

    def mutate(a):
        a["features"] = a["features"].copy()
        a["features"][3, 4] += 1.0

    _rewrite(path, bad, mutate)  # a valid zip with fresh CRCs, but the SHA-256 no longer matches
    with pytest.raises(IndexFileError, match="tampered.tqm: corrupt: SHA-256 checksum mismatch"):
        load_index(bad)


def test_refuses_truncated(small_index, tmp_path):
    data = small_index[0].read_bytes()
    bad = tmp_path / "cut.tqm"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(IndexFileError, match="cut.tqm: truncated"):
        load_index(bad)
    empty = tmp_path / "empty.tqm"
    empty.write_bytes(b"")
    with pytest.raises(IndexFileError, match="empty.tqm: empty file"):
        load_index(empty)


def _with_version(src, out, version, build=None):
    def mutate(a):
        meta = json.loads(bytes(a["metadata"]).decode())
        meta["format_version"] = version
        if build is not None:
            meta["build"] = build
        a["metadata"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)

    _rewrite(src, out, mutate)


def test_refuses_wrong_version(small_index, tmp_path):
    bad = tmp_path / "v3.tqm"
    _with_version(small_index[0], bad, 3)
    with pytest.raises(IndexFileError, match="v3.tqm: index format version 3.*reads version 2.*newer"):
        load_index(bad)
    # a version-1 file (no matcher data) names the build command that remakes it
    old = tmp_path / "v1.tqm"
    _with_version(small_index[0], old, 1, build={"inputs": ["/data/clips"]})
    with pytest.raises(
        IndexFileError,
        match=r"v1.tqm: index format version 1.*rebuild it: "
        r"`torquematch build /data/clips --features T30 --out .*v1.tqm`",
    ):
        load_index(old)


def test_matcher_data_round_trip(tmp_path):
    """The patterns and calibration record stored by build come back equal,
    and a record that does not fit the index is refused."""
    from torquematch.index.matching import ModelSettings, compute_matching
    from torquematch.index.store import TorqueIndex, save_index

    rng = np.random.default_rng(4)
    feats = [np.cumsum(rng.normal(size=(n, 6)), axis=0) for n in (40, 50, 300, 45, 60, 35)]
    motions = [
        {"name": f"m{i}", "label": "ab"[i % 2], "actor": "xy"[(i // 2) % 2], "rate_hz": 30.0} for i in range(len(feats))
    ]
    index = TorqueIndex.from_features(feats, motions, {"feature_set": "T5", "rate_hz": 30.0}, scaling="zscore")
    index.matching = compute_matching(index, ModelSettings(scale_queries=3, calibration_queries=4))
    path = save_index(index, tmp_path / "m.tqm")
    back = load_index(path).matching
    a, b = index.matching, back
    assert b.settings == a.settings and len(b.patterns) == len(a.patterns) > len(feats)  # the long one is windowed
    for f in ("motion", "offset", "length", "spread", "pose_patterns"):
        assert np.array_equal(getattr(a.patterns, f), getattr(b.patterns, f))
    for f in ("scale_queries", "scale_scores", "queries", "ptr", "pattern", "score"):
        assert np.array_equal(getattr(a.record, f), getattr(b.record, f), equal_nan=True)
    bad = tmp_path / "bad.tqm"

    def mutate(arr):
        arr["pat_offset"] = arr["pat_offset"] + 1000  # past its motion's end

    _rewrite(path, bad, mutate)
    with pytest.raises(IndexFileError, match="bad.tqm: corrupt"):  # the checksum covers it
        load_index(bad)


def test_refuses_non_index(tmp_path):
    text = tmp_path / "notes.tqm"
    text.write_text("HIERARCHY\nROOT hip\n")
    with pytest.raises(IndexFileError, match="notes.tqm: not a torquematch index"):
        load_index(text)
    other = tmp_path / "other.npz"
    np.savez(other, a=np.arange(3))
    with pytest.raises(IndexFileError, match="other.npz: not a torquematch index .*without metadata"):
        load_index(other)
    with pytest.raises(IndexFileError, match="missing.tqm: no such index file"):
        load_index(tmp_path / "missing.tqm")
    assert issubclass(IndexFileError, TorquematchError) and issubclass(IndexFileError, ValueError)


def test_refuses_other_configuration(small_index):
    path, _, _, cfg, _ = small_index
    other = dict(_cfg_dict(cfg))
    other["feature_set"] = "P30"
    other["rate_hz"] = 60.0
    with pytest.raises(
        IndexFileError,
        match=r"another feature configuration: feature_set: index has 'T30', expected 'P30'; "
        r"rate_hz: index has 30.0, expected 60.0",
    ):
        load_index(path, expect_config=other)
    assert load_index(path, expect_config=_cfg_dict(cfg)).n_motions == 3


def test_from_features_rejects_inconsistent_input():
    cfg = _config()
    with pytest.raises(ValueError, match="2 feature arrays but 1 motion"):
        TorqueIndex.from_features([np.zeros((3, 30)), np.zeros((3, 30))], [{"name": "a"}], cfg)
    with pytest.raises(ValueError, match="one D"):
        TorqueIndex.from_features([np.zeros((3, 30)), np.zeros((3, 15))], [{"name": "a"}, {"name": "b"}], cfg)
    bad = np.zeros((3, 30))
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="non-finite features in motion.*b"):
        TorqueIndex.from_features([np.zeros((3, 30)), bad], [{"name": "a"}, {"name": "b"}], cfg)


def test_refuses_configuration_this_version_does_not_know(small_index, tmp_path):
    bad = tmp_path / "future.tqm"

    def mutate(a):
        meta = json.loads(bytes(a["metadata"]).decode())
        meta["feature_config"]["warp_drive"] = 9
        meta.pop("checksum_sha256")
        from torquematch.index.store import _checksum

        meta["checksum_sha256"] = _checksum(a, meta)
        a["metadata"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)

    _rewrite(small_index[0], bad, mutate)
    with pytest.raises(IndexFileError, match="future.tqm: feature configuration not understood.*warp_drive"):
        load_index(bad)
