"""Cost of ``torquematch add`` / ``remove`` against a full calibration.

    python tools/bench_add.py --db /tmp/bs/index-50f3fe7b-o2-f2-10000.tqm --work /tmp/add12 CLIP...

Copies ``--db`` into ``--work`` (the source is never written), then on the copy:

1. a full calibration (``compute_matching``, what ``build`` does after the
   features): the rebuild's cost; it also brings a record of an older
   sampling version up to date, so the next steps can reuse it;
2. ``add`` of each CLIP in turn (features, kept scaling, incremental
   calibration, save), with the SPRING pair runs done and reused;
3. ``remove`` of the added clips, one at a time, in reverse.

The calibration seconds of steps 2 and 3 include the confidence fit
(``index.matching.confidence_for``), a fixed cost whatever the index size.

Wall and CPU seconds, the load average at each step, and the machine line.
The machine is shared: wall times are noisy, the pair counts are not.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine  # noqa: E402


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", required=True, help="index to copy (read only)")
    ap.add_argument("--work", required=True, help="folder for the copy")
    ap.add_argument("--json", default=None, help="write the figures here")
    ap.add_argument("--no-full", action="store_true", help="skip step 1 (the copy's record is already current)")
    ap.add_argument("clips", nargs="+", help="motion files to add, one at a time")
    args = ap.parse_args(argv)

    from torquematch.index.edit import add_files, remove_motions, with_matching
    from torquematch.index.matching import compute_matching
    from torquematch.index.store import load_index, save_index

    print(machine(), flush=True)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    db = work / ("bench-add-" + Path(args.db).name)
    shutil.copyfile(args.db, db)
    rows = []

    def row(step: str, wall: float, cpu: float, ix, extra: dict | None = None) -> None:
        r = {"step": step, "wall_s": round(wall, 3), "cpu_s": round(cpu, 3), "load": os.getloadavg()[0],
             "motions": ix.n_motions, "poses": ix.n_poses, **(extra or {})}  # fmt: skip
        rows.append(r)
        print(json.dumps(r), flush=True)

    index = load_index(db)
    settings = index.matching.settings if index.matching is not None else None
    if not args.no_full:
        md, w, c = _timed(lambda: compute_matching(index, settings))
        index.matching = md
        st = md.record.stats
        row("full calibration", w, c, index, {"pairs_run": st.pairs_run, "pairs_reused": st.pairs_reused,
                                              "patterns": len(md.patterns), "cells": st.cells})  # fmt: skip
        save_index(index, db, build_info=index.metadata.get("build"))
    names = []
    for clip in args.clips:
        index = load_index(db)

        def add(index=index, clip=clip):
            t0 = time.perf_counter()
            new, report = add_files(index, [clip])
            t1 = time.perf_counter()
            with_matching(new, index)
            t2 = time.perf_counter()
            save_index(new, db, build_info=new.metadata.get("build"))
            return new, report, t1 - t0, t2 - t1, time.perf_counter() - t2

        (new, report, t_feat, t_cal, t_save), w, c = _timed(add)
        e = new.metadata["build"]["edits"][-1]
        names += e["added"]
        parts = {"features_index_s": round(t_feat, 3), "calibration_s": round(t_cal, 3), "save_s": round(t_save, 3)}
        row(f"add {Path(clip).name}", w, c, new,
            {**parts, "scaling": e["scaling"], "scale_drift": e["scale_drift"], **e["calibration"]})  # fmt: skip
    for name in reversed(names):
        index = load_index(db)
        new, w, c = _timed(lambda index=index, name=name: with_matching(remove_motions(index, [name]), index))
        e = new.metadata["build"]["edits"][-1]
        save_index(new, db, build_info=new.metadata.get("build"))
        row(f"remove {name}", w, c, new, {"scaling": e["scaling"], "scale_drift": e["scale_drift"], **e["calibration"]})
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine(), "db": args.db, "rows": rows}, indent=1))
    db.unlink()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
