"""The body model: 16 rigid segments, 15 joints, constant per actor.

Segments run between body landmarks (``docs/architecture.md``, "Landmarks");
their lengths are measured once from the actor's rest pose (skeleton offsets
with identity rotations), masses, centre-of-mass fractions and radii of
gyration come from de Leva (1996, male, Table 4; the sub-trunk rows for the
three trunk segments). Nothing here depends on a frame of motion, so the batch
and the streaming driver build the identical model from the skeleton alone.

Segment frames (used for inertia, torques and joint angles) are anatomical:

* ``y`` is the long axis, proximal -> distal;
* for the trunk, head, legs and feet ``x`` is the body's left (medio-lateral,
  the flexion axis), for the arms ``x`` is the body's forward direction (so
  the frame does not degenerate in a T-pose);
* ``z = x cross y``.

"Left", "up" and "forward" are taken from the rest pose itself (up = pelvis ->
neck, left = r_hip -> l_hip), not from world axes, so a rest pose lying along
any axis still gives frames tied to the body. That needs an anatomical rest
pose (standing, legs down, T- or A-pose arms). Rigs whose rest pose is not
(Bandai: every bone along its local x) get their frames fitted to a reference
pose instead, the first captured frame (``is_anatomical_rest``, the
``reference`` argument); lengths still come from the rest pose.

At run time a segment's world orientation is ``R_world[driver] @ R_align``
(``R_align`` from this module, ``driver`` from the landmark map): at rest every
world rotation is the identity, so ``R_align`` is simply the rest frame.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .errors import BodyModelError
from .landmarks import LANDMARKS

#: Landmark names the body needs (architecture.md, "Landmarks"): the one tuple
#: ``landmarks.LANDMARKS``, under the name the body and dynamics code uses.
LANDMARK_NAMES: tuple[str, ...] = LANDMARKS

#: Segments, root first; SEGMENT_PARENTS[i] < i.
SEGMENTS: tuple[str, ...] = (
    "lower_trunk",
    "mid_trunk",
    "upper_trunk",
    "head",
    "l_upper_arm",
    "l_forearm",
    "l_hand",
    "r_upper_arm",
    "r_forearm",
    "r_hand",
    "l_thigh",
    "l_shank",
    "l_foot",
    "r_thigh",
    "r_shank",
    "r_foot",
)
SEGMENT_PARENTS: np.ndarray = np.array([-1, 0, 1, 2, 2, 4, 5, 2, 7, 8, 0, 10, 11, 0, 13, 14])

#: (proximal, distal) landmark of every segment.
SEGMENT_ENDPOINTS: tuple[tuple[str, str], ...] = (
    ("pelvis", "waist"),
    ("waist", "chest"),
    ("chest", "neck"),
    ("neck", "head_top"),
    ("l_shoulder", "l_elbow"),
    ("l_elbow", "l_wrist"),
    ("l_wrist", "l_hand_end"),
    ("r_shoulder", "r_elbow"),
    ("r_elbow", "r_wrist"),
    ("r_wrist", "r_hand_end"),
    ("l_hip", "l_knee"),
    ("l_knee", "l_ankle"),
    ("l_ankle", "l_toe"),
    ("r_hip", "r_knee"),
    ("r_knee", "r_ankle"),
    ("r_ankle", "r_toe"),
)

#: Joints: joint k connects segment k + 1 (child) to its parent segment.
JOINTS: tuple[str, ...] = (
    "waist",
    "chest",
    "neck",
    "l_shoulder",
    "l_elbow",
    "l_wrist",
    "r_shoulder",
    "r_elbow",
    "r_wrist",
    "l_hip",
    "l_knee",
    "l_ankle",
    "r_hip",
    "r_knee",
    "r_ankle",
)
JOINT_CHILD_SEGMENT: np.ndarray = np.arange(1, len(SEGMENTS))
JOINT_PARENT_SEGMENT: np.ndarray = SEGMENT_PARENTS[1:].copy()
#: The landmark at each joint (the child segment's proximal end).
JOINT_LANDMARKS: tuple[str, ...] = tuple(SEGMENT_ENDPOINTS[c][0] for c in JOINT_CHILD_SEGMENT)

# de Leva (1996), male, Table 4: mass fraction, COM fraction from de Leva's
# proximal end, radii of gyration (sagittal, transverse, longitudinal) as
# fractions of segment length. "Sagittal" is about the antero-posterior axis,
# "transverse" about the medio-lateral axis.
_DE_LEVA: dict[str, tuple[float, float, float, float, float]] = {
    "head": (0.0694, 0.5002, 0.303, 0.315, 0.261),
    "upper_trunk": (0.1596, 0.2999, 0.716, 0.454, 0.659),
    "mid_trunk": (0.1633, 0.4502, 0.482, 0.383, 0.468),
    "lower_trunk": (0.1117, 0.6115, 0.615, 0.551, 0.587),
    "upper_arm": (0.0271, 0.5772, 0.285, 0.269, 0.158),
    "forearm": (0.0162, 0.4574, 0.276, 0.265, 0.121),
    "hand": (0.0061, 0.7900, 0.628, 0.513, 0.401),
    "thigh": (0.1416, 0.4095, 0.329, 0.329, 0.149),
    "shank": (0.0433, 0.4395, 0.251, 0.246, 0.102),
    "foot": (0.0137, 0.4415, 0.257, 0.245, 0.124),
}
# de Leva measures the head from the vertex and the trunk pieces from their
# cranial end; our segments start at the caudal end, so the fraction flips.
_COM_FROM_DISTAL = {"head", "upper_trunk", "mid_trunk", "lower_trunk"}
_ARM_KINDS = {"upper_arm", "forearm", "hand"}

# Lengths shorter than this are treated as missing (e.g. zero-length end sites).
_MIN_LENGTH_M = 0.01
# Nominal length of a missing segment as a fraction of the pelvis-neck distance
# (de Leva reference subject: hand 0.0862 m MET3 length over ~0.53 m trunk).
_NOMINAL_LENGTH_FRACTION = {"hand": 0.16, "head": 0.45, "foot": 0.28}


def segment_kind(name: str) -> str:
    """``"l_thigh" -> "thigh"``; trunk and head names are their own kind."""
    return name[2:] if name[:2] in ("l_", "r_") else name


@dataclass(frozen=True)
class BodyModel:
    """Constant body parameters of one actor.

    Attributes
    ----------
    mass_kg : float, total body mass
    segment_length_m : (16,) rest length proximal -> distal landmark, m
    segment_mass_kg : (16,)
    com_fraction : (16,) COM position along proximal -> distal, fraction of length
    inertia_kgm2 : (16, 3) principal moments about the segment frame's x, y, z
        axes at the COM, kg m^2
    r_align : (16, 3, 3) segment frame in the driver joint's frame (columns x,
        y, z), the constant in ``R_seg = R_world[driver] @ r_align``
    reference_pose : True when r_align was fitted to a captured reference pose
        rather than the rest pose
    rest_landmarks_m : (21, 3) rest positions of LANDMARK_NAMES, m
    rest_left, rest_up, rest_forward : (3,) body axes of the rest pose
    """

    mass_kg: float
    segment_length_m: np.ndarray
    segment_mass_kg: np.ndarray
    com_fraction: np.ndarray
    inertia_kgm2: np.ndarray
    r_align: np.ndarray
    rest_landmarks_m: np.ndarray
    rest_left: np.ndarray
    rest_up: np.ndarray
    rest_forward: np.ndarray
    reference_pose: bool = False

    def to_dict(self) -> dict:
        """JSON-able summary (for reports and the index metadata)."""
        return {
            "mass_kg": float(self.mass_kg),
            "reference_pose": bool(self.reference_pose),
            "segments": {
                s: {
                    "length_m": float(self.segment_length_m[i]),
                    "mass_kg": float(self.segment_mass_kg[i]),
                    "com_fraction": float(self.com_fraction[i]),
                    "inertia_kgm2": [float(v) for v in self.inertia_kgm2[i]],
                }
                for i, s in enumerate(SEGMENTS)
            },
        }


def stack_bodies(bodies: Sequence[BodyModel]) -> BodyModel:
    """One body per frame, for physics over frames of different actors (the
    windows of many streams at once): every array field gains a leading n
    axis (``segment_mass_kg`` (n, 16), ``inertia_kgm2`` (n, 16, 3) ...) and
    ``mass_kg`` becomes an (n,) array. The dynamics functions broadcast over
    it exactly as over one body."""
    if not bodies:
        raise BodyModelError("stack_bodies needs at least one body")
    fields = {}
    for f in dataclasses.fields(BodyModel):
        values = [getattr(b, f.name) for b in bodies]
        if f.name == "reference_pose":
            fields[f.name] = bool(values[0]) if len(set(map(bool, values))) == 1 else False
        else:
            fields[f.name] = np.stack([np.asarray(v, dtype=np.float64) for v in values])
    return BodyModel(**fields)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _orthogonal(ref: np.ndarray, axis: np.ndarray) -> np.ndarray | None:
    """Unit component of ``ref`` orthogonal to unit ``axis`` (None if nearly parallel)."""
    r = ref - axis * float(ref @ axis)
    n = float(np.linalg.norm(r))
    return r / n if n > 0.2 else None


def segment_frame(long_axis: np.ndarray, kind: str, left: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """Segment frame (3, 3), columns x, y, z, for a long axis (proximal -> distal)
    and the body's left/forward unit vectors (module docstring for the rule)."""
    y = _unit(np.asarray(long_axis, dtype=np.float64))
    primary, secondary = (forward, left) if kind in _ARM_KINDS else (left, forward)
    x = _orthogonal(primary, y)
    if x is None:  # long axis along the reference: use the other body axis
        z = _orthogonal(secondary, y)
        if z is None:
            raise BodyModelError(f"degenerate rest pose for a {kind} segment")
        x = np.cross(y, z)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=1)


_IDX = {n: i for i, n in enumerate(LANDMARK_NAMES)}


def _as_landmark_array(landmarks_m: Mapping[str, np.ndarray] | np.ndarray, what: str) -> np.ndarray:
    if isinstance(landmarks_m, Mapping):
        missing = [n for n in LANDMARK_NAMES if n not in landmarks_m]
        if missing:
            raise BodyModelError(f"{what} lacks landmarks {missing}")
        out = np.array([np.asarray(landmarks_m[n], dtype=np.float64) for n in LANDMARK_NAMES])
    else:
        out = np.asarray(landmarks_m, dtype=np.float64).reshape(len(LANDMARK_NAMES), 3)
    if not np.all(np.isfinite(out)):
        raise BodyModelError(f"{what} landmarks contain non-finite values")
    return out


def body_axes(landmarks_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The body's own left, up, forward unit vectors from one pose's landmarks
    (21, 3): up = pelvis -> neck, left = r_hip -> l_hip (r_shoulder -> l_shoulder
    if the hips coincide) made orthogonal to up, forward = left x up."""
    up_vec = landmarks_m[_IDX["neck"]] - landmarks_m[_IDX["pelvis"]]
    if np.linalg.norm(up_vec) < 0.1:
        raise BodyModelError("pose: pelvis and neck landmarks coincide")
    up = _unit(up_vec)
    hips = landmarks_m[_IDX["l_hip"]] - landmarks_m[_IDX["r_hip"]]
    left = _orthogonal(_unit(hips), up) if np.linalg.norm(hips) >= 0.02 else None
    if left is None:
        left = _orthogonal(_unit(landmarks_m[_IDX["l_shoulder"]] - landmarks_m[_IDX["r_shoulder"]]), up)
    if left is None:
        raise BodyModelError("pose: cannot tell left from right (hips and shoulders coincide)")
    return left, up, np.cross(left, up)


def is_anatomical_rest(rest_landmarks_m: np.ndarray) -> bool:
    """True when the rest pose is a standing figure: thighs and shanks point
    down (against pelvis -> neck). Rigs whose rest pose puts every bone along
    one axis (Bandai) are not, and their joints' local axes say nothing about
    the anatomy, so segment frames then come from a reference pose."""
    try:
        _, up, _ = body_axes(rest_landmarks_m)
    except BodyModelError:
        return False
    for a, b in (("l_hip", "l_knee"), ("l_knee", "l_ankle"), ("r_hip", "r_knee"), ("r_knee", "r_ankle")):
        v = rest_landmarks_m[_IDX[b]] - rest_landmarks_m[_IDX[a]]
        if np.linalg.norm(v) < _MIN_LENGTH_M or float(_unit(v) @ up) > -0.7:
            return False
    return True


def body_model_from_landmarks(
    rest_landmarks_m: Mapping[str, np.ndarray] | np.ndarray,
    mass_kg: float = 73.0,
    reference: tuple[np.ndarray, np.ndarray] | None = None,
) -> BodyModel:
    """Build the body model from rest-pose landmark positions.

    Parameters
    ----------
    rest_landmarks_m : mapping landmark name -> (3,) position, m, or a (21, 3)
        array in ``LANDMARK_NAMES`` order; rest pose = all world rotations identity.
        Segment lengths always come from here.
    mass_kg : total body mass, kg (de Leva fractions scale with it).
    reference : optional (landmarks (21, 3) m, driver world rotations (16, 3, 3))
        of one captured pose; when given, the segment frames (``r_align``) are
        fitted to that pose instead of the rest pose (for rigs whose rest pose
        is not anatomical, see ``is_anatomical_rest``).
    """
    if not (np.isfinite(mass_kg) and mass_kg > 0):
        raise BodyModelError(f"body mass must be positive, got {mass_kg}")
    rest = _as_landmark_array(rest_landmarks_m, "rest pose")
    if reference is None:
        frame_lm, driver_rot = rest, np.broadcast_to(np.eye(3), (len(SEGMENTS), 3, 3))
    else:
        frame_lm = _as_landmark_array(reference[0], "reference pose")
        driver_rot = np.asarray(reference[1], dtype=np.float64).reshape(len(SEGMENTS), 3, 3)
    left, up, forward = body_axes(frame_lm)
    idx = _IDX
    trunk_m = float(np.linalg.norm(rest[idx["neck"]] - rest[idx["pelvis"]]))
    if trunk_m < 0.1:
        raise BodyModelError("rest pose: pelvis and neck landmarks coincide")

    n = len(SEGMENTS)
    length = np.zeros(n)
    mass = np.zeros(n)
    com = np.zeros(n)
    inertia = np.zeros((n, 3))
    r_align = np.zeros((n, 3, 3))
    for i, (seg, (prox, dist)) in enumerate(zip(SEGMENTS, SEGMENT_ENDPOINTS)):
        kind = segment_kind(seg)
        ell = float(np.linalg.norm(rest[idx[dist]] - rest[idx[prox]]))
        vec = frame_lm[idx[dist]] - frame_lm[idx[prox]]
        if ell < _MIN_LENGTH_M or np.linalg.norm(vec) < _MIN_LENGTH_M:
            if kind not in _NOMINAL_LENGTH_FRACTION:
                raise BodyModelError(f"rest pose: segment {seg} ({prox} -> {dist}) has zero length")
            # Zero-length end sites (some BVH exporters): continue the parent's direction.
            p = SEGMENT_PARENTS[i]
            pp, pd = SEGMENT_ENDPOINTS[p]
            vec = frame_lm[idx[pd]] - frame_lm[idx[pp]]
            if ell < _MIN_LENGTH_M:
                ell = _NOMINAL_LENGTH_FRACTION[kind] * trunk_m
        m_frac, c_frac, r_sag, r_trans, r_long = _DE_LEVA[kind]
        length[i] = ell
        mass[i] = m_frac * mass_kg
        com[i] = 1.0 - c_frac if kind in _COM_FROM_DISTAL else c_frac
        # medio-lateral axis is x for trunk/legs, z for arms (x = forward there)
        if kind in _ARM_KINDS:
            radii = (r_sag, r_long, r_trans)
        else:
            radii = (r_trans, r_long, r_sag)
        inertia[i] = mass[i] * (np.array(radii) * ell) ** 2
        # frame = R_driver @ r_align in the fitting pose
        r_align[i] = driver_rot[i].T @ segment_frame(vec, kind, left, forward)
    return BodyModel(
        mass_kg=float(mass_kg),
        segment_length_m=length,
        segment_mass_kg=mass,
        com_fraction=com,
        inertia_kgm2=inertia,
        r_align=r_align,
        rest_landmarks_m=rest,
        rest_left=left,
        rest_up=up,
        rest_forward=forward,
        reference_pose=reference is not None,
    )


def _neutral_relative() -> np.ndarray:
    """(15, 3, 3) relative rotations parent -> child segment frame in the
    neutral pose that joint angles are measured from: upright trunk and head,
    arms horizontal sideways (T-pose, so shoulder angles stay well below pi),
    straight legs, feet pointing forward."""
    left, up, fwd = np.eye(3)[0], np.eye(3)[1], np.eye(3)[2]
    direction = {
        "lower_trunk": up,
        "mid_trunk": up,
        "upper_trunk": up,
        "head": up,
        "l_upper_arm": left,
        "l_forearm": left,
        "l_hand": left,
        "r_upper_arm": -left,
        "r_forearm": -left,
        "r_hand": -left,
        "l_thigh": -up,
        "l_shank": -up,
        "l_foot": fwd,
        "r_thigh": -up,
        "r_shank": -up,
        "r_foot": fwd,
    }
    frames = np.array([segment_frame(direction[s], segment_kind(s), left, fwd) for s in SEGMENTS])
    return np.swapaxes(frames[JOINT_PARENT_SEGMENT], -1, -2) @ frames[JOINT_CHILD_SEGMENT]


#: Neutral-pose relative rotations (15, 3, 3), see ``_neutral_relative``.
NEUTRAL_RELATIVE: np.ndarray = _neutral_relative()
