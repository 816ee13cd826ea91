"""Is the ``confidence`` of ``best`` candidates calibrated on held-out actors?

For each held-out HDM05 actor: an index of the other actors' clips (the
calibration's own queries come from those actors only), the held-out actor's
clips streamed one after another as in tools/eval_stream.py, every ``best``
report's candidates kept with their ``confidence`` and whether their label is
the class of the clip playing at that time. Then per confidence bin: the mean
predicted probability against the observed share of right candidates
(a reliability table), and the expected calibration error (ECE: the
count-weighted mean gap). Candidates during the held-pose gaps between clips
(no class is right there) are counted separately.

    .venv/bin/python tools/confidence_reliability.py --feature-set T30+P30 --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tools.eval_stream import build_stream, list_clips, load_features  # noqa: E402
from tools.machine import machine  # noqa: E402
from torquematch.index.features import FeatureConfig  # noqa: E402
from torquematch.index.store import TorqueIndex  # noqa: E402
from torquematch.stream.matcher import MatcherConfig, StreamMatcher, prepare  # noqa: E402

BINS = np.linspace(0.0, 1.0, 11)


def candidates(index: TorqueIndex, frames: np.ndarray, truth: list[tuple], rate_hz: float) -> list[tuple]:
    """(confidence, right, in_clip, rank) of every candidate of every best report."""
    model = prepare(index, MatcherConfig())
    m = StreamMatcher(model, stream="reliability")
    starts = np.array([t[0] for t in truth])
    out = []
    for i, x in enumerate(frames):
        for r in m.push(i, i / rate_hz, x):
            if r["type"] != "best":
                continue
            t = r["time_s"]
            k = int(np.searchsorted(starts, t, side="right")) - 1
            label = truth[k][2] if k >= 0 and t <= truth[k][1] else None
            for rank, c in enumerate(r["candidates"]):
                if c["confidence"] is not None:
                    out.append((float(c["confidence"]), c["label"] == label, label is not None, rank))
    return out


def reliability(rows: list[tuple]) -> dict:
    """Per bin of predicted confidence: count, mean predicted, observed share right; ECE."""
    if not rows:
        return {"n": 0}
    p = np.array([r[0] for r in rows])
    y = np.array([r[1] for r in rows], dtype=np.float64)
    b = np.clip(np.digitize(p, BINS) - 1, 0, len(BINS) - 2)
    table = []
    ece = 0.0
    for i in range(len(BINS) - 1):
        sel = b == i
        if sel.any():
            table.append({"bin": f"{BINS[i]:.1f}-{BINS[i + 1]:.1f}", "n": int(sel.sum()),
                          "predicted": float(p[sel].mean()), "observed": float(y[sel].mean())})  # fmt: skip
            ece += sel.sum() * abs(p[sel].mean() - y[sel].mean())
    return {"n": int(p.size), "mean_predicted": float(p.mean()), "observed": float(y.mean()),
            "ece": float(ece / p.size), "bins": table}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "hdm05")
    ap.add_argument("--actors", nargs="+", default=["dg", "bd", "bk"], help="held out in turn")
    ap.add_argument("--feature-set", default="T30+P30")
    ap.add_argument("--gap-s", type=float, default=1.0)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/torquematch_eval_cache"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    print(f"machine: {machine()}", flush=True)
    fcfg = FeatureConfig(feature_set=args.feature_set)
    clips = list_clips(args.data)
    load_features(clips, fcfg, args.cache, args.gap_s, args.jobs)
    per_actor, pooled = {}, []
    for held in args.actors:
        t0 = time.perf_counter()
        idx = [c for c in clips if c["actor"] != held]
        motions = [dict(name=c["name"], label=c["label"], actor=c["actor"], source=c["path"],
                        n_frames=len(c["features"]), rate_hz=fcfg.rate_hz) for c in idx]  # fmt: skip
        index = TorqueIndex.from_features([c["features"] for c in idx], motions, fcfg)
        frames, truth, _ = build_stream([c for c in clips if c["actor"] == held], fcfg.rate_hz, args.gap_s, 0)
        rows = candidates(index, frames, truth, fcfg.rate_hz)
        pooled += rows
        in_clip = [r for r in rows if r[2]]
        per_actor[held] = {
            "clips": reliability(in_clip),
            "top1_clips": reliability([r for r in in_clip if r[3] == 0]),
            "gaps_mean_confidence": float(np.mean([r[0] for r in rows if not r[2]] or [np.nan])),
            "seconds": round(time.perf_counter() - t0, 1),
        }
        a, t1 = per_actor[held]["clips"], per_actor[held]["top1_clips"]
        print(f"held out {held}: {a['n']} candidates in clips, mean predicted {a['mean_predicted']:.3f}, "
              f"observed {a['observed']:.3f}, ECE {a['ece']:.3f}; top-1 ECE {t1['ece']:.3f}; "
              f"gaps mean confidence {per_actor[held]['gaps_mean_confidence']:.3f}", flush=True)  # fmt: skip
    out = {"machine": machine(), "feature_set": args.feature_set, "per_actor": per_actor,
           "pooled_clips": reliability([r for r in pooled if r[2]]),
           "pooled_top1_clips": reliability([r for r in pooled if r[2] and r[3] == 0])}  # fmt: skip
    for key in ("pooled_clips", "pooled_top1_clips"):
        print(f"{key}: ECE {out[key]['ece']:.3f}")
        print(f"  {'bin':<9}{'n':>7}{'predicted':>11}{'observed':>10}")
        for row in out[key]["bins"]:
            print(f"  {row['bin']:<9}{row['n']:>7}{row['predicted']:>11.3f}{row['observed']:>10.3f}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
