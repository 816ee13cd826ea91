"""A daemon on a background thread, a report collector, and the scoring of
final matches against the clips that were replayed: what the demo, the
end-to-end tests and the tools share.

Scoring: for each replayed clip, the final ``match`` event whose interval
overlaps the clip's interval on the stream clock the most is the clip's
recognition (none: not recognized). Its delay is ``stream_time_s`` of the
event (the capture time of the stream's newest frame when it was reported)
minus the clip's last frame time: how long after the clip ended, in capture
time, the final answer came (negative: before the clip ended).
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import protocol as P
from .replay import Segment


@dataclass
class ClipResult:
    path: str
    truth: str | None
    recognized: str | None
    distance: float | None
    delay_s: float | None
    motion: str | None = None

    @property
    def correct(self) -> bool:
        return self.truth is not None and self.truth == self.recognized


def score(segments: Sequence[Segment], matches: Sequence[dict], frame_s: float) -> list[ClipResult]:
    """Per clip, the final match overlapping it most (see the module doc).

    ``frame_s`` is the index's frame period: a match from frame a to frame b
    covers [start_s, end_s + frame_s)."""
    out = []
    for seg in segments:
        lo, hi = seg.start_s, seg.end_s + frame_s
        best, best_ov = None, 0.0
        for m in matches:
            ov = min(hi, m["end_s"] + frame_s) - max(lo, m["start_s"])
            if ov > best_ov:
                best, best_ov = m, ov
        if best is None:
            out.append(ClipResult(seg.path, seg.label, None, None, None))
        else:
            t = best.get("stream_time_s")
            out.append(ClipResult(seg.path, seg.label, best.get("label"), float(best["distance"]),
                                  None if t is None else float(t) - seg.end_s, best.get("motion")))  # fmt: skip
    return out


def confusion(results: Sequence[ClipResult]) -> dict[tuple[str, str], int]:
    return dict(Counter((r.truth or "?", r.recognized or "(none)") for r in results))


def format_results(results: Sequence[ClipResult]) -> str:
    lines = [f"{'clip':44s} {'true label':30s} {'recognized':30s} {'distance':>8s} {'delay':>8s}"]
    for r in results:
        mark = "ok" if r.correct else "--"
        dist = f"{r.distance:8.3f}" if r.distance is not None else f"{'-':>8s}"
        delay = f"{r.delay_s:+7.2f}s" if r.delay_s is not None else f"{'-':>8s}"
        clip, truth, recognized = Path(r.path).stem[:44], str(r.truth)[:30], str(r.recognized)[:30]
        lines.append(f"{clip:44s} {truth:30s} {recognized:30s} {dist} {delay} {mark}")
    n_ok = sum(r.correct for r in results)
    delays = sorted(r.delay_s for r in results if r.delay_s is not None and r.correct)
    lines.append(f"accuracy: {n_ok}/{len(results)} = {100.0 * n_ok / max(1, len(results)):.0f} %")
    if delays:
        lines.append(f"detection delay (clip end to final event, capture time, recognized clips): "
                     f"median {delays[len(delays) // 2]:+.2f} s, max {delays[-1]:+.2f} s")  # fmt: skip
    return "\n".join(lines)


class _Discard:
    """A text sink for the daemon's ready line when nobody reads it."""

    def write(self, s: str) -> None:
        pass

    def flush(self) -> None:
        pass


class BackgroundDaemon:
    """``server.serve`` on a thread, loopback ephemeral ports (``endpoints``).

    ``vmc`` / ``osc_in`` open those inputs too; ``out`` receives what serve
    prints (the ready line, JSON lines), discarded by default."""

    def __init__(self, daemon: Any, vmc: bool = False, vmc_idle_s: float = 1.0, osc_in: bool = False,
                 out: Any = None, **kw: Any):  # fmt: skip
        from .server import serve

        self.stop_event = threading.Event()
        self.ready = threading.Event()
        self.endpoints: dict = {}
        self.error: BaseException | None = None
        self.out = out if out is not None else _Discard()

        def on_ready(info: dict) -> None:
            self.endpoints = info
            self.ready.set()

        def run() -> None:
            try:
                args = {"zmq_in": "tcp://127.0.0.1:0", "pub": "tcp://127.0.0.1:0", **kw}  # kw may name fixed ones
                serve(daemon, vmc_port=0 if vmc else None, osc_in_port=0 if osc_in else None, vmc_idle_s=vmc_idle_s,
                      out=self.out, stop_event=self.stop_event, install_signals=False, on_ready=on_ready,
                      **args)  # fmt: skip
            except BaseException as exc:  # surfaced by start()
                self.error = exc
                self.ready.set()

        self.thread = threading.Thread(target=run, name="torquematch-daemon", daemon=True)

    def start(self, timeout: float = 60.0) -> BackgroundDaemon:
        self.thread.start()
        if not self.ready.wait(timeout):
            raise TimeoutError("daemon not ready")
        if self.error:
            raise self.error
        return self

    def stop(self, timeout: float = 30.0) -> None:
        self.stop_event.set()
        self.thread.join(timeout)


class ReportCollector:
    """SUB on a thread; ``wait(pred, timeout)`` until a report satisfies pred."""

    def __init__(self, address: str):
        import zmq

        self.reports: list[dict] = []
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self.sub = zmq.Context.instance().socket(zmq.SUB)
        self.sub.setsockopt(zmq.RCVHWM, 1000000)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.connect(address)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if self.sub.poll(50):
                _t, payload = self.sub.recv_multipart()
                rep = P.decode_raw(payload)
                with self.lock:
                    self.reports.append(rep)

    def wait(self, pred: Any, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if any(pred(r) for r in self.reports):
                    return True
            time.sleep(0.02)
        return False

    def subscribe_handshake(self, zmq_in: str, timeout: float = 10.0) -> None:
        """PUB drops what is sent before the subscription arrives: send a
        probe (rejected as bad_msgpack) until its error report comes back."""
        import zmq

        push = zmq.Context.instance().socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 0)
        push.connect(zmq_in)
        try:
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                push.send(b"\xc1probe")
                if self.wait(lambda r: r.get("type") == "error" and r.get("stream") is None, 0.1):
                    return
            raise TimeoutError("no reports from the daemon")
        finally:
            push.close()

    def close(self) -> None:
        self._stop.set()
        self.thread.join(5)
        self.sub.close(0)
