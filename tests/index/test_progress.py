"""index/progress.py: the long jobs' default progress stream is ``sys.stderr``
as it is when a line is written, not the one bound when the module was imported."""

from __future__ import annotations

import inspect
import io
import sys

import pytest

from torquematch.index import progress
from torquematch.index.augment import augmented_features
from torquematch.index.build import build_index, compute_features
from torquematch.index.evaluate import evaluate
from torquematch.index.features import FeatureConfig


@pytest.mark.parametrize("fn", [compute_features, build_index, augmented_features, evaluate])
def test_the_default_progress_is_the_current_stderr(fn):
    assert inspect.signature(fn).parameters["progress"].default is progress.STDERR


def test_progress_lines_follow_a_stderr_replaced_after_import(tmp_path, monkeypatch):
    bad = tmp_path / "bad.bvh"
    bad.write_text("not a bvh\n")
    for run in (
        lambda: compute_features([str(bad)], FeatureConfig(), jobs=1),
        lambda: augmented_features([str(bad)], FeatureConfig(), jobs=1),
    ):
        err = io.StringIO()
        monkeypatch.setattr(sys, "stderr", err)  # after every module above was imported
        run()
        monkeypatch.undo()
        assert "[1/1] bad.bvh: SKIPPED" in err.getvalue()
