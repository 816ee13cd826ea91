"""Choose retrieval settings (scaling, spatial alignment, CCA parameters) on
the all-in protocol, without the kNN stage (every database motion ranked), so
that the leave-one-actor-out figures reported in docs/retrieval.md are not
tuned on themselves.

Usage: tune_retrieval.py CACHE_DIR [--sets T30,P30,J30] [--scalings none,zscore,group]
CACHE_DIR holds <set>.tqm files written by `torquematch eval --cache`.
Prints mean R-precision (all-in, exhaustive) per set x scaling x variant.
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

from index.search import candidate_motions, cca_distance_batch, dtw_batch, plain_distance  # noqa: E402
from index.store import TorqueIndex, load_index  # noqa: E402

VARIANTS = [("none", None, None), ("dtwcost", None, None)] + [
    ("cca", c, r) for r in (0.01, 0.1, 0.5, 1.0) for c in (3, 10, 30)
]


def r_precision_matrix(dist: np.ndarray, labels: np.ndarray, candidates: list | None = None) -> float:
    """Mean R-precision (all-in) of an all-pairs distance matrix, diagonal
    excluded; with candidates, only each query's candidate motions are ranked."""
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
    ap.add_argument("--variants", default=None, help="comma list of names like none,dtwcost,cca:10:0.1")
    ap.add_argument("--knn", default="2,4,8,16,32")
    args = ap.parse_args()
    knn_ks = [int(k) for k in args.knn.split(",") if k]
    variants = VARIANTS
    if args.variants:
        variants = []
        for v in args.variants.split(","):
            p = v.split(":")
            variants.append((p[0], int(p[1]) if len(p) > 1 else None, float(p[2]) if len(p) > 2 else None))
    for s in args.sets.split(","):
        raw = load_index(Path(args.cache) / f"{s}.tqm")
        labels = np.array(raw.labels, dtype=object)
        feats = [raw.motion_features(i, scaled=False) for i in range(raw.n_motions)]
        for scaling in args.scalings.split(","):
            t0 = time.perf_counter()
            ix = TorqueIndex.from_features(feats, raw.motions, raw.config, scaling=scaling)
            n = ix.n_motions
            ys = [ix.motion_features(i).astype(np.float64) for i in range(n)]
            dists = {v: np.zeros((n, n)) for v in variants}
            for q in range(n):
                costs, paths = dtw_batch(ys[q], ys)
                for j, p in enumerate(paths):
                    if j == q:
                        continue
                    xa, ya = ys[q][p[:, 0]], ys[j][p[:, 1]]
                    for v in variants:
                        kind, c, r = v
                        if kind == "none":
                            dists[v][q, j] = plain_distance(xa, ya)[0]
                        elif kind == "dtwcost":
                            dists[v][q, j] = costs[j] / len(p)
                        elif kind == "dtwnm":
                            dists[v][q, j] = costs[j] / (len(ys[q]) + len(ys[j]))
                        elif kind == "s1":
                            dists[v][q, j] = plain_distance(xa, ya)[1]
                others = [j for j in range(n) if j != q]
                xas = [ys[q][paths[j][:, 0]] for j in others]
                yas = [ys[j][paths[j][:, 1]] for j in others]
                for v in variants:
                    if v[0] == "cca":
                        dists[v][q, others] = cca_distance_batch(xas, yas, v[1], v[2])
            # Candidate sets of the kNN stage for several neighbour counts.
            cands = {}
            for kk in knn_ks:
                cands[kk] = []
                for q in range(n):
                    r = int(((labels == labels[q]).sum()) - 1)
                    got, _ = candidate_motions(ix, ix.motion_features(q), kk, min_count=r, exclude=[q])
                    cands[kk].append(got)
            row = []
            for v in variants:
                txt = f"{v[0]}:{v[1]}:{v[2]} all-in R-precision exhaustive {r_precision_matrix(dists[v], labels):.3f}"
                for kk in knn_ks:
                    txt += f", knn {kk}: {r_precision_matrix(dists[v], labels, candidates=cands[kk]):.3f}"
                row.append(txt)
            print(f"{s} {scaling} ({time.perf_counter() - t0:.0f} s)")
            for line in row:
                print("   ", line)
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
