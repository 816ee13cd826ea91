"""Body model: de Leva parameters, rest-pose lengths, segment frames, on real skeletons."""

from __future__ import annotations

import numpy as np
import pytest

from torquematch.index import body as B
from torquematch.index.features import FeatureConfig, _Frontend, batch_physics
from torquematch.index.io import load_motion


def _front(path, **kw):
    m = load_motion(path)
    return m, _Frontend(m.skeleton, FeatureConfig(**kw), m.up_axis)


def test_tables_are_consistent():
    assert len(B.SEGMENTS) == 16 and len(B.JOINTS) == 15
    assert np.all(B.SEGMENT_PARENTS[1:] < np.arange(1, 16))
    # joint k joins child segment k+1 at that segment's proximal landmark
    for k, _j in enumerate(B.JOINTS):
        assert B.SEGMENT_ENDPOINTS[k + 1][0] == B.JOINT_LANDMARKS[k]
    assert set(B.JOINT_LANDMARKS) <= set(B.LANDMARK_NAMES)
    # de Leva mass fractions of the whole body sum to 1
    total = sum(B._DE_LEVA[B.segment_kind(s)][0] for s in B.SEGMENTS)
    assert total == pytest.approx(1.0, abs=1e-3)


def test_landmark_order_matches_landmarks_module():
    from torquematch.index.landmarks import LANDMARKS

    assert tuple(LANDMARKS) == B.LANDMARK_NAMES


@pytest.mark.parametrize("actor", ["bd", "bk", "dg"])
def test_hdm05_body_models(sample_dir, actor):
    path = next((sample_dir / "hdm05").glob(f"HDM_{actor}_grabHighR_*.amc"))
    _, front = _front(path, body_mass_kg=80.0)
    body = front.body
    assert body is not None and not body.reference_pose  # HDM05 rest pose is a standing figure
    assert body.segment_mass_kg.sum() == pytest.approx(80.0, rel=1e-3)
    idx = {s: i for i, s in enumerate(B.SEGMENTS)}
    # anthropometric sanity of the measured lengths (adult actors)
    assert 0.33 < body.segment_length_m[idx["l_thigh"]] < 0.52
    assert 0.33 < body.segment_length_m[idx["l_shank"]] < 0.50
    assert 0.20 < body.segment_length_m[idx["l_upper_arm"]] < 0.36
    assert body.segment_length_m[idx["l_thigh"]] == pytest.approx(body.segment_length_m[idx["r_thigh"]], rel=0.05)
    # trunk COM fractions are flipped: de Leva measures them from the cranial end
    assert body.com_fraction[idx["upper_trunk"]] == pytest.approx(1 - 0.2999)
    assert body.com_fraction[idx["l_thigh"]] == pytest.approx(0.4095)
    assert np.all(body.inertia_kgm2 > 0)
    # longitudinal inertia of a limb is the smallest one
    assert body.inertia_kgm2[idx["l_thigh"], 1] < body.inertia_kgm2[idx["l_thigh"], [0, 2]].min()
    for r in body.r_align:
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)


def test_segment_long_axes_follow_the_landmarks(sample_dir, shared_data):
    """R_world[driver] @ r_align keeps y along proximal -> distal in every frame."""
    paths = [
        sample_dir / "cmu" / "02_01.bvh",
        next((sample_dir / "hdm05").glob("HDM_bd_throw*.amc")),
        shared_data / "bandai" / "dataset-2_walk_normal_001.bvh",
    ]
    for path in paths:
        ph = batch_physics(load_motion(path), FeatureConfig())
        lm = ph.kin.landmarks_m
        idx = {n: i for i, n in enumerate(B.LANDMARK_NAMES)}
        for s, (p, d) in enumerate(B.SEGMENT_ENDPOINTS):
            if B.segment_kind(B.SEGMENTS[s]) not in ("thigh", "shank", "upper_arm", "forearm"):
                continue  # end points moved by further joints (toes, fingers, spine chain): loosely below
            v = lm[:, idx[d]] - lm[:, idx[p]]
            v /= np.linalg.norm(v, axis=1, keepdims=True)
            cos = np.einsum("ni,ni->n", v, ph.kin.rotation[:, s, :, 1])
            assert cos.min() > np.cos(np.radians(12)), (path.name, B.SEGMENTS[s], np.degrees(np.arccos(cos.min())))
        # all segments at least roughly
        for s, (p, d) in enumerate(B.SEGMENT_ENDPOINTS):
            v = lm[:, idx[d]] - lm[:, idx[p]]
            v /= np.linalg.norm(v, axis=1, keepdims=True)
            cos = np.einsum("ni,ni->n", v, ph.kin.rotation[:, s, :, 1])
            assert cos.min() > np.cos(np.radians(30)), (path.name, B.SEGMENTS[s])


def test_frames_are_anatomical_on_every_rig(sample_dir, shared_data):
    """Trunk and leg x axes point to the body's left, arms' x forward-ish, in a
    mid-clip walking frame of CMU, HDM05 and Bandai (whose rest pose is not
    anatomical, so its frames come from the reference pose)."""
    from torquematch.index.features import heading_frames

    paths = [
        sample_dir / "cmu" / "07_01.bvh",
        next((sample_dir / "hdm05").glob("HDM_bk_jog*.amc")),
        shared_data / "bandai" / "dataset-2_walk_normal_002.bvh",
    ]
    idx = {s: i for i, s in enumerate(B.SEGMENTS)}
    for path in paths:
        m, front = _front(path)
        ph = batch_physics(m, FeatureConfig())
        _, axes = heading_frames(ph.kin.landmarks_m, ph.floor_m)
        x_in_heading = np.einsum("nij,nsj->nsi", axes, ph.kin.rotation[..., 0])  # (n, S, 3)
        for seg in ("lower_trunk", "upper_trunk", "l_thigh", "r_thigh", "l_shank", "r_shank"):
            assert np.median(x_in_heading[:, idx[seg], 0]) > 0.8, (path.name, seg)
    assert _front(shared_data / "bandai" / "dataset-2_walk_normal_002.bvh")[1].body is None  # fitted on frame 0
    assert not B.is_anatomical_rest(
        _front(shared_data / "bandai" / "dataset-2_walk_normal_002.bvh")[1].rest_landmarks_m
    )


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(B.BodyModelError, match="mass"):
        B.body_model_from_landmarks(np.zeros((21, 3)), mass_kg=-1)
    with pytest.raises(B.BodyModelError, match="pelvis and neck"):
        B.body_model_from_landmarks(np.zeros((21, 3)))
    with pytest.raises(B.BodyModelError, match="lacks landmarks"):
        B.body_model_from_landmarks({"pelvis": np.zeros(3)})
