"""End to end: an index of HDM05 actors bd and bk, the daemon on loopback
sockets, and actor dg's clips (never indexed) replayed one after another in
three streams at once: through ``replay`` (ZeroMQ), through a plain pyzmq +
msgpack client written here from the documented schema (docs/streaming.md),
and through the VMC sender (python-osc over UDP). The final match overlapping
each clip most must carry the clip's class for at least 90 % of the clips.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import msgpack
import pytest
import zmq

from torquematch.index.io import load_motion
from torquematch.stream.daemon import Daemon, load_daemon_index
from torquematch.stream.demo import ensure_index
from torquematch.stream.harness import BackgroundDaemon, ReportCollector, confusion, format_results, score
from torquematch.stream.replay import Segment, motion_label, replay

REPO = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def setup(request):
    # The 90 % claim is about the 61 dg clips of the real data; the sample's 8
    # clips are too few to measure it (tests/stream/test_demo.py covers them).
    folder = request.getfixturevalue("shared_data") / "hdm05"
    train = sorted(p for p in folder.glob("HDM_*.amc") if p.name.startswith(("HDM_bd_", "HDM_bk_")))
    test = sorted(folder.glob("HDM_dg_*.amc"))
    assert train and test, f"no HDM05 clips in {folder}"
    # cache the index between runs, keyed by the inputs and the code that computes features
    key = hashlib.sha256()
    for p in train:
        key.update(str(p).encode())
    for src in sorted((REPO / "index").glob("*.py")):
        key.update(src.read_bytes())
    cache = Path(request.config.cache.mkdir("torquematch_e2e"))
    path = cache / f"bd_bk_{key.hexdigest()[:16]}.tqm"
    for old in cache.glob("bd_bk_*.tqm"):  # indexes of older feature code
        if old != path:
            old.unlink()
    ensure_index(path, train)
    return load_daemon_index(str(path)), [load_motion(p) for p in test], folder


def _plain_client(address: str, motions, stream: str) -> list[Segment]:
    """What a user writes from docs/streaming.md: msgpack maps, plain lists."""
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.PUSH)
    sock.setsockopt(zmq.LINGER, -1)
    sock.connect(address)
    sk = motions[0].skeleton
    unit = motions[0].length_unit_m
    sock.send(msgpack.packb({
        "v": 1, "type": "hello", "stream": stream, "length_unit_m": unit, "up_axis": "y", "rate_hz": 120.0,
        "skeleton": {"names": list(sk.names), "parents": [int(p) for p in sk.parents],
                     "offsets": (sk.offsets_m / unit).tolist(), "channels": [list(c) for c in sk.channels]},
    }))  # fmt: skip
    segs, seq, t = [], 0, 0.0
    for m in motions:
        start = t
        for f in range(m.n_frames):
            seq += 1
            sock.send(msgpack.packb({"v": 1, "type": "frame", "stream": stream, "seq": seq, "t": t,
                                     "root_pos": (m.local_positions_m[f, 0] / unit).tolist(),
                                     "rotations": m.local_rotations[f].tolist()}))  # fmt: skip
            t += 1.0 / m.rate_hz
        segs.append(Segment(m.source_path, motion_label(m), start, t - 1.0 / m.rate_hz, m.n_frames))
    sock.send(msgpack.packb({"v": 1, "type": "end", "stream": stream}))
    sock.close()
    return segs


def test_dg_clips_are_recognized_through_three_clients(setup):
    index, clips, folder = setup
    # three interleaved groups, one per client, each spanning the classes
    groups = [clips[0::3], clips[1::3], clips[2::3]]
    daemon = Daemon(index)
    t_start = time.perf_counter()
    daemon.prepare()
    bg = BackgroundDaemon(daemon, vmc=True, vmc_idle_s=1.0, vmc_stream="vmc").start()
    col = ReportCollector(bg.endpoints["pub"])
    try:
        col.subscribe_handshake(bg.endpoints["zmq_in"])
        vmc_port = int(bg.endpoints["vmc"].rsplit(":", 1)[1])
        r_zmq = replay(motions=groups[0], to=bg.endpoints["zmq_in"], speed=0, stream="replay")
        segs_plain = _plain_client(bg.endpoints["zmq_in"], groups[1], "plain")
        r_vmc = replay(motions=groups[2], to=None, vmc=f"127.0.0.1:{vmc_port}", speed=10.0, stream="vmc")
        ended = lambda s: lambda r: r.get("type") == "stream_end" and r.get("stream") == s  # noqa: E731
        for s in ("replay", "plain", "vmc"):
            assert col.wait(ended(s), 120.0), f"stream {s} did not end"
    finally:
        col.close()
        bg.stop()
    wall = time.perf_counter() - t_start
    reps = col.reports
    results = {}
    for name, segs in (("replay", r_zmq.segments), ("plain", segs_plain), ("vmc", r_vmc.segments)):
        matches = [r for r in reps if r.get("type") == "match" and r.get("stream") == name]
        results[name] = score(segs, matches, 1.0 / index.config.rate_hz)
        end = next(r for r in reps if r.get("type") == "stream_end" and r.get("stream") == name)
        print(f"\n== {name}: {len(segs)} clips, {end['frames_in']} frames in, {end['errors']} errors")
        print(format_results(results[name]))
        if name != "vmc":  # UDP may drop a bundle; ZeroMQ must deliver all
            assert end["frames_in"] == sum(s.n_frames for s in segs) and end["errors"] == 0
    allr = [r for v in results.values() for r in v]
    n_ok = sum(r.correct for r in allr)
    print(
        f"\nindex: {len(index.motions)} motions, {index.n_poses} "
        f"poses from {folder}; {len(allr)} dg clips; {wall:.1f} s"
    )
    print("confusion (true -> recognized: count):")
    for (t, p), n in sorted(confusion(allr).items()):
        print(f"  {t:32s} -> {p:32s} {n}")
    delays = sorted(r.delay_s for r in allr if r.correct and r.delay_s is not None)
    if delays:
        print(
            "detection delay, clip end to final event: median "
            f"{delays[len(delays) // 2]:+.2f} s, max {delays[-1]:+.2f} s"
        )
    print(f"accuracy over the three clients: {n_ok}/{len(allr)} = {n_ok / len(allr):.1%}")
    assert n_ok >= 0.9 * len(allr), f"recognized {n_ok} of {len(allr)} dg clips ({n_ok / len(allr):.0%}), need 90 %"
