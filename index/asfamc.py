"""Acclaim ASF (skeleton) / AMC (motion) reading: CMU, HDM05 and the like.

``read_asf(path, length_unit_m=None) -> (Skeleton, AsfInfo)``,
``read_amc(path, asf_path=None, rate_hz=None, length_unit_m=None) -> Motion``,
``find_asf(amc_path) -> Path``.

Joint representation (what landmarks and dynamics see):

* joint 0 is ``root``; then one joint per ASF bone, named after the bone and
  located at the bone's PROXIMAL end, where its rotation acts: HDM05/CMU
  ``lfemur`` is the hip, ``ltibia`` the knee, ``lfoot`` the ankle, ``ltoes``
  the toe base, ``lhumerus`` the shoulder, ``lradius`` the elbow, ``lwrist``
  the wrist, ``head`` the base of the head. ``lhipjoint``/``lowerback``
  (children of the root) sit at the root.
* the distal tip of every leaf bone is an end site ``<bone>_end``
  (``head_end`` is the top of the head, ``ltoes_end`` the toe tip).
* joint frames are aligned with the world axes in the rest pose (all dofs
  zero), so the rest offsets are ASF ``direction * length`` of the parent
  bone, like a BVH whose rest pose is the ASF pose.

ASF math (column vectors). Bone b has axis frame ``C_b`` (``axis`` angles,
the k-th angle about the k-th letter of the axis order, applied in that
order about fixed axes: ``axis a b c XYZ`` -> ``Rz(c) Ry(b) Rx(a)``) and
motion ``M_b`` (its rotation dofs, in dof order, same fixed-axes
convention). Its world rotation is ``G_b = G_parent C_b M_b C_b^-1`` and its
end ``end_b = start_b + G_b (length_b * direction_b)``; the root has
``G_root = C_root M_root C_root^-1`` with ``C_root`` from ``orientation`` in
the ``axis`` order and ``M_root`` from the rotations in ``order``. Hence
``local_rotations[b] = C_b M_b C_b^-1``. Translation dofs ``tx ty tz`` move
the bone's start by ``G_parent C_b t`` (in ASF length units), the ``l`` dof
adds to the bone length; root ``TX TY TZ`` replace the ASF ``position``.

Units: ``:units length L`` means one unit is 1/L inch, so
``length_unit_m = 0.0254 / L`` (HDM05/CMU: L = 0.45). Angles in the ASF follow
``:units angle``; in the AMC ``:DEGREES``/``:RADIANS`` (default: the ASF's).
Both are y up. AMC has no frame rate: ``rate_hz`` argument, else the
``_<rate>`` suffix of an HDM05 name, else 120 Hz.

Bones absent from some AMC frames hold their last value (zero before they
first appear); this is listed in metadata["problems"]. Bones with dofs that
never appear stay at zero (rest), also listed.

``Skeleton.channels`` is a BVH layout (BVH semantics, what write_bvh writes)
that can carry the motion: root ``Xposition Yposition Zposition Zrotation
Xrotation Yrotation``, ``Zrotation Xrotation Yrotation`` on bones with
rotation dofs (their local rotation ``C M C^-1`` is a general rotation even
for a 1-dof knee), position channels on joints that translate, nothing on
dof-less bones (``lhipjoint``). The ASF dofs themselves are in
``AsfInfo.bones[name].dof``.

Motion.metadata keys set here: ``name`` (file stem), ``label`` (HDM05 class),
``actor`` (HDM05 actor, or the CMU subject), ``take``, ``problems`` (list of
str), ``length_unit_inferred`` (False: the ASF states it), ``asf_path``,
``fully_specified`` (bool), ``angle_unit`` ("deg"/"rad" of the AMC).

Files are read as bytes and decoded Latin-1 (HDM05 has a Latin-1 byte in the
first comment line), CRLF or LF. Errors: ``MotionFormatError(path, msg, line)``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import MotionFormatError, SkeletonNotFoundError
from .motion import Motion, Skeleton

__all__ = ["AsfBone", "AsfInfo", "SkeletonNotFoundError", "read_asf", "read_amc", "find_asf", "parse_hdm05_name"]

_DOFS = ("rx", "ry", "rz", "tx", "ty", "tz", "l")
_BVH_POS = ("Xposition", "Yposition", "Zposition")
_BVH_ROT = ("Zrotation", "Xrotation", "Yrotation")


def _bvh_layout(dof: tuple[str, ...], moves: bool) -> tuple[str, ...]:
    """BVH channels able to carry a joint with these ASF dofs (BVH semantics:
    the local rotation C M C^-1 is a general rotation, so 3 channels)."""
    out: tuple[str, ...] = ()
    if moves:
        out += _BVH_POS
    if any(d.startswith("r") for d in dof):
        out += _BVH_ROT
    return out


_DEFAULT_RATE_HZ = 120.0


@dataclass
class AsfBone:
    """One ASF bone as written in the file (lengths in ASF units, angles in
    the ASF angle unit, converted to degrees in ``axis_deg``)."""

    name: str
    direction: np.ndarray  # (3,) unit vector, world axes at rest
    length: float
    axis_deg: np.ndarray  # (3,) angles paired with axis_order letters
    axis_order: str  # e.g. "XYZ"
    dof: tuple[str, ...]  # lower case: rx ry rz tx ty tz l
    limits: list[tuple[float, float]] = field(default_factory=list)
    line: int = 0


@dataclass
class AsfInfo:
    """What the ASF says beyond the Skeleton."""

    path: str
    name: str
    length_unit_m: float
    angle_unit: str  # "deg" or "rad"
    mass_unit: float
    root_order: tuple[str, ...]  # e.g. ("tx","ty","tz","rx","ry","rz")
    root_axis_order: str
    root_position: np.ndarray  # (3,) ASF units
    root_orientation_deg: np.ndarray  # (3,)
    bones: dict[str, AsfBone]
    children: dict[str, list[str]]  # hierarchy, "root" included
    joint_bone: tuple[str, ...]  # per Skeleton joint: its bone ("root" for 0, "" for end sites)
    problems: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------
# small helpers


def _lines(path: Path) -> list[str]:
    raw = path.read_bytes()
    return raw.decode("latin-1").replace("\r\n", "\n").replace("\r", "\n").split("\n")


def _floats(src: str, words: list[str], line: int, what: str, n: int | None = None) -> list[float]:
    if n is not None and len(words) != n:
        raise MotionFormatError(src, f"{what}: expected {n} numbers, found {len(words)}", line)
    out = []
    for w in words:
        try:
            v = float(w)
        except ValueError:
            raise MotionFormatError(src, f"{what}: not a number: {w!r}", line) from None
        if not math.isfinite(v):
            raise MotionFormatError(src, f"{what}: not finite: {w!r}", line)
        out.append(v)
    return out


def _axis_rotation(angles_deg: np.ndarray, order: str) -> Rotation:
    """Fixed-axes rotation, first letter applied first (ASF convention)."""
    return Rotation.from_euler(order.lower(), angles_deg, degrees=True)


# --------------------------------------------------------------------------
# ASF


_KNOWN_SECTIONS = {":version", ":name", ":units", ":documentation", ":root", ":bonedata", ":hierarchy", ":skin"}
_FREE_TEXT_SECTIONS = (":version", ":name", ":documentation", ":skin")


class _AsfParser:
    """The ASF text, line by line: one small parser per section
    (``_units``, ``_root``, ``_bonedata``, ``_hierarchy``), the state they
    fill in attributes, ``finish`` for what must hold at the end of the file."""

    def __init__(self, src: str, name: str):
        self.src = src
        self.name = name
        self.units = {"length": 1.0, "angle": "deg", "mass": 1.0}
        self.angle_scale = 1.0  # ASF angle unit -> degrees
        self.root = {
            "order": ("tx", "ty", "tz", "rx", "ry", "rz"),
            "axis": "XYZ",
            "position": [0.0] * 3,
            "orientation": [0.0] * 3,
        }
        self.bones: dict[str, AsfBone] = {}
        self.hierarchy: dict[str, list[str]] = {}
        self.hier_line: dict[str, int] = {}
        self.seen_sections: set[str] = set()
        self.section: str | None = None
        self.bone: dict | None = None  # the open begin/end bone block
        self.in_hier = False
        self.last_key: str | None = None
        self._parsers = {
            ":units": self._units,
            ":root": self._root,
            ":bonedata": self._bonedata,
            ":hierarchy": self._hierarchy,
        }

    def error(self, message: str, line: int | None) -> MotionFormatError:
        return MotionFormatError(self.src, message, line)

    def feed(self, ln: int, text: str) -> None:
        """One line of the file (1-based number ``ln``)."""
        s = text.split("#", 1)[0].strip()
        if not s:
            return
        words = s.split()
        key = words[0].lower()
        if key.startswith(":"):
            self._start_section(key, words, ln)
        elif self.section in self._parsers:
            self._parsers[self.section](key, words, s, ln)
        elif self.section not in _FREE_TEXT_SECTIONS:
            raise self.error(f"unexpected {words[0]!r} before any ':' section", ln)

    def _start_section(self, key: str, words: list[str], ln: int) -> None:
        if self.bone is not None:
            raise self.error(f"bone starting at line {self.bone['line']} has no 'end'", ln)
        if self.in_hier:
            raise self.error("':hierarchy' block has no 'end'", ln)
        if key not in _KNOWN_SECTIONS:
            raise self.error(f"unknown keyword {words[0]!r} (sections: {', '.join(sorted(_KNOWN_SECTIONS))})", ln)
        self.section = key
        self.seen_sections.add(key)
        if key == ":name" and len(words) > 1:
            self.name = " ".join(words[1:])

    def _units(self, key: str, words: list[str], s: str, ln: int) -> None:
        if key == "length":
            v = _floats(self.src, words[1:], ln, "units length", 1)[0]
            if v <= 0:
                raise self.error(f"units length must be positive, found {v}", ln)
            self.units["length"] = v
        elif key == "mass":
            self.units["mass"] = _floats(self.src, words[1:], ln, "units mass", 1)[0]
        elif key == "angle":
            a = words[1].lower() if len(words) > 1 else ""
            if a not in ("deg", "rad"):
                raise self.error(f"units angle must be deg or rad, found {' '.join(words[1:])!r}", ln)
            self.units["angle"] = a
            self.angle_scale = 1.0 if a == "deg" else 180.0 / math.pi
        else:
            raise self.error(f"unknown keyword {words[0]!r} in :units", ln)

    def _root(self, key: str, words: list[str], s: str, ln: int) -> None:
        if key == "order":
            order = tuple(w.lower() for w in words[1:])
            bad = [w for w in order if w not in _DOFS[:6]]
            if bad or len(set(order)) != len(order):
                raise self.error(f"root order must list TX TY TZ RX RY RZ, found {' '.join(words[1:])!r}", ln)
            self.root["order"] = order
        elif key == "axis":
            if len(words) != 2 or sorted(words[1].upper()) != ["X", "Y", "Z"]:
                raise self.error(f"root axis must be an order like XYZ, found {' '.join(words[1:])!r}", ln)
            self.root["axis"] = words[1].upper()
        elif key == "position":
            self.root["position"] = _floats(self.src, words[1:], ln, "root position", 3)
        elif key == "orientation":
            angles = _floats(self.src, words[1:], ln, "root orientation", 3)
            self.root["orientation"] = [v * self.angle_scale for v in angles]
        else:
            raise self.error(f"unknown keyword {words[0]!r} in :root", ln)

    def _bonedata(self, key: str, words: list[str], s: str, ln: int) -> None:
        if key == "begin":
            if self.bone is not None:
                raise self.error(f"'begin' inside the bone starting at line {self.bone['line']}", ln)
            self.bone = {"line": ln}
            self.last_key = None
        elif key == "end":
            if self.bone is None:
                raise self.error("'end' without 'begin'", ln)
            self._finish_bone(ln)
        elif self.bone is None:
            raise self.error(f"{words[0]!r} outside a begin/end bone block", ln)
        else:
            self.last_key = self._bone_field(self.bone, key, words, s, ln)

    def _bone_field(self, bone: dict, key: str, words: list[str], s: str, ln: int) -> str:
        """One line inside a begin/end block; returns the key it continues
        (``limits`` spans several lines)."""
        src = self.src
        if key == "id":
            pass
        elif key == "name":
            if len(words) != 2:
                raise self.error("bone name must be one word", ln)
            bone["name"] = words[1]
        elif key == "direction":
            bone["direction"] = _floats(src, words[1:], ln, "direction", 3)
            bone["direction_line"] = ln
        elif key == "length":
            v = _floats(src, words[1:], ln, "length", 1)[0]
            if v < 0:
                raise self.error(f"bone length must not be negative, found {v}", ln)
            bone["length"] = v
        elif key == "axis":
            if len(words) != 5 or sorted(words[4].upper()) != ["X", "Y", "Z"]:
                raise self.error(f"axis must be three angles and an order like XYZ, found {' '.join(words[1:])!r}", ln)
            bone["axis"] = (_floats(src, words[1:4], ln, "axis", 3), words[4].upper())
        elif key == "dof":
            dof = tuple(w.lower() for w in words[1:])
            bad = [w for w in dof if w not in _DOFS]
            if bad or len(set(dof)) != len(dof):
                raise self.error(
                    f"unknown or repeated dof {' '.join(bad) or ' '.join(words[1:])!r} (rx ry rz tx ty tz l)", ln
                )
            bone["dof"] = dof
        elif key == "limits" or (key.startswith("(") and self.last_key == "limits"):
            if key == "limits":
                bone["limits"] = []
                bone["limits_line"] = ln
            bone["limits"].extend(self._limit_pairs(s[len("limits") :] if key == "limits" else s, ln))
            return "limits"
        elif key in ("bodymass", "cofmass"):
            _floats(src, words[1:], ln, key, 1)
        else:
            raise self.error(f"unknown keyword {words[0]!r} in bone block", ln)
        return key

    def _limit_pairs(self, text: str, ln: int) -> list[tuple[float, float]]:
        """``(min max)`` pairs of one limits line."""
        out = []
        for pair in re.findall(r"\(([^)]*)\)", text):
            vals = []
            for w in pair.replace(",", " ").split():
                try:
                    vals.append(float(w))
                except ValueError:
                    raise self.error(f"limits: not a number: {w!r}", ln) from None
            if len(vals) != 2:
                raise self.error(f"limits: expected (min max), found ({pair})", ln)
            out.append((vals[0], vals[1]))
        return out

    def _finish_bone(self, line: int) -> None:
        """Close the open bone block: check it and add it to ``bones``."""
        b = self.bone
        self.bone = None
        for key in ("name", "direction", "length"):
            if key not in b:
                raise self.error(f"bone starting at line {b['line']} has no {key!r}", line)
        dof = b.get("dof", ())
        limits = b.get("limits", [])
        if limits and len(limits) != len(dof):
            raise self.error(f"bone {b['name']!r}: {len(dof)} dof but {len(limits)} limits", b.get("limits_line", line))
        d = np.array(b["direction"])
        norm = np.linalg.norm(d)
        if norm == 0 and b["length"] != 0:
            raise self.error(f"bone {b['name']!r} has a zero direction", b.get("direction_line", line))
        if b["name"] in self.bones or b["name"] == "root":
            raise self.error(f"bone name {b['name']!r} defined twice", b["line"])
        axis_angles, axis_order = b.get("axis", ([0.0, 0.0, 0.0], "XYZ"))
        self.bones[b["name"]] = AsfBone(
            name=b["name"],
            direction=d / norm if norm > 0 else d,
            length=b["length"],
            axis_deg=np.array(axis_angles) * self.angle_scale,
            axis_order=axis_order,
            dof=tuple(dof),
            limits=limits,
            line=b["line"],
        )

    def _hierarchy(self, key: str, words: list[str], s: str, ln: int) -> None:
        if key == "begin":
            self.in_hier = True
        elif key == "end":
            self.in_hier = False
        elif self.in_hier:
            self.hierarchy.setdefault(words[0], []).extend(words[1:])
            for n in words:
                self.hier_line.setdefault(n, ln)
            for c in words[1:]:
                self.hierarchy.setdefault(c, [])
        else:
            raise self.error(f"{words[0]!r} outside the hierarchy begin/end", ln)

    def finish(self, last: int) -> None:
        """End of file (line ``last``): no open block, every needed section there,
        every bone the hierarchy names defined."""
        if self.bone is not None:
            raise self.error(f"file ends inside the bone starting at line {self.bone['line']} (truncated?)", last)
        if self.in_hier:
            raise self.error("file ends inside ':hierarchy' (truncated?)", last)
        for needed in (":root", ":bonedata", ":hierarchy"):
            if needed not in self.seen_sections:
                raise self.error(f"no '{needed}' section (truncated?)", last)
        for parent, kids in self.hierarchy.items():
            for n in [parent] + kids:
                if n != "root" and n not in self.bones:
                    raise self.error(
                        f"hierarchy names bone {n!r}, which :bonedata does not define", self.hier_line.get(n)
                    )


def _joint_layout(asf: _AsfParser) -> tuple[list, list, list, list, list, list, list[str]]:
    """Joints depth first from the root, end sites right after their leaf:
    names, parents, offsets (ASF units), is_end, channels, joint_bone, problems."""
    bones, root = asf.bones, asf.root
    names, parents, offsets, is_end, channels, joint_bone = [], [], [], [], [], []
    placed: set[str] = set()
    stack: list[tuple[str, int]] = [("root", -1)]
    while stack:
        bname, parent = stack.pop()
        if bname in placed:
            raise asf.error(f"bone {bname!r} appears twice in the hierarchy (cycle?)", asf.hier_line.get(bname))
        placed.add(bname)
        j = len(names)
        names.append(bname)
        parents.append(parent)
        is_end.append(False)
        joint_bone.append(bname)
        if bname == "root":
            offsets.append(np.array(root["position"], dtype=float))
            channels.append(_bvh_layout(root["order"], any(d.startswith("t") for d in root["order"])))
        else:
            pbone = joint_bone[parent]
            offsets.append(np.zeros(3) if pbone == "root" else bones[pbone].direction * bones[pbone].length)
            moves = any(d.startswith("t") for d in bones[bname].dof) or (pbone != "root" and "l" in bones[pbone].dof)
            channels.append(_bvh_layout(bones[bname].dof, moves))
        kids = asf.hierarchy.get(bname, [])
        if not kids and bname != "root":
            names.append(f"{bname}_end")
            parents.append(j)
            is_end.append(True)
            joint_bone.append("")
            offsets.append(bones[bname].direction * bones[bname].length)
            channels.append(())
        for c in reversed(kids):
            stack.append((c, j))
    problems: list[str] = []
    unused = [b for b in bones if b not in placed]
    if unused:
        problems.append(f"bones not in the hierarchy, ignored: {', '.join(unused)}")
    return names, parents, offsets, is_end, channels, joint_bone, problems


def read_asf(path: str | Path, length_unit_m: float | None = None) -> tuple[Skeleton, AsfInfo]:
    """Parse an ASF skeleton.

    Returns the Skeleton (joint 0 ``root``, one joint per bone at its
    proximal end, ``<bone>_end`` end sites at leaf tips; offsets in metres)
    and an AsfInfo with what the AMC reader needs. ``length_unit_m``
    overrides the ``:units length`` conversion."""
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise FileNotFoundError(f"ASF skeleton {src} not found")
    lines = _lines(path)
    if not any(l.strip() and not l.lstrip().startswith("#") for l in lines):
        raise MotionFormatError(src, "empty file", 1)
    asf = _AsfParser(src, path.stem)
    for ln, text in enumerate(lines, 1):
        asf.feed(ln, text)
    asf.finish(len(lines))
    names, parents, offsets, is_end, channels, joint_bone, problems = _joint_layout(asf)
    if length_unit_m is None:
        unit = 0.0254 / asf.units["length"]
    else:
        if not (length_unit_m > 0 and math.isfinite(length_unit_m)):
            raise ValueError(f"length_unit_m must be positive, got {length_unit_m}")
        unit = float(length_unit_m)
    skeleton = Skeleton(
        names=tuple(names),
        parents=np.array(parents),
        offsets_m=np.array(offsets) * unit,
        is_end_site=np.array(is_end),
        channels=tuple(channels),
    )
    info = AsfInfo(
        path=src,
        name=asf.name,
        length_unit_m=unit,
        angle_unit=asf.units["angle"],
        mass_unit=asf.units["mass"],
        root_order=tuple(asf.root["order"]),
        root_axis_order=asf.root["axis"],
        root_position=np.array(asf.root["position"], dtype=float),
        root_orientation_deg=np.array(asf.root["orientation"], dtype=float),
        bones=asf.bones,
        children={k: list(v) for k, v in asf.hierarchy.items()},
        joint_bone=tuple(joint_bone),
        problems=problems,
    )
    return skeleton, info


# --------------------------------------------------------------------------
# AMC

_HDM05_RE = re.compile(r"^HDM_(?P<actor>[^_]+)_(?P<label>.+)_(?P<take>\d+)_(?P<rate>\d+)$")
_CMU_RE = re.compile(r"^(?P<subject>[^_]+)_(?P<trial>[^_]+)$")


def parse_hdm05_name(stem: str) -> dict[str, str] | None:
    """``HDM_bd_squat1Reps_003_120`` -> {actor: bd, label: squat1Reps,
    take: 003, rate: 120}; None for other names."""
    m = _HDM05_RE.match(stem)
    return m.groupdict() if m else None


def find_asf(amc_path: str | Path) -> Path:
    """The ASF skeleton for an AMC file, looked up in the same folder:
    ``HDM_<actor>.asf`` for ``HDM_<actor>_*.amc``, ``<subject>.asf`` for
    ``<subject>_<trial>.amc``, else the only ``.asf`` there. Raises
    SkeletonNotFoundError listing the candidates otherwise."""
    amc_path = Path(amc_path)
    folder = amc_path.parent
    candidates = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".asf") if folder.is_dir() else []
    by_name = {p.name.lower(): p for p in candidates}
    stem = amc_path.stem
    hdm = parse_hdm05_name(stem)
    if hdm is not None:
        p = by_name.get(f"hdm_{hdm['actor']}.asf".lower())
        if p is not None:
            return p
    cmu = _CMU_RE.match(stem)
    if cmu is not None:
        p = by_name.get(f"{cmu['subject']}.asf".lower())
        if p is not None:
            return p
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        raise SkeletonNotFoundError(f"{amc_path}: no .asf skeleton in {folder}; pass one with --skeleton")
    raise SkeletonNotFoundError(
        f"{amc_path}: cannot tell which skeleton it uses among {', '.join(p.name for p in candidates)}; "
        "pass one with --skeleton"
    )


def _amc_header(src: str, text: str) -> tuple[int, int, dict]:
    """Find where frames start: (char offset, line number, flags)."""
    flags = {"fully_specified": False, "angle": None}
    pos = 0
    ln = 1
    n = len(text)
    while pos < n:
        end = text.find("\n", pos)
        if end < 0:
            end = n
        s = text[pos:end].strip()
        if s and not s.startswith("#"):
            if s.startswith(":"):
                key = s.split()[0].upper()
                if key == ":FULLY-SPECIFIED":
                    flags["fully_specified"] = True
                elif key == ":DEGREES":
                    flags["angle"] = "deg"
                elif key == ":RADIANS":
                    flags["angle"] = "rad"
                else:
                    raise MotionFormatError(
                        src, f"unknown keyword {s.split()[0]!r} (:FULLY-SPECIFIED, :DEGREES, :RADIANS)", ln
                    )
            else:
                return pos, ln, flags
        pos = end + 1
        ln += 1
    raise MotionFormatError(src, "no frames (empty or truncated file)", ln)


def _amc_fast(tokens: list[str], dof_count: dict[str, int]) -> tuple[list[str], np.ndarray, np.ndarray] | None:
    """Regular files (every frame lists the same bones in the same order):
    columns by list slicing, one float conversion. None when irregular."""
    layout = []
    i = 1
    while i < len(tokens) and tokens[i] in dof_count:
        layout.append(tokens[i])
        i += 1 + dof_count[tokens[i]]
    k = i
    if not layout or len(tokens) % k or len(set(layout)) != len(layout):
        return None
    n_frames = len(tokens) // k
    off = 1
    value_cols = []
    for b in layout:
        if tokens[off::k] != [b] * n_frames:
            return None
        value_cols.extend(range(off + 1, off + 1 + dof_count[b]))
        off += 1 + dof_count[b]
    try:
        frame_numbers = np.array(tokens[0::k], dtype=np.float64)
        cols = [tokens[c::k] for c in value_cols]
        values = np.array(cols, dtype=np.float64).T if cols else np.zeros((n_frames, 0))
    except ValueError:
        return None
    if not np.all(np.isfinite(values)):
        return None
    return layout, frame_numbers, values


def _amc_slow(src: str, text: str, first_line: int, dof_count: dict[str, int], order: list[str], problems: list[str]):
    """Line-by-line parser for irregular files; exact errors with lines.
    Returns the (F, D) values in ``order``'s dof layout and frame numbers."""
    col0 = {}
    c = 0
    for b in order:
        col0[b] = c
        c += dof_count[b]
    n_cols = c
    rows: list[np.ndarray] = []
    present_rows: list[np.ndarray] = []
    frame_numbers: list[float] = []
    current = None
    present = None
    seen_in_frame: set[str] = set()
    for ln, line in enumerate(text.split("\n"), first_line):
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        if len(words) == 1 and re.fullmatch(r"[+-]?\d+", words[0]):
            if current is not None:
                rows.append(current)
                present_rows.append(present)
            current = np.zeros(n_cols)
            present = np.zeros(len(order), dtype=bool)
            seen_in_frame = set()
            frame_numbers.append(float(words[0]))
            continue
        if current is None:
            raise MotionFormatError(src, f"expected a frame number, found {line.strip()[:40]!r}", ln)
        bname = words[0]
        if bname not in dof_count:
            if re.fullmatch(r"[-+.\deE]+", bname):
                raise MotionFormatError(src, f"expected a bone name, found {bname!r}", ln)
            raise MotionFormatError(src, f"unknown bone {bname!r} (not in the ASF skeleton)", ln)
        if bname in seen_in_frame:
            raise MotionFormatError(src, f"bone {bname!r} twice in frame {frame_numbers[-1]:.0f}", ln)
        seen_in_frame.add(bname)
        n = dof_count[bname]
        if len(words) - 1 != n:
            raise MotionFormatError(
                src,
                f"frame {frame_numbers[-1]:.0f}, bone {bname!r}: expected {n} values (its dof), found {len(words) - 1}",
                ln,
            )
        current[col0[bname] : col0[bname] + n] = _floats(
            src, words[1:], ln, f"frame {frame_numbers[-1]:.0f}, bone {bname!r}"
        )
        present[order.index(bname)] = True
    if current is None:
        raise MotionFormatError(src, "no frames", first_line)
    rows.append(current)
    present_rows.append(present)
    values = np.array(rows)
    mask = np.array(present_rows)  # (F, B)
    if not mask.all():
        # hold the last value of bones absent from a frame
        for bi, b in enumerate(order):
            m = mask[:, bi]
            if m.all():
                continue
            if not m.any():
                if dof_count[b]:
                    problems.append(f"bone {b!r} never appears; left at its rest pose")
                continue
            idx = np.where(m, np.arange(len(m)), 0)
            np.maximum.accumulate(idx, out=idx)
            sl = slice(col0[b], col0[b] + dof_count[b])
            held = values[idx, sl]
            held[~m & (np.cumsum(m) == 0)] = 0.0
            values[:, sl] = held
            problems.append(f"bone {b!r} absent from {int((~m).sum())} frames; last value held")
    return values, np.array(frame_numbers)


def read_amc(
    path: str | Path,
    asf_path: str | Path | None = None,
    rate_hz: float | None = None,
    length_unit_m: float | None = None,
) -> Motion:
    """Read an AMC motion with its ASF skeleton (``find_asf`` when None).

    Returns a Motion (source_format "asf/amc", y up) with local rotations
    (F, J, 4) and local positions (F, J, 3) in metres; see the module doc for
    the joint conventions and metadata keys."""
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise FileNotFoundError(f"AMC motion {src} not found")
    asf = Path(asf_path) if asf_path is not None else find_asf(path)
    skeleton, info = read_asf(asf, length_unit_m=length_unit_m)
    text = path.read_bytes().decode("latin-1").replace("\r\n", "\n").replace("\r", "\n")
    if not text.strip():
        raise MotionFormatError(src, "empty file", 1)
    start, first_line, flags = _amc_header(src, text)
    angle = flags["angle"] or info.angle_unit
    problems: list[str] = list(info.problems)

    dof_of = {"root": info.root_order}
    dof_of.update({b: bone.dof for b, bone in info.bones.items()})
    dof_count = {b: len(d) for b, d in dof_of.items()}
    body = text[start:]
    fast = _amc_fast(body.split(), dof_count)
    if fast is not None:
        layout, frame_numbers, values = fast
        col0, c = {}, 0
        for b in layout:
            col0[b] = c
            c += dof_count[b]
        missing = [b for b in dof_of if b not in col0 and dof_count[b]]
        for b in missing:
            if b in info.joint_bone:
                problems.append(f"bone {b!r} never appears; left at its rest pose")
    else:
        layout = [b for b in info.joint_bone if b]
        values, frame_numbers = _amc_slow(src, body, first_line, dof_count, layout, problems)
        col0, c = {}, 0
        for b in layout:
            col0[b] = c
            c += dof_count[b]
    n_frames = values.shape[0]
    if n_frames and np.any(np.diff(frame_numbers) != 1):
        problems.append("frame numbers are not consecutive")
    to_deg = 1.0 if angle == "deg" else 180.0 / math.pi
    unit = info.length_unit_m

    def dof_values(b: str) -> dict[str, np.ndarray]:
        if b not in col0:
            return {}
        return {d: values[:, col0[b] + k] for k, d in enumerate(dof_of[b])}

    n_joints = skeleton.n_joints
    rotations = np.zeros((n_frames, n_joints, 4))
    rotations[..., 3] = 1.0
    positions = np.broadcast_to(skeleton.offsets_m, (n_frames, n_joints, 3)).copy()
    bone_vec = {}  # bone -> (F, 3) bone vector (direction * length) in ASF units, world-rest axes
    for j, b in enumerate(info.joint_bone):
        if not b:  # end site: the tip of its (leaf) bone
            positions[:, j] = bone_vec[info.joint_bone[skeleton.parents[j]]] * unit
            continue
        v = dof_values(b)
        if b == "root":
            c_rot = _axis_rotation(info.root_orientation_deg, info.root_axis_order)
            rot_order = "".join(d[1] for d in info.root_order if d.startswith("r"))
            for k, d in enumerate("xyz"):
                if f"t{d}" in v:
                    positions[:, 0, k] = v[f"t{d}"] * unit
            bone_vec[b] = np.zeros((n_frames, 3))
        else:
            bone = info.bones[b]
            c_rot = _axis_rotation(bone.axis_deg, bone.axis_order)
            rot_order = "".join(d[1] for d in bone.dof if d.startswith("r"))
            t = np.stack([v.get(f"t{d}", np.zeros(n_frames)) for d in "xyz"], axis=1)
            if np.any(t):
                positions[:, j] += c_rot.apply(t) * unit
            length = bone.length + v.get("l", 0.0)
            bone_vec[b] = np.broadcast_to(bone.direction * np.asarray(length, dtype=float)[..., None], (n_frames, 3))
        if rot_order and b in col0:
            angles = np.stack([v[f"r{a}"] for a in rot_order], axis=1) * to_deg
            m_rot = Rotation.from_euler(rot_order, angles, degrees=True)
            rotations[:, j] = (c_rot * m_rot * c_rot.inv()).as_quat()
    # joints whose parent bone has an `l` dof: offsets follow the length
    for j in range(1, n_joints):
        b = info.joint_bone[j]
        if b:
            pb = info.joint_bone[skeleton.parents[j]]
            if pb != "root" and "l" in info.bones[pb].dof:
                positions[:, j] += (bone_vec[pb] - info.bones[pb].direction * info.bones[pb].length) * unit

    stem = path.stem
    meta: dict = {
        "name": stem,
        "problems": problems,
        "length_unit_inferred": False,
        "asf_path": str(asf),
        "fully_specified": flags["fully_specified"],
        "angle_unit": angle,
    }
    hdm = parse_hdm05_name(stem)
    if hdm is not None:
        meta.update(actor=hdm["actor"], label=hdm["label"], take=hdm["take"])
        name_rate = float(hdm["rate"])
    else:
        name_rate = None
        cmu = _CMU_RE.match(stem)
        if cmu is not None:
            meta.update(actor=cmu["subject"], take=cmu["trial"])
    if rate_hz is None:
        rate_hz = name_rate if name_rate else _DEFAULT_RATE_HZ
        meta["rate_from"] = "file name" if name_rate else "default"
    else:
        meta["rate_from"] = "argument"
    if n_frames == 0:
        raise MotionFormatError(src, "no frames", first_line)
    return Motion(
        skeleton=skeleton,
        local_rotations=rotations,
        local_positions_m=positions,
        rate_hz=float(rate_hz),
        up_axis="y",
        length_unit_m=unit,
        source_path=src,
        source_format="asf/amc",
        metadata=meta,
    )
