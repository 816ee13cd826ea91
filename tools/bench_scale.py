"""The daemon at real scale (issue 9): indexes of 10k, 50k, 300k (1M) poses.

Not a test: a tool that prints measurements, noisy on a shared machine (the
machine line and the load average are printed with them).

1. ``pool``: every clip under the inputs (default ../shared/data) and its
   motion-level copies (``index.augment``: time-warped at --warps factors
   spread over 0.8-1.25x, left/right-mirrored, mirrored and warped), each copy
   through the whole physics pipeline. Cached as one .tqm under --cache
   (rebuilt when the inputs, warps or config change); prints physics poses/s.
2. ``sizes``: indexes of the first N poses of the pool for each --sizes N
   (originals first, then whole variants in a fixed shuffled order of the
   augment tags, so a small index is mostly real clips),
   cached under --cache; prints assembly time, file size, load time, RSS.
3. ``knn``: every search method of ``index.neighbours`` at every size: build
   (prepare) time, memory, query time for one query and for batches of
   8/32/64 (one query per live stream), recall@16 against exact cKDTree.
   Queries are poses of held-out clips (actor dg's originals, not in the
   index, with their copies excluded too), so they are real poses that are not
   exact hits.
3b. ``knnstream``: the kNN as live streams ask it: the held-out clips as --streams
   streams of consecutive feature frames, one frame per stream per call, for
   the variants of STREAM_VARIANTS (warm start from the previous frame,
   leafsize, eps, a kd-tree over the principal axes) beside exact and the
   default; ms per query, recall@16 and motion recall against exact.
4. ``serve``: `torquematch serve` from spawn to its ready line, and its RSS.
5. ``throughput``: feature frames/s one core sustains in-process with 1/8/32/64
   streams (held-out clips, 120 Hz input), peers at 8 streams: exact cKDTree
   (today's floor) and ``all_patterns=True`` (no gating).
6. ``latency``: p50/p99 frame in -> feature report out through ZeroMQ at 8
   real-time streams (tools/bench_stream.py's client), with phase-aligned
   senders (every stream's feature frame in the same instant, the worst case)
   and with spread ones (stream i is i mod 4 input frames late); ``--latency-phases``.
   The daemon runs serve's defaults (reports published as made, ``--gc freeze``) and
   publishes on PUB only (no ``--jsonl``); the client's own collector is off while it sends.
7. ``accuracy``: live recognition of the held-out actor's clips (one stream,
   in-process), the peers at the largest size.

Usage: bench_scale.py [INPUT...] [--sizes 10000,50000,300000] [--warps 10]
                      [--only pool,sizes,knn,knnstream] [--streams 8] [--cache DIR] [--json OUT]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

# As the CLI (serve) does, before numpy loads: one BLAS thread. A BLAS pool on 2 shared cores
# doubled the CPU time of the in-process throughput (catch-up replays are small matrix products);
# OPENBLAS_NUM_THREADS=2 in the environment measures that way again.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

from machine import machine  # noqa: E402

from torquematch.index import neighbours, spring_kernel  # noqa: E402
from torquematch.index.augment import augmented_features  # noqa: E402
from torquematch.index.build import list_inputs, store_search_cover  # noqa: E402
from torquematch.index.features import FeatureConfig  # noqa: E402
from torquematch.index.matching import compute_matching  # noqa: E402
from torquematch.index.store import FORMAT_VERSION, TorqueIndex, config_to_dict, load_index, save_index  # noqa: E402
from torquematch.stream.matcher import MatcherConfig  # noqa: E402

HELD_OUT_ACTOR = "dg"
K = 16
TIMED_QUERIES = 512  # query poses per timing pass (recall uses all --queries)


def say(*a: Any) -> None:
    print(*a, flush=True)


def rss_mb() -> float:
    """Current resident set size, MB (from /proc; peak as a fallback)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def warp_factors(n: int) -> list[float]:
    """n duration factors spread geometrically over 0.8-1.25, 1.0 left out."""
    if n <= 0:
        return []
    f = np.geomspace(0.8, 1.25, n + 1 if n % 2 == 0 else n + 2)
    f = [float(x) for x in f if abs(x - 1.0) > 1e-6]
    return f[:n]


# ---------------------------------------------------------------------------
# Measurements


class Ctx:
    """What the measurements share: arguments, the pool, the indexes per size."""

    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.cache = Path(args.cache)
        self.cache.mkdir(parents=True, exist_ok=True)
        self.config = FeatureConfig()
        self.pool: TorqueIndex | None = None
        self.indexes: dict[int, TorqueIndex] = {}
        self.paths: dict[int, Path] = {}
        self.results: dict[str, Any] = {"machine": machine()}


def measure_pool(ctx: Ctx) -> None:
    args = ctx.args
    files = [p for p, _ in list_inputs(args.inputs)]
    warps = warp_factors(args.warps)
    key = hashlib.sha256(
        json.dumps(
            [[str(f) for f in files], warps, config_to_dict(ctx.config), FORMAT_VERSION], sort_keys=True
        ).encode()
    ).hexdigest()[:12]
    path = ctx.cache / f"pool-{key}.tqm"
    if path.exists():
        t0 = time.perf_counter()
        ctx.pool = load_index(path)
        info = ctx.pool.metadata.get("build", {})
        say(
            f"pool: cached {path} ({ctx.pool.n_poses} poses, {ctx.pool.n_motions} motions), "
            f"loaded in {time.perf_counter() - t0:.1f} s; built at {info.get('poses_per_s', '?')} poses/s"
        )
        ctx.results["pool"] = {"cached": True, "n_poses": ctx.pool.n_poses, **info}
        return
    say(
        f"pool: {len(files)} files x {2 * (1 + len(warps))} variants (warps {', '.join(f'{w:.3f}' for w in warps)}, "
        f"mirrored), jobs {args.jobs} ..."
    )
    t0 = time.perf_counter()
    # Held-out actor's clips are queries only: no copies of them are computed.
    held = [f for f in files if f.name.startswith(f"HDM_{HELD_OUT_ACTOR}_")]
    grown = [f for f in files if f not in held]
    prog = sys.stdout  # a line every 10 files
    feats, recs, skipped = augmented_features(grown, ctx.config, warps=warps, jobs=args.jobs, progress=prog)
    f2, r2, s2 = augmented_features(held, ctx.config, warps=(), mirrored=False, jobs=args.jobs, progress=prog)
    feats, recs, skipped = feats + f2, recs + r2, skipped + s2
    secs = time.perf_counter() - t0
    n = int(sum(len(f) for f in feats))
    for p, r in skipped:
        say(f"  skipped {p}: {r}")
    info = {
        "seconds": round(secs, 1),
        "poses_per_s": round(n / secs),
        "n_files": len(files),
        "n_skipped": len(skipped),
        "warps": warps,
        "jobs": args.jobs,
    }
    ctx.pool = TorqueIndex.from_features(feats, recs, ctx.config)
    save_index(ctx.pool, path, build_info=info)
    say(f"pool: {n} poses, {len(recs)} motions in {secs:.1f} s = {n / secs:.0f} poses/s (physics, {args.jobs} jobs)")
    ctx.results["pool"] = {"cached": False, "n_poses": n, **info}


def _order(pool: TorqueIndex) -> list[int]:
    """Motion order for growing an index: originals, then whole variants (every
    clip's copy with one augment tag) in a fixed shuffled order of the tags,
    so that a mid-sized index mixes mirrored and warped copies; held-out-actor
    originals are kept out (they are the queries)."""
    tags = sorted({str(m.get("augment")) for m in pool.motions if m.get("augment") is not None})
    rank = {t: r for r, t in enumerate(np.random.default_rng(0).permutation(tags))}
    keyed = []
    for i, m in enumerate(pool.motions):
        if m.get("actor") == HELD_OUT_ACTOR:
            continue
        t = m.get("augment")
        keyed.append((-1 if t is None else rank[str(t)], i))
    return [i for _, i in sorted(keyed)]


def measure_sizes(ctx: Ctx) -> None:
    assert ctx.pool is not None
    order = _order(ctx.pool)
    counts = np.diff(ctx.pool.motion_start)
    cum = np.cumsum(counts[order])
    rows = []
    for size in ctx.args.sizes:
        if size > cum[-1]:
            say(
                f"size {size}: the pool has only {int(cum[-1])} poses outside actor {HELD_OUT_ACTOR}; "
                f"raise --warps (skipped)"
            )
            continue
        take = order[: int(np.searchsorted(cum, size)) + 1]
        # o2: _order v2, f2: index format 2
        path = ctx.cache / f"index-{ctx.pool.metadata['checksum_sha256'][:8]}-o2-f2-{size}.tqm"
        t0 = time.perf_counter()
        t_match = None
        if not path.exists():
            idx = ctx.pool.subset(take)
            t1 = time.perf_counter()
            idx.matching = compute_matching(idx, MatcherConfig().model_settings())  # what `build` stores
            t_match = time.perf_counter() - t1
            t_cover = store_search_cover(idx)  # the kNN cover, as `build` stores it
            save_index(idx, path, build_info={"matching_s": round(t_match, 2), "cover_s": round(t_cover, 2)})
        t_build = time.perf_counter() - t0
        rss0 = rss_mb()
        t0 = time.perf_counter()
        idx = load_index(path)
        t_load = time.perf_counter() - t0
        ctx.indexes[size] = idx
        ctx.paths[size] = path
        if t_match is None:
            t_match = idx.metadata.get("build", {}).get("matching_s")
        row = {
            "size": size,
            "matching_s": t_match,
            "n_poses": idx.n_poses,
            "n_motions": idx.n_motions,
            "assemble_s": round(t_build, 2),
            "file_mb": round(path.stat().st_size / 2**20, 1),
            "load_s": round(t_load, 3),
            "rss_mb": round(rss_mb(), 1),
            "load_rss_mb": round(rss_mb() - rss0, 1),
        }
        rows.append(row)
        say(
            f"size {size}: {idx.n_poses} poses, {idx.n_motions} motions; matcher patterns and calibration "
            f"{t_match} s; assemble+save {t_build:.2f} s, "
            f"file {row['file_mb']} MB, load {t_load:.3f} s, RSS {row['rss_mb']} MB (+{row['load_rss_mb']})"
        )
    ctx.results["sizes"] = rows


def _queries(ctx: Ctx, idx: TorqueIndex, n: int) -> np.ndarray:
    """n scaled poses of held-out-actor originals (not in any index)."""
    assert ctx.pool is not None
    held = [i for i, m in enumerate(ctx.pool.motions) if m.get("actor") == HELD_OUT_ACTOR and m.get("augment") is None]
    raw = np.concatenate([ctx.pool.motion_features(i, scaled=False) for i in held])
    pick = np.random.default_rng(0).choice(len(raw), size=min(n, len(raw)), replace=False)
    return idx.scale_features(raw[pick])


def _time_queries(s: neighbours.Searcher, q: np.ndarray, batch: int, budget_s: float) -> float:
    """Mean ms per query pose, asking ``batch`` poses per call, over the first
    TIMED_QUERIES poses of q; the best of as many such passes as fit in
    budget_s (at least one). The mean, because query costs are heavy-tailed
    (a pose far from the data visits many leaves) and a stream pays the mean;
    the best pass, because on a shared machine the rest measures the load."""
    q = q[:TIMED_QUERIES]
    n = len(q) // batch * batch
    s.query(q[:batch], K)  # warm up
    best, t_start = np.inf, time.perf_counter()
    while True:
        t0 = time.perf_counter()
        for i in range(0, n, batch):
            s.query(q[i : i + batch], K)
        best = min(best, time.perf_counter() - t0)
        if time.perf_counter() - t_start > budget_s:
            break
    return best / n * 1e3


def _motion_recall(pose_motion: np.ndarray, found: np.ndarray, exact: np.ndarray) -> float:
    """Mean fraction of the motions owning a query's exact neighbours that own
    one of its found neighbours (what gates SPRING's patterns)."""
    hits = total = 0
    for f, e in zip(pose_motion[found], pose_motion[exact]):
        want = np.unique(e)
        hits += len(np.intersect1d(want, f))
        total += len(want)
    return hits / max(total, 1)


def measure_knn(ctx: Ctx) -> None:
    rows = []
    methods = neighbours.benchmark_methods()
    for size, idx in sorted(ctx.indexes.items()):
        q = _queries(ctx, idx, ctx.args.queries)
        data = idx.scaled
        exact_idx = None
        say(
            f"\nkNN at {idx.n_poses} poses, {idx.n_dims}-D, k = {K}, {len(q)} held-out query poses "
            f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)"
        )
        say(
            f"{'method':<34} {'build s':>8} {'load s':>7} {'MB':>7} {'1 q ms':>8} {'8 ms/q':>8} {'32 ms/q':>8} "
            f"{'64 ms/q':>8} {'recall':>7} {'motions':>7}"
        )
        for name, make in methods:
            try:
                rss0 = rss_mb()
                t0 = time.perf_counter()
                s = make(data)
                t_build = time.perf_counter() - t0
                mem = max(s.nbytes / 2**20, rss_mb() - rss0)
            except neighbours.MissingDependency as exc:
                say(f"{name:<34} skipped: {exc}")
                continue
            _, found = s.query(q, K)
            if exact_idx is None:
                exact_idx = found  # the first method is exact cKDTree
            recall = neighbours.recall_at_k(found, exact_idx)
            mrecall = _motion_recall(idx.pose_motion, found, exact_idx)
            times = {b: _time_queries(s, q, b, ctx.args.budget) for b in (1, 8, 32, 64)}
            t_load = None
            if hasattr(s, "to_bytes"):  # a graph that is stored rather than rebuilt: time the load
                blob = s.to_bytes()
                t0 = time.perf_counter()
                type(s).from_bytes(data, blob, ef_search=s.index.hnsw.efSearch)
                t_load = time.perf_counter() - t0
            row = {
                "size": size,
                "n_poses": idx.n_poses,
                "method": name,
                "build_s": round(t_build, 3),
                "load_s": None if t_load is None else round(t_load, 3),
                "memory_mb": round(mem, 1),
                "recall16": round(recall, 4),
                "motion_recall16": round(mrecall, 4),
                **{f"ms_per_query_b{b}": round(t, 4) for b, t in times.items()},
            }
            rows.append(row)
            load = f"{t_load:7.3f}" if t_load is not None else f"{'-':>7}"
            say(
                f"{name:<34} {t_build:8.3f} {load} {mem:7.1f} {times[1]:8.4f} {times[8]:8.4f} {times[32]:8.4f} "
                f"{times[64]:8.4f} {recall:7.4f} {mrecall:7.4f}"
            )
            del s
    ctx.results["knn"] = rows


#: (label, build params, warm start): the kNN variants of ``knnstream``; the first is the
#: exact reference. Leaf size 16 (scipy's) unless named; the matcher's default is the two-level
#: cover search (MatcherConfig.search "cover"), before it eps 0.5 at leaf size 32, chosen on these rows.
_L16 = {"leafsize": 16}
STREAM_VARIANTS: list[tuple[str, dict, str | None]] = [
    ("exact cKDTree", {"method": "exact", **_L16}, None),
    ("eps 0.5 leafsize 16", {"method": "eps", "eps": 0.5, **_L16}, None),
    ("exact, warm bound", {"method": "exact", **_L16}, "bound"),
    ("eps 0.5, warm bound", {"method": "eps", "eps": 0.5, **_L16}, "bound"),
    ("eps 0.5 + successors", {"method": "eps", "eps": 0.5, **_L16}, "merge"),
    ("eps 0.75", {"method": "eps", "eps": 0.75, **_L16}, None),
    ("eps 1", {"method": "eps", "eps": 1.0, **_L16}, None),
    ("eps 1 + successors", {"method": "eps", "eps": 1.0, **_L16}, "merge"),
    ("leafsize 32, eps 0.5 (the old default)", {"method": "eps", "eps": 0.5, "leafsize": 32}, None),
    ("leafsize 64, eps 0.5", {"method": "eps", "eps": 0.5, "leafsize": 64}, None),
    ("rotated, eps 0.5", {"method": "eps", "eps": 0.5, "rotate": True, **_L16}, None),
    ("rotated, eps 0.6", {"method": "eps", "eps": 0.6, "rotate": True, **_L16}, None),
    ("rotated, eps 0.75", {"method": "eps", "eps": 0.75, "rotate": True, **_L16}, None),
    ("rotated, eps 0.75 + successors", {"method": "eps", "eps": 0.75, "rotate": True, **_L16}, "merge"),
    ("rotated, leafsize 32, eps 0.75", {"method": "eps", "eps": 0.75, "rotate": True, "leafsize": 32}, None),
    ("rotated, eps 1", {"method": "eps", "eps": 1.0, "rotate": True, **_L16}, None),
    ("rotated, eps 1 + successors", {"method": "eps", "eps": 1.0, "rotate": True, **_L16}, "merge"),
    ("rotated, eps 1.25 + successors", {"method": "eps", "eps": 1.25, "rotate": True, **_L16}, "merge"),
    # two-level: a kd-tree over the groups of a cover, expanded to members (docs/retrieval.md 5b.2, 5b.3);
    # the default: the matcher's (MatcherConfig.search_reps 32, search_reps_eps 1) on the default cover
    # (build.store_search_cover: greedy radius 0.5, cap 32, not refined), the tree over the representatives
    ("cover k'32 eps1 (the default)", {"method": "cover", "reps_k": 32, "eps": 1.0}, None),
    # the refined cover (greedy radius 1, 4 k-means passes), the tree over the group means
    ("cover r1 refine 4 k'32 eps1", {"method": "cover", "radius": 1.0, "refine": 4, "reps_k": 32, "eps": 1.0}, None),
    ("cover k'24 eps1", {"method": "cover", "reps_k": 24, "eps": 1.0}, None),
    ("cover k'16 eps1", {"method": "cover", "reps_k": 16, "eps": 1.0}, None),
    ("cover k'32 eps1.25", {"method": "cover", "reps_k": 32, "eps": 1.25}, None),
    ("cover r0.5 refine 4 k'24 eps1", {"method": "cover", "radius": 0.5, "refine": 4, "reps_k": 24, "eps": 1.0}, None),
    ("cover r1.5 refine 4 k'24 eps1", {"method": "cover", "radius": 1.5, "refine": 4, "reps_k": 24, "eps": 1.0}, None),
    (
        "cover r0.5 greedy, means k'32",
        {"method": "cover", "radius": 0.5, "refine": 0, "reps_k": 32, "eps": 1.0, "centers": "mean"},
        None,
    ),
    ("cover k'24 eps1 bound 4.5", {"method": "cover", "reps_k": 24, "eps": 1.0, "bound": 4.5}, None),
    ("cover, certified (exact)", {"method": "cover", "certify": True}, None),
]


def held_out_streams(pool: TorqueIndex, n_streams: int, frames: int | None = None) -> list[np.ndarray]:
    """n_streams raw feature streams (T, D): the held-out actor's original clips of the pool dealt
    round-robin, each stream its clips one after another (as a live stream plays them), cut to
    the shortest stream's length T (and to ``frames``)."""
    held = [i for i, m in enumerate(pool.motions) if m.get("actor") == HELD_OUT_ACTOR and m.get("augment") is None]
    clips = [pool.motion_features(i, scaled=False) for i in held]
    cat = [np.concatenate(clips[j::n_streams]) for j in range(n_streams)]
    t = min(min(len(c) for c in cat), frames if frames is not None else np.inf)
    return [c[: int(t)] for c in cat]


def _stream_queries(ctx: Ctx, idx: TorqueIndex, n_streams: int) -> np.ndarray:
    """(n_streams, T, D) scaled feature frames of ``held_out_streams``."""
    assert ctx.pool is not None
    return np.stack([idx.scale_features(c).astype(np.float64) for c in held_out_streams(ctx.pool, n_streams)])


def _run_streams(
    s: Any, warm: str | None, q: np.ndarray, per_call: int, calls: list[float] | None = None
) -> tuple[float, np.ndarray]:
    """(CPU seconds, found (S, T, K)): every frame of the streams q (S, T, D) in time order,
    ``per_call`` streams' frames per search call (the daemon's batch), the warm variants
    carrying each stream's last neighbours; ``calls`` gets each call's CPU seconds."""
    n_s, n_t, _ = q.shape
    found = np.empty((n_s, n_t, K), dtype=np.int64)
    clock = time.process_time  # CPU time of this process: on a shared machine steadier than wall time
    t0 = clock()
    for a in range(0, n_s, per_call):
        rows = slice(a, min(a + per_call, n_s))
        prev = None
        for t in range(n_t):
            c0 = clock()
            _, nb = s.query(q[rows, t], K) if warm is None or prev is None else s.query_warm(q[rows, t], K, prev)
            if calls is not None:
                calls.append(clock() - c0)
            found[rows, t] = nb
            prev = nb
    return clock() - t0, found


#: covers already computed, (id(features), radius, cap) -> (reps, rep_of): one per setting per size
_COVERS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def _build_variant(idx: TorqueIndex, params: dict) -> Any:
    """A searcher of one STREAM_VARIANTS row; covers are computed once per (radius, cap, refine)."""
    p = dict(params)
    method = p.pop("method")
    if method == "cover":
        key = (
            id(idx.scaled),
            p.pop("radius", neighbours.COVER_RADIUS),
            p.pop("cap", neighbours.COVER_CAP),
            p.pop("refine", neighbours.COVER_REFINE),
        )
        if key not in _COVERS:
            t0 = time.perf_counter()
            _COVERS[key] = neighbours.cover_poses(idx.scaled, key[1], key[2], refine=key[3])
            say(f"  (cover radius {key[1]:g} cap {key[2]} refine {key[3]}: {len(_COVERS[key][0])} groups of "
                f"{idx.n_poses} poses, {time.perf_counter() - t0:.1f} s)")  # fmt: skip
        p.update(cover=_COVERS[key], radius=key[1], cap=key[2], refine=key[3])
    return neighbours.build(idx.scaled, method, **p)


def measure_knn_streams(ctx: Ctx) -> None:
    """kNN of live streams: the held-out clips as --streams streams of consecutive feature
    frames, one frame per stream per call (and one stream per call), each variant's CPU ms
    per query (best pass) and its recall@16 / motion recall against exact; "same" is the share of frames
    whose neighbour set equals the exact one."""
    rows = []
    n_s = ctx.args.streams
    for size, idx in sorted(ctx.indexes.items()):
        q = _stream_queries(ctx, idx, n_s)
        n_q = q.shape[0] * q.shape[1]
        say(
            f"\nkNN of {n_s} live streams at {idx.n_poses} poses: {q.shape[1]} consecutive held-out frames each, "
            f"k = {K} (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)"
        )
        say(f"{'variant':<34} {'build s':>8} {'1 str ms/q':>10} {f'{n_s} str ms/q':>10} {'x exact':>8} {'recall':>7} "
            f"{'motions':>7} {'same':>6} {'p99 call':>8} {'max call':>8} {'top1% share':>5}")  # fmt: skip
        exact, t_exact = None, None
        pick = [w for w in (ctx.args.knn_variants or "").split(",") if w]
        for name, params, warm in STREAM_VARIANTS:
            if exact is not None and pick and not any(w in name for w in pick):
                continue
            t0 = time.perf_counter()
            s = _build_variant(idx, params)
            if warm is not None:
                s = neighbours.WarmStart(s, idx.motion_start, bound=warm == "bound")
            t_build = time.perf_counter() - t0
            times = {}
            calls: list[float] = []
            for per_call in (1, n_s):  # best of passes within the budget: the rest measures the load
                best, t_start = np.inf, time.perf_counter()
                while True:
                    secs, found = _run_streams(s, warm, q, per_call, calls if per_call == n_s else None)
                    best = min(best, secs)
                    if time.perf_counter() - t_start > ctx.args.budget:
                        break
                times[per_call] = best / n_q * 1e3
            flat = found.reshape(-1, K)
            if exact is None:
                exact, t_exact = flat, times
            recall = neighbours.recall_at_k(flat, exact)
            mrecall = _motion_recall(idx.pose_motion, flat, exact)
            same = float(np.mean([set(a) == set(b) for a, b in zip(flat, exact)]))
            speed = t_exact[n_s] / times[n_s]
            # the tail of the batched calls (every pass pooled): ms, and the slowest 1 %'s share of the time
            c = np.sort(np.asarray(calls)) * 1e3
            p99, c_max, top = (
                float(np.percentile(c, 99)),
                float(c[-1]),
                float(c[-max(1, len(c) // 100) :].sum() / c.sum()),
            )
            rows.append({
                "size": size, "n_poses": idx.n_poses, "variant": name, "streams": n_s, "frames": int(q.shape[1]),
                "build_s": round(t_build, 3), "ms_per_query_1": round(times[1], 4),
                f"ms_per_query_{n_s}": round(times[n_s], 4), "speedup_vs_exact": round(speed, 2),
                "recall16": round(recall, 4), "motion_recall16": round(mrecall, 4), "same_as_exact": round(same, 4),
                "call_p99_ms": round(p99, 3), "call_max_ms": round(c_max, 3), "top1pct_share": round(top, 3),
            })  # fmt: skip
            say(f"{name:<34} {t_build:8.3f} {times[1]:10.4f} {times[n_s]:10.4f} {speed:7.1f}x {recall:7.4f} "
                f"{mrecall:7.4f} {same:6.3f} {p99:8.2f} {c_max:8.2f} {top:5.2f}")  # fmt: skip
            del s
    ctx.results["knnstream"] = rows


def _held_out_clips(ctx: Ctx) -> list:
    """Actor dg's original clips (never in an index), as motions, in file order."""
    from torquematch.index.io import load_motion

    files = sorted(p for p, _ in list_inputs(ctx.args.inputs) if p.name.startswith(f"HDM_{HELD_OUT_ACTOR}_"))
    return [load_motion(p) for p in files]


def _peers(ctx: Ctx) -> list[tuple[str, dict]]:
    """(name, MatcherConfig fields): the default, exact cKDTree (today's floor), the kd-tree eps 0.5
    (the default before the cover search) and no gating."""
    return [
        ("default", {}),
        ("exact kd-tree", {"search": "exact"}),
        ("kd-tree eps 0.5", {"search": "eps", "search_eps": 0.5}),
        ("all_patterns", {"all_patterns": True}),
    ]


def _spawn_serve(path: Path) -> tuple[float, float | None, str]:
    """One `torquematch serve` from spawn to its ready line: (seconds, RSS MB then, the line)."""
    import subprocess

    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "torquematch.stream.cli", "serve", "--index", str(path)]
        + ["--zmq-in", "tcp://127.0.0.1:0", "--pub", "tcp://127.0.0.1:0", "--no-vmc", "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        ready_s = time.perf_counter() - t0
        with open(f"/proc/{proc.pid}/status") as f:
            rss = next((int(x.split()[1]) / 1024 for x in f if x.startswith("VmRSS:")), None)
    finally:
        proc.terminate()
        proc.wait(30)
    return ready_s, rss, line


def measure_serve(ctx: Ctx, runs: int = 3) -> None:
    """`torquematch serve` from spawn to its ready line (index load + matcher prepare), and its RSS then.
    ``runs`` spawns per index: the first one (its files maybe not in the page cache yet, as after a
    reboot) and the median of all, which is what a restart on a running machine takes."""
    rows = []
    say(f"\nserve: spawn -> ready line ({runs} spawns per index: the first, the median and the range)")
    for size, path in sorted(ctx.paths.items()):
        spawns = [_spawn_serve(path) for _ in range(max(1, runs))]
        times = [t for t, _, _ in spawns]
        rss = spawns[-1][1]
        ok = all(" ready" in line for _, _, line in spawns)  # "torquematch serve: ready zmq_in=..."
        med = float(np.median(times))
        rows.append(
            {
                "size": size,
                "ready_s": round(med, 2),
                "first_s": round(times[0], 2),
                "min_s": round(min(times), 2),
                "max_s": round(max(times), 2),
                "rss_mb": rss and round(rss, 1),
                "ok": ok,
            }
        )
        bad = "" if ok else f" (not ready: {[line for _, _, line in spawns if ' ready' not in line][0]!r})"
        say(
            f"  {size:>8} poses: ready after {med:.2f} s (median; first {times[0]:.2f} s, "
            f"range {min(times):.2f}-{max(times):.2f}), RSS {rss or 0:.0f} MB{bad}"
        )
    ctx.results["serve"] = rows


def _throughput(
    path: Path,
    clips: list,
    n_streams: int,
    matcher: dict,
    frames_per_stream: int,
    keep_reports: bool = False,
    emit: bool = False,
) -> dict:
    """Input and feature frames per second one core sustains (no sockets), the streams interleaved frame by
    frame, each cut to ``frames_per_stream`` input frames, handled as the server's poll loop does: batches
    of ``SocketSettings.batch`` messages through ``Daemon.handle_batch``. ``keep_reports``: also return
    every report under "reports" (tools/bench_kernel.py compares them between kernels and checkouts).
    ``emit``: the reports handed out frame by frame (``handle_batch(..., emit)``, what the server does)."""
    from torquematch.stream import codec
    from torquematch.stream.daemon import Daemon
    from torquematch.stream.replay import stream_messages
    from torquematch.stream.server import SocketSettings

    index = load_index(path)
    d = Daemon(index, matcher_config=MatcherConfig(**matcher))
    d.prepare()
    # what serve's on_ready does: the compiled kernels and the kNN's grouped copy (36 MB at 300k, 120 MB
    # at 1M) are made here, outside the timing, not inside the first measured query
    d.warm_compiled()
    spring_kernel.load()
    per = []
    for i in range(n_streams):
        msgs = []
        # one clip per stream, repeated: the hello never changes (a changed hello restarts a stream)
        clip = clips[i % len(clips)]
        for m in stream_messages([clip] * (frames_per_stream // clip.n_frames + 1), f"s{i}"):
            if m["type"] == "frame" and len(msgs) > frames_per_stream:
                break
            msgs.append(codec.encode(m))
        per.append(msgs)
    for s in per:  # the hellos, outside the timing
        d.handle_bytes(s[0])
    seq = [b for group in zip(*[s[1:] for s in per]) for b in group]
    feats0 = sum(st.features_out for st in d.streams.values())
    batch = SocketSettings().batch
    out: list = []
    t, cpu = time.perf_counter(), time.process_time()
    sink = (out.extend if keep_reports else lambda reps: None) if emit else None
    for i in range(0, len(seq), batch):
        reps = d.handle_batch(seq[i : i + batch], sink) if emit else d.handle_batch(seq[i : i + batch])
        if keep_reports:
            out.extend(reps)
    wall, cpu = time.perf_counter() - t, time.process_time() - cpu
    feats = sum(st.features_out for st in d.streams.values()) - feats0
    res = {
        "input_fps": len(seq) / wall,
        "feature_fps": feats / wall,
        "ms_per_feature": 1e3 * wall / max(feats, 1),
        # CPU time of this process: the steadier figure on a shared machine
        "feature_per_cpu_s": feats / max(cpu, 1e-9),
        "cpu_ms_per_feature": 1e3 * cpu / max(feats, 1),
    }
    if keep_reports:
        res["reports"] = out
    return res


def measure_throughput(ctx: Ctx) -> None:
    clips = _held_out_clips(ctx)[:8]
    rows = []
    say("\nthroughput at saturation, one core, in-process (Daemon.handle_batch): 120 Hz input, features at 30 Hz")
    say(
        f"{'poses':>8} {'matcher':<14} {'streams':>7} {'input fr/s':>11} {'feature fr/s':>12} {'ms/feature':>10} "
        f"{'feature fr/CPU s':>16}"
    )
    for size, path in sorted(ctx.paths.items()):
        for name, cfg in _peers(ctx):
            counts = (1, 8, 32, 64) if name == "default" else (8,)
            for n in counts:
                per_stream = max(240, ctx.args.frames // n)
                r = _throughput(path, clips, n, cfg, per_stream)
                rows.append({"size": size, "matcher": name, "streams": n, **r})
                say(
                    f"{size:>8} {name:<14} {n:>7} {r['input_fps']:>11.0f} {r['feature_fps']:>12.0f} "
                    f"{r['ms_per_feature']:>10.2f} {r['feature_per_cpu_s']:>16.0f}"
                )
    ctx.results["throughput"] = rows


def measure_latency(ctx: Ctx) -> None:
    from bench_stream import bench_latency, latency_lines

    clips = _held_out_clips(ctx)[:8]
    rows = []
    say("\nlatency through ZeroMQ, 8 real-time 120 Hz streams, frame in -> feature report out")
    phases = [p for p in ctx.args.latency_phases.split(",") if p]
    for size, path in sorted(ctx.paths.items()):
        for phase in phases:  # sync: every stream's feature frame at one instant; spread: i mod 4 frames late
            r = bench_latency(path, clips, 8, ctx.args.latency_s, phase=phase)
            rows.append({"size": size, "phase": phase, **r})
            say(
                f"  {size:>8} poses, senders {phase}: p50 {r['p50_ms']:.1f} ms, p99 {r['p99_ms']:.1f} ms, "
                f"max {r['max_ms']:.1f} ms ({r['received']} of {r['expected']} feature frames)"
            )
            for line in latency_lines(r):
                say(line)
    ctx.results["latency"] = rows


def measure_accuracy(ctx: Ctx) -> None:
    """Live recognition of the held-out actor's clips, streamed one after another as one stream
    in-process; a clip is right when the final match overlapping it most carries its label."""
    from torquematch.stream.daemon import Daemon
    from torquematch.stream.harness import score
    from torquematch.stream.replay import stream_messages

    clips = _held_out_clips(ctx)
    rows = []
    say(f"\nlive accuracy, actor {HELD_OUT_ACTOR}'s {len(clips)} clips (no copies of them in any index), one stream")
    for size, path in sorted(ctx.paths.items()):
        # no gating scores every pattern every frame: affordable on the smallest index only, and only a
        # small one (a lone 1M index ran it at 9 feature frames/s: 26 min for the 61 clips)
        peers = _peers(ctx)[:1]
        if size == min(ctx.paths):
            peers = _peers(ctx) if size <= 50_000 else _peers(ctx)[:3]
        elif size == max(ctx.paths):
            peers = _peers(ctx)[:3]
        for name, cfg in peers:
            index = load_index(path)
            d = Daemon(index, matcher_config=MatcherConfig(**cfg))
            d.prepare()
            segs: list = []
            reports = []
            t = time.perf_counter()
            for m in stream_messages(clips, "acc", segments=segs):
                reports += d.handle_message(m)
            wall = time.perf_counter() - t
            matches = [r for r in reports if r.get("type") == "match"]
            res = score(segs, matches, 1.0 / index.rate_hz)
            ok = sum(r.correct for r in res)
            rows.append({"size": size, "matcher": name, "correct": ok, "clips": len(res), "wall_s": round(wall, 1)})
            say(f"  {size:>8} poses, {name:<14}: {ok}/{len(res)} = {ok / max(len(res), 1):.1%} ({wall:.0f} s)")
    ctx.results["accuracy"] = rows


MEASUREMENTS: dict[str, Callable[[Ctx], None]] = {
    "pool": measure_pool,
    "sizes": measure_sizes,
    "knn": measure_knn,
    "knnstream": measure_knn_streams,
    "serve": measure_serve,
    "throughput": measure_throughput,
    "latency": measure_latency,
    "accuracy": measure_accuracy,
}
NEEDS = {
    "sizes": ["pool"],
    "knn": ["pool", "sizes"],
    "knnstream": ["pool", "sizes"],
    "serve": ["pool", "sizes"],
    "throughput": ["pool", "sizes"],
    "latency": ["pool", "sizes"],
    "accuracy": ["pool", "sizes"],
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("inputs", nargs="*", default=[str(REPO.parent / "shared" / "data")])
    ap.add_argument("--sizes", default="10000,50000,300000", help="index sizes in poses, comma-separated")
    ap.add_argument("--warps", type=int, default=16, help="time-warp factors per clip (and per mirrored clip)")
    ap.add_argument("--only", default=",".join(MEASUREMENTS), help=f"measurements to run: {','.join(MEASUREMENTS)}")
    ap.add_argument("--cache", default=str(Path.home() / ".cache" / "torquematch" / "bench_scale"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--queries", type=int, default=2048, help="held-out query poses for the kNN figures")
    ap.add_argument("--knn-variants", default="", help="knnstream: only the variants whose label contains one "
                    "of these comma-separated words (the exact reference always runs)")  # fmt: skip
    ap.add_argument("--budget", type=float, default=3.0, help="seconds per kNN timing (at least 3 calls)")
    ap.add_argument("--streams", type=int, default=8, help="live streams of held-out clips for knnstream")
    ap.add_argument("--frames", type=int, default=4000, help="input frames per throughput run (all streams)")
    ap.add_argument("--latency-s", type=float, default=10.0, help="seconds of capture per latency stream")
    ap.add_argument(
        "--latency-phases",
        default="sync,spread",
        help="latency senders: sync (phase-aligned, the worst case), spread (i mod 4 input frames late), or both",
    )
    ap.add_argument("--json", help="write every figure to this file")
    args = ap.parse_args(argv)
    args.sizes = [int(s) for s in args.sizes.split(",") if s]
    wanted = [w for w in args.only.split(",") if w]
    unknown = [w for w in wanted if w not in MEASUREMENTS]
    if unknown:
        ap.error(f"unknown measurement(s) {', '.join(unknown)}; choose from {', '.join(MEASUREMENTS)}")
    run = []
    for w in wanted:
        for dep in NEEDS.get(w, []) + [w]:
            if dep not in run:
                run.append(dep)
    run.sort(key=list(MEASUREMENTS).index)
    ctx = Ctx(args)
    say(f"machine: {ctx.results['machine']}; load average {os.getloadavg()[0]:.1f} (shared machine: noisy)")
    for w in run:
        MEASUREMENTS[w](ctx)
    if args.json:
        Path(args.json).write_text(json.dumps(ctx.results, indent=1))
        say(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
