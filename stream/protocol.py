"""The wire schema (version 1): message types, their validation and builders.

Every message is one msgpack map with ``"v": 1`` and ``"type"``. A client
opens a stream with ``hello``, sends ``frame`` messages, and closes it with
``end``. The daemon answers with reports (``best``, ``match``, ``error``, ...)
on its output transports; see docs/streaming.md for the full description.

hello::

    {"v": 1, "type": "hello", "stream": "cam1",
     "skeleton": {"names": [J str], "parents": [J int, -1 for the root],
                  "offsets": [J][3] rest offsets in file units,
                  "channels": [J][str] BVH channel names per joint,
                  "end_sites": [J bool] (optional)},
     "length_unit_m": 0.01, "up_axis": "y", "rate_hz": 120.0}

  or, for VMC-style streams, a Unity humanoid preset instead of "skeleton"::

    {"v": 1, "type": "hello", "stream": "vmc", "preset": "unity_humanoid",
     "joints": [HumanBodyBones names], "offsets": [J][3] (file units), ...}

frame (exactly one of the two pose forms)::

    {"v": 1, "type": "frame", "stream": "cam1", "seq": 17, "t": 0.1417,
     "channels": [C floats]}                    # BVH semantics, announced layout
    {"v": 1, "type": "frame", "stream": "cam1", "seq": 17, "t": 0.1417,
     "root_pos": [3 floats], "rotations": [J][4] local quaternions x, y, z, w,
     "positions": [J][3] (optional) local translations, file units}

end::

    {"v": 1, "type": "end", "stream": "cam1"}

control (docs/streaming.md, "Teaching it live")::

    {"v": 1, "type": "record_start", "stream": "cam1", "label": "jump"}
    {"v": 1, "type": "record_stop", "stream": "cam1"}
    {"v": 1, "type": "reload"}                  # "stream" optional, ignored

hello may also carry the performer's ``body_mass_kg`` (used by the
dynamics instead of the index's) and ``height_m`` (validated, reported).

Float arrays may be msgpack arrays (nested or flat) of numbers, or the
extension type 1 of stream/codec.py (raw little-endian float64 bytes).
Channel semantics are BVH's (stream/channels.py); the Unity preset's bones
are those of stream/unity.py.

This module is the schema: validation (``parse_*``) and builders
(``*_message``). ``encode`` and ``decode_raw`` (stream/codec.py) are
re-exported here so that one import serves a client.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..index.errors import ERROR_CODES, ProtocolError
from ..index.motion import Skeleton
from .channels import ChannelLayout
from .codec import BadExt, decode_raw, encode
from .limits import implausible_poses, safe_repr
from .unity import PRESET as UNITY_PRESET
from .unity import unity_skeleton

__all__ = [
    "VERSION", "MESSAGE_TYPES", "ERROR_CODES", "ProtocolError", "Hello", "Frame", "End",
    "encode", "decode_raw", "parse_envelope", "parse_hello", "parse_frame", "parse_frames", "frame_layout_key",
    "hello_message", "unity_hello_message", "frame_message", "end_message",
    "CONTROL_TYPES", "parse_record_start", "record_start_message", "record_stop_message", "reload_message",
]  # fmt: skip

VERSION = 1
CONTROL_TYPES = ("record_start", "record_stop", "reload")
MESSAGE_TYPES = ("hello", "frame", "end") + CONTROL_TYPES
MAX_LABEL_LEN = 200
BODY_MASS_RANGE_KG = (10.0, 300.0)  # outside: a unit mistake (grams, pounds x 1000), not a performer
HEIGHT_RANGE_M = (0.5, 2.6)
MAX_JOINTS = 1024
MAX_STREAM_ID_LEN = 200


# --------------------------------------------------------------------------- messages


@dataclass(frozen=True)
class Hello:
    """A validated hello: everything needed to decode the stream's frames."""

    stream: str
    skeleton: Skeleton
    up_axis: str
    length_unit_m: float
    rate_hz: float | None
    layout: ChannelLayout
    preset: str | None = None
    raw: dict = field(default_factory=dict, compare=False, repr=False)
    #: the performer's body, when the hello says (None: the index's body mass)
    body_mass_kg: float | None = None
    height_m: float | None = None
    #: for a preset hello: skeleton bone b's rotation is ``rotations[bone_order[b]]``
    #: (the sender lists bones in its own order, the skeleton in hierarchy order)
    bone_order: np.ndarray | None = field(default=None, compare=False, repr=False)

    def same_stream_setup(self, other: Hello) -> bool:
        """True when ``other`` announces the same skeleton, units and axes."""
        a, b = self.skeleton, other.skeleton
        return (
            a.same_hierarchy(b)
            and a.channels == b.channels
            and self.up_axis == other.up_axis
            and self.length_unit_m == other.length_unit_m
            and self.body_mass_kg == other.body_mass_kg
            and self.height_m == other.height_m
        )


@dataclass(frozen=True)
class Frame:
    """A validated frame: local pose in the Motion conventions.

    local_rotations (J, 4) quaternions (x, y, z, w); local_positions_m (J, 3) m.
    """

    stream: str
    seq: int
    t_s: float
    local_rotations: np.ndarray
    local_positions_m: np.ndarray


@dataclass(frozen=True)
class End:
    stream: str


def _req(msg: dict, key: str, stream: str | None) -> Any:
    if key not in msg:
        raise ProtocolError("bad_schema", f"{safe_repr(msg.get('type', 'message'))} lacks field {key!r}", stream)
    return msg[key]


def _float_array(value: Any, shape: tuple[int, ...], what: str, stream: str | None) -> np.ndarray:
    """A float64 array of exactly ``shape`` from a list (nested or flat) or ext 1."""
    if isinstance(value, BadExt):
        raise ProtocolError("bad_schema", f"{what}: {value.why}", stream)
    if isinstance(value, np.ndarray):
        arr = value
    elif isinstance(value, (list, tuple)):
        try:
            arr = np.array(value, dtype=np.float64)
        except (ValueError, TypeError):
            raise ProtocolError("bad_schema", f"{what} must be numbers (ragged or non-numeric array)", stream) from None
        if arr.dtype != np.float64:
            raise ProtocolError("bad_schema", f"{what} must be numbers", stream)
    else:
        raise ProtocolError("bad_schema", f"{what} must be an array of numbers, got {type(value).__name__}", stream)
    n = math.prod(shape)
    if arr.size != n or (arr.ndim > 1 and arr.shape != shape):
        raise ProtocolError(
            "wrong_size", f"{what} has {arr.size} values {list(arr.shape)}, expected {n} {list(shape)}", stream
        )
    arr = arr.reshape(shape)
    if not np.isfinite(arr).all():  # the method: np.all's dispatch costs more than the test on a frame
        bad = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise ProtocolError("non_finite", f"{what} holds a non-finite value at index {bad}", stream)
    return arr


def _number(value: Any, what: str, stream: str | None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProtocolError("bad_schema", f"{what} must be a number, got {type(value).__name__}", stream)
    v = float(value)
    if not math.isfinite(v):
        raise ProtocolError("non_finite", f"{what} is {v}", stream)
    return v


def _stream_id(msg: dict) -> str:
    sid = msg.get("stream")
    if not isinstance(sid, str) or not sid or len(sid) > MAX_STREAM_ID_LEN:
        raise ProtocolError(
            "bad_schema", f"'stream' must be a non-empty string of at most {MAX_STREAM_ID_LEN} characters"
        )
    return sid


def parse_envelope(obj: Any) -> tuple[str, str]:
    """Check version and type of a decoded message; return (type, stream id)."""
    if not isinstance(obj, dict):
        raise ProtocolError("bad_schema", f"a message must be a map, got {type(obj).__name__}")
    v = obj.get("v")
    sid = obj.get("stream") if isinstance(obj.get("stream"), str) else None
    if "v" not in obj:  # a missing field, like any other (docs/streaming.md); bad_version is for v != 1
        raise ProtocolError("bad_schema", f"message lacks field 'v' (the protocol version, {VERSION})", sid)
    if v != VERSION:
        raise ProtocolError(
            "bad_version", f"protocol version {safe_repr(v)} not supported (this daemon speaks v{VERSION})", sid
        )
    mtype = obj.get("type")
    if mtype not in MESSAGE_TYPES:
        raise ProtocolError(
            "unknown_type", f"message type {safe_repr(mtype)} is not one of {', '.join(MESSAGE_TYPES)}", sid
        )
    if mtype == "reload":  # addressed to the daemon, not to a stream
        return mtype, sid or ""
    return mtype, _stream_id(obj)


def parse_record_start(obj: dict, sid: str) -> str:
    """The label of a record_start message (non-empty, at most MAX_LABEL_LEN characters)."""
    label = _req(obj, "label", sid)
    if not isinstance(label, str) or not label.strip() or len(label) > MAX_LABEL_LEN:
        raise ProtocolError(
            "bad_schema", f"record_start 'label' must be a non-empty string of at most {MAX_LABEL_LEN} characters", sid
        )
    return label.strip()


def _body(obj: dict, sid: str) -> tuple[float | None, float | None]:
    """The hello's optional body_mass_kg and height_m, range-checked."""
    out: list[float | None] = []
    for key, (lo, hi), unit in (("body_mass_kg", BODY_MASS_RANGE_KG, "kg"), ("height_m", HEIGHT_RANGE_M, "m")):
        v = obj.get(key)
        if v is not None:
            v = _number(v, key, sid)
            if not lo <= v <= hi:
                raise ProtocolError("bad_value", f"{key} must be within {lo:g}..{hi:g} {unit}, got {v:g}", sid)
        out.append(v)
    return out[0], out[1]


# --------------------------------------------------------------------------- validation


def parse_hello(obj: dict) -> Hello:
    """Validate a decoded hello map and build its Skeleton and channel layout."""
    sid = _stream_id(obj)
    unit = _number(obj.get("length_unit_m", 1.0), "length_unit_m", sid)
    if unit <= 0:
        raise ProtocolError("bad_value", f"length_unit_m must be positive, got {unit}", sid)
    up = obj.get("up_axis", "y")
    if up not in ("y", "z"):
        raise ProtocolError("bad_schema", f"up_axis must be 'y' or 'z', got {safe_repr(up)}", sid)
    rate = obj.get("rate_hz")
    if rate is not None:
        rate = _number(rate, "rate_hz", sid)
        if rate <= 0:
            raise ProtocolError("bad_value", f"rate_hz must be positive, got {rate}", sid)
    mass, height = _body(obj, sid)
    preset = obj.get("preset")
    if preset is not None:
        if preset != UNITY_PRESET:
            raise ProtocolError(
                "bad_skeleton", f"unknown skeleton preset {safe_repr(preset)} (known: {UNITY_PRESET})", sid
            )
        joints = _req(obj, "joints", sid)
        if (
            not isinstance(joints, list)
            or not all(isinstance(n, str) for n in joints)
            or not 0 < len(joints) <= MAX_JOINTS
        ):
            raise ProtocolError("bad_schema", "'joints' must be a non-empty list of bone names", sid)
        offsets = _float_array(_req(obj, "offsets", sid), (len(joints), 3), "offsets", sid) * unit
        try:
            skel, order = unity_skeleton(joints, offsets)
        except ValueError as exc:
            raise ProtocolError("bad_skeleton", f"{UNITY_PRESET}: {exc}", sid) from None
        return Hello(
            sid,
            skel,
            up,
            unit,
            rate,
            ChannelLayout(skel, unit),
            preset,
            obj,
            body_mass_kg=mass,
            height_m=height,
            bone_order=order,
        )
    sk = _req(obj, "skeleton", sid)
    if not isinstance(sk, dict):
        raise ProtocolError("bad_schema", "'skeleton' must be a map", sid)
    names = sk.get("names")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names) or not 0 < len(names) <= MAX_JOINTS:
        raise ProtocolError("bad_schema", f"skeleton.names must be a list of 1..{MAX_JOINTS} strings", sid)
    j = len(names)
    parents = sk.get("parents")
    if not isinstance(parents, list) or not all(isinstance(p, int) and not isinstance(p, bool) for p in parents):
        raise ProtocolError("bad_schema", "skeleton.parents must be a list of integers", sid)
    if len(parents) != j:
        raise ProtocolError("wrong_size", f"skeleton.parents has {len(parents)} entries for {j} joints", sid)
    offsets = _float_array(_req(sk, "offsets", sid), (j, 3), "skeleton.offsets", sid)
    channels = sk.get("channels", [[] for _ in range(j)])
    if not isinstance(channels, list) or not all(
        isinstance(c, list) and all(isinstance(x, str) for x in c) for c in channels
    ):
        raise ProtocolError("bad_schema", "skeleton.channels must be a list of lists of channel names", sid)
    if len(channels) != j:
        raise ProtocolError("wrong_size", f"skeleton.channels has {len(channels)} entries for {j} joints", sid)
    ends = sk.get("end_sites")
    if ends is None:
        has_child = np.zeros(j, bool)
        for p in parents:
            if 0 <= p < j:
                has_child[p] = True
        ends = [not c and not has_child[i] for i, c in enumerate(channels)]
    elif not isinstance(ends, list) or len(ends) != j or not all(isinstance(e, bool) for e in ends):
        raise ProtocolError("bad_schema", f"skeleton.end_sites must be a list of {j} booleans", sid)
    try:
        skel = Skeleton(
            names=tuple(names),
            parents=np.array(parents, dtype=np.int64),
            offsets_m=offsets * unit,
            is_end_site=np.array(ends, dtype=bool),
            channels=tuple(tuple(c) for c in channels),
        )
        layout = ChannelLayout(skel, unit)
    except ValueError as exc:
        raise ProtocolError("bad_skeleton", str(exc), sid) from None
    return Hello(sid, skel, up, unit, rate, layout, None, obj, body_mass_kg=mass, height_m=height)


def parse_frame(obj: dict, hello: Hello) -> Frame:
    """Validate a decoded frame map against its stream's hello."""
    sid = hello.stream
    seq = _req(obj, "seq", sid)
    if isinstance(seq, bool) or not isinstance(seq, int):
        raise ProtocolError("bad_schema", f"seq must be an integer, got {type(seq).__name__}", sid)
    t = _number(_req(obj, "t", sid), "t", sid)
    has_ch = "channels" in obj
    has_q = "rotations" in obj or "root_pos" in obj
    if has_ch == has_q:
        raise ProtocolError("bad_schema", "a frame carries either 'channels' or 'root_pos' + 'rotations'", sid)
    if has_ch:
        ch = _float_array(obj["channels"], (hello.layout.n_channels,), "channels", sid)
        rot, pos = hello.layout.to_local(ch[None])
        return Frame(sid, seq, t, rot[0], pos[0])
    n_rot = _n_rotations(hello)
    root = _float_array(_req(obj, "root_pos", sid), (3,), "root_pos", sid)
    q = _float_array(_req(obj, "rotations", sid), (n_rot, 4), "rotations", sid)
    norms, q = _normalised(q)
    if _off_unit(norms).any():
        bad = int(np.argmax(np.abs(norms - 1.0)))
        raise ProtocolError("bad_value", f"rotation {bad} is not a unit quaternion (norm {norms[bad]:.6g})", sid)
    lp = _float_array(obj["positions"], (n_rot, 3), "positions", sid)[None] if "positions" in obj else None
    rot, pos = _local_pose(hello, root[None], q[None], lp)
    return Frame(sid, seq, t, rot[0], pos[0])


# The quaternion form's conversion, shared by parse_frame (one frame) and parse_frames (a batch) so that
# the two agree bit for bit: the same operations on the same rows, whatever the batch size.

#: a rotation whose quaternion norm is further than this from 1 is rejected (not silently normalised)
UNIT_QUATERNION_TOLERANCE = 1e-3


def _n_rotations(hello: Hello) -> int:
    """How many rotations (and local translations) a quaternion-form frame of ``hello``'s stream carries."""
    return len(hello.bone_order) if hello.bone_order is not None else hello.skeleton.n_joints


def _normalised(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) quaternions -> (their norms (N,), the quaternions divided by them (N, 4))."""
    norms = np.sqrt(np.einsum("ij,ij->i", q, q))
    with np.errstate(divide="ignore", invalid="ignore"):  # a zero norm: the caller rejects that frame
        return norms, q / norms[:, None]


def _off_unit(norms: np.ndarray) -> np.ndarray:
    """True where a quaternion's norm is not 1 within ``UNIT_QUATERNION_TOLERANCE``."""
    return np.abs(norms - 1.0) > UNIT_QUATERNION_TOLERANCE


def _local_pose(
    hello: Hello, root: np.ndarray, rot: np.ndarray, positions: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """k frames' local pose in the Motion conventions from the sender's: ``root`` (k, 3) and
    ``positions`` (k, n, 3) local translations in file units (None: the skeleton's rest offsets),
    ``rot`` (k, n, 4) unit quaternions, both in the sender's bone order (``hello.bone_order``).
    Returns (local rotations (k, J, 4), local positions (k, J, 3) m) in skeleton order."""
    order = hello.bone_order
    if positions is not None:
        pos = positions * hello.length_unit_m
        if order is not None:
            pos = pos[:, order]
    else:
        pos = np.repeat(hello.skeleton.offsets_m[None], len(root), axis=0)
    if order is not None:
        rot = rot[:, order]
    pos[:, 0] = root * hello.length_unit_m
    return rot, pos


_F8 = np.dtype(np.float64)  # what extension 1 decodes to ("<f8" is this instance on little-endian machines)


def frame_layout_key(hello: Hello) -> tuple:
    """What decoding a frame depends on in its hello (sizes, bone order, unit,
    rest offsets, channels): streams with equal keys decode their frames
    identically, so ``parse_frames`` may take their frames together."""
    order = None if hello.bone_order is None else np.asarray(hello.bone_order).tobytes()
    return (hello.skeleton.n_joints, order, hello.length_unit_m, np.asarray(hello.skeleton.offsets_m).tobytes(),
            tuple(hello.layout.channels))  # fmt: skip


def parse_frames(
    objs: list[dict], hello: Hello | list[Hello], max_position_m: float | None = None
) -> list[Frame | None]:
    """``parse_frame`` of many decoded frame maps at once: the frames in the
    plain form (every float array a float64 array, e.g. extension 1; seq an
    int, t a finite float or int) checked and converted with one array
    computation per form, bit for bit as ``parse_frame`` does them one by one.
    ``hello``: the streams' hello, or one per frame (of streams with one
    ``frame_layout_key``). None for a frame not in that form, one
    ``parse_frame`` would reject, or (``max_position_m``) one with a local
    position component beyond it (``limits.implausible_pose``): parse it alone
    for its error. The Frames' arrays are views of arrays shared by the batch."""
    out: list[Frame | None] = [None] * len(objs)
    hellos = hello if isinstance(hello, list) else [hello] * len(objs)
    if not objs:
        return out
    hello = hellos[0]
    n_rot = _n_rotations(hello)
    n_ch = hello.layout.n_channels
    # form -> (positions in objs, then one list per array of the form: every array already flat and float64,
    # so the batch's arrays are one concatenate each): channels; root + rotations; root + rotations + positions
    groups: dict[str, tuple[list[int], ...]] = {"ch": ([], []), "q": ([], [], []), "qp": ([], [], [], [])}
    ch_idx, ch_arr = groups["ch"]
    q_idx, q_root, q_rot = groups["q"]
    qp_idx, qp_root, qp_rot, qp_pos = groups["qp"]
    n_q, n_p = n_rot * 4, n_rot * 3
    nd, f8, isfinite = np.ndarray, _F8, math.isfinite  # this loop runs once per input frame: locals
    for i, obj in enumerate(objs):
        seq, t = obj.get("seq"), obj.get("t")
        if type(seq) is not int or not ((type(t) is float and isfinite(t)) or (type(t) is int and abs(t) < 2**63)):
            continue
        # a plain array: a flat float64 ndarray of the expected size (what extension 1 decodes to); an equal
        # dtype that is not numpy's float64 instance is left to parse_frame
        root, q = obj.get("root_pos"), obj.get("rotations")
        if root is None and q is None:
            ch = obj.get("channels")
            if type(ch) is nd and ch.dtype is f8 and ch.ndim == 1 and ch.size == n_ch and "rotations" not in obj \
                    and "root_pos" not in obj:  # fmt: skip
                ch_idx.append(i)
                ch_arr.append(ch)
        elif "channels" not in obj:
            if not (type(root) is nd and root.dtype is f8 and root.ndim == 1 and root.size == 3
                    and type(q) is nd and q.dtype is f8 and q.ndim == 1 and q.size == n_q):  # fmt: skip
                continue
            lp = obj.get("positions", obj)  # obj: absent (None is a value, which parse_frame rejects)
            if lp is obj:
                q_idx.append(i)
                q_root.append(root)
                q_rot.append(q)
            elif type(lp) is nd and lp.dtype is f8 and lp.ndim == 1 and lp.size == n_p:
                qp_idx.append(i)
                qp_root.append(root)
                qp_rot.append(q)
                qp_pos.append(lp)
    for form, (idx, *arrays) in groups.items():
        if not idx:
            continue
        k = len(idx)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # rejected frames' arithmetic
            if form == "ch":
                ch = np.concatenate(arrays[0]).reshape(k, n_ch)
                ok = np.isfinite(ch).all(axis=1)
                rot, pos = hello.layout.to_local(np.where(ok[:, None], ch, 0.0))
            else:
                root = np.concatenate(arrays[0]).reshape(k, 3)
                q = np.concatenate(arrays[1]).reshape(k * n_rot, 4)
                norms, unit = _normalised(q)
                ok = (
                    np.isfinite(root).all(axis=1)
                    & np.isfinite(q).reshape(k, -1).all(axis=1)
                    & ~_off_unit(norms).reshape(k, n_rot).any(axis=1)
                )
                lp = None
                if form == "qp":
                    lp = np.concatenate(arrays[2]).reshape(k, n_rot, 3)
                    ok &= np.isfinite(lp).reshape(k, -1).all(axis=1)
                rot, pos = _local_pose(hello, root, unit.reshape(k, n_rot, 4), lp)
            if max_position_m is not None:
                ok &= ~implausible_poses(pos, max_position_m)
        rots, poss = list(rot), list(pos)  # the frames' views, made in one call each
        for j in np.flatnonzero(ok).tolist():
            i = idx[j]
            obj = objs[i]
            out[i] = Frame(hellos[i].stream, obj["seq"], float(obj["t"]), rots[j], poss[j])
    return out


def hello_message(
    stream: str,
    skeleton: Skeleton,
    length_unit_m: float = 1.0,
    up_axis: str = "y",
    rate_hz: float | None = None,
    body_mass_kg: float | None = None,
    height_m: float | None = None,
) -> dict:
    """The hello dict announcing ``skeleton`` (offsets sent in file units);
    ``body_mass_kg`` / ``height_m``: the performer's, when known."""
    msg = {
        "v": VERSION,
        "type": "hello",
        "stream": stream,
        "skeleton": {
            "names": list(skeleton.names),
            "parents": [int(p) for p in skeleton.parents],
            "offsets": np.asarray(skeleton.offsets_m) / length_unit_m,
            "channels": [list(c) for c in skeleton.channels],
            "end_sites": [bool(e) for e in skeleton.is_end_site],
        },
        "length_unit_m": float(length_unit_m),
        "up_axis": up_axis,
    }
    if rate_hz is not None:
        msg["rate_hz"] = float(rate_hz)
    if body_mass_kg is not None:
        msg["body_mass_kg"] = float(body_mass_kg)
    if height_m is not None:
        msg["height_m"] = float(height_m)
    return msg


def unity_hello_message(stream: str, joints: list[str], offsets: np.ndarray, length_unit_m: float = 1.0,
                        up_axis: str = "y", rate_hz: float | None = None) -> dict:  # fmt: skip
    """The hello dict of a Unity humanoid stream: bone names (J,) of
    stream.unity.UNITY_BONES in the sender's order, rest offsets (J, 3) in file
    units (our right-handed axes). Frames then send rotations in that order."""
    msg = {"v": VERSION, "type": "hello", "stream": stream, "preset": UNITY_PRESET, "joints": list(joints),
           "offsets": np.asarray(offsets, dtype=np.float64), "length_unit_m": float(length_unit_m),
           "up_axis": up_axis}  # fmt: skip
    if rate_hz is not None:
        msg["rate_hz"] = float(rate_hz)
    return msg


def frame_message(
    stream: str,
    seq: int,
    t_s: float,
    *,
    channels: np.ndarray | None = None,
    root_pos: np.ndarray | None = None,
    rotations: np.ndarray | None = None,
    positions: np.ndarray | None = None,
) -> dict:
    """A frame dict: either ``channels`` (C,) or ``root_pos`` (3,) in file units
    plus ``rotations`` (J, 4) local quaternions (x, y, z, w), optionally
    ``positions`` (J, 3) local translations in file units (row 0 is ignored:
    ``root_pos`` is the root's)."""
    msg: dict[str, Any] = {"v": VERSION, "type": "frame", "stream": stream, "seq": int(seq), "t": float(t_s)}
    if channels is not None:
        msg["channels"] = np.asarray(channels, dtype=np.float64)
    else:
        msg["root_pos"] = np.asarray(root_pos, dtype=np.float64)
        msg["rotations"] = np.asarray(rotations, dtype=np.float64)
        if positions is not None:
            msg["positions"] = np.asarray(positions, dtype=np.float64)
    return msg


def end_message(stream: str) -> dict:
    """The end dict closing ``stream``."""
    return {"v": VERSION, "type": "end", "stream": stream}


def record_start_message(stream: str, label: str) -> dict:
    """Start capturing ``stream``'s incoming frames as a new motion labelled ``label``."""
    return {"v": VERSION, "type": "record_start", "stream": stream, "label": label}


def record_stop_message(stream: str) -> dict:
    """Stop capturing ``stream``: the daemon saves the motion, adds it to the index and reloads."""
    return {"v": VERSION, "type": "record_stop", "stream": stream}


def reload_message() -> dict:
    """Ask the daemon to re-read its index file and serve it (streams go on)."""
    return {"v": VERSION, "type": "reload"}
