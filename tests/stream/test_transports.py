"""Transports: OSC in (replay --osc) and OSC out, JSON lines, address parsing."""

from __future__ import annotations

import json
import socket
import threading
import time

import pytest
from pythonosc.osc_packet import OscPacket

from tests.stream.helpers import Collector, DaemonThread, FakeIndex, FakeMatcher
from torquematch.index.io import load_motion
from torquematch.stream import protocol as P
from torquematch.stream import transports as T
from torquematch.stream.daemon import Daemon
from torquematch.stream.replay import replay


def test_parse_host_port():
    assert T.parse_host_port("10.1.2.3:9000") == ("10.1.2.3", 9000)
    assert T.parse_host_port(":9000") == ("127.0.0.1", 9000)
    with pytest.raises(T.TransportError):
        T.parse_host_port("localhost:http")


def test_osc_messages_translate_and_bad_ones_stay_rejectable():
    (m,) = T.osc_to_messages("/torquematch/frame", ["s", 3, 0.5, 1.0, 2.0])
    assert m["type"] == "frame" and m["seq"] == 3 and list(m["channels"]) == [1.0, 2.0]
    (q,) = T.osc_to_messages("/torquematch/frame_q", ["s", 3, 0.5, 0, 1, 2, 0, 0, 0, 1])
    assert list(q["root_pos"]) == [0, 1, 2] and list(q["rotations"]) == [0, 0, 0, 1]
    assert T.osc_to_messages("/other/thing", [1]) is None
    d = Daemon(FakeIndex(), matcher_factory=FakeMatcher)
    (bad,) = T.osc_to_messages("/torquematch/fram", ["s"])
    assert d.handle_message(bad)[0]["code"] == "unknown_type"
    (nohello,) = T.osc_to_messages("/torquematch/hello", ["s", b"\xc1\xc1"])
    assert d.handle_message(nohello)[0]["code"] == "bad_schema"
    assert T.report_json({"a": float("inf"), "b": [1.5]}) == '{"a":null,"b":[1.5]}'


def test_osc_in_and_osc_out_and_jsonl(sample_dir):
    clip = load_motion(sample_dir / "hdm05" / "HDM_dg_hopBothLegs1hops_026_120.amc")
    out_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    out_sock.bind(("127.0.0.1", 0))
    out_sock.settimeout(0.1)
    osc_got: list[tuple[str, list]] = []
    stop = threading.Event()

    def recv():
        while not stop.is_set():
            try:
                data, _ = out_sock.recvfrom(65536)
            except TimeoutError:
                continue
            osc_got.extend((m.message.address, list(m.message.params)) for m in OscPacket(data).messages)

    th = threading.Thread(target=recv, daemon=True)
    th.start()
    d = Daemon(FakeIndex(), matcher_factory=FakeMatcher)
    try:
        with DaemonThread(d, osc_in=True, osc_out=f"127.0.0.1:{out_sock.getsockname()[1]}", jsonl=True) as srv:
            col = Collector(srv.endpoints["pub"])
            port = int(srv.endpoints["osc_in"].rsplit(":", 1)[1])
            replay(motions=[clip], to=None, osc=f"127.0.0.1:{port}", speed=8.0, stream="osc1")
            reps = col.wait_for(lambda r: r.get("type") == "stream_end", timeout=20)
            col.close()
            deadline = time.monotonic() + 5
            while not any(a == "/torquematch/match" for a, _ in osc_got) and time.monotonic() < deadline:
                time.sleep(0.05)
    finally:
        stop.set()
        th.join(2)
        out_sock.close()
    end = next(r for r in reps if r["type"] == "stream_end")
    assert end["stream"] == "osc1" and end["errors"] == 0 and end["frames_in"] >= clip.n_frames - 2
    best = [p for a, p in osc_got if a == "/torquematch/best"]
    match = [p for a, p in osc_got if a == "/torquematch/match"]
    assert best and best[0][0] == "osc1" and best[0][2:4] == ["x", "m"]  # stream, time, label, motion, ...
    assert match and match[0][:3] == ["osc1", "x", "m"] and len(match[0]) == 6
    lines = [json.loads(s) for s in "".join(srv.out.lines).splitlines()]
    assert lines[0]["type"] == "ready" and lines[0]["osc_in"].startswith("udp://127.0.0.1:")
    assert {"best", "match", "stream_start", "stream_end"} <= {x["type"] for x in lines}


def test_osc_control_messages_translate():
    (start,) = T.osc_to_messages("/torquematch/record/start", ["cam", "jump"])
    assert start == P.record_start_message("cam", "jump")
    (stop,) = T.osc_to_messages("/torquematch/record/stop", ["cam"])
    assert stop == P.record_stop_message("cam")
    assert T.osc_to_messages("/torquematch/reload", []) == [P.reload_message()]
    d = Daemon(FakeIndex(), matcher_factory=FakeMatcher)
    (nolabel,) = T.osc_to_messages("/torquematch/record/start", ["cam"])
    assert d.handle_message(nolabel)[0]["code"] == "bad_schema"
