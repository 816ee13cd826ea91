"""Evaluation metrics recomputed by hand on tiny hand-made rankings."""

from __future__ import annotations

import numpy as np
import pytest

from torquematch.index.evaluate import (
    average_precision,
    classification_scores,
    evaluate,
    knn_timing,
    precision_recall_at_k,
)
from torquematch.index.search import DistanceParams
from torquematch.index.store import TorqueIndex


def test_precision_recall_and_r_precision_by_hand():
    # ranking: relevant, not, relevant, relevant, not; R = 4 relevant in the database
    ranked = [True, False, True, True, False]
    assert precision_recall_at_k(ranked, 2, 4) == (0.5, 0.25)
    assert precision_recall_at_k(ranked, 4, 4) == (0.75, 0.75)  # R-precision: 3 of the top 4
    assert precision_recall_at_k(ranked, 5, 4) == (0.6, 0.75)


def test_average_precision_by_hand():
    ranked = [True, False, True, True, False]
    # hits at ranks 1, 3, 4 -> precisions 1, 2/3, 3/4; the 4th relevant was never retrieved
    assert average_precision(ranked, 4) == pytest.approx((1 + 2 / 3 + 3 / 4) / 4)
    assert average_precision([True, True], 2) == 1.0
    assert average_precision([False, False, True], 1) == pytest.approx(1 / 3)
    assert average_precision([False], 3) == 0.0


def test_classification_scores_by_hand():
    true = ["a", "a", "a", "b", "b", "c"]
    pred = ["a", "a", "b", "b", "a", "c"]
    s = classification_scores(true, pred)
    assert (s["a"]["tp"], s["a"]["fp"], s["a"]["fn"]) == (2, 1, 1)
    assert s["a"]["precision"] == pytest.approx(2 / 3) and s["a"]["recall"] == pytest.approx(2 / 3)
    assert (s["b"]["tp"], s["b"]["fp"], s["b"]["fn"]) == (1, 1, 1)
    assert s["c"]["precision"] == 1.0 and s["c"]["recall"] == 1.0


def _toy(n_per=3):
    """Three classes of 1-D-ish motions, actors x and y; one 'b' motion of actor
    x is made to look like class 'a' so it is retrieved wrongly."""
    t = np.linspace(0, 1, 20)[:, None]
    base = {"a": np.hstack([np.sin(4 * t), t]), "b": np.hstack([np.cos(4 * t), -t]), "c": np.hstack([t * 3, t * 0 + 1])}
    rng = np.random.default_rng(0)
    feats, recs = [], []
    for lab in "abc":
        for i in range(n_per):
            actor = "x" if i % 2 == 0 else "y"
            f = base[lab] + 0.01 * rng.normal(size=base[lab].shape)
            if lab == "b" and i == 0:
                f = base["a"] + 0.01 * rng.normal(size=base["a"].shape)
            feats.append(f)
            recs.append({"name": f"{lab}{i}", "label": lab, "actor": actor})
    return feats, recs


def test_evaluate_on_a_toy_set_all_in():
    feats, recs = _toy()
    cfg = {"feature_set": "toy"}
    res = evaluate(
        feats, recs, cfg, protocol="all", scaling="none", params=DistanceParams("none"), knn_k=4, progress=None
    )
    byname = {q["query"]: q for q in res.queries}
    # c0's two fellow c's are its nearest: R = 2, R-precision 1
    assert byname["c0"]["n_relevant"] == 2 and byname["c0"]["r_precision"] == 1.0
    # b0 looks like an 'a': its top match is an 'a' and its fellow b's rank after the three a's
    assert byname["b0"]["top1_label"] == "a" and byname["b0"]["r_precision"] == 0.0
    # over the exhaustive ranking the b's come 4th and 5th (after a0, a1, a2)
    assert byname["b0"]["average_precision_full"] == pytest.approx((1 / 4 + 2 / 5) / 2)
    # the kNN stage (4 neighbours per pose) never brings b1, b2 in: they count as not retrieved
    assert (
        byname["b0"]["n_candidates"] >= 2
        and byname["b0"]["average_precision"] <= byname["b0"]["average_precision_full"]
    )
    # a0: R = 2 (a1, a2) but b0 is as close as they are, so R-precision is 1/2 or 1
    assert byname["a0"]["n_relevant"] == 2
    assert res.classification["b"]["fn"] >= 1 and res.classification["a"]["fp"] >= 1
    assert res.mean_r_precision == pytest.approx(np.mean([q["r_precision"] for q in res.queries]))
    assert res.class_distance.shape == (3, 3)
    assert res.class_distance[2, 2] < res.class_distance[2, 0]


def test_evaluate_leave_one_actor_out_removes_the_actor():
    feats, recs = _toy()
    res = evaluate(
        feats,
        recs,
        {"feature_set": "toy"},
        protocol="loao",
        scaling="none",
        params=DistanceParams("none"),
        knn_k=4,
        progress=None,
    )
    # actors: i=0,2 -> x, i=1 -> y. Query a0 (x) sees only a1 (y) as relevant.
    byname = {q["query"]: q for q in res.queries}
    assert byname["a0"]["n_relevant"] == 1 and byname["a1"]["n_relevant"] == 2
    with pytest.raises(ValueError, match="protocol"):
        evaluate(feats, recs, {"feature_set": "toy"}, protocol="xx", progress=None)


def test_a_querys_own_copies_are_never_hits():
    feats, recs = _toy()
    for r in recs:
        r["source"] = f"/data/{r['name']}.amc"
    # A near-identical copy of b0 (say, time-warped): it would be b0's best hit.
    b0 = next(i for i, r in enumerate(recs) if r["name"] == "b0")
    feats.append(feats[b0] * 1.001)
    recs.append(
        {
            "name": "b0~w1.10",
            "label": "b",
            "actor": "x",
            "source": recs[b0]["source"],
            "copy_of": recs[b0]["source"],
            "augment": "warp1.10",
        }
    )
    for protocol in ("all", "loao"):
        res = evaluate(
            feats,
            recs,
            {"feature_set": "toy"},
            protocol=protocol,
            scaling="none",
            params=DistanceParams("none"),
            knn_k=4,
            progress=None,
        )
        byname = {q["query"]: q for q in res.queries}
        assert "b0~w1.10" not in byname  # copies are not queries either
        # b0 still looks like an 'a' and its copy neither counts as relevant nor is returned
        assert byname["b0"]["top1_label"] == "a" and byname["b0"]["top1"] != "b0~w1.10"
        assert byname["b0"]["n_relevant"] == (2 if protocol == "all" else 1)
        # other b queries may retrieve the copy: it is not their own
        assert byname["b1"]["n_relevant"] == 3  # b0, b2 and the copy (all of actor x)


def test_fixed_k_gives_distinct_precision_and_recall():
    feats, recs = _toy()
    res = evaluate(
        feats,
        recs,
        {"feature_set": "toy"},
        protocol="all",
        k=4,
        scaling="none",
        params=DistanceParams("none"),
        knn_k=4,
        progress=None,
    )
    c0 = next(q for q in res.queries if q["query"] == "c0")
    assert c0["k"] == 4 and c0["precision"] == 0.5 and c0["recall"] == 1.0


def test_knn_timing_reports_each_k():
    rng = np.random.default_rng(0)
    ix = TorqueIndex.from_features([rng.normal(size=(500, 6))], [{"name": "m"}], {"feature_set": "x"}, scaling="zscore")
    t = knn_timing(ix, ks=(4, 16), n_queries=20)
    assert set(t) == {4, 16} and all(v > 0 for v in t.values())


def test_eval_confusion_plot_has_colour_bar_and_full_names(tmp_path):
    pytest.importorskip("matplotlib")
    from types import SimpleNamespace

    import matplotlib.figure

    from torquematch.index.evaluate import plot_confusion

    names = ["rotateArmsBothBackward1Reps", "lieDownFloor", "kickLFront1Reps"]
    d = np.array([[1.0, 90.0, 2.0], [80.0, 1.0, 85.0], [2.5, 95.0, 1.0]])  # one far class
    res = SimpleNamespace(class_distance=d, classes=names, feature_set="T30", protocol="loo", mean_r_precision=0.5)
    seen = {}
    orig = matplotlib.figure.Figure.savefig

    def spy(fig, *a, **k):
        ax = fig.axes[0]
        seen["labels"] = [t.get_text() for t in ax.get_yticklabels()]
        seen["n_axes"] = len(fig.axes)
        seen["image"] = ax.images[0].get_array()
        return orig(fig, *a, **k)

    matplotlib.figure.Figure.savefig = spy
    try:
        plot_confusion([res], tmp_path / "c.png")
    finally:
        matplotlib.figure.Figure.savefig = orig
    assert seen["labels"] == names  # full class names
    assert seen["n_axes"] == 2  # the panel and its colour bar
    img = np.asarray(seen["image"])
    # per-row scale: the near classes of row 0 are not washed out by the far one
    assert img[0, 0] == 0.0 and img[0, 1] == 1.0 and 0.05 < img[0, 2] < 0.5
