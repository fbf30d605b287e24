"""The Run button's handler driven directly (no server): the equivalent command reproduces the
page's map, the summary's time, labels, pins, and the threshold slider at the calibrated
operating point."""

import dataclasses
import io
import json
import re
import shlex
import shutil
import time
import zipfile

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("gradio")

from anomsynth.analysis.fusion import Calibration, NullStats  # noqa: E402
from anomsynth.analysis.operating_point import OperatingPoint  # noqa: E402
from anomsynth.diffusion.edit_config import EditConfig  # noqa: E402
from anomsynth.ui import run_events, views  # noqa: E402
from anomsynth.ui.controls import MAX_SIDE, default_values  # noqa: E402
from anomsynth.ui.model_pool import model_defaults  # noqa: E402
from anomsynth.ui.page import make_server  # noqa: E402
from anomsynth.ui.session import Session  # noqa: E402
from anomsynth.world import render_scene  # noqa: E402


def app_server(model):
    return make_server(model, "cpu", 1, None, True, 0.0, False)


def run_app(server, image, session=None, **overrides) -> tuple[Session, dict]:
    """One click of Run with the page's defaults (2 steps, 1 sample): the session and every
    output the run yielded, the last value of each name."""
    values = dict(default_values(), steps=2, samples=1, embedding="none", compare=[], record=False,
                  **model_defaults())
    values.update(overrides, image=str(image))
    s, out = session or Session(), {}
    for update in run_events.run(server, values, s, lambda *args, **kwargs: None):
        out.update(update)
    assert not str(out["status"]).startswith("⚠"), out["status"]
    return s, out


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "scene.png"
    Image.fromarray(render_scene(11, (40, 50)).image).save(path)
    return path


@pytest.fixture(scope="module")
def calibrated_model(tiny_model_dir, tmp_path_factory):
    """The tiny model with a calibration whose operating point is known: ID scores evenly over
    [0, 2] (1 % of them above 1.98, 75 % above 0.5)."""
    folder = tmp_path_factory.mktemp("calibrated") / "model"
    shutil.copytree(tiny_model_dir, folder)
    spaces = {space: NullStats(0.02, 0.2) for space in ("lab", "texture", "rgbdiff")}
    point = OperatingPoint.from_maps([np.linspace(0.0, 2.0, 100 * 1001).reshape(100, 1001)])  # "images" of 1001x100
    Calibration(spaces, {"images": 1, "edit": dataclasses.asdict(EditConfig())}, None, point).save(
        folder / "calibration.json")  # measured with the default edit
    return folder


def test_the_command_reproduces_an_upload_wider_than_512_pixels(tiny_model_dir, tmp_path):
    """The page downscales a 600-px-wide upload to 512; its command.txt says --max-side 512 and
    the same command writes the same map (float tolerance 1e-5), at the page's size."""
    from anomsynth.cli import main

    wide = tmp_path / "wide scene.png"
    Image.fromarray(render_scene(5, (150, 600)).image).save(wide)
    s, out = run_app(app_server(tiny_model_dir), wide, seed=2)
    page = s.results[0].anomaly
    assert page.shape == (128, 512)  # 600x150 -> 512x128
    with zipfile.ZipFile(out["download"]) as archive:
        command = archive.read("command.txt").decode().strip()
        saved = json.loads(archive.read("settings.json"))["settings"]
        zipped = np.load(io.BytesIO(archive.read("anomaly.npy")))
    np.testing.assert_array_equal(zipped, page)
    words = shlex.split(command)
    assert words[:5] == ["python", "-m", "anomsynth", "detect", "wide scene.png"]
    assert words[words.index("--max-side") + 1] == str(MAX_SIDE) == str(saved["max_side"]) == "512"
    # the server's built-in model is the tiny one: the command names it (an absolute path by its last part)
    assert words[words.index("--model") + 1] == tiny_model_dir.name == saved["model"]
    words[4], words[words.index("-o") + 1] = str(wide), str(tmp_path / "cli")
    words[words.index("--model") + 1] = str(tiny_model_dir)
    assert main(words[3:]) == 0
    cli = np.load(tmp_path / "cli" / "anomaly.npy")
    assert cli.shape == page.shape
    np.testing.assert_allclose(cli, page, rtol=0, atol=1e-5)
    assert float(page.std()) > 0
    record = json.loads((tmp_path / "cli" / "detect.json").read_text())
    assert record["max_side"] == 512 and record["edit"]["seed"] == 2


def test_a_compare_is_timed_click_to_done_labelled_and_pinned_whole(tiny_model_dir, scene):
    server = app_server(tiny_model_dir)
    started = time.perf_counter()
    s, out = run_app(server, scene, compare=["forward", "none"])
    wall = time.perf_counter() - started
    labels = [r.label for r in s.results]
    assert labels == ["reverse 3e3", "forward 3e3", "none"]  # without guidance: no strength
    status = out["status"]
    assert "reverse 3e3, forward 3e3, none," in status and "none 3e3" not in status
    done = float(re.search(r"\*\*done\*\* in ([0-9.]+) s", status).group(1))
    assert "(click to done, 3 modes)" in status
    # the time spans every mode's edit and analysis (not the first mode's), and no more than the call
    work = sum(r.timings["edit"] + r.timings["analysis"] for r in s.results)
    assert work <= done + 0.05 and done <= wall + 0.05
    assert done > s.results[0].timings["edit"] + s.results[0].timings["analysis"] + 0.05
    # Pin pins every mode of the compare; a second Pin adds nothing
    pinned = views.pin(s)
    assert [r.label for r in s.pinned] == ["reverse 3e3 (pinned)", "forward 3e3 (pinned)", "none (pinned)"]
    assert pinned["pins"] == "3 pinned: reverse 3e3 (pinned), forward 3e3 (pinned), none (pinned)"
    assert views.pin(s) == {} and len(s.pinned) == 3
    assert [r.label for r in s.shown()] == [r.label for r in s.pinned]  # each shown once
    for pin, result in zip(s.pinned, s.results):
        np.testing.assert_array_equal(pin.anomaly, result.anomaly)
    # the next run is compared with all three
    _, out = run_app(server, scene, session=s, seed=1)
    assert [r.label for r in s.shown()] == [r.label for r in s.pinned] + ["reverse 3e3"]
    assert out["comparison"]["visible"]


def test_the_slider_starts_at_the_calibrated_threshold_and_shows_its_id_rate(calibrated_model, tiny_model_dir,
                                                                             scene):
    s, out = run_app(app_server(calibrated_model), scene)
    slider = out["threshold"]
    assert slider["value"] == pytest.approx(1.98) == s.threshold
    assert slider["minimum"] <= 1.98 <= slider["maximum"]  # on the slider even above the map's scores
    assert "starts at 1.980, the score 1 % of the pixels of the 1 in-distribution calibration images lie above" \
        in slider["info"]
    assert "calibrated distance: 0 = the change expected of in-distribution content" in slider["info"]
    assert "1.0 % of ID pixels above" in out["scores"]
    # measured with the default edit (6 samples of 8 steps); this run's 1 sample of 2 steps is said
    caveat = ("(measured with other settings, a guide only: steps 2 (measured: None), samples 1 (measured: 6), "
              "size 50x40 (measured: 1001x100))")
    assert slider["info"].endswith(caveat) and out["scores"].endswith(caveat)
    # live: any other threshold gets its own rate (75 % of the scores over [0, 2] lie above 0.5)
    moved = views.threshold_outputs(0.5, s)
    assert "75.0 % of ID pixels above" in moved["scores"] and "threshold 0.500" in moved["scores"]
    assert "10.0 % of ID pixels above" in views.threshold_outputs(1.8, s)["scores"]
    # a model without an operating point: the slider starts at half the map's maximum and says why
    s, out = run_app(app_server(tiny_model_dir), scene)
    top = float(s.results[0].anomaly.max())
    assert out["threshold"]["value"] == pytest.approx(top / 2, abs=1e-3)
    assert "no in-distribution false-positive rates" in out["threshold"]["info"]
    assert "no ID false-positive rate" in out["scores"]


def test_the_cli_compare_labels_a_run_without_guidance_without_a_strength(tiny_model_dir, scene, tmp_path, capsys):
    from anomsynth.cli import main
    from anomsynth.explore.compare import mode_label

    assert [mode_label(m, 3000.0) for m in ("reverse", "none", "forward")] == ["reverse 3e3", "none", "forward 3e3"]
    assert main(["compare", str(scene), "-o", str(tmp_path), "--model", str(tiny_model_dir), "--guidance",
                 "reverse,none", "--steps", "2", "--samples", "1", "--device", "cpu"]) == 0
    assert "(reverse 3e3, none) ->" in capsys.readouterr().out
    record = json.loads((tmp_path / "compare.json").read_text())
    assert record["labels"] == {"reverse": "reverse 3e3", "none": "none"}


def test_the_run_takes_the_upload_banners_verdict_instead_of_checking_again(tiny_model_dir, scene, tmp_path):
    """The banner's check at upload is kept by the image's pixels; the run of that image reports
    it (here a report altered after the banner, so a second check would show) and an image the
    banner never saw is checked in the run."""
    from anomsynth.domain import DomainCalibration
    from anomsynth.ui.controls import prepare_input
    from anomsynth.ui.examples import image_key
    from anomsynth.viz import to_uint8

    model = shutil.copytree(tiny_model_dir, tmp_path / "model")
    DomainCalibration((49, 99, 199, 399), np.zeros(4), np.ones(4), threshold=1e6, patch=4, model="tiny",
                      image_size=(16, 20)).save(model / "domain.json")
    server = app_server(model)
    image, _ = prepare_input(str(scene))
    key = image_key(to_uint8(image))
    assert server.domain_banner(image)["visible"] is False  # in the world: no banner
    banner_report = server.known_domain(key)
    assert banner_report is not None and banner_report.in_domain
    server.domain_reports[key] = dataclasses.replace(banner_report, score=123.0)
    s, _ = run_app(server, scene)
    assert s.results[0].domain["score"] == 123.0  # the banner's verdict, not a new one

    other = tmp_path / "other.png"
    Image.fromarray(render_scene(12, (40, 50)).image).save(other)
    s, _ = run_app(server, other)
    assert s.results[0].domain["in_domain"] is True and s.results[0].domain["score"] != 123.0
    assert server.known_domain(image_key(to_uint8(prepare_input(str(other))[0]))) is None


@pytest.mark.slow
def test_freed_memory_goes_back_once_the_server_is_quiet_not_between_runs(tiny_model_dir):
    """The idle trimmer hands memory back after a stretch of work once no run has held a model
    for its quiet time, once per stretch; a run in between puts it off."""
    from anomsynth.ui.memory import IdleTrimmer
    from anomsynth.ui.model_pool import ModelChoice, ModelPool

    pool = ModelPool(tiny_model_dir, "cpu")
    trimmer = IdleTrimmer(pool, quiet_s=3.0)
    try:
        time.sleep(2.5)
        assert trimmer.trims == 0  # nothing ran yet
        with pool.lease(ModelChoice()):
            pass
        time.sleep(0.5)
        assert trimmer.trims == 0  # still within the quiet time
        with pool.lease(ModelChoice()):  # another run: the quiet time starts again
            pass
        time.sleep(1.0)
        assert trimmer.trims == 0
        deadline = time.monotonic() + 15
        while trimmer.trims == 0 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert trimmer.trims == 1
        time.sleep(4.0)
        assert trimmer.trims == 1  # once per stretch of work
    finally:
        trimmer.stop()
