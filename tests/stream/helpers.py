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


def sample_t30_index(sample_dir, pattern: str = "HDM_b[dk]_*.amc"):
    """An in-memory T30 index of the shipped HDM05 sample's clips matching
    ``pattern`` (default: actors bd and bk)."""
    from torquematch.index.features import batch_features
    from torquematch.index.io import load_motion
    from torquematch.index.store import TorqueIndex

    cfg = FeatureConfig(feature_set="T30")
    feats, motions = [], []
    for p in sorted((sample_dir / "hdm05").glob(pattern)):
        mo = load_motion(p)
        feats.append(batch_features(mo, cfg))
        meta = mo.metadata
        motions.append(
            dict(name=p.stem, label=meta["label"], actor=meta["actor"], source=str(p), n_frames=len(feats[-1]))
        )
        motions[-1]["rate_hz"] = cfg.rate_hz
    return TorqueIndex.from_features(feats, motions, cfg)


def collect_vmc(send, timeout_s: float = 15.0, **receiver_kw) -> list[dict]:
    """Start a VMC receiver on a free loopback port, call ``send(port)``, and
    return the messages it forwarded until its stream's ``end`` (or timeout)."""
    import threading

    from torquematch.stream.vmc import VmcReceiver

    got: list[dict] = []
    lock = threading.Lock()

    def forward(msgs):
        with lock:
            got.extend(msgs)

    rx = VmcReceiver(0, forward, **receiver_kw).start()
    try:
        send(rx.port)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with lock:
                if got and got[-1]["type"] == "end":
                    break
            time.sleep(0.05)
    finally:
        rx.stop()
    return got
