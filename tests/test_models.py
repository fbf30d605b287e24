"""Loading round-trips for the three model formats, and the errors for files that are not models."""

import json
import warnings

import pytest
import torch
from denoising_diffusion_pytorch import GaussianDiffusion, Trainer, Unet
from diffusers import DDPMScheduler, UNet2DModel
from PIL import Image

from anomsynth.diffusion.ddpm_checkpoints import DDPMPytorchSettings
from anomsynth.diffusion.loaders import load_model, save_model
from anomsynth.errors import AnomsynthError


def test_own_format_round_trip(tiny_model_dir, tmp_path):
    model = load_model(tiny_model_dir)
    config = json.loads((tiny_model_dir / "model.json").read_text())
    assert config["format"] == "anomsynth-denoiser" and config["prediction"] == "v"
    assert model.image_size == (16, 20)
    x, t = torch.randn(2, 3, 16, 20), torch.tensor([10, 900])
    again = load_model(save_model(model, tmp_path / "copy"))
    saved, loaded = model.state_dict(), again.state_dict()
    assert saved.keys() == loaded.keys() and all(torch.equal(saved[k], loaded[k]) for k in saved)  # stored bits
    torch.testing.assert_close(again(x, t), model(x, t), atol=1e-6, rtol=1e-5)  # two modules' forwards
    assert not list(tmp_path.glob("copy/*.pt")) and not list(tmp_path.glob("copy/*.bin"))


def make_ddpm_pytorch_checkpoint(folder):
    """A denoising-diffusion-pytorch model with random weights, saved by its own Trainer."""
    images = folder / "images"
    images.mkdir()
    for k in range(100):  # its Trainer insists on at least 100 images
        Image.new("RGB", (16, 16), (2 * k, 90, 200 - k)).save(images / f"{k}.png")
    torch.manual_seed(0)
    unet = Unet(dim=8, dim_mults=(1, 2), flash_attn=False)
    diffusion = GaussianDiffusion(unet, image_size=16, timesteps=100, objective="pred_v", beta_schedule="sigmoid")
    trainer = Trainer(
        diffusion,
        str(images),
        train_batch_size=16,
        train_num_steps=1,
        results_folder=str(folder / "results"),
        amp=False,
        calculate_fid=False,
        save_and_sample_every=10**6,
        num_samples=1,
        augment_horizontal_flip=False,
    )
    with torch.no_grad():  # make the EMA differ from the online model, so loading the wrong one is caught
        for p in trainer.ema.ema_model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    trainer.save(1)
    return folder / "results" / "model-1.pt", trainer.ema.ema_model


def test_ddpm_pytorch_trainer_checkpoint_round_trip(tmp_path):
    path, ema_diffusion = make_ddpm_pytorch_checkpoint(tmp_path)
    settings = DDPMPytorchSettings(dim=8, dim_mults=(1, 2), timesteps=100, image_size=(16, 16))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the stored betas must agree with the stated sigmoid schedule
        model = load_model(path, ddpm_settings=settings)
    assert model.prediction == "v" and model.image_size == (16, 16) and model.schedule.timesteps == 100
    x, t = torch.randn(2, 3, 16, 16), torch.tensor([3, 77])
    torch.testing.assert_close(model(x, t), ema_diffusion.model(x, t), atol=1e-6, rtol=0)
    torch.testing.assert_close(model.schedule.alpha_bar.float(), ema_diffusion.alphas_cumprod, atol=1e-6, rtol=0)
    # x0 prediction agrees with the library's own conversion from v
    ours = model.predict(x, t).x0
    theirs = ema_diffusion.model_predictions(x, t, clip_x_start=False).pred_x_start
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)


def test_ddpm_pytorch_wrong_architecture_is_a_clear_error(tmp_path):
    path, _ = make_ddpm_pytorch_checkpoint(tmp_path)
    with pytest.raises(AnomsynthError, match=r"dim=16.*do not fit the network"):
        load_model(path, ddpm_settings=DDPMPytorchSettings(dim=16, dim_mults=(1, 2), timesteps=100))


def test_diffusers_folder_round_trip(tmp_path):
    torch.manual_seed(0)
    unet = UNet2DModel(
        sample_size=(16, 24),
        block_out_channels=(16, 32),
        layers_per_block=1,
        norm_num_groups=8,
        down_block_types=("DownBlock2D", "AttnDownBlock2D"),
        up_block_types=("AttnUpBlock2D", "UpBlock2D"),
    )
    unet.save_pretrained(tmp_path / "pipe" / "unet")
    DDPMScheduler(
        num_train_timesteps=500, prediction_type="v_prediction", beta_schedule="squaredcos_cap_v2"
    ).save_pretrained(tmp_path / "pipe" / "scheduler")
    model = load_model(tmp_path / "pipe")
    assert model.prediction == "v" and model.schedule.timesteps == 500 and model.image_size == (16, 24)
    x, t = torch.randn(1, 3, 16, 24), torch.tensor([250])
    torch.testing.assert_close(
        model(x, t), unet(x, t).sample, atol=1e-5, rtol=1e-4
    )  # separate passes: kernels differ by CPU
    reference = DDPMScheduler.from_pretrained(tmp_path / "pipe" / "scheduler")
    torch.testing.assert_close(model.schedule.alpha_bar.float(), reference.alphas_cumprod, atol=1e-6, rtol=0)


def test_files_that_are_not_models(tmp_path):
    text = tmp_path / "model-1.pt"
    text.write_text("this is not a checkpoint")
    with pytest.raises(AnomsynthError, match="not a loadable PyTorch checkpoint"):
        load_model(text)
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(AnomsynthError, match="not a denoising-diffusion-pytorch Trainer checkpoint"):
        load_model(tmp_path / "other.pt")
    with pytest.raises(AnomsynthError, match="no such checkpoint"):
        load_model(tmp_path / "missing.pt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(AnomsynthError, match="not a diffusers model folder"):
        load_model(tmp_path / "empty")
    with pytest.raises(AnomsynthError, match="hub downloads are off"):
        load_model("someone/some-model")


def test_corrupt_own_weights(tiny_model_dir, tmp_path):
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "model.json").write_text((tiny_model_dir / "model.json").read_text())
    (broken / "model.safetensors").write_bytes(b"\x00" * 100)
    with pytest.raises(AnomsynthError, match="not a readable safetensors file"):
        load_model(broken)
