"""index.matching's threshold rule for small indexes (issue 12, part 4)."""

from __future__ import annotations

import numpy as np
import pytest

from torquematch.index.build import build_index
from torquematch.index.errors import MatcherError
from torquematch.index.features import FeatureConfig
from torquematch.index.matching import ModelSettings, threshold_from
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


def test_confidence_fit_is_a_monotone_calibrated_step_fit():
    from torquematch.index.matching import fit_confidence, pick_stable

    rng = np.random.default_rng(0)
    # right candidates near, wrong ones far, overlapping: P(right | d) falls from ~1 to ~0
    d = np.concatenate([rng.uniform(0.0, 1.0, 400), rng.uniform(0.5, 1.5, 400)])
    right = np.arange(800) < 400
    c = fit_confidence(d, right)
    assert c is not None and (c.n_right, c.n_wrong) == (400, 400)
    assert np.all(np.diff(c.distance) > 0) and np.all(np.diff(c.prob) <= 0)  # one knot per distance
    assert c(0.2) > 0.9 and c(1.3) < 0.1 and c(-1.0) == c.prob[0] and c(9.0) == c.prob[-1]
    # in the overlap both are equally likely: about one half
    assert abs(float(np.mean(c(np.linspace(0.6, 0.9, 20)))) - 0.5) < 0.15
    # calibrated on its own data: the mean predicted probability equals the share right
    assert float(np.mean(c(d))) == pytest.approx(0.5, abs=0.02)
    assert fit_confidence(d[:404], right[:404]) is None  # 4 wrong candidates: too few to fit
    # stable picks: adding a motion changes at most the picks it displaces
    labels = np.array(["a", "b", "c"] * 10)
    keys = np.arange(30, dtype=np.uint64) * np.uint64(7919)
    p1 = pick_stable(labels, keys, 9, 42)
    p2 = pick_stable(np.append(labels, "a"), np.append(keys, np.uint64(12345)), 9, 42)
    assert len(p1) == len(p2) == 9 and len(set(p1.tolist()) - set(p2.tolist())) <= 1
