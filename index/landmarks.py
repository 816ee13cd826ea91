"""Source skeleton -> body landmarks: one fixed set of anatomical points.

Every algorithm downstream (body model, dynamics, features) speaks landmarks,
never source joint names, so that one index can hold HDM05, CMU and Bandai
motions and a live VMC stream can be matched against them.

A landmark is an affine combination of at most two source joints, fixed per
skeleton, so ``LandmarkMap.positions`` is two gathers over any number of
frames and commutes with any rigid motion of the world:

* a joint:                ``x = X[a]``
* a point between joints: ``x = X[a] + t (X[b] - X[a])`` (``t`` outside
  ``[0, 1]`` extrapolates along the segment)

Built-in name maps (tried in this order, the first that maps every landmark
wins): CMU/HDM05 ASF, CMU cgspeed BVH "DAZ" and "MotionBuilder" variants,
Mixamo (with or without the ``mixamorig:`` prefix), Bandai Namco, Unity
HumanBodyBones (VMC). A user mapping (dict, JSON file or ``landmark = joint``
text file) overrides or completes them. See docs/landmarks.md.

Derived landmarks (the same rules for every skeleton, so that different
sources give comparable bodies):

* ``pelvis`` = mid-point of the two hip joints (de Leva's MIDH); its driver is
  the skeleton's pelvis joint (``root``, ``hip``, ``Hips``).
* ``waist``, ``chest``: spine joints sit at different heights in every
  skeleton, so these are placed along the spine chain (pelvis joint ... neck
  joint) at de Leva's trunk proportions measured from mid-hip: omphalion at
  145.7 / 603.3 = 0.2415 and xiphoid at (145.7 + 215.5) / 603.3 = 0.5987 of
  the mid-hip - C7 distance (arc length along the chain's rest bone lengths).
* ``head_top`` = the head's end site when it has a length (>= 1 cm), else the
  head extrapolated along neck -> head so that vertex - C7 is 242.9 / 603.3 =
  0.4026 of the trunk length.
* ``hand_end`` = the middle (or index) finger base when the skeleton has it
  at a distance from the wrist, else the hand's end site (>= 1 cm), else the
  wrist extrapolated along elbow -> wrist by 86.2 / 268.9 = 0.32 of the
  forearm (the hand's own flexion is then ignored).
* ``toe`` = the toe joint's end site (toe tip) when it has a length, else the
  toe joint (toe base), else the foot's end site.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .errors import LandmarkError
from .io import read_json_or_text
from .kinematics import rest_positions
from .motion import Motion, Skeleton, skeleton_key

LANDMARKS: tuple[str, ...] = (
    "pelvis",
    "waist",
    "chest",
    "neck",
    "head_top",
    "l_shoulder",
    "l_elbow",
    "l_wrist",
    "l_hand_end",
    "r_shoulder",
    "r_elbow",
    "r_wrist",
    "r_hand_end",
    "l_hip",
    "l_knee",
    "l_ankle",
    "l_toe",
    "r_hip",
    "r_knee",
    "r_ankle",
    "r_toe",
)

# de Leva 1996 (male) length ratios, see the module docstring.
WAIST_TRUNK_FRACTION = 145.7 / 603.3
CHEST_TRUNK_FRACTION = (145.7 + 215.5) / 603.3
HEAD_TRUNK_FRACTION = 242.9 / 603.3
HAND_FOREARM_FRACTION = 86.2 / 268.9
# End sites shorter than this are placeholders (Bandai writes zero offsets).
MIN_END_LENGTH_M = 0.01

# Extra, non-landmark keys a user map may give: the head joint, used to derive
# head_top when the map does not define it.
_USER_ROLE_KEYS = ("head",)


# --------------------------------------------------------------------------
# Built-in name maps: role -> candidate joint names (first present wins).
# Roles: the landmarks that are plain joints, plus pelvis_joint (driver of
# the pelvis, top of nothing: start of the spine chain), head (for head_top),
# optional l/r_hand_end (finger base), l/r_toe (toe joint), head_top and
# l/r_toe_end (explicit end joints for exporters that write them as joints).
# --------------------------------------------------------------------------


def _sided(left: dict[str, list[str]], right_of) -> dict[str, list[str]]:
    out = {}
    for role, names in left.items():
        out[role] = names
        out["r_" + role[2:]] = [right_of(n) for n in names]
    return out


def _swap_prefix(a: str, b: str):
    return lambda n: b + n[len(a) :] if n.startswith(a) else n


def _lr_word(n: str) -> str:
    return n.replace("Left", "Right")


_ASF = {
    "pelvis_joint": ["root"],
    "neck": ["lowerneck"],
    "head": ["head"],
    # lwrist is the forearm twist bone (dof ry); the anatomical wrist is the
    # proximal end of the hand bone (lhand, dof rx rz).
    **_sided(
        {
            "l_shoulder": ["lhumerus"],
            "l_elbow": ["lradius"],
            "l_wrist": ["lhand"],
            "l_hand_end": ["lfingers"],
            "l_hip": ["lfemur"],
            "l_knee": ["ltibia"],
            "l_ankle": ["lfoot"],
            "l_toe": ["ltoes"],
        },
        _swap_prefix("l", "r"),
    ),
}

_DAZ = {
    "pelvis_joint": ["hip"],
    "neck": ["neck"],
    "head": ["head"],
    **_sided(
        {
            "l_shoulder": ["lShldr"],
            "l_elbow": ["lForeArm"],
            "l_wrist": ["lHand"],
            "l_hand_end": ["lMid1", "lIndex1"],
            "l_hip": ["lThigh"],
            "l_knee": ["lShin"],
            "l_ankle": ["lFoot"],
            "l_toe": ["lToe", "lToes"],
        },
        _swap_prefix("l", "r"),
    ),
}

# CMU cgspeed "MotionBuilder-friendly" and Mixamo share these names; Mixamo's
# prefix ``mixamorig:`` is handled by the namespace-stripping name match.
_MOTIONBUILDER = {
    "pelvis_joint": ["Hips"],
    "neck": ["Neck"],
    "head": ["Head"],
    "head_top": ["HeadTop_End"],
    **_sided(
        {
            "l_shoulder": ["LeftArm"],
            "l_elbow": ["LeftForeArm"],
            "l_wrist": ["LeftHand"],
            "l_hand_end": ["LeftHandMiddle1", "LeftHandIndex1", "LeftFingerBase"],
            "l_hip": ["LeftUpLeg"],
            "l_knee": ["LeftLeg"],
            "l_ankle": ["LeftFoot"],
            "l_toe": ["LeftToeBase"],
            "l_toe_end": ["LeftToe_End"],
        },
        _lr_word,
    ),
}

_BANDAI = {
    "pelvis_joint": ["Hips"],
    "neck": ["Neck"],
    "head": ["Head"],
    **_sided(
        {
            "l_shoulder": ["UpperArm_L"],
            "l_elbow": ["LowerArm_L"],
            "l_wrist": ["Hand_L"],
            "l_hip": ["UpperLeg_L"],
            "l_knee": ["LowerLeg_L"],
            "l_ankle": ["Foot_L"],
            "l_toe": ["Toes_L"],
        },
        lambda n: n[:-2] + "_R" if n.endswith("_L") else n,
    ),
}

_UNITY = {
    "pelvis_joint": ["Hips"],
    "neck": ["Neck"],
    "head": ["Head"],
    **_sided(
        {
            "l_shoulder": ["LeftUpperArm"],
            "l_elbow": ["LeftLowerArm"],
            "l_wrist": ["LeftHand"],
            "l_hand_end": ["LeftMiddleProximal", "LeftIndexProximal"],
            "l_hip": ["LeftUpperLeg"],
            "l_knee": ["LeftLowerLeg"],
            "l_ankle": ["LeftFoot"],
            "l_toe": ["LeftToes"],
        },
        _lr_word,
    ),
}

BUILTIN_MAPS: dict[str, dict[str, list[str]]] = {
    "cmu-asf": _ASF,
    "cmu-bvh-daz": _DAZ,
    "motionbuilder-mixamo": _MOTIONBUILDER,
    "bandai": _BANDAI,
    "unity-vmc": _UNITY,
}

_JOINT_LANDMARKS = tuple(
    n for n in LANDMARKS if n not in ("pelvis", "waist", "chest", "head_top") and not n.endswith(("hand_end", "toe"))
)


# --------------------------------------------------------------------------
# The result
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LandmarkMap:
    """How to compute the landmarks of one skeleton.

    Attributes
    ----------
    names : tuple[str, ...]
        ``LANDMARKS``, the order of axis 1 of ``positions``.
    joints : (L, 2) int array
        The two source joints of each landmark (equal for a plain joint).
    weights : (L, 2) float array
        Affine weights (rows sum to 1): ``x = w0 X[j0] + w1 X[j1]``.
    driver_joint : dict landmark -> source joint index
        The joint whose world rotation orients the segment starting at the
        landmark (for the terminal landmarks head_top, hand_end and toe: the
        joint that moves the point).
    joint_names : dict landmark -> str
        Human-readable source of each landmark (for ``inspect``).
    source : str
        The built-in map used (``"cmu-asf"`` ...), with ``"+user"`` when a
        user map was given, or ``"user"``.
    """

    names: tuple[str, ...]
    joints: np.ndarray
    weights: np.ndarray
    driver_joint: dict[str, int]
    joint_names: dict[str, str]
    source: str
    skeleton_names: tuple[str, ...] = field(repr=False, default=())

    @property
    def driver_indices(self) -> np.ndarray:
        """(L,) int array: ``driver_joint`` in ``names`` order."""
        return np.array([self.driver_joint[n] for n in self.names], dtype=np.int64)

    def index(self, landmark: str) -> int:
        """Position of ``landmark`` in ``names`` (KeyError naming it otherwise)."""
        try:
            return self.names.index(landmark)
        except ValueError:
            raise KeyError(f"unknown landmark {landmark!r}; landmarks are {', '.join(self.names)}") from None

    def positions(self, world_positions_m: np.ndarray) -> np.ndarray:
        """Landmark positions from joint world positions.

        Parameters
        ----------
        world_positions_m : (..., J, 3) joint world positions, m (any leading
            shape, typically (F, J, 3) from forward kinematics)

        Returns
        -------
        (..., L, 3) landmark positions, m, in ``names`` order.
        """
        x = np.asarray(world_positions_m, dtype=np.float64)
        j = len(self.skeleton_names)
        if x.ndim < 2 or x.shape[-1] != 3 or (j and x.shape[-2] != j):
            raise ValueError(f"world positions must be (..., {j}, 3), got {x.shape}")
        return (
            self.weights[:, 0, None] * x[..., self.joints[:, 0], :]
            + self.weights[:, 1, None] * x[..., self.joints[:, 1], :]
        )


# --------------------------------------------------------------------------
# Points: affine combination of <= 2 joints, with a driver and a description
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Point:
    a: int
    b: int
    t: float  # x = X[a] + t (X[b] - X[a])
    driver: int
    text: str


def _joint_point(skel: Skeleton, j: int) -> _Point:
    # An end site has no rotation of its own: the parent moves it.
    driver = int(skel.parents[j]) if skel.is_end_site[j] and j > 0 else j
    return _Point(j, j, 0.0, driver, skel.names[j])


def _between_point(skel: Skeleton, a: int, b: int, t: float, driver: int | None, note: str = "") -> _Point:
    if driver is None:
        driver = _default_between_driver(skel, a, b, t)
    t = float(t)
    text = f"{skel.names[a]} + {t:.4g} * ({skel.names[b]} - {skel.names[a]})"
    if note:
        text += f" [{note}]"
    return _Point(a, b, t, int(driver), text)


def _ancestors(skel: Skeleton, j: int) -> list[int]:
    """j, its parent, ..., the root."""
    out = [j]
    while skel.parents[out[-1]] >= 0:
        out.append(int(skel.parents[out[-1]]))
    return out


def _default_between_driver(skel: Skeleton, a: int, b: int, t: float) -> int:
    anc_a, anc_b = _ancestors(skel, a), _ancestors(skel, b)
    if a in anc_b or b in anc_a:
        top, low, t_low = (a, b, t) if a in anc_b else (b, a, 1.0 - t)
        # On the bone: the upper joint orients it; beyond the lower joint:
        # the lower joint moves the point.
        j = low if t_low > 1.0 else top
    else:
        j = next(x for x in anc_a if x in anc_b)  # lowest common ancestor
    if skel.is_end_site[j] and j > 0:
        j = int(skel.parents[j])
    return j


def _path_length(skel: Skeleton, top: int, low: int) -> float | None:
    """Sum of rest bone lengths from ancestor ``top`` down to ``low`` (None if not an ancestor)."""
    chain = _ancestors(skel, low)
    if top not in chain:
        return None
    chain = chain[: chain.index(top)]
    return float(np.linalg.norm(skel.offsets_m[chain], axis=1).sum())


def _end_child(skel: Skeleton, j: int) -> int | None:
    """The longest end-site child of joint j if it is a real point (>= MIN_END_LENGTH_M)."""
    kids = [int(c) for c in skel.children(j) if skel.is_end_site[c]]
    if not kids:
        return None
    lengths = np.linalg.norm(skel.offsets_m[kids], axis=1)
    k = int(np.argmax(lengths))
    return kids[k] if lengths[k] >= MIN_END_LENGTH_M else None


# --------------------------------------------------------------------------
# Name matching
# --------------------------------------------------------------------------


def _norm_name(name: str) -> str:
    """Case-insensitive, without a namespace prefix (``mixamorig:LeftArm`` -> ``leftarm``)."""
    return name.rsplit(":", 1)[-1].strip().lower()


class _Names:
    def __init__(self, skel: Skeleton):
        self.exact = {n: i for i, n in enumerate(skel.names)}
        self.loose: dict[str, int] = {}
        dup: set[str] = set()
        for i, n in enumerate(skel.names):
            k = _norm_name(n)
            if k in self.loose:
                dup.add(k)
            self.loose[k] = i
        for k in dup:  # ambiguous under loose matching: exact names only
            del self.loose[k]

    def find(self, name: str) -> int | None:
        if name in self.exact:
            return self.exact[name]
        return self.loose.get(_norm_name(name))

    def first(self, candidates: list[str]) -> int | None:
        for c in candidates:
            j = self.find(c)
            if j is not None:
                return j
        return None


# --------------------------------------------------------------------------
# Building a map from roles (+ explicit user points)
# --------------------------------------------------------------------------


def _spine_points(
    skel: Skeleton, pelvis_j: int, neck_j: int, l_hip: int, r_hip: int
) -> tuple[_Point, _Point, float] | str:
    """waist and chest along the spine chain, and the mid-hip - neck trunk length (m).

    Returns a reason string when the chain does not allow it.
    """
    chain = _ancestors(skel, neck_j)
    if pelvis_j not in chain:
        return f"pelvis joint {skel.names[pelvis_j]} is not an ancestor of neck joint {skel.names[neck_j]}"
    chain = chain[: chain.index(pelvis_j) + 1][::-1]  # pelvis joint ... neck joint
    bone = np.linalg.norm(skel.offsets_m[chain[1:]], axis=1)
    s = np.concatenate([[0.0], np.cumsum(bone)])
    rest = rest_positions(skel.parents, skel.offsets_m)
    rel = rest[chain] - rest[pelvis_j]
    nz = np.flatnonzero(bone > 1e-9)
    if len(nz) == 0:
        return "the spine chain from pelvis to neck has zero length"
    k0 = int(nz[0])
    up = (rel[k0 + 1] - rel[k0]) / bone[k0]
    # Mid-hip height along the first spine bone; the hips hang off the pelvis
    # joint in its own frame, so this holds for any bind pose.
    s_mid = float(np.dot(0.5 * (rest[l_hip] + rest[r_hip]) - rest[pelvis_j], up))
    trunk = s[-1] - s_mid
    if trunk <= 0.0:
        return "the neck is not above the hips along the spine"
    out = []
    for _name, frac in (("waist", WAIST_TRUNK_FRACTION), ("chest", CHEST_TRUNK_FRACTION)):
        target = float(np.clip(s_mid + frac * trunk, 0.0, s[-1]))
        # The bone containing the target (skipping zero-length bones).
        k = int(np.clip(np.searchsorted(s, target, side="right") - 1, 0, len(bone) - 1))
        while bone[k] <= 1e-9 and k > 0:
            k -= 1
        t = (target - s[k]) / bone[k] if bone[k] > 1e-9 else 0.0
        # Driver: the nearer chain joint, whose bone holds most of the
        # segment that starts here.
        drv = chain[k + 1] if t > 0.5 else chain[k]
        out.append(
            _between_point(skel, chain[k], chain[k + 1], t, drv, note=f"{frac:.3f} of mid-hip..neck along the spine")
        )
    return out[0], out[1], trunk


def _build(
    skel: Skeleton, roles: dict[str, int], explicit: dict[str, _Point]
) -> tuple[dict[str, _Point], dict[str, str]]:
    """Landmark points from resolved roles; explicit (user) points win.

    Returns (points, missing) where missing maps landmark -> reason.
    """
    pts: dict[str, _Point] = dict(explicit)
    missing: dict[str, str] = {}

    for lm in _JOINT_LANDMARKS:
        if lm not in pts and lm in roles:
            pts[lm] = _joint_point(skel, roles[lm])

    def joint_of(lm: str) -> int | None:
        """The single joint at landmark lm (roles first, then a plain explicit joint)."""
        if lm in roles:
            return roles[lm]
        p = pts.get(lm)
        return p.a if p is not None and p.a == p.b else None

    lh, rh = joint_of("l_hip"), joint_of("r_hip")
    pelvis_j = roles.get("pelvis_joint")
    if pelvis_j is None and "pelvis" in pts:
        pelvis_j = pts["pelvis"].driver
    if "pelvis" not in pts and lh is not None and rh is not None:
        drv = pelvis_j if pelvis_j is not None else None
        pts["pelvis"] = _between_point(skel, lh, rh, 0.5, drv, note="mid-hip")
        if pelvis_j is None:
            pelvis_j = pts["pelvis"].driver

    neck_j = joint_of("neck")
    trunk_m = None
    if pelvis_j is not None and neck_j is not None and lh is not None and rh is not None:
        spine = _spine_points(skel, pelvis_j, neck_j, lh, rh)
        if isinstance(spine, str):
            for lm in ("waist", "chest"):
                if lm not in pts:
                    missing[lm] = spine
        else:
            waist, chest, trunk_m = spine
            pts.setdefault("waist", waist)
            pts.setdefault("chest", chest)

    head_j = roles.get("head")
    if "head_top" not in pts:
        if "head_top" in roles:
            pts["head_top"] = _joint_point(skel, roles["head_top"])
        elif head_j is not None:
            end = _end_child(skel, head_j)
            dist = _path_length(skel, neck_j, head_j) if neck_j is not None else None
            if end is not None:
                pts["head_top"] = _joint_point(skel, end)
            elif trunk_m is not None and dist is not None and dist > 1e-6:
                c = HEAD_TRUNK_FRACTION * trunk_m / dist
                pts["head_top"] = _between_point(skel, neck_j, head_j, c, head_j, note="extrapolated, no head end site")
            else:
                missing["head_top"] = "no head end site and no neck -> head segment to extrapolate along"
        else:
            missing["head_top"] = "no head joint"

    for side in ("l_", "r_"):
        wrist, elbow = joint_of(side + "wrist"), joint_of(side + "elbow")
        lm = side + "hand_end"
        if lm not in pts and wrist is not None:
            cand = roles.get(lm)
            dist = _path_length(skel, wrist, cand) if cand is not None else None
            end = _end_child(skel, wrist)
            if cand is not None and dist is not None and dist >= MIN_END_LENGTH_M:
                pts[lm] = _Point(cand, cand, 0.0, wrist, skel.names[cand])
            elif end is not None:
                pts[lm] = _joint_point(skel, end)
            elif elbow is not None:
                pts[lm] = _between_point(
                    skel, elbow, wrist, 1.0 + HAND_FOREARM_FRACTION, wrist, note="extrapolated along the forearm"
                )
        lm = side + "toe"
        if lm not in pts:
            toe, ankle = roles.get(lm), joint_of(side + "ankle")
            if side + "toe_end" in roles:
                pts[lm] = _joint_point(skel, roles[side + "toe_end"])
            elif toe is not None:
                end = _end_child(skel, toe)
                at = end if end is not None else toe
                pts[lm] = _Point(at, at, 0.0, toe, skel.names[at])
            elif ankle is not None and _end_child(skel, ankle) is not None:
                pts[lm] = _joint_point(skel, _end_child(skel, ankle))

    for lm in LANDMARKS:
        if lm not in pts and lm not in missing:
            missing[lm] = "no matching joint"
    for lm in list(missing):
        if lm in pts:
            del missing[lm]
    return pts, missing


def _to_map(skel: Skeleton, pts: dict[str, _Point], source: str) -> LandmarkMap:
    joints = np.array([[pts[n].a, pts[n].b] for n in LANDMARKS], dtype=np.int64)
    t = np.array([pts[n].t for n in LANDMARKS])
    weights = np.stack([1.0 - t, t], axis=1)
    return LandmarkMap(
        names=LANDMARKS,
        joints=joints,
        weights=weights,
        driver_joint={n: int(pts[n].driver) for n in LANDMARKS},
        joint_names={n: pts[n].text for n in LANDMARKS},
        source=source,
        skeleton_names=tuple(skel.names),
    )


# --------------------------------------------------------------------------
# User maps
# --------------------------------------------------------------------------


def _read_user_map(path: Path) -> dict:
    return read_json_or_text(
        path, "landmark map", "{landmark: joint}", LandmarkError, lambda text: _parse_user_map_text(path, text)
    )


def _parse_user_map_text(path: Path, text: str) -> dict:
    """The text form: ``landmark = joint`` or ``landmark = between A B FRACTION``
    lines, ``#`` comments."""
    data: dict = {}
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if "=" not in line:
            raise LandmarkError(f"{path}, line {lineno}: expected 'landmark = joint', found {raw.strip()!r}")
        key, value = (s.strip() for s in line.split("=", 1))
        words = value.split()
        if words and words[0] == "between":
            if len(words) != 4:
                raise LandmarkError(
                    f"{path}, line {lineno}: expected 'landmark = between "
                    f"JOINT_A JOINT_B FRACTION', found {raw.strip()!r}"
                )
            try:
                frac = float(words[3])
            except ValueError:
                raise LandmarkError(f"{path}, line {lineno}: fraction {words[3]!r} is not a number") from None
            data[key] = {"between": [words[1], words[2]], "fraction": frac}
        elif value:
            data[key] = value
        else:
            raise LandmarkError(f"{path}, line {lineno}: no joint given for {key!r}")
    return data


def read_landmark_map(path: str | Path) -> dict:
    """A landmark map file (JSON, or ``landmark = joint`` lines) as the dict
    ``map_landmarks`` takes; LandmarkError naming the file and line when it
    cannot be read. Joint names are checked per skeleton, by map_landmarks."""
    return _read_user_map(Path(path))


def _resolve_user_map(
    skel: Skeleton, names: _Names, user_map: dict | str | Path, where: str
) -> tuple[dict[str, _Point], dict[str, int]]:
    """User entries -> explicit points and roles. Errors name the source and entry."""
    if isinstance(user_map, (str, Path)):
        path = Path(user_map)
        where = str(path)
        data = _read_user_map(path)
    else:
        data = user_map
    pts: dict[str, _Point] = {}
    roles: dict[str, int] = {}
    known = set(LANDMARKS) | set(_USER_ROLE_KEYS)

    def joint(entry: str, name) -> int:
        if not isinstance(name, str):
            raise LandmarkError(f"{where}, entry {entry!r}: joint name must be a string, got {name!r}")
        j = names.find(name)
        if j is None:
            raise LandmarkError(
                f"{where}, entry {entry!r}: no joint named {name!r} in the skeleton (joints: {', '.join(skel.names)})"
            )
        return j

    for key, spec in data.items():
        if key not in known:
            raise LandmarkError(
                f"{where}, entry {key!r}: unknown landmark; landmarks are {', '.join(LANDMARKS)} (and 'head')"
            )
        if isinstance(spec, str):
            j = joint(key, spec)
            if key in _USER_ROLE_KEYS:
                roles[key] = j
            else:
                pts[key] = _joint_point(skel, j)
                if key == "pelvis":
                    roles["pelvis_joint"] = pts[key].driver
            continue
        if key in _USER_ROLE_KEYS:
            raise LandmarkError(f"{where}, entry {key!r}: must be a plain joint name")
        if not isinstance(spec, dict):
            raise LandmarkError(
                f'{where}, entry {key!r}: expected a joint name or {{"between": [a, b], "fraction": f}}'
            )
        extra = set(spec) - {"joint", "between", "fraction", "driver"}
        if extra:
            raise LandmarkError(f"{where}, entry {key!r}: unknown field(s) {', '.join(sorted(extra))}")
        driver = joint(key, spec["driver"]) if "driver" in spec else None
        if "joint" in spec:
            p = _joint_point(skel, joint(key, spec["joint"]))
            pts[key] = _Point(p.a, p.b, 0.0, p.driver if driver is None else driver, p.text)
        elif "between" in spec:
            pair = spec["between"]
            if not (isinstance(pair, list) and len(pair) == 2):
                raise LandmarkError(f"{where}, entry {key!r}: 'between' must be a list of two joint names")
            frac = spec.get("fraction", 0.5)
            if isinstance(frac, bool) or not isinstance(frac, (int, float)) or not np.isfinite(frac):
                raise LandmarkError(f"{where}, entry {key!r}: 'fraction' must be a finite number, got {frac!r}")
            pts[key] = _between_point(skel, joint(key, pair[0]), joint(key, pair[1]), float(frac), driver)
        else:
            raise LandmarkError(f"{where}, entry {key!r}: give 'joint' or 'between'")
    return pts, roles


# --------------------------------------------------------------------------
# Public entry point
# --------------------------------------------------------------------------


def _resolve_roles(names: _Names, table: dict[str, list[str]]) -> dict[str, int]:
    roles = {}
    for role, cands in table.items():
        j = names.first(cands)
        if j is not None:
            roles[role] = j
    return roles


def _best_map(skeleton: Skeleton, user_map: dict | str | Path | None) -> tuple[str, dict[str, _Point], dict[str, str]]:
    """(map name, points, missing landmark -> reason) of the built-in map (with
    the user map's entries) that maps the most landmarks."""
    names = _Names(skeleton)
    explicit: dict[str, _Point] = {}
    user_roles: dict[str, int] = {}
    if user_map is not None:
        explicit, user_roles = _resolve_user_map(skeleton, names, user_map, "landmark map")

    best = None  # (key, name, pts, missing)
    # With a user map, "user" alone comes first: a built-in map is only named
    # when it contributes joints the user map does not give.
    tables = ([("user", {})] if user_map is not None else []) + list(BUILTIN_MAPS.items())
    for order, (name, table) in enumerate(tables):
        roles = _resolve_roles(names, table)
        n_table = len(roles)
        roles.update(user_roles)
        for lm, p in explicit.items():  # plain user joints also act as roles
            if lm in _JOINT_LANDMARKS and p.a == p.b:
                roles[lm] = p.a
        pts, missing = _build(skeleton, roles, explicit)
        key = (len(missing), -n_table, order)
        if best is None or key < best[0]:
            best = (key, name, pts, missing)
    _, name, pts, missing = best
    return name, pts, missing


def map_landmarks(skeleton: Skeleton, user_map: dict | str | Path | None = None) -> LandmarkMap:
    """Map ``skeleton`` onto ``LANDMARKS``.

    Parameters
    ----------
    skeleton : the source skeleton
    user_map : optional user mapping: a dict, or the path of a JSON file
        (``{"l_knee": "LKnee", "waist": {"between": ["Spine", "Spine1"],
        "fraction": 0.3}}``) or of a text file of ``landmark = joint`` lines.
        Its entries win over the built-in maps; landmarks it does not give
        come from the best built-in map, or are derived by the generic rules.

    Returns
    -------
    LandmarkMap

    Raises
    ------
    LandmarkError
        listing exactly the landmarks that could not be mapped and the
        skeleton's joint names; or naming the bad entry of a user map.
    """
    name, pts, missing = _best_map(skeleton, user_map)
    source = name if user_map is None else (name if name == "user" else name + "+user")
    if missing:
        detail = "; ".join(f"{lm} ({why})" for lm, why in missing.items())
        raise LandmarkError(
            f"cannot map landmark(s) {', '.join(missing)} onto this skeleton "
            f"(closest built-in map: {name!r}, {len(LANDMARKS) - len(missing)} of {len(LANDMARKS)} mapped): "
            f"{detail}. Skeleton joints: {', '.join(skeleton.names)}. "
            f"Give a landmark map file (see docs/landmarks.md)."
        )
    return _to_map(skeleton, pts, source)


# A foot without a toe joint or end site (many VMC senders send no Toes bone):
# its toe tip is placed in the foot's rest frame, forward and down from the
# ankle, in proportion to the shank (knee - ankle). Winter's anthropometry
# (Biomechanics and Motor Control of Human Movement, fig. 4.1), in body
# heights H: shank 0.246 H, foot length 0.152 H of which about 0.03 H behind
# the ankle, ankle height 0.039 H -> the tip 0.12 H ahead and 0.039 H below.
TOE_FORWARD_SHANK_FRACTION = 0.12 / 0.246
TOE_DOWN_SHANK_FRACTION = 0.039 / 0.246
DERIVED_TOE_SUFFIX = "_toe_derived"


# with_derived_toes's answers without a user map, per skeleton (motion.skeleton_key): None when the
# skeleton is returned unchanged. Bounded: a build meets a handful of skeletons, a hostile input many.
_DERIVED_TOES: dict[tuple, Skeleton | None] = {}
_DERIVED_TOES_MAX = 64


def with_derived_toes(skeleton: Skeleton, user_map: dict | str | Path | None = None) -> Skeleton:
    """``skeleton`` with a toe end site added under each ankle joint whose toe
    no rule maps (see the constants above); the skeleton itself when nothing
    is missing, or when more than the toes is (``map_landmarks`` then names
    what), or when its rest pose is not a standing figure (the forward
    direction is then unknown: give a landmark map).

    The added end sites come after the skeleton's joints (indices J, J+1),
    named ``<ankle joint>_toe_derived``; a frame of the original skeleton is
    completed with identity rotations and their offsets.
    """
    if user_map is not None:
        return _with_derived_toes(skeleton, user_map)
    key = skeleton_key(skeleton)
    if key not in _DERIVED_TOES:
        full = _with_derived_toes(skeleton, None)
        if len(_DERIVED_TOES) >= _DERIVED_TOES_MAX:
            _DERIVED_TOES.clear()
        _DERIVED_TOES[key] = None if full is skeleton else full
    full = _DERIVED_TOES[key]
    return skeleton if full is None else full


def _with_derived_toes(skeleton: Skeleton, user_map: dict | str | Path | None) -> Skeleton:
    _, pts, missing = _best_map(skeleton, user_map)
    toes = [lm for lm in ("l_toe", "r_toe") if lm in missing]
    if not toes or set(missing) - set(toes):
        return skeleton
    rest = rest_positions(skeleton.parents, skeleton.offsets_m)

    def at(lm: str) -> np.ndarray:
        p = pts[lm]
        return rest[p.a] + p.t * (rest[p.b] - rest[p.a])

    up = at("neck") - at("pelvis")
    left = at("l_hip") - at("r_hip")
    if np.linalg.norm(up) < 1e-6:
        return skeleton
    up = up / np.linalg.norm(up)
    left = left - (left @ up) * up
    if np.linalg.norm(left) < 1e-6:
        return skeleton
    left = left / np.linalg.norm(left)
    forward = np.cross(left, up)
    names, parents = list(skeleton.names), list(skeleton.parents)
    offsets, ends, chans = [skeleton.offsets_m], list(skeleton.is_end_site), list(skeleton.channels)
    for lm in toes:
        side = lm[:2]
        knee, ankle = pts[side + "knee"], pts[side + "ankle"]
        shank = rest[ankle.a] - rest[knee.a]
        ell = float(np.linalg.norm(shank))
        if ell < MIN_END_LENGTH_M or float(shank @ up) > -0.7 * ell:  # not a standing leg at rest
            return skeleton
        names.append(skeleton.names[ankle.a] + DERIVED_TOE_SUFFIX)
        parents.append(ankle.a)
        offsets.append((ell * (TOE_FORWARD_SHANK_FRACTION * forward - TOE_DOWN_SHANK_FRACTION * up))[None])
        ends.append(True)
        chans.append(())
    return Skeleton(
        names=tuple(names),
        parents=np.array(parents),
        offsets_m=np.concatenate(offsets),
        is_end_site=np.array(ends),
        channels=tuple(chans),
    )


def derived_joint_frames(skeleton: Skeleton, full: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """The per-frame state of the joints ``with_derived_toes`` appended to
    ``skeleton`` to make ``full``: identity rotations (n, 4) (x, y, z, w) and
    their rest offsets (n, 3), m (the derived toe tips only follow their foot)."""
    n = full.n_joints - skeleton.n_joints
    return np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)), full.offsets_m[skeleton.n_joints :].copy()


def motion_with_derived_toes(motion: Motion) -> Motion:
    """``motion`` with derived toe end sites (``with_derived_toes``) and its
    frames completed for them; ``motion`` itself when nothing is derived. The
    same completion a live stream gets, so files without toes index as they stream."""
    full = with_derived_toes(motion.skeleton)
    if full is motion.skeleton:
        return motion
    rot, pos = derived_joint_frames(motion.skeleton, full)
    f = motion.n_frames
    return replace(
        motion,
        skeleton=full,
        local_rotations=np.concatenate([motion.local_rotations, np.broadcast_to(rot, (f, *rot.shape))], axis=1),
        local_positions_m=np.concatenate([motion.local_positions_m, np.broadcast_to(pos, (f, *pos.shape))], axis=1),
        metadata=dict(motion.metadata),
    )


def hip_joints(skeleton: Skeleton) -> tuple[int, int] | None:
    """(left hip, right hip) joint indices by the built-in name maps, or None.

    For heading estimates on skeletons that do not map fully.
    """
    names = _Names(skeleton)
    for table in BUILTIN_MAPS.values():
        l, r = names.first(table["l_hip"]), names.first(table["r_hip"])
        if l is not None and r is not None:
            return l, r
    return None
