"""Load any supported motion file by its extension.

``load_motion(path, skeleton=None, rate_hz=None, length_unit_m=None) -> Motion``
(.bvh -> index.bvh.read_bvh, .amc -> index.asfamc.read_amc with ``skeleton``
as the ASF path, found beside the AMC when None), ``MOTION_EXTENSIONS``,
``iter_motion_files(inputs) -> list[Path]``.

Metadata keys are the readers' (see index/bvh.py and index/asfamc.py):
``name``, ``label``, ``actor``, ``problems`` (list of str),
``length_unit_inferred``.
"""
from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from .motion import Motion

__all__ = ["MOTION_EXTENSIONS", "UnsupportedFileError", "load_motion", "iter_motion_files"]

MOTION_EXTENSIONS = (".bvh", ".amc")


class UnsupportedFileError(ValueError):
    """A path that is not a motion file we can read."""

    user_facing = True


def load_motion(
    path: str | Path,
    skeleton: str | Path | None = None,
    rate_hz: float | None = None,
    length_unit_m: float | None = None,
) -> Motion:
    """Read a motion file.

    Parameters
    ----------
    path : .bvh or .amc file
    skeleton : ASF file for an AMC (None: ``find_asf``); an error for a BVH,
        which carries its own skeleton
    rate_hz : frame rate override (AMC has none; BVH has Frame Time)
    length_unit_m : metres per file length unit (overrides inference / ASF)
    """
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
    raise UnsupportedFileError(f"{path}: unsupported file type {ext or '(none)'!r}; supported: {', '.join(MOTION_EXTENSIONS)}")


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
