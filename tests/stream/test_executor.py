"""The executor seam (stream/executor.py) with thread workers, no Ray: streams
sharded over workers get the in-process daemon's reports, in order; a killed
worker costs only its own streams, which restart from their next hello; a
stalled worker shows as backlog, and a full queue blocks or drops-and-counts."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import pytest

from tests.stream.helpers import Collector, DaemonThread, FakeIndex, FakeMatcher
from torquematch.index.io import load_motion
from torquematch.stream import protocol as P
from torquematch.stream.daemon import Daemon
from torquematch.stream.executor import ShardedExecutor, ThreadBackend, choose_worker, stable_hash
from torquematch.stream.replay import stream_messages

STREAMS = ("s0", "s1", "s2", "s3", "s4", "s5")


@pytest.fixture(scope="module")
def clip(sample_dir):
    return load_motion(sample_dir / "hdm05" / "HDM_dg_squat1Reps_033_120.amc")


def _daemon() -> Daemon:
    # a clock that stands still: stream_end's lag behind real time (wall clock) is then the same everywhere
    return Daemon(FakeIndex(), matcher_factory=FakeMatcher, clock=lambda: 0.0)


def _interleaved(clip, streams=STREAMS, hello_every_s: float | None = 1.0) -> list[bytes]:
    """Every stream plays the clip; their messages interleaved round-robin."""
    per = [[P.encode(m) for m in stream_messages([clip], s, hello_every_s=hello_every_s)] for s in streams]
    return [m for group in zip(*per) for m in group]


def _by_stream(reports: list[dict]) -> dict:
    out: dict = {}
    for r in reports:
        out.setdefault(r.get("stream"), []).append(r)
    return out


def _sharded(n: int = 2, **kw) -> tuple[ShardedExecutor, ThreadBackend]:
    backend = ThreadBackend(_daemon, n)
    return ShardedExecutor(backend, FakeIndex(), **kw), backend


def _run(ex: ShardedExecutor, msgs: list[bytes]) -> list[dict]:
    out: list[dict] = []
    for m in msgs:
        out.extend(ex.submit(m))
        out.extend(ex.poll())
    out.extend(ex.drain(None))
    return out


def test_stable_hash_is_the_same_in_another_process_and_death_moves_only_its_streams():
    ids = [f"performer-{i}" for i in range(40)]
    here = [choose_worker(s, [0, 1, 2]) for s in ids]
    code = ("from torquematch.stream.executor import choose_worker; "
            f"print([choose_worker(s, [0, 1, 2]) for s in {ids!r}])")  # fmt: skip
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    there = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60,
                           check=True)  # fmt: skip
    assert eval(there.stdout) == here  # noqa: S307  our own list literal
    assert set(here) == {0, 1, 2}, "40 streams should land on all 3 workers"
    after = [choose_worker(s, [0, 2]) for s in ids]
    assert all(a == h for a, h in zip(after, here) if h != 1), "a stream of a live worker moved"
    assert stable_hash("x") == stable_hash("x") and stable_hash("x") != stable_hash("y")


def test_sharded_reports_equal_in_process_per_stream_in_order(clip):
    msgs = _interleaved(clip)
    ref = _daemon()
    expected = _by_stream([r for m in msgs for r in ref.handle_bytes(m)])
    ex, _ = _sharded(3, batch_max=7)
    try:
        got = _by_stream(_run(ex, msgs))
        assert len({ex.owner_of(s) for s in STREAMS} - {None}) == 0  # all ended: no owner left
        assert got == expected
        st = ex.stats()
        assert sum(w["messages"] for w in st["per_worker"]) == len(msgs)
        assert sum(1 for w in st["per_worker"] if w["messages"]) >= 2, "6 streams should use more than one worker"
        assert st["backlog"] == 0 and st["dropped"] == 0 and st["latency_ms"]["n"] == len(msgs)
    finally:
        ex.close()


def test_killed_worker_costs_only_its_streams_which_restart_from_hello(clip):
    # no periodic hellos: a re-sent hello would (rightly) restart a lost stream at once
    msgs = _interleaved(clip, hello_every_s=None)
    ref = _daemon()
    expected = _by_stream([r for m in msgs for r in ref.handle_bytes(m)])
    ex, backend = _sharded(2, batch_max=5)
    out: list[dict] = []
    try:
        half = len(msgs) // 2
        for m in msgs[:half]:
            out.extend(ex.submit(m) + ex.poll())
        victim = ex.owner_of("s0")
        doomed = {s for s in STREAMS if ex.owner_of(s) == victim}
        assert doomed and doomed != set(STREAMS)
        backend.kill(victim)
        for m in msgs[half:]:
            out.extend(ex.submit(m) + ex.poll())
        out.extend(ex.drain(None))
        got = _by_stream(out)
        for s in STREAMS:
            if s in doomed:
                lost = [r for r in got[s] if r.get("code") == "worker_lost"]
                assert len(lost) == 1 and f"worker {victim} died" in lost[0]["message"]
                assert not any(r["type"] == "stream_end" for r in got[s]), "a lost stream cannot end normally"
            else:
                assert got[s] == expected[s], f"stream {s} on a live worker changed"
        assert ex.stats()["per_worker"][victim]["deaths"] == 1 and ex.stats()["dropped_lost"] > 0
        health = ex.health_fields()
        assert [w["restarts"] for w in health["workers"]] == [int(w == victim) for w in range(2)]
        assert health["lost_streams"] == len(doomed) and health["dropped_lost"] == ex.stats()["dropped_lost"]
        # the next hello opens a lost stream afresh (on the respawned or the other worker)
        again = [P.encode(m) for m in stream_messages([clip], "s0")]
        got2 = _by_stream(_run(ex, again))["s0"]
        assert got2 == expected["s0"]
    finally:
        ex.close()


def _without_resume_notice(reports: list[dict]) -> list[dict]:
    return [r for r in reports if r.get("code") != "worker_lost"]


@pytest.mark.parametrize("noticed", ["while open", "after the ends"])
def test_a_dead_workers_streams_resume_by_replay_with_the_uninterrupted_reports(clip, noticed):
    # "while open": every call answered, then the kill: the next call fails while the streams are open.
    # "after the ends": the kill with calls queued; the death may be noticed only once every end was sent
    msgs = _interleaved(clip)  # periodic hellos too: part of each stream's history
    ref = _daemon()
    expected = _by_stream([r for m in msgs for r in ref.handle_bytes(m)])
    ex, backend = _sharded(2, batch_max=5, resume_max=100_000)
    out: list[dict] = []
    try:
        for m in msgs[: len(msgs) // 2]:
            out.extend(ex.submit(m) + ex.poll())
        if noticed == "while open":
            out.extend(ex.drain(None))
        victim = ex.owner_of("s0")
        doomed = {s for s in STREAMS if ex.owner_of(s) == victim}
        backend.kill(victim)  # its calls in flight and queued are lost with it
        for m in msgs[len(msgs) // 2 :]:
            out.extend(ex.submit(m) + ex.poll())
        out.extend(ex.drain(None))
        got = _by_stream(out)
        for s in STREAMS:
            if s in doomed:
                notice = [r for r in got[s] if r.get("code") == "worker_lost"]
                assert len(notice) == 1 and notice[0]["resumed"] is True
                if noticed == "while open":  # resumed mid-stream: its end came from the worker it resumed on
                    assert got[s].index(notice[0]) < [r["type"] for r in got[s]].index("stream_end")
                assert _without_resume_notice(got[s]) == expected[s], f"resumed stream {s} differs"
            else:
                assert got[s] == expected[s], f"stream {s} on a live worker changed"
        h = ex.health_fields()
        assert h["resumed"] == len(doomed) and h["lost_streams"] == 0 and h["dropped_lost"] == 0
        assert h["workers"][victim]["restarts"] == 1
        assert not ex.history and not ex.ending, "ended streams keep no history"
        assert h["history_messages"] == 0
    finally:
        ex.close()


def test_a_stream_longer_than_the_resume_history_is_lost_not_resumed(clip):
    msgs = _interleaved(clip, hello_every_s=None)
    ex, backend = _sharded(2, batch_max=5, resume_max=20)  # far less than half a clip per stream
    out: list[dict] = []
    try:
        for m in msgs[: len(msgs) // 2]:
            out.extend(ex.submit(m) + ex.poll())
        victim = ex.owner_of("s0")
        backend.kill(victim)
        for m in msgs[len(msgs) // 2 :]:
            out.extend(ex.submit(m) + ex.poll())
        out.extend(ex.drain(None))
        lost = [r for r in _by_stream(out)["s0"] if r.get("code") == "worker_lost"]
        assert len(lost) == 1 and "resumed" not in lost[0] and "send hello" in lost[0]["message"]
        assert ex.health_fields()["resumed"] == 0
    finally:
        ex.close()


def test_stalled_worker_shows_as_backlog_and_drop_oldest_counts(clip):
    ex, backend = _sharded(2, batch_max=4, max_inflight=1, queue_max=50, policy="drop-oldest")
    stalled = choose_worker("s0", [0, 1])
    mine = [s for s in STREAMS if choose_worker(s, [0, 1]) == stalled]
    others = [s for s in STREAMS if s not in mine]
    assert others, "the six ids should use both workers"
    try:
        backend.pause(stalled)
        out: list[dict] = []
        for m in _interleaved(clip, mine):
            out.extend(ex.submit(m) + ex.poll())
        st = ex.stats()
        w = st["per_worker"][stalled]
        assert 50 < w["backlog"] <= 50 + 4, "the queue bound plus the one stuck batch (up to batch_max)"
        assert st["dropped"] > 0 and w["inflight_batches"] == 1
        # the other worker's streams go on while this one is stuck (their sender waits for that worker only)
        for m in _interleaved(clip, others):
            out.extend(ex.submit(m) + ex.poll())
            deadline = time.monotonic() + 10
            while ex.stats()["per_worker"][1 - stalled]["backlog"] > 20 and time.monotonic() < deadline:
                out.extend(ex.poll())
                time.sleep(0.001)
        backend.resume(stalled)
        out.extend(ex.drain(None))
        got = _by_stream(out)
        ref = _daemon()
        expected = _by_stream([r for m in _interleaved(clip) for r in ref.handle_bytes(m)])
        for s in mine:
            assert ex.dropped[s] > 0 and any(r.get("code") == "overload" for r in got[s])
            assert got[s][-1]["type"] == "stream_end" and got[s][-1]["frames_in"] < expected[s][-1]["frames_in"]
        for s in others:
            assert ex.dropped[s] == 0 and got[s] == expected[s]
        per = ex.health_fields()["workers"]
        assert per[stalled]["dropped"] == sum(ex.dropped[s] for s in mine) and per[1 - stalled]["dropped"] == 0
    finally:
        ex.close()


def test_a_stalled_worker_shows_as_backlog_in_the_health_report(clip):
    # the stall is deterministic: the worker's thread waits on an event (ThreadBackend.pause) until resumed
    ex, backend = _sharded(2, batch_max=4, max_inflight=1, queue_max=10_000)
    stalled = choose_worker("s0", [0, 1])
    mine = _interleaved(clip, [s for s in STREAMS if choose_worker(s, [0, 1]) == stalled])
    others = _interleaved(clip, [s for s in STREAMS if choose_worker(s, [0, 1]) != stalled])
    frames = {id(m): P.decode_raw(m)["type"] == "frame" for m in mine + others}
    front = _daemon()  # the front door's daemon: its health report carries the executor's counters
    front.health_extra = ex.health_fields
    try:
        backend.pause(stalled)
        for m in mine + others:
            ex.submit(m)
            ex.poll()
        deadline = time.monotonic() + 30  # only a guard: the loop ends when the live worker has caught up
        while ex.stats()["per_worker"][1 - stalled]["backlog"] and time.monotonic() < deadline:
            ex.poll()
            time.sleep(0.001)
        health = front.health()
        h = health["executor"]
        w, o = h["workers"][stalled], h["workers"][1 - stalled]
        assert w["backlog"] == len(mine) and w["backlog_frames"] == sum(frames[id(m)] for m in mine)
        assert w["messages"] == 0 and w["dropped"] == 0 and w["alive"], "stalled, not lost: nothing dropped"
        assert o["backlog"] == 0 and o["messages"] == len(others) and o["frames"] == sum(frames[id(m)] for m in others)
        assert h["backlog"] == len(mine) and h["dropped"] == 0
        P.encode(health)  # the report goes on the wire as msgpack
        backend.resume(stalled)
        ex.drain(None)
        w = front.health()["executor"]["workers"][stalled]
        assert w["backlog"] == 0 and w["messages"] == len(mine) and w["restarts"] == 0
    finally:
        backend.resume(stalled)
        ex.close()


def test_block_policy_waits_for_the_stalled_worker_and_loses_nothing(clip):
    msgs = _interleaved(clip, STREAMS[:2])
    ex, backend = _sharded(2, batch_max=4, max_inflight=1, queue_max=20, policy="block")
    try:
        backend.pause(0)
        backend.pause(1)
        timer = threading.Timer(0.3, lambda: (backend.resume(0), backend.resume(1)))
        timer.start()
        got = _by_stream(_run(ex, msgs))  # blocks in submit until the timer resumes the workers
        timer.join()
        ref = _daemon()
        assert got == _by_stream([r for m in msgs for r in ref.handle_bytes(m)])
        assert ex.stats()["dropped"] == 0
    finally:
        ex.close()


def test_server_with_a_sharded_executor_over_zeromq(clip):
    import zmq

    ex, _ = _sharded(2)
    try:
        front = _daemon()
        with DaemonThread(front, executor=ex) as d:
            col = Collector(d.endpoints["pub"])
            try:
                col.subscribe_handshake(d.endpoints["zmq_in"])
                ctx = zmq.Context.instance()
                push = ctx.socket(zmq.PUSH)
                push.connect(d.endpoints["zmq_in"])
                for m in _interleaved(clip, ("a", "b")):
                    push.send(m)
                push.close(linger=2000)
                reps = col.wait_for(lambda r: sum(x["type"] == "stream_end" for x in col.reports) >= 2, 30)
            finally:
                col.close()
        ends = [r for r in reps if r["type"] == "stream_end"]
        assert sorted(r["stream"] for r in ends) == ["a", "b"]
        assert front.health_extra == ex.health_fields, "the Server puts the workers' counters in health reports"
        assert all(r["frames_in"] == clip.n_frames for r in ends)
    finally:
        ex.close()


class _SpyDaemon(Daemon):
    """Counts the messages of each handle_batch call."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.batches: list[int] = []

    def handle_batch(self, messages):
        self.batches.append(len(messages))
        return super().handle_batch(messages)


def _spy() -> _SpyDaemon:
    return _SpyDaemon(FakeIndex(), matcher_factory=FakeMatcher, clock=lambda: 0.0)


def test_a_worker_runs_consecutive_messages_through_one_handle_batch(clip):
    from torquematch.stream.executor import ShardWorker

    msgs = _interleaved(clip, STREAMS[:2])
    worker = ShardWorker(_spy())
    got = worker.handle(msgs[:40]) + worker.handle(msgs[40:-3] + [None] + msgs[-3:])
    # the shutdown item splits the second call's messages in two runs; the last 3 hit closed streams
    assert worker.daemon.batches == [40, len(msgs) - 43, 3]
    ref = _daemon()
    expected = [r for m in msgs[:-3] for r in ref.handle_bytes(m)] + ref.close_all()
    expected += [r for m in msgs[-3:] for r in ref.handle_bytes(m)]
    assert _by_stream(got) == _by_stream(expected)


def test_queued_messages_reach_a_worker_as_batches_and_keep_their_order(clip):
    msgs = _interleaved(clip)
    backend = ThreadBackend(_spy, 2)
    ex = ShardedExecutor(backend, FakeIndex(), batch_max=8, max_inflight=1)
    try:
        backend.pause(0)
        backend.pause(1)
        out: list[dict] = []
        for m in msgs[:200]:  # the workers are stalled: their queues fill, batches of 8 wait to be sent
            out.extend(ex.submit(m))
        backend.resume(0)
        backend.resume(1)
        for m in msgs[200:]:
            out.extend(ex.submit(m) + ex.poll())
        out.extend(ex.drain(None))
        sizes = [n for w in backend._workers for n in w.daemon.batches]
        assert sum(sizes) == len(msgs) and max(sizes) == 8, sizes[:20]
        ref = _daemon()
        assert _by_stream(out) == _by_stream([r for m in msgs for r in ref.handle_bytes(m)])
    finally:
        ex.close()


def _index(tag: str) -> FakeIndex:
    idx = FakeIndex()
    idx.config_dict = {}  # what Daemon.swap_index compares (the feature configuration)
    idx.tag = tag
    return idx


def test_reload_is_the_front_doors_and_a_new_index_reaches_every_worker_in_order(clip):
    old, new = _index("old"), _index("new")
    backend = ThreadBackend(lambda: Daemon(old, matcher_factory=FakeMatcher, clock=lambda: 0.0), 2)
    ex = ShardedExecutor(backend, old)
    msgs = _interleaved(clip, STREAMS, hello_every_s=None)
    half = len(msgs) // 2
    try:
        out: list[dict] = []
        for m in msgs[:half]:
            out.extend(ex.submit(m) + ex.poll())
        out.extend(ex.submit(P.encode(P.reload_message())))
        assert ex.take_requests() == [{"action": "reload"}] and ex.take_requests() == []
        out.extend(ex.swap_index(new, {"path": "x.tqm"}))
        for m in msgs[half:]:
            out.extend(ex.submit(m) + ex.poll())
        out.extend(ex.drain(None))
        assert all(w.daemon.index is new for w in backend._workers)
        idx = [r for r in out if r["type"] == "index"]
        assert sorted(r["worker"] for r in idx) == [0, 1] and all(r["path"] == "x.tqm" for r in idx)
        assert sum(r["streams"] for r in idx) == len(STREAMS), "every stream was open at the swap"
        got = _by_stream(out)
        for s in STREAMS:  # the swap ends each stream's old matcher (a match) and the stream goes on
            assert [r["type"] for r in got[s]].count("match") == 2, s
            assert got[s][-1]["type"] == "stream_end" and got[s][-1]["frames_in"] == clip.n_frames
        assert not [r for r in out if r["type"] == "error"]
        backend.kill(0)
        backend.respawn(0)
        assert backend._workers[0].daemon.index is new, "a respawned worker serves the latest index"
    finally:
        ex.close()


def _no_delay(r: dict) -> dict:
    return {k: v for k, v in r.items() if k not in ("delay_s", "compute_s", "wall_s")}


def test_physics_and_the_view_come_from_the_workers(clip):
    """serve --ray --physics --http: each worker's LiveFeed makes the physics
    and status of its streams; physics reports equal the in-process feed's;
    the front door's view sink gets what the workers' sinks got, never emitted."""
    from torquematch.stream.physics_feed import LiveFeed

    msgs = _interleaved(clip, STREAMS[:4])
    ref = LiveFeed(_daemon(), physics=True)
    expected = _by_stream([r for m in msgs for r in ref.handle_bytes(m)])
    feed = {"physics": True, "status_every_s": 0.5, "view": True}
    ex = ShardedExecutor(ThreadBackend(_daemon, 2, feed=feed), FakeIndex())
    seen: list[dict] = []
    ex.view_sink = seen.extend
    try:
        out = _run(ex, msgs)
        assert not [r for r in out if r["type"].startswith("_")], "envelopes are never emitted"
        got = _by_stream(out)
        for s in STREAMS[:4]:
            phys = [_no_delay(r) for r in got[s] if r["type"] == "physics"]
            assert phys and phys == [_no_delay(r) for r in expected[s] if r["type"] == "physics"], s
        assert [r for r in out if r["type"] == "status"], "status reports published with --physics"
        view = _by_stream(seen)
        assert set(STREAMS[:4]) <= set(view) and any(r["type"] == "status" for r in seen)
        for s in STREAMS[:4]:
            assert [r["type"] for r in view[s]].count("stream_end") == 1
            assert any(r["type"] == "physics" for r in view[s])
    finally:
        ex.close()


def test_a_failing_call_costs_its_workers_streams_not_the_front_door(clip):
    msgs = _interleaved(clip, hello_every_s=None)
    ex, backend = _sharded(2, batch_max=5)
    try:
        half = len(msgs) // 2
        out = [r for m in msgs[:half] for r in ex.submit(m) + ex.poll()]
        victim = ex.owner_of("s0")

        def bug(messages):
            raise RuntimeError("a bug in the worker")

        backend._workers[victim].daemon.handle_batch = bug
        for m in msgs[half:]:
            out.extend(ex.submit(m) + ex.poll())
        out.extend(ex.drain(None))
        got = _by_stream(out)
        ref = _daemon()
        expected = _by_stream([r for m in msgs for r in ref.handle_bytes(m)])
        for s in STREAMS:
            if choose_worker(s, [0, 1]) == victim:
                assert [r.get("code") for r in got[s] if r["type"] == "error"] == ["worker_lost"], s
            else:
                assert got[s] == expected[s], s
    finally:
        ex.close()


def test_a_ray_call_is_cut_into_inline_arguments_in_order():
    from torquematch.stream.ray_executor import inline_chunks

    items = [bytes(1300)] * 300 + [None, ("swap", None, {}, 0), bytes(200_000), bytes(10)]
    chunks = inline_chunks(items, limit=64 * 1024)
    assert [it for c in chunks for it in c] == items, "nothing lost, nothing reordered"
    for c in chunks:
        size = sum(len(it) for it in c if isinstance(it, bytes))
        assert size <= 64 * 1024 or len(c) == 1, "an argument over Ray's inline size goes through the object store"
    assert len(chunks) == 300 * 1300 // (64 * 1024) + 1 + 2  # the full lists, the rest, the big one, the last
    assert inline_chunks([]) == []


def test_a_muted_replay_reports_nothing_and_asks_for_no_second_addition(clip, tmp_path):
    """A resume replays a stream's answered messages between mute and unmute:
    the worker drops that stream's reports and its slow requests (a recording
    saved again is not added to the index twice); other streams are untouched."""
    from torquematch.stream.executor import REQUEST_ENVELOPE, ShardWorker

    def worker() -> ShardWorker:
        return ShardWorker(Daemon(FakeIndex(), matcher_factory=FakeMatcher, clock=lambda: 0.0, record_dir=tmp_path))

    take = [P.encode(m) for m in stream_messages([clip], "s", hello_every_s=None)]
    take = take[:1] + [P.encode(P.record_start_message("s", "squat"))] + take[1:-1]
    take += [P.encode(P.record_stop_message("s"))]
    other = [P.encode(m) for m in stream_messages([clip], "t", hello_every_s=None)][:20]
    plain = worker().handle(take + other)
    assert [r["request"]["action"] for r in plain if r["type"] == REQUEST_ENVELOPE] == ["add"]
    assert {r.get("stream") for r in plain} >= {"s", "t"}
    muted = worker().handle([("mute", "s")] + take + [("unmute", "s")] + other)
    assert muted == [r for r in plain if r.get("stream") == "t"], "only the other stream's reports, unchanged"


def test_a_stream_its_worker_ended_for_idleness_is_not_resumed(clip):
    """Idle expiry follows the worker's clock, which a replay would not repeat:
    a stream ended so loses its history and is not resumed (its next hello
    would open it afresh anyway)."""
    now = [0.0]
    backend = ThreadBackend(lambda: Daemon(FakeIndex(), matcher_factory=FakeMatcher, clock=lambda: now[0], idle_s=5), 1)
    ex = ShardedExecutor(backend, FakeIndex(), resume_max=100_000)
    try:
        quiet = [P.encode(m) for m in stream_messages([clip], "quiet", hello_every_s=None)][:10]
        busy = [P.encode(m) for m in stream_messages([clip], "busy", hello_every_s=None)]
        out = _run(ex, quiet + busy[:10])
        assert set(ex.history) == {"quiet", "busy"}
        for t, part in ((3.0, busy[10:15]), (6.0, busy[15:20])):  # "quiet" sends nothing for 6 s: idle at 5
            now[0] = t
            out += _run(ex, part)
        ends = [r for r in out if r["type"] == "stream_end"]
        assert [(r["stream"], r.get("reason")) for r in ends] == [("quiet", "idle")]
        assert set(ex.history) == {"busy"} and ex.owner_of("quiet") is None
        ex.swap_index(FakeIndex())  # the open streams' earlier messages were matched on another index
        assert not ex.history, "a replay would run them on the new index: not resumable"
        ex.drain(None)
    finally:
        ex.close()
