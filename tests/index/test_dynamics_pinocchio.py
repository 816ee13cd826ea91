"""Our inverse dynamics (index/dynamics.py) against Pinocchio's rnea.

The reference models and conversions live in tools/pinocchio_reference.py
(the package never imports Pinocchio). Three checks:

* real clips (walk, hop, lie-down): a 6-DoF-joint Pinocchio tree driven by
  OUR SegmentKinematics must first reproduce them (forward kinematics), then
  its rnea with our contact forces as fext must give our joint torques, joint
  forces and root residual;
* the spherical-joint tree (the body model exactly) in random rigid states
  and in the states of the real clips (our rotations and angular rates):
  our segment_kinematics on Pinocchio's exact derivatives, then newton_euler,
  vs rnea;
* an analytic case (standing still, rest pose) and a sensitivity check (the
  comparison notices a 5 % inertia error and a contact on the wrong segment).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio", reason="Pinocchio (extra 'reference') not installed")

from torquematch.index import body as B  # noqa: E402
from torquematch.index import dynamics as dyn  # noqa: E402

from ..conftest import REPO  # noqa: E402

_spec = importlib.util.spec_from_file_location("pinocchio_reference", REPO / "tools" / "pinocchio_reference.py")
ref = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("pinocchio_reference", ref)  # dataclasses look their module up
_spec.loader.exec_module(ref)

FK_TOL = 1e-9  # SI units, absolute
REL_TOL = 1e-6  # relative to the largest torque / force of the clip

_CACHE: dict[str, tuple] = {}


def _physics(path) -> tuple:
    key = str(path)
    if key not in _CACHE:
        _CACHE[key] = ref.physics_of(path)
    return _CACHE[key]


def _clip(name: str, sample_dir, request) -> object:
    if name == "lie_down":
        shared = request.getfixturevalue("shared_data")
        return shared / "hdm05" / "HDM_bd_lieDownFloor_001_120.amc"
    return {
        "walk": sample_dir / "cmu" / "02_01.bvh",
        "hop": sample_dir / "hdm05" / "HDM_bd_hopBothLegs1hops_005_120.amc",
    }[name]


@pytest.mark.parametrize("name", ["walk", "hop", "lie_down"])
def test_real_clip_torques_match_rnea(name, sample_dir, request):
    body, phys = _physics(_clip(name, sample_dir, request))
    assert phys.kin.rotation.shape[0] >= 15
    rep = ref.check_physics(body, phys)
    # The Pinocchio tree must move exactly as our segments before its torques mean anything.
    for what, err in rep.fk.items():
        assert err < FK_TOL, f"{name}: forward kinematics {what} off by {err:.3g}"
    # Contacts must actually load the model (otherwise fext would be untested).
    assert phys.contact_forces_n[..., 1].sum(axis=1).max() > 0.5 * body.mass_kg * 9.81
    assert rep.max_torque_nm > 10.0
    assert rep.torque_rel < REL_TOL, f"{name}: joint torques differ by {rep.torque_rel:.3g} of max"
    assert rep.force_rel < REL_TOL, f"{name}: joint forces differ by {rep.force_rel:.3g} of max"
    assert rep.root_rel < REL_TOL, f"{name}: root residual differs by {rep.root_rel:.3g}"


@pytest.mark.parametrize("name", ["walk", "hop", "lie_down"])
def test_real_clip_made_rigid_spherical_tree(name, sample_dir, request):
    """The spherical tree in the states of the clip (our orientations and
    angular rates, converted exactly), its rigid kinematics fed to our
    segment_kinematics and newton_euler with our contact forces."""
    body, phys = _physics(_clip(name, sample_dir, request))
    rep = ref.check_rigid_replay(body, phys)
    for what, err in rep.kin_err.items():
        assert err < FK_TOL * 10, f"{name}: segment_kinematics {what} off by {err:.3g}"
    assert rep.torque_rel < REL_TOL, f"{name}: joint torques differ by {rep.torque_rel:.3g} of max"
    assert rep.force_rel < REL_TOL
    assert rep.root_rel < REL_TOL


def test_random_rigid_states_spherical_tree(sample_dir):
    body, _ = _physics(_clip("hop", sample_dir, None))
    rep = ref.check_synthetic(body, n=40, seed=1)
    for what, err in rep.kin_err.items():
        assert err < FK_TOL * 10, f"segment_kinematics {what} off by {err:.3g}"
    assert rep.torque_rel < REL_TOL
    assert rep.force_rel < REL_TOL
    assert rep.root_rel < REL_TOL


def test_standing_still_rest_pose(sample_dir):
    """Rest pose, at rest, no contacts: the hip carries the leg's weight, the
    root needs the whole body weight, and Pinocchio agrees at every joint."""
    body, _ = _physics(_clip("hop", sample_dir, None))
    model = ref.spherical_model(body)
    q = pin.neutral(model)[None]
    q[0, :3] = [0.0, 1.0, 0.0]
    q[0, 3:7] = pin.Quaternion(body.r_align[0]).coeffs()  # root frame = its rest segment frame
    zeros = np.zeros((1, model.nv))
    pk = ref.pinocchio_kinematics(model, body, q, zeros, zeros)
    kin = dyn.segment_kinematics(body, pk.landmark_d, pk.rotation_d)
    # Rest pose: every segment frame is its r_align.
    np.testing.assert_allclose(kin.rotation[0], body.r_align, atol=1e-12)
    n_pts = len(dyn.CONTACT_SEGMENTS)
    jf, jt, res = dyn.newton_euler(body, kin, np.zeros((1, n_pts, 3)), np.zeros((1, n_pts, 3)))
    g = 9.81
    leg = [B.SEGMENTS.index(s) for s in ("l_thigh", "l_shank", "l_foot")]
    hip = B.JOINTS.index("l_hip")
    np.testing.assert_allclose(jf[0, hip], [0.0, g * body.segment_mass_kg[leg].sum(), 0.0], atol=1e-9)
    com = kin.com_m[0, leg]
    moment = np.cross(com - kin.landmarks_m[0, ref.PROX[leg[0]]], body.segment_mass_kg[leg, None] * [0, g, 0]).sum(0)
    np.testing.assert_allclose(jt[0, hip], moment, atol=1e-9)  # balances gravity about the hip
    np.testing.assert_allclose(res[0, :3], [0.0, g * body.mass_kg, 0.0], atol=1e-9)
    tau, _ = ref.rnea_spherical(
        model, pk, q, zeros, zeros, np.zeros((1, n_pts, 3)), np.zeros((1, n_pts, 3)), dyn.CONTACT_SEGMENTS
    )
    ours = ref.ours_in_body_frames(kin, jf, jt, res)
    np.testing.assert_allclose(tau[0, 6:].reshape(-1, 3), ours[0, 1:, 3:], atol=1e-9)
    np.testing.assert_allclose(tau[0, :6], ours[0, 0], atol=1e-9)


def test_comparison_detects_errors(sample_dir, request):
    """The check is not vacuous: a 5 % inertia error on our side, or a
    contact force put on the wrong segment, shows up far above tolerance."""
    body, phys = _physics(_clip("hop", sample_dir, request))
    kin = phys.kin
    chk = ref.run_free(body, kin, phys.contact_points_m, phys.contact_forces_n, dyn.CONTACT_SEGMENTS)
    theirs = chk.tau.reshape(-1, len(B.SEGMENTS), 6)

    def rel(jf, jt, res):
        ours = ref.ours_in_body_frames(kin, jf, jt, res)
        return np.abs(theirs[:, 1:, 3:] - ours[:, 1:, 3:]).max() / np.abs(ours[:, 1:, 3:]).max()

    exact = rel(*dyn.newton_euler(body, kin, phys.contact_points_m, phys.contact_forces_n))
    assert exact < REL_TOL
    heavy = dataclasses.replace(body, inertia_kgm2=body.inertia_kgm2 * 1.05)
    assert rel(*dyn.newton_euler(heavy, kin, phys.contact_points_m, phys.contact_forces_n)) > 1e3 * REL_TOL
    wrong = dyn.CONTACT_SEGMENTS.copy()
    foot = B.SEGMENTS.index("l_foot")
    wrong[wrong == foot] = B.SEGMENTS.index("l_shank")
    assert phys.contact_forces_n[:, wrong != dyn.CONTACT_SEGMENTS].any()
    assert rel(*dyn.newton_euler(body, kin, phys.contact_points_m, phys.contact_forces_n, wrong)) > 1e3 * REL_TOL
