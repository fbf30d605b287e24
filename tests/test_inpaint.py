"""Inpainting (RePaint-style DDIM) on a real tiny random model loaded by path, and its command."""

import json

import numpy as np
import pytest
import torch
from PIL import Image

from anomsynth.cli import main
from anomsynth.diffusion.inpaint import InpaintConfig, inpaint_images, inpaint_model_range, keep_outside, renoise
from anomsynth.diffusion.loaders import load_model
from anomsynth.errors import AnomsynthError


def test_renoise_takes_level_j_marginals_to_level_i():
    # x_j ~ N(sqrt(a_j) x0, 1 - a_j)  ->  renoise  ->  N(sqrt(a_i) x0, 1 - a_i)
    a_i, a_j, x0 = 0.3, 0.8, 0.7
    gen = torch.Generator().manual_seed(0)
    x_j = a_j ** 0.5 * x0 + (1 - a_j) ** 0.5 * torch.randn(200_000, generator=gen)
    x_i = renoise(x_j, a_i, a_j, torch.randn(200_000, generator=gen))
    assert float(x_i.mean()) == pytest.approx(a_i ** 0.5 * x0, abs=0.01)
    assert float(x_i.var()) == pytest.approx(1 - a_i, abs=0.01)


def test_keep_outside_blends_by_the_mask():
    model, known = torch.full((1, 3, 2, 2), 5.0), torch.zeros(1, 3, 2, 2)
    mask = torch.tensor([[[[1.0, 0.0], [0.5, 0.0]]]])
    out = keep_outside(model, known, mask)
    assert out[0, :, 0, 0].tolist() == [5.0] * 3 and out[0, :, 0, 1].tolist() == [0.0] * 3
    assert out[0, 0, 1, 0] == pytest.approx(2.5)


def test_inpainting_keeps_the_outside_and_fills_the_mask(tiny_model_dir):
    denoiser = load_model(tiny_model_dir)
    h, w = denoiser.image_size
    image = torch.rand(3, 2 * h, 2 * w, generator=torch.Generator().manual_seed(0))
    mask = torch.zeros(2 * h, 2 * w, dtype=torch.bool)
    mask[8:16, 10:22] = True
    result = inpaint_images(denoiser, [image], [mask], InpaintConfig(steps=3, resample=2), dilate=1)
    out = result.inpainted[0]
    assert out.shape == image.shape and result.inpainted_model.shape == (1, 3, h, w)
    model_mask = result.masks_model[0, 0]
    assert model_mask[4:8, 5:11].all() and model_mask.sum() == (4 + 2) * (6 + 2)  # covered, grown by one pixel
    far = torch.ones(2 * h, 2 * w, dtype=torch.bool)
    far[4:20, 6:26] = False  # two model pixels from the grown mask: the input itself
    assert torch.allclose(out[:, far], image[:, far], atol=1e-6)
    assert float((out[:, mask] - image[:, mask]).abs().mean()) > 0.05  # the mask was re-synthesised


def test_each_step_is_resampled_except_the_last(tiny_model_dir):
    denoiser = load_model(tiny_model_dir)
    calls = []
    handle = denoiser.network.register_forward_hook(lambda *args: calls.append(1))
    try:
        x = torch.zeros(2, 3, *denoiser.image_size)
        mask = torch.ones(2, 1, *denoiser.image_size)
        inpaint_model_range(denoiser, x, mask, InpaintConfig(steps=4, resample=3), seeds=[0, 1])
    finally:
        handle.remove()
    assert len(calls) == 3 * 3 + 1


def test_inpainting_is_reproducible_per_seed_and_validates(tiny_model_dir):
    denoiser = load_model(tiny_model_dir)
    x = torch.zeros(1, 3, *denoiser.image_size)
    mask = torch.ones(1, 1, *denoiser.image_size)
    config = InpaintConfig(steps=2, resample=1)
    a = inpaint_model_range(denoiser, x, mask, config, seeds=[5])
    b = inpaint_model_range(denoiser, x, mask, config, seeds=[5])
    c = inpaint_model_range(denoiser, x, mask, config, seeds=[6])
    assert torch.allclose(a, b, atol=1e-6) and float((a - c).abs().max()) > 1e-3
    with pytest.raises(AnomsynthError, match="mask must be"):
        inpaint_model_range(denoiser, x, mask[:, :, :-1], config, seeds=[0])
    with pytest.raises(AnomsynthError, match="resample must be between 1 and 20"):
        inpaint_model_range(denoiser, x, mask, InpaintConfig(resample=0), seeds=[0])
    with pytest.raises(AnomsynthError, match="mask is"):
        inpaint_images(denoiser, [torch.rand(3, 10, 10)], [torch.ones(9, 10)])


def test_inpaint_command_writes_the_fill_at_the_input_size(tiny_model_dir, tmp_path):
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)).save(tmp_path / "in.png")
    mask = np.zeros((20, 25), np.uint8)  # another size than the image: resized
    mask[5:10, 5:12] = 255
    Image.fromarray(mask).save(tmp_path / "mask.png")
    code = main(["inpaint", str(tmp_path / "in.png"), "--mask", str(tmp_path / "mask.png"), "-o", str(tmp_path / "out"),
                 "--model", str(tiny_model_dir), "--steps", "2", "--resample", "2", "--samples", "2"])
    assert code == 0
    out = tmp_path / "out"
    first = np.asarray(Image.open(out / "inpainted-0.png"))
    assert first.shape == (40, 50, 3) and (out / "inpainted-1.png").is_file()
    source = np.asarray(Image.open(tmp_path / "in.png"))
    assert np.abs(first[35:, :].astype(int) - source[35:, :]).max() <= 1  # far below the mask: the input
    summary = json.loads((out / "inpaint.json").read_text())
    assert summary["seeds"] == [0, 1] and summary["settings"]["resample"] == 2
    assert summary["masked_fraction"] == pytest.approx(35 * 4 / (40 * 50), abs=0.02)
    Image.fromarray(np.zeros((20, 25), np.uint8)).save(tmp_path / "empty.png")
    assert main(["inpaint", str(tmp_path / "in.png"), "--mask", str(tmp_path / "empty.png"), "-o", str(tmp_path / "x"),
                 "--model", str(tiny_model_dir)]) == 2


def test_inpaint_command_takes_an_anomaly_map_and_a_threshold(tiny_model_dir, tmp_path):
    Image.fromarray(np.full((32, 40, 3), 90, np.uint8)).save(tmp_path / "in.png")
    anomaly = np.zeros((32, 40), np.float32)
    anomaly[4:12, 8:20] = 1.0  # above half the maximum: the default threshold
    anomaly[20:24, 0:4] = 0.4  # below it
    np.save(tmp_path / "anomaly.npy", anomaly)
    args = [
        "inpaint",
        str(tmp_path / "in.png"),
        "--mask",
        str(tmp_path / "anomaly.npy"),
        "--model",
        str(tiny_model_dir),
        "--steps",
        "2",
        "--resample",
        "1",
    ]
    assert main(args + ["-o", str(tmp_path / "a")]) == 0
    summary = json.loads((tmp_path / "a" / "inpaint.json").read_text())
    assert summary["threshold"] == pytest.approx(0.5) and summary["masked_fraction"] == pytest.approx(96 / 1280)
    assert main(args + ["-o", str(tmp_path / "b"), "--threshold", "0.3"]) == 0
    assert json.loads((tmp_path / "b" / "inpaint.json").read_text())["masked_fraction"] == pytest.approx(112 / 1280)
    assert main(args + ["-o", str(tmp_path / "c"), "--threshold", "2"]) == 2  # nothing at or above it
    np.save(tmp_path / "cube.npy", np.zeros((2, 3, 4)))
    with pytest.raises(AnomsynthError, match=r"must be a finite \(H, W\) array"):
        from anomsynth.cli.inpaint import mask_from_map
        mask_from_map(str(tmp_path / "cube.npy"), (32, 40), None)
