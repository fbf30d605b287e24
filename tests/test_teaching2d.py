"""The 2-D teaching tab without a browser: its handlers, figures, table and recording."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("gradio")

from anomsynth.diffusion.toy2d import MODES, PRESETS  # noqa: E402
from anomsynth.ui.teaching2d import mixture_comparison, trajectory_figure  # noqa: E402
from anomsynth.ui.teaching_tab import preset_values, toy2d_outputs, toy2d_paths  # noqa: E402


def test_every_mode_is_drawn_over_the_target_with_its_distance():
    components, y, lam, _ = PRESETS["two modes, y between"]
    fig, text, state = mixture_comparison(json.dumps(components), *y, lam, steps=20, samples=300, paths=40)
    titles = [ax.get_title() for ax in fig.axes]
    for mode in MODES:
        assert any(t.startswith(f"{mode}: d = ") for t in titles), titles
        assert f"| {mode} | (" in text
    assert "where each mode puts its samples" in titles
    assert "an exact sample of this size" in text and "**0.29 / 0.71**" in text
    run = state["result"].runs["ideal"]
    assert run.x_t.shape == (21, 40, 2) and run.mu0.shape == (20, 40, 2)  # x_T ... x_0 and mu0 per step
    first = trajectory_figure(state, 0)
    last = trajectory_figure(state, 20)
    assert first.axes[0].get_title() == "ideal: step 1/20, t = 1000"
    assert last.axes[0].get_title() == "ideal: the result x_0"


def test_the_handler_records_answers_bad_values_and_follows_presets(tmp_path):
    mixture, y1, y2, lam, note = preset_values("y off the data")
    assert json.loads(mixture) == PRESETS["y off the data"][0] and (y1, y2, lam) == (0.0, 1.5, 2.0)
    plot, text, state, scrub, paths, rrd = toy2d_outputs(mixture, y1, y2, lam, "ddim", 10, 200, True, 30, None)
    assert plot["visible"] and "exact target" in text and scrub["maximum"] == 10 and scrub["value"] == 10
    assert rrd["visible"] and rrd["value"].endswith(".rrd")
    assert toy2d_paths(state, 5)["visible"]
    plot, text, *_, rrd = toy2d_outputs("[1, 2]", 0, 0, 2, "ddim", 10, 200, False, 5, state)
    assert not plot["visible"] and text.startswith("⚠") and "weight, mean and cov" in text and "\n" not in text
    assert not rrd["visible"]
    _, text, *_ = toy2d_outputs(mixture, None, 0, 2, "ddim", 10, 200, False, 5, None)
    assert text == "⚠ every control needs a value"
    three_d = [{"weight": 1, "mean": [0, 0, 0], "cov": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}]
    _, text, *_ = toy2d_outputs(json.dumps(three_d), 0, 0, 2, "ddim", 10, 200, False, 5, None)
    assert "2-D mixtures" in text


def test_a_click_on_a_panel_maps_to_its_data_coordinates():
    """The picture's mode panels (not the mass chart) map pixels to data: the pixel the mapping
    gives for the input y is the green star drawn there, and back; outside a panel, nothing."""
    import numpy as np

    from anomsynth.ui.teaching2d import clickable_picture, data_point

    components, y, lam, _ = PRESETS["two modes, y between"]
    fig, _, _ = mixture_comparison(json.dumps(components), *y, lam, steps=10, samples=200, paths=10)
    picture, panels = clickable_picture(fig)
    assert picture.dtype == np.uint8 and picture.shape == (round(6.2 * 72), round(12.5 * 72), 3)
    assert len(panels) == len(MODES)
    for panel in panels:
        left, top, right, bottom = panel["pixels"]
        x0, x1, y0, y1 = panel["limits"]
        px = left + (y[0] - x0) / (x1 - x0) * (right - left)
        py = bottom - (y[1] - y0) / (y1 - y0) * (bottom - top)
        assert np.allclose(data_point(panels, px, py), y, atol=1e-9)
        r, g, b = picture[round(py), round(px)].astype(int)
        assert g > 120 and r < 90 and b < 90, (r, g, b)  # the star's green (#2ca02c)
    assert data_point(panels, 2, 2) is None  # the figure's corner: no panel
    mass_left = max(p["pixels"][2] for p in panels) + 60
    assert data_point(panels, mass_left, picture.shape[0] / 2) is None  # the mass chart


def test_the_click_handler_places_y_and_ignores_clicks_outside(tmp_path):
    import gradio as gr

    from anomsynth.ui.teaching_tab import place_input

    components, y, lam, _ = PRESETS["two modes, y between"]
    plot, _, state, *_ = toy2d_outputs(json.dumps(components), *y, lam, "ddim", 10, 200, False, 5, None)
    left, top, right, bottom = state["panels"][0]["pixels"]
    x0, x1, y0, y1 = state["panels"][0]["limits"]
    centre = gr.SelectData(None, {"index": [(left + right) / 2, (top + bottom) / 2], "value": None})
    assert place_input(state, centre) == (round((x0 + x1) / 2, 2), round((y0 + y1) / 2, 2))
    corner = gr.SelectData(None, {"index": [1, 1], "value": None})
    assert place_input(state, corner) == (gr.update(), gr.update())
    assert plot["value"].ndim == 3  # the picture the page shows and the click refers to
