#!/usr/bin/env python
"""Experiment: why do torque features (T30) retrieve worse than positions?

Leave-one-actor-out R-precision and 1-NN accuracy of T30-like features on a
labelled motion folder (HDM05) under physically motivated variants:

* physics variants (a, b): Savitzky-Golay half width / polyorder at 30 Hz;
  physics at 60 / 120 Hz with a window of the same duration, then every
  2nd / 4th feature frame (the index stays at 30 Hz);
* feature variants on the default physics (c-f): torques in the child frame,
  magnitudes (T10), torques divided by the distal chain's mass x lever,
  dynamic part only (minus the quasi-static torque of the same pose and
  contacts), the static part alone, temporal Gaussian smoothing, joint
  subsets, per-actor standardization (a diagnostic, not a method).

Only the public feature / evaluation API is used plus two private helpers of
index.dynamics (the static recomputation reuses the same contact solver).
Nothing in index/ or stream/ is changed. Results go to a JSON file as they
come, so an interrupted run still leaves its figures.

Usage: tools/experiments/torque_quality.py /work/shared/data/hdm05 \
    --cache /tmp/tq_quality --out /tmp/tq_quality/results.json [--only NAME,...]
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from torquematch.index import dynamics as dyn  # noqa: E402
from torquematch.index import features as F  # noqa: E402
from torquematch.index.body import JOINT_CHILD_SEGMENT, JOINTS, SEGMENT_PARENTS  # noqa: E402
from torquematch.index.evaluate import evaluate  # noqa: E402
from torquematch.index.io import iter_motion_files, load_motion  # noqa: E402

T10_JOINTS = [j for j, _ in F.FEATURE_SETS["T30"]]
T10_IDX = np.array([JOINTS.index(j) for j in T10_JOINTS])


# (K, S) 0/1: segment s hangs below joint k, as Newton-Euler uses it
SUB = dyn._SUBTREE


def chain_lever_m(body) -> np.ndarray:
    """(K,) mass-weighted distance from joint k to the COMs of its subtree with
    the chain stretched straight (a per-actor constant, m): mass x g x lever is
    the largest static torque the joint can see."""
    length = body.segment_length_m
    frac = body.com_fraction
    mass = body.segment_mass_kg
    out = np.zeros(len(JOINT_CHILD_SEGMENT))
    for k, child in enumerate(JOINT_CHILD_SEGMENT):
        num = 0.0
        for s in np.flatnonzero(SUB[k]):
            d = frac[s] * length[s]
            a = s
            while a != child:  # full lengths of the segments between the joint and s
                a = SEGMENT_PARENTS[a]
                d += length[a]
            num += mass[s] * d
        out[k] = num / mass[SUB[k] > 0].sum()
    return out


def static_torques_parent_nm(phys: F.Physics, friction: float) -> np.ndarray:
    """(F', K, 3) torques the same pose and contact pattern would need with
    every velocity and acceleration zero (gravity only), parent frame.
    The floor forces are re-solved with the same contact model for the static
    wrench (M g up, zero moment about the COM)."""
    kin = phys.kin
    z = np.zeros_like(kin.omega_rad_s)
    kin0 = dataclasses.replace(
        kin,
        omega_rad_s=z,
        alpha_rad_s2=z,
        com_vel_m_s=np.zeros_like(kin.com_vel_m_s),
        com_acc_m_s2=np.zeros_like(kin.com_acc_m_s2),
    )
    com, force, moment = dyn.whole_body_wrench(phys.body, kin0)
    _, axes = F.heading_frames(kin.landmarks_m, phys.floor_m)
    forces, _ = dyn.contact_wrenches(
        phys.contact_points_m, phys.contact_weights, com, force, moment, friction, lateral_axis=axes[:, 0]
    )
    _, jt, _ = dyn.newton_euler(phys.body, kin0, phys.contact_points_m, forces)
    return dyn.torques_in_parent_frame(kin0, jt)


def feature_variants(phys: F.Physics, step: int, friction: float) -> dict[str, np.ndarray]:
    """Per-clip feature arrays (n, D) of every feature variant; ``step`` keeps
    every step-th frame (physics at a higher rate, index at 30 Hz)."""
    tp = phys.joint_torques_nm  # (n, 15, 3) parent frame
    out = {"T30": tp[:, T10_IDX].reshape(len(tp), -1)}
    if step == 1:
        tw = phys.joint_torques_world_nm
        rc = phys.kin.rotation[:, JOINT_CHILD_SEGMENT]
        tc = np.einsum("nkji,nkj->nki", rc, tw)
        out["T30child"] = tc[:, T10_IDX].reshape(len(tp), -1)
        # world torques in the heading frame (yaw removed, no segment frame)
        _, axes = F.heading_frames(phys.kin.landmarks_m, phys.floor_m)
        th = np.einsum("nij,nkj->nki", axes, tw)
        out["T30heading"] = th[:, T10_IDX].reshape(len(tp), -1)
        out["T10"] = np.linalg.norm(tp[:, T10_IDX], axis=2)
        lever = chain_lever_m(phys.body)
        msub = SUB @ phys.body.segment_mass_kg
        norm = (msub * 9.81 * lever)[T10_IDX]  # N m
        out["T30chain"] = (tp[:, T10_IDX] / norm[None, :, None]).reshape(len(tp), -1)
        ts = static_torques_parent_nm(phys, friction)
        out["T30dynamic"] = (tp - ts)[:, T10_IDX].reshape(len(tp), -1)
        out["T30static"] = ts[:, T10_IDX].reshape(len(tp), -1)
        out["P30"] = F.features_from_physics(phys, "P30")
    return {k: np.ascontiguousarray(v[::step], dtype=np.float32) for k, v in out.items()}


PHYSICS = {  # name -> (FeatureConfig overrides, frame step)
    "base": ({}, 1),
    "h2p2": ({"filter_half_width": 2}, 1),
    "h4p2": ({"filter_half_width": 4}, 1),
    "h6p2": ({"filter_half_width": 6}, 1),
    "h3p3": ({"filter_polyorder": 3}, 1),
    "h4p3": ({"filter_half_width": 4, "filter_polyorder": 3}, 1),
    "r60h6": ({"rate_hz": 60.0, "filter_half_width": 6}, 2),
    "r120h12": ({"rate_hz": 120.0, "filter_half_width": 12}, 4),
    "r120h6": ({"rate_hz": 120.0, "filter_half_width": 6}, 4),
}


def compute(files: list[Path], name: str, cache: Path) -> tuple[dict[str, list[np.ndarray]], list[dict]]:
    path = cache / f"{name}.npz"
    meta = cache / f"{name}.json"
    if path.exists() and meta.exists():
        with np.load(path, allow_pickle=False) as z:
            lengths = z["lengths"]
            cuts = np.concatenate([[0], np.cumsum(lengths)])
            feats = {k: [z[k][a:b] for a, b in zip(cuts[:-1], cuts[1:])] for k in z.files if k != "lengths"}
        return feats, json.loads(meta.read_text())
    over, step = PHYSICS[name]
    cfg = F.FeatureConfig(**over)
    feats: dict[str, list[np.ndarray]] = {}
    recs = []
    t0 = time.perf_counter()
    for p in files:
        m = load_motion(p)
        phys = F.batch_physics(m, cfg)
        for k, v in feature_variants(phys, step, cfg.contact.friction).items():
            if not np.all(np.isfinite(v)):
                raise RuntimeError(f"{p.name}: non-finite {k} features under {name}")
            feats.setdefault(k, []).append(v)
        recs.append({"name": m.name, "label": m.metadata.get("label"), "actor": m.metadata.get("actor")})
    print(f"physics {name}: {len(files)} clips, {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    lengths = np.array([len(f) for f in feats["T30"]])
    np.savez(path, lengths=lengths, **{k: np.concatenate(v) for k, v in feats.items()})
    meta.write_text(json.dumps(recs))
    return feats, recs


def smooth(feats: list[np.ndarray], sigma: float) -> list[np.ndarray]:
    from scipy.ndimage import gaussian_filter1d

    return [gaussian_filter1d(f.astype(np.float64), sigma, axis=0, mode="nearest") for f in feats]


def per_actor_standardize(feats: list[np.ndarray], recs: list[dict]) -> list[np.ndarray]:
    """Diagnostic: remove each actor's per-dimension mean and std (uses the
    query actor's own unlabelled clips, so it is transductive)."""
    out = [None] * len(feats)
    for a in sorted({r["actor"] for r in recs}):
        ids = [i for i, r in enumerate(recs) if r["actor"] == a]
        x = np.concatenate([feats[i] for i in ids])
        mu, sd = x.mean(0), x.std(0) + 1e-9
        for i in ids:
            out[i] = (feats[i] - mu) / sd
    return out


def joint_cols(joints: list[str]) -> np.ndarray:
    return np.concatenate([np.arange(3) + 3 * T10_JOINTS.index(j) for j in joints])


def run_one(feats, recs, set_name: str) -> dict:
    # A dict config: groups per consecutive triple (store.feature_groups's
    # fallback for "T<dim>"), one per dimension for T10.
    d = feats[0].shape[1]
    cfg = {"feature_set": "T10" if set_name == "T10" else ("P30" if set_name == "P30" else f"T{d}")}
    r = evaluate(feats, recs, cfg, protocol="loao", knn_k=256, scaling="group", progress=None, feature_set=set_name)
    per_class = {c: round(v["r_precision"], 3) for c, v in r.per_class.items()}
    return {
        "r_precision": r.mean_r_precision,
        "accuracy_1nn": r.accuracy_1nn,
        "map_exhaustive": r.mean_average_precision_full,
        "seconds": r.seconds,
        "per_class": per_class,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("--cache", default="/tmp/tq_quality")
    ap.add_argument("--out", default="/tmp/tq_quality/results.json")
    ap.add_argument("--only", default="", help="comma-separated run names")
    a = ap.parse_args(argv)
    cache = Path(a.cache)
    cache.mkdir(parents=True, exist_ok=True)
    files = [Path(p) for p in iter_motion_files([a.data])]
    out = Path(a.out)
    results = json.loads(out.read_text()) if out.exists() else {}
    only = {s for s in a.only.split(",") if s}

    runs: list[tuple[str, str, callable]] = []
    base_sets = ["T30", "T10", "T30child", "T30heading", "T30chain", "T30dynamic", "T30static", "P30"]
    for s in base_sets:
        runs.append((f"base/{s}", "base", lambda f, r, s=s: (f[s], s)))
    for sig in (1.0, 2.0):
        runs.append((f"base/T30 gauss sigma {sig:g}", "base", lambda f, r, sig=sig: (smooth(f["T30"], sig), "T30")))
    runs.append(("base/T30 per-actor z (diagnostic)", "base", lambda f, r: (per_actor_standardize(f["T30"], r), "T30")))
    legs = ["l_ankle", "r_ankle", "l_knee", "r_knee"]
    upper = [j for j in T10_JOINTS if j not in legs]
    runs.append(("base/T30 legs only (12)", "base", lambda f, r: ([x[:, joint_cols(legs)] for x in f["T30"]], "T12")))
    runs.append(("base/T30 upper only (18)", "base", lambda f, r: ([x[:, joint_cols(upper)] for x in f["T30"]], "T18")))
    # Second round: where does the useful signal sit (static vs dynamic part,
    # legs vs upper body), and can the dynamic part be kept but damped?
    runs.append(("base/T30 gauss sigma 3", "base", lambda f, r: (smooth(f["T30"], 3.0), "T30")))
    runs.append(
        (
            "base/T30static + gauss2(dynamic)",
            "base",
            lambda f, r: ([a + b for a, b in zip(f["T30static"], smooth(f["T30dynamic"], 2.0))], "T30"),
        )
    )
    runs.append(
        (
            "base/T30static + 0.5 dynamic",
            "base",
            lambda f, r: ([a + 0.5 * b for a, b in zip(f["T30static"], f["T30dynamic"])], "T30"),
        )
    )
    for part, js in (("legs", legs), ("upper", upper)):
        for kind in ("T30static", "T30dynamic"):
            runs.append(
                (
                    f"base/{kind} {part} only",
                    "base",
                    lambda f, r, js=js, kind=kind: ([x[:, joint_cols(js)] for x in f[kind]], f"T{3 * len(js)}"),
                )
            )
    # Third round: joint weighting (small, noisy wrist torques get a full
    # group's weight) and the longest window combined with smoothing.
    no_wr = [j for j in T10_JOINTS if j not in ("l_wrist", "r_wrist")]
    no_wr_neck = [j for j in no_wr if j != "neck"]
    runs.append(
        ("base/T30 without wrists (24)", "base", lambda f, r: ([x[:, joint_cols(no_wr)] for x in f["T30"]], "T24"))
    )
    runs.append(
        (
            "base/T30 without wrists, neck (21)",
            "base",
            lambda f, r: ([x[:, joint_cols(no_wr_neck)] for x in f["T30"]], "T21"),
        )
    )
    runs.append(("base/T30static gauss sigma 2", "base", lambda f, r: (smooth(f["T30static"], 2.0), "T30")))
    runs.append(("h6p2/T30 gauss sigma 2", "h6p2", lambda f, r: (smooth(f["T30"], 2.0), "T30")))
    # (h = 9 is not run: HDM05 has clips of 14 frames at 30 Hz, shorter than 2h+1.)
    runs.append(("h6p2/T30static", "h6p2", lambda f, r: (f["T30static"], "T30")))
    # Fourth round: keep the dynamics where they carry signal (upper body)
    # and drop or damp them where they are mostly contact-split noise (legs).
    leg_cols = joint_cols(legs)

    def legs_damped(f, w):
        out = []
        for full, st in zip(f["T30"], f["T30static"]):
            x = full.copy()
            x[:, leg_cols] = st[:, leg_cols] + w * (full[:, leg_cols] - st[:, leg_cols])
            out.append(x)
        return out

    runs.append(("base/T30 legs static, upper full", "base", lambda f, r: (legs_damped(f, 0.0), "T30")))
    runs.append(("base/T30 legs static + 0.3 dynamic, upper full", "base", lambda f, r: (legs_damped(f, 0.3), "T30")))
    runs.append(("h6p2/T30 legs static, upper full", "h6p2", lambda f, r: (legs_damped(f, 0.0), "T30")))
    for name in PHYSICS:
        if name != "base":
            runs.append((f"{name}/T30", name, lambda f, r: (f["T30"], "T30")))

    cached: dict[str, tuple] = {}
    for run_name, phys_name, make in runs:
        if only and run_name not in only and phys_name not in only:
            continue
        if run_name in results:
            continue
        if phys_name not in cached:
            cached.clear()  # one physics variant in memory at a time
            cached[phys_name] = compute(files, phys_name, cache)
        feats, recs = cached[phys_name]
        x, set_name = make(feats, recs)
        res = run_one(x, recs, set_name)
        results[run_name] = res
        out.write_text(json.dumps(results, indent=1))
        print(
            f"{run_name}: R-prec {res['r_precision']:.3f} 1-NN {res['accuracy_1nn']:.3f} "
            f"mAPx {res['map_exhaustive']:.3f} ({res['seconds']:.0f} s)",
            file=sys.stderr,
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
