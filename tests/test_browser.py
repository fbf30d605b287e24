"""A real browser (Debian's headless Chromium via Playwright) drives the app.

Screenshots land in ``test-artifacts/`` (CI keeps them). Skipped when Playwright or Chromium is
missing (``pip install playwright``; ``apt-get install -y chromium``).
"""

import os
import shutil
from pathlib import Path

import pytest
from PIL import Image

sync_api = pytest.importorskip("playwright.sync_api")
pytest.importorskip("gradio")

from anomsynth.ui.server import serving  # noqa: E402
from anomsynth.world import render_scene  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = os.environ.get("CHROMIUM", shutil.which("chromium") or "/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
PANELS = ["panel-input", "panel-edited", "panel-tsne", "panel-anomaly"]

pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no Chromium at {CHROMIUM}")


@pytest.fixture(scope="module")
def page(tiny_model_dir, tmp_path_factory):
    import app

    examples = tmp_path_factory.mktemp("examples")
    for seed in (11, 37):
        Image.fromarray(render_scene(seed, (48, 60), n_anomalies=1).image).save(examples / f"world-{seed}.png")
    demo = app.build_app(model=tiny_model_dir, device="cpu", concurrency=2, examples_dir=examples,
                         stream_every=0.0)
    ARTIFACTS.mkdir(exist_ok=True)
    with serving(demo) as url, sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        page = browser.new_page(viewport={"width": 1400, "height": 1500})
        page.set_default_timeout(30_000)
        page.goto(url)
        page.wait_for_selector("#run-button")
        yield page
        browser.close()


def _filled(page, elem_id: str) -> bool:
    return page.evaluate(
        """id => { const img = document.querySelector('#' + id + ' img');
                   return !!img && img.complete && img.naturalWidth > 0; }""", elem_id)


def _wait_for_panels(page, panels=PANELS, timeout=60_000):
    page.wait_for_function(
        """ids => ids.every(id => { const img = document.querySelector('#' + id + ' img');
                                    return img && img.complete && img.naturalWidth > 0; })""",
        arg=panels, timeout=timeout)


def test_upload_run_and_see_the_four_panels(page, tmp_path):
    image = tmp_path / "scene.png"
    Image.fromarray(render_scene(85, (64, 80), n_anomalies=2).image).save(image)
    page.set_input_files("#input-image input[type=file]", str(image))
    page.wait_for_selector("#input-image img")
    page.click("#record input[type=checkbox]")  # Rerun on
    page.click("#run-button")
    _wait_for_panels(page, PANELS + ["live-xt", "live-mu0", "panel-overlay", "panel-rgb", "panel-segments"])
    page.wait_for_function("() => document.querySelector('#status').innerText.includes('done')")
    status = page.inner_text("#status")
    assert "DDIM steps" in status and "anomaly score range" in status
    sizes = [page.evaluate(f"document.querySelector('#{p} img').naturalWidth") for p in PANELS]
    assert sizes[0] == sizes[1] == sizes[3] == 80 and sizes[2] == 2 * 80 + 6
    page.wait_for_selector("#rrd-file a, #rrd-file .file-preview", timeout=20_000)
    assert "steps\n.rrd" in page.inner_text("#rrd-file")
    page.wait_for_selector("#rerun-viewer canvas", state="visible", timeout=30_000)  # the embedded viewer
    page.screenshot(path=str(ARTIFACTS / "app-result.png"), full_page=True)


def test_bad_file_shows_a_message_and_the_app_keeps_working(page, tmp_path):
    bad = tmp_path / "bad.png"
    bad.write_text("not an image at all")
    page.click("#input-image button[aria-label='Clear']") if page.query_selector(
        "#input-image button[aria-label='Clear']") else None
    page.set_input_files("#input-image input[type=file]", str(bad))
    page.click("#run-button")
    toast = page.wait_for_selector("text=bad.png is not an image file PIL can read", timeout=30_000)
    assert toast.is_visible()
    page.screenshot(path=str(ARTIFACTS / "app-bad-file.png"), full_page=True)


def test_clicking_an_example_runs_it(page):
    page.evaluate("() => { for (const id of ['panel-anomaly']) { const i = document.querySelector('#' + id + ' img');"
                  " if (i) i.remove(); } }")
    page.locator(".gallery-item, button.gallery-item, tr.tr-body").first.click()
    page.wait_for_function("() => document.querySelector('#status').innerText.includes('done')", timeout=60_000)
    _wait_for_panels(page)
    assert _filled(page, "panel-anomaly")
    page.screenshot(path=str(ARTIFACTS / "app-example.png"), full_page=True)


def test_teaching_tab_draws_the_plot(page):
    page.get_by_role("tab", name="Teaching: 1-D Gaussian").click()
    page.click("#toy-button")
    page.wait_for_selector("#toy-plot img, #toy-plot svg, #toy-plot canvas", timeout=60_000)
    page.wait_for_selector("text=standard errors", timeout=60_000)
    page.screenshot(path=str(ARTIFACTS / "app-teaching.png"), full_page=True)
    boxes = [e.bounding_box() for e in page.locator("#toy-plot img, #toy-plot svg, #toy-plot canvas").all()]
    largest = max((b for b in boxes if b), key=lambda b: b["width"] * b["height"])
    assert largest["width"] > 200 and largest["height"] > 100  # a real plot, not an empty frame or an icon
