"""SPRING kernel (numpy vs numba) at scale: CPU per feature frame, and the reports' identity.

Not a test: a tool that prints measurements, noisy on a shared machine (the
machine line and the load average are printed; CPU time of this process is the
steadier figure). The throughput run of ``bench_scale.py`` (held-out clips,
120 Hz input, the daemon's ``handle_batch``) on its cached indexes, once per
kernel mode; every report of every run (match and best, floats rounded to 12
significant digits) is hashed, and the hashes of the modes must agree.
``--dump DIR`` writes the reports per run as JSON, to compare with another
checkout's (``--compare DIR``): run it from an older tree's venv the same way.

Usage: bench_kernel.py --cache DIR [--sizes 10000,300000] [--streams 1,8,32,64]
                       [--modes numpy,numba] [--frames 4000] [--dump DIR] [--compare DIR]
                       [--latency S] [--serve] [--emit] [--set max_candidates=96]

``--latency S``: p50/p99 frame in -> feature report out through ZeroMQ at 8
real-time streams (``bench_stream.bench_latency``, a ``serve`` process) per
mode (numba: ``TORQUEMATCH_KERNEL=auto``, the default, which loads the kernel
in the background). ``--serve``: spawn -> ready line of ``serve`` as set.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

import bench_scale  # noqa: E402
from machine import machine  # noqa: E402

try:
    from torquematch.index import spring_kernel
except ImportError:  # an older tree: numpy only
    spring_kernel = None


#: HDM05 clip names: HDM_<actor>_<label>_<take>_<rate>
_LABEL = re.compile(r"HDM_[a-z]+_(.+)_\d+_\d+$")


def _round(o):
    if isinstance(o, float):
        return float(f"{o:.12g}")
    if isinstance(o, dict):
        return {k: _round(v) for k, v in o.items() if k not in ("latency_ms", "received_s")}
    if isinstance(o, list | tuple):
        return [_round(v) for v in o]
    return o


def run_once(
    path: Path, clips: list, n_streams: int, frames_per_stream: int, emit: bool = False, matcher: dict | None = None
) -> tuple[dict, list]:
    """bench_scale._throughput with the default matcher, keeping the match and best reports (rounded);
    ``emit``: as the server gets them, frame by frame (``handle_batch(..., emit)``)."""
    kw = {"emit": True} if emit else {}  # an older tree's _throughput has no emit
    r = bench_scale._throughput(path, clips, n_streams, matcher or {}, frames_per_stream, keep_reports=True, **kw)
    reports = [_round(x) for x in r.pop("reports") if x.get("type") in ("match", "best")]
    r["n_match"] = sum(x["type"] == "match" for x in reports)
    # stream s<i> replays clip i % len(clips) (bench_scale._throughput): a match is right when it carries the
    # clip's label (a rough recall / precision cue beside the hashes: one clip per stream, repeated)
    truth = [m.group(1) if (m := _LABEL.match(str(c.name))) else None for c in clips]
    r["n_right"] = sum(
        x["type"] == "match" and x.get("label") == truth[int(str(x.get("stream", "s-1"))[1:]) % len(clips)]
        for x in reports
    )
    r["n_best"] = sum(x["type"] == "best" for x in reports)
    return r, reports


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("inputs", nargs="*", default=[str(REPO.parent / "shared" / "data")])
    ap.add_argument("--cache", required=True, help="bench_scale.py's cache (its indexes must be there)")
    ap.add_argument("--sizes", default="10000,300000")
    ap.add_argument("--streams", default="1,8,32,64")
    ap.add_argument("--modes", default="numpy,numba", help="kernel modes (ignored on a tree without them)")
    ap.add_argument("--frames", type=int, default=4000, help="input frames per run (all streams)")
    ap.add_argument("--warps", type=int, default=16)
    ap.add_argument("--dump", help="write each run's reports here as JSON")
    ap.add_argument("--compare", help="a --dump of another run: check the reports equal")
    ap.add_argument("--label", default="", help="name of this tree in the table")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="MatcherConfig field (repeatable)")
    ap.add_argument("--emit", action="store_true", help="reports handed out frame by frame, as the server gets them")
    ap.add_argument("--latency", type=float, default=0.0, help="also latency through ZeroMQ, 8 streams, this many s")
    ap.add_argument("--serve", action="store_true", help="also `serve` spawn -> ready (TORQUEMATCH_KERNEL as set)")
    args = ap.parse_args(argv)
    matcher = {}
    for kv in args.set:  # numbers as numbers, the rest as given
        key, _, val = kv.partition("=")
        try:
            matcher[key] = json.loads(val)
        except ValueError:
            matcher[key] = val
    sargs = argparse.Namespace(
        inputs=args.inputs, sizes=[int(s) for s in args.sizes.split(",")], warps=args.warps, cache=args.cache, jobs=1
    )
    ctx = bench_scale.Ctx(sargs)
    print(f"machine: {machine()}; load average {os.getloadavg()[0]:.1f} (shared machine: noisy)", flush=True)
    paths = {}
    for size in sargs.sizes:
        found = sorted(Path(args.cache).glob(f"index-*-{size}.tqm"))
        if not found:
            ap.error(f"no index of {size} poses under {args.cache}: run bench_scale.py --only sizes first")
        paths[size] = found[-1]
    clips = bench_scale._held_out_clips(ctx)[:8]
    modes = args.modes.split(",") if spring_kernel is not None else ["before"]
    if spring_kernel is not None and "numba" in modes:
        t = time.perf_counter()
        ok = spring_kernel.load() is not None
        print(f"numba kernel: {'loaded' if ok else 'unavailable'} in {time.perf_counter() - t:.2f} s", flush=True)
    print(f"{'tree':<8} {'kernel':<7} {'poses':>7} {'streams':>7} {'feat fr/s':>9} {'CPU ms/feat':>11} "
          f"{'fr/CPU s':>8} {'match':>5} {'right':>5} {'best':>5} {'load':>4}  reports")  # fmt: skip
    if args.serve:
        ctx.paths = paths
        bench_scale.measure_serve(ctx)
    if args.latency:
        from bench_stream import bench_latency, latency_lines

        for size in sargs.sizes:
            for mode in modes:
                if spring_kernel is not None:
                    os.environ["TORQUEMATCH_KERNEL"] = "auto" if mode == "numba" else mode
                r = bench_latency(paths[size], clips, 8, args.latency)
                print(
                    f"{args.label:<8} {mode:<7} {size:>7} latency, 8 real-time streams: p50 {r['p50_ms']:.1f} ms, "
                    f"p99 {r['p99_ms']:.1f} ms, max {r['max_ms']:.1f} ms ({r['received']} of {r['expected']} "
                    f"feature frames); load {os.getloadavg()[0]:.1f}",
                    flush=True,
                )
                print("\n".join(latency_lines(r)), flush=True)
        os.environ.pop("TORQUEMATCH_KERNEL", None)
    if not args.streams:
        return 0
    bad = 0
    for size in sargs.sizes:
        for n in [int(s) for s in args.streams.split(",") if s]:
            hashes = {}
            for mode in modes:
                if spring_kernel is not None:
                    spring_kernel.set_mode(mode)
                r, reports = run_once(paths[size], clips, n, max(240, args.frames // n), args.emit, matcher)
                blob = json.dumps(reports, sort_keys=True).encode()
                hashes[mode] = h = hashlib.sha256(blob).hexdigest()[:12]
                same = ""
                if args.dump:
                    Path(args.dump).mkdir(parents=True, exist_ok=True)
                    (Path(args.dump) / f"{size}-{n}.json").write_bytes(blob)
                if args.compare:
                    other = Path(args.compare) / f"{size}-{n}.json"
                    if other.exists():
                        eq = json.loads(other.read_bytes()) == reports
                        same = " = --compare" if eq else " != --compare"
                        bad += not eq
                print(
                    f"{args.label:<8} {mode:<7} {size:>7} {n:>7} {r['feature_fps']:>9.0f} "
                    f"{r['cpu_ms_per_feature']:>11.2f} {r['feature_per_cpu_s']:>8.0f} {r['n_match']:>5} "
                    f"{r['n_right']:>5} {r['n_best']:>5} {os.getloadavg()[0]:>4.1f}  {h}{same}",
                    flush=True,
                )
            if len(set(hashes.values())) > 1:
                print(f"  REPORTS DIFFER between kernels: {hashes}", flush=True)
                bad += 1
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
