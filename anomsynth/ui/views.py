"""Events that redraw from the session's last run without computing anew: the main map and its
colourbar, the threshold (mask, AP / F1, comparison), pins, the step scrubber."""

from __future__ import annotations

import math

import gradio as gr

from anomsynth.analysis.operating_point import DEFAULT_FPR
from anomsynth.analysis.score import flag_threshold
from anomsynth.ui.panels import (
    Result,
    colourbar,
    comparison_figure,
    map_picture,
    marked,
    mask_picture,
    scores_text,
    shared_scale,
)
from anomsynth.ui.session import MAX_PINNED, Session, session

SCORE_NAMES = {
    "fused": "calibrated distance (0 = as expected of ID content)",
    "lab": "CIELAB colour difference", "rgbdiff": "RGB difference", "texture": "texture distance", "ssim": "1 − SSIM",
}


def default_threshold(maps, point=None) -> float:
    """Where the threshold slider starts: the score above which 1 % of the ID calibration pixels
    lie (``point``, the calibration's :class:`~anomsynth.analysis.operating_point.OperatingPoint`);
    without one the flag threshold (:func:`~anomsynth.analysis.score.flag_threshold`) of the maps'
    shared colour scale, rounded for the slider."""
    if point is not None:
        return point.threshold_at(DEFAULT_FPR)
    return round(flag_threshold(shared_scale(maps)[1]), 4)


def score_name(features: str | None) -> str:
    """What the anomaly score of a feature space is, for colourbars (deep features: cosine)."""
    if features is None:
        return "score"
    return SCORE_NAMES.get(features, "1 − cosine similarity of the features")


def bar_label(shown: list[Result]) -> str:
    features = {r.settings.get("features") for r in shown}
    label = f"anomaly score: {score_name(features.pop())}" if len(features) == 1 else "anomaly score"
    return label + (", shared by the compared results" if len(shown) > 1 else "")


def first_map(s: Session, result: Result) -> dict:
    """Only the map and its colourbar (little to encode: the click-to-map time); the rest follows."""
    scale = shared_scale([r.anomaly for r in s.shown()])
    return {"results": gr.update(visible=True), "anomaly": marked(map_picture(result.anomaly, scale), result),
            "anomaly_bar": colourbar(scale, bar_label(s.shown())),
            "status": "anomaly map ready; drawing the other panels …"}


def map_outputs(s: Session, result: Result) -> dict:
    """The main panels of ``result``: its map on the scale shared with the compared results."""
    shown = s.shown()
    scale = shared_scale([r.anomaly for r in shown])
    point = result.operating_point
    s.threshold = default_threshold([result.anomaly], point)  # 1 % ID pixel FPR; else half the map's maximum
    low, high = min(scale[0], s.threshold), max(scale[1], s.threshold)  # the start lies on the slider
    return {"results": gr.update(visible=True), "input": result.input, "edited": result.shown_edit,
            "anomaly": marked(map_picture(result.anomaly, scale), result),
            "anomaly_bar": colourbar(scale, bar_label(shown)),
            "threshold": gr.update(minimum=math.floor(low * 1e4) / 1e4, maximum=math.ceil(high * 1e4) / 1e4,
                                   value=s.threshold, step=max(1e-4, round((scale[1] - scale[0]) / 200, 4)),
                                   info=slider_info(point, result.settings.get("features"), result.id_rate_caveat)),
            **threshold_outputs(s.threshold, s)}


def slider_info(point, features: str | None = None, caveat: str = "") -> str:
    """The slider's scale in words: the score, where the slider starts, and what the rate beside
    the mask means (``point``: the calibration's operating point, or None; ``caveat``: the
    settings of the run the point was not measured with)."""
    scale = f"anomaly score ({score_name(features)})"
    if features == "fused":
        scale = ("anomaly score (calibrated distance: 0 = the change expected of in-distribution content, "
                 "1 = one null spread above it)")
    if point is None:
        return (f"{scale}; starts at half the map's maximum: this model's calibration has no in-distribution "
                "false-positive rates")
    return (f"{scale}; starts at {point.threshold_at(DEFAULT_FPR):.3f}, the score {100 * DEFAULT_FPR:g} % of the "
            f"pixels of the {point.id_images} in-distribution calibration images lie above. Under the mask: the "
            "chosen threshold's false-positive rate on those images" + caveat_text(caveat))


def caveat_text(caveat: str) -> str:
    """`` (measured with other settings ...)`` after an ID rate, or "" where there is none."""
    return f" (measured with other settings, a guide only: {caveat})" if caveat else ""


def threshold_outputs(threshold, state) -> dict:
    """The mask at ``threshold``, its AP / F1 where there is ground truth, and the comparison."""
    s = session(state)
    if not s.results:
        return {}
    threshold = float(threshold)
    s.threshold = threshold
    main = s.results[0]
    out = {"mask": marked(mask_picture(main.input, main.anomaly >= threshold, main.ground_truth), main),
           "scores": scores_text(main, threshold) + caveat_text(main.id_rate_caveat)}
    shown = s.shown()
    if len(shown) > 1:
        out["comparison"] = gr.update(value=marked(comparison_figure(shown, threshold), main), visible=True)
    else:
        out["comparison"] = gr.update(value=None, visible=False)
    return out


def pin(state) -> dict:
    """Pin the last run: every mode of a compare."""
    s = session(state)
    if not s.results:
        gr.Warning("run first, then pin the result to compare it with the next run")
        return {}
    new = [r for r in s.results if id(r) not in s.pinned_from]
    if not new:
        gr.Info("this result is pinned already")
        return {}
    s.pinned = (s.pinned + [Result(**{**r.__dict__, "label": r.label + " (pinned)"}) for r in new])[-MAX_PINNED:]
    s.pinned_from.update(id(r) for r in new)
    out = threshold_outputs(s.threshold, s)
    out["pins"] = f"{len(s.pinned)} pinned: " + ", ".join(r.label for r in s.pinned)
    return out


def clear_pins(state) -> dict:
    s = session(state)
    s.pinned, s.pinned_from = [], set()
    out = threshold_outputs(s.threshold, s)
    out["pins"] = "nothing pinned"
    return out


def scrub_outputs(k, state) -> dict:
    """Step ``k`` (1-based) of the last run: x_t, mu0(x_t) and |g| (on one scale for all steps)."""
    s = session(state)
    frames = s.frames
    if frames is None or not len(frames):
        return {}
    k = int(min(max(int(k), 1), len(frames))) - 1
    return {"x_t": frames.x_t[k], "mu0": frames.mu0[k], "grad": frames.grad_picture(k),
            "scrub_caption": f"step {k + 1}/{len(frames)}: t = {frames.t[k]}, mean |g| = {frames.grad_norm[k]:.3g} "
                             f"(|g|: per-pixel norm, log colour scale shared by all steps)"}
