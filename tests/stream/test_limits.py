"""Bounds on what one message or one peer can make the daemon do (issue 11):
resampling work per frame, open streams, idle streams, echoed text, error
bookkeeping and report volume, extreme values, deep nesting."""

from __future__ import annotations

import logging
import threading

import numpy as np
import pytest

from tests.stream.helpers import FakeIndex, FakeMatcher
from torquematch.index.errors import ResampleError
from torquematch.index.io import load_motion
from torquematch.stream import limits as L
from torquematch.stream import protocol as P
from torquematch.stream.daemon import Daemon
from torquematch.stream.replay import stream_messages
from torquematch.stream.window import MAX_ABS_TIME_S, Resampler


@pytest.fixture(scope="module")
def clip(sample_dir):
    return load_motion(sample_dir / "hdm05" / "HDM_dg_squat1Reps_033_120.amc")


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def _daemon(**kw) -> Daemon:
    return Daemon(FakeIndex(), matcher_factory=FakeMatcher, **kw)


def _run_bounded(fn, limit_s: float = 60.0):
    """fn() in a thread; a hang guard (the bug looped forever), not a speed test."""
    box: dict = {}

    def run() -> None:
        try:
            box["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - handed back to the test
            box["error"] = exc

    th = threading.Thread(target=run, daemon=True)
    th.start()
    th.join(limit_s)
    assert not th.is_alive(), f"did not return within {limit_s} s"
    if "error" in box:
        raise box["error"]
    return box["value"]


def _frame(clip, seq: int, t: float, f: int = 0, **extra) -> dict:
    root = clip.local_positions_m[f, 0] / clip.length_unit_m
    return {**P.frame_message("s", seq, t, root_pos=root, rotations=clip.local_rotations[f]), **extra}


# ------------------------------------------------------------------ item 1: one frame hangs the daemon


@pytest.mark.parametrize("t0", [1.7e18, 2.0**64 - 1, 1e30, 1e300])
def test_a_huge_first_capture_time_is_refused_without_work(clip, t0):
    r = Resampler(30.0)
    with pytest.raises(ResampleError, match="nanosecond"):
        _run_bounded(lambda: r.push(t0, clip.local_rotations[0], clip.local_positions_m[0]))
    assert r.t0 is None and r.k == 0  # nothing changed: a sane frame starts the stream
    assert len(r.push(5.0, clip.local_rotations[0], clip.local_positions_m[0])) == 1


def test_a_unix_epoch_clock_still_resamples_exactly(clip):
    r = Resampler(30.0)
    t0 = 1.7e9  # time.time() as the capture clock is legitimate
    ks = [k for i in range(41) for k, *_ in r.push(t0 + i / 120.0, clip.local_rotations[i], clip.local_positions_m[i])]
    assert ks == list(range(11))


def test_one_step_producing_too_many_frames_is_refused(clip):
    r = Resampler(30.0, max_outputs=100)
    r.push(0.0, clip.local_rotations[0], clip.local_positions_m[0])
    with pytest.raises(ResampleError, match="more than 100 resampled frames"):
        r.push(1000.0, clip.local_rotations[1], clip.local_positions_m[1])
    assert r.k == 1
    assert len(r.push(1.0, clip.local_rotations[1], clip.local_positions_m[1])) == 30


@pytest.mark.parametrize("t_bad", [1.7e18, 1e30, 1e300])
def test_daemon_rejects_a_huge_time_and_the_stream_goes_on(clip, t_bad):
    d = _daemon()
    msgs = list(stream_messages([clip], "s"))
    for m in msgs[:20]:
        d.handle_message(m)
    out = _run_bounded(lambda: d.handle_message(_frame(clip, 10_000, t_bad)))
    assert [(r["type"], r["code"]) for r in out] == [("error", "bad_value")]
    st = d.streams["s"]
    assert st.segments == 1 and st.frames_in == 19  # no gap restart, seq and t untouched
    out = [r for m in msgs[20:] for r in d.handle_message(m)]
    assert out[-1]["type"] == "stream_end" and out[-1]["frames_in"] == clip.n_frames


def test_daemon_rejects_a_huge_first_time(clip):
    d = _daemon()
    d.handle_message(next(iter(stream_messages([clip], "s"))))
    out = _run_bounded(lambda: d.handle_message(_frame(clip, 1, 1.7e18)))
    assert out[0]["code"] == "bad_value" and "nanosecond" in out[0]["message"]
    assert d.handle_message(_frame(clip, 2, 0.0)) == [] and d.streams["s"].frames_in == 1


# ------------------------------------------------------------------ item 4: bounded memory


def test_open_streams_are_capped(clip):
    d = _daemon(max_streams=3)
    hello = next(iter(stream_messages([clip], "x")))
    for i in range(3):
        assert d.handle_message({**hello, "stream": f"s{i}"})[0]["type"] == "stream_start"
    out = d.handle_message({**hello, "stream": "s3"})
    assert out[0]["code"] == "too_many_streams" and "s3" not in d.streams
    d.handle_message(P.end_message("s0"))
    assert d.handle_message({**hello, "stream": "s3"})[0]["type"] == "stream_start"


def test_idle_streams_are_ended(clip):
    clock = FakeClock()
    d = _daemon(idle_s=30.0, clock=clock)
    msgs = list(stream_messages([clip], "quiet"))
    for m in msgs[:40]:
        d.handle_message(m)
    clock.now += 10
    d.handle_message({**msgs[0], "stream": "busy"})
    clock.now += 25  # quiet: 35 s silent, busy: 25 s
    out = d.housekeeping()
    ends = [r for r in out if r["type"] == "stream_end"]
    assert [(r["stream"], r["reason"], r["frames_in"]) for r in ends] == [("quiet", "idle", 39)]
    assert "quiet" not in d.streams and "busy" in d.streams
    clock.now += 31  # housekeeping also runs from handle_message, about once a second
    out = d.handle_message(P.end_message("nobody"))
    assert [r["stream"] for r in out if r["type"] == "stream_end"] == ["busy"]


def test_a_huge_stream_id_or_type_is_echoed_clipped():
    d = _daemon()
    huge = "x" * 1_000_000
    for msg in ({"v": 1, "type": "frame", "stream": huge}, {"v": 1, "type": huge, "stream": "s"},
                {"v": 1, "type": "hello", "stream": "s", "up_axis": huge}):  # fmt: skip
        (rep,) = d.handle_message(msg)
        assert rep["type"] == "error" and rep["code"] != "internal"
        assert len(rep["message"]) <= L.MAX_MESSAGE_CHARS and len(rep["stream"] or "") <= L.MAX_ECHO_CHARS
        assert len(P.encode(rep)) < 5000


def test_error_bookkeeping_for_ids_never_opened_is_bounded():
    d = _daemon()
    for i in range(3 * L.MAX_TRACKED_IDS):
        d.handle_message(P.end_message(f"ghost{i}"))
    assert len(d.errors) <= L.MAX_TRACKED_IDS
    assert d.error_totals["unknown_stream"] == 3 * L.MAX_TRACKED_IDS
    assert d.error_counts(f"ghost{3 * L.MAX_TRACKED_IDS - 1}") == {"unknown_stream": 1}


# ------------------------------------------------------------------ item 5: errors at the right layer, rate-limited


def test_error_reports_are_rate_limited_per_stream_and_code():
    clock = FakeClock()
    d = _daemon(clock=clock)
    reps = [r for _ in range(100) for r in d.handle_message(P.end_message("ghost"))]
    reps += [r for r in d.handle_message(P.end_message("other"))]
    assert [r["stream"] for r in reps] == ["ghost"] * d.limiter.burst + ["other"]
    assert d.error_counts("ghost") == {"unknown_stream": 100}  # counted, only not all reported
    clock.now += 1.5
    (summary,) = [r for r in d.housekeeping() if r["type"] == "error"]
    assert summary["stream"] == "ghost" and summary["suppressed"] == 100 - d.limiter.burst
    assert summary["errors"] == 100
    assert d.handle_message(P.end_message("ghost"))[0]["code"] == "unknown_stream"  # a new window


def test_rate_limiter_keys_are_bounded():
    clock = FakeClock()
    rl = L.RateLimiter(burst=1, max_keys=10, clock=clock)
    assert all(rl.allow(i) for i in range(10))
    assert rl.allow(10) and not rl.allow(11)  # both share the overflow key
    assert len(rl._windows) == 11


def _nested(depth: int):
    v: list = []
    for _ in range(depth):
        v = [v]
    return v


@pytest.mark.parametrize("field", ["v", "type", "stream"])
def test_deeply_nested_fields_are_a_schema_error_not_internal(field):
    d = _daemon()
    msg = {"v": 1, "type": "end", "stream": "s", field: _nested(100_000)}
    (rep,) = d.handle_message(msg)
    assert rep["code"] in ("bad_version", "unknown_type", "bad_schema")
    assert len(rep["message"]) <= L.MAX_MESSAGE_CHARS


def test_extreme_pose_values_are_refused_before_the_features(clip):
    d = _daemon()
    msgs = list(stream_messages([clip], "s"))
    for m in msgs[:20]:
        d.handle_message(m)
    big = _frame(clip, 1000, 10.0)
    big["root_pos"] = np.array([1e300, 0.0, 0.0])
    (rep,) = d.handle_message(big)
    assert rep["code"] == "bad_value" and "limit" in rep["message"]
    assert d.streams["s"].frames_in == 19


class _NanFeatures:
    """IncrementalFeatures stand-in whose 5th frame is NaN."""

    lag_frames = 0

    def __init__(self, skeleton, config, up_axis="y", landmark_map=None):
        self.n = 0

    def push(self, rot, pos):
        self.n += 1
        return [(self.n - 1, np.full(4, np.nan if self.n == 5 else 1.0))]

    def flush(self):
        return []


class _RecordingMatcher(FakeMatcher):
    seen: list = []

    def push(self, frame_index, t_s, features):
        _RecordingMatcher.seen.append(np.asarray(features))
        return super().push(frame_index, t_s, features)


def test_non_finite_features_never_reach_the_matcher(clip):
    _RecordingMatcher.seen = []
    d = Daemon(FakeIndex(), matcher_factory=_RecordingMatcher, features_factory=_NanFeatures)
    reps = [r for m in list(stream_messages([clip], "s"))[:41] for r in d.handle_message(m)]
    assert [r["code"] for r in reps if r["type"] == "error"] == ["non_finite"]
    n_resampled = d.streams["s"].window.n_resampled  # 40 frames at 120 Hz -> 10 at 30 Hz
    assert n_resampled == 10
    assert len(_RecordingMatcher.seen) == n_resampled - 1 and all(np.isfinite(f).all() for f in _RecordingMatcher.seen)


def test_safe_repr_and_clip():
    assert len(L.safe_repr(_nested(100_000))) <= L.MAX_ECHO_CHARS
    assert L.clip("abc") == "abc" and L.clip(None) is None
    c = L.clip("y" * 10_000)
    assert len(c) <= L.MAX_ECHO_CHARS and "10000 chars" in c
    assert MAX_ABS_TIME_S >= 1e10  # a Unix-epoch clock in seconds must stay usable


# ------------------------------------------------------------------ item 3: overload is measured and reported


def test_lag_behind_real_time_is_measured_warned_and_reported(clip):
    clock = FakeClock()
    d = _daemon(clock=clock, health_s=1.0, warn_behind_s=1.0)
    msgs = list(stream_messages([clip], "slow"))
    reps: list[dict] = []
    for m in msgs[:-1]:
        clock.now += 2 / 120  # frames are 1/120 s apart; the daemon serves one every 2/120 s: half real time
        reps += d.handle_message(m)
    st = d.streams["slow"]
    hello_wall = 1000.0 + 2 / 120  # the lag counts from the hello's arrival
    expected = (clock.now - hello_wall) - (st.last_t - 0.0)
    assert expected > 1.0 and abs(st.behind_s - expected) < 1e-9 and st.max_behind_s == st.behind_s
    status = [r for r in reps if r["type"] == "health"]
    assert len(status) >= 2 and status[-1]["streams"][0]["stream"] == "slow"  # periodic, about once a clock second
    now = d.health()
    assert now["behind_real_time"] == 1 and now["streams"][0]["behind_s"] == round(st.behind_s, 3)
    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append  # type: ignore[method-assign]  (independent of other tests' logging setup)
    logger = logging.getLogger("torquematch.daemon")
    logger.addHandler(handler)
    old = logger.level, logger.disabled, logging.root.manager.disable
    logger.level, logger.disabled = logging.WARNING, False  # another test's logging.config may have disabled it
    logging.disable(logging.NOTSET)
    try:
        d.housekeeping()
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old[0])
        logger.disabled = old[1]
        logging.disable(old[2])
    assert any("behind real time" in r.getMessage() for r in records)
    end = d.handle_message(msgs[-1])[-1]
    assert end["type"] == "stream_end" and end["max_behind_s"] == round(expected, 3)


def test_a_sender_faster_than_real_time_has_no_lag(clip):
    clock = FakeClock()
    d = _daemon(clock=clock)
    for m in list(stream_messages([clip], "fast"))[:-1]:
        clock.now += 0.1 / 120
        d.handle_message(m)
    assert d.streams["fast"].max_behind_s <= 0.1 / 120 + 1e-12  # only the hello -> first frame step


def test_summaries_are_reported_for_error_codes_only():
    clock = FakeClock()
    d = _daemon(clock=clock)
    for _ in range(20):
        d.limiter.allow(("s", "lag-warning"))  # log-only keys are limited too, but never reported
        d.handle_message(P.end_message("s"))
    clock.now += 1.5
    assert [(r["code"], r["suppressed"]) for r in d.housekeeping() if r["type"] == "error"] == [("unknown_stream", 15)]


# ------------------------------------------------------------------ the batched path (Daemon.handle_batch)


def test_the_limits_hold_on_the_batched_path(clip):
    """Huge times, absurd poses, non-finite features and error floods inside
    the batches Server.dispatch hands to Daemon.handle_batch: refused the
    same way as one message at a time, and the stream goes on."""
    _RecordingMatcher.seen = []
    clock = FakeClock()
    d = Daemon(FakeIndex(), matcher_factory=_RecordingMatcher, features_factory=_NanFeatures, clock=clock)
    msgs = [P.encode(m) for m in list(stream_messages([clip], "s"))[:41]]
    huge_t = P.encode(_frame(clip, 10_000, 1.7e18))
    big = _frame(clip, 10_001, 10.0)
    big["root_pos"] = np.array([1e300, 0.0, 0.0])
    batch = msgs[:20] + [huge_t, P.encode(big)] + msgs[20:] + [P.encode(P.end_message("ghost"))] * 50
    reps = _run_bounded(lambda: d.handle_batch(batch))
    errors = [r for r in reps if r["type"] == "error"]
    assert [r["code"] for r in errors if r["stream"] == "s"] == ["bad_value", "bad_value", "non_finite"]
    assert len([r for r in errors if r["stream"] == "ghost"]) == d.limiter.burst  # rate-limited
    assert d.error_counts("ghost") == {"unknown_stream": 50}
    st = d.streams["s"]
    assert st.frames_in == 40 and st.window.n_resampled == 10
    assert len(_RecordingMatcher.seen) == 9 and all(np.isfinite(f).all() for f in _RecordingMatcher.seen)
    clock.now += 1.5
    (summary,) = [r for r in d.handle_batch([P.encode(P.end_message("s"))]) if r.get("suppressed")]
    assert summary["stream"] == "ghost" and summary["suppressed"] == 50 - d.limiter.burst


def test_an_idle_stream_with_staged_frames_ends_with_them(clip):
    """Idle expiry inside a batch: a stream that falls silent while another
    talks is ended by the batch's housekeeping with its staged frames
    computed first (its reports are the ones it gets alone)."""

    class TickingClock(FakeClock):  # one second per reading: the batch takes long in clock time
        def __call__(self) -> float:
            self.now += 1.0
            return self.now

    msgs = list(stream_messages([clip], "quiet"))[:60]
    alone = _daemon(clock=FakeClock())
    ref = [r for m in msgs for r in alone.handle_message(m)] + alone.close_all()
    d = _daemon(idle_s=30.0, clock=TickingClock(), health_s=None)
    other = {**msgs[0], "stream": "other"}  # re-sent: the same hello, a no-op that keeps "other" alive
    batch = [P.encode(m) for m in msgs] + [P.encode(other)] * 40
    out = d.handle_batch(batch)
    ends = [r for r in out if r["type"] == "stream_end"]
    assert [(r["stream"], r["reason"], r["frames_in"]) for r in ends] == [("quiet", "idle", 59)]
    assert "quiet" not in d.streams and "other" in d.streams and not d._staged
    kept = ("best", "match")
    mine = [(r["type"], r.get("time_s")) for r in out if r.get("stream") == "quiet" and r["type"] in kept]
    assert mine == [(r["type"], r.get("time_s")) for r in ref if r["type"] in kept]
    assert ("match", None) in mine and any(t == "best" for t, _ in mine)
