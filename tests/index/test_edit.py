"""index.edit and `torquematch add` / `remove`: the same index as a rebuild."""

from __future__ import annotations

import numpy as np
import pytest

from torquematch.index.build import build_index
from torquematch.index.edit import add_features, add_files, remove_motions, with_matching
from torquematch.index.errors import UsageError
from torquematch.index.features import FeatureConfig
from torquematch.index.store import load_index, save_index
from torquematch.stream.cli import main


@pytest.fixture(scope="module")
def clips(sample_dir):
    return sorted(str(p) for p in (sample_dir / "hdm05").glob("HDM_bd_*.amc"))[:4]


def _same(a, b) -> None:
    assert a.n_poses == b.n_poses and [m["name"] for m in a.motions] == [m["name"] for m in b.motions]
    assert [m["label"] for m in a.motions] == [m["label"] for m in b.motions]
    np.testing.assert_array_equal(a.features, b.features)
    np.testing.assert_allclose(a.offset, b.offset, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.scale, b.scale, rtol=1e-9, atol=0)
    np.testing.assert_allclose(a.scaled, b.scaled, rtol=0, atol=1e-6)  # float32 storage
    np.testing.assert_array_equal(a.pose_motion, b.pose_motion)
    np.testing.assert_array_equal(a.pose_frame, b.pose_frame)


def test_add_then_remove_equals_rebuild(clips, tmp_path):
    cfg = FeatureConfig()
    full, _ = build_index(clips, tmp_path / "full.tqm", cfg, jobs=1, progress=None)
    part, _ = build_index(clips[:3], tmp_path / "part.tqm", cfg, jobs=1, progress=None)
    added, report = add_files(part, clips[3:])
    assert len(report.kept) == 1
    _same(added, full)
    assert part.n_motions == 3  # the input index is not changed
    removed = remove_motions(full, [full.motions[3]["name"]])
    _same(removed, part)
    edit = added.metadata["build"]["edits"]
    assert len(edit) == 1 and edit[0]["added"] == [full.motions[3]["name"]]
    assert edit[0]["scaling"] == "recomputed" and edit[0]["scale_drift"] > 0.01  # 4 clips: far over the drift limit
    # the matcher's stored data: the same seeded runs as build's
    with_matching(added, part)
    a, b = added.matching.record, full.matching.record
    assert (a is None) == (b is None)
    if a is not None:
        np.testing.assert_array_equal(a.queries, b.queries)
        np.testing.assert_array_equal(a.pattern, b.pattern)
        np.testing.assert_allclose(a.score, b.score, rtol=0, atol=1e-9)
    if a.gate is not None and b.gate is not None:  # the kNN neighbours (merged or searched), as sets per frame
        np.testing.assert_array_equal(a.gate[0], b.gate[0])
        np.testing.assert_array_equal(np.sort(a.gate[1], axis=1), np.sort(b.gate[1], axis=1))
        np.testing.assert_allclose(np.sort(a.gate[2], axis=1), np.sort(b.gate[2], axis=1), rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.scale_scores, b.scale_scores, rtol=0, atol=1e-9, equal_nan=True)
    np.testing.assert_array_equal(added.matching.patterns.length, full.matching.patterns.length)


def test_add_refuses_duplicates_and_wrong_dimensions(clips, tmp_path):
    idx, _ = build_index(clips[:2], tmp_path / "a.tqm", FeatureConfig(), jobs=1, progress=None)
    with pytest.raises(UsageError, match="already holds"):
        add_files(idx, clips[:1])
    with pytest.raises(UsageError, match="dimensions"):
        add_features(idx, [np.zeros((5, idx.n_dims + 1))], [{"name": "x"}])
    with pytest.raises(UsageError, match="no motion named 'nope'"):
        remove_motions(idx, ["nope"])
    with pytest.raises(UsageError, match="empty index"):
        remove_motions(idx, [m["name"] for m in idx.motions])


def test_cli_add_and_remove(clips, tmp_path, capsys):
    db = tmp_path / "db.tqm"
    assert main(["build", *clips[:2], "--out", str(db), "--jobs", "1"]) == 0
    assert main(["add", str(db), clips[2], "--label", "mine"]) == 0
    err = capsys.readouterr().err
    assert "scaling recomputed" in err and "SPRING pair runs" in err  # 2 clips + 1: far over the drift limit
    assert main(["add", str(db), clips[3], "--max-scale-drift", "-1"]) == 1
    assert "--max-scale-drift must be >= 0" in capsys.readouterr().err
    idx = load_index(db)
    assert idx.n_motions == 3 and idx.motions[2]["label"] == "mine"
    assert main(["remove", str(db), idx.motions[0]["name"]]) == 0
    assert load_index(db).n_motions == 2
    assert main(["remove", str(db), "nope"]) == 1
    assert "no motion named 'nope'" in capsys.readouterr().err


# -- incremental calibration on real data ---------------------------------------------

_CLASSES = ("hopBothLegs1hops", "rotateArmsBothBackward1Reps", "squat1Reps", "kickLFront1Reps")


@pytest.fixture(scope="module")
def hdm05_feats(shared_data):
    """Features of 3 clips per class and actor (bd, bk) plus 4 of actor dg, with their records."""
    from torquematch.index.build import compute_features, list_inputs

    files = []
    for actor, n in (("bd", 3), ("bk", 3), ("dg", 1)):
        for c in _CLASSES:
            files += sorted((shared_data / "hdm05").glob(f"HDM_{actor}_{c}_*.amc"))[:n]
    feats, recs, report = compute_features([], FeatureConfig(), None, 2, None, files=list_inputs(files))
    assert not report.skipped
    return feats, recs


def _index(feats, recs, like=None):
    """An index of these motions; with ``like``, its scaling instead of their own."""
    from torquematch.index.store import TorqueIndex

    ix = TorqueIndex.from_features(feats, recs, FeatureConfig())
    if like is None:
        return ix
    return TorqueIndex(ix.features, ix.pose_motion, ix.pose_frame, ix.motion_start, like.offset, like.scale,
                       ix.motions, ix.config, None, ix.scaling)  # fmt: skip


def _same_record(a, b) -> None:
    for f in ("scale_queries", "queries", "ptr", "pattern"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    np.testing.assert_allclose(a.scale_scores, b.scale_scores, rtol=0, atol=1e-9, equal_nan=True)
    np.testing.assert_allclose(a.score, b.score, rtol=0, atol=1e-9)


def test_incremental_add_and_remove_equal_a_calibration_from_scratch(hdm05_feats):
    from torquematch.index.matching import compute_matching

    feats, recs = hdm05_feats
    n0 = 24  # bd and bk; the last 4 (dg) are added
    base = _index(feats[:n0], recs[:n0])
    base.matching = compute_matching(base)
    full_work = base.matching.record.stats
    for k in (1, 4):
        new = with_matching(add_features(base, feats[n0 : n0 + k], recs[n0 : n0 + k], np.inf), base)
        edit = new.metadata["build"]["edits"][-1]
        assert edit["scaling"] == "kept" and "full" not in edit["calibration"]
        # the same index (same motions, the kept scaling) calibrated from scratch: the same record
        scratch = _index(feats[: n0 + k], recs[: n0 + k], like=base)
        scratch.matching = compute_matching(scratch)
        _same_record(new.matching.record, scratch.matching.record)
        # the confidence fit too (its stored candidate rows reused where still valid)
        ca, cb = new.matching.confidence, scratch.matching.confidence
        assert ca is not None and cb is not None
        np.testing.assert_allclose(ca.coef, cb.coef, rtol=0, atol=1e-9)
        for ra, rb in zip(ca.rows, cb.rows):
            np.testing.assert_allclose(ra, rb, rtol=0, atol=1e-12)
        inc, ful = new.matching.record.stats, scratch.matching.record.stats
        # the same pairs were asked for; far fewer SPRING runs done
        assert inc.pairs_run + inc.pairs_reused == ful.pairs_run + ful.pairs_reused
        assert inc.pairs_run < 0.35 * ful.pairs_run, (k, inc, ful)
        # the kNN gating merged the added poses into the stored neighbours of most frames
        assert inc.knn_rows_merged > inc.knn_rows_full and ful.knn_rows_merged == 0
        if k == 1:
            one = inc.pairs_run
    assert one < inc.pairs_run  # adding 4 clips did more work than adding 1
    assert full_work.pairs_run > 3 * one
    # remove the 4 added again: the base index's own record, nothing run
    back = with_matching(remove_motions(new, [r["name"] for r in recs[n0 : n0 + 4]], np.inf), new)
    _same_record(back.matching.record, base.matching.record)
    assert back.matching.record.stats.pairs_run == 0
    # remove one of the originals: the from-scratch record of the rest
    gone = with_matching(remove_motions(base, [recs[3]["name"]], np.inf), base)
    rest = _index(feats[:3] + feats[4:n0], recs[:3] + recs[4:n0], like=base)
    rest.matching = compute_matching(rest)
    _same_record(gone.matching.record, rest.matching.record)
    assert gone.matching.record.stats.pairs_run < 0.35 * rest.matching.record.stats.pairs_run


def test_kept_scaling_stays_within_its_documented_bound(hdm05_feats):
    """A from-scratch build rescales; every pair score the kept scaling gives is
    within [min r, max r] of the rebuild's, r = s_full / s_kept (index.edit)."""
    from torquematch.index.edit import scale_drift
    from torquematch.index.matching import compute_matching

    feats, recs = hdm05_feats
    base = _index(feats[:24], recs[:24])
    base.matching = compute_matching(base)
    new = with_matching(add_features(base, feats[24:], recs[24:], np.inf), base)
    full = _index(feats, recs)
    full.matching = compute_matching(full)
    r = full.scale / new.scale
    assert scale_drift(new.scale, full.scale) == pytest.approx(np.max(np.abs(r - 1)))
    a, b = new.matching.record, full.matching.record
    qa = np.repeat(a.queries, np.diff(a.ptr))
    qb = np.repeat(b.queries, np.diff(b.ptr))
    pairs_b = {(q, p): v for q, p, v in zip(qb.tolist(), b.pattern.tolist(), b.score.tolist())}
    common = [
        (v, pairs_b[(q, p)]) for q, p, v in zip(qa.tolist(), a.pattern.tolist(), a.score.tolist()) if (q, p) in pairs_b
    ]
    ratio = np.array([x / y for x, y in common])
    assert len(common) > 100
    tol = 1e-5  # float32 scaled features
    assert ratio.min() >= r.min() - tol and ratio.max() <= r.max() + tol, (ratio.min(), ratio.max(), r.min(), r.max())
    ratio_s = (a.scale_scores / b.scale_scores)[np.isfinite(a.scale_scores) & (a.scale_queries == b.scale_queries)]
    assert ratio_s.size and ratio_s.min() >= r.min() - tol and ratio_s.max() <= r.max() + tol
    # over the default drift limit the edit recomputes the scaling: the rebuild exactly
    redo = add_features(base, feats[24:], recs[24:])
    assert redo.metadata["build"]["edits"][-1]["scaling"] == ("recomputed" if np.max(np.abs(r - 1)) > 0.01 else "kept")


def test_an_older_sampling_record_is_recalibrated_whole(clips, tmp_path):
    db = tmp_path / "db.tqm"
    idx, _ = build_index(clips, db, FeatureConfig(), jobs=1, progress=None)
    if idx.matching.record is None:
        pytest.skip("the sample clips give no calibration record")
    stored = load_index(db)
    assert stored.matching.sampling == 2
    stored.matching.sampling = 1  # as written before the hash-based sampling
    save_index(stored, db)
    old = load_index(db)
    assert old.matching.sampling == 1
    new = with_matching(remove_motions(old, [old.motions[0]["name"]], np.inf), old)
    cal = new.metadata["build"]["edits"][-1]["calibration"]
    assert "sampling version 1" in cal["full"]


def test_the_confidence_fit_is_stored_and_used_by_prepare(hdm05_feats, tmp_path):
    from torquematch.index.matching import compute_matching
    from torquematch.stream.matcher import MatcherConfig, prepare

    feats, recs = hdm05_feats
    ix = _index(feats, recs)
    ix.matching = compute_matching(ix)
    assert ix.matching.confidence is not None
    save_index(ix, tmp_path / "c.tqm")
    back = load_index(tmp_path / "c.tqm")
    np.testing.assert_array_equal(back.matching.confidence.coef, ix.matching.confidence.coef)
    # the defaults: the stored fit as it is; another threshold: fitted anew for it
    assert prepare(back, MatcherConfig()).confidence_model is back.matching.confidence
    other = prepare(back, MatcherConfig(reject_fraction=0.9)).confidence_model
    assert other is not back.matching.confidence and other.fit["threshold"] != back.matching.confidence.fit["threshold"]
