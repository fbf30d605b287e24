"""Settings declared once: the configs' checks, JSON, command-line options and the page's controls
all come from the fields' declarations (anomsynth.settings); one front door."""

from __future__ import annotations

import ast
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from anomsynth import AnalyzerConfig, DetectorConfig, EditConfig, load_detect_settings, settings
from anomsynth.analysis.segments import SamArch, SamSettings
from anomsynth.cli import build_parser, main
from anomsynth.diffusion.ddpm_checkpoints import DDPMPytorchSettings
from anomsynth.diffusion.edit_config import SamplerConfig
from anomsynth.errors import AnomsynthError
from anomsynth.world.scene import render_scene

ROOT = Path(__file__).resolve().parents[1]


# --- JSON ------------------------------------------------------------------------------------------


def test_every_config_round_trips_through_json(tmp_path):
    edit = EditConfig(guidance="forward", strength=1234.5, sampler="ddpm", steps=None, t_start=None, eta=0.3,
                      seed=7, samples=3, robust_scale=0.25)
    analysis = AnalyzerConfig(fusion=("lab", "unet"), superpixel_scales=(1.0, 3.0), superpixels=40,
                              sam_settings=SamSettings(points_per_side=8), null="global", device="cpu")
    model = DDPMPytorchSettings(dim=32, dim_mults=(1, 2), image_size=(64, 80), unet_kwargs={"channels": 3})
    detector = DetectorConfig(model="some/folder", edit=edit, analysis=analysis, device="cpu")
    for config in (edit, analysis, model, detector, EditConfig(), AnalyzerConfig(), DetectorConfig()):
        text = config.to_json()
        assert json.loads(text) == config.to_dict()
        again = type(config).from_json(text)
        assert again == config
        path = config.save(tmp_path / f"{type(config).__name__}.json")
        assert type(config).from_json(path) == config
    assert DetectorConfig.from_json(detector.to_json()).analysis.superpixel_scales == (1.0, 3.0)  # tuples back
    assert DDPMPytorchSettings.from_json(model.to_json()).image_size == (64, 80)


def test_a_custom_sam_architecture_round_trips():
    arch = SamArch(embed_dim=64, depth=2, num_heads=2, global_attn_indexes=(1,))
    config = AnalyzerConfig(sam_kind=arch)
    assert AnalyzerConfig.from_json(config.to_json()).sam_kind == arch


def test_values_read_as_the_command_line_gives_them():
    config = EditConfig.from_dict({"strength": "5e3", "steps": "4", "t_start": "none", "samples": "2"})
    assert (config.strength, config.steps, config.t_start, config.samples) == (5e3, 4, None, 2)
    analysis = AnalyzerConfig.from_dict({"fusion": "lab,texture", "superpixel_scales": "0.5,1"})
    assert analysis.fusion == ("lab", "texture") and analysis.superpixel_scales == (0.5, 1.0)


def test_bad_settings_files_are_one_line_errors(tmp_path):
    with pytest.raises(AnomsynthError, match=r"unknown edit setting\(s\) strenght; valid: guidance, strength"):
        EditConfig.from_dict({"strenght": 3})
    with pytest.raises(AnomsynthError, match="edit setting steps cannot be 'many'"):
        EditConfig.from_dict({"steps": "many"})
    with pytest.raises(AnomsynthError, match="not valid JSON"):
        AnalyzerConfig.from_json("{nope")
    with pytest.raises(AnomsynthError, match="cannot read settings file"):
        AnalyzerConfig.from_json(tmp_path / "missing.json")
    with pytest.raises(AnomsynthError, match="needs a JSON object"):
        DetectorConfig.from_json("[1, 2]")


# --- checks on construction ---------------------------------------------------------------------


@pytest.mark.parametrize("cls, values, message", [
    (EditConfig, {"strength": -1.0}, r"strength must be in \[0, 1e\+09\], got -1.0"),
    (EditConfig, {"strength": "3e3"}, "strength must be a number, got '3e3'"),
    (EditConfig, {"samples": 2.5}, "samples must be a whole number, got 2.5"),
    (EditConfig, {"samples": 65}, r"samples must be in \[1, 64\], got 65"),
    (EditConfig, {"guidance": "sideways"}, "unknown guidance 'sideways'; choose one of reverse, reverse-approx"),
    (EditConfig, {"eta": math.nan}, "eta must be a finite number"),
    (EditConfig, {"robust_scale": 0.0}, r"robust_scale must be in \(0, 10\] \(or None\), got 0.0"),
    (EditConfig, {"t_start": 0}, "t_start must be at least 1"),
    (SamplerConfig, {"lam": -0.5}, "lam must be at least 0"),
    (AnalyzerConfig, {"segments": "grid"}, "unknown segments 'grid'; choose one of sam, superpixel, none"),
    (AnalyzerConfig, {"superpixel_scales": (1.0, 0.0)}, r"superpixel_scales must be numbers each in \(0, 64\]"),
    (AnalyzerConfig, {"superpixel_scales": ()}, "superpixel_scales must be one or more numbers"),
    (AnalyzerConfig, {"channel_chunk": 0}, "channel_chunk must be at least 1, got 0"),
    (AnalyzerConfig, {"features": "fused", "fusion": ()}, "fused features need a list of feature spaces"),
    (DDPMPytorchSettings, {"dim_mults": (1, 0)}, "dim_mults must be numbers each at least 1"),
    (DDPMPytorchSettings, {"objective": "pred_y"}, "unknown objective 'pred_y'"),
])
def test_configs_check_their_values_on_creation(cls, values, message):
    with pytest.raises(AnomsynthError, match=message):
        cls(**values)


def test_a_path_given_for_a_file_setting_is_kept_as_text(tmp_path):
    config = AnalyzerConfig(calibration=tmp_path / "calibration.json")
    assert config.calibration == str(tmp_path / "calibration.json")
    assert json.loads(config.to_json())["calibration"] == str(tmp_path / "calibration.json")


# --- the command line -------------------------------------------------------------------------------


def _help(command: str, capsys) -> str:
    with pytest.raises(SystemExit):
        build_parser().parse_args([command, "--help"])
    return " ".join(capsys.readouterr().out.split())


def test_options_take_their_help_bounds_and_defaults_from_the_fields(capsys):
    text = _help("detect", capsys)
    strength = settings.field_of(EditConfig, "strength").metadata
    assert strength["help"].split()[0] in text
    assert "(in [0, 1e+09]; authors' scale) (default: 3000.0)" in text
    assert "DDIM eta (0 deterministic, 1 DDPM-like) (in [0, 1]) (default: 0.0)" in text
    assert "--superpixel-scales" in text and "(default: 0.5,1,2,4)" in text
    assert "--ddpm-dim-mults" in text and "(default: 1,2,4,8)" in text
    assert "{reverse,reverse-approx,forward,mismatched,none}" in text  # ideal needs the analytic model


@pytest.mark.parametrize("option, value, message", [
    ("--eta", "2", r"argument --eta: eta must be in \[0, 1\], got 2.0"),
    ("--samples", "2.5", r"argument --samples: cannot read '2.5'"),
    ("--samples", "100", r"argument --samples: samples must be in \[1, 64\], got 100"),
    ("--superpixel-scales", "1,-2", r"argument --superpixel-scales: superpixel_scales must be numbers each"),
    ("--ddpm-dim-mults", "1,0", r"argument --ddpm-dim-mults: dim_mults must be numbers each at least 1"),
    ("--segments", "grid", r"argument --segments: invalid choice: 'grid'"),
])
def test_a_bad_option_is_refused_naming_it(option, value, message, capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["detect", "in.png", "-o", "out", option, value])
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert re.search(message, last) and len(last) < 200, last


def test_every_command_defaults_to_the_device_auto():
    parser = build_parser()
    commands = next(a for a in parser._actions if a.dest == "command").choices
    devices = {name: a.default for name, sub in commands.items() for a in sub._actions if a.dest == "device"}
    assert len(devices) >= 8 and set(devices.values()) == {"auto"}, devices
    assert AnalyzerConfig().device == "auto" and DetectorConfig().device == "auto"


def test_an_edit_config_gives_the_options_that_make_it():
    from anomsynth.cli.common import edit_config_from_args

    for config in (EditConfig(t_start=None, strength=1e4, samples=2, robust_scale=0.5), EditConfig(sampler="ddpm")):
        args = build_parser().parse_args(["detect", "in.png", "-o", "out", *config.cli_args()])
        assert edit_config_from_args(args) == config


# --- detect.json reads back ------------------------------------------------------------------------


def test_detect_json_reads_back_into_the_run_config(tiny_model_dir, tmp_path):
    source = tmp_path / "scene.png"
    Image.fromarray(render_scene(3, size=(32, 40), n_anomalies=1).image).save(source)
    options = ["--model", str(tiny_model_dir), "--steps", "2", "--samples", "1", "--t-start", "300",
               "--strength", "5000", "--features", "lab", "--segments", "none", "--embedding", "none",
               "--device", "cpu"]
    assert main(["detect", str(source), "-o", str(tmp_path / "out"), *options]) == 0
    config = load_detect_settings(tmp_path / "out" / "detect.json")
    assert config.edit == EditConfig(steps=2, samples=1, t_start=300, strength=5000.0)
    assert (config.analysis.features, config.analysis.segments, config.model) == ("lab", "none", str(tiny_model_dir))
    # the same settings again from the file: the same map
    import numpy as np

    from anomsynth import Detector

    again = Detector(config).detect(source)
    np.testing.assert_allclose(again.anomaly, np.load(tmp_path / "out" / "anomaly.npy"), atol=1e-5)


# --- the page ------------------------------------------------------------------------------------


def test_the_page_controls_take_their_ranges_and_choices_from_the_fields():
    import gradio as gr

    from anomsynth.ui.controls import SETTING_NAMES, control_range, default_values, to_library, to_page
    from anomsynth.ui.layout import edit_controls

    strength = settings.field_of(EditConfig, "strength").metadata
    assert control_range("strength") == {"minimum": math.log10(strength["typical"][0]),
                                         "maximum": math.log10(strength["typical"][1])}
    assert control_range("samples")["maximum"] == settings.field_of(EditConfig, "samples").metadata["typical"][1]
    assert to_library("strength", to_page("strength", 3e3)) == 3e3  # log10 on the page, rounded back
    assert to_library("t_start", 0) is None and to_page("t_start", None) == 0
    c: dict = {}
    with gr.Blocks():
        edit_controls(c, default_values(), ["fused", "lab"])
    assert set(SETTING_NAMES) <= set(c)  # a control for every setting the page sends
    assert (c["strength"].minimum, c["strength"].maximum) == (2.0, 6.0)
    assert (c["eta"].minimum, c["eta"].maximum) == (0.0, 1.0)
    assert (c["samples"].minimum, c["samples"].maximum) == (1, 32)
    assert [value for _, value in c["sampler"].choices] == ["ddim", "ddpm"]
    assert "ideal" not in [value for _, value in c["guidance"].choices]


def test_the_page_settings_are_the_config_fields():
    from anomsynth.ui import page
    from anomsynth.ui.controls import ANALYSIS_FIELDS, EDIT_FIELDS

    assert EDIT_FIELDS == tuple(f.name for f in settings.declared(EditConfig))
    assert page.INPUT_NAMES[1:1 + len(EDIT_FIELDS) + len(ANALYSIS_FIELDS)] == EDIT_FIELDS + ANALYSIS_FIELDS


# --- one front door ------------------------------------------------------------------------------


def test_the_front_door_imports_and_stays_light():
    code = "import sys, anomsynth; print(sorted(m for m in ('torch', 'gradio', 'numpy') if m in sys.modules))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 0 and result.stdout.strip() == "[]", result.stderr[-2000:]  # nothing heavy
    import anomsynth
    import anomsynth.diffusion.loaders as loaders
    import anomsynth.pipeline as pipeline
    from anomsynth import AnalyzerConfig, Detector, DetectorConfig, EditConfig, load_model

    assert (Detector, DetectorConfig, load_model) == (pipeline.Detector, pipeline.DetectorConfig, loaders.load_model)
    assert EditConfig.__module__ == "anomsynth.diffusion.edit_config"
    assert AnalyzerConfig.__module__ == "anomsynth.analysis.analyzer_config"
    assert {"Detector", "EditConfig", "load_model"} <= set(anomsynth.__all__) <= set(dir(anomsynth))
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        anomsynth.Nope  # noqa: B018


# each config has one import path: the module defining it (and the front door)
DEFINED_IN = {"EditConfig": "anomsynth.diffusion.edit_config", "SamplerConfig": "anomsynth.diffusion.edit_config",
              "AnalyzerConfig": "anomsynth.analysis.analyzer_config",
              "DDPMPytorchSettings": "anomsynth.diffusion.ddpm_checkpoints", "Denoiser": "anomsynth.diffusion.denoiser",
              "DetectorConfig": "anomsynth.pipeline"}


def test_no_second_import_path_for_a_config():
    stray = []
    for path in sorted(ROOT.glob("*.py")) + sorted(ROOT.glob("[!.]*/**/*.py")):
        if ".venv" in path.parts or ".deps" in path.parts:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("anomsynth"):
                for alias in node.names:
                    home = DEFINED_IN.get(alias.name)
                    if home and node.module not in (home, "anomsynth"):
                        stray.append(f"{path.relative_to(ROOT)}:{node.lineno} {alias.name} from {node.module}")
    assert not stray, stray
    for module in ("anomsynth.analysis.analyze", "anomsynth.analysis"):
        import importlib

        assert "AnalyzerConfig" not in getattr(importlib.import_module(module), "__all__", ())
