"""``torquematch build``, ``add``, ``remove``, ``query`` and ``eval``."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from .errors import UsageError
from .store import DEFAULT_SCALING, SCALINGS

# Neighbours per query pose in `eval`: on HDM05 all-in, 16 gathered too few
# of the relevant motions (R-precision 0.71 with P30 vs 0.95 at 256).
EVAL_KNN = 256


def make_config(feature_set: str = "T30", rate_hz: float | None = None, mass_kg: float | None = None) -> Any:
    """A FeatureConfig with the given overrides (None: the default)."""
    from .features import FeatureConfig

    cfg = FeatureConfig()
    changes: dict[str, Any] = {"feature_set": feature_set}
    if rate_hz is not None:
        if not rate_hz > 0:
            raise _user_error(f"--rate must be positive, got {rate_hz}")
        changes["rate_hz"] = float(rate_hz)
    if mass_kg is not None:
        if not mass_kg > 0:
            raise _user_error(f"--mass-kg must be positive, got {mass_kg}")
        changes["body_mass_kg"] = float(mass_kg)
    try:
        return replace(cfg, **changes)
    except (TypeError, ValueError) as exc:
        raise _user_error(f"bad feature configuration: {exc}") from None


def _user_error(msg: str) -> UsageError:
    return UsageError(msg)


def _check_feature_set(name: str) -> None:
    from .features import FEATURE_SETS

    parts = name.split("+")
    bad = [p for p in parts if p not in FEATURE_SETS]
    if bad:
        raise _user_error(f"unknown feature set {'+'.join(bad)!r}; known: {', '.join(FEATURE_SETS)} (combine with '+')")


# -- build -------------------------------------------------------------------


def add_ray_option(p: argparse.ArgumentParser, what: str) -> None:
    """``--ray [ADDRESS]`` (None without it, "local" with no value): run ``what`` on a Ray cluster."""
    p.add_argument(
        "--ray",
        nargs="?",
        const="local",
        default=None,
        metavar="ADDRESS",
        help=f"{what} (no value: join or start a local cluster; needs the [cluster] extra)",
    )


_RAY_PHYSICS = "per-file physics as Ray tasks on this cluster instead of --jobs processes"


def _add_build(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="motion files or folders (searched recursively)")
    p.add_argument("--out", required=True, metavar="DB", help="index file to write (.tqm)")
    p.add_argument("--features", default="T30", help="feature set (default T30)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ", help="feature rate in Hz (default 30)")
    p.add_argument("--mass-kg", type=float, default=None, help="body mass in kg (default 73)")
    p.add_argument("--labels", default=None, metavar="FILE", help="CSV path_or_name,label or JSON {name: label}")
    p.add_argument(
        "--scaling", choices=SCALINGS, default=DEFAULT_SCALING, help=f"feature scaling (default {DEFAULT_SCALING})"
    )
    p.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    add_ray_option(p, _RAY_PHYSICS)


def _run_build(args: argparse.Namespace) -> int:
    from .build import build_index

    _check_feature_set(args.features)
    config = make_config(args.features, args.rate, args.mass_kg)
    index, report = build_index(
        args.inputs, args.out, config, labels=args.labels, jobs=args.jobs, scaling=args.scaling, ray=args.ray
    )
    n_lab = sum(l is not None for l in index.labels)
    print(
        f"wrote {args.out}: {index.n_motions} motions ({n_lab} labelled), {index.n_poses} poses, "
        f"{index.n_dims}-D {args.features}, scaling {args.scaling}; "
        f"{len(report.skipped)} of {report.n_files} files skipped, {report.seconds:.1f} s",
        file=sys.stderr,
    )
    return 0


# -- add / remove ------------------------------------------------------------


def _add_add(p: argparse.ArgumentParser) -> None:
    p.add_argument("db", metavar="DB", help="index file (.tqm) to extend in place")
    p.add_argument("files", nargs="+", metavar="FILE", help="motion files or folders to add")
    p.add_argument("--label", default=None, metavar="L", help="label of every added motion (default: each file's own)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    _add_scaling_options(p)


def _add_scaling_options(p: argparse.ArgumentParser) -> None:
    from .edit import MAX_SCALE_DRIFT

    p.add_argument(
        "--max-scale-drift",
        type=float,
        default=MAX_SCALE_DRIFT,
        metavar="R",
        help="keep the stored scaling (and reuse the stored calibration) while the scaling of all poses differs "
        f"from it by at most R per dimension, relative (default {MAX_SCALE_DRIFT}); above, recompute everything",
    )
    p.add_argument(
        "--rescale", action="store_true", help="always recompute the scaling and the calibration, as build does"
    )


def _drift(args: argparse.Namespace) -> float:
    if not args.max_scale_drift >= 0:
        raise _user_error(f"--max-scale-drift must be >= 0, got {args.max_scale_drift}")
    return 0.0 if args.rescale else args.max_scale_drift


def _edit_summary(new: Any) -> str:
    """The scaling decision and the calibration work of the last edit, one line."""
    change = (new.metadata.get("build", {}).get("edits") or [{}])[-1]
    out = f"scaling {change.get('scaling', '?')} (drift {change.get('scale_drift', 0):.3g})"
    cal = change.get("calibration")
    if cal:
        out += (
            f"; calibration: {cal['pairs_run']} SPRING pair runs, {cal['pairs_reused']} reused, {cal['seconds']:.1f} s"
            f", confidence fit {cal.get('confidence_s', 0):.1f} s"
        )
        if cal.get("full"):
            out += f" (all recomputed: {cal['full']})"
    return out


def _run_add(args: argparse.Namespace) -> int:
    from .edit import add_files, with_matching
    from .store import load_index, save_index

    drift = _drift(args)
    index = load_index(args.db)
    new, report = add_files(index, args.files, label=args.label, jobs=args.jobs, progress=sys.stderr,
                            max_scale_drift=drift)  # fmt: skip
    with_matching(new, index)
    save_index(new, args.db, build_info=new.metadata.get("build"))
    for path, reason in report.skipped:
        print(f"skipped {path}: {reason}", file=sys.stderr)
    print(
        f"{args.db}: added {len(report.kept)} motion(s), now {new.n_motions} motions, {new.n_poses} poses "
        f"({report.seconds:.1f} s); {_edit_summary(new)}",
        file=sys.stderr,
    )
    return 0


def _add_remove(p: argparse.ArgumentParser) -> None:
    p.add_argument("db", metavar="DB", help="index file (.tqm) to shrink in place")
    p.add_argument("motions", nargs="+", metavar="MOTION", help="motion name (as `inspect`/`query` show it) or number")
    _add_scaling_options(p)


def _run_remove(args: argparse.Namespace) -> int:
    from .edit import remove_motions, with_matching
    from .store import load_index, save_index

    drift = _drift(args)
    index = load_index(args.db)
    new = with_matching(remove_motions(index, args.motions, drift), index)
    save_index(new, args.db, build_info=new.metadata.get("build"))
    print(
        f"{args.db}: removed {index.n_motions - new.n_motions} motion(s), now {new.n_motions} motions, "
        f"{new.n_poses} poses; {_edit_summary(new)}",
        file=sys.stderr,
    )
    return 0


# -- query -------------------------------------------------------------------


def _add_query(p: argparse.ArgumentParser) -> None:
    p.add_argument("db", metavar="DB", help="index file (.tqm)")
    p.add_argument("file", metavar="FILE", help="query motion file")
    p.add_argument("-k", type=int, default=10, help="motions to return (default 10)")
    p.add_argument("--knn", type=int, default=16, help="neighbours per query pose (default 16)")
    p.add_argument("--json", action="store_true", help="print JSON")
    _add_distance_options(p)


def query_file(db: str, path: str, k: int = 10, knn_k: int = 16, params: Any = None) -> list[dict]:
    """Rank the motions of index ``db`` against the motion file ``path``,
    whose features are computed with the index's own configuration."""
    from .build import features_array
    from .features import batch_features
    from .io import load_motion
    from .search import query_motion
    from .store import load_index

    index = load_index(db)
    motion = load_motion(path)
    feats = features_array(batch_features(motion, index.config))
    from .search import DEFAULT_DISTANCE

    return query_motion(index, feats, k=k, knn_k=knn_k, params=params or DEFAULT_DISTANCE)


def _run_query(args: argparse.Namespace) -> int:
    if args.k < 1 or args.knn < 1:
        raise _user_error("-k and --knn must be at least 1")
    results = query_file(args.db, args.file, args.k, args.knn, _distance_params(args))
    if args.json:
        print(
            json.dumps(
                {
                    "query": args.file,
                    "results": [
                        {"motion": r["motion"], "label": r["label"], "source": r["source"], "distance": r["distance"]}
                        for r in results
                    ],
                },
                indent=1,
            )
        )
        return 0
    w = max([len(str(r["motion"])) for r in results] + [6])
    print(f"{'rank':>4}  {'motion':<{w}}  {'label':<30}  distance")
    for i, r in enumerate(results, start=1):
        print(f"{i:>4}  {str(r['motion']):<{w}}  {str(r['label']):<30}  {r['distance']:.4f}")
    return 0


def _add_distance_options(p: argparse.ArgumentParser) -> None:
    from .search import DEFAULT_DISTANCE as d

    p.add_argument(
        "--spatial",
        choices=("cca", "none"),
        default=d.spatial,
        help=f"spatial alignment after DTW (default {d.spatial})",
    )
    vel = p.add_mutually_exclusive_group()
    vel.add_argument(
        "--velocity",
        dest="velocity",
        action="store_true",
        default=d.velocity,
        help="S = (S1 + S2) / 2, the thesis form" + (" (default)" if d.velocity else ""),
    )
    vel.add_argument(
        "--no-velocity",
        dest="velocity",
        action="store_false",
        help="S = S1, no frame-difference term" + ("" if d.velocity else " (default)"),
    )
    p.add_argument(
        "--norm",
        choices=("n+m", "path"),
        default=d.norm,
        help=f"divide the distance sums by n+m or by the path length (default {d.norm})",
    )
    p.add_argument("--cca-reg", type=float, default=d.reg, help=f"CCA shrinkage in [0, 1] (default {d.reg})")
    p.add_argument(
        "--cca-components", type=int, default=d.n_components, help=f"CCA components (default {d.n_components})"
    )


def _distance_params(args: argparse.Namespace):
    from .search import DistanceParams

    try:
        return DistanceParams(args.spatial, args.velocity, args.norm, args.cca_components, args.cca_reg)
    except ValueError as exc:
        raise _user_error(str(exc)) from None


# -- eval --------------------------------------------------------------------


def _add_eval(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="labelled motion files or folders")
    p.add_argument("--features", default="T15,T30,P15,P30,J15,J30,C3,T5,T10", help="comma-separated feature sets")
    p.add_argument(
        "--protocol",
        choices=("loao", "all"),
        default="loao",
        help="loao: the query's actor is removed from the database; all: only the query",
    )
    p.add_argument("-k", type=int, default=None, help="results per query (default: R, the number of relevant motions)")
    p.add_argument(
        "--knn",
        type=int,
        default=EVAL_KNN,
        help=f"neighbours per query pose (default {EVAL_KNN}, chosen on the all-in protocol)",
    )
    p.add_argument("--scaling", choices=SCALINGS, default=DEFAULT_SCALING)
    _add_distance_options(p)
    p.add_argument("--labels", default=None, metavar="FILE")
    p.add_argument("--rate", type=float, default=None, metavar="HZ")
    p.add_argument("--mass-kg", type=float, default=None)
    p.add_argument("--jobs", type=int, default=2)
    add_ray_option(p, _RAY_PHYSICS)
    p.add_argument("--cache", default=None, metavar="DIR", help="keep/reuse per-feature-set index files here")
    p.add_argument("--plot", default=None, metavar="OUT.png", help="confusion matrices of mean class distance")
    p.add_argument("--json", default=None, metavar="OUT", help="write all numbers as JSON")
    p.add_argument("--timing", action="store_true", help="also time single kNN queries (k 16 and 64)")


def feature_code_hash() -> str:
    """SHA-256 of the source of the modules that compute features, so a cache
    made by older code is not reused."""
    import hashlib

    h = hashlib.sha256()
    here = Path(__file__).parent
    for name in (
        "features.py",
        "dynamics.py",
        "body.py",
        "landmarks.py",
        "kinematics.py",
        "bvh.py",
        "asfamc.py",
        "io.py",
    ):
        p = here / name
        if p.exists():
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


def feature_data(
    inputs: list[str],
    feature_sets: list[str],
    rate_hz: float | None = None,
    mass_kg: float | None = None,
    labels: str | None = None,
    jobs: int = 2,
    cache: str | None = None,
    progress=sys.stderr,
    ray: str | None = None,
) -> dict[str, tuple[list, list[dict], Any]]:
    """{set: (raw features per motion, motion records, config)} for every file
    under inputs; one inverse-dynamics run per file serves all sets. With
    ``cache``, ``cache/<set>.tqm`` is reused when its sources, labels and
    configuration match, and written otherwise. ``ray``: the physics on Ray
    tasks (an address or "local"), see build.compute_features."""
    from .build import compute_features, list_inputs
    from .store import IndexFileError, TorqueIndex, load_index, save_index

    configs = {s: make_config(s, rate_hz, mass_kg) for s in feature_sets}
    files = list_inputs(inputs)
    want = sorted(str(p.resolve()) for p, _ in files)
    out: dict[str, tuple[list, list[dict], Any]] = {}
    paths = {}
    code = feature_code_hash()
    if cache:
        Path(cache).mkdir(parents=True, exist_ok=True)
        for s in feature_sets:
            paths[s] = cp = Path(cache) / f"{s.replace('+', '_')}.tqm"
            if not cp.exists():
                continue
            try:
                ix = load_index(cp, expect_config=configs[s])
            except IndexFileError:
                continue
            built = ix.metadata.get("build", {})
            if (
                sorted(m["source"] for m in ix.motions) == want
                and built.get("labels") == labels
                and built.get("feature_code") == code
            ):
                if progress:
                    print(f"{s}: features from cache {cp}", file=progress)
                out[s] = ([ix.motion_features(i, scaled=False) for i in range(ix.n_motions)], ix.motions, configs[s])
    missing = [s for s in feature_sets if s not in out]
    if missing:
        base = configs[missing[0]]
        feats, recs, report = compute_features(
            inputs, base, labels, jobs, progress, files=files, feature_sets=missing, ray=ray
        )
        if report.skipped and progress:
            print(
                f"skipped {len(report.skipped)} of {report.n_files} files: "
                + "; ".join(f"{p}: {r}" for p, r in report.skipped),
                file=progress,
            )
        if not feats:
            raise _user_error(f"no motion could be read from {', '.join(inputs)}")
        for s in missing:
            per = [f[s] for f in feats]
            out[s] = (per, recs, configs[s])
            if s in paths and not report.skipped:
                save_index(
                    TorqueIndex.from_features(per, recs, configs[s], scaling="none"),
                    paths[s],
                    build_info={"labels": labels, "feature_code": code},
                )
    return {s: out[s] for s in feature_sets}


def _run_eval(args: argparse.Namespace) -> int:
    from .evaluate import evaluate, format_report, knn_timing, plot_confusion
    from .store import TorqueIndex

    sets = [s.strip() for s in args.features.split(",") if s.strip()]
    for s in sets:
        _check_feature_set(s)
    if args.plot:  # fail before the long computation, not after
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise _user_error("--plot needs matplotlib (pip install 'torquematch[plot]')") from None
    results = []
    timing = {}
    data = feature_data(args.inputs, sets, args.rate, args.mass_kg, args.labels, args.jobs, args.cache, ray=args.ray)
    for s in sets:
        feats, recs, config = data[s]
        res = evaluate(
            feats,
            recs,
            config,
            protocol=args.protocol,
            k=args.k,
            knn_k=args.knn,
            scaling=args.scaling,
            params=_distance_params(args),
            feature_set=s,
        )
        results.append(res)
        print(
            f"{s}: mean R-precision {res.mean_r_precision:.3f}, mAP {res.mean_average_precision:.3f}, "
            f"1-NN accuracy {res.accuracy_1nn:.3f} ({len(res.queries)} queries, {res.seconds:.1f} s)",
            file=sys.stderr,
        )
        if args.timing:
            ix = TorqueIndex.from_features(feats, recs, config, scaling=args.scaling)
            timing[s] = {"n_poses": ix.n_poses, "ms": knn_timing(ix)}
    print(format_report(results))
    if timing:
        print("\nkNN time per single query, ms")
        print(f"{'set':<8}{'poses':>9}{'k=16':>9}{'k=64':>9}")
        for s, t in timing.items():
            print(f"{s:<8}{t['n_poses']:>9}{t['ms'][16]:>9.3f}{t['ms'][64]:>9.3f}")
    if args.plot:
        plot_confusion(results, args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"results": [r.to_dict() for r in results], "timing": timing}, fh, indent=1)
        print(f"wrote {args.json}", file=sys.stderr)
    return 0


COMMANDS = {
    "build": ("build an index file from motion files", _add_build, _run_build),
    "add": ("add motion files to an index (only their features are computed)", _add_add, _run_add),
    "remove": ("remove motions from an index", _add_remove, _run_remove),
    "query": ("rank the motions of an index against a query motion file", _add_query, _run_query),
    "eval": ("retrieval experiments (precision/recall, R-precision, mAP) on labelled motions", _add_eval, _run_eval),
}
