"""index.io: dispatch by extension and file discovery."""

from __future__ import annotations

from pathlib import Path

import pytest

from torquematch.index.io import MOTION_EXTENSIONS, UnsupportedFileError, iter_motion_files, load_motion


def test_dispatch(sample_dir: Path) -> None:
    bvh = load_motion(sample_dir / "cmu" / "13_11.bvh")
    assert bvh.source_format == "bvh" and bvh.metadata["name"] == "13_11"
    amc = load_motion(sample_dir / "hdm05" / "HDM_bd_squat1Reps_003_120.amc", rate_hz=30.0)
    assert amc.source_format == "asf/amc" and amc.rate_hz == 30.0
    explicit = load_motion(
        sample_dir / "hdm05" / "HDM_bd_squat1Reps_003_120.amc", skeleton=sample_dir / "hdm05" / "HDM_bk.asf"
    )
    assert explicit.metadata["asf_path"].endswith("HDM_bk.asf")
    metres = load_motion(sample_dir / "cmu" / "13_11.bvh", length_unit_m=1.0)
    assert metres.length_unit_m == 1.0 and metres.metadata["length_unit_inferred"] is False


def test_errors(sample_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(UnsupportedFileError, match="ASF skeleton without motion"):
        load_motion(sample_dir / "hdm05" / "HDM_bd.asf")
    (tmp_path / "x.c3d").write_bytes(b"\0")
    with pytest.raises(UnsupportedFileError, match="unsupported file type '.c3d'"):
        load_motion(tmp_path / "x.c3d")
    with pytest.raises(FileNotFoundError):
        load_motion(tmp_path / "missing.bvh")
    with pytest.raises(UnsupportedFileError, match="--skeleton is for AMC"):
        load_motion(sample_dir / "cmu" / "13_11.bvh", skeleton=sample_dir / "hdm05" / "HDM_bd.asf")


def test_iter_motion_files(sample_dir: Path, tmp_path: Path) -> None:
    files = iter_motion_files([sample_dir])
    assert len(files) == 9 + 24 and files == sorted(files)
    assert all(f.suffix in MOTION_EXTENSIONS for f in files)
    one = sample_dir / "cmu" / "02_01.bvh"
    assert iter_motion_files([one, sample_dir / "cmu"]) == sorted((sample_dir / "cmu").glob("*.bvh"))
    with pytest.raises(UnsupportedFileError):
        iter_motion_files([sample_dir / "hdm05" / "HDM_bd.asf"])
    with pytest.raises(FileNotFoundError):
        iter_motion_files(tmp_path / "nope")


def test_cgspeed_rest_pose_lead_in_is_dropped_and_noted(sample_dir):
    """CMU cgspeed BVH files blend out of the rest pose over their first frames;
    load_motion drops them (and says so), keep_lead_in keeps the file whole."""
    import numpy as np

    from torquematch.index.io import load_motion

    path = sample_dir / "cmu" / "02_01.bvh"
    whole = load_motion(path, keep_lead_in=True)
    trimmed = load_motion(path)
    n = trimmed.metadata["lead_in_frames_dropped"]
    assert 2 <= n <= 6
    assert trimmed.n_frames == whole.n_frames - n
    assert np.array_equal(trimmed.local_rotations, whole.local_rotations[n:])
    assert trimmed.rate_hz == whole.rate_hz
    assert any("rest pose" in p for p in trimmed.metadata["problems"])


def test_clips_that_start_in_motion_are_kept_whole(sample_dir):
    from torquematch.index.io import load_motion

    for path in sorted((sample_dir / "hdm05").glob("*.amc"))[:6]:
        motion = load_motion(path)
        assert "lead_in_frames_dropped" not in motion.metadata, path.name


def test_read_json_or_text_one_reader_for_small_user_files(tmp_path):
    """JSON by suffix or by a leading '{', else the caller's text parser; every
    failure is the caller's error class naming the file."""
    from torquematch.index.errors import LandmarkError
    from torquematch.index.io import read_json_or_text

    def lines(text: str) -> dict:
        return dict(line.split("=", 1) for line in text.split())

    def read(p):
        return read_json_or_text(p, "test map", "{a: b}", LandmarkError, lines)

    (tmp_path / "m.json").write_text('{"a": "b"}', encoding="utf-8")
    (tmp_path / "m.txt").write_text('\ufeff  {"a": 1}', encoding="utf-8")  # BOM, then JSON
    (tmp_path / "t.txt").write_text("a=b\nc=d\n", encoding="utf-8")
    assert read(tmp_path / "m.json") == {"a": "b"}
    assert read(tmp_path / "m.txt") == {"a": 1}
    assert read(tmp_path / "t.txt") == {"a": "b", "c": "d"}
    (tmp_path / "bad.json").write_text('{"a":\n', encoding="utf-8")
    (tmp_path / "list.json").write_text("[1]", encoding="utf-8")
    (tmp_path / "latin.txt").write_bytes(b"a=\xe9")
    for name, message in (
        ("bad.json", r"bad\.json, line 2: invalid JSON"),
        ("list.json", r"list\.json: test map must be a JSON object \{a: b\}"),
        ("latin.txt", r"latin\.txt: test map is not UTF-8"),
        ("missing.txt", r"missing\.txt: test map not found"),
    ):
        with pytest.raises(LandmarkError, match=message):
            read(tmp_path / name)
    with pytest.raises(LandmarkError, match="cannot read test map"):
        read(tmp_path)  # a folder


# --------------------------------------------------------------------------
# load_motion_at_rate: the build's reader, decimating while it reads


def _same_motion_bits(a, b) -> None:
    assert a.local_rotations.tobytes() == b.local_rotations.tobytes()
    assert a.local_positions_m.tobytes() == b.local_positions_m.tobytes()
    assert a.rate_hz == b.rate_hz and a.up_axis == b.up_axis and a.length_unit_m == b.length_unit_m
    assert a.skeleton.names == b.skeleton.names and a.skeleton.offsets_m.tobytes() == b.skeleton.offsets_m.tobytes()
    assert a.metadata == b.metadata and a.source_path == b.source_path and a.source_format == b.source_format


def _reference(path, rate_hz):
    from torquematch.index.kinematics import at_rate

    m = load_motion(path)
    return at_rate(m, rate_hz), m.n_frames, m.rate_hz


def _hdm05_as_bvh(sample_dir: Path, tmp_path: Path, rate_hz: float | None = None) -> Path:
    """An HDM05 clip (120 Hz, starts in motion) written as BVH, as the build's grown files are."""
    from torquematch.index.bvh import write_bvh

    m = load_motion(sample_dir / "hdm05" / "HDM_bd_squat1Reps_003_120.amc")
    if rate_hz is not None:
        m.rate_hz = rate_hz
    p = tmp_path / f"hdm_{m.rate_hz:g}.bvh"
    write_bvh(m, p)
    return p


def test_load_motion_at_rate_decimates_a_120_hz_bvh_to_the_bit(sample_dir: Path, tmp_path: Path, monkeypatch) -> None:
    from torquematch.index import bvh
    from torquematch.index.io import load_motion_at_rate

    path = _hdm05_as_bvh(sample_dir, tmp_path)
    converted = []
    real = bvh._plan_rotations
    monkeypatch.setattr(bvh, "_plan_rotations", lambda v, plan: converted.append(len(v)) or real(v, plan))
    got, n, rate = load_motion_at_rate(path, 30.0)
    assert converted == [got.n_frames] and got.n_frames == -(-n // 4)  # only the kept frames converted
    monkeypatch.undo()
    want, n_want, rate_want = _reference(path, 30.0)
    _same_motion_bits(got, want)
    assert (n, rate) == (n_want, rate_want) == (load_motion(path).n_frames, 120.0)


@pytest.mark.parametrize("rate_hz", [30.0, 50.0, 60.0])
def test_load_motion_at_rate_is_load_motion_then_resample(sample_dir: Path, tmp_path: Path, rate_hz) -> None:
    """At the feature rate (no resampling), interpolated (50 -> 30 Hz) or
    decimated by 2: the same motion and counts as load_motion + at_rate."""
    from torquematch.index.io import load_motion_at_rate

    path = _hdm05_as_bvh(sample_dir, tmp_path, rate_hz)
    got, n, rate = load_motion_at_rate(path, 30.0)
    want, n_want, rate_want = _reference(path, 30.0)
    _same_motion_bits(got, want)
    assert (n, rate) == (n_want, rate_want) and rate == rate_hz


@pytest.mark.parametrize("name", ["02_01.bvh", "13_11.bvh"])
def test_load_motion_at_rate_keeps_the_lead_in_rule(sample_dir: Path, name) -> None:
    """A cgspeed file blends out of the rest pose: the lead-in is dropped before
    decimating, exactly as load_motion does (the frames kept shift with it)."""
    from torquematch.index.io import load_motion_at_rate

    path = sample_dir / "cmu" / name
    got, n, rate = load_motion_at_rate(path, 30.0)
    want, n_want, rate_want = _reference(path, 30.0)
    _same_motion_bits(got, want)
    assert (n, rate) == (n_want, rate_want)


def _root_x_of_frame(text: str, k: int, value: str) -> str:
    head, frames = text.split("Frame Time:", 1)
    lines = frames.split("\n")
    vals = lines[1 + k].split(" ")
    lines[1 + k] = " ".join([value] + vals[1:])
    return head + "Frame Time:" + "\n".join(lines)


def test_load_motion_at_rate_amc_and_errors(sample_dir: Path, tmp_path: Path) -> None:
    from torquematch.index.errors import MotionFormatError
    from torquematch.index.io import load_motion_at_rate

    amc = sample_dir / "hdm05" / "HDM_bd_squat1Reps_003_120.amc"
    got, n, rate = load_motion_at_rate(amc, 30.0)
    want, n_want, rate_want = _reference(amc, 30.0)
    _same_motion_bits(got, want)
    assert (n, rate) == (n_want, rate_want)
    text = _hdm05_as_bvh(sample_dir, tmp_path).read_text()
    for case, bad in [
        ("truncated", text[: len(text) - len(text) // 3]),
        ("malformed", text.replace("\n", "\n1.2.3 ", 40)[: len(text)]),
        ("far", _root_x_of_frame(text, 5, "9999999.0")),  # a dropped frame, beyond MAX_POSITION_M
    ]:
        p = tmp_path / f"bad_{case}.bvh"
        p.write_text(bad)
        with pytest.raises(MotionFormatError) as fast:
            load_motion_at_rate(p, 30.0)
        with pytest.raises(MotionFormatError) as slow:
            load_motion(p)
        assert str(fast.value) == str(slow.value) and str(p) in str(fast.value), case
        assert case != "far" or "frame 5" in str(fast.value) and "beyond" in str(fast.value)
