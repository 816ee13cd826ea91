"""Gait-cycle check of the inverse dynamics against textbook walking moments.

Per clip: peak sagittal knee / hip / ankle moments and hip frontal moments
(N m/kg), and optionally a figure of vertical GRF, centre of pressure along
the foot, and the sagittal moments over the stance phases of each foot.

Sign conventions (parent frame, x = body left, the flexion axis):
ankle +x = plantarflexion, knee -x = extension, hip +x = extension.

    .venv/bin/python tools/gait_moments.py [--plot docs/img/name.png] CLIP ...
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torquematch.index import dynamics as dyn  # noqa: E402
from torquematch.index.body import JOINTS, LANDMARK_NAMES  # noqa: E402
from torquematch.index.features import FeatureConfig, batch_physics  # noqa: E402
from torquematch.index.io import load_motion  # noqa: E402

_LM = {n: i for i, n in enumerate(LANDMARK_NAMES)}
_J = {n: i for i, n in enumerate(JOINTS)}


def sagittal_moments_nm_kg(phys, mass_kg: float) -> dict[str, np.ndarray]:
    """(F',) per side: ankle plantarflexion, knee extension, hip extension,
    hip abduction (frontal, +z about the pelvis' forward... see docstring)."""
    t = phys.joint_torques_nm / mass_kg
    out = {}
    for s in ("l", "r"):
        out[f"{s}_ankle_pf"] = t[:, _J[f"{s}_ankle"], 0]
        out[f"{s}_knee_ext"] = -t[:, _J[f"{s}_knee"], 0]
        out[f"{s}_hip_ext"] = t[:, _J[f"{s}_hip"], 0]
        out[f"{s}_hip_frontal"] = t[:, _J[f"{s}_hip"], 2]
    return out


def foot_cop(phys, side: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertical force (F',) N on one foot and its centre of pressure as a
    fraction of the heel (ankle) -> toe distance along the foot (F',)."""
    rows = [i for i, n in enumerate(phys.contact_names) if n.startswith(f"{side}_heel") or n.startswith(f"{side}_toe")]
    f = phys.contact_forces_n[:, rows]
    fy = f[..., 1].sum(1)
    p = phys.contact_points_m[:, rows]
    cop = (p * f[..., 1:2]).sum(1) / np.maximum(fy, 1e-9)[:, None]
    lm = phys.kin.landmarks_m
    heel, toe = lm[:, _LM[f"{side}_ankle"]], lm[:, _LM[f"{side}_toe"]]
    axis = toe - heel
    axis[:, 1] = 0
    frac = ((cop - heel) * axis).sum(1) / np.maximum((axis * axis).sum(1), 1e-9)
    return fy, np.where(fy > 1.0, frac, np.nan)


def summary(path: str, config: FeatureConfig, skip_s: float = 0.2) -> dict[str, float]:
    m = load_motion(path)
    ph = batch_physics(m, config)
    keep = ph.time_s >= skip_s
    mo = sagittal_moments_nm_kg(ph, config.body_mass_kg)
    out = {}
    for k in ("ankle_pf", "knee_ext", "hip_ext", "hip_frontal"):
        both = np.concatenate([mo[f"l_{k}"][keep], mo[f"r_{k}"][keep]])
        out[k + "_max"] = float(both.max())
        out[k + "_min"] = float(both.min())
    return out


def plot(path: str, config: FeatureConfig, out_png: str, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = load_motion(path)
    ph = batch_physics(m, config)
    mo = sagittal_moments_nm_kg(ph, config.body_mass_kg)
    t = ph.time_s
    bw = config.body_mass_kg * 9.81
    fig, ax = plt.subplots(6, 1, figsize=(10, 14), sharex=True)
    for s, c in (("l", "tab:blue"), ("r", "tab:red")):
        fy, cop = foot_cop(ph, s)
        ax[0].plot(t, fy / bw, c, label=f"{s} foot Fy")
        ax[1].plot(t, cop, c, label=f"{s} COP (0 heel/ankle, 1 toe)")
        ax[2].plot(t, mo[f"{s}_ankle_pf"], c, label=f"{s} ankle plantarflexion")
        ax[3].plot(t, mo[f"{s}_knee_ext"], c, label=f"{s} knee extension")
        ax[4].plot(t, mo[f"{s}_hip_ext"], c, label=f"{s} hip extension")
        ax[5].plot(t, mo[f"{s}_hip_frontal"], c, label=f"{s} hip frontal (z)")
    ax[0].plot(t, ph.ground_reaction_n[:, 1] / bw, "k", lw=0.8, label="total Fy")
    ax[0].set_ylabel("GRF / BW")
    ax[1].set_ylabel("COP fraction")
    for a, lab in zip(ax[2:], ["N m/kg"] * 4):
        a.set_ylabel(lab)
        a.axhline(0, color="gray", lw=0.5)
    for a in ax:
        a.legend(loc="upper right", fontsize=7)
        a.grid(alpha=0.3)
    ax[-1].set_xlabel("time, s")
    fig.suptitle(title or Path(path).name)
    fig.tight_layout()
    fig.savefig(out_png, dpi=80)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("clips", nargs="+")
    ap.add_argument("--plot", help="PNG path (first clip only)")
    ap.add_argument("--title", default="")
    ap.add_argument("--knee-plot", help="PNG path: knee evidence figure for all clips")
    args = ap.parse_args()
    cfg = FeatureConfig()
    for c in args.clips:
        s = summary(c, cfg)
        print(Path(c).name, " ".join(f"{k}={v:+.2f}" for k, v in s.items()))
    if args.plot:
        plot(args.clips[0], cfg, args.plot, args.title)
    if args.knee_plot:
        plot_knee_evidence(args.clips, cfg, args.knee_plot)


def knee_geometry(phys, side: str) -> dict[str, np.ndarray]:
    """Per frame, one leg: knee flexion angle (deg, between hip->knee and
    knee->ankle), horizontal distance of the knee ahead of the foot's model
    COP along the walking direction (m), the GRF lever estimate of the knee
    extension moment (N m, foot GRF about the knee, shank and foot inertia
    ignored) and the dynamics-implied COP (where the whole-body wrench puts
    the centre of pressure, no foot model) ahead of the ankle (m)."""
    lm = phys.kin.landmarks_m
    hip, knee, ankle = (lm[:, _LM[f"{side}_{n}"]] for n in ("hip", "knee", "ankle"))
    th, sh = hip - knee, ankle - knee
    cosang = (th * sh).sum(1) / np.linalg.norm(th, axis=1) / np.linalg.norm(sh, axis=1)
    flex = 180.0 - np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    v = phys.com_vel_m_s.copy()
    v[:, 1] = 0
    fwd = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9)
    rows = [i for i, n in enumerate(phys.contact_names) if n.startswith(f"{side}_heel") or n.startswith(f"{side}_toe")]
    f = phys.contact_forces_n[:, rows]
    fsum = f.sum(1)
    cop = (phys.contact_points_m[:, rows] * f[..., 1:2]).sum(1) / np.maximum(fsum[:, 1:2], 1e-9)
    ahead = ((knee - cop) * fwd).sum(1)
    # sagittal moment of the foot's GRF about the knee, extension positive
    r = cop - knee
    lever = -(np.cross(r, fsum) * np.cross(fwd, np.array([0.0, 1.0, 0.0]))).sum(1)
    com, force, moment = dyn.whole_body_wrench(phys.body, phys.kin)
    y0 = phys.floor_m - com[:, 1]
    fy = np.where(np.abs(force[:, 1]) > 1e-6, force[:, 1], np.nan)
    implied = com + np.stack([(moment[:, 2] + y0 * force[:, 0]) / fy, y0, (y0 * force[:, 2] - moment[:, 0]) / fy], 1)
    loaded = fsum[:, 1] > 50.0
    return {
        "flex_deg": flex,
        "knee_ahead_of_cop_m": np.where(loaded, ahead, np.nan),
        "lever_knee_ext_nm": np.where(loaded, lever, np.nan),
        "cop_ahead_of_ankle_m": np.where(loaded, ((cop - ankle) * fwd).sum(1), np.nan),
        "implied_cop_ahead_of_ankle_m": np.where(loaded, ((implied - ankle) * fwd).sum(1), np.nan),
        "foot_fy_n": fsum[:, 1],
    }


def plot_knee_evidence(clips: list[str], config: FeatureConfig, out_png: str) -> None:
    """Knee flexion, knee lever and knee moment vs the GRF-lever estimate for
    the left leg of each clip (rows), plus the model vs implied COP."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(len(clips), 3, figsize=(14, 3.2 * len(clips)), squeeze=False)
    for row, c in enumerate(clips):
        ph = batch_physics(load_motion(c), config)
        g = knee_geometry(ph, "l")
        mo = sagittal_moments_nm_kg(ph, config.body_mass_kg)["l_knee_ext"]
        t = ph.time_s
        stance = g["foot_fy_n"] > 50.0
        a = ax[row, 0]
        a.plot(t, g["flex_deg"], "k", label="knee flexion (hip-knee-ankle), deg")
        a.fill_between(t, 0, 90, where=stance, color="tab:orange", alpha=0.15, label="left foot loaded")
        a.axhspan(15, 20, color="tab:green", alpha=0.3, label="normal loading-response peak 15-20 deg")
        a.set_ylim(0, 90)
        a.set_title(Path(c).name + ": knee angle")
        a = ax[row, 1]
        a.plot(t, g["knee_ahead_of_cop_m"], "k", label="knee ahead of model COP, m")
        a.plot(t, g["cop_ahead_of_ankle_m"], "tab:blue", label="model COP ahead of ankle, m")
        a.plot(t, g["implied_cop_ahead_of_ankle_m"], "tab:red", ls="--", label="dynamics-implied COP ahead of ankle, m")
        a.set_ylim(-0.3, 0.4)
        a.set_title("levers (left foot loaded)")
        a = ax[row, 2]
        a.plot(t, mo, "k", label="knee extension moment (Newton-Euler)")
        a.plot(
            t,
            g["lever_knee_ext_nm"] / config.body_mass_kg,
            "tab:purple",
            ls="--",
            label="foot GRF x lever about the knee",
        )
        a.axhspan(0.4, 0.9, color="tab:green", alpha=0.3, label="literature peak 0.4-0.9")
        a.set_title("knee moment, N m/kg")
        for a in ax[row]:
            a.grid(alpha=0.3)
            a.legend(fontsize=7, loc="upper right")
    for a in ax[-1]:
        a.set_xlabel("time, s")
    fig.tight_layout()
    fig.savefig(out_png, dpi=75)
    plt.close(fig)


if __name__ == "__main__":
    main()
