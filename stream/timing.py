"""Where the daemon's time goes, cheaply: histograms of the poll loop's work
for the ``health`` report (``timing``) and for latency benchmarks.

A ``Histogram`` keeps counts in fixed log-spaced buckets (a quarter octave
apart, 1 us .. ~1 min), so adding a value is a bisect and the summary's
quantiles are within 19 % of the true ones (a bucket's upper edge, capped at
the largest value seen). ``Timings`` holds the daemon's: per poll batch its
size in messages and frames, its wall time and the phases of it (decoding and
staging, the feature computation, the batched kNN, the matchers), the feature
frames and ``best`` reports it made, how far behind real time each frame was
when the daemon read it, and (``GcTimer``, process-wide, installed by the
server) the garbage collector's pauses.
"""

from __future__ import annotations

import bisect
import gc
import math
import time
from typing import Any

#: bucket upper edges, s: 2^(k/4) us for k = 0 .. 103 (1 us .. ~60 s), then +inf
_EDGES = [1e-6 * 2 ** (k / 4) for k in range(104)]


class Histogram:
    """Counts of non-negative values in log-spaced buckets; ``summary()``
    gives n, mean, p50, p90, p99 and max (``scale`` multiplies them: 1e3 for
    seconds shown as ms)."""

    __slots__ = ("counts", "n", "total", "max")

    def __init__(self) -> None:
        self.counts = [0] * (len(_EDGES) + 1)
        self.n = 0
        self.total = 0.0
        self.max = 0.0

    def add(self, x: float) -> None:
        x = float(x)
        if not math.isfinite(x) or x < 0:
            return
        self.counts[bisect.bisect_left(_EDGES, x)] += 1
        self.n += 1
        self.total += x
        if x > self.max:
            self.max = x

    def quantile(self, q: float) -> float:
        """The upper edge of the bucket holding quantile ``q`` (0..1), at most the max; nan when empty."""
        if not self.n:
            return float("nan")
        rank = q * self.n
        seen = 0
        for i, c in enumerate(self.counts):
            seen += c
            if c and seen >= rank:
                return min(_EDGES[i] if i < len(_EDGES) else self.max, self.max)
        return self.max

    def summary(self, scale: float = 1.0, digits: int = 3) -> dict:
        if not self.n:
            return {"n": 0}
        r = lambda x: round(x * scale, digits)  # noqa: E731
        return {"n": self.n, "mean": r(self.total / self.n), "p50": r(self.quantile(0.5)),
                "p90": r(self.quantile(0.9)), "p99": r(self.quantile(0.99)), "max": r(self.max)}  # fmt: skip


class Timings:
    """The daemon's work per poll batch (``Daemon.handle_batch``), for the
    ``timing`` field of the health report. Times in seconds, shown in ms."""

    PHASES = ("decode", "features", "knn", "match")

    def __init__(self) -> None:
        self.batch_s = Histogram()  # one handle_batch, wall
        self.batch_cpu_s = Histogram()  # its CPU time (thread): wall much above it means the core was taken
        self.phase_s = {p: Histogram() for p in self.PHASES}
        self.stream_match_s = Histogram()  # one stream's matcher work within a batch
        self.batch_messages = Histogram()
        self.batch_frames = Histogram()  # input frames staged
        self.batch_features = Histogram()  # feature frames computed
        self.batch_best = Histogram()  # best reports made (every report_every frames per stream)
        self.read_behind_s = Histogram()  # a real-time sender's frame: how late the daemon read it
        self.batches = 0

    def summary(self) -> dict:
        ms = lambda h: h.summary(1e3)  # noqa: E731
        return {
            "batches": self.batches,
            "batch_ms": ms(self.batch_s),
            "batch_cpu_ms": ms(self.batch_cpu_s),
            **{f"{p}_ms": ms(h) for p, h in self.phase_s.items()},
            "stream_match_ms": ms(self.stream_match_s),
            "batch_messages": self.batch_messages.summary(digits=1),
            "batch_frames": self.batch_frames.summary(digits=1),
            "batch_features": self.batch_features.summary(digits=1),
            "batch_best": self.batch_best.summary(digits=1),
            "read_behind_ms": ms(self.read_behind_s),
        }


class GcTimer:
    """Pauses of the garbage collector (``gc.callbacks``), per generation;
    process-wide: ``install()`` once (the server does), ``uninstall()`` at the end."""

    def __init__(self, clock: Any = time.perf_counter) -> None:
        self.clock = clock
        self.pause_s = {g: Histogram() for g in range(3)}
        self._t0: float | None = None
        self._installed = False

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = self.clock()
        elif self._t0 is not None:
            gen = int(info.get("generation", 2))
            self.pause_s[min(max(gen, 0), 2)].add(self.clock() - self._t0)
            self._t0 = None

    def install(self) -> GcTimer:
        if not self._installed:
            gc.callbacks.append(self._callback)
            self._installed = True
        return self

    def uninstall(self) -> None:
        if self._installed:
            gc.callbacks.remove(self._callback)
            self._installed = False

    def summary(self) -> dict:
        return {f"gen{g}_ms": h.summary(1e3) for g, h in self.pause_s.items()}
