"""The domain verdict in a real browser (Debian's headless Chromium via Playwright), with the
built-in model: a photo gets the banner at upload, before Run; an example does not, uploaded or
picked; Run on the photo marks its maps. Skipped when Playwright or Chromium is missing."""

import io
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("playwright.sync_api")
pytest.importorskip("gradio")

from browser_support import ARTIFACTS, BROWSER_MARKS, ROOT, open_page  # noqa: E402

EXAMPLES = ROOT / "assets" / "examples"
BANNER_SHOWN = "() => { const n = document.querySelector('#domain-notice'); return n && n.offsetParent !== null && " \
               "n.innerText.includes('Outside the model'); }"
BANNER_HIDDEN = "() => { const n = document.querySelector('#domain-notice'); return !n || n.offsetParent === null; }"

pytestmark = BROWSER_MARKS


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    import app

    examples = tmp_path_factory.mktemp("examples")
    for name in ("world-011-park", "world-037-meadow"):
        for suffix in ("", "_mask", "_twin"):
            shutil.copy(EXAMPLES / f"{name}{suffix}.png", examples)
    demo = app.build_app(model="default", device="cpu", concurrency=1, examples_dir=examples, stream_every=0.0)
    with open_page(demo, timeout_ms=60_000) as page:
        yield page


def upload(page, path: Path) -> None:
    page.set_input_files("#input-image input[type=file]", str(path))
    page.wait_for_function("() => document.querySelector('#status').innerText.includes('press Run')")


def test_a_photo_gets_the_banner_before_run(page, tmp_path):
    import skimage.data

    photo = tmp_path / "chelsea.jpg"
    Image.fromarray(skimage.data.chelsea()).save(photo, quality=90)
    upload(page, photo)
    page.wait_for_function(BANNER_SHOWN)
    text = page.inner_text("#domain-notice")
    assert "synthetic 64×80 off-road world" in text and "Try one of the examples" in text
    assert page.locator("#domain-notice a[href='#domain-help']").count() == 1  # a link to the help, not a path
    assert not page.locator("#panel-anomaly").is_visible()  # nothing has run
    page.screenshot(path=str(ARTIFACTS / "app-domain-banner.png"), full_page=False)


def test_an_uploaded_example_gets_no_banner(page):
    upload(page, EXAMPLES / "world-037-meadow.png")  # the car in the meadow, a large anomaly
    page.wait_for_function(BANNER_HIDDEN)
    assert not page.locator("#domain-notice").is_visible()
    assert "press Run" in page.inner_text("#status") and "Outside" not in page.inner_text("#status")


def test_a_run_on_a_photo_marks_its_map(page, tmp_path):
    import skimage.data

    photo = tmp_path / "coffee.png"
    Image.fromarray(skimage.data.coffee()[::2, ::2]).save(photo)
    upload(page, photo)
    page.wait_for_function(BANNER_SHOWN)
    page.click("#run-button")
    page.wait_for_function("() => document.querySelector('#status').innerText.includes('done')", timeout=180_000)
    page.wait_for_function("() => { const img = document.querySelector('#panel-anomaly img'); "
                           "return img && img.complete && img.naturalWidth > 0; }")
    assert page.locator("#domain-notice").is_visible()  # still there after the run
    src = page.evaluate("() => document.querySelector('#panel-anomaly img').src")
    picture = np.asarray(Image.open(io.BytesIO(page.request.get(src).body())).convert("RGB"))
    assert (picture[1] == [214, 39, 40]).all(-1).mean() > 0.5  # the mark burned into the map


def test_picking_an_example_hides_the_banner(page):
    assert page.locator("#domain-notice").is_visible()  # the photo's banner, from the test before
    page.locator("#examples button.thumbnail-item").first.click()
    page.wait_for_function(BANNER_HIDDEN)
    assert not page.locator("#domain-notice").is_visible()
