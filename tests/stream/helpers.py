"""Shared pieces of the stream tests: a fake matcher, a daemon on a thread,
a report collector. Loopback only, every wait bounded."""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

import zmq

from index.features import FeatureConfig
from stream import protocol as P
from stream.daemon import Daemon, serve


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
            return [{"type": "best", "time_s": t_s, "candidates": [{"motion": "m", "label": "x", "position_s": 0.0, "distance": 1.0}]}]
        return []

    def end(self) -> list[dict]:
        if not self.frames:
            return []
        return [{"type": "match", "label": "x", "motion": "m", "distance": 1.0,
                 "start_s": self.frames[0][1], "end_s": self.frames[-1][1]}]  # fmt: skip


class DaemonThread:
    """``serve`` on a thread with ephemeral loopback ports; ``endpoints`` once ready."""

    def __init__(self, daemon: Daemon, osc_in: bool = False, vmc: bool = False, **kw: Any):
        self.daemon = daemon
        self.stop_event = threading.Event()
        self.ready = threading.Event()
        self.endpoints: dict = {}
        self.out = _Sink()
        self.error: BaseException | None = None

        def on_ready(info: dict) -> None:
            self.endpoints = info
            self.ready.set()

        def run() -> None:
            try:
                serve(daemon, zmq_in="tcp://127.0.0.1:0", pub="tcp://127.0.0.1:0", osc_in_port=0 if osc_in else None,
                      vmc_port=0 if vmc else None, out=self.out, stop_event=self.stop_event, install_signals=False,
                      on_ready=on_ready, **kw)  # fmt: skip
            except BaseException as exc:  # surfaced by start()/stop()
                self.error = exc
                self.ready.set()

        self.thread = threading.Thread(target=run, daemon=True)

    def __enter__(self) -> "DaemonThread":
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


class Collector:
    """SUB socket on a thread, collecting every report."""

    def __init__(self, address: str):
        self.reports: list[dict] = []
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self.ctx = zmq.Context.instance()
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.RCVHWM, 1000000)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.connect(address)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if self.sub.poll(50):
                _topic, payload = self.sub.recv_multipart()
                with self.lock:
                    self.reports.append(P.decode_raw(payload))

    def wait_for(self, pred, timeout: float = 30.0) -> list[dict]:
        """Reports so far once ``pred(report)`` held for one of them (AssertionError after timeout)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if any(pred(r) for r in self.reports):
                    return list(self.reports)
            time.sleep(0.02)
        raise AssertionError(f"no such report within {timeout} s; got {len(self.reports)} reports")

    def wait_subscribed(self, push_probe, timeout: float = 10.0) -> None:
        """PUB drops messages until the subscription is through: probe with
        ``push_probe()`` (a message causing an error report) until one arrives."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            push_probe()
            time.sleep(0.05)
            with self.lock:
                if self.reports:
                    return
        raise AssertionError("subscription not established")

    def close(self) -> None:
        self._stop.set()
        self.thread.join(5)
        self.sub.close(0)
