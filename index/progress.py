"""Where the long jobs (build, augment, evaluate) write their progress lines
by default: ``STDERR``, the process's ``sys.stderr`` at the moment a line is
written. A default argument ``progress=sys.stderr`` would instead keep the
stream of import time: one later replaced (a test's capture, a host's
``redirect_stderr``, a closed file) would still receive them."""

from __future__ import annotations

import io
import sys

__all__ = ["STDERR"]


class _CurrentStderr(io.TextIOBase):
    """A text stream that forwards to whatever ``sys.stderr`` is when written to."""

    def write(self, text: str) -> int:
        err = sys.stderr
        return len(text) if err is None else err.write(text)  # None (pythonw, some hosts): nowhere to go

    def flush(self) -> None:
        if sys.stderr is not None:
            sys.stderr.flush()

    def writable(self) -> bool:
        return True

    def isatty(self) -> bool:
        return sys.stderr is not None and sys.stderr.isatty()

    def __repr__(self) -> str:
        return "<sys.stderr, looked up at each write>"


#: the default ``progress`` stream of ``compute_features``, ``build_index``, ``augmented_features``, ``evaluate``
STDERR = _CurrentStderr()
