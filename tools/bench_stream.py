#!/usr/bin/env python
"""Streaming benchmark on real data: codec cost, per-frame latency (frame in
to report out, through ZeroMQ, daemon in its own process), frames per second
one core sustains, and how both grow with index size and number of streams.

Indexes are built from HDM05 (../shared/data/hdm05, else data/sample/hdm05):
actor bd; bd + bk; bd + bk + dg. Queries are actor dg's clips at 120 Hz.

    .venv/bin/python tools/bench_stream.py [--seconds 10] [--work DIR] [--quick]
        [--streams 1,8,32,64] [--latency-streams 8] [--indexes bd,bd+bk+dg]

Throughput: feature frames per second one core sustains at saturation, in
process (``Daemon.handle_batch`` over batches of at most ``--batch`` messages,
what the server's poll loop hands it; ``Daemon.handle_bytes`` per message where
the daemon has no batches), and through ZeroMQ (every stream pushed flat out to
a daemon process), with 1, 8, 32 and 64 streams of different dg clips. CPU
seconds of this process are printed beside wall seconds: the machine is shared.

Latency: the daemon runs with --debug-features, so every feature frame gives
a ``features`` report, published after the matcher handled that frame; the
latency of feature frame k is its arrival at the subscriber minus the send
time of the input frame that completed it (capture time t0 + max(k + lag, 2 lag) / rate,
the feature filter's inherent lag of ``lag`` frames is not counted: it is
capture time, reported separately). Clients send at real time (120 Hz per
stream) so queueing shows only when the daemon cannot keep up. With
``--debug-timing`` on the daemon, each frame's latency is split into its
wait in the socket, the daemon's work, the time its report was held and the
delivery to the subscriber; the sender's own slip, the p99 per second of the
run and the daemon's histograms (health ``timing``: poll batches, phases, GC
pauses) are printed beside (``bench_latency``). Frames start once every
stream has opened and the compiled SPRING kernel is in: start-up is not in
the figures (``settle=False`` puts it back).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

# As the CLI (serve) does, before numpy loads: one BLAS thread. A BLAS pool on 2 shared cores
# doubled the CPU time of the in-process throughput (catch-up replays are small matrix products);
# OPENBLAS_NUM_THREADS=2 in the environment measures that way again.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tools.machine import machine  # noqa: E402
from torquematch.index.io import load_motion  # noqa: E402
from torquematch.stream import protocol as P  # noqa: E402
from torquematch.stream.replay import stream_messages  # noqa: E402


def data_dir() -> Path:
    shared = Path(os.environ.get("TORQUEMATCH_SHARED_DATA", REPO.parent / "shared" / "data")) / "hdm05"
    return shared if shared.is_dir() else REPO / "data" / "sample" / "hdm05"


def build(work: Path, actors: tuple[str, ...], folder: Path) -> Path:
    from torquematch.index.build import build_index
    from torquematch.index.features import FeatureConfig

    out = work / f"hdm05_{'_'.join(actors)}.tqm"
    if not out.is_file():
        files = sorted(str(p) for a in actors for p in folder.glob(f"HDM_{a}_*.amc"))
        t = time.perf_counter()
        build_index(files, out, FeatureConfig(), progress=None)
        print(f"  built {out.name} from {len(files)} clips in {time.perf_counter() - t:.1f} s", flush=True)
    return out


def pct(x: list[float], q: float) -> float:
    x = np.asarray(x, dtype=np.float64)
    return float(np.percentile(x, q)) if x.size else float("nan")


# --------------------------------------------------------------------------- codec


def bench_codec(clip) -> None:
    sk = clip.skeleton
    hello = P.parse_hello(P.decode_raw(P.encode(P.hello_message("b", sk, clip.length_unit_m))))
    root = clip.local_positions_m[0, 0] / clip.length_unit_m
    msg = P.frame_message("b", 1, 0.5, root_pos=root, rotations=clip.local_rotations[0])
    n = 20000
    t = time.perf_counter()
    for _ in range(n):
        data = P.encode(msg)
    enc = (time.perf_counter() - t) / n
    t = time.perf_counter()
    for _ in range(n):
        obj = P.decode_raw(data)
        P.parse_envelope(obj)
        P.parse_frame(obj, hello)
    dec = (time.perf_counter() - t) / n
    ch = np.zeros(hello.layout.n_channels)
    cmsg = P.frame_message("b", 1, 0.5, channels=ch)
    cdata = P.encode(cmsg)
    t = time.perf_counter()
    for _ in range(n):
        obj = P.decode_raw(cdata)
        P.parse_frame(obj, hello)
    cdec = (time.perf_counter() - t) / n
    print(
        f"codec, {sk.n_joints}-joint frame ({len(data)} bytes rotations form, {len(cdata)} bytes channels form): "
        f"encode {enc * 1e6:.1f} us, decode+validate {dec * 1e6:.1f} us (channels form {cdec * 1e6:.1f} us)"
    )


# --------------------------------------------------------------------------- in-process throughput


def _stream_bytes(clips: list, n_streams: int, seconds: float) -> list[list[bytes]]:
    """Per stream the encoded hello + frames (no end) of ``seconds`` of capture:
    stream i plays the clips from clip i on (streams differ), one after another."""
    out = []
    for i in range(n_streams):
        order = clips[i % len(clips) :] + clips[: i % len(clips)]
        ms = []
        # no periodic hello (it would look like the next take's): a hello after
        # the first one means another skeleton, so one take per stream ends there
        for m in stream_messages(order, f"s{i}", hello_every_s=None):
            if m["type"] == "end" or (m["type"] == "frame" and m["t"] >= seconds):
                break
            if m["type"] == "hello" and ms:
                break
            ms.append(m)
        out.append([P.encode(m) for m in ms])
    return out


def _daemon(db: Path, **kw):
    from torquematch.index.store import load_index
    from torquematch.stream.daemon import Daemon

    index = load_index(str(db))
    d = Daemon(index, **kw)
    d.prepare()  # the shared matcher model outside the timing
    return index, d


def bench_throughput(db: Path, clips: list, n_streams: int, seconds: float, batch: int) -> dict:
    """Feature frames per second one core sustains in process (no sockets),
    n_streams interleaved frame by frame, handled in batches of ``batch``
    messages (``handle_batch``; per message ``handle_bytes`` if the daemon has
    no batches or batch is 1); and the processing time per batch, s."""
    _index, d = _daemon(db)
    per = _stream_bytes(clips, n_streams, seconds)
    for s in per:  # open streams outside the timing (feature bank set-up)
        d.handle_bytes(s[0])
    seq = [b for group in zip(*[s[1:] for s in per]) for b in group]
    handle_batch = getattr(d, "handle_batch", None) if batch > 1 else None
    chunks = [seq[i : i + batch] for i in range(0, len(seq), batch)] if handle_batch else [[b] for b in seq]
    per_chunk = np.empty(len(chunks))
    t, c = time.perf_counter(), time.process_time()
    for i, chunk in enumerate(chunks):
        t1 = time.perf_counter()
        handle_batch(chunk) if handle_batch else d.handle_bytes(chunk[0])
        per_chunk[i] = time.perf_counter() - t1
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    n_features = sum(st.features_out for st in d.streams.values())
    return {"input_fps": len(seq) / wall, "feature_fps": n_features / wall, "feature_fps_cpu": n_features / cpu,
            "wall_s": wall, "cpu_s": cpu, "features": n_features, "per_chunk": per_chunk,
            "batched": handle_batch is not None}  # fmt: skip


def _index_rate_hz(db: Path) -> float:
    """The feature rate an index file was built at (its metadata member only, not its arrays)."""
    from torquematch.index.validate import parse_metadata

    with np.load(db, allow_pickle=False) as npz:
        rate = parse_metadata(db, npz["metadata"]).get("feature_config", {}).get("rate_hz")
    if not isinstance(rate, (int, float)) or not rate > 0:
        raise RuntimeError(f"{db}: no feature rate in its metadata ({rate!r})")
    return float(rate)


def _start_serve(db: Path, extra: list[str], python: str | None = None, jsonl: bool = True):
    """A ``serve`` process on free loopback ports; its ready report (``jsonl``: the ready line and
    every report as JSON lines on its stdout, drained by a thread here; else the ready line's text,
    and ``rate_hz`` the default feature rate)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    serve = subprocess.Popen(
        [python or sys.executable, "-m", "torquematch.stream.cli", "serve", "--index", str(db), "--zmq-in", "tcp://127.0.0.1:0",
         "--pub", "tcp://127.0.0.1:0", "--no-vmc", *(["--jsonl"] if jsonl else []), "--quiet", *extra],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    line = serve.stdout.readline()
    if jsonl:
        ready = json.loads(line)
    else:  # "torquematch serve: ready zmq_in=ADDR pub=ADDR ..."
        if "ready" not in line:
            raise RuntimeError(f"serve did not start: {line!r}")
        ready = dict(w.split("=", 1) for w in line.split("ready", 1)[1].split())
        ready["rate_hz"] = _index_rate_hz(db)
    threading.Thread(target=lambda: [None for _ in serve.stdout], daemon=True).start()  # drain jsonl
    serve.log = []  # its stderr lines (--quiet: warnings, e.g. --debug-timing's slow batches)
    threading.Thread(target=lambda: [serve.log.append(line) for line in serve.stderr], daemon=True).start()
    return serve, ready


def _proc_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` so far (Linux /proc; None elsewhere)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _stop_serve(serve) -> None:
    serve.send_signal(signal.SIGTERM)
    try:
        serve.wait(60)
    except subprocess.TimeoutExpired:
        serve.kill()


def bench_saturation_zmq(db: Path, clips: list, n_streams: int, seconds: float) -> dict:
    """Feature frames per second of a daemon process fed flat out through
    ZeroMQ: every stream's frames pushed as fast as the socket takes them; the
    daemon's ``features`` reports counted at a subscriber, rate = feature
    frames / (last report - first frame sent)."""
    import zmq

    serve, ready = _start_serve(db, ["--debug-features"])
    try:
        ctx = zmq.Context.instance()
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.SUBSCRIBE, b"features")
        sub.setsockopt(zmq.RCVHWM, 10_000_000)
        sub.connect(ready["pub"])
        push = ctx.socket(zmq.PUSH)
        push.setsockopt(zmq.SNDHWM, 10_000_000)
        push.connect(ready["zmq_in"])
        per = _stream_bytes(clips, n_streams, seconds)
        for s in per:
            push.send(s[0])
        time.sleep(1.0)  # hellos handled, subscription up
        seq = [b for group in zip(*[s[1:] for s in per]) for b in group]
        lag = 3
        expect = sum(max(0, (len(s) - 1) // 4 - lag) for s in per)  # 120 Hz in, 30 Hz out, minus the lag
        got, last = 0, 0.0
        t0 = time.perf_counter()
        for b in seq:
            push.send(b)
        deadline = time.perf_counter() + 300
        while got < expect and time.perf_counter() < deadline:
            if sub.poll(2000):
                sub.recv_multipart()
                got += 1
                last = time.perf_counter()
            elif got and time.perf_counter() - last > 10:
                break
        push.close(0)
        sub.close(0)
    finally:
        _stop_serve(serve)
    return {"feature_fps": got / max(last - t0, 1e-9), "received": got, "expected": expect, "wall_s": last - t0}


# --------------------------------------------------------------------------- latency over sockets


def bench_latency(
    db: Path,
    clips: list,
    n_streams: int,
    seconds: float,
    extra: list[str] | None = None,
    python: str | None = None,
    timing: bool = True,
    phase: str = "sync",
    settle: bool = True,
    client_gc: str = "frozen",
    jsonl: bool = False,
) -> dict:
    """p50/p99/max frame in -> ``features`` report out through ZeroMQ, ``n_streams``
    clients at real time (120 Hz each) against a ``serve`` process. The daemon
    runs with ``--debug-timing``, so every feature frame's latency splits into
    (all ``time.monotonic()``, one clock for both processes):

    * ``wait``: sent -> the daemon read its input frame (queued in the socket
      while the daemon worked on earlier polls),
    * ``daemon``: read -> this stream's matcher done (the batch's features,
      its kNN, the matchers of the streams before it in the batch, its own),
    * ``held``: matcher done -> published (the rest of the batch's work, when
      reports are published at the end of the batch),
    * ``deliver``: published -> received here (PUB/SUB and this process's
      receiver thread being scheduled).

    The sender's slip (actual minus scheduled send time, the client's own
    lateness on a busy machine) is measured apart: latency counts from the
    actual send. Also returned: ``breakdown`` (those parts at p50 and p99 and
    their means over the frames at or above the p99 latency), ``by_second``
    (p99 per second of the run) and the daemon's last ``health`` report's
    ``timing`` (its poll-batch histograms and GC pauses). ``extra``: more
    ``serve`` options; ``python``: the interpreter that runs ``serve`` (another
    checkout's venv, for a before/after run with this same client);
    ``timing=False``: without ``--debug-timing`` (a tree that lacks it: no parts).

    ``phase``: "sync" (default), every stream's frame f sent at the same
    instant, as from one capture system's clock: every stream's feature frame
    falls on the same input frame, so the daemon gets all of them at once (the
    worst case); "spread": stream i runs ``i mod 4`` input frames (of 8.3 ms)
    behind stream 0, as independent senders fall, so the feature frames are
    spread over the 4 input frames of a feature period.

    ``settle``: before the first frame, wait until every stream's
    ``stream_start`` came back and the daemon's health report says the
    compiled SPRING kernel is in (at most 15 s; how long it took is returned
    as ``settle_s``), so that the figures are the steady state's; False (the
    old way): frames 0.5 s after the hellos, the start-up in the figures.

    ``client_gc``: "frozen" (default): this client's own collector is frozen and off while the
    frames are sent (its ~10^4 decoded messages made every full collection of the receiver's
    process a pause of its own, counted as ``deliver``); "python": as it is (the old way). The
    client's pauses in the window are returned (``client_gc``), and the daemon's collections
    in the window (``daemon_gc_in_window``, from its health reports). ``jsonl``: the daemon
    also prints every report as a JSON line, drained by this client (the old way; the
    latency is the PUB path's either way)."""
    import zmq

    if phase not in ("sync", "spread"):
        raise ValueError(f"phase must be 'sync' or 'spread', got {phase!r}")
    if client_gc not in ("frozen", "python"):
        raise ValueError(f"client_gc must be 'frozen' or 'python', got {client_gc!r}")
    import gc

    from torquematch.stream.timing import GcTimer

    opts = ["--debug-features", *(["--debug-timing"] if timing else []), "--health", "1", *(extra or [])]
    serve, ready = _start_serve(db, opts, python, jsonl=jsonl)
    client_timer = GcTimer()
    gc_was_enabled = gc.isenabled()
    clock = time.monotonic  # the daemon's t_read/t_done/t_out are time.monotonic() too
    try:
        ctx = zmq.Context.instance()
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.SUBSCRIBE, b"features")
        sub.setsockopt(zmq.SUBSCRIBE, b"health")
        sub.setsockopt(zmq.SUBSCRIBE, b"stream_start")
        sub.setsockopt(zmq.RCVHWM, 1000000)
        sub.connect(ready["pub"])
        time.sleep(0.5)
        rate = float(ready["rate_hz"])
        from torquematch.index.features import FeatureConfig

        lag = FeatureConfig().lag_frames
        # one long stream per client: the dg clips one after another, cut to `seconds`
        msgs = {f"s{i}": [P.decode_raw(b) for b in s] for i, s in enumerate(_stream_bytes(clips, n_streams, seconds))}
        sent: dict[tuple[str, int], float] = {}  # (stream, input index) -> wall time
        slip: list[float] = []  # actual - scheduled send time, s
        recv: list[tuple[str, int, float, tuple]] = []
        health: list[dict] = []
        started: set[str] = set()
        stop = threading.Event()

        def receive() -> None:
            while not stop.is_set():
                if sub.poll(50):
                    topic, payload = sub.recv_multipart()
                    now = clock()
                    r = P.decode_raw(payload)
                    if topic == b"health":
                        r["received_s"] = now
                        health.append(r)
                        continue
                    if topic == b"stream_start":
                        started.add(r["stream"])
                        continue
                    stamps = (r.get("t_read"), r.get("t_done"), r.get("t_out"))
                    recv.append((r["stream"], int(r["frame_index"]), now, stamps))

        th = threading.Thread(target=receive, daemon=True)
        th.start()
        push = ctx.socket(zmq.PUSH)
        push.connect(ready["zmq_in"])
        t_hello = clock()
        for ms in msgs.values():
            push.send(P.encode(ms[0]))
        time.sleep(0.5)
        if settle:

            def kernel_in() -> bool:  # no timing field (an older tree): nothing to wait for
                t = (health[-1].get("timing") if health else None) or {"kernel": {"compiled": True}}
                return bool(t.get("kernel", {}).get("compiled", True))

            while clock() - t_hello < 15 and (len(started) < len(msgs) or not kernel_in()):
                time.sleep(0.05)
        settle_s = clock() - t_hello
        encoded = {sid: [P.encode(m) for m in ms[1:]] for sid, ms in msgs.items()}
        n = min(len(v) for v in encoded.values())
        start = clock() + 0.1
        step = int(round(120.0 / rate))
        offset = {sid: (i % step if phase == "spread" else 0) for i, sid in enumerate(encoded)}
        schedule = sorted((f + offset[sid], i, sid, f) for i, sid in enumerate(encoded) for f in range(n))
        # CPU over the sending window, of the daemon and of this client (sender, receiver and the pipe
        # drains): on 2 shared cores the client's share is the benchmark's own distortion
        if client_gc == "frozen":
            gc.collect()
            gc.freeze()
            gc.disable()
        client_timer.install()
        cpu0 = (_proc_cpu_s(serve.pid), time.process_time(), clock())
        span: dict[int, list[float]] = {}  # send slot -> [first, last] send time (how long a burst took to send)
        for slot, _i, sid, f in schedule:
            due = start + slot / 120.0
            wait = due - clock()
            if wait > 0:
                time.sleep(wait)
            sent[(sid, f)] = now = clock()  # stamped before the send: a GIL switch must not shorten it
            slip.append(now - due)
            push.send(encoded[sid][f])
            span.setdefault(slot, [now, now])[1] = now
        deadline = clock() + 30
        expect = n_streams * (int(n / 120.0 * rate) - lag - 1)
        while len(recv) < expect and clock() < deadline:
            time.sleep(0.05)
        cpu1 = (_proc_cpu_s(serve.pid), time.process_time(), clock())
        client_timer.uninstall()
        if gc_was_enabled:
            gc.enable()
        gc.unfreeze()
        time.sleep(1.2)  # one more health report, after the last frame
        stop.set()
        th.join(2)
        push.close(0)
        sub.close(0)
    finally:
        client_timer.uninstall()
        if gc_was_enabled:
            gc.enable()
        gc.unfreeze()  # also when the run failed: the caller's collector as it was
        _stop_serve(serve)
    lat, parts, when = [], [], []
    for sid, k, now, (t_read, t_done, t_out) in recv:
        # the input frame whose arrival completed feature frame k (the first
        # full window, 2 lag + 1 frames, also completes frames 0 .. lag)
        f = max(k + lag, 2 * lag) * step
        if (sid, f) in sent:
            t_sent = sent[(sid, f)]
            lat.append(now - t_sent)
            when.append(t_sent - start)
            if None not in (t_read, t_done, t_out):
                parts.append((t_read - t_sent, t_done - t_read, t_out - t_done, now - t_out))
            else:
                parts.append((np.nan,) * 4)
    lat_a, parts_a, when_a = np.asarray(lat), np.asarray(parts).reshape(-1, 4), np.asarray(when)
    reads = _burst_reads(recv, sent, lag, step, offset)
    late_read = np.asarray([reads["late"].get((sid, k), False) for sid, k, _, _ in recv if
                            (sid, max(k + lag, 2 * lag) * step) in sent], dtype=bool)  # fmt: skip
    names = ("wait", "daemon", "held", "deliver")
    breakdown: dict = {}
    if lat_a.size:
        tail = lat_a >= np.percentile(lat_a, 99)
        for j, name in enumerate(names):
            col = parts_a[:, j]
            ok = np.isfinite(col)
            breakdown[name] = {
                "p50_ms": pct(col[ok], 50) * 1e3,
                "p99_ms": pct(col[ok], 99) * 1e3,
                "tail_mean_ms": float(np.nanmean(col[tail])) * 1e3 if (tail & ok).any() else float("nan"),
            }
        breakdown["tail_frames"] = int(tail.sum())
        if late_read.size == tail.size:  # the tail's frames that were not read with the first of their burst
            breakdown["tail_late_read"] = float(late_read[tail].mean())
        breakdown["tail_mean_ms"] = float(lat_a[tail].mean()) * 1e3
    by_second = [round(pct(lat_a[(when_a >= s) & (when_a < s + 1)], 99) * 1e3, 1) for s in range(int(np.ceil(seconds)))]
    timing = next((h.get("timing") for h in reversed(health) if h.get("timing")), None)
    if timing is not None:  # when the compiled SPRING kernel came in: the first health report that has it
        first = next((h.get("received_s") for h in health if (h.get("timing") or {}).get("kernel", {}).get("compiled")),
                     None)  # fmt: skip
        timing["kernel_in_at_s"] = None if first is None else round(first - start, 2)

    # the daemon's collections while frames were sent: its cumulative counts, the last health report
    # before the first frame and the first one after the last (reports every second)
    def gc_counts(h: dict | None) -> dict:
        g = ((h or {}).get("timing") or {}).get("gc") or {}
        return {k: v.get("n", 0) for k, v in g.items()}

    before = next((h for h in reversed(health) if h.get("received_s", 0) <= start), None)
    after = next((h for h in health if h.get("received_s", 0) >= cpu1[2]), health[-1] if health else None)
    c0, c1 = gc_counts(before), gc_counts(after)
    return {
        "n": len(lat),
        "p50_ms": pct(lat, 50) * 1e3,
        "p99_ms": pct(lat, 99) * 1e3,
        "max_ms": max(lat) * 1e3 if lat else float("nan"),
        "received": len(recv),
        "expected": expect,
        "settle_s": settle_s,
        "streams_started": len(started),
        "daemon_gc_in_window": {k: v - c0.get(k, 0) for k, v in c1.items()} if before is not None else None,
        "client_gc": client_timer.summary(),
        "daemon_cpu_share": None if None in (cpu0[0], cpu1[0]) else (cpu1[0] - cpu0[0]) / (cpu1[2] - cpu0[2]),
        "client_cpu_share": (cpu1[1] - cpu0[1]) / (cpu1[2] - cpu0[2]),
        "slip_p50_ms": pct(slip, 50) * 1e3,
        "slip_p99_ms": pct(slip, 99) * 1e3,
        "slip_max_ms": max(slip) * 1e3 if slip else float("nan"),
        "send_span_p50_ms": pct([b - a for a, b in span.values()], 50) * 1e3,
        "send_span_p99_ms": pct([b - a for a, b in span.values()], 99) * 1e3,
        "breakdown": breakdown,
        "burst_reads": reads["hist"],
        "split_first_read": reads["first"],
        "by_second": by_second,
        "timing": timing,
        "slow_batches": [line.split("slow batch: ", 1)[1].strip() for line in serve.log if "slow batch: " in line],
    }


def _burst_reads(recv: list, sent: dict, lag: int, step: int, offset: dict) -> dict:
    """How the daemon read each burst: the feature frames whose input frames
    were sent in one 120 Hz slot (all streams' with phase "sync") and the poll
    reads they came in (their ``t_read`` stamps more than 1 ms apart: another
    read, after a batch was computed). ``hist``: {reads: bursts};
    ``late``: (stream, feature frame) -> read after its burst's first read."""
    bursts: dict[int, list[tuple[float, str, int]]] = {}
    for sid, k, _now, (t_read, _d, _o) in recv:
        f = max(k + lag, 2 * lag) * step
        if t_read is not None and (sid, f) in sent:
            bursts.setdefault(f + offset[sid], []).append((t_read, sid, k))
    hist: dict[int, int] = {}
    first: dict[int, int] = {}  # split bursts by the number of frames in their first read
    late: dict[tuple[str, int], bool] = {}
    for items in bursts.values():
        items.sort()
        n = 1
        for j, (t, sid, k) in enumerate(items):
            if j and t - items[j - 1][0] > 1e-3:
                n += 1
                if n == 2:
                    first[j] = first.get(j, 0) + 1
            late[(sid, k)] = n > 1
        hist[n] = hist.get(n, 0) + 1
    return {"hist": dict(sorted(hist.items())), "first": dict(sorted(first.items())), "late": late}


def latency_lines(r: dict) -> list[str]:
    """bench_latency's breakdown as printable lines."""
    b = r.get("breakdown") or {}
    out = [
        f"    frames from {r['settle_s']:.2f} s after the hellos ({r['streams_started']} stream_start back); "
        f"sender slip p50/p99/max {r['slip_p50_ms']:.2f}/{r['slip_p99_ms']:.2f}/{r['slip_max_ms']:.1f} ms; "
        f"one slot's frames sent within p50/p99 {r.get('send_span_p50_ms', float('nan')):.2f}/"
        f"{r.get('send_span_p99_ms', float('nan')):.2f} ms"
    ]
    if r.get("daemon_cpu_share") is not None:
        cg = {g: h.get("n") for g, h in (r.get("client_gc") or {}).items() if h.get("n")}
        out.append(f"    CPU over the run, share of one core: daemon {r['daemon_cpu_share']:.2f}, "
                   f"this client (senders, receiver) {r['client_cpu_share']:.2f}; collections while the frames "
                   f"were sent: daemon {r.get('daemon_gc_in_window')}, client {cg}")  # fmt: skip
    if b:
        out.append(
            f"    parts (p50 / p99 / mean over the {b['tail_frames']} frames >= p99, whose latency averages "
            f"{b['tail_mean_ms']:.1f} ms): "
            + ", ".join(
                f"{k} {b[k]['p50_ms']:.1f}/{b[k]['p99_ms']:.1f}/{b[k]['tail_mean_ms']:.1f}"
                for k in ("wait", "daemon", "held", "deliver")
            )
        )
    if r.get("burst_reads"):
        out.append(
            f"    bursts (one send slot's feature frames) by the poll reads they came in: {r['burst_reads']}; "
            f"split ones by the frames in their first read: {r.get('split_first_read')}; "
            f"share of the tail frames read after their burst's first read: {b.get('tail_late_read', float('nan')):.2f}"
        )
    out.append(f"    p99 per second of the run, ms: {r['by_second']}")
    t = r.get("timing")
    if t:
        keys = ("batch_ms", "batch_cpu_ms", "decode_ms", "features_ms", "knn_ms", "match_ms", "stream_match_ms",
                "batch_messages", "batch_frames", "batch_features", "batch_best", "read_behind_ms")  # fmt: skip
        shown = [k for k in keys if t.get(k, {}).get("n")]
        out.append(f"    daemon: {t.get('batches')} batches; " + "; ".join(
            f"{k} p50/p99/max {t[k].get('p50')}/{t[k].get('p99')}/{t[k].get('max')}" for k in shown
        ))  # fmt: skip
        k = t.get("kernel") or {}
        out.append(f"    SPRING kernel {'compiled' if k.get('compiled') else 'numpy'} (loaded in {k.get('load_s')} s; "
                   f"first seen compiled {t.get('kernel_in_at_s')} s after the first frame was sent)")  # fmt: skip
        gc = t.get("gc") or {}
        out.append("    gc pauses: " + "; ".join(
            f"{g} n {h.get('n')} p99 {h.get('p99')} max {h.get('max')} ms" for g, h in gc.items() if h.get("n")
        ))  # fmt: skip
    return out


def _index_sets(spec: str) -> list[tuple[str, ...]]:
    return [tuple(part.split("+")) for part in spec.split(",") if part]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="capture seconds per latency run (default 10)")
    ap.add_argument("--tp-seconds", type=float, default=4.0, help="capture seconds per stream, throughput (default 4)")
    ap.add_argument("--work", default=None, help="where to keep the built indexes (default a temp dir)")
    ap.add_argument("--quick", action="store_true", help="only the bd+bk index, 1 and 8 streams")
    ap.add_argument("--streams", default="1,8,32,64", help="stream counts of the throughput runs")
    ap.add_argument("--latency-streams", default="8", help="stream counts of the real-time latency runs")
    ap.add_argument(
        "--phases",
        default="sync,spread",
        help="latency senders: sync (every stream's feature frame at one instant, the worst case), spread",
    )
    ap.add_argument("--indexes", default="bd,bd+bk+dg", help="actor sets of the indexes, e.g. bd,bd+bk,bd+bk+dg")
    ap.add_argument(
        "--index-file",
        action="append",
        default=[],
        help="also an existing .tqm (e.g. a 300k-pose index of tools/bench_scale.py); repeatable",
    )
    ap.add_argument("--batch", type=int, default=256, help="messages per handle_batch in process (server default)")
    ap.add_argument("--no-zmq-saturation", action="store_true", help="skip the flat-out ZeroMQ runs")
    args = ap.parse_args()
    work = Path(args.work or tempfile.mkdtemp(prefix="tq-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    folder = data_dir()
    print(f"machine: {machine()}")
    print(f"load average before the run (1, 5, 15 min): {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"data: {folder}")
    import torquematch.stream.daemon as _d

    print(f"code: {Path(_d.__file__).resolve().parents[1]}, batches: {hasattr(_d.Daemon, 'handle_batch')}")
    clips = [load_motion(p) for p in sorted(folder.glob("HDM_dg_*.amc"))]
    print(f"queries: {len(clips)} clips of actor dg, {sum(c.n_frames for c in clips)} frames at 120 Hz")
    bench_codec(clips[0])
    sets = [("bd", "bk")] if args.quick else _index_sets(args.indexes)
    streams = [1, 8] if args.quick else [int(x) for x in args.streams.split(",")]
    dbs = [build(work, a, folder) for a in sets if a != ("",)] + [Path(p) for p in args.index_file]
    from torquematch.index.store import load_index

    print(
        f"\nin-process, one core, {args.tp_seconds:g} s of 120 Hz capture per stream, 30 Hz features "
        f"(batches of <= {args.batch} messages): feature frames/s"
    )
    for db in dbs:
        idx = load_index(str(db))
        for n in streams:
            r = bench_throughput(db, clips, n, args.tp_seconds, args.batch)
            per = r["per_chunk"]
            print(
                f"  index {db.stem:22s} {idx.n_poses:6d} poses, {n:3d} stream(s): "
                f"{r['feature_fps']:7.0f} feature frames/s "
                f"wall ({r['feature_fps_cpu']:7.0f} per CPU s; {r['input_fps']:7.0f} input frames/s = "
                f"{r['input_fps'] / 120:.1f} real-time 120 Hz streams); {'batch' if r['batched'] else 'message'} "
                f"p50 {pct(per, 50) * 1e3:.2f} ms p99 {pct(per, 99) * 1e3:.2f} ms",
                flush=True,
            )
    if not args.no_zmq_saturation:
        print("\nthrough ZeroMQ, daemon process, every stream pushed flat out: feature frames/s")
        for db in dbs:
            idx = load_index(str(db))
            for n in streams:
                r = bench_saturation_zmq(db, clips, n, args.tp_seconds)
                print(
                    f"  index {db.stem:22s} {idx.n_poses:6d} poses, {n:3d} stream(s): "
                    f"{r['feature_fps']:7.0f} feature frames/s "
                    f"({r['received']}/{r['expected']} in {r['wall_s']:.1f} s)",
                    flush=True,
                )
    print(f"\nlatency through ZeroMQ (daemon process, {args.seconds:g} s of capture per run, clients at 120 Hz each):")
    lat_streams = [1, 2] if args.quick else [int(x) for x in args.latency_streams.split(",")]
    for db in dbs:
        idx = load_index(str(db))
        for n, phase in [(n, p) for n in lat_streams for p in args.phases.split(",") if p]:
            r = bench_latency(db, clips, n, args.seconds, phase=phase)
            print(
                f"  index {db.stem:22s} {idx.n_poses:6d} poses, {n} stream(s), senders {phase}: "
                f"p50 {r['p50_ms']:6.2f} ms  "
                f"p99 {r['p99_ms']:7.2f} ms  max {r['max_ms']:7.1f} ms "
                f" ({r['received']}/{r['expected']} feature frames)",
                flush=True,
            )
            print("\n".join(latency_lines(r)), flush=True)
    from torquematch.index.features import FeatureConfig

    cfg = FeatureConfig()
    print(f"load average after the run (1, 5, 15 min): {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(
        f"\n(plus the feature filter's inherent lag: {cfg.lag_frames} frames "
        f"= {cfg.lag_frames / cfg.rate_hz * 1e3:.0f} ms of capture time)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
