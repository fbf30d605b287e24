"""The content null: descriptors, the expected in-distribution score, its file, and its use in the
fused analysis."""

import numpy as np
import pytest
import torch

from anomsynth.analysis.analyze import Analyzer
from anomsynth.analysis.analyzer_config import AnalyzerConfig
from anomsynth.analysis.content_null import DESCRIPTOR_SIZE, ContentNull, content_descriptor
from anomsynth.analysis.fusion import Calibration, NullStats, fuse
from anomsynth.errors import AnomsynthError

RED, GREEN, BLUE = (0.8, 0.15, 0.1), (0.2, 0.6, 0.15), (0.1, 0.2, 0.9)


def _halves(left, right, h=16, w=20, noise=0.0, seed=0):
    """An image whose left half is one colour and right half another, with optional noise."""
    image = torch.empty(3, h, w)
    image[:, :, : w // 2] = torch.tensor(left).view(3, 1, 1)
    image[:, :, w // 2:] = torch.tensor(right).view(3, 1, 1)
    if noise:
        image += noise * torch.randn(3, h, w, generator=torch.Generator().manual_seed(seed))
    return image.clamp(0, 1)


def test_descriptor_layout():
    image = _halves(RED, GREEN)
    d = content_descriptor(image)
    assert d.shape == (16 * 20, DESCRIPTOR_SIZE) and d.dtype == np.float32
    grid = d.reshape(16, 20, DESCRIPTOR_SIZE)
    np.testing.assert_allclose(grid[:, 0, 6], np.arange(16) / 16, atol=1e-6)  # row / height
    np.testing.assert_allclose(grid[0, :, 7], np.arange(20) / 20, atol=1e-6)  # column / width
    assert grid[8, 2, 1] > 0.3 and grid[8, 17, 1] < -0.2  # a*: red positive, green negative
    flat = content_descriptor(_halves(GREEN, GREEN))
    np.testing.assert_allclose(flat[:, [3, 4, 5, 14]], 0.0, atol=1e-5)  # no texture, no contrast
    assert grid[8, 9, 14] > grid[8, 2, 14] + 0.1  # the colour contrast is at the border


def test_expected_score_follows_content_not_position():
    # null: red pixels change by 0.1, green ones by 0.5, wherever they are
    images, lab_maps, tex_maps = [], [], []
    for k in range(6):
        left, right = (RED, GREEN) if k % 2 else (GREEN, RED)
        image = _halves(left, right, noise=0.01, seed=k)
        redness = (image[0] > 0.5).numpy()
        images.append(image)
        lab_maps.append(np.where(redness, 0.1, 0.5).astype(np.float32))
        tex_maps.append(np.where(redness, 1.0, 2.0).astype(np.float32))
    null = ContentNull.fit(images, {"lab": lab_maps, "texture": tex_maps}, pixels=1000, neighbours=8)
    assert null.descriptors.shape == (1000, DESCRIPTOR_SIZE) and null.scores.shape == (1000, 2)
    test = _halves(RED, GREEN, noise=0.01, seed=99)
    expected = null.expected(test)
    assert set(expected) == {"lab", "texture"} and expected["lab"].shape == (16, 20)
    np.testing.assert_allclose(expected["lab"][:, :7], 0.1, atol=0.02)
    np.testing.assert_allclose(expected["lab"][:, 13:], 0.5, atol=0.02)
    np.testing.assert_allclose(expected["texture"][:, :7], 1.0, atol=0.05)
    # content unlike any null pixel: a nearest-neighbour mean, never outside the stored scores
    unseen = null.expected(_halves(BLUE, BLUE))["lab"]
    assert unseen.min() >= 0.1 - 1e-6 and unseen.max() <= 0.5 + 1e-6
    with pytest.raises(AnomsynthError, match="neighbours"):
        ContentNull(("lab",), np.zeros((3, DESCRIPTOR_SIZE)), np.zeros((3, 1)), neighbours=4)
    with pytest.raises(AnomsynthError, match="maps for"):
        ContentNull.fit(images, {"lab": lab_maps[:2]})


def _null(spaces=("lab", "texture"), n=200, seed=0):
    rng = np.random.default_rng(seed)
    return ContentNull(spaces, rng.normal(size=(n, DESCRIPTOR_SIZE)), rng.uniform(0, 0.3, (n, len(spaces))), 5)


def test_calibration_with_content_null_round_trip(tmp_path):
    null = _null()
    calibration = Calibration({"lab": NullStats(0.05, 0.25), "texture": NullStats(0.1, 0.5)}, {"images": 2}, null)
    path = calibration.save(tmp_path / "cal.json")
    assert (tmp_path / "cal-content.safetensors").is_file()
    loaded = Calibration.load(path).content
    assert loaded.spaces == null.spaces and loaded.neighbours == 5
    np.testing.assert_array_equal(loaded.descriptors, null.descriptors)  # stored, not recomputed
    image = _halves(RED, GREEN)
    for space in null.spaces:
        np.testing.assert_allclose(loaded.expected(image)[space], null.expected(image)[space], rtol=1e-5, atol=1e-6)
    assert Calibration.load(path).content is Calibration.load(path).content  # one index per file
    (tmp_path / "cal-content.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(AnomsynthError, match="not a readable content null"):
        Calibration.load(path)
    (tmp_path / "cal-content.safetensors").unlink()
    with pytest.raises(AnomsynthError, match="no content null file"):
        Calibration.load(path)


def test_fused_analysis_subtracts_the_expected_score(tmp_path):
    image = _halves(RED, GREEN, noise=0.02, seed=1)
    edit = _halves(RED, GREEN, noise=0.02, seed=2)
    stats = {"lab": NullStats(0.05, 0.25), "texture": NullStats(0.1, 0.5)}
    null = _null()
    Calibration(stats, {}, null).save(tmp_path / "cal.json")
    config = AnalyzerConfig(fusion=("lab", "texture"), calibration=str(tmp_path / "cal.json"), segments="none",
                            embedding="none")
    with_content = Analyzer(config)(image, edit)
    expected = null.expected(image)
    by_hand = fuse([(with_content.space_scores[s] - expected[s]) / stats[s].scale for s in ("lab", "texture")])
    np.testing.assert_allclose(with_content.anomaly, by_hand, rtol=1e-4, atol=1e-5)
    plain = Analyzer(AnalyzerConfig(**{**config.__dict__, "null": "global"}))(image, edit)
    by_median = fuse([(plain.space_scores[s] - stats[s].median) / stats[s].scale for s in ("lab", "texture")])
    np.testing.assert_allclose(plain.anomaly, by_median, rtol=1e-4, atol=1e-5)
    assert not np.allclose(plain.anomaly, with_content.anomaly, atol=1e-3)
    with pytest.raises(AnomsynthError, match="unknown null 'local'; choose one of content"):
        Analyzer(AnalyzerConfig(null="local"))


def test_analyze_command_uses_the_built_in_content_null(tmp_path):
    """``analyze`` on the built-in model's calibration: ``--null content`` (the default) subtracts
    the shipped content null's expectation, ``--null global`` the medians."""
    from PIL import Image

    from anomsynth.analysis.fusion import CALIBRATION_FILE
    from anomsynth.cli import main
    from anomsynth.diffusion.loaders import DEFAULT_MODEL_DIR

    image, edit = _halves(RED, GREEN, 32, 40, 0.03, 3), _halves(RED, GREEN, 32, 40, 0.03, 4)
    paths = []
    for name, t in (("in.png", image), ("ed.png", edit)):
        Image.fromarray((t.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(tmp_path / name)
        paths.append(str(tmp_path / name))
    maps = {}
    for null in ("content", "global"):
        assert main(["analyze", *paths, "-o", str(tmp_path / null), "--null", null, "--segments", "none",
                     "--embedding", "none"]) == 0
        maps[null] = np.load(tmp_path / null / "anomaly.npy")
    calibration = Calibration.load(DEFAULT_MODEL_DIR / CALIBRATION_FILE)
    assert calibration.content is not None and calibration.content.descriptors.shape == (30000, DESCRIPTOR_SIZE)
    spaces = AnalyzerConfig().fusion
    assert set(spaces) <= set(calibration.content.spaces) and set(spaces) <= set(calibration.spaces)
    from anomsynth.imageio import load_image

    loaded = load_image(paths[0])
    plain = Analyzer(AnalyzerConfig(calibration=str(DEFAULT_MODEL_DIR / CALIBRATION_FILE), null="global",
                                    segments="none", embedding="none"))(loaded, load_image(paths[1]))
    expected = calibration.content.expected(loaded)
    by_hand = fuse([(plain.space_scores[s] - expected[s]) / calibration.stats(s).scale for s in spaces])
    np.testing.assert_allclose(maps["content"], by_hand, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(maps["global"], plain.anomaly, rtol=1e-4, atol=1e-4)
    assert np.abs(maps["content"] - maps["global"]).max() > 0.05


def test_relative_spread_is_the_neighbours_score_deviation_over_its_typical_value():
    from anomsynth.analysis.content_null import ContentNull, content_descriptor
    from anomsynth.analysis.fusion import SPREAD_FLOOR, NullStats, calibrate

    rng = np.random.default_rng(0)
    green, red = _halves(GREEN, GREEN), _halves(RED, RED)
    # stored null pixels: flat green content scored alike, red content scored 0 or 1 at random
    descriptors = np.concatenate([content_descriptor(green), content_descriptor(red)])
    n = len(descriptors) // 2
    scores = np.concatenate([np.full(n, 0.2), rng.integers(0, 2, n).astype(float)])[:, None]
    null = ContentNull(("lab",), descriptors, scores, neighbours=8)
    expected, spread = null.expected_and_spread(red)
    assert expected["lab"].mean() == pytest.approx(0.5, abs=0.15)
    # typical spread: the mean neighbour deviation over every 10th stored pixel, half of which are red
    assert null.typical_spread()[0] == pytest.approx(0.5 * 0.5, rel=0.3)
    assert spread["lab"].mean() == pytest.approx(0.5 / null.typical_spread()[0], rel=0.2)
    assert null.expected_and_spread(green)[1]["lab"].max() < 1e-3  # alike neighbours: no spread
    assert null.expected_and_spread(green, spread=False)[1] == {}
    raw = np.full((2, 2), 1.0, np.float32)
    stats = NullStats(0.0, 0.5)
    np.testing.assert_allclose(calibrate(raw, stats, np.zeros((2, 2)), np.full((2, 2), 2.0)), 1.0)  # 1 / (0.5 * 2)
    np.testing.assert_allclose(calibrate(raw, stats, np.zeros((2, 2)), np.zeros((2, 2))), 1.0 / (0.5 * SPREAD_FLOOR))
