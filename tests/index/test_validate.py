"""Index files whose checksum was recomputed after tampering (issue 11, item
6): each is refused with one IndexFileError line naming the file, before a
query or the daemon can trip over it, and before large allocations."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from torquematch.index import store
from torquematch.index.errors import IndexFileError
from torquematch.index.store import load_index, write_index


@pytest.fixture()
def good(tmp_path):
    rng = np.random.default_rng(0)
    feats = [rng.normal(size=(n, 6)) for n in (20, 30)]
    motions = [{"name": f"m{i}", "label": "x", "actor": "a", "source": f"m{i}.bvh", "n_frames": 4 * len(f),
                "rate_hz": 120.0} for i, f in enumerate(feats)]  # fmt: skip
    path = tmp_path / "good.tqm"
    try:
        from torquematch.index.features import FeatureConfig

        cfg = FeatureConfig()
    except ImportError:
        cfg = {"feature_set": "T30", "rate_hz": 30.0}
    write_index(path, feats, motions, cfg, scaling="zscore")
    return path


def _arrays_meta(path):
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    meta = json.loads(bytes(arrays.pop("metadata")).decode())
    return arrays, meta


def _write(path, arrays, meta, resign: bool = True):
    """An index file from arrays + metadata, with a freshly computed checksum."""
    meta = dict(meta)
    if resign:
        meta.pop("checksum_sha256", None)
        meta["checksum_sha256"] = store._checksum(arrays, meta)
    blob = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    with open(path, "wb") as fh:
        np.savez(fh, metadata=blob, **arrays)
    return path


def _tampered(good, tmp_path, mutate):
    arrays, meta = _arrays_meta(good)
    mutate(arrays, meta)
    return _write(tmp_path / "bad.tqm", arrays, meta)


def _nan(a, m):
    a["features"] = a["features"].copy()
    a["features"][7, 2] = np.nan


def _inf_offset(a, m):
    a["scale_offset"] = a["scale_offset"].copy()
    a["scale_offset"][0] = np.inf


def _zero_scale(a, m):
    a["scale_scale"] = a["scale_scale"].copy()
    a["scale_scale"][3] = 0.0


def _non_monotone(a, m):
    a["motion_start"] = np.array([0, 35, 50], dtype=np.int64)
    a["motion_start"][1] = 60


def _pose_motion(a, m):
    a["pose_motion"] = a["pose_motion"].copy()
    a["pose_motion"][5] = 99


def _empty(a, m):
    a["features"] = np.zeros((0, 6), np.float32)
    a["pose_motion"] = a["pose_frame"] = np.zeros(0, np.int32)
    a["motion_start"] = np.zeros(1, np.int64)
    m["motions"] = []


def _rate(value):
    def mutate(a, m):
        m["feature_config"]["rate_hz"] = value

    return mutate


CASES = [
    (_nan, "non-finite value at pose 7, dimension 2"),
    (_inf_offset, "scale_offset holds a non-finite"),
    (_zero_scale, "scale_scale holds a value <= 0 at dimension 3"),
    (_non_monotone, "motion_start must rise"),
    (_pose_motion, r"pose_motion\[5\] = 99"),
    (_empty, "empty index"),
    (_rate(1e-6), "not a plausible rate"),
    (_rate(1e6), "not a plausible rate"),
]


@pytest.mark.parametrize(
    "mutate,why", CASES, ids=[c[0].__name__ if c[0].__name__ != "mutate" else f"rate{i}" for i, c in enumerate(CASES)]
)
def test_resigned_bad_contents_are_refused(good, tmp_path, mutate, why):
    path = _tampered(good, tmp_path, mutate)
    with pytest.raises(IndexFileError, match=why) as err:
        load_index(path)
    assert "bad.tqm" in str(err.value) and "\n" not in str(err.value)


def test_the_good_file_loads(good):
    assert load_index(good).n_poses == 50


def _npy_header(shape, dtype="<f4") -> bytes:
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def test_a_huge_declared_shape_is_refused_before_allocating(good, tmp_path):
    out = tmp_path / "huge.tqm"
    with zipfile.ZipFile(good) as zin, zipfile.ZipFile(out, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info)
            if info.filename == "features.npy":
                data = _npy_header((10**12, 6)) + b"\0" * 64  # 24 TB declared, 64 bytes stored
            zout.writestr(info.filename, data)
    with pytest.raises(IndexFileError, match=r"declares shape \[1000000000000, 6\]"):
        load_index(out)


def test_a_zip_bomb_is_refused_from_its_directory(good, tmp_path, monkeypatch):
    from torquematch.index import validate

    monkeypatch.setattr(validate, "MAX_INFLATION", 20)  # a 4 MB bomb stands for the 2 GiB one
    out = tmp_path / "bomb.tqm"
    with zipfile.ZipFile(good) as zin, zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            data = zin.read(info)
            if info.filename == "pose_frame.npy":
                data = _npy_header((1 << 20,), "<i4") + bytes(4 << 20)
            zout.writestr(info.filename, data)
    with pytest.raises(IndexFileError, match="zip bomb"):
        load_index(out)


def test_deep_json_metadata_is_one_line(good, tmp_path):
    arrays, _ = _arrays_meta(good)
    deep = b"[" * 200_000 + b"]" * 200_000
    with open(tmp_path / "deep.tqm", "wb") as fh:
        np.savez(fh, metadata=np.frombuffer(deep, dtype=np.uint8), **arrays)
    with pytest.raises(IndexFileError, match="nested too deeply"):
        load_index(tmp_path / "deep.tqm")
