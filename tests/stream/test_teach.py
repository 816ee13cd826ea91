"""Teaching it live, through the wire: an index lacking class X, one clip of
X recorded from one actor over ZeroMQ (record_start / record_stop), then a
clip of X by another actor is recognized as X, where before the recording it
was not, on a stream that stayed open across the index swap.

Uses the shipped sample (data/sample/hdm05: 8 classes, actors bd, bk, dg).
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import zmq

from torquematch.index.bvh import read_bvh
from torquematch.index.io import load_motion
from torquematch.index.store import load_index
from torquematch.stream import protocol as P
from torquematch.stream.daemon import Daemon, Recording, recorded_motion
from torquematch.stream.demo import ensure_index
from torquematch.stream.harness import BackgroundDaemon, ReportCollector, score
from torquematch.stream.matcher import prepare
from torquematch.stream.replay import Segment, motion_label
from torquematch.stream.teach import index_info

pytestmark = pytest.mark.slow

# A class where one example of one actor is enough for the matcher as it is:
# one bd squat (or elbowToKnee) alone does not catch dg's today (issue 12, part 4).
X = "jogLeftCircle4StepsRstart"


class _Sender:
    """One PUSH socket; streams with seq and capture time going on across calls."""

    def __init__(self, address: str):
        self.sock = zmq.Context.instance().socket(zmq.PUSH)
        self.sock.setsockopt(zmq.LINGER, -1)
        self.sock.connect(address)
        self.seq: dict[str, int] = {}
        self.t: dict[str, float] = {}

    def send(self, msg: dict) -> None:
        self.sock.send(P.encode(msg))

    def hello(self, stream: str, m) -> None:
        self.send(P.hello_message(stream, m.skeleton, m.length_unit_m, m.up_axis, m.rate_hz))
        self.seq.setdefault(stream, 0)
        self.t.setdefault(stream, 0.0)

    def clip(self, stream: str, m) -> Segment:
        t0 = self.t[stream]
        for f in range(m.n_frames):
            self.seq[stream] += 1
            self.send(P.frame_message(stream, self.seq[stream], self.t[stream],
                                      root_pos=m.local_positions_m[f, 0] / m.length_unit_m,
                                      rotations=m.local_rotations[f]))  # fmt: skip
            self.t[stream] += 1.0 / m.rate_hz
        return Segment(m.source_path, motion_label(m), t0, self.t[stream] - 1.0 / m.rate_hz, m.n_frames)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(scope="module")
def without_x(tmp_path_factory, sample_dir):
    folder = sample_dir / "hdm05"
    train = sorted(p for p in folder.glob("HDM_b[dk]_*.amc") if X not in p.name)
    assert len(train) == 14
    path = tmp_path_factory.mktemp("teach") / "without_x.tqm"
    ensure_index(path, train)
    return path, folder


def _recognized(reports: list[dict], seg: Segment, stream: str, frame_s: float) -> str | None:
    matches = [r for r in reports if r.get("type") == "match" and r.get("stream") == stream]
    return score([seg], matches, frame_s)[0].recognized


@pytest.mark.parametrize("workers", [0, 2], ids=["in-process", "2-thread-workers"])
def test_record_one_clip_then_another_actor_is_recognized(without_x, tmp_path, workers):
    """In process, and sharded over 2 workers (stream/executor.py; Ray's
    backend shares this logic): the recording is made on the teacher's worker,
    added by the front door, and the new index broadcast to every worker (one
    index report each) while the probe stream stays open on its worker."""
    path, folder = without_x
    work = tmp_path / "served.tqm"
    work.write_bytes(path.read_bytes())
    index = load_index(work)
    assert X not in {m["label"] for m in index.motions}
    prepare(index)
    rec_dir = tmp_path / "recordings"
    daemon = Daemon(index, record_dir=rec_dir, index_info=index_info(index, work))
    teacher = load_motion(next(folder.glob(f"HDM_bd_{X}_*.amc")))
    probe = load_motion(next(folder.glob(f"HDM_dg_{X}_*.amc")))
    frame_s = 1.0 / index.config.rate_hz
    executor = None
    tid = "teacher"  # the teacher's stream id
    if workers:
        from torquematch.stream.executor import ShardedExecutor, ThreadBackend, choose_worker

        # the recording on the other worker than the probe's, whatever the routing hash makes of the names
        tid = next(
            f"teacher{i}" for i in range(64) if choose_worker(f"teacher{i}", [0, 1]) != choose_worker("probe", [0, 1])
        )
        executor = ShardedExecutor(ThreadBackend(lambda: Daemon(index, record_dir=rec_dir), workers), index)
    bg = BackgroundDaemon(daemon, executor=executor).start()
    col = ReportCollector(bg.endpoints["pub"])
    tx = _Sender(bg.endpoints["zmq_in"])
    try:
        col.subscribe_handshake(bg.endpoints["zmq_in"])
        # 1. the probe stream, before: dg's squat is not recognized as a squat
        tx.hello("probe", probe)
        before = tx.clip("probe", probe)
        # 2. record bd's squat on another stream; the daemon saves, adds, reloads
        tx.hello(tid, teacher)
        tx.send(P.record_start_message(tid, X))
        tx.clip(tid, teacher)
        tx.send(P.record_stop_message(tid))
        tx.send(P.end_message(tid))
        n_index = max(1, workers)  # one index report per worker

        def _index_reports() -> list[dict]:
            with col.lock:
                return [r for r in col.reports if r.get("type") == "index"]

        deadline = time.monotonic() + 180
        while len(_index_reports()) < n_index and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _index_reports(), "no index report after the recording"
        with col.lock:
            reports = list(col.reports)
        saved = [r for r in reports if r.get("type") == "record" and r.get("state") == "saved"]
        assert len(saved) == 1 and saved[0]["label"] == X and saved[0]["stream"] == tid
        idx_reps = _index_reports()
        assert len(idx_reps) == n_index
        if workers:
            assert sorted(r["worker"] for r in idx_reps) == list(range(workers))
        for idx_rep in idx_reps:
            assert idx_rep["motions"] == len(index.motions) + 1 and X in idx_rep["labels"]
            assert idx_rep["path"] == str(work)
            assert idx_rep["checksum"] == load_index(work).metadata["checksum_sha256"]  # saved to the served file
        assert sum(r["streams"] for r in idx_reps) == 1  # the probe stream, still open
        assert not [r for r in reports if r.get("type") == "stream_end" and r.get("stream") == "probe"]
        assert _recognized(reports, before, "probe", frame_s) != X
        # 3. the same stream goes on: dg's squat again, now recognized
        after = tx.clip("probe", probe)
        tx.send(P.end_message("probe"))
        assert col.wait(lambda r: r.get("type") == "stream_end" and r.get("stream") == "probe", 120)
        with col.lock:
            reports = list(col.reports)
        assert _recognized(reports, after, "probe", frame_s) == X
        assert not [r for r in reports if r.get("type") == "error" and r.get("stream") is not None], [
            r for r in reports if r.get("type") == "error"
        ]
    finally:
        tx.close()
        col.close()
        bg.stop()
    # the recording is a BVH in --record-dir with its label beside it
    files = sorted(rec_dir.glob("*.bvh"))
    assert len(files) == 1 and files[0].name.startswith(X)
    assert (rec_dir / "labels.csv").read_text().strip() == f"{files[0].name},{X}"


def test_recorded_motion_round_trips_through_bvh(sample_dir, tmp_path):
    """The saved BVH holds the recorded poses: positions to 1e-5 m, same rate."""
    from torquematch.index.bvh import write_bvh
    from torquematch.index.kinematics import forward_kinematics_arrays

    m = load_motion(next((sample_dir / "hdm05").glob(f"HDM_bd_{X}_*.amc")))
    hello = P.parse_hello(P.hello_message("s", m.skeleton, m.length_unit_m, m.up_axis, m.rate_hz))
    rec = Recording("x")
    for f in range(m.n_frames):
        fr = P.parse_frame(P.frame_message("s", f, f / m.rate_hz, root_pos=m.local_positions_m[f, 0] / m.length_unit_m,
                                           rotations=m.local_rotations[f]), hello)  # fmt: skip
        rec.times_s.append(fr.t_s)
        rec.rotations.append(fr.local_rotations)
        rec.positions_m.append(fr.local_positions_m)
    out = recorded_motion(rec, hello, 30.0)
    assert out.n_frames == m.n_frames and out.rate_hz == m.rate_hz
    write_bvh(out, tmp_path / "r.bvh")
    back = read_bvh(tmp_path / "r.bvh")
    a = forward_kinematics_arrays(m.skeleton, m.local_rotations, m.local_positions_m)[0]
    b = forward_kinematics_arrays(back.skeleton, back.local_rotations, back.local_positions_m)[0]
    assert back.rate_hz == pytest.approx(m.rate_hz)
    assert np.abs(np.asarray(a) - np.asarray(b)).max() < 1e-5


def test_reload_message_and_bad_requests_keep_serving(without_x, tmp_path):
    """reload re-reads the file (an index report), a damaged file is refused
    with reload_failed and the old index stays served; record_stop without a
    recording and record_start without --record-dir are bad_record errors."""
    path, folder = without_x
    work = tmp_path / "served.tqm"
    work.write_bytes(path.read_bytes())
    index = load_index(work)
    prepare(index)
    daemon = Daemon(index, index_info=index_info(index, work))
    m = load_motion(next(folder.glob("HDM_dg_*.amc")))
    bg = BackgroundDaemon(daemon).start()
    col = ReportCollector(bg.endpoints["pub"])
    tx = _Sender(bg.endpoints["zmq_in"])
    try:
        col.subscribe_handshake(bg.endpoints["zmq_in"])
        tx.hello("s", m)
        tx.send(P.record_start_message("s", "x"))
        tx.send(P.record_stop_message("s"))
        tx.send(P.reload_message())
        assert col.wait(lambda r: r.get("type") == "index", 120)
        work.write_bytes(b"not an index")
        tx.send(P.reload_message())
        assert col.wait(lambda r: r.get("code") == "reload_failed", 60)
        tx.clip("s", m)
        tx.send(P.end_message("s"))
        assert col.wait(lambda r: r.get("type") == "stream_end", 60)
        with col.lock:
            reports = list(col.reports)
        codes = [r.get("code") for r in reports if r.get("type") == "error" and r.get("stream") == "s"]
        assert codes == ["bad_record", "bad_record"]
        assert daemon.index is not index and daemon.index.n_poses == index.n_poses
        assert [r for r in reports if r.get("type") == "best" and r.get("stream") == "s"]
    finally:
        tx.close()
        col.close()
        bg.stop()


def test_sighup_reloads_the_served_file(without_x, tmp_path):
    """`torquematch serve`, a real process: after the file changed (a motion
    added with `torquematch add`), SIGHUP makes it serve the new file (an
    ``index`` JSON line with the new checksum); SIGTERM still stops it."""
    import json
    import queue
    import signal
    import subprocess
    import sys
    import threading

    from torquematch.stream.cli import main

    path, folder = without_x
    work = tmp_path / "served.tqm"
    work.write_bytes(path.read_bytes())
    proc = subprocess.Popen([sys.executable, "-m", "torquematch.stream.cli", "serve", "--index", str(work), "--no-vmc",
                             "--jsonl", "--quiet", "--zmq-in", "tcp://127.0.0.1:0", "--pub", "tcp://127.0.0.1:0"],
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(json.loads(ln)) for ln in proc.stdout], daemon=True).start()

    def next_of(kind: str, timeout: float) -> dict:
        while True:
            rep = lines.get(timeout=timeout)  # queue.Empty fails the test
            if rep.get("type") == kind:
                return rep

    try:
        ready = next_of("ready", 120)
        assert ready["index_path"] == str(work.resolve()) and ready["index_motions"] == 14
        assert main(["add", str(work), str(next(folder.glob(f"HDM_bd_{X}_*.amc")))]) == 0
        proc.send_signal(signal.SIGHUP)
        rep = next_of("index", 120)
        assert rep["motions"] == 15 and X in rep["labels"] and rep["reason"] == "reload"
        assert rep["checksum"] == load_index(work).metadata["checksum_sha256"] != ready["index_checksum"]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
