"""Run `torquematch eval` with BLAS limited to one thread per process.

Every matrix here is small (30 x 30 covariances, one DTW row at a time), and
on a shared 2-core machine OpenBLAS threads only fight each other: CCA ran
about 10x slower with the default thread pool. The variables must be set
before numpy is imported, hence this wrapper.

Usage: tools/run_eval.py [eval options...]   (same as `torquematch eval`)
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torquematch.stream.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["eval", *sys.argv[1:]]))
