"""Add motions to an index and remove them, without recomputing the others.

What ``torquematch add`` / ``remove`` and the daemon's live recording use.
Only the added files go through inverse dynamics (the expensive part, about
a second per clip); the stored raw features of the other motions are reused
as they are (float32, bit for bit). What depends on every pose is then
recomputed from the stored features: the scaling (mean and scale per
dimension, O(N D), milliseconds for 10^4 poses), the kd-tree (built on first
use) and, with ``with_matching``, the matcher's patterns and calibration
record (``index.matching.compute_matching``, the same seeded runs ``build``
does). That last step is not proportional to what was added: it costs what
it costs in ``build`` (seconds for a few hundred clips, see
docs/matching.md), because the calibration's query sample and every
pattern's wrong-class scale depend on the whole index. In exchange the
result is the index ``build`` makes from the same files in the same order,
exactly: same arrays, same scaling, same calibration
(``tests/index/test_edit.py`` checks it against a rebuild to 1e-9). Added
motions go last, in the order given; a rebuild from a sorted file list may
order motions differently, which changes nothing but motion numbers.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from .errors import UsageError
from .store import TorqueIndex


def with_matching(index: TorqueIndex, like: TorqueIndex | None = None) -> TorqueIndex:
    """Compute ``index.matching`` (patterns, calibration record) with the
    settings ``like``'s stored data was made with (default: the matcher's
    defaults), as ``build`` does; returns ``index``."""
    from .matching import compute_matching

    settings = like.matching.settings if like is not None and like.matching is not None else None
    index.matching = compute_matching(index, settings)
    return index


def motion_features(index: TorqueIndex) -> list[np.ndarray]:
    """The stored raw features of every motion, (F_i, D) float32 views."""
    s = index.motion_start
    return [index.features[s[i] : s[i + 1]] for i in range(len(index.motions))]


def _rebuilt(index: TorqueIndex, feats: list[np.ndarray], recs: list[dict], change: dict) -> TorqueIndex:
    meta = dict(index.metadata or {})
    build = dict(meta.get("build") or {})
    build["edits"] = list(build.get("edits") or []) + [change]
    return TorqueIndex.from_features(feats, recs, index.config, scaling=index.scaling, metadata={"build": build})


def add_features(index: TorqueIndex, features: Sequence[np.ndarray], records: Sequence[dict]) -> TorqueIndex:
    """A new index: ``index``'s motions, then these (features (F_i, D) raw,
    computed with ``index.config``; records as ``build.compute_features``
    makes them). ``index`` itself is not changed."""
    if len(features) != len(records):
        raise ValueError(f"{len(features)} feature arrays but {len(records)} records")
    for f, r in zip(features, records):
        if np.ndim(f) != 2 or np.shape(f)[1] != index.n_dims:
            raise UsageError(
                f"{r.get('name')}: features of shape {np.shape(f)}, the index has {index.n_dims} dimensions"
            )
    names = {str(m.get("name")) for m in index.motions}
    dup = [str(r.get("name")) for r in records if str(r.get("name")) in names]
    if dup:
        raise UsageError(f"the index already holds motion(s) named {', '.join(dup[:5])} (remove them first)")
    feats = motion_features(index) + [np.asarray(f, dtype=np.float32) for f in features]
    change = {"added": [str(r.get("name")) for r in records]}
    return _rebuilt(index, feats, [dict(m) for m in index.motions] + [dict(r) for r in records], change)


def find_motion(index: TorqueIndex, motion: str) -> int:
    """The number of the motion named ``motion`` (or given by its number)."""
    names = [str(m.get("name")) for m in index.motions]
    if motion in names:
        if names.count(motion) > 1:
            raise UsageError(f"{names.count(motion)} motions are named {motion!r}; give its number instead")
        return names.index(motion)
    if motion.isdigit() and int(motion) < len(names):
        return int(motion)
    close = [n for n in names if motion.lower() in n.lower()][:5]
    hint = f" (similar: {', '.join(close)})" if close else ""
    raise UsageError(f"the index holds no motion named {motion!r}{hint}")


def remove_motions(index: TorqueIndex, motions: Sequence[str]) -> TorqueIndex:
    """A new index without the named motions (names or numbers)."""
    drop = {find_motion(index, m) for m in motions}
    keep = [i for i in range(len(index.motions)) if i not in drop]
    if not keep:
        raise UsageError("removing every motion would leave an empty index")
    feats = motion_features(index)
    change = {"removed": [str(index.motions[i].get("name")) for i in sorted(drop)]}
    return _rebuilt(index, [feats[i] for i in keep], [dict(index.motions[i]) for i in keep], change)


def add_files(
    index: TorqueIndex,
    files: Sequence[str | os.PathLike],
    label: str | None = None,
    jobs: int = 1,
    progress: TextIO | None = None,
) -> tuple[TorqueIndex, Any]:
    """Compute the features of ``files`` with the index's own configuration
    and add them; ``label`` overrides every file's label. Returns (new index,
    build.BuildReport). Raises UsageError when no file could be read."""
    from .build import compute_features, list_inputs

    inputs = list_inputs(files)
    labels = {str(p): label for p, _ in inputs} if label is not None else None
    feats, recs, report = compute_features([], index.config, labels, jobs, progress, files=inputs)
    if not feats:
        why = "; ".join(f"{Path(p).name}: {r}" for p, r in report.skipped) or "no motion files found"
        raise UsageError(f"nothing to add from {', '.join(map(str, files))} ({why})")
    return add_features(index, feats, recs), report
