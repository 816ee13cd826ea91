#!/usr/bin/env python
"""Soak: ``torquematch serve`` in its own process with N real-time streams
(HDM05 actor dg's clips looped at 120 Hz, each stream owned by a session)
for a while; RSS of the daemon sampled every few seconds, detection latency
from the ``best`` reports, frames lost from each stream's ``stream_end``.

    .venv/bin/python tools/soak.py [--streams 8] [--seconds 600] [--index DB]

Latency of a report: its arrival at the subscriber minus the wall time its
``stream_time_s`` was sent (senders send frame t at start + t), so it is the
queueing and processing delay, not the feature filter's lag. The index
defaults to HDM05 bd + bk (../shared/data, else the sample), built if needed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zmq

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tools.machine import machine  # noqa: E402
from torquematch.index.io import load_motion  # noqa: E402
from torquematch.stream import protocol as P  # noqa: E402
from torquematch.stream.ownership import new_session, with_session  # noqa: E402
from torquematch.stream.replay import stream_messages  # noqa: E402


def data_dir() -> Path:
    shared = Path(os.environ.get("TORQUEMATCH_SHARED_DATA", REPO.parent / "shared" / "data")) / "hdm05"
    return shared if shared.is_dir() else REPO / "data" / "sample" / "hdm05"


def ensure_bd_bk(work: Path) -> Path:
    from torquematch.stream.demo import ensure_index

    folder = data_dir()
    out = work / f"soak_bd_bk_{folder.parent.name}.tqm"
    ensure_index(out, sorted(p for p in folder.glob("HDM_b[dk]_*.amc")), out=sys.stderr)
    return out


def start_daemon(index: Path, extra: list[str]) -> tuple[subprocess.Popen, dict]:
    cmd = [sys.executable, "-m", "torquematch.stream.cli", "serve", "--index", str(index), "--zmq-in", "tcp://127.0.0.1:0",
           "--pub", "tcp://127.0.0.1:0", "--jsonl", "--quiet", *extra]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith("{"):
            ready = json.loads(line)
            if ready.get("type") == "ready":
                threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()  # keep stdout drained
                threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()
                return proc, ready
    proc.kill()
    raise SystemExit(f"serve printed no ready line: {proc.stderr.read()[-2000:]}")


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


class Sender(threading.Thread):
    """One real-time stream: ``clips`` looped, frame t sent at start + t."""

    def __init__(self, address: str, stream: str, clips: list, seconds: float, stop: threading.Event):
        super().__init__(daemon=True)
        self.address, self.stream, self.clips, self.seconds, self.stop = address, stream, clips, seconds, stop
        self.session = new_session()
        self.sent_frames = 0
        self.start_wall: float | None = None

    def run(self) -> None:
        sock = zmq.Context.instance().socket(zmq.PUSH)
        sock.setsockopt(zmq.LINGER, -1)
        sock.connect(self.address)
        msgs = [m for m in stream_messages(self.clips, self.stream) if m["type"] == "frame"]
        hello = next(iter(stream_messages(self.clips[:1], self.stream)))
        period_t = msgs[-1]["t"] + 1 / 120.0
        self.start_wall = time.monotonic()
        sock.send(P.encode(with_session(hello, self.session)))
        seq, loop = 0, 0
        while not self.stop.is_set():
            for m in msgs:
                t = m["t"] + loop * period_t
                if t > self.seconds:
                    break
                delay = self.start_wall + t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                seq += 1
                sock.send(P.encode(with_session({**m, "seq": seq, "t": t}, self.session)))
                self.sent_frames += 1
            else:
                loop += 1
                continue
            break
        sock.send(P.encode(with_session(P.end_message(self.stream), self.session)))
        sock.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--streams", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--index", type=Path, default=None)
    ap.add_argument("--sample-every", type=float, default=5.0)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()))
    args = ap.parse_args()
    print(machine(), flush=True)
    index = args.index or ensure_bd_bk(args.work)
    folder = data_dir()
    clips = [load_motion(p) for p in sorted(folder.glob("HDM_dg_*.amc"))]
    proc, ready = start_daemon(index, ["--no-vmc"])
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.RCVHWM, 0)
    for topic in (b"best", b"match", b"stream_end", b"health", b"error"):
        sub.setsockopt(zmq.SUBSCRIBE, topic)
    sub.connect(ready["pub"])
    time.sleep(1.0)  # let the subscription through (a tool, not a test)
    stop = threading.Event()
    senders = [Sender(ready["zmq_in"], f"soak{i}", clips, args.seconds, stop) for i in range(args.streams)]
    rss = [(0.0, rss_mb(proc.pid))]
    t_start = time.monotonic()
    for s in senders:
        s.start()
    latencies: list[float] = []
    ends: dict[str, dict] = {}
    errors: dict[str, int] = {}
    next_sample = t_start + args.sample_every
    by_stream = {s.stream: s for s in senders}
    deadline = t_start + args.seconds + 120  # then give up waiting for the ends
    while len(ends) < len(senders) and time.monotonic() < deadline:
        if sub.poll(100):
            topic, payload = sub.recv_multipart()
            now = time.monotonic()
            rep = P.decode_raw(payload)
            s = by_stream.get(rep.get("stream"))
            if rep["type"] in ("best", "match") and s is not None and rep.get("stream_time_s") is not None:
                latencies.append(now - (s.start_wall + rep["stream_time_s"]))
                if os.environ.get("SOAK_DEBUG") and len(latencies) < 40:
                    print(rep["type"], rep["stream"], round(now - s.start_wall, 3), rep["stream_time_s"], flush=True)
            elif rep["type"] == "stream_end" and s is not None:
                ends[rep["stream"]] = rep
            elif rep["type"] == "error":
                errors[rep["code"]] = errors.get(rep["code"], 0) + 1
        if time.monotonic() >= next_sample:
            if proc.poll() is not None:
                break
            rss.append((time.monotonic() - t_start, rss_mb(proc.pid)))
            next_sample += args.sample_every
    alive = proc.poll() is None
    if alive:
        proc.terminate()
        proc.wait(30)
    lat = np.array(latencies) if latencies else np.zeros(1)
    sent = sum(s.sent_frames for s in senders)
    got = sum(e["frames_in"] for e in ends.values())
    after30 = [(t, r) for t, r in rss if t >= 30.0]
    slope = (
        np.polyfit([t for t, _ in after30], [r for _, r in after30], 1)[0] * 60 if len(after30) >= 3 else float("nan")
    )
    print(
        json.dumps(
            {
                "streams": args.streams,
                "seconds": args.seconds,
                "frames_sent": sent,
                "frames_in": got,
                "frames_lost": sent - got,
                "stream_ends": len(ends),
                "daemon_alive_at_end": alive,
                "exit_code": proc.returncode,
                "errors": errors,
                "rss_mb_start": round(rss[0][1], 1),
                "rss_mb_end": round(rss[-1][1], 1),
                "rss_mb_max": round(max(r for _, r in rss), 1),
                "rss_mb_per_min_after_30s": round(float(slope), 2),
                "reports_timed": len(latencies),
                "latency_s_p50": round(float(np.percentile(lat, 50)), 3),
                "latency_s_p99": round(float(np.percentile(lat, 99)), 3),
                "max_behind_s": max((e.get("max_behind_s", 0.0) for e in ends.values()), default=None),
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
