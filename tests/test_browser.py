"""A real browser (Debian's headless Chromium via Playwright) drives the app at 1440x1000.

The tests run in order on one page: an example with its mask and AP, the threshold slider, the
Inpaint and perfect-edit buttons (the perfect edit within a second), the step scrubber, the zip
download, the uncertainty panel, the Rerun viewer's layout, a comparison of two modes on one
colour scale, a conversion note, an error that keeps the previous result, the teaching tab
(a diverged run labelled, a bad value answered in one line) and, last, that no request left
127.0.0.1. Screenshots land in ``test-artifacts/``. Skipped when Playwright or Chromium is missing
(``apt-get install chromium``).
"""

import io
import json
import os
import time
import zipfile
from urllib.parse import urlparse

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("playwright.sync_api")
pytest.importorskip("gradio")

from browser_support import ARTIFACTS, BROWSER_MARKS, open_page  # noqa: E402

from anomsynth.data.classes import ood_mask  # noqa: E402
from anomsynth.world import render_scene  # noqa: E402

PANELS = ["panel-input", "panel-edited", "panel-tsne", "panel-anomaly", "panel-mask"]

pytestmark = BROWSER_MARKS
REQUESTS: list[str] = []  # every URL the page asked for


@pytest.fixture(scope="module")
def page(tiny_model_dir, tmp_path_factory):
    import app

    examples = tmp_path_factory.mktemp("examples")
    meta = {}
    for seed in (11, 37):
        scene = render_scene(seed, (48, 60), n_anomalies=2)
        Image.fromarray(scene.image).save(examples / f"world-{seed}.png")
        Image.fromarray(ood_mask(scene.label).astype(np.uint8) * 255).save(examples / f"world-{seed}_mask.png")
        Image.fromarray(scene.clean_image).save(examples / f"world-{seed}_twin.png")
        meta[f"world-{seed}"] = {"ap": 0.5, "caption": f"scene {seed}"}
    (examples / "examples.json").write_text(json.dumps(meta))
    demo = app.build_app(model=tiny_model_dir, device="cpu", concurrency=2, examples_dir=examples, stream_every=0.5)
    with open_page(demo, on_request=REQUESTS.append) as page:
        yield page


def _src(page, elem_id: str) -> str | None:
    return page.evaluate("""id => { const img = document.querySelector('#' + id + ' img');
                                    return img && img.complete && img.naturalWidth > 0 ? img.src : null; }""", elem_id)


def _wait_for_panels(page, panels=PANELS, timeout=60_000):
    page.wait_for_function(
        """ids => ids.every(id => { const img = document.querySelector('#' + id + ' img');
                                    return img && img.complete && img.naturalWidth > 0; })""",
        arg=panels, timeout=timeout)


def _wait_done(page, timeout=90_000):
    page.wait_for_function("() => document.querySelector('#status').innerText.includes('done in')", timeout=timeout)


def _set_number(page, elem_id: str, value) -> None:
    box = page.locator(f"#{elem_id} input[type=number]")
    box.fill(str(value))
    box.press("Enter")


def test_example_with_mask_and_ap_next_to_the_upload_runs(page):
    gallery = page.locator("#examples")
    box = gallery.bounding_box()
    assert box is not None and box["y"] + 100 < 1000  # above the fold, next to the upload
    assert "AP 0.50" in gallery.inner_text() and "ground truth" in gallery.inner_text()
    assert page.locator("#stop-button").is_disabled()  # Stop is dimmed while idle
    assert not page.locator("#panel-anomaly").is_visible()  # empty panels are hidden before the first run
    gallery.locator("button.thumbnail-item").first.click()
    _wait_done(page)
    _wait_for_panels(page)
    assert "AP " in page.inner_text("#scores") and "F1 " in page.inner_text("#scores")
    assert page.locator("#stop-button").is_disabled()
    assert _src(page, "anomaly-bar") is not None  # the colourbar
    page.screenshot(path=str(ARTIFACTS / "app-result.png"), full_page=False)


def test_threshold_slider_updates_mask_and_f1(page):
    # a run re-ranges the slider to its map's values; that update may land after 'done in' shows
    page.wait_for_function("""() => { const r = document.querySelector('#threshold input[type=range]');
                                      return r && (r.min !== '0' || r.max !== '1'); }""")
    before_scores, before_mask = page.inner_text("#scores"), _src(page, "panel-mask")
    lowest = page.locator("#threshold input[type=range]").get_attribute("min")  # the map's lowest value
    _set_number(page, "threshold", lowest)
    page.wait_for_function("() => document.querySelector('#scores').innerText.includes('100.0% flagged')",
                           timeout=30_000)
    assert page.inner_text("#scores") != before_scores
    page.wait_for_function("s => { const i = document.querySelector('#panel-mask img'); return i && i.src !== s; }",
                           arg=before_mask)


def test_inpaint_button_fills_the_flagged_pixels(page):
    page.click("#inpaint-button")  # the threshold is at the map's lowest value now: every pixel flagged
    page.wait_for_function("() => document.querySelector('#inpaint-status').innerText.includes('re-synthesised')",
                           timeout=60_000)
    assert "100.0% of the pixels" in page.inner_text("#inpaint-status")
    _wait_for_panels(page, ["panel-inpainted"])


def test_perfect_edit_button_shows_the_twin_and_its_map(page):
    started = time.perf_counter()
    page.click("#perfect-button")
    page.wait_for_function("() => document.querySelector('#perfect-status').innerText.includes('given the twin')",
                           timeout=60_000)
    _wait_for_panels(page, ["panel-perfect"])
    seconds = time.perf_counter() - started
    served = float(page.inner_text("#perfect-status").split("(ready ")[1].split(" s")[0])
    assert served <= 1.0, f"the server took {served:.2f} s"
    # click to picture: 1 s on an idle machine; on a shared one the bound grows with the load
    load = max(1.0, os.getloadavg()[0] / (os.cpu_count() or 1))
    assert seconds <= 1.0 * load, f"the perfect edit took {seconds:.2f} s, click to picture (load x{load:.1f})"
    print(f"perfect edit: {seconds:.2f} s click to picture, {served:.2f} s in the server, load x{load:.1f}")
    assert "given the model's edit" in page.inner_text("#perfect-status")
    _wait_for_panels(page, ["panel-perfect"])
    page.locator("#panel-perfect").scroll_into_view_if_needed()
    page.screenshot(path=str(ARTIFACTS / "app-perfect-edit.png"), full_page=False)


def test_step_scrubber_shows_earlier_steps(page):
    before = _src(page, "live-xt")
    _set_number(page, "scrub", 1)
    page.wait_for_selector("text=step 1/8: t = 600")  # the default: 8 steps (each of 6 samples)
    page.wait_for_function("s => { const i = document.querySelector('#live-xt img'); return i && i.src !== s; }",
                           arg=before)
    assert _src(page, "live-xt") != before
    _wait_for_panels(page, ["live-grad"])


def test_download_all_zip_holds_images_maps_settings_and_command(page):
    link = page.wait_for_selector("#download a[href]")
    response = page.request.get(link.get_attribute("href"))
    assert response.ok
    with zipfile.ZipFile(io.BytesIO(response.body())) as archive:
        names = set(archive.namelist())
        assert {"input.png", "edited.png", "anomaly_map.png", "anomaly.npy", "settings.json", "command.txt",
                "ground_truth.png", "steps_x_t.npy"} <= names
        anomaly = np.load(io.BytesIO(archive.read("anomaly.npy")))
        assert anomaly.shape == (48, 60) and anomaly.dtype == np.float32
        assert json.loads(archive.read("settings.json"))["settings"]["guidance"] == "reverse"
        assert archive.read("command.txt").decode().startswith("python -m anomsynth detect world-11.png")


def test_uncertainty_panel_has_its_own_scale(page):
    panel = page.locator("#panel-uncertainty")
    assert panel.is_visible()  # the default 6 samples: their maps' standard deviation
    _wait_for_panels(page, ["panel-uncertainty", "uncertainty-bar"])
    assert _src(page, "uncertainty-bar") != _src(page, "anomaly-bar")
    panel.scroll_into_view_if_needed()
    page.screenshot(path=str(ARTIFACTS / "app-uncertainty.png"), full_page=False)


def test_rerun_viewer_opens_on_sample_0(page):
    """With "Rerun recording" on, the embedded viewer shows sample 0's input, x_t, mu0 and edit
    as pictures (not a wall of title bars) without maximising a pane."""
    page.locator("#record label").click()
    before = page.inner_text("#status")
    page.click("#run-button")
    page.wait_for_function("s => { const t = document.querySelector('#status').innerText;"
                           " return t.includes('done in') && t !== s; }", arg=before, timeout=120_000)
    viewer = page.locator("#rerun-viewer")
    viewer.wait_for(state="visible", timeout=300_000)  # the viewer's 70 MB of JavaScript and wasm load first
    page.wait_for_function("""() => { const c = document.querySelector('#rerun-viewer canvas');
                                      return c && c.width > 300 && c.height > 200; }""", timeout=180_000)
    page.evaluate("() => document.querySelector('#rerun-viewer').scrollIntoView()")
    time.sleep(6)  # the wasm viewer decodes the recording and lays out its views
    # the canvas redraws all the time (an element screenshot never sees it "stable"): the page, clipped to it
    box = page.wait_for_function("""() => { const e = document.querySelector('#rerun-viewer canvas');
        if (!e) return null; e.scrollIntoView(); const r = e.getBoundingClientRect();
        return r.height > 200 ? {x: r.x, y: r.y, width: r.width, height: r.height} : null; }""",
                                 timeout=120_000).json_value()
    shot = page.screenshot(path=str(ARTIFACTS / "app-rerun.png"), clip=box)
    picture = np.asarray(Image.open(io.BytesIO(shot)).convert("RGB")).astype(np.int16)
    h, w = picture.shape[:2]
    row = picture[int(0.08 * h):int(0.45 * h)]  # the first row of views: sample 0's four images
    quarters = [row[:, k * w // 4:(k + 1) * w // 4] for k in range(4)]
    colourful = [float((np.abs(q - q.mean((0, 1))).sum(2) > 40).mean()) for q in quarters]
    assert min(colourful) > 0.05, colourful  # each quarter holds a picture, not an empty dark pane
    page.locator("#record label").click()  # recording off again


def test_grayscale_upload_is_announced(page, tmp_path):
    gray = tmp_path / "gray.png"
    Image.fromarray(np.tile(np.linspace(0, 255, 60).astype(np.uint8), (48, 1)), "L").save(gray)
    page.locator("#input-image button[aria-label='Clear']").first.click() if page.locator(
        "#input-image button[aria-label='Clear']").count() else None
    page.set_input_files("#input-image input[type=file]", str(gray))
    page.wait_for_function("() => document.querySelector('#status').innerText.includes('grayscale')")
    assert "its gray is used for R, G and B" in page.inner_text("#status")


def test_two_modes_compared_on_one_colour_scale(page):
    page.locator("#compare-modes label", has_text="forward").click()
    page.click("#run-button")
    page.wait_for_function("() => document.querySelector('#status').innerText.includes('reverse 3e3, forward 3e3')",
                           timeout=120_000)
    # the figure is visible before its PNG has loaded: wait for a decoded image, not for the element
    page.wait_for_function("() => { const img = document.querySelector('#comparison img');"
                           " return img && img.complete && img.naturalWidth > 0; }", timeout=60_000)
    width = page.evaluate("() => document.querySelector('#comparison img').naturalWidth")
    assert width > 400  # two columns and a colourbar
    page.locator("#comparison").scroll_into_view_if_needed()
    page.screenshot(path=str(ARTIFACTS / "app-compare.png"), full_page=False)
    page.locator("#compare-modes label", has_text="forward").click()  # back to one mode


def test_the_quality_preset_sets_the_samples_and_steps(page):
    from anomsynth.diffusion.edit_config import EDIT_PRESETS

    samples = page.locator("#samples input[type=number]")
    page.locator("#preset label", has_text="quality").click()
    page.wait_for_function("n => document.querySelector('#samples input[type=number]').value === n",
                           arg=str(EDIT_PRESETS["quality"]["samples"]))
    assert page.locator("#steps input[type=number]").input_value() == "0"  # the default steps
    page.locator("#preset label", has_text="default").click()
    page.wait_for_function("() => document.querySelector('#samples input[type=number]').value === '6'")
    assert samples.input_value() == "6"


def test_error_keeps_the_previous_result(page, tmp_path):
    before = _src(page, "panel-anomaly")
    assert before is not None
    bad = tmp_path / "bad.png"
    bad.write_text("not an image at all")
    page.locator("#input-image button[aria-label='Clear']").first.click() if page.locator(
        "#input-image button[aria-label='Clear']").count() else None
    page.set_input_files("#input-image input[type=file]", str(bad))
    toast = page.wait_for_selector("text=bad.png is not an image file PIL can read", timeout=30_000)
    assert toast.is_visible()  # at upload, before any run
    page.click("#run-button")
    page.wait_for_function("() => document.querySelector('#status').innerText.includes('previous run')")
    assert _src(page, "panel-anomaly") == before and page.locator("#panel-anomaly").is_visible()
    page.screenshot(path=str(ARTIFACTS / "app-bad-file.png"), full_page=False)


def test_teaching_tab_updates_on_a_change(page):
    page.get_by_role("tab", name="Teaching: 1-D Gaussian").click()
    page.wait_for_selector("#toy-table table", timeout=60_000)
    before = page.inner_text("#toy-table")
    assert "exact target" in before and "reverse-approx" in before
    _set_number(page, "toy-lam", 10)
    # the exact target mean for λ = 10 (it was 0.235 for λ = 2)
    page.wait_for_function("() => document.querySelector('#toy-table').innerText.includes('-0.143')", timeout=60_000)
    assert "0.235" not in page.inner_text("#toy-table")
    boxes = [e.bounding_box() for e in page.locator("#toy-plot img, #toy-plot svg, #toy-plot canvas").all()]
    largest = max((b for b in boxes if b), key=lambda b: b["width"] * b["height"])
    assert largest["width"] > 400 and largest["height"] > 150
    page.screenshot(path=str(ARTIFACTS / "app-teaching.png"), full_page=False)


def test_teaching_tab_labels_a_diverged_run_and_answers_bad_values(page):
    _set_number(page, "toy-lam", 15)
    page.wait_for_function("() => document.querySelector('#toy-table').innerText.includes('diverged at step')",
                           timeout=90_000)
    text = page.inner_text("#toy-table")
    assert "forward" in text and "mismatched" in text
    page.screenshot(path=str(ARTIFACTS / "app-teaching-diverged.png"), full_page=False)
    _set_number(page, "toy-std", 0)
    page.wait_for_function("() => document.querySelector('#toy-table').innerText.includes('std must be positive')",
                           timeout=60_000)
    assert not page.locator("#toy-plot").is_visible()  # the message stands in place of the plot
    assert page.inner_text("#toy-table").startswith("⚠")  # one line, not Gradio's bare "Error" badge
    _set_number(page, "toy-std", 0.3)
    page.wait_for_selector("#toy-plot", state="visible", timeout=90_000)


def test_no_request_left_the_machine(page):
    """Every request went to the app's own server; the Rerun viewer's update check
    (api.github.com) is refused by the page's Content-Security-Policy before it is sent."""
    assert any("/gradio_api/" in url for url in REQUESTS)
    hosts = {urlparse(url).hostname for url in REQUESTS if urlparse(url).scheme in ("http", "https", "ws", "wss")}
    assert REQUESTS and hosts <= {"127.0.0.1"}, sorted(hosts)
