"""BVH reader/writer: hand-computed kinematics, real files, round trips, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.index.rotations import rx as _rx
from tests.index.rotations import ry as _ry
from tests.index.rotations import rz as _rz
from torquematch.index.bvh import infer_length_unit, read_bvh, skeleton_span, write_bvh
from torquematch.index.errors import MotionFormatError
from torquematch.index.kinematics import forward_kinematics, quat_to_matrix

_ELEM = {"X": _rx, "Y": _ry, "Z": _rz}


def _euler(order: str, angles) -> np.ndarray:
    """Intrinsic product in channel order, by hand: 'ZXY' -> Rz Rx Ry."""
    m = np.eye(3)
    for axis, a in zip(order, angles):
        m = m @ _ELEM[axis](a)
    return m


def _three_joint_bvh(order: str, frames: list[dict]) -> str:
    rot = " ".join(f"{a}rotation" for a in order)
    lines = [
        "HIERARCHY",
        "ROOT hips",
        "{",
        "\tOFFSET 0 0 0",
        f"\tCHANNELS 6 Xposition Yposition Zposition {rot}",
        "\tJOINT spine",
        "\t{",
        "\t\tOFFSET 0.1 0.2 0.3",
        f"\t\tCHANNELS 6 {rot} Zposition Xposition Yposition",  # position channels after rotations
        "\t\tJOINT head",
        "\t\t{",
        "\t\t\tOFFSET 0.0 0.5 0.1",
        f"\t\t\tCHANNELS 3 {rot}",
        "\t\t\tEnd Site",
        "\t\t\t{",
        "\t\t\t\tOFFSET 0.0 0.2 0.05",
        "\t\t\t}",
        "\t\t}",
        "\t}",
        "}",
        "MOTION",
        f"Frames: {len(frames)}",
        "Frame Time: 0.0333333",
    ]
    for fr in frames:
        vals = list(fr["root_p"]) + list(fr["root_r"]) + list(fr["spine_r"])
        vals += [fr["spine_p"][2], fr["spine_p"][0], fr["spine_p"][1]] + list(fr["head_r"])
        lines.append(" ".join(repr(float(v)) for v in vals))
    return "\r\n".join(lines) + "\r\n"


@pytest.mark.parametrize("order", ["ZXY", "XYZ", "YZX", "ZYX"])
def test_hand_computed_world_positions(tmp_path: Path, order: str) -> None:
    rng = np.random.default_rng(len(order) + ord(order[0]))
    frames = [
        {
            "root_p": rng.uniform(-1, 1, 3),
            "root_r": rng.uniform(-170, 170, 3),
            "spine_r": rng.uniform(-170, 170, 3),
            "spine_p": rng.uniform(-0.5, 0.5, 3),
            "head_r": rng.uniform(-170, 170, 3),
        }
        for _ in range(4)
    ]
    path = tmp_path / f"three_{order}.bvh"
    path.write_text(_three_joint_bvh(order, frames), newline="")
    motion = read_bvh(path, length_unit_m=1.0)
    assert motion.skeleton.names == ("hips", "spine", "head", "head_end")
    assert motion.skeleton.is_end_site.tolist() == [False, False, False, True]
    assert motion.rate_hz == 30.0
    assert motion.metadata["length_unit_inferred"] is False
    pos, _ = forward_kinematics(motion)
    for f, fr in enumerate(frames):
        r0 = _euler(order, fr["root_r"])
        r1 = r0 @ _euler(order, fr["spine_r"])
        r2 = r1 @ _euler(order, fr["head_r"])
        x0 = fr["root_p"]
        x1 = x0 + r0 @ fr["spine_p"]  # position channels replace the OFFSET
        x2 = x1 + r1 @ np.array([0.0, 0.5, 0.1])
        x3 = x2 + r2 @ np.array([0.0, 0.2, 0.05])
        np.testing.assert_allclose(pos[f], np.stack([x0, x1, x2, x3]), atol=1e-9)
        np.testing.assert_allclose(
            quat_to_matrix(motion.local_rotations[f, 1]), _euler(order, fr["spine_r"]), atol=1e-12
        )


def test_unit_inference() -> None:
    assert infer_length_unit(200.0)[0] == "cm"
    assert infer_length_unit(2.1)[0] == "m"
    assert infer_length_unit(85.0)[0] == "inch"
    assert infer_length_unit(1900.0)[0] == "mm"
    # span = longest leaf-to-leaf path: 1 + 2 via the root, not 1 + 2 + 3
    parents = np.array([-1, 0, 1, 0])
    offsets = np.array([[0, 0, 0], [0, 1, 0], [0, 3, 0], [0, -2, 0]], float)
    assert skeleton_span(parents, offsets) == pytest.approx(6.0)


def test_cmu_sample_is_centimetres(sample_dir: Path) -> None:
    motion = read_bvh(sample_dir / "cmu" / "02_01.bvh")
    assert motion.length_unit_m == 0.01 and motion.metadata["length_unit_inferred"] is True
    assert motion.up_axis == "y" and motion.rate_hz == 120.0
    assert motion.n_frames == motion.metadata["frames_declared"] == 344
    pos, _ = forward_kinematics(motion)
    sk = motion.skeleton
    # a standing ~1.5-1.9 m person: hip ~0.85 m above the feet
    feet = min(pos[0, sk.index("lFoot_end"), 1], pos[0, sk.index("rFoot_end"), 1])
    assert 1.4 < pos[0, sk.index("head"), 1] - feet + 0.15 < 1.95
    assert 0.75 < pos[0, 0, 1] - feet < 1.0


def _bvh_files(sample_dir: Path, shared: Path | None) -> list[Path]:
    files = sorted((sample_dir / "cmu").glob("*.bvh"))
    if shared is not None:
        files += sorted((shared / "cmu").glob("*.bvh")) + sorted((shared / "bandai").glob("*.bvh"))
    return files


def _check_bone_lengths(motion) -> None:
    pos, _ = forward_kinematics(motion)
    par = motion.skeleton.parents
    lengths = np.linalg.norm(pos[:, 1:] - pos[:, par[1:]], axis=2)
    # joints whose translation channels really move them are not rigid bones
    lp = motion.local_positions_m[:, 1:]
    moving = np.any(np.ptp(lp, axis=0) > 1e-9, axis=1)
    assert moving.sum() <= 1, f"{motion.name}: translating joints {np.array(motion.skeleton.names[1:])[moving]}"
    np.testing.assert_allclose(lengths[:, ~moving] - lengths[:1, ~moving], 0.0, atol=1e-6)


def test_sample_bvh_files_load(sample_dir: Path) -> None:
    files = _bvh_files(sample_dir, None)
    assert len(files) == 9
    for f in files:
        m = read_bvh(f)
        assert m.n_frames > 0 and m.metadata["problems"] == []
        assert np.all(np.isfinite(m.local_rotations))
        _check_bone_lengths(m)


def test_shared_bvh_files_load(shared_data: Path) -> None:
    files = sorted((shared_data / "cmu").glob("*.bvh")) + sorted((shared_data / "bandai").glob("*.bvh"))
    assert len(files) >= 9 + 16
    for f in files:
        m = read_bvh(f)
        assert m.length_unit_m == 0.01, f
        assert m.up_axis == "y"
        _check_bone_lengths(m)
        if "bandai" in str(f):
            assert m.rate_hz == 30.0 and m.skeleton.n_joints == 27  # 22 joints + 5 end sites
            assert all(len(c) == 6 for c, e in zip(m.skeleton.channels, m.skeleton.is_end_site) if not e)


def _assert_same_motion(a, b, precision: int) -> None:
    tol = 10.0**-precision
    pa, _ = forward_kinematics(a)
    pb, _ = forward_kinematics(b)
    # printed lengths have `precision` decimals in file units; angles are printed in
    # degrees too, and a 5e-7 deg error on ~100-unit lever arms adds up along a chain
    np.testing.assert_allclose(pa / a.length_unit_m, pb / b.length_unit_m, atol=50 * tol)
    np.testing.assert_allclose(pa, pb, atol=tol)  # metres
    np.testing.assert_allclose(quat_to_matrix(a.local_rotations), quat_to_matrix(b.local_rotations), atol=tol)
    assert a.skeleton.names == b.skeleton.names
    assert a.rate_hz == pytest.approx(b.rate_hz, rel=1e-6)


def _round_trip(path: Path, tmp_path: Path):
    """Read, write, read again: the source channel layout and the motion survive."""
    a = read_bvh(path)
    write_bvh(a, tmp_path / "rt.bvh")
    b = read_bvh(tmp_path / "rt.bvh")
    assert b.skeleton.channels == a.skeleton.channels
    _assert_same_motion(a, b, 6)
    return a


def test_round_trip_cmu(sample_dir: Path, tmp_path: Path) -> None:
    a = _round_trip(sample_dir / "cmu" / "09_01.bvh", tmp_path)
    write_bvh(a, tmp_path / "rt3.bvh", precision=3)
    _assert_same_motion(a, read_bvh(tmp_path / "rt3.bvh"), 3)


def test_round_trip_bandai(shared_data: Path, tmp_path: Path) -> None:
    _round_trip(shared_data / "bandai" / "dataset-2_walk_normal_001.bvh", tmp_path)


def test_more_frame_lines_than_declared_is_a_problem(tmp_path: Path) -> None:
    text = _three_joint_bvh(
        "ZXY",
        [{"root_p": [0, 1, 0], "root_r": [0, 0, 0], "spine_r": [1, 2, 3], "spine_p": [0, 1, 0], "head_r": [0, 0, 0]}]
        * 3,
    )
    text = text.replace("Frames: 3", "Frames:\t2").replace("Frame Time: 0.0333333", "Frame Time:0.01\r\n\r\n")
    p = tmp_path / "extra.bvh"
    p.write_text(text, newline="")
    m = read_bvh(p, length_unit_m=1.0)
    assert m.n_frames == 3 and m.rate_hz == 100.0
    assert "3 frame lines found" in m.metadata["problems"][0]


_GOOD = _three_joint_bvh(
    "ZXY",
    [{"root_p": [0, 1, 0], "root_r": [0, 0, 0], "spine_r": [1, 2, 3], "spine_p": [0, 1, 0], "head_r": [0, 0, 0]}] * 3,
)


def _line_of(text: str, needle: str) -> int:
    return next(i for i, l in enumerate(text.split("\n"), 1) if needle in l)


@pytest.mark.parametrize(
    "case,edit,expect",
    [
        (
            "keyword",
            lambda t: t.replace("\tOFFSET 0.1 0.2 0.3", "\tOFSET 0.1 0.2 0.3"),
            ("unknown keyword 'OFSET'", "OFSET"),
        ),
        ("number", lambda t: t.replace("OFFSET 0.0 0.5 0.1", "OFFSET 0.0 0,5 0.1"), ("'0,5'", "0,5")),
        (
            "channels",
            lambda t: t.replace("CHANNELS 3 Zrotation", "CHANNELS 3 Qrotation"),
            ("unknown channel", "Qrotation"),
        ),
        (
            "braces",
            lambda t: t.replace("\t\t\t}\r\n\t\t}\r\n\t}\r\n}", "\t\t\t}\r\n\t\t}\r\n\t}\r\n}\r\n}"),
            ("unbalanced braces", None),
        ),
        (
            "braces_missing",
            lambda t: t.replace("\t}\r\n}\r\nMOTION", "\t}\r\nMOTION"),
            ("HIERARCHY ends before the '}' closing joint 'hips'", None),
        ),
        ("missing_motion", lambda t: t[: t.index("MOTION")], ("no 'MOTION'", None)),
        ("truncated", lambda t: t[: t.rindex("0.0 1.0")], ("expected 15 channel values, found", "LAST")),
        ("short_frames", lambda t: t.replace("Frames: 3", "Frames: 5"), ("'Frames: 5' was declared", "LAST")),
        ("value", lambda t: t.replace("1.0 2.0 3.0", "1.0 2.x 3.0", 1), ("not a finite number: '2.x'", "2.x")),
        ("frame_time", lambda t: t.replace("Frame Time: 0.0333333", "Frame Time: fast"), ("Frame Time", "fast")),
        ("empty", lambda t: "\r\n  \r\n", ("empty file", None)),
    ],
)
def test_malformed_bvh_names_file_and_line(tmp_path: Path, case, edit, expect) -> None:
    text = edit(_GOOD)
    p = tmp_path / f"bad_{case}.bvh"
    p.write_text(text, newline="")
    with pytest.raises(MotionFormatError) as info:
        read_bvh(p, length_unit_m=1.0)
    msg = str(info.value)
    assert str(p) in msg and expect[0] in msg, msg
    assert info.value.line is not None
    if expect[1] == "LAST":
        assert info.value.line == len(text.rstrip().split("\n")), msg
    elif expect[1] is not None:
        assert info.value.line == _line_of(text, expect[1]), msg


@pytest.mark.parametrize("order", ["ZXY", "XYZ", "YZX", "ZYX", "XZY", "YXZ", "ZXZ", "YX", "Z"])
def test_euler_to_quat_matches_scipy(order: str) -> None:
    from scipy.spatial.transform import Rotation

    from torquematch.index.bvh import euler_to_quat

    a = np.random.default_rng(7).uniform(-360, 360, size=(50, 2, len(order)))
    expected = Rotation.from_euler(order, a.reshape(-1, len(order)), degrees=True).as_matrix().reshape(50, 2, 3, 3)
    np.testing.assert_allclose(quat_to_matrix(euler_to_quat(order, a)), expected, atol=1e-12)


def test_z_up_rest_pose_is_detected(tmp_path: Path) -> None:
    text = _GOOD.replace("OFFSET 0.1 0.2 0.3", "OFFSET 0.1 0.0 0.5").replace("OFFSET 0.0 0.5 0.1", "OFFSET 0.0 0.1 0.5")
    text = text.replace("OFFSET 0.0 0.2 0.05", "OFFSET 0.0 0.05 0.2")
    p = tmp_path / "zup.bvh"
    p.write_text(text, newline="")
    assert read_bvh(p, length_unit_m=1.0).up_axis == "z"
    p.write_text(_GOOD, newline="")
    assert read_bvh(p, length_unit_m=1.0).up_axis == "y"


def test_writer_keeps_or_extends_short_rotation_layouts(tmp_path: Path) -> None:
    text = "\n".join(
        [
            "HIERARCHY",
            "ROOT r",
            "{",
            "OFFSET 0 0 0",
            "CHANNELS 3 Xposition Yposition Zposition",
            "JOINT a",
            "{",
            "OFFSET 0 1 0",
            "CHANNELS 1 Zrotation",
            "JOINT b",
            "{",
            "OFFSET 0 1 0",
            "CHANNELS 2 Xrotation Yrotation",
            "End Site",
            "{",
            "OFFSET 0 1 0",
            "}",
            "}",
            "}",
            "}",
            "MOTION",
            "Frames: 2",
            "Frame Time: 0.5",
            "0 0 0 10 20 30",
            "1 2 3 -40 50 -60",
            "",
        ]
    )
    src = tmp_path / "short.bvh"
    src.write_text(text)
    a = read_bvh(src, length_unit_m=1.0)
    write_bvh(a, tmp_path / "same.bvh")
    b = read_bvh(tmp_path / "same.bvh", length_unit_m=1.0)
    assert b.skeleton.channels == a.skeleton.channels  # representable: layout kept
    _assert_same_motion(a, b, 6)
    # a general rotation on the 1-channel joint (and a rotated root) needs 3 channels
    a.local_rotations[:, 1] = [0.1, 0.2, 0.3, 0.9273618495495703]
    a.local_rotations[:, 0] = [0.0, 0.0, 0.6, 0.8]
    write_bvh(a, tmp_path / "more.bvh")
    c = read_bvh(tmp_path / "more.bvh", length_unit_m=1.0)
    assert c.skeleton.channels[1] == ("Zrotation", "Xrotation", "Yrotation")
    assert c.skeleton.channels[0] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
    _assert_same_motion(a, c, 6)


# --------------------------------------------------------------------------
# The fast frame parser (numpy's C reader) against the checked one


def _force_checked(monkeypatch) -> None:
    """Every file through ``_parse_frames_checked``: no byte counts as plain."""
    from torquematch.index import bvh

    monkeypatch.setattr(bvh, "_PLAIN_FRAME_BYTES", b"")


def _counting_checked(monkeypatch) -> list:
    from torquematch.index import bvh

    calls = []
    real = bvh._parse_frames_checked
    monkeypatch.setattr(bvh, "_parse_frames_checked", lambda *a: calls.append(1) or real(*a))
    return calls


def _frames_block(text: str) -> tuple[str, str]:
    i = text.index("Frame Time")
    i = text.index("\n", i) + 1
    return text[:i], text[i:]


_FRAMES = [
    {
        "root_p": [0.5 * k, 1.0 + 0.01 * k, -0.25],
        "root_r": [3.0 * k, -1.5, 0.75 * k],
        "spine_r": [1.25, 2.0 + k, -3.0],
        "spine_p": [0.0, 1.0, 1e-3 * k],
        "head_r": [-10.0 * k, 0.0, 45.5],
    }
    for k in range(5)
]
_VARIED = _three_joint_bvh("ZXY", _FRAMES)


@pytest.mark.parametrize(
    "case,edit",
    [
        ("crlf", lambda t: t),
        ("lf", lambda t: t.replace("\r\n", "\n")),
        ("tabs", lambda t: (lambda h, f: h + f.replace(" ", "\t "))(*_frames_block(t))),
        ("blank_lines", lambda t: (lambda h, f: h + "\r\n" + f.replace("\r\n", "\r\n  \r\n"))(*_frames_block(t))),
        ("no_final_newline", lambda t: t.rstrip()),
        ("exponents_signs", lambda t: t.replace("0.001", "1E-3").replace("1.25", "+1.25e0").replace("0.5 ", ".5 ")),
        ("extra_frames", lambda t: t.replace("Frames: 5", "Frames: 3")),
    ],
)
def test_fast_frame_parser_reads_what_the_checked_one_reads(tmp_path: Path, monkeypatch, case, edit) -> None:
    """Plain decimal frames take numpy's reader and give the checked parser's
    values to the bit, and the same metadata (problems included)."""
    p = tmp_path / f"{case}.bvh"
    p.write_text(edit(_VARIED), newline="")
    calls = _counting_checked(monkeypatch)
    fast = read_bvh(p, length_unit_m=1.0)
    assert not calls, "plain frames went through the checked parser"
    monkeypatch.undo()
    _force_checked(monkeypatch)
    checked = read_bvh(p, length_unit_m=1.0)
    assert fast.n_frames == checked.n_frames == 5
    assert fast.local_rotations.tobytes() == checked.local_rotations.tobytes()
    assert fast.local_positions_m.tobytes() == checked.local_positions_m.tobytes()
    assert fast.metadata == checked.metadata


def _edit_frame_line(k: int, edit):
    """Apply ``edit`` to frame line k (0-based) of a BVH text."""

    def apply(text: str) -> str:
        head, frames = _frames_block(text)
        lines = frames.split("\r\n")
        lines[k] = edit(lines[k])
        return head + "\r\n".join(lines)

    return apply


@pytest.mark.parametrize(
    "case,edit,expect",
    [
        ("two_points", _edit_frame_line(2, lambda l: l.replace("1.25", "1.2.5")), "not a finite number: '1.2.5'"),
        ("bare_exponent", _edit_frame_line(1, lambda l: l.replace("-0.25", "-0.25e")), "not a finite number"),
        ("overflow", _edit_frame_line(3, lambda l: l.replace("45.5", "1e999")), "not a finite number: '1e999'"),
        ("short_line", _edit_frame_line(2, lambda l: l.rsplit(" ", 1)[0]), "expected 15 channel values, found 14"),
        ("long_line", _edit_frame_line(4, lambda l: l + " 7.0"), "expected 15 channel values, found 16"),
        (
            "every_line_short",
            lambda t: "\r\n".join(
                l.rsplit(" ", 1)[0] if l[:1].isdigit() or l[:1] == "-" else l for l in t.split("\r\n")
            ),
            "expected 15 channel values",
        ),
        ("truncated", lambda t: t[: t.rindex("45.5")], "expected 15 channel values, found"),
        ("short_frames", lambda t: t.replace("Frames: 5", "Frames: 9"), "'Frames: 9' was declared"),
    ],
)
def test_malformed_frames_same_error_from_either_parser(tmp_path: Path, monkeypatch, case, edit, expect) -> None:
    """A malformed MOTION line (made only of number characters, so that the fast
    reader is tried first) gives the checked parser's error: file, frame, line."""
    text = edit(_VARIED)
    p = tmp_path / f"bad_{case}.bvh"
    p.write_text(text, newline="")
    with pytest.raises(MotionFormatError) as fast:
        read_bvh(p, length_unit_m=1.0)
    _force_checked(monkeypatch)
    with pytest.raises(MotionFormatError) as checked:
        read_bvh(p, length_unit_m=1.0)
    assert str(fast.value) == str(checked.value) and fast.value.line == checked.value.line
    assert str(p) in str(fast.value) and expect in str(fast.value), str(fast.value)
    assert fast.value.line is not None and fast.value.line > _line_of(text, "Frame Time")


def test_lone_carriage_return_inside_a_frame_line_is_still_a_blank(tmp_path: Path, monkeypatch) -> None:
    """numpy's reader refuses a CR inside a line; the checked parser (the fallback)
    reads it as the blank it always was."""
    p = tmp_path / "cr.bvh"
    p.write_text(_edit_frame_line(1, lambda l: l.replace(" ", "\r", 1))(_VARIED), newline="")
    got = read_bvh(p, length_unit_m=1.0)
    q = tmp_path / "plain.bvh"
    q.write_text(_VARIED, newline="")
    assert got.local_rotations.tobytes() == read_bvh(q, length_unit_m=1.0).local_rotations.tobytes()


def test_hierarchy_cache_gives_each_file_its_own_lists(tmp_path: Path) -> None:
    """Files of one rig share a parsed hierarchy; one file's problems (extra
    frames) do not leak into the next one's metadata."""
    extra = tmp_path / "extra.bvh"
    extra.write_text(_VARIED.replace("Frames: 5", "Frames: 3"), newline="")
    plain = tmp_path / "plain.bvh"
    plain.write_text(_VARIED, newline="")
    assert read_bvh(extra, length_unit_m=1.0).metadata["problems"]
    assert read_bvh(plain, length_unit_m=1.0).metadata["problems"] == []
    a, b = read_bvh(plain, length_unit_m=1.0), read_bvh(plain, length_unit_m=2.0)
    assert np.array_equal(a.skeleton.offsets_m * 2.0, b.skeleton.offsets_m)
