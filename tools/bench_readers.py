"""Parse time of the motion readers on the longest real files and on a
synthetic 10,000-frame, 30-joint BVH.

    .venv/bin/python tools/bench_readers.py [--data ../shared/data] [--repeat 5]

Prints the machine (platform, CPU count, Python, numpy) and, per file, the
best and median wall time of ``load_motion`` over the repeats, then the
time of ``write_bvh`` on the synthetic motion.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from torquematch.index.bvh import write_bvh  # noqa: E402
from torquematch.index.io import load_motion  # noqa: E402


def synthetic_bvh(path: Path, n_frames: int = 10_000, n_joints: int = 30, seed: int = 0) -> None:
    """A chain-and-branches BVH: root 6 channels, 29 joints x 3 channels (ZXY),
    values printed with 6 decimals like real exporters."""
    rng = np.random.default_rng(seed)
    lines = [
        "HIERARCHY",
        "ROOT j0",
        "{",
        "\tOFFSET 0 0 0",
        "\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation",
    ]
    # five limbs of six joints hanging off the root
    depth = 1
    for j in range(1, n_joints):
        if (j - 1) % 6 == 0 and j > 1:
            lines.append("\t" * depth + "End Site")
            lines.append("\t" * depth + "{ OFFSET 0 5 0 }")
            while depth > 1:
                depth -= 1
                lines.append("\t" * depth + "}")
        ind = "\t" * depth
        lines += [
            f"{ind}JOINT j{j}",
            f"{ind}{{",
            f"{ind}\tOFFSET {rng.uniform(-10, 10):.4f} 10 0",
            f"{ind}\tCHANNELS 3 Zrotation Xrotation Yrotation",
        ]
        depth += 1
    lines.append("\t" * depth + "End Site")
    lines.append("\t" * depth + "{ OFFSET 0 5 0 }")
    while depth > 0:
        depth -= 1
        lines.append("\t" * depth + "}")
    values = rng.uniform(-180, 180, size=(n_frames, 6 + 3 * (n_joints - 1)))
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + f"\nMOTION\nFrames: {n_frames}\nFrame Time: 0.00833333\n")
        np.savetxt(fh, values, fmt="%.6f")


def bench(path: Path, repeat: int) -> tuple[float, float, object]:
    times = []
    m = None
    for _ in range(repeat):
        t = time.perf_counter()
        m = load_motion(path)
        times.append(time.perf_counter() - t)
    return min(times), statistics.median(times), m


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    print(f"machine: {platform.platform()}, {os.cpu_count()} CPUs, {platform.processor() or platform.machine()}")
    print(f"python {platform.python_version()}, numpy {np.__version__}")
    data = Path(args.data)
    files: list[Path] = []
    for sub, pattern in (("hdm05", "*.amc"), ("cmu", "*.bvh"), ("bandai", "*.bvh")):
        found = sorted((data / sub).glob(pattern), key=lambda p: p.stat().st_size)
        if found:
            files.append(found[-1])
        else:
            print(f"(no {sub} files under {data})")
    with tempfile.TemporaryDirectory() as tmp:
        syn = Path(tmp) / "synthetic_10000x30.bvh"
        synthetic_bvh(syn)
        files.append(syn)
        print(f"{'file':<44} {'size':>9} {'frames':>7} {'joints':>6} {'best s':>8} {'median s':>8}")
        for f in files:
            best, med, m = bench(f, args.repeat)
            print(
                f"{f.name:<44} {f.stat().st_size / 1024:>7.0f}KB {m.n_frames:>7} "
                f"{m.skeleton.n_joints:>6} {best:>8.3f} {med:>8.3f}"
            )
        times = []
        for _ in range(max(1, args.repeat // 2)):
            t = time.perf_counter()
            write_bvh(m, Path(tmp) / "written.bvh")
            times.append(time.perf_counter() - t)
        print(f"write_bvh of the synthetic motion: best {min(times):.3f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
