"""The Unity humanoid: its bone names in one place, the ``unity_humanoid``
hello preset, Unity's axes, and retargeting a Motion onto the bones.

Unity is left-handed y up; we are right-handed y up. The mirror x -> -x maps
one onto the other: every position becomes ``(-x, y, z)`` and every
quaternion ``(x, -y, -z, w)`` (the mirror conjugating each rotation).

Retargeting (``motion_to_unity``, used by the VMC sender): a Motion's joints
are mapped onto HumanBodyBones through ``index.landmarks`` (pelvis joint ->
Hips, the spine joints between it and the neck -> Spine/Chest/UpperChest,
landmark joints -> limbs, the hand end -> MiddleProximal), each bone at its
joint's world position with that joint's world rotation.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..index.kinematics import forward_kinematics_arrays, quat_apply, quat_multiply, to_y_up
from ..index.motion import Motion, Skeleton

PRESET = "unity_humanoid"  # the hello "preset" naming these bones

# Unity HumanBodyBones used for bodies, with their parent in the full humanoid
# hierarchy. A sender may omit optional bones (Chest, UpperChest, Neck,
# shoulders, toes); each bone's parent is then its nearest present ancestor,
# which is also its transform parent in Unity.
UNITY_BONES: tuple[tuple[str, str | None], ...] = (
    ("Hips", None),
    ("Spine", "Hips"),
    ("Chest", "Spine"),
    ("UpperChest", "Chest"),
    ("Neck", "UpperChest"),
    ("Head", "Neck"),
    ("LeftShoulder", "UpperChest"),
    ("LeftUpperArm", "LeftShoulder"),
    ("LeftLowerArm", "LeftUpperArm"),
    ("LeftHand", "LeftLowerArm"),
    ("RightShoulder", "UpperChest"),
    ("RightUpperArm", "RightShoulder"),
    ("RightLowerArm", "RightUpperArm"),
    ("RightHand", "RightLowerArm"),
    ("LeftUpperLeg", "Hips"),
    ("LeftLowerLeg", "LeftUpperLeg"),
    ("LeftFoot", "LeftLowerLeg"),
    ("LeftToes", "LeftFoot"),
    ("RightUpperLeg", "Hips"),
    ("RightLowerLeg", "RightUpperLeg"),
    ("RightFoot", "RightLowerLeg"),
    ("RightToes", "RightFoot"),
    ("LeftMiddleProximal", "LeftHand"),  # the hand's far end (landmark hand_end)
    ("RightMiddleProximal", "RightHand"),
)
UNITY_PARENT = dict(UNITY_BONES)
UNITY_REQUIRED = (
    "Hips", "Spine", "Head",
    "LeftUpperArm", "LeftLowerArm", "LeftHand", "RightUpperArm", "RightLowerArm", "RightHand",
    "LeftUpperLeg", "LeftLowerLeg", "LeftFoot", "RightUpperLeg", "RightLowerLeg", "RightFoot",
)  # fmt: skip


def present_parent(bone: str, present: Any) -> str | None:
    """``bone``'s nearest ancestor among the ``present`` bones (None for the root)."""
    p = UNITY_PARENT[bone]
    while p is not None and p not in present:
        p = UNITY_PARENT[p]
    return p


def unity_to_ours(pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unity left-handed positions (..., 3) and quaternions (..., 4) (x, y, z, w)
    -> right-handed, by the mirror x -> -x. The map is its own inverse (use it both ways)."""
    pos = np.array(pos, dtype=np.float64)
    quat = np.array(quat, dtype=np.float64)
    pos[..., 0] *= -1.0
    quat[..., 1:3] *= -1.0
    return pos, quat


ours_to_unity = unity_to_ours


# --------------------------------------------------------------------------- the hello preset


def unity_skeleton(joints: list[str], offsets_m: np.ndarray) -> tuple[Skeleton, np.ndarray]:
    """Skeleton of the Unity humanoid bones ``joints`` with rest offsets (J, 3) m
    (already in our right-handed axes). No end sites: index.landmarks derives
    head top, hand and toe ends from proportions when a skeleton lacks them.

    Returns the skeleton (bones in ``UNITY_BONES`` order) and ``order``: for
    each skeleton bone, its index in ``joints`` (rotations sent in the
    sender's order are permuted with ``rotations[order]``).
    Raises ValueError naming what is missing or unknown.
    """
    unknown = [n for n in joints if n not in UNITY_PARENT]
    if unknown:
        raise ValueError(f"not Unity HumanBodyBones body bones: {', '.join(unknown)}")
    if len(set(joints)) != len(joints):
        raise ValueError("duplicate bone names")
    missing = [n for n in UNITY_REQUIRED if n not in joints]
    if missing:
        raise ValueError(f"missing required bones: {', '.join(missing)}")
    present = [n for n, _ in UNITY_BONES if n in joints]
    pos_in = {n: i for i, n in enumerate(joints)}
    order = np.array([pos_in[n] for n in present], dtype=np.int64)
    idx = {n: i for i, n in enumerate(present)}
    parents = []
    for n in present:
        p = present_parent(n, idx)
        parents.append(-1 if p is None else idx[p])
    offsets = np.asarray(offsets_m, dtype=np.float64).reshape(len(joints), 3)[order]
    chans = [("Xrotation", "Yrotation", "Zrotation") for _ in present]
    chans[0] = ("Xposition", "Yposition", "Zposition") + chans[0]
    skel = Skeleton(
        names=tuple(present),
        parents=np.array(parents),
        offsets_m=offsets,
        is_end_site=np.zeros(len(present), dtype=bool),
        channels=tuple(chans),
    )
    return skel, order


# --------------------------------------------------------------------------- retargeting


def unity_bone_map(skeleton: Skeleton) -> tuple[dict[str, tuple[str, Any]], Any]:
    """HumanBodyBones -> how to place it from ``skeleton``: ("joint", j) or
    ("landmark", (landmark, driver joint)); and the skeleton's LandmarkMap.
    Raises LandmarkError when the skeleton does not map onto the landmarks."""
    from ..index.landmarks import map_landmarks

    lmap = map_landmarks(skeleton)
    parents = skeleton.parents

    def joint_of(lm: str) -> int:
        i = lmap.index(lm)
        a, b = lmap.joints[i]
        return int(a) if (a == b or lmap.weights[i, 1] == 0.0) else -1

    out: dict[str, tuple[str, Any]] = {}
    pelvis = int(lmap.driver_joint["pelvis"])
    neck = joint_of("neck")
    out["Hips"] = ("joint", pelvis)
    if neck >= 0:
        out["Neck"] = ("joint", neck)
        chain = []
        j = int(parents[neck])
        while j > pelvis and j >= 0:
            chain.append(j)
            j = int(parents[j])
        chain = chain[::-1]  # from the pelvis up
        if chain:
            picks = {"Spine": chain[0]}
            if len(chain) >= 3:
                picks["UpperChest"] = chain[-1]
                picks["Chest"] = chain[len(chain) // 2]
            elif len(chain) == 2:
                picks["Chest"] = chain[1]
            for k, v in picks.items():
                out[k] = ("joint", v)
    head = int(lmap.driver_joint["head_top"])
    out["Head"] = ("joint", head)
    sides = {"Left": "l_", "Right": "r_"}
    limb = {"UpperArm": "shoulder", "LowerArm": "elbow", "Hand": "wrist", "UpperLeg": "hip",
            "LowerLeg": "knee", "Foot": "ankle", "Toes": "toe", "MiddleProximal": "hand_end"}  # fmt: skip
    for side, pre in sides.items():
        for bone, lm in limb.items():
            j = joint_of(pre + lm)
            out[side + bone] = ("joint", j) if j >= 0 else ("landmark", (pre + lm, int(lmap.driver_joint[pre + lm])))
        ua = out[side + "UpperArm"]
        if ua[0] == "joint":
            sh = int(parents[ua[1]])
            used = {v[1] for v in out.values() if v[0] == "joint"}
            if sh >= 0 and sh not in used:
                out[side + "Shoulder"] = ("joint", sh)
    if "Spine" not in out:
        out["Spine"] = out["Hips"]
    return out, lmap


def motion_to_unity(motion: Motion) -> tuple[list[str], np.ndarray, np.ndarray]:
    """A Motion's poses as Unity bones: names (B,), world positions (F, B, 3)
    m and world rotations (F, B, 4), in *our* right-handed y-up axes."""
    m = to_y_up(motion) if motion.up_axis != "y" else motion
    bmap, lmap = unity_bone_map(m.skeleton)
    xw, rw = forward_kinematics_arrays(m.skeleton, m.local_rotations, m.local_positions_m)
    lm_pos = lmap.positions(xw)
    names = [n for n, _ in UNITY_BONES if n in bmap]
    pos = np.empty((m.n_frames, len(names), 3))
    rot = np.empty((m.n_frames, len(names), 4))
    for i, n in enumerate(names):
        kind, what = bmap[n]
        if kind == "joint":
            pos[:, i], rot[:, i] = xw[:, what], rw[:, what]
        else:
            lm, drv = what
            pos[:, i], rot[:, i] = lm_pos[:, lmap.index(lm)], rw[:, drv]
    return names, pos, rot


def unity_local_poses(names: list[str], pos_w: np.ndarray, rot_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World bone poses (F, B, 3) m and (F, B, 4) -> local poses relative to
    each bone's Unity parent (nearest present ancestor); Hips stays in world."""
    idx = {n: i for i, n in enumerate(names)}
    lp = pos_w.copy()
    lr = rot_w.copy()
    for i, n in enumerate(names):
        p = present_parent(n, idx)
        if p is None:
            continue
        inv = rot_w[:, idx[p]] * np.array([-1.0, -1.0, -1.0, 1.0])  # conjugate = inverse of a unit quaternion
        lp[:, i] = quat_apply(inv, pos_w[:, i] - pos_w[:, idx[p]])
        lr[:, i] = quat_multiply(inv, rot_w[:, i])
    return lp, lr
