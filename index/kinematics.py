"""Forward kinematics, resampling and root normalization, vectorized over frames.

The only Python loop is over joints (tens), never over frames (thousands).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .motion import Motion, Skeleton


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of quaternions (..., 4), scalar last."""
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]  # (moveaxis: the same views, slower)
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_apply(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4), scalar last."""
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross over the last axis of 3-vectors, by its own arithmetic (the same
    products and differences, so the same bits) without its fixed overhead,
    which dominated the forward kinematics of a live poll batch."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4), scalar last."""
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _propagate(
    parents: np.ndarray, local_rotations: np.ndarray, local_positions: np.ndarray, compose, rotate
) -> tuple[np.ndarray, np.ndarray]:
    """The forward-kinematics recursion, for any rotation representation.

    ``compose(parent, local)`` chains two rotations and ``rotate(r, v)`` applies
    one to vectors; arrays are (F, J, ...) and joints are in topological order,
    so one pass over the joints (a loop over joints, never over frames) suffices:
    ``R[j] = R[p] * local_R[j]``, ``x[j] = x[p] + R[p] local_x[j]``.
    """
    positions = np.empty_like(local_positions)
    rotations = np.empty_like(local_rotations)
    positions[:, 0] = local_positions[:, 0]
    rotations[:, 0] = local_rotations[:, 0]
    # Every joint of one depth at once (their parents are one level up, done): ~8 steps instead of one per
    # joint (31 for HDM05), the same products on the same operands, so the same bits. The per-step numpy
    # overhead dominated the forward kinematics of a live poll batch (a few frames).
    for js, ps in _depth_levels(parents):
        rp = rotations[:, ps]
        positions[:, js] = positions[:, ps] + rotate(rp, local_positions[:, js])
        rotations[:, js] = compose(rp, local_rotations[:, js])
    return positions, rotations


_LEVELS: dict[bytes, list[tuple[np.ndarray, np.ndarray]]] = {}


def _depth_levels(parents: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """(joints, their parents) per depth 1, 2, ... of a topologically ordered
    tree (parents (J,), the root's ignored); cached per tree."""
    parents = np.asarray(parents, dtype=np.int64)
    key = parents.tobytes()
    levels = _LEVELS.get(key)
    if levels is None:
        depth = np.zeros(len(parents), dtype=np.int64)
        for j in range(1, len(parents)):
            depth[j] = depth[parents[j]] + 1
        levels = []
        for d in range(1, int(depth.max(initial=0)) + 1):
            js = np.flatnonzero(depth == d)
            levels.append((js, parents[js]))
        if len(_LEVELS) < 256:  # a handful of skeletons in practice; bounded all the same
            _LEVELS[key] = levels
    return levels


def _matrix_apply(r: np.ndarray, v: np.ndarray) -> np.ndarray:
    return (r @ v[..., None])[..., 0]


def forward_kinematics_arrays(
    skeleton: Skeleton, local_rotations: np.ndarray, local_positions_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World pose of every joint from local poses.

    Parameters
    ----------
    skeleton : Skeleton with J joints
    local_rotations : (F, J, 4) quaternions (x, y, z, w), joint relative to parent
    local_positions_m : (F, J, 3) translations from parent in the parent frame, m

    Returns
    -------
    positions_m : (F, J, 3) world positions, m
    rotations : (F, J, 4) world orientations, quaternions (x, y, z, w)
    """
    return _propagate(
        skeleton.parents,
        np.asarray(local_rotations, dtype=np.float64),
        np.asarray(local_positions_m, dtype=np.float64),
        quat_multiply,
        quat_apply,
    )


def forward_kinematics_matrices(
    skeleton: Skeleton, local_rotations: np.ndarray, local_positions_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``forward_kinematics_arrays`` with world rotation matrices: positions
    (F, J, 3) m and rotations (F, J, 3, 3). The same poses (to rounding), but
    one matrix product per joint, which keeps the one-frame stream calls of the
    feature pipeline cheap."""
    return _propagate(
        skeleton.parents,
        quat_to_matrix(np.asarray(local_rotations, dtype=np.float64)),
        np.asarray(local_positions_m, dtype=np.float64),
        np.matmul,
        _matrix_apply,
    )


def rest_positions(parents: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """World positions (J, 3) of the rest pose (every local rotation the
    identity) from parent indices (J,) and offsets (J, 3), in the offsets' unit."""
    offsets = np.asarray(offsets, dtype=np.float64)
    identity = np.zeros((1, len(offsets), 4))
    identity[..., 3] = 1.0
    positions, _ = _propagate(np.asarray(parents), identity, offsets[None], quat_multiply, quat_apply)
    return positions[0]


def forward_kinematics(motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """World positions (F, J, 3) in m and orientations (F, J, 4) of every joint
    and end site of ``motion``, in the motion's own axes (see ``to_y_up``)."""
    return forward_kinematics_arrays(motion.skeleton, motion.local_rotations, motion.local_positions_m)


# --------------------------------------------------------------------------
# Resampling
# --------------------------------------------------------------------------


def quat_slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions, vectorized.

    Parameters
    ----------
    q0, q1 : (..., 4) unit quaternions (x, y, z, w), broadcastable
    t : (...) interpolation parameter, broadcastable to the leading shape;
        0 gives q0, 1 gives q1 (up to sign)

    Returns
    -------
    (..., 4) unit quaternions on the shorter arc from q0 to q1 (q1 is flipped
    to -q1 when that is nearer: q and -q are the same rotation).
    """
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)[..., None]
    q1 = np.where(np.sum(q0 * q1, axis=-1, keepdims=True) < 0.0, -q1, q1)
    # 4-D angle between q0 and q1 (half the relative rotation angle), stable
    # for tiny and large angles alike.
    theta = 2.0 * np.arctan2(np.linalg.norm(q0 - q1, axis=-1), np.linalg.norm(q0 + q1, axis=-1))[..., None]
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-9
    safe = np.where(small, 1.0, sin_theta)
    w0 = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(small, t, np.sin(t * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def resample_times(
    times_s: np.ndarray,
    local_rotations: np.ndarray,
    local_positions_m: np.ndarray,
    out_times_s: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate local poses sampled at ``times_s`` onto ``out_times_s``.

    Slerp per joint for rotations, linear for positions, between the two
    samples that bracket each output time. Output times before the first or
    after the last sample take the end pose (no extrapolation).

    Parameters
    ----------
    times_s : (F,) strictly increasing sample times, s
    local_rotations : (F, J, 4) quaternions (x, y, z, w)
    local_positions_m : (F, J, 3) m
    out_times_s : (K,) output times, s

    Returns
    -------
    rotations : (K, J, 4), positions_m : (K, J, 3)
    """
    times_s = np.asarray(times_s, dtype=np.float64)
    out_times_s = np.asarray(out_times_s, dtype=np.float64).reshape(-1)
    rot = np.asarray(local_rotations, dtype=np.float64)
    pos = np.asarray(local_positions_m, dtype=np.float64)
    f = times_s.shape[0] if times_s.ndim == 1 else -1
    if f < 1 or rot.shape[:1] != (f,) or pos.shape[:1] != (f,):
        raise ValueError(
            f"times (F,), rotations (F, J, 4) and positions (F, J, 3) must agree on F; got "
            f"{times_s.shape}, {rot.shape}, {pos.shape}"
        )
    if not np.all(np.isfinite(times_s)) or np.any(np.diff(times_s) <= 0.0):
        raise ValueError("sample times must be finite and strictly increasing")
    if f == 1:
        k = out_times_s.shape[0]
        return np.repeat(rot, k, axis=0), np.repeat(pos, k, axis=0)
    i = np.clip(np.searchsorted(times_s, out_times_s, side="right") - 1, 0, f - 2)
    u = np.clip((out_times_s - times_s[i]) / (times_s[i + 1] - times_s[i]), 0.0, 1.0)
    rotations = quat_slerp(rot[i], rot[i + 1], u[:, None])
    positions = pos[i] + u[:, None, None] * (pos[i + 1] - pos[i])
    return rotations, positions


def decimation_step(from_hz: float, to_hz: float) -> int | None:
    """n when ``from_hz / to_hz`` is the integer n >= 1 (to 1e-9): ``resample``
    then keeps frames 0, n, 2n, ...; None when it interpolates."""
    ratio = from_hz / to_hz
    n = int(round(ratio))
    return n if n >= 1 and abs(ratio - n) < 1e-9 * max(1.0, ratio) else None


def at_rate(motion: Motion, rate_hz: float) -> Motion:
    """``motion`` itself when it is at ``rate_hz`` (to 1e-9), else ``resample(motion, rate_hz)``."""
    if abs(motion.rate_hz - rate_hz) < 1e-9 * rate_hz:
        return motion
    return resample(motion, rate_hz)


def resample(motion: Motion, rate_hz: float) -> Motion:
    """``motion`` at ``rate_hz``.

    When ``motion.rate_hz / rate_hz`` is an integer n this is exact
    decimation, frames 0, n, 2n, ... (120 -> 30 Hz keeps every 4th frame,
    as the thesis does). Otherwise poses are interpolated (slerp / linear) at
    t_k = k / rate_hz for every t_k up to the last frame's time.
    """
    if not (rate_hz > 0 and np.isfinite(rate_hz)):
        raise ValueError(f"target rate must be positive, got {rate_hz}")
    if motion.n_frames == 0:
        return replace(motion, rate_hz=float(rate_hz), metadata=dict(motion.metadata))
    n = decimation_step(motion.rate_hz, rate_hz)
    if n is not None:
        out = motion.frames(0, None, n)
        out.rate_hz = float(rate_hz)
        return out
    times = np.arange(motion.n_frames) / motion.rate_hz
    last = times[-1]
    # Tolerance so that a grid point landing on the last frame is kept.
    k = int(np.floor(last * rate_hz + 1e-9)) + 1
    out_times = np.arange(k) / rate_hz
    rot, pos = resample_times(times, motion.local_rotations, motion.local_positions_m, out_times)
    return replace(
        motion, local_rotations=rot, local_positions_m=pos, rate_hz=float(rate_hz), metadata=dict(motion.metadata)
    )


# --------------------------------------------------------------------------
# Axes and root normalization
# --------------------------------------------------------------------------

# -90 degrees about x: (x, y, z) -> (x, z, -y). Old +z (up) becomes +y, old +y
# becomes -z, x stays; a proper rotation, so handedness is kept.
Z_UP_TO_Y_UP = np.array([-np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)])
#: The same rotation as an exact matrix (the feature pipeline applies it to world points).
Z_UP_TO_Y_UP_MATRIX = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def _rotate_world(motion: Motion, q: np.ndarray, translation_m: np.ndarray | None = None) -> Motion:
    """Apply the world transform x -> q * (x + translation) to a motion (root only)."""
    q = np.broadcast_to(np.asarray(q, dtype=np.float64), (motion.n_frames, 4))
    rot = motion.local_rotations.copy()
    pos = motion.local_positions_m.copy()
    root = pos[:, 0] if translation_m is None else pos[:, 0] + translation_m
    rot[:, 0] = quat_multiply(q, rot[:, 0])
    pos[:, 0] = quat_apply(q, root)
    return replace(motion, local_rotations=rot, local_positions_m=pos, metadata=dict(motion.metadata))


def to_y_up(motion: Motion) -> Motion:
    """The motion with y up: a z-up motion is rotated -90 degrees about x
    (x stays, new y = old z, new z = -old y) by premultiplying the root
    rotation and rotating the root translation. A y-up motion is returned
    unchanged (the same object)."""
    if motion.up_axis == "y":
        return motion
    out = _rotate_world(motion, Z_UP_TO_Y_UP)
    out.up_axis = "y"
    return out


def facing_directions(world_positions_m: np.ndarray, lmap) -> np.ndarray:
    """Horizontal facing direction per frame, y up.

    facing = normalize(horizontal part of (l_hip - r_hip) x up): with y up and
    facing +z, left is +x. Frames where the hip line is (nearly) vertical,
    e.g. lying on the side, take the nearest valid frame's facing (+z if none).

    Parameters
    ----------
    world_positions_m : (F, J, 3) joint world positions, y up, m
    lmap : a ``landmarks.LandmarkMap`` for the skeleton (or a pair of
        (left hip, right hip) joint indices)

    Returns
    -------
    (F, 3) unit vectors with zero y component.
    """
    x = np.asarray(world_positions_m, dtype=np.float64)
    if isinstance(lmap, (tuple, list)):
        li, ri = lmap
        left, right = x[:, li], x[:, ri]
    else:
        li, ri = lmap.index("l_hip"), lmap.index("r_hip")
        left = lmap.weights[li, 0] * x[:, lmap.joints[li, 0]] + lmap.weights[li, 1] * x[:, lmap.joints[li, 1]]
        right = lmap.weights[ri, 0] * x[:, lmap.joints[ri, 0]] + lmap.weights[ri, 1] * x[:, lmap.joints[ri, 1]]
    hip = left - right
    # (hx, hy, hz) x (0, 1, 0) = (-hz, 0, hx)
    facing = np.stack([-hip[:, 2], np.zeros(len(hip)), hip[:, 0]], axis=1)
    return _unit_horizontal(facing)


def _unit_horizontal(v: np.ndarray) -> np.ndarray:
    """Normalize horizontal vectors (F, 3); degenerate frames copy the nearest valid one."""
    v = v.copy()
    v[:, 1] = 0.0
    n = np.linalg.norm(v, axis=1)
    ok = n > 1e-6 * max(1.0, float(n.max(initial=0.0)))
    if not ok.any():
        out = np.zeros_like(v)
        out[:, 2] = 1.0
        return out
    v[ok] /= n[ok, None]
    if not ok.all():
        f = len(v)
        idx = np.where(ok, np.arange(f), -1)
        fwd = np.maximum.accumulate(idx)  # last valid at or before
        bwd = np.where(ok, np.arange(f), f)[::-1]
        bwd = np.minimum.accumulate(bwd)[::-1]  # first valid at or after
        src = np.where(fwd >= 0, fwd, bwd)
        v = v[src]
    return v


def _root_facing(motion: Motion, world_positions_m: np.ndarray, world_rotations: np.ndarray) -> tuple[np.ndarray, int]:
    """(F, 3) facing and the body's root joint.

    The facing comes from the hips when recognizable, else from the root's
    local +z on the floor. The body root is the pelvis joint of the landmark
    map (``root``, ``hip``, ``Hips``: Bandai's joint 0 ``joint_Root`` is a
    static node on the floor), joint 0 when the skeleton does not map.
    """
    from .landmarks import LandmarkError, hip_joints, map_landmarks  # here: landmarks imports kinematics

    try:
        lmap = map_landmarks(motion.skeleton)
        return facing_directions(world_positions_m, lmap), lmap.driver_joint["pelvis"]
    except LandmarkError:
        pass
    hips = hip_joints(motion.skeleton)
    if hips is not None:
        return facing_directions(world_positions_m, hips), 0
    z = quat_apply(world_rotations[:, 0], np.array([0.0, 0.0, 1.0]))
    return _unit_horizontal(z), 0


def _yaw_quat(angle_rad: float) -> np.ndarray:
    return np.array([0.0, np.sin(angle_rad / 2.0), 0.0, np.cos(angle_rad / 2.0)])


def normalize_root(motion: Motion) -> Motion:
    """y up, first root position on the origin of the floor plane, first facing +z.

    1. ``to_y_up``.
    2. Translate horizontally so the body root's first position has
       x = z = 0 (its height is kept). The body root is the skeleton's pelvis
       joint as the landmark map finds it (``root``, ``hip``, ``Hips``; not
       Bandai's static ``joint_Root`` on the floor), else joint 0.
    3. Rotate about y so the first frame's facing (see ``facing_directions``:
       from the hips, or the root's +z axis when the skeleton has no
       recognizable hips) points along +z.

    The applied transform is stored in ``metadata["root_normalization"]``
    (``root_joint``, ``translation_m`` applied first, then ``yaw_rad`` about +y).
    """
    m = to_y_up(motion)
    if m.n_frames == 0:
        return m
    pos0, rot0 = forward_kinematics_arrays(m.skeleton, m.local_rotations[:1], m.local_positions_m[:1])
    facing, root = _root_facing(m, pos0, rot0)
    yaw = -float(np.arctan2(facing[0, 0], facing[0, 2]))  # rotates facing onto +z
    p0 = pos0[0, root]
    translation = np.array([-p0[0], 0.0, -p0[2]])
    out = _rotate_world(m, _yaw_quat(yaw), translation)
    out.metadata["root_normalization"] = {
        "root_joint": m.skeleton.names[root],
        "translation_m": translation.tolist(),
        "yaw_rad": yaw,
    }
    return out


def world_to_heading_frame(points_m: np.ndarray, origin_m: np.ndarray, facing: np.ndarray) -> np.ndarray:
    """Express world points in the body's heading frame, per frame.

    The heading frame has its origin on the floor (y = 0) under ``origin_m``
    (typically the pelvis) and the axes of ``heading_axes``: z along the
    horizontal ``facing``, y up and x = y x z (the body's left). Heights are
    kept (y is world y).

    Parameters
    ----------
    points_m : (F, N, 3) or (F, 3) world points, y up, m
    origin_m : (F, 3) world origin per frame (only x and z are used), m
    facing : (F, 3) facing directions (the y component is ignored)

    Returns
    -------
    Points in the heading frame, the shape of ``points_m``, m.
    """
    p = np.asarray(points_m, dtype=np.float64)
    o = np.asarray(origin_m, dtype=np.float64)
    fz = _unit_horizontal(np.asarray(facing, dtype=np.float64))
    single = p.ndim == 2
    if single:
        p = p[:, None, :]
    if p.ndim != 3 or p.shape[2] != 3 or o.shape != (p.shape[0], 3) or fz.shape != (p.shape[0], 3):
        raise ValueError(
            f"points must be (F, N, 3) or (F, 3), origin and facing (F, 3); got "
            f"{np.shape(points_m)}, {o.shape}, {np.shape(facing)}"
        )
    d = p - np.stack([o[:, 0], np.zeros(len(o)), o[:, 2]], axis=1)[:, None, :]
    out = np.einsum("fij,fnj->fni", heading_axes(fz), d)
    return out[:, 0] if single else out


def heading_axes(facing: np.ndarray) -> np.ndarray:
    """The heading frame's axes, the one definition (``world_to_heading_frame``
    here, ``features.heading_frames`` for the P and C features).

    Parameters
    ----------
    facing : (F, 3) horizontal unit facing directions, y up

    Returns
    -------
    (F, 3, 3) rows x (the body's left, up x facing), y (up), z (facing).
    """
    up = np.array([0.0, 1.0, 0.0])
    x = _cross(up, facing)  # np.cross's arithmetic, without its fixed overhead (live batches are a few frames)
    return np.stack([x, np.broadcast_to(up, x.shape), facing], axis=1)
