"""VMC sender: a Motion played as VMC (Virtual Motion Capture, OSC over UDP).

One OSC bundle per frame: ``/VMC/Ext/Root/Pos`` (the avatar root, on the
floor under the hips), every bone's ``/VMC/Ext/Bone/Pos`` local pose,
``/VMC/Ext/T`` (the capture clock) and ``/VMC/Ext/OK``. The Motion's joints
are placed on HumanBodyBones by ``unity.motion_to_unity``; the receiver is
stream/vmc.py.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from ..index.motion import Motion
from .transports import DEFAULT_VMC_PORT
from .unity import motion_to_unity, ours_to_unity, unity_local_poses


def send_vmc(
    motion: Motion,
    host: str = "127.0.0.1",
    port: int = DEFAULT_VMC_PORT,
    speed: float = 1.0,
    t0_s: float = 0.0,
    send_time: bool = True,
    client: Any = None,
    stop: threading.Event | None = None,
) -> float:
    """Play ``motion`` as VMC bundles (one per frame: Root/Pos, every bone's
    Bone/Pos, /VMC/Ext/T, /VMC/Ext/OK) to host:port.

    speed : 1.0 real time, 2.0 twice as fast, 0 as fast as possible
    t0_s : the /VMC/Ext/T clock of the first frame (continue it across clips)
    Returns the clock value after the last frame (t0_s + duration).
    """
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import OscMessageBuilder
    from pythonosc.udp_client import UDPClient

    client = client or UDPClient(host, port)
    names, pos_w, rot_w = motion_to_unity(motion)
    lp, lr = unity_local_poses(names, pos_w, rot_w)
    # the avatar root: on the floor under the hips, no rotation; Hips relative to it
    root = pos_w[:, 0].copy()
    root[:, 1] = 0.0
    lp[:, 0] = pos_w[:, 0] - root
    lp_u, lr_u = ours_to_unity(lp, lr)
    root_u, _ = ours_to_unity(root, np.zeros((len(root), 4)))
    dt = 1.0 / motion.rate_hz
    start = time.perf_counter()
    for f in range(motion.n_frames):
        if stop is not None and stop.is_set():
            break
        if speed > 0:
            wait = start + f * dt / speed - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        b = OscBundleBuilder(IMMEDIATELY)
        m = OscMessageBuilder("/VMC/Ext/Root/Pos")
        for v in ["root", *root_u[f].tolist(), 0.0, 0.0, 0.0, 1.0]:
            m.add_arg(v)
        b.add_content(m.build())
        for i, n in enumerate(names):
            m = OscMessageBuilder("/VMC/Ext/Bone/Pos")
            for v in [n, *lp_u[f, i].tolist(), *lr_u[f, i].tolist()]:
                m.add_arg(v)
            b.add_content(m.build())
        if send_time:
            m = OscMessageBuilder("/VMC/Ext/T")
            m.add_arg(float(t0_s + f * dt))
            b.add_content(m.build())
        m = OscMessageBuilder("/VMC/Ext/OK")
        m.add_arg(1)
        b.add_content(m.build())
        client.send(b.build())
    return t0_s + motion.n_frames * dt
