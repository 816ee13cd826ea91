"""Landmark maps: built-in conventions, user maps, errors, anatomy on real clips."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from torquematch.index.errors import TorquematchError
from torquematch.index.kinematics import facing_directions, forward_kinematics, normalize_root
from torquematch.index.landmarks import LANDMARKS, LandmarkError, map_landmarks
from torquematch.index.motion import Motion, Skeleton

# --------------------------------------------------------------------------
# Synthetic skeletons
# --------------------------------------------------------------------------


def make_skeleton(
    bones: list[tuple[str, str | None, tuple[float, float, float]]], ends: dict[str, tuple] = ()
) -> Skeleton:
    """Skeleton from (name, parent name, offset m) in topological order; ``ends``
    adds end sites ``<joint>_end`` with the given offsets."""
    names, parents, offsets, is_end = [], [], [], []
    for name, parent, off in bones:
        names.append(name)
        parents.append(-1 if parent is None else names.index(parent))
        offsets.append(off)
        is_end.append(False)
    for joint, off in dict(ends).items():
        names.append(joint + "_end")
        parents.append(names.index(joint))
        offsets.append(off)
        is_end.append(True)
    # Keep topological order: end sites appended after their parents is fine.
    return Skeleton(
        tuple(names), np.array(parents), np.array(offsets, float), np.array(is_end), tuple(() for _ in names)
    )


def unity_bones(prefix: str = "") -> list:
    """A standing Unity HumanBodyBones figure (VMC names), y up, facing +z, left = +x."""
    p = prefix
    b = [
        (p + "Hips", None, (0.0, 0.95, 0.0)),
        (p + "Spine", p + "Hips", (0.0, 0.10, 0.0)),
        (p + "Chest", p + "Spine", (0.0, 0.15, 0.0)),
        (p + "UpperChest", p + "Chest", (0.0, 0.12, 0.0)),
        (p + "Neck", p + "UpperChest", (0.0, 0.13, 0.0)),
        (p + "Head", p + "Neck", (0.0, 0.08, 0.0)),
    ]
    for side, sx in (("Left", 1.0), ("Right", -1.0)):
        b += [
            (p + side + "Shoulder", p + "UpperChest", (sx * 0.04, 0.10, 0.0)),
            (p + side + "UpperArm", p + side + "Shoulder", (sx * 0.13, 0.0, 0.0)),
            (p + side + "LowerArm", p + side + "UpperArm", (sx * 0.28, 0.0, 0.0)),
            (p + side + "Hand", p + side + "LowerArm", (sx * 0.26, 0.0, 0.0)),
            (p + side + "UpperLeg", p + "Hips", (sx * 0.09, -0.05, 0.0)),
            (p + side + "LowerLeg", p + side + "UpperLeg", (0.0, -0.42, 0.0)),
            (p + side + "Foot", p + side + "LowerLeg", (0.0, -0.40, 0.0)),
            (p + side + "Toes", p + side + "Foot", (0.0, -0.06, 0.14)),
        ]
    return b


def mixamo_skeleton(prefix: str) -> Skeleton:
    p = prefix
    b = [
        (p + "Hips", None, (0.0, 1.0, 0.0)),
        (p + "Spine", p + "Hips", (0.0, 0.10, 0.0)),
        (p + "Spine1", p + "Spine", (0.0, 0.12, 0.0)),
        (p + "Spine2", p + "Spine1", (0.0, 0.14, 0.0)),
        (p + "Neck", p + "Spine2", (0.0, 0.15, 0.0)),
        (p + "Head", p + "Neck", (0.0, 0.10, 0.0)),
        (p + "HeadTop_End", p + "Head", (0.0, 0.18, 0.0)),
    ]
    ends = {}
    for side, sx in (("Left", 1.0), ("Right", -1.0)):
        b += [
            (p + side + "Shoulder", p + "Spine2", (sx * 0.05, 0.12, 0.0)),
            (p + side + "Arm", p + side + "Shoulder", (sx * 0.12, 0.0, 0.0)),
            (p + side + "ForeArm", p + side + "Arm", (sx * 0.28, 0.0, 0.0)),
            (p + side + "Hand", p + side + "ForeArm", (sx * 0.26, 0.0, 0.0)),
            (p + side + "HandMiddle1", p + side + "Hand", (sx * 0.09, 0.0, 0.0)),
            (p + side + "UpLeg", p + "Hips", (sx * 0.09, -0.06, 0.0)),
            (p + side + "Leg", p + side + "UpLeg", (0.0, -0.43, 0.0)),
            (p + side + "Foot", p + side + "Leg", (0.0, -0.42, 0.0)),
            (p + side + "ToeBase", p + side + "Foot", (0.0, -0.07, 0.13)),
            (p + side + "Toe_End", p + side + "ToeBase", (0.0, 0.0, 0.06)),
        ]
        ends[p + side + "HandMiddle1"] = (sx * 0.04, 0.0, 0.0)
    return make_skeleton(b, ends)


def rest(skel: Skeleton) -> np.ndarray:
    x = np.zeros((skel.n_joints, 3))
    x[0] = skel.offsets_m[0]
    for j in range(1, skel.n_joints):
        x[j] = x[skel.parents[j]] + skel.offsets_m[j]
    return x


# --------------------------------------------------------------------------
# Synthetic tests
# --------------------------------------------------------------------------


def test_unity_vmc_skeleton_maps_with_derived_ends():
    skel = make_skeleton(unity_bones())
    lm = map_landmarks(skel)
    assert lm.source == "unity-vmc" and lm.names == LANDMARKS
    x = lm.positions(rest(skel)[None])[0]
    at = {n: x[i] for i, n in enumerate(lm.names)}
    # Plain joints land exactly on the joints.
    assert np.allclose(at["l_knee"], rest(skel)[skel.index("LeftLowerLeg")])
    assert np.allclose(at["pelvis"], [0.0, 0.90, 0.0])  # mid-hip, 5 cm below Hips
    # No hand end joint or site: wrist + 0.32 forearm along the forearm.
    wrist = rest(skel)[skel.index("LeftHand")]
    assert np.allclose(at["l_hand_end"], wrist + [0.3206 * 0.26, 0, 0], atol=1e-3)
    # No head end site: vertex - C7 = 0.4026 of the mid-hip - C7 length.
    trunk = (0.10 + 0.15 + 0.12 + 0.13) + 0.05
    assert np.isclose(at["head_top"][1] - at["neck"][1], 0.4026 * trunk, atol=1e-3)
    # waist / chest at de Leva fractions of mid-hip..neck.
    assert np.isclose(at["waist"][1] - 0.90, 0.2415 * trunk, atol=1e-3)
    assert np.isclose(at["chest"][1] - 0.90, 0.5987 * trunk, atol=1e-3)
    assert np.allclose(at["l_toe"], rest(skel)[skel.index("LeftToes")])
    # Drivers: the joint at the landmark.
    names = skel.names
    assert names[lm.driver_joint["l_hip"]] == "LeftUpperLeg"
    assert names[lm.driver_joint["l_elbow"]] == "LeftLowerArm"
    assert names[lm.driver_joint["pelvis"]] == "Hips"


@pytest.mark.parametrize("prefix", ["mixamorig:", ""])
def test_mixamo_skeleton_maps(prefix):
    skel = mixamo_skeleton(prefix)
    lm = map_landmarks(skel)
    assert lm.source == "motionbuilder-mixamo"
    x = rest(skel)
    pos = lm.positions(x)
    assert np.allclose(pos[lm.index("head_top")], x[skel.index(prefix + "HeadTop_End")])
    assert np.allclose(pos[lm.index("l_hand_end")], x[skel.index(prefix + "LeftHandMiddle1")])
    assert np.allclose(pos[lm.index("r_toe")], x[skel.index(prefix + "RightToe_End")])
    assert skel.names[lm.driver_joint["l_shoulder"]] == prefix + "LeftArm"


def test_positions_is_affine_and_vectorized():
    skel = make_skeleton(unity_bones())
    lm = map_landmarks(skel)
    assert np.allclose(lm.weights.sum(axis=1), 1.0)
    rng = np.random.default_rng(0)
    frames = rng.normal(size=(7, skel.n_joints, 3))
    out = lm.positions(frames)
    assert out.shape == (7, len(LANDMARKS), 3)
    # Translating every joint translates every landmark (affine weights).
    shift = np.array([1.0, -2.0, 3.0])
    assert np.allclose(lm.positions(frames + shift), out + shift)
    for f in range(7):
        assert np.allclose(lm.positions(frames[f]), out[f])
    with pytest.raises(ValueError, match=rf"\(\.\.\., {skel.n_joints}, 3\)"):
        lm.positions(frames[:, :5])


def renamed_unity():
    bones = unity_bones()
    rename = {name: f"bone{i:02d}" for i, (name, _, _) in enumerate(bones)}
    skel = make_skeleton([(rename[n], rename.get(p) if p else None, o) for n, p, o in bones])
    return skel, rename


def user_map_for(rename: dict[str, str]) -> dict:
    m = {
        "neck": rename["Neck"],
        "head": rename["Head"],
        "pelvis": {
            "between": [rename["LeftUpperLeg"], rename["RightUpperLeg"]],
            "fraction": 0.5,
            "driver": rename["Hips"],
        },
    }
    for side, s in (("Left", "l_"), ("Right", "r_")):
        m[s + "shoulder"] = rename[side + "UpperArm"]
        m[s + "elbow"] = rename[side + "LowerArm"]
        m[s + "wrist"] = rename[side + "Hand"]
        m[s + "hip"] = rename[side + "UpperLeg"]
        m[s + "knee"] = rename[side + "LowerLeg"]
        m[s + "ankle"] = rename[side + "Foot"]
        m[s + "toe"] = rename[side + "Toes"]
    return m


def test_user_json_map_maps_renamed_skeleton(tmp_path: Path):
    skel, rename = renamed_unity()
    with pytest.raises(LandmarkError):
        map_landmarks(skel)
    path = tmp_path / "map.json"
    path.write_text(json.dumps(user_map_for(rename)))
    lm = map_landmarks(skel, path)
    ref_skel = make_skeleton(unity_bones())
    ref = map_landmarks(ref_skel)
    assert lm.source == "user"
    assert np.allclose(lm.positions(rest(skel)), ref.positions(rest(ref_skel)))
    assert lm.driver_joint == ref.driver_joint  # same joint order, same drivers


def test_user_text_map_and_override(tmp_path: Path):
    skel, rename = renamed_unity()
    m = user_map_for(rename)
    lines = ["# renamed figure"]
    for k, v in m.items():
        if isinstance(v, str):
            lines.append(f"{k} = {v}")
        else:
            lines.append(f"{k} = between {v['between'][0]} {v['between'][1]} {v['fraction']}")
    lines.append(f"waist = between {rename['Spine']} {rename['Chest']} 0.25  # explicit")
    path = tmp_path / "map.txt"
    path.write_text("\n".join(lines) + "\n")
    lm = map_landmarks(skel, path)
    x = rest(skel)
    expected = x[skel.index(rename["Spine"])] + 0.25 * (x[skel.index(rename["Chest"])] - x[skel.index(rename["Spine"])])
    assert np.allclose(lm.positions(x)[lm.index("waist")], expected)


def test_user_map_errors_name_file_and_entry(tmp_path: Path):
    skel, rename = renamed_unity()
    bad = user_map_for(rename)
    bad["l_kneee"] = rename["LeftLowerLeg"]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(bad))
    with pytest.raises(LandmarkError, match=r"bad\.json, entry 'l_kneee': unknown landmark"):
        map_landmarks(skel, path)
    bad = user_map_for(rename)
    bad["l_knee"] = "LKnee"
    path.write_text(json.dumps(bad))
    with pytest.raises(LandmarkError, match=r"bad\.json, entry 'l_knee': no joint named 'LKnee'"):
        map_landmarks(skel, path)
    path = tmp_path / "bad.txt"
    path.write_text("l_knee bone03\n")
    with pytest.raises(LandmarkError, match=r"bad\.txt, line 1"):
        map_landmarks(skel, path)
    assert issubclass(LandmarkError, TorquematchError) and issubclass(LandmarkError, ValueError)


def test_missing_landmarks_are_listed_exactly():
    bones = [b for b in unity_bones() if not b[0].endswith("Toes")]
    skel = make_skeleton(bones)
    with pytest.raises(LandmarkError) as err:
        map_landmarks(skel)
    msg = str(err.value)
    assert "landmark(s) l_toe, r_toe onto" in msg
    assert "LeftUpperLeg" in msg and "unity-vmc" in msg  # joint names and the closest map
    # A foot end site with a length is accepted as the toe.
    skel = make_skeleton(bones, {"LeftFoot": (0, -0.05, 0.15), "RightFoot": (0, -0.05, 0.15)})
    lm = map_landmarks(skel)
    assert skel.names[lm.joints[lm.index("l_toe"), 0]] == "LeftFoot_end"
    assert skel.names[lm.driver_joint["l_toe"]] == "LeftFoot"


def test_zero_length_end_sites_are_not_used():
    # Bandai-style: end sites with zero offset are placeholders.
    bones = unity_bones()
    skel = make_skeleton(bones, {"Head": (0, 0, 0), "LeftHand": (0, 0, 0), "RightHand": (0, 0, 0)})
    lm = map_landmarks(skel)
    assert "extrapolated" in lm.joint_names["head_top"]
    assert "extrapolated" in lm.joint_names["l_hand_end"]


# --------------------------------------------------------------------------
# Real skeletons and clips
# --------------------------------------------------------------------------


def _load(path: Path, skeleton: Path | None = None) -> Motion:
    io = pytest.importorskip("torquematch.index.io", reason="motion readers (index/io.py) not available yet")
    return io.load_motion(path, skeleton=skeleton)


def _real_clips(sample_dir: Path, shared: Path | None) -> list[Path]:
    clips = sorted((sample_dir / "cmu").glob("*.bvh"))[:2]
    for actor in ("bd", "bk", "dg"):
        clips += sorted((sample_dir / "hdm05").glob(f"HDM_{actor}_*.amc"))[:1]
    if shared is not None:
        clips += sorted((shared / "bandai").glob("*.bvh"))[:3]
    return clips


@pytest.fixture(scope="module")
def real_motions(sample_dir: Path, request) -> dict[str, Motion]:
    try:
        shared = request.getfixturevalue("shared_data")
    except pytest.skip.Exception:
        shared = None
    out = {}
    for path in _real_clips(sample_dir, shared):
        out[path.name] = _load(path)
    return out


def test_sample_skeletons_map_fully(sample_dir: Path):
    bvhs = sorted((sample_dir / "cmu").glob("*.bvh"))
    assert len(bvhs) == 9
    for path in bvhs:
        assert map_landmarks(_load(path).skeleton).source == "cmu-bvh-daz", path.name
    asfs = sorted((sample_dir / "hdm05").glob("HDM_*.asf"))
    assert len(asfs) == 3
    for asf in asfs:
        amc = sorted((sample_dir / "hdm05").glob(asf.stem + "_*.amc"))[0]
        assert map_landmarks(_load(amc, asf).skeleton).source == "cmu-asf", asf.name


def test_shared_skeletons_map_fully(shared_data: Path):
    bandai = sorted((shared_data / "bandai").glob("*.bvh"))
    cmu = sorted((shared_data / "cmu").glob("*.bvh"))
    assert bandai and cmu
    for path in bandai + cmu:
        lm = map_landmarks(_load(path).skeleton)
        assert lm.source == ("bandai" if path in bandai else "cmu-bvh-daz"), (path.name, lm.source)
    for asf in sorted((shared_data / "hdm05").glob("HDM_*.asf")):
        amc = sorted((shared_data / "hdm05").glob(asf.stem + "_*.amc"))[0]
        assert map_landmarks(_load(amc, asf).skeleton).source == "cmu-asf"


def test_real_skeletons_map_and_are_anatomically_sane(real_motions):
    seen = set()
    for name, m in real_motions.items():
        lm = map_landmarks(m.skeleton)
        seen.add(lm.source)
        n = normalize_root(m)
        x, _ = forward_kinematics(n.frames(0, 1))
        p = {k: v for k, v in zip(lm.names, lm.positions(x)[0])}
        # Facing +z, y up, right-handed: the left side is +x.
        for part in ("hip", "shoulder", "knee", "ankle", "elbow", "wrist", "toe"):
            assert p["l_" + part][0] > p["r_" + part][0], (name, part)
        upper = ["waist", "chest", "neck", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "pelvis"]
        assert all(p["head_top"][1] > p[k][1] for k in upper), name
        assert p["pelvis"][1] < p["waist"][1] < p["chest"][1] < p["neck"][1] < p["head_top"][1], name
        for s in ("l_", "r_"):
            assert p[s + "ankle"][1] < p[s + "knee"][1] < p[s + "hip"][1], (name, s)
            leg = np.linalg.norm(p[s + "hip"] - p[s + "knee"]) + np.linalg.norm(p[s + "knee"] - p[s + "ankle"])
            assert 0.7 < leg < 1.1, (name, s, leg)
            forearm = np.linalg.norm(p[s + "wrist"] - p[s + "elbow"])
            assert 0.18 < forearm < 0.36, (name, s, forearm)
            hand = np.linalg.norm(p[s + "hand_end"] - p[s + "wrist"])
            assert 0.04 < hand < 0.14, (name, s, hand)
        shoulders = np.linalg.norm(p["l_shoulder"] - p["r_shoulder"])
        # Shoulder joint centres differ by convention: CMU cgspeed 0.23 m, Bandai
        # 0.20 m, HDM05 ASF 0.41-0.51 m (long clavicles); see docs/landmarks.md.
        assert 0.18 < shoulders < 0.55, (name, shoulders)
        head = np.linalg.norm(p["head_top"] - p["neck"])
        assert 0.15 < head < 0.35, (name, head)
        # The pelvis faces +z: hips line along x.
        f = facing_directions(x, lm)[0]
        assert np.allclose(f, [0.0, 0.0, 1.0], atol=1e-6), name
    assert {"cmu-asf", "cmu-bvh-daz"} <= seen


def test_user_map_completes_a_builtin_map():
    bones = [
        (n.replace("LeftLowerLeg", "LKnee"), p.replace("LeftLowerLeg", "LKnee") if p else None, o)
        for n, p, o in unity_bones()
    ]
    skel = make_skeleton(bones)
    with pytest.raises(LandmarkError, match=r"landmark\(s\) l_knee onto .*20 of 21 mapped"):
        map_landmarks(skel)
    lm = map_landmarks(skel, {"l_knee": "LKnee"})
    assert lm.source == "unity-vmc+user"
    assert skel.names[lm.driver_joint["l_knee"]] == "LKnee"
    # Without the Hips name the pelvis driver is the joint the legs hang from.
    bones = [(n.replace("Hips", "Pelvis"), p.replace("Hips", "Pelvis") if p else None, o) for n, p, o in unity_bones()]
    skel = make_skeleton(bones)
    assert skel.names[map_landmarks(skel).driver_joint["pelvis"]] == "Pelvis"


def _without(skel: Skeleton, drop: set[str]) -> Skeleton:
    """``skel`` without the joints ``drop`` and their descendants."""
    gone = set()
    for j, n in enumerate(skel.names):
        if n in drop or (j > 0 and skel.parents[j] in gone):
            gone.add(j)
    keep = [j for j in range(skel.n_joints) if j not in gone]
    new = {j: i for i, j in enumerate(keep)}
    return Skeleton(names=tuple(skel.names[j] for j in keep),
                    parents=np.array([new[skel.parents[j]] if j else -1 for j in keep]),
                    offsets_m=skel.offsets_m[keep], is_end_site=skel.is_end_site[keep],
                    channels=tuple(skel.channels[j] for j in keep))  # fmt: skip


def test_feet_without_toes_get_derived_toe_tips_near_the_real_ones(sample_dir):
    from torquematch.index.io import load_motion
    from torquematch.index.kinematics import rest_positions
    from torquematch.index.landmarks import DERIVED_TOE_SUFFIX, with_derived_toes

    sk = load_motion(sample_dir / "hdm05" / "HDM_bd_squat1Reps_003_120.amc").skeleton
    assert with_derived_toes(sk) is sk  # nothing missing: unchanged
    bare = _without(sk, {"ltoes", "rtoes"})
    with pytest.raises(LandmarkError, match="l_toe, r_toe"):
        map_landmarks(bare)
    full = with_derived_toes(bare)
    assert full.n_joints == bare.n_joints + 2 and full.is_end_site[-2:].all()
    lm = map_landmarks(full)
    x_full, x_real = rest_positions(full.parents, full.offsets_m), rest_positions(sk.parents, sk.offsets_m)
    real = map_landmarks(sk)
    for side in ("l_", "r_"):
        derived_tip = lm.positions(x_full)[lm.index(side + "toe")]
        real_tip = real.positions(x_real)[real.index(side + "toe")]
        assert np.linalg.norm(derived_tip - real_tip) < 0.06  # m: proportions, not this actor's feet
        assert full.names[lm.driver_joint[side + "toe"]] == side[0] + "foot"
    assert all(n.endswith(DERIVED_TOE_SUFFIX) for n in full.names[-2:])
    # a rest pose that is not a standing figure (legs along the spine, like Bandai's rig)
    # tells no forward direction: nothing is derived
    off = bare.offsets_m.copy()
    legs = [bare.names.index(n) for n in ("ltibia", "lfoot", "rtibia", "rfoot")]
    off[legs] *= -1.0
    odd = Skeleton(
        names=bare.names, parents=bare.parents, offsets_m=off, is_end_site=bare.is_end_site, channels=bare.channels
    )
    assert with_derived_toes(odd) is odd


def test_derived_toes_are_worked_out_once_per_skeleton(sample_dir, monkeypatch):
    """with_derived_toes caches its answer per skeleton (motion.skeleton_key): an
    equal skeleton read again gets the same derived skeleton without the work,
    and a skeleton that needs nothing is returned itself, not the first one seen."""
    from torquematch.index import landmarks as L
    from torquematch.index.io import load_motion

    path = sample_dir / "hdm05" / "HDM_bd_squat1Reps_003_120.amc"
    sk, again = load_motion(path).skeleton, load_motion(path).skeleton
    assert sk is not again
    monkeypatch.setattr(L, "_DERIVED_TOES", {})
    assert L.with_derived_toes(sk) is sk and L.with_derived_toes(again) is again
    bare, bare_again = _without(sk, {"ltoes", "rtoes"}), _without(again, {"ltoes", "rtoes"})
    full = L.with_derived_toes(bare)
    calls = []
    monkeypatch.setattr(L, "_best_map", lambda *a: calls.append(1))
    assert L.with_derived_toes(bare_again) is full and not calls
    moved = Skeleton(
        names=bare.names,
        parents=bare.parents,
        offsets_m=bare.offsets_m * 1.01,
        is_end_site=bare.is_end_site,
        channels=bare.channels,
    )
    with pytest.raises(TypeError):  # another skeleton (offsets differ): worked out again, not looked up
        L.with_derived_toes(moved)
