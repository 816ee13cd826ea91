"""Streams sharded over Ray actors (``serve --ray [ADDRESS] --workers N``).

``RayBackend`` is a ShardedExecutor backend (stream/executor.py: routing,
batching, bounded queues, order and faults live there): N actors, each a
``ShardWorker`` with its own ``Daemon``.

The index goes into Ray's object store once (``ray.put`` by the front door):
its numpy arrays, including the matcher data stored in the index file
(``index.matching``: patterns, calibration), are stored once per node and
every actor on that node maps them read-only without a copy (Ray's zero-copy
numpy deserialization). Each actor only builds what is not shared: its
matcher model and kNN structure over the shared ``scaled`` array
(``Daemon.prepare``, before the first frame). Actors on another machine
fetch the object once for their node.

Actors are placed with the SPREAD strategy (over the cluster's machines) and
are not restarted by Ray: a dead actor's streams are lost by design (their
windows and matcher state lived there), ShardedExecutor reports them and
``respawn`` puts a fresh actor in the slot, whose streams start from their
next hello (or are replayed on it: ShardedExecutor's ``resume_max``).

Serialization: messages travel as the wire bytes, reports as dicts, both by
Ray's own serializer between our own processes; nothing is read from files.
A call carries up to ``RAY_BATCH_MAX`` messages, cut into arguments of at
most ``INLINE_BYTES`` so that Ray sends them inside the call
(``inline_chunks``), not through the object store. ``private_index`` copies
the arrays into each worker instead (one copy per worker; measured no
faster, docs/scaling.md).
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import FIRST_COMPLETED, Future
from concurrent.futures import wait as futures_wait
from typing import Any

from ..index.cluster import ray_init
from ..index.errors import ClusterError
from .daemon import Daemon
from .executor import ShardedExecutor, ShardWorker, WorkerLost

log = logging.getLogger("torquematch.daemon")

# Attributes of the index object that are rebuilt per process rather than shipped.
_PER_PROCESS = ("_tree",)
# Ray passes a call's argument inline (in the call's own message) when it is under 100 KiB
# (max_direct_call_object_size); a larger one goes through the object store, a put here and a get
# in the worker per call (measured: ~6 us per message more, wall, in batches of 256 frame messages
# of 1.3 kB). A batch is therefore sent as several arguments of at most this many bytes each.
INLINE_BYTES = 64 * 1024
# Messages per call to a worker: one poll's worth (server.SocketSettings.batch). With 64, a worker's
# handle_batch cost ~15-20 % more CPU per message than the in-process daemon's 256-message batches
# (docs/scaling.md, "Why one Ray worker was slower than in-process").
RAY_BATCH_MAX = 256


def index_state(index: Any) -> dict:
    """What ``ray.put`` stores: the index object's attributes (its numpy arrays
    stay numpy arrays, shared zero-copy; ``index.matching`` comes along)
    without the lazily built kd-tree."""
    return {"cls": type(index), "attrs": {k: v for k, v in vars(index).items() if k not in _PER_PROCESS}}


def index_from_state(state: dict) -> Any:
    """The index rebuilt in a worker from ``index_state`` output, without
    copying its arrays (they are read-only views of the object store); the
    kd-tree is built on first use, once per worker."""
    index = state["cls"].__new__(state["cls"])
    vars(index).update(state["attrs"])
    for k in _PER_PROCESS:
        setattr(index, k, None)
    return index


def inline_chunks(items: list[Any], limit: int = INLINE_BYTES) -> list[list[Any]]:
    """``items`` (wire messages, control items) cut, in order, into lists of
    at most ``limit`` bytes of messages each (one message larger than that
    makes its own list): each list is one call argument Ray sends inline."""
    out: list[list[Any]] = []
    cur: list[Any] = []
    size = 0
    for it in items:
        n = len(it) if isinstance(it, (bytes, bytearray, memoryview)) else 64
        if cur and size + n > limit:
            out.append(cur)
            cur, size = [], 0
        cur.append(it)
        size += n
    if cur:
        out.append(cur)
    return out


class RayShardWorker(ShardWorker):
    """A Ray actor: a Daemon over the shared index (state from the object store).

    feed : LiveFeed options (ShardWorker): physics, status and the view's reports made here
    private_index : copy the index's top-level arrays out of the object store
        into this process's own memory (costs their size per worker; measured:
        no gain on the sample index, see docs/scaling.md); default: mapped
    """

    def __init__(self, state: dict, daemon_kwargs: dict, feed: dict | None = None, private_index: bool = False):
        self.private_index = bool(private_index)
        index = self._own(index_from_state(state))
        daemon = Daemon(index, **daemon_kwargs)
        t = time.perf_counter()
        # the matcher model (patterns, threshold: stored in the index, shipped with it) and the kNN
        # structure over the shared scaled array, built here once per worker, before the first frame
        daemon.prepare()
        self.setup_s = time.perf_counter() - t
        daemon.warm_compiled()  # the compiled kernels load in the background: not in the first frame
        super().__init__(daemon, feed)

    def shared_index(self, payload: Any) -> Any:
        """A swap item's index: a reference to its state in the object store
        (RayBackend.share_index), mapped without a copy as at start."""
        import ray

        return self._own(index_from_state(ray.get(payload)))

    def _own(self, index: Any) -> Any:
        """``index`` itself (mapped from the object store), or with private_index
        its numpy attributes copied into this process's memory."""
        if self.private_index:
            import numpy as np

            for k, v in list(vars(index).items()):
                if isinstance(v, np.ndarray):
                    setattr(index, k, np.array(v))
        return index

    def info(self) -> dict:
        # the arrays are read-only views of the object store when shared (not copies)
        return {
            **super().info(),
            "setup_s": self.setup_s,
            "index_shared": not self.daemon.index.features.flags.writeable,
        }

    def handle_chunks(self, *chunks: list[Any]) -> list[dict]:
        """One call's batch, sent as several inline arguments (inline_chunks)."""
        return self.handle([it for chunk in chunks for it in chunk])

    def ping(self) -> bool:
        return True


class RayBackend:
    """``n_workers`` Ray actors sharing one copy of the index per node.

    address : Ray cluster address, "local" / None (ray.init() finds or starts
        one), "auto" (a running one)
    daemon_kwargs : Daemon(**) options in every worker (matcher_config,
        debug_features, max_gap_s)
    worker_cpus : Ray CPUs reserved per actor (0.5 lets 2 actors share a core)
    worker_cls : the actor class (default RayShardWorker; benchmarks pass a no-op
        one with the same ``(state, daemon_kwargs, feed)`` constructor)
    feed : LiveFeed options for every worker (ShardWorker; None: none)
    private_index : every worker copies the index arrays into its own memory
        (RayShardWorker; one copy per worker instead of one per node)
    """

    #: the workers' matchers (and the compiled kernels they load) are in other processes
    in_process = False

    def __init__(self, index: Any, n_workers: int, address: str | None = None, daemon_kwargs: dict | None = None,
                 worker_cpus: float = 1.0, start_timeout_s: float = 120.0, worker_cls: type | None = None,
                 feed: dict | None = None, private_index: bool = False):  # fmt: skip
        import os

        if n_workers < 1:
            raise ValueError("--workers must be >= 1")
        self.ray = ray = ray_init(address, num_cpus=max(os.cpu_count() or 1, int(n_workers * worker_cpus + 0.999)))
        self.n_workers = int(n_workers)
        self.daemon_kwargs = dict(daemon_kwargs or {})
        self.feed = dict(feed) if feed else None
        self.private_index = bool(private_index)
        t = time.perf_counter()
        self.index_ref = ray.put(index_state(index))  # once: every actor on a node maps the same copy
        self.put_s = time.perf_counter() - t
        cls = worker_cls or RayShardWorker
        self._cls = ray.remote(num_cpus=worker_cpus, max_restarts=0, scheduling_strategy="SPREAD")(cls)
        self.actors = [self._spawn() for _ in range(self.n_workers)]
        try:  # wait until every actor has built its Daemon: "ready" means ready
            ray.get([a.ping.remote() for a in self.actors], timeout=start_timeout_s)
        except Exception as exc:
            self.shutdown()
            raise ClusterError(f"Ray workers did not start within {start_timeout_s:.0f} s: {exc}") from None

    def _spawn(self) -> Any:
        if self.private_index:
            return self._cls.remote(self.index_ref, self.daemon_kwargs, self.feed, private_index=True)
        return self._cls.remote(self.index_ref, self.daemon_kwargs, self.feed)

    def share_index(self, index: Any) -> Any:
        """Put ``index`` in the object store once (as at start); respawned actors
        start on it; the reference is the swap item's payload."""
        self.index_ref = self.ray.put(index_state(index))
        return self.index_ref

    # A call's handle is a concurrent.futures.Future that Ray completes from its own thread
    # (ObjectRef.future()): asking whether a call finished is then a flag check, not a ray.wait
    # (a round trip to Ray's core worker: ~40 us of CPU and ~0.1 ms each, which a poll loop pays
    # hundreds of times per second while work is in flight).
    def call(self, slot: int, items: list[bytes | None]) -> Future:
        return self.actors[slot].handle_chunks.remote(*inline_chunks(items)).future()

    def ready(self, handles: list[Future], timeout: float | None = 0) -> set:
        if timeout != 0:  # block for the first one, then take every one finished by now
            futures_wait(handles, timeout, return_when=FIRST_COMPLETED)
        return {h for h in handles if h.done()}

    def wait(self, handle: Future, timeout: float | None) -> bool:
        done, _ = futures_wait([handle], timeout)
        return bool(done)

    def result(self, handle: Future) -> list[dict]:
        from ray.exceptions import RayActorError

        try:
            return handle.result()
        except RayActorError as exc:
            raise WorkerLost(f"Ray actor died: {type(exc).__name__}") from None
        except Exception as exc:  # noqa: BLE001  a failed call: its streams' state is unknown, treat it as lost
            log.error("a call to a Ray worker failed: %s", exc)
            raise WorkerLost(f"a call failed: {type(exc).__name__}") from None

    def kill(self, slot: int) -> None:
        """Kill a worker (tests, operations): its streams are lost, the others go on."""
        self.ray.kill(self.actors[slot], no_restart=True)

    def respawn(self, slot: int) -> bool:
        try:  # a failed call leaves its actor alive: it must not keep its streams' memory
            self.ray.kill(self.actors[slot], no_restart=True)
        except Exception:  # noqa: BLE001  already gone
            pass
        try:
            self.actors[slot] = self._spawn()
        except Exception:  # noqa: BLE001  a cluster that cannot place an actor: the slot stays dead
            log.exception("could not respawn worker %d", slot)
            return False
        return True

    def info(self, slot: int) -> dict:
        try:
            return self.ray.get(self.actors[slot].info.remote(), timeout=30)
        except Exception as exc:  # noqa: BLE001
            return {"error": f"{type(exc).__name__}: {exc}"}

    def shutdown(self) -> None:
        for a in self.actors:
            try:
                self.ray.kill(a, no_restart=True)
            except Exception:  # noqa: BLE001  already gone
                pass
        self.actors = []


def ray_executor(index: Any, n_workers: int = 2, address: str | None = None, daemon_kwargs: dict | None = None,
                 worker_cpus: float = 1.0, feed: dict | None = None, private_index: bool = False,
                 **executor_kwargs: Any) -> ShardedExecutor:  # fmt: skip
    """A ShardedExecutor over ``n_workers`` Ray actors (see RayBackend);
    ``executor_kwargs`` are ShardedExecutor's (queue_max, batch_max,
    max_inflight, policy, linger_s: 5 ms by default, well under the features'
    100 ms look-ahead, so that a moderate load makes fewer, larger Ray calls;
    batch_max: 256 by default, what one poll of the front door reads
    (SocketSettings.batch): a worker's ``handle_batch`` then gets the batches
    the in-process daemon gets, whose cost per message falls with the batch)."""
    executor_kwargs.setdefault("linger_s", 0.005)
    executor_kwargs.setdefault("batch_max", RAY_BATCH_MAX)
    backend = RayBackend(index, n_workers, address, daemon_kwargs, worker_cpus, feed=feed, private_index=private_index)
    return ShardedExecutor(backend, index, name=f"ray x{n_workers}", **executor_kwargs)
