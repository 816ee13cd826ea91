"""ASF/AMC reader: hand-computed bones, rest-pose oracle, real files, errors."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from tests.index.rotations import rx as _rx
from tests.index.rotations import ry as _ry
from torquematch.index.asfamc import SkeletonNotFoundError, find_asf, read_amc, read_asf
from torquematch.index.bvh import read_bvh, write_bvh
from torquematch.index.errors import MotionFormatError
from torquematch.index.kinematics import forward_kinematics, quat_to_matrix

INCH = 0.0254


_ASF = """# tiny skeleton
:version 1.10
:name tiny
:units
  mass 1.0
  length 0.5
  angle deg
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name upper
     direction 1 0 0
     length 1.0
     axis 0 0 90 XYZ
    dof rx
    limits (-180.0 180.0)
  end
  begin
     id 2
     name lower
     direction 1 0 0
     length 2.0
     axis 90 0 0 XYZ
    dof rz rx
    limits (-180.0 180.0)
           (-180.0 180.0)
  end
:hierarchy
  begin
    root upper
    upper lower
  end
"""

_AMC = """# tiny motion
:FULLY-SPECIFIED
:DEGREES
1
root 1 2 3 0 0 0
upper 30
lower 45 20
2
root 1 2 3 0 90 0
upper 0
lower 0 0
"""


def _write(tmp: Path, name: str, text: str, crlf: bool = True) -> Path:
    p = tmp / name
    p.write_bytes(text.replace("\n", "\r\n" if crlf else "\n").encode("latin-1"))
    return p


def test_hand_computed_two_bones(tmp_path: Path) -> None:
    asf = _write(tmp_path, "tiny.asf", _ASF)
    amc = _write(tmp_path, "tiny_01.amc", _AMC)
    assert find_asf(amc) == asf  # <subject>_<trial>.amc -> <subject>.asf
    m = read_amc(amc, rate_hz=60.0)
    unit = INCH / 0.5
    assert m.length_unit_m == pytest.approx(unit) and m.rate_hz == 60.0
    assert m.skeleton.names == ("root", "upper", "lower", "lower_end")
    pos, rot = forward_kinematics(m)
    # frame 1, by hand: C_upper = Rz(90), so C Rx(30) C^-1 = Ry(30);
    # C_lower = Rx(90): C Rz(45) C^-1 = Ry(-45), C Rx(20) C^-1 = Rx(20);
    # dof order "rz rx": rz applied first -> M = Rx(20) Rz(45).
    root = np.array([1.0, 2.0, 3.0])
    g_upper = _ry(30)
    g_lower = g_upper @ _rx(20) @ _ry(-45)
    end_upper = root + g_upper @ np.array([1.0, 0, 0])
    end_lower = end_upper + g_lower @ np.array([2.0, 0, 0])
    np.testing.assert_allclose(pos[0] / unit, [root, root, end_upper, end_lower], atol=1e-9)
    np.testing.assert_allclose(quat_to_matrix(rot[0, 2]), g_lower, atol=1e-12)
    # frame 2: only the root turns 90 deg about y: the chain along x swings to -z
    np.testing.assert_allclose(pos[1, 3] / unit, root + np.array([0, 0, -3.0]), atol=1e-9)


def test_radians_and_root_order(tmp_path: Path) -> None:
    asf = _write(tmp_path, "t.asf", _ASF.replace("order TX TY TZ RX RY RZ", "order RY TX TY TZ RX RZ"), crlf=False)
    amc = _write(tmp_path, "t_1.amc", ":RADIANS\n1\nroot %r 1 2 3 0 0\nupper 0\nlower 0 0\n" % (np.pi / 2), crlf=False)
    pos, _ = forward_kinematics(read_amc(amc, asf))
    np.testing.assert_allclose(pos[0, 3] / (INCH / 0.5), [1, 2, 0], atol=1e-9)


def _asf_bones_by_regex(path: Path) -> dict[str, tuple[np.ndarray, float]]:
    """Independent oracle: direction and length of each bone, by regex."""
    text = path.read_bytes().decode("latin-1")
    out = {}
    for block in re.findall(r"begin(.*?)end", text.split(":bonedata")[1].split(":hierarchy")[0], re.S):
        name = re.search(r"name\s+(\S+)", block).group(1)
        d = np.array(re.search(r"direction\s+(\S+)\s+(\S+)\s+(\S+)", block).groups(), float)
        length = float(re.search(r"length\s+(\S+)", block).group(1))
        out[name] = (d, length)
    return out


def test_rest_pose_matches_asf_directions(sample_dir: Path, tmp_path: Path) -> None:
    asf = sample_dir / "hdm05" / "HDM_bd.asf"
    skel, info = read_asf(asf)
    lines = ["1"] + [f"{b} " + " ".join(["0"] * len(info.bones[b].dof)) for b in info.bones if info.bones[b].dof]
    amc = _write(tmp_path, "zero.amc", "\n".join(["1", "root 0 0 0 0 0 0"] + lines[1:]) + "\n")
    m = read_amc(amc, asf)
    pos, _ = forward_kinematics(m)
    pos = pos[0] / m.length_unit_m
    bones = _asf_bones_by_regex(asf)
    assert len(bones) == 30  # + root = the 31 of the README
    names = skel.names
    for j, name in enumerate(names):
        bone = name[:-4] if skel.is_end_site[j] else None
        if bone is None:
            continue
        d, length = bones[bone]
        start = pos[names.index(bone)]
        np.testing.assert_allclose(pos[j], start + d / np.linalg.norm(d) * length, atol=1e-9)
    # ... and every child bone starts where its parent ends
    for parent, kids in info.children.items():
        if parent == "root":
            continue
        d, length = bones[parent]
        for k in kids:
            np.testing.assert_allclose(
                pos[names.index(k)], pos[names.index(parent)] + d / np.linalg.norm(d) * length, atol=1e-9
            )


def _check_amc(m) -> None:
    pos, _ = forward_kinematics(m)
    par = m.skeleton.parents
    lengths = np.linalg.norm(pos[:, 1:] - pos[:, par[1:]], axis=2)
    np.testing.assert_allclose(lengths - lengths[:1], 0.0, atol=1e-6)
    # an adult stands at some point: head top 1.4-2.0 m above the lowest toe
    names = m.skeleton.names
    toes = np.minimum(pos[:, names.index("ltoes_end"), 1], pos[:, names.index("rtoes_end"), 1])
    h = np.max(pos[:, names.index("head_end"), 1] - toes)
    assert 1.4 < h < 2.0, (m.name, h)


def test_sample_amc_files_load(sample_dir: Path) -> None:
    files = sorted((sample_dir / "hdm05").glob("*.amc"))
    assert len(files) == 24
    for f in files:
        m = read_amc(f)
        assert m.metadata["actor"] in ("bd", "bk", "dg") and m.metadata["label"] in f.name
        assert m.rate_hz == 120.0 and m.metadata["problems"] == [] and m.metadata["fully_specified"]
        assert m.length_unit_m == pytest.approx(INCH / 0.45)
        _check_amc(m)


def test_shared_hdm05_files_load(shared_data: Path) -> None:
    files = sorted((shared_data / "hdm05").glob("*.amc"))
    assert len(files) == 189
    labels = set()
    for f in files:
        m = read_amc(f)
        labels.add(m.metadata["label"])
        _check_amc(m)
    assert len(labels) == 11


def test_amc_to_bvh_round_trip(sample_dir: Path, tmp_path: Path) -> None:
    a = read_amc(sample_dir / "hdm05" / "HDM_dg_kickLFront1Reps_017_120.amc")
    write_bvh(a, tmp_path / "kick.bvh")
    b = read_bvh(tmp_path / "kick.bvh", length_unit_m=a.length_unit_m)
    assert b.skeleton.names == a.skeleton.names and b.rate_hz == 120.0
    pa, _ = forward_kinematics(a)
    pb, _ = forward_kinematics(b)
    np.testing.assert_allclose(pa / a.length_unit_m, pb / b.length_unit_m, atol=1e-4)
    np.testing.assert_allclose(quat_to_matrix(a.local_rotations), quat_to_matrix(b.local_rotations), atol=1e-6)


def test_rate_and_metadata(sample_dir: Path) -> None:
    f = sample_dir / "hdm05" / "HDM_bk_squat1Reps_019_120.amc"
    m = read_amc(f, rate_hz=60.0)
    assert m.rate_hz == 60.0 and m.metadata["label"] == "squat1Reps" and m.metadata["actor"] == "bk"
    assert m.metadata["name"] == f.stem and m.metadata["length_unit_inferred"] is False


def test_find_asf_ambiguous_and_unique(sample_dir: Path, tmp_path: Path) -> None:
    hdm = sample_dir / "hdm05"
    assert find_asf(hdm / "HDM_dg_squat1Reps_033_120.amc").name == "HDM_dg.asf"
    amc = _write(tmp_path, "walk.amc", _AMC)
    for n in ("a.asf", "b.asf"):
        _write(tmp_path, n, _ASF)
    with pytest.raises(SkeletonNotFoundError) as info:
        find_asf(amc)
    assert "a.asf" in str(info.value) and "b.asf" in str(info.value) and "--skeleton" in str(info.value)
    (tmp_path / "b.asf").unlink()
    assert find_asf(amc) == tmp_path / "a.asf"


def test_absent_bone_holds_last_value(tmp_path: Path) -> None:
    asf = _write(tmp_path, "t.asf", _ASF)
    amc = _write(tmp_path, "t_1.amc", "1\nroot 0 0 0 0 0 0\nupper 30\nlower 1 2\n2\nroot 0 0 0 0 0 0\nlower 3 4\n")
    m = read_amc(amc, asf)
    np.testing.assert_allclose(m.local_rotations[1, 1], m.local_rotations[0, 1])
    assert any("'upper' absent from 1 frames" in p for p in m.metadata["problems"])


def _line(text: str, needle: str) -> int:
    return next(i for i, l in enumerate(text.split("\n"), 1) if needle in l)


@pytest.mark.parametrize(
    "case,edit,needle,expect",
    [
        ("keyword", lambda t: t.replace("     length 2.0", "     lenght 2.0"), "lenght", "unknown keyword 'lenght'"),
        (
            "number",
            lambda t: t.replace("direction 1 0 0\n     length 2.0", "direction 1 O 0\n     length 2.0"),
            "1 O 0",
            "not a number: 'O'",
        ),
        (
            "limits",
            lambda t: t.replace("    limits (-180.0 180.0)\n           (-180.0 180.0)", "    limits (-180.0 180.0)"),
            "LAST_LIMITS",
            "2 dof but 1 limits",
        ),
        ("truncated", lambda t: t[: t.index("    dof rz rx")], None, "file ends inside the bone"),
        ("section", lambda t: t.replace(":hierarchy", ":hierachy"), ":hierachy", "unknown keyword ':hierachy'"),
    ],
)
def test_malformed_asf(tmp_path: Path, case, edit, needle, expect) -> None:
    text = edit(_ASF)
    p = _write(tmp_path, f"bad_{case}.asf", text, crlf=False)
    with pytest.raises(MotionFormatError) as info:
        read_asf(p)
    msg = str(info.value)
    assert str(p) in msg and expect in msg, msg
    if needle is None:
        assert info.value.line == len(text.split("\n")), msg
    elif needle == "LAST_LIMITS":
        assert info.value.line == max(i for i, l in enumerate(text.split("\n"), 1) if "limits" in l), msg
    else:
        assert info.value.line == _line(text, needle), msg


@pytest.mark.parametrize(
    "case,edit,needle,expect",
    [
        ("count", lambda t: t.replace("lower 45 20", "lower 45"), "lower 45", "expected 2 values (its dof), found 1"),
        ("number", lambda t: t.replace("upper 30", "upper 3O"), "upper 3O", "not a number: '3O'"),
        ("bone", lambda t: t.replace("upper 0\n", "uper 0\n"), "uper 0", "unknown bone 'uper'"),
        ("keyword", lambda t: t.replace(":DEGREES", ":DEGREE"), ":DEGREE", "unknown keyword ':DEGREE'"),
        ("truncated", lambda t: t[: t.rindex(" 0 0")], "lower 0", "expected 2 values (its dof), found 0"),
    ],
)
def test_malformed_amc(tmp_path: Path, case, edit, needle, expect) -> None:
    asf = _write(tmp_path, "tiny.asf", _ASF)
    text = edit(_AMC)
    p = _write(tmp_path, "tiny_bad.amc", text)
    with pytest.raises(MotionFormatError) as info:
        read_amc(p, asf)
    msg = str(info.value)
    assert str(p) in msg and expect in msg, msg
    assert (
        info.value.line == _line(text, needle) if case != "truncated" else info.value.line == len(text.split("\n"))
    ), msg


def test_translation_and_length_dofs(tmp_path: Path) -> None:
    asf_text = _ASF.replace("    dof rx\n    limits (-180.0 180.0)\n", "    dof rx tx\n").replace(
        "    dof rz rx\n    limits (-180.0 180.0)\n           (-180.0 180.0)\n", "    dof l\n"
    )
    asf = _write(tmp_path, "t.asf", asf_text)
    amc = _write(tmp_path, "t_1.amc", "1\nroot 0 0 0 0 0 0\nupper 0 0.25\nlower 0.5\n")
    m = read_amc(amc, asf)
    pos, _ = forward_kinematics(m)
    pos = pos[0] / m.length_unit_m
    # tx acts along the bone's axis frame C = Rz(90): world +y; l lengthens the bone
    np.testing.assert_allclose(pos[1], [0, 0.25, 0], atol=1e-12)
    np.testing.assert_allclose(pos[2], [1, 0.25, 0], atol=1e-12)
    np.testing.assert_allclose(pos[3], [3.5, 0.25, 0], atol=1e-12)


def test_hierarchy_unknown_bone_names_line(tmp_path: Path) -> None:
    text = _ASF.replace("    upper lower\n", "    upper lower\n    lower hand\n")
    p = _write(tmp_path, "h.asf", text, crlf=False)
    with pytest.raises(MotionFormatError, match="'hand', which :bonedata does not define") as info:
        read_asf(p)
    assert info.value.line == _line(text, "lower hand")


def test_channels_are_a_bvh_layout(sample_dir: Path) -> None:
    skel, info = read_asf(sample_dir / "hdm05" / "HDM_bd.asf")
    ch = dict(zip(skel.names, skel.channels))
    assert ch["root"] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
    assert ch["ltibia"] == ("Zrotation", "Xrotation", "Yrotation") and info.bones["ltibia"].dof == ("rx",)
    assert ch["lhipjoint"] == () and ch["head_end"] == ()
