"""Metrics on hand-computed cases (ties, weights), binned vs exact, SMIYC F1* on hand-made frames."""

import numpy as np
import pytest

from anomsynth.eval.metrics import (
    SIOU_THRESHOLDS,
    ComponentCounts,
    PixelHistogram,
    SizeRules,
    average_precision,
    best_f1,
    class_weights,
    f1_star,
    frame_components,
    pixel_weights,
    pr_auc_trapezoid,
)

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


# ------------------------------------------------------------------------------------------
# Size rules at the evaluated resolution, bootstrap, the authors' definitions, attribution

from anomsynth.eval import authors as A  # noqa: E402
from anomsynth.eval import bootstrap as B  # noqa: E402


def test_size_rules_scaled_with_a_floor():
    assert SizeRules.scaled(64, 80) == SizeRules(4, 4)  # SMIYC's 500 / 100 px would be 1 / 0 px here
    assert SizeRules.paper(64, 80) == SizeRules(7, 7)  # 500 px * 5120 / (550 * 688) = 6.8
    assert SizeRules.paper(550, 688) == SizeRules(500, 500)
    assert SizeRules.scaled(64, 80, floor=1) == SizeRules(1, 1)


def _images(seed=0, n=6, h=20, w=30):
    rng = np.random.default_rng(seed)
    scores = rng.normal(size=(n, h, w))
    ood = scores + rng.normal(scale=1.0, size=scores.shape) > 1.3
    weight = rng.choice([0.0, 0.5, 1.0, 2.0], size=scores.shape)
    return scores, ood, weight


def _per_image(scores, ood, weight, bins):
    hist = PixelHistogram(scores.min(), scores.max(), bins)
    out = np.zeros((len(scores), 2, bins))
    for i in range(len(scores)):
        k = hist.bin_index(scores[i]).ravel()
        y, w = ood[i].ravel(), weight[i].ravel()
        out[i, 0] = np.bincount(k[y], weights=w[y], minlength=bins)
        out[i, 1] = np.bincount(k[~y], weights=w[~y], minlength=bins)
    return out


def test_bootstrap_ap_at_full_sample_equals_exact_ap():
    scores, ood, weight = _images()
    pooled = B.pooled(np.ones((1, len(scores))), _per_image(scores, ood, weight, B.COARSE_BINS))[0]
    exact_ap = average_precision(scores, ood, weight)
    assert B.average_precision_binned(pooled[0], pooled[1]) == pytest.approx(exact_ap, abs=5e-3)
    assert B.auc_trapezoid_binned(pooled[0], pooled[1]) == pytest.approx(
        pr_auc_trapezoid(scores, ood, weight), abs=5e-3
    )
    # where bins separate the scores the binned figures are the exact ones
    ties = np.round(scores * 4) / 4
    pooled = B.pooled(np.ones((1, len(ties))), _per_image(ties, ood, weight, 400))[0]
    assert B.average_precision_binned(pooled[0], pooled[1]) == pytest.approx(
        average_precision(ties, ood, weight), abs=1e-12
    )
    assert B.auc_trapezoid_binned(pooled[0], pooled[1]) == pytest.approx(pr_auc_trapezoid(ties, ood, weight), abs=1e-12)


def test_bootstrap_resamples_images_and_intervals_bracket_the_estimate():
    counts = B.resample_counts(6, 500, seed=3)
    assert counts.shape == (500, 6) and (counts.sum(1) == 6).all()
    assert np.array_equal(counts, B.resample_counts(6, 500, seed=3))
    assert not np.array_equal(counts, B.resample_counts(6, 500, seed=4))
    scores, ood, weight = _images(n=12)
    per_image = _per_image(scores, ood, weight, B.COARSE_BINS)
    pooled = B.pooled(B.resample_counts(12, 1000, seed=0), per_image)
    samples = B.average_precision_binned(pooled[:, 0], pooled[:, 1])
    lo, hi = B.interval(samples)
    point = average_precision(scores, ood, weight)
    assert lo < point < hi and 0.02 < hi - lo < 0.5
    # one image drawn twice counts twice: the pooled histogram of counts (2, 0, ...) = 2 x image 0
    one = B.pooled(np.array([[2] + [0] * 11]), per_image)[0]
    assert np.allclose(one, 2 * per_image[0])


def test_f1_star_from_tallies_matches_component_counts():
    pred, ood, void = _frame()
    frame = frame_components(pred, ood, void, rules=SizeRules(1, 0))
    counts = ComponentCounts()
    counts.update(frame)
    counts.update(frame)
    tallies = np.stack([frame.tallies(), frame.tallies()])
    assert B.f1_star_from_tallies(B.pooled(np.ones((1, 2)), tallies))[0] == pytest.approx(counts.f1_star())
    assert B.f1_star_from_tallies(frame.tallies()) == pytest.approx(4 / 11)


def test_intervals_separate_and_paired_difference():
    assert B.intervals_separate([0.5, 0.6], [0.3, 0.45]) and B.intervals_separate([0.1, 0.2], [0.3, 0.4])
    assert not B.intervals_separate([0.3, 0.5], [0.45, 0.6]) and not B.intervals_separate(
        [0.1, float("nan")], [0.3, 0.4]
    )
    rng = np.random.default_rng(0)
    b = rng.normal(0.4, 0.05, size=1000)
    d = B.paired_difference(0.5, 0.4, b + 0.1, b)  # A is B + 0.1 on every resample
    assert d["difference"] == pytest.approx(0.1) and d["ci95"] == pytest.approx([0.1, 0.1]) and d["excludes_zero"]
    # unpaired intervals overlap, the paired difference is still clear
    assert not B.intervals_separate(B.interval(b + 0.1), B.interval(b))
    d = B.paired_difference(0.4, 0.4, b, b[::-1])
    assert not d["excludes_zero"] and d["ci95"][0] < 0 < d["ci95"][1]


def test_authors_weighted_auprc_by_hand():
    s, y = np.array([0.9, 0.8, 0.8, 0.3]), np.array([1.0, 0.5, 1.0, 0.0])
    # points: 0.9 -> TP 1, N 1 (P 1, R 0.4); 0.8 -> TP 2.5, N 3 (P 5/6, R 1): cut at full recall
    assert A.weighted_auprc(s, y) == pytest.approx(0.4 * 1 + 0.6 * (1 + 5 / 6) / 2)
    # perfect map (score = soft label): 1 -> TP 2, N 2 (R 0.8); 0.5 -> TP 2.5, N 3
    assert A.weighted_auprc(y, y) == pytest.approx(0.8 + 0.2 * (1 + 5 / 6) / 2)
    # interpolation: raw precisions 0, 1/2, 2/3 all become 2/3
    assert A.weighted_auprc(np.array([0.9, 0.8, 0.7]), np.array([0.0, 1.0, 1.0])) == pytest.approx(2 / 3)
    # invalid (void) pixels leave the curve
    assert A.weighted_auprc(np.r_[s, 1.0], np.r_[y, 0.0], np.r_[np.ones(4, bool), False]) == pytest.approx(0.95)


def test_authors_auprc_binned_equals_exact():
    rng = np.random.default_rng(2)
    s = rng.random(4000)
    y = np.clip(rng.random(4000) * (s > 0.6) + 0.05 * rng.random(4000), 0, 1)
    hist = PixelHistogram(0.0, 1.0, 1 << 16)
    k = hist.bin_index(s)
    y_mass, count = np.bincount(k, weights=y, minlength=hist.bins), np.bincount(k, minlength=hist.bins)
    assert A.auprc_binned(y_mass, count) == pytest.approx(A.weighted_auprc(s, y), abs=1e-5)
    k = (np.array([0.9, 0.8, 0.8, 0.3]) * 10).astype(int)
    y4 = np.array([1.0, 0.5, 1.0, 0.0])
    assert A.auprc_binned(np.bincount(k, y4, 10), np.bincount(k, minlength=10)) == pytest.approx(0.95)


def test_authors_soft_labels_and_segment_f1_by_hand():
    # 4 training frames: class 3 on all of them, class 4 on one, class 17 (OOD) never
    image_counts = np.zeros(25)
    image_counts[3], image_counts[4] = 4, 1
    y = A.image_frequency_labels(image_counts, 4, ood_ids=[17])
    assert y[3] == 0.0 and y[4] == pytest.approx(0.75) and y[17] == 1.0 and y[5] == 1.0
    label = np.full((4, 4), 4)
    label[:2, :2] = 17  # a 4 px anomaly; class 4 covers 12 px
    segments = A.label_segments(label, min_size=4)
    assert sorted(np.unique(segments)) == [1, 2]
    scores = np.where(label == 17, 1.0, 0.1)
    tallies = A.segment_tallies(segments, scores, y[label])
    # anomaly (y=1) above every threshold: TP 1; class 4 (y=0.75) below: FN 0.75, TN 0.25
    assert tallies[:, 0] == pytest.approx([1.0, 0.0, 0.75, 0.25])
    f1, best = A.segment_f1(tallies)
    assert f1 == pytest.approx(2 / (2 + 0.75)) and best == 0
    # a segment under the size rule joins the rest (id 0), labelled by its first pixel (row-major)
    label[3, 3] = 3
    segments = A.label_segments(label, min_size=2)
    assert segments[3, 3] == 0 and (segments > 0).sum() == 15
    tallies = A.segment_tallies(segments, np.where(label == 3, 0.95, scores), y[label])
    assert tallies[0, -1] == pytest.approx(1.0) and tallies[1, -1] == pytest.approx(1.0)  # y(class 3) = 0 -> FP 1


def test_failure_attribution_counts_add_up_to_missed_components():
    from anomsynth.eval.attribution import CAUSES, attribute_frame, summarize

    h, w = 20, 40
    ood = np.zeros((h, w), bool)
    boxes = {"edit_kept": (1, 5, 1, 5), "features_missed": (1, 5, 10, 14), "segments_diluted": (1, 5, 20, 24),
             "extent_wrong": (1, 5, 30, 34), "found": (12, 16, 1, 5)}
    for r0, r1, c0, c1 in boxes.values():
        ood[r0:r1, c0:c1] = True
    change = np.full((h, w), 0.05)
    raw = np.full((h, w), 0.1)
    final = np.full((h, w), 0.1)
    for name, (r0, r1, c0, c1) in boxes.items():
        box = (slice(r0, r1), slice(c0, c1))
        change[box] = 0.06 if name == "edit_kept" else 0.5
        raw[box] = 0.2 if name == "features_missed" else 0.9
        final[box] = 0.9 if name in ("extent_wrong", "found") else 0.2
    final[1:12, 28:40] = 0.9  # the prediction over "extent_wrong" spills far beyond it (sIoU 16 / 132)
    cases = attribute_frame(change, raw, final, ood, np.zeros_like(ood), threshold=0.5, rules=SizeRules(4, 4))
    frame = frame_components(final >= 0.5, ood, np.zeros_like(ood), None, SizeRules(4, 4))
    assert len(frame.siou) == 5 and len(cases) == int((frame.siou < 0.5).sum()) == 4
    summary = summarize(cases, 0.5)
    assert sum(summary["counts"].values()) == summary["n_missed"] == 4
    assert summary["counts"] == {c: 1 for c in CAUSES}
    by_cause = {c["cause"]: c for c in cases}
    assert by_cause["edit_kept"]["change_ratio"] == pytest.approx(0.06 / 0.05)
    assert by_cause["segments_diluted"]["bbox"] == [1, 5, 20, 24]
