"""``torquematch demo``: build the index of the shipped sample's actors bd and
bk, serve it on a background daemon, replay actor dg's clips (not in the
index) through ZeroMQ, and print what was recognized (scored by
stream/harness.py).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..sample import HDM05_DIR, SAMPLE_DIR
from .harness import BackgroundDaemon, ReportCollector, format_results, score

# The feature set of the demo's index: joint torques with joint positions.
# Measured in-process (tools/eval_stream.py, index HDM05 bd+bk, stream dg,
# 61 clips): T30 82 %, T30+P30 92 %; on the tuning split (index bd, stream
# bk) T30 68 %, T30+P30 79 %. Torques alone confuse actions across actors
# (docs/retrieval.md); the positions settle them.
LIVE_FEATURE_SET = "T30+P30"
DEMO_INDEX_NAME = "hdm05_bd_bk.tqm"


def default_demo_index() -> Path:
    """Where the demo keeps its index: beside the sample when that folder is
    writable (a checkout), else in the user's cache (an installed wheel)."""
    if os.access(SAMPLE_DIR, os.W_OK):
        return SAMPLE_DIR / DEMO_INDEX_NAME
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "torquematch"
    return cache / DEMO_INDEX_NAME


def demo_inputs(sample: Path = HDM05_DIR) -> tuple[list[Path], list[Path]]:
    """(index clips: actors bd and bk, replayed clips: actor dg) of the sample."""
    amc = sorted(sample.glob("HDM_*_*.amc"))
    index = [p for p in amc if p.name.startswith(("HDM_bd_", "HDM_bk_"))]
    test = [p for p in amc if p.name.startswith("HDM_dg_")]
    return index, test


def ensure_index(path: Path, inputs: Sequence[Path], out: Any = None, feature_set: str = LIVE_FEATURE_SET) -> None:
    """Build the index of ``inputs`` at ``path`` unless a current one exists
    (one built with ``feature_set`` and today's feature configuration).
    ``out``: where its lines go, default ``sys.stdout`` as it is when called."""
    out = sys.stdout if out is None else out
    from ..index.build import build_index
    from ..index.features import FeatureConfig
    from ..index.store import IndexFileError, load_index

    config = FeatureConfig(feature_set=feature_set)
    if path.is_file():
        try:
            load_index(str(path), expect_config=config)
            return
        except IndexFileError as exc:
            print(f"rebuilding {path}: {exc}", file=out, flush=True)
    print(f"building the index of {len(inputs)} clips -> {path} ...", file=out, flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    build_index([str(p) for p in inputs], str(path), config, progress=None)


def run_demo(index_path: Path, speed: float = 0.0, out: Any = None) -> int:
    """The demo, printing on ``out`` (default ``sys.stdout`` as it is when called);
    builds the index at ``index_path`` if needed. ``speed`` as in replay (0: as fast
    as possible). Returns the exit code."""
    out = sys.stdout if out is None else out
    import logging

    from .daemon import Daemon, load_daemon_index, setup_logging
    from .replay import load_motions, replay

    setup_logging(logging.ERROR)  # the subscription probe is a (counted) bad message
    index_files, test_files = demo_inputs()
    if not test_files or not index_files:
        raise FileNotFoundError(f"the shipped sample is missing from {HDM05_DIR}")
    ensure_index(index_path, index_files, out)
    index = load_daemon_index(str(index_path))
    actors = sorted({m.get("actor") for m in index.motions if m.get("actor")})
    print(f"index {index_path}: {len(index.motions)} motions of actor(s) {', '.join(actors) or '?'}, "
          f"{index.n_poses} poses, {index.config.feature_set} at {index.config.rate_hz:g} Hz", file=out)  # fmt: skip
    daemon = Daemon(index)
    t = time.perf_counter()
    daemon.prepare()  # patterns, threshold and kNN structure, once per index
    bg = BackgroundDaemon(daemon).start()
    col = ReportCollector(bg.endpoints["pub"])
    try:
        col.subscribe_handshake(bg.endpoints["zmq_in"])
        motions = load_motions(test_files)
        print(f"daemon ready in {time.perf_counter() - t:.1f} s; replaying {len(motions)} clips of actor dg "
              f"(not in the index) as one stream through ZeroMQ ...", file=out, flush=True)  # fmt: skip
        t_replay = time.perf_counter()
        res = replay(motions=motions, to=bg.endpoints["zmq_in"], speed=speed, stream="demo")
        if not col.wait(lambda r: r.get("type") == "stream_end" and r.get("stream") == "demo", 120.0):
            print("torquematch demo: the daemon did not finish the stream within 120 s", file=sys.stderr)
            return 1
        served_s = time.perf_counter() - t_replay
    finally:
        col.close()
        bg.stop()
    matches = [r for r in col.reports if r.get("type") == "match" and r.get("stream") == "demo"]
    results = score(res.segments, matches, 1.0 / index.config.rate_hz)
    print(format_results(results), file=out)
    capture_s = res.segments[-1].end_s - res.segments[0].start_s
    print(f"{res.frames} frames ({capture_s:.1f} s of capture) served in {served_s:.2f} s "
          f"({res.frames / served_s:.0f} frames/s), {len(matches)} match events", file=out)  # fmt: skip
    return 0
