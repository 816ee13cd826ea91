"""`torquematch build` end to end at scale (issue 9, item 1): poses/s of the whole build.

Not a test: a tool that prints measurements (with the machine line and the load average).

1. ``grow``: every clip under the inputs (default ../shared/data) and its motion-level copies
   (``index.augment``: time-warped over 0.8-1.25x, left/right-mirrored, mirrored and warped),
   written as BVH files (``index.bvh.write_bvh``) with a labels CSV, enough copies for the
   largest --sizes. ``--write-rate-hz 30`` writes them resampled to 30 Hz, the kind of library
   issue 9 timed (2,346 BVH clips at 30 Hz); by default every copy keeps its source's rate
   (HDM05 and CMU at 120 Hz: four input frames per pose to read). Cached under --cache.
2. ``build``: for each size N, a folder of links to the first files making N poses
   (originals first, then whole variants), built by ``torquematch build DIR --jobs J`` in a
   subprocess, as a user runs it. Prints wall seconds and poses/s of the whole command, and
   the parts the build records: reading + physics, calibration, cover, and "index" (from the
   features to the index ready to save: assembly, then the calibration and the cover, side by
   side with --jobs > 1); "rest" is what is left of the wall time (start-up, listing, saving).
   ``--jobs 1,2`` runs both in the same run; ``--exe NAME=PATH`` (repeatable) times other
   checkouts' ``torquematch`` (e.g. the code before a change) alternated with this one's.

Usage: bench_build.py [INPUT...] [--sizes 15000,300000] [--jobs 2] [--write-rate-hz HZ]
                      [--exe base=/path/to/.venv/bin/torquematch] [--rounds 1] [--cache DIR] [--json OUT]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import multiprocessing
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

from machine import machine  # noqa: E402

from torquematch.index.augment import mirror_label, variants  # noqa: E402
from torquematch.index.build import list_inputs, sidecar_label  # noqa: E402
from torquematch.index.bvh import write_bvh  # noqa: E402
from torquematch.index.io import load_motion  # noqa: E402
from torquematch.index.kinematics import resample  # noqa: E402
from torquematch.index.store import load_index  # noqa: E402

FEATURE_RATE_HZ = 30.0  # the build's default feature rate: one pose per 1/30 s of motion
GROW_VERSION = 1  # bump when the written copies change


def say(*a: Any) -> None:
    print(*a, flush=True)


def warp_factors(n: int) -> list[float]:
    """n duration factors spread geometrically over 0.8-1.25, 1.0 left out (as bench_scale)."""
    if n <= 0:
        return []
    f = np.geomspace(0.8, 1.25, n + 1 if n % 2 == 0 else n + 2)
    return [float(x) for x in f if abs(x - 1.0) > 1e-6][:n]


def _poses(n_frames: int, rate_hz: float) -> int:
    """Poses a clip of n_frames at rate_hz gives at the feature rate (about)."""
    return int((n_frames - 1) * FEATURE_RATE_HZ / rate_hz) + 1


def _write_one(job: tuple[str, str, list[float], float | None]) -> list[dict] | str:
    """Write one file's variants; returns their rows (name, file, label, tag, poses) or the reason."""
    path, out_dir, warps, rate = job
    try:
        motion = load_motion(path)
        label = sidecar_label(path) or motion.metadata.get("label")
        rows = []
        for tag, m in variants(motion, warps):
            if rate is not None and abs(m.rate_hz - rate) > 1e-9 * rate:
                m = resample(m, rate)
            stem = Path(path).stem + ("" if tag is None else "__" + tag.replace("+", "_"))
            out = Path(out_dir) / f"{stem}.bvh"
            write_bvh(m, out)
            lab = None if label is None else (mirror_label(label) if tag and tag.startswith("mirror") else label)
            rows.append(
                {"file": out.name, "name": stem, "label": lab, "tag": tag, "poses": _poses(m.n_frames, m.rate_hz)}
            )
        return rows
    except Exception as exc:  # a file that cannot be read or written is reported, not fatal
        return f"{path}: {exc}"


def grow(args: argparse.Namespace, cache: Path) -> tuple[Path, list[dict]]:
    """The folder of written copies and its manifest rows, originals first."""
    files = [str(p) for p, _ in list_inputs(args.inputs)]
    base = 0
    for f in files:
        m = load_motion(f)
        base += _poses(m.n_frames, m.rate_hz)
    n_var = max(1, math.ceil(max(args.sizes) / max(base, 1)))
    n_warps = max(0, math.ceil(n_var / 2) - 1)  # variants per clip: (1 + n_warps) * 2 (mirrored)
    warps = warp_factors(n_warps)
    key = hashlib.sha256(json.dumps([files, warps, args.write_rate_hz, GROW_VERSION]).encode()).hexdigest()[:12]
    out = cache / f"grown-{key}"
    manifest = out / "manifest.json"
    if manifest.exists():
        rows = json.loads(manifest.read_text())
        say(f"grow: cached {out} ({len(rows)} files, {sum(r['poses'] for r in rows)} poses)")
        return out, rows
    files_dir = out / "files"
    files_dir.mkdir(parents=True, exist_ok=True)
    say(f"grow: {len(files)} files ({base} poses) x {2 * (1 + len(warps))} variants into {files_dir} ...")
    t0 = time.perf_counter()
    rows: list[dict] = []
    jobs = [(f, str(files_dir), warps, args.write_rate_hz) for f in files]
    with multiprocessing.get_context("fork").Pool(max(1, args.write_jobs)) as pool:
        for n, res in enumerate(pool.imap(_write_one, jobs, chunksize=1), start=1):
            if isinstance(res, str):
                say(f"  skipped {res}")
                continue
            rows.extend(res)
            if n % 20 == 0 or n == len(jobs):
                say(f"  [{n}/{len(jobs)}] {sum(r['poses'] for r in rows)} poses, {time.perf_counter() - t0:.0f} s")
    # originals first, then whole variants (every clip's copy with one tag), in a fixed order
    tags = sorted({str(r["tag"]) for r in rows if r["tag"] is not None})
    rank = {t: i for i, t in enumerate(np.random.default_rng(0).permutation(tags))}
    rows.sort(key=lambda r: (-1 if r["tag"] is None else rank[str(r["tag"])], r["file"]))
    with open(out / "labels.csv", "w", encoding="utf-8") as fh:
        fh.write("name,label\n")
        for r in rows:
            if r["label"] is not None:
                fh.write(f"{r['name']},{r['label']}\n")
    manifest.write_text(json.dumps(rows))
    say(f"grow: {len(rows)} files, {sum(r['poses'] for r in rows)} poses in {time.perf_counter() - t0:.0f} s")
    return out, rows


def size_folder(grown: Path, rows: list[dict], size: int) -> tuple[Path, int, int]:
    """A folder of links to the first files making ``size`` poses: (folder, files, poses)."""
    cum = np.cumsum([r["poses"] for r in rows])
    n = min(len(rows), int(np.searchsorted(cum, size)) + 1)
    d = grown / f"size-{size}"
    if not d.exists():
        d.mkdir()
        for r in rows[:n]:
            os.symlink(grown / "files" / r["file"], d / r["file"])
    return d, n, int(cum[n - 1])


def run_build(exe: str, folder: Path, labels: Path, out: Path, jobs: int, log: Path) -> dict:
    """`torquematch build` (the executable ``exe``) in a subprocess: wall and CPU seconds, and the build record."""
    cmd = [str(exe), "build", str(folder), "--out", str(out), "--jobs", str(jobs), "--labels", str(labels)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        rc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT).returncode
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if rc != 0:
        raise SystemExit(f"build failed ({rc}); see {log}")
    idx = load_index(out)
    info = idx.metadata.get("build", {})
    return {
        "wall_s": round(wall, 2),
        "cpu_s": round((after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime), 1),
        "n_poses": idx.n_poses,
        "n_motions": idx.n_motions,
        "physics_s": info.get("seconds"),
        "calibration_s": info.get("calibration_seconds"),
        "cover_s": info.get("cover_seconds"),
        "index_s": info.get("index_seconds"),  # assembly + calibration and cover (side by side with jobs > 1)
        "file_mb": round(out.stat().st_size / 2**20, 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("inputs", nargs="*", default=[str(REPO.parent / "shared" / "data")])
    ap.add_argument("--sizes", default="15000,300000", help="pose counts to build (comma-separated)")
    ap.add_argument("--jobs", default="2", help="--jobs of each build (comma-separated: each in turn)")
    ap.add_argument("--write-rate-hz", type=float, default=None, help="write the copies at this rate")
    ap.add_argument("--write-jobs", type=int, default=2, help="processes writing the copies")
    ap.add_argument("--exe", action="append", default=[], help="NAME=PATH of another torquematch to time")
    ap.add_argument("--rounds", type=int, default=1, help="times each build is run (alternated)")
    ap.add_argument("--cache", default="/tmp/torquematch_bench_build")
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args(argv)
    args.sizes = [int(s) for s in args.sizes.split(",")]
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {"machine": machine(), "builds": []}
    say(results["machine"])
    grown, rows = grow(args, cache)
    exes = [("this", str(Path(sys.executable).with_name("torquematch")))]
    exes += [tuple(e.split("=", 1)) for e in args.exe]  # type: ignore[misc]
    say(
        f"{'code':<6} {'poses':>8} {'files':>6} {'jobs':>4} {'wall s':>7} {'poses/s':>8} {'physics s':>9} "
        f"{'calib s':>8} {'cover s':>8} {'index s':>8} {'rest s':>7} {'CPU s':>6} {'MB':>6} {'load':>5}"
    )
    for size in args.sizes:
        folder, n_files, _ = size_folder(grown, rows, size)
        for _round in range(args.rounds):
            for jobs in [int(j) for j in args.jobs.split(",")]:
                for name, exe in exes:
                    out = cache / f"built-{grown.name}-{size}-j{jobs}-{name}.tqm"
                    log = cache / f"build-{size}-j{jobs}-{name}.log"
                    r = run_build(exe, folder, grown / "labels.csv", out, jobs, log)
                    ph, cal, cov = (r[k] or 0.0 for k in ("physics_s", "calibration_s", "cover_s"))
                    if r["index_s"] is None:  # a build before the record had it: assembly not timed
                        r["index_s"] = round(cal + cov, 2)
                    r.update(code=name, size=size, files=n_files, jobs=jobs,
                             poses_per_s=round(r["n_poses"] / r["wall_s"]),
                             rest_s=round(r["wall_s"] - ph - r["index_s"], 2),
                             load_avg=round(os.getloadavg()[0], 2))  # fmt: skip
                    results["builds"].append(r)
                    say(
                        f"{name:<6} {r['n_poses']:>8} {n_files:>6} {jobs:>4} {r['wall_s']:>7.1f} "
                        f"{r['poses_per_s']:>8} {ph:>9.1f} {cal:>8.1f} {cov:>8.1f} {r['index_s']:>8.1f} "
                        f"{r['rest_s']:>7.1f} {r['cpu_s']:>6.0f} {r['file_mb']:>6} {r['load_avg']:>5}"
                    )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
