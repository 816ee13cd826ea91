"""StreamMatcher: candidates, recognizer and reports, on synthetic and real data."""

from __future__ import annotations

import numpy as np
import pytest

from tests.stream.helpers import sample_t30_index
from torquematch.index import spring_kernel
from torquematch.index.errors import TorquematchError
from torquematch.index.store import TorqueIndex
from torquematch.stream.matcher import (
    MatcherConfig,
    MatcherError,
    StreamMatcher,
    build_patterns,
    calibrate,
    prepare,
    time_warp,
)

DIM = 10
RATE = 30.0


def _synthetic(seed: int = 0, n_labels: int = 5, per_label: int = 4, long_label: int | None = None):
    """Random-walk 'motions': per label one prototype, per motion a warped,
    offset, noisy copy; two 'actors'. Returns (index, prototypes, rng)."""
    rng = np.random.default_rng(seed)
    protos = []
    for lb in range(n_labels):
        n = 300 if lb == long_label else int(rng.integers(40, 70))
        protos.append(np.cumsum(rng.normal(size=(n, DIM)), axis=0))
    feats, motions = [], []
    for lb, pr in enumerate(protos):
        for k in range(per_label):
            f = time_warp(pr, rng.uniform(0.8, 1.25)) + rng.normal(scale=0.3, size=(1, DIM))
            f = f + rng.normal(scale=0.15, size=f.shape)
            feats.append(f)
            motions.append(
                dict(
                    name=f"m{lb}_{k}",
                    label=f"L{lb}",
                    actor="ab"[k % 2],
                    source=f"m{lb}_{k}.amc",
                    n_frames=len(f),
                    rate_hz=RATE,
                )
            )
    index = TorqueIndex.from_features(feats, motions, {"feature_set": "T10", "rate_hz": RATE}, scaling="zscore")
    return index, protos, rng


def _stream(protos, rng, n_clips: int, gap: int = 15, labels=None):
    """Warped copies of the prototypes separated by gaps far from all of them.
    Returns frames (T, D) raw and the truth [(start, end, label)]."""
    pieces, truth, t = [], [], 0
    for c in range(n_clips):
        lb = int(rng.integers(len(protos))) if labels is None else labels[c]
        g = np.cumsum(rng.normal(scale=0.3, size=(gap, DIM)), axis=0) + 30.0
        pieces.append(g)
        t += gap
        f = time_warp(protos[lb], rng.uniform(0.8, 1.25)) + rng.normal(scale=0.15, size=(1, DIM))
        f = f + rng.normal(scale=0.15, size=f.shape)
        pieces.append(f)
        truth.append((t, t + len(f) - 1, f"L{lb}"))
        t += len(f)
    return np.concatenate(pieces), truth


def _run(matcher, frames, end=True):
    events, bests = [], []
    for i, x in enumerate(frames):
        for r in matcher.push(i, i / RATE, x):
            (events if r["type"] == "match" else bests).append(r)
    tail = matcher.end() if end else []
    return events, bests, tail


def _overlap(e, s0, s1):
    return min(e["end_frame"], s1) - max(e["start_frame"], s0) + 1


def _check_recognized(events, truth):
    spans = sorted((e["start_frame"], e["end_frame"]) for e in events)
    for (_a0, a1), (b0, _b1) in zip(spans, spans[1:]):
        assert a1 < b0, f"events overlap: {spans}"
    assert len(events) == len(truth)
    for s0, s1, lb in truth:
        best = max(events, key=lambda e: _overlap(e, s0, s1))
        assert best["label"] == lb
        assert _overlap(best, s0, s1) >= 0.8 * (s1 - s0 + 1)


@pytest.fixture(scope="module")
def synth():
    return _synthetic()


def test_recognizes_warped_copies_with_right_labels(synth):
    index, protos, _ = synth
    frames, truth = _stream(protos, np.random.default_rng(11), n_clips=10)
    m = StreamMatcher(index, MatcherConfig(report_every=5))
    events, bests, tail = _run(m, frames)
    _check_recognized(events + tail, truth)
    for e in events:  # final within the hold + a few frames of the action's end
        assert 0.0 <= e["time_s"] - e["end_s"] <= (m.config.max_hold_frames + 2) / RATE
        assert e["distance"] <= m.threshold
        assert isinstance(e["distance"], float) and isinstance(e["start_frame"], int)
    assert len(bests) == pytest.approx(len(frames) / 5, abs=1)
    # the kNN-gated matcher agrees with SPRING over every pattern
    m_all = StreamMatcher(index, MatcherConfig(all_patterns=True))
    ev_all, _, tail_all = _run(m_all, frames)

    def key(e):
        return (e["motion"], e["start_frame"], e["end_frame"])

    assert sorted(map(key, events + tail)) == sorted(map(key, ev_all + tail_all))


def test_end_flushes_pending_match(synth):
    index, protos, _ = synth
    frames, truth = _stream(protos, np.random.default_rng(12), n_clips=2)
    m = StreamMatcher(index, MatcherConfig())
    events, _, tail = _run(m, frames)  # the stream stops right at the last clip's end
    assert len(events) == 1 and len(tail) == 1
    assert tail[0]["label"] == truth[-1][2]
    assert abs(tail[0]["end_frame"] - truth[-1][1]) <= 2
    assert m.end() == []
    with pytest.raises(MatcherError, match="after end"):
        m.push(len(frames), 99.0, frames[0])


def test_dropped_candidates_are_readded_and_caught_up(synth):
    index, protos, _ = synth
    frames, truth = _stream(protos, np.random.default_rng(13), n_clips=8, gap=40)
    # lifetime 0: a candidate leaves as soon as a tick passes without a hit
    # (unless its SPRING state is good), so candidates come and go constantly
    m = StreamMatcher(index, MatcherConfig(candidate_lifetime=0, report_every=1))
    seen = set()
    n_live_max = 0
    events = []
    for i, x in enumerate(frames):
        events += [r for r in m.push(i, i / RATE, x) if r["type"] == "match"]
        seen.update(m.bank.keys)
        n_live_max = max(n_live_max, m.n_live)
    events += m.end()
    assert m.n_catchup > len(seen)  # some patterns were dropped and re-added
    assert n_live_max < len(m.patterns)
    _check_recognized(events, truth)


def test_best_reports_follow_position_in_motion(synth):
    index, protos, _ = synth
    pr = protos[2]
    frames = np.concatenate([np.full((10, DIM), 30.0), pr, np.full((10, DIM), 30.0)])
    m = StreamMatcher(index, MatcherConfig(report_every=1, top_n=3))
    seen = []  # (stream frame within the clip, motion, position_s) of the top candidate
    for i, x in enumerate(frames):
        for r in m.push(i, i / RATE, x):
            if r["type"] == "best" and 10 + 15 <= i < 10 + len(pr) and r["candidates"]:
                top = r["candidates"][0]
                assert top["label"] == "L2"
                seen.append((i - 10, top["motion"], top["position_s"]))
    assert len(seen) > 10
    # follow the motion that is on top most often (copies differ in their warp)
    name = max({mo for _, mo, _ in seen}, key=lambda mo: sum(1 for _, x, _ in seen if x == mo))
    t = np.array([i for i, mo, _ in seen if mo == name]) / RATE
    ps = np.array([p for _, mo, p in seen if mo == name])
    assert len(ps) > 5
    assert np.all(np.diff(ps) >= -1.5 / RATE)  # moves forward through the motion
    # roughly in step with the stream (the copies are warped by 0.8 .. 1.25)
    assert np.all(np.abs(ps - t) <= 0.3 * t + 0.2)


def test_best_reports_carry_a_calibrated_confidence_and_an_open_set_state(synth):
    from torquematch.stream.matcher import prepare

    index, protos, _ = synth
    model = prepare(index, MatcherConfig(report_every=1, top_n=3))
    cm = model.confidence_model
    assert cm is not None and cm.n_right >= 5 and cm.n_wrong >= 5
    # P(right class | distance, path frames): a probability, fitted with the matcher's own settings
    grid = np.linspace(0.01, 3.0, 50)
    conf = model.confidence(grid, 20)
    assert np.all((conf >= 0) & (conf <= 1)) and cm.fit["top_n"] == 3
    still = np.full((40, DIM), 30.0)  # far from every motion
    frames = np.concatenate([still, protos[2], still])
    m = StreamMatcher(model)
    states = {}
    for i, x in enumerate(frames):
        for r in m.push(i, i / RATE, x):
            if r["type"] == "best":
                assert r["threshold"] == m.threshold and r["state"] in ("known", "unknown")
                for c in r["candidates"]:
                    assert c["relative_distance"] == pytest.approx(c["distance"] / m.threshold)
                    assert 0.0 <= c["confidence"] <= 1.0
                states.setdefault("in" if 40 + 20 <= i < 40 + len(protos[2]) else "out", []).append(r["state"])
    assert states["out"][:5] == ["unknown"] * 5  # nothing yet: unknown
    assert states["in"].count("known") > 0.5 * len(states["in"])


def test_part_of_long_motion_is_found_through_windows():
    index, protos, rng = _synthetic(seed=3, n_labels=4, per_label=2, long_label=1)
    cfg = MatcherConfig(max_pattern_s=4.0, window_s=2.0, window_overlap=0.5)
    pats = build_patterns(index, 120, 60, 0.5)
    long_motions = [i for i, mm in enumerate(index.motions) if mm["label"] == "L1"]
    for i in long_motions:  # windows cover every frame, 50 % overlap
        sel = pats.motion == i
        n = index.motion_start[i + 1] - index.motion_start[i]
        assert sel.sum() >= 2 and np.all(pats.length[sel] == 60)
        covered = np.zeros(n, bool)
        for o in pats.offset[sel]:
            covered[o : o + 60] = True
        assert covered.all()
    # every pose knows its covering patterns
    assert np.all((pats.pose_patterns >= 0).sum(axis=1) >= 1)
    piece = protos[1][100:170] + rng.normal(scale=0.15, size=(70, DIM))
    frames = np.concatenate([np.full((20, DIM), 30.0), piece, np.full((30, DIM), 30.0)])
    m = StreamMatcher(index, cfg)
    events, _, tail = _run(m, frames)
    ev = events + tail
    assert len(ev) >= 1 and all(e["label"] == "L1" for e in ev)
    assert max(e["motion_offset_s"] for e in ev) > 1.0


def test_calibration_separates_and_is_cached(synth):
    index, _, _ = synth
    cfg = MatcherConfig()
    cal = calibrate(index, cfg)
    s = cal.summary()
    assert s["correct_median"] < s["wrong_median"] and s["correct_beats_wrong"] >= 0.9
    # reject mode: the (1 - reject_fraction) quantile of the wrong-class scores
    assert s["unknown_rejected"] == pytest.approx(cfg.reject_fraction, abs=1.5 / cal.n_queries)
    assert s["known_detected"] >= 0.9
    assert cal.scale.shape == (len(build_patterns(index, 240, 90, 0.5)),) and np.all(cal.scale > 0)
    from torquematch.stream.matcher import prepare

    model = prepare(index, MatcherConfig())  # one model, shared by every stream
    m1, m2 = StreamMatcher(model, stream="a"), StreamMatcher(model, stream="b")
    assert m1.calibration is m2.calibration is model.calibration and m1.bank is not m2.bank
    assert m1.threshold == pytest.approx(cal.threshold)
    assert not [k for k in vars(index) if "torquematch" in k]  # nothing cached on the index
    yo = calibrate(index, MatcherConfig(threshold_mode="youden")).summary()
    assert yo["known_detected"] >= 0.9 and yo["unknown_rejected"] >= 0.9
    eq = calibrate(index, MatcherConfig(threshold_mode="equal")).summary()  # equal error
    assert eq["known_detected"] >= 0.9 and abs(eq["known_detected"] - eq["unknown_rejected"]) <= 2.0 / cal.n_queries
    # the other normalizations work too
    sp = calibrate(index, MatcherConfig(normalize="spread", threshold_mode="youden")).summary()
    assert sp["correct_median"] < sp["threshold"] < sp["wrong_median"]


def test_a_rejected_frame_consumes_no_tick(synth):
    """A finite frame whose scaled features overflow (1e300) used to advance
    the tick before the kNN failed; the next new candidate's catch-up bank
    was then a tick ahead of the live one ("cannot adopt a bank at tick 14
    into one at tick 13", seen in a fuzz run)."""
    index, protos, rng = synth
    frames, _ = _stream(protos, np.random.default_rng(3), n_clips=3)
    from torquematch.stream.matcher import prepare

    model = prepare(index, MatcherConfig(threshold=1.0, candidate_lifetime=0, report_every=1))
    ref = StreamMatcher(model)
    want = [r for i, x in enumerate(frames) for r in ref.push(i, i / RATE, x)] + ref.end()
    for k in (5, 14, 40, 77):  # 14 reproduced the SpringError before the fix
        m = StreamMatcher(model)
        got = []
        for i, x in enumerate(frames):
            if i == k:
                with pytest.raises(MatcherError, match="out of range"):
                    m.push(i, i / RATE, np.full(DIM, 1e300))
            got += m.push(i, i / RATE, x)
        assert got + m.end() == want  # the rejected frame left no trace


def test_bad_frames_are_reported_clearly(synth):
    index, _, _ = synth
    m = StreamMatcher(index, MatcherConfig(threshold=1.0), stream="cam1")
    with pytest.raises(MatcherError, match=r"cam1, frame 0: expected 10 features"):
        m.push(0, 0.0, np.zeros(3))
    with pytest.raises(MatcherError, match="NaN"):
        m.push(0, 0.0, np.full(DIM, np.nan))
    m.push(0, 1.0, np.zeros(DIM))
    with pytest.raises(MatcherError, match="goes back"):
        m.push(1, 0.5, np.zeros(DIM))
    with pytest.raises(MatcherError, match="threshold_mode"):
        MatcherConfig(threshold_mode="magic")
    assert issubclass(MatcherError, TorquematchError)


@pytest.fixture(scope="module")
def sample_hdm05(sample_dir):
    """T30 features of the shipped HDM05 sample: index of actors bd and bk,
    plus two clips of actor dg (jog, squat) for the stream."""
    import dataclasses

    from torquematch.index.features import FeatureConfig, batch_features
    from torquematch.index.io import load_motion

    cfg = FeatureConfig(feature_set="T30")
    index = sample_t30_index(sample_dir)
    stream = []
    for cls in ("jogLeftCircle4StepsRstart", "squat1Reps"):
        (p,) = (sample_dir / "hdm05").glob(f"HDM_dg_{cls}_*.amc")
        mo = load_motion(p)
        last = mo.frames(mo.n_frames - 1)
        held = dataclasses.replace(
            last,
            local_rotations=np.repeat(last.local_rotations, 150, 0),
            local_positions_m=np.repeat(last.local_positions_m, 150, 0),
        )
        stream.append((cls, batch_features(mo, cfg), batch_features(held, cfg)[-30:]))
    return index, stream


def test_real_sample_clips_of_another_actor_are_recognized(sample_hdm05):
    index, stream = sample_hdm05
    assert {m["actor"] for m in index.motions} == {"bd", "bk"}
    parts, truth, t = [], [], 0
    for cls, f, gap in stream:
        parts += [f, gap]
        truth.append((t, t + len(f) - 1, cls))
        t += len(f) + len(gap)
    frames = np.concatenate(parts)
    m = StreamMatcher(index, MatcherConfig())
    assert m.threshold > 0 and m.calibration.summary()["correct_beats_wrong"] > 0.5
    events = []
    for i, x in enumerate(frames):
        events += [r for r in m.push(i, i / 30.0, x) if r["type"] == "match"]
    events += m.end()
    for s0, s1, cls in truth:
        over = [e for e in events if _overlap(e, s0, s1) > 0]
        assert over, f"no event on the dg {cls} clip"
        best = max(over, key=lambda e: _overlap(e, s0, s1))
        assert best["label"] == cls and best["motion"].startswith("HDM_b")
    for _s0, s1, _ in truth:  # nothing fires in the held-pose gaps
        gap0, gap1 = s1 + 1, s1 + 30
        assert not [e for e in events if e["start_frame"] >= gap0 and e["end_frame"] <= gap1]


def test_warm_started_search_gives_the_same_reports(sample_hdm05):
    """search_warm with the exact kd-tree finds the plain search's neighbours
    (index.neighbours.WarmStart), so every report is the same, searched by
    push itself or for two streams together by knn_many."""
    from torquematch.stream.matcher import knn_many

    index, stream = sample_hdm05
    frames = np.concatenate([f for _, f, gap in stream for f in (f, gap)])
    runs = {}
    for warm in (False, True):
        model = prepare(index, MatcherConfig(search="exact", search_warm=warm))
        assert hasattr(model.search, "knn_warm") == warm
        alone = StreamMatcher(model, stream="s")
        pair = [StreamMatcher(model, stream="s"), StreamMatcher(model, stream="t")]
        out_alone, out_pair = [], []
        for i, x in enumerate(frames):
            out_alone += alone.push(i, i / 30.0, x)
            xs = [x, frames[-1 - i]]  # the second stream plays the frames backwards
            for m, y, nb in zip(pair, xs, knn_many(pair, xs)):
                got = m.push(i, i / 30.0, y, neighbours=nb)
                if m is pair[0]:
                    out_pair += got
        runs[warm] = (out_alone + alone.end(), out_pair + pair[0].end())
        assert runs[warm][0] == runs[warm][1]
        assert (alone.prev_neighbours is not None) == warm
    assert runs[True] == runs[False] and any(r["type"] == "match" for r in runs[True][0])


def test_cover_search_certified_reports_equal_exact_and_short_rows_are_dropped(sample_hdm05):
    """The certified two-level search finds the exact neighbours, so the reports equal the exact
    kd-tree's; a bounded one returns short rows padded with -1 (frames far from every pose),
    which push and knn_many drop instead of indexing pose -1."""
    from torquematch.index import neighbours
    from torquematch.stream.matcher import knn_many

    index, stream = sample_hdm05
    frames = np.concatenate([f for _, f, gap in stream for f in (f, gap)])

    def run(model):
        m, pair = StreamMatcher(model, stream="s"), [StreamMatcher(model, stream="t")]
        out, out_pair = [], []
        for i, x in enumerate(frames):
            out += m.push(i, i / 30.0, x)
            out_pair += pair[0].push(i, i / 30.0, x, neighbours=knn_many(pair, [x])[0])
        return out + m.end(), out_pair + pair[0].end()

    exact = run(prepare(index, MatcherConfig(search="exact")))
    sure = neighbours.build(index.scaled, "cover", certify=True)
    assert run(prepare(index, MatcherConfig(search="cover"), search=sure)) == exact
    assert any(r["type"] == "match" for r in exact[0])
    q = index.scale_features(frames)
    d16 = neighbours.build(index.scaled, "exact").query(q, 16)[0][:, -1]
    tight = neighbours.build(index.scaled, "cover", bound=float(np.median(d16)))  # half the frames come up short
    _, nb = tight.query(q, 16)
    assert (nb == -1).any() and (nb >= 0).any()  # some rows short, some not
    alone, paired = run(prepare(index, MatcherConfig(search="cover"), search=tight))
    assert alone == paired


def test_recognizer_suppresses_rivals_and_votes():
    from torquematch.stream.matcher import Recognizer, _Report

    def reports():
        return [
            _Report(0.50, 10, 40, 0, 15.0, "x", 1),
            _Report(0.55, 12, 42, 1, 16.0, "y", 2),
            _Report(0.56, 8, 38, 2, 17.0, "y", 3),
            _Report(0.70, 60, 80, 3, 14.0, "x", 4),
        ]

    for k, want in ((1, "x"), (2, "y")):
        rec = Recognizer(hold=5, max_hold=20, overlap_fraction=0.5, vote_k=k, pad=1.0)
        for r in reports():
            rec.add(r)
        assert rec.poll(41) == []  # the best ends at 40: still held
        out = rec.poll(47)  # the 10..42 group is final; 60..80 is not yet
        assert [r.label for r in out] == [want]
        rec.add(_Report(0.1, 20, 45, 5, 1.0, "z", 6))  # late rival of a final event: dropped
        out = rec.poll(200)
        assert [(r.t0, r.t1) for r in out] == [(60, 80)]
    rec = Recognizer(hold=5, max_hold=20, overlap_fraction=0.5)
    rec.add(_Report(0.5, 10, 40, 0, 15.0, "x", 1))
    pending = _Report(0.3, 30, 50, 1, 6.0, "y", 2)  # a pending SPRING candidate that could still beat it

    def threat(r):
        return pending.norm < r.norm and pending.t0 <= r.t1

    assert rec.poll(50, threat=threat) == [] and len(rec.poll(61, threat=threat)) == 1  # max_hold reached


def test_final_reports_carry_their_runner_up_and_the_class_margin_rejects_close_calls():
    from torquematch.stream.matcher import Recognizer, _Report

    def run(margin, reports):
        rec = Recognizer(hold=0, max_hold=0, overlap_fraction=0.5, pad=1.0, margin=margin)
        for r in reports:
            rec.add(r)
        return rec.poll(100)

    close = [_Report(0.50, 10, 40, 0, 15.0, "x", 1), _Report(0.52, 11, 41, 1, 15.0, "x", 2),
             _Report(0.60, 12, 42, 2, 16.0, "y", 3)]  # fmt: skip
    (r,) = run(None, close)
    assert (r.label, r.runner_up, r.runner_up_label, r.support) == ("x", 0.60, "y", 2)
    assert run(0.9, close) and not run(0.8, close)  # 0.50 vs 0.8 * 0.60 = 0.48: too close to call
    # no rival of another class: nothing to be ambiguous with, the threshold alone decides
    (r,) = run(None, [_Report(0.9, 10, 40, 0, 15.0, "x", 1)])
    assert r.runner_up == float("inf") and r.runner_up_label is None and r.support == 1
    assert run(0.5, [_Report(0.9, 10, 40, 0, 15.0, "x", 1)])
    # a rejected winner still suppresses its rivals: no second-best label in its place
    assert run(0.8, close) == [] and run(0.8, close[2:]) != []


def test_min_agreement_drops_final_matches_whose_frames_do_not_look_like_their_class():
    from torquematch.stream.matcher import Recognizer, _Report

    def run(min_agreement, agreement):
        rec = Recognizer(hold=0, max_hold=0, overlap_fraction=0.5, min_agreement=min_agreement, agreement=agreement)
        rec.add(_Report(0.5, 10, 40, 0, 15.0, "x", 1))
        rec.add(_Report(0.6, 12, 42, 1, 16.0, "y", 2))  # a rival: suppressed by the winner either way
        return rec.poll(100)

    (r,) = run(0.5, lambda r: 0.7)
    assert (r.label, r.agreement) == ("x", 0.7)
    assert run(0.8, lambda r: 0.7) == []  # rejected, and its rival stays suppressed
    assert run(0.8, lambda r: None)  # cannot check (segment left the history): kept
    (r,) = run(None, lambda r: 0.1)
    assert r.agreement is None  # off: not even computed


def test_min_agreement_keeps_clean_copies_and_carries_the_agreement(synth):
    index, protos, rng = synth
    frames, truth = _stream(protos, np.random.default_rng(11), n_clips=6)
    base = StreamMatcher(index, MatcherConfig(min_agreement=None))
    m = StreamMatcher(index, MatcherConfig(min_agreement=0.5))
    ev0 = sum(_run(base, frames)[::2], [])
    ev = sum(_run(m, frames)[::2], [])
    assert all(e["agreement"] is None for e in ev0)
    assert ev and all(e["agreement"] >= 0.5 for e in ev)
    _check_recognized(ev, truth)  # warped copies of indexed motions: their frames' neighbours agree


def test_best_candidates_carry_their_agreement_and_a_disagreeing_best_is_unknown(synth):
    from torquematch.stream.matcher import open_set_state

    index, protos, _ = synth
    m = StreamMatcher(index, MatcherConfig(report_every=1, top_n=3, min_agreement=0.5))
    seen = []
    for i, x in enumerate(protos[1]):
        for r in m.push(i, i / RATE, x):
            if r["type"] == "best" and r["candidates"]:
                assert all(0.0 <= c["agreement"] <= 1.0 for c in r["candidates"])
                seen.append(r)
    assert seen and seen[-1]["candidates"][0]["label"] == "L1" and seen[-1]["candidates"][0]["agreement"] > 0.5
    close = [{"distance": 0.5, "label": "x", "agreement": 0.3}]
    assert open_set_state(close, 1.0) == "known" and open_set_state(close, 1.0, min_agreement=0.5) == "unknown"
    assert open_set_state([{"distance": 0.5, "label": "x"}], 1.0, min_agreement=0.5) == "known"  # not checked


def test_unlabelled_index_falls_back_to_the_still_level():
    index, protos, rng = _synthetic(seed=5, n_labels=3, per_label=2)
    for mo in index.motions:
        mo["label"] = None
    m = StreamMatcher(index, MatcherConfig())
    assert m.calibration.mode.startswith("still") and m.threshold == pytest.approx(1.1)
    frames, truth = _stream(protos, rng, n_clips=3)
    events, _, tail = _run(m, frames)
    ev = events + tail
    assert all(e["label"] is None for e in ev)
    for s0, s1, _ in truth:  # still finds every copy, labels unknown
        assert any(_overlap(e, s0, s1) >= 0.5 * (s1 - s0 + 1) for e in ev)


def test_model_settings_defaults_agree():
    """build stores the calibration of ModelSettings(); the matcher's
    defaults must select exactly that record."""
    from torquematch.index.matching import ModelSettings

    assert MatcherConfig().model_settings() == ModelSettings()


def test_final_matches_are_disjoint_even_when_actions_share_frames():
    """Two actions whose patterns share a stretch (the end of one is the start
    of the other) overlap by less than ``overlap_fraction``: they are not
    rivals, both are final, and docs/matching.md promises disjoint events."""
    rng = np.random.default_rng(5)
    a, shared, b = (np.cumsum(rng.normal(size=(n, DIM)), axis=0) for n in (40, 12, 40))
    shared = shared - shared[0] + a[-1]
    b = b - b[0] + shared[-1]
    pat_a, pat_b = np.concatenate([a, shared]), np.concatenate([shared, b])
    feats = [pat_a + rng.normal(scale=0.1, size=pat_a.shape), pat_b + rng.normal(scale=0.1, size=pat_b.shape)]
    motions = [
        dict(name=f"m{k}", label=f"L{k}", actor="a", source=f"m{k}.amc", n_frames=len(f), rate_hz=RATE)
        for k, f in enumerate(feats)
    ]
    index = TorqueIndex.from_features(feats, motions, {"feature_set": "T10", "rate_hz": RATE}, scaling="zscore")
    gap = np.full((20, DIM), 50.0) + rng.normal(scale=0.1, size=(20, DIM))
    frames = np.concatenate([gap, a, shared, b, gap])
    m = StreamMatcher(index, MatcherConfig(threshold=0.5, normalize="length", all_patterns=True))
    events, _, tail = _run(m, frames)
    spans = sorted((e["start_frame"], e["end_frame"], e["label"]) for e in events + tail)
    assert {s[2] for s in spans} == {"L0", "L1"}  # both actions found
    for (_a0, a1, _), (b0, _b1, _) in zip(spans, spans[1:]):
        assert a1 < b0, f"final matches overlap: {spans}"


@pytest.mark.parametrize("every", [1, 4])
def test_new_candidates_are_caught_up_on_the_history(synth, every):
    """With ``catchup_factor`` > 0 (the default 0 replays only the frames a
    candidate waited) a candidate admitted at tick t carries SPRING paths that
    start before t (its catch-up replayed the history). Until issue 9's second
    pass the catch-up bank was empty (``bank or self.bank`` with a falsy empty
    bank), so every new candidate started at the current tick."""
    index, protos, _ = synth
    frames, truth = _stream(protos, np.random.default_rng(21), n_clips=4, gap=30)
    cfg = MatcherConfig(catchup_every=every, catchup_factor=2.0, report_every=1)
    m = StreamMatcher(index, cfg)
    early = 0
    events = []
    for i, x in enumerate(frames):
        before = set(m.bank.keys)
        events += [r for r in m.push(i, i / RATE, x) if r["type"] == "match"]
        for p in set(m.bank.keys) - before:
            _, start, _ = m.bank.column(p)
            early += int(start.min() < i)
    events += m.end()
    assert m.n_catchup > 0 and m.n_catchup_cells > 0
    assert early > 0
    # the work is bounded by the settings: at most one replay of catchup_frames per catchup_every frames
    assert m.n_catchup_steps <= cfg.catchup_frames * (len(frames) // every + 1)
    _check_recognized(events, truth)


def test_catchup_settings_are_checked():
    with pytest.raises(MatcherError, match="catchup_from"):
        MatcherConfig(catchup_from="start")
    with pytest.raises(MatcherError, match="catchup_every"):
        MatcherConfig(catchup_every=0)


def test_each_new_candidate_replays_only_its_own_catch_up(sample_hdm05, sample_dir):
    """New candidates caught up together each replay ``catchup_factor`` times
    the cells before their own kNN hit (plus the frames they waited), not the
    longest replay of their group: one hit late in its pattern must not lend
    its history to one hit at its start. Each new candidate's SPRING state is
    the one of its pattern run alone over its own replay (real HDM05 sample
    features)."""
    from torquematch.index.features import FeatureConfig, batch_features
    from torquematch.index.io import load_motion
    from torquematch.index.spring import SpringBank

    index, _ = sample_hdm05
    clips = sorted((sample_dir / "hdm05").glob("HDM_dg_*.amc"))
    frames = np.concatenate([batch_features(load_motion(p), FeatureConfig(feature_set="T30")) for p in clips])
    scaled = index.scale_features(frames).astype(np.float64)
    cfg = MatcherConfig(catchup_every=4, catchup_factor=2.0)
    m = StreamMatcher(index, cfg)
    checked, lengths = 0, set()
    for tick, x in enumerate(frames):
        waiting, before = dict(m._waiting), set(m.bank.keys)
        m.push(tick, tick / 30.0, x)
        for p in set(m.bank.keys) - before:
            if p not in waiting:  # hit on this tick: caught up at once, nothing to compare
                continue
            t_hit, cell = waiting[p]
            n = min(int(np.ceil(cfg.catchup_factor * (cell + 1) + tick - t_hit)), cfg.catchup_frames, tick)
            alone = SpringBank(index.n_dims)
            m._add_live(p, alone)
            alone.run(scaled[tick - n : tick + 1], ts=range(tick - n, tick + 1))
            for got, want in zip(m.bank.column(p), alone.column(p)):
                np.testing.assert_allclose(got, want, err_msg=f"pattern {p}: not its own {n}-frame replay")
            checked += 1
            lengths.add(n)
    assert checked > 5 and len(lengths) > 1


def test_a_caught_up_candidate_reports_no_match_that_was_over_before_its_hit(sample_hdm05):
    """The catch-up lets a match start before the kNN first hit its pattern
    (the hit usually lands mid-action); it must not report an action that was
    over before that hit, found in the replayed history alone. Real features:
    actor dg's squat then its held last pose; a scripted kNN hits the squat
    patterns only 40 frames into the hold, at their last poses (the longest
    replay), and before that a jog pose."""
    index, stream = sample_hdm05
    ((f, gap),) = [(f, g) for cls, f, g in stream if cls == "squat1Reps"]
    frames = np.concatenate([f, np.repeat(gap[-1:], 80, axis=0)])
    t_hit = len(f) + 40
    base = StreamMatcher(index, MatcherConfig())
    pats = base.patterns
    first = np.asarray(index.motion_start)[pats.motion] + pats.offset
    labels = np.array([base.model.labels[i] for i in pats.motion])
    squat_last = (first + pats.length - 1)[labels == "squat1Reps"]
    jog = int(first[np.flatnonzero(labels == "jogLeftCircle4StepsRstart")[0]])

    class Scripted:
        tick = -1

        def knn(self, x, k):
            self.tick += 1
            nb = np.resize(squat_last, k) if self.tick >= t_hit else np.full(k, jog)
            return np.zeros((1, k)), nb[None, :]

    ends = {}
    for mode in ("all", "ongoing"):
        # the scripted kNN sees no squat before the hit: the agreement cue would drop the squat itself
        cfg = MatcherConfig(catchup_reports=mode, catchup_factor=2.0, catchup_frames=0, min_agreement=None)
        model = prepare(index, cfg, search=Scripted())
        events, _, tail = _run(StreamMatcher(model), frames)
        ends[mode] = [e["end_frame"] for e in events + tail if e["label"] == "squat1Reps"]
    assert any(e < t_hit for e in ends["all"])  # the replay alone finds the squat that ended before the hit
    assert all(e >= t_hit for e in ends["ongoing"])


def _hits_reference(m: StreamMatcher, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``StreamMatcher._hits`` as it was written with np.unique and np.isin."""
    cap = m.config.knn_motions
    if cap:
        motion = m.index.pose_motion[idx]
        _, first = np.unique(motion, return_index=True)
        idx = idx[np.isin(motion, motion[np.sort(first)][:cap])]
    table = m.patterns.pose_patterns[idx]
    hits, pose = table.ravel(), np.repeat(idx, table.shape[1])
    hits, pose = hits[hits >= 0], pose[hits >= 0]
    _, first = np.unique(hits, return_index=True)
    first = np.sort(first)
    return hits[first], pose[first] - m._first_pose[hits[first]]


def test_hits_ignore_the_padding_of_a_short_neighbour_row(synth):
    """-1 (a faiss row with fewer than k neighbours) is no pose: it must not
    hit the patterns of the index's last pose, as numpy's index -1 would."""
    index = synth[0]
    m = StreamMatcher(index, MatcherConfig())
    last = index.scaled.shape[0] - 1
    padded = m._hits(None, np.array([0, 1, -1, -1]))
    np.testing.assert_array_equal(padded[0], m._hits(None, np.array([0, 1]))[0])
    np.testing.assert_array_equal(padded[1], m._hits(None, np.array([0, 1]))[1])
    assert m._hits(None, np.array([-1, -1]))[0].size == 0
    assert m._hits(None, np.array([last]))[0].size > 0  # the last pose itself does hit


@pytest.mark.parametrize("cap", [0, 1, 3, 8])
def test_hits_equal_the_unique_based_reference(synth, cap):
    """The dict-based first-occurrence logic of ``_hits`` picks the same
    patterns, in the same order, with the same cells as np.unique did."""
    index = synth[0]
    m = StreamMatcher(index, MatcherConfig(knn_motions=cap))
    rng = np.random.default_rng(cap)
    n = index.scaled.shape[0]
    seen = 0
    for k in (1, 4, 16, 40):
        for _ in range(50):
            idx = rng.integers(0, n, size=k)
            got, want = m._hits(None, idx), _hits_reference(m, idx)
            assert got[0].dtype == want[0].dtype and got[1].dtype == want[1].dtype
            np.testing.assert_array_equal(got[0], want[0])
            np.testing.assert_array_equal(got[1], want[1])
            seen += got[0].size
    assert seen > 0


@pytest.mark.parametrize("cap,per", [(0, 0), (0, 2), (3, 0), (8, 1), (8, 6)])
def test_compiled_gating_equals_the_python_one(sample_with_copies, cap, per):
    """``_hits`` and ``_count`` compiled (spring_kernel's knn_hits, count_motions) and in Python: the
    same patterns, order, cells and copy-group counts, with candidates live in some groups, -1 and N padding."""
    pytest.importorskip("numba", reason="numba not installed (pip install torquematch[fast])")
    if spring_kernel.load() is None:
        pytest.skip(f"the compiled kernel did not load: {spring_kernel.status()['error']}")
    m = StreamMatcher(sample_with_copies[0], MatcherConfig(knn_motions=cap, copies_per_group=per))
    rng = np.random.default_rng(10 * cap + per)
    n, n_pat = m.index.n_poses, len(m.patterns)
    seen = full = 0
    for trial in range(200):
        keys = rng.integers(0, n_pat, size=int(rng.integers(0, 12))).tolist()
        # -1 padding, and N (a search's "no pose") in some rows: neither is a pose on both paths
        idx = rng.integers(-1 if trial % 3 == 0 else 0, n + (trial % 5 == 0), size=int(rng.choice([1, 4, 16, 40])))
        out = {}
        for mode in ("numpy", "numba"):
            old = spring_kernel.set_mode(mode)
            try:
                m._motion_n[:] = 0
                m._group_n[:] = 0
                m._count(keys, 1)  # some motions are candidates: their groups fill up
                m._count(keys[: len(keys) // 2], -1)
                out[mode] = (*m._hits(None, idx), m._motion_n.copy(), m._group_n.copy())
            finally:
                spring_kernel.set_mode(old)
        for got, want in zip(out["numba"], out["numpy"]):
            assert got.dtype == want.dtype == np.int64
            np.testing.assert_array_equal(got, want)
        seen += out["numpy"][0].size
        full += bool(per) and bool((out["numpy"][3] >= per).any())  # a full group: its new motions skipped
    assert seen > 0 and (full > 10 or not 0 < per < 5)  # a group holds 5 motions: 6 never fills


@pytest.mark.parametrize("warp", [0.0, -1.0])
def test_a_non_positive_max_warp_is_refused(warp):
    """The numpy and compiled best_positions would read it differently: refused up front."""
    with pytest.raises(MatcherError, match="max_warp must be > 0"):
        MatcherConfig(max_warp=warp)


def test_copy_groups_join_an_original_and_its_same_label_copies():
    from torquematch.stream.matcher import copy_groups

    motions = [
        {"source": "/a.amc", "label": "kickL"},
        {"source": "/a.amc", "copy_of": "/a.amc", "label": "kickL", "augment": "warp0.90"},
        {"source": "/a.amc", "copy_of": "/a.amc", "label": "kickR", "augment": "mirror"},  # a right kick now
        {"source": "/b.amc", "label": "kickL"},
        {"name": "no origin"},
        {"name": "no origin either"},
    ]
    g = copy_groups(motions).tolist()
    assert g[0] == g[1] and len({g[0], g[2], g[3], g[4], g[5]}) == 5
    with pytest.raises(MatcherError, match="copies_per_group"):
        MatcherConfig(copies_per_group=-1)


@pytest.fixture(scope="module")
def sample_with_copies(sample_dir):
    """The sample's bd+bk T30 index with 4 time-warped copies of each clip (marked ``copy_of`` as
    ``index.augment`` marks them, 5 motions per copy group), and actor dg's clips as one stream."""
    from torquematch.index.features import FeatureConfig, batch_features
    from torquematch.index.io import load_motion

    base = sample_t30_index(sample_dir)
    feats, motions = [], []
    for i, m in enumerate(base.motions):
        f = base.motion_features(i, scaled=False)
        for w in (None, 0.85, 0.93, 1.08, 1.18):
            feats.append(f if w is None else time_warp(f, w))
            motions.append({**m, "copy_of": None if w is None else m["source"], "augment": w and f"warp{w}"})
    index = TorqueIndex.from_features(feats, motions, base.config)
    clips = sorted((sample_dir / "hdm05").glob("HDM_dg_*.amc"))
    frames = np.concatenate([batch_features(load_motion(p), FeatureConfig(feature_set="T30")) for p in clips])
    return index, frames


def test_candidate_work_per_frame_stays_within_the_settings_on_a_real_stream(sample_with_copies):
    """Real HDM05 features into an index of originals and their warped copies, tight settings: on every
    frame the live patterns stay within ``max_candidates``, the candidate motions of one copy group within
    ``copies_per_group``, and a catch-up replays at most ``catchup_cells`` pattern cells (at least one
    pattern) over at most ``catchup_frames`` frames; candidates left over by the cell budget are caught
    up on a later frame, not dropped."""
    index, frames = sample_with_copies
    cfg = MatcherConfig(max_candidates=24, copies_per_group=2, catchup_cells=120, catchup_frames=30, knn_motions=8)
    m = StreamMatcher(index, cfg)
    group = m.model.copy_group
    longest = int(m.patterns.length.max())
    carried = replays = 0
    for t, x in enumerate(frames):
        waiting_before = set(m._waiting)
        cells0, steps0 = m.n_catchup_cells, m.n_catchup_steps
        m.push(t, t / 30.0, x)
        keys = np.asarray(m.bank.keys, dtype=np.int64)
        assert len(keys) <= cfg.max_candidates
        cand = np.concatenate([keys, np.fromiter(m._waiting, dtype=np.int64)])
        motions = np.unique(m.patterns.motion[cand])
        assert np.bincount(group[motions]).max(initial=0) <= cfg.copies_per_group, f"frame {t}"
        steps = m.n_catchup_steps - steps0
        assert steps <= cfg.catchup_frames
        assert m.n_catchup_cells - cells0 <= steps * max(cfg.catchup_cells, longest)
        replays += steps > 0
        # left waiting by the budget, caught up now without having been hit on this frame
        carried += len({p for p in waiting_before if p in set(keys.tolist()) and m._last_hit[p] < t})
    assert replays > 10 and carried > 0
    # the counts behind the bound are the bank's and the waiting list's
    live = np.zeros(index.n_motions, dtype=int)
    np.add.at(live, m.patterns.motion[cand], 1)
    np.testing.assert_array_equal(live, m._motion_n)


def test_making_room_evicts_the_worst_scoring_candidates_and_keeps_the_best(sample_with_copies):
    """When the bank is full, the candidates dropped for new ones are the non-pending ones with the worst
    current mean path cost: the best-scoring candidate stays."""
    index, frames = sample_with_copies
    cfg = MatcherConfig(max_candidates=0, copies_per_group=0, knn_motions=0, candidate_lifetime=10**6)  # none stale
    m = StreamMatcher(index, cfg)
    for t, x in enumerate(frames[:200]):
        m.push(t, t / 30.0, x)
    m._tick += 1  # nobody was hit on this tick: every non-pending candidate may make room
    keys = np.asarray(m.bank.keys, dtype=np.int64)
    _, score, _ = m.bank.best_positions(m.config.best_min_path)
    score = score / m._scale[keys]
    free = ~m.bank.pending_mask()
    assert len(keys) > 10 and free.sum() > 5
    best = int(keys[np.nanargmin(np.where(np.isfinite(score), score, np.inf))])
    n = int(free.sum()) - 1
    m._make_room(n)
    left = set(m.bank.keys)
    assert best in left
    dropped = [int(k) for k in keys if int(k) not in left]
    assert len(dropped) == n
    kept_free = [s for k, s, f in zip(keys.tolist(), score, free) if f and k in left]
    assert all(score[keys.tolist().index(k)] >= max(kept_free) for k in dropped if np.isfinite(max(kept_free)))


def test_cover_search_serves_only_a_redundant_index(sample_hdm05, sample_with_copies):
    """The cover kNN is used where its representatives are at least ``search_cover_min_ratio``
    times fewer than the poses (an index with warped copies of every clip); on an index of
    originals only (the sample's, about 1.2 poses per representative) the eps kd-tree serves."""
    from torquematch.index import neighbours

    for index, want_cover in ((sample_hdm05[0], False), (sample_with_copies[0], True)):
        index.search_cover = None  # computed by prepare, as for an index file without one
        model = prepare(index, MatcherConfig())
        ratio = index.n_poses / len(index.search_cover[0])
        assert (ratio >= 2.0) == want_cover, ratio
        assert isinstance(model.search, neighbours.CoverSearcher) == want_cover
        assert isinstance(prepare(index, MatcherConfig(search_cover_min_ratio=0)).search, neighbours.CoverSearcher)
    with pytest.raises(MatcherError, match="search_cover_min_ratio"):
        MatcherConfig(search_cover_min_ratio=-1)
