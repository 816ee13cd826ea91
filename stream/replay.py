"""Files -> frames on the wire, in real time or faster.

``replay(files, ...)`` streams BVH or ASF/AMC files one after another as one
stream: a ``hello`` (again only when the skeleton changes, after an ``end``),
every frame with its capture timestamp (``t`` continues across files: the
next file's first frame comes one of its frame periods after the previous
file's last), then ``end``. Frames use the rotations form (root position in
file units + local quaternions), which every reader produces exactly, plus
every joint's local translation (``positions``) when the file moves joints
other than the root (Bandai BVH: a static ``joint_Root``, the body's
translation on ``Hips``, position channels on every joint).
Destinations: ZeroMQ PUSH (``to``), VMC (``vmc``, OSC bundles, see
stream/vmc_send.py) and/or OSC (``osc``, /torquematch/* with float32 values).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..index.motion import Motion
from . import protocol as P

log = logging.getLogger("torquematch.replay")

#: a sender re-sends its hello this often (capture time, s): see stream_messages
HELLO_EVERY_S = 1.0


@dataclass
class Segment:
    """Where one replayed file sits on the stream's clock."""

    path: str
    label: str | None
    start_s: float
    end_s: float
    n_frames: int


@dataclass
class ReplayResult:
    stream: str
    segments: list[Segment] = field(default_factory=list)
    frames: int = 0
    wall_s: float = 0.0


def load_motions(files: Sequence[str | Path], skeleton: str | None = None) -> list[Motion]:
    from ..index.io import load_motion

    return [load_motion(f, skeleton=skeleton) for f in files]


def motion_label(motion: Motion) -> str | None:
    lab = motion.metadata.get("label")
    if lab:
        return str(lab)
    try:
        from ..index.asfamc import parse_hdm05_name

        info = parse_hdm05_name(motion.name)
        return info.get("label") if info else None
    except ImportError:
        return None


def _same_skeleton(a: Motion, b: Motion) -> bool:
    return a.skeleton.same_hierarchy(b.skeleton) and a.length_unit_m == b.length_unit_m and a.up_axis == b.up_axis


def moving_joints(motion: Motion) -> bool:
    """True when a joint other than the root ever leaves its rest offset
    (position channels below the root that the rotations form alone loses)."""
    lp = motion.local_positions_m[:, 1:]
    return bool(lp.size) and bool(np.any(lp != motion.skeleton.offsets_m[None, 1:]))


def stream_messages(
    motions: Iterable[Motion],
    stream: str,
    t0_s: float = 0.0,
    segments: list[Segment] | None = None,
    hello_every_s: float | None = HELLO_EVERY_S,
    body_mass_kg: float | None = None,
) -> Iterator[dict]:
    """Wire messages for ``motions`` played one after another as one stream
    (``body_mass_kg``: the performer's, announced in every hello).

    The stream's ``hello`` is sent again before the first frame that comes
    ``hello_every_s`` or more (capture time) after the last one: a daemon
    ignores an identical hello, and one that restarted (or started after
    the sender) picks the stream up from there instead of answering every
    frame with ``unknown_stream``. None: only at the start.
    """
    prev: Motion | None = None
    seq = 0
    t_next = t0_s
    hello: dict | None = None
    t_hello = 0.0
    for m in motions:
        if prev is None or not _same_skeleton(prev, m):
            if prev is not None:
                yield P.end_message(stream)
            hello = P.hello_message(
                stream, m.skeleton, m.length_unit_m, m.up_axis, m.rate_hz, body_mass_kg=body_mass_kg
            )
            t_hello = t_next
            yield hello
        times = t_next + np.arange(m.n_frames) / m.rate_hz
        if segments is not None:
            segments.append(
                Segment(m.source_path or m.name, motion_label(m), float(times[0]), float(times[-1]), m.n_frames)
            )
        local = m.local_positions_m / m.length_unit_m
        root = local[:, 0]
        # joints translated by the file (not only the root): their positions must travel too
        moves = moving_joints(m)
        for f in range(m.n_frames):
            if hello_every_s is not None and times[f] - t_hello >= hello_every_s:
                t_hello = float(times[f])
                yield hello
            seq += 1
            yield P.frame_message(
                stream,
                seq,
                float(times[f]),
                root_pos=root[f],
                rotations=m.local_rotations[f],
                positions=local[f] if moves else None,
            )
        t_next = float(times[-1]) + 1.0 / m.rate_hz
        prev = m
    if prev is not None:
        yield P.end_message(stream)


class _ZmqSink:
    def __init__(self, address: str, ctx: Any = None):
        import zmq

        self.ctx = ctx or zmq.Context.instance()
        self.sock = self.ctx.socket(zmq.PUSH)
        # deliver everything queued before closing (a sender with no daemon to
        # deliver to already blocks in send once its queue is full)
        self.sock.setsockopt(zmq.LINGER, -1)
        self.sock.connect(address)

    def send(self, msg: dict) -> None:
        self.sock.send(P.encode(msg))

    def close(self) -> None:
        self.sock.close()


def osc_message(msg: dict) -> tuple[str, list]:
    """A wire message as ``(OSC address, arguments)`` of the /torquematch/* scheme
    (frames with ``positions`` as ``frame_qp``)."""
    sid = msg["stream"]
    if msg["type"] == "hello":
        return "/torquematch/hello", [sid, P.encode(msg)]
    if msg["type"] == "end":
        return "/torquematch/end", [sid]
    parts = [np.ravel(msg["root_pos"]), np.ravel(msg["rotations"])]
    if "positions" in msg:
        parts.append(np.ravel(msg["positions"]))
    address = "/torquematch/frame_qp" if "positions" in msg else "/torquematch/frame_q"
    return address, [sid, msg["seq"], msg["t"], *np.concatenate(parts).tolist()]


class _OscSink:
    """/torquematch/* OSC messages (hello as a msgpack blob, frame_q floats)."""

    def __init__(self, host: str, port: int):
        from pythonosc.udp_client import SimpleUDPClient

        self.client = SimpleUDPClient(host, port)

    def send(self, msg: dict) -> None:
        self.client.send_message(*osc_message(msg))

    def close(self) -> None:
        pass


def replay(
    files: Sequence[str | Path] | None = None,
    to: str | None = "tcp://127.0.0.1:5555",
    vmc: str | None = None,
    osc: str | None = None,
    speed: float = 1.0,
    loop: bool = False,
    stream: str = "replay",
    skeleton: str | None = None,
    motions: Sequence[Motion] | None = None,
    stop: threading.Event | None = None,
    on_segment: Callable[[Segment], None] | None = None,
    body_mass_kg: float | None = None,
    hello_every_s: float | None = HELLO_EVERY_S,
) -> ReplayResult:
    """Stream ``files`` (or already loaded ``motions``) to the destinations.

    speed : 1.0 real time, 2.0 twice as fast, 0 as fast as possible
    loop : start over after the last file (until ``stop`` is set), the clock
        running on
    body_mass_kg : the performer's body mass, sent in the hello (ZeroMQ / OSC;
        VMC has no place for it)
    hello_every_s : re-send the hello this often (capture time), so that a
        restarted daemon picks the stream up; None: once
    Returns the segments (file, label, start and end on the stream clock).
    """
    from .transports import parse_host_port

    if speed < 0 or not np.isfinite(speed):
        raise ValueError(f"--speed must be >= 0, got {speed}")
    ms = list(motions) if motions is not None else load_motions(files or [], skeleton)
    if not ms:
        raise ValueError("nothing to replay")
    sinks: list[Any] = []
    if to:
        sinks.append(_ZmqSink(to))
    if osc:
        sinks.append(_OscSink(*parse_host_port(osc, "--osc")))
    vmc_client = None
    if vmc:
        from pythonosc.udp_client import UDPClient

        from .vmc_send import send_vmc

        # one socket for every file: a VMC receiver tells senders apart by address and port
        vmc_client = UDPClient(*parse_host_port(vmc, "--vmc"))
    result = ReplayResult(stream)
    start = time.perf_counter()
    t_first: float | None = None
    t0 = 0.0
    try:
        while True:
            if vmc:
                for m in ms:
                    seg = Segment(
                        m.source_path or m.name, motion_label(m), t0, t0 + (m.n_frames - 1) / m.rate_hz, m.n_frames
                    )
                    result.segments.append(seg)
                    t0 = send_vmc(m, speed=speed, t0_s=t0, stop=stop, client=vmc_client)
                    result.frames += m.n_frames
                    if on_segment:
                        on_segment(seg)
            if sinks:
                segs: list[Segment] = []
                for msg in stream_messages(ms, stream, t0, segs, hello_every_s, body_mass_kg=body_mass_kg):
                    if stop is not None and stop.is_set():
                        break
                    if msg["type"] == "frame":
                        if t_first is None:
                            t_first = msg["t"]
                        if speed > 0:
                            wait = start + (msg["t"] - t_first) / speed - time.perf_counter()
                            if wait > 0:
                                time.sleep(wait)
                        result.frames += 1
                    for s in sinks:
                        s.send(msg)
                result.segments.extend(segs)
                if segs:
                    t0 = segs[-1].end_s + 1.0 / ms[-1].rate_hz
            if not loop or (stop is not None and stop.is_set()):
                break
    finally:
        for s in sinks:
            s.close()
    result.wall_s = time.perf_counter() - start
    return result
