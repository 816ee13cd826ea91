"""The matcher's candidate work per feature frame at two index sizes: live patterns, new candidates,
catch-up cells, and one stream's matcher time per frame (p50 / p99 / max).

Not a test: a tool that prints measurements, noisy on a shared machine (the machine line and the load
average are printed). The held-out actor's original clips (bench_scale's pool, actor dg, in no index)
are dealt round-robin to ``--streams`` streams of raw feature frames at the index rate; every frame the
streams' kNN is searched together (``knn_many``, not counted in the matcher time) and each stream's
``StreamMatcher.push`` is timed on its own (CPU time of this process, ``time.thread_time``).

Usage: bench_candidates.py --cache /tmp/bs5 [--sizes 15000,300000] [--streams 8] [--frames 3000]
                           [--set knn_motions=8 --set max_candidates=96] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tools.bench_scale import held_out_streams  # noqa: E402
from tools.eval_stream import _parse_set  # noqa: E402
from tools.machine import machine  # noqa: E402
from torquematch.index.store import load_index  # noqa: E402
from torquematch.stream.matcher import MatcherConfig, StreamMatcher, knn_many, prepare  # noqa: E402


def _source_key(m: dict) -> str:
    return str(m.get("copy_of") or m.get("source") or m.get("name"))


def run(index, streams: list[np.ndarray], settings: dict) -> dict:
    model = prepare(index, MatcherConfig(**settings))
    ms = [StreamMatcher(model, stream=f"s{i}") for i in range(len(streams))]
    group = {}
    src = [group.setdefault(_source_key(m), len(group)) for m in index.motions]
    src = np.asarray(src)[model.patterns.motion]  # each pattern's source motion
    n_t = len(streams[0])
    live = np.zeros((len(ms), n_t), dtype=np.int32)
    sources = np.zeros_like(live)
    new = np.zeros_like(live)
    cells = np.zeros((len(ms), n_t), dtype=np.int64)
    secs = np.zeros((len(ms), n_t))
    for t in range(n_t):
        nbs = knn_many(ms, [s[t] for s in streams])
        for i, (m, s) in enumerate(zip(ms, streams)):
            c0, n0 = m.n_catchup_cells, m.n_catchup
            t0 = time.thread_time()
            m.push(t, t / index.rate_hz, s[t], neighbours=nbs[i])
            secs[i, t] = time.thread_time() - t0
            live[i, t] = len(m.bank)
            sources[i, t] = len(set(src[np.asarray(m.bank.keys, dtype=np.int64)].tolist())) if len(m.bank) else 0
            new[i, t] = m.n_catchup - n0
            cells[i, t] = m.n_catchup_cells - c0
    ms_ = secs * 1e3

    def q(a: np.ndarray) -> dict:
        return {
            "mean": round(float(a.mean()), 3),
            "p50": round(float(np.percentile(a, 50)), 3),
            "p99": round(float(np.percentile(a, 99)), 3),
            "max": round(float(a.max()), 3),
        }

    return {
        "n_poses": index.n_poses,
        "patterns": len(model.patterns),
        "frames": n_t,
        "streams": len(ms),
        "live": q(live),
        "live_sources": q(sources),
        "new_per_frame": q(new),
        "catchup_cells_per_frame": q(cells),
        "push_ms": q(ms_),
        "push_ms_total_per_frame": round(float(ms_.mean()), 4),
        # the slowest frames: (stream, frame, ms, live after, new, catch-up cells)
        "slowest": [
            (int(i), int(t), round(float(ms_[i, t]), 2), int(live[i, t]), int(new[i, t]), int(cells[i, t]))
            for i, t in zip(*np.unravel_index(np.argsort(ms_, axis=None)[::-1][:5], ms_.shape))
        ],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", type=Path, default=Path("/tmp/bs5"))
    ap.add_argument("--sizes", default="15000,300000")
    ap.add_argument("--streams", type=int, default=8)
    ap.add_argument("--frames", type=int, default=3000, help="feature frames per stream (at most)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="MatcherConfig field (repeatable)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    settings = _parse_set(a.set)
    print(machine(), f"load average {os.getloadavg()[0]:.1f}", flush=True)
    pool = load_index(next(a.cache.glob("pool-*.tqm")))
    streams = [c.astype(np.float64) for c in held_out_streams(pool, a.streams, a.frames)]
    del pool
    from torquematch.index import spring_kernel

    spring_kernel.load()  # the compiled kernel now (TORQUEMATCH_KERNEL=numpy: numpy), not mid-run
    out = {"settings": settings, "runs": []}
    for size in [int(s) for s in a.sizes.split(",")]:
        path = next(a.cache.glob(f"index-*-{size}.tqm"))
        r = run(load_index(path), streams, settings)
        r["size"] = size
        out["runs"].append(r)
        print(json.dumps(r), flush=True)
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
