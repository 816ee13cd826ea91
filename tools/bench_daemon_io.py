"""The daemon's CPU per feature frame outside the matcher: decoding, checks, resampling, features, bookkeeping.

Not a test: a tool that prints measurements, noisy on a shared machine (the
machine line and the load average are printed; CPU time of this process is the
steadier figure). The held-out clips of bench_scale.py (actor dg, 120 Hz) are
replayed as ``stream_messages`` interleaved frame by frame over N streams and
handed to ``Daemon.handle_batch`` in poll batches of ``SocketSettings.batch``
messages, as bench_scale's throughput run does, but every stream's matcher is a
stub that returns nothing: what is left is the daemon's own work per frame
(``decode`` is the wall time of decoding, checking and staging the messages,
``features`` the incremental feature computation). Compare two checkouts by
running this file with each one's venv at the same time.

Usage: bench_daemon_io.py [INPUTS] [--streams 8,32] [--frames 8000] [--runs 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import types
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

import bench_scale  # noqa: E402
from machine import machine  # noqa: E402


class _Index:
    """The daemon reads only ``config`` of the index when its matchers are stubs."""

    def __init__(self) -> None:
        from torquematch.index.features import FeatureConfig

        self.config = FeatureConfig()
        self.config_dict = self.config.to_dict()


class _Stub:
    """A matcher that takes every feature frame and reports nothing."""

    threshold = 1.0

    def __init__(self, *args) -> None:
        pass

    def push(self, frame_index: int, t_s: float, features) -> list[dict]:
        return []

    def end(self) -> list[dict]:
        return []


def run_once(clips: list, n_streams: int, frames: int) -> tuple[float, dict]:
    """CPU ms per feature frame over all batches, and the phases' wall ms per feature frame."""
    from torquematch.stream import codec
    from torquematch.stream.daemon import Daemon
    from torquematch.stream.replay import stream_messages
    from torquematch.stream.server import SocketSettings

    d = Daemon(_Index(), matcher_factory=_Stub)
    per = []
    fps = frames // n_streams
    for i in range(n_streams):
        clip = clips[i % len(clips)]
        msgs = []
        for m in stream_messages([clip] * (fps // clip.n_frames + 1), f"s{i}"):
            if m["type"] == "frame" and len(msgs) > fps:
                break
            msgs.append(codec.encode(m))
        per.append(msgs)
    for s in per:  # the hellos (window set-up), outside the timing
        d.handle_bytes(s[0])
    seq = [b for group in zip(*[s[1:] for s in per]) for b in group]
    batch = SocketSettings().batch
    cpu = time.process_time()
    for i in range(0, len(seq), batch):
        d.handle_batch(seq[i : i + batch])
    cpu = time.process_time() - cpu
    feats = max(1, sum(st.features_out for st in d.streams.values()))
    phases = {k: 1e3 * h.total / feats for k, h in d.timings.phase_s.items() if k in ("decode", "features")}
    return 1e3 * cpu / feats, phases


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("inputs", nargs="*", default=[str(REPO.parent / "shared" / "data")])
    ap.add_argument("--streams", default="8,32")
    ap.add_argument("--frames", type=int, default=8000, help="input frames per run (all streams)")
    ap.add_argument("--runs", type=int, default=3, help="runs per setting: the median and the best are shown")
    args = ap.parse_args(argv)
    ctx = types.SimpleNamespace(args=types.SimpleNamespace(inputs=args.inputs))
    clips = bench_scale._held_out_clips(ctx)[:8]
    if not clips:
        print("no held-out clips (actor dg) under", args.inputs)
        return 1
    print(f"machine: {machine()}; load average {os.getloadavg()[0]:.1f} (shared machine: noisy)")
    print(f"{'streams':>7} {'CPU ms/feat (median)':>20} {'best':>6} {'decode ms':>9} {'features ms':>11} {'load':>5}")
    for n in [int(x) for x in args.streams.split(",")]:
        runs = sorted(run_once(clips, n, args.frames) for _ in range(args.runs))
        cpu, ph = runs[len(runs) // 2]
        print(f"{n:>7} {cpu:>20.3f} {runs[0][0]:>6.3f} {ph['decode']:>9.3f} {ph['features']:>11.3f} "
              f"{os.getloadavg()[0]:>5.1f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
