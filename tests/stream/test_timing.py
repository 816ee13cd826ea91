"""stream/timing.py: the histograms of the daemon's health report, the GC pause timer,
and the daemon's use of them (health ``timing``, --debug-timing stamps). No timing asserts:
only counts, order and consistency of what is recorded."""

from __future__ import annotations

import gc
import math

import numpy as np

from tests.stream.helpers import FakeIndex, FakeMatcher
from torquematch.stream import protocol as P
from torquematch.stream.daemon import Daemon
from torquematch.stream.replay import stream_messages
from torquematch.stream.timing import GcTimer, Histogram, Timings


def test_histogram_quantiles_are_bucket_edges_within_a_quarter_octave():
    h = Histogram()
    values = np.linspace(1e-3, 1.0, 1000)
    for v in values:
        h.add(v)
    assert h.n == 1000 and math.isclose(h.total, values.sum()) and h.max == 1.0
    for q in (0.5, 0.9, 0.99):
        true = float(np.quantile(values, q))
        assert true <= h.quantile(q) <= true * 2**0.25 + 1e-12
    assert h.quantile(1.0) == 1.0  # capped at the largest value seen
    s = h.summary(scale=1e3)
    assert s["n"] == 1000 and s["max"] == 1000.0 and s["p50"] <= s["p90"] <= s["p99"] <= s["max"]


def test_histogram_ignores_what_is_not_a_duration_and_summarizes_empty():
    h = Histogram()
    for v in (float("nan"), float("inf"), -1.0):
        h.add(v)
    assert h.n == 0 and h.summary() == {"n": 0} and math.isnan(h.quantile(0.5))
    h.add(0.0)
    assert h.n == 1 and h.quantile(0.99) == 0.0


def test_gc_timer_counts_collections_until_uninstalled():
    t = GcTimer().install()
    try:
        assert gc.callbacks.count(t._callback) == 1
        t.install()  # idempotent
        assert gc.callbacks.count(t._callback) == 1
        gc.collect()
        assert t.pause_s[2].n >= 1
    finally:
        t.uninstall()
    n = t.pause_s[2].n
    gc.collect()
    assert t._callback not in gc.callbacks and t.pause_s[2].n == n
    assert set(t.summary()) == {"gen0_ms", "gen1_ms", "gen2_ms"}


def _messages(clips, n_streams: int) -> list[bytes]:
    per = [[P.encode(m) for m in stream_messages([clips[i % len(clips)]], f"s{i}")] for i in range(n_streams)]
    out = []
    for i in range(max(map(len, per))):
        out += [s[i] for s in per if i < len(s)]
    return out


def test_health_reports_the_batches_and_debug_timing_stamps_each_feature_frame(sample_dir):
    from torquematch.index.io import load_motion

    clip = load_motion(sample_dir / "hdm05" / "HDM_dg_squat1Reps_033_120.amc")
    d = Daemon(FakeIndex(), matcher_factory=FakeMatcher, debug_features=True, debug_timing=True)
    msgs = _messages([clip], 3)
    reports, sizes = [], (5, 12, 1)
    i = k = 0
    while i < len(msgs):
        n = sizes[k % len(sizes)]
        reports += d.handle_batch(msgs[i : i + n])
        i, k = i + n, k + 1
    t = d.health()["timing"]
    assert t["batches"] == k and t["batch_ms"]["n"] == k and t["batch_messages"]["n"] == k
    assert t["batch_messages"]["max"] == 12
    frames = [r for r in reports if r["type"] == "features"]
    assert len(frames) > 30
    # every frame completed by an input frame knows when that was read (the ones an end flushes: None)
    read = [r for r in frames if r["t_read"] is not None]
    assert len(frames) - len(read) <= 3 * 3  # at most the lag's frames of each of the 3 streams
    assert all(r["t_read"] <= r["t_done"] for r in read)  # read before matched: both on the one clock
    # without debug_timing, the reports carry no stamps
    plain = Daemon(FakeIndex(), matcher_factory=FakeMatcher, debug_features=True)
    plain_frames = [r for r in plain.handle_batch(msgs) if r["type"] == "features"]
    assert len(plain_frames) == len(frames) and not any("t_read" in r or "t_done" in r for r in plain_frames)


def test_timings_summary_names_every_phase():
    s = Timings().summary()
    assert {f"{p}_ms" for p in Timings.PHASES} <= set(s) and s["batches"] == 0
