"""``torquematch dynamics`` and ``torquematch features`` on real files."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from torquematch.index.body import JOINTS
from torquematch.index.features import FeatureConfig, batch_features, feature_names
from torquematch.index.io import load_motion
from torquematch.stream.cli import main


def test_dynamics_json(sample_dir, tmp_path, capsys):
    amc = next((sample_dir / "hdm05").glob("HDM_dg_grabHighR_*.amc"))
    out = tmp_path / "d.json"
    assert main(["dynamics", str(amc), "--mass-kg", "80", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    s, frames = doc["summary"], doc["frames"]
    assert s["body_mass_kg"] == 80.0 and s["frames"] == len(frames) and s["config"]["body_mass_kg"] == 80.0
    # grabHighR: standing throughout, the floor carries the body
    assert s["mean_vertical_grf_over_body_weight"] == pytest.approx(1.0, abs=0.05)
    assert set(s["peak_torque_nm_per_kg"]) == set(JOINTS)
    f0 = frames[0]
    assert f0["time_s"] == 0.0 and frames[1]["time_s"] == pytest.approx(1 / 30, abs=1e-6)
    assert set(f0["contacts"]) == {"l_foot", "r_foot"}
    assert f0["ground_reaction_n"][1] == pytest.approx(80 * 9.81, rel=0.05)
    assert len(f0["com_m"]) == 3 and len(f0["residual"]) == 6
    assert set(f0["torques_nm"]) == set(JOINTS) and all(len(v) == 3 for v in f0["torques_nm"].values())
    assert "frames at 30 Hz" in capsys.readouterr().out


def test_features_npy_and_csv(sample_dir, tmp_path):
    bvh = sample_dir / "cmu" / "13_11.bvh"
    npy, csv_path = tmp_path / "f.npy", tmp_path / "f.csv"
    assert main(["features", str(bvh), "--set", "T15+C3", "--out", str(npy)]) == 0
    assert main(["features", str(bvh), "--set", "T15+C3", "--rate", "30", "--out", str(csv_path)]) == 0
    x = np.load(npy, allow_pickle=False)
    ref = batch_features(load_motion(bvh), FeatureConfig(feature_set="T15+C3"))
    np.testing.assert_array_equal(x, ref)
    with open(csv_path, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == feature_names("T15+C3")
    np.testing.assert_allclose(np.array(rows[1:], dtype=float), ref, rtol=1e-8, atol=1e-9)


def test_user_errors_are_one_line(sample_dir, tmp_path, capsys):
    bvh = sample_dir / "cmu" / "02_01.bvh"
    assert main(["features", str(bvh), "--out", str(tmp_path / "f.txt")]) == 1
    assert "must end in .npy or .csv" in capsys.readouterr().err
    assert main(["features", str(bvh), "--set", "T99", "--out", str(tmp_path / "f.npy")]) == 1
    assert "unknown feature set 'T99'" in capsys.readouterr().err
    assert main(["dynamics", str(tmp_path / "missing.bvh"), "--json", str(tmp_path / "d.json")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "missing.bvh" in err
