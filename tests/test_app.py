"""The Gradio app through its API (gradio_client), against the library's own results."""

import threading
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

gr = pytest.importorskip("gradio")
client_module = pytest.importorskip("gradio_client")
from gradio_client import Client, handle_file  # noqa: E402

from anomsynth.imageio import load_image  # noqa: E402
from anomsynth.pipeline import Detector  # noqa: E402
from anomsynth.recording import read_recording  # noqa: E402
from anomsynth.ui.server import serving  # noqa: E402
from anomsynth.ui.service import RunSettings, detector_config  # noqa: E402
from anomsynth.world import render_scene  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NAMES = ["status", "x_t", "mu0", "input", "edited", "tsne", "anomaly", "overlay", "rgb_difference", "segments",
         "anomaly_file", "rrd_file", "viewer"]


def arguments(image, steps=4, seed=0, record=False, source="built-in default", path="", **overrides):
    values = dict(strength=4.0, steps=steps, guidance="reverse", sampler="ddim", t_start=0, seed=seed,
                  features="unet", upsample="jbu", segments=True, record=record, eta=0.0, evaluate_at="x_t",
                  embedding="pca", source=source, model_path=path, ddpm_dim=64, ddpm_mults="1,2,4,8",
                  ddpm_objective="pred_v", ddpm_schedule="sigmoid", ddpm_timesteps=1000, ddpm_size="152x240")
    values.update(overrides)
    return [handle_file(str(image))] + list(values.values())


def call(client, *args, **kwargs):
    return dict(zip(NAMES, client.predict(*arguments(*args, **kwargs), api_name="/detect")))


@pytest.fixture(scope="module")
def server(tiny_model_dir):
    import app

    demo = app.build_app(model=tiny_model_dir, device="cpu", concurrency=4, stream_every=0.0)
    with serving(demo) as url:
        yield url, demo


@pytest.fixture(scope="module")
def scene_png(tmp_path_factory):
    path = tmp_path_factory.mktemp("scenes") / "scene.png"
    Image.fromarray(render_scene(11, (48, 60)).image).save(path)
    return path


def reference(model_dir, image, steps, seed, embedding="pca"):
    config = detector_config(RunSettings(steps=steps, seed=seed, embedding=embedding), device="cpu")
    config.model = str(model_dir)
    return Detector(config).detect(load_image(image), seed=seed)


def test_api_matches_the_library(server, scene_png, tiny_model_dir):
    url, _ = server
    out = call(Client(url, verbose=False), scene_png, steps=4, seed=3, record=True, embedding="tsne")
    anomaly = np.load(out["anomaly_file"])
    expected = reference(tiny_model_dir, scene_png, 4, 3, embedding="tsne")
    assert anomaly.shape == (48, 60) and anomaly.dtype == np.float32
    np.testing.assert_allclose(anomaly, expected.anomaly, atol=1e-5)
    assert float(anomaly.std()) > 0
    for key in ("input", "edited", "tsne", "anomaly", "overlay", "rgb_difference", "segments"):
        assert Path(out[key]).is_file(), key
    assert Image.open(out["tsne"]).size == (2 * 60 + 6, 48)  # input | gap | edited
    assert "done" in out["status"] and "4 DDIM steps" in out["status"]
    info = read_recording(out["rrd_file"])
    assert info["entities"]["/x_t"] == 4 and info["entities"]["/maps/anomaly"] == 1


def test_other_settings_change_the_result(server, scene_png, tiny_model_dir):
    url, _ = server
    client = Client(url, verbose=False)
    a = np.load(call(client, scene_png, steps=4, seed=3)["anomaly_file"])
    b = np.load(call(client, scene_png, steps=4, seed=4)["anomaly_file"])
    c = np.load(call(client, scene_png, steps=4, seed=3, guidance="none", features="rgb", segments=False)["anomaly_file"])
    assert not np.allclose(a, b) and not np.allclose(a, c)
    # the "folder" model source loads the same tiny model by path: the same result as the built-in
    d = np.load(call(client, scene_png, steps=4, seed=3, source="diffusers folder", path=str(tiny_model_dir))
                ["anomaly_file"])
    np.testing.assert_allclose(a, d, atol=1e-6)


def _expect_error(client, image, match, **kwargs):
    with pytest.raises(Exception, match=match):
        call(client, image, **kwargs)


def test_bad_inputs_get_clear_messages_and_the_app_keeps_serving(server, scene_png, tmp_path):
    url, _ = server
    client = Client(url, verbose=False)
    text = tmp_path / "notes.png"
    text.write_text("this is a text file, renamed")
    _expect_error(client, text, "notes.png is not an image file")
    tiny = tmp_path / "one.png"
    Image.new("RGB", (1, 1), (10, 200, 30)).save(tiny)
    _expect_error(client, tiny, "1x1; each side must be at least 8 px")
    _expect_error(client, scene_png, "steps must be at least 1", steps=0)
    _expect_error(client, scene_png, "t_start must be between 1 and T = 1000", t_start=5000)
    _expect_error(client, scene_png, "no such model folder", source="diffusers folder", path=str(tmp_path / "nope"))
    _expect_error(client, scene_png, "ends in .pt", source="denoising-diffusion-pytorch checkpoint", path=str(text))
    _expect_error(client, scene_png, "no weights for features 'dinov2' offline", features="dinov2")

    # RGBA: alpha composited onto white, not dropped
    rgba = np.zeros((40, 50, 4), np.uint8)
    rgba[..., 0] = 200
    rgba[:, 25:, 3] = 255  # left half transparent
    Image.fromarray(rgba, "RGBA").save(tmp_path / "rgba.png")
    out = call(client, tmp_path / "rgba.png")
    shown = np.asarray(Image.open(out["input"]).convert("RGB"))
    assert shown.shape == (40, 50, 3)
    assert tuple(shown[5, 5]) == (255, 255, 255) and tuple(shown[5, 45]) == (200, 0, 0)
    assert np.load(out["anomaly_file"]).shape == (40, 50)

    # grayscale JPEG -> three equal channels
    gray = (np.add.outer(np.arange(36), np.arange(44)) * 3).astype(np.uint8)
    Image.fromarray(gray, "L").save(tmp_path / "gray.jpg", quality=95)
    out = call(client, tmp_path / "gray.jpg")
    shown = np.asarray(Image.open(out["input"]).convert("RGB")).astype(int)
    assert shown.shape == (36, 44, 3) and np.abs(shown[..., 0] - shown[..., 2]).max() == 0

    # 6000x4000: downscaled (long side 512) with a note, not refused, not a crash
    big = Image.linear_gradient("L").resize((6000, 4000)).convert("RGB")
    big.save(tmp_path / "big.png", optimize=False, compress_level=1)
    out = call(client, tmp_path / "big.png", steps=2)
    assert Image.open(out["anomaly"]).size == (512, 341)
    assert "6000x4000; downscaled to 512x341" in out["status"]

    # and the server still answers normally
    assert Path(call(client, scene_png, steps=2)["anomaly_file"]).is_file()


def test_four_simultaneous_clients_get_their_own_results(server, scene_png, tiny_model_dir):
    url, demo = server
    steps = {0: 3, 1: 4, 2: 5, 3: 6}  # a different number of steps each: a mixed-up recording shows
    results, errors = {}, []

    def work(k):
        try:
            results[k] = call(Client(url, verbose=False), scene_png, steps=steps[k], seed=10 + k, record=True)
        except Exception as error:  # pragma: no cover - reported below
            errors.append(error)

    loads = demo.pool.loads
    threads = [threading.Thread(target=work, args=(k,)) for k in steps]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    ids = set()
    for k, out in results.items():
        expected = reference(tiny_model_dir, scene_png, steps[k], 10 + k)
        np.testing.assert_allclose(np.load(out["anomaly_file"]), expected.anomaly, atol=1e-5)
        info = read_recording(out["rrd_file"])
        assert info["entities"]["/x_t"] == steps[k] and info["entities"]["/guidance_norm"] == steps[k]
        ids.add(info["recording_id"])
    assert len(ids) == 4
    assert demo.pool.loads == loads  # no new load: replicas of the loaded model serve concurrent requests


def test_teaching_endpoint(server):
    url, _ = server
    plot, table = Client(url, verbose=False).predict("reverse", 4.0, 0.0, 0.5, 1.5, "ddpm", 100, 1000,
                                                    api_name="/toy")
    assert "true target" in table and "standard errors" in table
    assert plot is not None
