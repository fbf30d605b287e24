"""Events that compute more from the session's last run: Inpaint (what would the model put where
the map flags?) and the perfect edit (the analysis given a bundled example's clean twin)."""

from __future__ import annotations

import torch

from anomsynth.analysis.score import hottest_segment_share
from anomsynth.imageio import array_to_tensor, load_image
from anomsynth.pipeline import Detector
from anomsynth.ui.controls import detector_config
from anomsynth.ui.examples import image_key
from anomsynth.ui.feedback import guarded, warned
from anomsynth.ui.model_pool import ModelPool
from anomsynth.ui.panels import Result, map_picture, shared_scale
from anomsynth.ui.run_events import model_spec
from anomsynth.ui.session import session
from anomsynth.viz import side_by_side, to_uint8


def inpaint_flagged(pool: ModelPool, state) -> dict:
    """The Inpaint button: the last run's model re-synthesises the pixels the threshold flags
    without being shown them (``anomsynth.diffusion.inpaint``): what would it put there?"""
    from anomsynth.diffusion.inpaint import InpaintConfig, inpaint_images

    s = session(state)
    if not s.results or s.model is None:
        return warned("inpaint_status", "run first: the flagged pixels come from the anomaly map and the threshold")
    main = s.results[0]
    mask = main.anomaly >= s.threshold
    if not mask.any():
        return warned("inpaint_status", f"no pixel is at or above the threshold {s.threshold:.3f}; lower it")
    config = InpaintConfig(seed=int(main.settings.get("seed", 0)))

    def fill() -> dict:
        with pool.lease(s.model) as denoiser:
            result = inpaint_images(denoiser, [array_to_tensor(main.input)], [torch.from_numpy(mask)], config)
        return {"inpainted": to_uint8(result.inpainted[0]),
                "inpaint_status": f"{100 * mask.mean():.1f}% of the pixels (score ≥ {s.threshold:.3f}) re-synthesised "
                                   f"in {result.seconds:.1f} s: {config.steps} DDIM steps from noise, each resampled "
                                   f"{config.resample}×, seed {config.seed}; the rest is the input. "
                                   f"`python -m anomsynth inpaint IMAGE --mask anomaly.npy "
                                   f"--threshold {s.threshold:.4g}` (the map from the zip) does the same."}

    return guarded("inpaint_status", "inpainting", fill)


def perfect_edit(pool: ModelPool, device: str, twins: dict, state) -> dict:
    """The *Compare with a perfect edit* button (bundled examples): the last run's analysis with
    the example's clean twin (the scene without its anomalies) as the edit, beside the model's map
    on one colour scale: what the map would be if the model removed the anomaly and nothing else."""
    s = session(state)
    if not s.results or s.model is None:
        return warned("perfect_status", "run first: the perfect edit is compared with the last run's map")
    main = s.results[0]
    twin_path = twins.get(image_key(main.input))
    if twin_path is None:
        return warned("perfect_status", "only the bundled examples have a clean twin (the scene without its "
                                        "anomalies); click one and run")
    config = detector_config(main.settings, model=model_spec(pool, s.model), device=device)

    def compare() -> dict:
        twin = load_image(twin_path)
        with pool.lease(s.model) as denoiser:
            ideal = Detector(config, denoiser=denoiser).analyzer(array_to_tensor(main.input), twin, embedding="none")
        return perfect_outputs(twin, ideal, main)

    return guarded("perfect_status", "perfect edit", compare)


def perfect_outputs(twin: torch.Tensor, ideal, main: Result) -> dict:
    """The perfect-edit panel (twin | map given it | the model's map, one colour scale) and its text."""
    scale = shared_scale([ideal.anomaly, main.anomaly])
    picture = side_by_side(to_uint8(twin), map_picture(ideal.anomaly, scale), map_picture(main.anomaly, scale), gap=6)
    text = (f"Left to right: the clean twin, the map given it as the edit, the map given the model's edit "
            f"(one colour scale, {scale[0]:.3g} to {scale[1]:.3g}). ")
    truth = main.ground_truth
    if truth is not None and truth.any():
        from sklearn.metrics import average_precision_score

        (ap_ideal, share_ideal), (ap_model, share_model) = (
            (average_precision_score(truth.ravel(), m.ravel()), hottest_segment_share(m, ideal.segment_ids, truth))
            for m in (ideal.anomaly, main.anomaly))
        text += (f"AP **{ap_ideal:.2f}** given the twin, {ap_model:.2f} given the model's edit; the hottest "
                 f"segment is {100 * share_ideal:.0f}% on the anomaly given the twin, {100 * share_model:.0f}% "
                 "given the model's edit. Where the twin's map is hot and the model's is not, the edit kept the "
                 "anomaly.")
    return {"perfect": picture, "perfect_status": text}
