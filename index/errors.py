"""Every error torquematch raises on purpose, under one base class.

Modelled on pyzmq's ``zmq/error.py``: one module, one base
(:class:`TorquematchError`), a class per layer. Each class also derives from
the builtin it refines (``ValueError``, ``OSError``), so callers that catch
those keep working. The command line catches :class:`TorquematchError` and
prints its message as one line; anything else is a bug and keeps its
traceback.

The stream-side classes live here too because ``stream`` imports ``index``,
never the reverse: one module is the only place both can share.
"""

from __future__ import annotations

import os

__all__ = [
    "TorquematchError",
    "UsageError",
    "MotionFormatError",
    "UnsupportedFileError",
    "SkeletonNotFoundError",
    "LandmarkError",
    "BodyModelError",
    "FeatureError",
    "LabelFileError",
    "IndexFileError",
    "ProtocolError",
    "ResampleError",
    "SpringError",
    "MatcherError",
    "TransportError",
    "ClusterError",
    "ConfigFileError",
    "ERROR_CODES",
]


class TorquematchError(Exception):
    """Base of every error torquematch raises on purpose: its message is meant
    for the user (it names the file, line, stream or option and what was wrong)."""


class UsageError(TorquematchError, ValueError):
    """A command-line option or combination of options that cannot work."""


# --------------------------------------------------------------------------- offline: files and physics


class MotionFormatError(TorquematchError, ValueError):
    """A motion file (or stream message) is malformed.

    The message names the source, the line (when there is one) and what was
    wrong, e.g. ``"walk.bvh, line 12: expected 'OFFSET', found 'OFSET'"``.
    """

    def __init__(self, source: str, message: str, line: int | None = None):
        self.source = str(source)
        self.line = line
        self.reason = message
        where = f"{source}, line {line}" if line is not None else f"{source}"
        super().__init__(f"{where}: {message}")


class UnsupportedFileError(TorquematchError, ValueError):
    """A path that is not a motion file we can read."""


class SkeletonNotFoundError(TorquematchError, ValueError):
    """No unambiguous ASF for an AMC file (lists the candidates)."""


class LandmarkError(TorquematchError, ValueError):
    """A skeleton (or a user landmark map) cannot be mapped onto the landmarks."""


class BodyModelError(TorquematchError, ValueError):
    """The rest pose cannot give a body model (missing or degenerate landmarks)."""


class FeatureError(TorquematchError, ValueError):
    """Features cannot be computed for this input (too short, bad config)."""


class LabelFileError(TorquematchError, ValueError):
    """A labels file cannot be read; the message names the file and line."""


class IndexFileError(TorquematchError, ValueError):
    """An index file cannot be used: missing, truncated, corrupt, of another
    format or version, or built with another feature configuration. The message
    names the file and what is wrong."""

    def __init__(self, path: str | os.PathLike, message: str):
        self.path = str(path)
        self.reason = message
        super().__init__(f"{path}: {message}")


# --------------------------------------------------------------------------- online: wire, matching, sockets

#: Codes of ``error`` reports (wire schema, docs/streaming.md).
ERROR_CODES = (
    "bad_msgpack",  # not decodable msgpack
    "bad_schema",  # not a map, missing/extra-typed field, wrong type of a field
    "bad_version",  # "v" is not 1
    "unknown_type",  # "type" not hello/frame/end
    "unknown_stream",  # frame/end for a stream that sent no hello
    "bad_skeleton",  # hello's skeleton is inconsistent or unusable
    "wrong_size",  # array length disagrees with the announced skeleton/layout
    "non_finite",  # NaN or infinity in a number
    "bad_value",  # a number out of its range (non-unit quaternion, rate <= 0)
    "out_of_order",  # seq or t not increasing
    "not_owner",  # a message for an owned stream without its session token
    # raised by the daemon, not by validation:
    "too_many_streams",  # a hello beyond the daemon's cap on open streams
    "too_short",  # a stream ended before the feature filter window was full
    "bad_record",  # record_start/record_stop that cannot be served (not open, not recording, no --record-dir)
    "reload_failed",  # a reload or a recording's add failed; the old index is still served
    "internal",  # a bug; logged with its traceback, the stream goes on
    # raised by a sharded executor (stream/executor.py), not by the daemon:
    "worker_lost",  # the worker owning the stream died; its state is gone, a new hello restarts it
    "overload",  # frames of the stream were dropped because its worker's queue was full
)


class ProtocolError(TorquematchError, ValueError):
    """A message broke the wire schema.

    Attributes: ``code`` (one of ``ERROR_CODES``), ``stream`` (the stream id
    when known), ``message`` (what was wrong, for a human).
    """

    def __init__(self, code: str, message: str, stream: str | None = None):
        if code not in ERROR_CODES:
            raise ValueError(f"unknown error code {code!r}")
        self.code = code
        self.stream = stream
        self.message = message
        where = f"stream {stream!r}: " if stream is not None else ""
        super().__init__(f"{where}{code}: {message}")


class ResampleError(TorquematchError, ValueError):
    """A capture time the resampler cannot serve (too large, or a step that
    would invent too many frames); the daemon reports it as ``bad_value``."""


class SpringError(TorquematchError, ValueError):
    """Bad input to the SPRING bank (shape, NaN, time going backwards, key)."""


class MatcherError(TorquematchError, ValueError):
    """Bad input to a stream matcher; the message names the stream and frame."""


class TransportError(TorquematchError, OSError):
    """A socket address that cannot be parsed or bound."""


class ClusterError(TorquematchError, RuntimeError):
    """Ray is not installed, or the cluster cannot be reached or used."""


class ConfigFileError(TorquematchError, ValueError):
    """A matcher config file (TOML) that cannot be used; the message names the
    file and the line or key."""
