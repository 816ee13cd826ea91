#!/usr/bin/env python
"""Long fuzz: ``torquematch serve`` in its own process takes N hostile
messages on each transport (ZeroMQ, OSC, VMC; stream/fuzz.py) while a
legitimate, owned stream (HDM05 actor dg's clips) is replayed on ZeroMQ.

    .venv/bin/python tools/fuzz_daemon.py [--messages 100000] [--seed 0] [--index DB]

Prints: messages sent, whether the daemon stayed up (and exited 0 on
SIGTERM), its RSS start / max / end, error reports by code (``internal``
must be 0), how many were rate-limited, the size of its log, and whether the
legitimate stream got the same final matches as alone (in-process reference).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zmq

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tools.machine import machine  # noqa: E402
from tools.soak import data_dir, ensure_bd_bk, rss_mb  # noqa: E402
from torquematch.index.io import load_motion  # noqa: E402
from torquematch.stream import fuzz  # noqa: E402
from torquematch.stream import protocol as P  # noqa: E402
from torquematch.stream.daemon import Daemon, load_daemon_index  # noqa: E402
from torquematch.stream.ownership import new_session, with_session  # noqa: E402
from torquematch.stream.replay import stream_messages  # noqa: E402

BONES = (
    "Hips",
    "Spine",
    "Head",
    "LeftUpperArm",
    "LeftLowerArm",
    "LeftHand",
    "RightUpperArm",
    "RightLowerArm",
    "RightHand",
    "LeftUpperLeg",
    "LeftLowerLeg",
    "LeftFoot",
    "RightUpperLeg",
    "RightLowerLeg",
    "RightFoot",
)


def _matches(reports) -> list[tuple]:
    return [
        (r["label"], r["start_frame"], r["end_frame"])
        for r in reports
        if r["type"] == "match" and r.get("stream") == "legit"
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--messages", type=int, default=100_000, help="per transport")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--index", type=Path, default=None)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()))
    args = ap.parse_args()
    print(machine(), flush=True)
    index_path = args.index or ensure_bd_bk(args.work)
    clips = [load_motion(p) for p in sorted(data_dir().glob("HDM_dg_*.amc"))][:12]
    session = new_session()
    legit = [with_session(m, session) for m in stream_messages(clips, "legit")]
    import logging

    logging.getLogger("torquematch").addHandler(logging.NullHandler())  # the reference run is quiet
    d = Daemon(load_daemon_index(str(index_path)))
    ref = _matches([r for m in legit for r in d.handle_message(m)])

    log_path = args.work / "fuzz_daemon.stderr"
    with open(log_path, "w") as log:
        cmd = [
            sys.executable,
            "-m",
            "torquematch.stream.cli",
            "serve",
            "--index",
            str(index_path),
            "--zmq-in",
            "tcp://127.0.0.1:0",
            "--pub",
            "tcp://127.0.0.1:0",
            "--osc-in",
            "0",
            "--vmc-port",
            "0",
            "--jsonl",
        ]
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=log, text=True)
        ready = None
        while ready is None:
            line = proc.stdout.readline()
            if not line:
                raise SystemExit(f"serve died before ready; see {log_path}")
            if line.startswith("{") and json.loads(line).get("type") == "ready":
                ready = json.loads(line)
        stdout_bytes = [0]

        def drain() -> None:
            for line in proc.stdout:
                stdout_bytes[0] += len(line)

        threading.Thread(target=drain, daemon=True).start()
        sub = zmq.Context.instance().socket(zmq.SUB)
        sub.setsockopt(zmq.RCVHWM, 0)
        for topic in (b"error", b"match", b"stream_end", b"health"):
            sub.setsockopt(zmq.SUBSCRIBE, topic)
        sub.connect(ready["pub"])
        reports: list[dict] = []
        stop = threading.Event()

        def collect() -> None:
            while not stop.is_set():
                if sub.poll(100):
                    reports.append(P.decode_raw(sub.recv_multipart()[1]))

        threading.Thread(target=collect, daemon=True).start()
        time.sleep(1.0)  # the subscription (a tool, not a test)
        rss = [rss_mb(proc.pid)]
        rng = np.random.default_rng(args.seed)
        ctx = zmq.Context.instance()
        push, good = ctx.socket(zmq.PUSH), ctx.socket(zmq.PUSH)
        for s in (push, good):
            s.setsockopt(zmq.LINGER, -1)
            s.connect(ready["zmq_in"])
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        osc_addr = ("127.0.0.1", int(ready["osc_in"].rsplit(":", 1)[1]))
        vmc_addr = ("127.0.0.1", int(ready["vmc"].rsplit(":", 1)[1]))
        gen_z = fuzz.zmq_messages(rng, args.messages, legit[0], legit[1], victim="legit")
        gen_o = fuzz.osc_packets(rng, args.messages)
        gen_v = fuzz.vmc_packets(rng, args.messages, [(n, [0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 1.0]) for n in BONES])
        good.send(P.encode(legit[0]))
        per, sent_good, sent, t0 = len(legit) / args.messages, 1, 0, time.monotonic()
        for i, (z, o, v) in enumerate(zip(gen_z, gen_o, gen_v)):
            push.send(z)
            udp.sendto(o, osc_addr)
            udp.sendto(v, vmc_addr)
            sent += 3
            while sent_good < min(len(legit), int((i + 1) * per)):
                good.send(P.encode(legit[sent_good]))
                sent_good += 1
            if i % 1000 == 0:
                rss.append(rss_mb(proc.pid))
                time.sleep(0.01)
                if proc.poll() is not None:
                    break
        for m in legit[sent_good:]:
            good.send(P.encode(m))
        deadline = time.monotonic() + 1800
        while time.monotonic() < deadline and proc.poll() is None:
            if any(r["type"] == "stream_end" and r.get("stream") == "legit" for r in list(reports)):
                break
            rss.append(rss_mb(proc.pid))
            time.sleep(1.0)
        alive = proc.poll() is None
        if alive:
            rss.append(rss_mb(proc.pid))
            proc.terminate()
            proc.wait(60)
        stop.set()
    codes: dict[str, int] = {}
    suppressed = 0
    for r in reports:
        if r["type"] == "error":
            codes[r["code"]] = codes.get(r["code"], 0) + 1
            suppressed += int(r.get("suppressed", 0))
    print(json.dumps({
        "messages_per_transport": args.messages, "messages_sent": sent, "seconds": round(time.monotonic() - t0, 1),
        "daemon_alive_at_end": alive, "exit_code": proc.returncode, "rss_mb_start": round(rss[0], 1),
        "rss_mb_max": round(max(rss), 1), "rss_mb_end": round(rss[-1], 1), "error_reports_by_code": codes,
        "errors_rate_limited": suppressed, "log_bytes": os.path.getsize(log_path), "jsonl_bytes": stdout_bytes[0],
        "legit_matches": len(ref), "legit_same_matches": _matches(reports) == ref,
    }, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
