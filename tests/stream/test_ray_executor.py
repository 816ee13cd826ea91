"""Streams sharded on a local Ray cluster (2 workers): the shipped sample's
unseen clips (actor dg) replayed on 4 streams give every stream the same final
matches as the in-process daemon; the workers map the index from the object
store (read-only, not copied); a killed worker costs only its own streams.
Skipped with a reason when Ray (the [cluster] extra) is not installed."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from torquematch.index.io import load_motion
from torquematch.stream import protocol as P
from torquematch.stream.daemon import Daemon, load_daemon_index
from torquematch.stream.demo import demo_inputs, ensure_index
from torquematch.stream.replay import stream_messages

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'torquematch[cluster]')")

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
STREAMS = ("p0", "p1", "p2", "p3")


@pytest.fixture(scope="module")
def cluster(setup):
    # after setup: building the index forks a process pool, which must not fork a process running Ray
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def setup(request, sample_dir):
    train, test = demo_inputs(sample_dir / "hdm05")
    key = hashlib.sha256()
    for src in sorted((REPO / "index").glob("*.py")):
        key.update(src.read_bytes())
    cache = Path(request.config.cache.mkdir("torquematch_ray"))
    path = cache / f"sample_{key.hexdigest()[:16]}.tqm"
    ensure_index(path, train, out=_Quiet())
    index = load_daemon_index(str(path))
    motions = [load_motion(p) for p in test]
    assert len(motions) >= 8
    per_stream = {
        s: [P.encode(m) for m in stream_messages(motions[2 * i : 2 * i + 2], s)] for i, s in enumerate(STREAMS)
    }
    longest = max(len(v) for v in per_stream.values())
    msgs = [v[k] for k in range(longest) for v in per_stream.values() if k < len(v)]  # round-robin
    daemon = Daemon(index, health_s=None)  # health reports follow the wall clock: a slow machine would get some
    daemon.prepare()
    expected: dict = {s: [] for s in STREAMS}
    for m in msgs:
        for r in daemon.handle_bytes(m):
            expected[r["stream"]].append(_no_wall(r))
    return index, msgs, expected


class _Quiet:
    def write(self, s: str) -> None:
        pass

    def flush(self) -> None:
        pass


# wall-clock lag behind real time (stream_end, health): differs between processes by nature
_WALL_CLOCK = ("behind_s", "max_behind_s")


def _no_wall(r: dict) -> dict:
    return {k: v for k, v in r.items() if k not in _WALL_CLOCK}


def _matches(reports: list[dict]) -> list[dict]:
    return [r for r in reports if r["type"] == "match"]


def _run(ex, msgs, kill_at=None, victim_stream="p0"):
    out: list[dict] = []
    victim = None
    for n, m in enumerate(msgs):
        if n == kill_at:
            victim = ex.owner_of(victim_stream)
            ex.backend.kill(victim)
        out.extend(ex.submit(m))
        out.extend(ex.poll())
    out.extend(ex.drain(None))
    got: dict = {s: [] for s in STREAMS}
    for r in out:
        if r.get("type") == "health":  # wall-clock driven (health_s): a loaded machine gets some, an idle one none
            continue
        got[r["stream"]].append(_no_wall(r))
    return got, victim


def test_two_ray_workers_give_the_in_process_matches_on_four_streams(cluster, setup):
    from torquematch.stream.ray_executor import ray_executor

    index, msgs, expected = setup
    ex = ray_executor(index, 2, batch_max=16)
    try:
        info = ex.worker_info()
        assert len({w["pid"] for w in info}) == 2
        assert all(w["index_shared"] for w in info), "workers should map the index from the object store"
        got, _ = _run(ex, msgs)
        assert {ex.stats()["per_worker"][i]["messages"] > 0 for i in (0, 1)} == {True}, "both workers used"
        for s in STREAMS:
            assert _matches(expected[s]), f"stream {s}: the in-process daemon found no match (test data?)"
            assert _matches(got[s]) == _matches(expected[s]), f"stream {s}"
            assert got[s] == expected[s], f"stream {s}: reports differ or are out of order"
    finally:
        ex.close()


def test_a_killed_ray_worker_costs_only_its_own_streams(cluster, setup):
    from torquematch.stream.ray_executor import ray_executor

    index, msgs, expected = setup
    ex = ray_executor(index, 2, batch_max=16)
    try:
        got, victim = _run(ex, msgs, kill_at=len(msgs) // 2)
        from torquematch.stream.executor import choose_worker

        doomed = {s for s in STREAMS if choose_worker(s, [0, 1]) == victim}
        assert doomed and doomed != set(STREAMS)
        for s in STREAMS:
            if s in doomed:
                assert [r["code"] for r in got[s] if r["type"] == "error"] == ["worker_lost"]
            else:
                assert got[s] == expected[s], f"stream {s} of the live worker changed"
        assert ex.stats()["per_worker"][victim]["deaths"] == 1
        # the respawned slot serves again: a lost stream restarts from its next hello
        s = sorted(doomed)[0]
        again = [m for m in msgs if P.decode_raw(m)["stream"] == s]
        got2, _ = _run(ex, again)
        assert got2[s] == expected[s]
    finally:
        ex.close()


def test_a_killed_ray_workers_streams_resume_with_the_uninterrupted_matches(cluster, setup):
    """resume_max: the front door keeps each stream's messages since hello and
    replays them on the respawned actor; the resumed streams' reports (but the
    one worker_lost notice) and final matches equal the in-process run's."""
    from torquematch.stream.executor import choose_worker
    from torquematch.stream.ray_executor import ray_executor

    index, msgs, expected = setup
    ex = ray_executor(index, 2, batch_max=16, resume_max=100_000)
    try:
        got, victim = _run(ex, msgs, kill_at=len(msgs) // 2)
        doomed = {s for s in STREAMS if choose_worker(s, [0, 1]) == victim}
        assert doomed and doomed != set(STREAMS)
        for s in STREAMS:
            if s in doomed:
                notice = [r for r in got[s] if r["type"] == "error"]
                assert [(r["code"], r.get("resumed")) for r in notice] == [("worker_lost", True)]
                rest = [r for r in got[s] if r["type"] != "error"]
                assert _matches(rest) == _matches(expected[s]), f"stream {s}: final matches after the resume"
                assert rest == expected[s], f"resumed stream {s}: reports differ or are out of order"
            else:
                assert got[s] == expected[s], f"stream {s} of the live worker changed"
        h = ex.health_fields()
        assert h["resumed"] == len(doomed) and h["workers"][victim]["restarts"] == 1 and h["lost_streams"] == 0
    finally:
        ex.close()


def test_private_index_copies_the_arrays_into_the_worker(cluster, setup):
    from torquematch.stream.ray_executor import ray_executor

    index, msgs, expected = setup
    ex = ray_executor(index, 1, private_index=True)
    try:
        assert [w["index_shared"] for w in ex.worker_info()] == [False], "writeable: the worker's own copy"
        got, _ = _run(ex, msgs[: len(msgs) // 4])
        assert not [r for s in STREAMS for r in got[s] if r["type"] == "error"]
    finally:
        ex.close()


def test_a_reloaded_index_reaches_both_ray_workers_through_the_object_store(cluster, setup):
    """ShardedExecutor.swap_index on Ray: the new index is put in the object
    store once, each worker maps it (read-only) and swaps between two messages;
    every stream stays open across the swap and ends with all its frames."""
    from torquematch.stream.ray_executor import index_from_state, index_state, ray_executor

    index, msgs, expected = setup
    ex = ray_executor(index, 2, batch_max=16)
    try:
        half = len(msgs) // 2
        out: list[dict] = []
        for m in msgs[:half]:
            out.extend(ex.submit(m) + ex.poll())
        again = index_from_state(index_state(index))  # another index object with the same arrays (a reload)
        out.extend(ex.swap_index(again, {"path": "reloaded.tqm", "motions": len(again.motions)}))
        for m in msgs[half:]:
            out.extend(ex.submit(m) + ex.poll())
        out.extend(ex.drain(None))
        idx = [r for r in out if r["type"] == "index"]
        assert sorted(r["worker"] for r in idx) == [0, 1] and all(r["path"] == "reloaded.tqm" for r in idx)
        assert sum(r["streams"] for r in idx) == len(STREAMS)
        assert not [r for r in out if r["type"] == "error"], [r for r in out if r["type"] == "error"]
        for s in STREAMS:
            ends = [r for r in out if r["type"] == "stream_end" and r["stream"] == s]
            want = [r for r in expected[s] if r["type"] == "stream_end"]
            assert [e["frames_in"] for e in ends] == [w["frames_in"] for w in want], s
        assert all(w["index_shared"] for w in ex.worker_info()), "the swapped index is mapped, not copied"
    finally:
        ex.close()
