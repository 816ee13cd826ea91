"""The in-memory motion: a constant skeleton plus per-frame arrays.

Data-oriented, after Holden's Motion-Matching: one array per quantity, frames
on the first axis, joints on the second. No object per joint or per frame.

Conventions (every reader produces these, every algorithm assumes them):

* Lengths are metres internally. ``Motion.length_unit_m`` remembers how many
  metres one length unit of the source file was, so that writers and
  ``torquematch fk`` can speak the file's own units again.
* Rotations are unit quaternions in scipy's scalar-last order ``(x, y, z, w)``.
* Joints are in topological order: ``parents[j] < j``; the root has parent -1.
* End sites (BVH ``End Site``, ASF leaf bone tips) are joints too, flagged in
  ``Skeleton.is_end_site``; their local rotation is the identity.
* Forward kinematics for every joint j with parent p, every frame f::

      R_world[f, j] = R_world[f, p] * local_rotations[f, j]
      x_world[f, j] = x_world[f, p] + R_world[f, p].apply(local_positions_m[f, j])

  and for the root ``R_world = local_rotations[:, 0]``,
  ``x_world = local_positions_m[:, 0]`` (the root translation).
  ``local_positions_m`` therefore holds, per frame, the skeleton offsets for
  ordinary joints and the channel values for joints with position channels
  (Bandai BVH puts 6 channels on every joint).
* ``up_axis`` is the source's up axis ("y" or "z"); kinematics.normalize_root
  turns everything into y up.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Skeleton:
    """The constant part of a motion: hierarchy, rest offsets and channels.

    Attributes
    ----------
    names : tuple[str, ...], length J
        Joint names, unique. End sites are named ``<parent>_end`` unless the
        source names them.
    parents : (J,) int array
        Parent index per joint, -1 for the root, ``parents[j] < j``.
    offsets_m : (J, 3) float array
        Rest offset of each joint from its parent, in the parent's frame, m.
    is_end_site : (J,) bool array
    channels : tuple[tuple[str, ...], ...], length J
        The source channel layout per joint, BVH spelling (``"Xposition"``,
        ``"Zrotation"`` ...); empty for end sites. Kept so a writer can
        reproduce the file and a stream can announce its layout.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets_m: np.ndarray
    is_end_site: np.ndarray
    channels: tuple[tuple[str, ...], ...]

    def __post_init__(self) -> None:
        j = len(self.names)
        parents = np.asarray(self.parents, dtype=np.int64)
        object.__setattr__(self, "parents", parents)
        object.__setattr__(self, "offsets_m", np.asarray(self.offsets_m, dtype=np.float64).reshape(j, 3))
        object.__setattr__(self, "is_end_site", np.asarray(self.is_end_site, dtype=bool).reshape(j))
        if parents.shape != (j,) or len(self.channels) != j:
            raise ValueError("skeleton arrays disagree on the number of joints")
        if j == 0 or parents[0] != -1 or np.any(parents[1:] >= np.arange(1, j)) or np.any(parents[1:] < 0):
            raise ValueError("skeleton joints must be in topological order with a single root at index 0")
        if len(set(self.names)) != j:
            raise ValueError("skeleton joint names must be unique")

    @property
    def n_joints(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """Index of the joint called ``name`` (KeyError naming it otherwise)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no joint named {name!r} in skeleton") from None

    def same_hierarchy(self, other: Skeleton) -> bool:
        """True when ``other`` has the same joints, parents and rest offsets
        (channel layouts may differ)."""
        return (
            self.names == other.names
            and np.array_equal(self.parents, other.parents)
            and np.array_equal(self.offsets_m, other.offsets_m)
        )

    def children(self, j: int) -> np.ndarray:
        return np.flatnonzero(self.parents == j)


def skeleton_key(skeleton: Skeleton) -> tuple:
    """Everything that defines ``skeleton`` (names, parents, offsets, end sites,
    channels) as a hashable tuple: equal keys, equal skeletons to the bit. The
    per-process caches of skeleton-constant work (landmark maps, body models,
    derived toes) are keyed on it: a build reads thousands of files of a
    handful of skeletons."""
    return (
        skeleton.names,
        skeleton.channels,
        skeleton.parents.tobytes(),
        skeleton.offsets_m.tobytes(),
        skeleton.is_end_site.tobytes(),
    )


@dataclass
class Motion:
    """A captured motion: a skeleton and per-frame joint states.

    Attributes
    ----------
    skeleton : Skeleton
    local_rotations : (F, J, 4) float array
        Rotation of each joint relative to its parent, quaternion (x, y, z, w).
    local_positions_m : (F, J, 3) float array
        Translation of each joint from its parent, in the parent's frame, m;
        row 0 of axis 1 is the root's world position.
    rate_hz : float
        Frame rate.
    up_axis : str
        "y" or "z", the source's up axis.
    length_unit_m : float
        Metres per length unit of the source (0.01 for a centimetre BVH,
        0.0254 / 0.45 for an HDM05 ASF).
    source_path : str | None
    source_format : str
        "bvh", "asf/amc", "stream", ...
    metadata : dict
        Free-form: label, actor, comments found in the file, ...
    """

    skeleton: Skeleton
    local_rotations: np.ndarray
    local_positions_m: np.ndarray
    rate_hz: float
    up_axis: str = "y"
    length_unit_m: float = 1.0
    source_path: str | None = None
    source_format: str = "unknown"
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        j = self.skeleton.n_joints
        self.local_rotations = np.asarray(self.local_rotations, dtype=np.float64)
        self.local_positions_m = np.asarray(self.local_positions_m, dtype=np.float64)
        f = self.local_rotations.shape[0] if self.local_rotations.ndim == 3 else -1
        if self.local_rotations.shape != (f, j, 4) or self.local_positions_m.shape != (f, j, 3):
            raise ValueError(
                f"motion arrays must be (F, {j}, 4) and (F, {j}, 3); got "
                f"{self.local_rotations.shape} and {self.local_positions_m.shape}"
            )
        if not (self.rate_hz > 0 and np.isfinite(self.rate_hz)):
            raise ValueError(f"frame rate must be positive, got {self.rate_hz}")
        if self.up_axis not in ("y", "z"):
            raise ValueError(f"up axis must be 'y' or 'z', got {self.up_axis!r}")

    @property
    def n_frames(self) -> int:
        return self.local_rotations.shape[0]

    @property
    def duration_s(self) -> float:
        return self.n_frames / self.rate_hz

    @property
    def name(self) -> str:
        """File stem of the source, or the metadata name."""
        if "name" in self.metadata:
            return str(self.metadata["name"])
        if self.source_path:
            import os

            return os.path.splitext(os.path.basename(self.source_path))[0]
        return "motion"

    def frames(self, start: int, stop: int | None = None, step: int = 1) -> Motion:
        """A new Motion holding frames ``start:stop:step`` (rate scaled by 1/step)."""
        sl = slice(start, stop, step)
        return replace(
            self,
            local_rotations=self.local_rotations[sl].copy(),
            local_positions_m=self.local_positions_m[sl].copy(),
            rate_hz=self.rate_hz / step,
            metadata=dict(self.metadata),
        )
