"""The streaming matcher: candidates, SPRING state, recognizer, reports.

``prepare(index, config)`` makes one ``MatcherModel`` per index and settings
(patterns, per-pattern scales, threshold, the kNN search: constant, shared by
every stream); ``StreamMatcher(model, stream=...)`` holds one stream's state.
Per frame (features at the index's rate, raw, as
``index.features.batch_features`` or the incremental driver computes them):

1. scale the features (``index.scale_features``);
2. kNN in the index (``MatcherModel.search``, ``TorqueIndex.knn`` by
   default): the patterns owning the returned poses of the ``knn_motions``
   nearest distinct motions become or stay *candidates* (at most
   ``copies_per_group`` motions per original take and its augmented copies);
3. new candidates (at most ``max_new``, gathered over up to
   ``catchup_every`` frames) are caught up together on the recent history,
   each on its own stretch: the frames it waited plus ``catchup_factor``
   times the cells of its pattern before its kNN hit (0 by default: a match
   starts at the first kNN hit), at most ``catchup_frames``; a caught-up
   candidate reports only matches still under way at its first hit
   (``catchup_reports``). Then they join the live SPRING bank, which holds
   at most ``max_candidates`` patterns (the worst-scoring non-pending ones
   make room);
4. one SPRING tick over all live candidates (``index.spring.SpringBank``);
5. SPRING reports go to the recognizer, which turns overlapping reports of
   different patterns into one final ``match`` event per action;
6. candidates not hit for ``candidate_lifetime`` frames are dropped unless
   they hold a pending SPRING match or a live path at least as good as the
   threshold.

Patterns, per-pattern scales and the threshold's calibration are computed by
``build`` and stored in the ``.tqm`` (``index.matching``, see there);
``prepare`` reads them (or computes them for an in-memory index, or when the
settings differ from the stored ones).

Distances. Local cost is the Euclidean distance between scaled feature
vectors. A match's *normalized distance* is ``d / (m * scale_p)``: SPRING
distance over the pattern length in frames and over a per-pattern scale,
by default the 10 % quantile of the pattern's best d/m against motions of
other classes (``normalize="wrong"``), or its frames' spread ("spread"), or
1 ("length"). The threshold is on it, so pattern p gets
``eps_p = threshold * m_p * scale_p``. Provisional ``best`` reports use the
mean local cost along the current warping path over the same scale
(``d(t, i) / (L(t, i) * scale_p)``).

Filters. A report is dropped when its stream segment is more than
``max_warp`` times shorter or longer than the pattern, or moves less than
``min_activity`` times as much as the pattern (a still stream).
"""

from __future__ import annotations

import logging
import math
import operator
import time
from array import array
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np

from ..index import neighbours, spring_kernel
from ..index.errors import MatcherError
from ..index.matching import (
    Calibration,
    ConfidenceModel,
    MatchingData,
    ModelSettings,
    PatternSet,
    PoseSearch,
    build_patterns,
    compute_matching,
    confidence_for,
    pattern_frames,
    time_warp,
    top_per_motion,
)
from ..index.spring import Match, SpringBank
from ..index.store import TorqueIndex

__all__ = [
    "MatcherConfig",
    "MatcherError",
    "MatcherModel",
    "MatcherFactory",
    "PatternSet",
    "Calibration",
    "StreamMatcher",
    "Recognizer",
    "build_patterns",
    "calibrate",
    "prepare",
    "time_warp",
    "open_set_state",
]

log = logging.getLogger("torquematch.matcher")


@dataclass(frozen=True)
class MatcherConfig(ModelSettings):
    """Matcher settings: the index-dependent ones inherited from
    ``index.matching.ModelSettings`` (their one home, since index never
    imports stream) plus the live ones below (times in frames of the index
    rate unless ``_s``)."""

    #: at most this many distinct motions per frame become or stay candidates
    #: (the nearest first, by their best kNN neighbour; 0: every hit motion)
    knn_motions: int = 8
    #: frames a candidate stays live without a kNN hit
    candidate_lifetime: int = 30
    #: cap on live candidate patterns (0: no cap); when full, stale then
    #: worst-scoring non-pending candidates make room. With max_new,
    #: catchup_frames and catchup_every it bounds the SPRING work per frame
    #: by settings, not by the index size (docs/streaming.md "At scale").
    #: 64 (was 96): at 300k poses the bank sat at 96 (mean 88 live, 15k: 56),
    #: and each live cell is SPRING work every frame; 64 kept every accuracy
    #: figure (300k 50/61, eval_stream T30 and T30+P30 of all three actors:
    #: the same totals), 48 did not (300k 49/61; dg T30 51, T30+P30 55)
    max_candidates: int = 64
    #: at most this many new candidates per catch-up (the nearest first;
    #: caught up on history together)
    max_new: int = 16
    #: at most this many motions of one *copy group* are candidates at a
    #: time (0: no cap): a group is an original motion and its time-warped
    #: and mirrored copies of the same label (``index.augment`` marks them
    #: ``copy_of``), so near-duplicate copies of one take do not crowd the
    #: ``knn_motions`` and the bank out of other takes; a motion of a full
    #: group is skipped in the kNN's motion ranking until one of its live
    #: copies is dropped. An index without copies: every motion its own group
    #: (6: with the cover kNN, 4 lost one of the 61 held-out clips at 300k poses, 6 none; docs/streaming.md)
    copies_per_group: int = 6
    #: run SPRING over every pattern of the index, no kNN gating
    all_patterns: bool = False
    #: the per-frame kNN (index/neighbours.py): "cover" (two-level: a kd-tree
    #: over the representatives of a radius cover of the poses, expanded to
    #: their poses and re-ranked exactly), "eps" (kd-tree, a k-th neighbour at
    #: most 1 + search_eps times the true distance), "exact", "pca", "hnsw"
    #: (faiss, extra ann), "auto". The kNN only gates which patterns SPRING
    #: scores exactly, so near neighbours suffice (measured on live streams at
    #: 300k poses, docs/retrieval.md 5b.2: cover recall@16 0.96 at ~15x the
    #: exact query's speed, eps 0.5 0.99 at ~4.5x)
    search: str = "cover"
    search_eps: float = 0.5
    #: search "cover" (two-level, index.neighbours.CoverSearcher: a kd-tree over
    #: the representatives of the index's stored radius cover, expanded to their
    #: poses and re-ranked exactly): representatives asked per frame and the
    #: eps of that tree
    search_reps: int = 32
    search_reps_eps: float = 1.0
    #: the cover search needs at least this many poses per representative;
    #: below (a small or little redundant index: 1.4-1.6 at 10-15k poses,
    #: 4.1 at 300k) the kd-tree with ``search_eps`` serves instead, faster
    #: and nearer to exact there (docs/retrieval.md 5b.2)
    search_cover_min_ratio: float = 2.0
    #: warm-start each stream's kNN from its previous frame's neighbours and
    #: their successors (index.neighbours.WarmStart: same neighbours as the
    #: plain search with eps 0, more true ones with eps > 0). Off: on the
    #: real streams it did not make the search cheaper (docs/retrieval.md 5b.1)
    search_warm: bool = False
    #: catch-up history for new candidates, s (None: 2.5 x the longest pattern)
    history_s: float | None = None
    #: a new candidate replays this many times the cells of its pattern up
    #: to its kNN hit (or its whole length, ``catchup_from``) of history, plus
    #: the frames it waited (``catchup_every``). 0: only those, so its matches
    #: start at its first kNN hit. The default on the held-out-actor
    #: measurements (docs/matching.md "Catch-up"): a replay before the hit lets
    #: wrong classes match there about as often as it rescues right ones
    catchup_factor: float = 0.0
    #: threshold on the normalized distance; None: calibrated (index.matching)
    threshold: float | None = None
    #: a match needs a stream segment moving at least this many times as
    #: much as its pattern (mean distance of frames to their centroid); 0: off
    min_activity: float = 0.5
    #: a match's stream segment must be between 1/max_warp and max_warp
    #: times its pattern's length (None: any)
    max_warp: float | None = 6.0
    #: recognizer: frames a report waits after its end before it can be final
    hold_frames: int = 8
    #: and at most this long for pending SPRING candidates that could beat it
    max_hold_frames: int = 45
    #: a live partial path this far through its pattern (fraction of m) that
    #: scores better so far holds a report back (None: only whole-pattern
    #: candidates do)
    threat_progress: float | None = 0.5
    #: reports overlapping by at least this fraction of the shorter are rivals
    overlap_fraction: float = 0.5
    #: label vote among rival reports: mean of each label's vote_k best
    #: distinct-motion distances (1: the single best report wins)
    vote_k: int = 1
    top_n: int = 5
    report_every: int = 5
    #: shortest warping path a ``best`` entry may rest on, frames
    best_min_path: int = 8
    #: how much history a new candidate replays: "hit": ``catchup_factor``
    #: times the cells of its pattern up to the pose the kNN hit (the stream
    #: is about there in the pattern now, so the action started about that
    #: long ago, or up to catchup_factor times longer ago when performed
    #: slower); "length": catchup_factor times the whole pattern
    catchup_from: str = "hit"
    #: at most this many history frames per catch-up (0: the whole history);
    #: with ``catchup_every`` it bounds the catch-up work per frame whatever
    #: the index size
    catchup_frames: int = 90
    #: new candidates wait and are caught up together at most once every
    #: this many frames (the replay includes the frames they waited, so their
    #: SPRING state is the same; their reports come up to that much later)
    catchup_every: int = 4
    #: at most this many pattern cells (frames) caught up per replay, the
    #: nearest new candidates first (at least one; 0: no cap): the replay
    #: costs its frames times these cells. The rest stay waiting and are
    #: caught up on the next frames (a big catch-up spread over several)
    catchup_cells: int = 0
    #: which matches a caught-up candidate may report: "ongoing": only those
    #: still under way at its first kNN hit (ending at or after it); "all"
    #: (also those over before the hit, found in the replayed history alone)
    catchup_reports: str = "ongoing"
    #: open set: a final match needs its distance at most ``class_margin`` times
    #: that of its best rival of another class (when one came within the
    #: threshold): two classes about as close are "unknown", not a guess; None: off
    class_margin: float | None = None
    #: open set, a second cue checked on a final match before it is emitted:
    #: its kNN agreement, the share of the ``knn_k`` nearest index poses of
    #: its stream segment's frames that belong to the matched class (the
    #: per-frame kNN the candidates come from anyway), must be at least this.
    #: The frames of an action absent from the index rarely keep their
    #: neighbours in the one class SPRING matched. None: off; 0.15 measured on
    #: HDM05 held-out actors (docs/matching.md section 7, "Open set")
    min_agreement: float | None = 0.15

    def __post_init__(self) -> None:
        checks = [
            (self.knn_k >= 1, "knn_k must be >= 1"),
            (self.knn_motions >= 0, "knn_motions must be >= 0"),
            (self.search_reps >= 1, "search_reps must be >= 1"),
            (self.search_reps_eps >= 0, "search_reps_eps must be >= 0"),
            (self.search_cover_min_ratio >= 0, "search_cover_min_ratio must be >= 0"),
            (self.candidate_lifetime >= 0, "candidate_lifetime must be >= 0"),
            (self.max_candidates >= 0, "max_candidates must be >= 0"),
            (self.max_new >= 1, "max_new must be >= 1"),
            (self.copies_per_group >= 0, "copies_per_group must be >= 0"),
            (self.window_s > 0 and self.max_pattern_s >= self.window_s, "need 0 < window_s <= max_pattern_s"),
            (0 <= self.window_overlap < 1, "window_overlap must be in [0, 1)"),
            (self.threshold is None or self.threshold > 0, "threshold must be > 0"),
            (self.normalize in ("wrong", "spread", "length"), "normalize must be 'wrong', 'spread' or 'length'"),
            (0 < self.wrong_quantile < 1, "wrong_quantile must be in (0, 1)"),
            (self.step_penalty >= 0, "step_penalty must be >= 0"),
            (
                self.threshold_mode in ("reject", "youden", "equal", "quantile"),
                "threshold_mode must be 'reject', 'youden', 'equal' or 'quantile'",
            ),
            (0 <= self.reject_fraction < 1, "reject_fraction must be in [0, 1)"),
            (0 < self.threshold_quantile <= 1, "threshold_quantile must be in (0, 1]"),
            (self.threshold_margin > 0, "threshold_margin must be > 0"),
            (
                self.scale_queries >= 1 and self.calibration_queries >= 1 and self.calibration_patterns >= 0,
                "need scale_queries >= 1, calibration_queries >= 1, calibration_patterns >= 0",
            ),
            (self.gate_stride >= 1 and self.gate_patterns >= 0, "need gate_stride >= 1, gate_patterns >= 0"),
            (
                self.hold_frames >= 0 and self.max_hold_frames >= self.hold_frames,
                "need 0 <= hold_frames <= max_hold_frames",
            ),
            (0 < self.overlap_fraction <= 1, "overlap_fraction must be in (0, 1]"),
            (self.top_n >= 0 and self.report_every >= 1, "need top_n >= 0, report_every >= 1"),
            (self.catchup_from in ("hit", "length"), "catchup_from must be 'hit' or 'length'"),
            (self.catchup_reports in ("ongoing", "all"), "catchup_reports must be 'ongoing' or 'all'"),
            (
                self.catchup_frames >= 0 and self.catchup_every >= 1 and self.catchup_cells >= 0,
                "need catchup_frames >= 0, catchup_every >= 1, catchup_cells >= 0",
            ),
            (self.class_margin is None or 0 < self.class_margin <= 1, "class_margin must be in (0, 1]"),
            (self.min_agreement is None or 0 <= self.min_agreement <= 1, "min_agreement must be in [0, 1]"),
            # the numpy and compiled best_positions would read max_warp <= 0 differently (no path / no limit)
            (self.max_warp is None or self.max_warp > 0, "max_warp must be > 0 (None: any)"),
        ]
        for ok, msg in checks:
            if not ok:
                raise MatcherError(f"matcher config: {msg}")

    def model_settings(self) -> ModelSettings:
        """The settings the index-derived data depends on (``index.matching``)."""
        return ModelSettings(**{f.name: getattr(self, f.name) for f in fields(ModelSettings)})


# ---------------------------------------------------------------------------
# The prepared model: constant per index and settings, shared by all streams


@dataclass
class MatcherModel:
    """Everything a ``StreamMatcher`` reads and never changes (made by
    ``prepare``; like Pinocchio's Model beside a per-stream Data).

    scale : (P,) per-pattern scale; norm : (P,) ``m_p * scale_p``, the
        divisor of a SPRING distance into the normalized one
    search : the kNN (``TorqueIndex.knn`` by default); swap it for an
        approximate search with the same call
    prepare_s : what ``prepare`` took, s
    """

    index: TorqueIndex
    config: MatcherConfig
    patterns: PatternSet
    calibration: Calibration | None
    threshold: float
    scale: np.ndarray
    norm: np.ndarray
    rate_hz: float
    labels: list
    names: list[str]
    #: poses per second of each motion's offsets and positions: the index rate (not the source file's)
    motion_rate: list[float]
    #: each motion's length, s ("best" candidates: how far through the motion the stream is)
    length_s: list[float]
    search: PoseSearch
    prepare_s: float = 0.0
    #: where the patterns and calibration came from: "file" or "computed"
    source: str = "file"
    #: the recognizer's class margin (``MatcherConfig.class_margin``; None: off)
    margin: float | None = None
    #: P(right class | distance, path frames) fitted on the calibration
    #: (``index.matching.confidence_for``): the ``confidence`` of candidates; None: not calibrated
    confidence_model: ConfidenceModel | None = None
    #: (motions,) int32 class id of each motion (equal labels, equal ids; the kNN agreement cue)
    label_ids: np.ndarray | None = None
    #: (motions,) int32 copy group of each motion (``copy_groups``; ``copies_per_group``)
    copy_group: np.ndarray | None = None

    def confidence(self, distance: np.ndarray | float, frames: np.ndarray | float) -> np.ndarray | float | None:
        """The probability that a ``best`` candidate at normalized
        ``distance``, its path over ``frames`` stream frames, has the right
        class: fitted on the index's own calibration queries (other actors'
        motions streamed in, the candidates they got, right or wrong), so the
        same meaning on every calibrated index (0.8: four in five such
        candidates are right). None without a calibration, or with too few
        right-class candidates in it (one example per class)."""
        c = self.confidence_model
        return None if c is None else c(distance, frames)

    def pattern_data(self, p: int) -> np.ndarray:
        """Scaled features (m, D) of pattern p."""
        return self.patterns.data(self.index, p)


def _matching_for(index: TorqueIndex, cfg: MatcherConfig) -> tuple[MatchingData, str]:
    """The index's stored matcher data when it fits ``cfg``, else computed now."""
    want = cfg.model_settings()
    md = index.matching
    if md is not None and md.settings.run_key() == want.run_key():
        return md, "file"
    need_calibration = cfg.threshold is None or cfg.normalize == "wrong"
    if md is not None:
        log.info("index matcher data was built with other settings; computing it now")
    t = time.perf_counter()
    if need_calibration:
        md = compute_matching(index, want)
    else:
        md = MatchingData(want, build_patterns(index, *pattern_frames(want, index.rate_hz), want.window_overlap), None)
    log.info(
        "matcher patterns%s computed in %.2f s", " and calibration" if need_calibration else "", time.perf_counter() - t
    )
    return md, "computed"


def _build_search(index: TorqueIndex, cfg: MatcherConfig) -> Any:
    """The per-frame kNN of ``cfg.search`` over ``index``. "cover" uses the cover the index
    file stores (``build`` writes it); an index without one (an older file, an in-memory
    index) gets it computed now, once, and kept on the index. A cover with fewer than
    ``search_cover_min_ratio`` poses per representative does not pay: the eps kd-tree then."""
    params: dict[str, Any] = {}
    if cfg.search == "eps":
        params = {"eps": cfg.search_eps}
    elif cfg.search == "cover":
        if index.search_cover is None:
            from ..index.build import store_search_cover

            log.info(
                "kNN cover of %d poses computed in %.2f s (not stored in the index file; `build` stores it)",
                index.n_poses,
                store_search_cover(index),
            )
        n_reps = len(index.search_cover[0])
        if index.n_poses < cfg.search_cover_min_ratio * n_reps:
            log.info(
                "kNN: kd-tree eps %g (the cover has %d representatives for %d poses, under %g poses each)",
                cfg.search_eps,
                n_reps,
                index.n_poses,
                cfg.search_cover_min_ratio,
            )
            return neighbours.build(index.scaled, "eps", eps=cfg.search_eps)
        st = index.search_cover_settings or {}
        params = {
            "cover": index.search_cover,
            "radius": float(st.get("radius", neighbours.COVER_RADIUS)),
            "cap": int(st.get("cap", neighbours.COVER_CAP)),
            "refine": int(st.get("refine", 0)),  # how the groups were made: what the tree is over
            "reps_k": cfg.search_reps,
            "eps": cfg.search_reps_eps,
        }
    return neighbours.build(index.scaled, cfg.search, **params)


def prepare(index: TorqueIndex, config: MatcherConfig | None = None, search: PoseSearch | None = None) -> MatcherModel:
    """The ``MatcherModel`` of ``index`` under ``config``: patterns, scales
    and threshold from the index file's stored data (well under a second),
    or computed now (an in-memory index, other settings). ``search``
    replaces the index's exact kNN. Call it once when the daemon loads its
    index and give the model to every stream's ``StreamMatcher``."""
    t0 = time.perf_counter()
    cfg = config or MatcherConfig()
    md, source = _matching_for(index, cfg)
    pats = md.patterns
    calibration = None
    if cfg.threshold is None or cfg.normalize == "wrong":  # the scales need it too
        calibration = md.calibration(index, cfg.model_settings())
    threshold = float(cfg.threshold if cfg.threshold is not None else calibration.threshold)
    if cfg.normalize == "wrong":
        scale = np.asarray(calibration.scale, dtype=np.float64)
    else:
        scale = pats.normalizer(cfg.normalize) / pats.length
    if search is None and not cfg.all_patterns:
        search = _build_search(index, cfg)  # built now, not on the first frame
        if cfg.search_warm:
            search = neighbours.WarmStart(search, index.motion_start)
    rate = index.rate_hz
    return MatcherModel(
        index=index,
        config=cfg,
        patterns=pats,
        calibration=calibration,
        threshold=threshold,
        scale=scale,
        norm=scale * pats.length,
        rate_hz=rate,
        labels=[m.get("label") for m in index.motions],
        names=[str(m.get("name", i)) for i, m in enumerate(index.motions)],
        # offsets count poses, which are at the index rate: dividing by a 120 Hz source file's rate
        # made position_s and motion_offset_s 4x too small
        motion_rate=[float(rate)] * len(index.motions),
        length_s=[float(n) / rate for n in np.diff(np.asarray(index.motion_start))],
        search=search if search is not None else index,
        prepare_s=time.perf_counter() - t0,
        source=source,
        margin=cfg.class_margin,
        confidence_model=None
        if calibration is None
        else confidence_for(index, md, scale, threshold, cfg.model_settings(), cfg),
        label_ids=_label_ids([m.get("label") for m in index.motions]),
        copy_group=copy_groups(index.motions),
    )


def _label_ids(labels: list) -> np.ndarray:
    ids: dict[str, int] = {}
    return np.array([ids.setdefault(str(lb), len(ids)) for lb in labels], dtype=np.int32)


def copy_groups(motions: list[dict]) -> np.ndarray:
    """(motions,) int32: the copy group of each motion record, equal for an
    original and its augmented copies of the same label (``index.augment``:
    a copy's ``copy_of`` is its original's ``source``; a mirrored copy of a
    sided action has the other side's label, another group). A motion with
    neither field is its own group."""
    ids: dict[tuple, int] = {}
    out = np.empty(len(motions), dtype=np.int32)
    for i, m in enumerate(motions):
        origin = m.get("copy_of") or m.get("source")
        key = ("motion", i) if origin is None else (str(origin), str(m.get("label")))
        out[i] = ids.setdefault(key, len(ids))
    return out


def calibrate(index: TorqueIndex, config: MatcherConfig | None = None) -> Calibration:
    """Run the calibration of ``index`` under ``config`` now (ignoring any
    stored record) and read scales and threshold from it."""
    cfg = config or MatcherConfig()
    return compute_matching(index, cfg.model_settings()).calibration(index, cfg.model_settings())


class MatcherFactory:
    """``(index, config, stream) -> StreamMatcher`` for the daemon: prepares
    the model on the first call and shares it with every later stream of the
    same index and settings."""

    def __init__(self, search: PoseSearch | None = None):
        self.search = search
        self.model: MatcherModel | None = None

    def prepare(self, index: TorqueIndex, config: MatcherConfig | None) -> MatcherModel:
        """The shared model of ``index`` under ``config``, prepared now if it is not yet."""
        cfg = config or MatcherConfig()
        m = self.model
        if m is None or m.index is not index or m.config != cfg:
            self.model = m = prepare(index, cfg, self.search)
        return m

    def __call__(self, index: TorqueIndex, config: MatcherConfig | None, stream: str) -> StreamMatcher:
        return StreamMatcher(self.prepare(index, config), stream=stream)


# ---------------------------------------------------------------------------
# Recognizer


@dataclass(order=True)
class _Report:
    norm: float
    t0: int = field(compare=False)
    t1: int = field(compare=False)
    pattern: int = field(compare=False)
    distance: float = field(compare=False)
    label: Any = field(compare=False, default=None)
    motion: int = field(compare=False, default=-1)
    #: set when final: the best rival of another label (distance, label; inf/None: none
    #: within the threshold) and the distinct motions of its own label among its rivals
    runner_up: float = field(compare=False, default=math.inf)
    runner_up_label: Any = field(compare=False, default=None)
    support: int = field(compare=False, default=1)
    #: set when final with ``min_agreement``: the segment's kNN agreement with its label (None: not checked)
    agreement: float | None = field(compare=False, default=None)


_by_norm = operator.attrgetter("norm")


def _rivals(a0: int, a1: int, b0: int, b1: int, frac: float) -> bool:
    inter = min(a1, b1) - max(a0, b0) + 1
    return inter > 0 and inter >= frac * min(a1 - a0 + 1, b1 - b0 + 1)


def _outside(r: _Report, spans: list[tuple[int, int]]) -> _Report | None:
    """``r`` with its ends moved off the final ``spans`` it overlaps (it is
    not their rival, so it overlaps them only at its edges); None when
    nothing is left of it."""
    t0, t1 = r.t0, r.t1
    for a, b in spans:
        if a <= t0 <= b:
            t0 = b + 1
        if a <= t1 <= b:
            t1 = a - 1
    if t0 > t1:
        return None
    return r if (t0, t1) == (r.t0, r.t1) else replace(r, t0=t0, t1=t1)


class Recognizer:
    """Turns SPRING reports of many patterns into one event per action.

    Greedy non-maximum suppression over time: reports that overlap by at
    least ``overlap_fraction`` of the shorter one are rivals; the one with
    the smallest normalized distance wins and suppresses its rivals (also
    rivals arriving later). Reports overlapping a final one by less than
    that are not suppressed but trimmed to the frames outside it, so final
    events are disjoint. A report becomes final once ``hold`` ticks have
    passed since its end, no better rival is still waiting, and no pending
    SPRING candidate that could beat it overlaps it (waiting for those at
    most ``max_hold`` ticks).

    With ``vote_k > 1`` the final winner's label is decided by a vote among
    it and its rivals: per label the mean of its ``vote_k`` best distances
    from distinct motions (missing ones count as ``pad``); the event is the
    best report of the winning label."""

    def __init__(
        self,
        hold: int,
        max_hold: int,
        overlap_fraction: float,
        vote_k: int = 1,
        pad: float = 1.0,
        margin: float | None = None,
        min_agreement: float | None = None,
        agreement: Callable[[_Report], float | None] | None = None,
    ):
        self.hold, self.max_hold, self.frac = hold, max_hold, overlap_fraction
        self.vote_k, self.pad, self.margin = vote_k, pad, margin
        #: open set: a final match needs ``agreement(r) >= min_agreement`` (None: not checked)
        self.min_agreement, self.agreement = min_agreement, agreement
        self.pool: list[_Report] = []
        self.emitted: list[tuple[int, int]] = []

    def add(self, r: _Report) -> None:
        if any(_rivals(r.t0, r.t1, a, b, self.frac) for a, b in self.emitted):
            return  # a rival was already final
        self.pool.append(r)

    def poll(
        self,
        tick: int,
        final: bool = False,
        threat: Callable[[_Report], bool] | None = None,
    ) -> list[_Report]:
        """Final reports of this tick. ``threat(r) -> bool``: could a pending
        SPRING candidate or a live path still beat r."""
        out: list[_Report] = []
        spans: list[tuple[int, int]] = []  # winners' spans of this poll
        waiting: list[_Report] = []
        for r in sorted(self.pool, key=_by_norm):  # the dataclass order (norm only), without its __lt__ calls
            if any(_rivals(r.t0, r.t1, a, b, self.frac) for a, b in spans):
                continue  # suppressed by a winner of this poll
            if not final:
                age = tick - r.t1
                blocked = any(_rivals(r.t0, r.t1, w.t0, w.t1, self.frac) for w in waiting)
                danger = age < self.max_hold and threat is not None and threat(r)
                if age < self.hold or blocked or danger:
                    waiting.append(r)
                    continue
            # final matches are disjoint: a non-rival overlap is trimmed off the later / worse one
            w = _outside(self._context(self._vote(r) if self.vote_k > 1 else r), self.emitted + spans)
            if w is None:
                continue
            spans += [(r.t0, r.t1), (w.t0, w.t1)]
            if self.margin is not None and w.norm > self.margin * w.runner_up:
                continue  # open set: another class is about as close, too close to call (its rivals stay suppressed)
            if self.min_agreement is not None and self.agreement is not None:
                a = self.agreement(w)
                w = replace(w, agreement=a)
                if a is not None and a < self.min_agreement:
                    continue  # open set: the segment's frames do not look like its class (its rivals stay suppressed)
            out.append(w)
        self.pool = waiting
        self.emitted.extend(spans)
        # keep only emitted spans a future report could still overlap
        horizon = tick - 10 * max(self.max_hold, 1) - max((b - a for a, b in self.emitted), default=0)
        self.emitted = [(a, b) for a, b in self.emitted if b >= horizon]
        return sorted(out, key=lambda r: r.t0)

    def _context(self, r: _Report) -> _Report:
        """``r`` with its rivals' summary (``runner_up``, ``support``)."""
        rivals = [x for x in self.pool if x is not r and _rivals(r.t0, r.t1, x.t0, x.t1, self.frac)]
        other = min((x for x in rivals if x.label != r.label), default=None)
        support = len({x.motion for x in rivals if x.label == r.label} | {r.motion})
        if other is None:
            return replace(r, support=support)
        return replace(r, runner_up=other.norm, runner_up_label=other.label, support=support)

    def _vote(self, r: _Report) -> _Report:
        rivals = [x for x in self.pool if _rivals(r.t0, r.t1, x.t0, x.t1, self.frac)]
        by_label: dict[Any, dict[int, _Report]] = {}
        for x in rivals + [r]:
            best = by_label.setdefault(x.label, {})
            if x.motion not in best or x.norm < best[x.motion].norm:
                best[x.motion] = x

        def score(lb: Any) -> float:
            d = sorted(x.norm for x in by_label[lb].values())[: self.vote_k]
            return float(np.mean(d + [self.pad] * (self.vote_k - len(d))))

        win = min(by_label, key=lambda lb: (score(lb), lb != r.label))
        return min(by_label[win].values())


# ---------------------------------------------------------------------------
# The matcher


class StreamMatcher:
    """Recognizes motions of an index in one stream of feature frames.

    model : a ``MatcherModel`` (``prepare``), shared by every stream of its
        index; or a ``TorqueIndex``, prepared here with ``config`` (fine for
        one stream, wasteful for many)
    config : ``MatcherConfig`` when ``model`` is an index (a model has its own)
    stream : name used in error messages
    """

    def __init__(self, model: MatcherModel | TorqueIndex, config: MatcherConfig | None = None, stream: str = "stream"):
        if isinstance(model, TorqueIndex):
            model = prepare(model, config)
        elif config is not None and config != model.config:
            raise MatcherError(f"stream {stream}: a prepared model carries its own config; prepare one for this")
        self.model = model
        self.index = model.index
        self.config = cfg = model.config
        self.stream = stream
        self.rate_hz = model.rate_hz
        self.patterns = model.patterns
        self.calibration = model.calibration
        self.threshold = model.threshold
        self._scale = model.scale
        self._norm = model.norm  # d / _norm = normalized distance
        n_pat = len(self.patterns)
        # cells stored as the index's scaled poses are (float32: exact, and half the memory a tick reads);
        # room reserved for the live candidates of a steady stream (the hit ones run longer than the mean
        # pattern, up to 1.8x at 300k) and the dead cells a tick tolerates saves the regrowths that copied
        # every cell array in a catch-up (one took 13 ms of CPU at 300k)
        lengths = self.patterns.length
        if cfg.all_patterns or not cfg.max_candidates:
            reserve = int(lengths.sum()) if cfg.all_patterns else 0
        else:
            reserve = int(3 * (cfg.max_candidates + cfg.max_new) * (float(lengths.mean()) if n_pat else 1.0))
        self.bank = SpringBank(
            self.index.n_dims,
            capacity=min(max(n_pat, 1), 256),
            cell_dtype=self.index.scaled.dtype,
            reserve=reserve,
        )
        self._last_hit = np.full(n_pat, -(10**12), dtype=np.int64)
        self._since = np.full(n_pat, -(10**12), dtype=np.int64)  # tick of each live candidate's first kNN hit
        longest = int(self.patterns.length.max()) if n_pat else 1
        hist_s = cfg.history_s if cfg.history_s is not None else 2.5 * longest / self.rate_hz
        self._hist_len = max(1, int(round(hist_s * self.rate_hz)))
        self._hist = np.zeros((self._hist_len, self.index.n_dims))
        # push's fast path (_scale_fast): a bound on |raw features| under which the index's (x - offset) / scale
        # stays below a quarter of float32's largest value (no overflow, no rounding to inf)
        self._x_shape = (self.index.n_dims,)
        x_offset = np.asarray(self.index.offset, dtype=np.float64)
        x_scale = np.asarray(self.index.scale, dtype=np.float64)
        lim = 0.25 * float(np.finfo(np.float32).max) * float(x_scale.min(initial=np.inf))
        self._x_bound = lim - float(np.abs(x_offset).max(initial=0.0)) if x_scale.size else -1.0
        if not (np.isfinite(self._x_bound) and np.isfinite(x_scale).all()):  # every frame checked then
            self._x_bound = -1.0
        self._n_hist = 0
        self._times = array("d")
        self._frames = array("q")
        self._tick = -1
        self._ended = False
        # the class of each index pose and, per history frame, those of its kNN (the agreement cue)
        self._label_ids = model.label_ids if model.label_ids is not None else _label_ids(model.labels)
        self._pose_class = self._label_ids[self.index.pose_motion] if cfg.min_agreement is not None else None
        self._hist_nb = np.full((self._hist_len if self._pose_class is not None else 1, cfg.knn_k), -1, dtype=np.int32)
        # the last frame's kNN, for a search that warm-starts from it (``knn_warm``); None: none yet
        self._warm = cfg.search_warm and hasattr(model.search, "knn_warm")
        self.prev_neighbours: np.ndarray | None = None
        self.recognizer = Recognizer(
            cfg.hold_frames,
            cfg.max_hold_frames,
            cfg.overlap_fraction,
            cfg.vote_k,
            self.threshold,
            model.margin,
            cfg.min_agreement,
            self._agreement,
        )
        self.n_catchup = 0  # patterns added with catch-up so far (diagnostics)
        self.n_catchup_frames = 0  # history frames replayed into them (diagnostics)
        self.n_catchup_steps = 0  # catch-up bank steps (one per history frame per catch-up run)
        self.n_catchup_cells = 0  # SPRING cells updated in catch-up (steps x cells of the new patterns)
        self._waiting: dict[int, tuple[int, int]] = {}  # new candidates not yet caught up: tick and cell of the hit
        # copies_per_group: live or waiting patterns per motion, and motions with any per copy group
        group = model.copy_group if model.copy_group is not None else copy_groups(self.index.motions)
        # int64 arrays (what the compiled gating, spring_kernel's knn_hits and count_motions, takes)
        self._group = np.ascontiguousarray(group, dtype=np.int64)
        self._motion_n = np.zeros(len(group), dtype=np.int64)
        self._group_n = np.zeros(int(group.max()) + 1 if group.size else 0, dtype=np.int64)
        pats = self.patterns
        self._pat_motion = np.ascontiguousarray(pats.motion, dtype=np.int64)
        # each pattern's first pose
        self._first_pose = np.ascontiguousarray(np.asarray(self.index.motion_start)[pats.motion] + pats.offset,
                                                dtype=np.int64)  # fmt: skip
        self._pose_motion = np.ascontiguousarray(self.index.pose_motion)
        self._pose_patterns = np.ascontiguousarray(pats.pose_patterns, dtype=np.int64)
        if cfg.all_patterns:
            for p in range(n_pat):
                self._add_live(p)

    # -- candidates -----------------------------------------------------------
    def _add_live(self, p: int, bank: SpringBank | None = None) -> None:
        # not `bank or self.bank`: an empty SpringBank is falsy (len 0), which sent every new
        # candidate straight into the live bank and replayed the history into an empty one
        (self.bank if bank is None else bank).add_pattern(
            p,
            self.model.pattern_data(p),
            eps=self.threshold * float(self._norm[p]),
            penalty=self.config.step_penalty * float(self.patterns.spread[p]),
        )

    def _pattern_cells(self, keys: np.ndarray) -> np.ndarray:
        """The scaled features (float32) of patterns ``keys`` back to back (sum of lengths, D), the
        rows ``pattern_data`` gives one by one (the bank widens them to float64 as it stores them)."""
        # each pattern's rows are consecutive poses: slices joined (half the time of one fancy-indexed gather)
        sc = self.index.scaled
        parts = [sc[a : a + n] for a, n in zip(self._first_pose[keys].tolist(), self.patterns.length[keys].tolist())]
        return np.concatenate(parts) if parts else sc[:0]

    def _hits(self, x: np.ndarray, neighbours: np.ndarray | None = None) -> np.ndarray:
        """Patterns hit by the kNN of scaled frame ``x`` (or its given
        ``neighbours``, pose indices nearest first): those covering the
        neighbours of the ``knn_motions`` nearest distinct motions, in
        neighbour order."""
        if neighbours is None:
            _, neighbours = self.model.search.knn(x[None, :], self.config.knn_k)
        idx = np.ravel(neighbours)  # nearest first
        cap, per = self.config.knn_motions, self.config.copies_per_group
        kern = spring_kernel.get()
        if kern is not None:  # the same gating compiled: one call instead of ~30 small Python and numpy steps
            idx = np.ascontiguousarray(idx, dtype=np.int64)
            return kern.knn_hits(idx, self._pose_motion, self._motion_n, self._group, self._group_n, cap, per,
                                 self._pose_patterns, self._first_pose)  # fmt: skip
        n_poses = self._pose_motion.size
        if idx.size and (idx.min() < 0 or idx.max() >= n_poses):  # a short row padded with -1 (faiss) or N
            idx = idx[(idx >= 0) & (idx < n_poses)]
        if cap or per:
            # the first `cap` distinct motions in neighbour order, skipping new motions of a copy group
            # that has `per` candidate motions already (a dict on ~16 ints: cheaper than np.unique)
            motion = self.index.pose_motion[idx].tolist()
            keep: dict[int, bool] = {}
            kept = 0
            taken: dict[int, int] = {}  # copy group -> new motions kept this frame
            for mo in motion:
                if mo in keep:
                    continue
                ok = not cap or kept < cap
                if ok and per and not self._motion_n[mo]:
                    g = self._group[mo]
                    ok = self._group_n[g] + taken.get(g, 0) < per
                    if ok:
                        taken[g] = taken.get(g, 0) + 1
                keep[mo] = ok
                kept += ok
            if kept < len(keep):
                idx = idx[[keep[mo] for mo in motion]]
        table = self.patterns.pose_patterns[idx]
        k = table.shape[1]
        first: dict[int, int] = {}  # pattern -> its first position in the (pose, column) order
        for i, h in enumerate(table.ravel().tolist()):
            if h >= 0 and h not in first:
                first[h] = i
        hits = np.fromiter(first, dtype=np.int64, count=len(first))
        pose = idx[np.fromiter(first.values(), dtype=np.int64, count=len(first)) // k]
        return hits, pose - self._first_pose[hits]

    def _admit(self, hits: np.ndarray, cells: np.ndarray) -> list[Match]:
        """Make hit patterns live, catching new ones up on the history. At
        most ``max_new`` new ones per catch-up (the nearest first) and
        ``max_candidates`` live; new ones wait up to ``catchup_every`` frames
        to be caught up together. ``cells``: where in each hit pattern the
        kNN hit it."""
        cfg = self.config
        self._last_hit[hits] = self._tick
        live, waiting = self.bank._slot, self._waiting  # the bank's key -> slot dict: no call per hit
        hl = hits.tolist()
        # the hits neither live nor waiting (mostly none: a steady stream hits its live candidates), in hit order
        fresh = [j for j, p in enumerate(hl) if p not in live and p not in waiting]
        room = cfg.max_new - len(waiting)
        if fresh and room > 0:
            added = [hl[j] for j in fresh[:room]]
            for p, i in zip(added, cells[fresh[:room]].tolist()):
                waiting[p] = (self._tick, i)
            self._count(added, 1)
        # the oldest waiting one is the first: entries go in at increasing ticks and stay in order
        if not waiting or (
            len(waiting) < cfg.max_new and self._tick - next(iter(waiting.values()))[0] + 1 < cfg.catchup_every
        ):
            return []
        waiting, self._waiting = self._waiting, {}
        new = list(waiting)
        if cfg.catchup_cells:  # nearest first while the cells fit; the rest stay waiting for the next frame
            used = np.cumsum(self.patterns.length[new])
            k = max(1, int(np.searchsorted(used, cfg.catchup_cells, side="right")))
            self._waiting = {p: waiting[p] for p in new[k:]}  # their replay grows by the frames they wait
            new = new[:k]
        cap = cfg.max_candidates
        if cap and len(self.bank) + len(new) > cap:
            self._make_room(len(self.bank) + len(new) - cap)
            self._count(new[max(0, cap - len(self.bank)) :], -1)  # no room: dropped (they come back when hit)
            new = new[: max(0, cap - len(self.bank))]
            if not new:
                return []
        if cfg.catchup_from == "hit":  # cells into the pattern when hit, plus the frames it waited since
            need = [cfg.catchup_factor * (i + 1) + (self._tick - t) for t, i in (waiting[p] for p in new)]
        else:
            need = [cfg.catchup_factor * int(self.patterns.length[p]) for p in new]
        own = np.minimum(self._n_hist, np.ceil(need).astype(np.int64))
        if cfg.catchup_frames:
            own = np.minimum(own, cfg.catchup_frames)
        n = int(own.max())
        # each new candidate joins the replay at its own start (patterns added to a bank match only from
        # the next tick on), so one replayed from far back does not lend its history to the others
        starts = self._tick - own
        order = np.argsort(starts, kind="stable")
        keys = np.asarray(new, dtype=np.int64)[order]
        st = starts[order]
        lengths = self.patterns.length[keys].astype(np.int64, copy=False)
        ys = self._pattern_cells(keys)
        eps = (self.threshold * self._norm[keys]).astype(np.float64, copy=False)
        pen = (self.config.step_penalty * self.patterns.spread[keys]).astype(np.float64, copy=False)
        a = int(st[0])  # the replayed history: ticks a .. tick - 1, ring positions oldest first
        ticks = np.arange(a, self._tick)
        # unchecked: new distinct keys, the index's finite float32 poses, the (checked) history frames
        reports = self.bank._add_caught_up(
            keys.tolist(), ys, lengths, eps, pen, self._hist[ticks % self._hist_len], ticks, st - a
        )
        self._since[keys] = [waiting[p][0] for p in keys.tolist()]
        self.n_catchup += len(new)
        self.n_catchup_frames += int(own.sum())
        self.n_catchup_steps += n
        self.n_catchup_cells += int((own * self.patterns.length[new]).sum())
        return reports

    def _make_room(self, n: int) -> None:
        """Drop up to ``n`` live candidates not hit this frame and not
        pending: stale ones first, then the worst current score."""
        keys = np.asarray(self.bank.keys, dtype=np.int64)
        _, score, _ = self.bank.best_positions(self.config.best_min_path)
        score = score / self._scale[keys]
        stale = self._tick - self._last_hit[keys] > self.config.candidate_lifetime
        free = ~self.bank.pending_mask() & (self._last_hit[keys] < self._tick)
        order = np.lexsort((-score, ~stale))  # stale first, then worst score first
        self._remove(keys[order[free[order]]][:n].tolist())

    def _evict(self) -> None:
        """Drop candidates not hit within the lifetime whose SPRING state is
        neither pending nor holding a path as good as the threshold."""
        if self.config.all_patterns or not len(self.bank):
            return
        keys = np.asarray(self.bank.keys, dtype=np.int64)
        stale = self._tick - self._last_hit[keys] > self.config.candidate_lifetime
        if not stale.any():
            return
        _, score, _ = self.bank.best_positions(self.config.best_min_path)
        keep = self.bank.pending_mask() | (score / self._scale[keys] <= self.threshold)
        self._remove(keys[stale & ~keep].tolist())

    def _remove(self, keys: list[int]) -> None:
        """Drop live candidates ``keys`` from the bank (and from their copy groups' counts)."""
        self.bank.remove_patterns(keys)
        self._count(keys, -1)

    def _count(self, keys: list[int], d: int) -> None:
        """Count patterns ``keys`` in (d = 1) or out of (d = -1) the candidates of their motions and copy
        groups (``copies_per_group``)."""
        kern = spring_kernel.get()
        if kern is not None:
            if len(keys):
                kern.count_motions(np.asarray(keys, dtype=np.int64), self._pat_motion, self._motion_n, self._group,
                                   self._group_n, d)  # fmt: skip
            return
        motion = self.patterns.motion
        for p in keys:
            mo = int(motion[p])
            n = self._motion_n[mo]
            self._motion_n[mo] = n + d
            if (n == 0) != (n + d == 0):  # the motion became or stopped being a candidate
                self._group_n[self._group[mo]] += d

    # -- reports ---------------------------------------------------------------
    def _threat_fn(self) -> Callable[[_Report], bool] | None:
        """r -> bool: could something still beat r: a pending SPRING candidate
        (not yet reported) with a smaller normalized distance, started by r's end;
        or some live partial path, at least ``threat_progress`` of its pattern
        in and started before r ends, scoring better than r so far (normalized
        like a match, over the cells it has covered). Both as arrays, computed
        on the first question (none asked, none computed)."""
        if not len(self.bank) or not self.recognizer.pool:
            return None
        cache: list[tuple[np.ndarray, np.ndarray]] = []

        def threat(r: _Report) -> bool:
            if not cache:
                cache.append(self._threat_arrays())
            score, start = cache[0]
            return bool(np.any((score < r.norm) & (start <= r.t1)))

        return threat

    def _threat_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(score, start) of what could beat a report: pending candidates' normalized d_min and start
        tick, then (with ``threat_progress``) the live paths' score so far and start tick."""
        keys, dmin, ts = self.bank.pending_arrays()
        score, start = [dmin / self._norm[np.asarray(keys, dtype=np.int64)]], [ts]
        frac = self.config.threat_progress
        if frac is not None:  # flat over the live cells holding a path that far in
            keys = np.asarray(self.bank.keys, dtype=np.int64)
            d, s = self.bank.path_scores(frac, self._norm[keys] / self.patterns.length[keys])
            score.append(d)
            start.append(s)
        return np.concatenate(score), np.concatenate(start)

    def _active(self, mt: Match) -> bool:
        """Report filters. The stream segment is at most ``max_warp`` times
        shorter or longer than the pattern, and moves at least
        ``min_activity`` times as much as the pattern (spread of its frames,
        the part still in the history): a still or barely moving stream
        cannot match an action."""
        if self.config.catchup_reports == "ongoing" and mt.t_end < self._since[int(mt.key)]:
            return False  # over before the kNN first hit this pattern: the replayed history alone found it
        w = self.config.max_warp
        n = mt.t_end - mt.t_start + 1
        if w is not None and not (mt.length / w <= n <= mt.length * w):
            return False
        if not self.config.min_activity:
            return True
        lo = max(mt.t_start, self._tick - self._n_hist + 1)
        if lo > mt.t_end:
            return True  # segment left the history: cannot check
        seg = self._hist[np.arange(lo, mt.t_end + 1) % self._hist_len]
        spread = float(np.linalg.norm(seg - seg.mean(axis=0), axis=1).mean())
        return spread >= self.config.min_activity * float(self.patterns.spread[int(mt.key)])

    def _agreement(self, r: _Report) -> float | None:
        """Share of the kNN poses of r's stream segment's frames (the part
        still in the history; ``knn_k`` per frame) that belong to r's class;
        None when the segment left the history (cannot check)."""
        return self._agreement_of(r.t0, r.t1, r.motion)

    def _agreement_of(self, t0: int, t1: int, motion: int) -> float | None:
        """The same over stream ticks t0..t1 and the class of ``motion``."""
        if self._pose_class is None:
            return None
        lo = max(t0, self._tick - self._n_hist + 1)
        if lo > t1:
            return None
        # the ring's rows of ticks lo..t1 as at most two views (no gather), counted, not summed
        a, b, n = lo % self._hist_len, t1 % self._hist_len, self._hist_len
        parts = (self._hist_nb[a : b + 1],) if a <= b else (self._hist_nb[a:n], self._hist_nb[: b + 1])
        label = self._label_ids[motion]
        hit = sum(np.count_nonzero(nb == label) for nb in parts)
        valid = sum(np.count_nonzero(nb >= 0) for nb in parts)
        return float(hit / max(valid, 1))

    def _to_report(self, mt: Match) -> _Report:
        p = int(mt.key)
        i = int(self.patterns.motion[p])
        return _Report(mt.distance / self._norm[p], mt.t_start, mt.t_end, p, mt.distance, self.model.labels[i], i)

    def _event(self, r: _Report) -> dict:
        i = int(self.patterns.motion[r.pattern])
        return {
            "type": "match",
            "label": self.model.labels[i],
            "motion": self.model.names[i],
            "distance": float(r.norm),
            "start_s": float(self._times[r.t0]),
            "end_s": float(self._times[r.t1]),
            "start_frame": int(self._frames[r.t0]),
            "end_frame": int(self._frames[r.t1]),
            "motion_offset_s": float(self.patterns.offset[r.pattern] / self.model.motion_rate[i]),
            "time_s": float(self._times[self._tick]) if self._tick >= 0 else 0.0,
            # open set: the best rival of another class (None: none within the threshold)
            "runner_up_label": r.runner_up_label,
            "runner_up_distance": float(r.runner_up) if math.isfinite(r.runner_up) else None,
            "support": int(r.support),
            # open set, with min_agreement: the share of the segment's frames' kNN poses in its class
            "agreement": r.agreement,
        }

    def best(self) -> dict:
        """The provisional report: the ``top_n`` live motions by the mean
        local cost of the best current warping path, and where in each
        motion the stream is now."""
        cfg = self.config
        cands: list[dict] = []
        if len(self.bank) and cfg.top_n:
            keys = np.asarray(self.bank.keys, dtype=np.int64)
            # the cell of the best mean local cost per pattern, within the warp limit of matches too,
            # and the first stream tick of that path (the agreement cue)
            pos, per_cell, t_from = self.bank.best_positions(cfg.best_min_path, cfg.max_warp, self._tick)
            score = per_cell / self._scale[keys]
            ok = np.isfinite(score)
            keys, pos, score, t_from = keys[ok], pos[ok], score[ok], t_from[ok]
            motion = self.patterns.motion[keys]
            sel = top_per_motion(score, motion, cfg.top_n)
            for k in sel:
                i = int(motion[k])
                frame = int(self.patterns.offset[keys[k]] + pos[k])
                conf = self.model.confidence(float(score[k]), self._tick - int(t_from[k]) + 1)
                agree = self._agreement_of(int(t_from[k]), self._tick, i)
                cands.append(
                    {
                        "motion": self.model.names[i],
                        "label": self.model.labels[i],
                        "position_s": frame / self.model.motion_rate[i],
                        "length_s": self.model.length_s[i],
                        "distance": float(score[k]),
                        "relative_distance": float(score[k]) / self.threshold,
                        "confidence": None if conf is None else float(conf),
                        # with min_agreement: the kNN agreement of the path's stream frames with its class
                        **({} if agree is None else {"agreement": agree}),
                    }
                )
        t = float(self._times[self._tick]) if self._tick >= 0 else 0.0
        return {"type": "best", "time_s": t, "candidates": cands, "threshold": self.threshold,
                "state": self._open_state(cands)}  # fmt: skip

    def _open_state(self, cands: list[dict]) -> str:
        return open_set_state(cands, self.threshold, self.model.margin, self.config.min_agreement)

    # -- the stream -------------------------------------------------------------
    def push(
        self, frame_index: int, t_s: float, features: np.ndarray, neighbours: np.ndarray | None = None
    ) -> list[dict]:
        """One feature frame (D,) raw, at stream time ``t_s`` (s); returns the
        reports it triggers (``best`` every ``report_every`` frames, ``match``
        events when final). ``neighbours``: this frame's kNN pose indices (k,)
        from ``knn_many`` (one search for many streams), else searched here."""
        if self._ended:
            raise MatcherError(f"stream {self.stream}: frame {frame_index} after end()")
        x_raw = np.asarray(features, dtype=np.float64)
        t_s = float(t_s)
        x = self._scale_fast(x_raw)
        if x is None or not math.isfinite(t_s) or (self._times and t_s < self._times[-1]):
            x = self._checked(frame_index, t_s, x_raw)
        # Every check is above: from here on the frame is consumed as a whole
        # (a failure after the tick advanced left the bank a tick behind).
        self._tick += 1
        self._times.append(t_s)
        self._frames.append(int(frame_index))
        reports: list[Match] = []
        if neighbours is None and self._warm:
            _, neighbours = self.model.search.knn_warm(x[None, :], self.config.knn_k, self._prev_rows([self]))
        if self._pose_class is not None and neighbours is None:  # the agreement cue reads them: search once
            _, neighbours = self.model.search.knn(x[None, :], self.config.knn_k)
        if self._warm:
            self.prev_neighbours = np.ravel(neighbours)[: self.config.knn_k]
        if not self.config.all_patterns:
            reports += self._admit(*self._hits(x, neighbours))
        reports += self.bank._step(x, self._tick)  # x (D,) float64 finite, the tick new: checked above
        self._hist[self._tick % self._hist_len] = x
        if self._pose_class is not None:
            nb = np.ravel(neighbours)[: self.config.knn_k]
            nb = nb[(nb >= 0) & (nb < self._pose_class.size)]  # an approximate search may pad with -1
            self._hist_nb[self._tick % self._hist_len] = -1
            self._hist_nb[self._tick % self._hist_len, : nb.size] = self._pose_class[nb]
        self._n_hist = min(self._n_hist + 1, self._hist_len)
        for mt in reports:
            if self._active(mt):
                self.recognizer.add(self._to_report(mt))
        # pending candidates and live paths both reach the recognizer through threat (one array test per report)
        out = [self._event(r) for r in self.recognizer.poll(self._tick, threat=self._threat_fn())]
        if self._tick % self.config.report_every == 0:
            self._evict()
            out.append(self.best())
        return out

    def _checked(self, frame_index: int, t_s: float, x_raw: np.ndarray) -> np.ndarray:
        """``push``'s checks of a frame, in order (each failure a one-line MatcherError naming the stream
        and frame); the scaled frame (D,) float64. What ``push`` runs when ``_scale_fast`` declined the
        frame or its time is off."""
        if x_raw.shape != (self.index.n_dims,):
            raise MatcherError(
                f"stream {self.stream}, frame {frame_index}: expected "
                f"{self.index.n_dims} features, got shape {x_raw.shape}"
            )
        if not np.isfinite(x_raw).all():
            raise MatcherError(f"stream {self.stream}, frame {frame_index}: features contain NaN or inf")
        if not math.isfinite(t_s) or (self._times and t_s < self._times[-1]):
            raise MatcherError(
                f"stream {self.stream}, frame {frame_index}: time {t_s} s "
                f"goes back from {self._times[-1] if self._times else 0.0} s"
            )
        with np.errstate(over="ignore", invalid="ignore"):
            x = self.index.scale_features(x_raw).astype(np.float64)
        if not np.isfinite(x).all():  # finite but huge: overflows the scaled float32
            raise MatcherError(
                f"stream {self.stream}, frame {frame_index}: features out of range "
                f"(max |x| {float(np.abs(x_raw).max()):.3g})"
            )
        return x

    def _scale_fast(self, x_raw: np.ndarray) -> np.ndarray | None:
        """The scaled frame (D,) float64 (``index.scale_features``' float32 values, widened), or None
        when ``x_raw`` is not a (D,) frame well within range (NaN, inf, or |x| near float32's limit;
        ``_checked`` then says what is wrong): one bound test instead of two finiteness tests and an
        errstate per frame. Under the bound nothing overflows, in float64 nor in the float32 cast."""
        if x_raw.shape != self._x_shape or not float(np.abs(x_raw).max()) <= self._x_bound:
            return None  # a NaN fails the comparison too
        return self.index.scale_features(x_raw).astype(np.float64)  # the index's one scaling (~1 us more)

    @staticmethod
    def _prev_rows(matchers: list[StreamMatcher]) -> np.ndarray | None:
        """(n, knn_k) the matchers' last kNN, -1 rows where none; None when none has one."""
        if all(m.prev_neighbours is None for m in matchers):
            return None
        out = np.full((len(matchers), matchers[0].config.knn_k), -1, dtype=np.int64)
        for r, m in enumerate(matchers):
            if m.prev_neighbours is not None:
                out[r, : m.prev_neighbours.size] = m.prev_neighbours[: out.shape[1]]
        return out

    def end(self) -> list[dict]:
        """End of stream: final events for everything still pending."""
        if self._ended:
            return []
        self._ended = True
        for mt in self.bank.flush():
            if self._active(mt):
                self.recognizer.add(self._to_report(mt))
        return [self._event(r) for r in self.recognizer.poll(self._tick, final=True)]

    @property
    def defer_housekeeping(self) -> bool:
        """True: ``push`` leaves the SPRING bank's dead cells in place (the squeeze a tick would make
        when a third of the cells are dead, ~0.2-0.3 ms at 300k poses) for ``housekeeping`` to drop,
        e.g. after a batch's reports are published. The reports are the same either way (the squeeze
        changes no bit); the ticks in between pay for the dead cells' local costs. Default False.
        Candidate admission and eviction (``_make_room``, ``_evict``) and the compaction a new pattern
        may need stay in ``push``: when they run decides which patterns are live, hence the reports."""
        return self.bank.defer_squeeze

    @defer_housekeeping.setter
    def defer_housekeeping(self, on: bool) -> None:
        self.bank.defer_squeeze = bool(on)

    def housekeeping(self) -> bool:
        """The housekeeping ``defer_housekeeping`` held back, run now (cheap when there is none: a
        couple of integer tests); returns whether there was work. Call it between pushes only."""
        return self.bank.housekeeping()

    @property
    def n_live(self) -> int:
        """Live candidate patterns."""
        return len(self.bank)

    def describe(self) -> dict:
        """Settings and calibration, for logs and docs."""
        d = {
            "config": asdict(self.config),
            "threshold": self.threshold,
            "patterns": len(self.patterns),
            "rate_hz": self.rate_hz,
            "prepare_s": round(self.model.prepare_s, 3),
            "source": self.model.source,
        }
        if self.calibration is not None:
            d["calibration"] = self.calibration.summary()
        return d


def open_set_state(
    cands: list[dict], threshold: float, margin: float | None = None, min_agreement: float | None = None
) -> str:
    """The open-set state of a ``best`` report's candidates (best first, each
    with ``distance`` and ``label``): "known" when the best one is within the
    threshold, with a ``class_margin`` clearly ahead of the best candidate of
    another class, and with ``min_agreement`` its ``agreement`` (when given)
    at least that (the rules final matches follow); else "unknown": nothing
    in the index is close enough to call."""
    if not cands or cands[0]["distance"] > threshold:
        return "unknown"
    a = cands[0].get("agreement")
    if min_agreement is not None and a is not None and a < min_agreement:
        return "unknown"
    if margin is None:
        return "known"
    other = min((c["distance"] for c in cands if c["label"] != cands[0]["label"]), default=math.inf)
    return "known" if other > threshold or cands[0]["distance"] <= margin * other else "unknown"


def knn_many(matchers: list[StreamMatcher], features: list[np.ndarray]) -> list[np.ndarray | None]:
    """The kNN of many streams' feature frames, one search call per shared
    model: frame i (raw, (D,)) of ``matchers[i]`` -> its pose indices (k,),
    nearest first, to pass as ``push(..., neighbours=)``; the indices ``push``
    would search itself (each query row is searched on its own). None where a
    matcher needs no search (``all_patterns``) or would refuse the frame
    (``push`` then raises its own error), so one stream's bad frame costs no
    other stream anything."""
    out: list[np.ndarray | None] = [None] * len(matchers)
    groups: dict[int, list[int]] = {}
    for i, m in enumerate(matchers):
        x = np.asarray(features[i])
        if not m.config.all_patterns and x.shape == (m.index.n_dims,) and np.isfinite(x).all():
            groups.setdefault(id(m.model), []).append(i)
    for rows in groups.values():
        m0 = matchers[rows[0]]
        with np.errstate(over="ignore", invalid="ignore"):
            x = m0.index.scale_features(np.stack([np.asarray(features[i], dtype=np.float64) for i in rows]))
        ok = np.isfinite(x).all(axis=1)  # finite but huge overflows the float32: push refuses it
        if not ok.any():
            continue
        if m0._warm:  # each stream's last kNN warm-starts its row
            prev = StreamMatcher._prev_rows([matchers[i] for i in np.asarray(rows)[ok]])
            _, idx = m0.model.search.knn_warm(x[ok].astype(np.float64), m0.config.knn_k, prev)
        else:
            _, idx = m0.model.search.knn(x[ok].astype(np.float64), m0.config.knn_k)
        for i, nb in zip(np.asarray(rows)[ok], np.asarray(idx).reshape(int(ok.sum()), -1)):
            out[int(i)] = nb
    return out
