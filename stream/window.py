"""Per-stream state: resampling to the index rate by capture timestamps, then
the incremental feature driver.

A stream's frames arrive at their own rate (120 Hz, 60 Hz, jittered, with
drops). The index was built at ``config.rate_hz``; output frame k sits at
``t0 + k / rate_hz`` (t0 = the first frame's timestamp) and is produced as
soon as an input at or after it exists, by slerp (rotations) and linear
interpolation (positions) between the two inputs around it. An output that
falls within ``SNAP_S`` of an input *is* that input, so when the input rate is
an integer multiple of the index rate and timestamps are exact, the outputs
are exactly the decimated frames, as offline.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ..index.errors import ResampleError
from ..index.kinematics import resample_times
from ..index.motion import Skeleton

SNAP_S = 1e-6  # timestamps this close to an output time count as exact (float32 clocks, k/120 rounding)
# |t| beyond this (317 years) loses the float64 resolution that k / rate_hz steps need: at 1e18 s,
# t0 + k / rate rounds back to t0 and the output loop never ends (one such frame hung the daemon)
MAX_ABS_TIME_S = 1e10
MAX_OUTPUTS_PER_INPUT = 1024  # resampled frames one input may produce (the daemon's gap restart keeps it ~30)


def _interpolate(
    t_a: float,
    rot_a: np.ndarray,
    pos_a: np.ndarray,
    t_b: float,
    rot_b: np.ndarray,
    pos_b: np.ndarray,
    t_out: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Poses at times t_out (K,) between input a and input b: (K, J, 4), (K, J, 3),
    by the offline resampler's arithmetic (index.kinematics), so both agree."""
    return resample_times(
        np.array([t_a, t_b]), np.stack([rot_a, rot_b]), np.stack([pos_a, pos_b]), np.asarray(t_out, dtype=np.float64)
    )


class Resampler:
    """Timestamped poses in -> poses at ``t0 + k / rate_hz`` out.

    ``push(t_s, rot (J, 4), pos (J, 3))`` returns a list of
    ``(k, t_out_s, rot (J, 4), pos (J, 3))``; timestamps must increase (the
    protocol layer rejects others). The work one input causes is bounded: a
    time beyond ``MAX_ABS_TIME_S`` or a step producing more than
    ``max_outputs`` frames raises ResampleError and changes nothing.
    """

    def __init__(self, rate_hz: float, max_outputs: int = MAX_OUTPUTS_PER_INPUT):
        if not rate_hz > 0:
            raise ValueError(f"rate must be positive, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.max_outputs = int(max_outputs)
        self.t0: float | None = None
        self.k = 0  # next output index
        self._prev: tuple[float, np.ndarray, np.ndarray] | None = None

    def out_time(self, k: int) -> float:
        return self.t0 + k / self.rate_hz

    def push(self, t_s: float, rot: np.ndarray, pos: np.ndarray) -> list[tuple[int, float, np.ndarray, np.ndarray]]:
        out: list[tuple[int, float, np.ndarray, np.ndarray]] = []
        if not abs(t_s) <= MAX_ABS_TIME_S:  # also NaN
            raise ResampleError(f"capture time {t_s!r} s is beyond +-{MAX_ABS_TIME_S:g} s (a nanosecond clock?)")
        prev = self._prev
        if prev is not None and t_s <= prev[0]:
            raise ValueError(f"timestamps must increase: {t_s} after {prev[0]}")
        t0 = t_s if self.t0 is None else self.t0
        if t0 + self.k / self.rate_hz > t_s + SNAP_S:  # no output due (3 inputs in 4 at 120 -> 30 Hz): done
            self._prev = (t_s, rot, pos)
            return out
        # outputs strictly before this input that are not snapped to it: interpolate
        ks = []
        while True:
            t_out = t0 + (self.k + len(ks)) / self.rate_hz
            if t_out > t_s + SNAP_S:
                break
            if len(ks) == self.max_outputs:
                raise ResampleError(
                    f"t {t_s!r} s is {t_s - prev[0]:.6g} s after the previous frame: more than "
                    f"{self.max_outputs} resampled frames at {self.rate_hz:g} Hz"
                )
            ks.append(t_out)
        self.t0 = t0
        if len(ks) == 1 and abs(ks[0] - t_s) <= SNAP_S:  # the usual output: this input itself (no numpy)
            out.append((self.k, ks[0], rot, pos))
            self.k += 1
        elif ks:
            times = np.array(ks)
            # (an output near the previous input was already emitted by the previous push)
            snap_now = np.abs(times - t_s) <= SNAP_S
            interp = ~snap_now
            if interp.any():
                rot_i, pos_i = _interpolate(prev[0], prev[1], prev[2], t_s, rot, pos, times[interp])
            n_i = 0
            for i, t_out in enumerate(ks):
                if snap_now[i]:
                    r, p = rot, pos
                else:
                    r, p = rot_i[n_i], pos_i[n_i]
                    n_i += 1
                out.append((self.k, t_out, r, p))
                self.k += 1
        self._prev = (t_s, rot, pos)
        return out


def _feature_class() -> Any:
    from ..index.features import IncrementalFeatures

    return IncrementalFeatures


class StreamWindow:
    """Resampler + ``index.features.IncrementalFeatures`` for one stream.

    ``push(t_s, local_rotations (J, 4), local_positions_m (J, 3))`` returns the
    feature frames that became ready: a list of ``(frame_index, t_s, features
    (D,))`` with ``frame_index`` counting resampled frames from 0 and ``t_s``
    the capture time of that frame. ``flush()`` returns the frames held back by
    the feature pipeline's lag (call it at the end of the stream).

    ``landmark_map``: a user landmark map (dict or file, see
    ``index.landmarks.map_landmarks``) for skeletons the built-in maps do not
    cover. Feet without toes get derived toe end sites
    (``index.landmarks.with_derived_toes``); frames are completed for them.
    Raises LandmarkError (a skeleton the landmarks cannot be mapped onto).
    """

    def __init__(
        self,
        skeleton: Skeleton,
        config: Any,
        up_axis: str = "y",
        landmark_map: Any = None,
        features_factory: Callable[..., Any] | None = None,
    ):
        from ..index.landmarks import derived_joint_frames, map_landmarks, with_derived_toes

        self.config = config
        self.resampler = Resampler(config.rate_hz)
        full = with_derived_toes(skeleton, landmark_map)
        self.skeleton = full
        lmap = map_landmarks(full, landmark_map)
        self.landmarks = lmap
        # derived toe end sites: identity rotation, rest offset (they only follow their foot)
        self._pad_rot, self._pad_pos = derived_joint_frames(skeleton, full) if full is not skeleton else (None, None)
        factory = features_factory or _feature_class()
        self.features = factory(full, config, up_axis=up_axis, landmark_map=lmap)
        self._batchable = hasattr(self.features, "stage")
        from ..index.features import IncrementalFeatures

        #: the feature pipeline drops non-finite feature frames itself (its stream's error), and takes
        #: frames the daemon checked without checking them again (``stage(..., checked=True)``)
        self.features_finite = isinstance(self.features, IncrementalFeatures)
        self._ready: list[tuple[int, np.ndarray]] = []  # computed at stage time (not batchable)
        self._input_t: dict[int, float] = {}  # resampled frame -> capture time of the input that produced it
        self.n_in = 0
        self.n_resampled = 0
        #: None (off), or a list the live physics feed drains (stream.physics_feed): one
        #: ``(frame indices (n,), index.features.Physics)`` per batch of frames completed
        self.physics_log: list | None = None
        #: None, or ``hook(rot (J, 4), pos (J, 3))`` called with every resampled frame (a second,
        #: lower-lag physics pipeline: stream.physics_feed, ``serve --physics-half-width``)
        self.resampled_hook: Callable[[np.ndarray, np.ndarray], None] | None = None

    @property
    def lag_frames(self) -> int:
        return int(getattr(self.features, "lag_frames", 0))

    def _times(self, items: list[tuple[int, np.ndarray]]) -> list[tuple[int, float, np.ndarray]]:
        return [(int(i), self.resampler.out_time(int(i)), np.asarray(f, dtype=np.float64)) for i, f in items]

    def push(
        self, t_s: float, local_rotations: np.ndarray, local_positions_m: np.ndarray
    ) -> list[tuple[int, float, np.ndarray]]:
        self.stage(t_s, local_rotations, local_positions_m)
        return advance_windows([self])[0]

    def stage(
        self, t_s: float, local_rotations: np.ndarray, local_positions_m: np.ndarray, checked: bool = False
    ) -> None:
        """``push`` without computing: the resampled frames wait for the next
        ``advance_windows`` (many streams' feature frames in one computation).
        Feature pipelines without ``stage`` (test stand-ins) compute here.
        ``checked``: the pose is float64 (J, 4), (J, 3), finite and within
        the protocol's limits (``stream.protocol``'s parsing did it), so the
        resampled frames made of it need no second check."""
        checked = checked and self.features_finite
        self.n_in += 1
        for k, _t, rot, pos in self.resampler.push(t_s, local_rotations, local_positions_m):
            self.n_resampled += 1
            if self._pad_rot is not None:
                rot, pos = np.concatenate([rot, self._pad_rot]), np.concatenate([pos, self._pad_pos])
            if self.resampled_hook is not None:
                self.resampled_hook(rot, pos)
            self._input_t[k] = t_s
            if len(self._input_t) > 1024:  # keep the recent half (a batch stages far fewer)
                self._input_t = {j: t for j, t in self._input_t.items() if j >= k - 512}
            if checked:
                self.features.stage(rot, pos, checked=True)
            elif self._batchable:
                self.features.stage(rot, pos)
            else:
                done = self.features.push(rot, pos)
                self._ready.extend(done)
                if done and self.physics_log is not None:
                    self.physics_log.append(self.features.last_physics)

    def completed_at(self, frame_index: int) -> float | None:
        """Capture time of the input frame whose arrival completed feature
        frame ``frame_index`` (the one that brought resampled frame
        ``max(frame_index + lag, 2 lag)``), None once forgotten or not yet seen."""
        return self._input_t.get(max(frame_index + self.lag_frames, 2 * self.lag_frames))

    def flush(self) -> list[tuple[int, float, np.ndarray]]:
        if self.resampler.t0 is None:
            return []
        out = advance_windows([self])[0]
        done = list(self.features.flush())
        if done and self.physics_log is not None:
            self.physics_log.append(self.features.last_physics)
        return out + self._times(done)


def advance_windows(
    windows: list[StreamWindow], on_error: Callable[[int, Exception], None] | None = None
) -> list[list[tuple[int, float, np.ndarray]]]:
    """The feature frames that the staged frames of many windows complete, per
    window: ``index.features.advance_features`` over all of them at once (one
    array computation), ``(frame_index, t_s, features (D,))`` as ``push``
    returns them; windows with a ``physics_log`` get the physics of those
    frames appended. ``on_error(i, exc)``: window i's frames failed (it gets
    []); without it the error is raised."""
    from ..index.features import advance_features

    out: list[list[tuple[int, float, np.ndarray]]] = []
    batch = [i for i, w in enumerate(windows) if w._batchable]
    computed = advance_features(
        [windows[i].features for i in batch],
        on_error=(None if on_error is None else (lambda j, exc: on_error(batch[j], exc))),
    )
    by_window = dict(zip(batch, computed))
    for i, w in enumerate(windows):
        items = by_window.get(i, [])
        if not w._batchable:
            items, w._ready = w._ready, []
        elif items and w.physics_log is not None:
            w.physics_log.append(w.features.last_physics)
        out.append(w._times(items))
    return out


# Plausible standing heights of a person (m): outside them the announced
# length unit is likely wrong (centimetres sent as inches: x 2.54).
PLAUSIBLE_HEIGHT_M = (0.5, 2.5)
_ANKLE_HEIGHT_FRACTION = 0.039  # of the standing height (Winter's anthropometry)


def standing_height_m(skeleton: Skeleton, landmark_map: Any) -> float:
    """The standing height (m) of ``skeleton`` from its rest bone lengths, in
    any rest pose: head (neck -> head top) + trunk (pelvis -> neck) + the
    mean leg (hip -> knee -> ankle), over 1 - the ankle height's share."""
    rest = np.zeros((skeleton.n_joints, 3))
    for j in range(1, skeleton.n_joints):
        rest[j] = rest[skeleton.parents[j]] + skeleton.offsets_m[j]
    x = dict(zip(landmark_map.names, landmark_map.positions(rest)))

    def d(a: str, b: str) -> float:
        return float(np.linalg.norm(x[a] - x[b]))

    leg = 0.5 * sum(d(s + "hip", s + "knee") + d(s + "knee", s + "ankle") for s in ("l_", "r_"))
    return (d("head_top", "neck") + d("neck", "pelvis") + leg) / (1.0 - _ANKLE_HEIGHT_FRACTION)
