"""Pose features and the physics behind them, on real clips.

Physics checks (each could fail): quiet standing carries body weight, walking
and jogging carry it on average, real flight phases have no contact and fall
at g, walking ankle moments are in the literature's range, legs work harder
than wrists and neck. Then the contract: dimensions, no NaN on every real
clip, incremental == batch frame for frame, invariance to where the actor
stands and faces and to the up axis.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from torquematch.index import dynamics as dyn
from torquematch.index import features as F
from torquematch.index.body import JOINTS, LANDMARK_NAMES
from torquematch.index.errors import TorquematchError
from torquematch.index.features import (
    FEATURE_SETS,
    FeatureConfig,
    FeatureError,
    IncrementalFeatures,
    batch_features,
    batch_physics,
    feature_dim,
    feature_names,
)
from torquematch.index.io import load_motion
from torquematch.index.kinematics import quat_apply, quat_multiply, resample
from torquematch.index.motion import Skeleton

BW_N = 73.0 * 9.81
ALL_SET = "T5+T10+T15+T30+P15+P30+J15+J30+C3"


def _phys(path, **kw):
    return batch_physics(load_motion(path), FeatureConfig(**kw))


def _hdm(sample_dir, pattern):
    return sorted((sample_dir / "hdm05").glob(f"HDM_*_{pattern}*.amc"))


# --------------------------------------------------------------------------
# Physics on real data
# --------------------------------------------------------------------------


def _quiet_frames(ph) -> np.ndarray:
    """Frames standing still: COM slower than 5 cm/s for 7 frames around, and
    at least six of the eight heel/toe force points down."""
    slow = np.linalg.norm(ph.com_vel_m_s, axis=1) < 0.05
    window = np.lib.stride_tricks.sliding_window_view(np.pad(slow, 3), 7).all(axis=1)
    return window & (ph.contacts[:, :8].sum(axis=1) >= 6)


def test_quiet_standing_carries_body_weight(sample_dir):
    paths = _hdm(sample_dir, "grabHighR") + [sample_dir / "cmu" / "13_11.bvh", sample_dir / "cmu" / "13_13.bvh"]
    total = 0
    for path in paths:
        ph = _phys(path)
        q = _quiet_frames(ph)
        total += q.sum()
        if q.any():
            ratio = ph.ground_reaction_n[q, 1] / BW_N
            assert np.abs(ratio - 1).max() < 0.05, (path.name, ratio.min(), ratio.max())
            # and the floor carries it: nothing left over
            assert np.abs(ph.residual[q, 1]).max() < 0.01 * BW_N
    assert total >= 40  # the check is not vacuous (measured: 78 quiet frames)


@pytest.mark.parametrize("name", ["cmu/02_01.bvh", "cmu/07_01.bvh", "cmu/08_01.bvh"])
def test_walking_mean_vertical_force_is_body_weight(sample_dir, name):
    ph = _phys(sample_dir / name)
    assert ph.ground_reaction_n[:, 1].mean() / BW_N == pytest.approx(1.0, abs=0.10)


def test_jogging_mean_vertical_force_is_body_weight(sample_dir):
    for path in _hdm(sample_dir, "jogLeftCircle"):
        ph = _phys(path)
        assert ph.ground_reaction_n[:, 1].mean() / BW_N == pytest.approx(1.0, abs=0.10), path.name


def _flight_frames(ph) -> np.ndarray:
    """Frames with every heel and toe landmark at least 9 cm above the height
    it sits at when the foot is down: airborne by the kinematics alone,
    whatever the contact model says (the small HDM05 dg hop lifts the toes
    11.5 cm)."""
    lm = F._LM_INDEX
    y = ph.kin.landmarks_m[..., 1] - ph.floor_m[:, None]
    ankle_lvl, toe_lvl = ph.foot_levels_m[:, 0], ph.foot_levels_m[:, 1]
    above = np.stack(
        [
            y[:, lm["l_ankle"]] - ankle_lvl,
            y[:, lm["r_ankle"]] - ankle_lvl,
            y[:, lm["l_toe"]] - toe_lvl,
            y[:, lm["r_toe"]] - toe_lvl,
        ],
        axis=1,
    )
    return above.min(axis=1) > 0.09


def test_flight_has_no_contact_and_falls_at_g(sample_dir):
    paths = _hdm(sample_dir, "hopBothLegs") + [sample_dir / "cmu" / n for n in ("02_04.bvh", "13_11.bvh", "13_13.bvh")]
    for path in paths:
        ph = _phys(path)
        fl = _flight_frames(ph)
        assert fl.sum() >= 3, (path.name, fl.sum())
        assert not ph.contacts[fl].any(), path.name
        assert np.all(ph.ground_reaction_n[fl] == 0.0)
        acc = ph.com_acc_m_s2[fl, 1].mean()
        assert abs(acc + 9.81) < 2.5, (path.name, acc)


@pytest.mark.parametrize("name", ["02_01", "07_01", "08_01"])
def test_walking_ankle_moment_in_literature_range(sample_dir, name):
    ph = _phys(sample_dir / "cmu" / f"{name}.bvh")
    # plantarflexion = +x in the shank frame (x = body left, the flexion axis)
    pf = [ph.joint_torques_nm[:, JOINTS.index(j), 0].max() / 73.0 for j in ("l_ankle", "r_ankle")]
    for v in pf:
        assert 0.8 < v < 2.5, (name, pf)


def _walk_geometry(ph):
    """Per side: floor force on the foot's heel and toe points (F', 3), its
    centre of pressure (F', 3); and the unit walking direction (F', 3)."""
    v = ph.com_vel_m_s.copy()
    v[:, 1] = 0.0
    fwd = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9)
    force, cop = {}, {}
    for s in "lr":
        rows = [i for i, n in enumerate(ph.contact_names) if n[:2] == s + "_" and ("heel" in n or "toe" in n)]
        f = ph.contact_forces_n[:, rows]
        force[s] = f.sum(axis=1)
        cop[s] = (ph.contact_points_m[:, rows] * f[..., 1:2]).sum(axis=1) / np.maximum(force[s][:, 1:2], 1e-9)
    return force, cop, fwd


def _lm(ph, name):
    return ph.kin.landmarks_m[:, LANDMARK_NAMES.index(name)]


@pytest.mark.parametrize("name", ["02_01", "07_01", "08_01"])
def test_walking_double_support_split_and_hip_moments(sample_dir, name):
    # Double support: the leading foot brakes, the trailing foot pushes (GRF
    # of each foot towards the COM), and the hip sagittal moments there stay
    # in the walking range (literature peaks 0.5-1.2 N m/kg; the split that
    # gave both feet the same shear made 1.6-2.5).
    ph = _phys(sample_dir / "cmu" / f"{name}.bvh")
    force, _, fwd = _walk_geometry(ph)
    inner = (ph.time_s > 0.3) & (ph.time_s < ph.time_s[-1] - 0.3)
    ds = inner & (force["l"][:, 1] > 0.1 * BW_N) & (force["r"][:, 1] > 0.1 * BW_N)
    assert ds.sum() >= 5, (name, ds.sum())
    l_leads = ((_lm(ph, "l_ankle") - _lm(ph, "r_ankle")) * fwd).sum(axis=1) > 0
    lead = np.where(l_leads, (force["l"] * fwd).sum(axis=1), (force["r"] * fwd).sum(axis=1))[ds]
    trail = np.where(l_leads, (force["r"] * fwd).sum(axis=1), (force["l"] * fwd).sum(axis=1))[ds]
    assert (lead < 0).mean() >= 0.9 and (trail > 0).mean() >= 0.9, (name, lead / BW_N, trail / BW_N)
    hip = np.abs(ph.joint_torques_nm[ds][:, [JOINTS.index("l_hip"), JOINTS.index("r_hip")], 0]).max() / 73.0
    assert 0.3 < hip < 1.2, (name, hip)


@pytest.mark.parametrize("name", ["02_01", "07_01", "08_01"])
def test_walking_knee_moment_follows_the_recorded_knee_geometry(sample_dir, name):
    # The CMU walks peak at 1.5-1.9 N m/kg knee extension (literature 0.4-0.9)
    # because the recorded knee is bent 40-55 deg at that instant (normal
    # loading response 15-20 deg) and sits 5-15 cm ahead of the centre of
    # pressure: (1) in single support the contact model puts the COP where
    # the whole-body wrench alone puts it, (2) the Newton-Euler knee moment is
    # the foot's ground reaction times its lever about the knee (shank and
    # foot inertia are small), (3) the knee is that flexed at the peak.
    ph = _phys(sample_dir / "cmu" / f"{name}.bvh")
    force, cop, fwd = _walk_geometry(ph)
    com, f_req, m_req = dyn.whole_body_wrench(ph.body, ph.kin)
    y0 = ph.floor_m - com[:, 1]
    implied = com + np.stack(
        [(m_req[:, 2] + y0 * f_req[:, 0]) / f_req[:, 1], y0, (y0 * f_req[:, 2] - m_req[:, 0]) / f_req[:, 1]], axis=1
    )
    inner = (ph.time_s > 0.3) & (ph.time_s < ph.time_s[-1] - 0.3)
    left_axis = np.cross(
        np.array([0.0, 1.0, 0.0]), fwd
    )  # body left (the knee torque is -extension about it, the GRF moment +extension)
    for s, o in (("l", "r"), ("r", "l")):
        single = inner & (force[s][:, 1] > 0.5 * BW_N) & (force[o][:, 1] < 1.0)
        assert single.sum() >= 15, (name, s)
        gap = np.abs(((cop[s] - implied) * fwd).sum(axis=1))[single]
        assert np.median(gap) < 0.03, (name, s, np.median(gap))
        knee_ext = -ph.joint_torques_nm[:, JOINTS.index(f"{s}_knee"), 0] / 73.0
        k = int(np.argmax(np.where(single, knee_ext, -np.inf)))
        lever = float(np.cross(cop[s][k] - _lm(ph, f"{s}_knee")[k], force[s][k]) @ left_axis[k]) / 73.0
        assert abs(knee_ext[k] - lever) < 0.25, (name, s, knee_ext[k], lever)
        th = _lm(ph, f"{s}_hip")[k] - _lm(ph, f"{s}_knee")[k]
        sh = _lm(ph, f"{s}_ankle")[k] - _lm(ph, f"{s}_knee")[k]
        flex = 180.0 - np.degrees(np.arccos(th @ sh / np.linalg.norm(th) / np.linalg.norm(sh)))
        assert flex > 30.0, (name, s, flex)


def test_legs_work_harder_than_wrists_and_neck(sample_dir):
    paths = [sample_dir / "cmu" / "02_01.bvh", sample_dir / "cmu" / "13_11.bvh"] + _hdm(sample_dir, "jogLeftCircle")
    for path in paths:
        ph = _phys(path)
        mag = np.linalg.norm(ph.joint_torques_nm, axis=2).mean(axis=0)
        legs = min(mag[JOINTS.index(j)] for j in ("l_ankle", "r_ankle", "l_knee", "r_knee"))
        light = max(mag[JOINTS.index(j)] for j in ("l_wrist", "r_wrist", "neck"))
        assert legs > 5 * light, (path.name, legs, light)


# --------------------------------------------------------------------------
# Contract
# --------------------------------------------------------------------------


def test_feature_set_dimensions_and_names():
    dims = {"T5": 5, "T10": 10, "T15": 15, "T30": 30, "P15": 15, "P30": 30, "J15": 15, "J30": 30, "C3": 3}
    for name, d in dims.items():
        assert feature_dim(name) == d
        assert len(set(feature_names(name))) == d
    assert feature_dim("T30+C3") == 33
    assert feature_names("T15")[:3] == ["l_wrist.tx", "l_wrist.ty", "l_wrist.tz"]
    assert feature_names("T5") == ["l_wrist.t", "r_wrist.t", "l_ankle.t", "r_ankle.t", "neck.t"]
    assert feature_names("C3") == ["com.x", "com.y", "com.z"]
    assert [j for j, _ in FEATURE_SETS["T30"]][5:] == ["l_knee", "r_knee", "l_elbow", "r_elbow", "chest"]
    with pytest.raises(FeatureError, match="unknown feature set 'T31'"):
        feature_dim("T30+T31")


def test_config_round_trip_and_errors():
    cfg = FeatureConfig(feature_set="T30+C3", rate_hz=25.0, body_mass_kg=80.0)
    d = json.loads(json.dumps(cfg.to_dict()))
    assert FeatureConfig.from_dict(d) == cfg
    assert cfg.lag_frames == cfg.filter_half_width == 3
    with pytest.raises(FeatureError, match="unknown feature configuration keys"):
        FeatureConfig.from_dict({**d, "bogus": 1})
    with pytest.raises(FeatureError, match="polyorder"):
        FeatureConfig(filter_half_width=1, filter_polyorder=3)
    with pytest.raises(FeatureError, match="body mass"):
        FeatureConfig(body_mass_kg=0)
    assert isinstance(FeatureError("x"), TorquematchError)


def test_config_dict_spells_the_contact_model_flat():
    """Index files store the contact model as flat keys; the values come from
    (and go back into) the config's dynamics.ContactParams."""
    contact = dyn.ContactParams(height_m=0.05, friction=0.6, floor_window_s=2.0)
    cfg = FeatureConfig(contact=contact)
    d = cfg.to_dict()
    assert "contact" not in d
    assert (d["contact_height_m"], d["friction"], d["floor_window_s"]) == (0.05, 0.6, 2.0)
    assert d["clearance_hand_m"] == dyn.ContactParams().clearance_hand_m
    assert FeatureConfig.from_dict(d).contact == contact
    assert cfg.floor_window_frames == 60
    assert FeatureConfig().to_dict()["contact_speed_m_s"] == dyn.ContactParams.speed_m_s


def test_every_sample_clip_gives_finite_features(sample_dir):
    cfg = FeatureConfig(feature_set=ALL_SET)
    paths = sorted((sample_dir / "cmu").glob("*.bvh")) + sorted((sample_dir / "hdm05").glob("*.amc"))
    assert len(paths) == 33
    for path in paths:
        m = load_motion(path)
        x = batch_features(m, cfg)
        assert x.dtype == np.float64 and x.shape == (resample(m, 30.0).n_frames, feature_dim(ALL_SET)), path.name
        assert np.all(np.isfinite(x)), path.name


def test_every_shared_clip_gives_finite_features(shared_data):
    """All 214 clips of the shared data (HDM05 11 classes, CMU, Bandai): ~12 s."""
    cfg = FeatureConfig(feature_set=ALL_SET)
    paths = sorted(shared_data.glob("*/*.bvh")) + sorted((shared_data / "hdm05").glob("*.amc"))
    assert len(paths) > 200
    for path in paths:
        x = batch_features(load_motion(path), cfg)
        assert x.shape[1] == feature_dim(ALL_SET) and x.shape[0] >= 7, path.name
        assert np.all(np.isfinite(x)), path.name


def _stream(m, cfg, up_axis=None):
    inc = IncrementalFeatures(m.skeleton, cfg, up_axis=up_axis or m.up_axis)
    out = []
    for f in range(m.n_frames):
        got = inc.push(m.local_rotations[f], m.local_positions_m[f])
        if f < 2 * cfg.filter_half_width:
            assert got == []
        elif f == 2 * cfg.filter_half_width:
            assert [i for i, _ in got] == list(range(cfg.filter_half_width + 1))
        else:
            assert [i for i, _ in got] == [f - cfg.filter_half_width]
        out += got
    tail = inc.flush()
    assert len(tail) == cfg.filter_half_width
    out += tail
    assert [i for i, _ in out] == list(range(m.n_frames))
    return np.stack([v for _, v in out])


def _assert_same(a, b, rtol):
    err = np.abs(a - b).max(axis=1) / (np.abs(b).max(axis=1) + 1e-12)
    assert err.max() < rtol, (err.max(), int(err.argmax()))


def test_incremental_equals_batch_on_each_format(sample_dir, shared_data):
    cfg = FeatureConfig(feature_set=ALL_SET)
    paths = [
        sample_dir / "cmu" / "13_11.bvh",
        next(iter(_hdm(sample_dir, "kickLFront"))),
        shared_data / "bandai" / "dataset-2_run_normal_001.bvh",
    ]
    for path in paths:
        m = resample(load_motion(path), cfg.rate_hz)
        _assert_same(_stream(m, cfg), batch_features(m, cfg), 1e-9)


def _move_world(m, quat, shift_m):
    """The same motion with the world rotated by ``quat`` and shifted (root only)."""
    out = m.frames(0)
    q = np.broadcast_to(quat, (m.n_frames, 4))
    out.local_rotations[:, 0] = quat_multiply(q, m.local_rotations[:, 0])
    out.local_positions_m[:, 0] = quat_apply(q, m.local_positions_m[:, 0]) + shift_m
    return out


def test_features_do_not_depend_on_where_the_actor_stands_or_faces(sample_dir):
    cfg = FeatureConfig(feature_set="T30+P30+J30+C3")
    m = load_motion(next(iter(_hdm(sample_dir, "throwBasketball"))))
    a = np.radians(70.0)
    yaw = np.array([0.0, np.sin(a / 2), 0.0, np.cos(a / 2)])
    moved = _move_world(m, yaw, np.array([3.0, 0.5, -2.0]))  # also 0.5 m higher: the floor is estimated
    _assert_same(batch_features(moved, cfg), batch_features(m, cfg), 1e-6)


def test_z_up_input_gives_the_same_features(sample_dir):
    cfg = FeatureConfig(feature_set="T30+P30+C3")
    m = resample(load_motion(sample_dir / "cmu" / "02_04.bvh"), 30.0)
    a = np.radians(90.0)
    y_to_z = np.array([np.sin(a / 2), 0.0, 0.0, np.cos(a / 2)])  # +90 deg about x: y up -> z up
    z = _move_world(m, y_to_z, np.zeros(3))
    z.up_axis = "z"
    ref = batch_features(m, cfg)
    _assert_same(batch_features(z, cfg), ref, 1e-6)
    _assert_same(_stream(z, cfg), ref, 1e-6)


def test_short_clips_and_bad_frames_are_clear_errors(sample_dir):
    m = load_motion(sample_dir / "cmu" / "02_01.bvh").frames(0, 24)  # 6 frames at 30 Hz
    with pytest.raises(FeatureError, match="6 frames at 30 Hz, features need at least 7"):
        batch_features(m)
    inc = IncrementalFeatures(m.skeleton, FeatureConfig())
    for f in range(0, 24, 4):
        assert inc.push(m.local_rotations[f], m.local_positions_m[f]) == []
    with pytest.raises(FeatureError, match="stream ended after 6 frames"):
        inc.flush()
    with pytest.raises(FeatureError, match="skeleton has"):
        inc.push(m.local_rotations[0, :5], m.local_positions_m[0, :5])
    bad = m.local_positions_m[0].copy()
    bad[3, 1] = np.nan
    with pytest.raises(FeatureError, match="non-finite"):
        inc.push(m.local_rotations[0], bad)


def test_shortest_clip_works_in_both_drivers(sample_dir):
    """Exactly 2h+1 frames: every frame from edge fits, stream == batch."""
    cfg = FeatureConfig(feature_set="T30+P30+J30+C3")
    m = resample(load_motion(sample_dir / "cmu" / "02_01.bvh"), 30.0).frames(10, 17)
    x = batch_features(m, cfg)
    assert x.shape == (7, 93) and np.all(np.isfinite(x))
    _assert_same(_stream(m, cfg), x, 1e-9)


def test_physics_arrays_have_documented_shapes(sample_dir):
    m = load_motion(sample_dir / "cmu" / "02_04.bvh")
    ph = batch_physics(m, FeatureConfig())
    n = resample(m, 30.0).n_frames
    assert ph.time_s.shape == (n,) and ph.time_s[1] == pytest.approx(1 / 30)
    assert ph.contacts.shape == (n, len(ph.contact_names)) and ph.contacts.dtype == bool
    assert ph.ground_reaction_n.shape == ph.com_m.shape == (n, 3)
    assert ph.joint_torques_nm.shape == (n, 15, 3) and ph.residual.shape == (n, 6)
    np.testing.assert_allclose(ph.ground_reaction_n, ph.contact_forces_n.sum(axis=1))
    # T5 is the magnitude of T15
    t5 = batch_features(m, FeatureConfig(feature_set="T5"))
    t15 = batch_features(m, FeatureConfig(feature_set="T15")).reshape(n, 5, 3)
    np.testing.assert_allclose(t5, np.linalg.norm(t15, axis=2), rtol=1e-12)


def test_position_features_are_the_kinematics_heading_frame(sample_dir):
    """P and C features use kinematics.heading_axes: the same numbers as
    kinematics.world_to_heading_frame with the pelvis as origin, the feature
    frame's facing, and heights measured from the estimated floor."""
    from torquematch.index.kinematics import world_to_heading_frame

    ph = _phys(sample_dir / "cmu" / "13_11.bvh")
    feats = F.features_from_physics(ph, "P15")
    origin, axes = F.heading_frames(ph.kin.landmarks_m, ph.floor_m)
    lm = ph.kin.landmarks_m - ph.floor_m[:, None, None] * np.array([0.0, 1.0, 0.0])
    wrist = lm[:, LANDMARK_NAMES.index("l_wrist")]
    expect = world_to_heading_frame(wrist, origin, axes[:, 2])
    np.testing.assert_allclose(feats[:, :3], expect, atol=1e-9)
    assert np.ptp(expect[:, 2]) > 0.05  # the wrist moves in the frame: not a vacuous check


def test_many_streams_in_one_computation_equal_each_stream_alone(sample_dir, shared_data):
    """advance_features over streams of different skeletons and body models
    (HDM05 ASF, CMU BVH, a z-up copy, Bandai's non-anatomical rest pose whose
    body is fitted to its first frame, two actors on one skeleton), started at
    different times, some staging several frames per round, equals each
    stream pushed on its own, frame for frame to 1e-12."""
    cfg = FeatureConfig(feature_set=ALL_SET)
    zup = resample(load_motion(sample_dir / "cmu" / "02_04.bvh"), 30.0)
    a = np.radians(90.0)
    zup = _move_world(zup, np.array([np.sin(a / 2), 0.0, 0.0, np.cos(a / 2)]), np.zeros(3))
    zup.up_axis = "z"
    clips = [
        resample(load_motion(p), 30.0)
        for p in (
            sample_dir / "cmu" / "13_11.bvh",
            next(iter(_hdm(sample_dir, "kickLFront"))),
            shared_data / "bandai" / "dataset-2_run_normal_001.bvh",
            sample_dir / "cmu" / "02_01.bvh",
            sorted((shared_data / "hdm05").glob("HDM_dg_jog*.amc"))[0],
        )
    ] + [zup]
    starts = [0, 3, 0, 11, 5, 2]  # round at which each stream starts
    per_round = [1, 1, 2, 1, 3, 1]  # frames staged per round
    n = [min(c.n_frames, 60) for c in clips]
    alone = [_stream(c.frames(0, k), cfg) for c, k in zip(clips, n)]
    incs = [IncrementalFeatures(c.skeleton, cfg, up_axis=c.up_axis) for c in clips]
    got: list[list] = [[] for _ in clips]
    next_frame = [0] * len(clips)
    rounds = 0
    while any(nf < k for nf, k in zip(next_frame, n)):
        for i, c in enumerate(clips):
            if rounds >= starts[i]:
                for _ in range(per_round[i]):
                    if next_frame[i] < n[i]:
                        incs[i].stage(c.local_rotations[next_frame[i]], c.local_positions_m[next_frame[i]])
                        next_frame[i] += 1
        for i, items in enumerate(F.advance_features(incs)):
            got[i] += items
        rounds += 1
    for i, inc in enumerate(incs):
        got[i] += inc.flush()
        assert [k for k, _ in got[i]] == list(range(n[i]))
        x = np.stack([v for _, v in got[i]])
        assert np.abs(x - alone[i]).max() <= 1e-12 * max(1.0, np.abs(alone[i]).max()), i


def test_one_stream_failing_in_a_shared_computation_costs_only_that_stream(sample_dir):
    cfg = FeatureConfig()
    m = resample(load_motion(sample_dir / "cmu" / "02_01.bvh"), 30.0).frames(0, 20)
    good, bad = IncrementalFeatures(m.skeleton, cfg), IncrementalFeatures(m.skeleton, cfg)
    alone = _stream(m, cfg)
    out, errors = [], []
    with np.errstate(all="ignore"):
        for f in range(m.n_frames):
            good.stage(m.local_rotations[f], m.local_positions_m[f])
            # finite but absurd: overflows to inf / nan inside the physics
            bad.stage(m.local_rotations[f], m.local_positions_m[f] * (1e300 if f == 9 else 1.0))
            res = F.advance_features([bad, good], on_error=lambda i, exc: errors.append((i, str(exc))))
            out += res[1]
            assert all(np.isfinite(v).all() for _, v in res[0])  # never a non-finite feature frame
    out += good.flush()
    assert np.array_equal(np.stack([v for _, v in out]), alone)
    assert errors and {i for i, _ in errors} == {0} and "non-finite features" in errors[0][1]


def test_last_physics_of_a_shared_computation_is_the_streams_own(sample_dir):
    """After advance_features over two streams (CMU and HDM05 skeletons), each
    stream's last_physics holds its own frames, as the stream alone computes them."""
    cfg = FeatureConfig()
    clips = [
        resample(load_motion(p), 30.0).frames(0, 12)
        for p in (sample_dir / "cmu" / "02_01.bvh", next(iter(_hdm(sample_dir, "kickLFront"))))
    ]
    shared = [IncrementalFeatures(c.skeleton, cfg) for c in clips]
    alone = [IncrementalFeatures(c.skeleton, cfg) for c in clips]
    for f in range(12):
        for inc, c in zip(shared, clips):
            inc.stage(c.local_rotations[f], c.local_positions_m[f])
        F.advance_features(shared)
        for s, a, c in zip(shared, alone, clips):
            a.push(c.local_rotations[f], c.local_positions_m[f])
            if f >= 6:
                (fs, ps), (fa, pa) = s.last_physics, a.last_physics
                assert np.array_equal(fs, fa) and ps.body is s.body
                for name in ("joint_torques_nm", "contact_forces_n", "com_m", "floor_m", "residual"):
                    assert np.allclose(getattr(ps, name), getattr(pa, name), rtol=0, atol=1e-9), name
                assert np.allclose(ps.kin.landmarks_m, pa.kin.landmarks_m, rtol=0, atol=1e-12)


def _without_joints(m, drop: set[str]):
    """Motion ``m`` without the joints ``drop`` and their descendants (a
    sender or exporter that writes no toes)."""
    sk = m.skeleton
    gone: set[int] = set()
    for j, n in enumerate(sk.names):
        if n in drop or (j > 0 and sk.parents[j] in gone):
            gone.add(j)
    keep = [j for j in range(sk.n_joints) if j not in gone]
    new = {j: i for i, j in enumerate(keep)}
    bare = Skeleton(
        names=tuple(sk.names[j] for j in keep),
        parents=np.array([new[sk.parents[j]] if j else -1 for j in keep]),
        offsets_m=sk.offsets_m[keep],
        is_end_site=sk.is_end_site[keep],
        channels=tuple(sk.channels[j] for j in keep),
    )
    return dataclasses.replace(
        m, skeleton=bare, local_rotations=m.local_rotations[:, keep], local_positions_m=m.local_positions_m[:, keep]
    )


@pytest.mark.parametrize(
    "name, toes",
    [
        ("hdm05/HDM_bd_jogLeftCircle4StepsRstart_001_120.amc", {"ltoes", "rtoes"}),
        ("cmu/02_01.bvh", {"lFoot_end", "rFoot_end"}),  # this rig's toe tip is the foot's end site
    ],
)
def test_files_without_toes_get_the_live_streams_derived_toes(sample_dir, name, toes):
    from torquematch.index.landmarks import motion_with_derived_toes

    m = load_motion(sample_dir / name)
    bare = _without_joints(m, toes)
    with pytest.raises(TorquematchError, match="l_toe"):
        F.map_landmarks(bare.skeleton)
    cfg = FeatureConfig()
    ph = batch_physics(bare, cfg)  # raised before: a toe-less file could not be indexed
    # physics still holds: walking carries body weight on average
    assert ph.ground_reaction_n[:, 1].mean() / BW_N == pytest.approx(1.0, abs=0.10)
    got = batch_features(bare, cfg)
    # the streaming driver on the completed frames (what stream.window feeds it) gives the same features
    full = motion_with_derived_toes(F._prepare_motion(bare, cfg.rate_hz))
    assert full.skeleton.n_joints == bare.skeleton.n_joints + 2
    _assert_same(_stream(full, cfg), got, 1e-9)
    # and close to the features with the recorded toes: the derived tips are proportions, not these feet
    ref = batch_features(m, cfg)
    corr = [np.corrcoef(got[:, d], ref[:, d])[0, 1] for d in range(ref.shape[1]) if ref[:, d].std() > 1e-6]
    assert np.median(corr) > 0.9, np.round(corr, 3)


def test_streams_of_one_rig_share_its_arrays_bit_for_bit(sample_dir, monkeypatch):
    """Streams of one skeleton (same_key) use one copy of the landmark map and body in a
    shared computation; a stream of another rig keeps its own. The features equal those of
    every stream's arrays stacked per frame, to the bit."""
    cfg = FeatureConfig()
    hdm = [resample(load_motion(p), 30.0) for p in sorted((sample_dir / "hdm05").glob("HDM_bd_*.amc"))[:3]]
    cmu = resample(load_motion(sample_dir / "cmu" / "13_11.bvh"), 30.0)
    clips = hdm + [cmu]

    def run() -> list[np.ndarray]:
        incs = [IncrementalFeatures(c.skeleton, cfg, up_axis=c.up_axis) for c in clips]
        got: list[list] = [[] for _ in clips]
        for f0 in range(0, min(c.n_frames for c in clips) - 4, 4):
            for inc, c in zip(incs, clips):
                for f in range(f0, f0 + 4):
                    inc.stage(c.local_rotations[f], c.local_positions_m[f])
            for i, items in enumerate(F.advance_features(incs)):
                got[i] += items
        keys = [inc._front.same_key for inc in incs]
        assert keys[0] == keys[1] == keys[2] and keys[3] != keys[0]
        return [np.stack([v for _, v in g]) for g in got]

    calls = []
    distinct = F._distinct
    monkeypatch.setattr(F, "_distinct", lambda fronts, rows: calls.append(len(fronts)) or distinct(fronts, rows))
    shared = run()
    assert calls and max(calls) == 4
    monkeypatch.setattr(F, "_distinct", lambda fronts, rows: (fronts, rows))  # every stream's own arrays
    own = run()
    assert all(a.tobytes() == b.tobytes() for a, b in zip(shared, own))


def test_staging_in_chunks_of_any_size_equals_pushing_frame_by_frame(sample_dir):
    """The stream's history (moved back to the front of its arrays as it fills, grown for a
    chunk bigger than its slack) gives the same features, to the bit, whether frames come
    one at a time or staged in chunks of 1 to 150 frames per advance_features."""
    m = resample(load_motion(sample_dir / "cmu" / "02_04.bvh"), 30.0)
    rot, pos = (np.concatenate([x, x[::-1], x]) for x in (m.local_rotations, m.local_positions_m))  # 3 takes
    n_frames = len(rot)
    cfg = FeatureConfig()
    one = IncrementalFeatures(m.skeleton, cfg, up_axis=m.up_axis)
    ref = [x for f in range(n_frames) for x in one.push(rot[f], pos[f])] + one.flush()
    inc = IncrementalFeatures(m.skeleton, cfg, up_axis=m.up_axis)
    got, f, sizes = [], 0, [1, 2, 150, 5, 1, 64, 3, 200]
    for k in range(10_000):
        if f >= n_frames:
            break
        n = min(sizes[k % len(sizes)], n_frames - f)
        for g in range(f, f + n):
            inc.stage(rot[g], pos[g])
        got += F.advance_features([inc])[0]
        f += n
    got += inc.flush()
    assert n_frames > 300 and [i for i, _ in got] == [i for i, _ in ref] == list(range(n_frames))
    assert all(a.tobytes() == b.tobytes() for (_, a), (_, b) in zip(got, ref))


def test_cached_front_ends_give_each_file_its_own_features(sample_dir, shared_data, monkeypatch):
    """batch_physics caches the skeleton-constant front end (landmark map, rest
    pose, body) per rig; a rig whose rest pose is not anatomical (Bandai) fits
    its body to each clip's first frame, so a clip read after another of the
    same rig must get exactly the features it gets alone."""
    bandai = sorted((shared_data / "bandai").glob("dataset-2_*.bvh"))[:2]
    hdm = sorted(_hdm(sample_dir, "squat"))[:1] + sorted(_hdm(sample_dir, "kickLFront"))[:1]
    cfg = FeatureConfig()
    for first, second in (bandai, hdm):
        monkeypatch.setattr(F, "_BATCH_FRONTS", {})
        alone = batch_features(load_motion(second), cfg)
        monkeypatch.setattr(F, "_BATCH_FRONTS", {})
        batch_features(load_motion(first), cfg)
        after = batch_features(load_motion(second), cfg)
        assert len(F._BATCH_FRONTS) == 1  # one rig: one cached front end
        assert after.tobytes() == alone.tobytes()
    (cached,) = F._BATCH_FRONTS.values()
    assert cached.body is not None  # HDM05's rest pose is anatomical: its body is cached too
