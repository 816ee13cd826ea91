"""Does normalizing torques by body size help cross-actor retrieval?

HDM05 (../shared/data/hdm05, 189 clips of actors bd, bk, dg), leave one
actor out (index.evaluate, protocol "loao", group scaling), feature sets T30
and T30+P30, torques:

* ``N m``       as computed (every actor at the default 73 kg);
* ``N m/kg``    divided by the body mass: with one mass for every actor (HDM05
  gives none) a constant factor, which the per-group scaling removes: the
  same numbers as N m by construction (printed to show it);
* ``N m/(kg m)`` divided by mass and the actor's stature (toe-to-head span
  of the skeleton at frame 0, median over the actor's clips): torque ~ m g L,
  so this removes the lever-arm length.

Usage: tools/experiments/body_norm.py [--data DIR] [--cache FILE.npz] [--jobs N]
Prints the machine line, per-actor statures, and mean R-precision / mAP.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tools"))


def stature_m(motion) -> float:
    """Vertical span of the joints at frame 0 (toe to head joint), m."""
    from torquematch.index.kinematics import forward_kinematics_arrays

    pos = forward_kinematics_arrays(motion.skeleton, motion.local_rotations[:1], motion.local_positions_m[:1])[0][0]
    up = 1 if motion.up_axis == "y" else 2
    return float(pos[:, up].max() - pos[:, up].min())


def load(data: Path, cache: Path, jobs: int) -> tuple[list, list, list, list]:
    from torquematch.index.build import compute_features
    from torquematch.index.features import FeatureConfig
    from torquematch.index.io import load_motion

    files = sorted(data.glob("*.amc"))
    if cache.is_file():
        z = np.load(cache, allow_pickle=False)
        recs = json.loads(bytes(z["records"]).decode())
        n = len(recs)
        return [z[f"t{i}"] for i in range(n)], [z[f"p{i}"] for i in range(n)], recs, list(z["stature"])
    feats, recs, rep = compute_features([str(f) for f in files], FeatureConfig(), jobs=jobs, progress=None,
                                        feature_sets=("T30", "P30"))  # fmt: skip
    stat = [stature_m(load_motion(r["source"])) for r in recs]
    arrays = {f"t{i}": f["T30"] for i, f in enumerate(feats)} | {f"p{i}": f["P30"] for i, f in enumerate(feats)}
    np.savez(cache, records=np.frombuffer(json.dumps(recs).encode(), dtype=np.uint8), stature=np.array(stat), **arrays)
    return [f["T30"] for f in feats], [f["P30"] for f in feats], recs, stat


def main() -> int:
    from machine import machine

    from torquematch.index.evaluate import evaluate
    from torquematch.index.features import FeatureConfig

    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "hdm05")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/torquematch_body_norm.npz"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--knn", type=int, default=256)
    args = ap.parse_args()
    print(machine())
    t, p, recs, stat = load(args.data, args.cache, args.jobs)
    actors = sorted({r["actor"] for r in recs})
    per_actor = {a: float(np.median([s for s, r in zip(stat, recs) if r["actor"] == a])) for a in actors}
    print(
        "stature proxy (toe-to-head span at frame 0, median per actor):",
        ", ".join(f"{a} {h:.3f} m" for a, h in per_actor.items()),
    )
    mass = FeatureConfig().body_mass_kg
    norms = {"N m": lambda T, h: T, "N m/kg": lambda T, h: T / mass, "N m/(kg m)": lambda T, h: T / (mass * h)}
    for fs in ("T30", "T30+P30"):
        for name, f in norms.items():
            feats = []
            for i, r in enumerate(recs):
                tt = f(np.asarray(t[i], dtype=np.float64), per_actor[r["actor"]])
                feats.append(tt if fs == "T30" else np.concatenate([tt, p[i]], axis=1))
            res = evaluate(feats, recs, FeatureConfig(feature_set=fs), protocol="loao", knn_k=args.knn, progress=None)
            print(
                f"{fs:8s} {name:11s} mean R-precision {res.mean_r_precision:.4f}  mAP {res.mean_average_precision:.4f}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
