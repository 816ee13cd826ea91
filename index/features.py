"""Pose features from inverse dynamics, batch and incremental, one code path.

``batch_physics(motion, config)`` runs the whole pipeline over a clip:
resample to ``config.rate_hz`` -> y up -> forward kinematics -> landmarks ->
segment rotations -> Savitzky-Golay derivatives -> floor, contacts, ground
reaction -> Newton-Euler. ``IncrementalFeatures`` runs the *same* functions
(``_physics_frames``) on a sliding window of 2h+1 frames, so a stream gets the
features an index was built with, frame for frame (to rounding).

Feature sets (``FEATURE_SETS``), joints in this order:
T5 joints ``l_wrist, r_wrist, l_ankle, r_ankle, neck``; T10 joints add
``l_knee, r_knee, l_elbow, r_elbow, chest``.

* ``T5``/``T10``: net joint torque magnitudes, N m (``<joint>.t``)
* ``T15``/``T30``: torque vectors in the joint's parent segment frame, N m
  (``<joint>.tx``, ``.ty``, ``.tz``)
* ``P15``/``P30``: positions of the landmarks at those joints in the heading
  frame (origin on the floor under the pelvis, y up, z along the facing
  direction, x to the left), m (``<joint>.px`` ...)
* ``J15``/``J30``: joint angles, rotation vector of the child segment relative
  to the parent segment, measured from the neutral pose of
  ``body.NEUTRAL_RELATIVE``, rad (``<joint>.jx`` ...)
* ``C3``: whole-body centre of mass in the heading frame (y = height above
  the floor), m (``com.x``, ``com.y``, ``com.z``)

Sets combine with "+": ``"T30+C3"``.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from . import body as _body
from . import dynamics as dyn
from .body import JOINTS, SEGMENTS, BodyModel, body_model_from_landmarks
from .errors import FeatureError
from .kinematics import Z_UP_TO_Y_UP_MATRIX, at_rate, forward_kinematics_matrices, heading_axes
from .landmarks import LANDMARKS, LandmarkMap, map_landmarks, motion_with_derived_toes
from .motion import Motion, Skeleton, skeleton_key

# --------------------------------------------------------------------------
# Feature sets
# --------------------------------------------------------------------------

_T5_JOINTS = ("l_wrist", "r_wrist", "l_ankle", "r_ankle", "neck")
_T10_JOINTS = _T5_JOINTS + ("l_knee", "r_knee", "l_elbow", "r_elbow", "chest")

#: name -> list of (joint, kind); kinds: "tmag" (1 dim), "tvec", "pos", "angle", "com" (3 dims)
FEATURE_SETS: dict[str, list[tuple[str, str]]] = {
    "T5": [(j, "tmag") for j in _T5_JOINTS],
    "T10": [(j, "tmag") for j in _T10_JOINTS],
    "T15": [(j, "tvec") for j in _T5_JOINTS],
    "T30": [(j, "tvec") for j in _T10_JOINTS],
    "P15": [(j, "pos") for j in _T5_JOINTS],
    "P30": [(j, "pos") for j in _T10_JOINTS],
    "J15": [(j, "angle") for j in _T5_JOINTS],
    "J30": [(j, "angle") for j in _T10_JOINTS],
    "C3": [("com", "com")],
}
_KIND_SUFFIXES = {
    "tmag": ("t",),
    "tvec": ("tx", "ty", "tz"),
    "pos": ("px", "py", "pz"),
    "angle": ("jx", "jy", "jz"),
    "com": ("x", "y", "z"),
}


def _parse_set(feature_set: str) -> list[tuple[str, str]]:
    parts = [p.strip() for p in str(feature_set).split("+")]
    out: list[tuple[str, str]] = []
    for p in parts:
        if p not in FEATURE_SETS:
            raise FeatureError(f"unknown feature set {p!r} in {feature_set!r}; known: {', '.join(FEATURE_SETS)}")
        out.extend(FEATURE_SETS[p])
    return out


def feature_names(feature_set: str) -> list[str]:
    """Names of the D dimensions, e.g. ``"l_wrist.tx"``, ``"com.y"``."""
    return [f"{j}.{s}" for j, kind in _parse_set(feature_set) for s in _KIND_SUFFIXES[kind]]


def feature_dim(feature_set: str) -> int:
    """Number of dimensions D of a feature set (``"T30+C3"`` -> 33)."""
    return len(feature_names(feature_set))


# --------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------

#: Flat config-dict key of every ``dynamics.ContactParams`` field (the index
#: file format, ``FeatureConfig.to_dict``): the thresholds of the contact test
#: itself carry a ``contact_`` prefix, the other fields keep their names.
_CONTACT_KEYS: dict[str, str] = {
    name: (
        "contact_" + name
        if name in ("height_m", "speed_m_s", "speed_per_body_speed", "softness_height_m", "softness_speed_m_s")
        else name
    )
    for name in (f.name for f in dataclasses.fields(dyn.ContactParams))
}


@dataclass(frozen=True)
class FeatureConfig:
    """Everything that changes the features; stored in the index and compared
    by the daemon. Defaults are documented in docs/dynamics.md.

    filter_half_width : h, frames at ``rate_hz``; the filter window is 2h+1 frames
        and the stream lags h frames (``lag_frames``)
    filter_polyorder : Savitzky-Golay polynomial order
    contact : the contact model (``dynamics.ContactParams``, which owns its
        defaults); ``to_dict`` spells its fields flat (``contact_height_m``,
        ``friction`` ..., see ``_CONTACT_KEYS``)
    """

    feature_set: str = "T30"
    rate_hz: float = 30.0
    body_mass_kg: float = 73.0
    filter_half_width: int = 3
    filter_polyorder: int = 2
    contact: dyn.ContactParams = field(default_factory=dyn.ContactParams)

    def __post_init__(self) -> None:
        _parse_set(self.feature_set)
        if not (self.rate_hz > 0 and np.isfinite(self.rate_hz)):
            raise FeatureError(f"feature rate must be positive, got {self.rate_hz}")
        if not (self.body_mass_kg > 0 and np.isfinite(self.body_mass_kg)):
            raise FeatureError(f"body mass must be positive, got {self.body_mass_kg}")
        h, p = int(self.filter_half_width), int(self.filter_polyorder)
        if h != self.filter_half_width or h < 1 or p < 2 or p >= 2 * h + 1:
            raise FeatureError(
                f"filter needs an integer half width >= 1 and 2 <= polyorder < 2h+1; got "
                f"{self.filter_half_width}, {self.filter_polyorder}"
            )
        if not isinstance(self.contact, dyn.ContactParams):
            raise FeatureError(f"contact must be a dynamics.ContactParams, got {type(self.contact).__name__}")

    @property
    def lag_frames(self) -> int:
        """Frames a stream waits before a frame's features exist (= h)."""
        return int(self.filter_half_width)

    @property
    def dim(self) -> int:
        return feature_dim(self.feature_set)

    @property
    def floor_window_frames(self) -> int:
        return max(1, int(round(self.contact.floor_window_s * self.rate_hz)))

    def to_dict(self) -> dict:
        """Plain JSON-able flat dict of every setting (the contact model's
        fields under their ``_CONTACT_KEYS`` names), as index files store it."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "contact"}
        d["filter_half_width"] = int(d["filter_half_width"])
        d["filter_polyorder"] = int(d["filter_polyorder"])
        d.update({key: getattr(self.contact, name) for name, key in _CONTACT_KEYS.items()})
        return d

    @classmethod
    def from_dict(cls, d: dict) -> FeatureConfig:
        """Inverse of ``to_dict``; unknown keys are an error (a config from
        another version must not be half understood)."""
        top = {f.name for f in dataclasses.fields(cls)} - {"contact"}
        contact_name = {key: name for name, key in _CONTACT_KEYS.items()}
        unknown = sorted(set(d) - top - set(contact_name))
        if unknown:
            raise FeatureError(f"unknown feature configuration keys {unknown}")
        contact = dyn.ContactParams(**{contact_name[k]: v for k, v in d.items() if k in contact_name})
        return cls(**{k: v for k, v in d.items() if k in top}, contact=contact)


# --------------------------------------------------------------------------
# Resampling
# --------------------------------------------------------------------------


def _prepare_motion(motion: Motion, rate_hz: float) -> Motion:
    """Resample to the feature rate; the up axis is handled at world level."""
    return at_rate(motion, rate_hz)


# --------------------------------------------------------------------------
# Physics over frames: the one code path
# --------------------------------------------------------------------------


@dataclass
class Physics:
    """Per-frame physics of a clip at the feature rate (F' frames).

    time_s : (F',) frame times, s
    contact_names : the P force points (``dynamics.CONTACT_NAMES``: medial and
        lateral heel and toe points of each foot, hands, knees, pelvis, upper
        back; their segments are ``dynamics.CONTACT_SEGMENTS``)
    contacts : (F', P) bool, point touching the floor (activation above
        dynamics.CONTACT_CUTOFF; exactly the points that carry force)
    contact_weights : (F', P) soft activations in [0, 1]
    contact_points_m : (F', P, 3) where each candidate would touch: its landmark
        point projected onto the floor, world, y up
    contact_forces_n : (F', P, 3) force of the floor on each point, world
    ground_reaction_n : (F', 3) total floor force, world
    com_m : (F', 3) whole-body COM, world; com_vel_m_s, com_acc_m_s2 : (F', 3)
    floor_m : (F',) estimated floor height
    foot_levels_m : (F', 2) heights above the floor at which the ankle and toe
        landmarks sit when the foot is down (learned, see dynamics.floor_levels)
    joint_torques_nm : (F', 15, 3) net torques in the parent segment frames
    joint_torques_world_nm, joint_forces_n : (F', 15, 3) world frame
    residual : (F', 6) external force (N) and moment about the COM (N m) the
        contacts leave unexplained
    kin : dynamics.SegmentKinematics (world-frame segment kinematics)
    body : the BodyModel used
    """

    time_s: np.ndarray
    contact_names: tuple[str, ...]
    contacts: np.ndarray
    contact_weights: np.ndarray
    contact_points_m: np.ndarray
    contact_forces_n: np.ndarray
    ground_reaction_n: np.ndarray
    com_m: np.ndarray
    com_vel_m_s: np.ndarray
    com_acc_m_s2: np.ndarray
    floor_m: np.ndarray
    foot_levels_m: np.ndarray
    joint_torques_nm: np.ndarray
    joint_torques_world_nm: np.ndarray
    joint_forces_n: np.ndarray
    residual: np.ndarray
    kin: dyn.SegmentKinematics
    body: BodyModel | None = None
    joint_names: tuple[str, ...] = JOINTS
    segment_names: tuple[str, ...] = SEGMENTS


def _physics_frames(
    body: BodyModel,
    config: FeatureConfig,
    bank: np.ndarray,
    raw_landmarks_m: np.ndarray,
    raw_rotations: np.ndarray,
    levels: np.ndarray,
    frames: np.ndarray,
    time_s: np.ndarray,
) -> Physics:
    """Physics at ``frames`` of a run of raw samples.

    raw_landmarks_m : (N, L, 3) world y-up landmark positions
    raw_rotations : (N, S, 3, 3) segment rotation matrices
    levels : (n, 3) floor model output for the requested frames
    frames : (n,) indices into the raw arrays; time_s : (n,)
    """
    lm_d = dyn.window_derivatives(raw_landmarks_m, bank, frames)
    rot_d = dyn.window_derivatives(raw_rotations, bank, frames)
    return _physics_from_derivatives(body, config, lm_d, rot_d, levels, time_s)


def _physics_from_derivatives(
    body: BodyModel,
    config: FeatureConfig,
    lm_d: np.ndarray,
    rot_d: np.ndarray,
    levels: np.ndarray,
    time_s: np.ndarray,
) -> Physics:
    """Physics of n frames from filtered landmarks (3, n, L, 3) and segment
    rotations (3, n, S, 3, 3) (value, 1st, 2nd derivative) and floor levels
    (n, 3); ``body`` is one BodyModel or one per frame (``body.stack_bodies``)."""
    kin = dyn.segment_kinematics(body, lm_d, rot_d)
    wrenches = dyn.segment_wrenches(body, kin)  # once, for the whole-body wrench and Newton-Euler
    com, force, moment = dyn.whole_body_wrench(body, kin, wrenches)
    _, com_vel, com_acc = dyn.whole_body_com(body, kin)
    params = config.contact
    cand, cand_vel = dyn.candidate_points(kin.landmarks_m, kin.landmarks_vel_m_s)
    support = force[:, 1] / (body.mass_kg * -dyn.GRAVITY_M_S2[1])
    weights = dyn.contact_weights(cand, cand_vel, levels, params, com_vel, support)[:, dyn.CONTACT_SOURCE]
    # Forces act where the skin meets the floor, under the landmarks (joint centres).
    pts, _ = dyn.contact_points(
        kin.landmarks_m, kin.landmarks_vel_m_s, params.foot_half_width_m, candidates=(cand, cand_vel)
    )
    sole = dyn.floor_projection(pts, levels[:, 0])
    # The body's left (heading frame x) bounds the preferred force directions
    # to the sagittal plane (dynamics.contact_wrenches).
    _, heading_axes = heading_frames(kin.landmarks_m, levels[:, 0])
    forces, residual = dyn.contact_wrenches(
        sole, weights, com, force, moment, params.friction, lateral_axis=heading_axes[:, 0]
    )
    jf, jt, _ = dyn.newton_euler(body, kin, sole, forces, wrenches=wrenches)
    return Physics(
        time_s=np.asarray(time_s, dtype=np.float64),
        contact_names=dyn.CONTACT_NAMES,
        contacts=weights > 0.0,
        contact_weights=weights,
        contact_points_m=sole,
        contact_forces_n=forces,
        ground_reaction_n=forces.sum(axis=1),
        com_m=com,
        com_vel_m_s=com_vel,
        com_acc_m_s2=com_acc,
        floor_m=levels[:, 0].copy(),
        foot_levels_m=levels[:, 1:3].copy(),
        joint_torques_nm=dyn.torques_in_parent_frame(kin, jt),
        joint_torques_world_nm=jt,
        joint_forces_n=jf,
        residual=residual,
        kin=kin,
        body=body,
    )


_UP = np.array([0.0, 1.0, 0.0])
_JOINT_INDEX = {j: i for i, j in enumerate(JOINTS)}
_LM_INDEX = {n: i for i, n in enumerate(LANDMARKS)}


def heading_frames(landmarks_m: np.ndarray, floor_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Heading frame per frame: origin (n, 3) on the floor under the pelvis and
    axes (n, 3, 3) of ``kinematics.heading_axes`` (rows x left, y up, z facing),
    from the smoothed landmarks (hips and shoulders give left; facing = left x
    up, horizontal; +z where that vanishes)."""
    lm = landmarks_m
    left = (lm[:, _LM_INDEX["l_hip"]] - lm[:, _LM_INDEX["r_hip"]]) + (
        lm[:, _LM_INDEX["l_shoulder"]] - lm[:, _LM_INDEX["r_shoulder"]]
    )
    fwd = dyn.cross(left, _UP)  # np.cross's products and differences without its fixed overhead: the same bits
    fwd[:, 1] = 0.0
    norm = np.linalg.norm(fwd, axis=1, keepdims=True)
    fwd = np.where(norm > 1e-9, fwd / np.maximum(norm, 1e-300), np.array([0.0, 0.0, 1.0]))
    axes = heading_axes(fwd)
    origin = lm[:, _LM_INDEX["pelvis"]].copy()
    origin[:, 1] = floor_m
    return origin, axes


def features_from_physics(phys: Physics, feature_set: str) -> np.ndarray:
    """(n, D) feature matrix of a feature set from per-frame physics."""
    spec = _parse_set(feature_set)
    n = phys.time_s.shape[0]
    cols: list[np.ndarray] = []
    need_heading = any(k in ("pos", "com") for _, k in spec)
    if need_heading:
        origin, axes = heading_frames(phys.kin.landmarks_m, phys.floor_m)
    need_angles = any(k == "angle" for _, k in spec)
    if need_angles:
        angles = joint_angles(phys.kin.rotation)
    for joint, kind in spec:
        if kind == "tmag":
            cols.append(np.linalg.norm(phys.joint_torques_nm[:, _JOINT_INDEX[joint]], axis=1)[:, None])
        elif kind == "tvec":
            cols.append(phys.joint_torques_nm[:, _JOINT_INDEX[joint]])
        elif kind == "pos":
            p = phys.kin.landmarks_m[:, _LM_INDEX[joint]] - origin
            cols.append(np.einsum("nij,nj->ni", axes, p))
        elif kind == "angle":
            cols.append(angles[:, _JOINT_INDEX[joint]])
        elif kind == "com":
            cols.append(np.einsum("nij,nj->ni", axes, phys.com_m - origin))
    out = np.concatenate(cols, axis=1) if cols else np.zeros((n, 0))
    return np.ascontiguousarray(out, dtype=np.float64)


def joint_angles(segment_rotations: np.ndarray) -> np.ndarray:
    """(n, S, 3, 3) segment frames -> (n, K, 3) joint angles, rad: rotation
    vector of ``R_parent^T R_child N^T`` (N = neutral relative rotation), in the
    parent segment frame."""
    from scipy.spatial.transform import Rotation

    rp = segment_rotations[:, _body.JOINT_PARENT_SEGMENT]
    rc = segment_rotations[:, _body.JOINT_CHILD_SEGMENT]
    rel = np.swapaxes(rp, -1, -2) @ rc @ np.swapaxes(_body.NEUTRAL_RELATIVE, -1, -2)[None]
    shape = rel.shape[:2]
    return Rotation.from_matrix(rel.reshape(-1, 3, 3)).as_rotvec().reshape(shape + (3,))


# --------------------------------------------------------------------------
# The pose pipeline front end (skeleton -> raw landmark and segment arrays)
# --------------------------------------------------------------------------


class _Frontend:
    """Skeleton-constant state: landmark map, body model, filter bank, axes."""

    def __init__(
        self, skeleton: Skeleton, config: FeatureConfig, up_axis: str, landmark_map: LandmarkMap | None = None
    ):
        if up_axis not in ("y", "z"):
            raise FeatureError(f"up axis must be 'y' or 'z', got {up_axis!r}")
        self.skeleton = skeleton
        self.config = config
        self.landmarks: LandmarkMap = landmark_map if landmark_map is not None else map_landmarks(skeleton)
        if tuple(self.landmarks.names) != LANDMARKS:
            raise FeatureError(f"landmark map names {self.landmarks.names} are not landmarks.LANDMARKS")
        # The joint whose world rotation orients each segment (R_seg = R_world[driver] @ r_align).
        self.seg_driver = np.array([int(self.landmarks.driver_joint[p]) for p, _ in _body.SEGMENT_ENDPOINTS])
        j = skeleton.n_joints
        rest_rot = np.zeros((1, j, 4))
        rest_rot[..., 3] = 1.0
        rest_pos = skeleton.offsets_m[None].copy()
        rest_pos[0, 0] = 0.0
        world, _ = forward_kinematics_matrices(skeleton, rest_rot, rest_pos)
        self.rest_landmarks_m = self.landmarks.positions(world)[0]
        # A non-anatomical rest pose (every bone along one axis) says nothing
        # about the segments' twist: fit the frames to the first captured frame.
        self.body: BodyModel | None = None
        if _body.is_anatomical_rest(self.rest_landmarks_m):
            self.body = body_model_from_landmarks(self.rest_landmarks_m, config.body_mass_kg)
        self.bank = dyn.savgol_bank(config.filter_half_width, config.filter_polyorder, config.rate_hz)
        self.axes = Z_UP_TO_Y_UP_MATRIX if up_axis == "z" else None
        # Frontends with the same key run their forward kinematics as one array computation.
        self.kinematic_key = (j, np.asarray(skeleton.parents, dtype=np.int64).tobytes(), up_axis)
        self._same_key: tuple | None = None

    @property
    def same_key(self) -> tuple | None:
        """The landmark map's and body's arrays as bytes (None until the body
        exists): frontends with equal keys (streams of one rig and one mass)
        share one copy of them in a computation instead of one per frame."""
        if self._same_key is None and self.body is not None:
            lm, b = self.landmarks, self.body
            arrays = [lm.joints, lm.weights, self.seg_driver]
            arrays += [np.asarray(getattr(b, f.name)) for f in dataclasses.fields(BodyModel)]
            self._same_key = tuple(np.ascontiguousarray(a).tobytes() for a in arrays)
        return self._same_key

    def fit_body(self, landmarks_m: np.ndarray, drivers: np.ndarray) -> None:
        """Body model from the rest pose with segment frames fitted to the first
        captured frame (landmarks (L, 3), driver rotations (S, 3, 3), before the
        up-axis change), for rigs whose rest pose is not anatomical."""
        self.body = body_model_from_landmarks(
            self.rest_landmarks_m, self.config.body_mass_kg, reference=(landmarks_m, drivers)
        )
        self._same_key = None

    def raw(self, local_rotations: np.ndarray, local_positions_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(F, J, 4), (F, J, 3) local poses -> raw landmarks (F, L, 3) and segment
        rotations (F, S, 3, 3), world y up."""
        return _raw_frames([self], np.zeros(len(local_rotations), dtype=np.int64), local_rotations, local_positions_m)


def _distinct(fronts: list[_Frontend], rows: np.ndarray) -> tuple[list[_Frontend], np.ndarray]:
    """``fronts`` without the repeats of a ``same_key`` (arrays equal to the
    bit, so one copy gives the same values) and ``rows`` (indices into
    ``fronts``, any shape) mapped onto them."""
    if len(fronts) < 2:
        return fronts, rows
    slot: dict = {}
    keep: list[_Frontend] = []
    index = np.empty(len(fronts), dtype=np.int64)
    for i, f in enumerate(fronts):
        key = f.same_key if f.same_key is not None else id(f)
        if key not in slot:
            slot[key] = len(keep)
            keep.append(f)
        index[i] = slot[key]
    return (keep, rows) if len(keep) == len(fronts) else (keep, index[rows])


def _per_frame(values: list[np.ndarray], rows: np.ndarray) -> np.ndarray:
    """One shared array, or one per frame (leading axis) when they differ."""
    return values[0] if len(values) == 1 else np.stack(values)[rows]


def _gather(x: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """x (m, J, ...) at indices idx (K,) shared by every frame or (m, K) per frame -> (m, K, ...)."""
    if idx.ndim == 1:
        return x[:, idx]
    return x[np.arange(x.shape[0])[:, None], idx]


def _raw_frames(
    fronts: list[_Frontend], rows: np.ndarray, local_rotations: np.ndarray, local_positions_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Raw landmarks (m, L, 3) and segment rotations (m, S, 3, 3), world y up,
    of m local poses (m, J, 4), (m, J, 3); frame i belongs to ``fronts[rows[i]]``
    (frontends sharing one ``kinematic_key``; rows (m,) int). One front: its
    arrays are shared by every frame, several: stacked per frame."""
    f0 = fronts[0]
    pos, rot = forward_kinematics_matrices(f0.skeleton, local_rotations, local_positions_m)
    shared, srows = _distinct(fronts, rows)  # streams of one rig: its arrays once, not stacked per frame
    joints = _per_frame([f.landmarks.joints for f in shared], srows)  # (L, 2) or (m, L, 2)
    weights = _per_frame([f.landmarks.weights for f in shared], srows)
    lm = weights[..., 0, None] * _gather(pos, joints[..., 0]) + weights[..., 1, None] * _gather(pos, joints[..., 1])
    drivers = _gather(rot, _per_frame([f.seg_driver for f in shared], srows))
    for k, f in enumerate(fronts):
        if f.body is None:
            first = int(np.flatnonzero(rows == k)[0])
            f.fit_body(lm[first], drivers[first])
    shared, srows = _distinct(fronts, rows)  # the bodies fitted just now may differ
    r_seg = drivers @ _per_frame([f.body.r_align for f in shared], srows)  # (m, S, 3, 3)
    if f0.axes is not None:
        lm = lm @ f0.axes.T
        r_seg = f0.axes[None, None] @ r_seg
    return lm, r_seg


def _check_length(n: int, config: FeatureConfig, what: str) -> None:
    w = 2 * config.filter_half_width + 1
    if n < w:
        raise FeatureError(
            f"{what}: {n} frames at {config.rate_hz:g} Hz, features need at least {w} "
            f"(filter window 2h+1 with h = {config.filter_half_width})"
        )


# Front ends of batch_physics without a user landmark map, per (skeleton, up axis, the config fields a
# front end reads): its landmark map, rest pose and (anatomical rest) body are the skeleton's alone, and
# building them took a third of a typical file's time. Bounded like landmarks' derived-toe cache.
_BATCH_FRONTS: dict[tuple, _Frontend] = {}
_BATCH_FRONTS_MAX = 64


def _batch_frontend(motion: Motion, config: FeatureConfig) -> _Frontend:
    """A ``_Frontend(motion.skeleton, config, motion.up_axis)``: a shallow copy
    of the cached one (fit_body rebinds the copy's body, never the cached
    one's; nothing writes into the shared arrays)."""
    key = (
        skeleton_key(motion.skeleton),
        motion.up_axis,
        config.body_mass_kg,
        config.rate_hz,
        config.filter_half_width,
        config.filter_polyorder,
    )
    cached = _BATCH_FRONTS.get(key)
    if cached is None:
        cached = _Frontend(motion.skeleton, config, motion.up_axis)
        if len(_BATCH_FRONTS) >= _BATCH_FRONTS_MAX:
            _BATCH_FRONTS.clear()
        _BATCH_FRONTS[key] = cached
    front = copy.copy(cached)
    front.skeleton, front.config = motion.skeleton, config
    return front


def batch_physics(
    motion: Motion, config: FeatureConfig | None = None, landmark_map: LandmarkMap | None = None
) -> Physics:
    """Physics of every frame of ``motion`` after resampling to ``config.rate_hz``."""
    config = config or FeatureConfig()
    m = _prepare_motion(motion, config.rate_hz)
    if landmark_map is None:  # feet without toes get derived toe tips, as a live stream's do
        m = motion_with_derived_toes(m)
    _check_length(m.n_frames, config, motion.source_path or motion.name)
    front = (
        _Frontend(m.skeleton, config, m.up_axis, landmark_map)
        if landmark_map is not None
        else _batch_frontend(m, config)
    )
    lm, rot = front.raw(m.local_rotations, m.local_positions_m)
    levels = dyn.floor_levels(dyn.floor_signals(lm), config.floor_window_frames)
    frames = np.arange(m.n_frames)
    return _physics_frames(front.body, config, front.bank, lm, rot, levels, frames, frames / config.rate_hz)


def batch_features(
    motion: Motion, config: FeatureConfig | None = None, landmark_map: LandmarkMap | None = None
) -> np.ndarray:
    """(F', D) float64 features of every frame at ``config.rate_hz``; F' is the
    frame count after resampling. Raises FeatureError for clips shorter than
    the filter window."""
    config = config or FeatureConfig()
    feats = features_from_physics(batch_physics(motion, config, landmark_map), config.feature_set)
    if not np.all(np.isfinite(feats)):
        raise FeatureError(f"{motion.source_path or motion.name}: non-finite features (corrupt pose data?)")
    return feats


# --------------------------------------------------------------------------
# Incremental driver
# --------------------------------------------------------------------------


@dataclass
class _Block:
    """Feature frames of one stream to compute: their raw windows and floor histories."""

    stream: int  # position in the list given to advance_features
    front: _Frontend
    landmarks: np.ndarray  # (r, 2h+1, L, 3) raw windows
    rotations: np.ndarray  # (r, 2h+1, S, 3, 3)
    positions: np.ndarray  # (r,) each frame's sample in its window
    frames: np.ndarray  # (r,) absolute frame indices
    signals: np.ndarray  # (r, floor window, 3) floor signals ending at each frame


_HISTORY_SLACK = 64  # raw rows appended before a stream's history is moved back to the front of its arrays


class IncrementalFeatures:
    """Features of a live stream, one frame at a time, identical to
    ``batch_features`` of the same frames.

    Frames must already be at ``config.rate_hz``. Frame t's features are
    returned by the ``push`` of frame t + h (h = ``lag_frames``); the first
    push that completes a window also returns frames 0..h-1 (edge fits), and
    ``flush()`` returns the last h frames.

    Many streams: ``stage`` each stream's new frames, then one
    ``advance_features(streams)`` computes the feature frames of all of them
    as one array computation (``push`` is ``stage`` + ``advance_features([self])``).
    """

    def __init__(
        self,
        skeleton: Skeleton,
        config: FeatureConfig | None = None,
        up_axis: str = "y",
        landmark_map: LandmarkMap | None = None,
    ):
        self.config = config or FeatureConfig()
        self._front = _Frontend(skeleton, self.config, up_axis, landmark_map)
        self._h = self.config.filter_half_width
        self._w = 2 * self._h + 1
        self._fw = self.config.floor_window_frames
        self._n_joints = skeleton.n_joints
        #: (frame indices (n,), Physics of those n frames) of the latest push/flush/advance that
        #: emitted frames; the stream's live physics feed reads it (stream.physics_feed)
        self._last: tuple | None = None
        self._staged: list[tuple[np.ndarray, np.ndarray]] = []
        self.reset()

    @property
    def lag_frames(self) -> int:
        return self._h

    @property
    def body(self) -> BodyModel | None:
        """The body model (None until the first frame for rigs whose rest pose
        is not anatomical, see ``body.is_anatomical_rest``)."""
        return self._front.body

    @property
    def n_pushed(self) -> int:
        """Frames pushed so far (staged ones once ``advance_features`` ran)."""
        return self._n_pushed

    @property
    def last_physics(self) -> tuple[np.ndarray, Physics] | None:
        """(frame indices (n,), Physics of those n frames, with this stream's
        body) of the latest push, flush or ``advance_features`` that emitted
        frames; the stream's live physics feed reads it (stream.physics_feed)."""
        if self._last is None:
            return None
        frames, phys, rows = self._last
        if rows is not None:  # this stream's rows of a shared computation, cut out once, when asked
            phys = _physics_rows(phys, rows, self._front.body)
            self._last = (frames, phys, None)
        return frames, phys

    @property
    def n_staged(self) -> int:
        """Frames staged and not yet run by ``advance_features``."""
        return len(self._staged)

    def reset(self) -> None:
        """Forget the stream (a new take starts)."""
        self._staged = []
        # The recent raw frames and floor signals, oldest first: row r holds frame r + _base. The
        # floor signals start with fw rows of the first frame's (trailing_low's padding), so _base
        # starts at -fw (the raw arrays' rows there are never read); rows 0.._rows-1 are filled.
        self._lm: np.ndarray | None = None
        self._rot: np.ndarray | None = None
        self._sig: np.ndarray | None = None
        self._base = -self._fw
        self._rows = 0
        self._n_pushed = 0
        self._n_emitted = 0

    def stage(self, local_rotations: np.ndarray, local_positions_m: np.ndarray, checked: bool = False) -> None:
        """Queue one frame (local rotations (J, 4) quaternions (x, y, z, w),
        local positions (J, 3) m) for the next ``advance_features``. A frame
        of the wrong size or with non-finite values is refused here
        (FeatureError), so it never reaches a computation shared with other
        streams. ``checked``: the caller guarantees float64 arrays of exactly
        those shapes with finite values (the daemon's parsed and resampled
        frames, ``stream.protocol``), which are queued as they are."""
        if checked:
            self._staged.append((local_rotations, local_positions_m))
            return
        q = np.asarray(local_rotations, dtype=np.float64).reshape(-1, 4)
        p = np.asarray(local_positions_m, dtype=np.float64).reshape(-1, 3)
        if q.shape[0] != self._n_joints or p.shape[0] != self._n_joints:
            raise FeatureError(
                f"frame has {q.shape[0]} rotations and {p.shape[0]} positions, skeleton has {self._n_joints} joints"
            )
        if not (np.isfinite(q).all() and np.isfinite(p).all()):
            raise FeatureError(f"frame {self._n_pushed + len(self._staged)}: non-finite pose values")
        self._staged.append((q, p))

    def push(self, local_rotations: np.ndarray, local_positions_m: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """Add one frame: local rotations (J, 4) quaternions (x, y, z, w) and
        local positions (J, 3) m. Returns [(frame index, features (D,))] of the
        frames that became complete (usually one, none during the first 2h)."""
        self.stage(local_rotations, local_positions_m)
        return advance_features([self])[0]

    def flush(self) -> list[tuple[int, np.ndarray]]:
        """Staged frames, then the features of the last h frames (edge fits);
        the stream is then over (call ``reset`` to start another). Raises
        FeatureError if fewer than 2h+1 frames were pushed."""
        out = advance_features([self])[0] if self._staged else []
        if self._n_pushed == 0:
            return out
        if self._n_pushed < self._w:
            raise FeatureError(f"stream ended after {self._n_pushed} frames; features need at least {self._w}")
        remaining = self._n_pushed - self._n_emitted
        if remaining <= 0:
            return out
        start = self._n_pushed - self._w
        block = self._block(0, [start] * remaining, list(range(self._w - remaining, self._w)))
        self._n_emitted = self._n_pushed
        done, phys, finite = _compute([block], self.config)
        self._last = (block.frames, phys, None)
        return out + (done[0] if finite else _finite(done[0], 0, None, [self]))

    # -- internals of advance_features
    def _append(self, stream: int, landmarks: np.ndarray, rotations: np.ndarray, signals: np.ndarray) -> _Block | None:
        """Add k raw frames (landmarks (k, L, 3), rotations (k, S, 3, 3), floor
        signals (k, 3)) to the history; the block of the frames they complete, or None."""
        k = len(landmarks)
        if self._lm is None:
            cap = self._fw + self._w + _HISTORY_SLACK + k
            self._lm = np.zeros((cap,) + landmarks.shape[1:])
            self._rot = np.zeros((cap,) + rotations.shape[1:])
            self._sig = np.zeros((cap, 3))
            self._sig[: self._fw] = signals[0]
            self._rows = self._fw
        if self._rows + k > len(self._lm):  # keep the rows still needed (fw + w), at the front
            keep = min(self._rows, self._fw + self._w)
            cap = max(len(self._lm), keep + k + _HISTORY_SLACK)
            for name in ("_lm", "_rot", "_sig"):
                buf = getattr(self, name)
                new = buf if cap == len(buf) else np.zeros((cap,) + buf.shape[1:])
                new[:keep] = buf[self._rows - keep : self._rows]  # (a copy first when they overlap)
                setattr(self, name, new)
            self._base += self._rows - keep
            self._rows = keep
        r = self._rows
        self._lm[r : r + k] = landmarks
        self._rot[r : r + k] = rotations
        self._sig[r : r + k] = signals
        self._rows += k
        starts, positions = [], []
        for n in range(self._n_pushed + 1, self._n_pushed + k + 1):  # pushes that complete a window
            if n < self._w:
                continue
            if self._n_emitted == 0:  # the first window: frames 0..h, edge fits
                starts += [0] * (self._h + 1)
                positions += list(range(self._h + 1))
            else:
                starts.append(n - self._w)
                positions.append(self._h)
            self._n_emitted = n - self._h
        self._n_pushed += k
        return self._block(stream, starts, positions) if starts else None

    def _block(self, stream: int, starts: list[int], positions: list[int]) -> _Block:
        """The frames ``start + position`` of windows starting at raw frames ``starts``."""
        st = np.asarray(starts, dtype=np.int64) - self._base  # history rows of the windows' first frames
        pos = np.asarray(positions, dtype=np.int64)
        rows = st[:, None] + np.arange(self._w)
        sig_rows = (st + pos)[:, None] + np.arange(1 - self._fw, 1)  # fw signals ending at the frame
        return _Block(stream, self._front, self._lm[rows], self._rot[rows], pos, st + pos + self._base,
                      self._sig[sig_rows])  # fmt: skip


def _compute(
    blocks: list[_Block], config: FeatureConfig
) -> tuple[dict[int, list[tuple[int, np.ndarray]]], Physics, bool]:
    """Features of the blocks' frames as one array computation -> per stream
    [(frame index, features (D,))] in block order, the Physics of all
    their frames (block order), and whether every feature is finite (one
    test of the whole matrix instead of one per frame)."""
    out: dict[int, list[tuple[int, np.ndarray]]] = {}
    fronts = list({id(b.front): b.front for b in blocks}.values())
    slot = {id(f): i for i, f in enumerate(fronts)}
    per_block = np.array([slot[id(b.front)] for b in blocks])
    sizes = [len(b.frames) for b in blocks]
    fronts, rows = _distinct(fronts, np.repeat(per_block, sizes))
    if len(fronts) == 1:
        body = fronts[0].body
    else:
        stacked = _body.stack_bodies([f.body for f in fronts])
        body = dataclasses.replace(
            stacked,
            **{
                f.name: getattr(stacked, f.name)[rows]
                for f in dataclasses.fields(BodyModel)
                if f.name != "reference_pose"
            },
        )
    bank = fronts[0].bank

    def joined(name: str) -> np.ndarray:
        return getattr(blocks[0], name) if len(blocks) == 1 else np.concatenate([getattr(b, name) for b in blocks])

    positions, frames = joined("positions"), joined("frames")
    lm_d = dyn.windows_derivatives(joined("landmarks"), bank, positions)
    rot_d = dyn.windows_derivatives(joined("rotations"), bank, positions)
    levels = dyn.floor_levels_of_windows(joined("signals"))
    phys = _physics_from_derivatives(body, config, lm_d, rot_d, levels, frames / config.rate_hz)
    feats = features_from_physics(phys, config.feature_set)
    i = 0
    for b in blocks:
        mine = out.setdefault(b.stream, [])
        for f in b.frames.tolist():
            mine.append((f, feats[i]))
            i += 1
    return out, phys, bool(np.isfinite(feats).all())


def _physics_rows(phys: Physics, rows: np.ndarray, body: BodyModel | None) -> Physics:
    """Frames ``rows`` of a Physics (one stream's out of a shared computation), with that stream's body."""
    kin = dyn.SegmentKinematics(**{f.name: getattr(phys.kin, f.name)[rows] for f in dataclasses.fields(phys.kin)})
    values = {}
    for f in dataclasses.fields(phys):
        v = getattr(phys, f.name)
        values[f.name] = (
            kin if f.name == "kin" else body if f.name == "body" else (v[rows] if isinstance(v, np.ndarray) else v)
        )
    return Physics(**values)


def advance_features(
    streams: list[IncrementalFeatures],
    on_error: Callable[[int, Exception], None] | None = None,
) -> list[list[tuple[int, np.ndarray]]]:
    """Run the frames staged on many streams (``IncrementalFeatures.stage``)
    as one computation: forward kinematics per group of streams with the same
    joint tree and up axis, then the physics and features of every completed
    frame of every stream together (each frame with its own stream's body
    model). Equal to pushing each stream's frames on its own (to rounding).

    Returns, per stream in ``streams`` order, [(frame index, features (D,))].
    All streams must share one FeatureConfig but for ``body_mass_kg``. If the shared computation fails,
    each stream is computed on its own, so one stream's failure costs only
    that stream: ``on_error(i, exc)`` is called for stream i and it gets [] (without
    ``on_error`` the exception is raised).
    """
    results: list[list[tuple[int, np.ndarray]]] = [[] for _ in streams]
    if not streams:
        return results
    config = streams[0].config
    for s in streams:
        # the body mass may differ (a hello's performer): it is in each stream's own body model
        if s.config is not config and dataclasses.replace(s.config, body_mass_kg=config.body_mass_kg) != config:
            raise FeatureError("advance_features: streams with different feature configurations")
    # Forward kinematics, one call per group of streams with the same joint tree.
    groups: dict[tuple, list[int]] = {}
    for i, s in enumerate(streams):
        if s._staged:
            groups.setdefault(s._front.kinematic_key, []).append(i)
    raw: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for members in groups.values():
        try:
            raw.update(_raw_group([streams[i] for i in members], members))
        except Exception as exc:  # one stream's bad pose: retry stream by stream
            if len(members) == 1:
                _fail(on_error, members[0], exc, streams)
                continue
            for i in members:
                try:
                    raw.update(_raw_group([streams[i]], [i]))
                except Exception as exc_i:
                    _fail(on_error, i, exc_i, streams)
    blocks: list[_Block] = []
    for i, (lm, rot, sig) in raw.items():
        block = streams[i]._append(i, lm, rot, sig)
        if block is not None:
            blocks.append(block)
    if not blocks:
        return results
    finite = {}
    try:
        done, phys, all_finite = _compute(blocks, config)
        finite = dict.fromkeys(done, all_finite)
        start = 0
        for b in blocks:
            n = len(b.frames)
            streams[b.stream]._last = (b.frames, phys, np.arange(start, start + n) if len(blocks) > 1 else None)
            start += n
    except Exception:
        done = {}
        for b in sorted(blocks, key=lambda b: b.stream):
            try:
                done_i, phys_i, finite_i = _compute([b], config)
            except Exception as exc_i:
                _fail(on_error, b.stream, exc_i, streams)
                continue
            done.update(done_i)
            finite[b.stream] = finite_i
            streams[b.stream]._last = (b.frames, phys_i, None)
    for i, items in done.items():
        results[i] = items if finite[i] else _finite(items, i, on_error, streams)
    return results


def _finite(
    items: list[tuple[int, np.ndarray]],
    i: int,
    on_error: Callable[[int, Exception], None] | None,
    streams: list[IncrementalFeatures],
) -> list[tuple[int, np.ndarray]]:
    """The feature frames with finite values; the others are stream i's error."""
    keep = [(k, v) for k, v in items if np.isfinite(v).all()]
    if len(keep) < len(items):
        bad = [k for k, v in items if not np.isfinite(v).all()]
        _fail(on_error, i, FeatureError(f"frame {bad[0]}: non-finite features (corrupt pose data?)"), streams)
    return keep


def _raw_group(
    group: list[IncrementalFeatures], ids: list[int]
) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Staged frames of streams with one kinematic key -> per stream id raw
    landmarks (k, L, 3), segment rotations (k, S, 3, 3), floor signals (k, 3).
    Clears the staged frames only when it succeeds."""
    counts = [len(s._staged) for s in group]
    q = np.stack([f[0] for s in group for f in s._staged])
    p = np.stack([f[1] for s in group for f in s._staged])
    rows = np.repeat(np.arange(len(group)), counts)
    lm, rot = _raw_frames([s._front for s in group], rows, q, p)
    sig = dyn.floor_signals(lm)
    out = {}
    start = 0
    for i, s, c in zip(ids, group, counts):
        out[i] = (lm[start : start + c], rot[start : start + c], sig[start : start + c])
        start += c
        s._staged = []
    return out


def _fail(
    on_error: Callable[[int, Exception], None] | None, i: int, exc: Exception, streams: list[IncrementalFeatures]
) -> None:
    streams[i]._staged = []
    if on_error is None:
        raise exc
    on_error(i, exc)
