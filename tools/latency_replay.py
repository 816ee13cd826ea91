#!/usr/bin/env python
"""The daemon's side of the latency, in CPU time (steady on a shared machine).

Not a test: replays the arrival pattern of ``bench_stream.bench_latency`` in
process (no sockets, no pacing): one ``Daemon.handle_batch`` per 120 Hz tick
holding every stream's frame (synchronous streams: every 4th tick carries a
feature frame of every stream). Prints, per size:

* the thread CPU of the batches that computed feature frames (p50/p90/p99/max)
  and, from ``--debug-timing``'s per-batch trace, their phases (features,
  kNN, matchers) for the median batches and those at or above the p99, and
  the share of batches over 20 ms and over the 33 ms feature period;
* the daemon CPU from a batch's start until a feature frame's report leaves,
  with the reports returned at the end of the batch and with
  ``handle_batch(..., emit)`` (each frame's reports once made).

    .venv/bin/python tools/latency_replay.py --cache /tmp/bs [--sizes 10000,300000] [--streams 8] [--seconds 20]
"""

from __future__ import annotations

import argparse
import ast
import logging
import os
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

import bench_scale  # noqa: E402
import bench_stream  # noqa: E402
from machine import machine  # noqa: E402


class _SlowBatches(logging.Handler):
    """Collects the daemon's ``slow batch`` trace records (debug_timing)."""

    def __init__(self) -> None:
        super().__init__()
        self.records: list[dict] = []

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if msg.startswith("slow batch: "):
            self.records.append(ast.literal_eval(msg[len("slow batch: ") :]))


def _ticks(path: Path, clips: list, n: int, seconds: float, **kw):
    _, d = bench_stream._daemon(path, debug_features=True, **kw)
    per = bench_stream._stream_bytes(clips, n, seconds)
    for s in per:
        d.handle_bytes(s[0])
    m = min(len(s) for s in per) - 1
    return d, [[s[1 + f] for s in per] for f in range(m)]


def batch_phases(path: Path, clips: list, n: int, seconds: float) -> None:
    import torquematch.stream.daemon as dm

    log = logging.getLogger("torquematch.daemon")
    handler, old = _SlowBatches(), dm.SLOW_BATCH_S
    log.addHandler(handler)
    dm.SLOW_BATCH_S = 0.0  # every batch's trace
    try:
        d, ticks = _ticks(path, clips, n, seconds, debug_timing=True)
        for b in ticks:
            d.handle_batch(b)
    finally:
        dm.SLOW_BATCH_S = old
        log.removeHandler(handler)
    fr = [r for r in handler.records[8:] if r["features"] > 0]  # past the first ticks
    cpu = np.array([r["cpu_ms"] for r in fr])
    q = np.percentile(cpu, [50, 90, 99])
    print(f"  feature batches: {len(fr)}, CPU p50/p90/p99/max {q[0]:.1f}/{q[1]:.1f}/{q[2]:.1f}/{cpu.max():.1f} ms; "
          f"over 20 ms {(cpu > 20).mean() * 100:.0f} %, over the 33 ms feature period "
          f"{(cpu > 1e3 / 30).mean() * 100:.1f} %")  # fmt: skip
    mid = (cpu >= np.percentile(cpu, 40)) & (cpu <= np.percentile(cpu, 60))
    keys = ("cpu_ms", "features_cpu_ms", "knn_cpu_ms", "match_cpu_ms", "slowest_stream_ms", "catchup_cells", "best")
    for name, sel in (("median batches", mid), ("batches >= p99", cpu >= np.percentile(cpu, 99))):
        rows = [r for r, s in zip(fr, sel) if s]
        print(f"  {name} ({len(rows)}): " + ", ".join(f"{k} {np.mean([r[k] for r in rows]):.1f}" for k in keys))


def report_cpu(path: Path, clips: list, n: int, seconds: float) -> None:
    for mode in ("end", "emit"):
        d, ticks = _ticks(path, clips, n, seconds)
        lat: list[float] = []
        start = [0.0]  # the batch's start, thread CPU s

        def sink(reps: list[dict], lat: list = lat, start: list = start) -> None:
            now = time.thread_time()
            lat.extend(now - start[0] for r in reps if r["type"] == "features")

        for b in ticks:
            start[0] = time.thread_time()
            if mode == "emit":
                d.handle_batch(b, emit=sink)
            else:
                sink(d.handle_batch(b))
        x = np.asarray(lat[8 * n :]) * 1e3
        print(f"  reports at the {'batch end' if mode == 'end' else 'frame (emit)'}: daemon CPU until a feature "
              f"frame's report leaves p50/p90/p99/max {np.percentile(x, 50):.1f}/{np.percentile(x, 90):.1f}/"
              f"{np.percentile(x, 99):.1f}/{x.max():.1f} ms (n {x.size})")  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("inputs", nargs="*", default=[str(REPO.parent / "shared" / "data")])
    ap.add_argument("--cache", required=True, help="bench_scale.py's cache (its indexes must be there)")
    ap.add_argument("--sizes", default="10000,300000")
    ap.add_argument("--streams", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=20.0, help="capture seconds per stream")
    args = ap.parse_args()
    from torquematch.index import spring_kernel

    spring_kernel.load()
    sargs = argparse.Namespace(inputs=args.inputs, sizes=[int(s) for s in args.sizes.split(",")], warps=16,
                               cache=args.cache, jobs=1)  # fmt: skip
    clips = bench_scale._held_out_clips(bench_scale.Ctx(sargs))[:8]
    print(f"machine: {machine()}; load average {os.getloadavg()[0]:.1f} (CPU time: steadier than wall)")
    for size in sargs.sizes:
        found = sorted(Path(args.cache).glob(f"index-*-{size}.tqm"))
        if not found:
            ap.error(f"no index of {size} poses under {args.cache}: run bench_scale.py --only sizes first")
        print(f"{size} poses, {args.streams} synchronous real-time streams, {args.seconds:g} s:", flush=True)
        batch_phases(found[-1], clips, args.streams, args.seconds)
        report_cpu(found[-1], clips, args.streams, args.seconds)
    return 0


if __name__ == "__main__":
    logging.getLogger("torquematch.daemon").propagate = False  # the warnings of an overloaded replay
    sys.exit(main())
