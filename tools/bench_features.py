"""Benchmark of the feature pipeline on real clips.

    .venv/bin/python tools/bench_features.py [--set T30] [--repeat 3] [DIR_OR_FILE ...]

Prints the machine, then

* batch: poses per second of ``batch_features`` (resampling, FK, landmarks,
  filters, contacts, Newton-Euler, features), files already loaded;
* incremental: microseconds per frame of ``IncrementalFeatures.push`` (one
  frame in, one feature vector out), on frames already at the feature rate.

Defaults to the shipped sample (data/sample: 9 CMU BVH + 24 HDM05 AMC).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from torquematch.index.features import FeatureConfig, IncrementalFeatures, batch_features  # noqa: E402
from torquematch.index.io import load_motion  # noqa: E402
from torquematch.index.kinematics import resample  # noqa: E402


def _files(args: list[str]) -> list[Path]:
    roots = [Path(a) for a in args] or [REPO / "data" / "sample"]
    out: list[Path] = []
    for r in roots:
        if r.is_dir():
            out += sorted(p for p in r.rglob("*") if p.suffix.lower() in (".bvh", ".amc"))
        else:
            out.append(r)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("paths", nargs="*")
    ap.add_argument("--set", default="T30")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--stream-clips", type=int, default=6, help="clips used for the incremental figure")
    a = ap.parse_args()

    import scipy

    print(
        f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cpus, python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}"
    )
    cfg = FeatureConfig(feature_set=a.set)
    motions = [load_motion(p) for p in _files(a.paths)]
    batch_features(motions[0], cfg)  # warm up (scipy.signal import, caches)

    best = np.inf
    poses = 0
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        poses = sum(batch_features(m, cfg).shape[0] for m in motions)
        best = min(best, time.perf_counter() - t0)
    print(
        f"batch {a.set}: {len(motions)} clips, {poses} poses at {cfg.rate_hz:g} Hz in {best:.3f} s "
        f"-> {poses / best:,.0f} poses/s (best of {a.repeat})"
    )

    per_frame = []
    frames = 0
    for m in motions[: a.stream_clips]:
        r = resample(m, cfg.rate_hz)
        inc = IncrementalFeatures(r.skeleton, cfg, up_axis=r.up_axis)
        t0 = time.perf_counter()
        for f in range(r.n_frames):
            inc.push(r.local_rotations[f], r.local_positions_m[f])
        inc.flush()
        dt = time.perf_counter() - t0
        per_frame.append(dt / r.n_frames)
        frames += r.n_frames
    us = 1e6 * np.array(per_frame)
    print(
        f"incremental {a.set}: {frames} frames over {len(per_frame)} clips, "
        f"{us.mean():.0f} us/frame mean (clip range {us.min():.0f}-{us.max():.0f}); "
        f"lag {cfg.lag_frames} frames = {1000 * cfg.lag_frames / cfg.rate_hz:.0f} ms"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
