"""Hostile motion files (issue 11, item 7): deep nesting, absurd values and
frame times are refused with one line naming the file, by every command
that reads motions (they all go through io.load_motion)."""

from __future__ import annotations

import re

import pytest

from torquematch.index.errors import MotionFormatError
from torquematch.index.io import load_motion
from torquematch.index.plausibility import MAX_NESTING


def _deep_bvh(path, depth: int):
    lines = [
        "HIERARCHY",
        "ROOT r",
        "{",
        "OFFSET 0 0 0",
        "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation",
    ]
    for i in range(depth):
        lines += [f"JOINT j{i}", "{", "OFFSET 0 1 0", "CHANNELS 3 Zrotation Xrotation Yrotation"]
    lines += ["End Site", "{", "OFFSET 0 1 0", "}"] + ["}"] * (depth + 1)
    vals = " ".join(["0"] * (6 + 3 * depth))
    lines += ["MOTION", "Frames: 2", "Frame Time: 0.0083333", vals, vals]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_20000_nested_joints_are_one_line_not_a_recursion_error(tmp_path):
    path = _deep_bvh(tmp_path / "deep.bvh", 20_000)
    with pytest.raises(MotionFormatError, match=f"deep.bvh, line \\d+: joints nested more than {MAX_NESTING} deep"):
        load_motion(path)


def test_a_long_but_plausible_chain_still_reads(tmp_path):
    m = load_motion(_deep_bvh(tmp_path / "chain.bvh", 60))
    assert m.skeleton.n_joints == 62


def _edit_bvh(sample_dir, tmp_path, frame_time: str | None = None, value: tuple[int, str] | None = None):
    src = (sample_dir / "cmu" / "02_01.bvh").read_text()
    if frame_time is not None:
        src = re.sub(r"Frame Time:\s*\S+", f"Frame Time: {frame_time}", src)
    if value is not None:
        lines = src.split("\n")
        first = next(k for k, line in enumerate(lines) if line.startswith("Frame Time")) + 1
        vals = lines[first + 2].split()
        vals[value[0]] = value[1]
        lines[first + 2] = " ".join(vals)
        src = "\n".join(lines)
    out = tmp_path / "edited.bvh"
    out.write_text(src)
    return out


@pytest.mark.parametrize("ft", ["1e-300", "1e6"])
def test_an_absurd_frame_time_is_refused(sample_dir, tmp_path, ft):
    with pytest.raises(MotionFormatError, match=r"edited.bvh, line \d+: frame rate .* Hz is not plausible"):
        load_motion(_edit_bvh(sample_dir, tmp_path, frame_time=ft))


@pytest.mark.parametrize("col,value", [(0, "1e300"), (5, "1e300"), (1, "-3e9")])
def test_absurd_channel_values_are_refused(sample_dir, tmp_path, col, value):
    with pytest.raises(MotionFormatError, match=f"edited.bvh: frame 2, channel {col}: value"):
        load_motion(_edit_bvh(sample_dir, tmp_path, value=(col, value)))


def test_the_unedited_file_reads(sample_dir, tmp_path):
    assert load_motion(_edit_bvh(sample_dir, tmp_path)).n_frames > 100
