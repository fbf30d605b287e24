"""The app's bundled examples with the shipped defaults: where is the hottest segment?

The goal is that the hottest segment of the default map lie on the anomaly in at least 5 of the
6 examples; the shipped defaults reach 3 (docs/experiments/examples-history.md). This test pins that level and the
examples' mean AP, so a change that makes the examples worse fails it. The examples were never
used to choose a default (validation scenes were): the built-in model v2 was chosen over v1 on
validation scenes, and with it the park example's hottest segment moved from the bridge to a false
alarm on the trail (4 of 6 with v1 -> 3); the default of 6 samples x 8 steps was chosen over one
sample of 50 on validation scenes (AP +0.009 world, +0.031 novel), and with it the examples' mean
AP rose from 0.404 to 0.416 (five of six rose) while the house example's hottest segment moved off
the house (3 of 6 -> 2; its AP fell from 0.43 to 0.23). The content null was chosen on validation
scenes (AP +0.044 world, +0.061 novel); with it the fourth meadow's hottest segment moved onto its
anomaly (2 of 6 -> 3) and the mean AP stayed (0.413 against 0.416). Segments at four scales
were chosen on validation scenes (AP +0.033 world, +0.069 novel); with them the same three hit
and the mean AP rose to 0.465 (the half-hidden bridge's from 0.27 to 0.55). The RGB difference as a
third fused space (chosen on validation: AP +0.021 world, +0.013 novel, F1* higher on both) keeps
the same three and the mean AP (0.463).
"""

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from sklearn.metrics import average_precision_score

from anomsynth.analysis.score import hottest_segment_share
from anomsynth.imageio import load_image
from anomsynth.pipeline import Detector

EXAMPLES = Path(__file__).resolve().parents[1] / "assets" / "examples"


def hottest_segment_on_anomaly(result, mask: np.ndarray) -> float:
    """Share of the hottest segment's pixels that are anomalous (``result``: a Detection or an
    AnalysisResult)."""
    analysis = getattr(result, "analysis", result)
    return hottest_segment_share(analysis.anomaly, analysis.segment_ids, mask)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0])
def test_hottest_segment_lies_on_the_anomaly_in_most_examples(seed):
    detector = Detector()
    images = sorted(p for p in EXAMPLES.glob("*.png") if not p.stem.endswith(("_mask", "_twin")))
    assert len(images) == 6
    shares, precision = {}, {}
    for path in images:
        mask = np.asarray(Image.open(path.with_name(path.stem + "_mask.png"))) > 127
        assert mask.any() and mask.shape == (256, 320)
        detection = detector.detect(load_image(path), seed=seed)
        shares[path.stem] = hottest_segment_on_anomaly(detection, mask)
        precision[path.stem] = average_precision_score(mask.ravel(), detection.anomaly.ravel())
    hits = [name for name, share in shares.items() if share > 0.5]
    assert len(hits) >= 3, shares
    assert {"world-023-meadow", "world-037-meadow", "world-068-meadow"} <= set(hits), shares
    assert np.mean(list(precision.values())) > 0.44, precision  # 0.463 measured (0.413 with one segment scale)


@pytest.mark.slow
def test_given_perfect_edits_the_analysis_finds_five_of_six():
    """The same analysis with each example's clean twin (``NAME_twin.png``, the scene rendered
    without its anomalies) as the edit: the misses of the test above are the edit's. 5 of 6 hit
    (the half-hidden bridge's hottest segment is 43% on it, the distant persons' 51%: that one is
    too close to the line to pin on any machine), mean AP 0.94 measured."""
    analyzer = Detector().analyzer
    shares, precision = {}, {}
    for path in sorted(p for p in EXAMPLES.glob("*.png") if not p.stem.endswith(("_mask", "_twin"))):
        image, twin = load_image(path), load_image(path.with_name(path.stem + "_twin.png"))
        mask = np.asarray(Image.open(path.with_name(path.stem + "_mask.png"))) > 127
        assert (image - twin).abs().amax(0).gt(0.02).numpy()[
            ~mask
        ].mean() < 0.01  # the twin differs at the anomaly only
        result = analyzer(image, twin, embedding="none")
        shares[path.stem] = hottest_segment_on_anomaly(result, mask)
        precision[path.stem] = average_precision_score(mask.ravel(), result.anomaly.ravel())
    hits = {name for name, share in shares.items() if share > 0.5}
    assert (
        len(shares) == 6 and {"world-011-park", "world-023-meadow", "world-037-meadow", "world-068-meadow"} <= hits
    ), shares
    assert np.mean(list(precision.values())) > 0.85, precision
