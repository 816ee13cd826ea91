"""VMC: python-osc bundles over UDP loopback from a real clip are parsed into a
Unity-humanoid stream whose poses reproduce the clip's joints."""

from __future__ import annotations

import time

import numpy as np
import pytest
from pythonosc.osc_message_builder import OscMessageBuilder
from pythonosc.udp_client import UDPClient

from tests.stream.helpers import collect_vmc
from torquematch.index.io import load_motion
from torquematch.index.kinematics import forward_kinematics_arrays
from torquematch.index.landmarks import map_landmarks
from torquematch.stream import protocol as P
from torquematch.stream.unity import motion_to_unity, ours_to_unity, unity_to_ours
from torquematch.stream.vmc import VmcAssembler, VmcReceiver
from torquematch.stream.vmc_send import send_vmc


@pytest.fixture(scope="module")
def clip(sample_dir):
    return load_motion(sample_dir / "hdm05" / "HDM_dg_kickLFront1Reps_017_120.amc")


def _receive(clip, **send_kw) -> list[dict]:
    return collect_vmc(
        lambda port: send_vmc(clip, "127.0.0.1", port, speed=8.0, **send_kw), 10.0, stream="vmc-test", idle_end_s=0.5
    )


def test_handedness_flip_is_a_mirror_and_its_own_inverse():
    p, q = unity_to_ours([1.0, 2.0, 3.0], [0.1, 0.2, 0.3, np.sqrt(1 - 0.14)])
    assert np.allclose(p, [-1, 2, 3]) and np.allclose(q, [0.1, -0.2, -0.3, np.sqrt(1 - 0.14)])
    p2, q2 = ours_to_unity(p, q)
    assert np.allclose(p2, [1, 2, 3]) and np.allclose(q2, [0.1, 0.2, 0.3, np.sqrt(0.86)])


def test_vmc_over_udp_reproduces_the_clip(clip):
    msgs = _receive(clip)
    kinds = [m["type"] for m in msgs]
    assert kinds[0] == "hello" and kinds[-1] == "end"
    frames = [m for m in msgs if m["type"] == "frame"]
    assert len(frames) >= clip.n_frames - 2  # UDP may drop, loopback at 8x rarely does
    hello = P.parse_hello(P.decode_raw(P.encode(msgs[0])))
    sk = hello.skeleton
    assert sk.names[0] == "Hips" and {"LeftToes", "LeftMiddleProximal", "UpperChest"} <= set(sk.names)
    map_landmarks(sk)  # a Unity skeleton maps onto the body landmarks
    # receiver poses -> world positions == the source joints' world positions (float32 on the wire)
    names, pos_w, _ = motion_to_unity(clip)
    order = [names.index(n) for n in sk.names]
    t0 = frames[0]["t"]
    worst = 0.0
    for m in frames:
        fr = P.parse_frame(P.decode_raw(P.encode(m)), hello)
        f = int(round((fr.t_s - t0) * clip.rate_hz))
        x, _ = forward_kinematics_arrays(sk, fr.local_rotations[None], fr.local_positions_m[None])
        worst = max(worst, float(np.max(np.abs(x[0] - pos_w[f, order]))))
    assert worst < 1e-4  # metres; float32 rounding through the bone chain
    seqs = [m["seq"] for m in frames]
    assert seqs == sorted(seqs) and all(np.diff([m["t"] for m in frames]) > 0)


def test_assembler_without_time_messages_ignores_noise_and_completes_per_datagram(clip):
    names, pos_w, rot_w = motion_to_unity(clip)
    from torquematch.stream.unity import unity_local_poses

    lp, lr = unity_local_poses(names, pos_w, rot_w)
    lp_u, lr_u = ours_to_unity(lp, lr)
    a = VmcAssembler(idle_end_s=1.0)
    sender = ("127.0.0.1", 40000)
    out = []
    for f in range(3):
        msgs = [("/VMC/Ext/OK", [1]), ("/VMC/Ext/Blend/Val", ["A", 0.5]), ("/VMC/Ext/Bone/Pos", ["LeftEye", 0.0] * 4)]
        msgs += [("/VMC/Ext/Bone/Pos", [n, *lp_u[f, i], *lr_u[f, i], "extra", 7]) for i, n in enumerate(names)]
        out += a.feed(msgs, sender, now=100.0 + f / 120)
    assert [m["type"] for m in out] == ["hello", "frame", "frame", "frame"]
    assert out[0]["stream"] == "vmc:127.0.0.1:40000"
    session = out[0]["session"]  # the sender's owner token, on every message of its stream
    assert all(m["session"] == session for m in out)
    assert a.idle(now=100.5) == [] and a.idle(now=200.0) == [
        {**P.end_message("vmc:127.0.0.1:40000"), "session": session}
    ]


def test_real_osc_bundle_from_python_osc_is_parsed():
    """A hand-built bundle as a VMC sender writes it, one frame: the receiver
    waits for the first full bone set before announcing the skeleton."""
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder

    got = []
    rx = VmcReceiver(0, got.extend, idle_end_s=5).start()
    try:
        client = UDPClient("127.0.0.1", rx.port)
        m = OscMessageBuilder("/VMC/Ext/Bone/Pos")
        for v in ["Hips", 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]:
            m.add_arg(v)
        b = OscBundleBuilder(IMMEDIATELY)
        b.add_content(m.build())
        t = OscMessageBuilder("/VMC/Ext/T")
        t.add_arg(1.0)
        b.add_content(t.build())
        client.send(b.build())
        client._sock.sendto(b"not osc at all", ("127.0.0.1", rx.port))
        deadline = time.monotonic() + 3
        while rx.udp.bad_datagrams == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        rx.stop()
    assert got == []  # Hips alone is not a humanoid: no hello, no frame
    assert rx.udp.bad_datagrams == 1
    assert rx.assembler.senders  # but the sender's state was recorded
