"""torquematch.index: the offline side. Motions, physics, features and the torque index.

Data flows one way: files -> motion -> kinematics -> landmarks -> body ->
dynamics -> features -> store/search. Nothing here imports ``stream``.

The public API is re-exported here (``from torquematch.index import load_motion,
build_index, load_index``). The imports are lazy (PEP 562 ``__getattr__``): the
package itself loads nothing, so ``torquematch --help`` and a user's
``import torquematch.index.errors`` stay fast, and a name's module is imported
on first use. Names that equal a submodule's (``evaluate``) are not
re-exported: the import system would replace them by the module.
"""

from __future__ import annotations

from ._exports import lazy_exports

# public name -> the submodule that defines it
_EXPORTS: dict[str, str] = {
    # motions and readers
    "Motion": "motion",
    "Skeleton": "motion",
    "load_motion": "io",
    "iter_motion_files": "io",
    "read_bvh": "bvh",
    "write_bvh": "bvh",
    "read_asf": "asfamc",
    "read_amc": "asfamc",
    "LandmarkMap": "landmarks",
    "map_landmarks": "landmarks",
    # physics and features
    "FeatureConfig": "features",
    "Physics": "features",
    "IncrementalFeatures": "features",
    "batch_features": "features",
    "batch_physics": "features",
    "feature_names": "features",
    "feature_dim": "features",
    # the index and its search
    "build_index": "build",
    "TorqueIndex": "store",
    "ModelSettings": "matching",
    "MatchingData": "matching",
    "compute_matching": "matching",
    "SpringBank": "spring",
    "load_index": "store",
    "save_index": "store",
    "query_motion": "search",
    "dtw_path": "search",
    "DistanceParams": "search",
    # errors (one hierarchy, all under TorquematchError)
    "TorquematchError": "errors",
    "UsageError": "errors",
    "MotionFormatError": "errors",
    "UnsupportedFileError": "errors",
    "SkeletonNotFoundError": "errors",
    "LandmarkError": "errors",
    "BodyModelError": "errors",
    "FeatureError": "errors",
    "LabelFileError": "errors",
    "IndexFileError": "errors",
}

__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
