"""SegmentMeIfYouCan's full metric set and the calibrated-threshold figures, on hand-made maps
whose values are worked out by hand in the comments (ties, weights, empty maps)."""

import dataclasses
import json

import numpy as np
import pytest

from anomsynth.analysis.fusion import Calibration
from anomsynth.analysis.operating_point import OperatingPoint
from anomsynth.errors import AnomsynthError
from anomsynth.eval import bootstrap as B
from anomsynth.eval.cache import Cache
from anomsynth.eval.config import eval_analysis_base
from anomsynth.eval.datasets import Source
from anomsynth.eval.method_names import resolve
from anomsynth.eval.metrics import (
    ComponentCounts,
    PixelHistogram,
    SizeRules,
    auroc,
    fpr_at_tpr,
    frame_components,
)
from anomsynth.eval.report import markdown_table, on_detector_scale, operating_point
from anomsynth.eval.statistics import KINDS, CalibratedFigures, ComponentFigures, Frame, evaluate_method

# six pixels: P = 3, N = 3, a tie at 0.8 (OOD and ID) and at 0.3 (OOD and ID)
SCORES = np.array([[0.9, 0.8, 0.8], [0.3, 0.3, 0.1]])
OOD = np.array([[True, True, False], [True, False, False]])


def test_auroc_and_fpr95_by_hand_with_ties():
    # points from the top: 0.9 (FPR 0, TPR 1/3), 0.8 (1/3, 2/3), 0.3 (2/3, 1), 0.1 (1, 1);
    # trapezoids 0 + 1/3 * (1/3 + 2/3) / 2 + 1/3 * (2/3 + 1) / 2 + 1/3 * 1 = 7/9
    # (= the share of (OOD, ID) pairs ordered correctly, a tie counting half: (3 + 2.5 + 1.5) / 9)
    assert auroc(SCORES, OOD) == pytest.approx(7 / 9)
    h = PixelHistogram(0.0, 1.0, 10)
    h.update(SCORES, OOD)
    assert h.auroc() == pytest.approx(7 / 9)
    # TPR first reaches 0.95 at 0.3 (TPR 1), where FPR = 2/3; 0.6 is first reached at 0.8 (FPR 1/3)
    assert fpr_at_tpr(SCORES, OOD) == pytest.approx(2 / 3) and h.fpr_at_tpr(0.95) == pytest.approx(2 / 3)
    assert fpr_at_tpr(SCORES, OOD, tpr_level=0.6) == pytest.approx(1 / 3) and h.fpr_at_tpr(0.6) == pytest.approx(1 / 3)
    summary = h.summary()
    assert summary["auroc"] == pytest.approx(7 / 9) and summary["fpr95"] == pytest.approx(2 / 3)


def test_weighted_auroc_and_fpr95_by_hand():
    # the ID pixel of the 0.8 tie weighs 2: N = 4; points (0, 1/3), (1/2, 2/3), (3/4, 1), (1, 1)
    # area 1/2 * (1/3 + 2/3) / 2 + 1/4 * (2/3 + 1) / 2 + 1/4 = 17/24; FPR at TPR 1: 3/4
    weight = np.array([[1.0, 1.0, 2.0], [1.0, 1.0, 1.0]])
    assert auroc(SCORES, OOD, weight) == pytest.approx(17 / 24)
    assert fpr_at_tpr(SCORES, OOD, weight) == pytest.approx(3 / 4)
    h = PixelHistogram(0.0, 1.0, 10)
    h.update(SCORES, OOD, weight)
    assert h.auroc() == pytest.approx(17 / 24) and h.fpr_at_tpr() == pytest.approx(3 / 4)


def test_pixel_figures_of_empty_and_one_class_maps_are_nan():
    empty = PixelHistogram(0.0, 1.0, 10)
    assert np.isnan(empty.auroc()) and np.isnan(empty.fpr_at_tpr())
    only_id = PixelHistogram(0.0, 1.0, 10)
    only_id.update(SCORES, np.zeros_like(OOD))
    assert np.isnan(only_id.auroc()) and np.isnan(only_id.fpr_at_tpr())
    assert np.isnan(auroc(SCORES, np.zeros_like(OOD))) and np.isnan(fpr_at_tpr(SCORES, np.ones_like(OOD)))
    # a constant map: one point (1, 1) after (0, 0), the diagonal; FPR95 = 1
    flat = PixelHistogram(0.0, 1.0, 10)
    flat.update(np.full(SCORES.shape, 0.5), OOD)
    assert flat.auroc() == pytest.approx(0.5) and flat.fpr_at_tpr() == pytest.approx(1.0)


def test_binned_auroc_and_fpr95_equal_sklearn_when_bins_separate_scores():
    rng = np.random.default_rng(0)
    scores = np.round(rng.random((40, 40)) * 50) / 50  # 51 distinct values, many ties
    ood = rng.random((40, 40)) < scores * 0.6
    weight = rng.choice([0.0, 0.5, 1.0, 2.0], size=scores.shape)
    h = PixelHistogram(0.0, 1.0, 1000)
    h.update(scores, ood, weight)
    assert h.auroc() == pytest.approx(auroc(scores, ood, weight), abs=1e-12)
    assert h.fpr_at_tpr() == pytest.approx(fpr_at_tpr(scores, ood, weight), abs=1e-12)


def _two_components_frame():
    """8 x 8: GT A (rows 0-1, cols 0-1) covered by p1 (rows 0-1, cols 0-2); GT B (rows 5-6,
    cols 5-6) missed; p2 (rows 5-6, cols 0-1) on no GT."""
    ood = np.zeros((8, 8), bool)
    ood[0:2, 0:2] = True
    ood[5:7, 5:7] = True
    pred = np.zeros((8, 8), bool)
    pred[0:2, 0:3] = True
    pred[5:7, 0:2] = True
    return pred, ood, np.zeros_like(ood)


def test_siou_ppv_and_f1_at_three_thresholds_by_hand():
    pred, ood, void = _two_components_frame()
    frame = frame_components(pred, ood, void, rules=SizeRules(1, 1))
    # sIoU(A) = 4 / 6, sIoU(B) = 0; PPV(p1) = 4 / 6, PPV(p2) = 0
    counts = ComponentCounts()
    counts.update(frame)
    s = counts.summary()
    assert s["siou_gt"] == pytest.approx(1 / 3) and s["ppv"] == pytest.approx(1 / 3)
    # tau <= 0.65 (9 values): TP 1, FN 1, FP 1 (p2) -> 1/2; tau 0.70, 0.75: TP 0, FN 2, FP 2 -> 0
    assert s["f1_25"] == pytest.approx(0.5) and s["f1_50"] == pytest.approx(0.5) and s["f1_75"] == 0.0
    assert s["f1_star"] == pytest.approx(9 * 0.5 / 11)
    # an empty map on a frame with one GT component (C, 4 px): sIoU 0, no predicted component
    ood2 = np.zeros((8, 8), bool)
    ood2[3:5, 3:5] = True
    counts.update(frame_components(np.zeros_like(ood2), ood2, np.zeros_like(ood2), rules=SizeRules(1, 1)))
    # and an empty map on an empty frame: nothing changes
    counts.update(frame_components(np.zeros_like(ood2), np.zeros_like(ood2), np.zeros_like(ood2),
                                   rules=SizeRules(1, 1)))
    s = counts.summary()
    assert s["siou_gt"] == pytest.approx((2 / 3) / 3) and s["ppv"] == pytest.approx(1 / 3)
    # tau <= 0.65: TP 1, FN 2, FP 1 -> 2 / 5; above: 0
    assert s["f1_25"] == pytest.approx(0.4) and s["f1_75"] == 0.0 and s["f1_star"] == pytest.approx(9 * 0.4 / 11)
    nothing = ComponentCounts().summary()
    assert all(np.isnan(nothing[k]) for k in ("siou_gt", "ppv", "f1_25", "f1_50", "f1_75", "f1_star"))


def _frames_of(maps, oods, labels=None):
    out = []
    for i, (anomaly, ood) in enumerate(zip(maps, oods)):
        label = np.where(ood, 9, 1) if labels is None else labels[i]
        out.append(Frame(i, f"f{i}", np.asarray(anomaly, np.float32), label, np.asarray(ood, bool),
                         np.zeros(np.shape(ood), bool)))
    return out


def test_component_bootstrap_samples_at_the_full_sample_are_the_point_estimates():
    pred, ood, _ = _two_components_frame()
    ood2 = np.zeros((8, 8), bool)
    ood2[3:5, 3:5] = True
    frames = _frames_of([pred.astype(float), np.zeros((8, 8))], [ood, ood2])
    table = np.ones(16)
    figures = ComponentFigures(2, {"smiyc": SizeRules(1, 1)}, table, {k: (lambda a: a > 0.5) for k in KINDS})
    for f in frames:
        figures.add(f)
    point = figures.summary("unweighted", "smiyc")
    samples = figures.samples(np.ones((1, 2)), "unweighted", "smiyc")
    for key in ("f1_star", "f1_25", "f1_50", "f1_75", "siou_gt", "ppv"):
        assert samples[key][0] == pytest.approx(point[key]), key
    # a resample that draws frame 0 twice: sIoU (2/3 + 0) * 2 / 4, F1@0.25 = 2*2 / (2*2 + 2 + 2)
    twice = figures.samples(np.array([[2, 0]]), "unweighted", "smiyc")
    assert twice["siou_gt"][0] == pytest.approx(1 / 3) and twice["f1_25"][0] == pytest.approx(0.5)
    # a resample of the empty-map frame alone: no predicted component -> PPV nan, F1 0
    alone = figures.samples(np.array([[0, 2]]), "unweighted", "smiyc")
    assert np.isnan(alone["ppv"][0]) and alone["f1_star"][0] == 0.0


def test_bootstrap_auroc_and_fpr95_binned_vectorised():
    pos = np.array([[0, 1, 1, 1], [0, 0, 0, 2]], float)  # bins low .. high
    neg = np.array([[1, 1, 1, 0], [2, 0, 0, 0]], float)
    # row 0, from the top bin down: (FPR, TPR) = (0, 1/3), (1/3, 2/3), (2/3, 1), (1, 1): the hand
    # case above, AUROC 7/9, FPR at TPR 1 = 2/3; row 1: perfect separation -> AUROC 1, FPR95 0
    assert B.auroc_binned(pos, neg) == pytest.approx([7 / 9, 1.0])
    assert B.fpr_at_tpr_binned(pos, neg) == pytest.approx([2 / 3, 0.0])
    assert np.isnan(B.auroc_binned(np.zeros(4), np.ones(4))) and np.isnan(B.fpr_at_tpr_binned(np.ones(4), np.zeros(4)))


def test_calibrated_figures_by_hand_with_a_tie_at_the_threshold():
    # frame a: scores [[0.9, 0.5], [0.7, 0.1]], OOD the top row; threshold 0.5: 0.5 is not above it
    #   -> TP 1 (0.9), FN 1 (0.5), FP 1 (0.7), 2 ID pixels
    # frame b (ID only): [[0.6, 0.2], [0.2, 0.2]] -> FP 1, 4 ID pixels
    a_ood = np.array([[True, True], [False, False]])
    frames = _frames_of([[[0.9, 0.5], [0.7, 0.1]], [[0.6, 0.2], [0.2, 0.2]]], [a_ood, np.zeros((2, 2), bool)])
    table = np.zeros(16)
    table[1], table[9] = 2.0, 1.0  # the ID class (1) weighs 2
    cal = CalibratedFigures(0.5, 0.01, 2, SizeRules(1, 1), table)
    for f in frames:
        cal.add(f)
    counts = np.ones((1, 2))
    u, u_samples = cal.summary("unweighted", counts)
    # TP 1, FP 2, FN 1, ID 6 -> precision 1/3, recall 1/2, F1 2/5, ID FPR 1/3
    assert (u["precision"], u["recall"], u["f1"], u["id_fpr"]) == pytest.approx((1 / 3, 0.5, 0.4, 1 / 3))
    assert u["threshold"] == 0.5 and u["fpr_target"] == 0.01
    # components: GT = the top row (2 px); predicted (0,0)+(1,0) in frame a (one 8-connected
    # component, sIoU 1 / 3, PPV 1/2) and (0,0) in frame b (PPV 0). tau 0.25, 0.30: TP 1, FN 0,
    # FP 1 -> 2/3; tau 0.35 .. 0.50: TP 0, FN 1, FP 1 -> 0; tau >= 0.55: FP 2 -> 0. F1* = 4/33
    assert u["f1_star"] == pytest.approx(4 / 33) and u["siou_gt"] == pytest.approx(1 / 3)
    assert u["ppv"] == pytest.approx(0.25)
    for key in ("precision", "recall", "f1", "id_fpr", "f1_star"):
        assert u_samples[key][0] == pytest.approx(u[key]) and u["ci95"][key] == pytest.approx([u[key], u[key]])
    w, _ = cal.summary("weighted", counts)
    # ID pixels weigh 2: TP 1, FP 4, FN 1, ID 12 -> precision 1/5, recall 1/2, F1 2/7, ID FPR 1/3
    assert (w["precision"], w["recall"], w["f1"], w["id_fpr"]) == pytest.approx((0.2, 0.5, 2 / 7, 1 / 3))


def _hand_made_cache(tmp_path, n=6, with_ood=True):
    """``n`` cached 16 x 20 maps of ``ours``; a vehicle (OOD) in 4 of 6 frames when ``with_ood``."""
    cache, method = Cache(tmp_path), resolve("ours")
    rng = np.random.default_rng(1)
    names = []
    for i in range(n):
        label = np.ones((16, 20), np.uint8)  # RUGD class 1 (dirt): ID
        label[4:9, 5:11] = 8 if (i % 3 and with_ood) else 1  # vehicle (OOD)
        anomaly = rng.random((16, 20)).astype(np.float32) * 0.5 + (label == 8) * 0.4
        t = {"edit": 1.0, "analysis": 0.1, "edit_key": "k"}
        cache.write({"name": f"im{i}", "label": label, "maps": {"ours": anomaly}, "timings": {"ours": t}, "edits": {}},
                    {"ours": method})
        names.append(f"im{i}")
    return cache, method, names, Source("world", str(tmp_path))


def _results(rows, point):
    return json.loads(json.dumps({"dataset": "world", "subset": "ood", "n_images": 6, "model": "m",
                                  "bootstrap": {"resamples": 50, "seed": 0}, "operating_point": point,
                                  "methods": [{k: v for k, v in r.items() if k != "_samples"} for r in rows]}))


def test_evaluate_method_on_a_hand_made_cache(tmp_path):
    """The whole row of results.json from cached maps: the new keys, their intervals, the
    calibrated blocks at two rates."""
    cache, method, names, source = _hand_made_cache(tmp_path)
    table = np.ones(256)
    counts = B.resample_counts(len(names), 50, seed=0)
    row = evaluate_method(method, names, cache, source, table, 1024, None, counts,
                          calibrated={"0.01": 0.45, "0.05": 0.3})
    for kind in KINDS:
        block = row[kind]
        for key in ("ap", "auc_trapz", "auroc", "fpr95", "siou_gt", "ppv", "f1_25", "f1_50", "f1_75", "f1_star"):
            assert np.isfinite(block[key]), key
            lo, hi = block["ci95"][key]
            assert lo <= block[key] + 1e-9 or key == "fpr95", key
            assert lo <= hi, key
        assert 0.5 < block["auroc"] <= 1.0 and 0.0 <= block["fpr95"] <= 1.0
        strict, loose = block["calibrated"]["0.01"], block["calibrated"]["0.05"]
        assert strict["threshold"] == 0.45 and strict["fpr_target"] == 0.01 and 0.0 < strict["id_fpr"] < 1.0
        # a lower threshold flags more: recall and the ID false-positive rate rise
        assert loose["recall"] >= strict["recall"] and loose["id_fpr"] > strict["id_fpr"]
    # unweighted: ID scores uniform on [0, 0.5) -> 10 % above 0.45, 40 % above 0.3 (within sampling)
    assert row["unweighted"]["calibrated"]["0.01"]["id_fpr"] == pytest.approx(0.1, abs=0.03)
    assert row["unweighted"]["calibrated"]["0.05"]["id_fpr"] == pytest.approx(0.4, abs=0.05)
    none = evaluate_method(method, names, cache, source, table, 1024, None, counts)
    assert none["weighted"]["calibrated"] is None
    assert none["weighted"]["ap"] == row["weighted"]["ap"]  # the calibrated figures change nothing else
    point = {"fprs": [0.01, 0.05], "thresholds": {"0.01": 0.45, "0.05": 0.3}, "id_images": 3, "pixels": 900}
    text = markdown_table(_results([row], point))
    assert "| AUROC | FPR95 |" in text and "sIoU (GT)" in text and "F1 @0.75" in text
    assert "1% -> 0.45, 5% -> 0.3" in text and "| `ours` | unweighted |" in text
    assert "| `ours` | 1% | 0.45 |" in text and "| `ours` | 5% | 0.3 |" in text
    missing = markdown_table(_results([none], {"fprs": [0.01], "thresholds": None, "missing": "no calibration"}))
    assert "Calibrated thresholds: n/a (no calibration)" in missing


def test_id_images_alone_give_the_measured_false_positive_rate(tmp_path):
    """``--subset id``: no OOD pixel, so no AP, AUROC or F1*; the calibrated blocks still give
    the share of ID pixels above each threshold."""
    cache, method, names, source = _hand_made_cache(tmp_path, with_ood=False)
    maps = [cache.load_map(method, name)[0] for name in names]
    expected = float(np.mean(np.concatenate([m.ravel() for m in maps]) > 0.45))
    row = evaluate_method(method, names, cache, source, np.ones(256), 1024, None,
                          B.resample_counts(len(names), 20, seed=0), calibrated={"0.01": 0.45})
    block = row["unweighted"]
    assert all(np.isnan(block[k]) for k in ("ap", "auroc", "fpr95", "f1_star", "siou_gt"))
    assert block["calibrated"]["0.01"]["id_fpr"] == pytest.approx(expected)
    assert np.isnan(block["calibrated"]["0.01"]["recall"])
    lo, hi = block["calibrated"]["0.01"]["ci95"]["id_fpr"]
    assert lo <= expected <= hi
    text = markdown_table(_results([row], {"fprs": [0.01], "thresholds": {"0.01": 0.45}, "id_images": 3,
                                           "pixels": 900}))
    assert f"| {expected:.4f} [" in text
    with pytest.raises(AnomsynthError, match="subset id"):
        Source("rugd", str(tmp_path), subset="id")


def test_calibrated_threshold_only_for_the_detectors_maps(tmp_path):
    assert on_detector_scale(resolve("ours")) and on_detector_scale(resolve("oracle"))
    assert on_detector_scale(resolve("forward")) and on_detector_scale(resolve("ours[samples=3]"))
    assert not on_detector_scale(resolve("rgb")) and not on_detector_scale(resolve("gmm"))
    assert not on_detector_scale(resolve("ssim"))
    assert operating_point(str(tmp_path), [0.01]) == {"fprs": [0.01], "thresholds": None,
                                                      "missing": "the model has no calibration"}
    Calibration({}).save(tmp_path / "calibration.json")
    assert "no operating point" in operating_point(str(tmp_path), [0.01])["missing"]
    point = OperatingPoint.from_maps([np.arange(100, dtype=np.float32).reshape(10, 10)])
    Calibration({}, operating_point=point).save(tmp_path / "calibration.json")
    found = operating_point(str(tmp_path), [0.01, 0.05, 0.2])
    assert found["thresholds"]["0.01"] == pytest.approx(point.threshold_at(0.01))
    assert found["thresholds"]["0.2"] == pytest.approx(79.2)  # the 0.8 quantile of 0 .. 99
    assert found["id_images"] == 1 and found["pixels"] == 100
    lab = dataclasses.replace(eval_analysis_base(), features="lab")
    assert "not the fused one" in operating_point(str(tmp_path), [0.01], lab)["missing"]


def test_eval_fpr_option_reads_a_list_of_rates():
    import argparse

    from anomsynth.cli.eval import _rates

    assert _rates("0.01,0.05") == (0.01, 0.05) and _rates("0.1") == (0.1,)
    with pytest.raises(argparse.ArgumentTypeError, match="--fpr takes rates like 0.01,0.05"):
        _rates("one percent")
