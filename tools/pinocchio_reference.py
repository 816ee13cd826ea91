"""Independent inverse dynamics with Pinocchio, to cross-check index/dynamics.py.

Needs the optional extra ``reference`` (pip package ``pin``); the package never
imports this file. Reference code, not batch code: it loops over frames in
Python on purpose (one ``pin.rnea`` call per frame, no shared formulas with
``index.dynamics``).

Two Pinocchio models of the 16-segment body (``index.body``), body frame of
every segment = its anatomical segment frame with the origin at its proximal
landmark (the joint; the pelvis for the root):

* ``spherical_model(body)``: a free-flyer root (lower trunk) and a
  ``JointModelSpherical`` at each of the 15 joints, joint placements from the
  rest-pose landmarks, each body with our mass, COM (``com_fraction`` along
  proximal -> distal) and principal inertia (diagonal in the segment frame).
  This is the rigid body model our code assumes.
* ``free_model()``: the same tree with a 6-DoF (free-flyer) joint at every
  joint. Our kinematics come from smoothed landmarks and driver rotations, so
  joint centres move by millimetres in their parent's frame (clavicles, spine
  landmarks, filter); a spherical tree cannot reproduce that motion exactly,
  a 6-DoF tree can. The joint "torque" of a 6-DoF joint is the whole wrench
  the parent transmits at the joint centre, in the child frame: its angular
  half is exactly what a spherical joint would report, its linear half is the
  joint force. Body COM levers follow the data frame by frame.

``check_clip(path)`` drives ``free_model`` with OUR ``SegmentKinematics`` and
contact forces from ``features.batch_physics`` and returns the disagreement;
``rigid_gap(path)`` drives ``spherical_model`` with the exact conversion of our
segment rotations and angular rates and reports how far the non-rigidity of
the data moves the torques (a model question, not an implementation check).

Usage: pinocchio_reference.py [CLIP ...]   (default: the sample walk, hop and
jog plus a shared lie-down clip when present)
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from torquematch.index import body as B  # noqa: E402
from torquematch.index import dynamics as dyn  # noqa: E402

GRAVITY_M_S2 = np.array([0.0, -9.81, 0.0])
_LM = {n: i for i, n in enumerate(B.LANDMARK_NAMES)}
PROX = np.array([_LM[p] for p, _ in B.SEGMENT_ENDPOINTS])
DIST = np.array([_LM[d] for _, d in B.SEGMENT_ENDPOINTS])
N_SEG = len(B.SEGMENTS)


def _set_gravity(model: pin.Model) -> None:
    model.gravity = pin.Motion(GRAVITY_M_S2.copy(), np.zeros(3))


def rest_levers(body: B.BodyModel) -> np.ndarray:
    """(S, 3) COM of every segment in its body frame (origin at the proximal
    landmark), from the rest landmarks, m."""
    rest = body.rest_landmarks_m
    com_world = body.com_fraction[:, None] * (rest[DIST] - rest[PROX])
    return np.einsum("sji,sj->si", body.r_align, com_world)


def spherical_model(body: B.BodyModel) -> pin.Model:
    """Free-flyer root + 15 spherical joints; joint id of segment s is s + 1."""
    model = pin.Model()
    _set_gravity(model)
    rest = body.rest_landmarks_m
    levers = rest_levers(body)
    for s in range(N_SEG):
        p = int(B.SEGMENT_PARENTS[s])
        if p < 0:
            jid = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), B.SEGMENTS[s])
        else:
            rp = body.r_align[p]
            placement = pin.SE3(rp.T @ body.r_align[s], rp.T @ (rest[PROX[s]] - rest[PROX[p]]))
            jid = model.addJoint(p + 1, pin.JointModelSpherical(), placement, B.SEGMENTS[s])
        assert jid == s + 1
        model.appendBodyToJoint(
            jid,
            pin.Inertia(float(body.segment_mass_kg[s]), levers[s], np.diag(body.inertia_kgm2[s])),
            pin.SE3.Identity(),
        )
    return model


def free_model(body: B.BodyModel) -> pin.Model:
    """The same tree with a free-flyer (6-DoF) joint at every joint, identity
    placements (the configuration carries the whole relative pose). Inertias
    get the rest levers; ``check_clip`` replaces them frame by frame."""
    model = pin.Model()
    _set_gravity(model)
    levers = rest_levers(body)
    for s in range(N_SEG):
        p = int(B.SEGMENT_PARENTS[s])
        jid = model.addJoint(p + 1, pin.JointModelFreeFlyer(), pin.SE3.Identity(), B.SEGMENTS[s])
        assert jid == s + 1
        model.appendBodyToJoint(
            jid,
            pin.Inertia(float(body.segment_mass_kg[s]), levers[s], np.diag(body.inertia_kgm2[s])),
            pin.SE3.Identity(),
        )
    return model


def _fext(
    model: pin.Model,
    rot: np.ndarray,
    origin: np.ndarray,
    segments: np.ndarray,
    points_m: np.ndarray,
    forces_n: np.ndarray,
) -> list:
    """Contact forces (world, at world points) as Pinocchio local joint forces.

    rot (S, 3, 3), origin (S, 3) body frames of one frame; points/forces (P, 3)."""
    fext = [pin.Force.Zero() for _ in range(model.njoints)]
    for p, s in enumerate(segments):
        f_w = forces_n[p]
        m_w = np.cross(points_m[p] - origin[s], f_w)
        fext[int(s) + 1] += pin.Force(rot[s].T @ f_w, rot[s].T @ m_w)
    return fext


# --------------------------------------------------------------------------
# Synthetic rigid motion: Pinocchio state -> our SegmentKinematics inputs
# --------------------------------------------------------------------------


def random_states(model: pin.Model, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n independent random (q, v, a) of ``spherical_model``: random
    orientations, angular rates ~ 2 rad/s, accelerations ~ 20 rad/s^2, root
    speeds ~ 1 m/s and accelerations ~ 10 m/s^2."""
    qs = np.array([pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq)) for _ in range(n)])
    vs = 2.0 * rng.standard_normal((n, model.nv))
    acc = 20.0 * rng.standard_normal((n, model.nv))
    vs[:, :3] *= 0.5
    acc[:, :3] *= 0.5
    return qs, vs, acc


def _landmark_owner(body: B.BodyModel) -> tuple[np.ndarray, np.ndarray]:
    """Segment each landmark is fixed on, and its offset in that body frame:
    the proximal landmark of a segment (its joint), else the distal end of a
    leaf segment."""
    rest = body.rest_landmarks_m
    owner = np.full(len(B.LANDMARK_NAMES), -1)
    offset = np.zeros((len(B.LANDMARK_NAMES), 3))
    for s in range(N_SEG):
        owner[PROX[s]] = s
    for s in range(N_SEG):
        if owner[DIST[s]] < 0:
            owner[DIST[s]] = s
            offset[DIST[s]] = body.r_align[s].T @ (rest[DIST[s]] - rest[PROX[s]])
    assert np.all(owner >= 0)
    return owner, offset


@dataclass
class PinKinematics:
    """World kinematics of ``spherical_model`` states (n frames).

    rotation (n, S, 3, 3); origin_m (n, S, 3); omega, alpha (n, S, 3);
    com_m, com_vel_m_s, com_acc_m_s2 (n, S, 3) classical COM kinematics;
    landmark_d (3, n, L, 3) landmark position / velocity / classical
    acceleration; rotation_d (3, n, S, 3, 3) R, dR/dt, d2R/dt2.
    """

    rotation: np.ndarray
    origin_m: np.ndarray
    omega: np.ndarray
    alpha: np.ndarray
    com_m: np.ndarray
    com_vel_m_s: np.ndarray
    com_acc_m_s2: np.ndarray
    landmark_d: np.ndarray
    rotation_d: np.ndarray


def _point_kinematics(frame: pin.SE3, vel: pin.Motion, acc: pin.Motion, local: np.ndarray) -> tuple:
    """World position, velocity, classical acceleration of a body point given
    in the body frame, through Pinocchio's own frame change."""
    shift = pin.SE3(np.eye(3), local)
    v_p = shift.actInv(vel)
    a_p = shift.actInv(acc)
    rot = frame.rotation
    pos = frame.act(local)
    return pos, rot @ v_p.linear, rot @ (a_p.linear + np.cross(v_p.angular, v_p.linear))


def pinocchio_kinematics(
    model: pin.Model, body: B.BodyModel, qs: np.ndarray, vs: np.ndarray, acc: np.ndarray
) -> PinKinematics:
    """Forward kinematics of n states of ``spherical_model`` (gravity-free
    accelerations), in our world-array layout."""
    data = model.createData()
    owner, offset = _landmark_owner(body)
    levers = np.array([model.inertias[s + 1].lever for s in range(N_SEG)])
    n, n_lm = len(qs), len(B.LANDMARK_NAMES)
    out = {k: np.zeros((n, N_SEG, 3)) for k in ("origin", "omega", "alpha", "com", "cv", "ca")}
    rot = np.zeros((n, N_SEG, 3, 3))
    lmd = np.zeros((3, n, n_lm, 3))
    for i in range(n):
        pin.forwardKinematics(model, data, qs[i], vs[i], acc[i])
        for s in range(N_SEG):
            m_s, v_s, a_s = data.oMi[s + 1], data.v[s + 1], data.a[s + 1]
            rot[i, s] = m_s.rotation
            out["origin"][i, s] = m_s.translation
            out["omega"][i, s] = m_s.rotation @ v_s.angular
            out["alpha"][i, s] = m_s.rotation @ a_s.angular
            out["com"][i, s], out["cv"][i, s], out["ca"][i, s] = _point_kinematics(m_s, v_s, a_s, levers[s])
        for lm in range(n_lm):
            s = int(owner[lm])
            pk = _point_kinematics(data.oMi[s + 1], data.v[s + 1], data.a[s + 1], offset[lm])
            for d in range(3):
                lmd[d, i, lm] = pk[d]
    w_hat = _skew(out["omega"])
    a_hat = _skew(out["alpha"])
    rot_d = np.stack([rot, w_hat @ rot, (a_hat + w_hat @ w_hat) @ rot])
    return PinKinematics(rot, out["origin"], out["omega"], out["alpha"], out["com"], out["cv"], out["ca"], lmd, rot_d)


def _skew(v: np.ndarray) -> np.ndarray:
    m = np.zeros(v.shape[:-1] + (3, 3))
    m[..., 0, 1], m[..., 0, 2], m[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    m[..., 1, 0], m[..., 2, 0], m[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return m


def rnea_spherical(
    model: pin.Model,
    pk: PinKinematics,
    qs: np.ndarray,
    vs: np.ndarray,
    acc: np.ndarray,
    points_m: np.ndarray,
    forces_n: np.ndarray,
    segments: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Pinocchio inverse dynamics of ``spherical_model`` states with contact forces.

    Returns tau (n, nv) (root 6: force, moment at the pelvis in the root
    frame; then 3 per joint: torque at the joint centre in the child frame)
    and joint_force_local (n, S, 3): force the parent transmits, body frame."""
    data = model.createData()
    n = len(qs)
    tau = np.zeros((n, model.nv))
    jf = np.zeros((n, N_SEG, 3))
    for i in range(n):
        fext = _fext(model, pk.rotation[i], pk.origin_m[i], segments, points_m[i], forces_n[i])
        tau[i] = pin.rnea(model, data, qs[i], vs[i], acc[i], fext)
        for s in range(N_SEG):
            jf[i, s] = data.f[s + 1].linear
    return tau, jf


# --------------------------------------------------------------------------
# Our kinematics -> 6-DoF tree state (exact conversion)
# --------------------------------------------------------------------------


@dataclass
class FreeState:
    """Per-frame state of ``free_model`` equivalent to a SegmentKinematics.

    q (n, 7 S), v (n, 6 S), a (n, 6 S); levers_m (n, S, 3) COM in each body
    frame, m; origin_m (n, S, 3) body frame origins (proximal landmarks),
    world; body_v, body_a (n, S, 6): the body-frame spatial velocities /
    accelerations [linear, angular] the conversion aimed at."""

    q: np.ndarray
    v: np.ndarray
    a: np.ndarray
    levers_m: np.ndarray
    origin_m: np.ndarray
    body_v: np.ndarray
    body_a: np.ndarray


def free_state(kin: dyn.SegmentKinematics) -> FreeState:
    """Exact (q, v, a) of ``free_model`` whose bodies move as our segments.

    Body frame s: orientation ``kin.rotation``, origin the segment's proximal
    landmark. The body is rigid in Pinocchio, so the origin's velocity and
    acceleration are those of the body point there, derived from OUR COM
    velocity / acceleration and angular rates (v_o = v_c - w x r,
    a_o = a_c - alpha x r - w x (w x r), r = com - origin); the body-frame
    spatial acceleration is R^T (a_o - w x v_o) (linear) and R^T alpha. Joint
    quantities are relative: v_J = V_s - X V_p, a_J = A_s - X A_p - V_s x v_J
    (Pinocchio's recursion for a joint with S = identity and c = 0)."""
    rot = kin.rotation
    n = rot.shape[0]
    origin = kin.landmarks_m[:, PROX]
    r = kin.com_m - origin
    w, al = kin.omega_rad_s, kin.alpha_rad_s2
    v_o = kin.com_vel_m_s - np.cross(w, r)
    a_o = kin.com_acc_m_s2 - np.cross(al, r) - np.cross(w, np.cross(w, r))
    rt = np.swapaxes(rot, -1, -2)
    body_v = np.concatenate([np.einsum("nsij,nsj->nsi", rt, v_o), np.einsum("nsij,nsj->nsi", rt, w)], -1)
    body_a = np.concatenate(
        [np.einsum("nsij,nsj->nsi", rt, a_o - np.cross(w, v_o)), np.einsum("nsij,nsj->nsi", rt, al)], -1
    )
    levers = np.einsum("nsij,nsj->nsi", rt, r)
    q = np.zeros((n, 7 * N_SEG))
    v = np.zeros((n, 6 * N_SEG))
    a = np.zeros((n, 6 * N_SEG))
    for i in range(n):
        frames = [pin.SE3(orthogonal(rot[i, s]), origin[i, s]) for s in range(N_SEG)]
        vel = [pin.Motion(body_v[i, s]) for s in range(N_SEG)]
        accel = [pin.Motion(body_a[i, s]) for s in range(N_SEG)]
        for s in range(N_SEG):
            p = int(B.SEGMENT_PARENTS[s])
            if p < 0:
                rel, v_j, a_j = frames[s], vel[s], accel[s]
            else:
                rel = frames[p].inverse() * frames[s]
                v_j = vel[s] - rel.actInv(vel[p])
                a_j = accel[s] - rel.actInv(accel[p]) - vel[s].cross(v_j)
            q[i, 7 * s : 7 * s + 7] = pin.SE3ToXYZQUAT(rel)
            v[i, 6 * s : 6 * s + 6] = v_j.vector
            a[i, 6 * s : 6 * s + 6] = a_j.vector
    return FreeState(q, v, a, levers, origin, body_v, body_a)


def orthogonal(r: np.ndarray) -> np.ndarray:
    """Re-orthonormalize a rotation matrix at machine precision (Pinocchio
    checks SE3 rotations loosely; quaternions want exact ones)."""
    u, _, vt = np.linalg.svd(r)
    return u @ vt


@dataclass
class FreeCheck:
    """Forward-kinematics residuals of a FreeState (max abs, SI units) and
    the rnea output: tau (n, 6 S): per segment the wrench [force N, moment
    N m about the proximal landmark] transmitted by the parent (by the
    'actuator' for the root), in the body frame."""

    fk_pose: float
    fk_com_vel: float
    fk_com_acc: float
    fk_omega: float
    fk_alpha: float
    tau: np.ndarray


def run_free(
    body: B.BodyModel, kin: dyn.SegmentKinematics, points_m: np.ndarray, forces_n: np.ndarray, segments: np.ndarray
) -> FreeCheck:
    """Drive ``free_model`` with our kinematics: check its forward kinematics
    against ours, then inverse dynamics with our contact forces as fext."""
    model = free_model(body)
    data = model.createData()
    st = free_state(kin)
    n = kin.rotation.shape[0]
    err = dict(pose=0.0, cv=0.0, ca=0.0, w=0.0, al=0.0)
    tau = np.zeros((n, model.nv))
    for i in range(n):
        for s in range(N_SEG):
            model.inertias[s + 1] = pin.Inertia(
                float(body.segment_mass_kg[s]), st.levers_m[i, s], np.diag(body.inertia_kgm2[s])
            )
        pin.forwardKinematics(model, data, st.q[i], st.v[i], st.a[i])
        for s in range(N_SEG):
            m_s, v_s, a_s = data.oMi[s + 1], data.v[s + 1], data.a[s + 1]
            err["pose"] = max(
                err["pose"],
                np.abs(m_s.rotation - kin.rotation[i, s]).max(),
                np.abs(m_s.translation - st.origin_m[i, s]).max(),
            )
            _, cv, ca = _point_kinematics(m_s, v_s, a_s, st.levers_m[i, s])
            err["cv"] = max(err["cv"], np.abs(cv - kin.com_vel_m_s[i, s]).max())
            err["ca"] = max(err["ca"], np.abs(ca - kin.com_acc_m_s2[i, s]).max())
            err["w"] = max(err["w"], np.abs(m_s.rotation @ v_s.angular - kin.omega_rad_s[i, s]).max())
            err["al"] = max(err["al"], np.abs(m_s.rotation @ a_s.angular - kin.alpha_rad_s2[i, s]).max())
        fext = _fext(model, kin.rotation[i], st.origin_m[i], segments, points_m[i], forces_n[i])
        tau[i] = pin.rnea(model, data, st.q[i], st.v[i], st.a[i], fext)
    return FreeCheck(err["pose"], err["cv"], err["ca"], err["w"], err["al"], tau)


def ours_in_body_frames(kin: dyn.SegmentKinematics, jf: np.ndarray, jt: np.ndarray, root_res: np.ndarray) -> np.ndarray:
    """Our newton_euler output as (n, S, 6) wrenches comparable to Pinocchio's:
    per segment [force, moment about its proximal landmark] in its body frame;
    segment 0 is the root residual (ours is about the root COM: shifted)."""
    rt = np.swapaxes(kin.rotation, -1, -2)
    n = kin.rotation.shape[0]
    force = np.zeros((n, N_SEG, 3))
    moment = np.zeros((n, N_SEG, 3))
    force[:, 1:] = jf[:, B.JOINT_CHILD_SEGMENT - 1]
    moment[:, 1:] = jt[:, B.JOINT_CHILD_SEGMENT - 1]
    force[:, 0] = root_res[:, :3]
    lever = kin.com_m[:, 0] - kin.landmarks_m[:, PROX[0]]
    moment[:, 0] = root_res[:, 3:] + np.cross(lever, root_res[:, :3])
    return np.concatenate([np.einsum("nsij,nsj->nsi", rt, force), np.einsum("nsij,nsj->nsi", rt, moment)], -1)


@dataclass
class ClipReport:
    """Disagreement of ours vs Pinocchio on one clip.

    torque_rel : max |moment difference| / max |moment| over joints and frames
    force_rel : the same for joint forces; root_rel : root residual wrench
    difference over body weight (force) and the largest joint torque (moment)
    fk_* : forward-kinematics reproduction of our kinematics (max abs, SI)
    """

    path: str
    frames: int
    max_torque_nm: float
    max_force_n: float
    torque_rel: float
    force_rel: float
    root_rel: float
    fk: dict


def check_physics(body: B.BodyModel, phys) -> ClipReport:
    """Compare a ``features.Physics`` (our kinematics, contacts, torques) with
    Pinocchio's rnea driven by the same kinematics and contact forces."""
    kin = phys.kin
    segments = dyn.CONTACT_SEGMENTS
    jf, jt, res = dyn.newton_euler(body, kin, phys.contact_points_m, phys.contact_forces_n, segments)
    # The body rebuilt by physics_of must be the one batch_physics used.
    same = max(np.abs(jt - phys.joint_torques_world_nm).max(), np.abs(jf - phys.joint_forces_n).max())
    if same > 1e-9 * max(1.0, np.abs(phys.joint_torques_world_nm).max()):
        raise RuntimeError(f"body model differs from the one batch_physics used ({same:.3g})")
    ours = ours_in_body_frames(kin, phys.joint_forces_n, phys.joint_torques_world_nm, res)
    chk = run_free(body, kin, phys.contact_points_m, phys.contact_forces_n, segments)
    theirs = chk.tau.reshape(-1, N_SEG, 6)
    diff = theirs - ours
    max_t = float(np.linalg.norm(ours[:, 1:, 3:], axis=-1).max())
    max_f = float(np.linalg.norm(ours[:, 1:, :3], axis=-1).max())
    weight = float(body.mass_kg * 9.81)
    return ClipReport(
        path="",
        frames=int(kin.rotation.shape[0]),
        max_torque_nm=max_t,
        max_force_n=max_f,
        torque_rel=float(np.linalg.norm(diff[:, 1:, 3:], axis=-1).max() / max_t),
        force_rel=float(np.linalg.norm(diff[:, 1:, :3], axis=-1).max() / max_f),
        root_rel=float(
            max(
                np.linalg.norm(diff[:, 0, :3], axis=-1).max() / weight,
                np.linalg.norm(diff[:, 0, 3:], axis=-1).max() / max_t,
            )
        ),
        fk=dict(
            pose=chk.fk_pose, com_vel=chk.fk_com_vel, com_acc=chk.fk_com_acc, omega=chk.fk_omega, alpha=chk.fk_alpha
        ),
    )


@dataclass
class SyntheticReport:
    """Ours vs Pinocchio on random rigid states of ``spherical_model``.

    kin_err : max abs difference of our ``segment_kinematics`` (fed with the
        exact landmark and rotation derivatives of the Pinocchio motion) from
        Pinocchio's COM position / velocity / acceleration, omega, alpha
    torque_rel, force_rel, root_rel : as ClipReport
    """

    kin_err: dict
    torque_rel: float
    force_rel: float
    root_rel: float


def check_synthetic(body: B.BodyModel, n: int = 50, seed: int = 0, force_scale_n: float = 300.0) -> SyntheticReport:
    """Random rigid motion of the spherical tree, random contact forces at
    our contact points: our segment_kinematics + newton_euler vs pin.rnea."""
    rng = np.random.default_rng(seed)
    model = spherical_model(body)
    qs, vs, acc = random_states(model, n, rng)
    return check_rigid_states(body, model, qs, vs, acc, rng=rng, force_scale_n=force_scale_n)


def check_rigid_replay(body: B.BodyModel, phys) -> SyntheticReport:
    """A real clip made rigid: the spherical tree in the states of our data
    (``spherical_state``: our orientations, angular rates, pelvis motion),
    its exact kinematics fed to our segment_kinematics + newton_euler with
    our contact forces at our contact points, vs pin.rnea."""
    model = spherical_model(body)
    q, v, a = spherical_state(body, phys.kin)
    return check_rigid_states(body, model, q, v, a, points_m=phys.contact_points_m, forces_n=phys.contact_forces_n)


def check_rigid_states(
    body: B.BodyModel,
    model: pin.Model,
    qs: np.ndarray,
    vs: np.ndarray,
    acc: np.ndarray,
    points_m: np.ndarray | None = None,
    forces_n: np.ndarray | None = None,
    rng: np.random.Generator | None = None,
    force_scale_n: float = 300.0,
) -> SyntheticReport:
    """Ours vs rnea on given states of ``spherical_model``; contact forces
    given (world, at world points), or random at our contact points."""
    n = len(qs)
    pk = pinocchio_kinematics(model, body, qs, vs, acc)
    kin = dyn.segment_kinematics(body, pk.landmark_d, pk.rotation_d)
    kin_err = dict(
        rotation=float(np.abs(kin.rotation - pk.rotation).max()),
        com=float(np.abs(kin.com_m - pk.com_m).max()),
        com_vel=float(np.abs(kin.com_vel_m_s - pk.com_vel_m_s).max()),
        com_acc=float(np.abs(kin.com_acc_m_s2 - pk.com_acc_m_s2).max()),
        omega=float(np.abs(kin.omega_rad_s - pk.omega).max()),
        alpha=float(np.abs(kin.alpha_rad_s2 - pk.alpha).max()),
    )
    if forces_n is None:
        rng = rng or np.random.default_rng(0)
        points_m, _ = dyn.contact_points(kin.landmarks_m, kin.landmarks_vel_m_s)
        forces_n = force_scale_n * rng.standard_normal(points_m.shape)
    jf, jt, res = dyn.newton_euler(body, kin, points_m, forces_n, dyn.CONTACT_SEGMENTS)
    ours = ours_in_body_frames(kin, jf, jt, res)
    tau, jf_pin = rnea_spherical(model, pk, qs, vs, acc, points_m, forces_n, dyn.CONTACT_SEGMENTS)
    theirs_m = tau[:, 6:].reshape(n, N_SEG - 1, 3)
    max_t = float(np.linalg.norm(ours[:, 1:, 3:], axis=-1).max())
    max_f = float(np.linalg.norm(ours[:, 1:, :3], axis=-1).max())
    return SyntheticReport(
        kin_err=kin_err,
        torque_rel=float(np.linalg.norm(theirs_m - ours[:, 1:, 3:], axis=-1).max() / max_t),
        force_rel=float(np.linalg.norm(jf_pin[:, 1:] - ours[:, 1:, :3], axis=-1).max() / max_f),
        root_rel=float(
            max(
                np.linalg.norm(tau[:, :3] - ours[:, 0, :3], axis=-1).max() / max_f,
                np.linalg.norm(tau[:, 3:6] - ours[:, 0, 3:], axis=-1).max() / max_t,
            )
        ),
    )


def spherical_state(body: B.BodyModel, kin: dyn.SegmentKinematics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q, v, a) of ``spherical_model`` from our kinematics: root from the
    pelvis frame (as ``free_state``), joints from relative rotations and
    v_J = R_s^T (w_s - w_p), a_J = R_s^T (alpha_s - alpha_p) - (R_s^T w_s) x v_J."""
    st = free_state(kin)
    rot = kin.rotation
    rt = np.swapaxes(rot, -1, -2)
    n = rot.shape[0]
    q = np.zeros((n, 7 + 4 * (N_SEG - 1)))
    v = np.zeros((n, 6 + 3 * (N_SEG - 1)))
    a = np.zeros_like(v)
    q[:, :7], v[:, :6], a[:, :6] = st.q[:, :7], st.v[:, :6], st.a[:, :6]
    for s in range(1, N_SEG):
        p = int(B.SEGMENT_PARENTS[s])
        place = body.r_align[p].T @ body.r_align[s]
        w_loc = np.einsum("nij,nj->ni", rt[:, s], kin.omega_rad_s[:, s])
        v_j = np.einsum("nij,nj->ni", rt[:, s], kin.omega_rad_s[:, s] - kin.omega_rad_s[:, p])
        a_j = np.einsum("nij,nj->ni", rt[:, s], kin.alpha_rad_s2[:, s] - kin.alpha_rad_s2[:, p]) - np.cross(w_loc, v_j)
        for i in range(n):
            rel = place.T @ rt[i, p] @ rot[i, s]
            q[i, 7 + 4 * (s - 1) : 7 + 4 * s] = pin.Quaternion(orthogonal(rel)).coeffs()
        v[:, 6 + 3 * (s - 1) : 6 + 3 * s] = v_j
        a[:, 6 + 3 * (s - 1) : 6 + 3 * s] = a_j
    return q, v, a


def _rigid_com(
    model: pin.Model,
    q: np.ndarray,
    v: np.ndarray,
    a: np.ndarray,
    levers: np.ndarray,
    kin: dyn.SegmentKinematics,
    what: str,
) -> np.ndarray:
    """(n, S, 3) rigid-tree COM velocity or acceleration minus ours."""
    data = model.createData()
    out = np.zeros((q.shape[0], N_SEG, 3))
    ours = kin.com_vel_m_s if what == "vel" else kin.com_acc_m_s2
    for i in range(q.shape[0]):
        pin.forwardKinematics(model, data, q[i], v[i], a[i])
        for s in range(N_SEG):
            pk = _point_kinematics(data.oMi[s + 1], data.v[s + 1], data.a[s + 1], levers[s])
            out[i, s] = pk[1 if what == "vel" else 2] - ours[i, s]
    return out


def rigid_gap(body: B.BodyModel, phys, skip_frames: int = 0) -> dict:
    """How far the rigid spherical tree, driven by our segment orientations and
    angular rates (the root by its pelvis frame), is from our kinematics and
    torques: max COM velocity / acceleration gap (m/s, m/s^2), max |torque
    difference| / max |torque| over joints and frames. Diagnostic only: the
    data are not rigid (joint centres slide mm in their parents' frames).
    ``skip_frames`` leaves out that many frames at each end (edge fits, the
    T-pose blend at the start of the CMU BVH conversions)."""
    kin = phys.kin
    model = spherical_model(body)
    data = model.createData()
    q, v, a = spherical_state(body, kin)
    levers = rest_levers(body)
    n = q.shape[0]
    torques = np.zeros((n, N_SEG - 1, 3))
    for i in range(n):
        pin.forwardKinematics(model, data, q[i], v[i], a[i])
        rot = np.array([data.oMi[s + 1].rotation for s in range(N_SEG)])
        origin = np.array([data.oMi[s + 1].translation for s in range(N_SEG)])
        fext = _fext(model, rot, origin, dyn.CONTACT_SEGMENTS, phys.contact_points_m[i], phys.contact_forces_n[i])
        torques[i] = pin.rnea(model, data, q[i], v[i], a[i], fext)[6:].reshape(N_SEG - 1, 3)
    ours = np.einsum("nkji,nkj->nki", kin.rotation[:, B.JOINT_CHILD_SEGMENT], phys.joint_torques_world_nm)
    scale = float(np.linalg.norm(ours, axis=-1).max())
    keep = slice(skip_frames, n - skip_frames)
    cv_gap = float(np.linalg.norm(_rigid_com(model, q, v, a, levers, kin, "vel")[keep], axis=-1).max())
    ca_gap = float(np.linalg.norm(_rigid_com(model, q, v, a, levers, kin, "acc")[keep], axis=-1).max())
    gap = np.linalg.norm(torques - ours, axis=-1)[keep] / scale  # (n', K)
    per_joint = gap.max(axis=0)
    return dict(
        com_vel_gap=cv_gap,
        com_acc_gap=ca_gap,
        torque_rel=float(per_joint.max()),
        torque_rel_median=float(np.median(gap.max(axis=1))),
        per_joint={j: float(x) for j, x in zip(B.JOINTS, per_joint)},
    )


def physics_of(path: str | Path, config=None):
    """(BodyModel, Physics) of a motion file through the package's own path.

    ``batch_physics`` does not return its body model, so the body is rebuilt
    with the same (private) front end; ``check_physics`` verifies it is the
    same model by reproducing the Physics torques with it."""
    from torquematch.index import features as F
    from torquematch.index.io import load_motion

    config = config or F.FeatureConfig()
    motion = load_motion(path)
    phys = F.batch_physics(motion, config)
    if isinstance(getattr(phys, "body", None), B.BodyModel):
        return phys.body, phys
    m = F._prepare_motion(motion, config.rate_hz)
    front = F._Frontend(m.skeleton, config, m.up_axis, None)
    front.raw(m.local_rotations[:1], m.local_positions_m[:1])  # builds the body if it needs a frame
    return front.body, phys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("clips", nargs="*")
    ap.add_argument("--skip", type=int, default=0, help="frames left out at each end in the rigid-tree gap")
    args = ap.parse_args(argv)
    clips = args.clips or default_clips()
    for c in clips:
        body, phys = physics_of(c)
        syn = check_synthetic(body)
        print(
            f"{Path(c).name} synthetic rigid states: torque rel {syn.torque_rel:.2e}, force rel "
            f"{syn.force_rel:.2e}, root rel {syn.root_rel:.2e}, kinematics "
            f"{', '.join(f'{k} {v:.1e}' for k, v in syn.kin_err.items())}"
        )
        rr = check_rigid_replay(body, phys)
        print(
            f"{Path(c).name} clip made rigid, spherical tree: torque rel {rr.torque_rel:.2e}, force rel "
            f"{rr.force_rel:.2e}, root rel {rr.root_rel:.2e}, kinematics max "
            f"{max(rr.kin_err.values()):.1e}"
        )
        gap = rigid_gap(body, phys, args.skip)
        print(
            f"{Path(c).name} rigid spherical tree vs our data: COM vel gap {gap['com_vel_gap']:.3f} m/s, "
            f"COM acc gap {gap['com_acc_gap']:.2f} m/s^2, torque rel max {gap['torque_rel']:.3f} "
            f"median frame {gap['torque_rel_median']:.3f} "
            f"(worst {max(gap['per_joint'], key=gap['per_joint'].get)})"
        )
        body, phys = physics_of(c)
        rep = check_physics(body, phys)
        print(
            f"{Path(c).name}: {rep.frames} frames, max torque {rep.max_torque_nm:.1f} N m, "
            f"torque rel {rep.torque_rel:.2e}, force rel {rep.force_rel:.2e}, root rel {rep.root_rel:.2e}, "
            f"fk {', '.join(f'{k} {v:.1e}' for k, v in rep.fk.items())}"
        )
    return 0


def default_clips() -> list[str]:
    sample = REPO / "data" / "sample"
    clips = [
        sample / "cmu" / "02_01.bvh",
        sample / "hdm05" / "HDM_bd_hopBothLegs1hops_005_120.amc",
        sample / "hdm05" / "HDM_bd_jogLeftCircle4StepsRstart_001_120.amc",
        sample / "cmu" / "13_11.bvh",
        sample / "hdm05" / "HDM_dg_squat1Reps_033_120.amc",
    ]
    lie = REPO.parent / "shared" / "data" / "hdm05" / "HDM_bd_lieDownFloor_001_120.amc"
    if lie.exists():
        clips.append(lie)
    return [str(c) for c in clips]


if __name__ == "__main__":
    raise SystemExit(main())
