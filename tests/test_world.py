"""Procedural world: determinism, label/pixel agreement, clean twins, dataset writer, CLI."""

import json

import numpy as np
import pytest
from PIL import Image

from anomsynth.cli import main
from anomsynth.cli.world import parse_size
from anomsynth.data.classes import RUGD_OOD_CLASSES, RUGD_PALETTE, colors_to_labels, ood_mask
from anomsynth.data.rugd import RUGDDataset
from anomsynth.errors import AnomsynthError
from anomsynth.world import render_scene
from anomsynth.world.dataset import image_seed, write_world_dataset

ID_CLASS_IDS = [i for i in range(25) if i not in (8, 9, 12, 16, 17, 22, 24)]


def test_deterministic_by_seed():
    a, b, c = render_scene(5), render_scene(5), render_scene(6)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.label, b.label)
    assert np.array_equal(a.clean_image, b.clean_image) and a.objects == b.objects
    assert not np.array_equal(a.image, c.image)
    assert a.image.shape == (64, 80, 3) and a.image.dtype == np.uint8
    assert a.label.shape == (64, 80) and a.label.dtype == np.uint8


@pytest.mark.parametrize("seed", range(12))
def test_label_matches_pixels_drawn(seed):
    scene = render_scene(seed, n_anomalies=3)
    mask = ood_mask(scene.label)
    changed = (scene.image != scene.clean_image).any(axis=-1)
    assert not (changed & ~mask).any(), "image differs from its clean twin outside the OOD mask"
    assert np.array_equal(scene.label[~mask], scene.clean_label[~mask])
    assert not ood_mask(scene.clean_label).any()
    total = sum(o["pixels"] for o in scene.objects)
    assert total == mask.sum()
    if total:
        assert changed[mask].mean() > 0.8
    for obj in scene.objects:
        assert obj["class"] in RUGD_OOD_CLASSES
        x0, y0, x1, y1 = obj["bbox"]
        assert 0 <= x0 < x1 <= 80 and 0 <= y0 < y1 <= 64


def test_anomalies_appear_and_vary():
    scenes = [render_scene(s, n_anomalies=4) for s in range(20)]
    classes = {o["class"] for s in scenes for o in s.objects}
    assert len(classes) >= 5
    sizes = [o["pixels"] for s in scenes for o in s.objects]
    assert min(sizes) < 30 and max(sizes) > 500


def test_id_scenes_have_no_ood_pixel():
    for seed in range(10):
        scene = render_scene(seed, allow_anomalies=False)
        assert not ood_mask(scene.label).any() and scene.objects == []
        assert np.array_equal(scene.image, scene.clean_image)
        assert set(np.unique(scene.label)) <= set(ID_CLASS_IDS)
        assert len(np.unique(scene.label)) >= 4  # sky, ground, vegetation...


@pytest.mark.parametrize("size", [(37, 53), (128, 160)])
def test_any_resolution(size):
    scene = render_scene(3, size, n_anomalies=2)
    assert scene.image.shape == size + (3,) and scene.label.shape == size
    changed = (scene.image != scene.clean_image).any(axis=-1)
    assert not (changed & ~ood_mask(scene.label)).any()


def test_same_scene_at_two_resolutions():
    small, large = render_scene(9, (32, 40)), render_scene(9, (128, 160))
    down = large.image.reshape(32, 4, 40, 4, 3).mean(axis=(1, 3))
    assert np.abs(down - small.image.astype(float)).mean() < 25


def test_render_arguments_checked():
    with pytest.raises(AnomsynthError):
        render_scene(0, (4, 80))
    with pytest.raises(AnomsynthError):
        render_scene(0, allow_anomalies=False, n_anomalies=2)


def test_dataset_written_and_read_back(tmp_path):
    summary = write_world_dataset(tmp_path, n_train=6, n_test=3, size=(32, 40), seed=1, workers=1,
                                  progress=False, min_anomaly_pixels=10)
    assert summary["scenes"] == {"world-train": 6, "world-val": 1, "world-test": 3, "world-ood": 3}
    manifest = json.loads((tmp_path / "world.json").read_text())
    assert manifest["n_images"] == 13 and len(manifest["images"]) == 13
    data = RUGDDataset(tmp_path)
    assert len(data) == 13
    palette = {tuple(c) for c in RUGD_PALETTE}
    records = {r["file"][:-4]: r for r in manifest["images"]}
    for i in range(len(data)):
        sample = data[i]
        record = records[sample.name]
        ood = sample.scene == "world-ood"
        scene = render_scene(record["seed"], (32, 40), n_anomalies=record["n_anomalies"] if ood else None,
                             allow_anomalies=ood)
        assert np.array_equal(sample.label, scene.label)
        assert np.array_equal(sample.image.permute(1, 2, 0).mul(255).round().byte().numpy(), scene.image)
        if not ood:
            assert not ood_mask(sample.label).any()
        else:
            assert max(o["pixels"] for o in record["objects"]) >= 10
            twin = tmp_path / "RUGD_clean-twins" / "world-ood" / (sample.name + ".png")
            twin_label = tmp_path / "RUGD_clean-twins" / "world-ood" / "annotations" / (sample.name + ".png")
            assert np.array_equal(np.asarray(Image.open(twin)), scene.clean_image)
            assert np.array_equal(colors_to_labels(np.asarray(Image.open(twin_label))), scene.clean_label)
            changed = (scene.image != scene.clean_image).any(-1)
            assert changed.any() and not (changed & ~ood_mask(sample.label)).any()
        colours = np.asarray(Image.open(tmp_path / "RUGD_annotations" / sample.scene / (sample.name + ".png")))
        assert {tuple(c) for c in colours.reshape(-1, 3)} <= palette


def test_dataset_same_for_any_worker_count(tmp_path):
    a = write_world_dataset(
        tmp_path / "a", 4, 2, size=(24, 30), seed=3, workers=1, progress=False, min_anomaly_pixels=5
    )
    b = write_world_dataset(
        tmp_path / "b", 4, 2, size=(24, 30), seed=3, workers=2, progress=False, min_anomaly_pixels=5
    )
    assert [r["seed"] for r in a["images"]] == [r["seed"] for r in b["images"]]
    name = "RUGD_frames-with-annotations/world-ood/world-ood_00001.png"
    assert np.array_equal(np.asarray(Image.open(tmp_path / "a" / name)), np.asarray(Image.open(tmp_path / "b" / name)))
    assert image_seed(3, "world-train", 0) != image_seed(3, "world-train", 1) != image_seed(4, "world-train", 1)


def test_cli_writes_layout(tmp_path, capsys):
    out = tmp_path / "w"
    code = main(["world", str(out), "--n-train", "3", "--n-test", "1", "--size", "24x32", "--workers", "1",
                 "--no-progress", "--min-anomaly-pixels", "5"])
    assert code == 0
    assert "Wrote 6 frames" in capsys.readouterr().out
    assert len(list((out / "RUGD_frames-with-annotations" / "world-train").glob("*.png"))) == 3
    assert (out / "RUGD_annotations" / "RUGD_annotation-colormap.txt").is_file()
    assert (out / "RUGD_clean-twins" / "world-ood" / "world-ood_00000.png").is_file()


@pytest.mark.parametrize("text", ["64by80", "8x80", "x", "64x"])
def test_cli_bad_size(tmp_path, capsys, text):
    assert main(["world", str(tmp_path / "w"), "--size", text]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err
    assert not (tmp_path / "w").exists()


def test_parse_size():
    assert parse_size("64x80") == (64, 80) and parse_size("128X160") == (128, 160)
    with pytest.raises(AnomsynthError):
        parse_size("15x80")
