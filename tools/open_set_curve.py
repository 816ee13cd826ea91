"""Open-set rules over the raw runs of ``tools/eval_open_set.py --dump``.

Each split of the dump is one run at a large threshold (``top``); a rule
keeps or drops each final match after the fact, the clips are scored again
(``tools.eval_stream.score``: per clip the kept match overlapping it most) and
pooled: *known recognized* (clips of classes in the index carrying their
class) and *unknown rejected* (clips of the left-out class with no match).
A match of normalized distance d is kept when

* d <= t, with t either fixed (the curve over the threshold) or chosen by a
  threshold mode on the split's index alone, from its own calibration record
  (``index.matching.threshold_from`` on the per-query correct / wrong
  distances the dump carries: "reject" 0.2 as today, "reject" 0.5,
  "youden", "equal");
* and, with a class margin r, d <= r * (the distance of its best rival of
  another class), when it has one (``MatcherConfig.class_margin``).

The post-hoc cut approximates running the matcher at t (with a smaller
epsilon SPRING may end a match elsewhere, and a rival that a large threshold
let win could lose). Cross-validation over actors: the (mode, margin) pair,
or the fixed (t, margin) pair, is chosen on the splits of two held-out actors
(objective: the smaller of known - 95 % and unknown - 90 %) and reported on
the third; the pooled result of the three folds is printed.

    .venv/bin/python tools/open_set_curve.py /tmp/open.json --plot docs/img/open_set_hdm05.png
"""

from __future__ import annotations

import argparse
import json
import sys
from itertools import product
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tools.eval_stream import score  # noqa: E402
from torquematch.index.matching import ModelSettings, threshold_from  # noqa: E402

RATE_HZ = 30.0
THRESHOLDS = [float(round(x, 2)) for x in np.arange(0.5, 1.31, 0.05)]
MARGINS = [None, 0.95, 0.9, 0.85, 0.8, 0.75]
MODES = {
    "reject 0.2 (default)": dict(threshold_mode="reject", reject_fraction=0.2),
    "reject 0.5": dict(threshold_mode="reject", reject_fraction=0.5),
    "reject 0.8": dict(threshold_mode="reject", reject_fraction=0.8),
    "reject 0.9": dict(threshold_mode="reject", reject_fraction=0.9),
    "youden": dict(threshold_mode="youden"),
    "equal": dict(threshold_mode="equal"),
}
GOAL = (0.95, 0.90)
#: kNN-agreement levels (``MatcherConfig.min_agreement``) of the extra curves (dumps with ``knn_mean`` only)
AGREEMENTS = [0.2, 0.3]


def keep(e: dict, t: float, r: float | None, a: float | None = None) -> bool:
    """The matcher's rule: within the threshold, clearly ahead of a rival of
    another class (``class_margin`` r), and with a kNN agreement (the
    ``knn_mean`` the dump carries, ``min_agreement`` a) of at least a."""
    if e["distance"] > t:
        return False
    if a is not None and e.get("knn_mean", 1.0) < a:
        return False
    ru = e["runner_up_distance"]
    return r is None or ru is None or e["distance"] <= r * ru


def split_counts(s: dict, t: float, r: float | None, a: float | None = None) -> tuple[int, int, int, int]:
    """(known clips, recognized, unknown clips, rejected) of one split."""
    events = [e for e in s["events"] if keep(e, t, r, a)]
    sc = score(events, [tuple(x) for x in s["truth"]], [tuple(g) for g in s["gaps"]], RATE_HZ)
    known = [c for c in sc["per_clip"] if c["label"] != s["left_out"]]
    unknown = [c for c in sc["per_clip"] if c["label"] == s["left_out"]]
    return (
        len(known),
        sum(c["pred"] == c["label"] for c in known),
        len(unknown),
        sum(c["pred"] is None for c in unknown),
    )


def rates(counts: list[tuple[int, int, int, int]]) -> dict:
    k, ko, u, ur = (sum(c[i] for c in counts) for i in range(4))
    return dict(known=ko / max(k, 1), unknown=ur / max(u, 1), known_clips=k, unknown_clips=u)


def objective(r: dict) -> float:
    return min(r["known"] - GOAL[0], r["unknown"] - GOAL[1])


def calibration_distances(cal: dict) -> tuple[np.ndarray, np.ndarray]:
    """(correct, wrong) per calibration query, as ``index.matching.query_distances``."""
    d = np.asarray(cal["d"], dtype=np.float64)
    d[d < 0] = np.inf
    own = np.asarray(cal["own"])
    rows = np.arange(len(d))
    correct = np.where(own >= 0, d[rows, np.maximum(own, 0)], np.inf)
    others = d.copy()
    others[rows[own >= 0], own[own >= 0]] = np.inf
    return correct, others.min(axis=1) if d.shape[1] else np.full(len(d), np.inf)


def mode_threshold(s: dict, mode: dict) -> float:
    return threshold_from(*calibration_distances(s["cal"]), ModelSettings(**mode))


def confidence_check(splits: list[dict], levels=(0.5, 0.8, 0.9, 0.95)) -> dict:
    """Did the former ``MatcherModel.confidence`` (before the calibrated
    probability of tools/confidence_reliability.py) mean the same on every
    index? It was the share of the index's own wrong-class calibration
    queries farther than a distance, so an unknown action (a class left out) should reach confidence
    >= c about 1 - c of the time on any index. Per level: the share of unknown
    clips whose deciding match (no match: confidence 0) reaches it, pooled and
    per held-out actor, and the share of known clips recognized with it."""
    rows = []  # (actor, is_unknown, correct, confidence)
    for s in splits:
        _, wrong = calibration_distances(s["cal"])
        w = np.sort(wrong[np.isfinite(wrong)])
        sc = score(s["events"], [tuple(x) for x in s["truth"]], [tuple(g) for g in s["gaps"]], RATE_HZ)
        for c in sc["per_clip"]:
            conf = 0.0 if c["distance"] is None else 1.0 - np.searchsorted(w, c["distance"], side="left") / w.size
            rows.append((s["actor"], c["label"] == s["left_out"], c["pred"] == c["label"], conf))
    actors = sorted({r[0] for r in rows})
    out = {}
    for lv in levels:
        unk = [r for r in rows if r[1]]
        kn = [r for r in rows if not r[1]]
        out[str(lv)] = dict(
            unknown=float(np.mean([r[3] >= lv for r in unk])),
            unknown_per_actor={a: float(np.mean([r[3] >= lv for r in unk if r[0] == a])) for a in actors},
            known=float(np.mean([r[2] and r[3] >= lv for r in kn])),
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dump", type=Path)
    ap.add_argument("--json", type=Path, help="write the curves and the cross-validated results")
    ap.add_argument("--plot", type=Path, help="write the curves (PNG, matplotlib)")
    args = ap.parse_args(argv)
    dump = json.loads(args.dump.read_text())
    splits = dump["splits"]
    actors = sorted({s["actor"] for s in splits})
    print(f"{args.dump}: {dump['feature_set']}, {len(splits)} splits, held-out actors {', '.join(actors)}, "
          f"run at threshold {splits[0]['top']}; measured on {dump['machine']}")  # fmt: skip
    # per actor and setting: the counts of its splits
    fixed = {(t, r): {a: [split_counts(s, t, r) for s in splits if s["actor"] == a] for a in actors}
             for t, r in product(THRESHOLDS, MARGINS)}  # fmt: skip
    thr = {(s["actor"], s["left_out"]): {m: mode_threshold(s, kw) for m, kw in MODES.items()} for s in splits}
    modes = {(m, r): {a: [split_counts(s, thr[(s["actor"], s["left_out"])][m], r) for s in splits
                          if s["actor"] == a] for a in actors} for m, r in product(MODES, MARGINS)}  # fmt: skip
    pool = lambda table, key, who: rates([c for a in who for c in table[key][a]])  # noqa: E731
    tops = [s["top"] for s in splits]
    top = f"{min(tops):.2f}" if max(tops) - min(tops) < 0.005 else f"{min(tops):.2f}..{max(tops):.2f}"
    out: dict = {"feature_set": dump["feature_set"], "machine": dump["machine"], "splits": len(splits), "top": top}
    out["curve"] = [dict(threshold=t, margin=r, **pool(fixed, (t, r), actors)) for t, r in fixed]
    out["modes"] = []
    for m, r in modes:
        ts = [thr[k][m] for k in thr]
        per_actor = {a: pool(modes, (m, r), [a]) for a in actors}
        out["modes"].append(dict(mode=m, margin=r, t_min=min(ts), t_max=max(ts), **pool(modes, (m, r), actors),
                                 per_actor=per_actor))  # fmt: skip
    out["cv"] = {}
    for name, table in (("fixed threshold and margin", fixed), ("threshold mode and margin", modes)):
        if len(actors) < 2:
            break
        counts, chosen = [], {}
        for a in actors:
            train = [b for b in actors if b != a]
            key = max(table, key=lambda k, tr=tuple(train), tb=table: objective(pool(tb, k, tr)))
            chosen[a] = list(key)
            counts += table[key][a]
        out["cv"][name] = dict(chosen=chosen, **rates(counts))

    out["agreement_curve"] = []
    if all("knn_mean" in e for s in splits for e in s["events"]):
        for a, t, r in product(AGREEMENTS, THRESHOLDS, (None, 0.85)):
            row = rates([split_counts(s, t, r, a) for s in splits])
            out["agreement_curve"].append(dict(threshold=t, margin=r, agreement=a, **row))
    out["confidence"] = confidence_check(splits)
    for row in out["modes"]:
        if row["margin"] in (None, 0.85):
            pa = ", ".join(f"{a} {100 * v['known']:.0f}/{100 * v['unknown']:.0f}" for a, v in row["per_actor"].items())
            pa = "known/unknown per actor: " + pa
            tr = f"t {row['t_min']:.2f}..{row['t_max']:.2f}"
            kn, un = 100 * row["known"], 100 * row["unknown"]
            print(f"mode {row['mode']:>20}, margin {row['margin']!s:>4}: {tr}: "
                  f"known {kn:5.1f} %, unknown rejected {un:5.1f} % ({pa})")  # fmt: skip
    best = max(out["curve"], key=objective)
    print(f"best fixed point (chosen on the test data, optimistic): t {best['threshold']}, margin {best['margin']}: "
          f"known {100 * best['known']:.1f} %, unknown rejected {100 * best['unknown']:.1f} %")  # fmt: skip
    for name, c in out["cv"].items():
        print(f"cross-validated {name}: known {100 * c['known']:.1f} % of {c['known_clips']}, "
              f"unknown rejected {100 * c['unknown']:.1f} % of {c['unknown_clips']}; "
              f"chosen per held-out actor {c['chosen']}")  # fmt: skip
    for c, row in out["confidence"].items():
        per = ", ".join(f"{a} {100 * v:.0f} %" for a, v in row["unknown_per_actor"].items())
        print(f"confidence >= {c}: unknown clips {100 * row['unknown']:.1f} % "
              f"(calibrated: {100 * (1 - float(c)):.0f} %; per actor {per}), "
              f"known clips recognized at it {100 * row['known']:.1f} %")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    if args.plot:
        plot(out, args.plot)
    return 0


def plot(out: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    ax = axes[0]
    for r, ls in ((None, "-"), (0.85, "--")):
        c = [p for p in out["curve"] if p["margin"] == r]
        x = [p["threshold"] for p in c]
        tag = "distance only" if r is None else f"class margin {r}"
        ax.plot(x, [100 * p["known"] for p in c], "o" + ls, color="C0", ms=3, label=f"known recognized, {tag}")
        ax.plot(x, [100 * p["unknown"] for p in c], "s" + ls, color="C1", ms=3, label=f"unknown rejected, {tag}")
    for a, ls in zip(AGREEMENTS, ("-.", (0, (1, 1)))):
        c = [p for p in out.get("agreement_curve", []) if p["margin"] is None and p["agreement"] == a]
        if c:
            x = [p["threshold"] for p in c]
            tag = f"min_agreement {a}"
            ax.plot(x, [100 * p["known"] for p in c], ls=ls, color="C2", label=f"known recognized, {tag}")
            ax.plot(x, [100 * p["unknown"] for p in c], ls=ls, color="C3", label=f"unknown rejected, {tag}")
    ax.axhline(95, color="C0", ls=":", lw=0.8)
    ax.axhline(90, color="C1", ls=":", lw=0.8)
    ax.set_xlabel("threshold t on the normalized distance (fixed)")
    ax.set_ylabel("% of held-out-actor clips")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax = axes[1]
    for r, mk in ((None, "o-"), (0.85, "s--")):
        c = [p for p in out["curve"] if p["margin"] == r]
        ax.plot([100 * p["unknown"] for p in c], [100 * p["known"] for p in c], mk, ms=3,
                label="fixed t" + ("" if r is None else f", margin {r}"))  # fmt: skip
    for row in out["modes"]:
        if row["margin"] in (None, 0.85):
            ax.plot(100 * row["unknown"], 100 * row["known"], "k^" if row["margin"] is None else "kv", ms=5)
            ax.annotate(row["mode"].split(" (")[0] + ("" if row["margin"] is None else " +m"),
                        (100 * row["unknown"], 100 * row["known"]), fontsize=6)  # fmt: skip
    for a, mk in zip(AGREEMENTS, ("d-.", "x:")):
        c = [p for p in out.get("agreement_curve", []) if p["margin"] is None and p["agreement"] == a]
        if c:
            ux, ky = [100 * p["unknown"] for p in c], [100 * p["known"] for p in c]
            ax.plot(ux, ky, mk, ms=3, color="C2" if a == AGREEMENTS[0] else "C3", label=f"fixed t, min_agreement {a}")
    ax.axvline(90, color="k", ls=":", lw=0.8)
    ax.axhline(95, color="k", ls=":", lw=0.8)
    ax.set_ylim(60, 100)  # the trade-off region (the curve runs down to 0 at t = 0.5)
    ax.set_xlabel("% unknown rejected")
    ax.set_ylabel("% known recognized")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.suptitle(
        f"open set, {out['feature_set']}, leave one actor and one class out ({out['splits']} splits; "
        f"one run per split at threshold {out.get('top', '?')}, smaller thresholds cut its final matches)",
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    raise SystemExit(main())
