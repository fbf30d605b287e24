import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
os.environ.setdefault("TQDM_DISABLE", "1")

import pytest
import torch

from anomsynth.diffusion.loaders import save_model
from anomsynth.diffusion.train import TrainConfig, new_denoiser

TINY = TrainConfig(image_size=(16, 20), channels=(16, 32), attention_levels=(False, True), batch_size=4,
                   steps=4, warmup_steps=2, seed=0)


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory):
    """A tiny randomly initialised UNet saved in anomsynth's format (loaded by path in tests)."""
    denoiser = new_denoiser(TINY)
    torch.manual_seed(1)
    with torch.no_grad():  # random but non-trivial outputs: diffusers zero-initialises nothing here
        for p in denoiser.network.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return save_model(denoiser, tmp_path_factory.mktemp("tiny-model"))
