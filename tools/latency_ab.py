#!/usr/bin/env python
"""Latency A/B through ZeroMQ: ``bench_stream.bench_latency`` rounds, variants interleaved.

Not a test. Latency runs on a shared 2-core machine move by +-10 ms between runs of one code,
so variants (another checkout's ``serve`` and/or other ``serve`` options) run one after
another, round after round, with this same client, and the medians and spreads over the
rounds are compared. Each run prints one line (p50/p99/max, its parts at the p99, the load
average, the daemon's and this client's CPU share) and, with ``--json FILE``, appends its
result to FILE.

    .venv/bin/python tools/latency_ab.py --index /tmp/bs6/index-50f3fe7b-o2-f2-300000.tqm \\
        --variant base=/work/wt-base/.venv/bin/python --variant "new=.venv/bin/python" \\
        --variant "new-topup=.venv/bin/python --top-up" --rounds 3 --seconds 10 --phases sync,spread

A variant is ``NAME=PYTHON [serve options...]``; among the options, ``@jsonl`` runs the daemon
with ``--jsonl`` drained by the client and ``@client-gc`` leaves the client's collector on (the
benchmark's old ways, ``bench_latency(jsonl=True, client_gc="python")``).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

import bench_stream  # noqa: E402
import numpy as np  # noqa: E402
from machine import machine  # noqa: E402


def _clips() -> list:
    from torquematch.index.io import load_motion

    # bench_scale's held-out streams: actor dg's clips (the 300k pool holds no dg)
    return [load_motion(p) for p in sorted(bench_stream.data_dir().glob("HDM_dg_*.amc"))][:8]


def _parse_variant(spec: str) -> tuple[str, str, list[str], dict]:
    name, _, rest = spec.partition("=")
    words = shlex.split(rest)
    if not name or not words:
        raise SystemExit(f"--variant wants NAME=PYTHON [serve options], got {spec!r}")
    client = {"jsonl": "@jsonl" in words, "client_gc": "python" if "@client-gc" in words else "frozen"}
    return name, words[0], [w for w in words[1:] if not w.startswith("@")], client


def _line(name: str, phase: str, r: dict, load: tuple) -> str:
    b = r.get("breakdown") or {}
    parts = " ".join(f"{k} {b[k]['tail_mean_ms']:.1f}" for k in ("wait", "daemon", "held", "deliver") if k in b)
    gc2 = ((r.get("timing") or {}).get("gc") or {}).get("gen2_ms") or {}
    bc = (r.get("timing") or {}).get("batch_cpu_ms") or {}
    share = r.get("daemon_cpu_share")
    return (
        f"{name:>14} {phase:>6}: p50 {r['p50_ms']:6.1f} p99 {r['p99_ms']:6.1f} max {r['max_ms']:6.1f} ms "
        f"({r['received']}/{r['expected']}); tail parts {parts}; batch cpu p99 {bc.get('p99')} max {bc.get('max')}; "
        f"gc2 n {gc2.get('n', 0)} max {gc2.get('max')} in window {r.get('daemon_gc_in_window')}; "
        f"client gc { ({g: h.get('n') for g, h in (r.get('client_gc') or {}).items() if h.get('n')}) }; cpu daemon "
        f"{'-' if share is None else f'{share:.2f}'} client {r['client_cpu_share']:.2f}; "
        f"split {sum(v for k, v in r['burst_reads'].items() if int(k) > 1)}/{sum(r['burst_reads'].values())}; "
        f"load {load[0]:.2f}"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", required=True, action="append", help=".tqm index (repeatable)")
    ap.add_argument("--variant", required=True, action="append", help="NAME=PYTHON [serve options] (repeatable)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--phases", default="sync,spread")
    ap.add_argument("--streams", type=int, default=8)
    ap.add_argument("--json", default=None, help="append every run's result here (JSON lines)")
    args = ap.parse_args()
    variants = [_parse_variant(v) for v in args.variant]
    phases = [p for p in args.phases.split(",") if p]
    clips = _clips()
    print(f"machine: {machine()}")
    results: dict[tuple, list[dict]] = {}
    for rnd in range(args.rounds):
        for index in args.index:
            for phase in phases:
                for name, python, extra, client in variants:
                    r = bench_stream.bench_latency(
                        Path(index),
                        clips,
                        args.streams,
                        args.seconds,
                        extra=extra,
                        python=python,
                        phase=phase,
                        **client,
                    )
                    load = os.getloadavg()
                    print(f"[{time.strftime('%H:%M:%S', time.gmtime())} r{rnd} {Path(index).stem[-7:]}] "
                          + _line(name, phase, r, load), flush=True)  # fmt: skip
                    r.update(variant=name, phase=phase, index=index, round=rnd, load=load, at=time.time())
                    results.setdefault((index, phase, name), []).append(r)
                    if args.json:
                        with open(args.json, "a") as f:
                            f.write(json.dumps(r, default=str) + "\n")
    print("\nmedian [min-max] over the rounds, ms")
    for (index, phase, name), rs in results.items():
        cols = []
        for key in ("p50_ms", "p99_ms", "max_ms"):
            v = np.array([r[key] for r in rs])
            cols.append(f"{key[:-3]} {np.median(v):6.1f} [{v.min():.1f}-{v.max():.1f}]")
        print(f"  {Path(index).stem[-7:]:>8} {phase:>6} {name:>14}: " + "  ".join(cols))
    return 0


if __name__ == "__main__":
    sys.exit(main())
