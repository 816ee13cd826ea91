"""kNN search time per single query vs database size (thesis Table 1).

Builds the pose database of every motion file under the inputs (default: the
shared HDM05 + CMU + Bandai data) for each feature set, then grows it with
synthetic copies of the real clips' features:

* time-warped copies: each clip's feature sequence resampled by linear
  interpolation along time to ``w`` times its length (w in --warps);
* mirrored copies (--mirror): left/right joints swapped at the feature level
  using ``features.feature_names``. Positions and the COM are in a heading
  frame with x to the left, so a mirror negates x; torque vectors and joint
  angles are axial vectors, so a mirror keeps their x and negates y and z.
  (An approximation of recomputing the physics on a mirrored motion; what
  matters here is that the copies are pose-like points of the same
  distribution, not exact mirror physics.)

Timing: ``index.evaluate.knn_timing``: query poses are database poses plus
Gaussian noise of 0.05 per scaled dimension, one query per call, tree built
beforehand, mean over --queries calls.

Usage: bench_knn.py [INPUT...] [--sets C3,T5,...] [--cache DIR] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from torquematch.index.cli_index import feature_data  # noqa: E402
from torquematch.index.evaluate import knn_timing  # noqa: E402
from torquematch.index.store import DEFAULT_SCALING, TorqueIndex  # noqa: E402

ALL_SETS = "C3,T5,T10,T15,T30,P15,P30,J15,J30"


def time_warp(x: np.ndarray, factor: float) -> np.ndarray:
    """x (F, D) resampled by linear interpolation to round(factor * F) frames."""
    f = len(x)
    n = max(2, int(round(factor * f)))
    t = np.linspace(0.0, f - 1.0, n)
    i0 = np.floor(t).astype(int)
    i1 = np.minimum(i0 + 1, f - 1)
    a = (t - i0)[:, None]
    return (1 - a) * x[i0] + a * x[i1]


def mirror_map(feature_set: str) -> tuple[np.ndarray, np.ndarray]:
    """(permutation, signs) so that ``x[:, perm] * signs`` is the mirrored pose."""
    from torquematch.index.features import feature_names

    names = feature_names(feature_set)
    pos = {n: i for i, n in enumerate(names)}
    perm = np.arange(len(names))
    signs = np.ones(len(names))
    for i, n in enumerate(names):
        joint, _, comp = n.partition(".")
        if joint.startswith("l_"):
            other = "r_" + joint[2:]
        elif joint.startswith("r_"):
            other = "l_" + joint[2:]
        else:
            other = joint
        perm[i] = pos[f"{other}.{comp}"]
        kind = comp[:-1] if comp[-1] in "xyz" else comp
        axis = comp[-1] if comp[-1] in "xyz" else ""
        if kind in ("p", "") and axis == "x":  # positions, COM: polar vectors
            signs[i] = -1.0
        elif kind in ("t", "j") and axis in ("y", "z"):  # torques, angles: axial vectors
            signs[i] = -1.0
    return perm, signs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    shared = REPO.parent / "shared" / "data"
    ap.add_argument("inputs", nargs="*", default=[str(shared / d) for d in ("hdm05", "cmu", "bandai")])
    ap.add_argument("--sets", default=ALL_SETS)
    ap.add_argument("--warps", default="0.7,0.8,0.9,1.1,1.25,1.4")
    ap.add_argument("--no-mirror", action="store_true")
    ap.add_argument("--queries", type=int, default=300)
    ap.add_argument("--cache", default=None)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    sets = args.sets.split(",")
    warps = [float(w) for w in args.warps.split(",") if w]
    data = feature_data(args.inputs, sets, jobs=args.jobs, cache=args.cache)
    # Growth stages: real; + 0.8x/1.25x warps + mirror; + every warp and mirror.
    stages = [
        ("real", [], False),
        ("real+warp0.8/1.25+mirror", [0.8, 1.25], True),
        ("real+all warps+mirror", warps, True),
    ]
    if args.no_mirror:
        stages = [(n.replace("+mirror", ""), w, False) for n, w, _ in stages]
    rows = []
    print(f"{'DB':<28}{'set':<6}{'poses':>9}{'k=16 ms':>10}{'k=64 ms':>10}{'build s':>9}")
    for s in sets:
        feats, recs, config = data[s]
        perm, signs = mirror_map(s)
        for name, ws, mirror in stages:
            grown = list(feats)
            for w in ws:
                grown += [time_warp(f, w) for f in feats]
            if mirror:
                grown += [g[:, perm] * signs for g in list(grown)]
            ix = TorqueIndex.from_features(
                grown, [{"name": str(i)} for i in range(len(grown))], config, scaling=DEFAULT_SCALING
            )
            t0 = time.perf_counter()
            _ = ix.tree  # build the kd-tree (lazy) inside the timing
            build_s = time.perf_counter() - t0
            ms = knn_timing(ix, ks=(16, 64), n_queries=args.queries)
            rows.append(
                {
                    "db": name,
                    "set": s,
                    "n_poses": ix.n_poses,
                    "n_motions": ix.n_motions,
                    "ms_k16": ms[16],
                    "ms_k64": ms[64],
                    "tree_build_s": build_s,
                }
            )
            print(f"{name:<28}{s:<6}{ix.n_poses:>9}{ms[16]:>10.3f}{ms[64]:>10.3f}{build_s:>9.2f}", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(
                {
                    "rows": rows,
                    "machine": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count(),
                    "python": platform.python_version(),
                    "inputs": args.inputs,
                },
                fh,
                indent=1,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
