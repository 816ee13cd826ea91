#!/usr/bin/env python
"""Streams sharded on Ray, side by side in one run: the in-process executor,
Ray with 1 worker and with 2 workers, on the same index and the same messages.

    .venv/bin/python tools/bench_ray.py --json /tmp/bench_ray.json   # 90-100 s on this 2-core machine
    .venv/bin/python tools/bench_ray.py --repeat 3 --senders 0                # quicker: 3 rounds, no socket run
    .venv/bin/python tools/bench_ray.py --index BIG.tqm --repeat 2 --senders 0  # a large index (300k poses)

Configurations: in-process, Ray x1 and Ray x2 at ``--batch`` (default 256,
ray_executor.RAY_BATCH_MAX), and "before" in the same run: Ray x1 at
``--before-batch`` (default 64, the previous batch_max; 0 skips it).

Index: ``--index`` or the demo's sample index (data/sample, actors bd + bk,
T30+P30, built into --work when missing). Messages: actor dg's clips (shared
data when present, else the sample's), spread over ``--streams`` streams,
interleaved round-robin, encoded once before timing (so no sender can be the
limit: the front door takes the next message from memory). No sockets: the
executors are driven the way Server.dispatch drives them (``submit_batch`` of
what one poll read, up to SocketSettings.batch = 256 messages, then ``poll``),
so the figures are the per-stream side and the front door's decode, routing and
Ray calls, not ZeroMQ's receive (a few µs per message).

Measured per configuration:

* saturation: every message submitted as fast as possible, then drained;
  messages/s = all messages / wall time; rounds interleaved between the
  configurations (the machine's load drifts), median reported;
* where the time went, per configuration: CPU µs per message of the front
  door (this process) and of the workers (their process CPU time), the cores
  each actually got (rate x CPU per message), the mean batch per worker call,
  and a verdict: front door bound, workers bound, starved, or pipeline;
* latency at a paced load: ``--load`` times the slowest configuration's
  saturation rate, the same for all, for ``--paced-s`` seconds; latency =
  reports back - scheduled send time, p50/p99;
* memory per worker: resident (RSS, shared object-store pages included) and
  private MB of each worker process, with its streams open.

Then the whole front door once, in-process and with 2 Ray workers: ``serve``
on a thread (ZeroMQ PULL in, PUB out) fed by ``--senders`` processes pushing
the pre-encoded messages (each sender owns a share of the streams, so a
stream's order holds), throughput from the start to every stream's
``stream_end``; CPU of the front door's process per message.

And Ray's own cost per message: the same messages through workers that do
nothing (a no-op actor), i.e. what the front door and Ray spend per message
(routing peek, batching, serialization, the actor call), plus the round trip of
one unbatched call.

The machine line, the load average and CPU pressure (/proc/pressure/cpu) are
printed before and after: on a shared machine the wall-clock figures follow
the other users' load; the CPU-per-message figures do not. Ray with 2 workers
runs 3 busy processes (front door + 2 workers) on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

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
from torquematch.stream.ray_executor import RAY_BATCH_MAX  # noqa: E402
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


def load_line() -> str:
    """Load average and CPU pressure (share of time some runnable task waited for a core)."""
    la = os.getloadavg()
    pressure = "?"
    try:
        with open("/proc/pressure/cpu") as f:
            some = f.readline().split()
        pressure = dict(kv.split("=") for kv in some[1:])["avg10"] + " %"
    except (OSError, KeyError, ValueError, IndexError):
        pass
    return f"load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} (1/5/15 min) on {os.cpu_count()} cores; " \
           f"CPU pressure avg10 {pressure}; {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}"  # fmt: skip


def cpu_pressure_total() -> float | None:
    """Cumulative µs during which some runnable task waited for a core (Linux PSI), None elsewhere."""
    try:
        with open("/proc/pressure/cpu") as f:
            return float(f.readline().split("total=")[1])
    except (OSError, IndexError, ValueError):
        return None


def _worker_totals(ex) -> tuple[float, float, int, int]:
    """Workers' CPU seconds so far (whole processes, and inside handle), messages and calls handed to them."""
    if not isinstance(ex, ShardedExecutor):
        return 0.0, 0.0, 0, 0
    per = ex.stats()["per_worker"]
    info = ex.worker_info()
    return (sum(w["cpu_s"] for w in info), sum(w.get("handle_cpu_s", 0.0) for w in info),
            sum(w["messages"] for w in per), sum(w["calls"] for w in per))  # fmt: skip


def saturation(ex, msgs: list[bytes], chunk: int = 256) -> dict:
    """As Server.run under a full socket: what one poll reads (``chunk``
    messages) handed over with submit_batch, then a poll. Also CPU time per
    message (µs) of the front door (this process) and of the workers (their
    process CPU time; in-process: this process is the worker), the cores each
    got, and the mean batch per worker call."""
    sharded = isinstance(ex, ShardedExecutor)
    w0, h0, m0, c0_calls = _worker_totals(ex)
    c0 = time.process_time()
    p0 = cpu_pressure_total()
    t = time.perf_counter()
    n_rep = 0
    for k in range(0, len(msgs), chunk):
        n_rep += len(ex.submit_batch(msgs[k : k + chunk]))
        n_rep += len(ex.poll())
    n_rep += len(ex.drain(None))
    dt = time.perf_counter() - t
    p1 = cpu_pressure_total()
    front = (time.process_time() - c0) / len(msgs) * 1e6
    w1, h1, m1, c1_calls = _worker_totals(ex)
    worker = (w1 - w0) / len(msgs) * 1e6 if sharded else front
    handle = (h1 - h0) / len(msgs) * 1e6 if sharded else front
    rate = len(msgs) / dt
    return {"seconds": dt, "msgs_per_s": rate, "reports": n_rep, "front_cpu_us": front if sharded else 0.0,
            "worker_cpu_us": worker, "worker_handle_cpu_us": handle,
            "front_cores": rate * front / 1e6 if sharded else 0.0, "worker_cores": rate * worker / 1e6,
            "mean_batch": (m1 - m0) / max(1, c1_calls - c0_calls) if sharded else float(chunk),
            "cpu_pressure": (p1 - p0) / 1e6 / dt if p0 is not None and p1 is not None else None}  # fmt: skip


def paced(ex, msgs: list[bytes], rate: float, sample_memory, chunk: int = 256) -> dict:
    """Messages arrive at ``rate`` messages/s (message k at t0 + k / rate); as
    Server.run reads a socket, every loop hands over what has arrived by then
    (at most ``chunk``) with submit_batch, then polls. Latency = reports back -
    arrival: in-process, the end of the submit_batch that handled it; sharded,
    the executor's submit -> reports back plus how late the submit was."""
    sharded = isinstance(ex, ShardedExecutor)
    if sharded:
        ex.latencies.clear()
    lat, lag = [], []
    memory = None
    t0 = time.perf_counter() + 0.05
    k = 0
    while k < len(msgs):
        now = time.perf_counter()
        n = min(len(msgs), int((now - t0) * rate) + 1, k + chunk) - k  # arrived by now, not yet handed over
        if n <= 0:
            if sharded:
                ex.poll()
            time.sleep(min(0.0005, max(0.0, t0 + k / rate - now)))
            continue
        due = [t0 + (k + i) / rate for i in range(n)]
        lag.extend(now - d for d in due)
        ex.submit_batch(msgs[k : k + n])
        ex.poll()
        if not sharded:
            done = time.perf_counter()
            lat.extend(done - d for d in due)
        if k <= len(msgs) // 2 < k + n:
            memory = sample_memory()
        k += n
    ex.drain(None)
    if sharded:  # submit -> reports back, plus how late the front door submitted it
        lat = [a + b for a, b in zip(list(ex.latencies)[-len(msgs) :], lag)]
    lat_ms, lag_ms = np.asarray(lat) * 1e3, np.asarray(lag) * 1e3
    return {"rate": rate, "messages": len(msgs), "p50_ms": float(np.percentile(lat_ms, 50)),
            "p99_ms": float(np.percentile(lat_ms, 99)), "front_door_lag_p99_ms": float(np.percentile(lag_ms, 99)),
            "memory": memory}  # fmt: skip


def _prepared(daemon: Daemon) -> Daemon:
    daemon.prepare()  # as serve does before "ready": not inside the first timed round
    return daemon


class NoopWorker:
    """A Ray actor that takes the batches and does nothing (Ray's own cost)."""

    def __init__(self, state: dict, daemon_kwargs: dict, feed: dict | None = None):
        pass

    def handle(self, items: list) -> list:
        return []

    def handle_chunks(self, *chunks: list) -> list:
        return []

    def ping(self) -> bool:
        return True

    def info(self) -> dict:
        return {"pid": os.getpid(), "cpu_s": time.process_time(), **memory_info()}


def _send_all(address: str, msgs: list[bytes], start: Any) -> None:
    """A sender process: PUSH pre-encoded messages as fast as ZeroMQ takes them."""
    import zmq

    ctx = zmq.Context()
    sock = ctx.socket(zmq.PUSH)
    sock.setsockopt(zmq.LINGER, 30_000)  # deliver everything, but never hang the benchmark
    sock.connect(address)
    if start.wait(120):
        for m in msgs:
            sock.send(m)
    sock.close()
    ctx.term()


def through_sockets(daemon: Daemon, executor: Any, msgs: list[bytes], n_senders: int, rounds: int = 2,
                    timeout_s: float = 120.0) -> dict:  # fmt: skip
    """The whole front door: ``serve`` (Server.run on a thread, ZeroMQ PULL in,
    PUB out) fed by ``n_senders`` processes, each pushing the pre-encoded
    messages of its share of the streams (a stream's messages from one sender:
    their order is kept). Per round: throughput = messages / (start -> every
    stream's stream_end published); CPU of this process (the front door, and
    the daemon when in-process) per message."""
    import multiprocessing as mp

    import zmq

    from torquematch.stream.harness import BackgroundDaemon

    streams = sorted({_peek(m)[0] for m in msgs})
    share = [[m for m in msgs if streams.index(_peek(m)[0]) % n_senders == i] for i in range(n_senders)]
    bg = BackgroundDaemon(daemon, executor=executor).start()
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"stream_end")
    sub.connect(bg.endpoints["pub"])
    time.sleep(0.5)  # PUB drops what is published before the subscription arrives
    spawn = mp.get_context("spawn")  # never fork a process that runs Ray
    out: list[dict] = []
    try:
        for _ in range(rounds):
            start = spawn.Event()
            procs = [spawn.Process(target=_send_all, args=(bg.endpoints["zmq_in"], part, start)) for part in share]
            for pr in procs:
                pr.start()
            time.sleep(1.5)  # the senders import and connect before the clock starts
            c0 = time.process_time()
            t0 = time.perf_counter()
            start.set()
            ended: set = set()
            deadline = t0 + timeout_s
            while len(ended) < len(streams) and time.perf_counter() < deadline:
                if sub.poll(100):
                    _, payload = sub.recv_multipart()
                    ended.add(P.decode_raw(payload).get("stream"))
            dt = time.perf_counter() - t0
            cpu = time.process_time() - c0
            for pr in procs:
                pr.join(10)
                if pr.is_alive():
                    pr.terminate()
            out.append({"msgs_per_s": len(msgs) / dt, "seconds": dt, "complete": len(ended) == len(streams),
                        "front_cpu_us": cpu / len(msgs) * 1e6})  # fmt: skip
    finally:
        sub.close(0)
        ctx.term()
        bg.stop()
    return {"rounds": out, "senders": n_senders, "msgs_per_s_median": float(np.median([r["msgs_per_s"] for r in out])),
            "front_cpu_us_median": float(np.median([r["front_cpu_us"] for r in out])),
            "complete": all(r["complete"] for r in out)}  # fmt: skip


def verdict(n_workers: int, r: dict) -> str:
    """Which resource bounded a saturation round: a full core (the front door's
    or the workers'), the machine (our processes waited for a core: CPU
    pressure high), or our own pipeline (cores free, nobody waiting: the
    workers idle between batches)."""
    if n_workers == 0:
        full, could = r["worker_cores"] > 0.85, 1
    else:
        if r["front_cores"] > 0.85:
            return "front door bound (its one core is full)"
        full, could = r["worker_cores"] / n_workers > 0.85, min(os.cpu_count() or 1, n_workers)
    got = r["front_cores"] + r["worker_cores"]
    if full:
        return f"workers bound (their core(s) full: {r['worker_cores']:.2f})"
    pressure = r.get("cpu_pressure")
    why = f"CPU pressure {pressure:.0%}" if pressure is not None else "CPU pressure unknown"
    if pressure is not None and pressure < 0.2:
        return f"pipeline: {got:.2f} cores used of {could}, {why} (workers wait for batches)"
    return f"starved: {got:.2f} cores used of {could}, {why} (other load, or ours outnumbering the cores)"


def main() -> int:
    t_start = time.perf_counter()
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--index", default=None, help="index to serve (default: the demo's sample index)")
    ap.add_argument("--work", default="/tmp/torquematch_bench_ray", help="where the sample index is built")
    ap.add_argument("--streams", type=int, default=4)
    ap.add_argument("--clips", type=int, default=4, help="dg clips each stream plays, one after another")
    ap.add_argument("--repeat", type=int, default=5, help="saturation rounds per configuration, interleaved (median)")
    ap.add_argument("--load", type=float, default=0.5, help="paced load, fraction of the slowest saturation rate")
    ap.add_argument("--paced-s", type=float, default=6.0, help="seconds of paced sending per configuration")
    ap.add_argument(
        "--batch", type=int, default=RAY_BATCH_MAX, help="ShardedExecutor batch_max (messages per worker call)"
    )
    ap.add_argument(
        "--before-batch",
        type=int,
        default=64,
        help="also run Ray x1 with this batch_max (the setting before 256; 0: skip)",
    )
    ap.add_argument(
        "--private",
        type=int,
        default=1,
        help="also run Ray x1 with the index copied into the worker (private_index; 0: skip)",
    )
    ap.add_argument("--senders", type=int, default=2, help="sender processes of the through-sockets run (0: skip it)")
    ap.add_argument("--json", default=None, metavar="OUT")
    args = ap.parse_args()
    print("machine:", machine(), flush=True)
    print("before:", load_line(), flush=True)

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
        f"{len(msgs)} messages ({n_frames} frames at 120 Hz, pre-encoded) on {args.streams} streams",
        flush=True,
    )

    t = time.perf_counter()
    for m in msgs:
        _peek(m)
    peek_us = (time.perf_counter() - t) / len(msgs) * 1e6

    import ray

    t = time.perf_counter()
    # 6 logical CPUs: every configuration's actors (1 CPU each) exist side by side, idle when not measured
    ray.init(num_cpus=6, include_dashboard=False, log_to_driver=False)
    init_s = time.perf_counter() - t
    results: dict = {"machine": machine(), "load_before": load_line(), "index": str(index_path),
                     "n_poses": index.n_poses, "messages": len(msgs), "frames": n_frames, "streams": args.streams,
                     "ray_init_s": init_s, "peek_us": peek_us, "index_arrays_mb": arrays_mb, "batch_max": args.batch,
                     "configs": {}}  # fmt: skip

    makers = {
        "in-process": (0, lambda: InProcessExecutor(_prepared(Daemon(index)))),
        "ray x1": (1, lambda: ray_executor(index, 1, batch_max=args.batch)),
        "ray x2": (2, lambda: ray_executor(index, 2, batch_max=args.batch)),
    }
    if args.before_batch:
        makers[f"ray x1 b{args.before_batch}"] = (1, lambda: ray_executor(index, 1, batch_max=args.before_batch))
    if args.private:  # the index copied into the worker's memory instead of mapped from the object store
        makers["ray x1 private"] = (1, lambda: ray_executor(index, 1, batch_max=args.batch, private_index=True))
    executors, setup = {}, {}
    for name, (_, make) in makers.items():
        t = time.perf_counter()
        executors[name] = make()
        setup[name] = time.perf_counter() - t
    rounds: dict = {name: [] for name in makers}
    try:
        for ex in executors.values():  # warm-up, not timed: first-call costs (kd-tree queries, caches, imports)
            saturation(ex, msgs[: len(msgs) // 3])
            ex.close_all()
        for r in range(args.repeat):  # interleaved: the machine's load drifts, each round sees the same drift
            for name, ex in executors.items():
                rounds[name].append(saturation(ex, msgs))
            print(f"round {r + 1}: " + ", ".join(f"{n} {v[-1]['msgs_per_s']:.0f}" for n, v in rounds.items())
                  + " msg/s", flush=True)  # fmt: skip
        medians = {n: float(np.median([x["msgs_per_s"] for x in v])) for n, v in rounds.items()}
        rate = args.load * min(medians.values())
        n_paced = max(50, min(len(msgs), int(rate * args.paced_s)))
        print("\nsaturation msg/s median (range) | CPU us per message: front door, workers (of it in handle) | "
              "cores got: front door, workers | messages per worker call | bounded by", flush=True)  # fmt: skip
        for name in executors:
            n_workers = makers[name][0]
            med_round = sorted(rounds[name], key=lambda x: x["msgs_per_s"])[len(rounds[name]) // 2]
            sat = [x["msgs_per_s"] for x in rounds[name]]
            front_us = float(np.median([x["front_cpu_us"] for x in rounds[name]]))
            worker_us = float(np.median([x["worker_cpu_us"] for x in rounds[name]]))
            handle_us = float(np.median([x["worker_handle_cpu_us"] for x in rounds[name]]))
            cores = f"{med_round['front_cores']:.2f}, {med_round['worker_cores']:.2f}"
            cpu = f"{front_us:5.1f}, {worker_us:6.1f} ({handle_us:6.1f})"
            print(f"{name:14s} {medians[name]:5.0f} ({min(sat):.0f}-{max(sat):.0f}) | {cpu} | {cores} | "
                  f"{med_round['mean_batch']:5.1f} | {verdict(n_workers, med_round)}", flush=True)  # fmt: skip
            results["configs"][name] = {"workers": n_workers, "setup_s": setup[name], "rounds": rounds[name],
                                        "saturation_median": medians[name], "front_cpu_us_per_msg": front_us,
                                        "worker_cpu_us_per_msg": worker_us, "worker_handle_cpu_us_per_msg": handle_us,
                                        "verdict": verdict(n_workers, med_round)}  # fmt: skip
        print(f"\npaced at {rate:.0f} msg/s ({args.load:g} x the slowest saturation), {n_paced} messages each:",
              flush=True)  # fmt: skip
        for name, ex in executors.items():
            if isinstance(ex, ShardedExecutor):

                def mem(ex=ex):
                    return ex.worker_info()
            else:

                def mem():
                    return [{"pid": os.getpid(), **memory_info()}]

            pac = paced(ex, msgs[:n_paced], rate, mem)
            ex.close_all()  # the paced prefix leaves its streams open
            results["configs"][name]["paced"] = pac
            w = pac["memory"] or []
            print(f"{name:14s} setup {setup[name]:4.1f} s | latency p50 {pac['p50_ms']:6.2f} ms p99 "
                  f"{pac['p99_ms']:7.2f} ms (front-door lag p99 {pac['front_door_lag_p99_ms']:.2f} ms) | "
                  + ("per worker" if isinstance(ex, ShardedExecutor) else "whole process")
                  + " RSS " + ", ".join(f"{x.get('rss_mb', 0):.0f}" for x in w) + " MB, private "
                  + ", ".join(f"{x.get('private_mb', 0):.0f}" for x in w) + " MB", flush=True)  # fmt: skip
    finally:
        for ex in executors.values():
            ex.close()
    c = results["configs"]
    speedup = c["ray x2"]["saturation_median"] / c["ray x1"]["saturation_median"]
    results["speedup_2_over_1"] = speedup
    # what the CPU figures allow on this machine's cores, whatever the load did to the wall clock
    x1_us = c["ray x1"]["front_cpu_us_per_msg"] + c["ray x1"]["worker_cpu_us_per_msg"]
    x2_w, x2_f = c["ray x2"]["worker_cpu_us_per_msg"], c["ray x2"]["front_cpu_us_per_msg"]
    cores = os.cpu_count() or 1
    ceiling_1 = 1e6 / max(c["ray x1"]["worker_cpu_us_per_msg"], c["ray x1"]["front_cpu_us_per_msg"])
    ceiling_2 = min(2e6 / x2_w, 1e6 / max(x2_f, 1e-9), cores * 1e6 / (x2_w + x2_f))
    print(
        f"\nray x2 / ray x1 saturation: {speedup:.2f}x measured (goal >= 1.7x); ray x1 / in-process "
        f"{c['ray x1']['saturation_median'] / c['in-process']['saturation_median']:.2f}x. From the CPU figures on "
        f"{cores} free cores: ray x1 <= {ceiling_1:.0f} msg/s, ray x2 <= {ceiling_2:.0f} msg/s "
        f"({ceiling_2 / ceiling_1:.2f}x)",
        flush=True,
    )
    results["cpu_ceiling_msgs_per_s"] = {"ray x1": ceiling_1, "ray x2": ceiling_2}
    if "ray x1 private" in c:  # the read-only mapping's cost, if any: the same worker with its own copy
        pv = c["ray x1 private"]
        print(f"index copied into the worker (private_index): inside handle {pv['worker_handle_cpu_us_per_msg']:.0f} "
              f"us per message against {c['ray x1']['worker_handle_cpu_us_per_msg']:.0f} us mapped; its private "
              "memory: see the paced table", flush=True)  # fmt: skip

    # the whole front door: ZeroMQ in, Server.run, PUB out, fed by sender processes
    if args.senders > 0:
        print(f"\nthrough sockets (serve on a thread, {args.senders} sender processes, pre-encoded messages):",
              flush=True)  # fmt: skip
        results["sockets"] = {}
        for name, n_workers in (("in-process", 0), ("ray x2", 2)):
            ex = ray_executor(index, n_workers, batch_max=args.batch) if n_workers else None
            try:
                res = through_sockets(_prepared(Daemon(index)), ex, msgs, args.senders)
            finally:
                if ex is not None:
                    ex.close()
            results["sockets"][name] = res
            rates = ", ".join(f"{r['msgs_per_s']:.0f}" for r in res["rounds"])
            warn = "" if res["complete"] else " (INCOMPLETE: timed out)"
            who = "front door" if n_workers else "front door and daemon"
            print(f"{name:14s} {res['msgs_per_s_median']:6.0f} msg/s median ({rates}){warn}; this process ({who}) "
                  f"{res['front_cpu_us_median']:.0f} us CPU per message", flush=True)  # fmt: skip

    # Ray's own cost per message: no-op workers, same messages, same batching
    over = {}
    for batch, subset in ((1, msgs[:1000]), (args.batch, msgs)):
        ex = ShardedExecutor(RayBackend(index, 1, worker_cls=NoopWorker), index, batch_max=batch, max_inflight=2)
        try:
            best = max(saturation(ex, subset)["msgs_per_s"] for _ in range(max(1, min(args.repeat, 2))))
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
    in_us = c["in-process"]["worker_cpu_us_per_msg"]
    results["overhead"] = {"us_per_msg_by_batch": over, "round_trip_ms": rtt_ms, "peek_us": peek_us,
                           "ray_x1_cpu_minus_in_process_us": x1_us - in_us}  # fmt: skip
    before = f"ray x1 b{args.before_batch}"
    if before in c:  # the same figures with the batch_max used before (the per-worker slowdown's cause)
        b_us = c[before]["front_cpu_us_per_msg"] + c[before]["worker_cpu_us_per_msg"]
        results["overhead"]["ray_x1_before_cpu_minus_in_process_us"] = b_us - in_us
        print(
            f"before (batch_max {args.before_batch}): ray x1 {c[before]['saturation_median']:.0f} msg/s = "
            f"{c[before]['saturation_median'] / c['in-process']['saturation_median']:.2f}x in-process; CPU per "
            f"message (front + worker) {b_us:.0f} us: {b_us - in_us:+.0f} us vs in-process (worker inside handle "
            f"{c[before]['worker_handle_cpu_us_per_msg']:.0f} us, batch_max {args.batch}: "
            f"{c['ray x1']['worker_handle_cpu_us_per_msg']:.0f} us, in-process {in_us:.0f} us)",
            flush=True,
        )
    print(
        f"Ray's own cost per message: {over[args.batch]:.1f} us wall through no-op workers in batches of "
        f"{args.batch} ({over[1]:.0f} us unbatched; routing peek {peek_us:.1f} us of it); one call round trip "
        f"{rtt_ms:.2f} ms; CPU per message ray x1 (front + worker) {x1_us:.0f} us vs in-process {in_us:.0f} us: "
        f"{x1_us - in_us:+.0f} us; ray.init {init_s:.1f} s",
        flush=True,
    )
    ray.shutdown()
    results["load_after"] = load_line()
    results["wall_s"] = time.perf_counter() - t_start
    print("after:", results["load_after"], f"; benchmark wall time {results['wall_s']:.0f} s", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
