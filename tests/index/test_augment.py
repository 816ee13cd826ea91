"""Motion-level copies: the mirror is exact on real clips (features equal the
original's with left and right swapped and the reflected axes negated), time
warps resample the motion, labels follow the mirror."""

from __future__ import annotations

import numpy as np
import pytest

from torquematch.index.augment import augmented_features, mirror, mirror_label, mirror_partners, time_warp
from torquematch.index.features import FeatureConfig, batch_features, feature_names
from torquematch.index.io import load_motion

# Sign of each component under the mirror. Heading-frame positions (x left):
# x flips. Torques and joint angles are axial vectors in segment frames whose
# axes the body model sets per segment: x is kept and y, z flip for legs and
# trunk; for the arm segments x and y flip and z is kept.
_ARM = ("wrist", "elbow")


def _mirror_columns(feature_set: str) -> tuple[np.ndarray, np.ndarray]:
    names = feature_names(feature_set)
    pos = {n: i for i, n in enumerate(names)}
    perm, sign = [], []
    for n in names:
        joint, comp = n.split(".")
        other = {"l_": "r_", "r_": "l_"}.get(joint[:2], "")
        perm.append(pos[(other + joint[2:] if other else joint) + "." + comp])
        axis = comp[-1]
        if comp in ("px", "x"):
            s = -1.0
        elif comp[0] in "tj" and len(comp) == 2:
            arm = joint.endswith(_ARM)
            s = {"x": -1.0 if arm else 1.0, "y": -1.0, "z": 1.0 if arm else -1.0}[axis]
        else:
            s = 1.0
        sign.append(s)
    return np.array(perm), np.array(sign)


@pytest.mark.parametrize(
    "clip", ["hdm05/HDM_bd_kickLFront1Reps_003_120.amc", "hdm05/HDM_dg_grabHighR_016_120.amc", "cmu/02_01.bvh"]
)
def test_mirrored_clip_features_are_the_swapped_originals(sample_dir, clip):
    m = load_motion(sample_dir / clip)
    mm = mirror(m)
    for fs in ("T30+C3", "P30", "J30", "T10"):
        cfg = FeatureConfig(feature_set=fs)
        a = batch_features(m, cfg)
        b = batch_features(mm, cfg)
        perm, sign = _mirror_columns(fs)
        scale = np.abs(a).max(axis=0) + 1e-9
        err = np.abs(b[:, perm] * sign - a).max(axis=0) / scale
        worst = feature_names(fs)[int(err.argmax())]
        assert err.max() < 1e-6, f"{clip} {fs}: worst column {worst} off by {err.max():.2g}"
        # and the mirror is not the identity: a one-sided clip changes.
        assert np.abs(b - a).max(axis=0).max() > 1e-2 * scale.max()


def test_mirror_twice_is_the_original_and_pairs_by_name(sample_dir):
    m = load_motion(sample_dir / "hdm05/HDM_bk_kickLFront1Reps_011_120.amc")
    names = m.skeleton.names
    p = mirror_partners(m.skeleton)
    assert names[p[names.index("lfemur")]] == "rfemur" and names[p[names.index("root")]] == "root"
    mm = mirror(mirror(m))
    np.testing.assert_allclose(mm.local_rotations, m.local_rotations)
    np.testing.assert_allclose(mm.local_positions_m, m.local_positions_m)
    np.testing.assert_allclose(mm.skeleton.offsets_m, m.skeleton.offsets_m)
    assert mirror(m).metadata["label"] == "kickRFront1Reps" and m.metadata["label"] == "kickLFront1Reps"


def test_time_warp_resamples_the_motion(sample_dir):
    m = load_motion(sample_dir / "hdm05/HDM_bd_squat1Reps_003_120.amc")
    same = time_warp(m, 1.0)
    np.testing.assert_allclose(same.local_rotations, m.local_rotations, atol=1e-12)
    slow = time_warp(m, 2.0)
    assert slow.n_frames == 2 * m.n_frames - 1 and slow.rate_hz == m.rate_hz
    # Every second frame is an original frame; the ones between are slerped halfway.
    np.testing.assert_allclose(slow.local_positions_m[::2], m.local_positions_m, atol=1e-12)
    dot = np.abs(np.sum(slow.local_rotations[::2] * m.local_rotations, axis=-1))
    np.testing.assert_allclose(dot, 1.0, atol=1e-9)
    fast = time_warp(m, 0.8)
    assert abs(fast.n_frames - 0.8 * m.n_frames) <= 1
    # A slower copy of a clip gives about factor times the poses.
    f = batch_features(slow, FeatureConfig())
    assert abs(len(f) - 2 * len(batch_features(m, FeatureConfig()))) <= 2
    with pytest.raises(ValueError, match="positive"):
        time_warp(m, 0.0)


@pytest.mark.parametrize(
    "label, mirrored",
    [
        ("depositFloorR", "depositFloorL"),
        ("kickLFront1Reps", "kickRFront1Reps"),
        ("elbowToKnee1RepsLelbowStart", "elbowToKnee1RepsRelbowStart"),
        ("jogLeftCircle4StepsRstart", "jogRightCircle4StepsLstart"),
        ("sneak2StepsLStart", "sneak2StepsRStart"),
        ("hopBothLegs1hops", "hopBothLegs1hops"),
        ("squat1Reps", "squat1Reps"),
        ("lieDownFloor", "lieDownFloor"),
        ("rotateArmsBothBackward1Reps", "rotateArmsBothBackward1Reps"),
        ("dataset-2_wave-left-hand", "dataset-2_wave-right-hand"),
        ("dataset-2_walk-turn-right", "dataset-2_walk-turn-left"),
    ],
)
def test_mirror_label(label, mirrored):
    assert mirror_label(label) == mirrored
    assert mirror_label(mirrored) == label


def test_augmented_features_mark_copies(sample_dir):
    files = [sample_dir / "hdm05/HDM_bd_grabHighR_004_120.amc", sample_dir / "hdm05/missing.amc"]
    feats, recs, skipped = augmented_features(files, FeatureConfig(), warps=(0.8, 1.25), jobs=1, progress=None)
    assert [r["augment"] for r in recs] == [
        None,
        "warp0.80",
        "warp1.25",
        "mirror",
        "mirror+warp0.80",
        "mirror+warp1.25",
    ]
    assert recs[0]["copy_of"] is None and all(r["copy_of"] == recs[0]["source"] for r in recs[1:])
    assert [r["label"] for r in recs] == ["grabHighR"] * 3 + ["grabHighL"] * 3
    assert len(feats[2]) > len(feats[0]) > len(feats[1])
    assert len(skipped) == 1 and "missing.amc" in skipped[0][0]
