"""The streaming matcher on real clips with the compiled SPRING kernel (extra
``fast``) and with numpy: every match and best report, and the live bank's
d / s / path-length state along the way, are identical."""

from __future__ import annotations

import numpy as np
import pytest

from tests.stream.helpers import sample_t30_index
from torquematch.index import spring_kernel
from torquematch.index.features import FeatureConfig, batch_features
from torquematch.index.io import load_motion
from torquematch.index.spring import SpringBank
from torquematch.index.store import TorqueIndex
from torquematch.stream.matcher import MatcherConfig, StreamMatcher, prepare


@pytest.fixture(scope="module")
def compiled():
    pytest.importorskip("numba", reason="numba not installed (pip install torquematch[fast])")
    if spring_kernel.load() is None:
        pytest.skip(f"the compiled kernel did not load: {spring_kernel.status()['error']}")


def _stream(paths) -> np.ndarray:
    cfg = FeatureConfig(feature_set="T30")
    return np.concatenate([batch_features(load_motion(p), cfg) for p in paths])


def _run(model, frames: np.ndarray, mode: str) -> tuple[list, list, dict]:
    """All reports of one stream and the bank's state every 40 frames, under kernel ``mode``."""
    old = spring_kernel.set_mode(mode)
    try:
        m = StreamMatcher(model, stream="s")
        out, states = [], []
        for i, x in enumerate(frames):
            out += m.push(i, i / 30.0, x)
            if i % 40 == 0:
                states.append((m.bank.keys, *m.bank.cell_state(), *m.bank.end_state()))
        out += m.end()
        counts = {"catchup": m.n_catchup, "cells": m.n_catchup_cells}
    finally:
        spring_kernel.set_mode(old)
    return out, states, counts


def _check_same(model, frames: np.ndarray) -> list:
    ref, ref_states, ref_counts = _run(model, frames, "numpy")
    out, states, counts = _run(model, frames, "numba")
    assert counts == ref_counts and ref_counts["catchup"] > 0
    assert out == ref  # match and best reports, floats exactly equal
    assert len(states) == len(ref_states)
    for a, b in zip(ref_states, states):
        assert a[0] == b[0]
        for x, y in zip(a[1:], b[1:]):
            assert np.array_equal(x, y)
    return ref


def test_sample_clips_report_the_same_with_both_kernels(compiled, sample_dir):
    model = prepare(sample_t30_index(sample_dir), MatcherConfig())
    frames = _stream(sorted((sample_dir / "hdm05").glob("HDM_dg_*.amc")))
    ref = _check_same(model, frames)
    assert sum(r["type"] == "match" for r in ref) >= 4 and sum(r["type"] == "best" for r in ref) > 50


@pytest.mark.shared
@pytest.mark.slow
def test_shared_clips_report_the_same_with_both_kernels(compiled, shared_data):
    """A larger real index (every 3rd HDM05 clip of actors bd and bk), a tight
    candidate cap (candidates make room for new ones, dead cells pile up), and
    ten clips of actor dg streamed back to back."""
    cfg = FeatureConfig(feature_set="T30")
    files = sorted((shared_data / "hdm05").glob("HDM_b[dk]_*.amc"))[::3]
    feats, motions = [], []
    for p in files:
        mo = load_motion(p)
        feats.append(batch_features(mo, cfg))
        meta = mo.metadata
        motions.append(dict(name=p.stem, label=meta["label"], actor=meta["actor"], source=str(p),
                            n_frames=len(feats[-1]), rate_hz=cfg.rate_hz))  # fmt: skip
    index = TorqueIndex.from_features(feats, motions, cfg)
    model = prepare(index, MatcherConfig(max_candidates=24, max_new=8))
    frames = _stream(sorted((shared_data / "hdm05").glob("HDM_dg_*.amc"))[::6][:10])
    ref = _check_same(model, frames)
    assert sum(r["type"] == "match" for r in ref) >= 3


@pytest.mark.parametrize("mode", ["numpy", "numba"])
def test_deferred_housekeeping_gives_the_same_reports(sample_dir, mode):
    """``defer_housekeeping``: the bank's dead cells stay until ``housekeeping`` (here every 8 frames, as
    after a batch), and every report is the one of the default matcher; the work was really deferred."""
    if mode == "numba":
        pytest.importorskip("numba", reason="numba not installed (pip install torquematch[fast])")
        if spring_kernel.load() is None:
            pytest.skip(f"the compiled kernel did not load: {spring_kernel.status()['error']}")
    model = prepare(sample_t30_index(sample_dir), MatcherConfig(max_candidates=12))
    frames = _stream(sorted((sample_dir / "hdm05").glob("HDM_dg_*.amc")))
    old = spring_kernel.set_mode(mode)
    try:
        ref, lazy = StreamMatcher(model, stream="a"), StreamMatcher(model, stream="b")
        lazy.defer_housekeeping = True
        assert lazy.defer_housekeeping and not ref.defer_housekeeping
        out_ref, out_lazy, held, done = [], [], 0, 0
        for i, x in enumerate(frames):
            out_ref += ref.push(i, i / 30.0, x)
            out_lazy += lazy.push(i, i / 30.0, x)
            held = max(held, lazy.bank._n_dead)
            if i % 8 == 7:
                done += lazy.housekeeping()
                assert not lazy.bank._wants_squeeze()
        out_ref += ref.end()
        out_lazy += lazy.end()
    finally:
        spring_kernel.set_mode(old)
    assert out_lazy == out_ref and sum(r["type"] == "match" for r in out_ref) >= 2
    assert done >= 1 and held >= SpringBank._SQUEEZE_MIN  # dead cells piled up and were dropped later
