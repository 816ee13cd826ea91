"""Load any supported motion file by its extension.

``load_motion(path, skeleton=None, rate_hz=None, length_unit_m=None) -> Motion``
(.bvh -> index.bvh.read_bvh, .amc -> index.asfamc.read_amc with ``skeleton``
as the ASF path, found beside the AMC when None), ``MOTION_EXTENSIONS``,
``iter_motion_files(inputs) -> list[Path]``, and ``read_json_or_text`` for
the small user files (labels, landmark maps) written as JSON or as lines.

Metadata keys are the readers' (see index/bvh.py and index/asfamc.py):
``name``, ``label``, ``actor``, ``problems`` (list of str),
``length_unit_inferred``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from .errors import TorquematchError, UnsupportedFileError
from .kinematics import at_rate, decimation_step, quat_multiply
from .motion import Motion
from .plausibility import RATE_RANGE_HZ, check_motion

__all__ = [
    "MOTION_EXTENSIONS",
    "UnsupportedFileError",
    "load_motion",
    "load_motion_at_rate",
    "iter_motion_files",
    "drop_rest_lead_in",
    "read_json_or_text",
]

MOTION_EXTENSIONS = (".bvh", ".amc")


def load_motion(
    path: str | Path,
    skeleton: str | Path | None = None,
    rate_hz: float | None = None,
    length_unit_m: float | None = None,
    keep_lead_in: bool = False,
) -> Motion:
    """Read a motion file.

    Parameters
    ----------
    path : .bvh or .amc file
    skeleton : ASF file for an AMC (None: ``find_asf``); an error for a BVH,
        which carries its own skeleton
    rate_hz : frame rate override (AMC has none; BVH has Frame Time)
    length_unit_m : metres per file length unit (overrides inference / ASF)
    keep_lead_in : keep a leading blend out of the rest pose (see
        ``drop_rest_lead_in``); by default it is dropped and noted in
        ``metadata["problems"]``
    """
    motion = _read(path, skeleton, rate_hz, length_unit_m)
    check_motion(motion)  # plausibility: joints, rate, positions (index.plausibility)
    return motion if keep_lead_in else drop_rest_lead_in(motion)


def load_motion_at_rate(path: str | Path, rate_hz: float) -> tuple[Motion, int, float]:
    """``kinematics.at_rate(load_motion(path), rate_hz)`` (the features' resampling,
    ``features.batch_physics``), and the frame count and rate of ``load_motion(path)``.

    The same motion to the bit, and the same errors. A BVH file whose rate is an
    integer multiple of ``rate_hz`` and that starts away from the rest pose (so
    that no lead-in can be dropped: ``drop_rest_lead_in``) is decimated while it
    is read: only the kept frames' Euler angles are converted
    (``bvh.read_bvh_at_rate``). Anything else, or any doubt, takes the path
    above.
    """
    path = Path(path)
    if path.suffix.lower() == ".bvh" and path.is_file():
        try:
            fast = _bvh_at_rate(path, rate_hz)
        except Exception:  # noqa: BLE001 - the path below reads the file again and raises its own error
            fast = None
        if fast is not None:
            return fast
    motion = load_motion(path)
    return at_rate(motion, rate_hz), motion.n_frames, motion.rate_hz


def _bvh_at_rate(path: Path, rate_hz: float) -> tuple[Motion, int, float] | None:
    """``load_motion_at_rate`` of a BVH file from one read; None when the file must be read whole."""
    from .bvh import read_bvh_at_rate

    motion, n_read, file_rate_hz, positions_ok = read_bvh_at_rate(path, rate_hz)
    step = decimation_step(file_rate_hz, rate_hz)
    if step is None or step == 1:  # not decimated: load_motion's motion once checked and trimmed
        check_motion(motion)
        motion = drop_rest_lead_in(motion)
        return at_rate(motion, rate_hz), motion.n_frames, motion.rate_hz
    lo, hi = RATE_RANGE_HZ
    if not positions_ok or not lo <= file_rate_hz <= hi or _rest_angle_deg(motion) <= _LEAD_IN_REST_DEG:
        return None  # check_motion refuses the full motion, or drop_rest_lead_in needs every frame
    check_motion(motion)  # the joints and the kept frames (the others' positions: positions_ok)
    motion.rate_hz = float(rate_hz)  # as resample sets it
    return motion, n_read, file_rate_hz


def _read(path, skeleton, rate_hz, length_unit_m) -> Motion:
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder, not a motion file")
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    ext = path.suffix.lower()
    if ext == ".bvh":
        if skeleton is not None:
            raise UnsupportedFileError(f"{path}: a BVH file carries its own skeleton; --skeleton is for AMC files")
        from .bvh import read_bvh

        motion = read_bvh(path, length_unit_m=length_unit_m)
        if rate_hz is not None:
            if not rate_hz > 0:
                raise UnsupportedFileError(f"frame rate must be positive, got {rate_hz}")
            motion.metadata["frame_time_overridden"] = True
            motion.rate_hz = float(rate_hz)
        return motion
    if ext == ".amc":
        from .asfamc import read_amc

        if rate_hz is not None and not rate_hz > 0:
            raise UnsupportedFileError(f"frame rate must be positive, got {rate_hz}")
        return read_amc(path, asf_path=skeleton, rate_hz=rate_hz, length_unit_m=length_unit_m)
    if ext == ".asf":
        raise UnsupportedFileError(
            f"{path} is an ASF skeleton without motion: give the AMC motion file instead (with --skeleton {path.name})"
        )
    raise UnsupportedFileError(
        f"{path}: unsupported file type {ext or '(none)'!r}; supported: {', '.join(MOTION_EXTENSIONS)}"
    )


def iter_motion_files(inputs: Iterable[str | Path] | str | Path) -> list[Path]:
    """Motion files among ``inputs`` (files and folders, folders searched
    recursively), sorted, without duplicates. A named file must exist and
    have a motion extension."""
    if isinstance(inputs, (str, Path)):
        inputs = [inputs]
    found: set[Path] = set()
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            found.update(q for q in p.rglob("*") if q.is_file() and q.suffix.lower() in MOTION_EXTENSIONS)
        elif p.is_file():
            if p.suffix.lower() not in MOTION_EXTENSIONS:
                raise UnsupportedFileError(f"{p}: not a motion file (expected {', '.join(MOTION_EXTENSIONS)})")
            found.add(p)
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
    return sorted(found)


# A lead-in is at most this long, starts this close to the rest pose and moves
# at least this fast (and this many times faster than the clip's median).
_LEAD_IN_MAX_S = 0.2
_LEAD_IN_REST_DEG = 15.0
_LEAD_IN_MIN_DEG_S = 1500.0
_LEAD_IN_OVER_MEDIAN = 3.0


def _moving_joints(motion: Motion) -> np.ndarray:
    """(J,) bool: the joints that are not the root or an end site."""
    moving = ~motion.skeleton.is_end_site
    moving[0] = False
    return moving


def _rest_angle_deg(motion: Motion) -> float:
    """Largest angle from the rest pose over the moving joints in frame 0, degrees
    (inf without moving joints: nothing can be a lead-in)."""
    q0 = motion.local_rotations[0, _moving_joints(motion)]
    if q0.shape[0] == 0:
        return float("inf")
    return float(np.degrees(2 * np.arccos(np.clip(np.abs(q0[:, 3]), 0.0, 1.0))).max())


def drop_rest_lead_in(motion: Motion) -> Motion:
    """Drop the frames of a leading snap out of the rest pose.

    Some converters (the cgspeed CMU BVH files, for one) put the rest pose in
    frame 0 and blend into the capture over the next few frames: joints turn
    at thousands of degrees per second, which inverse dynamics reads as huge
    torques. A clip starts with such a lead-in when frame 0 is within 15 deg
    of the rest pose at every joint and the first frame-to-frame changes are
    both above 1500 deg/s and three times the clip's median; those frames (at
    most 0.2 s) are dropped and the drop is recorded in
    ``metadata["problems"]`` and ``metadata["lead_in_frames_dropped"]``.
    A capture that merely starts in a T-pose and moves smoothly is kept whole.
    """
    q = motion.local_rotations[:, _moving_joints(motion)]
    if q.shape[0] < 4 or q.shape[1] == 0:
        return motion
    rest_angle_deg = _rest_angle_deg(motion)
    if rest_angle_deg > _LEAD_IN_REST_DEG:
        return motion
    inverse = q[:-1].copy()
    inverse[..., :3] *= -1
    step = quat_multiply(inverse, q[1:])
    speed_deg_s = np.degrees(2 * np.arccos(np.clip(np.abs(step[..., 3]), 0.0, 1.0))).max(axis=1) * motion.rate_hz
    fast = (speed_deg_s > _LEAD_IN_MIN_DEG_S) & (speed_deg_s > _LEAD_IN_OVER_MEDIAN * np.median(speed_deg_s))
    n = int(np.argmin(fast)) if not fast.all() else len(fast)
    if n == 0 or n > _LEAD_IN_MAX_S * motion.rate_hz:
        return motion
    trimmed = motion.frames(n)
    trimmed.rate_hz = motion.rate_hz
    trimmed.metadata["lead_in_frames_dropped"] = n
    trimmed.metadata.setdefault("problems", [])
    trimmed.metadata["problems"] = list(trimmed.metadata["problems"]) + [
        f"dropped {n} leading frame(s) blending out of the rest pose (frame 0 within "
        f"{rest_angle_deg:.0f} deg of rest, joints turning up to {speed_deg_s[:n].max():.0f} deg/s); "
        "keep them with keep_lead_in=True"
    ]
    return trimmed


def read_json_or_text(
    path: str | Path,
    what: str,
    json_shape: str,
    error: type[TorquematchError],
    parse_text: Callable[[str], dict],
) -> dict:
    """A small user file that is either a JSON object or a line-based text form.

    It is JSON when the name ends in ``.json`` or the text starts with ``{``;
    otherwise ``parse_text(text)`` reads it. UTF-8 (a byte-order mark is
    allowed). Every failure is an ``error`` naming the file (and the line
    for invalid JSON); ``what`` names the file in messages ("labels file"),
    ``json_shape`` says what the JSON must hold (``"{name: label}"``).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except OSError as exc:
        raise error(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise error(f"{path}: {what} is not UTF-8 text ({exc.reason})") from None
    if path.suffix.lower() != ".json" and not text.lstrip().startswith("{"):
        return parse_text(text)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{path}, line {exc.lineno}: invalid JSON ({exc.msg})") from None
    if not isinstance(data, dict):
        raise error(f"{path}: {what} must be a JSON object {json_shape}")
    return data
