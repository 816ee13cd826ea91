"""index/cluster.py: a clear error without Ray; ``build --ray`` (Ray tasks)
gives the same features and records as the process pool."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from torquematch.index.build import compute_features
from torquematch.index.cluster import import_ray
from torquematch.index.errors import ClusterError
from torquematch.index.features import FeatureConfig


def test_without_ray_the_error_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ClusterError, match=r"torquematch\[cluster\]"):
        import_ray()


@pytest.mark.slow
def test_compute_features_on_ray_tasks_equals_the_process_pool(sample_dir):
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'torquematch[cluster]')")
    files = sorted(str(p) for p in (sample_dir / "hdm05").glob("HDM_bd_*.amc"))[:3]
    config = FeatureConfig()
    ref_f, ref_r, ref_rep = compute_features(files, config, jobs=2, progress=None)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        f, r, rep = compute_features(files, config, progress=None, ray="local")
    finally:
        ray.shutdown()
    assert len(f) == len(ref_f) == 3 and [x["name"] for x in r] == [x["name"] for x in ref_r]
    for a, b in zip(f, ref_f):
        np.testing.assert_array_equal(a, b)
