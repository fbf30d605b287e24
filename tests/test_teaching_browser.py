"""A real browser (headless Chromium via Playwright, as tests/test_browser.py) drives the 2-D
teaching tab on the app's page: the first draw, λ raised until forward matching diverges, a
preset, the step scrubber, the Rerun recording, y placed by a click and a bad mixture answered in
one line.
Screenshots land in ``test-artifacts/``."""

import json

import pytest

pytest.importorskip("playwright.sync_api")
pytest.importorskip("gradio")

from browser_support import ARTIFACTS, BROWSER_MARKS, open_page  # noqa: E402

from anomsynth.diffusion.toy2d import PRESETS  # noqa: E402

pytestmark = BROWSER_MARKS


@pytest.fixture(scope="module")
def page(tiny_model_dir):
    import app

    demo = app.build_app(model=tiny_model_dir, device="cpu", concurrency=2, examples_dir=None, preload=False)
    with open_page(demo, timeout_ms=60_000, ready=None) as page:
        page.get_by_role("tab", name="Teaching: 2-D mixture").click()
        yield page


def _set_number(page, elem_id: str, value) -> None:
    box = page.locator(f"#{elem_id} input[type=number]")
    box.fill(str(value))
    box.press("Enter")


def _table(page) -> str:
    return page.inner_text("#toy2d-table")


def _image_src(page, elem_id: str):
    return page.evaluate("""id => { const img = document.querySelector('#' + id + ' img');
                                    return img && img.complete && img.naturalWidth > 0 ? img.src : null; }""", elem_id)


def _wait_for(page, text: str, timeout=90_000) -> None:
    page.wait_for_function("t => document.querySelector('#toy2d-table').innerText.includes(t)", arg=text,
                           timeout=timeout)


def test_the_tab_draws_every_mode_against_the_exact_target(page):
    page.wait_for_selector("#toy2d-table table", timeout=90_000)
    text = _table(page)
    assert "exact target" in text and "0.29 / 0.71" in text  # the exact target's component weights
    for mode in ("ideal", "reverse", "reverse-approx", "forward", "mismatched", "none"):
        assert f"\n{mode}\t" in text, mode  # a row of its own (cells are tab-separated)
    assert "an exact sample of this size" in text
    page.wait_for_function("() => { const img = document.querySelector('#toy2d-paths img');"
                           " return img && img.naturalWidth > 0; }", timeout=90_000)
    assert _image_src(page, "toy2d-plot") is not None
    assert "five experiments" in page.inner_text("#toy2d-lesson")
    page.screenshot(path=str(ARTIFACTS / "app-teaching2d.png"), full_page=True)


def test_the_step_scrubber_redraws_the_paths(page):
    before = _image_src(page, "toy2d-paths")
    _set_number(page, "toy2d-step", 3)
    page.wait_for_function("s => { const img = document.querySelector('#toy2d-paths img');"
                           " return img && img.naturalWidth > 0 && img.src !== s; }", arg=before, timeout=60_000)
    assert before is not None and _image_src(page, "toy2d-paths") not in (None, before)


def test_raising_lam_labels_forward_matching_diverged(page):
    _set_number(page, "toy2d-lam", 15)
    _wait_for(page, "diverged at step")
    rows = [line for line in _table(page).splitlines() if "diverged" in line]
    assert any(line.startswith("forward") for line in rows)
    assert not any(line.startswith("ideal") for line in rows)
    page.screenshot(path=str(ARTIFACTS / "app-teaching2d-diverged.png"), full_page=False)


def test_a_preset_sets_the_mixture_and_the_target(page):
    page.locator("#toy2d-preset input").click()
    page.get_by_role("option", name="three modes, elongated").click()
    page.wait_for_function("() => document.querySelector('#toy2d-mixture textarea').value.includes('0.35')")
    _wait_for(page, "mass on components 1…3")
    assert json.loads(page.locator("#toy2d-mixture textarea").input_value()) == PRESETS["three modes, elongated"][0]
    assert "mass on components 1…3" in _table(page)


def test_the_rerun_recording_is_offered_for_download(page):
    page.locator("#toy2d-record input[type=checkbox]").check()
    page.wait_for_selector("#toy2d-rrd a", timeout=90_000)
    assert ".rrd" in page.inner_text("#toy2d-rrd")


def _number(page, elem_id: str) -> float:
    return float(page.locator(f"#{elem_id} input[type=number]").input_value())


def test_a_click_on_a_panel_places_y_there(page):
    """Where a click lands in the picture's pixels is where the panels are (their layout is fixed:
    equal-aspect squares in fixed margins); the click moves y into that panel's box."""
    from anomsynth.ui.teaching2d import clickable_picture, data_point, mixture_comparison

    components, y, lam, _ = PRESETS["two modes, y between"]
    picture, panels = clickable_picture(mixture_comparison(json.dumps(components), *y, lam, steps=10,
                                                           samples=200, paths=10)[0])
    left, top, right, bottom = panels[0]["pixels"]
    natural = (left + 0.8 * (right - left), top + 0.2 * (bottom - top))  # the first panel's upper right
    before = (_number(page, "toy2d-y1"), _number(page, "toy2d-y2"))
    image = page.locator("#toy2d-plot img")
    shown = image.bounding_box()
    scale = shown["width"] / picture.shape[1]
    assert abs(shown["height"] - picture.shape[0] * scale) < 2  # shown whole, not cropped
    image.click(position={"x": natural[0] * scale, "y": natural[1] * scale})
    page.wait_for_function("b => { const v = document.querySelector('#toy2d-y1 input[type=number]').value;"
                           " return v !== '' && Number(v) !== b; }", arg=before[0], timeout=30_000)
    placed = (_number(page, "toy2d-y1"), _number(page, "toy2d-y2"))
    mixture = page.locator("#toy2d-mixture textarea").input_value()
    shown_panels = clickable_picture(mixture_comparison(mixture, *before, _number(page, "toy2d-lam"), steps=10,
                                                        samples=200, paths=10)[0])[1]  # the figure clicked on
    expected = data_point(shown_panels, *natural)
    x0, x1, _, _ = shown_panels[0]["limits"]
    pixel = (x1 - x0) / (right - left)  # one picture pixel in data units
    assert abs(placed[0] - expected[0]) < 3 * pixel + 0.01 and abs(placed[1] - expected[1]) < 3 * pixel + 0.01
    _wait_for(page, "exact target")


def test_a_bad_mixture_gets_one_line_in_place_of_the_figure(page):
    box = page.locator("#toy2d-mixture textarea")
    box.fill('[{"weight": 1, "mean": [0, 0], "cov": [[1, 2], [2, 1]]}]')
    box.press("Tab")  # a textbox's change fires on blur
    _wait_for(page, "positive definite")
    assert _table(page).startswith("⚠")
    assert not page.locator("#toy2d-plot").is_visible()
