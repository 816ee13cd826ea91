"""The daemon on sockets: ``Server`` binds, polls, dispatches and shuts down
around a socket-free ``daemon.Daemon``.

Inputs: a ZeroMQ PULL socket (clients PUSH wire messages) and an inproc PULL
socket fed by the OSC and VMC receiver threads, both read by one
``zmq.Poller`` loop on the calling thread, so the Daemon is only ever used
from that thread. Outputs: every report goes to the PUB socket, to OSC out
and to JSON lines when those are asked for.

``serve(...)`` is the command's entry: a Server until SIGINT/SIGTERM (or
``stop_event``), then a bounded drain and the final reports of every open
stream. SIGHUP (and a ``reload`` message) re-reads the index file: the
Daemon's slow requests (reload, adding a recording) run on one worker thread
through a ``teach.IndexKeeper`` while the streams are served on the old
index; the result is swapped in by the poll loop, between two messages.
"""

from __future__ import annotations

import gc
import json
import logging
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..index.errors import TorquematchError
from . import protocol as P
from . import transports as T
from .daemon import Daemon
from .executor import InProcessExecutor, as_executor
from .teach import IndexKeeper, factory_prepare
from .timing import GcTimer

log = logging.getLogger("torquematch.daemon")

MAX_MESSAGE_BYTES = 16 << 20  # a 1000-joint frame is ~60 kB; nothing legitimate comes near


@dataclass(frozen=True)
class SocketSettings:
    """ZeroMQ settings of the server's sockets. High-water marks count
    messages; past them PUSH senders block and PUB drops (per subscriber)."""

    in_rcvhwm: int = 100_000  # PULL input: frames queued before clients block
    max_message_bytes: int = MAX_MESSAGE_BYTES  # a peer sending more is disconnected
    pub_sndhwm: int = 1_000_000  # PUB reports queued per subscriber before dropping
    local_sndhwm: int = 100_000  # receiver thread -> poll loop queue
    local_linger_ms: int = 0  # receiver sockets close at once (the server is stopping)
    poll_ms: int = 100  # poll timeout: how soon a stop request is seen
    burst: int = 1000  # messages read from one socket before polling the others again
    batch: int = 256  # messages handled as one Daemon.handle_batch (their feature frames computed together)
    # publish each frame's reports once its stream's matcher made them, not at the end of the poll batch: in
    # a burst of 8 streams at 300k, daemon CPU until a report leaves p50 8.5 -> 6.3 ms, p99 18.7 -> 12.1 ms
    # (the same reports, in the same order); through ZeroMQ on this loaded machine a lower p50 always, a
    # lower p99 only with a core free (docs/streaming.md, "Publishing as soon as made")
    early_reports: bool = True
    # before a batch's feature frames are computed, read what arrived while it was decoded (the rest of a
    # burst of many streams' frames sent at one instant) into it: not left waiting for the whole batch, nor
    # its fixed work done twice (1.7 ms CPU per split burst at 300k). Off by default: through ZeroMQ on this
    # loaded machine its p99 gain did not show above the noise (docs/streaming.md, "Bursts")
    top_up: bool = False
    # and when the batch has feature frames to compute and nothing more is there yet, wait this long (s) for
    # the rest of such a burst (a poll that woke on its first message finds the others still in transit),
    # at most coalesce_max_s per batch; 0 (default): never wait. It ends split bursts, but costs every feature
    # batch the wait and on this loaded 2-core machine no p99 gain showed (docs/streaming.md, "Bursts")
    coalesce_s: float = 0.0
    coalesce_max_s: float = 0.002
    # the garbage collector (GcPolicy): "freeze" also freezes what the compiled kernels' import (numba, ~76k
    # objects) and a swapped-in index left once they are in (no full collection walks them); "python": as is.
    # `serve` freezes (it froze the index after loading it); a Server embedded in a program leaves its
    # process's collector alone unless asked
    gc_mode: str = "python"


GC_MODES = ("freeze", "python")


class GcPolicy:
    """The garbage collector around the poll loop (``SocketSettings.gc_mode``).

    ``serve`` freezes the index and the model after loading them (cli_stream: out of every
    collection's sight), but the compiled kernels load after that, in the background, and
    numba's import leaves ~76k tracked objects: every full collection walks them (41 ms at
    load 5 on this machine, measured), and the first one falls at start-up or later in a frame's
    path. "freeze" (``serve``'s default): once the kernels are in, and after an index swap (a reload or a
    recording added: the new index's objects), freeze again at a moment with nothing waiting;
    ``gc.freeze`` costs nothing (the generations' lists are spliced). "python": leave it.

    Not done (measured, docs/streaming.md): collecting only between batches. In a 10 s run of 8
    real-time streams at 300k the daemon made 4-5 young collections of ~0.06 ms and no full one
    while the frames came; nothing to move."""

    def __init__(self, mode: str = "freeze", kernels: bool = True):
        """``kernels``: this process loads the compiled kernels (the first freeze waits for them);
        False for a front whose streams run on other workers."""
        if mode not in GC_MODES:
            raise ValueError(f"gc mode must be one of {', '.join(GC_MODES)}, got {mode!r}")
        self.mode = mode
        self.kernels = kernels
        self._frozen = mode == "python"  # nothing (more) to freeze

    def swapped(self) -> None:
        """A new index is in: freeze its objects too, at the next moment with nothing waiting."""
        if self.mode == "freeze":
            self._frozen = False

    def due(self) -> bool:
        """Whether ``idle()`` has something to do (the poll loop asks after every round: one test)."""
        return not self._frozen

    def idle(self, waiting: bool = False) -> None:
        """Between batches; ``waiting``: messages are queued (then later)."""
        if not self._frozen and not waiting and (not self.kernels or _kernels_settled()):
            self._frozen = True
            gc.collect(1)  # the young generations' garbage is not kept alive forever by the freeze
            gc.freeze()


def _kernels_settled() -> bool:
    """Whether the compiled kernels' background load (spring_kernel.preload) is over (or never runs)."""
    from ..index import spring_kernel

    st = spring_kernel.status()
    return bool(st["compiled"] or st["error"] is not None or st["mode"] == "numpy")


class Server:
    """``daemon`` on sockets. ``bind()`` opens everything and returns the ready
    report (endpoints, index size); ``run(stop_event)`` serves until the event
    is set; ``shutdown(drain_s)`` serves what already arrived, then ends every
    open stream; ``close()`` (or leaving the ``with`` block) frees the sockets.

    Addresses default to transports.DEFAULT_ZMQ_IN / DEFAULT_PUB; a port 0
    picks a free one (the ready report names it). ``out`` (stdout) receives the
    ready line and, with ``jsonl``, every report as a JSON line. The OSC and
    VMC receivers bind ``osc_host`` / ``vmc_host`` (loopback by default; any
    other address is logged as a warning: it takes poses from the network).
    """

    def __init__(
        self,
        daemon: Daemon,
        zmq_in: str | None = None,
        pub: str | None = None,
        osc_in_port: int | None = None,
        vmc_port: int | None = None,
        vmc_stream: str | None = None,
        vmc_idle_s: float = 2.0,
        osc_out: str | None = None,
        jsonl: bool = False,
        out: Any = None,
        settings: SocketSettings = SocketSettings(),
        executor: Any = None,
        keeper: IndexKeeper | None = None,
        vmc_host: str = T.DEFAULT_UDP_HOST,
        osc_host: str = T.DEFAULT_UDP_HOST,
        curve: Any = None,
    ):
        import zmq

        self.daemon = daemon
        # executor seam (stream/executor.py): where per-stream work runs; default in-process on this thread
        self.executor = executor if executor is not None else as_executor(daemon)
        if getattr(self.executor, "daemon", None) is not daemon and hasattr(daemon, "health_extra"):
            # sharded: the health reports this daemon makes carry the workers' counters (backlog, drops, restarts)
            daemon.health_extra = getattr(self.executor, "health_fields", None)
        # reload / add-a-recording: off the poll loop, one at a time (teach.py)
        self.keeper = keeper or IndexKeeper(daemon.index_info.get("path"), daemon.index, daemon.matcher_config,
                                            prepare=factory_prepare(daemon.matcher_factory))  # fmt: skip
        self._jobs: queue.Queue = queue.Queue()
        self._done: queue.Queue = queue.Queue()
        self._worker: threading.Thread | None = None
        self.pending_requests = 0  # handed to the worker, not yet swapped in (or failed)
        self.reload_wanted = False  # set by SIGHUP (a plain assignment is safe in a signal handler)
        self.settings = settings
        self.jsonl = jsonl
        self.out = out or sys.stdout
        self._addresses = (zmq_in or T.DEFAULT_ZMQ_IN, pub or T.DEFAULT_PUB)
        self._osc_in_port, self._osc_out = osc_in_port, osc_out
        self._vmc = (vmc_port, vmc_stream, vmc_idle_s)
        self._hosts = {"osc": osc_host, "vmc": vmc_host}
        self.ctx = zmq.Context()
        self.endpoints: dict[str, str] = {}
        self._socks: list[Any] = []  # bound here, closed by close()
        self._thread_socks: list[Any] = []  # PUSH sockets of the receiver threads
        self._receivers: list[Any] = []
        self._sinks: list[Any] = []
        self._json_out: T.JsonLinesOut | None = None
        self._tls = threading.local()
        self._local_ep = f"{T.LOCAL_ENDPOINT}-{id(self)}"
        self.pull = self.pubs = self.local = None
        self.curve = curve  # security.Curve: encrypt and authenticate the ZeroMQ input and PUB sockets
        self._curve_server: Any = None
        self.gc_timer: GcTimer | None = None  # the collector's pauses, in the health reports (from bind())
        # a front whose streams run in other processes (Ray workers) never loads the compiled kernels:
        # nothing to wait for; in process or on threads (ThreadBackend) they load here
        in_process = getattr(getattr(self.executor, "backend", None), "in_process", True)
        self.gc_policy = GcPolicy(settings.gc_mode, kernels=bool(in_process))
        # in process: the matchers' housekeeping that no report needs runs after a batch is published
        self._after_batch: Callable[[], None] | None = None
        self._deferring: Any = None  # the Daemon whose housekeeping waits for _after_batch
        core = getattr(daemon, "daemon", daemon)  # a LiveFeed (--physics, --http) wraps the Daemon
        if getattr(self.executor, "daemon", None) is daemon and hasattr(core, "after_batch"):
            core.defer_housekeeping = True
            self._after_batch = core.after_batch
            self._deferring = core

    # ------------------------------------------------------------------ setup
    def bind(self) -> dict:
        """Bind the sockets, start the receivers, open the sinks; the ready report."""
        import zmq

        from .security import CurveServer, warn_if_exposed

        s = self.settings
        zmq_in, pub = self._addresses
        if self.curve is not None:
            self._curve_server = CurveServer(self.ctx, self.curve)
        for address in (zmq_in, pub):
            warn_if_exposed(address, self.curve)
        self.pull, in_ep = self._bind(zmq.PULL, zmq_in, secure=True)
        self.pull.setsockopt(zmq.RCVHWM, s.in_rcvhwm)
        self.pull.setsockopt(zmq.MAXMSGSIZE, s.max_message_bytes)
        self.pubs, pub_ep = self._bind(zmq.PUB, pub, secure=True)
        self.pubs.setsockopt(zmq.SNDHWM, s.pub_sndhwm)
        self.local, _ = self._bind(zmq.PULL, self._local_ep)
        self.endpoints = {"zmq_in": in_ep, "pub": pub_ep}
        for what, host in self._hosts.items():
            wanted = self._osc_in_port if what == "osc" else self._vmc[0]
            if wanted is not None and not T.is_loopback(host):
                log.warning("%s receiver binds %s: anyone who reaches this host can stream to it", what.upper(), host)
        if self._osc_in_port is not None:
            r = T.OscUdpReceiver(self._osc_in_port, self._on_osc, host=self._hosts["osc"], name="osc-in").start()
            self._receivers.append(r)
            self.endpoints["osc_in"] = f"udp://{r.host}:{r.port}"
        vmc_port, vmc_stream, vmc_idle_s = self._vmc
        if vmc_port is not None:
            from .vmc import VmcReceiver

            r = VmcReceiver(
                vmc_port, self.forward, stream=vmc_stream, idle_end_s=vmc_idle_s, host=self._hosts["vmc"]
            ).start()
            self._receivers.append(r)
            self.endpoints["vmc"] = f"udp://{r.host}:{r.port}"
        if self._osc_out:
            host, port = T.parse_host_port(self._osc_out, "--osc-out")
            self._sinks.append(T.OscOut(host, port))
            self.endpoints["osc_out"] = f"udp://{host}:{port}"
        if self.jsonl:
            self._json_out = T.JsonLinesOut(self.out)
        if self.gc_timer is None and hasattr(self.daemon, "gc_timer"):
            self.gc_timer = self.daemon.gc_timer = GcTimer().install()
        return self.ready_report()

    def _bind(self, kind: int, address: str, secure: bool = False) -> tuple[Any, str]:
        configure = self._curve_server.configure if secure and self._curve_server is not None else None
        sock, endpoint = T.bind(self.ctx, kind, address, configure)
        self._socks.append(sock)
        return sock, endpoint

    def ready_report(self) -> dict:
        """The ``ready`` report: endpoints, index size, rate and feature set."""
        idx = self.daemon.index
        cfg = self.daemon.feature_config
        return {
            "v": P.VERSION, "type": "ready", **self.endpoints,
            "index_poses": int(getattr(idx, "n_poses", 0)), "index_motions": len(getattr(idx, "motions", [])),
            "rate_hz": float(cfg.rate_hz), "feature_set": str(getattr(cfg, "feature_set", "")),
            "index_path": self.daemon.index_info.get("path"), "index_checksum": self.daemon.index_info.get("checksum"),
        }  # fmt: skip

    def announce(self) -> None:
        """Print the ready line on ``out`` (JSON with ``jsonl``, else text), flushed."""
        if self.jsonl:
            line = json.dumps(self.ready_report())
        else:
            line = "torquematch serve: ready " + " ".join(f"{k}={v}" for k, v in self.endpoints.items())
        (self._json_out or T.JsonLinesOut(self.out)).write_line(line)  # a closed stdout: a warning, not a crash
        log.info("serving: %s", ", ".join(f"{k} {v}" for k, v in self.endpoints.items()))

    # ------------------------------------------------------------------ receiver threads -> poll loop
    def forward(self, msgs: list[dict]) -> None:
        """Queue wire messages for the poll loop (called from a receiver thread:
        each thread gets its own PUSH socket, zmq sockets are not thread-safe)."""
        import zmq

        sock = getattr(self._tls, "push", None)
        if sock is None:
            sock = self._tls.push = self.ctx.socket(zmq.PUSH)
            sock.setsockopt(zmq.LINGER, self.settings.local_linger_ms)
            sock.setsockopt(zmq.SNDHWM, self.settings.local_sndhwm)
            sock.connect(self._local_ep)
            self._thread_socks.append(sock)
        for m in msgs:
            sock.send(P.encode(m))

    def _on_osc(self, msgs: list, sender: tuple) -> None:
        wire: list[dict] = []
        for address, params in msgs:
            wire.extend(T.osc_to_messages(address, params) or [])
        if wire:
            self.forward(wire)

    # ------------------------------------------------------------------ serving
    def emit(self, reports: list[dict]) -> None:
        """Send reports to every output; one unsendable report must not stop the daemon."""
        for rep in reports:
            try:
                if "t_done" in rep and rep.get("type") == "features":  # --debug-timing: when it left
                    rep["t_out"] = time.monotonic()
                T.publish(self.pubs, rep)
                for s in self._sinks:
                    s.send(rep)
                if self._json_out is not None:
                    self._json_out.send(rep)
            except Exception:
                log.exception("could not send a %r report of stream %r", rep.get("type"), rep.get("stream"))

    def dispatch(self, sock: Any, limit: int, deadline: float | None = None) -> int:
        """Serve up to ``limit`` messages waiting on ``sock`` (until ``deadline``,
        time.monotonic()), in batches of at most ``settings.batch`` messages:
        what is ready is read, then handled together (``Daemon.handle_batch``:
        one feature computation for every stream). Returns how many were served."""
        n = 0
        more = True
        while more and n < limit and (deadline is None or time.monotonic() < deadline):
            cap = min(self.settings.batch, limit - n)
            batch: list[bytes] = []
            more = self._read(sock, batch, cap)
            if batch:
                # the socket was emptied: what arrives while the batch is decoded joins it (SocketSettings.top_up)
                top_up = self._top_up(sock, batch, cap) if self.settings.top_up and more is False else None
                self.emit(self._submit(list(batch), top_up))
                if self._after_batch is not None:  # its reports are out: the work none of them needed
                    self._after_batch()
            n += len(batch)
        return n

    def _top_up(self, sock: Any, got: list[bytes], cap: int) -> Callable[[bool], list[bytes]]:
        """A batch's ``more`` for ``Daemon.handle_batch``: what waits on ``sock`` now, up to ``cap``
        messages in all (appended to ``got`` too, so the caller counts them); with feature frames
        ``pending`` and nothing there yet, what arrives within ``coalesce_s`` (``coalesce_max_s`` in all)."""
        settings = self.settings
        until: list[float | None] = [None]  # the batch's coalescing deadline, set by its first wait

        def more(pending: bool = False) -> list[bytes]:
            extra: list[bytes] = []
            self._read(sock, extra, cap - len(got))
            if not extra and pending and settings.coalesce_s > 0 and len(got) < cap:
                now = time.monotonic()
                if until[0] is None:
                    until[0] = now + settings.coalesce_max_s
                if now < until[0]:  # past the batch's deadline: no more waiting (a trickle would grow it to cap)
                    self._await(sock, extra, cap - len(got), min(now + settings.coalesce_s, until[0]))
            got.extend(extra)
            return extra

        return more

    @classmethod
    def _await(cls, sock: Any, into: list[bytes], cap: int, until: float) -> None:
        """Read what arrives on ``sock`` until ``until`` (time.monotonic()), returning at the first
        arrival; at least one try. A short sleep between tries (ZeroMQ's poll timeout is whole ms)."""
        while True:
            time.sleep(0.0001)
            cls._read(sock, into, cap)
            if into or time.monotonic() >= until:
                return

    @staticmethod
    def _read(sock: Any, into: list[bytes], cap: int) -> bool:
        """Append up to ``cap`` waiting messages of ``sock`` to ``into``; False when it was emptied."""
        import zmq

        while len(into) < cap:
            try:
                into.append(sock.recv(zmq.NOBLOCK))
            except zmq.Again:
                return False
        return True

    def _submit(self, batch: list[bytes], more: Callable[[bool], list[bytes]] | None = None) -> list[dict]:
        # in process, the daemon itself: early_reports (a stream's reports leave as soon as made, before
        # the rest of a big batch is computed) and the top-up (``more``: Daemon.handle_batch)
        if isinstance(self.executor, InProcessExecutor):
            return self.executor.submit_batch(batch, self.emit if self.settings.early_reports else None, more)
        return self.executor.submit_batch(batch)

    # ------------------------------------------------------------------ reload and recordings
    def request_reload(self) -> None:
        """Re-read the index file (what SIGHUP does); thread- and signal-safe."""
        self.reload_wanted = True

    def _work(self) -> None:
        while True:
            req = self._jobs.get()
            if req is None:
                return
            try:
                index, info = self.keeper.run(req)
                self._done.put((req, index, (info, self.keeper.model)))
            except Exception as exc:  # user-facing (bad file) or not: the old index stays served
                if not isinstance(exc, TorquematchError):
                    log.exception("%s failed", req.get("action"))
                self._done.put((req, None, f"{type(exc).__name__}: {exc}" if not isinstance(exc, TorquematchError)
                                else str(exc)))  # fmt: skip

    def service_requests(self) -> None:
        """Hand the Daemon's (and the executor's workers') queued requests to the
        worker thread; swap in what it finished: on the daemon here, and on
        every worker of a sharded executor (a broadcast, ShardedExecutor.swap_index)."""
        reqs = self.daemon.take_requests()
        take = getattr(self.executor, "take_requests", None)
        if take is not None:
            reqs.extend(take())
        if self.reload_wanted:
            self.reload_wanted = False
            reqs.append({"action": "reload"})
        for req in reqs:
            if self._worker is None:
                self._worker = threading.Thread(target=self._work, name="torquematch-index", daemon=True)
                self._worker.start()
            self._jobs.put(req)
            self.pending_requests += 1
        while True:
            try:
                req, index, info = self._done.get_nowait()
            except queue.Empty:
                return
            try:
                if index is None:
                    why = f"{req.get('action')} failed, still serving the previous index: {info}"
                    self.emit(self.daemon._error(None, req.get("stream"), "reload_failed", why))
                else:
                    self.emit(self._swap(index, *info))
            except ValueError as exc:
                self.emit(self.daemon._error(None, req.get("stream"), "reload_failed", str(exc)))
            finally:
                self.pending_requests -= 1

    def _swap(self, index: Any, info: dict, model: Any) -> list[dict]:
        """Serve ``index`` from now on (ValueError when it cannot be swapped in)."""
        self.gc_policy.swapped()
        swap = getattr(self.executor, "swap_index", None)
        if swap is None or getattr(self.executor, "daemon", None) is self.daemon:  # in-process: one daemon
            return self.daemon.swap_index(index, info, model)
        # sharded: the front door's daemon first (it checks the index and names it in the ready report;
        # it has no stream, its one index report is left out), then the broadcast to every worker
        self.daemon.swap_index(index, info, model)
        return swap(index, info, model)

    def wait_idle(self, timeout_s: float) -> bool:
        """Wait until every request handed to the worker was served (from another thread); True if so."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.pending_requests == 0:
                return True
            time.sleep(0.01)
        return False

    def run(self, stop_event: threading.Event) -> None:
        """Poll both inputs and serve bounded bursts until ``stop_event`` is set."""
        import zmq

        poller = zmq.Poller()
        for sock in (self.pull, self.local):
            poller.register(sock, zmq.POLLIN)
        gcp = self.gc_policy
        while not stop_event.is_set():
            # work in flight on other workers: poll the sockets briefly, then collect its reports
            events = dict(poller.poll(1 if self.executor.busy() else self.settings.poll_ms))
            for sock in (self.pull, self.local):
                if sock in events:
                    self.dispatch(sock, self.settings.burst)
            self.emit(self.daemon.tick())  # idle expiry, health, rate-limit summaries even when nothing arrives
            self.emit(self.executor.poll())
            self.service_requests()
            if gcp.due():  # a freeze between batches, with nothing waiting (GcPolicy)
                gcp.idle(waiting=bool(poller.poll(0)))

    def shutdown(self, drain_s: float = 5.0) -> None:
        """Stop the receivers, serve what already arrived (at most ``drain_s``),
        then end every open stream and publish its final reports."""
        log.info("shutting down: ending %d open stream(s)", self.executor.open_streams())
        self._stop_receivers()
        deadline = time.monotonic() + drain_s
        served = sum(self.dispatch(sock, sys.maxsize, deadline) for sock in (self.pull, self.local))
        self.emit(self.executor.drain(deadline))
        left = self._discard_waiting()
        if left:
            log.warning(
                "shutdown: %d message(s) not processed (drain limit %g s reached after %d)", left, drain_s, served
            )
        self.emit(
            [
                {
                    "v": P.VERSION,
                    "type": "health",
                    "stream": None,
                    "shutdown": True,
                    "drained": served,
                    "not_processed": left,
                    **{k: v for k, v in self.daemon.health().items() if k not in ("v", "type", "stream")},
                }
            ]
        )
        self.emit(self.executor.close_all(deadline + drain_s))
        self.daemon.take_requests()  # recordings saved at the end are in --record-dir; not added now
        getattr(self.executor, "take_requests", list)()
        self._stop_worker(max(0.0, deadline - time.monotonic()))

    def _stop_worker(self, timeout_s: float) -> None:
        if self._worker is not None:
            self._jobs.put(None)
            self._worker.join(timeout_s)  # a daemon thread: a slow calibration does not hold the exit
            self._worker = None

    def _discard_waiting(self, limit: int = 10_000_000) -> int:
        """Count (and drop) the messages still queued after the drain: what shutdown did not process."""
        import zmq

        n = 0
        for sock in (self.pull, self.local):
            while n < limit:
                try:
                    sock.recv(zmq.NOBLOCK)
                except zmq.Again:
                    break
                n += 1
        return n

    def _stop_receivers(self) -> None:
        for r in self._receivers:
            r.stop()
        self._receivers.clear()

    def close(self) -> None:
        """Stop the receivers and close every socket and the context."""
        self._stop_receivers()
        self._stop_worker(0.0)
        if self._deferring is not None:  # the daemon may serve on without this loop: no deferring then
            self._deferring.stop_deferring()
        if self.gc_timer is not None:
            self.gc_timer.uninstall()
        for s in self._thread_socks:
            s.close(0)
        for s in self._socks:
            s.close()
        if self._curve_server is not None:
            self._curve_server.stop()
        self.ctx.term()

    def __enter__(self) -> Server:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def serve(
    daemon: Daemon,
    stop_event: threading.Event | None = None,
    install_signals: bool = True,
    on_ready: Callable[[dict], None] | None = None,
    drain_s: float = 5.0,
    **server_args: Any,
) -> int:
    """Run the daemon on sockets until SIGINT/SIGTERM (or ``stop_event`` is set);
    SIGHUP re-reads the index file (streams go on, see ``Server.request_reload``).

    Prints one ready line naming the endpoints on ``out`` (stdout), flushed:
    a JSON ``{"type": "ready", ...}`` line with ``jsonl``, else text, and
    hands the ready report to ``on_ready``. On shutdown the messages already
    received are served (for at most ``drain_s``), then every open stream is
    ended and its final reports published. ``server_args`` are Server's
    (addresses, ports, outputs, settings).
    Returns 0.
    """
    stop_event = stop_event or threading.Event()
    with Server(daemon, **server_args) as server:
        ready = server.bind()
        if install_signals and threading.current_thread() is threading.main_thread():
            # every signal the daemon handles, here: stop on INT/TERM, reload the index on HUP
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: stop_event.set())
            if hasattr(signal, "SIGHUP"):
                signal.signal(signal.SIGHUP, lambda *_: server.request_reload())
        server.announce()
        if on_ready:
            on_ready(ready)
        server.run(stop_event)
        server.shutdown(drain_s)
    return 0
