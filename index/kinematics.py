"""Forward kinematics, resampling and root normalization, vectorized over frames.

The only Python loop is over joints (tens), never over frames (thousands).
"""
from __future__ import annotations

import numpy as np

from .motion import Motion, Skeleton


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of quaternions (..., 4), scalar last."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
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
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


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
    local_rotations = np.asarray(local_rotations, dtype=np.float64)
    local_positions_m = np.asarray(local_positions_m, dtype=np.float64)
    positions = np.empty_like(local_positions_m)
    rotations = np.empty_like(local_rotations)
    positions[:, 0] = local_positions_m[:, 0]
    rotations[:, 0] = local_rotations[:, 0]
    for j in range(1, skeleton.n_joints):
        p = skeleton.parents[j]
        positions[:, j] = positions[:, p] + quat_apply(rotations[:, p], local_positions_m[:, j])
        rotations[:, j] = quat_multiply(rotations[:, p], local_rotations[:, j])
    return positions, rotations


def forward_kinematics(motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """World positions (F, J, 3) in m and orientations (F, J, 4) of every joint
    and end site of ``motion``, in the motion's own axes (see ``to_y_up``)."""
    return forward_kinematics_arrays(motion.skeleton, motion.local_rotations, motion.local_positions_m)
