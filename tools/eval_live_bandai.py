"""Live recognition of the Bandai Namco clips through the daemon's sockets.

Leave one out over the 16 shared clips (8 classes x 2 takes): each clip is
streamed to a daemon whose index holds the 15 other clips (its own class only
by its other take). Streams go through a real daemon on loopback (``serve``
on a thread): once with ``replay`` over ZeroMQ, once with ``replay --vmc``
(VMC bundles over UDP). Two more rows stream all 16 clips one after another (one
replay run, ZeroMQ then VMC) to an index of all 16 (each clip is in the
index: a sanity figure, it should be near 100 % at distances near 0).

Per clip, the final match overlapping it most decides (``stream.demo.score``).

    .venv/bin/python tools/eval_live_bandai.py [--data ../shared/data/bandai] [--vmc-speed 4]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tools.machine import machine  # noqa: E402
from torquematch.index.build import compute_features, sidecar_label  # noqa: E402
from torquematch.index.features import FeatureConfig  # noqa: E402
from torquematch.index.io import load_motion  # noqa: E402
from torquematch.index.store import TorqueIndex  # noqa: E402
from torquematch.stream.daemon import Daemon, setup_logging  # noqa: E402
from torquematch.stream.demo import LIVE_FEATURE_SET  # noqa: E402
from torquematch.stream.harness import BackgroundDaemon, ReportCollector, score  # noqa: E402
from torquematch.stream.replay import replay  # noqa: E402


def _serve(index, jobs: list[tuple[str, list, list]], vmc_speed: float) -> list[tuple[str, list, dict]]:
    """One daemon on loopback; each job (how, motions, labels) is streamed in
    turn ("replay": ZeroMQ, one stream; "vmc": VMC bundles) and scored."""
    daemon = Daemon(index)
    daemon.prepare()  # patterns and threshold calibration, once per index
    bg = BackgroundDaemon(daemon, vmc=True, vmc_idle_s=1.0).start()
    col = ReportCollector(bg.endpoints["pub"])
    out = []
    try:
        col.subscribe_handshake(bg.endpoints["zmq_in"])
        port = int(bg.endpoints["vmc"].rsplit(":", 1)[1])
        for k, (how, motions, labels) in enumerate(jobs):
            with col.lock:
                col.reports.clear()
            if how == "vmc":
                res = replay(motions=motions, to=None, vmc=f"127.0.0.1:{port}", speed=vmc_speed)
                done = lambda r: r.get("type") == "stream_end" and str(r.get("stream")).startswith("vmc")  # noqa: E731
            else:
                res = replay(motions=motions, to=bg.endpoints["zmq_in"], speed=0, stream=f"replay{k}")
                done = lambda r, s=f"replay{k}": r.get("type") == "stream_end" and r.get("stream") == s  # noqa: E731
            col.wait(done, 120.0)
            if how == "vmc":  # streams a sender opened beside the first one end after the idle time
                deadline = time.monotonic() + 3.0
                while time.monotonic() < deadline and any(s not in _ended(col) for s in _started(col)):
                    time.sleep(0.1)
            for seg, lab in zip(res.segments, labels, strict=True):
                seg.label = lab
            with col.lock:
                reps = list(col.reports)
            matches = [r for r in reps if r.get("type") == "match"]
            results = score(res.segments, matches, 1.0 / index.config.rate_hz)
            info = {
                "streams": len({r["stream"] for r in reps if r.get("type") == "stream_start"}),
                "errors": sum(1 for r in reps if r.get("type") == "error" and r.get("stream") is not None),
                "frames_in": sum(r.get("frames_in", 0) for r in reps if r.get("type") == "stream_end"),
                "frames_sent": res.frames,
                "start_s": [round(m["start_s"], 2) for m in matches],
            }
            out.append((how, results, info))
    finally:
        col.close()
        bg.stop()
    return out


def _started(col) -> set:
    with col.lock:
        return {r["stream"] for r in col.reports if r.get("type") == "stream_start"}


def _ended(col) -> set:
    with col.lock:
        return {r["stream"] for r in col.reports if r.get("type") == "stream_end"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "bandai")
    ap.add_argument("--feature-set", default=LIVE_FEATURE_SET)
    ap.add_argument("--vmc-speed", type=float, default=4.0, help="VMC replay speed (UDP: not as fast as possible)")
    ap.add_argument("--per-clip", action="store_true")
    args = ap.parse_args(argv)
    setup_logging(40)  # errors only: the subscription probe is a counted bad message
    files = sorted(args.data.glob("*.bvh"))
    if not files:
        raise SystemExit(f"{args.data}: no Bandai BVH files")
    print(f"machine: {machine()}")
    cfg = FeatureConfig(feature_set=args.feature_set)
    t0 = time.perf_counter()
    feats, recs, _ = compute_features([str(f) for f in files], cfg, progress=None)
    motions = [load_motion(f) for f in files]
    labels = [sidecar_label(f) for f in files]
    print(
        f"data: {len(files)} Bandai clips from {args.data}, {cfg.feature_set}; "
        f"features in {time.perf_counter() - t0:.0f} s"
    )
    rows: dict[str, list] = {"replay": [], "vmc": [], "self-replay": [], "self-vmc": []}
    infos: dict[str, list] = {k: [] for k in rows}
    for i in range(len(files)):  # leave one out: the index holds the 15 other clips
        keep = [j for j in range(len(files)) if j != i]
        index = TorqueIndex.from_features([feats[j] for j in keep], [recs[j] for j in keep], cfg)
        for how, results, info in _serve(
            index, [("replay", [motions[i]], [labels[i]]), ("vmc", [motions[i]], [labels[i]])], args.vmc_speed
        ):
            rows[how] += results
            infos[how].append(info)
    # every clip streamed against the index of all 16 (it is in there: a sanity check)
    full = TorqueIndex.from_features(feats, recs, cfg)
    for name, (_, results, info) in zip(
        ("self-replay", "self-vmc"),
        _serve(full, [("replay", motions, labels), ("vmc", motions, labels)], args.vmc_speed),
    ):
        rows[name] += results
        infos[name].append(info)
    for how, results in rows.items():
        ok = sum(r.correct for r in results)
        dists = sorted(r.distance for r in results if r.correct and r.distance is not None)
        inf = infos[how]
        print(
            f"{how:12s}: {ok}/{len(results)} recognized = {100.0 * ok / max(1, len(results)):.0f} %; median distance "
            f"of the correct {dists[len(dists) // 2] if dists else float('nan'):.4g}; streams opened "
            f"{sum(x['streams'] for x in inf)} for {len(inf)} sender run(s); frames "
            f"{sum(x['frames_in'] for x in inf)}/{sum(x['frames_sent'] for x in inf)}; error reports "
            f"{sum(x['errors'] for x in inf)}; match start_s range "
            f"{min((s for x in inf for s in x['start_s']), default=float('nan')):.2f}.."
            f"{max((s for x in inf for s in x['start_s']), default=float('nan')):.2f}"
        )
        if args.per_clip:
            for r in results:
                d = f"{r.distance:.4g}" if r.distance is not None else "-"
                print(f"    {'ok' if r.correct else '--'} {Path(r.path).stem:45s} -> {r.recognized} ({d})")
    print(f"wall {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
