#!/usr/bin/env python
"""Streams sharded on Ray, side by side in one run: the in-process executor,
Ray with 1 worker and with 2 workers, on the same index and the same messages.

    .venv/bin/python tools/bench_ray.py [--index DB] [--streams 4] [--json OUT]

Index: ``--index`` or the demo's sample index (data/sample, actors bd + bk,
T30+P30, built into --work when missing). Messages: actor dg's clips (shared
data when present, else the sample's), spread over ``--streams`` streams,
interleaved round-robin, encoded once before timing. No sockets: the
executors are driven the way Server.dispatch drives them (submit + poll), so
the figures are the per-stream side and the front door's routing, not ZeroMQ.

Measured per configuration:

* saturation: every message submitted as fast as possible, then drained;
  messages/s = all messages / wall time;
* latency at a paced load: the messages sent at a fixed total rate (``--load``
  times the in-process saturation rate), latency = reports back - scheduled send
  time, p50/p99 (in-process: the handling delay plus any wait behind a slow
  message; Ray: submit -> reports back plus the front door's lag behind the schedule);
* memory per worker: resident (RSS, shared object-store pages included) and
  private MB of each worker process, with its streams open.

And Ray's own cost per message: the same messages through workers that do
nothing (a no-op actor), i.e. what the front door and Ray spend per message
(routing peek, batching, serialization, the actor call), plus the round trip of
one unbatched call.

The machine has 2 cores shared with other engineers: figures are noisy, and Ray
with 2 workers runs 3 busy processes (front door + 2 workers) on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

# As the torquematch command does (stream/cli.py) and as Ray does for its workers: one BLAS
# thread, else the in-process figures pay for BLAS thread contention the served daemon does not.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tools.machine import machine  # noqa: E402
from torquematch.index.io import load_motion  # noqa: E402
from torquematch.stream import protocol as P  # noqa: E402
from torquematch.stream.daemon import Daemon, load_daemon_index  # noqa: E402
from torquematch.stream.executor import InProcessExecutor, ShardedExecutor, _peek, memory_info  # noqa: E402
from torquematch.stream.replay import stream_messages  # noqa: E402


def query_clips() -> list[Path]:
    shared = Path(os.environ.get("TORQUEMATCH_SHARED_DATA", REPO.parent / "shared" / "data")) / "hdm05"
    folder = shared if shared.is_dir() else REPO / "data" / "sample" / "hdm05"
    return sorted(folder.glob("HDM_dg_*.amc"))


def balanced_ids(n_streams: int, n_workers: int = 2) -> list[str]:
    """Stream ids that the stable hash spreads evenly over ``n_workers`` (so the
    figure measures the workers, not the luck of 4 hashes: 4 random ids land
    2-2 on 2 workers only 3 times in 8)."""
    from torquematch.stream.executor import choose_worker

    ids, per = [], {w: 0 for w in range(n_workers)}
    k = 0
    while len(ids) < n_streams:
        sid = f"perf{k}"
        w = choose_worker(sid, list(range(n_workers)))
        if per[w] < -(-n_streams // n_workers):
            ids.append(sid)
            per[w] += 1
        k += 1
    return ids


def messages(clips: list[Path], n_streams: int, per_stream: int) -> list[bytes]:
    """Every stream plays the same ``per_stream`` clips (rotated, so the streams
    are not in lockstep): equal work per stream; round-robin interleaved."""
    motions = [load_motion(p) for p in clips[:per_stream]]
    ids = balanced_ids(n_streams)
    per = [[P.encode(m) for m in stream_messages(motions[i % len(motions):] + motions[:i % len(motions)], sid)]
           for i, sid in enumerate(ids)]  # fmt: skip
    longest = max(len(v) for v in per)
    return [v[k] for k in range(longest) for v in per if k < len(v)]


def saturation(ex, msgs: list[bytes], burst: int = 100) -> dict:
    """As Server.run under a full socket: bursts of messages, a poll after each.
    Also CPU time per message (µs) of the front door (this process) and of the
    workers (their process CPU time; in-process: this process is the worker):
    what a message costs whatever the other engineers' load does to wall time."""
    sharded = isinstance(ex, ShardedExecutor)
    w0 = sum(w["cpu_s"] for w in ex.worker_info()) if sharded else 0.0
    c0 = time.process_time()
    t = time.perf_counter()
    n_rep = 0
    for k, m in enumerate(msgs):
        n_rep += len(ex.submit(m))
        if k % burst == burst - 1:
            n_rep += len(ex.poll())
    n_rep += len(ex.drain(None))
    dt = time.perf_counter() - t
    front = (time.process_time() - c0) / len(msgs) * 1e6
    worker = (sum(w["cpu_s"] for w in ex.worker_info()) - w0) / len(msgs) * 1e6 if sharded else front
    return {"seconds": dt, "msgs_per_s": len(msgs) / dt, "reports": n_rep,
            "front_cpu_us": front if sharded else 0.0, "worker_cpu_us": worker}  # fmt: skip


def paced(ex, msgs: list[bytes], rate: float, sample_memory) -> dict:
    """Send at ``rate`` messages/s; latency = reports back - scheduled send time."""
    sharded = isinstance(ex, ShardedExecutor)
    if sharded:
        ex.latencies.clear()
    lat, lag = [], []
    memory = None
    t0 = time.perf_counter() + 0.05
    for k, m in enumerate(msgs):
        due = t0 + k / rate
        while True:
            now = time.perf_counter()
            if now >= due:
                break
            if sharded:
                ex.poll()
            time.sleep(min(0.0005, due - now))
        lag.append(time.perf_counter() - due)
        ex.submit(m)
        ex.poll()
        if not sharded:
            lat.append(time.perf_counter() - due)
        if k == len(msgs) // 2:
            memory = sample_memory()
    ex.drain(None)
    if sharded:
        lat = list(ex.latencies)[-len(msgs) :]
    lat_ms, lag_ms = np.asarray(lat) * 1e3, np.asarray(lag) * 1e3
    return {"rate": rate, "p50_ms": float(np.percentile(lat_ms, 50)), "p99_ms": float(np.percentile(lat_ms, 99)),
            "front_door_lag_p99_ms": float(np.percentile(lag_ms, 99)), "memory": memory}  # fmt: skip


def _prepared(daemon: Daemon) -> Daemon:
    daemon.prepare()  # as serve does before "ready": not inside the first timed round
    return daemon


class NoopWorker:
    """A Ray actor that takes the batches and does nothing (Ray's own cost)."""

    def __init__(self, state: dict, daemon_kwargs: dict):
        pass

    def handle(self, items: list) -> list:
        return []

    def ping(self) -> bool:
        return True

    def info(self) -> dict:
        return {"pid": os.getpid(), "cpu_s": time.process_time(), **memory_info()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--index", default=None, help="index to serve (default: the demo's sample index)")
    ap.add_argument("--work", default="/tmp/torquematch_bench_ray", help="where the sample index is built")
    ap.add_argument("--streams", type=int, default=4)
    ap.add_argument("--clips", type=int, default=4, help="dg clips each stream plays, one after another")
    ap.add_argument("--repeat", type=int, default=3, help="saturation runs per configuration, interleaved (median)")
    ap.add_argument("--load", type=float, default=0.5, help="paced load, fraction of in-process saturation")
    ap.add_argument("--batch", type=int, default=64, help="ShardedExecutor batch_max")
    ap.add_argument("--json", default=None, metavar="OUT")
    args = ap.parse_args()
    print(machine(), flush=True)

    from torquematch.stream.demo import demo_inputs, ensure_index
    from torquematch.stream.ray_executor import RayBackend, ray_executor

    if args.index:
        index_path = Path(args.index)
    else:
        index_path = Path(args.work) / "sample_bd_bk.tqm"
        index_path.parent.mkdir(parents=True, exist_ok=True)
        ensure_index(index_path, demo_inputs()[0])
    index = load_daemon_index(str(index_path))
    arrays_mb = sum(v.nbytes for v in vars(index).values() if isinstance(v, np.ndarray)) / 2**20
    msgs = messages(query_clips(), args.streams, args.clips)
    n_frames = sum(P.decode_raw(m)["type"] == "frame" for m in msgs)
    print(
        f"index {index_path.name}: {index.n_poses} poses, {index.n_motions} motions, arrays {arrays_mb:.1f} MB; "
        f"{len(msgs)} messages ({n_frames} frames at 120 Hz) on {args.streams} streams",
        flush=True,
    )

    t = time.perf_counter()
    for m in msgs:
        _peek(m)
    peek_us = (time.perf_counter() - t) / len(msgs) * 1e6

    import ray

    t = time.perf_counter()
    # 4 logical CPUs: the 1- and 2-worker actors (1 CPU each) exist side by side, idle when not measured
    ray.init(num_cpus=4, include_dashboard=False, log_to_driver=False)
    init_s = time.perf_counter() - t
    results: dict = {"machine": machine(), "index": str(index_path), "n_poses": index.n_poses, "messages": len(msgs),
                     "frames": n_frames, "streams": args.streams, "ray_init_s": init_s, "peek_us": peek_us,
                     "index_arrays_mb": arrays_mb, "configs": {}}  # fmt: skip

    makers = {
        "in-process": lambda: InProcessExecutor(_prepared(Daemon(index))),
        "ray x1": lambda: ray_executor(index, 1, batch_max=args.batch),
        "ray x2": lambda: ray_executor(index, 2, batch_max=args.batch),
    }
    executors, setup = {}, {}
    for name, make in makers.items():
        t = time.perf_counter()
        executors[name] = make()
        setup[name] = time.perf_counter() - t
    sat: dict = {name: [] for name in makers}
    cpu: dict = {name: [] for name in makers}
    try:
        for r in range(args.repeat):  # interleaved: the machine's load drifts, each round sees the same drift
            for name, ex in executors.items():
                res = saturation(ex, msgs)
                sat[name].append(res["msgs_per_s"])
                # cores the workers actually got = rate x CPU per message: below 1 per worker, the machine starved them
                cores = res["msgs_per_s"] * res["worker_cpu_us"] / 1e6
                cpu[name].append((res["front_cpu_us"], res["worker_cpu_us"], cores))
            print(f"round {r + 1}: " + ", ".join(f"{n} {v[-1]:.0f}" for n, v in sat.items()) + " msg/s", flush=True)
        rate = args.load * float(np.median(sat["in-process"]))
        for name, ex in executors.items():
            if isinstance(ex, ShardedExecutor):

                def mem(ex=ex):
                    return ex.worker_info()
            else:

                def mem():
                    return [{"pid": os.getpid(), **memory_info()}]

            pac = paced(ex, msgs, rate, mem)
            med = float(np.median(sat[name]))
            front_us, worker_us = (float(np.median([c[i] for c in cpu[name]])) for i in (0, 1))
            results["configs"][name] = {"setup_s": setup[name], "saturation_msgs_per_s": sat[name],
                                        "saturation_median": med, "paced": pac,
                                        "front_cpu_us_per_msg": front_us,
                                        "worker_cpu_us_per_msg": worker_us}  # fmt: skip
            cores = [c[2] for c in cpu[name]]
            results["configs"][name]["worker_cores_used"] = cores
            print(f"{name:11s} CPU per message (median of rounds): front door {front_us:6.1f} us, "
                  f"workers {worker_us:7.1f} us; cores the workers got: "
                  + ", ".join(f"{c:.2f}" for c in cores), flush=True)  # fmt: skip
            w = pac["memory"] or []
            print(f"{name:11s} setup {setup[name]:4.1f} s | saturation median {med:6.1f} msg/s "
                  f"({min(sat[name]):.0f}-{max(sat[name]):.0f}) | paced {rate:5.1f} msg/s: p50 {pac['p50_ms']:6.2f} ms "
                  f"p99 {pac['p99_ms']:7.2f} ms (front-door lag p99 {pac['front_door_lag_p99_ms']:.2f} ms) | "
                  "per worker RSS " + ", ".join(f"{x.get('rss_mb', 0):.0f}" for x in w) + " MB, private "
                  + ", ".join(f"{x.get('private_mb', 0):.0f}" for x in w) + " MB", flush=True)  # fmt: skip
    finally:
        for ex in executors.values():
            ex.close()
    c = results["configs"]
    speedup = c["ray x2"]["saturation_median"] / c["ray x1"]["saturation_median"]
    results["speedup_2_over_1"] = speedup
    print(
        f"ray x2 / ray x1 saturation: {speedup:.2f}x (goal >= 1.7x); ray x1 / in-process: "
        f"{c['ray x1']['saturation_median'] / c['in-process']['saturation_median']:.2f}x",
        flush=True,
    )

    # Ray's own cost per message: no-op workers, same messages, same batching
    over = {}
    for batch in (1, args.batch):
        ex = ShardedExecutor(RayBackend(index, 1, worker_cls=NoopWorker), index, batch_max=batch, max_inflight=2)
        try:
            best = max(saturation(ex, msgs)["msgs_per_s"] for _ in range(args.repeat))
        finally:
            ex.close()
        over[batch] = 1e6 / best
    backend = RayBackend(index, 1, worker_cls=NoopWorker)
    actor = backend.actors[0]
    t = time.perf_counter()
    for _ in range(200):
        ray.get(actor.handle.remote([msgs[0]]))
    rtt_ms = (time.perf_counter() - t) / 200 * 1e3
    backend.shutdown()
    results["overhead"] = {"us_per_msg_by_batch": over, "round_trip_ms": rtt_ms, "peek_us": peek_us}
    print(
        f"Ray's own cost (no-op workers): {over[1]:.0f} us/msg unbatched, {over[args.batch]:.1f} us/msg in batches "
        f"of {args.batch} (front door routing peek {peek_us:.1f} us of it); one call round trip {rtt_ms:.2f} ms; "
        f"ray.init {init_s:.1f} s",
        flush=True,
    )
    ray.shutdown()
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
