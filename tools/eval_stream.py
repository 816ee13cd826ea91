"""In-process streaming evaluation of the matcher on HDM05 clips.

Index: the clips of some actors (default bd, bk). Stream: the clips of
another actor (default dg), in a seeded random order, one after another,
separated by gaps in which the actor holds the clip's last pose (features of
that held pose computed like any motion), fed frame by frame to
``StreamMatcher``. Features per clip come from ``index.features.batch_features``
and are concatenated: what the daemon computes frame by frame, near enough
for tuning (the daemon sees the transitions too). Clip boundaries give the
truth.

Per clip, the final ``match`` event overlapping it most decides: accuracy
(share of clips carrying their class), confusion matrix, detection delay
(emission time of that event minus the clip's end), events lying mostly in
the gaps ("gap events"), further events on an already-claimed clip
("extra events"), and the matcher's time per frame.

    .venv/bin/python tools/eval_stream.py                       # bd+bk -> dg
    .venv/bin/python tools/eval_stream.py --index bd --stream bk  # tuning split
    .venv/bin/python tools/eval_stream.py --data data/sample/hdm05
    .venv/bin/python tools/eval_stream.py --set candidate_lifetime=60 --set all_patterns=1

Features are cached (``--cache``, default /tmp/torquematch_eval_cache), keyed
by the feature configuration and the source of the modules that compute
features (``index.cli_index.feature_code_hash``).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import re
import sys
import time
from multiprocessing import get_context
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tools.machine import machine  # noqa: E402
from torquematch.index.cli_index import feature_code_hash  # noqa: E402
from torquematch.index.features import FeatureConfig, batch_features  # noqa: E402
from torquematch.index.io import load_motion  # noqa: E402
from torquematch.index.store import TorqueIndex  # noqa: E402
from torquematch.stream.matcher import MatcherConfig, StreamMatcher  # noqa: E402

_NAME = re.compile(r"HDM_(?P<actor>[a-z]+)_(?P<label>.+)_(?P<take>\d+)_\d+$")


def list_clips(data: Path) -> list[dict]:
    out = []
    for p in sorted(data.glob("*.amc")):
        m = _NAME.match(p.stem)
        if m:
            out.append(dict(path=str(p), name=p.stem, actor=m["actor"], label=m["label"]))
    if not out:
        raise SystemExit(f"{data}: no HDM05 clips (HDM_<actor>_<class>_<take>_120.amc)")
    return out


def _cache_dir(cache: Path, config: FeatureConfig, hold_s: float) -> Path:
    h = hashlib.sha256(json.dumps(config.to_dict(), sort_keys=True).encode())
    h.update(f"hold={hold_s}".encode())
    h.update(feature_code_hash().encode())  # only the code that computes features (not the index file format)
    d = cache / h.hexdigest()[:16]
    d.mkdir(parents=True, exist_ok=True)
    return d


def _features_job(args: tuple[str, dict, float, str]) -> tuple[str, str]:
    path, cfg_dict, hold_s, out_dir = args
    config = FeatureConfig.from_dict(cfg_dict)
    motion = load_motion(path)
    feats = batch_features(motion, config)
    name = Path(path).stem
    np.save(Path(out_dir) / f"{name}.npy", feats.astype(np.float64))
    if hold_s > 0:  # the last pose held still for hold_s (plus filter margin)
        n = int(round((hold_s + 0.5) * motion.rate_hz))
        last = motion.frames(motion.n_frames - 1)
        held = dataclasses.replace(
            last,
            local_rotations=np.repeat(last.local_rotations, n, axis=0),
            local_positions_m=np.repeat(last.local_positions_m, n, axis=0),
        )
        g = batch_features(held, config)
        np.save(Path(out_dir) / f"{name}.hold.npy", g.astype(np.float64))
    return path, name


def load_features(clips: list[dict], config: FeatureConfig, cache: Path, hold_s: float, jobs: int) -> None:
    """Fill clip["features"] (F, D) and clip["hold"] (G, D) from the cache,
    computing what is missing."""
    d = _cache_dir(cache, config, hold_s)
    todo = [
        c
        for c in clips
        if not (d / f"{c['name']}.npy").exists() or (hold_s > 0 and not (d / f"{c['name']}.hold.npy").exists())
    ]
    if todo:
        t0 = time.perf_counter()
        jobs_args = [(c["path"], config.to_dict(), hold_s, str(d)) for c in todo]
        if jobs > 1:
            with get_context("fork").Pool(jobs) as pool:
                list(pool.imap_unordered(_features_job, jobs_args))
        else:
            for a in jobs_args:
                _features_job(a)
        print(
            f"features of {len(todo)} clips computed in {time.perf_counter() - t0:.1f} s (cache {d})", file=sys.stderr
        )
    for c in clips:
        c["features"] = np.load(d / f"{c['name']}.npy", allow_pickle=False)
        if hold_s > 0:
            c["hold"] = np.load(d / f"{c['name']}.hold.npy", allow_pickle=False)


def build_stream(clips: list[dict], rate_hz: float, gap_s: float, seed: int):
    """Concatenate clips in a seeded random order with held-pose gaps.
    Returns frames (T, D), clip truth [(start_s, end_s, label, name)],
    gaps [(start_s, end_s)]."""
    order = np.random.default_rng(seed).permutation(len(clips))
    parts, truth, gaps, t = [], [], [], 0
    n_gap = int(round(gap_s * rate_hz))
    for k in order:
        c = clips[k]
        f = c["features"]
        parts.append(f)
        truth.append((t / rate_hz, (t + len(f) - 1) / rate_hz, c["label"], c["name"]))
        t += len(f)
        if n_gap:
            g = c["hold"][-n_gap:]  # skip the held clip's filter start-up
            parts.append(g)
            gaps.append((t / rate_hz, (t + len(g) - 1) / rate_hz))
            t += len(g)
    return np.concatenate(parts), truth, gaps


def _ov(a0: float, a1: float, b0: float, b1: float) -> float:
    return max(0.0, min(a1, b1) - max(a0, b0))


def score(events: list[dict], truth: list[tuple], gaps: list[tuple], rate_hz: float) -> dict:
    """Accuracy, confusion, delays, gap and extra events (see module doc)."""
    half = 0.5 / rate_hz  # a frame covers +- half a period
    labels = sorted({lb for _, _, lb, _ in truth} | {e["label"] for e in events})
    assigned = {}
    per_clip = []
    for ci, (s0, s1, lb, name) in enumerate(truth):
        best, best_ov = None, 0.0
        for ei, e in enumerate(events):
            ov = _ov(s0 - half, s1 + half, e["start_s"] - half, e["end_s"] + half)
            if ov > best_ov:
                best, best_ov = ei, ov
        pred = events[best]["label"] if best is not None else None
        delay = events[best]["time_s"] - s1 if best is not None else None
        if best is not None:
            assigned.setdefault(best, []).append(ci)
        per_clip.append(
            dict(
                name=name,
                label=lb,
                pred=pred,
                delay_s=delay,
                distance=events[best]["distance"] if best is not None else None,
            )
        )
    gap_events = 0
    for e in events:
        ln = e["end_s"] - e["start_s"] + 1.0 / rate_hz
        in_gap = sum(_ov(g0 - half, g1 + half, e["start_s"] - half, e["end_s"] + half) for g0, g1 in gaps)
        if gaps and in_gap > 0.5 * ln:
            gap_events += 1
    claimed = set(assigned)
    extra = sum(1 for ei in range(len(events)) if ei not in claimed)
    shared = sum(len(v) - 1 for v in assigned.values())  # one event claimed by several clips
    correct = sum(1 for c in per_clip if c["pred"] == c["label"])
    cols = labels + ["(none)"]
    conf = {lb: {c: 0 for c in cols} for lb in sorted({t[2] for t in truth})}
    for c in per_clip:
        conf[c["label"]][c["pred"] if c["pred"] is not None else "(none)"] += 1
    delays = np.array([c["delay_s"] for c in per_clip if c["delay_s"] is not None])
    return dict(
        clips=len(truth),
        correct=correct,
        accuracy=correct / max(len(truth), 1),
        missed=sum(1 for c in per_clip if c["pred"] is None),
        events=len(events),
        gap_events=gap_events,
        extra_events=extra,
        events_shared_by_clips=shared,
        delay_median_s=float(np.median(delays)) if delays.size else None,
        delay_p90_s=float(np.quantile(delays, 0.9)) if delays.size else None,
        delay_max_s=float(delays.max()) if delays.size else None,
        confusion=conf,
        per_clip=per_clip,
    )


def run_stream(index: TorqueIndex, mcfg: MatcherConfig, frames: np.ndarray, rate_hz: float) -> dict:
    t0 = time.perf_counter()
    matcher = StreamMatcher(index, mcfg, stream="eval")
    t_start = time.perf_counter() - t0
    events, n_best = [], 0
    per_frame = np.empty(len(frames))
    live = np.empty(len(frames))
    for i, x in enumerate(frames):
        a = time.perf_counter()
        out = matcher.push(i, i / rate_hz, x)
        per_frame[i] = time.perf_counter() - a
        live[i] = matcher.n_live
        for r in out:
            if r["type"] == "match":
                events.append(r)
            else:
                n_best += 1
    events += matcher.end()
    return dict(
        events=events,
        n_best=n_best,
        startup_s=t_start,
        ms_per_frame=1e3 * float(per_frame.mean()),
        ms_per_frame_p99=1e3 * float(np.quantile(per_frame, 0.99)),
        ms_per_frame_max=1e3 * float(per_frame.max()),
        live_mean=float(live.mean()),
        live_max=int(live.max()),
        describe=matcher.describe(),
    )


def _parse_set(items: list[str]) -> dict:
    fields = {f.name: f for f in dataclasses.fields(MatcherConfig)}
    out = {}
    for it in items:
        k, _, v = it.partition("=")
        if k not in fields:
            raise SystemExit(f"--set {it}: unknown matcher setting {k!r}; known: {', '.join(fields)}")
        if v.lower() in ("none", ""):
            out[k] = None
        elif v.lower() in ("true", "false"):
            out[k] = v.lower() == "true"
        elif "," in v:
            out[k] = tuple(float(x) for x in v.split(","))
        else:
            try:
                out[k] = int(v)
            except ValueError:
                try:
                    out[k] = float(v)
                except ValueError:
                    out[k] = v
    if "all_patterns" in out:
        out["all_patterns"] = bool(out["all_patterns"])
    return out


def print_confusion(conf: dict) -> None:
    rows = list(conf)
    cols = [c for c in next(iter(conf.values()))] if conf else []
    cols = [c for c in cols if any(conf[r][c] for r in rows)]
    short = {c: c[:10] for c in cols}
    print("confusion (rows: true class, columns: recognized):")
    print(" " * 28 + " ".join(f"{short[c]:>10}" for c in cols))
    for r in rows:
        print(f"{r[:27]:<28}" + " ".join(f"{conf[r][c]:>10}" for c in cols))


def normalize_torques(clips: list[dict], config: FeatureConfig, how: str) -> None:
    """Divide the torque dimensions (T sets) of clip["features"] and ["hold"]
    in place by the body mass ("kg") or by mass times the actor's stature
    ("kg_m": median toe-to-head span at frame 0 over the actor's clips)."""
    from tools.experiments.body_norm import stature_m
    from torquematch.index.features import feature_names

    torque = np.array([n.split(".")[-1].startswith("t") for n in feature_names(config.feature_set)])
    per_actor: dict[str, float] = {}
    if how == "kg_m":
        spans: dict[str, list[float]] = {}
        for c in clips:
            spans.setdefault(c["actor"], []).append(stature_m(load_motion(c["path"])))
        per_actor = {a: float(np.median(v)) for a, v in spans.items()}
        print(f"stature per actor: {per_actor}", file=sys.stderr)
    for c in clips:
        f = config.body_mass_kg * (per_actor[c["actor"]] if how == "kg_m" else 1.0)
        for key in ("features", "hold"):
            if key in c:
                c[key] = c[key].copy()
                c[key][:, torque] /= f


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "hdm05")
    ap.add_argument("--index", nargs="+", default=["bd", "bk"], help="actors in the index")
    ap.add_argument("--stream", default="dg", help="actor streamed")
    ap.add_argument("--feature-set", default="T30")
    ap.add_argument("--scaling", default="group")
    ap.add_argument("--gap-s", type=float, default=1.0, help="held-pose gap between clips, s")
    ap.add_argument("--seed", type=int, default=0, help="clip order of the stream")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="MatcherConfig field (repeatable)")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/torquematch_eval_cache"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", type=Path, help="write the full result here")
    ap.add_argument("--per-clip", action="store_true", help="print every clip")
    ap.add_argument(
        "--torque-norm",
        choices=("none", "kg", "kg_m"),
        default="none",
        help="divide the torque dimensions by the body mass (kg) or by mass and the actor's stature "
        "(kg_m; tools/experiments/body_norm.py)",
    )
    args = ap.parse_args(argv)

    fcfg = FeatureConfig(feature_set=args.feature_set)
    clips = [c for c in list_clips(args.data) if c["actor"] in set(args.index) | {args.stream}]
    idx_clips = [c for c in clips if c["actor"] in args.index]
    st_clips = [c for c in clips if c["actor"] == args.stream]
    if not idx_clips or not st_clips:
        raise SystemExit(f"{args.data}: need clips of actors {args.index} and {args.stream}")
    load_features(clips, fcfg, args.cache, args.gap_s, args.jobs)
    if args.torque_norm != "none":
        normalize_torques(clips, fcfg, args.torque_norm)
    motions = [
        dict(
            name=c["name"],
            label=c["label"],
            actor=c["actor"],
            source=c["path"],
            n_frames=len(c["features"]),
            rate_hz=fcfg.rate_hz,
        )
        for c in idx_clips
    ]
    index = TorqueIndex.from_features([c["features"] for c in idx_clips], motions, fcfg, scaling=args.scaling)
    frames, truth, gaps = build_stream(st_clips, fcfg.rate_hz, args.gap_s, args.seed)
    mcfg = MatcherConfig(**_parse_set(args.set))
    res = run_stream(index, mcfg, frames, fcfg.rate_hz)
    sc = score(res["events"], truth, gaps, fcfg.rate_hz)

    print(f"machine: {machine()}")
    print(
        f"index: actors {'+'.join(args.index)}, {index.n_motions} clips, {index.n_poses} poses, "
        f"{args.feature_set}, scaling {args.scaling}; stream: actor {args.stream}, {len(truth)} clips, "
        f"{len(frames)} frames ({len(frames) / fcfg.rate_hz:.0f} s), gaps {args.gap_s} s"
    )
    d = res["describe"]
    print(
        f"matcher: threshold {d['threshold']:.4f} (normalized distance), {d['patterns']} patterns, settings "
        f"{ {k: v for k, v in dataclasses.asdict(mcfg).items() if v != getattr(MatcherConfig(), k)} }"
    )
    if "calibration" in d:
        print(f"calibration: {d['calibration']}")
    print(
        f"accuracy {sc['correct']}/{sc['clips']} = {100 * sc['accuracy']:.1f} %, missed {sc['missed']}, "
        f"events {sc['events']}, gap events {sc['gap_events']}, extra events {sc['extra_events']}, "
        f"events shared by 2+ clips {sc['events_shared_by_clips']}"
    )
    if sc["delay_median_s"] is not None:
        print(
            f"delay after clip end: median {sc['delay_median_s']:.2f} s, p90 {sc['delay_p90_s']:.2f} s, "
            f"max {sc['delay_max_s']:.2f} s"
        )
    print(
        f"time per frame: mean {res['ms_per_frame']:.2f} ms, p99 {res['ms_per_frame_p99']:.2f} ms, "
        f"max {res['ms_per_frame_max']:.1f} ms; live candidates mean {res['live_mean']:.0f}, "
        f"max {res['live_max']}; start-up (incl. calibration) {res['startup_s']:.1f} s"
    )
    print_confusion(sc["confusion"])
    if args.per_clip:
        for c in sc["per_clip"]:
            mark = "ok " if c["pred"] == c["label"] else "ERR"
            dl = f"{c['delay_s']:.2f}" if c["delay_s"] is not None else "-"
            ds = f"{c['distance']:.3f}" if c["distance"] is not None else "-"
            print(f"  {mark} {c['name']:<48} -> {c['pred']}  distance {ds}  delay {dl}")
    if args.json:
        out = dict(
            machine=machine(),
            args={k: str(v) for k, v in vars(args).items()},
            matcher=d,
            score=sc,
            timing={k: v for k, v in res.items() if k != "events"},
            events=res["events"],
        )
        args.json.write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
