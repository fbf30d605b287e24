"""Pixel feature spaces (lab, texture), null calibration and fusion, the fused default analysis,
honest upsampler names, the registry, and the calibrate command."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from skimage.color import deltaE_cie76, rgb2lab

from anomsynth.analysis.analyze import Analyzer
from anomsynth.analysis.analyzer_config import AnalyzerConfig
from anomsynth.analysis.embed import joint_features
from anomsynth.analysis.fusion import Calibration, NullStats, calibrate, fuse, null_stats
from anomsynth.analysis.image_spaces import LabFeatures, TextureFeatures
from anomsynth.analysis.registry import available_features, load_features
from anomsynth.analysis.upsample import JBUStack, upsample
from anomsynth.cli import main
from anomsynth.diffusion.edit_config import EditConfig
from anomsynth.errors import AnomsynthError
from anomsynth.pipeline import Detector, DetectorConfig
from anomsynth.pipeline import calibrate as calibrate_detector


def _flat(colour, h=12, w=16):
    return torch.tensor(colour, dtype=torch.float32).view(3, 1, 1).expand(3, h, w).clone()


def test_lab_distance_is_cie76_delta_e_over_100():
    a, b = _flat((0.2, 0.6, 0.1)), _flat((0.8, 0.3, 0.5))
    feats = LabFeatures(blur=0.0)(torch.stack([a, b]))
    got = (feats[0] - feats[1]).square().sum(0).sqrt()
    expected = deltaE_cie76(rgb2lab(a.permute(1, 2, 0).numpy()), rgb2lab(b.permute(1, 2, 0).numpy())) / 100
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-4)
    assert got.min() > 0.5  # these two colours are far apart (Delta E > 50)


def test_texture_sees_a_pattern_whose_colour_average_matches():
    h, w = 24, 32
    yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    checker = (((yy // 2) + (xx // 2)) % 2).float()
    patterned = torch.stack([0.3 + 0.3 * checker, 0.4 + 0.3 * checker, 0.2 + 0.3 * checker])
    flat = patterned.mean(dim=(1, 2), keepdim=True).expand(3, h, w).clone()
    tex = TextureFeatures()(torch.stack([patterned, flat]))
    tex_distance = (tex[0] - tex[1]).square().sum(0).sqrt()[4:-4, 4:-4].mean()
    lab = LabFeatures(blur=2.0)(torch.stack([patterned, flat]))
    lab_distance = (lab[0] - lab[1]).square().sum(0).sqrt()[4:-4, 4:-4].mean()
    assert tex_distance > 0.3 and tex_distance > 5 * lab_distance


def test_null_stats_calibrate_and_fuse_by_hand():
    stats = null_stats([np.arange(101, dtype=np.float32).reshape(1, 101)])
    assert stats.median == 50 and stats.q99 == pytest.approx(99.0)
    z = calibrate(np.array([[50.0, 99.0, 148.0]]), stats)
    np.testing.assert_allclose(z, [[0.0, 1.0, 2.0]], atol=1e-6)
    own = calibrate(np.array([[1.0, 1.0, 3.0]]), None)  # by its own pixels: median 1
    assert own[0, 0] == 0 and own[0, 2] > 0.99
    a, b = np.array([[0.0, 2.0]]), np.array([[1.0, -1.0]])
    np.testing.assert_allclose(fuse([a, b], "mean"), [[0.5, 0.5]])
    np.testing.assert_allclose(fuse([a, b], "max"), [[1.0, 2.0]])
    with pytest.raises(AnomsynthError, match="fusion rule"):
        fuse([a], "median")


def test_calibration_file_round_trip_and_errors(tmp_path):
    calibration = Calibration({"lab": NullStats(0.02, 0.1), "texture": NullStats(0.05, 0.3)}, {"images": 3})
    path = calibration.save(tmp_path / "calibration.json")
    loaded = Calibration.load(path)
    assert loaded.spaces == calibration.spaces and loaded.source == {"images": 3}
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(AnomsynthError, match="not an anomsynth calibration"):
        Calibration.load(tmp_path / "bad.json")
    with pytest.raises(AnomsynthError, match="no calibration file"):
        Calibration.load(tmp_path / "missing.json")


def _scene_with_patch(h=48, w=60, seed=0):
    """A smooth green-brown scene and the same scene with a magenta square pasted in."""
    g = torch.Generator().manual_seed(seed)
    base = torch.nn.functional.interpolate(torch.rand(1, 3, 6, 8, generator=g), size=(h, w), mode="bilinear")[0]
    clean = 0.25 + 0.3 * base * torch.tensor([0.6, 1.0, 0.4]).view(3, 1, 1)
    image = clean.clone()
    image[:, 16:30, 20:36] = torch.tensor([0.9, 0.1, 0.8]).view(3, 1, 1)
    mask = np.zeros((h, w), bool)
    mask[16:30, 20:36] = True
    return image, clean, mask


def test_fused_analysis_finds_a_pasted_object_and_keeps_raw_space_scores():
    image, clean, mask = _scene_with_patch()
    result = Analyzer(AnalyzerConfig(embedding="pca"))(image, clean)
    assert AnalyzerConfig().features == "fused" and set(result.space_scores) == {"lab", "texture", "rgbdiff"}
    assert result.anomaly.shape == mask.shape and result.raw_score.shape == mask.shape
    inside, outside = result.anomaly[mask].mean(), result.anomaly[~mask].mean()
    assert inside > 0.5 and outside < 0.1  # no calibration file: each image by its own median / q99
    assert result.space_scores["lab"][mask].mean() > 0.5  # raw Delta E / 100 of magenta vs green
    assert result.embedding_input.shape == (48, 60, 3)


def test_calibration_changes_scale_not_order_of_a_single_space():
    image, clean, _ = _scene_with_patch()
    one = Analyzer(AnalyzerConfig(fusion=("lab",), embedding="none", segments="none"))(image, clean)
    plain = Analyzer(AnalyzerConfig(features="lab", embedding="none", segments="none"))(image, clean)
    order_a, order_b = np.argsort(one.raw_score, axis=None), np.argsort(plain.raw_score, axis=None)
    assert np.corrcoef(one.raw_score.ravel(), plain.raw_score.ravel())[0, 1] > 0.999
    assert not np.allclose(one.raw_score, plain.raw_score)  # but in calibrated units
    assert len(order_a) == len(order_b)


def test_compare_at_edit_resolution_gives_input_size_maps():
    image, clean, mask = _scene_with_patch()
    big = torch.nn.functional.interpolate(image[None], size=(96, 120), mode="nearest")[0]
    small_edit = clean  # the edit at "model resolution" 48x60
    result = Analyzer(AnalyzerConfig(embedding="none"))(big, small_edit)
    assert result.anomaly.shape == (96, 120)
    big_mask = np.kron(mask, np.ones((2, 2), bool))
    assert result.anomaly[big_mask].mean() > 0.5 > 0.1 > result.anomaly[~big_mask].mean()
    with pytest.raises(AnomsynthError, match="compare_at"):
        Analyzer(AnalyzerConfig(compare_at="model"))


def test_upsampler_names_are_honest():
    feats, guide = torch.rand(1, 4, 6, 8), torch.rand(1, 3, 24, 32)
    assert upsample(feats, guide, "bilateral").shape == (1, 4, 24, 32)
    with pytest.raises(AnomsynthError, match="FeatUp's learned JBU"):
        upsample(feats, guide, "jbu")
    with pytest.raises(AnomsynthError, match="FeatUp's learned JBU"):
        Analyzer(AnalyzerConfig(upsample="jbu"))
    learned = JBUStack(learned=True, feat_dim=4)
    sizes = [tuple(g.shape[-2:]) for _, g, _ in learned.stages((7, 7), torch.rand(1, 3, 112, 112))]
    assert sizes == [(14, 14), (28, 28), (56, 56), (112, 112)]  # FeatUp: fixed 2x stages
    out = upsample(torch.rand(1, 4, 7, 7), torch.rand(1, 3, 100, 90), "jbu", upsampler=learned)
    assert out.shape == (1, 4, 100, 90)  # 16x, then resized to the guide


def test_registry_lists_every_space():
    assert {"lab", "texture", "unet", "rgb", "ssim", "maskclip"} <= set(available_features())
    with pytest.raises(AnomsynthError, match="unknown features"):
        load_features("nope")


@pytest.mark.slow  # five fresh interpreters; the import graph is checked statically by test_engine_imports
def test_analysis_modules_import_alone():
    for module in ("anomsynth.analysis.unet_features", "anomsynth.analysis.features",
                   "anomsynth.analysis.registry", "anomsynth.analysis.analyze", "anomsynth.pipeline"):
        done = subprocess.run([sys.executable, "-c", f"import {module}"], capture_output=True, text=True)
        assert done.returncode == 0, f"import {module} failed alone: {done.stderr[-500:]}"


def test_joint_features_weigh_spaces_alike():
    a = {"lab": torch.rand(2, 3, 8, 10), "unet": 100 * torch.rand(2, 64, 4, 5)}
    both = joint_features(a, (8, 10))
    assert both.shape == (2, 67, 8, 10)
    lab_energy, unet_energy = both[:, :3].square().sum(1).mean(), both[:, 3:].square().sum(1).mean()
    assert lab_energy == pytest.approx(unet_energy.item(), rel=0.05)


@pytest.mark.slow
def test_detector_calibration_and_the_calibrate_command(tiny_model_dir, tmp_path):
    config = DetectorConfig(model=str(tiny_model_dir), edit=EditConfig(steps=2, t_start=300))
    detector = Detector(config)
    images = [torch.rand(3, 20, 24, generator=torch.Generator().manual_seed(k)) for k in range(3)]
    calibration = calibrate_detector(detector, images)
    assert set(calibration.spaces) == {"lab", "texture", "rgbdiff"} and calibration.source["images"] == 3
    lab_maps = [detector.detect(image, seed=k).analysis.space_scores["lab"] for k, image in enumerate(images)]
    expected = null_stats(lab_maps)
    assert calibration.spaces["lab"].median == pytest.approx(expected.median, rel=1e-4, abs=1e-6)
    assert calibration.spaces["lab"].q99 == pytest.approx(expected.q99, rel=1e-4, abs=1e-6)
    folder = tmp_path / "id"
    folder.mkdir()
    from PIL import Image

    for k, image in enumerate(images):
        Image.fromarray((image.permute(1, 2, 0).numpy() * 255).astype(np.uint8)).save(folder / f"{k}.png")
    out = tmp_path / "calibration.json"
    assert main(["calibrate", str(folder), "-o", str(out), "--n", "2", "--model", str(tiny_model_dir),
                 "--steps", "2", "--t-start", "300", "--device", "cpu"]) == 0
    payload = json.loads(out.read_text())
    assert set(payload["spaces"]) == {"lab", "texture", "rgbdiff"} and payload["source"]["images"] == 2
    assert payload["content_null"] == "calibration-content.safetensors"
    content = Calibration.load(out).content  # 2 images at the edit's resolution, every pixel kept
    h, w = detector.detect(images[0]).edited_model.shape[-2:]
    assert content.spaces == ("lab", "texture", "rgbdiff") and content.descriptors.shape == (2 * h * w, 15)
    # a detector whose model folder has the files uses them; the caller's config is left alone
    for name in ("calibration.json", "calibration-content.safetensors"):
        (tiny_model_dir / name).write_bytes((tmp_path / name).read_bytes())
    try:
        detector = Detector(config)
        assert detector.analysis_config().calibration == str(tiny_model_dir / "calibration.json")
        assert config.analysis.calibration is None
        assert detector.analyzer.expected(images[0])[0]  # the content null is in use
    finally:
        for name in ("calibration.json", "calibration-content.safetensors"):
            (tiny_model_dir / name).unlink()
