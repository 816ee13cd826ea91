"""The index file (``.tqm``): pose features of a motion database plus everything
needed to query it with exactly the features it was built with.

File layout: a numpy ``.npz`` written with ``np.savez`` (no pickle; read with
``allow_pickle=False``) holding

* ``features``      (N, D) float32, raw (unscaled) pose features, N poses
* ``pose_motion``   (N,) int32, the motion each pose belongs to
* ``pose_frame``    (N,) int32, the pose's frame within its motion
* ``motion_start``  (M+1,) int64, poses of motion i are ``motion_start[i]:motion_start[i+1]``
* ``scale_offset``, ``scale_scale`` (D,) float64, the scaling
  ``scaled = (features - offset) / scale``
* the matcher's data (``index.matching``, optional: absent for an index of
  fewer than two labelled classes only in its calibration part):
  ``pat_motion``, ``pat_offset``, ``pat_length`` (P,) int64 and
  ``pat_spread`` (P,) float64, the SPRING patterns; ``cal_scale_queries``
  (P, K) int64 and ``cal_scale_scores`` (P, K) float64, the scale run;
  ``cal_queries`` (Q,), ``cal_ptr`` (Q+1,), ``cal_pattern`` (nnz,) int64 and
  ``cal_score`` (nnz,) float64, the threshold run (``index.matching``);
  optional, what ``add``/``remove`` reuse: ``cal_gate_ptr`` (Q+1,) int64,
  ``cal_gate_pose`` (R, knn_k) int32 and ``cal_gate_dist`` (R, knn_k)
  float64, the threshold run's kNN neighbours, and ``conf_query``,
  ``conf_distance``, ``conf_frames``, ``conf_right`` (n,), the candidates the
  ``best`` confidence was fitted on (its coefficients are in the metadata's
  ``matching.confidence``, with ``matching.sampling``, the sampling version)
* the kNN's cover (optional, written by ``build``; computed at load
  when absent): ``search_cover_rep`` (R,) int32, one member pose per group
  (the representative: since the k-means refinement the member nearest the
  group mean; the search itself uses the means, computed at load), and
  ``search_cover_of`` (N,) int32, each pose's group number
  (``index.neighbours.cover_poses``; its settings in the metadata's ``search``,
  "refine" absent in files written before it: an unrefined greedy cover)
* ``metadata``      uint8, UTF-8 JSON: format name ``"torquematch-index"``,
  ``format_version`` 2, the feature config (``FeatureConfig.to_dict()``), the
  scaling (method, offset, scale), per-motion metadata, build info and a
  SHA-256 ``checksum`` over every array above and the metadata itself (with
  the checksum field left out), verified on load.

Scaling methods (``SCALINGS``):

* ``"none"``:   offset 0, scale 1.
* ``"zscore"``: per dimension mean and standard deviation.
* ``"group"``:  per dimension mean, but one scale per group of dimensions
  (the 3 components of one joint's torque / position / angle vector, or one
  scalar feature), the RMS standard deviation of the group. Vectors are scaled
  isotropically, so their directions are kept, while an ankle torque no longer
  outweighs a wrist torque by two orders of magnitude.

Offsets cancel in every Euclidean distance the method uses; only the scales
change which poses are near each other.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import re
import zipfile
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .errors import IndexFileError
from .matching import CalibrationRecord, ConfidenceModel, MatchingData, ModelSettings, PatternSet, pose_pattern_table
from .validate import check_archive, check_contents, parse_metadata

FORMAT_NAME = "torquematch-index"
FORMAT_VERSION = 2  # 2: the matcher's patterns and calibration record
INDEX_EXTENSION = ".tqm"
SCALINGS = ("none", "zscore", "group")
DEFAULT_SCALING = "group"  # chosen on the HDM05 evaluation, see docs/retrieval.md

_ARRAYS = ("features", "pose_motion", "pose_frame", "motion_start", "scale_offset", "scale_scale")
_PATTERN_ARRAYS = ("pat_motion", "pat_offset", "pat_length", "pat_spread")
_RECORD_ARRAYS = ("cal_scale_queries", "cal_scale_scores", "cal_queries", "cal_ptr", "cal_pattern", "cal_score")
# the candidates the confidence was fitted on (optional: an edit reuses them, ConfidenceModel.rows)
_CONFIDENCE_ARRAYS = ("conf_query", "conf_distance", "conf_frames", "conf_right")
# the threshold run's kNN neighbours (optional: an edit merges added poses into them, CalibrationRecord.gate)
_GATE_ARRAYS = ("cal_gate_ptr", "cal_gate_pose", "cal_gate_dist")
# the two-level kNN's radius cover (optional: computed at load when absent, index.neighbours.cover_poses)
_COVER_ARRAYS = ("search_cover_rep", "search_cover_of")
#: every array a .tqm may hold, in the order the checksum reads them
_ALL_ARRAYS = _ARRAYS + _PATTERN_ARRAYS + _RECORD_ARRAYS + _CONFIDENCE_ARRAYS + _GATE_ARRAYS + _COVER_ARRAYS
_MOTION_KEYS = ("name", "label", "actor", "source", "n_frames", "rate_hz")
# Smallest scale allowed, relative to the largest: a constant dimension
# (e.g. a joint that never moves in the database) must not blow up to inf.
_MIN_RELATIVE_SCALE = 1e-9
_SCALE_ROWS = 4096  # rows per block when scaling many poses


def _tool_version() -> str:
    try:
        from importlib.metadata import version

        return version("torquematch")
    except Exception:  # not installed (running from a checkout)
        return "unknown"


# ---------------------------------------------------------------------------
# Feature configuration glue (index/features.py owns FeatureConfig)


def config_to_dict(config: Any) -> dict:
    """A plain JSON-able dict of a FeatureConfig (or of a dict)."""
    if config is None:
        raise ValueError("an index needs a feature configuration")
    if isinstance(config, dict):
        return json.loads(json.dumps(config))
    if hasattr(config, "to_dict"):
        return json.loads(json.dumps(config.to_dict()))
    raise TypeError(f"cannot store feature configuration of type {type(config).__name__}")


def config_from_dict(d: dict) -> Any:
    """``FeatureConfig.from_dict(d)``."""
    from .features import FeatureConfig

    return FeatureConfig.from_dict(d)


def config_differences(stored: dict, expected: dict) -> list[str]:
    """Human-readable list of the fields that differ between two config dicts."""
    out = []
    for key in sorted(set(stored) | set(expected)):
        a = stored.get(key, "<absent>")
        b = expected.get(key, "<absent>")
        if isinstance(a, float) and isinstance(b, float) and np.isclose(a, b, rtol=1e-12, atol=0):
            continue
        if a != b:
            out.append(f"{key}: index has {a!r}, expected {b!r}")
    return out


# ---------------------------------------------------------------------------
# Scaling


def _group_key(name: str) -> str:
    """``"l_wrist.tx"`` -> ``"l_wrist.t*"``, ``"com.y"`` -> ``"com.*"``,
    ``"l_wrist.t"`` (a magnitude) -> itself."""
    joint, _, comp = name.rpartition(".")
    if joint and comp and comp[-1].lower() in "xyz":
        return f"{joint}.{comp[:-1]}*"
    return name


def feature_groups(feature_set: str, n_dims: int) -> np.ndarray:
    """Group id per feature dimension, (D,) int: dimensions sharing an id are
    the components of one vector (one joint's torque, position or angle) or
    one scalar feature.

    Uses ``index.features.feature_names`` when available (names ending in a
    component suffix ``_x``/``_y``/``_z`` are grouped by their stem); otherwise
    vector sets (dimension a multiple of 3 with a 3-D per-joint layout: C3,
    T15, T30, P*, J*) are grouped in consecutive triples and magnitude sets
    (T5, T10) get one group per dimension.
    """
    names = None
    try:
        from .features import feature_names

        names = list(feature_names(feature_set))
    except Exception:  # an unknown set name: fall back to the layout below
        names = None
    if names is not None and len(names) == n_dims:
        ids: dict[str, int] = {}
        groups = np.array([ids.setdefault(_group_key(n), len(ids)) for n in names], dtype=np.int64)
        return groups
    # Fallback from the set names: "T30+P15" -> parts.
    parts = [p.strip() for p in str(feature_set).split("+")] if feature_set else []
    groups = []
    next_id = 0
    dims_known = 0
    for part in parts:
        m = re.fullmatch(r"([A-Za-z]+)(\d+)", part)
        if not m:
            break
        kind, dim = m.group(1).upper(), int(m.group(2))
        vector = not (kind == "T" and dim in (5, 10))
        if vector and dim % 3 == 0:
            groups.extend(np.repeat(np.arange(next_id, next_id + dim // 3), 3).tolist())
            next_id += dim // 3
        else:
            groups.extend(range(next_id, next_id + dim))
            next_id += dim
        dims_known += dim
    if dims_known == n_dims:
        return np.asarray(groups, dtype=np.int64)
    return np.arange(n_dims, dtype=np.int64)  # unknown layout: per dimension


def _column_sums(blocks: Iterable[np.ndarray]) -> np.ndarray:
    """(D,) float64 column sums of the rows of consecutive (n_i, D) float64 blocks, summed row
    after row as numpy's ``sum(axis=0)`` of their concatenation sums them (a C-ordered reduction
    over the rows adds them one by one): each block's reduction starts from the previous total."""
    total = None
    for b in blocks:
        total = np.add.reduce(b if total is None else np.vstack([total[None], b]), axis=0)
    return total


def _mean_var(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x.astype(float64).mean(axis=0)`` and ``.var(axis=0)`` of x (N, D), N > 0, bit for bit (the
    same sums in the same order: var = sum((x - mean)^2) / N), in blocks of ``_SCALE_ROWS`` rows:
    no float64 copy of every pose nor of their deviations (first-touched memory is slow)."""
    n = len(x)
    # Another memory order sums in another order, and one column is a 1-d pairwise sum to numpy:
    # numpy's own, as before.
    if not x.flags.c_contiguous or x.shape[1] == 1:
        y = np.asarray(x, dtype=np.float64)
        return y.mean(axis=0), y.var(axis=0)
    mean = _column_sums(x[a : a + _SCALE_ROWS].astype(np.float64) for a in range(0, n, _SCALE_ROWS)) / n

    def squares(a: int) -> np.ndarray:
        dev = x[a : a + _SCALE_ROWS].astype(np.float64) - mean
        return np.multiply(dev, dev, out=dev)

    return mean, _column_sums(squares(a) for a in range(0, n, _SCALE_ROWS)) / n


def compute_scaling(
    features: np.ndarray, method: str, groups: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Offset and scale (D,) float64 for ``scaled = (x - offset) / scale``.

    features : (N, D) raw features of the whole database
    method   : one of ``SCALINGS``
    groups   : (D,) group id per dimension, needed for ``"group"``
    """
    x = np.asarray(features)
    d = x.shape[1]
    if method == "none":
        return np.zeros(d), np.ones(d)
    if method not in SCALINGS:
        raise ValueError(f"unknown scaling {method!r}; choose one of {', '.join(SCALINGS)}")
    if x.shape[0] == 0:
        return np.zeros(d), np.ones(d)
    offset, var = _mean_var(x)
    if method == "zscore":
        scale = np.sqrt(var)
    else:
        if groups is None:
            raise ValueError("group scaling needs the feature groups")
        groups = np.asarray(groups)
        _, inverse = np.unique(groups, return_inverse=True)
        group_var = np.bincount(inverse, weights=var) / np.bincount(inverse)
        scale = np.sqrt(group_var[inverse])
    top = float(scale.max(initial=0.0))
    # A dimension constant over the database carries no information there;
    # give it the largest scale so a query that differs is not blown up.
    scale = np.where(scale > top * _MIN_RELATIVE_SCALE, scale, top if top > 0 else 1.0)
    return offset, scale


# ---------------------------------------------------------------------------
# The in-memory index


class TorqueIndex:
    """All poses of a motion database, raw and scaled, with a kd-tree on demand.

    Attributes
    ----------
    features : (N, D) float32, raw pose features
    scaled : (N, D) float32, ``(features - offset) / scale``
    offset, scale : (D,) float64
    pose_motion, pose_frame : (N,) int32
    motion_start : (M+1,) int64
    motions : list of M dicts with at least name, label, actor, source, n_frames, rate_hz
    config : FeatureConfig
    config_dict : dict, the stored configuration
    metadata : dict, the whole stored metadata
    scaling : str, the scaling method
    """

    def __init__(
        self,
        features: np.ndarray,
        pose_motion: np.ndarray,
        pose_frame: np.ndarray,
        motion_start: np.ndarray,
        offset: np.ndarray,
        scale: np.ndarray,
        motions: list[dict],
        config: Any,
        metadata: dict | None = None,
        scaling: str = "none",
    ):
        self.features = np.ascontiguousarray(features, dtype=np.float32)
        self.pose_motion = np.asarray(pose_motion, dtype=np.int32)
        self.pose_frame = np.asarray(pose_frame, dtype=np.int32)
        self.motion_start = np.asarray(motion_start, dtype=np.int64)
        self.offset = np.asarray(offset, dtype=np.float64)
        self.scale = np.asarray(scale, dtype=np.float64)
        self.motions = [dict(m) for m in motions]
        self.config_dict = config_to_dict(config)
        self.config = config if not isinstance(config, dict) else _config_or_dict(config)
        self.scaling = scaling
        self.metadata = metadata if metadata is not None else {}
        n, d = self.features.shape
        if self.offset.shape != (d,) or self.scale.shape != (d,):
            raise ValueError(f"scaling arrays must be ({d},)")
        if self.pose_motion.shape != (n,) or self.pose_frame.shape != (n,):
            raise ValueError(f"pose arrays must be ({n},)")
        if self.motion_start.shape != (len(self.motions) + 1,) or (n and self.motion_start[-1] != n):
            raise ValueError("motion_start must hold M+1 offsets ending at N")
        self.scaled = self.scale_features(self.features)
        self._tree = None
        #: the matcher's patterns and calibration record (``index.matching``):
        #: set by ``build`` / ``load_index``, None for a plain in-memory index
        self.matching: MatchingData | None = None
        #: the kNN's radius cover (reps (R,), rep_of (N,) int64, ``neighbours.cover_poses``) and its
        #: settings {"radius", "cap", "seed"}: set by ``build`` / ``load_index`` (when stored), else None
        self.search_cover: tuple[np.ndarray, np.ndarray] | None = None
        self.search_cover_settings: dict | None = None

    # -- construction -------------------------------------------------------
    @classmethod
    def from_features(
        cls,
        features_per_motion: Sequence[np.ndarray],
        motions: Sequence[dict],
        config: Any,
        scaling: str = DEFAULT_SCALING,
        metadata: dict | None = None,
    ) -> TorqueIndex:
        """An in-memory index from per-motion feature arrays (F_i, D); the
        scaling is computed on all of them."""
        feats, pose_motion, pose_frame, motion_start, recs, groups = cls.assemble(features_per_motion, motions, config)
        offset, scale = compute_scaling(feats, scaling, groups)
        return cls(feats, pose_motion, pose_frame, motion_start, offset, scale, recs, config, metadata, scaling)

    @staticmethod
    def assemble(
        features_per_motion: Sequence[np.ndarray], motions: Sequence[dict], config: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[dict], Any]:
        """What ``from_features`` makes an index of, before the scaling: (features (N, D)
        float32, pose_motion (N,), pose_frame (N,), motion_start (M+1,), motion records, the
        feature groups ``compute_scaling`` takes); checks shapes and finiteness."""
        if len(features_per_motion) != len(motions):
            raise ValueError(f"{len(features_per_motion)} feature arrays but {len(motions)} motion records")
        if len(motions) == 0:
            raise ValueError("an index needs at least one motion")
        dims = {np.asarray(f).shape[1] if np.ndim(f) == 2 else -1 for f in features_per_motion}
        if len(dims) != 1 or -1 in dims:
            raise ValueError(f"every motion's features must be (F_i, D) with one D; got dimensions {sorted(dims)}")
        d = dims.pop()
        lengths = np.array([len(f) for f in features_per_motion], dtype=np.int64)
        motion_start = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        feats = np.concatenate([np.asarray(f, dtype=np.float32) for f in features_per_motion], axis=0).reshape(-1, d)
        if not np.all(np.isfinite(feats)):
            bad = sorted(
                {
                    int(i)
                    for i in np.searchsorted(motion_start, np.flatnonzero(~np.isfinite(feats).all(1)), side="right") - 1
                }
            )
            names = [str(motions[i].get("name", i)) for i in bad[:5]]
            raise ValueError(f"non-finite features in motion(s) {', '.join(names)}")
        pose_motion = np.repeat(np.arange(len(motions), dtype=np.int32), lengths)
        pose_frame = (np.arange(len(feats), dtype=np.int64) - np.repeat(motion_start[:-1], lengths)).astype(np.int32)
        groups = feature_groups(config_to_dict(config).get("feature_set", ""), d)
        recs = []
        for m, n_poses in zip(motions, lengths):
            r = {k: m.get(k) for k in _MOTION_KEYS}
            r.update({k: v for k, v in m.items() if k not in r})
            if r["n_frames"] is None:
                r["n_frames"] = int(n_poses)
            recs.append(r)
        return feats, pose_motion, pose_frame, motion_start, recs, groups

    # -- queries ------------------------------------------------------------
    @property
    def n_poses(self) -> int:
        return int(self.features.shape[0])

    @property
    def n_motions(self) -> int:
        return len(self.motions)

    @property
    def n_dims(self) -> int:
        return int(self.features.shape[1])

    @property
    def rate_hz(self) -> float:
        """Frame rate of the features, Hz (the feature configuration's)."""
        rate = self.config_dict.get("rate_hz")
        if not isinstance(rate, (int, float)) or not rate > 0:
            raise ValueError(f"index: feature configuration has no valid rate_hz ({rate!r})")
        return float(rate)

    @property
    def labels(self) -> list:
        """Label per motion (None where unlabelled)."""
        return [m.get("label") for m in self.motions]

    def scale_features(self, x: np.ndarray) -> np.ndarray:
        """Scaled copy, float32, of raw features x (..., D)."""
        x = np.asarray(x)
        if x.shape[-1:] != (self.n_dims,):
            raise ValueError(f"features have {x.shape[-1] if x.ndim else 0} dimensions, the index has {self.n_dims}")
        if x.ndim < 2 or len(x) <= _SCALE_ROWS:
            return ((x.astype(np.float64) - self.offset) / self.scale).astype(np.float32)
        out = np.empty(x.shape, dtype=np.float32)
        for a in range(0, len(x), _SCALE_ROWS):  # cache-sized blocks: the same values, less memory traffic
            out[a : a + _SCALE_ROWS] = (x[a : a + _SCALE_ROWS].astype(np.float64) - self.offset) / self.scale
        return out

    def motion_features(self, i: int, scaled: bool = True) -> np.ndarray:
        """Features (F_i, D) of motion i, scaled (default) or raw; a view."""
        a, b = self.motion_start[i], self.motion_start[i + 1]
        return (self.scaled if scaled else self.features)[a:b]

    @property
    def tree(self):
        """scipy cKDTree over ``scaled`` (built on first use, once)."""
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.scaled)
        return self._tree

    def knn(self, x_scaled: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest database poses of scaled query poses.

        x_scaled : (Q, D) or (D,) scaled features
        Returns (distances, pose_indices), each (Q, k) or (k,), k clamped to N;
        distances Euclidean in scaled units, float64; indices int64.
        """
        x = np.asarray(x_scaled, dtype=np.float64)
        if x.shape[-1] != self.n_dims:
            raise ValueError(f"query has {x.shape[-1]} dimensions, the index has {self.n_dims}")
        k = int(max(1, min(k, self.n_poses)))
        dist, idx = self.tree.query(x, k=k)
        dist = np.asarray(dist, dtype=np.float64)
        idx = np.asarray(idx, dtype=np.int64)
        if k == 1:  # cKDTree squeezes the k axis for k == 1
            dist = dist[..., None]
            idx = idx[..., None]
        return dist, idx

    def subset(self, motion_indices: Iterable[int], scaling: str | None = None) -> TorqueIndex:
        """A new in-memory index of some motions (scaling recomputed on them)."""
        sel = [int(i) for i in motion_indices]
        return TorqueIndex.from_features(
            [self.motion_features(i, scaled=False) for i in sel],
            [self.motions[i] for i in sel],
            self.config,
            scaling=scaling or self.scaling,
        )

    def __repr__(self) -> str:
        return (
            f"TorqueIndex({self.n_motions} motions, {self.n_poses} poses, "
            f"{self.n_dims}-D {self.config_dict.get('feature_set', '?')}, scaling {self.scaling})"
        )


def _config_or_dict(d: dict) -> Any:
    """FeatureConfig of a dict, or the dict itself when it is not one (an
    in-memory index of made-up features in tests; load_index checks files)."""
    try:
        return config_from_dict(d)
    except (ValueError, TypeError):
        return dict(d)


# ---------------------------------------------------------------------------
# File I/O


def _checksum(arrays: dict[str, np.ndarray], meta_without_checksum: dict) -> str:
    h = hashlib.sha256()
    for name in [a for a in _ALL_ARRAYS if a in arrays]:
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.reshape(-1).view(np.uint8))  # the array's bytes in place (what tobytes copies out)
    h.update(json.dumps(meta_without_checksum, sort_keys=True, separators=(",", ":")).encode())
    return h.hexdigest()


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    return x


def save_index(index: TorqueIndex, path: str | os.PathLike, build_info: dict | None = None) -> Path:
    """Write an in-memory index to ``path`` (atomically: temp file + rename)."""
    path = Path(path)
    arrays = {
        "features": index.features,
        "pose_motion": index.pose_motion,
        "pose_frame": index.pose_frame,
        "motion_start": index.motion_start,
        "scale_offset": index.offset,
        "scale_scale": index.scale,
    }
    info = {
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "tool": "torquematch",
        "tool_version": _tool_version(),
    }
    info.update(build_info or {})
    matching = None
    if index.matching is not None:
        md = index.matching
        pats, rec = md.patterns, md.record
        arrays.update(pat_motion=pats.motion, pat_offset=pats.offset, pat_length=pats.length, pat_spread=pats.spread)
        if rec is not None:
            arrays.update(
                cal_scale_queries=rec.scale_queries,
                cal_scale_scores=rec.scale_scores,
                cal_queries=rec.queries,
                cal_ptr=rec.ptr,
                cal_pattern=rec.pattern,
                cal_score=rec.score,
            )
        if rec is not None and rec.gate is not None:
            gp, gi, gd = rec.gate
            arrays.update(zip(_GATE_ARRAYS, (gp, gi.astype(np.int32), gd)))  # pose ids fit int32: a quarter less
        if rec is not None and md.confidence is not None and md.confidence.rows is not None:
            arrays.update(zip(_CONFIDENCE_ARRAYS, md.confidence.rows))
        matching = {
            "settings": md.settings.run_key(),
            "calibrated": rec is not None,
            "seconds": round(rec.seconds, 3) if rec is not None else 0.0,
            "sampling": md.sampling,
            "confidence": None if md.confidence is None else md.confidence.to_dict(),
        }
    search = None
    if index.search_cover is not None and len(index.search_cover[1]) == index.n_poses:
        reps, rep_of = index.search_cover
        arrays.update(search_cover_rep=reps.astype(np.int32), search_cover_of=rep_of.astype(np.int32))
        search = {"cover": dict(index.search_cover_settings or {})}
    meta = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "feature_config": index.config_dict,
        "scaling": {"method": index.scaling, "offset": index.offset.tolist(), "scale": index.scale.tolist()},
        "n_poses": index.n_poses,
        "n_dims": index.n_dims,
        "motions": index.motions,
        "build": info,
        "matching": matching,
    }
    if search is not None:  # only when stored: an index without it keeps its old metadata (and checksum)
        meta["search"] = search
    meta = _jsonable(meta)
    meta["checksum_sha256"] = _checksum(arrays, meta)
    blob = np.frombuffer(json.dumps(meta, sort_keys=True).encode("utf-8"), dtype=np.uint8)
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as fh:  # a file object, so np.savez does not append ".npz"
        np.savez(fh, metadata=blob, **arrays)
    os.replace(tmp, path)
    index.metadata = meta
    return path


def write_index(
    path: str | os.PathLike,
    features_per_motion: Sequence[np.ndarray],
    motions: Sequence[dict],
    config: Any,
    scaling: str = DEFAULT_SCALING,
    build_info: dict | None = None,
) -> TorqueIndex:
    """Write an index file and return the index.

    path : output file (``.tqm`` by convention)
    features_per_motion : list of M raw feature arrays (F_i, D)
    motions : list of M dicts: name, label, actor, source, n_frames, rate_hz,
        plus anything else JSON-able (e.g. ``body`` parameters used)
    config : the FeatureConfig the features were computed with
    scaling : one of ``SCALINGS``
    """
    index = TorqueIndex.from_features(features_per_motion, motions, config, scaling=scaling)
    save_index(index, path, build_info)
    return index


def load_index(path: str | os.PathLike, expect_config: Any = None) -> TorqueIndex:
    """Read and verify an index file.

    expect_config : FeatureConfig or dict or None; when given, the index must
        have been built with exactly this configuration.
    Raises IndexFileError (user-facing, naming the file) for a missing,
    truncated, corrupt, foreign, wrong-version or mismatched file.
    """
    path = Path(path)
    if not path.exists():
        raise IndexFileError(path, "no such index file")
    if path.is_dir():
        raise IndexFileError(path, "is a directory, not an index file")
    with open(path, "rb") as fh:
        head = fh.read(4)
    if head != b"PK\x03\x04":
        raise IndexFileError(path, "not a torquematch index (not an .npz archive)" if head else "empty file")
    check_archive(path)  # declared sizes before anything is allocated
    try:
        with np.load(path, allow_pickle=False) as npz:
            names = set(npz.files)
            if "metadata" not in names:
                raise IndexFileError(
                    path,
                    "not a torquematch index (an .npz without metadata; "
                    f"holds {', '.join(sorted(names)) or 'nothing'})",
                )
            arrays = {}
            blob = npz["metadata"]
            missing = [a for a in _ARRAYS if a not in names]
            if missing:
                raise IndexFileError(path, f"not a complete torquematch index: missing array(s) {', '.join(missing)}")
            for a in _ALL_ARRAYS:
                if a in names:
                    arrays[a] = npz[a]
    except IndexFileError:
        raise
    except zipfile.BadZipFile as exc:
        what = "corrupt (archive CRC mismatch)" if "CRC" in str(exc) else "truncated or damaged archive"
        raise IndexFileError(path, f"{what}: {exc}") from None
    except (EOFError, ValueError, OSError, KeyError) as exc:
        raise IndexFileError(path, f"truncated or damaged archive: {exc}") from None
    meta = parse_metadata(path, blob)
    if meta.get("format") != FORMAT_NAME:
        raise IndexFileError(path, f"not a torquematch index (format {meta.get('format')!r})")
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        newer = isinstance(version, int) and version > FORMAT_VERSION
        raise IndexFileError(
            path,
            f"index format version {version!r}, this torquematch reads version {FORMAT_VERSION}"
            + ("; it was written by a newer torquematch" if newer else f"; rebuild it: {_rebuild_command(path, meta)}"),
        )
    stored = meta.pop("checksum_sha256", None)
    if stored is None:
        raise IndexFileError(path, "metadata has no checksum")
    actual = _checksum(arrays, meta)
    meta["checksum_sha256"] = stored
    if actual != stored:
        raise IndexFileError(path, "corrupt: SHA-256 checksum mismatch (the file changed after it was written)")
    check_contents(path, arrays, meta)
    cfg = meta.get("feature_config") or {}
    if expect_config is not None:
        diffs = config_differences(cfg, config_to_dict(expect_config))
        if diffs:
            raise IndexFileError(path, "built with another feature configuration: " + "; ".join(diffs))
    try:
        config_from_dict(cfg)
    except (ValueError, TypeError) as exc:
        raise IndexFileError(path, f"feature configuration not understood by this torquematch ({exc})") from None
    try:
        scaling = meta.get("scaling", {}).get("method", "none")
        index = TorqueIndex(
            arrays["features"],
            arrays["pose_motion"],
            arrays["pose_frame"],
            arrays["motion_start"],
            arrays["scale_offset"],
            arrays["scale_scale"],
            meta.get("motions", []),
            cfg,
            metadata=meta,
            scaling=scaling,
        )
    except (ValueError, TypeError) as exc:
        raise IndexFileError(path, f"inconsistent contents: {exc}") from None
    index.matching = _load_matching(path, index, arrays, meta.get("matching"))
    _load_cover(path, index, arrays, meta.get("search"))
    return index


def _load_cover(path: Path, index: TorqueIndex, arrays: dict, info: Any) -> None:
    """The stored kNN cover (``search_cover_*``), checked against the poses; absent: left None."""
    if not all(a in arrays for a in _COVER_ARRAYS):
        return
    from .neighbours import check_cover

    reps, rep_of = (np.asarray(arrays[a]) for a in _COVER_ARRAYS)
    try:
        if reps.dtype.kind not in "iu" or rep_of.dtype.kind not in "iu":
            raise ValueError(f"cover arrays must be integers, got {reps.dtype}, {rep_of.dtype}")
        check_cover(reps, rep_of, index.n_poses)
    except ValueError as exc:
        raise IndexFileError(path, f"inconsistent kNN cover: {exc}") from None
    index.search_cover = (reps.astype(np.int64), rep_of.astype(np.int64))
    cover = info.get("cover") if isinstance(info, dict) else None
    index.search_cover_settings = dict(cover) if isinstance(cover, dict) else {}


def _rebuild_command(path: Path, meta: dict) -> str:
    """``torquematch build ...`` with the inputs and feature set the old file
    records (placeholders where it does not)."""
    build = meta.get("build") if isinstance(meta.get("build"), dict) else {}
    inputs = build.get("inputs") if isinstance(build.get("inputs"), list) else None
    cfg = meta.get("feature_config") if isinstance(meta.get("feature_config"), dict) else {}
    fs = cfg.get("feature_set")
    ins = " ".join(str(i) for i in inputs[:5]) + (" ..." if len(inputs) > 5 else "") if inputs else "INPUT..."
    return f"`torquematch build {ins}{f' --features {fs}' if fs else ''} --out {path}`"


def _load_matching(path: Path, index: TorqueIndex, arrays: dict, info: Any) -> MatchingData | None:
    """The stored matcher data, checked against the index it belongs to."""
    if info is None or not all(a in arrays for a in _PATTERN_ARRAYS):
        return None
    try:
        settings = ModelSettings.from_dict(dict(info.get("settings") or {}))
        # records written before the hash-based sampling (no "sampling"): version 1, never reused by `add`
        sampling = int(info.get("sampling") or 1)
        motion, offset, length = (np.asarray(arrays[a], dtype=np.int64) for a in _PATTERN_ARRAYS[:3])
        spread = np.asarray(arrays["pat_spread"], dtype=np.float64)
        n = (
            np.diff(index.motion_start)[motion]
            if motion.size and motion.max() < index.n_motions and motion.min() >= 0
            else None
        )
        if (
            n is None
            or not (motion.shape == offset.shape == length.shape == spread.shape)
            or np.any(length < 1)
            or np.any(offset < 0)
            or np.any(offset + length > n)
        ):
            raise ValueError("patterns do not fit the index's motions")
        pats = PatternSet(
            motion, offset, length, spread, pose_pattern_table(index.motion_start, motion, offset, length)
        )
        rec = None
        if info.get("calibrated"):
            if not all(a in arrays for a in _RECORD_ARRAYS):
                raise ValueError("calibration record incomplete")
            rec = CalibrationRecord(
                *(np.asarray(arrays[a]) for a in _RECORD_ARRAYS), seconds=float(info.get("seconds") or 0.0)
            )
            if (
                rec.scale_scores.shape[0] != len(motion)
                or rec.ptr.shape != (len(rec.queries) + 1,)
                or rec.pattern.shape != rec.score.shape
                or (rec.pattern.size and rec.pattern.max() >= len(motion))
            ):
                raise ValueError("calibration record does not fit the patterns")
            if all(a in arrays for a in _GATE_ARRAYS):
                gp, gi, gd = (np.asarray(arrays[a]) for a in _GATE_ARRAYS)
                if (
                    gp.shape != (len(rec.queries) + 1,)
                    or gi.ndim != 2
                    or gi.shape != gd.shape
                    or (gp.size and (gp[0] != 0 or gp[-1] != len(gi) or np.any(np.diff(gp) < 0)))
                    or (gi.size and (gi.max() >= index.n_poses or gi.min() < -1))
                ):
                    raise ValueError("kNN gating rows do not fit the calibration record")
                rec.gate = (gp.astype(np.int64, copy=False), gi.astype(np.int64), gd.astype(np.float64, copy=False))
        conf = info.get("confidence")
        confidence = ConfidenceModel.from_dict(conf) if isinstance(conf, dict) else None
        if confidence is not None and rec is not None and all(a in arrays for a in _CONFIDENCE_ARRAYS):
            q, d, n, r = (np.asarray(arrays[a]) for a in _CONFIDENCE_ARRAYS)
            if not (q.ndim == 1 and q.shape == d.shape == n.shape == r.shape) or (
                q.size and not 0 <= q.min() <= q.max() < len(rec.queries)
            ):
                raise ValueError("confidence rows do not fit the calibration record")
            # copy=False: stored in these dtypes already, and read at every load (daemon start-up) for an edit
            confidence.rows = (
                q.astype(np.int64, copy=False),
                d.astype(np.float64, copy=False),
                n.astype(np.float64, copy=False),
                r.astype(bool, copy=False),
            )
    except (ValueError, TypeError, AttributeError, KeyError) as exc:
        raise IndexFileError(path, f"inconsistent matcher data: {exc}") from None
    return MatchingData(settings, pats, rec, sampling=sampling, confidence=confidence)
