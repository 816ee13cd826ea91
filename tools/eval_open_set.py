"""Open-set recognition on HDM05: known classes recognized vs unknown ones rejected.

For each held-out actor A (the stream, never indexed) and each class c
(leave one class out): the index holds the clips of the other actors minus
class c; A's clips of every class are streamed one after another with
held-pose gaps (tools/eval_stream.py's stream, matcher and scoring). Per clip,
the final ``match`` overlapping it most decides:

* a clip of a class in the index is *known-recognized* when that match
  carries its class;
* a clip of class c (absent from the index) is *unknown-rejected* when no
  final match overlaps it.

Both shares are pooled over every (actor, class) split, for each threshold
on the normalized distance given with ``--thresholds`` (the matcher is run
once per threshold: the threshold also sets SPRING's epsilon), and for the
calibrated threshold ("cal"). With ``--post-hoc`` the matcher runs once per
split at the largest threshold and each smaller one keeps the final matches
within it (an approximation: at a smaller epsilon SPRING may end a match
elsewhere, and a rival that was suppressed may survive). ``--known-per-class
N`` streams only N clips of each known class (all of the left-out one), to
fit a loaded machine. Features come from eval_stream's cache.

With ``--dump FILE`` the matcher runs once per split at the largest
threshold and every final match is written with its best rival of another
class, its support and the index's own calibration distances, for
``tools/open_set_curve.py`` (rules cut post hoc: cheap, but a poor
approximation of a run at the smaller threshold, docs/matching.md section 7).
``--bandai`` reads the Bandai folder instead (the take plays the actor).

    .venv/bin/python tools/eval_open_set.py --thresholds 0.6,0.8,1.0,1.2 --json /tmp/open.json
    .venv/bin/python tools/eval_open_set.py --feature-set T30+P30 --thresholds cal \
        --set reject_fraction=0.9 --set class_margin=0.85   # the recommended open-set setting
    .venv/bin/python tools/eval_open_set.py --plot docs/img/open_set.png   # needs the plot extra
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from multiprocessing import get_context
from pathlib import Path

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")


REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from tools.eval_stream import _parse_set, build_stream, list_clips, load_features, run_stream, score  # noqa: E402
from tools.machine import machine  # noqa: E402
from torquematch.index.features import FeatureConfig  # noqa: E402
from torquematch.index.matching import class_distances, compute_matching  # noqa: E402
from torquematch.index.store import TorqueIndex  # noqa: E402
from torquematch.stream.matcher import MatcherConfig, prepare  # noqa: E402

_STATE: dict = {}


def list_bandai(data: Path) -> list[dict]:
    """Bandai clips (BVH + sidecar label); the take number (``_001``, ``_002``)
    plays the held-out actor: the index holds the other take."""
    from torquematch.index.build import sidecar_label

    out = []
    for p in sorted(data.glob("*.bvh")):
        label = sidecar_label(p)
        if label:
            out.append(dict(path=str(p), name=p.stem, actor=p.stem.rsplit("_", 1)[-1], label=label))
    if not out:
        raise SystemExit(f"{data}: no labelled Bandai clips (X.bvh + X.json + content_label.txt)")
    return out


def _split(job: tuple[str, str]) -> list[dict]:
    """One (held-out actor, left-out class) split at every threshold."""
    actor, left_out = job
    clips, fcfg, thresholds, base, gap_s, seed, post_hoc, per_class = (
        _STATE[k] for k in ("clips", "fcfg", "thresholds", "base", "gap_s", "seed", "post_hoc", "per_class")
    )
    idx_clips = [c for c in clips if c["actor"] != actor and c["label"] != left_out]
    st_clips = [c for c in clips if c["actor"] == actor]
    if per_class:
        seen: dict[str, int] = {}
        keep = []
        for c in st_clips:
            seen[c["label"]] = seen.get(c["label"], 0) + 1
            if c["label"] == left_out or seen[c["label"]] <= per_class:
                keep.append(c)
        st_clips = keep
    motions = [dict(name=c["name"], label=c["label"], actor=c["actor"], source=c["path"],
                    n_frames=len(c["features"]), rate_hz=fcfg.rate_hz) for c in idx_clips]  # fmt: skip
    index = TorqueIndex.from_features([c["features"] for c in idx_clips], motions, fcfg, scaling="group")
    index.matching = compute_matching(index, MatcherConfig(**base).model_settings())  # once per split, as build does
    frames, truth, gaps = build_stream(st_clips, fcfg.rate_hz, gap_s, seed)
    if _STATE.get("dump"):
        top = "cal" if "cal" in thresholds else max(thresholds)
        return [_dump_split(actor, left_out, index, base, frames, truth, gaps, fcfg.rate_hz, top)]
    out = []
    runs = {}
    if post_hoc:
        top = max(t for t in thresholds if t != "cal")
        runs[top] = run_stream(index, MatcherConfig(**{**base, "threshold": float(top)}), frames, fcfg.rate_hz)
    for thr in thresholds:
        if post_hoc and thr != "cal":
            res = dict(runs[max(runs)])
            res["events"] = [e for e in res["events"] if e["distance"] <= float(thr)]
            res["describe"] = {"threshold": float(thr)}
        else:
            mcfg = MatcherConfig(**{**base, "threshold": None if thr == "cal" else float(thr)})
            res = run_stream(index, mcfg, frames, fcfg.rate_hz)
        sc = score(res["events"], truth, gaps, fcfg.rate_hz)
        known = [c for c in sc["per_clip"] if c["label"] != left_out]
        unknown = [c for c in sc["per_clip"] if c["label"] == left_out]
        out.append(dict(actor=actor, left_out=left_out, threshold=thr, used_threshold=res["describe"]["threshold"],
                        known=len(known), known_ok=sum(c["pred"] == c["label"] for c in known),
                        unknown=len(unknown), unknown_rejected=sum(c["pred"] is None for c in unknown),
                        gap_events=sc["gap_events"]))  # fmt: skip
    return out


def _dump_split(actor, left_out, index, base, frames, truth, gaps, rate_hz, top) -> dict:
    """One run at threshold ``top``; every final event with what the open-set
    rules read (tools/open_set_curve.py): distance, the best rival of another
    class, support, and the pattern's wrong-class p-value (share of the
    pattern's scale-run distances to other classes at or below the match's);
    plus the index's own calibration (per query, best distance per class)."""
    mcfg = MatcherConfig(**{**base, "threshold": None if top == "cal" else float(top)})
    model = prepare(index, mcfg)
    top = model.threshold
    res = run_stream(index, mcfg, frames, rate_hz)
    # the per-frame kNN the matcher searches anyway (knn_k poses): labels of each frame's neighbours
    classes = sorted({str(lb) for lb in model.labels})
    motion_class = np.array([classes.index(str(lb)) for lb in model.labels])
    _, nb = model.search.knn(index.scale_features(frames).astype(np.float64), mcfg.knn_k)  # the matcher's search
    nb_class = motion_class[index.pose_motion[nb.reshape(len(frames), -1)]]  # (frames, k)
    pats, rec = model.patterns, index.matching.record
    wrong = rec.scale_scores / model.scale[:, None]
    name_idx = {str(m.get("name")): i for i, m in enumerate(index.motions)}
    events = []
    for e in res["events"]:
        i = name_idx[e["motion"]]
        off = int(round(e["motion_offset_s"] * rate_hz))
        p = int(np.flatnonzero((pats.motion == i) & (pats.offset == off))[0])
        w = wrong[p][np.isfinite(wrong[p])]
        pv = float((np.sum(w <= e["distance"]) + 1) / (w.size + 1))
        seg = nb_class[e["start_frame"] : e["end_frame"] + 1] == classes.index(str(e["label"]))
        knn = dict(knn_any=float(seg.any(axis=1).mean()), knn_mean=float(seg.mean()), knn_top1=float(seg[:, 0].mean()))
        keys = ("label", "distance", "start_s", "end_s", "time_s", "runner_up_distance", "runner_up_label", "support")
        events.append({k: e[k] for k in keys} | {"p_wrong": pv, "agreement": e.get("agreement")} | knn)
    d, own, names = class_distances(index, pats, rec, model.scale)
    cal_thr = model.calibration.threshold if model.calibration is not None else None
    return dict(actor=actor, left_out=left_out, top=float(top), calibrated_threshold=cal_thr, truth=truth,
                gaps=gaps, events=events, cal=dict(d=np.where(np.isfinite(d), d, -1.0).round(5).tolist(),
                own=own.tolist(), names=names))  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "hdm05")
    ap.add_argument("--bandai", action="store_true", help="--data is the Bandai folder (BVH + sidecar labels)")
    ap.add_argument("--feature-set", default="T30")
    ap.add_argument("--thresholds", default="0.6,0.8,1.0,1.2,cal", help="comma-separated; 'cal': the calibrated one")
    ap.add_argument("--actors", default=None, help="held-out actors (default: every actor)")
    ap.add_argument("--classes", default=None, help="left-out classes, comma-separated (default: every class)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="MatcherConfig field")
    ap.add_argument("--gap-s", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/torquematch_eval_cache"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--post-hoc", action="store_true", help="one run per split, smaller thresholds cut its matches")
    ap.add_argument(
        "--known-per-class", type=int, default=0, metavar="N", help="stream N clips per known class (0: all)"
    )
    ap.add_argument("--dump", type=Path, help="one run per split at the largest threshold, raw events to this JSON "
                    "(for tools/open_set_curve.py)")  # fmt: skip
    ap.add_argument("--json", type=Path)
    ap.add_argument("--plot", type=Path, help="write the curve (PNG, matplotlib)")
    args = ap.parse_args(argv)
    fcfg = FeatureConfig(feature_set=args.feature_set)
    clips = list_bandai(args.data) if args.bandai else list_clips(args.data)
    load_features(clips, fcfg, args.cache, args.gap_s, args.jobs)
    actors = args.actors.split(",") if args.actors else sorted({c["actor"] for c in clips})
    classes = sorted({c["label"] for c in clips})
    if args.classes:
        classes = [c for c in classes if c in args.classes.split(",")]
    thresholds = [t if t == "cal" else float(t) for t in args.thresholds.split(",")]
    _STATE.update(clips=clips, fcfg=fcfg, thresholds=thresholds, base=_parse_set(args.set), gap_s=args.gap_s,
                  seed=args.seed, post_hoc=args.post_hoc, per_class=args.known_per_class, dump=args.dump)  # fmt: skip
    jobs = [(a, c) for a in actors for c in classes]
    t0 = time.perf_counter()
    rows: list[dict] = []
    if args.jobs > 1:
        with get_context("fork").Pool(args.jobs) as pool:
            for r in pool.imap_unordered(_split, jobs):
                rows += r
                brief = r if not args.dump else [{k: r[0][k] for k in ("actor", "left_out", "calibrated_threshold")}]
                print(f"  {r[0]['actor']} without {r[0]['left_out']}: {json.dumps(brief)}", file=sys.stderr, flush=True)
    else:
        for j in jobs:
            rows += _split(j)
    if args.dump:
        meta = dict(machine=machine(), feature_set=args.feature_set, data=str(args.data),
                    known_per_class=args.known_per_class, set=args.set)  # fmt: skip
        args.dump.write_text(json.dumps(meta | {"splits": rows}))
        print(f"machine: {machine()}\n{len(rows)} splits -> {args.dump}, {time.perf_counter() - t0:.0f} s")
        return 0
    print(f"machine: {machine()}")
    print(
        f"{'Bandai' if args.bandai else 'HDM05'} {args.data}: {len(clips)} clips; left-out classes {len(classes)}; "
        f"held-out actors {', '.join(actors)}; "
        f"{len(jobs)} splits (actor x left-out class), {args.feature_set}, {time.perf_counter() - t0:.0f} s"
        + (f"; {args.known_per_class} clip(s) per known class streamed" if args.known_per_class else "")
        + ("; thresholds below the largest: post-hoc cut" if args.post_hoc else "")
    )
    curve = []
    for thr in thresholds:
        rs = [r for r in rows if r["threshold"] == thr]
        k, ko = sum(r["known"] for r in rs), sum(r["known_ok"] for r in rs)
        u, ur = sum(r["unknown"] for r in rs), sum(r["unknown_rejected"] for r in rs)
        used = [r["used_threshold"] for r in rs]
        curve.append(dict(threshold=thr, known=k, known_recognized=ko / max(k, 1), unknown=u,
                          unknown_rejected=ur / max(u, 1), used_min=min(used), used_max=max(used)))  # fmt: skip
        name = f"{thr:g}" if thr != "cal" else f"cal ({min(used):.2f}..{max(used):.2f})"
        print(
            f"threshold {name:>18}: known recognized {ko}/{k} = {100 * ko / max(k, 1):5.1f} %, "
            f"unknown rejected {ur}/{u} = {100 * ur / max(u, 1):5.1f} %"
        )
    if args.json:
        args.json.write_text(json.dumps(dict(machine=machine(), curve=curve, rows=rows), indent=1))
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        pts = [c for c in curve if c["threshold"] != "cal"]
        x = [c["threshold"] for c in pts]
        fig, ax = plt.subplots(figsize=(6, 3.6))
        ax.plot(x, [100 * c["known_recognized"] for c in pts], "o-", label="known classes recognized")
        ax.plot(x, [100 * c["unknown_rejected"] for c in pts], "s-", label="left-out class rejected")
        ax.axhline(95, color="C0", ls=":", lw=0.8)
        ax.axhline(90, color="C1", ls=":", lw=0.8)
        ax.set_xlabel("threshold on the normalized distance")
        ax.set_ylabel("% of held-out-actor clips")
        ax.set_title(f"HDM05 open set, {args.feature_set}, leave one actor and one class out", fontsize=9)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
