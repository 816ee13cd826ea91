"""Choose retrieval settings (scaling, distance, kNN neighbour count) on the
all-in protocol, so that the leave-one-actor-out figures reported in
docs/retrieval.md are not tuned on themselves.

For each feature set and scaling: DTW of every motion against every other
(once), then every distance variant on those paths, then the mean all-in
R-precision (a) over the exhaustive ranking and (b) ranking only the kNN
candidates for several neighbour counts (the two-stage query).

Usage: tune_retrieval.py CACHE_DIR [--sets T30,P30,J30] [--scalings none,zscore,group]
       [--variants none:1:n+m,none:0:n+m,none:1:path,cca:1:path:10:0.1] [--knn 16,64,256]
A variant is spatial:velocity(0/1):norm[:cca_components:cca_reg].
CACHE_DIR holds <set>.tqm files written by `torquematch eval --cache`.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

# Small matrices: BLAS threads only fight each other on a shared 2-core machine.
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torquematch.index.search import DistanceParams, aligned_distance_batch, candidate_motions, dtw_batch  # noqa: E402
from torquematch.index.store import TorqueIndex, load_index  # noqa: E402


def parse_variant(text: str) -> DistanceParams:
    p = text.split(":")
    kw = {"spatial": p[0], "velocity": bool(int(p[1])), "norm": p[2]}
    if len(p) > 3:
        kw["n_components"] = int(p[3])
    if len(p) > 4:
        kw["reg"] = float(p[4])
    return DistanceParams(**kw)


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average of n frames along axis 0 (edges repeated)."""
    if n <= 1:
        return x
    h = n // 2
    xp = np.concatenate([np.repeat(x[:1], h, 0), x, np.repeat(x[-1:], n - 1 - h, 0)])
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), xp]), axis=0)
    return (c[n:] - c[:-n]) / n


def r_precision(dist: np.ndarray, labels: np.ndarray, candidates: list | None = None) -> float:
    """Mean all-in R-precision of an all-pairs distance matrix, the query
    itself excluded; with candidates, only each query's candidates are ranked."""
    n = len(labels)
    out = []
    for q in range(n):
        keep = np.arange(n) != q
        rel = (labels == labels[q]) & keep
        r = int(rel.sum())
        if r == 0:
            continue
        cand = np.flatnonzero(keep) if candidates is None else np.asarray(candidates[q])
        order = cand[np.argsort(dist[q, cand], kind="stable")]
        out.append(rel[order[:r]].mean())
    return float(np.mean(out))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("cache")
    ap.add_argument("--sets", default="T30,P30,J30")
    ap.add_argument("--scalings", default="none,zscore,group")
    ap.add_argument(
        "--variants", default="none:1:n+m,none:0:n+m,none:1:path,none:0:path,cca:1:path:10:0.1,cca:1:n+m:10:1.0"
    )
    ap.add_argument("--knn", default="16,64,256")
    ap.add_argument("--smooth", default="1", help="experiment: centred moving average of N frames before DTW")
    args = ap.parse_args()
    variants = [parse_variant(v) for v in args.variants.split(",")]
    knn_ks = [int(k) for k in args.knn.split(",") if k]
    for s in args.sets.split(","):
        # "T30+P30": concatenate the cached parts (the order features.py uses)
        parts = [load_index(Path(args.cache) / f"{p}.tqm") for p in s.split("+")]
        raw = parts[0]
        labels = np.array(raw.labels, dtype=object)
        feats = [np.hstack([p.motion_features(i, scaled=False) for p in parts]) for i in range(raw.n_motions)]
        config = raw.config if len(parts) == 1 else {"feature_set": s}
        for scaling, smooth in [(a, int(b)) for a in args.scalings.split(",") for b in args.smooth.split(",")]:
            t0 = time.perf_counter()
            ix = TorqueIndex.from_features(feats, raw.motions, config, scaling=scaling)
            n = ix.n_motions
            ys = [moving_average(ix.motion_features(i).astype(np.float64), smooth) for i in range(n)]
            dists = [np.zeros((n, n)) for _ in variants]
            for q in range(n):
                others = [j for j in range(n) if j != q]
                _, paths = dtw_batch(ys[q], [ys[j] for j in others])
                xas = [ys[q][p[:, 0]] for p in paths]
                yas = [ys[j][p[:, 1]] for j, p in zip(others, paths)]
                nm = np.array([len(ys[q]) + len(ys[j]) for j in others], dtype=np.float64)
                for v, d in zip(variants, dists):
                    d[q, others] = aligned_distance_batch(xas, yas, v, nm)
            cands = {
                kk: [
                    candidate_motions(ix, ys[q], kk, min_count=int((labels == labels[q]).sum()) - 1, exclude=[q])[0]
                    for q in range(n)
                ]
                for kk in knn_ks
            }
            mean_c = {kk: np.mean([len(c) for c in cands[kk]]) for kk in knn_ks}
            print(
                f"{s} scaling {scaling} smooth {smooth} ({time.perf_counter() - t0:.0f} s); mean candidates per query: "
                + ", ".join(f"knn {kk}: {mean_c[kk]:.0f}" for kk in knn_ks)
            )
            for v, d in zip(variants, dists):
                txt = (
                    f"    {v.spatial}:{int(v.velocity)}:{v.norm}"
                    + (f":{v.n_components}:{v.reg}" if v.spatial == "cca" else "")
                    + f"  exhaustive {r_precision(d, labels):.3f}"
                )
                for kk in knn_ks:
                    txt += f"  knn {kk}: {r_precision(d, labels, cands[kk]):.3f}"
                print(txt)
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
