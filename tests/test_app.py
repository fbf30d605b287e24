"""The Gradio app through its API (gradio_client), against the library's own results.

The /detect endpoint takes ``app.INPUT_NAMES`` in order and returns ``app.API_OUTPUT_NAMES``;
arguments are built by name here, so a reordering of the page cannot silently shift them.
"""

import threading
import zipfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

gr = pytest.importorskip("gradio")
pytest.importorskip("gradio_client")
from gradio_client import Client, handle_file  # noqa: E402

from anomsynth.imageio import load_image  # noqa: E402
from anomsynth.pipeline import Detector  # noqa: E402
from anomsynth.recording import read_blueprint, read_recording  # noqa: E402
from anomsynth.ui.controls import default_values, detector_config, settings  # noqa: E402
from anomsynth.ui.model_pool import model_defaults  # noqa: E402
from anomsynth.ui.server import serving  # noqa: E402
from anomsynth.world import render_scene  # noqa: E402


def arguments(image, **overrides):
    import app

    values = dict(default_values(), steps=4, embedding="pca", compare=[], record=False, **model_defaults())
    values.update(overrides)
    values["image"] = handle_file(str(image))
    assert set(values) == set(app.INPUT_NAMES), set(values) ^ set(app.INPUT_NAMES)
    return [values[name] for name in app.INPUT_NAMES]


def call(client, image, **overrides):
    import app

    out = client.predict(*arguments(image, **overrides), api_name="/detect")
    return dict(zip(app.API_OUTPUT_NAMES, out))


def anomaly_of(out) -> np.ndarray:
    with zipfile.ZipFile(out["download"]) as archive:
        with archive.open("anomaly.npy") as f:
            return np.load(f)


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


def reference(model_dir, image, seed, **overrides):
    config = detector_config(settings(seed=seed, steps=4, embedding="none", **overrides), device="cpu")
    config.model = str(model_dir)
    return Detector(config).detect(load_image(image), seed=seed)


@pytest.mark.slow
def test_api_matches_the_library(server, scene_png, tiny_model_dir):
    url, _ = server
    out = call(Client(url, verbose=False), scene_png, seed=3, record=True, embedding="tsne", samples=2)
    anomaly = anomaly_of(out)
    expected = reference(tiny_model_dir, scene_png, 3, samples=2)  # the mean map of seeds 3 and 4
    assert anomaly.shape == (48, 60) and anomaly.dtype == np.float32
    np.testing.assert_allclose(anomaly, expected.anomaly, atol=1e-5)
    assert float(anomaly.std()) > 0
    for key in ("input", "edited", "tsne", "anomaly", "anomaly_bar", "mask", "rgb", "segment_view", "x_t", "mu0",
                "grad"):
        assert Path(out[key]).is_file(), key
    assert Image.open(out["tsne"]).size == (2 * 60 + 6, 48)  # input | gap | edited
    assert "done" in out["status"] and "4 DDIM steps" in out["status"]
    assert "python -m anomsynth detect scene.png" in out["command"] and "--seed 3" in out["command"]
    assert out["threshold"]["maximum"] == pytest.approx(float(anomaly.max()), abs=1.01e-4)
    assert out["threshold"]["minimum"] <= min(0.0, float(anomaly.min()))  # calibrated scores may be negative
    assert out["scrub"]["maximum"] == 4 and out["scrub"]["visible"]
    info = read_recording(out["rrd"])
    assert info["entities"]["/sample_0/x_t"] == info["entities"]["/sample_1/x_t"] == 4  # every step of both samples
    assert info["entities"]["/maps/anomaly"] == 1
    # the page's blueprint: sample 0's four images first, the other sample in a tab, at the last step
    blueprint = read_blueprint(out["rrd"])
    assert blueprint["timeline"] == "step" and blueprint["play_state"] == "Following"
    views = blueprint["views"]
    assert {views["input"], views["x_t (sample 0)"], views["mu0(x_t) (sample 0)"], views["edited (sample 0)"]} == {
        "/input", "/sample_0/x_t", "/sample_0/mu0", "/edited"}
    assert views["x_t (sample 1)"] == "/sample_1/x_t" and len(views) <= 4 + 2 + 4 + 3
    # the uncertainty panel: the two samples' standard deviation, on its own scale
    assert Path(out["uncertainty"]).is_file() and Path(out["uncertainty_bar"]).is_file()
    with zipfile.ZipFile(out["download"]) as archive:
        spread = np.load(archive.open("uncertainty.npy"))
    np.testing.assert_allclose(spread, expected.uncertainty, atol=1e-5)


@pytest.mark.slow
def test_compared_modes_run_with_the_same_seed_on_one_scale(server, scene_png, tiny_model_dir):
    url, _ = server
    client = Client(url, verbose=False)
    out = call(client, scene_png, seed=3, compare=["forward", "reverse"])  # reverse is the main mode: once
    comparison = out["comparison"]["value"] if isinstance(out["comparison"], dict) else out["comparison"]
    assert Path(comparison).is_file()
    assert "reverse 3e3, forward 3e3" in out["status"]
    main = anomaly_of(out)
    np.testing.assert_allclose(main, reference(tiny_model_dir, scene_png, 3).anomaly, atol=1e-5)
    # the shared scale spans both maps: its maximum is the larger of the two maxima
    forward = reference(tiny_model_dir, scene_png, 3, guidance="forward").anomaly
    assert out["threshold"]["maximum"] == pytest.approx(max(main.max(), forward.max()), abs=1.01e-4)


@pytest.mark.slow
def test_other_settings_change_the_result(server, scene_png, tiny_model_dir):
    url, _ = server
    client = Client(url, verbose=False)
    a = anomaly_of(call(client, scene_png, seed=3))
    b = anomaly_of(call(client, scene_png, seed=4))
    c = anomaly_of(call(client, scene_png, seed=3, guidance="none", features="rgb", segments=False))
    assert not np.allclose(a, b) and not np.allclose(a, c)
    # the "folder" model source loads the same tiny model by path: the same result as the built-in
    d = anomaly_of(call(client, scene_png, seed=3, source="diffusers folder", model_path=str(tiny_model_dir)))
    np.testing.assert_allclose(a, d, atol=1e-6)


@pytest.mark.slow
def test_inpaint_fills_the_flagged_pixels_and_keeps_the_rest(server, scene_png):
    from scipy.ndimage import binary_dilation

    url, _ = server
    client = Client(url, verbose=False)
    image, status = client.predict(api_name="/inpaint")  # nothing run yet in this session
    assert not isinstance(image, str) and status.startswith("⚠ run first")  # no picture, a message
    out = call(client, scene_png, seed=3)
    assert out["inpainted"] is None and out["inpaint_status"] == ""
    image, status = client.predict(api_name="/inpaint")
    filled = np.asarray(Image.open(image)).astype(int)
    source = np.asarray(Image.open(out["input"])).astype(int)
    assert filled.shape == source.shape == (48, 60, 3)
    anomaly = anomaly_of(out)
    flagged = anomaly >= out["threshold"]["value"]
    assert 0 < flagged.mean() < 0.9 and f"{100 * flagged.mean():.1f}% of the pixels" in status
    far = ~binary_dilation(flagged, np.ones((3, 3)), iterations=9)  # a model pixel is 3 input pixels: grown + soft edge
    assert far.sum() > 100 and np.abs(filled - source)[far].max() <= 1  # the input itself there
    assert np.abs(filled - source)[flagged].mean() > 5  # the flagged pixels were re-synthesised


@pytest.mark.slow
def test_perfect_edit_compares_an_example_with_its_clean_twin(server, scene_png, tiny_model_dir):
    """The button analyses the example's shipped clean twin with the last run's settings; the AP
    it reports is the library's for (input, twin); a non-example gets a message, not a picture."""
    from sklearn.metrics import average_precision_score

    url, _ = server
    client = Client(url, verbose=False)
    picture, status = client.predict(api_name="/perfect_edit")
    assert not isinstance(picture, str) and status.startswith("⚠ run first")
    call(client, scene_png, seed=3)
    picture, status = client.predict(api_name="/perfect_edit")
    assert not isinstance(picture, str) and status.startswith("⚠ only the bundled examples")
    example = Path(__file__).resolve().parents[1] / "assets" / "examples" / "world-037-meadow.png"
    out = call(client, example, seed=0)
    assert out["perfect"] is None and out["perfect_status"] == ""  # a new run clears the comparison
    picture, status = client.predict(api_name="/perfect_edit")
    shown = np.asarray(Image.open(picture))
    assert shown.shape == (256, 3 * 320 + 2 * 6, 3)
    twin = load_image(example.with_name("world-037-meadow_twin.png"))
    shipped_twin = np.asarray(Image.open(example.with_name("world-037-meadow_twin.png")))
    assert np.abs(shown[:, :320].astype(int) - shipped_twin).max() <= 1
    config = detector_config(dict(default_values(), steps=4), model=str(tiny_model_dir), device="cpu")
    ideal = Detector(config).analyzer(load_image(example), twin, embedding="none")
    mask = np.asarray(Image.open(example.with_name("world-037-meadow_mask.png"))) > 127
    assert f"AP **{average_precision_score(mask.ravel(), ideal.anomaly.ravel()):.2f}** given the twin" in status
    assert f"{average_precision_score(mask.ravel(), anomaly_of(out).ravel()):.2f} given the model's edit" in status


def _expect_message(client, image, match, **overrides):
    out = call(client, image, **overrides)
    assert out["status"].startswith("⚠") and match in out["status"], out["status"]
    assert "--" not in out["status"]  # written for the page, not the command line


@pytest.mark.slow
def test_bad_inputs_get_page_messages_and_the_app_keeps_serving(server, scene_png, tmp_path):
    url, _ = server
    client = Client(url, verbose=False)
    text = tmp_path / "notes.png"
    text.write_text("this is a text file, renamed")
    _expect_message(client, text, "notes.png is not an image file")
    tiny = tmp_path / "one.png"
    Image.new("RGB", (1, 1), (10, 200, 30)).save(tiny)
    _expect_message(client, tiny, "1x1; each side must be at least 8 px")
    _expect_message(client, scene_png, "steps must be at least 1 (or None), got -1", steps=-1)
    _expect_message(client, scene_png, "t_start must be between 1 and T = 1000", t_start=5000)
    _expect_message(client, scene_png, "no such model folder", source="diffusers folder",
                    model_path=str(tmp_path / "x"))
    _expect_message(client, scene_png, "ends in .pt", source="denoising-diffusion-pytorch checkpoint",
                    model_path=str(text))
    _expect_message(client, scene_png, "the dinov2 feature space needs network weights", features="dinov2")

    # RGBA: alpha composited onto white, not dropped
    rgba = np.zeros((40, 50, 4), np.uint8)
    rgba[..., 0] = 200
    rgba[:, 25:, 3] = 255  # left half transparent
    Image.fromarray(rgba, "RGBA").save(tmp_path / "rgba.png")
    out = call(client, tmp_path / "rgba.png")
    shown = np.asarray(Image.open(out["input"]).convert("RGB"))
    assert shown.shape == (40, 50, 3)
    assert tuple(shown[5, 5]) == (255, 255, 255) and tuple(shown[5, 45]) == (200, 0, 0)

    # 6000x4000: downscaled (long side 512) with a note, not refused, not a crash
    big = Image.linear_gradient("L").resize((6000, 4000)).convert("RGB")
    big.save(tmp_path / "big.png", optimize=False, compress_level=1)
    out = call(client, tmp_path / "big.png", steps=2)
    assert Image.open(out["anomaly"]).size == (512, 341)
    assert "6000x4000; downscaled to 512x341" in out["status"]
    assert anomaly_of(call(client, scene_png, steps=2)).shape == (48, 60)  # and the server still answers


@pytest.mark.slow
def test_four_simultaneous_clients_get_their_own_results(server, scene_png, tiny_model_dir):
    url, demo = server
    seeds = {0: 10, 1: 11, 2: 12, 3: 13}
    results, errors = {}, []

    def work(k):
        try:
            results[k] = call(Client(url, verbose=False), scene_png, seed=seeds[k], record=True)
        except Exception as error:  # pragma: no cover - reported below
            errors.append(error)

    loads = demo.pool.loads
    threads = [threading.Thread(target=work, args=(k,)) for k in seeds]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    ids = set()
    for k, out in results.items():
        np.testing.assert_allclose(anomaly_of(out), reference(tiny_model_dir, scene_png, seeds[k]).anomaly, atol=1e-5)
        info = read_recording(out["rrd"])
        assert info["entities"]["/sample_0/x_t"] == 4  # the default 6 samples, each step
        ids.add(info["recording_id"])
    assert len(ids) == 4
    assert demo.pool.loads == loads  # no new load: replicas of the loaded model serve concurrent requests


@pytest.mark.slow
def test_model_paths_are_refused_on_a_space(tiny_model_dir, scene_png, monkeypatch):
    """With SPACE_ID set (a Hugging Face Space) a visitor cannot make the server open a path,
    unless the operator turns paths on; the refusal is one line and names no server path."""
    import app

    monkeypatch.delenv("ANOMSYNTH_ALLOW_MODEL_PATHS", raising=False)
    monkeypatch.setenv("SPACE_ID", "someone/anomsynth")
    demo = app.build_app(model=tiny_model_dir, device="cpu", stream_every=0.0, examples_dir=None)
    assert demo.pool.allow_paths is False
    monkeypatch.delenv("SPACE_ID")  # decided at build time; Gradio's launch on a "Space" wants a share link
    with serving(demo) as url:
        client = Client(url, verbose=False)
        out = call(client, scene_png, source="diffusers folder", model_path=str(tiny_model_dir))
        assert out["status"].startswith("⚠") and "model paths are disabled" in out["status"]
        assert "\n" not in out["status"].split(" — ")[0] and str(tiny_model_dir) not in out["status"]
        assert anomaly_of(call(client, scene_png)).shape == (48, 60)  # the built-in model still serves
    monkeypatch.setenv("SPACE_ID", "someone/anomsynth")
    monkeypatch.setenv("ANOMSYNTH_ALLOW_MODEL_PATHS", "1")  # the operator's choice
    assert app.build_app(model=tiny_model_dir, device="cpu", examples_dir=None, preload=False).pool.allow_paths
    monkeypatch.delenv("SPACE_ID")
    monkeypatch.delenv("ANOMSYNTH_ALLOW_MODEL_PATHS")
    monkeypatch.setenv("GRADIO_SERVER_NAME", "0.0.0.0")  # listening beyond localhost: public too
    assert not app.build_app(model=tiny_model_dir, device="cpu", examples_dir=None, preload=False).pool.allow_paths
    monkeypatch.setenv("GRADIO_SERVER_NAME", "127.0.0.1")
    assert app.build_app(model=tiny_model_dir, device="cpu", examples_dir=None, preload=False).pool.allow_paths


@pytest.mark.slow
def test_perfect_edits_and_zips_from_several_clients_arrive_whole(server):
    """Several clients run the same example and at once fetch its perfect edit (the same picture
    for all) and their zips: every response is as long as its Content-Length says (Gradio once
    rewrote a shared cached picture while sending it)."""
    import urllib.request

    url, demo = server
    example = Path(__file__).resolve().parents[1] / "assets" / "examples" / "world-023-meadow.png"
    clients = [Client(url, verbose=False, download_files=False) for _ in range(4)]
    outs = [call(c, example, seed=0, steps=2, samples=1, embedding="none") for c in clients]
    errors, lengths = [], []

    def fetch(link):
        try:
            with urllib.request.urlopen(link, timeout=120) as response:
                body = response.read()
                declared = int(response.headers["Content-Length"])
        except Exception as error:  # a response cut short: IncompleteRead, a reset connection
            errors.append(f"{link}: {error!r}")
            return
        lengths.append(len(body))
        if declared != len(body):
            errors.append(f"{link}: {len(body)} of {declared} bytes")

    def work(client, out):
        try:
            for _ in range(3):
                picture, status = client.predict(api_name="/perfect_edit")
                assert "given the twin" in status, status
                links = [picture["url"], out["download"]["url"], out["anomaly_bar"]["url"]]
                threads = [threading.Thread(target=fetch, args=(link,)) for link in links for _ in range(2)]
                for t in threads:
                    t.start()
                for t in threads:
                    t.join(60)
        except Exception as error:  # pragma: no cover - reported below
            errors.append(repr(error))

    threads = [threading.Thread(target=work, args=(c, o)) for c, o in zip(clients, outs)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    assert not errors, errors[:3]
    assert len(lengths) == 4 * 3 * 6 and min(lengths) > 0


def test_model_paths_can_be_switched_off_by_environment(tiny_model_dir, scene_png, monkeypatch):
    import app

    monkeypatch.setenv("ANOMSYNTH_ALLOW_MODEL_PATHS", "0")
    demo = app.build_app(model=tiny_model_dir, device="cpu", stream_every=0.0, examples_dir=None)
    assert demo.pool.allow_paths is False
    with serving(demo) as url:
        client = Client(url, verbose=False)
        _expect_message(client, scene_png, "model paths are disabled", source="diffusers folder",
                        model_path=str(tiny_model_dir))
        assert anomaly_of(call(client, scene_png)).shape == (48, 60)  # the built-in model still serves


def test_teaching_endpoint(server):
    url, _ = server
    plot, table = Client(url, verbose=False).predict(4.0, 0.5, 0.3, -0.5, "ddim", 30, 300, api_name="/toy")
    assert "exact target" in table and "| reverse |" in table and "| ideal |" in table
    assert plot is not None


@pytest.mark.slow
def test_out_of_domain_input_gets_a_notice_above_the_maps(tiny_model_dir, scene_png, tmp_path):
    """With a domain.json beside the model that no input passes (threshold -1), the page puts the
    banner above the maps, and the zip holds domain.json and map PNGs with the mark burned in."""
    import io
    import json
    import shutil

    import app
    from anomsynth.domain import DomainCalibration

    model = shutil.copytree(tiny_model_dir, tmp_path / "model")
    timesteps = (49, 99, 199, 399)  # log-odds 0 (no weights) above the threshold -1: nothing passes
    DomainCalibration(timesteps, np.zeros(4), np.ones(4), threshold=-1.0, patch=4, model="tiny",
                      image_size=(16, 20)).save(model / "domain.json")
    demo = app.build_app(model=model, device="cpu", stream_every=0.0, examples_dir=None)
    with serving(demo) as url:
        out = call(Client(url, verbose=False), scene_png, samples=1)
    notice = out["domain_notice"]
    text = notice["value"] if isinstance(notice, dict) else notice
    assert "Outside the model's world" in text and "its anomaly map means nothing here" in text
    assert "Try one of the examples" in text and "(#domain-help)" in text
    with zipfile.ZipFile(out["download"]) as archive:
        report = json.loads(archive.read("domain.json"))
        pictures = {name: np.asarray(Image.open(io.BytesIO(archive.read(f"{name}.png"))).convert("RGB"))
                    for name in ("anomaly_map", "anomaly_overlay", "rgb_difference", "input")}
    assert report["in_domain"] is False and report["threshold"] == -1.0 and report["score"] == 0.0
    for name in ("anomaly_map", "anomaly_overlay", "rgb_difference"):
        assert (pictures[name][1] == [214, 39, 40]).all(-1).mean() > 0.5, name  # marked
    assert (pictures["input"][1] == [214, 39, 40]).all(-1).mean() < 0.5  # the input itself is not
