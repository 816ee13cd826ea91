"""Which SPRING kernel ``SpringBank`` runs: numpy (the reference, always
there) or the numba-compiled one (``pip install torquematch[fast]``).

The compiled kernel (``index._spring_jit``) gives the same d, s and L bit for
bit, so the two can be switched at any tick: reports are identical. It pays
where numpy's per-call overhead dominates, i.e. the catch-up replays (a bank
of a few patterns stepped over ~90 history frames) and the live tick.

Mode: the environment variable ``TORQUEMATCH_KERNEL`` (read once), or
``set_mode``:

* ``auto`` (default): numba when importable. Importing numba and loading the
  compiled code (~1 s of CPU; the first time ever, compiling it: several
  seconds, then cached on disk) happens in a background thread started by
  ``preload`` (``serve`` calls it once it is ready) or else by the first
  SPRING tick, not at import: a daemon is "ready" as fast as without numba,
  and its banks run numpy until the kernel is there.
* ``numba``: load it on first use, in the caller's thread (benchmarks,
  tests); an error when numba is missing.
* ``numpy``: never use numba.

The same load brings the kNN cover search's compiled re-rank
(``index._cover_jit``, ``cover``), which follows the same mode; one loader, one
background thread, so numba is imported once, quietly (``quiet_numba``).

The compiled code is cached by numba (``cache=True``): next to the package's
sources when writable, else in the user's cache dir, or ``NUMBA_CACHE_DIR``.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from types import ModuleType

from .errors import SpringError

__all__ = ["MODES", "cover", "get", "load", "mode", "preload", "set_mode", "status"]

log = logging.getLogger("torquematch.spring")

MODES = ("auto", "numba", "numpy")

_lock = threading.Lock()
_mode: str | None = None  # None: not read from the environment yet
_kernel: ModuleType | None = None  # the compiled kernel once loaded
_cover: ModuleType | None = None  # the cover search's compiled re-rank, loaded with it
_thread: threading.Thread | None = None
_error: str | None = None  # why numba could not be loaded
_load_s: float | None = None  # import + load/compile time, s


def mode() -> str:
    """The current mode (``TORQUEMATCH_KERNEL`` unless ``set_mode`` changed it)."""
    global _mode
    if _mode is None:
        m = os.environ.get("TORQUEMATCH_KERNEL", "auto").strip().lower() or "auto"
        if m not in MODES:
            raise SpringError(f"TORQUEMATCH_KERNEL={m!r}: expected one of {', '.join(MODES)}")
        _mode = m
    return _mode


def set_mode(m: str) -> str:
    """Switch the kernel for every bank from the next tick on; returns the previous mode."""
    if m not in MODES:
        raise SpringError(f"kernel mode {m!r}: expected one of {', '.join(MODES)}")
    global _mode
    old = mode()
    _mode = m
    return old


def quiet_numba() -> None:
    """Call before importing numba (every loader of a compiled kernel does, in its own thread).

    numba colours its error messages with colorama whenever colorama is importable (importing
    Ray puts its vendored copy on sys.path), and each message it builds, thousands per compile,
    calls colorama's init()/deinit(), which replace sys.stdout and sys.stderr. From a background
    thread that races the main thread's own swaps (pytest's capture, a host's redirect_stdout)
    and puts a stale stream back: the main thread's output goes astray. Plain messages instead;
    only effective before numba's first import (a user's own setting wins)."""
    os.environ.setdefault("NUMBA_DISABLE_ERROR_MESSAGE_HIGHLIGHTING", "1")


def _load() -> None:
    """Import numba's kernel and make it compile (or load from cache) every signature the bank
    uses, then the cover search's re-rank (its failure leaves the SPRING kernel in use)."""
    global _kernel, _cover, _error, _load_s
    t0 = time.perf_counter()
    try:
        import numpy as np

        quiet_numba()
        from . import _spring_jit as k

        # one call each with the bank's dtypes: compiles (first time) or loads the cached machine code.
        # Fresh arrays for every call: a call writes its state arrays (a report's path length into
        # lmin, ...), and an array shared between two roles (start and lmin) sent the next call out
        # of bounds (a corrupted heap: a rare segfault at start-up).
        def args():
            f, i, b = np.zeros(1), np.zeros(1, dtype=np.int64), np.ones(1, dtype=np.bool_)
            return (0, 1, 0, 1, b, ~b, f, np.full(1, np.inf), i.copy(), i.copy(), i.copy(), i + 1, f.copy(),
                    np.full(1, np.inf), i.copy(), i.copy(), i.copy())  # fmt: skip

        f = np.zeros(1)
        i = np.zeros(1, dtype=np.int64)
        for cells in (np.float64, np.float32):  # the bank's cell dtypes (a matcher's bank stores float32)
            yt = np.zeros((1, 1), dtype=cells)
            k.step(f, yt, 0, *args())
            k.run(f[None, :], yt, i, *args())
            a = args()  # run_joins takes c0 and p0 but not n and p
            k.run_joins(f[None, :], yt, i, i.copy(), i + 1, a[0], a[2], *a[4:])
            b = np.ones(1, dtype=np.bool_)
            k.keep_cells(i.copy(), 1, yt, np.full(1, np.inf), i.copy(), i.copy(), f.copy(), b, b.copy(), i - 1)
        k.advance(f, 0, *args())
        b = np.ones(1, dtype=np.bool_)
        k.set_cells(i.copy(), i.copy(), i + 1, i - 1, b, b.copy(), f.copy(), i.copy())
        k.run_costs(f[None, :], i, *args())
        k.best_positions(1, i, i + 1, f, i, i, 1, 1.0, 0)
        k.path_scores(1, f, i, i, i, i + 1, f + 1.0, 0.5)
        # the matcher's kNN gating: pose_motion int32 (an index's), counts and groups int64, pose_patterns int64
        i32 = np.zeros(1, dtype=np.int32)
        k.knn_hits(i.copy(), i32, i.copy(), i.copy(), i.copy(), 1, 1, np.zeros((1, 1), dtype=np.int64), i.copy())
        k.count_motions(i.copy(), i.copy(), i.copy(), i.copy(), i.copy(), 1)

        def ro(a):  # an index shipped zero-copy (a Ray worker's) has read-only arrays: numba's other type
            a = a.copy()
            a.flags.writeable = False
            return a

        pp = np.zeros((1, 1), dtype=np.int64)
        for g in (i, ro(i)):  # the copy groups: the model's (read-only there) or computed by the matcher
            k.knn_hits(i.copy(), ro(i32), i.copy(), g, i.copy(), 1, 1, ro(pp), i.copy())
            k.count_motions(i.copy(), ro(i), i.copy(), g, i.copy(), 1)
        k.best_ends(
            np.zeros((1, 1)), f.copy(), f.copy(), f.copy(), False, i + 1, 1, np.full((1, 1), np.inf), f + np.inf
        )
    except Exception as e:  # ImportError without the extra; anything numba raises: numpy stays
        _error = f"{type(e).__name__}: {e}"
        log.info("SPRING kernel: numpy (%s)", _error)
        return
    try:
        from . import _cover_jit as c

        c.warm()  # compiles (the first time ever) or loads numba's cached machine code, every signature
        _cover = c
    except Exception as e:  # the kNN's numpy re-rank gives the same rows
        log.info("kNN cover re-rank: numpy (%s: %s)", type(e).__name__, e)
    _load_s = time.perf_counter() - t0
    _kernel = k
    log.info("SPRING kernel: numba, loaded in %.2f s", _load_s)


def load() -> ModuleType | None:
    """Load the compiled kernel now (waits for a background load); None when numba is unavailable."""
    global _thread
    with _lock:
        t = _thread
        if t is None and _kernel is None and _error is None:
            _load()
    if t is not None:
        t.join()
    return _kernel


def get() -> ModuleType | None:
    """The compiled kernel to use for this tick, or None: use numpy. Cheap (called every tick)."""
    if _kernel is not None and _mode != "numpy" and _mode is not None:
        return _kernel
    m = mode()
    if m == "numpy" or _error is not None:
        if m == "numba" and _error is not None:
            raise SpringError(f"TORQUEMATCH_KERNEL=numba but the compiled kernel is unavailable ({_error})")
        return None
    if _kernel is not None:
        return _kernel
    if m == "numba":
        if load() is None:
            raise SpringError(f"TORQUEMATCH_KERNEL=numba but the compiled kernel is unavailable ({_error})")
        return _kernel
    _load_in_background()  # auto: numpy meanwhile
    return None


def cover() -> ModuleType | None:
    """The cover search's compiled re-rank (``index._cover_jit``) to use now, or None: numpy (the
    same rows bit for bit, so switching mid-stream is invisible). As ``get`` ("auto": loading in
    the background, numpy meanwhile; "numba": loaded now), except that it never raises: without
    numba the numpy re-rank serves (in "numba" mode ``get`` raises at the first tick)."""
    if _kernel is not None and _mode != "numpy" and _mode is not None:
        return _cover
    m = mode()
    if m == "numpy" or _error is not None:
        return None
    if m == "numba":
        load()
        return _cover
    _load_in_background()
    return None


def _load_in_background() -> None:
    global _thread
    with _lock:
        if _thread is None and _kernel is None and _error is None:
            _thread = threading.Thread(target=_load, name="spring-kernel-load", daemon=True)
            _thread.start()


def preload() -> None:
    """In ``auto`` mode, start loading the compiled kernel in the background
    now; returns at once. ``serve`` calls it right after its ready line:
    beside the start-up the import (it holds the interpreter lock for most
    of its ~1 s) delayed "ready"; after it, a stream that opens at once runs
    on numpy for that second (the same reports)."""
    if mode() == "auto":
        _load_in_background()


def status() -> dict:
    """Mode, whether the compiled kernel is in use, its load time (s) or why it is not there."""
    return {"mode": mode(), "compiled": _kernel is not None, "load_s": _load_s, "error": _error}
