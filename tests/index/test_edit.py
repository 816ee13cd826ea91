"""index.edit and `torquematch add` / `remove`: the same index as a rebuild."""

from __future__ import annotations

import numpy as np
import pytest

from torquematch.index.build import build_index
from torquematch.index.edit import add_features, add_files, remove_motions, with_matching
from torquematch.index.errors import UsageError
from torquematch.index.features import FeatureConfig
from torquematch.index.store import load_index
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
    assert added.metadata["build"]["edits"] == [{"added": [full.motions[3]["name"]]}]
    # the matcher's stored data: the same seeded runs as build's
    with_matching(added, part)
    a, b = added.matching.record, full.matching.record
    assert (a is None) == (b is None)
    if a is not None:
        np.testing.assert_array_equal(a.queries, b.queries)
        np.testing.assert_array_equal(a.pattern, b.pattern)
        np.testing.assert_allclose(a.score, b.score, rtol=0, atol=1e-9)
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
    idx = load_index(db)
    assert idx.n_motions == 3 and idx.motions[2]["label"] == "mine"
    assert main(["remove", str(db), idx.motions[0]["name"]]) == 0
    assert load_index(db).n_motions == 2
    assert main(["remove", str(db), "nope"]) == 1
    assert "no motion named 'nope'" in capsys.readouterr().err
