"""The authors' checkpoints (denoising-diffusion-pytorch 1.11.0) load, and sample as that library does.

Fast: a small model written by 1.11.0 (tests/data/ddpm111-small.safetensors, made by
``tests/authors_ddpm111.py small``) loads from a Trainer-layout checkpoint with its EMA weights and
our UnetV1 gives the library's output; checkpoints that fit neither library version, and bad
preset specs, are refused in one line.

Slow, with 1.11.0 installed beside the project (``pip install --no-deps --target .deps/ddpm-1.11
denoising-diffusion-pytorch==1.11.0``; skipped otherwise): 1.11.0 writes a Trainer checkpoint at the
authors' RUGD architecture with random weights and its own outputs (tests/authors_ddpm111.py, run
in a subprocess); loaded through ``load_model("authors-rugd:PATH")`` our Unet output, our unguided
DDIM and DDPM trajectories and one guided ``reverse-approx`` step equal the library's (and the
authors' guidance code's) for the same noise.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from anomsynth.diffusion import sampler as sampler_module
from anomsynth.diffusion.ddpm_checkpoints import V1_TYPE, DDPMPytorchSettings, prefixed
from anomsynth.diffusion.edit_config import EditConfig, SamplerConfig
from anomsynth.diffusion.loaders import load_model, load_own_model, save_model
from anomsynth.errors import AnomsynthError

TESTS = Path(__file__).resolve().parent
DEPS = TESTS.parent / ".deps" / "ddpm-1.11"
INSTALL = "pip install --no-deps --target .deps/ddpm-1.11 denoising-diffusion-pytorch==1.11.0"
FIXTURE = TESTS / "data" / "ddpm111-small.safetensors"
SMALL = DDPMPytorchSettings(dim=8, dim_mults=(1, 2), timesteps=100, image_size=(16, 24),
                            unet_kwargs={"attn_heads": 2, "attn_dim_head": 8})
# float32 networks; the library keeps its schedule in float32 buffers, we in float64. Measured
# largest differences at the authors' architecture: 2.4e-6 (Unet output, values up to 2.1), 2.2e-6
# (DDIM), 7.7e-7 (DDPM), 2.4e-7 (guided step); the tolerance leaves a 10x margin for other CPUs.
ATOL, RTOL = 3e-5, 0.0


def run_library(*args: str, timeout: int = 3000) -> None:
    """tests/authors_ddpm111.py under denoising-diffusion-pytorch 1.11.0 (it shadows 2.x)."""
    if not (DEPS / "denoising_diffusion_pytorch").is_dir():
        pytest.skip(f"denoising-diffusion-pytorch 1.11.0 is not installed beside the project: {INSTALL}")
    env = {**os.environ, "PYTHONPATH": str(DEPS)}
    done = subprocess.run([sys.executable, "-W", "ignore", str(TESTS / "authors_ddpm111.py"), *args],
                          env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stderr[-3000:]


def trainer_checkpoint(flat: dict, path: Path) -> Path:
    """The flat tensors of ``authors_ddpm111.py small`` -> a checkpoint in 1.11.0's Trainer.save layout."""
    online, ema = prefixed(flat, "online."), prefixed(flat, "ema.")
    ema_state = {"initted": torch.tensor(True), "step": torch.tensor(1),
                 **{f"online_model.{k}": v for k, v in online.items()}, **{f"ema_model.{k}": v for k, v in ema.items()}}
    torch.save({"step": 1, "model": online, "opt": {"state": {}, "param_groups": []}, "ema": ema_state,
                "scaler": None, "version": "1.11.0"}, str(path))
    return path


def small_tensors(source: str, tmp_path: Path) -> dict:
    from safetensors.torch import load_file

    path = FIXTURE
    if source == "fresh":
        path = tmp_path / "small.safetensors"
        run_library("small", str(path))
    return load_file(str(path))


@pytest.mark.parametrize("source", ["committed", pytest.param("fresh", marks=pytest.mark.slow)])
def test_small_library_checkpoint_loads_with_its_ema_weights(tmp_path, source):
    flat = small_tensors(source, tmp_path)
    path = trainer_checkpoint(flat, tmp_path / "model-1.pt")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # stored betas and loss_weight agree with the stated sigmoid / pred_v
        model = load_model(path, ddpm_settings=SMALL)
    assert model.spec["type"] == V1_TYPE and model.prediction == "v" and model.schedule.timesteps == 100
    assert "1.x" in model.description and "EMA" in model.description
    x, t = flat["ref.x"], flat["ref.t"]
    torch.testing.assert_close(model(x, t), flat["ref.out"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(model.predict(x, t).x0, flat["ref.x0"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(model.schedule.alpha_bar.float(), flat["ema.alphas_cumprod"], atol=1e-6, rtol=0)
    online = load_model(path, ddpm_settings=DDPMPytorchSettings(**{**SMALL.__dict__, "use_ema": False}))
    assert (online(x, t) - flat["ref.out"]).abs().max() > 1e-2  # the EMA weights, not the online ones

    bare = tmp_path / "diffusion.pt"  # a bare GaussianDiffusion state dict loads too
    torch.save(prefixed(flat, "ema."), str(bare))
    torch.testing.assert_close(load_model(bare, ddpm_settings=SMALL)(x, t), flat["ref.out"], atol=1e-5, rtol=1e-5)
    again = load_own_model(save_model(model, tmp_path / "ours"))  # and saves in our format
    torch.testing.assert_close(again(x, t), flat["ref.out"], atol=1e-5, rtol=1e-5)


def test_checkpoints_that_fit_no_library_version_are_refused(tmp_path):
    flat = small_tensors("committed", tmp_path)
    state = {k.replace(".norm.weight", ".norm.scale"): v for k, v in prefixed(flat, "ema.").items()
             if not k.endswith(".norm.bias")}
    torch.save(state, str(tmp_path / "odd.pt"))  # a bare GaussianDiffusion state dict
    with pytest.raises(AnomsynthError, match=r"neither denoising-diffusion-pytorch 1.11 \(GroupNorm.*nor 2.x "
                                             r"\(RMSNorm.*found \d+ tensors") as caught:
        load_model(tmp_path / "odd.pt", ddpm_settings=SMALL)
    assert "\n" not in str(caught.value)
    small = trainer_checkpoint(flat, tmp_path / "model-1.pt")
    with pytest.raises(AnomsynthError, match=r"1.x Unet, stated dim=64.*do not fit") as caught:
        load_model(f"authors-rugd:{small}")  # the preset fixes the authors' architecture
    assert "\n" not in str(caught.value)
    with pytest.raises(AnomsynthError, match="needs the checkpoint's path"):
        load_model("authors-rellis")
    with pytest.raises(AnomsynthError, match="unknown preset 'authors-cityscapes'"):
        load_model(f"authors-cityscapes:{small}")
    with pytest.raises(AnomsynthError, match="no such checkpoint file"):
        load_model(f"authors-rugd:{tmp_path / 'missing.pt'}")


# --- the authors' architecture, against the library itself (slow) -------------------------------


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    """1.11.0's checkpoint at the authors' RUGD architecture and its reference outputs."""
    folder = tmp_path_factory.mktemp("ddpm111-authors")
    run_library("authors", str(folder))
    reference = torch.load(str(folder / "reference.pt"), map_location="cpu", weights_only=True)
    return folder / "model-10.pt", reference


@pytest.fixture(scope="module")
def authors_model(library):
    return load_model(f"authors-rugd:{library[0]}")


def trajectory(records) -> torch.Tensor:
    """(steps + 1, C, H, W): the start and every step's result of a one-image run."""
    return torch.cat([records[0].x_t, *(r.x_next for r in records)])


@pytest.mark.slow
def test_presets_load_the_library_checkpoint_at_the_authors_sizes(library, authors_model):
    path, ref = library
    model = authors_model
    assert model.image_size == (176, 216) and model.prediction == "v" and model.schedule.timesteps == 1000
    assert model.spec["type"] == V1_TYPE and "EMA" in model.description and "step 10000" in model.description
    stored = torch.load(str(path), map_location="cpu", weights_only=True)["ema"]["ema_model.alphas_cumprod"]
    torch.testing.assert_close(model.schedule.alpha_bar.float(), stored, atol=1e-6, rtol=0)
    with torch.no_grad():
        torch.testing.assert_close(model(ref["x_rugd"], ref["t"]), ref["out_rugd"], atol=ATOL, rtol=RTOL)
        rellis = load_model(f"authors-rellis:{path}")
        assert rellis.image_size == (152, 240)
        torch.testing.assert_close(rellis(ref["x_rellis"], ref["t"]), ref["out_rellis"], atol=ATOL, rtol=RTOL)


@pytest.mark.slow
def test_unguided_ddim_trajectory_equals_the_library(library, authors_model, monkeypatch):
    _, ref = library
    steps, T = ref["ddim_steps"], authors_model.schedule.timesteps
    # 1.11.0's grid (denoising_diffusion_pytorch.py line 692): linspace(-1, T - 1, steps + 1), truncated
    grid = sorted(torch.linspace(-1, T - 1, steps + 1).int().tolist(), reverse=True)[:-1]
    monkeypatch.setattr(sampler_module, "timestep_indices", lambda start, n: grid)
    blank = torch.zeros(1, 3, *authors_model.image_size)
    config = SamplerConfig(guidance="none", sampler="ddim", steps=steps, eta=0.0)
    with torch.no_grad():
        result = sampler_module.run_sampler(authors_model, blank, config, [1], keep_records=True)
    assert [r.index for r in result.records] == grid
    torch.testing.assert_close(trajectory(result.records), ref["ddim"], atol=ATOL, rtol=RTOL)


@pytest.mark.slow
def test_unguided_ddpm_tail_equals_the_library(library, authors_model):
    _, ref = library
    config = SamplerConfig(guidance="none", sampler="ddpm", steps=None, t_start=ref["ddpm_tail"])
    with torch.no_grad():
        result = sampler_module.run_sampler(authors_model, ref["y"], config, [2], keep_records=True)
    assert len(result.records) == ref["ddpm_tail"]
    torch.testing.assert_close(trajectory(result.records), ref["ddpm"], atol=ATOL, rtol=RTOL)


@pytest.mark.slow
def test_one_guided_reverse_approx_step_equals_the_authors_code(library, authors_model):
    _, ref = library
    y = ref["y"]
    edit = EditConfig(guidance="reverse-approx", strength=ref["guidance_scale"], sampler="ddpm", evaluate_at="mean",
                      t_start=ref["guided_t"] + 1, samples=1)
    with torch.no_grad():
        record = next(sampler_module.guided_steps(authors_model, y, edit.sampler_config(y[0].numel()), [3]))
    torch.testing.assert_close(record.x_t, ref["guided_x"], atol=ATOL, rtol=RTOL)
    torch.testing.assert_close(record.x_next, ref["guided"], atol=ATOL, rtol=RTOL)
    assert (record.shift_scale * record.grad).abs().max() > 100 * ATOL  # the guidance moved the step
