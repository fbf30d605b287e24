"""Paper mode without a browser: with the paper's weights in ``$ANOMSYNTH_WEIGHTS`` (stand-ins of the
real tensor layouts, zero-filled) the page offers the paper's configuration and a run with it gets
the paper's DetectorConfig; without them it is not offered and one line names the missing files."""

from __future__ import annotations

import shlex
from types import SimpleNamespace

import gradio as gr
import pytest
from paper_weights import write_paper_weights

from anomsynth.ui.controls import command_line, default_values, detector_config
from anomsynth.ui.layout import configuration_controls
from anomsynth.ui.page import configuration_outputs
from anomsynth.ui.paper_mode import BUILTIN, PAPER_EDIT, SAM_POINTS, paper_cli_args, paper_config, paper_mode
from anomsynth.ui.run_events import paper_requested
from anomsynth.weights import ENV, find_weights

EMPTY_HOME = {"HOME": "/nonexistent-home", "HF_HUB_CACHE": "/nonexistent-hub", "TORCH_HOME": "/nonexistent-torch"}


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return write_paper_weights(tmp_path_factory.mktemp("paper-weights"), fill="zeros")


def test_the_paper_configuration_is_offered_and_maps_to_the_papers_config(weights):
    mode = paper_mode(find_weights({ENV: str(weights), **EMPTY_HOME}))
    assert mode.ready, mode.note
    assert mode.model_spec == f"authors-rugd:{weights / 'authors-rugd' / 'model-10.pt'}"
    assert mode.label == "the paper's (authors' RUGD model, reverse matching, MaskCLIP + SAM ViT-B)"
    with gr.Blocks():
        c: dict = {}
        configuration_controls(c, mode)
    assert c["configuration"].choices == [(BUILTIN, BUILTIN), (mode.label, mode.label)]
    assert c["configuration"].visible and c["configuration"].value == BUILTIN
    assert str(weights) not in mode.note and "4 DDIM steps" in mode.note

    # choosing it sets the page's edit controls; a run with those values gets the paper's config
    updates = configuration_outputs(mode.label, mode)
    assert {k: updates[k] for k in PAPER_EDIT} == PAPER_EDIT
    assert updates["features"]["interactive"] is False
    values = dict(default_values(), **{k: updates[k] for k in PAPER_EDIT}, configuration=mode.label)
    assert paper_requested(SimpleNamespace(paper=mode), values) is mode
    config = paper_config(detector_config(values, model=mode.model_spec), mode)
    assert config.model == mode.model_spec
    e, a = config.edit, config.analysis
    assert (e.guidance, e.sampler, e.steps, e.t_start, e.samples, e.strength) == ("reverse-approx", "ddim", 4, 600, 1,
                                                                                  1e4)
    assert (a.features, a.weights, a.upsample, a.segments) == ("maskclip", str(weights / "open_clip_model.safetensors"),
                                                               "bilinear", "sam")
    assert (a.sam_kind, a.sam_checkpoint, a.sam_settings.points_per_side) == (
        "vit_b", str(weights / "sam_vit_b_01ec64.pth"), SAM_POINTS)
    assert a.embedding == default_values()["embedding"]  # the page's feature view stays

    # the equivalent command names the files relative to the weights folder, never the server's paths
    command = command_line(config, model_args=paper_cli_args(mode))
    assert str(weights) not in command
    words = shlex.split(command)
    assert words[words.index("--model") + 1] == "authors-rugd:WEIGHTS/authors-rugd/model-10.pt"
    assert words[words.index("--sam-checkpoint") + 1] == "WEIGHTS/sam_vit_b_01ec64.pth"
    assert words[words.index("--guidance") + 1] == "reverse-approx" and words[words.index("--segments") + 1] == "sam"

    # back to the built-in model: its defaults, analysis controls usable again
    back = configuration_outputs(BUILTIN, mode)
    assert {k: back[k] for k in PAPER_EDIT} == {k: default_values()[k] for k in PAPER_EDIT}
    assert back["features"]["interactive"] is True
    assert paper_requested(SimpleNamespace(paper=mode), dict(values, configuration=BUILTIN)) is None


def test_without_the_weights_it_is_not_offered_and_the_missing_files_are_named(weights, tmp_path):
    (tmp_path / "sam_vit_b_01ec64.pth").symlink_to(weights / "sam_vit_b_01ec64.pth")  # a SAM alone is not enough
    mode = paper_mode(find_weights({ENV: str(tmp_path), **EMPTY_HOME}))
    assert not mode.ready and mode.model_spec is None
    assert mode.missing == ("authors-rugd/model-10.pt", "open_clip_model.safetensors")
    assert mode.note == ("The paper's configuration is off: the server's weights folder ($ANOMSYNTH_WEIGHTS) lacks "
                         "authors-rugd/model-10.pt, open_clip_model.safetensors (see docs/paper-configuration.md).")
    with gr.Blocks():
        c: dict = {}
        configuration_controls(c, mode)
    assert c["configuration"].choices == [(BUILTIN, BUILTIN)] and not c["configuration"].visible
    assert c["paper_note"].value == mode.note
    # a request naming the paper's configuration anyway runs the built-in model
    assert paper_requested(SimpleNamespace(paper=mode), dict(default_values(), configuration=mode.label)) is None
    none = paper_mode(find_weights(EMPTY_HOME))  # no folder at all
    assert not none.ready and len(none.missing) == 3 and "sam_vit_h_4b8939.pth" in none.missing[2]
