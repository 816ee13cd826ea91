"""torquematch.stream: the online side. Wire protocols, the per-stream feature
window, SPRING subsequence DTW, the matcher and the daemon. Uses ``index``.

The public API is re-exported here (``from torquematch.stream import
StreamWindow, StreamMatcher``), lazily as in ``torquematch.index``: importing
the package loads neither numpy nor pyzmq. Names that equal a submodule's
(the function ``replay.replay``) are not re-exported: the import system would
replace them by the module; import them from their module.
"""

from __future__ import annotations

from ..index._exports import lazy_exports

# public name -> the submodule that defines it
_EXPORTS: dict[str, str] = {
    # per-stream pipeline
    "StreamWindow": "window",
    "StreamMatcher": "matcher",
    "MatcherConfig": "matcher",
    "Calibration": "matcher",
    "prepare": "matcher",
    "MatcherModel": "matcher",
    "MatcherFactory": "matcher",
    "calibrate": "matcher",
    "SpringBank": "spring",
    "Match": "spring",
    # the daemon and its clients
    "Daemon": "daemon",
    "Server": "server",
    "serve": "server",
    "BackgroundDaemon": "harness",
    "ReportCollector": "harness",
    "load_daemon_index": "daemon",
    "load_motions": "replay",
    "stream_messages": "replay",
    # wire protocol
    "encode": "codec",
    "hello_message": "protocol",
    "frame_message": "protocol",
    "end_message": "protocol",
    "parse_hello": "protocol",
    "parse_frame": "protocol",
    "parse_frames": "protocol",
    # errors of this side (defined in torquematch.index.errors)
    "ProtocolError": "..index.errors",
    "SpringError": "..index.errors",
    "MatcherError": "..index.errors",
    "TransportError": "..index.errors",
}

__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
