"""The edit command end to end on a real (tiny, random) model loaded by path."""

import argparse
import json

import numpy as np
import pytest
from PIL import Image

from anomsynth.cli import main
from anomsynth.errors import AnomsynthError


def write_image(path, size=(37, 29), mode="RGB"):
    rng = np.random.default_rng(0)
    array = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
    image = Image.fromarray(array)
    if mode != "RGB":
        image = image.convert(mode)
    image.save(path)
    return path


def test_edit_writes_the_image_at_the_input_size(tiny_model_dir, tmp_path):
    source = write_image(tmp_path / "in.png", size=(37, 29))
    code = main(["edit", str(source), "-o", str(tmp_path / "out"), "--model", str(tiny_model_dir), "--steps", "3",
                 "--guidance", "reverse", "--strength", "1e4", "--seed", "3"])
    assert code == 0
    edited = Image.open(tmp_path / "out" / "edited.png")
    assert edited.size == (37, 29) and edited.mode == "RGB"
    summary = json.loads((tmp_path / "out" / "edit.json").read_text())
    assert summary["settings"]["guidance"] == "reverse" and summary["settings"]["steps"] == 3
    # same seed, same bits
    main(["edit", str(source), "-o", str(tmp_path / "again"), "--model", str(tiny_model_dir), "--steps", "3",
          "--strength", "1e4", "--seed", "3"])
    assert np.array_equal(np.asarray(edited), np.asarray(Image.open(tmp_path / "again" / "edited.png")))


def test_edit_several_inputs_and_samples(tiny_model_dir, tmp_path):
    a = write_image(tmp_path / "a.png", mode="L")
    b = write_image(tmp_path / "b.png", mode="RGBA", size=(50, 40))
    code = main(["edit", str(a), str(b), "-o", str(tmp_path / "out"), "--model", str(tiny_model_dir), "--steps", "2",
                 "--samples", "2", "--sampler", "ddim", "--t-start", "500", "--evaluate-at", "x_t"])
    assert code == 0
    for stem, size in (("a", (37, 29)), ("b", (50, 40))):
        first, second = (np.asarray(Image.open(tmp_path / "out" / stem / f"edited-{k}.png")) for k in (0, 1))
        assert first.shape == (size[1], size[0], 3)
        assert not np.array_equal(first, second)  # two seeds, two edits


def test_edit_errors_are_one_line(tiny_model_dir, tmp_path, capsys):
    bad = tmp_path / "bad.png"
    bad.write_text("hello")
    assert main(["edit", str(bad), "-o", str(tmp_path / "o"), "--model", str(tiny_model_dir)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "not an image file" in err and "\n" not in err
    good = write_image(tmp_path / "in.png")
    # the authors' rule (x_j = mu + Sigma g, unclipped) explodes when lam * Sigma >> 1
    assert main(["edit", str(good), "-o", str(tmp_path / "o"), "--model", str(tiny_model_dir), "--t-start", "60",
                 "--guidance", "mismatched", "--strength", "1e9", "--sampler", "ddpm", "--evaluate-at", "mean"]) == 2
    err = capsys.readouterr().err.strip()
    assert "NaN/inf" in err and "lower the strength" in err
    assert main(["edit", str(good), "-o", str(tmp_path / "o"), "--model", str(tmp_path / "nowhere.pt")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err


# --- the settings: one source (EditConfig), the CLI derived from it ------------------------------

def test_edit_options_are_editconfig_fields_and_cli_args_round_trip():
    import dataclasses

    from anomsynth.cli import build_parser
    from anomsynth.cli.common import edit_config_from_args
    from anomsynth.diffusion.edit_config import EditConfig

    parser = build_parser()
    defaults = edit_config_from_args(parser.parse_args(["detect", "in.png", "-o", "out"]))
    assert defaults == EditConfig()  # the CLI's defaults are EditConfig's
    # but edit makes one edit per image unless asked (detect's 6 serve its mean map)
    assert edit_config_from_args(parser.parse_args(["edit", "in.png", "-o", "out"])) == EditConfig(samples=1)
    config = EditConfig(guidance="forward", strength=2.5e4, sampler="ddpm", steps=None, t_start=700, eta=0.0,
                        evaluate_at="mean", seed=11, samples=3, robust_scale=0.25)
    args = config.cli_args()
    assert args[:4] == ["--guidance", "forward", "--strength", "25000.0"] and "--steps" not in args
    for command in (["edit", "in.png", "-o", "out"], ["detect", "in.png", "-o", "out"]):
        assert edit_config_from_args(parser.parse_args(command + args)) == config
    assert EditConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    assert EditConfig.from_dict({"steps": "20", "strength": "3e4"}) == EditConfig(steps=20, strength=3e4)
    with pytest.raises(AnomsynthError, match="unknown edit setting.*valid: guidance"):
        EditConfig.from_dict({"stepz": 3})
    with pytest.raises(dataclasses.FrozenInstanceError):  # nobody mutates a caller's config
        config.steps = 3


def test_the_quality_preset_fills_only_the_settings_not_given():
    from anomsynth.cli import build_parser
    from anomsynth.cli.common import edit_config_from_args, preset_help
    from anomsynth.diffusion.edit_config import EDIT_PRESETS, PRESET_NOTES, EditConfig

    quality = EDIT_PRESETS["quality"]
    assert quality and set(quality) <= {"samples", "steps"}  # a point of the speed/quality frontier
    # the notes that help texts and the page show describe the settings the presets hold
    assert set(PRESET_NOTES) == set(EDIT_PRESETS)
    assert PRESET_NOTES["quality"].startswith(f"{quality['samples']} samples x {quality.get('steps', 8)} steps")
    assert PRESET_NOTES["default"].startswith(f"{EditConfig().samples} samples x {EditConfig().resolved_steps} DDIM")
    assert "default (6 samples x 8 DDIM steps" in preset_help() and "quality (" in preset_help()
    parser = build_parser()

    def config(*options):
        return edit_config_from_args(parser.parse_args(["detect", "in.png", "-o", "out", *options]))

    assert config() == EditConfig() == EditConfig.preset("default")
    assert config("--preset", "quality") == EditConfig(**quality) == EditConfig.preset("quality")
    # an option given explicitly wins, before or after --preset, even when it equals the default
    assert config("--samples", "6", "--preset", "quality").samples == 6
    assert config("--preset", "quality", "--samples", "6").samples == 6
    assert config("--preset", "quality", "--steps", "4") == EditConfig(**{**quality, "steps": 4})
    assert EditConfig.preset("quality", seed=5).seed == 5
    with pytest.raises(AnomsynthError, match="unknown preset 'fast'; choose one of default, quality"):
        EditConfig.preset("fast")
    with pytest.raises(SystemExit):  # argparse refuses it with its usage line
        parser.parse_args(["detect", "in.png", "-o", "out", "--preset", "fast"])
    with pytest.raises(SystemExit):  # edit makes edits, not maps: no preset there
        parser.parse_args(["edit", "in.png", "-o", "out", "--preset", "quality"])
    # compare passes each mode's guidance by name (as detector_from_args does); the preset still applies
    args = parser.parse_args(["compare", "in.png", "-o", "out", "--preset", "quality"])
    mode = edit_config_from_args(argparse.Namespace(**{**vars(args), "guidance": "forward"}), given={"guidance"})
    assert mode == EditConfig(**{**quality, "guidance": "forward"})


def test_steps_are_resolved_per_sampler():
    from anomsynth.diffusion.edit_config import EditConfig

    assert EditConfig().resolved_steps == 8 and EditConfig().samples == 6  # the validated default
    assert EditConfig().sampler_config(960).steps == 8
    assert EditConfig(steps=50).resolved_steps == 50
    assert EditConfig(sampler="ddpm").resolved_steps is None  # every timestep
    assert EditConfig(sampler="ddpm", steps=20).resolved_steps == 20


def test_a_refused_combination_is_one_line(tiny_model_dir, tmp_path, capsys):
    good = write_image(tmp_path / "in.png")
    assert main(["edit", str(good), "-o", str(tmp_path / "o"), "--model", str(tiny_model_dir),
                 "--sampler", "ddim", "--evaluate-at", "mean"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: guidance at evaluate_at='mean' with ddim misses the target") and "\n" not in err
    assert "valid: evaluate_at='x_t' with ddim" in err


def test_detail_composite_keeps_unchanged_detail_and_adds_the_change(tiny_model_dir, tmp_path):
    import torch

    from anomsynth.diffusion.edit import detail_composite

    image = torch.rand(3, 32, 40, generator=torch.Generator().manual_seed(0)) * 0.5 + 0.25
    small = torch.nn.functional.interpolate(image[None], size=(16, 20), mode="bilinear", antialias=True)[0]
    unchanged = detail_composite(image, small, small)
    assert torch.allclose(unchanged, image)  # no change: the input's full detail, not a blurry upscale
    changed = small.clone()
    changed[:, 4:8, 5:10] += 0.2
    out = detail_composite(image, small, changed)
    assert torch.allclose(out[:, 10:14, 12:18], (image[:, 10:14, 12:18] + 0.2).clamp(0, 1), atol=1e-5)  # inside
    assert torch.allclose(out[:, 24:, 30:], image[:, 24:, 30:])  # far from the change
    source = write_image(tmp_path / "in.png", size=(37, 29))
    assert main(["edit", str(source), "-o", str(tmp_path / "out"), "--model", str(tiny_model_dir), "--steps", "2"]) == 0
    assert Image.open(tmp_path / "out" / "edited_composite.png").size == (37, 29)
