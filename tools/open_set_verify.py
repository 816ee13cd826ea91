"""Open-set decision rules on final matches, cross-validated over actors.

Reads the raw runs of ``tools/eval_open_set.py --thresholds cal --dump FILE``
(each split: one matcher run at the index's own calibrated threshold, every
final match with its best rival of another class and the per-frame kNN
agreement along its stream segment). A rule keeps or drops each final match
*after* the recognizer chose it: a dropped match still suppressed its rivals,
exactly as ``MatcherConfig.class_margin`` and ``min_agreement`` do in the
matcher, so the figures here are those of a real run with the rule (the
distance cut is exact too while it stays at or below the run's threshold).

A match of normalized distance d is kept when all hold:

* d <= t, t from a threshold mode on the split's own calibration
  (``index.matching.threshold_from``: "reject" r, "youden", "equal"), capped
  at the run's threshold;
* d <= margin x (its best rival of another class), when it has one;
* its kNN agreement (share of the segment's stream frames with at least one
  of their ``knn_k`` nearest index poses in the matched class; ``knn_mean``:
  mean share of the neighbours) >= a.

Per clip the kept match overlapping it most decides (``tools.eval_stream.score``):
*known recognized* (a clip of a class in the index, carrying its class) and
*unknown rejected* (a clip of the left-out class with no match). Cross-
validation: the rule is chosen on the splits of the other held-out actors and
scored on the held-out one, pooled over the folds. Objectives: "unknown>=90":
the most known recognized among the rules rejecting >= 90 % of unknown clips on
the training actors (the rule rejecting most if none does); "deficit": the
smaller of known - 95 % and unknown - 90 % (tools/open_set_curve.py's).

    .venv/bin/python tools/open_set_verify.py /tmp/open_cal.json --json /tmp/verify.json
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

from tools.open_set_curve import calibration_distances  # noqa: E402
from torquematch.index.matching import ModelSettings, threshold_from  # noqa: E402

RATE_HZ = 30.0
MODES = {
    "reject 0.2": dict(threshold_mode="reject", reject_fraction=0.2),
    "reject 0.5": dict(threshold_mode="reject", reject_fraction=0.5),
    "reject 0.7": dict(threshold_mode="reject", reject_fraction=0.7),
    "reject 0.8": dict(threshold_mode="reject", reject_fraction=0.8),
    "reject 0.9": dict(threshold_mode="reject", reject_fraction=0.9),
    "youden": dict(threshold_mode="youden"),
    "equal": dict(threshold_mode="equal"),
}
#: per-class thresholds (``per_class_thresholds``) at these prices of an accepted unknown
PER_CLASS = {f"per-class mu {mu:g}": mu for mu in (0.5, 1.0, 2.0, 4.0)}
MARGINS = [None, 0.95, 0.9, 0.85, 0.8]
AGREE = (
    [("knn_any", a) for a in (0.0, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)]
    + [("knn_mean", a) for a in (0.1, 0.2, 0.3, 0.4, 0.5, 0.6)]
    + [("knn_top1", a) for a in (0.2, 0.3, 0.4, 0.5, 0.6)]
)


class Split:
    """One split's final matches and clips, with the clip x match overlaps precomputed."""

    def __init__(self, s: dict):
        self.actor, self.left_out, self.top = s["actor"], s["left_out"], float(s["top"])
        ev = s["events"]
        half = 0.5 / RATE_HZ
        truth = [tuple(x) for x in s["truth"]]
        e0 = np.array([e["start_s"] for e in ev]) - half
        e1 = np.array([e["end_s"] for e in ev]) + half
        c0 = np.array([t[0] for t in truth]) - half
        c1 = np.array([t[1] for t in truth]) + half
        ov = np.minimum(c1[:, None], e1[None, :]) - np.maximum(c0[:, None], e0[None, :])
        self.ov = np.where(ov > 0, ov, 0.0)  # (clips, events)
        self.clip_label = np.array([t[2] for t in truth])
        self.ev_label = np.array([e["label"] for e in ev])
        self.d = np.array([e["distance"] for e in ev])
        ru = np.array([np.inf if e["runner_up_distance"] is None else e["runner_up_distance"] for e in ev])
        self.ratio = self.d / ru
        self.stat = {k: np.array([e.get(k, 1.0) for e in ev]) for k in ("knn_any", "knn_mean", "knn_top1")}
        self.unknown = self.clip_label == self.left_out
        self.cal = calibration_distances(s["cal"])
        self.thr = {m: min(threshold_from(*self.cal, ModelSettings(**kw)), self.top) for m, kw in MODES.items()}
        names = s["cal"]["names"]
        col = np.array([names.index(lb) if lb in names else -1 for lb in self.ev_label], dtype=np.int64)
        for m, mu in PER_CLASS.items():
            tk = np.minimum(per_class_thresholds(s["cal"], mu, self.top), self.top)
            self.thr[m] = np.where(col >= 0, tk[np.maximum(col, 0)], self.top) if col.size else np.zeros(0)

    def counts(self, keep: np.ndarray) -> tuple[int, int, int, int]:
        """(known clips, recognized, unknown clips, rejected) with the kept matches."""
        ov = np.where(keep[None, :], self.ov, 0.0)
        has = ov.max(axis=1, initial=0.0) > 0
        pred = np.where(has, self.ev_label[ov.argmax(axis=1)] if ov.shape[1] else "", None)
        k = ~self.unknown
        return (
            int(k.sum()),
            int((pred[k] == self.clip_label[k]).sum()),
            int(self.unknown.sum()),
            int((~has[self.unknown]).sum()),
        )

    def keep(self, mode: str, margin: float | None, agree: tuple[str, float]) -> np.ndarray:
        ok = self.d <= self.thr[mode]
        if margin is not None:
            ok &= self.ratio <= margin
        stat, a = agree
        return ok & (self.stat[stat] >= a)


def per_class_thresholds(cal: dict, mu: float, fallback: float) -> np.ndarray:
    """(C,) a threshold per class from the index's own calibration: class k's
    correct distances (its queries' distance to their own class) against the
    wrong ones landing on it (queries whose nearest other class is k: what an
    action absent from the index would be matched as); t_k maximizes
    #correct <= t - mu * #wrong <= t (midway to the next distance). A class
    without correct distances (one example) keeps ``fallback``."""
    d = np.asarray(cal["d"], dtype=np.float64)
    d[d < 0] = np.inf
    own = np.asarray(cal["own"])
    n_cls = d.shape[1]
    others = d.copy()
    rows = np.flatnonzero(own >= 0)
    others[rows, own[rows]] = np.inf
    near = others.argmin(axis=1) if n_cls else np.zeros(0, dtype=np.int64)
    wrong_d = others.min(axis=1) if n_cls else np.zeros(0)
    out = np.full(n_cls, fallback)
    for k in range(n_cls):
        c = d[own == k, k]
        c = c[np.isfinite(c)]
        if not c.size:
            continue
        w = wrong_d[(near == k) & np.isfinite(wrong_d)]
        vals = np.unique(np.concatenate([c, w, [fallback]]))
        gain = np.array([(c <= v).sum() - mu * (w <= v).sum() for v in vals])
        i = int(np.argmax(gain))
        out[k] = 0.5 * (vals[i] + vals[i + 1]) if i + 1 < vals.size else vals[i]
    return out


def rates(c: list[tuple[int, int, int, int]]) -> dict:
    k, ko, u, ur = (sum(x[i] for x in c) for i in range(4))
    return dict(known=ko / max(k, 1), unknown=ur / max(u, 1), known_clips=k, unknown_clips=u)


#: base settings whose kNN-agreement level is cross-validated alone, and the known-recognized cost allowed
BASES = [("reject 0.2", None), ("reject 0.5", None), ("reject 0.9", None), ("reject 0.9", 0.85), ("youden", 0.85)]
COST = 0.01

OBJECTIVES = {
    "unknown>=90": lambda r: (r["unknown"] >= 0.90, r["known"] if r["unknown"] >= 0.90 else r["unknown"]),
    "deficit": lambda r: min(r["known"] - 0.95, r["unknown"] - 0.90),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dump", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    dump = json.loads(args.dump.read_text())
    splits = [Split(s) for s in dump["splits"]]
    actors = sorted({s.actor for s in splits})
    rules = list(product(list(MODES) + list(PER_CLASS), MARGINS, AGREE))
    table = {r: {a: [s.counts(s.keep(*r)) for s in splits if s.actor == a] for a in actors} for r in rules}
    pool = lambda r, who: rates([c for a in who for c in table[r][a]])  # noqa: E731
    tops = [s.top for s in splits]
    print(
        f"{args.dump}: {dump['feature_set']}, {len(splits)} splits, actors {', '.join(actors)}, "
        f"run at the calibrated threshold {min(tops):.2f}..{max(tops):.2f}; measured on {dump['machine']}"
    )
    out: dict = {"feature_set": dump["feature_set"], "machine": dump["machine"], "splits": len(splits), "rules": []}
    for r in rules:
        row = pool(r, actors)
        out["rules"].append(dict(mode=r[0], margin=r[1], agree=list(r[2]), **row,
                                 per_actor={a: pool(r, [a]) for a in actors}))  # fmt: skip
    show = [
        ("reject 0.2", None, ("knn_any", 0.0)),
        ("reject 0.9", None, ("knn_any", 0.0)),
        ("reject 0.9", 0.85, ("knn_any", 0.0)),
        ("youden", 0.85, ("knn_any", 0.0)),
    ]
    for r in show + [r for r in rules if r[2][1] > 0 and r[1] in (None, 0.85) and r[0] in ("reject 0.2", "reject 0.9")]:
        row = pool(r, actors)
        pa = ", ".join(f"{a} {100 * pool(r, [a])['known']:.0f}/{100 * pool(r, [a])['unknown']:.0f}" for a in actors)
        print(f"  {r[0]:>10}  margin {r[1]!s:>4}  {r[2][0]} >= {r[2][1]:<4}: known {100 * row['known']:5.1f} %, "
              f"unknown rejected {100 * row['unknown']:5.1f} %  ({pa})")  # fmt: skip
    out["cv"] = {}
    if len(actors) > 1:
        for name, obj in OBJECTIVES.items():
            for space, sub in (
                ("distance + margin", [r for r in rules if r[2] == ("knn_any", 0.0)]),
                ("distance + margin + kNN agreement", rules),
            ):
                counts, chosen = [], {}
                for a in actors:
                    train = [b for b in actors if b != a]
                    best = max(sub, key=lambda r, tr=train: obj(pool(r, tr)))
                    chosen[a] = [best[0], best[1], list(best[2])]
                    counts += table[best][a]
                res = rates(counts)
                out["cv"][f"{name} / {space}"] = dict(chosen=chosen, **res)
                print(
                    f"cross-validated ({name}; {space}): known {100 * res['known']:.1f} % of {res['known_clips']}, "
                    f"unknown rejected {100 * res['unknown']:.1f} % of {res['unknown_clips']}; chosen {chosen}"
                )
    # the matcher's cue (MatcherConfig.min_agreement = the knn_mean statistic) on a fixed base setting: its level
    # chosen on the other actors, the most unknown rejected at a known-recognized cost of at most COST there
    out["cv_level"] = {}
    for base in BASES:
        if len(actors) < 2 or base[0] not in MODES and base[0] not in PER_CLASS:
            continue
        levels = [r for r in rules if (r[0], r[1]) == base and r[2][0] in ("knn_mean",)]
        plain = (base[0], base[1], ("knn_any", 0.0))
        counts, chosen = [], {}
        for a in actors:
            train = [b for b in actors if b != a]
            floor = pool(plain, train)["known"] - COST
            ok = [r for r in levels if pool(r, train)["known"] >= floor]
            best = max(ok, key=lambda r, tr=train: pool(r, tr)["unknown"]) if ok else plain
            chosen[a] = best[2][1] if best in levels else 0.0
            counts += table[best][a]
        res, ref = rates(counts), pool(plain, actors)
        key = f"{base[0]}, margin {base[1]}"
        out["cv_level"][key] = dict(chosen=chosen, without=ref, **res)
        print(
            f"cross-validated min_agreement on {key}: known {100 * res['known']:.1f} %, unknown rejected "
            f"{100 * res['unknown']:.1f} % (without: {100 * ref['known']:.1f} / {100 * ref['unknown']:.1f}); "
            f"level chosen per held-out actor {chosen}"
        )
    best = max(rules, key=lambda r: OBJECTIVES["unknown>=90"](pool(r, actors)))
    row = pool(best, actors)
    print(f"best in hindsight (unknown>=90, optimistic): {best}: known {100 * row['known']:.1f} %, "
          f"unknown {100 * row['unknown']:.1f} %")  # fmt: skip
    ceiling = max(pool(r, actors)["known"] for r in rules)
    print(f"known-recognized ceiling of this run (no rule drops a correct match): {100 * ceiling:.1f} %")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
