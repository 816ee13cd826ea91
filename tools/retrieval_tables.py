"""Markdown tables for docs/retrieval.md from `torquematch eval --json` files.

Usage: retrieval_tables.py EVAL.json [MORE.json ...]
Prints: the summary table (every set of every file), the per-class
R-precision table and the per-class thesis-form (1-NN) table of the first file.
"""

from __future__ import annotations

import json
import sys

import numpy as np


def main(paths: list[str]) -> int:
    runs = [json.load(open(p)) for p in paths]
    results = [r for run in runs for r in run["results"]]
    print(
        "| set | R-precision | mAP (two-stage) | mAP (exhaustive) | 1-NN accuracy | macro precision (1-NN) "
        "| macro recall (1-NN) | mean candidates |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in results:
        cl = r["classification"]
        print(
            f"| {r['feature_set']} | {r['mean_r_precision']:.3f} | {r['mean_average_precision']:.3f} "
            f"| {r['mean_average_precision_full']:.3f} | {r['accuracy_1nn']:.3f} "
            f"| {np.mean([c['precision'] for c in cl.values()]):.3f} "
            f"| {np.mean([c['recall'] for c in cl.values()]):.3f} "
            f"| {np.mean([q['n_candidates'] for q in r['queries']]):.0f} |"
        )
    first = runs[0]["results"]
    sets = [r["feature_set"] for r in first]
    classes = first[0]["classes"]
    print()
    print("| class (queries) | " + " | ".join(sets) + " |")
    print("|---|" + "---|" * len(sets))
    for c in classes:
        n = first[0]["per_class"][c]["n_queries"]
        print(f"| {c} ({n}) | " + " | ".join(f"{r['per_class'][c]['r_precision']:.2f}" for r in first) + " |")
    print()
    print("| class | " + " | ".join(sets) + " |")
    print("|---|" + "---|" * len(sets))
    for c in classes:
        cells = []
        for r in first:
            x = r["classification"][c]
            cells.append(f"{x['tp']}/{x['tp'] + x['fp']}, {x['tp']}/{x['tp'] + x['fn']}")
        print(f"| {c} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
