"""The app's request layer without a server: settings by name, streaming, model pool, input
checks, panels (shared scale, AP/F1, zip), the examples' ground truth, the teaching plot."""

import base64
import io
import json
import shlex
import threading
import zipfile
from dataclasses import fields
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from PIL import Image

from anomsynth.diffusion.edit_config import EditConfig
from anomsynth.errors import AnomsynthError
from anomsynth.pipeline import Detector
from anomsynth.ui.controls import (
    EDIT_FIELDS,
    command_line,
    conversion_notes,
    default_values,
    detector_config,
    hide_paths,
    library_settings,
    page_message,
    prepare_input,
    settings,
)
from anomsynth.ui.examples import SCENES, image_key, load_examples, render_example
from anomsynth.ui.model_pool import ModelChoice, ModelPool, parse_ddpm_settings
from anomsynth.ui.panels import result_from_detection, result_zip, scores, shared_scale
from anomsynth.ui.streaming import Live, Outcome, stream_detection
from anomsynth.ui.views import bar_label
from anomsynth.viz import to_uint8

ROOT = Path(__file__).resolve().parents[1]


def test_settings_are_named_after_the_library_fields():
    assert EDIT_FIELDS == tuple(f.name for f in fields(EditConfig))
    values = default_values()
    assert set(EDIT_FIELDS) <= set(values) and {"features", "upsample", "segments", "embedding"} <= set(values)
    config = detector_config(values)
    assert config.edit == EditConfig()  # the page's defaults are the library's
    config = detector_config(settings(strength=4.5, t_start=0, segments=False, guidance="forward", seed=7))
    assert config.edit.strength == pytest.approx(10 ** 4.5) and config.edit.t_start is None
    assert config.edit.guidance == "forward" and config.edit.seed == 7
    assert config.analysis.segments == "none" and config.model == "default"
    with pytest.raises(AnomsynthError, match="unknown settings: bogus"):
        settings(bogus=1)
    # the bounds are the fields' declarations (log10 of the strength's maximum, 1e9, for the slider's unit)
    for overrides, message in (({"strength": 12}, "log10 strength must be at most 9"), ({"steps": 2.5}, "whole number"),
                               ({"seed": -1}, "seed must be at least 0"), ({"strength": "x"}, "must be a number"),
                               ({"samples": 0}, r"samples must be in \[1, 64\]"),
                               ({"robust_scale": "x"}, "robust_scale must be a number")):
        with pytest.raises(AnomsynthError, match=message):
            detector_config(settings(**overrides))
    config = detector_config(settings(samples=3, robust_scale=0.25))
    assert (config.edit.samples, config.edit.robust_scale) == (3, 0.25)
    assert detector_config(settings(robust_scale=0)).edit.robust_scale is None  # 0 on the page: squared difference
    with pytest.raises(AnomsynthError, match="robust_scale must be in"):  # the run refuses it in one line
        detector_config(settings(robust_scale=-1)).edit.validate()


def test_the_equivalent_command_parses_to_the_same_config():
    from anomsynth.cli import build_parser
    from anomsynth.cli.analyze import analyzer_config_from_args
    from anomsynth.cli.common import edit_config_from_args

    config = detector_config(settings(guidance="mismatched", strength=3.7, sampler="ddpm", steps=20, t_start=400,
                                      seed=5, samples=2, robust_scale=0.3, features="rgb", segments=False,
                                      embedding="pca"))
    command = command_line(config, image="my scene.png")
    words = shlex.split(command)
    assert words[:5] == ["python", "-m", "anomsynth", "detect", "my scene.png"]
    args = build_parser().parse_args(words[3:])
    edit = edit_config_from_args(args)
    assert edit.guidance == "mismatched" and edit.steps == 20 and edit.t_start == 400 and edit.seed == 5
    assert edit.strength == pytest.approx(10 ** 3.7, rel=1e-5) and edit.sampler == "ddpm"
    assert (edit.samples, edit.robust_scale) == (2, 0.3)
    analysis = analyzer_config_from_args(args, "cpu")
    assert (analysis.features, analysis.segments, analysis.embedding) == ("rgb", "none", "pca")


def test_page_messages_carry_no_command_line_advice():
    message = page_message(AnomsynthError("no weights for features 'maskclip' offline (HF_HUB_OFFLINE=1): looked in "
                                          "x; pass --weights FILE, unset HF_HUB_OFFLINE to download"))
    assert "--" not in message and "maskclip" in message and "unet" in message


def test_stream_yields_frames_the_analysis_stage_and_stops_on_request(tiny_model_dir):
    pool = ModelPool(tiny_model_dir)
    config = detector_config(settings(steps=12, embedding="none", segments=False))
    stop = threading.Event()
    items = []
    with pool.lease(ModelChoice()) as denoiser:
        for item in stream_detection(Detector(config, denoiser=denoiser), torch.rand(3, 24, 30), 0, stop, every_s=0.0):
            items.append(item)
            if isinstance(item, Live) and item.step == 3:
                stop.set()
    live = [i for i in items if isinstance(i, Live)]
    outcome = items[-1]
    assert isinstance(outcome, Outcome) and outcome.detection.stopped
    assert "analysis" in items and items.index("analysis") < len(items) - 1
    assert live[0].step == 1 and live[0].total == 12 and live[0].x_t.shape == (16, 20, 3)
    assert outcome.steps_done < 12 and outcome.detection.anomaly.shape == (24, 30)
    frames = outcome.frames
    assert len(frames) == outcome.steps_done and frames.t[0] == EditConfig().t_start
    assert frames.t == sorted(frames.t, reverse=True)
    assert frames.grad_picture(0).shape == (16, 20, 3) and frames.grad_maps[0].dtype == np.float32


def test_stream_raises_the_runs_error(tiny_model_dir):
    config = detector_config(settings(steps=2, features="no-such-features"))
    with pytest.raises(AnomsynthError, match="unknown features"):
        list(stream_detection(Detector(config, denoiser=ModelPool(tiny_model_dir).preload()), torch.rand(3, 16, 20), 0))


def test_pool_loads_once_and_lends_distinct_replicas(tiny_model_dir):
    pool = ModelPool(tiny_model_dir)
    with pool.lease(ModelChoice()) as a, pool.lease(ModelChoice()) as b:
        assert a is not b and a.network is not b.network
        torch.testing.assert_close(next(a.parameters()), next(b.parameters()))
    with pool.lease(ModelChoice()) as c:
        assert c is a or c is b  # returned replicas are reused
    assert pool.loads == 1
    with pytest.raises(AnomsynthError, match="model paths are disabled"):
        ModelPool(tiny_model_dir, allow_paths=False).preload(ModelChoice("folder", str(tiny_model_dir)))
    with pytest.raises(AnomsynthError, match="enter the model's path"):
        pool.preload(ModelChoice("ddpm-pytorch", " "))
    with pytest.raises(AnomsynthError, match="is not a local path"):
        ModelPool("/nonexistent/model-folder").preload()


def test_ddpm_checkpoint_through_the_pool(tmp_path):
    ddpm = pytest.importorskip("denoising_diffusion_pytorch")
    unet = ddpm.Unet(dim=8, dim_mults=(1, 2), flash_attn=False)
    diffusion = ddpm.GaussianDiffusion(unet, image_size=(16, 16), timesteps=1000)
    state = {f"ema_model.{k}": v for k, v in diffusion.state_dict().items()}
    torch.save({"step": 7, "model": diffusion.state_dict(), "ema": state}, tmp_path / "model-1.pt")
    ddpm_settings = parse_ddpm_settings(8, "1, 2", "pred_v", "sigmoid", 1000, "16x16")
    denoiser = ModelPool().preload(ModelChoice("ddpm-pytorch", str(tmp_path / "model-1.pt"), ddpm_settings))
    assert tuple(denoiser.image_size) == (16, 16)
    with pytest.raises(AnomsynthError, match="dim_mults"):
        parse_ddpm_settings(8, "1,x", "pred_v", "sigmoid", 1000, "16x16")


def test_prepare_input_payloads(tmp_path):
    rgb = np.full((30, 40, 3), (10, 20, 30), np.uint8)
    Image.fromarray(rgb).save(tmp_path / "a.png")
    image, notes = prepare_input({"path": str(tmp_path / "a.png"), "orig_name": "a.png"})
    assert image.shape == (3, 30, 40) and notes == []
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="PNG")
    url = "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()
    torch.testing.assert_close(prepare_input({"url": url, "path": None})[0], image)
    wide, notes = prepare_input(np.zeros((100, 1000, 3), np.uint8), max_side=200)
    assert wide.shape == (3, 20, 200) and "downscaled to 200x20" in notes[0]
    for bad, message in ((None, "upload an image"), ({"path": None, "url": None}, "upload an image"),
                         ({"url": "data:image/png;base64,@@@", "path": None}, "not an image|could not be decoded")):
        with pytest.raises(AnomsynthError, match=message):
            prepare_input(bad)


def test_scores_against_hand_counts():
    anomaly = np.array([[0.9, 0.8, 0.1], [0.2, 0.7, 0.0]], np.float32)
    truth = np.array([[1, 1, 0], [0, 0, 0]], bool)
    s = scores(anomaly, truth, 0.5)  # flagged: 0.9, 0.8, 0.7 -> tp 2, precision 2/3, recall 1
    assert s["precision"] == pytest.approx(2 / 3) and s["recall"] == 1.0 and s["f1"] == pytest.approx(0.8)
    assert s["ap"] == pytest.approx(1.0)  # both positives rank first
    assert scores(anomaly, truth, 0.85)["f1"] == pytest.approx(2 * 1 * 0.5 / 1.5)
    assert scores(anomaly, None, 0.5) is None and scores(anomaly, np.zeros_like(truth), 0.5) is None
    assert shared_scale([anomaly, 2 * anomaly]) == (0.0, pytest.approx(1.8))


def test_result_zip_holds_maps_settings_and_command(tiny_model_dir, tmp_path):
    values = settings(steps=3, embedding="none")
    config = detector_config(values)
    detection = Detector(config, denoiser=ModelPool(tiny_model_dir).preload()).detect(torch.rand(3, 20, 24), seed=0)
    truth = np.zeros((20, 24), bool)
    truth[5:10, 5:10] = True
    result = result_from_detection(detection, "reverse 1e4", values, command_line(config), truth,
                                   library_settings(config))
    with zipfile.ZipFile(result_zip(result, tmp_path / "r.zip")) as archive:
        names = set(archive.namelist())
        assert {"input.png", "edited.png", "edited_composite.png", "anomaly_map.png", "anomaly.npy", "settings.json",
                "command.txt", "ground_truth.png", "uncertainty.npy", "uncertainty.png"} <= names
        spread = np.load(io.BytesIO(archive.read("uncertainty.npy")))  # the default 6 samples' std
        np.testing.assert_allclose(spread, detection.sample_maps.std(0), atol=1e-6)
        assert spread.shape == (20, 24) and float(spread.max()) > 0
        # one unit everywhere: settings.json holds the values command.txt passes
        saved = json.loads(archive.read("settings.json"))["settings"]
        command = shlex.split(archive.read("command.txt").decode())
        assert saved["strength"] == float(command[command.index("--strength") + 1]) == 3000.0
        assert values["strength"] == pytest.approx(3.4771)  # the slider's log10, never written
        assert saved["t_start"] == int(command[command.index("--t-start") + 1])
        assert saved["samples"] == int(command[command.index("--samples") + 1]) == 6
        composite = np.asarray(Image.open(io.BytesIO(archive.read("edited_composite.png"))))
        np.testing.assert_array_equal(composite, result.shown_edit)  # the page shows the composite
        expected = to_uint8(detection.composite)
        assert composite.shape == (20, 24, 3) and np.abs(composite.astype(int) - expected).max() <= 1
        anomaly = np.load(io.BytesIO(archive.read("anomaly.npy")))
        np.testing.assert_allclose(anomaly, detection.anomaly, atol=1e-6)
        assert json.loads(archive.read("settings.json"))["settings"]["steps"] == 3
        assert archive.read("command.txt").decode().startswith("python -m anomsynth detect")


def test_the_pages_preset_values_are_the_librarys():
    from anomsynth.diffusion.edit_config import EDIT_PRESETS
    from anomsynth.ui.controls import preset_values

    assert preset_values("default") == (6, 0)  # 0 on the page: the sampler's default steps
    assert preset_values("quality") == (EDIT_PRESETS["quality"]["samples"], 0)
    with pytest.raises(AnomsynthError, match="unknown preset"):
        preset_values("fast")


def test_the_colourbar_says_when_its_scale_is_shared():
    """The anomaly colourbar's caption: one result names its score; compared results say they share it."""
    maskclip, rgb = (SimpleNamespace(settings={"features": f}) for f in ("maskclip", "rgb"))
    assert bar_label([maskclip]) == "anomaly score: 1 − cosine similarity of the features"
    assert bar_label([maskclip, maskclip]) == ("anomaly score: 1 − cosine similarity of the features,"
                                               " shared by the compared results")
    assert bar_label([maskclip, rgb]) == "anomaly score, shared by the compared results"


@pytest.mark.parametrize("scene", [SCENES[0], SCENES[1]], ids=lambda s: s.name)
def test_example_masks_are_regenerated_from_their_scenes(scene):
    shipped = np.asarray(Image.open(ROOT / "assets" / "examples" / f"{scene.name}.png").convert("RGB"))
    image, mask, twin = render_example(scene)
    assert np.abs(image.astype(int) - shipped).max() <= 2  # the same scene, the same seed
    shipped_twin = np.asarray(Image.open(ROOT / "assets" / "examples" / f"{scene.name}_twin.png").convert("RGB"))
    assert np.abs(twin.astype(int) - shipped_twin).max() <= 2
    assert (np.abs(shipped_twin.astype(int) - shipped).max(2) > 5)[mask].mean() > 0.5  # the anomaly is gone
    stored = np.asarray(Image.open(ROOT / "assets" / "examples" / f"{scene.name}_mask.png"))
    assert stored.dtype == np.uint8 and set(np.unique(stored)) <= {0, 255}
    assert ((stored == 255) != mask).mean() < 1e-3 and mask.any()


def test_examples_load_with_masks_aps_and_keys():
    examples = load_examples(ROOT / "assets" / "examples")
    assert len(examples) == 6 and all(e.mask.shape == (256, 320) and e.ap is not None for e in examples)
    assert any("FAILURE" in e.caption for e in examples)
    image = np.asarray(Image.open(examples[0].image_path).convert("RGB"))
    from anomsynth.viz import to_uint8

    assert image_key(to_uint8(prepare_input(str(examples[0].image_path))[0])) == image_key(image)


def test_teaching_overlays_every_mode_against_the_exact_target():
    from anomsynth.ui.teaching import MODES, toy_comparison

    fig, text, report = toy_comparison(lam=2.0, samples=600, steps=50)
    assert "exact target" in text and all(f"| {m} |" in text for m in MODES)
    assert abs(report["ideal"]["mean"] - report["target_mean"]) < 4 * report["ideal"]["se"] + 0.01
    assert abs(report["none"]["mean"] - report["target_mean"]) > 0.2  # unguided: the prior, not the target
    left, right = fig.axes[:2]
    assert len(right.lines) == len(MODES)
    with pytest.raises(AnomsynthError, match="samples"):
        toy_comparison(samples=1)


def test_conversions_are_announced(tmp_path):
    """Grayscale, palette, transparent RGBA (onto white), 16-bit: each gets a note; RGB none."""
    gray = np.tile(np.arange(40, dtype=np.uint8), (30, 1))
    cases = {"gray.png": Image.fromarray(gray, "L"),
             "palette.png": Image.fromarray(np.dstack([gray] * 3)).convert("P", palette=Image.ADAPTIVE),
             "deep.png": Image.fromarray(gray.astype(np.uint16) * 257),
             "rgb.png": Image.fromarray(np.dstack([gray] * 3))}
    rgba = np.dstack([np.dstack([gray] * 3), np.full_like(gray, 255)])
    rgba[:, :10, 3] = 0
    cases["alpha.png"] = Image.fromarray(rgba, "RGBA")
    opaque = rgba.copy()
    opaque[..., 3] = 255
    cases["opaque.png"] = Image.fromarray(opaque, "RGBA")
    notes = {}
    for name, picture in cases.items():
        picture.save(tmp_path / name)
        image, notes[name] = prepare_input({"path": str(tmp_path / name), "orig_name": name})
        assert image.shape == (3, 30, 40)
    assert notes["rgb.png"] == [] and notes["opaque.png"] == []
    assert notes["gray.png"] == ["gray.png is grayscale; its gray is used for R, G and B"]
    assert "palette image" in notes["palette.png"][0]
    assert "16-bit grayscale" in notes["deep.png"][0]
    assert notes["alpha.png"] == ["alpha.png has transparent pixels; composited onto white (what the model sees there)"]
    assert prepare_input(str(tmp_path / "alpha.png"))[0][:, 0, 0].tolist() == [1.0, 1.0, 1.0]  # white
    assert conversion_notes(np.zeros((4, 4, 3), np.uint8), "x") == []


def test_messages_never_show_server_paths():
    assert hide_paths("no such model folder: /srv/app/models/secret") == "no such model folder: …/secret"
    assert hide_paths("/tmp/gradio/0a1b/photo.png is not an image file") == "…/photo.png is not an image file"
    assert hide_paths("steps must be at least 0, got -1; t/T = 3/4") == "steps must be at least 0, got -1; t/T = 3/4"
    assert "/srv" not in page_message(AnomsynthError("/srv/app/assets/calibration.json is damaged (x)"))


def test_teaching_labels_diverged_runs_and_refuses_bad_values():
    from anomsynth.ui.teaching import G_BOUND, toy_comparison

    fig, text, report = toy_comparison(lam=15.0, samples=300, steps=50)
    for mode in ("forward", "mismatched"):  # their means reach -1e8 and beyond: diverged, said so, with the step
        step, t = report[mode]["diverged"]
        assert 1 <= step <= 50 and 0 < t <= 1000
        assert f"| {mode} | **diverged** at step {step} (t = {t})" in text
    assert "diverged" not in report["ideal"] and abs(report["ideal"]["mean"] - report["target_mean"]) < 0.05
    labels = [line.get_label() for line in fig.axes[0].lines]
    assert any(label.startswith("forward: diverged at step") for label in labels)
    assert max(max(line.get_ydata(), default=0) for line in fig.axes[1].lines) <= G_BOUND  # the |g| plot stays readable
    _, _, report = toy_comparison(lam=2.0, samples=300, steps=50)  # reverse-approx ends near -3: outside the plot
    assert report["reverse-approx"]["outside"] > 0.9 and report["reverse-approx"]["mean"] < -2
    labels = [line.get_label() for line in toy_comparison(lam=2.0, samples=300, steps=50)[0].axes[0].lines]
    assert any(label.startswith("reverse-approx (100% outside the plot") for label in labels)
    for kwargs, message in (({"prior_std": 0.0}, "std must be positive"), ({"lam": float("nan")}, "finite"),
                            ({"steps": 0}, "steps must be between"), ({"sampler": "euler"}, "ddim or ddpm")):
        with pytest.raises(AnomsynthError, match=message):
            toy_comparison(**kwargs)
