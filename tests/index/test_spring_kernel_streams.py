"""Loading the compiled SPRING kernel in its background thread must leave
``sys.stdout`` and ``sys.stderr`` alone.

With colorama importable (importing Ray puts its vendored copy on sys.path),
numba builds every error message inside colorama's init()/deinit(), which
replace both streams; done from the loading thread, that raced pytest's capture
in the main thread and sent the CLI tests' output astray (a flaky CI failure)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

# A fresh interpreter: numba must not be imported yet, as in a daemon or a test run before its
# first SPRING tick. Counts assignments of sys.stdout/sys.stderr made by any thread but the main one.
_CHILD = r"""
import sys, threading, types
try:
    import colorama
except ImportError:
    try:
        import ray  # noqa: F401  (its import adds ray/thirdparty_files, colorama included, to sys.path)
        import colorama  # noqa: F401
    except ImportError:
        print("SKIP no colorama (neither installed nor vendored by Ray)")
        raise SystemExit(0)

swaps = []


class _Traced(types.ModuleType):
    def __setattr__(self, name, value):
        if name in ("stdout", "stderr") and threading.current_thread() is not threading.main_thread():
            swaps.append(f"{threading.current_thread().name}: sys.{name} = {type(value).__name__}")
        super().__setattr__(name, value)


sys.__class__ = _Traced
from torquematch.index import spring_kernel

spring_kernel.set_mode("auto")
spring_kernel.preload()  # the background load `serve` and the first auto tick start
if spring_kernel.load() is None:  # waits for that thread
    print("SKIP the compiled kernel did not load:", spring_kernel.status()["error"])
    raise SystemExit(0)
print(len(swaps), sorted(set(swaps)))
"""


def test_background_kernel_load_leaves_the_standard_streams_alone():
    pytest.importorskip("numba", reason="numba not installed (pip install torquematch[fast])")
    # the child decides for itself: neither our setting nor a kernel mode may leak in from this run
    drop = ("NUMBA_DISABLE_ERROR_MESSAGE_HIGHLIGHTING", "TORQUEMATCH_KERNEL")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    out = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr
    if out.stdout.startswith("SKIP"):
        pytest.skip(out.stdout.strip()[5:])
    assert out.stdout.split(" ", 1)[0] == "0", f"the loading thread replaced the streams: {out.stdout.strip()}"
