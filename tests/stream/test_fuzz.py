"""A bounded fuzz (issue 11, item 9): thousands of hostile messages per
transport while a legitimate, owned stream is replayed. The daemon must stay
up, answer every bad message with a clear code (never ``internal``), keep its
bookkeeping and memory bounded, and give the legitimate stream exactly the
final matches it gets alone. The long fuzzer and the soak are
tools/fuzz_daemon.py and tools/soak.py (figures in docs/streaming.md)."""

from __future__ import annotations

import hashlib
import os
import socket
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from torquematch.index.io import load_motion
from torquematch.stream import fuzz
from torquematch.stream import limits as L
from torquematch.stream import protocol as P
from torquematch.stream.daemon import Daemon, load_daemon_index
from torquematch.stream.demo import ensure_index
from torquematch.stream.harness import BackgroundDaemon, ReportCollector
from torquematch.stream.ownership import with_session
from torquematch.stream.replay import stream_messages

REPO = Path(__file__).resolve().parents[2]
N_MESSAGES = 3000  # per transport


@pytest.fixture(scope="module")
def setup(request, sample_dir):
    h = sample_dir / "hdm05"
    train = sorted(h.glob("HDM_b[dk]_*.amc"))
    key = hashlib.sha256()
    for src in sorted((REPO / "index").glob("*.py")):
        key.update(src.read_bytes())
    cache = Path(request.config.cache.mkdir("torquematch_fuzz"))
    path = cache / f"sample_{key.hexdigest()[:16]}.tqm"
    ensure_index(path, train, out=open(os.devnull, "w"))
    index = load_daemon_index(str(path))
    clips = [load_motion(p) for p in sorted(h.glob("HDM_dg_*.amc"))]
    legit = [with_session(m, "owner-token") for m in stream_messages(clips, "legit")]
    return index, legit


def _matches(reports: list[dict]) -> list[tuple]:
    return [
        (r["label"], r["start_frame"], r["end_frame"])
        for r in reports
        if r["type"] == "match" and r.get("stream") == "legit"
    ]


def _alone(index, legit: list[dict]) -> list[tuple]:
    d = Daemon(index)
    ref = _matches([r for m in legit for r in d.handle_message(m)])
    assert len(ref) >= 3
    return ref


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def test_in_process_fuzz_keeps_the_owned_stream_intact(setup):
    index, legit = setup
    ref = _alone(index, legit)
    rng = np.random.default_rng(11)
    hostile = list(fuzz.zmq_messages(rng, N_MESSAGES, legit[0], legit[1], victim="legit"))
    d = Daemon(index)
    reports: list[dict] = []
    per = len(hostile) // len(legit) + 1
    it = iter(hostile)
    for m in legit:
        reports += d.handle_bytes(P.encode(m))
        for _ in range(per):
            b = next(it, None)
            if b is not None:
                reports += d.handle_bytes(b)
    assert _matches(reports) == ref
    assert not [r for r in reports if r.get("code") == "internal"]
    assert sum(d.error_totals.values()) >= N_MESSAGES * 0.8  # almost every hostile message is refused ...
    assert d.error_totals["not_owner"] > 100  # ... including the ones aimed at the owned stream
    assert len(d.streams) <= d.max_streams and len(d.errors) <= L.MAX_TRACKED_IDS
    assert all(len(P.encode(r)) < 20_000 for r in reports)  # nothing huge is echoed


@pytest.mark.slow
def test_loopback_fuzz_on_every_transport(setup):
    index, legit = setup
    ref = _alone(index, legit)
    rng = np.random.default_rng(12)
    zmq_hostile = list(fuzz.zmq_messages(rng, N_MESSAGES, legit[0], legit[1], victim="legit"))
    osc_hostile = list(fuzz.osc_packets(rng, N_MESSAGES))
    bones = [(n, [0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 1.0]) for n in ("Hips", "Spine", "Head", "LeftUpperArm", "LeftLowerArm",
             "LeftHand", "RightUpperArm", "RightLowerArm", "RightHand", "LeftUpperLeg", "LeftLowerLeg", "LeftFoot",
             "RightUpperLeg", "RightLowerLeg", "RightFoot")]  # fmt: skip
    vmc_hostile = list(fuzz.vmc_packets(rng, N_MESSAGES, bones))
    daemon = Daemon(index)
    srv = BackgroundDaemon(daemon, vmc=True, osc_in=True).start()
    col = ReportCollector(srv.endpoints["pub"])
    try:
        col.subscribe_handshake(srv.endpoints["zmq_in"])
        rss0 = _rss_mb()
        push = zmq.Context.instance().socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, -1)
        push.connect(srv.endpoints["zmq_in"])
        good = zmq.Context.instance().socket(zmq.PUSH)  # the legitimate client, at the same time
        good.setsockopt(zmq.LINGER, -1)
        good.connect(srv.endpoints["zmq_in"])
        good.send(P.encode(legit[0]))  # open before the fuzz fills the open-stream cap (see docs/streaming.md)
        per = len(legit) / N_MESSAGES
        sent = 1
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        osc_addr = ("127.0.0.1", int(srv.endpoints["osc_in"].rsplit(":", 1)[1]))
        vmc_addr = ("127.0.0.1", int(srv.endpoints["vmc"].rsplit(":", 1)[1]))
        for i in range(N_MESSAGES):
            push.send(zmq_hostile[i])
            while sent < min(len(legit), int((i + 1) * per)):
                good.send(P.encode(legit[sent]))
                sent += 1
            udp.sendto(osc_hostile[i], osc_addr)
            udp.sendto(vmc_hostile[i], vmc_addr)
            if i % 200 == 0:
                time.sleep(0.01)  # let the UDP receivers keep up a little (drops are allowed, not required)
        for m in legit[sent:]:
            good.send(P.encode(m))
        push.close()
        good.close()
        udp.close()
        assert col.wait(lambda r: r.get("type") == "stream_end" and r.get("stream") == "legit", 120), "no stream_end"
        with col.lock:
            got = _matches(col.reports)
        rss1 = _rss_mb()
        assert srv.thread.is_alive() and srv.error is None
        with col.lock:
            mine = [r for r in col.reports if r.get("stream") == "legit"]
        assert got == ref, [
            (r["type"], r.get("code"), r.get("message", "")[:80], r.get("frames_in"))
            for r in mine
            if r["type"] != "best"
        ][:20]
        with col.lock:
            internal = [r for r in col.reports if r.get("code") == "internal"]
        assert not internal, internal[:3]
        assert rss1 - rss0 < 400, f"RSS grew {rss1 - rss0:.0f} MB"
        assert len(daemon.streams) <= daemon.max_streams and len(daemon.errors) <= L.MAX_TRACKED_IDS
    finally:
        col.close()
        srv.stop()
    assert not srv.thread.is_alive()
