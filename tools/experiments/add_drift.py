"""The kept scaling of `add` against a rebuild's (docs/matching.md "Adding to an index").

    python tools/experiments/add_drift.py INDEX.tqm K [TRIALS]

Takes K random motions out of INDEX (its own scaling recomputed on the rest,
as a build of the rest would), calibrates, adds them back with the kept
scaling and the incremental calibration, and compares with a from-scratch
build of all (scaling of all poses): the drift, r = s_full / s_kept, the
threshold and the pattern scales at the default settings.
"""

import sys

import numpy as np

from torquematch.index.edit import add_features, motion_features, scale_drift, with_matching
from torquematch.index.matching import ModelSettings, compute_matching
from torquematch.index.store import TorqueIndex, load_index

path, k = sys.argv[1], int(sys.argv[2])
ix = load_index(path)
feats = motion_features(ix)
s = ix.matching.settings
rng = np.random.default_rng(1)
for _trial in range(int(sys.argv[3]) if len(sys.argv) > 3 else 1):
    add = sorted(rng.choice(ix.n_motions, k, replace=False).tolist())
    keep = [i for i in range(ix.n_motions) if i not in add]
    order = keep + add
    base = TorqueIndex.from_features(
        [feats[i] for i in keep], [ix.motions[i] for i in keep], ix.config, scaling=ix.scaling
    )
    base.matching = compute_matching(base, s)
    new = add_features(base, [feats[i] for i in add], [ix.motions[i] for i in add], max_scale_drift=np.inf)
    with_matching(new, base)
    full = TorqueIndex.from_features(
        [feats[i] for i in order], [ix.motions[i] for i in order], ix.config, scaling=ix.scaling
    )
    full.matching = compute_matching(full, s)
    r = full.scale / new.scale
    ms = ModelSettings()
    ca, cb = new.matching.calibration(new, ms), full.matching.calibration(full, ms)
    a, b = new.matching.record, full.matching.record
    same_pairs = np.array_equal(a.pattern, b.pattern) and np.array_equal(a.ptr, b.ptr)
    fin = np.isfinite(ca.wrong) & np.isfinite(cb.wrong)
    print(
        f"k={k} drift={scale_drift(new.scale, full.scale):.4f} r in [{r.min():.4f}, {r.max():.4f}] "
        f"bound {(r.max() / r.min()):.4f}; threshold {ca.threshold:.5f} vs {cb.threshold:.5f} "
        f"(rel {ca.threshold / cb.threshold - 1:+.5f}); "
        f"pattern scale rel max {np.max(np.abs(ca.scale / cb.scale - 1)):.5f} "
        f"median {np.median(np.abs(ca.scale / cb.scale - 1)):.5f}; same scored pairs {same_pairs}; "
        f"pairs run incr {a.stats.pairs_run} vs scratch {b.stats.pairs_run}",
        flush=True,
    )
