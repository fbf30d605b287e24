"""What the page keeps per browser session (``gr.State``): the last run's results and frames, the pins."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

from anomsynth.ui.model_pool import ModelChoice
from anomsynth.ui.panels import Result
from anomsynth.ui.streaming import Frames

MAX_PINNED = 6  # more than the guidance modes, so a compare of all of them pins whole


@dataclass
class Session:
    """Per-browser-session state: the last run's results and frames, the pins."""

    stop: threading.Event | None = None
    results: list[Result] = field(default_factory=list)  # the last run: one per guidance mode
    frames: Frames | None = None  # every step of the last run's first mode
    pinned: list[Result] = field(default_factory=list)
    pinned_from: set[int] = field(default_factory=set)  # ids of the results that were pinned
    threshold: float = 0.0
    model: ModelChoice | None = None  # the model of the last run (the Inpaint button uses it)
    run_dir: Path | None = None  # the last run's files (the zip, the recording)

    def shown(self) -> list[Result]:
        """What the comparison shows: the pins, then this run's results not pinned already."""
        return self.pinned + [r for r in self.results if id(r) not in self.pinned_from]


def session(state) -> Session:
    return state if isinstance(state, Session) else Session()
