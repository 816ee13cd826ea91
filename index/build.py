"""Motion files -> pose features -> an index file.

``build_index(inputs, out, config, labels=None, jobs=2)`` reads every motion
file under ``inputs`` (``index.io.iter_motion_files``; BVH, ASF/AMC with the
ASF found beside the AMC, mixed skeletons), computes its features with
``index.features.batch_features`` and writes a ``.tqm`` index
(``index.store``) holding also the matcher's patterns and calibration
record (``index.matching.compute_matching``). A file that fails is reported by name with the reason and
skipped; the build ends by saying how many files it skipped and which.

Labels, first match wins:

1. a labels file: CSV lines ``path_or_name,label`` (a header line
   ``path,label`` or ``name,label`` is allowed) or JSON ``{name: label}``;
   keys match the file's path as given, its absolute path, its file name or
   its stem;
2. a JSON sidecar ``X.json`` beside ``X.bvh`` holding ``{"content": i}`` with
   ``content_label.txt`` in the same folder (Bandai Namco): line i, 0-based;
3. ``Motion.metadata["label"]`` set by the reader (HDM05 file names);
4. otherwise the motion is kept with label None.
"""

from __future__ import annotations

import csv
import json
import multiprocessing
import os
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from .errors import LabelFileError, TorquematchError, UsageError
from .io import read_json_or_text
from .matching import ModelSettings, compute_matching
from .neighbours import COVER_CAP, COVER_RADIUS, COVER_REFINE, cover_poses
from .progress import STDERR
from .store import DEFAULT_SCALING, TorqueIndex, config_to_dict, save_index

# ---------------------------------------------------------------------------
# Labels


def read_labels(path: str | os.PathLike) -> dict[str, str]:
    """``{path_or_name: label}`` from a CSV or JSON labels file."""
    data = read_json_or_text(path, "labels file", "{name: label}", LabelFileError,
                             lambda text: _csv_labels(Path(path), text))  # fmt: skip
    return {str(k): (None if v is None else str(v)) for k, v in data.items()}


def _csv_labels(path: Path, text: str) -> dict[str, str]:
    """``path_or_name,label`` rows; blank lines, ``#`` comments and a header row skipped."""
    out: dict[str, str] = {}
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
            continue
        if len(row) < 2:
            raise LabelFileError(f"{path}, line {lineno}: expected 'path_or_name,label', found {','.join(row)!r}")
        key, label = row[0].strip(), row[1].strip()
        if not key:  # e.g. an empty ",," line in CMU's trial table
            continue
        if lineno == 1 and key.lower() in ("path", "name", "file", "path_or_name") and label.lower() == "label":
            continue
        out[key] = label
    return out


def _lookup_label(labels: dict[str, str] | None, path: Path, given: str) -> tuple[bool, str | None]:
    if not labels:
        return False, None
    for key in (given, str(path), str(path.resolve()), path.name, path.stem):
        if key in labels:
            return True, labels[key]
    return False, None


def sidecar_label(path: str | os.PathLike) -> str | None:
    """Label from a Bandai-style sidecar ``X.json`` + ``content_label.txt``."""
    path = Path(path)
    side = path.with_suffix(".json")
    table = path.parent / "content_label.txt"
    if not side.is_file() or not table.is_file():
        return None
    try:
        content = json.loads(side.read_text(encoding="utf-8")).get("content")
        lines = [ln.strip() for ln in table.read_text(encoding="utf-8").splitlines()]
    except (ValueError, OSError, AttributeError):
        return None
    if isinstance(content, int) and 0 <= content < len(lines) and lines[content]:
        return lines[content]
    return None


# ---------------------------------------------------------------------------
# Per-file work (runs in worker processes)


def features_array(result: Any) -> np.ndarray:
    """The (F', D) array of whatever ``batch_features`` returns (an array or
    a result object with a ``features`` attribute)."""
    if isinstance(result, np.ndarray):
        return result
    if hasattr(result, "features"):
        return np.asarray(result.features)
    return np.asarray(result)


def body_info(result: Any, config_dict: dict) -> dict:
    """Body parameters used for one motion, JSON-able, as far as known."""
    info: dict[str, Any] = {}
    for key in ("body_mass_kg", "mass_kg", "body_height_m"):
        if key in config_dict:
            info[key] = config_dict[key]
    body = getattr(result, "body", None)
    if body is not None:
        for attr in ("mass_kg", "height_m", "total_mass_kg"):
            v = getattr(body, attr, None)
            if isinstance(v, (int, float, np.floating)):
                info[attr] = float(v)
    return info


def _multi_features(motion: Any, config: Any, feature_sets: Sequence[str]) -> dict[str, np.ndarray]:
    """Several feature sets of one motion from one inverse-dynamics run
    (``features.batch_physics`` + ``features_from_physics``)."""
    from .features import batch_physics, features_from_physics

    phys = batch_physics(motion, config)
    return {s: features_from_physics(phys, s) for s in feature_sets}


@dataclass
class _Job:
    path: str
    given: str
    label: str | None
    label_known: bool
    config: Any
    feature_sets: tuple[str, ...] | None = None  # several sets from one physics run


def _process(job: _Job) -> tuple[str, np.ndarray | None, dict | str]:
    """Load one file and compute its features; never raises (returns the reason)."""
    try:
        from .features import FeatureConfig, batch_features
        from .io import load_motion_at_rate

        # at the feature rate already (batch_features then does not resample): a 120 Hz BVH converts
        # only the frames it keeps; n_frames and rate_hz are the file's as load_motion reads it
        motion, n_frames, rate_hz = load_motion_at_rate(job.path, (job.config or FeatureConfig()).rate_hz)
        if job.feature_sets:
            multi = _multi_features(motion, job.config, job.feature_sets)
            result = multi[job.feature_sets[0]]
        else:
            result = batch_features(motion, job.config)
            multi = None
        feats = np.asarray(features_array(result), dtype=np.float32)
        if feats.ndim != 2 or len(feats) == 0:
            return job.path, None, f"no features computed (shape {feats.shape})"
        for f in [feats] if multi is None else multi.values():
            if not np.all(np.isfinite(f)):
                return job.path, None, "features contain NaN or inf"
        label = job.label if job.label_known else sidecar_label(job.path)
        if label is None and not job.label_known:
            label = motion.metadata.get("label")
        rec = {
            "name": motion.name,
            "label": None if label is None else str(label),
            "actor": motion.metadata.get("actor"),
            "source": str(Path(job.path).resolve()),
            "n_frames": int(n_frames),
            "rate_hz": float(rate_hz),
            "n_poses": int(len(feats)),
            "source_format": motion.source_format,
            "body": body_info(result, config_to_dict(job.config)),
        }
        if multi is not None:
            return job.path, {k: np.asarray(v, dtype=np.float32) for k, v in multi.items()}, rec
        return job.path, feats, rec
    except Exception as exc:  # a bad file must not end the build
        reason = str(exc) or type(exc).__name__
        prefix = "" if isinstance(exc, TorquematchError) else f"{type(exc).__name__}: "
        return job.path, None, prefix + reason


# ---------------------------------------------------------------------------


@dataclass
class BuildReport:
    """What a build read: motions kept and files skipped with reasons."""

    n_files: int = 0
    kept: list[str] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    seconds: float = 0.0


def list_inputs(inputs: Sequence[str | os.PathLike]) -> list[tuple[Path, str]]:
    """(path, as given) of every motion file under the inputs, sorted, unique."""
    from .io import iter_motion_files

    seen = set()
    out = []
    for p in iter_motion_files([str(i) for i in inputs]):
        p = Path(p)
        key = str(p.resolve())
        if key not in seen:
            seen.add(key)
            out.append((p, str(p)))
    return out


def compute_features(
    inputs: Sequence[str | os.PathLike],
    config: Any,
    labels: dict[str, str] | str | os.PathLike | None = None,
    jobs: int = 2,
    progress: TextIO | None = STDERR,
    files: Sequence[tuple[Path, str]] | None = None,
    feature_sets: Sequence[str] | None = None,
    ray: str | None = None,
) -> tuple[list[Any], list[dict], BuildReport]:
    """Features (F_i, D) and motion records of every readable file under inputs.

    Progress lines ``[n/total] name`` go to ``progress`` (None: silent).
    feature_sets : compute these sets (the config's other fields apply) from
        one physics run per file; each features entry is then a dict
        {set: (F_i, D_set)}
    ray : run the per-file physics as Ray tasks instead of ``jobs`` processes:
        a cluster address, or "local" (index/cluster.py; needs the [cluster] extra)
    Returns (features per motion, motion records, report), in input order.
    """
    t0 = time.perf_counter()
    if labels is not None and not isinstance(labels, dict):
        labels = read_labels(labels)
    files = list(files) if files is not None else list_inputs(inputs)
    report = BuildReport(n_files=len(files))
    jobs_list = []
    for path, given in files:
        known, label = _lookup_label(labels, path, given)
        jobs_list.append(_Job(str(path), given, label, known, config, tuple(feature_sets) if feature_sets else None))
    feats: list[np.ndarray] = []
    recs: list[dict] = []
    total = len(jobs_list)

    def handle(n: int, item: tuple[str, np.ndarray | None, dict | str]) -> None:
        path, f, rec = item
        if f is None:
            report.skipped.append((path, str(rec)))
            if progress:
                print(f"[{n}/{total}] {Path(path).name}: SKIPPED: {rec}", file=progress, flush=True)
            return
        feats.append(f)
        recs.append(rec)
        report.kept.append(path)
        if progress:
            print(
                f"[{n}/{total}] {Path(path).name} ({rec['n_poses']} poses, label {rec['label']})",
                file=progress,
                flush=True,
            )

    jobs = max(1, int(jobs))
    if ray is not None:  # the cluster's CPUs instead of local processes; same order, same results
        from .cluster import ray_imap

        for n, item in enumerate(ray_imap(_process, jobs_list, address=ray), start=1):
            handle(n, item)
    elif jobs == 1 or total <= 1:
        for n, job in enumerate(jobs_list, start=1):
            handle(n, _process(job))
    else:
        ctx = multiprocessing.get_context("spawn" if sys.platform == "win32" else "fork")
        with ctx.Pool(min(jobs, total)) as pool:
            # files in chunks of up to 8: the parent's ~0.8 ms per task competed with the workers for the cores
            chunk = max(1, min(8, total // (8 * jobs)))
            for n, item in enumerate(pool.imap(_process, jobs_list, chunksize=chunk), start=1):
                handle(n, item)
    report.seconds = time.perf_counter() - t0
    return feats, recs, report


def store_search_cover(index: TorqueIndex, settings: dict | None = None) -> float:
    """Compute the kNN's cover (``neighbours.cover_poses``; default settings, or the "radius",
    "cap", "seed" and "refine" of ``settings``, e.g. the stored cover's of an index being
    edited: a cover stored without "refine" was not refined, and its edit is not either) onto
    ``index.search_cover`` for ``save_index`` to store, so that loading needs no pass over the
    poses; returns the seconds it took (~10 s per 100k poses, most of it the greedy cover)."""
    t = time.perf_counter()
    if settings is None:
        cs = {"radius": COVER_RADIUS, "cap": COVER_CAP, "seed": 0, "refine": COVER_REFINE}
    else:
        kept = {k: v for k, v in settings.items() if k in ("radius", "cap", "seed", "refine")}
        cs = {"radius": COVER_RADIUS, "cap": COVER_CAP, "seed": 0, "refine": 0, **kept}
    index.search_cover = cover_poses(index.scaled, **cs)
    index.search_cover_settings = cs
    return time.perf_counter() - t


def build_index(
    inputs: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    config: Any,
    labels: dict[str, str] | str | os.PathLike | None = None,
    jobs: int = 2,
    scaling: str = DEFAULT_SCALING,
    progress: TextIO | None = STDERR,
    matching: ModelSettings | None = None,
    ray: str | None = None,
) -> tuple[TorqueIndex, BuildReport]:
    """Build an index file from motion files; returns (index, report).

    matching : settings of the matcher's patterns and calibration stored in
        the file (default ``ModelSettings()``, the matcher's defaults)
    ray : per-file physics on Ray (see ``compute_features``) instead of ``jobs`` processes.

    Raises ValueError (user-facing) when no file could be read.
    """
    feats, recs, report = compute_features(inputs, config, labels, jobs, progress, ray=ray)
    if progress and report.skipped:
        print(f"skipped {len(report.skipped)} of {report.n_files} files:", file=progress)
        for path, reason in report.skipped:
            print(f"  {path}: {reason}", file=progress)
    if not feats:
        raise UsageError(
            f"no motion could be read from {', '.join(map(str, inputs))} "
            f"({report.n_files} files found, {len(report.skipped)} failed)"
        )
    t_index = time.perf_counter()
    index = TorqueIndex.from_features(feats, recs, config, scaling=scaling)
    t_assemble = time.perf_counter() - t_index
    # The kNN cover and the calibration read the same scaled poses and nothing of each other: with
    # more than one job the cover runs on a thread beside the calibration's (its tree queries, like
    # the calibration's matrix products and compiled recurrences, release the GIL).
    with ThreadPoolExecutor(1) as pool:
        cover = pool.submit(store_search_cover, index) if jobs > 1 else None
        t_cal = time.perf_counter()
        index.matching = compute_matching(index, matching, workers=jobs)  # the calibration on `jobs` threads
        t_cal = time.perf_counter() - t_cal
        if progress:
            n_pat = len(index.matching.patterns)
            print(f"matcher patterns and calibration: {n_pat} patterns, {t_cal:.1f} s", file=progress)
        t_cover = cover.result() if cover is not None else store_search_cover(index)
    t_index = time.perf_counter() - t_index
    if progress:
        print(f"kNN cover: {len(index.search_cover[0])} representatives, {t_cover:.1f} s", file=progress)
    save_index(
        index,
        out,
        build_info={
            "calibration_seconds": round(t_cal, 3),
            "cover_seconds": round(t_cover, 3),
            # from the features to the index ready to save: assembly, then calibration and cover
            # (side by side with --jobs > 1, so not their sum)
            "index_seconds": round(t_index, 3),
            "assemble_seconds": round(t_assemble, 3),
            "inputs": [str(Path(i).resolve()) for i in inputs],
            "n_files": report.n_files,
            "skipped": [{"path": p, "reason": r} for p, r in report.skipped],
            "seconds": round(report.seconds, 3),
        },
    )
    return index, report
