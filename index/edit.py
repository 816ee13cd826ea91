"""Add motions to an index and remove them, without recomputing the others.

What ``torquematch add`` / ``remove`` and the daemon's live recording use.
Only the added files go through inverse dynamics (the expensive part, about
a second per clip); the stored raw features of the other motions are reused
as they are (float32, bit for bit).

**Scaling.** ``build`` scales every dimension by statistics of all poses.
An edit keeps the stored scaling (offset and scale) when the scaling of all
the new index's poses differs from it by at most ``max_scale_drift``
(relative, per dimension; default ``MAX_SCALE_DRIFT``), and otherwise
recomputes it, as ``build`` does. Kept, the scaled features of the motions
already there are bit for bit what they were, so every stored calibration
score stays valid. The price, bounded: a from-scratch build of the same
files would scale by ``s_full`` instead of ``s_kept``; every Euclidean
distance the matcher computes (kNN, SPRING local costs, spreads) is then
within a factor ``[min r, max r]`` of the build's, r = s_full / s_kept, so
within ``1 +- drift``, and a normalized distance (a ratio of two such
distances), a threshold or a confidence within ``(1 + drift) / (1 - drift)``
as long as the same pairs are scored (docs/matching.md, "Adding to an
index", measures it). ``max_scale_drift=0`` gives the build's scaling always.

**Matcher data** (``with_matching``): the patterns and the calibration
record are recomputed with ``index.matching.calibrate``, given the stored
record's pair scores (``index.matching.reusable_pairs``): every sampling
choice of the calibration is a hash of names, so the new record is the one a
from-scratch ``compute_matching`` of the new index gives (to float rounding,
``tests/index/test_edit.py`` checks 1e-9), and only the (query, pattern)
SPRING runs that did not exist before are done (and the kNN gating merges
the added poses into the stored neighbours): the added motions' patterns
against their queries, the added motions as queries, the pairs whose kNN
gating or random pick changed. Not reused (a full calibration, as
``build``): a recomputed scaling, other run settings, a record of an older
sampling version. The confidence of ``best`` candidates
(``index.matching.confidence_for``) is fitted anew after every edit, on the
stored candidate rows of the queries whose stream did not change and new
streams of the others (all 80 when the threshold moved: a fixed cost).
Added motions go last, in the order given; a rebuild from a sorted file list
may order motions differently, which changes nothing but motion numbers.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from .errors import UsageError
from .store import TorqueIndex, compute_scaling

#: largest relative change of any dimension's scale for which an edit keeps
#: the stored scaling (and so reuses the stored calibration scores)
MAX_SCALE_DRIFT = 0.02


def scale_drift(kept: np.ndarray, full: np.ndarray) -> float:
    """max over dimensions of ``|full / kept - 1|``: how far the scaling of
    all poses (``full``, (D,)) is from the one kept (``kept``)."""
    kept, full = np.asarray(kept, dtype=np.float64), np.asarray(full, dtype=np.float64)
    return float(np.max(np.abs(full / kept - 1.0), initial=0.0))


def with_matching(index: TorqueIndex, like: TorqueIndex | None = None) -> TorqueIndex:
    """Compute ``index.matching`` (patterns, calibration record) with the
    settings ``like``'s stored data was made with (default: the matcher's
    defaults), reusing ``like``'s stored pair scores where they are valid
    (module doc); returns ``index``. The work done (pairs run / reused, and
    why nothing was reused) is added to the last entry of
    ``index.metadata["build"]["edits"]`` when there is one."""
    from .matching import ModelSettings, compute_matching, reusable_pairs

    settings = like.matching.settings if like is not None and like.matching is not None else ModelSettings()
    reuse, why = reusable_pairs(like, index, settings) if like is not None else ({}, "no previous index")
    index.matching = compute_matching(index, settings, reuse, like if reuse else None)
    if like is not None and like.search_cover is not None:  # the kNN cover `build` stored: redo it for these poses
        from .build import store_search_cover

        store_search_cover(index, like.search_cover_settings)
    rec = index.matching.record
    edits = (index.metadata or {}).get("build", {}).get("edits")
    if edits and rec is not None:
        edits[-1]["calibration"] = {
            **rec.stats.to_dict(),
            "seconds": round(rec.seconds, 3),
            **({"full": why} if why else {}),
        }
    return index


def motion_features(index: TorqueIndex) -> list[np.ndarray]:
    """The stored raw features of every motion, (F_i, D) float32 views."""
    s = index.motion_start
    return [index.features[s[i] : s[i + 1]] for i in range(len(index.motions))]


def _rebuilt(
    index: TorqueIndex, feats: list[np.ndarray], recs: list[dict], change: dict, max_scale_drift: float
) -> TorqueIndex:
    meta = dict(index.metadata or {})
    build = dict(meta.get("build") or {})
    build["edits"] = list(build.get("edits") or []) + [change]
    x, pose_motion, pose_frame, motion_start, motions, groups = TorqueIndex.assemble(feats, recs, index.config)
    offset, scale = compute_scaling(x, index.scaling, groups)
    drift = scale_drift(index.scale, scale)
    change["scale_drift"] = float(f"{drift:.3g}")
    change["scaling"] = "recomputed" if drift > max_scale_drift else "kept"
    if change["scaling"] == "kept":
        offset, scale = index.offset, index.scale
    # one index, scaled once (the scaled copy of every pose is the costly part: ~1 s at 1M poses)
    return TorqueIndex(
        x, pose_motion, pose_frame, motion_start, offset, scale, motions, index.config, {"build": build}, index.scaling
    )


def add_features(
    index: TorqueIndex,
    features: Sequence[np.ndarray],
    records: Sequence[dict],
    max_scale_drift: float = MAX_SCALE_DRIFT,
) -> TorqueIndex:
    """A new index: ``index``'s motions, then these (features (F_i, D) raw,
    computed with ``index.config``; records as ``build.compute_features``
    makes them), with ``index``'s scaling unless it drifted by more than
    ``max_scale_drift`` (module doc). ``index`` itself is not changed."""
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
    recs = [dict(m) for m in index.motions] + [dict(r) for r in records]
    return _rebuilt(index, feats, recs, change, max_scale_drift)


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


def remove_motions(index: TorqueIndex, motions: Sequence[str], max_scale_drift: float = MAX_SCALE_DRIFT) -> TorqueIndex:
    """A new index without the named motions (names or numbers), with
    ``index``'s scaling unless it drifted by more than ``max_scale_drift``."""
    drop = {find_motion(index, m) for m in motions}
    keep = [i for i in range(len(index.motions)) if i not in drop]
    if not keep:
        raise UsageError("removing every motion would leave an empty index")
    feats = motion_features(index)
    change = {"removed": [str(index.motions[i].get("name")) for i in sorted(drop)]}
    return _rebuilt(index, [feats[i] for i in keep], [dict(index.motions[i]) for i in keep], change, max_scale_drift)


def add_files(
    index: TorqueIndex,
    files: Sequence[str | os.PathLike],
    label: str | None = None,
    jobs: int = 1,
    progress: TextIO | None = None,
    max_scale_drift: float = MAX_SCALE_DRIFT,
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
    return add_features(index, feats, recs, max_scale_drift), report
