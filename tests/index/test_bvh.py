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
