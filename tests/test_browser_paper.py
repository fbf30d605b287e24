"""Paper mode in a real browser (Debian's headless Chromium via Playwright): with stand-in weights of
the real architectures in an ``$ANOMSYNTH_WEIGHTS`` folder (random weights: the authors' Unet,
open_clip ViT-B-16's vision tower, SAM ViT-B, the smallest SAM the inventory accepts; see
``tests/paper_weights.py``) the page offers the paper's configuration, choosing it sets the edit
controls, and a run with it produces an anomaly map. Skipped without Playwright or Chromium.
"""

import os
import time

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("playwright.sync_api")
pytest.importorskip("gradio")

from browser_support import ARTIFACTS, BROWSER_MARKS, open_page  # noqa: E402
from paper_weights import write_paper_weights  # noqa: E402
from test_browser import _set_number, _src  # noqa: E402

from anomsynth.ui.paper_mode import BUILTIN  # noqa: E402
from anomsynth.weights import ENV  # noqa: E402
from anomsynth.world import render_scene  # noqa: E402

pytestmark = BROWSER_MARKS
TIMINGS: dict[str, float] = {}
SERVER: list = []  # the page's Server (anomsynth.ui.page.Server)


@pytest.fixture(scope="session")
def paper_weights_dir(tmp_path_factory):
    """The stand-in files with random weights, made once per session (minutes: ~860 MB)."""
    start = time.perf_counter()
    folder = write_paper_weights(tmp_path_factory.mktemp("paper-weights-random"), fill="random")
    TIMINGS["stand-in files"] = time.perf_counter() - start
    return folder


@pytest.fixture(scope="module")
def page(tiny_model_dir, paper_weights_dir):
    import app

    old = os.environ.get(ENV)
    os.environ[ENV] = str(paper_weights_dir)
    try:
        demo = app.build_app(model=tiny_model_dir, device="cpu", concurrency=1, examples_dir=None, stream_every=2)
    finally:
        if old is None:
            os.environ.pop(ENV)
        else:
            os.environ[ENV] = old
    SERVER.append(demo.server_state)
    with open_page(demo) as page:
        yield page


def test_the_page_offers_the_papers_configuration(page):
    radio = page.locator("#configuration")
    assert radio.is_visible()
    text = radio.inner_text()
    assert BUILTIN in text and "the paper's (authors' RUGD model, reverse matching, MaskCLIP + SAM ViT-B)" in text
    note = page.inner_text("#paper-note")
    assert "reverse-approx" in note and "CPU s" in note
    assert "lacks" not in note


def test_a_run_with_the_papers_configuration_produces_a_map(page, tmp_path):
    page.locator("#configuration label", has_text="the paper's").click()
    page.wait_for_function("() => document.querySelector('#steps input[type=number]').value === '4'")
    assert page.locator("#features input").is_disabled()  # the paper's analysis is fixed
    _set_number(page, "steps", 1)  # the cheapest map (one DDIM step from t = 600): this machine is shared
    scene = render_scene(5, (96, 120), n_anomalies=1)
    path = tmp_path / "scene.png"
    Image.fromarray(scene.image).save(path)
    page.set_input_files("#input-image input[type=file]", str(path))
    time.sleep(1.0)
    start = time.perf_counter()
    page.locator("#run-button").click()
    page.wait_for_function("() => document.querySelector('#status').innerText.includes('done in')", timeout=900_000)
    TIMINGS["run"] = time.perf_counter() - start
    page.wait_for_function("() => { const img = document.querySelector('#panel-anomaly img');"
                           " return img && img.complete && img.naturalWidth > 0; }", timeout=60_000)
    status = page.inner_text("#status")
    assert "features maskclip" in status and "reverse-approx" in status and "1 DDIM steps" in status, status
    command = page.inner_text("#command")
    for part in ("authors-rugd:WEIGHTS/authors-rugd/model-10.pt", "--segments sam", "--sam-kind vit_b",
                 "--features maskclip", "--guidance reverse-approx"):
        assert part in command, command
    assert str(os.path.sep + "tmp") not in command  # no server paths on the page
    assert _src(page, "panel-anomaly") is not None
    page.screenshot(path=str(ARTIFACTS / "app-paper-mode.png"), full_page=False)
    TIMINGS["server, first run"] = float(status.split("done in ")[1].split(" s")[0])

    # a second run reuses MaskCLIP and SAM (loaded once per server)
    _set_number(page, "seed", 1)
    start = time.perf_counter()
    page.locator("#run-button").click()
    page.wait_for_function("() => document.querySelector('#status').innerText.includes('seed 1')", timeout=900_000)
    TIMINGS["second run"] = time.perf_counter() - start
    assert SERVER[0].paper_networks.loads == 1
    print("paper mode timings (s):", {k: round(v, 1) for k, v in TIMINGS.items()})
    assert np.isfinite(TIMINGS["second run"])  # no time limit: the machine is shared; the figures go to docs/app.md
