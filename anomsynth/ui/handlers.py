"""What the page's events do: a run (one or several guidance modes, same seed), pinning, the
threshold, the step scrubber. Inputs and outputs are addressed by name: ``values`` is
``{input name: value}``, and each handler yields ``{output name: value}`` dicts; ``app.py`` maps
names to components. A user error never replaces the results on the page: it becomes a
warning and a status line, and every other output is left as it was.
"""

from __future__ import annotations

import logging
import math
import tempfile
import threading
import traceback
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import gradio as gr
import numpy as np
import torch

from anomsynth.analysis.score import flag_threshold, hottest_segment_share
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import array_to_tensor, load_image
from anomsynth.pipeline import Detector
from anomsynth.ui.controls import (
    ANALYSIS_FIELDS,
    EDIT_FIELDS,
    command_line,
    detector_config,
    page_message,
    prepare_input,
)
from anomsynth.ui.examples import image_key
from anomsynth.ui.model_pool import SOURCES, ModelChoice, ModelPool, parse_ddpm_settings
from anomsynth.ui.panels import (
    Result,
    colourbar,
    comparison_figure,
    map_picture,
    mask_picture,
    result_from_detection,
    result_zip,
    scores_text,
    shared_scale,
)
from anomsynth.ui.streaming import Frames, Live, Outcome, stream_detection
from anomsynth.viz import heatmap, resize_nearest, side_by_side, to_uint8

log = logging.getLogger("anomsynth.app")
MAX_PINNED = 3


@dataclass
class Session:
    """Per-browser-session state (``gr.State``): the last run's results and frames, the pins."""

    stop: threading.Event | None = None
    results: list[Result] = field(default_factory=list)  # the last run: one per guidance mode
    frames: Frames | None = None  # every step of the last run's first mode
    pinned: list[Result] = field(default_factory=list)
    pinned_from: set[int] = field(default_factory=set)  # ids of the results that were pinned
    threshold: float = 0.0
    model: ModelChoice | None = None  # the model of the last run (the Inpaint button uses it)

    def shown(self) -> list[Result]:
        """What the comparison shows: the pins, then this run's results not pinned already."""
        return self.pinned + [r for r in self.results if id(r) not in self.pinned_from]


def session(state) -> Session:
    return state if isinstance(state, Session) else Session()


def _model_choice(values: dict) -> tuple[ModelChoice, list[str]]:
    kind = SOURCES.get(values.get("source"), "default")
    ddpm = None
    if kind == "ddpm-pytorch":
        ddpm = parse_ddpm_settings(values["ddpm_dim"], values["ddpm_mults"], values["ddpm_objective"],
                                   values["ddpm_schedule"], values["ddpm_timesteps"], values["ddpm_size"])
    path = values.get("model_path") or ""
    args = [] if kind == "default" else ["--model", path]
    if ddpm is not None:
        args += ["--ddpm-dim", str(ddpm.dim), "--ddpm-dim-mults", ",".join(map(str, ddpm.dim_mults)),
                 "--ddpm-objective", ddpm.objective, "--ddpm-schedule", ddpm.beta_schedule,
                 "--ddpm-timesteps", str(ddpm.timesteps), "--ddpm-image-size", "x".join(map(str, ddpm.image_size))]
    return ModelChoice(kind, path, ddpm), args


def _file_name(value) -> str:
    name = value.get("orig_name") if isinstance(value, dict) else None
    return Path(str(name or (value.get("path") if isinstance(value, dict) else value) or "INPUT.png")).name


def _modes(values: dict) -> list[str]:
    modes = [str(values["guidance"])]
    for mode in values.get("compare") or []:
        if mode not in modes:
            modes.append(mode)
    return modes


def _label(config) -> str:
    return f"{config.edit.guidance} {config.edit.strength:.0e}".replace("e+0", "e")


def check_upload(value) -> dict:
    """On upload: a file that is not an image gets its message at once."""
    if value is None:
        return {}
    try:
        _, notes = prepare_input(value)
    except AnomsynthError as error:
        return _warned("status", page_message(error))
    return {"status": "  \n".join(["Ready: press **Run**."] + [f"*{n}*" for n in notes])}


def stop_run(state) -> None:
    s = session(state)
    if s.stop is not None and not s.stop.is_set():
        s.stop.set()
        gr.Info("stopping after the current step")


def run(pool: ModelPool, device: str, ground_truths: dict, stream_every: float, values: dict, state,
        progress) -> Iterator[dict]:
    """The Run button: edit and analyse with every chosen guidance mode (one seed), streaming."""
    s = session(state)
    stop = threading.Event()
    s.stop = stop
    try:
        yield from _run(pool, device, ground_truths, stream_every, values, s, stop, progress)
    except AnomsynthError as error:
        message = page_message(error)
        gr.Warning(message)
        yield {"status": f"⚠ {message}" + (" — the results below are from the previous run." if s.results else ""),
               "stop": gr.update(interactive=False), "state": s}
    except Exception as error:  # a bug: keep the server and the page's results, log the traceback
        log.error("run failed:\n%s", traceback.format_exc())
        first = str(error).splitlines()[0][:200] if str(error) else ""
        gr.Warning(f"internal error ({type(error).__name__}: {first})")
        yield {"status": f"⚠ internal error ({type(error).__name__}: {first}); see the server log",
               "stop": gr.update(interactive=False), "state": s}
    finally:
        stop.set()


def _model_spec(pool: ModelPool, choice: ModelChoice):
    """What a DetectorConfig names as its model (where a calibration file may lie)."""
    return pool.builtin if choice.source == "default" else choice.path


def _run(pool, device, ground_truths, stream_every, values, s: Session, stop, progress) -> Iterator[dict]:
    choice, model_args = _model_choice(values)
    settings = {name: values[name] for name in EDIT_FIELDS + ANALYSIS_FIELDS if name in values}
    model_spec = _model_spec(pool, choice)
    configs = [detector_config(dict(settings, guidance=mode), model=model_spec, device=device) for mode in _modes(values)]
    tensor, notes = prepare_input(values["image"])
    for note in notes:
        gr.Warning(note)
    truth = ground_truths.get(image_key(to_uint8(tensor)))
    embedding = configs[0].analysis.embedding
    for config in configs:  # the feature view is drawn after the map (the map comes first)
        config.analysis.embedding = "none"
    yield {"status": "loading the model …", "stop": gr.update(interactive=True), "live": gr.update(visible=True)}
    record = bool(values.get("record"))
    run_dir = Path(tempfile.mkdtemp(prefix="anomsynth-run-"))
    recorder = None
    if record:
        from anomsynth.recording import StepRecorder

        recorder = StepRecorder(run_dir / "steps.rrd", application="anomsynth-app")
    results, frames, outcomes = [], None, []
    try:
        with pool.lease(choice) as denoiser:
            for k, config in enumerate(configs):
                detector = Detector(config, denoiser=denoiser)
                detector.analyzer.extractor  # loads the feature network now: missing weights fail before the edit
                prefix = f"{config.edit.guidance} ({k + 1}/{len(configs)}): " if len(configs) > 1 else ""
                outcome = None
                for item in stream_detection(detector, tensor, config.edit.seed, stop,
                                             recorder if k == 0 else None, every_s=stream_every):
                    if isinstance(item, Outcome):
                        outcome = item
                    elif item == "analysis":
                        progress(1.0, desc=f"{prefix}analysis: features, upsampling, segments")
                        yield {"status": f"{prefix}sampling done; **analysis**: features, upsampling, segments …"}
                    elif isinstance(item, Live):
                        progress((item.step, item.total), desc=f"{prefix}step {item.step}/{item.total} (t = {item.t})")
                        yield {"x_t": item.x_t, "mu0": item.mu0,
                               "status": f"{prefix}sampling: step {item.step}/{item.total}, t = {item.t}, "
                                         f"|g| = {item.grad_norm:.3g}, {item.elapsed:.1f} s"}
                if stop.is_set() and outcome.detection.stopped:
                    gr.Warning(f"stopped after {outcome.steps_done} steps; the result uses the last mu0 estimate")
                config.analysis.embedding = embedding
                command = command_line(config, image=_file_name(values["image"]), model_args=model_args)
                result = result_from_detection(outcome.detection, _label(config),
                                               dict(settings, guidance=config.edit.guidance), command, truth)
                results.append(result)
                outcomes.append(outcome)
                if k == 0:
                    frames = outcome.frames
                    s.results, s.frames, s.pinned_from = [result], frames, set()
                    yield _first_map(s, result)  # the anomaly map as soon as it exists
                    if embedding != "none":
                        result.tsne = feature_view(detector, outcome.detection, embedding)
                if stop.is_set():
                    break
    finally:
        if recorder is not None:
            _finish_recording(recorder, outcomes)
    s.results, s.model = results, choice
    out = _map_outputs(s, results[0])
    out.update(_final_outputs(s, results[0], outcomes[0], run_dir, recorder, notes, device))
    yield out


def feature_view(detector: Detector, detection, method: str) -> np.ndarray:
    """The joint t-SNE/PCA picture (input | edited) of both images' features, at the input's size."""
    from anomsynth.analysis.embed import joint_embedding

    a = detection.analysis
    with torch.inference_mode():
        feats = detector.analyzer.extractor(torch.stack([detection.input.float(), a.edited_aligned.float()]))
    emb_a, emb_b = joint_embedding(feats[0], feats[1], method=method)
    h, w = detection.input.shape[-2:]
    return side_by_side(resize_nearest(emb_a, (h, w)), resize_nearest(emb_b, (h, w)), gap=6)


def _finish_recording(recorder, outcomes) -> None:
    if outcomes:
        from anomsynth.imageio import resize

        d = outcomes[0].detection
        recorder.log_images(inputs=resize(d.input, tuple(d.edited_model.shape[-2:]))[None], edited=d.edited_model[None])
        recorder.log_maps(anomaly=d.anomaly, rgbdiff=d.analysis.rgb_difference, segments=d.analysis.segment_ids,
                          image=d.input)
    recorder.close()


def default_threshold(maps) -> float:
    """The flag threshold (:func:`~anomsynth.analysis.score.flag_threshold`) of the maps' shared
    colour scale, rounded for the slider."""
    return round(flag_threshold(shared_scale(maps)[1]), 4)


SCORE_NAMES = {
    "fused": "calibrated distance (0 = as expected of ID content)",
    "lab": "CIELAB colour difference", "rgbdiff": "RGB difference", "texture": "texture distance", "ssim": "1 − SSIM",
}


def score_name(features: str | None) -> str:
    """What the anomaly score of a feature space is, for colourbars (deep features: cosine)."""
    if features is None:
        return "score"
    return SCORE_NAMES.get(features, "1 − cosine similarity of the features")


def _bar_label(shown: list[Result]) -> str:
    features = {r.settings.get("features") for r in shown}
    name = score_name(features.pop()) if len(features) == 1 else "anomaly score"
    return f"anomaly score: {name}" + (", shared by the compared results" if len(shown) > 1 else "")


def _first_map(s: Session, result: Result) -> dict:
    """Only the map and its colourbar (little to encode: the click-to-map time); the rest follows."""
    scale = shared_scale([r.anomaly for r in s.shown()])
    return {"results": gr.update(visible=True), "anomaly": map_picture(result.anomaly, scale),
            "anomaly_bar": colourbar(scale, _bar_label(s.shown())),
            "status": "anomaly map ready; drawing the other panels …"}


def _map_outputs(s: Session, result: Result) -> dict:
    """The main panels of ``result``: its map on the scale shared with the compared results."""
    shown = s.shown()
    scale = shared_scale([r.anomaly for r in shown])
    s.threshold = default_threshold([result.anomaly])  # half the main map's maximum
    out = {"results": gr.update(visible=True), "input": result.input, "edited": result.shown_edit,
           "anomaly": map_picture(result.anomaly, scale),
           "anomaly_bar": colourbar(scale, _bar_label(shown)),
           "threshold": gr.update(minimum=math.floor(scale[0] * 1e4) / 1e4, maximum=math.ceil(scale[1] * 1e4) / 1e4,
                                  value=s.threshold, step=max(1e-4, round((scale[1] - scale[0]) / 200, 4))),
           **threshold_outputs(s.threshold, s)}
    return out


def _final_outputs(s: Session, result: Result, outcome: Outcome, run_dir: Path, recorder, notes, device) -> dict:
    frames = outcome.frames
    n = len(frames)
    out = {"tsne": result.tsne, "segment_view": result.segments,
           "rgb": heatmap(result.rgb_difference, vmin=0.0, vmax=1.0, cmap="inferno"),
           "rgb_bar": colourbar((0.0, 1.0), "RGB difference (mean absolute, 0..1)"),
           "scrub": gr.update(minimum=1, maximum=max(n, 1), value=n, visible=n > 0, interactive=n > 1),
           **scrub_outputs(n, s),
           "download": str(result_zip(result, run_dir / "anomsynth-result.zip", frames)),
           "command": f"Equivalent command: `{result.command}`",
           "stop": gr.update(interactive=False), "state": s,
           "inpainted": None, "inpaint_status": "",  # an earlier run's inpainting is not this one's
           "perfect": None, "perfect_status": "",  # nor its perfect-edit comparison
           "status": _summary(s, outcome, device, notes)}
    if recorder is not None:
        out["rrd"] = str(recorder.path) if hasattr(recorder, "path") else str(run_dir / "steps.rrd")
        out["viewer"] = gr.update(value=out["rrd"], visible=True)
    return out


def _summary(s: Session, outcome: Outcome, device: str, notes) -> str:
    d, result = outcome.detection, s.results[0]
    t = d.timings
    st = result.settings
    modes = ", ".join(r.label for r in s.results)
    parts = [f"**{'stopped' if d.stopped else 'done'}** in {outcome.elapsed:.1f} s on {device}: "
             f"{outcome.steps_done} {str(st['sampler']).upper()} steps, {modes}, features {st['features']}, "
             f"seed {st['seed']}; edit {t.get('edit', 0):.1f} s, analysis {t.get('analysis', 0):.1f} s; anomaly score "
             f"range {float(np.min(result.anomaly)):.3f}–{float(np.max(result.anomaly)):.3f}."]
    parts += [f"*{n}*" for n in notes]
    return "  \n".join(parts)


def threshold_outputs(threshold, state) -> dict:
    """The mask at ``threshold``, its AP / F1 where there is ground truth, and the comparison."""
    s = session(state)
    if not s.results:
        return {}
    threshold = float(threshold)
    s.threshold = threshold
    main = s.results[0]
    out = {"mask": mask_picture(main.input, main.anomaly >= threshold, main.ground_truth),
           "scores": scores_text(main, threshold)}
    shown = s.shown()
    if len(shown) > 1:
        out["comparison"] = gr.update(value=comparison_figure(shown, threshold), visible=True)
    else:
        out["comparison"] = gr.update(value=None, visible=False)
    return out


def _warned(status: str, message: str) -> dict:
    """A problem for the user: a warning and the status line ``status``; every other output stays."""
    gr.Warning(message)
    return {status: f"⚠ {message}"}


def _guarded(status: str, what: str, compute) -> dict:
    """``compute()``'s outputs; a user error becomes its page message in the status line
    ``status``, a bug a logged traceback and a one-line note there (the server and page stay)."""
    try:
        return compute()
    except AnomsynthError as error:
        return _warned(status, page_message(error))
    except Exception as error:
        log.error("%s failed:\n%s", what, traceback.format_exc())
        gr.Warning(f"internal error ({type(error).__name__})")
        return {status: f"⚠ internal error ({type(error).__name__}); see the server log"}


def inpaint_flagged(pool: ModelPool, state) -> dict:
    """The Inpaint button: the last run's model re-synthesises the pixels the threshold flags
    without being shown them (``anomsynth.diffusion.inpaint``): what would it put there?"""
    from anomsynth.diffusion.inpaint import InpaintConfig, inpaint_images

    s = session(state)
    if not s.results or s.model is None:
        return _warned("inpaint_status", "run first: the flagged pixels come from the anomaly map and the threshold")
    main = s.results[0]
    mask = main.anomaly >= s.threshold
    if not mask.any():
        return _warned("inpaint_status", f"no pixel is at or above the threshold {s.threshold:.3f}; lower it")
    config = InpaintConfig(seed=int(main.settings.get("seed", 0)))

    def fill() -> dict:
        with pool.lease(s.model) as denoiser:
            result = inpaint_images(denoiser, [array_to_tensor(main.input)], [torch.from_numpy(mask)], config)
        return {"inpainted": to_uint8(result.inpainted[0]),
                "inpaint_status": f"{100 * mask.mean():.1f}% of the pixels (score ≥ {s.threshold:.3f}) re-synthesised "
                                   f"in {result.seconds:.1f} s: {config.steps} DDIM steps from noise, each resampled "
                                   f"{config.resample}×, seed {config.seed}; the rest is the input. "
                                   f"`python -m anomsynth inpaint IMAGE --mask anomaly.npy --threshold {s.threshold:.4g}` "
                                   "(the map from the zip) does the same."}

    return _guarded("inpaint_status", "inpainting", fill)


def perfect_edit(pool: ModelPool, device: str, twins: dict, state) -> dict:
    """The *Compare with a perfect edit* button (bundled examples): the last run's analysis with
    the example's clean twin (the scene without its anomalies) as the edit, beside the model's map
    on one colour scale: what the map would be if the model removed the anomaly and nothing else."""
    s = session(state)
    if not s.results or s.model is None:
        return _warned("perfect_status", "run first: the perfect edit is compared with the last run's map")
    main = s.results[0]
    twin_path = twins.get(image_key(main.input))
    if twin_path is None:
        return _warned("perfect_status", "only the bundled examples have a clean twin (the scene without its "
                                         "anomalies); click one and run")
    config = detector_config(main.settings, model=_model_spec(pool, s.model), device=device)

    def compare() -> dict:
        twin = load_image(twin_path)
        with pool.lease(s.model) as denoiser:
            ideal = Detector(config, denoiser=denoiser).analyzer(array_to_tensor(main.input), twin, embedding="none")
        return _perfect_outputs(twin, ideal, main)

    return _guarded("perfect_status", "perfect edit", compare)


def _perfect_outputs(twin: torch.Tensor, ideal, main: Result) -> dict:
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
                 "given the model's edit. Where the twin's map is hot and the model's is not, the edit kept the anomaly.")
    return {"perfect": picture, "perfect_status": text}


def pin(state) -> dict:
    s = session(state)
    if not s.results:
        gr.Warning("run first, then pin the result to compare it with the next run")
        return {}
    current = s.results[0]
    if id(current) in s.pinned_from:
        gr.Info("this result is pinned already")
        return {}
    s.pinned = (s.pinned + [Result(**{**current.__dict__, "label": current.label + " (pinned)"})])[-MAX_PINNED:]
    s.pinned_from.add(id(current))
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
