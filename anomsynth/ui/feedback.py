"""How the page tells the user about a problem: a warning toast and a status line, every other
output left as it was; the upload check (a readable image, in the model's world?) and the Stop button."""

from __future__ import annotations

import logging
import traceback

import gradio as gr

from anomsynth.errors import AnomsynthError
from anomsynth.ui.controls import page_message, prepare_input
from anomsynth.ui.session import session

log = logging.getLogger("anomsynth.app")


def warned(status: str, message: str) -> dict:
    """A problem for the user: a warning and the status line ``status``; every other output stays."""
    gr.Warning(message)
    return {status: f"⚠ {message}"}


def guarded(status: str, what: str, compute) -> dict:
    """``compute()``'s outputs; a user error becomes its page message in the status line
    ``status``, a bug a logged traceback and a one-line note there (the server and page stay)."""
    try:
        return compute()
    except AnomsynthError as error:
        return warned(status, page_message(error))
    except Exception as error:
        log.error("%s failed:\n%s", what, traceback.format_exc())
        gr.Warning(f"internal error ({type(error).__name__})")
        return {status: f"⚠ internal error ({type(error).__name__}); see the server log"}


def stop_run(state) -> None:
    s = session(state)
    if s.stop is not None and not s.stop.is_set():
        s.stop.set()
        gr.Info("stopping after the current step")


DOMAIN_HELP_ANCHOR = "#domain-help"  # the page's "About the model's world" panel (layout.domain_help)


def domain_banner(report, paper=None):
    """The banner above the maps for an input outside the model's world (``report``: a
    :class:`~anomsynth.domain.DomainReport` or its dict; None or in domain: hidden). ``paper``: the
    server's :class:`~anomsynth.ui.paper_mode.PaperMode`, whose switch it names where it is ready."""
    if report is not None and not isinstance(report, dict):
        report = report.to_dict()
    if not report or report.get("in_domain", True):
        return gr.update(value="", visible=False)
    score, threshold, gray = report.get("score"), report.get("threshold"), report.get("gray")
    if isinstance(gray, float) and isinstance(score, float) and score <= threshold:
        why = f"a grayscale image: {100 * gray:.0f} % of its pixels have no colour"
    elif isinstance(score, float):
        why = f"its texture and colours are unlike the world's: score {score:.3g} > threshold {threshold:.3g}"
    else:
        why = "its texture and colours are unlike the world's"
    switch = (" Or set **Configuration** to the paper's (real CLIP, SAM and the authors' RUGD model, on this "
              "server)." if paper is not None and getattr(paper, "ready", False) else "")
    return gr.update(visible=True, value=(
        "### ⚠ Outside the model's world: its anomaly map means nothing here\n"
        "This demo's model knows only a synthetic 64×80 off-road world, and this image is not one of its scenes "
        f"({why}). **Try one of the examples.**{switch} Run still works; every map it draws is marked. "
        f"[What this means]({DOMAIN_HELP_ANCHOR})"))


def upload_outputs(value, banner=None) -> dict:
    """On upload: a file that is not an image gets its message at once; an image gets the domain
    check's banner before Run (``banner(image)``: the server's :func:`domain_banner` update)."""
    if value is None:
        return {"domain_notice": domain_banner(None)}
    try:
        image, notes = prepare_input(value)
    except AnomsynthError as error:
        return {**warned("status", page_message(error)), "domain_notice": domain_banner(None)}
    out = {"status": "  \n".join(["Ready: press **Run**."] + [f"*{n}*" for n in notes])}
    if banner is not None:
        try:
            out["domain_notice"] = banner(image)
        except AnomsynthError as error:  # the check itself failed: say so, keep the page
            log.warning("domain check failed: %s", error)
            out["domain_notice"] = domain_banner(None)
    return out
