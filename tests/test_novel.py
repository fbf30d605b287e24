"""Novel anomalies: the ID scene is the world's, exact masks and twins, every kind renders, splits, readers."""

import json

import numpy as np
import pytest
from PIL import Image

from anomsynth.cli import main
from anomsynth.data.classes import RUGD_ID, RUGD_PALETTE, ood_mask
from anomsynth.data.world import WorldDataset
from anomsynth.errors import AnomsynthError
from anomsynth.eval.datasets import Source, class_pixel_counts
from anomsynth.world import render_scene
from anomsynth.world.novel import NOVEL_KINDS, render_novel_scene
from anomsynth.world.novel_dataset import SPLITS, check_disjoint, split_kinds, write_novel_dataset

GENERIC = RUGD_ID["container/generic-object"]


def check_exact_mask(scene) -> np.ndarray:
    """Asserts the mask/twin contract of one scene; returns the anomaly mask (H, W)."""
    mask = scene.label == GENERIC
    assert np.array_equal(mask, ood_mask(scene.label)), "novel pixels must carry the generic-object class only"
    changed = (scene.image != scene.clean_image).any(axis=-1)
    assert not (changed & ~mask).any(), "image differs from its clean twin outside the mask"
    assert np.array_equal(scene.label[~mask], scene.clean_label[~mask])
    assert not ood_mask(scene.clean_label).any()
    assert sum(o["pixels"] for o in scene.objects) == mask.sum()
    return mask


def test_without_objects_it_is_the_world_scene():
    for seed in (0, 7):
        novel, world = render_novel_scene(seed, (40, 50), kinds=[]), render_scene(seed, (40, 50), allow_anomalies=False)
        assert np.array_equal(novel.image, world.image) and np.array_equal(novel.label, world.label)
        assert novel.objects == []


def test_deterministic_by_seed():
    a, b, c = (render_novel_scene(s, (48, 60)) for s in (3, 3, 4))
    assert np.array_equal(a.image, b.image) and np.array_equal(a.clean_image, b.clean_image) and a.objects == b.objects
    assert not np.array_equal(a.image, c.image)
    assert a.image.shape == (48, 60, 3) and a.image.dtype == np.uint8


@pytest.mark.parametrize("kind", NOVEL_KINDS)
def test_each_kind_renders_with_an_exact_mask(kind):
    scenes = [render_novel_scene(seed, (64, 80), kinds=[kind]) for seed in range(8)]
    sizes = []
    for scene in scenes:
        mask = check_exact_mask(scene)
        if scene.objects:
            obj = scene.objects[0]
            assert obj["novel_kind"] == kind and obj["class"] == "container/generic-object"
            assert obj["look"] in ("saturated", "camouflage", "neutral") and obj["texture"]
            x0, y0, x1, y1 = obj["bbox"]
            assert mask[y0:y1, x0:x1].sum() == obj["pixels"] == mask.sum()
            changed = (scene.image != scene.clean_image).any(axis=-1)
            if obj["pixels"] >= 20:
                assert changed[mask].mean() > 0.9, "most object pixels must differ from the twin"
        sizes.append(scene.objects[0]["pixels"] if scene.objects else 0)
    assert max(sizes) >= 40, f"{kind} never shows at a useful size: {sizes}"


def test_several_objects_and_sizes():
    scenes = [render_novel_scene(seed, (64, 80)) for seed in range(30)]
    counts = [s.info["n_laid_out"] for s in scenes]
    assert set(counts) == {1, 2, 3}
    sizes = [o["pixels"] for s in scenes for o in s.objects]
    assert min(sizes) < 30 and max(sizes) > 500
    for scene in scenes:
        check_exact_mask(scene)


def test_unknown_kind_and_tiny_size_refused():
    with pytest.raises(AnomsynthError, match="unknown novel kind 'car'"):
        render_novel_scene(0, kinds=["car"])
    with pytest.raises(AnomsynthError, match="too small"):
        render_novel_scene(0, (4, 80))


def test_dataset_written_and_read_back(tmp_path):
    summary = write_novel_dataset(tmp_path, n_val=3, n_test=4, size=(32, 40), seed=2, n_id=2, workers=1,
                                  progress=False)
    assert summary["splits"]["novel-test"]["scenes"] == {"world-train": 2, "world-ood": 4}
    seeds = {}
    for split, n in (("novel-val", 3), ("novel-test", 4)):
        root = tmp_path / split
        manifest = json.loads((root / "world.json").read_text())
        assert manifest["split"] == split and manifest["n_images"] == n + 2
        seeds[split] = {r["seed"] for r in manifest["images"] if r["scene"] == "world-ood"}
        data = WorldDataset(root, "ood")
        assert len(data) == n
        for sample in data:
            objects = data.objects(sample.name)
            assert objects and all(o["novel_kind"] in NOVEL_KINDS and o["pixels"] >= 5 for o in objects)
            twin = data.clean_twin(sample.name)
            mask = ood_mask(sample.label)
            assert mask.sum() == sum(o["pixels"] for o in objects)
            changed = (sample.image != twin.image).any(dim=0).numpy()
            assert not (changed & ~mask).any() and changed[mask].mean() > 0.5
            annotation = root / "RUGD_annotations" / "world-ood" / f"{sample.name}.png"
            colours = np.asarray(Image.open(annotation).convert("RGB"))
            palette = {tuple(c) for c in RUGD_PALETTE.tolist()}
            assert {tuple(c) for c in colours.reshape(-1, 3).tolist()} <= palette
        assert len(WorldDataset(root, "train")) == 2
        source = Source("world", str(root))
        assert len(source.eval_items()) == n
        assert class_pixel_counts(source)["frames"] == 2
    assert not seeds["novel-val"] & seeds["novel-test"], "val and test share a scene seed"
    val = sorted((tmp_path / "novel-val" / "RUGD_frames-with-annotations" / "world-ood").glob("*.png"))
    test = sorted((tmp_path / "novel-test" / "RUGD_frames-with-annotations" / "world-ood").glob("*.png"))
    assert {p.read_bytes() for p in val}.isdisjoint({p.read_bytes() for p in test})
    # the ID frames are the world's own ID scenes, the same in both splits
    id_frame = "RUGD_frames-with-annotations/world-train/novel-id_00000.png"
    assert (tmp_path / "novel-val" / id_frame).read_bytes() == (tmp_path / "novel-test" / id_frame).read_bytes()


def test_kinds_balanced_and_prefix_stable():
    frames = split_kinds(0, "novel-test", 60)
    assert frames == split_kinds(0, "novel-test", 90)[:60] and frames != split_kinds(0, "novel-val", 60)
    assert {len(f) for f in frames} == {1, 2, 3}
    per_kind = [sum(kind in f for f in frames) for kind in NOVEL_KINDS]
    assert max(per_kind) - min(per_kind) <= 2, per_kind


def test_repeated_seed_refused():
    records = [
        {"scene": "world-ood", "seed": 1},
        {"scene": "world-ood", "seed": 2},
        {"scene": "world-train", "seed": 3},
    ]
    check_disjoint(records)
    with pytest.raises(AnomsynthError, match="seeds repeat"):
        check_disjoint(records + [{"scene": "world-ood", "seed": 2}])
    with pytest.raises(AnomsynthError, match="seeds repeat"):
        check_disjoint(records + [{"scene": "world-ood", "seed": 3}])


@pytest.mark.slow
def test_same_for_any_worker_count(tmp_path):
    a = write_novel_dataset(tmp_path / "a", 2, 2, size=(24, 30), seed=5, n_id=1, workers=1, progress=False)
    b = write_novel_dataset(tmp_path / "b", 2, 2, size=(24, 30), seed=5, n_id=1, workers=2, progress=False)
    assert a["splits"] == b["splits"]
    for split in SPLITS:
        for name in ("RUGD_frames-with-annotations/world-ood", "RUGD_clean-twins/world-ood"):
            files = sorted(p.name for p in (tmp_path / "a" / split / name).glob("*.png"))
            assert files and all((tmp_path / "a" / split / name / f).read_bytes()
                                 == (tmp_path / "b" / split / name / f).read_bytes() for f in files)


def test_cli_writes_layout(tmp_path, capsys):
    out = tmp_path / "novel"
    code = main(["novel", str(out), "--n-val", "1", "--n-test", "2", "--n-id", "1", "--size", "24x32",
                 "--workers", "1", "--seed", "3", "--no-progress"])
    assert code == 0
    assert "novel-test: 2 frames" in capsys.readouterr().out
    assert len(list((out / "novel-test" / "RUGD_frames-with-annotations" / "world-ood").glob("*.png"))) == 2
    assert (out / "novel-val" / "RUGD_clean-twins" / "world-ood" / "novel-val_00000.png").is_file()
    assert (out / "novel-val" / "RUGD_annotations" / "RUGD_annotation-colormap.txt").is_file()
    assert json.loads((out / "novel.json").read_text())["kinds"] == list(NOVEL_KINDS)


def test_cli_bad_input(tmp_path, capsys):
    assert main(["novel", str(tmp_path / "n"), "--size", "8x8"]) == 2
    assert "error: size 8x8 is too small" in capsys.readouterr().err
    assert main(["novel", str(tmp_path / "n"), "--n-test", "-1", "--size", "24x32"]) == 2
    assert "n_test must be >= 0" in capsys.readouterr().err
