"""Speed of the SPRING bank and of a StreamMatcher step.

    .venv/bin/python tools/bench_spring.py            # SPRING grid + matcher on HDM05
    .venv/bin/python tools/bench_spring.py --no-index # SPRING grid only

SPRING: microseconds per stream frame for P patterns of length m, D = 30
(one ``SpringBank.step``: local costs, min-plus scan, report and candidate
rules), on smooth random-walk data. Matcher: milliseconds per ``push``
(scaling, kNN, candidates, catch-up, SPRING, recognizer, best report) on an
index of HDM05 actors bd+bk streaming actor dg (tools/eval_stream.py's
setup; features cached there).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from torquematch.index.spring import SpringBank  # noqa: E402


def bench_bank(n_patterns: int, m: int, dim: int = 30, frames: int = 300, exact: bool = False) -> float:
    """us per frame."""
    rng = np.random.default_rng(0)
    bank = SpringBank(dim, capacity=n_patterns, exact_cost=exact)
    for p in range(n_patterns):
        y = np.cumsum(rng.normal(scale=0.2, size=(m, dim)), axis=0)
        bank.add_pattern(p, y, eps=0.5 * m)
    xs = np.cumsum(rng.normal(scale=0.2, size=(frames, dim)), axis=0)
    bank.run(xs[:20])
    t0 = time.perf_counter()
    bank.run(xs[20:])
    return 1e6 * (time.perf_counter() - t0) / (frames - 20)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--no-index", action="store_true", help="skip the matcher benchmark")
    ap.add_argument("--feature-set", default="T30")
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "hdm05")
    args = ap.parse_args(argv)
    from tools.machine import machine

    print(f"machine: {machine()}")
    print("SPRING bank, D = 30, us per frame (cost by |y|^2 - 2 y.x + |x|^2; exact |y - x| in brackets)")
    print(f"{'P':>6} {'m':>6} {'cells':>8} {'us/frame':>10} {'ns/cell':>8}")
    for p in (10, 50, 200):
        for m in (100, 300):
            us = bench_bank(p, m)
            ex = bench_bank(p, m, exact=True, frames=80)
            print(f"{p:>6} {m:>6} {p * m:>8} {us:>10.0f} {1e3 * us / (p * m):>8.1f}   [{ex:.0f}]")
    if args.no_index:
        return 0
    from eval_stream import build_stream, list_clips, load_features

    from torquematch.index.features import FeatureConfig
    from torquematch.index.store import TorqueIndex
    from torquematch.stream.matcher import MatcherConfig, StreamMatcher

    fcfg = FeatureConfig(feature_set=args.feature_set)
    clips = [c for c in list_clips(args.data) if c["actor"] in ("bd", "bk", "dg")]
    load_features(clips, fcfg, Path("/tmp/torquematch_eval_cache"), 1.0, 2)
    ic = [c for c in clips if c["actor"] != "dg"]
    index = TorqueIndex.from_features(
        [c["features"] for c in ic],
        [dict(name=c["name"], label=c["label"], actor=c["actor"], rate_hz=fcfg.rate_hz) for c in ic],
        fcfg,
    )
    frames, _, _ = build_stream([c for c in clips if c["actor"] == "dg"], fcfg.rate_hz, 1.0, 0)
    print(
        f"\nStreamMatcher on HDM05 bd+bk ({index.n_motions} clips, {index.n_poses} poses, "
        f"{args.feature_set}), stream dg ({len(frames)} frames), ms per push"
    )
    for name, cfg in (
        ("kNN candidates (default)", MatcherConfig()),
        ("all patterns live", MatcherConfig(all_patterns=True)),
    ):
        t0 = time.perf_counter()
        m = StreamMatcher(index, cfg)
        start = time.perf_counter() - t0
        per = np.empty(len(frames))
        for i, x in enumerate(frames):
            a = time.perf_counter()
            m.push(i, i / fcfg.rate_hz, x)
            per[i] = time.perf_counter() - a
        print(
            f"  {name:<26} mean {1e3 * per.mean():.2f}, median {1e3 * np.median(per):.2f}, "
            f"p99 {1e3 * np.quantile(per, 0.99):.2f}, max {1e3 * per.max():.1f} "
            f"(start-up incl. calibration {start:.1f} s)"
        )
    q = index.scale_features(frames[:1000])
    t0 = time.perf_counter()
    for x in q:
        index.knn(x, 16)
    print(
        f"  of which kNN alone (k=16, one query per frame, cKDTree): "
        f"{1e3 * (time.perf_counter() - t0) / len(q):.3f} ms per query"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
