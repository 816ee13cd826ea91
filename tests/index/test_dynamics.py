"""Dynamics building blocks: filters, floor, contact split, Newton-Euler (pendulum)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from torquematch.index import body as B
from torquematch.index import dynamics as dyn
from torquematch.index.features import FeatureConfig, _Frontend, batch_physics
from torquematch.index.io import load_motion

G = 9.81


@pytest.fixture(scope="module")
def hdm_body(sample_dir):
    m = load_motion(next((sample_dir / "hdm05").glob("HDM_bd_grabHighR_*.amc")))
    return _Frontend(m.skeleton, FeatureConfig(), m.up_axis).body


@pytest.mark.parametrize("rate_hz", [25.0, 30.0, 120.0])
def test_savgol_taps_equal_scipy_bit_for_bit(rate_hz):
    from scipy.signal import savgol_coeffs

    for h in range(1, 7):
        n = 2 * h + 1
        for order in range(2, min(n, 5)):
            for pos in range(n):
                for d in range(3):
                    want = savgol_coeffs(n, order, deriv=d, delta=1 / rate_hz, pos=pos, use="dot")
                    assert np.array_equal(dyn.savgol_taps(n, order, d, 1 / rate_hz, pos), want), (n, order, pos, d)


def test_the_filter_bank_does_not_import_scipy_signal():
    """scipy.signal's import is ~1.4 s of CPU before ``serve`` is ready."""
    import subprocess
    import sys

    code = (
        "import sys; from torquematch.index import dynamics as d; d.savgol_bank(3, 2, 30.0); "
        "print('scipy.signal' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_savgol_bank_is_exact_on_quadratics_everywhere():
    rate = 30.0
    bank = dyn.savgol_bank(3, 2, rate)
    t = np.arange(20) / rate
    x = np.stack([1.5 * t**2 - 2.0 * t + 0.3, -0.7 * t**2 + t], axis=1)  # (N, 2)
    d = dyn.window_derivatives(x, bank, np.arange(20))  # edges included
    np.testing.assert_allclose(d[0], x, atol=1e-12)
    np.testing.assert_allclose(d[1], np.stack([3.0 * t - 2.0, -1.4 * t + 1.0], 1), atol=1e-9)
    np.testing.assert_allclose(d[2], np.broadcast_to([3.0, -1.4], (20, 2)), atol=1e-8)
    with pytest.raises(ValueError, match="at least 7 frames"):
        dyn.window_derivatives(x[:6], bank, np.arange(6))


def test_window_derivatives_on_a_window_equal_the_clip():
    """The streaming call (a 2h+1 window) gives the batch numbers."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 5, 3))
    bank = dyn.savgol_bank(3, 2, 30.0)
    full = dyn.window_derivatives(x, bank, np.arange(40))
    for t in (3, 17, 36):
        win = dyn.window_derivatives(x[t - 3 : t + 4], bank, np.array([3]))
        np.testing.assert_allclose(win[:, 0], full[:, t], rtol=0, atol=1e-12)
    head = dyn.window_derivatives(x[:7], bank, np.arange(4))
    np.testing.assert_allclose(head, full[:, :4], atol=1e-12)
    tail = dyn.window_derivatives(x[-7:], bank, np.arange(4, 7))
    np.testing.assert_allclose(tail, full[:, -3:], atol=1e-12)


def test_trailing_low_is_causal_and_robust():
    x = np.array([5.0, 4.0, 6.0, 1.0, 7.0, 8.0, 9.0, 9.0, 9.0, 9.0])
    out = dyn.trailing_low(x, 4, 0)
    np.testing.assert_array_equal(out, [5, 4, 4, 1, 1, 1, 1, 7, 8, 9])
    # a later change never alters an earlier output
    y = x.copy()
    y[6:] = -100
    np.testing.assert_array_equal(dyn.trailing_low(y, 4, 0)[:6], out[:6])
    # rank 1 ignores one glitch frame
    z = np.full(10, 2.0)
    z[5] = -50.0
    assert dyn.trailing_low(z, 5, 1).min() == 2.0


def _pendulum_body(body: B.BodyModel, mass_kg: float, length_m: float, com_frac: float, i_c: float) -> B.BodyModel:
    seg = B.SEGMENTS.index("l_forearm")
    masses = np.zeros(16)
    masses[seg] = mass_kg
    inertia = np.zeros((16, 3))
    inertia[seg] = [i_c, 0.2 * i_c, i_c]
    lengths = body.segment_length_m.copy()
    lengths[seg] = length_m
    com = body.com_fraction.copy()
    com[seg] = com_frac
    return dataclasses.replace(
        body, segment_mass_kg=masses, inertia_kgm2=inertia, segment_length_m=lengths, com_fraction=com, mass_kg=mass_kg
    )


def _rx(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    z, o = np.zeros_like(theta), np.ones_like(theta)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _pendulum_raw(theta: np.ndarray, length_m: float):
    """Landmarks and segment rotations of a forearm hanging from a fixed elbow
    at the origin, swinging by theta about world x (0 = straight down)."""
    n = theta.shape[0]
    lm = np.zeros((n, len(B.LANDMARK_NAMES), 3))
    seg = B.SEGMENTS.index("l_forearm")
    hang = np.diag([1.0, -1.0, -1.0])  # y axis down
    rot = np.broadcast_to(np.eye(3), (n, 16, 3, 3)).copy()
    rot[:, seg] = _rx(theta) @ hang
    lm[:, B.LANDMARK_NAMES.index("l_wrist")] = length_m * rot[:, seg, :, 1]
    return lm, rot


def _analytic_torque(theta, theta_dd, m, d, i_c):
    return (i_c + m * d * d) * theta_dd + m * G * d * np.sin(theta)


def test_pendulum_exact_kinematics(hdm_body):
    """Newton-Euler of a single swinging segment = (I_c + m d^2) alpha + m g d sin(theta)."""
    m, ell, frac, i_c = 1.7, 0.3, 0.43, 0.015
    body = _pendulum_body(hdm_body, m, ell, frac, i_c)
    t = np.linspace(0, 2, 50)
    theta = 0.8 * np.sin(2.1 * t)
    th_d = 0.8 * 2.1 * np.cos(2.1 * t)
    th_dd = -0.8 * 2.1**2 * np.sin(2.1 * t)
    n = t.shape[0]
    lm, rot = _pendulum_raw(theta, ell)
    seg = B.SEGMENTS.index("l_forearm")
    d = frac * ell
    u = rot[:, seg, :, 1]  # (0, -cos, -sin)
    du = np.stack([np.zeros(n), np.sin(theta) * th_d, -np.cos(theta) * th_d], 1)
    ddu = np.stack(
        [
            np.zeros(n),
            np.sin(theta) * th_dd + np.cos(theta) * th_d**2,
            -np.cos(theta) * th_dd + np.sin(theta) * th_d**2,
        ],
        1,
    )
    zeros = np.zeros((n, 16, 3))
    com, vel, acc = zeros.copy(), zeros.copy(), zeros.copy()
    com[:, seg], vel[:, seg], acc[:, seg] = d * u, d * du, d * ddu
    omega, alpha = zeros.copy(), zeros.copy()
    omega[:, seg, 0], alpha[:, seg, 0] = th_d, th_dd
    kin = dyn.SegmentKinematics(
        rotation=rot,
        omega_rad_s=omega,
        alpha_rad_s2=alpha,
        com_m=com,
        com_vel_m_s=vel,
        com_acc_m_s2=acc,
        landmarks_m=lm,
        landmarks_vel_m_s=np.zeros_like(lm),
    )
    pts = np.zeros((n, len(dyn.CONTACT_NAMES), 3))
    jf, jt, root = dyn.newton_euler(body, kin, pts, np.zeros_like(pts))
    k = B.JOINTS.index("l_elbow")
    expected = _analytic_torque(theta, th_dd, m, d, i_c)
    np.testing.assert_allclose(jt[:, k, 0], expected, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(jt[:, k, 1:], 0.0, atol=1e-9)
    # the joint force carries the weight and the centripetal force: m (a - g)
    np.testing.assert_allclose(jf[:, k], m * (acc[:, seg] - dyn.GRAVITY_M_S2), atol=1e-9)
    # and it reaches the root unchanged (massless chain, no contacts)
    np.testing.assert_allclose(root[:, :3], m * (acc[:, seg] - dyn.GRAVITY_M_S2), atol=1e-9)
    # in the parent (upper arm, identity here) frame the torque is the same vector
    np.testing.assert_allclose(dyn.torques_in_parent_frame(kin, jt)[:, k], jt[:, k], atol=1e-12)


def test_pendulum_through_the_filters(hdm_body):
    """Same pendulum sampled at 30 Hz through SG derivatives of positions and
    rotation matrices: within 2 % of the peak analytic torque (the 7-frame
    quadratic fit's expected bias at 0.5 Hz is ~1 %)."""
    m, ell, frac, i_c = 1.7, 0.3, 0.43, 0.015
    body = _pendulum_body(hdm_body, m, ell, frac, i_c)
    rate = 30.0
    t = np.arange(90) / rate
    w = 2 * np.pi * 0.5
    theta = 0.9 * np.sin(w * t)
    lm, rot = _pendulum_raw(theta, ell)
    bank = dyn.savgol_bank(3, 2, rate)
    frames = np.arange(90)
    kin = dyn.segment_kinematics(
        body, dyn.window_derivatives(lm, bank, frames), dyn.window_derivatives(rot, bank, frames)
    )
    seg = B.SEGMENTS.index("l_forearm")
    np.testing.assert_allclose(kin.omega_rad_s[3:-3, seg, 0], 0.9 * w * np.cos(w * t[3:-3]), atol=0.03 * 0.9 * w)
    pts = np.zeros((90, len(dyn.CONTACT_NAMES), 3))
    _, jt, _ = dyn.newton_euler(body, kin, pts, np.zeros_like(pts))
    expected = _analytic_torque(theta, -0.9 * w * w * np.sin(w * t), m, frac * ell, i_c)
    got = jt[3:-3, B.JOINTS.index("l_elbow"), 0]
    err = np.abs(got - expected[3:-3]).max() / np.abs(expected).max()
    assert err < 0.02, err  # measured 0.6 % (h = 3, polyorder 2); edge fits ~15 %


def test_contact_split_static_two_feet():
    """A body at rest over two points: forces reproduce weight and moment,
    split by the lever rule, no residual."""
    n = 1
    com = np.array([[0.1, 0.9, 0.0]])
    force = np.array([[0.0, 700.0, 0.0]])
    moment = np.zeros((1, 3))
    pts = np.zeros((n, len(dyn.CONTACT_NAMES), 3))
    pts[0, 0] = [0.0, 0.0, 0.0]
    pts[0, 2] = [0.4, 0.0, 0.0]
    w = np.zeros((n, len(dyn.CONTACT_NAMES)))
    w[0, [0, 2]] = 1.0
    f, res = dyn.contact_wrenches(pts, w, com, force, moment, friction=0.8)
    assert f[0, :, 1].sum() == pytest.approx(700.0, rel=1e-4)
    # COM at 1/4 of the way: 3/4 of the weight on the first point
    assert f[0, 0, 1] == pytest.approx(525.0, rel=0.02)
    assert np.abs(res).max() < 1.0
    assert np.all(np.delete(f[0], [0, 2], axis=0) == 0)
    # flight: no active point, nothing assigned, everything residual
    f0, res0 = dyn.contact_wrenches(pts, np.zeros_like(w), com, force, moment, friction=0.8)
    assert np.all(f0 == 0)
    np.testing.assert_allclose(res0[0, :3], force[0])
    # pulling (negative vertical force) is never assigned
    f1, res1 = dyn.contact_wrenches(pts, w, com, -force, moment, friction=0.8)
    assert np.all(f1[..., 1] >= 0) and res1[0, 1] == pytest.approx(-700.0, rel=1e-6)


def test_contact_split_points_each_foot_at_the_com():
    """Double support with no net shear (mid-stride): the leading foot brakes
    and the trailing foot pushes, each force close to the line to the COM
    (the gait observation the split is built on; the minimum-cost solution
    need not be exactly radial), not two vertical forces."""
    com = np.array([[0.05, 0.9, 0.0]])
    force = np.array([[0.0, 716.0, 0.0]])
    pts = np.zeros((1, len(dyn.CONTACT_NAMES), 3))
    pts[0, 0] = [-0.30, 0.0, 0.0]  # trailing foot (walking along +x)
    pts[0, 4] = [0.35, 0.0, 0.0]  # leading foot
    w = np.zeros((1, len(dyn.CONTACT_NAMES)))
    w[0, [0, 4]] = 1.0
    # a wrench that forces through the COM explain exactly: no moment
    f, res = dyn.contact_wrenches(pts, w, com, force, np.zeros((1, 3)), friction=0.8)
    assert np.abs(res).max() < 1e-2
    for i in (0, 4):
        to_com = (com[0] - pts[0, i]) / np.linalg.norm(com[0] - pts[0, i])
        angle_deg = np.degrees(np.arccos(f[0, i] @ to_com / np.linalg.norm(f[0, i])))
        assert angle_deg < 5.0, (i, angle_deg)
    assert f[0, 0, 0] > 0.1 * 716 / 2 and f[0, 4, 0] < -0.1 * 716 / 2


def test_friction_cone_holds_on_real_clips(sample_dir):
    for path in [sample_dir / "cmu" / "02_01.bvh", next((sample_dir / "hdm05").glob("HDM_dg_jog*.amc"))]:
        ph = batch_physics(load_motion(path), FeatureConfig())
        f = ph.contact_forces_n
        assert np.all(f[..., 1] >= 0)
        assert np.all(np.linalg.norm(f[..., [0, 2]], axis=-1) <= 0.8 * f[..., 1] + 1e-6)
        assert np.all(f[~ph.contact_weights.astype(bool)] == 0)


def test_root_residual_matches_contact_residual(sample_dir):
    """Newton-Euler from the leaves leaves at the root exactly what the contact
    model could not explain (same wrench, moved from the COM to the root COM)."""
    path = next((sample_dir / "hdm05").glob("HDM_bk_kick*.amc"))
    cfg = FeatureConfig()
    ph = batch_physics(load_motion(path), cfg)
    front = _Frontend(load_motion(path).skeleton, cfg, "y")
    body = front.body
    _, _, root = dyn.newton_euler(body, ph.kin, ph.contact_points_m, ph.contact_forces_n)
    np.testing.assert_allclose(root[:, :3], ph.residual[:, :3], atol=1e-6 * 700)
    moved = root[:, 3:] + dyn.cross(ph.kin.com_m[:, 0] - ph.com_m, root[:, :3])
    np.testing.assert_allclose(moved, ph.residual[:, 3:], atol=1e-6 * 700)


# ------------------------------------------------------------------ the batch's cheaper forms (session 8): same bits


def _kin_of(path):
    """A real clip's Physics (its kinematics, contact points and weights are the inputs here)."""
    return batch_physics(load_motion(path), FeatureConfig())


def test_candidate_gathers_equal_the_candidate_matrix(sample_dir):
    ph = _kin_of(next((sample_dir / "hdm05").glob("HDM_dg_jog*.amc")))
    for x in (ph.kin.landmarks_m, ph.kin.landmarks_vel_m_s):
        assert np.array_equal(dyn._candidates_of(x), np.einsum("pl,nlk->npk", dyn._CANDIDATE_MATRIX, x))
    lm, vel = ph.kin.landmarks_m, ph.kin.landmarks_vel_m_s
    given = dyn.contact_points(lm, vel, candidates=dyn.candidate_points(lm, vel))
    own = dyn.contact_points(lm, vel)
    assert all(np.array_equal(a, b) for a, b in zip(given, own))


def test_per_segment_sums_equal_the_one_hot_einsum():
    rng = np.random.default_rng(5)
    x = rng.standard_normal((40, len(dyn.CONTACT_SEGMENTS), 3)) * 300
    member = np.zeros((len(dyn.CONTACT_SEGMENTS), len(B.SEGMENTS)))
    member[np.arange(len(dyn.CONTACT_SEGMENTS)), dyn.CONTACT_SEGMENTS] = 1.0
    want = np.einsum("qs,nqi->nsi", member, x)
    assert np.array_equal(dyn._per_segment(x, dyn.CONTACT_SEGMENTS, len(B.SEGMENTS)), want)


def test_skew_is_the_cross_product_matrix():
    rng = np.random.default_rng(6)
    v, u = rng.standard_normal((2, 50, 16, 3))
    s = dyn._skew(v)
    np.testing.assert_allclose((s @ u[..., None])[..., 0], dyn.cross(v, u), rtol=1e-12, atol=1e-12)
    assert np.array_equal(s, -np.swapaxes(s, -1, -2))


def test_contact_split_of_a_batch_is_each_frames_own(sample_dir, monkeypatch):
    """The active-set rounds re-solve only the frames whose points pulled: every frame of a batch
    gets, bit for bit, the forces it gets alone (the frames here need several rounds)."""
    ph = _kin_of(next((sample_dir / "hdm05").glob("HDM_dg_jog*.amc")))
    body = ph.body
    wrenches = dyn.segment_wrenches(body, ph.kin)
    com, force, moment = dyn.whole_body_wrench(body, ph.kin, wrenches)
    assert all(np.array_equal(a, b) for a, b in zip((com, force, moment), dyn.whole_body_wrench(body, ph.kin)))
    lateral = np.cross(np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]))[None].repeat(len(com), 0)
    pts, w = ph.contact_points_m, ph.contact_weights
    solve, solved = np.linalg.solve, []
    monkeypatch.setattr(np.linalg, "solve", lambda a, b: solved.append(len(a)) or solve(a, b))
    forces, residual = dyn.contact_wrenches(pts, w, com, force, moment, 0.8, lateral_axis=lateral)
    monkeypatch.setattr(np.linalg, "solve", solve)
    # several rounds, the later ones on fewer frames than the batch
    assert len(solved) >= 2 and solved[0] == len(com) and solved[1] < len(com)
    for i in range(0, len(com), 7):
        f_i, r_i = dyn.contact_wrenches(pts[i : i + 1], w[i : i + 1], com[i : i + 1], force[i : i + 1],
                                        moment[i : i + 1], 0.8, lateral_axis=lateral[i : i + 1])  # fmt: skip
        assert np.array_equal(f_i[0], forces[i]) and np.array_equal(r_i[0], residual[i]), i
