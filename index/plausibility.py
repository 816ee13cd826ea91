"""Plausibility limits for motion files: what a reader accepts as a body.

A file can be well-formed and still hostile: 20,000 nested joints, values of
1e300, ``Frame Time: 1e-300`` (1e300 Hz). Such files are refused with one
``MotionFormatError`` line naming the file (and the line where there is one)
instead of a RecursionError traceback, NaN in the dynamics' JSON, or a
resampling that never ends. ``io.load_motion`` calls ``check_motion`` on
every motion it reads; the BVH reader applies the nesting and value limits
while parsing.
"""

from __future__ import annotations

import numpy as np

from .errors import MotionFormatError
from .motion import Motion

MAX_JOINTS = 1024  # the wire schema's limit too; a detailed hand-and-face rig has ~300
MAX_NESTING = 200  # joint depth (a human chain is ~30 deep); keeps the recursive parsers far from Python's limit
RATE_RANGE_HZ = (0.5, 10_000.0)  # frame rates outside are not motion capture (high-speed optical: ~2 kHz)
MAX_ABS_CHANNEL_VALUE = 1e7  # a BVH or AMC channel (degrees or file units); 1e7 mm is 10 km
MAX_POSITION_M = 1e4  # a local joint translation beyond 10 km is not a body


def check_rate(source: str, rate_hz: float, line: int | None = None) -> None:
    lo, hi = RATE_RANGE_HZ
    if not lo <= rate_hz <= hi:
        raise MotionFormatError(source, f"frame rate {rate_hz:.6g} Hz is not plausible ({lo:g}..{hi:g} Hz)", line)


def check_channel_values(source: str, values: np.ndarray, first_line: int | None = None) -> None:
    """``values`` (F, C) as read; ``first_line``: the file line of frame 0."""
    big = ~(np.abs(values) <= MAX_ABS_CHANNEL_VALUE)  # also NaN
    if big.any():
        f, c = np.argwhere(big)[0].tolist()
        line = first_line + f if first_line is not None else None
        raise MotionFormatError(
            source, f"frame {f}, channel {c}: value {values[f, c]:.6g} is beyond +-{MAX_ABS_CHANNEL_VALUE:g}", line
        )


def check_motion(motion: Motion) -> None:
    """Joints, rate and positions of a motion just read (MotionFormatError)."""
    src = motion.source_path or motion.name
    j = motion.skeleton.n_joints
    if j > MAX_JOINTS:
        raise MotionFormatError(src, f"{j} joints (limit {MAX_JOINTS})")
    check_rate(src, motion.rate_hz)
    lp = motion.local_positions_m
    big = ~(np.abs(lp) <= MAX_POSITION_M)
    if big.any():
        f, jj, a = np.argwhere(big)[0].tolist()
        raise MotionFormatError(
            src,
            f"frame {f}, joint {motion.skeleton.names[jj]!r}: position "
            f"{lp[f, jj, a]:.6g} m is beyond +-{MAX_POSITION_M:g} m",
        )
    if not np.isfinite(motion.local_rotations).all():
        f = int(np.argwhere(~np.isfinite(motion.local_rotations))[0][0])
        raise MotionFormatError(src, f"frame {f}: a rotation is not finite")
