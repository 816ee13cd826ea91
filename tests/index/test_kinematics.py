"""Resampling, slerp, axis change, root normalization, heading frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from torquematch.index.io import load_motion
from torquematch.index.kinematics import (
    facing_directions,
    forward_kinematics,
    normalize_root,
    quat_slerp,
    resample,
    resample_times,
    to_y_up,
    world_to_heading_frame,
)
from torquematch.index.landmarks import map_landmarks
from torquematch.index.motion import Motion, Skeleton


def chain_skeleton(names=("root", "a", "b", "c")) -> Skeleton:
    j = len(names)
    offsets = np.zeros((j, 3))
    offsets[1:] = [[0.1 * k, 0.2, -0.05 * k] for k in range(1, j)]
    return Skeleton(tuple(names), np.arange(-1, j - 1), offsets, np.zeros(j, bool), tuple(() for _ in names))


def random_motion(skel: Skeleton, frames: int, rate_hz: float, seed: int = 0, up_axis: str = "y") -> Motion:
    rng = np.random.default_rng(seed)
    rot = Rotation.random(frames * skel.n_joints, random_state=seed).as_quat().reshape(frames, skel.n_joints, 4)
    pos = np.broadcast_to(skel.offsets_m, (frames, skel.n_joints, 3)).copy()
    pos[:, 0] = rng.normal(size=(frames, 3))
    return Motion(skel, rot, pos, rate_hz, up_axis=up_axis)


def same_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|cos| of the angle between quaternions: 1 when they are the same rotation."""
    return np.abs(np.sum(a * b, axis=-1))


# --------------------------------------------------------------------------
# slerp and resampling
# --------------------------------------------------------------------------


def test_quat_slerp_matches_scipy_and_handles_sign():
    r = Rotation.random(200, random_state=1).as_quat()
    q0, q1 = r[:100], r[100:]
    t = np.linspace(0.0, 1.0, 100)
    ours = quat_slerp(q0, q1, t)
    ref = np.array([Slerp([0, 1], Rotation.from_quat([a, b]))(u).as_quat() for a, b, u in zip(q0, q1, t)])
    assert np.allclose(same_rotation(ours, ref), 1.0, atol=1e-12)
    assert np.allclose(np.linalg.norm(ours, axis=-1), 1.0, atol=1e-14)
    # q1 and -q1 are the same rotation: the result must not depend on the sign.
    assert np.allclose(same_rotation(quat_slerp(q0, -q1, t), ours), 1.0, atol=1e-12)
    # Endpoints and identical inputs (theta = 0) are exact.
    assert np.allclose(quat_slerp(q0, q1, 0.0), q0)
    assert np.allclose(same_rotation(quat_slerp(q0, q1, 1.0), q1), 1.0)
    assert np.allclose(quat_slerp(q0, q0, 0.3), q0)


def test_decimation_120_to_30_keeps_every_fourth_frame(sample_dir: Path):
    m = load_motion(sorted((sample_dir / "hdm05").glob("HDM_bd_*.amc"))[0])
    assert m.rate_hz == 120
    d = resample(m, 30.0)
    assert d.rate_hz == 30.0
    assert d.n_frames == len(range(0, m.n_frames, 4))
    assert np.array_equal(d.local_rotations, m.local_rotations[::4])
    assert np.array_equal(d.local_positions_m, m.local_positions_m[::4])
    assert d.skeleton is m.skeleton


def constant_spin(times_s: np.ndarray, omega_rad_s: float, axis: np.ndarray, q_start: np.ndarray) -> np.ndarray:
    """q(t) = exp(omega t axis / 2) * q_start, analytic, (T, 4)."""
    return (Rotation.from_rotvec(np.outer(times_s * omega_rad_s, axis)) * Rotation.from_quat(q_start)).as_quat()


def test_slerp_resampling_120_to_50_is_exact_on_constant_angular_velocity():
    skel = chain_skeleton()
    f = 241  # 2 s at 120 Hz
    t_in = np.arange(f) / 120.0
    axes = np.array([[1, 0, 0], [0, 0.6, 0.8], [0.48, 0.6, 0.64], [0, 0, 1.0]])
    omegas = np.array([0.5, 3.0, 7.0, 12.0])  # up to 0.1 rad per input frame
    starts = Rotation.random(4, random_state=3).as_quat()
    rot = np.stack([constant_spin(t_in, w, a, q) for w, a, q in zip(omegas, axes, starts)], axis=1)
    # Root moves along a straight line at constant speed: linear interpolation is exact too.
    pos = np.broadcast_to(skel.offsets_m, (f, 4, 3)).copy()
    pos[:, 0] = np.outer(t_in, [0.3, 0.0, -1.2]) + [1.0, 0.9, 2.0]
    m = Motion(skel, rot, pos, 120.0)
    r = resample(m, 50.0)
    assert r.rate_hz == 50.0
    t_out = np.arange(r.n_frames) / 50.0
    assert r.n_frames == 101 and np.isclose(t_out[-1], t_in[-1])  # t_k <= last frame time
    expected = np.stack([constant_spin(t_out, w, a, q) for w, a, q in zip(omegas, axes, starts)], axis=1)
    assert np.max(1.0 - same_rotation(r.local_rotations, expected)) < 1e-9
    # Component-wise agreement up to sign, to 1e-9.
    sign = np.sign(np.sum(r.local_rotations * expected, axis=-1, keepdims=True))
    assert np.max(np.abs(r.local_rotations - sign * expected)) < 1e-9
    assert np.max(np.abs(np.linalg.norm(r.local_rotations, axis=-1) - 1.0)) < 1e-12
    assert np.max(np.abs(r.local_positions_m[:, 0] - (np.outer(t_out, [0.3, 0.0, -1.2]) + [1.0, 0.9, 2.0]))) < 1e-12


def test_resample_times_irregular_timestamps_and_bounds():
    skel = chain_skeleton()
    m = random_motion(skel, 5, 10.0)
    times = np.array([0.0, 0.1, 0.25, 0.3, 0.5])
    out_t = np.array([-1.0, 0.0, 0.175, 0.3, 0.5, 2.0])
    rot, pos = resample_times(times, m.local_rotations, m.local_positions_m, out_t)
    assert rot.shape == (6, 4, 4) and pos.shape == (6, 4, 3)
    assert np.allclose(same_rotation(rot[0], m.local_rotations[0]), 1.0)  # held ends
    assert np.allclose(same_rotation(rot[-1], m.local_rotations[-1]), 1.0)
    assert np.allclose(pos[0], m.local_positions_m[0]) and np.allclose(pos[-1], m.local_positions_m[-1])
    assert np.allclose(same_rotation(rot[3], m.local_rotations[3]), 1.0)
    mid = quat_slerp(m.local_rotations[1], m.local_rotations[2], 0.5)
    assert np.allclose(same_rotation(rot[2], mid), 1.0)
    assert np.allclose(pos[2], 0.5 * (m.local_positions_m[1] + m.local_positions_m[2]))
    with pytest.raises(ValueError, match="strictly increasing"):
        resample_times(times[::-1], m.local_rotations, m.local_positions_m, out_t)
    with pytest.raises(ValueError, match="agree on F"):
        resample_times(times[:4], m.local_rotations, m.local_positions_m, out_t)


# --------------------------------------------------------------------------
# Axes, normalization, heading
# --------------------------------------------------------------------------


def test_to_y_up_gives_the_y_up_world():
    skel = chain_skeleton()
    y_up = random_motion(skel, 20, 30.0, seed=5)
    # The same motion captured z up: world rotated +90 degrees about x (y -> z).
    to_z = Rotation.from_euler("x", 90, degrees=True)
    rot = y_up.local_rotations.copy()
    pos = y_up.local_positions_m.copy()
    rot[:, 0] = (to_z * Rotation.from_quat(rot[:, 0])).as_quat()
    pos[:, 0] = to_z.apply(pos[:, 0])
    z_up = Motion(skel, rot, pos, 30.0, up_axis="z")
    x_z, _ = forward_kinematics(z_up)
    x_y, r_y = forward_kinematics(y_up)
    assert np.allclose(x_z, to_z.apply(x_y.reshape(-1, 3)).reshape(x_y.shape))  # the premise
    conv = to_y_up(z_up)
    assert conv.up_axis == "y" and z_up.up_axis == "z"
    x_c, r_c = forward_kinematics(conv)
    assert np.allclose(x_c, x_y, atol=1e-12)
    assert np.allclose(same_rotation(r_c, r_y), 1.0)
    assert to_y_up(y_up) is y_up


def _real_clips(sample_dir: Path, shared: Path | None) -> list[Path]:
    clips = [sample_dir / "cmu" / "02_01.bvh", sample_dir / "cmu" / "13_11.bvh"]
    clips += [sorted((sample_dir / "hdm05").glob(f"HDM_{a}_*.amc"))[-1] for a in ("bd", "bk", "dg")]
    if shared is not None:
        clips += sorted((shared / "bandai").glob("*walk-turn*.bvh"))[:2]
    return clips


def test_normalize_root_on_real_clips(sample_dir: Path, request):
    try:
        shared = request.getfixturevalue("shared_data")
    except pytest.skip.Exception:
        shared = None
    clips = _real_clips(sample_dir, shared)
    for path in clips:
        m = load_motion(path)
        lm = map_landmarks(m.skeleton)
        root = lm.driver_joint["pelvis"]
        x0, _ = forward_kinematics(m)
        n = normalize_root(m)
        x, _ = forward_kinematics(n)
        assert n.up_axis == "y"
        assert np.allclose(x[0, root, [0, 2]], 0.0, atol=1e-6), path.name
        assert np.isclose(x[0, root, 1], x0[0, root, 1]), path.name  # height kept
        f = facing_directions(x, lm)
        assert np.allclose(f[0], [0.0, 0.0, 1.0], atol=1e-6), path.name
        # A rigid transform of the whole world: every distance is kept.
        d0 = np.linalg.norm(x0[:, 1:] - x0[:, :1], axis=-1)
        assert np.allclose(np.linalg.norm(x[:, 1:] - x[:, :1], axis=-1), d0, atol=1e-9)
        # Normalizing twice changes nothing.
        again, _ = forward_kinematics(normalize_root(n))
        assert np.allclose(again, x, atol=1e-9)
    assert len(clips) >= 5


def test_normalize_root_without_hips_uses_root_z_axis():
    skel = chain_skeleton(("pelvisbone", "x1", "x2", "x3"))
    m = random_motion(skel, 10, 30.0, seed=7)
    n = normalize_root(m)
    x, r = forward_kinematics(n)
    assert np.allclose(x[0, 0, [0, 2]], 0.0, atol=1e-12)
    z = Rotation.from_quat(r[0, 0]).apply([0.0, 0.0, 1.0])
    assert abs(z[0]) < 1e-9 and z[2] > 0.0  # root +z now in the y-z plane, towards +z


def test_facing_directions_fill_degenerate_frames():
    x = np.zeros((4, 4, 3))
    x[:, 1] = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 1, 0]]  # left hip
    # Frames 1 and 3: hip line vertical (lying on the side): no facing of their own.
    f = facing_directions(x, (1, 2))
    assert np.allclose(f, [[0, 0, 1], [0, 0, 1], [-1, 0, 0], [-1, 0, 0]])


def test_world_to_heading_frame():
    facing = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.3, -2.0]])
    origin = np.array([[0.0, 0.9, 0.0], [1.0, 0.9, 2.0], [-1.0, 1.0, -1.0]])
    # One metre ahead, 0.5 m to the left (left = up x facing), 1.2 m high, per frame.
    left = np.cross([0.0, 1.0, 0.0], facing / np.linalg.norm(facing, axis=1, keepdims=True))
    left[:, 1] = 0.0
    left /= np.linalg.norm(left, axis=1, keepdims=True)
    fwd = facing.copy()
    fwd[:, 1] = 0.0
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    base = origin * [1.0, 0.0, 1.0]
    pts = np.stack([base + fwd + 0.5 * left + [0.0, 1.2, 0.0], base], axis=1)
    local = world_to_heading_frame(pts, origin, facing)
    assert np.allclose(local[:, 0], [0.5, 1.2, 1.0])
    assert np.allclose(local[:, 1], 0.0)
    assert np.allclose(world_to_heading_frame(pts[:, 0], origin, facing), local[:, 0])
    # Facing +z from the origin: the identity on x and z.
    p = np.random.default_rng(0).normal(size=(3, 5, 3))
    ident = world_to_heading_frame(p, np.zeros((3, 3)), np.tile([0.0, 0.0, 1.0], (3, 1)))
    assert np.allclose(ident, p)
    with pytest.raises(ValueError):
        world_to_heading_frame(pts, origin[:2], facing)


def test_quaternion_helpers_equal_numpys_to_the_bit():
    """quat_apply's cross product and quat_multiply's component split are np.cross's and
    np.moveaxis's arithmetic (forward kinematics, and so every feature, keep their bits)."""
    from torquematch.index import kinematics as K

    rng = np.random.default_rng(11)
    a, b = rng.normal(size=(50, 7, 3)), rng.normal(size=(7, 3))  # broadcasting, as np.cross does
    assert K._cross(a, b).tobytes() == np.cross(a, b).tobytes()
    q, r = rng.normal(size=(40, 4)), rng.normal(size=(40, 4))
    ax, ay, az, aw = np.moveaxis(q, -1, 0)
    bx, by, bz, bw = np.moveaxis(r, -1, 0)
    ref = np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                    aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], axis=-1)  # fmt: skip
    assert K.quat_multiply(q, r).tobytes() == ref.tobytes()
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    u, w, v = q[:, :3], q[:, 3:4], rng.normal(size=(40, 3))
    t = 2.0 * np.cross(u, v)
    assert K.quat_apply(q, v).tobytes() == (v + w * t + np.cross(u, t)).tobytes()


def test_forward_kinematics_by_depth_equals_the_joint_by_joint_recursion_to_the_bit(sample_dir: Path):
    """_propagate steps through the tree one depth at a time (all joints of a depth at once);
    the world poses equal those of one step per joint, bit for bit, for both rotation forms
    (live reports must not change), on a real clip and a branching toy tree."""
    from torquematch.index import kinematics as K

    def per_joint(parents, rots, locs, compose, rotate):
        pos, rot = np.empty_like(locs), np.empty_like(rots)
        pos[:, 0], rot[:, 0] = locs[:, 0], rots[:, 0]
        for j in range(1, len(parents)):
            p = parents[j]
            pos[:, j] = pos[:, p] + rotate(rot[:, p], locs[:, j])
            rot[:, j] = compose(rot[:, p], rots[:, j])
        return pos, rot

    m = load_motion(sample_dir / "hdm05" / "HDM_dg_squat1Reps_033_120.amc")
    q, x = m.local_rotations[:9], m.local_positions_m[:9]
    levels = K._depth_levels(m.skeleton.parents)
    assert 1 < len(levels) < m.skeleton.n_joints - 1 and sum(len(js) for js, _ in levels) == m.skeleton.n_joints - 1
    mats = K.quat_to_matrix(q)
    for got, want in (
        (K._propagate(m.skeleton.parents, mats, x, np.matmul, K._matrix_apply),
         per_joint(m.skeleton.parents, mats, x, np.matmul, K._matrix_apply)),
        (K._propagate(m.skeleton.parents, q, x, K.quat_multiply, K.quat_apply),
         per_joint(m.skeleton.parents, q, x, K.quat_multiply, K.quat_apply)),
    ):  # fmt: skip
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    toy = np.array([-1, 0, 1, 0, 3, 1, 5])  # depths 1, 2, 1, 2, 2, 3
    assert [js.tolist() for js, _ in K._depth_levels(toy)] == [[1, 3], [2, 4, 5], [6]]
    rng = np.random.default_rng(3)
    tq = rng.normal(size=(4, 7, 4))
    tq /= np.linalg.norm(tq, axis=-1, keepdims=True)
    tx = rng.normal(size=(4, 7, 3))
    got = K._propagate(toy, tq, tx, K.quat_multiply, K.quat_apply)
    want = per_joint(toy, tq, tx, K.quat_multiply, K.quat_apply)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
