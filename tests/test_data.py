"""RUGD class table and the RUGD-layout reader."""

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from anomsynth.data.classes import (
    RELLIS_CLASSES,
    RELLIS_OOD_IDS,
    RUGD_CLASSES,
    RUGD_ID,
    RUGD_OOD_CLASSES,
    RUGD_PALETTE,
    colors_to_labels,
    labels_to_colors,
    ood_class_ids,
    ood_mask,
    rellis_ood_mask,
)
from anomsynth.data.rugd import (
    TEST_SCENES,
    TRAIN_SCENES,
    VAL_SCENES,
    RUGDDataset,
    is_ood_image,
    read_colormap,
    write_colormap,
)
from anomsynth.errors import AnomsynthError


def test_class_table_matches_facts():
    assert len(RUGD_CLASSES) == 25 and RUGD_CLASSES[0] == "void" and RUGD_CLASSES[24] == "picnic-table"
    assert RUGD_ID["vehicle"] == 8 and RUGD_ID["bridge"] == 22 and RUGD_ID["sky"] == 7
    assert RUGD_PALETTE.shape == (25, 3) and len({tuple(c) for c in RUGD_PALETTE}) == 25
    assert tuple(RUGD_PALETTE[RUGD_ID["dirt"]]) == (108, 64, 20)
    assert tuple(RUGD_PALETTE[RUGD_ID["picnic-table"]]) == (114, 85, 47)
    assert ood_class_ids() == (8, 9, 12, 16, 17, 22, 24)
    assert ood_class_ids(include_water=True) == (6, 8, 9, 12, 16, 17, 22, 24)
    assert len(RUGD_OOD_CLASSES) == 7
    assert {RELLIS_CLASSES[i] for i in RELLIS_OOD_IDS} == {"vehicle", "person", "barrier", "rubble"}


def test_colors_round_trip_and_ood_mask():
    rng = np.random.default_rng(0)
    label = rng.integers(0, 25, size=(7, 9))
    rgb = labels_to_colors(label)
    assert rgb.dtype == np.uint8 and rgb.shape == (7, 9, 3)
    back = colors_to_labels(rgb)
    assert back.dtype == np.int64 and np.array_equal(back, label)
    mask = ood_mask(label)
    assert np.array_equal(mask, np.isin(label, [8, 9, 12, 16, 17, 22, 24]))
    assert np.array_equal(ood_mask(label, include_water=True), mask | (label == 6))
    assert np.array_equal(rellis_ood_mask(np.array([[8, 17, 27, 34, 1, 0]])), [[True] * 4 + [False] * 2])


def test_unknown_colour_is_named():
    rgb = labels_to_colors(np.zeros((3, 4), np.int64))
    rgb[1, 2] = (1, 2, 3)
    with pytest.raises(AnomsynthError, match=r"\[1, 2, 3\].*row 1, col 2"):
        colors_to_labels(rgb)


def test_colormap_file_round_trip(tmp_path):
    path = write_colormap(tmp_path / "cm.txt")
    first = path.read_text().splitlines()[0]
    assert first == "0 void 0 0 0"
    names, palette = read_colormap(path)
    assert names == RUGD_CLASSES and np.array_equal(palette, RUGD_PALETTE)


def test_scene_splits():
    assert len(TRAIN_SCENES) == 11 and "trail-15" in TRAIN_SCENES
    assert VAL_SCENES == ("park-8", "trail-5")
    assert set(TEST_SCENES) == {"creek", "park-1", "trail-7", "trail-13"}
    assert not set(TRAIN_SCENES) & set(TEST_SCENES)


def make_root(root: Path, scenes=("trail-7",), n=2, size=(12, 16)) -> Path:
    rng = np.random.default_rng(1)
    for scene in scenes:
        (root / "RUGD_frames-with-annotations" / scene).mkdir(parents=True)
        (root / "RUGD_annotations" / scene).mkdir(parents=True)
        for i in range(n):
            image = rng.integers(0, 256, size + (3,), dtype=np.uint8)
            label = np.full(size, RUGD_ID["grass"])
            label[: i * 6, :] = RUGD_ID["person"]
            Image.fromarray(image).save(root / "RUGD_frames-with-annotations" / scene / f"{scene}_{i:05d}.png")
            Image.fromarray(labels_to_colors(label)).save(root / "RUGD_annotations" / scene / f"{scene}_{i:05d}.png")
    write_colormap(root / "RUGD_annotations" / "RUGD_annotation-colormap.txt")
    return root


def test_dataset_reads_layout(tmp_path):
    root = make_root(tmp_path, scenes=("trail-7", "creek"))
    data = RUGDDataset(root, scenes=["trail-7"])
    assert len(data) == 2 and data.names() == ["trail-7_00000", "trail-7_00001"]
    sample = data[1]
    assert sample.scene == "trail-7" and sample.name == "trail-7_00001"
    assert tuple(sample.image.shape) == (3, 12, 16) and float(sample.image.max()) <= 1.0
    assert sample.label.dtype == np.int64 and (sample.label[:6] == RUGD_ID["person"]).all()
    assert is_ood_image(sample.label, min_pixels=96) and not is_ood_image(data[0].label)
    assert len(RUGDDataset(root)) == 4
    with pytest.raises(IndexError):
        data[2]


def test_dataset_errors(tmp_path):
    with pytest.raises(AnomsynthError, match="not in RUGD's layout"):
        RUGDDataset(tmp_path)
    root = make_root(tmp_path / "r")
    with pytest.raises(AnomsynthError, match="scene 'park-1' not found"):
        RUGDDataset(root, scenes=["park-1"])
    (root / "RUGD_annotations" / "trail-7" / "trail-7_00001.png").unlink()
    with pytest.raises(AnomsynthError, match="has no annotation"):
        RUGDDataset(root)
