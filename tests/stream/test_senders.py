"""Senders as they are really spoken (issue 10): what ``replay`` sends carries
every position channel of the file; a sender re-sends its hello so that a
daemon restart costs it at most the re-send interval; one VMC sender is one
stream on its own clock; VMC skeletons without toes are served."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import zmq

from tests.stream.helpers import Collector, DaemonThread, FakeIndex, FakeMatcher, collect_vmc
from torquematch.index.features import FeatureConfig, batch_features
from torquematch.index.io import load_motion
from torquematch.index.landmarks import DERIVED_TOE_SUFFIX, with_derived_toes
from torquematch.stream import protocol as P
from torquematch.stream.daemon import Daemon
from torquematch.stream.replay import replay, stream_messages
from torquematch.stream.unity import motion_to_unity, ours_to_unity, unity_local_poses
from torquematch.stream.vmc import VmcAssembler


def _daemon(**kw) -> Daemon:
    return Daemon(FakeIndex(), matcher_factory=FakeMatcher, debug_features=True, **kw)


def _features(reports: list[dict]) -> np.ndarray:
    return np.array([r["features"] for r in reports if r["type"] == "features"])


def _bandai(shared_data, name: str = "dataset-2_walk_normal_001.bvh"):
    path = shared_data / "bandai" / name
    if not path.is_file():
        pytest.skip(f"Bandai clip {path} not present")
    return load_motion(path)


# ------------------------------------------------------------------ 1. replay carries every position channel


@pytest.mark.parametrize("which", ["cmu", "hdm05", "bandai"])
def test_replayed_clip_gives_the_files_offline_features(which, shared_data):
    """A Bandai body walks on ``Hips``' translation while ``joint_Root`` stays
    put: sent as root position + rotations only, it walked on the spot."""
    if which == "cmu":
        m = load_motion(shared_data / "cmu" / "02_01.bvh")
    elif which == "hdm05":
        m = load_motion(shared_data / "hdm05" / "HDM_bd_depositFloorR_001_120.amc")
    else:
        m = _bandai(shared_data)
        assert np.ptp(m.local_positions_m[:, 1], axis=0).max() > 0.5  # Hips travels (the walk)
    d = _daemon()
    reps = [r for msg in stream_messages([m], "s") for r in d.handle_bytes(P.encode(msg))]
    got, ref = _features(reps), batch_features(m, FeatureConfig())
    assert got.shape == ref.shape
    assert np.max(np.abs(got - ref)) <= 1e-9 * max(1.0, np.max(np.abs(ref)))


def test_replay_over_osc_carries_the_positions_too(shared_data):
    """``replay --osc``: the same frames as /torquematch/frame_qp, float32 on the wire."""
    from torquematch.stream.replay import osc_message
    from torquematch.stream.transports import osc_to_messages

    m = _bandai(shared_data)
    d = _daemon()
    reps = []
    for msg in stream_messages([m], "s"):
        address, args = osc_message(msg)
        if msg["type"] == "frame":
            assert address == "/torquematch/frame_qp"
            args = args[:3] + np.float32(args[3:]).tolist()  # OSC floats are float32
        for wire in osc_to_messages(address, args):
            reps += d.handle_message(wire)
    got, ref = _features(reps), batch_features(m, FeatureConfig())
    assert [r for r in reps if r["type"] == "error"] == [] and got.shape == ref.shape
    assert np.max(np.abs(got - ref)) <= 1e-3 * np.max(np.abs(ref))  # float32 positions and rotations


# ------------------------------------------------------------------ 6. hello re-sent, restart survived


def test_hello_is_resent_every_interval_and_is_a_no_op(sample_dir):
    m = load_motion(sample_dir / "hdm05" / "HDM_bd_squat1Reps_003_120.amc")
    msgs = list(stream_messages([m], "s", hello_every_s=0.5))
    hellos = [i for i, x in enumerate(msgs) if x["type"] == "hello"]
    frames = [x for x in msgs if x["type"] == "frame"]
    duration = frames[-1]["t"] - frames[0]["t"]
    assert len(hellos) == 1 + int(duration / 0.5)
    assert all(msgs[i] == msgs[0] for i in hellos)  # the same hello each time
    d = _daemon()
    outs = [d.handle_message(x) for x in msgs]
    assert all(outs[i] == [] for i in hellos[1:])  # identical hello: nothing happens
    assert outs[-1][-1]["type"] == "stream_end" and outs[-1][-1]["frames_in"] == m.n_frames
    # a daemon that missed the start (restarted) picks the stream up at the next hello
    late = _daemon()
    reps = [r for x in msgs[hellos[1] - 5 :] for r in late.handle_message(x)]
    unknown = [r for r in reps if r["type"] == "error" and r["code"] == "unknown_stream"]
    assert len(unknown) <= 1  # one report, not one per frame
    assert reps[-1]["type"] == "stream_end"


def test_replay_survives_a_daemon_restart(sample_dir):
    """Daemon A is stopped mid-replay and daemon B started on the same
    endpoint: B picks the stream up at the next re-sent hello (every 0.25 s)."""
    clips = [load_motion(p) for p in sorted((sample_dir / "hdm05").glob("HDM_dg_*.amc"))[:3]]
    stop = threading.Event()
    sender = None
    probe = zmq.Context.instance().socket(zmq.PUSH)
    probe.setsockopt(zmq.LINGER, 0)
    try:
        with DaemonThread(_daemon()) as a:
            endpoint = a.endpoints["zmq_in"]
            col = Collector(a.endpoints["pub"])
            probe.connect(endpoint)
            col.wait_subscribed(lambda: probe.send(b"\xc1"))
            sender = threading.Thread(
                target=replay,
                kwargs=dict(
                    motions=clips, to=endpoint, speed=1.0, loop=True, stream="r", hello_every_s=0.25, stop=stop
                ),
            )
            sender.start()
            col.wait_for(lambda r: r.get("type") == "features" and r.get("stream") == "r", timeout=30)
            col.close()
        with DaemonThread(_daemon(), zmq_in=endpoint) as b:  # the restarted daemon, same address
            col = Collector(b.endpoints["pub"])
            col.wait_subscribed(lambda: probe.send(b"\xc1"))

            def n_features(r):
                return r.get("type") == "features" and r.get("stream") == "r" and r["frame_index"] >= 10

            reps = col.wait_for(n_features, timeout=30)
            col.close()
    finally:
        stop.set()
        if sender is not None:
            sender.join(30)
        probe.close(0)
    mine = [r for r in reps if r.get("stream") == "r"]
    assert [r["type"] for r in mine if r["type"] == "stream_start"] == ["stream_start"]
    errors = [r for r in mine if r["type"] == "error"]
    assert [r["code"] for r in errors] in ([], ["unknown_stream"])  # once, until the next hello
    assert not sender.is_alive()


# ------------------------------------------------------------------ 3. one VMC sender, one stream, its own clock


def _collect_vmc(send, idle_end_s: float = 0.5) -> list[dict]:
    return collect_vmc(send, 15.0, idle_end_s=idle_end_s)


def test_replay_vmc_of_several_files_is_one_stream(sample_dir):
    clips = [load_motion(p) for p in sorted((sample_dir / "hdm05").glob("HDM_dg_*.amc"))[:3]]
    msgs = _collect_vmc(lambda port: replay(motions=clips, to=None, vmc=f"127.0.0.1:{port}", speed=8.0))
    assert {m["stream"] for m in msgs} == {msgs[0]["stream"]}
    assert [m["type"] for m in msgs if m["type"] != "frame"] == ["hello", "end"]
    frames = [m for m in msgs if m["type"] == "frame"]
    assert len(frames) >= sum(c.n_frames for c in clips) - 5  # UDP may drop, loopback at 8x rarely does
    assert frames[0]["t"] == pytest.approx(0.0, abs=1e-6)  # the sender's /VMC/Ext/T clock


def test_vmc_without_time_messages_starts_its_clock_at_zero(sample_dir):
    """A sender without /VMC/Ext/T is stamped on receipt: from the stream's
    first frame, not the receiver's monotonic clock."""
    clip = load_motion(sample_dir / "hdm05" / "HDM_dg_kickLFront1Reps_017_120.amc")
    names, pos_w, rot_w = motion_to_unity(clip)
    lp, lr = unity_local_poses(names, pos_w, rot_w)
    lp_u, lr_u = ours_to_unity(lp, lr)
    a = VmcAssembler()
    out = []
    for f in range(5):
        msgs = [("/VMC/Ext/Bone/Pos", [n, *lp_u[f, i], *lr_u[f, i]]) for i, n in enumerate(names)]
        out += a.feed(msgs, ("127.0.0.1", 40000), now=5000.0 + f / 60)
    t = [m["t"] for m in out if m["type"] == "frame"]
    assert t[0] == 0.0 and t[-1] == pytest.approx(4 / 60)


def test_vmc_sender_clock_restart_starts_a_new_stream(sample_dir):
    """A VMC app restarted under the same socket: its /VMC/Ext/T starts over.
    Before, every later frame looked like a repeat and the stream froze."""
    clip = load_motion(sample_dir / "hdm05" / "HDM_dg_kickLFront1Reps_017_120.amc")
    names, pos_w, rot_w = motion_to_unity(clip)
    lp, lr = unity_local_poses(names, pos_w, rot_w)
    lp_u, lr_u = ours_to_unity(lp, lr)
    a = VmcAssembler()
    out = []
    for k, t in enumerate([500.0, 500.1, 500.2, 3.0, 3.1]):
        msgs = [("/VMC/Ext/Bone/Pos", [n, *lp_u[k, i], *lr_u[k, i]]) for i, n in enumerate(names)]
        out += a.feed(msgs + [("/VMC/Ext/T", [t])], ("127.0.0.1", 40000))
    assert [m["type"] for m in out] == ["hello", "frame", "frame", "frame", "end", "hello", "frame", "frame"]
    assert [round(m["t"], 6) for m in out if m["type"] == "frame"] == [0.0, 0.1, 0.2, 0.0, 0.1]


# ------------------------------------------------------------------ 2. VMC without toes


def _unity_frames(clip, drop: tuple[str, ...] = ()) -> list[dict]:
    """What the VMC receiver makes of ``clip`` from a sender without the bones ``drop``."""
    names, pos_w, rot_w = motion_to_unity(clip)
    lp, lr = unity_local_poses(names, pos_w, rot_w)
    lp_u, lr_u = ours_to_unity(lp, lr)
    a = VmcAssembler(stream="vmc")
    out = []
    for f in range(clip.n_frames):
        msgs = [("/VMC/Ext/Bone/Pos", [n, *lp_u[f, i], *lr_u[f, i]]) for i, n in enumerate(names) if n not in drop]
        msgs.append(("/VMC/Ext/T", [f / clip.rate_hz]))
        out += a.feed(msgs, ("127.0.0.1", 40000))
    return out + a.end_all()


def test_vmc_sender_without_toes_is_served_with_derived_toes(sample_dir):
    clip = load_motion(sample_dir / "hdm05" / "HDM_dg_kickLFront1Reps_017_120.amc")
    no_toes = _unity_frames(clip, drop=("LeftToes", "RightToes"))
    assert "LeftToes" not in no_toes[0]["joints"]
    d = _daemon()
    reps = [r for m in no_toes for r in d.handle_message(m)]
    assert [r for r in reps if r["type"] == "error"] == []
    assert reps[0]["type"] == "stream_start"
    got = _features(reps)
    d_toes = _daemon()
    with_toes = _features([r for m in _unity_frames(clip) for r in d_toes.handle_message(m)])
    assert got.shape == with_toes.shape and np.all(np.isfinite(got))
    # the derived toe stands where this actor's toe tip is (offsets in the foot's frame, m) ...
    derived = with_derived_toes(P.parse_hello(no_toes[0]).skeleton)
    real = P.parse_hello(_unity_frames(clip)[0]).skeleton
    for side in ("Left", "Right"):
        got_off = derived.offsets_m[derived.names.index(f"{side}Foot{DERIVED_TOE_SUFFIX}")]
        assert np.linalg.norm(got_off - real.offsets_m[real.names.index(f"{side}Toes")]) < 0.05
    # ... and the features stay close to those of the same sender with toes
    rel = np.linalg.norm(got - with_toes) / np.linalg.norm(with_toes)
    assert rel < 0.2


def test_a_landmark_map_completes_a_skeleton_and_a_rejected_stream_is_reported_once(sample_dir, tmp_path):
    clip = load_motion(sample_dir / "hdm05" / "HDM_dg_kickLFront1Reps_017_120.amc")
    msgs = _unity_frames(clip, drop=("LeftToes", "RightToes", "Neck"))
    # no neck bone: not derivable -> rejected at the hello, then the frames are counted, not answered
    d = _daemon()
    assert msgs[-1]["type"] == "end"
    outs = [d.handle_message(m) for m in msgs[:-1]]
    # the same rejected hello re-sent over the wire (every second, as senders do): counted, not answered
    assert d.handle_bytes(P.encode(msgs[0])) == [] and d.handle_bytes(P.encode(msgs[0])) == []
    outs.append(d.handle_message(msgs[-1]))
    errors = [r for o in outs for r in o if r["type"] == "error"]
    assert [r["code"] for r in errors] == ["bad_skeleton", "unknown_stream", "unknown_stream"]  # hello, 1st frame, end
    assert f"{len(msgs) - 2} frame(s) dropped" in errors[-1]["message"]
    assert d.error_counts("vmc") == {"bad_skeleton": 3, "unknown_stream": len(msgs) - 1}  # all counted
    # a landmark map naming the missing landmarks serves the same sender
    lm = tmp_path / "unity.txt"
    lm.write_text("neck = UpperChest  # this sender has no Neck bone\n")
    d = _daemon(landmark_map=str(lm))
    reps = [r for m in msgs for r in d.handle_message(m)]
    assert [r for r in reps if r["type"] == "error"] == [] and reps[-1]["type"] == "stream_end"


# ------------------------------------------------------------------ 4. implausible bodies


def test_a_body_of_implausible_height_gets_a_suspect_units_warning(sample_dir):
    m = load_motion(sample_dir / "cmu" / "13_11.bvh")  # centimetres
    right = _daemon().handle_message(P.hello_message("cm", m.skeleton, m.length_unit_m, m.up_axis))
    assert [r["type"] for r in right] == ["stream_start"]
    inches = P.hello_message("in", m.skeleton, m.length_unit_m, m.up_axis)
    inches["length_unit_m"] = 0.0254  # the same numbers announced as inches
    reps = _daemon().handle_message(inches)
    assert [r["type"] for r in reps] == ["stream_start", "warning"]
    w = reps[1]
    assert w["code"] == "suspect_units" and w["stream"] == "in"
    assert 3.0 < w["height_m"] < 5.0 and f"{w['height_m']:.3g} m" in w["message"]


# ------------------------------------------------------------------ 5. the documented error codes


def test_missing_version_is_bad_schema_and_a_wrong_one_bad_version(sample_dir):
    m = load_motion(sample_dir / "cmu" / "13_11.bvh")
    hello = P.hello_message("s", m.skeleton, m.length_unit_m)
    d = _daemon()
    (r,) = d.handle_message({k: v for k, v in hello.items() if k != "v"})
    assert (r["code"], r["stream"]) == ("bad_schema", "s") and "'v'" in r["message"]
    (r,) = d.handle_message({**hello, "v": 2})
    assert r["code"] == "bad_version"


# ------------------------------------------------------------------ 7, 8. receivers' hosts, a reader that goes away


def test_receivers_bind_the_given_hosts_and_warn_off_loopback(caplog):
    from torquematch.stream.transports import is_loopback

    assert is_loopback("127.0.0.1") and is_loopback("127.0.0.2") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.20") and not is_loopback("capture-pc")
    with caplog.at_level("WARNING", logger="torquematch"):
        with DaemonThread(_daemon(), vmc=True, osc_in=True, vmc_host="127.0.0.2", osc_host="127.0.0.3") as srv:
            assert srv.endpoints["vmc"].startswith("udp://127.0.0.2:")
            assert srv.endpoints["osc_in"].startswith("udp://127.0.0.3:")
    assert not [r for r in caplog.records if "binds" in r.getMessage()]  # loopback: no warning


def test_a_jsonl_reader_that_goes_away_stops_the_lines_not_the_daemon(sample_dir, caplog):
    import os

    r_fd, w_fd = os.pipe()
    os.close(r_fd)  # `serve --jsonl | head -n 1` after head exited
    out = os.fdopen(w_fd, "w")
    clip = load_motion(sample_dir / "hdm05" / "HDM_bd_squat1Reps_003_120.amc")
    try:
        with caplog.at_level("WARNING", logger="torquematch"), DaemonThread(_daemon(), jsonl=True, out=out) as srv:
            col = Collector(srv.endpoints["pub"])
            push = zmq.Context.instance().socket(zmq.PUSH)
            push.setsockopt(zmq.LINGER, 0)
            push.connect(srv.endpoints["zmq_in"])
            col.wait_subscribed(lambda: push.send(b"\xc1"))
            replay(motions=[clip], to=srv.endpoints["zmq_in"], speed=0, stream="j")
            reps = col.wait_for(lambda r: r.get("type") == "stream_end" and r.get("stream") == "j")
            push.close(0)
            col.close()
    finally:
        out.close()
    assert [r for r in reps if r.get("stream") == "j"][-1]["frames_in"] == clip.n_frames  # still serving
    stopped = [r for r in caplog.records if "JSON lines stopped" in r.getMessage()]
    assert len(stopped) == 1 and not [r for r in caplog.records if r.exc_info]  # one line, no traceback


def test_listen_with_no_daemon_says_so_and_fails():
    import socket
    import subprocess
    import sys

    with socket.socket() as s:  # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = subprocess.run([sys.executable, "-m", "torquematch.stream.cli", "listen", "--from", f"tcp://127.0.0.1:{port}",
                        "--timeout", "2.5"], capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 1
    assert f"no daemon at tcp://127.0.0.1:{port} yet" in r.stderr and "no daemon answered" in r.stderr
    assert "Traceback" not in r.stderr
