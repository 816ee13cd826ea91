"""Open-set rules over the raw runs of ``tools/eval_open_set.py --dump``.

Each split of the dump is one run at a large threshold (``top``); a rule
keeps or drops each final match after the fact, the clips are scored again
(``tools.eval_stream.score``: per clip the kept match overlapping it most) and
pooled: *known recognized* (clips of classes in the index carrying their
class) and *unknown rejected* (clips of the left-out class with no match).
Rules, on a match of normalized distance d:

* ``distance``: d <= t (the plain threshold);
* ``margin``: d <= t and d <= r * min(runner-up, t), the runner-up being the
  best rival match of another class (``class_margin`` in the matcher);
* ``support``: d <= t and at least k distinct motions of its class among
  its rivals;
* ``calibrated``: the margin rule with (t, r) chosen per index on its own
  calibration record (``index.matching.class_distances``: each threshold-run
  query's best distance per class; its own class is a known match, the
  others with its own class left out an unknown one), no stream data used.

The post-hoc cut is an approximation of running the matcher at t (with a
smaller epsilon SPRING may end a match elsewhere, and a rival the large
threshold let win could lose). Cross-validation over actors: the settings of
each rule are chosen on the splits of two held-out actors (objective: the
smaller of known - 95 % and unknown - 90 %) and reported on the third.

    .venv/bin/python tools/open_set_curve.py /tmp/os12/tp_top13.json --plot docs/img/open_set_hdm05.png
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

RATE_HZ = 30.0
THRESHOLDS = [float(round(x, 2)) for x in np.arange(0.5, 1.31, 0.05)]
MARGINS = [0.6, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95, 1.0]
SUPPORTS = [1, 2, 3, 4, 5, 6]
GOAL = (0.95, 0.90)


def keep_distance(e: dict, t: float) -> bool:
    return e["distance"] <= t


def keep_margin(e: dict, t: float, r: float) -> bool:
    ru = e["runner_up_distance"] if e["runner_up_distance"] is not None else np.inf
    return e["distance"] <= t and e["distance"] <= r * min(ru, t)


def keep_support(e: dict, t: float, k: int) -> bool:
    return e["distance"] <= t and e["support"] >= k


def split_counts(s: dict, keep) -> tuple[int, int, int, int]:
    """(known clips, recognized, unknown clips, rejected) of one split under ``keep``."""
    events = [e for e in s["events"] if keep(e)]
    sc = score(events, [tuple(x) for x in s["truth"]], [tuple(g) for g in s["gaps"]], RATE_HZ)
    known = [c for c in sc["per_clip"] if c["label"] != s["left_out"]]
    unknown = [c for c in sc["per_clip"] if c["label"] == s["left_out"]]
    return (
        len(known),
        sum(c["pred"] == c["label"] for c in known),
        len(unknown),
        sum(c["pred"] is None for c in unknown),
    )


def pooled(splits: list[dict], keep_of) -> tuple[float, float, int, int]:
    """(known recognized, unknown rejected, known clips, unknown clips) pooled;
    ``keep_of(split) -> keep(event)``."""
    k = ko = u = ur = 0
    for s in splits:
        a, b, c, d = split_counts(s, keep_of(s))
        k, ko, u, ur = k + a, ko + b, u + c, ur + d
    return ko / max(k, 1), ur / max(u, 1), k, u


def objective(known: float, unknown: float) -> float:
    return min(known - GOAL[0], unknown - GOAL[1])


def calibration_rates(cal: dict, t: float, r: float) -> tuple[float, float]:
    """The margin rule (t, r) on an index's own calibration queries: share of
    known-class queries accepted with their own class, share of left-out
    (own class removed) queries rejected."""
    d = np.asarray(cal["d"], dtype=np.float64)
    d[d < 0] = np.inf
    own = np.asarray(cal["own"])
    ok = (own >= 0) & np.isfinite(d[np.arange(len(d)), np.maximum(own, 0)])
    d, own = d[ok], own[ok]
    if not len(d):
        return 0.0, 0.0
    rows = np.arange(len(d))
    mine = d[rows, own]
    others = d.copy()
    others[rows, own] = np.inf
    srt = np.sort(others, axis=1)
    best_other, second_other = srt[:, 0], (srt[:, 1] if srt.shape[1] > 1 else np.full(len(d), np.inf))
    known_ok = (mine < best_other) & (mine <= t) & (mine <= r * np.minimum(best_other, t))
    accept_unknown = (best_other <= t) & (best_other <= r * np.minimum(second_other, t))
    return float(known_ok.mean()), float(1.0 - accept_unknown.mean())


def choose_calibrated(cal: dict) -> tuple[float, float]:
    """(t, r) maximizing the objective on the index's own calibration."""
    grid = [(objective(*calibration_rates(cal, t, r)), -t, r, t) for t, r in product(THRESHOLDS, MARGINS)]
    best = max(grid)
    return best[3], best[2]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dump", type=Path)
    ap.add_argument("--json", type=Path, help="write curves and cross-validated results")
    ap.add_argument("--plot", type=Path, help="write the curves (PNG, matplotlib)")
    args = ap.parse_args(argv)
    dump = json.loads(args.dump.read_text())
    splits = dump["splits"]
    actors = sorted({s["actor"] for s in splits})
    print(f"dump {args.dump}: {dump['feature_set']}, {len(splits)} splits, held-out actors {', '.join(actors)}, "
          f"run at threshold {splits[0]['top']}, measured on {dump['machine']}")  # fmt: skip
    out: dict = {"feature_set": dump["feature_set"], "machine": dump["machine"], "curves": {}, "cv": {}}

    rules = {
        "distance": (lambda t: lambda s: lambda e: keep_distance(e, t), [(t,) for t in THRESHOLDS]),
        "margin": (
            lambda t, r: lambda s: lambda e: keep_margin(e, t, r),
            [(t, r) for t, r in product(THRESHOLDS, MARGINS)],
        ),
        "support": (
            lambda t, k: lambda s: lambda e: keep_support(e, t, k),
            [(t, k) for t, k in product(THRESHOLDS, SUPPORTS)],
        ),
    }
    table: dict[str, dict[str, dict[tuple, tuple]]] = {}
    for name, (make, grid) in rules.items():
        table[name] = {a: {p: pooled([s for s in splits if s["actor"] == a], make(*p)) for p in grid} for a in actors}
    # curves over t, all actors pooled, each rule at its best second parameter (pooled)
    for name, (make, grid) in rules.items():
        curve = []
        for p in grid:
            k = sum(table[name][a][p][0] * table[name][a][p][2] for a in actors)
            kn = sum(table[name][a][p][2] for a in actors)
            u = sum(table[name][a][p][1] * table[name][a][p][3] for a in actors)
            un = sum(table[name][a][p][3] for a in actors)
            curve.append(dict(params=list(p), known=k / kn, unknown=u / un))
        out["curves"][name] = curve
    # cross-validation: choose on two actors, report on the third
    for name, (make, grid) in rules.items() if len(actors) > 1 else ():
        k = kn = u = un = 0.0
        chosen = {}
        for a in actors:
            train = [b for b in actors if b != a]

            def pooled_train(p: tuple) -> float:
                kk = sum(table[name][b][p][0] * table[name][b][p][2] for b in train)
                kkn = sum(table[name][b][p][2] for b in train)
                uu = sum(table[name][b][p][1] * table[name][b][p][3] for b in train)
                uun = sum(table[name][b][p][3] for b in train)
                return objective(kk / kkn, uu / uun)

            p = max(grid, key=pooled_train)
            chosen[a] = list(p)
            ko, ur, kc, uc = table[name][a][p]
            k, kn, u, un = k + ko * kc, kn + kc, u + ur * uc, un + uc
        out["cv"][name] = dict(chosen=chosen, known=k / kn, unknown=u / un, known_clips=kn, unknown_clips=un)
    # the per-index calibrated margin rule: no stream data used for the choice
    params = {id(s): choose_calibrated(s["cal"]) for s in splits}
    ko, ur, kc, uc = pooled(splits, lambda s: lambda e, p=params[id(s)]: keep_margin(e, *p))
    ts = [p[0] for p in params.values()]
    rs = [p[1] for p in params.values()]
    out["cv"]["calibrated"] = dict(known=ko, unknown=ur, known_clips=kc, unknown_clips=uc,
                                   t_range=[min(ts), max(ts)], r_range=[min(rs), max(rs)])  # fmt: skip
    # and the index's calibrated threshold (reject mode) as the matcher uses it today
    ko, ur, kc, uc = pooled(splits, lambda s: lambda e, t=s["calibrated_threshold"]: keep_distance(e, t))
    out["cv"]["calibrated threshold (today)"] = dict(known=ko, unknown=ur, known_clips=kc, unknown_clips=uc)

    for name, c in out["curves"].items():
        best = max(c, key=lambda x: objective(x["known"], x["unknown"]))
        print(f"{name:>10}: best pooled point {best['params']}: known {100 * best['known']:.1f} %, "
              f"unknown rejected {100 * best['unknown']:.1f} % (chosen on the test data: optimistic)")  # fmt: skip
    for name, c in out["cv"].items():
        extra = f", chosen {c['chosen']}" if "chosen" in c else ""
        if "t_range" in c:
            extra = f", t {c['t_range']}, r {c['r_range']}"
        print(f"CV {name:>28}: known {100 * c['known']:.1f} % of {c['known_clips']:.0f}, "
              f"unknown rejected {100 * c['unknown']:.1f} % of {c['unknown_clips']:.0f}{extra}")  # fmt: skip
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
    c = out["curves"]["distance"]
    x = [p["params"][0] for p in c]
    ax.plot(x, [100 * p["known"] for p in c], "o-", ms=3, label="known recognized, distance only")
    ax.plot(x, [100 * p["unknown"] for p in c], "s-", ms=3, label="unknown rejected, distance only")
    cm = out["curves"]["margin"]
    r_best = max(cm, key=lambda p: objective(p["known"], p["unknown"]))["params"][1]
    cm = [p for p in cm if p["params"][1] == r_best]
    ax.plot(x, [100 * p["known"] for p in cm], "o--", ms=3, label=f"known, margin {r_best}")
    ax.plot(x, [100 * p["unknown"] for p in cm], "s--", ms=3, label=f"unknown, margin {r_best}")
    ax.axhline(95, color="C0", ls=":", lw=0.8)
    ax.axhline(90, color="C1", ls=":", lw=0.8)
    ax.set_xlabel("threshold t on the normalized distance")
    ax.set_ylabel("% of held-out-actor clips")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax = axes[1]
    for name, mk in (("distance", "o-"), ("margin", "."), ("support", "x")):
        pts = out["curves"][name]
        ax.plot([100 * p["unknown"] for p in pts], [100 * p["known"] for p in pts], mk, ms=3, label=name)
    ax.axvline(90, color="k", ls=":", lw=0.8)
    ax.axhline(95, color="k", ls=":", lw=0.8)
    ax.set_xlabel("% unknown rejected")
    ax.set_ylabel("% known recognized")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.suptitle(f"HDM05 open set, {out['feature_set']}, leave one actor and one class out", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    raise SystemExit(main())
