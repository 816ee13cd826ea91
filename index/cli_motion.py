"""``torquematch inspect`` and ``torquematch fk``: look at a motion file.

inspect FILE [--skeleton ASF] [--json]
    format, frame rate, frames, duration, length unit (and whether it was
    inferred), up axis, joints (name, parent, channels), the landmark
    mapping (index.landmarks) and the problems found.
fk FILE [--skeleton ASF] --csv OUT
    world positions of every joint and end site per frame, in the file's own
    length units; header ``Time,<joint>.X,<joint>.Y,<joint>.Z,...`` in
    skeleton order, Time in seconds from 0.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

__all__ = ["COMMANDS", "inspect_report"]


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE", help="motion file (.bvh, .amc)")
    p.add_argument(
        "--skeleton", metavar="ASF", default=None, help="ASF skeleton of an AMC file (default: found beside it)"
    )
    p.add_argument("--rate", type=float, default=None, metavar="HZ", help="frame rate override (AMC files have none)")
    p.add_argument(
        "--unit",
        type=float,
        default=None,
        metavar="M",
        help="metres per file length unit (default: inferred / from the ASF)",
    )


def _add_inspect(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def _add_fk(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--csv", required=True, metavar="OUT", help="CSV file to write")


def _load(args):
    from .io import load_motion

    return load_motion(args.file, skeleton=args.skeleton, rate_hz=args.rate, length_unit_m=args.unit)


def inspect_report(motion) -> dict:
    """Everything ``inspect`` prints, as a JSON-ready dict."""
    sk = motion.skeleton
    problems = [str(p) for p in motion.metadata.get("problems", [])]
    from .landmarks import LandmarkError, map_landmarks

    try:
        landmarks = dict(map_landmarks(sk).joint_names)
    except LandmarkError as exc:
        landmarks = {}
        problems.append(f"landmarks: {exc}")
    joints = [
        {
            "name": sk.names[j],
            "parent": sk.names[sk.parents[j]] if sk.parents[j] >= 0 else None,
            "channels": list(sk.channels[j]),
            "end_site": bool(sk.is_end_site[j]),
        }
        for j in range(sk.n_joints)
    ]
    meta = {k: v for k, v in motion.metadata.items() if k != "problems" and isinstance(v, (str, int, float, bool))}
    return {
        "file": motion.source_path,
        "format": motion.source_format,
        "rate_hz": motion.rate_hz,
        "frames": motion.n_frames,
        "duration_s": motion.duration_s,
        "length_unit_m": motion.length_unit_m,
        "length_unit_inferred": bool(motion.metadata.get("length_unit_inferred", False)),
        "up_axis": motion.up_axis,
        "n_joints": sk.n_joints,
        "joints": joints,
        "landmarks": landmarks,
        "metadata": meta,
        "problems": problems,
    }


def _run_inspect(args) -> int:
    motion = _load(args)
    rep = inspect_report(motion)
    if args.json:
        json.dump(rep, sys.stdout, indent=1)
        sys.stdout.write("\n")
        return 0
    out = sys.stdout.write
    out(f"file: {rep['file']}\nformat: {rep['format']}\n")
    out(f"frame rate: {rep['rate_hz']:g} Hz\nframes: {rep['frames']}\nduration: {rep['duration_s']:.3f} s\n")
    how = "inferred" if rep["length_unit_inferred"] else "stated"
    out(f"length unit: {rep['length_unit_m']:g} m ({how})\nup axis: {rep['up_axis']}\n")
    for k in ("name", "label", "actor"):
        if k in rep["metadata"]:
            out(f"{k}: {rep['metadata'][k]}\n")
    out(f"joints ({rep['n_joints']}):\n")
    for j in rep["joints"]:
        chans = " ".join(j["channels"]) if j["channels"] else ("end site" if j["end_site"] else "-")
        out(f"  {j['name']:<24} parent {str(j['parent']):<24} {chans}\n")
    out("landmarks:\n")
    for k, v in rep["landmarks"].items():
        out(f"  {k:<12} {v}\n")
    out("problems:" + (" none\n" if not rep["problems"] else "\n"))
    for p in rep["problems"]:
        out(f"  - {p}\n")
    return 0


def _run_fk(args) -> int:
    from .kinematics import forward_kinematics

    motion = _load(args)
    pos_m, _ = forward_kinematics(motion)
    pos = pos_m / motion.length_unit_m
    f, j, _ = pos.shape
    table = np.empty((f, 1 + 3 * j))
    table[:, 0] = np.arange(f) / motion.rate_hz
    table[:, 1:] = pos.reshape(f, 3 * j)
    header = ",".join(["Time"] + [f"{n}.{a}" for n in motion.skeleton.names for a in "XYZ"])
    out = Path(args.csv)
    with open(out, "w", newline="\n") as fh:
        np.savetxt(fh, table, fmt="%.9g", delimiter=",", header=header, comments="")
    print(f"wrote {out}: {f} frames x {j} joints, {motion.length_unit_m:g} m per unit")
    return 0


COMMANDS = {
    "inspect": (
        "Describe a motion file: rate, frames, units, joints, landmarks, problems.",
        _add_inspect,
        _run_inspect,
    ),
    "fk": ("Write world joint positions of a motion file to CSV (file units).", _add_fk, _run_fk),
}
