"""torquematch inspect / fk, run in-process."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from torquematch.index.io import load_motion
from torquematch.index.kinematics import forward_kinematics
from torquematch.stream.cli import main


def test_inspect_json(sample_dir: Path, capsys) -> None:
    f = sample_dir / "hdm05" / "HDM_bd_kickLFront1Reps_003_120.amc"
    assert main(["inspect", str(f), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    m = load_motion(f)
    assert rep["format"] == "asf/amc" and rep["frames"] == m.n_frames and rep["rate_hz"] == 120.0
    assert rep["length_unit_m"] == m.length_unit_m and rep["length_unit_inferred"] is False
    assert [j["name"] for j in rep["joints"]] == list(m.skeleton.names)
    assert rep["joints"][2] == {
        "name": "lfemur",
        "parent": "lhipjoint",
        "channels": ["Zrotation", "Xrotation", "Yrotation"],
        "end_site": False,
    }
    assert rep["metadata"]["label"] == "kickLFront1Reps"
    assert rep["landmarks"] is None or isinstance(rep["landmarks"], dict)


def test_inspect_text_and_user_errors(sample_dir: Path, capsys, tmp_path: Path) -> None:
    assert main(["inspect", str(sample_dir / "cmu" / "08_01.bvh")]) == 0
    out = capsys.readouterr().out
    assert "length unit: 0.01 m (inferred)" in out and "frame rate: 120 Hz" in out and "hip" in out
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT a\n{\n  OFFSET 0 0\n}\nMOTION\nFrames: 0\nFrame Time: 0.1\n")
    assert main(["inspect", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "bad.bvh, line" in err and len(err.strip().splitlines()) == 1


def test_fk_csv(sample_dir: Path, tmp_path: Path) -> None:
    f = sample_dir / "cmu" / "07_01.bvh"
    out = tmp_path / "fk.csv"
    assert main(["fk", str(f), "--csv", str(out)]) == 0
    m = load_motion(f)
    header = out.read_text().split("\n", 1)[0].split(",")
    assert header[0] == "Time" and header[1:4] == [
        f"{m.skeleton.names[0]}.X",
        f"{m.skeleton.names[0]}.Y",
        f"{m.skeleton.names[0]}.Z",
    ]
    assert len(header) == 1 + 3 * m.skeleton.n_joints
    table = np.loadtxt(out, delimiter=",", skiprows=1)
    assert table.shape == (m.n_frames, len(header))
    pos, _ = forward_kinematics(m)
    k = m.n_frames // 2
    np.testing.assert_allclose(table[k, 0], k / m.rate_hz, rtol=1e-8)
    np.testing.assert_allclose(table[k, 1:], pos[k].ravel() / m.length_unit_m, rtol=1e-8, atol=1e-6)


def test_fk_csv_amc_in_asf_units(sample_dir: Path, tmp_path: Path) -> None:
    f = sample_dir / "hdm05" / "HDM_bk_grabHighR_008_120.amc"
    asf = sample_dir / "hdm05" / "HDM_bk.asf"
    out = tmp_path / "fk.csv"
    assert main(["fk", str(f), "--skeleton", str(asf), "--csv", str(out)]) == 0
    m = load_motion(f, skeleton=asf)
    table = np.loadtxt(out, delimiter=",", skiprows=1)
    pos, _ = forward_kinematics(m)
    np.testing.assert_allclose(table[-1, 1:], pos[-1].ravel() / m.length_unit_m, rtol=1e-8, atol=1e-6)
    # file units are ASF units (1/0.45 inch = 5.64 cm): a ~1 m pelvis height reads ~18
    assert 15 < table[0, 2] < 22
