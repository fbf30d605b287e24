"""The Run button: edit and analyse with every chosen guidance mode (one seed), streaming x_t and
mu0(x_t) while sampling, the anomaly map as soon as it exists, then every other panel.

Inputs and outputs are addressed by name: ``values`` is ``{input name: value}``, and :func:`run`
yields ``{output name: value}`` dicts (the page maps names to components). A user error never
replaces the results on the page: it becomes a warning and a status line.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import tempfile
import threading
import time
import traceback
from collections.abc import Iterator
from pathlib import Path

import gradio as gr
import numpy as np
import torch

from anomsynth.analysis.operating_point import measured_edit, settings_differ, size_differs
from anomsynth.errors import AnomsynthError
from anomsynth.explore.compare import mode_label
from anomsynth.pipeline import Detector
from anomsynth.ui import feedback
from anomsynth.ui.controls import (
    ANALYSIS_FIELDS,
    EDIT_FIELDS,
    MAX_SIDE,
    command_line,
    detector_config,
    hide_paths,
    library_settings,
    page_message,
    prepare_input,
)
from anomsynth.ui.examples import image_key
from anomsynth.ui.model_pool import SOURCES, ModelChoice, ModelPool, parse_ddpm_settings
from anomsynth.ui.panels import colourbar, marked, result_from_detection, result_zip, uncertainty_picture
from anomsynth.ui.paper_mode import paper_cli_args, paper_config
from anomsynth.ui.session import Session, session
from anomsynth.ui.streaming import Live, Outcome, stream_detection
from anomsynth.ui.views import first_map, map_outputs, scrub_outputs
from anomsynth.viz import heatmap, resize_nearest, side_by_side, to_uint8

log = logging.getLogger("anomsynth.app")


def model_choice(values: dict) -> tuple[ModelChoice, list[str]]:
    """The model a request asked for, and its command-line arguments."""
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


def model_spec(pool: ModelPool, choice: ModelChoice):
    """What a DetectorConfig names as its model (where a calibration file may lie)."""
    return pool.builtin if choice.source == "default" else choice.path


def builtin_model_args(pool: ModelPool) -> list[str]:
    """The command-line model of "built-in default": none for the shipped model, else ``--model``
    with what the server was started with (``app.py --model M``, ``$ANOMSYNTH_MODEL``); an
    absolute path by its last part only (a page never shows where the server keeps its files)."""
    if pool.builtin == "default":
        return []
    path = Path(pool.builtin)
    return ["--model", path.name if path.is_absolute() else pool.builtin]


def _file_name(value) -> str:
    name = value.get("orig_name") if isinstance(value, dict) else None
    return Path(str(name or (value.get("path") if isinstance(value, dict) else value) or "INPUT.png")).name


def _modes(values: dict) -> list[str]:
    modes = [str(values["guidance"])]
    for mode in values.get("compare") or []:
        if mode not in modes:
            modes.append(mode)
    return modes


def _model_arg(model_args: list[str]) -> str:
    """The ``--model`` value of a run's command (``default`` without one), for settings.json."""
    return model_args[model_args.index("--model") + 1] if "--model" in model_args else "default"


def id_rate_caveat(detector: Detector, size: tuple[int, int]) -> str:
    """The edit settings and input size (H, W) of this run that its operating point was not
    measured with, in words ("": none, or no operating point): its ID false-positive rates are
    then a guide only."""
    point = detector.operating_point
    if point is None:
        return ""
    measured = measured_edit(point, detector.analysis_config().calibration)
    return ", ".join(settings_differ(measured, dataclasses.asdict(detector.config.edit))
                     + size_differs(point, size))


def _label(config) -> str:
    """``reverse 3e3``; ``none`` alone (:func:`~anomsynth.explore.compare.mode_label`)."""
    return mode_label(config.edit.guidance, config.edit.strength)


def run(server, values: dict, state, progress) -> Iterator[dict]:
    """The Run button (see the module's docstring); ``server``: the page's shared
    :class:`~anomsynth.ui.page.Server` (model pool, examples, perfect edits)."""
    s = session(state)
    stop = threading.Event()
    s.stop = stop
    try:
        yield from _run(server, values, s, stop, progress)
    except AnomsynthError as error:
        message = page_message(error)
        gr.Warning(message)
        yield {"status": f"⚠ {message}" + (" — the results below are from the previous run." if s.results else ""),
               "stop": gr.update(interactive=False), "state": s}
    except Exception as error:  # a bug: keep the server and the page's results, log the traceback
        log.error("run failed:\n%s", traceback.format_exc())
        first = hide_paths(str(error).splitlines()[0][:200]) if str(error) else ""
        gr.Warning(f"internal error ({type(error).__name__}: {first})")
        yield {"status": f"⚠ internal error ({type(error).__name__}: {first}); see the server log",
               "stop": gr.update(interactive=False), "state": s}
    finally:
        stop.set()  # the run's freed buffers go back to the system once the server is quiet (memory.IdleTrimmer)


def paper_requested(server, values: dict):
    """The server's :class:`~anomsynth.ui.paper_mode.PaperMode` when the request chose it, else None."""
    paper = getattr(server, "paper", None)
    if paper is not None and paper.ready and values.get("configuration") == paper.label:
        return paper
    return None


def _run(server, values, s: Session, stop, progress) -> Iterator[dict]:
    clicked = time.perf_counter()  # the summary's time: click to done, over every mode
    pool, device, stream_every = server.pool, server.device, server.stream_every
    paper = paper_requested(server, values)
    choice, model_args = (ModelChoice("paper", paper.model_spec), paper_cli_args(paper)) if paper \
        else model_choice(values)
    if choice.source == "default" and not paper:
        model_args = builtin_model_args(pool)
    settings = {name: values[name] for name in EDIT_FIELDS + ANALYSIS_FIELDS if name in values}
    spec = model_spec(pool, choice)
    configs = [detector_config(dict(settings, guidance=mode), model=spec, device=device) for mode in _modes(values)]
    if paper:
        configs = [paper_config(config, paper) for config in configs]
        settings.update(features=configs[0].analysis.features, upsample=configs[0].analysis.upsample, segments=True)
    tensor, notes = prepare_input(values["image"], MAX_SIDE)  # command.txt says --max-side MAX_SIDE
    for note in notes:
        gr.Warning(note)
    key = image_key(to_uint8(tensor))
    truth = server.ground_truths.get(key)
    embedding = configs[0].analysis.embedding
    for config in configs:  # the feature view is drawn after the map (the map comes first)
        config.analysis.embedding = "none"
    yield {"status": "loading the model …", "stop": gr.update(interactive=True), "live": gr.update(visible=True)}
    record = bool(values.get("record"))
    if s.run_dir is not None:  # the previous run's files (Gradio serves its own copies of them)
        shutil.rmtree(s.run_dir, ignore_errors=True)
    run_dir = s.run_dir = Path(tempfile.mkdtemp(prefix="anomsynth-run-"))
    recorder = None
    if record:
        from anomsynth.ui.rerun_view import AppRecorder

        recorder = AppRecorder(run_dir / "steps.rrd", application="anomsynth-app")
    results, frames, outcomes = [], None, []
    # the upload's banner checked this very image with the built-in model: its verdict, not a second check
    known = server.known_domain(key) if choice.source == "default" and not paper else None
    try:
        with pool.lease(choice) as denoiser:
            for k, config in enumerate(configs):
                analyzer = server.paper_networks.analyzer(config) if paper else None
                detector = Detector(config, denoiser=denoiser, analyzer=analyzer, domain_check=known is None)
                _ = detector.analyzer.extractor  # loads the feature network now: missing weights fail before the edit
                prefix = f"{config.edit.guidance} ({k + 1}/{len(configs)}): " if len(configs) > 1 else ""
                outcome, analysing = None, f"{prefix}sampling done; **analysis**: features, upsampling, segments …"
                for item in stream_detection(detector, tensor, config.edit.seed, stop,
                                             recorder if k == 0 else None, every_s=stream_every):
                    if isinstance(item, Outcome):
                        outcome = item
                    elif item == "analysis":
                        progress(1.0, desc=f"{prefix}analysis: features, upsampling, segments")
                        if analysing:  # not said with the last step's frame (stopped early)
                            yield {"status": analysing}
                    elif isinstance(item, Live):
                        progress((item.step, item.total), desc=f"{prefix}step {item.step}/{item.total} (t = {item.t})")
                        final = item.step == item.total  # its frame and the analysis' status in one update
                        yield {"x_t": item.x_t, "mu0": item.mu0,
                               "status": analysing if final else f"{prefix}sampling: step {item.step}/{item.total}, "
                                                                 f"t = {item.t}, |g| = {item.grad_norm:.3g}, "
                                                                 f"{item.elapsed:.1f} s"}
                        analysing = None if final else analysing
                if known is not None:
                    outcome.detection.domain = known
                if stop.is_set() and outcome.detection.stopped:
                    gr.Warning(f"stopped after {outcome.steps_done} steps; the result uses the last mu0 estimate")
                config.analysis.embedding = embedding
                command = command_line(config, image=_file_name(values["image"]), model_args=model_args,
                                       max_side=MAX_SIDE)
                result = result_from_detection(outcome.detection, _label(config),
                                               dict(settings, guidance=config.edit.guidance), command, truth,
                                               {**library_settings(config), "max_side": MAX_SIDE,
                                                "model": _model_arg(model_args)},
                                               detector.operating_point)
                result.id_rate_caveat = id_rate_caveat(detector, tuple(tensor.shape[-2:]))
                results.append(result)
                outcomes.append(outcome)
                if k == 0:
                    frames = outcome.frames
                    s.results, s.frames, s.pinned_from = [result], frames, set()
                    yield first_map(s, result)  # the anomaly map as soon as it exists
                    if embedding != "none":
                        result.tsne = feature_view(detector, outcome.detection, embedding)
                if stop.is_set():
                    break
    finally:
        if recorder is not None:
            _finish_recording(recorder, outcomes)
    s.results, s.model = results, choice
    if server.perfect is not None and paper is None:  # an example: its perfect edit is ready before the click
        server.perfect.get(key, choice, results[0].settings, results[0].segment_levels)
    out = map_outputs(s, results[0])
    out.update(_final_outputs(s, results[0], outcomes, run_dir, recorder, notes, device, clicked, server.paper))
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


def _final_outputs(s: Session, result, outcomes: list[Outcome], run_dir: Path, recorder, notes, device,
                   clicked: float, paper=None) -> dict:
    frames = outcomes[0].frames
    n = len(frames)
    out = {"tsne": marked(result.tsne, result), "segment_view": result.segments,
           "rgb": marked(heatmap(result.rgb_difference, vmin=0.0, vmax=1.0, cmap="inferno"), result),
           "rgb_bar": colourbar((0.0, 1.0), "RGB difference (mean absolute, 0..1)"),
           "scrub": gr.update(minimum=1, maximum=max(n, 2), value=n, visible=n > 0, interactive=n > 1),  # min < max
           **scrub_outputs(n, s),
           "download": str(result_zip(result, run_dir / "anomsynth-result.zip", frames)),
           "command": f"Equivalent command: `{result.command}`",
           "stop": gr.update(interactive=False), "state": s,
           "inpainted": None, "inpaint_status": "",  # an earlier run's inpainting is not this one's
           "perfect": None, "perfect_status": "",  # nor its perfect-edit comparison
           "status": _summary(s, outcomes, device, notes, time.perf_counter() - clicked),
           **uncertainty_outputs(result), "domain_notice": feedback.domain_banner(result.domain, paper)}
    if recorder is not None:
        out["rrd"] = str(recorder.path) if hasattr(recorder, "path") else str(run_dir / "steps.rrd")
        out["viewer"] = gr.update(value=out["rrd"], visible=True)
    return out


def uncertainty_outputs(result) -> dict:
    """The samples' standard deviation on its own colour scale, with its colourbar (one sample: hidden)."""
    if result.uncertainty is None:
        return {"uncertainty_box": gr.update(visible=False), "uncertainty": None, "uncertainty_bar": None}
    picture, scale = uncertainty_picture(result.uncertainty)
    picture = marked(picture, result)
    n = result.library_settings.get("samples", "the")
    return {"uncertainty_box": gr.update(visible=True), "uncertainty": picture,
            "uncertainty_bar": colourbar(scale, f"std of the {n} samples' anomaly maps (its own scale)",
                                         cmap="viridis")}


def _summary(s: Session, outcomes: list[Outcome], device: str, notes, elapsed: float) -> str:
    """The status line: ``elapsed`` is click to done, over every mode; edit and analysis summed over them."""
    result = s.results[0]
    st = result.settings
    modes = ", ".join(r.label for r in s.results)
    stopped = any(o.detection.stopped for o in outcomes)
    edit, analysis = (sum(o.detection.timings.get(k, 0.0) for o in outcomes) for k in ("edit", "analysis"))
    parts = [f"**{'stopped' if stopped else 'done'}** in {elapsed:.1f} s on {device}"
             f"{f' (click to done, {len(outcomes)} modes)' if len(outcomes) > 1 else ''}: "
             f"{outcomes[0].steps_done} {str(st['sampler']).upper()} steps, {modes}, features {st['features']}, "
             f"seed {st['seed']}; edit {edit:.1f} s, analysis {analysis:.1f} s; anomaly score "
             f"range {float(np.min(result.anomaly)):.3f}–{float(np.max(result.anomaly)):.3f}."]
    parts += [f"*{n}*" for n in notes]
    return "  \n".join(parts)
