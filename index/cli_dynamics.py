"""``torquematch dynamics`` and ``torquematch features``: inverse dynamics of a file.

dynamics FILE [--skeleton ASF] [--rate 30] [--mass-kg 73] --json OUT
    per frame: ``time_s``, ``contacts`` (segments touching the floor),
    ``contact_points``, ``ground_reaction_n`` [x, y, z] (world, y up, N),
    ``com_m`` [x, y, z], ``torques_nm`` {joint: [x, y, z]} (parent segment
    frame), ``residual`` [Fx, Fy, Fz, Mx, My, Mz] (N, N m about the COM); and a
    ``summary``: body mass, mean vertical ground reaction over body weight,
    peak torque magnitude per joint in N m/kg, flight fraction, residual RMS.
features FILE --set T30 [--rate 30] [--skeleton ASF] [--mass-kg 73] --out OUT.npy|OUT.csv
    the (F', D) feature matrix; CSV with a header row of feature names.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from .errors import UsageError

__all__ = ["COMMANDS", "dynamics_report"]


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE", help="motion file (.bvh, .amc)")
    p.add_argument(
        "--skeleton", metavar="ASF", default=None, help="ASF skeleton of an AMC file (default: found beside it)"
    )
    p.add_argument("--rate", type=float, default=30.0, metavar="HZ", help="analysis (feature) rate, default 30")
    p.add_argument("--mass-kg", type=float, default=73.0, metavar="KG", help="body mass, default 73")
    p.add_argument(
        "--input-rate",
        type=float,
        default=None,
        metavar="HZ",
        help="frame rate of the file (override; AMC files carry none)",
    )


def _add_dynamics(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--json", required=True, metavar="OUT", help="JSON file to write ('-' for stdout)")


def _add_features(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--set", default="T30", metavar="SET", help="feature set, e.g. T30, P15, T30+C3 (default T30)")
    p.add_argument("--out", required=True, metavar="OUT", help="output file, .npy or .csv")


def _load(args):
    from .io import load_motion

    return load_motion(args.file, skeleton=args.skeleton, rate_hz=args.input_rate)


def _config(args, feature_set: str = "T30"):
    from .features import FeatureConfig

    return FeatureConfig(feature_set=feature_set, rate_hz=args.rate, body_mass_kg=args.mass_kg)


def dynamics_report(motion, config) -> dict:
    """The ``dynamics`` JSON document for a motion (see module docstring)."""
    from .body import SEGMENTS
    from .dynamics import CONTACT_SEGMENTS, GRAVITY_M_S2
    from .features import batch_physics

    ph = batch_physics(motion, config)
    seg_of = [SEGMENTS[s] for s in CONTACT_SEGMENTS]
    weight_n = config.body_mass_kg * -GRAVITY_M_S2[1]
    mag = np.linalg.norm(ph.joint_torques_nm, axis=2)
    frames = []
    for t in range(ph.time_s.shape[0]):
        touching = np.flatnonzero(ph.contacts[t])
        segs = list(dict.fromkeys(seg_of[p] for p in touching))
        frames.append(
            {
                "time_s": round(float(ph.time_s[t]), 6),
                "contacts": segs,
                "contact_points": [ph.contact_names[p] for p in touching],
                "ground_reaction_n": [round(float(v), 3) for v in ph.ground_reaction_n[t]],
                "com_m": [round(float(v), 5) for v in ph.com_m[t]],
                "torques_nm": {
                    j: [round(float(v), 4) for v in ph.joint_torques_nm[t, k]] for k, j in enumerate(ph.joint_names)
                },
                "residual": [round(float(v), 3) for v in ph.residual[t]],
            }
        )
    summary = {
        "file": motion.source_path,
        "frames": int(ph.time_s.shape[0]),
        "rate_hz": float(config.rate_hz),
        "duration_s": float(ph.time_s.shape[0] / config.rate_hz),
        "body_mass_kg": float(config.body_mass_kg),
        "mean_vertical_grf_over_body_weight": float(ph.ground_reaction_n[:, 1].mean() / weight_n),
        "peak_torque_nm_per_kg": {
            j: float(mag[:, k].max() / config.body_mass_kg) for k, j in enumerate(ph.joint_names)
        },
        "flight_fraction": float((~ph.contacts.any(axis=1)).mean()),
        "residual_rms": {
            "force_n": float(np.sqrt((ph.residual[:, :3] ** 2).sum(axis=1).mean())),
            "moment_nm": float(np.sqrt((ph.residual[:, 3:] ** 2).sum(axis=1).mean())),
        },
        "frames_note": "torques in the parent segment frame (x left, y along the segment, z = x cross y); "
        "ground reaction and COM in the world frame, y up",
        "config": config.to_dict(),
    }
    return {"summary": summary, "frames": frames}


def _run_dynamics(args) -> int:
    motion = _load(args)
    doc = dynamics_report(motion, _config(args))
    text = json.dumps(doc, indent=None, separators=(",", ":"))
    if args.json == "-":
        print(text)
    else:
        Path(args.json).write_text(text + "\n", encoding="utf-8")
        s = doc["summary"]
        print(
            f"{args.json}: {s['frames']} frames at {s['rate_hz']:g} Hz, mean vertical GRF "
            f"{s['mean_vertical_grf_over_body_weight']:.3f} body weights"
        )
    return 0


def _run_features(args) -> int:
    from .features import batch_features, feature_names

    out = Path(args.out)
    if out.suffix.lower() not in (".npy", ".csv"):
        raise UsageError(f"{args.out}: output must end in .npy or .csv")
    config = _config(args, args.set)
    x = batch_features(_load(args), config)
    if out.suffix.lower() == ".npy":
        np.save(out, x, allow_pickle=False)
    else:
        with open(out, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(feature_names(args.set))
            w.writerows([[f"{v:.9g}" for v in row] for row in x])
    print(f"{args.out}: {x.shape[0]} frames x {x.shape[1]} features ({args.set} at {config.rate_hz:g} Hz)")
    return 0


COMMANDS = {
    "dynamics": (
        "inverse dynamics of a motion file: contacts, ground reaction, joint torques (JSON)",
        _add_dynamics,
        _run_dynamics,
    ),
    "features": (
        "pose features (T5..T30, P15/P30, J15/J30, C3) of a motion file (.npy or .csv)",
        _add_features,
        _run_features,
    ),
}
