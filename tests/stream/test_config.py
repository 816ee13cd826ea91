"""The matcher config file (TOML) and serve --threshold."""

from __future__ import annotations

import pytest

from torquematch.index.errors import ConfigFileError, UsageError
from torquematch.stream.cli_stream import matcher_config_from_args
from torquematch.stream.config import load_matcher_config
from torquematch.stream.matcher import MatcherConfig


def _write(tmp_path, text: str):
    p = tmp_path / "m.toml"
    p.write_text(text)
    return p


def test_a_matcher_table_sets_fields(tmp_path):
    cfg = load_matcher_config(
        _write(
            tmp_path,
            "# live\n[matcher]\nthreshold = 1\nhold_frames = 4\ncalibration_warp = [0.9, 1.1]\nall_patterns = true\n",
        )
    )
    assert cfg.threshold == 1.0 and isinstance(cfg.threshold, float)
    assert cfg.hold_frames == 4 and cfg.calibration_warp == (0.9, 1.1) and cfg.all_patterns is True
    assert cfg.knn_k == MatcherConfig().knn_k  # the rest: defaults


@pytest.mark.parametrize("text, message", [
    ("[matcher]\nthreshhold = 1\n", "unknown setting 'threshhold'"),
    ("[matcher]\nhold_frames = 1.5\n", "hold_frames = 1.5 is not"),
    ("[matcher]\nthreshold = -1\n", "threshold must be > 0"),
    ("[matcher]\nnormalize = 3\n", "normalize = 3 is not"),
    ("threshold = 1\n", "settings go under [matcher]"),
    ("[matcher\n", "not valid TOML"),
])  # fmt: skip
def test_bad_files_name_the_file_and_the_key(tmp_path, text, message):
    p = _write(tmp_path, text)
    with pytest.raises(ConfigFileError) as exc:
        load_matcher_config(p)
    assert str(p) in str(exc.value) and message in str(exc.value)


def test_threshold_option_overrides_the_file(tmp_path):
    p = _write(tmp_path, "[matcher]\nthreshold = 2.0\nvote_k = 2\n")
    cfg = matcher_config_from_args(str(p), 0.7)
    assert cfg.threshold == 0.7 and cfg.vote_k == 2
    assert matcher_config_from_args(None, None) == MatcherConfig()
    with pytest.raises(UsageError):
        matcher_config_from_args(None, 0.0)
    with pytest.raises(ConfigFileError, match="not found"):
        load_matcher_config(tmp_path / "none.toml")
