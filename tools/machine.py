"""One line naming the machine a benchmark ran on (printed by every tools/ script)."""

from __future__ import annotations

import os
import platform


def machine() -> str:
    """CPU model, core count, OS, Python and numpy versions."""
    import numpy as np

    cpu = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return (
        f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()} {platform.machine()}, "
        f"Python {platform.python_version()}, numpy {np.__version__}"
    )
