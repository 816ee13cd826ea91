"""BVH (Biovision hierarchy) reading and writing.

``read_bvh(path, length_unit_m=None) -> Motion`` and
``write_bvh(motion, path, precision=6)``.

Conventions (see index/motion.py for the data model):

* Channels may come in any order and any rotation order, on any joint.
  The rotation channels of a joint, in file order, are an *intrinsic* Euler
  sequence: ``Zrotation Xrotation Yrotation`` is ``Rz * Rx * Ry`` (scipy
  ``from_euler("ZXY", [z, x, y], degrees=True)``), the BVH convention.
* Position channels on a joint replace that joint's OFFSET, axis by axis, per
  frame (in the parent's frame); that holds for the root too (the root OFFSET
  is ignored for the axes it has position channels for). Joints without
  rotation channels get the identity.
* End sites become joints with ``is_end_site`` True, named ``<parent>_end``
  (``_end2``, ... when that name is taken).
* Units: BVH has none. ``length_unit_m`` wins when given; otherwise the unit
  is inferred from the skeleton's span (longest leaf-to-leaf path along the
  bones, which does not depend on the rest pose: Bandai's rest pose is not a
  standing figure), picking among m, cm, inch and mm the one that makes the
  span closest to a human's ~2.0 m (fingertip to toe through the spine).
  The CMU cgspeed files come out as centimetres (span ~2 m, hip ~0.9 m high,
  a ~1.6-1.7 m figure); read as inches they would be a 4 m giant.
* ``up_axis`` is "y" unless the rest pose is clearly longest along z.
* The frame rate is ``1 / Frame Time``, snapped to the nearest integer when
  within the printed precision (0.00833333 s -> 120 Hz).

Motion.metadata keys set here:
  ``name`` (file stem), ``frames_declared`` (the ``Frames:`` value),
  ``frame_time_s`` (as written), ``problems`` (list of str: recoverable
  oddities, e.g. more frame lines than declared), ``length_unit_inferred``
  (bool), ``length_unit_name`` ("m", "cm", "inch", "mm" or "given"),
  ``span_units`` (the skeleton span used for the inference, file units),
  ``up_axis_inferred`` (bool, always True for BVH).

Errors are ``MotionFormatError(path, message, line)`` naming the line.
"""

from __future__ import annotations

import io
import math
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import MotionFormatError
from .kinematics import decimation_step, rest_positions
from .motion import Motion, Skeleton
from .plausibility import MAX_JOINTS, MAX_NESTING, MAX_POSITION_M, check_channel_values, check_rate

__all__ = ["read_bvh", "write_bvh", "infer_length_unit", "skeleton_span", "euler_to_quat"]

_POS = {"xposition": "Xposition", "yposition": "Yposition", "zposition": "Zposition"}
_ROT = {"xrotation": "Xrotation", "yrotation": "Yrotation", "zrotation": "Zrotation"}
_AXIS = {"X": 0, "Y": 1, "Z": 2}

# Candidate units (name, metres per unit) and the span of a typical adult.
LENGTH_UNITS = (("m", 1.0), ("cm", 0.01), ("inch", 0.0254), ("mm", 0.001))
_HUMAN_SPAN_M = 2.0
_PLAUSIBLE_SPAN_M = (0.8, 3.6)


# --------------------------------------------------------------------------
# unit and up-axis inference (also used by other readers)


def skeleton_span(parents: np.ndarray, offsets: np.ndarray) -> float:
    """Longest path between two joints along the bones (tree diameter), in the
    offsets' units. Pose independent: only the bone lengths matter."""
    parents = np.asarray(parents)
    lengths = np.linalg.norm(np.asarray(offsets, dtype=float), axis=1)
    n = len(parents)
    down = np.zeros(n)  # longest path from j down to a leaf of its subtree
    best = 0.0
    for j in range(n - 1, 0, -1):  # children have larger indices than parents
        p = parents[j]
        through = down[j] + lengths[j]
        best = max(best, down[p] + through)
        down[p] = max(down[p], through)
    return float(max(best, down[0]))


def infer_length_unit(span_units: float) -> tuple[str, float]:
    """Pick (name, metres per unit) among m, cm, inch, mm making a skeleton of
    span ``span_units`` closest (in ratio) to a human span of ~2 m."""
    if not span_units > 0:
        return "m", 1.0
    return min(LENGTH_UNITS, key=lambda u: abs(math.log(span_units * u[1] / _HUMAN_SPAN_M)))


def infer_up_axis(rest_pos: np.ndarray) -> str:
    """ "z" when the rest pose is clearly (1.5x) longest along z, else "y"."""
    extent = np.ptp(rest_pos, axis=0)
    if extent[2] > 1.5 * max(extent[0], extent[1]):
        return "z"
    return "y"


# (span, up axis) per hierarchy (parents, offsets in file units): the same for every file of one rig.
_SPAN_UP: dict[tuple[bytes, bytes], tuple[float, str]] = {}
_SPAN_UP_MAX = 64


def _span_and_up(parents: np.ndarray, offsets: np.ndarray) -> tuple[float, str]:
    """``skeleton_span`` and ``infer_up_axis`` of the rest pose, cached per hierarchy."""
    key = (np.asarray(parents, dtype=np.int64).tobytes(), np.asarray(offsets, dtype=np.float64).tobytes())
    found = _SPAN_UP.get(key)
    if found is None:
        found = (skeleton_span(parents, offsets), infer_up_axis(rest_positions(parents, offsets)))
        if len(_SPAN_UP) >= _SPAN_UP_MAX:
            _SPAN_UP.clear()
        _SPAN_UP[key] = found
    return found


def _rate_from_frame_time(frame_time_s: float) -> float:
    rate = 1.0 / frame_time_s
    nearest = round(rate)
    # Frame times are printed with ~6 significant digits.
    if nearest > 0 and abs(rate - nearest) <= 1e-5 * rate:
        return float(nearest)
    return rate


def euler_to_quat(order: str, angles_deg: np.ndarray) -> np.ndarray:
    """Intrinsic Euler angles -> quaternions (x, y, z, w).

    ``order`` upper case, e.g. "ZXY": R = Rz(a0) Rx(a1) Ry(a2); ``angles_deg``
    (..., len(order)). Same as scipy ``Rotation.from_euler(order, ...)`` but
    several times faster on large batches (elementwise products only)."""
    angles_deg = np.asarray(angles_deg, dtype=np.float64)
    half = np.radians(angles_deg) * 0.5
    sin, cos = np.sin(half), np.cos(half)
    order = order.upper()
    if len(order) == 3 and len(set(order)) == 3:
        return _three_axis_quat(order, sin, cos)
    zero = np.zeros(angles_deg.shape[:-1])
    v = [zero, zero, zero]
    w = np.ones(angles_deg.shape[:-1])
    for k, axis in enumerate(order):
        # q <- q * (sin * e_b, cos): w' = w c - v_b s, v' = c v + s w e_b + s (v x e_b)
        b = _AXIS[axis]
        s, c = sin[..., k], cos[..., k]
        b1, b2 = (b + 1) % 3, (b + 2) % 3
        new_w = w * c - v[b] * s
        nv = [None, None, None]
        nv[b] = v[b] * c + w * s
        nv[b1] = v[b1] * c + v[b2] * s  # (v x e_b)[b1] = v[b2]
        nv[b2] = v[b2] * c - v[b1] * s  # (v x e_b)[b2] = -v[b1]
        v, w = nv, new_w
    return np.stack([v[0], v[1], v[2], w], axis=-1)


def _three_axis_quat(order: str, sin: np.ndarray, cos: np.ndarray) -> np.ndarray:
    """q_a * q_b * q_c in closed form for three distinct axes a, b, c (the
    usual BVH case): a handful of array operations, so one frame of a live
    stream converts fast too. ``sin``, ``cos`` (..., 3) of the half angles."""
    a, b, c = (_AXIS[x] for x in order)
    p = 1.0 if (b - a) % 3 == 1 else -1.0  # +1: (a, b, c) a cyclic permutation of (x, y, z)
    sa, sb, sc = np.moveaxis(sin, -1, 0).copy()  # contiguous planes: large batches stay fast
    ca, cb, cc = np.moveaxis(cos, -1, 0).copy()
    cbc, sbs, cbs, sbc = cb * cc, sb * sc, cb * sc, sb * cc
    q = [None, None, None, ca * cbc - p * sa * sbs]
    q[a] = sa * cbc + p * ca * sbs
    q[b] = ca * sbc - p * sa * cbs
    q[c] = ca * cbs + p * sa * sbc
    return np.stack(q, axis=-1)


# --------------------------------------------------------------------------
# reading


class _Tokens:
    """Hierarchy tokens with their line numbers."""

    def __init__(self, source: str, lines: list[str], first_line: int):
        self.source = source
        self.toks: list[str] = []
        self.line_of: list[int] = []
        for i, line in enumerate(lines):
            for t in line.replace("{", " { ").replace("}", " } ").split():
                self.toks.append(t)
                self.line_of.append(first_line + i)
        self.i = 0
        self.last_line = first_line + max(len(lines) - 1, 0)

    def peek(self) -> str | None:
        return self.toks[self.i] if self.i < len(self.toks) else None

    def line(self) -> int:
        return self.line_of[self.i] if self.i < len(self.toks) else self.last_line

    def next(self, what: str) -> str:
        if self.i >= len(self.toks):
            raise MotionFormatError(self.source, f"unexpected end of HIERARCHY, expected {what}", self.last_line)
        t = self.toks[self.i]
        self.i += 1
        return t

    def expect(self, word: str) -> None:
        line = self.line()
        t = self.next(repr(word))
        if t.upper() != word.upper():
            raise MotionFormatError(self.source, f"expected {word!r}, found {t!r}", line)

    def number(self, what: str) -> float:
        line = self.line()
        t = self.next(what)
        try:
            v = float(t)
        except ValueError:
            raise MotionFormatError(self.source, f"expected a number for {what}, found {t!r}", line) from None
        if not math.isfinite(v):
            raise MotionFormatError(self.source, f"{what} is not finite ({t!r})", line)
        return v

    def rest_of_line(self, line: int) -> list[str]:
        out = []
        while self.i < len(self.toks) and self.line_of[self.i] == line and self.toks[self.i] not in "{}":
            out.append(self.toks[self.i])
            self.i += 1
        return out


def _parse_hierarchy(tk: _Tokens):
    """Returns names, parents, offsets (file units), is_end, channels, problems."""
    names: list[str] = []
    parents: list[int] = []
    offsets: list[tuple[float, float, float]] = []
    is_end: list[bool] = []
    channels: list[tuple[str, ...]] = []
    problems: list[str] = []
    src = tk.source

    def unique(name: str) -> str:
        if name not in names:
            return name
        k = 2
        while f"{name}{k}" in names:
            k += 1
        return f"{name}{k}"

    def parse_joint(parent: int, kw_line: int, end_site: bool, depth: int = 0) -> None:
        if depth > MAX_NESTING or len(names) >= MAX_JOINTS:  # hostile files: no RecursionError, bounded size
            what = (
                f"joints nested more than {MAX_NESTING} deep"
                if depth > MAX_NESTING
                else f"more than {MAX_JOINTS} joints"
            )
            raise MotionFormatError(src, f"{what} (not a body)", kw_line)
        if end_site:
            base = f"{names[parent]}_end"
            name = base if base not in names else unique(base)
        else:
            words = tk.rest_of_line(kw_line)
            if not words:
                raise MotionFormatError(src, "joint without a name", kw_line)
            raw = " ".join(words)
            name = unique(raw)
            if name != raw:
                problems.append(f"line {kw_line}: duplicate joint name {raw!r} renamed {name!r}")
        j = len(names)
        names.append(name)
        parents.append(parent)
        offsets.append((0.0, 0.0, 0.0))
        is_end.append(end_site)
        channels.append(())
        tk.expect("{")
        have_offset = False
        while True:
            line = tk.line()
            if tk.peek() is None:
                raise MotionFormatError(
                    src, f"unbalanced braces: HIERARCHY ends before the '}}' closing joint {name!r}", tk.last_line
                )
            t = tk.next("'}'")
            u = t.upper()
            if u == "}":
                break
            if u == "OFFSET":
                offsets[j] = (tk.number("OFFSET x"), tk.number("OFFSET y"), tk.number("OFFSET z"))
                have_offset = True
            elif u == "CHANNELS":
                if end_site:
                    raise MotionFormatError(src, "End Site cannot have CHANNELS", line)
                n_line = tk.line()
                n = tk.number("the number of CHANNELS")
                if n != int(n) or n < 0:
                    raise MotionFormatError(src, f"CHANNELS count must be a whole number, found {n}", n_line)
                chans = []
                for _ in range(int(n)):
                    c_line = tk.line()
                    c = tk.next("a channel name")
                    canon = _POS.get(c.lower()) or _ROT.get(c.lower())
                    if canon is None:
                        raise MotionFormatError(
                            src, f"unknown channel {c!r} (CHANNELS {int(n)} announced {int(n)} names)", c_line
                        )
                    chans.append(canon)
                channels[j] = tuple(chans)
            elif u == "JOINT":
                if end_site:
                    raise MotionFormatError(src, "End Site cannot have children", line)
                parse_joint(j, line, False, depth + 1)
            elif u == "END":
                if end_site:
                    raise MotionFormatError(src, "End Site cannot have children", line)
                if (tk.peek() or "").upper() == "SITE":
                    tk.next("Site")
                parse_joint(j, line, True, depth + 1)
            elif u in ("ROOT", "MOTION", "HIERARCHY"):
                raise MotionFormatError(src, f"unbalanced braces: {t!r} inside joint {name!r}", line)
            else:
                raise MotionFormatError(src, f"unknown keyword {t!r} in joint {name!r}", line)
        if not have_offset:
            raise MotionFormatError(src, f"joint {name!r} has no OFFSET", kw_line)

    line = tk.line()
    t = tk.next("'HIERARCHY'")
    if t.upper() != "HIERARCHY":
        raise MotionFormatError(src, f"expected 'HIERARCHY', found {t!r}", line)
    line = tk.line()
    t = tk.next("'ROOT'")
    if t.upper() != "ROOT":
        raise MotionFormatError(src, f"expected 'ROOT', found {t!r}", line)
    parse_joint(-1, line, False)
    if tk.peek() is not None:
        line = tk.line()
        t = tk.peek()
        if t.upper() == "ROOT":
            raise MotionFormatError(src, "more than one ROOT is not supported", line)
        if t == "}":
            raise MotionFormatError(src, "unbalanced braces: extra '}'", line)
        raise MotionFormatError(src, f"unknown keyword {t!r} after the ROOT joint", line)
    return names, parents, np.array(offsets, dtype=float), is_end, channels, problems


# Parsed hierarchies per HIERARCHY text (the bytes before MOTION): every file of one rig repeats it.
_HIERARCHIES: dict[bytes, tuple] = {}
_HIERARCHIES_MAX = 64


def _hierarchy_of(src: str, head: bytes):
    """``_parse_hierarchy`` of the text ``head``, cached per text (errors, which
    name ``src``, are not cached); the caller gets its own lists and arrays."""
    parsed = _HIERARCHIES.get(head)
    if parsed is None:
        parsed = _parse_hierarchy(_Tokens(src, head.decode("latin-1").split("\n"), 1))
        if len(_HIERARCHIES) >= _HIERARCHIES_MAX:
            _HIERARCHIES.clear()
        _HIERARCHIES[head] = parsed
    names, parents, offsets, is_end, channels, problems = parsed
    return list(names), list(parents), offsets.copy(), list(is_end), list(channels), list(problems)


_MOTION_RE = re.compile(rb"^[ \t]*MOTION[ \t]*\r?$", re.MULTILINE | re.IGNORECASE)
_FRAMES_RE = re.compile(rb"\s*Frames\s*:?[ \t]*(\S*)[ \t]*\r?\n", re.IGNORECASE)
_FTIME_RE = re.compile(rb"\s*Frame\s*Time\s*:?[ \t]*(\S*)[ \t]*\r?(\n|\Z)", re.IGNORECASE)


def _line_no(raw: bytes, offset: int) -> int:
    return raw.count(b"\n", 0, offset) + 1


# The bytes of plain decimal frame data: digits, signs, points, exponents, blanks and line ends.
_PLAIN_FRAME_BYTES = b" \t\r\n0123456789+-.eE"


def _parse_frames(
    src: str, raw: bytes, start: int, n_channels: int, n_declared: int, problems: list[str]
) -> np.ndarray:
    """Parse the frame lines raw[start:] into an (F, C) array.

    Plain decimal data (``_PLAIN_FRAME_BYTES`` only, the frames of every
    writer we know) goes through numpy's C text reader in one pass: it splits
    on the same blanks and parses each token to the same correctly rounded
    double as ``float``, and it accepts the data only when every non-blank
    line has the same number of values, so a result of shape (F, C) with
    every value finite is what ``_parse_frames_checked`` returns, ~2x faster.
    Anything else (a bad line, a stray character, a count that differs,
    too few frames) goes to ``_parse_frames_checked``, which names the line."""
    data = raw[start:]
    if n_channels > 0 and data.strip() and not data.translate(None, _PLAIN_FRAME_BYTES):
        try:
            values = np.loadtxt(io.StringIO(data.decode("ascii")), dtype=np.float64, comments=None, ndmin=2)
        except ValueError:  # ragged lines, a malformed number, a lone CR: the checked path says which line
            values = None
        if (
            values is not None
            and values.shape[1] == n_channels
            and values.shape[0] >= n_declared
            and np.all(np.isfinite(values))
        ):
            if values.shape[0] > n_declared:
                problems.append(_extra_frames_problem(values.shape[0], n_declared))
            return values
    return _parse_frames_checked(src, raw, start, n_channels, n_declared, problems)


def _extra_frames_problem(n_found: int, n_declared: int) -> str:
    return f"{n_found} frame lines found but 'Frames: {n_declared}' declared; all {n_found} kept"


def _parse_frames_checked(
    src: str, raw: bytes, start: int, n_channels: int, n_declared: int, problems: list[str]
) -> np.ndarray:
    """Parse the frame lines raw[start:] into an (F, C) array, vectorized,
    checking every line and naming the first bad one.

    Token counts per line come from byte arithmetic (no Python loop per
    line); the values from one ``np.array(tokens, float)`` call."""
    first_line = _line_no(raw, start)
    data = raw[start:]
    u = np.frombuffer(data, dtype=np.uint8)
    if u.size == 0:
        counts = np.zeros(1, dtype=np.int64)
        tok_starts = np.zeros(0, dtype=np.int64)
    else:
        ws = u <= 32
        tok_starts = np.flatnonzero(~ws[1:] & ws[:-1]) + 1
        if not ws[0]:
            tok_starts = np.concatenate([[0], tok_starts])
        newlines = np.flatnonzero(u == 10)
        bounds = np.concatenate([[0], newlines + 1, [u.size]])
        counts = np.diff(np.searchsorted(tok_starts, bounds))
    nonblank = np.flatnonzero(counts > 0)
    bad = nonblank[counts[nonblank] != n_channels]
    if bad.size:
        k = int(bad[0])
        frame = int(np.searchsorted(nonblank, k))
        raise MotionFormatError(
            src,
            f"frame {frame + 1}: expected {n_channels} channel values, found {int(counts[k])}",
            first_line + k,
        )
    n_found = nonblank.size
    if n_found < n_declared:
        last = first_line + (int(nonblank[-1]) if n_found else 0)
        raise MotionFormatError(
            src, f"file ends after {n_found} frame lines but 'Frames: {n_declared}' was declared (truncated?)", last
        )
    if n_found > n_declared:
        problems.append(_extra_frames_problem(n_found, n_declared))
    text = data.decode("latin-1")
    tokens = text.split()
    if len(tokens) != n_found * n_channels:  # a control character splits differently
        raise MotionFormatError(src, "unexpected characters in the frame data", first_line)
    try:
        values = np.array(tokens, dtype=np.float64)
    except ValueError:
        values = None
    if values is None or not np.all(np.isfinite(values)):
        for i, t in enumerate(tokens):  # error path only: find the culprit
            try:
                ok = math.isfinite(float(t))
            except ValueError:
                ok = False
            if not ok:
                k = int(np.searchsorted(np.cumsum(counts), i, side="right"))
                frame = int(np.searchsorted(nonblank, k))
                raise MotionFormatError(
                    src, f"frame {frame + 1}, value {i % n_channels + 1}: not a finite number: {t!r}", first_line + k
                )
    return values.reshape(n_found, n_channels)


def read_bvh(path: str | Path, length_unit_m: float | None = None) -> Motion:
    """Read a BVH file.

    Parameters
    ----------
    path : the .bvh file
    length_unit_m : metres per file length unit; None infers it (see module doc)

    Returns
    -------
    Motion with local_rotations (F, J, 4), local_positions_m (F, J, 3) in m,
    rate_hz from Frame Time, source_format "bvh".
    """
    return _read_bvh(path, length_unit_m, None)[0]


def read_bvh_at_rate(path: str | Path, rate_hz: float) -> tuple[Motion, int, float, bool]:
    """``read_bvh(path)`` decimated to ``rate_hz`` when the file's rate is an
    integer multiple n of it (``kinematics.decimation_step``): the motion
    ``read_bvh(path).frames(0, None, n)`` would give, to the bit (every
    conversion is per frame), but only the kept frames' Euler angles become
    quaternions (a 120 Hz file converts a quarter of its frames). Otherwise
    (n None) the whole motion, as ``read_bvh``.

    Returns (motion, F and rate_hz of the file, whether the local positions of
    every frame, kept or not, are within ``plausibility.MAX_POSITION_M``:
    what ``check_motion`` checks of the full motion's positions). The kept
    motion's rate is the file's / n (``kinematics.resample`` then sets it to
    ``rate_hz`` exactly). Errors are ``read_bvh``'s.
    """
    return _read_bvh(path, None, rate_hz)


def _read_bvh(path: str | Path, length_unit_m: float | None, rate_hz: float | None) -> tuple[Motion, int, float, bool]:
    path = Path(path)
    src = str(path)
    raw = path.read_bytes()
    if not raw.strip():
        raise MotionFormatError(src, "empty file", 1)
    m = _MOTION_RE.search(raw)
    if m is None:
        if raw.lstrip()[:9].upper() != b"HIERARCHY":
            line = _line_no(raw, len(raw) - len(raw.lstrip()))
            raise MotionFormatError(src, "not a BVH file: it does not start with 'HIERARCHY'", line)
        raise MotionFormatError(src, "no 'MOTION' section (truncated file?)", _line_no(raw, len(raw)))
    names, parents, offsets, is_end, channels, problems = _hierarchy_of(src, raw[: m.start()])

    pos = m.end()
    fm = _FRAMES_RE.match(raw, pos)
    if fm is None:
        raise MotionFormatError(src, "expected 'Frames: <count>' after MOTION", _line_no(raw, pos) + 1)
    try:
        n_declared = int(fm.group(1))
        if n_declared < 0:
            raise ValueError
    except ValueError:
        raise MotionFormatError(
            src,
            f"Frames count must be a whole number, found {fm.group(1).decode('latin-1')!r}",
            _line_no(raw, fm.end() - 1),
        ) from None
    tm = _FTIME_RE.match(raw, fm.end())
    if tm is None:
        raise MotionFormatError(src, "expected 'Frame Time: <seconds>' after Frames", _line_no(raw, fm.end()) + 1)
    ft_line = _line_no(raw, max(tm.end() - 1, tm.start()))
    try:
        frame_time_s = float(tm.group(1))
    except ValueError:
        frame_time_s = float("nan")
    if not (frame_time_s > 0 and math.isfinite(frame_time_s)):
        raise MotionFormatError(
            src, f"Frame Time must be a positive number of seconds, found {tm.group(1).decode('latin-1')!r}", ft_line
        )
    check_rate(src, 1.0 / frame_time_s, ft_line)
    n_channels = sum(len(c) for c in channels)
    values = _parse_frames(src, raw, tm.end(), n_channels, n_declared, problems)
    check_channel_values(src, values)
    if values.shape[0] == 0:
        raise MotionFormatError(src, "the file has no frames", ft_line)
    n_read = values.shape[0]

    # Units.
    span, up = _span_and_up(np.array(parents), offsets)
    if length_unit_m is None:
        unit_name, unit = infer_length_unit(span)
        inferred = True
        lo, hi = _PLAUSIBLE_SPAN_M
        if not lo <= span * unit <= hi:
            problems.append(
                f"length unit guessed as {unit_name} but the skeleton span is then {span * unit:.2f} m, "
                "not a plausible human; pass length_unit_m"
            )
    else:
        if not (length_unit_m > 0 and math.isfinite(length_unit_m)):
            raise ValueError(f"length_unit_m must be positive, got {length_unit_m}")
        unit_name, unit, inferred = "given", float(length_unit_m), False

    plan = channel_plan(channels)
    file_rate_hz = _rate_from_frame_time(frame_time_s)
    step = 1 if rate_hz is None else (decimation_step(file_rate_hz, rate_hz) or 1)
    positions = _plan_positions(values, plan, offsets * unit, unit)
    positions_ok = rate_hz is None or bool(np.all(np.abs(positions) <= MAX_POSITION_M))
    if step > 1:  # the kept frames only: frames(0, None, step) copies them the same way
        values, positions = values[::step], positions[::step].copy()
    skeleton = Skeleton(
        names=tuple(names),
        parents=np.array(parents),
        offsets_m=offsets * unit,
        is_end_site=np.array(is_end),
        channels=tuple(channels),
    )
    metadata = {
        "name": path.stem,
        "frames_declared": n_declared,
        "frame_time_s": frame_time_s,
        "problems": problems,
        "length_unit_inferred": inferred,
        "length_unit_name": unit_name,
        "span_units": span,
        "up_axis_inferred": True,
    }
    motion = Motion(
        skeleton=skeleton,
        local_rotations=_plan_rotations(values, plan),
        local_positions_m=positions,
        rate_hz=file_rate_hz / step if step > 1 else file_rate_hz,
        up_axis=up,
        length_unit_m=unit,
        source_path=src,
        source_format="bvh",
        metadata=metadata,
    )
    return motion, n_read, file_rate_hz, positions_ok


@dataclass(frozen=True)
class ChannelPlan:
    """Where each channel goes, worked out once per channel layout (a file's
    or a stream's hello) so that decoding frames is array indexing only.

    position_cols, position_joints, position_axes : (n,) int, value column ->
        (joint, axis) of the local position
    rotation_groups : per Euler order, (joints (k,), value columns (k, len(order)))
    """

    n_joints: int
    position_cols: np.ndarray
    position_joints: np.ndarray
    position_axes: np.ndarray
    rotation_groups: tuple[tuple[str, np.ndarray, np.ndarray], ...]


def channel_plan(channels: list[tuple[str, ...]]) -> ChannelPlan:
    """Canonical channel names per joint ("Xposition", "Zrotation", ...) ->
    a ``ChannelPlan``; joints are grouped by rotation order so that the
    conversion runs once per order."""
    pos_cols, pos_joints, pos_axes = [], [], []
    groups: dict[str, list[tuple[int, list[int]]]] = {}
    col = 0
    for j, chans in enumerate(channels):
        rot_cols = []
        order = ""
        for c in chans:
            if c.endswith("position"):
                pos_cols.append(col)
                pos_joints.append(j)
                pos_axes.append(_AXIS[c[0]])
            else:
                rot_cols.append(col)
                order += c[0]
            col += 1
        if order:
            groups.setdefault(order, []).append((j, rot_cols))
    rot = tuple(
        (order, np.array([j for j, _ in m], dtype=np.int64), np.array([c for _, c in m], dtype=np.int64))
        for order, m in groups.items()
    )
    cols, joints, axes = (np.array(v, dtype=np.int64) for v in (pos_cols, pos_joints, pos_axes))
    return ChannelPlan(len(channels), cols, joints, axes, rot)


def apply_channel_plan(
    values: np.ndarray, plan: ChannelPlan, offsets_m: np.ndarray, unit_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Channel values (F, C) -> local rotations (F, J, 4) quaternions (x, y, z, w),
    positions (F, J, 3) m (the offsets where a joint has no position channel)."""
    return _plan_rotations(values, plan), _plan_positions(values, plan, offsets_m, unit_m)


def _plan_rotations(values: np.ndarray, plan: ChannelPlan) -> np.ndarray:
    """Local rotations (F, J, 4) of channel values (F, C); frame by frame, so
    converting some rows gives those rows of converting all."""
    rotations = np.zeros((values.shape[0], plan.n_joints, 4))
    rotations[..., 3] = 1.0
    for order, joints, cols in plan.rotation_groups:
        rotations[:, joints] = euler_to_quat(order, values[:, cols])  # (F, k, len(order))
    return rotations


def _plan_positions(values: np.ndarray, plan: ChannelPlan, offsets_m: np.ndarray, unit_m: float) -> np.ndarray:
    """Local positions (F, J, 3) m of channel values (F, C)."""
    positions = np.broadcast_to(offsets_m, (values.shape[0], plan.n_joints, 3)).copy()
    positions[:, plan.position_joints, plan.position_axes] = values[:, plan.position_cols] * unit_m
    return positions


# --------------------------------------------------------------------------
# writing

_GENERIC_ROOT = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
_GENERIC_JOINT = ("Zrotation", "Xrotation", "Yrotation")
_GENERIC_POS = ("Xposition", "Yposition", "Zposition")


def _complete_order(axes: str) -> str:
    """A 3-axis order starting with ``axes`` ("X" -> "XZY")."""
    return axes + "".join(a for a in "ZXY" if a not in axes)[: 3 - len(axes)]


def _as_euler(q: np.ndarray, order: str) -> np.ndarray:
    """Quaternions (F, 4) -> intrinsic Euler angles (F, 3) in degrees."""
    from scipy.spatial.transform import Rotation  # the writer's only: reading (a build's workers) never loads scipy

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # gimbal lock: still the same rotation
        return Rotation.from_quat(q).as_euler(order, degrees=True)


def _writer_layout(motion: Motion) -> list[tuple[str, ...]]:
    """Channel layout per joint: the source's for BVH (extended where it
    cannot represent the data), generic otherwise."""
    sk = motion.skeleton
    lp = motion.local_positions_m
    scale = max(float(np.abs(lp).max(initial=0.0)), 1.0)
    varies = np.any(np.abs(lp - lp[:1]) > 1e-12 * scale, axis=0)  # (J, 3)
    differs = np.any(np.abs(lp - sk.offsets_m) > 1e-12 * scale, axis=0)
    need_pos = varies | differs
    rot = motion.local_rotations
    not_identity = np.any(np.abs(rot[..., :3]) > 1e-12, axis=(0, 2))
    layout = []
    from_bvh = motion.source_format == "bvh"
    for j in range(sk.n_joints):
        if sk.is_end_site[j]:
            if need_pos[j].any() or not_identity[j]:
                raise ValueError(f"end site {sk.names[j]!r} moves relative to its parent; BVH cannot write that")
            layout.append(())
            continue
        chans = list(sk.channels[j]) if from_bvh else []
        if not from_bvh:
            chans = list(_GENERIC_ROOT) if j == 0 else list(_GENERIC_JOINT)
            if j != 0 and need_pos[j].any():
                chans = list(_GENERIC_POS) + chans
        else:
            have_pos = {c[0] for c in chans if c.endswith("position")}
            missing_pos = [a for a, k in zip("XYZ", range(3)) if need_pos[j, k] and a not in have_pos]
            chans = [f"{a}position" for a in missing_pos] + chans
            rot_axes = [c[0] for c in chans if c.endswith("rotation")]
            if len(rot_axes) > 3 or any(a == b for a, b in zip(rot_axes, rot_axes[1:])):
                raise ValueError(f"joint {sk.names[j]!r}: cannot write rotation channels {rot_axes}")
            if len(rot_axes) < 3 and (rot_axes or not_identity[j]):
                # keep a 1- or 2-axis layout only if the rotations really are about those axes
                full = _complete_order("".join(rot_axes))
                if (
                    not rot_axes
                    or np.abs(_as_euler(motion.local_rotations[:, j], full)[:, len(rot_axes) :]).max() > 1e-9
                ):
                    chans = chans + [f"{a}rotation" for a in full[len(rot_axes) :]]
        layout.append(tuple(chans))
    return layout


def write_bvh(motion: Motion, path: str | Path, precision: int = 6) -> None:
    """Write ``motion`` as a BVH file, lengths in the motion's own unit
    (``length_unit_m``), angles in degrees, ``precision`` decimals.

    The channel layout is the source's when the motion came from a BVH, else
    6 channels on the root (``Xposition Yposition Zposition Zrotation
    Xrotation Yrotation``), 3 rotation channels (Z X Y) per joint and
    position channels on joints whose local position is not constant."""
    path = Path(path)
    sk = motion.skeleton
    unit = motion.length_unit_m
    layout = _writer_layout(motion)
    children: list[list[int]] = [[] for _ in range(sk.n_joints)]
    for j in range(1, sk.n_joints):
        children[sk.parents[j]].append(j)
    fmt_num = f"{{:.{precision}f}}"
    lines = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        ind = "\t" * depth
        off = " ".join(fmt_num.format(v) for v in sk.offsets_m[j] / unit)
        if sk.is_end_site[j]:
            lines.extend([f"{ind}End Site", f"{ind}{{", f"{ind}\tOFFSET {off}", f"{ind}}}"])
            return
        kw = "ROOT" if j == 0 else "JOINT"
        lines.extend([f"{ind}{kw} {sk.names[j]}", f"{ind}{{", f"{ind}\tOFFSET {off}"])
        if layout[j]:
            lines.append(f"{ind}\tCHANNELS {len(layout[j])} {' '.join(layout[j])}")
        for c in children[j]:
            emit(c, depth + 1)
        lines.append(f"{ind}}}")

    emit(0, 0)
    columns = []
    n_frames = motion.n_frames
    for j, chans in enumerate(layout):
        order = "".join(c[0] for c in chans if c.endswith("rotation"))
        if order:
            angles = _as_euler(motion.local_rotations[:, j], order if len(order) == 3 else _complete_order(order))
        k = 0
        for c in chans:
            if c.endswith("position"):
                columns.append(motion.local_positions_m[:, j, _AXIS[c[0]]] / unit)
            else:
                columns.append(angles[:, k])
                k += 1
    lines.append("MOTION")
    lines.append(f"Frames: {n_frames}")
    lines.append(f"Frame Time: {1.0 / motion.rate_hz:.8f}")
    values = np.stack(columns, axis=1) if columns else np.zeros((n_frames, 0))
    values[np.abs(values) < 0.5 * 10.0**-precision] = 0.0  # no "-0.000000"
    with open(path, "w", encoding="latin-1", newline="\n") as fh:
        fh.write("\n".join(lines) + "\n")
        np.savetxt(fh, values, fmt=f"%.{precision}f", delimiter=" ")
