"""Resampling by capture timestamps: 120 and 60 Hz inputs, jitter, drops."""

from __future__ import annotations

import numpy as np
import pytest

from torquematch.index.bvh import read_bvh
from torquematch.stream.window import Resampler, StreamWindow, advance_windows


@pytest.fixture(scope="module")
def clip(sample_dir):
    return read_bvh(sample_dir / "cmu" / "02_01.bvh")  # walk, 120 Hz


def _run(resampler: Resampler, times: np.ndarray, rot: np.ndarray, pos: np.ndarray):
    out = []
    for t, r, p in zip(times, rot, pos):
        out.extend(resampler.push(float(t), r, p))
    return out


def _same_rot(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(1.0 - np.abs(np.sum(a * b, axis=-1))))


def test_exact_120hz_timestamps_give_the_decimated_frames(clip):
    n = 241
    times = np.arange(n) / 120.0 + 3.0  # offset start: t0 is the first timestamp
    out = _run(Resampler(30.0), times, clip.local_rotations[:n], clip.local_positions_m[:n])
    assert [k for k, *_ in out] == list(range(61))
    for k, t, r, p in out:
        assert abs(t - (3.0 + k / 30.0)) < 1e-12
        assert np.array_equal(r, clip.local_rotations[4 * k]) and np.array_equal(p, clip.local_positions_m[4 * k])


def test_60hz_with_jitter_and_a_dropped_frame_interpolates_by_time(clip):
    rng = np.random.default_rng(0)
    idx = np.arange(0, 320, 2)  # 60 Hz
    idx = np.delete(idx, [40, 41, 42])  # three dropped inputs
    true_t = idx / 120.0
    times = true_t + rng.uniform(-0.002, 0.002, size=len(idx))  # +-2 ms clock jitter
    times[0] = 0.0
    out = _run(Resampler(30.0), times, clip.local_rotations[idx], clip.local_positions_m[idx])
    ks = [k for k, *_ in out]
    assert ks == list(range(len(ks))) and len(ks) == int(times[-1] * 30) + 1
    # each output is the slerp / lerp, by time, of the two inputs around it (scipy as the oracle)
    from scipy.spatial.transform import Rotation, Slerp

    rots, poss = clip.local_rotations[idx], clip.local_positions_m[idx]
    for _k, t, r, p in out:
        b = int(np.searchsorted(times, t - 1e-6))
        if abs(times[b] - t) <= 1e-6:
            assert np.array_equal(r, rots[b])
            continue
        a = b - 1
        u = (t - times[a]) / (times[b] - times[a])
        assert np.allclose(p, poss[a] + u * (poss[b] - poss[a]), atol=1e-12)
        for j in range(0, clip.skeleton.n_joints, 5):
            ref = Slerp([0.0, 1.0], Rotation.from_quat([rots[a, j], rots[b, j]]))([u]).as_quat()[0]
            assert abs(abs(np.dot(ref, r[j])) - 1.0) < 1e-9
    # and near the truth away from the gap: jitter costs little
    gap = (times[39] - 0.01, times[40] + 0.01)
    errs = [
        np.max(np.abs(p[0] - clip.local_positions_m[min(int(round(t * 120)), clip.n_frames - 1), 0]))
        for k, t, r, p in out
        if not gap[0] < t < gap[1]
    ]
    assert max(errs) < 0.01  # root within 1 cm at +-2 ms jitter


def test_output_waits_for_a_later_input():
    q = np.array([[0.0, 0.0, 0.0, 1.0]])
    r = Resampler(30.0)
    assert [k for k, *_ in r.push(0.0, q, np.zeros((1, 3)))] == [0]
    assert r.push(0.02, q, np.zeros((1, 3))) == []  # 1/30 s not reached yet
    out = r.push(0.05, q, np.ones((1, 3)))
    assert [k for k, *_ in out] == [1]
    assert np.allclose(out[0][3], (1 / 30 - 0.02) / 0.03)  # linear in time between 0.02 and 0.05
    with pytest.raises(ValueError):
        r.push(0.05, q, np.zeros((1, 3)))


def test_resampled_midpoint_halves_the_angle():
    q0 = np.array([[0.0, 0.0, 0.0, 1.0]])
    q1 = np.array([[0.0, np.sin(0.5), 0.0, np.cos(0.5)]])
    r = Resampler(30.0)
    assert len(r.push(0.0, q0, np.zeros((1, 3)))) == 1
    out = r.push(2.0 / 30.0, -q1, np.ones((1, 3)))  # sign flip must not matter: -q1 is q1's rotation
    assert [k for k, *_ in out] == [1, 2]
    _, t_mid, mid, pos_mid = out[0]
    assert t_mid == 1.0 / 30.0
    assert np.allclose(np.abs(mid[0]), [0, np.sin(0.25), 0, np.cos(0.25)], atol=1e-12)
    assert np.allclose(pos_mid, 0.5)


class _CountingFeatures:
    """Stand-in with IncrementalFeatures' interface: lag of 2 frames, feature = root position."""

    lag_frames = 2

    def __init__(self, skeleton, config, up_axis="y", landmark_map=None):
        self.frames = []

    def push(self, rot, pos):
        self.frames.append(pos[0].copy())
        i = len(self.frames) - 1 - self.lag_frames
        return [(i, self.frames[i])] if i >= 0 else []

    def flush(self):
        n = len(self.frames)
        return [(i, self.frames[i]) for i in range(max(n - self.lag_frames, 0), n)]


class _Config:
    rate_hz = 30.0


def test_stream_window_times_and_flush(clip):
    w = StreamWindow(clip.skeleton, _Config(), features_factory=_CountingFeatures)
    got = []
    for f in range(0, 121):
        got.extend(w.push(10.0 + f / 120.0, clip.local_rotations[f], clip.local_positions_m[f]))
    got.extend(w.flush())
    assert [i for i, *_ in got] == list(range(31))
    for i, t, feat in got:
        assert abs(t - (10.0 + i / 30.0)) < 1e-12
        assert np.array_equal(feat, clip.local_positions_m[4 * i, 0])


def test_checked_frames_give_the_same_features_and_unchecked_bad_ones_are_refused(clip):
    """``stage(..., checked=True)`` (the daemon's parsed frames) skips the second validation: the same
    features bit for bit; without it a non-finite frame is still refused with a FeatureError."""
    from torquematch.index.errors import FeatureError
    from torquematch.index.features import FeatureConfig

    a, b = StreamWindow(clip.skeleton, FeatureConfig()), StreamWindow(clip.skeleton, FeatureConfig())
    got_a, got_b = [], []
    for f in range(0, 200):
        t, rot, pos = 1.0 + f / 120.0, clip.local_rotations[f], clip.local_positions_m[f]
        a.stage(t, rot, pos)
        b.stage(t, rot, pos, checked=True)
        if f % 16 == 15:
            got_a += advance_windows([a])[0]
            got_b += advance_windows([b])[0]
    got_a += a.flush()
    got_b += b.flush()
    assert len(got_a) == len(got_b) > 40
    assert all(i == j and s == t and np.array_equal(x, y) for (i, s, x), (j, t, y) in zip(got_a, got_b))
    bad = clip.local_rotations[200].copy()
    bad[3, 0] = np.nan
    with pytest.raises(FeatureError, match="non-finite"):
        a.features.stage(bad, clip.local_positions_m[200])
