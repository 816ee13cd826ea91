"""Bounds on what one peer can make the daemon do: text echoed back, log and
error-report volume, bookkeeping kept per stream id, implausible poses.

Everything here is small and socket-free so the daemon and the transports
share it (and tests can drive it with a fake clock).
"""

from __future__ import annotations

import reprlib
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Hashable
from typing import Any

import numpy as np

MAX_ECHO_CHARS = 200  # a stream id, type or value quoted in a log line, an error report or a PUB topic
MAX_MESSAGE_CHARS = 2000  # an error report's message
MAX_SESSION_LEN = 128
MAX_POSITION_M = 1e4  # a local translation or root position beyond 10 km is not a body (1e300 made NaN features)
DEFAULT_MAX_STREAMS = 256  # open streams; ~210 kB each
DEFAULT_IDLE_S = 30.0  # an open stream silent this long (wall clock) is ended
MAX_TRACKED_IDS = 1024  # error counters kept for ids that are not open (closed, rejected, never opened)

_repr = reprlib.Repr()
_repr.maxlevel = 3  # deep nesting is cut, never recursed into (a 100k-deep list raised RecursionError)
_repr.maxstring = MAX_ECHO_CHARS
_repr.maxother = MAX_ECHO_CHARS
_repr.maxlist = _repr.maxtuple = _repr.maxdict = _repr.maxset = 8


def safe_repr(value: Any) -> str:
    """repr(value) cut to about ``MAX_ECHO_CHARS`` characters, safe on any nesting depth."""
    try:
        return clip(_repr.repr(value), MAX_ECHO_CHARS)
    except Exception:  # a hostile object's repr must not escape
        return f"<{type(value).__name__}>"


def clip(text: Any, limit: int = MAX_ECHO_CHARS) -> Any:
    """``text`` cut to ``limit`` characters with a marker naming the original length;
    non-strings (None) pass through."""
    if not isinstance(text, str) or len(text) <= limit:
        return text
    return f"{text[: limit - 30]}...[{len(text)} chars]"


class RateLimiter:
    """Lets through the first ``burst`` events per key in each ``period_s``
    window, counts the rest.

    ``allow(key)`` says whether to log / report this one; ``take_suppressed()``
    returns ``{key: n}`` for the windows that have ended with suppressed events,
    for one summary line each. Keys beyond ``max_keys`` share one overflow key,
    so the limiter's own memory is bounded too.
    """

    OVERFLOW = ("*", "*")

    def __init__(self, burst: int = 5, period_s: float = 1.0, max_keys: int = 1024,
                 clock: Callable[[], float] = time.monotonic):  # fmt: skip
        self.burst = int(burst)
        self.period_s = float(period_s)
        self.max_keys = int(max_keys)
        self.clock = clock
        self._windows: OrderedDict[Hashable, list] = OrderedDict()  # key -> [window start, allowed, suppressed]
        self.total_suppressed = 0

    def allow(self, key: Hashable) -> bool:
        now = self.clock()
        w = self._windows.get(key)
        if w is None:
            if len(self._windows) >= self.max_keys:
                key = self.OVERFLOW
                w = self._windows.get(key)
            if w is None:
                w = self._windows[key] = [now, 0, 0]
        elif now - w[0] >= self.period_s and w[2] == 0:
            w[0], w[1] = now, 0  # a fresh window (one with suppressed events waits for take_suppressed)
        self._windows.move_to_end(key)
        if w[1] < self.burst:
            w[1] += 1
            return True
        w[2] += 1
        self.total_suppressed += 1
        return False

    def take_suppressed(self) -> dict[Hashable, int]:
        """``{key: suppressed count}`` for ended windows; those windows restart."""
        now = self.clock()
        out: dict[Hashable, int] = {}
        for key in list(self._windows):
            w = self._windows[key]
            if now - w[0] >= self.period_s:
                if w[2]:
                    out[key] = w[2]
                del self._windows[key]
        return out


class BoundedCounters:
    """Per-key ``Counter``s, keeping only the ``max_keys`` most recently used
    keys (older ones are forgotten, their counts folded into ``forgotten``)."""

    def __init__(self, max_keys: int = MAX_TRACKED_IDS):
        self.max_keys = int(max_keys)
        self._d: OrderedDict[Any, Counter] = OrderedDict()
        self.forgotten: Counter = Counter()

    def counter(self, key: Any) -> Counter:
        c = self._d.get(key)
        if c is None:
            c = self._d[key] = Counter()
            while len(self._d) > self.max_keys:
                _, old = self._d.popitem(last=False)
                self.forgotten.update(old)
        self._d.move_to_end(key)
        return c

    def get(self, key: Any, default: Any = None) -> Counter | None:
        return self._d.get(key, default)

    def setdefault(self, key: Any, default: Any = None) -> Counter:
        """``counter(key)`` (dict-like, for code written against a plain dict)."""
        return self.counter(key)

    def pop(self, key: Any) -> Counter | None:
        return self._d.pop(key, None)

    def __len__(self) -> int:
        return len(self._d)


def implausible_poses(local_positions_m: np.ndarray, limit_m: float = MAX_POSITION_M) -> np.ndarray:
    """(k,) bool: which of k validated poses (k, J, 3) local translations in m cannot be a body
    (the check ``implausible_pose`` explains; a poll batch's frames are checked with it at once)."""
    x = np.asarray(local_positions_m)
    return (np.abs(x) > limit_m).reshape(len(x), -1).any(axis=1)


def implausible_pose(local_positions_m: np.ndarray) -> str | None:
    """Why a validated pose (J, 3) local translations in m cannot be a body, or None."""
    if not implausible_poses(local_positions_m[None])[0]:
        return None
    j, a = np.argwhere(np.abs(local_positions_m) > MAX_POSITION_M)[0].tolist()
    return f"joint {j} position component {a} is {local_positions_m[j, a]:.3g} m (limit {MAX_POSITION_M:g} m)"
