"""Anytime maps: the anomaly map after n of the S reverse steps, for K evenly spaced n.

After n steps the sampler's best guess of the edit is mu0(x_t) (the record of step n, clipped
as the model clips), so the analysis can run on it at any step. The K points are
n_k = round(k S / K), k = 1..K: the last one is n = S, and its map is the final map itself —
computed from the final edited image by the detector's full analysis. (The last step's mu0 is
*not* the final image under guidance: the last DDIM step still adds the guidance correction.)

Intermediate maps are scored by the detector's analyzer on the input the detection prepared
(:meth:`Analyzer.analyze_edits <anomsynth.analysis.analyze.Analyzer.analyze_edits>`: the input's
segments and content null reused, no t-SNE), the edit's samples combined by the sample rule like the final map;
``preview_maps`` and ``exact=True`` give the same maps since the analysis runs at the model's
resolution (the flag is kept for callers that pass it).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from anomsynth.diffusion.sampler import StepRecord
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import from_model_range
from anomsynth.pipeline import Detection, Detector


def anytime_points(total_steps: int, k: int) -> list[int]:
    """K evenly spaced step counts in 1..S ending at S (fewer when K > S)."""
    if k < 1:
        raise AnomsynthError(f"--anytime must be at least 1, got {k}")
    return sorted({int(round(total_steps * (i + 1) / k)) for i in range(k)} - {0})


@dataclass
class AnytimeResult:
    """``maps[i]`` (H, W) float32 after ``steps_done[i]`` steps; ``previews[i]`` the image it was
    computed from (3, h, w) in [0, 1]; the last entry is the final detection."""

    detection: Detection
    steps_done: list[int]
    timesteps: list[int]  # paper t of x_t the map's mu0 came from (0 for the final image)
    maps: list[np.ndarray]
    previews: list[torch.Tensor]
    exact: bool
    timings: dict[str, float] = field(default_factory=dict)

    def agreement(self) -> list[float]:
        """Pearson correlation of each map with the final map (1.0 for the last): how close the
        map after n steps already is to the one after all of them."""
        final = self.maps[-1].ravel().astype(np.float64)
        out = []
        for values in self.maps:
            v = values.ravel().astype(np.float64)
            out.append(float(np.corrcoef(v, final)[0, 1]) if v.std() > 0 and final.std() > 0 else float("nan"))
        return out


def detect_anytime(detector: Detector, image: torch.Tensor, k: int, seed: int | None = None,
                   callback: Callable[[StepRecord], bool | None] | None = None, exact: bool = False) -> AnytimeResult:
    """Detect on ``image`` (3, H, W) in [0, 1] and keep the map at K evenly spaced steps."""
    if k < 1:
        raise AnomsynthError(f"--anytime must be at least 1, got {k}")
    kept: dict[int, tuple[int, torch.Tensor]] = {}
    wanted: set[int] = set()
    last = [0]

    def on_step(record: StepRecord) -> bool | None:
        last[0] = record.step + 1
        if record.step == 0:
            wanted.update(anytime_points(record.total_steps, k))
        if record.step in wanted:  # x_t after record.step steps done
            kept[record.step] = (int(record.t), from_model_range(record.x0_hat.detach().float()).cpu())
        return callback(record) if callback is not None else None

    detection = detector.detect(image, seed=seed, callback=on_step)
    started = time.perf_counter()
    points = sorted(kept)
    analyzer = detector.analyzer
    prepared = detection.prepared or analyzer.prepare(detection.input, tuple(detection.edited_model.shape[-2:]),
                                                      detection.analysis.segment_levels)
    previews = [kept[n][1][0] for n in points]  # sample 0's
    # every sample's mu0 scored like the final edits (``exact`` changes nothing), then combined as detect does
    maps = [analyzer.analyze_edits(prepared, kept[n][1], embedding="none").anomaly for n in points]
    steps_done = points + [last[0]]  # the final image: after every step (or the stop)
    return AnytimeResult(detection, steps_done, [kept[n][0] for n in points] + [0], maps + [detection.anomaly],
                         previews + [detection.edited_model], exact, {"anytime": time.perf_counter() - started})
