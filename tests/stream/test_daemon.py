"""The daemon: bad streams are rejected and counted while good ones are served,
in-process and over ZeroMQ; streaming features equal offline ones through the
socket; shutdown flushes open streams."""

from __future__ import annotations

import numpy as np
import pytest
import zmq

from tests.stream.helpers import Collector, DaemonThread, FakeIndex, FakeMatcher, sample_t30_index
from torquematch.index.features import FeatureConfig, batch_features
from torquematch.index.io import load_motion
from torquematch.stream import protocol as P
from torquematch.stream.daemon import Daemon
from torquematch.stream.replay import replay, stream_messages


@pytest.fixture(scope="module")
def clips(sample_dir):
    h = sample_dir / "hdm05"
    return [load_motion(h / "HDM_dg_squat1Reps_033_120.amc"), load_motion(h / "HDM_dg_kickLFront1Reps_017_120.amc")]


def _daemon(**kw) -> Daemon:
    return Daemon(FakeIndex(), matcher_factory=FakeMatcher, **kw)


def _bad_stream_messages(good_clip) -> list[bytes]:
    """Stream "bad": garbage, an unusable skeleton, then a usable one with NaNs,
    wrong sizes, out-of-order frames and a frame for a stream never opened."""
    sk = good_clip.skeleton
    J = sk.n_joints
    out = [b"\x93not msgpack at all \xc1", P.encode([1, 2, 3])]
    # a skeleton without limbs: landmarks cannot be mapped
    out.append(
        P.encode(
            {
                "v": 1,
                "type": "hello",
                "stream": "bad",
                "skeleton": {
                    "names": ["a", "b"],
                    "parents": [-1, 0],
                    "offsets": [[0, 0, 0], [0, 1, 0]],
                    "channels": [["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"], []],
                },
            }
        )
    )
    out.append(
        P.encode(P.frame_message("bad", 1, 0.0, root_pos=np.zeros(3), rotations=np.tile([0, 0, 0, 1.0], (J, 1))))
    )  # unknown_stream
    out.append(P.encode(P.hello_message("bad", sk, good_clip.length_unit_m)))
    rot = good_clip.local_rotations[0].copy()
    root = good_clip.local_positions_m[0, 0] / good_clip.length_unit_m
    out.append(P.encode(P.frame_message("bad", 1, 0.0, root_pos=root, rotations=rot)))  # fine
    nan_rot = rot.copy()
    nan_rot[3, 1] = np.nan
    out.append(P.encode(P.frame_message("bad", 2, 0.01, root_pos=root, rotations=nan_rot)))  # non_finite
    out.append(P.encode(P.frame_message("bad", 3, 0.02, root_pos=root, rotations=rot[:-1])))  # wrong_size
    out.append(P.encode(P.frame_message("bad", 1, 0.03, root_pos=root, rotations=rot)))  # out_of_order seq
    out.append(P.encode(P.frame_message("bad", 4, -1.0, root_pos=root, rotations=rot)))  # out_of_order t
    out.append(P.encode({**P.frame_message("bad", 5, 0.04, root_pos=root, rotations=rot), "v": 7}))  # bad_version
    return out


EXPECTED_BAD = {
    "bad_skeleton": 1,
    "unknown_stream": 1,
    "non_finite": 1,
    "wrong_size": 1,
    "out_of_order": 2,
    "bad_version": 1,
}


def _interleave(good: list[bytes], bad: list[bytes]) -> list[bytes]:
    out, step = [], max(1, len(good) // (len(bad) + 1))
    bad = list(bad)
    for i, g in enumerate(good):
        if i % step == 0 and bad:
            out.append(bad.pop(0))
        out.append(g)
    return out + bad


def _good_bytes(clip, stream="good") -> list[bytes]:
    return [P.encode(m) for m in stream_messages([clip], stream)]


def test_bad_stream_is_counted_while_the_good_one_is_served(clips):
    # no clock-driven health reports: on a loaded machine one run took over 10 s and got one more
    alone = _daemon(health_s=None)
    ref = [r for b in _good_bytes(clips[0]) for r in alone.handle_bytes(b)]
    d = _daemon(health_s=None)
    reports = [r for b in _interleave(_good_bytes(clips[0]), _bad_stream_messages(clips[0])) for r in d.handle_bytes(b)]
    good = [r for r in reports if r.get("stream") == "good"]
    # the good stream's reports are exactly what it gets alone
    assert [(r["type"], r.get("time_s")) for r in good] == [(r["type"], r.get("time_s")) for r in ref]
    assert good[-1]["type"] == "stream_end" and good[-1]["errors"] == 0
    assert good[-1]["frames_in"] == clips[0].n_frames
    errors = [r for r in reports if r["type"] == "error"]
    assert d.error_counts("bad") == EXPECTED_BAD
    assert d.error_counts(None) == {"bad_msgpack": 1, "bad_schema": 1}
    assert all(r["stream"] in ("bad", None) and r["message"] for r in errors)
    assert errors[-1]["errors"] == sum(EXPECTED_BAD.values())  # running count per stream in each report
    assert "bad" in d.streams and "good" not in d.streams  # bad still open (no end sent), good closed


def test_rehello_same_skeleton_keeps_state_and_a_gap_restarts(clips):
    d = _daemon(max_gap_s=0.5)
    msgs = list(stream_messages([clips[0]], "s"))
    for m in msgs[:50]:
        d.handle_message(m)
    assert d.handle_message(msgs[0]) == []  # identical hello: no-op
    assert d.streams["s"].frames_in == 49
    late = P.frame_message("s", 10_000, 100.0, root_pos=msgs[60]["root_pos"], rotations=msgs[60]["rotations"])
    out = d.handle_message(late)
    assert d.streams["s"].segments == 2
    assert [r["type"] for r in out][-1] == "match"  # the first segment was flushed and ended


def test_a_resent_identical_hello_is_not_parsed_again_but_a_changed_one_is(clips, monkeypatch):
    d = _daemon()
    msgs = list(stream_messages([clips[0]], "s"))
    for m in msgs[:20]:
        d.handle_bytes(P.encode(m))
    calls = []
    real = P.parse_hello
    monkeypatch.setattr(P, "parse_hello", lambda obj: calls.append(obj) or real(obj))
    st = d.streams["s"]
    assert d.handle_bytes(P.encode(msgs[0])) == [] and calls == []  # the same bytes: no second parse
    assert d.streams["s"] is st and st.frames_in == 19
    heavier = dict(msgs[0], body_mass_kg=90.0)  # another setup: parsed, the stream restarts
    out = d.handle_bytes(P.encode(heavier))
    assert len(calls) == 1 and "stream_start" in [r["type"] for r in out]
    assert d.streams["s"] is not st and d.streams["s"].window.config.body_mass_kg == 90.0


def test_a_hello_changed_in_place_and_sent_again_is_not_taken_for_the_same(clips):
    """An in-process caller that changes its hello dict and hands it in again gets the new setup:
    the re-sent-hello check compares with the bytes of the hello the stream opened with."""
    d = _daemon()
    msgs = list(stream_messages([clips[0]], "s"))
    hello = dict(msgs[0])
    d.handle_message(hello)
    hello["body_mass_kg"] = 90.0
    out = d.handle_message(hello)
    assert "stream_start" in [r["type"] for r in out]
    assert d.streams["s"].window.config.body_mass_kg == 90.0


@pytest.mark.parametrize("field", ["v", "type", "stream", "session"])
def test_arrays_in_envelope_fields_are_rejected_without_stopping_the_daemon(clips, field):
    """A frame (or any message) whose envelope field holds an array, in a batch with frames of the
    same layout, is rejected and counted; the daemon keeps serving the good stream's frames."""
    d = _daemon()
    good = list(stream_messages([clips[0]], "a"))
    bad = list(stream_messages([clips[1]], "b"))
    d.handle_batch([P.encode(good[0]), P.encode(bad[0])])
    n_before = d.streams["a"].frames_in
    hostile = dict(bad[5], **{field: np.array([1.0, 2.0])})
    lone = {"v": 1, "type": "frame", "stream": "x", field: np.array([1.0, 2.0])}
    batch = [P.encode(good[1]), P.encode(bad[1]), P.encode(hostile), P.encode(bad[2]), P.encode(lone)]
    d.handle_batch(batch)  # must not raise
    assert d.streams["a"].frames_in == n_before + 1
    assert sum(d.error_totals.values()) >= 2  # the hostile frame and the lone message, each counted
    d.handle_batch([P.encode(m) for m in good[2:6]])
    assert d.streams["a"].frames_in == n_before + 5


def test_features_through_zeromq_equal_offline_batch(clips):
    """replay -> ZeroMQ -> daemon -> PUB 'features' reports == batch_features."""
    d = _daemon(debug_features=True)
    with DaemonThread(d) as srv:
        col = Collector(srv.endpoints["pub"])
        ctx = zmq.Context.instance()
        probe = ctx.socket(zmq.PUSH)
        probe.connect(srv.endpoints["zmq_in"])
        col.wait_subscribed(lambda: probe.send(b"\xc1"))
        res = replay(motions=clips, to=srv.endpoints["zmq_in"], speed=0, stream="feat")
        reps = col.wait_for(lambda r: r.get("type") == "stream_end" and r.get("stream") == "feat")
        probe.close(0)
        col.close()
    cfg = FeatureConfig()
    feats = [r for r in reps if r["type"] == "features" and r["stream"] == "feat"]
    assert [r["frame_index"] for r in feats] == list(range(len(feats)))
    got = np.array([r["features"] for r in feats])
    # both clips were one stream: compare with the offline features of the concatenation
    both = clips[0].frames(0)
    both.local_rotations = np.concatenate([c.local_rotations for c in clips])
    both.local_positions_m = np.concatenate([c.local_positions_m for c in clips])
    ref = batch_features(both, cfg)
    assert got.shape == ref.shape
    assert np.max(np.abs(got - ref)) <= 1e-9 * max(1.0, np.max(np.abs(ref)))
    assert res.segments[1].start_s == pytest.approx(clips[0].n_frames / 120.0)


def test_errors_over_zeromq_and_shutdown_flushes_open_streams(clips):
    d = _daemon()
    with DaemonThread(d) as srv:
        col = Collector(srv.endpoints["pub"])
        ctx = zmq.Context.instance()
        push = ctx.socket(zmq.PUSH)
        push.connect(srv.endpoints["zmq_in"])
        col.wait_subscribed(lambda: push.send(b"\xc1"))
        good = _good_bytes(clips[1])
        for b in _interleave(good[:-1], _bad_stream_messages(clips[1])):  # no end: left open
            push.send(b)
        col.wait_for(lambda r: r.get("type") == "error" and r.get("code") == "bad_version")
        assert srv.out.lines and "zmq_in=tcp://127.0.0.1:" in srv.out.lines[0]
        srv.stop()  # like SIGTERM: every open stream is ended and flushed
        reps = col.wait_for(lambda r: r.get("type") == "stream_end" and r.get("stream") == "good", timeout=10)
        push.close(0)
        col.close()
    ends = {r["stream"]: r for r in reps if r["type"] == "stream_end"}
    assert ends["good"]["frames_in"] == clips[1].n_frames and ends["good"]["errors"] == 0
    # ended at shutdown with one good frame: also too short for the feature filter
    assert d.error_counts("bad") == {**EXPECTED_BAD, "too_short": 1}
    assert ends["bad"]["errors"] == sum(EXPECTED_BAD.values()) + 1
    assert any(r["type"] == "match" and r["stream"] == "good" for r in reps)


def test_channel_stream_of_a_bvh_gives_its_offline_features(sample_dir):
    """A client sending a BVH file's own channel lines (what Axis Neuron-style
    senders stream) gets the features the index would compute from the file."""
    from tests.stream.test_protocol import _bvh_channel_rows
    from torquematch.index.bvh import read_bvh

    path = sample_dir / "cmu" / "13_11.bvh"
    motion = read_bvh(path)
    rows = _bvh_channel_rows(path)
    d = _daemon(debug_features=True)
    d.handle_message(P.hello_message("bvh", motion.skeleton, motion.length_unit_m, motion.up_axis, motion.rate_hz))
    reps = []
    for f, row in enumerate(rows):
        reps += d.handle_bytes(P.encode(P.frame_message("bvh", f, f / motion.rate_hz, channels=row)))
    reps += d.handle_message(P.end_message("bvh"))
    got = np.array([r["features"] for r in reps if r["type"] == "features"])
    ref = batch_features(motion, FeatureConfig())
    assert got.shape == ref.shape
    assert np.max(np.abs(got - ref)) <= 1e-9 * max(1.0, np.max(np.abs(ref)))


def test_record_start_stop_saves_a_bvh_and_queues_the_addition(clips, tmp_path):
    """Socket-free: the recorded frames become a BVH of the same length; the
    Daemon queues {"action": "add"} for its runner; bad requests are bad_record."""
    from torquematch.index.bvh import read_bvh

    clip = clips[0]
    d = _daemon(record_dir=tmp_path / "rec")
    msgs = list(stream_messages([clip], "s"))
    out = d.handle_message(msgs[0])  # hello
    out += d.handle_message(P.record_stop_message("s"))  # not recording
    out += d.handle_message(P.record_start_message("s", "squat"))
    for m in msgs[1:-1]:
        out += d.handle_message(m)
    out += d.handle_message(P.record_stop_message("s"))
    out += d.handle_message(P.record_start_message("nobody", "x"))
    out += d.handle_message({"v": 1, "type": "record_start", "stream": "s", "label": ""})
    codes = [r["code"] for r in out if r["type"] == "error"]
    assert codes == ["bad_record", "unknown_stream", "bad_schema"]
    saved = [r for r in out if r["type"] == "record" and r["state"] == "saved"]
    assert len(saved) == 1 and saved[0]["frames"] == clip.n_frames and saved[0]["rate_hz"] == clip.rate_hz
    back = read_bvh(saved[0]["path"])
    assert back.n_frames == clip.n_frames
    assert d.take_requests() == [{"action": "add", "path": saved[0]["path"], "label": "squat", "stream": "s"}]
    assert d.take_requests() == []
    # without --record-dir, recording is refused
    d2 = _daemon()
    d2.handle_message(msgs[0])
    assert d2.handle_message(P.record_start_message("s", "squat"))[0]["code"] == "bad_record"
    # reload needs no stream
    assert d2.handle_message(P.reload_message()) == [] and d2.take_requests() == [{"action": "reload"}]


def test_an_open_recording_is_saved_when_the_stream_ends(clips, tmp_path):
    d = _daemon(record_dir=tmp_path)
    msgs = list(stream_messages([clips[1]], "s"))
    d.handle_message(msgs[0])
    d.handle_message(P.record_start_message("s", "kick"))
    out = [r for m in msgs[1:] for r in d.handle_message(m)]
    assert [r["state"] for r in out if r["type"] == "record"] == ["saved"]
    assert [r["action"] for r in d.take_requests()] == ["add"]


def test_hello_body_mass_reaches_the_dynamics(clips):
    """body_mass_kg in the hello replaces the index's 73 kg for that stream only."""
    clip = clips[0]
    seen = {}

    def features_factory(skeleton, config, **kw):
        from torquematch.index.features import IncrementalFeatures

        seen[len(seen)] = config.body_mass_kg
        return IncrementalFeatures(skeleton, config, **kw)

    d = Daemon(FakeIndex(), matcher_factory=FakeMatcher, features_factory=features_factory)
    light = P.hello_message("light", clip.skeleton, clip.length_unit_m, body_mass_kg=55.0, height_m=1.62)
    start = d.handle_message(light)[0]
    assert start["body_mass_kg"] == 55.0 and start["height_m"] == 1.62
    assert d.handle_message(P.hello_message("default", clip.skeleton, clip.length_unit_m))[0]["body_mass_kg"] == 73.0
    assert seen == {0: 55.0, 1: 73.0}
    bad = d.handle_message(P.hello_message("x", clip.skeleton, clip.length_unit_m, body_mass_kg=73000.0))
    assert bad[0]["code"] == "bad_value" and "body_mass_kg" in bad[0]["message"]
    bad = d.handle_message(P.hello_message("x", clip.skeleton, clip.length_unit_m, height_m=175.0))
    assert bad[0]["code"] == "bad_value" and "height_m" in bad[0]["message"]


@pytest.mark.parametrize("threshold, state", [(2.0, "known"), (0.5, "unknown")])
def test_best_reports_carry_relative_distance_and_an_open_set_state(clips, threshold, state):
    class Thresholded(FakeMatcher):  # candidates at distance 1.0
        def __init__(self, *a):
            super().__init__(*a)
            self.threshold = threshold

    d = Daemon(FakeIndex(), matcher_factory=Thresholded)
    out = [r for m in stream_messages([clips[0]], "s") for r in d.handle_message(m)]
    best = [r for r in out if r["type"] == "best"]
    assert best and all(r["state"] == state and r["threshold"] == threshold for r in best)
    assert all(c["relative_distance"] == pytest.approx(1.0 / threshold) for r in best for c in r["candidates"])


class _EchoMatcher:
    """A matcher whose every report carries a value of the features it got,
    so that any change in a stream's features shows in its reports."""

    def __init__(self, index, config, stream):
        self.n = 0

    def push(self, frame_index, t_s, features):
        self.n += 1
        return [{"type": "best", "time_s": t_s, "frame": frame_index, "value": float(np.sum(features))}]

    def end(self):
        return [{"type": "match", "label": "x", "motion": "m", "frames": self.n}] if self.n else []


def _hostile_stream(hdm: list, cmu) -> list[bytes]:
    """Stream "b": good frames, then a NaN frame, a short frame, an out-of-order
    one, 20 frames with absurd (finite) root positions (refused by the pose limits), a
    gap that restarts it, a new hello with another skeleton, its end."""
    msgs = [m for m in stream_messages(hdm, "b") if m["type"] != "end"]
    out = [P.encode(m) for m in msgs[:80]]
    fr = msgs[80]
    nan = {
        **fr,
        "rotations": np.where(
            np.arange(np.size(fr["rotations"])).reshape(np.shape(fr["rotations"])) == 5, np.nan, fr["rotations"]
        ),
    }
    out += [P.encode(nan), P.encode({**fr, "rotations": np.asarray(fr["rotations"])[:-2]}), P.encode(msgs[10])]
    for m in msgs[80:100]:
        out.append(P.encode({**m, "root_pos": np.asarray(m["root_pos"]) * 1e306}))
    out += [P.encode(m) for m in msgs[100:160]]
    out += [P.encode({**m, "seq": m["seq"] + 1000, "t": m["t"] + 30.0}) for m in msgs[160:200]]  # 30 s gap
    out += [P.encode(m) for m in stream_messages([cmu], "b")][:150]  # a new skeleton, then its frames
    out.append(P.encode(P.end_message("b")))  # ends mid-way
    return out


def _reports_of(reports, stream):
    return [
        {k: (np.asarray(v).tolist() if k == "features" else v) for k, v in r.items()}
        for r in reports
        if r.get("stream") == stream
    ]


def _in_batches(d: Daemon, messages: list, sizes=(1, 7, 64, 3, 256, 2)) -> list[dict]:
    """Every report of ``messages`` handed to ``d.handle_batch`` in batches of
    varying sizes (what one poll may read)."""
    reports, i, k = [], 0, 0
    with np.errstate(all="ignore"):  # should an absurd pose get through, its physics overflows
        while i < len(messages):
            n = sizes[k % len(sizes)]
            reports += d.handle_batch(messages[i : i + n])
            i, k = i + n, k + 1
    return reports


def test_batched_streams_stay_independent(clips, sample_dir):
    """Stream a's reports (features, matcher input, times) are exactly the same
    whether it is served alone one message at a time or in batches shared with
    a hostile stream b (bad frames, absurd root positions, a gap restart, a new
    skeleton, an end mid-batch) and a CMU stream c."""
    from torquematch.index.io import load_motion

    cmu = load_motion(sample_dir / "cmu" / "13_11.bvh")
    a = [P.encode(m) for m in stream_messages(clips, "a")]
    b = _hostile_stream(clips[::-1], cmu)
    c = [P.encode(m) for m in stream_messages([cmu], "c")]
    # a clock that stands still: the stream_end's lag fields (behind_s) measure wall time, not the batching
    alone = Daemon(FakeIndex(), matcher_factory=_EchoMatcher, debug_features=True, clock=lambda: 0.0)
    ref = [r for m in a for r in alone.handle_bytes(m)]
    assert sum(r["type"] == "features" for r in ref) > 60
    mixed = []
    for i in range(max(len(a), len(b), len(c))):
        mixed += [s[i] for s in (a, b, c) if i < len(s)]
    d = Daemon(FakeIndex(), matcher_factory=_EchoMatcher, debug_features=True, clock=lambda: 0.0)
    flat = _in_batches(d, mixed)
    assert _reports_of(flat, "a") == _reports_of(ref, "a")
    # b really was hostile: its errors, a restart and a second stream_start, its end
    codes = d.error_counts("b")
    assert codes.get("non_finite") == 1 and codes.get("wrong_size") == 1 and codes.get("out_of_order") == 1
    assert codes.get("bad_value") == 20  # the absurd root positions, refused before the window
    assert sum(r["type"] == "stream_start" for r in flat if r.get("stream") == "b") == 2
    assert any(r["type"] == "stream_end" for r in flat if r.get("stream") == "b")
    assert any(r["type"] == "features" for r in flat if r.get("stream") == "c")


def test_frames_checked_together_give_the_reports_of_frames_checked_one_by_one(clips, sample_dir, monkeypatch):
    """Frames of one poll are decoded and checked together (protocol.parse_frames): every
    report, the hostile stream b's error reports (codes, messages, counts) included, is the
    one of the same batches with every frame parsed on its own; stream a's are its reports
    alone; and most frames really took the batch path."""
    cmu = load_motion(sample_dir / "cmu" / "13_11.bvh")
    a = [P.encode(m) for m in stream_messages(clips, "a")]
    b = _hostile_stream(clips[::-1], cmu)
    mixed = [m for pair in zip(a, b) for m in pair] + a[len(b) :] + b[len(a) :]
    sizes = (64, 5, 256, 1, 2, 33)

    def daemon():
        return Daemon(FakeIndex(), matcher_factory=_EchoMatcher, debug_features=True, clock=lambda: 0.0)

    alone = daemon()
    ref_a = [r for m in a for r in alone.handle_bytes(m)]
    with monkeypatch.context() as mp:
        mp.setattr(Daemon, "_parse_frames", lambda self, objs: {})  # every frame parsed alone
        ref = _in_batches(daemon(), mixed, sizes)
    one_by_one = []
    parse_frame = P.parse_frame

    def counting(obj, hello):
        one_by_one.append(obj.get("seq"))
        return parse_frame(obj, hello)

    monkeypatch.setattr(P, "parse_frame", counting)
    flat = _in_batches(daemon(), mixed, sizes)
    assert any(r["type"] == "error" for r in ref if r.get("stream") == "b")
    for sid in ("a", "b"):
        assert _reports_of(flat, sid) == _reports_of(ref, sid), sid
    assert _reports_of(flat, "a") == _reports_of(ref_a, "a")
    assert len(one_by_one) < 0.25 * len(mixed)  # lone frames, bad ones, those behind their hello in a batch


def test_a_hello_with_its_own_body_mass_shares_a_batch_with_other_streams(clips):
    """A stream announcing body_mass_kg and one that does not, in the same poll batches: each
    gets the features (to rounding) and the reports it gets alone (the batch used to fail on
    their two feature configurations)."""
    a = [P.encode(m) for m in stream_messages([clips[0]], "a")]
    b = [P.encode(m) for m in stream_messages([clips[0]], "b", body_mass_kg=55.0)]

    def daemon():
        return Daemon(FakeIndex(), matcher_factory=_EchoMatcher, debug_features=True, clock=lambda: 0.0)

    refs = {}
    for sid, msgs in (("a", a), ("b", b)):
        alone = daemon()
        refs[sid] = [r for r in _in_batches(alone, msgs, (1,)) if r["type"] == "features"]
    flat = _in_batches(daemon(), [m for pair in zip(a, b) for m in pair], (64, 7, 256))
    assert not [r for r in flat if r["type"] == "error"]
    for sid in ("a", "b"):
        got = np.stack([r["features"] for r in flat if r["type"] == "features" and r["stream"] == sid])
        ref = np.stack([r["features"] for r in refs[sid]])
        assert got.shape == ref.shape and np.allclose(got, ref, rtol=1e-12, atol=1e-12), sid
    fa, fb = (np.stack([r["features"] for r in refs[s]]) for s in "ab")
    assert not np.allclose(fa, fb)  # the mass reached b's dynamics


@pytest.fixture(scope="module")
def sample_index(sample_dir):
    """An in-memory T30 index of the shipped HDM05 sample's actors bd and bk."""
    return sample_t30_index(sample_dir)


def test_batched_knn_and_matchers_give_each_stream_its_own_reports(sample_index, clips, sample_dir):
    """With the real StreamMatcher (one kNN search for the whole batch,
    matcher.knn_many): stream a's reports alone, one message at a time, equal
    its reports in batches shared with the hostile stream b and a CMU stream."""
    cmu = load_motion(sample_dir / "cmu" / "13_11.bvh")
    a = [P.encode(m) for m in stream_messages(clips, "a")]
    b = _hostile_stream(clips[::-1], cmu)
    c = [P.encode(m) for m in stream_messages([clips[1]], "c")]
    alone = Daemon(sample_index, clock=lambda: 0.0)  # a still clock: behind_s measures wall time
    ref = [r for m in a for r in alone.handle_bytes(m)]
    assert sum(r["type"] == "best" for r in ref) >= 10 and any(r["type"] == "match" for r in ref)
    mixed = []
    for i in range(max(len(a), len(b), len(c))):
        mixed += [s[i] for s in (a, b, c) if i < len(s)]
    d = Daemon(sample_index, clock=lambda: 0.0)
    d.prepare()
    search = d.matcher_factory.model.search
    rows = []  # query rows per kNN call
    knn = search.knn

    def counting(x, k):
        rows.append(len(np.atleast_2d(x)))
        return knn(x, k)

    search.knn = counting
    flat = _in_batches(d, mixed)
    assert _reports_of(flat, "a") == _reports_of(ref, "a")
    assert any(r["type"] == "best" for r in flat if r.get("stream") == "c")
    assert max(rows) > 8 and sum(rows) > 2 * len(rows)  # the batches' frames were searched together


def test_emitted_reports_are_the_returned_ones_in_order_and_leave_frame_by_frame(sample_index, clips, sample_dir):
    """handle_batch(..., emit): the same reports, in the same order, as the returned
    list without it (the real matcher and its batched kNN; a hostile
    stream in the mix), handed out in several pieces per batch (a stream's reports
    leave before the rest of the batch is computed), and nothing returned."""
    cmu = load_motion(sample_dir / "cmu" / "13_11.bvh")
    streams = [[P.encode(m) for m in stream_messages([clips[i % 2]], f"s{i}")] for i in range(4)]
    streams.append(_hostile_stream(clips[::-1], cmu))
    mixed = []
    for i in range(max(map(len, streams))):
        mixed += [s[i] for s in streams if i < len(s)]
    ref_d = Daemon(sample_index, clock=lambda: 0.0)
    ref = _in_batches(ref_d, mixed)
    d = Daemon(sample_index, clock=lambda: 0.0)
    pieces: list[list[dict]] = []
    returned, calls, i, k = [], 0, 0, 0
    sizes = (1, 7, 64, 3, 256, 2)
    with np.errstate(all="ignore"):
        while i < len(mixed):
            n = sizes[k % len(sizes)]
            returned += d.handle_batch(mixed[i : i + n], emit=lambda reps: pieces.append(list(reps)))
            i, k, calls = i + n, k + 1, calls + 1
    flat = [r for p in pieces for r in p]
    assert returned == []
    assert [r["type"] for r in flat] == [r["type"] for r in ref]
    for sid in [f"s{i}" for i in range(4)] + ["b"]:
        assert _reports_of(flat, sid) == _reports_of(ref, sid)
    assert sum(r["type"] == "best" for r in flat) >= 20 and any(r["type"] == "error" for r in flat)
    assert len(pieces) > 2 * calls  # frame by frame, not one piece per batch


def test_prepare_computes_the_feature_filter_before_the_first_hello():
    """Daemon.prepare() makes the Savitzky-Golay bank every stream's window uses (its
    first computation imports scipy.signal: not on the first hello's path)."""
    from torquematch.index import dynamics

    dynamics._savgol_bank.cache_clear()
    d = _daemon()
    cfg = d.feature_config
    d.prepare()
    assert dynamics._savgol_bank.cache_info().currsize == 1
    dynamics.savgol_bank(cfg.filter_half_width, cfg.filter_polyorder, cfg.rate_hz)
    assert dynamics._savgol_bank.cache_info().hits >= 1  # the same key a window asks for


def test_messages_handed_in_by_more_join_the_batch_with_the_same_reports(sample_index, clips, sample_dir):
    """handle_batch(..., more): the messages ``more`` returns (until it returns none) are
    staged with the batch's before any feature frame is computed; every stream's reports
    (a hostile one in the mix, the real matcher) are those of the same messages in one batch."""
    cmu = load_motion(sample_dir / "cmu" / "13_11.bvh")
    streams = [[P.encode(m) for m in stream_messages([clips[i % 2]], f"s{i}")] for i in range(3)]
    streams.append(_hostile_stream(clips[::-1], cmu))
    mixed = []
    for i in range(max(map(len, streams))):
        mixed += [s[i] for s in streams if i < len(s)]
    sizes = (1, 7, 64, 3, 256, 2)
    ref = _in_batches(Daemon(sample_index, clock=lambda: 0.0), mixed, sizes)
    d = Daemon(sample_index, clock=lambda: 0.0)
    flat, calls, pendings, i, k = [], [], [], 0, 0
    with np.errstate(all="ignore"):
        while i < len(mixed):
            n = sizes[k % len(sizes)]
            part = mixed[i : i + n]
            pieces = [part[j : j + 2] for j in range(1, len(part), 2)]  # the rest of the batch, two at a time
            calls.append(0)

            def more(pending: bool, pieces: list = pieces) -> list[bytes]:
                calls[-1] += 1
                pendings.append(pending)
                return pieces.pop(0) if pieces else []

            flat += d.handle_batch(part[:1], more=more)
            assert not pieces and calls[-1] == (len(part) - 1 + 1) // 2 + 1  # called until it had none
            i, k = i + n, k + 1
    for sid in ["s0", "s1", "s2", "b"]:
        assert _reports_of(flat, sid) == _reports_of(ref, sid), sid
    assert sum(r["type"] == "best" for r in flat) >= 10 and any(r["type"] == "error" for r in flat)
    assert d.timings.batches == k and d.timings.batch_messages.n == k
    assert any(pendings) and not all(pendings)  # told whether feature frames wait to be computed


def test_deferred_housekeeping_after_each_batch_gives_the_same_reports(sample_index, clips, sample_dir, monkeypatch):
    """The Server's way (``defer_housekeeping``: the matchers' housekeeping held back until
    ``after_batch``, run once the batch's reports are out) gives every stream the same reports
    as the matchers' own housekeeping inside push (the real matcher, a hostile stream in the mix)."""
    from torquematch.stream.matcher import StreamMatcher

    if not hasattr(StreamMatcher, "defer_housekeeping"):
        pytest.skip("this StreamMatcher has no deferred housekeeping")
    cmu = load_motion(sample_dir / "cmu" / "13_11.bvh")
    streams = [[P.encode(m) for m in stream_messages([clips[i % 2]] * 2, f"s{i}")] for i in range(4)]
    streams.append(_hostile_stream(clips[::-1], cmu))
    mixed = []
    for i in range(max(map(len, streams))):
        mixed += [s[i] for s in streams if i < len(s)]
    from torquematch.index.spring import SpringBank

    # squeezes due often on this small index (both runs): a squeeze changes no bit, so reports stay equal
    monkeypatch.setattr(SpringBank, "_wants_squeeze", lambda self: self._n_dead >= 4)
    ref = _in_batches(Daemon(sample_index, clock=lambda: 0.0), mixed)
    did: list[bool] = []  # what each deferred housekeeping call returned: whether it dropped cells
    real = StreamMatcher.housekeeping
    monkeypatch.setattr(StreamMatcher, "housekeeping", lambda self: did.append(real(self)) or did[-1])
    d = Daemon(sample_index, clock=lambda: 0.0)
    d.defer_housekeeping = True
    runs = []
    after = d.after_batch
    d.after_batch = lambda: (runs.append(len(d._deferred)), after())
    out: list[dict] = []
    i, k, sizes = 0, 0, (1, 7, 64, 3, 256, 2)  # _in_batches' batches
    with np.errstate(all="ignore"):
        while i < len(mixed):
            n = sizes[k % len(sizes)]
            out += d.handle_batch(mixed[i : i + n])
            d.after_batch()
            i, k = i + n, k + 1
    for sid in [f"s{i}" for i in range(4)] + ["b"]:
        assert _reports_of(out, sid) == _reports_of(ref, sid)
    assert max(runs) >= 4 and all(st.matcher.defer_housekeeping for st in d.streams.values())
    assert any(did)  # the held-back squeeze really ran, after its batch


def test_frame_layout_numbers_group_equal_layouts_and_stay_unique():
    """A batch groups its frames by a number per ``frame_layout_key`` (not the key's tuple): equal keys
    share it, other keys get others, and a cleared table never hands out a number again."""
    d = Daemon(FakeIndex(), matcher_factory=FakeMatcher)
    a, b, c = (("rig", 1), 2), (("rig", 1), 2), (("rig", 2), 2)
    assert d._layout_id(a) == d._layout_id(b) != d._layout_id(c)
    seen = {d._layout_id(a), d._layout_id(c)}
    for i in range(600):  # past the table's bound: it is cleared, numbers go on
        n = d._layout_id(("other", i))
        assert n not in seen
        seen.add(n)
    assert len(d._layout_ids) <= 256 and d._layout_id(a) not in (0, 1)  # a is numbered anew after the clear


def test_streams_of_one_rig_parse_their_frames_together(clips):
    """Two streams of one skeleton get one layout number, so their frames of a batch are one group."""
    d = Daemon(FakeIndex(), matcher_factory=FakeMatcher)
    msgs = [list(stream_messages([clips[0]], sid))[:6] for sid in ("x", "y")]
    d.handle_batch([P.encode(m[0]) for m in msgs])
    d.handle_batch([P.encode(f) for pair in zip(msgs[0][1:], msgs[1][1:]) for f in pair])
    assert d.streams["x"].frame_key is not None and d.streams["x"].frame_key == d.streams["y"].frame_key
    assert d.streams["x"].frames_in == d.streams["y"].frames_in == 5
