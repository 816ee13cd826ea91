"""Checks an index file must pass beyond its checksum (a checksum only proves
the file is what *some* writer wrote; a hostile or buggy writer can recompute
it). ``store.load_index`` calls them:

* ``check_archive(path)`` before anything is read: every member's declared
  shape and dtype (its ``.npy`` header) must match its stored size, and the
  total must be within ``MAX_INDEX_BYTES``; a compressed member may not
  inflate more than ``MAX_INFLATION`` times (a 2 GiB zip bomb reached 4.2 GB
  of memory before the checksum refused it).
* ``parse_metadata(blob)``: JSON nested deeper than Python's recursion limit
  is refused with one line instead of a RecursionError.
* ``check_contents(arrays, meta)`` after the checksum: finite features and
  scaling, positive scales, a non-empty index, monotone ``motion_start``,
  ``pose_motion`` in range and consistent with it, plausible rates.

Each raises ``IndexFileError`` naming the file and what is wrong.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from .errors import IndexFileError

MAX_INDEX_BYTES = 64 << 30  # 64 GiB of arrays: far beyond any motion database (HDM05 bd+bk: ~1 MB)
MAX_INFLATION = 200  # uncompressed / compressed size of one member (float features deflate ~1.1x)
RATE_RANGE_HZ = (1.0, 1000.0)  # feature and motion rates outside this are not motion capture


def check_archive(path: str | os.PathLike) -> None:
    """Declared sizes of every ``.npy`` member, before any array is allocated."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            total = 0
            for info in zf.infolist():
                total += info.file_size
                if total > MAX_INDEX_BYTES:
                    raise IndexFileError(path, f"declares {total} bytes of arrays (limit {MAX_INDEX_BYTES})")
                if info.compress_type != zipfile.ZIP_STORED and info.file_size > MAX_INFLATION * max(
                    info.compress_size, 1
                ) + (1 << 20):
                    raise IndexFileError(
                        path,
                        f"member {info.filename!r} inflates {info.compress_size} "
                        f"-> {info.file_size} bytes (a zip bomb?)",
                    )
                if info.filename.endswith(".npy"):
                    with zf.open(info) as fh:
                        _check_npy_header(path, info, fh)
    except IndexFileError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        raise IndexFileError(path, f"truncated or damaged archive: {exc}") from None


def _check_npy_header(path: Path, info: zipfile.ZipInfo, fh: Any) -> None:
    name = info.filename
    try:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, _fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, _fortran, dtype = np.lib.format.read_array_header_2_0(fh)
    except ValueError as exc:
        raise IndexFileError(path, f"member {name!r} is not a valid .npy array: {exc}") from None
    if dtype.hasobject:
        raise IndexFileError(path, f"member {name!r} holds Python objects (pickles are never loaded)")
    declared = math.prod(shape) * dtype.itemsize
    header = fh.tell() if hasattr(fh, "tell") else None
    stored = info.file_size - header if header is not None else None
    if stored is not None and declared != stored:
        raise IndexFileError(
            path, f"member {name!r} declares shape {list(shape)} ({declared} bytes) but stores {stored} bytes"
        )


def parse_metadata(path: str | os.PathLike, blob: Any) -> dict:
    """The metadata member's JSON object (one-line IndexFileError otherwise)."""
    try:
        meta = json.loads(bytes(blob).decode("utf-8"))
    except RecursionError:
        raise IndexFileError(path, "metadata is not valid JSON (nested too deeply)") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise IndexFileError(path, f"metadata is not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise IndexFileError(path, "metadata is not valid JSON (metadata is not a JSON object)")
    return meta


def _rate(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def check_contents(path: str | os.PathLike, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Values a query relies on: see the module docstring."""
    feats = arrays["features"]
    if feats.ndim != 2 or feats.dtype.kind != "f":
        raise IndexFileError(path, f"features must be a 2-D float array, got {feats.dtype} {list(feats.shape)}")
    n, d = feats.shape
    if n == 0 or d == 0:
        raise IndexFileError(path, f"empty index ({n} poses of {d} dimensions)")
    if not np.isfinite(feats).all():
        bad = np.argwhere(~np.isfinite(feats))[0].tolist()
        raise IndexFileError(path, f"features hold a non-finite value at pose {bad[0]}, dimension {bad[1]}")
    for key in ("scale_offset", "scale_scale"):
        a = arrays[key]
        if a.dtype.kind != "f" or not np.isfinite(a).all():
            raise IndexFileError(path, f"{key} holds a non-finite or non-float value")
    if not (arrays["scale_scale"] > 0).all():
        raise IndexFileError(
            path, f"scale_scale holds a value <= 0 at dimension {int(np.argmin(arrays['scale_scale']))}"
        )
    ms = arrays["motion_start"]
    pm = arrays["pose_motion"]
    pf = arrays["pose_frame"]
    for key, a in (("motion_start", ms), ("pose_motion", pm), ("pose_frame", pf)):
        if a.ndim != 1 or a.dtype.kind not in "iu":
            raise IndexFileError(path, f"{key} must be a 1-D integer array, got {a.dtype} {list(a.shape)}")
    m = len(ms) - 1
    if m < 1 or ms[0] != 0 or ms[-1] != n or np.any(np.diff(ms) < 0):
        raise IndexFileError(path, f"motion_start must rise from 0 to {n} poses (M+1 non-decreasing offsets)")
    if len(pm) != n or len(pf) != n:
        raise IndexFileError(path, f"pose_motion / pose_frame must hold {n} entries")
    expected = np.repeat(np.arange(m), np.diff(ms))
    if not np.array_equal(pm, expected):
        i = int(np.argmax(pm != expected))
        raise IndexFileError(
            path, f"pose_motion[{i}] = {int(pm[i])} disagrees with motion_start (motion {int(expected[i])})"
        )
    if np.any(pf < 0):
        raise IndexFileError(path, "pose_frame holds a negative frame")
    cfg = meta.get("feature_config")
    rates = [("feature_config.rate_hz", cfg.get("rate_hz") if isinstance(cfg, dict) else None)]
    motions = meta.get("motions")
    if isinstance(motions, list):
        if len(motions) != m:
            raise IndexFileError(path, f"metadata lists {len(motions)} motions, motion_start {m}")
        rates += [(f"motions[{i}].rate_hz", mo.get("rate_hz")) for i, mo in enumerate(motions) if isinstance(mo, dict)]
    lo, hi = RATE_RANGE_HZ
    for what, value in rates:
        if value is None:
            continue
        r = _rate(value)
        if r is None or not lo <= r <= hi:
            raise IndexFileError(path, f"{what} = {value!r} is not a plausible rate ({lo:g}..{hi:g} Hz)")
