"""torquematch.sample: the real recordings shipped with torquematch (see README.md here).

Installed as package data, so the demo and the quick start work from a plain
wheel as well as from a checkout.
"""

from __future__ import annotations

from pathlib import Path

SAMPLE_DIR: Path = Path(__file__).resolve().parent
HDM05_DIR: Path = SAMPLE_DIR / "hdm05"
CMU_DIR: Path = SAMPLE_DIR / "cmu"

__all__ = ["SAMPLE_DIR", "HDM05_DIR", "CMU_DIR"]
