"""How the page tells the user about a problem: a warning toast and a status line, every other
output left as it was; the upload check and the Stop button."""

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


def check_upload(value) -> dict:
    """On upload: a file that is not an image gets its message at once."""
    if value is None:
        return {}
    try:
        _, notes = prepare_input(value)
    except AnomsynthError as error:
        return warned("status", page_message(error))
    return {"status": "  \n".join(["Ready: press **Run**."] + [f"*{n}*" for n in notes])}


def stop_run(state) -> None:
    s = session(state)
    if s.stop is not None and not s.stop.is_set():
        s.stop.set()
        gr.Info("stopping after the current step")
