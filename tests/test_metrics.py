"""Metrics on hand-computed cases (ties, weights), binned vs exact, SMIYC F1* on hand-made frames."""

import numpy as np
import pytest

from anomsynth.eval.metrics import (SIOU_THRESHOLDS, ComponentCounts, PixelHistogram, SizeRules, average_precision,
                                    best_f1, class_weights, f1_star, frame_components, pixel_weights,
                                    pr_auc_trapezoid)

# four pixels, a tie at 0.8 between an ID and an OOD pixel; the ID pixel of the tie weighs 2
SCORES = np.array([[0.9, 0.8], [0.8, 0.3]])
OOD = np.array([[True, False], [True, False]])
WEIGHT = np.array([[1.0, 2.0], [1.0, 1.0]])


def test_average_precision_by_hand_with_ties_and_weights():
    # thresholds 0.9: P=1, R=1/2; 0.8: tp=2, fp=2 -> P=1/2, R=1; 0.3: P=2/5, R=1
    assert average_precision(SCORES, OOD, WEIGHT) == pytest.approx(0.5 * 1 + 0.5 * 0.5)
    # unweighted: at 0.8 fp=1 -> P=2/3
    assert average_precision(SCORES, OOD) == pytest.approx(0.5 + 0.5 * 2 / 3)
    # trapezoid through (0,1), (1/2,1), (1,1/2), (1,2/5)
    assert pr_auc_trapezoid(SCORES, OOD, WEIGHT) == pytest.approx(0.5 + 0.5 * 0.75)
    f1, threshold = best_f1(SCORES, OOD, WEIGHT)
    assert f1 == pytest.approx(2 / 3) and threshold == pytest.approx(0.8)  # tie 0.9 / 0.8: the lower one


def test_zero_weight_pixels_are_ignored():
    w = WEIGHT.copy()
    w[1, 1] = 0.0
    scores = SCORES.copy()
    scores[1, 1] = 100.0  # an ignored ID pixel with the highest score changes nothing
    assert average_precision(scores, OOD, w) == pytest.approx(0.75)
    h = PixelHistogram(0, 100, 1000)
    h.update(scores, OOD, w)
    assert h.average_precision() == pytest.approx(0.75)


def test_histogram_matches_hand_case_and_sklearn():
    h = PixelHistogram(0.0, 1.0, 10)
    h.update(SCORES, OOD, WEIGHT)
    assert h.average_precision() == pytest.approx(0.75)
    assert h.auc_trapezoid() == pytest.approx(0.875)
    f1, k, threshold = h.best_f1()
    assert f1 == pytest.approx(2 / 3) and k == 8 and threshold == pytest.approx(0.8)


def test_class_weights_definition():
    counts = np.array([10, 30, 10, 5])  # void, ID a, ID b, OOD
    w = class_weights(counts, ood_ids=[3])
    # f = (3/4, 1/4), sum f^2 = 5/8 -> w = f / (5/8)
    assert w == pytest.approx([0.0, 1.2, 0.4, 1.0])
    f = np.array([0.75, 0.25])
    assert (f * w[1:3]).sum() == pytest.approx(1.0)  # mean weight of a training ID pixel is 1
    assert class_weights(np.array([0, 7, 7, 1]), ood_ids=[3]) == pytest.approx([0, 1, 1, 1])  # uniform -> 1
    label = np.array([[0, 1], [2, 3]])
    ood, void = label == 3, label == 0
    assert pixel_weights(label, w, ood, void) == pytest.approx(np.array([[0.0, 1.2], [0.4, 1.0]]))


@pytest.mark.parametrize("seed", [0, 1])
def test_binned_equals_exact_when_bins_separate_scores(seed):
    rng = np.random.default_rng(seed)
    scores = rng.integers(0, 50, size=(2, 20, 30)) / 49.0  # many ties
    ood = rng.random(scores.shape) < 0.1 + 0.5 * scores
    weight = rng.choice([0.0, 0.5, 1.0, 3.0], size=scores.shape)
    h = PixelHistogram(0.0, 1.0, 49 * 8)
    for k in range(2):  # image by image
        h.update(scores[k], ood[k], weight[k])
    assert h.average_precision() == pytest.approx(average_precision(scores, ood, weight), abs=1e-12)
    assert h.auc_trapezoid() == pytest.approx(pr_auc_trapezoid(scores, ood, weight), abs=1e-12)
    f1, _, threshold = h.best_f1()
    exact_f1, exact_threshold = best_f1(scores, ood, weight)
    assert f1 == pytest.approx(exact_f1, abs=1e-12) and threshold == pytest.approx(exact_threshold)


def test_binned_close_to_exact_on_continuous_scores_and_merge():
    rng = np.random.default_rng(3)
    scores = rng.normal(size=(40, 50)) + 1.5 * (rng.random((40, 50)) < 0.2)
    ood = scores + rng.normal(scale=0.8, size=scores.shape) > 1.2
    a, b = PixelHistogram(scores.min(), scores.max()), PixelHistogram(scores.min(), scores.max())
    a.update(scores[:20], ood[:20])
    b.update(scores[20:], ood[20:])
    a.merge(b)
    assert a.average_precision() == pytest.approx(average_precision(scores, ood), abs=2e-4)
    assert a.auc_trapezoid() == pytest.approx(pr_auc_trapezoid(scores, ood), abs=2e-4)
    assert a.average_precision() != pytest.approx(0.0)
    with pytest.raises(ValueError):
        a.merge(PixelHistogram(0, 1))


def _frame():
    """10x10: GT A = 3x3 at rows 1-3, cols 1-3; GT B = 2x2 at rows 6-7, cols 6-7.
    Prediction p1 = rows 1-3, cols 1-4 plus (4,1), (4,2): 14 px covering A; p2 = pixel (9,0)."""
    ood = np.zeros((10, 10), bool)
    ood[1:4, 1:4] = True
    ood[6:8, 6:8] = True
    pred = np.zeros((10, 10), bool)
    pred[1:4, 1:5] = True
    pred[4, 1:3] = True
    pred[9, 0] = True
    return pred, ood, np.zeros_like(ood)


def test_frame_components_by_hand():
    pred, ood, void = _frame()
    frame = frame_components(pred, ood, void, rules=SizeRules(1, 0))
    assert sorted(frame.siou) == pytest.approx([0.0, 9 / 14])
    assert sorted(frame.ppv) == pytest.approx([0.0, 9 / 14])
    counts = ComponentCounts()
    counts.update(frame)
    # tau <= 0.60 (8 values): TP 1, FN 1, FP 1 (p2) -> F1 1/2; tau 0.65..0.75: TP 0, FN 2, FP 2 -> 0
    assert counts.f1_per_threshold() == pytest.approx([0.5] * 8 + [0.0] * 3)
    assert counts.f1_star() == pytest.approx(4 / 11)
    assert f1_star([(pred, ood, void, None)], SizeRules(1, 0)) == pytest.approx(4 / 11)


def test_size_rules_and_void():
    pred, ood, void = _frame()
    frame = frame_components(pred, ood, void, rules=SizeRules(min_pred_size=3, min_gt_size=5))
    assert list(frame.siou) == pytest.approx([9 / 14])  # B (4 px) ignored
    assert list(frame.ppv) == pytest.approx([9 / 14])  # p2 (1 px) discarded
    void2 = void.copy()
    void2[4, 1:3] = True  # predicted pixels on void are dropped: p1 becomes exactly A plus col 4
    frame = frame_components(pred, ood, void2, rules=SizeRules(1, 0))
    assert max(frame.siou) == pytest.approx(9 / 12)
    assert SizeRules.scaled(1024, 2048) == SizeRules(500, 100)


def test_siou_adjustment_for_components_covering_two_gt_and_weights():
    ood = np.zeros((4, 8), bool)
    ood[0:2, 0:2] = True  # C
    ood[0:2, 4:6] = True  # D
    pred = np.zeros_like(ood)
    pred[0:2, 0:6] = True  # one component over both, 4 ID pixels between them
    void = np.zeros_like(ood)
    frame = frame_components(pred, ood, void, rules=SizeRules(1, 0))
    assert frame.siou == pytest.approx([0.5, 0.5])  # 4 / (12 + 4 - 4 - 4)
    assert frame.ppv == pytest.approx([8 / 12])
    weight = np.where(ood, 1.0, 0.5)
    frame = frame_components(pred, ood, void, weight, SizeRules(1, 0))
    assert frame.siou == pytest.approx([4 / 6, 4 / 6])  # ID pixels weigh 0.5: |pred| = 10
    assert frame.ppv == pytest.approx([0.8])


def test_f1_star_thresholds_and_eight_connectivity():
    assert len(SIOU_THRESHOLDS) == 11 and SIOU_THRESHOLDS[0] == 0.25 and SIOU_THRESHOLDS[-1] == 0.75
    ood = np.zeros((5, 5), bool)
    ood[1, 1] = ood[2, 2] = True  # diagonal neighbours: one component under 8-connectivity
    frame = frame_components(ood.copy(), ood, np.zeros_like(ood), rules=SizeRules(1, 0))
    assert len(frame.siou) == 1 and frame.siou[0] == pytest.approx(1.0)
    counts = ComponentCounts()
    counts.update(frame)
    assert counts.f1_star() == pytest.approx(1.0)
