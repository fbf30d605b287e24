"""anomsynth: anomaly detection by diffusion-guided synthesis, as an interactive Gradio app.

``python app.py`` serves it on http://127.0.0.1:7860 (Hugging Face Spaces runs this file too).
Upload an image (or click an example with ground truth); the default model edits it toward its
training distribution with similarity-guided reverse diffusion while x_t and mu0(x_t) stream into
the page, then the analysis shows where the edit changed the image: the anomaly map.

Environment: ``ANOMSYNTH_MODEL`` (what "built-in default" loads; default ``default``),
``ANOMSYNTH_DEVICE`` (auto | cpu | cuda), ``ANOMSYNTH_CONCURRENCY`` (requests run at once;
default 1 on CPU, 2 on a GPU), ``ANOMSYNTH_ALLOW_MODEL_PATHS`` (0 refuses user-given model paths),
``ANOMSYNTH_WEIGHTS`` (a folder with the paper's weights: the page then offers the paper's
configuration, :mod:`anomsynth.ui.paper_mode`),
``GRADIO_SERVER_NAME`` / ``GRADIO_SERVER_PORT``. This file only starts the server: the page is
:mod:`anomsynth.ui.page` (controls named after the library's settings, :mod:`anomsynth.ui.controls`),
and everything computed comes from :class:`anomsynth.pipeline.Detector`.
"""

from __future__ import annotations

import logging
import os

os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("GRADIO_RUN_HISTORY", "False")  # Gradio's "Runs" page cannot show this app's outputs

from anomsynth.ui.page import API_OUTPUT_NAMES, INPUT_NAMES, OUTPUT_NAMES, build_app  # noqa: E402

__all__ = ["API_OUTPUT_NAMES", "INPUT_NAMES", "OUTPUT_NAMES", "build_app", "main"]


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    demo = build_app()
    demo.launch(server_name=os.environ.get("GRADIO_SERVER_NAME", "127.0.0.1"),
                server_port=int(os.environ.get("GRADIO_SERVER_PORT", "7860")), show_error=True,
                **demo.launch_kwargs)


if __name__ == "__main__":
    main()
