"""Wire schema v1: codec round trips, every error code, and channel decoding
that agrees with the BVH reader on real files."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from torquematch.index.bvh import read_bvh
from torquematch.index.errors import TorquematchError
from torquematch.stream import protocol as P


def _bvh_channel_rows(path) -> np.ndarray:
    """The raw MOTION rows of a BVH file, parsed independently of index.bvh."""
    lines = open(path, encoding="latin-1").read().splitlines()
    start = next(i for i, line in enumerate(lines) if line.strip().lower().startswith("frame time")) + 1
    return np.array([[float(x) for x in line.split()] for line in lines[start:] if line.strip()])


@pytest.fixture(scope="module")
def cmu(sample_dir):
    path = sample_dir / "cmu" / "02_01.bvh"
    return path, read_bvh(path)


def _decode(msg: dict, hello: P.Hello | None = None):
    obj = P.decode_raw(P.encode(msg))
    mtype, _ = P.parse_envelope(obj)
    if mtype == "hello":
        return P.parse_hello(obj)
    if mtype == "frame":
        return P.parse_frame(obj, hello)
    return obj


def _hello(motion, stream="s1") -> P.Hello:
    return _decode(P.hello_message(stream, motion.skeleton, motion.length_unit_m, motion.up_axis, motion.rate_hz))


def test_hello_round_trip_rebuilds_the_skeleton(cmu):
    _, motion = cmu
    h = _hello(motion)
    a, b = motion.skeleton, h.skeleton
    assert a.names == b.names and a.channels == b.channels
    assert np.array_equal(a.parents, b.parents) and np.array_equal(a.is_end_site, b.is_end_site)
    assert np.allclose(a.offsets_m, b.offsets_m, rtol=0, atol=1e-15)
    assert h.length_unit_m == motion.length_unit_m and h.rate_hz == motion.rate_hz
    assert h.same_stream_setup(_hello(motion, "other"))


def test_channel_frames_decode_like_the_bvh_reader(cmu):
    """Sending a file's own channel rows gives read_bvh's local poses."""
    path, motion = cmu
    rows = _bvh_channel_rows(path)
    assert rows.shape == (motion.n_frames, sum(len(c) for c in motion.skeleton.channels))
    h = _hello(motion)
    for f in (0, 1, motion.n_frames // 2, motion.n_frames - 1):
        fr = _decode(P.frame_message("s1", f, f / motion.rate_hz, channels=rows[f]), h)
        ref = motion.local_rotations[f]
        dot = np.abs(np.sum(fr.local_rotations * ref, axis=-1))  # q and -q are the same rotation
        assert np.allclose(dot, 1.0, atol=1e-12)
        assert np.allclose(fr.local_positions_m, motion.local_positions_m[f], atol=1e-12)
    # whole file at once through the layout (batch path)
    rot, pos = h.layout.to_local(rows)
    assert np.allclose(np.abs(np.sum(rot * motion.local_rotations, -1)), 1.0, atol=1e-12)
    assert np.allclose(pos, motion.local_positions_m, atol=1e-12)


def test_rotation_frames_round_trip_exactly_as_lists_or_raw_bytes(cmu):
    _, motion = cmu
    h = _hello(motion)
    f = 100
    root = motion.local_positions_m[f, 0] / motion.length_unit_m
    msg = P.frame_message("s1", 7, 0.25, root_pos=root, rotations=motion.local_rotations[f])
    packed = P.encode(msg)
    fr = _decode(msg, h)
    assert fr.seq == 7 and fr.t_s == 0.25
    assert np.allclose(fr.local_rotations, motion.local_rotations[f], rtol=0, atol=1e-15)
    assert np.allclose(fr.local_positions_m, motion.local_positions_m[f], rtol=0, atol=1e-15)
    # a plain client sends nested lists: same result; raw float64 bytes are smaller
    plain = msgpack.packb({**msg, "root_pos": root.tolist(), "rotations": motion.local_rotations[f].tolist()})
    fr2 = P.parse_frame(P.decode_raw(plain), h)
    assert np.array_equal(fr2.local_rotations, fr.local_rotations)
    assert len(packed) < len(plain)


def test_unity_preset_orders_bones_by_hierarchy():
    bones = ["LeftFoot", "Hips", "Spine", "Head", "LeftUpperArm", "LeftLowerArm", "LeftHand", "RightUpperArm",
             "RightLowerArm", "RightHand", "LeftUpperLeg", "LeftLowerLeg", "RightUpperLeg", "RightLowerLeg",
             "RightFoot", "Neck"]  # fmt: skip
    offsets = np.arange(len(bones) * 3, dtype=float).reshape(-1, 3)
    h = _decode(
        {"v": 1, "type": "hello", "stream": "vmc", "preset": "unity_humanoid", "joints": bones, "offsets": offsets}
    )
    sk = h.skeleton
    assert sk.names[0] == "Hips" and sk.n_joints == len(bones)
    # Chest/UpperChest absent: Neck and the upper arms hang from Spine
    assert sk.names[sk.parents[sk.index("Neck")]] == "Spine"
    assert sk.names[sk.parents[sk.index("LeftUpperArm")]] == "Spine"
    assert np.array_equal(sk.offsets_m[sk.index("LeftFoot")], offsets[0])
    rot = np.zeros((len(bones), 4))
    rot[:, 3] = 1
    rot[0] = [0, 0, np.sin(0.1), np.cos(0.1)]  # LeftFoot, sent first
    fr = _decode(P.frame_message("vmc", 0, 0.0, root_pos=[0, 1, 0], rotations=rot), h)
    assert np.allclose(fr.local_rotations[sk.index("LeftFoot")], rot[0])
    assert np.allclose(fr.local_positions_m[0], [0, 1, 0])


def _code(fn, *args, **kw) -> str:
    with pytest.raises(P.ProtocolError) as info:
        fn(*args, **kw)
    assert isinstance(info.value, TorquematchError) and str(info.value)
    return info.value.code


def test_every_error_code(cmu):
    _, motion = cmu
    h = _hello(motion)
    hello = P.hello_message("s1", motion.skeleton, motion.length_unit_m)
    J = motion.skeleton.n_joints
    C = h.layout.n_channels
    good = P.frame_message("s1", 1, 0.0, channels=np.zeros(C))

    def frame(**kw):
        return P.parse_frame(P.decode_raw(P.encode({**good, **kw})), h)

    def env(obj):
        return P.parse_envelope(obj)

    assert _code(P.decode_raw, b"\xc1garbage") == "bad_msgpack"
    assert _code(P.decode_raw, P.encode(good) + b"\x00") == "bad_msgpack"  # trailing bytes
    assert _code(env, [1, 2]) == "bad_schema"
    assert _code(env, {**good, "v": 2}) == "bad_version"
    assert _code(env, {**good, "type": "frames"}) == "unknown_type"
    assert _code(env, {**good, "stream": ""}) == "bad_schema"
    assert _code(frame, seq="one") == "bad_schema"
    assert _code(frame, channels=np.zeros(C - 1)) == "wrong_size"
    assert _code(frame, channels=np.full(C, np.nan)) == "non_finite"
    assert _code(frame, t=float("inf")) == "non_finite"
    bad_q = np.zeros((J, 4))
    assert _code(frame, channels=None, root_pos=[0, 0, 0], rotations=bad_q) == "bad_schema"  # both forms
    g2 = {k: v for k, v in good.items() if k != "channels"}
    assert _code(lambda: P.parse_frame({**g2, "root_pos": [0, 0, 0], "rotations": bad_q}, h)) == "bad_value"
    assert _code(lambda: P.parse_frame({**g2, "root_pos": [0, 0], "rotations": bad_q}, h)) == "wrong_size"
    odd_ext = P.decode_raw(msgpack.packb({**g2, "root_pos": [0, 0, 0], "rotations": msgpack.ExtType(1, b"123")}))
    assert _code(P.parse_frame, odd_ext, h) == "bad_schema"  # 3 bytes are not float64s
    assert _code(P.parse_hello, {**hello, "length_unit_m": 0}) == "bad_value"
    assert _code(P.parse_hello, {**hello, "skeleton": {**hello["skeleton"], "parents": [0] * J}}) == "bad_skeleton"
    assert (
        _code(P.parse_hello, {**hello, "skeleton": {**hello["skeleton"], "channels": [["Wrotation"]] * J}})
        == "bad_skeleton"
    )
    assert _code(P.parse_hello, {**hello, "skeleton": {**hello["skeleton"], "parents": [-1]}}) == "wrong_size"
    assert _code(P.parse_hello, {"v": 1, "type": "hello", "stream": "u", "preset": "unity_humanoid",
                                 "joints": ["Hips"], "offsets": [[0, 0, 0]]}) == "bad_skeleton"  # fmt: skip
    # the remaining codes are raised by the daemon's stream bookkeeping (test_daemon)
    assert {"unknown_stream", "out_of_order"} <= set(P.ERROR_CODES)


def _same_frame(a: P.Frame, b: P.Frame) -> bool:
    """Equal to the bit (rounding differences would change the reports' hashes)."""
    return (
        (a.stream, a.seq, a.t_s) == (b.stream, b.seq, b.t_s)
        and a.local_rotations.shape == b.local_rotations.shape
        and a.local_rotations.tobytes() == b.local_rotations.tobytes()
        and a.local_positions_m.tobytes() == b.local_positions_m.tobytes()
    )


def _wire(msgs: list[dict]) -> list[dict]:
    return [P.decode_raw(P.encode(m)) for m in msgs]


def test_frames_parsed_together_equal_parse_frame_bit_for_bit(cmu):
    """parse_frames (the daemon's batch path) gives parse_frame's Frames exactly, in all three forms."""
    path, motion = cmu
    h = _hello(motion)
    rows = _bvh_channel_rows(path)
    rng = np.random.default_rng(3)
    local = motion.local_positions_m / motion.length_unit_m
    fs = range(0, motion.n_frames, 7)
    forms = {
        "channels": [P.frame_message("s1", f, f / 120, channels=rows[f]) for f in fs],
        # jittered norms (within the 1e-3 tolerance) are renormalized: the division must agree too
        "rotations": [
            P.frame_message(
                "s1",
                f,
                f / 120,
                root_pos=local[f, 0],
                rotations=motion.local_rotations[f] * rng.uniform(0.9995, 1.0005, (motion.skeleton.n_joints, 1)),
            )
            for f in fs
        ],  # fmt: skip
        "positions": [
            P.frame_message(
                "s1", f, f / 120, root_pos=local[f, 0], rotations=motion.local_rotations[f], positions=local[f] * 1.01
            )
            for f in fs
        ],  # fmt: skip
    }
    for form, msgs in forms.items():
        objs = _wire(msgs)
        together = P.parse_frames(objs, h, max_position_m=1e4)
        assert all(fr is not None for fr in together), form
        assert all(_same_frame(a, P.parse_frame(o, h)) for a, o in zip(together, objs)), form


def test_frames_parsed_together_with_a_unity_bone_order():
    bones = ["LeftFoot", "Hips", "Spine", "Head", "LeftUpperArm", "LeftLowerArm", "LeftHand", "RightUpperArm",
             "RightLowerArm", "RightHand", "LeftUpperLeg", "LeftLowerLeg", "RightUpperLeg", "RightLowerLeg",
             "RightFoot", "Neck"]  # fmt: skip
    h = _decode(P.unity_hello_message("vmc", bones, np.arange(len(bones) * 3, dtype=float).reshape(-1, 3) / 10))
    rng = np.random.default_rng(5)
    msgs = []
    for f in range(6):
        q = rng.normal(size=(len(bones), 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        kw = {"positions": rng.normal(size=(len(bones), 3))} if f % 2 else {}
        msgs.append(P.frame_message("vmc", f, f / 60, root_pos=rng.normal(size=3), rotations=q, **kw))
    objs = _wire(msgs)
    together = P.parse_frames(objs, h)
    assert all(_same_frame(a, P.parse_frame(o, h)) for a, o in zip(together, objs))


def test_frames_parse_frames_leaves_out_are_the_ones_parse_frame_rejects_or_another_form(cmu):
    """Each frame parse_frames does not return (None) is one parse_frame rejects, one beyond the pose limit,
    or one in a form it leaves to parse_frame (lists); a bad frame does not change its neighbours."""
    _, motion = cmu
    h = _hello(motion)
    J = motion.skeleton.n_joints
    root = motion.local_positions_m[5, 0] / motion.length_unit_m
    q = motion.local_rotations[5]

    def msg(**kw):
        m = P.frame_message("s1", 1, 0.5, root_pos=root, rotations=q)
        m.update(kw)
        return {k: v for k, v in m.items() if v is not None}

    unnormal = q.copy()
    unnormal[3] *= 1.01
    nan_q = q.copy()
    nan_q[2, 1] = np.nan
    cases = [
        (msg(), "ok"),
        (msg(rotations=unnormal), "bad_value"),
        (msg(rotations=nan_q), "non_finite"),
        (msg(root_pos=np.array([0.0, np.inf, 0.0])), "non_finite"),
        (msg(rotations=q[:-1]), "wrong_size"),
        (msg(positions=np.full((J, 3), np.nan)), "non_finite"),
        (msg(seq=True), "bad_schema"),
        (msg(t=float("nan")), "non_finite"),
        (msg(channels=np.zeros(h.layout.n_channels)), "bad_schema"),  # both forms
        (msg(root_pos=None), "bad_schema"),  # rotations without root_pos
        (msg(root_pos=np.array([1e9, 0.0, 0.0])), "too_far"),  # parse_frame accepts, the daemon's pose limit not
        (msg(rotations=q.tolist()), "ok"),  # lists: left to parse_frame
        (msg(), "ok"),
    ]
    objs = _wire([m for m, _ in cases])
    together = P.parse_frames(objs, h, max_position_m=1e4)
    for (_, want), obj, fr in zip(cases, objs, together):
        if want == "ok":
            assert (fr is None) == isinstance(obj["rotations"], list)
            if fr is not None:
                assert _same_frame(fr, P.parse_frame(obj, h))
        elif want == "too_far":
            assert fr is None and P.parse_frame(obj, h) is not None
        else:
            assert fr is None and _code(P.parse_frame, obj, h) == want, want


def test_frames_of_streams_with_one_frame_layout_parse_together(cmu):
    """Two streams announcing one skeleton share a frame_layout_key; their frames parsed in
    one call keep their own stream ids and equal parse_frame's; another rig's key differs."""
    _, motion = cmu
    h1, h2 = _hello(motion, "s1"), _hello(motion, "s2")
    assert P.frame_layout_key(h1) == P.frame_layout_key(h2)
    other = P.parse_hello(P.decode_raw(P.encode(P.hello_message("s3", motion.skeleton, motion.length_unit_m * 2))))
    assert P.frame_layout_key(other) != P.frame_layout_key(h1)
    local = motion.local_positions_m / motion.length_unit_m
    msgs = [P.frame_message(s, f, f / 30, root_pos=local[f, 0], rotations=motion.local_rotations[f])
            for f in range(5) for s in ("s1", "s2")]  # fmt: skip
    objs = _wire(msgs)
    hellos = [h1 if o["stream"] == "s1" else h2 for o in objs]
    together = P.parse_frames(objs, hellos)
    assert [fr.stream for fr in together] == [o["stream"] for o in objs]
    assert all(_same_frame(a, P.parse_frame(o, h)) for a, o, h in zip(together, objs, hellos))
