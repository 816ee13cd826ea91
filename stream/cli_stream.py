"""``torquematch serve | replay | listen | demo``."""

from __future__ import annotations

import argparse
import gc
import sys
import time
from pathlib import Path
from typing import Any

from ..index.cli_index import add_ray_option
from ..index.errors import UsageError
from .limits import DEFAULT_IDLE_S, DEFAULT_MAX_STREAMS
from .transports import DEFAULT_PUB, DEFAULT_UDP_HOST, DEFAULT_VMC_PORT, DEFAULT_ZMQ_IN

# --------------------------------------------------------------------------- serve


def _serve_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--index", required=True, metavar="DB", help="index file built by `torquematch build` (.tqm)")
    p.add_argument(
        "--zmq-in",
        default=DEFAULT_ZMQ_IN,
        metavar="ADDR",
        help=f"ZeroMQ PULL address to bind (default {DEFAULT_ZMQ_IN})",
    )
    p.add_argument(
        "--pub", default=DEFAULT_PUB, metavar="ADDR", help=f"ZeroMQ PUB address for reports (default {DEFAULT_PUB})"
    )
    p.add_argument(
        "--osc-in", type=int, default=None, metavar="PORT", help="also take /torquematch/* OSC on this UDP port"
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--vmc-port",
        type=int,
        default=DEFAULT_VMC_PORT,
        metavar="PORT",
        help=f"VMC receiver UDP port (default {DEFAULT_VMC_PORT})",
    )
    g.add_argument("--no-vmc", action="store_true", help="no VMC receiver")
    p.add_argument(
        "--vmc-host",
        default=DEFAULT_UDP_HOST,
        metavar="ADDR",
        help=f"address the VMC receiver binds (default {DEFAULT_UDP_HOST}; 0.0.0.0: every interface)",
    )
    p.add_argument(
        "--osc-host",
        default=DEFAULT_UDP_HOST,
        metavar="ADDR",
        help=f"address the --osc-in receiver binds (default {DEFAULT_UDP_HOST})",
    )
    p.add_argument(
        "--landmarks",
        default=None,
        metavar="FILE",
        help="landmark map (JSON or 'landmark = joint' lines) for stream skeletons no built-in map covers",
    )
    p.add_argument(
        "--vmc-stream", default=None, metavar="NAME", help="stream id for VMC input (default vmc:<sender host>:<port>)"
    )
    p.add_argument(
        "--vmc-idle", type=float, default=2.0, metavar="S", help="end a VMC stream silent this long (default 2 s)"
    )
    p.add_argument("--osc-out", default=None, metavar="HOST:PORT", help="also send reports as OSC")
    p.add_argument("--jsonl", action="store_true", help="also print reports as JSON lines on stdout")
    p.add_argument("--debug-features", action="store_true", help="also publish every feature frame (features reports)")
    p.add_argument(
        "--early-reports",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="publish each frame's reports once its matcher is done (default); --no-early-reports: at the end "
        "of the poll batch",
    )
    p.add_argument(
        "--top-up",
        action="store_true",
        help="what arrives while a poll batch is decoded joins it before its feature frames are computed "
        "(a burst of many streams' frames is split less; default: only what the poll read)",
    )
    p.add_argument(
        "--coalesce-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="with --top-up, a batch with feature frames to compute waits this long for the rest of a burst "
        "when nothing more is there yet (at most 4x per batch; e.g. 0.5; default 0: never)",
    )
    p.add_argument(
        "--gc",
        default="freeze",
        choices=("freeze", "python"),
        help="the garbage collector while serving: freeze (default: also freeze what the compiled kernels' "
        "import and a reloaded index left, once in, so no full collection walks them), python (as is)",
    )
    p.add_argument(
        "--debug-timing",
        action="store_true",
        help="features reports (--debug-features) carry when their frame was read, matched and published "
        "(t_read, t_done, t_out: time.monotonic() s), for latency benchmarks",
    )
    p.add_argument(
        "--max-gap",
        type=float,
        default=1.0,
        metavar="S",
        help="restart a stream after a capture-time gap this long (default 1 s)",
    )
    p.add_argument(
        "--max-streams",
        type=int,
        default=DEFAULT_MAX_STREAMS,
        metavar="N",
        help=f"open streams at most; more are refused as too_many_streams (default {DEFAULT_MAX_STREAMS})",
    )
    p.add_argument(
        "--idle",
        type=float,
        default=DEFAULT_IDLE_S,
        metavar="S",
        help=f"end a stream that sent nothing for S seconds, any transport (default {DEFAULT_IDLE_S:g}; 0: never)",
    )
    p.add_argument(
        "--health", type=float, default=10.0, metavar="S", help="a health report every S seconds (default 10; 0: none)"
    )
    p.add_argument(
        "--curve-secret",
        default=None,
        metavar="FILE",
        help="CURVE-encrypt and authenticate the ZeroMQ sockets with this server certificate (.key_secret)",
    )
    p.add_argument(
        "--curve-clients",
        default=None,
        metavar="DIR",
        help="with --curve-secret: public certificates of allowed clients",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        metavar="X",
        help="fixed match threshold on the normalized distance (default: calibrated on the index)",
    )
    p.add_argument(
        "--matcher-config",
        default=None,
        metavar="FILE.toml",
        help="matcher settings, a [matcher] table of MatcherConfig fields (docs/matching.md)",
    )
    p.add_argument(
        "--record-dir",
        default=None,
        metavar="DIR",
        help="save live recordings (record_start/record_stop) here as BVH and add them to the index",
    )
    p.add_argument("--quiet", action="store_true", help="log warnings only")
    # live view and physics feed (stream.view, stream.physics_feed)
    p.add_argument(
        "--http", default=None, metavar="[HOST:]PORT", help="serve the live view page here (host default 127.0.0.1)"
    )
    p.add_argument(
        "--physics",
        action="store_true",
        help="publish physics reports per feature frame and status reports (PUB, OSC /torquematch/physics/*)",
    )
    p.add_argument(
        "--physics-half-width",
        type=int,
        default=None,
        metavar="H",
        help="physics from a second pipeline with this Savitzky-Golay half width (less look-ahead, noisier; "
        "default: the index's, 3 frames = 100 ms at 30 Hz)",
    )
    # streams sharded over Ray actors (docs/scaling.md); stream/executor.py has the queue policies
    add_ray_option(p, "run the streams on Ray workers")
    p.add_argument("--workers", type=int, default=None, metavar="N", help="Ray worker actors (default 2; with --ray)")
    p.add_argument(
        "--queue-max",
        type=int,
        default=10_000,
        metavar="N",
        help="messages queued per worker before --overload applies (default 10000; with --ray)",
    )
    p.add_argument(
        "--resume-history",
        type=int,
        default=0,
        metavar="N",
        help="keep up to N messages of each stream since its hello in the front door: a stream of a dead worker whose "
        "whole history fits resumes by replay (default 0: off, it restarts from its next hello; with --ray)",
    )
    p.add_argument(
        "--overload",
        choices=("block", "drop-oldest"),
        default="block",
        help="a full worker queue blocks the senders (default) or drops its oldest frames, counted",
    )


def matcher_config_from_args(config_file: str | None, threshold: float | None) -> Any:
    """The MatcherConfig of ``--matcher-config`` (or the defaults), ``--threshold`` over it."""
    from .config import load_matcher_config, matcher_config_from_dict
    from .matcher import MatcherConfig

    cfg = load_matcher_config(config_file) if config_file else MatcherConfig()
    if threshold is not None:
        if not threshold > 0:
            raise UsageError(f"--threshold must be positive, got {threshold:g}")
        cfg = matcher_config_from_dict({"threshold": float(threshold)}, cfg, where="--threshold")
    return cfg


def _make_daemon(index_path: str, debug_features: bool = False, max_gap_s: float = 1.0,
                 landmarks: str | None = None, record_dir: str | None = None,
                 matcher_config: Any = None, debug_timing: bool = False, **limits: Any) -> Any:  # fmt: skip
    import logging

    from .daemon import Daemon, load_daemon_index
    from .teach import index_info

    if not Path(index_path).is_file():
        raise FileNotFoundError(f"index file {index_path} not found (build one with `torquematch build`)")
    t = time.perf_counter()
    if landmarks is not None:
        from ..index.landmarks import read_landmark_map

        read_landmark_map(landmarks)  # a bad file fails here, naming its line; streams name it too
    index = load_daemon_index(index_path)
    daemon = Daemon(
        index,
        matcher_config,
        debug_features=debug_features,
        debug_timing=debug_timing,
        max_gap_s=max_gap_s,
        landmark_map=landmarks,
        record_dir=record_dir,
        index_info=index_info(index, Path(index_path).resolve()),
        **limits,
    )
    # the matcher's patterns and threshold calibration, once per index: before "ready"
    daemon.prepare()
    # The index and the model live as long as the daemon: out of the collector's sight from now on.
    # Else every full collection walks their ~10^5 objects (0.1 s at 300k poses, measured), in the path of
    # the frame being served. Freezing only hides them from the cycle collector: reference counting still
    # frees them (an index replaced by a reload goes as soon as nothing refers to it).
    gc.collect()
    gc.freeze()
    logging.getLogger("torquematch.daemon").info(
        "index %s: %d poses, %d motions, loaded in %.2f s",
        index_path,
        index.n_poses,
        len(index.motions),
        time.perf_counter() - t,
    )
    return daemon


def _curve(args: argparse.Namespace) -> Any:
    from .security import Curve

    if (args.curve_secret is None) != (args.curve_clients is None):
        raise UsageError("--curve-secret and --curve-clients go together")
    return Curve(args.curve_secret, args.curve_clients) if args.curve_secret else None


def _run_serve(args: argparse.Namespace) -> int:
    import logging

    from .daemon import setup_logging

    setup_logging(logging.WARNING if args.quiet else logging.INFO)
    if args.ray is None and args.workers is not None:
        raise UsageError("--workers needs --ray (without it the streams run in this process)")
    if args.resume_history and args.ray is None:
        raise UsageError("--resume-history needs --ray (in one process a stream's state never moves)")
    if args.resume_history < 0:
        raise UsageError(f"--resume-history must be >= 0, got {args.resume_history}")
    if not (0.0 <= args.coalesce_ms <= 50.0):  # also NaN and inf: the poll thread would wait on and on
        raise UsageError(f"--coalesce-ms must be between 0 and 50, got {args.coalesce_ms:g}")
    if args.coalesce_ms and not args.top_up:
        raise UsageError("--coalesce-ms needs --top-up (it is how long a topped-up batch waits)")
    if args.top_up and (args.ray is not None or args.http or args.physics):
        raise UsageError("--top-up works with the streams in this process only (not with --ray, --http, --physics)")
    if args.record_dir is not None and Path(args.record_dir).exists() and not Path(args.record_dir).is_dir():
        raise UsageError(f"--record-dir {args.record_dir} is not a folder")
    mcfg = matcher_config_from_args(args.matcher_config, args.threshold)
    daemon = _make_daemon(args.index, args.debug_features, args.max_gap, args.landmarks, args.record_dir, mcfg,
                          debug_timing=args.debug_timing, max_streams=args.max_streams, idle_s=args.idle or None,
                          health_s=args.health or None)  # fmt: skip
    # --- live view: served by this process (the front door); its reports come from the daemon here,
    # or with --ray from the workers (ShardedExecutor.view_sink)
    view_server = sink = None
    if args.http:
        from .view import ViewServer, ViewState, parse_http

        host, port = parse_http(args.http)
        state = ViewState()
        view_server = ViewServer(state, host, port).start()
        sink = state.feed
        logging.getLogger("torquematch.view").info("live view at %s", view_server.url)
    # --- sharded on Ray (docs/scaling.md): the executor runs the streams, the daemon here answers "ready",
    # runs reloads and recordings (broadcast to the workers) and its clock's health reports
    executor = None
    if args.ray is not None:
        from .physics_feed import LiveFeed
        from .ray_executor import ray_executor

        LiveFeed(daemon, physics_half_width=args.physics_half_width)  # a bad --physics-half-width fails here
        # physics and status are made where the windows are: a LiveFeed in every worker
        feed = {"physics": args.physics, "status_every_s": 0.5 if args.physics else 0.0, "view": bool(args.http),
                "physics_half_width": args.physics_half_width} if (args.http or args.physics) else None  # fmt: skip
        try:
            executor = ray_executor(daemon.index, args.workers or 2, args.ray, feed=feed,
                                    daemon_kwargs={"matcher_config": mcfg, "debug_features": args.debug_features,
                                                   "max_gap_s": args.max_gap, "landmark_map": daemon.landmark_map,
                                                   "record_dir": args.record_dir, "max_streams": args.max_streams,
                                                   "idle_s": args.idle or None, "health_s": None},
                                    queue_max=args.queue_max, policy=args.overload,
                                    resume_max=args.resume_history)  # fmt: skip
        except BaseException:
            if view_server is not None:
                view_server.stop()
            raise
        executor.view_sink = sink
    # --- physics feed in this process: LiveFeed stands in for the daemon in the socket loop
    elif args.http or args.physics:
        from .physics_feed import LiveFeed

        daemon = LiveFeed(
            daemon,
            physics=args.physics,
            status_every_s=0.5 if args.physics else 0.0,
            sink=sink,
            physics_half_width=args.physics_half_width,
        )
    try:
        return _serve_sockets(daemon, args, executor)
    finally:
        if view_server is not None:
            view_server.stop()
        if executor is not None:
            executor.close()
    # --- end live view


def _serve_sockets(daemon: Any, args: argparse.Namespace, executor: Any = None) -> int:
    from .server import SocketSettings, serve

    return serve(
        daemon,
        # The compiled kernel (extra fast) loads in the background once the sockets are up: its import holds
        # the interpreter lock for most of ~1 s and, run beside the start-up, cost "ready" 0.5-0.8 s at
        # 10k poses (measured). Until it is there the banks run numpy: the same reports, bit for bit.
        # With --ray the workers query (each warms itself); this process only routes.
        on_ready=(lambda _ready: daemon.warm_compiled()) if executor is None else None,
        executor=executor,
        settings=SocketSettings(
            early_reports=args.early_reports,
            top_up=args.top_up,
            coalesce_s=args.coalesce_ms / 1e3,
            coalesce_max_s=4 * args.coalesce_ms / 1e3,
            gc_mode=args.gc,
        ),
        zmq_in=args.zmq_in,
        pub=args.pub,
        osc_in_port=args.osc_in,
        vmc_port=None if args.no_vmc else args.vmc_port,
        vmc_stream=args.vmc_stream,
        vmc_idle_s=args.vmc_idle,
        vmc_host=args.vmc_host,
        osc_host=args.osc_host,
        osc_out=args.osc_out,
        curve=_curve(args),
        jsonl=args.jsonl,
    )


# --------------------------------------------------------------------------- replay


def _replay_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("files", nargs="+", metavar="FILE", help="BVH or AMC files, played one after another")
    p.add_argument(
        "--to",
        default=DEFAULT_ZMQ_IN,
        metavar="ADDR",
        help=f"ZeroMQ address to PUSH to (default {DEFAULT_ZMQ_IN}); 'none' for no ZeroMQ",
    )
    p.add_argument("--vmc", default=None, metavar="HOST:PORT", help="also (or, with --to none, only) send VMC bundles")
    p.add_argument("--osc", default=None, metavar="HOST:PORT", help="also send /torquematch/* OSC")
    p.add_argument("--speed", type=float, default=1.0, help="1 real time, 2 twice as fast, 0 as fast as possible")
    p.add_argument("--loop", action="store_true", help="start over after the last file (Ctrl-C to stop)")
    p.add_argument("--stream", default="replay", metavar="NAME", help="stream id (default replay)")
    p.add_argument(
        "--skeleton", default=None, metavar="ASF", help="ASF skeleton for AMC files (default: found beside them)"
    )
    p.add_argument(
        "--mass-kg",
        type=float,
        default=None,
        metavar="KG",
        help="the performer's body mass, sent in the hello (default: the index's, 73 kg)",
    )
    p.add_argument(
        "--segments",
        default=None,
        metavar="FILE.json",
        help="write where each file sits on the stream clock (truth for `plot`)",
    )


def _run_replay(args: argparse.Namespace) -> int:
    from .protocol import BODY_MASS_RANGE_KG
    from .replay import replay

    for f in args.files:
        if not Path(f).is_file():
            raise FileNotFoundError(f"{f}: no such file")
    to = None if args.to.lower() == "none" else args.to
    if not (to or args.vmc or args.osc):
        raise UsageError("nothing to send to: give --to, --vmc or --osc")
    lo, hi = BODY_MASS_RANGE_KG
    if args.mass_kg is not None and not lo <= args.mass_kg <= hi:
        raise UsageError(f"--mass-kg must be within {lo:g}..{hi:g} kg, got {args.mass_kg:g}")
    res = replay(args.files, to=to, vmc=args.vmc, osc=args.osc, speed=args.speed, loop=args.loop,
                 stream=args.stream, skeleton=args.skeleton, body_mass_kg=args.mass_kg)  # fmt: skip
    for s in res.segments:
        print(f"{s.start_s:9.3f} - {s.end_s:9.3f} s  {s.n_frames:6d} frames  {Path(s.path).name}", file=sys.stderr)
    if args.segments:
        import dataclasses
        import json

        Path(args.segments).write_text(json.dumps([dataclasses.asdict(s) for s in res.segments], indent=1) + "\n")
    dest = [f"stream {res.stream!r}"] if (to or args.osc) else []
    if args.vmc:
        dest.append("VMC (the daemon names that stream)")
    print(
        f"replayed {res.frames} frames of {len(args.files)} file(s) as {' and '.join(dest)} in {res.wall_s:.2f} s",
        file=sys.stderr,
    )
    return 0


# --------------------------------------------------------------------------- listen


def format_report(r: dict) -> str:
    """One human-readable line for a report."""
    sid = r.get("stream")
    kind = r.get("type")
    if kind == "best":
        cands = " | ".join(
            f"{c.get('label')} {c.get('distance', float('nan')):.3f}" for c in r.get("candidates", [])[:3]
        )
        return f"[{sid}] {r.get('time_s', 0.0):8.2f} s  best: {cands}"
    if kind == "match":
        return (f"[{sid}] MATCH {r.get('label')}  {r.get('start_s', 0.0):.2f}-{r.get('end_s', 0.0):.2f} s  "
                f"distance {r.get('distance', float('nan')):.3f}  ({r.get('motion')})")  # fmt: skip
    if kind == "error":
        return f"[{sid}] ERROR {r.get('code')}: {r.get('message')} (errors so far: {r.get('errors')})"
    if kind == "stream_start":
        return f"[{sid}] started: {r.get('joints')} joints"
    if kind == "stream_end":
        return (
            f"[{sid}] ended: {r.get('frames_in')} frames in, {r.get('features_out')} feature frames, "
            f"{r.get('errors')} errors"
        )
    return f"[{sid}] {kind}"


def _listen_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--from", dest="source", default=DEFAULT_PUB, metavar="ADDR", help=f"daemon PUB address (default {DEFAULT_PUB})"
    )
    p.add_argument("--jsonl", action="store_true", help="print JSON lines")
    p.add_argument("--type", action="append", default=None, metavar="TYPE", help="only these report types (repeatable)")
    p.add_argument("--count", type=int, default=None, metavar="N", help="exit after N reports")
    p.add_argument("--timeout", type=float, default=None, metavar="S", help="exit after S seconds")


NO_DAEMON_WARN_S = 2.0  # listen says so when no daemon is connected after this long


def _run_listen(args: argparse.Namespace) -> int:
    import zmq

    from . import protocol as P
    from .transports import report_json

    ctx = zmq.Context.instance()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.RCVHWM, 1000000)
    for t in args.type or [""]:
        sub.setsockopt(zmq.SUBSCRIBE, t.encode())
    # SUB connects silently even with nobody there: watch for the connection to say so
    monitor = sub.get_monitor_socket(zmq.EVENT_CONNECTED)
    sub.connect(args.source)
    started = time.monotonic()
    deadline = None if args.timeout is None else started + args.timeout
    n = 0
    connected = warned = False
    try:
        while args.count is None or n < args.count:
            if not connected:
                while monitor.poll(0):
                    monitor.recv_multipart()  # EVENT_CONNECTED: a daemon's PUB socket is there
                    connected = True
                if not connected and not warned and time.monotonic() - started >= NO_DAEMON_WARN_S:
                    print(f"torquematch listen: no daemon at {args.source} yet (is `torquematch serve` running "
                          f"there?); still trying", file=sys.stderr, flush=True)  # fmt: skip
                    warned = True
            wait_ms = 200 if deadline is None else int(max(0.0, deadline - time.monotonic()) * 1000)
            if deadline is not None and wait_ms <= 0:
                break
            if not sub.poll(min(wait_ms, 200)):
                continue
            topic, payload = sub.recv_multipart()
            try:
                rep = P.decode_raw(payload)
            except P.ProtocolError as exc:
                print(f"undecodable report: {exc}", file=sys.stderr)
                continue
            print(report_json(rep) if args.jsonl else format_report(rep), flush=True)
            n += 1
    finally:
        sub.disable_monitor()
        monitor.close(0)
        sub.close(0)
    if not connected and n == 0:
        print(f"torquematch listen: no daemon answered at {args.source}", file=sys.stderr)
        return 1
    if args.count is not None and n < args.count:
        print(f"torquematch listen: {n} of {args.count} reports before the timeout", file=sys.stderr)
        return 1
    return 0


# --------------------------------------------------------------------------- demo


def _demo_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--index",
        default=None,
        metavar="PATH",
        help="index to use or build (default: beside the shipped sample, or in ~/.cache/torquematch)",
    )
    p.add_argument("--speed", type=float, default=0.0, help="replay speed (default 0: as fast as possible)")


def _run_demo(args: argparse.Namespace) -> int:
    from .demo import default_demo_index, run_demo

    return run_demo(Path(args.index) if args.index else default_demo_index(), speed=args.speed)


COMMANDS = {
    "serve": ("run the streaming recognizer daemon", _serve_args, _run_serve),
    "replay": ("stream motion files to a daemon in real time", _replay_args, _run_replay),
    "listen": ("print a daemon's reports", _listen_args, _run_listen),
    "demo": ("build the sample index, serve it, replay unseen clips, show what was recognized", _demo_args, _run_demo),
}
