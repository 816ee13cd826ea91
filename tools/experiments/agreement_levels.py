"""Live figures of ``MatcherConfig.min_agreement`` levels from one run.

``tools/eval_stream.py --set min_agreement=0 --json FILE`` keeps every final
match and records its ``agreement``; a level a drops the matches below it, as
the matcher does (a dropped match still suppressed its rivals, so the other
events are the same). This scores each level again (``tools.eval_stream.score``).

    .venv/bin/python tools/eval_stream.py --feature-set T30+P30 --set min_agreement=0 --json /tmp/live.json
    .venv/bin/python tools/experiments/agreement_levels.py /tmp/live.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tools.eval_stream import build_stream, list_clips, load_features, score  # noqa: E402
from torquematch.index.features import FeatureConfig  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="JSON of tools/eval_stream.py --set min_agreement=0 --json")
    ap.add_argument("--levels", default="0,0.1,0.2,0.3,0.4,0.5,0.6")
    args = ap.parse_args(argv)
    d = json.loads(args.run.read_text())
    a = d["args"]
    events = d["events"]
    if any(e.get("agreement") is None for e in events):
        raise SystemExit(f"{args.run}: events without agreement; run eval_stream with --set min_agreement=0")
    fcfg = FeatureConfig(feature_set=a["feature_set"])
    clips = [c for c in list_clips(Path(a["data"])) if c["actor"] == a["stream"]]
    load_features(clips, fcfg, Path(a["cache"]), float(a["gap_s"]), 1)
    _, truth, gaps = build_stream(clips, fcfg.rate_hz, float(a["gap_s"]), int(a["seed"]))
    print(f"{args.run}: {a['feature_set']}, index {a['index']}, stream {a['stream']}; measured on {d['machine']}")
    for lv in (float(x) for x in args.levels.split(",")):
        sc = score([e for e in events if e["agreement"] >= lv], truth, gaps, fcfg.rate_hz)
        print(f"min_agreement {lv:g}: {sc['correct']}/{sc['clips']} correct, missed {sc['missed']}, "
              f"gap events {sc['gap_events']}, extra events {sc['extra_events']}, events {sc['events']}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
