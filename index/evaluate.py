"""The thesis's retrieval experiments on a labelled motion set.

Every labelled motion is a query against a database of the others:

* protocol ``"loao"`` (leave one actor out): the database holds only motions
  of other actors (the scaling is recomputed on that database);
* protocol ``"all"`` (all-in): the database holds every motion but the query.

For each query, R = the number of database motions with the query's label.
The two-stage query of ``index.search`` ranks its kNN candidates (widened
until there are at least k of them); the returned list is the top k with
k = R unless a fixed k is given, so by default precision@k = recall@k =
R-precision. Metrics:

* per query: precision = tp / k, recall = tp / R, R-precision (precision at
  R), average precision over the candidate ranking (relevant motions that are
  not among the candidates count as never retrieved: precision 0), and, for
  comparison, average precision over the exhaustive ranking of every database
  motion by S (``average_precision_full``: what the kNN stage costs);
* per class: the mean of those over the class's queries; and the thesis's
  classification form: each query is given the label of its best match
  (1-NN), class precision = tp / (tp + fp) and recall = tp / (tp + fn) over
  those predicted labels;
* mean R-precision and mean average precision over all queries;
* a class-to-class matrix of mean distance S (every query against every
  database motion, not only the candidates).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from .errors import UsageError
from .progress import STDERR
from .search import DEFAULT_DISTANCE, DistanceParams, candidate_motions, rank_motions
from .store import DEFAULT_SCALING, TorqueIndex

PROTOCOLS = ("loao", "all")


# ---------------------------------------------------------------------------
# Metrics on one ranking


def same_origin(motion: dict) -> str:
    """The clip a motion record comes from: ``copy_of`` for an augmented copy
    (index.augment), else its source path (or name)."""
    return str(motion.get("copy_of") or motion.get("source") or motion.get("name"))


def precision_recall_at_k(ranked_relevant: Sequence[bool], k: int, n_relevant: int) -> tuple[float, float]:
    """(tp / k, tp / R) of a ranking given as relevance flags, best first."""
    rel = np.asarray(ranked_relevant, dtype=bool)[:k]
    tp = int(rel.sum())
    return (tp / k if k else 0.0), (tp / n_relevant if n_relevant else 0.0)


def average_precision(ranked_relevant: Sequence[bool], n_relevant: int) -> float:
    """Mean over the R relevant items of the precision at each one's rank;
    relevant items absent from the ranking contribute 0."""
    rel = np.asarray(ranked_relevant, dtype=bool)
    if n_relevant == 0:
        return 0.0
    hits = np.flatnonzero(rel)
    if len(hits) == 0:
        return 0.0
    prec = np.arange(1, len(hits) + 1) / (hits + 1)
    return float(prec.sum() / n_relevant)


def classification_scores(true_labels: Sequence[str], predicted: Sequence[str | None]) -> dict[str, dict]:
    """Per class tp, fp, fn, precision tp/(tp+fp), recall tp/(tp+fn)."""
    classes = sorted(set(true_labels))
    out = {}
    t = np.asarray(true_labels, dtype=object)
    p = np.asarray(predicted, dtype=object)
    for c in classes:
        tp = int(np.sum((t == c) & (p == c)))
        fp = int(np.sum((t != c) & (p == c)))
        fn = int(np.sum((t == c) & (p != c)))
        out[c] = {
            "tp": tp,
            "fp": fp,
            "fn": fn,
            "precision": tp / (tp + fp) if tp + fp else 0.0,
            "recall": tp / (tp + fn) if tp + fn else 0.0,
        }
    return out


# ---------------------------------------------------------------------------


@dataclass
class EvalResult:
    """The outcome of one evaluation run (one feature set, one protocol)."""

    feature_set: str
    protocol: str
    settings: dict
    queries: list[dict] = field(default_factory=list)
    per_class: dict[str, dict] = field(default_factory=dict)
    classification: dict[str, dict] = field(default_factory=dict)
    mean_r_precision: float = 0.0
    mean_average_precision: float = 0.0
    mean_average_precision_full: float = 0.0  # AP over the exhaustive ranking (no kNN stage)
    mean_precision: float = 0.0
    mean_recall: float = 0.0
    accuracy_1nn: float = 0.0
    classes: list[str] = field(default_factory=list)
    class_distance: np.ndarray | None = None  # (C, C) mean S, query class x DB class
    seconds: float = 0.0
    n_poses: int = 0

    def to_dict(self) -> dict:
        return {
            "feature_set": self.feature_set,
            "protocol": self.protocol,
            "settings": self.settings,
            "n_queries": len(self.queries),
            "n_poses": self.n_poses,
            "mean_r_precision": self.mean_r_precision,
            "mean_average_precision": self.mean_average_precision,
            "mean_average_precision_full": self.mean_average_precision_full,
            "mean_precision": self.mean_precision,
            "mean_recall": self.mean_recall,
            "accuracy_1nn": self.accuracy_1nn,
            "per_class": self.per_class,
            "classification": self.classification,
            "classes": self.classes,
            "class_distance": None if self.class_distance is None else self.class_distance.tolist(),
            "seconds": self.seconds,
            "queries": self.queries,
        }


def evaluate(
    features_per_motion: Sequence[np.ndarray],
    motions: Sequence[dict],
    config: Any,
    protocol: str = "loao",
    k: int | None = None,
    knn_k: int = 16,
    scaling: str = DEFAULT_SCALING,
    params: DistanceParams = DEFAULT_DISTANCE,
    progress: TextIO | None = STDERR,
    feature_set: str | None = None,
) -> EvalResult:
    """Run the retrieval experiment on labelled motions.

    features_per_motion : raw features (F_i, D) per motion
    motions : records with at least "label" and (for loao) "actor"; unlabelled
        motions stay in the databases but are not queried
    k : results per query, None for k = R (R-precision)
    Returns an EvalResult.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    t0 = time.perf_counter()
    labels = [m.get("label") for m in motions]
    actors = [m.get("actor") for m in motions]
    if protocol == "loao" and any(a is None for a, l in zip(actors, labels) if l is not None):
        raise ValueError("leave-one-actor-out needs the actor of every labelled motion")
    full = TorqueIndex.from_features(features_per_motion, motions, config, scaling=scaling)
    fs = feature_set or full.config_dict.get("feature_set", "?")
    classes = sorted({l for l in labels if l is not None})
    cidx = {c: i for i, c in enumerate(classes)}
    dist_sum = np.zeros((len(classes), len(classes)))
    dist_cnt = np.zeros((len(classes), len(classes)))

    # One database per fold: (index, global motion ids of its motions).
    folds: dict[Any, tuple[TorqueIndex, np.ndarray]] = {}

    # A query's own copies (index.augment) are never hits: same origin, same exclusion.
    origins = [same_origin(m) for m in motions]
    by_origin: dict[str, set] = {}
    for i, o in enumerate(origins):
        by_origin.setdefault(o, set()).add(i)

    def fold_for(q: int) -> tuple[TorqueIndex, np.ndarray, set]:
        if protocol == "all":
            return full, np.arange(full.n_motions), by_origin[origins[q]]
        key = actors[q]
        if key not in folds:
            ids = np.array([i for i, a in enumerate(actors) if a != key], dtype=np.int64)
            folds[key] = (full.subset(ids), ids)
        db, ids = folds[key]
        return db, ids, {i for i in by_origin[origins[q]] if actors[i] != key}

    result = EvalResult(
        feature_set=fs,
        protocol=protocol,
        settings={
            "k": "R" if k is None else int(k),
            "knn_k": knn_k,
            "scaling": scaling,
            **params.to_dict(),
        },
        classes=classes,
        n_poses=full.n_poses,
    )
    queries = [i for i, l in enumerate(labels) if l is not None and motions[i].get("copy_of") is None]
    true_l, pred_l = [], []
    for n, q in enumerate(queries, start=1):
        db, ids, exclude_global = fold_for(q)
        local_exclude = [int(np.searchsorted(ids, e)) for e in exclude_global]
        db_labels = np.array([labels[i] for i in ids], dtype=object)
        keep = np.ones(len(ids), dtype=bool)
        keep[local_exclude] = False
        relevant = (db_labels == labels[q]) & keep
        r = int(relevant.sum())
        if r == 0:
            if progress:
                print(
                    f"[{fs} {protocol} {n}/{len(queries)}] {motions[q].get('name')}: "
                    "no relevant motion in the database, not scored",
                    file=progress,
                )
            continue
        kk = r if k is None else int(k)
        qs = db.scale_features(full.motion_features(q, scaled=False))
        cands, used_k = candidate_motions(db, qs, knn_k, min_count=kk, exclude=local_exclude)
        others = np.flatnonzero(keep)
        dist = rank_motions(db, qs, others, params)
        d_of = np.full(len(ids), np.inf)
        d_of[others] = dist
        cand_order = cands[np.argsort(d_of[cands], kind="stable")]
        rel_ranked = relevant[cand_order]
        prec, rec = precision_recall_at_k(rel_ranked, kk, r)
        rprec, _ = precision_recall_at_k(rel_ranked, r, r)
        ap = average_precision(rel_ranked, r)
        full_order = others[np.argsort(dist, kind="stable")]
        ap_full = average_precision(relevant[full_order], r)
        top = int(cand_order[0])
        pred = db_labels[top]
        true_l.append(labels[q])
        pred_l.append(pred)
        qa = cidx[labels[q]]
        for j, dj in zip(others, dist):
            lj = db_labels[j]
            if lj in cidx:
                dist_sum[qa, cidx[lj]] += dj
                dist_cnt[qa, cidx[lj]] += 1
        result.queries.append(
            {
                "query": motions[q].get("name"),
                "label": labels[q],
                "actor": actors[q],
                "n_relevant": r,
                "k": kk,
                "n_candidates": int(len(cands)),
                "knn_k_used": used_k,
                "precision": prec,
                "recall": rec,
                "r_precision": rprec,
                "average_precision": ap,
                "average_precision_full": ap_full,
                "top1": db.motions[top].get("name"),
                "top1_label": pred,
                "top1_distance": float(d_of[top]),
            }
        )
        if progress:
            print(
                f"[{fs} {protocol} {n}/{len(queries)}] {motions[q].get('name')}: R-prec {rprec:.2f} AP {ap:.2f} "
                f"({len(cands)} candidates)",
                file=progress,
                flush=True,
            )
    qs_list = result.queries
    for c in classes:
        rows = [x for x in qs_list if x["label"] == c]
        if rows:
            result.per_class[c] = {
                "n_queries": len(rows),
                "precision": float(np.mean([x["precision"] for x in rows])),
                "recall": float(np.mean([x["recall"] for x in rows])),
                "r_precision": float(np.mean([x["r_precision"] for x in rows])),
                "average_precision": float(np.mean([x["average_precision"] for x in rows])),
            }
    result.classification = classification_scores(true_l, pred_l)
    if qs_list:
        result.mean_r_precision = float(np.mean([x["r_precision"] for x in qs_list]))
        result.mean_average_precision = float(np.mean([x["average_precision"] for x in qs_list]))
        result.mean_average_precision_full = float(np.mean([x["average_precision_full"] for x in qs_list]))
        result.mean_precision = float(np.mean([x["precision"] for x in qs_list]))
        result.mean_recall = float(np.mean([x["recall"] for x in qs_list]))
        result.accuracy_1nn = float(np.mean([a == b for a, b in zip(true_l, pred_l)]))
    with np.errstate(invalid="ignore", divide="ignore"):
        result.class_distance = np.where(dist_cnt > 0, dist_sum / np.maximum(dist_cnt, 1), np.nan)
    result.seconds = time.perf_counter() - t0
    return result


# ---------------------------------------------------------------------------
# kNN timing (thesis Table 1)


def knn_timing(
    index: TorqueIndex, ks: Sequence[int] = (16, 64), n_queries: int = 300, noise: float = 0.05, seed: int = 0
) -> dict[int, float]:
    """Mean wall time in ms of one single-pose kNN query, per k.

    Query poses are database poses (drawn at random) plus Gaussian noise of
    ``noise`` per scaled dimension, so they look like real poses but are not
    exact hits. The tree is built before timing; each query is timed alone.
    """
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, index.n_poses, size=n_queries)
    q = index.scaled[pick].astype(np.float64) + noise * rng.standard_normal((n_queries, index.n_dims))
    _ = index.tree  # build outside the timing
    out = {}
    for k in ks:
        index.knn(q[0], k)  # warm up
        t0 = time.perf_counter()
        for row in q:
            index.knn(row, k)
        out[int(k)] = (time.perf_counter() - t0) / n_queries * 1e3
    return out


# ---------------------------------------------------------------------------
# Output


def format_report(results: Sequence[EvalResult], thesis: dict | None = None) -> str:
    """A plain-text report: summary per feature set and per-class tables."""
    lines = []
    if not results:
        return "no results"
    proto = results[0].protocol
    lines.append(f"protocol {proto}, {len(results[0].queries)} queries, settings {json.dumps(results[0].settings)}")
    lines.append(f"{'set':<8}{'R-prec':>8}{'mAP':>8}{'mAPfull':>8}{'P@k':>8}{'R@k':>8}{'1-NN':>8}")
    for r in results:
        lines.append(
            f"{r.feature_set:<8}{r.mean_r_precision:8.3f}{r.mean_average_precision:8.3f}"
            f"{r.mean_average_precision_full:8.3f}"
            f"{r.mean_precision:8.3f}{r.mean_recall:8.3f}{r.accuracy_1nn:8.3f}"
        )
    classes = results[0].classes
    lines.append("")
    lines.append("per class: retrieval precision@k / recall@k (mean over the class's queries)")
    head = f"{'class':<30}" + "".join(f"{r.feature_set:>14}" for r in results)
    lines.append(head)
    for c in classes:
        row = f"{c:<30}"
        for r in results:
            pc = r.per_class.get(c)
            cell = "{:.2f}/{:.2f}".format(pc["precision"], pc["recall"]) if pc else "-"
            row += f"{cell:>14}"
        lines.append(row)
    lines.append("")
    lines.append("per class, thesis form (1-NN label): precision tp/(tp+fp), recall tp/(tp+fn)")
    lines.append(head)
    for c in classes:
        row = f"{c:<30}"
        for r in results:
            cl = r.classification.get(c)
            cell = f"{cl['tp']}/{cl['tp'] + cl['fp']} {cl['tp']}/{cl['tp'] + cl['fn']}" if cl else "-"
            row += f"{cell:>14}"
        lines.append(row)
    return "\n".join(lines)


def plot_confusion(results: Sequence[EvalResult], out: str | os.PathLike) -> Path:
    """Save mean class-to-class distance matrices (one panel per feature set) as PNG.

    Each row shows log distance scaled to [0, 1] between the row's smallest
    and largest entry, so rows are comparable and one far class (lieDownFloor
    is far from everything) does not wash out the rest; dark means near (colour
    bar beside each panel); full class names on both axes.
    Raises UsageError when matplotlib (the ``plot`` extra) is missing.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise UsageError("--plot needs matplotlib (pip install 'torquematch[plot]')") from None
    n = len(results)
    cols = min(n, 2)
    rows = int(np.ceil(n / cols))
    n_cls = max(len(r.classes) for r in results)
    side = max(5.0, 0.16 * n_cls + 2.5)  # room for full class names
    fig, axes = plt.subplots(rows, cols, figsize=((side + 1.2) * cols, side * rows), squeeze=False)
    font = 7 if n_cls <= 40 else 5
    for ax, r in zip(axes.ravel(), results):
        with np.errstate(invalid="ignore", divide="ignore"):
            lm = np.log(r.class_distance)
            lo = np.nanmin(lm, axis=1, keepdims=True)
            hi = np.nanmax(lm, axis=1, keepdims=True)
            mm = (lm - lo) / np.where(hi > lo, hi - lo, 1.0)
        im = ax.imshow(mm, cmap="viridis", vmin=0.0, vmax=1.0)
        names = list(r.classes)
        ax.set_xticks(range(len(names)), names, rotation=90, fontsize=font)
        ax.set_yticks(range(len(names)), names, fontsize=font)
        ax.set_title(f"{r.feature_set} ({r.protocol}) R-prec {r.mean_r_precision:.2f}", fontsize=9)
        ax.set_xlabel("database class", fontsize=8)
        ax.set_ylabel("query class", fontsize=8)
        bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
        bar.set_label("log mean distance, scaled per row (0 = the row's nearest class)", fontsize=7)
        bar.ax.tick_params(labelsize=7)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
