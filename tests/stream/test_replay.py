"""replay: files -> messages on one stream clock; and the command line as a
user runs it: serve, listen and replay as separate processes on loopback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from torquematch.index.io import load_motion
from torquematch.stream.replay import stream_messages

REPO = Path(__file__).resolve().parents[2]


def test_files_play_on_one_clock_and_a_new_skeleton_reopens(sample_dir):
    h = sample_dir / "hdm05"
    a = load_motion(h / "HDM_bd_hopBothLegs1hops_005_120.amc")
    b = load_motion(h / "HDM_bd_squat1Reps_003_120.amc")  # same actor: same skeleton
    c = load_motion(sample_dir / "cmu" / "13_11.bvh")  # another skeleton
    msgs = list(stream_messages([a, b, c], "s", t0_s=5.0, hello_every_s=None))
    kinds = [m["type"] for m in msgs]
    n_ab = a.n_frames + b.n_frames
    assert kinds == ["hello"] + ["frame"] * n_ab + ["end", "hello"] + ["frame"] * c.n_frames + ["end"]
    frames = [m for m in msgs if m["type"] == "frame"]
    t = np.array([m["t"] for m in frames])
    assert t[0] == 5.0 and np.all(np.diff(t) > 0)
    assert t[a.n_frames] == pytest.approx(5.0 + a.n_frames / 120.0)  # next file: one frame period later
    assert [m["seq"] for m in frames] == list(range(1, len(frames) + 1))
    assert msgs[n_ab + 2]["skeleton"]["names"] == list(c.skeleton.names)
    f = frames[a.n_frames + 3]  # rotations form carries the reader's arrays exactly
    assert np.array_equal(f["rotations"], b.local_rotations[3])
    assert np.allclose(f["root_pos"] * b.length_unit_m, b.local_positions_m[3, 0], rtol=0, atol=1e-12)


def _cli(*args: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "torquematch.stream.cli", *args], cwd=REPO, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)  # fmt: skip


def _ready_line(proc: subprocess.Popen, timeout: float) -> dict:
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if sel.select(timeout=0.2):
            line = proc.stdout.readline()
            if line:
                return json.loads(line)
        if proc.poll() is not None:
            break
    proc.kill()
    raise AssertionError(f"serve printed no ready line: {proc.stderr.read()[-2000:]}")


@pytest.mark.slow
def test_serve_listen_replay_and_sigterm(sample_dir, tmp_path):
    from torquematch.index.build import build_index
    from torquematch.index.features import FeatureConfig

    h = sample_dir / "hdm05"
    db = tmp_path / "bd_bk.tqm"
    train = sorted(str(p) for p in h.glob("HDM_b[dk]_*.amc"))
    build_index(train, db, FeatureConfig(), progress=None)
    listen = None
    serve = _cli("serve", "--index", str(db), "--zmq-in", "tcp://127.0.0.1:0", "--pub", "tcp://127.0.0.1:0",
                 "--no-vmc", "--jsonl")  # fmt: skip
    try:
        ready = _ready_line(serve, 60)
        assert ready["type"] == "ready" and ready["index_motions"] == 16 and "vmc" not in ready
        listen = _cli("listen", "--from", ready["pub"], "--jsonl", "--type", "stream_end", "--type", "match",
                      "--count", "200", "--timeout", "30")  # fmt: skip
        time.sleep(1.0)  # let the subscription reach the PUB socket
        clips = [
            str(h.parent / "hdm05" / n) for n in ("HDM_dg_squat1Reps_033_120.amc", "HDM_dg_kickLFront1Reps_017_120.amc")
        ]
        rp = subprocess.run(
            [
                sys.executable,
                "-m",
                "torquematch.stream.cli",
                "replay",
                *clips,
                "--to",
                ready["zmq_in"],
                "--speed",
                "0",
                "--stream",
                "cli",
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert rp.returncode == 0, rp.stderr
        assert "replayed 288 frames of 2 file(s)" in rp.stderr
        # a second stream left open: SIGTERM must end it and publish its end
        rp2 = subprocess.run(
            [
                sys.executable,
                "-m",
                "torquematch.stream.cli",
                "replay",
                clips[0],
                "--to",
                ready["zmq_in"],
                "--speed",
                "0",
                "--stream",
                "open",
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert rp2.returncode == 0
        serve.send_signal(signal.SIGTERM)  # frames still queued are served, then "open" is ended
        out, err = serve.communicate(timeout=30)
        assert serve.returncode == 0, err[-2000:]
        time.sleep(0.5)
        listen.terminate()
        lout, lerr = listen.communicate(timeout=10)
    finally:
        for p in (serve, listen):
            if p is not None and p.poll() is None:
                p.kill()
    reps = [json.loads(x) for x in lout.splitlines()]
    ends = {r["stream"]: r for r in reps if r["type"] == "stream_end"}
    assert ends["cli"]["frames_in"] == 288 and ends["cli"]["errors"] == 0
    assert ends["open"]["frames_in"] == 159
    assert any(r["type"] == "match" and r["stream"] == "cli" for r in reps)
    jl = [json.loads(x) for x in out.splitlines()]  # --jsonl on the daemon's stdout too (after the ready line)
    assert any(r["type"] == "stream_end" and r["stream"] == "open" for r in jl)
    assert "shutting down" in err


def test_cli_errors_are_one_line(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "torquematch.stream.cli", "serve", "--index", str(tmp_path / "none.tqm"), "--no-vmc"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "none.tqm" in r.stderr
    r = subprocess.run([sys.executable, "-m", "torquematch.stream.cli", "replay", str(tmp_path / "x.bvh")], cwd=REPO,
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 1 and "x.bvh" in r.stderr and "Traceback" not in r.stderr
