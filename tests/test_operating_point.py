"""The operating point: thresholds at ID pixel false-positive rates, from the final maps of ID images."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from anomsynth.analysis.fusion import Calibration, NullStats, save_operating_point
from anomsynth.analysis.operating_point import (
    OperatingPoint,
    format_fpr,
    measured_edit,
    settings_differ,
    size_differs,
)
from anomsynth.diffusion.edit_config import EditConfig
from anomsynth.errors import AnomsynthError
from anomsynth.pipeline import Detector, DetectorConfig, calibrate


def test_thresholds_and_rates_of_maps_worked_out_by_hand():
    # 100 pixels 0..99 over two maps of different sizes: the q quantile is 99 q
    point = OperatingPoint.from_maps([np.arange(50.0).reshape(5, 10), np.arange(50.0, 100.0).reshape(5, 10)])
    assert (point.id_images, point.pixels, len(point.score_quantiles)) == (2, 100, 1001)
    assert point.thresholds == {"0.01": pytest.approx(98.01), "0.05": pytest.approx(94.05)}
    assert point.threshold_at(0.01) == point.thresholds["0.01"]  # stored exactly
    assert point.threshold_at(0.2) == pytest.approx(79.2)
    assert point.threshold_at(0.0) == 99.0 and point.threshold_at(1.0) == 0.0
    assert point.fpr_at(79.2) == pytest.approx(0.2)
    assert point.fpr_at(-1.0) == 1.0 and point.fpr_at(99.0) == 0.0 and point.fpr_at(1e9) == 0.0
    for fpr in (0.003, 0.01, 0.05, 0.25, 0.5, 0.9):
        assert point.fpr_at(point.threshold_at(fpr)) == pytest.approx(fpr, abs=1e-9)
    with pytest.raises(AnomsynthError, match="between 0 and 1"):
        point.threshold_at(1.5)


def test_ties_count_as_not_above():
    # 9,000 pixels at 0 and 1,000 at 1: 10 % lie above 0 (and above 0.5), none above 1
    values = np.concatenate([np.zeros(9000), np.ones(1000)]).reshape(100, 100)
    point = OperatingPoint.from_maps([values])
    assert point.fpr_at(0.0) == pytest.approx(0.1, abs=1e-3)
    assert point.fpr_at(0.5) == pytest.approx(0.1, abs=1e-3)
    assert point.fpr_at(1.0) == 0.0
    assert point.threshold_at(0.01) == 1.0 and point.threshold_at(0.5) == 0.0


def test_json_round_trip_and_bad_input():
    point = OperatingPoint.from_maps([np.random.default_rng(0).normal(size=(30, 40))])
    again = OperatingPoint.from_json(json.loads(json.dumps(point.to_json())))
    assert again == point
    assert set(point.to_json()) == {"id_images", "pixels", "thresholds", "score_quantiles", "source"}
    with pytest.raises(AnomsynthError, match="malformed"):
        OperatingPoint.from_json({"id_images": 1})
    with pytest.raises(AnomsynthError, match="increasing"):
        OperatingPoint.from_json({**point.to_json(), "score_quantiles": [2.0, 1.0]})
    with pytest.raises(AnomsynthError, match="at least one"):
        OperatingPoint.from_maps([])
    with pytest.raises(AnomsynthError, match="finite"):
        OperatingPoint.from_maps([np.array([[np.nan]])])
    assert [format_fpr(f) for f in (0.01, 0.0523, 0.0005, 0.0)] == ["1.0 %", "5.2 %", "0.05 %", "0 %"]


def test_calibration_file_keeps_its_fields_when_the_point_is_added(tmp_path):
    calibration = Calibration({"lab": NullStats(0.02, 0.1)}, {"images": 3})
    path = calibration.save(tmp_path / "calibration.json")
    assert Calibration.load(path).operating_point is None  # an old file: no operating point
    before = json.loads(path.read_text())
    point = OperatingPoint.from_maps([np.arange(12.0).reshape(3, 4)])
    save_operating_point(path, point)
    after = json.loads(path.read_text())
    assert {k: v for k, v in after.items() if k != "operating_point"} == before
    assert Calibration.load(path).operating_point == point
    calibration.operating_point = point
    assert Calibration.load(calibration.save(tmp_path / "other.json")).operating_point == point


def test_calibrate_measures_the_maps_its_calibration_gives(tiny_model_dir, tmp_path):
    """The stored point is that of the maps a detector with the new calibration file makes."""
    images = [torch.rand(3, 20, 24, generator=torch.Generator().manual_seed(k)) for k in range(2)]
    edit = EditConfig(steps=2, t_start=300, samples=2)
    calibration = calibrate(Detector(DetectorConfig(model=str(tiny_model_dir), edit=edit)), images)
    point = calibration.operating_point
    assert (point.id_images, point.pixels) == (2, 2 * 20 * 24)
    path = calibration.save(tmp_path / "calibration.json")
    config = DetectorConfig(model=str(tiny_model_dir), edit=edit)
    config.analysis = type(config.analysis)(calibration=str(path))
    detector = Detector(config)
    assert detector.operating_point == Calibration.load(path).operating_point
    maps = [detector.detect(image, seed=k).anomaly for k, image in enumerate(images)]
    again = OperatingPoint.from_maps(maps)
    np.testing.assert_allclose(again.score_quantiles, point.score_quantiles, rtol=1e-5, atol=1e-6)
    # the maps a detector makes without it (each image by itself) would give another point
    plain = Detector(DetectorConfig(model=str(tiny_model_dir), edit=edit))
    assert plain.operating_point is None
    other = OperatingPoint.from_maps([plain.detect(image, seed=k).anomaly for k, image in enumerate(images)])
    assert not np.allclose(other.score_quantiles, point.score_quantiles, atol=1e-3)


@pytest.fixture(scope="module")
def calibrated_model(tiny_model_dir, tmp_path_factory):
    """The tiny model with a calibration.json whose operating point is known: ID scores evenly
    spread over [0, 2] (1 % of them above 1.98, 5 % above 1.9)."""
    folder = tmp_path_factory.mktemp("calibrated") / "model"
    shutil.copytree(tiny_model_dir, folder)
    spaces = {space: NullStats(0.02, 0.2) for space in ("lab", "texture", "rgbdiff")}
    Calibration(spaces, {"images": 1, "edit": dataclasses.asdict(EditConfig())}, None,  # measured with the defaults
                OperatingPoint.from_maps([np.linspace(0.0, 2.0, 100001)])).save(folder / "calibration.json")
    return folder


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    from PIL import Image

    from anomsynth.world import render_scene

    path = tmp_path_factory.mktemp("scene") / "scene.png"
    Image.fromarray(render_scene(3, (40, 48)).image).save(path)
    return path


def detect(model, scene, out, *options):
    from anomsynth.cli import main

    return main(["detect", str(scene), "-o", str(out), "--model", str(model), "--samples", "1", "--steps", "2",
                 "--t-start", "300", "--device", "cpu", "--embedding", "none", *options])


def test_detect_writes_the_mask_at_the_calibrated_threshold(calibrated_model, scene_file, tmp_path, capsys):
    from PIL import Image

    assert Detector(DetectorConfig(model=str(calibrated_model))).operating_point.threshold_at(0.01) == \
        pytest.approx(1.98)
    for options, threshold, rate in (((), 1.98, 0.01), (("--fpr", "0.05"), 1.9, 0.05),
                                     (("--threshold", "0.5"), 0.5, 0.75)):
        out = tmp_path / f"out{len(options)}{threshold}"
        assert detect(calibrated_model, scene_file, out, *options) == 0
        printed = capsys.readouterr().out
        anomaly = np.load(out / "anomaly.npy")
        mask = np.asarray(Image.open(out / "mask.png"))
        assert mask.shape == anomaly.shape and set(np.unique(mask)) <= {0, 255}
        np.testing.assert_array_equal(mask == 255, anomaly > threshold)
        record = json.loads((out / "detect.json").read_text())["mask"]
        assert record["threshold"] == pytest.approx(threshold) and record["id_fpr"] == pytest.approx(rate, abs=1e-4)
        assert record["flagged"] == pytest.approx(float((anomaly > threshold).mean()))
        assert f"mask.png: {100 * record['flagged']:.1f} % of the pixels flagged" in printed
        assert "of the ID calibration pixels score above it" in printed
        # the rate was measured with the default edit; this run's differs, and detect says so
        differ = ["steps 2 (measured: None)", "t_start 300 (measured: 600)", "samples 1 (measured: 6)"]
        assert f"measured with other settings, a guide only: {', '.join(differ)}" in printed
        assert record["settings_differ"] == differ


def test_detect_mask_options_and_their_errors(tiny_model_dir, calibrated_model, scene_file, tmp_path, capsys):
    from anomsynth.cli import main

    with pytest.raises(SystemExit) as exit_:  # one or the other
        main(["detect", str(scene_file), "-o", str(tmp_path / "x"), "--fpr", "0.05", "--threshold", "1"])
    assert exit_.value.code == 2 and "not allowed with argument" in capsys.readouterr().err
    assert detect(tiny_model_dir, scene_file, tmp_path / "a", "--fpr", "0.05") == 2  # no calibration: no rate
    assert "error: --fpr needs a calibration with an operating point" in capsys.readouterr().err
    assert detect(calibrated_model, scene_file, tmp_path / "b", "--fpr", "5") == 2
    assert "--fpr is a fraction between 0 and 1" in capsys.readouterr().err
    assert detect(tiny_model_dir, scene_file, tmp_path / "c") == 0  # no operating point: the map, no mask
    assert "no mask.png: the model has no calibration" in capsys.readouterr().out
    assert not (tmp_path / "c" / "mask.png").exists() and (tmp_path / "c" / "anomaly.npy").is_file()
    assert detect(tiny_model_dir, scene_file, tmp_path / "d", "--threshold", "0.1") == 0  # a score of one's own
    assert (tmp_path / "d" / "mask.png").is_file()
    assert json.loads((tmp_path / "d" / "detect.json").read_text())["mask"]["id_fpr"] is None
    assert detect(calibrated_model, scene_file, tmp_path / "e", "--features", "lab") == 0  # a point is for fused
    assert "no mask.png: operating points are measured for the fused analysis, not --features lab" in \
        capsys.readouterr().out
    assert detect(calibrated_model, scene_file, tmp_path / "f", "--max-side", "0") == 2
    assert "error: --max-side must be at least 1, got 0" in capsys.readouterr().err


def test_max_side_downscales_like_the_app():
    from anomsynth.imageio import limit_side

    image = torch.rand(3, 150, 600)
    small = limit_side(image, 512)
    assert small.shape == (3, 128, 512) and 0.0 <= float(small.min()) and float(small.max()) <= 1.0
    assert limit_side(image, 600) is image and limit_side(image, None) is image  # fits: unchanged
    assert limit_side(torch.rand(3, 700, 300), 350).shape == (3, 350, 150)  # the long side, whichever it is
    np.testing.assert_allclose(float(small.mean()), float(image.mean()), atol=5e-3)  # a downscale, not a crop


def test_the_shipped_calibration_carries_its_operating_point():
    from anomsynth.analysis.fusion import calibration_path

    path = calibration_path("default")
    payload = json.loads(path.read_text())
    point = Calibration.load(path).operating_point
    assert point is not None and point.id_images == payload["source"]["images"] == 80
    assert point.pixels == 80 * 64 * 80  # every pixel of the 80 world-val scenes at 64x80
    assert point.thresholds["0.01"] > point.thresholds["0.05"] > point.score_quantiles[500]
    assert point.fpr_at(point.thresholds["0.01"]) == pytest.approx(0.01, abs=2e-4)
    # the null statistics are those it was shipped with (the maps did not change)
    assert payload["spaces"]["lab"] == {"median": 0.06298577040433884, "q99": 0.19047249332070354}
    assert payload["spaces"]["rgbdiff"] == {"median": 0.07278713583946228, "q99": 0.3287147784233102}
    assert Detector().operating_point == point
    # measured with today's default edit at 64x80: a default run's ID rate needs no caveat there
    assert settings_differ(measured_edit(point, path), dataclasses.asdict(EditConfig())) == []
    assert point.source["image_size"] == [64, 80] and size_differs(point, (64, 80)) == []
    # the model card states the thresholds the file holds
    card = (path.parent / "README.md").read_text()
    assert f"**{point.thresholds['0.01']:.3f}**" in card and f"**{point.thresholds['0.05']:.3f}**" in card


def test_the_settings_a_point_was_measured_with(tmp_path):
    point = OperatingPoint.from_maps([np.arange(10.0)])
    default = dataclasses.asdict(EditConfig())
    assert settings_differ(default, dict(default, seed=5)) == []  # the seed does not shape the scores
    assert settings_differ(default, dict(default, samples=1, strength=1e4)) == [
        "strength 10000.0 (measured: 3000.0)", "samples 1 (measured: 6)"]
    assert settings_differ({}, default) == []  # nothing recorded: nothing to say
    # its own record first, else the calibration file's null settings, else nothing
    path = Calibration({"lab": NullStats(0.0, 1.0)}, {"edit": dict(default, samples=3)}).save(tmp_path / "c.json")
    assert measured_edit(point, path)["samples"] == 3
    recorded = dataclasses.replace(point, source={"edit": dict(default, samples=12)})
    assert measured_edit(recorded, path)["samples"] == 12 and recorded == point  # the record is not compared
    assert OperatingPoint.from_json(recorded.to_json()).source["edit"]["samples"] == 12
    assert measured_edit(point, tmp_path / "missing.json") == {} and measured_edit(point, None) == {}


def test_the_size_a_point_was_measured_at():
    point = OperatingPoint.from_maps([np.zeros((64, 80)), np.ones((64, 80))])
    assert point.source == {"image_size": [64, 80]}
    assert size_differs(point, (64, 80)) == [] and size_differs(point, (256, 320)) == ["size 320x256 (measured: 80x64)"]
    mixed = OperatingPoint.from_maps([np.zeros((64, 80)), np.ones((32, 40))])
    assert mixed.source == {} and size_differs(mixed, (256, 320)) == []  # mixed sizes: nothing to say
    assert OperatingPoint.from_json(point.to_json()).source == {"image_size": [64, 80]}


def test_calibrate_adds_an_operating_point_and_keeps_the_null(calibrated_model, tmp_path, capsys):
    from PIL import Image

    from anomsynth.cli import main
    from anomsynth.world import render_scene

    folder = tmp_path / "id"
    folder.mkdir()
    for k in range(2):
        Image.fromarray(render_scene(20 + k, (24, 30)).image).save(folder / f"{k}.png")
    out = shutil.copy(calibrated_model / "calibration.json", tmp_path / "calibration.json")
    before = json.loads(out.read_text())
    options = ["--model", str(calibrated_model), "--n", "2", "--steps", "2", "--samples", "1", "--device", "cpu"]
    assert main(["calibrate", str(folder), "-o", str(out), "--operating-point-only", *options]) == 0
    assert "operating point over 1440 pixels of 2 ID images: score" in capsys.readouterr().out
    after = json.loads(out.read_text())
    assert {k: v for k, v in after.items() if k != "operating_point"} == {
        k: v for k, v in before.items() if k != "operating_point"}  # the null as it was
    point = Calibration.load(out).operating_point
    assert (point.id_images, point.pixels) == (2, 2 * 24 * 30)
    assert point.source["data"] == str(folder) and point.source["edit"]["samples"] == 1  # what it was measured with
    assert point.source["image_size"] == [24, 30]
    assert point.thresholds["0.01"] >= point.thresholds["0.05"]
    assert main(["calibrate", str(folder), "-o", str(tmp_path / "none.json"), "--operating-point-only",
                 *options]) == 2
    assert "--operating-point-only adds to an existing calibration file; there is no" in capsys.readouterr().err
