"""VMC protocol (Virtual Motion Capture, OSC over UDP): the receiver.

Listens on UDP (default ``transports.DEFAULT_VMC_PORT``) for OSC messages and bundles:

* ``/VMC/Ext/Root/Pos  s:"root"  f:px py pz qx qy qz qw`` the avatar root
* ``/VMC/Ext/Bone/Pos  s:name  f:px py pz qx qy qz qw`` a Unity HumanBodyBones
  bone's *local* pose (relative to its parent transform)
* ``/VMC/Ext/T  f:time`` the sender's clock, s (a frame's capture time)
* ``/VMC/Ext/OK  i:loaded ...`` status, ignored

Unknown addresses, bones outside ``unity.UNITY_BONES`` and extra arguments
are ignored. Poses are turned into our right-handed axes by
``unity.unity_to_ours``. A frame is complete at each ``/VMC/Ext/T``; from a
sender that never sent ``/VMC/Ext/T``, at the end of each datagram (message
or bundle), timestamped with the receive time. The skeleton is announced (a
``unity_humanoid`` hello, offsets = the local bone positions) at the first
complete frame holding every required bone; frames then carry every bone's
local rotation and position, with bones not updated in a frame keeping their
last pose. The root transform is folded into Hips. A sender silent for
``idle_end_s`` is ended (VMC has no end message).
Stream id: the configured name, else ``vmc:<host>:<port>`` of the sender (one
sender socket, one stream). Stream time ``t`` counts from the stream's first
frame, on the sender's clock (``/VMC/Ext/T``) or else the receive time; a
sender clock that goes back by more than ``CLOCK_RESTART_S`` (the VMC app
restarted) ends the stream and starts a new one.

The sender (a Motion played as VMC) is stream/vmc_send.py.
"""

from __future__ import annotations

import logging
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..index.kinematics import quat_apply, quat_multiply
from . import protocol as P
from .ownership import new_session, with_session
from .transports import OscUdpReceiver
from .unity import UNITY_BONES, UNITY_REQUIRED, unity_to_ours

log = logging.getLogger("torquematch.vmc")

_BONES = {n for n, _ in UNITY_BONES}
CLOCK_RESTART_S = 1.0  # a sender clock going back this far is a new take, not a reordered frame


@dataclass
class _Sender:
    stream: str
    root: tuple[np.ndarray, np.ndarray] | None = None
    bones: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    dirty: bool = False
    uses_t: bool = False
    last_t: float | None = None
    seq: int = 0
    joints: list[str] | None = None  # announced bones, hello order
    last_seen: float = 0.0
    t_origin: float | None = None  # sender clock (or receive time) of the stream's first frame
    # the stream's owner token (stream.ownership): messages from other transports cannot touch it
    session: str = field(default_factory=new_session)


class VmcAssembler:
    """VMC OSC messages -> wire messages (dicts of ``stream.protocol``).

    ``feed(messages, sender, now)`` takes one datagram's ``(address, params)``
    list; ``idle(now)`` ends senders silent for ``idle_end_s``.
    """

    MAX_SENDERS = 256  # senders tracked at once; datagrams from more (a port-spoofing flood) are dropped

    def __init__(self, stream: str | None = None, idle_end_s: float = 2.0):
        self.stream = stream
        self.idle_end_s = float(idle_end_s)
        self.senders: dict[tuple, _Sender] = {}
        self.ignored = 0
        self.refused_senders = 0

    def _sender(self, addr: tuple) -> _Sender | None:
        key = ("fixed",) if self.stream else tuple(addr[:2])
        s = self.senders.get(key)
        if s is None:
            if len(self.senders) >= self.MAX_SENDERS:
                self.refused_senders += 1
                return None
            sid = self.stream or f"vmc:{addr[0]}:{addr[1]}"
            s = self.senders[key] = _Sender(sid)
        return s

    @staticmethod
    def _pose(params: list) -> tuple[str, np.ndarray, np.ndarray] | None:
        if len(params) < 8 or not isinstance(params[0], str):
            return None
        try:
            v = np.array(params[1:8], dtype=np.float64)
        except (TypeError, ValueError):
            return None
        if not np.all(np.isfinite(v)):
            return None
        pos, quat = unity_to_ours(v[:3], v[3:7])
        return params[0], pos, quat

    def feed(self, messages: list[tuple[str, list]], addr: tuple, now: float | None = None) -> list[dict]:
        now = time.monotonic() if now is None else now
        s = self._sender(addr)
        if s is None:
            return []
        s.last_seen = now
        out: list[dict] = []
        for address, params in messages:
            if address == "/VMC/Ext/Bone/Pos":
                pose = self._pose(params)
                if pose is None or pose[0] not in _BONES:
                    self.ignored += 1
                    continue
                s.bones[pose[0]] = (pose[1], pose[2])
                s.dirty = True
            elif address == "/VMC/Ext/Root/Pos":
                pose = self._pose(params)
                if pose is None:
                    self.ignored += 1
                    continue
                s.root = (pose[1], pose[2])
                s.dirty = True
            elif address == "/VMC/Ext/T":
                if params and isinstance(params[0], (int, float)) and np.isfinite(params[0]):
                    s.uses_t = True
                    out.extend(self._complete(s, float(params[0])))
            else:
                self.ignored += 1  # /VMC/Ext/OK, blendshapes, cameras, trackers ...
        if not s.uses_t:
            out.extend(self._complete(s, now))
        return out

    def _complete(self, s: _Sender, t_clock: float) -> list[dict]:
        out: list[dict] = []
        if s.t_origin is not None and t_clock - s.t_origin < s.last_t - CLOCK_RESTART_S:
            log.info(
                "VMC stream %r: sender clock went back %.1f s: a new stream",
                s.stream,
                s.last_t - (t_clock - s.t_origin),
            )
            out.append(P.end_message(s.stream))
            s.joints, s.t_origin, s.last_t = None, None, None
        t = t_clock - s.t_origin if s.t_origin is not None else 0.0
        if not s.dirty or (s.last_t is not None and t <= s.last_t):
            return out  # nothing new, or a repeated clock value: same frame
        if s.joints is None:
            if any(b not in s.bones for b in UNITY_REQUIRED):
                return out
            s.joints = [n for n, _ in UNITY_BONES if n in s.bones]
            offsets = np.array([s.bones[n][0] for n in s.joints])
            out.append(with_session(P.unity_hello_message(s.stream, s.joints, offsets, length_unit_m=1.0, up_axis="y"),
                                    s.session))  # fmt: skip
        rot = np.array([s.bones[n][1] for n in s.joints])
        pos = np.array([s.bones[n][0] for n in s.joints])
        rot /= np.linalg.norm(rot, axis=1, keepdims=True)
        if s.root is not None:  # fold the avatar root into Hips (index 0)
            rp, rq = s.root
            rq = rq / np.linalg.norm(rq)
            pos[0] = rp + quat_apply(rq, pos[0])
            rot[0] = quat_multiply(rq, rot[0])
        if s.t_origin is None:
            s.t_origin = t_clock
        s.seq += 1
        s.last_t = t
        s.dirty = False
        out.append(with_session(P.frame_message(s.stream, s.seq, t, root_pos=pos[0], rotations=rot, positions=pos),
                                s.session))  # fmt: skip
        return out

    def idle(self, now: float | None = None) -> list[dict]:
        now = time.monotonic() if now is None else now
        out = []
        for key, s in list(self.senders.items()):
            if now - s.last_seen > self.idle_end_s:
                if s.joints is not None:
                    out.append(with_session(P.end_message(s.stream), s.session))
                del self.senders[key]
        return out

    def end_all(self) -> list[dict]:
        return self.idle(float("inf"))


class VmcReceiver:
    """UDP VMC receiver thread: forwards wire messages to ``forward(list[dict])``.

    Idle senders are ended from the receiving thread itself, so an ``end``
    never overtakes that sender's last frames."""

    def __init__(self, port: int, forward: Callable[[list[dict]], None], stream: str | None = None,
                 idle_end_s: float = 2.0, host: str = "127.0.0.1"):  # fmt: skip
        self.assembler = VmcAssembler(stream, idle_end_s)
        self.forward = forward
        self.udp = OscUdpReceiver(port, self._on_packet, host=host, name="vmc", on_tick=self._on_tick)
        try:  # bursts of bundles (replays faster than real time) must not overflow the socket buffer
            self.udp.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        except OSError:
            pass
        self.host, self.port = self.udp.host, self.udp.port

    def _on_packet(self, msgs: list, sender: tuple) -> None:
        out = self.assembler.feed(msgs, sender)
        if out:
            self.forward(out)

    def _on_tick(self) -> None:
        out = self.assembler.idle()
        if out:
            self.forward(out)

    def start(self) -> VmcReceiver:
        self.udp.start()
        return self

    def stop(self) -> None:
        self.udp.stop()
