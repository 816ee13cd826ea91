"""`torquematch demo` on the shipped sample alone: builds the index of actors
bd and bk, serves it, replays actor dg's 8 clips through ZeroMQ and scores the
final matches. Runs without ../shared."""

from __future__ import annotations

import io
import re

import pytest

from torquematch.stream.demo import LIVE_FEATURE_SET, run_demo

pytestmark = pytest.mark.slow


def test_demo_on_the_shipped_sample(tmp_path):
    out = io.StringIO()
    index_path = tmp_path / "sample.tqm"
    assert run_demo(index_path, speed=0.0, out=out) == 0
    text = out.getvalue()
    print(text)
    assert index_path.is_file()
    assert f"{LIVE_FEATURE_SET} at 30 Hz" in text
    rows = [line for line in text.splitlines() if line.startswith("HDM_dg_")]
    assert len(rows) == 8, "every replayed clip gets a line"
    correct, total = map(int, re.search(r"accuracy: (\d+)/(\d+)", text).groups())
    assert total == 8
    # measured 8/8; a clip may slip with the order of events, most must not
    assert correct >= 6, f"demo recognized {correct} of 8 sample clips"
    # a second run reuses the index instead of rebuilding it
    out2 = io.StringIO()
    assert run_demo(index_path, speed=0.0, out=out2) == 0
    assert "building the index" not in out2.getvalue()
