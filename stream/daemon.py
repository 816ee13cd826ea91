"""The daemon: many streams at once, each with its own window and matcher.

``Daemon`` is the socket-free core: ``handle_bytes(data)`` / ``handle_message(obj)``
take one wire message and return the reports it caused (dicts, schema in
docs/streaming.md); ``handle_batch(messages)`` takes those one poll read and
computes all their feature frames together. stream/server.py puts it on sockets.

Per stream: ``hello`` opens it (a repeated identical hello is a no-op; a
different one ends the old stream and starts anew), frames are validated
(seq and t strictly increasing, sizes, finiteness), resampled by capture
time and turned into features, which feed the stream's ``StreamMatcher``;
``end`` flushes the window and the matcher's pending final matches. A bad
message is rejected with an ``error`` report counted per stream; nothing one
stream does stops another. Frames of a stream that is not open (its hello
was rejected, or never arrived: a daemon restarted under a running sender)
are answered once, then only counted, until a hello opens the stream.

Teaching (docs/streaming.md, "Teaching it live"): ``record_start`` /
``record_stop`` capture a stream's incoming frames into a Motion saved as BVH
in ``record_dir``; adding it to the index and ``reload`` are slow (features,
calibration), so the Daemon only queues them as ``requests`` for whoever runs
it (stream/server.py does them on a worker thread) and serves the result with
``swap_index`` between two messages.
"""

from __future__ import annotations

import logging
import re
import sys
import time
import traceback
from collections import Counter, OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..index.errors import TorquematchError
from . import limits as L
from . import protocol as P
from .ownership import check_owner, session_of
from .timing import Timings
from .window import MAX_ABS_TIME_S, PLAUSIBLE_HEIGHT_M, StreamWindow, advance_windows, standing_height_m

log = logging.getLogger("torquematch.daemon")

#: debug_timing: a poll batch slower than this (wall, s) is logged with its phases
SLOW_BATCH_S = 0.02
MAX_RECORD_S = 600.0  # capture time; a longer take is saved and recording stops (memory is bounded)


@dataclass
class Recording:
    """Frames of one stream captured since record_start (local poses, capture times)."""

    label: str
    times_s: list = field(default_factory=list)
    rotations: list = field(default_factory=list)  # (J, 4) each
    positions_m: list = field(default_factory=list)  # (J, 3) each


REPORT_TYPES = (
    "ready",
    "stream_start",
    "best",
    "match",
    "error",
    "warning",
    "stream_end",
    "features",
    "record",
    "index",
)
#: stream ids remembered while their frames are dropped (oldest forgotten first)
MAX_DROPPING_STREAMS = 1024


@dataclass
class _Dropping:
    """A stream id whose frames are dropped: why, how many, the hello that failed."""

    reason: str
    hello: bytes | None = None  # the rejected hello, encoded
    code: str = "unknown_stream"  # why the hello was rejected
    frames: int = 0


@dataclass
class StreamState:
    hello: P.Hello
    window: StreamWindow
    matcher: Any
    opened_wall_s: float
    session: str | None = None  # the owner's token (ownership.py); None: unowned
    last_wall_s: float = 0.0  # daemon clock at the stream's latest accepted message (idle expiry)
    first_wall_s: float | None = None  # daemon clock and capture time of the first frame: the lag's origin
    first_t: float | None = None
    behind_s: float = 0.0  # how far the latest frame was behind real time when served (a real-time sender)
    max_behind_s: float = 0.0
    last_seq: int | None = None
    last_t: float | None = None
    frames_in: int = 0
    features_out: int = 0
    segments: int = 1
    errors: Counter = field(default_factory=Counter)
    recording: Recording | None = None
    #: debug_timing: capture time -> time.monotonic() when read, of the frames staged in this batch
    read_at: dict = field(default_factory=dict)
    #: the daemon's number for protocol.frame_layout_key of the hello (equal keys, one number), once a
    #: batch needed it: a batch groups its frames by it without hashing the key's tuple per frame
    frame_key: int | None = None
    #: ``_fingerprint`` of the hello that opened the stream (taken then: a caller may change its dict
    #: later): a sender re-sends its hello every second, and the same bytes need no second parse_hello
    hello_fp: bytes | None = None


def _hand_over(out: list[dict], emit: Callable[[list[dict]], None] | None) -> list[dict]:
    """``handle_batch(..., emit)``: the reports made so far go to ``emit`` now
    (an empty list is left to collect the next ones); without ``emit`` they
    stay in ``out``, to be returned."""
    if emit is None or not out:
        return out
    emit(out)
    return []


def _fingerprint(obj: dict) -> bytes | None:
    """A hello's content as bytes, to recognize the same hello re-sent (its
    arrays make dict equality ambiguous)."""
    try:
        return P.encode(obj)
    except (TypeError, ValueError):
        return None


def _default_matcher_factory() -> Callable[[Any, Any, str], Any]:
    from .matcher import MatcherFactory  # prepares the model once, shared by every stream

    return MatcherFactory()


class Daemon:
    """Streams -> reports, without sockets.

    Parameters
    ----------
    index : TorqueIndex (``.config`` is the FeatureConfig every stream uses)
    matcher_config : stream.matcher.MatcherConfig or None for its defaults
    matcher_factory : ``(index, matcher_config, stream_id) -> matcher`` with
        ``push(frame_index, t_s, features) -> list[dict]`` and ``end() -> list[dict]``
    features_factory : replaces index.features.IncrementalFeatures (tests)
    debug_features : also report every feature frame (``features`` reports)
    max_gap_s : a stream silent longer than this (capture time) restarts its
        window and matcher instead of interpolating across the hole
    record_dir : folder where record_stop saves recordings as BVH (None:
        recording is refused with a ``bad_record`` error)
    index_info : what ``index`` reports describe the served index with
        (path, checksum, motions, poses; stream.teach.index_info)
    landmark_map : a user landmark map (dict or file, ``index.landmarks``) for
        stream skeletons the built-in maps do not cover
    max_streams : open streams at most; a hello beyond is ``too_many_streams``
    idle_s : an open stream with no accepted message for this long (``clock``
        seconds) is ended (``stream_end`` with ``"reason": "idle"``); None: never
    clock : monotonic seconds (tests pass a fake one)
    health_s : a ``health`` report this often (clock seconds); None: never
    warn_behind_s : a stream more than this behind real time is warned about
    debug_timing : ``features`` reports (with ``debug_features``) also carry
        ``t_read`` (when the daemon read the input frame that completed the
        feature frame) and ``t_done`` (when the stream's matcher had handled
        it), ``time.monotonic()`` s, the clock of every process on the host;
        the server adds ``t_out`` (when it published the report). Latency
        benchmarks split the frame's way through the daemon with them.
    """

    def __init__(
        self,
        index: Any,
        matcher_config: Any = None,
        matcher_factory: Callable[[Any, Any, str], Any] | None = None,
        features_factory: Callable[..., Any] | None = None,
        debug_features: bool = False,
        max_gap_s: float = 1.0,
        record_dir: str | Path | None = None,
        index_info: dict | None = None,
        landmark_map: Any = None,
        max_streams: int = L.DEFAULT_MAX_STREAMS,
        idle_s: float | None = L.DEFAULT_IDLE_S,
        clock: Callable[[], float] = time.monotonic,
        health_s: float | None = 10.0,
        warn_behind_s: float = 2.0,
        debug_timing: bool = False,
    ):
        self.index = index
        self.landmark_map = landmark_map
        self.feature_config = index.config
        self.matcher_config = matcher_config
        self.matcher_factory = matcher_factory or _default_matcher_factory()
        self.features_factory = features_factory
        self.debug_features = debug_features
        self.debug_timing = bool(debug_timing)
        #: where the poll batches' time goes (the health report's ``timing``; stream/timing.py)
        self.timings = Timings()
        self.gc_timer: Any = None  # a timing.GcTimer (the Server installs one): GC pauses in the health report
        self._batch_frames = 0  # input frames staged by the batch being handled
        self._batch_features = 0  # feature frames it computed
        self._batch_best = 0  # best reports it made
        self._trace: dict | None = None  # debug_timing: the batch's phases, logged when it is slow
        self.max_gap_s = float(max_gap_s)
        self.max_streams = int(max_streams)
        self.idle_s = idle_s
        self.clock = clock
        self.streams: dict[str, StreamState] = {}
        # error counts per stream id (None: no id readable), bounded: hostile ids must not grow it
        self.errors = L.BoundedCounters()
        self.error_totals: Counter = Counter()  # by code, over the daemon's life
        self.limiter = L.RateLimiter(clock=clock)  # log lines and error reports per (stream, code)
        self._next_housekeeping = clock() + 1.0
        self.health_s = health_s
        self.warn_behind_s = float(warn_behind_s)
        self._next_health = clock() + (health_s or 0.0)
        self.messages = 0
        self.closed_streams = 0
        self.record_dir = Path(record_dir) if record_dir is not None else None
        self.index_info = dict(index_info or {})
        #: slow work asked for by messages, for the runner: {"action": "reload"} or
        #: {"action": "add", "path": BVH, "label": str, "stream": id}; see take_requests()
        self.requests: list[dict] = []
        self.dropping: OrderedDict[str, _Dropping] = OrderedDict()
        # streams with frames staged on their window, waiting for the batch's advance_windows
        self._staged: dict[str, StreamState] = {}
        self._layout_ids: dict[tuple, int] = {}  # frame_layout_key -> its number (StreamState.frame_key)
        self._next_layout_id = 0
        #: more counters for the health report's ``executor`` field (a sharded executor's
        #: ``health_fields``: per-worker backlog, drops, restarts); set by the Server, None: none
        self.health_extra: Callable[[], dict | None] | None = None
        #: True (the Server sets it; it calls ``after_batch`` once a batch's reports are published): the
        #: matchers' housekeeping that no report needs (``StreamMatcher.defer_housekeeping``) waits for it
        self.defer_housekeeping = False
        self._deferred: dict[int, Any] = {}  # id -> matcher with housekeeping held back this batch

    def prepare(self) -> None:
        """Prepare what every stream's matcher shares (patterns, threshold, the
        kNN structure) now, before the daemon says it is ready, instead of at
        the first hello. A factory without ``prepare`` has nothing to warm.
        Also the feature filter's coefficients (a few ms, cached), which
        otherwise fell on the first stream's hello."""
        from ..index.dynamics import savgol_bank

        cfg = self.feature_config
        savgol_bank(cfg.filter_half_width, cfg.filter_polyorder, cfg.rate_hz)  # cached: each window's is this
        warm = getattr(self.matcher_factory, "prepare", None)
        if warm is not None:
            warm(self.index, self.matcher_config)

    def warm_compiled(self) -> None:
        """Once ready (``serve``'s on_ready): start loading the compiled kernels (extra ``fast``)
        in the background, and let the shared kNN ready its compiled path (the cover search's
        rows in group order, 36 MB at 300k poses), which a first query would otherwise make
        inside a live frame (a 0.26-0.34 s stall, measured). Nothing in "numpy" mode."""
        from ..index import spring_kernel

        spring_kernel.preload()
        model = getattr(self.matcher_factory, "model", None)
        warm = getattr(getattr(model, "search", None), "warm", None)
        if warm is not None:
            warm()

    # ------------------------------------------------------------------ helpers
    def _error(self, exc: P.ProtocolError | None, stream: str | None, code: str | None = None,
               message: str | None = None) -> list[dict]:  # fmt: skip
        """Count an error; its report (and log line) unless rate-limited: [] then."""
        code = code or exc.code
        stream = L.clip(stream)  # a 1 MB id is echoed (and kept as a key) as 200 characters
        message = L.clip(message or exc.message, L.MAX_MESSAGE_CHARS)
        counter = self.errors.counter(stream)
        counter[code] += 1
        self.error_totals[code] += 1
        st = self.streams.get(stream) if stream is not None else None
        if st is not None and code != "not_owner":  # a foreign message does not count against the stream
            st.errors[code] += 1
        if not self.limiter.allow((stream, code)):
            return []
        log.warning("stream %r: %s: %s", stream, code, message)
        return [{
            "v": P.VERSION,
            "type": "error",
            "stream": stream,
            "code": code,
            "message": message,
            "errors": int(sum(counter.values())),
        }]  # fmt: skip

    def _own_errors(self, sid: str) -> int:
        """Errors of the stream's id, not counting foreign messages rejected as not_owner."""
        c = self.errors.get(sid) or Counter()
        return int(sum(c.values()) - c["not_owner"])

    def error_counts(self, stream: str | None) -> dict[str, int]:
        """Errors reported for ``stream`` so far, by code (ids not open are
        remembered for the ``limits.MAX_TRACKED_IDS`` most recent only)."""
        return dict(self.errors.get(stream) or {})

    def housekeeping(self, now: float | None = None) -> list[dict]:
        """Periodic work (the daemon calls it about once a second from
        ``handle_message``; a socket loop may call it when idle): one summary
        ``error`` report per (stream, code) whose reports were rate-limited,
        and ``stream_end`` for streams idle longer than ``idle_s``."""
        now = self.clock() if now is None else now
        self._next_housekeeping = now + 1.0
        out: list[dict] = []
        for st in self.streams.values():
            if st.behind_s > self.warn_behind_s and self.limiter.allow((st.hello.stream, "lag-warning")):
                log.warning("stream %r is %.1f s behind real time (the daemon is overloaded; see docs/streaming.md)",
                            st.hello.stream, st.behind_s)  # fmt: skip
        for key, n in self.limiter.take_suppressed().items():
            if key == L.RateLimiter.OVERFLOW:  # more (stream, code) pairs than the limiter tracks: a log line only
                log.warning("%d more error(s) of many streams not reported in the last %g s", n, self.limiter.period_s)
                continue
            stream, code = key
            if code not in P.ERROR_CODES:  # a log-only key (tracebacks, lag warnings): nothing to report
                continue
            log.warning("stream %r: %d more %s error(s) not reported in the last %g s", stream, n, code,
                        self.limiter.period_s)  # fmt: skip
            counter = self.errors.get(stream)
            out.append({"v": P.VERSION, "type": "error", "stream": stream, "code": code, "suppressed": n,
                        "message": f"{n} more {code} error(s) in the last {self.limiter.period_s:g} s not reported",
                        "errors": int(sum(counter.values())) if counter else n})  # fmt: skip
        if self.idle_s is not None:
            for sid in [s for s, st in self.streams.items() if now - st.last_wall_s > self.idle_s]:
                st = self.streams.pop(sid)
                self.closed_streams += 1
                log.info("stream %r: no message for %.0f s, ending it", sid, now - st.last_wall_s)
                out.extend(self._safe_finish(st, reason="idle"))
        if self.health_s is not None and now >= self._next_health:
            self._next_health = now + self.health_s
            out.append(self.health())
        return out

    def tick(self) -> list[dict]:
        """``housekeeping()`` when it is due (a socket loop calls this when idle)."""
        return self.housekeeping() if self.clock() >= self._next_housekeeping else []

    def health(self, max_listed: int = 16) -> dict:
        """The ``health`` report: open streams, totals, and the streams most
        behind real time (``behind_s``, at most ``max_listed``); with a sharded
        executor also its counters (``executor``, from ``health_extra``)."""
        worst = sorted(self.streams.values(), key=lambda st: -st.behind_s)[:max_listed]
        out = {
            "v": P.VERSION, "type": "health", "stream": None, "open_streams": len(self.streams),
            "messages": self.messages, "closed_streams": self.closed_streams,
            "errors": int(sum(self.error_totals.values())), "errors_not_reported": self.limiter.total_suppressed,
            "streams": [{"stream": st.hello.stream, "frames_in": st.frames_in, "behind_s": round(st.behind_s, 3),
                         "max_behind_s": round(st.max_behind_s, 3)} for st in worst],
            "behind_real_time": sum(1 for st in self.streams.values() if st.behind_s > self.warn_behind_s),
            "timing": self.timings.summary(),
        }  # fmt: skip
        if self.gc_timer is not None:
            out["timing"]["gc"] = self.gc_timer.summary()
        from ..index import spring_kernel  # already imported by the matcher: no cost

        out["timing"]["kernel"] = spring_kernel.status()  # numpy until the compiled SPRING kernel has loaded
        extra = self.health_extra() if self.health_extra is not None else None
        if extra is not None:
            out["executor"] = extra
        return out

    def _safe_finish(self, st: StreamState, reason: str | None = None) -> list[dict]:
        try:
            out = self._finish(st)
        except Exception as exc:  # one failing stream must not stop the others' ending
            log.error("stream %r: internal error while ending\n%s", st.hello.stream, traceback.format_exc())
            return self._error(None, st.hello.stream, "internal", f"{type(exc).__name__}: {L.clip(str(exc))}")
        if reason is not None and out and out[-1].get("type") == "stream_end":
            out[-1]["reason"] = reason
        return out

    def _tag(self, reports: list[dict], st: StreamState, t_s: float | None = None) -> list[dict]:
        """Add the stream id and ``stream_time_s``, the capture time of the
        stream's latest frame when the report was made (detection delays):
        ``t_s``, the input that completed the feature frame, else the latest."""
        for r in reports:
            r.setdefault("v", P.VERSION)
            r["stream"] = st.hello.stream
            r["stream_time_s"] = st.last_t if t_s is None else t_s
        return reports

    def _new_state(self, hello: P.Hello, session: str | None = None) -> StreamState:
        config = self.feature_config
        if hello.body_mass_kg is not None:  # this performer's mass in the dynamics
            config = replace(config, body_mass_kg=float(hello.body_mass_kg))
        window = StreamWindow(
            hello.skeleton,
            config,
            up_axis=hello.up_axis,
            landmark_map=self.landmark_map,
            features_factory=self.features_factory,
        )
        matcher = self.matcher_factory(self.index, self.matcher_config, hello.stream)
        return StreamState(hello, window, matcher, time.time(), session, self.clock())

    def _feed(
        self,
        st: StreamState,
        items: list[tuple[int, float, np.ndarray]],
        neighbours: list[np.ndarray | None] | None = None,
        emit: Callable[[list[dict]], None] | None = None,
    ) -> list[dict]:
        """Feature frames into the stream's matcher (with their kNN when
        ``neighbours`` has them, ``matcher.knn_many``); the reports. A frame
        whose features are not finite is refused with an error report.
        ``emit``: each frame's reports are handed to it as soon as the matcher
        made them (and not returned)."""
        out: list[dict] = []
        sid = st.hello.stream
        checked = st.window.features_finite  # the pipeline dropped non-finite frames (its stream's error)
        for j, (frame_index, t_s, feats) in enumerate(items):
            if not checked and not np.isfinite(feats).all():  # extreme poses overflow; the matcher must never see it
                out.extend(
                    self._error(
                        None,
                        sid,
                        "non_finite",
                        f"features of resampled frame {frame_index} are not finite (extreme pose values)",
                    )
                )
                continue
            st.features_out += 1
            self._batch_features += 1
            done_at = st.window.completed_at(frame_index)
            fr_rep = None
            if self.debug_features:
                fr_rep = {"v": P.VERSION, "type": "features", "stream": sid, "frame_index": frame_index,
                          "time_s": t_s, "features": feats}  # fmt: skip
                if self.debug_timing:
                    fr_rep["t_read"] = st.read_at.get(done_at)
                out.append(fr_rep)
            nb = neighbours[j] if neighbours is not None else None
            reports = (
                st.matcher.push(frame_index, t_s, feats)
                if nb is None
                else st.matcher.push(frame_index, t_s, feats, neighbours=nb)
            )
            if fr_rep is not None and self.debug_timing:
                fr_rep["t_done"] = time.monotonic()
            if reports:  # most feature frames make none
                self._batch_best += sum(1 for r in reports if r.get("type") == "best")
                out.extend(self._tag(self._open_set(reports, st.matcher), st, done_at))
            out = _hand_over(out, emit)
        return out

    def _neighbours(
        self, states: list[StreamState], items: list[list[tuple[int, float, np.ndarray]]]
    ) -> list[list[np.ndarray | None] | None]:
        """One kNN search for every finite feature frame of the batch whose
        stream has a ``StreamMatcher`` (``matcher.knn_many``); None for the
        others (their matchers search, or not, themselves; ``_feed`` refuses
        non-finite frames). A failing search leaves every stream to search on its own."""
        from .matcher import StreamMatcher, knn_many

        rows = [
            (i, j)
            for i, st in enumerate(states)
            if isinstance(st.matcher, StreamMatcher)
            for j in range(len(items[i]))
            if np.isfinite(items[i][j][2]).all()
        ]
        out: list[list[np.ndarray | None] | None] = [None] * len(states)
        if len(rows) < 2:
            return out
        try:
            found = knn_many([states[i].matcher for i, _ in rows], [items[i][j][2] for i, j in rows])
        except Exception:
            if self.limiter.allow((None, "knn-traceback")):
                log.exception("batched kNN failed; streams search one by one")
            return out
        for (i, j), nb in zip(rows, found):
            if out[i] is None:
                out[i] = [None] * len(items[i])
            out[i][j] = nb
        return out

    def _settle(self, states: list[StreamState], emit: Callable[[list[dict]], None] | None = None) -> list[dict]:
        """Compute the feature frames staged on these streams' windows in one
        ``advance_windows`` call and feed each stream's matcher its own; a
        stream whose frames fail gets an error report, the others go on.
        ``emit``: each frame's reports are handed to it as soon as they are
        made, in the order they would be returned (which is then empty)."""
        for st in states:
            if self._staged.get(st.hello.stream) is st:
                del self._staged[st.hello.stream]
        if not states:
            return []
        failed: dict[int, Exception] = {}
        tm = self.timings
        t0, c0 = time.perf_counter(), time.thread_time()
        items = advance_windows([st.window for st in states], on_error=failed.__setitem__)
        t1, c1 = time.perf_counter(), time.thread_time()
        tm.phase_s["features"].add(t1 - t0)
        trace = self._trace
        if trace is not None:
            cells0 = sum(getattr(st.matcher, "n_catchup_cells", 0) for st in states)
        # one kNN search for the whole batch (searching in chunks, each just before its streams' matchers,
        # got the first streams out sooner but cost 6 % more CPU per frame at 10k poses, 32 streams)
        neighbours = self._neighbours(states, items)
        t2, c2 = time.perf_counter(), time.thread_time()
        knn_s, knn_cpu = t2 - t1, c2 - c1
        slowest = (0.0, "")
        out: list[dict] = []
        for i, st in enumerate(states):
            sid = st.hello.stream
            t_st = time.perf_counter()
            if i in failed:
                exc = failed[i]
                if isinstance(exc, TorquematchError):
                    out.extend(self._error(None, sid, "bad_value", str(exc)))
                elif isinstance(exc, np.linalg.LinAlgError):  # a degenerate pose (e.g. collapsed bones)
                    out.extend(self._error(None, sid, "bad_value", f"degenerate pose: {exc}"))
                else:
                    if self.limiter.allow((L.clip(sid), "internal-traceback")):
                        log.error("stream %r: internal error in the features: %s: %s", L.clip(sid),
                                  type(exc).__name__, L.clip(str(exc)))  # fmt: skip
                    out.extend(self._error(None, sid, "internal", f"{type(exc).__name__}: {L.clip(str(exc))}"))
                out = _hand_over(out, emit)
            try:
                out.extend(self._feed(st, items[i], neighbours[i], emit))
            except Exception as exc:  # a bug must cost one stream its frames, not the batch
                if self.limiter.allow((L.clip(sid), "internal-traceback")):
                    log.error("stream %r: internal error\n%s", L.clip(sid), traceback.format_exc())
                out.extend(self._error(None, sid, "internal", f"{type(exc).__name__}: {L.clip(str(exc))}"))
                out = _hand_over(out, emit)
            st.read_at.clear()
            if self.defer_housekeeping:
                self._defer(st.matcher)
            dt = time.perf_counter() - t_st
            tm.stream_match_s.add(dt)
            slowest = max(slowest, (dt, sid))
        t3, c3 = time.perf_counter(), time.thread_time()
        tm.phase_s["knn"].add(knn_s)
        tm.phase_s["match"].add(t3 - t2)
        if trace is not None:  # CPU beside wall: on a shared machine wall also counts the others' turns
            cells = sum(getattr(st.matcher, "n_catchup_cells", 0) for st in states) - cells0
            trace.update(features_ms=(t1 - t0) * 1e3, knn_ms=knn_s * 1e3, streams=len(states),
                         match_ms=(t3 - t2) * 1e3, slowest_stream_ms=slowest[0] * 1e3,
                         slowest_stream=slowest[1], catchup_cells=cells, features_cpu_ms=(c1 - c0) * 1e3,
                         knn_cpu_ms=knn_cpu * 1e3, match_cpu_ms=(c3 - c2) * 1e3)  # fmt: skip
        return out

    def _defer(self, matcher: Any) -> None:
        """Hold ``matcher``'s housekeeping back until ``after_batch`` (a matcher without the hook:
        nothing held back, its push does it as before)."""
        if getattr(matcher, "defer_housekeeping", None) is False:
            matcher.defer_housekeeping = True
        if getattr(matcher, "defer_housekeeping", False):
            self._deferred[id(matcher)] = matcher

    def after_batch(self) -> None:
        """The work no report of the batch just published needs, run now (``defer_housekeeping``):
        each matcher's held-back housekeeping (the SPRING bank's squeeze of dead cells, 0.2-0.3 ms
        at 300k poses when due; the same reports either way). The Server calls it after publishing."""
        deferred, self._deferred = self._deferred, {}
        for m in deferred.values():
            try:
                m.housekeeping()
            except Exception:  # its next push pays for the dead cells instead; no report depends on it
                if self.limiter.allow((None, "housekeeping-traceback")):
                    log.exception("matcher housekeeping failed")

    def stop_deferring(self) -> None:
        """``after_batch`` once more, then no more deferring: each matcher's push does its own
        housekeeping again (the Server, closing, hands the daemon back as it found it)."""
        self.after_batch()
        self.defer_housekeeping = False
        for st in self.streams.values():
            if getattr(st.matcher, "defer_housekeeping", False):
                st.matcher.defer_housekeeping = False

    @staticmethod
    def _open_set(reports: list[dict], matcher: Any) -> list[dict]:
        """``best`` reports get an explicit open-set state: each candidate's
        ``relative_distance`` (its normalized distance over the matcher's
        threshold: <= 1 is close enough for a match, the same meaning on every
        index) and ``state`` "known" (the best candidate is within the
        threshold) or "unknown" (nothing in the index is close). ``StreamMatcher.best()``
        sets these itself (with each candidate's ``confidence`` and the
        ``class_margin`` rule); this fills them in for other matchers."""
        from .matcher import open_set_state  # lazily, as everywhere here: the matcher pulls in scipy

        thr = getattr(matcher, "threshold", None)
        for r in reports:
            if r.get("type") != "best" or not thr or "state" in r:  # StreamMatcher.best() sets them itself
                continue
            for c in r.get("candidates", []):
                c["relative_distance"] = float(c["distance"]) / float(thr)
            r["threshold"] = float(thr)
            r["state"] = open_set_state(r.get("candidates", []), float(thr))
        return list(reports)

    def _finish(self, st: StreamState, final: bool = True) -> list[dict]:
        """Flush the window into the matcher, then the matcher's final matches."""
        sid = st.hello.stream
        out: list[dict] = self._settle([st]) if self._staged.get(sid) is st else []
        try:
            out.extend(self._feed(st, st.window.flush()))
        except ValueError as exc:  # FeatureError: too short for the filter window
            out.extend(self._error(None, sid, "too_short", str(exc)))
        out.extend(self._tag(list(st.matcher.end()), st))
        if final:
            out.append({
                "v": P.VERSION, "type": "stream_end", "stream": sid, "frames_in": st.frames_in,
                "features_out": st.features_out, "errors": self._own_errors(sid),
                "duration_s": (st.last_t - st.window.resampler.t0) if st.last_t is not None else 0.0,
                "behind_s": round(st.behind_s, 3), "max_behind_s": round(st.max_behind_s, 3),
            })  # fmt: skip
        return out

    # ------------------------------------------------------------------ messages
    def handle_bytes(self, data: bytes) -> list[dict]:
        """One encoded wire message -> reports."""
        return self.handle_batch([data])

    def handle_batch(
        self,
        messages: list[bytes],
        emit: Callable[[list[dict]], None] | None = None,
        more: Callable[[bool], list[bytes]] | None = None,
    ) -> list[dict]:
        """Several encoded wire messages (those ready in one poll) -> reports,
        the feature frames of all of them computed together.

        Every message is decoded and validated in order (ownership, limits,
        rate-limited errors and housekeeping as for one message) and its
        frames are resampled and staged on their stream's window; then one
        ``window.advance_windows`` computes every feature frame that became
        ready, on every stream, as one array computation, and each stream's
        matcher takes its own (non-finite ones refused). A stream's reports
        are the ones handling its messages one by one gives (an end, a
        restart, a new hello or an idle expiry computes that stream's staged
        frames first), and no stream's messages change another's; in the
        returned list the protocol replies (errors, stream_start, stream_end)
        of the batch come before the match reports of frames still staged at that point.

        ``emit``: the reports are handed to it in that same order, as soon as
        they are made (the protocol replies after the decoding, then each
        feature frame's once its stream's matcher handled it), so a stream's
        reports leave before the rest of a big batch is computed; the returned
        list is then empty.

        ``more(pending)``: called once the messages are staged, before any
        feature frame is computed (``pending``: some are to be computed, so
        that waiting a moment for the rest of a burst pays); the messages it
        returns (those that arrived meanwhile: the rest of a burst of many
        streams' frames sent at one instant) join the batch, and it is called
        again until it returns none. Otherwise a burst split by a poll that
        woke on its first message waits, in part, for the whole computation
        of the part read first, which then also runs twice."""
        t0, c0 = time.perf_counter(), time.thread_time()
        self._trace = {} if self.debug_timing else None
        self._batch_frames = self._batch_features = self._batch_best = 0
        out = self._stage_messages(messages)
        n_messages = len(messages)
        while more is not None:
            extra = more(self._features_pending())
            if not extra:
                break
            n_messages += len(extra)
            out.extend(self._stage_messages(extra))
            if self._trace is not None:
                self._trace["topped_up"] = self._trace.get("topped_up", 0) + len(extra)
        tm = self.timings
        tm.phase_s["decode"].add(time.perf_counter() - t0)
        out = _hand_over(out, emit)
        out.extend(self._settle(list(self._staged.values()), emit))
        wall, cpu = time.perf_counter() - t0, time.thread_time() - c0
        n_best = self._batch_best
        tm.batch_s.add(wall)
        tm.batch_cpu_s.add(cpu)
        tm.batches += 1
        tm.batch_messages.add(n_messages)
        tm.batch_frames.add(self._batch_frames)
        tm.batch_features.add(self._batch_features)
        tm.batch_best.add(n_best)
        if self._trace is not None and wall > SLOW_BATCH_S:  # --debug-timing: what a slow poll did
            log.warning("slow batch: %s", {"at": round(time.monotonic(), 4), "wall_ms": round(wall * 1e3, 2),
                        "cpu_ms": round(cpu * 1e3, 2), "messages": n_messages, "frames": self._batch_frames,
                        "features": self._batch_features, "best": n_best,
                        **{k: round(v, 2) if isinstance(v, float) else v for k, v in self._trace.items()}})  # fmt: skip
        self._trace = None
        return out

    def _features_pending(self) -> bool:
        """Whether the staged frames complete a feature frame to compute (the batch's costly part)."""
        for st in self._staged.values():
            w = st.window
            if getattr(w.features, "n_staged", 0) or getattr(w, "_ready", None):
                return True
        return False

    def _stage_messages(self, messages: list[bytes]) -> list[dict]:
        """Decode, check and dispatch encoded messages in order, their frames
        staged (not computed); the protocol replies."""
        out: list[dict] = []
        objs: list[Any] = []
        for data in messages:  # decoding changes no state: all first, so that frames are checked together
            try:
                objs.append(P.decode_raw(data))
            except P.ProtocolError as exc:
                objs.append(exc)
        try:
            parsed = self._parse_frames(objs)
        except Exception:  # a bug (or a value no check foresaw) costs speed only: every frame parsed alone
            if self.limiter.allow((None, "parse-traceback")):
                log.exception("grouping a batch's frames failed; parsing them one by one")
            parsed = {}
        for i, obj in enumerate(objs):
            if isinstance(obj, P.ProtocolError):
                self.messages += 1
                out.extend(self._error(obj, None))
                continue
            out.extend(self._dispatch(obj, parsed.get(i)))
        return out

    def handle_message(self, obj: Any) -> list[dict]:
        """One decoded wire message (a dict) -> reports."""
        out = self._dispatch(obj)
        return out + self._settle(list(self._staged.values()))

    def _parse_frames(self, objs: list[Any]) -> dict[int, tuple[P.Hello, P.Frame]]:
        """The frames of a batch's decoded messages checked and converted
        together (``protocol.parse_frames``), those of open streams with one
        frame layout (``protocol.frame_layout_key``) at once: position in
        ``objs`` -> (the hello they were parsed against, Frame). What it
        leaves out (other forms, bad frames, a lone frame) ``_frame`` parses
        on its own, with the error it gives; a frame whose stream has another
        hello by the time it is handled is parsed again too."""
        # streams of one frame layout together: layout number -> (positions in objs, the frames, their hellos)
        groups: dict[int, tuple[list[int], list[dict], list[P.Hello]]] = {}
        streams = self.streams
        for i, obj in enumerate(objs):  # once per message: kept to a few dict look-ups
            # exact types before any ==: an array in an envelope field would make == an array
            if type(obj) is dict and type(obj.get("type")) is str and obj["type"] == "frame":
                sid = obj.get("stream")
                st = streams.get(sid) if type(sid) is str else None
                if st is not None:
                    key = st.frame_key
                    if key is None:
                        key = st.frame_key = self._layout_id(P.frame_layout_key(st.hello))
                    group = groups.get(key)
                    if group is None:
                        group = groups[key] = ([], [], [])
                    group[0].append(i)
                    group[1].append(obj)
                    group[2].append(st.hello)
        out: dict[int, tuple[P.Hello, P.Frame]] = {}
        for idx, frame_objs, hellos in groups.values():
            if len(idx) < 2:
                continue
            try:
                frames = P.parse_frames(frame_objs, hellos, L.MAX_POSITION_M)
            except Exception:  # a bug here costs nothing but speed: every frame is parsed alone
                if self.limiter.allow((None, "parse-traceback")):
                    log.exception("parsing a batch's frames together failed; parsing them one by one")
                continue
            for i, hello, fr in zip(idx, hellos, frames):
                if fr is not None:
                    out[i] = (hello, fr)
        return out

    def _layout_id(self, key: tuple) -> int:
        """The number of a ``protocol.frame_layout_key`` (one per distinct key). The table is bounded:
        when it is cleared, numbers are not reused, so streams keyed before and after only group apart."""
        n = self._layout_ids.get(key)
        if n is None:
            if len(self._layout_ids) >= 256:  # many rigs seen (streams come and go): start over
                self._layout_ids.clear()
            n = self._layout_ids[key] = self._next_layout_id
            self._next_layout_id += 1
        return n

    def _dispatch(self, obj: Any, parsed: tuple[P.Hello, P.Frame] | None = None) -> list[dict]:
        """One decoded message -> its protocol replies (and any due
        housekeeping's); its frames are staged, not yet computed.
        ``parsed``: the frame already checked and converted (``_parse_frames``)."""
        self.messages += 1
        out = self.housekeeping() if self.clock() >= self._next_housekeeping else []
        v = obj.get("v") if parsed is not None else None
        if type(v) is int and v == P.VERSION:  # not a bare ==: v may be anything a sender put there
            # a frame parse_frames took (type "frame", the id of a stream opened by a valid hello):
            # the envelope holds, but for the version, checked here; this is every frame of a batch
            sid, mtype = obj["stream"], "frame"
        else:
            sid = obj.get("stream") if isinstance(obj, dict) and isinstance(obj.get("stream"), str) else None
            mtype = None
        try:
            if mtype is None:
                mtype, sid = P.parse_envelope(obj)
            if mtype == "frame":
                if not out:
                    return self._frame(obj, sid, parsed)
                return out + self._frame(obj, sid, parsed)
            if mtype == "hello":
                return out + self._hello(obj, sid)
            if mtype == "end":
                return out + self._end(obj, sid)
            if mtype == "reload":
                self.requests.append({"action": "reload"})
                return out
            if mtype == "record_start":
                return out + self._record_start(obj, sid)
            return out + self._record_stop(sid)
        except P.ProtocolError as exc:
            if isinstance(obj, dict) and type(obj.get("type")) is str and obj["type"] == "hello" and sid is not None \
                    and sid not in self.streams \
                    and exc.code not in ("not_owner", "too_many_streams"):  # fmt: skip
                d = self._drop(
                    sid, f"its hello was rejected ({exc.code}: {L.clip(exc.message)})", hello=_fingerprint(obj)
                )
                d.code = exc.code
            return out + self._error(exc, exc.stream if exc.stream is not None else sid)
        except RecursionError:  # a deeply nested value reached a repr or a recursive check
            return out + self._error(None, sid, "bad_schema", "a value is nested too deeply")
        except np.linalg.LinAlgError as exc:  # a degenerate pose (e.g. collapsed bones) in the feature math
            return out + self._error(None, sid, "bad_value", f"degenerate pose: {exc}")
        except Exception as exc:  # a bug must cost one stream one message, not the daemon
            if self.limiter.allow((L.clip(sid), "internal-traceback")):
                log.error("stream %r: internal error\n%s", L.clip(sid), traceback.format_exc())
            return out + self._error(None, sid, "internal", f"{type(exc).__name__}: {L.clip(str(exc))}")

    def _drop(self, sid: str, reason: str, hello: Any = None) -> _Dropping:
        """Start dropping (quietly counting) the frames of the unopened stream ``sid``."""
        d = self.dropping.pop(sid, None) or _Dropping(reason)
        d.reason, d.hello = reason, hello if hello is not None else d.hello
        self.dropping[sid] = d
        while len(self.dropping) > MAX_DROPPING_STREAMS:
            self.dropping.popitem(last=False)
        return d

    def _dropped(self, sid: str, what: str) -> list[dict]:
        """A frame (or end) of a stream that is not open: one error report at
        the first, then only the count (``error_counts``, the next report)."""
        d = self.dropping.get(sid)
        if d is None:
            d = self._drop(sid, "no hello received (a sender sends its hello first, and again every second)")
        d.frames += 1
        if what == "end":
            self.dropping.pop(sid, None)
            return self._error(None, sid, "unknown_stream", f"end of a stream that never opened: {d.reason}; "
                               f"{d.frames - 1} frame(s) dropped")  # fmt: skip
        if d.frames == 1:
            return self._error(None, sid, "unknown_stream", f"frame for a stream that is not open: {d.reason}; "
                               "its frames are dropped and counted, not reported each")  # fmt: skip
        self.errors.setdefault(sid, Counter())["unknown_stream"] += 1
        return []

    def _hello(self, obj: dict, sid: str) -> list[dict]:
        session = session_of(obj, sid)
        d = self.dropping.get(sid)
        if d is not None and d.hello is not None and d.hello == _fingerprint(obj):
            # the same rejected hello again (a sender re-sends it): counted, not answered
            self.errors.setdefault(sid, Counter())[d.code] += 1
            return []
        old = self.streams.get(sid)
        if old is not None:
            check_owner(old.session, obj, sid, "hello")
            if old.hello_fp is not None and old.hello_fp == _fingerprint(obj):  # the same hello re-sent
                old.last_wall_s = self.clock()
                return []
        elif len(self.streams) >= self.max_streams:
            raise P.ProtocolError("too_many_streams", f"{len(self.streams)} streams are open (the limit; "
                                  "end one, or raise --max-streams)", sid)  # fmt: skip
        hello = P.parse_hello(obj)
        out: list[dict] = []
        if old is not None:
            if old.hello.same_stream_setup(hello):
                old.last_wall_s = self.clock()
                return []
            out.extend(self._save_recording(old))
            out.extend(self._finish(self.streams.pop(sid)))
        hello_wall = self.clock()  # the lag's origin: a stream's setup time counts (frames queue behind it)
        try:
            st = self._new_state(hello, session)
        except ValueError as exc:  # LandmarkError, FeatureError: a skeleton we cannot use
            if not isinstance(exc, TorquematchError) and type(exc) is not ValueError:
                raise
            raise P.ProtocolError("bad_skeleton", str(exc), sid) from None
        st.first_wall_s = hello_wall
        # its bytes now (an in-process caller may change its dict later and send it again)
        st.hello_fp = _fingerprint(obj)
        self.streams[sid] = st
        d = self.dropping.pop(sid, None)
        log.info("stream %r opened: %d joints, %s", sid, hello.skeleton.n_joints, hello.preset or "explicit skeleton")
        out.append({"v": P.VERSION, "type": "stream_start", "stream": sid, "joints": hello.skeleton.n_joints,
                    "rate_hz": hello.rate_hz, "index_rate_hz": float(self.feature_config.rate_hz),
                    "body_mass_kg": float(st.window.config.body_mass_kg), "height_m": hello.height_m,
                    "frames_dropped": d.frames if d is not None else 0})  # fmt: skip
        out.extend(self._check_units(st))
        return out

    def _check_units(self, st: StreamState) -> list[dict]:
        """A ``suspect_units`` warning when the announced body is not a
        person's size (a centimetre file announced as inches stands 3.7 m)."""
        lmap = getattr(st.window, "landmarks", None)
        if lmap is None:
            return []
        height = standing_height_m(st.window.skeleton, lmap)
        lo, hi = PLAUSIBLE_HEIGHT_M
        if lo <= height <= hi:
            return []
        sid = st.hello.stream
        msg = (
            f"the skeleton stands {height:.3g} m tall with length_unit_m {st.hello.length_unit_m:g}, outside "
            f"{lo:g}..{hi:g} m for a person: are the units right?"
        )
        log.warning("stream %r: suspect_units: %s", sid, msg)
        return [{"v": P.VERSION, "type": "warning", "stream": sid, "code": "suspect_units", "message": msg,
                 "height_m": float(height)}]  # fmt: skip

    def _frame(self, obj: dict, sid: str, parsed: tuple[P.Hello, P.Frame] | None = None) -> list[dict]:
        st = self.streams.get(sid)
        if st is None:
            return self._dropped(sid, "frame")
        if st.session is not None:
            check_owner(st.session, obj, sid, "frame")
        if parsed is not None and parsed[0] is st.hello:  # parsed with the batch, its pose limits checked
            fr, why = parsed[1], None
        else:
            fr = P.parse_frame(obj, st.hello)
            why = L.implausible_pose(fr.local_positions_m)
        if abs(fr.t_s) > MAX_ABS_TIME_S:  # checked before any state changes: see window.MAX_ABS_TIME_S
            raise P.ProtocolError(
                "bad_value", f"t {fr.t_s!r} s is beyond +-{MAX_ABS_TIME_S:g} s (a nanosecond clock?)", sid
            )
        if why is not None:
            raise P.ProtocolError("bad_value", why, sid)
        if st.last_seq is not None and fr.seq <= st.last_seq:
            raise P.ProtocolError("out_of_order", f"seq {fr.seq} after {st.last_seq}", sid)
        if st.last_t is not None and fr.t_s <= st.last_t:
            raise P.ProtocolError("out_of_order", f"t {fr.t_s!r} s not after {st.last_t!r} s (seq {fr.seq})", sid)
        out: list[dict] = []
        if st.last_t is not None and fr.t_s - st.last_t > self.max_gap_s:
            log.info("stream %r: %.3f s gap, restarting its window", sid, fr.t_s - st.last_t)
            out.extend(self._finish(st, final=False))
            fresh = self._new_state(st.hello)
            st.window, st.matcher, st.segments = fresh.window, fresh.matcher, st.segments + 1
            st.first_wall_s = st.first_t = None  # the lag restarts with the new segment
        try:
            st.window.stage(fr.t_s, fr.local_rotations, fr.local_positions_m, checked=True)
        except ValueError as exc:
            if not isinstance(exc, TorquematchError):
                raise
            raise P.ProtocolError("bad_value", str(exc), sid) from None
        self._staged[sid] = st
        # after the stage: a frame the window refused leaves seq and t where they were
        st.last_seq, st.last_t = fr.seq, fr.t_s
        now = st.last_wall_s = self.clock()
        if st.first_wall_s is None:  # after a gap restart
            st.first_wall_s, st.first_t = now, fr.t_s
        elif st.first_t is None:  # the first frame after the hello: lag counts from the hello's arrival
            st.first_t = fr.t_s
        # served this long after a real-time sender sent it (0 for senders faster than real time)
        st.behind_s = max(0.0, (now - st.first_wall_s) - (fr.t_s - st.first_t))
        st.max_behind_s = max(st.max_behind_s, st.behind_s)
        st.frames_in += 1
        self._batch_frames += 1
        self.timings.read_behind_s.add(st.behind_s)
        if self.debug_timing:
            st.read_at[fr.t_s] = time.monotonic()
        rec = st.recording
        if rec is not None:
            rec.times_s.append(fr.t_s)
            rec.rotations.append(fr.local_rotations)
            rec.positions_m.append(fr.local_positions_m)
            if fr.t_s - rec.times_s[0] > MAX_RECORD_S:
                out.extend(self._save_recording(st, f"longer than {MAX_RECORD_S:g} s"))
        return out

    def _end(self, obj: dict, sid: str) -> list[dict]:
        st = self.streams.get(sid)
        if st is None:
            if sid in self.dropping:
                return self._dropped(sid, "end")
            raise P.ProtocolError("unknown_stream", "end for a stream that is not open", sid)
        check_owner(st.session, obj, sid, "end")
        del self.streams[sid]
        self.closed_streams += 1
        log.info("stream %r ended after %d frames", sid, st.frames_in)
        return self._save_recording(st) + self._finish(st)

    # ------------------------------------------------------------------ teaching
    def _record_start(self, obj: dict, sid: str) -> list[dict]:
        label = P.parse_record_start(obj, sid)
        st = self.streams.get(sid)
        if st is None:
            raise P.ProtocolError(
                "unknown_stream", "record_start for a stream that is not open (send its hello first)", sid
            )
        if self.record_dir is None:
            raise P.ProtocolError("bad_record", "this daemon records nothing (start serve with --record-dir DIR)", sid)
        out = self._save_recording(st) if st.recording is not None else []  # a new take ends the previous one
        st.recording = Recording(label)
        log.info("stream %r: recording %r", sid, label)
        return out + [{"v": P.VERSION, "type": "record", "stream": sid, "state": "started", "label": label}]

    def _record_stop(self, sid: str) -> list[dict]:
        st = self.streams.get(sid)
        if st is None or st.recording is None:
            raise P.ProtocolError("bad_record", "record_stop for a stream that is not recording", sid)
        return self._save_recording(st)

    def _save_recording(self, st: StreamState, why: str = "") -> list[dict]:
        """Save ``st``'s recording (if any) as BVH and queue its addition to the index."""
        rec, st.recording = st.recording, None
        if rec is None:
            return []
        sid = st.hello.stream
        try:
            motion = recorded_motion(rec, st.hello, self.feature_config.rate_hz)
        except ValueError as exc:
            return self._error(None, sid, "bad_record", f"recording {rec.label!r} not saved: {exc}")
        from ..index.bvh import write_bvh

        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        name = _safe_name(f"{rec.label}_{sid}_{stamp}")
        self.record_dir.mkdir(parents=True, exist_ok=True)
        path = self.record_dir / f"{name}.bvh"
        k = 1
        while path.exists():
            path, k = self.record_dir / f"{name}_{k}.bvh", k + 1
        write_bvh(motion, path)
        with open(self.record_dir / "labels.csv", "a", encoding="utf-8") as fh:  # `build DIR --labels` reads it
            fh.write(f"{path.name},{rec.label}\n")
        self.requests.append({"action": "add", "path": str(path), "label": rec.label, "stream": sid})
        log.info(
            "stream %r: recording %r saved to %s (%d frames)%s",
            sid,
            rec.label,
            path,
            motion.n_frames,
            f" ({why})" if why else "",
        )
        return [{"v": P.VERSION, "type": "record", "stream": sid, "state": "saved", "label": rec.label,
                 "path": str(path), "frames": motion.n_frames, "rate_hz": motion.rate_hz,
                 "duration_s": motion.duration_s}]  # fmt: skip

    def take_requests(self) -> list[dict]:
        """The queued slow requests (reload, add a recording), oldest first; clears the queue."""
        out, self.requests = self.requests, []
        return out

    def swap_index(self, index: Any, info: dict | None = None, model: Any = None) -> list[dict]:
        """Serve ``index`` from now on: every open stream keeps its window (no
        frame is lost), its old matcher's pending final matches are reported
        and a new matcher starts on the new index. ``model``: the matcher
        model already prepared on ``index`` (stream.matcher.prepare), given to
        a MatcherFactory so that the swap does not prepare it again. Returns
        those reports and one ``index`` report (path, checksum, motions, poses)."""
        if index.config_dict != self.index.config_dict:
            raise ValueError("the new index was built with another feature configuration; restart serve to change it")
        out: list[dict] = self._settle(list(self._staged.values()))  # staged frames: on the old index
        old_streams = list(self.streams.values())
        self.index, self.feature_config = index, index.config
        self.index_info = dict(info or {})
        if model is not None and getattr(model, "index", None) is index and hasattr(self.matcher_factory, "model"):
            self.matcher_factory.model = model
        for st in old_streams:
            out.extend(self._tag(list(st.matcher.end()), st))
            st.matcher = self.matcher_factory(index, self.matcher_config, st.hello.stream)
        log.info("now serving %s", self.index_info or "a new index")
        out.append({"v": P.VERSION, "type": "index", "stream": None, **self.index_info,
                    "streams": len(old_streams)})  # fmt: skip
        return out

    def close_all(self) -> list[dict]:
        """End every open stream (shutdown): their pending final matches."""
        out: list[dict] = []
        for sid in list(self.streams):  # one failing stream must not keep others open
            st = self.streams.pop(sid)
            self.closed_streams += 1
            out.extend(self._safe_finish(st))
        return out


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-.")[:120] or "recording"


def recorded_motion(rec: Recording, hello: P.Hello, fallback_rate_hz: float) -> Any:
    """A Motion of the recorded frames on a uniform clock: the hello's rate,
    else the median input rate, else ``fallback_rate_hz``; the frames are
    resampled by capture time as the live window does. Lengths are written in
    centimetres (any unit would do: BVH readers guess it from the skeleton's
    size, and centimetres guess right)."""
    from ..index.kinematics import resample_times
    from ..index.motion import Motion

    t = np.asarray(rec.times_s, dtype=np.float64)
    if len(t) < 2:
        raise ValueError(f"{len(t)} frame(s) recorded")
    rate = hello.rate_hz or (1.0 / float(np.median(np.diff(t))) if len(t) > 2 else fallback_rate_hz)
    n = int(np.floor((t[-1] - t[0]) * rate + 1e-6)) + 1
    out_t = t[0] + np.arange(n) / rate
    rot, pos = resample_times(t, np.stack(rec.rotations), np.stack(rec.positions_m), out_t)
    return Motion(hello.skeleton, rot, pos, float(rate), up_axis=hello.up_axis, length_unit_m=0.01,
                  source_format="stream", metadata={"label": rec.label, "stream": hello.stream})  # fmt: skip


def load_daemon_index(path: str) -> Any:
    """The index at ``path`` (IndexFileError, user-facing, when it is not one)."""
    from ..index.store import load_index

    return load_index(path)


def setup_logging(level: int = logging.INFO) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    root = logging.getLogger("torquematch")
    root.handlers[:] = [handler]
    root.setLevel(level)
