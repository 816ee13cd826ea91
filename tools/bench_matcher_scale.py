"""Matcher start-up and per-frame cost against the index size (not a test).

Grows an index from the HDM05 clips of actors bd+bk (features from
tools/eval_stream.py's cache) by time-warped copies (factor 0.8-1.25, each a
new motion of the same label and actor, so the calibration never counts a
clip's own copies as another actor), to each size asked; per size:

* the build-side work: patterns + calibration (``compute_matching``), s;
* ``serve``-style start-up: ``load_index`` + ``prepare`` (kd-tree included), s;
* per-frame matcher cost streaming actor dg's clips (kNN separately), the
  live candidates, and the accuracy of the stream (tools/eval_stream.score).

    .venv/bin/python tools/bench_matcher_scale.py --sizes 10000 300000
    .venv/bin/python tools/bench_matcher_scale.py --sizes 10000 300000 --frames 1500 --peer

Copies of the same clips make the large index easy to recognize from and
hard to gate (many near-identical candidates): a stress test of the
candidate bounds, not an accuracy benchmark.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # as the CLI does: small matrices, BLAS pools only contend

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tools.eval_stream import _parse_set, build_stream, list_clips, load_features, score  # noqa: E402
from tools.machine import machine  # noqa: E402
from torquematch.index.features import FeatureConfig  # noqa: E402
from torquematch.index.matching import compute_matching, time_warp  # noqa: E402
from torquematch.index.store import TorqueIndex, load_index, save_index  # noqa: E402
from torquematch.stream.matcher import MatcherConfig, StreamMatcher, prepare  # noqa: E402


def grown_index(clips: list[dict], n_poses: int, cfg: FeatureConfig, seed: int = 0) -> TorqueIndex:
    rng = np.random.default_rng(seed)
    feats, motions, total, copy = [], [], 0, 0
    while total < n_poses:
        for c in clips:
            f = c["features"] if copy == 0 else time_warp(c["features"], rng.uniform(0.8, 1.25))
            feats.append(f)
            motions.append(
                dict(
                    name=f"{c['name']}#{copy}",
                    label=c["label"],
                    actor=c["actor"],
                    source=c["path"],
                    n_frames=len(f),
                    rate_hz=cfg.rate_hz,
                )
            )
            total += len(f)
            if total >= n_poses:
                break
        copy += 1
    return TorqueIndex.from_features(feats, motions, cfg, scaling="group")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "hdm05")
    ap.add_argument("--feature-set", default="T30+P30")
    ap.add_argument("--sizes", type=int, nargs="+", default=[10000, 300000])
    ap.add_argument(
        "--index",
        type=Path,
        nargs="+",
        default=[],
        help="stream through these built .tqm files instead of growing indexes (e.g. tools/bench_scale.py's cache)",
    )
    ap.add_argument("--cprofile", type=Path, help="profile the streaming of the first size into this file")
    ap.add_argument("--frames", type=int, default=0, help="stream only this many frames (0: all)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="MatcherConfig field")
    ap.add_argument("--peer", action="store_true", help="also stream with the unbounded candidate policy")
    ap.add_argument("--profile", action="store_true", help="profile the calibration at the first size")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/torquematch_eval_cache"))
    args = ap.parse_args(argv)
    fcfg = FeatureConfig(feature_set=args.feature_set)
    clips = [c for c in list_clips(args.data) if c["actor"] in ("bd", "bk", "dg")]
    load_features(clips, fcfg, args.cache, 1.0, 2)  # keyed by index/*.py: recomputed after an edit there
    idx_clips = [c for c in clips if c["actor"] in ("bd", "bk")]
    frames, truth, gaps = build_stream([c for c in clips if c["actor"] == "dg"], fcfg.rate_hz, 1.0, 0)
    if args.frames:
        frames = frames[: args.frames]
        truth = [t for t in truth if t[1] * fcfg.rate_hz < args.frames]
    mcfg = MatcherConfig(**_parse_set(args.set))
    if args.index:
        return stream_built(args, clips, mcfg)
    if args.profile:
        index = grown_index(idx_clips, args.sizes[0], fcfg)
        import cProfile
        import pstats

        cProfile.runctx("compute_matching(index, mcfg.model_settings())", globals(), locals(), "/tmp/bench_cal.prof")
        pstats.Stats("/tmp/bench_cal.prof").sort_stats("cumulative").print_stats(25)
        return 0
    print(f"machine: {machine()}")
    print(f"matcher settings: {_parse_set(args.set) or 'defaults'}; stream: dg, {len(frames)} frames")
    for n in args.sizes:
        index = grown_index(idx_clips, n, fcfg)
        t = time.perf_counter()
        index.matching = compute_matching(index, mcfg.model_settings())
        t_match = time.perf_counter() - t
        with tempfile.TemporaryDirectory() as tmp:
            path = save_index(index, Path(tmp) / "grown.tqm")
            size_mb = path.stat().st_size / 1e6
            t = time.perf_counter()
            loaded = load_index(path)
            t_load = time.perf_counter() - t
            model = prepare(loaded, mcfg)
            t_ready = time.perf_counter() - t
        head = (
            f"{index.n_poses:>8} poses, {index.n_motions} motions, {len(model.patterns)} patterns: "
            f"build-side patterns+calibration {t_match:.1f} s; file {size_mb:.0f} MB; "
            f"load {t_load:.2f} s, load+prepare {t_ready:.2f} s ({model.source})"
        )
        print(head, flush=True)
        runs = [("bounded (settings)", model)]
        if args.peer:  # the candidate policy before the bounds: every hit motion, no cap
            runs.append(
                ("unbounded peer", prepare(loaded, replace(mcfg, knn_motions=0, max_candidates=0, max_new=10**9)))
            )
        for name, mod in runs:
            print(f"    {name}: {stream_once(mod, frames, truth, gaps, fcfg.rate_hz)}", flush=True)
    return 0


def stream_built(args: argparse.Namespace, clips: list[dict], mcfg: MatcherConfig) -> int:
    """Stream actor dg's clips (batch features of the index's own feature
    config) through each built index of ``--index``."""
    print(f"machine: {machine()}; load average {os.getloadavg()[0]:.1f} (shared machine: noisy)")
    print(f"matcher settings: {_parse_set(args.set) or 'defaults'}")
    for k, path in enumerate(args.index):
        t = time.perf_counter()
        index = load_index(path)
        model = prepare(index, mcfg)
        t_ready = time.perf_counter() - t
        dg = [dict(c) for c in clips if c["actor"] == "dg"]
        load_features(dg, index.config, args.cache, 1.0, 2)
        frames, truth, gaps = build_stream(dg, index.rate_hz, 1.0, 0)
        if args.frames:
            frames = frames[: args.frames]
            truth = [t for t in truth if t[1] * index.rate_hz < args.frames]
        print(
            f"{path.name}: {index.n_poses} poses, {index.n_motions} motions, {len(model.patterns)} patterns, "
            f"{index.config.feature_set}; load+prepare {t_ready:.2f} s ({model.source}); stream {len(frames)} frames",
            flush=True,
        )
        if args.cprofile and k == 0:
            import cProfile

            cProfile.runctx(
                "stream_once(model, frames, truth, gaps, index.rate_hz)", globals(), locals(), args.cprofile
            )
        print(f"    {stream_once(model, frames, truth, gaps, index.rate_hz)}", flush=True)
    return 0


def stream_once(model, frames: np.ndarray, truth: list, gaps: list, rate_hz: float) -> str:
    """Stream ``frames`` through one matcher of ``model``; the cost line."""
    m = StreamMatcher(model, stream="bench")
    knn_s = 0.0
    search = model.search

    class Timed:  # the matcher's kNN, timed
        def knn(self, x, k):
            nonlocal knn_s
            a = time.process_time()
            out = search.knn(x, k)
            knn_s += time.process_time() - a
            return out

    model.search = Timed()
    per = np.empty(len(frames))
    live = np.empty(len(frames))
    caught = np.zeros(len(frames), dtype=bool)
    events = []
    steps = cells = 0
    wall = time.perf_counter()
    try:
        for i, x in enumerate(frames):
            a = time.process_time()
            events += [r for r in m.push(i, i / rate_hz, x) if r["type"] == "match"]
            per[i] = time.process_time() - a
            live[i] = m.n_live
            cells += int(m.bank.lengths().sum())
            caught[i] = m.n_catchup_steps != steps
            steps = m.n_catchup_steps
        events += m.end()
        wall = time.perf_counter() - wall
    finally:
        model.search = search
    events = [e if e["label"] is not None else {**e, "label": "(unlabelled)"} for e in events]  # e.g. CMU clips
    sc = score(events, truth, gaps, rate_hz)
    n = len(frames)
    return (
        f"CPU per frame mean {1e3 * per.mean():.2f} ms (wall {1e3 * wall / n:.2f}; kNN {1e3 * knn_s / n:.2f} ms, "
        f"matcher without kNN {1e3 * (per.sum() - knn_s) / n:.2f} ms), p99 {1e3 * np.quantile(per, 0.99):.2f} ms; "
        f"live mean {live.mean():.0f} max {live.max():.0f} ({cells / n:.0f} cells); catch-up {m.n_catchup} patterns, "
        f"{m.n_catchup_frames / n:.0f} pattern-frames, {getattr(m, 'n_catchup_cells', 0) / n:.0f} cells and "
        f"{m.n_catchup_steps / n:.1f} bank steps per frame, on {caught.mean():.0%} of the frames; "
        f"accuracy {sc['correct']}/{sc['clips']}, extra {sc['extra_events']}"
    )


if __name__ == "__main__":
    raise SystemExit(main())
