"""Evaluation harness end to end on tiny world datasets with a tiny real model; readers; baselines."""

import dataclasses
import json
import pickle

import numpy as np
import pytest
import torch
from PIL import Image

from anomsynth.diffusion.edit_config import EditConfig
from anomsynth.errors import AnomsynthError
from anomsynth.eval.baselines import (
    FeatureMapBaseline,
    FlowBaseline,
    GMMBaseline,
    NearestNeighbourBaseline,
    collect_training_features,
)
from anomsynth.eval.method_names import resolve, resolve_all
from anomsynth.eval.runner import Cache, EvalConfig, run
from anomsynth.world.dataset import write_world_dataset

METHODS = "ours,no-segments,ssim,forward,gmm[n_components=4],flow[steps=30]"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    write_world_dataset(root, n_train=8, n_test=4, size=(32, 40), seed=0, workers=1, progress=False,
                        min_anomaly_pixels=20)
    return root


def _config(world, model, out, **kw):
    base = dict(dataset="world", root=str(world), out=str(out), methods=METHODS, n=4, model=str(model),
                edit=EditConfig(steps=3, samples=1), fit_images=8, fit_samples=2000, progress=False, plots=False)
    base.update(kw)
    return EvalConfig(**base)


def _figures(results):
    return [{k: v for k, v in r.items() if k != "seconds_per_image"} for r in results["methods"]]


@pytest.fixture(scope="module")
def single(world, tiny_model_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval1")
    return out, run(_config(world, tiny_model_dir, out, plots=True))


@pytest.mark.slow
def test_end_to_end_on_four_world_images(single):
    out, results = single
    assert results["n_images"] == 4 and results["images_computed"] == 4
    names = [r["method"] for r in results["methods"]]
    assert names == ["ours", "no-segments", "ssim", "forward", "gmm[n_components=4]", "flow[steps=30]"]
    for r in results["methods"]:
        w = r["weighted"]
        assert 0.0 < w["ap"] <= 1.0 and 0.0 < w["auc_trapz"] <= 1.0 and 0.0 < w["best_pixel_f1"] <= 1.0
        assert 0.0 <= w["f1_star"] <= 1.0 and w["n_gt_components"] >= 4
        assert r["unweighted"]["ap"] > 0 and len(w["curve"]["recall"]) > 1
    table = (out / "table.md").read_text()
    assert "| AUC-PR |" in table and "`ours`" in table and "0.709 / 0.599" in table
    saved = json.loads((out / "results.json").read_text())
    assert saved["methods"][0]["weighted"]["ap"] == results["methods"][0]["weighted"]["ap"]
    assert (out / "pr_curves.png").stat().st_size > 1000
    # the cached maps reproduce the reported AP exactly (exact sklearn vs binned)
    from anomsynth.eval.datasets import Source
    from anomsynth.eval.metrics import average_precision, class_weights, pixel_weights

    cache, source = Cache(out), Source("world", saved["root"])
    table_w = class_weights(json.loads((out / "class_frequencies.json").read_text())["counts"], source.ood_ids)
    maps, oods, weights = [], [], []
    for name in saved["images"]:
        anomaly, _ = cache.load_map(resolve("ours"), name)
        label = cache.load_label(name)
        ood, void = source.masks(label)
        maps.append(anomaly), oods.append(ood), weights.append(pixel_weights(label, table_w, ood, void))
    exact = average_precision(np.stack(maps), np.stack(oods), np.stack(weights))
    assert results["methods"][0]["weighted"]["ap"] == pytest.approx(exact, abs=2e-3)


@pytest.mark.slow
def test_intervals_comparisons_and_failure_attribution(single):
    out, results = single
    assert results["bootstrap"]["resamples"] == 1000
    for r in results["methods"]:
        assert r["size_rules"] == {"smiyc": {"min_pred_size": 4, "min_gt_size": 4},
                                   "paper": {"min_pred_size": 4, "min_gt_size": 4}}  # 32x40: both at the floor
        for kind in ("weighted", "unweighted"):
            for figure in ("ap", "auc_trapz", "f1_star", "f1_star_paper"):
                lo, hi = r[kind]["ci95"][figure]
                assert 0.0 <= lo <= r[kind][figure] + 1e-9 and r[kind][figure] <= hi + 1e-9 and hi <= 1.0
            assert r[kind]["ci95"]["ap"][1] > r[kind]["ci95"]["ap"][0]  # 4 different images: a real spread
    table = (out / "table.md").read_text()
    ours = results["methods"][0]
    assert f"{ours['weighted']['ap']:.3f} [{ours['weighted']['ci95']['ap'][0]:.2f}, " in table
    assert "F1* (SMIYC rules)" in table and "F1* (paper rules)" in table and "pred >= 4 px" in table
    comparisons = {c["method"]: c for c in results["comparisons"]}
    assert set(comparisons) == {r["method"] for r in results["methods"][1:]}
    for c in comparisons.values():
        other = next(r for r in results["methods"] if r["method"] == c["method"])
        d = c["weighted.ap"]
        assert d["difference"] == pytest.approx(ours["weighted"]["ap"] - other["weighted"]["ap"])
        assert d["ci95"][0] <= d["ci95"][1] and isinstance(d["intervals_separate"], bool)
    fa = results["failure_attribution"]
    assert fa["method"] == "ours" and fa["n_gt_components"] == ours["weighted"]["n_gt_components"]
    assert sum(fa["counts"].values()) == fa["n_missed"] and 0 < fa["n_missed"] <= fa["n_gt_components"]
    crops = sorted((out / "failures").glob("*.png"))
    shown = sum(len(v) for v in fa["worst"].values())
    assert len(crops) == shown and all(len(v) == min(3, fa["counts"][c]) for c, v in fa["worst"].items())
    assert crops and crops[0].stat().st_size > 2000 and "Failure attribution of `ours`" in table


@pytest.mark.slow
def test_resume_computes_nothing_and_settings_are_checked(single, world, tiny_model_dir):
    out, first = single
    again = run(_config(world, tiny_model_dir, out))
    assert again["images_computed"] == 0 and _figures(again) == _figures(first)
    # a method added on resume reuses the cached edits and knows their edit time (not NaN)
    more = run(_config(world, tiny_model_dir, out, methods=METHODS + ",rgb", metric_variant="authors"))
    assert more["images_computed"] == 4
    rgb = next(r for r in more["methods"] if r["method"] == "rgb")
    ours = next(r for r in more["methods"] if r["method"] == "ours")
    assert ours["seconds_per_image"]["edit"] > 0
    assert rgb["seconds_per_image"]["edit"] == pytest.approx(ours["seconds_per_image"]["edit"])
    for name in first["images"]:
        assert (
            Cache(out).load_meta(resolve("rgb"), name)["edit_s"]
            == Cache(out).load_meta(resolve("ours"), name)["edit_s"]
        )
    # the authors' definitions, with intervals, and unchanged figures of ours
    a = ours["authors"]
    assert (
        0 < a["auc_pr"] <= 1
        and 0 < a["auc_pr_perfect"] <= 1
        and a["auc_pr_norm"] == pytest.approx(a["auc_pr"] / a["auc_pr_perfect"])
    )
    assert a["ci95"]["auc_pr"][0] <= a["auc_pr"] <= a["ci95"]["auc_pr"][1] and 0 <= a["segment_f1"] <= 1
    assert np.isclose(np.linspace(0.2, 0.9, 8), a["segment_threshold"]).sum() == 1
    assert ours["weighted"]["ap"] == first["methods"][0]["weighted"]["ap"]
    assert "AUC-PR (authors)" in (out / "table.md").read_text()
    with pytest.raises(AnomsynthError, match="other settings"):
        run(_config(world, tiny_model_dir, out, edit=EditConfig(steps=4)))


@pytest.mark.slow
def test_ray_two_workers_give_the_numbers_of_one(single, world, tiny_model_dir, tmp_path):
    out1, first = single
    results = run(_config(world, tiny_model_dir, tmp_path / "ray", workers=2))
    assert results["workers"] == 2 and results["images_computed"] == 4
    for a, b in zip(results["methods"], first["methods"]):  # separate processes: equal to float tolerance
        assert a["method"] == b["method"]
        assert a["weighted"]["ap"] == pytest.approx(b["weighted"]["ap"], abs=1e-4)
        assert a["weighted"]["f1_star"] == pytest.approx(b["weighted"]["f1_star"], abs=1e-3)
    for name in first["images"]:
        a, _ = Cache(out1).load_map(resolve("ours"), name)
        b, _ = Cache(tmp_path / "ray").load_map(resolve("ours"), name)
        np.testing.assert_allclose(a, b, atol=1e-5)


@pytest.mark.slow
def test_samples_and_anytime_rows(world, tiny_model_dir, tmp_path, single):
    """eval --samples 2 --anytime 3: the 2-seed row is the mean of two single-seed detections;
    the anytime rows come from the run that also gives ours (whose map is unchanged)."""
    from anomsynth.eval.config import eval_analysis_base
    from anomsynth.pipeline import Detector, DetectorConfig

    out = tmp_path / "instruments"
    results = run(_config(world, tiny_model_dir, out, methods="ours", samples=2, anytime=3, plots=True))
    names = [r["method"] for r in results["methods"]]
    assert names == ["ours", "ours[samples=2]", "ours[anytime=1/3]", "ours[anytime=2/3]"]
    cache, items = Cache(out), json.loads((out / "items.json").read_text())
    detector = Detector(DetectorConfig(model=str(tiny_model_dir), edit=EditConfig(steps=3, samples=1),
                                       analysis=eval_analysis_base()))
    from anomsynth.eval.datasets import Item, Source

    source = Source("world", str(world))
    for index, name in enumerate(results["images"][:2]):
        image, _ = source.load(Item(**items[index]))
        singles = [detector.detect(image, seed=index + k).anomaly for k in range(2)]
        mean, _ = cache.load_map(resolve("ours[samples=2]"), name)
        np.testing.assert_allclose(mean, np.mean(singles, axis=0), rtol=1e-4, atol=1e-5)
        assert cache.load_meta(resolve("ours[samples=2]"), name)["seeds"] == [index, index + 1]
        ours, _ = cache.load_map(resolve("ours"), name)
        np.testing.assert_allclose(ours, singles[0], rtol=1e-4, atol=1e-5)
        before, _ = Cache(single[0]).load_map(resolve("ours"), name)
        np.testing.assert_allclose(ours, before, rtol=1e-4, atol=1e-5)
    points = results["instruments"]["anytime"]["points"]
    assert [p["steps_done"] for p in points] == [1, 2, 3] and points[-1]["method"] == "ours"
    assert [p["ap"] for p in points] == [r["weighted"]["ap"] for r in results["methods"][2:]] + \
        [results["methods"][0]["weighted"]["ap"]]
    assert points[0]["t"] > points[1]["t"] > points[2]["t"] == 0
    s = results["instruments"]["samples"]
    assert s["n"] == 2 and s["target_samples"] == 1
    assert s["difference"]["difference"] == pytest.approx(s["ap"] - s["target_ap"])
    table = (out / "table.md").read_text()
    assert (
        "Anytime maps (`--anytime 3`)" in table
        and "| 3 / 3 | 0 |" in table
        and "2-seed mean map" in table
        and "against 1 seed " in table
    )
    assert (out / "anytime.png").stat().st_size > 5000
    with pytest.raises(AnomsynthError, match="more points than the 3 reverse steps"):
        run(_config(world, tiny_model_dir, tmp_path / "too-many", methods="ours", anytime=5, n=1))
    with pytest.raises(AnomsynthError, match="anytime='4/3'"):
        resolve("ours[anytime=4/3]")
    with pytest.raises(AnomsynthError, match="samples='0'.*from 1 to 64"):
        resolve("ours[samples=0]")
    assert resolve("ours[samples=3]").edit_config(EditConfig()).samples == 3


def test_rows_sharing_an_edit_average_its_samples(world, tiny_model_dir, tmp_path):
    """With 2 samples per edit, ours is the detector's mean map, and an ablation that shares the
    edit (another feature space) is the mean of its analyses of both cached samples."""
    from anomsynth.analysis.analyze import Analyzer
    from anomsynth.eval.config import eval_analysis_base
    from anomsynth.eval.datasets import Item, Source
    from anomsynth.pipeline import Detector, DetectorConfig

    out = tmp_path / "two-samples"
    edit = EditConfig(steps=3, samples=2)
    results = run(_config(world, tiny_model_dir, out, methods="ours,ours[features=lab]", edit=edit))
    cache, items = Cache(out), json.loads((out / "items.json").read_text())
    source = Source("world", str(world))
    analysis = eval_analysis_base()
    detector = Detector(DetectorConfig(model=str(tiny_model_dir), edit=edit, analysis=analysis))
    lab = Analyzer(dataclasses.replace(analysis, features="lab"))
    for index, name in enumerate(results["images"][:2]):
        image, _ = source.load(Item(**items[index]))
        key = cache.load_meta(resolve("ours"), name)["edit_key"]
        edits = cache.load_edit(key, name)
        assert edits.shape[0] == 2 and cache.load_meta(resolve("ours"), name)["seeds"] == [index, index + 1]
        ours, _ = cache.load_map(resolve("ours"), name)
        np.testing.assert_allclose(ours, detector.detect(image, seed=index).anomaly, rtol=1e-4, atol=1e-5)
        expected = np.mean([lab(image, torch.from_numpy(e)).anomaly for e in edits], axis=0)
        got, _ = cache.load_map(resolve("ours[features=lab]"), name)
        np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-5)
        assert np.abs(lab(image, torch.from_numpy(edits[0])).anomaly - expected).max() > 1e-4  # both samples count


def test_oracle_row_analyses_the_clean_twin(world, tiny_model_dir, tmp_path):
    """``oracle`` is the run's analysis with the world's clean twin as the edit: its map equals the
    analyzer's of (input, twin), it makes and caches no edit, and it takes no edit settings."""
    from anomsynth.analysis.analyze import Analyzer
    from anomsynth.data.world import WorldDataset
    from anomsynth.eval.config import eval_analysis_base
    from anomsynth.eval.datasets import Item, Source
    from anomsynth.pipeline import resolve_analysis

    out = tmp_path / "oracle"
    results = run(_config(world, tiny_model_dir, out, methods="oracle,oracle[features=lab]", n=2))
    assert [r["method"] for r in results["methods"]] == ["oracle", "oracle[features=lab]"]
    assert not (out / "cache" / "edits").exists() or not any((out / "cache" / "edits").rglob("*.npz"))
    cache, items = Cache(out), json.loads((out / "items.json").read_text())
    analyzer = Analyzer(resolve_analysis(eval_analysis_base(), str(tiny_model_dir), "cpu"))
    by_name = {item["name"]: Item(**item) for item in items}
    for name in results["images"]:
        image, _ = Source("world", str(world)).load(by_name[name])
        twin = WorldDataset(world).clean_twin(name).image
        got, _ = cache.load_map(resolve("oracle"), name)
        np.testing.assert_allclose(got, analyzer(image, twin, embedding="none").anomaly, rtol=1e-4, atol=1e-5)
        lab, _ = cache.load_map(resolve("oracle[features=lab]"), name)
        assert np.abs(lab - got).max() > 1e-3  # the override reaches the analysis
    assert results["methods"][0]["weighted"]["ap"] > 0.5  # a perfect edit changes the anomalies only
    for bad in ("oracle[samples=2]", "oracle[strength=1e3]", "oracle[anytime=1/2]"):
        with pytest.raises(AnomsynthError, match="makes no edit"):
            resolve(bad)
    source = Source("world", str(world), subset="all")
    in_distribution = next(item for item in source.eval_items() if not WorldDataset(world).has_twin(item.name))
    assert torch.equal(source.clean_twin(in_distribution), source.load(in_distribution)[0])  # its own twin
    with pytest.raises(AnomsynthError, match="only world datasets"):
        Source("rugd", str(tmp_path)).clean_twin(Item("x", "x.png", "x.png"))
    with pytest.raises(AnomsynthError, match="oracle needs the clean twins"):  # refused before any work
        run(_config(world, tiny_model_dir, tmp_path / "rugd-out", methods="ours,oracle", dataset="rugd"))
    assert not (tmp_path / "rugd-out").exists()


def test_baselines_fit_on_training_data_and_flag_outliers():
    rng = np.random.default_rng(0)
    train = rng.normal(size=(600, 6))
    inliers, outliers = rng.normal(size=(50, 6)), rng.normal(size=(50, 6)) + 4.0
    for estimator in (GMMBaseline(n_components=3, pca=4), NearestNeighbourBaseline(n_samples=300),
                      FlowBaseline(steps=150, components=2, hidden_features=(32, 32), pca=None)):
        estimator.fit(train)
        assert estimator.anomaly_score(outliers).mean() > estimator.anomaly_score(inliers).mean() + 1.0
        clone = pickle.loads(pickle.dumps(estimator))
        assert np.allclose(clone.anomaly_score(outliers), estimator.anomaly_score(outliers))
        assert np.isfinite(estimator.score(inliers))
    assert NearestNeighbourBaseline(n_samples=300).fit(train).n_stored_ == 300
    with pytest.raises(AnomsynthError, match="not fitted"):
        GMMBaseline().anomaly_score(train)


def test_feature_map_baseline_on_rgb_features():
    import torch

    from anomsynth.analysis.registry import load_features

    rgb = load_features("rgb")
    green = torch.zeros(3, 12, 16)
    green[1] = 0.8
    features = collect_training_features(rgb, [green + 0.02 * torch.rand(3, 12, 16) for _ in range(4)], max_samples=500)
    assert features.shape == (500, 3)
    model = FeatureMapBaseline(NearestNeighbourBaseline().fit(features), rgb, segments="none")
    test = green.clone()
    test[:, 4:8, 6:10] = torch.tensor([0.9, 0.1, 0.1])[:, None, None]  # a red square
    anomaly = model.anomaly_map(test)
    assert anomaly.shape == (12, 16)
    assert anomaly[5:7, 7:9].min() > 5 * anomaly[0:2, 0:3].max()


def test_method_names_and_overrides():
    m = resolve("ours[features=rgb,segments=none]")
    assert m.analysis == {"features": "rgb", "segments": "none"} and m.group == "ours"
    assert resolve("forward[strength=2e4]").edit == {"guidance": "forward", "strength": 20000.0}
    assert resolve("gmm[pca=8]").baseline_options == {"pca": 8}
    assert [x.name for x in resolve_all(None)][-1] == "ours"
    with pytest.raises(AnomsynthError, match="unknown method"):
        resolve("nope")
    with pytest.raises(AnomsynthError, match="unknown setting"):
        resolve("ours[colour=red]")


def test_world_reader_and_clean_twins(world):
    from anomsynth.data.world import WorldDataset

    data = WorldDataset(world, "ood")
    assert len(data) == 4
    sample = data[0]
    twin = data.clean_twin(sample.name)
    assert twin.image.shape == sample.image.shape and twin.label.shape == sample.label.shape
    from anomsynth.data.classes import ood_mask

    assert ood_mask(sample.label).sum() > 0 and ood_mask(twin.label).sum() == 0
    assert data.objects(sample.name) and len(WorldDataset(world, "all")) == 8


def _fake_rellis(root, frames):
    """RELLIS-3D layout with tiny frames: {name: label array}."""
    (root / "00000" / "pylon_camera_node").mkdir(parents=True)
    (root / "00000" / "pylon_camera_node_label_id").mkdir(parents=True)
    lines = []
    for name, label in frames.items():
        Image.fromarray(np.full((*label.shape, 3), 90, np.uint8)).save(
            root / "00000" / "pylon_camera_node" / f"{name}.jpg"
        )
        Image.fromarray(label.astype(np.uint8)).save(root / "00000" / "pylon_camera_node_label_id" / f"{name}.png")
        lines.append(f"00000/pylon_camera_node/{name}.jpg 00000/pylon_camera_node_label_id/{name}.png")
    for split in ("train", "val", "test"):
        (root / f"{split}.lst").write_text("\n".join(lines) + "\n")


def test_rellis_reader_and_prepare(tmp_path):
    from anomsynth.cli import main
    from anomsynth.data.rellis import RellisDataset, is_ood_image, load_label

    clean = np.full((40, 50), 3)  # grass
    with_person = clean.copy()
    with_person[10:12, 10:12] = 17  # 4 px = 0.2 % >= 0.025 %
    bad = clean.copy()
    bad[0, 0] = 2  # not a RELLIS id
    _fake_rellis(tmp_path / "rellis", {"frame0": clean, "frame1": with_person})
    data = RellisDataset(tmp_path / "rellis", "train")
    assert len(data) == 2 and data[1].label[10, 10] == 17 and data[1].image.shape == (3, 40, 50)
    assert not is_ood_image(data[0].label) and is_ood_image(data[1].label)
    Image.fromarray(bad.astype(np.uint8)).save(tmp_path / "bad.png")
    with pytest.raises(AnomsynthError, match="label id 2"):
        load_label(tmp_path / "bad.png")
    assert main(["prepare", "rellis", str(tmp_path / "rellis"), "-o", str(tmp_path / "id")]) == 0
    kept = sorted(p.name for p in (tmp_path / "id").glob("*.jpg"))
    assert kept == ["00000_frame0.jpg"]
    assert json.loads((tmp_path / "id" / "prepare.json").read_text())["dropped_ood"] == 1


def test_prepare_rugd_keeps_id_frames_of_training_scenes(tmp_path):
    from anomsynth.cli import main
    from anomsynth.data.classes import labels_to_colors
    from anomsynth.data.rugd import write_colormap

    root = tmp_path / "rugd"
    for scene, labels in (("trail", {"trail_00001": 3, "trail_00002": 8}), ("creek", {"creek_00001": 3})):
        (root / "RUGD_frames-with-annotations" / scene).mkdir(parents=True)
        (root / "RUGD_annotations" / scene).mkdir(parents=True)
        for name, cls in labels.items():
            label = np.full((20, 20), 3)
            label[:, :10] = cls  # 200 px of class cls
            Image.fromarray(np.zeros((20, 20, 3), np.uint8)).save(
                root / "RUGD_frames-with-annotations" / scene / f"{name}.png"
            )
            Image.fromarray(labels_to_colors(label)).save(root / "RUGD_annotations" / scene / f"{name}.png")
    write_colormap(root / "RUGD_annotations" / "RUGD_annotation-colormap.txt")
    assert main(["prepare", "rugd", str(root), "-o", str(tmp_path / "id")]) == 0
    assert sorted(p.name for p in (tmp_path / "id").glob("*.png")) == [
        "trail_00001.png"
    ]  # vehicle frame and test scene out


def test_bad_report_settings_are_refused_in_one_line(world, tmp_path):
    from anomsynth.cli import main

    with pytest.raises(AnomsynthError, match="unknown metric variant 'paper'"):
        run(EvalConfig(dataset="world", root=str(world), out=str(tmp_path / "a"), metric_variant="paper"))
    assert (
        main(["eval", "--dataset", "world", "--root", str(world), "-o", str(tmp_path / "b"), "--bootstrap", "-1"]) == 2
    )
    assert not (tmp_path / "b").exists()
