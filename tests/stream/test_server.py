"""The socket server: its named settings reach the sockets, bursts are
bounded, shutdown publishes the final reports of open streams. Loopback only,
every wait bounded."""

from __future__ import annotations

import io
import json
import time

import pytest
import zmq

from tests.stream.helpers import FakeIndex, FakeMatcher
from torquematch.index.io import load_motion
from torquematch.stream import protocol as P
from torquematch.stream.daemon import Daemon
from torquematch.stream.server import Server, SocketSettings

LOOPBACK = "tcp://127.0.0.1:0"


def _push(address: str) -> zmq.Socket:
    sock = zmq.Context.instance().socket(zmq.PUSH)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(address)
    return sock


def _sub(address: str) -> zmq.Socket:
    """A SUB socket on every report the server publishes at ``address``."""
    sock = zmq.Context.instance().socket(zmq.SUB)
    sock.setsockopt(zmq.SUBSCRIBE, b"")
    sock.connect(address)
    return sock


def test_settings_reach_the_sockets_and_the_ready_report_names_real_ports():
    settings = SocketSettings(in_rcvhwm=1234, pub_sndhwm=4321, max_message_bytes=9999)
    out = io.StringIO()
    with Server(Daemon(FakeIndex(), matcher_factory=FakeMatcher), LOOPBACK, LOOPBACK, jsonl=True, out=out,
                settings=settings) as server:  # fmt: skip
        ready = server.bind()
        server.announce()
        assert server.pull.getsockopt(zmq.RCVHWM) == 1234
        assert server.pull.getsockopt(zmq.MAXMSGSIZE) == 9999
        assert server.pubs.getsockopt(zmq.SNDHWM) == 4321
        for key in ("zmq_in", "pub"):
            assert ready[key].startswith("tcp://127.0.0.1:") and not ready[key].endswith(":0")
        assert json.loads(out.getvalue()) == ready and ready["type"] == "ready"


def _serve(server: Server, n: int, timeout: float = 20.0) -> list[int]:
    """Dispatch until ``n`` messages were served; the size of each burst."""
    bursts: list[int] = []
    deadline = time.monotonic() + timeout
    while sum(bursts) < n and time.monotonic() < deadline:
        if server.pull.poll(50):
            bursts.append(server.dispatch(server.pull, server.settings.burst))
    assert sum(bursts) == n, f"served {sum(bursts)} of {n} messages within {timeout} s"
    return bursts


def _reports(sub: zmq.Socket, wait_ms: int) -> list[dict]:
    out = []
    while sub.poll(wait_ms):
        out.append(P.decode_raw(sub.recv_multipart()[1]))
        wait_ms = 50
    return out


def _probe_until_subscribed(server, push, sub, timeout_s: float = 20.0) -> None:
    """PUB drops reports until the subscription is through: send undecodable
    probes (one error report each) and serve them until one comes back."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        push.send(b"\xc1probe")
        _serve(server, 1)
        if sub.poll(50):
            return


def test_dispatch_serves_bounded_bursts_and_shutdown_ends_open_streams(sample_dir):
    clip = load_motion(sample_dir / "hdm05" / "HDM_dg_squat1Reps_033_120.amc")
    daemon = Daemon(FakeIndex(), matcher_factory=FakeMatcher)
    daemon.limiter.burst = 10_000  # every error reported (rate limiting: tests/stream/test_limits.py)
    with Server(daemon, LOOPBACK, LOOPBACK, settings=SocketSettings(burst=2)) as server:
        ready = server.bind()
        sub = _sub(ready["pub"])
        push = _push(ready["zmq_in"])
        try:
            _probe_until_subscribed(server, push, sub)
            probes = daemon.error_counts(None)["bad_msgpack"]
            for _ in range(5):
                push.send(b"\xc1probe")
            bursts = _serve(server, 5)
            assert max(bursts) <= 2, bursts
            assert daemon.error_counts(None) == {"bad_msgpack": probes + 5}
            # each error report counts the errors so far: the five new ones, in order
            counts = [r["errors"] for r in _reports(sub, 2000) if r["type"] == "error" and r["errors"] > probes]
            assert counts == [probes + 1, probes + 2, probes + 3, probes + 4, probes + 5]
            # an open stream: shutdown ends it and publishes its end
            push.send(P.encode(P.hello_message("s", clip.skeleton, clip.length_unit_m)))
            _serve(server, 1)
            assert "s" in daemon.streams
            server.shutdown(drain_s=1.0)
            reps = [r for r in _reports(sub, 2000) if r.get("stream") == "s"]
            assert [r["type"] for r in reps] == ["stream_start", "stream_end"]
            assert not daemon.streams
        finally:
            push.close(0)
            sub.close(0)


def test_shutdown_reports_what_it_did_not_process(sample_dir):
    clip = load_motion(sample_dir / "hdm05" / "HDM_dg_squat1Reps_033_120.amc")
    daemon = Daemon(FakeIndex(), matcher_factory=FakeMatcher)
    with Server(daemon, LOOPBACK, LOOPBACK) as server:
        ready = server.bind()
        sub = _sub(ready["pub"])
        push = _push(ready["zmq_in"])
        try:
            _probe_until_subscribed(server, push, sub)
            _reports(sub, 200)
            for m in [P.hello_message("s", clip.skeleton, clip.length_unit_m)] * 50:
                push.send(P.encode(m))
            deadline = time.monotonic() + 20
            while server.pull.poll(0) == 0 and time.monotonic() < deadline:
                time.sleep(0.01)  # until the messages are queued on the daemon's socket
            server.shutdown(drain_s=0.0)  # no time to serve anything
            (status,) = [r for r in _reports(sub, 2000) if r["type"] == "health"]
            assert status["shutdown"] is True and status["drained"] == 0
            assert status["not_processed"] >= 1 and status["not_processed"] + status["drained"] <= 50
        finally:
            push.close(0)
            sub.close(0)


@pytest.mark.parametrize("early", [False, True])
def test_debug_timing_stamps_survive_the_socket_in_order_and_health_has_gc_pauses(sample_dir, early):
    """A features report leaves the server with t_read <= t_done <= t_out (one clock:
    time.monotonic(), here the same process), the reports are published in their
    order (with ``early_reports`` frame by frame, as they are made), and the health
    report carries the GC timer the server installed (removed again on close)."""
    import gc

    from torquematch.stream.replay import stream_messages

    clip = load_motion(sample_dir / "hdm05" / "HDM_dg_squat1Reps_033_120.amc")
    daemon = Daemon(FakeIndex(), matcher_factory=FakeMatcher, debug_features=True, debug_timing=True)
    sent: list[int] = []  # reports per emit call
    with Server(daemon, LOOPBACK, LOOPBACK, settings=SocketSettings(early_reports=early)) as server:
        emit = server.emit
        server.emit = lambda reps: (sent.append(len(reps)), emit(reps))
        ready = server.bind()
        timer = server.gc_timer
        assert timer is not None and timer._callback in gc.callbacks and daemon.gc_timer is timer
        sub = _sub(ready["pub"])
        push = _push(ready["zmq_in"])
        try:
            _probe_until_subscribed(server, push, sub)
            _reports(sub, 200)
            msgs = [m for m in stream_messages([clip], "s") if m["type"] != "end"][:200]
            for m in msgs:
                push.send(P.encode(m))
            _serve(server, len(msgs))
            frames = [r for r in _reports(sub, 2000) if r["type"] == "features"]
            assert len(frames) > 20
            assert [r["frame_index"] for r in frames] == sorted(r["frame_index"] for r in frames)
            stamped = [r for r in frames if r["t_read"] is not None]
            assert len(stamped) >= len(frames) - 3
            assert all(r["t_read"] <= r["t_done"] <= r["t_out"] for r in stamped)
            gc.collect()
            health = daemon.health()
            assert health["timing"]["gc"]["gen2_ms"]["n"] >= 1
            assert health["timing"]["batches"] >= 1 and "kernel" in health["timing"]
            batches = health["timing"]["batches"]
            assert (sum(1 for n in sent if n) > batches) == early  # early: several pieces per batch
        finally:
            push.close(0)
            sub.close(0)
    assert timer._callback not in gc.callbacks


class _ArrivingSocket:
    """A PULL socket stand-in: ``first`` is waiting; ``later`` arrives at the
    ``empty``-th read that finds the socket empty (1: after the first such read, the
    rest of a burst sent while the daemon decoded the first part; 2: at the next
    try, one still in transit), whenever that read happens (no timing)."""

    def __init__(self, first: list[bytes], later: list[bytes], empty: int = 1):
        self.queue, self.later, self.empty = list(first), list(later), empty

    def recv(self, flags: int = 0) -> bytes:
        if not self.queue:
            self.empty -= 1
            if self.empty <= 0 and self.later:
                self.queue, self.later = self.later, []
                if self.empty < 0:  # (empty 2:) this very read finds it
                    return self.queue.pop(0)
            raise zmq.Again()
        return self.queue.pop(0)


@pytest.mark.parametrize(
    "top_up, empty, coalesce_s, joined",
    [(True, 1, 0.0, True), (False, 1, 0.0, False), (True, 2, 0.0, False), (True, 2, 0.001, True)],
)
def test_a_burst_that_arrives_while_a_batch_is_decoded_joins_it_before_its_features(
    sample_dir, top_up, empty, coalesce_s, joined
):
    """SocketSettings.top_up: what arrives while a poll batch is decoded is read into it
    before its feature frames are computed (one handle_batch for the whole burst); off,
    the rest waits for the next poll. What is still in transit then (``empty`` 2) joins
    only with a coalescing wait (``coalesce_s``). The reports are the same either way."""
    from torquematch.stream.replay import stream_messages

    clip = load_motion(sample_dir / "hdm05" / "HDM_dg_squat1Reps_033_120.amc")
    streams = [[P.encode(m) for m in stream_messages([clip], f"s{i}") if m["type"] != "end"][:60] for i in range(3)]
    hellos = [s[0] for s in streams]
    frames = [m for group in zip(*[s[1:] for s in streams]) for m in group]
    frames = frames[: len(frames) // 6 * 6]

    first_pending: list[bool] = []  # per batch of the run: the daemon had feature frames to compute

    def run(top: bool, empty: int = 1, coalesce_s: float = 0.0) -> tuple[list[dict], list[int]]:
        daemon = Daemon(FakeIndex(), matcher_factory=FakeMatcher, debug_features=True, clock=lambda: 0.0)
        batches: list[int] = []
        first_pending.clear()
        handle = daemon.handle_batch

        def counting(messages, emit=None, more=None):
            got = [len(messages)]
            wrapped = None
            if more is not None:

                def wrapped(pending: bool):
                    if got[0] == len(messages):  # the first call: do the first part's frames complete features?
                        first_pending.append(pending)
                    extra = more(pending)
                    got[0] += len(extra)
                    return extra

            out = handle(messages, emit, wrapped)
            batches.append(got[0])
            return out

        daemon.handle_batch = counting
        reports: list[dict] = []
        settings = SocketSettings(top_up=top, coalesce_s=coalesce_s, coalesce_max_s=4 * coalesce_s)
        with Server(daemon, LOOPBACK, LOOPBACK, settings=settings) as server:
            server.emit = reports.extend
            served = server.dispatch(_ArrivingSocket(hellos, []), 1000)
            for i in range(0, len(frames), 6):  # bursts of 6: 2 read first, 4 arrive during their decoding
                sock = _ArrivingSocket(frames[i : i + 2], frames[i + 2 : i + 6], empty)
                served += server.dispatch(sock, 1000)
                served += server.dispatch(sock, 1000)  # the next poll: what is still waiting
        assert served == len(hellos) + len(frames)
        return reports, batches

    ref, _ = run(False)
    reports, batches = run(top_up, empty, coalesce_s)
    for sid in ("s0", "s1", "s2"):
        mine = [(r["type"], r.get("frame_index")) for r in reports if r.get("stream") == sid]
        theirs = [(r["type"], r.get("frame_index")) for r in ref if r.get("stream") == sid]
        assert mine == theirs and sum(t == "features" for t, _ in mine) > 10
    bursts = batches[1:]
    if coalesce_s > 0:  # it waits only for a batch with feature frames to compute (the costly part)
        pending = first_pending[1:]  # one per batch, as bursts
        assert len(pending) == len(bursts) and 6 in bursts and 2 in bursts
        assert all(p for n, p in zip(bursts, pending) if n == 6) and not any(
            p for n, p in zip(bursts, pending) if n == 2
        )
    else:
        assert bursts == ([6] * (len(frames) // 6) if joined else [2, 4] * (len(frames) // 6))


def test_coalescing_stops_at_the_batch_deadline_under_a_trickle(monkeypatch):
    """A message every 50 us (many spread streams): each wait finds one, and the batch asks again;
    the waiting must end at ``coalesce_max_s`` (4x the wait), not grow the batch to its cap.
    On a fake clock (``time.sleep`` advances it), so nothing depends on the machine's speed."""
    import types

    import torquematch.stream.server as server_module

    class Clock:
        t = 0.0

        def monotonic(self) -> float:
            return self.t

        def sleep(self, dt: float) -> None:
            self.t += dt

    clock = Clock()
    monkeypatch.setattr(server_module, "time", clock)

    class Trickle:
        last = -1.0

        def recv(self, flags: int = 0) -> bytes:
            if clock.t - self.last >= 50e-6:
                self.last = clock.t
                return b"frame"
            raise zmq.Again()

    settings = SocketSettings(top_up=True, coalesce_s=0.5e-3, coalesce_max_s=2e-3)
    owner = types.SimpleNamespace(settings=settings, _read=Server._read, _await=Server._await)
    got: list[bytes] = []
    more = Server._top_up(owner, Trickle(), got, 256)
    while more(True):  # as Daemon.handle_batch does while frames are pending
        pass
    assert clock.t <= 2e-3 + 0.5e-3 and 0 < len(got) < 256


def test_gc_policy_freezes_once_the_kernels_are_in_and_after_a_swap_never_with_messages_waiting(monkeypatch):
    """serve's "freeze": what the compiled kernels' import left is frozen at the first round with nothing
    waiting once they are in, and again after an index swap; "python" never freezes; a bad mode is refused."""
    import torquematch.stream.server as server_module
    from torquematch.stream.server import GcPolicy

    froze: list[int] = []
    settled = [False]
    monkeypatch.setattr(server_module.gc, "freeze", lambda: froze.append(1))
    monkeypatch.setattr(server_module, "_kernels_settled", lambda: settled[0])
    p = GcPolicy("freeze")
    p.idle()
    assert p.due() and not froze  # the kernels are still loading
    settled[0] = True
    p.idle(waiting=True)
    assert p.due() and not froze  # messages first
    p.idle()
    assert froze == [1] and not p.due()
    p.idle()
    assert froze == [1]
    p.swapped()
    assert p.due()
    p.idle()
    assert froze == [1, 1] and not p.due()
    q = GcPolicy("python")
    q.swapped()
    q.idle()
    assert not q.due() and froze == [1, 1]
    with pytest.raises(ValueError, match="gc mode"):
        GcPolicy("idle")
    settled[0] = False
    front = GcPolicy("freeze", kernels=False)  # a Ray front: no kernels will load here
    collected: list[int] = []
    monkeypatch.setattr(server_module.gc, "collect", lambda gen=2: collected.append(gen))
    front.idle()
    assert froze == [1, 1, 1] and not front.due() and collected == [1]  # young garbage collected first


def test_a_ray_front_does_not_wait_for_kernels_it_never_loads():
    """The Server of a front whose streams run on other workers freezes without the kernels."""
    from torquematch.stream.server import Server

    class _Remote:  # an executor whose workers are other processes (as ShardedExecutor over RayBackend)
        daemon = None
        backend = type("Backend", (), {"in_process": False})()

        def busy(self) -> bool:
            return False

    srv = Server(Daemon(FakeIndex(), matcher_factory=FakeMatcher), LOOPBACK, LOOPBACK, executor=_Remote())
    assert srv.gc_policy.kernels is False
    srv.close()
    with Server(Daemon(FakeIndex(), matcher_factory=FakeMatcher), LOOPBACK, LOOPBACK) as local:
        assert local.gc_policy.kernels is True
    from torquematch.stream.executor import ShardedExecutor, ThreadBackend

    threads = ShardedExecutor(ThreadBackend(lambda: Daemon(FakeIndex(), matcher_factory=FakeMatcher), 2), FakeIndex())
    srv = Server(Daemon(FakeIndex(), matcher_factory=FakeMatcher), LOOPBACK, LOOPBACK, executor=threads)
    assert srv.gc_policy.kernels is True  # worker threads load the kernels in this process
    srv.close()
    threads.close()


class _HousekeepingMatcher(FakeMatcher):
    """FakeMatcher with StreamMatcher's deferred-housekeeping hook; counts the housekeeping runs."""

    runs: list[str] = []

    def __init__(self, index, config, stream: str):
        super().__init__(index, config, stream)
        self.stream, self.defer_housekeeping = stream, False

    def housekeeping(self) -> bool:
        assert self.defer_housekeeping
        self.runs.append(self.stream)
        return True


def test_the_matchers_housekeeping_runs_after_the_batch_is_published(sample_dir):
    """In process, the Server defers the matchers' housekeeping (no report needs it) and runs it once per
    batch after publishing the batch's reports; a Daemon used alone defers nothing."""
    from torquematch.stream.replay import stream_messages

    clip = load_motion(sample_dir / "hdm05" / "HDM_dg_squat1Reps_033_120.amc")
    alone = Daemon(FakeIndex(), matcher_factory=_HousekeepingMatcher)
    assert not alone.defer_housekeeping
    _HousekeepingMatcher.runs = []
    for m in [m for m in stream_messages([clip], "a") if m["type"] != "end"][:40]:
        alone.handle_bytes(P.encode(m))
    assert not _HousekeepingMatcher.runs and not alone.streams["a"].matcher.defer_housekeeping
    daemon = Daemon(FakeIndex(), matcher_factory=_HousekeepingMatcher)
    with Server(daemon, LOOPBACK, LOOPBACK) as server:
        events: list[str] = []  # "out" when reports are published, the stream when its housekeeping runs
        emit = server.emit
        server.emit = lambda reps: (events.append("out"), emit(reps))
        _HousekeepingMatcher.runs = events
        ready = server.bind()
        assert daemon.defer_housekeeping
        push = _push(ready["zmq_in"])
        try:
            msgs = [m for m in stream_messages([clip], "s") if m["type"] != "end"][:200]
            for m in msgs:
                push.send(P.encode(m))
            _serve(server, len(msgs))
            deferring = daemon.streams["s"].matcher.defer_housekeeping
        finally:
            push.close(0)
    runs = [i for i, e in enumerate(events) if e == "s"]
    assert deferring
    # closed, the Server hands the daemon back as it found it: nothing deferred, nobody to run it
    assert not daemon.defer_housekeeping and not daemon.streams["s"].matcher.defer_housekeeping
    assert 0 < len(runs) <= daemon.timings.batches
    assert all(events[i - 1] == "out" for i in runs)  # each right after its batch's reports went out


def test_housekeeping_is_deferred_under_a_live_feed_too():
    """serve --physics / --http wrap the Daemon in a LiveFeed: the deferring is set on the Daemon
    itself (the wrapper's attribute would be read by nobody), and undone when the Server closes."""
    from torquematch.stream.physics_feed import LiveFeed

    daemon = Daemon(FakeIndex(), matcher_factory=_HousekeepingMatcher)
    with Server(LiveFeed(daemon, physics=True), LOOPBACK, LOOPBACK):
        assert daemon.defer_housekeeping
    assert not daemon.defer_housekeeping
