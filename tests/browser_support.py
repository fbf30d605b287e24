"""What the browser tests share: Debian's Chromium driven by Playwright, one page per module.

``open_page(demo)`` serves a Gradio app on localhost and yields a page at 1440x1000 that has
loaded it; ``on_request`` (if given) sees every URL the page asks for. Screenshots go to
``ARTIFACTS``; ``BROWSER_MARKS`` mark a module slow and skip it without Chromium.
"""

import os
import shutil
from contextlib import contextmanager
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = os.environ.get("CHROMIUM", shutil.which("chromium") or "/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
BROWSER_MARKS = [pytest.mark.slow,
                 pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no Chromium at {CHROMIUM}")]


@contextmanager
def open_page(demo, timeout_ms: int = 30_000, ready: str | None = "#run-button", on_request=None):
    """A Playwright page on ``demo`` served on localhost; ``ready``: a selector to wait for."""
    from playwright.sync_api import sync_playwright

    from anomsynth.ui.server import serving

    ARTIFACTS.mkdir(exist_ok=True)
    with serving(demo) as url, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1440, "height": 1000})
            if on_request is not None:
                page.on("request", lambda request: on_request(request.url))
            page.set_default_timeout(timeout_ms)
            page.goto(url)
            if ready:
                page.wait_for_selector(ready)
            yield page
        finally:
            browser.close()
