"""BVH-style channel vectors of one skeleton -> local poses.

Channel semantics are BVH's: rotations in degrees, applied intrinsically in
the listed order (``Zrotation Xrotation Yrotation`` is Rz * Rx * Ry);
position channels, in file units, replace the corresponding component of the
joint's offset. The arithmetic is the BVH reader's own
(``index.bvh.channel_plan`` / ``apply_channel_plan``), so a wire frame carrying a file's channel
row decodes exactly like the file.
"""

from __future__ import annotations

import numpy as np

from ..index.motion import Skeleton

# channel names are matched case-insensitively, then spelt as the reader spells them
_CANONICAL = {n.lower(): n for n in ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")}


class ChannelLayout:
    """The channel layout a hello announced: names checked once, then
    ``to_local`` per frame (or batch of frames).

    Raises ValueError naming the joint of an unknown channel name.
    """

    def __init__(self, skeleton: Skeleton, length_unit_m: float):
        from ..index.bvh import apply_channel_plan, channel_plan  # here: the reader pulls in scipy (slow --help)

        self._apply = apply_channel_plan
        self.skeleton = skeleton
        self.length_unit_m = float(length_unit_m)
        canonical = []
        for name, chans in zip(skeleton.names, skeleton.channels):
            for c in chans:
                if c.lower() not in _CANONICAL:
                    raise ValueError(f"joint {name!r}: unknown channel {c!r}")
            canonical.append(tuple(_CANONICAL[c.lower()] for c in chans))
        self.channels: list[tuple[str, ...]] = canonical
        self.n_channels = sum(len(c) for c in canonical)
        self._plan = channel_plan(canonical)  # once per hello: decoding a frame is indexing only

    def to_local(self, channels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Channel values (F, C) (degrees, file units) -> local rotations (F, J, 4)
        quaternions (x, y, z, w) and local positions (F, J, 3) in m."""
        ch = np.asarray(channels, dtype=np.float64)
        return self._apply(ch, self._plan, self.skeleton.offsets_m, self.length_unit_m)
