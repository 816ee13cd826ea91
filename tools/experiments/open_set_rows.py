"""Rows of docs/matching.md's open-set tables from one dump, at any agreement level.

``tools/open_set_verify.py`` scores a fixed grid of rules (its ``knn_mean``
levels are 0.1, 0.2, ...); the default ``min_agreement`` is 0.15, off that grid.
This scores the rules the tables show, with the same ``Split`` (a rule drops
final matches after the recognizer chose them, as the matcher does, so on a
dump run with ``--set min_agreement=None`` the margin and agreement rows are
exact; a threshold mode smaller than the run's threshold is a cut).

    .venv/bin/python tools/eval_open_set.py --feature-set T30+P30 --thresholds cal \\
        --set min_agreement=None --dump /tmp/open_cal.json
    .venv/bin/python tools/experiments/open_set_rows.py /tmp/open_cal.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tools.open_set_verify import Split, rates  # noqa: E402

#: (threshold mode, class margin, knn_mean level; 0: no agreement cue)
ROWS = [
    ("reject 0.2", None, 0.0),
    ("reject 0.2", None, 0.15),
    ("reject 0.2", None, 0.2),
    ("reject 0.2", None, 0.3),
    ("reject 0.2", None, 0.4),
    ("reject 0.2", None, 0.5),
    ("reject 0.2", 0.85, 0.0),
    ("reject 0.2", 0.85, 0.3),
    ("reject 0.9", None, 0.0),
    ("reject 0.9", None, 0.15),
    ("reject 0.9", None, 0.2),
    ("reject 0.9", None, 0.3),
    ("reject 0.9", None, 0.4),
    ("reject 0.9", 0.85, 0.0),
    ("reject 0.9", 0.85, 0.3),
    ("youden", 0.85, 0.2),
    ("youden", 0.85, 0.3),
]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dump", type=Path, help="JSON of tools/eval_open_set.py --thresholds cal --dump")
    ap.add_argument("--json", type=Path, help="write the rows here")
    args = ap.parse_args(argv)
    dump = json.loads(args.dump.read_text())
    splits = [Split(s) for s in dump["splits"]]
    actors = sorted({s.actor for s in splits})
    tops = [s.top for s in splits]
    print(f"{args.dump}: {dump['feature_set']}, {len(splits)} splits, set {dump.get('set')}, "
          f"run thresholds {min(tops):.2f}..{max(tops):.2f}; measured on {dump['machine']}")  # fmt: skip
    print("| mode | margin | min_agreement | known | unknown rejected | " + " | ".join(actors) + " |")
    out = []
    for mode, margin, level in ROWS:
        per = {a: rates([s.counts(s.keep(mode, margin, ("knn_mean", level))) for s in splits if s.actor == a])
               for a in actors}  # fmt: skip
        pooled = rates([s.counts(s.keep(mode, margin, ("knn_mean", level))) for s in splits])
        cells = " | ".join(f"{100 * per[a]['known']:.1f}/{100 * per[a]['unknown']:.1f}" for a in actors)
        print(f"| {mode} | {margin} | {level or None} | {100 * pooled['known']:.1f} % | "
              f"{100 * pooled['unknown']:.1f} % | {cells} |")  # fmt: skip
        out.append(dict(mode=mode, margin=margin, min_agreement=level or None, **pooled, per_actor=per))
    if args.json:
        args.json.write_text(json.dumps(dict(machine=dump["machine"], set=dump.get("set"), rows=out), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
