"""Motion-level augmentation: time-warped and left/right-mirrored copies.

A copy is a new ``Motion`` (rotations and positions), so it goes through the
whole physics pipeline (``features.batch_features``) like a captured clip;
nothing is faked at the feature level.

* ``time_warp(motion, factor)``: the same movement ``factor`` times as long
  (factor 1.25 = 25 % slower), poses interpolated with slerp / linear
  (``kinematics.resample_times``) at the original frame rate.
* ``mirror(motion)``: the movement reflected across the sagittal plane: every
  joint takes the reflected data of its left/right partner (found by name,
  with the naming rule the landmark map of the skeleton uses), the world is
  reflected across the x = 0 plane (x is horizontal for y-up and z-up data).
  A reflection M = diag(-1, 1, 1) turns a rotation R into M R M, i.e. the
  quaternion (x, y, z, w) into (x, -y, -z, w), and a translation p into M p.
* ``augmented_features(files, config, ...)``: features and motion records of
  every file and of its copies, in parallel over files. Each copy's record
  says ``copy_of`` (the original's source path) and ``augment`` (e.g.
  ``"mirror+warp1.25"``) so that evaluation never counts a query's own copies
  as hits (``evaluate.same_origin``); a mirrored copy's label has its
  left/right words swapped (``mirror_label``: ``kickLFront1Reps`` ->
  ``kickRFront1Reps``), since a mirrored left kick is a right kick.
"""

from __future__ import annotations

import multiprocessing
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from .errors import MotionFormatError
from .kinematics import resample_times
from .motion import Motion, Skeleton
from .progress import STDERR

#: Duration factors of the time-warped copies (0.8x to 1.25x).
DEFAULT_WARPS = (0.8, 0.9, 1.1, 1.25)


# ---------------------------------------------------------------------------
# Time warp


def time_warp(motion: Motion, factor: float) -> Motion:
    """``motion`` played ``factor`` times as long (F frames -> about factor * F),
    at the same frame rate; factor in (0, inf), 1.0 returns an equal copy."""
    factor = float(factor)
    if not (factor > 0 and np.isfinite(factor)):
        raise ValueError(f"time-warp factor must be positive, got {factor}")
    f = motion.n_frames
    times = np.arange(f) / motion.rate_hz
    # Output frame k shows the original at time k / (rate * factor).
    n_out = int(np.floor((f - 1) * factor + 1e-9)) + 1
    out_times = np.arange(n_out) / (motion.rate_hz * factor)
    rot, pos = resample_times(times, motion.local_rotations, motion.local_positions_m, out_times)
    meta = dict(motion.metadata)
    meta["name"] = f"{motion.name}~w{factor:.2f}"
    return replace(motion, local_rotations=rot, local_positions_m=pos, metadata=meta)


# ---------------------------------------------------------------------------
# Mirror


def _swap_word(a: str, b: str) -> Callable[[str], str]:
    def swap(n: str) -> str:
        return n.replace(a, "\0").replace(b, a).replace("\0", b)

    return swap


def _swap_prefix(a: str, b: str) -> Callable[[str], str]:
    return lambda n: b + n[len(a) :] if n.startswith(a) else (a + n[len(b) :] if n.startswith(b) else n)


def _swap_suffix(a: str, b: str) -> Callable[[str], str]:
    return lambda n: n[: -len(a)] + b if n.endswith(a) else (n[: -len(b)] + a if n.endswith(b) else n)


# Naming rules of the skeletons the readers meet (landmarks.BUILTIN_MAPS):
# ASF lfemur/rfemur, DAZ lThigh/rThigh, MotionBuilder LeftUpLeg/RightUpLeg,
# Bandai UpperLeg_L/UpperLeg_R, ... End sites are "<joint>_end".
_SIDE_RULES: tuple[Callable[[str], str], ...] = (
    _swap_word("Left", "Right"),
    _swap_word("left", "right"),
    _swap_word("_L", "_R"),
    _swap_word("_l", "_r"),
    _swap_prefix("L_", "R_"),
    _swap_prefix("l_", "r_"),
    _swap_prefix("l", "r"),
    _swap_prefix("L", "R"),
    _swap_suffix("L", "R"),
    _swap_suffix("l", "r"),
)


def mirror_partners(skeleton: Skeleton) -> np.ndarray:
    """(J,) index of each joint's left/right partner (itself on the midline).

    The naming rule is the one that maps the landmark map's left hip,
    shoulder and ankle joints onto its right ones; it is then applied to
    every joint name. Raises MotionFormatError when no rule fits or the
    pairing does not respect the hierarchy.
    """
    from .landmarks import map_landmarks, with_derived_toes

    lmap = map_landmarks(with_derived_toes(skeleton))  # a rig without toes pairs by the same rule
    names = skeleton.names
    pairs = [
        (names[lmap.driver_joint[f"l_{p}"]], names[lmap.driver_joint[f"r_{p}"]])
        for p in ("hip", "shoulder", "knee", "elbow")
    ]
    index = {n: i for i, n in enumerate(names)}
    for rule in _SIDE_RULES:
        if not all(rule(a) == b and rule(b) == a for a, b in pairs):
            continue
        partner = np.array([index.get(rule(n), i) for i, n in enumerate(names)], dtype=np.int64)
        parents = skeleton.parents
        ok = np.array_equal(partner[partner], np.arange(len(names)))
        ok = ok and all(
            parents[partner[j]] == (partner[parents[j]] if parents[j] >= 0 else -1) for j in range(len(names))
        )
        if ok:
            return partner
    raise MotionFormatError(
        f"cannot pair left and right joints of skeleton ({', '.join(names[:6])}, ...): "
        "no naming rule maps the left hip/shoulder/knee/elbow onto the right ones"
    )


# Reflection across x = 0: positions (x, y, z) -> (-x, y, z); rotations M R M,
# quaternion (x, y, z, w) -> (x, -y, -z, w).
_POS_SIGN = np.array([-1.0, 1.0, 1.0])
_QUAT_SIGN = np.array([1.0, -1.0, -1.0, 1.0])


def mirror(motion: Motion) -> Motion:
    """``motion`` reflected left/right: joint j takes the reflected rotations,
    translations and rest offset of its partner (``mirror_partners``)."""
    skel = motion.skeleton
    p = mirror_partners(skel)
    new_skel = Skeleton(
        names=skel.names,
        parents=skel.parents,
        offsets_m=skel.offsets_m[p] * _POS_SIGN,
        is_end_site=skel.is_end_site[p],
        channels=tuple(skel.channels[i] for i in p),
    )
    meta = dict(motion.metadata)
    meta["name"] = f"{motion.name}~m"
    if meta.get("label") is not None:
        meta["label"] = mirror_label(str(meta["label"]))
    return replace(
        motion,
        skeleton=new_skel,
        local_rotations=motion.local_rotations[:, p] * _QUAT_SIGN,
        local_positions_m=motion.local_positions_m[:, p] * _POS_SIGN,
        metadata=meta,
    )


# Capitalised words of HDM05-style class names that begin with L or R but are
# not a side marker ("1Reps", "Legs", ...).
_LR_WORDS = (
    "Left",
    "Right",
    "Reps",
    "Rep",
    "Legs",
    "Leg",
    "Lie",
    "Low",
    "Rotate",
    "Run",
    "Raise",
    "Rope",
    "Roll",
    "Lying",
    "Lunge",
    "Lift",
)
_SIDE_TOKEN = re.compile(r"(?<=[a-z0-9])([LR])")


def mirror_label(label: str) -> str:
    """The class label of a mirrored motion: left/right words and HDM05-style
    side markers swapped (``depositFloorR`` -> ``depositFloorL``,
    ``jogLeftCircle4StepsRstart`` -> ``jogRightCircle4StepsLstart``,
    ``wave-left-hand`` -> ``wave-right-hand``); symmetric labels unchanged."""

    def side(m: re.Match) -> str:
        rest = label[m.start() :]
        if any(rest.startswith(w) for w in _LR_WORDS):
            return m.group(1)
        return "R" if m.group(1) == "L" else "L"

    out = _SIDE_TOKEN.sub(side, label)
    return _swap_word("left", "right")(_swap_word("Left", "Right")(out))


# ---------------------------------------------------------------------------
# Copies through the pipeline


def variants(
    motion: Motion, warps: Sequence[float] = DEFAULT_WARPS, mirrored: bool = True, warp_mirrored: bool = True
) -> list[tuple[str | None, Motion]]:
    """(augment tag or None for the original, motion) of the original and its
    copies: one per warp factor, the mirror, and (``warp_mirrored``) the mirror
    at every warp factor."""
    out: list[tuple[str | None, Motion]] = [(None, motion)]
    out += [(f"warp{w:.2f}", time_warp(motion, w)) for w in warps]
    if mirrored:
        m = mirror(motion)
        out.append(("mirror", m))
        if warp_mirrored:
            out += [(f"mirror+warp{w:.2f}", time_warp(m, w)) for w in warps]
    return out


@dataclass
class _AugJob:
    path: str
    config: Any
    warps: tuple[float, ...]
    mirrored: bool
    warp_mirrored: bool


def _process(job: _AugJob) -> tuple[str, list[tuple[np.ndarray, dict]] | str]:
    """Features and records of one file and its copies; never raises."""
    try:
        from .build import body_info, sidecar_label
        from .features import batch_features
        from .io import load_motion
        from .store import config_to_dict

        motion = load_motion(job.path)
        source = str(Path(job.path).resolve())
        label = sidecar_label(job.path) or motion.metadata.get("label")
        if label is not None:
            motion.metadata["label"] = label
        out = []
        for tag, m in variants(motion, job.warps, job.mirrored, job.warp_mirrored):
            feats = np.asarray(batch_features(m, job.config), dtype=np.float32)
            lab = m.metadata.get("label")
            rec = {
                "name": m.name,
                "label": None if lab is None else str(lab),
                "actor": m.metadata.get("actor"),
                "source": source,
                "n_frames": int(m.n_frames),
                "rate_hz": float(m.rate_hz),
                "n_poses": int(len(feats)),
                "source_format": m.source_format,
                "body": body_info(feats, config_to_dict(job.config)),
                "copy_of": None if tag is None else source,
                "augment": tag,
            }
            out.append((feats, rec))
        return job.path, out
    except Exception as exc:  # a bad file must not end the build
        return job.path, str(exc) or type(exc).__name__


def augmented_features(
    files: Sequence[str | Path],
    config: Any,
    warps: Sequence[float] = DEFAULT_WARPS,
    mirrored: bool = True,
    warp_mirrored: bool = True,
    jobs: int = 2,
    progress: TextIO | None = STDERR,
) -> tuple[list[np.ndarray], list[dict], list[tuple[str, str]]]:
    """Features (F_i, D) float32 and records of every file and its copies.

    Returns (features, records, skipped (path, reason)), originals each
    followed by their copies, files in the given order.
    """
    job_list = [_AugJob(str(f), config, tuple(float(w) for w in warps), mirrored, warp_mirrored) for f in files]
    feats: list[np.ndarray] = []
    recs: list[dict] = []
    skipped: list[tuple[str, str]] = []
    total = len(job_list)

    def handle(n: int, item: tuple[str, Any]) -> None:
        path, res = item
        if isinstance(res, str):
            skipped.append((path, res))
            if progress:
                print(f"[{n}/{total}] {Path(path).name}: SKIPPED: {res}", file=progress, flush=True)
            return
        for f, r in res:
            feats.append(f)
            recs.append(r)
        if progress and (n % 10 == 0 or n == total):
            print(
                f"[{n}/{total}] {Path(path).name}: {len(res)} variants, {sum(len(f) for f in feats)} poses so far",
                file=progress,
                flush=True,
            )

    if jobs <= 1 or total <= 1:
        for n, job in enumerate(job_list, start=1):
            handle(n, _process(job))
    else:
        ctx = multiprocessing.get_context("fork" if sys.platform != "win32" else "spawn")
        with ctx.Pool(min(jobs, total)) as pool:
            for n, item in enumerate(pool.imap(_process, job_list, chunksize=1), start=1):
                handle(n, item)
    return feats, recs, skipped
