"""The built-in model's domain check: real photos out, the world's scenes in, and the files the
detect command writes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from anomsynth.cli import main
from anomsynth.diffusion.loaders import DEFAULT_MODEL_DIR, load_model
from anomsynth.domain import (
    DomainCalibration,
    DomainReport,
    check_domain,
    load_domain_calibration,
    model_directory,
)
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import load_image
from anomsynth.pipeline import Detector, DetectorConfig

EXAMPLES = sorted(p for p in (Path(__file__).parents[1] / "assets" / "examples").glob("world-*.png")
                  if not p.stem.endswith(("_mask", "_twin")))
KEYS = {"in_domain", "score", "threshold", "model", "message"}
# A known false alarm (docs/paper-configuration.md, Domain check): a big blue car in a blue-sky meadow, a
# scene in the world's tail (even its clean twin scores just over the threshold).
FLAGGED = {"world-037-meadow"}


@pytest.fixture(scope="module")
def builtin():
    return load_model("default"), load_domain_calibration(DEFAULT_MODEL_DIR)


def photo(name: str) -> torch.Tensor:
    """A photo scikit-image ships, as (3, H, W) in [0, 1]."""
    import skimage.data

    array = getattr(skimage.data, name)()
    if array.ndim == 2:
        array = np.repeat(array[..., None], 3, axis=2)
    return torch.from_numpy(array[..., :3].astype(np.float32) / 255).permute(2, 0, 1)


def test_the_builtin_model_ships_a_calibration(builtin):
    denoiser, calibration = builtin
    assert isinstance(calibration, DomainCalibration) and calibration.applies_to(denoiser)
    assert calibration.image_size == (64, 80) and calibration.threshold > 0
    assert "made_by" in calibration.info and "experiments/domain_calibration.py" in calibration.info["made_by"]


@pytest.mark.parametrize("name", ["chelsea", "astronaut", "grass", "camera"])
def test_real_photos_are_out_of_domain(builtin, name):
    report = check_domain(photo(name), *builtin)
    assert isinstance(report, DomainReport)
    assert report.in_domain is False and report.score > report.threshold
    assert "64x80 procedural off-road world" in report.message and "docs/paper-configuration.md" in report.message
    assert set(report.to_dict()) == KEYS and report.to_dict()["model"] == "default"


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_bundled_world_examples_are_in_domain(builtin, path):
    report = check_domain(load_image(path), *builtin)  # 256x320 upscaled world scenes with anomalies
    if path.stem in FLAGGED:
        assert report.in_domain is False and report.score < 2 * report.threshold, report
    else:
        assert report.in_domain is True and report.score <= report.threshold, report


def test_the_score_is_deterministic_and_size_free(builtin):
    image = load_image(EXAMPLES[0])
    first, again = check_domain(image, *builtin), check_domain(image, *builtin)
    assert first == again
    small = torch.nn.functional.interpolate(image[None], size=(64, 80), mode="bilinear", antialias=True)[0]
    assert abs(check_domain(small, *builtin).score - first.score) < 0.1 * first.threshold


def test_a_model_without_calibration_gets_no_report(tiny_model_dir):
    assert model_directory(tiny_model_dir) == Path(tiny_model_dir)
    assert load_domain_calibration(tiny_model_dir) is None
    assert Detector(DetectorConfig(model=str(tiny_model_dir))).check_domain(torch.rand(3, 40, 50)) is None


def test_a_broken_calibration_is_one_clear_error(tmp_path):
    (tmp_path / "domain.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(AnomsynthError, match="not a domain calibration"):
        load_domain_calibration(tmp_path)


def test_calibration_round_trip(builtin, tmp_path):
    calibration = builtin[1]
    again = load_domain_calibration(calibration.save(tmp_path / "domain.json"))
    assert again.threshold == calibration.threshold and np.allclose(again.precision, calibration.precision)
    assert again.timesteps == calibration.timesteps and again.image_size == calibration.image_size


def detect(source: Path, out: Path, *extra: str) -> int:
    return main(["detect", str(source), "-o", str(out), "--samples", "1", "--steps", "2", "--t-start", "300",
                 "--embedding", "none", *extra])


@pytest.mark.slow
def test_detect_writes_domain_json_for_a_photo_and_a_world_scene(tmp_path, capsys):
    source = tmp_path / "chelsea.png"
    Image.fromarray((photo("chelsea").permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(source)
    assert detect(source, tmp_path / "photo") == 0
    printed = capsys.readouterr().out
    report = json.loads((tmp_path / "photo" / "domain.json").read_text())
    assert set(report) == KEYS and report["in_domain"] is False and report["score"] > report["threshold"]
    assert "*** OUT OF DOMAIN" in printed and "64x80 procedural off-road world" in printed
    assert EXAMPLES[0].stem not in FLAGGED and detect(EXAMPLES[0], tmp_path / "world") == 0
    assert "OUT OF DOMAIN" not in capsys.readouterr().out
    assert json.loads((tmp_path / "world" / "domain.json").read_text())["in_domain"] is True


def test_detect_with_a_users_model_writes_no_domain_json(tiny_model_dir, tmp_path):
    source = tmp_path / "scene.png"
    Image.fromarray((np.random.default_rng(0).random((40, 50, 3)) * 255).astype(np.uint8)).save(source)
    assert detect(source, tmp_path / "out", "--model", str(tiny_model_dir), "--features", "unet",
                  "--weights", str(tiny_model_dir)) == 0
    assert (tmp_path / "out" / "anomaly.npy").is_file() and not (tmp_path / "out" / "domain.json").exists()
