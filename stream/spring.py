"""SPRING lives in ``torquematch.index.spring`` (the index's calibration runs it
at build time; ``index`` never imports ``stream``); re-exported here for the
matcher's readers."""

from ..index.spring import Match, SpringBank, SpringError

__all__ = ["Match", "SpringBank", "SpringError"]
