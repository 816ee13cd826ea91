"""What the streaming matcher needs from an index, computed once by ``build``.

Everything here depends only on the index and a few settings, so
``index.build.build_index`` computes it and ``index.store`` keeps it in the
``.tqm``; the daemon then loads it instead of recomputing it at every start.

* **Patterns** (``PatternSet``, ``build_patterns``): a database motion up to
  ``max_pattern_s`` long is one SPRING pattern; a longer one is split into
  windows of ``window_s`` with ``window_overlap`` overlap (labelled as their
  motion, with their frame offset).
* **Calibration record** (``CalibrationRecord``), two SPRING runs whose cost
  grows linearly with the pose count:

  1. *scale run* (``score_scale_run``): every pattern is streamed against
     ``scale_queries`` time-warped motions of other classes (the same draw for
     all patterns of one label; one bank per label, reset between queries),
     giving its best whole-pattern ``d/m`` against each: a (P, K) matrix.
     Cost: P x K x query frames x pattern cells.
  2. *threshold run* (``score_threshold_run``): ``calibration_queries``
     labelled motions (evenly over labels, seeded), time-warped, each scored
     only against the patterns of the other actors that its kNN gating would
     make live (``knn_k`` neighbours of every ``gate_stride``-th frame among
     the other actors' poses, at most ``gate_patterns`` patterns, most hit
     first) plus ``calibration_patterns`` random ones: a sparse (Q, P) matrix
     of best ``d/m``. Cost: a fixed number of queries x a bounded number of
     patterns, plus Q x frames / gate_stride kNN queries.

* **Scales and threshold** (``pattern_scales``, ``query_distances``,
  ``threshold_from``): cheap functions of the record, so settings such as
  ``threshold_mode`` or ``wrong_quantile`` change without a new SPRING run.
* **Confidence** (``ConfidenceModel``, ``best_candidates``,
  ``confidence_for``): P(a ``best`` candidate's class is right | its
  distance and path length), a logistic fit on the candidates the
  threshold run's queries get when streamed in.

Every random choice is a hash of names (``pick_stable``, "stable sampling"
below), so an edit of the index (``index.edit``) recomputes the record from
the previous one's pair scores, kNN neighbours and confidence rows
(``reusable_pairs``, ``reusable_gate``, ``reusable_rows``), running only what
the edit changed, and gets what a from-scratch run gives.

``compute_matching(index, settings)`` runs all of it; ``MatchingData`` is what
the file stores.
"""

from __future__ import annotations

import hashlib
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from .errors import MatcherError
from .spring import SpringBank

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

    from .store import TorqueIndex

__all__ = [
    "ModelSettings",
    "PatternSet",
    "CalibrationRecord",
    "Calibration",
    "MatchingData",
    "PoseSearch",
    "build_patterns",
    "time_warp",
    "pick_stable",
    "top_per_motion",
    "PairScorer",
    "PairKeys",
    "motion_names",
    "pattern_keys",
    "same_scaling",
    "RunStats",
    "reusable_pairs",
    "SAMPLING_VERSION",
    "score_scale_run",
    "score_threshold_run",
    "pattern_scales",
    "query_distances",
    "class_distances",
    "ConfidenceModel",
    "CONFIDENCE_LIVE",
    "best_candidates",
    "fit_confidence",
    "confidence_for",
    "reusable_rows",
    "reusable_gate",
    "threshold_from",
    "calibrate",
    "compute_matching",
]


class PoseSearch(Protocol):
    """The kNN the streaming matcher gates with (``TorqueIndex.knn``
    or any approximate search with the same call)."""

    def knn(self, x_scaled: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(Q, D) scaled queries -> (distances, pose indices), each (Q, k)."""
        ...


@dataclass(frozen=True)
class ModelSettings:
    """Settings the index-derived matcher data (patterns, scales, threshold)
    depends on; ``stream.matcher.MatcherConfig`` extends them with the live
    settings. Times in seconds. ``RUN_FIELDS`` change the SPRING runs of the
    calibration; the others only how their record is read."""

    #: patterns: whole motions up to this long, longer ones cut into windows
    #: of ``window_s`` overlapping by ``window_overlap``
    max_pattern_s: float = 8.0
    window_s: float = 3.0
    window_overlap: float = 0.5
    #: SPRING step penalty for non-diagonal steps, times the pattern's spread
    step_penalty: float = 0.0
    #: poses per kNN query
    knn_k: int = 16
    #: threshold run: queries, random patterns per query besides the gated ones
    calibration_queries: int = 80
    calibration_patterns: int = 32
    calibration_warp: tuple[float, float] = (0.8, 1.25)
    calibration_seed: int = 0
    #: scale run: other-class motions every pattern is scored against
    scale_queries: int = 24
    #: threshold run's gating: kNN of every gate_stride-th query frame, at
    #: most gate_patterns patterns per query
    gate_stride: int = 3
    gate_patterns: int = 64
    #: normalized distance d / (m * scale_p): scale_p = "wrong": a quantile
    #: (``wrong_quantile``) of pattern p's best d/m against the scale run's
    #: motions of other classes; "spread": its frames' mean distance to
    #: their centroid; "length": 1
    normalize: str = "wrong"
    wrong_quantile: float = 0.1
    #: "reject": reject ``reject_fraction`` of unknown-class actions (a
    #: quantile of the wrong-class distances); "quantile": detect
    #: ``threshold_quantile`` of known-class actions (a quantile of the
    #: correct-class distances); "youden": best split of the two (most
    #: detected-known plus rejected-unknown); "equal": where the shares of
    #: detected known and rejected unknown actions are equal (equal error)
    threshold_mode: str = "reject"
    reject_fraction: float = 0.2
    threshold_quantile: float = 0.95
    #: multiplies the calibrated threshold
    threshold_margin: float = 1.0
    #: upper bound of a calibrated threshold with normalize="spread": a
    #: motionless stream at a pattern's centroid pose scores about 1 (a bit
    #: above that is safe because min_activity rejects still segments)
    still_cap: float | None = 1.1

    RUN_FIELDS = (
        "max_pattern_s",
        "window_s",
        "window_overlap",
        "step_penalty",
        "knn_k",
        "calibration_queries",
        "calibration_patterns",
        "calibration_warp",
        "calibration_seed",
        "scale_queries",
        "gate_stride",
        "gate_patterns",
    )

    def run_key(self) -> dict:
        """The fields a stored record must match to be reused, JSON-able."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items() if k in self.RUN_FIELDS}

    @classmethod
    def from_dict(cls, d: dict) -> ModelSettings:
        known = {f.name for f in fields(cls)}
        kw = {k: (tuple(v) if k == "calibration_warp" else v) for k, v in d.items() if k in known}
        return cls(**kw)


# ---------------------------------------------------------------------------
# Patterns


@dataclass
class PatternSet:
    """The SPRING patterns of an index: whole motions or windows of them.

    motion, offset, length : (P,) int64, owning motion, first frame within it,
        length in frames
    spread : (P,) float64, mean distance of the pattern's frames to their
        centroid (scaled units): what a stream holding one still pose near
        the centroid would score per frame
    pose_patterns : (N, K) int64, the patterns covering each pose, -1 padded
    """

    motion: np.ndarray
    offset: np.ndarray
    length: np.ndarray
    spread: np.ndarray
    pose_patterns: np.ndarray

    def __len__(self) -> int:
        return len(self.motion)

    def normalizer(self, mode: str) -> np.ndarray:
        """(P,) divisor turning a SPRING distance into the normalized one:
        ``m`` ("length") or ``m * spread`` ("spread")."""
        if mode == "length":
            return self.length.astype(np.float64)
        return self.length * np.maximum(self.spread, 1e-9)

    def data(self, index: TorqueIndex, p: int) -> np.ndarray:
        """Scaled features (m, D) of pattern p (a view)."""
        a = int(index.motion_start[self.motion[p]] + self.offset[p])
        return index.scaled[a : a + int(self.length[p])]


def pattern_frames(settings: ModelSettings, rate_hz: float) -> tuple[int, int]:
    """(longest whole-motion pattern, window length), frames."""
    return (max(1, int(round(settings.max_pattern_s * rate_hz))), max(1, int(round(settings.window_s * rate_hz))))


def pose_pattern_table(
    motion_start: np.ndarray, motion: np.ndarray, offset: np.ndarray, length: np.ndarray
) -> np.ndarray:
    """(N, K) int64: the patterns covering each pose, -1 padded (vectorized)."""
    n_poses = int(motion_start[-1])
    pid = np.repeat(np.arange(len(motion)), length)
    first = np.repeat(motion_start[motion] + offset - np.cumsum(length) + length, length)
    pose = first + np.arange(len(pid))
    order = np.argsort(pose, kind="stable")
    pose, pid = pose[order], pid[order]
    counts = np.bincount(pose, minlength=n_poses)
    k = int(counts.max()) if len(counts) else 1
    rank = np.arange(len(pose)) - np.repeat(np.cumsum(counts) - counts, counts)
    table = np.full((n_poses, max(k, 1)), -1, dtype=np.int64)
    table[pose, rank] = pid
    return table


def build_patterns(index: TorqueIndex, max_frames: int, window_frames: int, overlap: float) -> PatternSet:
    """Split the index's motions into SPRING patterns (see module doc)."""
    hop = max(1, int(round(window_frames * (1.0 - overlap))))
    motion, offset, length = [], [], []
    for i, n in enumerate(np.diff(index.motion_start).tolist()):
        if n <= 0:
            continue
        if n <= max_frames:
            offs, lens = [0], [n]
        else:
            offs = list(range(0, n - window_frames + 1, hop))
            if offs[-1] + window_frames < n:  # cover the tail
                offs.append(n - window_frames)
            lens = [window_frames] * len(offs)
        motion += [i] * len(offs)
        offset += offs
        length += lens
    motion = np.asarray(motion, dtype=np.int64)
    offset = np.asarray(offset, dtype=np.int64)
    length = np.asarray(length, dtype=np.int64)
    # spread per pattern: segment sums over the flat pose order, no loop over patterns
    y = index.scaled.astype(np.float64)
    starts = index.motion_start[motion] + offset
    cum = np.concatenate([np.zeros((1, y.shape[1])), np.cumsum(y, axis=0)])
    centroid = (cum[starts + length] - cum[starts]) / length[:, None]
    pid = np.repeat(np.arange(len(motion)), length)
    rows = (
        np.concatenate([np.arange(a, a + m) for a, m in zip(starts.tolist(), length.tolist())])
        if len(motion)
        else np.zeros(0, dtype=np.int64)
    )
    dist = np.linalg.norm(y[rows] - centroid[pid], axis=1)
    spread = np.bincount(pid, weights=dist, minlength=len(motion)) / np.maximum(length, 1)
    table = pose_pattern_table(index.motion_start, motion, offset, length)
    return PatternSet(motion, offset, length, spread, table)


def time_warp(x: np.ndarray, factor: float) -> np.ndarray:
    """Linearly resampled copy of frames ``x`` (F, D), ``factor`` times as
    many frames (factor > 1: slower performance)."""
    n = len(x)
    m = max(2, int(round(n * factor)))
    pos = np.linspace(0.0, n - 1.0, m)
    i0 = np.floor(pos).astype(np.int64)
    i1 = np.minimum(i0 + 1, n - 1)
    w = (pos - i0)[:, None]
    return (1.0 - w) * x[i0] + w * x[i1]


# ---------------------------------------------------------------------------
# The calibration record: two SPRING runs


@dataclass
class CalibrationRecord:
    """Raw results of the calibration runs (best whole-pattern d/m).

    scale_queries : (P, K) int64, per pattern the motions it was scored
        against in the scale run (-1: none)
    scale_scores : (P, K) float64, its best d/m against each (nan: none)
    queries : (Q,) int64, the threshold run's query motions
    ptr : (Q+1,) int64; query q scored patterns ``pattern[ptr[q]:ptr[q+1]]``
    pattern : (nnz,) int64, score : (nnz,) float64, their best d/m
    seconds : cost of the two runs
    stats : their work (pairs run and reused; not stored in the file)
    gate : the kNN neighbours of the threshold run's queries (below)
    """

    scale_queries: np.ndarray
    scale_scores: np.ndarray
    queries: np.ndarray
    ptr: np.ndarray
    pattern: np.ndarray
    score: np.ndarray
    seconds: float = 0.0
    stats: RunStats = field(default_factory=lambda: RunStats())
    #: the threshold run's kNN gating, per query its strided frames' ``knn_k``
    #: neighbours: (ptr (Q+1,) rows per query, pose (R, knn_k) int64, -1
    #: padded, distance (R, knn_k) float64, inf padded); an edit merges the
    #: added poses into them instead of querying every frame again (None: not kept)
    gate: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


def _labels_actors(index: TorqueIndex) -> tuple[np.ndarray, np.ndarray]:
    labels = np.array([str(m.get("label")) if m.get("label") not in (None, "") else "" for m in index.motions])
    actors = np.array([str(m.get("actor") or "") for m in index.motions])
    return labels, actors


# -- stable sampling ------------------------------------------------------------
# Every random choice of the calibration is a hash of names (motion, label,
# actor) and the seed, never a draw from one shared generator: a motion's
# warp, whether it is a query, which random patterns a query is scored
# against, which actor group it is in, do not depend on what else the index
# holds, so adding or removing a motion changes only the choices it takes
# part in, and ``calibrate`` with the previous record's scores (``reuse``)
# gives the record a from-scratch run gives (``index.edit``).

#: version of the sampling rules above; a stored record of another version
#: (1: one seeded generator, before incremental add) is recomputed, not reused
SAMPLING_VERSION = 2
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def stable_hash(text: str) -> int:
    """64-bit hash of ``text`` (BLAKE2b), the same in every process and run
    (unlike the salted ``hash``): the calibration's sampling choices, and
    which worker owns a stream (stream/executor.py). A lone surrogate (a
    stream id or file name that is not valid UTF-8) hashes too."""
    return int.from_bytes(hashlib.blake2b(text.encode("utf-8", "surrogatepass"), digest_size=8).digest(), "little")


def mix64(a: np.ndarray | int, b: np.ndarray | int) -> np.ndarray:
    """Hash (uint64, elementwise) of the pair (a, b): splitmix64's finalizer
    of ``a ^ (b * golden)``, wrapping arithmetic."""
    with np.errstate(over="ignore"):
        z = np.asarray(a, dtype=np.uint64) ^ (np.asarray(b, dtype=np.uint64) * _GOLDEN)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def motion_keys(index: TorqueIndex, seed: int) -> np.ndarray:
    """(M,) uint64 per motion, a hash of its name and ``seed``."""
    return np.array([stable_hash(f"{seed}|{m.get('name')}") for m in index.motions], dtype=np.uint64).reshape(-1)


def pick_stable(labels: np.ndarray, keys: np.ndarray, n: int, salt: int) -> np.ndarray:
    """Up to ``n`` labelled motions, evenly over labels: round-robin through
    the labels, each label's motions in the order of ``mix64(key, salt)``,
    the labels in the order of their own hash. A motion added to the index
    enters only where its hash ranks; which others are picked is unchanged
    unless it displaces one (or its label is new)."""
    labelled = np.flatnonzero(labels != "")
    order_of = mix64(keys, salt)
    per_label = {}
    for lb in np.unique(labels[labelled]).tolist():
        mem = labelled[labels[labelled] == lb]
        per_label[lb] = list(mem[np.lexsort((mem, order_of[mem]))])[::-1]  # pop() takes the lowest hash first
    lab_order = sorted(per_label, key=lambda lb: (int(mix64(stable_hash(lb), salt)), lb))
    out: list[int] = []
    while len(out) < min(n, labelled.size):
        for lb in lab_order:
            if per_label[lb] and len(out) < n:
                out.append(int(per_label[lb].pop()))
    return np.asarray(out, dtype=np.int64)


def warp_factor(key: int, settings: ModelSettings) -> float:
    """The time warp of a motion's calibration query, from its key: uniform
    in ``calibration_warp``."""
    lo, hi = settings.calibration_warp
    u = float(mix64(key, stable_hash("warp"))) / 2.0**64
    return float(lo + (hi - lo) * u)


def _query_frames(index: TorqueIndex, q: int, settings: ModelSettings, factor: float) -> np.ndarray:
    max_q = int(round(2 * settings.max_pattern_s * index.rate_hz))
    xq = index.motion_features(q, scaled=True).astype(np.float64)[:max_q]
    return time_warp(xq, factor)


def actor_groups(labels: np.ndarray, actors: np.ndarray) -> np.ndarray:
    """(M,) group per motion for the threshold run: 0/1 by a hash of its
    actor's name (if that leaves a group empty, alternately in sorted name
    order), -1 for an unknown actor or with fewer than two actors."""
    names = sorted(set(actors[labels != ""].tolist()) - {""})
    if len(names) < 2:
        return np.full(len(actors), -1)
    g = {a: stable_hash(f"group|{a}") & 1 for a in names}
    if len(set(g.values())) < 2:
        g = {a: i % 2 for i, a in enumerate(names)}
    return np.array([g.get(a, -1) for a in actors.tolist()], dtype=np.int64)


def top_per_motion(score: np.ndarray, motion: np.ndarray, top_n: int) -> np.ndarray:
    """Positions of the ``top_n`` best (smallest) ``score`` (n,) with at most
    one per ``motion`` (n,), best first, ties in position order: the
    candidates a ``best`` report offers (``StreamMatcher.best``, and the
    confidence fit's replay of it, ``best_candidates``)."""
    order = np.lexsort((score, motion))  # per motion, best first
    first = np.ones(order.size, dtype=bool)
    first[1:] = motion[order][1:] != motion[order][:-1]
    sel = order[first]
    return sel[np.argsort(score[sel], kind="stable")][:top_n]


def _bank(
    index: TorqueIndex, pats: PatternSet, ids: np.ndarray, settings: ModelSettings, eps: np.ndarray | None = None
) -> SpringBank:
    """A bank of patterns ``ids``; ``eps`` (len(ids),) their match thresholds
    (None: -1, never reports: plain subsequence DTW)."""
    bank = SpringBank(index.n_dims, capacity=max(len(ids), 1))
    for j, p in enumerate(ids.tolist()):
        bank.add_pattern(
            p,
            pats.data(index, p),
            eps=-1.0 if eps is None else float(eps[j]),
            penalty=settings.step_penalty * float(pats.spread[p]),
        )
    return bank


@dataclass
class RunStats:
    """Work of a calibration: (query, pattern) SPRING runs done and reused
    (from a previous record), and the DTW cells done (query frames x pattern
    frames, summed). What ``index.edit`` reports for an add or a remove."""

    pairs_run: int = 0
    pairs_reused: int = 0
    cells: int = 0
    #: the confidence fit after the runs (``confidence_for``), s, and its queries whose rows were reused
    confidence_s: float = 0.0
    confidence_queries_reused: int = 0
    #: the threshold run's kNN gating: query frames searched in the full kd-tree / merged from stored rows
    knn_rows_full: int = 0
    knn_rows_merged: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


PairKey = tuple[str, str, int, int]  # (query motion name, pattern's motion name, offset, length)


# What ties stored work (pair scores, kNN gating rows, confidence rows) to the motions and patterns
# of another index: names, and the scaling. One definition for every reuse below.


def motion_names(index: TorqueIndex) -> tuple[list[str], np.ndarray]:
    """Each motion's name and (M,) bool: whether no other motion of the index
    has it. Work is found again by name, so only a unique name's is reused."""
    names = [str(m.get("name")) for m in index.motions]
    counts = Counter(names)
    return names, np.array([counts[n] == 1 for n in names], dtype=bool)


def pattern_keys(names: list[str], pats: PatternSet, ids: np.ndarray | None = None) -> list[tuple[str, int, int]]:
    """(motion name, offset, length) of patterns ``ids`` (default: all), what
    identifies a pattern in another index; ``names`` from ``motion_names``."""
    ids = np.arange(len(pats)) if ids is None else ids
    return [(names[pats.motion[p]], int(pats.offset[p]), int(pats.length[p])) for p in ids.tolist()]


def same_scaling(old: TorqueIndex, new: TorqueIndex) -> bool:
    """Both indexes scale features the same, bit for bit (offset and scale): the
    scaled features, hence every SPRING distance and kNN row, are then the same."""
    return bool(np.array_equal(old.offset, new.offset) and np.array_equal(old.scale, new.scale))


class PairKeys:
    """``keys(q, p)``: the ``PairKey`` the score of query motion ``q`` against
    pattern ``p`` is stored and reused under, or None when either motion's
    name is not unique in ``index``."""

    def __init__(self, index: TorqueIndex, pats: PatternSet):
        self.names, self.unique = motion_names(index)
        self.patterns = pattern_keys(self.names, pats)
        self.pattern_unique = self.unique[pats.motion]

    def __call__(self, q: int, p: int) -> PairKey | None:
        if not (self.unique[q] and self.pattern_unique[p]):
            return None
        return (self.names[q], *self.patterns[p])


def _thread_map(fn: Callable[[Any], Any], items: list, workers: int) -> list:
    """``[fn(x) for x in items]``, on ``workers`` threads when more than one (results in order)."""
    if workers <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(min(workers, len(items))) as pool:
        return list(pool.map(fn, items))


class PairScorer:
    """Best whole-pattern d/m of warped queries against patterns: what both
    calibration runs are made of. A pair's score depends only on the query
    motion (its frames, its warp: a hash of its name) and the pattern (its
    frames), so scores of a previous record of the same motions, scaling and
    run settings (``reuse``, keyed by names) are taken as they are and only
    the missing pairs are run. Motions whose name is not unique are never
    reused.

    ``workers`` > 1 runs the banks (``chunk`` patterns against the queries that miss them) on
    that many threads: the matrix products and the compiled recurrence release the GIL. Every
    bank's numbers are computed as with one worker and gathered in the same order, so the
    scores, the cache and the counts are the same."""

    def __init__(
        self,
        index: TorqueIndex,
        pats: PatternSet,
        settings: ModelSettings,
        reuse: dict[PairKey, float] | None = None,
        chunk: int = 256,
        workers: int = 1,
    ):
        self.index, self.pats, self.settings, self.chunk = index, pats, settings, chunk
        self.workers = max(1, int(workers))
        self.pair_key = PairKeys(index, pats)
        self.names, self.unique = self.pair_key.names, self.pair_key.unique  # the gate's reuse asks them too
        self.keys = motion_keys(index, settings.calibration_seed)
        self.cache: dict[PairKey, float] = dict(reuse or {})
        self.stats = RunStats()
        self._frames: dict[int, np.ndarray] = {}

    #: warped query frames kept (the threshold run asks for each query twice: its kNN, its banks)
    FRAMES_KEPT = 128

    def frames(self, q: int) -> np.ndarray:
        """The warped query frames of motion ``q`` (the last ``FRAMES_KEPT`` asked are kept)."""
        xq = self._frames.get(q)
        if xq is None:
            xq = _query_frames(self.index, q, self.settings, warp_factor(int(self.keys[q]), self.settings))
            if len(self._frames) >= self.FRAMES_KEPT:
                del self._frames[next(iter(self._frames))]
            self._frames[q] = xq
        return xq

    def scores(self, queries: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """(len(queries), len(ids)) best d/m; queries sharing the same
        missing patterns share one bank (per ``chunk`` patterns)."""
        return self.scores_many([(queries, ids)])[0]

    def scores_many(self, asks: list[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
        """``scores(queries, ids)`` of every (queries, ids) of ``asks``, their banks run together
        (over ``workers`` threads). A pair asked twice is run twice (the same number): the cache
        is read before any bank runs, as ``scores`` one by one would when no pair repeats."""
        outs, units = [], []
        for queries, ids in asks:
            out = np.full((len(queries), len(ids)), np.nan)
            outs.append(out)
            groups: dict[bytes, list[int]] = {}
            for r, q in enumerate(queries.tolist()):
                miss = []
                for c, p in enumerate(ids.tolist()):
                    key = self.pair_key(q, p)
                    v = self.cache.get(key) if key is not None else None
                    if v is None:
                        miss.append(c)
                    else:
                        out[r, c] = v
                self.stats.pairs_reused += len(ids) - len(miss)
                if miss:
                    groups.setdefault(np.asarray(miss, dtype=np.int64).tobytes(), []).append(r)
            for cols_b, rows in groups.items():
                cols = np.frombuffer(cols_b, dtype=np.int64)
                miss_ids = ids[cols]
                # each query warped once per group, not once per chunk
                xqs = [self.frames(int(queries[r])) for r in rows]
                for a in range(0, miss_ids.size, self.chunk):
                    units.append((out, queries, rows, xqs, miss_ids[a : a + self.chunk], cols[a : a + self.chunk]))

        def run(unit: tuple) -> np.ndarray:
            sub, xqs = unit[4], unit[3]
            return _bank(self.index, self.pats, sub, self.settings).best_ends_many(xqs)

        ends_all = _thread_map(run, units, self.workers)
        for (out, queries, rows, xqs, sub, sub_cols), ends in zip(units, ends_all):
            m = self.pats.length[sub]
            for r, xq, e in zip(rows, xqs, ends):
                q = int(queries[r])
                vals = e / m
                out[r, sub_cols] = vals
                self.stats.pairs_run += sub.size
                self.stats.cells += int(len(xq) * m.sum())
                for p, v in zip(sub.tolist(), vals.tolist()):
                    key = self.pair_key(q, p)
                    if key is not None:
                        self.cache[key] = v
        return outs


def score_scale_run(
    index: TorqueIndex, pats: PatternSet, settings: ModelSettings, scorer: PairScorer | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Step 1: every pattern against ``scale_queries`` warped motions of other
    classes (``pick_stable`` per label). Returns (queries (P, K) int64, best
    d/m (P, K))."""
    scorer = scorer or PairScorer(index, pats, settings)
    labels, _ = _labels_actors(index)
    p_label = labels[pats.motion]
    k = settings.scale_queries
    q_ids = np.full((len(pats), k), -1, dtype=np.int64)
    scores = np.full((len(pats), k), np.nan)
    labelled = labels != ""
    asks = []
    for lb in np.unique(p_label).tolist():
        members = np.flatnonzero(p_label == lb)
        others = labelled & (labels != lb) if lb else labelled
        if not others.any():
            continue
        draw = pick_stable(np.where(others, labels, ""), scorer.keys, k, stable_hash(f"scale|{lb}"))
        members = members[np.argsort(pats.length[members], kind="stable")]  # similar lengths: little padding
        q_ids[members, : draw.size] = draw
        asks.append((draw, members))
    # every label's banks together (over the scorer's workers); a pattern has one label: no pair repeats
    for (draw, members), out in zip(asks, scorer.scores_many(asks)):
        scores[members, : draw.size] = out.T
    return q_ids, scores


def _gate_hits(pats: PatternSet, poses: np.ndarray, allowed: np.ndarray, settings: ModelSettings) -> np.ndarray:
    """Patterns the kNN gating would make live from the neighbour poses
    ``poses`` (any shape, -1 ignored), among ``allowed`` (P,) bool, most hit
    first, at most ``gate_patterns``."""
    idx = np.ravel(poses)
    hit = pats.pose_patterns[idx[idx >= 0]]
    hit = hit[hit >= 0]
    hit = hit[allowed[hit]]
    ids, counts = np.unique(hit, return_counts=True)
    return ids[np.argsort(-counts, kind="stable")][: settings.gate_patterns]


def _knn_rows(
    tree: cKDTree, tree_poses: np.ndarray, xs: np.ndarray, k: int, width: int, workers: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """(pose ids, distances), each (len(xs), width): the ``k`` nearest of
    ``tree`` (over ``tree_poses``), nearest first, padded with -1 / inf;
    ``workers`` threads (cKDTree's own: the same rows)."""
    ids = np.full((len(xs), width), -1, dtype=np.int64)
    dist = np.full((len(xs), width), np.inf)
    if k > 0 and len(xs):
        d, i = tree.query(xs, k=k, workers=workers)
        ids[:, :k] = tree_poses[np.asarray(i).reshape(len(xs), k)]
        dist[:, :k] = np.asarray(d).reshape(len(xs), k)
    return ids, dist


#: what an edit hands ``score_threshold_run`` to reuse the kNN gating: per
#: query motion name its old rows (pose ids in the new numbering, -1 where
#: removed; distances), and which poses of the new index were added
GateReuse = tuple[dict[str, tuple[np.ndarray, np.ndarray]], np.ndarray]


def score_threshold_run(
    index: TorqueIndex,
    pats: PatternSet,
    settings: ModelSettings,
    scorer: PairScorer | None = None,
    gate_reuse: GateReuse | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Step 2: ``calibration_queries`` warped motions (``pick_stable``), each
    against the patterns of other actors that its kNN gating makes live plus
    ``calibration_patterns`` others, those of lowest ``mix64(pattern key,
    query key)``. Returns (queries (Q,), ptr (Q+1,), pattern (nnz,), d/m
    (nnz,), gate: the neighbours, ``CalibrationRecord.gate``).

    Other actors: the actors are dealt into two groups (``actor_groups``) and
    a query is matched only to the other group (one kd-tree per group over
    the other group's poses), so that its own motion and its own actor's
    similar takes cannot fill its neighbours; with a single actor, to other
    motions (a kd-tree over all poses, the query's own motion filtered out).

    ``gate_reuse`` (an edit, ``reusable_gate``): a query's stored neighbour
    rows are merged with its nearest added poses (a small kd-tree over them)
    instead of querying every frame again; rows that lost a removed pose are
    queried again. The same neighbours as a fresh query, up to ties of equal
    distances at the k-th place."""
    from scipy.spatial import cKDTree

    scorer = scorer or PairScorer(index, pats, settings)
    labels, actors = _labels_actors(index)
    queries = pick_stable(labels, scorer.keys, settings.calibration_queries, stable_hash("threshold"))
    group = actor_groups(labels, actors)
    p_keys = mix64(scorer.keys[pats.motion], pats.offset.astype(np.uint64))
    pose_group = group[index.pose_motion]
    width = settings.knn_k
    old_rows, added = gate_reuse if gate_reuse is not None else ({}, np.zeros(index.n_poses, dtype=bool))
    pose_lists: dict[tuple[int, bool], np.ndarray] = {}
    trees: dict[tuple[int, bool], tuple[cKDTree, np.ndarray]] = {}

    def poses(g: int, only_added: bool) -> np.ndarray:
        """The poses a query of group g may find (outside its group; only the added ones), once per group."""
        if (g, only_added) not in pose_lists:
            ok = pose_group != g if g >= 0 else np.ones(index.n_poses, dtype=bool)
            pose_lists[(g, only_added)] = np.flatnonzero(ok & added if only_added else ok)
        return pose_lists[(g, only_added)]

    def tree(g: int, only_added: bool) -> tuple[cKDTree, np.ndarray]:
        if (g, only_added) not in trees:
            p = poses(g, only_added)
            trees[(g, only_added)] = (cKDTree(index.scaled[p]), p)
        return trees[(g, only_added)]

    names = scorer.names
    ptr, pat_ids, asks = [0], [], []
    g_ptr, g_pose, g_dist = [0], [], []
    for q in queries.tolist():
        g = int(group[q])
        allowed = group[pats.motion] != g if g >= 0 else pats.motion != q
        n_ok = len(poses(g, False))
        k = min(settings.knn_k, n_ok)
        xq = scorer.frames(q)
        xs = xq[:: max(1, settings.gate_stride)]
        old = old_rows.get(names[q]) if scorer.unique[q] else None
        if old is not None and old[0].shape == (len(xs), width) and len(xs) and int(np.isfinite(old[1][0]).sum()) == k:
            ids, dist = old[0].copy(), old[1].copy()
            lost = np.any((ids < 0) & np.isfinite(dist), axis=1)  # a neighbour was removed: ask the full tree again
            if lost.any():
                ids[lost], dist[lost] = _knn_rows(*tree(g, False), xs[lost], k, width, scorer.workers)
            keep = ~lost
            scorer.stats.knn_rows_full += int(lost.sum())
            scorer.stats.knn_rows_merged += int(keep.sum())
            n_add = len(poses(g, True))
            k2 = min(k, n_add)
            if k2 and keep.any():
                ai, ad = _knn_rows(*tree(g, True), xs[keep], k2, k2, scorer.workers)
                ci = np.concatenate([ids[keep][:, :k], ai], axis=1)
                cd = np.concatenate([dist[keep][:, :k], ad], axis=1)
                order = np.argsort(cd, axis=1, kind="stable")[:, :k]  # stored neighbours first on equal distances
                rows = np.arange(ci.shape[0])[:, None]
                ids[keep, :k], dist[keep, :k] = ci[rows, order], cd[rows, order]
        else:
            ids, dist = (
                _knn_rows(*tree(g, False), xs, k, width, scorer.workers) if k else _knn_rows(None, None, xs, 0, width)
            )
            scorer.stats.knn_rows_full += len(xs)
        gated = _gate_hits(pats, ids, allowed, settings)
        g_pose.append(ids)
        g_dist.append(dist)
        g_ptr.append(g_ptr[-1] + len(ids))
        pool = allowed.copy()
        pool[gated] = False
        pool = np.flatnonzero(pool)
        rank = mix64(p_keys[pool], scorer.keys[q])
        extra = pool[np.lexsort((pool, rank))[: settings.calibration_patterns]]
        ids_p = np.sort(np.concatenate([gated, extra]).astype(np.int64))
        asks.append((np.array([q]), ids_p))
        pat_ids.append(ids_p)
        ptr.append(ptr[-1] + ids_p.size)
    # every query's banks together (over the scorer's workers); no pair repeats across queries
    scores = [out[0] for out in scorer.scores_many(asks)]

    def cat(xs: list[np.ndarray], dt: type) -> np.ndarray:
        return np.concatenate(xs).astype(dt) if xs else np.zeros(0, dtype=dt)

    gate = (
        np.asarray(g_ptr, dtype=np.int64),
        np.concatenate(g_pose) if g_pose else np.zeros((0, width), dtype=np.int64),
        np.concatenate(g_dist) if g_dist else np.zeros((0, width)),
    )
    return queries, np.asarray(ptr, dtype=np.int64), cat(pat_ids, np.int64), cat(scores, np.float64), gate


def reusable_gate(old: TorqueIndex, new: TorqueIndex, settings: ModelSettings) -> GateReuse | None:
    """What ``score_threshold_run`` may reuse of ``old``'s stored kNN gating
    for ``new`` (``GateReuse``), or None: the record must keep it, the
    scaling and run settings be the same (``reusable_pairs`` checks those
    too) and every motion kept keep its actor group."""
    md = old.matching
    rec = md.record if md is not None else None
    if rec is None or rec.gate is None or md.settings.run_key() != settings.run_key() or not same_scaling(old, new):
        return None
    (on, o_unique), (nn, n_unique) = motion_names(old), motion_names(new)
    if not (o_unique.all() and n_unique.all()):
        return None
    og = actor_groups(*_labels_actors(old))
    ng = actor_groups(*_labels_actors(new))
    where = {n: i for i, n in enumerate(nn)}
    pose_map = np.full(old.n_poses, -1, dtype=np.int64)
    for i, n in enumerate(on):
        j = where.get(n)
        if j is None:
            continue
        if og[i] != ng[j]:
            return None  # the actor groups changed: every query's allowed poses did
        a, b = int(old.motion_start[i]), int(old.motion_start[i + 1])
        pose_map[a:b] = np.arange(int(new.motion_start[j]), int(new.motion_start[j]) + (b - a))
    added = np.ones(new.n_poses, dtype=bool)
    added[pose_map[pose_map >= 0]] = False
    gptr, gpose, gdist = rec.gate
    rows = {}
    for qi, q in enumerate(rec.queries.tolist()):
        ids = gpose[gptr[qi] : gptr[qi + 1]]
        rows[on[q]] = (np.where(ids >= 0, pose_map[np.maximum(ids, 0)], -1), gdist[gptr[qi] : gptr[qi + 1]])
    return rows, added


def calibrate(
    index: TorqueIndex,
    pats: PatternSet,
    settings: ModelSettings,
    reuse: dict[PairKey, float] | None = None,
    gate_reuse: GateReuse | None = None,
    workers: int = 1,
) -> CalibrationRecord:
    """Both runs; pairs found in ``reuse`` (``reusable_pairs``) are not run
    again, the kNN gating merges ``gate_reuse`` (``reusable_gate``). The
    record's ``stats`` counts the work. ``workers``: threads for the SPRING
    banks and the kNN queries (``PairScorer``); the record is the same."""
    t0 = time.perf_counter()
    scorer = PairScorer(index, pats, settings, reuse, workers=workers)
    sq, ss = (
        score_scale_run(index, pats, settings, scorer)
        if settings.normalize == "wrong"
        else (np.full((len(pats), 0), -1, dtype=np.int64), np.full((len(pats), 0), np.nan))
    )
    queries, ptr, pattern, score, gate = score_threshold_run(index, pats, settings, scorer, gate_reuse)
    rec = CalibrationRecord(sq, ss, queries, ptr, pattern, score, time.perf_counter() - t0, scorer.stats, gate)
    return rec


def reusable_pairs(old: TorqueIndex, new: TorqueIndex, settings: ModelSettings) -> tuple[dict[PairKey, float], str]:
    """The pair scores of ``old``'s stored record that ``calibrate`` may take
    for ``new``, and why none when it is empty: the record must exist, use
    the current ``SAMPLING_VERSION`` and the same run settings, and both
    indexes the same scaling (offset and scale, bit for bit: the scaled
    features, hence every SPRING distance, are then the same)."""
    md = old.matching
    if md is None or md.record is None:
        return {}, "the index had no calibration record"
    if md.sampling != SAMPLING_VERSION:
        return {}, f"its calibration record uses sampling version {md.sampling} (now {SAMPLING_VERSION})"
    if md.settings.run_key() != settings.run_key():
        return {}, "its calibration record was made with other run settings"
    if not same_scaling(old, new):
        return {}, "the scaling changed"
    rec = md.record
    keys = PairKeys(old, md.patterns)
    out: dict[PairKey, float] = {}

    def put(q: int, p: int, v: float) -> None:
        if q >= 0 and np.isfinite(v) and (key := keys(q, p)) is not None:
            out[key] = float(v)

    for p, (qs, vs) in enumerate(zip(rec.scale_queries.tolist(), rec.scale_scores.tolist())):
        for q, v in zip(qs, vs):
            put(q, p, v)
    qi = np.repeat(rec.queries, np.diff(rec.ptr))
    for q, p, v in zip(qi.tolist(), rec.pattern.tolist(), rec.score.tolist()):
        put(q, p, v)
    return out, ""


# ---------------------------------------------------------------------------
# Reading the record: scales, per-query distances, threshold


def row_nanquantile(x: np.ndarray, q: float) -> np.ndarray:
    """(R,) float64, the ``q`` quantile of each row of ``x`` (R, K) ignoring NaN,
    equal bit for bit to ``np.nanquantile(x, q, axis=1)`` (its default
    "linear" method; NaN for a row of NaN) in one sort of the whole array:
    numpy's nanquantile goes row by row in Python (2.7 s over the 15,500
    patterns of a 1M-pose index at every start-up; this: well under 0.1 s)."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"row_nanquantile: x must be (R, K), got shape {x.shape}")
    s = np.sort(x, axis=1)  # NaN sort last
    n = x.shape[1] - np.isnan(x).sum(axis=1)
    v = (n - 1) * np.float64(q)  # numpy's virtual index of the linear method
    prev = np.floor(v)
    gamma = (v - prev).astype(x.dtype)
    last = np.maximum(n - 1, 0)
    i0 = np.clip(prev.astype(np.int64), 0, last)
    i1 = np.minimum(i0 + 1, last)
    top = v >= n - 1  # numpy takes the last value there (both neighbours)
    i0[top] = i1[top] = last[top]
    rows = np.arange(len(x))
    a, b = s[rows, i0], s[rows, i1]
    with np.errstate(invalid="ignore"):  # inf - inf is NaN, as in numpy's
        diff = b - a
        out = a + diff * gamma
        hi = gamma >= 0.5  # numpy's _lerp interpolates from the upper end there
        out[hi] = b[hi] - diff[hi] * (1 - gamma[hi])
    out[n == 0] = np.nan
    return out


def pattern_scales(
    pats: PatternSet, rec: CalibrationRecord | None, normalize: str, wrong_quantile: float
) -> np.ndarray:
    """(P,) per-pattern scale, normalized distance = d / (m * scale_p).
    "wrong": the ``wrong_quantile`` quantile of the pattern's best d/m in the
    scale run (patterns with none: their spread times the median
    scale/spread ratio); "spread": the spread; "length": 1."""
    if normalize == "length":
        return np.ones(len(pats))
    spread = np.maximum(pats.spread, 1e-9)
    if normalize == "spread" or rec is None or rec.scale_scores.shape[1] == 0:
        return spread.copy()
    with np.errstate(all="ignore"):
        ok_rows = np.isfinite(rec.scale_scores).any(axis=1)
        scale = np.full(len(pats), np.nan)
        if ok_rows.any():
            scale[ok_rows] = row_nanquantile(rec.scale_scores[ok_rows], wrong_quantile)
    ok = np.isfinite(scale) & (scale > 0)
    ratio = float(np.median(scale[ok] / spread[ok])) if ok.any() else 1.0
    return np.where(ok, scale, spread * ratio)


def query_distances(
    index: TorqueIndex, pats: PatternSet, rec: CalibrationRecord, scale: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(correct, wrong), each (Q,): per threshold-run query the best
    normalized distance of a scored pattern of its own class / of another
    class (inf when none)."""
    labels, _ = _labels_actors(index)
    qi = np.repeat(np.arange(len(rec.queries)), np.diff(rec.ptr))
    norm = rec.score / scale[rec.pattern]
    same = labels[pats.motion[rec.pattern]] == labels[rec.queries[qi]]
    correct = np.full(len(rec.queries), np.inf)
    wrong = np.full(len(rec.queries), np.inf)
    fin = np.isfinite(norm)
    np.minimum.at(correct, qi[same & fin], norm[same & fin])
    np.minimum.at(wrong, qi[~same & fin], norm[~same & fin])
    return correct, wrong


def class_distances(
    index: TorqueIndex, pats: PatternSet, rec: CalibrationRecord, scale: np.ndarray
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Per threshold-run query the best normalized distance of a scored
    pattern of every class: (D (Q, C) float64, inf where the query scored no
    pattern of that class; own (Q,) int64, the column of the query's own
    class; the C class names). What the open-set statistics read: a query's
    own column is a known-class match, the other columns what an action of a
    class absent from the index would see (leave its class out)."""
    labels, _ = _labels_actors(index)
    names = sorted(set(labels.tolist()) - {""})
    col = {lb: i for i, lb in enumerate(names)}
    qi = np.repeat(np.arange(len(rec.queries)), np.diff(rec.ptr))
    norm = rec.score / scale[rec.pattern]
    p_lab = labels[pats.motion[rec.pattern]]
    keep = np.isfinite(norm) & (p_lab != "")
    d = np.full((len(rec.queries), len(names)), np.inf)
    np.minimum.at(d, (qi[keep], np.array([col[x] for x in p_lab[keep]], dtype=np.int64)), norm[keep])
    own = np.array([col.get(str(labels[q]), -1) for q in rec.queries.tolist()], dtype=np.int64)
    return d, own, names


def threshold_from(correct: np.ndarray, wrong: np.ndarray, s: ModelSettings) -> float:
    """The threshold on the normalized distance (modes in
    ``stream.matcher.MatcherConfig``), times ``threshold_margin``, capped by
    ``still_cap`` with ``normalize="spread"``. Without any correct-class
    distance (one example per class) the mode is "reject" whatever was asked."""
    c = correct[np.isfinite(correct)]
    w = wrong[np.isfinite(wrong)]
    mode = s.threshold_mode
    if c.size == 0:
        # One example per class: no query has another pattern of its own
        # class, so nothing says how close a correct match comes. Every mode
        # then uses the reject rule, which needs only the wrong-class
        # distances (docs/matching.md, "Small indexes").
        if w.size == 0:
            raise MatcherError(
                "calibration: no query had a pattern of any other motion to compare with; set MatcherConfig.threshold"
            )
        mode = "reject"
    if mode == "reject":
        if w.size == 0:
            raise MatcherError(
                "calibration: the index holds a single class, nothing to reject; "
                "use threshold_mode='quantile' or set MatcherConfig.threshold"
            )
        thr = float(np.quantile(w, 1.0 - s.reject_fraction))
    elif mode == "quantile":
        thr = float(np.quantile(c, s.threshold_quantile))
    else:  # on the calibration's own known (correct) and unknown (wrong) distances
        cand = np.unique(np.concatenate([c, w]))
        det = np.searchsorted(np.sort(c), cand, side="right") / c.size
        rej = 1.0 - np.searchsorted(np.sort(w), cand, side="right") / max(w.size, 1)
        if mode == "equal":  # equal error: detected-known share = rejected-unknown share
            thr = float(cand[np.argmin(np.abs(det - rej))])
        else:  # Youden: maximize detected-known + rejected-unknown
            thr = float(cand[np.argmax(det + rej)])
    thr *= s.threshold_margin
    if s.normalize == "spread" and s.still_cap is not None:
        thr = min(thr, s.still_cap)
    return thr


# -- confidence ------------------------------------------------------------------
#: the live settings the stored confidence fit assumes (``stream.matcher.MatcherConfig``'s
#: defaults; ``prepare`` refits when its own differ)
CONFIDENCE_LIVE = {"report_every": 5, "top_n": 5, "best_min_path": 8, "max_warp": 6.0}
#: fewest right-class and wrong-class candidates a confidence fit needs
CONFIDENCE_MIN_EACH = 5


@dataclass
class ConfidenceModel:
    """P(a ``best`` candidate's class is right | its normalized distance d
    and the stream frames n under its path): ``1 / (1 + exp(-(c0 + c1 log d
    + c2 log n)))``, a logistic fit on the candidates ``best`` offered while
    the threshold run's queries (other actors' motions) streamed in
    (``best_candidates``). The path length is in it because a ``best``
    distance is a mean over a partial path: a few frames of anything find
    some close piece of a wrong motion, so d alone says little (on the 10k
    benchmark index right candidates were *farther* than wrong ones, AUC
    0.72 the wrong way; d and n together 0.80, docs/matching.md).

    coef : (3,) c0, c1, c2
    n_right, n_wrong : candidates of the query's class / of another, fitted on
    fit : the threshold and live settings of the fit (``CONFIDENCE_LIVE`` keys)
    rows : the candidates themselves (below)
    """

    coef: np.ndarray
    n_right: int
    n_wrong: int
    fit: dict
    #: the candidates it was fitted on, per threshold-run query (``best_candidates``):
    #: (query (n,) int64 row of ``record.queries``, distance, frames (n,) float64, right (n,) bool),
    #: stored so that an edit refits on them, streaming again only the queries that changed
    rows: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    def __call__(self, d: np.ndarray | float, n: np.ndarray | float) -> np.ndarray | float:
        c = self.coef
        z = c[0] + c[1] * np.log(np.maximum(d, 1e-9)) + c[2] * np.log(np.maximum(n, 1.0))
        out = 0.5 * (1.0 + np.tanh(0.5 * z))  # the logistic function without overflow
        return float(out) if np.ndim(out) == 0 else out

    def to_dict(self) -> dict:
        return {"coef": [float(x) for x in self.coef], "n_right": self.n_right, "n_wrong": self.n_wrong,
                "fit": dict(self.fit)}  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict) -> ConfidenceModel:
        coef = np.asarray(d["coef"], dtype=np.float64)
        if coef.shape != (3,) or not np.all(np.isfinite(coef)):
            raise ValueError("confidence coefficients must be 3 finite numbers")
        return cls(coef, int(d["n_right"]), int(d["n_wrong"]), dict(d.get("fit") or {}))


def best_candidates(
    index: TorqueIndex,
    pats: PatternSet,
    rec: CalibrationRecord,
    scale: np.ndarray,
    threshold: float,
    settings: ModelSettings,
    report_every: int = 5,
    top_n: int = 5,
    best_min_path: int = 8,
    max_warp: float | None = 6.0,
    reuse: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
    workers: int = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The candidates ``best`` reports would offer while the threshold run's
    queries stream in: each query (its warped frames) streamed through a
    SpringBank of the patterns it was scored against (live eps and step
    penalty, so the report rule resets cells as live), and every
    ``report_every`` frames its ``top_n`` motions by the mean normalized
    cost of their best current path (``SpringBank.best_positions``, as
    ``StreamMatcher.best``). Returns (query (n,) row of ``rec.queries``,
    distance (n,) normalized, frames (n,) stream frames under the path, right
    (n,) bool: the motion's label is the query's). ``reuse``: {query row:
    (distance, frames, right)} taken as they are (``reusable_rows``). Cost:
    80 queries x at most 96 patterns, whatever the index size. ``workers``: threads, one query
    each (the compiled tick releases the GIL); the rows come back in query order."""
    labels, _ = _labels_actors(index)
    keys = motion_keys(index, settings.calibration_seed)

    def stream(qi: int, q: int) -> list[tuple[np.ndarray, ...]]:
        """Query row qi's candidates: [(query, distance, frames, right)] per report."""
        ids = rec.pattern[rec.ptr[qi] : rec.ptr[qi + 1]]
        if not ids.size:
            return []
        if reuse and qi in reuse:
            d, n, r = reuse[qi]
            return [(np.full(len(d), qi, dtype=np.int64), d, n, r)]
        bank = _bank(index, pats, ids, settings, eps=threshold * (scale[ids] * pats.length[ids]))
        slot_ids = np.asarray(bank.keys, dtype=np.int64)
        mot = pats.motion[slot_ids]
        right_m = labels[mot] == labels[q]
        xq = _query_frames(index, q, settings, warp_factor(int(keys[q]), settings))
        out = []
        for t, x in enumerate(xq):
            bank.step(x, t)
            if t % report_every:
                continue
            _, per_cell, start = bank.best_positions(best_min_path, max_warp, t)
            score = per_cell / scale[slot_ids]
            ok = np.flatnonzero(np.isfinite(score))
            if not ok.size:
                continue
            sel = ok[top_per_motion(score[ok], mot[ok], top_n)]  # what StreamMatcher.best offers
            out.append((np.full(sel.size, qi, dtype=np.int64), score[sel], (t - start[sel] + 1).astype(np.float64),
                        right_m[sel]))  # fmt: skip
        return out

    per_query = _thread_map(lambda a: stream(*a), list(enumerate(rec.queries.tolist())), workers)
    rows = [row for rows in per_query for row in rows]
    if not rows:
        return np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool)
    out_q, out_d, out_n, out_r = zip(*rows)
    return np.concatenate(out_q), np.concatenate(out_d), np.concatenate(out_n), np.concatenate(out_r).astype(bool)


def reusable_rows(
    old: TorqueIndex, new: TorqueIndex, md: MatchingData, scale: np.ndarray, threshold: float, live: dict
) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The candidate rows of ``old``'s stored confidence fit that
    ``best_candidates`` may take for ``new`` (its matching data ``md``, at
    ``scale`` and ``threshold``): a query's rows, when the same motion (by
    name) is a query of both, scored against the same patterns (by motion
    name, offset, length) of the same scales, bit for bit, at the same
    threshold and live settings: its stream through the bank is then the
    same. {new query row: (distance, frames, right)}."""
    omd = old.matching
    oc = omd.confidence if omd is not None else None
    if oc is None or oc.rows is None or omd.record is None or md.record is None:
        return {}
    if oc.fit.get("threshold") != float(threshold) or any(oc.fit.get(k) != v for k, v in live.items()):
        return {}
    if not same_scaling(old, new):
        return {}
    try:
        old_scale = omd.calibration(old, omd.settings).scale
    except MatcherError:
        return {}
    (on, o_unique), (nn, n_unique) = motion_names(old), motion_names(new)
    if not (o_unique.all() and n_unique.all()):
        return {}
    orec, opats, nrec, npats = omd.record, omd.patterns, md.record, md.patterns
    old_row = {on[q]: i for i, q in enumerate(orec.queries.tolist())}
    qrows, d, n, r = oc.rows
    out = {}
    for qi, q in enumerate(nrec.queries.tolist()):
        oi = old_row.get(nn[q])
        if oi is None:
            continue
        ids = nrec.pattern[nrec.ptr[qi] : nrec.ptr[qi + 1]]
        oids = orec.pattern[orec.ptr[oi] : orec.ptr[oi + 1]]
        if pattern_keys(nn, npats, ids) != pattern_keys(on, opats, oids):
            continue
        if not np.array_equal(scale[ids], old_scale[oids]):
            continue
        sel = qrows == oi
        out[qi] = (d[sel], n[sel], r[sel])
    return out


def fit_confidence(
    distance: np.ndarray, frames: np.ndarray, right: np.ndarray, fit: dict, query: np.ndarray | None = None
) -> ConfidenceModel | None:
    """Logistic regression of ``right`` on (1, log distance, log frames)
    (maximum likelihood, a tiny ridge so that separable data stays finite);
    None with fewer than ``CONFIDENCE_MIN_EACH`` right or wrong candidates
    (one example per class: nothing says how a right candidate looks)."""
    from scipy.optimize import minimize

    y = np.asarray(right, dtype=np.float64)
    n_right = int(y.sum())
    if n_right < CONFIDENCE_MIN_EACH or y.size - n_right < CONFIDENCE_MIN_EACH:
        return None
    x = np.column_stack([np.ones(y.size), np.log(np.maximum(distance, 1e-9)), np.log(np.maximum(frames, 1.0))])
    ridge = 1e-3

    def loss(w: np.ndarray) -> tuple[float, np.ndarray]:
        z = x @ w
        p = 0.5 * (1.0 + np.tanh(0.5 * z))
        return float(np.sum(np.logaddexp(0.0, z) - y * z) + ridge * w[1:] @ w[1:]), x.T @ (p - y) + 2 * ridge * np.r_[
            0.0, w[1:]
        ]

    w = minimize(loss, np.zeros(3), jac=True, method="L-BFGS-B").x
    rows = None
    if query is not None:
        rows = (np.asarray(query, dtype=np.int64), np.asarray(distance, dtype=np.float64),
                np.asarray(frames, dtype=np.float64), np.asarray(right, dtype=bool))  # fmt: skip
    return ConfidenceModel(w, n_right, int(y.size - n_right), dict(fit), rows)


def confidence_for(
    index: TorqueIndex,
    md: MatchingData,
    scale: np.ndarray,
    threshold: float,
    settings: ModelSettings,
    live: Any,
    previous: TorqueIndex | None = None,
    workers: int = 1,
) -> ConfidenceModel | None:
    """The confidence model for a matcher at ``threshold`` with the live
    settings ``live`` (an object with the ``CONFIDENCE_LIVE`` attributes, a
    ``MatcherConfig``): the stored one when it was
    fitted at the same threshold, scales and settings, else fitted now
    (about a second or more; every calibrated index). ``previous``: the
    index before an edit, whose stored candidate rows are reused where valid
    (``reusable_rows``): the same fit, fewer queries streamed."""
    if md.record is None:
        return None
    kw = {k: getattr(live, k) for k in CONFIDENCE_LIVE}
    key = {**kw, "threshold": float(threshold), "scale_sum": float(np.sum(scale))}
    stored = md.confidence
    if stored is not None and _same_fit(stored.fit, key):
        return stored
    rows = reusable_rows(previous, index, md, scale, threshold, kw) if previous is not None else {}
    q, d, n, r = best_candidates(
        index, md.patterns, md.record, scale, threshold, settings, **kw, reuse=rows, workers=workers
    )
    md.record.stats.confidence_queries_reused = len(rows)
    return fit_confidence(d, n, r, key, q)


def _same_fit(a: dict, b: dict) -> bool:
    if set(a) != set(b):
        return False
    for k, v in b.items():
        if isinstance(v, float) and isinstance(a[k], (int, float)):
            if not np.isclose(a[k], v, rtol=1e-9, atol=0):
                return False
        elif a[k] != v:
            return False
    return True


@dataclass
class Calibration:
    """How the threshold was chosen.

    threshold : normalized distance
    correct, wrong : (Q,) per threshold-run query, the best normalized
        distance of a pattern of its class / of another class (inf: none)
    scale : (P,) per-pattern scale
    mode : threshold mode (or "still ..." when nothing could be calibrated)
    seconds : cost of the SPRING runs (when they ran)
    n_patterns : most patterns one query was scored against
    """

    threshold: float
    correct: np.ndarray
    wrong: np.ndarray
    scale: np.ndarray
    mode: str
    seconds: float
    n_queries: int
    n_patterns: int

    def summary(self) -> dict:
        if self.n_queries == 0:
            return {"threshold": self.threshold, "mode": self.mode, "seconds": 0.0, "queries": 0}
        c, w = self.correct[np.isfinite(self.correct)], self.wrong[np.isfinite(self.wrong)]
        return {
            "threshold": self.threshold,
            "mode": self.mode,
            "seconds": round(self.seconds, 2),
            "queries": self.n_queries,
            "patterns": self.n_patterns,
            "correct_median": float(np.median(c)) if c.size else None,
            "wrong_median": float(np.median(w)) if w.size else None,
            "known_detected": float(np.mean(self.correct <= self.threshold)),
            "unknown_rejected": float(np.mean(self.wrong > self.threshold)),
            "correct_beats_wrong": float(np.mean(self.correct < self.wrong)),
        }


@dataclass
class MatchingData:
    """What ``build`` stores for the matcher: the settings of the runs, the
    patterns (without the pose table, rebuilt on load) and the calibration
    record (None when the index has fewer than two labelled classes);
    ``sampling``: the ``SAMPLING_VERSION`` the record was made with."""

    settings: ModelSettings
    patterns: PatternSet
    record: CalibrationRecord | None
    sampling: int = SAMPLING_VERSION
    #: the ``best`` confidence fitted at the default threshold and live settings (``confidence_for``)
    confidence: ConfidenceModel | None = None

    def calibration(self, index: TorqueIndex, s: ModelSettings) -> Calibration:
        """Scales and threshold for settings ``s`` (same run fields)."""
        pats, rec = self.patterns, self.record
        scale = pattern_scales(pats, rec, s.normalize, s.wrong_quantile)
        if rec is None:
            # Nothing to calibrate against: the spread scale, on which a
            # motionless stream scores about 1, and a threshold there.
            n = len({lb for lb in _labels_actors(index)[0] if lb})
            return Calibration(
                float(s.still_cap or 1.0),
                np.zeros(0),
                np.zeros(0),
                np.maximum(pats.spread, 1e-9),
                f"still (index has {n} labelled class(es))",
                0.0,
                0,
                0,
            )
        correct, wrong = query_distances(index, pats, rec, scale)
        n_pat = int(np.diff(rec.ptr).max()) if len(rec.queries) else 0
        return Calibration(
            threshold_from(correct, wrong, s),
            correct,
            wrong,
            scale,
            s.threshold_mode,
            rec.seconds,
            len(rec.queries),
            n_pat,
        )


def compute_matching(
    index: TorqueIndex,
    settings: ModelSettings | None = None,
    reuse: dict[PairKey, float] | None = None,
    previous: TorqueIndex | None = None,
    workers: int = 1,
) -> MatchingData:
    """Patterns and calibration record of ``index`` (what ``build`` stores);
    ``reuse``: pair scores of a previous record (``reusable_pairs``), not run
    again; ``previous``: the index before an edit, whose confidence rows are
    reused where valid; ``workers``: threads for the calibration's SPRING banks and kNN queries.
    The result is the same, only cheaper."""
    s = settings or ModelSettings()
    pats = build_patterns(index, *pattern_frames(s, index.rate_hz), s.window_overlap)
    labels, _ = _labels_actors(index)
    gate = reusable_gate(previous, index, s) if previous is not None else None
    rec = calibrate(index, pats, s, reuse, gate, workers) if len(set(labels) - {""}) >= 2 else None
    md = MatchingData(s, pats, rec)
    if rec is not None:  # the confidence at the defaults, what `prepare` reads unless its settings differ
        try:
            cal = md.calibration(index, s)
        except MatcherError:  # no threshold can be calibrated (a single class): no confidence either
            return md
        t0 = time.perf_counter()
        live = SimpleNamespace(**CONFIDENCE_LIVE)
        md.confidence = confidence_for(index, md, cal.scale, cal.threshold, s, live, previous, workers)
        rec.stats.confidence_s = round(time.perf_counter() - t0, 3)
    return md
