"""The Detector (edit + analysis in one call), unet features, and the detect command."""

import json

import numpy as np
import pytest
import torch
from PIL import Image

from anomsynth.analysis.analyzer_config import AnalyzerConfig
from anomsynth.analysis.registry import load_features
from anomsynth.analysis.unet_features import UNetFeatures
from anomsynth.cli import main
from anomsynth.diffusion.edit_config import EditConfig
from anomsynth.diffusion.loaders import load_model
from anomsynth.errors import AnomsynthError
from anomsynth.pipeline import Detector, DetectorConfig
from anomsynth.world import render_scene


def test_unet_features_see_changes_and_ignore_identity(tiny_model_dir):
    extractor = load_features("unet", weights=str(tiny_model_dir))
    scene = render_scene(3, size=(48, 60), n_anomalies=1)
    image = torch.from_numpy(scene.image).permute(2, 0, 1).float() / 255
    clean = torch.from_numpy(scene.clean_image).permute(2, 0, 1).float() / 255
    feats = extractor(torch.stack([image, image, clean]))
    assert (
        feats.ndim == 4 and feats.shape[0] == 3 and feats.shape[-2:] == (16, 20)
    )  # the finest chosen block (tiny model: 16x20)
    assert torch.equal(feats[0], feats[1])  # the same image, the same noise: identical features
    assert not torch.allclose(feats[0], feats[2])
    with pytest.raises(AnomsynthError, match="blocks must be in"):
        UNetFeatures(load_model(tiny_model_dir), blocks=(7,))


def small_detector(model_dir, **analysis):
    config = DetectorConfig(model=str(model_dir), edit=EditConfig(steps=3, t_start=400, seed=1, samples=2),
                            analysis=AnalyzerConfig(features="unet", embedding="pca", **analysis))
    return Detector(config)


def test_detector_gives_a_map_at_the_input_size(tiny_model_dir):
    detector = small_detector(tiny_model_dir)
    image = torch.rand(3, 45, 70)
    first = detector.detect(image)
    assert first.anomaly.shape == (45, 70) and first.anomaly.dtype == np.float32
    assert np.isfinite(first.anomaly).all() and first.anomaly.max() > 0
    assert first.edited.shape == (3, 45, 70) and first.edited_model.shape == (3, 16, 20)
    assert {"edit", "features unet", "segments", "analysis"} <= set(first.timings)
    again = detector.detect(image)
    assert np.array_equal(first.anomaly, again.anomaly)  # same seed, same map
    batch = detector.detect_many([image, torch.rand(3, 30, 30)])
    assert batch[0].anomaly.shape == (45, 70) and batch[1].anomaly.shape == (30, 30)
    np.testing.assert_allclose(batch[0].anomaly, first.anomaly, atol=1e-4)


def test_detect_command_writes_everything(tiny_model_dir, tmp_path):
    source = tmp_path / "scene.png"
    Image.fromarray(render_scene(5, size=(40, 50), n_anomalies=1).image).save(source)
    code = main(["detect", str(source), "-o", str(tmp_path / "out"), "--model", str(tiny_model_dir),
                 "--steps", "2", "--t-start", "300", "--embedding", "pca", "--weights", str(tiny_model_dir)])
    assert code == 0
    out = tmp_path / "out"
    assert np.load(out / "anomaly.npy").shape == (40, 50)
    for name in ("edited.png", "anomaly.png", "overlay.png", "tsne.png", "segments.png", "rgbdiff.png"):
        assert (out / name).is_file(), name
    assert Image.open(out / "edited.png").size == (50, 40)
    assert json.loads((out / "detect.json").read_text())["edit"]["steps"] == 2


def test_detect_records_every_step_to_rerun(tiny_model_dir, tmp_path):
    from anomsynth.recording import read_scalars

    source = tmp_path / "scene.png"
    Image.fromarray(render_scene(6, size=(40, 50), n_anomalies=1).image).save(source)
    rrd = tmp_path / "steps.rrd"
    assert main(["detect", str(source), "-o", str(tmp_path / "out"), "--model", str(tiny_model_dir), "--steps", "3",
                 "--t-start", "300", "--embedding", "none", "--weights", str(tiny_model_dir), "--rerun", str(rrd),
                 "--samples", "1"]) == 0
    assert rrd.is_file() and rrd.stat().st_size > 1000
    assert len(read_scalars(rrd, "guidance_norm")) == 3
