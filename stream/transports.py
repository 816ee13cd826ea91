"""Thin transports: ZeroMQ in/out, OSC over UDP in/out, JSON lines.

ZeroMQ: the daemon binds a PULL socket (clients PUSH one wire message per
ZeroMQ message, ``stream.protocol`` msgpack) and a PUB socket; every report is
published as two frames ``[topic, msgpack report]`` with topic the report type
(``b"best"``, ``b"match"``, ``b"error"``, ``b"stream_start"``,
``b"stream_end"``, ``b"features"``), so a subscriber can filter by prefix.

OSC in (UDP, ``--osc-in PORT``), address scheme:

* ``/torquematch/hello  s:stream  b:msgpack hello | s:JSON hello`` (the full
  v1 hello map; its "stream" field may be omitted)
* ``/torquematch/frame  s:stream  i:seq  f|d:t  f...`` channel values in the
  announced layout
* ``/torquematch/frame_q  s:stream  i:seq  f|d:t  f*3 root_pos  f*4J rotations``
* ``/torquematch/frame_qp  s:stream  i:seq  f|d:t  f*3 root_pos  f*4J rotations
  f*3J positions`` (every joint's local translation too: files that move
  joints below the root)
* ``/torquematch/end  s:stream``
* ``/torquematch/record/start  s:stream  s:label``, ``/torquematch/record/stop  s:stream``
* ``/torquematch/reload`` (no arguments)

OSC out (``--osc-out HOST:PORT``):

* ``/torquematch/best  s:stream  f:time_s  (s:label s:motion f:position_s f:distance)*``
  one group per candidate, best first
* ``/torquematch/match  s:stream  s:label  s:motion  f:distance  f:start_s  f:end_s``
* ``/torquematch/error  s:stream  s:code  s:message``
* ``/torquematch/record  s:stream  s:state  s:label  s:path``
* ``/torquematch/index  s:path  s:checksum  i:motions  i:poses``
"""

from __future__ import annotations

import ipaddress
import json
import logging
import os
import socket
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, TextIO

import numpy as np

from ..index.errors import TransportError
from . import protocol as P

log = logging.getLogger("torquematch.transports")

DEFAULT_ZMQ_IN = "tcp://127.0.0.1:5555"
DEFAULT_PUB = "tcp://127.0.0.1:5556"
DEFAULT_UDP_HOST = "127.0.0.1"  # OSC and VMC receivers: loopback unless serve --osc-host / --vmc-host
DEFAULT_VMC_PORT = 39539  # VMC's customary port: the receiver's (serve --vmc-port) and the sender's default
LOCAL_ENDPOINT = "inproc://torquematch-local"  # OSC/VMC threads -> the poll loop
OSC_PREFIX = "/torquematch/"


def parse_host_port(text: str, what: str = "address") -> tuple[str, int]:
    """``"HOST:PORT"`` (or ``":PORT"`` / ``"PORT"`` for 127.0.0.1) -> (host, port)."""
    host, _, port = text.rpartition(":")
    try:
        p = int(port)
        if not 0 <= p < 65536:
            raise ValueError
    except ValueError:
        raise TransportError(f"{what} {text!r} is not HOST:PORT") from None
    return host or "127.0.0.1", p


# --------------------------------------------------------------------------- ZeroMQ


def bind(ctx: Any, kind: int, address: str, configure: Any = None) -> tuple[Any, str]:
    """A zmq socket of ``kind`` bound to ``address``; returns it and the real
    endpoint (``tcp://127.0.0.1:0`` picks a free port). ``configure(sock)``
    runs before the bind (CURVE options must)."""
    import zmq

    sock = ctx.socket(kind)
    sock.setsockopt(zmq.LINGER, 1000)
    if configure is not None:
        configure(sock)
    addr = address.replace("tcp://127.0.0.1:0", "tcp://127.0.0.1:*").replace("tcp://localhost:0", "tcp://127.0.0.1:*")
    try:
        sock.bind(addr)
    except zmq.ZMQError as exc:
        sock.close(0)
        raise TransportError(f"cannot bind {address}: {exc}") from None
    endpoint = sock.getsockopt(zmq.LAST_ENDPOINT).decode()
    return sock, endpoint


def publish(pub: Any, report: dict) -> None:
    """Send one report on a PUB socket as [topic, msgpack]."""
    pub.send_multipart([str(report.get("type", "")).encode(), P.encode(report)])


# --------------------------------------------------------------------------- JSON lines


def to_jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None  # JSON has no inf/nan
    return obj


def report_json(report: dict) -> str:
    return json.dumps(to_jsonable(report), separators=(",", ":"))


class JsonLinesOut:
    """Reports as JSON lines on ``out``. A reader that went away (``serve
    --jsonl | head -n 1``) stops the lines quietly: one warning, then nothing,
    and the daemon serves on."""

    def __init__(self, out: TextIO | None = None):
        self.out = out or sys.stdout
        self.lock = threading.Lock()
        self.closed = False

    def send(self, report: dict) -> None:
        self.write_line(report_json(report))

    def write_line(self, line: str) -> None:
        with self.lock:
            if self.closed:
                return
            try:
                self.out.write(line + "\n")
                self.out.flush()
            except (BrokenPipeError, ValueError, OSError) as exc:  # ValueError: the file was closed
                self.closed = True
                log.warning("JSON lines stopped: their reader went away (%s); serving on", type(exc).__name__)
                silence(self.out)


def silence(out: Any) -> None:
    """Point a broken pipe's file descriptor at /dev/null, so that the
    interpreter's flush at exit does not print a BrokenPipeError."""
    try:
        fd = out.fileno()
    except (AttributeError, OSError, ValueError):
        return
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, fd)
        os.close(devnull)
    except OSError:
        pass


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and ``localhost``: what only this machine reaches."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to any interface
        return False


# --------------------------------------------------------------------------- OSC


class OscUdpReceiver:
    """A UDP socket on a thread: each datagram is parsed as OSC (a message or
    a bundle, nested bundles flattened) and handed to ``on_packet(messages,
    sender)`` with ``messages`` a list of ``(address, params)``. Datagrams that
    are not OSC are counted in ``bad_datagrams`` and skipped. ``on_tick()``
    runs on the same thread, so whatever both send stays in order."""

    def __init__(
        self,
        port: int,
        on_packet: Callable[[list[tuple[str, list]], tuple[str, int]], None],
        host: str = "127.0.0.1",
        name: str = "osc",
        on_tick: Callable[[], None] | None = None,
        tick_s: float = 0.2,
    ):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise TransportError(f"cannot bind UDP {host}:{port} for {name}: {exc}") from None
        self.sock.settimeout(0.1)
        self.host, self.port = self.sock.getsockname()[:2]
        self.on_packet = on_packet
        self.on_tick = on_tick  # called from this thread at least every tick_s (idle checks)
        self.tick_s = tick_s
        self.name = name
        self.bad_datagrams = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name=f"torquematch-{name}", daemon=True)

    def start(self) -> OscUdpReceiver:
        self.thread.start()
        return self

    def _run(self) -> None:
        from pythonosc.osc_packet import OscPacket

        next_tick = time.monotonic() + self.tick_s
        while not self._stop.is_set():
            if self.on_tick is not None and time.monotonic() >= next_tick:
                next_tick = time.monotonic() + self.tick_s
                try:
                    self.on_tick()
                except Exception:
                    log.exception("%s: tick failed", self.name)
            try:
                data, sender = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                break
            try:
                msgs = [(m.message.address, list(m.message.params)) for m in OscPacket(data).messages]
            except Exception:  # python-osc raises several types on garbage
                self.bad_datagrams += 1
                log.warning("%s: %d-byte datagram from %s:%d is not OSC", self.name, len(data), *sender[:2])
                continue
            try:
                self.on_packet(msgs, sender)
            except Exception:
                log.exception("%s: handler failed", self.name)

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(timeout=2.0)
        self.sock.close()


def osc_to_messages(address: str, params: list) -> list[dict] | None:
    """A /torquematch/* OSC message -> wire message dicts (None: not ours).

    Malformed arguments become a message the daemon rejects with a precise
    error (so they are counted for their stream) rather than vanishing.
    """
    if not address.startswith(OSC_PREFIX):
        return None
    kind = address[len(OSC_PREFIX) :]
    if kind == "reload":
        return [P.reload_message()]
    if not params or not isinstance(params[0], str):
        return [{"v": P.VERSION, "type": f"osc {kind}", "stream": None}]  # -> bad_schema / unknown_type
    sid = params[0]
    if kind == "hello":
        if len(params) < 2:
            return [{"v": P.VERSION, "type": "hello", "stream": sid}]
        body = params[1]
        try:
            obj = P.decode_raw(bytes(body)) if isinstance(body, (bytes, bytearray)) else json.loads(body)
        except (P.ProtocolError, ValueError, TypeError):
            obj = None
        if not isinstance(obj, dict):
            return [{"v": P.VERSION, "type": "hello", "stream": sid, "skeleton": "undecodable OSC hello body"}]
        obj.setdefault("v", P.VERSION)
        obj.setdefault("type", "hello")
        obj["stream"] = sid
        return [obj]
    if kind == "end":
        return [P.end_message(sid)]
    if kind == "record/start":  # a missing or non-string label: the daemon says bad_schema
        label = params[1] if len(params) > 1 else None
        return [{"v": P.VERSION, "type": "record_start", "stream": sid, "label": label}]
    if kind == "record/stop":
        return [P.record_stop_message(sid)]
    if kind in ("frame", "frame_q", "frame_qp"):
        if len(params) < 3:
            return [{"v": P.VERSION, "type": "frame", "stream": sid}]
        seq, t = params[1], params[2]
        try:
            values = np.asarray(params[3:], dtype=np.float64)
        except (TypeError, ValueError):
            values = params[3:]  # the daemon reports bad_schema
        msg: dict[str, Any] = {"v": P.VERSION, "type": "frame", "stream": sid, "seq": seq, "t": t}
        if kind == "frame":
            msg["channels"] = values
        elif isinstance(values, np.ndarray) and kind == "frame_qp":
            j = max((len(values) - 3) // 7, 0)  # 3 + 4J + 3J values (the daemon checks J)
            msg["root_pos"] = values[:3]
            msg["rotations"] = values[3 : 3 + 4 * j]
            msg["positions"] = values[3 + 4 * j :]
        elif isinstance(values, np.ndarray):
            msg["root_pos"] = values[:3]
            msg["rotations"] = values[3:]
        else:
            msg["root_pos"] = values
            msg["rotations"] = values
        return [msg]
    return [{"v": P.VERSION, "type": f"osc {kind}", "stream": sid}]


class OscOut:
    """Reports as OSC messages to HOST:PORT (see the module docstring)."""

    def __init__(self, host: str, port: int):
        from pythonosc.udp_client import SimpleUDPClient

        self.client = SimpleUDPClient(host, port)

    def send(self, report: dict) -> None:
        kind = report.get("type")
        sid = str(report.get("stream"))
        if kind == "physics":  # serve --physics: one bundle per frame (stream.physics_feed)
            return self._bundle(report)
        if kind == "best":
            args: list[Any] = [sid, float(report.get("time_s", 0.0))]
            for c in report.get("candidates", []):
                args += [
                    str(c.get("label")),
                    str(c.get("motion")),
                    float(c.get("position_s", 0.0)),
                    float(c.get("distance", 0.0)),
                ]
        elif kind == "match":
            args = [sid, str(report.get("label")), str(report.get("motion")), float(report.get("distance", 0.0)),
                    float(report.get("start_s", 0.0)), float(report.get("end_s", 0.0))]  # fmt: skip
        elif kind == "error":
            args = [sid, str(report.get("code")), str(report.get("message"))]
        elif kind == "record":
            args = [sid, str(report.get("state")), str(report.get("label")), str(report.get("path", ""))]
        elif kind == "index":
            args = [str(report.get("path")), str(report.get("checksum")), int(report.get("motions", 0)),
                    int(report.get("poses", 0))]  # fmt: skip
        else:
            return
        try:
            self.client.send_message(OSC_PREFIX + kind, args)
        except OSError as exc:  # a receiver that went away must not stop the daemon
            log.warning("OSC out: %s", exc)

    def _bundle(self, report: dict) -> None:
        from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
        from pythonosc.osc_message_builder import OscMessageBuilder

        from .physics_feed import physics_osc

        bundle = OscBundleBuilder(IMMEDIATELY)
        for address, args in physics_osc(report):
            msg = OscMessageBuilder(address)
            for a in args:
                msg.add_arg(a)
            bundle.add_content(msg.build())
        try:
            self.client.send(bundle.build())
        except OSError as exc:
            log.warning("OSC out: %s", exc)
