"""The instruments: uncertainty over seeds, lockstep comparison, anytime maps, sweeps, and their commands."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from PIL import Image

from anomsynth.analysis.analyzer_config import AnalyzerConfig
from anomsynth.cli import main
from anomsynth.diffusion.edit import edit_images
from anomsynth.diffusion.edit_config import EditConfig, SamplerConfig
from anomsynth.diffusion.sampler import guided_steps
from anomsynth.errors import AnomsynthError
from anomsynth.explore.anytime import anytime_points, detect_anytime
from anomsynth.explore.compare import compare_modes, parse_modes, rms_per_step
from anomsynth.explore.sweep import sweep
from anomsynth.explore.uncertainty import detect_samples
from anomsynth.imageio import to_model_range
from anomsynth.pipeline import Detector, DetectorConfig
from anomsynth.world import render_scene

ATOL = 1e-4  # batch vs single runs: CPU kernels differ in the last bits; a wrong seed or map differs by >1e-2


def scene(seed=3, size=(32, 40)):
    s = render_scene(seed, size=size, n_anomalies=1)
    image = torch.from_numpy(s.image).permute(2, 0, 1).float() / 255
    return image, s


@pytest.fixture(scope="module")
def detector(tiny_model_dir):
    config = DetectorConfig(model=str(tiny_model_dir), edit=EditConfig(steps=3, seed=1, samples=1),
                            analysis=AnalyzerConfig(features="unet", embedding="none"))
    return Detector(config)


def test_one_preparation_scores_each_edit_as_the_analyzer_alone(detector):
    image, _ = scene()
    edits = [torch.rand(3, 16, 20, generator=torch.Generator().manual_seed(k)) for k in range(3)]
    prepared = detector.analyzer.prepare(image, (16, 20))
    each = detector.analyzer.analyze_edits(prepared, edits).sample_maps
    for edit, fast in zip(edits, each):
        exact = detector.analyzer(image, edit).anomaly
        np.testing.assert_array_equal(fast, exact)  # the same computation
        assert exact.std() > 1e-3  # not a constant map: the comparison means something


@pytest.mark.parametrize("rule", ["median", "min"])
def test_instruments_combine_samples_like_detect(detector, rule):
    """With any sample rule, the instruments' map of several samples is the detector's map."""
    analysis = replace(detector.config.analysis, sample_rule=rule)
    config = replace(detector.config, analysis=analysis, edit=replace(detector.config.edit, samples=3))
    ruled = Detector(config, denoiser=detector.denoiser)
    image, _ = scene()
    detection = ruled.detect(image, seed=2)
    again = ruled.analyzer.analyze_edits(detection.prepared, detection.sample_edits)  # the detection's preparation
    np.testing.assert_array_equal(again.anomaly, detection.anomaly)
    assert not np.allclose(detection.anomaly, detection.sample_maps.mean(0), atol=1e-3)  # the rule matters here
    cell = sweep(ruled, image, [config.edit.strength], [config.edit.t_start], seed=2).cells[0]
    np.testing.assert_allclose(cell.anomaly, detection.anomaly, atol=ATOL)
    samples = detect_samples(ruled, image, n=3, seed=2)
    assert samples.rule == rule
    np.testing.assert_allclose(samples.anomaly, detection.anomaly, atol=ATOL)


def test_samples_mean_is_the_mean_of_single_seed_maps(detector):
    image, _ = scene()
    result = detect_samples(detector, image, n=3, seed=5)
    assert result.seeds == [5, 6, 7]
    singles = [detector.detect(image, seed=s).anomaly for s in result.seeds]
    np.testing.assert_allclose(result.mean, np.mean(singles, axis=0), atol=ATOL)
    np.testing.assert_allclose(result.std, np.std(singles, axis=0), atol=ATOL)
    assert result.std.max() > 1e-4  # different seeds give different maps
    for k, single in enumerate(singles):
        np.testing.assert_allclose(result.maps[k], single, atol=ATOL)
    with pytest.raises(AnomsynthError, match="between 1 and 64"):
        detect_samples(detector, image, n=0)


def test_modes_share_the_noise(detector):
    """Lockstep: same seed, `none` and `reverse` with strength 0 give the same trajectory (DDPM:
    fresh noise every step), and every mode starts from the same x_T."""
    x = to_model_range(torch.rand(1, 3, 16, 20))
    runs = {}
    for mode in ("none", "reverse", "forward"):
        config = SamplerConfig(guidance=mode, lam=0.0 if mode != "forward" else 1e-2, sampler="ddpm", steps=4)
        runs[mode] = [r.x_next.clone() for r in guided_steps(detector.denoiser, x, config, seeds=[7])]
        first = next(guided_steps(detector.denoiser, x, config, seeds=[7]))
        runs[mode + "_start"] = first.x_t
    for a, b in zip(runs["none"], runs["reverse"]):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
    assert torch.equal(runs["none_start"], runs["forward_start"])
    assert (runs["none"][-1] - runs["forward"][-1]).abs().max() > 1e-3  # guidance does change it


def test_compare_one_mode_equals_detect(detector):
    image, _ = scene()
    result = compare_modes(detector, image, ["reverse"], seed=2)
    single = detector.detect(image, seed=2)
    np.testing.assert_allclose(result.runs["reverse"].anomaly, single.anomaly, atol=ATOL)
    torch.testing.assert_close(result.runs["reverse"].edited, single.edited, atol=ATOL, rtol=0)


def test_compare_divergence(detector):
    image, _ = scene()
    modes = ["reverse", "mismatched", "none"]
    result = compare_modes(detector, image, modes, seed=2)
    assert result.modes == modes
    div = result.divergence()
    assert set(div["pairs"]) == {"reverse vs mismatched", "reverse vs none", "mismatched vs none"}
    assert len(div["steps"]) == 3 and div["t"][0] == EditConfig().t_start
    for curves in div["pairs"].values():
        assert curves["x_t"][0] == pytest.approx(0.0, abs=1e-7)  # the same initial noise
    runs = result.runs
    expected = rms_per_step(runs["reverse"].x_t, runs["none"].x_t)
    assert div["pairs"]["reverse vs none"]["x_t"] == pytest.approx(expected)
    assert div["pairs"]["reverse vs none"]["x_t"][-1] > 1e-4  # guidance moved it
    # a mode's run is the detector's run with that mode
    none_detector = Detector(replace(detector.config, edit=replace(detector.config.edit, guidance="none")),
                             denoiser=detector.denoiser, analyzer=detector.analyzer)
    np.testing.assert_allclose(runs["none"].anomaly, none_detector.detect(image, seed=2).anomaly, atol=ATOL)
    with pytest.raises(AnomsynthError, match="unknown guidance"):
        parse_modes("reverse,sideways")
    with pytest.raises(AnomsynthError, match="once"):
        parse_modes("reverse,reverse")


def test_compare_callback_stops_everything(detector):
    image, _ = scene()
    seen = []
    result = compare_modes(detector, image, ["reverse", "forward"], callback=lambda mode, r: seen.append(mode) or True)
    assert result.stopped and result.modes == ["reverse"] and seen == ["reverse"]


def test_anytime_points_and_last_map_is_final(detector):
    assert anytime_points(50, 10) == [5, 10, 15, 20, 25, 30, 35, 40, 45, 50]
    assert anytime_points(3, 10) == [1, 2, 3]
    image, _ = scene()
    steps = replace(detector.config.edit, steps=6)
    det6 = Detector(replace(detector.config, edit=steps), denoiser=detector.denoiser, analyzer=detector.analyzer)
    result = detect_anytime(det6, image, k=3, seed=4)
    assert result.steps_done == [2, 4, 6]
    plain = det6.detect(image, seed=4)
    np.testing.assert_allclose(result.maps[-1], plain.anomaly, atol=1e-6)
    assert all(m.shape == image.shape[-2:] for m in result.maps)
    assert not np.allclose(result.maps[0], result.maps[-1], atol=1e-3)  # the map changes over the steps
    agreement = result.agreement()
    assert agreement[-1] == pytest.approx(1.0)
    assert agreement[0] == pytest.approx(np.corrcoef(result.maps[0].ravel(), result.maps[-1].ravel())[0, 1])
    exact = detect_anytime(det6, image, k=3, seed=4, exact=True)
    # an exact intermediate map is the analysis of that step's mu0
    np.testing.assert_allclose(exact.maps[0], det6.analyzer(image, exact.previews[0]).anomaly, atol=ATOL)


def test_sweep_cells_equal_individual_edits(detector):
    image, _ = scene()
    result = sweep(detector, image, [3e3, 3e4], [None, 500], seed=3)
    assert len(result.cells) == 4
    for strength, t in ((3e3, None), (3e4, 500)):
        config = replace(detector.config.edit, strength=strength, t_start=t)
        alone = edit_images(detector.denoiser, [image], config, [3])
        cell = result.cell(strength, t)
        torch.testing.assert_close(cell.edited, alone.edited[0], atol=1e-6, rtol=0)
        np.testing.assert_allclose(cell.anomaly, detector.analyzer(image, alone.edited_model[0]).anomaly, atol=ATOL)
    a, b = result.cell(3e3, 500), result.cell(3e4, 500)
    assert not torch.allclose(a.edited, b.edited)  # the strength matters
    with pytest.raises(AnomsynthError, match="t-starts"):
        sweep(detector, image, [1e4], [2000])
    with pytest.raises(AnomsynthError, match="t-starts"):
        sweep(detector, image, [1e4], [0])  # the library's pure noise is None, not the page's 0


def test_sweep_stats_with_mask(detector):
    image, _ = scene()
    mask = np.zeros(image.shape[-2:], bool)
    mask[8:20, 10:30] = True
    result = sweep(detector, image, [1e4], [500], mask=mask)
    stats = result.cells[0].stats
    anomaly = result.cells[0].anomaly
    assert stats["anomaly"]["inside"] == pytest.approx(float(anomaly[mask].mean()), rel=1e-6)
    assert stats["anomaly"]["outside"] == pytest.approx(float(anomaly[~mask].mean()), rel=1e-6)
    from sklearn.metrics import average_precision_score

    assert stats["ap"] == pytest.approx(average_precision_score(mask.ravel(), anomaly.ravel()))
    assert 0 < stats["rgb_change"]["mean"] < 1


# -- commands --------------------------------------------------------------------------------------


@pytest.fixture
def scene_file(tmp_path):
    image, _ = scene(size=(40, 50))
    path = tmp_path / "scene.png"
    Image.fromarray((image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(path)
    return path


def common_args(model_dir):
    return ["--model", str(model_dir), "--steps", "3", "--embedding", "none", "--weights", str(model_dir)]


def test_detect_samples_command(tiny_model_dir, tmp_path, scene_file):
    out = tmp_path / "out"
    assert main(["detect", str(scene_file), "-o", str(out), "--samples", "2", *common_args(tiny_model_dir)]) == 0
    mean, std = np.load(out / "anomaly.npy"), np.load(out / "uncertainty.npy")
    maps = [np.load(out / "samples" / f"anomaly_{k}.npy") for k in range(2)]
    np.testing.assert_allclose(mean, np.mean(maps, 0), atol=1e-6)
    np.testing.assert_allclose(std, np.std(maps, 0), atol=1e-6)
    assert mean.shape == (40, 50)
    assert (out / "samples" / "edited_1.png").exists() and (out / "samples.png").stat().st_size > 5000
    summary = json.loads((out / "detect.json").read_text())
    assert summary["seeds"] == [0, 1]


def test_detect_anytime_command(tiny_model_dir, tmp_path, scene_file):
    out = tmp_path / "out"
    assert main(["detect", str(scene_file), "-o", str(out), "--anytime", "3", *common_args(tiny_model_dir)]) == 0
    files = sorted(p.name for p in (out / "anytime").glob("step_*.npy"))
    assert files == ["step_001.npy", "step_002.npy", "step_003.npy"]
    np.testing.assert_allclose(np.load(out / "anytime" / "step_003.npy"), np.load(out / "anomaly.npy"), atol=1e-6)
    assert (out / "anytime.png").stat().st_size > 5000
    # with 2 samples every anytime map is the mean over both, the last the final map
    both = tmp_path / "both"
    assert main(["detect", str(scene_file), "-o", str(both), "--anytime", "3", "--samples", "2",
                 *common_args(tiny_model_dir)]) == 0
    np.testing.assert_allclose(np.load(both / "anytime" / "step_003.npy"), np.load(both / "anomaly.npy"), atol=1e-6)
    assert (both / "uncertainty.npy").is_file() and len(list((both / "samples").glob("anomaly_*.npy"))) == 2
    assert not np.allclose(np.load(both / "anytime" / "step_001.npy"), np.load(out / "anytime" / "step_001.npy"),
                           atol=1e-4)


def test_compare_command_and_recording(tiny_model_dir, tmp_path, scene_file):
    from anomsynth.recording import read_recording

    out = tmp_path / "cmp"
    rrd = tmp_path / "cmp.rrd"
    assert main(["compare", str(scene_file), "-o", str(out), "--guidance", "reverse,forward", "--seed", "3",
                 "--samples", "1", "--rerun", str(rrd), *common_args(tiny_model_dir)]) == 0
    div = json.loads((out / "divergence.json").read_text())
    assert set(div["pairs"]) == {"reverse vs forward"} and len(div["pairs"]["reverse vs forward"]["x_t"]) == 3
    for mode in ("reverse", "forward"):
        assert np.load(out / mode / "anomaly.npy").shape == (40, 50) and (out / mode / "edited.png").exists()
    assert (out / "compare.png").exists() and (out / "divergence.png").exists()
    info = read_recording(rrd)
    assert info["recordings"] == 1 and "step" in info["timelines"]
    for mode in ("reverse", "forward"):
        assert info["entities"][f"/{mode}/x_t"] == 3 and info["entities"][f"/{mode}/maps/anomaly"] == 1


def test_sweep_command(tiny_model_dir, tmp_path, scene_file):
    mask = np.zeros((40, 50), np.uint8)
    mask[10:25, 15:35] = 255
    Image.fromarray(mask).save(tmp_path / "mask.png")
    out = tmp_path / "sw"
    assert main(["sweep", str(scene_file), "-o", str(out), "--strengths", "1e3,1e4", "--t-starts", "none,500",
                 "--mask", str(tmp_path / "mask.png"), *common_args(tiny_model_dir)]) == 0
    summary = json.loads((out / "sweep.json").read_text())
    assert [(c["strength"], c["t_start"]) for c in summary["cells"]] == [(1e3, 0), (1e3, 500), (1e4, 0), (1e4, 500)]
    assert all(0 <= c["ap"] <= 1 for c in summary["cells"])
    cell = np.load(out / "cells" / "s10000_t500" / "anomaly.npy")
    assert summary["cells"][3]["anomaly"]["inside"] == pytest.approx(float(cell[mask > 0].mean()), rel=1e-5)
    assert (out / "sweep.png").exists() and (out / "cells" / "s1000_t0" / "anomaly.npy").exists()
    from anomsynth.cli.sweep import parse_t_starts

    assert parse_t_starts("none, 0,500") == [None, None, 500]  # the page's 0 and the library's none: pure noise
    assert main(["sweep", str(scene_file), "-o", str(out), "--strengths", "x", *common_args(tiny_model_dir)]) == 2
    (tmp_path / "bad.png").write_text("not an image")
    assert main(["sweep", str(scene_file), "-o", str(out), "--mask", str(tmp_path / "bad.png"),
                 *common_args(tiny_model_dir)]) == 2
