"""The app's request layer without a server: stop, model pool, input checks, teaching plot."""

import base64
import io
import threading

import numpy as np
import pytest
import torch
from PIL import Image

from anomsynth.errors import AnomsynthError
from anomsynth.pipeline import Detector
from anomsynth.ui.service import (Live, ModelChoice, ModelPool, Outcome, RunSettings, detector_config,
                                  parse_ddpm_settings, prepare_input, stream_detection)


def test_stream_yields_live_frames_and_stops_on_request(tiny_model_dir):
    pool = ModelPool(tiny_model_dir)
    config = detector_config(RunSettings(steps=12, embedding="none", segments=False))
    stop = threading.Event()
    image = torch.rand(3, 24, 30)
    items = []
    with pool.lease(ModelChoice()) as denoiser:
        for item in stream_detection(Detector(config, denoiser=denoiser), image, 0, stop, every_s=0.0):
            items.append(item)
            if isinstance(item, Live) and item.step == 3:
                stop.set()
    live = [i for i in items if isinstance(i, Live)]
    outcome = items[-1]
    assert isinstance(outcome, Outcome) and outcome.detection.stopped
    assert live[0].step == 1 and live[0].total == 12 and live[0].x_t.shape == (16 * 4, 20 * 4, 3)
    assert outcome.steps_done < 12 and outcome.detection.anomaly.shape == (24, 30)


def test_stream_raises_the_runs_error(tiny_model_dir):
    config = detector_config(RunSettings(steps=2, features="no-such-features"))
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
    settings = parse_ddpm_settings(8, "1, 2", "pred_v", "sigmoid", 1000, "16x16")
    denoiser = ModelPool().preload(ModelChoice("ddpm-pytorch", str(tmp_path / "model-1.pt"), settings))
    assert tuple(denoiser.image_size) == (16, 16)
    with pytest.raises(AnomsynthError, match="dim_mults"):
        parse_ddpm_settings(8, "1,x", "pred_v", "sigmoid", 1000, "16x16")
    with pytest.raises(AnomsynthError, match="HxW"):
        parse_ddpm_settings(8, "1,2", "pred_v", "sigmoid", 1000, "16 by 16")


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


def test_settings_are_checked():
    for settings, message in ((RunSettings(strength_log10=12), "between -3 and 9"),
                              (RunSettings(steps=2.5), "whole number"), (RunSettings(seed=-1), "at least 0"),
                              (RunSettings(strength_log10="x"), "must be a number")):
        with pytest.raises(AnomsynthError, match=message):
            detector_config(settings)
    config = detector_config(RunSettings(strength_log10=4.5, t_start=0, segments=False))
    assert config.edit.strength == pytest.approx(10 ** 4.5) and config.edit.t_start is None
    assert config.analysis.segments == "none" and config.model == "default"


def test_teaching_plot_separates_the_modes():
    from anomsynth.ui.teaching import toy_figure

    errors = {}
    for mode in ("ideal", "mismatched"):
        fig, text, report = toy_figure(mode, 2.0, 0.0, 0.5, 1.5, samples=1500, steps=None)
        errors[mode] = abs(report["sample_mean"] - report["target_mean"])
        assert len(fig.axes[0].patches) == 60 and "true target" in text
    assert errors["ideal"] < 0.05 < errors["mismatched"]
    with pytest.raises(AnomsynthError, match="samples"):
        toy_figure(samples=1)
