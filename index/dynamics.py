"""Per-frame physics: filtered derivatives, floor and contacts, ground reaction,
recursive Newton-Euler.

Every function here is vectorized over frames and knows nothing about where
the frames come from: the batch driver calls them on a whole clip, the
incremental driver on its sliding window, so both give the same numbers.
The body parameters may be one ``BodyModel`` for all frames or one per frame
(``body.stack_bodies``: every array gains a leading n axis), so the windows of
many streams, each with its own body, are one array computation.

World frame: y up, metres, seconds; gravity ``(0, -9.81, 0)`` m/s^2.
Shapes: ``n`` frames, ``L`` landmarks (``body.LANDMARK_NAMES`` order), ``S`` = 16
segments, ``K`` = 15 joints, ``P`` contact points.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .body import (
    JOINT_CHILD_SEGMENT,
    JOINT_LANDMARKS,
    JOINT_PARENT_SEGMENT,
    LANDMARK_NAMES,
    SEGMENT_ENDPOINTS,
    SEGMENTS,
    BodyModel,
)

GRAVITY_M_S2 = np.array([0.0, -9.81, 0.0])
_LM = {n: i for i, n in enumerate(LANDMARK_NAMES)}
_SEG = {n: i for i, n in enumerate(SEGMENTS)}


# --------------------------------------------------------------------------
# Savitzky-Golay derivatives over a window of 2h + 1 frames
# --------------------------------------------------------------------------


def savgol_bank(half_width: int, polyorder: int, rate_hz: float) -> np.ndarray:
    """See ``_savgol_bank``; cached (a read-only array), it is the same for every clip."""
    return _savgol_bank(int(half_width), int(polyorder), float(rate_hz))


@functools.lru_cache(maxsize=16)
def _savgol_bank(half_width: int, polyorder: int, rate_hz: float) -> np.ndarray:
    """Savitzky-Golay dot-product coefficients for every evaluation position.

    Returns ``bank`` of shape (2h+1, 3, 2h+1): ``bank[pos, d]`` are the taps that,
    dotted with 2h+1 consecutive samples, give the fitted value (d = 0), first
    (d = 1, per s) and second (d = 2, per s^2) derivative at sample ``pos`` of the
    window. ``pos = h`` is the central (symmetric) fit, others are the edge fits.
    """
    h = int(half_width)
    if h < 1 or polyorder < 2 or polyorder >= 2 * h + 1:
        raise ValueError(
            f"filter needs half width >= 1 and 2 <= polyorder < 2h+1; got h={half_width}, polyorder={polyorder}"
        )
    n = 2 * h + 1
    dt = 1.0 / float(rate_hz)
    bank = np.empty((n, 3, n))
    for pos in range(n):
        for d in range(3):
            bank[pos, d] = savgol_taps(n, polyorder, d, dt, pos)
    bank.setflags(write=False)
    return bank


def savgol_taps(window: int, polyorder: int, deriv: int, delta_s: float, pos: int) -> np.ndarray:
    """Taps (window,) that, dotted with ``window`` samples delta_s apart, give
    the ``deriv``-th derivative at sample ``pos`` of the least-squares
    polynomial of order ``polyorder``: scipy.signal.savgol_coeffs(...,
    use="dot"), equal bit for bit (tests/index/test_dynamics.py). Not imported
    from scipy.signal because that import costs ~1.4 s of CPU (scipy 1.17
    parses every docstring of the package), all of it before ``serve`` is ready."""
    x = np.arange(-pos, window - pos, dtype=np.float64)
    vander = x ** np.arange(polyorder + 1).reshape(-1, 1)  # (polyorder + 1, window)
    unit = np.zeros(polyorder + 1)
    unit[deriv] = math.factorial(deriv) / delta_s**deriv
    return np.linalg.lstsq(vander, unit, rcond=None)[0]


def window_derivatives(x: np.ndarray, bank: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Smoothed value, 1st and 2nd time derivative of ``x`` at ``frames``.

    Parameters
    ----------
    x : (N, ...) samples, N >= 2h+1
    bank : (2h+1, 3, 2h+1) from ``savgol_bank``
    frames : (n,) int indices into x

    Returns
    -------
    (3, n, ...) : value, d/dt, d^2/dt^2 (units of x per s^0, s^1, s^2). Frames with
    h samples on both sides get the central fit, the first and last h frames of
    x the asymmetric fit over the first / last 2h+1 samples.
    """
    w = bank.shape[0]
    h = w // 2
    n_samples = x.shape[0]
    if n_samples < w:
        raise ValueError(f"need at least {w} frames for the derivative filter, got {n_samples}")
    frames = np.asarray(frames, dtype=np.int64)
    start = np.clip(frames - h, 0, n_samples - w)
    idx = start[:, None] + np.arange(w)[None, :]
    return windows_derivatives(x[idx], bank, frames - start)


def windows_derivatives(windows: np.ndarray, bank: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """``window_derivatives`` of n separate windows: windows (n, 2h+1, ...) of
    consecutive samples (one per stream, say), evaluated at sample
    ``positions[i]`` (0 .. 2h) of window i -> (3, n, ...)."""
    w = bank.shape[0]
    taps = bank[np.asarray(positions, dtype=np.int64)]  # (n, 3, w)
    flat = windows.reshape(windows.shape[0], w, -1)
    out = np.einsum("ndw,nwk->dnk", taps, flat)
    return out.reshape((3, windows.shape[0]) + windows.shape[2:])


def trailing_low(x: np.ndarray, window: int, rank: int) -> np.ndarray:
    """Causal robust minimum: the ``rank``-th smallest (0 = the minimum) of x
    over the trailing ``window`` samples, (N,) -> (N,).

    Samples before the start count as ``x[0]``, so a buffer that starts at the
    true first sample gives the same result as the whole clip."""
    x = np.asarray(x, dtype=np.float64)
    if window <= 1:
        return x.copy()
    rank = min(max(int(rank), 0), window - 1)
    padded = np.concatenate([np.full(window - 1, x[0]), x])
    view = np.lib.stride_tricks.sliding_window_view(padded, window)
    return np.partition(view, rank, axis=-1)[:, rank]


# --------------------------------------------------------------------------
# Segment kinematics
# --------------------------------------------------------------------------


@dataclass
class SegmentKinematics:
    """World-frame kinematics of the 16 segments at n frames.

    rotation : (n, S, 3, 3) orientation (columns = segment x, y, z axes)
    omega_rad_s, alpha_rad_s2 : (n, S, 3) angular velocity / acceleration, world
    com_m, com_vel_m_s, com_acc_m_s2 : (n, S, 3) segment centres of mass
    landmarks_m, landmarks_vel_m_s : (n, L, 3) smoothed landmark positions / velocities
    """

    rotation: np.ndarray
    omega_rad_s: np.ndarray
    alpha_rad_s2: np.ndarray
    com_m: np.ndarray
    com_vel_m_s: np.ndarray
    com_acc_m_s2: np.ndarray
    landmarks_m: np.ndarray
    landmarks_vel_m_s: np.ndarray


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (broadcasting); np.cross has a large fixed
    overhead that dominates the one-frame calls of the stream."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _vee_skew(m: np.ndarray) -> np.ndarray:
    """Vector of the skew-symmetric part of (..., 3, 3) matrices."""
    return 0.5 * np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], axis=-1
    )


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices (written into zeros: no stacked temporaries)."""
    out = np.zeros(v.shape + (3,))
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    out[..., 0, 1], out[..., 0, 2] = -w, y
    out[..., 1, 0], out[..., 1, 2] = w, -x
    out[..., 2, 0], out[..., 2, 1] = -y, x
    return out


def orthonormalize(m: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) nearest the filtered (slightly
    non-orthogonal) ones, by Gram-Schmidt with the long axis (column y) kept:
    the filtered matrices are within ~1e-3 of SO(3), where this equals the
    polar decomposition to first order, at a fraction of an SVD's cost."""
    y = m[..., :, 1]
    y = y / np.linalg.norm(y, axis=-1, keepdims=True)
    x = m[..., :, 0]
    x = x - y * np.einsum("...i,...i->...", x, y)[..., None]
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    return np.stack([x, y, cross(x, y)], axis=-1)


_PROX = np.array([_LM[p] for p, _ in SEGMENT_ENDPOINTS])
_DIST = np.array([_LM[d] for _, d in SEGMENT_ENDPOINTS])


def segment_kinematics(body: BodyModel, landmark_d: np.ndarray, rotation_d: np.ndarray) -> SegmentKinematics:
    """Segment kinematics from filtered landmarks and segment rotation matrices.

    Parameters
    ----------
    landmark_d : (3, n, L, 3) value / velocity / acceleration of landmark positions
        (``window_derivatives`` output), m, m/s, m/s^2
    rotation_d : (3, n, S, 3, 3) value / 1st / 2nd derivative of the segment
        rotation matrices ``R_world[driver] @ r_align``
    """
    r = orthonormalize(rotation_d[0])
    # contiguous: numpy's matmul of stacked 3x3 matrices takes a view's transpose several times slower
    # (the same products, the same bits)
    rt = np.ascontiguousarray(np.swapaxes(r, -1, -2))
    w_hat = rotation_d[1] @ rt
    omega = _vee_skew(w_hat)
    wh = _skew(omega)
    alpha = _vee_skew(rotation_d[2] @ rt - wh @ wh)
    frac = body.com_fraction[..., :, None]  # (S, 1), or (n, S, 1) for per-frame bodies
    landmark_d = np.asarray(landmark_d)
    prox = landmark_d[:, :, _PROX]  # value, velocity, acceleration at once (the same arithmetic per element)
    com = prox + frac * (landmark_d[:, :, _DIST] - prox)
    return SegmentKinematics(
        rotation=r,
        omega_rad_s=omega,
        alpha_rad_s2=alpha,
        com_m=com[0],
        com_vel_m_s=com[1],
        com_acc_m_s2=com[2],
        landmarks_m=landmark_d[0],
        landmarks_vel_m_s=landmark_d[1],
    )


# --------------------------------------------------------------------------
# Floor and contacts
# --------------------------------------------------------------------------

#: Contact candidates (detection): name, segment, landmarks whose mean is the
#: point. The first four (heels, toes) learn their contact level from the data.
CANDIDATES: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("l_heel", "l_foot", ("l_ankle",)),
    ("l_toe", "l_foot", ("l_toe",)),
    ("r_heel", "r_foot", ("r_ankle",)),
    ("r_toe", "r_foot", ("r_toe",)),
    ("l_hand", "l_hand", ("l_wrist", "l_hand_end")),
    ("r_hand", "r_hand", ("r_wrist", "r_hand_end")),
    ("l_knee", "l_shank", ("l_knee",)),
    ("r_knee", "r_shank", ("r_knee",)),
    ("pelvis", "lower_trunk", ("pelvis",)),
    ("upper_back", "upper_trunk", ("chest", "neck")),
)
CANDIDATE_NAMES: tuple[str, ...] = tuple(c[0] for c in CANDIDATES)
CANDIDATE_SEGMENTS: np.ndarray = np.array([_SEG[c[1]] for c in CANDIDATES])
_N_FOOT_POINTS = 4
_CANDIDATE_MATRIX = np.zeros((len(CANDIDATES), len(LANDMARK_NAMES)))
for _i, (_n, _s, _lms) in enumerate(CANDIDATES):
    for _l in _lms:
        _CANDIDATE_MATRIX[_i, _LM[_l]] = 1.0 / len(_lms)

#: Force points (where contact forces act): every heel and toe candidate
#: becomes a medial ("in") and a lateral ("out") point half a foot width to
#: either side of the foot's axis, so a standing foot can move its centre of
#: pressure sideways as well as heel-to-toe; the other candidates are one point.
CONTACT_NAMES: tuple[str, ...] = tuple(
    [f"{c}_{side}" for c in CANDIDATE_NAMES[:_N_FOOT_POINTS] for side in ("in", "out")]
    + list(CANDIDATE_NAMES[_N_FOOT_POINTS:])
)
#: candidate of each force point
CONTACT_SOURCE: np.ndarray = np.array([0, 0, 1, 1, 2, 2, 3, 3] + list(range(_N_FOOT_POINTS, len(CANDIDATES))))
#: segment each force point acts on (pairs with Physics.contact_points_m / contact_forces_n)
CONTACT_SEGMENTS: np.ndarray = CANDIDATE_SEGMENTS[CONTACT_SOURCE]
# sideways offset towards the body's left, in half widths: left foot out = +, right foot out = -
_CONTACT_SIDE = np.array([-1.0, 1.0, -1.0, 1.0, 1.0, -1.0, 1.0, -1.0] + [0.0] * (len(CANDIDATES) - _N_FOOT_POINTS))
FOOT_HALF_WIDTH_M = 0.045


@dataclass(frozen=True)
class ContactParams:
    """Contact model thresholds (see docs/dynamics.md).

    height_m : a point touches when its height above its contact level is below this
    speed_m_s, speed_per_body_speed : ... and its speed is below
        ``speed_m_s + speed_per_body_speed * |horizontal COM velocity|`` (a stance
        foot is still while the body moves; at 30 Hz the filter blurs the short
        stance of running, so the limit grows with running speed)
    softness_height_m, softness_speed_m_s : widths of the logistic ramps
    clearance_m : contact level above the floor of the non-foot points
        (hands, knees, pelvis, upper back; landmark centres, not skin)
    support_height_m, support_fraction : when no point passes the test above
        but the motion needs a vertical external force above
        ``support_fraction`` of body weight, foot points below
        ``support_height_m`` touch however fast they move: the filter spreads a
        landing or push-off impulse over +-h frames, and that force belongs to
        the foot that is about to land / has just left
    foot_half_width_m : sideways offset of the medial / lateral heel and toe
        force points from the foot axis
    friction : Coulomb coefficient bounding horizontal forces
    floor_window_s : trailing window of the floor / foot-level minimum
    """

    height_m: float = 0.07
    speed_m_s: float = 0.6
    speed_per_body_speed: float = 0.3
    softness_height_m: float = 0.01
    softness_speed_m_s: float = 0.1
    clearance_hand_m: float = 0.05
    clearance_knee_m: float = 0.07
    clearance_pelvis_m: float = 0.15
    clearance_back_m: float = 0.12
    support_height_m: float = 0.08
    support_fraction: float = 0.25
    foot_half_width_m: float = FOOT_HALF_WIDTH_M
    friction: float = 0.8
    floor_window_s: float = 1.0

    def clearances(self) -> np.ndarray:
        """(C - 4,) contact levels of the non-foot candidates, m."""
        return np.array(
            [
                self.clearance_hand_m,
                self.clearance_hand_m,
                self.clearance_knee_m,
                self.clearance_knee_m,
                self.clearance_pelvis_m,
                self.clearance_back_m,
            ]
        )


def floor_signals(raw_landmarks_m: np.ndarray) -> np.ndarray:
    """Per-frame raw heights the floor model needs, (N, L, 3) -> (N, 3):
    lowest foot landmark, lowest ankle, lowest toe (y, m)."""
    y = raw_landmarks_m[..., 1]
    ankles = np.minimum(y[:, _LM["l_ankle"]], y[:, _LM["r_ankle"]])
    toes = np.minimum(y[:, _LM["l_toe"]], y[:, _LM["r_toe"]])
    return np.stack([np.minimum(ankles, toes), ankles, toes], axis=1)


#: Fraction of the floor window below the robust minimum (outlier frames).
FLOOR_QUANTILE = 0.1


def floor_levels(signals: np.ndarray, window: int) -> np.ndarray:
    """Causal floor and foot contact levels from ``floor_signals`` history.

    Returns (N, 3): floor height (m, robust trailing minimum of the lowest foot
    landmark: the ``FLOOR_QUANTILE`` quantile over the window, so a few glitch
    frames do not sink it), and the heights above the floor at which the ankle
    and toe landmarks sit when the foot is down (the same robust minima of
    their own heights minus the floor)."""
    rank = int(FLOOR_QUANTILE * window)
    floor = trailing_low(signals[:, 0], window, rank)
    ankle = trailing_low(signals[:, 1], window, rank) - floor
    toe = trailing_low(signals[:, 2], window, rank) - floor
    return np.stack([floor, ankle, toe], axis=1)


def floor_levels_of_windows(windows: np.ndarray) -> np.ndarray:
    """``floor_levels`` at the last sample of each of n trailing windows
    (n, window, 3) of ``floor_signals`` (samples before a stream's start
    filled with its first sample, as ``trailing_low`` does) -> (n, 3)."""
    window = windows.shape[1]
    rank = min(max(int(FLOOR_QUANTILE * window), 0), window - 1) if window > 1 else 0
    low = np.partition(windows, rank, axis=1)[:, rank]  # (n, 3): the same order statistic as trailing_low
    floor = low[:, 0]
    return np.stack([floor, low[:, 1] - floor, low[:, 2] - floor], axis=1)


#: Activations below this are no contact at all (no force, not reported).
CONTACT_CUTOFF = 0.2


def _logistic(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


# Each candidate is the mean of one or two landmarks: w_a x[a] + w_b x[b] (one landmark: a = b, w_b = 0), the
# values of _CANDIDATE_MATRIX's products with the other landmarks' zero weights left out (they add exact zeros),
# with two gathers instead of a (C, L) einsum (a tenth of its time on a batch's frames; the same bits).
_CAND_A = np.array([_LM[c[2][0]] for c in CANDIDATES])
_CAND_B = np.array([_LM[c[2][-1]] for c in CANDIDATES])
_CAND_WA = np.array([1.0 / len(c[2]) for c in CANDIDATES])[:, None]
_CAND_WB = np.array([1.0 / len(c[2]) if len(c[2]) == 2 else 0.0 for c in CANDIDATES])[:, None]
assert all(len(c[2]) in (1, 2) for c in CANDIDATES)


def _candidates_of(x: np.ndarray) -> np.ndarray:
    """(n, L, 3) landmark values -> (n, C, 3) candidate values (``_CANDIDATE_MATRIX`` applied)."""
    return _CAND_WA * x[:, _CAND_A] + _CAND_WB * x[:, _CAND_B]


def candidate_points(landmarks_m: np.ndarray, landmarks_vel_m_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities (n, C, 3) of the contact candidates (detection)."""
    return _candidates_of(landmarks_m), _candidates_of(landmarks_vel_m_s)


def contact_points(
    landmarks_m: np.ndarray,
    landmarks_vel_m_s: np.ndarray,
    foot_half_width_m: float = FOOT_HALF_WIDTH_M,
    candidates: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities (n, Q, 3) of the force points (``CONTACT_NAMES``)
    at landmark height: heels and toes shifted half a foot width sideways,
    perpendicular to the horizontal ankle -> toe axis (velocities are the
    candidates' own). ``candidates``: ``candidate_points`` of these landmarks
    when the caller has them already."""
    cand, cand_vel = candidates if candidates is not None else candidate_points(landmarks_m, landmarks_vel_m_s)
    pts = cand[:, CONTACT_SOURCE].copy()
    up = np.array([0.0, 1.0, 0.0])
    for heel, toe, rows in ((0, 1, slice(0, 4)), (2, 3, slice(4, 8))):
        axis = cand[:, toe] - cand[:, heel]
        axis[:, 1] = 0.0
        norm = np.linalg.norm(axis, axis=1, keepdims=True)
        axis = np.where(norm > 1e-6, axis / np.maximum(norm, 1e-12), 0.0)
        left = cross(up, axis)  # (n, 3), horizontal, to the foot's left
        pts[:, rows] += foot_half_width_m * _CONTACT_SIDE[rows][None, :, None] * left[:, None, :]
    return pts, cand_vel[:, CONTACT_SOURCE]


def floor_projection(points_m: np.ndarray, floor_m: np.ndarray) -> np.ndarray:
    """Points (n, P, 3) moved vertically onto the floor (n,): where a foot,
    hand, knee or back touches, below its landmark (a joint centre)."""
    out = np.array(points_m, dtype=np.float64, copy=True)
    out[..., 1] = floor_m[:, None]
    return out


def contact_weights(
    points_m: np.ndarray,
    points_vel_m_s: np.ndarray,
    levels: np.ndarray,
    params: ContactParams,
    com_vel_m_s: np.ndarray | None = None,
    support_needed: np.ndarray | None = None,
) -> np.ndarray:
    """Soft contact activation in [0, 1] of the candidates, (n, C): near the
    floor and slow, or (feet only) a little higher when the body needs support.

    points_m, points_vel_m_s : (n, C, 3) from ``candidate_points``

    levels : (n, 3) from ``floor_levels`` (floor, ankle level, toe level)
    com_vel_m_s : (n, 3) whole-body COM velocity (None: zero)
    support_needed : (n,) required vertical external force over body weight
        (None: not used)"""
    floor = levels[:, 0:1]
    level = np.concatenate(
        [
            levels[:, 1:2],
            levels[:, 2:3],
            levels[:, 1:2],
            levels[:, 2:3],
            np.broadcast_to(params.clearances(), (levels.shape[0], len(CANDIDATES) - _N_FOOT_POINTS)),
        ],
        axis=1,
    )
    height = points_m[..., 1] - floor - level
    speed = np.linalg.norm(points_vel_m_s, axis=-1)
    limit = np.full((points_m.shape[0], 1), params.speed_m_s)
    if com_vel_m_s is not None:
        limit = limit + params.speed_per_body_speed * np.linalg.norm(com_vel_m_s[:, [0, 2]], axis=1, keepdims=True)
    w = _logistic((params.height_m - height) / params.softness_height_m) * _logistic(
        (limit - speed) / params.softness_speed_m_s
    )
    if support_needed is not None:
        # Only where the regular test finds no support at all (smeared
        # landings / push-offs), never for a swing foot passing low while the
        # other foot stands.
        unmet = 1.0 - w.max(axis=1, keepdims=True)
        need = _logistic((np.asarray(support_needed)[:, None] - params.support_fraction) / 0.05) * unmet
        near = _logistic((params.support_height_m - height[:, :_N_FOOT_POINTS]) / params.softness_height_m)
        w[:, :_N_FOOT_POINTS] = np.maximum(w[:, :_N_FOOT_POINTS], need * near)
    # Clean flight: weak activations count as none; every point that carries
    # force is reported as touching.
    return np.where(w < CONTACT_CUTOFF, 0.0, w)


# --------------------------------------------------------------------------
# Whole-body wrench and its distribution over the contacts
# --------------------------------------------------------------------------


def segment_wrenches(body: BodyModel, kin: SegmentKinematics) -> tuple[np.ndarray, np.ndarray]:
    """Net force (n, S, 3) N and net moment about each segment COM (n, S, 3) N m
    the segment needs for its motion, gravity included: F = m (a - g),
    N = I alpha + omega x I omega (world frame)."""
    f = body.segment_mass_kg[..., :, None] * (kin.com_acc_m_s2 - GRAVITY_M_S2)
    r = kin.rotation
    i_world = r @ np.ascontiguousarray(body.inertia_kgm2[..., :, :, None] * np.swapaxes(r, -1, -2))  # see above
    iw = np.einsum("nsij,nsj->nsi", i_world, kin.omega_rad_s)
    ia = np.einsum("nsij,nsj->nsi", i_world, kin.alpha_rad_s2)
    return f, ia + cross(kin.omega_rad_s, iw)


def whole_body_com(body: BodyModel, kin: SegmentKinematics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Whole-body COM position (n, 3) m, velocity m/s and acceleration m/s^2."""
    m = body.segment_mass_kg[..., :, None] / body.segment_mass_kg.sum(axis=-1)[..., None, None]
    return (m * kin.com_m).sum(1), (m * kin.com_vel_m_s).sum(1), (m * kin.com_acc_m_s2).sum(1)


def whole_body_wrench(
    body: BodyModel, kin: SegmentKinematics, wrenches: tuple[np.ndarray, np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """External wrench the motion requires, about the whole-body COM.

    Returns com_m (n, 3), force_n (n, 3) = sum m_i (a_i - g), moment_nm (n, 3) =
    rate of angular momentum about the COM (world frame). ``wrenches``:
    ``segment_wrenches(body, kin)`` when the caller has them already."""
    f, n = wrenches if wrenches is not None else segment_wrenches(body, kin)
    m = body.segment_mass_kg[..., :, None]
    com = (m * kin.com_m).sum(axis=1) / body.segment_mass_kg.sum(axis=-1)[..., None]
    moment = (cross(kin.com_m - com[:, None, :], f) + n).sum(axis=1)
    return com, f.sum(axis=1), moment


def contact_wrenches(
    points_m: np.ndarray,
    weights: np.ndarray,
    com_m: np.ndarray,
    force_n: np.ndarray,
    moment_nm: np.ndarray,
    friction: float,
    lateral_axis: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Distribute the external wrench over the active contact points.

    Weighted minimum-norm point forces that reproduce the whole-body force
    (nearly exactly) and the moment about the COM (softly, twist not at all),
    non-negative normal forces (active set: points that would pull are dropped
    and the system solved again) and a friction cone. Points with zero weight
    carry nothing. Every frame is solved on its own (batched), so a clip and
    a one-frame window give the same forces.

    Parameters
    ----------
    points_m : (n, P, 3) contact points; weights : (n, P) activations in [0, 1]
    com_m, force_n, moment_nm : (n, 3) from ``whole_body_wrench``
    lateral_axis : optional (n, 3) horizontal unit vector to the body's left;
        the preferred force direction of every point is towards the COM in
        the body's sagittal plane (its component along this axis removed),
        None: towards the COM in 3-D

    Returns
    -------
    forces_n : (n, P, 3) force of the floor on each point, world frame
    residual : (n, 6) external force (N) and moment about the COM (N m) the
        contact forces leave unexplained
    """
    n, p, _ = points_m.shape
    b = np.concatenate([force_n, moment_nm], axis=1)  # (n, 6)
    r = points_m - com_m[:, None, :]
    a = np.zeros((n, p, 6, 3))
    a[:, :, 0:3, :] = np.eye(3)
    # the rows 3..5 are _skew(r), written in place (the same values without its stacked temporaries)
    a[:, :, 3, 1], a[:, :, 3, 2] = -r[..., 2], r[..., 1]
    a[:, :, 4, 0], a[:, :, 4, 2] = r[..., 2], -r[..., 0]
    a[:, :, 5, 0], a[:, :, 5, 1] = -r[..., 1], r[..., 0]
    # Regularization: force rows nearly hard, horizontal-axis moment rows a
    # little softer (1 cm lever), the vertical-axis (twist) row practically
    # free: point contacts could only make twist with opposed shear forces,
    # feet make it with sole friction we do not model, so it stays in the
    # residual. Also keeps the system regular with a single active point.
    reg = np.diag([1e-6, 1e-6, 1e-6, 1e-4, 1e2, 1e-4])
    w = weights.copy()
    forces = np.zeros((n, p, 3))
    # Per-point cost metric: a force along the preferred direction is cheap,
    # the components across it cost c^-2 more (c = friction / 2). Preferred:
    # from the point towards the whole-body COM in the sagittal plane. In
    # walking each foot's ground reaction points close to the COM (the
    # "virtual pivot" observation of gait biomechanics), so in double support
    # the leading foot brakes and the trailing foot pushes (fore-aft shear
    # ~0.1-0.2 body weight each), instead of both feet sharing the (nearly
    # zero) net shear equally. Sideways the squeeze between two feet is not
    # observable and measured medio-lateral shears are small, so that
    # component stays vertical (no invented squeeze when standing). With one
    # support the dynamics fix the force anyway. Without the extra cost
    # across the line the minimum-norm solution also balances twist moments
    # with opposed shears that the friction cone then cuts. The preferred
    # direction is kept inside the friction cone (a point far from the COM,
    # e.g. a hand beside a lying body, does not get a cheap horizontal push).
    u = com_m[:, None, :] - points_m
    if lateral_axis is not None:
        side = np.asarray(lateral_axis, dtype=np.float64)[:, None, :]
        u = u - side * np.einsum("npk,nqk->np", u, side)[..., None]
    u_h = np.linalg.norm(u[..., [0, 2]], axis=-1)
    u_y = np.maximum(u[..., 1], 1e-9)
    squeeze = np.minimum(1.0, friction * u_y / np.maximum(u_h, 1e-12))
    u = np.stack([u[..., 0] * squeeze, u_y, u[..., 2] * squeeze], axis=-1)
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    c2 = (friction / 2) ** 2
    metric = c2 * np.eye(3) + (1.0 - c2) * u[..., :, None] * u[..., None, :]  # (n, P, 3, 3)
    # Active set: drop the points that would pull and solve again (at most
    # P rounds, usually one or two), then nothing pulls. Every frame is its own
    # system, so a round solves again only the frames whose points pulled in the
    # previous one (the others' weights, hence solutions, are those they have).
    am = a @ metric  # (n, P, 6, 3)
    a_flat = a.transpose(0, 2, 1, 3).reshape(n, 6, p * 3)
    rows = np.arange(n)  # frames still to solve
    for _ in range(p):
        ad = am[rows] * w[rows, :, None, None] if len(rows) < n else am * w[:, :, None, None]  # A_i D_i, D_i = w_i M_i
        ad_flat = ad.transpose(0, 2, 1, 3).reshape(len(rows), 6, p * 3)
        at = a_flat[rows] if len(rows) < n else a_flat
        ada = ad_flat @ np.swapaxes(at, 1, 2) + reg
        y = np.linalg.solve(ada, b[rows, :, None])  # (r, 6, 1)
        f_rows = (np.swapaxes(ad_flat, 1, 2) @ y).reshape(len(rows), p, 3)  # D_i A_i^T y
        forces[rows] = f_rows
        pulling = f_rows[..., 1] < 0.0
        again = pulling.any(axis=1)
        if not again.any():
            break
        w[rows] = np.where(pulling, 0.0, w[rows])
        rows = rows[again]
    forces = np.where((w[..., None] > 0.0) & (forces[..., 1:2] >= 0.0), forces, 0.0)
    horiz = np.linalg.norm(forces[..., [0, 2]], axis=-1)
    limit = friction * forces[..., 1]
    scale = np.where(horiz > limit, limit / np.maximum(horiz, 1e-12), 1.0)
    forces[..., 0] *= scale
    forces[..., 2] *= scale
    explained = np.einsum("npij,npj->ni", a, forces)
    return forces, b - explained


# --------------------------------------------------------------------------
# Recursive Newton-Euler, leaves to root
# --------------------------------------------------------------------------

_JOINT_LM = np.array([_LM[l] for l in JOINT_LANDMARKS])


def _subtree_matrix() -> np.ndarray:
    """(K, S) 0/1: segment s lies in the subtree hanging from joint k."""
    n = len(SEGMENTS)
    parents = np.array([-1] + list(JOINT_PARENT_SEGMENT))
    m = np.zeros((len(JOINT_CHILD_SEGMENT), n))
    for k, child in enumerate(JOINT_CHILD_SEGMENT):
        for s in range(n):
            a = s
            while a >= 0 and a != child:
                a = parents[a]
            m[k, s] = float(a == child)
    return m


_SUBTREE = _subtree_matrix()


def _per_segment(x: np.ndarray, segments: np.ndarray, n_seg: int) -> np.ndarray:
    """(n, Q, 3) per contact point -> (n, S, 3) summed per segment (``segments`` (Q,)), the points of a
    segment added in Q order: the sums (and bits) of the one-hot einsum ``qs,nqi->nsi`` it replaces, at a
    fraction of its cost (most segments get one point or none)."""
    out = np.zeros((x.shape[0], n_seg, x.shape[2]))
    for s in np.unique(segments).tolist():
        (qs,) = np.nonzero(segments == s)
        acc = x[:, qs[0]].copy()
        for q in qs[1:].tolist():
            acc += x[:, q]
        out[:, s] = acc
    return out


def newton_euler(
    body: BodyModel,
    kin: SegmentKinematics,
    contact_points_m: np.ndarray,
    contact_forces_n: np.ndarray,
    contact_segments: np.ndarray = CONTACT_SEGMENTS,
    wrenches: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Net joint forces and torques, leaves to root.

    Joint k sits at landmark ``JOINT_LANDMARKS[k]`` and connects child segment
    ``k + 1`` to its parent. The recursion is evaluated in closed form: a
    joint transmits exactly the wrench its whole subtree needs beyond the
    contact forces on it, so with every segment's need ``(f_s, n_s)`` (motion
    and gravity minus contacts) the joint force is the subtree sum of f_s and
    the torque the subtree sum of moments about the joint; one constant (K, S)
    matrix, no loop over segments.

    Parameters
    ----------
    contact_points_m, contact_forces_n : (n, Q, 3) world points and floor forces
    contact_segments : (Q,) segment each force acts on
    wrenches : ``segment_wrenches(body, kin)`` when the caller has them already

    Returns
    -------
    joint_forces_n : (n, K, 3) force of the parent on the child at the joint, world
    joint_torques_nm : (n, K, 3) torque of the parent on the child, world frame
    root_residual : (n, 6) force (N) and moment about the root COM (N m) that
        the root segment would need on top of the contacts (zero if the contact
        forces explained the motion), world frame
    """
    f_net, n_net = wrenches if wrenches is not None else segment_wrenches(body, kin)
    # Moments about the root COM (per frame) keep the numbers small where the
    # actor stands far from the origin.
    ref = kin.com_m[:, 0:1]
    n_seg = f_net.shape[1]
    ext_f = _per_segment(contact_forces_n, contact_segments, n_seg)
    ext_m = _per_segment(cross(contact_points_m - ref, contact_forces_n), contact_segments, n_seg)
    need_f = f_net - ext_f  # (n, S, 3)
    need_m = n_net + cross(kin.com_m - ref, f_net) - ext_m  # about ref
    jf = np.einsum("ks,nsi->nki", _SUBTREE, need_f)
    jm = np.einsum("ks,nsi->nki", _SUBTREE, need_m)
    jt = jm - cross(kin.landmarks_m[:, _JOINT_LM] - ref, jf)
    root_res = np.concatenate([need_f.sum(axis=1), need_m.sum(axis=1)], axis=1)
    return jf, jt, root_res


def torques_in_parent_frame(kin: SegmentKinematics, joint_torques_nm: np.ndarray) -> np.ndarray:
    """(n, K, 3) world torques -> coordinates in each joint's parent segment frame."""
    rp = kin.rotation[:, JOINT_PARENT_SEGMENT]  # (n, K, 3, 3)
    return np.einsum("nkji,nkj->nki", rp, joint_torques_nm)
