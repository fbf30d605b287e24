"""The built-in model that ships in assets/: it loads through the user's code path and samples."""

import json

import torch

from anomsynth.diffusion.loaders import DEFAULT_MODEL_DIR, load_model
from anomsynth.diffusion.sampler import sample_unguided


def test_shipped_model_loads_and_samples():
    config = json.loads((DEFAULT_MODEL_DIR / "model.json").read_text())
    assert config["format"] == "anomsynth-denoiser"
    assert (DEFAULT_MODEL_DIR / "model.safetensors").stat().st_size < 30 * 2**20
    assert (DEFAULT_MODEL_DIR / "README.md").is_file() and (DEFAULT_MODEL_DIR / "samples.png").is_file()
    model = load_model("default")
    height, width = model.image_size
    assert height >= 64 and abs(height / width - 0.8) < 0.05
    samples = sample_unguided(model, 2, steps=4, seed=0)
    assert samples.shape == (2, 3, height, width)
    assert float(samples.std()) > 0.05  # a scene, not a flat image
    assert not torch.allclose(samples[0], samples[1], atol=1e-2)
    # sky is brighter than ground, as in every world scene: a cheap check that it learned the layout
    # (the two samples' top quarter vs bottom quarter: 0.48 against 0.35; 8 samples of 10 steps: 0.52 against 0.39)
    assert float(samples[:, :, : height // 4].mean()) > float(samples[:, :, -height // 4:].mean()) + 0.05
