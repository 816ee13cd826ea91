"""Where the per-stream work runs: the seam between the front door and the daemon.

The front door (stream/server.py: sockets and receivers) stays one process and
hands every wire message to an ``Executor``:

* ``InProcessExecutor`` (the default): today's behaviour, one ``Daemon`` on the
  server's thread, reports returned at once.
* ``ShardedExecutor``: N workers, each with its own ``Daemon``; a stream is
  owned by one worker, chosen by rendezvous hashing of its id (BLAKE2b,
  ``index.matching.stable_hash``: stable across processes and runs, unlike
  Python's salted ``hash``), so its window and matcher state never move
  while it is live. Workers are a ``backend``:
  threads here (``ThreadBackend``: tests, one core), Ray actors in
  stream/ray_executor.py (many cores, many machines).

Order. Messages of one worker go out in batches (at most ``batch_max``, at most
``max_inflight`` batches in flight per worker), and each worker's results are
emitted in submission order, so a stream's reports keep their order; reports
of different workers interleave. Batches adapt to the load: an idle worker
gets what is queued at once; while a call is in flight, the messages arriving
meanwhile wait for it to return (or for a full batch), so a call carries
everything that arrived during the previous one.

Bounded queues. Each worker has a queue of at most ``queue_max`` messages not
yet sent to it. When it is full, ``policy`` decides:

* ``"block"`` (default): the front door waits for that worker's oldest batch,
  so it stops reading its sockets and ZeroMQ's high-water marks push back to
  the senders. Lossless; a stalled worker then delays every stream.
* ``"drop-oldest"``: the oldest queued *frame* of that worker is dropped
  (hello and end never are) and counted per stream (``stats()["dropped"]``);
  the stream gets one ``overload`` error report per ``OVERLOAD_REPORT_EVERY``
  drops. Other workers' streams are not slowed.

Either way a stalled worker is visible: ``stats()`` gives each worker's
backlog (queued + in flight) and the age of its oldest batch, and a warning is
logged when a backlog passes half the bound. ``health_fields()`` (the
``executor`` field of the front door's periodic ``health`` report, and a log
line each time) gives per worker its backlog in messages and frames, messages
and frames handled, frames dropped and restarts.

Work on a worker. Each call hands a worker a batch of messages; the worker
runs every run of consecutive wire messages through ``Daemon.handle_batch``
(one feature computation and one kNN search across its streams per call, as
the in-process daemon does per poll), so Ray's per-call cost is paid once per
batch, not per message.

Teaching and reloads. The front door runs the slow part (``teach.IndexKeeper``:
re-read the file, add a recording, prepare the matcher) once; the new index is
then broadcast (``swap_index``): a control item queued behind every worker's
messages, so each worker swaps between two messages, as the in-process daemon
does. Recordings are made on the worker that owns the stream and come back to
the front door as requests (``take_requests``); a ``reload`` message is taken
by the front door itself.

Side reports. Worker calls may return two envelopes besides reports, taken out
here before anything is emitted: ``{"type": REQUEST_ENVELOPE, "request": ...}``
(a worker's queued slow request) and ``{"type": VIEW_ENVELOPE, "reports": ...}``
(what a worker's ``physics_feed.LiveFeed`` gave its view sink: handed to
``view_sink`` in the front door, which serves the live view).

Faults. A worker that dies (``WorkerLost`` from its backend) costs only its own
streams: each gets an ``error`` report (code ``worker_lost``), its queued
messages are discarded, further frames of it are dropped silently (counted)
until its next ``hello``, which opens it afresh on a live worker (the slot is
respawned with a new worker when the backend can). Other workers' streams
lose nothing.

Resume (``resume_max`` > 0, ``serve --resume-history N``). A stream's
reports depend on its whole history since the hello that opened it (filter
window, resampling phase, SPRING's running matrices, counters), so a sound
resume must replay all of it; a suffix of the last N frames would not give
the same state. The front door therefore keeps each stream's messages since
its opening hello, up to ``resume_max`` of them (memory: one wire message
each, ~1.3 kB per 120 Hz frame of a 38-joint skeleton, ~160 kB per stream
per second); a stream past that stops being kept and is lost as above. When
a worker dies, each of its streams with a kept history is replayed on a live
worker: first the messages whose reports were already emitted, between a
``mute`` and an ``unmute`` item (the worker drops that stream's reports in
between), then the ones it never answered. The Daemon's per-stream reports
do not depend on how messages are batched (Daemon.handle_batch), so the
resumed stream's reports are the uninterrupted run's; it gets one
``worker_lost`` error with ``"resumed": true`` (nothing to resend). Not
replayed the same: wall-clock fields (``behind_s``), the view's physics of
the replayed part, and rate-limited error reports (their limiter is per
worker, by wall clock). The history of a stream whose ``end`` was sent is
kept until the end is answered; a stream its worker ended for idleness (by
the worker's clock) loses its history, and so does every open stream when
a new index is swapped in (a replay would run its earlier messages on the
new index).
"""

from __future__ import annotations

import inspect
import logging
import os
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor
from concurrent.futures import wait as futures_wait
from dataclasses import dataclass, field
from typing import Any, Protocol

from ..index.matching import stable_hash
from . import protocol as P
from .daemon import Daemon

log = logging.getLogger("torquematch.daemon")

POLICIES = ("block", "drop-oldest")
_QUEUED, _ANSWERED, _DROPPED = 0, 1, 2  # states of a message in a stream's history (resume)


class _History:
    """One stream's messages since its opening hello (resume), flat: the wire
    bytes, and per message a frame flag and its state (_QUEUED, _ANSWERED,
    _DROPPED). Flat on purpose: bytes and bytearrays are not tracked by the
    garbage collector, so a long history adds nothing for it to scan (one
    list per message would: millions of containers)."""

    __slots__ = ("msgs", "frame", "state", "nbytes", "end_at")

    def __init__(self) -> None:
        self.msgs: list[bytes] = []
        self.frame = bytearray()
        self.state = bytearray()
        self.nbytes = 0
        self.end_at = -1  # index of the stream's end message, once sent

    def add(self, data: bytes, is_frame: bool, is_end: bool) -> tuple:
        """Keep ``data``; returns its (history, index) reference."""
        i = len(self.msgs)
        self.msgs.append(data)
        self.frame.append(is_frame)
        self.state.append(_QUEUED)
        self.nbytes += len(data)
        if is_end:
            self.end_at = i
        return (self, i)

    def __len__(self) -> int:
        return len(self.msgs)


OVERLOAD_REPORT_EVERY = 100  # one overload error report per this many dropped frames of a stream
LATENCY_SAMPLES = 200_000  # latency samples kept (a ring) for stats()
# envelopes a worker's reply may carry besides reports (taken out by ShardedExecutor, never emitted)
REQUEST_ENVELOPE = "_request"
VIEW_ENVELOPE = "_view"


class Executor(Protocol):
    """What the Server needs from the per-stream side.

    ``submit(data)`` takes one encoded wire message and returns the reports
    that are ready now (all of them in-process; possibly none, or earlier
    messages' reports, when sharded); ``poll()`` returns reports finished
    since; ``busy()`` says whether work is in flight (the server then polls
    its sockets with a short timeout); ``drain(deadline)`` waits for all
    submitted work (time.monotonic() deadline); ``close_all()`` ends every
    open stream; ``stats()`` are counters; ``close()`` frees the workers.
    """

    index: Any
    feature_config: Any

    def submit(self, data: bytes) -> list[dict]: ...
    def submit_batch(self, batch: list[bytes]) -> list[dict]: ...
    def poll(self) -> list[dict]: ...
    def busy(self) -> bool: ...
    def drain(self, deadline: float | None = None) -> list[dict]: ...
    def close_all(self, deadline: float | None = None) -> list[dict]: ...
    def open_streams(self) -> int: ...
    def stats(self) -> dict: ...
    def close(self) -> None: ...


class InProcessExecutor:
    """The default: one ``Daemon`` on the caller's thread (no new dependency)."""

    def __init__(self, daemon: Any):
        self.daemon = daemon
        self.index = daemon.index
        self.feature_config = daemon.feature_config
        handle = getattr(daemon, "handle_batch", None)
        params = inspect.signature(handle).parameters if handle is not None else {}
        # a Daemon hands out reports as they are made and tops a batch up; a stand-in
        # (physics_feed.LiveFeed) returns its reports and takes the batch as read
        self._streams_reports = "emit" in params
        self._tops_up = "emit" in params and "more" in params

    def submit(self, data: bytes) -> list[dict]:
        return self.daemon.handle_bytes(data)

    def submit_batch(
        self,
        batch: list[bytes],
        emit: Callable[[list[dict]], None] | None = None,
        more: Callable[[bool], list[bytes]] | None = None,
    ) -> list[dict]:
        """What one poll read, in one call (Daemon.handle_batch: one feature
        computation and one kNN search for every stream). ``emit``: reports
        are handed to it as soon as they are made where the daemon can
        (``Daemon.handle_batch(..., emit)``); the rest are returned. ``more``:
        the server's top-up (``Daemon.handle_batch(..., more)``), where the
        daemon takes one."""
        handle = getattr(self.daemon, "handle_batch", None)
        if handle is None:
            return [r for data in batch for r in self.daemon.handle_bytes(data)]
        if self._tops_up:
            return handle(batch, emit, more)
        if emit is not None and self._streams_reports:
            return handle(batch, emit)
        return handle(batch)

    def take_requests(self) -> list[dict]:
        return []  # the Server takes the daemon's own

    def swap_index(self, index: Any, info: dict | None = None, model: Any = None) -> list[dict]:
        return self.daemon.swap_index(index, info, model)

    def poll(self) -> list[dict]:
        return []

    def busy(self) -> bool:
        return False

    def drain(self, deadline: float | None = None) -> list[dict]:
        return []

    def close_all(self, deadline: float | None = None) -> list[dict]:
        return self.daemon.close_all()

    def open_streams(self) -> int:
        return len(self.daemon.streams)

    def health_fields(self) -> dict | None:
        return None  # the daemon's own health report says it all

    def stats(self) -> dict:
        return {"executor": "in-process", "workers": 1, "messages": self.daemon.messages,
                "open_streams": len(self.daemon.streams)}  # fmt: skip

    def close(self) -> None:
        pass


def as_executor(daemon_or_executor: Any) -> Any:
    """An executor is returned as is; a Daemon (or anything with its
    handle_bytes / close_all / streams, such as physics_feed.LiveFeed) becomes
    an InProcessExecutor."""
    x = daemon_or_executor
    return x if hasattr(x, "submit") and hasattr(x, "poll") else InProcessExecutor(x)


# --------------------------------------------------------------------------- routing


def choose_worker(stream: str, alive: list[int]) -> int:
    """Rendezvous (highest random weight) hashing: the live worker with the
    highest ``stable_hash(stream|worker)``. A worker's death moves only its own
    streams; adding none moves nothing."""
    if not alive:
        raise RuntimeError("no live worker")
    return max(alive, key=lambda w: stable_hash(f"{stream}|{w}"))


def _is_reload(data: bytes) -> bool:
    """A well-formed reload message (a malformed one goes to a worker, whose Daemon reports it)."""
    try:
        return P.parse_envelope(P.decode_raw(data))[0] == "reload"
    except P.ProtocolError:
        return False


def _skip_ext(code: int, data: bytes) -> None:
    return None  # routing reads the envelope only: no numpy array is made of a frame's payload


def _peek(data: bytes) -> tuple[str | None, str | None]:
    """(stream id, message type) of an encoded message, (None, None) when
    unreadable (the worker's Daemon then reports the error)."""
    import msgpack

    try:
        obj = msgpack.unpackb(data, raw=False, ext_hook=_skip_ext, strict_map_key=False)
    except Exception:  # noqa: BLE001  msgpack raises several types on garbage; the worker reports it
        return None, None
    if not isinstance(obj, dict):
        return None, None
    sid, mtype = obj.get("stream"), obj.get("type")
    return (sid if isinstance(sid, str) else None), (mtype if isinstance(mtype, str) else None)


# --------------------------------------------------------------------------- workers


class WorkerLost(Exception):
    """A worker died (or was killed); what it held is gone."""


class ShardWorker:
    """Runs on a worker (a thread, or a Ray actor): one Daemon; batches of items
    in, their reports out, in order. An item is a wire message (bytes), ``None``
    ("end every open stream": shutdown) or a ``swap_item`` (serve a new index
    from here on). Consecutive wire messages go through ``Daemon.handle_batch``
    together (batched features and kNN across the worker's streams).

    feed : ``physics_feed.LiveFeed`` options ({"physics", "status_every_s",
        "view", "physics_half_width"}): the daemon is wrapped in a LiveFeed
        (physics and status reports made here, where the windows are); with
        ``view`` what it gives its sink comes back as one VIEW_ENVELOPE per call.
    """

    def __init__(self, daemon: Daemon, feed: dict | None = None):
        self._view: list[dict] = []
        if feed:
            from .physics_feed import LiveFeed

            sink = self._view.extend if feed.get("view") else None
            daemon = LiveFeed(daemon, physics=bool(feed.get("physics")), status_every_s=float(feed.get(
                "status_every_s", 0.0)), sink=sink, physics_half_width=feed.get("physics_half_width"))  # fmt: skip
        self.daemon = daemon
        self._muted: set[str] = set()  # streams being replayed (resume): their reports are dropped
        self._requests: list[dict] = []  # slow requests taken early (while some stream was muted)
        self.handle_cpu_s = 0.0  # CPU time spent inside handle (this thread): the rest of cpu_s is the runtime's

    def handle(self, items: list[Any]) -> list[dict]:
        t0 = time.thread_time()
        try:
            return self._handle(items)
        finally:
            self.handle_cpu_s += time.thread_time() - t0

    def _handle(self, items: list[Any]) -> list[dict]:
        out: list[dict] = []
        run: list[bytes] = []  # consecutive wire messages: one handle_batch
        for item in items:
            if isinstance(item, (bytes, bytearray, memoryview)):
                run.append(bytes(item))
                continue
            if run:
                out.extend(self._unmuted(self.daemon.handle_batch(run)))
                run = []
            if item is None:
                out.extend(self._unmuted(self.daemon.close_all()))
            elif item[0] in ("mute", "unmute"):  # a resumed stream's replay: its reports were published once
                (self._muted.add if item[0] == "mute" else self._muted.discard)(item[1])
            else:
                out.extend(self._swap(item))
        if run:
            out.extend(self._unmuted(self.daemon.handle_batch(run)))
        # slow requests (a recording to add) are the front door's to run: sent back with the reports
        requests, self._requests = self._requests + self.daemon.take_requests(), []
        out.extend({"type": REQUEST_ENVELOPE, "request": r} for r in requests)
        if self._view:
            out.append({"type": VIEW_ENVELOPE, "reports": self._view[:]})
            self._view.clear()
        return out

    def _unmuted(self, reports: list[dict]) -> list[dict]:
        if not self._muted:
            return reports
        # a replayed record_stop saves its BVH again; the request to add it was sent once already: not again
        self._requests.extend(r for r in self.daemon.take_requests() if r.get("stream") not in self._muted)
        return [r for r in reports if r.get("stream") not in self._muted]

    def shared_index(self, payload: Any) -> Any:
        """The index a swap item carries (here: the index itself; Ray: a reference to its shared state)."""
        return payload

    def _swap(self, item: tuple) -> list[dict]:
        _, payload, info, slot = item
        try:
            out = self.daemon.swap_index(self.shared_index(payload), info)
        except Exception as exc:  # a worker that cannot swap keeps serving the index it has
            log.exception("worker %s could not swap the index", slot)
            why = f"worker {slot} still serves the previous index: {type(exc).__name__}: {exc}"
            return [{"v": P.VERSION, "type": "error", "stream": None, "code": "reload_failed", "message": why}]
        for r in out:
            if r.get("type") == "index":
                r["worker"] = slot  # one index report per worker
        return out

    def info(self) -> dict:
        """pid, open streams, memory (``memory_info``) and CPU time used so far:
        ``cpu_s`` all threads of the process, ``handle_cpu_s`` inside ``handle``
        (the daemon's work; the difference is the worker runtime's, e.g. Ray's)."""
        return {"pid": os.getpid(), "open_streams": len(self.daemon.streams), "cpu_s": time.process_time(),
                "handle_cpu_s": self.handle_cpu_s, **memory_info()}  # fmt: skip


def swap_item(payload: Any, info: dict | None, slot: int) -> tuple:
    """The control item that makes a ShardWorker serve a new index (``payload``: ``Backend.share_index``'s)."""
    return ("swap", payload, dict(info or {}), slot)


def memory_info() -> dict:
    """This process's resident memory, MB: ``rss_mb`` (all resident pages,
    shared ones included) and ``private_mb`` (pages only this process has:
    what one more worker costs). Linux /proc; {} elsewhere."""
    try:
        with open("/proc/self/smaps_rollup") as f:
            fields = dict(line.split(":", 1) for line in f if ":" in line)
        kb = {k: int(v.split()[0]) for k, v in fields.items() if v.strip().endswith("kB")}
        private = kb.get("Private_Clean", 0) + kb.get("Private_Dirty", 0)
        return {"rss_mb": kb.get("Rss", 0) / 1024, "private_mb": private / 1024}
    except (OSError, ValueError):
        return {}


class Backend(Protocol):
    """Workers for ShardedExecutor. ``call`` returns a future-like handle;
    ``ready(handles, timeout=0)`` the subset that finished (waiting up to
    ``timeout`` s for one, None: forever); ``result(handle)`` its
    reports or raises WorkerLost; ``wait(handle, timeout)`` blocks until it
    finished (False on timeout); ``respawn(slot)`` replaces a dead worker
    (False when it cannot); ``share_index(index)`` makes ``index`` what the
    workers (and respawned ones) serve and returns the payload of the swap
    item that tells a worker so."""

    n_workers: int

    def call(self, slot: int, items: list[bytes | None]) -> Any: ...
    def ready(self, handles: list[Any], timeout: float | None = 0) -> set: ...
    def result(self, handle: Any) -> list[dict]: ...
    def wait(self, handle: Any, timeout: float | None) -> bool: ...
    def respawn(self, slot: int) -> bool: ...
    def share_index(self, index: Any) -> Any: ...
    def info(self, slot: int) -> dict: ...
    def shutdown(self) -> None: ...


class ThreadBackend:
    """Workers as threads (one each, in this process), each with its own Daemon
    from ``daemon_factory()``. No parallelism under the GIL: for tests and for
    the executor's own logic. ``kill(slot)`` simulates a dead worker (its
    pending and later calls raise WorkerLost until ``respawn``);
    ``pause(slot)`` / ``resume(slot)`` a stalled one."""

    #: the workers' matchers (and the compiled kernels they load) are in this process
    in_process = True

    def __init__(self, daemon_factory: Callable[[], Daemon], n_workers: int, feed: dict | None = None):
        self.daemon_factory = daemon_factory
        self.n_workers = int(n_workers)
        self.feed = feed
        self.index: Any = None  # set by share_index: what a respawned worker serves
        self._pools = [ThreadPoolExecutor(1, thread_name_prefix=f"shard{i}") for i in range(self.n_workers)]
        self._workers = [self._new_worker() for _ in range(self.n_workers)]
        self._dead = [False] * self.n_workers
        self._gates = [threading.Event() for _ in range(self.n_workers)]
        for g in self._gates:
            g.set()

    def _run(self, slot: int, worker: ShardWorker, items: list[bytes | None]) -> list[dict]:
        while not self._gates[slot].wait(0.05):  # paused: a stalled worker
            if self._dead[slot]:
                break
        if self._dead[slot] or worker is not self._workers[slot]:
            raise WorkerLost(f"worker {slot} was killed")
        return worker.handle(items)

    def call(self, slot: int, items: list[bytes | None]) -> Future:
        return self._pools[slot].submit(self._run, slot, self._workers[slot], items)

    def ready(self, handles: list[Future], timeout: float | None = 0) -> set:
        if timeout != 0:
            futures_wait(handles, timeout, return_when=FIRST_COMPLETED)
        return {h for h in handles if h.done()}

    def result(self, handle: Future) -> list[dict]:
        try:
            return handle.result()
        except WorkerLost:
            raise
        except Exception as exc:  # a failed call (a bug): its streams' state is unknown, treat it as lost
            log.error("a call to a worker failed: %s: %s", type(exc).__name__, exc)
            raise WorkerLost(f"a call failed: {type(exc).__name__}") from None

    def wait(self, handle: Future, timeout: float | None) -> bool:
        done, _ = futures_wait([handle], timeout)
        return bool(done)

    def kill(self, slot: int) -> None:
        self._dead[slot] = True

    def pause(self, slot: int) -> None:
        self._gates[slot].clear()

    def resume(self, slot: int) -> None:
        self._gates[slot].set()

    def _new_worker(self) -> ShardWorker:
        daemon = self.daemon_factory()
        if self.index is not None:
            daemon.swap_index(self.index)
        return ShardWorker(daemon, self.feed)

    def respawn(self, slot: int) -> bool:
        self._workers[slot] = self._new_worker()
        self._dead[slot] = False
        return True

    def share_index(self, index: Any) -> Any:
        self.index = index
        return index

    def info(self, slot: int) -> dict:
        return {"open_streams": len(self._workers[slot].daemon.streams)}

    def shutdown(self) -> None:
        for g in self._gates:
            g.set()
        for p in self._pools:
            p.shutdown(wait=True)


# --------------------------------------------------------------------------- the sharded executor


@dataclass
class _Batch:
    handle: Any
    submitted: list[float]  # time.perf_counter() at submit, one per message
    sent_s: float
    streams: set  # stream ids with a message in this batch
    frames: int = 0  # frame messages among them
    entries: list = field(default_factory=list)  # (history, index) of its messages kept for resume: answered on return
    sids: list = field(default_factory=list)  # each message's stream id (None: unreadable or a control item)


@dataclass
class _Slot:
    queue: deque = field(default_factory=deque)  # (data, submitted_s, stream, is_frame, history entry or None)
    inflight: deque = field(default_factory=deque)  # _Batch, oldest first
    alive: bool = True
    messages: int = 0  # handed to this worker
    calls: int = 0  # batches (calls) handed to it: messages / calls is its mean batch
    last_call_s: float = 0.0  # time.perf_counter() of the latest call
    done: int = 0  # whose reports came back
    frames_done: int = 0  # frame messages among them
    dropped: int = 0  # frames dropped from its queue by drop-oldest
    deaths: int = 0
    restarts: int = 0  # fresh workers put in the slot after a death
    warned_s: float = 0.0

    def backlog(self) -> int:
        return len(self.queue) + sum(len(b.submitted) for b in self.inflight)

    def backlog_frames(self) -> int:
        return sum(1 for it in self.queue if it[3]) + sum(b.frames for b in self.inflight)


class ShardedExecutor:
    """Streams sharded over the workers of ``backend`` (see the module docstring).

    index : the index the workers serve (for the ready report; workers have their own)
    queue_max : bound on each worker's queue of messages not yet sent to it
    batch_max : messages per call to a worker
    max_inflight : calls in flight per worker
    policy : "block" or "drop-oldest" when a worker's queue is full
    linger_s : at most one call per worker this often unless a full batch waits
        (fewer, larger calls under a moderate load; adds at most this to latency)
    resume_max : keep each stream's messages since the hello that opened it, up
        to this many (0: off); a stream of a dead worker whose whole history is
        kept is resumed on a live worker by replaying it (module docstring, "Resume")
    """

    def __init__(self, backend: Any, index: Any, queue_max: int = 10_000, batch_max: int = 64, max_inflight: int = 2,
                 policy: str = "block", name: str = "sharded", linger_s: float = 0.0,
                 resume_max: int = 0):  # fmt: skip
        if policy not in POLICIES:
            raise ValueError(f"policy must be one of {', '.join(POLICIES)}, not {policy!r}")
        if queue_max < 1 or batch_max < 1 or max_inflight < 1:
            raise ValueError("queue_max, batch_max and max_inflight must be >= 1")
        if resume_max < 0:
            raise ValueError("resume_max (--resume-history) must be >= 0")
        self.backend = backend
        self.index = index
        self.feature_config = index.config
        self.queue_max, self.batch_max, self.max_inflight = int(queue_max), int(batch_max), int(max_inflight)
        self.policy = policy
        self.name = name
        self.linger_s = float(linger_s)
        self.resume_max = int(resume_max)
        #: resume: each open stream's messages since its opening hello; a stream past resume_max
        #: messages is dropped from it
        self.history: dict[str, _History] = {}
        #: the history of a stream whose end is sent but not answered yet (a death before the answer resumes it too)
        self.ending: dict[str, _History] = {}
        self.resumed = 0  # streams of dead workers resumed by replay
        self.slots = [_Slot() for _ in range(backend.n_workers)]
        self.owner: dict[str, int] = {}  # live stream -> worker slot
        self.lost: set[str] = set()  # streams of a dead worker, waiting for their next hello
        self.dropped: Counter = Counter()  # frames dropped by drop-oldest, per stream
        self.dropped_lost = 0  # messages of lost streams discarded (queued at the death, or sent after it)
        self.errors: Counter = Counter()  # error reports made here, per stream
        self.latencies: deque = deque(maxlen=LATENCY_SAMPLES)  # submit -> reports back, s
        self._ready: list[dict] = []  # reports collected while blocking in submit
        self.requests: list[dict] = []  # slow requests (reload, add a recording) for the Server to run
        #: the live view's in-process sink (the front door serves the view): gets every report and
        #: what the workers' LiveFeeds gave their sinks (physics of every few frames, status)
        self.view_sink: Callable[[list[dict]], None] | None = None

    # ------------------------------------------------------------------ routing
    def alive(self) -> list[int]:
        return [i for i, s in enumerate(self.slots) if s.alive]

    def owner_of(self, stream: str) -> int | None:
        """The worker slot that owns ``stream`` now (None: not open here)."""
        return self.owner.get(stream)

    def _route(self, sid: str | None, mtype: str | None) -> int | None:
        if sid is None:  # unreadable: any worker's Daemon reports it the same way
            return choose_worker("", self.alive())
        if sid in self.lost:
            if mtype != "hello":
                self.dropped_lost += 1
                return None
            self.lost.discard(sid)
        slot = self.owner.get(sid)
        if slot is None:
            slot = self.owner[sid] = choose_worker(sid, self.alive())
            if self.resume_max and mtype == "hello":  # the stream's state starts here: so does its history
                self.history[sid] = _History()
        if mtype == "end":  # the next hello may go elsewhere; this end stays queued in order
            del self.owner[sid]
        return slot

    # ------------------------------------------------------------------ executor interface
    def submit(self, data: bytes | None, _slot: int | None = None) -> list[dict]:
        if _slot is None:
            sid, mtype = _peek(data)
            if mtype == "reload" and _is_reload(data):  # addressed to the daemon: the front door runs it
                self.requests.append({"action": "reload"})
                return self._take_ready()
            slot = self._route(sid, mtype)
            if slot is None:
                return self._take_ready()
        else:
            slot, sid, mtype = _slot, None, None
        s = self.slots[slot]
        while len(s.queue) >= self.queue_max:
            if self.policy == "drop-oldest" and self._drop_oldest(slot):
                break
            self._collect(slot, block=True)  # block: wait for this worker's oldest batch
            self._send(slot)
        if sid is not None and self.owner.get(sid, slot) != slot:  # the worker died while we waited; resumed
            slot = self.owner[sid]
            s = self.slots[slot]
        if not s.alive or (sid is not None and sid in self.lost):  # the worker died while we waited
            self.dropped_lost += 1
            return self._take_ready()
        entry = None
        hist = self.history.get(sid) if sid is not None else None
        if hist is not None:
            entry = hist.add(data, mtype == "frame", mtype == "end")
            if mtype == "end":  # kept until the end is answered
                self.ending[sid] = self.history.pop(sid)
            elif len(hist) > self.resume_max:  # too long to replay: not resumable
                del self.history[sid]
        s.queue.append((data, time.perf_counter(), sid, mtype == "frame", entry))
        n = len(s.queue)
        if n >= self.batch_max:  # a full batch waits
            if len(s.inflight) < self.max_inflight:
                self._send(slot)
            elif n % self.batch_max == 0:
                # calls in flight are full: see whether the oldest finished, once per batch of messages (not
                # per message: asking Ray costs ~0.1-0.3 ms of CPU, more than routing a message)
                self._collect(slot, block=False)
                self._send(slot)
        if n + self.max_inflight * self.batch_max > self.queue_max // 2:  # the backlog may be past half the bound
            self._warn_backlog(slot)
        return self._take_ready()

    def submit_batch(self, batch: list[bytes]) -> list[dict]:
        """Each message routed to its worker in turn, then one look at every
        worker's calls (collect what finished, send what is queued), as poll does."""
        out: list[dict] = []
        for data in batch:
            out.extend(self.submit(data))
        self._pump()
        return out + self._take_ready()

    def _drop_oldest(self, slot: int) -> bool:
        q = self.slots[slot].queue
        for i, (_, _, sid, is_frame, entry) in enumerate(q):
            if is_frame:
                del q[i]
                if entry is not None:  # never reached the worker: a replay must not send it either
                    entry[0].state[entry[1]] = _DROPPED
                self.dropped[sid] += 1
                self.slots[slot].dropped += 1
                if self.dropped[sid] % OVERLOAD_REPORT_EVERY == 1:
                    self._ready.append(
                        self._error(
                            sid,
                            "overload",
                            f"worker {slot} overloaded: {self.dropped[sid]} frame(s) of this stream dropped so far",
                        )
                    )
                return True
        return False  # only hello/end queued: keep them (bounded by the streams' own count)

    def take_requests(self) -> list[dict]:
        """The slow requests (reload, add a recording) the workers and the
        front door queued, oldest first; clears them (Server.service_requests runs them)."""
        out, self.requests = self.requests, []
        return out

    def swap_index(self, index: Any, info: dict | None = None, model: Any = None) -> list[dict]:
        """Serve ``index`` on every worker from now on: the index is shared once
        (``backend.share_index``: Ray puts it in the object store) and a swap
        item is queued behind each live worker's messages, so every stream swaps
        between two of its messages. The workers' reports (their streams' pending
        final matches, one ``index`` report per worker) come back through
        ``poll``. ``model`` (prepared here) is not shipped: each worker prepares
        its own, as at start."""
        payload = self.backend.share_index(index)
        self.index, self.feature_config = index, index.config
        # a replay would run the streams' earlier messages on the new index: not what they got; from here
        # on the open streams are not resumable (until their next opening hello)
        self.history.clear()
        self.ending.clear()
        for i in self.alive():
            self.submit(swap_item(payload, info, i), _slot=i)
        return self._take_ready()

    def poll(self) -> list[dict]:
        self._pump()
        return self._take_ready()

    def _pump(self) -> None:
        """Send what is queued, collect every finished call (one look at all
        workers), send again into the room that made."""
        for i in range(len(self.slots)):
            self._send(i)
        self._collect_all()
        for i in range(len(self.slots)):
            self._send(i)

    def busy(self) -> bool:
        return any(s.queue or s.inflight for s in self.slots)

    def drain(self, deadline: float | None = None) -> list[dict]:
        while self.busy() and (deadline is None or time.monotonic() < deadline):
            for i in range(len(self.slots)):
                self._send(i)
            heads = [s.inflight[0].handle for s in self.slots if s.inflight]
            if heads:  # wait for whichever worker finishes first: none idles while another is waited for
                timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
                self.backend.ready(heads, timeout)
            self._collect_all()
        return self._take_ready()

    def close_all(self, deadline: float | None = None) -> list[dict]:
        for i in self.alive():
            self.submit(None, _slot=i)
        out = self.drain(deadline)
        self.owner.clear()
        self.history.clear()
        self.ending.clear()
        return out

    def open_streams(self) -> int:
        return len(self.owner)

    def stats(self) -> dict:
        """Counters: per worker its backlog (messages queued + in flight, and
        the frames among them), the age of its oldest batch in flight (s),
        messages and frames handed to it and handled (reports back), frames
        dropped from its queue (drop-oldest), deaths and restarts; totals of
        frames dropped and messages discarded (lost streams); latency
        quantiles (submit -> reports back, ms)."""
        now = time.perf_counter()
        workers = []
        for i, s in enumerate(self.slots):
            workers.append({
                "slot": i, "alive": s.alive, "backlog": s.backlog(), "backlog_frames": s.backlog_frames(),
                "queued": len(s.queue), "inflight_batches": len(s.inflight), "messages": s.messages, "calls": s.calls,
                "done": s.done, "frames_done": s.frames_done, "dropped": s.dropped, "deaths": s.deaths,
                "restarts": s.restarts, "oldest_batch_age_s": (now - s.inflight[0].sent_s) if s.inflight else 0.0,
                "streams": sum(1 for v in self.owner.values() if v == i),
            })  # fmt: skip
        out = {"executor": self.name, "workers": len(self.slots), "policy": self.policy, "queue_max": self.queue_max,
               "per_worker": workers, "backlog": sum(w["backlog"] for w in workers),
               "dropped": int(sum(self.dropped.values())), "dropped_lost": self.dropped_lost,
               "open_streams": len(self.owner), "lost_streams": len(self.lost), "resumed": self.resumed}  # fmt: skip
        if self.latencies:
            import numpy as np

            lat = np.asarray(self.latencies) * 1e3
            out["latency_ms"] = {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                                 "max": float(lat.max()), "n": int(lat.size)}  # fmt: skip
        return out

    def health_fields(self) -> dict:
        """The ``executor`` field of the front door's periodic ``health``
        report (docs/streaming.md, report types), also logged: per worker
        ``backlog`` / ``backlog_frames`` (queued + in flight: a stalled worker
        shows here, not as silent loss), ``oldest_batch_age_s``, ``messages``
        / ``frames`` handled (reports back), ``dropped`` (its frames dropped
        by drop-oldest), ``restarts``, ``alive``, ``streams``; and totals."""
        st = self.stats()
        workers = [{"worker": w["slot"], "alive": w["alive"], "streams": w["streams"], "backlog": w["backlog"],
                    "backlog_frames": w["backlog_frames"], "oldest_batch_age_s": round(w["oldest_batch_age_s"], 3),
                    "messages": w["done"], "frames": w["frames_done"], "dropped": w["dropped"],
                    "restarts": w["restarts"]} for w in st["per_worker"]]  # fmt: skip
        out = {"name": self.name, "policy": self.policy, "queue_max": self.queue_max, "backlog": st["backlog"],
               "dropped": st["dropped"], "dropped_lost": st["dropped_lost"], "lost_streams": st["lost_streams"],
               "resumed": st["resumed"],
               "workers": workers}  # fmt: skip
        if "latency_ms" in st:
            out["latency_p99_ms"] = round(st["latency_ms"]["p99"], 2)
        if self.resume_max:  # what resume holds: messages kept (and their bytes) over every stream
            kept = (*self.history.values(), *self.ending.values())
            out["history_messages"] = sum(len(h) for h in kept)
            out["history_mb"] = round(sum(h.nbytes for h in kept) / 2**20, 2)
        log.info(
            "executor %s: backlog %d, dropped %d, discarded %d | %s",
            self.name,
            out["backlog"],
            out["dropped"],
            out["dropped_lost"],
            "; ".join(
                f"worker {w['worker']}{'' if w['alive'] else ' DEAD'}: backlog {w['backlog']} "
                f"({w['backlog_frames']} frames, oldest {w['oldest_batch_age_s']:.1f} s), handled {w['messages']} "
                f"messages ({w['frames']} frames), dropped {w['dropped']}, restarts {w['restarts']}"
                for w in workers
            ),
        )
        return out

    def worker_info(self) -> list[dict]:
        """Each live worker's pid, open streams and memory (backend.info)."""
        return [{"slot": i, **self.backend.info(i)} for i in self.alive()]

    def close(self) -> None:
        self.backend.shutdown()

    # ------------------------------------------------------------------ internals
    def _take_ready(self) -> list[dict]:
        out, self._ready = self._ready, []
        return out

    def _send(self, slot: int) -> None:
        s = self.slots[slot]
        while s.alive and s.queue and len(s.inflight) < self.max_inflight:
            if len(s.queue) < self.batch_max and (s.inflight or time.perf_counter() - s.last_call_s < self.linger_s):
                # adaptive batching: an idle worker gets what is queued at once (unless it had a call less than
                # linger_s ago); a busy one gets a second call only for a full batch, else what queued meanwhile
                # goes as one call when the first returns. A Ray call costs the front door ~0.3-1 ms of CPU
                # (its own threads included): one call per message would make it the bottleneck
                break
            n = min(self.batch_max, len(s.queue))
            items = [s.queue.popleft() for _ in range(n)]
            handle = self.backend.call(slot, [it[0] for it in items])
            frames = sum(1 for it in items if it[3])
            s.inflight.append(_Batch(handle, [it[1] for it in items], time.perf_counter(), {it[2] for it in items},
                                     frames, [it[4] for it in items if it[4] is not None],
                                     [it[2] for it in items]))  # fmt: skip
            s.messages += n
            s.calls += 1
            s.last_call_s = time.perf_counter()

    def _collect_all(self) -> None:
        heads = {s.inflight[0].handle: i for i, s in enumerate(self.slots) if s.inflight}
        while heads:
            done = self.backend.ready(list(heads))
            if not done:
                return
            nxt = {}
            for h in done:
                i = heads[h]
                self._finish_head(i)
                s = self.slots[i]
                if s.inflight:
                    nxt[s.inflight[0].handle] = i
            heads = nxt

    def _collect(self, slot: int, block: bool, timeout: float | None = None) -> None:
        """Take the reports of ``slot``'s oldest batch if it finished (``block``: wait for it)."""
        s = self.slots[slot]
        if not s.inflight:
            return
        head = s.inflight[0].handle
        if self.backend.wait(head, timeout) if block else bool(self.backend.ready([head])):
            self._finish_head(slot)

    def _finish_head(self, slot: int) -> None:
        s = self.slots[slot]
        batch = s.inflight.popleft()
        try:
            reports = self.backend.result(batch.handle)
        except WorkerLost as exc:
            self._worker_died(slot, str(exc))
            return
        now = time.perf_counter()
        self.latencies.extend(now - t for t in batch.submitted)
        s.done += len(batch.submitted)
        s.frames_done += batch.frames
        for hist, i in batch.entries:
            hist.state[i] = _ANSWERED
            if i == hist.end_at:  # an end answered: that history is done
                for sid in [k for k, v in self.ending.items() if v is hist]:
                    del self.ending[sid]
        plain = []
        for r in reports:
            kind = r.get("type")
            if kind == REQUEST_ENVELOPE:
                self.requests.append(r["request"])
            elif kind == VIEW_ENVELOPE:
                if self.view_sink is not None:
                    self.view_sink(r["reports"])
            else:
                plain.append(r)
                if kind == "stream_end" and r.get("reason") == "idle" and self.history:
                    self._ended_by_worker(slot, r.get("stream"))
        self._ready.extend(plain)

    def _ended_by_worker(self, slot: int, sid: Any) -> None:
        """A worker ended ``sid`` on its own (idle: by its wall clock, which a
        replay would not repeat): its history cannot resume it any more, and
        its next hello opens it afresh, with a new history."""
        self.history.pop(sid, None)
        if self.owner.get(sid) == slot:
            del self.owner[sid]

    def _worker_died(self, slot: int, reason: str) -> None:
        s = self.slots[slot]
        s.deaths += 1
        # its streams: those it owns, and those whose end it had not answered yet (no longer owned)
        touched = {it[2] for it in s.queue}.union(*(b.streams for b in s.inflight))
        streams = sorted({sid for sid, w in self.owner.items() if w == slot} | (touched - set(self.owner) - {None}))
        # resumable: a kept history (a session ending, the live one, or both) and no live session elsewhere
        resumable = {sid for sid in streams if (sid in self.history or sid in self.ending)
                     and self.owner.get(sid, slot) == slot}  # fmt: skip
        sids = [it[2] for it in s.queue] + [sid for b in s.inflight for sid in b.sids]
        self.dropped_lost += sum(1 for sid in sids if sid not in resumable)  # the resumed ones are replayed
        s.queue.clear()
        s.inflight.clear()
        s.alive = bool(self.backend.respawn(slot))
        s.restarts += int(s.alive)
        if not self.alive():
            log.error("no live worker left")
            resumable = set()
        lost = [sid for sid in streams if sid not in resumable]
        log.error("worker %d died (%s): %d stream(s) lost%s%s", slot, reason, len(lost), ": " * bool(lost),
                  ", ".join(lost))  # fmt: skip
        for sid in streams:
            self.owner.pop(sid, None)
            if sid in resumable:
                self._resume(sid, slot, reason)
                continue
            self.history.pop(sid, None)
            self.ending.pop(sid, None)
            self.lost.add(sid)
            self._ready.append(
                self._error(
                    sid,
                    "worker_lost",
                    f"worker {slot} died ({reason}); the stream's state is lost: send hello to start it again",
                )
            )

    def _resume(self, sid: str, dead: int, reason: str) -> None:
        """Replay ``sid``'s history (every message since its opening hello; a
        session whose end was not answered yet first) on a live worker: the
        messages whose reports were already emitted between a ``mute`` and an
        ``unmute`` item (the worker drops the stream's reports in between: they
        were published once), then the ones not answered. The worker's Daemon
        then holds the state the dead one had, so the stream's further reports
        are the uninterrupted run's."""
        sessions = [h for h in (self.ending.get(sid), self.history.get(sid)) if h is not None]
        slot = choose_worker(sid, self.alive())
        if sid in self.history:  # still open: it lives there now
            self.owner[sid] = slot
        q = self.slots[slot].queue
        now = time.perf_counter()
        n_replayed = n_answered = 0
        # past queue_max by at most resume_max messages of this stream: held already, in its history
        for hist in sessions:
            answered = [i for i, st in enumerate(hist.state) if st == _ANSWERED]
            waiting = [i for i, st in enumerate(hist.state) if st == _QUEUED]
            q.append((("mute", sid), now, sid, False, None))
            q.extend((hist.msgs[i], now, sid, False, None) for i in answered)
            q.append((("unmute", sid), now, sid, False, None))
            # not answered: reported as usual
            q.extend((hist.msgs[i], now, sid, bool(hist.frame[i]), (hist, i)) for i in waiting)
            n_replayed += len(answered) + len(waiting)
            n_answered += len(answered)
        self.resumed += 1
        log.warning("stream %r: worker %d died; resumed on worker %d by replaying its %d message(s) since hello (%d "
                    "already answered, not reported again)", sid, dead, slot, n_replayed, n_answered)  # fmt: skip
        why = (f"worker {dead} died ({reason}); the stream was resumed on worker {slot} by replaying its "
               f"{n_replayed} message(s) since hello: nothing to resend")  # fmt: skip
        rep = self._error(sid, "worker_lost", why)
        rep["resumed"] = True
        self._ready.append(rep)

    def _error(self, sid: str | None, code: str, message: str) -> dict:
        self.errors[sid] += 1
        log.warning("stream %r: %s: %s", sid, code, message)
        rep = {"v": P.VERSION, "type": "error", "stream": sid, "code": code, "message": message,
               "errors": int(self.errors[sid])}  # fmt: skip
        if self.view_sink is not None:  # made here, not by a worker: the view hears of it too
            self.view_sink([rep])
        return rep

    def _warn_backlog(self, slot: int) -> None:
        s = self.slots[slot]
        if s.backlog() > self.queue_max // 2:
            now = time.monotonic()
            if now - s.warned_s > 5.0:
                s.warned_s = now
                age = (time.perf_counter() - s.inflight[0].sent_s) if s.inflight else 0.0
                log.warning(
                    "worker %d backlog %d messages (bound %d, oldest batch %.1f s): stalled or overloaded",
                    slot,
                    s.backlog(),
                    self.queue_max,
                    age,
                )
