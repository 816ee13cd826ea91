"""index.matching's threshold rule for small indexes (issue 12, part 4)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from torquematch.index.build import build_index
from torquematch.index.errors import MatcherError
from torquematch.index.features import FeatureConfig
from torquematch.index.matching import ModelSettings, row_nanquantile, threshold_from
from torquematch.stream.matcher import prepare


@pytest.mark.parametrize("mode", ["reject", "quantile", "youden"])
def test_without_correct_distances_every_mode_uses_the_reject_rule(mode):
    wrong = np.array([0.5, 0.8, 1.0, 1.2, np.inf])
    s = ModelSettings(threshold_mode=mode, reject_fraction=0.2)
    thr = threshold_from(np.full(5, np.inf), wrong, s)
    assert thr == pytest.approx(np.quantile(wrong[:4], 0.8))
    with pytest.raises(MatcherError, match="no query had a pattern of any other motion"):
        threshold_from(np.full(5, np.inf), np.full(5, np.inf), s)


def test_one_example_per_class_and_a_single_class_serve(sample_dir, tmp_path):
    folder = sample_dir / "hdm05"
    one_each = sorted(str(p) for p in folder.glob("HDM_bd_*.amc"))
    idx, _ = build_index(one_each, tmp_path / "one.tqm", FeatureConfig(), jobs=1, progress=None)
    assert len({m["label"] for m in idx.motions}) == len(idx.motions) == 8
    model = prepare(idx)
    assert model.calibration.mode == "reject" and 0 < model.threshold < np.inf
    wrong = model.calibration.wrong[np.isfinite(model.calibration.wrong)]
    assert model.calibration.summary()["unknown_rejected"] == pytest.approx(0.2, abs=0.15)
    assert wrong.size >= 8
    single, _ = build_index(sorted(str(p) for p in folder.glob("HDM_b?_squat*.amc")), tmp_path / "s.tqm",
                            FeatureConfig(), jobs=1, progress=None)  # fmt: skip
    m1 = prepare(single)
    assert m1.calibration.mode.startswith("still") and m1.threshold == pytest.approx(1.1)


def test_confidence_fit_is_a_calibrated_logistic_model():
    from torquematch.index.matching import ConfidenceModel, fit_confidence, pick_stable

    rng = np.random.default_rng(0)
    # candidates drawn from a known logistic law: the fit finds it again and is calibrated per bin
    n = 4000
    dist, frames = rng.uniform(0.1, 1.5, n), rng.uniform(8, 80, n)
    true = ConfidenceModel(np.array([-4.0, 1.0, 1.2]), 0, 0, {})
    right = rng.random(n) < true(dist, frames)
    c = fit_confidence(dist, frames, right, {"top_n": 5})
    assert c is not None and (c.n_right, c.n_wrong) == (int(right.sum()), int((~right).sum()))
    np.testing.assert_allclose(c.coef, true.coef, atol=0.35)
    p = c(dist, frames)
    assert np.all((p > 0) & (p < 1))
    # the mean predicted probability is the share right (a property of the logistic maximum likelihood)
    assert float(np.mean(p)) == pytest.approx(float(right.mean()), abs=2e-3)
    for lo, hi in ((0.0, 0.2), (0.2, 0.4), (0.4, 0.6), (0.6, 1.0)):
        sel = (p >= lo) & (p < hi)
        assert sel.sum() > 100 and abs(float(right[sel].mean()) - float(p[sel].mean())) < 0.05
    assert c(0.5, 50) > c(0.5, 8)  # longer paths are likelier right
    # stored as JSON numbers
    assert ConfidenceModel.from_dict(c.to_dict())(0.4, 20) == c(0.4, 20)
    assert fit_confidence(dist[:10], frames[:10], np.arange(10) < 4, {}) is None  # too few of each
    # stable picks: adding a motion changes at most the picks it displaces
    labels = np.array(["a", "b", "c"] * 10)
    keys = np.arange(30, dtype=np.uint64) * np.uint64(7919)
    p1 = pick_stable(labels, keys, 9, 42)
    p2 = pick_stable(np.append(labels, "a"), np.append(keys, np.uint64(12345)), 9, 42)
    assert len(p1) == len(p2) == 9 and len(set(p1.tolist()) - set(p2.tolist())) <= 1


def test_row_nanquantile_equals_numpy_bit_for_bit(sample_dir, tmp_path):
    """The per-pattern scales' quantile (one sort of the whole record instead
    of numpy's row-by-row nanquantile) gives numpy's values exactly: random
    rows with NaN, +-inf, one or no finite value, every q; and the scale run
    of a real index."""
    rng = np.random.default_rng(7)
    for _ in range(300):
        x = rng.normal(size=(int(rng.integers(1, 40)), int(rng.integers(1, 25)))) * 10.0 ** int(rng.integers(-3, 4))
        x[rng.random(x.shape) < rng.random()] = np.nan
        x[rng.random(x.shape) < 0.03] = np.inf
        x[rng.random(x.shape) < 0.03] = -np.inf
        for q in (0.0, 0.1, 0.5, float(rng.random()), 1.0):
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows
                want = np.nanquantile(x, q, axis=1)
            assert np.array_equal(row_nanquantile(x, q), want, equal_nan=True)
    clips = sorted(str(p) for p in (sample_dir / "hdm05").glob("HDM_b?_*.amc"))
    idx, _ = build_index(clips, tmp_path / "s.tqm", FeatureConfig(), jobs=1, progress=None)
    rec = idx.matching.record
    rows = rec.scale_scores[np.isfinite(rec.scale_scores).any(axis=1)]
    assert len(rows) > 0
    assert np.array_equal(row_nanquantile(rows, 0.1), np.nanquantile(rows, 0.1, axis=1))
    with pytest.raises(ValueError, match=r"\(R, K\)"):
        row_nanquantile(np.zeros(3), 0.5)


def test_stable_hash_values_are_those_stored_records_were_sampled_with():
    """Calibration sampling is a hash of names: a changed value would change every
    stored record's choices (a SAMPLING_VERSION bump). Values from before the
    executor's rendezvous hashing shared this function; lone surrogates hash too."""
    from torquematch.index.matching import stable_hash
    from torquematch.stream import executor

    assert stable_hash("warp") == 10937610006168240223
    assert stable_hash("7|HDM_bd_kickLFront1Reps_003_120") == 3993442621534020343
    assert executor.stable_hash is stable_hash
    assert stable_hash("cam\udcff") != stable_hash("cam\udcfe")


def test_calibration_on_worker_threads_gives_the_same_record(sample_dir, tmp_path):
    """compute_matching(workers=3) (the SPRING banks, the kNN queries and the confidence's streams
    on threads, as ``build --jobs 3`` runs it) stores what one worker stores, bit for bit: every
    array of the record, the kNN gating, the counts of work and the confidence fit."""
    from torquematch.index.matching import compute_matching

    clips = sorted(str(p) for p in (sample_dir / "hdm05").glob("HDM_b?_*.amc"))
    idx, _ = build_index(clips, tmp_path / "s.tqm", FeatureConfig(), jobs=1, progress=None)
    s = ModelSettings(scale_queries=6, calibration_queries=12)
    one, three = compute_matching(idx, s), compute_matching(idx, s, workers=3)
    a, b = one.record, three.record
    for name in ("scale_queries", "scale_scores", "queries", "ptr", "pattern", "score"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    assert len(a.queries) == 12 and np.isfinite(a.scale_scores).any()
    assert all(x.tobytes() == y.tobytes() for x, y in zip(a.gate, b.gate))
    work = [(r.stats.pairs_run, r.stats.pairs_reused, r.stats.cells) for r in (a, b)]
    assert work[0] == work[1] and work[0][0] > 0
    assert one.confidence is not None and one.confidence.to_dict() == three.confidence.to_dict()
