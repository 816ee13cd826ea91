"""Shared pieces of the stream tests: a fake matcher, a daemon on a thread,
a report collector. Loopback only, every wait bounded."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from torquematch.index.features import FeatureConfig
from torquematch.stream.daemon import Daemon
from torquematch.stream.harness import BackgroundDaemon, ReportCollector


@dataclass
class FakeIndex:
    config: Any = field(default_factory=FeatureConfig)
    motions: list = field(default_factory=list)
    n_poses: int = 0


class FakeMatcher:
    """The StreamMatcher interface: a best report every 10 frames, one match at the end."""

    def __init__(self, index: Any, config: Any, stream: str):
        self.frames: list[tuple[int, float]] = []

    def push(self, frame_index: int, t_s: float, features) -> list[dict]:
        self.frames.append((frame_index, t_s))
        if frame_index % 10 == 0:
            return [
                {
                    "type": "best",
                    "time_s": t_s,
                    "candidates": [{"motion": "m", "label": "x", "position_s": 0.0, "distance": 1.0}],
                }
            ]
        return []

    def end(self) -> list[dict]:
        if not self.frames:
            return []
        return [{"type": "match", "label": "x", "motion": "m", "distance": 1.0,
                 "start_s": self.frames[0][1], "end_s": self.frames[-1][1]}]  # fmt: skip


class DaemonThread(BackgroundDaemon):
    """The harness's background daemon as a context manager whose start and stop
    fail the test (bounded waits); what serve prints lands in ``out.lines``."""

    def __init__(self, daemon: Daemon, osc_in: bool = False, vmc: bool = False, **kw: Any):
        kw.setdefault("vmc_idle_s", 2.0)  # serve's own default
        super().__init__(daemon, vmc=vmc, osc_in=osc_in, out=kw.pop("out", None) or _Sink(), **kw)

    def __enter__(self) -> DaemonThread:
        self.thread.start()
        assert self.ready.wait(30), "daemon not ready within 30 s"
        if self.error:
            raise self.error
        return self

    def stop(self) -> None:
        self.stop_event.set()
        self.thread.join(20)
        assert not self.thread.is_alive(), "daemon did not stop within 20 s"
        if self.error:
            raise self.error

    def __exit__(self, *exc: Any) -> None:
        if self.thread.is_alive():
            self.stop()


class _Sink:
    def __init__(self):
        self.lines: list[str] = []

    def write(self, s: str) -> None:
        self.lines.append(s)

    def flush(self) -> None:
        pass


class Collector(ReportCollector):
    """The harness's SUB collector, with waits that fail a test when they time out."""

    def wait_for(self, pred, timeout: float = 30.0) -> list[dict]:
        """Reports so far once ``pred(report)`` held for one of them (AssertionError after timeout)."""
        if not self.wait(pred, timeout):
            raise AssertionError(f"no such report within {timeout} s; got {len(self.reports)} reports")
        with self.lock:
            return list(self.reports)

    def wait_subscribed(self, push_probe, timeout: float = 10.0) -> None:
        """PUB drops messages until the subscription is through: probe with
        ``push_probe()`` (a message causing an error report) until one arrives."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            push_probe()
            if self.wait(lambda r: True, 0.05):
                return
        raise AssertionError("subscription not established")
