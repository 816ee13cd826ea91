"""Building an index from real sample clips: labels, skipped files, CLI."""

from __future__ import annotations

import io
import json
import shutil

import numpy as np
import pytest

from torquematch.index.build import LabelFileError, build_index, read_labels, sidecar_label
from torquematch.index.store import load_index


@pytest.fixture(scope="module")
def clip_dir(sample_dir, tmp_path_factory):
    d = tmp_path_factory.mktemp("clips")
    hdm = sample_dir / "hdm05"
    for name in (
        "HDM_bd.asf",
        "HDM_bk.asf",
        "HDM_bd_squat1Reps_003_120.amc",
        "HDM_bk_squat1Reps_019_120.amc",
        "HDM_bd_kickLFront1Reps_003_120.amc",
    ):
        shutil.copy(hdm / name, d / name)
    shutil.copy(sample_dir / "cmu" / "02_01.bvh", d / "02_01.bvh")
    # a broken BVH: header cut in the middle
    text = (sample_dir / "cmu" / "02_03.bvh").read_text()
    (d / "broken.bvh").write_text(text[:300])
    return d


@pytest.fixture(scope="module")
def built(clip_dir, tmp_path_factory):
    from torquematch.index.features import FeatureConfig

    out = tmp_path_factory.mktemp("db") / "db.tqm"
    labels = clip_dir / "labels.csv"
    labels.write_text("path_or_name,label\n02_01,walk\n")
    log = io.StringIO()
    cfg = FeatureConfig(feature_set="T30")
    index, report = build_index([clip_dir], out, cfg, labels=labels, jobs=2, progress=log)
    return out, index, report, log.getvalue(), cfg


def test_build_skips_a_bad_file_and_reports_it(built, clip_dir):
    out, index, report, log, _ = built
    assert report.n_files == 5 and len(report.kept) == 4
    assert len(report.skipped) == 1 and report.skipped[0][0].endswith("broken.bvh") and report.skipped[0][1]
    assert "broken.bvh: SKIPPED" in log and "skipped 1 of 5 files" in log
    assert "[5/5]" in log
    assert index.n_motions == 4


def test_build_round_trip_and_labels(built):
    out, index, _, _, cfg = built
    ix = load_index(out, expect_config=cfg)
    assert np.array_equal(ix.features, index.features) and np.array_equal(ix.scale, index.scale)
    by = {m["name"]: m for m in ix.motions}
    assert by["02_01"]["label"] == "walk"  # labels file beats everything
    assert by["HDM_bd_squat1Reps_003_120"]["label"] == "squat1Reps"  # HDM05 name convention
    assert by["HDM_bk_squat1Reps_019_120"]["actor"] == "bk"
    assert by["HDM_bd_squat1Reps_003_120"]["n_frames"] == 136 and by["HDM_bd_squat1Reps_003_120"]["rate_hz"] == 120.0
    # 120 Hz clips become 30 Hz poses
    n = ix.motion_start[1:] - ix.motion_start[:-1]
    assert n[[m["name"] for m in ix.motions].index("HDM_bd_squat1Reps_003_120")] == 34
    assert ix.metadata["build"]["skipped"][0]["path"].endswith("broken.bvh")


def test_labels_files_and_sidecars(tmp_path):
    (tmp_path / "l.json").write_text(json.dumps({"a": "walk", "b.bvh": "run"}))
    assert read_labels(tmp_path / "l.json") == {"a": "walk", "b.bvh": "run"}
    (tmp_path / "bad.csv").write_text("a,walk\njustone\n")
    with pytest.raises(LabelFileError, match="bad.csv, line 2"):
        read_labels(tmp_path / "bad.csv")
    (tmp_path / "content_label.txt").write_text("walk\nrun\nwave\n")
    (tmp_path / "x.bvh").write_text("")
    (tmp_path / "x.json").write_text('{"content": 2, "style": 0}')
    assert sidecar_label(tmp_path / "x.bvh") == "wave"
    assert sidecar_label(tmp_path / "l.bvh") is None


def test_cli_query_returns_itself(built, clip_dir, capsys):
    from torquematch.stream.cli import main

    out = built[0]
    q = clip_dir / "HDM_bk_squat1Reps_019_120.amc"
    assert main(["query", str(out), str(q), "-k", "3", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["query"] == str(q) and len(res["results"]) == 3
    assert res["results"][0]["motion"] == "HDM_bk_squat1Reps_019_120" and res["results"][0]["distance"] < 1e-3
    assert main(["query", str(out), str(q), "-k", "2"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split()[:3] == ["rank", "motion", "label"] and "HDM_bk_squat1Reps_019_120" in table[1]
    # a non-index is refused in one line, exit code 1
    assert main(["query", str(q), str(q)]) == 1
    assert "not a torquematch index" in capsys.readouterr().err


def test_build_stores_the_matcher_data(built):
    """build computes the patterns and calibration once; loading and
    preparing the matcher then reuses them (no calibration at start)."""
    from torquematch.stream.matcher import MatcherConfig, calibrate, prepare

    out, index, _, log, _ = built
    assert "matcher patterns and calibration" in log
    ix = load_index(out)
    assert ix.matching is not None and ix.matching.record is not None  # 3 labels: squat, kick, walk
    assert len(ix.matching.patterns) == ix.n_motions and ix.metadata["matching"]["calibrated"]
    model = prepare(ix, MatcherConfig())
    assert model.source == "file"
    assert model.threshold == pytest.approx(calibrate(ix, MatcherConfig()).threshold)  # same seeded runs
    # settings that only read the record differently reuse it too; others compute anew
    assert prepare(ix, MatcherConfig(threshold_mode="youden")).source == "file"
    assert prepare(ix, MatcherConfig(scale_queries=3)).source == "computed"


def test_a_bvh_without_toes_indexes_like_it_streams(sample_dir, tmp_path):
    """A rig whose feet end at the ankle (many VMC/Unity exports) gets the
    derived toe tips a live stream gets, instead of being skipped."""
    from tests.index.test_features import _without_joints
    from torquematch.index.bvh import write_bvh
    from torquematch.index.features import FeatureConfig, batch_features
    from torquematch.index.io import load_motion

    m = _without_joints(load_motion(sample_dir / "cmu" / "02_01.bvh"), {"lFoot_end", "rFoot_end"})
    write_bvh(m, tmp_path / "no_toes.bvh")
    cfg = FeatureConfig(feature_set="T30")
    index, report = build_index([tmp_path / "no_toes.bvh"], tmp_path / "db.tqm", cfg, jobs=1, progress=io.StringIO())
    assert len(index.motions) == 1 and not report.skipped
    ref = batch_features(load_motion(tmp_path / "no_toes.bvh"), cfg)
    assert np.allclose(index.features, ref.astype(np.float32), rtol=1e-5, atol=1e-5)


def test_build_with_two_jobs_stores_what_one_job_stores(sample_dir, tmp_path):
    """--jobs 2 (the files' physics in two processes, the calibration on two threads, the kNN
    cover on a thread beside it) writes the same index as --jobs 1: features, patterns, every
    array of the calibration record, the confidence fit and the stored cover, bit for bit."""
    from torquematch.index.features import FeatureConfig

    clips = sorted(str(p) for p in (sample_dir / "hdm05").glob("HDM_b?_*.amc"))
    one, _ = build_index(clips, tmp_path / "one.tqm", FeatureConfig(), jobs=1, progress=None)
    two, _ = build_index(clips, tmp_path / "two.tqm", FeatureConfig(), jobs=2, progress=None)
    a, b = load_index(tmp_path / "one.tqm"), load_index(tmp_path / "two.tqm")
    assert a.features.tobytes() == b.features.tobytes() and a.n_motions == len(clips) > 10
    ra, rb = a.matching.record, b.matching.record
    for name in ("scale_queries", "scale_scores", "queries", "ptr", "pattern", "score"):
        assert getattr(ra, name).tobytes() == getattr(rb, name).tobytes(), name
    assert a.matching.patterns.offset.tobytes() == b.matching.patterns.offset.tobytes()
    assert a.matching.confidence.to_dict() == b.matching.confidence.to_dict()
    assert len(a.search_cover[0]) > 0
    assert all(x.tobytes() == y.tobytes() for x, y in zip(a.search_cover, b.search_cover))
