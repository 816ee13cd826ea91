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
